"""Grade several submissions against one autograder in one process, and several sets of answers in one kernel.

``otter run`` grades one submission per process, and starting it (importing Otter, nbconvert, pandas and the JSON
schema machinery) and shutting it down cost about a third of a short submission's grading. This module calls, for
each submission in turn, the very function ``otter run`` calls (``otter.run.main``), with the same options, so the
grades are Otter's own::

    python -m labcore.course.otter_batch AUTOGRADER OUT_DIR [--debug] SUBMISSION...

For the ``i``-th submission it writes into ``OUT_DIR/i/``: ``started`` (before grading, so that the caller can tell
which submission a timeout stopped), then Otter's ``results.json`` or, when grading raised (``--debug`` stops at a
failing cell), ``error.txt`` with the traceback; ``log.txt`` holds what Otter printed. Each submission's kernel writes
what the lesson makes into its own ``OUT_DIR/i/runs`` (``LAB_RUNS_DIR``). Timeouts are the caller's
(:func:`labcore.course.assignments.grade_many`): Otter has none.

:func:`score_answer_sets` scores many sets of answers to the same questions (the plausible wrong answers a test
suite tries) in one kernel, with Otter's own checker in Otter's grading mode, as the last cell ``otter run`` adds to a
submission does (``Checker.check`` on every test file of the autograder): the imports run once, then each set's
answer cells and the checks. Otter itself grades one notebook per kernel, one score per question, so it has no way
to do this; a caller that wants proof the two agree scores one set both ways (the lessons' grading test does).
"""

from __future__ import annotations

import contextlib
import json
import os
import sys
import tempfile
import traceback
import zipfile
from pathlib import Path

_MARK = "labcore-answer-set-scores:"

_CHECK_CELL = """\
from otter.execute import Checker as _Checker
from otter.nbmeta_config import NBMetadataConfig as _Config
_Checker.clear_results()
print({mark!r} + __import__("json").dumps({{_t.name: [round(_t.score, 5), round(_t.possible, 5)] for _t in (
    _Checker.check(_p, _Config(), global_env=globals()) for _p in sorted(__import__("glob").glob("tests/*.py")))}}))
"""


def grade_one(submission: Path, autograder: Path, out: Path, debug: bool) -> None:
    """Grade one submission with ``otter.run.main`` and leave its results (or its error) in ``out``."""
    from otter.run import main as otter_run

    out.mkdir(parents=True, exist_ok=True)
    (out / "started").touch()
    os.environ["LAB_RUNS_DIR"] = str(out / "runs")  # the kernel Otter starts inherits it
    here = os.getcwd()
    with open(out / "log.txt", "w") as log, contextlib.redirect_stdout(log), contextlib.redirect_stderr(log):
        try:
            os.chdir(submission.parent)  # where `otter run` would be started
            otter_run(str(submission), autograder=str(autograder), output_dir=str(out), no_logo=True, debug=debug)
        except Exception:  # noqa: BLE001 - any failure of one submission is that submission's result
            (out / "error.txt").write_text(traceback.format_exc())
        finally:
            os.chdir(here)


def score_answer_sets(autograder: Path, preamble: list[str], answer_sets: list[list[str]],
                      timeout_s: float = 900) -> list[dict[str, tuple[float, float]]]:
    """Score each set of answer cells against ``autograder``'s tests, in one kernel, with Otter's checker.

    ``preamble``: code cells run once first (a lesson's imports); ``answer_sets[i]``: the code cells of set ``i``,
    which must define every graded function anew (a stub where the set has no answer), since the kernel is shared.
    Returns per set ``{test name: (score, possible)}``, rounded as Otter's ``results.json`` rounds them.
    ``timeout_s`` bounds each cell.
    """
    import nbformat
    from nbclient import NotebookClient

    with tempfile.TemporaryDirectory(prefix="answer_sets_") as tmp:
        with zipfile.ZipFile(autograder) as archive:
            archive.extractall(tmp)  # tests/ as the checks find them, beside the kernel's working folder
        init = 'from otter import Notebook as _Notebook\n_Notebook.init_grading_mode("tests")'
        cells = [init, *preamble]
        for answers in answer_sets:
            cells += [*answers, _CHECK_CELL.format(mark=_MARK)]
        nb = nbformat.v4.new_notebook(cells=[nbformat.v4.new_code_cell(c) for c in cells])
        env = {**os.environ, "LAB_RUNS_DIR": str(Path(tmp) / "runs"), "PYTHONWARNINGS": "ignore"}
        client = NotebookClient(nb, timeout=timeout_s, kernel_name="python3", allow_errors=True,
                                resources={"metadata": {"path": tmp}})
        client.execute(env=env)
    scores = []
    for cell in nb.cells:
        for output in cell.get("outputs", []):
            for line in output.get("text", "").splitlines():
                if line.startswith(_MARK):
                    scores.append({k: tuple(v) for k, v in json.loads(line[len(_MARK):]).items()})
    if len(scores) != len(answer_sets):
        errors = [o for c in nb.cells for o in c.get("outputs", []) if o.get("output_type") == "error"]
        raise RuntimeError(f"scored {len(scores)} of {len(answer_sets)} answer sets; errors: "
                           + "; ".join(f"{e['ename']}: {e['evalue']}" for e in errors)[:2000])
    return scores


def main(argv: list[str]) -> None:
    debug = "--debug" in argv
    args = [a for a in argv if a != "--debug"]
    if len(args) < 3:
        raise SystemExit("usage: python -m labcore.course.otter_batch AUTOGRADER OUT_DIR [--debug] SUBMISSION...")
    autograder, out_dir, submissions = Path(args[0]).resolve(), Path(args[1]).resolve(), [Path(a).resolve() for a in args[2:]]
    import otter.run  # noqa: F401 - imported once, before the first submission's clock starts

    for i, submission in enumerate(submissions):
        grade_one(submission, autograder, out_dir / str(i), debug)


if __name__ == "__main__":
    main(sys.argv[1:])
