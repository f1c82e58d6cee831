"""Exact tabular MaxEnt RL and the toy preference experiments of notebook 01.

Public API: :class:`TabularMDP`, :func:`soft_value_iteration`,
:func:`soft_policy_evaluation`, :func:`negative_regret`, :func:`sequential_kl`
(and :func:`policy_deviation_gap`, which checks the identity that links them).
The submodules hold the experiments: ``mismatch`` (likelihood mismatch),
``gridworld`` and ``segments`` (regret versus sparse reward), ``scores`` and
``preferences`` (segment scores and the Bradley-Terry fitter), ``sampling``.
"""

from labcore.toy.maxent import (
    SoftOptimalSolution,
    SoftPolicyValues,
    kl_per_state,
    negative_regret,
    negative_regret_from_values,
    policy_deviation_gap,
    policy_deviation_sides,
    policy_entropy,
    random_mdp,
    random_policy,
    sequential_kl,
    soft_bellman_backup,
    soft_max,
    soft_policy_evaluation,
    soft_value_backup,
    soft_value_iteration,
)
from labcore.toy.mdp import TabularMDP

__all__ = [
    "TabularMDP",
    "SoftOptimalSolution",
    "SoftPolicyValues",
    "soft_value_iteration",
    "soft_policy_evaluation",
    "negative_regret",
    "sequential_kl",
    "policy_deviation_gap",
    "policy_deviation_sides",
    "negative_regret_from_values",
    "soft_value_backup",
    "policy_entropy",
    "kl_per_state",
    "soft_bellman_backup",
    "soft_max",
    "random_mdp",
    "random_policy",
]
