"""Behaviour policies with policy labels: every action comes with its exact log-density.

A behaviour policy maps an observation to a diagonal Gaussian ``N(mean, std^2)``
over actions. The lab samples the action from it, records the sample *before*
clipping (so the stored log-density is exactly that of the recorded action),
and sends ``clip(a, low, high)`` to the simulator. ``std = 0`` is a
deterministic policy: its sample is the mean and its density a Dirac delta, so
the stored log-density is ``+inf``.

Policies here are numpy-only; the learned torch policy lives in
:mod:`labcore.models` and offers the same ``action_distribution`` method.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

LOG_2PI = float(np.log(2 * np.pi))


class BehaviourPolicy(Protocol):
    """Anything that gives a Gaussian action distribution for an observation."""

    policy_id: str

    def action_distribution(self, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``obs: [obs_dim]`` -> ``(mean [act_dim], std [act_dim])``."""


def gaussian_log_density(action: np.ndarray, mean: np.ndarray, std: np.ndarray) -> np.ndarray:
    """``log N(a; mean, diag(std^2)) = -1/2 sum_i [((a_i - m_i)/s_i)^2 + 2 log s_i + log 2 pi]`` over the last axis.

    Entries with ``std == 0`` give ``+inf`` where ``a == mean`` (a Dirac delta), ``-inf`` elsewhere.
    """
    action, mean, std = np.broadcast_arrays(np.asarray(action, float), np.asarray(mean, float), np.asarray(std, float))
    if np.any(std < 0) or not np.all(np.isfinite(std)):
        raise ValueError("std must be finite and non-negative.")
    deterministic = std == 0
    safe = np.where(deterministic, 1.0, std)
    per_dim = np.where(deterministic, 0.0, -0.5 * (((action - mean) / safe) ** 2 + 2 * np.log(safe) + LOG_2PI))
    total = per_dim.sum(axis=-1)
    # a Dirac factor contributes +inf at its mean and -inf (zero density) anywhere else
    missed = np.any(deterministic & (action != mean), axis=-1)
    hit = np.any(deterministic, axis=-1) & ~missed
    return np.where(missed, -np.inf, np.where(hit, np.inf, total))


@dataclass(frozen=True)
class ActionSample:
    """One step's action and its policy label fields."""

    sampled: np.ndarray
    """The Gaussian sample, before clipping, ``[act_dim]``."""
    executed: np.ndarray
    """What the simulator received, ``clip(sampled, low, high)``, ``[act_dim]``."""
    mean: np.ndarray
    """Gaussian mean, ``[act_dim]``."""
    std: np.ndarray
    """Gaussian standard deviation, ``[act_dim]``."""
    log_prob: float
    """``log N(sampled; mean, std^2)``."""


def sample_action(
    policy: BehaviourPolicy, obs: np.ndarray, rng: np.random.Generator, low: np.ndarray, high: np.ndarray, deterministic: bool = False
) -> ActionSample:
    """Draw an action from ``policy`` with ``rng`` (or take the mean when ``deterministic``)."""
    mean, std = policy.action_distribution(obs)
    mean = np.asarray(mean, dtype=np.float64)
    std = np.broadcast_to(np.asarray(std, dtype=np.float64), mean.shape)
    if not np.all(np.isfinite(mean)):
        raise FloatingPointError(f"policy {policy.policy_id!r} produced a non-finite action mean {mean}.")
    if deterministic:
        std = np.zeros_like(mean)
    sampled = mean + std * rng.standard_normal(mean.shape)
    return ActionSample(
        sampled=sampled, executed=np.clip(sampled, low, high), mean=mean, std=std.copy(),
        log_prob=float(gaussian_log_density(sampled, mean, std)),
    )


class NoisyScriptedPolicy:
    """Meta-World's scripted expert for a task, with Gaussian action noise of known scale."""

    def __init__(self, task: str, noise_std: float):
        if not np.isfinite(noise_std) or noise_std < 0:
            raise ValueError(f"noise_std must be a finite number >= 0; got {noise_std}.")
        from metaworld.policies import ENV_POLICY_MAP

        if task not in ENV_POLICY_MAP:
            raise ValueError(f"Meta-World has no scripted policy for {task!r}; tasks with one: {sorted(ENV_POLICY_MAP)}.")
        self._expert = ENV_POLICY_MAP[task]()
        self.noise_std = float(noise_std)
        self.policy_id = f"scripted/{task}/noise={self.noise_std:g}"

    def action_distribution(self, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        import warnings

        with warnings.catch_warnings():  # the scripted gains exceed [-1, 1] by design; the lab clips
            warnings.simplefilter("ignore", UserWarning)
            mean = np.asarray(self._expert.get_action(obs), dtype=np.float64)
        return mean, np.full_like(mean, self.noise_std)


class PointMassPD:
    """A scripted expert for ``dmc/point_mass``: a PD controller that steers the mass to the origin target.

    The observation is ``[position (2), velocity (2)]``; ``mean = clip(-kp x - kd v)``.
    """

    def __init__(self, noise_std: float, kp: float = 50.0, kd: float = 5.0):
        if not np.isfinite(noise_std) or noise_std < 0:
            raise ValueError(f"noise_std must be a finite number >= 0; got {noise_std}.")
        self.noise_std, self.kp, self.kd = float(noise_std), kp, kd
        self.policy_id = f"scripted/point_mass-pd/noise={self.noise_std:g}"

    def action_distribution(self, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        position, velocity = obs[:2], obs[2:4]
        mean = np.clip(-self.kp * position - self.kd * velocity, -1.0, 1.0)
        return mean, np.full(2, self.noise_std)


class LiftScripted:
    """A scripted expert for ``robosuite/Lift``: reach above the cube, descend, close the gripper, lift.

    Stateless (the phase is read off the observation, so any state can be
    handed to it): with ``d`` the cube's position minus the gripper's,

    * **lift** when holding the cube (near it, fingers closer than
      ``grasp_width`` and no longer moving) or when the cube is already up:
      gripper closed, move up to ``lift_to`` (world height in metres; the
      table top is at 0.8), centred on the cube;
    * **reach** while horizontally farther than ``descend_radius``: go to a
      point ``hover`` metres above the cube, gripper open;
    * **descend** while above the cube's centre by more than ``z_tolerance``
      (or off-centre by more than ``xy_tolerance``): go to the cube's centre,
      gripper open;
    * **grasp** at the cube: close the gripper and hold still.

    Position commands are ``clip(gain * error, -1, 1)`` for OSC_POSE's position
    deltas (full scale 5 cm per step). The rotation command steers the gripper
    back to pointing straight down (``DOWN``, quaternion ``x, y, z, w``),
    ``clip(rot_gain * rotvec / 0.5, -1, 1)`` with ``rotvec`` the axis-angle of
    the orientation error (full scale 0.5 rad): without it, action noise on
    the rotation dimensions would accumulate into a tilted gripper. The
    observation layout is ``labcore.envs.ROBOSUITE_OBS_KEYS``.
    """

    EEF, EEF_QUAT, GRIPPER, GRIPPER_VEL, CUBE = slice(0, 3), slice(3, 7), slice(7, 9), slice(9, 11), slice(32, 35)
    DOWN = np.array([1.0, 0.0, 0.0, 0.0])
    """Gripper pointing down (180 degrees about x), ``x, y, z, w``: the orientation at reset."""

    def __init__(self, noise_std: float, gain: float = 10.0, rot_gain: float = 0.5, hover: float = 0.06, descend_radius: float = 0.02,
                 xy_tolerance: float = 0.01, z_tolerance: float = 0.01, grasp_width: float = 0.075, lift_to: float = 1.0):
        if not np.isfinite(noise_std) or noise_std < 0:
            raise ValueError(f"noise_std must be a finite number >= 0; got {noise_std}.")
        self.noise_std = float(noise_std)
        self.gain, self.rot_gain, self.hover, self.descend_radius = gain, rot_gain, hover, descend_radius
        self.xy_tolerance, self.z_tolerance, self.grasp_width, self.lift_to = xy_tolerance, z_tolerance, grasp_width, lift_to
        self.policy_id = f"scripted/lift/noise={self.noise_std:g}"

    def phase(self, obs: np.ndarray) -> str:
        """``'lift'``, ``'reach'``, ``'descend'`` or ``'grasp'`` (see the class docstring)."""
        eef, cube = obs[self.EEF], obs[self.CUBE]
        d = cube - eef
        xy = float(np.linalg.norm(d[:2]))
        width = float(obs[self.GRIPPER][0] - obs[self.GRIPPER][1])
        settled = float(np.abs(obs[self.GRIPPER_VEL]).max()) < 0.01  # the fingers stopped: closed on the cube
        near = xy < 2 * self.xy_tolerance and abs(d[2]) < 3 * self.z_tolerance
        if (near and width < self.grasp_width and settled) or d[2] > 0.02:  # cube held, or higher than the gripper: it is up
            return "lift"
        if xy > self.descend_radius:
            return "reach"
        if -d[2] > self.z_tolerance or xy > self.xy_tolerance:
            return "descend"
        return "grasp"

    def rotation_command(self, quat_xyzw: np.ndarray) -> np.ndarray:
        """Axis-angle command turning the gripper back to ``DOWN``, in [-1, 1]^3."""
        from scipy.spatial.transform import Rotation

        error = (Rotation.from_quat(self.DOWN) * Rotation.from_quat(quat_xyzw).inv()).as_rotvec()
        return np.clip(self.rot_gain * error / 0.5, -1.0, 1.0)

    def action_distribution(self, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        obs = np.asarray(obs, dtype=np.float64)
        eef, cube = obs[self.EEF], obs[self.CUBE]
        phase = self.phase(obs)
        target, gripper = cube.copy(), -1.0
        if phase == "lift":
            target[2], gripper = self.lift_to, 1.0
        elif phase == "reach":
            target[2] = cube[2] + self.hover
        elif phase == "grasp":
            target, gripper = eef, 1.0
        mean = np.zeros(7)
        mean[:3] = np.clip(self.gain * (target - eef), -1.0, 1.0)
        mean[3:6] = self.rotation_command(obs[self.EEF_QUAT])
        mean[6] = gripper
        return mean, np.full(7, self.noise_std)


def scripted_policy(env_id: str, noise_std: float) -> BehaviourPolicy:
    """The scripted expert the lab uses for ``env_id``, with Gaussian noise ``noise_std``."""
    if env_id.startswith("metaworld/"):
        return NoisyScriptedPolicy(env_id[len("metaworld/"):], noise_std)
    if env_id.startswith("dmc/point_mass-"):
        return PointMassPD(noise_std)
    if env_id == "robosuite/Lift":
        return LiftScripted(noise_std)
    raise ValueError(f"no scripted expert for {env_id!r}; scripted experts exist for metaworld/<task>, dmc/point_mass-* and robosuite/Lift.")
