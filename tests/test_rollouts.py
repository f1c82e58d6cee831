"""The fast episode loop against the plain one it replaces, bit for bit."""

import numpy as np
import pytest
import torch

from labcore.sim.envs import EnvSpec, make_env_from_spec
from labcore.sim.models import GaussianMLPConfig, GaussianMLPPolicy, policy_from_config
from labcore.sim.policies import gaussian_log_density, mixture_policy, sample_action, scripted_policy
from labcore.sim.rollouts import EpisodeJob, run_episode


def plain_episode(env, policy, job):
    """The obvious loop: ``sample_action`` then ``env.step``, lists stacked at the end."""
    rng = np.random.default_rng(job.seed)
    obs, _ = env.reset(seed=job.seed)
    low, high = env.action_space.low.astype(np.float64), env.action_space.high.astype(np.float64)
    observations, steps, rewards, success = [np.asarray(obs, np.float64)], [], [], []
    while True:
        step = sample_action(policy, obs, rng, low, high, deterministic=job.deterministic)
        obs, reward, terminated, truncated, info = env.step(step.executed.astype(env.action_space.dtype))
        observations.append(np.asarray(obs, np.float64))
        steps.append(step)
        rewards.append(reward)
        success.append(bool(info["success"]))
        if terminated or truncated:
            break
    return {"observations": np.stack(observations), "actions": np.stack([s.executed for s in steps]),
            "sampled_actions": np.stack([s.sampled for s in steps]), "action_mean": np.stack([s.mean for s in steps]),
            "action_std": np.stack([s.std for s in steps]), "log_prob": np.array([s.log_prob for s in steps]),
            "rewards": np.array(rewards), "success": np.array(success)}


def _mlp(bounded: bool):
    torch.manual_seed(3)
    config = GaussianMLPConfig(squash=True) if bounded else GaussianMLPConfig()
    return policy_from_config(config).eval() if bounded else GaussianMLPPolicy(config).eval()


@pytest.mark.parametrize("which", ["scripted", "scripted-deterministic", "mlp", "mlp-deterministic", "squashed-mlp", "mixture"])
def test_fast_episode_loop_equals_the_plain_loop_bit_for_bit(which):
    spec = EnvSpec("metaworld/button-press-v3", goal=3, benchmark_seed=1000, max_episode_steps=40)
    env = make_env_from_spec(spec)
    policy = {"scripted": lambda: scripted_policy(spec.env_id, 0.3), "scripted-deterministic": lambda: scripted_policy(spec.env_id, 0.3),
              "mlp": lambda: _mlp(False), "mlp-deterministic": lambda: _mlp(False), "squashed-mlp": lambda: _mlp(True),
              "mixture": lambda: mixture_policy(spec.env_id, 0.3, 0.1, "mislocate")}[which]()
    job = EpisodeJob(spec, seed=11, deterministic=which.endswith("deterministic"))
    fast, plain = run_episode(env, policy, job), plain_episode(env, policy, job)
    assert len(fast) == 40
    for name, expected in plain.items():
        got = getattr(fast, name)
        assert got.dtype == expected.dtype or name == "log_prob", name
        np.testing.assert_array_equal(got, expected, err_msg=name)
        assert np.array_equal(np.signbit(got), np.signbit(expected)), name  # even the sign of each zero


def test_fast_episode_loop_grows_past_an_announced_length_that_is_too_short():
    spec = EnvSpec("dmc/point_mass-easy", goal=0, max_episode_steps=30)
    env = make_env_from_spec(spec)
    short = EpisodeJob(EnvSpec(spec.env_id, goal=0, max_episode_steps=7), seed=2)  # the buffers are sized from this
    episode = run_episode(env, scripted_policy(spec.env_id, 0.2), short)
    assert len(episode) == 30 and episode.observations.shape == (31, env.observation_space.shape[0])
    expected = gaussian_log_density(episode.sampled_actions, episode.action_mean, episode.action_std)
    np.testing.assert_array_equal(episode.log_prob, expected)


def test_a_meta_world_environment_retargeted_across_benchmark_seeds_runs_the_same_episodes():
    from labcore.sim.envs import set_goal

    spec = EnvSpec("metaworld/door-open-v3", goal=5, benchmark_seed=3, max_episode_steps=40)
    reused = make_env_from_spec(EnvSpec(spec.env_id, goal=1, benchmark_seed=0, max_episode_steps=40))
    policy = scripted_policy(spec.env_id, 0.3)
    run_episode(reused, policy, EpisodeJob(EnvSpec(spec.env_id, 1, 0, 40), seed=4))
    set_goal(reused, spec)
    a, b = run_episode(reused, policy, EpisodeJob(spec, seed=9)), run_episode(make_env_from_spec(spec), policy, EpisodeJob(spec, seed=9))
    np.testing.assert_array_equal(a.observations, b.observations)
    np.testing.assert_array_equal(a.rewards, b.rewards)


def _saved_policy(tmp_path, bounded=False):
    from labcore.sim.models import save_policy

    return str(save_policy(_mlp(bounded), tmp_path / "policy.pt"))


@pytest.mark.parametrize("bounded", [False, True])
def test_lockstep_evaluation_is_the_batched_policy_stepped_in_each_environment(tmp_path, bounded):
    """Each side-by-side episode equals a plain loop that asks the policy for the whole batch's means."""
    from labcore.sim.models import load_policy
    from labcore.sim.rollouts import evaluation_jobs, run_lockstep

    policy = load_policy(_saved_policy(tmp_path, bounded))
    jobs = evaluation_jobs("metaworld/button-press-v3", 1, 4, max_episode_steps=30)
    episodes = run_lockstep([make_env_from_spec(j.env) for j in jobs], policy, jobs)
    envs = [make_env_from_spec(j.env) for j in jobs]
    obs = np.stack([env.reset(seed=j.seed)[0] for env, j in zip(envs, jobs)])
    for t in range(30):
        mean, _ = policy.action_distribution(obs)
        action = np.tanh(mean) if bounded else np.clip(mean, -1, 1)
        for k, env in enumerate(envs):
            np.testing.assert_array_equal(episodes[k].actions[t], action[k])
            obs[k], reward, *_ = env.step(action[k].astype(np.float32))
            assert episodes[k].rewards[t] == reward
            np.testing.assert_array_equal(episodes[k].observations[t + 1], obs[k])
    assert all(len(e) == 30 and np.all(np.isinf(e.log_prob)) and not e.action_std.any() for e in episodes)


def test_lockstep_evaluation_does_not_depend_on_the_number_of_workers(tmp_path):
    from labcore.sim.rollouts import PolicySpec, evaluation_jobs, run_jobs

    jobs = evaluation_jobs("metaworld/button-press-v3", 2, 7, max_episode_steps=25)
    spec = PolicySpec("checkpoint", None, _saved_policy(tmp_path))
    one = run_jobs(jobs, [spec], workers=1, progress=False)
    two = run_jobs(jobs, [spec], workers=2, progress=False)
    assert [e.job for e in one] == jobs == [e.job for e in two]
    for a, b in zip(one, two):
        np.testing.assert_array_equal(a.observations, b.observations)
    # lockstep=1 turns side-by-side stepping off: every episode is run_episode's, reproducible on its own
    singles = run_jobs(jobs, [spec], workers=1, progress=False, lockstep=1)
    from labcore.sim.models import load_policy

    policy = load_policy(spec.checkpoint)
    for a, job in zip(singles, jobs):
        np.testing.assert_array_equal(a.observations, run_episode(make_env_from_spec(job.env), policy, job).observations)


def test_side_by_side_groups_of_four_or_more_give_the_same_episodes_whatever_their_size(tmp_path):
    """What :data:`labcore.sim.rollouts.LOCKSTEP_ENVS` relies on: a batched forward pass gives each row the same bits for
    any batch of at least four rows (torch's CPU kernels here), so groups of 5, 10 or 20 run the same episodes."""
    from labcore.sim.rollouts import PolicySpec, evaluation_jobs, run_jobs

    jobs = evaluation_jobs("metaworld/button-press-v3", 1, 20, max_episode_steps=25)
    spec = PolicySpec("checkpoint", None, _saved_policy(tmp_path))
    by_size = {size: run_jobs(jobs, [spec], workers=1, progress=False, lockstep=size) for size in (5, 10, 20)}
    for size in (10, 20):
        for a, b in zip(by_size[5], by_size[size]):
            np.testing.assert_array_equal(a.actions, b.actions)
            np.testing.assert_array_equal(a.observations, b.observations)


def test_rerun_jobs_gives_back_the_wanted_episodes_of_a_whole_run_bit_for_bit(tmp_path):
    """Replaying two rollouts of a run (notebook 06's pair) must give the run's own episodes, also when they sit in
    groups of different sizes (here 10 and 3), and must refuse an index outside the run."""
    from labcore.sim.rollouts import LOCKSTEP_ENVS, PolicySpec, collection_jobs, rerun_jobs, run_jobs

    jobs = collection_jobs("metaworld/button-press-v3", LOCKSTEP_ENVS + 3, seed=4, max_episode_steps=20)
    spec = PolicySpec("checkpoint", None, _saved_policy(tmp_path))
    whole = run_jobs(jobs, [spec], workers=1, progress=False)
    wanted = [LOCKSTEP_ENVS + 1, 2]
    for index, episode in zip(wanted, rerun_jobs(jobs, [spec], wanted, workers=1, progress=False)):
        np.testing.assert_array_equal(episode.actions, whole[index].actions)
        np.testing.assert_array_equal(episode.rewards, whole[index].rewards)
    with pytest.raises(IndexError, match="outside the 13 jobs"):
        rerun_jobs(jobs, [spec], [13], workers=1, progress=False)


def test_lockstep_collection_draws_each_episodes_noise_from_its_own_seed(tmp_path):
    """Sampling side by side: each episode's noise is its own generator's, in run_episode's order, so the executed
    actions are the recorded means plus that noise, and the labels are the Gaussian densities of the samples."""
    from labcore.sim.models import load_policy
    from labcore.sim.rollouts import collection_jobs, run_lockstep

    policy = load_policy(_saved_policy(tmp_path))
    jobs = collection_jobs("metaworld/button-press-v3", 3, seed=5, max_episode_steps=20)
    episodes = run_lockstep([make_env_from_spec(j.env) for j in jobs], policy, jobs)
    std = torch.exp(policy.log_std).numpy().astype(np.float64)  # the policy's own float32 std, as it reports it
    for episode, job in zip(episodes, jobs):
        noise = np.random.default_rng(job.seed).standard_normal((20, 4))
        np.testing.assert_array_equal(episode.sampled_actions, episode.action_mean + std * noise)
        np.testing.assert_array_equal(episode.actions, np.clip(episode.sampled_actions, -1, 1))
        np.testing.assert_array_equal(episode.log_prob, gaussian_log_density(episode.sampled_actions, episode.action_mean, episode.action_std))
    assert not np.array_equal(episodes[0].actions, episodes[1].actions)
