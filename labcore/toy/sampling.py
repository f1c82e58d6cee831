"""Seeded sampling of trajectories in a :class:`TabularMDP`, many at once.

Each trajectory carries a *policy label*: the index of the behaviour policy that
produced it. All randomness comes from the ``numpy.random.Generator`` passed in,
so the same generator state gives the same data.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from labcore.toy.mdp import TabularMDP


@dataclass(frozen=True)
class TabularTrajectories:
    """A batch of ``N`` trajectories of ``T`` steps."""

    states: np.ndarray
    """``s_t``, ``[N, T]`` (int)."""
    actions: np.ndarray
    """``a_t``, ``[N, T]`` (int)."""
    rewards: np.ndarray
    """``r(s_t, a_t)``, ``[N, T]``."""
    next_states: np.ndarray
    """``s_{t+1}``, ``[N, T]`` (int)."""
    valid: np.ndarray
    """``True`` for steps taken before the trajectory entered a stop state, ``[N, T]``."""
    policy_ids: np.ndarray
    """The behaviour policy (policy label) of each trajectory, ``[N]`` (int)."""


def sample_categorical(probs: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """One draw from each row of ``probs: [N, K]`` by inverting the CDF; returns ``[N]``."""
    cdf = np.cumsum(probs, axis=-1)
    u = rng.random(probs.shape[0]) * cdf[:, -1]
    return np.minimum((u[:, None] >= cdf).sum(axis=-1), probs.shape[-1] - 1)


def sample_trajectories(
    mdp: TabularMDP,
    policies: np.ndarray,
    policy_ids: np.ndarray,
    horizon: int,
    rng: np.random.Generator,
    stop_states: tuple[int, ...] = (),
    start_states: np.ndarray | None = None,
) -> TabularTrajectories:
    """Roll out trajectory ``i`` with behaviour policy ``policies[policy_ids[i]]``.

    ``policies: [K, S, A]``, ``policy_ids: [N]``. Start states are drawn from
    ``mdp.init`` unless ``start_states: [N]`` is given. Once a trajectory enters
    one of ``stop_states`` its later steps are marked invalid (they are still
    simulated, to keep the arrays rectangular).
    """
    policies = np.asarray(policies, dtype=np.float64)
    if policies.ndim == 2:
        policies = policies[None]
    for k, pi in enumerate(policies):
        mdp.check_policy(pi, f"policies[{k}]")
    policy_ids = np.asarray(policy_ids, dtype=np.int64)
    if policy_ids.ndim != 1 or np.any(policy_ids < 0) or np.any(policy_ids >= len(policies)):
        raise ValueError(f"policy_ids must be a 1-d array of indices into the {len(policies)} policies.")
    if horizon < 1:
        raise ValueError(f"horizon must be at least 1; got {horizon}.")
    n = len(policy_ids)
    states = np.empty((n, horizon), dtype=np.int64)
    actions = np.empty((n, horizon), dtype=np.int64)
    next_states = np.empty((n, horizon), dtype=np.int64)
    valid = np.empty((n, horizon), dtype=bool)
    s = sample_categorical(np.broadcast_to(mdp.init, (n, mdp.n_states)), rng) if start_states is None else np.asarray(start_states, dtype=np.int64)
    alive = ~np.isin(s, stop_states)
    for t in range(horizon):
        a = sample_categorical(policies[policy_ids, s], rng)
        s_next = sample_categorical(mdp.P[s, a], rng)
        states[:, t], actions[:, t], next_states[:, t], valid[:, t] = s, a, s_next, alive
        alive = alive & ~np.isin(s_next, stop_states)
        s = s_next
    rewards = mdp.R[states, actions]
    return TabularTrajectories(states, actions, rewards, next_states, valid, policy_ids)
