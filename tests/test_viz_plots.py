"""labcore.viz.plots: one name and colour per method; bars and frame grids drawn from the numbers given."""

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from labcore.viz import plots  # noqa: E402


def test_every_method_key_of_the_lab_has_a_name_and_a_colour():
    from labcore.policy_label_study import METHODS, RETURN_CONTRASTS
    from labcore.reproduce import PREFERENCE_METHODS

    keys = set(METHODS) | set(RETURN_CONTRASTS) | set(PREFERENCE_METHODS) | {"rlhf_rwr", "rlhf_ppo"}
    assert keys <= set(plots.METHOD_NAMES) and keys <= set(plots.METHOD_COLOURS)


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
