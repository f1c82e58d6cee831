import json

import numpy as np
import pytest
import torch
from scipy.stats import norm

from labcore.__main__ import main
from labcore.learn.bc import BCConfig, train_bc
from labcore.sim.rollouts import PolicySpec, collection_jobs, evaluate, run_jobs, wilson_interval


@pytest.mark.parametrize("k, n", [(0, 50), (37, 50), (50, 50), (3, 7)])
def test_wilson_interval_closed_form(k, n):
    z = norm.ppf(0.975)
    p = k / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z / (1 + z * z / n) * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    lo, hi = wilson_interval(k, n)
    assert lo == pytest.approx(max(0.0, centre - half), abs=1e-9) and hi == pytest.approx(min(1.0, centre + half), abs=1e-9)


def test_evaluate_dmc_point_mass():
    result = evaluate("dmc/point_mass-easy", PolicySpec("scripted", 0.0), n_seeds=1, n_goals=4, workers=1, progress=False)
    assert result.episodes == 4 and result.successes.dtype == bool
    assert result.success_rate == 1.0 and result.ci95[1] == 1.0


def test_bc_is_seeded_and_learns():
    eps = run_jobs(collection_jobs("dmc/point_mass-easy", 6, seed=0, max_episode_steps=40), [PolicySpec("scripted", 0.0)], workers=1, progress=False)
    cfg = BCConfig(epochs=15, batch_size=64, successful_only=False, seed=5)
    a, hist = train_bc(eps, cfg, progress=False)
    b, _ = train_bc(eps, cfg, progress=False)
    for x, y in zip(a.state_dict().values(), b.state_dict().values()):
        torch.testing.assert_close(x, y)
    assert hist[-1] < 0.5 * hist[0]
    assert torch.all(a.log_std == -1.0)


def test_cli_collect_train_evaluate(tmp_path, capsys):
    data, ckpt, out = tmp_path / "demos-v0", tmp_path / "bc.pt", tmp_path / "eval.json"
    assert main(["collect", "--env", "dmc/point_mass-easy", "--policy", "scripted", "--noise", "0.05", "--episodes", "4",
                 "--seed", "1", "--out", str(data), "--workers", "1", "--max-steps", "150"]) == 0
    assert main(["train-bc", "--data", str(data), "--out", str(ckpt), "--epochs", "2"]) == 0
    assert main(["evaluate", "--env", "dmc/point_mass-easy", "--policy", str(ckpt), "--seeds", "1", "--goals", "2",
                 "--out", str(out), "--workers", "1", "--max-steps", "30"]) == 0
    result = json.loads(out.read_text())
    assert {"success_rate", "ci95", "episodes", "mean_return"} <= set(result) and result["episodes"] == 2
    assert main(["evaluate", "--env", "metaworld/nope-v3", "--policy", "scripted", "--seeds", "1", "--out", str(out)]) == 2
    assert "unknown environment id" in capsys.readouterr().err


def test_reproduce_robosuite_refuses_other_tasks(capsys):
    from labcore.__main__ import main

    assert main(["reproduce", "robosuite-dpo", "--task", "Stack", "--profile", "smoke", "--out", "unused.json"]) == 2
    assert "Lift only" in capsys.readouterr().err


def test_recorded_commands_carry_no_machine_paths(monkeypatch):
    import sys

    from labcore.__main__ import recorded_command
    from labcore.core.paths import REPO_ROOT

    out = str(REPO_ROOT / "assets" / "results" / "x.json")
    monkeypatch.setattr(sys, "argv", ["labcore", "reproduce", "ppl-study", "--out", out, "--task", "bin-picking-v3"])
    assert recorded_command() == "python -m labcore reproduce ppl-study --out assets/results/x.json --task bin-picking-v3"


def test_share_at_limits_by_hand_and_on_bad_input():
    import numpy as np
    import pytest

    from labcore.sim.rollouts import share_at_limits

    assert share_at_limits(np.array([[1.0, 0.0], [-0.9995, 0.5]])) == 0.5
    assert share_at_limits(np.array([[0.6, 0.0]]), tolerance=0.5) == 0.5
    for bad in (np.zeros(4), np.array([[np.nan, 0.0]])):
        with pytest.raises(ValueError, match="NaN"):
            share_at_limits(bad)


def test_first_lift_step_by_hand_and_on_bad_input():
    import numpy as np
    import pytest

    from labcore.studies.lift import first_lift_step

    assert first_lift_step(np.array([0.82, 0.84, 0.8401, 0.9])) == 2
    assert first_lift_step(np.full(10, 0.82)) == -1
    with pytest.raises(ValueError, match="1-D"):
        first_lift_step(np.zeros((2, 2)))


def test_the_committed_lift_result_has_a_competent_reference_and_its_scripted_ceiling():
    """Issue 13, item 4: at paper scale the BC reference succeeds in at least 90% of at least 200 episodes (it was 37%
    with the first scripted controller), and the file records the scripted controller on the same episodes."""
    import json

    from labcore.core.paths import RESULTS_DIR

    result = json.loads((RESULTS_DIR / "robosuite-dpo_paper.json").read_text())
    bc, scripted = result["methods"]["bc"], result["scripted_controller"]
    assert bc["episodes"] >= 200 and bc["success_rate"] >= 0.9
    assert scripted["episodes"] == bc["episodes"] and scripted["policy_id"].startswith("scripted/lift-v2/")
    assert result["pairs"]["success_vs_failure"] >= 500, "enough success-versus-failure pairs for DPO to act on"
    investigation = json.loads((RESULTS_DIR / "lift_reference.json").read_text())
    v1 = {r["controller"]: r for r in investigation["controllers"]}["v1"]["bc"]
    assert v1["400"]["success_rate"] < 0.5 < 0.9 < v1["200"]["success_rate"], "the finding the controller change answers"
