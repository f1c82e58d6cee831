"""Does PPL's label reach the gradient, and which bias and alpha should the study use? Measured on lab-scale data.

    python -m labcore.benchmarks.ppl_settings [--task bin-picking-v3] [--dataset heterogeneous] [--seeds 3] --out assets/results/ppl_settings_lab.json

On one dataset of the ``lab`` profile (150 episodes), from the label-free BC start:

1. **diagnostics** of each KL estimator (:data:`labcore.learn.objectives.KL_ESTIMATORS`) at the BC start, over 20 dense
   batches: the share of pairs whose loss gradient weight ``|dL/d(S_a - S_b)|`` exceeds 0.99 (the linear part of
   the loss, where a pair never saturates), the cosine between the batch gradients of the exact KL and of the
   offset-only ablation (1 would mean the label never reaches the gradient), and the cosine between the exact KL's
   gradient with the true labels and with the labels of the *other* behaviour policy swapped in (heterogeneous data);
2. a **setting sweep** of PPL with the exact KL: conservative bias 0.5 (CPL's) and 1 (the paper's plain
   Bradley-Terry) times alpha 0.03, 0.1 and 0.3, and both biases with a look-ahead of 8 steps, training seed 0;
3. the **ablations** at the study's setting: CPL, PPL, PPL offset-only, PPL one-sample and PPL-deterministic on
   ``--seeds`` training seeds, per-seed success (50 goals) and seed-level intervals.

It writes one JSON file naming its command; notebook 04 reads it.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace

import numpy as np
import torch

BIASES = (0.5, 1.0)
ALPHAS = (0.03, 0.1, 0.3)
HORIZONS = (1, 8)
"""Look-ahead ``L`` of the KL: the study's 1, and a longer one (at alpha 0.1) where the KL terms weigh more."""
ABLATIONS = ("cpl", "ppl", "ppl_offset_only", "ppl_one_sample", "ppl_deterministic")


def _grad(policy, loss) -> torch.Tensor:
    policy.zero_grad()
    loss.backward()
    return torch.cat([p.grad.flatten() for p in policy.mean_net.parameters()])


def swapped_labels(data, episodes, phi: str):
    """The same episodes with each one's label replaced by the other behaviour policy's (heterogeneous data): the states
    and actions stay, only the label changes."""
    from labcore.data.behaviour_labels import with_labels

    ids = sorted({ep.policy_id for ep in episodes})
    if len(ids) != 2:
        raise ValueError(f"label swapping needs data of two behaviour policies; these have {len(ids)}.")
    other = {ids[0]: ids[1], ids[1]: ids[0]}
    fake = [replace(ep, policy_id=other[ep.policy_id]) for ep in episodes]
    return with_labels(data, fake, phi)[0]


def diagnostics(reference, data, swapped, pool, cfg_of, batches: int = 20, seed: int = 0) -> dict:
    """Saturation share per estimator and the two gradient cosines at ``reference`` (see the module docstring)."""
    import copy

    from labcore.data.segment_data import dense_batch
    from labcore.learn.segment_training import pair_batch_loss

    rng = np.random.default_rng([seed, 21])
    policy = copy.deepcopy(reference).train()
    saturated = {m: [] for m in ("ppl", "ppl_offset_only", "ppl_one_sample", "ppl_deterministic", "cpl")}
    cos_offset, cos_swap = [], []
    for _ in range(batches):
        a, b, y = dense_batch(pool, rng.choice(len(pool), size=min(96, len(pool)), replace=False), rng)
        grads = {}
        for method in saturated:
            cfg = cfg_of(method)
            out = pair_batch_loss(policy, data, pool, a, b, y, cfg)
            grads[method] = _grad(policy, out["loss"].mean())
            with torch.no_grad():  # |dL/dx| of each pair, x = S_a - bias S_b, with a soft target: |y - sigmoid(x)| at bias 1
                scores = out["scores"]
                x = scores[: len(a)] - cfg.contrastive_bias * scores[len(a):]
                weight = (torch.as_tensor(y, dtype=x.dtype) - torch.sigmoid(x)).abs()
            saturated[method].append(float((weight[torch.as_tensor(y) != 0.5] > 0.99).float().mean()))
        if swapped is not None:
            out = pair_batch_loss(policy, swapped, pool, a, b, y, cfg_of("ppl"))
            g = _grad(policy, out["loss"].mean())
            cos_swap.append(float(torch.nn.functional.cosine_similarity(grads["ppl"], g, dim=0)))
        cos_offset.append(float(torch.nn.functional.cosine_similarity(grads["ppl"], grads["ppl_offset_only"], dim=0)))
    return {"share_of_pairs_on_the_linear_part": {m: float(np.mean(v)) for m, v in saturated.items()},
            "gradient_cosine_exact_vs_offset_only": {"mean": float(np.mean(cos_offset)), "min": float(np.min(cos_offset))},
            "gradient_cosine_true_vs_swapped_labels": None if not cos_swap else {"mean": float(np.mean(cos_swap)), "min": float(np.min(cos_swap))},
            "batches": batches}


def main(argv=None) -> int:
    from labcore.core.atomic import write_json_atomic
    from labcore.data.behaviour_labels import phi_of, with_labels
    from labcore.learn.pair_training import EpisodeTensors
    from labcore.learn.segment_training import SegmentTrainingConfig, train_on_segments
    from labcore.studies import policy_label as study

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="bin-picking-v3")
    parser.add_argument("--dataset", default="heterogeneous", choices=study.DATASETS)
    parser.add_argument("--seeds", type=int, default=3, help="training seeds of the ablations")
    parser.add_argument("--out", required=True)
    args = parser.parse_args(argv)

    scale = replace(study.SCALES["lab"], tasks=(args.task,), eval_every=study.SCALES["lab"].steps)
    clock = time.perf_counter()
    episodes = study.collect_dataset(args.task, args.dataset, scale, 0, workers=1)
    regret_pool, _, stats = study.label_pool(episodes, scale, 0, workers=1)
    data = EpisodeTensors.from_episodes(episodes)
    references = {s: study.train_reference(episodes, scale, s, progress=False) for s in range(args.seeds)}
    phi = phi_of(references[0].config)
    labelled, error = with_labels(data, episodes, phi)
    swapped = swapped_labels(data, episodes, phi) if args.dataset == "heterogeneous" else None
    prepare_s = time.perf_counter() - clock

    def cfg_of(method, seed=0, **over):
        return SegmentTrainingConfig(**{**study.method_config(method, scale, seed).__dict__, **over})

    def run(method, seed, **over) -> float:
        result = train_on_segments(references[seed], labelled, regret_pool, cfg_of(method, seed, **over), progress=False)
        return study.evaluate_policy(result.policy, args.task, 50, 1, workers=1, max_episode_steps=scale.max_episode_steps).success_rate

    print(f"== {args.task} / {args.dataset}: diagnostics at the BC start", flush=True)
    diag = diagnostics(references[0], labelled, swapped, regret_pool, cfg_of)
    print(diag, flush=True)
    bc = {s: study.evaluate_policy(references[s], args.task, 50, 1, workers=1, max_episode_steps=scale.max_episode_steps).success_rate
          for s in references}
    sweep = []
    from labcore.core.progress import tqdm

    settings = [(bias, alpha, 1) for bias in BIASES for alpha in ALPHAS] + [(bias, 0.1, h) for bias in BIASES for h in HORIZONS[1:]]
    for bias, alpha, horizon in tqdm(settings, desc="PPL settings"):
        rate = run("ppl", 0, contrastive_bias=bias, alpha=alpha, horizon=horizon)
        sweep.append({"bias": bias, "alpha": alpha, "horizon": horizon, "success_rate": rate})
        print(f"   PPL (exact KL), bias {bias}, alpha {alpha}, look-ahead {horizon}: {rate:.0%}", flush=True)
    ablations = {m: {} for m in ABLATIONS}
    for seed in range(args.seeds):
        for method in tqdm(ABLATIONS, desc=f"ablations, seed {seed}"):
            ablations[method][seed] = run(method, seed)
            print(f"   {method}, seed {seed}: {ablations[method][seed]:.0%} (BC {bc[seed]:.0%})", flush=True)
    record = {
        "benchmark": "ppl_settings", "command": f"python -m labcore.benchmarks.ppl_settings --task {args.task} --dataset {args.dataset} --seeds {args.seeds} --out {args.out}", "task": args.task, "dataset": args.dataset, "scale": scale.__dict__,
        "data": {k: stats[k] for k in ("episodes", "segments", "success_rate", "success_by_policy")},
        "neg_entropy_max_standard_error": error, "diagnostics": diag,
        "bc": {str(s): r for s, r in bc.items()},
        "setting_sweep": sweep, "study_setting": {"bias": cfg_of("ppl").contrastive_bias, "alpha": cfg_of("ppl").alpha, "horizon": cfg_of("ppl").horizon},
        "ablations": {m: {str(s): r for s, r in v.items()} for m, v in ablations.items()},
        "seed_intervals": {m: study.seed_summary(list(v.values())) for m, v in ablations.items()},
        "seconds": {"prepare": prepare_s, "total": time.perf_counter() - clock},
    }
    write_json_atomic(args.out, record)
    print(f"wrote {args.out} ({record['seconds']['total']:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
