"""Regret versus sparse reward on a gridworld (notebook 01, last section).

Samples trajectories of a suboptimal behaviour policy (a mix of the MaxEnt
optimal policy and uniform random moves) and measures, for three per-step
signals (reward, negative regret under the behaviour policy, and the optimal
advantage ``alpha log pi*``), how many steps carry information and how well
segment sums rank segments by their number of good moves.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from labcore.toy.gridworld import GridWorld, mix_policies
from labcore.toy.maxent import negative_regret, soft_value_iteration
from labcore.toy.sampling import TabularTrajectories, sample_trajectories
from labcore.toy.segments import RankingReport, ranking_report, segment_sums

SIGNALS = ("reward", "negative regret", "optimal advantage")


@dataclass(frozen=True)
class RegretDensityResult:
    trajectories: TabularTrajectories
    """The sampled trajectories."""
    per_step: dict[str, np.ndarray]
    """Each signal at every sampled step, ``{signal: [N, T]}``."""
    informative_share: dict[str, float]
    """Share of steps where the signal is non-zero (above ``1e-9`` in magnitude)."""
    segment_quality: np.ndarray
    """Reference quality of each segment: its number of good moves, ``[N * T // L]``."""
    segment_scores: dict[str, np.ndarray]
    """Segment sums of each signal, ``{signal: [N * T // L]}``."""
    ranking: dict[str, RankingReport]
    """How well each signal's segment sums rank segments by quality."""


def regret_density_experiment(
    world: GridWorld,
    alpha: float,
    optimal_share: float,
    n_trajectories: int,
    horizon: int,
    segment_length: int,
    rng: np.random.Generator,
) -> RegretDensityResult:
    """Run the comparison; all randomness from ``rng``."""
    mdp = world.mdp
    optimal = soft_value_iteration(mdp, alpha)
    behaviour = mix_policies(optimal.pi, np.full_like(optimal.pi, 1.0 / mdp.n_actions), optimal_share)
    traj = sample_trajectories(mdp, behaviour, np.zeros(n_trajectories, dtype=int), horizon, rng)
    tables = {
        "reward": mdp.R,
        "negative regret": negative_regret(mdp, behaviour, alpha),
        "optimal advantage": alpha * np.log(optimal.pi),
    }
    per_step = {name: table[traj.states, traj.actions] for name, table in tables.items()}
    quality = segment_sums(world.good_move[traj.states, traj.actions], traj.valid, segment_length)
    scores = {name: segment_sums(x, traj.valid, segment_length) for name, x in per_step.items()}
    return RegretDensityResult(
        trajectories=traj,
        per_step=per_step,
        informative_share={name: float(np.mean(np.abs(x[traj.valid]) > 1e-9)) for name, x in per_step.items()},
        segment_quality=quality,
        segment_scores=scores,
        ranking={name: ranking_report(s, quality, rng) for name, s in scores.items()},
    )
