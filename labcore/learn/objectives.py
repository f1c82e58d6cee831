"""Preference objectives as pure functions on tensors (notebooks 03 and 04).

Every loss returns one value per pair, ``[B]``, without reduction, is
differentiable, and stays finite for log-probabilities as low as ``-1e4``
(``logsigmoid`` and ``softplus`` instead of ``log(sigmoid(.))``). Symbols:
``logp`` is the learned policy's log-probability, ``ref`` the frozen reference
policy's, ``_w`` the preferred (winning) and ``_l`` the dispreferred (losing)
side of a pair. Trajectory log-probabilities ``[B]`` are already reduced over
steps (see :func:`labcore.sim.models.reduce_steps`); per-step ones are ``[B, T]``.

These objectives know nothing of environments or datasets.
"""

from __future__ import annotations

from typing import Literal

import torch
import torch.nn.functional as F


def dpo_loss(logp_w: torch.Tensor, logp_l: torch.Tensor, ref_w: torch.Tensor, ref_l: torch.Tensor, beta: float) -> torch.Tensor:
    """DPO: ``-log sigmoid(beta [(logp_w - ref_w) - (logp_l - ref_l)])``; all inputs ``[B]``."""
    return -F.logsigmoid(beta * ((logp_w - ref_w) - (logp_l - ref_l)))


def dpop_loss(
    logp_w: torch.Tensor, logp_l: torch.Tensor, ref_w: torch.Tensor, ref_l: torch.Tensor, beta: float, lam: float,
    placement: Literal["inside", "outside"],
) -> torch.Tensor:
    """DPO-Positive: penalise the preferred side's log-probability falling below the reference's.

    ``inside`` (Pal et al. 2024): ``-log sigmoid(beta [(logp_w - ref_w) - (logp_l - ref_l) - lam max(0, ref_w - logp_w)])``.
    ``outside`` (the course report): ``dpo_loss + lam max(0, ref_w - logp_w)``, unscaled by beta.
    With small beta the outside penalty is far stronger: outside lam 0.5 at beta 0.01
    acts like inside lam of about 50 near the start of training.
    """
    shortfall = F.relu(ref_w - logp_w)
    if placement == "inside":
        return -F.logsigmoid(beta * ((logp_w - ref_w) - (logp_l - ref_l) - lam * shortfall))
    if placement == "outside":
        return dpo_loss(logp_w, logp_l, ref_w, ref_l, beta) + lam * shortfall
    raise ValueError(f"placement must be 'inside' or 'outside'; got {placement!r}.")


def _masked_sum(x: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
    return (x if mask is None else x * mask).sum(-1)


def _mean_nll(logp_steps: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
    """The BC term of CPL+BC and PPL+BC: mean negative log-likelihood over (unmasked) steps, ``[B, T]`` -> ``[B]``."""
    steps = logp_steps.shape[-1] if mask is None else mask.sum(-1).clamp_min(1)
    return -_masked_sum(logp_steps, mask) / steps


def cpl_loss(
    logp_w_steps: torch.Tensor, logp_l_steps: torch.Tensor, alpha: float, contrastive_bias: float = 0.5,
    mask_w: torch.Tensor | None = None, mask_l: torch.Tensor | None = None,
) -> torch.Tensor:
    """CPL (Hejna et al. 2023): score ``S = alpha sum_t logp_t``; loss ``softplus(-(S_w - bias S_l))``.

    ``logp_*_steps: [B, T]``. ``contrastive_bias`` in (0, 1] is CPL's conservative bias (1: plain contrastive).
    """
    S_w = alpha * _masked_sum(logp_w_steps, mask_w)
    S_l = alpha * _masked_sum(logp_l_steps, mask_l)
    return F.softplus(-(S_w - contrastive_bias * S_l))


BCSides = Literal["both", "preferred"]


def bc_term(logp_w_steps: torch.Tensor, logp_l_steps: torch.Tensor, sides: BCSides = "both",
            mask_w: torch.Tensor | None = None, mask_l: torch.Tensor | None = None) -> torch.Tensor:
    """The BC term of CPL+BC and PPL+BC, the one definition every trainer uses; ``[B, T]`` x 2 -> ``[B]``.

    ``both`` (the released CPL+BC, ``bc_data: all``): ``-(mean_t logp_w + mean_t logp_l) / 2``, the mean negative
    log-likelihood over every step of both segments; ``preferred``: ``-mean_t logp_w`` (the earlier return-label
    protocol of :mod:`labcore.learn.pair_training`). The order of the two segments does not matter for ``both``.
    """
    if sides == "both":
        if mask_w is None and mask_l is None:  # the arithmetic the committed CPL+BC cells were trained with
            return -0.5 * (logp_w_steps.mean(-1) + logp_l_steps.mean(-1))
        return 0.5 * (_mean_nll(logp_w_steps, mask_w) + _mean_nll(logp_l_steps, mask_l))
    if sides == "preferred":
        return _mean_nll(logp_w_steps, mask_w)
    raise ValueError(f"sides must be 'both' or 'preferred'; got {sides!r}.")


def cpl_bc_loss(
    logp_w_steps: torch.Tensor, logp_l_steps: torch.Tensor, alpha: float, bc_weight: float,
    mask_w: torch.Tensor | None = None, mask_l: torch.Tensor | None = None, sides: BCSides = "both",
) -> torch.Tensor:
    """CPL+BC: the contrastive term with ``contrastive_bias = 1`` plus ``bc_weight`` times :func:`bc_term` (both segments, as released)."""
    return cpl_loss(logp_w_steps, logp_l_steps, alpha, 1.0, mask_w, mask_l) + bc_weight * bc_term(logp_w_steps, logp_l_steps, sides, mask_w, mask_l)


def biased_preference_loss(score_a: torch.Tensor, score_b: torch.Tensor, y: torch.Tensor, bias: float = 1.0) -> torch.Tensor:
    """Preference loss with soft targets and CPL's conservative bias, ``[B]``:

    ``y softplus(-(S_a - bias S_b)) + (1 - y) softplus(-(S_b - bias S_a))``,

    where ``y = P(a preferred)`` (1, 0, or 0.5 for a tie) and ``bias`` in (0, 1]
    (1: the plain Bradley-Terry ``-log sigmoid``). With ``y = 1`` it is
    :func:`cpl_loss`'s ``softplus(-(S_w - bias S_l))``; it is the official CPL
    code's ``biased_bce_with_logits`` with the label read the other way round.
    """
    if not (0 < bias <= 1):
        raise ValueError(f"the conservative bias must lie in (0, 1]; got {bias}.")
    return y * F.softplus(-(score_a - bias * score_b)) + (1 - y) * F.softplus(-(score_b - bias * score_a))


def segment_nll(logp_a_steps: torch.Tensor, logp_b_steps: torch.Tensor) -> torch.Tensor:
    """:func:`bc_term` over both segments (the released CPL+BC's ``bc_data: all``), ``[B, T]`` x 2 -> ``[B]``."""
    return bc_term(logp_a_steps, logp_b_steps, "both")


def lookahead_kl(kl_steps: torch.Tensor, gamma: float, horizon: int) -> torch.Tensor:
    """``D_t = sum_{k=1..horizon, t+k<T} gamma^k kl_{t+k}``: ``kl_steps [B, T]`` -> ``[B, T]``."""
    if horizon < 0:
        raise ValueError(f"horizon must be >= 0; got {horizon}.")
    T = kl_steps.shape[-1]
    t = torch.arange(T, device=kl_steps.device)
    k = t[None, :] - t[:, None]  # k[t, u] = u - t
    weights = torch.where((k >= 1) & (k <= horizon), torch.as_tensor(gamma, dtype=kl_steps.dtype) ** k.clamp_min(0), torch.zeros((), dtype=kl_steps.dtype))
    return kl_steps @ weights.T


def ppl_score(logp_steps: torch.Tensor, kl_steps: torch.Tensor, alpha: float, gamma: float, horizon: int, mask: torch.Tensor | None = None) -> torch.Tensor:
    """``S = sum_t gamma^t alpha (logp_t - sum_{k=1..horizon, t+k<T} gamma^k kl_{t+k})``; ``[B, T]`` -> ``[B]``."""
    if logp_steps.shape != kl_steps.shape:
        raise ValueError(f"logp_steps {tuple(logp_steps.shape)} and kl_steps {tuple(kl_steps.shape)} must match.")
    T = logp_steps.shape[-1]
    discount = torch.as_tensor(gamma, dtype=logp_steps.dtype) ** torch.arange(T, dtype=logp_steps.dtype, device=logp_steps.device)
    if mask is not None:
        kl_steps = kl_steps * mask
    return _masked_sum(discount * alpha * (logp_steps - lookahead_kl(kl_steps, gamma, horizon)), mask)


def ppl_deterministic_score(logp_steps: torch.Tensor, alpha: float, gamma: float, horizon: int, mask: torch.Tensor | None = None) -> torch.Tensor:
    """PPL-deterministic's score: :func:`ppl_score` with each step's KL estimate ``-log pi(a_t|s_t)`` (a Dirac label
    at the recorded action, whose constant log-density drops out of every comparison); ``[B, T]`` -> ``[B]``."""
    return ppl_score(logp_steps, -logp_steps, alpha, gamma, horizon, mask)


def ppl_pair_loss(
    logp_a_steps: torch.Tensor, logp_b_steps: torch.Tensor, kl_a_steps: torch.Tensor, kl_b_steps: torch.Tensor, y: torch.Tensor,
    alpha: float, gamma: float, horizon: int, bias: float,
) -> torch.Tensor:
    """PPL on a pair with a soft target (notebook 04): :func:`biased_preference_loss` of the two :func:`ppl_score` s; ``[B, T]`` x 4, ``y [B]`` -> ``[B]``."""
    return biased_preference_loss(ppl_score(logp_a_steps, kl_a_steps, alpha, gamma, horizon),
                                  ppl_score(logp_b_steps, kl_b_steps, alpha, gamma, horizon), y, bias)


def ppl_loss(
    logp_w_steps: torch.Tensor, logp_l_steps: torch.Tensor, kl_w_steps: torch.Tensor, kl_l_steps: torch.Tensor,
    alpha: float, gamma: float, horizon: int, contrastive_bias: float = 1.0,
    mask_w: torch.Tensor | None = None, mask_l: torch.Tensor | None = None,
) -> torch.Tensor:
    """PPL: ``-log sigmoid(S_w - S_l)`` with :func:`ppl_score`; with a conservative bias, ``softplus(-(S_w - bias S_l))``.

    ``kl_*_steps[b, t]`` is ``KL(mu_sigma(.|s_t) || pi(.|s_t))``, the KL of the
    segment's behaviour policy (its policy label) from the learned policy at
    step ``t``: closed form for Gaussians (:func:`gaussian_kl`), or the
    one-sample estimate (:func:`kl_one_sample`). ``contrastive_bias = 1`` (the default) is the
    plain Bradley-Terry form (``softplus(-x) = -log sigmoid(x)``); below 1 it is
    CPL's conservative bias, which stops the optimiser from widening the margin
    by making both segments unlikely (notebook 04 shows both).
    """
    S_w = ppl_score(logp_w_steps, kl_w_steps, alpha, gamma, horizon, mask_w)
    S_l = ppl_score(logp_l_steps, kl_l_steps, alpha, gamma, horizon, mask_l)
    return F.softplus(-(S_w - contrastive_bias * S_l))


def ppl_bc_loss(
    logp_w_steps: torch.Tensor, logp_l_steps: torch.Tensor, kl_w_steps: torch.Tensor, kl_l_steps: torch.Tensor,
    alpha: float, gamma: float, horizon: int, bc_weight: float,
    mask_w: torch.Tensor | None = None, mask_l: torch.Tensor | None = None, sides: BCSides = "both",
) -> torch.Tensor:
    """PPL+BC, the counterpart of CPL+BC: :func:`ppl_loss` with ``contrastive_bias = 1`` plus ``bc_weight`` times :func:`bc_term`."""
    return (ppl_loss(logp_w_steps, logp_l_steps, kl_w_steps, kl_l_steps, alpha, gamma, horizon, 1.0, mask_w, mask_l)
            + bc_weight * bc_term(logp_w_steps, logp_l_steps, sides, mask_w, mask_l))


def gaussian_kl(mu_p: torch.Tensor, std_p: torch.Tensor, mu_q: torch.Tensor, std_q: torch.Tensor) -> torch.Tensor:
    """``KL(N(mu_p, std_p^2) || N(mu_q, std_q^2))`` for diagonal Gaussians, summed over the last axis.

    ``sum_i [log(s_q/s_p) + (s_p^2 + (m_p - m_q)^2) / (2 s_q^2) - 1/2]``.
    """
    return (torch.log(std_q / std_p) + (std_p.pow(2) + (mu_p - mu_q).pow(2)) / (2 * std_q.pow(2)) - 0.5).sum(-1)


def kl_one_sample(logp_behaviour: torch.Tensor, logp_policy: torch.Tensor) -> torch.Tensor:
    """One-sample estimate ``log mu(a) - log pi(a)`` at the recorded action ``a ~ mu`` (unbiased for ``KL(mu || pi)``).

    Unbiased for the *value*, but not a training signal for PPL: its pi-dependent part ``-log pi(a)`` is the same
    whatever the label ``mu``, which only adds ``log mu(a)``, a constant of the parameters (notebook 04). Use
    :func:`label_kl` for a KL whose gradient depends on the label.
    """
    return logp_behaviour - logp_policy


def label_kl(cross_entropy: torch.Tensor, neg_entropy: torch.Tensor) -> torch.Tensor:
    """``KL(mu || pi) = E_mu[log mu] - E_mu[log pi]``, split into its two parts; ``[...]`` x 2 -> ``[...]``.

    ``cross_entropy``: the part that depends on ``pi`` (``-E_mu[g(phi(a))]`` of
    :meth:`labcore.sim.models.GaussianMLPPolicy.label_cross_entropy`, where ``log pi(a) = g(phi(a)) + j(a)``);
    ``neg_entropy``: the label's constant ``E_mu[log mu(a) - j(a)]`` (:mod:`labcore.data.behaviour_labels`). The first carries
    the label into the gradient; the second does not depend on the parameters at all.
    """
    return cross_entropy + neg_entropy


CPL_ALPHA = 0.1
"""The temperature alpha of CPL's released configs; every CPL- and PPL-family default uses it (offline and online),
so that the methods differ in their scores, never in their temperature."""

KL_ESTIMATORS: tuple[str, ...] = ("exact", "one_sample", "offset_only", "deterministic")
"""How PPL's per-step ``KL(mu_sigma || pi)`` is computed (:func:`ppl_kl_steps`), from the label-carrying one to none."""


def ppl_kl_steps(estimator: str, logp_steps: torch.Tensor, log_mu_steps: torch.Tensor | None = None,
                 cross_entropy_steps: torch.Tensor | None = None, neg_entropy_steps: torch.Tensor | None = None) -> torch.Tensor:
    """PPL's per-step KL term under one of ``KL_ESTIMATORS``; every input ``[B, T]``, output ``[B, T]``.

    =================  ===============================================  =====================================
    estimator          ``kl_u``                                          what of the label reaches the loss
    =================  ===============================================  =====================================
    ``exact``          ``CE_u(pi) + NegH_u`` (:func:`label_kl`)          gradient and constant
    ``one_sample``     ``log mu(a_u) - log pi(a_u)``                     a constant only
    ``offset_only``    ``-log pi(a_u) + NegH_u``                         the exact KL's constant only
    ``deterministic``  ``-log pi(a_u)``                                  nothing (PPL-deterministic)
    =================  ===============================================  =====================================

    ``exact`` and ``offset_only`` differ in exactly one term, the label-carrying cross-entropy against the
    recorded action's ``-log pi(a_u)``; ``offset_only`` and ``deterministic`` in the label's constant alone.
    """
    if estimator == "deterministic":
        return -logp_steps
    if estimator == "one_sample":
        if log_mu_steps is None:
            raise ValueError("the one-sample KL needs the behaviour policies' log-densities of the recorded actions.")
        return kl_one_sample(log_mu_steps, logp_steps)
    if estimator in ("exact", "offset_only"):
        if neg_entropy_steps is None or (estimator == "exact" and cross_entropy_steps is None):
            raise ValueError(f"the {estimator!r} KL needs the labels' moments and negative entropies (labcore.data.behaviour_labels.with_labels).")
        return label_kl(cross_entropy_steps, neg_entropy_steps) if estimator == "exact" else -logp_steps + neg_entropy_steps
    raise ValueError(f"unknown KL estimator {estimator!r}; choose from {', '.join(KL_ESTIMATORS)}.")


def ppl_deterministic_kl(actions: torch.Tensor, mu_pi: torch.Tensor, std_pi: torch.Tensor, assumed_std: float) -> torch.Tensor:
    """The PPL-deterministic ablation's KL term, ``[..., act_dim]`` -> ``[...]``.

    It assumes, for every segment alike, that the behaviour policy was a Gaussian
    centred on the recorded action with one fixed, assumed std
    (``N(a_t, assumed_std^2)``): no policy label, only the actions themselves.
    The KL to the learned policy then is :func:`gaussian_kl` with that assumption.
    """
    return gaussian_kl(actions, torch.full_like(actions, assumed_std), mu_pi, std_pi)


def bradley_terry_loss(return_w: torch.Tensor, return_l: torch.Tensor) -> torch.Tensor:
    """Reward-model loss ``-log sigmoid(R_w - R_l)``; ``[B]`` -> ``[B]``."""
    return -F.logsigmoid(return_w - return_l)


def rwr_weights(rewards: torch.Tensor, beta: float) -> torch.Tensor:
    """Reward-weighted regression weights ``w_i = exp(r_i / beta) / sum_j exp(r_j / beta)``; ``[N]`` -> ``[N]``."""
    if beta <= 0:
        raise ValueError(f"beta must be > 0; got {beta}.")
    return torch.softmax(rewards / beta, dim=-1)


def generalized_advantages(rewards: torch.Tensor, values: torch.Tensor, dones: torch.Tensor, gamma: float = 0.99, gae_lambda: float = 0.95) -> tuple[torch.Tensor, torch.Tensor]:
    """GAE(gamma, lambda): ``rewards, dones [T]``, ``values [T+1]`` -> ``(advantages [T], returns [T])``.

    ``delta_t = r_t + gamma (1 - d_t) V_{t+1} - V_t``; ``A_t = delta_t + gamma gae_lambda (1 - d_t) A_{t+1}``.
    """
    if values.shape[-1] != rewards.shape[-1] + 1:
        raise ValueError("values needs one more entry than rewards (the bootstrap value).")
    not_done = 1.0 - dones.to(rewards.dtype)
    deltas = rewards + gamma * not_done * values[..., 1:] - values[..., :-1]
    advantages = torch.zeros_like(rewards)
    running = torch.zeros_like(rewards[..., 0])
    for t in range(rewards.shape[-1] - 1, -1, -1):
        running = deltas[..., t] + gamma * gae_lambda * not_done[..., t] * running
        advantages[..., t] = running
    return advantages, advantages + values[..., :-1]


def ppo_clipped_loss(logp_new: torch.Tensor, logp_old: torch.Tensor, advantages: torch.Tensor, clip: float = 0.2) -> torch.Tensor:
    """PPO's clipped surrogate as a loss: ``-min(rho A, clip(rho, 1-eps, 1+eps) A)``, ``rho = exp(logp_new - logp_old)``; ``[N]``."""
    ratio = torch.exp(logp_new - logp_old)
    return -torch.minimum(ratio * advantages, torch.clamp(ratio, 1 - clip, 1 + clip) * advantages)
