"""The trainer on fixed pairs of whole episodes, by epochs (the course report's DPO, DPOP and the reward model).

The segment pools of notebook 04 have their own trainer, :mod:`labcore.learn.segment_training` (updates counted in
steps, soft targets, the CPL code's schedule); the objectives both call are :mod:`labcore.learn.objectives`.

Episodes are stacked once into padded tensors (``obs [N, T+1, obs_dim]``,
``actions [N, T, act_dim]``, ``mask [N, T]``, the behaviour policy's mean and
std); a pair is two episode indices and two step ranges. A minibatch gathers
both sides at once and evaluates the policy on all their steps in one call, so
there is no Python loop over pairs. The frozen reference policy's per-step
log-probabilities are computed once, before training.

Log-probabilities are taken at the *sampled* (unclipped) actions, the ones
whose density the behaviour policy recorded.

Per epoch the loop reports the loss, preference accuracy (the share of pairs
whose score ranks the preferred side higher), the mean per-step log-probability
of chosen and rejected segments, the mean absolute action mean on the chosen
segments (how far the policy's mean has left the action box), and, every
``eval_every`` epochs, the success rate of the deterministic policy. Metrics go
to any number of callbacks (``on_epoch``), e.g. the Rerun logger of
:mod:`labcore.viz`, which knows nothing of training.
"""

from __future__ import annotations

import copy
import functools
import math
import os
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable, Literal

import numpy as np
import torch

from labcore.core.allocator import keep_freed_memory
from labcore.data.datasets import PreferencePair
from labcore.learn import objectives as obj
from labcore.sim.models import GaussianMLPPolicy, reduce_steps, save_policy
from labcore.sim.rollouts import Episode

Method = Literal["dpo", "dpop_inside", "dpop_outside", "cpl", "cpl_bc", "ppl", "ppl_bc", "ppl_deterministic"]
METHODS: tuple[str, ...] = ("dpo", "dpop_inside", "dpop_outside", "cpl", "cpl_bc", "ppl", "ppl_bc", "ppl_deterministic")


@dataclass
class EpisodeTensors:
    """Padded episodes, ``N`` of at most ``T`` steps."""

    obs: torch.Tensor
    """``[N, T, obs_dim]``: the observation before each step."""
    actions: torch.Tensor
    """Sampled (unclipped) actions, ``[N, T, act_dim]``."""
    mask: torch.Tensor
    """1 for real steps, 0 for padding, ``[N, T]``."""
    behaviour_mean: torch.Tensor
    """The behaviour policy's mean, ``[N, T, act_dim]``."""
    behaviour_std: torch.Tensor
    """The behaviour policy's std, ``[N, T, act_dim]``."""
    rewards: torch.Tensor
    """``[N, T]``."""
    behaviour_log_prob: torch.Tensor | None = None
    """``log mu(a_t | s_t)`` of the recorded action under its behaviour policy (the policy label's density), ``[N, T]``."""
    label_phi_mean: torch.Tensor | None = None
    """``E_mu[phi(a)]`` under each step's policy label, ``[N, T, act_dim]`` (:func:`labcore.data.behaviour_labels.with_labels`)."""
    label_phi_second: torch.Tensor | None = None
    """``E_mu[phi(a)^2]`` under each step's policy label, ``[N, T, act_dim]``."""
    label_neg_entropy: torch.Tensor | None = None
    """The label's constant ``E_mu[log mu(a) - j(a)]`` of PPL's exact KL, ``[N, T]``."""
    label_phi: str | None = None
    """The statistic the label moments are of: ``identity`` (truncated policies) or ``atanh`` (squashed ones)."""

    @staticmethod
    def from_episodes(episodes: list[Episode]) -> "EpisodeTensors":
        T = max(len(e) for e in episodes)
        N, obs_dim, act_dim = len(episodes), episodes[0].observations.shape[1], episodes[0].actions.shape[1]
        obs, act, mean = np.zeros((N, T, obs_dim)), np.zeros((N, T, act_dim)), np.zeros((N, T, act_dim))
        std, mask, rew, logp = np.ones((N, T, act_dim)), np.zeros((N, T)), np.zeros((N, T)), np.zeros((N, T))
        for i, e in enumerate(episodes):
            n = len(e)
            obs[i, :n], act[i, :n], mean[i, :n], std[i, :n] = e.observations[:-1], e.sampled_actions, e.action_mean, e.action_std
            mask[i, :n], rew[i, :n], logp[i, :n] = 1.0, e.rewards, e.log_prob
        f = lambda x: torch.as_tensor(x, dtype=torch.float32)  # noqa: E731
        return EpisodeTensors(f(obs), f(act), f(mask), f(mean), f(std), f(rew), f(logp))


@dataclass
class PairIndex:
    """``P`` pairs as tensors: preferred (``w``) and dispreferred (``l``) episode indices and step windows.

    A window is a contiguous run of steps; ``start_*`` and ``length_*`` are
    derived from the ``[P, T]`` masks when not given.
    """

    episode_w: torch.Tensor
    episode_l: torch.Tensor
    window_w: torch.Tensor
    """``[P, T]`` step mask of the preferred segment."""
    window_l: torch.Tensor
    start_w: torch.Tensor | None = None
    """``[P]`` first step of the preferred segment."""
    start_l: torch.Tensor | None = None
    length_w: torch.Tensor | None = None
    """``[P]`` number of steps of the preferred segment."""
    length_l: torch.Tensor | None = None

    def __post_init__(self) -> None:
        steps = torch.arange(self.window_w.shape[-1])
        for side in ("w", "l"):
            window = getattr(self, f"window_{side}")
            length = window.sum(-1).long()
            start = window.argmax(-1)  # first step of the window
            if torch.any(length < 1) or not torch.equal(((steps >= start[:, None]) & (steps < (start + length)[:, None])).float(), window.float()):
                raise ValueError(f"every {side!r} window must be a non-empty contiguous run of steps.")
            if getattr(self, f"start_{side}") is None:
                setattr(self, f"start_{side}", start)
            if getattr(self, f"length_{side}") is None:
                setattr(self, f"length_{side}", length)

    @staticmethod
    def from_pairs(pairs: list[PreferencePair], episodes: list[Episode], T: int) -> "PairIndex":
        """Orient each strict pair so the preferred side comes first; ties (label 0.5) are left out."""
        index = {e.episode_id: i for i, e in enumerate(episodes)}
        rows = []
        for p in pairs:
            if p.label == 0.5:
                continue
            a, b = (index[p.episode_a], p.start_a, p.end_a), (index[p.episode_b], p.start_b, p.end_b)
            rows.append((a, b) if p.label == 1.0 else (b, a))
        if not rows:
            raise ValueError("no strict preference pairs to train on (all were ties).")
        steps = torch.arange(T)

        def window(s, e):
            return ((steps >= s) & (steps < e)).float()

        return PairIndex(
            episode_w=torch.tensor([w[0] for w, _ in rows]), episode_l=torch.tensor([l[0] for _, l in rows]),
            window_w=torch.stack([window(w[1], w[2]) for w, _ in rows]), window_l=torch.stack([window(l[1], l[2]) for _, l in rows]),
        )

    def __len__(self) -> int:
        return len(self.episode_w)


def gather_windows(x: torch.Tensor, episodes: torch.Tensor, start: torch.Tensor, length: int) -> torch.Tensor:
    """Rows ``x[episodes[b], start[b] : start[b] + length]``: ``x [N, T, ...]`` -> ``[b, length, ...]``.

    Steps past the end of an episode repeat its last step (they are masked out
    by the caller). Working on the segment's own steps, not the whole episode,
    saves the forward passes over steps no pair uses, and makes step ``t`` of a
    segment count from the segment's start, as the discounts of PPL require.
    """
    steps = (start[:, None] + torch.arange(length)[None, :]).clamp_max(x.shape[1] - 1)
    return x[episodes[:, None], steps]


@dataclass(frozen=True)
class PreferenceConfig:
    """Settings of :func:`train_preferences` (defaults: the course report's DPO)."""

    method: str = "dpo"
    """One of ``METHODS``."""
    beta: float = 0.01
    """DPO / DPOP temperature."""
    lam: float = 0.5
    """DPOP's penalty weight lambda (``dpop_*`` only)."""
    alpha: float = obj.CPL_ALPHA
    """CPL / PPL temperature."""
    gamma: float = 0.99
    """PPL discount."""
    horizon: int = 1
    """PPL look-ahead ``L`` inside the segment."""
    bc_weight: float = 1.0
    """CPL+BC and PPL+BC: weight of the BC term."""
    contrastive_bias: float = 1.0
    """CPL / PPL / PPL-deterministic conservative bias in (0, 1]: 1 is the plain ``-log sigmoid(S_w - S_l)`` (CPL's release uses 0.5)."""
    assumed_std: float = 0.1
    """PPL-deterministic: the std assumed for every segment's behaviour policy."""
    reduction: str = "mean"
    """How DPO/DPOP reduce per-step log-probs to a trajectory score: ``mean`` (course report) or ``sum``."""
    lr: float = 1e-5
    """Adam learning rate (cosine-annealed to 0 over training)."""
    epochs: int = 20
    """Passes over the pairs."""
    batch_size: int = 32
    """Pairs per update."""
    grad_clip: float = 1.0
    """Gradient-norm clip."""
    precision: str = "float32"
    """Arithmetic of the policy's forward pass: ``float32``, or ``bfloat16`` (:func:`bfloat16_mean`; fast on CPUs with AMX, about
    3 significant digits; the Meta-World DPO pipeline's default, see :attr:`labcore.studies.dpo_pipeline.ReproduceScale.precision`)."""
    eval_every: int = 0
    """Evaluate success every this many epochs (0: never)."""
    seed: int = 0
    """Seeds the minibatch order."""

    def __post_init__(self) -> None:
        if self.method not in METHODS:
            raise ValueError(f"unknown method {self.method!r}; choose from {', '.join(METHODS)}.")
        if self.reduction not in ("mean", "sum"):
            raise ValueError(f"reduction must be 'mean' or 'sum'; got {self.reduction!r}.")
        if self.precision not in ("float32", "bfloat16"):
            raise ValueError(f"precision must be 'float32' or 'bfloat16'; got {self.precision!r}.")


def bfloat16_mean(policy: GaussianMLPPolicy, obs: torch.Tensor) -> torch.Tensor:
    """``mu_theta(s)`` computed in bfloat16, returned in float32: ``obs [..., obs_dim]`` -> ``[..., act_dim]``.

    The float32 weights are cast for the forward pass (gradients flow back to
    them through the cast), so the optimiser keeps full-precision weights while
    every matrix product and LayerNorm runs on bfloat16 (AMX tiles on recent
    x86 CPUs). Casting the whole network avoids autocast's conversions around
    each LayerNorm, which autocast keeps in float32.
    """
    policy._check_obs(obs)
    return bfloat16_forward(policy.mean_net, obs)


def bfloat16_forward(net: torch.nn.Module, x: torch.Tensor) -> torch.Tensor:
    """``net(x)`` with ``net``'s weights and ``x`` cast to bfloat16 for the pass, returned in float32 (gradients reach the
    float32 weights through the casts)."""
    from torch.func import functional_call

    weights = {name: p.to(torch.bfloat16) for name, p in net.named_parameters()}
    return functional_call(net, weights, (x.to(torch.bfloat16),)).float()


def pair_losses(
    policy: GaussianMLPPolicy, data: EpisodeTensors, ref_logp: torch.Tensor, pairs: PairIndex, idx: torch.Tensor,
    cfg: PreferenceConfig, mean_cache: torch.Tensor | None = None, loss_fn: Callable | None = None,
) -> dict[str, torch.Tensor]:
    """Loss ``[b]`` and diagnostics for the minibatch ``idx`` of pairs.

    ``loss_fn(logp_w, logp_l, ref_w, ref_l) -> [b]`` (DPO-family methods only) replaces the
    library's loss, so that a student's own objective drives the same trainer.

    Both sides are cut to their windows (``[b, L]`` steps, ``L`` the longest
    window of the batch) and go through the policy in one forward pass.
    ``mean_cache [N, T, act_dim]``, when given, holds the policy's means on every
    episode (used before training, when the policy is the reference).
    """
    b = len(idx)
    episodes = torch.cat([pairs.episode_w[idx], pairs.episode_l[idx]])
    start = torch.cat([pairs.start_w[idx], pairs.start_l[idx]])
    length = torch.cat([pairs.length_w[idx], pairs.length_l[idx]])
    L = int(length.max())
    mask = (torch.arange(L)[None, :] < length[:, None]).float() * gather_windows(data.mask, episodes, start, L)
    actions = gather_windows(data.actions, episodes, start, L)
    # both sides of every pair in one forward pass: [2b, L, act_dim]
    if mean_cache is not None:
        mu = gather_windows(mean_cache, episodes, start, L)
    elif cfg.precision == "bfloat16":
        mu = bfloat16_mean(policy, gather_windows(data.obs, episodes, start, L))
    else:
        mu = policy.mean(gather_windows(data.obs, episodes, start, L))
    logp = policy.log_prob_given_mean(mu, actions)
    ref = gather_windows(ref_logp, episodes, start, L)
    lw, ll, mw, ml = logp[:b], logp[b:], mask[:b], mask[b:]
    m = cfg.method
    if m in ("dpo", "dpop_inside", "dpop_outside"):
        pw, pl = reduce_steps(lw, cfg.reduction, mw), reduce_steps(ll, cfg.reduction, ml)
        rw, rl = reduce_steps(ref[:b], cfg.reduction, mw), reduce_steps(ref[b:], cfg.reduction, ml)
        if loss_fn is not None:
            loss = loss_fn(pw, pl, rw, rl)
            if not isinstance(loss, torch.Tensor) or loss.shape != pw.shape:
                raise ValueError(f"loss_fn must return a tensor of shape {tuple(pw.shape)} (one loss per pair); got "
                                 f"{type(loss).__name__} {tuple(getattr(loss, 'shape', ()))}.")
        elif m == "dpo":
            loss = obj.dpo_loss(pw, pl, rw, rl, cfg.beta)
        else:
            loss = obj.dpop_loss(pw, pl, rw, rl, cfg.beta, cfg.lam, m.split("_")[1])
        score_gap = (pw - rw) - (pl - rl)
    elif loss_fn is not None:
        raise ValueError(f"loss_fn replaces DPO-family losses only; method {m!r} has its own.")
    elif m in ("cpl", "cpl_bc"):
        loss = obj.cpl_loss(lw, ll, cfg.alpha, cfg.contrastive_bias, mw, ml) if m == "cpl" else obj.cpl_bc_loss(lw, ll, cfg.alpha, cfg.bc_weight, mw, ml, sides="preferred")
        score_gap = (lw * mw).sum(-1) - (ll * ml).sum(-1)
    else:
        std = torch.exp(policy.log_std).expand_as(mu)
        if m in ("ppl", "ppl_bc"):
            kl = obj.gaussian_kl(gather_windows(data.behaviour_mean, episodes, start, L), gather_windows(data.behaviour_std, episodes, start, L), mu, std)
        else:
            kl = obj.ppl_deterministic_kl(actions, mu, std, cfg.assumed_std)
        if m == "ppl_bc":
            # this earlier protocol (notebooks 02 and 05) put the BC term on the preferred episode only
            loss = obj.ppl_bc_loss(lw, ll, kl[:b], kl[b:], cfg.alpha, cfg.gamma, cfg.horizon, cfg.bc_weight, mw, ml, sides="preferred")
        else:
            loss = obj.ppl_loss(lw, ll, kl[:b], kl[b:], cfg.alpha, cfg.gamma, cfg.horizon, cfg.contrastive_bias, mw, ml)
        score_gap = obj.ppl_score(lw, kl[:b], cfg.alpha, cfg.gamma, cfg.horizon, mw) - obj.ppl_score(ll, kl[b:], cfg.alpha, cfg.gamma, cfg.horizon, ml)
    with torch.no_grad():
        chosen_mean_abs = (mu[:b].abs().mean(-1) * mw).sum() / mw.sum()
    return {
        "loss": loss,
        "correct": (score_gap > 0).float(),
        "logp_chosen": (lw * mw).sum(-1) / mw.sum(-1),
        "logp_rejected": (ll * ml).sum(-1) / ml.sum(-1),
        "mean_abs_action_mean": chosen_mean_abs.expand(b),
    }


@dataclass
class TrainingResult:
    policy: GaussianMLPPolicy
    history: list[dict] = field(default_factory=list)
    config: dict = field(default_factory=dict)


def train_preferences(
    reference: GaussianMLPPolicy, data: EpisodeTensors, pairs: PairIndex, cfg: PreferenceConfig,
    evaluate_fn: Callable[[GaussianMLPPolicy], float] | None = None,
    on_epoch: list[Callable[[int, dict], None]] | None = None, progress: bool = True,
    checkpoint_dir: str | os.PathLike | None = None, checkpoint_every: int = 0, loss_fn: Callable | None = None,
) -> TrainingResult:
    """Fine-tune a copy of ``reference`` on ``pairs``; the reference itself stays frozen.

    ``loss_fn`` (see :func:`pair_losses`) replaces a DPO-family method's loss.

    With ``checkpoint_dir``, the policy is saved (atomically, with the config and
    the history so far) as ``<method>_epoch<k>.pt`` every ``checkpoint_every``
    epochs and after the last one, so intermediate policies can be evaluated or
    replayed later.
    """
    from labcore.core.progress import tqdm

    keep_freed_memory()
    policy = copy.deepcopy(reference).train()
    # the reference in the policy's own arithmetic, so the two agree exactly before the first update
    reference_mean = reference.mean if cfg.precision == "float32" else functools.partial(bfloat16_mean, reference)
    with torch.no_grad():  # in chunks of episodes: one pass over everything would need gigabytes of activations
        ref_mean = torch.cat([reference_mean(chunk) for chunk in data.obs.split(64)])
        ref_logp = reference.log_prob_given_mean(ref_mean, data.actions)
    # foreach: one multi-tensor update instead of a loop over parameters (bit for bit the same steps, tested)
    optimiser = torch.optim.Adam([p for p in policy.parameters() if p.requires_grad], lr=cfg.lr, foreach=True)
    steps_per_epoch = math.ceil(len(pairs) / cfg.batch_size)
    schedule = torch.optim.lr_scheduler.CosineAnnealingLR(optimiser, T_max=max(1, cfg.epochs * steps_per_epoch))
    generator = torch.Generator().manual_seed(cfg.seed)
    result = TrainingResult(policy=policy, config=asdict(cfg))
    callbacks = on_epoch or []

    def record(epoch: int, sums: dict | None) -> None:
        metrics = {"epoch": epoch}
        if sums is not None:
            metrics.update({k: v / len(pairs) for k, v in sums.items()})
        else:  # before training the policy is the reference, whose means are cached
            with torch.no_grad():
                out = pair_losses(policy, data, ref_logp, pairs, torch.arange(len(pairs)), cfg, mean_cache=ref_mean, loss_fn=loss_fn)
            metrics.update({k: float(v.mean()) for k, v in out.items()})
        metrics["accuracy"] = metrics.pop("correct")
        if evaluate_fn is not None and cfg.eval_every and epoch % cfg.eval_every == 0:
            policy.eval()
            metrics["success_rate"] = float(evaluate_fn(policy))
            policy.train()
        result.history.append(metrics)
        for cb in callbacks:
            cb(epoch, metrics)

    record(0, None)
    bar = tqdm(range(1, cfg.epochs + 1), desc=f"{cfg.method}", disable=not progress)
    for epoch in bar:
        order = torch.randperm(len(pairs), generator=generator)
        sums = {k: 0.0 for k in ("loss", "correct", "logp_chosen", "logp_rejected", "mean_abs_action_mean")}
        for k in range(0, len(order), cfg.batch_size):
            idx = order[k:k + cfg.batch_size]
            out = pair_losses(policy, data, ref_logp, pairs, idx, cfg, loss_fn=loss_fn)
            loss = out["loss"].mean()
            optimiser.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(policy.parameters(), cfg.grad_clip)
            optimiser.step()
            schedule.step()
            for name, v in out.items():
                sums[name] += float(v.detach().sum())
        record(epoch, sums)
        if checkpoint_dir is not None and ((checkpoint_every and epoch % checkpoint_every == 0) or epoch == cfg.epochs):
            save_policy(policy, Path(checkpoint_dir) / f"{cfg.method}_epoch{epoch}.pt", {"config": result.config, "history": result.history})
        bar.set_postfix(loss=f"{result.history[-1]['loss']:.3f}", chosen=f"{result.history[-1]['logp_chosen']:.1f}")
    policy.eval()
    return result
