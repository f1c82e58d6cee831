"""Fitting a tabular policy to pairwise segment preferences (Bradley-Terry).

Both scores used in notebook 01 are linear in the policy's log-probabilities:
a segment's score is ``S(sigma) = c_sigma + sum_{s,a} phi_sigma[s,a] log pi(a|s)``.
For the label-free (CPL/DPO-style) score ``phi`` puts ``alpha`` on every scored
``(s_t, a_t)``; for the PPL score it also puts ``alpha gamma^k mu_sigma(.|s_{t+k})``
on the look-ahead states, because ``-KL(mu || pi) = sum_a mu log pi + H(mu)``
(the entropy goes into ``c_sigma``). So one fitter serves every score, and
exact (infinite-data) and sampled datasets differ only in their pair weights.

The fitter minimises the Bradley-Terry cross-entropy
``L(theta) = sum_m w_m [ -y_m log sigmoid(S1_m - S2_m) - (1 - y_m) log sigmoid(S2_m - S1_m) ] / sum_m w_m``
over softmax logits ``theta: [S, A]`` with scipy's L-BFGS-B and the exact
gradient; a tiny ridge term fixes the softmax's free shift per state and keeps
logits finite when a dataset is separable.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import minimize
from scipy.special import expit, log_softmax, softmax


@dataclass(frozen=True)
class LinearSegmentScores:
    """``M`` preference pairs, each side's score written as ``c + <phi, log pi>``."""

    phi_1: np.ndarray
    """Coefficients on ``log pi(a|s)`` for the first segment of each pair, ``[M, S, A]``."""
    const_1: np.ndarray
    """Score offset of the first segment, ``[M]``."""
    phi_2: np.ndarray
    """Coefficients for the second segment, ``[M, S, A]``."""
    const_2: np.ndarray
    """Score offset of the second segment, ``[M]``."""
    label: np.ndarray
    """Probability that the first segment is preferred, in ``[0, 1]``, ``[M]``."""
    weight: np.ndarray
    """Non-negative weight of each pair (a probability, or a count), ``[M]``."""

    def __post_init__(self) -> None:
        M = len(self.label)
        if self.phi_1.shape != self.phi_2.shape or self.phi_1.ndim != 3 or self.phi_1.shape[0] != M:
            raise ValueError(
                f"phi_1 and phi_2 must both be [M, S, A] with M = {M} pairs; got {self.phi_1.shape} and {self.phi_2.shape}."
            )
        for name in ("const_1", "const_2", "label", "weight"):
            arr = getattr(self, name)
            if arr.shape != (M,):
                raise ValueError(f"{name} must have shape [M] = ({M},); got {arr.shape}.")
            if not np.all(np.isfinite(arr)):
                raise ValueError(f"{name} contains NaN or infinite values.")
        if np.any((self.label < 0) | (self.label > 1)):
            raise ValueError("label must lie in [0, 1] (1: first segment preferred, 0.5: tie).")
        if np.any(self.weight < 0) or self.weight.sum() <= 0:
            raise ValueError("weight must be non-negative with a positive sum.")


def bradley_terry_loss_and_grad(theta: np.ndarray, pairs: LinearSegmentScores, ridge: float) -> tuple[float, np.ndarray]:
    """Mean Bradley-Terry cross-entropy and its exact gradient in the logits ``theta: [S, A]``."""
    log_pi = log_softmax(theta, axis=-1)
    dphi = pairs.phi_1 - pairs.phi_2
    margin = pairs.const_1 - pairs.const_2 + np.einsum("msa,sa->m", dphi, log_pi)
    w = pairs.weight / pairs.weight.sum()
    # -y log sig(m) - (1-y) log sig(-m) = softplus(m) - y m, written stably.
    loss = np.sum(w * (np.logaddexp(0.0, margin) - pairs.label * margin))
    dmargin = w * (expit(margin) - pairs.label)
    G = np.einsum("m,msa->sa", dmargin, dphi)  # d loss / d log pi
    grad = G - softmax(theta, axis=-1) * G.sum(axis=-1, keepdims=True)
    return loss + ridge * np.sum(theta**2), grad + 2.0 * ridge * theta


@dataclass(frozen=True)
class PreferenceFit:
    """A policy fitted to preferences."""

    log_pi: np.ndarray
    """Fitted ``log pi(a|s)``, ``[S, A]``."""
    loss: float
    """Final mean cross-entropy (ridge included)."""


def fit_policy_to_preferences(
    pairs: LinearSegmentScores, ridge: float = 1e-12, theta0: np.ndarray | None = None
) -> PreferenceFit:
    """Maximum-likelihood policy for the Bradley-Terry model ``P(sigma1 > sigma2) = sigmoid(S1 - S2)``."""
    shape = pairs.phi_1.shape[1:]
    start = np.zeros(shape) if theta0 is None else np.asarray(theta0, dtype=np.float64)

    def fun(x: np.ndarray) -> tuple[float, np.ndarray]:
        loss, grad = bradley_terry_loss_and_grad(x.reshape(shape), pairs, ridge)
        return loss, grad.ravel()

    result = minimize(fun, start.ravel(), jac=True, method="L-BFGS-B", options={"maxiter": 10_000, "gtol": 1e-12, "ftol": 1e-15})
    theta = result.x.reshape(shape)
    return PreferenceFit(log_pi=log_softmax(theta, axis=-1), loss=float(result.fun))
