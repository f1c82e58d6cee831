"""How much does PPO's final policy depend on PPO's own random seed? Notebook 03's live run, repeated.

    python -m labcore.benchmarks.ppo_seed_spread --profile lab --ppo-seeds 0 1 2 3 4 --out assets/results/ppo_seed_spread_lab.json

Notebook 03 trains RLHF with PPO once, on one seed. PPO's rounds are short (``lab``: 15 rounds of 32
episodes) and its rollouts are sampled, so where its final policy ends up is itself a random quantity.
This runs notebook 03's stages 1-3 once (pipeline seed 0: demonstrations, the BC reference, the reference's
rollouts and pairs), fits the Bradley-Terry reward model once, then runs PPO on that same learned reward
with each of ``--ppo-seeds`` and evaluates every final policy with notebook 03's protocol (deterministic
actions, the profile's evaluation goals). Only PPO's seed changes between the runs, so the spread of the
final success rates is the spread PPO alone adds. ``--reference`` reuses a BC checkpoint the same pipeline
seed made (``runs/03_dpo/lab/bc.pt`` after notebook 03 ran) instead of training it again.
"""

from __future__ import annotations

import argparse
import time

from labcore.learn.ppo import ppo_finetune
from labcore.sim.models import load_policy
from labcore.studies.dpo_pipeline import (SCALES, collect_demonstrations, evaluate_method, ppo_config, reference_rollouts_and_pairs, rlhf_config,
                               train_reference)
from labcore.learn.rlhf import train_reward_model

ENV_ID = "metaworld/bin-picking-v3"


def spread(profile: str, ppo_seeds: list[int], seed: int = 0, reference_path: str | None = None, progress: bool = True) -> dict:
    """Train the reward model once (pipeline ``seed``), PPO once per entry of ``ppo_seeds``; evaluate BC and each PPO policy."""
    if not ppo_seeds:
        raise ValueError("give at least one PPO seed (--ppo-seeds 0 1 2).")
    scale = SCALES[profile]
    timings: dict[str, float] = {}
    clock = time.perf_counter()
    if reference_path:
        print(f"reusing the BC reference {reference_path}", flush=True)
        reference = load_policy(reference_path)
    else:
        print("stages 1-2: demonstrations and the BC reference", flush=True)
        reference, _ = train_reference(collect_demonstrations(ENV_ID, scale, seed, progress=progress), scale, seed, progress)
    print("stage 3: the reference's rollouts and pairs", flush=True)
    prefs = reference_rollouts_and_pairs(ENV_ID, reference, scale, seed, progress=progress)
    timings["reference_and_pairs"] = time.perf_counter() - clock
    clock = time.perf_counter()
    reward_model, _ = train_reward_model(prefs.data, prefs.strict_index, rlhf_config(scale, seed), progress)
    timings["reward_model"] = time.perf_counter() - clock
    bc = evaluate_method("bc", reference, None, ENV_ID, scale, progress=progress)
    runs = {}
    for ppo_seed in ppo_seeds:
        print(f"PPO with seed {ppo_seed}", flush=True)
        clock = time.perf_counter()
        policy, history = ppo_finetune(reference, reward_model, ENV_ID, ppo_config(scale, ppo_seed), None, [], progress)
        entry = evaluate_method("rlhf_ppo", policy, history, ENV_ID, scale, progress=progress)
        entry["train_s"] = time.perf_counter() - clock
        runs[str(ppo_seed)] = entry
        print(f"  final policy {entry['success_rate']:.0%} (Wilson 95% {entry['ci95'][0]:.0%}-{entry['ci95'][1]:.0%}); "
              f"BC {bc['success_rate']:.0%}", flush=True)
    rates = [r["success_rate"] for r in runs.values()]
    return {"env_id": ENV_ID, "profile": profile, "seed": seed, "bc": bc, "ppo_by_seed": runs,
            "ppo_success_min": min(rates), "ppo_success_max": max(rates), "timings_s": timings,
            "same": "BC reference, pairs and reward model (pipeline seed); only PPO's seed differs"}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--profile", default="lab", choices=sorted(SCALES))
    parser.add_argument("--ppo-seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    parser.add_argument("--reference", default=None, help="a BC checkpoint made by the same pipeline seed (skips stages 1-2)")
    parser.add_argument("--out", default=None)
    args = parser.parse_args()
    result = spread(args.profile, args.ppo_seeds, reference_path=args.reference)
    print(f"PPO's final success over seeds {args.ppo_seeds}: {result['ppo_success_min']:.0%} to {result['ppo_success_max']:.0%}; "
          f"BC {result['bc']['success_rate']:.0%}")
    if args.out:
        from labcore.core.atomic import write_json_atomic

        seeds = " ".join(map(str, args.ppo_seeds))
        reuse = f" --reference {args.reference}" if args.reference else ""
        write_json_atomic(args.out, dict(result, command=f"python -m labcore.benchmarks.ppo_seed_spread --profile {args.profile} "
                                                         f"--ppo-seeds {seeds}{reuse} --out {args.out}"))


if __name__ == "__main__":
    main()
