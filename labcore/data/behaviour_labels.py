"""The policy label as a distribution: what PPL's exact KL needs from each behaviour policy (notebook 04).

PPL's score subtracts, at the states that follow each step, ``KL(mu_sigma(.|s) || pi_theta(.|s))``: the KL of the
segment's behaviour policy (its *label*) from the learned policy. Both learned policy classes of the lab have a
log-density of the form

    ``log pi(a|s) = g_theta(phi(a)) + j(a)``,  ``g_theta(x) = log N(x; c_theta(s), diag(s^2)) [- log mass_theta(s)]``,

with ``phi`` the identity (truncated Gaussian, centre ``tanh mu``, minus the log of its mass in the box) or ``atanh``
(squashed Gaussian, centre ``mu``, ``j(a) = -sum_i log(1 - a_i^2)``). ``g_theta`` is quadratic in ``phi(a)``, so

    ``KL(mu || pi) = -E_mu[g_theta(phi(a))] + E_mu[log mu(a) - j(a)]``

needs from the label only, per step, the first two moments of ``phi(a)`` per action dimension (the first term, the
one that depends on ``theta``) and one number that does not depend on ``theta`` at all (the second, a negative
entropy). The lab's behaviour policies (:class:`labcore.sim.policies.UniformMixtureScriptedPolicy`) are two-part
mixtures at every state: with probability ``1 - eps`` a squashed Gaussian ``tanh(u)``, ``u ~ N(m_E(s), sd^2)``, around
the expert, with probability ``eps`` the distractor (a uniform action, or another squashed Gaussian around a
reversed or mislocated expert). Their moments are exact:

* squashed Gaussian, ``phi = atanh``: ``E[u] = m``, ``E[u^2] = m^2 + sd^2``; ``phi = identity``: ``E[tanh u]`` and
  ``E[tanh^2 u]`` by Gauss-Hermite quadrature (:data:`QUADRATURE_NODES` nodes, exact to rounding for ``sd = 0.1``);
* uniform on ``[-1, 1]``, ``phi = identity``: ``0`` and ``1/3``; ``phi = atanh``: ``0`` and ``pi^2 / 12``
  (``int_0^1 atanh(x)^2 dx``).

The negative entropy of a mixture has no closed form; it is estimated once per step by Monte Carlo with
:data:`ENTROPY_SAMPLES` fresh samples from the label and a fixed seed (its standard error is returned with it). It
is a constant of the parameters, so its error moves no gradient.

Written here because no library offers moments of these squashed mixtures; the quadrature nodes come from numpy.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

QUADRATURE_NODES = 48
"""Gauss-Hermite nodes for the moments of ``tanh(u)`` under a Gaussian ``u``."""
ENTROPY_SAMPLES = 128
"""Fresh label samples per step for the Monte-Carlo negative entropy."""
PHIS = ("identity", "atanh")
UNIFORM_MOMENTS = {"identity": (0.0, 1.0 / 3.0), "atanh": (0.0, math.pi**2 / 12)}
"""``(E[phi(a)], E[phi(a)^2])`` of one dimension of the uniform action on ``[-1, 1]``."""
_EDGE = 1 - 1e-12


def phi_of(policy_config) -> str:
    """The statistic ``phi`` of a learned policy class (a :class:`labcore.sim.models.GaussianMLPConfig`): ``atanh`` when
    squashed, else ``identity`` (truncated and plain Gaussians)."""
    return "atanh" if policy_config.squash else "identity"


@dataclass(frozen=True)
class StepLabels:
    """The label of every step, as the two parts of a mixture; ``N`` steps, ``d`` action dimensions."""

    expert_mean: np.ndarray
    """Pre-tanh mean of the expert component, ``[N, d]``."""
    distractor_mean: np.ndarray | None
    """Pre-tanh mean of a squashed-Gaussian distractor, ``[N, d]``; ``None`` for the uniform distractor."""
    epsilon: np.ndarray
    """Weight of the distractor, ``[N]``."""
    std: float
    """Pre-tanh std of the squashed Gaussians."""


def tanh_moments(mean: np.ndarray, std: float, nodes: int = QUADRATURE_NODES) -> tuple[np.ndarray, np.ndarray]:
    """``(E[tanh u], E[tanh(u)^2])`` for ``u ~ N(mean, std^2)`` elementwise, by Gauss-Hermite quadrature."""
    x, w = np.polynomial.hermite_e.hermegauss(nodes)
    w = w / w.sum()
    t = np.tanh(np.asarray(mean, float)[..., None] + std * x)
    return t @ w, (t * t) @ w


def squashed_gaussian_moments(mean: np.ndarray, std: float, phi: str) -> tuple[np.ndarray, np.ndarray]:
    """``(E[phi(a)], E[phi(a)^2])`` for ``a = tanh(u)``, ``u ~ N(mean, std^2)``, elementwise."""
    mean = np.asarray(mean, float)
    if phi == "atanh":
        return mean, mean**2 + std**2
    if phi == "identity":
        return tanh_moments(mean, std)
    raise ValueError(f"phi must be one of {PHIS}; got {phi!r}.")


def label_moments(labels: StepLabels, phi: str) -> tuple[np.ndarray, np.ndarray]:
    """``(E_mu[phi(a)], E_mu[phi(a)^2])`` per step and dimension, ``[N, d]`` each: the mixture of its two parts."""
    m1, m2 = squashed_gaussian_moments(labels.expert_mean, labels.std, phi)
    if labels.distractor_mean is None:
        d1, d2 = (np.full_like(m1, v) for v in UNIFORM_MOMENTS[phi])
    else:
        d1, d2 = squashed_gaussian_moments(labels.distractor_mean, labels.std, phi)
    eps = labels.epsilon[:, None]
    return eps * d1 + (1 - eps) * m1, eps * d2 + (1 - eps) * m2


def _log_squashed(a: np.ndarray, mean: np.ndarray, std: float) -> np.ndarray:
    u = np.arctanh(a)
    return (-0.5 * ((u - mean) / std) ** 2 - math.log(std) - 0.5 * math.log(2 * math.pi) - np.log1p(-a * a)).sum(-1)


def label_log_density(labels: StepLabels, a: np.ndarray) -> np.ndarray:
    """``log mu(a | s)`` of actions ``a [N, M, d]`` (``M`` per step) under each step's label, ``[N, M]``."""
    with np.errstate(divide="ignore"):  # a weight of 0 is a log-weight of -inf, which logaddexp handles
        log_expert, log_other = np.log1p(-labels.epsilon)[:, None], np.log(labels.epsilon)[:, None]
    expert = log_expert + _log_squashed(a, labels.expert_mean[:, None], labels.std)
    if labels.distractor_mean is None:
        other = log_other - a.shape[-1] * math.log(2.0) + np.zeros(a.shape[:-1])
    else:
        other = log_other + _log_squashed(a, labels.distractor_mean[:, None], labels.std)
    return np.logaddexp(other, expert)


def _component(labels: StepLabels, which: str, samples: int, rng: np.random.Generator) -> np.ndarray:
    """``samples`` draws from one part of each step's label (``expert`` or ``distractor``), ``[N, samples, d]``."""
    n, d = labels.expert_mean.shape
    if which == "distractor" and labels.distractor_mean is None:
        return np.clip(rng.uniform(-1.0, 1.0, (n, samples, d)), -_EDGE, _EDGE)
    mean = labels.expert_mean if which == "expert" else labels.distractor_mean
    return np.clip(np.tanh(mean[:, None] + labels.std * rng.standard_normal((n, samples, d))), -_EDGE, _EDGE)


def sample_labels(labels: StepLabels, samples: int, rng: np.random.Generator) -> np.ndarray:
    """``samples`` fresh actions from each step's label, ``[N, samples, d]`` (strictly inside the box)."""
    pick = rng.random((len(labels.epsilon), samples)) < labels.epsilon[:, None]
    expert, other = _component(labels, "expert", samples, rng), _component(labels, "distractor", samples, rng)
    return np.where(pick[..., None], other, expert)


def label_neg_entropy(labels: StepLabels, phi: str, samples: int = ENTROPY_SAMPLES, seed: int = 0,
                      chunk: int = 4096) -> tuple[np.ndarray, np.ndarray]:
    """``E_mu[log mu(a) - j(a)]`` per step by Monte Carlo, with its standard error: ``([N], [N])``.

    ``j(a) = -sum_i log(1 - a_i^2)`` for ``phi = atanh`` (the squashed policy's Jacobian), 0 for ``identity``.
    Stratified over the mixture's two parts (``samples`` draws from each, weighted ``1 - eps`` and ``eps``), which
    removes the variance of choosing the part.
    """
    if phi not in PHIS:
        raise ValueError(f"phi must be one of {PHIS}; got {phi!r}.")
    rng = np.random.default_rng([seed, 11])
    n = len(labels.epsilon)
    value, error = np.empty(n), np.empty(n)
    for lo in range(0, n, chunk):
        part = StepLabels(labels.expert_mean[lo:lo + chunk], None if labels.distractor_mean is None else labels.distractor_mean[lo:lo + chunk],
                          labels.epsilon[lo:lo + chunk], labels.std)
        mean, var = 0.0, 0.0
        for which, weight in (("expert", 1 - part.epsilon), ("distractor", part.epsilon)):
            a = _component(part, which, samples, rng)
            x = label_log_density(part, a)
            if phi == "atanh":
                x = x + np.log1p(-a * a).sum(-1)
            mean = mean + weight * x.mean(-1)
            var = var + weight**2 * x.var(-1, ddof=1) / samples
        value[lo:lo + chunk], error[lo:lo + chunk] = mean, np.sqrt(var)
    return value, error


def episode_labels(episodes) -> list[StepLabels]:
    """Each episode's :class:`StepLabels`, rebuilt from its behaviour policy (``policy_id``) and stored observations.

    Only the lab's mixture behaviour policies carry an exact label of this form; any other episode is refused.
    """
    from labcore.sim.policies import reversed_motion, mislocated, mixture_policy_of

    policies: dict = {}
    out = []
    for ep in episodes:
        if not str(ep.policy_id).startswith("mixture/"):
            raise ValueError(f"episode {ep.episode_id} was recorded by {ep.policy_id!r}: PPL's exact KL needs the lab's mixture behaviour "
                             "policies (labcore.sim.policies.UniformMixtureScriptedPolicy); collect the data with PolicySpec('mixture', ...).")
        if ep.policy_id not in policies:
            policies[ep.policy_id] = mixture_policy_of(ep.policy_id)
        policy = policies[ep.policy_id]
        mean = np.asarray(ep.action_mean, float)
        if policy.distractor == "uniform":
            other = None
        elif policy.distractor == "reverse":
            other = reversed_motion(mean.copy())
        else:
            other = np.stack([policy.pre_tanh_mean(mislocated(o, policy.mislocation)) for o in ep.observations[:-1]])
        out.append(StepLabels(mean, other, np.full(len(mean), policy.epsilon), policy.noise_std))
    return out


def with_labels(data, episodes, phi: str, samples: int = ENTROPY_SAMPLES, seed: int = 0):
    """``data`` (:class:`labcore.learn.pair_training.EpisodeTensors` of ``episodes``) with the label fields PPL's exact KL reads:
    ``label_phi_mean``, ``label_phi_second`` ``[N, T, d]``, ``label_neg_entropy`` ``[N, T]`` and ``label_phi``.

    Also returns the largest standard error of the Monte-Carlo negative entropies, ``(data, max_error)``.
    """
    import torch

    if len(episodes) != data.obs.shape[0]:
        raise ValueError(f"data holds {data.obs.shape[0]} episodes, the list {len(episodes)}: pass the episodes the tensors were made from.")
    N, T, d = data.actions.shape
    m1, m2, neg = np.zeros((N, T, d)), np.zeros((N, T, d)), np.zeros((N, T))
    worst = 0.0
    for i, labels in enumerate(episode_labels(episodes)):
        n = len(labels.epsilon)
        m1[i, :n], m2[i, :n] = label_moments(labels, phi)
        neg[i, :n], err = label_neg_entropy(labels, phi, samples, seed=seed * 100_003 + i)
        worst = max(worst, float(err.max()))
    f = lambda x: torch.as_tensor(x, dtype=torch.float32)  # noqa: E731
    return replace(data, label_phi_mean=f(m1), label_phi_second=f(m2), label_neg_entropy=f(neg), label_phi=phi), worst
