"""Rest detection: when the vehicle rests on the ground, so that the filter fuses zero velocity.

On the ground (zero-velocity updates). On the anchors' plane the ranges cannot hold the vertical, so while the
vehicle rests the filter fuses v = 0 (σ `zupt_sigma_mps`, every `zupt_period_s`): from a rest initialisation
until the IMU first shows motion (the mean specific force leaves g by `motion_accel_mps2`, the mean rate
exceeds `motion_gyro_radps`, or the zero-velocity innovation fails a χ² test), and again after a landing —
IMU quiet for `landed_quiet_s` with the estimated height within `landed_height_tolerance_m` of the start. A
quiet IMU alone is not enough (uniform flight is quiet too); the height condition and the χ² test keep the
updates off a vehicle that is still descending or drifting.
"""

from __future__ import annotations

import math
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from flightsim.estimation.config import EskfConfig
from flightsim.estimation.state import X_BA, X_BG

F64 = NDArray[np.float64]

RestVerdict = Literal["moving", "wait", "landed", "resting"]


class RestDetector:
    """The motion test, one window of `zupt_period_s` at a time, and the on-the-ground state it keeps.

    The window's sums (specific force xyz, rate xyz) are running Python floats: this runs at the IMU rate,
    and the window is summed in arrival order and divided by its length, as np.mean over the samples does.
    """

    def __init__(self, cfg: EskfConfig) -> None:
        self.cfg = cfg
        self.window_len = max(int(round(cfg.zupt_period_s * cfg.imu_rate_hz)), 2)
        self.on_ground = False  # resting on the ground: zero-velocity updates apply
        self.quiet_windows = 0
        self._n = 0
        self._sum = [0.0] * 6

    def add(self, gyro: list[float], acc: list[float]) -> bool:
        """Add one IMU sample to the window; True when the window is full (then call `decide`)."""
        sums = self._sum
        sums[0] += acc[0]
        sums[1] += acc[1]
        sums[2] += acc[2]
        sums[3] += gyro[0]
        sums[4] += gyro[1]
        sums[5] += gyro[2]
        self._n += 1
        return self._n >= self.window_len

    def decide(self, x: F64, z_start_m: float) -> RestVerdict:
        """The verdict on the full window, against the nominal state `x` (its biases and height), and a new
        window started. "resting" or "landed" (just now): fuse zero velocity; "moving" or "wait" (quiet, but
        not yet a landing): do not."""
        cfg = self.cfg
        sums = self._sum
        n = self._n
        bgx, bgy, bgz, bax, bay, baz = x[X_BG.start : X_BA.stop].tolist()
        fx, fy, fz = sums[0] / n - bax, sums[1] / n - bay, sums[2] / n - baz
        wx, wy, wz = sums[3] / n - bgx, sums[4] / n - bgy, sums[5] / n - bgz
        self._sum = [0.0] * 6
        self._n = 0
        quiet = (
            abs(math.sqrt(fx * fx + fy * fy + fz * fz) - cfg.gravity_mps2) <= cfg.motion_accel_mps2
            and math.sqrt(wx * wx + wy * wy + wz * wz) <= cfg.motion_gyro_radps
        )
        if not quiet:
            self.moving()
            return "moving"
        if self.on_ground:
            return "resting"
        # After a landing: quiet for a while, and back near the height it started from.
        self.quiet_windows += 1
        if (
            not cfg.zero_velocity_after_landing
            or self.quiet_windows * cfg.zupt_period_s < cfg.landed_quiet_s
            or x[2] > z_start_m + cfg.landed_height_tolerance_m
        ):
            return "wait"
        self.on_ground = True
        return "landed"

    def moving(self) -> None:
        """The vehicle moves (the motion test, or a zero-velocity update that failed its χ² test)."""
        self.on_ground = False
        self.quiet_windows = 0
