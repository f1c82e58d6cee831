"""One epoch of DPO, batched over pairs (labcore) against the course report's per-pair loop.

    python -m labcore.benchmarks.dpo_epoch [--pairs 5000] [--episodes 1000] [--steps 150] [--repeats 3] [--out FILE.json]

The pair set has the paper profile's shape (1,000 reference rollouts of 150
steps, about 5,000 success-versus-failure pairs); the values are random, since
the cost of an epoch does not depend on them. Both versions do the same
updates: minibatches of 32 pairs, DPO on per-step-mean log-probabilities, Adam,
gradient clipping. The baseline is the course report's own training loop
(:func:`labcore.benchmarks.course_report_code.course_report_dpo_epoch`: a
Python loop over the pairs of each minibatch, each trajectory copied and
normalised in numpy, four ``torch.distributions.Normal`` passes with argument
validation and four ``.item()`` calls per pair, the gradient norm read out per
minibatch); its per-epoch diagnostics, validation and evaluation are left out,
which flatters it. labcore caches the reference once and evaluates all 64
segments of a minibatch in one pass, in float32 and with the forward pass in
bfloat16 (``precision="bfloat16"``, :func:`labcore.learn.pair_training.bfloat16_mean`; it
pays off only on CPUs with bfloat16 matrix units, and is many times slower where
bfloat16 is emulated). It prints both, and which of them the pipeline's default
(:func:`labcore.core.precision.machine_precision`) picks on this machine. All run in one process with the same
allocator settings (:func:`labcore.core.allocator.keep_freed_memory`) and after the
same warm-up, and are repeated, interleaved; the medians are reported.
"""

from __future__ import annotations

import argparse
import statistics
import time
from dataclasses import replace

import torch

from labcore.core.allocator import keep_freed_memory
from labcore.core.precision import bfloat16_units, machine_precision
from labcore.learn.pair_training import EpisodeTensors, PairIndex, PreferenceConfig, train_preferences
from labcore.sim.models import GaussianMLPPolicy


def make_data(episodes: int, steps: int, pairs: int, seed: int = 0) -> tuple[EpisodeTensors, PairIndex]:
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(episodes, steps, 39, generator=g)
    actions = torch.randn(episodes, steps, 4, generator=g).clamp(-1, 1)
    ones = torch.ones(episodes, steps)
    data = EpisodeTensors(obs, actions, ones, actions.clone(), torch.full_like(actions, 0.37), ones.clone())
    w = torch.randint(0, episodes, (pairs,), generator=g)
    l = torch.randint(0, episodes, (pairs,), generator=g)
    window = torch.ones(pairs, steps)
    return data, PairIndex(w, l, window, window.clone())


def course_report_pairs(data: EpisodeTensors, pairs: PairIndex) -> list[dict]:
    """The pair list the course report's ``train_dpo`` iterates over: numpy arrays per trajectory, float64 observations."""
    obs, actions = data.obs.double().numpy(), data.actions.numpy()
    return [{"chosen": {"observations": obs[w], "actions": actions[w], "success": True},
             "rejected": {"observations": obs[l], "actions": actions[l], "success": False}, "label": 1.0}
            for w, l in zip(pairs.episode_w.tolist(), pairs.episode_l.tolist())]


def per_pair_loop_epoch(reference: GaussianMLPPolicy, pair_list: list[dict], cfg: PreferenceConfig) -> None:
    """One epoch of the course report's own DPO loop (:func:`labcore.benchmarks.course_report_code.course_report_dpo_epoch`)."""
    import copy

    import numpy as np

    from labcore.benchmarks.course_report_code import CourseReportPolicy, course_report_dpo_epoch

    ref_policy = CourseReportPolicy.from_lab(reference)
    policy = copy.deepcopy(ref_policy)
    for p in ref_policy.parameters():
        p.requires_grad = False
    policy.log_std.requires_grad = False
    optimizer = torch.optim.Adam([p for p in policy.parameters() if p.requires_grad], lr=cfg.lr)
    obs_dim = pair_list[0]["chosen"]["observations"].shape[1]
    course_report_dpo_epoch(policy, ref_policy, optimizer, list(pair_list), np.zeros(obs_dim, np.float32), np.ones(obs_dim, np.float32),
                            beta=cfg.beta, batch_size=cfg.batch_size, rng=np.random.RandomState(cfg.seed))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--pairs", type=int, default=5000)
    parser.add_argument("--episodes", type=int, default=1000)
    parser.add_argument("--steps", type=int, default=150)
    parser.add_argument("--repeats", type=int, default=3, help="interleaved repeats; medians are reported")
    parser.add_argument("--out", default=None)
    args = parser.parse_args()
    # Same process, same allocator settings for all three (the trainer sets them; set them for the loop too).
    keep_freed_memory()
    torch.manual_seed(0)
    reference = GaussianMLPPolicy()
    data, pairs = make_data(args.episodes, args.steps, args.pairs)
    pair_list = course_report_pairs(data, pairs)
    cfg = PreferenceConfig(method="dpo", epochs=1)
    # The first Adam imports torch._dynamo (~1.5 s): pay it before any clock starts, so it flatters neither side.
    torch.optim.Adam(reference.parameters())
    runs = {
        "loop": lambda: per_pair_loop_epoch(reference, pair_list, cfg),
        "batched": lambda: train_preferences(reference, data, pairs, cfg, progress=False),
        "batched_bf16": lambda: train_preferences(reference, data, pairs, replace(cfg, precision="bfloat16"), progress=False),
    }
    # Interleaved repeats, medians: this machine's timings drift by 20-30% over minutes (shared host).
    times: dict[str, list[float]] = {name: [] for name in runs}
    for repeat in range(args.repeats):
        for name, run in runs.items():
            start = time.perf_counter()
            run()
            times[name].append(time.perf_counter() - start)
        print(f"repeat {repeat + 1}/{args.repeats}: " + ", ".join(f"{n} {t[-1]:.1f} s" for n, t in times.items()), flush=True)
    loop, batched, batched_bf16 = (statistics.median(times[n]) for n in runs)
    print(f"one DPO epoch over {len(pairs)} pairs ({args.steps} steps each), torch threads {torch.get_num_threads()}, median of {args.repeats}:")
    print(f"  per-pair Python loop:         {loop:7.1f} s")
    print(f"  labcore, batched, float32:    {batched:7.1f} s  speed-up {loop / batched:.1f}x  (includes caching the reference and the before-training metrics)")
    print(f"  labcore, batched, bfloat16:   {batched_bf16:7.1f} s  speed-up {loop / batched_bf16:.1f}x")
    units, default = bfloat16_units(), machine_precision()
    faster = "bfloat16" if batched_bf16 < batched else "float32"
    default_s = batched_bf16 if default == "bfloat16" else batched
    print(f"  this CPU {'has' if units else 'has no'} bfloat16 matrix units: the default picks {default} "
          f"({default_s:.1f} s, speed-up {loop / default_s:.1f}x); the faster here was {faster}")
    if args.out:
        from labcore.core.atomic import write_json_atomic

        write_json_atomic(args.out, {"pairs": len(pairs), "steps": args.steps, "repeats": args.repeats, "times_s": times,
                                     "loop_s": loop, "batched_s": batched, "speedup": loop / batched,
                                     "batched_bf16_s": batched_bf16, "speedup_bf16": loop / batched_bf16,
                                     "torch_threads": torch.get_num_threads(), "cpu": torch.backends.cpu.get_cpu_capability(),
                                     "bfloat16_units": units, "default_precision": default, "default_s": default_s,
                                     "speedup_default": loop / default_s,
                                     "command": f"python -m labcore.benchmarks.dpo_epoch --pairs {args.pairs} --episodes {args.episodes} "
                                                f"--repeats {args.repeats} --out {args.out}"})


if __name__ == "__main__":
    main()
