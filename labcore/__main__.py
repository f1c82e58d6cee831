"""Command line of the lab: ``python -m labcore {collect,evaluate,calibrate,train-bc,reproduce,sweep,record,assignments,lessons} ...``."""

from __future__ import annotations

import argparse
import os
from pathlib import Path
import sys

from labcore.core.atomic import write_json_atomic


_ARGV: list[str] | None = None
"""The arguments ``main`` was called with (``sys.argv[1:]`` from a shell; a test's list in-process)."""


def recorded_command(prefix: str = "python -m labcore") -> str:
    """The command line as a result file records it: file paths inside the checkout made relative to it."""
    from labcore.core.paths import display_path

    argv = sys.argv[1:] if _ARGV is None else _ARGV
    return " ".join([prefix] + [display_path(a) if os.path.isabs(a) else a for a in argv])


def collection_kind(policy: str, noises: list[float] | None) -> str:
    """A dataset kind for a Minari id: ``scripted``, ``scripted-noise0_3``, ``bc-noise0_1-0_5`` (checkpoint ``bc.pt``)."""
    import re

    name = "scripted" if policy == "scripted" else re.sub(r"[^-_\w]", "_", Path(policy).stem)
    return name + ("-noise" + "-".join(f"{n:g}".replace(".", "_") for n in noises) if noises else "")


def cmd_collect(args: argparse.Namespace) -> int:
    from labcore.core.paths import display_path
    from labcore.data.datasets import check_can_write_dataset, default_dataset_dir, minari_dataset_id, save_dataset
    from labcore.sim.rollouts import PolicySpec, collection_jobs, run_jobs

    if args.out is None:
        args.out = default_dataset_dir(args.env, collection_kind(args.policy, args.noise))
    # everything that can refuse the output is checked before the first episode, not after the last
    minari_dataset_id(args.out)
    check_can_write_dataset(args.out, args.overwrite)
    noises = args.noise if args.noise else [None]
    specs = [PolicySpec.parse(args.policy, n) for n in noises]
    # several noise levels make a heterogeneous dataset: episodes alternate between the behaviour policies
    indices = [i % len(specs) for i in range(args.episodes)]
    jobs = collection_jobs(args.env, args.episodes, args.seed, policy_indices=indices, max_episode_steps=args.max_steps)
    print(f"collecting {args.episodes} episodes of {args.env} with {args.policy} (noise {noises}) on {args.workers or 'all'} workers")
    episodes = run_jobs(jobs, specs, workers=args.workers, desc="collect")
    policy_ids = [next(ep.policy_id for ep in episodes if ep.job.policy_index == k) for k in range(len(specs))]
    record = {"kind": "collect", "env_id": args.env, "policy_ids": policy_ids, "policy_specs": [vars(s) for s in specs],
              "seed": args.seed, "max_episode_steps": args.max_steps, "command": recorded_command()}
    out = save_dataset(args.out, episodes, record, overwrite=args.overwrite)
    for k, pid in enumerate(policy_ids):
        own = [ep.succeeded for ep in episodes if ep.job.policy_index == k]
        print(f"  {pid}: {len(own)} episodes, success rate {sum(own) / len(own):.1%}")
    print(f"wrote {display_path(out)} ({len(episodes)} episodes; Minari id {minari_dataset_id(out)})")
    return 0


def cmd_calibrate(args: argparse.Namespace) -> int:
    from dataclasses import asdict

    from labcore.data.calibration import calibrate

    result = calibrate(args.env, args.targets, args.noise_levels, args.episodes, args.seed, args.workers, args.max_steps, args.family)
    for target, sigma in result.targets.items():
        print(f"target {float(target):.0%}: noise {sigma:.3f} -> measured again {result.verified[target]:.1%}")
    write_json_atomic(args.out, dict(asdict(result), command=" ".join(["python -m labcore"] + sys.argv[1:])))
    print(f"wrote {args.out}")
    return 0


def cmd_evaluate(args: argparse.Namespace) -> int:
    from labcore.sim.rollouts import PolicySpec, evaluate

    spec = PolicySpec.parse(args.policy, None)
    print(f"evaluating {args.policy} on {args.env}: {args.seeds} seeds x {args.goals} goals, deterministic actions")
    result = evaluate(args.env, spec, n_seeds=args.seeds, n_goals=args.goals, workers=args.workers, max_episode_steps=args.max_steps)
    payload = dict(result.as_dict(), env_id=args.env, policy=args.policy, seeds=args.seeds, goals=args.goals,
                   command=" ".join(["python -m labcore"] + sys.argv[1:]))
    write_json_atomic(args.out, payload)
    lo, hi = result.ci95
    print(f"success {result.success_rate:.1%} (Wilson 95% {lo:.1%}-{hi:.1%}) over {result.episodes} episodes; mean return {result.mean_return:.1f}; wrote {args.out}")
    return 0


def cmd_train_bc(args: argparse.Namespace) -> int:
    from labcore.data.datasets import load_dataset
    from labcore.learn.bc import BCConfig, bc_training_record, train_bc
    from labcore.sim.models import save_policy

    data = load_dataset(args.data)
    config = BCConfig(epochs=args.epochs, seed=args.seed)
    policy, history = train_bc(data.episodes, config)
    save_policy(policy, args.out, bc_training_record(config, history, str(args.data)))
    print(f"wrote {args.out} (final MSE {history[-1]:.4f})")
    return 0


def cmd_reproduce(args: argparse.Namespace) -> int:
    if args.experiment == "metaworld-dpo":
        from labcore.studies.dpo_pipeline import reproduce_metaworld_dpo

        if not args.task or len(args.task) != 1:
            raise ValueError("metaworld-dpo needs exactly one --task, e.g. --task bin-picking-v3.")
        result = reproduce_metaworld_dpo(args.task[0], args.profile, seed=args.seed, workers=args.workers, rrd_dir=args.rrd_dir, policy_dir=args.policy_dir)
    elif args.experiment == "robosuite-dpo":
        from labcore.studies.lift import reproduce_robosuite_dpo

        if args.task and args.task != ["Lift"]:
            raise ValueError("robosuite-dpo runs on Lift only; leave out --task.")
        result = reproduce_robosuite_dpo(args.profile, seed=args.seed, workers=args.workers, rrd_dir=args.rrd_dir, policy_dir=args.policy_dir)
    elif args.experiment == "ppl-study":
        from labcore.studies.policy_label import run_study

        result = run_study(args.profile, tasks=tuple(args.task) if args.task else None, workers=args.workers, max_cells=args.max_cells,
                           methods=args.methods, training_seeds=args.training_seeds)
        print(f"{result['cells_done']} of {result['cells_planned']} cells done" + (f"; missing: {len(result['missing_cells'])}" if result["missing_cells"] else ""))
        result["total_s"] = sum(r["timings_s"]["train"] + r["timings_s"]["evaluate"] for t in result["tasks"].values() for c in t.values()
                                for m in c["methods"].values() for r in m["per_seed"])
    elif args.experiment == "online":
        from labcore.studies import equal_feedback as online_study

        result = online_study.run_study(args.profile, workers=args.workers)
    else:  # argparse's choices make this unreachable from the command line
        raise ValueError(f"unknown experiment {args.experiment!r}; available: metaworld-dpo, robosuite-dpo, ppl-study, online.")
    result["command"] = recorded_command()
    write_json_atomic(args.out, result)
    print(f"wrote {args.out} ({result['total_s']:.0f} s)")
    return 0


def cmd_sweep(args: argparse.Namespace) -> int:
    """Look the study up (:mod:`labcore.studies.registry`), run its missing cells of the selection, merge, write."""
    from labcore.core.paths import display_path
    from labcore.studies.registry import Incomplete, Selection, study
    from labcore.sweep.runner import Sweep, run_sweep, with_inputs

    profile = args.profile  # main() has set it from $LAB_PROFILE when not given
    s = study(args.study)
    selection = Selection(tasks=tuple(args.task) if args.task else None, methods=tuple(args.methods) if args.methods else None,
                          training_seeds=tuple(args.training_seeds) if args.training_seeds else None,
                          datasets=tuple(args.datasets) if args.datasets else None, max_cells=args.max_cells, seed=args.seed,
                          draws=args.draws, partial=args.partial)
    cells = s.cells(profile, selection)
    out = s.folder(Path(args.out), profile)
    storage = Path(args.storage) if args.storage else s.storage(profile)
    chosen = s.to_run(Sweep(cells, out, storage), selection)
    report = run_sweep(with_inputs(cells, chosen), out, storage, ray_address=args.ray, retries=args.retries, workers=args.workers,
                       desc=f"{args.study} {profile}", cell_progress=args.ray is None)  # says what it skipped and ran
    if not report.complete:
        return 1
    try:
        result = s.merge(profile, selection, Sweep(cells, out, storage))
    except Incomplete as err:
        print(err)
        return 1 if args.merged else 0
    if result.get("complete") is False:
        result["continue_with"] = (f"python -m labcore sweep {args.study} --profile {profile} --out {display_path(args.out)}"
                                   + (f" --merged {display_path(args.merged)}" if args.merged else ""))
        print(f"{args.study}: to go on: {result['continue_with']}")
    print(s.summary(result))
    if args.merged:
        result["command"] = recorded_command()
        write_json_atomic(args.merged, result)
        print(f"wrote {display_path(args.merged)}")
    return 0


def cmd_record(args: argparse.Namespace) -> int:
    from labcore.sim.envs import check_env_id
    from labcore.sim.replay import record_rollouts
    from labcore.sim.rollouts import PolicySpec

    check_env_id(args.env)
    spec = PolicySpec.parse(args.policy, args.noise)
    print(f"recording {args.episodes} episode(s) of {args.env} with {args.policy} -> {args.rrd}" + (f" and {args.html}" if args.html else ""))
    rollouts = record_rollouts(args.env, spec, args.episodes, args.rrd, args.html, seed=args.seed,
                               deterministic=True if args.deterministic else None, max_episode_steps=args.max_steps)
    for i, r in enumerate(rollouts):
        print(f"  episode {i}: {len(r.episode)} steps, return {r.episode.rewards.sum():.1f}, success {r.episode.succeeded}")
    print(f"wrote {args.rrd} (open with: rerun {args.rrd})" + (f" and {args.html} (any browser, offline)" if args.html else ""))
    return 0


def cmd_lessons(args: argparse.Namespace) -> int:
    from labcore.course import lessons

    if args.check:
        stale = lessons.stale_lessons()
        for name, problem in stale.items():
            print(f"{name}: {problem}")
        print("every lesson is its master's reading copy" if not stale else f"{len(stale)} lesson(s) differ from their masters")
        return 1 if stale else 0
    for name, what in lessons.write_lessons(only=args.notebook).items():
        print(f"{name}: {what}")
    return 0


def cmd_assignments(args: argparse.Namespace) -> int:
    from labcore.course import assignments as asg

    out_root = Path(args.out)
    notebooks = [asg.resolve_notebook(n) for n in args.notebook] if args.notebook else asg.master_notebooks()
    if args.action == "build":
        for notebook in notebooks:
            built = asg.build(notebook, out_root)
            print(f"{notebook.stem}: student notebook {args.out}/{notebook.stem}/student/{notebook.name}, "
                  f"autograder {args.out}/{notebook.stem}/autograder/{built.autograder.name}")
        return 0
    if args.action == "grade":
        if len(notebooks) != 1 or not args.submissions:
            raise ValueError("grade needs exactly one --notebook and at least one submission, e.g. "
                             "python -m labcore assignments grade --notebook 01 --submissions submissions/*.ipynb --grades grades_01.csv")
        asg.grade_submissions(notebooks[0], [Path(p) for p in args.submissions], Path(args.grades), out_root, args.timeout, args.workers)
        print(f"wrote {args.grades}")
        return 0
    failed = 0
    for notebook in notebooks:
        check = asg.two_way_check(notebook, out_root, args.timeout)
        print(check.summary(), flush=True)
        failed += bool(check.defects)
    return 1 if failed else 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m labcore", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("collect", help="record a policy-labelled Minari dataset")
    p.add_argument("--env", required=True, help="environment id, e.g. metaworld/bin-picking-v3")
    p.add_argument("--policy", required=True, help="'scripted' or a checkpoint path")
    p.add_argument("--noise", type=float, nargs="+", default=None,
                   help="Gaussian action noise std (scripted default 0; checkpoint default: its own std); several values mix behaviour policies")
    p.add_argument("--episodes", type=int, required=True)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=None,
                   help="dataset folder to create, named like NAME-v0 (a Minari id ends in a version); default "
                        "runs/datasets/<env>/<policy>[-noise<std>]-v0, whose Minari id names environment, policy and version")
    p.add_argument("--workers", type=int, default=None, help="processes (default: one per core)")
    p.add_argument("--max-steps", type=int, default=150)
    p.add_argument("--overwrite", action="store_true")
    p.set_defaults(func=cmd_collect)

    p = sub.add_parser("evaluate", help="run the evaluation protocol and write a JSON result")
    p.add_argument("--env", required=True)
    p.add_argument("--policy", required=True, help="'scripted' or a checkpoint path")
    p.add_argument("--seeds", type=int, required=True, help="benchmark seeds (each gives 50 goal configurations)")
    p.add_argument("--goals", type=int, default=50)
    p.add_argument("--out", required=True, help="result file (JSON)")
    p.add_argument("--workers", type=int, default=None)
    p.add_argument("--max-steps", type=int, default=150)
    p.set_defaults(func=cmd_evaluate)

    p = sub.add_parser("calibrate", help="find noise levels that give the scripted expert target success rates")
    p.add_argument("--env", required=True)
    p.add_argument("--targets", type=float, nargs="+", default=[0.5, 0.2])
    p.add_argument("--noise-levels", type=float, nargs="+", default=[0.1, 0.3, 0.5, 0.7, 1.0, 1.4, 2.0, 3.0])
    p.add_argument("--episodes", type=int, default=100, help="episodes per noise level")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--workers", type=int, default=None)
    p.add_argument("--max-steps", type=int, default=150)
    p.add_argument("--family", choices=["gaussian", "mixture", "mislocate"], default="gaussian",
                   help="gaussian: levels are noise stds (clipped); mixture / mislocate: levels are the probability of a uniform action / "
                        "of the expert misjudging where things are (notebook 04)")
    p.add_argument("--out", required=True)
    p.set_defaults(func=cmd_calibrate)

    p = sub.add_parser("reproduce", help="run one study in this process into one result file (the DPO pipelines with curves streamed "
                                         "to Rerun and final policies kept); `sweep` runs studies as resumable cells")
    p.add_argument("experiment", choices=["metaworld-dpo", "robosuite-dpo", "ppl-study", "online"],
                   help="metaworld-dpo: DPO collapse and recovery (notebook 03); ppl-study: PPL vs CPL on regret labels, resumable by cell (notebook 04); "
                        "robosuite-dpo: the DPO pipeline on Robosuite Lift (notebook 05; its PPL study is `sweep ppl-lift`); "
                        "online: PEBBLE vs online PPL / CPL, every run of the profile side by side on the cores (notebook 07)")
    p.add_argument("--task", nargs="+", default=None,
                   help="Meta-World task(s), e.g. bin-picking-v3 (metaworld-dpo: exactly one; ppl-study: default, the profile's tasks)")
    p.add_argument("--profile", default=None, help="smoke, lab or paper (default: $LAB_PROFILE)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--workers", type=int, default=None)
    p.add_argument("--out", required=True)
    p.add_argument("--rrd-dir", default=None, help="stream each method's training curves to Rerun recordings in this folder")
    p.add_argument("--policy-dir", default=None, help="keep every final policy as <dir>/<method>.pt (metaworld-dpo, robosuite-dpo)")
    p.add_argument("--max-cells", type=int, default=None, help="ppl-study: run at most this many missing cells now (the rest on a later run)")
    p.add_argument("--methods", nargs="+", default=None, help="ppl-study: run only these methods' cells now")
    p.add_argument("--training-seeds", type=int, nargs="+", default=None, help="ppl-study: run only these training seeds' cells now")
    p.set_defaults(func=cmd_reproduce)

    from labcore.studies.registry import STUDIES

    p = sub.add_parser("sweep", help="run a study's grid of cells here or on a Ray cluster, skipping the cells already done")
    p.add_argument("study", choices=list(STUDIES), help="; ".join(f"{name}: {st.help}" for name, st in STUDIES.items()))
    p.add_argument("--profile", default=None, help="smoke, lab or paper (default: $LAB_PROFILE)")
    p.add_argument("--out", required=True, help="run folder for the cell files (ppl-study: assets/results/ppl_study is the committed one, ppl-lift: assets/results/ppl_lift)")
    p.add_argument("--storage", default=None,
                   help="folder for artefacts (datasets, checkpoints); on a multi-machine cluster one every node can read and write")
    p.add_argument("--ray", default=None, metavar="ADDRESS", help="'auto' or HOST:PORT of a running Ray cluster (default: run here)")
    p.add_argument("--retries", type=int, default=1, help="attempts after a cell raises or its worker dies")
    p.add_argument("--workers", type=int, default=None, help="rollout processes inside a cell (default: all cores here, 1 on Ray)")
    p.add_argument("--merged", default=None, help="also write the merged study record to this file")
    p.add_argument("--task", nargs="+", default=None, help="ppl-study, ppl-lift, online: only these tasks now; metaworld-dpo: the task(s)")
    p.add_argument("--max-cells", type=int, default=None, help="ppl-study, ppl-lift: run at most this many missing cells now")
    p.add_argument("--methods", nargs="+", default=None, help="ppl-study, ppl-lift, online: run only these methods' cells now")
    p.add_argument("--training-seeds", type=int, nargs="+", default=None, help="ppl-study, ppl-lift, online: run only these seeds' cells now")
    p.add_argument("--datasets", nargs="+", default=None, choices=["homogeneous", "heterogeneous"],
                   help="ppl-study, ppl-lift: run only these datasets' cells now")
    p.add_argument("--partial", action="store_true",
                   help="online: write --merged from the cells done so far, marked incomplete with the missing cells listed; "
                        "runs no cell unless --task / --methods / --training-seeds select some")
    p.add_argument("--seed", type=int, default=0, help="metaworld-dpo / robosuite-dpo: the pipeline's seed")
    p.add_argument("--draws", type=int, default=4, help="check: number of draw cells")
    p.set_defaults(func=cmd_sweep)

    p = sub.add_parser("train-bc", help="behaviour cloning from a dataset's successful episodes")
    p.add_argument("--data", required=True)
    p.add_argument("--out", required=True, help="checkpoint file to write")
    p.add_argument("--epochs", type=int, default=60)
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(func=cmd_train_bc)

    p = sub.add_parser("record", help="record rollouts as a Rerun recording (and a Meshcat HTML page)")
    p.add_argument("--env", required=True, help="environment id, e.g. metaworld/bin-picking-v3")
    p.add_argument("--policy", required=True, help="'scripted' or a checkpoint path")
    p.add_argument("--episodes", type=int, default=1)
    p.add_argument("--rrd", required=True, help="recording to write (.rrd); replay with `rerun FILE.rrd`")
    p.add_argument("--html", default=None, help="also write a self-contained Meshcat page animating the episodes")
    p.add_argument("--noise", type=float, default=None, help="Gaussian action noise std (scripted default 0; checkpoint default: deterministic)")
    p.add_argument("--deterministic", action="store_true", help="act with the mean even if the policy has noise")
    p.add_argument("--seed", type=int, default=0, help="benchmark seed of the goals (goal i of seed s) and the episodes' noise")
    p.add_argument("--max-steps", type=int, default=150)
    p.set_defaults(func=cmd_record)

    p = sub.add_parser("assignments", help="graded assignments with Otter-Grader: build student versions, grade, check both ways")
    p.add_argument("action", choices=["build", "grade", "check"],
                   help="build: student notebooks and autograders into --out; grade: score submissions into a CSV; "
                        "check: the solution earns full marks and the untouched student version none")
    p.add_argument("--submissions", nargs="+", default=None, help="grade: the students' notebooks")
    p.add_argument("--notebook", nargs="+", default=None, help="lessons by number or name (default: every lesson with questions)")
    p.add_argument("--out", default="assignments", help="folder of the built assignments (default: assignments/)")
    p.add_argument("--grades", default="grades.csv", help="grade: the CSV to write")
    p.add_argument("--timeout", type=float, default=900, help="seconds one grading run may take")
    p.add_argument("--workers", type=int, default=None, help="grade: submissions graded side by side (default: one per CPU core)")
    p.set_defaults(func=cmd_assignments)

    p = sub.add_parser("lessons", help="write the lessons in notebooks/ from their masters in notebooks/masters/ (grading machinery taken out)")
    p.add_argument("--notebook", nargs="+", default=None, help="lessons by number or name (default: all)")
    p.add_argument("--check", action="store_true", help="write nothing; list the lessons that differ from their masters (exit 1 if any)")
    p.set_defaults(func=cmd_lessons)
    return parser


def main(argv: list[str] | None = None) -> int:
    global _ARGV
    args = build_parser().parse_args(argv)
    if getattr(args, "profile", "unset") is None:
        from labcore.core.profiles import current_profile

        args.profile = current_profile()
    from labcore.core.parallel import interrupts_stop_the_process

    _ARGV = None if argv is None else list(argv)
    try:
        with interrupts_stop_the_process():  # Ctrl-C or `kill PID` stops workers and writes nothing
            return args.func(args)
    except KeyboardInterrupt:
        print(f"interrupted: `{args.command}` stopped; no result file was written (outputs are only ever renamed into place when complete).",
              file=sys.stderr)
        return 130
    except (ValueError, FileNotFoundError, FileExistsError, ImportError) as err:
        # damaged datasets (DatasetError) and checkpoints raise ValueErrors whose message names the file and the fix
        print(f"error: {err}", file=sys.stderr)
        return 2
    finally:
        _ARGV = None  # later calls of recorded_command() outside main() read sys.argv again

if __name__ == "__main__":
    sys.exit(main())
