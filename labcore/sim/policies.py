"""Behaviour policies with policy labels: every action comes with its exact log-density.

A behaviour policy maps an observation to a diagonal Gaussian ``N(mean, std^2)``
over actions. The lab samples the action from it, records the sample *before*
clipping (so the stored log-density is exactly that of the recorded action),
and sends ``clip(a, low, high)`` to the simulator. ``std = 0`` is a
deterministic policy: its sample is the mean and its density a Dirac delta, so
the stored log-density is ``+inf``.

Policies here are numpy-only; the learned torch policy lives in
:mod:`labcore.sim.models` and offers the same ``action_distribution`` method.

**Bounded policies** (notebook 04) act inside the action box by construction,
so the executed action *is* the sample and its density is exact; no clipping
hides part of the distribution. They offer ``sample_bounded(obs, rng,
deterministic)`` instead of a Gaussian, and :func:`sample_action` uses it when
present. Their densities:

* a **squashed Gaussian** ``a = tanh(u)``, ``u ~ N(m, s^2)``: density
  ``log p(a) = log N(atanh a; m, s^2) - sum_i log(1 - a_i^2)`` (change of
  variables);
* a **truncated Gaussian** on the box: ``log N(a; m, s^2)`` minus the log of
  its mass inside ``[-1, 1]^d`` (the learned policy of notebook 04);
* the **uniform mixture** of the PPL study's behaviour policies: with
  probability ``eps`` a uniform action in ``[-1, 1]^d``, otherwise the squashed
  Gaussian around the expert's action, so
  ``log p(a) = logaddexp(log eps - d log 2, log(1 - eps) + log q(a))``.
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
    """Draw an action from ``policy`` with ``rng`` (or take the mean when ``deterministic``).

    Bounded policies (with ``sample_bounded``) sample themselves; their action is never clipped.
    """
    if hasattr(policy, "sample_bounded"):
        step = policy.sample_bounded(obs, rng, deterministic)
        if not np.all(np.isfinite(step.executed)):
            raise FloatingPointError(f"policy {policy.policy_id!r} produced a non-finite action {step.executed}.")
        return step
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


def squashed_gaussian_log_density(action: np.ndarray, pre_mean: np.ndarray, std: np.ndarray) -> np.ndarray:
    """``log p(a)`` of ``a = tanh(u)``, ``u ~ N(pre_mean, diag(std^2))``, over the last axis.

    ``log N(atanh a; m, s^2) - sum_i log(1 - a_i^2)``; ``a`` must lie strictly inside (-1, 1).
    """
    action = np.asarray(action, float)
    if np.any(np.abs(action) >= 1):
        raise ValueError("a squashed Gaussian only puts density strictly inside (-1, 1); got an action on or outside the box.")
    return gaussian_log_density(np.arctanh(action), pre_mean, std) - np.log1p(-action**2).sum(-1)


def truncated_gaussian_log_density(action: np.ndarray, mean: np.ndarray, std: np.ndarray) -> np.ndarray:
    """``log p(a)`` of ``N(mean, diag(std^2))`` truncated to ``[-1, 1]^d``, over the last axis (``mean`` inside the box)."""
    from scipy.special import ndtr

    action, mean, std = np.broadcast_arrays(np.asarray(action, float), np.asarray(mean, float), np.asarray(std, float))
    if np.any(np.abs(action) > 1):
        raise ValueError("a truncated Gaussian puts no density outside [-1, 1].")
    mass = ndtr((1 - mean) / std) - ndtr((-1 - mean) / std)
    return gaussian_log_density(action, mean, std) - np.log(mass).sum(-1)


def uniform_mixture_log_density(action: np.ndarray, epsilon: float, pre_mean: np.ndarray, std: np.ndarray) -> np.ndarray:
    """``log(eps 2^-d + (1 - eps) q(a))`` with ``q`` the squashed Gaussian, over the last axis."""
    action = np.asarray(action, float)
    d = action.shape[-1]
    log_uniform = np.log(epsilon) - d * np.log(2.0) if epsilon > 0 else -np.inf
    log_q = squashed_gaussian_log_density(action, pre_mean, std) if epsilon < 1 else -np.inf
    return np.logaddexp(log_uniform, np.log1p(-epsilon) + log_q if epsilon < 1 else -np.inf)


SQUASH_LIMIT = 0.995
"""Expert actions are clipped to ``[-SQUASH_LIMIT, SQUASH_LIMIT]`` before ``atanh``: the scripted
experts saturate at +-1, where the pre-tanh mean would be infinite."""


#: Meta-World's scripted experts warn on every step whose gain exceeds [-1, 1], which they do by design (the
#: environment clips). One filter for that message from that module, installed once, is much cheaper than a
#: ``warnings.catch_warnings()`` block per step (about 15 us of a 350 us simulator step) and hides nothing else.
_SCRIPTED_GAIN_WARNING = dict(action="ignore", message="Constant\\(s\\) may be too high", category=UserWarning, module="metaworld")


def _expert_mean(expert, obs: np.ndarray) -> np.ndarray:
    # a copy: some experts edit the array they are given (door opening shifts obs[4] by 0.05 in place)
    return np.asarray(expert.get_action(np.array(obs, dtype=np.float64, copy=True)), dtype=np.float64)


def _quiet_scripted_gains() -> None:
    import warnings

    warnings.filterwarnings(**_SCRIPTED_GAIN_WARNING)


class NoisyScriptedPolicy:
    """Meta-World's scripted expert for a task, with Gaussian action noise of known scale."""

    def __init__(self, task: str, noise_std: float):
        if not np.isfinite(noise_std) or noise_std < 0:
            raise ValueError(f"noise_std must be a finite number >= 0; got {noise_std}.")
        from metaworld.policies import ENV_POLICY_MAP

        if task not in ENV_POLICY_MAP:
            raise ValueError(f"Meta-World has no scripted policy for {task!r}; tasks with one: {sorted(ENV_POLICY_MAP)}.")
        self._expert = ENV_POLICY_MAP[task]()
        _quiet_scripted_gains()
        self.noise_std = float(noise_std)
        self.policy_id = f"scripted/{task}/noise={self.noise_std:g}"

    def action_distribution(self, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        mean = _expert_mean(self._expert, obs)
        return mean, np.full_like(mean, self.noise_std)


class UniformMixtureScriptedPolicy:
    """The PPL study's behaviour policy: a scripted expert (Meta-World's for ``task``, or :class:`LiftScripted` for
    ``task="Lift"``), bounded, with an exact density.

    At each step, with probability ``1 - epsilon`` the squashed Gaussian
    ``tanh(u)``, ``u ~ N(atanh(clip(mu_E(s), +-SQUASH_LIMIT)), std^2)`` around
    the expert's action ``mu_E(s)``; with probability ``epsilon`` a *distractor*:

    * ``"uniform"``: a uniform action in ``[-1, 1]^d``;
    * ``"reverse"``: the same squashed Gaussian around the expert's action with
      its hand-motion part (all but the last, gripper, dimension) reversed, a
      hesitant policy that steps back as often as ``epsilon`` says;
    * ``"mislocate"``: the same squashed Gaussian around the expert's action
      for an observation whose object and goal positions are moved by
      ``mislocation_for(task)``: a policy that misjudges where things are. Its bias, like
      the expert's own gains, is proportional to the distance to the target, so
      a fitted policy comes to rest about ``epsilon * |MISLOCATION|`` away from
      where the expert would. Unlike the other two its mistakes do not average
      out: the mean action is biased, and a policy fitted to the data inherits
      the bias.

    The recorded ``log_prob`` is the exact mixture density of the executed
    action; ``action_mean`` and ``action_std`` record the expert component's
    pre-tanh parameters. ``deterministic`` plays ``tanh`` of that mean.
    """

    DISTRACTORS = ("uniform", "reverse", "mislocate")

    def __init__(self, task: str, epsilon: float, noise_std: float = 0.1, distractor: str = "uniform"):
        if not (0 <= epsilon <= 1):
            raise ValueError(f"epsilon is a probability; got {epsilon}.")
        if not np.isfinite(noise_std) or noise_std <= 0:
            raise ValueError(f"noise_std must be a finite number > 0; got {noise_std}.")
        if distractor not in self.DISTRACTORS:
            raise ValueError(f"distractor must be one of {self.DISTRACTORS}; got {distractor!r}.")
        if task == LIFT_TASK:
            self._expert, self._locations = LiftScripted(0.0), LIFT_LOCATIONS
        else:
            from metaworld.policies import ENV_POLICY_MAP

            if task not in ENV_POLICY_MAP:
                raise ValueError(f"Meta-World has no scripted policy for {task!r}; tasks with one: {sorted(ENV_POLICY_MAP)} (and {LIFT_TASK!r}, "
                                 "robosuite's).")
            self._expert, self._locations = ENV_POLICY_MAP[task](), METAWORLD_LOCATIONS
            _quiet_scripted_gains()
        self.epsilon, self.noise_std, self.distractor = float(epsilon), float(noise_std), distractor
        self.mislocation = mislocation_for(task)
        tag = "" if distractor == "uniform" else f"/{distractor}"
        self.policy_id = f"mixture/{task}/eps={self.epsilon:g}/std={self.noise_std:g}{tag}"

    def pre_tanh_mean(self, obs: np.ndarray) -> np.ndarray:
        return np.arctanh(np.clip(_expert_mean(self._expert, obs), -SQUASH_LIMIT, SQUASH_LIMIT))

    def _distractor_mean(self, pre_mean: np.ndarray, obs: np.ndarray | None) -> np.ndarray:
        if self.distractor == "mislocate":
            if obs is None:
                raise ValueError("the 'mislocate' distractor needs the observation to give a density.")
            return self.pre_tanh_mean(mislocated(obs, self.mislocation, self._locations))
        return reversed_motion(pre_mean)

    def log_density(self, action: np.ndarray, mean: np.ndarray, obs: np.ndarray | None = None) -> float:
        """Exact ``log p(a | s)`` given the expert component's pre-tanh ``mean`` (and ``obs`` for ``mislocate``)."""
        std = np.full_like(mean, self.noise_std)
        if self.distractor == "uniform":
            return float(uniform_mixture_log_density(action, self.epsilon, mean, std))
        other = self._distractor_mean(mean, obs)
        parts = [np.log(self.epsilon) + squashed_gaussian_log_density(action, other, std) if self.epsilon > 0 else -np.inf,
                 np.log1p(-self.epsilon) + squashed_gaussian_log_density(action, mean, std) if self.epsilon < 1 else -np.inf]
        return float(np.logaddexp(*parts))

    def expert_posterior(self, action: np.ndarray, mean: np.ndarray, obs: np.ndarray | None = None) -> float:
        """``P(expert component | a, s) = (1 - eps) q_E(a | s) / p(a | s)``: how surely the expert, not the distractor,
        chose the executed action ``a`` (``mean``: the expert component's pre-tanh mean; ``obs`` for ``mislocate``)."""
        if self.epsilon >= 1:
            return 0.0
        expert = np.log1p(-self.epsilon) + squashed_gaussian_log_density(action, mean, np.full_like(mean, self.noise_std))
        return float(np.exp(expert - self.log_density(action, mean, obs)))

    def sample_bounded(self, obs: np.ndarray, rng: np.random.Generator, deterministic: bool = False) -> "ActionSample":
        mean = self.pre_tanh_mean(obs)
        std = np.full_like(mean, self.noise_std)
        if deterministic:
            action = np.tanh(mean)
            return ActionSample(action, action, mean, np.zeros_like(mean), float("inf"))
        # draw every part every step so the random stream does not depend on which part was chosen
        uniform, gaussian, pick = rng.uniform(-1.0, 1.0, mean.shape), rng.standard_normal(mean.shape), rng.random()
        if pick < self.epsilon:
            action = uniform if self.distractor == "uniform" else np.tanh(self._distractor_mean(mean, obs) + std * gaussian)
        else:
            action = np.tanh(mean + std * gaussian)
        # float64 tanh rounds to exactly +-1 only for |u| > 19, far outside any sane mean + noise
        action = np.clip(action, -1 + 1e-12, 1 - 1e-12)
        return ActionSample(action, action, mean, std, self.log_density(action, mean, obs))


MISLOCATION = (0.1, 0.0, 0.0)
"""The ``mislocate`` distractor's error, in metres, on the first object's and the goal's positions."""
MISLOCATION_BY_TASK = {"drawer-open-v3": (0.3, 0.0, 0.0), "plate-slide-v3": (0.3, 0.0, 0.0)}
"""Tasks whose clone shrugs off a 10 cm error. At 10 cm and about 50% data success, drawer opening's BC succeeded on
every goal and plate sliding's on 96% (the paper profile's homogeneous jobs); at 30 cm the clone rests far enough
from the target to fail (``assets/results/behaviour_families.json``)."""


def mislocation_for(task: str) -> tuple[float, float, float]:
    """The ``mislocate`` distractor's error for ``task``."""
    return MISLOCATION_BY_TASK.get(task, MISLOCATION)


LIFT_TASK = "Lift"
"""Robosuite's Lift as a task name of the behaviour policies and studies (its environment is ``robosuite/Lift``)."""
METAWORLD_LOCATIONS = (slice(4, 7), slice(-3, None))
"""Where a Meta-World observation holds the first object's and the goal's positions."""
LIFT_LOCATIONS = (slice(32, 35),)
"""Where a Lift observation holds the cube's position (``labcore.sim.envs.ROBOSUITE_OBS_KEYS``; the expert reads no other)."""


def mislocated(obs: np.ndarray, error=MISLOCATION, locations=METAWORLD_LOCATIONS) -> np.ndarray:
    """A copy of an observation with the positions at ``locations`` (a Meta-World observation's first object ``obs[4:7]``
    and goal ``obs[-3:]`` by default; Lift's cube with :data:`LIFT_LOCATIONS`) moved by ``error``."""
    out = np.array(obs, dtype=np.float64, copy=True)
    for where in locations:
        out[where] += error
    return out


def reversed_motion(pre_mean: np.ndarray) -> np.ndarray:
    """The reversed-motion mistake: the expert's arm command negated, its gripper command kept. ``pre_mean: [..., A]``."""
    out = -pre_mean
    out[..., -1] = pre_mean[..., -1]  # the gripper command is kept
    return out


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
      (or off-centre by more than ``xy_tolerance``): go to ``grasp_depth``
      below the cube's centre, gripper open;
    * **grasp** at the cube: close the gripper and keep going to the same point.

    Why below the centre, and why keep moving while grasping: an expert that
    aims at the centre and holds still to grasp commands almost no motion
    (``gain * z_tolerance = 0.1``) just above the grasp zone, where the gripper
    command jumps from open to closed. A clone fitted to such demonstrations
    averages across the jump, and its deterministic mean can come to rest
    there: fingers open, never grasping. With 400 noisy demonstrations BC
    failed 126 of 200 evaluation episodes, 118 of them at rest in that spot
    (while 200 demonstrations happened to give 98%;
    ``assets/results/lift_reference.json``). Aiming ``grasp_depth`` lower keeps
    the command at ``gain * (z_tolerance + grasp_depth) = 0.25`` or more there,
    and the same BC recipe succeeds in all 200 (``robosuite-dpo_paper.json``).
    ``LiftScripted(noise, grasp_depth=0.0, hold_to_grasp=True)`` is that first
    controller (:data:`LIFT_CONTROLLERS` ``"v1"``), kept to reproduce the finding.

    Position commands are ``clip(gain * error, -1, 1)`` for OSC_POSE's position
    deltas (full scale 5 cm per step). The rotation command steers the gripper
    back to pointing straight down (``DOWN``, quaternion ``x, y, z, w``),
    ``clip(rot_gain * rotvec / 0.5, -1, 1)`` with ``rotvec`` the axis-angle of
    the orientation error (full scale 0.5 rad): without it, action noise on
    the rotation dimensions would accumulate into a tilted gripper. The
    observation layout is ``labcore.sim.envs.ROBOSUITE_OBS_KEYS``.
    """

    EEF, EEF_QUAT, GRIPPER, GRIPPER_VEL, CUBE = slice(0, 3), slice(3, 7), slice(7, 9), slice(9, 11), slice(32, 35)
    DOWN = np.array([1.0, 0.0, 0.0, 0.0])
    """Gripper pointing down (180 degrees about x), ``x, y, z, w``: the orientation at reset."""

    def __init__(self, noise_std: float, gain: float = 10.0, rot_gain: float = 0.5, hover: float = 0.06, descend_radius: float = 0.02,
                 xy_tolerance: float = 0.01, z_tolerance: float = 0.01, grasp_width: float = 0.075, lift_to: float = 1.0,
                 grasp_depth: float = 0.015, hold_to_grasp: bool = False):
        if not np.isfinite(noise_std) or noise_std < 0:
            raise ValueError(f"noise_std must be a finite number >= 0; got {noise_std}.")
        self.noise_std = float(noise_std)
        self.gain, self.rot_gain, self.hover, self.descend_radius = gain, rot_gain, hover, descend_radius
        self.xy_tolerance, self.z_tolerance, self.grasp_width, self.lift_to = xy_tolerance, z_tolerance, grasp_width, lift_to
        self.grasp_depth, self.hold_to_grasp = grasp_depth, hold_to_grasp
        version = "v1" if (grasp_depth, hold_to_grasp) == (0.0, True) else "v2" if (grasp_depth, hold_to_grasp) == (0.015, False) else "custom"
        self.policy_id = f"scripted/lift-{version}/noise={self.noise_std:g}"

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
        target, gripper = cube - [0.0, 0.0, self.grasp_depth], -1.0  # descend (and grasp): aim below the centre
        if phase == "lift":
            target[2], gripper = self.lift_to, 1.0
        elif phase == "reach":
            target[2] = cube[2] + self.hover
        elif phase == "grasp":
            target, gripper = (eef if self.hold_to_grasp else target), 1.0
        mean = np.zeros(7)
        mean[:3] = np.clip(self.gain * (target - eef), -1.0, 1.0)
        mean[3:6] = self.rotation_command(obs[self.EEF_QUAT])
        mean[6] = gripper
        return mean, np.full(7, self.noise_std)

    def get_action(self, obs: np.ndarray) -> np.ndarray:
        """The noise-free action (the interface of Meta-World's scripted policies, so a mixture can wrap this expert)."""
        return self.action_distribution(obs)[0]


def mixture_policy_of(policy_id: str) -> UniformMixtureScriptedPolicy:
    """The mixture policy that recorded an episode, from its ``policy_id`` (``mixture/<task>/eps=E/std=S[/distractor]``)."""
    parts = policy_id.split("/")
    try:
        if parts[0] != "mixture" or len(parts) not in (4, 5) or not parts[2].startswith("eps=") or not parts[3].startswith("std="):
            raise ValueError
        return UniformMixtureScriptedPolicy(parts[1], float(parts[2][4:]), float(parts[3][4:]), parts[4] if len(parts) == 5 else "uniform")
    except ValueError:
        raise ValueError(f"{policy_id!r} is not a mixture policy's id (mixture/<task>/eps=E/std=S[/distractor]).") from None


def mixture_policy(env_id: str, epsilon: float, noise_std: float = 0.1, distractor: str = "uniform") -> UniformMixtureScriptedPolicy:
    """The bounded behaviour policy of the PPL study for a Meta-World ``env_id`` or ``robosuite/Lift``."""
    if env_id == f"robosuite/{LIFT_TASK}":
        return UniformMixtureScriptedPolicy(LIFT_TASK, epsilon, noise_std, distractor)
    if not env_id.startswith("metaworld/"):
        raise ValueError(f"the mixture behaviour policy wraps Meta-World's scripted experts and robosuite/Lift's; got {env_id!r}.")
    return UniformMixtureScriptedPolicy(env_id[len("metaworld/"):], epsilon, noise_std, distractor)


LIFT_CONTROLLERS = {"v1": {"grasp_depth": 0.0, "hold_to_grasp": True}, "v2": {}}
"""Lift's scripted controllers by name: ``v1`` aimed at the cube's centre and held still to grasp; ``v2`` (the default)
aims 1.5 cm below and keeps moving (:class:`LiftScripted` says why)."""


def scripted_policy(env_id: str, noise_std: float, variant: str | None = None) -> BehaviourPolicy:
    """The scripted expert the lab uses for ``env_id``, with Gaussian noise ``noise_std`` (``variant``: a named earlier
    version, only ``robosuite/Lift``'s :data:`LIFT_CONTROLLERS`)."""
    if variant is not None:
        if env_id != "robosuite/Lift" or variant not in LIFT_CONTROLLERS:
            raise ValueError(f"no scripted variant {variant!r} for {env_id!r}; robosuite/Lift has {', '.join(LIFT_CONTROLLERS)}.")
        return LiftScripted(noise_std, **LIFT_CONTROLLERS[variant])
    if env_id.startswith("metaworld/"):
        return NoisyScriptedPolicy(env_id[len("metaworld/"):], noise_std)
    if env_id.startswith("dmc/point_mass-"):
        return PointMassPD(noise_std)
    if env_id == "robosuite/Lift":
        return LiftScripted(noise_std)
    raise ValueError(f"no scripted expert for {env_id!r}; scripted experts exist for metaworld/<task>, dmc/point_mass-* and robosuite/Lift.")
