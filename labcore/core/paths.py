"""Where the lab writes what it makes: ``runs/`` at the top of the checkout, or ``$LAB_RUNS_DIR``."""

from __future__ import annotations

import os
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[2]
ASSETS_DIR = REPO_ROOT / "assets"
RESULTS_DIR = ASSETS_DIR / "results"


def runs_root() -> Path:
    """The runs directory itself (not created): ``$LAB_RUNS_DIR`` or ``runs/`` at the top of the checkout."""
    return Path(os.environ.get("LAB_RUNS_DIR", REPO_ROOT / "runs"))


def runs_dir(*parts: str) -> Path:
    """A folder under the runs directory (created); ``runs_dir('02_data')``."""
    path = runs_root().joinpath(*parts)
    path.mkdir(parents=True, exist_ok=True)
    return path


def display_path(path: str | os.PathLike) -> str:
    """``path`` as a reader should see it: relative to the checkout when inside it (no machine paths in outputs)."""
    path = Path(path).resolve()
    try:
        return str(path.relative_to(REPO_ROOT))
    except ValueError:
        return str(path)
