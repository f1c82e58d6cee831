"""labcore.viz.plots: one name and colour per method; bars and frame grids drawn from the numbers given."""

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from labcore.viz import plots  # noqa: E402


def test_every_method_key_of_the_lab_has_a_name_and_a_colour():
    from labcore.studies.dpo_pipeline import PREFERENCE_METHODS
    from labcore.studies.policy_label import METHODS, RETURN_CONTRASTS

    keys = set(METHODS) | set(RETURN_CONTRASTS) | set(PREFERENCE_METHODS) | {"rlhf_rwr", "rlhf_ppo"}
    assert keys <= set(plots.METHOD_NAMES) and keys <= set(plots.METHOD_COLOURS)
    shown_together = METHODS + RETURN_CONTRASTS  # the study's pictures put all of them side by side
    colours = [plots.METHOD_COLOURS[k] for k in shown_together]
    assert len(set(colours)) == len(colours), "every method of one picture has a colour of its own"


def test_success_bars_draw_the_rates_and_their_intervals():
    fig, ax = plt.subplots()
    methods = {"bc": {"success_rate": 0.5, "ci95": [0.4, 0.6]}, "dpo": {"success_rate": 0.0, "ci95": [0.0, 0.04]}}
    plots.success_bars(ax, methods, "t")
    heights = [p.get_height() for p in ax.patches]
    assert heights == [0.5, 0.0]
    assert [t.get_text() for t in ax.get_xticklabels()] == ["BC", "DPO"]
    with pytest.raises(KeyError, match="ppl"):
        plots.success_bars(ax, methods, order=["bc", "ppl"])
    plt.close(fig)


def test_still_frame_grid_writes_a_jpeg(tmp_path):
    frames = {"a": [np.zeros((8, 8, 3), np.uint8)] * 2, "b": [np.full((8, 8, 3), 255, np.uint8)] * 2}
    data = plots.still_frame_grid(frames, [0, 5], "grid", tmp_path / "grid.jpg", display=False)
    assert data[:2] == b"\xff\xd8" and (tmp_path / "grid.jpg").read_bytes() == data
    with pytest.raises(ValueError, match="frames"):
        plots.still_frame_grid({"a": frames["a"][:1]}, [0, 5], "bad", display=False)


@pytest.mark.parametrize("profile, saved", [("lab", True), ("smoke", False), ("paper", False)])
def test_show_still_frames_keeps_the_committed_stills_to_the_lab_run(tmp_path, monkeypatch, profile, saved):
    import labcore.core.paths

    monkeypatch.setattr(labcore.core.paths, "ASSETS_DIR", tmp_path)
    monkeypatch.setenv("LAB_PROFILE", profile)
    frames = {"a": [np.zeros((8, 8, 3), np.uint8)] * 2}
    assert plots.show_still_frames(frames, [0, 5], "grid", "grid.jpg") is None, "a cell ending in it shows no bytes"
    assert (tmp_path / "figures" / "grid.jpg").exists() == saved
    if saved:
        assert (tmp_path / "figures" / "grid.jpg").read_bytes() == plots.still_frame_grid(frames, [0, 5], "grid", display=False)


def test_learning_curves_draw_the_mean_over_seeds_on_each_axis():
    fig, axes = plt.subplots(1, 3)
    curve = lambda success, ret: {"env_steps": [0, 10], "queries": [0, 5], "success": success, "mean_return": ret}  # noqa: E731
    methods = {"ppl": {"curves": [curve([0.0, 0.5], [1.0, 3.0]), curve([0.0, 1.0], [1.0, 5.0])]}}
    plots.learning_curves(axes, methods, names={"ppl": "online PPL"})
    steps_line, queries_line, return_line = (ax.lines[0] for ax in axes)
    assert list(steps_line.get_xdata()) == [0, 10] and list(steps_line.get_ydata()) == [0.0, 0.75]
    assert list(queries_line.get_xdata()) == [0, 5] and list(return_line.get_ydata()) == [1.0, 4.0]
    assert axes[0].get_legend().get_texts()[0].get_text() == "online PPL"
    methods["pebble"] = {"curves": [curve([0.0, 0.0], [0.0, 0.0]), {**curve([0.0], [0.0]), "env_steps": [0]}]}
    with pytest.raises(ValueError, match="pebble: the seeds were evaluated at different steps"):
        plots.learning_curves(axes, methods)
    plt.close(fig)


def test_seed_points_draws_each_seed_and_the_interval_over_seeds():
    fig, ax = plt.subplots()
    methods = {"bc": {"per_seed": [{"success_rate": 0.2}, {"success_rate": 0.4}], "seed_mean": 0.3, "seed_ci95": [0.1, 0.5]},
               "ppl": {"per_seed": [{"success_rate": 0.9}], "seed_mean": 0.9, "seed_ci95": None}}
    drawn = plots.seed_points(ax, methods, ("bc", "cpl", "ppl"), x=2.0, width=0.5)
    assert drawn == ["bc", "ppl"], "a method without cells leaves its place empty"
    xs = sorted({float(x) for line in ax.lines for x in line.get_xdata()})
    assert xs == [1.5, 2.5], "bc left of the middle, ppl right of it, cpl's place empty"
    ys = sorted(float(y) for line in ax.lines for y in line.get_ydata())
    assert {0.2, 0.4, 0.9} <= set(ys) and 0.3 in ys, "the seeds and the mean over them"
    bars = [c for c in ax.collections if len(c.get_segments())]
    assert any(np.allclose(seg[:, 1], [0.1, 0.5]) for c in bars for seg in c.get_segments()), "the interval over seeds"
    plt.close(fig)
