"""Reference-policy survey: the scripted expert and its BC clone on every task the lab uses.

    python -m labcore.studies.survey --out assets/results/reference_policies.json [--seeds 10] [--demos 500] [--demo-noise 0.1]

For each task: evaluate the noise-free scripted expert (deterministic, ``seeds x 50``
goals on benchmark seeds 0..seeds-1), collect ``demos`` demonstrations with
action noise ``demo_noise`` on benchmark seeds from 1000 up (disjoint goals),
train BC (the course report's recipe, targets the expert's intended actions), and evaluate
it the same way. Writes one JSON with every number and the command.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from dataclasses import asdict

from labcore.learn.bc import BCConfig, train_bc
from labcore.sim.envs import LAB_METAWORLD_TASKS
from labcore.sim.models import save_policy
from labcore.sim.rollouts import PolicySpec, collection_jobs, evaluate, run_jobs

DEFAULT_TASKS = tuple(f"metaworld/{t}" for t in LAB_METAWORLD_TASKS) + ("dmc/point_mass-easy",)


def survey_task(env_id: str, seeds: int, demos: int, demo_noise: float, seed: int, workers: int | None) -> dict:
    start = time.perf_counter()
    expert = evaluate(env_id, PolicySpec("scripted", 0.0), n_seeds=seeds, workers=workers, progress=False)
    episodes = run_jobs(collection_jobs(env_id, demos, seed), [PolicySpec("scripted", demo_noise)], workers=workers, progress=False)
    config = BCConfig(seed=seed)
    policy, history = train_bc(episodes, config, progress=False)
    with tempfile.TemporaryDirectory() as tmp:
        path = save_policy(policy, f"{tmp}/bc.pt")
        bc = evaluate(env_id, PolicySpec("checkpoint", None, str(path)), n_seeds=seeds, workers=workers, progress=False)
    return {
        "scripted_expert": expert.as_dict(),
        "demonstrations": {"episodes": demos, "noise_std": demo_noise, "success_rate": sum(e.succeeded for e in episodes) / demos},
        "bc": dict(bc.as_dict(), final_mse=history[-1], config=asdict(config)),
        "seconds": time.perf_counter() - start,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--tasks", nargs="+", default=list(DEFAULT_TASKS))
    parser.add_argument("--seeds", type=int, default=10)
    parser.add_argument("--demos", type=int, default=500)
    parser.add_argument("--demo-noise", type=float, default=0.1)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--workers", type=int, default=None)
    parser.add_argument("--out", required=True)
    args = parser.parse_args()
    from labcore.core.atomic import write_json_atomic

    results = {"command": " ".join(["python -m labcore.studies.survey"] + sys.argv[1:]), "tasks": {}}
    for env_id in args.tasks:
        r = survey_task(env_id, args.seeds, args.demos, args.demo_noise, args.seed, args.workers)
        results["tasks"][env_id] = r
        print(f"{env_id}: expert {r['scripted_expert']['success_rate']:.1%}, BC {r['bc']['success_rate']:.1%} "
              f"(CI {r['bc']['ci95'][0]:.1%}-{r['bc']['ci95'][1]:.1%}), {r['seconds']:.0f}s", flush=True)
        write_json_atomic(args.out, results)  # partial results survive an interruption


if __name__ == "__main__":
    main()
