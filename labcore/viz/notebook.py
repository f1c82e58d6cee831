"""Showing recordings inside JupyterLab: the Rerun viewer and Meshcat pages inline, offline.

In an interactive session :func:`show_rrd` embeds Rerun's notebook viewer with
the recording loaded, and :func:`show_html_page` embeds a Meshcat page in an
iframe. The Rerun widget loads its JavaScript and Wasm from the internet
unless ``RERUN_NOTEBOOK_ASSET=inline`` is set before ``rerun.notebook`` is
first imported; this module sets it, so the viewer works offline.

When the notebook is executed headless (``LAB_HEADLESS=1``, as the test suite
and the command that commits executed notebooks set), both print where the
file is and how to open it instead: the notebook shows its static preview
(still frames and plots), and stays small.
"""

from __future__ import annotations

import html
import os
from pathlib import Path

os.environ.setdefault("RERUN_NOTEBOOK_ASSET", "inline")


def _shown(path: Path) -> str:
    """``path`` relative to the checkout when it lies inside it (what a student would type)."""
    from labcore.paths import REPO_ROOT

    try:
        return str(path.resolve().relative_to(REPO_ROOT.resolve()))
    except ValueError:
        return str(path)


def headless() -> bool:
    """Whether viewers should stay out of the notebook (``LAB_HEADLESS`` set to 1, true or yes)."""
    return os.environ.get("LAB_HEADLESS", "").strip().lower() in ("1", "true", "yes")


def show_rrd(path: str | os.PathLike, width: int | str = "auto", height: int = 560):
    """Embed the Rerun viewer with the recording ``path``; headless: say how to open it."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no recording at {path}; make it first (see the cell above).")
    if headless():
        print(f"recording: {_shown(path)} ({path.stat().st_size / 1e6:.1f} MB) - open it with `rerun {_shown(path)}`")
        return None
    import rerun as rr
    import rerun.notebook

    recording = rr.RecordingStream("labcore-replay", recording_id=path.stem)
    viewer = rerun.notebook.Viewer(recording=recording, width=width, height=height)
    recording.log_file_from_path(path)
    viewer.display()
    return viewer


def show_html_page(path: str | os.PathLike, height: int = 480):
    """Embed a self-contained HTML page (a Meshcat export) in an iframe; headless: say where it is."""
    path = Path(path)
    if headless():
        print(f"Meshcat page: {_shown(path)} ({path.stat().st_size / 1e6:.1f} MB) - open it in any browser, offline")
        return None
    from IPython.display import HTML, display

    page = HTML(f'<iframe srcdoc="{html.escape(path.read_text(encoding="utf-8"))}" style="width:100%;height:{height}px;border:none"></iframe>')
    display(page)
    return page


def sliders(function, **controls):
    """``ipywidgets.interact(function, **controls)`` in a live notebook; headless, a line saying where the sliders went.

    A notebook executed headless would otherwise store the widget as the text
    ``interactive(children=(FloatSlider(...` (widgets need a live kernel), which is
    what a fresh clone would show.
    """
    if headless():
        names = ", ".join(getattr(c, "description", name) or name for name, c in controls.items())
        print(f"[sliders for {names}: they appear here when the notebook runs in a live JupyterLab kernel; "
              "the figure above shows the default values]")
        return None
    import ipywidgets as widgets

    return widgets.interact(function, **controls)
