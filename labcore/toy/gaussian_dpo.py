"""Why DPO pushes a Gaussian policy's mean away from both samples (notebook 03).

One state, a one-dimensional Gaussian policy ``pi(a) = N(mu, sigma^2)`` with
``sigma`` fixed, a reference at ``mu_ref``, and one pair: ``a_w`` preferred to
``a_l``. The DPO margin is

``log pi(a_w) - log pi(a_l) = [(a_l - mu)^2 - (a_w - mu)^2] / (2 sigma^2) = (a_w - a_l)(2 mu - a_w - a_l) / (2 sigma^2)``,

linear in ``mu`` with slope ``(a_w - a_l)/sigma^2``: it grows without bound as
``mu`` runs off in the direction of ``a_w - a_l``, past both samples, while
``log pi(a_w) = -(a_w - mu)^2/(2 sigma^2) + const`` falls without bound. Nothing
in the loss stops it; DPOP's penalty on ``log pi_ref(a_w) - log pi(a_w)`` does.

The optimiser matters too. Adam divides the gradient by its running scale, so
a consistent gradient moves ``mu`` by about the learning rate per step however
small ``beta`` makes it, which is why a tiny ``beta`` does not slow the
collapse. :func:`dpo_gradient_descent_1d` offers plain gradient descent and a
scalar Adam. Plain numpy, so the whole trajectory is exact.
:func:`descend_1d_with_loss` runs the same problem through PyTorch's Adam with
any loss on the four log-probabilities, so that a student's own DPO or DPOP
(notebook 03's questions) can be watched doing the same thing.
"""

from __future__ import annotations

import numpy as np
from scipy.special import expit


def gaussian_logpdf(a: float | np.ndarray, mu: float | np.ndarray, sigma: float) -> np.ndarray:
    return -0.5 * ((np.asarray(a) - mu) / sigma) ** 2 - np.log(sigma) - 0.5 * np.log(2 * np.pi)


def dpo_margin_1d(mu: float | np.ndarray, a_w: float, a_l: float, sigma: float) -> np.ndarray:
    """``log pi(a_w) - log pi(a_l)`` for ``pi = N(mu, sigma^2)``: ``(a_w - a_l)(2 mu - a_w - a_l) / (2 sigma^2)``."""
    return (a_w - a_l) * (2 * np.asarray(mu) - a_w - a_l) / (2 * sigma**2)


def dpo_gradient_descent_1d(
    a_w: float, a_l: float, mu_ref: float, sigma: float, beta: float, lr: float, steps: int,
    dpop_lambda: float = 0.0, optimiser: str = "adam",
) -> dict[str, np.ndarray]:
    """Descend the DPO (or inside-DPOP) loss of one pair in ``mu``, with exact gradients.

    ``optimiser``: ``sgd`` (``mu -= lr g``) or ``adam`` (moments 0.9 / 0.999, as torch's defaults).

    Loss ``-log sigmoid(beta [margin(mu) - margin(mu_ref) - lam max(0, log pi_ref(a_w) - log pi(a_w))])``.
    Returns ``mu``, ``logp_w``, ``logp_l`` and ``loss`` per step, ``[steps + 1]`` each.
    """
    if optimiser not in ("sgd", "adam"):
        raise ValueError(f"optimiser must be 'sgd' or 'adam'; got {optimiser!r}.")
    mu, m1, m2 = float(mu_ref), 0.0, 0.0
    ref_w = gaussian_logpdf(a_w, mu_ref, sigma)
    out = {k: np.empty(steps + 1) for k in ("mu", "logp_w", "logp_l", "loss")}
    for k in range(steps + 1):
        logp_w = gaussian_logpdf(a_w, mu, sigma)
        shortfall = max(0.0, ref_w - logp_w)
        z = beta * (dpo_margin_1d(mu, a_w, a_l, sigma) - dpo_margin_1d(mu_ref, a_w, a_l, sigma) - dpop_lambda * shortfall)
        out["mu"][k], out["logp_w"][k], out["logp_l"][k] = mu, logp_w, gaussian_logpdf(a_l, mu, sigma)
        out["loss"][k] = np.logaddexp(0.0, -z)
        dmargin = (a_w - a_l) / sigma**2
        dlogp_w = (a_w - mu) / sigma**2
        dz = beta * (dmargin + (dpop_lambda * dlogp_w if shortfall > 0 else 0.0))
        grad = -(1 - expit(z)) * dz
        if optimiser == "sgd":
            mu -= lr * grad
        else:
            m1 = 0.9 * m1 + 0.1 * grad
            m2 = 0.999 * m2 + 0.001 * grad**2
            mu -= lr * (m1 / (1 - 0.9 ** (k + 1))) / (np.sqrt(m2 / (1 - 0.999 ** (k + 1))) + 1e-8)
    return out


def descend_1d_with_loss(loss_fn, a_w: float, a_l: float, mu_ref: float, sigma: float, lr: float, steps: int) -> dict[str, np.ndarray]:
    """PyTorch Adam on ``mu`` for one pair, with ``loss_fn(logp_w, logp_l, ref_w, ref_l) -> [1]`` (tensors of shape ``[1]``).

    Returns ``mu``, ``logp_w``, ``logp_l`` and ``loss`` per step, ``[steps + 1]`` each, as
    :func:`dpo_gradient_descent_1d` does.
    """
    import torch

    mu = torch.tensor([float(mu_ref)], dtype=torch.float64, requires_grad=True)
    optimiser = torch.optim.Adam([mu], lr=lr)
    a = torch.tensor([a_w, a_l], dtype=torch.float64)

    def logpdf(x, m):
        return -0.5 * ((x - m) / sigma) ** 2 - np.log(sigma) - 0.5 * np.log(2 * np.pi)

    ref_w, ref_l = logpdf(a[:1], float(mu_ref)), logpdf(a[1:], float(mu_ref))
    out = {k: np.empty(steps + 1) for k in ("mu", "logp_w", "logp_l", "loss")}
    for k in range(steps + 1):
        logp_w, logp_l = logpdf(a[:1], mu), logpdf(a[1:], mu)
        loss = loss_fn(logp_w, logp_l, ref_w, ref_l).sum()
        out["mu"][k], out["logp_w"][k], out["logp_l"][k], out["loss"][k] = mu.item(), logp_w.item(), logp_l.item(), loss.item()
        if k < steps:
            optimiser.zero_grad()
            loss.backward()
            optimiser.step()
    return out
