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

No library offers this for Meta-World (its ``get_env_state``/``set_env_state``
skip the Python attributes and the warm start), hence this module. Two users: the regret oracle
(:mod:`labcore.oracle`) restores a state mid-episode to ask the expert how it would go on, and Meta-World's reset
cache (:class:`labcore.envs.MetaWorldResetCache`) restores the state a goal's reset reaches instead of simulating it.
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
        import mujoco

        base = env.unwrapped
        spec = mujoco.mjtState.mjSTATE_INTEGRATION
        physics = np.empty(mujoco.mj_stateSize(base.model, spec))
        mujoco.mj_getState(base.model, base.data, physics, spec)
        skip = _NOT_STATE | _views_of_data(base)
        attributes = {k: copy.deepcopy(v) for k, v in vars(base).items() if k not in skip}
        return SimulatorSnapshot(physics, attributes, _time_limit(env))

    def restore(self, env) -> None:
        import mujoco

        base = env.unwrapped
        spec = mujoco.mjtState.mjSTATE_INTEGRATION
        mujoco.mj_setState(base.model, base.data, self.physics, spec)
        mujoco.mj_forward(base.model, base.data)
        mujoco.mj_setState(base.model, base.data, self.physics, spec)  # mj_forward overwrote the warm start
        vars(base).update(copy.deepcopy(self.attributes))  # copies again: a snapshot can be restored many times
        if self.elapsed_steps is not None:
            _set_time_limit(env, self.elapsed_steps)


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
