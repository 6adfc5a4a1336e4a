"""Inspection coverage: the share of the inspected surface that the camera frames saw well enough.

A surface sample counts as seen by a frame when it projects inside the image of a pinhole camera, lies in
front of it within `max_distance_m`, its incidence angle (surface normal vs the ray to the camera) is at
most `max_incidence_deg`, its ground sample distance is at most `max_gsd_mm_per_px`, and the ray from the
camera centre reaches it without hitting the structure first (open3d ray casting on the structure mesh).
The report gives the area fraction seen by at least 1 and at least 2 frames, overall and per height band.

Units and frames: metres, site frame (z up). Camera poses are `world_from_cam` (4x4, or RigidTransform) of
an OpenCV camera (x right, y down, z forward); intrinsics in pixels with OpenCV's pixel-centre convention
(pixel (0, 0) centred at u = v = 0). GSD = 1000 · range / (f · cos(incidence)) mm per pixel,
f = sqrt(fx·fy): the size of one pixel's footprint across its stretched direction.

Surface samples come from `Structure.sample_surface` (area-uniform), restricted to the inspected parts and
height band; each sample stands for an equal share of the mesh area. Planned poses come from the planner's
references (attitude from differential flatness: thrust axis along a + g, heading from the yaw reference)
and the body→camera extrinsic; flown poses from the simulator's true states.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import TYPE_CHECKING, Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray

from aerial_common.config import spec
from aerial_common.frames import RigidTransform
from flightsim.interfaces import Reference
from flightsim.world.structure import Structure

if TYPE_CHECKING:
    from flightsim.planning.planner import MissionPlan

F64 = NDArray[np.float64]
GRAVITY_MPS2 = 9.80665

__all__ = [
    "CoverageConfig",
    "Intrinsics",
    "PinholeIntrinsics",
    "SurfaceSamples",
    "CoverageReport",
    "sample_inspected_surface",
    "compute_coverage",
    "camera_poses_from_reference",
    "camera_poses_from_states",
    "planned_camera_poses",
]


@dataclass(frozen=True)
class CoverageConfig:
    """Limits for a frame to count as having seen a surface point (defaults: the paper's 640x480 camera
    at Ω = 7–9 m)."""

    max_distance_m: float = spec(20.0, lo=0.1, hi=1000.0, doc="camera centre to surface point")
    max_incidence_deg: float = spec(60.0, lo=1.0, hi=90.0, doc="surface normal vs ray to the camera")
    max_gsd_mm_per_px: float = spec(30.0, lo=0.01, hi=10000.0, doc="ground sample distance on the surface")
    band_height_m: float = spec(1.0, lo=0.05, hi=100.0, doc="height of the bands of the per-height profile")
    surface_spacing_m: float = spec(0.2, lo=0.01, hi=5.0, doc="spacing of the surface samples")
    occlusion_tolerance_m: float = spec(
        0.02, lo=0.0, hi=1.0, doc="a ray hitting this close to the point reaches it"
    )


class Intrinsics(Protocol):
    """Any pinhole intrinsic with these attributes (pixels)."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int


@dataclass(frozen=True)
class PinholeIntrinsics:
    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    @staticmethod
    def from_vertical_fov(width: int, height: int, vfov_deg: float) -> PinholeIntrinsics:
        """Square pixels, principal point at the image centre (OpenCV convention)."""
        f = 0.5 * height / np.tan(np.deg2rad(vfov_deg) / 2.0)
        return PinholeIntrinsics(f, f, (width - 1) / 2.0, (height - 1) / 2.0, width, height)


@dataclass(frozen=True)
class SurfaceSamples:
    points_m: F64  # (N, 3)
    normals: F64  # (N, 3) unit
    parts: NDArray[np.int64]  # (N,)
    area_m2: F64  # (N,) area each sample stands for


def sample_inspected_surface(
    structure: Structure,
    spacing_m: float,
    rng: np.random.Generator,
    parts: Sequence[int] | None = None,
    z_range_m: tuple[float, float] | None = None,
) -> SurfaceSamples:
    """Area-uniform surface samples of the given parts (all if None) inside the height band."""
    pts, normals, part = structure.sample_surface(spacing_m, rng)
    weight = float(structure.mesh.area) / len(pts)
    keep = np.ones(len(pts), dtype=bool)
    if parts is not None:
        keep &= np.isin(part, np.asarray(parts))
    if z_range_m is not None:
        keep &= (pts[:, 2] >= z_range_m[0]) & (pts[:, 2] <= z_range_m[1])
    if not keep.any():
        raise ValueError("no surface sample lies on the selected parts inside the height band")
    return SurfaceSamples(
        pts[keep], normals[keep], part[keep].astype(np.int64), np.full(int(keep.sum()), weight)
    )


@dataclass(frozen=True)
class CoverageReport:
    n_frames: int
    n_samples: int
    area_m2: float
    fraction_seen_1: float  # area fraction seen by >= 1 frame
    fraction_seen_2: float  # area fraction seen by >= 2 frames
    median_views: float
    band_edges_m: F64  # (B+1,)
    band_area_m2: F64  # (B,)
    band_fraction_seen_1: F64  # (B,) nan where a band has no sample
    band_fraction_seen_2: F64  # (B,)
    views: NDArray[np.int64]  # (N,) frames that saw each sample (not in to_dict)
    limits: CoverageConfig

    def to_dict(self) -> dict:
        def clean(a: F64) -> list:
            return [None if not np.isfinite(v) else round(float(v), 6) for v in a]

        return {
            "n_frames": self.n_frames,
            "n_samples": self.n_samples,
            "area_m2": round(self.area_m2, 4),
            "fraction_seen_1": round(self.fraction_seen_1, 6),
            "fraction_seen_2": round(self.fraction_seen_2, 6),
            "median_views": float(self.median_views),
            "bands": {
                "edges_m": clean(self.band_edges_m),
                "area_m2": clean(self.band_area_m2),
                "fraction_seen_1": clean(self.band_fraction_seen_1),
                "fraction_seen_2": clean(self.band_fraction_seen_2),
            },
            "limits": asdict(self.limits),
        }


def _as_matrices(world_from_cam: ArrayLike | Sequence[RigidTransform]) -> F64:
    if (
        isinstance(world_from_cam, Sequence)
        and world_from_cam
        and isinstance(world_from_cam[0], RigidTransform)
    ):
        return np.stack([t.matrix() for t in world_from_cam])
    m = np.asarray(world_from_cam, dtype=float)
    if m.ndim == 2:
        m = m[None]
    if m.ndim != 3 or m.shape[1:] != (4, 4):
        raise ValueError(f"world_from_cam must be (M, 4, 4), got {m.shape}")
    return m


def compute_coverage(
    structure: Structure,
    world_from_cam: ArrayLike | Sequence[RigidTransform],
    intrinsics: Intrinsics,
    samples: SurfaceSamples,
    cfg: CoverageConfig,
    z_range_m: tuple[float, float] | None = None,
    chunk_pairs: int = 2_000_000,
) -> CoverageReport:
    """Views per surface sample from the given frames, and the area fractions seen by >= 1 and >= 2.

    Vectorised over frames in chunks of about `chunk_pairs` (frame, sample) pairs; the pairs that pass the
    geometric limits are ray cast in one batch per chunk to test line of sight."""
    import open3d as o3d

    poses = _as_matrices(world_from_cam)
    p = samples.points_m
    n = samples.normals / np.linalg.norm(samples.normals, axis=1, keepdims=True)
    f = float(np.sqrt(intrinsics.fx * intrinsics.fy))
    cos_max = np.cos(np.deg2rad(cfg.max_incidence_deg))
    scene = structure.raycasting_scene
    views = np.zeros(len(p), dtype=np.int64)
    step = max(1, chunk_pairs // max(len(p), 1))
    for k0 in range(0, len(poses), step):
        m = poses[k0 : k0 + step]
        centre = m[:, :3, 3]
        cam_from_world = np.transpose(m[:, :3, :3], (0, 2, 1))
        ray = p[None, :, :] - centre[:, None, :]  # (F, N, 3) camera -> point
        xc = np.einsum("fij,fnj->fni", cam_from_world, ray)
        depth = xc[..., 2]
        rng_m = np.linalg.norm(ray, axis=2)
        with np.errstate(divide="ignore", invalid="ignore"):
            u = intrinsics.fx * xc[..., 0] / depth + intrinsics.cx
            v = intrinsics.fy * xc[..., 1] / depth + intrinsics.cy
            # |cos| so that the normals' orientation does not matter; back faces are caught by the ray cast.
            cos_inc = np.abs(np.einsum("nj,fnj->fn", n, ray)) / rng_m
            gsd_mm = 1000.0 * rng_m / (f * cos_inc)
        ok = (
            (depth > 1e-6)
            & (u >= -0.5)
            & (u <= intrinsics.width - 0.5)
            & (v >= -0.5)
            & (v <= intrinsics.height - 0.5)
            & (rng_m <= cfg.max_distance_m)
            & (cos_inc >= cos_max)
            & (gsd_mm <= cfg.max_gsd_mm_per_px)
        )
        fi, pi = np.nonzero(ok)
        if len(fi) == 0:
            continue
        r = rng_m[fi, pi]
        rays = np.column_stack([centre[fi], ray[fi, pi] / r[:, None]]).astype(np.float32)
        t_hit = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
        seen = t_hit >= r - cfg.occlusion_tolerance_m
        views += np.bincount(pi[seen], minlength=len(p))
    w = samples.area_m2
    area = float(w.sum())
    z = p[:, 2]
    lo, hi = (float(z.min()), float(z.max())) if z_range_m is None else z_range_m
    nb = max(int(np.ceil((hi - lo) / cfg.band_height_m - 1e-9)), 1)
    edges = lo + cfg.band_height_m * np.arange(nb + 1)
    edges[-1] = max(edges[-1], hi)
    band = np.clip(np.searchsorted(edges, z, side="right") - 1, 0, nb - 1)
    band_area = np.bincount(band, weights=w, minlength=nb)
    with np.errstate(invalid="ignore", divide="ignore"):
        f1 = np.bincount(band, weights=w * (views >= 1), minlength=nb) / band_area
        f2 = np.bincount(band, weights=w * (views >= 2), minlength=nb) / band_area
    f1[band_area == 0] = np.nan
    f2[band_area == 0] = np.nan
    return CoverageReport(
        n_frames=len(poses),
        n_samples=len(p),
        area_m2=area,
        fraction_seen_1=float(np.sum(w * (views >= 1)) / area),
        fraction_seen_2=float(np.sum(w * (views >= 2)) / area),
        median_views=float(np.median(views)),
        band_edges_m=edges,
        band_area_m2=band_area,
        band_fraction_seen_1=f1,
        band_fraction_seen_2=f2,
        views=views,
        limits=cfg,
    )


def _world_from_body_flat(acceleration_mps2: F64, yaw_rad: F64) -> F64:
    """Attitude that produces the acceleration with heading yaw (differential flatness), (M, 3, 3)."""
    zb = acceleration_mps2 + np.array([0.0, 0.0, GRAVITY_MPS2])
    zb /= np.linalg.norm(zb, axis=1, keepdims=True)
    xc = np.column_stack([np.cos(yaw_rad), np.sin(yaw_rad), np.zeros_like(yaw_rad)])
    yb = np.cross(zb, xc)
    yb /= np.linalg.norm(yb, axis=1, keepdims=True)
    xb = np.cross(yb, zb)
    return np.stack([xb, yb, zb], axis=2)


def camera_poses_from_states(
    positions_m: ArrayLike, world_from_body: ArrayLike, body_from_cam: RigidTransform
) -> F64:
    """world_from_cam (M, 4, 4) from body positions (M, 3) and attitudes (M, 3, 3)."""
    pos = np.asarray(positions_m, dtype=float).reshape(-1, 3)
    rot = np.asarray(world_from_body, dtype=float).reshape(-1, 3, 3)
    bc = body_from_cam.matrix()
    out = np.zeros((len(pos), 4, 4))
    out[:, :3, :3] = rot @ bc[:3, :3]
    out[:, :3, 3] = pos + np.einsum("mij,j->mi", rot, bc[:3, 3])
    out[:, 3, 3] = 1.0
    return out


def camera_poses_from_reference(
    reference: Reference, body_from_cam: RigidTransform, times_s: ArrayLike
) -> F64:
    """Planned world_from_cam (M, 4, 4) along a reference at the given times."""
    ts = np.asarray(times_s, dtype=float)
    many = getattr(reference, "sample_many", None)
    if callable(many):
        s = many(ts)
        pos, acc, yaw = s.position_m, s.acceleration_mps2, s.yaw_rad
    else:
        pts = [reference.sample(float(t)) for t in ts]
        pos = np.array([q.position_m for q in pts])
        acc = np.array([q.acceleration_mps2 for q in pts])
        yaw = np.array([q.yaw_rad for q in pts])
    return camera_poses_from_states(pos, _world_from_body_flat(acc, yaw), body_from_cam)


def planned_camera_poses(
    plan: MissionPlan,
    body_from_cam: RigidTransform,
    rate_hz: float,
    labels: tuple[str, ...] | None = ("inspect",),
) -> F64:
    """All agents' planned camera poses at `rate_hz`, only during segments with these labels (None: all)."""
    poses = [
        camera_poses_from_reference(a.reference, body_from_cam, a.sample_times(rate_hz, labels))
        for a in plan.agents
    ]
    return np.concatenate(poses) if poses else np.zeros((0, 4, 4))
