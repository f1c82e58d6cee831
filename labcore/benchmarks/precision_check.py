"""Does training DPO and DPOP in bfloat16 move the paper-scale results? A controlled comparison.

    python -m labcore.benchmarks.precision_check --task bin-picking-v3 --sweep runs/sweeps/metaworld-dpo --out FILE.json

On a CPU with bfloat16 matrix units the ``metaworld-dpo`` pipeline trains DPO and both DPOPs in bfloat16
(``ReproduceScale.precision``, :mod:`labcore.core.precision`); elsewhere it runs in float32, and a bfloat16 sweep for this
check is made with ``LAB_PRECISION=bfloat16``.
This retrains each of them in float32 from the *same* BC reference on the *same* pairs (the reference
cell's artefacts of a finished paper-profile sweep under ``--sweep``), evaluates it on the same 24 x 50
episodes, and sets it beside the bfloat16 cell's result: the difference of the success rates with
Newcombe's 95% interval (:func:`labcore.sim.rollouts.difference_interval`). Comparing with a run made
earlier in float32 would mix in every other difference between the two runs (a different BC
reference above all); here precision is the only one.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace

from labcore.sim.rollouts import difference_interval
from labcore.studies import dpo_cells as dpo_sweep
from labcore.studies.dpo_pipeline import PREFERENCE_METHODS, SCALES, evaluate_method, train_preference_method
from labcore.sweep.runner import Sweep


def compare(task: str, sweep_dir: str, profile: str = "paper", seed: int = 0, progress: bool = True) -> dict:
    from labcore.sweep.runner import CellContext

    env_id = f"metaworld/{task}"
    cells = dpo_sweep.cells("metaworld-dpo", env_id, profile, seed, precision="bfloat16")  # the sweep it examines
    sweep = Sweep(cells, sweep_dir)
    records = sweep.records()
    missing = [c.key for c in cells if c.key not in records and c.key.split("/")[-1] in ("reference", *PREFERENCE_METHODS)]
    if missing:
        raise FileNotFoundError(f"the {profile}-profile sweep under {sweep_dir} lacks {missing}; run "
                                f"`LAB_PRECISION=bfloat16 python -m labcore sweep metaworld-dpo --task {task} --profile {profile} --out {sweep_dir}` first.")
    ref_cell = cells[0]
    context = CellContext(artefact_dir=None, inputs={ref_cell.key: records[ref_cell.key]}, input_dirs={ref_cell.key: sweep.artefact_dir(ref_cell)},
                          workers=None, progress=progress)
    reference, prefs = dpo_sweep.rebuilt_reference({"experiment": "metaworld-dpo", "profile": profile, "seed": seed}, context)
    scale = replace(SCALES[profile], precision="float32")
    rows = {}
    for name in PREFERENCE_METHODS:
        print(f"{name}: training in float32 from the sweep's reference and pairs", flush=True)
        clock = time.perf_counter()
        result = train_preference_method(name, reference, prefs, scale, seed, env_id=env_id, profile=profile, progress=progress)
        train_s = time.perf_counter() - clock
        float32 = evaluate_method(name, result.policy, result.history, env_id, scale, progress=progress)
        bfloat16 = records[f"{env_id}/{name}"]["methods"][name]
        d, low, high = difference_interval(bfloat16, float32)
        rows[name] = {"bfloat16": {k: bfloat16[k] for k in ("success_rate", "ci95", "episodes")},
                      "float32": {k: float32[k] for k in ("success_rate", "ci95", "episodes")},
                      "difference": d, "difference_ci95": [low, high], "float32_train_s": train_s,
                      "bfloat16_train_s": records[f"{env_id}/{name}"]["timings_s"][f"train_{name}"]}
        print(f"  bfloat16 {bfloat16['success_rate']:.1%}, float32 {float32['success_rate']:.1%}: difference {d:+.1%} "
              f"(95% {low:+.1%} to {high:+.1%}); training {rows[name]['bfloat16_train_s']:.0f} s vs {train_s:.0f} s", flush=True)
    return {"env_id": env_id, "profile": profile, "seed": seed, "methods": rows,
            "same": "BC reference, pairs, minibatch order and evaluation episodes; only the precision of the forward passes differs"}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--task", default="bin-picking-v3")
    parser.add_argument("--sweep", default="runs/sweeps/metaworld-dpo", help="the out folder of a finished paper-profile metaworld-dpo sweep")
    parser.add_argument("--out", default=None)
    args = parser.parse_args()
    result = compare(args.task, args.sweep)
    if args.out:
        from labcore.core.atomic import write_json_atomic

        write_json_atomic(args.out, dict(result, command=f"python -m labcore.benchmarks.precision_check --task {args.task} --sweep {args.sweep} --out {args.out}"))


if __name__ == "__main__":
    main()
