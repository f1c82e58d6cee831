"""Segment scores for preference learning on a tabular policy (notebook 01).

A *segment* is ``T`` scored steps ``(s_0, a_0), ..., (s_{T-1}, a_{T-1})`` plus the
state ``s_T`` reached after the last one; ``states`` has ``T + 1`` entries and
``actions`` has ``T``. ``log_pi: [S, A]`` is the learned policy's log-probabilities.

Each score has two forms: a direct one (what a student writes) and a linear one,
``S = c + <phi, log pi>``, used by :mod:`labcore.toy.preferences` to fit policies.
Tests check that both give the same number.
"""

from __future__ import annotations

import numpy as np

from labcore.toy.maxent import kl_per_state, policy_entropy


def _check_segment(log_pi: np.ndarray, states: np.ndarray, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    states = np.asarray(states, dtype=np.int64)
    actions = np.asarray(actions, dtype=np.int64)
    if states.ndim != 1 or actions.ndim != 1 or len(states) != len(actions) + 1:
        raise ValueError(
            f"a segment needs states [T+1] and actions [T]; got states {states.shape} and actions {actions.shape}."
        )
    S, A = log_pi.shape
    if np.any((states < 0) | (states >= S)) or np.any((actions < 0) | (actions >= A)):
        raise ValueError(f"segment indices out of range for a policy over {S} states and {A} actions.")
    return states, actions


def label_free_score(log_pi: np.ndarray, states: np.ndarray, actions: np.ndarray, alpha: float) -> float:
    """CPL/DPO-style score that ignores who acted: ``S(sigma) = sum_t alpha log pi(a_t|s_t)``."""
    states, actions = _check_segment(log_pi, states, actions)
    return float(alpha * np.sum(log_pi[states[:-1], actions]))


def ppl_score(
    log_pi: np.ndarray,
    states: np.ndarray,
    actions: np.ndarray,
    behaviour: np.ndarray,
    alpha: float,
    gamma: float,
    horizon: int,
) -> float:
    """Policy-labelled score of a segment produced by behaviour policy ``mu = behaviour: [S, A]``.

    ``S_PPL(sigma) = sum_t gamma^t alpha [ log pi(a_t|s_t) - sum_{k=1..L, t+k<=T} gamma^k KL(mu(.|s_{t+k}) || pi(.|s_{t+k})) ]``

    with ``L = horizon``. It is the segment's sum of the policy deviation
    identity's right-hand side with ``pi`` in the place of ``pi*``, the
    sequential KL truncated to the look-ahead that the segment shows.
    """
    states, actions = _check_segment(log_pi, states, actions)
    kl = kl_per_state(behaviour[states], np.exp(log_pi[states]))  # [T+1]
    T = len(actions)
    total = 0.0
    for t in range(T):
        lookahead = sum(gamma**k * kl[t + k] for k in range(1, horizon + 1) if t + k <= T)
        total += gamma**t * alpha * (log_pi[states[t], actions[t]] - lookahead)
    return float(total)


def label_free_features(n_states: int, n_actions: int, states: np.ndarray, actions: np.ndarray, alpha: float) -> tuple[np.ndarray, float]:
    """``(phi, c)`` with ``label_free_score = c + <phi, log pi>``; ``phi: [S, A]``."""
    phi = np.zeros((n_states, n_actions))
    np.add.at(phi, (np.asarray(states)[:-1], np.asarray(actions)), alpha)
    return phi, 0.0


def ppl_features(
    states: np.ndarray, actions: np.ndarray, behaviour: np.ndarray, alpha: float, gamma: float, horizon: int
) -> tuple[np.ndarray, float]:
    """``(phi, c)`` with ``ppl_score = c + <phi, log pi>``; ``phi: [S, A]``.

    Uses ``-KL(mu || pi) = sum_a mu(a) log pi(a) + H(mu)``: the behaviour's
    action probabilities become coefficients and its entropy a constant.
    """
    states = np.asarray(states)
    actions = np.asarray(actions)
    phi = np.zeros(behaviour.shape)
    entropy = policy_entropy(behaviour)
    const = 0.0
    T = len(actions)
    for t in range(T):
        w_t = gamma**t * alpha
        phi[states[t], actions[t]] += w_t
        for k in range(1, horizon + 1):
            if t + k <= T:
                s = states[t + k]
                phi[s] += w_t * gamma**k * behaviour[s]
                const += w_t * gamma**k * entropy[s]
    return phi, const
