"""MuJoCo scenes, rollouts and per-step series in Rerun.

Entity layout under a scene prefix ``P`` (e.g. ``bc`` or ``pair/preferred``)::

    P/bodies/<body>            Transform3D: the body's world pose, per step
    P/bodies/<body>/<geom>     static Transform3D (pose in the body frame) + its shape
    P/ee_path                  static LineStrips3D: the end-effector's whole path
    P/ee                       Points3D: the end-effector at each step
    <series path>              Scalars: actions, reward, success, log-probabilities, ...

Every body is a direct child of ``P/bodies``, so its transform is its world
pose and the geoms below it move with it. Per-step data go in with
``rr.send_columns`` on two timelines, ``step`` (environment steps) and
``sim_time`` (MuJoCo's clock), one column call per entity instead of one log
call per body per step. Shapes: boxes, spheres and ellipsoids, capsules
(Rerun's run from the origin along +Z, MuJoCo's are centred: shifted by half
the length), cylinders (both centred, axis Z), meshes with area-weighted
normals, planes as two-triangle quads.

This module knows MuJoCo arrays and Rerun; it knows nothing of training.
"""

from __future__ import annotations

import contextlib
import os
from pathlib import Path
from typing import Iterator, Mapping, Sequence

import numpy as np

from labcore.viz.mujoco_geometry import (VISIBLE_GROUPS, BodyTrajectory, VisualGeom, body_names, end_effector_body, quat_wxyz_to_xyzw,
                                         scene_parts)

GEOMETRY_COMPONENTS = ("Boxes3D:half_sizes", "Ellipsoids3D:half_sizes", "Capsules3D:lengths", "Cylinders3D:lengths", "Mesh3D:vertex_positions")
"""Columns that mark an entity as a geom's shape (used when reading a recording back)."""


def rerun_module():
    """The ``rerun`` module, imported when first needed (a clear error if rerun-sdk is missing)."""
    try:
        import rerun as rr
    except ImportError as err:  # pragma: no cover - rerun-sdk is pinned in environment.txt
        raise ImportError("rerun-sdk is not installed; install the lab's pinned stack with `pip install -r environment.txt`.") from err
    return rr


_PENDING: dict[int, tuple[Path, Path]] = {}
"""Recordings being written: id -> (temporary file, final path)."""

_LIVE: dict[int, tuple] = {}
"""Recordings that also stream to a live viewer: id -> (viewer, its sink for the recording)."""


def new_recording(path: str | os.PathLike | None, recording_name: str, application_id: str = "labcore", blueprint=None, live=None):
    """A ``RecordingStream``; with ``path``, written to a temporary file beside it that
    :func:`close_recording` renames to ``path`` (an interrupted run leaves no half-written ``.rrd``).

    With ``live`` (anything whose ``sink(recording, blueprint, application_id)`` gives a Rerun sink and whose ``pump()`` and ``release(sink)``
    pass on what it holds, such as :class:`labcore.viz.notebook.LiveViewer`, which sends it to the browser's viewer
    through the widget's channel), the same recording has that second sink. One recording, two sinks: what the
    viewer shows is what the file holds.
    """
    rr = rerun_module()
    recording = rr.RecordingStream(application_id, recording_id=recording_name)
    sinks = []
    if path is not None:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.partial")
        sinks.append(rr.FileSink(str(tmp)))
        _PENDING[id(recording)] = (tmp, path)
    if live is not None:
        stream = live.sink(recording, blueprint=blueprint, application_id=application_id)
        sinks.append(stream)
        _LIVE[id(recording)] = (live, stream)
    if sinks:
        rr.set_sinks(*sinks, default_blueprint=blueprint, recording=recording)
    return recording


def push_live(recording) -> None:
    """Send what was logged to ``recording`` so far on to its live viewer now (nothing without one).

    Called after each training epoch or simulation step, so that the viewer's
    curves and scene grow while the cell runs instead of in Rerun's batches.
    """
    if id(recording) in _LIVE:
        recording.flush()
        _LIVE[id(recording)][0].pump()


def close_recording(recording, keep: bool = True) -> None:
    """Flush, finalise (the file gets its footer) and move the file into place (``keep=False``: delete it)."""
    recording.flush()
    live = _LIVE.pop(id(recording), None)
    if live is not None:
        live[0].release(live[1])  # the viewer gets the last of it before the recording closes
    recording.disconnect()
    if id(recording) in _PENDING:
        tmp, path = _PENDING.pop(id(recording))
        if keep:
            os.replace(tmp, path)
        else:
            tmp.unlink(missing_ok=True)


@contextlib.contextmanager
def recording_file(path: str | os.PathLike, recording_name: str, blueprint=None, live=None, application_id: str = "labcore") -> Iterator:
    """``with recording_file("runs/x.rrd", "x") as rec: ...``: the file appears only if the block succeeds
    (``live``, ``application_id``: see :func:`new_recording`)."""
    recording = new_recording(path, recording_name, application_id, blueprint=blueprint, live=live)
    try:
        yield recording
    except BaseException:
        close_recording(recording, keep=False)
        raise
    close_recording(recording)


def _shape(geom: VisualGeom):
    rr = rerun_module()
    colour = np.round(np.clip(geom.rgba, 0, 1) * 255).astype(np.uint8)
    size = geom.size
    if geom.kind == "box":
        return rr.Boxes3D(half_sizes=[size], colors=[colour], fill_mode="solid")
    if geom.kind == "sphere":
        return rr.Ellipsoids3D(half_sizes=[[size[0]] * 3], colors=[colour], fill_mode="solid")
    if geom.kind == "ellipsoid":
        return rr.Ellipsoids3D(half_sizes=[size], colors=[colour], fill_mode="solid")
    if geom.kind == "capsule":  # MuJoCo: centred, half-length size[1]; Rerun: from the origin along +Z
        return rr.Capsules3D(lengths=[2 * size[1]], radii=[size[0]], translations=[[0, 0, -size[1]]], colors=[colour], fill_mode="solid")
    if geom.kind == "cylinder":
        return rr.Cylinders3D(lengths=[2 * size[1]], radii=[size[0]], centers=[[0, 0, 0]], colors=[colour], fill_mode="solid")
    if geom.kind == "plane":
        sx, sy = size[0], size[1]
        quad = np.array([[-sx, -sy, 0], [sx, -sy, 0], [sx, sy, 0], [-sx, sy, 0]], dtype=np.float32)
        return rr.Mesh3D(vertex_positions=quad, triangle_indices=[[0, 1, 2], [0, 2, 3]], vertex_normals=[[0, 0, 1]] * 4, albedo_factor=colour)
    if geom.kind == "mesh":
        return rr.Mesh3D(vertex_positions=geom.vertices, triangle_indices=geom.faces, vertex_normals=geom.normals, albedo_factor=colour)
    raise NotImplementedError(f"no Rerun shape for geom type {geom.kind!r}")


def log_model(recording, model, prefix: str, groups: tuple[int, ...] = VISIBLE_GROUPS) -> list[str]:
    """Log every visual geom and site of ``model`` (``groups`` shown) under ``prefix/bodies`` (static); returns the body names
    used. Log it after the episode's reset: sites such as Meta-World's goal move there."""
    rr = rerun_module()
    names = body_names(model)
    for geom in scene_parts(model, groups):
        path = f"{prefix}/bodies/{names[geom.body_id]}/{geom.name}"
        recording.log(path, rr.Transform3D(translation=geom.pos, quaternion=quat_wxyz_to_xyzw(geom.quat)), static=True)
        recording.log(path, _shape(geom), static=True)
    return names


def _indexes(steps: np.ndarray, times: np.ndarray | None):
    rr = rerun_module()
    indexes = [rr.TimeColumn("step", sequence=np.asarray(steps, dtype=np.int64))]
    if times is not None:
        indexes.append(rr.TimeColumn("sim_time", duration=np.asarray(times, dtype=np.float64)))
    return indexes


def log_trajectory(recording, model, prefix: str, trajectory: BodyTrajectory, trace_end_effector: bool = True) -> None:
    """Body world poses at every captured step, and the end-effector's path."""
    rr = rerun_module()
    if trajectory.xpos.shape[1] != model.nbody:
        raise ValueError(f"the trajectory has {trajectory.xpos.shape[1]} bodies, the model {model.nbody}: was it recorded on another model?")
    names = body_names(model)
    indexes = _indexes(trajectory.step, trajectory.time)
    quats = quat_wxyz_to_xyzw(trajectory.xquat)
    for body, name in enumerate(names):
        recording.send_columns(f"{prefix}/bodies/{name}", indexes=indexes,
                               columns=rr.Transform3D.columns(translation=trajectory.xpos[:, body], quaternion=quats[:, body]))
    if trace_end_effector:
        log_end_effector_path(recording, model, prefix, trajectory)
        path = trajectory.xpos[:, end_effector_body(model)]
        recording.send_columns(f"{prefix}/ee", indexes=indexes,
                               columns=rr.Points3D.columns(positions=path, radii=np.full(len(path), 0.012)).partition([1] * len(path)))


def log_pose(recording, model, prefix: str, step: int, time: float, xpos: np.ndarray, xquat: np.ndarray) -> None:
    """Body world poses of one captured state (``xpos: [nbody, 3]``, ``xquat: [nbody, 4]`` as MuJoCo's ``w, x, y, z``) and
    the end-effector's point, at ``step`` / ``time``: the scene of :func:`log_trajectory`, one step at a time, for streaming."""
    rr = rerun_module()
    if xpos.shape[0] != model.nbody:
        raise ValueError(f"the state has {xpos.shape[0]} bodies, the model {model.nbody}: was it captured on another model?")
    recording.set_time("step", sequence=int(step))
    recording.set_time("sim_time", duration=float(time))
    quats = quat_wxyz_to_xyzw(xquat)
    for body, name in enumerate(body_names(model)):
        recording.log(f"{prefix}/bodies/{name}", rr.Transform3D(translation=xpos[body], quaternion=quats[body]))
    recording.log(f"{prefix}/ee", rr.Points3D([xpos[end_effector_body(model)]], radii=[0.012]))


def log_end_effector_path(recording, model, prefix: str, trajectory: BodyTrajectory) -> None:
    """The end-effector's whole path as one static line."""
    rr = rerun_module()
    path = trajectory.xpos[:, end_effector_body(model)]
    recording.log(f"{prefix}/ee_path", rr.LineStrips3D([path], colors=[[255, 200, 0]], radii=[0.003]), static=True)


def log_series(recording, path: str, steps: Sequence[int], values: Sequence[float], times: Sequence[float] | None = None) -> None:
    """One scalar per step on the ``step`` (and ``sim_time``) timeline. Non-finite values (a Dirac's +inf) are left out."""
    rr = rerun_module()
    values = np.asarray(values, dtype=np.float64)
    steps = np.asarray(steps)
    if values.shape != steps.shape:
        raise ValueError(f"{path}: {values.shape[0] if values.ndim else 0} values for {len(steps)} steps.")
    keep = np.isfinite(values)
    recording.send_columns(path, indexes=_indexes(steps[keep], None if times is None else np.asarray(times)[keep]),
                           columns=rr.Scalars.columns(scalars=values[keep]))


def log_step_series(recording, prefix: str, steps: Sequence[int], series: Mapping[str, np.ndarray], times: Sequence[float] | None = None) -> None:
    """Several per-step series at once; ``[T, k]`` arrays become ``prefix/name/0 .. k-1``."""
    for name, values in series.items():
        values = np.asarray(values, dtype=np.float64)
        if values.ndim == 1:
            log_series(recording, f"{prefix}/{name}", steps, values, times)
        else:
            for j in range(values.shape[1]):
                log_series(recording, f"{prefix}/{name}/{j}", steps, values[:, j], times)


def log_clock(recording, path: str, steps: Sequence[int], times: Sequence[float], total: int) -> None:
    """A text at ``path`` that reads "step t of ``total``, s seconds" at every step: what a person judging a segment can
    see of time without any plot (the teacher panel shows no reward)."""
    rr = rerun_module()
    steps, times = np.asarray(steps, dtype=np.int64), np.asarray(times, dtype=np.float64)
    start = times[0] if len(times) else 0.0
    text = [f"step {int(t)} of {total}, {s - start:.2f} s" for t, s in zip(steps, times)]
    recording.send_columns(path, indexes=_indexes(steps, times), columns=rr.TextDocument.columns(text=text))


SERIES_PLOTS = {
    "actions": ["$origin/action/**", "$origin/abs_action_mean"],
    "reward and success": ["$origin/reward", "$origin/success"],
    "log-probabilities": ["$origin/log_prob/**", "$origin/log_prob_behaviour"],
}
"""One plot per kind of series (:func:`labcore.sim.replay.episode_series` names them): actions in [-1, 1] never share an
axis with rewards of 10 or log-probabilities of -50."""


def series_plots(prefix: str, name: str):
    """The time-series views of one rollout's series under ``prefix``: one per entry of :data:`SERIES_PLOTS`."""
    import rerun.blueprint as rrb

    return rrb.Vertical(*[rrb.TimeSeriesView(origin=prefix, contents=contents, name=f"{name}: {kind}")
                          for kind, contents in SERIES_PLOTS.items()])


def scene_view(scene: str, name: str, eye: tuple[np.ndarray, np.ndarray] | None = None):
    """A 3D view of ``scene``; ``eye = (look_target, eye_position)`` (:func:`labcore.viz.mujoco_geometry.workspace_view`)
    frames the robot instead of the whole floor."""
    import rerun.blueprint as rrb

    if eye is None:
        return rrb.Spatial3DView(origin=scene, name=name)
    target, position = eye
    controls = rrb.EyeControls3D(position=[float(x) for x in position], look_target=[float(x) for x in target], eye_up=[0.0, 0.0, 1.0])
    return rrb.Spatial3DView(origin=scene, name=name, eye_controls=controls)


def side_by_side_blueprint(scenes: Sequence[str], series: Sequence[str] = (), names: Sequence[str] | None = None,
                           eye: tuple[np.ndarray, np.ndarray] | None = None, clock: str | None = None):
    """3D views of ``scenes`` in a row (framed by ``eye`` when given), each rollout's plots (:func:`series_plots` of the
    ``series`` prefixes) below. ``clock``: the entity of a :func:`log_clock` text, shown in a strip above the scenes."""
    import rerun.blueprint as rrb

    names = list(names or scenes)
    views = rrb.Horizontal(*[scene_view(s, n, eye) for s, n in zip(scenes, names)])
    if clock is not None:
        views = rrb.Vertical(rrb.TextDocumentView(origin=clock, name="step and time"), views, row_shares=[1, 8])
    if not series:
        return rrb.Blueprint(views, collapse_panels=True)
    plots = rrb.Horizontal(*[series_plots(s, n) for s, n in zip(series, names)])
    return rrb.Blueprint(rrb.Vertical(views, plots, row_shares=[3, 2]), collapse_panels=True)


# Reading recordings back (tests and the replay notebook's checks).

def read_entities(path: str | os.PathLike) -> dict[str, set[str]]:
    """Every entity path in a recording with the component columns logged to it."""
    from rerun.chunk import RrdReader

    entities: dict[str, set[str]] = {}
    for chunk in RrdReader(str(path)).store().stream().to_chunks():
        entities.setdefault(chunk.entity_path, set()).update(chunk.to_record_batch().schema.names)
    return entities


def geometry_entities(path: str | os.PathLike, prefix: str) -> list[str]:
    """Entities under ``prefix/bodies`` that carry a shape."""
    root = "/" + prefix.strip("/") + "/bodies/"
    return sorted(e for e, cols in read_entities(path).items() if e.startswith(root) and cols & set(GEOMETRY_COMPONENTS))


def read_columns(path: str | os.PathLike, entity: str, timeline: str = "step") -> dict[str, list]:
    """``{timeline: [...], column: [...]}`` of one entity's time-varying rows, sorted by ``timeline``."""
    import pyarrow as pa
    from rerun.chunk import RrdReader

    entity = "/" + entity.strip("/")
    rows: dict[str, list] = {}
    for chunk in RrdReader(str(path)).store().stream().to_chunks():
        if chunk.entity_path != entity or timeline not in chunk.timeline_names:
            continue
        batch = chunk.to_record_batch()
        for name in batch.schema.names:
            column = batch.column(name)
            if pa.types.is_duration(column.type):  # nanoseconds -> seconds
                values = [None if v is None else v / 1e9 for v in column.cast(pa.int64()).to_pylist()]
            else:
                values = column.to_pylist()
            rows.setdefault(name, []).extend(values)
    if not rows:
        return {}
    order = np.argsort(rows[timeline], kind="stable")
    return {name: [values[i] for i in order] for name, values in rows.items()}
