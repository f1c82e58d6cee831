"""Rolling out behaviour policies: single episodes, parallel collection, and the evaluation protocol.

Every episode is described by an :class:`EpisodeJob` (environment spec, episode
seed, which policy) so that it can run in any worker process and give the same
result: the episode seed drives both ``env.reset(seed=...)`` and the
``numpy.random.Generator`` of the action noise. Workers are processes
(:func:`labcore.core.parallel.map_in_workers`, which ends them all on an
interrupt), one per core by default; each keeps its environments
and policies alive between jobs, because building a Meta-World environment costs
about 0.17 s the first time in a process (compiling its model; later ones copy it, about 0.02 s) and its goal set
0.65 s the first time on a machine (see :mod:`labcore.sim.envs`).

Episodes of a learned (checkpoint) policy run :data:`LOCKSTEP_ENVS` at a time
in one worker (:func:`run_lockstep`), so that the policy is asked once per step
for all of them; such an episode is reproduced by its group of jobs, which
:func:`run_jobs` forms before dispatching, whatever the number of workers.
Scripted and mixture policies run episode by episode (:func:`run_episode`). The
loops write into arrays sized once per episode and compute the Gaussian
log-densities after the last step: step for step the same numbers as
:func:`labcore.sim.policies.sample_action` followed by ``env.step``, without the
per-step bookkeeping (``labcore.benchmarks.rollout_speed`` measures both
against the simulator's own ``env.step``).

Evaluation follows the course report: deterministic actions (the mean), every
goal of ``n_seeds`` benchmark seeds x 50 goals, success if any step succeeds;
the 95% interval is Wilson's (``scipy.stats.binomtest``), which stays sensible at
0% and 100%, unlike the normal approximation.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from typing import Callable, Literal, Sequence

import numpy as np

from labcore.core.parallel import map_in_workers
from labcore.sim.envs import GOALS_PER_SEED, EnvSpec, check_env_id, make_env_from_spec, set_goal
from labcore.sim.policies import BehaviourPolicy, gaussian_log_density, mixture_policy, sample_action, scripted_policy


@dataclass(frozen=True)
class PolicySpec:
    """A behaviour policy that a worker process can rebuild."""

    kind: Literal["scripted", "checkpoint", "mixture"]
    """``scripted``: the task's scripted expert; ``checkpoint``: a saved Gaussian MLP; ``mixture``: the
    bounded uniform-mixture behaviour policy of the PPL study (:class:`labcore.sim.policies.UniformMixtureScriptedPolicy`)."""
    noise_std: float | None = None
    """Gaussian action noise; for a checkpoint, ``None`` keeps the policy's own std; for ``mixture``, the squashed Gaussian's pre-tanh std."""
    checkpoint: str | None = None
    """Path of the checkpoint (``kind == 'checkpoint'``)."""
    epsilon: float | None = None
    """``mixture``: probability of the distractor at each step."""
    distractor: str = "uniform"
    """``mixture``: ``uniform`` (a uniform random action) or ``reverse`` (the expert's hand motion reversed)."""
    variant: str | None = None
    """``scripted``: a named earlier version of the expert (``robosuite/Lift``: ``"v1"``); ``None`` is the current one."""

    @staticmethod
    def parse(text: str, noise_std: float | None = None) -> "PolicySpec":
        """``'scripted'`` or a checkpoint path, as given on the command line."""
        if text == "scripted":
            return PolicySpec("scripted", 0.0 if noise_std is None else noise_std)
        if not os.path.isfile(text):
            raise FileNotFoundError(f"policy {text!r} is neither 'scripted' nor an existing checkpoint file.")
        from labcore.sim.models import load_policy

        load_policy(text)  # a bad file is refused here, with its name, before any worker starts
        return PolicySpec("checkpoint", noise_std, os.path.abspath(text))

    def build(self, env_id: str) -> BehaviourPolicy:
        if self.kind == "scripted":
            return scripted_policy(env_id, self.noise_std or 0.0, self.variant)
        if self.kind == "mixture":
            return mixture_policy(env_id, float(self.epsilon), 0.1 if self.noise_std is None else self.noise_std, self.distractor)
        if self.kind == "checkpoint":
            from labcore.sim.models import load_policy

            policy = load_policy(self.checkpoint)
            if self.noise_std is not None and policy.config.bounded:
                raise ValueError(f"{self.checkpoint} is a bounded (squashed or truncated) policy: it samples with its own std; "
                                 "leave out the noise setting.")
            return policy if self.noise_std is None else WithFixedStd(policy, self.noise_std)
        raise ValueError(f"unknown policy kind {self.kind!r}; use 'scripted', 'mixture' or 'checkpoint'.")


class WithFixedStd:
    """A policy's mean with a different, fixed noise scale."""

    def __init__(self, policy: BehaviourPolicy, noise_std: float):
        self.policy, self.noise_std = policy, float(noise_std)
        self.policy_id = f"{policy.policy_id}/noise={self.noise_std:g}"

    def action_distribution(self, obs):
        mean, _ = self.policy.action_distribution(obs)
        return mean, np.full_like(mean, self.noise_std)


@dataclass(frozen=True)
class EpisodeJob:
    """One episode to run."""

    env: EnvSpec
    """Environment and goal configuration."""
    seed: int
    """Episode seed: resets the environment and seeds the action noise."""
    policy_index: int = 0
    """Index into the list of policy specs (heterogeneous datasets mix several)."""
    deterministic: bool = False
    """Act with the mean (evaluation) instead of sampling."""


@dataclass
class Episode:
    """A recorded episode with its policy-label fields (``T`` steps)."""

    observations: np.ndarray
    """``[T+1, obs_dim]``: the reset observation, then one per step."""
    actions: np.ndarray
    """Executed (clipped) actions, ``[T, act_dim]``."""
    sampled_actions: np.ndarray
    """The Gaussian samples before clipping, ``[T, act_dim]``."""
    action_mean: np.ndarray
    """Behaviour policy mean, ``[T, act_dim]``."""
    action_std: np.ndarray
    """Behaviour policy std, ``[T, act_dim]``."""
    log_prob: np.ndarray
    """``log mu(sampled_t | s_t)`` under the behaviour policy, ``[T]``."""
    rewards: np.ndarray
    """``[T]``."""
    terminations: np.ndarray
    """``[T]`` (bool)."""
    truncations: np.ndarray
    """``[T]`` (bool)."""
    success: np.ndarray
    """``info['success']`` per step, ``[T]`` (bool)."""
    policy_id: str
    """The behaviour policy's label."""
    job: EpisodeJob
    """How to reproduce the episode."""
    episode_id: int = -1
    """Position in its dataset (set when stored)."""
    meta: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.rewards)

    @property
    def succeeded(self) -> bool:
        return bool(self.success.any())

    def discounted_return(self, gamma: float = 0.99) -> float:
        return float(np.sum(self.rewards * gamma ** np.arange(len(self.rewards))))


class _EpisodeBuffers:
    """Preallocated per-step arrays for one episode, grown if an environment runs past its announced length.

    Appending to Python lists and stacking at the end cost about a tenth of a
    simulator step; writing rows of arrays sized once per episode costs almost nothing.
    """

    def __init__(self, obs: np.ndarray, act_dim: int, capacity: int):
        obs_dim = len(obs)
        self.observations = np.empty((capacity + 1, obs_dim))
        self.observations[0] = obs
        self.per_step = {"actions": np.empty((capacity, act_dim)), "sampled_actions": np.empty((capacity, act_dim)),
                         "action_mean": np.empty((capacity, act_dim)), "action_std": np.empty((capacity, act_dim)),
                         "log_prob": np.empty(capacity), "rewards": np.empty(capacity), "terminations": np.empty(capacity, bool),
                         "truncations": np.empty(capacity, bool), "success": np.empty(capacity, bool)}

    def ensure(self, t: int) -> None:
        """Room for step ``t`` (0-based)."""
        capacity = len(self.per_step["rewards"])
        if t < capacity:
            return
        self.observations = np.concatenate([self.observations, np.empty_like(self.observations[1:])])
        self.per_step = {k: np.concatenate([v, np.empty_like(v)]) for k, v in self.per_step.items()}

    def arrays(self, steps: int) -> dict[str, np.ndarray]:
        out = {k: v[:steps].copy() for k, v in self.per_step.items()}
        out["observations"] = self.observations[:steps + 1].copy()
        return out


def run_episode(env, policy: BehaviourPolicy, job: EpisodeJob, on_step: Callable[[int], None] | None = None) -> Episode:
    """Roll out one episode of ``policy`` in ``env`` as ``job`` describes.

    ``on_step(t)``, if given, is called after the reset (``t = 0``) and after
    every step ``t = 1..T``, e.g. to capture the simulator state for a viewer.

    Step for step this is :func:`labcore.sim.policies.sample_action` followed by
    ``env.step`` (the tests compare the two bit for bit); what it saves is
    bookkeeping: arrays written in place, and the Gaussian log-densities computed
    for the whole episode at once after the last step.
    """
    rng = np.random.default_rng(job.seed)
    obs, _ = env.reset(seed=job.seed)
    if on_step is not None:
        on_step(0)
    low, high = env.action_space.low.astype(np.float64), env.action_space.high.astype(np.float64)
    action_dtype = env.action_space.dtype
    buffers = _EpisodeBuffers(np.asarray(obs, np.float64), len(low), max(1, int(job.env.max_episode_steps)))
    bounded = hasattr(policy, "sample_bounded")
    t = 0
    while True:
        buffers.ensure(t)
        row = buffers.per_step
        if bounded:
            step = sample_action(policy, obs, rng, low, high, deterministic=job.deterministic)
            sampled, executed, mean, std = step.sampled, step.executed, step.mean, step.std
            row["log_prob"][t] = step.log_prob
        else:  # sample_action's Gaussian branch, its log-density left for after the episode
            mean, std = policy.action_distribution(obs)
            mean = np.asarray(mean, dtype=np.float64)
            if job.deterministic:
                std = np.zeros_like(mean)
            else:
                std = np.asarray(std, dtype=np.float64)
                if std.shape != mean.shape:  # broadcast_to costs more than a simulator substep; most policies need none
                    std = np.broadcast_to(std, mean.shape)
            if not np.isfinite(mean).all():
                raise FloatingPointError(f"policy {policy.policy_id!r} produced a non-finite action mean {mean}.")
            sampled = mean + std * rng.standard_normal(mean.shape)
            executed = np.minimum(np.maximum(sampled, low), high)  # np.clip's result, without its dispatch overhead
        row["sampled_actions"][t], row["actions"][t], row["action_mean"][t], row["action_std"][t] = sampled, executed, mean, std
        obs, reward, terminated, truncated, info = env.step(executed.astype(action_dtype))
        buffers.observations[t + 1] = obs
        row["rewards"][t], row["terminations"][t], row["truncations"][t] = reward, terminated, truncated
        row["success"][t] = bool(info.get("success", False))
        t += 1
        if on_step is not None:
            on_step(t)
        if terminated or truncated:
            break
    arrays = buffers.arrays(t)
    if not bounded:
        arrays["log_prob"] = np.asarray(gaussian_log_density(arrays["sampled_actions"], arrays["action_mean"], arrays["action_std"]), np.float64)
    return Episode(**arrays, policy_id=policy.policy_id, job=job)


#: Episodes of a learned policy one worker steps side by side, so that the policy is called once per step for all of
#: them (one [K, obs_dim] forward pass instead of K single-row ones; a single-row pass costs about a sixth of a
#: simulator step, and right after the simulator has run, with the policy's weights out of the caches, a 5-row pass
#: still costs about a fifth of a step per row: 10 rows halve that). Jobs are grouped in their given order *before*
#: they are dispatched, so the numbers do not depend on the number of workers. A batched forward pass may round
#: differently from a single-row one in the last bit, so these episodes are reproducible as groups
#: (:func:`run_lockstep`; :func:`rerun_jobs` replays some of a run by rerunning their groups), not one by one with
#: :func:`run_episode`. With this torch on this project's CPUs every
#: batch of four rows or more gives each row the same bits (fewer rows take other kernels; tested), so groups of 10
#: give the episodes that groups of 5 gave wherever both have at least four jobs per group, as every committed
#: result's job counts do (50 or fewer goals per benchmark seed, in runs of 2-5, 20, 25, 30, 32, 50 or 64 jobs).
LOCKSTEP_ENVS = 10


def run_lockstep(envs: Sequence, policy, jobs: Sequence[EpisodeJob]) -> list[Episode]:
    """Episodes of a batchable policy in ``len(jobs)`` environments stepped side by side.

    ``policy.action_distribution(obs: [k, obs_dim]) -> (mean [k, act_dim], std)``. Each episode draws its
    noise from its own ``numpy.random.Generator`` seeded with its job's seed, in the order
    :func:`run_episode` does, and records the same fields; deterministic jobs play the mean (a bounded
    policy's ``tanh`` of it). A bounded policy samples itself (``sample_bounded``), so it can only be
    stepped side by side deterministically. An environment that finishes leaves the batch; the others go on.
    """
    if len(envs) != len(jobs) or not jobs:
        raise ValueError(f"need one environment per job; got {len(envs)} environments for {len(jobs)} jobs.")
    bounded = hasattr(policy, "sample_bounded")
    if bounded and not all(job.deterministic for job in jobs):
        raise ValueError("a bounded policy samples its own actions: step it side by side only deterministically, or use run_episode.")
    low, high = envs[0].action_space.low.astype(np.float64), envs[0].action_space.high.astype(np.float64)
    action_dtype = envs[0].action_space.dtype
    rngs = [np.random.default_rng(job.seed) for job in jobs]
    current, buffers = [], []
    for env, job in zip(envs, jobs):
        obs, _ = env.reset(seed=job.seed)
        current.append(np.asarray(obs, np.float64))
        buffers.append(_EpisodeBuffers(current[-1], len(low), max(1, int(job.env.max_episode_steps))))
    zeros = np.zeros(len(low))
    steps = [0] * len(jobs)
    active = list(range(len(jobs)))
    while active:
        mean, std = policy.action_distribution(np.stack([current[i] for i in active]))
        mean = np.asarray(mean, dtype=np.float64).reshape(len(active), len(low))
        std = np.asarray(std, dtype=np.float64)
        if std.shape != mean.shape:  # most policies return one row per observation already
            std = np.broadcast_to(std, mean.shape)
        if not np.isfinite(mean).all():
            raise FloatingPointError(f"policy {policy.policy_id!r} produced a non-finite action mean.")
        still = []
        for row, i in enumerate(active):
            t, buf, job = steps[i], buffers[i], jobs[i]
            buf.ensure(t)
            rec = buf.per_step
            if bounded:  # deterministic: the mean's tanh, as sample_bounded plays it
                sampled = executed = np.tanh(mean[row])
                row_std = zeros
            else:  # run_episode's Gaussian step
                row_std = zeros if job.deterministic else std[row]
                sampled = mean[row] + row_std * rngs[i].standard_normal(len(low))
                executed = np.minimum(np.maximum(sampled, low), high)  # np.clip's result, without its dispatch overhead
            rec["sampled_actions"][t], rec["actions"][t], rec["action_mean"][t], rec["action_std"][t] = sampled, executed, mean[row], row_std
            obs, reward, terminated, truncated, info = envs[i].step(executed.astype(action_dtype))
            current[i] = buf.observations[t + 1] = obs
            rec["rewards"][t], rec["terminations"][t], rec["truncations"][t] = reward, terminated, truncated
            rec["success"][t] = bool(info.get("success", False))
            steps[i] = t + 1
            if not (terminated or truncated):
                still.append(i)
        active = still
    episodes = []
    for buf, job, n in zip(buffers, jobs, steps):
        arrays = buf.arrays(n)
        if bounded:
            arrays["log_prob"] = np.full(n, np.inf)  # a deterministic policy's density is a Dirac delta
        else:
            arrays["log_prob"] = np.asarray(gaussian_log_density(arrays["sampled_actions"], arrays["action_mean"], arrays["action_std"]), np.float64)
        episodes.append(Episode(**arrays, policy_id=policy.policy_id, job=job))
    return episodes


# Per-process caches: environments by spec without the goal, policies by spec.
_ENVS: dict = {}
_POLICIES: dict = {}


def clear_process_caches(policies: bool = True) -> None:
    """Forget this process's built environments (and policies, unless ``policies=False``): a benchmark timing a cold
    start needs them gone."""
    _ENVS.clear()
    if policies:
        _POLICIES.clear()


def _env_key(spec: EnvSpec) -> tuple:
    """What distinguishes two cached environments: Robosuite has one task and no goal list (the episode seed places the
    cube); one Meta-World environment serves every goal and benchmark seed (re-targeted, it runs the same episodes as a
    fresh one: tested); a dm_control goal seeds the task's sampler when the environment is built."""
    if spec.env_id.startswith("robosuite/"):
        return spec.env_id, spec.max_episode_steps
    return spec.env_id, spec.max_episode_steps, spec.goal if spec.env_id.startswith("dmc/") else None


def env_for(spec: EnvSpec):
    """This process's environment for ``spec``: built once per process and kept, re-targeted to the spec's goal."""
    key = _env_key(spec)
    if key not in _ENVS:
        _ENVS[key] = make_env_from_spec(spec)
    env = _ENVS[key]
    set_goal(env, spec)  # re-targeting a built environment costs almost nothing, building one 0.02-0.17 s
    return env


def _envs_for(specs: Sequence[EnvSpec]) -> list:
    """``len(specs)`` distinct environments, one per spec (cached per process like :func:`env_for`)."""
    envs, used = [], {}
    for spec in specs:
        key = ("lockstep", *_env_key(spec))
        pool = _ENVS.setdefault(key, [])
        k = used.get(key, 0)
        if k == len(pool):
            pool.append(make_env_from_spec(spec))
        used[key] = k + 1
        set_goal(pool[k], spec)
        envs.append(pool[k])
    return envs


def _policy_key(spec: PolicySpec, env_id: str) -> tuple:
    """Cache key of a built policy; a checkpoint's key includes its file's identity, so a retrained
    checkpoint written to the same path (atomically: a new inode) is loaded afresh, not served stale."""
    if spec.kind == "checkpoint":
        stat = os.stat(spec.checkpoint)
        return spec, env_id, stat.st_ino, stat.st_mtime_ns, stat.st_size
    return spec, env_id


def _cached_policy(spec: PolicySpec, env_id: str) -> BehaviourPolicy:
    key = _policy_key(spec, env_id)
    if key not in _POLICIES:
        _POLICIES[key] = spec.build(env_id)
    return _POLICIES[key]


def _run_job(args: tuple[EpisodeJob, tuple[PolicySpec, ...]]) -> Episode:
    job, specs = args
    return run_episode(env_for(job.env), _cached_policy(specs[job.policy_index], job.env.env_id), job)


def _run_group(args: tuple[tuple[EpisodeJob, ...], tuple[PolicySpec, ...]]) -> list[Episode]:
    jobs, specs = args
    policy = _cached_policy(specs[jobs[0].policy_index], jobs[0].env.env_id)
    if hasattr(policy, "sample_bounded") and not all(job.deterministic for job in jobs):  # samples itself: one by one
        return [run_episode(env_for(job.env), policy, job) for job in jobs]
    return run_lockstep(_envs_for([job.env for job in jobs]), policy, jobs)


def lockstep_groups(jobs: Sequence[EpisodeJob], size: int) -> list[tuple[EpisodeJob, ...]]:
    """Consecutive runs of at most ``size`` jobs that share environment, benchmark seed, length and policy."""
    groups: list[list[EpisodeJob]] = []
    for job in jobs:
        last = groups[-1][-1] if groups else None
        same = last is not None and (last.env.env_id, last.env.benchmark_seed, last.env.max_episode_steps, last.policy_index) == (
            job.env.env_id, job.env.benchmark_seed, job.env.max_episode_steps, job.policy_index)
        if same and len(groups[-1]) < size:
            groups[-1].append(job)
        else:
            groups.append([job])
    return [tuple(g) for g in groups]


def init_worker() -> None:
    """Prepare a worker process for rollouts: headless rendering and one torch thread (one process per core)."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    try:
        import torch

        torch.set_num_threads(1)  # one process per core; threads inside would only compete
    except ImportError:  # pragma: no cover
        pass


def default_workers() -> int:
    """One worker per available core."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


def run_jobs(
    jobs: Sequence[EpisodeJob], policies: Sequence[PolicySpec], workers: int | None = None, desc: str = "episodes", progress: bool = True,
    lockstep: int | None = None,
) -> list[Episode]:
    """Run every job, in parallel when ``workers > 1``; results keep the order of ``jobs``.

    ``lockstep``: how many episodes of a learned (checkpoint) policy a worker steps side by side
    (:func:`run_lockstep`); ``None`` means :data:`LOCKSTEP_ENVS` for checkpoint policies and one
    (:func:`run_episode`, each episode reproducible on its own) for scripted and mixture policies, which are
    called one observation at a time anyway.
    """
    from labcore.core.progress import tqdm

    policies = tuple(policies)
    workers = default_workers() if workers is None else max(1, int(workers))
    lockstep = _lockstep_size(jobs, policies) if lockstep is None else lockstep
    if lockstep > 1:
        return _run_groups(lockstep_groups(jobs, lockstep), policies, workers, desc, progress)
    payload = [(job, policies) for job in jobs]
    if workers == 1 or len(jobs) <= 1:
        init_worker()
        return [_run_job(p) for p in tqdm(payload, desc=desc, disable=not progress)]
    chunksize = max(1, min(GOALS_PER_SEED, len(jobs) // (4 * workers)))
    for spec in {job.env for job in jobs if job.env.env_id.startswith("robosuite/")}:
        env_for(spec)  # build once here (~5 s); the forked workers inherit it instead of each building their own
    return map_in_workers(_run_job, payload, workers, chunksize=chunksize, desc=desc, progress=progress, initializer=init_worker)


def _lockstep_size(jobs: Sequence[EpisodeJob], policies: Sequence[PolicySpec]) -> int:
    """:func:`run_jobs`' default: :data:`LOCKSTEP_ENVS` when every job runs a checkpoint policy, else one."""
    # not Robosuite: an environment costs about 5 s to build there, more than side-by-side stepping saves
    batchable = all(policies[job.policy_index].kind == "checkpoint" and not job.env.env_id.startswith("robosuite/") for job in jobs)
    return LOCKSTEP_ENVS if batchable else 1


def rerun_jobs(
    jobs: Sequence[EpisodeJob], policies: Sequence[PolicySpec], indices: Sequence[int], workers: int | None = None,
    desc: str = "episodes", progress: bool = True,
) -> list[Episode]:
    """Episodes ``indices`` of ``run_jobs(jobs, policies)``, bit for bit, without running all of ``jobs``.

    Side-by-side episodes are reproducible as groups, not one by one (a batched forward pass may round
    differently from a smaller one), so this runs the whole lockstep groups that hold the wanted jobs, exactly
    as :func:`run_jobs` formed them, and returns the wanted episodes in the order of ``indices``.
    """
    policies = tuple(policies)
    indices = [int(i) for i in indices]
    bad = [i for i in indices if not 0 <= i < len(jobs)]
    if bad:
        raise IndexError(f"rerun_jobs: job indices {bad} are outside the {len(jobs)} jobs given; pass the run's full job list.")
    lockstep = _lockstep_size(jobs, policies)
    if lockstep == 1:  # each episode is reproducible on its own
        return run_jobs([jobs[i] for i in indices], policies, workers, desc, progress, lockstep=1)
    groups = lockstep_groups(jobs, lockstep)
    starts = np.cumsum([0] + [len(group) for group in groups[:-1]])
    needed = sorted({int(g) for g in np.searchsorted(starts, indices, side="right") - 1})
    episodes = iter(_run_groups([groups[g] for g in needed], policies, default_workers() if workers is None else max(1, int(workers)),
                                desc, progress))
    by_job = {int(starts[g]) + k: next(episodes) for g in needed for k in range(len(groups[g]))}
    return [by_job[i] for i in indices]


def _run_groups(groups, policies, workers: int, desc: str, progress: bool) -> list[Episode]:
    """Lockstep groups over workers; one progress step per group, episodes flattened back into job order."""
    from labcore.core.progress import tqdm

    payload = [(group, policies) for group in groups]
    if workers == 1 or len(groups) <= 1:
        init_worker()
        results = [_run_group(p) for p in tqdm(payload, desc=desc, disable=not progress)]
    else:
        # whole benchmark seeds per chunk where possible: each worker then loads each goal set at most once
        per_seed = max(1, -(-GOALS_PER_SEED // len(groups[0])))
        chunksize = per_seed if len(groups) >= per_seed * workers else max(1, len(groups) // (2 * workers))
        largest: dict = {}
        for group in groups:
            if group[0].env.env_id.startswith("metaworld/"):
                key = (group[0].env.env_id, group[0].env.max_episode_steps)
                largest[key] = max(largest.get(key, group), group, key=len)
        for group in largest.values():  # built here once per process; forked workers inherit them
            _envs_for([job.env for job in group])
        results = map_in_workers(_run_group, payload, workers, chunksize=chunksize, desc=desc, progress=progress, initializer=init_worker)
    return [episode for group in results for episode in group]


def episode_seed(root_seed: int, index: int) -> int:
    """A 32-bit seed for episode ``index`` of a run seeded with ``root_seed`` (independent streams).

    32 bits because dm_control seeds a legacy ``RandomState`` with it.
    """
    return int(np.random.SeedSequence([int(root_seed), int(index)]).generate_state(1, dtype=np.uint32)[0])


def collection_jobs(
    env_id: str, n_episodes: int, seed: int, policy_indices: Sequence[int] | None = None,
    benchmark_seeds: Sequence[int] | None = None, max_episode_steps: int = 150, deterministic: bool = False,
) -> list[EpisodeJob]:
    """Jobs cycling through the 50 goals of the given benchmark seeds (default: seeds ``1000 + seed, ...``).

    Collection uses benchmark seeds from 1000 up so that the goal configurations
    of training data never coincide with the evaluation seeds 0, 1, 2, ...
    """
    check_env_id(env_id)
    if n_episodes < 1:
        raise ValueError(f"n_episodes must be at least 1; got {n_episodes}.")
    n_bench = -(-n_episodes // GOALS_PER_SEED)
    benchmark_seeds = list(benchmark_seeds) if benchmark_seeds is not None else [1000 + seed + k for k in range(n_bench)]
    policy_indices = list(policy_indices) if policy_indices is not None else [0] * n_episodes
    if len(policy_indices) != n_episodes:
        raise ValueError("policy_indices must give one policy per episode.")
    jobs = []
    for i in range(n_episodes):
        bench = benchmark_seeds[(i // GOALS_PER_SEED) % len(benchmark_seeds)]
        spec = EnvSpec(env_id, goal=i % GOALS_PER_SEED, benchmark_seed=bench, max_episode_steps=max_episode_steps)
        jobs.append(EpisodeJob(spec, seed=episode_seed(seed, i), policy_index=policy_indices[i], deterministic=deterministic))
    return jobs


@dataclass(frozen=True)
class EvaluationResult:
    """Outcome of :func:`evaluate`."""

    success_rate: float
    """Share of episodes with success at any step."""
    ci95: tuple[float, float]
    """Wilson 95% interval of the success rate."""
    episodes: int
    """Number of evaluation episodes."""
    mean_return: float
    """Mean undiscounted episode return."""
    successes: np.ndarray
    """Per-episode success, ``[episodes]`` (bool), in job order (seed-major, then goal)."""

    def as_dict(self) -> dict:
        return {"success_rate": self.success_rate, "ci95": list(self.ci95), "episodes": self.episodes, "mean_return": self.mean_return}


def share_at_limits(actions: np.ndarray, tolerance: float = 1e-3) -> float:
    """Share of the entries of ``actions: [T, d]`` with ``|a| >= 1 - tolerance``: commands pinned at the action box's edge."""
    actions = np.asarray(actions, dtype=np.float64)
    if actions.ndim != 2 or np.isnan(actions).any():
        raise ValueError(f"actions must be a [T, d] array without NaNs; got shape {actions.shape}"
                         + (" with NaNs" if actions.size and np.isnan(actions).any() else "") + ".")
    return float(np.mean(np.abs(actions) >= 1 - tolerance))


def wilson_interval(successes: int, trials: int, confidence: float = 0.95) -> tuple[float, float]:
    """Wilson score interval for a binomial proportion (``scipy.stats.binomtest``)."""
    from scipy.stats import binomtest

    if trials < 1:
        raise ValueError("need at least one trial for a confidence interval.")
    ci = binomtest(int(successes), int(trials)).proportion_ci(confidence_level=confidence, method="wilson")
    return float(ci.low), float(ci.high)


def evaluation_jobs(env_id: str, n_seeds: int, n_goals: int = GOALS_PER_SEED, first_seed: int = 0, max_episode_steps: int = 150) -> list[EpisodeJob]:
    """The evaluation protocol's episodes: deterministic, goals ``0..n_goals-1`` of benchmark seeds ``first_seed..``, seed-major."""
    check_env_id(env_id)
    if n_seeds < 1 or not (1 <= n_goals <= GOALS_PER_SEED):
        raise ValueError(f"need n_seeds >= 1 and 1 <= n_goals <= {GOALS_PER_SEED}; got {n_seeds}, {n_goals}.")
    return [EpisodeJob(EnvSpec(env_id, goal=g, benchmark_seed=s, max_episode_steps=max_episode_steps), seed=s * GOALS_PER_SEED + g, deterministic=True)
            for s in range(first_seed, first_seed + n_seeds) for g in range(n_goals)]


def evaluate(
    env_id: str, policy: PolicySpec, n_seeds: int, n_goals: int = GOALS_PER_SEED, first_seed: int = 0,
    workers: int | None = None, max_episode_steps: int = 150, progress: bool = True,
) -> EvaluationResult:
    """The evaluation protocol: deterministic actions on ``n_seeds x n_goals`` goal configurations."""
    episodes = run_jobs(evaluation_jobs(env_id, n_seeds, n_goals, first_seed, max_episode_steps), [policy], workers=workers,
                        desc=f"evaluating on {env_id}", progress=progress)
    successes = np.array([ep.succeeded for ep in episodes])
    return EvaluationResult(
        success_rate=float(successes.mean()), ci95=wilson_interval(int(successes.sum()), len(successes)),
        episodes=len(successes), mean_return=float(np.mean([ep.rewards.sum() for ep in episodes])), successes=successes,
    )


def difference_interval(a: dict, b: dict) -> tuple[float, float, float]:
    """``p_a - p_b`` of two evaluation entries (``success_rate``, Wilson ``ci95``) with Newcombe's 95% interval: ``(d, low, high)``.

    ``low = d - sqrt((p_a - l_a)^2 + (u_b - p_b)^2)``, ``high = d + sqrt((u_a - p_a)^2 + (p_b - l_b)^2)`` (Newcombe 1998, method
    10). Unlike the normal approximation it does not shrink to a point when both rates are 0 or 1.
    """
    pa, pb = a["success_rate"], b["success_rate"]
    (la, ua), (lb, ub) = a["ci95"], b["ci95"]
    d = pa - pb
    return d, d - float(np.hypot(pa - la, ub - pb)), d + float(np.hypot(ua - pa, pb - lb))
