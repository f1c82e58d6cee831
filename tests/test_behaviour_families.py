"""The behaviour-family benchmark's bookkeeping: intervals of a row, and which rows a new measurement replaces."""

import pytest

from labcore.benchmarks.behaviour_families import OLD_ROW_DEFAULTS, row_key, with_intervals
from labcore.sim.rollouts import wilson_interval


def test_a_rows_intervals_come_from_its_seeds():
    row = with_intervals({"bc_success_by_seed": [0.2, 0.4, 0.9], "bc_episodes_per_seed": 50})
    assert row["bc_success"] == pytest.approx(0.5)
    assert row["bc_ci95"] == pytest.approx(list(wilson_interval(75, 150)))  # 10 + 20 + 45 successes of 150 episodes
    half = 4.302653 * 0.360555 / 3 ** 0.5  # t(0.975, 2) * sd([0.2, 0.4, 0.9]) / sqrt(3)
    assert row["bc_seed_ci95"] == pytest.approx([0.5 - half, 0.5 + half], rel=1e-5)
    lo, hi = row["bc_ci95"]
    assert lo <= row["bc_success"] <= hi  # the notebook draws it as an error bar around the mean
    single = with_intervals({"bc_success_by_seed": [0.3], "bc_episodes_per_seed": 50})
    assert "bc_seed_ci95" not in single and single["bc_ci95"] == pytest.approx(list(wilson_interval(15, 50)))


def test_a_row_measured_again_replaces_only_itself():
    old = OLD_ROW_DEFAULTS | {"task": "Lift", "distractor": "uniform"}
    assert row_key(old) == ("Lift", "uniform", "homogeneous", 400)
    assert row_key(dict(old, episodes=200)) != row_key(old) and row_key(dict(old, dataset="heterogeneous")) != row_key(old)
