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

A live stream goes through the widget's own channel (Jupyter's comm messages),
so the page needs nothing but the Jupyter server's origin and nothing listens
on a port: :class:`LiveViewer` gives each recording streaming to it a byte
sink beside its file sink and sends what it holds after each epoch or
simulation step, past the widget's wait for "ready"; the kernel publishes
those messages at once, during the cell. The browser must keep what arrives
while its viewer loads (about 67 MB of WebAssembly): Rerun's widget script
drops such messages, so :class:`LiveViewer` uses it with three small edits
that buffer them (:data:`_STREAMING_PATCHES`; a changed rerun-notebook is
refused by name, never silently mis-patched).

When the notebook is executed headless (``LAB_HEADLESS=1``, as the test suite
and the command that commits executed notebooks set), both print where the
file is and how to open it instead: the notebook shows its static preview
(still frames and plots), and stays small.
"""

from __future__ import annotations

import functools
import html
import os
from pathlib import Path

os.environ.setdefault("RERUN_NOTEBOOK_ASSET", "inline")


def _shown(path: Path) -> str:
    """``path`` relative to the checkout when it lies inside it (what a student would type)."""
    from labcore.core.paths import REPO_ROOT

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


class InlineViewer:
    """Rerun's notebook widget; data comes through :meth:`send_rrd`, which the widget queues until the browser has
    loaded the viewer (after the cell at the latest)."""

    def __init__(self, width: int | str = "auto", height: int = 560):
        try:
            import rerun_notebook
        except ImportError as err:
            raise ImportError("rerun-notebook is not installed; install the lab's pinned stack with `pip install -r environment.txt`.") from err
        self.widget = rerun_notebook.Viewer(width=width, height=height)

    def display(self) -> None:
        """Show the viewer in the cell's output (it loads in the browser while the kernel goes on)."""
        from IPython.display import display

        display(self.widget)

    def send_rrd(self, data: bytes) -> None:
        """Hand the viewer encoded recording bytes (a whole ``.rrd`` file, say)."""
        self.widget.send_rrd(bytes(data))


_STREAMING_PATCHES = (
    # the viewer's handler no longer listens itself: the model's buffer (below) hands it every message, in order
    ('model.on("msg:custom", this.on_custom_message);', ''),
    # once the viewer has its channel, it takes what arrived while it loaded, then everything after
    ('model.send("ready");',
     'globalThis.__labcoreLive?.get(model.get("_labcore_id"))?.attach(this.on_custom_message); model.send("ready");'),
    # anywidget runs `initialize` when the model is created, before it delivers any message: the buffer starts there
    ('var widget_default = { render: error_boundary(render) };',
     'var widget_default = { initialize({ model }) { const queue = []; let sink = null; '
     '(globalThis.__labcoreLive ??= new Map()).set(model.get("_labcore_id"), '
     '{ attach(f) { sink = f; for (const [m, b] of queue.splice(0)) f(m, b); } }); '
     'model.on("msg:custom", (m, b) => sink ? sink(m, b) : queue.push([m, b])); }, render: error_boundary(render) };'),
)
"""Edits to rerun-notebook 0.41's widget script (its inline form) so that it keeps the messages that arrive while its
Wasm viewer loads; without them, data sent during a cell before the viewer is ready is dropped by the browser."""


@functools.lru_cache(maxsize=1)
def _streaming_widget_class():
    """``rerun_notebook.Viewer`` whose script buffers early messages (:data:`_STREAMING_PATCHES`), with an id to find
    its buffer by."""
    import rerun_notebook
    import traitlets

    script = rerun_notebook.ESM_MOD
    if not isinstance(script, str):
        script = Path(script).read_text(encoding="utf-8")
    for old, new in _STREAMING_PATCHES:
        if script.count(old) != 1:
            raise RuntimeError(f"the live viewer needs rerun-notebook's inline widget script as version 0.41.0 ships it "
                               f"(found {rerun_notebook.__version__}, RERUN_NOTEBOOK_ASSET={os.environ.get('RERUN_NOTEBOOK_ASSET')!r}): "
                               "install the lab's pinned stack with `pip install -r environment.txt` and leave "
                               "RERUN_NOTEBOOK_ASSET unset (the lab sets it to inline).")
        script = script.replace(old, new)

    class StreamingViewer(rerun_notebook.Viewer):
        _esm = script
        _labcore_id = traitlets.Unicode("").tag(sync=True)

    return StreamingViewer


class LiveViewer(InlineViewer):
    """An inline viewer that recordings stream to while a cell runs, through the widget's own channel to the browser.

    Pass it as ``live=`` (:func:`labcore.viz.rerun_scene.new_recording` asks it for :meth:`sink`, and
    :func:`~labcore.viz.rerun_scene.push_live` calls :meth:`pump`). Each recording streaming here has a byte sink
    beside its file sink; :meth:`pump` sends what it holds to the browser as a Jupyter comm message, which the kernel
    publishes at once, during the cell. Nothing listens on a port, so the page needs only the Jupyter server's
    origin (on JupyterHub or a remote server too). The browser keeps what arrives before its viewer has loaded.
    """

    MIN_INTERVAL_S = 0.05
    """Shortest time between two sends (the Jupyter server limits a kernel to about 1,000 messages a second)."""

    def __init__(self, width: int | str = "auto", height: int = 560):
        import uuid

        # the id is in the state the browser receives with the widget, so its buffer and its view agree on it
        self.widget = _streaming_widget_class()(width=width, height=height, _labcore_id=uuid.uuid4().hex)
        self._streams: list = []
        self._last_send = 0.0
        self.sent_bytes = 0

    def sink(self, recording, blueprint=None, application_id: str = "labcore"):
        """A byte sink for ``recording`` (its second sink, beside the file); ``blueprint`` (the recording's default
        layout) goes to the browser at once, as Rerun's own notebook viewer sends it: a byte sink does not carry it."""
        import rerun as rr

        stream = rr.binary_stream(recording)
        self._streams.append(stream)
        if blueprint is not None:
            self._send_blueprint(blueprint, application_id)
        return stream

    def _send(self, data) -> None:
        from ipywidgets import Widget

        # past rerun_notebook.Viewer.send, which holds messages until the kernel has read the browser's "ready" (only
        # between cells); the browser side keeps them until its viewer is ready instead
        Widget.send(self.widget, {"type": "rrd"}, [bytes(data)])
        self.sent_bytes += len(data)

    def _send_blueprint(self, blueprint, application_id: str) -> None:
        """What ``rerun.notebook.Viewer.set_application_blueprint`` does, with this viewer's channel as the callback."""
        from rerun import bindings
        from rerun.recording_stream import RecordingStream

        blueprint = blueprint.to_blueprint() if hasattr(blueprint, "to_blueprint") else blueprint
        stream = RecordingStream._from_native(bindings.new_blueprint(application_id=application_id, make_default=False,
                                                                    make_thread_default=False, default_enabled=True))
        stream.set_time("blueprint", sequence=0)
        blueprint._log_to_stream(stream)
        bindings.set_callback_sink_blueprint(callback=self._send, make_active=True, make_default=True,
                                             blueprint_stream=stream.to_native())

    def pump(self, force: bool = False) -> None:
        """Send what the recordings have encoded since the last call (at most every :attr:`MIN_INTERVAL_S` unless
        ``force``)."""
        import time

        now = time.monotonic()
        if not force and now - self._last_send < self.MIN_INTERVAL_S:
            return
        self._last_send = now
        for stream in self._streams:
            data = stream.read(flush=True)
            if data:
                self._send(data)

    def release(self, stream) -> None:
        """Send the last of ``stream`` and stop reading it (its recording is closed)."""
        self.pump(force=True)
        self._streams = [s for s in self._streams if s is not stream]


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
