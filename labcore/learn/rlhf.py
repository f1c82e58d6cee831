"""Classic RLHF: a Bradley-Terry reward model, then reward-weighted regression (RWR).

Reward model: a per-step MLP ``r_phi(s, a)``; a segment's predicted return is the
sum or the mean of its per-step rewards (``pooling``; the course report used the
mean). It is fitted with ``-log sigmoid(R_phi(sigma_w) - R_phi(sigma_l))``.

Policy improvement (RWR): each rollout ``tau_i`` gets the weight
``w_i = N exp(R_phi(tau_i)/beta) / sum_j exp(R_phi(tau_j)/beta)`` (mean 1), and
the policy, started from the reference, maximises the weighted per-step
log-likelihood of the rollouts' actions. With a fixed std this is weighted
regression of the mean onto the sampled actions.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass

import torch
from torch import nn

from labcore.learn import objectives as obj
from labcore.learn.pair_training import EpisodeTensors, PairIndex, bfloat16_forward
from labcore.sim.models import GaussianMLPPolicy, layernorm_mlp


class RewardModel(nn.Module):
    """``r_phi(s, a)``: an MLP on the concatenated observation and action."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: tuple[int, ...] = (256, 256)):
        super().__init__()
        self.net = layernorm_mlp(obs_dim + act_dim, hidden, 1)

    def forward(self, obs: torch.Tensor, actions: torch.Tensor, precision: str = "float32") -> torch.Tensor:
        """Per-step rewards: ``[..., obs_dim]``, ``[..., act_dim]`` -> ``[...]`` (``precision``: see :class:`RLHFConfig`)."""
        x = torch.cat([obs, actions], -1)
        if precision == "bfloat16":
            return bfloat16_forward(self.net, x).squeeze(-1)
        if precision != "float32":
            raise ValueError(f"precision must be 'float32' or 'bfloat16'; got {precision!r}.")
        return self.net(x).squeeze(-1)

    def segment_return(self, obs: torch.Tensor, actions: torch.Tensor, mask: torch.Tensor, pooling: str,
                       precision: str = "float32") -> torch.Tensor:
        """Pooled predicted return ``[B]`` of segments ``[B, T]`` (``sum`` or ``mean`` over unmasked steps)."""
        r = self(obs, actions, precision) * mask
        if pooling == "sum":
            return r.sum(-1)
        if pooling == "mean":
            return r.sum(-1) / mask.sum(-1).clamp_min(1)
        raise ValueError(f"pooling must be 'sum' or 'mean'; got {pooling!r}.")


@dataclass(frozen=True)
class RLHFConfig:
    """Settings of the reward model and of RWR."""

    pooling: str = "mean"
    """Segment return: ``mean`` (course report) or ``sum`` of per-step rewards."""
    reward_epochs: int = 20
    """Reward-model passes over the pairs."""
    reward_lr: float = 3e-4
    """Reward-model Adam learning rate."""
    batch_size: int = 32
    """Pairs (reward model) or rollouts (RWR) per update."""
    rwr_beta: float = 1.0
    """RWR temperature on the predicted returns (standardised first, so it is in units of their std)."""
    rwr_epochs: int = 20
    """RWR passes over the rollouts."""
    rwr_lr: float = 1e-5
    """RWR Adam learning rate."""
    precision: str = "float32"
    """Arithmetic of the reward model's forward passes while it is fitted: ``float32`` or ``bfloat16``
    (:func:`labcore.learn.pair_training.bfloat16_forward`); its rewards for RWR's weights and for PPO are computed in float32."""
    seed: int = 0
    """Seeds the reward model's weights and both minibatch orders."""


def train_reward_model(data: EpisodeTensors, pairs: PairIndex, cfg: RLHFConfig, progress: bool = True) -> tuple[RewardModel, list[dict]]:
    """Fit ``r_phi`` to the preferences; history holds loss and accuracy per epoch."""
    from labcore.core.progress import tqdm

    torch.manual_seed(cfg.seed)
    model = RewardModel(data.obs.shape[-1], data.actions.shape[-1])
    optimiser = torch.optim.Adam(model.parameters(), lr=cfg.reward_lr)
    generator = torch.Generator().manual_seed(cfg.seed)
    history = []
    for epoch in tqdm(range(1, cfg.reward_epochs + 1), desc="reward model", disable=not progress):
        order = torch.randperm(len(pairs), generator=generator)
        total, correct = 0.0, 0.0
        for k in range(0, len(order), cfg.batch_size):
            i = order[k:k + cfg.batch_size]
            ew, el = pairs.episode_w[i], pairs.episode_l[i]
            Rw = model.segment_return(data.obs[ew], data.actions[ew], pairs.window_w[i] * data.mask[ew], cfg.pooling, cfg.precision)
            Rl = model.segment_return(data.obs[el], data.actions[el], pairs.window_l[i] * data.mask[el], cfg.pooling, cfg.precision)
            loss = obj.bradley_terry_loss(Rw, Rl)
            optimiser.zero_grad()
            loss.mean().backward()
            optimiser.step()
            total += float(loss.detach().sum())
            correct += float((Rw > Rl).float().sum())
        history.append({"epoch": epoch, "loss": total / len(pairs), "accuracy": correct / len(pairs)})
    return model.eval(), history


def rwr_finetune(reference: GaussianMLPPolicy, data: EpisodeTensors, reward: RewardModel, cfg: RLHFConfig, progress: bool = True) -> tuple[GaussianMLPPolicy, torch.Tensor]:
    """RWR from the reference on the rollouts in ``data``; returns the policy and the rollout weights ``[N]``."""
    from labcore.core.progress import tqdm

    with torch.no_grad():
        R = reward.segment_return(data.obs, data.actions, data.mask, cfg.pooling)
        z = (R - R.mean()) / R.std().clamp_min(1e-8)
        weights = obj.rwr_weights(z, cfg.rwr_beta) * len(z)
    policy = copy.deepcopy(reference).train()
    optimiser = torch.optim.Adam(policy.parameters(), lr=cfg.rwr_lr)
    generator = torch.Generator().manual_seed(cfg.seed)
    for _ in tqdm(range(cfg.rwr_epochs), desc="RWR", disable=not progress):
        order = torch.randperm(len(z), generator=generator)
        for k in range(0, len(order), cfg.batch_size):
            i = order[k:k + cfg.batch_size]
            logp = policy.log_prob(data.obs[i], data.actions[i])
            per_traj = (logp * data.mask[i]).sum(-1) / data.mask[i].sum(-1)
            loss = -(weights[i] * per_traj).mean()
            optimiser.zero_grad()
            loss.backward()
            optimiser.step()
    return policy.eval(), weights
