"""Cooperative coverage path planner (C-CPP) of the paper (Mansouri et al. 2018, as flown at the turbine).

Units: metres, seconds, radians; site frame (z up). Yaw is the heading of body x, CCW from +x; the camera
looks along body x (tilt set by the camera extrinsic, not here).

Algorithm (docs/planner.md has the full account and the figures of the paper's two missions):
1. Slice the structure by horizontal planes λ_i = z_start + i·Δλ, Δλ = (Ω/β)·tan(α/2), up to z_end; a last,
   shorter step lands on z_end when the band is not a multiple of Δλ. The structure point set S ∩ λ_i is
   the mesh's exact cross-section (trimesh) sampled every `slice_point_spacing_m`.
2. Branches: connected components of the slice points at the distance `branch_gap_m` (scipy).
3. Offset by Ω: the path around a slice is the outer Ω level set, in the slice plane, of the 3-D distance
   to the mesh (open3d distance queries on a grid, contourpy, then Newton steps onto the exact level
   set). For a vertical prism this is the Minkowski sum of the section with a disc of radius Ω (exact
   for non-convex sections too, no hull); structure just above or below the plane (a blade tip, the
   nacelle) pushes the curve out, so Ω holds in 3-D. Branches whose offsets intersect share one outer
   curve: they are merged into one path group; the raw branch count is still reported.
4. Groups are linked from slice to slice into columns (a tower, a blade...). One column and n agents:
   the contour of every slice is cut into n arcs of equal length; agent k flies arc k at every slice,
   climbing Δλ at the arc ends and alternating direction (boustrophedon), so agents stay mirrored on
   opposite sides. Several columns: whole columns go to agents, balanced by flight time (agents spread
   over columns by largest remaining work per agent, or LPT bins of columns when there are fewer agents).
5. Each agent: vertical take-off at its home, transit at the first slice's height, a hold at the first
   inspection point (agents sharing a column start together), inspection, transit back, vertical landing.
   Transit legs are straight where they keep `transit_clearance_ratio`·Ω from the mesh, otherwise they
   follow the offset contour until the straight line is clear. Yaw faces the nearest structure point.
6. The knots are timed at the leg speeds and smoothed into a C2 `SmoothTrajectory`
   (flightsim/planning/trajectory.py).
7. Flight time is checked against the budget: over it, a PlanningError says how many agents would be
   needed, unless `auto_reassign`, which adds agents and records it in `MissionPlan.notes`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np
import trimesh
from numpy.typing import NDArray
from scipy.optimize import linear_sum_assignment
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from aerial_common.config import spec
from aerial_common.errors import ConfigError, UserError
from flightsim.planning.trajectory import SmoothTrajectory
from flightsim.world.structure import PART_NAMES, Structure

F64 = NDArray[np.float64]

__all__ = [
    "PlannerConfig",
    "PlanningError",
    "SliceInfo",
    "Segment",
    "AgentPlan",
    "MissionPlan",
    "slice_spacing_m",
    "slice_heights_m",
    "slice_structure",
    "plan_mission",
    "agent_separation_m",
    "min_agent_separation_m",
]

LABELS = ("takeoff", "transit", "inspect", "landing")


class PlanningError(UserError):
    """The mission cannot be planned as configured (over budget, unsafe home, nothing to inspect...)."""


@dataclass(frozen=True)
class PlannerConfig:
    """C-CPP settings. Defaults: the paper's tower mission (2 agents, Ω 7 m, 1 m/s, 8 → 24 m)."""

    safety_distance_m: float = spec(7.0, lo=0.5, hi=100.0, doc="Ω: offset of the path from the surface")
    speed_mps: float = spec(1.0, lo=0.05, hi=10.0, doc="inspection speed (contours and slice climbs)")
    z_start_m: float = spec(8.0, lo=0.0, hi=1000.0, doc="first slice height")
    z_end_m: float = spec(24.0, lo=0.0, hi=1000.0, doc="last slice height")
    n_agents: int = spec(2, lo=1, hi=32)
    overlap_beta: float = spec(
        1.0, lo=1.0, hi=50.0, doc="β >= 1 in Δλ = (Ω/β)·tan(α/2); vertical image overlap is 1 − 1/(2β)"
    )
    camera_aperture_deg: float = spec(60.0, lo=1.0, hi=179.0, doc="α: the camera's vertical field of view")
    camera_max_range_m: float = spec(20.0, lo=0.5, hi=500.0, doc="r_max: farthest useful range; Ω < r_max")
    flight_time_budget_s: float = spec(600.0, lo=10.0, hi=36000.0, doc="per agent (cold weather: ~300 s)")
    auto_reassign: bool = spec(False, doc="over budget: add agents instead of failing")
    max_agents: int = spec(8, lo=1, hi=32, doc="upper bound when searching for enough agents")
    transit_speed_mps: float = spec(2.0, lo=0.1, hi=20.0)
    takeoff_speed_mps: float = spec(1.0, lo=0.1, hi=10.0, doc="vertical climb at take-off")
    landing_speed_mps: float = spec(0.7, lo=0.1, hi=10.0, doc="vertical descent at landing")
    max_accel_mps2: float = spec(1.0, lo=0.1, hi=10.0, doc="sets the smoothing windows of the reference")
    max_yaw_rate_degps: float = spec(30.0, lo=1.0, hi=360.0)
    settle_s: float = spec(1.0, lo=0.0, hi=60.0, doc="hold at the first inspection point")
    homes: tuple[tuple[float, float], ...] = spec(
        ((-1.0, -12.5), (27.0, 15.5)),
        doc="per-agent home xy on the ground (site frame), clear of the rotor plane; extra agents: on a ring",
    )
    slice_point_spacing_m: float = spec(0.05, lo=0.005, hi=2.0, doc="spacing of the slice's section points")
    branch_gap_m: float = spec(0.5, lo=0.01, hi=20.0, doc="section points closer than this: one branch")
    path_point_spacing_m: float = spec(0.25, lo=0.02, hi=5.0, doc="spacing of the path knots on contours")
    contour_grid_m: float = spec(0.2, lo=0.01, hi=2.0, doc="grid of the distance field (then refined)")
    transit_clearance_ratio: float = spec(0.95, lo=0.1, hi=1.0, doc="transit legs keep this·Ω from the mesh")

    def validate(self) -> None:
        if self.safety_distance_m >= self.camera_max_range_m:
            raise ValueError(
                f"safety_distance_m = {self.safety_distance_m:g} must be below camera_max_range_m = "
                f"{self.camera_max_range_m:g} (the camera must reach the surface)"
            )
        if self.z_end_m < self.z_start_m:
            raise ValueError(f"z_end_m = {self.z_end_m:g} must not be below z_start_m = {self.z_start_m:g}")
        if self.max_agents < self.n_agents:
            raise ValueError(f"max_agents = {self.max_agents} must be at least n_agents = {self.n_agents}")


# ----------------------------------------------------------------------------------------------- results


@dataclass(frozen=True)
class SliceInfo:
    """One slice λ_i: its raw branches and the closed offset contours (path groups) flown around them."""

    z_m: float
    n_branches: int  # raw branch count (before merging)
    branch_centroids_xy: F64  # (m, 2)
    branch_parts: tuple[tuple[str, ...], ...]  # structure parts in each branch
    branch_group: NDArray[np.int64]  # (m,) index of the path group of each branch
    contours_xy: tuple[F64, ...]  # per group: (K, 2) closed contour at Ω, CCW, first point not repeated

    @property
    def n_groups(self) -> int:
        return len(self.contours_xy)


@dataclass(frozen=True)
class Segment:
    label: str  # one of LABELS
    t_start_s: float
    t_end_s: float


@dataclass(frozen=True)
class AgentPlan:
    name: str  # "agent1", ...
    home_xy_m: tuple[float, float]
    reference: SmoothTrajectory
    waypoints_m: F64  # (N, 3) knots of the raw path (the reference rounds its corners)
    waypoint_t_s: F64  # (N,) when the reference passes each knot (trajectory time)
    yaw_rad: F64  # (N,) unwrapped, rate-limited yaw at the knots
    labels: tuple[str, ...]  # (N,) label of the leg that starts at each knot (last: "landing")
    segments: tuple[Segment, ...]  # contiguous labelled time intervals covering [0, flight_time_s]
    flight_time_s: float
    inspection_time_s: float
    min_clearance_m: float  # closest approach of the reference to the mesh (3-D)
    work: str  # what it inspects, e.g. "column 1 (tower), arc 1 of 2"

    def label_at(self, t_s: float | F64) -> NDArray[np.str_]:
        starts = np.array([s.t_start_s for s in self.segments])
        idx = np.clip(np.searchsorted(starts, np.asarray(t_s, dtype=float), side="right") - 1, 0, None)
        return np.array([s.label for s in self.segments])[idx]

    def sample_times(self, rate_hz: float, labels: tuple[str, ...] | None = None) -> F64:
        """Times at `rate_hz` over the flight, optionally only inside segments with these labels."""
        ts = np.arange(0.0, self.flight_time_s, 1.0 / rate_hz)
        if labels is None:
            return ts
        return ts[np.isin(self.label_at(ts), labels)]


@dataclass(frozen=True)
class MissionPlan:
    config: PlannerConfig  # as planned (n_agents reflects any automatic re-assignment)
    slice_spacing_m: float  # Δλ
    slices: tuple[SliceInfo, ...]
    agents: tuple[AgentPlan, ...]
    notes: tuple[str, ...]
    inspected_parts: tuple[int, ...]  # structure part ids cut by the slices
    z_band_m: tuple[float, float]

    @property
    def duration_s(self) -> float:
        return max(a.flight_time_s for a in self.agents)

    def summary(self) -> dict:
        """JSON-serialisable digest (for reports and docs)."""
        return {
            "slice_spacing_m": self.slice_spacing_m,
            "slices": [
                {"z_m": s.z_m, "branches": s.n_branches, "groups": s.n_groups, "parts": list(s.branch_parts)}
                for s in self.slices
            ],
            "agents": [
                {
                    "name": a.name,
                    "work": a.work,
                    "flight_time_s": round(a.flight_time_s, 2),
                    "inspection_time_s": round(a.inspection_time_s, 2),
                    "min_clearance_m": round(a.min_clearance_m, 3),
                }
                for a in self.agents
            ],
            "mission_duration_s": round(self.duration_s, 2),
            "notes": list(self.notes),
        }


# ------------------------------------------------------------------------------------------ slicing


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


class _Clearance:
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
class _Group:
    """A path group of one slice: its branches' section points and its offset contour (internal)."""

    z: float
    points: F64  # (P, 2) section points of the member branches
    tree: cKDTree
    contour: F64  # (K, 2) CCW, at 3-D distance Ω from the mesh
    cum: F64  # (K+1,) arc length at each contour point, closed
    branches: list[int]
    parts: set[int]
    clr: _Clearance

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
class _Slice:
    z: float
    info: SliceInfo
    groups: list[_Group]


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


def _offset_contours(structure: Structure, z: float, clr: _Clearance, cfg: PlannerConfig) -> list[F64]:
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


def _slice(structure: Structure, z: float, cfg: PlannerConfig, clr: _Clearance) -> _Slice | None:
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
            _Group(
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
    return _Slice(z=float(z), info=info, groups=groups)


def slice_structure(structure: Structure, z_m: float, cfg: PlannerConfig) -> SliceInfo | None:
    """Branches and offset contours of one horizontal slice; None where the plane misses the structure."""
    s = _slice(structure, z_m, cfg, _Clearance(structure))
    return None if s is None else s.info


# ------------------------------------------------------------------------------------------- columns


@dataclass
class _Column:
    entries: list[tuple[int, int]] = field(default_factory=list)  # (slice index, group index), bottom up


def _link_columns(slices: list[_Slice], omega: float) -> list[_Column]:
    """Chain each slice's groups to the group of the slice below that it continues: the nearest one whose
    section comes within 2Ω (their offset regions overlap in plan view)."""
    columns: list[_Column] = []
    open_cols: list[int] = []
    for si, sl in enumerate(slices):
        cand = []
        for ci in open_cols:
            psi, pgi = columns[ci].entries[-1]
            if psi != si - 1:
                continue
            below = slices[psi].groups[pgi]
            for gi, g in enumerate(sl.groups):
                d = float(below.tree.query(g.points, k=1)[0].min())
                if d < 2.0 * omega:
                    cand.append((d, ci, gi))
        used_c, used_g = set(), set()
        for _, ci, gi in sorted(cand):
            if ci in used_c or gi in used_g:
                continue
            columns[ci].entries.append((si, gi))
            used_c.add(ci)
            used_g.add(gi)
        for gi in range(len(sl.groups)):
            if gi not in used_g:
                columns.append(_Column([(si, gi)]))
        open_cols = [ci for ci, c in enumerate(columns) if c.entries[-1][0] == si]
    return columns


def _column_time(col: _Column, slices: list[_Slice], cfg: PlannerConfig) -> float:
    """Inspection time of a whole column for one agent: every contour plus the climbs."""
    groups = [slices[si].groups[gi] for si, gi in col.entries]
    climb = sum(abs(b.z - a.z) for a, b in zip(groups[:-1], groups[1:]))
    return (sum(g.length for g in groups) + climb) / cfg.speed_mps


def _column_name(col: _Column, slices: list[_Slice]) -> str:
    parts = set().union(*(slices[si].groups[gi].parts for si, gi in col.entries))
    return "+".join(PART_NAMES.get(p, str(p)) for p in sorted(parts))


# ----------------------------------------------------------------------------------------- geometry


def _line(a: F64, b: F64, step: float) -> F64:
    """Points from a (excluded) to b (included) every <= step."""
    n = max(int(np.ceil(np.linalg.norm(b - a) / step)), 1)
    u = np.arange(1, n + 1) / n
    return a + u[:, None] * (b - a)


def _walk_until_clear(
    group: _Group, s0: float, sense: int, target: F64, clr: _Clearance, min_dist: float
) -> F64 | None:
    """Arc-length positions from s0 along the contour (direction `sense`) up to the first contour point
    from which the straight line to `target` (3-D) is clear; None if there is none."""
    z = group.z
    steps = np.arange(0.0, group.length, 0.5)
    cand = group.at(s0 + sense * steps)
    a = np.column_stack([cand, np.full(len(cand), z)])
    ok = clr.segments_clear(a, np.repeat(target[None], len(a), axis=0), min_dist)
    if not ok.any():
        return None
    end = steps[int(np.argmax(ok))]
    n = max(int(np.ceil(end / 0.25)), 1)
    return s0 + sense * np.linspace(0.0, end, n + 1)


# -------------------------------------------------------------------------------------- agent paths


@dataclass
class _Knots:
    """Raw path under construction: knots with the label and speed of the leg arriving at each."""

    p: list[F64] = field(default_factory=list)
    yaw: list[float] = field(default_factory=list)
    label: list[str] = field(default_factory=list)  # label of the leg arriving at the knot
    dt: list[float] = field(default_factory=list)  # duration of the leg arriving at the knot

    def start(self, p: F64, yaw: float, label: str) -> None:
        self.p, self.yaw, self.label, self.dt = [np.asarray(p, float)], [float(yaw)], [label], [0.0]

    def go(self, pts: F64, yaws: F64, speed: float, label: str) -> None:
        for q, y in zip(np.atleast_2d(pts), np.atleast_1d(yaws)):
            d = float(np.linalg.norm(q - self.p[-1]))
            if d < 1e-6:
                continue
            self.p.append(np.asarray(q, float))
            self.yaw.append(float(y))
            self.label.append(label)
            self.dt.append(d / speed)

    def hold(self, duration: float, label: str, yaw: float | None = None) -> None:
        if duration <= 1e-6:
            return
        self.p.append(self.p[-1].copy())
        self.yaw.append(self.yaw[-1] if yaw is None else float(yaw))
        self.label.append(label)
        self.dt.append(duration)

    @property
    def t_end(self) -> float:
        return float(np.sum(self.dt))

    @property
    def here(self) -> F64:
        return self.p[-1]


@dataclass
class _Work:
    """One agent's assignment: a sequence of (column, arc index, arc count)."""

    items: list[tuple[int, int, int]]


def _arc_starts(col: _Column, slices: list[_Slice], s0_first: float, order: list[int]) -> dict[int, float]:
    """Arc-start arc length per column entry, propagated slice to slice (nearest point) in flight order
    so that the climbs at the arc ends stay vertical."""
    out = {}
    prev_xy = None
    for e in order:
        si, gi = col.entries[e]
        g = slices[si].groups[gi]
        out[e] = s0_first if prev_xy is None else g.s_of(prev_xy)
        prev_xy = g.at(np.array([out[e]]))[0]
    return out


def _fly_column(
    kn: _Knots,
    col: _Column,
    slices: list[_Slice],
    arc: int,
    n_arcs: int,
    starts: dict[int, float],
    order: list[int],
    cfg: PlannerConfig,
) -> tuple[_Group, float, int]:
    """Append the boustrophedon passes of one arc of a column; returns (last group, last s, last sense)."""
    v = cfg.speed_mps
    ds = cfg.path_point_spacing_m
    g = None
    s_end, sense = 0.0, 1
    for m, e in enumerate(order):
        si, gi = col.entries[e]
        g = slices[si].groups[gi]
        arc_len = g.length / n_arcs
        a0 = starts[e] + arc * arc_len
        sense = 1 if m % 2 == 0 else -1
        n = max(int(np.ceil(arc_len / ds)), 2)
        s = (
            a0 + np.linspace(0.0, arc_len, n + 1)
            if sense > 0
            else a0 + arc_len - np.linspace(0, arc_len, n + 1)
        )
        xy = g.at(s)
        pts = np.column_stack([xy, np.full(len(xy), g.z)])
        # Climb (or the first approach) to the pass start, then the pass itself.
        kn.go(pts[:1], g.yaw_at(xy[:1]), v, "inspect")
        kn.go(pts[1:], g.yaw_at(xy[1:]), v, "inspect")
        s_end = float(s[-1])
    assert g is not None
    return g, s_end, sense


def _approach(
    kn: _Knots, target: F64, group: _Group, s_target: float, sense: int, clr: _Clearance, cfg: PlannerConfig
) -> None:
    """Transit at the current height to a contour point: straight if clear, else join the contour where
    the line is clear and follow it (against the coming pass direction) to the target."""
    omega = cfg.safety_distance_m
    here = kn.here
    min_d = cfg.transit_clearance_ratio * omega
    if abs(here[2] - target[2]) > 1e-6:
        # Change height first where we are (checked), then cross at the target's height.
        up = np.array([here[0], here[1], target[2]])
        if not clr.segments_clear(here, up, min_d)[0]:
            raise PlanningError(
                f"no collision-free vertical transit from z = {here[2]:.1f} m to {target[2]:.1f} m at "
                f"({here[0]:.1f}, {here[1]:.1f}); the planner only climbs in free columns"
            )
        kn.go(up[None], clr.bearing(up[None]), cfg.transit_speed_mps, "transit")
        here = up
    if clr.segments_clear(here, target, min_d)[0]:
        pts = _line(here, target, 1.0)
        kn.go(pts, clr.bearing(pts), cfg.transit_speed_mps, "transit")
        return
    walk = _walk_until_clear(group, s_target, -sense, here, clr, min_d)
    if walk is None:
        raise PlanningError(f"no collision-free transit to the contour at z = {group.z:.1f} m")
    walk = walk[::-1]
    xy = group.at(walk)
    pts = np.column_stack([xy, np.full(len(xy), group.z)])
    first = _line(here, pts[0], 1.0)
    kn.go(first, clr.bearing(first), cfg.transit_speed_mps, "transit")
    kn.go(pts[1:], group.yaw_at(xy[1:]), cfg.transit_speed_mps, "transit")


def _depart(
    kn: _Knots, target: F64, group: _Group, s_here: float, sense: int, clr: _Clearance, cfg: PlannerConfig
) -> None:
    """Transit from a contour point to `target` at the same height: straight if clear, else follow the
    contour in the current direction until it is."""
    min_d = cfg.transit_clearance_ratio * cfg.safety_distance_m
    here = kn.here
    if not clr.segments_clear(here, target, min_d)[0]:
        walk = None
        for sn in (sense, -sense):
            walk = _walk_until_clear(group, s_here, sn, target, clr, min_d)
            if walk is not None:
                break
        if walk is None:
            raise PlanningError(f"no collision-free transit away from the contour at z = {group.z:.1f} m")
        xy = group.at(walk[1:])
        kn.go(
            np.column_stack([xy, np.full(len(xy), group.z)]),
            group.yaw_at(xy),
            cfg.transit_speed_mps,
            "transit",
        )
    pts = _line(kn.here, target, 1.0)
    kn.go(pts, clr.bearing(pts), cfg.transit_speed_mps, "transit")


def _homes(structure: Structure, cfg: PlannerConfig, n: int) -> tuple[list[F64], list[str]]:
    homes = [np.asarray(h, dtype=float) for h in cfg.homes[:n]]
    notes = []
    axis = structure.axis_xy_m
    radius = (
        float(np.mean([np.linalg.norm(h - axis) for h in homes]))
        if homes
        else 2.0 * cfg.safety_distance_m + 8.0
    )
    grid = np.deg2rad(np.arange(0.0, 360.0, 1.0))
    while len(homes) < n:
        az = [math.atan2(*(h - axis)[::-1]) for h in homes]
        if az:
            gap = np.min(np.abs(np.angle(np.exp(1j * (grid[:, None] - np.array(az)[None, :])))), axis=1)
            best = grid[int(np.argmax(gap))]
        else:
            best = -np.pi / 2
        h = axis + radius * np.array([np.cos(best), np.sin(best)])
        homes.append(h)
        notes.append(f"agent{len(homes)} has no configured home: placed at ({h[0]:.1f}, {h[1]:.1f})")
    return homes, notes


def _check_homes(homes: list[F64], z_top: float, clr: _Clearance, cfg: PlannerConfig) -> None:
    for k, h in enumerate(homes):
        col = np.column_stack([np.full(50, h[0]), np.full(50, h[1]), np.linspace(0.0, z_top + 1.0, 50)])
        d = float(clr.distance(col).min())
        if d < cfg.safety_distance_m:
            raise PlanningError(
                f"home of agent{k + 1} at ({h[0]:.1f}, {h[1]:.1f}) comes {d:.1f} m from the structure, "
                f"inside the safety distance Ω = {cfg.safety_distance_m:g} m; move it (planner.homes)"
            )


def _allocate(columns: list[_Column], slices: list[_Slice], cfg: PlannerConfig, n: int) -> list[_Work]:
    times = np.array([_column_time(c, slices, cfg) for c in columns])
    if n >= len(columns):
        # Every column gets an agent; spare agents go where the work per agent is largest.
        counts = np.ones(len(columns), dtype=int)
        for _ in range(n - len(columns)):
            counts[int(np.argmax(times / counts))] += 1
        return [_Work([(c, j, int(counts[c]))]) for c in range(len(columns)) for j in range(counts[c])]
    # Fewer agents than columns: LPT (longest processing time first) bins of whole columns.
    bins: list[list[int]] = [[] for _ in range(n)]
    load = np.zeros(n)
    for c in np.argsort(-times):
        b = int(np.argmin(load))
        bins[b].append(int(c))
        load[b] += times[c]
    return [_Work([(c, 0, 1) for c in b]) for b in bins if b]


def _build_plan(
    structure: Structure, cfg: PlannerConfig, slices: list[_Slice], columns: list[_Column], n: int
) -> tuple[list[AgentPlan], list[str]]:
    clr = _Clearance(structure)
    homes, notes = _homes(structure, cfg, n)
    z_top = max(s.z for s in slices)
    _check_homes(homes, z_top, clr, cfg)
    works = _allocate(columns, slices, cfg, n)
    first_group = [slices[c.entries[0][0]].groups[c.entries[0][1]] for c in columns]

    # Match agents (homes) to work units by distance to the first column's bottom group.
    cost = np.array([[np.linalg.norm(h - first_group[w.items[0][0]].centroid) for w in works] for h in homes])
    rows, cols_ = linear_sum_assignment(cost)
    agent_work = {int(r): works[int(c)] for r, c in zip(rows, cols_)}

    # Columns shared by several agents: pick the arc-start rotation and the agent -> arc permutation
    # that minimise the home -> arc-start distances.
    arc_of: dict[int, int] = {}
    col_s0: dict[int, float] = {}
    for ci in range(len(columns)):
        agents = [a for a, w in agent_work.items() if w.items[0][0] == ci and len(w.items) == 1]
        k = agent_work[agents[0]].items[0][2] if agents else 1
        if not agents or k == 1:
            continue
        g = first_group[ci]
        best = (np.inf, 0.0, None)
        for s0 in np.linspace(0.0, g.length / k, 90, endpoint=False):
            starts = g.at(s0 + np.arange(k) * g.length / k)
            c = np.linalg.norm(np.array([homes[a] for a in agents])[:, None, :] - starts[None], axis=2)
            r, p = linear_sum_assignment(c)
            total = float(c[r, p].sum())
            if total < best[0]:
                best = (total, float(s0), p)
        col_s0[ci] = best[1]
        for a, j in zip(agents, best[2]):
            arc_of[a] = int(j)

    knots: dict[int, _Knots] = {}
    inspect_start: dict[int, float] = {}
    descr: dict[int, str] = {}
    for a in range(n):
        w = agent_work.get(a)
        home3 = np.array([homes[a][0], homes[a][1], 0.0])
        kn = _Knots()
        if w is None:  # more agents than work: stays on the ground
            kn.start(home3, 0.0, "takeoff")
            kn.hold(1.0, "landing")
            knots[a], descr[a] = kn, "idle (no work left to assign)"
            continue
        kn.start(home3, float(clr.bearing(home3[None])[0]), "takeoff")
        parts = []
        for idx, (ci, j, k) in enumerate(w.items):
            col = columns[ci]
            # Fly bottom-up unless we are nearer the column's top.
            bottom = slices[col.entries[0][0]].z
            top = slices[col.entries[-1][0]].z
            order = list(range(len(col.entries)))
            if idx > 0 and abs(kn.here[2] - top) < abs(kn.here[2] - bottom):
                order = order[::-1]
            g0 = slices[col.entries[order[0]][0]].groups[col.entries[order[0]][1]]
            if k > 1:
                s0 = col_s0[ci]
                j = arc_of.get(a, j)
            else:
                s0 = g0.s_of(kn.here[:2])
            starts = _arc_starts(col, slices, s0, order)
            p0 = np.array([*g0.at(np.array([starts[order[0]] + j * g0.length / k]))[0], g0.z])
            if idx == 0:
                up = np.array([home3[0], home3[1], g0.z])
                kn.go(up[None], clr.bearing(up[None]), cfg.takeoff_speed_mps, "takeoff")
            _approach(kn, p0, g0, starts[order[0]] + j * g0.length / k, 1, clr, cfg)
            # Always a hold knot here: it absorbs the wait that synchronises agents sharing a column.
            kn.hold(max(cfg.settle_s, 0.01), "transit", float(g0.yaw_at(p0[None, :2])[0]))
            if idx == 0:
                inspect_start[a] = kn.t_end
            g_last, s_last, sense = _fly_column(kn, col, slices, j, k, starts, order, cfg)
            name = _column_name(col, slices)
            parts.append(f"column {ci + 1} ({name})" + (f", arc {j + 1} of {k}" if k > 1 else ""))
        above_home = np.array([home3[0], home3[1], kn.here[2]])
        _depart(kn, above_home, g_last, s_last, sense, clr, cfg)
        kn.go(home3[None], clr.bearing(home3[None]), cfg.landing_speed_mps, "landing")
        knots[a], descr[a] = kn, "; ".join(parts)

    # Agents sharing a column start inspecting together: the early ones wait at their first point.
    for ci in range(len(columns)):
        sharing = [a for a, w in agent_work.items() if w.items[0][0] == ci and w.items[0][2] > 1]
        if len(sharing) < 2:
            continue
        t_go = max(inspect_start[a] for a in sharing)
        for a in sharing:
            wait = t_go - inspect_start[a]
            if wait > 1e-6:
                kn = knots[a]
                i = int(np.searchsorted(np.cumsum(kn.dt), inspect_start[a] - 1e-9))
                kn.dt[i] += wait  # the settle hold just before inspection absorbs the wait

    agents = _trajectories(knots, descr, homes, clr, cfg)
    return agents, notes


def _trajectories(
    knots: dict[int, _Knots], descr: dict[int, str], homes: list[F64], clr: _Clearance, cfg: PlannerConfig
) -> list[AgentPlan]:
    raw = {a: (np.cumsum(kn.dt), np.array(kn.p), np.array(kn.yaw)) for a, kn in knots.items()}
    # One window for all agents, so agents that share a column stay mirrored after smoothing.
    t1 = max(SmoothTrajectory.window_for(t, p, cfg.max_accel_mps2)[0] for t, p, _ in raw.values())
    yaw_rate = math.radians(cfg.max_yaw_rate_degps)
    for _ in range(6):
        refs = {a: SmoothTrajectory(t, p, y, (t1, 0.5 * t1), yaw_rate) for a, (t, p, y) in raw.items()}
        worst = max(r.max_acceleration(0.1) for r in refs.values())
        if worst <= 1.1 * cfg.max_accel_mps2:
            break
        t1 *= worst / cfg.max_accel_mps2
    out = []
    for a in sorted(knots):
        kn, ref = knots[a], refs[a]
        # Label of the leg starting at each knot; the arriving-leg labels shift by one.
        labels = (*kn.label[1:], "landing")
        kt = ref.knot_t_s
        segs = []
        start = 0.0
        for i in range(1, len(labels)):
            if labels[i] != labels[i - 1]:
                segs.append(Segment(labels[i - 1], start, float(kt[i])))
                start = float(kt[i])
        segs.append(Segment(labels[-1], start, ref.duration_s))
        ts = np.arange(0.0, ref.duration_s, 0.25)
        clearance = float(clr.distance(ref.sample_many(ts).position_m).min())
        out.append(
            AgentPlan(
                name=f"agent{a + 1}",
                home_xy_m=(float(homes[a][0]), float(homes[a][1])),
                reference=ref,
                waypoints_m=ref.knot_position_m,
                waypoint_t_s=kt,
                yaw_rad=ref.knot_yaw_rad,
                labels=tuple(labels),
                segments=tuple(segs),
                flight_time_s=ref.duration_s,
                inspection_time_s=float(sum(s.t_end_s - s.t_start_s for s in segs if s.label == "inspect")),
                min_clearance_m=clearance,
                work=descr[a],
            )
        )
    return out


# --------------------------------------------------------------------------------------------- entry


def plan_mission(structure: Structure, cfg: PlannerConfig) -> MissionPlan:
    """Plan the C-CPP mission over the band [z_start_m, z_end_m] for `cfg.n_agents` agents."""
    try:
        cfg.validate()
    except ValueError as exc:
        raise ConfigError(f"planner: {exc}") from None
    notes: list[str] = []
    slices = []
    clr = _Clearance(structure)
    for z in slice_heights_m(cfg):
        s = _slice(structure, float(z), cfg, clr)
        if s is None:
            notes.append(f"slice z = {z:.2f} m misses the structure: skipped")
            continue
        slices.append(s)
        if s.info.n_branches > s.info.n_groups:
            names = ", ".join("+".join(p) for p in s.info.branch_parts)
            notes.append(
                f"slice z = {z:.2f} m: {s.info.n_branches} raw branches ({names}) flown as "
                f"{s.info.n_groups} path group(s): their Ω-offset contours intersect"
            )
    if not slices:
        raise PlanningError(
            f"no structure between z = {cfg.z_start_m:g} m and z = {cfg.z_end_m:g} m "
            "(planner.z_start_m, planner.z_end_m)"
        )
    columns = _link_columns(slices, cfg.safety_distance_m)
    agents, more = _build_plan(structure, cfg, slices, columns, cfg.n_agents)
    n = cfg.n_agents
    worst = max(agents, key=lambda a: a.flight_time_s)
    if worst.flight_time_s > cfg.flight_time_budget_s:
        needed = None
        for m in range(n + 1, cfg.max_agents + 1):
            cand, cand_notes = _build_plan(structure, cfg, slices, columns, m)
            if max(a.flight_time_s for a in cand) <= cfg.flight_time_budget_s:
                needed = (m, cand, cand_notes)
                break
        what = (
            f"{needed[0]} agents would be needed"
            if needed
            else f"not even planner.max_agents = {cfg.max_agents} agents fit"
        )
        if needed is None or not cfg.auto_reassign:
            hint = " (set planner.auto_reassign = true to add them)" if needed else ""
            raise PlanningError(
                f"{worst.name} needs {worst.flight_time_s:.0f} s but the flight-time budget is "
                f"{cfg.flight_time_budget_s:.0f} s with {n} agent(s): {what}{hint}"
            )
        m, agents, more = needed
        notes.append(
            f"re-assigned: {n} agent(s) would fly {worst.flight_time_s:.0f} s, over the "
            f"{cfg.flight_time_budget_s:.0f} s budget; planned with {m} agents instead"
        )
        cfg = replace(cfg, n_agents=m)
    notes.extend(more)
    for a in agents:
        if a.min_clearance_m < cfg.transit_clearance_ratio * cfg.safety_distance_m:
            notes.append(
                f"{a.name} comes {a.min_clearance_m:.1f} m from the structure, below "
                f"{cfg.transit_clearance_ratio:g}·Ω (structure above/below a slice)"
            )
    parts = sorted(set().union(*(g.parts for s in slices for g in s.groups)))
    plan = MissionPlan(
        config=cfg,
        slice_spacing_m=slice_spacing_m(cfg),
        slices=tuple(s.info for s in slices),
        agents=tuple(agents),
        notes=tuple(notes),
        inspected_parts=tuple(int(p) for p in parts),
        z_band_m=(float(slices[0].z), float(slices[-1].z)),
    )
    # Agents on different columns are not phased against each other: say so when they come close.
    ts, sep = agent_separation_m(plan, 0.5)
    if len(agents) > 1 and sep.min() < cfg.safety_distance_m:
        i = int(np.argmin(sep))
        notes.append(
            f"agents come within {sep[i]:.1f} m of each other at t = {ts[i]:.0f} s (below Ω); "
            "separate columns are not deconflicted"
        )
        plan = replace(plan, notes=tuple(notes))
    return plan


def agent_separation_m(plan: MissionPlan, dt_s: float = 0.5) -> tuple[F64, F64]:
    """Times and the smallest pairwise distance between agents' references at each (inf for one agent).
    Agents that have landed are counted at home."""
    ts = np.arange(0.0, plan.duration_s + dt_s, dt_s)
    if len(plan.agents) < 2:
        return ts, np.full(len(ts), np.inf)
    pos = np.stack([a.reference.sample_many(ts).position_m for a in plan.agents])  # (A, T, 3)
    d = np.linalg.norm(pos[:, None] - pos[None, :], axis=3)
    iu = np.triu_indices(len(plan.agents), 1)
    return ts, d[iu].min(axis=0)


def min_agent_separation_m(plan: MissionPlan, dt_s: float = 0.5) -> float:
    """Closest planned approach between any two agents over the whole mission."""
    return float(agent_separation_m(plan, dt_s)[1].min())
