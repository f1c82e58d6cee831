"""The preference trainer, RLHF and the reproduce command on small real data."""

import json

import numpy as np
import pytest
import torch

from labcore.data.labels import report_rule_pairs
from labcore.learn.pair_training import METHODS, EpisodeTensors, PairIndex, PreferenceConfig, train_preferences
from labcore.learn.rlhf import RLHFConfig, rwr_finetune, train_reward_model
from labcore.sim.models import GaussianMLPConfig, GaussianMLPPolicy
from labcore.sim.rollouts import PolicySpec, collection_jobs, run_jobs


@pytest.fixture(scope="module")
def small_data():
    eps = run_jobs(collection_jobs("dmc/point_mass-easy", 12, seed=0, max_episode_steps=30,
                                   policy_indices=[i % 2 for i in range(12)]),
                   [PolicySpec("scripted", 0.1), PolicySpec("scripted", 0.8)], workers=1, progress=False)
    for i, e in enumerate(eps):
        e.episode_id = i
        e.success[:] = e.job.policy_index == 0  # a stand-in success flag: the low-noise policy "succeeds"
    pairs = report_rule_pairs(eps, 4, np.random.default_rng(0))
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


def test_a_reward_model_fitted_in_bfloat16_matches_float32_and_learns(small_data):
    from labcore.learn.rlhf import RewardModel

    eps, pairs, data, reference = small_data
    torch.manual_seed(0)
    model = RewardModel(data.obs.shape[-1], data.actions.shape[-1])
    torch.testing.assert_close(model(data.obs[:2], data.actions[:2], "bfloat16"), model(data.obs[:2], data.actions[:2]), atol=0.05, rtol=0.05)
    with pytest.raises(ValueError, match="precision"):
        model(data.obs[:2], data.actions[:2], "float16")
    index = PairIndex.from_pairs(pairs, eps, data.obs.shape[1])
    fitted, history = train_reward_model(data, index, RLHFConfig(reward_epochs=30, batch_size=8, reward_lr=1e-3, precision="bfloat16"), progress=False)
    assert history[-1]["accuracy"] > 0.9 and history[-1]["loss"] < history[0]["loss"]
    assert all(p.dtype == torch.float32 for p in fitted.parameters())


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
    assert sorted(p.name for p in (tmp_path / "rrd").iterdir()) == [f"bin-picking-v3_smoke_{m}.rrd" for m in ("dpo", "dpop_inside", "dpop_outside", "rlhf_ppo")]
    result = json.loads(out.read_text())
    assert set(result["methods"]) == {"bc", "dpo", "dpop_outside", "dpop_inside", "rlhf_rwr", "rlhf_ppo"}
    assert len(result["methods"]["rlhf_ppo"]["learned_return_per_iteration"]) == result["scale"]["ppo_iterations"]
    for name, entry in result["methods"].items():
        assert {"success_rate", "ci95", "episodes", "mean_return"} <= set(entry)
        if name.startswith("dpo"):
            assert len(entry["logp_chosen_per_epoch"]) == result["scale"]["epochs"] + 1
    # the same seed giving the same numbers: tests/test_sweep.py runs this pipeline twice more (whole and as cells, in
    # this process and on Ray) and compares them number for number


def test_windows_are_derived_and_must_be_contiguous():
    window = torch.tensor([[0, 1, 1, 0, 0], [1, 1, 1, 1, 1.0]])
    index = PairIndex(torch.tensor([0, 1]), torch.tensor([1, 0]), window, window.flip(0))
    assert index.start_w.tolist() == [1, 0] and index.length_w.tolist() == [2, 5]
    assert index.start_l.tolist() == [0, 1] and index.length_l.tolist() == [5, 2]
    with pytest.raises(ValueError, match="contiguous"):
        PairIndex(torch.tensor([0]), torch.tensor([1]), torch.tensor([[1, 0, 1.0]]), torch.tensor([[1, 1, 1.0]]))
    with pytest.raises(ValueError, match="non-empty"):
        PairIndex(torch.tensor([0]), torch.tensor([1]), torch.zeros(1, 3), torch.ones(1, 3))


def test_gather_windows_cuts_each_row():
    from labcore.learn.pair_training import gather_windows

    x = torch.arange(2 * 6).reshape(2, 6)  # [N=2, T=6]
    out = gather_windows(x, torch.tensor([1, 0]), torch.tensor([2, 4]), 3)
    assert out.tolist() == [[8, 9, 10], [4, 5, 5]]  # past the end repeats the last step


def test_ppl_counts_discounts_from_the_segment_start(small_data):
    """The trainer's PPL loss on windows equals ppl_loss on the hand-cut segments (segment-relative t)."""
    from labcore.learn import objectives as obj
    from labcore.learn.pair_training import pair_losses

    eps, _, data, reference = small_data
    T = data.obs.shape[1]
    steps = torch.arange(T)
    ww, wl = ((steps >= 5) & (steps < 15)).float(), ((steps >= 12) & (steps < 22)).float()
    index = PairIndex(torch.tensor([0]), torch.tensor([1]), ww[None], wl[None])
    cfg = PreferenceConfig(method="ppl", alpha=0.3, gamma=0.9, horizon=4)
    with torch.no_grad():
        ref_logp = reference.log_prob(data.obs, data.actions)
        got = pair_losses(reference, data, ref_logp, index, torch.tensor([0]), cfg)["loss"]

        def side(e, a, b):
            mu = reference.mean(data.obs[e, a:b])
            std = torch.exp(reference.log_std).expand_as(mu)
            kl = obj.gaussian_kl(data.behaviour_mean[e, a:b], data.behaviour_std[e, a:b], mu, std)
            return reference.log_prob(data.obs[e, a:b], data.actions[e, a:b])[None], kl[None]

        (lw, kw), (ll, kl_) = side(0, 5, 15), side(1, 12, 22)
        expected = obj.ppl_loss(lw, ll, kw, kl_, 0.3, 0.9, 4)
    torch.testing.assert_close(got, expected)


def test_checkpoints_are_written_during_training(small_data, tmp_path):
    from labcore.sim.models import load_policy

    eps, pairs, data, reference = small_data
    index = PairIndex.from_pairs(pairs, eps, data.obs.shape[1])
    result = train_preferences(reference, data, index, PreferenceConfig(method="cpl", epochs=5, batch_size=8, lr=1e-3),
                               progress=False, checkpoint_dir=tmp_path, checkpoint_every=2)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cpl_epoch2.pt", "cpl_epoch4.pt", "cpl_epoch5.pt"]
    final = load_policy(tmp_path / "cpl_epoch5.pt")
    for x, y in zip(final.state_dict().values(), result.policy.state_dict().values()):
        torch.testing.assert_close(x, y)
    blob = torch.load(tmp_path / "cpl_epoch2.pt", weights_only=False)
    assert len(blob["training"]["history"]) == 3  # epochs 0, 1, 2


def test_bc_on_executed_actions_uses_what_a_label_free_dataset_holds(small_data):
    from labcore.learn.bc import demonstration_arrays

    eps = small_data[0]
    obs, targets = demonstration_arrays(eps, successful_only=False, target="executed_action")
    np.testing.assert_array_equal(targets, np.concatenate([e.actions for e in eps]))
    obs, targets = demonstration_arrays(eps, successful_only=False)
    np.testing.assert_array_equal(targets, np.concatenate([np.clip(e.action_mean, -1, 1) for e in eps]))
    with pytest.raises(ValueError, match="target"):
        demonstration_arrays(eps, successful_only=False, target="mean")


def test_ppo_update_moves_the_mean_towards_rewarded_actions():
    """A one-step bandit in disguise: reward = first action coordinate; PPO must raise the mean's first coordinate."""
    from labcore.learn.ppo import PPOConfig, ValueNet, ppo_update

    torch.manual_seed(0)
    policy = GaussianMLPPolicy(GaussianMLPConfig(obs_dim=3, act_dim=2, hidden=(16,)))
    value = ValueNet(3, hidden=(16,))
    E, T = 64, 10
    obs = torch.randn(E, T + 1, 3)
    with torch.no_grad():
        actions = policy.mean(obs[:, :-1]) + torch.exp(policy.log_std) * torch.randn(E, T, 2)
    batch = {"obs": obs, "actions": actions, "done": torch.zeros(E, T)}
    rewards = actions[..., 0]
    cfg = PPOConfig(ppo_epochs=8, minibatch=128, policy_lr=3e-3, value_lr=3e-3)
    opts = (torch.optim.Adam(policy.parameters(), lr=cfg.policy_lr), torch.optim.Adam(value.parameters(), lr=cfg.value_lr))
    with torch.no_grad():
        before = policy.mean(obs[:, :-1])[..., 0].mean()
    stats = ppo_update(policy, value, batch, rewards, opts, cfg, torch.Generator().manual_seed(0), value_only_epochs=2)
    with torch.no_grad():
        after = policy.mean(obs[:, :-1])[..., 0].mean()
    assert after > before + 0.05
    assert 0 <= stats["clip_fraction"] <= 1 and stats["approx_kl"] >= 0


def test_ppo_finetune_runs_on_a_real_environment():
    from labcore.learn.ppo import PPOConfig, ppo_finetune
    from labcore.learn.rlhf import RewardModel

    torch.manual_seed(0)
    reference = GaussianMLPPolicy(GaussianMLPConfig(obs_dim=4, act_dim=2, hidden=(16,)))
    reward = RewardModel(4, 2, hidden=(16,))
    seen = []
    policy, history = ppo_finetune(reference, reward, "dmc/point_mass-easy", PPOConfig(iterations=2, episodes_per_iteration=2, minibatch=256),
                                   workers=1, on_epoch=[lambda it, m: seen.append(it)], progress=False)
    assert seen == [1, 2] and len(history) == 2
    assert {"learned_return", "env_return", "rollout_success_rate", "policy_loss", "value_loss", "approx_kl"} <= set(history[0])
    assert not torch.equal(policy.mean_net[0].weight, reference.mean_net[0].weight)


def test_bfloat16_forward_matches_float32_and_trains(small_data):
    from labcore.learn.pair_training import bfloat16_mean

    eps, pairs, data, reference = small_data
    obs = data.obs[:3]
    torch.testing.assert_close(bfloat16_mean(reference, obs), reference.mean(obs), atol=0.05, rtol=0.05)
    with pytest.raises(ValueError, match="obs_dim"):
        bfloat16_mean(reference, torch.zeros(2, 5))
    index = PairIndex.from_pairs(pairs, eps, data.obs.shape[1])
    cfg = PreferenceConfig(method="cpl", epochs=4, batch_size=8, lr=1e-3, precision="bfloat16")
    result = train_preferences(reference, data, index, cfg, progress=False)
    assert result.history[-1]["loss"] < result.history[0]["loss"]
    assert all(p.dtype == torch.float32 for p in result.policy.parameters())  # the optimiser keeps float32 weights


def test_a_custom_loss_drives_the_same_trainer(small_data):
    from labcore.learn import objectives as obj

    eps, pairs, data, reference = small_data
    index = PairIndex.from_pairs(pairs, eps, data.obs.shape[1])
    cfg = PreferenceConfig(method="dpo", epochs=2, batch_size=8, lr=1e-3, beta=0.5)
    library = train_preferences(reference, data, index, cfg, progress=False)
    own = train_preferences(reference, data, index, cfg, progress=False, loss_fn=lambda pw, pl, rw, rl: obj.dpo_loss(pw, pl, rw, rl, 0.5))
    assert [h["loss"] for h in own.history] == pytest.approx([h["loss"] for h in library.history], rel=1e-6)
    with pytest.raises(ValueError, match="shape"):
        train_preferences(reference, data, index, cfg, progress=False, loss_fn=lambda pw, pl, rw, rl: (pw - pl).sum())
    with pytest.raises(ValueError, match="DPO-family"):
        train_preferences(reference, data, index, PreferenceConfig(method="cpl", epochs=1), progress=False,
                          loss_fn=lambda pw, pl, rw, rl: pw)


@pytest.mark.parametrize("precision", ["float32", "bfloat16"])
def test_multi_tensor_adam_takes_the_single_tensor_steps_bit_for_bit(small_data, monkeypatch, precision):
    eps, pairs, data, reference = small_data
    index = PairIndex.from_pairs(pairs, eps, data.obs.shape[1])
    cfg = PreferenceConfig(method="dpo", epochs=3, lr=1e-3, batch_size=4, precision=precision)
    fast = train_preferences(reference, data, index, cfg, progress=False).policy
    single_tensor = torch.optim.Adam
    monkeypatch.setattr(torch.optim, "Adam", lambda params, lr, foreach: single_tensor(params, lr=lr, foreach=False))
    slow = train_preferences(reference, data, index, cfg, progress=False).policy
    changed = [not torch.equal(p, q) for p, q in zip(fast.parameters(), reference.parameters())]
    assert any(changed)  # the steps moved the policy ...
    for p, q in zip(fast.parameters(), slow.parameters()):
        assert torch.equal(p, q)  # ... to exactly the same place
