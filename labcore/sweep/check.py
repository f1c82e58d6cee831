"""A small study to try the sweep runner on a cluster before a long one: ``python -m labcore sweep check --out DIR [--ray auto]``.

Its cells use every feature a real study uses, in seconds: ``draws/k`` draws
numbers from a generator seeded by ``k`` and writes them as an artefact,
``total`` reads every draw's artefact and result. The merge is
``{"total": ..., "draws": [...]}``, the same however and wherever the cells ran.

Two config fields exist for the runner's own tests: ``sleep_s`` keeps a draw
running long enough to be killed, and ``note_dir`` makes each attempt leave a
file there (its process id, and how many attempts came before), so a test can
kill the process of a running cell and count how often each cell ran;
``fail_attempts`` makes a draw raise on its first attempts; ``offset_file``
names a file whose number is added to every draw, so a test can change a
cell's results without changing its config (as changed code or another CPU
would) and see the cells computed from the old results run again.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np

from labcore.sweep.runner import Cell, CellContext


def draw_cell(config: dict, context: CellContext) -> dict:
    """``config['n']`` standard normal numbers from ``numpy.random.default_rng(config['seed'])``, saved as ``draws.npy``."""
    attempt = 0
    if config.get("note_dir"):
        notes = Path(config["note_dir"])
        notes.mkdir(parents=True, exist_ok=True)
        attempt = len(list(notes.glob(f"{config['seed']}-*.attempt")))
        (notes / f"{config['seed']}-{attempt}-{os.getpid()}.attempt").write_text(str(os.getpid()))
    if attempt < config.get("fail_attempts", 0):
        raise RuntimeError(f"draw {config['seed']}: attempt {attempt} fails on purpose")
    time.sleep(config.get("sleep_s", 0.0))
    values = np.random.default_rng(config["seed"]).standard_normal(config["n"])
    offset = Path(config["offset_file"]) if config.get("offset_file") else None
    if offset is not None and offset.is_file():
        values = values + float(offset.read_text())
    np.save(context.artefact_dir / "draws.npy", values)
    return {"seed": config["seed"], "mean": float(values.mean())}


def total_cell(config: dict, context: CellContext) -> dict:
    """The sum of every draw, read back from the draws' artefacts, with the draws' means from their results."""
    total = sum(float(np.load(path / "draws.npy").sum()) for path in context.input_dirs.values())
    return {"total": total, "means": [context.inputs[k]["mean"] for k in sorted(context.inputs)]}


def cells(draws: int = 4, n: int = 1000, sleep_s: float = 0.0, note_dir: str | None = None, fail_attempts: int = 0,
          offset_file: str | None = None, totals: int = 1) -> list[Cell]:
    """The study: ``draws`` draw cells, then ``totals`` total cells reading all of them (``total``, ``total/1``, ...)."""
    extra = {k: v for k, v in {"sleep_s": sleep_s, "note_dir": note_dir, "fail_attempts": fail_attempts, "offset_file": offset_file}.items() if v}
    grid = [Cell(f"draws/{k}", "labcore.sweep.check:draw_cell", {"seed": k, "n": n, **extra}, artefacts=True) for k in range(draws)]
    inputs = tuple(c.key for c in grid)
    return grid + [Cell("total" if j == 0 else f"total/{j}", "labcore.sweep.check:total_cell", {} if j == 0 else {"copy": j}, inputs=inputs)
                   for j in range(totals)]


def merge(records: dict[str, dict]) -> dict:
    """The study record, or a ``ValueError`` naming the missing cells."""
    missing = [k for k in ("total",) if k not in records]
    if missing:
        raise ValueError(f"the check study is incomplete: missing {missing}.")
    draws = sorted((r for k, r in records.items() if k.startswith("draws/")), key=lambda r: r["seed"])
    return {"total": records["total"]["total"], "draws": [{"seed": r["seed"], "mean": r["mean"]} for r in draws]}
