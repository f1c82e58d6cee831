"""Reproducing the seed report's Meta-World result: DPO collapses, DPOP and RLHF do not.

    python -m labcore reproduce metaworld-dpo --task bin-picking-v3 --profile lab --out FILE.json

The pipeline (seed-2 recipe, LAB_NOTES section 2, with the lab's choices noted):

1. demonstrations from the scripted expert (with action noise 0.1; the clone
   learns the expert's intended action, see :mod:`labcore.bc`), on benchmark
   seeds from 1000 up;
2. the BC reference policy (Gaussian MLP, fixed log std -1, 60 epochs);
3. stochastic rollouts of the reference (sampling its Gaussian) and pairs by
   the seed-2 rule, 10 per rollout; the preference methods train on the
   success-versus-failure pairs, as the seed's DPO did;
4. DPO (beta 0.01, per-step mean log-probs, Adam 1e-5 cosine, 20 epochs,
   batch 32, clip 1), DPOP with the penalty outside (lambda 0.5, the seed
   report) and inside (beta 0.3, lambda 50, the DPOP paper), and RLHF
   (mean-pooled Bradley-Terry reward model, then RWR, and, online, PPO on the
   learned reward, :mod:`labcore.ppo`);
5. the evaluation protocol for every method on benchmark seeds 0, 1, ...
   (never used for training or selection). Each method's **final** policy is
   reported; there is no checkpoint selection.

Writes per method: ``success_rate``, ``ci95`` (Wilson), ``episodes``,
``mean_return``, and per epoch the chosen/rejected log-probabilities per step,
preference accuracy and mean absolute action mean; plus wall times per stage.
"""

from __future__ import annotations

import tempfile
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from labcore.bc import BCConfig, train_bc
from labcore.labels import seed2_episode_pairs
from labcore.models import save_policy
from labcore.ppo import PPOConfig, ppo_finetune
from labcore.profiles import PROFILES
from labcore.rlhf import RLHFConfig, rwr_finetune, train_reward_model
from labcore.rollouts import PolicySpec, collection_jobs, evaluate, run_jobs
from labcore.training import EpisodeTensors, PairIndex, PreferenceConfig, train_preferences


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
    """Seed-2 pairs per rollout."""
    epochs: int
    """Preference-training epochs (DPO, DPOP) and reward-model / RWR epochs."""
    eval_seeds: int
    """Evaluation benchmark seeds (each 50 goals, unless ``eval_goals`` is smaller)."""
    eval_goals: int = 50
    """Goals per evaluation seed."""
    demo_noise: float = 0.1
    """Action noise of the demonstrations."""
    ppo_iterations: int = 60
    """PPO on the learned reward: rollout-and-update rounds (the seed's 60)."""
    ppo_episodes: int = 64
    """PPO: episodes per round (the seed's 64)."""
    max_episode_steps: int = 150
    """Episode length (the seed report's 150 on Meta-World)."""
    bc_log_std: float = -1.0
    """Fixed log std of the BC policy (and so of every policy fine-tuned from it): the noise of its stochastic rollouts."""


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


def curve_loggers(rrd_dir: str | Path | None, env_id: str, profile: str, method: str) -> list:
    """A Rerun logger for ``<rrd_dir>/<task>_<profile>_<method>.rrd``, or none without ``rrd_dir``."""
    if rrd_dir is None:
        return []
    from labcore.viz.rerun_metrics import RerunMetricsLogger

    return [RerunMetricsLogger(Path(rrd_dir) / f"{env_id.split('/')[-1]}_{profile}_{method}.rrd", recording_name=method)]


def reproduce_metaworld_dpo(
    task: str, profile: str, seed: int = 0, workers: int | None = None, progress: bool = True, rrd_dir: str | Path | None = None,
    policy_dir: str | Path | None = None,
) -> dict:
    """Run the whole pipeline for one Meta-World task; returns the result record (see :func:`reproduce_dpo`)."""
    if profile not in PROFILES:
        raise ValueError(f"profile must be one of {PROFILES}; got {profile!r}.")
    env_id = task if task.startswith("metaworld/") else f"metaworld/{task}"
    return reproduce_dpo(env_id, profile, SCALES[profile], "metaworld-dpo", seed, workers, progress, rrd_dir, policy_dir)


def reproduce_dpo(
    env_id: str, profile: str, scale: ReproduceScale, experiment: str, seed: int = 0, workers: int | None = None, progress: bool = True,
    rrd_dir: str | Path | None = None, policy_dir: str | Path | None = None,
) -> dict:
    """Run the whole pipeline for one environment at one scale; returns the result record.

    With ``rrd_dir``, each preference method's training curves stream to
    ``<rrd_dir>/<task>_<profile>_<method>.rrd`` (open with ``rerun FILE.rrd``).
    With ``policy_dir``, every final policy is kept as ``<policy_dir>/<method>.pt``
    (``bc.pt`` is the reference), e.g. for the replay notebook.
    """
    steps = scale.max_episode_steps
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
    demos = run_jobs(collection_jobs(env_id, scale.demos, seed, max_episode_steps=steps), [PolicySpec("scripted", scale.demo_noise)], workers, "demonstrations", progress)
    lap("demonstrations")
    say("[2/5] behaviour cloning")
    reference, bc_history = train_bc(demos, BCConfig(epochs=scale.bc_epochs, seed=seed, log_std=scale.bc_log_std), progress)
    lap("bc")
    with tempfile.TemporaryDirectory() as tmp:
        ref_path = save_policy(reference, Path(tmp) / "bc.pt")
        say(f"[3/5] {scale.rollouts} rollouts of the reference and seed-2 pairs")
        rollouts = run_jobs(collection_jobs(env_id, scale.rollouts, seed + 1, max_episode_steps=steps), [PolicySpec("checkpoint", None, str(ref_path))],
                            workers, "reference rollouts", progress)
        for i, ep in enumerate(rollouts):
            ep.episode_id = i
        pairs = seed2_episode_pairs(rollouts, scale.pairs_per_rollout, np.random.default_rng(seed))
        decisive = [p for p in pairs if rollouts[p.episode_a].succeeded != rollouts[p.episode_b].succeeded]
        data = EpisodeTensors.from_episodes(rollouts)
        lap("rollouts")
        if not decisive:
            raise RuntimeError("the reference rollouts contain no success-versus-failure pair; use a larger profile.")
        index = PairIndex.from_pairs(decisive, rollouts, data.obs.shape[1])
        say(f"[4/5] training on {len(index)} success-vs-failure pairs (of {len(pairs)})")
        policies, histories = {"bc": reference}, {}
        for name, kwargs in PREFERENCE_METHODS.items():
            callbacks = curve_loggers(rrd_dir, env_id, profile, name)
            result = train_preferences(reference, data, index, PreferenceConfig(epochs=scale.epochs, seed=seed, **kwargs),
                                       on_epoch=callbacks, progress=progress)
            for cb in callbacks:
                cb.close()
            policies[name], histories[name] = result.policy, result.history
            lap(f"train_{name}")
        rlhf_cfg = RLHFConfig(reward_epochs=scale.epochs, rwr_epochs=scale.epochs, seed=seed)
        all_strict = PairIndex.from_pairs(pairs, rollouts, data.obs.shape[1])
        reward_model, reward_history = train_reward_model(data, all_strict, rlhf_cfg, progress)
        policies["rlhf_rwr"], _ = rwr_finetune(reference, data, reward_model, rlhf_cfg, progress)
        lap("train_rlhf_rwr")
        say(f"      PPO on the learned reward: {scale.ppo_iterations} rounds of {scale.ppo_episodes} episodes")
        callbacks = curve_loggers(rrd_dir, env_id, profile, "rlhf_ppo")
        ppo_cfg = PPOConfig(iterations=scale.ppo_iterations, episodes_per_iteration=scale.ppo_episodes, seed=seed, max_episode_steps=steps)
        policies["rlhf_ppo"], histories["rlhf_ppo"] = ppo_finetune(reference, reward_model, env_id, ppo_cfg, workers, callbacks, progress)
        for cb in callbacks:
            cb.close()
        lap("train_rlhf_ppo")
        say(f"[5/5] evaluating {len(policies)} policies on {scale.eval_seeds} x {scale.eval_goals} goals")
        methods = {}
        for name, policy in policies.items():
            path = save_policy(policy, Path(policy_dir or tmp) / f"{name}.pt")
            ev = evaluate(env_id, PolicySpec("checkpoint", None, str(path)), n_seeds=scale.eval_seeds, n_goals=scale.eval_goals, workers=workers,
                          max_episode_steps=steps, progress=progress)
            entry = ev.as_dict()
            if name == "rlhf_ppo":
                h = histories[name]
                entry.update({key + "_per_iteration": [m[key] for m in h] for key in ("learned_return", "env_return", "rollout_success_rate", "approx_kl")})
            elif name in histories:
                h = histories[name]
                entry.update({key + "_per_epoch": [m[key] for m in h] for key in ("logp_chosen", "logp_rejected", "accuracy", "mean_abs_action_mean", "loss")})
            methods[name] = entry
            say(f"      {name:>13}: success {ev.success_rate:.1%} (95% CI {ev.ci95[0]:.1%}-{ev.ci95[1]:.1%})")
        lap("evaluation")
    return {
        "experiment": experiment, "env_id": env_id, "profile": profile, "seed": seed, "scale": asdict(scale),
        "selection": "final policy of each method; evaluation seeds 0.. are disjoint from the training data's 1000..",
        "reference": {"demo_success_rate": float(np.mean([d.succeeded for d in demos])), "bc_final_mse": bc_history[-1],
                      "rollout_success_rate": float(np.mean([r.succeeded for r in rollouts]))},
        "pairs": {"total": len(pairs), "success_vs_failure": len(decisive)},
        "reward_model": reward_history[-1] if reward_history else None,
        "methods": methods,
        "timings_s": timings,
        "total_s": float(sum(timings.values())),
    }
