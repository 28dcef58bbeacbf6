r"""A 3-D replay of a run as a meshcat scene embedded in a self-contained HTML page.

The scene is built with meshcat's own Python API (``meshcat.Visualizer`` and
``meshcat.animation.Animation``) on an in-process window that records the commands instead of
sending them to meshcat's ZMQ server, so no server process or port is needed; the recorded
commands are the same msgpack blobs ``Visualizer.static_html()`` embeds. The page holds
meshcat's viewer script (``main.min.js``, about 0.85 MB) once, the commands as base64 and our
play/pause button and time slider on top of the viewer's animator.

Robot geometry: the robot's visual meshes through Pinocchio's ``GeometryModel``
(``pin.buildGeomFromUrdf`` with the robot's ``package_dirs``; meshes and boxes, cylinders and
spheres), or, for built-in robots without meshes, cylinders between joint origins and spheres
at the joints.
"""

from __future__ import annotations

import base64
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pinocchio as pin
from numpy.typing import NDArray

from taskprio.report._kinematics import (
    ACTUAL_PATH_KEYS,
    DESIRED_PATH_KEYS,
    extras_path,
    skeleton,
)
from taskprio.sim.trajectory import Trajectory

Array = NDArray[np.float64]

#: Frames per second of the replay animation (samples are taken at these instants).
REPLAY_FPS = 30
#: Most animation frames (a longer run is replayed with fewer key frames, still in real time).
REPLAY_MAX_FRAMES = 900
#: Largest total size of mesh files embedded [bytes]; above it, primitives are drawn instead.
MAX_MESH_BYTES = 25_000_000
#: Radius of the primitive links [m], as a fraction of the robot's reach.
LINK_RADIUS_FRACTION = 0.025

_LINK_COLOR = 0x4A7FB5
_JOINT_COLOR = 0xF0A030
_ACTUAL_COLOR = 0xD62728
_DESIRED_COLOR = 0x222222


def meshcat_viewer_js() -> str:
    """The source of meshcat's browser viewer (``main.min.js``) shipped in the wheel."""
    import meshcat

    path = Path(meshcat.__file__).parent / "viewer" / "dist" / "main.min.js"
    return path.read_text(encoding="utf-8")


class _RecordingWindow:
    """Stands in for ``meshcat.visualizer.ViewerWindow``: keeps the scene tree in memory.

    It mirrors what meshcat's ZMQ server does with each command (the last ``set_object`` /
    ``set_transform`` per path, properties appended, one animation), so :meth:`commands`
    yields what the server's ``get_scene`` would embed.
    """

    def __init__(self) -> None:
        from meshcat.servers.tree import SceneTree

        self.tree = SceneTree()

    def send(self, command: Any) -> None:
        import umsgpack
        from meshcat.servers.tree import find_node

        data = command.lower()
        blob = umsgpack.packb(data)
        path = [p for p in str(data.get("path", "")).split("/") if p]
        kind = data["type"]
        if kind == "set_animation":
            find_node(self.tree, []).animation = blob
            return
        node = find_node(self.tree, path)
        if kind == "set_object":
            node.object = blob
            node.properties = []
        elif kind == "set_transform":
            node.transform = blob
        elif kind == "set_property":
            node.properties.append(blob)

    def commands(self) -> list[bytes]:
        from meshcat.servers.tree import walk

        out: list[bytes] = []
        for node in walk(self.tree):
            if node.object is not None:
                out.append(node.object)
            out.extend(node.properties)
            if node.transform is not None:
                out.append(node.transform)
            if node.animation is not None:
                out.append(node.animation)
        return out


@dataclass
class ReplayScene:
    """A recorded meshcat scene.

    Attributes:
        commands: msgpack command blobs, in the order the viewer must apply them.
        duration: length of the animation [s].
        geometry: "meshes" or "primitives", what the robot is drawn with.
        label: name shown in the run selector.
        notes: remarks on how the scene was drawn.
        camera: ``target`` and ``position`` of the camera in three.js world coordinates.
    """

    commands: list[bytes]
    duration: float
    geometry: str
    label: str = ""
    notes: list[str] = field(default_factory=list)
    camera: dict[str, list[float]] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        """The scene as JSON for the page: base64 commands, duration, label."""
        return {
            "label": self.label,
            "duration": self.duration,
            "geometry": self.geometry,
            "camera": self.camera,
            "commands": [base64.b64encode(c).decode("ascii") for c in self.commands],
        }


def _mesh_geometry(path: str) -> Any:
    """A mesh file as a meshcat geometry of the current type ``_meshfile_geometry``."""
    import meshcat.geometry as g

    class MeshFile(g.MeshGeometry):
        def lower(self, object_data: Any) -> dict[str, Any]:
            out: dict[str, Any] = super().lower(object_data)
            out["type"] = "_meshfile_geometry"
            return out

    ext = Path(path).suffix.lower()
    if ext == ".stl":
        base = g.StlMeshGeometry.from_file(path)
    elif ext == ".dae":
        base = g.DaeMeshGeometry.from_file(path)
    elif ext == ".obj":
        base = g.ObjMeshGeometry.from_file(path)
    else:
        raise ValueError(f"unsupported mesh format {ext}")
    return MeshFile(base.contents, base.mesh_format)


def _hex_color(rgba: Array) -> int:
    r, gr, b = (int(np.clip(c, 0.0, 1.0) * 255) for c in rgba[:3])
    return (r << 16) | (gr << 8) | b


def _visual_model(robot: Any) -> pin.GeometryModel | None:
    """The robot's visual geometry: given, or built from its URDF and package dirs."""
    if getattr(robot, "visual_model", None) is not None:
        return robot.visual_model
    urdf = getattr(robot, "urdf_path", None)
    if urdf is None:
        return None
    try:
        return pin.buildGeomFromUrdf(
            robot.model,
            str(urdf),
            pin.VISUAL,
            package_dirs=list(getattr(robot, "package_dirs", [])),
        )
    except (RuntimeError, ValueError, OSError):
        return None


def _add_meshes(vis: Any, geom_model: pin.GeometryModel) -> list[tuple[str, int, Array]] | None:
    """Set the visual objects; returns (path, geometry index, scale) or None if unusable."""
    import meshcat.geometry as g

    total = 0
    for obj in geom_model.geometryObjects:
        mp = str(obj.meshPath)
        if mp and Path(mp).is_file():
            total += Path(mp).stat().st_size
    if total > MAX_MESH_BYTES:
        return None
    placed: list[tuple[str, int, Array]] = []
    for i, obj in enumerate(geom_model.geometryObjects):
        mp = str(obj.meshPath)
        name = f"robot/{i:03d}_{obj.name}".replace(" ", "_")
        color = (
            _hex_color(np.asarray(obj.meshColor)) if obj.overrideMaterial or not mp else 0xE6E6E6
        )
        material = g.MeshPhongMaterial(color=color, reflectivity=0.4)
        scale = np.asarray(obj.meshScale, dtype=float)
        shape = obj.geometry
        kind = type(shape).__name__
        try:
            if mp and Path(mp).is_file():
                geometry = _mesh_geometry(mp)
            elif kind == "Box":
                geometry = g.Box(list(2.0 * np.asarray(shape.halfSide)))
            elif kind == "Sphere":
                geometry = g.Sphere(float(shape.radius))
            elif kind in ("Cylinder", "Capsule"):
                geometry = g.Cylinder(2.0 * float(shape.halfLength), float(shape.radius))
                # meshcat cylinders run along y; URDF cylinders along z.
                scale = np.asarray([scale[0], scale[2], scale[1]])
            else:
                continue
        except (ValueError, OSError):
            continue
        vis[name].set_object(geometry, material)
        placed.append((name, i, scale))
    return placed or None


def _cylinder_between(length: float, radius: float, direction: Array) -> tuple[Any, Array]:
    """A meshcat cylinder of ``length`` and its pose so it spans 0 -> direction (local)."""
    import meshcat.geometry as g

    d = direction / length
    y = np.array([0.0, 1.0, 0.0])
    axis = np.cross(y, d)
    s, c = float(np.linalg.norm(axis)), float(np.dot(y, d))
    if s < 1e-12:
        rot = np.eye(3) if c > 0 else np.diag([1.0, -1.0, -1.0])
    else:
        rot = pin.exp3(axis / s * math.atan2(s, c))
    pose = np.eye(4)
    pose[:3, :3] = rot
    pose[:3, 3] = 0.5 * direction
    return g.Cylinder(length, radius), pose


def _reach(model: pin.Model) -> float:
    total = sum(float(np.linalg.norm(p.translation)) for p in model.jointPlacements)
    total += max(
        (float(np.linalg.norm(f.placement.translation)) for f in model.frames), default=0.0
    )
    return max(total, 0.1)


def _add_primitives(vis: Any, model: pin.Model) -> list[tuple[str, int]]:
    """Cylinders from each joint origin to its children and tips; returns (path, joint)."""
    import meshcat.geometry as g

    radius = LINK_RADIUS_FRACTION * _reach(model)
    link_mat = g.MeshPhongMaterial(color=_LINK_COLOR, reflectivity=0.5)
    joint_mat = g.MeshPhongMaterial(color=_JOINT_COLOR, reflectivity=0.5)
    bodies: list[tuple[str, int]] = []
    children: dict[int, list[Array]] = {j: [] for j in range(model.njoints)}
    for j in range(1, model.njoints):
        children[int(model.parents[j])].append(np.asarray(model.jointPlacements[j].translation))
    has_child = {int(p) for p in model.parents[1:]}
    for f in model.frames:
        j = int(f.parentJoint)
        if f.type == pin.FrameType.OP_FRAME and j > 0 and j not in has_child:
            children[j].append(np.asarray(f.placement.translation))
    for j in range(model.njoints):
        body = f"robot/body{j:02d}"
        bodies.append((body, j))
        if j > 0:
            vis[f"{body}/joint"].set_object(g.Sphere(1.6 * radius), joint_mat)
        seen: list[Array] = []
        for k, off in enumerate(children[j]):
            length = float(np.linalg.norm(off))
            if length < 1e-6 or any(np.allclose(off, s) for s in seen):
                continue
            seen.append(off)
            cyl, pose = _cylinder_between(length, radius if j > 0 else 1.3 * radius, off)
            vis[f"{body}/link{k}"].set_object(cyl, link_mat)
            vis[f"{body}/link{k}"].set_transform(pose)
    vis["robot/base"].set_object(
        g.Box([6 * radius, 6 * radius, 1.2 * radius]), g.MeshPhongMaterial(color=0x555555)
    )
    vis["robot/base"].set_transform(_translation([0.0, 0.0, -0.6 * radius]))
    return bodies


def _translation(p: Any) -> Array:
    m = np.eye(4)
    m[:3, 3] = np.asarray(p, dtype=float)
    return m


def _se3(m: pin.SE3) -> Array:
    return np.asarray(m.homogeneous, dtype=float)


def _add_path(vis: Any, name: str, pts: Array, color: int, dashed: bool) -> None:
    import meshcat.geometry as g

    p = np.zeros((len(pts), 3))
    p[:, : min(3, pts.shape[1])] = pts[:, :3]
    if len(p) < 2:
        return
    step = max(1, len(p) // 2000)
    p = p[::step]
    geom = g.PointsGeometry(p.T.astype(np.float32))
    mat = g.LineBasicMaterial(color=color, linewidth=2)
    if dashed:
        # Dashes as segments: every other pair of points.
        m = len(p) - len(p) % 2
        geom = g.PointsGeometry(p[:m].T.astype(np.float32))
        vis[name].set_object(g.LineSegments(geom, mat))
    else:
        vis[name].set_object(g.Line(geom, mat))


def build_scene(robot: Any, traj: Trajectory, *, label: str = "") -> ReplayScene:
    """Record the meshcat scene of a run: robot geometry, animation, tool paths, camera.

    Args:
        robot: the :class:`taskprio.Robot` (its ``model`` must match ``traj.q``).
        traj: the run.
        label: name shown in the page's run selector.
    """
    import meshcat
    from meshcat.animation import Animation

    window = _RecordingWindow()
    vis = meshcat.Visualizer(window=window)
    model: pin.Model = robot.model
    data = model.createData()
    notes: list[str] = []
    geom_model = _visual_model(robot)
    meshes = _add_meshes(vis, geom_model) if geom_model is not None else None
    bodies: list[tuple[str, int]] = []
    if meshes is None:
        bodies = _add_primitives(vis, model)
        geometry = "primitives"
        if geom_model is not None:
            notes.append("meshes too large or unreadable: drawn with primitives")
    else:
        geometry = "meshes"
    gdata = geom_model.createData() if meshes is not None and geom_model is not None else None

    for key_set, name, color, dashed in (
        (DESIRED_PATH_KEYS, "paths/desired", _DESIRED_COLOR, True),
        (ACTUAL_PATH_KEYS, "paths/actual", _ACTUAL_COLOR, False),
    ):
        series = extras_path(traj.extras, key_set)
        if series is not None:
            _add_path(vis, name, series, color, dashed)

    n = len(traj)
    duration = float(traj.t[-1] - traj.t[0]) if n > 1 else 0.0
    frames = min(REPLAY_MAX_FRAMES, max(1, math.floor(duration * REPLAY_FPS) + 1))
    fps = REPLAY_FPS if frames < REPLAY_MAX_FRAMES else max(1.0, (frames - 1) / max(duration, 1e-9))
    times = traj.t[0] + np.arange(frames) / fps
    idx = np.clip(np.searchsorted(traj.t, times), 0, n - 1) if n else np.zeros(0, int)
    anim = Animation(default_framerate=fps)

    def pose_at(i: int) -> dict[str, Array]:
        q = traj.q[i]
        out: dict[str, Array] = {}
        if meshes is not None and geom_model is not None and gdata is not None:
            pin.forwardKinematics(model, data, q)
            pin.updateGeometryPlacements(model, data, geom_model, gdata)
            for path, gi, scale in meshes:
                m = _se3(gdata.oMg[gi])
                m[:3, :3] = m[:3, :3] @ np.diag(scale)
                out[path] = m
        else:
            pin.forwardKinematics(model, data, q)
            for path, j in bodies:
                out[path] = _se3(data.oMi[j])
        return out

    if n:
        for path, m in pose_at(int(idx[0])).items():
            vis[path].set_transform(m)
        for f, i in enumerate(idx):
            with anim.at_frame(vis, f) as frame:
                for path, m in pose_at(int(i)).items():
                    frame[path].set_transform(m)
        vis.set_animation(anim, play=False, repetitions=1)

    # Camera: aim at the centre of the motion's bounding box from a distance that frames it
    # (meshcat's default camera has a 75 deg vertical field of view).
    sample = traj.q[:: max(1, n // 60)] if n else traj.q[:1]
    pts = skeleton(model, sample).points.reshape(-1, 3) if len(sample) else np.zeros((1, 3))
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    centre = 0.5 * (lo + hi)
    extent = max(float(np.max(hi - lo)), 0.3)
    distance = 1.5 * extent
    planar = bool(np.ptp(pts[:, 2]) < 1e-9)
    direction = np.array([0.08, -0.12, 1.0]) if planar else np.array([1.0, 0.8, 0.7])
    eye = distance * direction / np.linalg.norm(direction)
    # The page sets the camera: three.js coordinates are y up, (x, y, z)_world -> (x, z, -y).
    target = centre
    position = centre + eye
    camera = {
        "target": [float(target[0]), float(target[2]), float(-target[1])],
        "position": [float(position[0]), float(position[2]), float(-position[1])],
    }
    return ReplayScene(window.commands(), duration, geometry, label, notes, camera)


def scene_payload(scenes: list[ReplayScene]) -> str:
    """JSON of the scenes for the page's script (safe inside a ``<script>`` element)."""
    text = json.dumps([s.to_json() for s in scenes])
    return text.replace("</", "<\\/")
