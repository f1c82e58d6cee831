"""The likelihood-mismatch MDP of notebook 01 (the structure of the PPL paper's Figure 3).

States ``s0 -> {s1, s2} -> end``. In ``s0`` the action ``toward_s1`` reaches
``s1`` with probability ``1 - slip`` (else ``s2``) and ``toward_s2`` the
reverse. In ``s1`` the ``good`` action earns 20 and the ``poor`` one 0; in
``s2`` they earn 15 and 10. Data come from an expert and a novice who choose the
first action the same way but differ in how often they play ``good`` later.

A segment is the first decision ``(s0, a0)`` together with the state ``s'`` it
led to (the PPL look-ahead); the teacher's label reflects the whole trajectory.
Everything here is exact (enumerating the 8 visible segment types) or sampled
from a seeded generator, and both feed the same fitter.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Literal

import numpy as np
from scipy.special import expit, logit

from labcore.toy.maxent import negative_regret, soft_policy_evaluation, soft_value_iteration
from labcore.toy.mdp import TabularMDP
from labcore.toy.preferences import LinearSegmentScores, fit_policy_to_preferences
from labcore.toy.sampling import sample_trajectories
from labcore.toy.scores import label_free_features, ppl_features

S0, S1, S2, END = 0, 1, 2, 3
TOWARD_S1, TOWARD_S2 = 0, 1
GOOD, POOR = 0, 1
EXPERT, NOVICE = 0, 1

LabelKind = Literal["return", "regret"]
ScoreKind = Literal["label_free", "ppl", "ppl_expected"]
METHODS = ("optimal", "pooled", "label_free", "ppl")


@dataclass(frozen=True)
class MismatchConfig:
    """Parameters of the likelihood-mismatch experiment."""

    slip: float = 0.0
    """Probability that the first action lands in the other middle state, in ``[0, 0.5)``."""
    expert_weight: float = 0.5
    """Share of trajectories produced by the expert (the rest by the novice)."""
    expert_good: float = 0.95
    """Probability that the expert plays ``good`` in ``s1`` and ``s2``."""
    novice_good: float = 0.1
    """Probability that the novice plays ``good`` in ``s1`` and ``s2``."""
    first_action_toward_s1: float = 0.5
    """Probability that either behaviour policy plays ``toward_s1`` in ``s0``."""
    reward_s1: tuple[float, float] = (20.0, 0.0)
    """Rewards of (``good``, ``poor``) in ``s1``."""
    reward_s2: tuple[float, float] = (15.0, 10.0)
    """Rewards of (``good``, ``poor``) in ``s2``."""
    alpha: float = 1.0
    """MaxEnt temperature; also the scale of both segment scores."""
    gamma: float = 0.99
    """Discount factor."""

    def __post_init__(self) -> None:
        if not (0.0 <= self.slip < 0.5):
            raise ValueError(f"slip must lie in [0, 0.5) (at 0.5 the first action has no effect); got {self.slip}.")
        for name in ("expert_weight", "expert_good", "novice_good", "first_action_toward_s1"):
            value = getattr(self, name)
            if not (0.0 <= value <= 1.0):
                raise ValueError(f"{name} is a probability and must lie in [0, 1]; got {value}.")
        if not (0.0 < self.first_action_toward_s1 < 1.0):
            raise ValueError("first_action_toward_s1 must lie strictly between 0 and 1 so both first actions are seen.")


def make_mismatch_mdp(cfg: MismatchConfig) -> TabularMDP:
    """The four-state MDP ``s0, s1, s2, end`` with two actions."""
    P = np.zeros((4, 2, 4))
    P[S0, TOWARD_S1] = [0, 1 - cfg.slip, cfg.slip, 0]
    P[S0, TOWARD_S2] = [0, cfg.slip, 1 - cfg.slip, 0]
    P[S1, :, END] = P[S2, :, END] = P[END, :, END] = 1.0
    R = np.zeros((4, 2))
    R[S1] = cfg.reward_s1
    R[S2] = cfg.reward_s2
    return TabularMDP(
        P=P, R=R, gamma=cfg.gamma, init=np.eye(4)[S0],
        state_names=("s0", "s1", "s2", "end"), action_names=("toward s1 / good", "toward s2 / poor"),
    )


def make_behaviour_policy(cfg: MismatchConfig, good_probability: float) -> np.ndarray:
    """A behaviour policy ``[S, A]`` that plays ``good`` with the given probability in ``s1``/``s2``."""
    pi = np.full((4, 2), 0.5)
    pi[S0] = [cfg.first_action_toward_s1, 1 - cfg.first_action_toward_s1]
    pi[S1] = pi[S2] = [good_probability, 1 - good_probability]
    return pi


def behaviour_policies(cfg: MismatchConfig) -> np.ndarray:
    """Expert and novice, stacked as ``[2, S, A]`` (index = policy label)."""
    return np.stack([make_behaviour_policy(cfg, cfg.expert_good), make_behaviour_policy(cfg, cfg.novice_good)])


def pooled_good_probability(cfg: MismatchConfig) -> float:
    """``p = w p_E + (1 - w) p_N``: how often ``good`` is seen in ``s1``/``s2`` when labels are dropped."""
    return cfg.expert_weight * cfg.expert_good + (1 - cfg.expert_weight) * cfg.novice_good


def pooled_policy(cfg: MismatchConfig) -> np.ndarray:
    """The single behaviour policy that explains label-free data, ``[S, A]``."""
    return make_behaviour_policy(cfg, pooled_good_probability(cfg))


@dataclass(frozen=True)
class SegmentTypes:
    """The 8 visible segment types ``(label, a0, s')`` and their probabilities."""

    label: np.ndarray
    """Behaviour policy of the segment (``EXPERT`` or ``NOVICE``), ``[8]``."""
    first_action: np.ndarray
    """``a0``, ``[8]``."""
    next_state: np.ndarray
    """``s'`` (``S1`` or ``S2``), ``[8]``."""
    prob: np.ndarray
    """Probability of the type in the data, ``[8]``."""


def segment_types(cfg: MismatchConfig) -> SegmentTypes:
    mdp = make_mismatch_mdp(cfg)
    policies = behaviour_policies(cfg)
    labels, actions, nexts, probs = [], [], [], []
    for label, share in ((EXPERT, cfg.expert_weight), (NOVICE, 1 - cfg.expert_weight)):
        for a0 in (TOWARD_S1, TOWARD_S2):
            for s1 in (S1, S2):
                labels.append(label)
                actions.append(a0)
                nexts.append(s1)
                probs.append(share * policies[label, S0, a0] * mdp.P[S0, a0, s1])
    return SegmentTypes(np.array(labels), np.array(actions), np.array(nexts), np.array(probs))


def return_preference(return_1: np.ndarray, return_2: np.ndarray) -> np.ndarray:
    """A teacher who sees outcomes: 1 if the first return is higher, 0 if lower, 0.5 on a tie."""
    return np.where(return_1 > return_2, 1.0, np.where(return_1 < return_2, 0.0, 0.5))


def segment_negative_regret(cfg: MismatchConfig) -> np.ndarray:
    """``-Reg_mu(s0, a0) = Q^mu(s0, a0) - V*(s0)`` for each behaviour policy, ``[2 labels, 2 first actions]``."""
    mdp = make_mismatch_mdp(cfg)
    return np.stack([negative_regret(mdp, pi, cfg.alpha)[S0] for pi in behaviour_policies(cfg)])


def exact_label_matrix(cfg: MismatchConfig, labels: LabelKind) -> np.ndarray:
    """``P(type i preferred to type j)`` for every pair of visible types, ``[8, 8]``.

    ``return``: the realised return decides (the later action is drawn from each
    segment's behaviour policy, unseen by the scorer). ``regret``:
    Bradley-Terry on the segments' negative regrets, ``sigmoid(A_i - A_j)``.
    """
    types = segment_types(cfg)
    if labels == "regret":
        A = segment_negative_regret(cfg)[types.label, types.first_action]
        return expit(A[:, None] - A[None, :])
    if labels != "return":
        raise ValueError(f"labels must be 'return' or 'regret'; got {labels!r}.")
    mdp = make_mismatch_mdp(cfg)
    policies = behaviour_policies(cfg)
    # outcome distribution of each type: returns gamma * r(s', a') for a' in (good, poor)
    returns = cfg.gamma * mdp.R[types.next_state]  # [8, 2]
    p_later = policies[types.label, types.next_state]  # [8, 2]
    joint = p_later[:, None, :, None] * p_later[None, :, None, :]  # [8, 8, 2, 2]
    prefs = return_preference(returns[:, None, :, None], returns[None, :, None, :])
    return np.sum(joint * prefs, axis=(2, 3))


def _segment_features(cfg: MismatchConfig, score: ScoreKind, label: int, a0: int, s1: int) -> tuple[np.ndarray, float]:
    states, actions = np.array([S0, s1]), np.array([a0])
    if score == "label_free":
        return label_free_features(4, 2, states, actions, cfg.alpha)
    if score == "ppl":
        return ppl_features(states, actions, behaviour_policies(cfg)[label], cfg.alpha, cfg.gamma, horizon=1)
    if score == "ppl_expected":
        # The same score with the look-ahead KL averaged over s' ~ P(.|s0, a0)
        # (needs the dynamics; a diagnostic, not a practical method).
        mdp = make_mismatch_mdp(cfg)
        phi, const = np.zeros((4, 2)), 0.0
        for s_next in (S1, S2):
            f, c = ppl_features(np.array([S0, s_next]), actions, behaviour_policies(cfg)[label], cfg.alpha, cfg.gamma, 1)
            weight = mdp.P[S0, a0, s_next]
            phi[S0, a0] = f[S0, a0]
            phi[s_next] += weight * f[s_next]
            const += weight * c
        return phi, const
    raise ValueError(f"score must be 'label_free', 'ppl' or 'ppl_expected'; got {score!r}.")


def _pairs_from_types(cfg, score, label_1, a0_1, s1_1, label_2, a0_2, s1_2, y, w) -> LinearSegmentScores:
    cache: dict[tuple[int, int, int], tuple[np.ndarray, float]] = {}

    def features(label, a0, s1):
        key = (int(label), int(a0), int(s1))
        if key not in cache:
            cache[key] = _segment_features(cfg, score, *key)
        return cache[key]

    f1 = [features(*k) for k in zip(label_1, a0_1, s1_1)]
    f2 = [features(*k) for k in zip(label_2, a0_2, s1_2)]
    return LinearSegmentScores(
        phi_1=np.stack([f[0] for f in f1]), const_1=np.array([f[1] for f in f1]),
        phi_2=np.stack([f[0] for f in f2]), const_2=np.array([f[1] for f in f2]),
        label=np.asarray(y, dtype=np.float64), weight=np.asarray(w, dtype=np.float64),
    )


def exact_pairs(cfg: MismatchConfig, score: ScoreKind, labels: LabelKind) -> LinearSegmentScores:
    """The infinite-data preference dataset: all 64 ordered type pairs, weighted by probability."""
    types = segment_types(cfg)
    i, j = np.meshgrid(np.arange(8), np.arange(8), indexing="ij")
    i, j = i.ravel(), j.ravel()
    Y = exact_label_matrix(cfg, labels)
    return _pairs_from_types(
        cfg, score,
        types.label[i], types.first_action[i], types.next_state[i],
        types.label[j], types.first_action[j], types.next_state[j],
        Y[i, j], types.prob[i] * types.prob[j],
    )


@dataclass(frozen=True)
class SampledPreferences:
    """A finite preference dataset of ``N`` pairs of trajectories ``s0 -> s' -> end``."""

    policy_id: np.ndarray
    """Policy label of each side, ``[N, 2]``."""
    first_action: np.ndarray
    """``a0`` of each side, ``[N, 2]``."""
    next_state: np.ndarray
    """``s'`` of each side, ``[N, 2]``."""
    later_action: np.ndarray
    """The action in ``s'`` (seen by the teacher, not scored), ``[N, 2]``."""
    discounted_return: np.ndarray
    """``sum_t gamma^t r_t`` of each side, ``[N, 2]``."""
    label: np.ndarray
    """1 if the first side is preferred, 0 if the second, 0.5 for a tie, ``[N]``."""


def sample_preferences(cfg: MismatchConfig, n_pairs: int, labels: LabelKind, rng: np.random.Generator) -> SampledPreferences:
    """Draw ``n_pairs`` pairs of labelled trajectories; all randomness from ``rng``."""
    if n_pairs < 1:
        raise ValueError(f"n_pairs must be at least 1; got {n_pairs}.")
    mdp = make_mismatch_mdp(cfg)
    policy_ids = np.where(rng.random(2 * n_pairs) < cfg.expert_weight, EXPERT, NOVICE)
    traj = sample_trajectories(mdp, behaviour_policies(cfg), policy_ids, horizon=2, rng=rng)
    returns = traj.rewards[:, 0] + cfg.gamma * traj.rewards[:, 1]
    as_pairs = lambda x: x.reshape(n_pairs, 2)  # noqa: E731
    if labels == "return":
        y = return_preference(returns[0::2], returns[1::2])
    elif labels == "regret":
        A = segment_negative_regret(cfg)[policy_ids, traj.actions[:, 0]]
        y = (rng.random(n_pairs) < expit(A[0::2] - A[1::2])).astype(np.float64)
    else:
        raise ValueError(f"labels must be 'return' or 'regret'; got {labels!r}.")
    return SampledPreferences(
        policy_id=as_pairs(policy_ids), first_action=as_pairs(traj.actions[:, 0]),
        next_state=as_pairs(traj.states[:, 1]), later_action=as_pairs(traj.actions[:, 1]),
        discounted_return=as_pairs(returns), label=y,
    )


def sampled_pairs(cfg: MismatchConfig, data: SampledPreferences, score: ScoreKind) -> LinearSegmentScores:
    """Turn a sampled dataset into the fitter's linear form (each pair weighted equally)."""
    return _pairs_from_types(
        cfg, score,
        data.policy_id[:, 0], data.first_action[:, 0], data.next_state[:, 0],
        data.policy_id[:, 1], data.first_action[:, 1], data.next_state[:, 1],
        data.label, np.ones(len(data.label)),
    )


def first_action_margin(log_pi: np.ndarray) -> float:
    """``log pi(toward_s1 | s0) - log pi(toward_s2 | s0)``: positive means the policy prefers ``s1``."""
    return float(log_pi[S0, TOWARD_S1] - log_pi[S0, TOWARD_S2])


def optimal_margin(cfg: MismatchConfig) -> float:
    """``(Q*(s0, toward_s1) - Q*(s0, toward_s2)) / alpha``, the margin of the true MaxEnt optimal policy."""
    solution = soft_value_iteration(make_mismatch_mdp(cfg), cfg.alpha)
    return float(np.log(solution.pi[S0, TOWARD_S1]) - np.log(solution.pi[S0, TOWARD_S2]))


def pooled_margin(cfg: MismatchConfig) -> float:
    """First-action margin of the soft-greedy policy of the pooled model.

    Dropping the labels, the data look as if one policy (``pooled_policy``)
    acted and the outcomes in ``s1``/``s2`` were noise of the world; its soft
    action values ``Q^pooled(s0, .)`` rank the first actions.
    """
    Q = soft_policy_evaluation(make_mismatch_mdp(cfg), pooled_policy(cfg), cfg.alpha).Q
    return float((Q[S0, TOWARD_S1] - Q[S0, TOWARD_S2]) / cfg.alpha)


def fitted_margin(pairs: LinearSegmentScores) -> float:
    """First-action margin of the policy fitted to ``pairs``."""
    return first_action_margin(fit_policy_to_preferences(pairs).log_pi)


def method_margins(cfg: MismatchConfig, labels: LabelKind, methods: tuple[str, ...] = METHODS) -> dict[str, float]:
    """First-action margin of each method with infinite data (positive = picks ``toward_s1``).

    Methods: ``optimal`` (the truth), ``pooled`` (label-free model of the world),
    ``label_free`` and ``ppl`` (policies fitted to the preferences), and the
    diagnostic ``ppl_expected``.
    """
    out = {}
    for method in methods:
        if method == "optimal":
            out[method] = optimal_margin(cfg)
        elif method == "pooled":
            out[method] = pooled_margin(cfg)
        elif method in ("label_free", "ppl", "ppl_expected"):
            out[method] = fitted_margin(exact_pairs(cfg, method, labels))
        else:
            raise ValueError(f"unknown method {method!r}; choose from {METHODS + ('ppl_expected',)}.")
    return out


def sampled_accuracy(
    cfg: MismatchConfig,
    n_pairs: list[int],
    n_datasets: int,
    labels: LabelKind,
    seed: int,
    scores: tuple[ScoreKind, ...] = ("label_free", "ppl"),
    progress: bool = True,
) -> dict[str, np.ndarray]:
    """Share of finite datasets on which each fitted score picks the optimal first action.

    For every size in ``n_pairs`` it draws ``n_datasets`` independent datasets
    (generators spawned from ``seed``) and fits each score; returns
    ``{score: [len(n_pairs)]}``.
    """
    from labcore.core.progress import tqdm

    truth = np.sign(optimal_margin(cfg))
    children = np.random.SeedSequence(seed).spawn(len(n_pairs) * n_datasets)
    correct = {score: np.zeros(len(n_pairs)) for score in scores}
    jobs = [(i, k) for i in range(len(n_pairs)) for k in range(n_datasets)]
    for i, k in tqdm(jobs, desc=f"finite datasets ({labels} labels)", disable=not progress):
        data = sample_preferences(cfg, n_pairs[i], labels, np.random.default_rng(children[i * n_datasets + k]))
        for score in scores:
            correct[score][i] += np.sign(fitted_margin(sampled_pairs(cfg, data, score))) == truth
    return {score: c / n_datasets for score, c in correct.items()}


def label_free_margin_closed_form(cfg: MismatchConfig) -> float:
    """The label-free fit in closed form, for return labels.

    The score sees only ``a0``, so Bradley-Terry gives
    ``alpha * margin = logit P(toward_s1 segment beats toward_s2 segment)`` and
    ``P = 1/2 + (1 - 2 slip)(q - 1/2)``, with ``q = P(X1 > X2) + P(X1 = X2)/2``
    for returns ``X1`` from ``s1`` and ``X2`` from ``s2`` under the pooled policy.
    """
    p = pooled_good_probability(cfg)
    r1, r2 = np.array(cfg.reward_s1), np.array(cfg.reward_s2)
    dist1, dist2 = np.array([p, 1 - p]), np.array([p, 1 - p])
    q = float(np.sum(dist1[:, None] * dist2[None, :] * return_preference(r1[:, None], r2[None, :])))
    return float(logit(0.5 + (1 - 2 * cfg.slip) * (q - 0.5)) / cfg.alpha)


def boundary_weight(cfg: MismatchConfig, pooled_good_threshold: float) -> float:
    """Expert weight at which the pooled good-action rate ``p`` equals a threshold."""
    return (pooled_good_threshold - cfg.novice_good) / (cfg.expert_good - cfg.novice_good)


def pooled_threshold(cfg: MismatchConfig) -> float:
    """``p`` at which the pooled model values ``s1`` and ``s2`` equally: ``p r1g + (1-p) r1p = p r2g + (1-p) r2p``."""
    (g1, p1), (g2, p2) = cfg.reward_s1, cfg.reward_s2
    return (p2 - p1) / ((g1 - p1) - (g2 - p2))


def phase_diagram(
    base: MismatchConfig,
    expert_weights: np.ndarray,
    slips: np.ndarray,
    labels: LabelKind,
    methods: tuple[str, ...] = METHODS,
    progress: bool = True,
) -> dict[str, np.ndarray]:
    """Margins of each method on a grid, ``{method: [len(slips), len(expert_weights)]}``."""
    from labcore.core.progress import tqdm

    out = {m: np.zeros((len(slips), len(expert_weights))) for m in methods}
    cells = [(i, j) for i in range(len(slips)) for j in range(len(expert_weights))]
    for i, j in tqdm(cells, desc=f"phase diagram ({labels} labels)", disable=not progress):
        cfg = replace(base, slip=float(slips[i]), expert_weight=float(expert_weights[j]))
        for m, value in method_margins(cfg, labels, methods).items():
            out[m][i, j] = value
    return out
