"""A whole mission's configuration: one frozen schema composed of every part's own config.

`configs/*.toml` fill it (strictly: unknown keys and out-of-range values are errors naming the file and the
key). Each table maps to the config dataclass of the module that owns it, so a part's settings are defined
and documented in one place, next to the code that uses them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from aerial_common.config import load_config, spec
from flightsim.estimation.config import EskfConfig
from flightsim.log.writer import LogRates
from flightsim.planning.config import PlannerConfig, RevisitConfig
from flightsim.planning.coverage import CoverageConfig
from flightsim.sensors.baro import BaroConfig
from flightsim.sensors.camera import CameraConfig
from flightsim.sensors.gnss import GnssConfig
from flightsim.sensors.imu import ImuConfig
from flightsim.sensors.uwb import UwbConfig
from flightsim.vehicle.attitude import AttitudeConfig
from flightsim.vehicle.hexacopter import VehicleConfig
from flightsim.vehicle.mpc import MpcConfig
from flightsim.world.defects import DefectConfig
from flightsim.world.scene import SceneConfig
from flightsim.world.structure import StructureConfig
from flightsim.world.wind import WindConfig


@dataclass(frozen=True)
class SimConfig:
    """How the closed loop is stepped and recorded."""

    ground_init_s: float = spec(
        3.0, lo=0.5, hi=60.0, doc="time on the pad, rotors idle, while the EKF initialises"
    )
    record_rate_hz: float = spec(20.0, lo=1.0, hi=100.0, doc="rate of the metrics/plot time series")
    nlos: bool = spec(True, doc="UWB non-line-of-sight bias from the structure mesh (off: free space)")
    min_anchors_in_reach: int = spec(3, lo=3, hi=16, doc="planned path must see at least this many anchors")


@dataclass(frozen=True)
class GeoreferenceConfig:
    """WGS84 position of the site origin (anchor A1) and the compass heading of the site's +x axis."""

    latitude_deg: float = spec(lo=-90.0, hi=90.0)
    longitude_deg: float = spec(lo=-180.0, hi=180.0)
    height_m: float = spec(0.0, lo=-500.0, hi=9000.0, doc="ellipsoidal height of the origin")
    heading_deg: float = spec(90.0, lo=0.0, hi=360.0, doc="compass bearing of +x (90 = +x points east)")


@dataclass(frozen=True)
class LogConfig:
    """What `flightsim fly` writes to the MCAP flight log."""

    enabled: bool = spec(True, doc="write OUT/mission.mcap")
    camera_rate_hz: float = spec(1.0, lo=0.0, hi=60.0, doc="frames logged per second per agent (0: none)")
    compression: str = spec("zstd", choices=("zstd", "lz4", "none"))
    split_per_agent: bool = spec(False, doc="one file per agent instead of topic prefixes in one file")
    ground_truth: bool = spec(True, doc="true poses and defects on /truth/... topics (a real log lacks them)")
    rates: LogRates = spec(default_factory=LogRates)
    start_time_utc: str = spec("2026-06-01T10:00:00Z", doc="fixed mission start: logs stay deterministic")


@dataclass(frozen=True)
class MissionConfig:
    name: str = spec("mission", doc="mission name, used in reports and the log")
    seed: int = spec(0, lo=0, hi=2**63 - 1)
    structure: StructureConfig = spec(default_factory=StructureConfig)
    planner: PlannerConfig = spec(default_factory=PlannerConfig)
    vehicle: VehicleConfig = spec(default_factory=VehicleConfig)
    attitude: AttitudeConfig = spec(default_factory=AttitudeConfig)
    mpc: MpcConfig = spec(default_factory=MpcConfig)
    wind: WindConfig = spec(default_factory=WindConfig)
    imu: ImuConfig = spec(default_factory=ImuConfig)
    uwb: UwbConfig = spec(default_factory=UwbConfig)
    estimator: EskfConfig = spec(default_factory=EskfConfig)
    baro: BaroConfig = spec(default_factory=BaroConfig)
    gnss: GnssConfig = spec(default_factory=GnssConfig)
    sim: SimConfig = spec(default_factory=SimConfig)
    camera: CameraConfig = spec(default_factory=CameraConfig)
    scene: SceneConfig = spec(default_factory=SceneConfig)
    defects: DefectConfig = spec(default_factory=DefectConfig)
    log: LogConfig = spec(default_factory=LogConfig)
    coverage: CoverageConfig = spec(default_factory=CoverageConfig)
    revisit: RevisitConfig = spec(default_factory=RevisitConfig)
    georeference: GeoreferenceConfig | None = None

    def validate(self) -> None:
        vfov = self.camera.vfov_deg
        if self.camera.fy_px is not None:
            vfov = math.degrees(2 * math.atan(self.camera.height / (2 * self.camera.fy_px)))
        if abs(self.planner.camera_aperture_deg - vfov) > 0.5:
            raise ValueError(
                f"planner.camera_aperture_deg = {self.planner.camera_aperture_deg:g} must match the camera's "
                f"vertical field of view ({vfov:.1f}°): the slice spacing is derived from it"
            )
        if self.scene.anchors_m != self.uwb.anchors_m:
            raise ValueError(
                "scene.anchors_m (the posts drawn) must equal uwb.anchors_m (the ranging anchors)"
            )
        if self.gnss.enabled and self.georeference is None:
            raise ValueError("gnss.enabled needs a [georeference] (the WGS84 position of the site origin)")
        if self.log.camera_rate_hz > self.camera.fps:
            raise ValueError(
                f"log.camera_rate_hz = {self.log.camera_rate_hz:g} exceeds camera.fps = {self.camera.fps:g}"
            )


def load_mission(path: str | Path, overrides: dict[str, Any] | None = None) -> MissionConfig:
    return load_config(path, MissionConfig, overrides)
