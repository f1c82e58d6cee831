"""The one switch that sizes every experiment: ``LAB_PROFILE``.

``smoke``
    What the test suite runs: seconds to a couple of minutes per notebook.
``lab`` (default)
    What a student runs in JupyterLab: at most about 15 minutes per notebook on
    two CPU cores.
``paper``
    The seeds' scale, run by a command that writes result files.

Notebooks read the profile in their first cell (``PROFILE = current_profile()``)
and size their experiments with :func:`by_profile`, so the same notebook serves
the test suite and the student without being edited.
"""

from __future__ import annotations

import os
from typing import TypeVar

PROFILES: tuple[str, ...] = ("smoke", "lab", "paper")
DEFAULT_PROFILE = "lab"
ENV_VAR = "LAB_PROFILE"

T = TypeVar("T")


def current_profile() -> str:
    """Return the active profile name, read from the ``LAB_PROFILE`` variable.

    An unset or empty variable means ``lab``. Anything other than the three known
    names raises ``ValueError`` rather than silently running at the wrong scale.
    """
    name = os.environ.get(ENV_VAR, "").strip().lower() or DEFAULT_PROFILE
    if name not in PROFILES:
        raise ValueError(
            f"{ENV_VAR}={os.environ.get(ENV_VAR)!r} is not a known profile; "
            f"set it to one of {', '.join(PROFILES)} (or leave it unset for {DEFAULT_PROFILE!r})."
        )
    return name


def by_profile(smoke: T, lab: T, paper: T | None = None, *, profile: str | None = None) -> T:
    """Pick the value that belongs to the active profile.

    ``paper`` falls back to ``lab`` when not given. ``profile`` overrides the
    environment (useful in tests).
    """
    name = profile if profile is not None else current_profile()
    if name not in PROFILES:
        raise ValueError(f"unknown profile {name!r}; expected one of {', '.join(PROFILES)}")
    if name == "smoke":
        return smoke
    if name == "paper" and paper is not None:
        return paper
    return lab
