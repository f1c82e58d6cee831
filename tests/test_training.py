"""The preference trainer, RLHF and the reproduce command on small real data."""

import json

import numpy as np
import pytest
import torch

from labcore.labels import seed2_episode_pairs
from labcore.models import GaussianMLPConfig, GaussianMLPPolicy
from labcore.rlhf import RLHFConfig, rwr_finetune, train_reward_model
from labcore.rollouts import PolicySpec, collection_jobs, run_jobs
from labcore.training import METHODS, EpisodeTensors, PairIndex, PreferenceConfig, train_preferences


@pytest.fixture(scope="module")
def small_data():
    eps = run_jobs(collection_jobs("dmc/point_mass-easy", 12, seed=0, max_episode_steps=30,
                                   policy_indices=[i % 2 for i in range(12)]),
                   [PolicySpec("scripted", 0.1), PolicySpec("scripted", 0.8)], workers=1, progress=False)
    for i, e in enumerate(eps):
        e.episode_id = i
        e.success[:] = e.job.policy_index == 0  # a stand-in success flag: the low-noise policy "succeeds"
    pairs = seed2_episode_pairs(eps, 4, np.random.default_rng(0))
    data = EpisodeTensors.from_episodes(eps)
    torch.manual_seed(0)
    reference = GaussianMLPPolicy(GaussianMLPConfig(obs_dim=4, act_dim=2, hidden=(32, 32)))
    return eps, pairs, data, reference


def test_pairs_are_oriented_and_ties_dropped(small_data):
    eps, pairs, data, _ = small_data
    index = PairIndex.from_pairs(pairs, eps, data.obs.shape[1])
    strict = [p for p in pairs if p.label != 0.5]
    assert len(index) == len(strict)
    for k in range(len(index)):
        assert eps[int(index.episode_w[k])].succeeded  # the preferred side is the successful one here


@pytest.mark.parametrize("method", METHODS)
def test_every_method_trains_and_lowers_its_loss(small_data, method):
    eps, pairs, data, reference = small_data
    index = PairIndex.from_pairs(pairs, eps, data.obs.shape[1])
    before = {k: v.clone() for k, v in reference.state_dict().items()}
    cfg = PreferenceConfig(method=method, epochs=5, batch_size=8, lr=1e-3, beta=0.5, lam=0.5)
    result = train_preferences(reference, data, index, cfg, progress=False)
    first, last = result.history[0], result.history[-1]
    assert len(result.history) == 6 and np.isfinite(last["loss"])
    assert last["loss"] < first["loss"]
    assert {"accuracy", "logp_chosen", "logp_rejected", "mean_abs_action_mean"} <= set(last)
    # the reference stays frozen while the copy moves
    for k, v in reference.state_dict().items():
        torch.testing.assert_close(v, before[k])
    assert not torch.equal(result.policy.mean_net[0].weight, reference.mean_net[0].weight)


def test_training_is_seeded(small_data):
    eps, pairs, data, reference = small_data
    index = PairIndex.from_pairs(pairs, eps, data.obs.shape[1])
    cfg = PreferenceConfig(method="dpo", epochs=2, batch_size=8, lr=1e-3, seed=3)
    a = train_preferences(reference, data, index, cfg, progress=False)
    b = train_preferences(reference, data, index, cfg, progress=False)
    for x, y in zip(a.policy.state_dict().values(), b.policy.state_dict().values()):
        torch.testing.assert_close(x, y)


def test_reward_model_learns_the_preferences_and_rwr_runs(small_data):
    eps, pairs, data, reference = small_data
    index = PairIndex.from_pairs(pairs, eps, data.obs.shape[1])
    cfg = RLHFConfig(reward_epochs=30, rwr_epochs=2, batch_size=8, reward_lr=1e-3, rwr_lr=1e-3)
    model, history = train_reward_model(data, index, cfg, progress=False)
    assert history[-1]["accuracy"] > 0.9 and history[-1]["loss"] < history[0]["loss"]
    policy, weights = rwr_finetune(reference, data, model, cfg, progress=False)
    assert weights.mean().item() == pytest.approx(1.0, rel=1e-5)
    # rollouts of the preferred (low-noise) policy get the larger weights
    preferred = torch.tensor([e.job.policy_index == 0 for e in eps])
    assert weights[preferred].mean() > weights[~preferred].mean()


def test_training_curves_stream_to_rerun(small_data, tmp_path):
    from labcore.viz.rerun_metrics import RerunMetricsLogger, read_scalar_series

    eps, pairs, data, reference = small_data
    index = PairIndex.from_pairs(pairs, eps, data.obs.shape[1])
    logger = RerunMetricsLogger(tmp_path / "dpo.rrd", recording_name="dpo")
    result = train_preferences(reference, data, index, PreferenceConfig(method="dpo", epochs=3, batch_size=8, lr=1e-3), on_epoch=[logger], progress=False)
    logger.close()
    series = read_scalar_series(tmp_path / "dpo.rrd")
    for name in ("loss", "accuracy", "logp_chosen", "logp_rejected", "mean_abs_action_mean"):
        assert [e for e, _ in series[f"train/{name}"]] == [0, 1, 2, 3], name  # one value per epoch
        assert [v for _, v in series[f"train/{name}"]] == pytest.approx([h[name] for h in result.history])


def test_reproduce_smoke(tmp_path):
    from labcore.__main__ import main

    out = tmp_path / "result.json"
    assert main(["reproduce", "metaworld-dpo", "--task", "bin-picking-v3", "--profile", "smoke", "--out", str(out),
                 "--rrd-dir", str(tmp_path / "rrd")]) == 0
    assert sorted(p.name for p in (tmp_path / "rrd").iterdir()) == [f"bin-picking-v3_smoke_{m}.rrd" for m in ("dpo", "dpop_inside", "dpop_outside")]
    result = json.loads(out.read_text())
    assert set(result["methods"]) == {"bc", "dpo", "dpop_outside", "dpop_inside", "rlhf_rwr"}
    for name, entry in result["methods"].items():
        assert {"success_rate", "ci95", "episodes", "mean_return"} <= set(entry)
        if name.startswith("dpo"):
            assert len(entry["logp_chosen_per_epoch"]) == result["scale"]["epochs"] + 1
