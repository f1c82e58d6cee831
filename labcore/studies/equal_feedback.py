"""The online study of notebook 07: PEBBLE, online PPL and online CPL at equal feedback budgets, several seeds.

Each (task, method, seed) is one independent run (:class:`OnlineJob`); the
notebook runs a profile's jobs over the machine's cores
(:func:`run_online_jobs`), and ``python -m labcore sweep online --profile
paper`` runs them as sweep cells, one result file per run, resumable
(:func:`cells`, :func:`merge`; :func:`select_cells` runs a part of the grid now
and ``merge(..., partial=True)`` records the budget reached so far, saying
what is missing). Learning curves go to Rerun as they are made
(:func:`curve_to_rerun`): from the notebook's forked workers back to the
notebook's logger, and from each sweep cell into its own recording.
:func:`summarise` turns finished runs into the
numbers the notebook asserts and the result file keeps: each method's final
success pooled over seeds and evaluation episodes with a Wilson 95% interval,
its final true return over seeds, and PPL - PEBBLE with Newcombe's interval; beside them, with the training seed as
the unit (:func:`seed_level`), the final success and the area under the success curve per seed with t intervals
over seeds, and PPL minus PEBBLE (and CPL) in both with Welch's interval over seeds.

Costs measured on the 2-core machine (``labcore.benchmarks.online_speed``
measures them again and prints the ratio): a SAC update dominates PEBBLE (one
per environment step); online PPL / CPL make ``updates_per_round`` policy
steps per round instead, so at equal environment steps they cost a fraction.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from labcore.core.seed_stats import area_under_curve, seed_change, seed_summary
from labcore.data.labels import Teacher
from labcore.online.common import OnlineRun
from labcore.online.contrastive import OnlinePreferenceConfig, run_online_preferences
from labcore.online.pebble import BPREF_METAWORLD, PebbleConfig, run_pebble
from labcore.online.sac import SACConfig
from labcore.sim.rollouts import difference_interval, wilson_interval

METHODS = ("pebble", "ppl", "cpl")

UPDATES_PER_STEP = 200 / 1500
"""Online PPL / CPL's gradient steps per environment step in ``paper``: the ``lab`` profile's 200 per round of 1,500
steps. Measured in ``lab`` (exact KL, 200-pair window, ``labcore.benchmarks.online_learns``, files in
``assets/results/online_learns``): 0.5 per step rose less on each of seeds 0-2 (+66, +186, +294 against +115, +282,
+372) at 2.7 times the time; more passes over a short window fit the last pairs, not the task."""


@dataclass(frozen=True)
class OnlineScale:
    """One profile of the online study.

    ``lab`` (one task, three seeds, 12,000 steps and 500 queries per run: PEBBLE asks 50 per session in ten sessions,
    online PPL / CPL 63 per round in eight rounds of 1,500 steps, the last round the 59 left) narrows PEBBLE's reward
    networks to 128 units and stops each reward fit after 50 passes (B-Pref: 256 and 200), since on two cores the
    reward fits would otherwise take most of the notebook's time; the SAC learning rates are 3e-4 (B-Pref's
    ``agent/sac.yaml``: 1e-4), so that the short runs learn.

    ``paper`` runs PEBBLE as B-Pref's Meta-World scripts do (:data:`labcore.online.pebble.BPREF_METAWORLD`: episodes of 500
    steps, dm_control's own 1,000 for point mass) and online PPL / CPL with the choices measured in the ``lab``
    profile (``labcore.benchmarks.online_learns``): the closed-form KL of the stored label, a replay window of the last
    200 answered pairs, :data:`UPDATES_PER_STEP`, distinct twin queries, every twin group of a round asked (50 per
    round of ten 500-step episodes, 100 with 1,000-step episodes), so that both budgets run out together. The study's
    first protocol is :data:`PAPER_RECONSTRUCTION`.
    """

    tasks: tuple[str, ...]
    """Environment ids."""
    seeds: tuple[int, ...]
    """Seeds per (task, method)."""
    pebble: PebbleConfig
    """PEBBLE's run (its ``total_steps`` and ``max_feedback`` are the budgets every method gets)."""
    online: OnlinePreferenceConfig
    """Online PPL / CPL's run (``total_steps`` and ``max_feedback`` are overwritten by PEBBLE's)."""
    methods: tuple[str, ...] = METHODS
    """Which methods run."""
    episode_steps: tuple[tuple[str, int], ...] = ()
    """``(env_id, steps)``: the episode length of a task whose length is not ``pebble.max_episode_steps``, for every
    method (a task's own time limit: dm_control's 1,000 steps beside Meta-World's 500)."""
    queries_per_round: tuple[tuple[str, int], ...] = ()
    """``(env_id, queries)``: online PPL / CPL's queries per round on a task where it is not ``online.queries_per_round``
    (longer episodes make fewer, longer rounds, each with more twin groups)."""

    def config_for(self, method: str, task: str | None = None):
        """The run config of ``method`` on ``task`` (``None``: a task without its own episode length)."""
        length = dict(self.episode_steps).get(task, self.pebble.max_episode_steps)
        pebble = self.pebble if length == self.pebble.max_episode_steps else dataclasses.replace(self.pebble, max_episode_steps=length)
        if method == "pebble":
            return pebble
        return dataclasses.replace(self.online, total_steps=pebble.total_steps, max_feedback=pebble.max_feedback,
                                   max_episode_steps=length, eval_every=pebble.eval_every, eval_episodes=pebble.eval_episodes,
                                   segment=pebble.segment,
                                   queries_per_round=dict(self.queries_per_round).get(task, self.online.queries_per_round))


PAPER_RECONSTRUCTION = OnlineScale(
    tasks=("metaworld/reach-v3", "metaworld/drawer-close-v3", "dmc/point_mass-easy"), seeds=(0, 1, 2),
    pebble=PebbleConfig(total_steps=200_000, max_episode_steps=150, seed_steps=1000, unsup_steps=9000, interact_every=4750,
                        max_feedback=2000, queries_per_session=50, eval_every=10_000, eval_episodes=20,
                        sac=SACConfig(hidden=(256, 256), batch_size=256, actor_lr=3e-4, critic_lr=3e-4, alpha_lr=3e-4)),
    online=OnlinePreferenceConfig(episodes_per_round=10, queries_per_round=15, updates_per_round=200))
"""The ``paper`` profile's first protocol, the lab's own reconstruction before B-Pref's settings: 150-step episodes,
SAC 2x256 with batch 256, queries from every episode since step 0 and up to 200 reward passes for PEBBLE; for online
PPL / CPL 15 twin queries per round drawn with replacement, every answered pair replayed, 200 updates per round and
the one-sample KL. Its five committed cells (``assets/results/online_study``, merged in ``online_paper.json``) stay
readable and current under this name."""

EARLIER_SCALES = {"paper-reconstruction": PAPER_RECONSTRUCTION}
"""Protocols the study ran before, by name: their committed cells stay current (``cells(name)``, ``merge(name, ...)``)."""

ONLINE_SCALES = {
    "smoke": OnlineScale(
        tasks=("metaworld/reach-v3",), seeds=(0, 1),
        pebble=PebbleConfig(total_steps=1500, max_episode_steps=150, seed_steps=300, unsup_steps=300, interact_every=200,
                            max_feedback=100, queries_per_session=25, reward_epochs=20, reward_hidden=64, reset_updates=20, eval_every=750,
                            eval_episodes=2, sac=SACConfig(hidden=(64, 64), batch_size=64)),
        online=OnlinePreferenceConfig(episodes_per_round=2, queries_per_round=25, updates_per_round=20, hidden=(64, 64))),
    "lab": OnlineScale(
        tasks=("metaworld/reach-v3",), seeds=(0, 1, 2),
        pebble=PebbleConfig(total_steps=12_000, max_episode_steps=150, seed_steps=1000, unsup_steps=2000, interact_every=900,
                            max_feedback=500, queries_per_session=50, eval_every=1500, eval_episodes=10, reward_hidden=128,
                            reward_epochs=50, sac=SACConfig(hidden=(256, 256), batch_size=256, actor_lr=3e-4, critic_lr=3e-4, alpha_lr=3e-4)),
        online=OnlinePreferenceConfig(episodes_per_round=10, queries_per_round=63, updates_per_round=200)),
    "paper": OnlineScale(
        tasks=("metaworld/reach-v3", "metaworld/drawer-close-v3", "dmc/point_mass-easy"), seeds=(0, 1, 2),
        # B-Pref's num_interact is 5000; 4750 fits the 40 sessions of 50 queries (2,000) into 200,000 steps after the
        # 10,000 random and unsupervised ones (B-Pref's own Meta-World runs are 1M steps long, so its budget runs out anyway)
        pebble=dataclasses.replace(BPREF_METAWORLD, total_steps=200_000, max_feedback=2000, interact_every=4750, eval_every=10_000,
                                   eval_episodes=20),
        online=OnlinePreferenceConfig(max_episode_steps=500, episodes_per_round=10, queries_per_round=50, updates_per_step=UPDATES_PER_STEP,
                                      kl="exact", lookahead=1, replay_window=200, distinct_queries=True),
        episode_steps=(("dmc/point_mass-easy", 1000),), queries_per_round=(("dmc/point_mass-easy", 100),)),
}


def online_scale(name: str) -> OnlineScale:
    """The scale of a profile (``ONLINE_SCALES``) or of an earlier protocol (``EARLIER_SCALES``), by name."""
    scales = {**ONLINE_SCALES, **EARLIER_SCALES}
    if name not in scales:
        raise ValueError(f"the online study has no scale {name!r}; its scales: {', '.join(scales)}.")
    return scales[name]


@dataclass(frozen=True)
class OnlineJob:
    """One run of the study."""

    method: str
    env_id: str
    seed: int
    config: object
    teacher: Teacher = Teacher()


def jobs_for(scale: OnlineScale, teacher: Teacher = Teacher()) -> list[OnlineJob]:
    """Every (task, method, seed) of ``scale``."""
    return [OnlineJob(m, t, s, scale.config_for(m, t), teacher) for t in scale.tasks for m in scale.methods for s in scale.seeds]


def run_online_job(job: OnlineJob, progress=None, on_evaluation=None) -> OnlineRun:
    """Run one job (PEBBLE, or online PPL / CPL) and keep its final actor on the returned run (``run.actor``);
    ``on_evaluation(curve)`` is called after each evaluation (:func:`curve_to_rerun` streams it)."""
    if job.method == "pebble":
        return run_pebble(job.env_id, job.config, job.teacher, job.seed, progress=progress, on_evaluation=on_evaluation)
    if job.method in ("ppl", "cpl"):
        return run_online_preferences(job.method, job.env_id, job.config, job.teacher, job.seed, progress=progress,
                                      on_evaluation=on_evaluation)
    raise ValueError(f"online method must be one of {METHODS}; got {job.method!r}.")


def curve_to_rerun(logger, prefix: str):
    """An ``on_evaluation(curve)`` callback that sends each new point of a :class:`~labcore.online.common.LearningCurve` to
    ``logger`` (a ``(env_steps, metrics)`` callable such as :class:`~labcore.viz.rerun_metrics.RerunMetricsLogger`,
    whose "epoch" axis is then the environment step) as ``<prefix>_success``, ``_return`` and ``_queries``; the
    first call also sends the points made before it (a run evaluates once before its first callback)."""
    logged = 0

    def log(curve) -> None:
        nonlocal logged
        for i in range(logged, len(curve.env_steps)):
            logger(curve.env_steps[i], {f"{prefix}_success": curve.success[i], f"{prefix}_return": curve.mean_return[i],
                                        f"{prefix}_queries": curve.queries[i]})
        logged = len(curve.env_steps)
    return log


def curve_names(jobs: list[OnlineJob]) -> list[str]:
    """The metric names :func:`run_online_jobs` streams for ``jobs``: ``<method>_seed<seed>_success``, ``_return`` and
    ``_queries`` per run (pass them as ``names=`` to :class:`~labcore.viz.rerun_metrics.RerunMetricsLogger`)."""
    return [f"{j.method}_seed{j.seed}_{what}" for j in jobs for what in ("success", "return", "queries")]


# Set in the parent before the workers are forked, so that each worker inherits the queue its curves go back by.
_CURVE_QUEUE = None


def _one_thread_job(job: OnlineJob) -> OnlineRun:
    import torch

    torch.set_num_threads(1)  # one run per core: torch's own threads would fight the other worker
    queue = _CURVE_QUEUE
    send = None if queue is None else curve_to_rerun(lambda steps, metrics: queue.put((steps, metrics)), f"{job.method}_seed{job.seed}")
    return run_online_job(job, on_evaluation=send)


def run_online_jobs(jobs: list[OnlineJob], workers: int, desc: str = "online runs", curves=None) -> list[OnlineRun]:
    """Every job, ``workers`` at a time in forked processes (in order), with a progress bar over runs.

    ``curves``: a ``(env_steps, metrics)`` callable, typically a
    :class:`~labcore.viz.rerun_metrics.RerunMetricsLogger` made with ``names=curve_names(jobs)``, that gets every
    evaluation of every run as it happens (the workers send the points back; this process logs them, so only it
    talks to Rerun), so the curves grow in a live viewer while the runs go.
    """
    global _CURVE_QUEUE
    from labcore.core.parallel import map_in_workers

    if workers <= 1:
        from labcore.core.progress import tqdm

        return [run_online_job(j, on_evaluation=None if curves is None else curve_to_rerun(curves, f"{j.method}_seed{j.seed}"))
                for j in tqdm(jobs, desc=desc)]
    if curves is None:
        return map_in_workers(_one_thread_job, jobs, workers, desc=desc)
    import multiprocessing
    import threading

    queue = multiprocessing.get_context("fork").Queue()

    def drain() -> None:
        for point in iter(queue.get, None):
            curves(*point)

    reader = threading.Thread(target=drain, name="online-curves", daemon=True)
    reader.start()
    _CURVE_QUEUE = queue
    try:
        return map_in_workers(_one_thread_job, jobs, workers, desc=desc)
    finally:
        _CURVE_QUEUE = None
        queue.put(None)  # after every worker has ended: the points they sent are all in the queue before it
        reader.join(timeout=10)  # a worker ended mid-message (an error elsewhere) must not hang the caller


def summarise(runs: list) -> dict:
    """``{task: {"methods": {method: entry}, "comparisons": {...}}}`` from runs (:class:`OnlineRun` s or their
    :meth:`~OnlineRun.to_dict` records, e.g. sweep cells). Each entry: the seeds, their curves, the final
    evaluation's success pooled over seeds and episodes (``success_rate`` with its Wilson ``ci95``), the mean final and
    starting true return over seeds, wall seconds, queries and distinct queries (``None`` where a run did not count
    them) per seed, and :func:`seed_level`'s per-seed numbers and intervals. Comparisons: ``ppl_minus_pebble`` and
    ``ppl_minus_cpl`` in final success, ``(difference, low, high)`` with Newcombe's 95% interval, and over seeds (Welch)
    in final success, area under the curve and, where every curve counts its distinct queries, the success at equal
    distinct feedback (``equal_distinct_queries``: the fewest distinct pairs any run of the task asked;
    :func:`success_at_distinct`)."""
    out: dict = {}
    for run in sorted((r if isinstance(r, dict) else r.to_dict() for r in runs), key=lambda r: (r["env_id"], r["method"], r["seed"])):
        methods = out.setdefault(run["env_id"], {"methods": {}, "comparisons": {}})["methods"]
        entry = methods.setdefault(run["method"], {"seeds": [], "curves": [], "final_successes": [], "wall_s": [], "queries": []})
        entry["seeds"].append(run["seed"])
        entry["curves"].append(run["curve"])
        entry["final_successes"].extend(bool(x) for x in run["final_successes"])
        entry["wall_s"].append(run["wall_s"])
        entry["queries"].append(run["queries"])
        entry.setdefault("distinct_queries", []).append((run.get("notes") or {}).get("distinct_queries"))
    for task in out.values():
        for entry in task["methods"].values():
            k, n = int(np.sum(entry["final_successes"])), len(entry["final_successes"])
            entry["success_rate"] = k / n
            entry["ci95"] = wilson_interval(k, n)
            entry["final_return_mean"] = float(np.mean([c["mean_return"][-1] for c in entry["curves"]]))
            entry["start_return_mean"] = float(np.mean([c["mean_return"][0] for c in entry["curves"]]))
            entry.update(seed_level(entry["curves"]))
        methods = task["methods"]
        curves = [c for entry in methods.values() for c in entry["curves"]]
        counted = all(c.get("distinct_queries") for c in curves)
        if counted:  # every method judged on the feedback the one with the fewest distinct answers had
            task["equal_distinct_queries"] = min(c["distinct_queries"][-1] for c in curves)
            for entry in methods.values():
                entry["success_at_equal_distinct_by_seed"] = [success_at_distinct(c, task["equal_distinct_queries"]) for c in entry["curves"]]
        for other in ("pebble", "cpl"):
            if "ppl" in methods and other in methods:
                task["comparisons"][f"ppl_minus_{other}"] = difference_interval(methods["ppl"], methods[other])
                for what in ("final_success", "auc") + (("success_at_equal_distinct",) if counted else ()):
                    task["comparisons"][f"ppl_minus_{other}_{what}_over_seeds"] = list(
                        seed_change(methods[other][f"{what}_by_seed"], methods["ppl"][f"{what}_by_seed"]))
    return out


def success_at_distinct(curve: dict, queries: int) -> float:
    """The success of the last evaluation of ``curve`` (a :meth:`LearningCurve.to_dict`) made when at most ``queries``
    distinct pairs had been asked: what the run reached on that much distinct feedback. A run asks its queries between
    evaluations, so the point is the one before its count passed ``queries``."""
    counts = curve.get("distinct_queries") or []
    if len(counts) != len(curve["success"]):
        raise ValueError("this curve does not count distinct queries at each evaluation (a record made before they were "
                         "counted); run the cell again to compare at equal distinct feedback.")
    within = [i for i, q in enumerate(counts) if q <= queries]
    if not within:
        raise ValueError(f"the run had asked more than {queries} distinct pairs by its first evaluation.")
    return float(curve["success"][within[-1]])


MEASURES = ("final_success", "auc", "success_at_equal_distinct")
"""What :func:`claims` compares: the final success, the area under the success curve, the success at equal distinct feedback."""


def claims(merged: dict) -> list[dict]:
    """The study's verdicts, with the training seed as the unit: for each task, each comparison of online PPL with
    PEBBLE and with CPL, and each of :data:`MEASURES` the record has, ``{"task", "comparison", "measure", "mean", "ci95",
    "seeds", "verdict"}``, where the verdict reads Welch's 95% interval over seeds of PPL minus the other: ``"ahead"``
    (its low end above 0), ``"behind"`` (its high end below 0), ``"not distinguished"`` (it holds 0) or ``None`` (fewer
    than two seeds of either method: not judged)."""
    out = []
    for task, entry in merged["tasks"].items():
        methods = entry["methods"]
        for other in ("pebble", "cpl"):
            for measure in MEASURES:
                key = f"ppl_minus_{other}_{measure}_over_seeds"
                if key not in entry["comparisons"]:
                    continue
                mean, lo, hi = entry["comparisons"][key]
                seeds = min(len(methods["ppl"]["seeds"]), len(methods[other]["seeds"]))
                verdict = None if seeds < 2 else "ahead" if lo > 0 else "behind" if hi < 0 else "not distinguished"
                out.append({"task": task, "comparison": f"ppl_minus_{other}", "measure": measure, "mean": mean, "ci95": [lo, hi],
                            "seeds": seeds, "verdict": verdict})
    return out


def budget_problems(merged: dict, scale: OnlineScale) -> list[str]:
    """Every way a finished run of ``merged`` did not get the feedback the study promises (empty: equal feedback):
    each run asked exactly ``max_feedback`` queries and ran its task's ``total_steps``, to the end of the round that
    reached it for online PPL / CPL (:meth:`OnlineScale.config_for`)."""
    problems = []
    for task, entry in merged["tasks"].items():
        for method, m in entry["methods"].items():
            config = scale.config_for(method, task)
            slack = config.episodes_per_round * config.max_episode_steps if method != "pebble" else 1
            for seed, curve, queries in zip(m["seeds"], m["curves"], m["queries"]):
                if queries != config.max_feedback:
                    problems.append(f"{task} {method} seed {seed}: {queries} queries, not {config.max_feedback}")
                if not 0 <= curve["env_steps"][-1] - config.total_steps < slack:
                    problems.append(f"{task} {method} seed {seed}: ended at step {curve['env_steps'][-1]}, not {config.total_steps}")
    return problems


def seed_level(curves: list[dict]) -> dict:
    """What one method's runs show with the training seed as the unit: per seed the final success and the normalised
    area under its success curve (:func:`labcore.core.seed_stats.area_under_curve` over environment steps), each with the
    t interval of its mean over seeds (clipped to [0, 1]; ``None`` with one seed)."""
    out = {"final_success_by_seed": [float(c["success"][-1]) for c in curves],
           "auc_by_seed": [area_under_curve(c["env_steps"], c["success"]) for c in curves]}
    for what in ("final_success", "auc"):
        summary = seed_summary(out[f"{what}_by_seed"])
        out[f"{what}_seed_mean"], out[f"{what}_seed_ci95"] = summary["seed_mean"], summary["seed_ci95"]
    return out


def run_study(profile: str, workers: int | None = None, teacher: Teacher = Teacher()) -> dict:
    """Every run of ``profile`` over ``workers`` processes (default: one per core), summarised (:func:`summarise`):
    what ``python -m labcore reproduce online`` writes and notebook 07 computes live."""
    import os
    import time

    jobs = jobs_for(ONLINE_SCALES[profile], teacher)
    started = time.perf_counter()
    runs = run_online_jobs(jobs, workers or min(os.cpu_count() or 1, len(jobs)))
    return {"experiment": "online-preferences", "profile": profile, "tasks": summarise(runs), "total_s": round(time.perf_counter() - started, 1),
            "teacher": dataclasses.asdict(teacher)}


# The study as sweep cells: ``python -m labcore sweep online --profile paper --out DIR``.

LATER_FIELDS = {"online": {"kl": "one_sample", "replay_window": 0, "distinct_queries": False, "updates_per_step": 0.0},
                "pebble": {"query_pool_episodes": 0}, "sac": {"orthogonal_init": False}}
"""Config fields added after cells were committed: left out of a cell's config while at these defaults (which behave as
the code did before them), so those cells keep their hashes."""


def _without_later_defaults(config: dict, later: dict) -> dict:
    return {k: v for k, v in config.items() if not (k in later and v == later[k])}


def _config_record(job: OnlineJob) -> dict:
    config = dataclasses.asdict(job.config)
    if job.method == "pebble":
        config = dict(_without_later_defaults(config, LATER_FIELDS["pebble"]), sac=_without_later_defaults(config["sac"], LATER_FIELDS["sac"]))
    else:
        config = _without_later_defaults(config, LATER_FIELDS["online"])
    return {"method": job.method, "env_id": job.env_id, "seed": job.seed, "config": config, "teacher": dataclasses.asdict(job.teacher)}


def _job_from_record(record: dict) -> OnlineJob:
    config = dict(record["config"])
    if record["method"] == "pebble":
        config["sac"] = SACConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in config["sac"].items()})
        made = PebbleConfig(**config)
    else:
        made = OnlinePreferenceConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in config.items()})
    return OnlineJob(record["method"], record["env_id"], int(record["seed"]), made, Teacher(**record["teacher"]))


def online_cell(config: dict, context) -> dict:
    """One run as a sweep cell: its :meth:`OnlineRun.to_dict` record. When the cell has an artefact folder, its
    learning curve is logged to Rerun there at every evaluation (``curve.rrd``, finalised when the run ends) and its
    final actor is saved as ``actor.pt``; with the sweep's progress on, a bar over environment steps."""
    job = _job_from_record(config)
    artefacts = getattr(context, "artefact_dir", None)
    logger = bar = None
    if artefacts is not None:
        from labcore.viz.rerun_metrics import RerunMetricsLogger

        logger = RerunMetricsLogger(artefacts / "curve.rrd", recording_name=f"online-{job.method}-seed{job.seed}", prefix="online",
                                    last_epoch=job.config.total_steps)
    if getattr(context, "progress", False):
        from labcore.core.progress import tqdm

        bar = tqdm(total=job.config.total_steps, desc=f"{job.env_id} {job.method} seed {job.seed}", unit="step", mininterval=30)
    try:
        run = run_online_job(job, progress=bar, on_evaluation=None if logger is None else curve_to_rerun(logger, job.method))
    except BaseException:
        if logger is not None:
            logger.close(keep=False)
        raise
    finally:
        if bar is not None:
            bar.close()
    if logger is not None:
        from labcore.sim.models import atomic_torch_save

        logger.close()
        atomic_torch_save(run.actor.state_dict(), artefacts / "actor.pt")
    return run.to_dict()


def cells(profile: str, teacher: Teacher = Teacher()) -> list:
    """The study of ``profile`` (or of an earlier protocol, :data:`EARLIER_SCALES`) as sweep cells, one per (task, method, seed)."""
    from labcore.sweep.runner import Cell

    return [Cell(f"{j.env_id}/{j.method}/seed{j.seed}", "labcore.studies.equal_feedback:online_cell", _config_record(j), artefacts=True)
            for j in jobs_for(online_scale(profile), teacher)]


def select_cells(all_cells: list, tasks=None, methods=None, seeds=None) -> list:
    """The cells of ``all_cells`` to run now: those of the given tasks (full ids or names such as ``reach-v3``),
    methods and seeds (``None``: all). A name that matches no cell is an error, not an empty run."""
    def wanted(values, value, name):
        return values is None or value in values or (name == "task" and value.split("/", 1)[-1] in values)

    for name, values, present in (("task", tasks, {c.config["env_id"] for c in all_cells}),
                                  ("method", methods, {c.config["method"] for c in all_cells}),
                                  ("seed", seeds, {c.config["seed"] for c in all_cells})):
        for value in values or ():
            if value not in present and not (name == "task" and any(p.split("/", 1)[-1] == value for p in present)):
                raise ValueError(f"the online study has no {name} {value!r}; its {name}s: {', '.join(map(str, sorted(present)))}.")
    return [c for c in all_cells if wanted(tasks, c.config["env_id"], "task") and wanted(methods, c.config["method"], "method")
            and wanted(seeds, c.config["seed"], "seed")]


def merge(profile: str, records: dict[str, dict], partial: bool = False) -> dict:
    """The study record of finished cells, or a ``ValueError`` naming the missing ones.

    With ``partial=True`` the record is written from the cells finished so far instead, and says so: ``complete`` is
    false and ``missing_cells`` lists the rest (the budget reached when a study does not fit in one sitting).
    """
    expected = [c.key for c in cells(profile)]
    missing = [k for k in expected if k not in records]
    if missing and not partial:
        raise ValueError(f"the online study ({profile}) is missing {len(missing)} cells: {', '.join(missing[:6])}"
                         + (" ..." if len(missing) > 6 else "") + "; finish them (re-run the same sweep) or merge with --partial.")
    done = [k for k in expected if k in records]
    if not done:
        raise ValueError(f"the online study ({profile}) has no finished cell to merge yet.")
    return {"experiment": "online-preferences", "profile": profile, "complete": not missing, "cells_done": len(done),
            "cells_planned": len(expected), "missing_cells": missing, "tasks": summarise([records[k] for k in done]),
            "cell_seconds": {k: float(records[k]["wall_s"]) for k in done},
            "total_s": float(sum(records[k]["wall_s"] for k in done))}


def cell_actor(out, key: str, profile: str = "paper", storage=None):
    """The final actor of the finished cell ``key`` (e.g. ``"metaworld/reach-v3/ppl/seed0"``) of the sweep in ``out``:
    a :class:`~labcore.online.sac.SquashedGaussianActor` rebuilt from the cell's config with its saved ``actor.pt``, ready
    for :func:`labcore.sim.replay.record_comparison`."""
    import torch

    from labcore.online.common import GoalEnvironments
    from labcore.online.sac import SquashedGaussianActor
    from labcore.sweep.runner import Sweep

    grid = cells(profile)
    sweep = Sweep(grid, out, storage)
    if key not in sweep.by_key:
        raise ValueError(f"the online study ({profile}) has no cell {key!r}; e.g. {grid[0].key!r}.")
    weights = sweep.artefact_dir(sweep.by_key[key]) / "actor.pt"
    if sweep.record(key) is None or not weights.is_file():
        raise FileNotFoundError(f"cell {key!r} has no finished result with its actor under {out} ({weights.name} missing); "
                                f"run: python -m labcore sweep online --profile {profile} --out {out}")
    job = _job_from_record(sweep.by_key[key].config)
    shape = job.config.sac if job.method == "pebble" else job.config
    env = GoalEnvironments(job.env_id, job.config.max_episode_steps)
    actor = SquashedGaussianActor(env.observation_size, env.action_size, shape.hidden, shape.log_std_bounds)
    actor.load_state_dict(torch.load(weights, weights_only=True))
    return actor.eval()
