"""Exact maximum-entropy dynamic programming on a :class:`TabularMDP`.

Notation (notebook 01, section 2), temperature ``alpha > 0``:

- soft optimal values:  ``Q*(s,a) = r(s,a) + gamma E_{s'}[V*(s')]``,
  ``V*(s) = alpha log sum_a exp(Q*(s,a)/alpha)``,
  ``pi*(a|s) = exp((Q*(s,a) - V*(s))/alpha)``;
- soft values of any policy pi:  ``Q^pi(s,a) = r(s,a) + gamma E_{s'}[V^pi(s')]``,
  ``V^pi(s) = E_{a~pi}[Q^pi(s,a) - alpha log pi(a|s)]``;
- negative regret:  ``-Reg_pi(s,a) = Q^pi(s,a) - V*(s)``;
- sequential KL:  ``D_pi(s,a) = sum_{k>=1} gamma^k E_pi[KL(pi(.|s_k) || pi_ref(.|s_k)) | s_0=s, a_0=a]``.

The policy deviation identity ties them together:
``Q^pi(s,a) - V*(s) = alpha log pi*(a|s) - alpha D_pi(s,a)`` with ``pi_ref = pi*``.

Policy evaluation and the sequential KL are linear systems and are solved
directly (``numpy.linalg.solve``); only the optimal values need iteration.
No library offers soft (entropy-regularised) value iteration for plain arrays,
so these few lines are written here, next to the equations they implement.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.special import rel_entr, xlogy

from labcore.toy.mdp import TabularMDP


@dataclass(frozen=True)
class SoftOptimalSolution:
    """Result of :func:`soft_value_iteration`."""

    Q: np.ndarray
    """Soft optimal action values ``Q*(s,a)``, ``[S, A]``."""
    V: np.ndarray
    """Soft optimal state values ``V*(s)``, ``[S]``."""
    pi: np.ndarray
    """MaxEnt optimal policy ``pi*(a|s)``, ``[S, A]``."""
    iterations: int
    """Number of Bellman backups performed."""


@dataclass(frozen=True)
class SoftPolicyValues:
    """Result of :func:`soft_policy_evaluation`."""

    Q: np.ndarray
    """Soft action values ``Q^pi(s,a)`` (entropy bonus of later steps included), ``[S, A]``."""
    V: np.ndarray
    """Soft state values ``V^pi(s)`` (entropy bonus of every step included), ``[S]``."""


def _check_alpha(alpha: float) -> float:
    alpha = float(alpha)
    if not np.isfinite(alpha) or alpha <= 0:
        raise ValueError(f"alpha (the entropy temperature) must be a finite number > 0; got {alpha!r}.")
    return alpha


def soft_bellman_backup(mdp: TabularMDP, V: np.ndarray) -> np.ndarray:
    """One backup ``Q(s,a) = r(s,a) + gamma sum_{s'} P(s'|s,a) V(s')``; ``V: [S]`` -> ``[S, A]``."""
    return mdp.R + mdp.gamma * (mdp.P @ V)


def soft_max(Q: np.ndarray, alpha: float) -> np.ndarray:
    """Soft maximum over actions ``alpha log sum_a exp(Q(s,a)/alpha)``; ``[S, A]`` -> ``[S]``."""
    # The max-shift keeps exp() in range; written out because scipy's logsumexp
    # costs ~30x more per call on these tiny arrays and value iteration calls it thousands of times.
    m = Q.max(axis=-1)
    return m + alpha * np.log(np.exp((Q - m[:, None]) / alpha).sum(axis=-1))


def soft_value_backup(R: np.ndarray, P: np.ndarray, gamma: float, V: np.ndarray, alpha: float) -> np.ndarray:
    """One soft Bellman optimality backup on plain arrays (graded question 1 of notebook 01).

    ``(T V)(s) = alpha log sum_a exp((r(s,a) + gamma sum_{s'} P(s'|s,a) V(s')) / alpha)``;
    ``R: [S, A]``, ``P: [S, A, S]``, ``V: [S]`` -> ``[S]``.
    """
    return soft_max(np.asarray(R) + gamma * (np.asarray(P) @ np.asarray(V)), _check_alpha(alpha))


def soft_value_iteration(
    mdp: TabularMDP, alpha: float, tol: float = 1e-12, max_iter: int = 1_000_000
) -> SoftOptimalSolution:
    """Solve the soft Bellman optimality equations by value iteration.

    Iterates ``V <- alpha log sum_a exp((r + gamma P V)/alpha)`` until the
    contraction bound ``gamma/(1-gamma) * ||V_k - V_{k-1}||_inf`` on the
    distance to ``V*`` is below ``tol`` (the backup is a gamma-contraction in the
    sup norm, exactly as in the hard-max case).
    """
    alpha = _check_alpha(alpha)
    V = np.zeros(mdp.n_states)
    bound_factor = mdp.gamma / (1.0 - mdp.gamma) if mdp.gamma > 0 else 0.0
    for iteration in range(1, max_iter + 1):
        V_new = soft_max(soft_bellman_backup(mdp, V), alpha)
        change = np.max(np.abs(V_new - V))
        V = V_new
        if bound_factor * change <= tol:
            break
    else:
        raise RuntimeError(f"soft value iteration did not reach tol={tol} in {max_iter} iterations")
    Q = soft_bellman_backup(mdp, V)
    V = soft_max(Q, alpha)
    pi = np.exp((Q - V[:, None]) / alpha)
    pi /= pi.sum(axis=1, keepdims=True)  # removes rounding drift only
    return SoftOptimalSolution(Q=Q, V=V, pi=pi, iterations=iteration)


def policy_entropy(pi: np.ndarray) -> np.ndarray:
    """Shannon entropy ``H(pi(.|s)) = -sum_a pi log pi`` per state (``0 log 0 = 0``); ``[S, A]`` -> ``[S]``."""
    return -xlogy(pi, pi).sum(axis=-1)


def soft_policy_evaluation(mdp: TabularMDP, pi: np.ndarray, alpha: float) -> SoftPolicyValues:
    """Exact soft values of an arbitrary policy by one linear solve.

    ``V^pi = (I - gamma P_pi)^{-1} (r_pi + alpha H_pi)`` with
    ``r_pi(s) = sum_a pi(a|s) r(s,a)`` and ``H_pi(s)`` the entropy of ``pi(.|s)``;
    then ``Q^pi = r + gamma P V^pi``.
    """
    alpha = _check_alpha(alpha)
    pi = mdp.check_policy(pi)
    reward_pi = (pi * mdp.R).sum(axis=1) + alpha * policy_entropy(pi)
    V = np.linalg.solve(np.eye(mdp.n_states) - mdp.gamma * mdp.state_transitions(pi), reward_pi)
    return SoftPolicyValues(Q=soft_bellman_backup(mdp, V), V=V)


def negative_regret(mdp: TabularMDP, pi: np.ndarray, alpha: float) -> np.ndarray:
    """Negative regret of acting with ``pi``: ``-Reg_pi(s,a) = Q^pi(s,a) - V*(s)``, ``[S, A]``.

    It is at most ``alpha log pi*(a|s) <= 0`` and is zero only where both the
    action and all later behaviour are optimal.
    """
    alpha = _check_alpha(alpha)
    V_star = soft_value_iteration(mdp, alpha).V
    return negative_regret_from_values(soft_policy_evaluation(mdp, pi, alpha).Q, V_star)


def negative_regret_from_values(Q_pi: np.ndarray, V_star: np.ndarray) -> np.ndarray:
    """``-Reg_pi(s,a) = Q^pi(s,a) - V*(s)`` from the two tables; ``Q_pi: [S, A]``, ``V_star: [S]`` -> ``[S, A]``."""
    Q_pi, V_star = np.asarray(Q_pi, dtype=float), np.asarray(V_star, dtype=float)
    if Q_pi.ndim != 2 or V_star.shape != Q_pi.shape[:1]:
        raise ValueError(f"need Q_pi [S, A] and V_star [S]; got {Q_pi.shape} and {V_star.shape}.")
    return Q_pi - V_star[:, None]


def kl_per_state(pi: np.ndarray, pi_ref: np.ndarray) -> np.ndarray:
    """``KL(pi(.|s) || pi_ref(.|s)) = sum_a pi log(pi / pi_ref)`` per state, ``[S]``.

    Infinite where ``pi`` puts mass on an action ``pi_ref`` rules out.
    """
    return rel_entr(pi, pi_ref).sum(axis=-1)


def sequential_kl(mdp: TabularMDP, pi: np.ndarray, pi_ref: np.ndarray) -> np.ndarray:
    """Discounted forward KL of ``pi`` from ``pi_ref`` along the future, ``[S, A]``.

    ``D(s,a) = sum_{k>=1} gamma^k E_pi[ KL(pi(.|s_k) || pi_ref(.|s_k)) | s_0=s, a_0=a ]``,
    where the future ``s_1, s_2, ...`` follows ``P`` and ``pi``. With
    ``W = (I - gamma P_pi)^{-1} kl`` (the discounted KL from a state onwards),
    ``D = gamma P W``.
    """
    pi = mdp.check_policy(pi, "pi")
    pi_ref = mdp.check_policy(pi_ref, "pi_ref")
    kl = kl_per_state(pi, pi_ref)
    if not np.all(np.isfinite(kl)):
        bad = np.flatnonzero(~np.isfinite(kl)).tolist()
        raise ValueError(
            f"KL(pi || pi_ref) is infinite in states {bad}: pi takes an action pi_ref never takes there."
        )
    W = np.linalg.solve(np.eye(mdp.n_states) - mdp.gamma * mdp.state_transitions(pi), kl)
    return mdp.gamma * (mdp.P @ W)


def policy_deviation_gap(mdp: TabularMDP, pi: np.ndarray, alpha: float) -> float:
    """Largest violation of the policy deviation identity, ``max |lhs - rhs|``.

    ``lhs = Q^pi(s,a) - V*(s)``, ``rhs = alpha log pi*(a|s) - alpha D_pi(s,a)``
    with ``D_pi`` the sequential KL of ``pi`` from ``pi*``. Zero up to rounding
    on every MDP; notebook 01 checks it in front of the reader.
    """
    lhs, rhs = policy_deviation_sides(mdp, pi, alpha)
    return float(np.max(np.abs(lhs - rhs)))


def policy_deviation_sides(mdp: TabularMDP, pi: np.ndarray, alpha: float) -> tuple[np.ndarray, np.ndarray]:
    """Both sides of the policy deviation identity, each ``[S, A]``.

    ``lhs = Q^pi(s,a) - V*(s)`` and ``rhs = alpha log pi*(a|s) - alpha D_pi(s,a)``.
    """
    alpha = _check_alpha(alpha)
    optimal = soft_value_iteration(mdp, alpha)
    lhs = soft_policy_evaluation(mdp, pi, alpha).Q - optimal.V[:, None]
    rhs = alpha * np.log(optimal.pi) - alpha * sequential_kl(mdp, pi, optimal.pi)
    return lhs, rhs


def random_mdp(n_states: int, n_actions: int, gamma: float, rng: np.random.Generator) -> TabularMDP:
    """A random dense MDP (Dirichlet transitions, Gaussian rewards) for tests and demonstrations."""
    P = rng.dirichlet(np.ones(n_states), size=(n_states, n_actions))
    R = rng.normal(size=(n_states, n_actions))
    init = rng.dirichlet(np.ones(n_states))
    return TabularMDP(P=P, R=R, gamma=gamma, init=init)


def random_policy(n_states: int, n_actions: int, rng: np.random.Generator) -> np.ndarray:
    """A random stochastic policy with full support, ``[S, A]``."""
    return rng.dirichlet(np.ones(n_actions), size=n_states)
