"""Segment pools and the two feedback settings of the CPL paper (notebook 04).

A **pool** holds ``S`` segments of ``L`` steps cut from a dataset's episodes,
each with a scalar label score: the regret score of :mod:`labcore.data.oracle`
(what CPL and PPL assume), or, as the contrast, the raw segment return.
Segments start on a grid (every ``stride`` steps) so that the oracle's value
rollouts are shared by the segments that begin or end on the same step.

Feedback comes in two settings, as in the official CPL code:

* **dense**: every update pairs each segment of a random batch with another
  segment drawn uniformly from the whole pool (re-paired every batch);
* **sparse**: one fixed set of comparisons drawn once.

A pair's target is ``y = 1`` when its first segment has the higher score,
``0`` when the second has, and ``0.5`` on an exact tie: ties are trained as
half-and-half targets, not dropped.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from labcore.core.parallel import map_in_workers
from labcore.sim.rollouts import Episode


@dataclass(frozen=True)
class SegmentPool:
    """``S`` segments of ``length`` steps with their label scores."""

    episode: np.ndarray
    """Index into the dataset's episode list, ``[S]``."""
    start: np.ndarray
    """First step, ``[S]``; a segment covers steps ``[start, start + length)``."""
    length: int
    """Steps per segment."""
    rewards: np.ndarray
    """Per-step rewards, ``[S, length]``."""
    score: np.ndarray
    """The label score of each segment, ``[S]`` (regret or return)."""

    def __len__(self) -> int:
        return len(self.episode)

    def with_scores(self, score: np.ndarray) -> "SegmentPool":
        score = np.asarray(score, dtype=np.float64)
        if score.shape != (len(self),):
            raise ValueError(f"need one score per segment ({len(self)}); got shape {score.shape}.")
        if not np.all(np.isfinite(score)):
            raise ValueError("segment scores must be finite.")
        return SegmentPool(self.episode, self.start, self.length, self.rewards, score)


def grid_segments(episodes: list[Episode], length: int, stride: int, per_episode: int | None, rng: np.random.Generator) -> SegmentPool:
    """Segments starting on multiples of ``stride``; ``per_episode`` of each episode's grid starts chosen at random (all if ``None``).

    Scores start as the segments' undiscounted returns.
    """
    if length < 1 or stride < 1:
        raise ValueError(f"length and stride must be >= 1; got {length}, {stride}.")
    rows = []
    for i, ep in enumerate(episodes):
        starts = np.arange(0, len(ep) - length + 1, stride)
        if len(starts) == 0:
            continue
        if per_episode is not None and per_episode < len(starts):
            starts = np.sort(rng.choice(starts, size=per_episode, replace=False))
        rows += [(i, int(s)) for s in starts]
    if len(rows) < 2:
        raise ValueError(f"need at least two segments of {length} steps; episodes are too short or too few.")
    episode, start = np.array([r[0] for r in rows]), np.array([r[1] for r in rows])
    rewards = np.stack([episodes[e].rewards[s:s + length] for e, s in rows])
    return SegmentPool(episode, start, length, rewards, rewards.sum(-1))


def _values_job(args):
    from labcore.data.oracle import oracle_values
    from labcore.sim.rollouts import env_for, init_worker

    episode, steps, gamma = args
    init_worker()
    return oracle_values(episode, steps, gamma, env=env_for(episode.job.env))


def regret_scores(episodes: list[Episode], pool: SegmentPool, gamma: float = 0.99, workers: int | None = None,
                  progress: bool = True) -> tuple[np.ndarray, dict]:
    """Regret scores of every segment of ``pool`` (:func:`labcore.data.oracle.regret_score`), with the oracle's values.

    Each episode is re-simulated once, in parallel over ``workers`` processes,
    and the expert's value computed at every step where one of its segments
    starts or ends. Returns ``(scores [S], info)``; ``info`` holds the values
    (``value_first``, ``value_last``) and the number of expert steps simulated.
    """
    from labcore.core.progress import tqdm

    from labcore.data.oracle import regret_score
    from labcore.sim.rollouts import default_workers

    needed: dict[int, set[int]] = {}
    for e, s in zip(pool.episode, pool.start):
        needed.setdefault(int(e), set()).update({int(s), int(s) + pool.length})
    order = sorted(needed)
    payload = [(episodes[e], np.array(sorted(needed[e])), gamma) for e in order]
    workers = default_workers() if workers is None else max(1, int(workers))
    if workers == 1:
        values = [_values_job(p) for p in tqdm(payload, desc="oracle values", disable=not progress)]
    else:
        values = map_in_workers(_values_job, payload, workers, chunksize=4, desc="oracle values", progress=progress)
    lookup = {(e, int(t)): float(v) for e, p, vals in zip(order, payload, values) for t, v in zip(p[1], vals)}
    value_first = np.array([lookup[(int(e), int(s))] for e, s in zip(pool.episode, pool.start)])
    value_last = np.array([lookup[(int(e), int(s) + pool.length)] for e, s in zip(pool.episode, pool.start)])
    expert_steps = int(sum(len(episodes[e]) - t for e in order for t in needed[e] if t < len(episodes[e])))
    scores = regret_score(pool.rewards, value_first, value_last, gamma)
    return scores, {"value_first": value_first, "value_last": value_last, "expert_steps": expert_steps}


def preference_targets(score_a: np.ndarray, score_b: np.ndarray) -> np.ndarray:
    """``y = P(a preferred)``: 1 if ``score_a > score_b``, 0 if lower, 0.5 on an exact tie."""
    score_a, score_b = np.asarray(score_a, float), np.asarray(score_b, float)
    return np.where(score_a > score_b, 1.0, np.where(score_a < score_b, 0.0, 0.5))


def dense_batch(pool: SegmentPool, first: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pair each segment index in ``first`` with a uniformly drawn partner; returns ``(a [b], b [b], y [b])``."""
    partner = rng.integers(0, len(pool), size=len(first))
    return first, partner, preference_targets(pool.score[first], pool.score[partner])


def sparse_comparisons(pool: SegmentPool, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``n`` fixed comparisons of distinct segments drawn once: ``(a [n], b [n], y [n])``."""
    a = rng.integers(0, len(pool), size=n)
    b = (a + rng.integers(1, len(pool), size=n)) % len(pool)  # never a segment against itself
    return a, b, preference_targets(pool.score[a], pool.score[b])


def action_quality(episodes: list[Episode], pool: SegmentPool) -> np.ndarray:
    """How close each segment's executed actions are to the expert's: ``-mean_t ||a_t - tanh(m_t)||^2``, ``[S]``.

    ``m_t`` is the behaviour policy's recorded pre-tanh mean (the expert's
    action) of the bounded mixture policies; a data statistic, never a label.
    """
    out = np.empty(len(pool))
    for k, (e, s) in enumerate(zip(pool.episode, pool.start)):
        ep = episodes[e]
        gap = ep.actions[s:s + pool.length] - np.tanh(ep.action_mean[s:s + pool.length])
        out[k] = -np.mean(np.sum(gap**2, axis=-1))
    return out


def expert_share(episodes: list[Episode], pool: SegmentPool) -> np.ndarray:
    """The expected share of each segment's steps that the expert component chose, ``[S]``.

    ``mean_t P(expert | a_t, s_t)`` under the exact mixture density of the
    bounded behaviour policy that recorded the episode
    (:meth:`labcore.sim.policies.UniformMixtureScriptedPolicy.expert_posterior`).
    Unlike :func:`action_quality`, it does not grow or shrink with how far a
    distractor's action happens to fall from the expert's at a given phase of
    the task (with the ``mislocate`` distractor that distance changes along the
    episode); a data statistic, never a label.
    """
    from labcore.sim.policies import mixture_policy_of

    policies: dict[str, object] = {}
    per_step = []
    for e in episodes:
        if e.policy_id not in policies:  # one policy (and scripted expert) per behaviour, not per episode
            policies[e.policy_id] = mixture_policy_of(e.policy_id)
        policy = policies[e.policy_id]
        per_step.append(np.array([policy.expert_posterior(a, m, o) for a, m, o in zip(e.actions, e.action_mean, e.observations[:-1])]))
    return np.array([per_step[e][s:s + pool.length].mean() for e, s in zip(pool.episode, pool.start)])


def label_agreement(score: np.ndarray, quality: np.ndarray, rng: np.random.Generator, n: int = 4000) -> float:
    """Share of random strict pairs whose higher-scored segment also has the better action quality."""
    pool_size = len(score)
    a = rng.integers(0, pool_size, size=n)
    b = (a + rng.integers(1, pool_size, size=n)) % pool_size
    strict = (score[a] != score[b]) & (quality[a] != quality[b])
    return float(np.mean((score[a] > score[b])[strict] == (quality[a] > quality[b])[strict]))
