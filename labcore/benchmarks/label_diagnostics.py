"""How well the PPL study's labels follow the behaviour's action quality, measured two ways, on the datasets at hand.

    python -m labcore.benchmarks.label_diagnostics [--sweep runs/sweeps/ppl-study] [--profile paper] [--out FILE.json]

The study's data cells report, for regret and for return labels, the share of
random segment pairs whose preferred side also has the better *gap quality*
(:func:`labcore.data.segment_data.action_quality`: minus the mean squared distance
of the executed actions from the expert's). On sweep-into that share is below
one half for both labels (0.41 and 0.28 on the homogeneous dataset), as if the
labels preferred the worse actions. This script puts the gap beside a second
measure, the *expert share* (:func:`labcore.data.segment_data.expert_share`: the
expected share of a segment's steps that the expert component chose, from the
exact mixture densities), which does not depend on how far a distractor's
action falls from the expert's at a given phase of the task. For each dataset
it reports both agreements, the rank correlation of the two measures, and that
of the gap with the segment's start.

It reads the data cells' artefacts (episodes and pools) under ``--sweep``;
datasets made elsewhere (a fresh clone has the results, not the datasets) are
listed as missing, and the study command makes them again. An existing
``--out`` file keeps its entries for datasets not on this machine, each named
with the data cell's folder (its hash), so results gathered over several
machines add up instead of replacing each other.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np


def diagnose(folder: Path) -> dict:
    from scipy.stats import spearmanr

    from labcore.data.segment_data import action_quality, expert_share, label_agreement
    from labcore.studies.policy_label import load_prepared

    prep = load_prepared(folder, {})
    gap, share = action_quality(prep.episodes, prep.regret_pool), expert_share(prep.episodes, prep.regret_pool)
    labels = {"regret": prep.regret_pool.score, "return": prep.return_pool.score}
    # the pools share their segments (same episodes and starts), so one quality array serves both labels
    assert np.array_equal(prep.regret_pool.start, prep.return_pool.start) and np.array_equal(prep.regret_pool.episode, prep.return_pool.episode)
    return {
        "agreement_with_gap_quality": {k: label_agreement(v, gap, np.random.default_rng(5)) for k, v in labels.items()},
        "agreement_with_expert_share": {k: label_agreement(v, share, np.random.default_rng(5)) for k, v in labels.items()},
        "spearman_gap_quality_expert_share": float(spearmanr(gap, share)[0]),
        "spearman_gap_quality_segment_start": float(spearmanr(gap, prep.regret_pool.start)[0]),
        "segments": len(prep.regret_pool),
    }


def main() -> None:
    from labcore.core.progress import tqdm
    from labcore.studies.policy_label import PPL_TASKS

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sweep", default="runs/sweeps/ppl-study", help="the PPL study's artefact folder")
    parser.add_argument("--profile", default="paper")
    parser.add_argument("--out", default=None)
    args = parser.parse_args()
    root = Path(args.sweep) / args.profile
    results, missing = {}, []
    if args.out and Path(args.out).is_file():
        from labcore.core.atomic import read_json_object

        earlier = read_json_object(args.out, "delete it to start afresh")
        if earlier.get("profile") == args.profile:
            results = dict(earlier.get("datasets", {}))
    names = [f"{task}__{dataset}" for task in PPL_TASKS for dataset in ("homogeneous", "heterogeneous")]
    for name in tqdm(names, desc="datasets"):
        folders = sorted(root.glob(f"{name}__data-*"))
        if not folders:
            if name not in results:
                missing.append(name)
            continue
        print(f"{name}: scoring every step of its episodes", flush=True)
        results[name] = dict(diagnose(folders[-1]), data_cell=folders[-1].name)
        r = results[name]
        print(f"  gap quality  agreement: regret {r['agreement_with_gap_quality']['regret']:.3f}, return {r['agreement_with_gap_quality']['return']:.3f}")
        print(f"  expert share agreement: regret {r['agreement_with_expert_share']['regret']:.3f}, return {r['agreement_with_expert_share']['return']:.3f}")
        print(f"  rank correlation of the two measures {r['spearman_gap_quality_expert_share']:.2f}; of the gap with the start "
              f"{r['spearman_gap_quality_segment_start']:.2f}", flush=True)
    if missing:
        print(f"not on this machine (run the study's data cells to make them): {', '.join(missing)}")
    if args.out:
        from labcore.core.atomic import write_json_atomic

        results = {name: results[name] for name in names if name in results}  # the study's order, whatever order they came in
        write_json_atomic(args.out, {"profile": args.profile, "datasets": results, "missing": missing,
                                     "command": f"python -m labcore.benchmarks.label_diagnostics --profile {args.profile} --out {args.out}"})


if __name__ == "__main__":
    main()
