"""The planning configurations: the planner's (`[planner]`) and the revisit flights' (`[revisit]`)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from aerial_common.config import spec
from aerial_common.errors import UserError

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


@dataclass(frozen=True)
class RevisitConfig:
    """How a revisit is flown and checked (the route's speeds and smoothing are the planner's)."""

    min_height_m: float = spec(1.5, lo=0.0, hi=500.0, doc="lowest allowed waypoint (site z)")
    min_clearance_m: float = spec(2.0, lo=0.1, hi=100.0, doc="closest a waypoint may be to the structure")
    transit_clearance_m: float | None = spec(
        None, lo=0.1, hi=100.0, doc="routes keep this from the structure; None: planner's ratio·Ω"
    )
    max_detour_radius_m: float = spec(60.0, lo=1.0, hi=1000.0, doc="widest arc about the tower axis")
    max_hold_s: float = spec(600.0, lo=0.1, hi=3600.0, doc="longest hold accepted from the file")
    frames: Literal["holds", "all"] = spec("holds", doc="log frames only during the holds, or all flight")
