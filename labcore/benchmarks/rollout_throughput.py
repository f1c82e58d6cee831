"""Robosuite collection and evaluation throughput against a plain loop, and against raw ``mujoco.mj_step``.

Meta-World's speed is measured by :mod:`labcore.benchmarks.rollout_speed`, against the simulator's own
``env.step`` and the course report's evaluation loop; this benchmark stays for Robosuite Lift, whose
environments cost about 5 s to build (notebook 05 reads its result).

    python -m labcore.benchmarks.rollout_throughput [--env robosuite/Lift] [--episodes 100] [--max-steps 150] [--out FILE.json]

Three measurements over the same episodes (same goals, same seeds, same policy):

1. **plain loop**: one process, a fresh environment per episode, the policy
   called step by step: what one would write first (Robosuite: one
   environment built with robosuite's defaults, so a hard reset per episode);
2. **labcore, 1 worker**: the same code path as 3 in one process (environments
   reused across goals), which separates the gain of reuse from that of parallelism;
3. **labcore**: :func:`labcore.sim.rollouts.run_jobs` with one worker per core and
   environments reused across goals (collection: noisy scripted expert;
   evaluation: deterministic);
3. **ceiling**: ``mujoco.mj_step`` on the same model in a bare loop, converted
   to environment steps by the environment's frame skip.

It prints steps per second for each and the ratios, and can write them to JSON.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from labcore.sim.envs import make_env_from_spec, mujoco_handles
from labcore.sim.policies import sample_action, scripted_policy
from labcore.sim.rollouts import PolicySpec, collection_jobs, default_workers, run_jobs


def plain_robosuite_loop(jobs, noise_std: float) -> int:
    """Robosuite as its README would have it: one environment with the default hard reset, stepped in a loop."""
    import robosuite

    from labcore.sim.envs import ROBOSUITE_CONTROL_FREQ, RobosuiteEnv

    task = jobs[0].env.env_id.split("/", 1)[1]
    env = robosuite.make(task, robots="Panda", has_renderer=False, has_offscreen_renderer=False, use_camera_obs=False,
                         use_object_obs=True, reward_shaping=True, control_freq=ROBOSUITE_CONTROL_FREQ, horizon=jobs[0].env.max_episode_steps)
    low, high = env.action_spec
    steps = 0
    for job in jobs:
        policy = scripted_policy(job.env.env_id, noise_std)
        rng = np.random.default_rng(job.seed)
        obs = RobosuiteEnv.flat_observation(env.reset())
        for _ in range(job.env.max_episode_steps):
            action = sample_action(policy, obs, rng, low, high, deterministic=job.deterministic).executed
            obs = RobosuiteEnv.flat_observation(env.step(action)[0])
            steps += 1
    return steps


def plain_loop(jobs, noise_std: float) -> int:
    """One process, a fresh environment per episode (Robosuite: one environment, hard resets; building one costs ~5 s)."""
    if jobs[0].env.env_id.startswith("robosuite/"):
        return plain_robosuite_loop(jobs, noise_std)
    steps = 0
    for job in jobs:
        env = make_env_from_spec(job.env)
        policy = scripted_policy(job.env.env_id, noise_std)
        rng = np.random.default_rng(job.seed)
        obs, _ = env.reset(seed=job.seed)
        low, high = env.action_space.low, env.action_space.high
        done = False
        while not done:
            action = sample_action(policy, obs, rng, low, high, deterministic=job.deterministic).executed
            obs, _, terminated, truncated, _ = env.step(action.astype(np.float32))
            steps += 1
            done = terminated or truncated
    return steps


def mj_step_ceiling(env_id: str, seconds: float = 2.0) -> tuple[float, int]:
    import mujoco

    from labcore.sim.envs import EnvSpec

    env = make_env_from_spec(EnvSpec(env_id))
    env.reset(seed=0)
    model, data = mujoco_handles(env)
    if env_id.startswith("robosuite/"):  # simulation steps per control step: 0.05 s / 0.002 s at 20 Hz
        frame_skip = int(round(env.unwrapped._env.control_timestep / env.unwrapped._env.model_timestep))
    else:
        frame_skip = int(getattr(env.unwrapped, "frame_skip", 1))
    n, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        for _ in range(1000):
            mujoco.mj_step(model, data)
        n += 1000
    return n / (time.perf_counter() - start), frame_skip


def measure(env_id: str, episodes: int, noise_std: float, workers: int, max_episode_steps: int = 150) -> dict:
    results = {"env_id": env_id, "episodes": episodes, "workers": workers, "noise_std": noise_std, "max_episode_steps": max_episode_steps}
    for mode, deterministic in (("collection", False), ("evaluation", True)):
        jobs = collection_jobs(env_id, episodes, seed=0, deterministic=deterministic, max_episode_steps=max_episode_steps)
        start = time.perf_counter()
        steps = plain_loop(jobs, noise_std)
        plain = steps / (time.perf_counter() - start)
        from labcore.sim import rollouts

        rollouts.clear_process_caches(policies=False)  # every variant builds its environments afresh
        start = time.perf_counter()
        eps = run_jobs(jobs, [PolicySpec("scripted", noise_std)], workers=1, desc=mode, progress=False)
        single = sum(len(e) for e in eps) / (time.perf_counter() - start)
        rollouts.clear_process_caches(policies=False)
        start = time.perf_counter()
        eps = run_jobs(jobs, [PolicySpec("scripted", noise_std)], workers=workers, desc=mode, progress=False)
        ours = sum(len(e) for e in eps) / (time.perf_counter() - start)
        results[mode] = {"plain_steps_per_s": plain, "labcore_1_worker_steps_per_s": single, "labcore_steps_per_s": ours,
                         "speedup": ours / plain, "parallel_speedup": ours / single}
        print(f"{mode:>10}: plain loop {plain:7.0f} steps/s | labcore 1 worker {single:7.0f} | labcore {workers} workers {ours:7.0f} | "
              f"ratio vs plain {ours / plain:.2f}x, vs 1 worker {ours / single:.2f}x")
    raw, frame_skip = mj_step_ceiling(env_id)
    ceiling = raw / frame_skip
    results["mj_step"] = {"mj_steps_per_s": raw, "frame_skip": frame_skip, "env_step_equivalent_per_s": ceiling}
    for mode in ("collection", "evaluation"):
        results[mode]["share_of_single_core_ceiling"] = results[mode]["labcore_steps_per_s"] / ceiling
    print(f"   ceiling: raw mj_step {raw:8.0f}/s on one core = {ceiling:.0f} env steps/s (frame skip {frame_skip}); "
          f"labcore collection reaches {results['collection']['share_of_single_core_ceiling']:.2f}x of one core's ceiling")
    return results


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="robosuite/Lift")
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--noise", type=float, default=0.3)
    parser.add_argument("--workers", type=int, default=default_workers())
    parser.add_argument("--max-steps", type=int, default=150)
    parser.add_argument("--out", default=None)
    args = parser.parse_args()
    results = measure(args.env, args.episodes, args.noise, args.workers, args.max_steps)
    if args.out:
        from labcore.core.atomic import write_json_atomic

        write_json_atomic(args.out, dict(results, command=f"python -m labcore.benchmarks.rollout_throughput --env {args.env} --episodes {args.episodes} --noise {args.noise} --workers {args.workers} --max-steps {args.max_steps}"))


if __name__ == "__main__":
    main()
