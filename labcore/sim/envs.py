"""One factory for every simulator the lab uses, addressed by id.

``metaworld/<task>`` (e.g. ``metaworld/bin-picking-v3``)
    Meta-World 3 (MuJoCo). ``benchmark_seed`` selects the set of 50 goal
    configurations ``metaworld.MT1(task, seed=benchmark_seed)`` draws, ``goal``
    picks one of them (0..49) and freezes it, so ``reset`` restores it.
    Episodes are cut at ``max_episode_steps`` (150 by default, as in the seed
    report). Observations are 39-d, actions 4-d in [-1, 1].
``dmc/<domain>-<task>`` (e.g. ``dmc/point_mass-easy``)
    The dm_control suite behind a gymnasium interface: the observation dict is
    flattened in key order, ``goal`` seeds the task's initial-state sampler.
    dm_control has no success flag; ``info["success"]`` is set when the step's
    reward reaches ``success_reward`` = 0.9 (point_mass pays about 1 inside the
    target, slightly less when the control effort is large).
``robosuite/Lift``
    Robosuite 1.5.1's Lift with the Panda arm: low-dimensional observations,
    no renderer, no cameras, dense reward shaping (reward in [0, 1] per step),
    control at 20 Hz through the default OSC_POSE controller (7-d actions in
    [-1, 1]: position and axis-angle deltas, then the gripper, -1 open, +1
    closed), ``hard_reset=False`` (a hard reset rebuilds the simulation, about
    1 s). ``info["success"]`` is robosuite's own check (the cube more than 4 cm
    above the table). The observation is the flat concatenation, in this
    order, of ``ROBOSUITE_OBS_KEYS`` (42 numbers). Robosuite 1.5.1 draws the
    cube's size (when the model is built), its placement and the arm's initial
    joint noise (on reset) from numpy's *global* generator: the model is built
    under a fixed seed (``MODEL_SEED``), so every process simulates the same
    cube, and ``reset(seed=s)`` seeds the generator with ``s`` for the reset
    only and restores its previous state, so episodes are reproducible and
    nothing else is disturbed. ``goal`` is not used (Lift has one task; the seed varies the
    cube's pose).

Every environment returned is a ``gymnasium.Env`` whose ``info`` has
``success`` on every step and which exposes the raw MuJoCo ``MjModel`` and
``MjData`` through :func:`mujoco_handles`. An unknown id, or a simulator whose
package is missing, raises an error that lists the valid ids or the fix.
"""

from __future__ import annotations

import contextlib
import functools
import os
from dataclasses import dataclass

import gymnasium as gym
import numpy as np

METAWORLD_PREFIX, DMC_PREFIX, ROBOSUITE_PREFIX = "metaworld/", "dmc/", "robosuite/"
#: The Meta-World tasks the lab's experiments use (the course report's two and the PPL paper's six).
LAB_METAWORLD_TASKS = (
    "bin-picking-v3", "peg-insert-side-v3", "button-press-v3", "door-open-v3",
    "drawer-open-v3", "plate-slide-v3", "sweep-into-v3",
)
DEFAULT_MAX_EPISODE_STEPS = 150
GOALS_PER_SEED = 50


ROBOSUITE_TASKS = ("Lift",)
#: Observation layout of ``robosuite/Lift`` (name, size), concatenated in this order.
ROBOSUITE_OBS_KEYS: tuple[tuple[str, int], ...] = (
    ("robot0_eef_pos", 3), ("robot0_eef_quat", 4), ("robot0_gripper_qpos", 2), ("robot0_gripper_qvel", 2),
    ("robot0_joint_pos_cos", 7), ("robot0_joint_pos_sin", 7), ("robot0_joint_vel", 7),
    ("cube_pos", 3), ("cube_quat", 4), ("gripper_to_cube_pos", 3),
)
ROBOSUITE_CONTROL_FREQ = 20


class UnknownEnvironmentError(ValueError):
    """Raised for an environment id the factory does not know."""


def _require(module: str, package: str):
    if module == "robosuite":
        _drop_macro_notice()
    try:
        return __import__(module)
    except ImportError as err:  # pragma: no cover - depends on the installation
        raise ImportError(
            f"the simulator package '{package}' is not installed; install the lab's pinned stack with "
            f"`pip install -r environment.txt` (it pins {package})."
        ) from err


@functools.lru_cache(maxsize=None)
def metaworld_task_names() -> tuple[str, ...]:
    """All Meta-World v3 task names."""
    metaworld = _require("metaworld", "metaworld")
    return tuple(sorted(metaworld.ALL_V3_ENVIRONMENTS))


#: dm_control suite domains that cannot be built with the pinned stack, and why (the factory refuses them by name).
DMC_UNAVAILABLE = {
    "quadruped": "dm-control 1.0.28's quadruped calls numpy.in1d, which numpy 2.4 removed (the pinned numpy)",
}


@functools.lru_cache(maxsize=None)
def dmc_task_names() -> tuple[str, ...]:
    """The dm_control suite ``domain-task`` names the pinned stack can build (all but :data:`DMC_UNAVAILABLE`)."""
    _require("dm_control", "dm-control")
    from dm_control import suite

    return tuple(f"{d}-{t}" for d, t in suite.ALL_TASKS if d not in DMC_UNAVAILABLE)


def valid_env_ids() -> list[str]:
    """Every id :func:`make_env` accepts."""
    return ([METAWORLD_PREFIX + t for t in metaworld_task_names()] + [DMC_PREFIX + t for t in dmc_task_names()]
            + [ROBOSUITE_PREFIX + t for t in ROBOSUITE_TASKS])


def _unknown(env_id: str, hint: str) -> UnknownEnvironmentError:
    examples = ", ".join(METAWORLD_PREFIX + t for t in LAB_METAWORLD_TASKS) + ", dmc/point_mass-easy"
    return UnknownEnvironmentError(
        f"unknown environment id {env_id!r}: {hint}. Ids look like 'metaworld/<task>' or 'dmc/<domain>-<task>'; "
        f"the lab uses {examples}. `labcore.sim.envs.valid_env_ids()` lists all {len(valid_env_ids())}."
    )


@dataclass(frozen=True)
class EnvSpec:
    """Everything needed to rebuild an environment in another process."""

    env_id: str
    """Factory id, e.g. ``metaworld/bin-picking-v3``."""
    goal: int = 0
    """Goal configuration (Meta-World: 0..49 within the benchmark seed)."""
    benchmark_seed: int = 0
    """Meta-World: the seed of ``MT1`` that draws the 50 goal configurations."""
    max_episode_steps: int = DEFAULT_MAX_EPISODE_STEPS
    """Episode length before truncation."""


@dataclass(frozen=True)
class MetaWorldGoals:
    """What the lab uses of ``metaworld.MT1(task, seed=benchmark_seed)``: the task's class and its 50 goal configurations."""

    train_classes: dict
    """``{task: environment class}``, as ``MT1.train_classes``."""
    train_tasks: list
    """The 50 ``metaworld.Task`` tuples, as ``MT1.train_tasks``."""


_COMPILED_MODELS: dict[tuple, object] = {}
"""This process's compiled Meta-World models, by (file, size, modification time); handed out only as copies."""


@contextlib.contextmanager
def reused_compiled_models():
    """While active, ``mujoco.MjModel.from_xml_path(path)`` returns a copy of this process's compiled model of ``path``.

    Compiling a task's XML is 98% of building a Meta-World environment (about 0.17 s here); a copy of the compiled
    model (``copy.deepcopy``, i.e. ``mj_copyModel``) is the same model, array for array, in about a tenth of that
    (the episodes are the same bit for bit: tested). Each environment gets its own copy, since Meta-World moves the
    bodies and sites of its model at every reset. Nothing in gymnasium or Meta-World offers this, hence the patch,
    which lasts only as long as the ``with`` block.
    """
    import copy

    import mujoco

    original = mujoco.MjModel.__dict__["from_xml_path"]
    compile_xml = original.__func__

    def from_xml_path(path, *args, **kwargs):
        if args or kwargs:  # an assets dictionary: compiled as asked
            return compile_xml(path, *args, **kwargs)
        stat = os.stat(path)
        key = (os.path.realpath(path), stat.st_size, stat.st_mtime_ns)
        if key not in _COMPILED_MODELS:
            _COMPILED_MODELS[key] = compile_xml(path)
        return copy.deepcopy(_COMPILED_MODELS[key])

    mujoco.MjModel.from_xml_path = staticmethod(from_xml_path)
    try:
        yield
    finally:
        mujoco.MjModel.from_xml_path = original


def goal_cache_dir():
    """Where :func:`metaworld_goals` keeps goal sets: ``<runs>/cache/metaworld-<version>/``."""
    from labcore.core.paths import runs_root

    from labcore.sim.reset_cache import metaworld_version

    return runs_root() / "cache" / f"metaworld-{metaworld_version()}"


@functools.lru_cache(maxsize=256)
def metaworld_goals(task: str, benchmark_seed: int) -> MetaWorldGoals:
    """``MT1(task, seed=benchmark_seed)``'s goals, kept on disk once drawn.

    Drawing them resets a fresh environment 50 times (about 0.65 s); a paper-scale
    study draws a few hundred goal sets, in every worker process again, and
    Meta-World keeps no cache of its own. The goals are a pure function of the task,
    the seed and Meta-World's version (the folder's name), so a file written once
    (atomically) serves every later process; an unreadable file is drawn again.
    """
    import pickle

    import metaworld

    path = goal_cache_dir() / f"{task}_seed{int(benchmark_seed)}.pkl"
    try:
        tasks = [metaworld.Task(env_name=name, data=data) for name, data in pickle.loads(path.read_bytes())]
        if len(tasks) == GOALS_PER_SEED and all(t.env_name == task for t in tasks):
            return MetaWorldGoals({task: _metaworld_class(task)}, tasks)
    except (OSError, pickle.UnpicklingError, EOFError, ValueError, TypeError, AttributeError):
        pass
    with reused_compiled_models():
        benchmark = metaworld.MT1(task, seed=benchmark_seed)
    try:
        from labcore.core.atomic import atomic_path

        with atomic_path(path) as tmp:
            tmp.write_bytes(pickle.dumps([(t.env_name, t.data) for t in benchmark.train_tasks]))
    except OSError:  # a read-only runs folder: work without the cache
        pass
    return MetaWorldGoals(dict(benchmark.train_classes), list(benchmark.train_tasks))


def _metaworld_class(task: str):
    from metaworld import env_dict

    return env_dict.ALL_V3_ENVIRONMENTS[task]


def _declare_observed_goal(env) -> None:
    """Make a Meta-World environment's observation space the one its observations lie in.

    Meta-World 3 computes ``sawyer_observation_space`` once, when the environment
    is built and still partially observable, so the goal's three numbers (the
    last three) are declared to lie in [0, 0]. ``set_task`` with an MT1 task then
    makes it fully observable: the goal is observed, and every observation falls
    outside the declared space (gymnasium's ``check_env`` fails, and so does
    upstream's own ``gym.make("Meta-World/MT1", ...)``). Recomputing the space
    now gives the goal dimensions the task's ``goal_space`` bounds.
    """
    fresh = type(env).sawyer_observation_space.func(env)  # a functools.cached_property: compute it again, now
    env.__dict__["sawyer_observation_space"] = fresh
    env.observation_space = fresh


class MetaWorldSuccess(gym.Wrapper):
    """Casts Meta-World's ``info['success']`` (a float) to ``bool``, and honours ``reset(seed=...)``.

    Meta-World's ``reset`` ignores its seed (its own call is ``env.seed(s)``), so
    the environment's generator would stay unseeded and the Gymnasium contract
    (``reset(seed=s)`` seeds ``np_random``) fails. The goal is frozen, so the
    generator draws nothing during an episode: seeding it changes no episode.
    """

    def reset(self, *, seed: int | None = None, options=None):
        if seed is not None:
            self.env.unwrapped.seed(int(seed))
        return self.env.reset(seed=seed, options=options)

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        info["success"] = bool(info.get("success", 0.0) > 0.5)
        return obs, float(reward), terminated, truncated, info


class DMControlEnv(gym.Env):
    """A dm_control suite task as a gymnasium environment (flat float64 observations)."""

    metadata = {"render_modes": []}

    def __init__(self, domain: str, task: str, goal: int, success_reward: float = 0.9):
        from dm_control import suite

        self._domain, self._task, self._goal = domain, task, goal
        self._env = suite.load(domain, task, task_kwargs={"random": np.random.RandomState(goal)})
        self._success_reward = success_reward
        spec = self._env.action_spec()
        self.action_space = gym.spaces.Box(spec.minimum.astype(np.float32), spec.maximum.astype(np.float32), dtype=np.float32)
        size = sum(int(np.prod(v.shape)) for v in self._env.observation_spec().values())
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (size,), np.float64)

    @staticmethod
    def flat_observation(observation) -> np.ndarray:
        return np.concatenate([np.asarray(v, dtype=np.float64).ravel() for v in observation.values()])

    def reset(self, *, seed: int | None = None, options=None):
        super().reset(seed=seed)
        if seed is not None:
            # Re-seed the task in place (same initial states as a fresh suite.load with this seed): the physics
            # object must survive resets, since viewers hold its MjModel / MjData (mujoco_handles).
            self._env.task._random = np.random.RandomState(seed)
        step = self._env.reset()
        return self.flat_observation(step.observation), {"success": False}

    def step(self, action):
        step = self._env.step(np.asarray(action, dtype=np.float64))
        reward = float(step.reward or 0.0)
        info = {"success": reward >= self._success_reward}
        return self.flat_observation(step.observation), reward, False, bool(step.last()), info

    @property
    def physics(self):
        return self._env.physics


class RobosuiteEnv(gym.Env):
    """A Robosuite task as a gymnasium environment (flat float64 observations, see the module docstring)."""

    metadata = {"render_modes": []}

    def __init__(self, task: str, horizon: int):
        _drop_macro_notice()
        import robosuite

        self._task = task
        # Building the model draws the cube's size from numpy's global generator: draw it under a fixed seed,
        # so every process (every rollout worker) simulates the same cube.
        with _quiet(), _global_numpy_seed(MODEL_SEED):
            self._env = robosuite.make(
                task, robots="Panda", has_renderer=False, has_offscreen_renderer=False, use_camera_obs=False,
                use_object_obs=True, reward_shaping=True, control_freq=ROBOSUITE_CONTROL_FREQ, horizon=horizon,
                ignore_done=True, hard_reset=False,
            )
        low, high = self._env.action_spec
        self.action_space = gym.spaces.Box(low.astype(np.float32), high.astype(np.float32), dtype=np.float32)
        size = sum(n for _, n in ROBOSUITE_OBS_KEYS)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (size,), np.float64)

    @staticmethod
    def flat_observation(observation: dict) -> np.ndarray:
        parts = []
        for key, size in ROBOSUITE_OBS_KEYS:
            value = np.asarray(observation[key], dtype=np.float64).ravel()
            if value.shape != (size,):
                raise RuntimeError(f"robosuite observation {key!r} has {value.size} numbers, expected {size}: is robosuite 1.5.1 installed?")
            parts.append(value)
        return np.concatenate(parts)

    def reset(self, *, seed: int | None = None, options=None):
        super().reset(seed=seed)
        with _global_numpy_seed(seed):
            observation = self._env.reset()
        return self.flat_observation(observation), {"success": False}

    def step(self, action):
        observation, reward, _, info = self._env.step(np.asarray(action, dtype=np.float64))
        info = dict(info, success=bool(self._env._check_success()))
        return self.flat_observation(observation), float(reward), False, False, info

    @property
    def sim(self):
        return self._env.sim


MODEL_SEED = 0
"""Seed under which Robosuite builds its model (the cube's size is drawn then)."""


@contextlib.contextmanager
def _global_numpy_seed(seed: int | None):
    """Seed numpy's global generator for the block (Robosuite 1.5.1 draws from it), then restore its state."""
    state = np.random.get_state()
    if seed is not None:
        np.random.seed(seed)
    try:
        yield
    finally:
        np.random.set_state(state)


def _drop_macro_notice() -> None:
    """Robosuite warns *at import* that it has no private macro file and prints its install path
    (a machine path in every notebook that imports it); the notice asks for an optional setup
    step the lab does not need. A filter on robosuite's logger, installed before the import, drops
    exactly those records from ``robosuite/macros.py``; every other warning still shows."""
    import logging

    logger = logging.getLogger("robosuite_logs")
    if not any(getattr(f, "_lab_macro_notice", False) for f in logger.filters):
        def keep(record: logging.LogRecord) -> bool:
            return not record.pathname.replace("\\", "/").endswith("robosuite/macros.py")

        keep._lab_macro_notice = True
        logger.addFilter(keep)


@contextlib.contextmanager
def _quiet():
    """Robosuite prints controller and macro notices on construction; keep notebooks readable."""
    import io
    import logging

    logger = logging.getLogger("robosuite_logs")
    level = logger.level
    logger.setLevel(logging.ERROR)
    try:
        with contextlib.redirect_stdout(io.StringIO()):
            yield
    finally:
        logger.setLevel(level)


def check_env_id(env_id: str) -> tuple[str, str]:
    """Split a valid id into ``(simulator, name)``; raise :class:`UnknownEnvironmentError` otherwise."""
    if not isinstance(env_id, str):
        raise TypeError(f"env_id must be a string like 'metaworld/bin-picking-v3'; got {type(env_id).__name__}.")
    if env_id.startswith(METAWORLD_PREFIX):
        task = env_id[len(METAWORLD_PREFIX):]
        _require("metaworld", "metaworld")
        if task not in metaworld_task_names():
            raise _unknown(env_id, f"Meta-World has no task {task!r}")
        return "metaworld", task
    if env_id.startswith(DMC_PREFIX):
        name = env_id[len(DMC_PREFIX):]
        _require("dm_control", "dm-control")
        if name.split("-", 1)[0] in DMC_UNAVAILABLE:
            raise _unknown(env_id, f"{DMC_UNAVAILABLE[name.split('-', 1)[0]]}; pick another domain")
        if name not in dmc_task_names():
            raise _unknown(env_id, f"the dm_control suite has no task {name!r}")
        return "dmc", name
    if env_id.startswith(ROBOSUITE_PREFIX):
        task = env_id[len(ROBOSUITE_PREFIX):]
        _require("robosuite", "robosuite")
        if task not in ROBOSUITE_TASKS:
            raise _unknown(env_id, f"the lab wires up Robosuite's {', '.join(ROBOSUITE_TASKS)}, not {task!r}")
        return "robosuite", task
    raise _unknown(env_id, "the prefix is not one of metaworld/, dmc/, robosuite/")


def make_env(env_id: str, goal: int = 0, benchmark_seed: int = 0, max_episode_steps: int = DEFAULT_MAX_EPISODE_STEPS,
             reset_cache: bool | None = None) -> gym.Env:
    """Build the environment ``env_id`` with a fixed goal configuration; see the module docstring.

    ``reset_cache``: Meta-World only; restore each goal's remembered reset state instead of simulating it
    (:mod:`labcore.sim.reset_cache`; the episodes are the same bit for bit, each reset about 15x cheaper). ``None``: on,
    unless the environment variable ``LAB_RESET_CACHE`` is ``0``.
    """
    simulator, name = check_env_id(env_id)
    if max_episode_steps < 1:
        raise ValueError(f"max_episode_steps must be at least 1; got {max_episode_steps}.")
    if simulator == "metaworld":
        task = name
        if not (0 <= goal < GOALS_PER_SEED):
            raise ValueError(f"Meta-World goal must lie in 0..{GOALS_PER_SEED - 1}; got {goal}.")
        benchmark = metaworld_goals(task, int(benchmark_seed))
        with reused_compiled_models():
            env = benchmark.train_classes[task]()
        env.set_task(benchmark.train_tasks[goal])
        _declare_observed_goal(env)
        env.max_path_length = max(env.max_path_length, max_episode_steps)
        from labcore.sim.reset_cache import MetaWorldResetCache

        if reset_cache is None:
            reset_cache = os.environ.get("LAB_RESET_CACHE", "1") != "0"
        cached = MetaWorldResetCache(env, folder=goal_cache_dir() / "resets", enabled=reset_cache)
        return gym.wrappers.TimeLimit(MetaWorldSuccess(cached), max_episode_steps=max_episode_steps)
    if simulator == "robosuite":
        return gym.wrappers.TimeLimit(RobosuiteEnv(name, horizon=max_episode_steps), max_episode_steps=max_episode_steps)
    domain, task = name.split("-", 1)
    return gym.wrappers.TimeLimit(DMControlEnv(domain, task, goal), max_episode_steps=max_episode_steps)


def set_goal(env: gym.Env, spec: EnvSpec) -> None:
    """Re-target an existing Meta-World environment to ``spec``'s goal (cheaper than building a new one)."""
    if spec.env_id.startswith(METAWORLD_PREFIX):
        task = spec.env_id[len(METAWORLD_PREFIX):]
        env.unwrapped.set_task(metaworld_goals(task, int(spec.benchmark_seed)).train_tasks[spec.goal])


def gymnasium_spec(spec: EnvSpec) -> gym.envs.registration.EnvSpec:
    """The Gymnasium spec that rebuilds ``spec``'s environment with ``gym.make(spec)`` (no registration needed).

    Its entry point is :func:`make_env`, its kwargs ``spec``'s fields; Minari stores
    it with a dataset, so ``MinariDataset.recover_environment()`` returns the
    lab's environment. The time limit is already inside :func:`make_env`, and the
    environment checker is off because the lab's environments are tested here.
    """
    return gym.envs.registration.EnvSpec(
        id=spec.env_id, entry_point="labcore.sim.envs:make_env", disable_env_checker=True, order_enforce=False,
        kwargs={"env_id": spec.env_id, "goal": int(spec.goal), "benchmark_seed": int(spec.benchmark_seed),
                "max_episode_steps": int(spec.max_episode_steps)},
    )


def make_env_from_spec(spec: EnvSpec) -> gym.Env:
    return make_env(spec.env_id, goal=spec.goal, benchmark_seed=spec.benchmark_seed, max_episode_steps=spec.max_episode_steps)


def visual_geom_groups(env_id: str) -> tuple[int, ...]:
    """The geom groups the simulator's own viewer shows: MuJoCo's default 0-2, but 1-2 for Robosuite,
    which keeps its collision geoms in group 0 and hides them (``render_collision_mesh=False``)."""
    return (1, 2) if env_id.startswith(ROBOSUITE_PREFIX) else (0, 1, 2)


def mujoco_handles(env: gym.Env):
    """The raw ``(mujoco.MjModel, mujoco.MjData)`` behind any factory environment (for visualisation)."""
    base = env.unwrapped
    if isinstance(base, DMControlEnv):
        return base.physics.model.ptr, base.physics.data.ptr
    if isinstance(base, RobosuiteEnv):
        return base.sim.model._model, base.sim.data._data
    if hasattr(base, "model") and hasattr(base, "data"):
        return base.model, base.data
    raise TypeError(f"{type(base).__name__} exposes no MuJoCo model and data")
