"""One recording, two sinks: what a live viewer receives while a cell runs, and what the ``.rrd`` file keeps.

The viewer here is a stand-in that records what reaches it and when; tests/test_browser.py watches the real inline
viewer grow in JupyterLab."""

import time

import numpy as np
import pytest
from sockets import listening, loopback


class CopyingViewer:
    """The lab's live viewer with its channel to the browser tapped: every message it sends is kept (each is a piece of
    recording the browser's viewer decodes on its own); their growth shows what reached the browser and when."""

    def __init__(self, path):
        from labcore.viz.notebook import LiveViewer

        self.path = path
        self.viewer = LiveViewer(height=300)
        self.viewer.MIN_INTERVAL_S = 0.0  # every push goes out (the lab's viewer coalesces pushes closer than 50 ms)
        self.messages = []

        def tapped(widget, content, buffers=None):
            assert widget is self.viewer.widget and content == {"type": "rrd"} and bytes(buffers[0][:4]) == b"RRF2"
            self.messages.append(bytes(buffers[0]))
        import ipywidgets

        self._send = ipywidgets.Widget.send
        ipywidgets.Widget.send = tapped

    def close(self):
        import ipywidgets

        ipywidgets.Widget.send = self._send

    def sink(self, recording, blueprint=None, application_id="labcore"):
        return self.viewer.sink(recording, blueprint, application_id)

    def pump(self, force=False):
        self.viewer.pump(force)

    def release(self, stream):
        self.viewer.release(stream)

    def received(self) -> int:
        return sum(len(m) for m in self.messages)

    def pieces(self) -> list:
        """Every message as its own ``.rrd`` file, in the order sent."""
        out = []
        for i, message in enumerate(self.messages):
            out.append(self.path.with_name(f"{self.path.stem}_{i:03d}.rrd"))
            out[-1].write_bytes(message)
        return out


@pytest.fixture
def pushes(monkeypatch):
    """``(time, bytes the viewer has)`` after every :func:`push_live`."""
    from labcore.viz import rerun_scene as rs

    seen, original = [], rs.push_live
    state = {}

    def recording_push(recording):
        original(recording)
        seen.append((time.monotonic(), state["viewer"].received()))

    monkeypatch.setattr(rs, "push_live", recording_push)
    yield seen, state
    if "viewer" in state:
        state["viewer"].close()


def test_training_curves_reach_the_viewer_epoch_by_epoch_and_the_file_at_the_end(tmp_path, pushes):
    from labcore.viz.rerun_metrics import RerunMetricsLogger, read_scalar_series

    seen, state = pushes
    viewer = state["viewer"] = CopyingViewer(tmp_path / "viewer.rrd")
    path = tmp_path / "curves.rrd"
    logger = RerunMetricsLogger(path, recording_name="dpo", last_epoch=4, live=viewer)
    history = [{"epoch": e, "loss": 1.0 / (e + 1), "logp_chosen": -10.0 - e, "accuracy": 0.5 + 0.1 * e} for e in range(5)]
    for e, metrics in enumerate(history):
        logger(e, metrics)
        assert len(seen) == e + 1 and seen[-1][1] > (seen[-2][1] if e else 0), "each epoch reaches the viewer before the next begins"
        assert not path.exists(), "the file appears only when complete"
    logger.close()
    streamed: dict = {}
    for piece in viewer.pieces():  # what the browser received, piece by piece
        for name, points in read_scalar_series(piece).items():
            streamed.setdefault(name, []).extend(points)
    for series in (read_scalar_series(path), streamed):  # the same stream in both sinks
        for name in ("loss", "logp_chosen", "accuracy"):
            assert sorted(series[f"train/{name}"]) == [(h["epoch"], pytest.approx(h[name])) for h in history]


def test_an_interrupted_training_leaves_no_recording(tmp_path):
    from labcore.studies.dpo_pipeline import closing_loggers, curve_loggers

    with pytest.raises(KeyboardInterrupt):
        with closing_loggers(curve_loggers(tmp_path, "metaworld/bin-picking-v3", "smoke", "dpo", 3)) as callbacks:
            callbacks[0](0, {"loss": 1.0})
            raise KeyboardInterrupt
    assert list(tmp_path.iterdir()) == []


def test_each_kind_of_metric_gets_its_own_plot():
    from labcore.viz.rerun_metrics import metric_plot

    assert metric_plot("logp_chosen") == metric_plot("logp_rejected") == "log-probabilities"
    assert metric_plot("accuracy") == metric_plot("rollout_success_rate")
    assert metric_plot("learned_return") == metric_plot("env_return") == "returns"
    assert len({metric_plot(n) for n in ("logp_chosen", "accuracy", "loss", "learned_return", "mean_abs_action_mean", "approx_kl")}) == 6


def test_a_rollout_streams_step_by_step_at_the_simulations_pace_and_saves_the_same_scene(tmp_path, pushes):
    from labcore.sim.replay import record_rollouts
    from labcore.sim.rollouts import PolicySpec
    from labcore.viz import rerun_scene as rs

    seen, state = pushes
    viewer = state["viewer"] = CopyingViewer(tmp_path / "viewer.rrd")
    steps = 40
    plain = record_rollouts("metaworld/bin-picking-v3", PolicySpec("scripted", 0.0), 1, tmp_path / "plain.rrd", max_episode_steps=steps, progress=False)
    live = record_rollouts("metaworld/bin-picking-v3", PolicySpec("scripted", 0.0), 1, tmp_path / "live.rrd", max_episode_steps=steps, progress=False,
                           live=viewer)
    np.testing.assert_array_equal(plain[0].episode.actions, live[0].episode.actions)
    assert len(seen) >= steps + 1, "one push per simulated state (the reset, then every step)"
    received = [n for _, n in seen]
    assert all(b > a for a, b in zip(received[:steps], received[1:steps + 1])), "every step reached the viewer as it was simulated"
    sim_seconds = float(live[0].trajectory.time[-1] - live[0].trajectory.time[0])
    assert seen[steps][0] - seen[0][0] >= 0.9 * sim_seconds, "the stream keeps to simulated time"
    for entity in ("episode_0/bodies/hand", "episode_0/ee", "series/episode_0/reward"):
        a, b = rs.read_columns(tmp_path / "plain.rrd", entity), rs.read_columns(tmp_path / "live.rrd", entity)
        for column in a:
            if column.split(":")[0] in ("Transform3D", "Points3D", "Scalars", "step"):
                np.testing.assert_allclose(np.asarray(a[column], dtype=float), np.asarray(b[column], dtype=float), err_msg=f"{entity} {column}")
    assert rs.geometry_entities(tmp_path / "live.rrd", "episode_0") == rs.geometry_entities(tmp_path / "plain.rrd", "episode_0")


def test_the_inline_viewer_queues_a_file_until_the_browser_has_loaded_it():
    from labcore.viz.notebook import InlineViewer

    viewer = InlineViewer(height=300)
    viewer.send_rrd(b"first")
    viewer.send_rrd(b"second")
    assert viewer.widget._event_queue == [({"type": "rrd"}, [b"first"]), ({"type": "rrd"}, [b"second"])]  # in order, none lost


def test_the_live_viewer_needs_no_port_and_is_left_out_when_headless(tmp_path):
    import os

    from labcore.viz.notebook import LiveViewer, _streaming_widget_class, live_viewer
    from labcore.viz.rerun_metrics import RerunMetricsLogger, read_scalar_series

    before = set(listening(os.getpid()))
    viewer = LiveViewer(height=300)
    logger = RerunMetricsLogger(tmp_path / "curves.rrd", recording_name="dpo", live=viewer)
    logger(0, {"loss": 1.0})
    logger.close()
    assert set(listening(os.getpid())) == before, "the stream goes through the widget's channel, not a server"
    assert viewer.sent_bytes > 0 and viewer.widget._url is None and len(viewer.widget._labcore_id) == 32
    assert read_scalar_series(tmp_path / "curves.rrd") == {"train/loss": [(0, 1.0)]}
    script = _streaming_widget_class()._esm
    assert 'model.on("msg:custom", this.on_custom_message);' not in script and "__labcoreLive" in script
    assert live_viewer() is None  # headless, and outside a kernel: the cell says where the stream goes instead


def test_meshcats_server_listens_on_the_loopback_address_only():
    """Its page and its ZMQ socket, while it runs (meshcat.Visualizer() alone would serve the page on every interface)."""
    from labcore.viz.meshcat_scene import meshcat_visualizer

    with meshcat_visualizer() as vis:
        meshcat = listening(vis.window.server_proc.pid)
        assert len(meshcat) == 2, meshcat  # its page and its ZMQ socket
        assert all(loopback(a) for a in meshcat), meshcat
        assert "<html" in vis.static_html()[:2000].lower()
