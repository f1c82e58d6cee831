"""Meta-World's reset cache: episodes after a restored reset equal those after a simulated one, bit for bit."""

from __future__ import annotations

import numpy as np
import pytest

from labcore.sim.envs import EnvSpec, make_env, set_goal
from labcore.sim.policies import sample_action, scripted_policy
from labcore.sim.reset_cache import MetaWorldResetCache, reset_key

TASKS = ("bin-picking-v3", "button-press-v3", "door-open-v3", "drawer-open-v3", "plate-slide-v3", "sweep-into-v3",
         "reach-v3", "drawer-close-v3", "peg-insert-side-v3")


def cache_of(env) -> MetaWorldResetCache:
    while not isinstance(env, MetaWorldResetCache):
        env = env.env
    return env


def noisy_expert_episode(env, env_id: str, goal: int, steps: int = 60) -> np.ndarray:
    """Observations, rewards and success flags of a noisy scripted episode from ``goal``'s reset, one array."""
    set_goal(env, EnvSpec(env_id, goal=goal, benchmark_seed=0))
    obs, _ = env.reset(seed=goal)
    policy, rng = scripted_policy(env_id, 0.3), np.random.default_rng(goal)
    low, high = env.action_space.low.astype(np.float64), env.action_space.high.astype(np.float64)
    rows = [np.r_[obs, 0.0, 0.0]]
    for _ in range(steps):
        obs, reward, _, _, info = env.step(sample_action(policy, obs, rng, low, high).executed.astype(env.action_space.dtype))
        rows.append(np.r_[obs, reward, float(info["success"])])
    return np.stack(rows)


@pytest.fixture
def fresh_cache(tmp_path, monkeypatch):
    monkeypatch.setenv("LAB_RUNS_DIR", str(tmp_path))
    MetaWorldResetCache.forget()
    yield tmp_path
    MetaWorldResetCache.forget()


@pytest.mark.parametrize("task", TASKS)
def test_restored_resets_replay_simulated_episodes_exactly(task, fresh_cache):
    env_id = f"metaworld/{task}"
    simulated, cached = make_env(env_id, reset_cache=False), make_env(env_id)
    for goal in (3, 7, 3, 7):  # the second visit of each goal is a restore, after a change of goal (and of model placements)
        assert np.array_equal(noisy_expert_episode(simulated, env_id, goal), noisy_expert_episode(cached, env_id, goal))
    assert (cache_of(cached).resets_simulated, cache_of(cached).resets_restored) == (2, 2)
    assert cache_of(simulated).resets_restored == 0
    MetaWorldResetCache.forget()  # a new process: the states come back from disk
    reloaded = make_env(env_id, goal=11)
    noisy_expert_episode(reloaded, env_id, 11, steps=1)  # an environment's first reset is always simulated
    assert np.array_equal(noisy_expert_episode(simulated, env_id, 7), noisy_expert_episode(reloaded, env_id, 7))
    assert (cache_of(reloaded).resets_simulated, cache_of(reloaded).resets_restored) == (1, 1)


def test_damaged_or_foreign_cache_files_are_simulated_again(fresh_cache):
    env_id = "metaworld/door-open-v3"
    env = make_env(env_id, goal=5)
    expected = noisy_expert_episode(env, env_id, 5, steps=20)
    path = cache_of(env).path_for(reset_key(env.unwrapped))
    assert path.exists()
    for damage in (path.read_bytes()[:100], b"not a pickle"):
        path.write_bytes(damage)
        MetaWorldResetCache.forget()
        again = make_env(env_id, goal=5)
        noisy_expert_episode(again, env_id, 49, steps=1)  # the first reset is simulated anyway: spend it on another goal
        assert np.array_equal(noisy_expert_episode(again, env_id, 5, steps=20), expected)
        assert cache_of(again).resets_simulated == 2  # not restored from the damaged file ...
        assert path.stat().st_size > 1000  # ... which was rewritten whole
    # a file that reads well but belongs to another goal is not used either
    other = make_env(env_id, goal=9)
    other.reset()
    path.write_bytes(cache_of(other).path_for(reset_key(other.unwrapped)).read_bytes())
    MetaWorldResetCache.forget()
    again = make_env(env_id, goal=5)
    noisy_expert_episode(again, env_id, 49, steps=1)
    assert np.array_equal(noisy_expert_episode(again, env_id, 5, steps=20), expected)
    assert cache_of(again).resets_simulated == 2


def test_only_frozen_goals_are_cached(fresh_cache):
    env = make_env("metaworld/reach-v3", goal=2)
    base = env.unwrapped
    key = reset_key(base)
    assert key is not None and key[0] == type(base).__name__
    base._freeze_rand_vec = False  # Meta-World would draw a fresh goal at every reset: nothing to remember
    assert reset_key(base) is None
    env.reset()
    env.reset()
    assert (cache_of(env).resets_simulated, cache_of(env).resets_restored) == (2, 0)
    base._freeze_rand_vec = True
    env.reset()
    env.reset()
    env.reset(options={})  # a reset with options is always simulated
    assert (cache_of(env).resets_simulated, cache_of(env).resets_restored) == (4, 1)
