import numpy as np
import pytest

from labcore.sim.envs import UnknownEnvironmentError, make_env, mujoco_handles, valid_env_ids
from labcore.sim.policies import scripted_policy


def rollout(env, policy, seed, steps):
    obs, _ = env.reset(seed=seed)
    out = [obs]
    for _ in range(steps):
        mean, _ = policy.action_distribution(obs)
        obs, reward, terminated, truncated, info = env.step(np.clip(mean, -1, 1).astype(np.float32))
        assert isinstance(info["success"], bool)
        out.append(obs)
    return np.stack(out)


@pytest.mark.parametrize("bad", ["metaworld/bin-pick-v3", "gym/CartPole-v1", "dmc/point_mass-impossible"])
def test_unknown_ids_list_valid_ones(bad):
    with pytest.raises(UnknownEnvironmentError, match="metaworld/bin-picking-v3"):
        make_env(bad)


def test_robosuite_unknown_task_is_named():
    with pytest.raises(UnknownEnvironmentError, match="Stack"):
        make_env("robosuite/Stack")


def test_robosuite_lift_layout_seeding_and_handles():
    from labcore.sim.envs import ROBOSUITE_OBS_KEYS

    env = make_env("robosuite/Lift", max_episode_steps=5)
    assert env.observation_space.shape == (sum(n for _, n in ROBOSUITE_OBS_KEYS),) == (42,)
    assert env.action_space.shape == (7,)
    policy = scripted_policy("robosuite/Lift", 0.0)
    a, b, c = rollout(env, policy, seed=7, steps=5), rollout(env, policy, seed=7, steps=5), rollout(env, policy, seed=8, steps=5)
    np.testing.assert_array_equal(a, b)  # the seed fixes the cube's placement and the arm's initial noise
    assert np.abs(a[0] - c[0]).max() > 1e-3
    raw = env.unwrapped._env
    offsets = np.cumsum([0] + [n for _, n in ROBOSUITE_OBS_KEYS])
    obs = raw._get_observations()
    for (key, n), start in zip(ROBOSUITE_OBS_KEYS, offsets):  # the documented layout is the real one
        np.testing.assert_allclose(c[-1][start:start + n], obs[key], atol=1e-12)
    model, data = mujoco_handles(env)
    np.testing.assert_allclose(data.xpos[model.body("cube_main").id], c[-1][32:35], atol=1e-9)
    state = np.random.get_state()[1].copy()
    env.reset(seed=3)
    np.testing.assert_array_equal(np.random.get_state()[1], state)  # numpy's global generator is left as it was
    other = make_env("robosuite/Lift", max_episode_steps=5)  # another process's environment: the same cube
    np.testing.assert_array_equal(rollout(other, policy, seed=7, steps=5), a)


def test_valid_ids_include_the_lab_tasks():
    ids = valid_env_ids()
    for task in ("bin-picking-v3", "peg-insert-side-v3", "button-press-v3", "door-open-v3", "drawer-open-v3", "plate-slide-v3", "sweep-into-v3"):
        assert f"metaworld/{task}" in ids
    assert "dmc/point_mass-easy" in ids
    assert "robosuite/Lift" in ids


def test_metaworld_goal_selection_and_determinism():
    env = make_env("metaworld/peg-insert-side-v3", goal=3, benchmark_seed=1, max_episode_steps=20)
    policy = scripted_policy("metaworld/peg-insert-side-v3", 0.0)
    a = rollout(env, policy, seed=5, steps=10)
    b = rollout(make_env("metaworld/peg-insert-side-v3", goal=3, benchmark_seed=1), policy, seed=5, steps=10)
    np.testing.assert_array_equal(a, b)
    other_goal = make_env("metaworld/peg-insert-side-v3", goal=4, benchmark_seed=1).reset(seed=5)[0]
    assert not np.allclose(a[0], other_goal)
    assert a.shape[1] == 39 and env.action_space.shape == (4,)
    model, data = mujoco_handles(env)
    assert model.ngeom > 10 and data.qpos.shape == (model.nq,)
    with pytest.raises(ValueError, match="goal"):
        make_env("metaworld/peg-insert-side-v3", goal=50)


def test_episode_is_truncated_at_max_steps():
    env = make_env("metaworld/bin-picking-v3", max_episode_steps=5)
    env.reset(seed=0)
    flags = [env.step(np.zeros(4, np.float32))[3] for _ in range(5)]
    assert flags == [False] * 4 + [True]


def test_dmc_point_mass():
    env = make_env("dmc/point_mass-easy", goal=2, max_episode_steps=30)
    policy = scripted_policy("dmc/point_mass-easy", 0.0)
    a = rollout(env, policy, seed=3, steps=20)
    b = rollout(env, policy, seed=3, steps=20)
    np.testing.assert_array_equal(a, b)
    assert a.shape[1] == 4
    model, data = mujoco_handles(env)
    assert model.nq == 2


def test_robosuite_import_prints_no_machine_path():
    """Robosuite's import-time macro notice (its install path) is dropped; the lab needs no private macros."""
    import subprocess
    import sys

    run = subprocess.run([sys.executable, "-c", "from labcore.sim.envs import make_env; make_env('robosuite/Lift', max_episode_steps=5)"],
                         capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr[-2000:]
    assert "setup_macros" not in run.stderr + run.stdout and "site-packages" not in run.stderr + run.stdout


def test_meta_world_goal_sets_are_kept_on_disk_and_equal_mt1s(tmp_path, monkeypatch):
    import metaworld

    from labcore.sim.envs import metaworld_goals, goal_cache_dir

    monkeypatch.setenv("LAB_RUNS_DIR", str(tmp_path))
    metaworld_goals.cache_clear()
    try:
        drawn = metaworld_goals("reach-v3", 12)
        path = goal_cache_dir() / "reach-v3_seed12.pkl"
        assert path.is_file() and str(path).startswith(str(tmp_path))
        metaworld_goals.cache_clear()
        kept = metaworld_goals("reach-v3", 12)
        expected = metaworld.MT1("reach-v3", seed=12)
        assert [t.data for t in kept.train_tasks] == [t.data for t in drawn.train_tasks] == [t.data for t in expected.train_tasks]
        assert kept.train_classes["reach-v3"] is expected.train_classes["reach-v3"]
        path.write_bytes(b"\x80\x04 truncated")  # a damaged file is drawn again and rewritten, not trusted
        metaworld_goals.cache_clear()
        assert [t.data for t in metaworld_goals("reach-v3", 12).train_tasks] == [t.data for t in expected.train_tasks]
        assert len(__import__("pickle").loads(path.read_bytes())) == 50
    finally:
        metaworld_goals.cache_clear()


@pytest.mark.parametrize("task", ["bin-picking-v3", "door-open-v3", "sweep-into-v3"])
def test_an_environment_built_from_a_copied_compiled_model_runs_the_same_episodes(task, monkeypatch):
    """make_env copies the process's compiled model instead of compiling the XML again; nothing else changes."""
    import contextlib

    import mujoco

    import labcore.sim.envs as envs
    from test_reset_cache import noisy_expert_episode

    original = mujoco.MjModel.__dict__["from_xml_path"]
    env_id = f"metaworld/{task}"
    envs.make_env(env_id)  # the compiled model is in this process's cache from here on
    copied = envs.make_env(env_id, reset_cache=False)
    with monkeypatch.context() as m:
        m.setattr(envs, "reused_compiled_models", contextlib.nullcontext)
        compiled = envs.make_env(env_id, reset_cache=False)
    assert copied.unwrapped.model is not compiled.unwrapped.model
    for goal in (2, 9):
        assert np.array_equal(noisy_expert_episode(copied, env_id, goal), noisy_expert_episode(compiled, env_id, goal))
    assert mujoco.MjModel.__dict__["from_xml_path"] is original, "the patch lasts only while an environment is built"
    other = envs.make_env(env_id, reset_cache=False)
    other.unwrapped.model.body_pos[:] += 1.0  # each environment owns its copy
    assert not np.array_equal(other.unwrapped.model.body_pos, copied.unwrapped.model.body_pos)


def test_gymnasiums_checker_passes_on_every_environment_of_the_factory():
    """``check_env`` on every id the factory accepts: observations inside the declared space (Meta-World's goal
    dimensions included), ``reset(seed=s)`` seeding the environment's generator, the same observation for the same seed."""
    import warnings

    from gymnasium.utils.env_checker import check_env

    failures = {}
    for env_id in valid_env_ids():
        env = make_env(env_id, max_episode_steps=20)
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # its advice (e.g. unbounded spaces) is not a failure
                check_env(env, skip_render_check=True)
        except AssertionError as err:
            failures[env_id] = str(err)[:200]
        finally:
            env.close()
    assert not failures, failures


def test_meta_worlds_goal_is_declared_where_it_is_observed():
    env = make_env("metaworld/bin-picking-v3", goal=5)
    obs, _ = env.reset(seed=0)
    space = env.observation_space
    assert np.any(obs[36:39] != 0.0)  # the goal is observed (upstream's space declares [0, 0] there)
    assert obs in space and np.any(space.low[36:39] < space.high[36:39])


def test_a_dm_control_domain_the_pinned_stack_cannot_build_is_refused_with_the_reason():
    assert not any(i.startswith("dmc/quadruped") for i in valid_env_ids())
    with pytest.raises(UnknownEnvironmentError, match="numpy.in1d"):
        make_env("dmc/quadruped-walk")
