"""Revisit flights: take off, hover at each revisit waypoint exported by review with the camera on its defect,
land — flown by the same closed loop and logged to the same MCAP contract as an inspection mission.

Units SI (m, s, rad); site frame (origin anchor A1, z up); yaw about +z from +x, the heading of body x
(the camera looks along body x, tilted by the camera extrinsic).

The waypoint file is review's export (`review/export.py`, format "aerial-inspector revisit", version 1,
frame "site"): per waypoint a `defect_id`, `position_m`, `yaw_rad`, `look_at_m` and `hold_s`; other keys
(WGS84, status, notes...) are ignored. `load_revisit` checks it and raises `RevisitError` (one line naming
the file, the waypoint and the problem).

The flight reuses the mission's path machinery rather than a second path follower: the raw knots
(vertical take-off at the nearest configured home, transits, holds, vertical landing) are built with the
planner's knot builder and smoothed by the planner's trajectory step into the same C2 `SmoothTrajectory`
(FIR smoothing, acceleration and yaw-rate bounds from `[planner]`), which `simulate` flies with the MPC on
the EKF's estimate. Each raw hold is lengthened by the smoothing's settling (2 × its pad), so the reference
rests exactly on the waypoint for `hold_s`, at the file's yaw; those intervals are `RevisitPlan.holds`.

Routes between points (take-off column, waypoint to waypoint, back above home): the straight line when it
keeps the transit clearance (`transit_clearance_m`, by default the planner's transit_clearance_ratio·Ω; never
more than the ends' own clearance) from the structure, else an arc about the tower axis at the larger of
the two radii — widened in 1 m steps up to `max_detour_radius_m` — with radial legs at its ends, the
shorter direction that is clear. This suits towers and the blades hanging from them; a structure that
needs a real 3-D search (a lattice, a bridge) would need a planner of its own.

Checks before flying (RevisitError naming the file and the waypoint): height ≥ `min_height_m`; not inside
the structure; ≥ `min_clearance_m` from it; at least `sim.min_anchors_in_reach` UWB anchors in range and in
line of sight; the look-at point in the camera's image from the waypoint at level attitude; a route to it;
the whole flight within the planner's flight-time budget.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from aerial_common.errors import InputFileError
from aerial_common.frames import RigidTransform, Rotation, rot_z
from aerial_common.solids import inside_parts
from flightsim.planning.config import PlannerConfig, RevisitConfig
from flightsim.planning.plan import AgentPlan, MissionPlan
from flightsim.planning.routes import Knots, line, trajectories
from flightsim.planning.slicing import Clearance, slice_spacing_m
from flightsim.sensors.camera import Camera
from flightsim.sensors.uwb import UwbRanging
from flightsim.world.structure import Structure

if TYPE_CHECKING:
    from flightsim.mission import MissionConfig

F64 = NDArray[np.float64]

REVISIT_FORMAT = "aerial-inspector revisit"
REVISIT_VERSION = 1

__all__ = [
    "REVISIT_FORMAT",
    "REVISIT_VERSION",
    "RevisitError",
    "RevisitHold",
    "RevisitPlan",
    "RevisitWaypoint",
    "load_revisit",
    "plan_revisit",
]


class RevisitError(InputFileError):
    """The revisit waypoint file is malformed, or a waypoint cannot be flown safely."""


@dataclass(frozen=True)
class RevisitWaypoint:
    index: int  # 1-based position in the file
    defect_id: int
    position_m: tuple[float, float, float]
    yaw_rad: float
    look_at_m: tuple[float, float, float]
    hold_s: float

    @property
    def label(self) -> str:
        return f"waypoint {self.index} (defect {self.defect_id})"


@dataclass(frozen=True)
class RevisitHold:
    """When the reference rests on a waypoint (trajectory time of the agent's reference)."""

    waypoint: RevisitWaypoint
    t_start_s: float
    t_end_s: float


@dataclass(frozen=True)
class RevisitPlan:
    source: Path
    plan: MissionPlan  # one agent, no slices
    holds: tuple[RevisitHold, ...]

    @property
    def agent(self) -> AgentPlan:
        return self.plan.agents[0]

    def in_hold(self, t_ref_s: float) -> bool:
        return any(h.t_start_s <= t_ref_s <= h.t_end_s for h in self.holds)


# ------------------------------------------------------------------------------------------- the file
def load_revisit(path: str | Path, cfg: RevisitConfig | None = None) -> list[RevisitWaypoint]:
    """Read and check a revisit waypoint file (format only; `plan_revisit` checks flyability)."""
    path = Path(path)
    cfg = cfg or RevisitConfig()
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise RevisitError(f"{path}: no such file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise RevisitError(f"{path}: cannot be read ({exc})") from None
    except json.JSONDecodeError as exc:
        raise RevisitError(f"{path}: not JSON ({exc.msg} at line {exc.lineno})") from None
    return parse_revisit(doc, path, cfg)


def parse_revisit(doc: Any, source: str | Path, cfg: RevisitConfig | None = None) -> list[RevisitWaypoint]:
    cfg = cfg or RevisitConfig()

    def fail(msg: str) -> RevisitError:
        return RevisitError(f"{source}: {msg}")

    if not isinstance(doc, dict):
        raise fail("not a revisit waypoint document (expected a JSON object)")
    if doc.get("format") != REVISIT_FORMAT:
        raise fail(f"'format' is {doc.get('format')!r}, expected {REVISIT_FORMAT!r}")
    if doc.get("version") != REVISIT_VERSION:
        raise fail(
            f"'version' {doc.get('version')!r} is not supported (this simulator reads {REVISIT_VERSION})"
        )
    if doc.get("frame", "site") != "site":
        raise fail(f"'frame' is {doc.get('frame')!r}; only site-frame waypoints can be flown")
    wps = doc.get("waypoints")
    if not isinstance(wps, list) or not wps:
        raise fail("'waypoints' must be a non-empty list")
    out = []
    for i, w in enumerate(wps, start=1):
        where = f"waypoint {i}"
        if not isinstance(w, dict):
            raise fail(f"{where} is not an object")
        missing = [k for k in ("defect_id", "position_m", "yaw_rad", "look_at_m", "hold_s") if k not in w]
        if missing:
            raise fail(f"{where} lacks {', '.join(repr(k) for k in missing)}")
        did = w["defect_id"]
        if isinstance(did, bool) or not isinstance(did, int):
            raise fail(f"{where}: 'defect_id' must be an integer, got {did!r}")
        where = f"waypoint {i} (defect {did})"
        pos = _vec3(w["position_m"], f"{where}: 'position_m'", fail)
        look = _vec3(w["look_at_m"], f"{where}: 'look_at_m'", fail)
        yaw = _number(w["yaw_rad"], f"{where}: 'yaw_rad'", fail)
        hold = _number(w["hold_s"], f"{where}: 'hold_s'", fail)
        if not 0.0 <= hold <= cfg.max_hold_s:  # 0: stop there without hovering (no frames)
            raise fail(f"{where}: 'hold_s' = {hold:g} must be in [0, {cfg.max_hold_s:g}] s")
        if abs(yaw) > 4.0 * math.pi:
            raise fail(f"{where}: 'yaw_rad' = {yaw:g} is not an angle in radians")
        if math.dist(pos, look) < 0.1:
            raise fail(f"{where}: 'look_at_m' coincides with 'position_m'")
        out.append(RevisitWaypoint(i, did, pos, yaw, look, hold))
    return out


def _number(v: Any, what: str, fail: Any) -> float:  # JSON value
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
        raise fail(f"{what} must be a finite number, got {v!r}")
    return float(v)


def _vec3(v: Any, what: str, fail: Any) -> tuple[float, float, float]:  # JSON value
    if not isinstance(v, list | tuple) or len(v) != 3:
        raise fail(f"{what} must be [x, y, z] in metres, got {v!r}")
    x, y, z = (_number(c, what, fail) for c in v)
    return (x, y, z)


# ------------------------------------------------------------------------------------------- geometry
def inside_structure(structure: Structure, point_m: Sequence[float]) -> bool:
    """Whether a point lies inside the structure (several overlapping closed parts: aerial_common.solids)."""
    return inside_parts(structure.raycasting_scene, point_m)


class _Router:
    """Collision-free routes between points (see the module docstring)."""

    def __init__(self, structure: Structure, clearance_m: float, max_radius_m: float) -> None:
        self.clr = Clearance(structure)
        self._axis = structure.axis_xy_m
        self._need = clearance_m
        self._max_r = max_radius_m

    def clear(self, pts: F64, need_m: float) -> bool:
        """Every segment of the polyline pts keeps need_m from the structure (sampled every 0.25 m)."""
        return bool(np.all(self.clr.segments_clear(pts[:-1], pts[1:], need_m)))

    def _need_between(self, a: F64, b: F64) -> float:
        return min(self._need, float(self.clr.distance(np.vstack([a, b])).min()) - 0.05)

    def straight_clear(self, a: F64, b: F64) -> bool:
        return self.clear(np.vstack([a, b]), self._need_between(a, b))

    def route(self, a: F64, b: F64) -> F64 | None:
        """Points from a (excluded) to b (included), or None when no clear route was found."""
        need = self._need_between(a, b)
        if self.clear(np.vstack([a, b]), need):
            return line(a, b, 1.0)
        ra, rb = (float(np.linalg.norm(p[:2] - self._axis)) for p in (a, b))
        tha, thb = (math.atan2(p[1] - self._axis[1], p[0] - self._axis[0]) for p in (a, b))
        dth = math.remainder(thb - tha, 2.0 * math.pi)
        for radius in np.arange(max(ra, rb), self._max_r + 1e-9, 1.0):
            best = None
            for sweep in (dth, dth - math.copysign(2.0 * math.pi, dth)):
                pts = self._arc(a, b, tha, sweep, float(radius))
                if self.clear(np.vstack([a, pts]), need):
                    length = float(np.sum(np.linalg.norm(np.diff(np.vstack([a, pts]), axis=0), axis=1)))
                    if best is None or length < best[0]:
                        best = (length, pts)
            if best is not None:
                return best[1]
        return None

    def _arc(self, a: F64, b: F64, tha: float, sweep: float, radius: float) -> F64:
        n = max(int(math.ceil(abs(sweep) * radius / 1.0)), 2)
        th = tha + sweep * np.linspace(0.0, 1.0, n + 1)
        z = np.linspace(a[2], b[2], n + 1)
        arc = np.column_stack([self._axis[0] + radius * np.cos(th), self._axis[1] + radius * np.sin(th), z])
        out = [line(a, arc[0], 1.0)] if np.linalg.norm(arc[0] - a) > 1e-6 else []
        out.append(arc[1:])
        if np.linalg.norm(arc[-1] - b) > 1e-6:
            out.append(line(arc[-1], b, 1.0))
        return np.vstack(out)


# ------------------------------------------------------------------------------------------ the plan
def plan_revisit(
    cfg: MissionConfig,
    structure: Structure,
    waypoints: Sequence[RevisitWaypoint],
    source: str | Path,
) -> RevisitPlan:
    """Check the waypoints against the structure, the anchors and the camera, and build the one-agent
    reference: take-off at the configured home nearest the first waypoint, the waypoints in file order
    with their holds, landing back at that home."""
    source = Path(source)
    rcfg, pcfg = cfg.revisit, cfg.planner

    def fail(msg: str) -> RevisitError:
        return RevisitError(f"{source}: {msg}")

    if not waypoints:
        raise fail("no waypoints")
    transit = rcfg.transit_clearance_m or pcfg.transit_clearance_ratio * pcfg.safety_distance_m
    router = _Router(structure, transit, rcfg.max_detour_radius_m)
    _check_waypoints(cfg, structure, router, waypoints, fail)

    first = np.asarray(waypoints[0].position_m)
    homes = [np.asarray(h, dtype=float) for h in pcfg.homes] or [structure.axis_xy_m + [0.0, -20.0]]
    home = min(homes, key=lambda h: float(np.linalg.norm(h - first[:2])))
    home3 = np.array([home[0], home[1], 0.0])

    pad = 0.0
    for _ in range(5):  # the holds are lengthened by the smoothing's settling, which depends on the knots
        kn = _knots(home3, waypoints, pad, router, pcfg, fail)
        agent = trajectories({0: kn}, {0: _describe(waypoints)}, [home], router.clr, pcfg)[0]
        if abs(agent.reference.pad_s - pad) < 1e-9:
            break
        pad = agent.reference.pad_s
    holds = _holds(agent, waypoints, agent.reference.pad_s)
    if agent.flight_time_s > pcfg.flight_time_budget_s:
        raise fail(
            f"the revisit needs {agent.flight_time_s:.0f} s of flight, over planner.flight_time_budget_s = "
            f"{pcfg.flight_time_budget_s:g} s: split the waypoints over several flights"
        )
    look = np.array([w.look_at_m for w in waypoints])
    closest = structure.raycasting_scene.compute_closest_points(_o3d_points(look))
    parts = sorted({int(p) for p in structure.face_part[closest["primitive_ids"].numpy().astype(int)]})
    plan = MissionPlan(
        config=replace(pcfg, n_agents=1),
        slice_spacing_m=slice_spacing_m(pcfg),
        slices=(),
        agents=(agent,),
        notes=(f"revisit of {len(waypoints)} waypoint(s) from {source.name}",),
        inspected_parts=tuple(parts),
        z_band_m=(float(look[:, 2].min()), float(look[:, 2].max())),
    )
    return RevisitPlan(source, plan, holds)


def _o3d_points(pts: F64) -> Any:  # open3d tensor
    import open3d as o3d

    return o3d.core.Tensor(np.ascontiguousarray(pts, dtype=np.float32))


def _check_waypoints(
    cfg: MissionConfig,
    structure: Structure,
    router: _Router,
    waypoints: Sequence[RevisitWaypoint],
    fail: Any,
) -> None:
    rcfg = cfg.revisit
    uwb = UwbRanging(
        cfg.uwb, np.random.default_rng(0), scene=structure.raycasting_scene if cfg.sim.nlos else None
    )
    camera = Camera(cfg.camera)
    need = cfg.sim.min_anchors_in_reach
    for w in waypoints:
        p = np.asarray(w.position_m)
        at = f"{w.label} at ({p[0]:.1f}, {p[1]:.1f}, {p[2]:.1f}) m"
        if p[2] < rcfg.min_height_m:
            raise fail(f"{at} is below revisit.min_height_m = {rcfg.min_height_m:g} m")
        if inside_structure(structure, p):
            raise fail(f"{at} is inside the structure")
        clearance = float(router.clr.distance(p[None])[0])
        if clearance < rcfg.min_clearance_m:
            raise fail(
                f"{at} is {clearance:.2f} m from the structure, closer than revisit.min_clearance_m = "
                f"{rcfg.min_clearance_m:g} m"
            )
        n = uwb.anchors_in_reach(p)
        if n < need:
            raise fail(
                f"{at} has only {n} UWB anchor(s) in reach (need sim.min_anchors_in_reach = {need}; "
                f"uwb.max_range_m = {cfg.uwb.max_range_m:g})"
            )
        world_from_body = RigidTransform(Rotation.from_matrix(rot_z(w.yaw_rad)), p)
        _, _, seen = camera.project(np.asarray(w.look_at_m)[None], camera.world_from_cam(world_from_body))
        if not seen[0]:
            raise fail(
                f"{at}: its look_at_m is outside the camera's view at yaw_rad = {w.yaw_rad:.3f} "
                f"(or beyond camera.max_range_m = {cfg.camera.max_range_m:g} m)"
            )


def _knots(
    home3: F64,
    waypoints: Sequence[RevisitWaypoint],
    pad_s: float,
    router: _Router,
    pcfg: PlannerConfig,
    fail: Any,
) -> Knots:
    kn = Knots()
    clr = router.clr
    kn.start(home3, float(clr.bearing(home3[None])[0]), "takeoff")
    first = np.asarray(waypoints[0].position_m)
    up = np.array([home3[0], home3[1], first[2]])
    if not router.straight_clear(home3, up):
        raise fail(
            f"the vertical take-off at home ({home3[0]:.1f}, {home3[1]:.1f}) is not clear of the structure"
        )
    kn.go(up[None], clr.bearing(up[None]), pcfg.takeoff_speed_mps, "takeoff")
    prev = "the take-off"
    for w in waypoints:
        p = np.asarray(w.position_m)
        pts = router.route(kn.here, p)
        if pts is None:
            raise fail(f"no collision-free route from {prev} to {w.label}")
        if len(pts) > 1:
            kn.go(pts[:-1], clr.bearing(pts[:-1]), pcfg.transit_speed_mps, "transit")
        kn.go(p[None], np.array([w.yaw_rad]), pcfg.transit_speed_mps, "transit")
        kn.hold(w.hold_s + 2.0 * pad_s, "inspect", w.yaw_rad)
        prev = w.label
    above = np.array([home3[0], home3[1], kn.here[2]])
    pts = router.route(kn.here, above)
    if pts is None:
        raise fail(f"no collision-free route from {prev} back above home ({home3[0]:.1f}, {home3[1]:.1f})")
    kn.go(pts, clr.bearing(pts), pcfg.transit_speed_mps, "transit")
    kn.go(home3[None], clr.bearing(home3[None]), pcfg.landing_speed_mps, "landing")
    return kn


def _holds(agent: AgentPlan, waypoints: Sequence[RevisitWaypoint], pad_s: float) -> tuple[RevisitHold, ...]:
    """The hold knots are the ones whose leg is labelled "inspect": the reference rests on the waypoint
    from one pad after the knot until one pad before the next."""
    kt = agent.waypoint_t_s
    idx = [i for i, lab in enumerate(agent.labels) if lab == "inspect"]
    assert len(idx) == len(waypoints)
    return tuple(
        RevisitHold(w, float(kt[i] + pad_s), float(kt[i + 1] - pad_s)) for i, w in zip(idx, waypoints)
    )


def _describe(waypoints: Sequence[RevisitWaypoint]) -> str:
    ids = ", ".join(str(w.defect_id) for w in waypoints)
    return f"revisit of defect(s) {ids}"
