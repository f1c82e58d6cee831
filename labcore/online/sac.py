"""Soft actor-critic (Haarnoja et al. 2018) as PEBBLE runs it (notebook 07).

PEBBLE (Lee et al. 2021) learns its policy with SAC on a reward it learns from
preferences. This module is that SAC and nothing of preferences: twin critics
with target networks updated by Polyak averaging, a Gaussian actor squashed by
``tanh`` whose log-std is bounded, and a temperature ``alpha`` learned towards a
target entropy. Settings follow B-Pref's ``config/agent/sac_metaworld.yaml``
(learning rates 1e-4, ``tau`` 0.005, targets updated every second step, initial
temperature 0.1, log-std bounds [-5, 2], target entropy ``-|A|``); the network
sizes and batch are fields of :class:`SACConfig`.

Equations, in the notebook's symbols (``d`` the episode-end flag that stops
bootstrapping; a time limit is not an end):

* critic target ``y = r + gamma (1 - d) [min_j Q'_j(s', a') - alpha log pi(a'|s')]``, ``a' ~ pi(.|s')``;
* critic loss ``sum_j (Q_j(s, a) - y)^2`` (batch means);
* actor loss ``alpha log pi(a~|s) - min_j Q_j(s, a~)``, ``a~ ~ pi(.|s)`` reparameterised;
* temperature loss ``alpha (-log pi(a~|s) - H_target)`` with ``log pi`` held fixed.

Written here rather than taken from a library because the lab needs the pieces
(targets, losses, the replay buffer's relabelling hook) as separate, tested
functions that a notebook can show, and every random draw from one explicit
generator; the usual SAC packages hide both.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn


@dataclass(frozen=True)
class SACConfig:
    """Hyper-parameters of :class:`SACAgent`."""

    hidden: tuple[int, ...] = (256, 256)
    """Hidden widths of the actor and of each critic (ReLU MLPs)."""
    batch_size: int = 256
    """Transitions per update."""
    discount: float = 0.99
    """``gamma``."""
    actor_lr: float = 1e-4
    """Adam learning rate of the actor (B-Pref: 1e-4)."""
    critic_lr: float = 1e-4
    """Adam learning rate of the critics (B-Pref: 1e-4)."""
    alpha_lr: float = 1e-4
    """Adam learning rate of ``log alpha`` (B-Pref: 1e-4)."""
    init_temperature: float = 0.1
    """``alpha`` at the start (and after :meth:`SACAgent.reset_critic` it is kept)."""
    tau: float = 0.005
    """Polyak factor of the target critics: ``Q' <- tau Q + (1 - tau) Q'``."""
    target_update_every: int = 2
    """Update the target critics every this many updates (B-Pref: 2)."""
    log_std_bounds: tuple[float, float] = (-5.0, 2.0)
    """The actor's log-std is ``tanh``-squashed into this interval."""
    target_entropy: float | None = None
    """``H_target``; ``None`` means ``-|A|``."""
    orthogonal_init: bool = False
    """Initialise every linear layer's weights orthogonally and its biases at zero, as B-Pref's SAC does
    (``utils.weight_init``); ``False`` keeps PyTorch's default initialisation."""

    def __post_init__(self) -> None:
        if self.batch_size < 1 or not self.hidden or min(self.hidden) < 1:
            raise ValueError("batch_size and every hidden width must be at least 1.")
        if not (0 < self.discount < 1) or not (0 < self.tau <= 1):
            raise ValueError(f"discount must lie in (0, 1) and tau in (0, 1]; got {self.discount}, {self.tau}.")
        if self.log_std_bounds[0] >= self.log_std_bounds[1]:
            raise ValueError(f"log_std_bounds must be (low, high) with low < high; got {self.log_std_bounds}.")


def relu_mlp(in_dim: int, hidden: tuple[int, ...], out_dim: int) -> nn.Sequential:
    """``Linear -> ReLU`` per hidden width, then a linear head (SAC's usual networks)."""
    layers: list[nn.Module] = []
    for width in hidden:
        layers += [nn.Linear(in_dim, width), nn.ReLU()]
        in_dim = width
    layers.append(nn.Linear(in_dim, out_dim))
    return nn.Sequential(*layers)


def squashed_log_prob(pre_tanh: torch.Tensor, mu: torch.Tensor, std: torch.Tensor) -> torch.Tensor:
    """``log pi(a|s)`` of ``a = tanh(u)``, ``u ~ N(mu, std^2)``, from ``u``: ``[..., A]`` -> ``[...]``.

    ``log N(u; mu, std^2) - sum_i log(1 - tanh(u_i)^2)``, with the Jacobian written as
    ``2 (log 2 - u - softplus(-2u))``, which stays finite where ``tanh(u)`` rounds to 1.
    """
    gaussian = (-0.5 * ((pre_tanh - mu) / std).pow(2) - torch.log(std) - 0.5 * math.log(2 * math.pi)).sum(-1)
    jacobian = (2 * (math.log(2) - pre_tanh - F.softplus(-2 * pre_tanh))).sum(-1)
    return gaussian - jacobian


class SquashedGaussianActor(nn.Module):
    """``a = tanh(u)``, ``u ~ N(mu_theta(s), diag(std_theta(s)^2))``, ``log std`` squashed into the bounds."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: tuple[int, ...], log_std_bounds: tuple[float, float]):
        super().__init__()
        self.obs_dim, self.act_dim = obs_dim, act_dim
        self.log_std_bounds = log_std_bounds
        self.trunk = relu_mlp(obs_dim, hidden, 2 * act_dim)

    def distribution(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``obs [B, obs_dim]`` -> pre-tanh ``(mu [B, A], std [B, A])``."""
        if obs.shape[-1] != self.obs_dim:
            raise ValueError(f"observations must end in obs_dim = {self.obs_dim}; got shape {tuple(obs.shape)}.")
        mu, log_std = self.trunk(obs).chunk(2, dim=-1)
        low, high = self.log_std_bounds
        log_std = low + 0.5 * (high - low) * (torch.tanh(log_std) + 1)
        return mu, log_std.exp()

    def sample(self, obs: torch.Tensor, generator: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
        """Reparameterised ``(a [B, A], log pi(a|s) [B])`` with noise from ``generator``."""
        mu, std = self.distribution(obs)
        u = mu + std * torch.randn(mu.shape, generator=generator, dtype=mu.dtype)
        return torch.tanh(u), squashed_log_prob(u, mu, std)

    def log_prob(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """``log pi(a|s)`` of executed actions in (-1, 1): ``obs [..., obs_dim]``, ``actions [..., A]`` -> ``[...]``."""
        return self.log_prob_given_distribution(*self.distribution(obs), actions)

    @staticmethod
    def log_prob_given_distribution(mu: torch.Tensor, std: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """:meth:`log_prob` from the pre-tanh ``(mu, std) [..., A]`` of :meth:`distribution`, for a caller that needs them
        too (one forward pass instead of two)."""
        u = torch.atanh(actions.clamp(-1 + 1e-6, 1 - 1e-6))
        return squashed_log_prob(u, mu, std)

    @torch.no_grad()
    def sample_bounded(self, obs: np.ndarray, rng: np.random.Generator, deterministic: bool = False):
        """One action with its policy-label fields (:class:`labcore.sim.policies.ActionSample`; the lab's rollout and replay
        tools call this): ``tanh`` of a draw from ``rng``, its exact log-density; the squashed mean when deterministic."""
        from labcore.sim.policies import ActionSample

        mu, std = self.distribution(torch.as_tensor(np.asarray(obs, dtype=np.float32))[None])
        mu, std = mu[0].double().numpy(), std[0].double().numpy()
        if deterministic:
            action = np.tanh(mu)
            return ActionSample(action, action, mu, np.zeros_like(mu), float("inf"))
        u = mu + std * rng.standard_normal(mu.shape)
        log_prob = float(squashed_log_prob(torch.from_numpy(u), torch.from_numpy(mu), torch.from_numpy(std)))
        action = np.tanh(u)
        return ActionSample(action, action, mu, std, log_prob)

    def act(self, obs: np.ndarray, rng: np.random.Generator, deterministic: bool = False) -> tuple[np.ndarray, float]:
        """``(action [A], log pi(action|obs))`` for the environment (``inf`` when deterministic)."""
        step = self.sample_bounded(obs, rng, deterministic)
        return step.executed, step.log_prob

    policy_id = "sac/squashed_gaussian"


class TwinCritic(nn.Module):
    """Two independent ``Q_j(s, a)`` networks."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: tuple[int, ...]):
        super().__init__()
        self.q1 = relu_mlp(obs_dim + act_dim, hidden, 1)
        self.q2 = relu_mlp(obs_dim + act_dim, hidden, 1)

    def forward(self, obs: torch.Tensor, actions: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``[B, obs_dim]``, ``[B, A]`` -> ``(Q_1 [B], Q_2 [B])``."""
        x = torch.cat([obs, actions], dim=-1)
        return self.q1(x).squeeze(-1), self.q2(x).squeeze(-1)


def soft_q_target(reward: torch.Tensor, done: torch.Tensor, next_q1: torch.Tensor, next_q2: torch.Tensor, next_log_prob: torch.Tensor,
                  alpha: torch.Tensor | float, discount: float) -> torch.Tensor:
    """``y = r + gamma (1 - d) [min(Q'_1, Q'_2) - alpha log pi(a'|s')]``; every input ``[B]`` -> ``[B]``."""
    return reward + discount * (1.0 - done) * (torch.minimum(next_q1, next_q2) - alpha * next_log_prob)


def critic_loss(q1: torch.Tensor, q2: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """``mean (Q_1 - y)^2 + mean (Q_2 - y)^2`` (``y`` carries no gradient)."""
    target = target.detach()
    return F.mse_loss(q1, target) + F.mse_loss(q2, target)


def actor_loss(log_prob: torch.Tensor, q1: torch.Tensor, q2: torch.Tensor, alpha: torch.Tensor | float) -> torch.Tensor:
    """``mean [alpha log pi(a~|s) - min(Q_1, Q_2)(s, a~)]``."""
    return (alpha * log_prob - torch.minimum(q1, q2)).mean()


def temperature_loss(log_alpha: torch.Tensor, log_prob: torch.Tensor, target_entropy: float) -> torch.Tensor:
    """``mean alpha (-log pi(a~|s) - H_target)`` with ``alpha = exp(log_alpha)`` and ``log pi`` held fixed.

    Its gradient in ``log alpha`` is ``alpha (H - H_target)``, with ``H`` the batch's entropy estimate: ``alpha`` falls
    while the policy is more random than the target and rises once it is less.
    """
    return (log_alpha.exp() * (-log_prob.detach() - target_entropy)).mean()


@dataclass
class ReplayBuffer:
    """Transitions ``(s, a, r, s', d)`` in preallocated arrays; ``r`` is the reward the agent learns from (PEBBLE
    overwrites it, :meth:`relabel`), ``true_reward`` the environment's, kept for the teacher and for the curves."""

    obs_dim: int
    act_dim: int
    capacity: int
    obs: np.ndarray = field(init=False)
    actions: np.ndarray = field(init=False)
    reward: np.ndarray = field(init=False)
    true_reward: np.ndarray = field(init=False)
    next_obs: np.ndarray = field(init=False)
    done: np.ndarray = field(init=False)
    size: int = field(init=False, default=0)

    def __post_init__(self) -> None:
        if self.capacity < 1:
            raise ValueError(f"capacity must be at least 1; got {self.capacity}.")
        self.obs = np.zeros((self.capacity, self.obs_dim), np.float32)
        self.actions = np.zeros((self.capacity, self.act_dim), np.float32)
        self.reward = np.zeros(self.capacity, np.float32)
        self.true_reward = np.zeros(self.capacity, np.float32)
        self.next_obs = np.zeros((self.capacity, self.obs_dim), np.float32)
        self.done = np.zeros(self.capacity, np.float32)

    def add(self, obs, action, reward: float, true_reward: float, next_obs, done: bool) -> None:
        """Append one transition (the buffer holds every step of a run: it does not wrap around)."""
        if self.size >= self.capacity:
            raise ValueError(f"the replay buffer is full ({self.capacity} transitions); give it a capacity of the run's steps.")
        i = self.size
        self.obs[i], self.actions[i], self.next_obs[i] = obs, action, next_obs
        self.reward[i], self.true_reward[i], self.done[i] = reward, true_reward, float(done)
        self.size += 1

    def sample(self, batch_size: int, rng: np.random.Generator) -> dict[str, torch.Tensor]:
        """A uniform minibatch (with replacement) as tensors: ``obs [B, obs_dim]``, ``actions``, ``reward [B]``, ``next_obs``, ``done``."""
        if self.size == 0:
            raise ValueError("the replay buffer is empty.")
        idx = rng.integers(0, self.size, size=batch_size)
        return {"obs": torch.from_numpy(self.obs[idx]), "actions": torch.from_numpy(self.actions[idx]),
                "reward": torch.from_numpy(self.reward[idx]), "next_obs": torch.from_numpy(self.next_obs[idx]),
                "done": torch.from_numpy(self.done[idx])}

    def relabel(self, reward_fn, chunk: int = 4096) -> None:
        """Overwrite every stored ``r`` with ``reward_fn(obs [N, obs_dim], actions [N, A]) -> [N]`` (PEBBLE, after each reward update)."""
        for start in range(0, self.size, chunk):
            stop = min(start + chunk, self.size)
            self.reward[start:stop] = np.asarray(reward_fn(self.obs[start:stop], self.actions[start:stop]), np.float32)


def orthogonal_init(module: nn.Module) -> None:
    """Orthogonal weights and zero biases for a linear layer (B-Pref's ``weight_init``); other modules are left alone."""
    if isinstance(module, nn.Linear):
        nn.init.orthogonal_(module.weight.data)
        if module.bias is not None:
            module.bias.data.fill_(0.0)


class SACAgent:
    """The actor, the twin critics and their targets, ``log alpha``, their optimisers, and one torch generator."""

    def __init__(self, obs_dim: int, act_dim: int, config: SACConfig, seed: int):
        self.config = config
        self.obs_dim, self.act_dim = obs_dim, act_dim
        torch.manual_seed(seed)  # the networks' initial weights; the sampling noise has its own generator below
        self.generator = torch.Generator().manual_seed(seed)
        self.actor = SquashedGaussianActor(obs_dim, act_dim, config.hidden, config.log_std_bounds)
        if config.orthogonal_init:
            self.actor.apply(orthogonal_init)
        self.target_entropy = -float(act_dim) if config.target_entropy is None else float(config.target_entropy)
        self.log_alpha = torch.tensor(math.log(config.init_temperature), requires_grad=True)
        self.actor_optimizer = torch.optim.Adam(self.actor.parameters(), lr=config.actor_lr, fused=True)
        self.alpha_optimizer = torch.optim.Adam([self.log_alpha], lr=config.alpha_lr, fused=True)
        self.reset_critic()

    def reset_critic(self) -> None:
        """Fresh critics and targets (PEBBLE resets them when it switches from exploration to the learned reward)."""
        self.critic = TwinCritic(self.obs_dim, self.act_dim, self.config.hidden)
        if self.config.orthogonal_init:
            self.critic.apply(orthogonal_init)
        self.critic_target = TwinCritic(self.obs_dim, self.act_dim, self.config.hidden)
        self.critic_target.load_state_dict(self.critic.state_dict())
        for p in self.critic_target.parameters():
            p.requires_grad_(False)
        self.critic_optimizer = torch.optim.Adam(self.critic.parameters(), lr=self.config.critic_lr, fused=True)
        self.updates = 0

    @property
    def alpha(self) -> torch.Tensor:
        return self.log_alpha.exp()

    def update(self, batch: dict[str, torch.Tensor], reward: torch.Tensor | None = None) -> dict[str, float]:
        """One SAC update on ``batch`` (from :meth:`ReplayBuffer.sample`); ``reward [B]`` replaces the batch's (PEBBLE's
        exploration phase passes its state-entropy reward). Returns the losses and ``alpha``."""
        cfg = self.config
        reward = batch["reward"] if reward is None else reward
        with torch.no_grad():
            next_action, next_log_prob = self.actor.sample(batch["next_obs"], self.generator)
            target = soft_q_target(reward, batch["done"], *self.critic_target(batch["next_obs"], next_action), next_log_prob,
                                   self.alpha, cfg.discount)
        q_loss = critic_loss(*self.critic(batch["obs"], batch["actions"]), target)
        self.critic_optimizer.zero_grad(set_to_none=True)
        q_loss.backward()
        self.critic_optimizer.step()

        action, log_prob = self.actor.sample(batch["obs"], self.generator)
        for p in self.critic.parameters():
            p.requires_grad_(False)  # the actor's loss must not move the critics
        pi_loss = actor_loss(log_prob, *self.critic(batch["obs"], action), self.alpha.detach())
        for p in self.critic.parameters():
            p.requires_grad_(True)
        self.actor_optimizer.zero_grad(set_to_none=True)
        pi_loss.backward()
        self.actor_optimizer.step()

        a_loss = temperature_loss(self.log_alpha, log_prob, self.target_entropy)
        self.alpha_optimizer.zero_grad(set_to_none=True)
        a_loss.backward()
        self.alpha_optimizer.step()

        self.updates += 1
        if self.updates % cfg.target_update_every == 0:
            with torch.no_grad():
                for p, p_target in zip(self.critic.parameters(), self.critic_target.parameters()):
                    p_target.lerp_(p, cfg.tau)
        return {"critic_loss": q_loss.item(), "actor_loss": pi_loss.item(), "alpha": self.alpha.item(), "entropy": -log_prob.mean().item()}
