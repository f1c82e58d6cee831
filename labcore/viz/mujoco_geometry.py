"""What MuJoCo draws, as plain arrays: the visual geoms and sites of a model and the body poses of a rollout.

Both viewers of the lab (:mod:`labcore.viz.rerun_scene`, :mod:`labcore.viz.meshcat_scene`)
start from these arrays, so they show the same scene.

Which geoms are visual, and in which colour, follows MuJoCo's own renderer
(``mjv_updateScene`` with default options), which the tests use as the
independent reference:

* a geom is drawn when its group is one of 0, 1, 2 (the groups the default
  ``mjvOption`` shows) and its colour is not fully transparent;
* its colour is the geom's ``rgba`` when that differs from MuJoCo's default
  (0.5, 0.5, 0.5, 1), else its material's ``rgba``, else the default. (A
  geom's explicit rgba beats its material's: looking at ``mat_rgba`` alone
  gets such geoms wrong.) Textures are not carried over; a textured floor
  shows its material colour.

Sites (markers such as Meta-World's goal) follow the same rules with MuJoCo's
site groups, which the default ``mjvOption`` shows for the same groups 0, 1, 2.

A geom's pose is stored relative to its body (``geom_pos``, ``geom_quat``), so
a rollout only needs the bodies' world poses per step (``xpos``, ``xquat``).
Quaternions stay in MuJoCo's ``w, x, y, z`` order here; each viewer converts.

Why not the ``rerun-loader-mjcf`` package (1.0.1)? We evaluated it on the lab's
models (see the closing note of the visualisation issue): it decides what is
visual by collision flags (``contype == conaffinity == 0``) rather than by the
groups the renderer shows, so it draws hidden geoms (36 entities for
bin-picking's 28 drawn geoms); it skips planes without a texture (the four
walls of dm_control's point_mass arena disappear); it takes the material's
colour even where the geom's own rgba overrides it; it writes one timeline per
recorder; and it knows nothing of Meshcat. This module is the part it would
have replaced.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np

DEFAULT_RGBA = np.array([0.5, 0.5, 0.5, 1.0], dtype=np.float32)
"""MuJoCo's default geom and site rgba: one left at it takes its material's colour."""
VISIBLE_GROUPS = (0, 1, 2)
"""Geom groups the default ``mjvOption`` draws (``geomgroup = 1 1 1 0 0 0``)."""

#: Geom types the lab's models use, by MuJoCo's ``mjtGeom`` name.
SUPPORTED_TYPES = ("plane", "sphere", "capsule", "ellipsoid", "cylinder", "box", "mesh")

#: The body whose path is drawn as the end-effector trace, per simulator.
END_EFFECTOR_BODIES = ("hand", "gripper0_right_eef", "gripper0_eef", "right_hand", "pointmass", "fingertip")


@dataclass
class VisualGeom:
    """One drawn geom, in its body's frame."""

    geom_id: int
    name: str
    """Unique, path-safe name (MuJoCo's name, or ``geom<id>`` when it has none)."""
    body_id: int
    kind: str
    """One of ``SUPPORTED_TYPES``."""
    size: np.ndarray
    """MuJoCo's ``geom_size`` (meaning depends on the type: half-sizes, radius and half-length, ...), ``[3]``."""
    rgba: np.ndarray
    """Colour as MuJoCo draws it, floats in [0, 1], ``[4]``."""
    pos: np.ndarray
    """Position in the body frame, ``[3]``."""
    quat: np.ndarray
    """Orientation in the body frame, ``w, x, y, z``, ``[4]``."""
    vertices: np.ndarray | None = None
    """Meshes: vertex positions in the geom frame, ``[V, 3]``."""
    faces: np.ndarray | None = None
    """Meshes: triangles as vertex indices, ``[F, 3]``."""
    normals: np.ndarray | None = None
    """Meshes: per-vertex normals (area-weighted face normals), ``[V, 3]``."""


@dataclass
class BodyTrajectory:
    """World poses of every body over a rollout (``K`` captured states)."""

    step: np.ndarray
    """Environment step of each capture (0 = after reset), ``[K]``."""
    time: np.ndarray
    """Simulation time ``MjData.time`` in seconds, ``[K]``."""
    xpos: np.ndarray
    """``MjData.xpos``, ``[K, nbody, 3]``."""
    xquat: np.ndarray
    """``MjData.xquat`` (``w, x, y, z``), ``[K, nbody, 4]``."""

    def __len__(self) -> int:
        return len(self.step)

    def __post_init__(self) -> None:
        k = len(self.step)
        if self.time.shape != (k,) or self.xpos.shape[::2] != (k, 3) or self.xquat.shape[::2] != (k, 4) or self.xpos.shape[1] != self.xquat.shape[1]:
            raise ValueError(f"inconsistent trajectory shapes: step {self.step.shape}, time {self.time.shape}, xpos {self.xpos.shape}, xquat {self.xquat.shape}.")


class PoseRecorder:
    """Collects body poses from ``MjData`` during a rollout; :meth:`trajectory` stacks them."""

    def __init__(self) -> None:
        self._rows: list[tuple[int, float, np.ndarray, np.ndarray]] = []

    def capture(self, data, step: int) -> None:
        """Store the current state of ``data`` (a ``mujoco.MjData``) as environment step ``step``."""
        self._rows.append((int(step), float(data.time), np.array(data.xpos), np.array(data.xquat)))

    def trajectory(self) -> BodyTrajectory:
        if not self._rows:
            raise ValueError("no state was captured.")
        steps, times, pos, quat = zip(*self._rows)
        return BodyTrajectory(np.array(steps), np.array(times), np.stack(pos), np.stack(quat))


def safe_name(name: str, fallback: str) -> str:
    """A name usable as one part of an entity path or a Meshcat path."""
    cleaned = re.sub(r"[^A-Za-z0-9_.-]", "_", name or "")
    return cleaned or fallback


def body_names(model) -> list[str]:
    """Path-safe, unique names of every body (``body<id>`` for unnamed ones)."""
    import mujoco

    names, seen = [], set()
    for i in range(model.nbody):
        name = safe_name(mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, i) or "", f"body{i}")
        if name in seen:
            name = f"{name}_{i}"
        seen.add(name)
        names.append(name)
    return names


def _renderer_colour(model, rgba, material: int) -> np.ndarray:
    """An explicit ``rgba`` unless it is MuJoCo's default and a ``material`` is set, then the material's."""
    rgba = np.asarray(rgba, dtype=np.float32)
    if material >= 0 and np.allclose(rgba, DEFAULT_RGBA):
        return np.asarray(model.mat_rgba[material], dtype=np.float32).copy()
    return rgba.copy()


def geom_colour(model, geom_id: int) -> np.ndarray:
    """The colour MuJoCo's renderer gives geom ``geom_id``: explicit rgba, else the material's, ``[4]``."""
    return _renderer_colour(model, model.geom_rgba[geom_id], int(model.geom_matid[geom_id]))


def is_visual(model, geom_id: int, groups: tuple[int, ...] = VISIBLE_GROUPS) -> bool:
    """Whether the renderer, showing geom ``groups``, draws geom ``geom_id`` (visible group, not fully transparent)."""
    return int(model.geom_group[geom_id]) in groups and float(geom_colour(model, geom_id)[3]) > 0.0


def mesh_arrays(model, mesh_id: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Vertices ``[V, 3]``, faces ``[F, 3]`` and area-weighted vertex normals ``[V, 3]`` of mesh ``mesh_id``."""
    v0, nv = int(model.mesh_vertadr[mesh_id]), int(model.mesh_vertnum[mesh_id])
    f0, nf = int(model.mesh_faceadr[mesh_id]), int(model.mesh_facenum[mesh_id])
    vertices = np.array(model.mesh_vert[v0:v0 + nv], dtype=np.float32)
    faces = np.array(model.mesh_face[f0:f0 + nf], dtype=np.int32)
    v = vertices.astype(np.float64)
    a, b, c = (v[faces[:, k]] for k in range(3))
    face_normals = np.cross(b - a, c - a)  # length = twice the area: larger faces weigh more
    normals = np.zeros_like(v)
    for k in range(3):
        np.add.at(normals, faces[:, k], face_normals)
    length = np.linalg.norm(normals, axis=1, keepdims=True)
    # a vertex in no face, or whose faces cancel out, gets an arbitrary unit normal
    normals = np.where(length > 1e-30, normals / np.maximum(length, 1e-30), [0.0, 0.0, 1.0])
    return vertices, faces, normals.astype(np.float32)


def visual_geoms(model, groups: tuple[int, ...] = VISIBLE_GROUPS) -> list[VisualGeom]:
    """Every geom the renderer draws when it shows geom ``groups``, with its shape, colour and pose in its body's frame.

    The default groups are those of MuJoCo's default ``mjvOption``; a simulator
    whose own viewer hides some (Robosuite hides its collision geoms, group 0)
    passes its own (``labcore.sim.envs.visual_geom_groups``).
    """
    import mujoco

    out, seen = [], set()
    for i in range(model.ngeom):
        if not is_visual(model, i, groups):
            continue
        kind = mujoco.mjtGeom(int(model.geom_type[i])).name.removeprefix("mjGEOM_").lower()
        if kind not in SUPPORTED_TYPES:
            raise NotImplementedError(f"geom {i} has type {kind!r}; the lab's viewers draw {', '.join(SUPPORTED_TYPES)}.")
        name = safe_name(mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, i) or "", f"geom{i}")
        if name in seen:
            name = f"{name}_{i}"
        seen.add(name)
        geom = VisualGeom(i, name, int(model.geom_bodyid[i]), kind, np.array(model.geom_size[i], dtype=np.float64),
                          geom_colour(model, i), np.array(model.geom_pos[i]), np.array(model.geom_quat[i]))
        if kind == "mesh":
            geom.vertices, geom.faces, geom.normals = mesh_arrays(model, int(model.geom_dataid[i]))
        elif kind == "plane":
            extent = max(float(model.stat.extent), 1.0)  # MuJoCo draws a zero-size plane as infinite
            geom.size = np.array([s if s > 0 else extent for s in geom.size[:2]] + [0.0])
        out.append(geom)
    return out


SITE_TYPES = ("sphere", "capsule", "ellipsoid", "cylinder", "box")
"""Site types MuJoCo draws (a site is one of these primitives)."""


def site_colour(model, site_id: int) -> np.ndarray:
    """The colour MuJoCo's renderer gives site ``site_id``: explicit rgba, else the material's, ``[4]``."""
    return _renderer_colour(model, model.site_rgba[site_id], int(model.site_matid[site_id]))


def visual_sites(model, groups: tuple[int, ...] = VISIBLE_GROUPS) -> list[VisualGeom]:
    """Every site the renderer draws when it shows site ``groups`` (visible group, alpha above 0), as :class:`VisualGeom` s
    named ``site_<name>``.

    Sites are where many tasks keep what a person must see to judge the
    behaviour: Meta-World's ``goal`` (reach's target, moved at every reset
    through ``model.site_pos``) is a site, not a geom, so a scene of geoms alone
    hides the target. The pose is read from the model as it stands, so log a
    scene after the episode's reset.
    """
    import mujoco

    out, seen = [], set()
    for i in range(model.nsite):
        if int(model.site_group[i]) not in groups or float(site_colour(model, i)[3]) <= 0.0:
            continue
        kind = mujoco.mjtGeom(int(model.site_type[i])).name.removeprefix("mjGEOM_").lower()
        if kind not in SITE_TYPES:
            raise NotImplementedError(f"site {i} has type {kind!r}; the lab's viewers draw sites of types {', '.join(SITE_TYPES)}.")
        name = "site_" + safe_name(mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_SITE, i) or "", str(i))
        if name in seen:
            name = f"{name}_{i}"
        seen.add(name)
        out.append(VisualGeom(i, name, int(model.site_bodyid[i]), kind, np.array(model.site_size[i], dtype=np.float64),
                              site_colour(model, i), np.array(model.site_pos[i]), np.array(model.site_quat[i])))
    return out


def scene_parts(model, groups: tuple[int, ...] = VISIBLE_GROUPS) -> list[VisualGeom]:
    """What the viewers draw: :func:`visual_geoms` then :func:`visual_sites`, both with ``groups`` shown."""
    return visual_geoms(model, groups) + visual_sites(model, groups)


def end_effector_body(model) -> int:
    """Body id whose path is traced: the first of ``END_EFFECTOR_BODIES`` the model has, else the last body."""
    import mujoco

    for name in END_EFFECTOR_BODIES:
        body = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, name)
        if body >= 0:
            return int(body)
    return model.nbody - 1


def quat_wxyz_to_xyzw(quat: np.ndarray) -> np.ndarray:
    """MuJoCo's ``w, x, y, z`` to Rerun's ``x, y, z, w``: ``[..., 4]`` -> ``[..., 4]``."""
    quat = np.asarray(quat)
    return np.concatenate([quat[..., 1:], quat[..., :1]], axis=-1)


def quat_to_matrix(quat_wxyz: np.ndarray) -> np.ndarray:
    """Rotation matrices of unit quaternions ``w, x, y, z``: ``[..., 4]`` -> ``[..., 3, 3]``."""
    from scipy.spatial.transform import Rotation

    q = np.asarray(quat_wxyz, dtype=np.float64)
    return Rotation.from_quat(quat_wxyz_to_xyzw(q).reshape(-1, 4)).as_matrix().reshape(q.shape[:-1] + (3, 3))


CAMERA_DIRECTION = np.array([1.0, 0.6, 0.75])
"""World direction from the workspace centre to the camera: to the side of the arm, a little ahead of it and above
(Meta-World's arms reach along +y, Robosuite's Panda along +x; both read well from here)."""


def workspace_view(xpos: np.ndarray, direction: np.ndarray = CAMERA_DIRECTION, margin: float = 2.2) -> tuple[np.ndarray, np.ndarray]:
    """``(look_target, eye_position)`` framing the bodies' working volume, for any viewer.

    ``xpos: [K, nbody, 3]`` (a rollout's body positions, or ``[1, nbody, 3]`` for one
    state); body 0 (the world) is left out. The target is the centre of the 5th to
    95th percentile box of the positions; the eye sits along ``direction`` at
    ``margin`` times the box's largest side (at least 0.3 m), so the robot fills the
    view instead of the few pixels a viewer's default camera over the whole floor gives.
    """
    points = np.asarray(xpos, dtype=np.float64)[:, 1:].reshape(-1, 3)
    lo, hi = np.percentile(points, [5, 95], axis=0)
    centre, extent = (lo + hi) / 2, float(np.max(hi - lo))
    return centre, centre + np.asarray(direction, float) / np.linalg.norm(direction) * margin * max(extent, 0.3)
