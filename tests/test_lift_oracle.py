"""Robosuite Lift's state restore and regret oracle: a restore puts the arm, its controller and its gripper back exactly."""

from __future__ import annotations

import numpy as np
import pytest

from labcore.data.oracle import expert_rollout, restore_check
from labcore.sim.envs import make_env
from labcore.sim.policies import LIFT_LOCATIONS, mislocated, mixture_policy, mixture_policy_of, sample_action, scripted_policy
from labcore.sim.sim_state import RobosuiteSnapshot, capture_state, robosuite_objects

pytest.importorskip("robosuite")

LIFT = "robosuite/Lift"


def _noisy_actions(env, obs, policy, rng, steps):
    """Play ``steps`` actions of ``policy`` from the current state; returns (actions, observations, rewards)."""
    low, high = env.action_space.low.astype(np.float64), env.action_space.high.astype(np.float64)
    actions, observations, rewards = [], [], []
    for _ in range(steps):
        action = sample_action(policy, obs, rng, low, high).executed.astype(env.action_space.dtype)
        obs, reward, *_ = env.step(action)
        actions.append(action)
        observations.append(obs)
        rewards.append(reward)
    return np.array(actions), np.array(observations), np.array(rewards)


def test_a_restore_followed_by_the_same_actions_reproduces_the_same_observations_and_the_episode_goes_on_as_before():
    env = make_env(LIFT, goal=0, benchmark_seed=1000, max_episode_steps=100)
    noisy = mixture_policy(LIFT, 0.3)
    rng = np.random.default_rng(0)
    obs, _ = env.reset(seed=3)
    assert isinstance(capture_state(env), RobosuiteSnapshot)
    played = []
    for t in (10, 40, 70):
        actions, observations, _ = _noisy_actions(env, obs, noisy, rng, t - len(played))
        played.extend(actions)
        obs = observations[-1]
        snapshot = capture_state(env)
        first = _noisy_actions(env, obs, noisy, np.random.default_rng(t), 25)  # its gripper opens and closes on the way
        snapshot.restore(env)
        for k, action in enumerate(first[0]):
            again, reward, *_ = env.step(action)
            assert np.array_equal(again, first[1][k]) and reward == first[2][k], f"restored at step {t}: step {k} after it differs"
        snapshot.restore(env)
    # what the restores left is the state 70 steps of the same actions reach in a fresh environment
    fresh = make_env(LIFT, goal=0, benchmark_seed=1000, max_episode_steps=100)
    obs2, _ = fresh.reset(seed=3)
    for action in played:
        obs2, *_ = fresh.step(action)
    assert np.array_equal(obs, obs2)
    assert np.array_equal(env.step(played[0])[0], fresh.step(played[0])[0])


def test_the_restore_needs_the_grippers_command_not_only_mujocos_state():
    env = make_env(LIFT, goal=0, benchmark_seed=1000, max_episode_steps=100)
    obs, _ = env.reset(seed=0)
    expert = scripted_policy(LIFT, 0.0)
    obs = expert_rollout(env, obs, expert, 20)[1][-1]
    snapshot = capture_state(env)
    first = expert_rollout(env, obs, expert, 40)  # closes the gripper on the cube
    held = [attrs for o, attrs in snapshot.objects if type(o).__name__ == "PandaGripper"]
    assert len(held) == 1 and "current_action" in held[0]
    forgetful = RobosuiteSnapshot(snapshot.physics, [(o, {k: v for k, v in attrs.items() if k != "current_action"}) for o, attrs in snapshot.objects],
                                  snapshot.elapsed_steps)
    forgetful.restore(env)
    wrong = expert_rollout(env, obs, expert, 40)
    snapshot.restore(env)
    right = expert_rollout(env, obs, expert, 40)
    assert np.array_equal(right[1], first[1])
    assert np.max(np.abs(wrong[1] - first[1])) > 1e-3, "without the gripper's command the fingers move at the wrong time"


def test_the_snapshot_walks_the_controller_the_robot_and_the_gripper_but_never_copies_the_simulator():
    env = make_env(LIFT, goal=0, benchmark_seed=1000, max_episode_steps=100)
    env.reset(seed=0)
    names = {type(o).__name__ for o in robosuite_objects(env.unwrapped._env)}
    assert {"Lift", "FixedBaseRobot", "OperationalSpaceController", "SimpleGripController", "PandaGripper", "Observable"} <= names
    assert "MjSim" not in names and "MjData" not in names
    snapshot = capture_state(env)  # restoring twice from one snapshot gives the same state (the restore copies again)
    snapshot.restore(env)
    a = env.step(np.zeros(7, np.float32))[0]
    snapshot.restore(env)
    assert np.array_equal(env.step(np.zeros(7, np.float32))[0], a)


def test_restore_check_on_lift_is_exact():
    # the oracle's values on Lift against a replay from the reset: test_policy_label_study's oracle test, parametrised
    assert restore_check(LIFT, at_steps=(10, 50), continuation=30) == 0.0


def test_lifts_mixture_policy_names_itself_and_mislocates_the_cube_only():
    policy = mixture_policy(LIFT, 0.25, distractor="mislocate")
    assert policy.policy_id == "mixture/Lift/eps=0.25/std=0.1/mislocate"
    assert mixture_policy_of(policy.policy_id).policy_id == policy.policy_id
    obs = np.arange(42, dtype=np.float64)
    moved = mislocated(obs, (0.1, 0.0, 0.0), LIFT_LOCATIONS)
    assert np.flatnonzero(moved != obs).tolist() == [32] and moved[32] == pytest.approx(32.1)
    env = make_env(LIFT, goal=0, benchmark_seed=1000, max_episode_steps=100)
    obs, _ = env.reset(seed=0)
    expert = scripted_policy(LIFT, 0.0)
    assert np.allclose(np.tanh(policy.pre_tanh_mean(obs)), np.clip(expert.get_action(obs), -0.995, 0.995))
    # near the cube (where the commands no longer saturate) the distractor aims where the cube is not
    obs = expert_rollout(env, obs, expert, 30)[1][-1]
    assert not np.allclose(policy._distractor_mean(policy.pre_tanh_mean(obs), obs), policy.pre_tanh_mean(obs))
