"""A finite, discounted Markov decision process with validated inputs.

Everything in ``labcore.toy`` works on this one container. It is written by hand
because the job is tiny (four arrays and their checks) and the checks are the
point: a transition row that sums to 0.98 or a stray NaN would otherwise give
plausible-looking but wrong exact values.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

#: Tolerance for "sums to one" checks on probability tables.
PROBABILITY_ATOL = 1e-9


def check_distribution_rows(x: np.ndarray, name: str, atol: float = PROBABILITY_ATOL) -> None:
    """Raise ``ValueError`` unless every last-axis row of ``x`` is a distribution."""
    if not np.all(np.isfinite(x)):
        raise ValueError(f"{name} contains NaN or infinite entries; every entry must be a finite probability.")
    if np.any(x < 0):
        raise ValueError(f"{name} has negative probabilities (min {x.min():.3g}); entries must be >= 0.")
    sums = x.sum(axis=-1)
    worst = np.max(np.abs(sums - 1.0)) if sums.size else 0.0
    if worst > atol:
        raise ValueError(
            f"{name} rows must sum to 1 over the last axis; the worst row sums to "
            f"{1.0 + (sums.flat[np.argmax(np.abs(sums - 1.0))] - 1.0):.12g}."
        )


@dataclass(frozen=True)
class TabularMDP:
    """A finite MDP ``(P, R, gamma, init)``.

    Arrays are copied, converted to float64 and made read-only, so an MDP never
    changes behind the back of a cached solution.
    """

    P: np.ndarray
    """Transition probabilities ``P[s, a, s'] = p(s' | s, a)``, shape ``[S, A, S]``."""
    R: np.ndarray
    """Expected immediate reward ``r(s, a)``, shape ``[S, A]``."""
    gamma: float
    """Discount factor, ``0 <= gamma < 1`` (values are infinite-horizon sums)."""
    init: np.ndarray
    """Start-state distribution ``rho_0``, shape ``[S]``."""
    state_names: tuple[str, ...] | None = field(default=None, compare=False)
    """Optional human-readable state names, for tables and plots."""
    action_names: tuple[str, ...] | None = field(default=None, compare=False)
    """Optional human-readable action names."""

    def __post_init__(self) -> None:
        P = np.array(self.P, dtype=np.float64)
        R = np.array(self.R, dtype=np.float64)
        init = np.array(self.init, dtype=np.float64)
        if P.ndim != 3 or P.shape[0] != P.shape[2]:
            raise ValueError(f"P must have shape [S, A, S]; got {P.shape}.")
        S, A, _ = P.shape
        if S == 0 or A == 0:
            raise ValueError(f"P must have at least one state and one action; got shape {P.shape}.")
        if R.shape != (S, A):
            raise ValueError(f"R must have shape [S, A] = {(S, A)} to match P; got {R.shape}.")
        if init.shape != (S,):
            raise ValueError(f"init must have shape [S] = {(S,)}; got {init.shape}.")
        check_distribution_rows(P, "P")
        if not np.all(np.isfinite(R)):
            raise ValueError("R contains NaN or infinite rewards; rewards must be finite.")
        check_distribution_rows(init, "init")
        gamma = float(self.gamma)
        if not np.isfinite(gamma) or not (0.0 <= gamma < 1.0):
            raise ValueError(f"gamma must satisfy 0 <= gamma < 1; got {self.gamma!r}.")
        for name, names, n in (("state_names", self.state_names, S), ("action_names", self.action_names, A)):
            if names is not None and len(names) != n:
                raise ValueError(f"{name} has {len(names)} entries but the MDP has {n}.")
        for arr in (P, R, init):
            arr.setflags(write=False)
        object.__setattr__(self, "P", P)
        object.__setattr__(self, "R", R)
        object.__setattr__(self, "init", init)
        object.__setattr__(self, "gamma", gamma)

    @property
    def n_states(self) -> int:
        return self.P.shape[0]

    @property
    def n_actions(self) -> int:
        return self.P.shape[1]

    def check_policy(self, pi: np.ndarray, name: str = "pi") -> np.ndarray:
        """Return ``pi`` as a float array after checking it is a policy ``[S, A]``."""
        pi = np.asarray(pi, dtype=np.float64)
        if pi.shape != (self.n_states, self.n_actions):
            raise ValueError(f"{name} must have shape [S, A] = {(self.n_states, self.n_actions)}; got {pi.shape}.")
        check_distribution_rows(pi, name)
        return pi

    def state_transitions(self, pi: np.ndarray) -> np.ndarray:
        """Markov chain under policy ``pi``: ``P_pi[s, s'] = sum_a pi(a|s) P[s, a, s']``, ``[S, S]``."""
        return np.einsum("sa,sat->st", pi, self.P)
