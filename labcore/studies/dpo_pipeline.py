"""Reproducing the course report's Meta-World result ("Preference Optimization for Continuous Robotic Control"): DPO collapses, DPOP and RLHF do not.

    python -m labcore reproduce metaworld-dpo --task bin-picking-v3 --profile lab --out FILE.json

The pipeline, in five stages that notebook 03 calls one at a time and
:func:`reproduce_dpo` composes (the course report's recipe, with the lab's choices noted):

1. demonstrations from the scripted expert (with action noise 0.1; the clone
   learns the expert's intended action, see :mod:`labcore.learn.bc`), on benchmark
   seeds from 1000 up;
2. the BC reference policy (Gaussian MLP, fixed log std -1, 60 epochs);
3. stochastic rollouts of the reference (sampling its Gaussian) and pairs by
   the report's rule, 10 per rollout; the preference methods train on the
   success-versus-failure pairs, as the report's DPO did;
4. DPO (beta 0.01, per-step mean log-probs, Adam 1e-5 cosine, 20 epochs,
   batch 32, clip 1), DPOP with the penalty outside (lambda 0.5, the seed
   report) and inside (beta 0.3, lambda 50, the DPOP paper), and RLHF
   (mean-pooled Bradley-Terry reward model, then RWR, and, online, PPO on the
   learned reward, :mod:`labcore.learn.ppo`);
5. the evaluation protocol for every method on benchmark seeds 0, 1, ...
   (never used for training or selection). Each method's **final** policy is
   reported; there is no checkpoint selection.

Writes per method: ``success_rate``, ``ci95`` (Wilson), ``episodes``,
``mean_return``, and per epoch the chosen/rejected log-probabilities per step,
preference accuracy and mean absolute action mean; plus wall times per stage.
"""

from __future__ import annotations

import contextlib
import tempfile
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from labcore.core.precision import machine_precision
from labcore.core.profiles import PROFILES
from labcore.data.labels import report_rule_pairs
from labcore.learn.bc import BCConfig, train_bc
from labcore.learn.pair_training import EpisodeTensors, PairIndex, PreferenceConfig, train_preferences
from labcore.learn.ppo import PPOConfig, ppo_finetune
from labcore.learn.rlhf import RLHFConfig, rwr_finetune, train_reward_model
from labcore.sim.models import save_policy
from labcore.sim.rollouts import PolicySpec, collection_jobs, evaluate, run_jobs


@dataclass(frozen=True)
class ReproduceScale:
    """Sizes of one profile."""

    demos: int
    """Scripted demonstrations for BC."""
    bc_epochs: int
    """BC epochs."""
    rollouts: int
    """Stochastic rollouts of the reference policy."""
    pairs_per_rollout: int
    """Pairs by the course report's rule per rollout."""
    epochs: int
    """Preference-training epochs (DPO, DPOP) and reward-model / RWR epochs."""
    eval_seeds: int
    """Evaluation benchmark seeds (each 50 goals, unless ``eval_goals`` is smaller)."""
    eval_goals: int = 50
    """Goals per evaluation seed."""
    demo_noise: float = 0.1
    """Action noise of the demonstrations."""
    ppo_iterations: int = 60
    """PPO on the learned reward: rollout-and-update rounds (the report's 60)."""
    ppo_episodes: int = 64
    """PPO: episodes per round (the report's 64)."""
    max_episode_steps: int = 150
    """Episode length (the report's 150 on Meta-World)."""
    bc_log_std: float = -1.0
    """Fixed log std of the BC policy (and so of every policy fine-tuned from it): the noise of its stochastic rollouts."""
    precision: str = field(default_factory=machine_precision)
    """Arithmetic of DPO's, DPOP's and the reward model's forward passes while they train
    (:attr:`labcore.learn.pair_training.PreferenceConfig.precision`, :attr:`labcore.learn.rlhf.RLHFConfig.precision`), chosen by the
    machine (:func:`labcore.core.precision.machine_precision`): ``bfloat16`` where the CPU has bfloat16 matrix units (an
    epoch about 1.6 times faster there; the paper-scale results stay within their intervals,
    ``assets/results/metaworld-dpo_*_paper.json`` against the float32 runs kept beside them), ``float32`` elsewhere
    (where bfloat16 is emulated and many times slower). Every result records which one it used."""


SCALES = {
    "smoke": ReproduceScale(demos=40, bc_epochs=30, rollouts=30, pairs_per_rollout=10, epochs=2, eval_seeds=1, eval_goals=5,
                            ppo_iterations=2, ppo_episodes=4),
    "lab": ReproduceScale(demos=200, bc_epochs=60, rollouts=200, pairs_per_rollout=10, epochs=20, eval_seeds=2,
                          ppo_iterations=15, ppo_episodes=32),
    "paper": ReproduceScale(demos=2500, bc_epochs=60, rollouts=1000, pairs_per_rollout=10, epochs=20, eval_seeds=24),
}

PREFERENCE_METHODS = {
    "dpo": dict(method="dpo", beta=0.01),
    "dpop_outside": dict(method="dpop_outside", beta=0.01, lam=0.5),
    "dpop_inside": dict(method="dpop_inside", beta=0.3, lam=50.0),
}


def curve_loggers(rrd_dir: str | Path | None, env_id: str, profile: str, method: str, last_epoch: int | None = None, live=None) -> list:
    """A Rerun logger for ``<rrd_dir>/<task>_<profile>_<method>.rrd`` (streaming to ``live`` too), or none without ``rrd_dir``."""
    if rrd_dir is None:
        return []
    from labcore.viz.rerun_metrics import RerunMetricsLogger

    return [RerunMetricsLogger(Path(rrd_dir) / f"{env_id.split('/')[-1]}_{profile}_{method}.rrd", recording_name=method,
                               last_epoch=last_epoch, live=live)]


@contextlib.contextmanager
def closing_loggers(callbacks: list):
    """Close the loggers after the block: their files are kept if it succeeded, deleted if it raised (or was interrupted)."""
    try:
        yield callbacks
    except BaseException:
        for cb in callbacks:
            cb.close(keep=False)
        raise
    for cb in callbacks:
        cb.close()


def reproduce_metaworld_dpo(
    task: str, profile: str, seed: int = 0, workers: int | None = None, progress: bool = True, rrd_dir: str | Path | None = None,
    policy_dir: str | Path | None = None, precision: str | None = None,
) -> dict:
    """Run the whole pipeline for one Meta-World task; returns the result record (see :func:`reproduce_dpo`).

    ``precision`` replaces the arithmetic the machine chose (:attr:`ReproduceScale.precision`).

    Notebook 03 calls the same stages one at a time: :func:`collect_demonstrations`,
    :func:`train_reference`, :func:`reference_rollouts_and_pairs`,
    :func:`train_preference_method` and :func:`train_rlhf`, :func:`evaluate_method`.
    """
    if profile not in PROFILES:
        raise ValueError(f"profile must be one of {PROFILES}; got {profile!r}.")
    env_id = task if task.startswith("metaworld/") else f"metaworld/{task}"
    scale = SCALES[profile] if precision is None else replace(SCALES[profile], precision=precision)
    return reproduce_dpo(env_id, profile, scale, "metaworld-dpo", seed, workers, progress, rrd_dir, policy_dir)


@dataclass
class PreferenceData:
    """Stage 3's output: stochastic rollouts of the reference and their pairs by the report's rule."""

    rollouts: list
    """The reference's rollouts (``Episode``), numbered ``episode_id = 0, 1, ...``."""
    pairs: list
    """Every pair by the report's rule (``PreferencePair``), ties included."""
    decisive: list
    """The success-versus-failure pairs the preference methods train on."""
    data: EpisodeTensors
    """The rollouts as padded tensors."""
    index: PairIndex
    """``decisive`` as windows into ``data``."""
    strict_index: PairIndex
    """Every strict pair as windows into ``data`` (the reward model's training set)."""


def pair_record(prefs: PreferenceData) -> dict:
    """What a replay needs to find a training pair again: the decisive pairs' rollout indices (preferred first)
    and every rollout's return (to check that a re-simulated rollout is the same one)."""
    decisive = [[p.episode_a, p.episode_b] if p.label == 1.0 else [p.episode_b, p.episode_a] for p in prefs.decisive]
    return {"decisive_pairs": decisive, "rollout_returns": [float(r.rewards.sum()) for r in prefs.rollouts]}


def collect_demonstrations(env_id: str, scale: ReproduceScale, seed: int = 0, workers: int | None = None, progress: bool = True) -> list:
    """Stage 1: ``scale.demos`` scripted demonstrations (action noise ``scale.demo_noise``), benchmark seeds 1000 and up."""
    return run_jobs(collection_jobs(env_id, scale.demos, seed, max_episode_steps=scale.max_episode_steps),
                    [PolicySpec("scripted", scale.demo_noise)], workers, "demonstrations", progress)


def train_reference(demos: list, scale: ReproduceScale, seed: int = 0, progress: bool = True):
    """Stage 2: the BC reference (fixed log std ``scale.bc_log_std``); returns ``(policy, loss per epoch)``."""
    return train_bc(demos, BCConfig(epochs=scale.bc_epochs, seed=seed, log_std=scale.bc_log_std), progress)


def reference_rollouts_and_pairs(env_id: str, reference, scale: ReproduceScale, seed: int = 0, workers: int | None = None,
                                 progress: bool = True) -> PreferenceData:
    """Stage 3: ``scale.rollouts`` stochastic rollouts of the reference, ``scale.pairs_per_rollout`` pairs each by the report's rule."""
    with tempfile.TemporaryDirectory() as tmp:
        ref_path = save_policy(reference, Path(tmp) / "bc.pt")
        rollouts = run_jobs(collection_jobs(env_id, scale.rollouts, seed + 1, max_episode_steps=scale.max_episode_steps),
                            [PolicySpec("checkpoint", None, str(ref_path))], workers, "reference rollouts", progress)
    for i, ep in enumerate(rollouts):
        ep.episode_id = i
    return preference_data(rollouts, scale, seed)


def preference_data(rollouts: list, scale: ReproduceScale, seed: int = 0) -> PreferenceData:
    """Stage 3's pairs from the reference's numbered rollouts (the report's rule, ``scale.pairs_per_rollout`` each)."""
    pairs = report_rule_pairs(rollouts, scale.pairs_per_rollout, np.random.default_rng(seed))
    decisive = [p for p in pairs if rollouts[p.episode_a].succeeded != rollouts[p.episode_b].succeeded]
    if not decisive:
        raise RuntimeError("the reference rollouts contain no success-versus-failure pair; use a larger profile.")
    data = EpisodeTensors.from_episodes(rollouts)
    T = data.obs.shape[1]
    return PreferenceData(rollouts, pairs, decisive, data, PairIndex.from_pairs(decisive, rollouts, T), PairIndex.from_pairs(pairs, rollouts, T))


def train_preference_method(name: str, reference, prefs: PreferenceData, scale: ReproduceScale, seed: int = 0, epochs: int | None = None,
                            loss_fn=None, rrd_dir: str | Path | None = None, env_id: str = "", profile: str = "", progress: bool = True,
                            live=None):
    """Stage 4a: one of ``PREFERENCE_METHODS`` on the decisive pairs; returns the :class:`TrainingResult`.

    ``loss_fn(logp_w, logp_l, ref_w, ref_l) -> [B]`` replaces the library's loss of that
    method (a student's own DPO, say) in the same trainer; ``epochs`` overrides the scale's.
    ``live`` (:func:`labcore.viz.notebook.live_viewer`) shows the curves epoch by epoch
    while they are saved under ``rrd_dir``.
    """
    if name not in PREFERENCE_METHODS:
        raise ValueError(f"unknown preference method {name!r}; choose from {', '.join(PREFERENCE_METHODS)}.")
    cfg = PreferenceConfig(epochs=scale.epochs if epochs is None else epochs, seed=seed, precision=scale.precision, **PREFERENCE_METHODS[name])
    with closing_loggers(curve_loggers(rrd_dir, env_id, profile, name, cfg.epochs, live)) as callbacks:
        return train_preferences(reference, prefs.data, prefs.index, cfg, on_epoch=callbacks, progress=progress, loss_fn=loss_fn)


def rlhf_config(scale: ReproduceScale, seed: int) -> RLHFConfig:
    """Stage 4b's reward-model and RWR settings at ``scale``."""
    return RLHFConfig(reward_epochs=scale.epochs, rwr_epochs=scale.epochs, seed=seed, precision=scale.precision)


def ppo_config(scale: ReproduceScale, seed: int) -> PPOConfig:
    """Stage 4b's PPO settings at ``scale`` (``seed``: PPO's own, for its rollouts and minibatches)."""
    return PPOConfig(iterations=scale.ppo_iterations, episodes_per_iteration=scale.ppo_episodes, seed=seed,
                     max_episode_steps=scale.max_episode_steps)


def train_rlhf(reference, prefs: PreferenceData, scale: ReproduceScale, env_id: str, seed: int = 0, workers: int | None = None,
               rrd_dir: str | Path | None = None, profile: str = "", progress: bool = True, live=None) -> dict:
    """Stage 4b: a Bradley-Terry reward model on every strict pair, then RWR (offline) and PPO (online) on it.

    Returns ``{"reward_history", "rlhf_rwr": policy, "rlhf_ppo": policy, "ppo_history"}``; ``live`` streams PPO's curves.
    """
    rlhf_cfg = rlhf_config(scale, seed)
    reward_model, reward_history = train_reward_model(prefs.data, prefs.strict_index, rlhf_cfg, progress)
    rwr_policy, _ = rwr_finetune(reference, prefs.data, reward_model, rlhf_cfg, progress)
    ppo_cfg = ppo_config(scale, seed)
    with closing_loggers(curve_loggers(rrd_dir, env_id, profile, "rlhf_ppo", ppo_cfg.iterations, live)) as callbacks:
        ppo_policy, ppo_history = ppo_finetune(reference, reward_model, env_id, ppo_cfg, workers, callbacks, progress)
    return {"reward_history": reward_history, "rlhf_rwr": rwr_policy, "rlhf_ppo": ppo_policy, "ppo_history": ppo_history}


def evaluate_method(name: str, policy, history: list | None, env_id: str, scale: ReproduceScale, policy_dir: str | Path | None = None,
                    workers: int | None = None, progress: bool = True) -> dict:
    """Stage 5: the evaluation protocol for one final policy, with its training curves; one entry of the record's ``methods``."""
    with tempfile.TemporaryDirectory() as tmp:
        path = save_policy(policy, Path(policy_dir or tmp) / f"{name}.pt")
        ev = evaluate(env_id, PolicySpec("checkpoint", None, str(path)), n_seeds=scale.eval_seeds, n_goals=scale.eval_goals, workers=workers,
                      max_episode_steps=scale.max_episode_steps, progress=progress)
    entry = ev.as_dict()
    if name == "rlhf_ppo" and history:
        entry.update({key + "_per_iteration": [m[key] for m in history] for key in ("learned_return", "env_return", "rollout_success_rate", "approx_kl")})
    elif history:
        entry.update({key + "_per_epoch": [m[key] for m in history] for key in ("logp_chosen", "logp_rejected", "accuracy", "mean_abs_action_mean", "loss")})
    return entry


def reproduce_dpo(
    env_id: str, profile: str, scale: ReproduceScale, experiment: str, seed: int = 0, workers: int | None = None, progress: bool = True,
    rrd_dir: str | Path | None = None, policy_dir: str | Path | None = None,
) -> dict:
    """Run the five stages for one environment at one scale; returns the result record.

    With ``rrd_dir``, each preference method's training curves stream to
    ``<rrd_dir>/<task>_<profile>_<method>.rrd`` (open with ``rerun FILE.rrd``).
    With ``policy_dir``, every final policy is kept as ``<policy_dir>/<method>.pt``
    (``bc.pt`` is the reference), e.g. for the replay notebook.
    """
    timings: dict[str, float] = {}
    clock = time.perf_counter()

    def lap(name: str) -> None:
        nonlocal clock
        now = time.perf_counter()
        timings[name] = timings.get(name, 0.0) + now - clock
        clock = now

    def say(text: str) -> None:
        if progress:
            print(text, flush=True)

    say(f"[1/5] {scale.demos} demonstrations of {env_id}")
    demos = collect_demonstrations(env_id, scale, seed, workers, progress)
    lap("demonstrations")
    say("[2/5] behaviour cloning")
    reference, bc_history = train_reference(demos, scale, seed, progress)
    lap("bc")
    say(f"[3/5] {scale.rollouts} rollouts of the reference and their pairs")
    prefs = reference_rollouts_and_pairs(env_id, reference, scale, seed, workers, progress)
    lap("rollouts")
    say(f"[4/5] training on {len(prefs.index)} success-vs-failure pairs (of {len(prefs.pairs)})")
    policies, histories = {"bc": reference}, {}
    for name in PREFERENCE_METHODS:
        result = train_preference_method(name, reference, prefs, scale, seed, rrd_dir=rrd_dir, env_id=env_id, profile=profile, progress=progress)
        policies[name], histories[name] = result.policy, result.history
        lap(f"train_{name}")
    say(f"      RLHF: reward model, RWR, then PPO on the learned reward ({scale.ppo_iterations} rounds of {scale.ppo_episodes} episodes)")
    rlhf = train_rlhf(reference, prefs, scale, env_id, seed, workers, rrd_dir, profile, progress)
    policies["rlhf_rwr"], policies["rlhf_ppo"], histories["rlhf_ppo"] = rlhf["rlhf_rwr"], rlhf["rlhf_ppo"], rlhf["ppo_history"]
    lap("train_rlhf")
    say(f"[5/5] evaluating {len(policies)} policies on {scale.eval_seeds} x {scale.eval_goals} goals")
    methods = {}
    for name, policy in policies.items():
        methods[name] = evaluate_method(name, policy, histories.get(name), env_id, scale, policy_dir, workers, progress)
        say(f"      {name:>13}: success {methods[name]['success_rate']:.1%} (95% CI {methods[name]['ci95'][0]:.1%}-{methods[name]['ci95'][1]:.1%})")
    lap("evaluation")
    return {
        "experiment": experiment, "env_id": env_id, "profile": profile, "seed": seed, "scale": asdict(scale),
        "selection": "final policy of each method; evaluation seeds 0.. are disjoint from the training data's 1000..",
        "reference": {"demo_success_rate": float(np.mean([d.succeeded for d in demos])), "bc_final_mse": bc_history[-1],
                      "rollout_success_rate": float(np.mean([r.succeeded for r in prefs.rollouts]))},
        "pairs": {"total": len(prefs.pairs), "success_vs_failure": len(prefs.decisive)},
        **pair_record(prefs),
        "reward_model": rlhf["reward_history"][-1] if rlhf["reward_history"] else None,
        "methods": methods,
        "timings_s": timings,
        "total_s": float(sum(timings.values())),
    }
