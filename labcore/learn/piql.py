"""P-IQL: the two-stage baseline of the CPL and PPL papers, on the lab's policy class (notebook 04).

1. A **reward model** ``r_phi(s, a)`` learns from the same segment preferences
   as CPL and PPL, by Bradley-Terry on segment sums:
   ``-[y log sigmoid(R_a - R_b) + (1 - y) log sigmoid(R_b - R_a)]``, ``R = sum_t r_phi(s_t, a_t)``.
2. Every transition of the dataset is **relabelled** with ``r_phi``.
3. **IQL** (Kostrikov et al. 2021) learns offline from the relabelled data:
   an expectile value ``V_psi(s)`` fitted to the target critics,
   ``L_V = E[ |tau - 1(u < 0)| u^2 ]`` with ``u = min_i Q'_i(s, a) - V_psi(s)``;
   twin critics ``Q_i`` fitted to ``r_phi + gamma V_psi(s')``, Polyak-averaged
   targets ``Q'``; and the policy extracted by advantage-weighted regression,
   ``L_pi = -E[ min(exp((Q'(s, a) - V(s)) / beta), clip) log pi(a|s) ]``.

Settings follow the official CPL code's ``piql.yaml`` (expectile 0.7,
``beta = 1/3``, score clip 100, Polyak 0.005, Adam 3e-4, discount 0.99); as
for the other methods of the study, the actor starts from the shared BC
policy and keeps its std. Written here because no maintained library offers
IQL on top of a preference-learned reward with this policy class; it is
small. The point the papers make with it is its size: four networks where CPL
and PPL train one (:func:`parameter_counts`).
"""

from __future__ import annotations

import copy
from dataclasses import asdict, dataclass
from typing import Callable

import numpy as np
import torch
from torch import nn

from labcore.data.segment_data import SegmentPool, dense_batch, sparse_comparisons
from labcore.learn import objectives as obj
from labcore.learn.pair_training import EpisodeTensors, TrainingResult, gather_windows
from labcore.sim.models import GaussianMLPPolicy, layernorm_mlp
from labcore.sim.rollouts import Episode


def expectile_loss(diff: torch.Tensor, expectile: float) -> torch.Tensor:
    """``|tau - 1(u < 0)| u^2`` elementwise, ``u = target - prediction`` (``tau = 0.5``: half the squared error)."""
    if not (0 < expectile < 1):
        raise ValueError(f"the expectile must lie in (0, 1); got {expectile}.")
    weight = torch.abs(expectile - (diff < 0).to(diff.dtype))
    return weight * diff.pow(2)


def advantage_weights(q: torch.Tensor, v: torch.Tensor, beta: float, clip: float = 100.0) -> torch.Tensor:
    """AWR weights ``min(exp((Q - V) / beta), clip)`` (no gradient)."""
    if beta <= 0:
        raise ValueError(f"beta must be > 0; got {beta}.")
    with torch.no_grad():
        return torch.exp((q - v) / beta).clamp(max=clip)


class StateActionMLP(nn.Module):
    """``f(s, a)`` (a reward or a critic) as the lab's LayerNorm MLP over ``[s, a]``; ``[..., obs_dim], [..., act_dim] -> [...]``."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: tuple[int, ...]):
        super().__init__()
        self.net = layernorm_mlp(obs_dim + act_dim, hidden, 1)

    def forward(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat([obs, actions], -1)).squeeze(-1)


class StateMLP(nn.Module):
    """``V(s)``; ``[..., obs_dim] -> [...]``."""

    def __init__(self, obs_dim: int, hidden: tuple[int, ...]):
        super().__init__()
        self.net = layernorm_mlp(obs_dim, hidden, 1)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.net(obs).squeeze(-1)


@dataclass(frozen=True)
class PIQLConfig:
    """Settings of :func:`train_piql`."""

    reward_steps: int = 2000
    """Updates of the reward model."""
    steps: int = 2000
    """IQL updates (value, actor and critics once each)."""
    pair_batch: int = 96
    """Segment pairs per reward-model update."""
    batch_size: int = 256
    """Transitions per IQL update."""
    hidden: tuple[int, ...] = (256, 256)
    """Hidden widths of the reward model, critics and value."""
    lr: float = 3e-4
    """Adam learning rate of every network."""
    expectile: float = 0.7
    """IQL's expectile ``tau``."""
    beta: float = 1 / 3
    """AWR temperature: weights ``exp((Q - V) / beta)``."""
    clip_score: float = 100.0
    """Upper clip of the AWR weights."""
    polyak: float = 0.005
    """Target-critic averaging rate."""
    gamma: float = 0.99
    """Discount."""
    feedback: str = "dense"
    """``dense`` or ``sparse`` (as :class:`labcore.learn.segment_training.SegmentTrainingConfig`)."""
    comparisons: int = 10_000
    """Fixed comparisons in the sparse setting."""
    eval_every: int = 0
    """Evaluate the policy every this many IQL updates (0: only at the end)."""
    seed: int = 0
    """Seeds the networks and the batches."""


def transitions(episodes: list[Episode]) -> dict[str, torch.Tensor]:
    """Every step of every episode as ``obs [M, obs_dim]``, ``actions [M, act_dim]``, ``next_obs [M, obs_dim]``, ``not_done [M]``.

    Meta-World episodes end by truncation only, so every transition bootstraps (as in the CPL code).
    """
    f = lambda x: torch.as_tensor(np.concatenate(x), dtype=torch.float32)  # noqa: E731
    return {"obs": f([e.observations[:-1] for e in episodes]), "actions": f([e.actions for e in episodes]),
            "next_obs": f([e.observations[1:] for e in episodes]), "not_done": f([~e.terminations for e in episodes])}


def parameter_counts(modules: dict[str, nn.Module]) -> dict[str, int]:
    """Trainable parameters per named network, and their ``total``."""
    counts = {name: sum(p.numel() for p in m.parameters()) for name, m in modules.items()}
    counts["total"] = sum(counts.values())
    return counts


def train_reward_model(data: EpisodeTensors, pool: SegmentPool, cfg: PIQLConfig, rng: np.random.Generator) -> tuple[StateActionMLP, list[float]]:
    """Bradley-Terry reward model on the pool's preferences (soft targets); returns the model and its loss per 100 updates."""
    obs_dim, act_dim = data.obs.shape[-1], data.actions.shape[-1]
    reward = StateActionMLP(obs_dim, act_dim, cfg.hidden)
    optimiser = torch.optim.Adam(reward.parameters(), lr=cfg.lr)
    fixed = sparse_comparisons(pool, cfg.comparisons, rng) if cfg.feedback == "sparse" else None
    losses, running = [], 0.0
    for step in range(1, cfg.reward_steps + 1):
        if fixed is not None:
            rows = rng.integers(0, len(fixed[0]), size=cfg.pair_batch)
            a, b, y = fixed[0][rows], fixed[1][rows], fixed[2][rows]
        else:
            a, b, y = dense_batch(pool, rng.integers(0, len(pool), size=cfg.pair_batch), rng)
        both = np.concatenate([a, b])
        episodes = torch.as_tensor(pool.episode[both], dtype=torch.long)
        start = torch.as_tensor(pool.start[both], dtype=torch.long)
        returns = reward(gather_windows(data.obs, episodes, start, pool.length), gather_windows(data.actions, episodes, start, pool.length)).sum(-1)
        n = len(a)
        loss = obj.biased_preference_loss(returns[:n], returns[n:], torch.as_tensor(y, dtype=returns.dtype), 1.0).mean()
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
        running += float(loss.detach())
        if step % 100 == 0 or step == cfg.reward_steps:
            losses.append(running / (100 if step % 100 == 0 else step % 100))
            running = 0.0
    reward.eval()
    return reward, losses


def train_piql(
    start_policy: GaussianMLPPolicy, episodes: list[Episode], data: EpisodeTensors, pool: SegmentPool, cfg: PIQLConfig,
    evaluate_fn: Callable[[GaussianMLPPolicy], float] | None = None, progress: bool = True,
) -> TrainingResult:
    """Reward model, relabelling, then IQL; the actor starts from ``start_policy``.

    The result's config holds ``parameter_counts`` of all four networks; its
    history the reward model's losses and, every ``eval_every`` IQL updates,
    the mean losses and ``success_rate`` (with ``evaluate_fn``).
    """
    from labcore.core.progress import tqdm

    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng([cfg.seed, 11])
    reward, reward_losses = train_reward_model(data, pool, cfg, rng)
    batch = transitions(episodes)
    with torch.no_grad():
        batch["reward"] = torch.cat([reward(o, a) for o, a in zip(batch["obs"].split(4096), batch["actions"].split(4096))])
    obs_dim, act_dim = batch["obs"].shape[-1], batch["actions"].shape[-1]
    critics = nn.ModuleList([StateActionMLP(obs_dim, act_dim, cfg.hidden) for _ in range(2)])
    targets = copy.deepcopy(critics).requires_grad_(False)
    value = StateMLP(obs_dim, cfg.hidden)
    actor = copy.deepcopy(start_policy).train()
    actor.log_std.requires_grad_(False)
    opt_q = torch.optim.Adam(critics.parameters(), lr=cfg.lr)
    opt_v = torch.optim.Adam(value.parameters(), lr=cfg.lr)
    opt_pi = torch.optim.Adam([p for p in actor.parameters() if p.requires_grad], lr=cfg.lr)
    counts = parameter_counts({"reward": reward, "critics": critics, "value": value, "actor": actor.mean_net})
    result = TrainingResult(policy=actor, config=dict(asdict(cfg), parameter_counts=counts, reward_losses=reward_losses))
    eval_every = cfg.eval_every or cfg.steps
    sums = {"q_loss": 0.0, "v_loss": 0.0, "actor_loss": 0.0}
    M = len(batch["obs"])
    for step in tqdm(range(1, cfg.steps + 1), desc="P-IQL", disable=not progress, mininterval=1.0):
        idx = torch.as_tensor(rng.integers(0, M, size=cfg.batch_size))
        s, a, s2, nd, r = (batch[k][idx] for k in ("obs", "actions", "next_obs", "not_done", "reward"))
        with torch.no_grad():
            target_q = torch.minimum(targets[0](s, a), targets[1](s, a))
        v = value(s)
        v_loss = expectile_loss(target_q - v, cfg.expectile).mean()
        opt_v.zero_grad()
        v_loss.backward()
        opt_v.step()
        weights = advantage_weights(target_q, v.detach(), cfg.beta, cfg.clip_score)
        actor_loss = -(weights * actor.log_prob(s, a)).mean()
        opt_pi.zero_grad()
        actor_loss.backward()
        opt_pi.step()
        with torch.no_grad():
            backup = r + cfg.gamma * nd * value(s2)
        q_loss = sum((q(s, a) - backup).pow(2).mean() for q in critics)
        opt_q.zero_grad()
        q_loss.backward()
        opt_q.step()
        with torch.no_grad():
            for p, t in zip(critics.parameters(), targets.parameters()):
                t.mul_(1 - cfg.polyak).add_(cfg.polyak * p)
        sums["q_loss"] += float(q_loss.detach())
        sums["v_loss"] += float(v_loss.detach())
        sums["actor_loss"] += float(actor_loss.detach())
        if step % eval_every == 0 or step == cfg.steps:
            n = eval_every if step % eval_every == 0 else step % eval_every
            entry = {"step": step, **{k: v_ / n for k, v_ in sums.items()}}
            if evaluate_fn is not None:
                actor.eval()
                entry["success_rate"] = float(evaluate_fn(actor))
                actor.train()
            result.history.append(entry)
            sums = {k: 0.0 for k in sums}
    actor.eval()
    return result

