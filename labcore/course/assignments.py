"""Graded assignments from the lessons' masters, with Otter-Grader (offline, without Docker).

The masters in ``notebooks/masters/`` are the single source, in Otter Assign's
master format (an ``ASSIGNMENT CONFIG`` cell, then per question ``BEGIN QUESTION`` /
``BEGIN SOLUTION`` / ``BEGIN TESTS`` blocks written as fenced ``otter`` cells, so
they render as small code boxes in JupyterLab). The lessons in ``notebooks/`` are
generated from them without that machinery (:mod:`labcore.course.lessons`). From each master:

- :func:`build` runs ``otter assign`` and writes ``assignments/<notebook>/student/``
  (solutions and hidden tests removed, ``grader.check("q1")`` cells added) and
  ``assignments/<notebook>/autograder/`` (the solution copy and the autograder zip);
- :func:`grade` and :func:`grade_many` grade submissions against that zip with the function
  ``otter run`` calls (several in one process, :mod:`labcore.course.otter_batch`) and return the
  score per question, read from Otter's ``results.json`` (a run succeeds even at zero marks, so
  success says nothing about the grade);
- :func:`two_way_check` grades the solution (every question at full marks, hidden
  tests included) and the student version as handed out (every question at zero,
  the notebook still running to its end): a question whose tests pass on the stub,
  or fail on the solution, is a defect.

Written here, not taken from a library, because Otter has no such check, no cell
timeout (a grading run is a subprocess group killed after ``timeout_s``) and names
its output with a timestamp (so ``assignments/`` is generated, never committed).
Otter Assign's ``setup.sh`` / ``environment.yml`` in the zip are for Gradescope
and download packages when built there; graded locally they are not used.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import nbformat
import yaml

from labcore.core.paths import REPO_ROOT
from labcore.course.lessons import MASTERS_DIR, otter_text

ASSIGNMENTS_DIR = REPO_ROOT / "assignments"
DEFAULT_TIMEOUT_S = 900
"""Longest a grading run may take (a lesson in the ``smoke`` profile takes one to two minutes)."""


class GradingError(RuntimeError):
    """Otter failed, timed out or wrote no readable result."""


def _otter() -> list[str]:
    try:
        import otter  # noqa: F401
    except ImportError as error:
        raise ImportError("otter-grader is not installed; it is pinned in environment.txt: run `make install` "
                          "(or `pip install -r environment.txt`).") from error
    return [sys.executable, "-m", "otter"]


def is_master_notebook(path: Path) -> bool:
    """Whether the notebook carries an Otter ``ASSIGNMENT CONFIG`` cell (and so has graded questions)."""
    nb = nbformat.read(path, as_version=4)
    return any(otter_text(cell).startswith("# ASSIGNMENT CONFIG") for cell in nb.cells)


def master_notebooks(folder: Path = MASTERS_DIR) -> list[Path]:
    """Every lesson notebook that has graded questions, in lesson order."""
    return [p for p in sorted(Path(folder).glob("[0-9][0-9]_*.ipynb")) if is_master_notebook(p)]


def questions(path: Path, manual: bool = False) -> dict[str, float]:
    """``{question name: points}`` of the autograded questions (``manual=True``: of those a teacher grades by hand)."""
    nb = nbformat.read(path, as_version=4)
    found = {}
    for cell in nb.cells:
        text = otter_text(cell)
        if text.startswith("# BEGIN QUESTION"):
            config = yaml.safe_load(text[len("# BEGIN QUESTION"):]) or {}
            if "name" not in config:
                raise ValueError(f"{path.name}: a BEGIN QUESTION cell has no name: {text!r}")
            if bool(config.get("manual", False)) == manual:
                found[config["name"]] = float(config.get("points", 1))
    return found


def _run(command: list[str], cwd: Path, timeout_s: float, what: str, env: dict | None = None) -> subprocess.CompletedProcess:
    # A new session, so that a timeout also stops the kernel otter starts (a grandchild).
    process = subprocess.Popen(command, cwd=cwd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                               start_new_session=True, env={**os.environ, "PYTHONWARNINGS": "ignore", **(env or {})})
    try:
        out, _ = process.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        os.killpg(process.pid, signal.SIGKILL)
        process.communicate()
        raise GradingError(f"{what} took longer than {timeout_s:.0f} s and was stopped.")
    return subprocess.CompletedProcess(command, process.returncode, out, None)


@dataclass
class BuiltAssignment:
    """The files ``otter assign`` made for one notebook."""

    student: Path
    """The student notebook, to hand out."""
    solution: Path
    """The solution notebook as the autograder sees it."""
    autograder: Path
    """The autograder zip (tests, hidden ones included)."""


def build(notebook: Path, out_root: Path = ASSIGNMENTS_DIR, timeout_s: float = 300) -> BuiltAssignment:
    """Run ``otter assign`` on one master notebook into ``out_root/<notebook stem>/`` (replacing what was there)."""
    notebook = Path(notebook).resolve()
    if not is_master_notebook(notebook):
        raise ValueError(f"{notebook.name} has no ASSIGNMENT CONFIG cell, so it has no graded questions.")
    out = Path(out_root).resolve() / notebook.stem
    if out.exists():
        shutil.rmtree(out)
    # --no-run-tests: the two-way check below grades the solution itself, with a timeout.
    result = _run(_otter() + ["assign", "--no-run-tests", "--no-pdfs", str(notebook), str(out)], notebook.parent, timeout_s,
                  f"otter assign {notebook.name}")
    zips = sorted((out / "autograder").glob("*.zip"))
    if result.returncode != 0 or not zips:
        raise GradingError(f"otter assign failed on {notebook.name}:\n{result.stdout[-3000:]}")
    return BuiltAssignment(out / "student" / notebook.name, out / "autograder" / notebook.name, zips[-1])


@dataclass
class GradeReport:
    """Scores of one graded submission."""

    scores: dict[str, float]
    """Points earned per question."""
    max_scores: dict[str, float]
    """Points available per question."""
    log: str = field(repr=False, default="")
    """What ``otter run`` printed (the end of it)."""

    @property
    def total(self) -> float:
        return sum(self.scores.values())

    @property
    def possible(self) -> float:
        return sum(self.max_scores.values())


def grade(submission: Path, autograder: Path, timeout_s: float = DEFAULT_TIMEOUT_S, stop_on_error: bool = False) -> GradeReport:
    """Grade one notebook with Otter (``otter run``'s own function, offline, no Docker); scores from its ``results.json``.

    ``stop_on_error=True`` (otter's ``--debug``) makes a cell that raises fail the
    run, which is how the two-way check proves a student notebook runs to its end.
    Each grading run writes what the lesson makes (``runs/``) into its own temporary
    folder (``LAB_RUNS_DIR``), so gradings side by side never share or overwrite files.
    """
    submission, autograder = Path(submission).resolve(), Path(autograder).resolve()
    if not submission.exists():
        raise FileNotFoundError(f"the submission {submission} does not exist; build it with `make assignments`.")
    result = grade_many([submission], autograder, timeout_s, stop_on_error)[0]
    if isinstance(result, GradingError):
        raise result
    return result


def _report(name: str, out: Path, process_log: str) -> GradeReport | GradingError:
    log = (out / "log.txt").read_text(errors="replace")[-4000:] if (out / "log.txt").exists() else ""
    results = out / "results.json"
    if (out / "error.txt").exists() or not results.exists():
        why = (out / "error.txt").read_text(errors="replace")[-3000:] if (out / "error.txt").exists() else process_log[-3000:]
        return GradingError(f"otter run failed on {name}:\n{log[-1000:]}\n{why}")
    try:
        tests = json.loads(results.read_text())["tests"]
    except (ValueError, KeyError) as error:
        return GradingError(f"otter run wrote an unreadable results.json for {name} ({error}).")
    graded = [t for t in tests if t.get("max_score") is not None]
    return GradeReport({t["name"]: float(t["score"]) for t in graded}, {t["name"]: float(t["max_score"]) for t in graded}, log)


def grade_many(submissions: list[Path], autograder: Path, timeout_s: float = DEFAULT_TIMEOUT_S,
               stop_on_error: bool = False, on_done=None) -> list[GradeReport | GradingError]:
    """Grade submissions one after another in one process that imports Otter once (:mod:`labcore.course.otter_batch`).

    Returns, in the order given, each submission's :class:`GradeReport` or the :class:`GradingError` that says why it
    could not be graded (missing, unreadable, a failing cell under ``stop_on_error``, or longer than ``timeout_s``).
    A submission still running after ``timeout_s`` is stopped with its kernel (the process runs in its own session)
    and the rest are graded in a fresh process. ``on_done()`` is called once per submission as it is finished (a
    progress bar's ``update``).
    """
    import time

    autograder = Path(autograder).resolve()
    if not autograder.exists():
        raise FileNotFoundError(f"the autograder zip {autograder} does not exist; build it with `make assignments`.")
    _otter()
    submissions = [Path(s).resolve() for s in submissions]
    results: list[GradeReport | GradingError | None] = [
        None if s.exists() else GradingError(f"the submission {s} does not exist.") for s in submissions]
    for _ in range(sum(r is not None for r in results) if on_done is not None else 0):
        on_done()
    with tempfile.TemporaryDirectory(prefix="otter_batch_") as tmp:
        for attempt in range(len(submissions) + 1):
            pending = [i for i, r in enumerate(results) if r is None]
            if not pending:
                break
            out = Path(tmp) / f"batch{attempt}"
            command = [sys.executable, "-m", "labcore.course.otter_batch", str(autograder), str(out)]
            command += ["--debug"] if stop_on_error else []
            command += [str(submissions[i]) for i in pending]
            with open(Path(tmp) / f"batch{attempt}.log", "w+") as process_out:
                # a new session, so that a timeout also stops the kernel Otter starts (a grandchild)
                process = subprocess.Popen(command, stdout=process_out, stderr=subprocess.STDOUT, text=True,
                                           start_new_session=True, env={**os.environ, "PYTHONWARNINGS": "ignore"})
                stopped, finished = None, 0
                while process.poll() is None:
                    time.sleep(0.2)
                    started = [j for j in range(len(pending)) if (out / str(j) / "started").exists()]
                    if on_done is not None:  # a submission is finished when the next one starts
                        for _ in range(finished, max(0, len(started) - 1)):
                            on_done()
                        finished = max(finished, len(started) - 1)
                    if started and time.time() - (out / str(started[-1]) / "started").stat().st_mtime > timeout_s:
                        stopped = started[-1]
                        os.killpg(process.pid, signal.SIGKILL)
                        process.wait()
                process_out.seek(0)
                process_log = process_out.read()
            reached = [j for j in range(len(pending)) if (out / str(j) / "started").exists()]
            for j, i in enumerate(pending):
                name, folder = submissions[i].name, out / str(j)
                if j == stopped:
                    results[i] = GradingError(f"grading {name} took longer than {timeout_s:.0f} s and was stopped.")
                elif (folder / "results.json").exists() or (folder / "error.txt").exists():
                    results[i] = _report(name, folder, process_log)
                elif j in reached or not reached:  # the process died on it, or before grading anything
                    results[i] = GradingError(f"otter run failed on {name} (exit {process.returncode}):\n{process_log[-3000:]}")
                # otherwise not reached before a timeout stopped an earlier one: the next process grades it
            if on_done is not None:
                for _ in range(finished, sum(results[i] is not None for i in pending)):
                    on_done()
    return results


@dataclass
class TwoWayCheck:
    """The solution must earn every point, the untouched student version none, and still run to its end."""

    notebook: str
    solution: GradeReport | None
    """``None`` when only the student version was graded (``two_way_check(..., solution=False)``)."""
    student: GradeReport
    defects: list[str]

    def summary(self) -> str:
        solution = f"solution {self.solution.total:g}/{self.solution.possible:g}" if self.solution else "solution not graded here"
        rows = [f"{self.notebook}: {solution}, student as handed out {self.student.total:g}/{self.student.possible:g}"]
        rows += [f"  {q}: solution {self.solution.scores.get(q, float('nan')) if self.solution else float('nan'):g}, "
                 f"stub {self.student.scores.get(q, float('nan')):g} of {m:g}" for q, m in self.student.max_scores.items()]
        rows += [f"  DEFECT: {d}" for d in self.defects]
        return "\n".join(rows)


def two_way_check(notebook: Path, out_root: Path = ASSIGNMENTS_DIR, timeout_s: float = DEFAULT_TIMEOUT_S,
                  solution: bool = True) -> TwoWayCheck:
    """Build one notebook's assignment, grade its solution and its student version, list every defect.

    ``solution=False`` grades only the student version (every question must score 0 and the
    notebook must run to its end): the test suite does that for most lessons because it already
    executes every solution notebook, hidden-test cells included, under nbval.
    """
    notebook = Path(notebook)
    declared = questions(notebook)
    built = build(notebook, out_root)
    if solution:
        # the two gradings are independent subprocesses, mostly on one core each: run them side by side
        with ThreadPoolExecutor(max_workers=2) as pool:
            solution_job = pool.submit(grade, built.solution, built.autograder, timeout_s)
            student_job = pool.submit(grade, built.student, built.autograder, timeout_s, True)
            solution_result, student = solution_job.result(), student_job.result()
    else:
        solution_result, student = None, grade(built.student, built.autograder, timeout_s, True)
    graded = (solution_result or student).max_scores
    defects = []
    if set(graded) != set(declared):
        defects.append(f"graded questions {sorted(graded)} differ from those declared {sorted(declared)}")
    for q, points in graded.items():
        if solution_result is not None and solution_result.scores[q] < points:
            defects.append(f"{q}: the solution earns {solution_result.scores[q]:g} of {points:g} (a test fails on the solution)")
        if student.scores.get(q, 0.0) > 0:
            defects.append(f"{q}: the stub earns {student.scores[q]:g} of {points:g} (a test passes without an answer)")
    return TwoWayCheck(notebook.name, solution_result, student, defects)


def resolve_notebook(name: str, folder: Path = MASTERS_DIR) -> Path:
    """A lesson by its number or file name: ``"01"``, ``"01_likelihood_mismatch_and_regret"`` or a path."""
    path = Path(name)
    if path.suffix == ".ipynb" and path.exists():
        return path
    found = sorted(Path(folder).glob(f"{path.stem}*.ipynb"))
    if len(found) != 1:
        names = ", ".join(p.stem for p in master_notebooks(folder))
        raise ValueError(f"no single lesson matches {name!r}; lessons with graded questions: {names}.")
    return found[0]


def grade_submissions(notebook: Path, submissions: list[Path], out_csv: Path, out_root: Path = ASSIGNMENTS_DIR,
                      timeout_s: float = DEFAULT_TIMEOUT_S, workers: int | None = None) -> list[dict]:
    """Grade every submission of one lesson against its built autograder; write one CSV row per submission.

    Columns: ``submission``, one per question (points earned), ``total``, ``possible``,
    ``error`` (why a submission could not be graded; it then scores 0). Written to a
    temporary file and renamed, so a grade sheet is never half-written. ``workers`` gradings run
    side by side (default: one per CPU core; each batch is one Otter process that mostly keeps one core busy).
    """
    import csv

    from labcore.core.atomic import atomic_path

    notebook = Path(notebook)
    zips = sorted((Path(out_root).resolve() / notebook.stem / "autograder").glob("*.zip"))
    if not zips:
        raise FileNotFoundError(f"no autograder for {notebook.name} under {out_root}; run `make assignments` first.")
    declared = questions(notebook)

    def row_of(submission, result) -> dict:
        row = {"submission": Path(submission).name}
        if isinstance(result, GradeReport):
            row.update({q: result.scores.get(q, 0.0) for q in declared}, total=result.total, possible=result.possible, error="")
        else:
            lines = [line.strip() for line in str(result).splitlines() if line.strip()]
            reason = lines[0] + (f" ... {lines[-1]}" if len(lines) > 1 else "")
            row.update({q: 0.0 for q in declared}, total=0.0, possible=sum(declared.values()), error=reason)
        return row

    import threading

    from labcore.core.progress import tqdm

    submissions = list(submissions)
    workers = max(1, min(len(submissions), workers or os.cpu_count() or 1))
    batches = [submissions[k::workers] for k in range(workers)]  # one Otter process per batch, side by side
    lock = threading.Lock()
    with tqdm(total=len(submissions), desc=f"grading {notebook.name}", unit="submission") as bar:
        def done():
            with lock:
                bar.update(1)
        with ThreadPoolExecutor(max_workers=workers) as pool:
            graded = list(pool.map(lambda batch: grade_many(batch, zips[-1], timeout_s, on_done=done), batches))
    results = [None] * len(submissions)
    for k, batch_results in enumerate(graded):
        results[k::workers] = batch_results
    rows = [row_of(s, r) for s, r in zip(submissions, results)]
    for row in rows:
        print(f"{row['submission']}: {row['total']:g} / {row['possible']:g}" + (f"  ({row['error']})" if row["error"] else ""), flush=True)
    with atomic_path(out_csv) as tmp:
        with open(tmp, "w", newline="") as handle:
            writer = csv.DictWriter(handle, fieldnames=["submission", *declared, "total", "possible", "error"])
            writer.writeheader()
            writer.writerows(rows)
    return rows
