"""Behaviour cloning of the reference policy (the course report's recipe).

Mean-squared error between the policy mean and the demonstrator's intended
action ``clip(mu_expert(s))``, on successful demonstrations only; the log std
stays fixed at -1 (MSE gives it no gradient). Adam, learning rate 3e-4, 60
epochs, batch 256.

For noise-free demonstrations the intended action is the executed one, as in
the course report. For demonstrations collected with action noise it is not: the
stored behaviour mean is the expert's correction in a state the noise pushed it
into, and learning it (as DART does) makes the clone robust to its own small
errors. Both cases use the same target, read from the policy-label fields.

A dataset without policy labels has only the executed actions; BC on such data
(``target="executed_action"``, all episodes) is the label-free baseline of
notebook 04.

With ``truncate=True`` (or ``squash=True``) the clone is a bounded policy
(:class:`labcore.sim.models.BoundedGaussianMLPPolicy`) fitted by maximum
likelihood of the executed actions, ``-mean log pi(a_t|s_t)``, with a learned
state-independent log std (``learn_log_std``): the starting point of the PPL
study, whose data hold bounded actions with exact densities.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
import torch

from labcore.sim.models import GaussianMLPConfig, GaussianMLPPolicy, policy_from_config
from labcore.sim.rollouts import Episode


@dataclass(frozen=True)
class BCConfig:
    """Training settings for :func:`train_bc`."""

    epochs: int = 60
    """Passes over the demonstration steps."""
    batch_size: int = 256
    """Steps per gradient update."""
    lr: float = 3e-4
    """Adam learning rate."""
    successful_only: bool = True
    """Train only on episodes that succeeded."""
    log_std: float = -1.0
    """The fixed log standard deviation of the policy."""
    target: str = "behaviour_mean"
    """Regression target: ``behaviour_mean`` (the clipped policy-label mean) or ``executed_action`` (what a label-free dataset holds)."""
    seed: int = 0
    """Seeds the initial weights and the minibatch order."""
    squash: bool = False
    """Fit a squashed Gaussian by maximum likelihood instead of a clipped Gaussian's mean by MSE."""
    truncate: bool = False
    """Fit a truncated Gaussian (around ``tanh(mu(s))``) by maximum likelihood instead."""
    learn_log_std: bool = False
    """Learn the (state-independent) log std too; only maximum likelihood gives it a gradient (``squash``)."""


def demonstration_arrays(
    episodes: list[Episode], successful_only: bool, low: float = -1.0, high: float = 1.0, target: str = "behaviour_mean",
) -> tuple[np.ndarray, np.ndarray]:
    """Stack ``(s_t, clip(mu_t))`` (or ``(s_t, a_t)``) of the chosen episodes: ``obs [N, obs_dim]``, ``targets [N, act_dim]``."""
    chosen = [ep for ep in episodes if ep.succeeded or not successful_only]
    if not chosen:
        raise ValueError("no demonstrations to train on (no episode succeeded); collect more or set successful_only=False.")
    if target == "behaviour_mean":
        targets = np.concatenate([np.clip(ep.action_mean, low, high) for ep in chosen])
    elif target == "executed_action":
        targets = np.concatenate([ep.actions for ep in chosen])
    else:
        raise ValueError(f"target must be 'behaviour_mean' or 'executed_action'; got {target!r}.")
    return np.concatenate([ep.observations[:-1] for ep in chosen]), targets


def train_bc(episodes: list[Episode], config: BCConfig = BCConfig(), progress: bool = True) -> tuple[GaussianMLPPolicy, list[float]]:
    """Fit a :class:`GaussianMLPPolicy` by MSE; returns the policy and the mean loss of each epoch."""
    from labcore.core.progress import tqdm

    obs, actions = demonstration_arrays(episodes, config.successful_only, target=config.target)
    generator = torch.Generator().manual_seed(config.seed)
    torch.manual_seed(config.seed)
    policy = policy_from_config(GaussianMLPConfig(obs_dim=obs.shape[1], act_dim=actions.shape[1], init_log_std=config.log_std,
                                                  squash=config.squash, truncate=config.truncate, learn_log_std=config.learn_log_std))
    # fused: one kernel updates every parameter (the unfused update was a quarter of a 256-sample step on two cores)
    optimiser = torch.optim.Adam(policy.parameters(), lr=config.lr, fused=True)
    obs_t, act_t = torch.as_tensor(obs, dtype=torch.float32), torch.as_tensor(actions, dtype=torch.float32)
    history = []
    bar = tqdm(range(config.epochs), desc=f"BC on {len(obs)} steps", disable=not progress)
    for _ in bar:
        order = torch.randperm(len(obs_t), generator=generator)
        total = 0.0
        for k in range(0, len(order), config.batch_size):
            idx = order[k:k + config.batch_size]
            if config.squash or config.truncate:
                loss = -policy.log_prob(obs_t[idx], act_t[idx]).mean()
            else:
                loss = (policy.mean(obs_t[idx]) - act_t[idx]).pow(2).sum(-1).mean()
            optimiser.zero_grad()
            loss.backward()
            optimiser.step()
            total += loss.item() * len(idx)
        history.append(total / len(order))
        bar.set_postfix(loss=f"{history[-1]:.4f}")
    policy.eval()
    return policy, history


def bc_training_record(config: BCConfig, history: list[float], source: str) -> dict:
    """What a checkpoint records about its training."""
    return {"method": "bc", "config": asdict(config), "final_mse": history[-1] if history else None, "data": source}
