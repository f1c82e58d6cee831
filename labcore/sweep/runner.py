"""Studies as grids of cells, run in this process or on a Ray cluster, resumable cell by cell.

    python -m labcore sweep STUDY --profile P --out DIR [--ray ADDRESS] [--retries N] [--storage DIR]

A study is a list of :class:`Cell` s: a pure function of a JSON config (which
holds every seed) and of the results of the cells it names as ``inputs``.
Each finished cell's result is written atomically as its own JSON file under
the run folder (``--out``); large artefacts a cell makes for the cells after it
(datasets, checkpoints) go to a folder of their own under ``--storage``. A
re-run skips every cell whose file holds the expected hash (of its function,
config and inputs' hashes) and says how many it skipped; a damaged file (a
truncated JSON) counts as missing and the cell is recomputed.

A hash of configs cannot see the code or the machine, and on a new machine the
artefacts are made again (the results were committed, the datasets were not):
a checkpoint trained again by changed code, or by the same code on another
CPU, can differ in its last bits, and a policy evaluated from it can succeed
on one goal more or less. So each result file also records what its inputs'
results were when it ran (``sweep.input_results``: their
:func:`result_fingerprint`, i.e. everything but timings and bookkeeping), and
a result is current only while its inputs' results still match. When a cell is
made again and comes out different, the cells computed from its old result are
stale and are computed again, in the same run; a file from before these
fingerprints existed is taken to have been computed from the inputs' results
found beside it, and is stamped so before anything is recomputed. An artefact
folder carries its result's fingerprint too, so a folder left by another run
is not mistaken for the one its result file describes.

Ray does the scheduling on a cluster; what it does not do, and this module
does, is decide which cells of a grid are already done, retry a cell that
raised (``--retries``) while the others go on, write each result exactly once
from the driver (so a killed driver leaves no partial file), and hand a study
its merge. Without ``--ray`` nothing of Ray is imported: cells run one after
the other in this process. With ``--ray auto`` or ``--ray HOST:PORT`` the cells
go to that cluster as tasks of one CPU each; a worker that dies is retried by
Ray, a cell that raises is resubmitted by the driver.

Artefacts travel as files: on one machine (in-process, or a local cluster) the
storage folder is local; on a cluster of several machines ``--storage`` must
name a folder every node can read and write (a network file system). Ray's
object store is not used for them.
"""

from __future__ import annotations

import contextlib
import hashlib
import importlib
import json
import os
import shutil
import sys
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from labcore.core.atomic import write_json_atomic, write_text_atomic

RAY_ENV = {"RAY_USAGE_STATS_ENABLED": "0", "RAY_AUTH_MODE": "disabled"}
"""Set before Ray is imported: no usage statistics sent, no auth token written under ``~/.ray`` that a later local cluster would trip on."""


@dataclass(frozen=True)
class Cell:
    """One unit of a study: ``function(config, context) -> dict`` with its inputs."""

    key: str
    """Unique name in the study, e.g. ``bin-picking-v3/homogeneous/cpl/seed0``."""
    function: str
    """``module:function``, imported by name where the cell runs (a Ray worker included)."""
    config: dict
    """JSON-serialisable arguments, seeds included: the cell is a pure function of this and its inputs."""
    inputs: tuple[str, ...] = ()
    """Keys of the cells whose results (and artefacts) this one reads; they come earlier in the study's list."""
    file: str | None = None
    """Result file relative to the run folder (default ``cells/<key>.json``, ``/`` replaced by ``__``)."""
    cell_hash: str | None = None
    """The hash a finished file must carry; by default :func:`content_hash` of function, config and inputs' hashes."""
    hash_field: str = "cell_hash"
    """Field of the result file that holds the hash (a study may keep its own name for it)."""
    artefacts: bool = False
    """Whether the cell writes artefacts (its ``context.artefact_dir``) that later cells read."""
    on_demand: bool = False
    """Computed only when a cell that reads it has to run (its result is not part of the study's merge, e.g. a dataset)."""

    @property
    def result_file(self) -> str:
        return self.file or f"cells/{safe_name(self.key)}.json"


def safe_name(key: str) -> str:
    return key.replace("/", "__")


HASHED_AS = {
    "labcore.studies.dpo_cells": "labcore.dpo_sweep",
    "labcore.studies.equal_feedback": "labcore.online_study",
    "labcore.studies.policy_label": "labcore.policy_label_study",
    "labcore.sweep.check": "labcore.sweep_check",
}
"""Modules of cell functions that moved into subpackages, by the module name their cells were hashed under. A move
changes where a function is imported from, not what it computes, so the hash keeps the old name and every committed
cell stays current (``tests/test_cell_hashes.py`` recomputes them all)."""


def hashed_name(function: str) -> str:
    """``module:function`` as the cell hash names it: the module before the move of :data:`HASHED_AS`."""
    module, _, name = function.partition(":")
    return f"{HASHED_AS.get(module, module)}:{name}"


def content_hash(function: str, config: dict, input_hashes: list[str]) -> str:
    """sha256 (16 hex digits) of the cell's function, its config and its inputs' hashes, in a canonical JSON form."""
    text = json.dumps({"function": hashed_name(function), "config": config, "inputs": input_hashes}, sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


RUNNER_FIELDS = ("sweep",)
"""Fields of a result file that the runner writes (bookkeeping, not part of what the cell computed)."""
UNKNOWN_INPUT = "unknown"
"""Stands for an input result nobody recorded; it matches no fingerprint, so the cell that read it is computed again."""
ARTEFACT_FINGERPRINT = ".result_fingerprint"
"""File in an artefact folder naming the fingerprint of the result it was made with."""


def _input_results(record: dict) -> dict | None:
    """What a record says its inputs' results were (``None``: a file from before input fingerprints)."""
    return (record.get("sweep") or {}).get("input_results")


def _without_timings(value):
    """``value`` without dictionary entries whose key ends in ``_s`` (seconds: they differ between runs of the same computation)."""
    if isinstance(value, dict):
        return {k: _without_timings(v) for k, v in value.items() if not (isinstance(k, str) and k.endswith("_s"))}
    if isinstance(value, list):
        return [_without_timings(v) for v in value]
    return value


FINGERPRINT_DIGITS = 12
"""Significant digits a float keeps in a result's fingerprint. A sum taken in another order (numpy's ``corrcoef`` on
another BLAS or thread count) changes a value's last bits, not its twelfth digit; a cell that reproduces its numbers
to these digits has reproduced its result, and the cells computed from it stay current."""
ROUNDED = f"r{FINGERPRINT_DIGITS}:"
"""Prefix of a fingerprint of rounded floats; a stamp without it is an exact fingerprint from before rounding."""


def _rounded(value):
    """``value`` with every float rounded to :data:`FINGERPRINT_DIGITS` significant digits (ints and bools untouched)."""
    if isinstance(value, float):
        return float(f"{value:.{FINGERPRINT_DIGITS}g}")
    if isinstance(value, dict):
        return {k: _rounded(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_rounded(v) for v in value]
    return value


def _kept(record: dict, hash_field: str) -> dict:
    return _without_timings({k: v for k, v in record.items() if k not in RUNNER_FIELDS and k != hash_field})


def result_fingerprint(record: dict, hash_field: str = "cell_hash") -> str:
    """``r12:`` and sha256 (16 hex digits) of what a cell computed: its result without the runner's fields, its hash
    field and its timings (keys ending in ``_s``), floats rounded to :data:`FINGERPRINT_DIGITS` significant digits.
    Two runs of a cell agree on it exactly when their numbers agree to those digits."""
    text = json.dumps(_rounded(_kept(record, hash_field)), sort_keys=True)
    return ROUNDED + hashlib.sha256(text.encode()).hexdigest()[:16]


def exact_fingerprint(record: dict, hash_field: str = "cell_hash") -> str:
    """The fingerprint of result files stamped before floats were rounded (16 hex digits, every bit counts)."""
    text = json.dumps(_kept(record, hash_field), sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def fingerprint_matches(stamp: str, record: dict, hash_field: str = "cell_hash") -> bool:
    """Whether ``record`` is the result a stored ``stamp`` names: rounded stamps compare rounded, earlier ones exactly
    (a file stamped before rounding existed is never taken for more than it vouched for)."""
    if stamp.startswith(ROUNDED):
        return stamp == result_fingerprint(record, hash_field)
    return stamp == exact_fingerprint(record, hash_field)


def resolve_hashes(cells: list[Cell]) -> dict[str, str]:
    """Every cell's expected hash, checking that keys are unique and inputs come first."""
    hashes: dict[str, str] = {}
    for cell in cells:
        if cell.key in hashes:
            raise ValueError(f"two cells share the key {cell.key!r}.")
        missing = [k for k in cell.inputs if k not in hashes]
        if missing:
            raise ValueError(f"cell {cell.key!r} reads {missing}, which are not earlier in the study.")
        hashes[cell.key] = cell.cell_hash or content_hash(cell.function, cell.config, [hashes[k] for k in cell.inputs])
    return hashes


@dataclass
class CellContext:
    """What a running cell is given besides its config."""

    inputs: dict[str, dict]
    """Input key -> its result record."""
    input_dirs: dict[str, Path]
    """Input key -> its artefact folder."""
    artefact_dir: Path | None
    """Where this cell writes its artefacts (an empty temporary folder, renamed into place when the cell succeeds)."""
    workers: int | None = None
    """Worker processes the cell may use for rollouts (not part of its hash: results do not depend on it)."""
    progress: bool = False


def load_function(path: str) -> Callable:
    module, _, name = path.partition(":")
    if not module or not name:
        raise ValueError(f"a cell function is 'module:function'; got {path!r}.")
    return getattr(importlib.import_module(module), name)


CELL_THREADS = 1
"""Threads every math library's pool gets while a cell runs, in this process and on Ray alike (where a task has one
CPU): a cell's floating-point results are bit for bit the same only for the same thread counts, since torch, OpenMP and
BLAS split their sums over their threads."""
THREADS_FIELD = "_labcore_threads"
"""Where :func:`execute_cell` hands the driver the thread pools the cell ran with (kept in ``record["sweep"]``)."""


def thread_pools() -> dict:
    """torch's intra-op threads and every native thread pool loaded in this process (threadpoolctl's view:
    ``"<user_api>/<internal_api>"`` -> threads), for a cell's record."""
    from threadpoolctl import threadpool_info

    torch = sys.modules.get("torch")
    pools: dict[str, int] = {}
    for pool in threadpool_info():
        name = f"{pool['user_api']}/{pool['internal_api']}"
        pools[name] = max(pools.get(name, 0), int(pool["num_threads"]))
    return {"torch": None if torch is None else int(torch.get_num_threads()), "pools": dict(sorted(pools.items()))}


@contextlib.contextmanager
def cell_threads(threads: int = CELL_THREADS):
    """Every math library's thread pool limited to ``threads`` for the block, then put back.

    threadpoolctl limits the pools of the libraries loaded when the block starts, so torch and numpy (which load the
    OpenMP and BLAS runtimes the lab uses) are imported first; torch's own intra-op count is set beside them.
    """
    import numpy  # noqa: F401  (loads its BLAS, so that its pool is limited too)
    import torch
    from threadpoolctl import threadpool_limits

    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        with threadpool_limits(limits=threads):
            yield
    finally:
        torch.set_num_threads(before)


def execute_cell(function: str, config: dict, inputs: dict[str, dict], input_dirs: dict[str, str], artefact_dir: str | None,
                 workers: int | None, progress: bool) -> dict:
    """Run one cell (in this process or as a Ray task): artefacts go to a fresh temporary folder renamed on success."""
    tmp = None
    if artefact_dir is not None:
        tmp = Path(f"{artefact_dir}.tmp")
        shutil.rmtree(tmp, ignore_errors=True)  # what a killed earlier attempt left
        tmp.mkdir(parents=True)
    context = CellContext(inputs, {k: Path(v) for k, v in input_dirs.items()}, tmp, workers, progress)
    try:
        with cell_threads(CELL_THREADS):
            result = load_function(function)(config, context)
            pools = thread_pools()  # at the end: a library the cell loaded itself shows what it ran with
    except BaseException:
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)
        raise
    if not isinstance(result, dict):
        raise TypeError(f"cell function {function} returned {type(result).__name__}, not a dict.")
    result = dict(result, **{THREADS_FIELD: pools})
    if tmp is not None:
        final = Path(artefact_dir)
        shutil.rmtree(final, ignore_errors=True)
        os.replace(tmp, final)
    return result


def read_record(path: Path, expected_hash: str, hash_field: str) -> dict | None:
    """A finished result with the expected hash, or ``None`` (missing, damaged or stale files are recomputed)."""
    try:
        record = json.loads(Path(path).read_text())
    except (FileNotFoundError, json.JSONDecodeError, UnicodeDecodeError):
        return None
    return record if isinstance(record, dict) and record.get(hash_field) == expected_hash else None


@dataclass
class SweepReport:
    """What one run of a sweep did."""

    cells: int
    skipped: list[str] = field(default_factory=list)
    """Finished in an earlier run (file present and current)."""
    ran: list[str] = field(default_factory=list)
    failed: dict[str, str] = field(default_factory=dict)
    """Key -> traceback of its last attempt."""
    not_run: list[str] = field(default_factory=list)
    """Cells not attempted because an input failed."""
    attempts: dict[str, int] = field(default_factory=dict)
    requeued: dict[str, int] = field(default_factory=dict)
    """Key -> how often the cell went stale during this run (an input came out different) and was put back."""
    seconds: float = 0.0

    @property
    def complete(self) -> bool:
        return not self.failed and not self.not_run


class Sweep:
    """Where a study's results and artefacts live, and which of its cells are done."""

    def __init__(self, cells: list[Cell], out: str | os.PathLike, storage: str | os.PathLike | None = None):
        self.cells = list(cells)
        self.by_key = {c.key: c for c in self.cells}
        self.hashes = resolve_hashes(self.cells)
        self.out = Path(out)
        self.storage = Path(storage) if storage is not None else self.out / "artefacts"

    def path(self, cell: Cell) -> Path:
        return self.out / cell.result_file

    def artefact_dir(self, cell: Cell) -> Path | None:
        return self.storage / f"{safe_name(cell.key)}-{self.hashes[cell.key]}" if cell.artefacts else None

    def _stored(self, key: str) -> dict | None:
        """The file's record if it carries the expected hash, current inputs or not."""
        cell = self.by_key[key]
        return read_record(self.path(cell), self.hashes[key], cell.hash_field)

    def fingerprint(self, key: str, record: dict | None = None) -> str | None:
        record = self.record(key) if record is None else record
        return None if record is None else result_fingerprint(record, self.by_key[key].hash_field)

    def input_fingerprints(self, cell: Cell) -> dict[str, str | None]:
        """Input key -> the fingerprint of its current result (``None``: it has none)."""
        return {k: self.fingerprint(k) for k in cell.inputs}

    def record(self, key: str) -> dict | None:
        """The cell's finished record, or ``None`` when it is missing, damaged, of another hash, or stale: computed from
        an input result that has since been made again differently, or reading an input that is itself stale. An input
        whose file is missing or damaged decides nothing until it has been made again."""
        record = self._stored(key)
        if record is None:
            return None
        used = _input_results(record) or {}
        for k in self.by_key[key].inputs:
            now = self.record(k)
            if now is None:
                if self._stored(k) is not None:  # the input is there but stale: so is everything computed from it
                    return None
            elif used.get(k) is not None and not fingerprint_matches(used[k], now, self.by_key[k].hash_field):
                return None
        return record

    def stale(self, key: str) -> bool:
        """Whether the file holds a record of the right hash whose inputs' results have changed since."""
        return self._stored(key) is not None and self.record(key) is None

    def adopt_unstamped(self) -> list[str]:
        """Stamp records written before input fingerprints existed with their inputs' current fingerprints (the results
        they were computed from, as far as anyone can tell), so that a later change of an input makes them stale. An
        input without a record is left out of the stamp (unknown); :meth:`finish` fills it in if that input is made."""
        stamped = []
        for cell in self.cells:
            record = self._stored(cell.key)
            if record is None or not cell.inputs or _input_results(record) is not None:
                continue
            used = {k: v for k, v in self.input_fingerprints(cell).items() if v is not None}
            if not used:
                continue
            record["sweep"] = dict(record.get("sweep") or {}, input_results=used)
            write_json_atomic(self.path(cell), record)
            stamped.append(cell.key)
        return stamped

    def restamp(self, earlier: dict[str, list[dict]] | None = None) -> list[str]:
        """Re-express the exact stamps (written before floats were rounded) as rounded fingerprints of the records they
        name, wherever that record is known: the input's file as it is (whatever cell hash it carries: the stamp vouches
        for its content), or one of ``earlier[key]`` (records of that input replaced since, e.g. from the repository's
        history). The identity is the same, written the new way, so a remade input equal to it in every digit the
        fingerprint keeps leaves the reader current, and one that differs still makes it stale. Returns the keys of the
        files rewritten."""
        earlier = earlier or {}
        known: dict[str, dict[str, str]] = {}  # input key -> exact fingerprint -> rounded fingerprint of the same record
        for key, cell in self.by_key.items():
            try:
                raw = json.loads(self.path(cell).read_text())
            except (FileNotFoundError, json.JSONDecodeError, UnicodeDecodeError):
                raw = None
            for record in ([raw] if isinstance(raw, dict) else []) + list(earlier.get(key, [])):
                known.setdefault(key, {})[exact_fingerprint(record, cell.hash_field)] = result_fingerprint(record, cell.hash_field)
        changed = []
        for cell in self.cells:
            stored = self._stored(cell.key)
            used = None if stored is None else _input_results(stored)
            if not used:
                continue
            new = {k: known.get(k, {}).get(stamp, stamp) if isinstance(stamp, str) and not stamp.startswith(ROUNDED) else stamp
                   for k, stamp in used.items()}
            if new != used:
                stored["sweep"] = dict(stored["sweep"], input_results=new)
                write_json_atomic(self.path(cell), stored)
                changed.append(cell.key)
        return changed

    def artefacts_present(self, cell: Cell) -> bool:
        """The cell's artefact folder exists and was made with the result its file holds (a folder without a
        fingerprint, from before they were written, is taken as it is)."""
        folder = self.artefact_dir(cell)
        if folder is None or not folder.is_dir():
            return False
        mark = folder / ARTEFACT_FINGERPRINT
        if not mark.is_file():
            return True
        record = self.record(cell.key)
        return record is not None and fingerprint_matches(mark.read_text().strip(), record, cell.hash_field)

    def dependants(self, key: str) -> list[Cell]:
        """Cells that read ``key``'s result, directly or through others, in study order."""
        reached, out = {key}, []
        for cell in self.cells:
            if any(k in reached for k in cell.inputs):
                reached.add(cell.key)
                out.append(cell)
        return out

    def records(self) -> dict[str, dict]:
        """Every finished cell's record (key -> record); unfinished cells are absent."""
        out = {}
        for cell in self.cells:
            record = self.record(cell.key)
            if record is not None:
                out[cell.key] = record
        return out

    def to_run(self) -> tuple[list[Cell], list[str]]:
        """``(cells to compute, keys skipped)``: the unfinished cells, plus any finished cell whose artefacts a cell
        to compute needs but which are not in storage (a fresh machine has the committed results, not the datasets).
        An ``on_demand`` cell runs only when a cell to compute reads it."""
        done = {c.key for c in self.cells if self.record(c.key) is not None}
        needed = {c.key for c in self.cells if c.key not in done and not c.on_demand}
        changed = True
        while changed:
            changed = False
            for cell in self.cells:
                if cell.key in needed:
                    for key in cell.inputs:
                        source = self.by_key[key]
                        missing = key not in done or (source.artefacts and not self.artefacts_present(source))
                        if key not in needed and missing:
                            needed.add(key)
                            changed = True
        return [c for c in self.cells if c.key in needed], [c.key for c in self.cells if c.key not in needed and c.key in done]

    def finish(self, cell: Cell, result: dict, seconds: float, attempts: int, input_results: dict[str, str | None]) -> list[Cell]:
        """Write the cell's record (``input_results``: its inputs' fingerprints when it was started) and return the
        cells that were current before but are stale now, because this result differs from the one they were computed
        from (and the cell itself, if one of its inputs was made again while it ran, as can happen on a cluster)."""
        record = dict(result)
        threads = record.pop(THREADS_FIELD, None) or {}
        record[cell.hash_field] = self.hashes[cell.key]
        record["sweep"] = {"key": cell.key, "inputs": {k: self.hashes[k] for k in cell.inputs}, "seconds": seconds, "attempts": attempts,
                           "torch_threads": threads.get("torch"), "thread_pools": threads.get("pools"), "input_results": input_results}
        old = self._stored(cell.key)
        before = None if old is None else self.fingerprint(cell.key, old)
        candidates = [c for c in self.dependants(cell.key) if self._stored(c.key) is not None]
        was_current = {c.key for c in candidates if self.record(c.key) is not None}
        # A reader whose file does not say what it read of this cell was computed from the result now replaced; if
        # there was none (a damaged or deleted file), nobody can vouch for it, and it is computed again.
        for c in candidates:
            stored = self._stored(c.key)
            used = _input_results(stored)
            if cell.key in c.inputs and (used is None or used.get(cell.key) is None):
                stored["sweep"] = dict(stored.get("sweep") or {}, input_results={**(used or {}), cell.key: before or UNKNOWN_INPUT})
                write_json_atomic(self.path(c), stored)
        write_json_atomic(self.path(cell), record)
        folder = self.artefact_dir(cell)
        if folder is not None and folder.is_dir():
            write_text_atomic(folder / ARTEFACT_FINGERPRINT, self.fingerprint(cell.key, record) + "\n")
        itself = [cell] if self.stale(cell.key) else []
        return itself + [c for c in candidates if c.key in was_current and self.stale(c.key)]

    def call_args(self, cell: Cell, workers: int | None, progress: bool) -> tuple:
        inputs = {k: self.record(k) for k in cell.inputs}
        if any(v is None for v in inputs.values()):
            raise RuntimeError(f"cell {cell.key}: an input has no result yet.")
        dirs = {k: str(self.artefact_dir(self.by_key[k])) for k in cell.inputs if self.by_key[k].artefacts}
        artefacts = self.artefact_dir(cell)
        return cell.function, cell.config, inputs, dirs, None if artefacts is None else str(artefacts), workers, progress


def with_inputs(cells: list, chosen: list) -> list:
    """``chosen`` and every cell they read, directly or not, in the study's order."""
    by_key = {c.key: c for c in cells}
    keep, stack = set(), [c.key for c in chosen]
    while stack:
        key = stack.pop()
        if key not in keep:
            keep.add(key)
            stack.extend(by_key[key].inputs)
    return [c for c in cells if c.key in keep]


def _bar(total: int, desc: str, progress: bool):
    from labcore.core.progress import tqdm

    return tqdm(total=total, desc=desc, unit="cell", disable=not progress)


def run_sweep(cells: list[Cell], out, storage=None, ray_address: str | None = None, retries: int = 1, workers: int | None = None,
              progress: bool = True, desc: str = "sweep", cell_progress: bool = False) -> SweepReport:
    """Compute every unfinished cell (in this process, or on the Ray cluster at ``ray_address``) and return what happened.

    A cell that raises is tried again up to ``retries`` more times; the cells that do not need it go on, the ones
    that do are reported as not run. Results are written by this process only, one file per cell, atomically.
    """
    if retries < 0:
        raise ValueError(f"retries must be >= 0; got {retries}.")
    sweep = Sweep(cells, out, storage)
    stamped = sweep.adopt_unstamped()
    if stamped:
        print(f"{desc}: {len(stamped)} result file(s) from before input fingerprints stamped with their inputs' current results", flush=True)
    restamped = sweep.restamp()
    if restamped:
        print(f"{desc}: {len(restamped)} result file(s) had their inputs' exact fingerprints written as rounded ones", flush=True)
    todo, skipped = sweep.to_run()
    report = SweepReport(cells=len(sweep.cells), skipped=skipped)
    where = "in this process" if ray_address is None else f"on the Ray cluster at {ray_address}"
    print(f"{desc}: {len(sweep.cells)} cells, {len(skipped)} already done (skipped), {len(todo)} to run {where}", flush=True)
    clock = time.perf_counter()
    if todo:
        runner = _run_in_process if ray_address is None else _run_on_ray
        runner(sweep, todo, report, ray_address, retries, workers, progress, desc, cell_progress)
    report.seconds = time.perf_counter() - clock
    for key, tb in report.failed.items():
        print(f"{desc}: cell {key} failed after {report.attempts.get(key, 0)} attempt(s):\n{tb}", file=sys.stderr, flush=True)
    if report.not_run:
        print(f"{desc}: {len(report.not_run)} cell(s) not run because an input failed: {', '.join(report.not_run)}", file=sys.stderr, flush=True)
    print(f"{desc}: ran {len(report.ran)}, skipped {len(report.skipped)}, failed {len(report.failed)}, not run {len(report.not_run)} "
          f"({report.seconds:.0f} s)", flush=True)
    return report


def _blocked(cell: Cell, report: SweepReport) -> bool:
    return any(k in report.failed or k in report.not_run for k in cell.inputs)


MAX_REQUEUES = 3
"""How often one run puts a cell back after it went stale before giving up on it (a guard, not a setting)."""


def _requeue(sweep: Sweep, cell: Cell, stale: list[Cell], report: SweepReport, queue: list[Cell], bar, desc: str,
             running: set[str] = frozenset()) -> list[Cell]:
    """Put the cells made stale by ``cell``'s new result back into ``queue`` (study order) and return them; a cell
    that is running now is left alone (its own :meth:`Sweep.finish` finds it stale and it comes back then)."""
    queued = {c.key for c in queue}
    added = []
    for c in stale:
        if c.key in queued or c.key in running:
            continue
        for done in (report.skipped, report.ran):
            if c.key in done:
                done.remove(c.key)
        report.requeued[c.key] = report.requeued.get(c.key, 0) + 1
        if report.requeued[c.key] > MAX_REQUEUES:
            report.failed[c.key] = f"{c.key} went stale {report.requeued[c.key]} times in one run: its inputs keep changing\n"
            continue
        report.attempts[c.key] = 0  # a fresh computation: its retries start again
        added.append(c)
    if not added:
        return []
    print(f"{desc}: {cell.key} came out different from its earlier result (made again, by other code or on another "
          f"machine); {len(added)} cell(s) computed from the earlier one are stale and run again: "
          + ", ".join(c.key for c in added), flush=True)
    order = {c.key: i for i, c in enumerate(sweep.cells)}
    queue[:] = sorted(queue + added, key=lambda c: order[c.key])
    bar.total = (bar.total or 0) + len(added)
    bar.refresh()
    return added


def _run_in_process(sweep: Sweep, todo: list[Cell], report: SweepReport, _address, retries: int, workers, progress: bool, desc: str,
                    cell_progress: bool) -> None:
    bar = _bar(len(todo), desc, progress)
    queue = list(todo)
    try:
        while queue:
            cell = queue.pop(0)
            if _blocked(cell, report):
                report.not_run.append(cell.key)
                bar.update(1)
                continue
            for attempt in range(1, retries + 2):
                report.attempts[cell.key] = attempt
                bar.set_postfix_str(f"running {cell.key}, failed {len(report.failed)}")
                start = time.perf_counter()
                used = sweep.input_fingerprints(cell)
                try:
                    result = execute_cell(*sweep.call_args(cell, workers, cell_progress))
                except Exception:  # noqa: BLE001 - reported with its traceback; an interrupt still stops the sweep
                    report.failed[cell.key] = traceback.format_exc()
                    continue
                report.failed.pop(cell.key, None)
                stale = sweep.finish(cell, result, time.perf_counter() - start, attempt, used)
                report.ran.append(cell.key)
                _requeue(sweep, cell, stale, report, queue, bar, desc)
                break
            bar.update(1)
    finally:
        bar.close()


def ray_module():
    """Ray, imported with the lab's settings (no usage statistics, no auth token)."""
    for key, value in RAY_ENV.items():
        os.environ.setdefault(key, value)
    try:
        import ray
    except ImportError:
        raise ImportError("`--ray` needs Ray: install it with `pip install ray==2.60.0` (pinned in environment.txt).") from None
    return ray


def _run_on_ray(sweep: Sweep, todo: list[Cell], report: SweepReport, address: str, retries: int, workers, progress: bool, desc: str,
                cell_progress: bool) -> None:
    ray = ray_module()
    started_here = not ray.is_initialized()
    if started_here:
        context = ray.init(address=address, log_to_driver=False, configure_logging=False)
        dashboard = getattr(context, "dashboard_url", None)
        print(f"{desc}: connected to Ray at {context.address_info.get('gcs_address', address)}"
              + (f"; dashboard at http://{dashboard}" if dashboard else "; no dashboard on this cluster"), flush=True)
    # max_retries: Ray reruns a task whose worker died; exceptions come back to the driver, which resubmits.
    remote = ray.remote(num_cpus=1, max_retries=retries, retry_exceptions=False)(execute_cell)
    workers = 1 if workers is None else workers  # one CPU per task: a cell's own rollouts stay in its worker
    pending = list(todo)
    available = set(report.skipped)  # inputs whose results and artefacts are in place before this run
    running: dict = {}
    bar = _bar(len(todo), desc, progress)
    try:
        while pending or running:
            for cell in list(pending):
                if _blocked(cell, report):
                    pending.remove(cell)
                    report.not_run.append(cell.key)
                    bar.update(1)
                elif all(k in available or k in report.ran for k in cell.inputs):
                    pending.remove(cell)
                    report.attempts[cell.key] = report.attempts.get(cell.key, 0) + 1
                    used = sweep.input_fingerprints(cell)
                    try:
                        args = sweep.call_args(cell, workers, cell_progress)
                    except Exception:  # noqa: BLE001 - an input without a current result: this cell cannot run now
                        report.failed[cell.key] = traceback.format_exc()
                        bar.update(1)
                        continue
                    running[remote.remote(*args)] = (cell, time.perf_counter(), used)
            bar.set_postfix_str(f"running {len(running)}, failed {len(report.failed)}")
            if not running:
                continue
            ready, _ = ray.wait(list(running), num_returns=1)
            ref = ready[0]
            cell, start, used = running.pop(ref)
            try:
                result = ray.get(ref)
            except Exception:  # noqa: BLE001 - a RayTaskError (the cell raised) or a crashed worker after Ray's own retries
                report.failed[cell.key] = traceback.format_exc()
                if report.attempts[cell.key] <= retries:
                    pending.insert(0, cell)
                    report.failed.pop(cell.key)
                    continue
                bar.update(1)
                continue
            stale = sweep.finish(cell, result, time.perf_counter() - start, report.attempts[cell.key], used)
            report.ran.append(cell.key)
            for again in _requeue(sweep, cell, stale, report, pending, bar, desc, {c.key for c, _, _ in running.values()}):
                available.discard(again.key)
            bar.update(1)
    except BaseException:
        for ref in running:
            ray.cancel(ref, force=True)
        raise
    finally:
        bar.close()
        if started_here:
            ray.shutdown()

