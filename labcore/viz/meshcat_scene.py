"""The same MuJoCo scenes in Meshcat: an animated rollout and a self-contained offline HTML page.

    with meshcat_visualizer() as vis:
        add_model(vis, model)
        animate(vis, model, trajectory, fps=20)
        html = vis.static_html()          # one page, scripts and scene inlined

Scene tree: ``scene/bodies/<body>`` carries the body's world pose (one
animation track per body), ``scene/bodies/<body>/<geom>`` the geom's pose in
its body and its shape. Meshcat's shapes differ from MuJoCo's in two ways that
matter: its cylinders run along **Y** (MuJoCo's along Z), so they are turned by
90 degrees about X; it has **no capsule**, so a capsule is a cylinder with a
sphere at each end. Planes are thin boxes.

:func:`meshcat_visualizer` starts Meshcat's server in a process of its own,
listening on the loopback address only (:mod:`labcore.viz.meshcat_loopback`:
meshcat 0.3.2 would serve its page on every interface), and stops it on exit,
because ``vis.close()`` does not in meshcat 0.3.2. The scene and the animation both go into
``vis.static_html()``, which embeds the viewer's JavaScript: the page needs
no network.
"""

from __future__ import annotations

import contextlib
import re
from typing import Iterator

import numpy as np

from labcore.viz.mujoco_geometry import (VISIBLE_GROUPS, BodyTrajectory, VisualGeom, body_names, quat_to_matrix, visual_geoms,
                                         workspace_view)

PLANE_THICKNESS = 1e-3
# Meshcat's cylinder axis is Y; MuJoCo's is Z. R_x(+90 deg) takes Y to Z.
Y_TO_Z = np.array([[1, 0, 0, 0], [0, 0, -1, 0], [0, 1, 0, 0], [0, 0, 0, 1]], dtype=np.float64)


def _meshcat():
    try:
        import meshcat
        import meshcat.geometry  # noqa: F401
    except ImportError as err:  # pragma: no cover - meshcat is pinned in environment.txt
        raise ImportError("meshcat is not installed; install the lab's pinned stack with `pip install -r environment.txt`.") from err
    return meshcat


@contextlib.contextmanager
def meshcat_visualizer() -> Iterator:
    """A ``meshcat.Visualizer`` with its own server on the loopback address only, stopped on exit.

    ``meshcat.Visualizer()`` would start a server whose web page listens on every interface;
    :mod:`labcore.viz.meshcat_loopback` starts the same server bound to 127.0.0.1, and the visualizer connects to it.
    """
    meshcat = _meshcat()
    from meshcat.visualizer import ViewerWindow

    from labcore.viz.meshcat_loopback import start_server

    proc, zmq_url, _ = start_server()
    vis = None
    try:
        with contextlib.redirect_stdout(None):  # it prints its URL; a notebook shows the scene instead
            vis = meshcat.Visualizer(window=ViewerWindow(zmq_url=zmq_url, start_server=False, server_args=[]))
        vis.window.server_proc = proc
        yield vis
    finally:
        if vis is not None:
            with contextlib.suppress(Exception):
                vis.window.zmq_socket.close(linger=0)
        proc.kill()
        proc.wait(timeout=10)


def pose_matrix(pos: np.ndarray, quat_wxyz: np.ndarray) -> np.ndarray:
    """4x4 homogeneous transform from a position ``[3]`` and a quaternion ``w, x, y, z`` ``[4]``."""
    out = np.eye(4)
    out[:3, :3] = quat_to_matrix(quat_wxyz)
    out[:3, 3] = pos
    return out


def _material(rgba: np.ndarray):
    g = _meshcat().geometry
    r, gr, b = (int(round(float(c) * 255)) for c in np.clip(rgba[:3], 0, 1))
    alpha = float(np.clip(rgba[3], 0, 1))
    return g.MeshLambertMaterial(color=(r << 16) + (gr << 8) + b, opacity=alpha, transparent=alpha < 1.0)


def _add_geom(node, geom: VisualGeom) -> None:
    g = _meshcat().geometry
    material, size = _material(geom.rgba), geom.size
    node.set_transform(pose_matrix(geom.pos, geom.quat))
    if geom.kind == "box":
        node["shape"].set_object(g.Box(2 * size), material)
    elif geom.kind == "sphere":
        node["shape"].set_object(g.Sphere(size[0]), material)
    elif geom.kind == "ellipsoid":
        node["shape"].set_object(g.Ellipsoid(size), material)
    elif geom.kind == "cylinder":
        node["shape"].set_object(g.Cylinder(2 * size[1], size[0]), material)
        node["shape"].set_transform(Y_TO_Z)
    elif geom.kind == "capsule":  # no capsule primitive: a cylinder and two end spheres
        node["shape"].set_object(g.Cylinder(2 * size[1], size[0]), material)
        node["shape"].set_transform(Y_TO_Z)
        for end, z in (("cap_top", size[1]), ("cap_bottom", -size[1])):
            node[end].set_object(g.Sphere(size[0]), material)
            node[end].set_transform(pose_matrix(np.array([0.0, 0.0, z]), np.array([1.0, 0, 0, 0])))
    elif geom.kind == "plane":
        node["shape"].set_object(g.Box([2 * size[0], 2 * size[1], PLANE_THICKNESS]), material)
        node["shape"].set_transform(pose_matrix(np.array([0, 0, -PLANE_THICKNESS / 2]), np.array([1.0, 0, 0, 0])))
    elif geom.kind == "mesh":
        node["shape"].set_object(g.TriangularMeshGeometry(geom.vertices, geom.faces), material)
    else:
        raise NotImplementedError(f"no Meshcat shape for geom type {geom.kind!r}")


def add_model(vis, model, root: str = "scene", groups: tuple[int, ...] = VISIBLE_GROUPS) -> list[str]:
    """Every visual geom of ``model`` (geom ``groups`` shown) under ``root/bodies/<body>/<geom>``; returns the body names.

    Sites are left out here, unlike in the Rerun scenes: a Meshcat page animates several episodes back to back in one
    static scene, and a site fixed in the world but moved at each reset (Meta-World's goal) would show one episode's
    target for all of them."""
    names = body_names(model)
    for geom in visual_geoms(model, groups):
        _add_geom(vis[root]["bodies"][names[geom.body_id]][geom.name], geom)
    return names


def set_poses(vis, model, xpos: np.ndarray, xquat: np.ndarray, root: str = "scene") -> None:
    """Place every body: ``xpos [nbody, 3]``, ``xquat [nbody, 4]`` (``w, x, y, z``)."""
    for body, name in enumerate(body_names(model)):
        vis[root]["bodies"][name].set_transform(pose_matrix(xpos[body], xquat[body]))


def animate(vis, model, trajectory: BodyTrajectory, fps: float = 20.0, root: str = "scene", play: bool = False) -> None:
    """One animation frame per captured step; also leaves the scene at the first pose."""
    from meshcat.animation import Animation

    set_poses(vis, model, trajectory.xpos[0], trajectory.xquat[0], root)
    names = body_names(model)
    animation = Animation(default_framerate=fps)
    for frame in range(len(trajectory)):
        with animation.at_frame(vis, frame) as at:
            for body, name in enumerate(names):
                at[root]["bodies"][name].set_transform(pose_matrix(trajectory.xpos[frame, body], trajectory.xquat[frame, body]))
    vis.set_animation(animation, play=play)


EXTERNAL_REFERENCE = re.compile(r"""(?:src|href)\s*=\s*["']?\s*(?:https?:)?//|fetch\s*\(\s*["'](?:https?:)?//|url\(\s*["']?\s*(?:https?:)?//|import\s*\(\s*["'](?:https?:)?//""", re.I)


def external_references(html: str) -> list[str]:
    """Attributes, CSS ``url()`` and dynamic imports in ``html`` that would load from another host."""
    return [html[max(0, m.start() - 40):m.end() + 60] for m in EXTERNAL_REFERENCE.finditer(html)]


def frame_camera(vis, trajectory: BodyTrajectory) -> None:
    """Aim Meshcat's orbit camera at the robot's working volume (:func:`labcore.viz.mujoco_geometry.workspace_view`)
    instead of Meshcat's default view of the whole floor."""
    import meshcat.transformations as tf

    centre, eye = workspace_view(trajectory.xpos)
    offset = eye - centre
    vis["/Cameras/default"].set_transform(tf.translation_matrix(centre))
    # the camera sits in a y-up frame below /Cameras/default: world (x, y, z) is (x, z, -y) there
    vis["/Cameras/default/rotated/<object>"].set_property("position", [float(offset[0]), float(offset[2]), float(-offset[1])])


def rollout_html(model, trajectory: BodyTrajectory, fps: float = 20.0, groups: tuple[int, ...] = VISIBLE_GROUPS, play: bool = True) -> str:
    """A self-contained HTML page with the scene and the rollout's animation, framed on the robot and playing on open
    (Meshcat's "Open Controls" panel has play, pause and a time slider)."""
    with meshcat_visualizer() as vis:
        add_model(vis, model, groups=groups)
        frame_camera(vis, trajectory)
        animate(vis, model, trajectory, fps=fps, play=play)
        html = vis.static_html()
    leaks = external_references(html)
    if leaks:
        raise RuntimeError(f"the Meshcat page would load {len(leaks)} external resource(s), e.g. {leaks[0]!r}.")
    return html
