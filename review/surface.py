"""Picking: where a click ray meets the reconstructed surface, or else the approximate structure model.

Two surfaces, both in the site frame (origin at UWB anchor A1, z up, metres):
- the reconstruction: the dense mesh (`RunLayout.mesh_ply`) when there is one, else the dense points
  (`fused_ply`) or, before any dense step, the sparse SfM points (`points_ply`);
- the approximate structure model attached to the log (`structure_ply`).

A pick on the reconstruction is "surface" confidence (centimetres); a pick on the structure model is
"approximate" (the model is only roughly where the real structure is, and a frame that SfM did not register
only has its UWB pose: decimetres). Meshes are ray cast with open3d's RaycastingScene (Embree BVH, built
once); a point cloud is picked as the front-most points inside a narrow cone around the ray (voxel-culled,
vectorised numpy), the hit placed where the ray crosses their tangent plane, its normal taken from the
cloud's normals or a PCA of the nearest points. Normals are unit vectors turned to face the ray's origin.

A ray that passes through a hole in the mesh can meet the mesh's far side; where the structure model is
nearer than the reconstruction's hit by more than `hole_tolerance_m`, the structure's hit is taken instead.

Pixels follow OpenCV (the centre of the top-left pixel at (0, 0)); a pixel's ray is undistorted with the
frame's K and dist (cv2.undistortPoints) and mapped through a 4x4 `world_from_cam` (camera x right, y down,
z forward): the frame's best pose (`Surface.pose_of`): SfM-refined when registered, else its UWB pose
corrected for the estimator's drift by its registered neighbours (`DriftCorrection`), else its UWB pose.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Literal

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial.transform import Rotation, Slerp

from aerial_common.config import spec
from aerial_common.errors import InputFileError, UserError
from aerial_common.run.frames import FrameRecord
from aerial_common.run.layout import RunLayout
from review.records import Confidence

log = logging.getLogger(__name__)
F64 = NDArray[np.float64]
Hit = Literal["mesh", "points", "structure"]
PoseKind = Literal["refined", "corrected", "prior"]


@dataclass(frozen=True)
class SurfaceConfig:
    cone_half_angle_deg: float = spec(
        0.25, lo=0.0, hi=5.0, doc="points pick: half-angle of the cone around the click ray"
    )
    point_radius_m: float | None = spec(
        None, lo=0.001, hi=5.0, doc="points pick: each point's catch radius; None: its local spacing"
    )
    point_radius_max_m: float = spec(0.2, lo=0.001, hi=5.0, doc="points pick: cap of the local spacing")
    voxel_m: float = spec(1.0, lo=0.05, hi=100.0, doc="points pick: cell of the culling grid")
    min_support: int = spec(2, lo=1, hi=64, doc="points pick: points needed in the front cluster")
    depth_window_m: float = spec(0.15, lo=0.0, hi=5.0, doc="points pick: depth of the front cluster")
    hole_tolerance_m: float = spec(
        0.75, lo=0.0, hi=50.0, doc="structure nearer than the reconstruction's hit by more: a hole there"
    )
    occlusion_tolerance_m: float = spec(
        0.10, lo=0.0, hi=5.0, doc="visible(): an occluder must be nearer than the point by this"
    )
    occlusion_tolerance_rel: float = spec(0.005, lo=0.0, hi=0.2, doc="... plus this fraction of the distance")
    normal_neighbours: int = spec(
        16, lo=3, hi=256, doc="points without normals: PCA over this many neighbours"
    )
    drift_max_gap_s: float = spec(
        6.0, lo=0.0, hi=600.0, doc="unregistered frames: correct the UWB pose between registered ones closer"
    )


@dataclass(frozen=True)
class Pick:
    """Where a ray met a surface: site-frame position (m), unit normal facing the ray's origin."""

    position_m: np.ndarray
    normal: np.ndarray
    confidence: Confidence
    distance_m: float  # from the ray's origin
    hit: Hit
    pose: PoseKind | None = None  # pick_pixel: which pose of the frame cast the ray (None: pick_ray)


@dataclass(frozen=True)
class TriangleMesh:
    """Vertices (N, 3) float64 site frame, triangles (M, 3) int64."""

    vertices_m: F64
    triangles: NDArray[np.int64]


class _MeshCaster:
    """An open3d RaycastingScene of one mesh, built once."""

    def __init__(self, mesh: TriangleMesh) -> None:
        import open3d as o3d

        v, f = np.asarray(mesh.vertices_m), np.asarray(mesh.triangles)
        if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3 or len(f) == 0:
            raise ValueError(f"a mesh needs (N, 3) vertices, (M > 0, 3) triangles: got {v.shape}, {f.shape}")
        if f.min() < 0 or f.max() >= len(v) or not np.all(np.isfinite(v)):
            raise ValueError("mesh triangles must index existing, finite vertices")
        self._o3d = o3d
        self.scene = o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(
            o3d.core.Tensor(np.ascontiguousarray(mesh.vertices_m, dtype=np.float32)),
            o3d.core.Tensor(np.ascontiguousarray(mesh.triangles, dtype=np.uint32)),
        )
        # Embree builds the BVH on the first query (seconds for a million triangles): do it now, not on the
        # inspector's first click.
        self.cast(np.zeros((1, 3)), np.array([[0.0, 0.0, 1.0]]))

    def cast(self, origins_m: F64, directions: F64) -> tuple[F64, F64]:
        """Hit distance (inf on a miss, in units of |direction|) and triangle normal for each ray."""
        rays = np.hstack([origins_m, directions]).astype(np.float32)
        out = self.scene.cast_rays(self._o3d.core.Tensor(rays))
        return out["t_hit"].numpy().astype(float), out["primitive_normals"].numpy().astype(float)


def _unit(v: ArrayLike, name: str) -> F64:
    a = np.asarray(v, dtype=float).reshape(3)
    n = float(np.linalg.norm(a))
    if not math.isfinite(n) or n < 1e-12:
        raise ValueError(f"{name} must be a finite non-zero 3-vector, got {a}")
    return a / n


def _facing(normal: F64, direction: F64) -> F64:
    n = normal / max(float(np.linalg.norm(normal)), 1e-12)
    return -n if float(n @ direction) > 0.0 else n


def pixel_ray(frame: FrameRecord, u_px: float, v_px: float, world_from_cam: ArrayLike) -> tuple[F64, F64]:
    """The site-frame ray (origin = camera centre, unit direction) through an (undistorted) pixel."""
    if frame.K is None:
        raise UserError(f"frame {frame.frame_id}: no camera calibration (K), cannot cast a pixel's ray")
    if not (math.isfinite(u_px) and math.isfinite(v_px)):
        raise ValueError(f"frame {frame.frame_id}: pixel ({u_px}, {v_px}) is not finite")
    pts = np.array([[[float(u_px), float(v_px)]]], dtype=np.float64)
    xy = cv2.undistortPoints(pts, frame.K, np.asarray(frame.dist, dtype=np.float64)).reshape(2)
    pose = np.asarray(world_from_cam, dtype=float)
    direction = pose[:3, :3] @ np.array([xy[0], xy[1], 1.0])
    return pose[:3, 3].copy(), direction / np.linalg.norm(direction)


def _read_mesh(path: Path) -> TriangleMesh:
    import open3d as o3d

    _check_ply(path)
    mesh = o3d.io.read_triangle_mesh(str(path))
    v = np.asarray(mesh.vertices, dtype=float)
    f = np.asarray(mesh.triangles, dtype=np.int64)
    if len(f) == 0 or not np.all(np.isfinite(v)):
        raise InputFileError(f"{path}: a mesh without triangles or with non-finite vertices (damaged?)")
    if f.min() < 0 or f.max() >= len(v):
        raise InputFileError(f"{path}: triangles refer to vertices that do not exist (damaged)")
    return TriangleMesh(v, f)


def _read_points(path: Path) -> tuple[F64, F64 | None]:
    import open3d as o3d

    _check_ply(path)
    pcd = o3d.io.read_point_cloud(str(path))
    pts = np.asarray(pcd.points, dtype=float)
    normals = np.asarray(pcd.normals, dtype=float) if pcd.has_normals() else None
    keep = np.all(np.isfinite(pts), axis=1)
    if normals is not None:
        keep &= np.all(np.isfinite(normals), axis=1) & (np.linalg.norm(normals, axis=1) > 1e-9)
        normals = normals[keep]
    return pts[keep], normals


def _check_ply(path: Path) -> None:
    # open3d only prints a warning and returns an empty geometry for a file it cannot parse.
    try:
        with path.open("rb") as f:
            magic = f.read(4)
    except OSError as exc:
        raise InputFileError(f"{path}: cannot read ({exc})") from None
    if magic != b"ply\n" and magic[:3] != b"ply":
        raise InputFileError(f"{path}: not a PLY file")


def _registered(frame: FrameRecord) -> bool:
    return frame.status == "registered" and frame.world_from_cam_refined is not None


class DriftCorrection:
    """Corrects the UWB pose of a frame SfM did not register with the offset between the refined and the UWB
    pose of its agent's registered frames just before and after it, interpolated in time (linear for the
    camera centre, slerp for the world-frame rotation). The UWB/IMU estimate drifts slowly, so the
    neighbours' offset is mostly this frame's too (docs/review.md has the figures). Only between two
    registered frames at most `max_gap_s` apart; elsewhere (a long unregistered stretch, the ends) the UWB
    pose stays.
    """

    def __init__(self, frames: Sequence[FrameRecord], max_gap_s: float) -> None:
        self.max_gap_s = float(max_gap_s)
        self._agents: dict[str, tuple[F64, Rotation, F64]] = {}
        by_agent: dict[str, list[FrameRecord]] = {}
        for f in frames:
            if _registered(f):
                by_agent.setdefault(f.agent, []).append(f)
        for agent, fs in by_agent.items():
            fs.sort(key=lambda f: f.t_s)
            t = np.array([f.t_s for f in fs])
            keep = np.r_[True, np.diff(t) > 0]  # slerp needs increasing times
            fs = [f for f, k in zip(fs, keep) if k]
            ref = np.stack([f.world_from_cam_refined for f in fs])
            pri = np.stack([f.world_from_cam_prior for f in fs])
            d_rot = Rotation.from_matrix(ref[:, :3, :3] @ np.transpose(pri[:, :3, :3], (0, 2, 1)))
            self._agents[agent] = (t[keep], d_rot, ref[:, :3, 3] - pri[:, :3, 3])

    def poses(self, frames: Sequence[FrameRecord]) -> tuple[NDArray[np.float64], list[PoseKind]]:
        """Each frame's best pose (N, 4, 4) and its kind: refined, corrected or prior."""
        out = np.stack([f.world_from_cam for f in frames]) if frames else np.zeros((0, 4, 4))
        kinds: list[PoseKind] = ["refined" if _registered(f) else "prior" for f in frames]
        todo: dict[str, list[int]] = {}
        for i, f in enumerate(frames):
            if kinds[i] == "prior" and f.agent in self._agents:
                todo.setdefault(f.agent, []).append(i)
        for agent, idx in todo.items():
            t, d_rot, d_pos = self._agents[agent]
            if len(t) < 2:
                continue
            tq = np.array([frames[i].t_s for i in idx])
            hi = np.searchsorted(t, tq, side="left")
            ok = (hi > 0) & (hi < len(t))
            hi_c = np.clip(hi, 1, len(t) - 1)
            lo_c = hi_c - 1
            ok &= (t[hi_c] - t[lo_c] <= self.max_gap_s) & (tq >= t[lo_c]) & (tq <= t[hi_c])
            if not ok.any():
                continue
            sel = np.flatnonzero(ok)
            tq_ok = tq[sel]
            rot = Slerp(t, d_rot)(tq_ok)
            a = ((tq_ok - t[lo_c[sel]]) / np.maximum(t[hi_c[sel]] - t[lo_c[sel]], 1e-12))[:, None]
            dp = (1 - a) * d_pos[lo_c[sel]] + a * d_pos[hi_c[sel]]
            rows = np.asarray(idx)[sel]
            prior = np.stack([frames[i].world_from_cam_prior for i in rows])
            out[rows, :3, :3] = rot.as_matrix() @ prior[:, :3, :3]
            out[rows, :3, 3] = prior[:, :3, 3] + dp
            for i in rows:
                kinds[i] = "corrected"
        return out, kinds


class _PointPicker:
    """Picks a point cloud along a ray. Points are bucketed in a voxel grid; a ray first culls the voxels
    (vectorised bounding-sphere test against the cone), then tests the points of the voxels it passes.

    Each point catches rays within its local spacing, estimated from its voxel's count (a surface of density
    rho puts about rho * voxel^2 points in a voxel; the 4th neighbour lies about 1.13 / sqrt(rho) away), so a
    ray between samples still meets the surface; clouds mix a dense structure with a sparse background, and
    isolated points get the cap. The hit is the front-most cluster of `min_support` points within
    `depth_window_m` (a lone point in front, triangulation noise, is skipped), placed where the ray crosses
    the cluster's tangent plane (centroid, normal: the cloud's normals, else a PCA of the nearest points when
    they are planar), else at the cluster's median depth.
    """

    def __init__(self, pts: F64, normals: F64 | None, cfg: SurfaceConfig) -> None:
        self.cfg = cfg
        c = cfg.voxel_m
        keys = np.floor(pts / c).astype(np.int64)
        keys -= keys.min(axis=0)
        span = keys.max(axis=0) + 1
        flat = (keys[:, 0] * span[1] + keys[:, 1]) * span[2] + keys[:, 2]
        order = np.argsort(flat, kind="stable")
        flat = flat[order]
        first = np.flatnonzero(np.r_[True, flat[1:] != flat[:-1]])
        counts = np.diff(np.r_[first, len(flat)])
        self.pts = pts[order]
        self.pts32 = self.pts.astype(np.float32)
        self.normals = None if normals is None else normals.reshape(-1, 3)[order]
        self.start, self.count = first, counts
        per_point_count = np.repeat(counts, counts)
        if cfg.point_radius_m is not None:
            self.radius = np.full(len(pts), cfg.point_radius_m, dtype=np.float32)
        else:
            spacing = 1.13 * c / np.sqrt(per_point_count)
            self.radius = np.clip(spacing, 0.002, cfg.point_radius_max_m).astype(np.float32)
        self.centres = np.add.reduceat(self.pts, first, axis=0) / counts[:, None]
        spread = np.linalg.norm(self.pts - np.repeat(self.centres, counts, axis=0), axis=1)
        self.vox_radius = np.maximum.reduceat(spread + self.radius, first)

    def pick(self, o: F64, d: F64) -> Pick | None:
        cfg = self.cfg
        slope = math.tan(math.radians(cfg.cone_half_angle_deg))
        rel = self.centres - o
        tv = rel @ d
        perp2 = np.einsum("ij,ij->i", rel, rel) - tv * tv
        reach = self.vox_radius + np.maximum(tv + self.vox_radius, 0.0) * slope
        vox = np.flatnonzero((tv > -self.vox_radius) & (perp2 <= reach * reach))
        if vox.size == 0:
            return None
        n = self.count[vox]
        idx = np.repeat(self.start[vox] - (np.cumsum(n) - n), n) + np.arange(int(n.sum()))
        rel = self.pts32[idx] - o.astype(np.float32)
        t = rel @ d.astype(np.float32)
        perp2 = np.einsum("ij,ij->i", rel, rel) - t * t
        radius = self.radius[idx] + np.maximum(t, 0.0) * np.float32(slope)
        inside = np.flatnonzero((t > 0.0) & (perp2 <= radius * radius))
        if inside.size < cfg.min_support:
            return None
        inside = inside[np.argsort(t[inside])]
        ti = t[inside]
        ends = np.searchsorted(ti, ti + cfg.depth_window_m, side="right")
        supported = np.flatnonzero(ends - np.arange(len(ti)) >= cfg.min_support)
        if supported.size == 0:
            return None
        k0 = int(supported[0])
        front = idx[inside[k0 : ends[k0]]]
        depth = float(np.median(t[inside[k0 : ends[k0]]]))
        pos = o + depth * d
        planar = False
        if self.normals is not None:
            nf = self.normals[front]
            normal = np.sum(np.where((nf @ d)[:, None] > 0.0, -nf, nf), axis=0)
        else:
            # PCA of the nearest points gathered along the ray (those within a voxel of it).
            near = self.pts[idx]
            k = min(cfg.normal_neighbours, len(near))
            nb = near[np.argpartition(np.linalg.norm(near - pos, axis=1), k - 1)[:k]]
            normal, planar = -d, False
            if len(nb) >= 3:
                _, sv, vt = np.linalg.svd(nb - nb.mean(axis=0), full_matrices=False)
                normal, planar = vt[-1], bool(sv[2] < 0.3 * sv[1])
        normal = _facing(normal, d)
        # The cluster's points lie on the surface but spread along the ray where it meets the surface at an
        # angle (and the depth window truncates them): the ray's crossing of their tangent plane is the hit.
        cos_in = float(-(normal @ d))
        if cos_in > 0.2 and (self.normals is not None or planar):
            t_plane = float((self.pts[front].mean(axis=0) - o) @ normal) / -cos_in
            if abs(t_plane - depth) <= cfg.depth_window_m:
                depth = t_plane
                pos = o + depth * d
        return Pick(pos, normal, "surface", depth, "points")


class Surface:
    """The pickable surfaces of a run. Build once (`from_run`), then pick from any thread."""

    def __init__(
        self,
        mesh: TriangleMesh | None = None,
        points_m: ArrayLike | None = None,
        point_normals: ArrayLike | None = None,
        structure: TriangleMesh | None = None,
        config: SurfaceConfig | None = None,
        frames: Sequence[FrameRecord] | None = None,
    ) -> None:
        self.config = config or SurfaceConfig()
        # Built from the run's frames table: corrects the UWB poses of frames SfM did not register.
        self.drift: DriftCorrection | None = None
        if frames is not None and self.config.drift_max_gap_s > 0:
            self.drift = DriftCorrection(frames, self.config.drift_max_gap_s)
        self.mesh = mesh
        self.structure = structure
        self._mesh = _MeshCaster(mesh) if mesh is not None else None
        self._structure = _MeshCaster(structure) if structure is not None else None
        self.points_m: F64 | None = None
        self._points: _PointPicker | None = None
        if mesh is None and points_m is not None:
            pts = np.asarray(points_m, dtype=float).reshape(-1, 3)
            if len(pts) > 0:
                self._set_points(pts, point_normals)

    def _set_points(self, pts: F64, normals: ArrayLike | None) -> None:
        self.points_m = pts
        self._points = _PointPicker(pts, None if normals is None else np.asarray(normals, float), self.config)

    @staticmethod
    def from_run(layout: RunLayout, config: SurfaceConfig | None = None) -> Surface:
        """The run's reconstruction (mesh, else dense points, else sparse points) and structure model; any of
        them may be missing. InputFileError for a file that is there but unreadable."""
        mesh = points = normals = None
        if layout.mesh_ply.is_file():
            mesh = _read_mesh(layout.mesh_ply)
        else:
            for path in (layout.fused_ply, layout.points_ply):
                if path.is_file():
                    points, normals = _read_points(path)
                    if len(points):
                        break
                    log.warning("%s: no points", path)
        structure = _read_mesh(layout.structure_ply) if layout.structure_ply.is_file() else None
        frames = layout.load_frames() if layout.frames_json.is_file() else None
        return Surface(
            mesh=mesh,
            points_m=points,
            point_normals=normals,
            structure=structure,
            config=config,
            frames=frames,
        )

    # --------------------------------------------------------------------------- what is there
    @property
    def has_mesh(self) -> bool:
        return self._mesh is not None

    @property
    def has_points(self) -> bool:
        return self.points_m is not None

    @property
    def has_reconstruction(self) -> bool:
        return self.has_mesh or self.has_points

    @property
    def has_structure(self) -> bool:
        return self._structure is not None

    # --------------------------------------------------------------------------- frame poses
    def pose_of(self, frame: FrameRecord) -> tuple[F64, PoseKind]:
        """The best pose of a frame: SfM-refined, else drift-corrected UWB, else UWB prior (4x4, site)."""
        poses, kinds = self.poses_of([frame])
        return poses[0], kinds[0]

    def poses_of(self, frames: Sequence[FrameRecord]) -> tuple[NDArray[np.float64], list[PoseKind]]:
        """`pose_of` for many frames at once: (N, 4, 4) poses and their kinds."""
        if self.drift is not None:
            return self.drift.poses(frames)
        kinds: list[PoseKind] = ["refined" if _registered(f) else "prior" for f in frames]
        if not frames:
            return np.zeros((0, 4, 4)), kinds
        return np.stack([f.world_from_cam for f in frames]), kinds

    # --------------------------------------------------------------------------- picking
    def pick_ray(self, origin_m: ArrayLike, direction: ArrayLike) -> Pick | None:
        """The reconstruction's hit ("surface"), else the structure model's ("approximate"), else None."""
        o = np.asarray(origin_m, dtype=float).reshape(3)
        d = _unit(direction, "direction")
        return self._pick(o, d, reconstructed=True, structure=True)

    def pick_pixel(self, frame: FrameRecord, u_px: float, v_px: float) -> Pick | None:
        """The site-frame point under pixel (u, v) of a frame.

        A registered frame (SfM-refined pose) whose ray meets the reconstruction gives a "surface" pick; where
        it does not (a hole), the refined ray meets the structure model, "approximate". A frame SfM did not
        register gives an "approximate" pick: with a drift-corrected pose (`DriftCorrection`, registered
        frames of its agent shortly before and after) its ray is cast like a registered one's; with only
        its UWB prior pose, into the structure model (or, without one, into the reconstruction).
        """
        pose, kind = self.pose_of(frame)
        o, d = pixel_ray(frame, u_px, v_px, pose)
        # A raw UWB ray goes to the structure model (the reconstruction would only feign precision).
        reconstructed = kind != "prior" or not self.has_structure
        hit = self._pick(o, d, reconstructed=reconstructed, structure=True)
        if hit is None:
            return None
        # Only an SfM-verified pose on the reconstruction is "surface"; anything through a UWB pose is not.
        return replace(hit, pose=kind, confidence=hit.confidence if kind == "refined" else "approximate")

    def _pick(self, o: F64, d: F64, *, reconstructed: bool, structure: bool) -> Pick | None:
        rec: Pick | None = None
        if reconstructed and self._mesh is not None:
            t, n = self._mesh.cast(o[None], d[None])
            if math.isfinite(t[0]):
                rec = Pick(o + t[0] * d, _facing(n[0], d), "surface", float(t[0]), "mesh")
        elif reconstructed and self.points_m is not None:
            rec = self._points.pick(o, d)
        st: Pick | None = None
        if structure and self._structure is not None:
            t, n = self._structure.cast(o[None], d[None])
            if math.isfinite(t[0]):
                st = Pick(o + t[0] * d, _facing(n[0], d), "approximate", float(t[0]), "structure")
        if rec is not None and (st is None or st.distance_m >= rec.distance_m - self.config.hole_tolerance_m):
            return rec
        return st

    # --------------------------------------------------------------------------- line of sight
    def visible(self, point_m: ArrayLike, from_m: ArrayLike) -> bool:
        """True when nothing (reconstructed mesh, else structure model) lies between the two points."""
        return bool(self.visible_from(point_m, np.asarray(from_m, dtype=float).reshape(1, 3))[0])

    def visible_from(self, point_m: ArrayLike, origins_m: ArrayLike) -> NDArray[np.bool_]:
        """`visible` for one point seen from many origins (N, 3): one batched ray cast.

        The occluder is the mesh when there is one, else the structure model (a point cloud hides nothing
        reliably); with neither, everything is visible. A surface hit within the tolerance of the point
        itself (the surface the point lies on) does not occlude it.
        """
        p = np.asarray(point_m, dtype=float).reshape(3)
        origins = np.asarray(origins_m, dtype=float).reshape(-1, 3)
        caster = self._mesh or self._structure
        if caster is None or len(origins) == 0:
            return np.ones(len(origins), dtype=bool)
        seg = p - origins
        dist = np.linalg.norm(seg, axis=1)
        t, _ = caster.cast(origins, seg)  # in units of the segment length: the point is at t = 1
        tol = self.config.occlusion_tolerance_m + self.config.occlusion_tolerance_rel * dist
        return ~(np.isfinite(t) & (t * dist < dist - tol))
