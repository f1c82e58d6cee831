"""Meta-World's reset, remembered: restore the state a goal's reset reaches instead of simulating it again.

``reset`` in Meta-World 3 runs its task's ``reset_model`` twice, and each run
steps the simulator 250 times to bring the hand to its start: 7-9 ms on one
core here, as long as 14-43 environment steps
(:mod:`labcore.benchmarks.reset_cache_speed`). Yet the state it reaches depends only on the task, its frozen
goal vector (``_last_rand_vec``, set by ``set_task``) and the versions of
Meta-World and MuJoCo (``reset`` ignores its seed). So the lab simulates each
goal's reset once, keeps what it reached, in memory and on disk beside the goal
sets (:func:`labcore.sim.envs.goal_cache_dir`), and afterwards puts it back, about
15x faster. The lab evaluates on the same goal sets again and again, so after the
first run on a machine nearly every reset is a restore.

What a restore puts back:

* the simulator's integration state and the environment's Python attributes
  (:class:`labcore.sim.sim_state.SimulatorSnapshot`, exact for continuations);
* the model's placements that ``reset_model`` moves for the goal (the box,
  door, drawer and goal sites are ``model.body_pos`` / ``site_pos`` entries:
  they live in ``MjModel``, not in the state);
* the observation and info that ``reset`` returned.

An environment's first reset is always simulated: it binds the attributes
that are views into ``MjData`` (the goal's position, the finger pads), which
no snapshot can carry; a restore then refills the memory they share.

Episodes after a restored reset equal those after a simulated one bit for bit
(tested on every Meta-World task the lab uses, across goal changes and after a
reload from disk). Not cached: a goal that is not frozen (a fresh random goal at
every reset) and a reset with ``options``. A cache file that cannot be read, or
belongs to another key, is simulated again and rewritten. No library does this
(Meta-World keeps no cache), hence this module.
"""

from __future__ import annotations

import copy
import functools
import hashlib
import pickle
from dataclasses import dataclass
from pathlib import Path

import gymnasium as gym
import numpy as np

from labcore.sim.sim_state import SimulatorSnapshot

GEOMETRY_FIELDS = ("body_pos", "body_quat", "site_pos", "site_quat", "geom_pos", "geom_quat")
"""``MjModel`` arrays a Meta-World ``reset_model`` may move (it writes ``body_pos`` and ``site_pos``; the rest are cheap
insurance)."""

MEMORY_LIMIT = 4096
"""Reset states kept per process (a few kilobytes each); past it the oldest half is dropped."""


@dataclass
class ResetState:
    """What one goal's reset reached."""

    key: tuple
    """``(task class, goal vector bytes, partially observable, metaworld version, mujoco version)``."""
    snapshot: SimulatorSnapshot
    """Integration state and Python attributes right after the reset."""
    geometry: dict[str, np.ndarray]
    """Copies of the model arrays in :data:`GEOMETRY_FIELDS`."""
    obs: np.ndarray
    """The observation ``reset`` returned."""
    info: dict
    """The info ``reset`` returned."""


@functools.lru_cache(maxsize=1)
def metaworld_version() -> str:
    """The installed Meta-World's version, read once for the whole lab (it scans the installed distributions, about
    2 ms); the environments' goal cache and every reset key name it."""
    from importlib.metadata import version

    return version("metaworld")


@functools.lru_cache(maxsize=1)
def _simulator_versions() -> tuple[str, str]:
    """``(metaworld version, mujoco version)``, read once: reading a package's metadata scans the installed
    distributions (about 2 ms, the time of six environment steps, at every reset before it was cached)."""
    import mujoco

    return metaworld_version(), mujoco.__version__


def reset_key(base) -> tuple | None:
    """The cache key of a raw Meta-World environment's next reset, or ``None`` when its goal is not frozen."""
    if not getattr(base, "_freeze_rand_vec", False) or getattr(base, "_last_rand_vec", None) is None:
        return None
    goal = np.asarray(base._last_rand_vec, dtype=np.float64)
    return (type(base).__name__, goal.tobytes(), bool(getattr(base, "_partially_observable", False)), *_simulator_versions())


def capture_reset(env, key: tuple, obs: np.ndarray, info: dict) -> ResetState:
    """The state ``env`` is in right after a reset that returned ``(obs, info)``."""
    base = env.unwrapped
    snapshot = SimulatorSnapshot.capture(base)
    # spaces are fixed after construction; leaving them out keeps their samplers' state and the files small
    snapshot.attributes = {k: v for k, v in snapshot.attributes.items() if not isinstance(v, gym.spaces.Space)}
    geometry = {name: np.array(getattr(base.model, name)) for name in GEOMETRY_FIELDS}
    return ResetState(key, snapshot, geometry, np.array(obs), copy.deepcopy(info))


def restore_reset(env, state: ResetState) -> tuple[np.ndarray, dict]:
    """Put ``env`` into ``state`` and return the ``(obs, info)`` its reset returned (copies)."""
    base = env.unwrapped
    for name, value in state.geometry.items():
        getattr(base.model, name)[:] = value  # before the restore's mj_forward, which reads them
    state.snapshot.restore(base)
    return state.obs.copy(), copy.deepcopy(state.info)


class MetaWorldResetCache(gym.Wrapper):
    """Wraps a raw Meta-World environment so that ``reset`` restores a remembered state when it can (module docstring).

    ``folder``: where reset states are kept on disk (``None``: memory only). ``enabled=False`` always simulates (for
    comparisons). ``resets_simulated`` / ``resets_restored`` count what this wrapper did.
    """

    _memory: dict[tuple, ResetState] = {}

    def __init__(self, env: gym.Env, folder: str | Path | None = None, enabled: bool = True):
        super().__init__(env)
        self.folder = None if folder is None else Path(folder)
        self.enabled = enabled
        self.resets_simulated = 0
        self.resets_restored = 0

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        # The first reset of an environment is always simulated: it binds the attributes that are views into MjData
        # (e.g. the goal position), which a snapshot cannot carry; later restores fill the memory those views share.
        first = self.resets_simulated == 0
        key = reset_key(self.env.unwrapped) if self.enabled and options is None else None
        state = None if key is None or first else (self._memory.get(key) or self._load(key))
        if state is None:
            obs, info = self.env.reset(seed=seed, options=options)
            self.resets_simulated += 1
            if key is not None:
                state = capture_reset(self.env, key, obs, info)
                self._remember(state)
                self._store(state)
            return obs, info
        self.resets_restored += 1  # nothing else of the wrapped reset is needed: Meta-World's reset ignores its seed
        return restore_reset(self.env, state)

    @classmethod
    def _remember(cls, state: ResetState) -> None:
        if len(cls._memory) >= MEMORY_LIMIT:
            for old in list(cls._memory)[: MEMORY_LIMIT // 2]:
                del cls._memory[old]
        cls._memory[state.key] = state

    @classmethod
    def forget(cls) -> None:
        """Drop the states kept in this process's memory (the files stay)."""
        cls._memory.clear()

    def path_for(self, key: tuple) -> Path | None:
        """The file that keeps ``key``'s reset state."""
        if self.folder is None:
            return None
        digest = hashlib.sha256(repr(key).encode()).hexdigest()[:24]
        return self.folder / f"mujoco-{key[4]}" / f"{key[0]}_{digest}.pkl"

    def _load(self, key: tuple) -> ResetState | None:
        path = self.path_for(key)
        if path is None or not path.exists():
            return None
        try:
            state = pickle.loads(path.read_bytes())
        except Exception:  # noqa: BLE001 - a damaged file of any kind is simulated again and rewritten
            return None
        base = self.env.unwrapped
        import mujoco

        expected = mujoco.mj_stateSize(base.model, mujoco.mjtState.mjSTATE_INTEGRATION)
        if (not isinstance(state, ResetState) or state.key != key or state.snapshot.physics.shape != (expected,)
                or any(state.geometry.get(n) is None or state.geometry[n].shape != getattr(base.model, n).shape for n in GEOMETRY_FIELDS)):
            return None
        self._remember(state)
        return state

    def _store(self, state: ResetState) -> None:
        path = self.path_for(state.key)
        if path is None:
            return
        from labcore.core.atomic import atomic_path

        try:
            with atomic_path(path) as tmp:
                tmp.write_bytes(pickle.dumps(state))
        except (OSError, pickle.PicklingError, TypeError, AttributeError):  # read-only runs folder, or an unpicklable attribute
            pass
