"""A sparse-reward gridworld, for comparing per-step reward with per-step regret.

The agent moves up, down, left or right on an ``n_rows x n_cols`` grid; with
probability ``slip`` it moves in a uniformly random direction instead (bumping
into the border leaves it in place). Acting in the goal cell pays 1 and sends it
to a uniformly random other cell, a new attempt, so reward arrives on one step
per attempt and is zero everywhere else. Shortest-path distances (scipy's graph
routines) give an independent, hand-checkable measure of decision quality: a
move is *good* when, had it not slipped, it would have brought the agent closer
to the goal.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import shortest_path

from labcore.toy.mdp import TabularMDP

MOVES = ((-1, 0), (1, 0), (0, -1), (0, 1))
ACTION_NAMES = ("up", "down", "left", "right")


@dataclass(frozen=True)
class GridWorldConfig:
    """Parameters of :func:`make_gridworld`."""

    n_rows: int = 6
    """Grid height."""
    n_cols: int = 6
    """Grid width."""
    goal: tuple[int, int] = (0, 5)
    """Goal cell (row, column)."""
    slip: float = 0.1
    """Probability that a move goes in a uniformly random direction."""
    gamma: float = 0.95
    """Discount factor."""
    goal_reward: float = 1.0
    """Reward for acting in the goal cell (the only reward there is)."""


@dataclass(frozen=True)
class GridWorld:
    """A gridworld MDP with its geometry."""

    mdp: TabularMDP
    config: GridWorldConfig
    goal_state: int
    """Index of the goal cell."""
    distance_to_goal: np.ndarray
    """Shortest number of moves to the goal, ``[S]``."""
    good_move: np.ndarray
    """1 where the intended move of ``a`` in ``s`` shortens the distance to the goal (and in the goal cell), else 0; ``[S, A]``."""

    def cell(self, state: int) -> tuple[int, int]:
        """(row, column) of a grid state."""
        return divmod(int(state), self.config.n_cols)


def make_gridworld(cfg: GridWorldConfig = GridWorldConfig()) -> GridWorld:
    if cfg.n_rows < 1 or cfg.n_cols < 1 or cfg.n_rows * cfg.n_cols < 2:
        raise ValueError(f"the grid needs at least two cells; got {cfg.n_rows} x {cfg.n_cols}.")
    if not (0 <= cfg.goal[0] < cfg.n_rows and 0 <= cfg.goal[1] < cfg.n_cols):
        raise ValueError(f"goal {cfg.goal} lies outside the {cfg.n_rows} x {cfg.n_cols} grid.")
    if not (0.0 <= cfg.slip <= 1.0):
        raise ValueError(f"slip is a probability and must lie in [0, 1]; got {cfg.slip}.")
    S, A = cfg.n_rows * cfg.n_cols, len(MOVES)
    goal = cfg.goal[0] * cfg.n_cols + cfg.goal[1]
    restart = np.ones(S)
    restart[goal] = 0.0
    restart /= restart.sum()

    def step(cell: int, move: int) -> int:
        r, c = divmod(cell, cfg.n_cols)
        dr, dc = MOVES[move]
        return min(max(r + dr, 0), cfg.n_rows - 1) * cfg.n_cols + min(max(c + dc, 0), cfg.n_cols - 1)

    P = np.zeros((S, A, S))
    for cell in range(S):
        for a in range(A):
            if cell == goal:
                P[cell, a] = restart
                continue
            P[cell, a, step(cell, a)] += 1.0 - cfg.slip
            for other in range(A):
                P[cell, a, step(cell, other)] += cfg.slip / A
    R = np.zeros((S, A))
    R[goal] = cfg.goal_reward
    mdp = TabularMDP(P=P, R=R, gamma=cfg.gamma, init=restart, action_names=ACTION_NAMES)

    adjacency = np.zeros((S, S))
    for cell in range(S):
        for a in range(A):
            if step(cell, a) != cell:
                adjacency[cell, step(cell, a)] = 1.0
    distance = shortest_path(csr_matrix(adjacency), unweighted=True, indices=goal)
    good_move = np.array([[distance[step(cell, a)] < distance[cell] for a in range(A)] for cell in range(S)], dtype=float)
    good_move[goal] = 1.0
    return GridWorld(mdp=mdp, config=cfg, goal_state=goal, distance_to_goal=distance, good_move=good_move)


def mix_policies(pi_a: np.ndarray, pi_b: np.ndarray, weight_a: float) -> np.ndarray:
    """State-wise mixture ``weight_a pi_a + (1 - weight_a) pi_b``, ``[S, A]``."""
    if not (0.0 <= weight_a <= 1.0):
        raise ValueError(f"weight_a must lie in [0, 1]; got {weight_a}.")
    return weight_a * pi_a + (1.0 - weight_a) * pi_b
