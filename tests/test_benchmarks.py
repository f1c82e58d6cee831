"""The benchmarks' baselines compute what the lab computes: only their speed differs."""

import numpy as np
import pytest
import torch

from labcore.benchmarks.course_report_code import CourseReportPolicy, course_report_dpo_epoch, course_report_dpo_loss
from labcore.learn import objectives as obj
from labcore.sim.models import GaussianMLPPolicy


def _policies():
    torch.manual_seed(0)
    lab = GaussianMLPPolicy()
    return lab, CourseReportPolicy.from_lab(lab)


def test_the_course_report_policy_is_the_lab_policy_with_other_names():
    lab, report = _policies()
    obs = torch.randn(7, 39)
    mu, std = report(obs)
    torch.testing.assert_close(mu, lab.mean(obs), rtol=0, atol=0)
    torch.testing.assert_close(std, torch.exp(lab.log_std).expand_as(mu), rtol=0, atol=0)


def test_the_course_report_dpo_loss_is_dpo_on_per_step_mean_log_probabilities():
    lab, report = _policies()
    reference = GaussianMLPPolicy()
    with torch.no_grad():  # move the policy away from the reference so the loss is not log 2
        for p in lab.mean_net.parameters():
            p.add_(0.01 * torch.randn_like(p))
    report, report_ref = CourseReportPolicy.from_lab(lab), CourseReportPolicy.from_lab(reference)
    obs_w, obs_l, act_w, act_l = torch.randn(20, 39), torch.randn(20, 39), torch.rand(20, 4) * 2 - 1, torch.rand(20, 4) * 2 - 1
    loss, stats = course_report_dpo_loss(report, report_ref, obs_w, act_w, obs_l, act_l, beta=0.5)
    expected = obj.dpo_loss(lab.log_prob(obs_w, act_w).mean(), lab.log_prob(obs_l, act_l).mean(),
                            reference.log_prob(obs_w, act_w).mean(), reference.log_prob(obs_l, act_l).mean(), 0.5)
    torch.testing.assert_close(loss, expected, rtol=1e-5, atol=1e-6)
    assert stats["accuracy"] == float(stats["margin"] > 0)


def test_the_course_report_dpo_epoch_takes_one_adam_step_per_minibatch():
    lab, report = _policies()
    ref = CourseReportPolicy.from_lab(lab)
    report.log_std.requires_grad = False
    rng = np.random.default_rng(0)
    pairs = [{"chosen": {"observations": rng.normal(size=(5, 39)), "actions": rng.uniform(-1, 1, (5, 4))},
              "rejected": {"observations": rng.normal(size=(5, 39)), "actions": rng.uniform(-1, 1, (5, 4))}, "label": 1.0}
             for _ in range(10)]
    optimizer = torch.optim.Adam([p for p in report.parameters() if p.requires_grad], lr=1e-3)
    course_report_dpo_epoch(report, ref, optimizer, pairs, np.zeros(39, np.float32), np.ones(39, np.float32), batch_size=4,
                            rng=np.random.RandomState(0))
    assert optimizer.state[report.mu_head.weight]["step"] == 3  # ceil(10 / 4) minibatches
    assert not torch.equal(report.mu_head.weight, ref.mu_head.weight)


def test_ppo_seed_spread_asks_for_a_seed_before_any_work():
    import pytest

    from labcore.benchmarks.ppo_seed_spread import spread

    with pytest.raises(ValueError, match="at least one PPO seed"):
        spread("smoke", [])


def test_the_committed_ppo_seed_spread_is_consistent_with_its_runs():
    import json

    from labcore.core.paths import RESULTS_DIR
    from labcore.studies.dpo_pipeline import SCALES

    record = json.loads((RESULTS_DIR / "ppo_seed_spread_lab.json").read_text())
    rates = [run["success_rate"] for run in record["ppo_by_seed"].values()]
    assert record["ppo_success_min"] == min(rates) and record["ppo_success_max"] == max(rates)
    for run in record["ppo_by_seed"].values():
        assert run["ci95"][0] <= run["success_rate"] <= run["ci95"][1]
        assert len(run["approx_kl_per_iteration"]) == SCALES[record["profile"]].ppo_iterations
    assert record["command"].startswith("python -m labcore.benchmarks.ppo_seed_spread") and "/work" not in record["command"]


def test_the_four_pass_baseline_gives_online_ppls_loss_and_gradient():
    import json

    from labcore.benchmarks.online_pair_loss_speed import four_pass_loss, random_segments
    from labcore.core.paths import RESULTS_DIR
    from labcore.online.contrastive import OnlinePreferenceConfig, online_pair_loss
    from labcore.online.sac import SquashedGaussianActor

    torch.manual_seed(0)
    actor = SquashedGaussianActor(6, 3, (16,), (-5.0, 2.0))
    batch = random_segments(4, 5, 6, 3, torch.Generator().manual_seed(2))
    config = OnlinePreferenceConfig(kl="exact")
    out = []
    for loss_of in (four_pass_loss, lambda a, b, c: online_pair_loss("ppl", a, b, c)):
        actor.zero_grad()
        loss = loss_of(actor, batch, config)
        loss.backward()
        out.append((loss.item(), torch.cat([p.grad.flatten() for p in actor.parameters()])))
    assert out[0][0] == pytest.approx(out[1][0], rel=1e-6)
    torch.testing.assert_close(out[0][1], out[1][1], rtol=1e-4, atol=1e-5)
    record = json.loads((RESULTS_DIR / "benchmark_online_pair_loss.json").read_text())
    assert record["command"].startswith("python -m labcore.benchmarks.online_pair_loss_speed") and "/work" not in record["command"]
