"""Regret labels from a scripted oracle: save the simulator, ask the expert how well it would do, restore.

CPL and PPL are derived for preferences that follow a segment's *regret*
(its summed advantage), not its raw return. The CPL paper's data label a
segment ``sigma = (s_0, a_0, ..., s_L)`` by

    ``score(sigma) = sum_{t<L} gamma^t r_t + gamma^L V(s_L) - V(s_0)``,

the discounted advantage sum under an oracle value function ``V``. Raw
segment returns mostly say *when* a segment was cut (late segments of a
successful episode collect more reward whatever their actions), which is why
the lab's earlier return labels were near chance on action quality.

The CPL paper's oracle is a SAC critic trained for a million steps; the lab
has none, but it has a competent scripted expert and a simulator whose state
can be saved and restored. So ``V(s_t)`` here is the discounted return of the
noise-free expert rolled out from the restored state ``s_t`` to the episode's
end (step ``T``): a Monte-Carlo value of *the expert's* policy, not of the
optimal one. Rolling out to the episode's end (not a fixed horizon) makes the
sum telescope: the score of a segment equals the expert's return from ``s_0``
with the segment's actions swapped in for the expert's, minus the expert's own.

Saving and restoring the simulator exactly is :mod:`labcore.sim.sim_state`'s job (:func:`~labcore.sim.sim_state.capture_state`:
Meta-World's snapshot, or Robosuite's, which includes its controllers' and gripper's state).
"""

from __future__ import annotations

import numpy as np

from labcore.sim.rollouts import Episode
from labcore.sim.sim_state import SimulatorSnapshot, capture_state

__all__ = ["SimulatorSnapshot", "capture_state", "discounted_sum", "expert_rollout", "oracle_values", "regret_score", "restore_check"]

def expert_rollout(env, obs: np.ndarray, expert, steps: int) -> tuple[np.ndarray, np.ndarray]:
    """Play the noise-free ``expert`` (clipped to the action box) for ``steps`` steps from the current state.

    Returns ``(rewards [steps], observations [steps, obs_dim])``; steps the
    unwrapped environment, so no time limit cuts it short.
    """
    base = env.unwrapped
    low, high = env.action_space.low, env.action_space.high
    rewards, observations = np.zeros(steps), np.zeros((steps, len(obs)))
    for k in range(steps):
        mean, _ = expert.action_distribution(obs)
        obs, reward, *_ = base.step(np.clip(mean, low, high).astype(env.action_space.dtype))
        rewards[k], observations[k] = reward, obs
    return rewards, observations


def discounted_sum(rewards: np.ndarray, gamma: float) -> float:
    """``sum_k gamma^k r_k``."""
    return float(np.sum(np.asarray(rewards) * gamma ** np.arange(len(rewards))))


def oracle_values(episode: Episode, steps: np.ndarray, gamma: float, env=None, expert=None) -> np.ndarray:
    """``V(s_t)`` at each ``t`` in ``steps`` (``0 <= t <= T``): the noise-free expert's discounted return from ``s_t`` to step ``T``.

    The episode is re-simulated once from its job (reset, then its executed
    actions, each observation checked against the stored one); at every wanted
    step the simulator is saved, the expert rolled out, and the state restored
    before the replay goes on. ``V(s_T) = 0``.
    """
    from labcore.sim.envs import make_env_from_spec
    from labcore.sim.policies import scripted_policy
    from labcore.sim.replay import replay_states

    steps = np.asarray(steps, dtype=int)
    T = len(episode)
    if steps.ndim != 1 or np.any(steps < 0) or np.any(steps > T):
        raise ValueError(f"steps must be a 1-d array of integers in 0..{T}; got {steps}.")
    env = env if env is not None else make_env_from_spec(episode.job.env)
    expert = expert if expert is not None else scripted_policy(episode.job.env.env_id, 0.0)
    wanted = set(int(t) for t in steps)
    values: dict[int, float] = {T: 0.0}
    for t in replay_states(episode, env):
        if t in wanted and t < T:
            snapshot = capture_state(env)
            rewards, _ = expert_rollout(env, episode.observations[t], expert, T - t)
            values[t] = discounted_sum(rewards, gamma)
            snapshot.restore(env)
    return np.array([values[int(t)] for t in steps])


def regret_score(rewards: np.ndarray, value_first: np.ndarray, value_last: np.ndarray, gamma: float) -> np.ndarray:
    """``sum_{t<L} gamma^t r_t + gamma^L V(s_L) - V(s_0)`` per segment: ``rewards [S, L]``, values ``[S]`` -> ``[S]``.

    The discounted advantage sum of the segment's actions under the oracle's
    value (0 when the segment's actions are exactly as good as the oracle's).
    """
    rewards = np.asarray(rewards, dtype=np.float64)
    if rewards.ndim != 2:
        raise ValueError(f"rewards must be [segments, steps]; got shape {rewards.shape}.")
    L = rewards.shape[1]
    return rewards @ (gamma ** np.arange(L)) + gamma**L * np.asarray(value_last, float) - np.asarray(value_first, float)


def restore_check(env_id: str, at_steps: tuple[int, ...] = (10, 40, 90), continuation: int = 60, epsilon: float = 0.4, seed: int = 0) -> float:
    """Largest difference between two expert continuations from the same saved state (0.0 when the restore is exact).

    A noisy episode of the bounded mixture policy is played; at each step in
    ``at_steps`` the state is saved, the expert continues for ``continuation``
    steps, the state is restored and the expert continues again.
    """
    from labcore.sim.envs import make_env
    from labcore.sim.policies import mixture_policy, sample_action, scripted_policy

    env = make_env(env_id, goal=seed % 50, benchmark_seed=1000 + seed, max_episode_steps=max(at_steps) + 1)
    noisy, expert = mixture_policy(env_id, epsilon), scripted_policy(env_id, 0.0)
    rng = np.random.default_rng(seed)
    obs, _ = env.reset(seed=seed)
    low, high = env.action_space.low.astype(np.float64), env.action_space.high.astype(np.float64)
    worst = 0.0
    for t in range(max(at_steps) + 1):
        if t in at_steps:
            snapshot = capture_state(env)
            first = expert_rollout(env, obs, expert, continuation)
            snapshot.restore(env)
            again = expert_rollout(env, obs, expert, continuation)
            snapshot.restore(env)
            worst = max(worst, float(np.max(np.abs(first[0] - again[0]))), float(np.max(np.abs(first[1] - again[1]))))
        obs, *_ = env.step(sample_action(noisy, obs, rng, low, high).executed.astype(env.action_space.dtype))
    return worst
