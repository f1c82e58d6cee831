"""labcore.course.lessons: the lessons are their masters without the grading machinery, and never drift from them."""

import nbformat
import pytest

from labcore.course import assignments, lessons


def _master() -> nbformat.NotebookNode:
    nb = nbformat.v4.new_notebook()
    md, code = nbformat.v4.new_markdown_cell, nbformat.v4.new_code_cell
    nb.cells = [
        md("# A lesson"),
        md("```otter\n# ASSIGNMENT CONFIG\nname: tiny\n```"),
        code("from labcore.course.setup_check import check_environment"),
        md("```otter\n# BEGIN QUESTION\nname: q1\npoints: 1\n```"),
        md("Write `double`."),
        md("```otter\n# BEGIN SOLUTION\n```"),
        code("def double(x):\n    \"\"\"2 x.\"\"\"\n    # BEGIN SOLUTION\n    return 2 * x\n    # END SOLUTION"),
        md("```otter\n# END SOLUTION\n```"),
        md("```otter\n# BEGIN TESTS\n```"),
        code("assert double(2) == 4"),  # a public test without a config block: still a test
        code('""" # BEGIN TEST CONFIG\nhidden: true\n""" # END TEST CONFIG\nassert double(3) == 6'),
        md("```otter\n# END TESTS\n```"),
        md("```otter\n# END QUESTION\n```"),
        code("print(double(21))"),
    ]
    nb.cells[-1].outputs = [nbformat.v4.new_output("stream", text="42\n")]
    return nb


def test_a_lesson_is_its_master_without_fences_tests_or_solution_markers():
    lesson = lessons.lesson_from_master(_master())
    assert [(c.cell_type, c.source) for c in lesson.cells] == [
        ("markdown", "# A lesson"),
        ("code", "from labcore.course.setup_check import check_environment"),
        ("markdown", "Write `double`."),
        ("code", "def double(x):\n    \"\"\"2 x.\"\"\"\n    return 2 * x"),
        ("code", "print(double(21))"),
    ]
    assert lesson.cells[-1].outputs[0]["text"] == "42\n"  # the cells kept keep their outputs


def test_an_unclosed_tests_block_is_refused():
    nb = _master()
    del nb.cells[11]  # its END TESTS fence
    with pytest.raises(ValueError, match="BEGIN TESTS block .* never closed"):
        lessons.lesson_from_master(nb)


def test_writing_keeps_outputs_while_only_text_changes_and_drops_them_when_code_does(tmp_path):
    masters, out = tmp_path / "masters", tmp_path / "lessons"
    masters.mkdir(), out.mkdir()
    nbformat.write(_master(), masters / "01_tiny.ipynb")
    assert lessons.stale_lessons(masters, out) == {"01_tiny.ipynb": "missing: run `python -m labcore lessons`"}
    lessons.write_lessons(masters, out)
    assert lessons.stale_lessons(masters, out) == {}
    nb = _master()
    nb.cells[0].source = "# A lesson, retitled"
    nbformat.write(nb, masters / "01_tiny.ipynb")
    assert "cell 0 differs" in lessons.stale_lessons(masters, out)["01_tiny.ipynb"]
    assert "outputs kept" in lessons.write_lessons(masters, out)["01_tiny.ipynb"]
    assert nbformat.read(out / "01_tiny.ipynb", 4).cells[-1].outputs[0]["text"] == "42\n"
    nb.cells[-1].source = "print(double(20))"
    nb.cells[-1].outputs = []
    nbformat.write(nb, masters / "01_tiny.ipynb")
    assert "unexecuted" in lessons.write_lessons(masters, out)["01_tiny.ipynb"]
    assert nbformat.read(out / "01_tiny.ipynb", 4).cells[-1].outputs == []
    (out / "02_orphan.ipynb").write_text(nbformat.writes(nb))
    assert "has no master" in lessons.stale_lessons(masters, out)["02_orphan.ipynb"]


def test_every_committed_lesson_is_its_masters_reading_copy():
    assert lessons.masters(), "no masters under notebooks/masters/"
    assert lessons.stale_lessons() == {}


@pytest.mark.parametrize("path", lessons.masters(), ids=lambda p: p.name[:2])
def test_a_master_has_graded_questions_and_no_outputs(path):
    """The masters are source: their outputs live in the executed lesson (so a diff of a master is its text only)."""
    assert assignments.is_master_notebook(path) and assignments.questions(path)
    nb = nbformat.read(path, 4)
    assert all(not c.get("outputs") and c.get("execution_count") is None for c in nb.cells if c.cell_type == "code"), (
        f"{path.name} carries outputs: clear them (the lesson in notebooks/ holds the executed run)")
