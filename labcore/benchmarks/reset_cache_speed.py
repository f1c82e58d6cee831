"""What Meta-World's reset costs, simulated and restored from the lab's reset cache (:mod:`labcore.sim.reset_cache`).

    python -m labcore.benchmarks.reset_cache_speed [--tasks bin-picking-v3 door-open-v3 ...] [--goals 20] [--out FILE.json]

Per task, one environment with the cache off and one with it on visit the
same ``goals`` goals twice each; the second visit of the cached one is a
restore. Reported: milliseconds per simulated reset, per restored reset, per
``env.step`` (zero actions), and the reset's cost in steps.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from labcore.sim.envs import EnvSpec, make_env, set_goal


def measure(task: str, goals: int) -> dict:
    env_id = f"metaworld/{task}"
    simulated, cached = make_env(env_id, reset_cache=False), make_env(env_id)
    simulated.reset(), cached.reset()  # first resets (always simulated) outside the clocks
    for g in range(goals):  # the cached environment's first visits: simulated once, kept
        set_goal(cached, EnvSpec(env_id, goal=g))
        cached.reset()
    clocks = {"simulated": 0.0, "restored": 0.0}
    for g in range(goals):
        for name, env in (("simulated", simulated), ("restored", cached)):
            set_goal(env, EnvSpec(env_id, goal=g))
            start = time.perf_counter()
            env.reset()
            clocks[name] += time.perf_counter() - start
    action = np.zeros(simulated.action_space.shape, simulated.action_space.dtype)
    start = time.perf_counter()
    for _ in range(150):
        simulated.step(action)
    step_ms = (time.perf_counter() - start) / 150 * 1e3
    reset_ms, restore_ms = clocks["simulated"] / goals * 1e3, clocks["restored"] / goals * 1e3
    return {"simulated_reset_ms": reset_ms, "restored_reset_ms": restore_ms, "step_ms": step_ms,
            "simulated_reset_in_steps": reset_ms / step_ms, "speedup": reset_ms / restore_ms}


def main() -> None:
    from labcore.studies.policy_label import PPL_TASKS

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--tasks", nargs="+", default=list(PPL_TASKS))
    parser.add_argument("--goals", type=int, default=20)
    parser.add_argument("--out", default=None)
    args = parser.parse_args()
    results = {}
    for task in args.tasks:
        r = results[task] = measure(task, args.goals)
        print(f"{task:>18}: reset simulated {r['simulated_reset_ms']:5.1f} ms ({r['simulated_reset_in_steps']:4.0f} steps of "
              f"{r['step_ms']:.2f} ms), restored {r['restored_reset_ms']:.2f} ms ({r['speedup']:.0f}x)", flush=True)
    if args.out:
        from labcore.core.atomic import write_json_atomic

        write_json_atomic(args.out, {"goals": args.goals, "tasks": results,
                                     "command": f"python -m labcore.benchmarks.reset_cache_speed --goals {args.goals} --out {args.out}"})


if __name__ == "__main__":
    main()
