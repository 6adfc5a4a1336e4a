"""The estimator's configuration (`[estimator]`), its counters and its not-yet-initialised error."""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Literal, NamedTuple

from aerial_common.config import spec
from flightsim.sensors.imu import ImuConfig


class NotInitialisedError(RuntimeError):
    """The estimator has not yet had enough IMU samples and ranges to initialise."""


@dataclass(frozen=True)
class EskfConfig:
    # IMU noise model (mirror of ImuConfig; see `with_imu_noise`).
    imu_rate_hz: float = spec(100.0, lo=1.0, hi=2000.0, doc="nominal IMU rate (sizes the buffer)")
    gyro_noise_density: float = spec(3.394e-4, lo=0.0, hi=1.0, doc="rad/s/√Hz")
    gyro_bias_random_walk: float = spec(3.8785e-5, lo=0.0, hi=1.0, doc="rad/s²/√Hz")
    accel_noise_density: float = spec(4.0e-3, lo=0.0, hi=10.0, doc="m/s²/√Hz")
    accel_bias_random_walk: float = spec(6.0e-3, lo=0.0, hi=10.0, doc="m/s³/√Hz")
    gyro_turn_on_bias_sigma: float = spec(0.0087, lo=0.0, hi=1.0, doc="initial b_g σ when not at rest")
    accel_turn_on_bias_sigma: float = spec(0.196, lo=0.0, hi=10.0, doc="initial horizontal b_a σ")
    gravity_mps2: float = spec(9.81, lo=9.7, hi=9.9)
    process_noise_scale: float = spec(1.0, lo=0.1, hi=100.0, doc="multiplies all IMU noise PSDs")
    discretisation: Literal["series", "van_loan"] = spec("series", doc="van_loan: exact, slow reference")
    # Ranges.
    range_sigma_m: float | None = spec(None, lo=0.001, hi=10.0, doc="None: use each range's sigma_m")
    gate_sigma: float = spec(3.5, lo=1.0, hi=100.0, doc="innovation gate, in σ of the innovation")
    recovery_window: int = spec(20, lo=0, hi=10000, doc="ranges looked back on; 0 disables recovery")
    recovery_reject_fraction: float = spec(0.6, lo=0.1, hi=1.0, doc="rejected share that inflates P")
    estimate_range_biases: bool = spec(False, doc="augment the state with one range bias per anchor")
    range_bias_sigma_m: float = spec(0.05, lo=0.0, hi=5.0, doc="initial σ of each range bias")
    range_bias_random_walk: float = spec(1e-4, lo=0.0, hi=1.0, doc="m/√s")
    # Delays.
    handle_delay: bool = spec(True, doc="False: fuse every range as if measured now (for comparison)")
    buffer_s: float = spec(0.5, lo=0.02, hi=10.0, doc="how far back a delayed range can be fused")
    delayed_update: Literal["carry", "repropagate"] = spec(
        "carry", doc="carry: correction carried through the stored Φ's; repropagate: exact, slower"
    )
    # Initialisation.
    init_min_imu_samples: int = spec(50, lo=1, hi=10000)
    init_window_s: float = spec(1.0, lo=0.05, hi=30.0, doc="ranges used for multilateration")
    init_min_anchors: int = spec(4, lo=3, hi=64)
    init_min_ranges: int = spec(8, lo=3, hi=10000)
    init_min_height_m: float = spec(0.0, lo=-1000.0, hi=1000.0, doc="z bound that excludes the mirror")
    init_height_prior_m: float | None = spec(None, lo=-1000.0, hi=1000.0, doc="take-off height prior")
    init_height_prior_sigma_m: float = spec(0.3, lo=0.001, hi=100.0)
    init_position_sigma_max_m: float = spec(3.0, lo=0.01, hi=1000.0, doc="cap on the initial σ")
    init_inlier_sigma: float = spec(3.0, lo=1.0, hi=100.0, doc="normalised residual of an init inlier")
    init_max_residual_sigma: float = spec(2.0, lo=0.5, hi=100.0, doc="RMS normalised inlier residual")
    initial_yaw_rad: float = spec(0.0, lo=-7.0, hi=7.0, doc="operator's known take-off heading")
    initial_yaw_sigma_rad: float = spec(0.0873, lo=1e-4, hi=3.2)
    init_velocity_sigma_mps: float = spec(0.05, lo=1e-4, hi=100.0, doc="when at rest")
    init_moving_velocity_sigma_mps: float = spec(
        0.1, lo=1e-3, hi=100.0, doc="added to the fitted velocity's σ when not at rest"
    )
    init_moving_tilt_sigma_rad: float = spec(
        0.1, lo=1e-4, hi=1.0, doc="levelling σ when not at rest (unknown acceleration ≈ g·σ)"
    )
    static_gyro_std_radps: float = spec(0.02, lo=0.0, hi=10.0, doc="at rest if the gyro std is below")
    static_accel_std_mps2: float = spec(0.25, lo=0.0, hi=50.0, doc="at rest if the accel std is below")
    static_gyro_mean_radps: float = spec(0.05, lo=0.0, hi=10.0, doc="at rest only if |mean gyro| is below")
    init_min_inlier_fraction: float = spec(0.5, lo=0.0, hi=1.0, doc="share of window ranges that must fit")
    init_max_speed_mps: float = spec(30.0, lo=0.1, hi=1000.0, doc="reject a fitted speed above")
    init_static_timeout_s: float = spec(5.0, lo=0.0, hi=600.0, doc="quiet IMU: try a moving fit after")
    zero_velocity_before_take_off: bool = spec(True, doc="ZUPTs from a rest init until the first motion")
    zero_velocity_after_landing: bool = spec(True, doc="ZUPTs again once landed (quiet, near start z)")
    landed_quiet_s: float = spec(1.0, lo=0.1, hi=60.0, doc="IMU quiet this long before a landing counts")
    landed_height_tolerance_m: float = spec(1.0, lo=0.0, hi=100.0, doc="est. z above the start z allowed")
    zupt_sigma_mps: float = spec(0.02, lo=1e-4, hi=1.0)
    zupt_period_s: float = spec(0.1, lo=0.02, hi=2.0, doc="IMU window per motion test and ZUPT")
    motion_accel_mps2: float = spec(0.15, lo=0.01, hi=5.0, doc="| |f̄ − b_a| − g | above: moving")
    motion_gyro_radps: float = spec(0.05, lo=0.001, hi=5.0, doc="|ω̄ − b_g| above: moving")
    record_nis: bool = spec(True, doc="keep (t, anchor, NIS, accepted) of every range")

    @property
    def gate_chi2(self) -> float:
        return self.gate_sigma**2


def with_imu_noise(cfg: EskfConfig, imu: ImuConfig) -> EskfConfig:
    """`cfg` with its IMU noise figures taken from the sensor's configuration."""
    return replace(
        cfg,
        imu_rate_hz=imu.rate_hz,
        gyro_noise_density=imu.gyro_noise_density,
        gyro_bias_random_walk=imu.gyro_bias_random_walk,
        accel_noise_density=imu.accel_noise_density,
        accel_bias_random_walk=imu.accel_bias_random_walk,
        gyro_turn_on_bias_sigma=imu.gyro_turn_on_bias_sigma,
        accel_turn_on_bias_sigma=imu.accel_turn_on_bias_sigma,
        gravity_mps2=imu.gravity_mps2,
    )


class NisRecord(NamedTuple):
    """One range the gate saw: its time, anchor, normalised innovation squared and the gate's verdict."""

    t: float
    anchor_id: int
    nis: float
    accepted: bool


@dataclass
class EskfStats:
    propagations: int = 0
    accepted: int = 0
    rejected: int = 0  # by the innovation gate
    stale: int = 0  # older than the buffer
    gate_recoveries: int = 0
    init_ranges: int = 0
    zero_velocity_updates: int = 0
    landings: int = 0
    repropagated_steps: int = 0
    carried_steps: int = 0  # buffer entries brought up to date by a carried correction
    nis: list[NisRecord] = field(default_factory=list)
