"""Choosing action-noise levels that give a behaviour policy a target success rate.

The PPL experiments use a *homogeneous* dataset (one behaviour policy of about
50% success) and a *heterogeneous* one (a mix of about 20% and 50%). For a
scripted expert with Gaussian action noise, success falls as the noise grows;
we measure success on a grid of noise levels, make the curve monotone
(a running minimum, since sampling error can make it wiggle), and read off the
noise level where it crosses each target by linear interpolation. A fresh set
of episodes at the chosen level then checks the rate it actually gives.

Two families of behaviour policy, each with one level that sets its noise:

* ``gaussian``: the scripted expert plus Gaussian noise of std ``level``,
  clipped to the action box (notebooks 02, 03, 05);
* ``mixture``: the bounded uniform mixture of the PPL study (notebook 04),
  ``level`` being the probability ``eps`` of a uniform random action
  (:class:`labcore.sim.policies.UniformMixtureScriptedPolicy`, squashed-Gaussian std
  ``MIXTURE_STD``);
* ``mislocate``: the same bounded mixture whose distractor is the expert
  misjudging where the object and goal are (``distractor="mislocate"``),
  ``level`` being its probability ``eps``: mistakes that do not average out
  under behaviour cloning.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from labcore.sim.rollouts import PolicySpec, collection_jobs, run_jobs

FAMILIES = ("gaussian", "mixture", "mislocate")
MIXTURE_STD = 0.1
"""Pre-tanh std of the squashed Gaussian part of the ``mixture`` family."""


def behaviour_spec(family: str, level: float) -> PolicySpec:
    """The scripted behaviour policy of ``family`` at noise ``level``."""
    if family == "gaussian":
        return PolicySpec("scripted", float(level))
    if family == "mixture":
        return PolicySpec("mixture", MIXTURE_STD, epsilon=float(level))
    if family == "mislocate":
        return PolicySpec("mixture", MIXTURE_STD, epsilon=float(level), distractor="mislocate")
    raise ValueError(f"family must be one of {FAMILIES}; got {family!r}.")


def success_rate(env_id: str, noise_std: float, n_episodes: int, seed: int, workers: int | None = None, progress: bool = False,
                 max_episode_steps: int = 150, family: str = "gaussian") -> float:
    """Share of ``n_episodes`` noisy scripted episodes that succeed (``noise_std``: the family's level)."""
    jobs = collection_jobs(env_id, n_episodes, seed, max_episode_steps=max_episode_steps)
    episodes = run_jobs(jobs, [behaviour_spec(family, noise_std)], workers=workers, desc=f"noise {noise_std:g}", progress=progress)
    return float(np.mean([ep.succeeded for ep in episodes]))


def noise_for_target(noise_levels: np.ndarray, rates: np.ndarray, target: float) -> float:
    """Noise level where the (monotone) success curve crosses ``target``, by linear interpolation."""
    noise_levels, rates = np.asarray(noise_levels, float), np.asarray(rates, float)
    if noise_levels.ndim != 1 or noise_levels.shape != rates.shape or np.any(np.diff(noise_levels) <= 0):
        raise ValueError("noise_levels must be increasing and match rates in length.")
    monotone = np.minimum.accumulate(rates)
    if not (monotone[-1] <= target <= monotone[0]):
        raise ValueError(f"target {target} lies outside the measured success range [{monotone[-1]:.2f}, {monotone[0]:.2f}]; widen the grid.")
    # np.interp needs increasing x: interpolate noise as a function of (reversed) success
    return float(np.interp(target, monotone[::-1], noise_levels[::-1]))


@dataclass(frozen=True)
class Calibration:
    env_id: str
    noise_levels: list[float]
    rates: list[float]
    episodes_per_level: int
    targets: dict[str, float]
    """Target success rate -> chosen noise level."""
    verified: dict[str, float]
    """Target -> success rate measured again at the chosen level, on new episodes."""
    max_episode_steps: int = 150
    """Episode length used."""
    family: str = "gaussian"
    """Behaviour family (``FAMILIES``); its level is a Gaussian std or a uniform-action probability."""


def calibrate(env_id: str, targets: list[float], noise_levels: list[float], n_episodes: int, seed: int, workers: int | None = None,
              max_episode_steps: int = 150, family: str = "gaussian") -> Calibration:
    from labcore.core.progress import tqdm

    behaviour_spec(family, noise_levels[0])  # fail early on an unknown family
    rates = [success_rate(env_id, s, n_episodes, seed, workers, max_episode_steps=max_episode_steps, family=family)
             for s in tqdm(noise_levels, desc=f"calibrating {env_id}")]
    chosen = {f"{t:g}": noise_for_target(np.array(noise_levels), np.array(rates), t) for t in targets}
    verified = {k: success_rate(env_id, s, n_episodes, seed + 1, workers, max_episode_steps=max_episode_steps, family=family) for k, s in chosen.items()}
    return Calibration(env_id, list(map(float, noise_levels)), rates, n_episodes, chosen, verified, max_episode_steps, family)
