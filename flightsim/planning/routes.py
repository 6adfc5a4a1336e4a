"""Routes: each agent's knots (take-off, approach, inspection of its columns, departure, landing) and
their smoothing into timed references (steps 5–6 of the planner's algorithm, flightsim.planning.planner)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import linear_sum_assignment

from flightsim.planning.columns import Column, allocate, column_name
from flightsim.planning.config import PlannerConfig, PlanningError
from flightsim.planning.plan import AgentPlan, Segment
from flightsim.planning.slicing import (
    Clearance,
    Group,
    Slice,
)
from flightsim.planning.trajectory import SmoothTrajectory
from flightsim.world.structure import Structure

F64 = NDArray[np.float64]


def line(a: F64, b: F64, step: float) -> F64:
    """Points from a (excluded) to b (included) every <= step."""
    n = max(int(np.ceil(np.linalg.norm(b - a) / step)), 1)
    u = np.arange(1, n + 1) / n
    return a + u[:, None] * (b - a)


def _walk_until_clear(
    group: Group, s0: float, sense: int, target: F64, clr: Clearance, min_dist: float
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


@dataclass
class Knots:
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


def _arc_starts(col: Column, slices: list[Slice], s0_first: float, order: list[int]) -> dict[int, float]:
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
    kn: Knots,
    col: Column,
    slices: list[Slice],
    arc: int,
    n_arcs: int,
    starts: dict[int, float],
    order: list[int],
    cfg: PlannerConfig,
) -> tuple[Group, float, int]:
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
    kn: Knots, target: F64, group: Group, s_target: float, sense: int, clr: Clearance, cfg: PlannerConfig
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
        pts = line(here, target, 1.0)
        kn.go(pts, clr.bearing(pts), cfg.transit_speed_mps, "transit")
        return
    walk = _walk_until_clear(group, s_target, -sense, here, clr, min_d)
    if walk is None:
        raise PlanningError(f"no collision-free transit to the contour at z = {group.z:.1f} m")
    walk = walk[::-1]
    xy = group.at(walk)
    pts = np.column_stack([xy, np.full(len(xy), group.z)])
    first = line(here, pts[0], 1.0)
    kn.go(first, clr.bearing(first), cfg.transit_speed_mps, "transit")
    kn.go(pts[1:], group.yaw_at(xy[1:]), cfg.transit_speed_mps, "transit")


def _depart(
    kn: Knots, target: F64, group: Group, s_here: float, sense: int, clr: Clearance, cfg: PlannerConfig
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
    pts = line(kn.here, target, 1.0)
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


def _check_homes(homes: list[F64], z_top: float, clr: Clearance, cfg: PlannerConfig) -> None:
    for k, h in enumerate(homes):
        col = np.column_stack([np.full(50, h[0]), np.full(50, h[1]), np.linspace(0.0, z_top + 1.0, 50)])
        d = float(clr.distance(col).min())
        if d < cfg.safety_distance_m:
            raise PlanningError(
                f"home of agent{k + 1} at ({h[0]:.1f}, {h[1]:.1f}) comes {d:.1f} m from the structure, "
                f"inside the safety distance Ω = {cfg.safety_distance_m:g} m; move it (planner.homes)"
            )


def build_routes(
    structure: Structure, cfg: PlannerConfig, slices: list[Slice], columns: list[Column], n: int
) -> tuple[list[AgentPlan], list[str]]:
    clr = Clearance(structure)
    homes, notes = _homes(structure, cfg, n)
    z_top = max(s.z for s in slices)
    _check_homes(homes, z_top, clr, cfg)
    works = allocate(columns, slices, cfg, n)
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

    knots: dict[int, Knots] = {}
    inspect_start: dict[int, float] = {}
    descr: dict[int, str] = {}
    for a in range(n):
        w = agent_work.get(a)
        home3 = np.array([homes[a][0], homes[a][1], 0.0])
        kn = Knots()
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
            name = column_name(col, slices)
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

    agents = trajectories(knots, descr, homes, clr, cfg)
    return agents, notes


def trajectories(
    knots: dict[int, Knots], descr: dict[int, str], homes: list[F64], clr: Clearance, cfg: PlannerConfig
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
