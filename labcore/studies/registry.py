"""Every study the command line runs, by name, behind one interface (``python -m labcore sweep NAME``).

A :class:`Study` is its grid of cells for a profile (``cells``), the cells of it to run now (``to_run``; the runner
adds the cells they read) and the merge of the finished cells into the study's result (``merge``). The command line
looks the name up in :data:`STUDIES` and does the same for every study: plan, run what is missing, merge, write.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from labcore.sweep.runner import Cell, Sweep


@dataclass(frozen=True)
class Selection:
    """What one run picks out of a study (``None``: everything the study plans)."""

    tasks: tuple[str, ...] | None = None
    """Tasks: run only these now (the DPO pipeline: the tasks that make its grid; the policy-label studies plan only these)."""
    methods: tuple[str, ...] | None = None
    """Run only these methods' cells now."""
    training_seeds: tuple[int, ...] | None = None
    """Run only these training seeds' cells now."""
    datasets: tuple[str, ...] | None = None
    """The policy-label studies: run only these datasets' cells now."""
    max_cells: int | None = None
    """The policy-label studies: run at most this many missing cells now."""
    seed: int = 0
    """The DPO pipeline's seed (part of its grid)."""
    draws: int = 4
    """The check study's number of draw cells."""
    partial: bool = False
    """Merge the cells done so far even when others are missing (the record says it is incomplete and lists them)."""

    @property
    def narrowed(self) -> bool:
        """Whether the selection picks some cells rather than all of them."""
        return bool(self.tasks or self.methods or self.training_seeds is not None or self.datasets)


class Incomplete(Exception):
    """The study has cells still to run, so there is nothing to merge yet; the message says how to go on."""


def _same(out: Path, profile: str) -> Path:
    return out


def _no_storage(profile: str) -> Path | None:
    return None


def _all(sweep: Sweep, selection: Selection) -> list[Cell]:
    return list(sweep.cells)


@dataclass(frozen=True)
class Study:
    """One study as the command line runs it."""

    name: str
    """The name on the command line (``python -m labcore sweep NAME``)."""
    help: str
    """One line for ``--help``: what the study is and which notebook reads it."""
    cells: Callable[[str, Selection], list[Cell]]
    """``cells(profile, selection)``: the study's grid."""
    merge: Callable[[str, Selection, Sweep], dict]
    """``merge(profile, selection, sweep)``: the study's result from the finished cells (raises :class:`Incomplete`)."""
    summary: Callable[[dict], str]
    """What to print about a merged result."""
    to_run: Callable[[Sweep, Selection], list[Cell]] = _all
    """``to_run(sweep, selection)``: the cells to run now (default: all; those already done are skipped)."""
    folder: Callable[[Path, str], Path] = _same
    """Where the cell files go, from ``--out`` and the profile."""
    storage: Callable[[str], Path | None] = _no_storage
    """The artefacts' folder when ``--storage`` is not given (``None``: the runner's, ``OUT/artefacts``)."""


# --- the studies ---------------------------------------------------------------------------------------------------

def _check_cells(profile: str, sel: Selection) -> list[Cell]:
    from labcore.sweep import check

    return check.cells(draws=sel.draws)


def _check_merge(profile: str, sel: Selection, sweep: Sweep) -> dict:
    from labcore.sweep import check

    return check.merge(sweep.records())


def _label_scale(name: str, profile: str):
    from labcore.studies import policy_label

    if name == "ppl-lift":
        from labcore.studies.lift import LABEL_STUDY_SCALES

        return LABEL_STUDY_SCALES[profile]
    return policy_label.SCALES[profile]


def _label_study(name: str, help: str) -> Study:
    from labcore.core.paths import runs_dir

    def cells(profile, sel):
        from labcore.studies.policy_label import sweep_cells

        return sweep_cells(profile, _label_scale(name, profile), sel.tasks)

    def to_run(sweep, sel):
        from labcore.studies.policy_label import cells_to_run

        return cells_to_run(sweep, sel.methods, sel.training_seeds, sel.datasets, sel.max_cells, f"{name} ({sweep.out.name})")

    def merge(profile, sel, sweep):
        from labcore.studies.policy_label import merge_cells

        return merge_cells(profile, _label_scale(name, profile), sel.tasks, sweep.out.parent, name)

    def summary(r):
        missing = r["missing_cells"]
        return f"{r['cells_done']} of {r['cells_planned']} cells done" + (
            f"; missing {len(missing)}: {', '.join(missing[:5])}" + (" ..." if len(missing) > 5 else "") if missing else "")

    return Study(name, help, cells, merge, summary, to_run, folder=lambda out, profile: out / profile,
                 storage=lambda profile: runs_dir("sweeps", name, profile))


def _online_cells(profile: str, sel: Selection) -> list[Cell]:
    from labcore.studies.equal_feedback import cells

    return cells(profile)


def _online_to_run(sweep: Sweep, sel: Selection) -> list[Cell]:
    from labcore.studies.equal_feedback import select_cells

    if sel.partial and not sel.narrowed:
        return []  # --partial alone merges what is done and starts nothing (the rest can take hours)
    return select_cells(sweep.cells, sel.tasks, sel.methods, sel.training_seeds)


def _online_merge(profile: str, sel: Selection, sweep: Sweep) -> dict:
    from labcore.studies.equal_feedback import merge

    records = sweep.records()
    missing = [c.key for c in sweep.cells if c.key not in records]
    if missing and not sel.partial:
        raise Incomplete(f"online: {len(records)} of {len(sweep.cells)} cells done; {len(missing)} still to run (the same command "
                         "without --task / --methods / --training-seeds runs them; --partial merges what is done)")
    return merge(profile, records, partial=sel.partial)


def _online_summary(r: dict) -> str:
    lines = [] if r["complete"] else [f"online: merged {r['cells_done']} of {r['cells_planned']} cells"]
    return "\n".join(lines + [f"{task}: " + ", ".join(f"{name} {m['success_rate']:.1%}" for name, m in entry["methods"].items())
                              for task, entry in r["tasks"].items()])


def _dpo_env_ids(name: str, tasks) -> list[str]:
    if name == "robosuite-dpo":
        if tasks and list(tasks) != ["Lift"]:
            raise ValueError("robosuite-dpo runs on Lift only; leave out --task.")
        return ["robosuite/Lift"]
    if not tasks:
        raise ValueError("metaworld-dpo needs --task, e.g. --task bin-picking-v3 (several tasks make one grid).")
    return [t if t.startswith("metaworld/") else f"metaworld/{t}" for t in tasks]


def _dpo_study(name: str, help: str) -> Study:
    def cells(profile, sel):
        from labcore.studies import dpo_cells

        return [c for env_id in _dpo_env_ids(name, sel.tasks) for c in dpo_cells.cells(name, env_id, profile, sel.seed)]

    def merge(profile, sel, sweep):
        from labcore.studies import dpo_cells

        records = sweep.records()
        merged = {env_id: dpo_cells.merge(name, env_id, profile, sel.seed, records) for env_id in _dpo_env_ids(name, sel.tasks)}
        return next(iter(merged.values())) if len(merged) == 1 else {"experiment": name, "tasks": merged}

    def summary(r):
        tasks = r["tasks"] if "tasks" in r else {r.get("env_id", name): r}
        return "\n".join(f"{env_id}: " + ", ".join(f"{m} {e['success_rate']:.1%}" for m, e in rec["methods"].items())
                         for env_id, rec in tasks.items())

    return Study(name, help, cells, merge, summary)


STUDIES: dict[str, Study] = {s.name: s for s in (
    _label_study("ppl-study", "PPL vs CPL on regret labels with labelled behaviour policies (notebook 04; cells under OUT/<profile>/, "
                              "assets/results/ppl_study is the committed folder)"),
    _label_study("ppl-lift", "the same study on Robosuite Lift (notebook 05; assets/results/ppl_lift is the committed folder)"),
    _dpo_study("metaworld-dpo", "the course report's DPO pipeline on Meta-World (notebook 03): a reference cell, then one cell per method"),
    _dpo_study("robosuite-dpo", "the same pipeline on Robosuite Lift (notebook 05)"),
    Study("online", "PEBBLE vs online PPL / CPL at equal feedback (notebook 07; one cell per task, method and seed)",
          _online_cells, _online_merge, _online_summary, _online_to_run),
    Study("check", "a seconds-long study to try a cluster", _check_cells, _check_merge,
          lambda r: f"check study: total {r['total']:.6f} over {len(r['draws'])} draws"),
)}
"""The studies by name, in the order ``--help`` lists them."""


def study(name: str) -> Study:
    """The study called ``name``, or an error listing the studies there are."""
    if name not in STUDIES:
        raise ValueError(f"unknown study {name!r}; available: {', '.join(STUDIES)}.")
    return STUDIES[name]
