"""Segments, preference labels and the B-Pref scripted teachers.

Three ways to label a pair:

* the **course report's rule** (the report *Preference Optimization for Continuous
  Robotic Control*) over whole episodes: success beats failure; between two
  successes the higher discounted return (gamma 0.99) wins; two failures tie;
* **segment return**: the segment with the higher sum of rewards wins;
* the **B-Pref teachers** (Lee et al. 2021), scripted stand-ins for people:
  ``stochastic`` (Bradley-Terry with rationality ``beta``), ``mistake`` (flip
  with probability ``epsilon``), ``skip`` (no answer when both segments are
  poor), ``equal`` (a tie when the returns are close), ``myopic`` (later steps
  weigh more, ``gamma^(H-1-t)``), composable in one :class:`Teacher`.

Conventions. The presets follow B-Pref's own ``get_label`` (``reward_model.py``
of rll-research/BPref), so "beta = 1" or "skip 0.1" means what it means there:

* the stochastic teacher prefers ``a`` with probability
  ``sigmoid(beta (R_a - R_b))`` on the returns themselves. Meta-World segment
  returns are large (a mean of about 48 for 64 steps on notebook 02's data), so
  B-Pref's ``beta = 1`` is nearly an oracle;
  ``beta_scale="mean_abs_return"`` keeps the lab's earlier scaled teacher,
  ``sigmoid(beta (R_a - R_b) / R_bar)`` with ``R_bar`` the batch's mean absolute
  return, for which ``beta = 1`` is a genuinely noisy person;
* skip and equal compare the plain (undiscounted) sums ``S_a, S_b``, even for a
  myopic teacher, with thresholds ``fraction * m``; ``m`` is the batch's mean
  absolute plain segment return (B-Pref's margin is the mean true return of a
  segment-length piece of recent episodes, the same quantity measured on the
  agent's data). A query is answered when ``max(S_a, S_b) > skip_fraction * m``
  (no skipping at 0) and tied when ``|S_a - S_b| < equal_fraction * m``;
* a deterministic teacher answers "the first segment" on an exact tie, as
  B-Pref does (``exact_ties="half"`` answers 0.5 instead);
* the mistake flip comes before the "equal" answer, as in B-Pref.

B-Pref's training loop multiplies its skip and equal thresholds by their
fraction a second time from PEBBLE's second feedback session on (they are set
as ``margin * eps`` and the setter multiplies by ``eps`` again), so its
thresholds shrink to ``eps^2 m`` after the first session; the mistake rate is
only ever read. Here every parameter is used as given.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
from scipy.special import expit

from labcore.data.datasets import PreferencePair
from labcore.sim.rollouts import Episode


def report_rule_pairs(episodes: list[Episode], pairs_per_episode: int, rng: np.random.Generator, gamma: float = 0.99) -> list[PreferencePair]:
    """Whole-episode pairs labelled by the course report's rule; each episode is paired with ``pairs_per_episode`` random others."""
    if len(episodes) < 2:
        raise ValueError("need at least two episodes to make pairs.")
    pairs = []
    for i, ep in enumerate(episodes):
        others = rng.choice(np.delete(np.arange(len(episodes)), i), size=min(pairs_per_episode, len(episodes) - 1), replace=False)
        for j in others:
            other = episodes[int(j)]
            label = report_rule_label(ep, other, gamma)
            pairs.append(PreferencePair(ep.episode_id, 0, len(ep), other.episode_id, 0, len(other), label))
    return pairs


def report_rule_label(a: Episode, b: Episode, gamma: float = 0.99) -> float:
    """1 if ``a`` is preferred, 0 if ``b``, 0.5 for a tie (both failed, or equal returns)."""
    if a.succeeded != b.succeeded:
        return 1.0 if a.succeeded else 0.0
    if not a.succeeded:
        return 0.5
    ra, rb = a.discounted_return(gamma), b.discounted_return(gamma)
    return 1.0 if ra > rb else 0.0 if ra < rb else 0.5


@dataclass(frozen=True)
class SegmentPairs:
    """Random pairs of equal-length segments and their per-step rewards."""

    episode: np.ndarray
    """Episode index of each side, ``[P, 2]``."""
    start: np.ndarray
    """First step of each side, ``[P, 2]``; segments cover ``[start, start + length)``."""
    length: int
    rewards: np.ndarray
    """Per-step rewards, ``[P, 2, length]``."""

    def to_pairs(self, episodes: list[Episode], labels: np.ndarray, keep: np.ndarray | None = None) -> list[PreferencePair]:
        keep = np.ones(len(labels), bool) if keep is None else keep
        out = []
        for k in np.flatnonzero(keep):
            (ea, eb), (sa, sb) = self.episode[k], self.start[k]
            out.append(PreferencePair(episodes[ea].episode_id, int(sa), int(sa) + self.length,
                                      episodes[eb].episode_id, int(sb), int(sb) + self.length, float(labels[k])))
        return out


def sample_segment_pairs(episodes: list[Episode], n_pairs: int, length: int, rng: np.random.Generator) -> SegmentPairs:
    """Draw ``n_pairs`` pairs of segments of ``length`` steps from distinct episodes."""
    lengths = np.array([len(ep) for ep in episodes])
    eligible = np.flatnonzero(lengths >= length)
    if len(eligible) < 2:
        raise ValueError(f"need two episodes with at least {length} steps; have {len(eligible)}.")
    ep = np.stack([rng.choice(eligible, size=2, replace=False) for _ in range(n_pairs)])
    start = rng.integers(0, lengths[ep] - length + 1)
    rewards = np.stack([[episodes[e].rewards[s:s + length] for e, s in zip(ep[k], start[k])] for k in range(n_pairs)])
    return SegmentPairs(episode=ep, start=start, length=length, rewards=rewards)


def return_labels(returns: np.ndarray) -> np.ndarray:
    """Oracle labels from segment returns ``[P, 2]``: 1, 0, or 0.5 on an exact tie."""
    return np.where(returns[:, 0] > returns[:, 1], 1.0, np.where(returns[:, 0] < returns[:, 1], 0.0, 0.5))


def myopic_return(rewards: np.ndarray, myopic_gamma: float) -> np.ndarray:
    """The return a myopic teacher sees, ``sum_t myopic_gamma^(H-1-t) r_t`` over the last axis: ``[..., H]`` -> ``[...]``."""
    rewards = np.asarray(rewards, dtype=np.float64)
    H = rewards.shape[-1]
    return (rewards * myopic_gamma ** (H - 1 - np.arange(H))).sum(-1)


def stochastic_preference_probability(return_a, return_b, beta: float, scale: float) -> np.ndarray:
    """The stochastic teacher's ``P(a preferred) = sigmoid(beta (R_a - R_b) / scale)`` (arrays broadcast)."""
    return expit(beta * (np.asarray(return_a, dtype=np.float64) - np.asarray(return_b, dtype=np.float64)) / scale)


@dataclass(frozen=True)
class Teacher:
    """A B-Pref scripted teacher, with B-Pref's conventions (see the module docstring); the defaults are the oracle.

    ``R``: the return the teacher sees (myopically weighted); ``S``: the plain sum of rewards; ``m``: the batch's
    mean ``|S|``.
    """

    beta: float = np.inf
    """Rationality: ``P(a > b) = sigmoid(beta (R_a - R_b))`` (B-Pref); ``inf`` answers deterministically."""
    mistake: float = 0.0
    """Probability of flipping the answer."""
    skip_fraction: float = 0.0
    """Answer only when ``max(S_a, S_b) > skip_fraction * m`` (B-Pref's ``eps_skip``; 0: never skip)."""
    equal_fraction: float = 0.0
    """Answer 'equal' (0.5) when ``|S_a - S_b| < equal_fraction * m`` (B-Pref's ``eps_equal``)."""
    myopic_gamma: float = 1.0
    """Weight step ``t`` of an ``H``-step segment by ``myopic_gamma^(H-1-t)`` (B-Pref's ``teacher_gamma``)."""
    beta_scale: Literal["raw", "mean_abs_return"] = "raw"
    """``raw``: B-Pref's ``beta (R_a - R_b)``; ``mean_abs_return``: the lab's scaled ``beta (R_a - R_b) / R_bar``."""
    exact_ties: Literal["first", "half"] = "first"
    """A deterministic teacher's answer when ``R_a == R_b``: ``first`` (B-Pref: segment ``a``) or ``half`` (0.5)."""

    def __post_init__(self) -> None:
        if not (self.beta > 0):
            raise ValueError(f"beta must be > 0 (inf for a deterministic teacher); got {self.beta}.")
        if not (0 <= self.mistake <= 1):
            raise ValueError(f"mistake is a probability; got {self.mistake}.")
        if self.skip_fraction < 0 or self.equal_fraction < 0 or not (0 < self.myopic_gamma <= 1):
            raise ValueError("skip_fraction and equal_fraction must be >= 0 and myopic_gamma in (0, 1].")
        if self.beta_scale not in ("raw", "mean_abs_return") or self.exact_ties not in ("first", "half"):
            raise ValueError("beta_scale is 'raw' or 'mean_abs_return'; exact_ties is 'first' or 'half'.")

    def label(self, rewards: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """Answer queries ``rewards [P, 2, H]``; returns ``(labels [P], answered [P] bool)``.

        Skipped queries have ``answered = False`` (and label NaN).
        """
        rewards = np.asarray(rewards, dtype=np.float64)
        if rewards.ndim != 3 or rewards.shape[1] != 2:
            raise ValueError(f"rewards must be [pairs, 2, steps]; got {rewards.shape}.")
        if not np.all(np.isfinite(rewards)):
            raise ValueError("rewards contain NaN or infinite values.")
        S = rewards.sum(-1)  # [P, 2], what skip and equal look at
        R = myopic_return(rewards, self.myopic_gamma)  # [P, 2], what the answer is based on
        margin = np.mean(np.abs(S)) or 1.0
        if np.isinf(self.beta):
            labels = return_labels(R) if self.exact_ties == "half" else (R[:, 0] >= R[:, 1]).astype(np.float64)
        else:
            scale = (np.mean(np.abs(R)) or 1.0) if self.beta_scale == "mean_abs_return" else 1.0
            labels = (rng.random(len(R)) < stochastic_preference_probability(R[:, 0], R[:, 1], self.beta, scale)).astype(np.float64)
        flip = rng.random(len(R)) < self.mistake
        labels = np.where(flip, 1.0 - labels, labels)
        labels = np.where(np.abs(S[:, 0] - S[:, 1]) < self.equal_fraction * margin, 0.5, labels)
        answered = S.max(axis=1) > self.skip_fraction * margin if self.skip_fraction > 0 else np.ones(len(S), bool)
        return np.where(answered, labels, np.nan), answered


#: The B-Pref presets (B-Pref's conventions), and the lab's scaled stochastic teacher.
TEACHERS = {
    "oracle": Teacher(),
    "stochastic": Teacher(beta=1.0),
    "stochastic_scaled": Teacher(beta=1.0, beta_scale="mean_abs_return"),
    "mistake": Teacher(mistake=0.1),
    "skip": Teacher(skip_fraction=0.1),
    "equal": Teacher(equal_fraction=0.1),
    "myopic": Teacher(myopic_gamma=0.9),
}


@dataclass(frozen=True)
class TeacherReport:
    """How a teacher's answers compare with the true ordering of segment returns."""

    agreement: float
    """Share of answered, non-tied answers that agree with the true (strict) return order."""
    tie_share: float
    """Share of answered queries labelled 0.5."""
    skip_share: float
    """Share of queries skipped."""


def teacher_report(teacher: Teacher, pairs: SegmentPairs, rng: np.random.Generator) -> TeacherReport:
    """Ask ``teacher`` every query in ``pairs`` and score it against the undiscounted segment returns."""
    labels, answered = teacher.label(pairs.rewards, rng)
    truth = return_labels(pairs.rewards.sum(-1))
    decided = answered & (labels != 0.5) & (truth != 0.5)
    return TeacherReport(
        agreement=float(np.mean(labels[decided] == truth[decided])) if decided.any() else float("nan"),
        tie_share=float(np.mean(labels[answered] == 0.5)) if answered.any() else float("nan"),
        skip_share=float(1 - answered.mean()),
    )
