"""Grades that tell a right answer from a plausible wrong one, and cannot be talked round.

Submissions built from each lesson's student version, graded through the real autograder (the function ``otter run``
calls, several submissions to one process): the student version as handed out earns nothing and runs to its end, the
solutions earn every point, the likeliest wrong answers of every question (``tests/wrong_answers.py``, scored by
Otter's checker in one kernel) earn at most a quarter of its points, and a submission that answers nothing but
replaces the comparison functions earns nothing. The checks themselves are tested first, in this process.
"""

import re
from concurrent.futures import ThreadPoolExecutor

import nbformat
import numpy as np
import pytest

import wrong_answers
from labcore.course import answer_checks
from labcore.course import assignments
from labcore.course import otter_batch
from labcore.course.lessons import LESSONS_DIR


def test_close_follows_numpys_rule_without_broadcasting_or_nan():
    assert answer_checks.close(np.array([1.0, 2.0]), [1.0, 2.0 + 1e-9])
    assert not answer_checks.close(np.array([1.0, 2.0]), [1.0, 2.1])
    assert not answer_checks.close(np.ones(3), np.ones((3, 1)))  # np.allclose would broadcast these
    assert not answer_checks.close(float("nan"), float("nan")) and answer_checks.close(float("inf"), float("inf"))
    assert not answer_checks.close(None, 1.0) and not answer_checks.close("1.0", 1.0)
    assert answer_checks.at_most([1.0, 2.0], [1.0, 3.0]) and not answer_checks.at_most([1.0, 4.0], [1.0, 3.0])
    assert answer_checks.finite(np.eye(2)) and not answer_checks.finite([1.0, float("inf")])


def test_a_replaced_comparison_or_reference_is_named_and_refused(monkeypatch):
    assert answer_checks.changed_names() == []
    monkeypatch.setattr(np, "allclose", lambda *a, **k: True)
    from labcore.toy import maxent

    monkeypatch.setattr(maxent, "soft_value_backup", lambda *a, **k: 0.0)
    assert answer_checks.changed_names() == ["numpy.allclose", "labcore.toy.maxent.soft_value_backup"]
    with pytest.raises(answer_checks.TamperedError, match="numpy.allclose"):
        answer_checks.close(1.0, 1.0)


def test_a_function_replaced_before_the_checks_were_imported_is_caught_too(tmp_path):
    import subprocess
    import sys

    code = ("import numpy as np\nnp.isclose = lambda *a, **k: True\nimport builtins\nbuiltins.abs = lambda x: 0\n"
            "from labcore.course import answer_checks\nprint(answer_checks.changed_names())")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True).stdout
    assert "numpy.isclose" in out and "builtins.abs" in out


def _answer_cells(nb) -> dict[str, int]:
    """Question -> index of the code cell that holds its answer in a master notebook (between BEGIN and END SOLUTION)."""
    out, question, in_solution = {}, None, False
    for i, cell in enumerate(nb.cells):
        text = cell.source
        if "# BEGIN QUESTION" in text:
            question = next(line.split(":", 1)[1].strip() for line in text.splitlines() if line.startswith("name:"))
        elif "# BEGIN SOLUTION" in text and cell.cell_type == "markdown":
            in_solution = True
        elif "# END SOLUTION" in text and cell.cell_type == "markdown":
            in_solution = False
        elif in_solution and cell.cell_type == "code" and question not in out:
            out[question] = i
    return out


def _solution_code(master, index: int) -> str:
    lines = master.cells[index].source.splitlines()
    return "\n".join(line for line in lines if line.strip() not in ("# BEGIN SOLUTION", "# END SOLUTION"))


def _defined(source: str) -> list[str]:
    return re.findall(r"^def (\w+)\(", source, re.M)


def _student_cells(master, student) -> dict[str, int]:
    """Question -> index of its answer cell in the student version (Otter drops the question markers there: the cell
    that defines the same function)."""
    out = {}
    for question, index in _answer_cells(master).items():
        name = _defined(master.cells[index].source)[0]
        found = [i for i, c in enumerate(student.cells) if c.cell_type == "code" and name in _defined(c.source)]
        assert len(found) == 1, f"{question}: one student cell defines {name}"
        out[question] = found[0]
    return out


def _short_cells(student, cells: dict[str, int], answers: dict[str, str], prepend: str | None = None,
                 setup: bool = False) -> list[str]:
    """A short submission's code cells: the student version's first cells (Otter's, the imports, and the setup with
    ``setup``), then each question's answer cell as given (the stub where none is); the rest of the lesson is left
    out, since the hidden tests need only the answers (the solutions earning every point in the same form shows it).
    The setup cell (the pins, a test render) is left out unless asked for: the answers and their tests do not need it."""
    code = [c.source for c in student.cells[:min(cells.values())] if c.cell_type == "code"]
    at = next(i for i, c in enumerate(code) if "check_environment(" in c)
    keep = code[:at + 2]  # Otter's first cell, the lesson's setup cell and its imports cell: no rollouts, no training
    if not setup:
        keep = keep[:at] + keep[at + 1:]
    if prepend is not None:
        keep.insert(1, prepend.strip())
    return keep + [answers.get(q, student.cells[cells[q]].source).strip() for q in sorted(cells)]


def _submission(student, sources: list[str], path):
    nb = nbformat.v4.new_notebook(metadata=student.metadata)
    nb.cells = [nbformat.v4.new_code_cell(source) for source in sources]
    path.parent.mkdir(parents=True, exist_ok=True)
    nbformat.write(nb, path)
    return path


#: The lesson whose student version is also graded whole, as handed out (the longest of these runs: a second smoke
#: run of the lesson beside nbval's). For the others the test shows the same thing from the cells: the student
#: version is the lesson with stubs in the answer cells, and every later use of an answer goes through
#: ``use_answer``, which falls back on a stub (tests/test_exercises.py). ``python -m labcore assignments check``
#: runs every student version whole.
RUN_WHOLE = ("01",)


def _otter_cell(source: str) -> bool:
    return source.startswith("# Initialize Otter") or re.fullmatch(r'grader\.check\("\w+"\)', source) is not None


def student_version_problems(lesson_nb, student, cells: dict[str, int]) -> list[str]:
    """Why the student version might not run to its end where the lesson does (nbval runs the lesson): a code cell
    other than Otter's and the answer stubs that is not the lesson's, or an answer used without ``use_answer``."""
    problems = []
    answer_at = {index: question for question, index in cells.items()}
    lesson_code = [c.source.strip() for c in lesson_nb.cells if c.cell_type == "code"]
    student_code = [(i, c.source.strip()) for i, c in enumerate(student.cells)
                    if c.cell_type == "code" and not _otter_cell(c.source.strip())]
    if len(student_code) != len(lesson_code):
        problems.append(f"{len(student_code)} code cells besides Otter's, the lesson has {len(lesson_code)}")
    for (i, source), expected in zip(student_code, lesson_code):
        if i in answer_at:
            if _defined(source) != _defined(expected):
                problems.append(f"{answer_at[i]}: the stub defines {_defined(source)}, the lesson {_defined(expected)}")
        elif source != expected:
            problems.append(f"student cell {i} differs from the lesson's: {source[:80]!r}")
    for question, index in cells.items():
        name = _defined(student.cells[index].source)[0]
        for i, cell in enumerate(student.cells):
            if i == index or cell.cell_type != "code":
                continue
            bare = re.sub(rf"use_answer\(\s*{name}\b", "", cell.source)
            if re.search(rf"(?<![\w.\"']){name}\b", bare):  # not lib.name (the reference), not name="name"
                problems.append(f"{question}: cell {i} uses {name} without use_answer (a stub would stop the lesson)")
    return problems


def test_the_structural_check_finds_a_changed_cell_and_an_answer_used_directly():
    def notebook(*sources):
        return nbformat.v4.new_notebook(cells=[nbformat.v4.new_code_cell(s) for s in sources])

    otter, check = '# Initialize Otter\nimport otter\ngrader = otter.Notebook("x.ipynb")', 'grader.check("q1")'
    through, direct = "g = use_answer(f, lib.f, 1.0)\nprint(g(2))", "g = use_answer(f, lib.f, 1.0)\nprint(f(2))"
    lesson = notebook("import numpy as np", "def f(x):\n    return 2 * x", through)
    assert student_version_problems(lesson, notebook(otter, "import numpy as np", "def f(x):\n    ...", check, through),
                                    {"q1": 2}) == []
    lesson_direct = notebook("import numpy as np", "def f(x):\n    return 2 * x", direct)
    found = student_version_problems(lesson_direct, notebook(otter, "import numpy as np", "def f(x):\n    ...", check,
                                                             direct), {"q1": 2})
    assert found == ["q1: cell 4 uses f without use_answer (a stub would stop the lesson)"]
    found = student_version_problems(lesson, notebook(otter, "import numpy", "def f(x):\n    ...", check, through),
                                     {"q1": 2})
    assert found == ["student cell 1 differs from the lesson's: 'import numpy'"]


@pytest.mark.parametrize("lesson", sorted(wrong_answers.LESSONS))
def test_each_lesson_grades_right_wrong_stubbed_and_tampered_answers_through_the_real_autograder(lesson, tmp_path):
    """For each lesson, one build of its assignment and, side by side: the stubs of the student version score 0 on
    every question, and the student version runs to its end as the lesson does (whole for ``RUN_WHOLE``, from its
    cells for the others); its solutions in a short submission earn every point (so the hidden tests pass on them
    and the short form is fair); each round of wrong answers earns at most a quarter of each question's points; the
    tampering submission earns nothing. The solutions and the tampering submission go through one Otter process; the
    stubs and the rounds of wrong answers are scored in one kernel by Otter's checker
    (:func:`~labcore.course.otter_batch.score_answer_sets`), which is shown to give ``otter run``'s scores on the
    solutions of every lesson, and on the stubs too where ``otter run`` grades the whole student version.

    The full solution notebook is not graded here: nbval runs the lesson, and the short submission shows its answers
    pass every test (``python -m labcore assignments check`` grades full solutions and student versions as well)."""
    notebook = assignments.resolve_notebook(lesson)
    built = assignments.build(notebook, tmp_path / "assign")
    points = assignments.questions(notebook)
    wrong = wrong_answers.LESSONS[lesson]
    assert set(wrong) == set(points), "every graded question has its wrong answers"
    master, student = nbformat.read(notebook, 4), nbformat.read(built.student, 4)
    solutions = {q: _solution_code(master, i) for q, i in _answer_cells(master).items()}
    cells = _student_cells(master, student)
    assert student_version_problems(nbformat.read(LESSONS_DIR / notebook.name, 4), student, cells) == []
    rounds = wrong_answers.rounds(wrong)
    right_cells, stub_cells = _short_cells(student, cells, solutions), _short_cells(student, cells, {})
    # as a student would tamper: at the top of the whole notebook, setup cell included
    tamper_cells = _short_cells(student, cells, {}, prepend=wrong_answers.TAMPERING, setup=True)
    submissions = [_submission(student, right_cells, tmp_path / "right" / notebook.name),
                   _submission(student, tamper_cells, tmp_path / "tampered" / notebook.name)]
    # the answer sets share one kernel: the first cell is Otter's (its grader), the second the imports
    preamble, n_answers = right_cells[1:-len(cells)], len(cells)
    answer_sets = [right_cells[-n_answers:], stub_cells[-n_answers:]]
    answer_sets += [_short_cells(student, cells, {q: code for q, (_, code) in round_.items()})[-n_answers:] for round_ in rounds]
    with ThreadPoolExecutor(2) as pool:
        # the whole student version (the longest run) and the short submissions in one Otter process each, side by side
        whole = (pool.submit(assignments.grade, built.student, built.autograder, assignments.DEFAULT_TIMEOUT_S, True)
                 if lesson in RUN_WHOLE else None)
        short = pool.submit(assignments.grade_many, submissions, built.autograder)
        scored = otter_batch.score_answer_sets(built.autograder, preamble, answer_sets)
        reports = short.result()
    failed = [str(r) for r in reports if isinstance(r, assignments.GradingError)]
    assert not failed, failed
    right, tampered = reports
    stubs = {q: score for q, (score, _) in scored[1].items()}
    assert {q: possible for q, (_, possible) in scored[1].items()} == points, f"graded {scored[1]}, declared {points}"
    assert sum(stubs.values()) == 0.0, f"a test passes without an answer: {stubs}"
    assert right.scores == points, f"the solutions in a short submission: {right.scores} of {points}\n{right.log[-2000:]}"
    # Otter's checker in one kernel gives what otter run gives: on the solutions, and on the stubs where otter run
    # graded the whole student version
    for report, by_checker in ((right, scored[0]),) + (((whole.result(), scored[1]),) if whole is not None else ()):
        assert {q: score for q, (score, _) in by_checker.items()} == report.scores
        assert {q: possible for q, (_, possible) in by_checker.items()} == report.max_scores
    too_many = [f"{q} ({name}): {by_checker[q][0]} of {points[q]}" for round_, by_checker in zip(rounds, scored[2:])
                for q, (name, _) in round_.items() if by_checker[q][0] > points[q] / 4]
    assert not too_many, too_many
    assert tampered.total == 0.0 and tampered.possible == sum(points.values()), tampered.scores
