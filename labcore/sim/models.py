"""The reference policy class shared by every objective: a Gaussian MLP.

``obs -> Linear -> LayerNorm -> ReLU -> Linear -> LayerNorm -> ReLU -> Linear -> mean``
(39-256-256-4 on Meta-World), with a state-independent log standard deviation
that is either fixed (a buffer) or learned (a parameter). The mean head is
linear, without tanh, as in the course report: the mean may leave the action box,
and the simulator receives the clipped action.

Two bounded variants (notebook 04's PPL study), whose actions always lie
inside the box ``[-1, 1]^d`` and whose :meth:`GaussianMLPPolicy.log_prob` is
the exact density of the executed action:

* ``squash=True``: a **squashed Gaussian**, ``a = tanh(u)``, ``u ~ N(mu(s), s^2)``,
  density ``log N(atanh a; mu, s^2) - sum_i log(1 - a_i^2)``;
* ``truncate=True``: a **truncated Gaussian** on the box around the bounded
  mean ``m = tanh(mu(s))``, density
  ``sum_i [log N(a_i; m_i, s^2) - log(Phi((1 - m_i)/s) - Phi((-1 - m_i)/s))]``.
  Its log-density stays within a few nats for any action in the box, where
  the squashed Gaussian's ``atanh`` sends actions near the limits (uniform
  random ones included) to very large values that dominate every gradient.

Both act deterministically with ``tanh(mu(s))``.

Log-probabilities are returned per step, ``[batch, T]``; reducing them to a
trajectory score is an explicit choice (:func:`reduce_steps`, ``sum`` or
``mean``) because it changes DPO's behaviour a great deal.

Checkpoints are single files written atomically (temporary file, then rename)
holding the weights, the config and the library version.
"""

from __future__ import annotations

import math
import os
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

import labcore
from labcore.core.atomic import atomic_path

CHECKPOINT_FORMAT = "labcore.gaussian_mlp/1"


@dataclass(frozen=True)
class GaussianMLPConfig:
    """Architecture of :class:`GaussianMLPPolicy`."""

    obs_dim: int = 39
    """Observation size (39 on Meta-World)."""
    act_dim: int = 4
    """Action size (4 on Meta-World)."""
    hidden: tuple[int, ...] = (256, 256)
    """Hidden layer widths, each followed by LayerNorm and ReLU."""
    init_log_std: float = -1.0
    """Initial (or fixed) log standard deviation of every action dimension."""
    learn_log_std: bool = False
    """Train the log std (a parameter) or keep it fixed (a buffer)."""
    squash: bool = False
    """A squashed Gaussian (``tanh`` of the Gaussian sample; bounded actions, exact density) instead of a clipped one."""
    truncate: bool = False
    """A Gaussian truncated to the action box around ``tanh(mu(s))`` (bounded actions, exact density)."""

    def __post_init__(self) -> None:
        if self.squash and self.truncate:
            raise ValueError("choose one bounded policy: squash or truncate, not both.")

    @property
    def bounded(self) -> bool:
        return self.squash or self.truncate


ATANH_LIMIT = 1 - 1e-6
"""Actions are clamped to ``[-ATANH_LIMIT, ATANH_LIMIT]`` before ``atanh`` in float32 (1 - 1e-6 is about 17 float32 steps below 1)."""


def layernorm_mlp(in_dim: int, hidden: tuple[int, ...], out_dim: int) -> nn.Sequential:
    """``Linear -> LayerNorm -> ReLU`` per hidden width, then a linear head: the lab's one MLP shape."""
    layers: list[nn.Module] = []
    width = in_dim
    for h in hidden:
        layers += [nn.Linear(width, h), nn.LayerNorm(h), nn.ReLU()]
        width = h
    layers.append(nn.Linear(width, out_dim))
    return nn.Sequential(*layers)


def inference_forward(net: nn.Sequential, x: torch.Tensor) -> torch.Tensor:
    """``net(x)`` for a :func:`layernorm_mlp`, calling the layers' functional forms directly.

    The same kernels on the same arguments as ``net(x)``, so the same bits (tested), without a module call per layer:
    a rollout calls the policy once per step on a handful of rows, where those calls cost as much as the arithmetic.
    """
    for layer in net:
        if type(layer) is nn.Linear:
            x = F.linear(x, layer.weight, layer.bias)
        elif type(layer) is nn.LayerNorm:
            x = F.layer_norm(x, layer.normalized_shape, layer.weight, layer.bias, layer.eps)
        elif type(layer) is nn.ReLU:
            x = F.relu(x)
        else:  # any other layer: its own forward
            x = layer(x)
    return x


def gaussian_cross_entropy_from_moments(mean: torch.Tensor, std: torch.Tensor, m1: torch.Tensor, m2: torch.Tensor) -> torch.Tensor:
    """``-E_{x~p}[log N(x; mean, diag(std^2))]`` from the first two moments of ``p`` per dimension; ``[..., d]`` -> ``[...]``.

    ``sum_i [log std_i + log(2 pi) / 2 + (m2_i - 2 m1_i mean_i + mean_i^2) / (2 std_i^2)]`` with ``m1 = E_p[x]`` and
    ``m2 = E_p[x^2]``: a Gaussian log-density is quadratic in ``x``, so its expectation under *any* ``p`` needs only
    these two moments. Exact, and differentiable in ``mean`` and ``std``; a Dirac ``p`` at ``x`` (``m1 = x``,
    ``m2 = x^2``) gives ``-log N(x; mean, std^2)``.
    """
    return (torch.log(std) + 0.5 * math.log(2 * math.pi) + (m2 - 2 * m1 * mean + mean.pow(2)) / (2 * std.pow(2))).sum(-1)


class GaussianMLPPolicy(nn.Module):
    """``pi_theta(a|s) = N(a; mu_theta(s), diag(exp(2 log_std)))``."""

    def __init__(self, config: GaussianMLPConfig = GaussianMLPConfig()):
        super().__init__()
        self.config = config
        self.mean_net = layernorm_mlp(config.obs_dim, config.hidden, config.act_dim)
        log_std = torch.full((config.act_dim,), float(config.init_log_std))
        if config.learn_log_std:
            self.log_std = nn.Parameter(log_std)
        else:
            self.register_buffer("log_std", log_std)

    def _check_obs(self, obs: torch.Tensor) -> None:
        if obs.shape[-1] != self.config.obs_dim:
            raise ValueError(f"observations must end in obs_dim = {self.config.obs_dim}; got shape {tuple(obs.shape)}.")

    def mean(self, obs: torch.Tensor) -> torch.Tensor:
        """``obs: [..., obs_dim]`` -> ``mu: [..., act_dim]``."""
        self._check_obs(obs)
        return self.mean_net(obs)

    def log_prob(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """Per-step ``log pi(a_t|s_t)``: ``obs [..., obs_dim]``, ``actions [..., act_dim]`` -> ``[...]`` (e.g. ``[batch, T]``)."""
        self._check_obs(obs)
        if actions.shape[-1] != self.config.act_dim or actions.shape[:-1] != obs.shape[:-1]:
            raise ValueError(f"actions {tuple(actions.shape)} must match observations {tuple(obs.shape)} with act_dim = {self.config.act_dim}.")
        return self.log_prob_given_mean(self.mean(obs), actions)

    def log_prob_given_mean(self, mu: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """``log N(a; mu, exp(log_std)^2)`` summed over actions, for a mean already computed (saves a forward pass).

        Squashed: ``log N(atanh a; mu, s^2) - sum_i log(1 - a_i^2)``, with ``mu`` the pre-tanh mean;
        truncated: the Gaussian around ``tanh(mu)`` divided by its mass inside the box (module docstring).
        """
        if self.config.squash:
            actions = actions.clamp(-ATANH_LIMIT, ATANH_LIMIT)
            jacobian = torch.log1p(-actions.pow(2)).sum(-1)
            return self._gaussian(mu, torch.atanh(actions)) - jacobian
        if self.config.truncate:
            m, std = torch.tanh(mu), torch.exp(self.log_std)
            mass = torch.special.ndtr((1 - m) / std) - torch.special.ndtr((-1 - m) / std)
            return self._gaussian(m, actions) - torch.log(mass).sum(-1)
        return self._gaussian(mu, actions)

    def label_cross_entropy(self, mu: torch.Tensor, phi_mean: torch.Tensor, phi_second: torch.Tensor) -> torch.Tensor:
        """``-E_{a~mu_sigma}[g_theta(phi(a))]``, the parameter-dependent part of ``-E[log pi(a|s)]`` under a label ``mu_sigma``.

        ``log pi(a|s) = g_theta(phi(a)) + j(a)`` with ``g_theta`` a Gaussian log-density in ``phi(a)`` (``atanh a`` for
        the squashed policy, ``a`` otherwise; the truncated policy also subtracts its log-mass), so this needs only the
        label's moments ``phi_mean = E[phi(a)]`` and ``phi_second = E[phi(a)^2]`` (:mod:`labcore.data.behaviour_labels`);
        ``mu: [..., act_dim]`` (the mean network's output), moments ``[..., act_dim]`` -> ``[...]``. A Dirac label at
        ``a`` gives ``-log pi(a) + j(a)``. Exact; see :func:`gaussian_cross_entropy_from_moments`.
        """
        std = torch.exp(self.log_std).expand_as(mu)
        if self.config.truncate:
            m = torch.tanh(mu)
            mass = torch.special.ndtr((1 - m) / std) - torch.special.ndtr((-1 - m) / std)
            return gaussian_cross_entropy_from_moments(m, std, phi_mean, phi_second) + torch.log(mass).sum(-1)
        return gaussian_cross_entropy_from_moments(mu, std, phi_mean, phi_second)

    def _gaussian(self, mu: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        z = (x - mu) * torch.exp(-self.log_std)
        return (-0.5 * z.pow(2) - self.log_std - 0.5 * math.log(2 * math.pi)).sum(-1)

    def action_distribution(self, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Behaviour-policy interface (numpy in, numpy out) used by rollouts (unbounded policies)."""
        with torch.inference_mode():
            x = torch.from_numpy(np.array(obs, dtype=np.float32))  # one copy and cast, no tensor-construction path
            self._check_obs(x)
            mu = inference_forward(self.mean_net, x)
            std = torch.exp(self.log_std).numpy().astype(np.float64)
        mu = mu.numpy().astype(np.float64)
        return mu, np.broadcast_to(std, mu.shape).copy()

    @property
    def policy_id(self) -> str:
        return f"gaussian_mlp/{getattr(self, '_source', 'in-memory')}"


class BoundedGaussianMLPPolicy(GaussianMLPPolicy):
    """A squashed or truncated Gaussian MLP (see the module docstring): bounded actions with an exact density.

    Rollouts call :meth:`sample_bounded` (see :func:`labcore.sim.policies.sample_action`); the executed
    action is the sample itself and ``log_prob`` is its density.
    """

    def __init__(self, config: GaussianMLPConfig = GaussianMLPConfig(squash=True)):
        if not config.bounded:
            raise ValueError("BoundedGaussianMLPPolicy needs a config with squash=True or truncate=True; use policy_from_config.")
        super().__init__(config)

    @torch.no_grad()
    def sample_bounded(self, obs: np.ndarray, rng: np.random.Generator, deterministic: bool = False):
        """One action with its policy-label fields (pre-tanh mean and std, exact log-density)."""
        from labcore.sim.policies import ActionSample, squashed_gaussian_log_density, truncated_gaussian_log_density

        mean = self.mean(torch.as_tensor(np.asarray(obs), dtype=torch.float32)).numpy().astype(np.float64)
        std = np.exp(self.log_std.detach().numpy().astype(np.float64)) * np.ones_like(mean)
        if deterministic:
            action = np.tanh(mean)
            return ActionSample(action, action, mean, np.zeros_like(mean), float("inf"))
        if self.config.truncate:
            from scipy.special import ndtr, ndtri

            m = np.tanh(mean)
            low, high = ndtr((-1 - m) / std), ndtr((1 - m) / std)
            action = np.clip(m + std * ndtri(low + (high - low) * rng.random(mean.shape)), -1 + 1e-12, 1 - 1e-12)
            return ActionSample(action, action, mean, std, float(truncated_gaussian_log_density(action, m, std)))
        action = np.clip(np.tanh(mean + std * rng.standard_normal(mean.shape)), -1 + 1e-12, 1 - 1e-12)
        return ActionSample(action, action, mean, std, float(squashed_gaussian_log_density(action, mean, std)))


def policy_from_config(config: GaussianMLPConfig) -> GaussianMLPPolicy:
    """A fresh policy of the class the config describes (bounded or not)."""
    return BoundedGaussianMLPPolicy(config) if config.bounded else GaussianMLPPolicy(config)


def reduce_steps(logp: torch.Tensor, reduction: Literal["sum", "mean"], mask: torch.Tensor | None = None) -> torch.Tensor:
    """Trajectory log-probability from per-step values: ``logp [batch, T]`` -> ``[batch]``.

    ``sum`` gives ``log pi(tau) = sum_t log pi(a_t|s_t)``; ``mean`` divides by
    the number of (unmasked) steps, as the course report's DPO did.
    """
    if logp.ndim != 2:
        raise ValueError(f"logp must be [batch, T]; got shape {tuple(logp.shape)}.")
    if mask is None:
        mask = torch.ones_like(logp)
    total = (logp * mask).sum(-1)
    if reduction == "sum":
        return total
    if reduction == "mean":
        return total / mask.sum(-1).clamp_min(1)
    raise ValueError(f"reduction must be 'sum' or 'mean'; got {reduction!r}.")


def atomic_torch_save(obj, path: str | os.PathLike) -> Path:
    """``torch.save`` through a temporary file and a rename: never a half-written checkpoint."""
    with atomic_path(path) as tmp:
        torch.save(obj, tmp)
    return Path(path)


def save_policy(policy: GaussianMLPPolicy, path: str | os.PathLike, training: dict | None = None) -> Path:
    """Write a checkpoint: format tag, library version, architecture, weights, and the training config."""
    return atomic_torch_save(
        {
            "format": CHECKPOINT_FORMAT,
            "labcore_version": labcore.__version__,
            "config": asdict(policy.config),
            "state_dict": policy.state_dict(),
            "training": training or {},
        },
        path,
    )


def load_policy(path: str | os.PathLike) -> GaussianMLPPolicy:
    """Read a checkpoint written by :func:`save_policy`."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no checkpoint at {path}; train one with labcore.learn.bc or pass 'scripted'.")
    try:
        # weights_only: a checkpoint holds tensors, numbers, strings, lists and dicts; anything else (a pickled
        # callable in a file someone sent) is refused before it can run
        blob = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # noqa: BLE001 - torch raises UnpicklingError, RuntimeError or EOFError by case
        raise ValueError(f"{path} is not a labcore policy checkpoint, or holds objects other than tensors and plain data "
                         f"({type(err).__name__}); it was not loaded. Train or export it with labcore.sim.models.save_policy.") from None
    if not isinstance(blob, dict) or not isinstance(blob.get("format"), str) or not blob["format"].startswith("labcore"):
        raise ValueError(f"{path} is not a labcore policy checkpoint (expected format {CHECKPOINT_FORMAT!r}); it was not loaded.")
    if blob["format"] != CHECKPOINT_FORMAT:
        raise ValueError(f"{path} is a checkpoint of format {blob['format']!r} (labcore {blob.get('labcore_version', '?')}); this labcore "
                         f"{labcore.__version__} reads {CHECKPOINT_FORMAT!r}. Retrain it, or load it with the labcore version that wrote it.")
    try:
        config = dict(blob["config"])
        config["hidden"] = tuple(config["hidden"])
        policy = policy_from_config(GaussianMLPConfig(**config))
        policy.load_state_dict(blob["state_dict"])
    except (KeyError, TypeError, ValueError, RuntimeError) as err:  # missing fields, unknown config keys, wrong tensor shapes
        raise ValueError(f"{path} claims format {CHECKPOINT_FORMAT!r} but its contents do not fit it ({type(err).__name__}: "
                         f"{str(err)[:200]}); the file is damaged: retrain it or ask for a fresh copy.") from None
    policy.eval()
    policy._source = path.name
    return policy
