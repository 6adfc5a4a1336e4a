"""The filter's delay buffer: a ring of past states, and the records of what was fused into each.

Delayed measurements. The filter keeps a ring buffer (`buffer_s`) of nominal states, covariances, IMU
samples, the transition matrix Φ of each step and the linear record (H, P⁻Hᵀ, S, ν) of every update fused
into each entry. A range measured at t < now is gated and fused into the buffered state at or just before t
(its prediction extrapolated by v·Δt to the exact measurement time, Δt < one IMU period) — the same gate
decision and the same update the filter would have made on time. The later entries are then brought up to
date in one of two ways (`delayed_update`):
- "carry" (default): the correction is carried forward through the stored Φ's. Larsen et al.
  ("Incorporation of time delayed measurements in a discrete-time Kalman filter", IEEE CDC 1998) carry it
  through M = Π (I − K_i H_i) Φ_i; here the same product acts on a = cov(δx_j, z̃) (z̃ the delayed
  innovation), and the innovation's variance S and mean ν are updated across the later updates as well
  (fixed-lag smoothing of the measured state), which makes it exact for the linearised filter: a_j = Φ_j
  a_{j−1}; each later update (H, P⁻Hᵀ, S_e, ν_e) already fused into entry j changes them by c = H a:
  a −= P⁻Hᵀ c/S_e, S −= c²/S_e, ν −= c ν_e/S_e; then entry j gets δx = a ν/S and P −= a aᵀ/S. Each passed
  record is rewritten as if the delayed update had come first, so a later delayed range can pass it in
  turn. A linear Kalman filter's posterior does not depend on the order of its updates, so this is the
  on-time result up to Φ staying linearised at the state it was first computed at, the attitude-reset
  Jacobian left out of a, and the later updates not being gated again (all second order in the correction;
  tests/test_eskf.py bounds the difference). It costs one 15×15 matrix-vector product, a rank-1 update and an
  injection per later entry instead of a whole propagation step. A zero-velocity update in between, or
  entries already pending re-propagation, fall back to:
- "repropagate": the later buffer entries are re-propagated from their stored IMU samples and their
  updates replayed (and gated again) — the exact on-time result of the nonlinear filter. Re-propagation is
  lazy: several ranges arriving in one step cost one re-propagation, paid by the next `propagate` or
  `estimate`.
Ranges older than the buffer are dropped (counted as stale).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from flightsim.interfaces import HeightMeasurement, RangeMeasurement

F64 = NDArray[np.float64]


# What was fused into an entry after its propagation, replayed when the entry is re-propagated.
@dataclass(frozen=True, slots=True)
class RangeEvent:
    meas: RangeMeasurement
    dt_extra: float  # measurement time − the entry's time (< one IMU period)


@dataclass(frozen=True, slots=True)
class ZeroVelocityEvent:
    pass


@dataclass(frozen=True, slots=True)
class InflateEvent:
    variance: float  # added to the position (m²) and velocity (m²/s²) variances


@dataclass(frozen=True, slots=True)
class HeightEvent:
    meas: HeightMeasurement


Event = RangeEvent | ZeroVelocityEvent | InflateEvent | HeightEvent


@dataclass(slots=True)
class UpdateRecord:
    """The linear record of one scalar update fused into an entry: H, P⁻Hᵀ, S and ν. A carried correction
    that passes the update rewrites it as if the delayed update had come first."""

    h_row: F64
    pht: F64
    s: float
    nu: float


class DelayBuffer:
    """Ring buffer indexed by a monotonic step counter k (slot k % size): time, nominal state, covariance,
    the Φ of the step that produced each entry, the IMU sample (as arrays and as Python floats), and per
    entry the events fused into it and their linear records (None for an update a carried correction
    cannot pass: a zero-velocity update)."""

    def __init__(self, size: int, n_state: int, n_error: int) -> None:
        self.size = size
        self.t = np.zeros(size)
        self.x = np.zeros((size, n_state))
        self.p = np.zeros((size, n_error, n_error))
        self.phi = np.zeros((size, n_error, n_error))
        self.gyro = np.zeros((size, 3))
        self.acc = np.zeros((size, 3))
        self.imu_py: list[tuple[float, ...]] = [(0.0,) * 6] * size
        self.events: list[list[Event]] = [[] for _ in range(size)]
        self.lin: list[list[UpdateRecord | None]] = [[] for _ in range(size)]
        self.head = -1  # k of the newest entry
        self.oldest = 0
        self.dirty: int | None = None  # smallest k whose entry must be re-propagated, or None

    def find(self, t: float) -> int | None:
        """Newest buffer entry at or before t (the newest one for t in the future)."""
        k = self.head
        ts = self.t
        size = self.size
        while k >= self.oldest:
            if ts[k % size] <= t + 1e-9:
                return k
            k -= 1
        return None

    def mark_dirty(self, k: int) -> None:
        """Entries after k must be re-propagated before they are read."""
        if k < self.head:
            self.dirty = k + 1 if self.dirty is None else min(self.dirty, k + 1)


def carry_forward(buf: DelayBuffer, k: int, inject: Callable[[int, F64], None]) -> int | None:
    """Carry the update last fused into entry k forward to the head, as the linearised filter would have
    had it on time; `inject(slot, δx)` applies a correction to a slot. Returns the number of entries
    brought up to date, or None (nothing changed) where it cannot: entries pending re-propagation, or a
    zero-velocity update in between."""
    size, head = buf.size, buf.head
    if buf.dirty is not None:
        return None
    lin = buf.lin
    for j in range(k + 1, head + 1):
        if None in lin[j % size]:
            return None
    delayed = lin[k % size][-1]
    assert delayed is not None  # the update just fused into entry k
    a, s_z, nu_z = delayed.pht, delayed.s, delayed.nu
    a = a.copy()  # cov(δx_j, z̃): z̃ is the delayed update's innovation
    for j in range(k + 1, head + 1):
        s = j % size
        a = buf.phi[s] @ a
        for rec in lin[s]:
            assert rec is not None  # checked above
            h_row, pht, s_ev, nu_ev = rec.h_row, rec.pht, rec.s, rec.nu
            c = float(h_row @ a)  # cov(H_ev δx_j, z̃)
            if c == 0.0:
                continue
            # The later update's record as if the delayed one had come first (so a later delayed
            # update can pass it too), then the delayed innovation as seen after the later update.
            rec.pht = pht - a * (c / s_z)
            rec.s = s_ev - c * c / s_z
            rec.nu = nu_ev - c * nu_z / s_z
            a = a - pht * (c / s_ev)
            nu_z -= c * nu_ev / s_ev
            s_z -= c * c / s_ev
        buf.p[s] -= (a[:, None] * a) * (1.0 / s_z)
        inject(s, a * (nu_z / s_z))
    return head - k
