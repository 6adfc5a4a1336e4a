"""Slicing the structure: horizontal sections, their branches and the Ω-offset contours flown around them
(steps 1–3 of the planner's algorithm, flightsim.planning.planner)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import trimesh
from numpy.typing import NDArray
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from flightsim.planning.config import PlannerConfig, PlanningError
from flightsim.planning.plan import SliceInfo
from flightsim.world.structure import PART_NAMES, Structure

F64 = NDArray[np.float64]


def slice_spacing_m(cfg: PlannerConfig) -> float:
    """Δλ = (Ω/β)·tan(α/2)."""
    return cfg.safety_distance_m / cfg.overlap_beta * math.tan(math.radians(cfg.camera_aperture_deg) / 2.0)


def slice_heights_m(cfg: PlannerConfig) -> F64:
    """λ_i = z_start + i·Δλ while <= z_end, plus z_end itself when the last step would leave a gap."""
    dl = slice_spacing_m(cfg)
    span = cfg.z_end_m - cfg.z_start_m
    n = int(math.floor(span / dl + 1e-9))
    z = cfg.z_start_m + dl * np.arange(n + 1)
    if span - n * dl > 1e-3 * dl:
        z = np.append(z, cfg.z_end_m)
    return z


class Clearance:
    """3-D distance to the mesh (open3d) and segment checks."""

    def __init__(self, structure: Structure) -> None:
        self._scene = structure.raycasting_scene

    def distance(self, pts: F64) -> F64:
        import open3d as o3d

        q = o3d.core.Tensor(np.ascontiguousarray(pts, dtype=np.float32))
        return self._scene.compute_distance(q).numpy().astype(float)

    def bearing(self, pts: F64) -> F64:
        """Heading from each point to its closest point on the mesh."""
        d = self.closest(pts) - pts
        return np.arctan2(d[:, 1], d[:, 0])

    def closest(self, pts: F64) -> F64:
        import open3d as o3d

        q = o3d.core.Tensor(np.ascontiguousarray(pts, dtype=np.float32))
        return self._scene.compute_closest_points(q)["points"].numpy().astype(float)

    def segments_clear(self, a: F64, b: F64, min_dist: float) -> NDArray[np.bool_]:
        """For segments a[i] -> b[i] (M, 3): whether every point keeps `min_dist` from the mesh."""
        a, b = np.atleast_2d(a), np.atleast_2d(b)
        n = max(int(np.ceil(np.max(np.linalg.norm(b - a, axis=1)) / 0.25)), 2)
        u = np.linspace(0.0, 1.0, n + 1)
        pts = a[:, None, :] + u[None, :, None] * (b - a)[:, None, :]
        return self.distance(pts.reshape(-1, 3)).reshape(len(a), -1).min(axis=1) >= min_dist


@dataclass
class Group:
    """A path group of one slice: its branches' section points and its offset contour (internal)."""

    z: float
    points: F64  # (P, 2) section points of the member branches
    tree: cKDTree
    contour: F64  # (K, 2) CCW, at 3-D distance Ω from the mesh
    cum: F64  # (K+1,) arc length at each contour point, closed
    branches: list[int]
    parts: set[int]
    clr: Clearance

    @property
    def length(self) -> float:
        return float(self.cum[-1])

    @property
    def centroid(self) -> F64:
        return self.points.mean(axis=0)

    def at(self, s: F64) -> F64:
        """Contour points (M, 2) at arc lengths s (periodic)."""
        s = np.mod(np.asarray(s, dtype=float), self.length)
        closed = np.vstack([self.contour, self.contour[:1]])
        return np.column_stack([np.interp(s, self.cum, closed[:, 0]), np.interp(s, self.cum, closed[:, 1])])

    def s_of(self, xy: F64) -> float:
        """Arc length of the contour point nearest to xy."""
        return float(self.cum[int(np.argmin(np.linalg.norm(self.contour - xy, axis=1)))])

    def yaw_at(self, xy: F64) -> F64:
        """Heading from xy (M, 2), at the slice height, to the nearest point of the structure."""
        xy = np.atleast_2d(xy)
        return self.clr.bearing(np.column_stack([xy, np.full(len(xy), self.z)]))


@dataclass
class Slice:
    z: float
    info: SliceInfo
    groups: list[Group]


def _section_points(structure: Structure, z: float, spacing: float) -> tuple[F64, NDArray[np.int64]]:
    segs, faces = trimesh.intersections.mesh_plane(
        structure.mesh, plane_normal=[0.0, 0.0, 1.0], plane_origin=[0.0, 0.0, z], return_faces=True
    )
    if len(segs) == 0:
        return np.zeros((0, 2)), np.zeros(0, dtype=np.int64)
    a, b = segs[:, 0, :2], segs[:, 1, :2]
    k = np.maximum(np.ceil(np.linalg.norm(b - a, axis=1) / spacing).astype(int), 1)
    idx = np.repeat(np.arange(len(a)), k)
    offsets = np.concatenate([[0], np.cumsum(k)[:-1]])
    u = (np.arange(idx.size) - offsets[idx]) / k[idx]
    pts = a[idx] + u[:, None] * (b - a)[idx]
    return pts, structure.face_part[faces][idx]


def _components(points: F64, radius: float) -> tuple[int, NDArray[np.int64]]:
    pairs = cKDTree(points).query_pairs(radius, output_type="ndarray")
    n = len(points)
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
    return connected_components(graph, directed=False)


def _signed_area(ln: F64) -> float:
    return 0.5 * float(np.sum(ln[:-1, 0] * ln[1:, 1] - ln[1:, 0] * ln[:-1, 1]))


def _offset_contours(structure: Structure, z: float, clr: Clearance, cfg: PlannerConfig) -> list[F64]:
    """Outer closed curves of {d = Ω} in the plane z, d the 3-D distance to the mesh: CCW, resampled at
    the path spacing and projected onto the level set. Structure above or below the plane within Ω pushes
    the curve out, so the path keeps Ω in 3-D, not only from the slice's own section."""
    import contourpy
    from matplotlib.path import Path

    omega = cfg.safety_distance_m
    verts = np.asarray(structure.mesh.vertices)
    in_slab = verts[np.abs(verts[:, 2] - z) <= omega][:, :2]
    rims = [_section_points(structure, z + dz, 1.0)[0] for dz in (-omega, 0.0, omega)]
    near = np.vstack([in_slab, *rims])
    margin = omega + 4.0 * cfg.contour_grid_m
    lo, hi = near.min(axis=0) - margin, near.max(axis=0) + margin
    res = max(cfg.contour_grid_m, float(np.max(hi - lo)) / 600.0)  # bound the grid to ~600 x 600
    xs = np.arange(lo[0], hi[0] + res, res)
    ys = np.arange(lo[1], hi[1] + res, res)
    gx, gy = np.meshgrid(xs, ys)
    d = clr.distance(np.column_stack([gx.ravel(), gy.ravel(), np.full(gx.size, z)])).reshape(gx.shape)
    lines = contourpy.contour_generator(xs, ys, d).lines(omega)
    closed = [ln for ln in lines if len(ln) > 3 and np.allclose(ln[0], ln[-1])]
    if len(closed) < len([ln for ln in lines if len(ln) > 3]):
        raise PlanningError(f"the Ω offset at z = {z:.2f} m is not closed (grid too small)")
    # Holes (inside a large section, or pockets enclosed by merged branches) are not flown.
    outer = [
        ln
        for i, ln in enumerate(closed)
        if not any(j != i and Path(other).contains_point(ln[0]) for j, other in enumerate(closed))
    ]
    out = []
    for ln in outer:
        if _signed_area(ln) < 0:
            ln = ln[::-1]
        seg = np.linalg.norm(np.diff(ln, axis=0), axis=1)
        cum = np.concatenate([[0.0], np.cumsum(seg)])
        n = max(int(math.ceil(cum[-1] / cfg.path_point_spacing_m)), 16)
        s = np.arange(n) * cum[-1] / n
        q = np.column_stack([np.interp(s, cum, ln[:, 0]), np.interp(s, cum, ln[:, 1])])
        # Newton steps on d(q) = Ω in the plane; the gradient is the horizontal part of the unit vector
        # from the closest mesh point.
        for _ in range(4):
            q3 = np.column_stack([q, np.full(len(q), z)])
            diff = q3 - clr.closest(q3)
            dist = np.maximum(np.linalg.norm(diff, axis=1), 1e-9)
            g = diff[:, :2] / dist[:, None]
            g2 = np.maximum(np.sum(g * g, axis=1), 0.1)
            step = ((omega - dist) / g2)[:, None] * g
            lim = 2.0 * res
            norm = np.maximum(np.linalg.norm(step, axis=1), 1e-12)
            q = q + step * np.minimum(1.0, lim / norm)[:, None]
        out.append(q)
    return out


def _closed_cum(contour: F64) -> F64:
    closed = np.vstack([contour, contour[:1]])
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(closed, axis=0), axis=1))])


def build_slice(structure: Structure, z: float, cfg: PlannerConfig, clr: Clearance) -> Slice | None:
    from matplotlib.path import Path

    pts, part = _section_points(structure, z, cfg.slice_point_spacing_m)
    if len(pts) == 0:
        return None
    nb, lab = _components(pts, cfg.branch_gap_m)
    contours = _offset_contours(structure, z, clr, cfg)
    # A branch lies inside exactly one outer Ω curve; branches sharing one are a merged path group.
    # Curves holding no branch surround structure above/below the slice only: obstacles, not flown.
    inside = np.array([[Path(c).contains_point(pts[lab == b][0]) for c in contours] for b in range(nb)])
    if not inside.any(axis=1).all():
        raise PlanningError(f"slice z = {z:.2f} m: a branch lies outside every Ω offset curve")
    owner = inside.argmax(axis=1)
    used = sorted(set(owner.tolist()))
    group_of = np.array([used.index(o) for o in owner], dtype=np.int64)
    groups = []
    for gi, ci in enumerate(used):
        members = [b for b in range(nb) if group_of[b] == gi]
        mask = np.isin(lab, members)
        groups.append(
            Group(
                z=z,
                points=pts[mask],
                tree=cKDTree(pts[mask]),
                contour=contours[ci],
                cum=_closed_cum(contours[ci]),
                branches=members,
                parts={int(p) for p in np.unique(part[mask])},
                clr=clr,
            )
        )
    info = SliceInfo(
        z_m=float(z),
        n_branches=int(nb),
        branch_centroids_xy=np.array([pts[lab == b].mean(axis=0) for b in range(nb)]),
        branch_parts=tuple(
            tuple(PART_NAMES.get(int(p), str(int(p))) for p in np.unique(part[lab == b])) for b in range(nb)
        ),
        branch_group=group_of,
        contours_xy=tuple(g.contour for g in groups),
    )
    return Slice(z=float(z), info=info, groups=groups)


def slice_structure(structure: Structure, z_m: float, cfg: PlannerConfig) -> SliceInfo | None:
    """Branches and offset contours of one horizontal slice; None where the plane misses the structure."""
    s = build_slice(structure, z_m, cfg, Clearance(structure))
    return None if s is None else s.info
