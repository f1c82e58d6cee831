"""Policy labels on real robot data: PPL against CPL, DPO and BC (notebook 04).

    python -m labcore reproduce ppl-metaworld --profile paper --out FILE.json

For each task and each kind of dataset:

* **homogeneous**: every episode from one behaviour policy, the scripted expert
  with the action noise that gives it about 50% success;
* **heterogeneous**: episodes alternating between that policy and a noisier one
  of about 20% success (the noise levels come from the committed calibration
  files ``assets/results/noise_calibration_<task>.json``, made by
  ``python -m labcore calibrate``);

we draw pairs of 64-step segments from distinct episodes and label them by
their true segment return (ties dropped). Every method starts from the same
label-free BC policy (all episodes, regression onto the executed actions) and
fine-tunes it on the same pairs with the same optimiser: CPL, CPL+BC, PPL (the
Gaussian policy label, closed-form KL, one-step look-ahead, CPL's conservative
bias), PPL-deterministic (no label: the behaviour policy is assumed to be a
narrow Gaussian around each recorded action; with the learned policy's std
fixed, the assumed width only shifts the score by a constant, so this is the
Dirac assumption), and DPO against the BC reference. BC itself is the sixth
entry; PPL+BC (PPL with a BC term on the preferred segment, as CPL+BC) is
added so that each label-free method has a policy-labelled counterpart. Two
ablations follow: PPL without the conservative bias (the plain
``-log sigmoid(S_w - S_l)``) and PPL looking ahead to the end of the segment.

Each configuration is trained with several seeds (the seed drives BC's
initial weights, both minibatch orders and the pair sample; the datasets are
collected once per task); each trained policy is evaluated with the lab's
protocol on benchmark seeds 0, 1, ... (training data come from 1000 up), and
the per-cell success rate pools the episodes of all training seeds, with a
Wilson interval. Final policies, no checkpoint selection.
"""

from __future__ import annotations

import tempfile
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from labcore.core.atomic import read_json_object
from labcore.learn.objectives import CPL_ALPHA
from labcore.core.paths import RESULTS_DIR
from labcore.core.profiles import PROFILES
from labcore.data.labels import return_labels, sample_segment_pairs
from labcore.learn.bc import BCConfig, train_bc
from labcore.learn.pair_training import EpisodeTensors, PairIndex, PreferenceConfig, train_preferences
from labcore.sim.models import save_policy
from labcore.sim.rollouts import Episode, PolicySpec, collection_jobs, evaluate, run_jobs, wilson_interval

DATASETS: tuple[str, ...] = ("homogeneous", "heterogeneous")
STUDY_METHODS: tuple[str, ...] = ("bc", "cpl", "cpl_bc", "ppl", "ppl_bc", "ppl_deterministic", "dpo", "ppl_no_bias", "ppl_full_horizon")
"""The six methods of the comparison and PPL+BC (the counterpart of CPL+BC), then two PPL ablations
(no conservative bias; look-ahead to the segment's end)."""

SEGMENT_LENGTH = 64
"""Steps per segment (the CPL paper's choice)."""


@dataclass(frozen=True)
class StudyScale:
    """Sizes of one profile of the study."""

    tasks: tuple[str, ...]
    """Meta-World tasks (each needs a committed noise calibration)."""
    episodes: int
    """Episodes per dataset."""
    pairs: int
    """Segment pairs drawn per dataset and training seed (ties are dropped afterwards)."""
    bc_epochs: int
    """Epochs of the label-free BC starting point."""
    epochs: int
    """Fine-tuning epochs over the pairs."""
    seeds: int
    """Training seeds per (task, dataset, method)."""
    eval_seeds: int
    """Evaluation benchmark seeds per trained policy."""
    eval_goals: int = 50
    """Goals per evaluation seed."""
    methods: tuple[str, ...] = STUDY_METHODS
    """Which of ``STUDY_METHODS`` to run (the paper profile leaves out the two ablations to fit its time budget)."""
    max_episode_steps: int = 150
    """Episode length of the datasets and the evaluation."""
    bc_log_std: float = -1.0
    """Fixed log std of the label-free BC start (and of every policy fine-tuned from it)."""


SCALES = {
    "smoke": StudyScale(tasks=("bin-picking-v3",), episodes=12, pairs=60, bc_epochs=2, epochs=1, seeds=1, eval_seeds=1, eval_goals=3),
    "lab": StudyScale(tasks=("bin-picking-v3",), episodes=200, pairs=1000, bc_epochs=30, epochs=10, seeds=1, eval_seeds=1),
    "paper": StudyScale(tasks=("bin-picking-v3", "door-open-v3", "button-press-v3"), episodes=300, pairs=1000, bc_epochs=30, epochs=10, seeds=3, eval_seeds=1,
                        methods=STUDY_METHODS[:7]),
}

FINE_TUNE = dict(lr=1e-4, batch_size=32)
"""One optimiser for every fine-tuned method (Adam, cosine to 0, clip 1), so only the objective differs."""

METHOD_SETTINGS = {
    "cpl": dict(method="cpl", alpha=CPL_ALPHA, contrastive_bias=0.5),
    "cpl_bc": dict(method="cpl_bc", alpha=CPL_ALPHA, bc_weight=1.0),
    "ppl": dict(method="ppl", alpha=CPL_ALPHA, gamma=0.99, horizon=1, contrastive_bias=0.5),
    "ppl_bc": dict(method="ppl_bc", alpha=CPL_ALPHA, gamma=0.99, horizon=1, bc_weight=1.0),
    "ppl_deterministic": dict(method="ppl_deterministic", alpha=CPL_ALPHA, gamma=0.99, horizon=1, contrastive_bias=0.5, assumed_std=0.1),
    "dpo": dict(method="dpo", beta=0.01),
    "ppl_no_bias": dict(method="ppl", alpha=CPL_ALPHA, gamma=0.99, horizon=1, contrastive_bias=1.0),
    "ppl_full_horizon": dict(method="ppl", alpha=CPL_ALPHA, gamma=0.99, horizon=SEGMENT_LENGTH - 1, contrastive_bias=0.5),
}
"""Objective settings. CPL's defaults (alpha 0.1, conservative bias 0.5); PPL with the same alpha and
bias and a one-step look-ahead (as in notebook 01); DPO as in notebook 03. The look-ahead and the bias
were chosen after one probe on the lab-profile bin-picking data (see notebook 04); the two ablations
show what the other choices do."""


def task_env_id(task: str) -> str:
    """``bin-picking-v3`` -> ``metaworld/bin-picking-v3``; a full id (``robosuite/Lift``) is kept."""
    return task if "/" in task else f"metaworld/{task}"


def noise_levels(task: str) -> dict[str, float]:
    """The calibrated noise for 50% and 20% success, read from ``assets/results/noise_calibration_<name>.json``."""
    env_id = task_env_id(task)
    path = RESULTS_DIR / f"noise_calibration_{env_id.split('/')[-1]}.json"
    if not path.is_file():
        raise FileNotFoundError(
            f"no noise calibration for {task} at {path}; make it with "
            f"`python -m labcore calibrate --env {env_id} --out {path}`."
        )
    fix = f"make it again with `python -m labcore calibrate --env {env_id} --out assets/results/{path.name}`"
    try:
        targets = read_json_object(path, fix)["targets"]
        return {"0.5": float(targets["0.5"]), "0.2": float(targets["0.2"])}
    except (KeyError, TypeError):
        raise ValueError(f"{path.name} has no numeric targets '0.5' and '0.2'; {fix}.") from None


def collect_study_datasets(task: str, episodes: int, seed: int, workers: int | None = None, progress: bool = True,
                           max_episode_steps: int = 150) -> dict[str, list[Episode]]:
    """The homogeneous and heterogeneous datasets of one task (episode ids set to their position)."""
    env_id = task_env_id(task)
    sigma = noise_levels(task)
    homogeneous = run_jobs(collection_jobs(env_id, episodes, seed, max_episode_steps=max_episode_steps), [PolicySpec("scripted", sigma["0.5"])],
                           workers, "homogeneous data", progress)
    mixed = [k % 2 for k in range(episodes)]  # alternate the two behaviour policies
    heterogeneous = run_jobs(collection_jobs(env_id, episodes, seed + 1, policy_indices=mixed, max_episode_steps=max_episode_steps),
                             [PolicySpec("scripted", sigma["0.2"]), PolicySpec("scripted", sigma["0.5"])], workers, "heterogeneous data", progress)
    for data in (homogeneous, heterogeneous):
        for i, ep in enumerate(data):
            ep.episode_id = i
    return {"homogeneous": homogeneous, "heterogeneous": heterogeneous}


def return_labelled_pairs(episodes: list[Episode], n_pairs: int, rng: np.random.Generator):
    """``n_pairs`` random segment pairs labelled by their true return; ties dropped."""
    segments = sample_segment_pairs(episodes, n_pairs, SEGMENT_LENGTH, rng)
    labels = return_labels(segments.rewards.sum(-1))
    return segments.to_pairs(episodes, labels, keep=labels != 0.5)


def pooled(successes: list[int], episodes: list[int]) -> dict:
    """Success rate and Wilson interval of episodes pooled over training seeds."""
    s, n = int(sum(successes)), int(sum(episodes))
    return {"success_rate": s / n, "ci95": list(wilson_interval(s, n)), "episodes": n}


def run_ppl_study(profile: str, seed: int = 0, workers: int | None = None, progress: bool = True, tasks: tuple[str, ...] | None = None,
                  scale: StudyScale | None = None, experiment: str = "ppl-metaworld") -> dict:
    """Run the study; returns the result record (per task, dataset and method).

    ``scale`` replaces the profile's (``SCALES[profile]``), e.g. for Robosuite Lift (:mod:`labcore.studies.lift`).
    """
    if profile not in PROFILES:
        raise ValueError(f"profile must be one of {PROFILES}; got {profile!r}.")
    scale = scale if scale is not None else SCALES[profile]
    tasks = tuple(tasks) if tasks is not None else scale.tasks
    for task in tasks:
        noise_levels(task)  # fail before any work if a calibration is missing
    timings: dict[str, float] = {}
    results: dict = {}

    def say(text: str) -> None:
        if progress:
            print(text, flush=True)

    for task in tasks:
        env_id = task_env_id(task)
        clock = time.perf_counter()
        say(f"== {task}: collecting {scale.episodes} episodes per dataset")
        datasets = collect_study_datasets(task, scale.episodes, seed, workers, progress, scale.max_episode_steps)
        timings[f"{task}/collect"] = time.perf_counter() - clock
        results[task] = {"noise": noise_levels(task), "datasets": {}}
        for kind, episodes in datasets.items():
            by_policy = {pid: float(np.mean([e.succeeded for e in episodes if e.policy_id == pid])) for pid in sorted({e.policy_id for e in episodes})}
            cell = {"data_success_rate": float(np.mean([e.succeeded for e in episodes])), "data_success_by_policy": by_policy,
                    "methods": {m: {"per_seed": []} for m in scale.methods}}
            data = EpisodeTensors.from_episodes(episodes)
            for s in range(seed, seed + scale.seeds):
                clock = time.perf_counter()
                say(f"-- {task} / {kind} / training seed {s}")
                reference, _ = train_bc(episodes, BCConfig(epochs=scale.bc_epochs, seed=s, successful_only=False, target="executed_action", log_std=scale.bc_log_std), progress)
                pairs = return_labelled_pairs(episodes, scale.pairs, np.random.default_rng([seed, s]))
                index = PairIndex.from_pairs(pairs, episodes, data.obs.shape[1])
                policies = {"bc": reference}
                histories = {}
                for name in scale.methods[1:]:
                    cfg = PreferenceConfig(epochs=scale.epochs, seed=s, **FINE_TUNE, **METHOD_SETTINGS[name])
                    trained = train_preferences(reference, data, index, cfg, progress=progress)
                    policies[name], histories[name] = trained.policy, trained.history
                timings[f"{task}/{kind}/train"] = timings.get(f"{task}/{kind}/train", 0.0) + time.perf_counter() - clock
                clock = time.perf_counter()
                with tempfile.TemporaryDirectory() as tmp:
                    for name, policy in policies.items():
                        path = save_policy(policy, Path(tmp) / f"{name}.pt")
                        ev = evaluate(env_id, PolicySpec("checkpoint", None, str(path)), n_seeds=scale.eval_seeds, n_goals=scale.eval_goals,
                                      workers=workers, max_episode_steps=scale.max_episode_steps, progress=False)
                        entry = {"seed": s, "pairs": len(index), "successes": int(ev.successes.sum()), **ev.as_dict()}
                        if name in histories:
                            last = histories[name][-1]
                            entry.update(initial_logp_chosen=histories[name][0]["logp_chosen"], initial_accuracy=histories[name][0]["accuracy"],
                                         final_accuracy=last["accuracy"], final_logp_chosen=last["logp_chosen"],
                                         final_logp_rejected=last["logp_rejected"], final_mean_abs_action_mean=last["mean_abs_action_mean"])
                        cell["methods"][name]["per_seed"].append(entry)
                        say(f"   {name:>17}: success {ev.success_rate:.1%} over {ev.episodes} episodes")
                timings[f"{task}/{kind}/evaluate"] = timings.get(f"{task}/{kind}/evaluate", 0.0) + time.perf_counter() - clock
            for name, entry in cell["methods"].items():
                entry.update(pooled([r["successes"] for r in entry["per_seed"]], [r["episodes"] for r in entry["per_seed"]]))
            results[task]["datasets"][kind] = cell
    return {
        "experiment": experiment, "profile": profile, "seed": seed, "scale": asdict(scale), "segment_length": SEGMENT_LENGTH,
        "fine_tune": FINE_TUNE, "method_settings": METHOD_SETTINGS,
        "labels": "true segment return (oracle), ties dropped",
        "selection": "final policy of each method; evaluation seeds 0.. are disjoint from the data's 1000..",
        "tasks": results, "timings_s": timings, "total_s": float(sum(timings.values())),
    }
