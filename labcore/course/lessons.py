"""The lessons a student reads, generated from the Otter masters.

Each lesson has one source, its master in ``notebooks/masters/`` (Otter Assign's format: an ``ASSIGNMENT CONFIG``
cell, ``BEGIN QUESTION`` / ``BEGIN SOLUTION`` / ``BEGIN TESTS`` blocks as fenced ``otter`` cells, test cells that open
with ``# BEGIN TEST CONFIG``). Teachers build the graded versions from the masters
(:mod:`labcore.course.assignments`); :func:`lesson_from_master` makes the lesson in ``notebooks/`` that ``make lab``
opens: the same story and code with the grading machinery taken out (the fences, the test cells, the solution-marker
comments), the worked solutions kept. ``python -m labcore lessons`` writes them and ``--check`` says which lesson
differs from its master; the test suite runs the check, so the two cannot drift apart.

Written here because Otter makes the student and autograder versions only: a clean reading copy with the solutions
in place is not one of its outputs.
"""

from __future__ import annotations

import copy
import re
from pathlib import Path

import nbformat

from labcore.core.atomic import write_text_atomic
from labcore.core.paths import REPO_ROOT

LESSONS_DIR = REPO_ROOT / "notebooks"
"""The lessons (committed executed in the ``lab`` profile; nbval runs them)."""
MASTERS_DIR = LESSONS_DIR / "masters"
"""Their Otter masters (committed without outputs: the single source of each lesson's text and code)."""

_MARKER_LINE = re.compile(r"^\s*#\s*(BEGIN|END) SOLUTION\s*$")
_BLOCKS_DROPPED = ("TESTS", "PROMPT")


def _is_fence(cell) -> bool:
    return cell.cell_type == "markdown" and cell.source.strip().startswith("```otter")


def otter_text(cell) -> str:
    """What a fenced ``otter`` markdown cell says inside its fence (``"# BEGIN QUESTION\nname: q1"``); any other
    cell's stripped source."""
    text = cell.source.strip()
    if _is_fence(cell):
        text = text[len("```otter"):].strip()
        if text.endswith("```"):
            text = text[:-3].strip()
    return text


def otter_directive(cell) -> str | None:
    """The directive of a fenced ``otter`` markdown cell (``"# BEGIN QUESTION"``, ``"# END TESTS"``, ...), else None."""
    if not _is_fence(cell):
        return None
    lines = otter_text(cell).splitlines()
    return lines[0].strip() if lines else ""


def is_test_cell(cell) -> bool:
    """Whether a code cell is an Otter test case (it opens with a ``# BEGIN TEST CONFIG`` docstring)."""
    return cell.cell_type == "code" and cell.source.lstrip().startswith('""" # BEGIN TEST CONFIG')


def lesson_from_master(master: nbformat.NotebookNode) -> nbformat.NotebookNode:
    """The reading copy of a master: every cell but the Otter fences, the cells inside ``BEGIN TESTS`` /
    ``BEGIN PROMPT`` blocks and stray test cells; ``# BEGIN SOLUTION`` / ``# END SOLUTION`` comment lines removed from
    the code. The cells kept are copied with their outputs, so an executed master gives an executed lesson."""
    lesson = copy.deepcopy(master)
    kept, inside = [], None
    for cell in lesson.cells:
        directive = otter_directive(cell)
        if directive is not None:
            for block in _BLOCKS_DROPPED:
                if directive == f"# BEGIN {block}":
                    inside = block
                elif directive == f"# END {block}":
                    inside = None
            continue
        if inside or is_test_cell(cell):
            continue
        if cell.cell_type == "code":
            cell.source = "\n".join(line for line in cell.source.split("\n") if not _MARKER_LINE.match(line))
        kept.append(cell)
    if inside:
        raise ValueError(f"a BEGIN {inside} block of the master is never closed: add its '# END {inside}' cell.")
    lesson.cells = kept
    lesson.metadata.pop("otter", None)
    return lesson


def _sources(nb) -> list[tuple[str, str]]:
    return [(c.cell_type, c.source) for c in nb.cells]


def _codes(nb) -> list[str]:
    return [c.source for c in nb.cells if c.cell_type == "code"]


def masters(folder: Path = MASTERS_DIR) -> list[Path]:
    """Every master, in lesson order."""
    return sorted(Path(folder).glob("[0-9][0-9]_*.ipynb"))


def stale_lessons(masters_dir: Path = MASTERS_DIR, lessons_dir: Path = LESSONS_DIR) -> dict[str, str]:
    """``{lesson file: what differs}`` for every lesson whose cells are not those its master gives (or that is missing,
    or has no master)."""
    problems = {}
    found = {p.name for p in masters(masters_dir)}
    for path in masters(masters_dir):
        target = Path(lessons_dir) / path.name
        if not target.exists():
            problems[path.name] = "missing: run `python -m labcore lessons`"
            continue
        want, have = _sources(lesson_from_master(nbformat.read(path, 4))), _sources(nbformat.read(target, 4))
        if want != have:
            first = next((i for i, (a, b) in enumerate(zip(want, have)) if a != b), min(len(want), len(have)))
            problems[path.name] = (f"cell {first} differs from its master's (the lesson has {len(have)} cells, the master "
                                   f"gives {len(want)}): edit the master, then run `python -m labcore lessons`")
    for path in sorted(Path(lessons_dir).glob("[0-9][0-9]_*.ipynb")):
        if path.name not in found:
            problems[path.name] = f"has no master in {Path(masters_dir).name}/: lessons are generated, add its master there"
    return problems


def write_lessons(masters_dir: Path = MASTERS_DIR, lessons_dir: Path = LESSONS_DIR, only: list[str] | None = None) -> dict[str, str]:
    """Write each lesson from its master; ``{lesson file: what happened}``.

    A lesson whose code cells are unchanged keeps its outputs (only its text changed, so its committed run still
    stands); one whose code changed is written unexecuted, to be executed in the ``lab`` profile before committing.
    """
    done = {}
    for path in masters(masters_dir):
        if only and not any(path.name.startswith(name) for name in only):
            continue
        lesson = lesson_from_master(nbformat.read(path, 4))
        target = Path(lessons_dir) / path.name
        old = nbformat.read(target, 4) if target.exists() else None
        if old is not None and _sources(old) == _sources(lesson):
            done[path.name] = "unchanged"
            continue
        if old is not None and _codes(old) == _codes(lesson):
            outputs = iter([c for c in old.cells if c.cell_type == "code"])
            for cell in lesson.cells:
                if cell.cell_type == "code":
                    previous = next(outputs)
                    cell.outputs, cell.execution_count = previous.outputs, previous.execution_count
                    cell.metadata = previous.metadata
            lesson.metadata = old.metadata
            done[path.name] = "text updated, outputs kept (its code is unchanged)"
        else:
            done[path.name] = ("written unexecuted (its code changed): execute it, e.g. MUJOCO_GL=egl LAB_PROFILE=lab "
                               f"jupyter nbconvert --to notebook --execute --inplace notebooks/{path.name}")
        nbformat.validate(lesson)
        write_text_atomic(target, nbformat.writes(lesson) + "\n")
    return done
