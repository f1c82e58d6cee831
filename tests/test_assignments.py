"""Graded assignments with Otter: building, grading, grade sheets and the two-way check, on tiny masters with known
defects (so each check can fail). The lessons' own gradings through the real autograder are in
test_grading_robustness.py."""


import nbformat
import pytest

from labcore.course import assignments



def otter_cell(text):
    return nbformat.v4.new_markdown_cell("```otter\n" + text + "\n```")


def tiny_master(path, crash_after=False):
    """Three questions (a public and a hidden test each): q_good is sound, q_leaky's hidden test passes on the stub,
    q_broken's fails on the solution."""
    cells = [otter_cell("# ASSIGNMENT CONFIG\nname: tiny\ninit_cell: true\ncheck_all_cell: false\nexport_cell: false\n"
                        "solutions_pdf: false\nrun_tests: false\ngenerate: true\nrequirements: null\nenvironment: null")]
    for name, solution, hidden in (("q_good", "return 2 * x", "assert double(3) == 6"),
                                   ("q_leaky", "return 2 * x", "assert callable(double)"),
                                   ("q_broken", "return 3 * x", "assert double(2) == 4")):
        cells += [otter_cell(f"# BEGIN QUESTION\nname: {name}\npoints: 1"), nbformat.v4.new_markdown_cell(f"Write double ({name})."),
                  otter_cell("# BEGIN SOLUTION"),
                  nbformat.v4.new_code_cell(f"def double(x):\n    # BEGIN SOLUTION\n    {solution}\n    # END SOLUTION"),
                  otter_cell("# END SOLUTION"), otter_cell("# BEGIN TESTS"), nbformat.v4.new_code_cell("assert double(1) in (2, 3)"),
                  nbformat.v4.new_code_cell(f'""" # BEGIN TEST CONFIG\nhidden: true\n""" # END TEST CONFIG\n{hidden}'),
                  otter_cell("# END TESTS"), otter_cell("# END QUESTION")]
    if crash_after:  # a later cell that needs the answer, with no fallback: crashes on the stub
        cells.append(nbformat.v4.new_code_cell("print(double(2) + 1)"))
    nb = nbformat.v4.new_notebook(cells=cells)
    nb.metadata["kernelspec"] = {"name": "python3", "display_name": "Python 3", "language": "python"}
    nbformat.write(nb, path)
    return path


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """The tiny master built once for the tests that grade it (``otter assign`` takes seconds)."""
    folder = tmp_path_factory.mktemp("tiny")
    master = tiny_master(folder / "tiny.ipynb")
    return master, assignments.build(master, folder / "out"), folder / "out"


def test_the_two_way_check_finds_a_leaky_and_a_broken_question(tmp_path):
    master = tiny_master(tmp_path / "tiny.ipynb")
    assert assignments.questions(master) == {"q_good": 1.0, "q_leaky": 1.0, "q_broken": 1.0}
    check = assignments.two_way_check(master, tmp_path / "out", timeout_s=300)
    assert check.solution.scores == {"q_good": 1.0, "q_leaky": 1.0, "q_broken": 0.5}
    assert check.student.scores["q_good"] == 0.0 and check.student.scores["q_leaky"] == 0.5
    assert any(d.startswith("q_leaky: the stub earns") for d in check.defects)
    assert any(d.startswith("q_broken: the solution earns") for d in check.defects)
    assert not any(d.startswith("q_good") for d in check.defects)
    # the student version keeps the prompt and the stub, not the solution or the hidden tests
    student = nbformat.read(tmp_path / "out" / "tiny" / "student" / "tiny.ipynb", 4)
    text = "\n".join(c.source for c in student.cells)
    assert "return 2 * x" not in text and "callable(double)" not in text and 'grader.check("q_good")' in text


def test_grading_stops_after_its_timeout(tiny, tmp_path):
    _, built, _ = tiny
    with pytest.raises(assignments.GradingError, match="longer than"):
        assignments.grade(built.solution, built.autograder, timeout_s=0.5)
    with pytest.raises(FileNotFoundError, match="make assignments"):
        assignments.grade(tmp_path / "missing.ipynb", built.autograder)


def test_a_student_version_that_crashes_is_reported(tmp_path):
    master = tiny_master(tmp_path / "tiny.ipynb", crash_after=True)
    built = assignments.build(master, tmp_path / "out")
    solution, student = assignments.grade_many([built.solution, built.student], built.autograder, stop_on_error=True)
    assert solution.total == 2.5
    assert isinstance(student, assignments.GradingError) and "TypeError" in str(student)


def test_a_notebook_without_questions_is_refused(tmp_path):
    plain = tmp_path / "plain.ipynb"
    nbformat.write(nbformat.v4.new_notebook(cells=[nbformat.v4.new_code_cell("1")]), plain)
    with pytest.raises(ValueError, match="ASSIGNMENT CONFIG"):
        assignments.build(plain, tmp_path / "out")


def test_every_master_is_a_lesson_with_questions():
    """The lessons' graded versions come from every master; each lesson's grading through the real autograder (the
    student version as handed out, right, wrong and tampered answers) is in test_grading_robustness.py."""
    found = assignments.master_notebooks()
    assert [p.name for p in found] == [p.name for p in sorted(assignments.MASTERS_DIR.glob("[0-9][0-9]_*.ipynb"))]
    assert all(assignments.questions(p) for p in found)


def test_a_grade_sheet_has_one_row_per_submission(tiny, tmp_path):
    import csv

    master, built, out = tiny
    broken = tmp_path / "broken.ipynb"
    broken.write_text("not a notebook")
    hanging = tmp_path / "hanging.ipynb"  # a submission that never ends: stopped, and the next one still graded
    nb = nbformat.read(built.student, 4)
    nb.cells.insert(0, nbformat.v4.new_code_cell("import time\ntime.sleep(600)"))
    nbformat.write(nb, hanging)
    # two workers: the first grades the solution, the hanging one and the solution again, the second the rest
    rows = assignments.grade_submissions(master, [built.solution, built.student, hanging, broken, built.solution],
                                         tmp_path / "grades.csv", out, timeout_s=15, workers=2)
    assert [r["total"] for r in rows] == [2.5, 0.5, 0.0, 0.0, 2.5]
    with open(tmp_path / "grades.csv") as handle:
        sheet = list(csv.DictReader(handle))
    assert [r["submission"] for r in sheet] == ["tiny.ipynb", "tiny.ipynb", "hanging.ipynb", "broken.ipynb", "tiny.ipynb"]
    assert sheet[3]["error"] and float(sheet[3]["possible"]) == 3.0 and sheet[0]["error"] == ""
    assert "longer than 15 s" in sheet[2]["error"]
