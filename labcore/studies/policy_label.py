"""PPL versus CPL the way the papers ran it: bounded behaviour policies, regret labels, CPL-style training (notebook 04).

    python -m labcore reproduce ppl-study --profile paper --out assets/results/ppl-study_paper.json
    python -m labcore sweep ppl-study --profile paper --out assets/results/ppl_study [--ray auto]

The study is a grid of **cells** ``(task, dataset, method, training seed)``,
run by :mod:`labcore.sweep.runner` (:func:`sweep_cells`: per (task, dataset) a data
cell whose episodes and labelled pools are artefacts, per training seed a BC
cell whose checkpoint every method of that seed starts from, then the method
cells). Each cell's result is written atomically as its own small JSON file
under ``CELL_DIR`` (committed as soon as it exists); a run skips every cell
whose file is there with the same protocol, so the paper profile can be
completed over several sittings and machines, and the study file is a
deterministic merge of the cell files that names any cell still missing.

The stages, each a function the notebook calls on its own:

1. :func:`behaviour_specs`: the bounded mixture behaviour policies
   (:class:`labcore.sim.policies.UniformMixtureScriptedPolicy`) at the ``eps``
   that gives about 50% and 20% success, from the committed calibration files
   ``assets/results/<family>_calibration_<task>.json``. The family is the
   task's entry of ``BEHAVIOUR_FAMILIES``: uniform random mistakes
   (``mixture``) where they leave label-free BC below the ceiling, otherwise
   the expert misjudging where things are (``mislocate``), whose mistakes do
   not average out under maximum likelihood;
2. :func:`collect_dataset`: homogeneous (the 50% policy) or heterogeneous
   (episodes alternating between the 20% and the 50% policy) episodes, from
   benchmark seeds 1000 and up;
3. :func:`label_pool`: 64-step segments on a 16-step grid, labelled by the
   oracle regret score of :mod:`labcore.data.oracle` (or, for the contrast, by raw
   return), with the data statistics;
4. :func:`train_reference`: label-free BC on every episode (maximum likelihood
   of the squashed-Gaussian policy at the executed actions), the start of
   every method;
5. :func:`train_method`: one method (:mod:`labcore.learn.segment_training`, or
   :mod:`labcore.learn.piql`) with a success curve;
6. :func:`final_evaluation`: deterministic actions on evaluation benchmark
   seeds 0, 1, ... (disjoint from the data's goals), Wilson intervals.
"""

from __future__ import annotations

import hashlib
import json
import tempfile
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np

from labcore.core.atomic import read_json_object, write_json_atomic
from labcore.core.paths import RESULTS_DIR, runs_dir
from labcore.core.profiles import PROFILES
from labcore.data.behaviour_labels import ENTROPY_SAMPLES, QUADRATURE_NODES, phi_of, with_labels
from labcore.data.calibration import MIXTURE_STD, behaviour_spec
from labcore.data.oracle import restore_check
from labcore.learn.bc import BCConfig, train_bc
from labcore.sim.models import save_policy
from labcore.sim.policies import LIFT_TASK, mislocation_for
from labcore.sim.rollouts import PolicySpec, collection_jobs, difference_interval, evaluate, run_jobs, wilson_interval  # noqa: F401 - difference_interval: notebook 04 reads it from here
from labcore.data.segment_data import action_quality, grid_segments, label_agreement, regret_scores
from labcore.core.seed_stats import seed_bootstrap_interval, seed_change, seed_interval, seed_summary  # noqa: F401 - the study's interval helpers, read from here by notebook 04 and its tests
from labcore.learn.pair_training import EpisodeTensors
from labcore.learn.segment_training import KL_OF_METHOD, METHOD_DEFAULTS, SegmentTrainingConfig, train_on_segments

PPL_TASKS: tuple[str, ...] = ("bin-picking-v3", "button-press-v3", "door-open-v3", "drawer-open-v3", "plate-slide-v3", "sweep-into-v3")
"""The six Meta-World tasks of the PPL paper's offline study."""
DATASETS: tuple[str, ...] = ("homogeneous", "heterogeneous")
METHODS: tuple[str, ...] = ("bc", "cpl", "ppl", "ppl_deterministic", "cpl_bc", "ppl_bc", "dpo", "piql", "ppl_offset_only", "ppl_one_sample")
"""BC (the common start), CPL, PPL and its label-free ablation first (the comparison the study is about), then
CPL+BC, PPL+BC, DPO and the two-stage P-IQL, then PPL's two other ablations: the exact KL's label constant without
its gradient (``ppl_offset_only``) and the earlier one-sample KL (``ppl_one_sample``)."""
PPL_ABLATIONS: tuple[str, ...] = ("ppl_offset_only", "ppl_one_sample", "ppl_deterministic")
"""The variants of PPL that each remove part of the label: its gradient, all but a one-sample constant, everything."""
LEGACY_NAMES: dict[str, str] = {"ppl_one_sample": "ppl"}
"""Methods whose cells were computed under another name. Until the exact KL existed, notebook 04's ``ppl`` *was* the
one-sample estimate; those cells (protocol version 1, files renamed from ``__ppl__`` to ``__ppl_one_sample__``, their
content untouched, so their own ``method`` field still says ``ppl``) keep their identity: :func:`protocol` writes the
old name into the protocol of ``ppl_one_sample``, so its hash is the one they carry."""
PLAN_ONLY_FIELDS: tuple[str, ...] = ("headline_tasks", "headline_seeds", "contrasts")
""":class:`StudyScale` fields that say which cells to plan, not how a cell is computed: left out of every protocol."""
RETURN_CONTRASTS: tuple[str, ...] = ("cpl_return", "ppl_return")
"""CPL and PPL trained on raw segment-return labels: the contrast that shows why the theory needs regret."""
BEHAVIOUR_FAMILIES: dict[str, str] = {
    "bin-picking-v3": "mixture", "door-open-v3": "mixture",
    "button-press-v3": "mislocate", "drawer-open-v3": "mislocate", "plate-slide-v3": "mislocate", "sweep-into-v3": "mislocate",
    LIFT_TASK: "mixture",
}
"""Behaviour family of each task (see :mod:`labcore.data.calibration`). With uniform random mistakes BC recovered the expert
on button pressing, drawer opening and plate sliding (100% on the homogeneous data), and on sweeping CPL and PPL fell
below their BC start (the cells kept in ``assets/results/ppl_study/paper-uniform-mixture/``); those four get biased
mistakes. Door opening's clone stays near the ceiling under every family measured
(``assets/results/behaviour_families.json``), so it keeps the first; drawer opening's too on its homogeneous data.
On Lift the uniform mistakes leave room at the study's size, and a clone's success depends on its
training seed as much as on the data: from the first 200 episodes BC succeeded on 22%, 30% and 98% of the 50
evaluation episodes for training seeds 0-2 (homogeneous data, 56% successful; mean 50%) and on 58%, 0% and 28%
(heterogeneous, 43%; mean 29%); from 400 episodes on 84%, 88%, 20% (mean 64%) and 70%, 86%, 100% (mean 85%, at the
``BC_CEILING``). So Lift's study collects 200 episodes per dataset (``labcore.studies.lift.LABEL_STUDY_SCALES``). The
``mislocate`` family is not used on Lift: its mean action is biased by about ``eps * |MISLOCATION|``, the clone fitted
to that mean rests beside the cube instead of around it, and a first probe at 10 cm found no success from any clone
(its rows: ``--distractors mislocate``). The rows above: ``python -m labcore.benchmarks.behaviour_families --tasks Lift
--distractors uniform --datasets homogeneous heterogeneous --episodes 200 400 --bc-seeds 0 1 2 --out
assets/results/behaviour_families.json``."""
CELL_DIR = RESULTS_DIR / "ppl_study"
PROTOCOL_VERSION = 1
"""Bumped whenever a change makes earlier cell files incomparable."""


@dataclass(frozen=True)
class StudyScale:
    """Sizes of one profile of the study."""

    tasks: tuple[str, ...]
    """Meta-World tasks, or Robosuite's ``"Lift"`` (each needs a committed calibration of its behaviour family)."""
    episodes: int
    """Episodes per dataset."""
    segments_per_episode: int
    """Segments kept per episode (of its grid starts), so the pool holds about ``episodes`` times this."""
    bc_epochs: int
    """Epochs of the label-free BC start."""
    steps: int
    """Preference updates per method."""
    eval_every: int
    """Updates between points of the success curve."""
    curve_goals: int
    """Goals of evaluation seed 0 behind each point of the curve."""
    eval_seeds: int
    """Evaluation benchmark seeds (50 goals each) for the final number."""
    seeds: int
    """Training seeds per cell."""
    methods: tuple[str, ...] = METHODS
    """Which methods to run."""
    contrast_tasks: tuple[str, ...] = ("bin-picking-v3", "door-open-v3")
    """Tasks that also get the return-label contrast."""
    contrasts: tuple[str, ...] = RETURN_CONTRASTS
    """Which return-label methods a contrast task gets (of :data:`RETURN_CONTRASTS`)."""
    feedback: str = "dense"
    """``dense`` or ``sparse`` (see :mod:`labcore.data.segment_data`)."""
    segment_length: int = 64
    """Steps per segment (the CPL paper's)."""
    stride: int = 16
    """Grid of segment starts."""
    max_episode_steps: int = 150
    """Episode length of data and evaluation."""
    gamma: float = 0.99
    """Discount of the regret labels and of PPL."""
    policy: str = "truncated"
    """The learned policy class: ``truncated`` (a Gaussian truncated to the box) or ``squashed`` (``tanh`` of a Gaussian); see :mod:`labcore.sim.models`."""
    headline_tasks: tuple[str, ...] = ()
    """Tasks whose claims carry the study (more training seeds there)."""
    headline_seeds: int = 0
    """Training seeds on the headline tasks (at least ``seeds``; 0: ``seeds`` everywhere)."""
    eval_goals: int = 50
    """Goals (Lift: episode seeds) per evaluation seed behind the final number; a protocol records it only where it is
    not the 50 every Meta-World cell was evaluated on, so their hashes stay as they were."""

    def seeds_for(self, task: str) -> int:
        """Training seeds of ``task``: ``headline_seeds`` on a headline task, else ``seeds``."""
        return max(self.seeds, self.headline_seeds) if task in self.headline_tasks else self.seeds

    def methods_for(self, task: str) -> tuple[str, ...]:
        """The methods run on ``task``: ``methods``, then ``contrasts`` on a contrast task."""
        return self.methods + (self.contrasts if task in self.contrast_tasks else ())


SCALES = {
    "smoke": StudyScale(tasks=("bin-picking-v3",), episodes=8, segments_per_episode=2, bc_epochs=2, steps=6, eval_every=3, curve_goals=2,
                        eval_seeds=1, seeds=1, methods=("bc", "cpl", "ppl", "ppl_deterministic"), contrast_tasks=(), eval_goals=10),
    # the lesson trains CPL, PPL and CPL on return labels live on both datasets (about a minute each on 2 cores); the
    # ablations come from committed files: benchmarks.ppl_settings at these sizes, the paper cells for all six tasks
    "lab": StudyScale(tasks=("bin-picking-v3",), episodes=150, segments_per_episode=6, bc_epochs=30, steps=1000, eval_every=250, curve_goals=20,
                      eval_seeds=1, seeds=1, methods=("bc", "cpl", "ppl"), contrast_tasks=("bin-picking-v3",), contrasts=("cpl_return",)),
    "paper": StudyScale(tasks=PPL_TASKS, episodes=400, segments_per_episode=6, bc_epochs=30, steps=2000, eval_every=500, curve_goals=25,
                        eval_seeds=2, seeds=3, headline_tasks=("bin-picking-v3", "button-press-v3", "plate-slide-v3"), headline_seeds=5),
}


def env_id_of(task: str) -> str:
    """The environment of a study task: ``robosuite/Lift`` for :data:`labcore.sim.policies.LIFT_TASK`, Meta-World's otherwise."""
    return f"robosuite/{task}" if task == LIFT_TASK else f"metaworld/{task}"


def behaviour_family(task: str) -> str:
    """The behaviour family of ``task`` (``BEHAVIOUR_FAMILIES``)."""
    if task not in BEHAVIOUR_FAMILIES:
        raise ValueError(f"no behaviour family for {task!r}; the study's tasks are {sorted(BEHAVIOUR_FAMILIES)}.")
    return BEHAVIOUR_FAMILIES[task]


def behaviour_levels(task: str) -> dict[str, float]:
    """The calibrated ``eps`` for 50% and 20% success, from ``assets/results/<family>_calibration_<task>.json``."""
    family = behaviour_family(task)
    path = RESULTS_DIR / f"{family}_calibration_{task}.json"
    if not path.is_file():
        raise FileNotFoundError(
            f"no {family} calibration for {task} at {path.relative_to(RESULTS_DIR.parent.parent)}; make it with "
            f"`python -m labcore calibrate --family {family} --env {env_id_of(task)} --noise-levels 0 0.1 0.2 0.3 0.4 0.5 0.6 0.7 0.8 "
            f"--out assets/results/{path.name}`."
        )
    fix = f"make it again with `python -m labcore calibrate --family {family} --env {env_id_of(task)} ... --out assets/results/{path.name}`"
    record = read_json_object(path, fix)
    if record.get("family") != family:
        raise ValueError(f"{path.name} is not a {family} calibration (family {record.get('family')!r}); {fix}.")
    try:
        return {"0.5": float(record["targets"]["0.5"]), "0.2": float(record["targets"]["0.2"])}
    except (KeyError, TypeError, ValueError):
        raise ValueError(f"{path.name} has no numeric targets '0.5' and '0.2'; {fix}.") from None


def behaviour_specs(task: str, dataset: str) -> list[PolicySpec]:
    """The behaviour policies of ``dataset``: the 50% one, or the 20% and the 50% ones (episodes alternate between them)."""
    levels, family = behaviour_levels(task), behaviour_family(task)
    if dataset == "homogeneous":
        return [behaviour_spec(family, levels["0.5"])]
    if dataset == "heterogeneous":
        return [behaviour_spec(family, levels["0.2"]), behaviour_spec(family, levels["0.5"])]
    raise ValueError(f"dataset must be one of {DATASETS}; got {dataset!r}.")


def collect_dataset(task: str, dataset: str, scale: StudyScale, seed: int = 0, workers: int | None = None, progress: bool = True):
    """The episodes of one dataset (ids set to their position); the heterogeneous one alternates its two policies."""
    specs = behaviour_specs(task, dataset)
    indices = [k % len(specs) for k in range(scale.episodes)]
    offset = 0 if dataset == "homogeneous" else 1  # distinct episode seeds for the two datasets
    jobs = collection_jobs(env_id_of(task), scale.episodes, seed + offset, policy_indices=indices, max_episode_steps=scale.max_episode_steps)
    episodes = run_jobs(jobs, specs, workers, f"{task} {dataset} data", progress)
    for i, ep in enumerate(episodes):
        ep.episode_id = i
    return episodes


def label_pool(episodes, scale: StudyScale, seed: int = 0, workers: int | None = None, progress: bool = True):
    """The regret-labelled pool, the return-labelled pool (same segments) and the data statistics."""
    rng = np.random.default_rng([seed, 3])
    pool = grid_segments(episodes, scale.segment_length, scale.stride, scale.segments_per_episode, rng)
    clock = time.perf_counter()
    scores, info = regret_scores(episodes, pool, scale.gamma, workers, progress)
    label_s = time.perf_counter() - clock
    regret_pool = pool.with_scores(scores)
    quality = action_quality(episodes, pool)
    policies = sorted({ep.policy_id for ep in episodes})
    actions = np.concatenate([ep.actions for ep in episodes])
    stats = {
        "episodes": len(episodes), "segments": len(pool),
        "success_rate": float(np.mean([ep.succeeded for ep in episodes])),
        "success_by_policy": {p: float(np.mean([ep.succeeded for ep in episodes if ep.policy_id == p])) for p in policies},
        "share_actions_at_limits": float(np.mean(np.abs(actions) > 0.99)),
        "label_agreement_with_action_quality": {"regret": label_agreement(scores, quality, np.random.default_rng([seed, 5])),
                                                "return": label_agreement(pool.score, quality, np.random.default_rng([seed, 5]))},
        "label_correlation_with_start": {"regret": float(np.corrcoef(scores, pool.start)[0, 1]),
                                         "return": float(np.corrcoef(pool.score, pool.start)[0, 1])},
        "regret_ties": float(np.mean(np.diff(np.sort(scores)) == 0)),
        "oracle_expert_steps": info["expert_steps"], "oracle_s": label_s,
    }
    return regret_pool, pool, stats


def train_reference(episodes, scale: StudyScale, seed: int, progress: bool = True):
    """Label-free BC: the bounded policy fitted by maximum likelihood to every executed action (learned log std)."""
    if scale.policy not in ("truncated", "squashed"):
        raise ValueError(f"policy must be 'truncated' or 'squashed'; got {scale.policy!r}.")
    config = BCConfig(epochs=scale.bc_epochs, seed=seed, successful_only=False, target="executed_action",
                      squash=scale.policy == "squashed", truncate=scale.policy == "truncated", learn_log_std=True)
    policy, _ = train_bc(episodes, config, progress)
    return policy


def method_config(method: str, scale: StudyScale, seed: int) -> SegmentTrainingConfig:
    """The training settings of a segment method (``cpl_return``/``ppl_return`` use CPL's/PPL's)."""
    base = method.replace("_return", "")
    return SegmentTrainingConfig(**{**METHOD_DEFAULTS[base], "steps": scale.steps, "eval_every": scale.eval_every, "feedback": scale.feedback,
                                    "gamma": scale.gamma, "seed": seed})


def evaluator(task: str, goals: int, seeds: int = 1, workers: int | None = None, max_episode_steps: int = 150):
    """``policy -> success rate`` under the lab's protocol (deterministic actions, benchmark seeds 0..seeds-1)."""
    def run(policy) -> float:
        return evaluate_policy(policy, task, goals, seeds, workers, max_episode_steps).success_rate
    return run


def evaluate_policy(policy, task: str, goals: int, seeds: int, workers: int | None = None, max_episode_steps: int = 150):
    """The lab's evaluation protocol for an in-memory policy (saved to a temporary checkpoint for the worker processes)."""
    with tempfile.TemporaryDirectory() as tmp:
        path = save_policy(policy, Path(tmp) / "policy.pt")
        return evaluate(env_id_of(task), PolicySpec("checkpoint", None, str(path)), n_seeds=seeds, n_goals=goals, workers=workers,
                        max_episode_steps=max_episode_steps, progress=False)


def train_method(method: str, reference, episodes, data: EpisodeTensors, regret_pool, return_pool, scale: StudyScale, seed: int,
                 task: str, workers: int | None = None, progress: bool = True):
    """Fine-tune ``reference`` with ``method``; returns ``(policy, history, extra)``."""
    curve = evaluator(task, scale.curve_goals, 1, workers, scale.max_episode_steps)
    if method == "piql":
        from labcore.learn.piql import PIQLConfig, train_piql

        cfg = PIQLConfig(reward_steps=max(1, scale.steps // 2), steps=scale.steps, eval_every=scale.eval_every, feedback=scale.feedback,
                         gamma=scale.gamma, seed=seed)
        result = train_piql(reference, episodes, data, regret_pool, cfg, evaluate_fn=curve, progress=progress)
        return result.policy, result.history, {"parameter_counts": result.config["parameter_counts"]}
    pool = return_pool if method.endswith("_return") else regret_pool
    extra = {}
    if KL_OF_METHOD.get(method.replace("_return", "")) in ("exact", "offset_only"):
        data, error = with_labels(data, episodes, phi_of(reference.config), seed=0)
        extra["label"] = {**label_protocol(reference.config), "neg_entropy_max_standard_error": error}
    result = train_on_segments(reference, data, pool, method_config(method, scale, seed), evaluate_fn=curve, progress=progress)
    return result.policy, result.history, extra


def label_protocol(policy_config) -> dict:
    """How the exact KL's label terms are computed (part of the protocol of the methods that read them)."""
    # these two strings name the modules as they were when the cells were hashed (before the move into subpackages):
    # they are part of every exact-KL cell's protocol hash, so they stay as they are
    return {"kl": "exact moments (labcore.behaviour_labels)", "phi": phi_of(policy_config), "entropy_samples": ENTROPY_SAMPLES,
            "quadrature_nodes": QUADRATURE_NODES, "behaviour_family": "bounded mixture (labcore.policies.UniformMixtureScriptedPolicy)"}


def protocol(scale: StudyScale, task: str, dataset: str, method: str) -> dict:
    """What a cell's result depends on (its file is reused only if this matches).

    A method of :data:`LEGACY_NAMES` is written under its old name, so its earlier cells keep their hashes; the methods
    whose KL reads the labels' moments add how those are computed (``label``).
    """
    name = LEGACY_NAMES.get(method, method)
    settings = {} if method in ("bc", "piql") else asdict(method_config(method, scale, 0))
    settings.pop("seed", None)
    if settings:
        settings["method"] = LEGACY_NAMES.get(settings["method"], settings["method"])
    scale_record = asdict(replace(scale, tasks=(task,), methods=(name,), seeds=0))
    for field in PLAN_ONLY_FIELDS:
        scale_record.pop(field)
    if scale_record["eval_goals"] == 50:
        scale_record.pop("eval_goals")
    record = {"version": PROTOCOL_VERSION, "scale": scale_record,
              "behaviour_levels": behaviour_levels(task), "mixture_std": MIXTURE_STD, "dataset": dataset, "settings": settings}
    if behaviour_family(task) != "mixture":  # added only for the other families, so the uniform-mixture cells keep their hashes
        record["behaviour_family"] = {"family": behaviour_family(task), "mislocation": list(mislocation_for(task))}
    if KL_OF_METHOD.get(method.replace("_return", "")) in ("exact", "offset_only"):
        from labcore.sim.models import GaussianMLPConfig

        record["label"] = label_protocol(GaussianMLPConfig(squash=scale.policy == "squashed", truncate=scale.policy == "truncated"))
    return record


def protocol_hash(p: dict) -> str:
    return hashlib.sha256(json.dumps(p, sort_keys=True).encode()).hexdigest()[:16]


def cell_path(profile: str, task: str, dataset: str, method: str, seed: int, cell_dir: Path = CELL_DIR) -> Path:
    return Path(cell_dir) / profile / f"{task}__{dataset}__{method}__seed{seed}.json"


def planned_cells(scale: StudyScale, tasks=None) -> list[tuple[str, str, str, int]]:
    """Every cell ``(task, dataset, method, seed)``, in the order a run works through them: task by task,
    then training seed by seed, so that an interrupted run already holds complete comparisons."""
    tasks = tuple(tasks) if tasks else scale.tasks
    cells = []
    for task in tasks:
        methods = scale.methods_for(task)
        for seed in range(scale.seeds_for(task)):
            for dataset in DATASETS:
                for method in methods:
                    cells.append((task, dataset, method, seed))
    return cells


@dataclass
class PreparedDataset:
    """What every cell of one (task, dataset) shares: episodes, tensors, the two pools, statistics."""

    episodes: list
    data: EpisodeTensors
    regret_pool: object
    return_pool: object
    stats: dict


def prepare_dataset(task: str, dataset: str, scale: StudyScale, workers, progress: bool) -> PreparedDataset:
    """Collect and label one dataset (the same for every training seed), with the oracle's restore check."""
    clock = time.perf_counter()
    print(f"== {task} / {dataset}: collecting {scale.episodes} episodes and labelling their segments", flush=True)
    episodes = collect_dataset(task, dataset, scale, 0, workers, progress)
    collect_s = time.perf_counter() - clock
    regret_pool, return_pool, stats = label_pool(episodes, scale, 0, workers, progress)
    stats["collect_s"] = collect_s
    stats["restore_check_max_abs_diff"] = restore_check(env_id_of(task))
    return PreparedDataset(episodes, EpisodeTensors.from_episodes(episodes), regret_pool, return_pool, stats)


def run_study(profile: str, tasks=None, workers: int | None = None, progress: bool = True, cell_dir: Path = CELL_DIR,
              max_cells: int | None = None, scale: StudyScale | None = None, methods=None, training_seeds=None,
              storage: Path | None = None, ray_address: str | None = None, retries: int = 0, datasets=None,
              experiment: str = "ppl-study") -> dict:
    """Run every missing cell of the profile (at most ``max_cells``) through :mod:`labcore.sweep.runner`, then merge all cell files.

    ``methods`` / ``training_seeds`` / ``datasets`` restrict what runs *now* (e.g. BC on every task first, to see which
    tasks leave room above BC); the other cells stay planned and are listed as missing in the merged record. Datasets
    and BC checkpoints are artefacts under ``storage`` (default ``runs/sweeps/<experiment>/<profile>``), remade when a
    cell that needs them finds them missing; a BC checkpoint that comes out different from the one its finished
    cells were trained from (other code, another CPU) makes those of them in the selection run again (the others
    count as missing until a run selects them).
    """
    from labcore.sweep.runner import Sweep, run_sweep, with_inputs

    if profile not in PROFILES:
        raise ValueError(f"profile must be one of {PROFILES}; got {profile!r}.")
    scale = scale or SCALES[profile]
    cells = sweep_cells(profile, scale, tasks)
    out = Path(cell_dir) / profile
    storage = Path(storage) if storage is not None else runs_dir("sweeps", experiment, profile)
    chosen = cells_to_run(Sweep(cells, out, storage), methods, training_seeds, datasets, max_cells, f"{experiment} ({profile})")
    if chosen:
        run_sweep(with_inputs(cells, chosen), out, storage, ray_address=ray_address, retries=retries, workers=workers, progress=progress,
                  desc=f"{experiment} {profile}", cell_progress=progress)
    return merge_cells(profile, scale, tasks, cell_dir, experiment)


def cells_to_run(sweep, methods=None, training_seeds=None, datasets=None, max_cells: int | None = None, name: str = "ppl-study") -> list:
    """The method cells of ``sweep``'s grid to run now (the runner adds the data and BC cells they read).

    ``methods`` / ``training_seeds`` / ``datasets`` (``None``: all) pick the cells; of those, the missing ones run, and
    the finished ones go along to be skipped, unless the BC checkpoint they read comes out different when remade
    (then they run again). ``max_cells`` takes only missing cells, at most that many: finished ones made stale by a
    remade checkpoint wait for a later run. Prints how many cells the study has, are done and run now.
    """
    if methods is not None:
        unknown = set(methods) - set(METHODS) - set(RETURN_CONTRASTS)
        if unknown:
            raise ValueError(f"unknown method(s) {sorted(unknown)}; the study has {METHODS + RETURN_CONTRASTS}.")
    if datasets is not None and set(datasets) - set(DATASETS):
        raise ValueError(f"unknown dataset(s) {sorted(set(datasets) - set(DATASETS))}; the study has {DATASETS}.")
    cells = sweep.cells
    todo_keys = {c.key for c in sweep.to_run()[0]}
    selected = [c for c in cells if c.config.get("method") is not None
                and (methods is None or c.config["method"] in methods) and (training_seeds is None or c.config["seed"] in training_seeds)
                and (datasets is None or c.config["dataset"] in datasets)]
    missing = [c for c in selected if c.key in todo_keys]
    if max_cells is not None:
        missing = missing[:max_cells]
        chosen = missing
    else:
        chosen = [c for c in selected if c.key not in todo_keys or c in missing] if missing else []
    planned = sum(1 for c in cells if c.config.get("method") is not None)
    print(f"{name}: {planned} cells, {planned - sum(1 for c in cells if c.key in todo_keys and c.config.get('method'))} "
          f"already done, {len(missing)} to run now", flush=True)
    return chosen


def sweep_cells(profile: str, scale: StudyScale | None = None, tasks=None) -> list:
    """The study as :class:`labcore.sweep.runner.Cell` s: per (task, dataset) a data cell (episodes and labelled pools), per
    training seed a BC cell (the checkpoint every method starts from), then one cell per method reading both.

    BC and method cells keep their files and protocol hashes (``cell_path``, ``protocol_hash``), so cells computed
    before the sweep runner existed count as done.
    """
    from labcore.sweep.runner import Cell

    scale = scale or SCALES[profile]
    scale_json = json.loads(json.dumps(asdict(scale)))
    # a dataset depends on neither the methods, the seeds nor the tasks planned beside it
    data_scale = {k: v for k, v in scale_json.items() if k not in ("tasks", "methods", "seeds", "contrast_tasks", "eval_goals") + PLAN_ONLY_FIELDS}
    cells = []
    planned = planned_cells(scale, tasks)
    for task, dataset in dict.fromkeys((t, d) for t, d, _, _ in planned):
        data_key = f"{task}/{dataset}/data"
        cells.append(Cell(data_key, "labcore.studies.policy_label:data_cell",
                          {"profile": profile, "task": task, "dataset": dataset, "scale": data_scale, "behaviour_levels": behaviour_levels(task),
                           "behaviour_family": behaviour_family(task), "mislocation": list(mislocation_for(task)), "mixture_std": MIXTURE_STD,
                           "version": PROTOCOL_VERSION},
                          file=f"data/{task}__{dataset}.json", artefacts=True, on_demand=True))
        for seed in sorted({s for t, d, _, s in planned if (t, d) == (task, dataset)}):
            bc_key = f"{task}/{dataset}/bc/seed{seed}"
            for method in [m for t, d, m, s in planned if (t, d, s) == (task, dataset, seed)]:
                config = {"profile": profile, "task": task, "dataset": dataset, "method": method, "seed": seed, "scale": scale_json}
                file = cell_path(profile, task, dataset, method, seed, Path(".")).name
                expected = protocol_hash(protocol(scale, task, dataset, method))
                if method == "bc":
                    cells.append(Cell(bc_key, "labcore.studies.policy_label:bc_cell", config, (data_key,), file, expected, "protocol_hash",
                                      artefacts=True))
                else:
                    cells.append(Cell(f"{task}/{dataset}/{method}/seed{seed}", "labcore.studies.policy_label:method_cell", config,
                                      (data_key, bc_key), file, expected, "protocol_hash"))
    return cells


def _scale(config: dict) -> StudyScale:
    fields = {k: tuple(v) if isinstance(v, list) else v for k, v in config["scale"].items()}
    return StudyScale(**{"tasks": (config["task"],), "seeds": 1, **fields})


def save_prepared(prep: PreparedDataset, folder: Path) -> None:
    """Episodes (:mod:`labcore.sim.episode_arrays`, exact dtypes) and both pools as ``.npz``."""
    from labcore.sim.episode_arrays import save_episodes

    folder = Path(folder)
    save_episodes(prep.episodes, folder)
    for name, pool in (("regret", prep.regret_pool), ("return", prep.return_pool)):
        np.savez(folder / f"{name}_pool.npz", episode=pool.episode, start=pool.start, length=pool.length, rewards=pool.rewards, score=pool.score)


def load_prepared(folder: Path, stats: dict) -> PreparedDataset:
    """What :func:`save_prepared` wrote, as a :class:`PreparedDataset`."""
    from labcore.data.segment_data import SegmentPool
    from labcore.sim.episode_arrays import load_episodes

    folder = Path(folder)
    episodes = load_episodes(folder)
    pools = {}
    for name in ("regret", "return"):
        z = np.load(folder / f"{name}_pool.npz")
        pools[name] = SegmentPool(z["episode"], z["start"], int(z["length"]), z["rewards"], z["score"])
    return PreparedDataset(episodes, EpisodeTensors.from_episodes(episodes), pools["regret"], pools["return"], stats)


def data_cell(config: dict, context) -> dict:
    """Sweep cell: collect and label one dataset; episodes and pools become the cell's artefacts."""
    task, dataset = config["task"], config["dataset"]
    if behaviour_levels(task) != config["behaviour_levels"]:
        raise ValueError(f"{task}: the calibration file changed after this study was planned; run the sweep again to plan it anew.")
    prep = prepare_dataset(task, dataset, _scale(config), context.workers, context.progress)
    save_prepared(prep, context.artefact_dir)
    return {"task": task, "dataset": dataset, "profile": config["profile"], "data": prep.stats}


def _record(config: dict, ev, history, stats: dict, extra: dict, timings: dict) -> dict:
    scale, task, dataset, method = _scale(config), config["task"], config["dataset"], config["method"]
    p = protocol(scale, task, dataset, method)
    return {"task": task, "dataset": dataset, "method": method, "seed": config["seed"], "profile": config["profile"],
            "protocol_hash": protocol_hash(p), "protocol": p, **_method_fields(method, task), "successes": int(ev.successes.sum()),
            **ev.as_dict(), "curve": history, "data": stats, **extra, "timings_s": timings}


def _method_fields(method: str, task: str) -> dict:
    """Which KL estimator and behaviour family made a method cell. A BC record gets neither: every method cell records
    its BC's result fingerprint, and a BC remade by the same code must keep it."""
    if method == "bc":
        return {}
    return {"kl_estimator": KL_OF_METHOD.get(method.replace("_return", "")), "behaviour_family": behaviour_family(task)}


def bc_cell(config: dict, context) -> dict:
    """Sweep cell: label-free BC on one dataset with one training seed (its checkpoint is the artefact), evaluated."""
    from labcore.sim.models import save_policy

    (data_key,) = context.inputs
    prep = load_prepared(context.input_dirs[data_key], context.inputs[data_key]["data"])
    scale = _scale(config)
    t0 = time.perf_counter()
    policy = train_reference(prep.episodes, scale, config["seed"], context.progress)
    bc_s = time.perf_counter() - t0
    save_policy(policy, context.artefact_dir / "policy.pt")
    t0 = time.perf_counter()
    ev = evaluate_policy(policy, config["task"], scale.eval_goals, scale.eval_seeds, context.workers, scale.max_episode_steps)
    record = _record(config, ev, [], prep.stats, {}, {"bc": bc_s, "train": 0.0, "evaluate": time.perf_counter() - t0})
    _say(config, ev, record["timings_s"])
    return record


def method_cell(config: dict, context) -> dict:
    """Sweep cell: one method fine-tuned from the BC checkpoint of the same dataset and training seed, evaluated."""
    from labcore.sim.models import load_policy

    data_key, bc_key = [k for k in context.inputs if k.endswith("/data")][0], [k for k in context.inputs if "/bc/" in k][0]
    prep = load_prepared(context.input_dirs[data_key], context.inputs[data_key]["data"])
    reference = load_policy(context.input_dirs[bc_key] / "policy.pt")
    scale, seed = _scale(config), config["seed"]
    t0 = time.perf_counter()
    policy, history, extra = train_method(config["method"], reference, prep.episodes, prep.data, prep.regret_pool, prep.return_pool, scale,
                                          seed, config["task"], context.workers, context.progress)
    train_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    ev = evaluate_policy(policy, config["task"], scale.eval_goals, scale.eval_seeds, context.workers, scale.max_episode_steps)
    timings = {"bc": context.inputs[bc_key]["timings_s"]["bc"], "train": train_s, "evaluate": time.perf_counter() - t0}
    record = _record(config, ev, history, prep.stats, extra, timings)
    _say(config, ev, timings)
    return record


def _say(config: dict, ev, timings: dict) -> None:
    print(f"   {config['task']} / {config['dataset']} / {config['method']} / seed {config['seed']}: success {ev.success_rate:.1%} over "
          f"{ev.episodes} episodes (train {timings['train']:.0f} s, evaluate {timings['evaluate']:.0f} s)", flush=True)


def merge_cells(profile: str, scale: StudyScale, tasks=None, cell_dir: Path = CELL_DIR, experiment: str = "ppl-study") -> dict:
    """The study record from the cell files: per task, dataset and method the pooled success with its Wilson interval.

    Cells without a current file (missing, of another protocol, or stale: computed from a BC checkpoint or dataset whose
    result has since been made again differently, see :mod:`labcore.sweep.runner`) are listed under ``missing_cells``, never
    silently left out.
    """
    from labcore.sweep.runner import Sweep

    cells = planned_cells(scale, tasks)
    current = Sweep(sweep_cells(profile, scale, tasks), Path(cell_dir) / profile).records()
    results: dict = {}
    missing = []
    for task, dataset, method, seed in cells:
        record = current.get(f"{task}/{dataset}/{method}/seed{seed}")
        if record is None or "success_rate" not in record:
            missing.append(f"{task}/{dataset}/{method}/seed{seed}")
            continue
        entry = results.setdefault(task, {}).setdefault(dataset, {"data": record["data"], "methods": {}})["methods"].setdefault(method, {"per_seed": []})
        entry["per_seed"].append({k: record[k] for k in ("seed", "success_rate", "ci95", "episodes", "successes", "timings_s", "curve")})
        if "parameter_counts" in record:
            entry["parameter_counts"] = record["parameter_counts"]
    for task in results.values():
        for cell in task.values():
            for entry in cell["methods"].values():
                s, n = sum(r["successes"] for r in entry["per_seed"]), sum(r["episodes"] for r in entry["per_seed"])
                entry.update(success_rate=s / n, ci95=list(wilson_interval(s, n)), episodes=n,
                             **seed_summary([r["success_rate"] for r in entry["per_seed"]]))
    return {"experiment": experiment, "profile": profile, "scale": asdict(scale), "method_settings": METHOD_DEFAULTS,
            "kl_estimators": KL_OF_METHOD, "behaviour_families": {t: behaviour_family(t) for t in results}, "legacy_names": LEGACY_NAMES,
            "labels": "oracle regret (scripted expert's value by state restore); return labels for the *_return contrasts",
            "cells_planned": len(cells), "cells_done": len(cells) - len(missing), "missing_cells": missing, "tasks": results}


def _rates_by_seed(entry: dict) -> dict[int, float]:
    return {int(r["seed"]): float(r["success_rate"]) for r in entry["per_seed"]}


def _paired(a: dict, b: dict) -> list[float]:
    """Per-seed ``a - b`` over the training seeds both merged entries have, in seed order."""
    ra, rb = _rates_by_seed(a), _rates_by_seed(b)
    return [ra[k] - rb[k] for k in sorted(set(ra) & set(rb))]


def seed_difference(a: dict, b: dict) -> tuple[float, float, float, int]:
    """``(mean, low, high, n)`` of ``a - b`` over the training seeds both merged entries have: paired by seed, since
    both methods of a seed start from the same BC checkpoint (t interval of the per-seed differences)."""
    diffs = _paired(a, b)
    if not diffs:
        raise ValueError("the two entries share no training seed.")
    mean, lo, hi = seed_interval(diffs)
    return mean, lo, hi, len(diffs)


BC_CEILING = 0.85
"""BC's mean success over seeds from which a dataset leaves no room above its start (:func:`claims`)."""


def claims(merged: dict) -> list[dict]:
    """The study's claims, each judged on training seeds: a list of ``{"claim", "task", "dataset", "holds", "evidence"}``.

    ``holds`` is ``True`` or ``False`` where every cell the claim needs exists with at least two common seeds, ``None``
    where it cannot be judged yet (the evidence names what is missing). A difference "holds" when the lower end of its
    seed-level 95% interval (paired t over seeds) lies above zero. The claims, per task and dataset:

    * ``label_acts``: PPL beats each of its ablations (offset-only, one-sample, deterministic);
    * ``one_sample_beats_deterministic``: the earlier "the label helps" comparison, which the one-sample KL can win only
      through a constant of the parameters;
    * ``offset_beats_deterministic``: the exact KL's constant alone (offset-only) beats the deterministic label, so that
      a constant of the parameters is enough to produce what PPL gains over PPL-deterministic;
    * ``ppl_beats_cpl``, ``cpl_beats_bc``, ``ppl_beats_bc``;
    * ``dpo_below_bc``: DPO ends below its BC start;
    * per task, ``gap_grows``: PPL - CPL grows from homogeneous to heterogeneous data (Welch over seeds).

    A dataset whose BC start succeeds on average over its seeds at least :data:`BC_CEILING` of the time (door
    opening's clones) cannot show what a method adds: its claims are not judged, and the evidence says why.
    """
    out: list[dict] = []

    def judge(claim, task, dataset, entries: dict, a: str, b: str, sign: int = 1):
        if a not in entries or b not in entries:
            missing = [m for m in (a, b) if m not in entries]
            return {"claim": claim, "task": task, "dataset": dataset, "holds": None, "evidence": f"no cells yet for {', '.join(missing)}"}
        diffs = [sign * d for d in _paired(entries[a], entries[b])]
        if len(diffs) < 2:
            return {"claim": claim, "task": task, "dataset": dataset, "holds": None, "evidence": f"{len(diffs)} common seed(s); need 2"}
        mean, lo, hi = seed_interval(diffs)
        what = f"{a} - {b}" if sign == 1 else f"{b} - {a}"
        return {"claim": claim, "task": task, "dataset": dataset, "holds": bool(lo > 0), "mean": mean, "ci95": [lo, hi], "seeds": len(diffs),
                "evidence": f"{what} = {mean:+.1%} (seed-level 95% {lo:+.1%} to {hi:+.1%}, {len(diffs)} seeds)"}

    ceiling: set[tuple[str, str]] = set()
    for task, cells in merged["tasks"].items():
        for dataset, cell in cells.items():
            m = cell["methods"]
            bc = [r["success_rate"] for r in m["bc"]["per_seed"]] if "bc" in m else []
            if bc and np.mean(bc) >= BC_CEILING:
                ceiling.add((task, dataset))
                for claim in ("label_acts", "one_sample_beats_deterministic", "offset_beats_deterministic", "ppl_beats_cpl", "cpl_beats_bc",
                              "ppl_beats_bc", "dpo_below_bc"):
                    out.append({"claim": claim, "task": task, "dataset": dataset, "holds": None,
                                "evidence": f"BC at the ceiling ({np.mean(bc):.0%} over {len(bc)} seeds): no room to show what a method adds"})
                continue
            parts = [judge("label_acts", task, dataset, m, "ppl", other) for other in PPL_ABLATIONS]
            known = [p for p in parts if p["holds"] is not None]
            holds = None if len(known) < len(parts) else all(p["holds"] for p in parts)
            out.append({"claim": "label_acts", "task": task, "dataset": dataset, "holds": holds,
                        "evidence": "; ".join(p["evidence"] for p in parts)})
            out.append(judge("one_sample_beats_deterministic", task, dataset, m, "ppl_one_sample", "ppl_deterministic"))
            out.append(judge("offset_beats_deterministic", task, dataset, m, "ppl_offset_only", "ppl_deterministic"))
            out.append(judge("ppl_beats_cpl", task, dataset, m, "ppl", "cpl"))
            out.append(judge("cpl_beats_bc", task, dataset, m, "cpl", "bc"))
            out.append(judge("ppl_beats_bc", task, dataset, m, "ppl", "bc"))
            out.append(judge("dpo_below_bc", task, dataset, m, "dpo", "bc", sign=-1))
        if any((task, d) in ceiling for d in cells):
            out.append({"claim": "gap_grows", "task": task, "dataset": "both", "holds": None, "evidence": "BC at the ceiling on a dataset"})
            continue
        if set(cells) == set(DATASETS) and all({"ppl", "cpl"} <= set(cells[d]["methods"]) for d in DATASETS):
            hom, het = (_paired(cells[d]["methods"]["ppl"], cells[d]["methods"]["cpl"]) for d in DATASETS)
            if min(len(hom), len(het)) >= 2:
                d, lo, hi = seed_change(hom, het)
                out.append({"claim": "gap_grows", "task": task, "dataset": "both", "holds": bool(lo > 0), "mean": d, "ci95": [lo, hi],
                            "evidence": f"(PPL - CPL) heterogeneous minus homogeneous = {d:+.1%} (seed-level 95% {lo:+.1%} to {hi:+.1%})"})
                continue
        out.append({"claim": "gap_grows", "task": task, "dataset": "both", "holds": None, "evidence": "PPL and CPL cells on both datasets needed"})
    return out


def claim_table(found: list[dict], claim: str) -> dict[tuple[str, str], bool | None]:
    """``(task, dataset) -> holds`` of one claim from :func:`claims`."""
    return {(c["task"], c["dataset"]): c["holds"] for c in found if c["claim"] == claim}


def claim_of(found: list[dict], claim: str, task: str, dataset: str) -> dict:
    """The one judgement of ``claim`` on ``task`` and ``dataset`` (``"both"`` for ``gap_grows``) in :func:`claims`'s list."""
    for c in found:
        if (c["claim"], c["task"], c["dataset"]) == (claim, task, dataset):
            return c
    known = sorted({c["claim"] for c in found})
    raise KeyError(f"no judgement of {claim!r} on {task} / {dataset}; the claims are {known}, on the tasks and datasets that have cells.")
