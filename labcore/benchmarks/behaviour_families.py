"""Which behaviour family leaves label-free BC room to improve, measured: data success against BC success.

    python -m labcore.benchmarks.behaviour_families [--tasks T ...] [--datasets homogeneous heterogeneous]
        [--distractors D ...] [--episodes N ...] [--bc-seeds S ...] [--out FILE.json]

(With an existing ``--out``, the rows measured replace the same rows there (task, family, dataset, size) and the
others stay, with the commands that made them.)

A preference method can only show what its labels add on a task where BC, the
start of every method, does not already succeed. For each task and each
behaviour family of :class:`labcore.sim.policies.UniformMixtureScriptedPolicy`
(``uniform``, ``reverse``, ``mislocate``) at the level that gives about 50%
success (the committed calibration where there is one, else ``FIXED_LEVELS``;
the heterogeneous dataset alternates the 20% and the 50% levels), this runs
exactly the PPL study's paper-profile stages for a dataset
(:mod:`labcore.studies.policy_label`: the same episode jobs, from benchmark
seeds 1000 and up, and BC) and evaluates the clone on the 50 goals of
evaluation seed 0 (deterministic actions). It prints, per row, the data's
success and the clone's.

``--episodes`` measures smaller datasets too: the first ``N`` episodes of the
same jobs, which is exactly the dataset a study with ``episodes = N`` collects.
``--bc-seeds`` trains one clone per training seed: a clone's success can
depend on its seed as much as on the data (on Lift, 200 episodes gave 22%,
30% and 98% for seeds 0-2), so a row gives each seed's and their mean.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

FIXED_LEVELS = {("door-open-v3", "reverse"): 0.3, ("door-open-v3", "mislocate"): 0.42}
"""Levels without a calibration file, chosen by hand from short probes (the reverse distractor's success falls steeply; its row is shown as measured)."""
CALIBRATED = {"uniform": "mixture", "mislocate": "mislocate"}
"""Distractor -> the calibration family whose file holds its 50% level."""
ROWS = {
    "bin-picking-v3": ("uniform",),
    "door-open-v3": ("uniform", "reverse", "mislocate"),
    "button-press-v3": ("uniform", "mislocate"),
    "drawer-open-v3": ("uniform", "mislocate"),
    "plate-slide-v3": ("uniform", "mislocate"),
    "sweep-into-v3": ("uniform", "mislocate"),
    "Lift": ("uniform", "mislocate"),
}
"""Tasks and the distractors measured on each; ``Lift`` (Robosuite) at the sizes of ``labcore.studies.lift.LABEL_STUDY_SCALES``."""


def level_for(task: str, distractor: str, target: str = "0.5") -> tuple[float, str]:
    """The level of ``distractor`` on ``task`` for data success ``target`` (``"0.5"`` or ``"0.2"``) and where it came from."""
    from labcore.core.paths import RESULTS_DIR

    if (task, distractor) in FIXED_LEVELS:
        if target != "0.5":
            raise ValueError(f"{task} {distractor} has a hand-chosen 50% level only; calibrate it for a heterogeneous row.")
        return FIXED_LEVELS[(task, distractor)], "fixed"
    name = f"{CALIBRATED[distractor]}_calibration_{task}.json"
    return float(json.loads((RESULTS_DIR / name).read_text())["targets"][target]), name


def measure(task: str, distractor: str, workers: int | None, progress: bool, dataset: str = "homogeneous",
            sizes: tuple[int, ...] | None = None, bc_seeds: tuple[int, ...] = (0,)) -> list[dict]:
    """Rows of one task, family and dataset: one per dataset size (``sizes``; the paper scale's when ``None``)."""
    import dataclasses

    import numpy as np

    from labcore.data.calibration import MIXTURE_STD
    from labcore.sim.policies import LIFT_TASK
    from labcore.sim.rollouts import PolicySpec, collection_jobs, run_jobs
    from labcore.studies.policy_label import SCALES, env_id_of, evaluate_policy, train_reference

    if task == LIFT_TASK:
        from labcore.studies.lift import LABEL_STUDY_SCALES

        scale = LABEL_STUDY_SCALES["paper"]
    else:
        scale = SCALES["paper"]
    sizes = tuple(sorted(sizes or (scale.episodes,)))
    targets = ("0.5",) if dataset == "homogeneous" else ("0.2", "0.5")
    levels = [level_for(task, distractor, t) for t in targets]
    clock = time.perf_counter()
    # the dataset's own jobs (policy_label_study.collect_dataset with seed 0): the same goals and episode seeds; the first
    # n jobs of the largest size are the jobs of a dataset of n
    n = sizes[-1]
    jobs = collection_jobs(env_id_of(task), n, 0 if dataset == "homogeneous" else 1, policy_indices=[k % len(levels) for k in range(n)],
                           max_episode_steps=scale.max_episode_steps)
    specs = [PolicySpec("mixture", MIXTURE_STD, epsilon=level, distractor=distractor) for level, _ in levels]
    episodes = run_jobs(jobs, specs, workers, f"{task} {distractor} {dataset} data", progress)
    for i, ep in enumerate(episodes):
        ep.episode_id = i
    collect_s = time.perf_counter() - clock
    rows = []
    for size in sizes:
        clock = time.perf_counter()
        data = episodes[:size]
        by_seed = []
        for seed in bc_seeds:
            bc = train_reference(data, dataclasses.replace(scale, episodes=size), seed, progress)
            by_seed.append(evaluate_policy(bc, task, EVAL_EPISODES, 1, workers, scale.max_episode_steps))
        row = {"task": task, "distractor": distractor, "dataset": dataset, "episodes": size, "epsilon": levels[-1][0],
               "epsilons": [lv for lv, _ in levels], "level_from": levels[-1][1],
               "data_success": float(np.mean([ep.succeeded for ep in data])),
               "bc_seeds": list(bc_seeds), "bc_success_by_seed": [ev.success_rate for ev in by_seed], "bc_episodes_per_seed": EVAL_EPISODES,
               "seconds": time.perf_counter() - clock + collect_s * size / n}
        row = with_intervals(row)
        print(f"{task:>16} {distractor:>9} {dataset:>13} {size:4d} episodes, eps {row['epsilons']}: data {row['data_success']:.1%}, "
              f"BC {row['bc_success']:.1%} (seeds: {', '.join(f'{v:.0%}' for v in row['bc_success_by_seed'])}; {row['seconds']:.0f} s)",
              flush=True)
        rows.append(row)
    return rows


EVAL_EPISODES = 50
"""Evaluation episodes per clone (the 50 goals of evaluation seed 0)."""


def with_intervals(row: dict) -> dict:
    """``row`` with its summary fields derived from the per-seed successes: ``bc_success``, the mean over seeds (each
    seed has the same episodes, so also the pooled rate); ``bc_ci95``, the Wilson interval of the pooled episodes (the
    one interval a single seed has); and, with two seeds or more, ``bc_seed_ci95``, the t-interval over seeds, the one
    to read when a clone's outcome depends on its seed."""
    import numpy as np

    from labcore.core.seed_stats import seed_interval
    from labcore.sim.rollouts import wilson_interval

    rates, n = row["bc_success_by_seed"], row["bc_episodes_per_seed"]
    out = dict(row, bc_success=float(np.mean(rates)),
               bc_ci95=list(wilson_interval(int(round(sum(rates) * n)), n * len(rates))))
    if len(rates) > 1:
        _, lo, hi = seed_interval(rates)
        out["bc_seed_ci95"] = [lo, hi]
    return out


OLD_ROW_DEFAULTS = {"dataset": "homogeneous", "episodes": 400, "bc_seeds": [0]}
"""What rows written before these fields existed measured (the file's one-time ``episodes`` and ``bc_seed``)."""


def row_key(row: dict) -> tuple:
    """What a row measures: task, family, dataset and size."""
    return row["task"], row["distractor"], row["dataset"], row["episodes"]


def main() -> None:
    from labcore.core.atomic import write_json_atomic

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--tasks", nargs="+", default=list(ROWS), choices=list(ROWS))
    parser.add_argument("--distractors", nargs="+", default=None, choices=["uniform", "reverse", "mislocate"],
                        help="only these of each task's families (default: all of ROWS)")
    parser.add_argument("--datasets", nargs="+", default=["homogeneous"], choices=["homogeneous", "heterogeneous"])
    parser.add_argument("--episodes", nargs="+", type=int, default=None, help="dataset sizes (default: the paper scale's)")
    parser.add_argument("--bc-seeds", nargs="+", type=int, default=[0], help="BC training seeds, one clone each")
    parser.add_argument("--workers", type=int, default=None)
    parser.add_argument("--out", default=None, help="write the rows as JSON here")
    args = parser.parse_args()
    if args.episodes and min(args.episodes) < 1:
        parser.error("--episodes must be at least 1")
    rows = [row for task in args.tasks for d in ROWS[task] if args.distractors is None or d in args.distractors for dataset in args.datasets
            for row in measure(task, d, args.workers, False, dataset, tuple(args.episodes or ()) or None, tuple(args.bc_seeds))]
    if args.out:
        command = f"python -m labcore.benchmarks.behaviour_families --tasks {' '.join(args.tasks)}"
        if args.distractors:
            command += f" --distractors {' '.join(args.distractors)}"
        if args.datasets != ["homogeneous"]:
            command += f" --datasets {' '.join(args.datasets)}"
        if args.episodes:
            command += f" --episodes {' '.join(map(str, args.episodes))}"
        if args.bc_seeds != [0]:
            command += f" --bc-seeds {' '.join(map(str, args.bc_seeds))}"
        command += f" --out {args.out}"
        commands = [command]
        if Path(args.out).is_file():
            # a row measured again replaces its earlier self; the other rows stay, with the commands that made them
            old = json.loads(Path(args.out).read_text())
            measured = {row_key(r) for r in rows}
            rows = [OLD_ROW_DEFAULTS | r for r in old["rows"] if row_key(OLD_ROW_DEFAULTS | r) not in measured] + rows
            commands = old.get("commands", [old.get("command")]) + commands
        order = {task: k for k, task in enumerate(ROWS)}
        rows.sort(key=lambda r: (order[r["task"]], ROWS[r["task"]].index(r["distractor"]), r["dataset"] != "homogeneous", r["episodes"]))
        write_json_atomic(args.out, {"rows": rows, "evaluation": "50 goals of evaluation seed 0", "commands": commands})
        print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
