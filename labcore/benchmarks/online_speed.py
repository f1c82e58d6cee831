"""What an online run of notebook 07 costs: environment steps, SAC updates, and the two loops, in one run.

    python -m labcore.benchmarks.online_speed --out assets/results/benchmark_online_speed.json

Measured on one process with the torch threads it is given (``--threads``):
the bare ``env.step`` rate of the task with random actions (the baseline),
SAC updates per second at the lab's sizes (256x256 networks, batch 256), and
PEBBLE's and online PPL's whole loops (steps per second of the environment,
teacher sessions and evaluations included), each printed as a ratio to the
baseline. Timings only; nothing here is asserted.
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import numpy as np
import torch

from labcore.core.atomic import write_json_atomic
from labcore.data.labels import Teacher
from labcore.online.common import GoalEnvironments
from labcore.online.contrastive import run_online_preferences
from labcore.online.pebble import run_pebble
from labcore.online.sac import ReplayBuffer, SACAgent
from labcore.studies.equal_feedback import ONLINE_SCALES


def bare_steps_per_second(env_id: str, steps: int, max_episode_steps: int, seed: int = 0) -> float:
    envs = GoalEnvironments(env_id, max_episode_steps)
    rng = np.random.default_rng(seed)
    envs.reset(0)
    actions = rng.uniform(-1, 1, size=(steps, envs.action_size))
    started = time.perf_counter()
    for t in range(steps):
        _, _, terminated, truncated, _ = envs.step(actions[t])
        if terminated or truncated:
            envs.reset(0)
    return steps / (time.perf_counter() - started)


def sac_updates_per_second(obs_dim: int, act_dim: int, config, updates: int, seed: int = 0) -> float:
    rng = np.random.default_rng(seed)
    buffer = ReplayBuffer(obs_dim, act_dim, 10_000)
    for _ in range(10_000):
        buffer.add(rng.normal(size=obs_dim), rng.uniform(-1, 1, act_dim), rng.normal(), 0.0, rng.normal(size=obs_dim), False)
    agent = SACAgent(obs_dim, act_dim, config, seed)
    for _ in range(10):  # warm-up: first calls allocate
        agent.update(buffer.sample(config.batch_size, rng))
    started = time.perf_counter()
    for _ in range(updates):
        agent.update(buffer.sample(config.batch_size, rng))
    return updates / (time.perf_counter() - started)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--env", default="metaworld/reach-v3")
    p.add_argument("--steps", type=int, default=4500, help="environment steps of each loop")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--out", default=None)
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    scale = ONLINE_SCALES["lab"]
    pebble = dataclasses.replace(scale.pebble, total_steps=args.steps, seed_steps=500, unsup_steps=1000, interact_every=1000,
                                 max_feedback=150, eval_every=args.steps, eval_episodes=2)
    online = dataclasses.replace(scale.config_for("ppl"), total_steps=args.steps, max_feedback=150, eval_every=args.steps, eval_episodes=2)
    env_rate = bare_steps_per_second(args.env, 3000, pebble.max_episode_steps)
    envs = GoalEnvironments(args.env, pebble.max_episode_steps)
    update_rate = sac_updates_per_second(envs.observation_size, envs.action_size, pebble.sac, 300)
    started = time.perf_counter()
    run_pebble(args.env, pebble, Teacher(), 0)
    pebble_rate = args.steps / (time.perf_counter() - started)
    started = time.perf_counter()
    run_online_preferences("ppl", args.env, online, Teacher(), 0)
    ppl_rate = args.steps / (time.perf_counter() - started)
    record = {"env_id": args.env, "threads": args.threads, "bare_env_steps_per_s": round(env_rate, 1),
              "sac_updates_per_s": round(update_rate, 1), "pebble_loop_steps_per_s": round(pebble_rate, 1),
              "online_ppl_loop_steps_per_s": round(ppl_rate, 1),
              "ratios_to_bare_env_step": {"pebble": round(pebble_rate / env_rate, 4), "online_ppl": round(ppl_rate / env_rate, 4)},
              "sac": dataclasses.asdict(pebble.sac), "steps": args.steps,
              "command": "python -m labcore.benchmarks.online_speed" + (f" --out {args.out}" if args.out else "")}
    print(f"bare env.step {env_rate:.0f}/s; SAC update {update_rate:.1f}/s ({pebble.sac.hidden}, batch {pebble.sac.batch_size}); "
          f"PEBBLE loop {pebble_rate:.1f} steps/s ({pebble_rate / env_rate:.3f} of env.step); "
          f"online PPL loop {ppl_rate:.1f} steps/s ({ppl_rate / env_rate:.3f}); PPL / PEBBLE {ppl_rate / pebble_rate:.1f}x")
    if args.out:
        write_json_atomic(args.out, record)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
