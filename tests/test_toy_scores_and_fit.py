"""Segment scores and the Bradley-Terry fitter."""

import numpy as np
import pytest
from scipy.special import log_softmax

from labcore.toy.preferences import LinearSegmentScores, bradley_terry_loss_and_grad, fit_policy_to_preferences
from labcore.toy.scores import label_free_features, label_free_score, ppl_features, ppl_score


def random_log_pi(rng, S=4, A=3):
    return log_softmax(rng.normal(size=(S, A)), axis=-1)


def test_label_free_score_hand_computed():
    log_pi = np.log(np.array([[0.5, 0.5], [0.25, 0.75]]))
    # steps (s0, a1), (s1, a1); the last state is only reached
    assert label_free_score(log_pi, [0, 1, 0], [1, 1], alpha=2.0) == pytest.approx(2.0 * (np.log(0.5) + np.log(0.75)))


def test_ppl_score_hand_computed():
    pi = np.array([[0.5, 0.5], [0.25, 0.75]])
    mu = np.array([[0.9, 0.1], [0.5, 0.5]])
    kl = lambda s: np.sum(mu[s] * np.log(mu[s] / pi[s]))  # noqa: E731
    alpha, gamma = 0.5, 0.9
    states, actions = [0, 1, 0], [1, 0]
    # horizon 1: each step looks one state ahead
    expected = alpha * (np.log(0.5) - gamma * kl(1)) + gamma * alpha * (np.log(0.25) - gamma * kl(0))
    assert ppl_score(np.log(pi), states, actions, mu, alpha, gamma, horizon=1) == pytest.approx(expected)
    # horizon 2: the first step also sees two states ahead; the second cannot look past the segment
    expected2 = alpha * (np.log(0.5) - gamma * kl(1) - gamma**2 * kl(0)) + gamma * alpha * (np.log(0.25) - gamma * kl(0))
    assert ppl_score(np.log(pi), states, actions, mu, alpha, gamma, horizon=2) == pytest.approx(expected2)


@pytest.mark.parametrize("seed", range(4))
def test_linear_forms_equal_direct_scores(seed):
    rng = np.random.default_rng(seed)
    log_pi = random_log_pi(rng)
    mu = np.exp(random_log_pi(rng))
    T = int(rng.integers(1, 6))
    states, actions = rng.integers(0, 4, size=T + 1), rng.integers(0, 3, size=T)
    phi, c = label_free_features(4, 3, states, actions, 0.3)
    assert c + np.sum(phi * log_pi) == pytest.approx(label_free_score(log_pi, states, actions, 0.3))
    for horizon in (1, 2, 5):
        phi, c = ppl_features(states, actions, mu, 0.3, 0.95, horizon)
        assert c + np.sum(phi * log_pi) == pytest.approx(ppl_score(log_pi, states, actions, mu, 0.3, 0.95, horizon))


def test_segment_shape_errors():
    log_pi = np.log(np.full((2, 2), 0.5))
    with pytest.raises(ValueError, match=r"states \[T\+1\]"):
        label_free_score(log_pi, [0, 1], [0, 1], 1.0)
    with pytest.raises(ValueError, match="out of range"):
        label_free_score(log_pi, [0, 5], [0], 1.0)


def random_pairs(rng, M=30, S=3, A=2):
    return LinearSegmentScores(
        phi_1=rng.random((M, S, A)), const_1=rng.normal(size=M),
        phi_2=rng.random((M, S, A)), const_2=rng.normal(size=M),
        label=rng.random(M), weight=rng.random(M),
    )


def test_bradley_terry_gradient_matches_finite_differences():
    rng = np.random.default_rng(0)
    pairs = random_pairs(rng)
    theta = rng.normal(size=(3, 2))
    _, grad = bradley_terry_loss_and_grad(theta, pairs, ridge=1e-3)
    eps = 1e-6
    numeric = np.zeros_like(theta)
    for idx in np.ndindex(theta.shape):
        step = np.zeros_like(theta)
        step[idx] = eps
        numeric[idx] = (bradley_terry_loss_and_grad(theta + step, pairs, 1e-3)[0] - bradley_terry_loss_and_grad(theta - step, pairs, 1e-3)[0]) / (2 * eps)
    np.testing.assert_allclose(grad, numeric, atol=1e-8)


def test_fit_recovers_two_option_logit():
    """Score alpha log pi(a) on a one-state problem: the MLE is logit(q) = alpha (log pi(0) - log pi(1))."""
    alpha, q = 0.5, 0.8
    phi_0, phi_1 = np.zeros((1, 2)), np.zeros((1, 2))
    phi_0[0, 0] = alpha
    phi_1[0, 1] = alpha
    pairs = LinearSegmentScores(
        phi_1=np.stack([phi_0]), const_1=np.zeros(1), phi_2=np.stack([phi_1]), const_2=np.zeros(1),
        label=np.array([q]), weight=np.ones(1),
    )
    fit = fit_policy_to_preferences(pairs)
    assert alpha * (fit.log_pi[0, 0] - fit.log_pi[0, 1]) == pytest.approx(np.log(q / (1 - q)), abs=1e-6)


def test_bad_pairs_rejected():
    rng = np.random.default_rng(1)
    good = random_pairs(rng, M=4)
    with pytest.raises(ValueError, match="label must lie"):
        LinearSegmentScores(good.phi_1, good.const_1, good.phi_2, good.const_2, good.label + 2, good.weight)
    with pytest.raises(ValueError, match="NaN"):
        LinearSegmentScores(good.phi_1, good.const_1 * np.nan, good.phi_2, good.const_2, good.label, good.weight)
    with pytest.raises(ValueError, match=r"\[M, S, A\]"):
        LinearSegmentScores(good.phi_1[:3], good.const_1, good.phi_2, good.const_2, good.label, good.weight)
