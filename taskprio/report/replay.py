r"""A 3-D replay of a run as a meshcat scene embedded in a self-contained HTML page.

The scene is built with meshcat's own Python API (``meshcat.Visualizer``) on an in-process
window that records the commands instead of sending them to meshcat's ZMQ server, so no server
process or port is needed; the recorded commands are the msgpack blobs meshcat's viewer reads.

What the page embeds is cut to what the eye needs, so a report opens fast:

- **Geometry.** Mesh files are read once (binary and ASCII STL directly with NumPy; other
  formats through Pinocchio's ``GeometryModel``) and decimated by vertex clustering until the
  whole robot has at most :data:`MAX_TRIANGLES` triangles; they are drawn flat-shaded, so no
  normals are sent. Built-in robots without meshes get cylinders between joint origins and
  spheres at the joints.
- **Motion.** One key frame per :data:`REPLAY_FPS`-th of a second, at most
  :data:`REPLAY_MAX_FRAMES` (a longer run gets fewer keys; three.js interpolates between them),
  one track per moving joint body (not per mesh), as single-precision typed arrays.
- **Sharing.** Object identifiers are derived from the scene path, so the same robot in
  several scenes of one page (the demo's runs) yields byte-identical commands, which
  :func:`scene_payload` stores once; all commands are gzip-compressed together.
"""

from __future__ import annotations

import base64
import gzip
import json
import math
import re
import uuid
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np
import pinocchio as pin
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from taskprio.report._kinematics import (
    ACTUAL_PATH_KEYS,
    DESIRED_PATH_KEYS,
    extras_path,
    skeleton,
)
from taskprio.sim.trajectory import Trajectory

Array = NDArray[np.float64]
IntArray = NDArray[np.int64]

#: Key frames per second of the replay animation (samples are taken at these instants).
REPLAY_FPS = 25
#: Most key frames (a longer run is replayed with fewer key frames, still in real time).
REPLAY_MAX_FRAMES = 500
#: Most triangles of a robot's meshes after decimation (all meshes together).
MAX_TRIANGLES = 40_000
#: First clustering cell of the decimation, as a fraction of the robot's size.
CELL_FRACTION = 1.0 / 600.0
#: Most points of a drawn tool path.
MAX_PATH_POINTS = 1500
#: Radius of the primitive links [m], as a fraction of the robot's reach.
LINK_RADIUS_FRACTION = 0.025

_LINK_COLOR = 0x4A7FB5
_JOINT_COLOR = 0xF0A030
_MESH_COLOR = 0xD0D4DA
_ACTUAL_COLOR = 0xD62728
_DESIRED_COLOR = 0x222222
#: msgpack extension code of a Float32Array in meshcat's viewer.
_EXT_FLOAT32 = 0x17


def meshcat_viewer_js() -> str:
    """The source of meshcat's browser viewer (``main.min.js``) shipped in the wheel."""
    import meshcat

    path = Path(meshcat.__file__).parent / "viewer" / "dist" / "main.min.js"
    return path.read_text(encoding="utf-8")


@lru_cache(maxsize=1)
def compressed_viewer_js() -> str:
    """The meshcat viewer script gzip-compressed and base64-encoded (computed once).

    The page inflates it with the browser's ``DecompressionStream`` (about 0.85 MB of script
    becomes about 0.3 MB of text).
    """
    raw = meshcat_viewer_js().encode("utf-8")
    return base64.b64encode(gzip.compress(raw, compresslevel=9, mtime=0)).decode("ascii")


def _stable_uuids(data: dict[str, Any], path: str) -> None:
    """Replace the random uuids of a lowered ``set_object`` by ones derived from ``path``."""
    found: dict[str, str] = {}

    def collect(node: Any) -> None:
        if isinstance(node, dict):
            for k, v in node.items():
                if k == "uuid" and isinstance(v, str) and v not in found:
                    found[v] = str(uuid.uuid5(uuid.NAMESPACE_URL, f"{path}#{len(found)}"))
                collect(v)
        elif isinstance(node, list):
            for v in node:
                collect(v)

    def replace(node: Any) -> Any:
        if isinstance(node, dict):
            return {k: replace(v) for k, v in node.items()}
        if isinstance(node, list):
            return [replace(v) for v in node]
        if isinstance(node, str):
            return found.get(node, node)
        return node

    collect(data)
    data.update(replace(data))


class _RecordingWindow:
    """Stands in for ``meshcat.visualizer.ViewerWindow``: keeps the scene tree in memory.

    It mirrors what meshcat's ZMQ server does with each command (the last ``set_object`` /
    ``set_transform`` per path, properties appended), so :meth:`commands` yields what the
    server's ``get_scene`` would embed. The animation is added by :meth:`set_animation`.
    """

    def __init__(self) -> None:
        from meshcat.servers.tree import SceneTree

        self.tree = SceneTree()
        self.animation: bytes | None = None

    def send(self, command: Any) -> None:
        import umsgpack
        from meshcat.servers.tree import find_node

        data = command.lower()
        kind = data["type"]
        if kind == "set_object":
            _stable_uuids(data, str(data.get("path", "")))
        blob = umsgpack.packb(data, force_float_precision="single")
        path = [p for p in str(data.get("path", "")).split("/") if p]
        node = find_node(self.tree, path)
        if kind == "set_object":
            node.object = blob
            node.properties = []
        elif kind == "set_transform":
            node.transform = blob
        elif kind == "set_property":
            node.properties.append(blob)

    def set_animation(self, tracks: dict[str, tuple[Array, Array]], fps: float) -> None:
        """Record the animation: per scene path, positions (F, 3) and quaternions (F, 4)."""
        import umsgpack

        def track(name: str, kind: str, values: Array) -> dict[str, Any]:
            # Times in frames (the clip's fps scales them), values as typed arrays.
            frames = np.arange(len(values), dtype="<f4")
            return {
                "name": name,
                "type": kind,
                "times": umsgpack.Ext(_EXT_FLOAT32, frames.tobytes()),
                "values": umsgpack.Ext(_EXT_FLOAT32, values.astype("<f4").ravel().tobytes()),
            }

        animations = []
        for path, (pos, quat) in tracks.items():
            animations.append(
                {
                    "path": f"/meshcat/{path}",
                    "clip": {
                        "fps": float(fps),
                        "name": "default",
                        "tracks": [
                            track(".position", "vector3", pos),
                            track(".quaternion", "quaternion", quat),
                        ],
                    },
                }
            )
        self.animation = umsgpack.packb(
            {
                "type": "set_animation",
                "path": "",
                "animations": animations,
                "options": {"play": False, "repetitions": 1},
            },
            force_float_precision="single",
        )

    def commands(self) -> list[bytes]:
        from meshcat.servers.tree import walk

        out: list[bytes] = []
        for node in walk(self.tree):
            if node.object is not None:
                out.append(node.object)
            out.extend(node.properties)
            if node.transform is not None:
                out.append(node.transform)
        if self.animation is not None:
            out.append(self.animation)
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
        triangles: triangles of the robot's meshes as embedded (0 for primitives).
    """

    commands: list[bytes]
    duration: float
    geometry: str
    label: str = ""
    notes: list[str] = field(default_factory=list)
    camera: dict[str, list[float]] = field(default_factory=dict)
    triangles: int = 0


# ------------------------------------------------------------------------------ meshes
@dataclass
class _Visual:
    """One visual element of a robot, in the frame of its parent joint.

    Attributes:
        joint: index of the parent joint in the Pinocchio model.
        placement: 4x4 pose of the element in the joint frame (no scale).
        kind: "mesh", "box", "sphere" or "cylinder" (a cylinder's axis is z, as in URDF).
        color: 0xRRGGBB.
        size: box sides; (radius,); (length, radius) [m].
        vertices: (V, 3) mesh vertices in the element frame, scaled [m].
        faces: (F, 3) vertex indices of the mesh triangles.
    """

    joint: int
    placement: Array
    kind: str
    color: int
    size: Array = field(default_factory=lambda: np.zeros(0))
    vertices: Array = field(default_factory=lambda: np.zeros((0, 3)))
    faces: IntArray = field(default_factory=lambda: np.zeros((0, 3), dtype=np.int64))


def read_stl(path: str | Path) -> tuple[Array, IntArray]:
    """Triangles of a binary or ASCII STL file.

    Args:
        path: the file.

    Returns:
        ``(vertices, faces)``: (3 F, 3) corner positions in the file's units and (F, 3)
        indices (each triangle has its own three corners; decimation merges them).

    Raises:
        ValueError: the file holds no triangle.
    """
    data = Path(path).read_bytes()
    if len(data) >= 84:
        n = int.from_bytes(data[80:84], "little")
        if n > 0 and 84 + 50 * n == len(data):
            rec = np.frombuffer(
                data,
                dtype=np.dtype([("n", "<f4", (3,)), ("v", "<f4", (3, 3)), ("a", "<u2")]),
                count=n,
                offset=84,
            )
            verts = rec["v"].reshape(-1, 3).astype(np.float64)
            return verts, np.arange(3 * n, dtype=np.int64).reshape(n, 3)
    text = data.decode("ascii", errors="replace")
    corners = re.findall(r"vertex\s+(\S+)\s+(\S+)\s+(\S+)", text)
    if not corners or len(corners) % 3:
        raise ValueError(f"no triangles in {path}")
    verts = np.asarray(corners, dtype=np.float64)
    return verts, np.arange(len(verts), dtype=np.int64).reshape(-1, 3)


def decimate(vertices: Array, faces: IntArray, cell: float) -> tuple[Array, IntArray]:
    """Vertex clustering: merge the vertices of each cubic cell, drop collapsed triangles.

    Args:
        vertices: (V, 3) positions [m].
        faces: (F, 3) vertex indices.
        cell: edge of the clustering cells [m].

    Returns:
        ``(vertices, faces)`` of the simplified mesh: one vertex per occupied cell (the mean of
        its vertices), triangles with three distinct vertices, each at most once.
    """
    if len(vertices) == 0 or len(faces) == 0:
        return vertices[:0], faces[:0]
    keys = np.floor(vertices / cell).astype(np.int64)
    keys -= keys.min(axis=0)
    span = keys.max(axis=0) + 1
    flat = (keys[:, 0] * span[1] + keys[:, 1]) * span[2] + keys[:, 2]
    _, inverse, counts = np.unique(flat, return_inverse=True, return_counts=True)
    inverse = inverse.ravel()
    merged = np.stack(
        [np.bincount(inverse, weights=vertices[:, i]) / counts for i in range(3)], axis=1
    )
    f = inverse[faces]
    keep = (f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])
    f = f[keep]
    s = np.sort(f, axis=1)
    m = np.int64(len(merged))
    _, first = np.unique((s[:, 0] * m + s[:, 1]) * m + s[:, 2], return_index=True)
    f = f[np.sort(first)]
    used = np.unique(f)
    remap = np.full(len(merged), -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    return merged[used], remap[f]


def _decimate_all(visuals: list[_Visual], size: float) -> int:
    """Decimate every mesh with one cell size, coarsened until :data:`MAX_TRIANGLES` hold."""
    meshes = [v for v in visuals if v.kind == "mesh"]
    area = 0.0
    for v in meshes:
        a, b, c = (v.vertices[v.faces[:, k]] for k in range(3))
        area += 0.5 * float(np.linalg.norm(np.cross(b - a, c - a), axis=1).sum())
    # Clustering leaves about two triangles per cell a surface crosses: area / cell^2 cells.
    cell = max(CELL_FRACTION * size, math.sqrt(2.0 * area / MAX_TRIANGLES))
    for v in meshes:
        v.vertices, v.faces = decimate(v.vertices, v.faces, cell)
    total = sum(len(v.faces) for v in meshes)
    while total > MAX_TRIANGLES:
        # A surface's triangle count goes as 1 / cell^2.
        cell *= 1.1 * math.sqrt(total / MAX_TRIANGLES)
        for v in meshes:
            v.vertices, v.faces = decimate(v.vertices, v.faces, cell)
        total = sum(len(v.faces) for v in meshes)
    return total


def _floats(text: str | None, default: tuple[float, ...]) -> Array:
    if not text:
        return np.asarray(default, dtype=float)
    return np.asarray([float(x) for x in text.split()], dtype=float)


def _rgba_color(rgba: Array) -> int:
    r, gr, b = (int(np.clip(c, 0.0, 1.0) * 255) for c in rgba[:3])
    return (r << 16) | (gr << 8) | b


def _resolve_mesh(filename: str, urdf: Path, package_dirs: list[str]) -> Path | None:
    if filename.startswith("package://"):
        rel = filename[len("package://") :]
        for d in package_dirs:
            p = Path(d) / rel
            if p.is_file():
                return p
        return None
    p = Path(filename[len("file://") :] if filename.startswith("file://") else filename)
    p = p if p.is_absolute() else urdf.parent / p
    return p if p.is_file() else None


def _urdf_visuals(robot: Any) -> list[_Visual] | None:
    """The visual elements of the robot's URDF, read without Pinocchio's mesh loader.

    Returns None when a mesh is not STL or cannot be read (Pinocchio's loader is used then).
    """
    urdf = Path(robot.urdf_path)
    model: pin.Model = robot.model
    root = ET.parse(urdf).getroot()
    named = {
        m.get("name"): _rgba_color(_floats(c.get("rgba"), (0.8, 0.8, 0.8, 1.0)))
        for m in root.iter("material")
        if (c := m.find("color")) is not None and m.get("name")
    }
    dirs = list(getattr(robot, "package_dirs", []))
    out: list[_Visual] = []
    for link in root.findall("link"):
        name = link.get("name", "")
        visuals = link.findall("visual")
        if not visuals or not model.existFrame(name):
            continue
        frame = model.frames[model.getFrameId(name)]
        for vis in visuals:
            origin = vis.find("origin")
            xyz = _floats(origin.get("xyz") if origin is not None else None, (0.0, 0.0, 0.0))
            rpy = _floats(origin.get("rpy") if origin is not None else None, (0.0, 0.0, 0.0))
            local = pin.SE3(pin.rpy.rpyToMatrix(rpy), xyz)
            placement = np.asarray((frame.placement * local).homogeneous, dtype=float)
            mat = vis.find("material")
            color = _MESH_COLOR
            if mat is not None:
                c = mat.find("color")
                if c is not None:
                    color = _rgba_color(_floats(c.get("rgba"), (0.8, 0.8, 0.8, 1.0)))
                else:
                    color = named.get(mat.get("name"), _MESH_COLOR)
            geom = vis.find("geometry")
            shape = geom[0] if geom is not None and len(geom) else None
            if shape is None:
                continue
            j = int(frame.parentJoint)
            if shape.tag == "mesh":
                path = _resolve_mesh(shape.get("filename", ""), urdf, dirs)
                if path is None or path.suffix.lower() != ".stl":
                    return None
                try:
                    verts, faces = read_stl(path)
                except (ValueError, OSError):
                    return None
                scale = _floats(shape.get("scale"), (1.0, 1.0, 1.0))
                out.append(
                    _Visual(j, placement, "mesh", color, vertices=verts * scale, faces=faces)
                )
            elif shape.tag == "box":
                out.append(_Visual(j, placement, "box", color, _floats(shape.get("size"), (0,))))
            elif shape.tag == "sphere":
                r = float(shape.get("radius", "0"))
                out.append(_Visual(j, placement, "sphere", color, np.array([r])))
            elif shape.tag == "cylinder":
                size = np.array([float(shape.get("length", "0")), float(shape.get("radius", "0"))])
                out.append(_Visual(j, placement, "cylinder", color, size))
    return out or None


def _geometry_visuals(geom_model: pin.GeometryModel) -> list[_Visual] | None:
    """The visual elements of a Pinocchio ``GeometryModel`` (meshes read by its loader)."""
    out: list[_Visual] = []
    for obj in geom_model.geometryObjects:
        shape = obj.geometry
        kind = type(shape).__name__
        color = _rgba_color(np.asarray(obj.meshColor))
        if not obj.overrideMaterial and str(obj.meshPath):
            color = _MESH_COLOR
        placement = np.asarray(obj.placement.homogeneous, dtype=float)
        j = int(obj.parentJoint)
        if hasattr(shape, "num_tris") and shape.num_tris > 0:
            verts = np.asarray(shape.vertices(), dtype=float) * np.asarray(obj.meshScale)
            tris = [shape.tri_indices(i) for i in range(shape.num_tris)]
            faces = np.array([[t[0], t[1], t[2]] for t in tris], dtype=np.int64)
            out.append(_Visual(j, placement, "mesh", color, vertices=verts, faces=faces))
        elif kind == "Box":
            out.append(_Visual(j, placement, "box", color, 2.0 * np.asarray(shape.halfSide)))
        elif kind == "Sphere":
            out.append(_Visual(j, placement, "sphere", color, np.array([float(shape.radius)])))
        elif kind in ("Cylinder", "Capsule"):
            size = np.array([2.0 * float(shape.halfLength), float(shape.radius)])
            out.append(_Visual(j, placement, "cylinder", color, size))
    return out or None


def _visuals(robot: Any) -> list[_Visual] | None:
    """The robot's visual elements: its ``visual_model``, its URDF, or None (primitives)."""
    if getattr(robot, "visual_model", None) is not None:
        return _geometry_visuals(robot.visual_model)
    if getattr(robot, "urdf_path", None) is None:
        return None
    try:
        found = _urdf_visuals(robot)
        if found is not None:
            return found
        geom = pin.buildGeomFromUrdf(
            robot.model,
            str(robot.urdf_path),
            pin.VISUAL,
            package_dirs=list(getattr(robot, "package_dirs", [])),
        )
    except (RuntimeError, ValueError, OSError, ET.ParseError):
        return None
    return _geometry_visuals(geom)


def _add_visuals(vis: Any, visuals: list[_Visual]) -> list[tuple[str, int]]:
    """Set the visual objects under one node per joint; returns (joint node, joint)."""
    import meshcat.geometry as g

    bodies: dict[int, str] = {}
    for i, v in enumerate(visuals):
        body = bodies.setdefault(v.joint, f"robot/j{v.joint:02d}")
        material = g.MeshPhongMaterial(color=v.color, reflectivity=0.3, flatShading=True)
        pose = v.placement
        if v.kind == "mesh":
            if len(v.faces) == 0:
                continue
            geometry: Any = g.TriangularMeshGeometry(
                v.vertices.astype(np.float32), v.faces.astype(np.uint32)
            )
        elif v.kind == "box":
            geometry = g.Box(list(v.size))
        elif v.kind == "sphere":
            geometry = g.Sphere(float(v.size[0]))
        else:
            geometry = g.Cylinder(float(v.size[0]), float(v.size[1]))
            # meshcat cylinders run along y; URDF cylinders along z.
            pose = pose @ _rot_x(math.pi / 2)
        vis[f"{body}/v{i:03d}"].set_object(geometry, material)
        vis[f"{body}/v{i:03d}"].set_transform(pose)
    return [(path, j) for j, path in bodies.items()]


def _rot_x(angle: float) -> Array:
    m = np.eye(4)
    c, s = math.cos(angle), math.sin(angle)
    m[1:3, 1:3] = [[c, -s], [s, c]]
    return m


# -------------------------------------------------------------------------- primitives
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
        body = f"robot/j{j:02d}"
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


def _add_path(vis: Any, name: str, pts: Array, color: int, dashed: bool) -> None:
    import meshcat.geometry as g

    p = np.zeros((len(pts), 3))
    p[:, : min(3, pts.shape[1])] = pts[:, :3]
    if len(p) < 2:
        return
    p = p[:: max(1, math.ceil(len(p) / MAX_PATH_POINTS))]
    mat = g.LineBasicMaterial(color=color, linewidth=2)
    if dashed:
        # Dashes as segments: every other pair of points.
        m = len(p) - len(p) % 2
        vis[name].set_object(g.LineSegments(g.PointsGeometry(p[:m].T.astype(np.float32)), mat))
    else:
        vis[name].set_object(g.Line(g.PointsGeometry(p.T.astype(np.float32)), mat))


def replay_times(t: Array) -> tuple[Array, float]:
    """Key-frame instants of a run sampled at ``t`` [s], and their rate [1/s].

    :data:`REPLAY_FPS` key frames per second, at most :data:`REPLAY_MAX_FRAMES` spread over
    the run (the replay still plays in real time).
    """
    if len(t) == 0:
        return np.zeros(0), float(REPLAY_FPS)
    duration = float(t[-1] - t[0])
    frames = min(REPLAY_MAX_FRAMES, max(1, math.floor(duration * REPLAY_FPS) + 1))
    fps = REPLAY_FPS if frames < REPLAY_MAX_FRAMES else max(1.0, (frames - 1) / max(duration, 1e-9))
    return t[0] + np.arange(frames) / fps, float(fps)


def build_scene(robot: Any, traj: Trajectory, *, label: str = "") -> ReplayScene:
    """Record the meshcat scene of a run: robot geometry, animation, tool paths, camera.

    Args:
        robot: the :class:`taskprio.Robot` (its ``model`` must match ``traj.q``).
        traj: the run.
        label: name shown in the page's run selector.
    """
    import meshcat

    window = _RecordingWindow()
    vis = meshcat.Visualizer(window=window)
    model: pin.Model = robot.model
    data = model.createData()
    n = len(traj)

    # Size of the motion (camera, decimation): joint origins over a sample of the run.
    sample = traj.q[:: max(1, n // 60)] if n else np.asarray([robot.neutral()])
    pts = skeleton(model, sample).points.reshape(-1, 3)
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    extent = max(float(np.max(hi - lo)), 0.3)

    visuals = _visuals(robot)
    notes: list[str] = []
    triangles = 0
    if visuals is not None:
        triangles = _decimate_all(visuals, extent)
        bodies = _add_visuals(vis, visuals)
        geometry = "meshes"
    else:
        bodies = _add_primitives(vis, model)
        geometry = "primitives"
        if getattr(robot, "urdf_path", None) is not None:
            notes.append("the URDF's visual geometry could not be read: drawn with primitives")
    moving = [(path, j) for path, j in bodies if j > 0]

    for key_set, name, color, dashed in (
        (DESIRED_PATH_KEYS, "paths/desired", _DESIRED_COLOR, True),
        (ACTUAL_PATH_KEYS, "paths/actual", _ACTUAL_COLOR, False),
    ):
        series = extras_path(traj.extras, key_set)
        if series is not None:
            _add_path(vis, name, series, color, dashed)

    duration = float(traj.t[-1] - traj.t[0]) if n > 1 else 0.0
    times, fps = replay_times(traj.t)
    if n and moving:
        idx = np.clip(np.searchsorted(traj.t, times), 0, n - 1)
        rot = np.empty((len(idx), len(moving), 3, 3))
        pos = np.empty((len(idx), len(moving), 3))
        for f, i in enumerate(idx):
            pin.forwardKinematics(model, data, traj.q[int(i)])
            for b, (_, j) in enumerate(moving):
                rot[f, b] = data.oMi[j].rotation
                pos[f, b] = data.oMi[j].translation
        quat = Rotation.from_matrix(rot.reshape(-1, 3, 3)).as_quat().reshape(len(idx), -1, 4)
        for b, (path, _) in enumerate(moving):
            first = np.eye(4)
            first[:3, :3], first[:3, 3] = rot[0, b], pos[0, b]
            vis[path].set_transform(first)
        window.set_animation(
            {path: (pos[:, b], quat[:, b]) for b, (path, _) in enumerate(moving)}, fps
        )

    # Camera: aim at the centre of the motion's bounding box from a distance that frames it
    # (meshcat's default camera has a 75 deg vertical field of view).
    centre = 0.5 * (lo + hi)
    planar = bool(np.ptp(pts[:, 2]) < 1e-9)
    direction = np.array([0.08, -0.12, 1.0]) if planar else np.array([1.0, 0.8, 0.7])
    position = centre + 1.5 * extent * direction / np.linalg.norm(direction)
    # The page sets the camera: three.js coordinates are y up, (x, y, z)_world -> (x, z, -y).
    camera = {
        "target": [float(centre[0]), float(centre[2]), float(-centre[1])],
        "position": [float(position[0]), float(position[2]), float(-position[1])],
    }
    return ReplayScene(window.commands(), duration, geometry, label, notes, camera, triangles)


def scene_payload(scenes: list[ReplayScene]) -> str:
    """JSON of the scenes for the page's script (safe inside a ``<script>`` element).

    The distinct command blobs of all scenes are concatenated, gzip-compressed and
    base64-encoded once (``data``, with their ``sizes``); each scene lists the indices of its
    commands in order.
    """
    index: dict[bytes, int] = {}
    blobs: list[bytes] = []
    listed = []
    for s in scenes:
        ids = []
        for c in s.commands:
            if c not in index:
                index[c] = len(blobs)
                blobs.append(c)
            ids.append(index[c])
        listed.append(
            {
                "label": s.label,
                "duration": s.duration,
                "geometry": s.geometry,
                "camera": s.camera,
                "commands": ids,
            }
        )
    packed = gzip.compress(b"".join(blobs), compresslevel=6, mtime=0)
    text = json.dumps(
        {
            "data": base64.b64encode(packed).decode("ascii"),
            "sizes": [len(b) for b in blobs],
            "scenes": listed,
        }
    )
    return text.replace("</", "<\\/")
