"""labcore.toy.maxent against closed forms, hand-solved cases and the deviation identity."""

import numpy as np
import pytest
from scipy.optimize import brentq

from labcore.toy import (
    TabularMDP,
    negative_regret,
    policy_deviation_gap,
    random_mdp,
    random_policy,
    sequential_kl,
    soft_policy_evaluation,
    soft_value_iteration,
)


def bandit(rewards, gamma):
    rewards = np.asarray(rewards, float)
    A = len(rewards)
    return TabularMDP(P=np.ones((1, A, 1)), R=rewards[None], gamma=gamma, init=np.ones(1))


@pytest.mark.parametrize("alpha", [0.1, 1.0, 5.0])
@pytest.mark.parametrize("gamma", [0.0, 0.5, 0.99])
def test_one_state_bandit_closed_form(alpha, gamma):
    r = np.array([1.0, -0.5, 2.0])
    sol = soft_value_iteration(bandit(r, gamma), alpha)
    V = alpha * np.log(np.sum(np.exp(r / alpha))) / (1 - gamma)
    assert sol.V[0] == pytest.approx(V, abs=1e-9)
    # the optimal policy is the Boltzmann distribution of the rewards, whatever gamma is
    np.testing.assert_allclose(sol.pi[0], np.exp(r / alpha) / np.exp(r / alpha).sum(), atol=1e-12)


def test_one_state_bandit_policy_evaluation():
    r, gamma, alpha = np.array([1.0, 3.0]), 0.8, 0.5
    pi = np.array([[0.25, 0.75]])
    values = soft_policy_evaluation(bandit(r, gamma), pi, alpha)
    entropy = -(0.25 * np.log(0.25) + 0.75 * np.log(0.75))
    V = (pi[0] @ r + alpha * entropy) / (1 - gamma)
    assert values.V[0] == pytest.approx(V, abs=1e-12)
    np.testing.assert_allclose(values.Q[0], r + gamma * V, atol=1e-12)


def two_state_mdp(a=1.0, b=0.5, r1=2.0, gamma=0.9):
    """s0: 'stay' (reward a, stays) or 'go' (reward b, to s1); s1 absorbs, both actions pay r1."""
    P = np.zeros((2, 2, 2))
    P[0, 0, 0] = P[0, 1, 1] = P[1, :, 1] = 1.0
    R = np.array([[a, b], [r1, r1]])
    return TabularMDP(P=P, R=R, gamma=gamma, init=np.array([1.0, 0.0]))


def test_two_state_optimal_values_hand_solved():
    a, b, r1, gamma, alpha = 1.0, 0.5, 2.0, 0.9, 0.7
    V1 = (r1 + alpha * np.log(2)) / (1 - gamma)

    def fixed_point(v0):  # V0 = alpha log(exp(Q_stay/alpha) + exp(Q_go/alpha))
        return alpha * np.logaddexp((a + gamma * v0) / alpha, (b + gamma * V1) / alpha) - v0

    V0 = brentq(fixed_point, -1e3, 1e3, xtol=1e-14)
    sol = soft_value_iteration(two_state_mdp(a, b, r1, gamma), alpha)
    np.testing.assert_allclose(sol.V, [V0, V1], atol=1e-9)
    np.testing.assert_allclose(sol.Q[0], [a + gamma * V0, b + gamma * V1], atol=1e-9)


def test_two_state_policy_evaluation_and_sequential_kl_hand_solved():
    a, b, r1, gamma, alpha = 1.0, 0.5, 2.0, 0.9, 0.7
    mdp = two_state_mdp(a, b, r1, gamma)
    pi = np.array([[0.6, 0.4], [0.2, 0.8]])
    ref = np.array([[0.5, 0.5], [0.5, 0.5]])
    H0 = -(0.6 * np.log(0.6) + 0.4 * np.log(0.4))
    H1 = -(0.2 * np.log(0.2) + 0.8 * np.log(0.8))
    V1 = (r1 + alpha * H1) / (1 - gamma)
    V0 = (0.6 * a + 0.4 * (b + gamma * V1) + alpha * H0) / (1 - 0.6 * gamma)
    values = soft_policy_evaluation(mdp, pi, alpha)
    np.testing.assert_allclose(values.V, [V0, V1], atol=1e-12)

    kl0 = 0.6 * np.log(0.6 / 0.5) + 0.4 * np.log(0.4 / 0.5)
    kl1 = 0.2 * np.log(0.2 / 0.5) + 0.8 * np.log(0.8 / 0.5)
    W1 = kl1 / (1 - gamma)  # discounted KL from s1 on, s1 included
    W0 = (kl0 + 0.4 * gamma * W1) / (1 - 0.6 * gamma)
    D = sequential_kl(mdp, pi, ref)
    np.testing.assert_allclose(D, [[gamma * W0, gamma * W1], [gamma * W1, gamma * W1]], atol=1e-12)


@pytest.mark.parametrize("seed", range(6))
def test_policy_deviation_identity_on_random_mdps(seed):
    rng = np.random.default_rng(seed)
    S, A = rng.integers(2, 9), rng.integers(2, 5)
    gamma = [0.0, 0.5, 0.9, 0.97, 0.99, 0.3][seed]
    alpha = float(rng.uniform(0.05, 3.0))
    mdp = random_mdp(S, A, gamma, rng)
    pi = random_policy(S, A, rng)
    assert policy_deviation_gap(mdp, pi, alpha) < 1e-8


def test_identity_terms_separately_and_sign_of_regret():
    rng = np.random.default_rng(42)
    mdp, alpha = random_mdp(5, 3, 0.9, rng), 0.4
    pi = random_policy(5, 3, rng)
    opt = soft_value_iteration(mdp, alpha)
    regret = negative_regret(mdp, pi, alpha)
    D = sequential_kl(mdp, pi, opt.pi)
    np.testing.assert_allclose(regret, alpha * np.log(opt.pi) - alpha * D, atol=1e-9)
    assert np.all(D >= 0)
    assert np.all(regret <= alpha * np.log(opt.pi) + 1e-12)
    # acting optimally: no future KL, and the negative regret is exactly alpha log pi*
    np.testing.assert_allclose(sequential_kl(mdp, opt.pi, opt.pi), 0.0, atol=1e-12)
    np.testing.assert_allclose(negative_regret(mdp, opt.pi, alpha), alpha * np.log(opt.pi), atol=1e-9)
    # soft evaluation of pi* gives back V*
    np.testing.assert_allclose(soft_policy_evaluation(mdp, opt.pi, alpha).V, opt.V, atol=1e-9)


def test_sequential_kl_against_monte_carlo_free_power_series():
    """D from the linear solve equals the truncated series sum_k gamma^k E[KL(s_k)] built step by step."""
    rng = np.random.default_rng(3)
    mdp = random_mdp(4, 2, 0.8, rng)
    pi, ref = random_policy(4, 2, rng), random_policy(4, 2, rng)
    kl = np.sum(pi * np.log(pi / ref), axis=1)
    P_pi = np.einsum("sa,sat->st", pi, mdp.P)
    dist = mdp.P.copy()  # distribution of s_1 given (s_0, a_0): [S, A, S]
    series = np.zeros((4, 2))
    for k in range(1, 200):
        series += mdp.gamma**k * dist @ kl
        dist = dist @ P_pi
    np.testing.assert_allclose(sequential_kl(mdp, pi, ref), series, atol=1e-12)


def test_sequential_kl_infinite_support_mismatch_is_an_error():
    mdp = two_state_mdp()
    pi = np.array([[0.5, 0.5], [0.5, 0.5]])
    ref = np.array([[1.0, 0.0], [0.5, 0.5]])
    with pytest.raises(ValueError, match="infinite"):
        sequential_kl(mdp, pi, ref)


def test_soft_value_backup_on_a_bandit_by_hand():
    from labcore.toy import soft_value_backup
    # one state, two actions with rewards 1 and 3, V = 2, gamma 0.5, alpha 2: 2 log(e^{(1+1)/2} + e^{(3+1)/2})
    out = soft_value_backup(np.array([[1.0, 3.0]]), np.ones((1, 2, 1)), 0.5, np.array([2.0]), 2.0)
    assert out == pytest.approx([2.0 * np.log(np.exp(1.0) + np.exp(2.0))])


def test_soft_value_backup_fixed_point_is_v_star_and_stays_finite():
    from labcore.toy import soft_value_backup
    mdp = random_mdp(6, 3, 0.9, np.random.default_rng(3))
    sol = soft_value_iteration(mdp, 0.4)
    np.testing.assert_allclose(soft_value_backup(mdp.R, mdp.P, mdp.gamma, sol.V, 0.4), sol.V, atol=1e-9)
    # rewards of 500 at temperature 0.01: the max-shift keeps the soft max finite and close to the hard max
    hard = (500 * mdp.R).max(axis=1)
    soft = soft_value_backup(500 * mdp.R, mdp.P, 0.0, np.zeros(6), 0.01)
    assert np.all(np.isfinite(soft)) and np.all(soft >= hard) and np.all(soft <= hard + 0.01 * np.log(3))


def test_negative_regret_from_values_and_deviation_sides():
    from labcore.toy import negative_regret_from_values, policy_deviation_sides
    mdp = random_mdp(5, 2, 0.8, np.random.default_rng(4))
    pi = random_policy(5, 2, np.random.default_rng(5))
    lhs, rhs = policy_deviation_sides(mdp, pi, 0.6)
    np.testing.assert_allclose(lhs, negative_regret(mdp, pi, 0.6), atol=1e-12)
    np.testing.assert_allclose(lhs, rhs, atol=1e-9)
    np.testing.assert_allclose(negative_regret_from_values(np.array([[1.0, 2.0]]), np.array([3.0])), [[-2.0, -1.0]])
    with pytest.raises(ValueError, match="V_star"):
        negative_regret_from_values(np.zeros((3, 2)), np.zeros(2))
