"""Meta-World collection and evaluation speed against the simulator's own ``env.step`` and the course report's loop.

    python -m labcore.benchmarks.rollout_speed [--env metaworld/bin-picking-v3] [--episodes 100] [--workers 2] [--repeats 3] [--out FILE.json]

All measurements run in one process tree, one after the other, on the same
episodes (the evaluation protocol's first ``episodes`` goal configurations:
benchmark seeds 0, 1, ... x 50 goals, 150 steps each) and the same policy, a
behaviour-cloned Gaussian MLP trained here in a few seconds from scripted
demonstrations (its speed does not depend on its quality; a competent policy
makes the simulator work as it does in the lab's studies):

1. **bare env.step** (one core): Meta-World's own environment, built as the
   course report builds it, replaying the actions of the lab's evaluation
   episodes open-loop: what the simulator costs with no policy at all;
2. **course report's evaluation loop**: a faithful copy of ``evaluate.py`` of
   the course report's code (``fozziejonathan/cs234-finalproject``): one
   process, one ``MT1`` benchmark and one environment per benchmark seed
   reused for its 50 goals, the observation normalised and the policy called
   once per step (``torch.FloatTensor(...).unsqueeze(0)``, ``get_action``);
3. **labcore evaluation** (:func:`labcore.sim.rollouts.evaluate`): 1 worker, then
   ``workers`` workers; deterministic episodes stepped side by side
   (:data:`labcore.sim.rollouts.LOCKSTEP_ENVS` per worker) with one batched policy call per step,
   each goal's reset restored from the lab's reset cache (:mod:`labcore.sim.reset_cache`) instead of
   simulated; once more with the cache switched off (``LAB_RESET_CACHE=0``), every reset simulated;
4. **labcore collection** (:func:`labcore.sim.rollouts.run_jobs`): the scripted
   expert with Gaussian noise, and the BC policy sampling its Gaussian (the
   rollouts preference pairs are made of), 1 worker and ``workers`` workers.

Every variant starts with no environment and no policy built, so each pays
for building what it uses. Goal sets are the exception: the lab keeps each
``MT1`` goal set on disk once drawn (:func:`labcore.sim.envs.metaworld_goals`;
drawing one costs about 0.65 s), and so are the reset states (simulated once per goal, on the
first run on a machine); the benchmark draws both before the clocks start, while the course
report's loop draws its goals as its code does. The ratios the lab aims at: one labcore worker at
least 0.8 of the bare ``env.step`` rate, and ``workers`` labcore workers at
least twice the course report's loop. A last, instrumented one-worker run says
where the time goes (simulator steps, resets, policy, the rest).
"""

from __future__ import annotations

import argparse
import contextlib
import os
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from labcore.benchmarks.course_report_code import CourseReportPolicy, course_report_evaluation
from labcore.sim import rollouts
from labcore.sim.envs import metaworld_goals, make_env_from_spec, set_goal
from labcore.sim.reset_cache import MetaWorldResetCache
from labcore.sim.rollouts import PolicySpec, collection_jobs, default_workers, evaluation_jobs, run_jobs


def bare_env_step(task: str, episodes: list) -> tuple[float, float]:
    """Meta-World's own environment replaying ``episodes``' actions open-loop, one core: steps per second of
    ``env.step`` alone, and of whole episodes (``reset`` included: Meta-World's reset steps the simulator 500 times to
    bring the hand home, which the lab's reset cache restores instead: :mod:`labcore.benchmarks.reset_cache_speed`)."""
    import metaworld

    by_seed: dict[int, list] = {}
    for ep in episodes:
        by_seed.setdefault(ep.job.env.benchmark_seed, []).append(ep)
    envs = {}
    for seed in by_seed:  # built before the clock starts: this is the simulator alone
        mt1 = metaworld.MT1(task, seed=seed)
        envs[seed] = (mt1.train_classes[task](), mt1.train_tasks)
    steps, stepping, whole = 0, 0.0, 0.0
    for seed, eps in by_seed.items():
        env, tasks = envs[seed]
        for ep in eps:
            actions = ep.actions.astype(np.float32)
            start = time.perf_counter()
            env.set_task(tasks[ep.job.env.goal])
            env.reset(seed=ep.job.seed)
            middle = time.perf_counter()
            for a in actions:
                env.step(a)
            end = time.perf_counter()
            stepping, whole, steps = stepping + end - middle, whole + end - start, steps + len(actions)
    return steps / stepping, steps / whole


def _fresh_caches() -> None:
    rollouts.clear_process_caches()
    metaworld_goals.cache_clear()
    MetaWorldResetCache.forget()  # the files stay, as after any earlier run on this machine


def warm_reset_cache(jobs) -> None:
    """Simulate (once) and keep every goal's reset state of ``jobs`` on disk, as any earlier run on this machine has."""
    envs: dict = {}
    for job in jobs:
        key = (job.env.env_id, job.env.max_episode_steps)
        if key not in envs:
            envs[key] = make_env_from_spec(job.env)
            envs[key].reset()  # an environment's first reset is always simulated
        set_goal(envs[key], job.env)
        envs[key].reset()


@contextlib.contextmanager
def reset_cache_off():
    """Every Meta-World reset simulated, as without :mod:`labcore.sim.reset_cache` (forked workers inherit the switch)."""
    before = os.environ.get("LAB_RESET_CACHE")
    os.environ["LAB_RESET_CACHE"] = "0"
    try:
        yield
    finally:
        if before is None:
            del os.environ["LAB_RESET_CACHE"]
        else:
            os.environ["LAB_RESET_CACHE"] = before


def _timed(fn) -> tuple[float, object]:
    _fresh_caches()
    start = time.perf_counter()
    out = fn()
    return time.perf_counter() - start, out


def where_the_time_goes(jobs, spec: PolicySpec) -> dict[str, float]:
    """One instrumented worker: shares of the wall time in ``env.step``, in ``env.reset``, in the policy, and elsewhere."""
    from labcore.sim.envs import make_env_from_spec

    totals = {"simulator": 0.0, "resets": 0.0, "policy": 0.0}
    original_make, original_build = rollouts.make_env_from_spec, PolicySpec.build

    def clocked(fn, part: str):
        def counted(*args, **kwargs):
            start = time.perf_counter()
            out = fn(*args, **kwargs)
            totals[part] += time.perf_counter() - start
            return out

        return counted

    def timed_env(spec_):
        env = make_env_from_spec(spec_)
        env.step = clocked(env.step, "simulator")
        env.reset = clocked(env.reset, "resets")
        return env

    def timed_policy(self, env_id):
        policy = original_build(self, env_id)
        policy.action_distribution = clocked(policy.action_distribution, "policy")
        return policy

    rollouts.make_env_from_spec, PolicySpec.build = timed_env, timed_policy
    try:
        _fresh_caches()
        start = time.perf_counter()
        run_jobs(jobs, [spec], workers=1, progress=False)
        wall = time.perf_counter() - start
    finally:
        rollouts.make_env_from_spec, PolicySpec.build = original_make, original_build
        _fresh_caches()
    shares = {k: v / wall for k, v in totals.items()}
    shares["everything else (building environments, bookkeeping)"] = 1 - sum(shares.values())
    return shares


def measure(env_id: str, episodes: int, workers: int, noise: float, seed: int = 0, repeats: int = 3) -> dict:
    from labcore.learn.bc import BCConfig, train_bc
    from labcore.sim.models import save_policy

    task = env_id.split("/", 1)[1]
    torch.set_num_threads(1)  # every variant is one process per core
    print(f"training a BC policy for {env_id} from 50 scripted demonstrations (a few seconds)", flush=True)
    demos = run_jobs(collection_jobs(env_id, 50, seed), [PolicySpec("scripted", 0.0)], workers=workers, progress=False)
    policy, _ = train_bc(demos, BCConfig(epochs=15, seed=seed), progress=False)
    folder = Path(tempfile.mkdtemp(prefix="rollout-speed-"))
    spec = PolicySpec("checkpoint", None, str(save_policy(policy, folder / "bc.pt")))
    eval_jobs = evaluation_jobs(env_id, n_seeds=-(-episodes // 50), n_goals=min(50, episodes))[:episodes]
    for bench in {j.env.benchmark_seed for j in eval_jobs + collection_jobs(env_id, episodes, seed + 1)}:
        metaworld_goals(task, bench)  # the lab's goal-set cache, warm as after any earlier run on this machine
    warm_reset_cache(eval_jobs + collection_jobs(env_id, episodes, seed + 1))  # and its reset cache, the same
    steps = episodes * eval_jobs[0].env.max_episode_steps
    samples: dict[str, list[float]] = {}

    def record(name: str, seconds: float, n: int) -> None:
        samples.setdefault(name, []).append(n / seconds)
        print(f"  {name:<52} {n / seconds:7.0f} steps/s  ({seconds:5.1f} s)", flush=True)

    # one untimed episode of each kind first: imports and first-call costs belong to no variant
    run_jobs(eval_jobs[:1], [spec], workers=1, progress=False)
    run_jobs(collection_jobs(env_id, 1, seed + 7), [PolicySpec("scripted", noise)], workers=1, progress=False)
    report_policy = CourseReportPolicy.from_lab(policy)
    seeds = sorted({j.env.benchmark_seed for j in eval_jobs})
    # Interleaved repeats, medians: this shared host's speed drifts by 20-30% within minutes, so a ratio of two
    # variants measured minutes apart says little; every variant is measured once per repeat.
    for repeat in range(repeats):
        print(f"repeat {repeat + 1}/{repeats}: {episodes} episodes of {eval_jobs[0].env.max_episode_steps} steps on {env_id}", flush=True)
        seconds, evaluated = _timed(lambda: run_jobs(eval_jobs, [spec], workers=1, progress=False))
        record("labcore evaluation, 1 worker", seconds, steps)
        start = time.perf_counter()  # again, with the environments of the first run still built (a study's later evaluations)
        run_jobs(eval_jobs, [spec], workers=1, progress=False)
        record("labcore evaluation, 1 worker, environments built", time.perf_counter() - start, steps)
        with reset_cache_off():
            seconds, _ = _timed(lambda: run_jobs(eval_jobs, [spec], workers=1, progress=False))
        record("labcore evaluation, 1 worker, reset cache off", seconds, steps)
        bare, bare_episodes = bare_env_step(task, evaluated)
        samples.setdefault("bare env.step, 1 core", []).append(bare)
        samples.setdefault("bare episodes (reset + env.step), 1 core", []).append(bare_episodes)
        print(f"  {'bare env.step, 1 core':<52} {bare:7.0f} steps/s  (the simulator's steps alone)", flush=True)
        print(f"  {'bare episodes (reset + env.step), 1 core':<52} {bare_episodes:7.0f} steps/s  (the simulator's whole episodes)", flush=True)
        seconds, n = _timed(lambda: course_report_evaluation(task, report_policy, min(50, episodes), seeds, eval_jobs[0].env.max_episode_steps))
        record("course report evaluation loop, 1 process", seconds, n)
        seconds, _ = _timed(lambda: run_jobs(eval_jobs, [spec], workers=workers, progress=False))
        record(f"labcore evaluation, {workers} workers", seconds, steps)
        for name, policy_spec in (("scripted expert", PolicySpec("scripted", noise)), ("BC policy, sampling", spec)):
            jobs = collection_jobs(env_id, episodes, seed + 1)
            for w in (1, workers):
                seconds, _ = _timed(lambda: run_jobs(jobs, [policy_spec], workers=w, progress=False))
                record(f"labcore collection, {name}, {w} worker{'s' if w > 1 else ''}", seconds, steps)
    rates = {name: statistics.median(values) for name, values in samples.items()}
    bare, bare_episodes = rates["bare env.step, 1 core"], rates["bare episodes (reset + env.step), 1 core"]
    print(f"medians of {repeats} repeats:", flush=True)
    for name, rate in rates.items():
        print(f"  {name:<52} {rate:7.0f} steps/s", flush=True)
    one_worker = {"evaluation": rates["labcore evaluation, 1 worker"], "evaluation_environments_built": rates["labcore evaluation, 1 worker, environments built"],
                  "evaluation_reset_cache_off": rates["labcore evaluation, 1 worker, reset cache off"],
                  "collection_scripted": rates["labcore collection, scripted expert, 1 worker"],
                  "collection_bc": rates["labcore collection, BC policy, sampling, 1 worker"]}
    ratios = {
        **{f"{name}_1_worker_over_bare_env_step": rate / bare for name, rate in one_worker.items()},
        **{f"{name}_1_worker_over_bare_episodes": rate / bare_episodes for name, rate in one_worker.items()},
        f"evaluation_{workers}_workers_over_course_report_loop": rates[f"labcore evaluation, {workers} workers"]
        / rates["course report evaluation loop, 1 process"],
    }
    print("ratios:", flush=True)
    for k, v in ratios.items():
        print(f"  {k:<52} {v:5.2f}", flush=True)
    shares = {"evaluation": where_the_time_goes(eval_jobs, spec),
              "collection, scripted expert": where_the_time_goes(collection_jobs(env_id, episodes, seed + 1), PolicySpec("scripted", noise))}
    print("where one worker's time goes:", flush=True)
    for mode, parts in shares.items():
        print(f"  {mode}: " + ", ".join(f"{k} {100 * v:.0f}%" for k, v in parts.items()), flush=True)
    return {"env_id": env_id, "episodes": episodes, "steps_per_episode": eval_jobs[0].env.max_episode_steps, "workers": workers,
            "noise_std": noise, "lockstep_envs": rollouts.LOCKSTEP_ENVS, "repeats": repeats, "steps_per_s": rates,
            "steps_per_s_each_repeat": samples, "ratios": ratios, "time_shares": shares}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="metaworld/bin-picking-v3")
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--workers", type=int, default=default_workers())
    parser.add_argument("--noise", type=float, default=0.3, help="the scripted expert's action noise during collection")
    parser.add_argument("--repeats", type=int, default=3, help="interleaved repeats; medians are reported")
    parser.add_argument("--out", default=None)
    args = parser.parse_args()
    if not args.env.startswith("metaworld/"):
        parser.error("this benchmark compares against Meta-World code; for robosuite/Lift use labcore.benchmarks.rollout_throughput.")
    results = measure(args.env, args.episodes, args.workers, args.noise, repeats=args.repeats)
    if args.out:
        from labcore.core.atomic import write_json_atomic

        command = (f"python -m labcore.benchmarks.rollout_speed --env {args.env} --episodes {args.episodes} --workers {args.workers} "
                   f"--noise {args.noise} --repeats {args.repeats}")
        write_json_atomic(args.out, dict(results, command=command + f" --out {args.out}"))


if __name__ == "__main__":
    main()
