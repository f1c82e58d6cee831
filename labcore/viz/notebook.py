"""Showing recordings inside JupyterLab: the Rerun viewer and Meshcat pages inline, offline.

In an interactive session :func:`show_rrd` embeds Rerun's notebook viewer with
the recording loaded, :func:`live_viewer` embeds one that a running cell
streams to (training curves epoch by epoch, a rollout step by step; see
:func:`labcore.viz.rerun_scene.push_live`), and :func:`show_html_page` embeds a
Meshcat page in an iframe. The Rerun widget loads its JavaScript and Wasm from
the internet unless ``RERUN_NOTEBOOK_ASSET=inline`` is set before
``rerun_notebook`` is first imported; this module sets it, so the viewer works
offline.

:class:`InlineViewer` drives Rerun's widget (``rerun_notebook.Viewer``)
directly instead of through ``rerun.notebook.Viewer``, for reasons seen in a
browser. That wrapper attaches its data as the recording's *only* sink, so a
recording could not stream and be saved at once. Fed from
``log_file_from_path``, a background loader thread delivered the file while
the widget's queue of early messages was being flushed, and the viewer
sometimes stayed empty: :func:`show_rrd` sends the file's bytes itself. And the
widget learns that the browser has loaded it from a message the kernel reads
only between cells: the kernel (ipykernel 7) no longer offers the call
``jupyter_ui_poll`` (which Rerun's ``block_until_ready`` uses) needs to read it
during a cell, so that wait always ran out and warned "Timed out waiting for
viewer to load" although the data showed later. Nothing here waits for it.

A live stream therefore does not go through the kernel's messages at all:
:class:`LiveViewer` starts Rerun's gRPC server in the kernel process (its own
threads, on a free local port), the widget's viewer connects to it from the
browser, and each recording streaming to it gets a gRPC sink beside its file
sink. The server keeps what was logged before the viewer connected, so nothing
is missed while the viewer loads (about 67 MB of WebAssembly).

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


def in_kernel() -> bool:
    """Whether this runs in a Jupyter kernel (where widgets have a browser to talk to)."""
    try:
        from IPython import get_ipython
    except ImportError:
        return False
    shell = get_ipython()
    return shell is not None and hasattr(shell, "kernel")


def _free_local_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class InlineViewer:
    """Rerun's notebook widget; ``url`` is a source its viewer opens itself (a gRPC server), else data comes through
    :meth:`send_rrd`, which the widget queues until the browser has loaded the viewer (after the cell at the latest)."""

    def __init__(self, width: int | str = "auto", height: int = 560, url: str | None = None):
        try:
            import rerun_notebook
        except ImportError as err:
            raise ImportError("rerun-notebook is not installed; install the lab's pinned stack with `pip install -r environment.txt`.") from err
        self.widget = rerun_notebook.Viewer(width=width, height=height, url=url)

    def display(self) -> None:
        """Show the viewer in the cell's output (it loads in the browser while the kernel goes on)."""
        from IPython.display import display

        display(self.widget)

    def send_rrd(self, data: bytes) -> None:
        """Hand the viewer encoded recording bytes (a whole ``.rrd`` file, say)."""
        self.widget.send_rrd(bytes(data))


class LiveViewer(InlineViewer):
    """An inline viewer that recordings stream to while a cell runs, through a gRPC server in this process.

    Pass it as ``live=`` (:func:`labcore.viz.rerun_scene.new_recording` asks it for
    :meth:`sink`). The server is tied to a recording of its own that nothing is
    logged to, and lives as long as the widget does (the kernel keeps displayed
    widgets), so a viewer still loading when its cell ends still gets the data.
    """

    def __init__(self, width: int | str = "auto", height: int = 560, memory_limit: str = "1GiB"):
        import rerun as rr

        self._server_recording = rr.RecordingStream("labcore-live", recording_id="server")
        self.url = rr.serve_grpc(grpc_port=_free_local_port(), recording=self._server_recording, server_memory_limit=memory_limit)
        super().__init__(width, height, url=self.url)
        self.widget._labcore_live_server = self._server_recording  # the server lives as long as the widget

    def sink(self):
        """A sink that sends a recording to this viewer's server."""
        import rerun as rr

        return rr.GrpcSink(self.url)


def live_viewer(height: int = 560) -> LiveViewer | None:
    """An inline Rerun viewer for a cell to stream to (pass it as ``live=``); ``None``, with a line saying so, when
    the notebook runs headless or outside a kernel (the recordings are still saved as files)."""
    if headless() or not in_kernel():
        print("[live Rerun viewer: it appears here, and fills while the cell runs, in a live JupyterLab kernel; "
              "the same stream is saved to the .rrd file]")
        return None
    viewer = LiveViewer(height=height)
    viewer.display()
    return viewer


def show_rrd(path: str | os.PathLike, width: int | str = "auto", height: int = 560):
    """Embed the Rerun viewer with the recording ``path``; headless: say how to open it."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no recording at {path}; make it first (see the cell above).")
    if headless() or not in_kernel():
        print(f"recording: {_shown(path)} ({path.stat().st_size / 1e6:.1f} MB) - open it with `rerun {_shown(path)}`")
        return None
    viewer = InlineViewer(width=width, height=height)
    viewer.send_rrd(path.read_bytes())  # the whole file, queued until the viewer has loaded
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
