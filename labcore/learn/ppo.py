"""RLHF, online variant: PPO on a learned reward ``r_phi(s, a)``.

Each iteration rolls out the current policy (sampling its Gaussian) on
training goals, replaces the simulator's reward by the reward model's per-step
prediction ``r_phi(s_t, a_t)``, estimates advantages with GAE(gamma, lambda)
and a learned value function ``V_psi(s)``, and takes a few epochs of minibatch
steps on PPO's clipped surrogate (:func:`labcore.learn.objectives.ppo_clipped_loss`)

    L(theta) = -E_t[min(rho_t A_t, clip(rho_t, 1-eps, 1+eps) A_t)] - c_H H(pi_theta),
    rho_t = pi_theta(a_t|s_t) / pi_old(a_t|s_t),

and on the value regression ``(V_psi(s_t) - G_t)^2`` towards the GAE returns.
Meta-World episodes end by truncation (150 steps), never by termination, so
the last state's value is bootstrapped. With a fixed log std (the lab's BC
reference) the entropy term is a constant and has no effect; it matters only
for a policy whose log std is learned.

The course report's settings are the defaults (LAB_NOTES section 2: gamma 0.99,
GAE lambda 0.95, clip 0.2, 4 PPO epochs, minibatch 2048, entropy 1e-3, policy
learning rate 1e-4, value 5e-5). The seed found PPO unstable on sparse-reward
robot tasks; here it optimises a dense learned reward, which is what the
reward model provides.

Written by hand because PPO libraries (e.g. Stable-Baselines3) own the rollout
loop and the policy class; the lab needs its own seeded, parallel rollouts and
the same Gaussian MLP as every other method.
"""

from __future__ import annotations

import copy
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import torch
from torch import nn

from labcore.learn import objectives as obj
from labcore.learn.rlhf import RewardModel
from labcore.sim.models import GaussianMLPPolicy, layernorm_mlp, save_policy
from labcore.sim.rollouts import Episode, PolicySpec, collection_jobs, run_jobs


class ValueNet(nn.Module):
    """``V_psi(s)``: an MLP like the policy's, with a scalar head."""

    def __init__(self, obs_dim: int, hidden: tuple[int, ...] = (256, 256)):
        super().__init__()
        self.net = layernorm_mlp(obs_dim, hidden, 1)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """``obs [..., obs_dim]`` -> ``[...]``."""
        return self.net(obs).squeeze(-1)


@dataclass(frozen=True)
class PPOConfig:
    """Settings of :func:`ppo_finetune` (defaults: the course report's PPO)."""

    iterations: int = 60
    """Rollout-and-update rounds."""
    episodes_per_iteration: int = 64
    """Episodes rolled out per iteration."""
    ppo_epochs: int = 4
    """Passes over each iteration's steps."""
    minibatch: int = 2048
    """Steps per gradient step."""
    policy_lr: float = 1e-4
    """Adam learning rate of the policy."""
    value_lr: float = 5e-5
    """Adam learning rate of the value function."""
    gamma: float = 0.99
    """Discount."""
    gae_lambda: float = 0.95
    """GAE's lambda."""
    clip: float = 0.2
    """PPO's ratio clip epsilon."""
    entropy_coef: float = 1e-3
    """Weight of the policy entropy bonus (no effect when the log std is fixed)."""
    grad_clip: float = 0.5
    """Gradient-norm clip of both networks."""
    max_episode_steps: int = 150
    """Length of the rollouts (the environment's episode length)."""
    value_warmup_epochs: int = 20
    """Value-only passes on the first iteration's data before any policy step, so early advantages are not value noise."""
    seed: int = 0
    """Seeds the value net, minibatch orders and the rollouts (iteration ``k`` uses episode seeds from ``seed * 1000 + k``)."""


def _stack(episodes: list[Episode]) -> dict[str, torch.Tensor]:
    f = lambda x: torch.as_tensor(np.stack(x), dtype=torch.float32)  # noqa: E731
    return {
        "obs": f([e.observations for e in episodes]),  # [E, T+1, obs_dim]
        "actions": f([e.sampled_actions for e in episodes]),  # [E, T, act_dim]
        "done": f([e.terminations for e in episodes]),  # [E, T]
        "env_return": torch.tensor([float(e.rewards.sum()) for e in episodes]),
        "success": torch.tensor([float(e.succeeded) for e in episodes]),
    }


def ppo_update(
    policy: GaussianMLPPolicy, value: ValueNet, batch: dict[str, torch.Tensor], rewards: torch.Tensor,
    optimisers: tuple[torch.optim.Optimizer, torch.optim.Optimizer], cfg: PPOConfig, generator: torch.Generator,
    value_only_epochs: int = 0,
) -> dict[str, float]:
    """One PPO update on a batch of episodes; ``rewards [E, T]`` are the learned per-step rewards."""
    obs, actions, done = batch["obs"], batch["actions"], batch["done"]
    policy_opt, value_opt = optimisers
    steps_obs, steps_act = obs[:, :-1].reshape(-1, obs.shape[-1]), actions.reshape(-1, actions.shape[-1])
    with torch.no_grad():
        logp_old = policy.log_prob(steps_obs, steps_act)

    def targets() -> tuple[torch.Tensor, torch.Tensor]:
        with torch.no_grad():
            adv, ret = obj.generalized_advantages(rewards, value(obs), done, cfg.gamma, cfg.gae_lambda)
        return adv.reshape(-1), ret.reshape(-1)

    n = len(steps_obs)
    for _ in range(value_only_epochs):
        _, ret = targets()
        for i in torch.randperm(n, generator=generator).split(cfg.minibatch):
            loss = (value(steps_obs[i]) - ret[i]).pow(2).mean()
            value_opt.zero_grad()
            loss.backward()
            nn.utils.clip_grad_norm_(value.parameters(), cfg.grad_clip)
            value_opt.step()
    adv, ret = targets()
    adv = (adv - adv.mean()) / adv.std().clamp_min(1e-8)
    stats = {"policy_loss": 0.0, "value_loss": 0.0, "clip_fraction": 0.0, "approx_kl": 0.0}
    updates = 0
    for _ in range(cfg.ppo_epochs):
        for i in torch.randperm(n, generator=generator).split(cfg.minibatch):
            logp = policy.log_prob(steps_obs[i], steps_act[i])
            entropy = policy.log_std.sum() + 0.5 * policy.config.act_dim * (1.0 + np.log(2 * np.pi))
            policy_loss = obj.ppo_clipped_loss(logp, logp_old[i], adv[i], cfg.clip).mean() - cfg.entropy_coef * entropy
            value_loss = (value(steps_obs[i]) - ret[i]).pow(2).mean()
            policy_opt.zero_grad()
            value_opt.zero_grad()
            (policy_loss + value_loss).backward()
            nn.utils.clip_grad_norm_(policy.parameters(), cfg.grad_clip)
            nn.utils.clip_grad_norm_(value.parameters(), cfg.grad_clip)
            policy_opt.step()
            value_opt.step()
            with torch.no_grad():
                log_ratio = logp - logp_old[i]
                stats["clip_fraction"] += float(((log_ratio.exp() - 1).abs() > cfg.clip).float().mean())
                stats["approx_kl"] += float(((log_ratio.exp() - 1) - log_ratio).mean())  # k3 estimator, >= 0
            stats["policy_loss"] += float(policy_loss.detach())
            stats["value_loss"] += float(value_loss.detach())
            updates += 1
    return {k: v / updates for k, v in stats.items()}


def ppo_finetune(
    reference: GaussianMLPPolicy, reward: RewardModel, env_id: str, cfg: PPOConfig, workers: int | None = None,
    on_epoch: list[Callable[[int, dict], None]] | None = None, progress: bool = True,
) -> tuple[GaussianMLPPolicy, list[dict]]:
    """PPO from ``reference`` on ``r_phi``; returns the policy and one metrics record per iteration.

    Metrics per iteration: the rollouts' mean learned return and true
    (simulator) return, their success rate (stochastic actions), the policy and
    value losses, PPO's clip fraction and approximate KL to the previous policy.
    """
    from labcore.core.progress import tqdm

    torch.manual_seed(cfg.seed)
    policy = copy.deepcopy(reference).train()
    value = ValueNet(reference.config.obs_dim)
    optimisers = (torch.optim.Adam([p for p in policy.parameters() if p.requires_grad], lr=cfg.policy_lr),
                  torch.optim.Adam(value.parameters(), lr=cfg.value_lr))
    generator = torch.Generator().manual_seed(cfg.seed)
    history: list[dict] = []
    with tempfile.TemporaryDirectory() as tmp:
        bar = tqdm(range(1, cfg.iterations + 1), desc="PPO on learned reward", disable=not progress)
        for it in bar:
            # workers rebuild the current policy from a checkpoint: same sampling code as every other rollout
            path = save_policy(policy, Path(tmp) / f"ppo_{it}.pt")
            jobs = collection_jobs(env_id, cfg.episodes_per_iteration, seed=cfg.seed * 1000 + it, max_episode_steps=cfg.max_episode_steps)
            episodes = run_jobs(jobs, [PolicySpec("checkpoint", None, str(path))], workers, progress=False)
            batch = _stack(episodes)
            with torch.no_grad():
                r = reward(batch["obs"][:, :-1], batch["actions"])
            stats = ppo_update(policy, value, batch, r, optimisers, cfg, generator, cfg.value_warmup_epochs if it == 1 else 0)
            metrics = {"epoch": it, "learned_return": float(r.sum(-1).mean()), "env_return": float(batch["env_return"].mean()),
                       "rollout_success_rate": float(batch["success"].mean()), **stats}
            history.append(metrics)
            for cb in on_epoch or []:
                cb(it, metrics)
            bar.set_postfix(learned=f"{metrics['learned_return']:.2f}", success=f"{metrics['rollout_success_rate']:.0%}")
    return policy.eval(), history

