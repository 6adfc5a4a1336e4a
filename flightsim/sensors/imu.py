"""IMU sensor model: gyroscope and accelerometer with white noise, turn-on bias and drifting bias.

Units: rad/s, m/s², s. Frames: the true state's `world_from_body` maps body FLU to the site frame (z up);
the IMU is at the body origin with its axes on the body axes.

Measurement model (as RotorS' ADIS16448 plugin, whose figures are the defaults):

    gyro  = ω_b + b_g + n_g
    accel = R^T (a_w − g_w) + b_a + n_a,     g_w = (0, 0, −g)

so a vehicle at rest on level ground reads +g on body z. The white noise is discretised for the sample rate:
σ_d = density / √dt. Each bias is a constant turn-on part (drawn once, σ_turn_on) plus a first-order
Gauss–Markov process driven by the bias random walk density σ_b with correlation time τ:

    b_{k+1} = e^{−dt/τ} b_k + σ_b √(τ/2 · (1 − e^{−2dt/τ})) w_k

which tends to a random walk (σ_b √dt per step) as τ → ∞ (`bias_model = "random_walk"`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal, NamedTuple

import numpy as np
from numpy.typing import NDArray

from aerial_common.config import spec
from flightsim.interfaces import BodyState, ImuSample

F64 = NDArray[np.float64]

GRAVITY_MPS2 = 9.81


@dataclass(frozen=True)
class ImuConfig:
    """IMU noise figures (defaults: ADIS16448 as in RotorS). Densities are continuous-time (per √Hz)."""

    rate_hz: float = spec(100.0, lo=1.0, hi=2000.0, doc="sample rate; `measure` is called at this rate")
    gyro_noise_density: float = spec(3.394e-4, lo=0.0, hi=1.0, doc="rad/s/√Hz")
    gyro_bias_random_walk: float = spec(3.8785e-5, lo=0.0, hi=1.0, doc="rad/s²/√Hz, drives the bias")
    gyro_bias_correlation_s: float = spec(1000.0, lo=1.0, hi=1e6, doc="Gauss–Markov correlation time")
    gyro_turn_on_bias_sigma: float = spec(0.0087, lo=0.0, hi=1.0, doc="rad/s, constant per power-up")
    accel_noise_density: float = spec(4.0e-3, lo=0.0, hi=10.0, doc="m/s²/√Hz")
    accel_bias_random_walk: float = spec(6.0e-3, lo=0.0, hi=10.0, doc="m/s³/√Hz, drives the bias")
    accel_bias_correlation_s: float = spec(300.0, lo=1.0, hi=1e6, doc="Gauss–Markov correlation time")
    accel_turn_on_bias_sigma: float = spec(0.196, lo=0.0, hi=10.0, doc="m/s², constant per power-up")
    bias_model: Literal["gauss_markov", "random_walk"] = spec("gauss_markov")
    gravity_mps2: float = spec(GRAVITY_MPS2, lo=9.7, hi=9.9)

    @property
    def dt_s(self) -> float:
        return 1.0 / self.rate_hz


class ImuBiases(NamedTuple):
    gyro_radps: F64
    accel_mps2: F64


def _gm_coefficients(dt: float, tau: float, rw: float, model: str) -> tuple[float, float]:
    """(decay, step σ) of the discretised bias process over dt."""
    if model == "random_walk":
        return 1.0, rw * math.sqrt(dt)
    decay = math.exp(-dt / tau)
    return decay, rw * math.sqrt(0.5 * tau * (1.0 - decay * decay))


class Imu:
    """Samples an IMU from the true body state. Randomness only from the injected generator."""

    def __init__(self, cfg: ImuConfig, rng: np.random.Generator) -> None:
        self.cfg = cfg
        self._rng = rng
        dt = cfg.dt_s
        self._sigma_gyro = cfg.gyro_noise_density / math.sqrt(dt)
        self._sigma_accel = cfg.accel_noise_density / math.sqrt(dt)
        self._turn_on_gyro = rng.normal(0.0, cfg.gyro_turn_on_bias_sigma, 3)
        self._turn_on_accel = rng.normal(0.0, cfg.accel_turn_on_bias_sigma, 3)
        self._turn_on_gyro_py = tuple(self._turn_on_gyro.tolist())
        self._turn_on_accel_py = tuple(self._turn_on_accel.tolist())
        self._drift_gyro = np.zeros(3)
        self._drift_accel = np.zeros(3)
        self._g_world = np.array([0.0, 0.0, -cfg.gravity_mps2])
        self._t_last: float | None = None
        self._coeff_dt = -1.0
        self._coeffs = (1.0, 0.0, 1.0, 0.0)

    @property
    def true_biases(self) -> ImuBiases:
        """Current total biases (turn-on + drift), body frame: the ground truth for scoring an estimator."""
        return ImuBiases(self._turn_on_gyro + self._drift_gyro, self._turn_on_accel + self._drift_accel)

    def _advance_biases(self, dt: float) -> None:
        if dt <= 0.0:
            return
        if dt != self._coeff_dt:  # the loop runs at a fixed rate, so this is computed once
            c = self.cfg
            dg, sg = _gm_coefficients(dt, c.gyro_bias_correlation_s, c.gyro_bias_random_walk, c.bias_model)
            da, sa = _gm_coefficients(dt, c.accel_bias_correlation_s, c.accel_bias_random_walk, c.bias_model)
            self._coeffs = (dg, sg, da, sa)
            self._coeff_dt = dt
        dg, sg, da, sa = self._coeffs
        w0, w1, w2, w3, w4, w5 = self._rng.standard_normal(6).tolist()
        gx, gy, gz = self._drift_gyro.tolist()
        ax, ay, az = self._drift_accel.tolist()
        self._drift_gyro = np.array([dg * gx + sg * w0, dg * gy + sg * w1, dg * gz + sg * w2])
        self._drift_accel = np.array([da * ax + sa * w3, da * ay + sa * w4, da * az + sa * w5])

    def measure(self, state: BodyState) -> ImuSample:
        """One IMU sample at `state.t`. The bias drifts over the time since the previous call."""
        # The white noise is that of the configured sample interval (the sensor's own output rate); the bias
        # process follows the actual elapsed time so an irregular caller still gets the right drift.
        if self._t_last is not None:
            self._advance_biases(state.t - self._t_last)
        self._t_last = state.t
        # Python floats throughout: numpy calls on 3-vectors cost more than the arithmetic, at the IMU rate.
        n0, n1, n2, n3, n4, n5 = self._rng.standard_normal(6).tolist()
        (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = state.world_from_body.tolist()
        gx, gy, gz = self._g_world.tolist()
        ax, ay, az = state.acceleration_mps2.tolist()
        ax, ay, az = ax - gx, ay - gy, az - gz
        # Specific force in body axes, Rᵀ (a − g).
        fx = r00 * ax + r10 * ay + r20 * az
        fy = r01 * ax + r11 * ay + r21 * az
        fz = r02 * ax + r12 * ay + r22 * az
        wx, wy, wz = state.omega_body_radps.tolist()
        tgx, tgy, tgz = self._turn_on_gyro_py
        tax, tay, taz = self._turn_on_accel_py
        dgx, dgy, dgz = self._drift_gyro.tolist()
        dax, day, daz = self._drift_accel.tolist()
        sg, sa = self._sigma_gyro, self._sigma_accel
        gyro = np.array([wx + tgx + dgx + sg * n0, wy + tgy + dgy + sg * n1, wz + tgz + dgz + sg * n2])
        accel = np.array([fx + tax + dax + sa * n3, fy + tay + day + sa * n4, fz + taz + daz + sa * n5])
        return ImuSample(t=state.t, gyro_radps=gyro, accel_mps2=accel)
