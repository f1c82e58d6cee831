"""Putting a MuJoCo environment back into a saved state, bit for bit.

Restoring a Meta-World environment exactly takes more than MuJoCo's state:

* ``mujoco.mj_setState`` with the full integration state (time, positions,
  velocities, controls, mocap, the solver's warm start), then ``mj_forward``
  (recomputes positions of sites and bodies), then ``mj_setState`` again
  (``mj_forward`` overwrites the warm start, which left residuals of about
  5e-4 in a continuation);
* the environment's Python attributes (step counter, the previous frame of the
  stacked observation, initial positions the reward reads), **except** arrays
  that are views into ``MjData``: Meta-World keeps some (``init_left_pad``) as
  live views, and restoring a frozen copy of them would freeze the reward.

Robosuite's Lift keeps state outside ``MjData`` too, in its own objects: the
operational-space controller's goal, the robot's history buffers, the
observables' samples, and the Panda gripper's rate-limited command
(``current_action``, which moves towards the commanded opening a step at a
time: a restore that forgets it opens or closes the fingers at the wrong
speed). :class:`RobosuiteSnapshot` copies the plain data (numbers, arrays,
generators, containers of them) of every robosuite object reachable from the
environment, references to the simulator excluded, beside MuJoCo's state.

No library offers this (Meta-World's ``get_env_state``/``set_env_state`` skip
the Python attributes and the warm start; robosuite's ``sim.get_state`` skips
the controllers), hence this module. Two users: the regret oracle
(:mod:`labcore.data.oracle`) restores a state mid-episode to ask the expert how it would go on, and Meta-World's reset
cache (:class:`labcore.sim.reset_cache.MetaWorldResetCache`) restores the state a goal's reset reaches instead of simulating it.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass

import numpy as np

_VIEW_CACHE = "_labcore_views_of_data"
_NOT_STATE = frozenset({"model", "data", "mujoco_renderer", "observation_space", "action_space", "_random_reset_space", "goal_space",
                        "hand_space", "_ezpickle_args", "_ezpickle_kwargs", "fullpath", _VIEW_CACHE})
"""Attributes that are fixed after construction or are the simulator itself."""


def _views_of_data(base) -> frozenset[str]:
    """Names of the environment's array attributes that share memory with its ``MjData`` (cached on the instance)."""
    if _VIEW_CACHE not in vars(base):
        arrays = []
        for name in dir(base.data):
            if name.startswith("_"):
                continue
            try:
                value = getattr(base.data, name)
            except Exception:  # noqa: BLE001 - some MjData properties raise for empty models
                continue
            if isinstance(value, np.ndarray):
                arrays.append(value)
        setattr(base, _VIEW_CACHE, frozenset(k for k, v in vars(base).items()
                                             if isinstance(v, np.ndarray) and any(np.shares_memory(v, a) for a in arrays)))
    return getattr(base, _VIEW_CACHE)


@dataclass
class SimulatorSnapshot:
    """Everything needed to put a Meta-World environment back into one state."""

    physics: np.ndarray
    """``mj_getState(..., mjSTATE_INTEGRATION)``."""
    attributes: dict
    """Deep copies of the environment's Python state (views into ``MjData`` excluded)."""
    elapsed_steps: int | None
    """The ``TimeLimit`` wrapper's counter, if there is one."""

    @staticmethod
    def capture(env) -> "SimulatorSnapshot":
        base = env.unwrapped
        physics = _integration_state(base.model, base.data)
        skip = _NOT_STATE | _views_of_data(base)
        attributes = {k: copy.deepcopy(v) for k, v in vars(base).items() if k not in skip}
        return SimulatorSnapshot(physics, attributes, _time_limit(env))

    def restore(self, env) -> None:
        base = env.unwrapped
        _set_integration_state(base.model, base.data, self.physics)
        vars(base).update(copy.deepcopy(self.attributes))  # copies again: a snapshot can be restored many times
        if self.elapsed_steps is not None:
            _set_time_limit(env, self.elapsed_steps)


def _integration_state(model, data) -> np.ndarray:
    import mujoco

    spec = mujoco.mjtState.mjSTATE_INTEGRATION
    physics = np.empty(mujoco.mj_stateSize(model, spec))
    mujoco.mj_getState(model, data, physics, spec)
    return physics


def _set_integration_state(model, data, physics: np.ndarray) -> None:
    import mujoco

    spec = mujoco.mjtState.mjSTATE_INTEGRATION
    mujoco.mj_setState(model, data, physics, spec)
    mujoco.mj_forward(model, data)
    mujoco.mj_setState(model, data, physics, spec)  # mj_forward overwrote the warm start


_ROBOSUITE_SKIP = ("robosuite.utils.binding_utils",)
"""Robosuite modules whose objects are the simulator itself (``MjSim`` and its model and data), never copied."""


def _plain(value) -> bool:
    """Whether ``value`` is data a snapshot copies (not a reference to another object it walks on its own)."""
    if value is None or isinstance(value, (bool, int, float, str, np.ndarray, np.generic, np.random.Generator)):
        return True
    if isinstance(value, (list, tuple)):
        return all(_plain(v) for v in value)
    if isinstance(value, dict):
        return all(_plain(v) for v in value.values())
    return False


def _robosuite_objects(value):
    if isinstance(value, (list, tuple)):
        for v in value:
            yield from _robosuite_objects(v)
    elif isinstance(value, dict):
        for v in value.values():
            yield from _robosuite_objects(v)
    elif hasattr(value, "__dict__") and type(value).__module__.startswith("robosuite.") and not type(value).__module__.startswith(_ROBOSUITE_SKIP):
        yield value


def robosuite_objects(root) -> list:
    """Every robosuite object reachable from ``root`` through attributes, lists and dicts (the simulator excluded), each once."""
    seen, order, stack = set(), [], [root]
    while stack:
        obj = stack.pop()
        if id(obj) in seen:
            continue
        seen.add(id(obj))
        order.append(obj)
        for value in vars(obj).values():
            if not _plain(value):
                stack.extend(_robosuite_objects(value))
    return order


@dataclass
class RobosuiteSnapshot:
    """Everything needed to put a Robosuite environment (:class:`labcore.sim.envs.RobosuiteEnv`) back into one state."""

    physics: np.ndarray
    """``mj_getState(..., mjSTATE_INTEGRATION)`` of robosuite's simulator."""
    objects: list
    """``(object, deep copies of its plain attributes)`` for every robosuite object of the environment."""
    elapsed_steps: int | None
    """The ``TimeLimit`` wrapper's counter, if there is one."""

    @staticmethod
    def capture(env) -> "RobosuiteSnapshot":
        suite = env.unwrapped._env
        physics = _integration_state(suite.sim.model._model, suite.sim.data._data)
        objects = [(obj, {k: copy.deepcopy(v) for k, v in vars(obj).items() if _plain(v)}) for obj in robosuite_objects(suite)]
        return RobosuiteSnapshot(physics, objects, _time_limit(env))

    def restore(self, env) -> None:
        suite = env.unwrapped._env
        _set_integration_state(suite.sim.model._model, suite.sim.data._data, self.physics)
        for obj, attributes in self.objects:
            vars(obj).update(copy.deepcopy(attributes))  # copies again: a snapshot can be restored many times
        if self.elapsed_steps is not None:
            _set_time_limit(env, self.elapsed_steps)


def capture_state(env) -> SimulatorSnapshot | RobosuiteSnapshot:
    """A snapshot of ``env`` that its ``restore(env)`` puts back exactly: Robosuite's kind for an environment that wraps
    a robosuite one (``env.unwrapped._env``, as :class:`labcore.sim.envs.RobosuiteEnv` does), Meta-World's otherwise."""
    if type(getattr(env.unwrapped, "_env", None)).__module__.startswith("robosuite."):
        return RobosuiteSnapshot.capture(env)
    return SimulatorSnapshot.capture(env)


def _time_limit_wrapper(env):
    import gymnasium as gym

    while isinstance(env, gym.Wrapper):
        if isinstance(env, gym.wrappers.TimeLimit):
            return env
        env = env.env
    return None


def _time_limit(env) -> int | None:
    wrapper = _time_limit_wrapper(env)
    return None if wrapper is None else int(wrapper._elapsed_steps)


def _set_time_limit(env, steps: int) -> None:
    _time_limit_wrapper(env)._elapsed_steps = steps
