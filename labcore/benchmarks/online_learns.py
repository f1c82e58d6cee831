"""Does online PPL learn at the `lab` profile's budget? Its return per seed, before and after, against the seed noise.

    python -m labcore.benchmarks.online_learns [--method ppl] [--seeds 0 1 2 3 4] [--set kl=exact replay_window=300 ...]
        [--out assets/results/online_learns_lab.json]

Notebook 07's comparison of online PPL with PEBBLE only means something if
online PPL, on its own, learns at all. This runs the `lab` profile's online run
of ``--method`` on reach (12,000 environment steps, 500 oracle queries) once per
training seed, with the profile's configuration changed only by ``--set``
(``field=value`` of :class:`labcore.online.contrastive.OnlinePreferenceConfig`; how a
choice such as the exact KL or a replay window is measured), and reports, per
seed, the true return of the untrained policy and of the final one on the same
deterministic evaluation episodes. The claim it checks, printed as ``learns``:

* the return rises on every seed (final > start), and
* the mean rise exceeds the seed noise: the standard deviation over seeds of the
  untrained policy's return (how far apart two seeds start by chance) and the
  95% t-interval of the mean rise excludes 0.

It is a benchmark, not a test: a run takes minutes per seed.
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import os
import time

os.environ.setdefault("MUJOCO_GL", "egl")


def parse_overrides(pairs: list[str]) -> dict:
    """``["kl=exact", "replay_window=300"]`` -> ``{"kl": "exact", "replay_window": 300}`` (values as Python literals, else strings)."""
    out = {}
    for pair in pairs:
        if "=" not in pair:
            raise ValueError(f"--set takes field=value; got {pair!r}.")
        key, value = pair.split("=", 1)
        try:
            out[key] = ast.literal_eval(value)
        except (ValueError, SyntaxError):
            out[key] = value
    return out


def verdict(start: list[float], final: list[float]) -> dict:
    """The claim on per-seed returns ``start [S]`` and ``final [S]`` (see the module docstring)."""
    import numpy as np
    from scipy import stats

    start, final = np.asarray(start, float), np.asarray(final, float)
    if start.shape != final.shape or len(start) < 2:
        raise ValueError("need the start and final return of at least two seeds, one each.")
    rise = final - start
    half = stats.t.ppf(0.975, len(rise) - 1) * rise.std(ddof=1) / np.sqrt(len(rise))
    noise = float(start.std(ddof=1))
    return {"rise_by_seed": rise.tolist(), "mean_rise": float(rise.mean()), "rise_ci95": [float(rise.mean() - half), float(rise.mean() + half)],
            "seed_noise": noise, "rises_on_every_seed": bool((rise > 0).all()),
            "learns": bool((rise > 0).all() and rise.mean() > noise and rise.mean() - half > 0)}


def main() -> None:
    from labcore.core.atomic import write_json_atomic
    from labcore.data.labels import TEACHERS
    from labcore.online.contrastive import OnlinePreferenceConfig, run_online_preferences
    from labcore.studies.equal_feedback import ONLINE_SCALES

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--method", default="ppl", choices=["ppl", "cpl"])
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2, 3, 4])
    parser.add_argument("--set", nargs="*", default=[], dest="overrides", help="field=value of OnlinePreferenceConfig")
    parser.add_argument("--task", default="metaworld/reach-v3")
    parser.add_argument("--out", default=None)
    args = parser.parse_args()
    scale = ONLINE_SCALES["lab"]
    overrides = parse_overrides(args.overrides)
    unknown = sorted(set(overrides) - {f.name for f in dataclasses.fields(OnlinePreferenceConfig)})
    if unknown:
        parser.error(f"unknown OnlinePreferenceConfig fields {unknown}")
    config = dataclasses.replace(scale.config_for(args.method), **overrides)
    rows = []
    for seed in args.seeds:
        clock = time.perf_counter()
        print(f"online {args.method.upper()} on {args.task}, seed {seed}: {config.total_steps} steps, {config.max_feedback} queries", flush=True)
        run = run_online_preferences(args.method, args.task, config, TEACHERS["oracle"], seed)
        rows.append({"seed": seed, "start_return": run.curve.mean_return[0], "final_return": run.curve.mean_return[-1],
                     "final_success": run.curve.success[-1], "queries": run.queries,
                     "distinct_queries": run.notes.get("distinct_queries"), "updates": run.updates,
                     "env_steps": run.curve.env_steps, "returns": run.curve.mean_return,
                     "seconds": time.perf_counter() - clock})
        print(f"  return {rows[-1]['start_return']:.0f} -> {rows[-1]['final_return']:.0f}, success {rows[-1]['final_success']:.0%} "
              f"({rows[-1]['seconds']:.0f} s)", flush=True)
    result = {"method": args.method, "task": args.task, "profile": "lab", "overrides": overrides, "rows": rows,
              **verdict([r["start_return"] for r in rows], [r["final_return"] for r in rows])}
    print(f"mean rise {result['mean_rise']:+.0f} [{result['rise_ci95'][0]:+.0f}, {result['rise_ci95'][1]:+.0f}] against seed noise "
          f"{result['seed_noise']:.0f}: {'learns' if result['learns'] else 'does not clearly learn'}")
    if args.out:
        command = f"python -m labcore.benchmarks.online_learns --method {args.method} --seeds {' '.join(map(str, args.seeds))}"
        if args.overrides:
            command += f" --set {' '.join(args.overrides)}"
        write_json_atomic(args.out, result | {"command": command + f" --out {args.out}"})
        print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
