"""Offline preference fine-tuning on a segment pool, the way the CPL code trains (notebook 04).

Where :mod:`labcore.learn.pair_training` trains on fixed, oriented episode pairs by
epochs (the source report's DPO), this loop follows the official CPL code:
updates counted in steps, batches of segment pairs from the dense or sparse
feedback of :mod:`labcore.data.segment_data` with soft targets (ties 0.5), Adam
with a linear warm-up, and periodic evaluation of the deterministic policy
(a success curve, not one final number). Every method scores both segments of
a pair and goes through :func:`labcore.learn.objectives.biased_preference_loss`:

=====================  ==================================================================  =============  ====  ==========
method                 segment score ``S(sigma)``                                          KL estimator   bias  BC term
=====================  ==================================================================  =============  ====  ==========
``cpl``                ``alpha sum_t log pi(a_t|s_t)``                                     --             0.5   --
``cpl_bc``             the same                                                            --             1     both sides
``ppl``                ``sum_t gamma^t alpha [log pi(a_t|s_t) - sum_k gamma^k KL_{t+k}]``  exact          0.5   --
``ppl_bc``             the same                                                            exact          1     both sides
``ppl_offset_only``    PPL's score, the label's constant without its gradient              offset_only    0.5   --
``ppl_one_sample``     PPL's score, ``KL = log mu(a) - log pi(a)`` at the action           one_sample     0.5   --
``ppl_deterministic``  PPL's score, the label a Dirac at each action                       deterministic  0.5   --
``dpo``                ``beta (mean_t log pi - mean_t log pi_ref)``                        --             1     --
=====================  ==================================================================  =============  ====  ==========

Log-probabilities are the exact densities of the **executed** actions under
a bounded policy (:class:`labcore.sim.models.BoundedGaussianMLPPolicy`: truncated
to the action box, or squashed by ``tanh``), the same convention as the
behaviour policies' labels. PPL's KL of the behaviour policy ``mu_sigma`` from
``pi`` at a step is computed by :func:`labcore.learn.objectives.ppl_kl_steps`: ``exact``
is the KL between the two distributions, from the label's moments
(:mod:`labcore.data.behaviour_labels`), so its gradient depends on the label; the
other three are the ablations that remove the label's gradient
(``offset_only``), keep only a one-sample constant (``one_sample``, the
earlier estimate, whose label never reached the gradient), or drop the label
altogether (``deterministic``). The BC term is :func:`labcore.learn.objectives.bc_term`
over both segments, the one definition :func:`labcore.learn.objectives.cpl_bc_loss`
and :func:`labcore.learn.objectives.ppl_bc_loss` use too. The policy's log std stays
as BC left it.
"""

from __future__ import annotations

import copy
import functools
import math
from dataclasses import asdict, dataclass
from typing import Callable

import numpy as np
import torch

from labcore.core.allocator import keep_freed_memory
from labcore.data.segment_data import SegmentPool, dense_batch, sparse_comparisons
from labcore.learn import objectives as obj
from labcore.learn.pair_training import EpisodeTensors, TrainingResult, gather_windows
from labcore.sim.models import GaussianMLPPolicy

SEGMENT_METHODS: tuple[str, ...] = ("cpl", "cpl_bc", "ppl", "ppl_bc", "ppl_offset_only", "ppl_one_sample", "ppl_deterministic", "dpo")
KL_OF_METHOD: dict[str, str] = {"ppl": "exact", "ppl_bc": "exact", "ppl_offset_only": "offset_only", "ppl_one_sample": "one_sample",
                                "ppl_deterministic": "deterministic"}
"""The KL estimator (:data:`labcore.learn.objectives.KL_ESTIMATORS`) of each PPL-family method."""
FEEDBACK: tuple[str, ...] = ("dense", "sparse")


@dataclass(frozen=True)
class SegmentTrainingConfig:
    """Settings of :func:`train_on_segments` (defaults: CPL as released, shortened)."""

    method: str = "cpl"
    """One of ``SEGMENT_METHODS``."""
    alpha: float = obj.CPL_ALPHA
    """CPL / PPL temperature."""
    contrastive_bias: float = 0.5
    """The conservative bias in (0, 1] of :func:`labcore.learn.objectives.biased_preference_loss` (1: plain Bradley-Terry)."""
    bc_weight: float = 0.0
    """Weight of the BC term over both segments (CPL+BC, PPL+BC: 1)."""
    gamma: float = 0.99
    """PPL discount."""
    horizon: int = 1
    """PPL look-ahead ``L`` inside the segment."""
    beta: float = 0.01
    """DPO temperature."""
    feedback: str = "dense"
    """``dense`` (re-pair every batch) or ``sparse`` (fixed comparisons)."""
    comparisons: int = 10_000
    """Number of fixed comparisons in the sparse setting."""
    steps: int = 2000
    """Gradient updates."""
    batch_size: int = 96
    """Pairs per update (the CPL code: 96)."""
    lr: float = 1e-4
    """Adam learning rate after warm-up."""
    warmup_steps: int = 200
    """Linear warm-up of the learning rate from 0."""
    lr_decay: str = "cosine"
    """After the warm-up: ``cosine`` (to 0 at the last update, so the final policy is a settled one) or ``constant`` (the CPL code)."""
    grad_clip: float = 0.0
    """Gradient-norm clip (0: none, as in the CPL code)."""
    eval_every: int = 0
    """Evaluate the deterministic policy every this many updates (0: only at the end, if ``evaluate_fn`` is given)."""
    seed: int = 0
    """Seeds the batches and the sparse comparisons."""

    def __post_init__(self) -> None:
        if self.method not in SEGMENT_METHODS:
            raise ValueError(f"unknown method {self.method!r}; choose from {', '.join(SEGMENT_METHODS)}.")
        if self.feedback not in FEEDBACK:
            raise ValueError(f"feedback must be 'dense' or 'sparse'; got {self.feedback!r}.")
        if not (0 < self.contrastive_bias <= 1):
            raise ValueError(f"contrastive_bias must lie in (0, 1]; got {self.contrastive_bias}.")
        if self.lr_decay not in ("cosine", "constant"):
            raise ValueError(f"lr_decay must be 'cosine' or 'constant'; got {self.lr_decay!r}.")
        if self.steps < 1 or self.batch_size < 1:
            raise ValueError("steps and batch_size must be at least 1.")


PPL_BIAS = 0.5
"""The conservative bias of PPL and its ablations: CPL's, so that only the score differs from CPL (the lab-scale
sweep of notebook 04, :mod:`labcore.benchmarks.ppl_settings`, compares it with the paper's plain Bradley-Terry form, bias 1, which ends
below its BC start at every alpha tried)."""

METHOD_DEFAULTS: dict[str, dict] = {
    "cpl": dict(method="cpl", alpha=obj.CPL_ALPHA, contrastive_bias=0.5),
    "cpl_bc": dict(method="cpl_bc", alpha=obj.CPL_ALPHA, contrastive_bias=1.0, bc_weight=1.0),
    "ppl": dict(method="ppl", alpha=obj.CPL_ALPHA, contrastive_bias=PPL_BIAS, gamma=0.99, horizon=1),
    "ppl_bc": dict(method="ppl_bc", alpha=obj.CPL_ALPHA, contrastive_bias=1.0, bc_weight=1.0, gamma=0.99, horizon=1),
    "ppl_offset_only": dict(method="ppl_offset_only", alpha=obj.CPL_ALPHA, contrastive_bias=PPL_BIAS, gamma=0.99, horizon=1),
    "ppl_one_sample": dict(method="ppl_one_sample", alpha=obj.CPL_ALPHA, contrastive_bias=PPL_BIAS, gamma=0.99, horizon=1),
    "ppl_deterministic": dict(method="ppl_deterministic", alpha=obj.CPL_ALPHA, contrastive_bias=PPL_BIAS, gamma=0.99, horizon=1),
    "dpo": dict(method="dpo", beta=0.01, contrastive_bias=1.0),
}
"""CPL and CPL+BC as the official configs set them (alpha 0.1; bias 0.5, or bias 1 with a BC term over both
segments); the PPL family with the same alpha and one bias, :data:`PPL_BIAS`, so that PPL and its three ablations
differ only in the KL term and PPL and CPL only in the score; DPO as in notebook 03."""


def learning_rate_factor(step: int, cfg: SegmentTrainingConfig) -> float:
    """Multiplier of ``cfg.lr`` at update ``step`` (0-based): linear warm-up, then constant or cosine to 0."""
    warmup = max(1, cfg.warmup_steps)
    if step < warmup:
        return (step + 1) / warmup
    if cfg.lr_decay == "constant":
        return 1.0
    progress = (step - warmup) / max(1, cfg.steps - warmup)
    return 0.5 * (1 + math.cos(math.pi * min(1.0, progress)))


def segment_scores(
    policy: GaussianMLPPolicy, data: EpisodeTensors, episodes: torch.Tensor, start: torch.Tensor, length: int,
    cfg: SegmentTrainingConfig, ref_logp: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Scores ``S [b]`` and per-step log-probs ``[b, length]`` of segments ``(episodes[b], start[b])``."""
    obs = gather_windows(data.obs, episodes, start, length)
    actions = gather_windows(data.actions, episodes, start, length)
    mu = policy.mean(obs)
    logp = policy.log_prob_given_mean(mu, actions)  # the same arithmetic as policy.log_prob(obs, actions), one forward pass
    m = cfg.method
    if m in ("cpl", "cpl_bc"):
        return cfg.alpha * logp.sum(-1), logp
    if m == "dpo":
        ref = gather_windows(ref_logp, episodes, start, length)
        return cfg.beta * (logp.mean(-1) - ref.mean(-1)), logp
    kl = ppl_kl(policy, data, episodes, start, length, mu, logp, KL_OF_METHOD[m])
    return obj.ppl_score(logp, kl, cfg.alpha, cfg.gamma, cfg.horizon), logp


def ppl_kl(policy: GaussianMLPPolicy, data: EpisodeTensors, episodes: torch.Tensor, start: torch.Tensor, length: int, mu: torch.Tensor,
           logp: torch.Tensor, estimator: str) -> torch.Tensor:
    """PPL's per-step KL of the segments' labels from ``policy``, ``[b, length]``, under ``estimator``
    (:func:`labcore.learn.objectives.ppl_kl_steps`); ``mu [b, length, act_dim]`` (the mean network's output), ``logp [b, length]``."""
    window = functools.partial(gather_windows, episodes=episodes, start=start, length=length)
    if estimator == "deterministic":
        return obj.ppl_kl_steps(estimator, logp)
    if estimator == "one_sample":
        return obj.ppl_kl_steps(estimator, logp, log_mu_steps=window(data.behaviour_log_prob))
    neg = window(data.label_neg_entropy)
    if estimator == "offset_only":
        return obj.ppl_kl_steps(estimator, logp, neg_entropy_steps=neg)
    cross = policy.label_cross_entropy(mu, window(data.label_phi_mean), window(data.label_phi_second))
    return obj.ppl_kl_steps(estimator, logp, cross_entropy_steps=cross, neg_entropy_steps=neg)


def check_labels(policy: GaussianMLPPolicy, data: EpisodeTensors, method: str) -> None:
    """Refuse to train a method on data that lack what its KL needs (or carry label moments of another policy class)."""
    from labcore.data.behaviour_labels import phi_of

    estimator = KL_OF_METHOD.get(method)
    if estimator == "one_sample" and data.behaviour_log_prob is None:
        raise ValueError(f"{method} needs the behaviour policies' log-densities (EpisodeTensors.behaviour_log_prob).")
    if estimator in ("exact", "offset_only"):
        if data.label_neg_entropy is None or data.label_phi_mean is None:
            raise ValueError(f"{method} needs the policy labels' moments: pass labcore.data.behaviour_labels.with_labels(data, episodes, phi)[0].")
        if data.label_phi != phi_of(policy.config):
            raise ValueError(f"the label moments are of phi = {data.label_phi!r}, but this policy needs {phi_of(policy.config)!r}; "
                             "make them again with with_labels(data, episodes, phi_of(policy.config)).")


def pair_batch_loss(policy, data, pool: SegmentPool, a: np.ndarray, b: np.ndarray, y: np.ndarray, cfg: SegmentTrainingConfig,
                    ref_logp: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
    """Loss ``[b]`` and diagnostics of the pairs ``(a, b)`` of pool segments with targets ``y``."""
    n = len(a)
    both = np.concatenate([a, b])
    episodes = torch.as_tensor(pool.episode[both], dtype=torch.long)
    start = torch.as_tensor(pool.start[both], dtype=torch.long)
    scores, logp = segment_scores(policy, data, episodes, start, pool.length, cfg, ref_logp)
    s_a, s_b, lp_a, lp_b = scores[:n], scores[n:], logp[:n], logp[n:]
    target = torch.as_tensor(y, dtype=scores.dtype)
    loss = obj.biased_preference_loss(s_a, s_b, target, cfg.contrastive_bias)
    if cfg.bc_weight:
        loss = loss + cfg.bc_weight * obj.bc_term(lp_a, lp_b, "both")
    with torch.no_grad():
        strict = target != 0.5
        correct = ((s_a > s_b) == (target > 0.5)).float()
        chosen = torch.where(target > 0.5, lp_a.mean(-1), lp_b.mean(-1))
    return {"loss": loss, "correct": correct, "strict": strict.float(), "logp_chosen": chosen, "scores": scores}


def train_on_segments(
    start_policy: GaussianMLPPolicy, data: EpisodeTensors, pool: SegmentPool, cfg: SegmentTrainingConfig,
    evaluate_fn: Callable[[GaussianMLPPolicy], float] | None = None, progress: bool = True,
) -> TrainingResult:
    """Fine-tune a copy of ``start_policy`` (also DPO's frozen reference) for ``cfg.steps`` updates.

    The history holds, every ``eval_every`` updates (and after the last), the
    mean loss, preference accuracy on strict pairs and chosen log-probability
    since the previous record, and ``success_rate`` when ``evaluate_fn`` is given.
    """
    from labcore.core.progress import tqdm

    check_labels(start_policy, data, cfg.method)
    keep_freed_memory()
    torch.manual_seed(cfg.seed)
    policy = copy.deepcopy(start_policy).train()
    policy.log_std.requires_grad_(False)  # the std stays as BC left it
    ref_logp = None
    if cfg.method == "dpo":
        with torch.no_grad():
            ref_logp = torch.cat([start_policy.log_prob(o, a) for o, a in zip(data.obs.split(64), data.actions.split(64))])
    params = [p for p in policy.parameters() if p.requires_grad]
    optimiser = torch.optim.Adam(params, lr=cfg.lr)
    schedule = torch.optim.lr_scheduler.LambdaLR(optimiser, functools.partial(learning_rate_factor, cfg=cfg))
    rng = np.random.default_rng([cfg.seed, 7])
    if cfg.feedback == "sparse":
        fixed = sparse_comparisons(pool, cfg.comparisons, rng)
        batches_per_epoch = math.ceil(len(fixed[0]) / cfg.batch_size)
    else:
        batches_per_epoch = math.ceil(len(pool) / cfg.batch_size)
    result = TrainingResult(policy=policy, config=asdict(cfg))
    sums = {"loss": 0.0, "correct": 0.0, "strict": 0.0, "logp_chosen": 0.0, "pairs": 0}
    eval_every = cfg.eval_every or cfg.steps

    def record(step: int) -> None:
        pairs = max(1, sums["pairs"])
        entry = {"step": step, "loss": sums["loss"] / pairs, "accuracy": sums["correct"] / max(1.0, sums["strict"]),
                 "logp_chosen": sums["logp_chosen"] / pairs}
        if evaluate_fn is not None:
            policy.eval()
            entry["success_rate"] = float(evaluate_fn(policy))
            policy.train()
        result.history.append(entry)
        for k in sums:
            sums[k] = 0 if k == "pairs" else 0.0

    if evaluate_fn is not None and cfg.eval_every:
        policy.eval()
        result.history.append({"step": 0, "success_rate": float(evaluate_fn(policy))})
        policy.train()
    order, cursor = None, batches_per_epoch
    bar = tqdm(range(1, cfg.steps + 1), desc=cfg.method, disable=not progress, mininterval=1.0)
    for step in bar:
        if cursor == batches_per_epoch:  # a new pass: reshuffle
            order, cursor = rng.permutation(len(fixed[0]) if cfg.feedback == "sparse" else len(pool)), 0
        rows = order[cursor * cfg.batch_size:(cursor + 1) * cfg.batch_size]
        cursor += 1
        if cfg.feedback == "sparse":
            a, b, y = fixed[0][rows], fixed[1][rows], fixed[2][rows]
        else:
            a, b, y = dense_batch(pool, rows, rng)
        out = pair_batch_loss(policy, data, pool, a, b, y, cfg, ref_logp)
        loss = out["loss"].mean()
        optimiser.zero_grad()
        loss.backward()
        if cfg.grad_clip:
            torch.nn.utils.clip_grad_norm_(params, cfg.grad_clip)
        optimiser.step()
        schedule.step()
        sums["loss"] += float(out["loss"].detach().sum())
        sums["correct"] += float((out["correct"] * out["strict"]).sum())
        sums["strict"] += float(out["strict"].sum())
        sums["logp_chosen"] += float(out["logp_chosen"].sum())
        sums["pairs"] += len(a)
        if step % eval_every == 0 or step == cfg.steps:
            record(step)
            bar.set_postfix(loss=f"{result.history[-1]['loss']:.3f}", **({"success": f"{result.history[-1]['success_rate']:.0%}"} if evaluate_fn else {}))
    policy.eval()
    return result
