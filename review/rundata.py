"""A run as the viewer reads it, loaded once: frames in time order, site metadata, flight paths and the
model to draw. Everything read goes through RunLayout (aerial_common.run); nothing here writes into the run.

Frames and units: site frame (origin at anchor A1, z up, metres); times in seconds on the mission clock.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from aerial_common.errors import InputFileError
from aerial_common.run.frames import FrameRecord
from aerial_common.run.layout import RunLayout

F64 = NDArray[np.float64]
log = logging.getLogger(__name__)

KEYFRAME_STATUSES: tuple[str, ...] = ("registered", "unregistered")
ModelKind = Literal["web_mesh", "mesh", "fused", "sparse", "none"]


@dataclass(frozen=True)
class Path3D:
    """A polyline in the site frame; `t_s` is None for the planned path (a plan has no clock)."""

    position_m: F64
    t_s: F64 | None = None


@dataclass(frozen=True)
class AgentPaths:
    agent: str
    planned: Path3D | None
    estimated: Path3D | None  # UWB-inertial estimate (or, in old runs, the frames' prior centres)
    refined: Path3D | None  # SfM camera centres of the registered frames


@dataclass(frozen=True)
class DisplayModel:
    """What the scene shows as the reconstructed structure (site frame). `faces` is None for points."""

    kind: ModelKind
    source: Path | None
    vertices_m: F64 = field(default_factory=lambda: np.zeros((0, 3)))
    faces: NDArray[np.int64] | None = None
    colors_u8: NDArray[np.uint8] | None = None  # per vertex / point RGB
    glb: Any = None  # a trimesh object when loaded from the GLB (keeps its materials)


@dataclass(frozen=True)
class RunData:
    layout: RunLayout
    frames: tuple[FrameRecord, ...]  # every frame, by time (then id)
    anchors_m: dict[str, F64]  # name -> site position
    georeference: dict[str, float] | None
    paths: tuple[AgentPaths, ...]

    @property
    def agents(self) -> tuple[str, ...]:
        return tuple(sorted({f.agent for f in self.frames}))

    @cached_property
    def _index(self) -> dict[str, int]:
        return {f.frame_id: i for i, f in enumerate(self.frames)}

    def frame(self, frame_id: str) -> FrameRecord:
        return self.frames[self._index[frame_id]]

    def index_of(self, frame_id: str) -> int:
        return self._index[frame_id]

    @property
    def keyframes(self) -> tuple[FrameRecord, ...]:
        return tuple(f for f in self.frames if f.status in KEYFRAME_STATUSES)


def load_run(root: Path) -> RunData:
    """Read a run directory. InputFileError (one line naming the file) when it is not a usable run."""
    layout = RunLayout(Path(root))
    if not layout.root.is_dir():
        raise InputFileError(f"{layout.root}: no such run directory")
    layout.read_manifest()  # raises "not a recon run directory (no run.json)" and friends
    frames = layout.load_frames()
    if not frames:
        raise InputFileError(f"{layout.frames_json}: the run has no frames")
    frames = sorted(frames, key=lambda f: (f.t_s, f.frame_id))
    anchors, georef = _read_site(layout)
    return RunData(layout, tuple(frames), anchors, georef, _read_paths(layout, frames))


def _read_site(layout: RunLayout) -> tuple[dict[str, F64], dict[str, float] | None]:
    if not layout.site_json.is_file():
        return {}, None
    doc = layout.read_json(layout.site_json)
    try:
        names = doc.get("anchor_names") or {}
        anchors = {
            str(names.get(k, k)): np.asarray(v, dtype=float).reshape(3)
            for k, v in (doc.get("anchors_m") or {}).items()
        }
        georef = doc.get("georeference")
    except (AttributeError, TypeError, ValueError) as exc:
        raise InputFileError(f"{layout.site_json}: unreadable anchors ({exc})") from None
    return anchors, georef if isinstance(georef, dict) else None


def _read_paths(layout: RunLayout, frames: list[FrameRecord]) -> tuple[AgentPaths, ...]:
    doc: dict[str, Any] = {}
    if layout.trajectories_json.is_file():
        try:
            doc = layout.read_json(layout.trajectories_json).get("agents") or {}
        except (InputFileError, AttributeError) as exc:
            # The paths are context, not data an inspector edits: show the run without them.
            log.warning("%s: ignored (%s)", layout.trajectories_json, exc)
            doc = {}
    agents = sorted({f.agent for f in frames} | set(doc))
    out = []
    for agent in agents:
        mine = [f for f in frames if f.agent == agent]
        entry = doc.get(agent) or {}
        planned = _path(entry.get("planned"))
        estimated = _path(entry.get("estimated"))
        if estimated is None and mine:
            estimated = Path3D(np.array([f.centre_prior_m for f in mine]), np.array([f.t_s for f in mine]))
        reg = [f for f in mine if f.world_from_cam_refined is not None]
        refined = (
            Path3D(np.array([f.world_from_cam_refined[:3, 3] for f in reg]), np.array([f.t_s for f in reg]))
            if len(reg) >= 2
            else None
        )
        out.append(AgentPaths(agent, planned, estimated, refined))
    return tuple(out)


def _path(d: Any) -> Path3D | None:
    if not isinstance(d, dict) or not d.get("position_m"):
        return None
    p = np.asarray(d["position_m"], dtype=float).reshape(-1, 3)
    t = np.asarray(d["t_s"], dtype=float) if d.get("t_s") is not None else None
    return Path3D(p, t) if len(p) >= 2 else None


def load_display_model(layout: RunLayout, max_faces: int, max_points: int) -> DisplayModel:
    """The best model the run has for the browser: the web GLB, else the dense mesh (cut to at most
    `max_faces` by open3d's vertex clustering when larger), else the fused dense points, else the sparse SfM
    points (each thinned to `max_points` by a fixed stride)."""
    if layout.web_mesh.is_file():
        import trimesh

        try:
            glb = trimesh.load(layout.web_mesh, force="mesh")
            return DisplayModel("web_mesh", layout.web_mesh, np.asarray(glb.vertices), None, None, glb)
        except Exception as exc:  # a damaged GLB falls back to the PLY mesh
            log.warning("%s: unreadable (%s); using the PLY mesh", layout.web_mesh, exc)
    if layout.mesh_ply.is_file():
        return _mesh_model(layout.mesh_ply, max_faces)
    for kind, path in (("fused", layout.fused_ply), ("sparse", layout.points_ply)):
        if path.is_file():
            return _points_model(kind, path, max_points)  # type: ignore[arg-type]
    return DisplayModel("none", None)


def _mesh_model(path: Path, max_faces: int) -> DisplayModel:
    import open3d as o3d

    mesh = o3d.io.read_triangle_mesh(str(path))
    if len(mesh.triangles) == 0:
        raise InputFileError(f"{path}: no triangles")
    if len(mesh.triangles) > max_faces:
        mesh = _decimate(mesh, max_faces)
    colors = None
    if mesh.has_vertex_colors():
        colors = (np.clip(np.asarray(mesh.vertex_colors), 0.0, 1.0) * 255).astype(np.uint8)
    return DisplayModel(
        "mesh",
        path,
        np.asarray(mesh.vertices, dtype=float),
        np.asarray(mesh.triangles, dtype=np.int64),
        colors,
    )


def _decimate(mesh: Any, max_faces: int) -> Any:
    """Vertex clustering (seconds for millions of faces; quadric decimation takes minutes): a surface of area
    A crossed by cubes of side s gives about 2 A / s^2 triangles, so start there and coarsen until it fits."""
    import open3d as o3d

    voxel = float(np.sqrt(2.0 * mesh.get_surface_area() / max_faces))
    for _ in range(8):
        out = mesh.simplify_vertex_clustering(
            voxel_size=voxel, contraction=o3d.geometry.SimplificationContraction.Average
        )
        if len(out.triangles) <= max_faces:
            return out
        voxel *= 1.1 * float(np.sqrt(len(out.triangles) / max_faces))
    return out


def _points_model(kind: ModelKind, path: Path, max_points: int) -> DisplayModel:
    import open3d as o3d

    pc = o3d.io.read_point_cloud(str(path))
    pts = np.asarray(pc.points, dtype=float)
    if len(pts) == 0:
        raise InputFileError(f"{path}: no points")
    cols = (
        (np.clip(np.asarray(pc.colors), 0.0, 1.0) * 255).astype(np.uint8)
        if pc.has_colors()
        else np.full((len(pts), 3), 180, np.uint8)
    )
    step = max(1, int(np.ceil(len(pts) / max_points)))
    return DisplayModel(kind, path, pts[::step], None, cols[::step])


def load_structure(layout: RunLayout) -> tuple[F64, NDArray[np.int64]] | None:
    """The approximate structure model (vertices, faces), site frame, or None when the run has none."""
    if not layout.structure_ply.is_file():
        return None
    import trimesh

    try:
        m = trimesh.load(layout.structure_ply, force="mesh")
    except Exception as exc:  # trimesh raises many kinds; the model is optional context
        log.warning("%s: unreadable (%s)", layout.structure_ply, exc)
        return None
    return np.asarray(m.vertices, dtype=float), np.asarray(m.faces, dtype=np.int64)
