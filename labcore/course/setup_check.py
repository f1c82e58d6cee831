"""The first cell of every lesson: is this machine ready, and how long will the notebook take?

:func:`check_environment` compares the installed packages with the pins in
``environment.txt``, renders one tiny MuJoCo scene headless when the lesson
needs the simulator, and prints the profile and the expected run time. Anything
missing raises an error that says what to run; a version that differs from its
pin is only reported (the lab may still work, but its numbers were made with the pins).
"""

from __future__ import annotations

import json
import os
import platform
import re
from dataclasses import dataclass, field
from datetime import datetime
from importlib import metadata
from pathlib import Path

from labcore.core.paths import REPO_ROOT
from labcore.core.profiles import current_profile

ENVIRONMENT_FILE = REPO_ROOT / "environment.txt"
_PIN = re.compile(r"^\s*([A-Za-z0-9_.\-]+)(\[[^\]]*\])?\s*==\s*([^\s;#]+)")


def pinned_versions(path=None) -> dict[str, str]:
    """``{distribution: version}`` for every ``name==version`` line of ``environment.txt`` (or ``path``)."""
    pins = {}
    for line in (path or ENVIRONMENT_FILE).read_text().splitlines():
        match = _PIN.match(line)
        if match:
            pins[match.group(1)] = match.group(3)
    return pins


NOTEBOOK_DIR = REPO_ROOT / "notebooks"


def recorded_minutes(notebook) -> float:
    """How long the committed run of a lesson took, in minutes: from the first code cell's start to the last one's end,
    as Jupyter recorded them in the notebook itself (``metadata.execution`` of each cell). ``notebook`` is a path or a
    lesson number such as ``"01"``. The one source of every "how long" the lab states about a lesson: the README's
    table (tested) and each lesson's setup cell (:func:`check_environment`)."""
    path = Path(notebook)
    if not path.suffix:
        found = sorted(NOTEBOOK_DIR.glob(f"{notebook}_*.ipynb"))
        if len(found) != 1:
            raise FileNotFoundError(f"no single lesson {notebook!r} in {NOTEBOOK_DIR} (found {[f.name for f in found]}); pass its number, e.g. '01'.")
        path = found[0]
    stamps = [c.get("metadata", {}).get("execution", {}) for c in json.loads(path.read_text())["cells"] if c["cell_type"] == "code"]
    stamps = [s for s in stamps if "iopub.execute_input" in s and "shell.execute_reply" in s]
    if not stamps:
        raise ValueError(f"{path.name} has no recorded execution times: execute it with nbconvert (which records them) and commit it.")
    def at(text: str) -> datetime:
        return datetime.fromisoformat(text.replace("Z", "+00:00"))

    starts = [at(s["iopub.execute_input"]) for s in stamps]
    if starts != sorted(starts):
        raise ValueError(f"{path.name}'s execution times are not those of one run from top to bottom (cells were re-run "
                         "and saved): execute the whole notebook with nbconvert for a recorded time.")
    return (at(stamps[-1]["shell.execute_reply"]) - starts[0]).total_seconds() / 60


SMOKE_MINUTES = "a minute or two"
"""What the ``smoke`` profile (the one the tests run) takes for any lesson; the test suite's own timings bear it out."""


def expected_time(lesson: str, profile: str) -> str:
    """The sentence a lesson's setup cell prints about how long it will take in ``profile`` (``lesson``: ``"01"``)."""
    if profile == "smoke":
        return f"expected run time in the smoke profile: {SMOKE_MINUTES}"
    if profile == "paper":
        return ("expected run time in the paper profile: not recorded (a lesson at the papers' scale can take hours; the "
                "studies are commands that write result files, assets/results/README.md)")
    try:
        return f"expected run time: about {max(1, round(recorded_minutes(lesson)))} min on 2 CPU cores (this lesson's committed run in the lab profile)"
    except (FileNotFoundError, ValueError) as error:
        return f"expected run time: unknown ({error})"


@dataclass
class EnvironmentReport:
    """What :func:`check_environment` found."""

    profile: str
    """The active ``LAB_PROFILE``."""
    mismatched: dict[str, tuple[str, str]] = field(default_factory=dict)
    """``{package: (pinned, installed)}`` where they differ."""
    render_ok: bool | None = None
    """Whether the headless test render drew something (``None``: not tried)."""


def _test_render() -> None:
    import mujoco
    import numpy as np

    model = mujoco.MjModel.from_xml_string(
        "<mujoco><worldbody><light pos='0 0 2'/><geom type='sphere' size='0.2' rgba='0.9 0.3 0.2 1'/></worldbody></mujoco>")
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    with mujoco.Renderer(model, 48, 48) as renderer:
        renderer.update_scene(data)
        image = renderer.render()
    if not np.any(image):
        raise RuntimeError("the test render came back black")


def check_environment(lesson: str | None = None, render: bool = False) -> EnvironmentReport:
    """Check the pins, optionally render once headless, and print the profile with the lesson's expected time.

    ``lesson`` is the lesson's number (``"01"``): its expected time in the ``lab`` profile is the one its committed run
    recorded (:func:`recorded_minutes`), the same number the README's table gives.
    """
    # the graded questions' comparisons take their references now, before any answer cell of the lesson has run
    import labcore.course.answer_checks  # noqa: F401

    profile = current_profile()
    report = EnvironmentReport(profile)
    missing = []
    if ENVIRONMENT_FILE.exists():
        for name, pinned in pinned_versions().items():
            try:
                installed = metadata.version(name)
            except metadata.PackageNotFoundError:
                missing.append(name)
                continue
            if installed.split("+")[0] != pinned.split("+")[0]:
                report.mismatched[name] = (pinned, installed)
    if missing:
        raise ImportError(f"packages pinned in environment.txt are not installed: {', '.join(missing)}. "
                          "From the top of the checkout run `make install` (or `make lab`), then restart the kernel.")
    if render:
        os.environ.setdefault("MUJOCO_GL", "egl")
        try:
            _test_render()
        except Exception as error:
            raise RuntimeError(f"MuJoCo cannot render headless ({type(error).__name__}: {error}). Set MUJOCO_GL=egl "
                               "(or osmesa) before starting JupyterLab, and install the GPU/EGL or OSMesa libraries "
                               "(on Debian: libegl1 or libosmesa6).") from error
        report.render_ok = True
    print(f"Python {platform.python_version()}, profile {profile!r} (set LAB_PROFILE=smoke|lab|paper before starting the kernel)")
    if ENVIRONMENT_FILE.exists():
        print("packages: all pins of environment.txt installed" + (
            "" if not report.mismatched else "; differing from their pins: " + ", ".join(
                f"{n} {i} (pinned {p})" for n, (p, i) in report.mismatched.items()) + " - numbers may differ from the committed ones"))
    if render:
        print(f"headless rendering works (MUJOCO_GL={os.environ['MUJOCO_GL']})")
    if lesson is not None:
        print(expected_time(lesson, profile))
    return report
