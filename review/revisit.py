"""Revisit viewpoints: for each defect a camera pose at the safety distance facing it, as a flyable tour.

The paper's point is that a defect found in the images can be found again: the aircraft flies back to a pose
that sees it. A waypoint sits at the defect's height, `standoff_m` out along the horizontal part of the
outward surface normal (the inspection camera looks roughly horizontally; the aircraft turns by yaw only), and
its yaw points the camera at the defect. Everything is in the site frame (origin anchor A1, z up, metres,
yaw in radians about +z from +x); WGS84 is added by the exporter.

Safety against the approximate structure model (RunLayout.structure_ply, open3d ray casting): a waypoint
must lie outside the structure, at least `min_clearance_m` from it, at least `min_height_m` above the ground,
and see the defect along a straight line. A waypoint that fails is pushed out along its direction (then along
the full 3-D normal) until it passes; one that cannot be made safe is kept, marked "unsafe" and reported.
Straight transit legs between consecutive waypoints are checked too and reported (not re-planned: the
aircraft's own planner flies the transits).

The order is a short open tour from the first defect: greedy nearest neighbour, then 2-opt, started from both
the greedy order and the input order so that the result never costs more than the input order. The cost is
the straight-line length, with legs that would cross (or graze) the structure charged π/2 times theirs (the
detour round a tower). scipy has no travelling-salesman solver; the ~40 lines of 2-opt here are hand-written.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial.distance import cdist

from aerial_common.config import spec
from aerial_common.errors import InputFileError
from aerial_common.solids import inside_parts

F64 = NDArray[np.float64]
StandoffSource = Literal["given", "observations", "default"]
WaypointStatus = Literal["ok", "adjusted", "unsafe", "unchecked"]

PAPER_SAFETY_DISTANCE_M = 7.0  # the paper's tower mission
NEAR_PASS_RATIO = 1.25  # views this much further than the closest still belong to the inspection pass


@dataclass(frozen=True)
class RevisitConfig:
    """How revisit waypoints are placed and checked."""

    default_standoff_m: float = spec(
        PAPER_SAFETY_DISTANCE_M, lo=0.5, hi=100.0, doc="standoff when none is given and no frame saw it"
    )
    head_on_deg: float = spec(
        30.0, lo=1.0, hi=90.0, doc="frames within this angle of the normal measure the mission's standoff"
    )
    hold_s: float = spec(5.0, lo=0.1, hi=600.0, doc="time to hover at each waypoint")
    min_height_m: float = spec(1.5, lo=0.0, hi=100.0, doc="lowest allowed waypoint (site z)")
    min_clearance_m: float = spec(2.0, lo=0.1, hi=50.0, doc="closest a waypoint may be to the structure")
    sight_tolerance_m: float = spec(
        0.3, lo=0.0, hi=5.0, doc="a hit this close before the defect still counts as seeing it (model error)"
    )
    max_push_m: float = spec(10.0, lo=0.0, hi=100.0, doc="furthest a failing waypoint is pushed out")
    push_step_m: float = spec(0.25, lo=0.01, hi=10.0, doc="step of the push-out search")
    transit_step_m: float = spec(0.5, lo=0.05, hi=10.0, doc="sampling of transit legs (clearance)")


@dataclass(frozen=True)
class DefectTarget:
    """What a waypoint is computed from: a defect's position and outward normal (site frame) and, when frames
    observed it, their camera distances (m) and viewing angles from the normal (deg, same order; may be
    empty when unknown)."""

    defect_id: int
    position_m: tuple[float, float, float]
    normal: tuple[float, float, float]
    observed_distances_m: tuple[float, ...] = ()
    observed_angles_deg: tuple[float, ...] = ()


@dataclass(frozen=True)
class Waypoint:
    defect_id: int
    position_m: tuple[float, float, float]
    yaw_rad: float  # heading of position -> look_at in the site frame, atan2(dy, dx)
    pitch_rad: float  # elevation of the line of sight (negative: the camera must look down)
    look_at_m: tuple[float, float, float]
    hold_s: float
    standoff_m: float  # the distance asked for (before any push-out)
    standoff_source: StandoffSource
    distance_m: float  # actual distance from the waypoint to the defect
    clearance_m: float | None  # distance to the structure model (None: no model)
    status: WaypointStatus
    notes: tuple[str, ...] = ()
    transit_clear: bool | None = None  # straight leg from the previous waypoint clears the structure

    def to_dict(self) -> dict[str, object]:
        return {
            "defect_id": self.defect_id,
            "position_m": list(self.position_m),
            "yaw_rad": self.yaw_rad,
            "pitch_rad": self.pitch_rad,
            "look_at_m": list(self.look_at_m),
            "hold_s": self.hold_s,
            "standoff_m": self.standoff_m,
            "standoff_source": self.standoff_source,
            "distance_m": self.distance_m,
            "clearance_m": self.clearance_m,
            "status": self.status,
            "notes": list(self.notes),
            "transit_clear": self.transit_clear,
        }


@dataclass(frozen=True)
class RevisitPlan:
    waypoints: tuple[Waypoint, ...]  # in tour order
    tour_length_m: float  # straight-line length of the ordered tour
    input_length_m: float  # the same for the input (defect id) order
    tour_cost_m: float  # what the order minimises: lengths, legs through the structure charged π/2 x
    input_cost_m: float
    checked: bool  # a structure model was available for the safety checks
    warnings: tuple[str, ...] = field(default=())


# --------------------------------------------------------------------------- structure model


class StructureModel:
    """The approximate structure as an open3d ray-casting scene: clearance, inside test, lines of sight.

    The simulator's turbine is several overlapping closed parts, so ray-parity occupancy alone is not
    trusted: a point also counts as inside when the first surface a ray from it meets is seen from behind
    (the model's normals point outwards)."""

    def __init__(self, vertices_m: ArrayLike, triangles: ArrayLike) -> None:
        import open3d as o3d  # heavy import; only the revisit export needs it

        v = np.asarray(vertices_m, dtype=np.float32)
        f = np.asarray(triangles, dtype=np.uint32)
        if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3 or len(f) == 0:
            raise ValueError("the structure model needs (N, 3) vertices and a non-empty (M, 3) triangle list")
        self._o3d = o3d
        self._scene = o3d.t.geometry.RaycastingScene()
        self._scene.add_triangles(o3d.core.Tensor(v), o3d.core.Tensor(f))

    @staticmethod
    def from_ply(path: Path) -> StructureModel | None:
        """The model in `path` (PLY, site frame, m), or None when there is no such file."""
        path = Path(path)
        if not path.is_file():
            return None
        import trimesh

        try:
            mesh = trimesh.load(path, force="mesh", process=False)
            return StructureModel(mesh.vertices, mesh.faces)
        except (ValueError, OSError) as exc:
            raise InputFileError(f"{path}: not a readable triangle mesh ({exc})") from None

    def _t(self, a: ArrayLike) -> object:
        return self._o3d.core.Tensor(np.ascontiguousarray(np.asarray(a, dtype=np.float32)))

    def clearance_m(self, points_m: ArrayLike) -> F64:
        p = np.asarray(points_m, dtype=float).reshape(-1, 3)
        return self._scene.compute_distance(self._t(p)).numpy().astype(float)

    def first_hit(self, origin_m: ArrayLike, direction: ArrayLike) -> tuple[float, F64]:
        """Distance along the unit `direction` to the first surface (inf: none) and that face's normal."""
        d = np.asarray(direction, dtype=float)
        d = d / np.linalg.norm(d)
        ray = np.concatenate([np.asarray(origin_m, dtype=float), d])[None, :]
        ans = self._scene.cast_rays(self._t(ray))
        return float(ans["t_hit"].numpy()[0]), ans["primitive_normals"].numpy()[0].astype(float)

    def inside(self, point_m: ArrayLike) -> bool:
        return inside_parts(self._scene, point_m)

    def sees(self, from_m: ArrayLike, target_m: ArrayLike, tolerance_m: float) -> bool:
        """The straight line from `from_m` reaches `target_m` (a point on the surface) unblocked, meeting the
        surface from its outer side."""
        a, b = np.asarray(from_m, float), np.asarray(target_m, float)
        d = b - a
        dist = float(np.linalg.norm(d))
        t, n = self.first_hit(a, d)
        if not math.isfinite(t):
            return True  # the target is not on this model (e.g. picked on the mesh only): nothing in between
        if t < dist - tolerance_m:
            return False  # something in between
        # The surface met at the target must face the viewer; a back face means the viewer is inside.
        return not (t < dist + tolerance_m and float(np.dot(n, d)) > 0.0)

    def segment_clear(self, a_m: ArrayLike, b_m: ArrayLike, clearance_m: float, step_m: float) -> bool:
        a, b = np.asarray(a_m, float), np.asarray(b_m, float)
        length = float(np.linalg.norm(b - a))
        if length == 0.0:
            return bool(self.clearance_m(a)[0] >= clearance_m)
        t, _ = self.first_hit(a, b - a)
        if t < length:
            return False
        k = max(2, math.ceil(length / step_m) + 1)
        pts = a + np.linspace(0.0, 1.0, k)[:, None] * (b - a)
        return bool(np.all(self.clearance_m(pts) >= clearance_m))


# --------------------------------------------------------------------------- one waypoint


def choose_standoff(
    observed_distances_m: Sequence[float],
    standoff_m: float | None,
    default_m: float,
    observed_angles_deg: Sequence[float] = (),
    head_on_deg: float = 30.0,
) -> tuple[float, StandoffSource]:
    """The given standoff, else the distance the mission flew past the defect, measured by the frames that saw
    it, else the default (the paper's 7 m).

    The inspection pass flies the safety distance facing the surface, and the planner keeps every other leg
    at least that far away, so the pass is the nearest cluster of views: of the frames that saw the defect
    head-on (within `head_on_deg` of the normal; all frames when none did), those within 1.25x the closest
    one; their median is the standoff. A plain median over every frame would mix in the legs that saw it from
    20 m (the sample run has defects seen by more frames from there than from the 7 m pass)."""
    if standoff_m is not None:
        if not standoff_m > 0.0:
            raise ValueError(f"standoff_m must be positive, got {standoff_m}")
        return float(standoff_m), "given"
    d = np.array([x if math.isfinite(x) and x > 0.0 else np.nan for x in observed_distances_m], dtype=float)
    if len(observed_angles_deg) == len(d) and len(d):
        head_on = d[np.asarray(observed_angles_deg, dtype=float) <= head_on_deg]
        if np.isfinite(head_on).any():
            d = head_on
    d = d[np.isfinite(d)]
    if d.size:
        return float(np.median(d[d <= NEAR_PASS_RATIO * d.min()])), "observations"
    return float(default_m), "default"


def _unit(v: ArrayLike) -> F64:
    v = np.asarray(v, dtype=float)
    n = float(np.linalg.norm(v))
    if n == 0.0 or not math.isfinite(n):
        raise ValueError("a defect normal must be a finite non-zero vector")
    return v / n


def approach_direction(normal: ArrayLike) -> tuple[F64, bool]:
    """Unit direction from the defect to its waypoint: the horizontal part of the outward normal, or the full
    normal when that is within ~6° of vertical (then True: the camera must pitch to see the defect)."""
    n = _unit(normal)
    h = np.array([n[0], n[1], 0.0])
    if np.linalg.norm(h) >= 0.1:
        return h / np.linalg.norm(h), False
    return n, True


def _aim(position: F64, look_at: F64) -> tuple[float, float]:
    d = look_at - position
    horiz = math.hypot(d[0], d[1])
    yaw = math.atan2(d[1], d[0]) if horiz > 1e-9 else 0.0
    return yaw, math.atan2(d[2], horiz)


def place_waypoint(
    target: DefectTarget,
    structure: StructureModel | None,
    cfg: RevisitConfig,
    standoff_m: float | None = None,
) -> Waypoint:
    """The revisit pose of one defect, checked (and pushed out where needed) against `structure`."""
    p = np.asarray(target.position_m, dtype=float)
    standoff, source = choose_standoff(
        target.observed_distances_m,
        standoff_m,
        cfg.default_standoff_m,
        target.observed_angles_deg,
        cfg.head_on_deg,
    )
    direction, vertical = approach_direction(target.normal)
    notes: list[str] = []
    if vertical:
        notes.append("normal near vertical: waypoint above/below the defect, the camera must pitch to see it")

    def candidate(dist_m: float, dvec: F64) -> tuple[F64, bool]:
        q = p + dist_m * dvec
        if q[2] >= cfg.min_height_m:
            return q, False
        return np.array([q[0], q[1], cfg.min_height_m]), True

    def problems(q: F64) -> list[str]:
        if structure is None:
            return []
        out = []
        if structure.inside(q):
            out.append("inside the structure")
        clear = float(structure.clearance_m(q)[0])
        if clear < cfg.min_clearance_m:
            out.append(f"{clear:.2f} m from the structure (< {cfg.min_clearance_m:g} m)")
        if not structure.sees(q, p, cfg.sight_tolerance_m):
            out.append("line of sight to the defect blocked")
        return out

    chosen, was_lifted = candidate(standoff, direction)
    first = problems(chosen)
    status: WaypointStatus = "unchecked" if structure is None else "ok"
    if first:
        status = "unsafe"
        dirs = [direction]
        n = _unit(target.normal)
        if not np.allclose(n, direction):
            dirs.append(n)
        pushes = np.arange(cfg.push_step_m, cfg.max_push_m + 1e-9, cfg.push_step_m)
        tries = ((k, dvec, standoff + extra) for k, dvec in enumerate(dirs) for extra in (0.0, *pushes))
        for k, dvec, dist_m in tries:
            if k == 0 and dist_m == standoff:
                continue
            q, lifted = candidate(dist_m, dvec)
            if not problems(q):
                chosen, was_lifted, status = q, lifted, "adjusted"
                along = "its approach direction" if k == 0 else "the full surface normal"
                notes.append(f"nominal waypoint {'; '.join(first)}: moved along {along} to {dist_m:.2f} m")
                break
        else:
            notes.append(f"unsafe: {'; '.join(first)}; no safe point within {cfg.max_push_m:g} m further out")
    if was_lifted:
        notes.append(f"raised to the minimum height {cfg.min_height_m:g} m (the camera must pitch)")
        if status == "ok":
            status = "adjusted"
    yaw, pitch = _aim(chosen, p)
    clearance = None if structure is None else float(structure.clearance_m(chosen)[0])
    return Waypoint(
        defect_id=target.defect_id,
        position_m=tuple(float(c) for c in chosen),  # type: ignore[arg-type]
        yaw_rad=yaw,
        pitch_rad=pitch,
        look_at_m=tuple(float(c) for c in p),  # type: ignore[arg-type]
        hold_s=cfg.hold_s,
        standoff_m=standoff,
        standoff_source=source,
        distance_m=float(np.linalg.norm(chosen - p)),
        clearance_m=clearance,
        status=status,  # type: ignore[arg-type]
        notes=tuple(notes),
    )


# --------------------------------------------------------------------------- tour order


def path_length_m(points_m: ArrayLike, order: Sequence[int] | None = None) -> float:
    p = np.asarray(points_m, dtype=float).reshape(-1, 3)
    if order is not None:
        p = p[list(order)]
    return float(np.sum(np.linalg.norm(np.diff(p, axis=0), axis=1))) if len(p) > 1 else 0.0


def _greedy(dist: F64, start: int) -> list[int]:
    n = len(dist)
    order, left = [start], np.ones(n, dtype=bool)
    left[start] = False
    while left.any():
        row = np.where(left, dist[order[-1]], np.inf)
        nxt = int(np.argmin(row))
        order.append(nxt)
        left[nxt] = False
    return order


def _two_opt(order: list[int], dist: F64) -> list[int]:
    """2-opt on an open path with a fixed first node: reverse order[i..j] while that shortens the path."""
    r = np.array(order)
    n = len(r)
    improved = True
    while improved:
        improved = False
        for i in range(1, n - 1):
            a, b = r[i - 1], r[i]
            js = np.arange(i + 1, n)
            c = r[js]
            gain = dist[a, b] - dist[a, c]  # leg a-b replaced by a-c ...
            nxt = np.where(js + 1 < n, r[np.minimum(js + 1, n - 1)], -1)
            has_next = nxt >= 0
            gain = gain + np.where(has_next, dist[c, np.where(has_next, nxt, 0)], 0.0)
            gain = gain - np.where(has_next, dist[b, np.where(has_next, nxt, 0)], 0.0)
            k = int(np.argmax(gain))
            if gain[k] > 1e-9:
                j = int(js[k])
                r[i : j + 1] = r[i : j + 1][::-1].copy()
                improved = True
    return r.tolist()


def order_cost(cost: F64, order: Sequence[int]) -> float:
    o = list(order)
    return float(sum(cost[a, b] for a, b in zip(o[:-1], o[1:])))


def tour_order(points_m: ArrayLike, start: int = 0, cost: ArrayLike | None = None) -> list[int]:
    """A short open tour through `points_m` (N, 3) beginning at index `start`: a permutation of range(N).

    `cost` (N, N) replaces the straight-line distances (e.g. to make legs through the structure dearer). The
    tour never costs more than the input order (with `start` moved to the front)."""
    p = np.asarray(points_m, dtype=float).reshape(-1, 3)
    n = len(p)
    if n == 0:
        return []
    if not 0 <= start < n:
        raise ValueError(f"start index {start} outside 0..{n - 1}")
    dist = cdist(p, p) if cost is None else np.asarray(cost, dtype=float)
    if dist.shape != (n, n):
        raise ValueError(f"cost must be ({n}, {n}), got {dist.shape}")
    identity = [start, *(i for i in range(n) if i != start)]
    tours = (_two_opt(o, dist) for o in (_greedy(dist, start), identity))  # 2-opt needs symmetric costs
    return min(tours, key=lambda o: order_cost(dist, o))


# --------------------------------------------------------------------------- the plan


def leg_costs(
    pos_m: F64, structure: StructureModel | None, cfg: RevisitConfig
) -> tuple[F64, NDArray[np.bool_]]:
    """(N, N) tour costs and which straight legs clear the structure by `min_clearance_m`.

    A leg that does not is charged π/2 times its length: the arc about a round tower between two points is
    at most that much longer than their chord, so the order prefers going round the structure once over
    crossing it back and forth. The aircraft's own planner flies the actual detours."""
    dist = cdist(pos_m, pos_m)
    n = len(pos_m)
    clear = np.ones((n, n), dtype=bool)
    if structure is not None:
        for i in range(n):
            for j in range(i + 1, n):
                ok = structure.segment_clear(pos_m[i], pos_m[j], cfg.min_clearance_m, cfg.transit_step_m)
                clear[i, j] = clear[j, i] = ok
    return np.where(clear, dist, dist * (math.pi / 2.0)), clear


def plan_revisit(
    targets: Sequence[DefectTarget],
    structure: StructureModel | None,
    cfg: RevisitConfig | None = None,
    standoff_m: float | None = None,
) -> RevisitPlan:
    """Waypoints for `targets` in a short tour order (starting with the first target), checked against
    `structure` when given."""
    cfg = cfg or RevisitConfig()
    wps = [place_waypoint(t, structure, cfg, standoff_m) for t in targets]
    pos = np.array([w.position_m for w in wps], dtype=float).reshape(-1, 3)
    cost, clear = leg_costs(pos, structure, cfg)
    order = tour_order(pos, cost=cost) if wps else []
    ordered: list[Waypoint] = []
    warnings: list[str] = []
    if structure is None and wps:
        warnings.append("no structure model in the run: waypoints were not checked for safety")
    for k, i in enumerate(order):
        w = wps[i]
        if k > 0 and structure is not None:
            prev = order[k - 1]
            w = replace(w, transit_clear=bool(clear[prev, i]))
            if not clear[prev, i]:
                warnings.append(
                    f"defect {w.defect_id}: the straight leg from defect {wps[prev].defect_id} passes "
                    f"within {cfg.min_clearance_m:g} m of the structure; fly around it"
                )
        if w.status == "unsafe":
            warnings.append(f"defect {w.defect_id}: {next(s for s in w.notes if s.startswith('unsafe'))}")
        ordered.append(w)
    return RevisitPlan(
        waypoints=tuple(ordered),
        tour_length_m=path_length_m(pos, order),
        input_length_m=path_length_m(pos),
        tour_cost_m=order_cost(cost, order),
        input_cost_m=order_cost(cost, range(len(wps))),
        checked=structure is not None,
        warnings=tuple(warnings),
    )
