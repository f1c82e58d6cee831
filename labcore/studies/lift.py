"""Robosuite Lift, the second robot (notebook 05): the Meta-World pipelines at Lift's scales.

    python -m labcore reproduce robosuite-dpo --profile lab --out FILE.json

The course report's Lift experiment started from a BC policy with 0% success,
so it could not show a collapse. Here the reference is competent: BC from
demonstrations of the scripted controller (:class:`labcore.sim.policies.LiftScripted`,
noise 0.1), then exactly the Meta-World pipeline of :mod:`labcore.studies.dpo_pipeline`
(pairs by the course report's rule from the reference's rollouts; DPO, DPOP in both placements,
RLHF with RWR and with PPO on the learned reward). Notebook 04's study on Lift, with regret labels
from exact state restores, labelled behaviour policies and the label-carrying KL, is :data:`LABEL_STUDY_SCALES`
(``python -m labcore sweep ppl-lift``). No code is forked: this module only sets sizes.

The earlier return-label study was retired in issue 36; ``assets/results/README.md`` says which commit made its numbers
(``policy_label_study`` in ``assets/results/robosuite-dpo_paper.json``).

Episodes last 100 control steps (5 s at 20 Hz; the noise-free controller lifts
the cube within about 40). Lift has one task, so evaluation "goals" are just
seeds: episode ``s * 50 + g`` of the protocol places the cube and the arm's
initial joint noise.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from labcore.core.paths import RESULTS_DIR
from labcore.core.profiles import PROFILES
from labcore.sim.policies import LIFT_TASK, scripted_policy
from labcore.sim.rollouts import PolicySpec, evaluate
from labcore.studies import policy_label as label_study
from labcore.studies.dpo_pipeline import ReproduceScale, reproduce_dpo

LIFT_ID = "robosuite/Lift"
LIFT_STEPS = 100
"""Control steps per episode (5 s at 20 Hz)."""

LIFT_SEGMENT = 32
"""Steps per segment of the Lift study: the noise-free controller lifts the cube within about 40 of the 100 steps, so
Meta-World's 64 would leave three segment starts per episode, most of each segment after the lift or before the reach."""
LIFT_STRIDE = 8
"""Grid of the Lift study's segment starts (0, 8, ..., 64)."""

LIFT_LOG_STD = -1.6
"""The BC policy's fixed log std on Lift (std 0.20), which sets how often the reference's stochastic rollouts fail, and so
how many success-versus-failure pairs DPO gets. With the paper-scale clone of controller v2, 100 rollouts succeed 100%
of the time at log std -2 (std 0.14; the paper profile then had 133 such pairs of 4,000, and no method left the
ceiling), 84% at -1.6, 74% at -1.4 and 42% at -1.2. Meta-World's -1 (std 0.37) would leave almost no successes."""


DPO_SCALES = {
    "smoke": ReproduceScale(demos=30, bc_epochs=100, rollouts=20, pairs_per_rollout=5, epochs=2, eval_seeds=1, eval_goals=4,
                            ppo_iterations=2, ppo_episodes=4, max_episode_steps=LIFT_STEPS, bc_log_std=LIFT_LOG_STD,
                            precision="float32"),
    "lab": ReproduceScale(demos=200, bc_epochs=150, rollouts=200, pairs_per_rollout=10, epochs=20, eval_seeds=1, eval_goals=50,
                          ppo_iterations=8, ppo_episodes=16, max_episode_steps=LIFT_STEPS, bc_log_std=LIFT_LOG_STD,
                          precision="float32"),
    "paper": ReproduceScale(demos=400, bc_epochs=150, rollouts=400, pairs_per_rollout=10, epochs=20, eval_seeds=4, eval_goals=50,
                            ppo_iterations=30, ppo_episodes=32, max_episode_steps=LIFT_STEPS, bc_log_std=LIFT_LOG_STD,
                            precision="float32"),
}
"""DPO pipeline sizes, trained in float32, as the committed Lift results were (on Lift the simulator, not training, takes
the time). Robosuite steps about 20 times slower than Meta-World, so the paper profile has 400
demonstrations and rollouts (Meta-World: 2,500 and 1,000) and PPO 30 rounds of 32 episodes (the course report's 60 x 64
would take about 40 minutes alone); evaluation is 200 episodes per method. BC trains for 150 epochs, not
Meta-World's 60: on Lift's 10-20 thousand steps, 60 epochs left BC at 10% success and 150 reached 98%
(200 demonstrations, 50 evaluation episodes; measured while choosing these sizes).

With the first scripted controller (aiming at the cube's centre, holding still to grasp) the paper profile's BC
reached only 37% (200 episodes) although 200 demonstrations gave 98%: see :class:`labcore.sim.policies.LiftScripted`
for why, and ``python -m labcore.benchmarks.lift_reference`` for the measurements. With the controller aiming below
the centre, BC from 400 demonstrations succeeds in all 200 episodes (the committed paper-profile result)."""

LABEL_STUDY_SCALES = {
    "smoke": label_study.StudyScale(tasks=(LIFT_TASK,), episodes=4, segments_per_episode=2, bc_epochs=2, steps=6, eval_every=6, curve_goals=1,
                                    eval_seeds=1, eval_goals=2, seeds=1, methods=("bc", "cpl", "ppl", "ppl_deterministic"), contrast_tasks=(),
                                    segment_length=LIFT_SEGMENT, stride=LIFT_STRIDE, max_episode_steps=LIFT_STEPS),
    "lab": label_study.StudyScale(tasks=(LIFT_TASK,), episodes=100, segments_per_episode=6, bc_epochs=30, steps=500, eval_every=250,
                                  curve_goals=10, eval_seeds=1, seeds=1, methods=("bc", "cpl", "ppl", "ppl_offset_only", "ppl_deterministic"),
                                  contrast_tasks=(), segment_length=LIFT_SEGMENT, stride=LIFT_STRIDE, max_episode_steps=LIFT_STEPS),
    "paper": label_study.StudyScale(tasks=(LIFT_TASK,), episodes=200, segments_per_episode=6, bc_epochs=30, steps=2000, eval_every=500,
                                    curve_goals=25, eval_seeds=2, seeds=5, contrast_tasks=(), segment_length=LIFT_SEGMENT, stride=LIFT_STRIDE,
                                    max_episode_steps=LIFT_STEPS),
}
"""Notebook 04's study (:mod:`labcore.studies.policy_label`: regret labels from the scripted controller's value by exact
state restore, the bounded behaviour policies of ``BEHAVIOUR_FAMILIES["Lift"]``, the same trainer, methods and
ablations) at Lift's sizes: segments of ``LIFT_SEGMENT`` steps on a ``LIFT_STRIDE``-step grid of the 100-step episodes,
five training seeds in the paper profile, 200 episodes per dataset (with Meta-World's 400, BC on the heterogeneous
data averaged 85% over three training seeds, at the ceiling: ``policy_label_study.BEHAVIOUR_FAMILIES`` gives the rows). Its cells are ``ppl-lift`` in the sweep runner, under
:data:`LABEL_CELL_DIR`."""
LABEL_CELL_DIR = RESULTS_DIR / "ppl_lift"
"""Where the Lift study's cell files live (``<profile>/`` below it), beside notebook 04's ``ppl_study``."""


def reproduce_robosuite_dpo(profile: str, seed: int = 0, workers: int | None = None, progress: bool = True,
                            rrd_dir: str | Path | None = None, policy_dir: str | Path | None = None) -> dict:
    """The DPO pipeline on Lift and the scripted controller on the same evaluation episodes (``scripted_controller``: the
    ceiling BC is measured against); one result record."""
    if profile not in PROFILES:
        raise ValueError(f"profile must be one of {PROFILES}; got {profile!r}.")
    scale = DPO_SCALES[profile]
    result = reproduce_dpo(LIFT_ID, profile, scale, "robosuite-dpo", seed, workers, progress, rrd_dir, policy_dir)
    clock = time.perf_counter()
    if progress:
        print(f"[check] the scripted controller (noise 0) on the same {scale.eval_seeds} x {scale.eval_goals} evaluation episodes", flush=True)
    scripted = evaluate(LIFT_ID, PolicySpec("scripted", 0.0), n_seeds=scale.eval_seeds, n_goals=scale.eval_goals, workers=workers,
                        max_episode_steps=scale.max_episode_steps, progress=progress)
    result["scripted_controller"] = {"policy_id": scripted_policy(LIFT_ID, 0.0).policy_id, **scripted.as_dict()}
    result["timings_s"]["scripted_evaluation"] = time.perf_counter() - clock
    result["total_s"] = float(sum(result["timings_s"].values()))
    return result


LIFT_TABLE_HEIGHT = 0.8
"""Height of Lift's table top in metres; robosuite counts the task solved while the cube is 4 cm above it."""


def first_lift_step(cube_height: np.ndarray, table_height: float = LIFT_TABLE_HEIGHT, clearance: float = 0.04) -> int:
    """First step with ``cube_height[t] > table_height + clearance`` (``cube_height: [T]``), or ``-1`` if none."""
    cube_height = np.asarray(cube_height, dtype=np.float64)
    if cube_height.ndim != 1 or np.isnan(cube_height).any():
        raise ValueError(f"cube_height must be a 1-D array without NaNs; got shape {cube_height.shape}.")
    above = np.flatnonzero(cube_height > table_height + clearance)
    return int(above[0]) if len(above) else -1
