"""The course report's DPO pipeline (:mod:`labcore.studies.dpo_pipeline`) as a grid of sweep cells (:mod:`labcore.sweep.runner`).

    python -m labcore sweep metaworld-dpo --task bin-picking-v3 --profile paper --out runs/sweeps/metaworld-dpo
    python -m labcore sweep robosuite-dpo --profile paper --out runs/sweeps/robosuite-dpo [--ray auto]

One *reference* cell per environment and seed runs stages 1-3 (demonstrations,
the BC reference, its rollouts and their pairs) and evaluates BC; its artefacts
are the reference's checkpoint and its rollouts (:mod:`labcore.sim.episode_arrays`),
from which every *method* cell rebuilds the same pairs and trains one method
(DPO, the two DPOPs, or RLHF: reward model, RWR and PPO) and evaluates it; each
method cell keeps its final policies as artefacts. On Robosuite Lift a
*scripted* cell evaluates the controller on the same episodes and a *study*
cell runs the CPL/PPL study at Lift's sizes. :func:`merge` rebuilds the record
:func:`labcore.studies.dpo_pipeline.reproduce_dpo` writes, from the cell files.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, replace

from labcore.sweep.runner import Cell, CellContext

EXPERIMENTS = ("metaworld-dpo", "robosuite-dpo")


def _scale(experiment: str, profile: str):
    if experiment == "metaworld-dpo":
        from labcore.studies.dpo_pipeline import SCALES

        return SCALES[profile]
    if experiment == "robosuite-dpo":
        from labcore.studies.lift import DPO_SCALES

        return DPO_SCALES[profile]
    raise ValueError(f"experiment must be one of {EXPERIMENTS}; got {experiment!r}.")


def _cell_scale(config: dict):
    """The scale a cell runs at: its profile's, in the arithmetic its configuration names (the machine that planned the
    sweep chose it, :mod:`labcore.core.precision`; a Ray worker of another kind must not choose again)."""
    scale = _scale(config["experiment"], config["profile"])
    precision = config.get("scale", {}).get("precision", scale.precision)
    return scale if precision == scale.precision else replace(scale, precision=precision)


def cells(experiment: str, env_id: str, profile: str, seed: int = 0, precision: str | None = None) -> list[Cell]:
    """The grid of one environment and seed: reference, one cell per method (and on Lift the scripted controller's cell).

    ``precision`` (``float32`` or ``bfloat16``) replaces the arithmetic this machine chose for the profile
    (:mod:`labcore.core.precision`); it is part of every cell's configuration, so a grid planned in the other arithmetic is
    another grid."""
    from labcore.studies.dpo_pipeline import PREFERENCE_METHODS

    scale = _scale(experiment, profile)
    if precision is not None:
        scale = replace(scale, precision=precision)
    base = {"experiment": experiment, "env_id": env_id, "profile": profile, "seed": seed, "scale": json.loads(json.dumps(asdict(scale)))}
    folder = env_id.replace("/", "__")
    ref = Cell(f"{env_id}/reference", "labcore.studies.dpo_cells:reference_cell", base, file=f"{folder}/reference.json", artefacts=True)
    grid = [ref] + [Cell(f"{env_id}/{name}", "labcore.studies.dpo_cells:method_cell", {**base, "method": name}, (ref.key,), f"{folder}/{name}.json",
                         artefacts=True) for name in (*PREFERENCE_METHODS, "rlhf")]
    if experiment == "robosuite-dpo":
        grid.append(Cell(f"{env_id}/scripted", "labcore.studies.dpo_cells:scripted_cell", base, file=f"{folder}/scripted.json"))
    return grid


def rebuilt_reference(config: dict, context: CellContext):
    """The reference policy and its preference data, from the reference cell's artefacts."""
    from labcore.sim.episode_arrays import load_episodes
    from labcore.sim.models import load_policy
    from labcore.studies.dpo_pipeline import preference_data

    (key,) = [k for k in context.inputs if k.endswith("/reference")]
    folder = context.input_dirs[key]
    return load_policy(folder / "bc.pt"), preference_data(load_episodes(folder), _cell_scale(config), config["seed"])


def reference_cell(config: dict, context: CellContext) -> dict:
    """Stages 1-3 and BC's evaluation; artefacts ``bc.pt`` and the rollouts."""
    import numpy as np

    from labcore.sim.episode_arrays import save_episodes
    from labcore.sim.models import save_policy
    from labcore.studies.dpo_pipeline import collect_demonstrations, evaluate_method, pair_record, reference_rollouts_and_pairs, train_reference

    env_id, seed, scale = config["env_id"], config["seed"], _cell_scale(config)
    timings, clock = {}, time.perf_counter()
    demos = collect_demonstrations(env_id, scale, seed, context.workers, context.progress)
    timings["demonstrations"], clock = time.perf_counter() - clock, time.perf_counter()
    reference, bc_history = train_reference(demos, scale, seed, context.progress)
    timings["bc"], clock = time.perf_counter() - clock, time.perf_counter()
    prefs = reference_rollouts_and_pairs(env_id, reference, scale, seed, context.workers, context.progress)
    timings["rollouts"], clock = time.perf_counter() - clock, time.perf_counter()
    save_policy(reference, context.artefact_dir / "bc.pt")
    save_episodes(prefs.rollouts, context.artefact_dir)
    entry = evaluate_method("bc", reference, None, env_id, scale, None, context.workers, context.progress)
    timings["evaluation"] = time.perf_counter() - clock
    return {"reference": {"demo_success_rate": float(np.mean([d.succeeded for d in demos])), "bc_final_mse": bc_history[-1],
                          "rollout_success_rate": float(np.mean([r.succeeded for r in prefs.rollouts]))},
            "pairs": {"total": len(prefs.pairs), "success_vs_failure": len(prefs.decisive)}, **pair_record(prefs),
            "methods": {"bc": entry}, "timings_s": timings}


def method_cell(config: dict, context: CellContext) -> dict:
    """One method trained from the reference on its pairs, evaluated; its final policies are the artefacts."""
    from labcore.studies.dpo_pipeline import evaluate_method, train_preference_method, train_rlhf

    env_id, seed, profile, name = config["env_id"], config["seed"], config["profile"], config["method"]
    scale = _cell_scale(config)
    reference, prefs = rebuilt_reference(config, context)
    clock = time.perf_counter()
    if name == "rlhf":
        rlhf = train_rlhf(reference, prefs, scale, env_id, seed, context.workers, None, profile, context.progress)
        trained = {"rlhf_rwr": (rlhf["rlhf_rwr"], None), "rlhf_ppo": (rlhf["rlhf_ppo"], rlhf["ppo_history"])}
        extra = {"reward_model": rlhf["reward_history"][-1] if rlhf["reward_history"] else None}
        train_key = "train_rlhf"
    else:
        result = train_preference_method(name, reference, prefs, scale, seed, env_id=env_id, profile=profile, progress=context.progress)
        trained, extra, train_key = {name: (result.policy, result.history)}, {}, f"train_{name}"
    timings, clock = {train_key: time.perf_counter() - clock}, time.perf_counter()
    methods = {key: evaluate_method(key, policy, history, env_id, scale, context.artefact_dir, context.workers, context.progress)
               for key, (policy, history) in trained.items()}
    timings["evaluation"] = time.perf_counter() - clock
    return {"methods": methods, **extra, "timings_s": timings}


def scripted_cell(config: dict, context: CellContext) -> dict:
    """Lift's scripted controller (noise 0) on the evaluation episodes: the ceiling BC is measured against."""
    from labcore.sim.policies import scripted_policy
    from labcore.sim.rollouts import PolicySpec, evaluate

    env_id, scale = config["env_id"], _cell_scale(config)
    clock = time.perf_counter()
    ev = evaluate(env_id, PolicySpec("scripted", 0.0), n_seeds=scale.eval_seeds, n_goals=scale.eval_goals, workers=context.workers,
                  max_episode_steps=scale.max_episode_steps, progress=context.progress)
    return {"scripted_controller": {"policy_id": scripted_policy(env_id, 0.0).policy_id, **ev.as_dict()},
            "timings_s": {"scripted_evaluation": time.perf_counter() - clock}}


def merge(experiment: str, env_id: str, profile: str, seed: int, records: dict[str, dict], precision: str | None = None) -> dict:
    """The record :func:`labcore.studies.dpo_pipeline.reproduce_dpo` writes (plus Lift's extras), or a ``ValueError`` naming missing cells
    (``precision``: as for :func:`cells`)."""
    grid = cells(experiment, env_id, profile, seed, precision)
    missing = [c.key for c in grid if c.key not in records]
    if missing:
        raise ValueError(f"{experiment} on {env_id} is incomplete: missing cells {missing}; run the sweep again.")
    ref = records[f"{env_id}/reference"]
    methods, timings, extra = dict(ref["methods"]), {}, {}
    order = [c.key for c in grid]
    for key in order:
        record = records[key]
        if key != f"{env_id}/reference":
            methods.update(record.get("methods", {}))
            for name in ("reward_model", "scripted_controller"):
                if name in record:
                    extra[name] = record[name]
        for stage, seconds in record["timings_s"].items():
            timings[stage] = timings.get(stage, 0.0) + seconds
    record = {
        "experiment": experiment, "env_id": env_id, "profile": profile, "seed": seed, "scale": grid[0].config["scale"],
        "selection": "final policy of each method; evaluation seeds 0.. are disjoint from the training data's 1000..",
        "reference": ref["reference"], "pairs": ref["pairs"], "decisive_pairs": ref["decisive_pairs"], "rollout_returns": ref["rollout_returns"],
        "reward_model": extra.pop("reward_model", None), "methods": methods, **extra, "timings_s": timings,
        "total_s": float(sum(timings.values())),
    }
    return record
