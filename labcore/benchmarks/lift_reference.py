"""Why BC on Lift fell to 37% at the paper scale, measured: BC from each scripted controller at two data sizes.

    python -m labcore.benchmarks.lift_reference [--controllers v1 v2] [--demos 200 400] [--out FILE.json]

For each controller of :data:`labcore.sim.policies.LIFT_CONTROLLERS` (``v1``: aim at
the cube's centre, hold still to grasp; ``v2``: aim 1.5 cm below it, keep moving),
exactly the paper profile's stages 1 and 2 (:mod:`labcore.studies.dpo_pipeline`: 400
demonstrations at noise 0.1 from benchmark seeds 1000 and up, BC for 150 epochs
with seed 0, log std -2) on the first 200 and on all 400 demonstrations, then
the evaluation protocol (deterministic actions, 4 x 50 episodes). For each
clone it also counts the failed episodes that end in the controller's
``descend`` phase: the clone came to rest above the cube with its fingers open,
the spot where ``v1``'s commands average across the open-to-closed jump.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")


def bc_from_controller(variant: str, demo_counts: list[int], workers: int | None, progress: bool = True) -> dict:
    """One controller: its own evaluation, then BC on the first ``n`` demonstrations for each ``n``; one record."""
    import numpy as np

    from labcore.learn.bc import BCConfig, train_bc
    from labcore.sim.models import save_policy
    from labcore.sim.policies import LIFT_CONTROLLERS, LiftScripted
    from labcore.sim.rollouts import PolicySpec, collection_jobs, evaluate, evaluation_jobs, run_jobs
    from labcore.studies.lift import DPO_SCALES, LIFT_ID

    scale = DPO_SCALES["paper"]
    ev_kwargs = dict(n_seeds=scale.eval_seeds, n_goals=scale.eval_goals, workers=workers, max_episode_steps=scale.max_episode_steps,
                     progress=progress)
    started = time.perf_counter()
    controller = evaluate(LIFT_ID, PolicySpec("scripted", 0.0, variant=variant), **ev_kwargs)
    demos = run_jobs(collection_jobs(LIFT_ID, max(demo_counts), 0, max_episode_steps=scale.max_episode_steps),
                     [PolicySpec("scripted", scale.demo_noise, variant=variant)], workers, f"{variant} demonstrations", progress)
    phase_of = LiftScripted(0.0, **LIFT_CONTROLLERS[variant]).phase
    record = {"controller": variant, "controller_success_rate": controller.success_rate,
              "demo_success_rate": float(np.mean([d.succeeded for d in demos])), "bc": {}}
    for n in demo_counts:
        policy, history = train_bc(demos[:n], BCConfig(epochs=scale.bc_epochs, seed=0, log_std=scale.bc_log_std), progress)
        with tempfile.TemporaryDirectory() as tmp:
            path = save_policy(policy, Path(tmp) / "bc.pt")
            jobs = evaluation_jobs(LIFT_ID, scale.eval_seeds, scale.eval_goals, max_episode_steps=scale.max_episode_steps)
            episodes = run_jobs(jobs, [PolicySpec("checkpoint", None, str(path))], workers, f"evaluating BC from {n}", progress)
        successes = np.array([ep.succeeded for ep in episodes])
        stuck = sum(1 for ep in episodes if not ep.succeeded and phase_of(ep.observations[-1]) == "descend")
        record["bc"][str(n)] = {"success_rate": float(successes.mean()), "episodes": int(len(successes)), "final_mse": history[-1],
                                "per_evaluation_seed": [float(successes[s * scale.eval_goals:(s + 1) * scale.eval_goals].mean())
                                                        for s in range(scale.eval_seeds)],
                                "failures_at_rest_above_the_cube": int(stuck)}
        if progress:
            print(f"  {variant}: BC from {n} demonstrations: success {successes.mean():.1%} over {len(successes)} episodes "
                  f"({stuck} of {int((~successes).sum())} failures at rest above the cube)", flush=True)
    record["seconds"] = time.perf_counter() - started
    return record


def main() -> None:
    from labcore.core.atomic import write_json_atomic
    from labcore.studies.lift import DPO_SCALES

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--controllers", nargs="+", default=["v1", "v2"])
    parser.add_argument("--demos", nargs="+", type=int, default=[200, 400])
    parser.add_argument("--workers", type=int, default=None)
    parser.add_argument("--out", default=None)
    args = parser.parse_args()
    records = []
    for variant in args.controllers:
        print(f"controller {variant}: evaluation, {max(args.demos)} demonstrations, BC", flush=True)
        records.append(bc_from_controller(variant, args.demos, args.workers))
    print("\nBC success (deterministic, 200 episodes):")
    for r in records:
        print(f"  {r['controller']} (controller alone {r['controller_success_rate']:.0%}): "
              + ", ".join(f"{n} demos {b['success_rate']:.1%}" for n, b in r["bc"].items()))
    if args.out:
        command = f"python -m labcore.benchmarks.lift_reference --controllers {' '.join(args.controllers)} --demos {' '.join(map(str, args.demos))} --out {args.out}"
        write_json_atomic(args.out, {"scale": dataclasses.asdict(DPO_SCALES["paper"]), "controllers": records, "command": command})


if __name__ == "__main__":
    main()
