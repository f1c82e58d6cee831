"""Recording rollouts, method comparisons and preference pairs for Rerun and Meshcat.

This module joins the simulators to the viewers: it runs or re-runs episodes
in this process (the viewers need ``MjData``), captures body poses, computes
the per-step series students look at, and hands them to
:mod:`labcore.viz.rerun_scene` / :mod:`labcore.viz.meshcat_scene`.

* :func:`record_rollouts` - ``python -m labcore record``: rollouts of a
  scripted expert or a checkpoint, one scene per episode, optional Meshcat page.
* :func:`record_comparison` - several policies on the same goal configuration,
  side by side (e.g. BC, DPO, DPOP).
* :func:`record_pair` - the two segments of a preference pair side by side,
  aligned by step, with per-step reward and log-probabilities under the current
  policy and the reference, and the label.

Stored episodes are replayed, not re-rolled: :func:`resimulate` resets the
environment exactly as the episode's job did and feeds back its executed
actions, then checks that every observation matches the stored one (MuJoCo is
deterministic), so a replay can never silently show a different episode.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator, Mapping, Sequence

import numpy as np

from labcore.core.atomic import write_text_atomic
from labcore.sim.envs import EnvSpec, make_env_from_spec, mujoco_handles, set_goal, visual_geom_groups
from labcore.sim.rollouts import Episode, EpisodeJob, PolicySpec, episode_seed, run_episode
from labcore.viz.mujoco_geometry import BodyTrajectory, PoseRecorder, safe_name, workspace_view

REPLAY_TOLERANCE = 1e-6
"""Largest observation difference accepted between a stored episode and its re-simulation."""


class ReplayMismatchError(RuntimeError):
    """A stored episode did not re-simulate to the same observations."""


@dataclass
class RecordedRollout:
    """An episode with the body poses of every step (``T + 1`` captures: reset, then each step)."""

    episode: Episode
    trajectory: BodyTrajectory


def rollout_with_poses(env, policy, job: EpisodeJob, on_pose=None) -> RecordedRollout:
    """Run ``job`` with ``policy`` in ``env`` and capture the body poses after the reset and each step.

    ``on_pose(step, time, xpos, xquat)``, if given, is called with each capture as it happens (live streaming).
    """
    _, data = mujoco_handles(env)
    recorder = PoseRecorder()

    def capture(t: int) -> None:
        recorder.capture(data, t)
        if on_pose is not None:
            on_pose(t, float(data.time), np.array(data.xpos), np.array(data.xquat))

    episode = run_episode(env, policy, job, on_step=capture)
    return RecordedRollout(episode, recorder.trajectory())


def streamed_rollout(recording, model, scene: str, series_prefix: str, env, policy, job: EpisodeJob,
                     log_probs_of=None, pace: float = 1.0) -> RecordedRollout:
    """A rollout whose scene goes to ``recording`` (and its live viewer) step by step as it is simulated; the per-step
    series follow when the episode ends. ``pace`` slows the loop to ``pace`` times simulated time (0: as fast as it runs),
    so that a student sees the motion at its own speed.

    ``log_probs_of(episode) -> {name: [T]}`` adds log-probability series. The file holds the same entities and timelines
    as :func:`log_rollout`'s, written row by row instead of column by column.
    """
    from labcore.viz import rerun_scene as rs

    started, first_time = None, None

    def on_pose(step: int, sim_time: float, xpos: np.ndarray, xquat: np.ndarray) -> None:
        nonlocal started, first_time
        if step == 0:  # after the episode's reset, which moves sites such as Meta-World's goal
            rs.log_model(recording, model, scene, visual_geom_groups(job.env.env_id))
        rs.log_pose(recording, model, scene, step, sim_time, xpos, xquat)
        if first_time is None:
            # the clock starts once the first state is shown: its push carries the whole model and takes longest, and
            # counting it would show the next states early
            first_time = sim_time
            rs.push_live(recording)
            started = time.monotonic()
            return
        lag = pace * (sim_time - first_time) - (time.monotonic() - started)
        if lag > 0:  # wait before showing the state, so that state t appears at its simulated time
            time.sleep(lag)
        rs.push_live(recording)

    rollout = rollout_with_poses(env, policy, job, on_pose)
    recording.reset_time()  # what is logged next (another scene's static geometry) belongs to no step
    rs.log_end_effector_path(recording, model, scene, rollout.trajectory)
    traj = rollout.trajectory
    rs.log_step_series(recording, series_prefix, traj.step[1:], episode_series(rollout.episode, log_probs_of(rollout.episode) if log_probs_of else None),
                       traj.time[1:])
    rs.push_live(recording)
    return rollout


def replay_states(episode: Episode, env, steps: int | None = None) -> Iterator[int]:
    """Reset ``env`` as the episode's job did and feed back its executed actions, yielding ``t`` once the
    simulator is in the state after step ``t`` (0 = after the reset), for ``t = 0..steps`` (default: all).

    Every observation is compared with the stored one; the first that differs by more than
    ``REPLAY_TOLERANCE`` raises :class:`ReplayMismatchError`.
    """
    spec = episode.job.env
    set_goal(env, spec)
    obs, _ = env.reset(seed=episode.job.seed)
    actions = episode.actions if steps is None else episode.actions[:steps]
    for t in range(len(actions) + 1):
        if t > 0:
            obs, *_ = env.step(actions[t - 1].astype(env.action_space.dtype))
        gap = float(np.max(np.abs(np.asarray(obs) - episode.observations[t])))
        if gap > REPLAY_TOLERANCE:
            raise ReplayMismatchError(f"re-simulating episode {episode.episode_id} of {spec.env_id} gave an observation {gap:.3g} away from the "
                                      f"stored one at step {t} (tolerance {REPLAY_TOLERANCE}); the dataset was made with another simulator version or goal.")
        yield t


def resimulate(episode: Episode, env=None) -> BodyTrajectory:
    """Body poses of a stored episode, by resetting as its job did and replaying its executed actions."""
    env = env if env is not None else make_env_from_spec(episode.job.env)
    _, data = mujoco_handles(env)
    recorder = PoseRecorder()
    for t in replay_states(episode, env):
        recorder.capture(data, t)
    return recorder.trajectory()


def log_prob_series(episode: Episode, policy, at: str = "sampled") -> np.ndarray:
    """Per-step ``log pi(a_t | s_t)`` of a Gaussian MLP policy on an episode, ``[T]``.

    ``at="sampled"``: at the behaviour policy's samples (what the trainers score);
    ``"executed"``: at the clipped actions the simulator received (for
    deterministic rollouts, whose samples are the policy's own mean).
    """
    import torch

    actions = episode.sampled_actions if at == "sampled" else episode.actions
    with torch.no_grad():
        obs = torch.as_tensor(episode.observations[:-1], dtype=torch.float32)
        return policy.log_prob(obs, torch.as_tensor(actions, dtype=torch.float32)).numpy().astype(np.float64)


def action_mean_series(episode: Episode, policy) -> np.ndarray:
    """A Gaussian MLP policy's action mean ``mu(s_t)`` at every state of an episode, ``[T, act_dim]``, unclipped.

    Evaluated on *another* policy's episode, it shows what the policy would command where that one went: DPO's
    mean on the reference's states (the states its preference data came from) is where it leaves the action box.
    """
    return _checked_policy(policy).action_distribution(episode.observations[:-1])[0]


def episode_series(episode: Episode, log_probs: Mapping[str, np.ndarray] | None = None) -> dict[str, np.ndarray]:
    """The per-step series of an episode: executed action, reward, success, behaviour log-prob, and any extra log-probs."""
    series = {"action": episode.actions, "reward": episode.rewards, "success": episode.success.astype(np.float64),
              "abs_action_mean": np.abs(episode.action_mean).mean(axis=1)}
    if np.all(np.isfinite(episode.log_prob)):  # a deterministic policy's density is a Dirac (+inf): nothing to plot
        series["log_prob_behaviour"] = episode.log_prob
    for name, values in (log_probs or {}).items():
        series[f"log_prob/{safe_name(name, 'policy')}"] = np.asarray(values)  # entity paths take no spaces or brackets
    return series


def log_rollout(recording, model, scene: str, series_prefix: str | None, rollout: RecordedRollout,
                log_probs: Mapping[str, np.ndarray] | None = None, window: tuple[int, int] | None = None) -> None:
    """Scene, poses and per-step series of one rollout (``series_prefix=None``: the scene only).

    ``window = (start, length)`` keeps only those steps and renumbers them from 0,
    so that two segments line up on the ``step`` timeline.
    """
    from labcore.viz import rerun_scene as rs

    episode, traj = rollout.episode, rollout.trajectory
    if window is not None and (window[0] < 0 or window[1] < 1 or window[0] + window[1] > len(episode)):
        raise ValueError(f"window {window} does not fit an episode of {len(episode)} steps.")
    rs.log_model(recording, model, scene, visual_geom_groups(episode.job.env.env_id))
    series = episode_series(episode, log_probs)
    # series value t belongs to the state after step t (capture t+1)
    if window is None:
        rs.log_trajectory(recording, model, scene, traj)
        if series_prefix is not None:
            rs.log_step_series(recording, series_prefix, traj.step[1:], series, traj.time[1:])
        return
    start, length = window
    keep = slice(start, start + length + 1)  # the state before the first step of the window, then one per step
    segment = BodyTrajectory(traj.step[keep] - start, traj.time[keep], traj.xpos[keep], traj.xquat[keep])
    rs.log_trajectory(recording, model, scene, segment)
    if series_prefix is not None:
        cut = {name: np.asarray(v)[start:start + length] for name, v in series.items()}
        rs.log_step_series(recording, series_prefix, np.arange(1, length + 1), cut, segment.time[1:])


def _workspace_eye(env, seed: int):
    """``(look_target, eye_position)`` framing the robot as the episode with ``seed`` starts (a reset reseeds fully,
    so the rollouts recorded afterwards are unchanged)."""
    env.reset(seed=seed)
    return workspace_view(mujoco_handles(env)[1].xpos[None])


def _checked_policy(policy):
    if isinstance(policy, (str, os.PathLike)):
        from labcore.sim.models import load_policy

        return load_policy(policy)
    return policy


def record_comparison(env_id: str, policies: Mapping[str, object], rrd_path: str | os.PathLike, goal: int = 0,
                      benchmark_seed: int = 0, max_episode_steps: int = 150, progress: bool = True) -> dict[str, RecordedRollout]:
    """Every policy (name -> checkpoint path or ``GaussianMLPPolicy``) on one goal configuration, deterministic, side by side.

    Scene ``k`` of the recording is ``safe_name(name)`` (``"RLHF + PPO"`` -> ``RLHF___PPO``), its series ``series/<that>``.
    """
    from labcore.viz import rerun_scene as rs

    if not policies:
        raise ValueError("record_comparison needs at least one policy.")
    spec = EnvSpec(env_id, goal=goal, benchmark_seed=benchmark_seed, max_episode_steps=max_episode_steps)
    env = make_env_from_spec(spec)
    model, _ = mujoco_handles(env)
    job = EpisodeJob(spec, seed=benchmark_seed * 50 + goal, deterministic=True)  # the evaluation protocol's episode
    names = list(policies)
    keys = {name: safe_name(name, f"policy{i}") for i, name in enumerate(names)}  # entity paths take no spaces
    blueprint = rs.side_by_side_blueprint([keys[n] for n in names], [f"series/{keys[n]}" for n in names], names=names,
                                          eye=_workspace_eye(env, job.seed))
    out = {}
    with rs.recording_file(rrd_path, f"compare-{env_id.split('/')[-1]}-goal{goal}", blueprint=blueprint) as recording:
        for name in names:
            policy = _checked_policy(policies[name])
            rollout = rollout_with_poses(env, policy, job)
            logp = {"own_at_executed": log_prob_series(rollout.episode, policy, at="executed")} if hasattr(policy, "log_prob") else {}
            log_rollout(recording, model, keys[name], f"series/{keys[name]}", rollout, logp)
            out[name] = rollout
            if progress:
                print(f"  {name:>14}: success {rollout.episode.succeeded}, return {rollout.episode.rewards.sum():7.1f}, "
                      f"mean |action mean| {np.abs(rollout.episode.action_mean).mean():.2f}", flush=True)
    return out


def record_pair(episode_w: Episode, episode_l: Episode, window_w: tuple[int, int], window_l: tuple[int, int],
                policies: Mapping[str, object], rrd_path: str | os.PathLike, label: float | None = 1.0,
                sides: tuple[str, str] = ("preferred", "rejected"), outcome: bool = True) -> dict[str, RecordedRollout]:
    """A preference pair's two segments side by side, aligned by step.

    ``policies`` (name -> policy or checkpoint), e.g. ``{"current": dpo, "reference": bc}``:
    each gives a ``log_prob/<name>`` series at the behaviour samples. ``label``
    is the probability that the first segment is preferred (1, 0.5 or 0), or
    ``None`` for a query not answered yet (the teacher panel names its sides ``("left", "right")``).

    ``outcome=False`` records what a person asked the query may see and nothing more: the two scenes (sites such as the
    goal included) and a ``pair/clock`` text with the step and the time; no reward, success, action or log-probability
    series, and no returns in the ``pair/label`` text (the teacher panel: an answer copied from a plot teaches nothing).
    """
    import rerun as rr

    from labcore.viz import rerun_scene as rs

    if episode_w.job.env.env_id != episode_l.job.env.env_id:
        raise ValueError("the two segments of a pair come from different environments.")
    env = make_env_from_spec(episode_w.job.env)
    model, _ = mujoco_handles(env)
    loaded = {name: _checked_policy(p) for name, p in policies.items()}
    if not outcome and (policies or label is not None):
        raise ValueError("a pair recorded without its outcome (outcome=False) is an unanswered query: pass label=None and no policies.")
    sides = {sides[0]: (episode_w, window_w), sides[1]: (episode_l, window_l)}
    series = [f"series/{s}" for s in sides] if outcome else []
    blueprint = rs.side_by_side_blueprint([f"pair/{s}" for s in sides], series, names=list(sides),
                                          eye=_workspace_eye(env, episode_w.job.seed), clock=None if outcome else "pair/clock")
    out = {}
    with rs.recording_file(rrd_path, "preference-pair", blueprint=blueprint) as recording:
        lines = ["an unanswered query" if label is None else f"label: P(first segment preferred) = {label:g}"]
        for side, (episode, window) in sides.items():
            rollout = RecordedRollout(episode, resimulate(episode, env))
            logp = {name: log_prob_series(episode, p) for name, p in loaded.items()}
            log_rollout(recording, model, f"pair/{side}", f"series/{side}" if outcome else None, rollout, logp, window)
            start, length = window
            lines.append(f"{side}: episode {episode.episode_id}, steps {start}..{start + length - 1}" + (
                f", return {episode.rewards[start:start + length].sum():.1f}, success in episode {episode.succeeded}" if outcome else ""))
            out[side] = rollout
        if not outcome:
            traj = next(iter(out.values())).trajectory
            length = window_w[1]
            rs.log_clock(recording, "pair/clock", np.arange(length + 1), traj.time[window_w[0]:window_w[0] + length + 1], length)
        recording.log("pair/label", rr.TextDocument("\n".join(lines)), static=True)
    return out


def record_rollouts(env_id: str, policy: PolicySpec, episodes: int, rrd_path: str | os.PathLike, html_path: str | os.PathLike | None = None,
                    seed: int = 0, deterministic: bool | None = None, max_episode_steps: int = 150, progress: bool = True,
                    live=None) -> list[RecordedRollout]:
    """Rollouts of ``policy`` on goals ``0..episodes-1`` of benchmark seed ``seed``: one scene per episode in ``rrd_path``,
    and with ``html_path`` one Meshcat page that animates them back to back.

    With ``live`` (:func:`labcore.viz.notebook.live_viewer`), each scene also streams
    to that viewer step by step, at the simulation's own speed, while it is saved.

    Deterministic by default for checkpoints without added noise (the evaluation
    protocol); scripted experts and noisy policies sample with the episode seed.
    """
    from labcore.core.progress import tqdm

    from labcore.viz import rerun_scene as rs

    if episodes < 1:
        raise ValueError(f"episodes must be at least 1; got {episodes}.")
    if deterministic is None:
        deterministic = policy.kind == "checkpoint" and policy.noise_std is None
    behaviour = policy.build(env_id)
    scenes = [f"episode_{i}" for i in range(episodes)]
    import rerun.blueprint as rrb

    env = make_env_from_spec(EnvSpec(env_id, goal=0, benchmark_seed=seed, max_episode_steps=max_episode_steps))
    model, _ = mujoco_handles(env)
    eye = _workspace_eye(env, episode_seed(seed, 0))
    blueprint = rrb.Blueprint(rrb.Tabs(*[rrb.Horizontal(rs.scene_view(s, s, eye), rs.series_plots(f"series/{s}", s), column_shares=[3, 2])
                                         for s in scenes]), collapse_panels=True)
    out = []

    def own_log_prob(episode: Episode) -> dict:
        return {"own_at_executed": log_prob_series(episode, behaviour, at="executed")} if hasattr(behaviour, "log_prob") else {}

    with rs.recording_file(rrd_path, f"record-{env_id.split('/')[-1]}", blueprint=blueprint, live=live,
                           application_id="labcore-rollouts") as recording:
        for i in tqdm(range(episodes), desc=f"recording {env_id}", disable=not progress):
            spec = EnvSpec(env_id, goal=i % 50, benchmark_seed=seed + i // 50, max_episode_steps=max_episode_steps)
            set_goal(env, spec)
            job = EpisodeJob(spec, seed=episode_seed(seed, i), deterministic=deterministic)
            if live is None:
                rollout = rollout_with_poses(env, behaviour, job)
                log_rollout(recording, model, scenes[i], f"series/{scenes[i]}", rollout, own_log_prob(rollout.episode))
            else:
                rollout = streamed_rollout(recording, model, scenes[i], f"series/{scenes[i]}", env, behaviour, job, own_log_prob)
            out.append(rollout)
    if html_path is not None:
        from labcore.viz.meshcat_scene import rollout_html

        write_text_atomic(html_path, rollout_html(model, concatenate([r.trajectory for r in out]), groups=visual_geom_groups(env_id)))
    return out


def concatenate(trajectories: Sequence[BodyTrajectory]) -> BodyTrajectory:
    """Trajectories back to back, steps and times continued."""
    steps, times, offset_step, offset_time = [], [], 0, 0.0
    for traj in trajectories:
        steps.append(traj.step - traj.step[0] + offset_step)
        times.append(traj.time - traj.time[0] + offset_time)
        offset_step, offset_time = int(steps[-1][-1]) + 1, float(times[-1][-1]) + (float(np.diff(traj.time).mean()) if len(traj) > 1 else 0.05)
    return BodyTrajectory(np.concatenate(steps), np.concatenate(times),
                          np.concatenate([t.xpos for t in trajectories]), np.concatenate([t.xquat for t in trajectories]))


def logging_overhead(env_id: str = "metaworld/bin-picking-v3", steps: int = 150, repeats: int = 5, seed: int = 0, out_dir: str | os.PathLike | None = None) -> dict:
    """Seconds for one scripted episode without logging, with pose capture, and with capture + Rerun file logging (medians)."""
    import tempfile

    from labcore.sim.policies import scripted_policy
    from labcore.viz import rerun_scene as rs

    spec = EnvSpec(env_id, goal=0, benchmark_seed=0, max_episode_steps=steps)
    env = make_env_from_spec(spec)
    model, _ = mujoco_handles(env)
    policy = scripted_policy(env_id, 0.1)
    job = EpisodeJob(spec, seed=seed)
    timings: dict[str, list[float]] = {"plain": [], "capture": [], "capture_and_rerun": []}
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(out_dir or tmp)
        run_episode(env, policy, job)  # warm caches once, uncounted
        for r in range(repeats):
            t0 = time.perf_counter()
            run_episode(env, policy, job)
            t1 = time.perf_counter()
            rollout_with_poses(env, policy, job)
            t2 = time.perf_counter()
            with rs.recording_file(folder / f"overhead_{r}.rrd", f"overhead-{r}") as recording:
                rollout = rollout_with_poses(env, policy, job)
                log_rollout(recording, model, "scene", "series", rollout)
            t3 = time.perf_counter()
            timings["plain"].append(t1 - t0)
            timings["capture"].append(t2 - t1)
            timings["capture_and_rerun"].append(t3 - t2)
    medians = {k: float(np.median(v)) for k, v in timings.items()}
    return {"env_id": env_id, "steps": steps, "repeats": repeats, "times_s": timings, "median_s": medians,
            "ratio_capture": medians["capture"] / medians["plain"], "ratio_capture_and_rerun": medians["capture_and_rerun"] / medians["plain"]}


#: Free cameras for still frames, per simulator: (lookat, distance, azimuth, elevation), or a named model camera.
STILL_CAMERAS: dict[str, tuple | str] = {
    "metaworld": ((0.0, 0.7, 0.1), 1.15, 140.0, -28.0),
    "dmc": "fixed",
    "robosuite": ((-0.15, 0.0, 0.95), 1.25, 150.0, -20.0),
}


def still_frames(episode: Episode, steps: Sequence[int], width: int = 400, height: int = 300, camera: tuple | str | None = None) -> list[np.ndarray]:
    """Offscreen RGB images ``[height, width, 3]`` of a stored episode at the given steps (0 = after reset).

    Re-simulates the episode (checked by :func:`replay_states`) and renders with
    MuJoCo's offscreen renderer (``MUJOCO_GL=egl`` headless); shadows and
    multisampling are switched off, which on a CPU renderer makes a frame about
    30 times cheaper.
    """
    import mujoco

    wanted = sorted(set(int(s) for s in steps))
    if not wanted or wanted[0] < 0 or wanted[-1] > len(episode):
        raise ValueError(f"steps must lie in 0..{len(episode)}; got {list(steps)}.")
    env = make_env_from_spec(episode.job.env)
    model, data = mujoco_handles(env)
    model.vis.quality.shadowsize = 0
    model.vis.quality.offsamples = 0
    camera = camera if camera is not None else STILL_CAMERAS[episode.job.env.env_id.split("/")[0]]
    if isinstance(camera, str):
        view = camera
    else:
        view = mujoco.MjvCamera()
        view.lookat[:], view.distance, view.azimuth, view.elevation = camera
    frames: dict[int, np.ndarray] = {}
    option = mujoco.MjvOption()
    groups = visual_geom_groups(episode.job.env.env_id)
    option.geomgroup[:] = [1 if g in groups else 0 for g in range(len(option.geomgroup))]
    with mujoco.Renderer(model, height, width) as renderer:
        for t in replay_states(episode, env, steps=wanted[-1]):
            if t in wanted:
                renderer.update_scene(data, camera=view, scene_option=option)
                frames[t] = renderer.render().copy()
    return [frames[t] for t in wanted]


def first_successful_goal(env_id: str, policy, goals: Sequence[int] = range(10), benchmark_seed: int = 0, max_episode_steps: int = 150) -> int | None:
    """The first goal configuration on which ``policy`` (deterministic) succeeds, or ``None``."""
    policy = _checked_policy(policy)
    env = None
    for goal in goals:
        spec = EnvSpec(env_id, goal=goal, benchmark_seed=benchmark_seed, max_episode_steps=max_episode_steps)
        if env is None:
            env = make_env_from_spec(spec)
        set_goal(env, spec)
        if run_episode(env, policy, EpisodeJob(spec, seed=benchmark_seed * 50 + goal, deterministic=True)).succeeded:
            return int(goal)
    return None
