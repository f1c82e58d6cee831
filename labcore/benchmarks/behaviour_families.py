"""Which behaviour family leaves label-free BC room to improve, measured: data success against BC success.

    python -m labcore.benchmarks.behaviour_families [--tasks T ...] [--out FILE.json]

(``--tasks`` with an existing ``--out`` measures those tasks again and keeps the other rows.)

A preference method can only show what its labels add on a task where BC, the
start of every method, does not already succeed. For each task and each
behaviour family of :class:`labcore.policies.UniformMixtureScriptedPolicy`
(``uniform``, ``reverse``, ``mislocate``) at the level that gives about 50%
success (the committed calibration where there is one, else ``FIXED_LEVELS``),
this runs exactly the PPL study's paper-profile stages for a homogeneous
dataset (:mod:`labcore.policy_label_study`: the same 400 episode jobs, from
benchmark seeds 1000 and up, and BC with training seed 0) and evaluates the clone on the 50 goals
of evaluation seed 0 (deterministic actions). It prints, per row, the data's
success and the clone's.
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
"""Tasks and the distractors measured on each; ``Lift`` (Robosuite) at the sizes of ``labcore.lift.LABEL_STUDY_SCALES``."""


def level_for(task: str, distractor: str) -> tuple[float, str]:
    """The 50% level of ``distractor`` on ``task`` and where it came from."""
    from labcore.paths import RESULTS_DIR

    if (task, distractor) in FIXED_LEVELS:
        return FIXED_LEVELS[(task, distractor)], "fixed"
    name = f"{CALIBRATED[distractor]}_calibration_{task}.json"
    return float(json.loads((RESULTS_DIR / name).read_text())["targets"]["0.5"]), name


def measure(task: str, distractor: str, workers: int | None, progress: bool) -> dict:
    import numpy as np

    from labcore.calibration import MIXTURE_STD
    from labcore.policies import LIFT_TASK
    from labcore.policy_label_study import SCALES, env_id_of, evaluate_policy, train_reference
    from labcore.rollouts import PolicySpec, collection_jobs, run_jobs

    if task == LIFT_TASK:
        from labcore.lift import LABEL_STUDY_SCALES

        scale = LABEL_STUDY_SCALES["paper"]
    else:
        scale = SCALES["paper"]
    level, source = level_for(task, distractor)
    clock = time.perf_counter()
    # the homogeneous dataset's own jobs (policy_label_study.collect_dataset with seed 0): the same goals and episode seeds
    jobs = collection_jobs(env_id_of(task), scale.episodes, 0, policy_indices=[0] * scale.episodes,
                           max_episode_steps=scale.max_episode_steps)
    spec = PolicySpec("mixture", MIXTURE_STD, epsilon=level, distractor=distractor)
    episodes = run_jobs(jobs, [spec], workers, f"{task} {distractor} data", progress)
    for i, ep in enumerate(episodes):
        ep.episode_id = i
    bc = train_reference(episodes, scale, 0, progress)
    ev = evaluate_policy(bc, task, 50, 1, workers, scale.max_episode_steps)
    row = {"task": task, "distractor": distractor, "epsilon": level, "level_from": source,
           "data_success": float(np.mean([ep.succeeded for ep in episodes])), "bc_success": ev.success_rate,
           "bc_ci95": list(ev.ci95), "seconds": time.perf_counter() - clock}
    print(f"{task:>16} {distractor:>9} eps {level:.3f}: data {row['data_success']:.1%}, BC {row['bc_success']:.1%} "
          f"({row['seconds']:.0f} s)", flush=True)
    return row


def main() -> None:
    from labcore.atomic import write_json_atomic

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--tasks", nargs="+", default=list(ROWS), choices=list(ROWS))
    parser.add_argument("--workers", type=int, default=None)
    parser.add_argument("--out", default=None, help="write the rows as JSON here")
    args = parser.parse_args()
    rows = [measure(task, d, args.workers, progress=False) for task in args.tasks for d in ROWS[task]]
    if args.out:
        command = f"python -m labcore.benchmarks.behaviour_families --tasks {' '.join(args.tasks)} --out {args.out}"
        commands = [command]
        if Path(args.out).is_file() and set(args.tasks) != set(ROWS):
            # measuring some tasks again keeps the other tasks' rows, and the commands that made them
            old = json.loads(Path(args.out).read_text())
            rows = [r for r in old["rows"] if r["task"] not in args.tasks] + rows
            commands = old.get("commands", [old.get("command")]) + commands
        order = {task: k for k, task in enumerate(ROWS)}
        rows.sort(key=lambda r: (order[r["task"]], ROWS[r["task"]].index(r["distractor"])))
        write_json_atomic(args.out, {"rows": rows, "episodes": 400, "bc_seed": 0, "evaluation": "50 goals of evaluation seed 0",
                                     "commands": commands})
        print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
