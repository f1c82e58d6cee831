"""Intervals over training seeds and the area under a learning curve, against hand values."""

import pytest

from labcore.core.seed_stats import area_under_curve
from labcore.studies.equal_feedback import seed_level, summarise


def test_area_under_a_curve_by_hand():
    assert area_under_curve([0, 1, 2], [0, 1, 1]) == pytest.approx(0.75)  # a triangle of 0.5 and a unit square, over 2
    assert area_under_curve([0, 10, 30], [1, 1, 1]) == pytest.approx(1.0)
    assert area_under_curve([0, 10, 30], [0, 1, 0]) == pytest.approx(0.5)  # uneven steps: (5 + 10) / 30
    with pytest.raises(ValueError, match="increasing"):
        area_under_curve([0, 2, 1], [0, 1, 1])
    with pytest.raises(ValueError, match="at least two points"):
        area_under_curve([0], [1])


def test_the_online_summary_reports_seeds_as_the_unit():
    from scipy import stats

    def run(method, seed, success):
        curve = {"env_steps": [0, 50, 100], "queries": [0, 5, 10], "success": success, "mean_return": [0.0, 1.0, 2.0], "wall_s": [0, 1, 2]}
        return {"env_id": "t", "method": method, "seed": seed, "curve": curve, "final_successes": [success[-1] == 1.0] * 2,
                "wall_s": 2.0, "queries": 10, "notes": {"distinct_queries": 10}}

    runs = [run("pebble", 0, [0.0, 1.0, 1.0]), run("pebble", 1, [0.0, 0.0, 0.0]), run("pebble", 2, [0.0, 1.0, 1.0]),
            run("ppl", 0, [0.0, 0.0, 1.0]), run("ppl", 1, [0.0, 0.0, 1.0]), run("ppl", 2, [0.0, 0.0, 1.0])]
    task = summarise(runs)["t"]
    pebble, ppl = task["methods"]["pebble"], task["methods"]["ppl"]
    assert pebble["final_success_by_seed"] == [1.0, 0.0, 1.0] and pebble["auc_by_seed"] == pytest.approx([0.75, 0.0, 0.75])
    half = stats.t.ppf(0.975, 2) * (1 / 3) ** 0.5 / 3 ** 0.5  # sd of (1, 0, 1) is sqrt(1/3)
    assert pebble["final_success_seed_mean"] == pytest.approx(2 / 3)
    assert pebble["final_success_seed_ci95"] == pytest.approx([max(0.0, 2 / 3 - half), min(1.0, 2 / 3 + half)])
    assert ppl["auc_by_seed"] == pytest.approx([0.25] * 3) and ppl["auc_seed_ci95"] == pytest.approx([0.25, 0.25])
    assert ppl["distinct_queries"] == [10, 10, 10]
    d, lo, hi = task["comparisons"]["ppl_minus_pebble_auc_over_seeds"]
    assert d == pytest.approx(0.25 - 0.5) and lo < d < hi
    assert seed_level([run("ppl", 0, [0.0, 1.0, 1.0])["curve"]])["auc_seed_ci95"] is None, "one seed: no interval"
