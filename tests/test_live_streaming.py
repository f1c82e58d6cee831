"""One recording, two sinks: what a live viewer receives while a cell runs, and what the ``.rrd`` file keeps.

The viewer here is a stand-in that records what reaches it and when; tests/test_browser.py watches the real inline
viewer grow in JupyterLab."""

import time

import numpy as np
import pytest


class CopyingViewer:
    """Stands in for the lab's live viewer: its sink is a second file, whose growth shows what reached it and when."""

    def __init__(self, path):
        self.path = path

    def sink(self):
        import rerun as rr

        return rr.FileSink(str(self.path))

    def received(self) -> int:
        return self.path.stat().st_size if self.path.exists() else 0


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
    return seen, state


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
    for recorded in (path, viewer.path):  # the same stream in both sinks
        series = read_scalar_series(recorded)
        for name in ("loss", "logp_chosen", "accuracy"):
            assert series[f"train/{name}"] == [(h["epoch"], pytest.approx(h[name])) for h in history]


def test_an_interrupted_training_leaves_no_recording(tmp_path):
    from labcore.reproduce import closing_loggers, curve_loggers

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
    from labcore.replay import record_rollouts
    from labcore.rollouts import PolicySpec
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


def test_the_live_viewer_serves_its_stream_on_a_local_port_and_is_left_out_when_headless(tmp_path):
    from labcore.viz.notebook import LiveViewer, live_viewer
    from labcore.viz.rerun_metrics import RerunMetricsLogger, read_scalar_series

    viewer = LiveViewer(height=300)
    assert viewer.url.startswith("rerun+http://127.0.0.1:") and viewer.widget._url == viewer.url
    logger = RerunMetricsLogger(tmp_path / "curves.rrd", recording_name="dpo", live=viewer)
    logger(0, {"loss": 1.0})
    logger.close()
    assert read_scalar_series(tmp_path / "curves.rrd") == {"train/loss": [(0, 1.0)]}
    assert live_viewer() is None  # headless, and outside a kernel: the cell says where the stream goes instead
