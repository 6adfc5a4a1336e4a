"""The planner's result: slices, per-agent plans with their timed references, and the mission plan."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from flightsim.planning.config import PlannerConfig
from flightsim.planning.trajectory import SmoothTrajectory

F64 = NDArray[np.float64]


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
