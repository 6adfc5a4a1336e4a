"""A whole mission's configuration: one frozen schema composed of every part's own config.

`configs/*.toml` fill it (strictly: unknown keys and out-of-range values are errors naming the file and the
key). Each table maps to the config dataclass of the module that owns it, so a part's settings are defined
and documented in one place, next to the code that uses them.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from aerial_common.config import load_config, spec
from flightsim.attitude import AttitudeConfig
from flightsim.eskf import EskfConfig
from flightsim.imu import ImuConfig
from flightsim.mpc import MpcConfig
from flightsim.planner import PlannerConfig
from flightsim.structure import StructureConfig
from flightsim.uwb import UwbConfig
from flightsim.vehicle import VehicleConfig
from flightsim.wind import WindConfig


@dataclass(frozen=True)
class SimConfig:
    """How the closed loop is stepped and recorded."""

    ground_init_s: float = spec(3.0, lo=0.5, hi=60.0, doc="time on the pad, rotors idle, while the EKF initialises")
    settle_s: float = spec(2.0, lo=0.0, hi=60.0, doc="time after the last landing before the run ends")
    record_rate_hz: float = spec(20.0, lo=1.0, hi=100.0, doc="rate of the metrics/plot time series")
    nlos: bool = spec(True, doc="UWB non-line-of-sight bias from the structure mesh (off: free space)")
    min_anchors_in_reach: int = spec(3, lo=3, hi=16, doc="planned path must see at least this many anchors")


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
    sim: SimConfig = spec(default_factory=SimConfig)


def load_mission(path: str | Path, overrides: dict[str, Any] | None = None) -> MissionConfig:
    return load_config(path, MissionConfig, overrides)
