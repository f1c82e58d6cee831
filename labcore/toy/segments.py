"""Cutting trajectories into segments and asking how well a per-step signal ranks them.

Used in notebook 01 to compare sparse reward with dense regret. Ranking is
scored by pairwise agreement with a reference quality and by Kendall's tau
(``scipy.stats.kendalltau``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.stats import kendalltau


def segment_sums(per_step: np.ndarray, valid: np.ndarray, length: int) -> np.ndarray:
    """Sum a per-step signal over consecutive segments.

    ``per_step, valid: [N, T]`` -> ``[N * (T // length)]``; steps marked invalid
    (after the episode ended) contribute nothing.
    """
    if per_step.shape != valid.shape:
        raise ValueError(f"per_step {per_step.shape} and valid {valid.shape} must have the same shape.")
    N, T = per_step.shape
    if not (1 <= length <= T):
        raise ValueError(f"segment length must lie in [1, {T}]; got {length}.")
    k = T // length
    x = np.where(valid, per_step, 0.0)[:, : k * length].reshape(N, k, length)
    return x.sum(axis=-1).reshape(-1)


@dataclass(frozen=True)
class RankingReport:
    """How well a segment score orders segments by a reference quality."""

    pairwise_accuracy: float
    """Share of segment pairs with different reference quality that the score orders correctly (score ties count half)."""
    kendall_tau: float
    """Kendall's tau-b between score and reference (``scipy.stats.kendalltau``)."""
    informative_share: float
    """Share of those pairs that the score does not tie."""


def ranking_report(score: np.ndarray, reference: np.ndarray, rng: np.random.Generator, max_pairs: int = 200_000) -> RankingReport:
    """Compare ``score: [M]`` to ``reference: [M]`` on random pairs drawn with ``rng``."""
    score, reference = np.asarray(score, float), np.asarray(reference, float)
    if score.shape != reference.shape or score.ndim != 1:
        raise ValueError(f"score and reference must be 1-d arrays of one length; got {score.shape} and {reference.shape}.")
    i = rng.integers(0, len(score), size=max_pairs)
    j = rng.integers(0, len(score), size=max_pairs)
    keep = reference[i] != reference[j]
    i, j = i[keep], j[keep]
    truth = np.sign(reference[i] - reference[j])
    guess = np.sign(score[i] - score[j])
    accuracy = np.mean(np.where(guess == 0, 0.5, guess == truth))
    tau = kendalltau(score, reference).statistic
    return RankingReport(pairwise_accuracy=float(accuracy), kendall_tau=float(tau), informative_share=float(np.mean(guess != 0)))
