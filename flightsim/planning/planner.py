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

from dataclasses import replace

import numpy as np
from numpy.typing import NDArray

from aerial_common.errors import ConfigError
from flightsim.planning.columns import link_columns
from flightsim.planning.config import PlannerConfig, PlanningError
from flightsim.planning.plan import AgentPlan, MissionPlan, Segment, SliceInfo
from flightsim.planning.routes import build_routes
from flightsim.planning.slicing import (
    Clearance,
    build_slice,
    slice_heights_m,
    slice_spacing_m,
    slice_structure,
)
from flightsim.world.structure import Structure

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


def plan_mission(structure: Structure, cfg: PlannerConfig) -> MissionPlan:
    """Plan the C-CPP mission over the band [z_start_m, z_end_m] for `cfg.n_agents` agents."""
    try:
        cfg.validate()
    except ValueError as exc:
        raise ConfigError(f"planner: {exc}") from None
    notes: list[str] = []
    slices = []
    clr = Clearance(structure)
    for z in slice_heights_m(cfg):
        s = build_slice(structure, float(z), cfg, clr)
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
    columns = link_columns(slices, cfg.safety_distance_m)
    agents, more = build_routes(structure, cfg, slices, columns, cfg.n_agents)
    n = cfg.n_agents
    worst = max(agents, key=lambda a: a.flight_time_s)
    if worst.flight_time_s > cfg.flight_time_budget_s:
        needed = None
        for m in range(n + 1, cfg.max_agents + 1):
            cand, cand_notes = build_routes(structure, cfg, slices, columns, m)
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
