"""Typed state records and the small interfaces the simulation loop composes.

Units: SI (m, s, rad, N, kg). Frames: site (z up), body FLU, camera OpenCV — see aerial_common.frames.
Rotations inside the loop are 3x3 matrices `world_from_body` (fast for small numpy work); quaternions
appear only at the log seam.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

F64 = NDArray[np.float64]


def _z3() -> F64:
    return np.zeros(3)


@dataclass
class BodyState:
    """True state of the vehicle (ground truth). Mutable: the plant updates it in place each step."""

    t: float
    position_m: F64 = field(default_factory=_z3)
    velocity_mps: F64 = field(default_factory=_z3)
    world_from_body: F64 = field(default_factory=lambda: np.eye(3))
    omega_body_radps: F64 = field(default_factory=_z3)
    acceleration_mps2: F64 = field(default_factory=_z3)  # world frame, of the last step (for the IMU)
    rotor_speed_radps: F64 = field(default_factory=lambda: np.zeros(6))


@dataclass(frozen=True)
class TrajectoryPoint:
    """One sample of a timed reference."""

    t: float
    position_m: F64
    velocity_mps: F64
    acceleration_mps2: F64
    yaw_rad: float
    yaw_rate_radps: float = 0.0


class Reference(Protocol):
    """A timed reference trajectory; `sample` is valid for any t (clamped to its ends)."""

    @property
    def duration_s(self) -> float: ...

    def sample(self, t: float) -> TrajectoryPoint: ...


@dataclass(frozen=True)
class AttitudeCommand:
    """Position controller output for the low-level attitude loop."""

    roll_rad: float
    pitch_rad: float
    yaw_rad: float
    thrust_n: float  # collective thrust along body z


@dataclass(frozen=True)
class ImuSample:
    t: float
    gyro_radps: F64  # body frame
    accel_mps2: F64  # specific force, body frame


@dataclass(frozen=True)
class RangeMeasurement:
    """A UWB two-way range. `t` is when it was measured, `t_arrival` when the estimator gets it."""

    t: float
    t_arrival: float
    anchor_id: int
    range_m: float
    sigma_m: float
    nlos: bool = False  # ground truth flag: the structure blocked the path (not visible to the estimator)


@dataclass(frozen=True)
class GnssFix:
    """One GNSS fix of the antenna (at the body origin), site frame. `status`: "single" (standalone),
    "rtk" (carrier-phase fixed), "float" (RTK without a fixed solution) or "none" (no fix: NaN position).
    `sigma_m`: the σ the receiver reports per site axis (x, y horizontal; z vertical)."""

    t: float
    position_m: F64
    sigma_m: F64
    status: str
    satellites: int


@dataclass(frozen=True)
class NavEstimate:
    """Estimator output: what the controller flies on and what the log records."""

    t: float
    position_m: F64
    velocity_mps: F64
    world_from_body: F64
    gyro_bias_radps: F64
    accel_bias_mps2: F64
    covariance: F64  # 15x15 error-state covariance: dp, dv, dtheta, dbg, dba


class Controller(Protocol):
    def update(self, t: float, estimate: NavEstimate, reference: Reference) -> AttitudeCommand: ...


class WindField(Protocol):
    def velocity(self, t: float, position_m: F64) -> F64:
        """Wind velocity (m/s, site frame) at time t (called with non-decreasing t) and position."""
        ...


class Estimator(Protocol):
    def propagate(self, imu: ImuSample) -> None: ...

    def update_range(self, meas: RangeMeasurement) -> bool:
        """Fuse one range; False when the innovation gate rejected it."""
        ...

    def estimate(self) -> NavEstimate: ...


class LogSink(Protocol):
    """Receives everything the loop produces. The MCAP writer implements it; a null sink drops all."""

    def imu(self, agent: str, sample: ImuSample) -> None: ...

    def uwb_range(self, agent: str, meas: RangeMeasurement) -> None: ...

    def gnss_fix(self, agent: str, fix: GnssFix) -> None: ...

    def estimate(self, agent: str, est: NavEstimate) -> None: ...

    def truth(self, agent: str, state: BodyState) -> None: ...

    def close(self) -> None: ...


class NullSink:
    def imu(self, agent: str, sample: ImuSample) -> None:
        pass

    def uwb_range(self, agent: str, meas: RangeMeasurement) -> None:
        pass

    def gnss_fix(self, agent: str, fix: GnssFix) -> None:
        pass

    def estimate(self, agent: str, est: NavEstimate) -> None:
        pass

    def truth(self, agent: str, state: BodyState) -> None:
        pass

    def close(self) -> None:
        pass


@dataclass(frozen=True)
class HeightMeasurement:
    """Barometric height above the take-off pad (the barometer is zeroed on the pad before take-off)."""

    t: float
    height_m: float
    sigma_m: float
