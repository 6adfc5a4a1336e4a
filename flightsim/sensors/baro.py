"""Barometric altimeter: height above the take-off pad with white noise and a slowly drifting offset.

Why it is here: all UWB anchors of the paper's site stand at z = 0, so near the ground (take-off and
landing) the ranges barely observe height (∂r/∂z = z/r → 0) and an IMU-only vertical drifts — in gusts the
estimate can wander metres while the vehicle lands. Every autopilot carries a barometer for exactly this;
the paper's lesson is to fuse several sources. Figures: a MEMS barometer (MS5611 class) shows ≈ 0.1 m of
noise at 20 Hz and decimetres of drift over minutes (weather, temperature, prop wash).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from aerial_common.config import spec
from flightsim.interfaces import BodyState, HeightMeasurement


@dataclass(frozen=True)
class BaroConfig:
    enabled: bool = spec(True, doc="fuse barometric height in the EKF")
    rate_hz: float = spec(20.0, lo=0.5, hi=200.0)
    noise_sigma_m: float = spec(0.12, lo=0.0, hi=5.0, doc="white noise per sample")
    drift_random_walk: float = spec(0.01, lo=0.0, hi=1.0, doc="m/√s: offset random walk after zeroing")
    reported_sigma_m: float = spec(0.3, lo=0.01, hi=10.0, doc="σ given to the estimator (noise + drift)")


class Barometer:
    def __init__(self, cfg: BaroConfig, rng: np.random.Generator, pad_height_m: float) -> None:
        self.cfg = cfg
        self._rng = rng
        self._z0 = float(pad_height_m)
        self._offset = 0.0
        self._period = 1.0 / cfg.rate_hz
        self._next_t = 0.0

    def measure(self, state: BodyState) -> HeightMeasurement | None:
        """A height sample when one is due at `state.t`, else None."""
        if state.t + 1e-9 < self._next_t:
            return None
        self._next_t += self._period
        self._offset += (
            self.cfg.drift_random_walk * math.sqrt(self._period) * float(self._rng.standard_normal())
        )
        noise = self.cfg.noise_sigma_m * float(self._rng.standard_normal())
        return HeightMeasurement(
            state.t, float(state.position_m[2]) - self._z0 + self._offset + noise, self.cfg.reported_sigma_m
        )
