"""The PPL study's protocol (notebook 04): bounded behaviour densities, state restore, regret labels,
CPL+BC as released, P-IQL's pieces, the segment trainer and resumable cell files."""

import dataclasses
import json
import math

import numpy as np
import pytest
import torch
from scipy import integrate

from labcore.data.oracle import SimulatorSnapshot, discounted_sum, expert_rollout, oracle_values, regret_score
from labcore.learn import objectives as obj
from labcore.learn.piql import PIQLConfig, advantage_weights, expectile_loss, train_piql
from labcore.sim.envs import LAB_METAWORLD_TASKS, make_env
from labcore.sim.models import GaussianMLPConfig, policy_from_config
from labcore.studies import policy_label as study
from labcore.sim.policies import (
    UniformMixtureScriptedPolicy, mislocated, mislocation_for, mixture_policy, mixture_policy_of, sample_action, scripted_policy,
    squashed_gaussian_log_density, uniform_mixture_log_density,
)
from labcore.data.segment_data import SegmentPool, dense_batch, expert_share, grid_segments, preference_targets, sparse_comparisons
from labcore.learn.pair_training import EpisodeTensors
from labcore.learn.segment_training import METHOD_DEFAULTS, SegmentTrainingConfig, train_on_segments
from labcore.sim.replay import replay_states
from labcore.sim.rollouts import EpisodeJob, PolicySpec, collection_jobs, run_episode, run_jobs


# --- densities of bounded policies -------------------------------------------------------------

def test_squashed_and_mixture_densities_integrate_to_one():
    m, s = np.array([0.7]), np.array([0.3])
    q = integrate.quad(lambda a: math.exp(squashed_gaussian_log_density(np.array([a]), m, s)), -1, 1, points=[np.tanh(0.7)], limit=200)[0]
    assert q == pytest.approx(1.0, abs=1e-6)
    p = integrate.quad(lambda a: math.exp(uniform_mixture_log_density(np.array([a]), 0.4, m, s)), -1, 1, points=[np.tanh(0.7)], limit=200)[0]
    assert p == pytest.approx(1.0, abs=1e-6)
    # hand value: a = tanh(0.7) sits at the Gaussian's mean, so q(a) = N(0; 0, s^2) / (1 - a^2)
    a = np.tanh(0.7)
    expected = -0.5 * math.log(2 * math.pi) - math.log(0.3) - math.log(1 - a * a)
    assert float(squashed_gaussian_log_density(np.array([a]), m, s)) == pytest.approx(expected)
    assert float(uniform_mixture_log_density(np.array([a]), 0.4, m, s)) == pytest.approx(math.log(0.4 * 0.5 + 0.6 * math.exp(expected)))
    with pytest.raises(ValueError, match="strictly inside"):
        squashed_gaussian_log_density(np.array([1.0]), m, s)


def test_mixture_policy_records_the_exact_density_of_the_executed_action():
    policy = mixture_policy("metaworld/door-open-v3", 0.4)
    env = make_env("metaworld/door-open-v3", goal=1)
    obs, _ = env.reset(seed=3)
    rng = np.random.default_rng(0)
    for _ in range(20):
        step = sample_action(policy, obs, rng, -np.ones(4), np.ones(4))
        assert np.array_equal(step.sampled, step.executed) and np.all(np.abs(step.executed) < 1)
        mean = policy.pre_tanh_mean(obs)
        assert step.log_prob == pytest.approx(float(uniform_mixture_log_density(step.executed, 0.4, mean, np.full(4, 0.1))))
        obs, *_ = env.step(step.executed.astype(np.float32))
    reverse = UniformMixtureScriptedPolicy("door-open-v3", 0.3, distractor="reverse")
    step = sample_action(reverse, obs, np.random.default_rng(1), -np.ones(4), np.ones(4))
    mean = reverse.pre_tanh_mean(obs)
    back = -mean
    back[-1] = mean[-1]
    by_hand = np.logaddexp(math.log(0.3) + squashed_gaussian_log_density(step.executed, back, np.full(4, 0.1)),
                           math.log(0.7) + squashed_gaussian_log_density(step.executed, mean, np.full(4, 0.1)))
    assert step.log_prob == pytest.approx(float(by_hand))


def test_the_mislocating_mixture_scores_the_expert_for_moved_objects_exactly():
    from labcore.sim.policies import MISLOCATION, mislocated

    policy = UniformMixtureScriptedPolicy("sweep-into-v3", 0.35, distractor="mislocate")
    env = make_env("metaworld/sweep-into-v3", goal=2)
    obs, _ = env.reset(seed=4)
    moved = mislocated(obs)
    assert np.allclose(moved[4:7] - obs[4:7], MISLOCATION) and np.allclose(moved[-3:] - obs[-3:], MISLOCATION)
    assert np.array_equal(np.delete(moved, [4, 5, 6, 36, 37, 38]), np.delete(obs, [4, 5, 6, 36, 37, 38])), "nothing else moves"
    rng = np.random.default_rng(2)
    for _ in range(15):
        step = sample_action(policy, obs, rng, -np.ones(4), np.ones(4))
        mean, wrong = policy.pre_tanh_mean(obs), policy.pre_tanh_mean(mislocated(obs))
        by_hand = np.logaddexp(math.log(0.35) + squashed_gaussian_log_density(step.executed, wrong, np.full(4, 0.1)),
                               math.log(0.65) + squashed_gaussian_log_density(step.executed, mean, np.full(4, 0.1)))
        assert step.log_prob == pytest.approx(float(by_hand))
        obs, *_ = env.step(step.executed.astype(np.float32))
    with pytest.raises(ValueError, match="observation"):
        policy.log_density(step.executed, mean)


def test_each_task_keeps_one_behaviour_family_and_uniform_cells_keep_their_protocol():
    from labcore.data.calibration import FAMILIES

    assert set(study.BEHAVIOUR_FAMILIES) == set(study.PPL_TASKS) | {"Lift"} and set(study.BEHAVIOUR_FAMILIES.values()) <= set(FAMILIES)
    scale = study.SCALES["paper"]
    uniform = study.protocol(scale, "bin-picking-v3", "homogeneous", "cpl")
    assert "behaviour_family" not in uniform, "cells made before the second family existed keep their hashes"
    moved = study.protocol(scale, "sweep-into-v3", "homogeneous", "cpl")
    assert moved["behaviour_family"]["family"] == "mislocate"
    spec = study.behaviour_specs("sweep-into-v3", "heterogeneous")
    assert [s.distractor for s in spec] == ["mislocate", "mislocate"] and spec[0].epsilon > spec[1].epsilon
    with pytest.raises(ValueError, match="behaviour family"):
        study.behaviour_family("reach-v3")


def test_truncated_density_integrates_to_one_and_matches_scipy():
    from scipy.stats import truncnorm

    from labcore.sim.policies import truncated_gaussian_log_density

    m, s = np.array([0.8]), np.array([0.4])
    q = integrate.quad(lambda a: math.exp(truncated_gaussian_log_density(np.array([a]), m, s)), -1, 1)[0]
    assert q == pytest.approx(1.0, abs=1e-9)
    a = np.array([0.3, -0.9])
    mean, std = np.array([0.5, -0.2]), np.array([0.3, 0.6])
    expected = truncnorm.logpdf(a, (-1 - mean) / std, (1 - mean) / std, loc=mean, scale=std).sum()
    assert float(truncated_gaussian_log_density(a, mean, std)) == pytest.approx(expected)


@pytest.mark.parametrize("bounded", ["squash", "truncate"])
def test_bounded_policy_scores_its_own_samples_exactly(bounded):
    torch.manual_seed(0)
    policy = policy_from_config(GaussianMLPConfig(obs_dim=5, act_dim=3, init_log_std=-0.5, **{bounded: True}))
    obs = np.random.default_rng(2).normal(size=5)
    step = sample_action(policy, obs, np.random.default_rng(3), -np.ones(3), np.ones(3))
    with torch.no_grad():
        logp = float(policy.log_prob(torch.tensor(obs, dtype=torch.float32)[None], torch.tensor(step.executed, dtype=torch.float32)[None]))
    assert logp == pytest.approx(step.log_prob, rel=1e-4)
    det = sample_action(policy, obs, np.random.default_rng(3), -np.ones(3), np.ones(3), deterministic=True)
    assert np.allclose(det.executed, np.tanh(step.mean))


@pytest.mark.parametrize("task", LAB_METAWORLD_TASKS)
def test_experts_leave_the_observation_alone_and_stored_observations_are_the_simulators(task):
    env_id = f"metaworld/{task}"
    expert = scripted_policy(env_id, 0.0)
    env = make_env(env_id, goal=2, benchmark_seed=1000, max_episode_steps=25)
    obs, _ = env.reset(seed=0)
    before = obs.copy()
    expert.action_distribution(obs)
    assert np.array_equal(obs, before), "the expert changed the array it was given"
    episode = run_episode(env, scripted_policy(env_id, 0.3), EpisodeJob(env=collection_jobs(env_id, 3, 0)[2].env, seed=7))
    assert sum(1 for _ in replay_states(episode, env)) == len(episode) + 1  # raises if any stored observation is off


# --- state restore and regret labels ------------------------------------------------------------

@pytest.mark.parametrize("task", ["door-open-v3", "bin-picking-v3", "drawer-open-v3", "sweep-into-v3"])
def test_restore_reproduces_an_expert_continuation_bit_for_bit(task):
    env_id = f"metaworld/{task}"
    env = make_env(env_id, goal=4, benchmark_seed=1000)
    noisy, expert = mixture_policy(env_id, 0.4), scripted_policy(env_id, 0.0)
    rng = np.random.default_rng(0)
    obs, _ = env.reset(seed=1)
    for t in range(70):
        if t in (5, 30, 69):
            snapshot = SimulatorSnapshot.capture(env)
            first = expert_rollout(env, obs, expert, 60)
            snapshot.restore(env)
            again = expert_rollout(env, obs, expert, 60)
            snapshot.restore(env)
            assert np.array_equal(first[0], again[0]) and np.array_equal(first[1], again[1]), f"step {t}"
        obs, *_ = env.step(sample_action(noisy, obs, rng, -np.ones(4), np.ones(4)).executed.astype(np.float32))
    # and the episode goes on exactly as if nothing had been simulated in between
    fresh = make_env(env_id, goal=4, benchmark_seed=1000)
    obs2, _ = fresh.reset(seed=1)
    rng = np.random.default_rng(0)
    for _ in range(70):
        obs2, *_ = fresh.step(sample_action(noisy, obs2, rng, -np.ones(4), np.ones(4)).executed.astype(np.float32))
    assert np.array_equal(obs, obs2)


def test_regret_score_hand_case():
    # rewards (1, 2), gamma 0.5: 1 + 0.5*2 + 0.25*V_last - V_first = 2 + 0.25*8 - 3 = 1
    assert regret_score(np.array([[1.0, 2.0]]), np.array([3.0]), np.array([8.0]), 0.5)[0] == pytest.approx(1.0)
    # an expert segment scored against the expert's own value telescopes to zero
    r = np.array([4.0, 1.0, 2.0, 5.0])
    v = [discounted_sum(r[k:], 0.9) for k in range(5)]
    assert regret_score(r[None, 1:3], np.array([v[1]]), np.array([v[3]]), 0.9)[0] == pytest.approx(0.0)


@pytest.mark.parametrize("env_id, steps, at", [("metaworld/drawer-open-v3", 40, 10), ("robosuite/Lift", 60, 25)])
def test_oracle_values_follow_the_expert_from_the_stored_states(env_id, steps, at):
    episode = run_jobs(collection_jobs(env_id, 1, 0, max_episode_steps=steps), [PolicySpec("mixture", 0.1, epsilon=0.3)], workers=1,
                       progress=False)[0]
    values = oracle_values(episode, np.array([0, at, steps]), 0.99)
    assert values[2] == 0.0
    # by hand, without any snapshot: replay ``at`` steps in a fresh environment, then let the expert finish the episode
    env = make_env(env_id, goal=episode.job.env.goal, benchmark_seed=episode.job.env.benchmark_seed, max_episode_steps=steps)
    obs, _ = env.reset(seed=episode.job.seed)
    for a in episode.actions[:at]:
        obs, *_ = env.step(a.astype(np.float32))
    rewards, _ = expert_rollout(env, obs, scripted_policy(env_id, 0.0), steps - at)
    assert values[1] == discounted_sum(rewards, 0.99)


# --- feedback, objectives, trainers -------------------------------------------------------------

def test_targets_ties_and_pairings():
    assert preference_targets(np.array([1.0, 0.0, 2.0]), np.array([0.0, 1.0, 2.0])).tolist() == [1.0, 0.0, 0.5]
    pool = SegmentPool(np.arange(5), np.zeros(5, int), 4, np.zeros((5, 4)), np.array([0.0, 1.0, 1.0, 3.0, 2.0]))
    a, b, y = sparse_comparisons(pool, 500, np.random.default_rng(0))
    assert np.all(a != b) and np.array_equal(y, preference_targets(pool.score[a], pool.score[b]))
    a, b, y = dense_batch(pool, np.arange(5), np.random.default_rng(1))
    assert np.array_equal(a, np.arange(5)) and np.all((0 <= b) & (b < 5))


def released_biased_bce(adv1, adv2, y, bias):
    """The official CPL code's biased_bce_with_logits, transcribed (y = 1 means segment 2 is preferred)."""
    logit21, logit12 = adv2 - bias * adv1, adv1 - bias * adv2
    max21, max12 = torch.clamp(-logit21, min=0), torch.clamp(-logit12, min=0)
    nlp21 = torch.log(torch.exp(-max21) + torch.exp(-logit21 - max21)) + max21
    nlp12 = torch.log(torch.exp(-max12) + torch.exp(-logit12 - max12)) + max12
    return (y * nlp21 + (1 - y) * nlp12).mean()


def test_cpl_bc_matches_the_released_formula():
    g = torch.Generator().manual_seed(0)
    lp1, lp2 = -torch.rand(6, 64, generator=g, dtype=torch.float64) * 5, -torch.rand(6, 64, generator=g, dtype=torch.float64) * 5
    y_released = torch.tensor([1.0, 0.0, 0.5, 1.0, 0.0, 0.5], dtype=torch.float64)  # 1: the second segment is preferred
    alpha = 0.1
    released = released_biased_bce(alpha * lp1.sum(-1), alpha * lp2.sum(-1), y_released, 1.0) + (-torch.cat([lp1, lp2])).mean()
    ours = (obj.biased_preference_loss(alpha * lp1.sum(-1), alpha * lp2.sum(-1), 1 - y_released, 1.0) + obj.segment_nll(lp1, lp2)).mean()
    assert ours.item() == pytest.approx(released.item(), rel=1e-12)
    # with the conservative bias, CPL itself
    assert obj.biased_preference_loss(alpha * lp1.sum(-1), alpha * lp2.sum(-1), 1 - y_released, 0.5).mean().item() == pytest.approx(
        released_biased_bce(alpha * lp1.sum(-1), alpha * lp2.sum(-1), y_released, 0.5).item(), rel=1e-12)
    # y = 1 is the oriented CPL loss
    assert torch.allclose(obj.biased_preference_loss(lp1.sum(-1), lp2.sum(-1), torch.ones(6, dtype=torch.float64), 0.5),
                          obj.cpl_loss(lp1, lp2, 1.0, 0.5))


def test_expectile_loss_and_advantage_weights_hand_values():
    u = torch.tensor([2.0, -2.0, 0.0])
    assert expectile_loss(u, 0.7).tolist() == pytest.approx([0.7 * 4, 0.3 * 4, 0.0])
    assert expectile_loss(u, 0.5).tolist() == pytest.approx([2.0, 2.0, 0.0])
    w = advantage_weights(torch.tensor([1.0, 0.0, 10.0]), torch.tensor([0.0, 0.0, 0.0]), beta=0.5, clip=100.0)
    assert w.tolist() == pytest.approx([math.exp(2.0), 1.0, 100.0])
    with pytest.raises(ValueError):
        expectile_loss(u, 1.0)


@pytest.fixture(scope="module")
def small_study_data():
    env_id = "metaworld/bin-picking-v3"
    episodes = run_jobs(collection_jobs(env_id, 6, 0, max_episode_steps=80), [PolicySpec("mixture", 0.1, epsilon=0.2)], workers=1, progress=False)
    for i, ep in enumerate(episodes):
        ep.episode_id = i
    pool = grid_segments(episodes, 32, 16, None, np.random.default_rng(0))
    from labcore.data.behaviour_labels import with_labels

    return episodes, pool, with_labels(EpisodeTensors.from_episodes(episodes), episodes, "identity")[0]


@pytest.mark.parametrize("method", list(METHOD_DEFAULTS))
def test_segment_trainer_runs_each_method_reproducibly(small_study_data, method):
    episodes, pool, data = small_study_data
    torch.manual_seed(0)
    start = policy_from_config(GaussianMLPConfig(obs_dim=39, act_dim=4, truncate=True))
    cfg = SegmentTrainingConfig(**METHOD_DEFAULTS[method], steps=6, batch_size=8, eval_every=3, seed=1, feedback="sparse" if method == "cpl" else "dense")
    first = train_on_segments(start, data, pool, cfg, progress=False)
    second = train_on_segments(start, data, pool, cfg, progress=False)
    assert [h["step"] for h in first.history] == [3, 6]
    assert all(torch.equal(p, q) for p, q in zip(first.policy.parameters(), second.policy.parameters()))
    assert not torch.equal(first.policy.mean_net[0].weight, start.mean_net[0].weight)
    assert torch.equal(first.policy.log_std, start.log_std)


def test_piql_runs_and_counts_its_networks(small_study_data):
    episodes, pool, data = small_study_data
    torch.manual_seed(0)
    start = policy_from_config(GaussianMLPConfig(obs_dim=39, act_dim=4, squash=True))
    result = train_piql(start, episodes, data, pool, PIQLConfig(reward_steps=5, steps=4, batch_size=16, pair_batch=4, eval_every=2), progress=False)
    counts = result.config["parameter_counts"]
    actor = sum(p.numel() for p in start.mean_net.parameters())
    assert counts["actor"] == actor and counts["total"] > 4 * actor
    assert [h["step"] for h in result.history] == [2, 4]


def test_study_cells_are_resumable_and_damaged_files_recomputed(tmp_path, monkeypatch):
    from labcore.studies import policy_label as study

    ran, datasets = [], []
    for name in ("bc_cell", "method_cell"):
        real = getattr(study, name)
        monkeypatch.setattr(study, name, lambda c, ctx, real=real: (ran.append((c["task"], c["dataset"], c["method"], c["seed"])), real(c, ctx))[1])
    real_data = study.data_cell
    monkeypatch.setattr(study, "data_cell", lambda c, ctx: (datasets.append(c["dataset"]), real_data(c, ctx))[1])
    scale = dataclasses.replace(study.SCALES["smoke"], methods=("bc", "cpl"))  # BC and one method: the cells of a dataset
    planned = study.planned_cells(scale)
    store = tmp_path / "store"
    first = study.run_study("smoke", workers=1, progress=False, cell_dir=tmp_path, scale=scale, storage=store)
    assert first["cells_done"] == len(planned) == len(ran) == 4 and first["missing_cells"] == []
    assert sorted(datasets) == ["heterogeneous", "homogeneous"], "each dataset is made once for all of its cells"
    again = study.run_study("smoke", workers=1, progress=False, cell_dir=tmp_path, scale=scale, storage=store)
    assert len(ran) == 4 and len(datasets) == 2 and again == first  # nothing recomputed, the same merge
    damaged = study.cell_path("smoke", "bin-picking-v3", "homogeneous", "cpl", 0, tmp_path)
    original = json.loads(damaged.read_text())
    damaged.write_text(damaged.read_text()[:40])
    merged = study.merge_cells("smoke", scale, cell_dir=tmp_path)
    assert merged["missing_cells"] == ["bin-picking-v3/homogeneous/cpl/seed0"]
    repaired = study.run_study("smoke", workers=1, progress=False, cell_dir=tmp_path, scale=scale, storage=store)
    assert ran[-1] == ("bin-picking-v3", "homogeneous", "cpl", 0) and len(ran) == 5 and repaired["missing_cells"] == []
    assert len(datasets) == 2, "the dataset and the BC checkpoint are read back from storage, not remade"
    def untimed(record):
        return {k: v for k, v in record.items() if k not in ("timings_s", "sweep")}
    assert untimed(json.loads(damaged.read_text())) == untimed(original), "the recomputed cell equals the one it replaces, timings aside"
    assert json.loads(damaged.read_text())["method"] == "cpl"
    cell = json.loads(damaged.read_text())
    assert cell["data"]["restore_check_max_abs_diff"] == 0.0 and cell["timings_s"]["train"] > 0
    # a cell made under another protocol is stale and recomputed, not merged
    cell["protocol_hash"] = "something-else"
    damaged.write_text(json.dumps(cell))
    assert study.merge_cells("smoke", scale, cell_dir=tmp_path)["missing_cells"] == ["bin-picking-v3/homogeneous/cpl/seed0"]


def test_learning_rate_warms_up_then_decays():
    from labcore.learn.segment_training import learning_rate_factor

    cfg = SegmentTrainingConfig(steps=110, warmup_steps=10)
    assert learning_rate_factor(0, cfg) == pytest.approx(0.1) and learning_rate_factor(9, cfg) == pytest.approx(1.0)
    assert learning_rate_factor(10, cfg) == pytest.approx(1.0) and learning_rate_factor(60, cfg) == pytest.approx(0.5)
    assert learning_rate_factor(110, cfg) == pytest.approx(0.0, abs=1e-12)
    assert learning_rate_factor(60, SegmentTrainingConfig(steps=110, warmup_steps=10, lr_decay="constant")) == 1.0


def test_the_difference_interval_is_newcombes_and_stays_open_at_the_ceiling():
    from labcore.sim.rollouts import wilson_interval

    def entry(successes, n):
        return {"success_rate": successes / n, "ci95": list(wilson_interval(successes, n)), "episodes": n}
    d, lo, hi = study.difference_interval(entry(56, 70), entry(48, 80))
    # Newcombe (1998), Statistics in Medicine 17:873, example (a), method 10: 0.2000 (0.0524, 0.3339)
    assert (round(d, 4), round(lo, 4), round(hi, 4)) == (0.2, 0.0524, 0.3339)
    d, lo, hi = study.difference_interval(entry(100, 100), entry(100, 100))
    assert d == 0 and lo < 0 < hi, "two perfect scores are within the noise of each other, not exactly equal"


def test_expert_posterior_against_hand_computed_mixture_weights():
    from scipy.stats import norm

    policy = mixture_policy("metaworld/door-open-v3", 0.25)
    mean, action = np.array([0.3, -0.2, 0.1, 0.0]), np.array([0.25, -0.1, 0.5, -0.9])
    u = np.arctanh(action)
    q = np.prod(norm.pdf(u, mean, 0.1) / (1 - action**2))  # the squashed Gaussian's density, by hand
    assert policy.expert_posterior(action, mean) == pytest.approx(0.75 * q / (0.25 / 16 + 0.75 * q), rel=1e-9)
    # mislocate: the two components' posteriors sum to one
    mislocate = mixture_policy("metaworld/door-open-v3", 0.4, 0.1, "mislocate")
    obs = np.random.default_rng(0).uniform(-0.3, 0.3, 39)
    expert_mean = mislocate.pre_tanh_mean(obs)
    act = np.tanh(mislocate.pre_tanh_mean(mislocated(obs, mislocation_for("door-open-v3"))) + 0.05)  # near the distractor's mean
    other = 0.4 * np.exp(squashed_gaussian_log_density(act, mislocate.pre_tanh_mean(mislocated(obs, mislocation_for("door-open-v3"))), np.full(4, 0.1)))
    mine = 0.6 * np.exp(squashed_gaussian_log_density(act, expert_mean, np.full(4, 0.1)))
    assert mislocate.expert_posterior(act, expert_mean, obs) == pytest.approx(mine / (mine + other), rel=1e-9)
    assert mixture_policy_of(mislocate.policy_id).policy_id == mislocate.policy_id
    with pytest.raises(ValueError, match="not a mixture policy"):
        mixture_policy_of("scripted/door-open-v3")


def test_expert_share_averages_the_posteriors_over_each_segment(small_study_data):
    episodes, pool, _ = small_study_data
    share = expert_share(episodes, pool)
    policy = mixture_policy_of(episodes[0].policy_id)
    k = int(np.flatnonzero(pool.episode == 0)[1])
    e, s = episodes[0], int(pool.start[k])
    by_hand = np.mean([policy.expert_posterior(e.actions[t], e.action_mean[t], e.observations[t]) for t in range(s, s + pool.length)])
    assert share.shape == (len(pool),) and np.all((share >= 0) & (share <= 1))
    assert share[k] == pytest.approx(by_hand, rel=1e-12)


def test_a_run_of_unknown_methods_or_datasets_is_refused_before_anything_runs(tmp_path):
    from labcore.studies.policy_label import run_study

    with pytest.raises(ValueError, match="unknown method"):
        run_study("smoke", cell_dir=tmp_path, storage=tmp_path / "store", methods=["cpl", "sft"])
    with pytest.raises(ValueError, match="unknown dataset"):
        run_study("smoke", cell_dir=tmp_path, storage=tmp_path / "store", datasets=["mixed"])
    assert not any(tmp_path.rglob("*.json"))


def test_label_diagnostics_keep_the_entries_of_datasets_made_on_other_machines(tmp_path, monkeypatch):
    import json
    import sys

    from labcore.benchmarks import label_diagnostics

    out = tmp_path / "diagnostics.json"
    earlier = {"agreement_with_expert_share": {"regret": 0.6, "return": 0.7}, "data_cell": "sweep-into-v3__homogeneous__data-0123"}
    out.write_text(json.dumps({"profile": "paper", "datasets": {"sweep-into-v3__homogeneous": earlier}, "missing": []}))
    monkeypatch.setattr(sys, "argv", ["label_diagnostics", "--sweep", str(tmp_path / "none"), "--out", str(out)])
    label_diagnostics.main()
    record = json.loads(out.read_text())
    assert record["datasets"] == {"sweep-into-v3__homogeneous": earlier}
    assert len(record["missing"]) == 11 and "sweep-into-v3__homogeneous" not in record["missing"]


def test_every_committed_paper_cell_is_current_and_the_one_sample_cells_keep_their_identity():
    """Moving code or renaming methods must not make committed results stale: every cell file under the paper folder
    counts as done, the ``ppl_one_sample`` files carry the hash of the protocol the method has today."""
    scale = study.SCALES["paper"]
    merged = study.merge_cells("paper", scale)
    done = set()
    for task, cells in merged["tasks"].items():
        for dataset, cell in cells.items():
            for method, entry in cell["methods"].items():
                done |= {f"{task}__{dataset}__{method}__seed{r['seed']}.json" for r in entry["per_seed"]}
    files = {p.name for p in (study.CELL_DIR / "paper").glob("*.json")}
    assert files and files == done, f"stale or unplanned cell files: {sorted(files ^ done)[:5]}"
    one_sample = json.loads((study.CELL_DIR / "paper" / "bin-picking-v3__heterogeneous__ppl_one_sample__seed0.json").read_text())
    assert one_sample["protocol_hash"] == study.protocol_hash(study.protocol(scale, "bin-picking-v3", "heterogeneous", "ppl_one_sample"))
    assert one_sample["protocol"]["settings"]["method"] == "ppl", "the legacy name is part of the old identity"
    exact = study.protocol(scale, "bin-picking-v3", "heterogeneous", "ppl")
    assert exact["label"]["kl"].startswith("exact") and study.protocol_hash(exact) != one_sample["protocol_hash"]


def test_seed_level_intervals_against_hand_values():
    from scipy import stats

    mean, lo, hi = study.seed_interval([0.2, 0.5, 0.8])
    half = stats.t.ppf(0.975, 2) * 0.3 / math.sqrt(3)
    assert (mean, lo, hi) == pytest.approx((0.5, 0.5 - half, 0.5 + half))
    assert study.seed_interval([0.4])[1:] == (-math.inf, math.inf)
    summary = study.seed_summary([0.0, 1.0, 1.0])
    assert summary["seed_ci95"][0] == 0.0 and summary["seed_ci95"][1] == 1.0 and summary["seeds"] == 3
    assert study.seed_summary([0.3])["seed_ci95"] is None
    assert study.seed_bootstrap_interval([0.1, 0.9, 0.5]) == study.seed_bootstrap_interval([0.1, 0.9, 0.5]), "seeded"
    entry = lambda rates, seeds=None: {"per_seed": [{"seed": s, "success_rate": r} for s, r in zip(seeds or range(len(rates)), rates)]}  # noqa: E731
    d, lo, hi, n = study.seed_difference(entry([0.9, 0.8, 1.0]), entry([0.5, 0.6, 0.4, 0.0]))
    assert n == 3 and d == pytest.approx(0.4) and lo < d < hi
    with pytest.raises(ValueError, match="no training seed"):
        study.seed_difference(entry([0.5], [0]), entry([0.5], [1]))
    # Welch by hand: means 0.1 and 0.4, variances 0.01 and 0.04 over three seeds each
    d, lo, hi = study.seed_change([0.0, 0.1, 0.2], [0.2, 0.4, 0.6])
    se = math.sqrt(0.01 / 3 + 0.04 / 3)
    dof = (0.01 / 3 + 0.04 / 3) ** 2 / ((0.01 / 3) ** 2 / 2 + (0.04 / 3) ** 2 / 2)
    assert (d, hi - d) == pytest.approx((0.3, stats.t.ppf(0.975, dof) * se))


def _merged(methods_by_dataset):
    def entry(rates):
        return {"per_seed": [{"seed": s, "success_rate": r} for s, r in enumerate(rates)]}
    return {"tasks": {"t": {d: {"methods": {m: entry(r) for m, r in ms.items()}} for d, ms in methods_by_dataset.items()}}}


def test_claims_judge_on_seeds_and_say_when_they_cannot():
    strong = {"ppl": [0.9, 0.95, 1.0], "ppl_offset_only": [0.5, 0.55, 0.6], "ppl_one_sample": [0.4, 0.5, 0.45],
              "ppl_deterministic": [0.3, 0.3, 0.35], "cpl": [0.5, 0.4, 0.6], "bc": [0.2, 0.3, 0.25], "dpo": [0.0, 0.0, 0.05]}
    found = study.claims(_merged({"homogeneous": {**strong, "ppl": [0.5, 0.45, 0.6]}, "heterogeneous": strong}))
    table = lambda name: study.claim_table(found, name)  # noqa: E731
    assert table("label_acts")[("t", "heterogeneous")] is True and table("label_acts")[("t", "homogeneous")] is False
    assert table("dpo_below_bc")[("t", "heterogeneous")] is True and table("ppl_beats_cpl")[("t", "heterogeneous")] is True
    assert table("gap_grows")[("t", "both")] is True
    # offset-only 0.5-0.6 against deterministic 0.3-0.35: by hand, differences 0.2, 0.25, 0.25
    offset = study.claim_of(found, "offset_beats_deterministic", "t", "heterogeneous")
    assert offset["holds"] is True and offset["mean"] == pytest.approx(0.7 / 3) and offset["seeds"] == 3
    with pytest.raises(KeyError, match="offset_beats_deterministic"):
        study.claim_of(found, "no_such_claim", "t", "heterogeneous")
    # all-or-nothing seeds: 100 / 0 / 100 against 0 / 0 / 0 is a big pooled gap, but not one the seeds support
    flaky = study.claims(_merged({"heterogeneous": {"ppl": [1.0, 0.0, 1.0], "cpl": [0.0, 0.0, 0.0]}}))
    assert study.claim_table(flaky, "ppl_beats_cpl")[("t", "heterogeneous")] is False
    missing = study.claims(_merged({"heterogeneous": {"ppl": [1.0, 0.9], "cpl": [0.1, 0.2]}}))
    assert study.claim_table(missing, "label_acts")[("t", "heterogeneous")] is None
    assert study.claim_table(missing, "gap_grows")[("t", "both")] is None
    assert "no cells yet" in next(c for c in missing if c["claim"] == "dpo_below_bc")["evidence"]
    # a BC start at the ceiling leaves nothing to judge
    high = study.claims(_merged({"homogeneous": {**strong, "bc": [0.9, 0.95, 0.92]}, "heterogeneous": strong}))
    assert study.claim_table(high, "label_acts")[("t", "homogeneous")] is None
    assert "ceiling" in next(c for c in high if c["claim"] == "ppl_beats_cpl" and c["dataset"] == "homogeneous")["evidence"]
    assert study.claim_table(high, "gap_grows")[("t", "both")] is None
