"""Smooth timed reference trajectories: a timed polyline low-pass filtered into a C2 motion.

Units: seconds, metres, radians; positions in the site frame (z up), yaw = heading of body x, CCW from +x.

The planner hands over knots (t_k, p_k, yaw_k): a polyline flown at piecewise-constant speed, with holds
where two consecutive knots coincide. Its velocity jumps at every knot, so it is not flyable as such.
`SmoothTrajectory` convolves it in time with two cascaded box (moving-average) filters of lengths
T1 >= T2 — the FIR trajectory-smoothing scheme of CNC interpolators (Biagiotti & Melchiorri, "FIR filters
for online trajectory planning with time- and frequency-domain specifications", 2012):

- one box turns each velocity step Δv into a ramp of slope Δv/T1 — a trapezoidal speed profile; the
  second turns the acceleration steps into ramps (an S-curve), so position, velocity and acceleration are
  continuous and jerk is bounded by Δv/(T1·T2);
- the kernel is non-negative, so the smoothed path stays in the convex hull of the raw path over a
  ±(T1+T2)/2 window: no overshoot, corners are rounded towards their inside, a vertical take-off never
  dips below the ground;
- straight legs at constant speed are reproduced exactly; a circle of radius R flown at speed v comes out
  with radius R·sinc(vT1/2R)·sinc(vT2/2R) (a 2.5 cm shrink for R = 9 m, v = 1 m/s, T1 = 2 s, T2 = 1 s).

The convolution is evaluated exactly, not by resampling: with P1, P2 the first and second antiderivatives
of the piecewise-linear raw signal x (scipy PPoly), x*B_T1*B_T2 (t) = [P2(t+h1+h2) − P2(t+h1−h2) −
P2(t−h1+h2) + P2(t−h1−h2)] / (T1·T2), h = T/2; velocity uses P1 and acceleration x itself. Yaw (unwrapped)
goes through the same filters after a slope limiter, so the yaw rate never exceeds the given bound.

The trajectory starts and ends at rest: the raw signal is padded with holds of (T1+T2)/2 at both ends.
`sample(t)` clamps t to [0, duration_s]; `sample_many(ts)` is the vectorised form.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.interpolate import PPoly

from flightsim.interfaces import TrajectoryPoint

F64 = NDArray[np.float64]

__all__ = ["SmoothTrajectory", "TrajectorySamples", "limit_slope"]

# Combination weights of the four shifted antiderivative evaluations (see module docstring).
_SIGNS = np.array([1.0, -1.0, -1.0, 1.0])


@dataclass(frozen=True)
class TrajectorySamples:
    """Vectorised samples of a trajectory: M times."""

    t_s: F64  # (M,)
    position_m: F64  # (M, 3)
    velocity_mps: F64  # (M, 3)
    acceleration_mps2: F64  # (M, 3)
    yaw_rad: F64  # (M,) unwrapped
    yaw_rate_radps: F64  # (M,)


def limit_slope(t_s: ArrayLike, y: ArrayLike, max_rate: float) -> F64:
    """Limit |dy/dt| between knots to `max_rate`, centred: the mean of a forward and a backward
    rate-limited pass, so a step becomes a ramp centred on it rather than one that lags behind."""
    t = np.asarray(t_s, dtype=float)
    y = np.asarray(y, dtype=float)
    if len(y) < 2 or not np.isfinite(max_rate):
        return y.copy()
    step = max_rate * np.diff(t)
    fwd = y.copy()
    for k in range(1, len(y)):
        fwd[k] = np.clip(y[k], fwd[k - 1] - step[k - 1], fwd[k - 1] + step[k - 1])
    bwd = y.copy()
    for k in range(len(y) - 2, -1, -1):
        bwd[k] = np.clip(y[k], bwd[k + 1] - step[k], bwd[k + 1] + step[k])
    return 0.5 * (fwd + bwd)


class SmoothTrajectory:
    """C2 reference from timed knots; implements flightsim.interfaces.Reference.

    Parameters
    ----------
    knot_t_s : (N,) strictly increasing knot times of the raw polyline, starting at 0.
    knot_position_m : (N, 3) knot positions (site frame). Equal consecutive positions are a hold.
    knot_yaw_rad : (N,) yaw at the knots (wrapped or not; unwrapped here).
    window_s : (T1, T2) box filter lengths, T1 >= T2 > 0.
    max_yaw_rate_radps : slope bound applied to the raw yaw before filtering.

    The knots are shifted by the pad (T1+T2)/2: knot k is reached (up to corner rounding) at
    `knot_t_s[k] + pad_s` in trajectory time; `self.knot_t_s` holds the shifted times.
    """

    def __init__(
        self,
        knot_t_s: ArrayLike,
        knot_position_m: ArrayLike,
        knot_yaw_rad: ArrayLike,
        window_s: tuple[float, float],
        max_yaw_rate_radps: float = np.inf,
    ) -> None:
        t = np.asarray(knot_t_s, dtype=float)
        p = np.asarray(knot_position_m, dtype=float)
        yaw = np.unwrap(np.asarray(knot_yaw_rad, dtype=float))
        if t.ndim != 1 or len(t) < 2 or p.shape != (len(t), 3) or yaw.shape != t.shape:
            raise ValueError("need N >= 2 knots: times (N,), positions (N, 3), yaw (N,)")
        if np.any(np.diff(t) <= 0.0) or not np.all(np.isfinite(p)) or not np.all(np.isfinite(yaw)):
            raise ValueError("knot times must be strictly increasing and all values finite")
        t1, t2 = float(window_s[0]), float(window_s[1])
        if not (t1 >= t2 > 0.0):
            raise ValueError(f"window_s must satisfy T1 >= T2 > 0, got {window_s}")
        yaw = limit_slope(t, yaw, max_yaw_rate_radps)
        self.window_s = (t1, t2)
        self.pad_s = 0.5 * (t1 + t2)
        self._h = np.array([self.pad_s, 0.5 * (t1 - t2), -0.5 * (t1 - t2), -self.pad_s])
        self.knot_t_s = t + self.pad_s
        self.knot_position_m = p
        self.knot_yaw_rad = yaw
        self._duration = float(t[-1] + 2.0 * self.pad_s)
        # Raw signal y = [x, y, z, yaw], piecewise linear, held constant one extra pad beyond both ends
        # so every shifted evaluation falls inside the breakpoints.
        y = np.column_stack([p, yaw])
        tt = np.concatenate([[-self.pad_s], self.knot_t_s, [self._duration + self.pad_s]])
        yy = np.vstack([y[:1], y, y[-1:]])
        tt = np.concatenate([[tt[0] - 1.0], tt, [tt[-1] + 1.0]])
        yy = np.vstack([yy[:1], yy, yy[-1:]])
        slope = np.diff(yy, axis=0) / np.diff(tt)[:, None]
        raw = PPoly(np.stack([slope, yy[:-1]]), tt)
        p1 = raw.antiderivative(1)
        p2 = raw.antiderivative(2)
        # One piecewise cubic carrying [P2 | P1 | x] side by side: a single PPoly call per sample.
        c = np.zeros((4, len(tt) - 1, 12))
        c[:, :, 0:4] = p2.c
        c[1:, :, 4:8] = p1.c
        c[2:, :, 8:12] = raw.c
        self._pp = PPoly(c, tt, extrapolate=True)

    @property
    def duration_s(self) -> float:
        return self._duration

    def _eval(self, ts: F64) -> F64:
        """(M, 12): smoothed [position, yaw], their rates, their second derivatives."""
        # np.minimum/np.maximum rather than np.clip: the same values without clip's Python-level dispatch
        # (this runs at the MPC rate).
        tq = (np.minimum(np.maximum(ts, 0.0), self._duration)[:, None] + self._h).ravel()
        q = self._pp(tq).reshape(len(ts), 4, 12)
        # [x*B*B (from P2) | (x*B*B)' (from P1) | (x*B*B)'' (from x)]
        return (_SIGNS @ q) / (self.window_s[0] * self.window_s[1])

    def sample_many(self, ts: ArrayLike) -> TrajectorySamples:
        ts = np.atleast_1d(np.asarray(ts, dtype=float))
        comb = self._eval(ts)
        vel, acc = comb[:, 4:8], comb[:, 8:12]
        if ts.size and (ts.min() < 0.0 or ts.max() > self._duration):  # at rest outside [0, duration]
            outside = ((ts < 0.0) | (ts > self._duration))[:, None]
            vel = np.where(outside, 0.0, vel)
            acc = np.where(outside, 0.0, acc)
        return TrajectorySamples(
            t_s=ts,
            position_m=comb[:, 0:3],
            velocity_mps=vel[:, 0:3],
            acceleration_mps2=acc[:, 0:3],
            yaw_rad=comb[:, 3],
            yaw_rate_radps=vel[:, 3],
        )

    def sample(self, t: float) -> TrajectoryPoint:
        # Scalar path kept lean: the MPC samples its whole horizon every control step.
        t = float(t)
        comb = self._eval(np.array([t]))[0]
        if 0.0 <= t <= self._duration:
            vel, acc = comb[4:8], comb[8:12]
        else:
            vel = acc = np.zeros(4)
        return TrajectoryPoint(
            t=t,
            position_m=comb[0:3],
            velocity_mps=vel[0:3],
            acceleration_mps2=acc[0:3],
            yaw_rad=float(comb[3]),
            yaw_rate_radps=float(vel[3]),
        )

    @staticmethod
    def window_for(
        knot_t_s: ArrayLike, knot_position_m: ArrayLike, max_accel_mps2: float, min_t1_s: float = 0.5
    ) -> tuple[float, float]:
        """Filter lengths that keep |acceleration| near `max_accel_mps2`: T1 = largest velocity jump at a
        knot / a_max (the trapezoid's ramp), T2 = T1/2. Two jumps inside one window can add up, so callers
        check the result (see `max_acceleration`)."""
        t = np.asarray(knot_t_s, dtype=float)
        p = np.asarray(knot_position_m, dtype=float)
        v = np.diff(p, axis=0) / np.diff(t)[:, None]
        v = np.vstack([np.zeros(3), v, np.zeros(3)])
        jump = float(np.max(np.linalg.norm(np.diff(v, axis=0), axis=1)))
        t1 = max(jump / max_accel_mps2, min_t1_s)
        return t1, 0.5 * t1

    def max_acceleration(self, dt_s: float = 0.05) -> float:
        s = self.sample_many(np.arange(0.0, self._duration + dt_s, dt_s))
        return float(np.max(np.linalg.norm(s.acceleration_mps2, axis=1)))
