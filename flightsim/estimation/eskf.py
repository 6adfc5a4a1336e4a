"""UWB-inertial error-state EKF (MSF style) at the IMU rate, with delayed-measurement handling.

Units: SI (m, s, rad). Frames: site frame (z up) for position and velocity, body FLU for the IMU, and
`world_from_body` (3x3) for attitude. Gravity g_w = (0, 0, −g).

State. Nominal: position p, velocity v, attitude R = world_from_body, gyro bias b_g, accel bias b_a and,
with `estimate_range_biases`, one constant range bias per anchor. Error state (in this order, the order of
`NavEstimate.covariance`): δp, δv, δθ, δb_g, δb_a [, δb_r]. The attitude error is local (body frame):
R_true = R · Exp(δθ), as in MSF and Solà's "Quaternion kinematics for the error-state Kalman filter".

Propagation (`propagate`, every IMU sample): the nominal state is integrated with the mean of the previous
and the current sample (attitude by the exact SO(3) exponential, velocity/position by the trapezoid); the
error dynamics are discretised to third order in dt (flightsim.estimation.discretise).

Ranges (`update_range`): h = ‖p − a‖ (+ b_r), scalar sequential updates with a χ² innovation gate
(ν²/S ≤ gate_sigma², one degree of freedom; 3.5 σ by default). A gate can lock a filter out: once it is
confidently wrong it rejects the good ranges that would correct it. So when more than
`recovery_reject_fraction` of the last `recovery_window` ranges were rejected — more than NLOS behind a tower
explains — the position and velocity variances are widened by the median rejected innovation squared (m²,
and m²/s² for velocity), so the ranges pass again and pull the filter back.

Delayed measurements go into the buffered state at their measurement time and are brought forward
(flightsim.estimation.buffer); the filter initialises itself from its first data
(flightsim.estimation.initialise) and fuses zero velocity while it rests on the ground
(flightsim.estimation.rest). The propagation's discretisation is in flightsim.estimation.discretise.
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np
from numpy.typing import ArrayLike, NDArray

from flightsim.estimation.buffer import (
    DelayBuffer,
    Event,
    HeightEvent,
    InflateEvent,
    RangeEvent,
    UpdateRecord,
    ZeroVelocityEvent,
    carry_forward,
)
from flightsim.estimation.config import EskfConfig, EskfStats, NisRecord, NotInitialisedError
from flightsim.estimation.discretise import discretise_series, discretise_van_loan, exp_so3_entries
from flightsim.estimation.initialise import Fix, imu_quiet, initial_state, multilaterate
from flightsim.estimation.rest import RestDetector
from flightsim.estimation.state import (
    BA_,
    BG_,
    F_BLOCKS,
    N_CORE,
    NX_CORE,
    P_,
    TH_,
    V_,
    X_BA,
    X_BG,
    X_P,
    X_R,
    X_V,
)
from flightsim.interfaces import HeightMeasurement, ImuSample, NavEstimate, RangeMeasurement

F64 = NDArray[np.float64]


class Eskf:
    """Error-state EKF fusing IMU samples and UWB ranges. Implements flightsim.interfaces.Estimator.

    `anchors_m` must be the coordinates the ranging uses (`UwbConfig.anchors_m`). `initial_yaw_rad`
    overrides the configured take-off heading (per agent). Feed every IMU sample to `propagate` and every
    range, when it arrives, to `update_range`; `estimate()` is valid once `is_initialised`. `stats` counts
    accepted/rejected/stale ranges, lock-out recoveries, zero-velocity updates and re-propagated steps.
    """

    def __init__(self, cfg: EskfConfig, anchors_m: ArrayLike, initial_yaw_rad: float | None = None) -> None:
        self.cfg = cfg
        self._anchors = np.asarray(anchors_m, dtype=float).reshape(-1, 3)
        self._anchors_py: list[tuple[float, ...]] = [tuple(a) for a in self._anchors.tolist()]
        self._n_anchor = len(self._anchors)
        self._aug = cfg.estimate_range_biases
        self._ne = N_CORE + (self._n_anchor if self._aug else 0)
        self._nx = NX_CORE + (self._n_anchor if self._aug else 0)
        self._yaw0 = cfg.initial_yaw_rad if initial_yaw_rad is None else float(initial_yaw_rad)
        self._g = np.array([0.0, 0.0, -cfg.gravity_mps2])
        self._gz = -cfg.gravity_mps2
        self.stats = EskfStats()
        # |innovation| of each recent range, −1 for an accepted one.
        self._recent: deque[float] = deque(maxlen=max(cfg.recovery_window, 1))

        n = self._ne
        s = cfg.process_noise_scale
        q = np.zeros(n)
        q[V_] = s * cfg.accel_noise_density**2
        q[TH_] = s * cfg.gyro_noise_density**2
        q[BG_] = s * cfg.gyro_bias_random_walk**2
        q[BA_] = s * cfg.accel_bias_random_walk**2
        if self._aug:
            q[N_CORE:] = cfg.range_bias_random_walk**2
        self._q = q
        self._discretise = discretise_van_loan if cfg.discretisation == "van_loan" else discretise_series
        # F's constant blocks are set once; the attitude-dependent ones each step.
        self._f = np.zeros((n, n))
        self._f[P_, V_] = np.eye(3)
        self._f[TH_, BG_] = -np.eye(3)
        # Flat indices of F's attitude-dependent blocks δv/δθ, δv/δb_a, δθ/δθ, each row-major.
        self._f_idx = np.concatenate(
            [
                (np.arange(r.start, r.stop)[:, None] * n + np.arange(c.start, c.stop)).ravel()
                for r, c in F_BLOCKS
            ]
        )

        self._buf = DelayBuffer(max(int(math.ceil(cfg.buffer_s * cfg.imu_rate_hz)) + 2, 4), self._nx, n)
        self._g_reset = np.eye(n)  # attitude-reset Jacobian, its off-diagonal attitude block set per use

        self._init_imu: deque[ImuSample] = deque(maxlen=max(cfg.init_min_imu_samples, 1) * 4)
        self._init_ranges: deque[RangeMeasurement] = deque(maxlen=2000)
        self._init_new_range = False
        self._rest = RestDetector(cfg)
        self._rest_detection = cfg.zero_velocity_before_take_off or cfg.zero_velocity_after_landing
        self._z_start = 0.0  # the height the filter initialised at (the take-off pad)

    # ------------------------------------------------------------------------------------------ interface
    @property
    def is_initialised(self) -> bool:
        return self._buf.head >= 0

    @property
    def rejected_count(self) -> int:
        return self.stats.rejected

    def nis_history(self) -> F64:
        """(N, 4) array of (t, anchor_id, NIS, accepted) for every range the gate saw."""
        if not self.stats.nis:
            return np.zeros((0, 4))
        return np.asarray(self.stats.nis, dtype=float)

    def propagate(self, imu: ImuSample) -> None:
        if not self.is_initialised:
            self._init_imu.append(imu)
            if self._init_new_range:  # a least-squares try only when a range has come in since the last
                self._try_initialise()
            return
        self._ensure(self._buf.head)
        src = self._buf.head
        if imu.t <= self._buf.t[src % self._buf.size]:
            return  # duplicate or out-of-order sample: nothing to integrate
        dst = src + 1
        d = dst % self._buf.size
        self._buf.events[d].clear()
        self._buf.lin[d].clear()
        gyro = np.asarray(imu.gyro_radps, dtype=float).tolist()
        acc = np.asarray(imu.accel_mps2, dtype=float).tolist()
        self._buf.gyro[d] = gyro
        self._buf.acc[d] = acc
        self._buf.imu_py[d] = (*gyro, *acc)
        self._buf.t[d] = imu.t
        self._step(src, dst)
        self._buf.head = dst
        self._buf.oldest = max(self._buf.oldest, dst - self._buf.size + 1)
        self.stats.propagations += 1
        if self._rest_detection:
            self._rest_detector(gyro, acc)

    def update_range(self, meas: RangeMeasurement) -> bool:
        """Fuse one range at its measurement time. False when gated out (or older than the buffer)."""
        if not self.is_initialised:
            if meas.range_m > 0.0 and 0 <= meas.anchor_id < self._n_anchor:
                self._init_ranges.append(meas)
                self.stats.init_ranges += 1
                self._init_new_range = True
                self._try_initialise()
                return True
            return False
        if not 0 <= meas.anchor_id < self._n_anchor:
            return False
        if self.cfg.handle_delay:
            k = self._buf.find(meas.t)
            if k is None:
                self.stats.stale += 1
                return False
            self._ensure(k)
            dt_extra = meas.t - float(self._buf.t[k % self._buf.size])  # a Python float: scalar maths below
        else:
            k = self._buf.head
            self._ensure(k)
            dt_extra = 0.0
        event = RangeEvent(meas, dt_extra)
        self._buf.events[k % self._buf.size].append(event)
        if not self._fuse_range(k, event, replay=False):
            return False
        self._bring_forward(k)
        return True

    def update_height(self, meas: HeightMeasurement) -> bool:
        """Fuse a barometric height above the take-off pad (the pad is the initialisation height).
        Before initialisation it is ignored. False when gated out."""
        if not self.is_initialised:
            return False
        k = self._buf.find(meas.t) if self.cfg.handle_delay else self._buf.head
        if k is None:
            self.stats.stale += 1
            return False
        self._ensure(k)
        event = HeightEvent(meas)
        self._buf.events[k % self._buf.size].append(event)
        if not self._fuse_height(k, event, replay=False):
            return False
        self._bring_forward(k)
        return True

    def _fuse_height(self, k: int, event: HeightEvent, replay: bool) -> bool:
        meas = event.meas
        s = k % self._buf.size
        p_cov = self._buf.p[s]
        pht = p_cov[:, 2].copy()  # H = e_z on position
        s_inn = float(pht[2]) + meas.sigma_m * meas.sigma_m
        nu = meas.height_m - (float(self._buf.x[s, 2]) - self._z_start)
        if not replay and nu * nu / s_inn > self.cfg.gate_chi2:
            return False
        h_row = np.zeros(self._ne)
        h_row[2] = 1.0
        self._buf.lin[s].append(UpdateRecord(h_row, pht, s_inn, nu))
        p_cov -= (pht[:, None] * pht) * (1.0 / s_inn)
        self._inject(s, pht * (nu / s_inn))
        return True

    def estimate(self) -> NavEstimate:
        if not self.is_initialised:
            raise NotInitialisedError("the estimator has not initialised yet (needs IMU samples and ranges)")
        self._ensure(self._buf.head)
        s = self._buf.head % self._buf.size
        x = self._buf.x[s, :NX_CORE].copy()  # one copy; the fields are views of it (called every step)
        return NavEstimate(
            t=float(self._buf.t[s]),
            position_m=x[X_P],
            velocity_mps=x[X_V],
            world_from_body=x[X_R].reshape(3, 3),
            gyro_bias_radps=x[X_BG],
            accel_bias_mps2=x[X_BA],
            covariance=self._buf.p[s, :N_CORE, :N_CORE].copy(),
        )

    def range_biases_m(self) -> F64:
        """Estimated per-anchor range biases (zeros when the state is not augmented)."""
        if not self._aug or not self.is_initialised:
            return np.zeros(self._n_anchor)
        self._ensure(self._buf.head)
        return self._buf.x[self._buf.head % self._buf.size, NX_CORE:].copy()

    def full_covariance(self) -> F64:
        """The whole error-state covariance, range biases included."""
        if not self.is_initialised:
            raise NotInitialisedError("the estimator has not initialised yet")
        self._ensure(self._buf.head)
        return self._buf.p[self._buf.head % self._buf.size].copy()

    # ------------------------------------------------------------------------------------ propagation
    def _step(self, src: int, dst: int) -> None:
        """Entry dst from entry src and the IMU samples stored in both.

        The nominal state and F's state-dependent blocks are computed on Python floats: for 3-vectors and
        3×3 matrices a numpy call costs more than the arithmetic, and this runs at the IMU rate (and again
        for re-propagated entries). Φ, Q_d and the covariance stay numpy (15×15)."""
        size = self._buf.size
        s, d = src % size, dst % size
        dt = float(self._buf.t[d] - self._buf.t[s])
        x = self._buf.x[s]
        xn = self._buf.x[d]
        (px, py, pz, vx, vy, vz, r00, r01, r02, r10, r11, r12, r20, r21, r22,
         bgx, bgy, bgz, bax, bay, baz) = x[:NX_CORE].tolist()  # fmt: skip
        g0x, g0y, g0z, f0x, f0y, f0z = self._buf.imu_py[s]
        g1x, g1y, g1z, f1x, f1y, f1z = self._buf.imu_py[d]
        wx = 0.5 * (g0x + g1x) - bgx
        wy = 0.5 * (g0y + g1y) - bgy
        wz = 0.5 * (g0z + g1z) - bgz
        a0x, a0y, a0z = f0x - bax, f0y - bay, f0z - baz
        a1x, a1y, a1z = f1x - bax, f1y - bay, f1z - baz
        e00, e01, e02, e10, e11, e12, e20, e21, e22 = exp_so3_entries(wx * dt, wy * dt, wz * dt)
        # R1 = R Exp(ω dt)
        q00 = r00 * e00 + r01 * e10 + r02 * e20
        q01 = r00 * e01 + r01 * e11 + r02 * e21
        q02 = r00 * e02 + r01 * e12 + r02 * e22
        q10 = r10 * e00 + r11 * e10 + r12 * e20
        q11 = r10 * e01 + r11 * e11 + r12 * e21
        q12 = r10 * e02 + r11 * e12 + r12 * e22
        q20 = r20 * e00 + r21 * e10 + r22 * e20
        q21 = r20 * e01 + r21 * e11 + r22 * e21
        q22 = r20 * e02 + r21 * e12 + r22 * e22
        # Specific force in the site frame plus gravity, at both ends of the interval.
        gz = self._gz
        w0x = r00 * a0x + r01 * a0y + r02 * a0z
        w0y = r10 * a0x + r11 * a0y + r12 * a0z
        w0z = r20 * a0x + r21 * a0y + r22 * a0z + gz
        w1x = q00 * a1x + q01 * a1y + q02 * a1z
        w1y = q10 * a1x + q11 * a1y + q12 * a1z
        w1z = q20 * a1x + q21 * a1y + q22 * a1z + gz
        h = 0.5 * dt
        c = dt * dt / 6.0  # position for a linearly varying acceleration over the interval
        if self._aug:
            xn[NX_CORE:] = x[NX_CORE:]
        xn[:NX_CORE] = (
            px + dt * vx + c * (2.0 * w0x + w1x),
            py + dt * vy + c * (2.0 * w0y + w1y),
            pz + dt * vz + c * (2.0 * w0z + w1z),
            vx + h * (w0x + w1x),
            vy + h * (w0y + w1y),
            vz + h * (w0z + w1z),
            q00, q01, q02, q10, q11, q12, q20, q21, q22,
            bgx, bgy, bgz, bax, bay, baz,
        )  # fmt: skip

        # F's attitude-dependent blocks: δv̇ = −R [ā]x δθ − R δb_a, δθ̇ = −[ω̄]x δθ − δb_g.
        amx, amy, amz = 0.5 * (a0x + a1x), 0.5 * (a0y + a1y), 0.5 * (a0z + a1z)
        f = self._f
        # One scatter into the three blocks (row-major within each; see `F_BLOCKS`).
        f.put(self._f_idx, (
            r02 * amy - r01 * amz, r00 * amz - r02 * amx, r01 * amx - r00 * amy,
            r12 * amy - r11 * amz, r10 * amz - r12 * amx, r11 * amx - r10 * amy,
            r22 * amy - r21 * amz, r20 * amz - r22 * amx, r21 * amx - r20 * amy,
            -r00, -r01, -r02, -r10, -r11, -r12, -r20, -r21, -r22,
            0.0, wz, -wy, -wz, 0.0, wx, wy, -wx, 0.0,
        ))  # fmt: skip
        phi, qd = self._discretise(f, self._q, dt)
        self._buf.phi[d] = phi
        pn = phi @ self._buf.p[s] @ phi.T
        pn += qd
        self._buf.p[d] = pn
        if dst % 256 == 0:  # keep R orthonormal against round-off (one Newton step of the polar factor)
            r1 = xn[X_R].reshape(3, 3)
            xn[X_R] = (1.5 * r1 - 0.5 * r1 @ r1.T @ r1).ravel()
            self._buf.p[d] = 0.5 * (pn + pn.T)

    def _ensure(self, k: int) -> None:
        """Re-propagate buffer entries up to k after a correction further back."""
        if self._buf.dirty is None or self._buf.dirty > k:
            return
        for j in range(self._buf.dirty, k + 1):
            self._step(j - 1, j)
            self.stats.repropagated_steps += 1
            self._buf.lin[j % self._buf.size].clear()
            for event in self._buf.events[j % self._buf.size]:
                self._replay(j, event)
        self._buf.dirty = k + 1 if k < self._buf.head else None

    def _replay(self, k: int, event: Event) -> None:
        if isinstance(event, RangeEvent):
            self._fuse_range(k, event, replay=True)
        elif isinstance(event, ZeroVelocityEvent):
            self._zero_velocity_update(k, replay=True)
        elif isinstance(event, HeightEvent):
            self._fuse_height(k, event, replay=True)
        else:
            idx = np.arange(6)
            self._buf.p[k % self._buf.size][idx, idx] += event.variance

    # ---------------------------------------------------------------------------------------- update
    def _fuse_range(self, k: int, event: RangeEvent, replay: bool) -> bool:
        """Fuse a range event at entry k. A replay (after re-propagation) is gated again but not counted."""
        meas, dt_extra = event.meas, event.dt_extra
        cfg = self.cfg
        s = k % self._buf.size
        x = self._buf.x[s]
        p_cov = self._buf.p[s]
        j = meas.anchor_id
        # The tag position at the measurement time and the line of sight on Python floats (3-vectors).
        px, py, pz, vx, vy, vz = x[:6].tolist()
        ax, ay, az = self._anchors_py[j]
        ex, ey, ez = px + dt_extra * vx - ax, py + dt_extra * vy - ay, pz + dt_extra * vz - az
        dist = math.sqrt(ex * ex + ey * ey + ez * ez)
        if dist < 1e-6:
            return False
        ux, uy, uz = ex / dist, ey / dist, ez / dist
        pred = dist + (x[NX_CORE + j] if self._aug else 0.0)
        # H = [uᵀ, Δt uᵀ, 0, 0, 0, (1 at the anchor's bias)]: only its first six entries and the bias one are
        # non-zero, so P Hᵀ and H P Hᵀ use those columns of P alone.
        h_pv = np.array((ux, uy, uz, dt_extra * ux, dt_extra * uy, dt_extra * uz))
        pht = p_cov[:, :6] @ h_pv
        if self._aug:
            pht += p_cov[:, N_CORE + j]
        hph = float(h_pv @ pht[:6])
        if self._aug:
            hph += float(pht[N_CORE + j])
        sigma = cfg.range_sigma_m if cfg.range_sigma_m is not None else meas.sigma_m
        s_inn = hph + sigma * sigma
        nu = meas.range_m - pred
        nis = nu * nu / s_inn
        accepted = nis <= cfg.gate_chi2
        if not replay:
            if cfg.record_nis:
                self.stats.nis.append(NisRecord(meas.t, j, nis, accepted))
            if accepted:
                self.stats.accepted += 1
            else:
                self.stats.rejected += 1
                self._check_lockout(k, abs(nu))
            if cfg.recovery_window and accepted:
                self._recent.append(-1.0)
        if not accepted:
            return False
        h_row = np.zeros(self._ne)
        h_row[:6] = h_pv
        if self._aug:
            h_row[N_CORE + j] = 1.0
        self._buf.lin[s].append(UpdateRecord(h_row, pht, s_inn, nu))
        dx = pht * (nu / s_inn)
        # outer(pht, pht)/S rather than outer(K, pht): bit-exactly symmetric, so no symmetrising needed.
        p_cov -= (pht[:, None] * pht) * (1.0 / s_inn)
        self._inject(s, dx)
        return True

    # ------------------------------------------------------------------------------ delayed updates
    def _bring_forward(self, k: int) -> None:
        """After an update fused into buffer entry k, bring the later entries up to date: carry the
        correction through the stored Φ's (see the module docstring), or else re-propagate them."""
        if k >= self._buf.head:
            return
        carried = (
            None if self.cfg.delayed_update == "repropagate" else carry_forward(self._buf, k, self._inject)
        )
        if carried is None:
            self._buf.mark_dirty(k)
        else:
            self.stats.carried_steps += carried

    def _check_lockout(self, k: int, miss_m: float) -> None:
        cfg = self.cfg
        if not cfg.recovery_window:
            return
        recent = self._recent
        recent.append(miss_m)
        misses = [a for a in recent if a >= 0.0]
        if len(recent) < recent.maxlen or len(misses) <= cfg.recovery_reject_fraction * len(recent):
            return
        # Most ranges, from several anchors, disagree with the filter: the filter is the culprit. Widen
        # position by the typical rejected innovation (and velocity by that per second) so the next ranges
        # pass the gate and pull it back.
        miss = float(np.median(misses))
        event = InflateEvent(miss * miss)
        self._buf.events[k % self._buf.size].append(event)
        self._replay(k, event)
        recent.clear()
        self.stats.gate_recoveries += 1
        self._buf.mark_dirty(k)

    def _inject(self, s: int, dx: F64) -> None:
        """Add the error-state correction to buffer slot s's nominal state and reset the error."""
        x = self._buf.x[s]
        p_cov = self._buf.p[s]
        # On Python floats, as in `_step`: R ← R Exp(δθ), the rest added.
        (px, py, pz, vx, vy, vz, r00, r01, r02, r10, r11, r12, r20, r21, r22,
         bgx, bgy, bgz, bax, bay, baz) = x[:NX_CORE].tolist()  # fmt: skip
        d0, d1, d2, d3, d4, d5, tx, ty, tz, d9, d10, d11, d12, d13, d14 = dx[:N_CORE].tolist()
        e00, e01, e02, e10, e11, e12, e20, e21, e22 = exp_so3_entries(tx, ty, tz)
        x[:NX_CORE] = (
            px + d0, py + d1, pz + d2, vx + d3, vy + d4, vz + d5,
            r00 * e00 + r01 * e10 + r02 * e20, r00 * e01 + r01 * e11 + r02 * e21,
            r00 * e02 + r01 * e12 + r02 * e22,
            r10 * e00 + r11 * e10 + r12 * e20, r10 * e01 + r11 * e11 + r12 * e21,
            r10 * e02 + r11 * e12 + r12 * e22,
            r20 * e00 + r21 * e10 + r22 * e20, r20 * e01 + r21 * e11 + r22 * e21,
            r20 * e02 + r21 * e12 + r22 * e22,
            bgx + d9, bgy + d10, bgz + d11, bax + d12, bay + d13, baz + d14,
        )  # fmt: skip
        if self._aug:
            x[NX_CORE:] += dx[N_CORE:]
        if tx * tx + ty * ty + tz * tz > 1e-8:
            # Reset Jacobian G = I − [δθ/2]x of the attitude error; below 1e-4 rad it changes P by < 1e-4
            # relative, which is not worth two matrix products per range. G P Gᵀ as two dense products
            # (the error state is small): fewer numpy calls than block-wise, which is what costs here.
            g = self._g_reset
            g[6, 7], g[6, 8] = 0.5 * tz, -0.5 * ty
            g[7, 6], g[7, 8] = -0.5 * tz, 0.5 * tx
            g[8, 6], g[8, 7] = 0.5 * ty, -0.5 * tx
            self._buf.p[s] = g @ p_cov @ g.T

    # ---------------------------------------------------------------------------------- on the ground
    def _rest_detector(self, gyro: list[float], acc: list[float]) -> None:
        """Zero-velocity updates while the vehicle rests on the ground (flightsim.estimation.rest). Fed the
        IMU sample as Python floats: this runs at the IMU rate for a test every `zupt_period_s`."""
        rest = self._rest
        if not rest.add(gyro, acc):
            return
        s = self._buf.head % self._buf.size
        verdict = rest.decide(self._buf.x[s], self._z_start)
        if verdict == "moving" or verdict == "wait":
            return
        if verdict == "landed":
            self.stats.landings += 1
        k = self._buf.head
        self._buf.events[s].append(ZeroVelocityEvent())
        if not self._zero_velocity_update(k, replay=False):
            self._buf.events[s].pop()
            rest.moving()  # the velocity is not zero after all: it is moving

    def _zero_velocity_update(self, k: int, replay: bool) -> bool:
        s = k % self._buf.size
        p_cov = self._buf.p[s]
        s_inn = p_cov[V_, V_] + self.cfg.zupt_sigma_mps**2 * np.eye(3)
        nu = -self._buf.x[s, X_V]
        if not replay and float(nu @ np.linalg.solve(s_inn, nu)) > 16.27:  # χ²(3) 99.9 %
            return False
        gain = np.linalg.solve(s_inn, p_cov[V_, :]).T
        p_cov -= gain @ p_cov[V_, :]
        self._buf.p[s] = 0.5 * (p_cov + p_cov.T)
        self._inject(s, gain @ nu)
        self._buf.lin[s].append(None)
        if not replay:
            self.stats.zero_velocity_updates += 1
        self._buf.mark_dirty(k)
        return True

    # ------------------------------------------------------------------------------------ initialisation
    def _try_initialise(self) -> None:
        """Start the filter once the data allow a fix (flightsim.estimation.initialise)."""
        cfg = self.cfg
        self._init_new_range = False
        if len(self._init_imu) < cfg.init_min_imu_samples or not self._init_ranges:
            return
        t_last = self._init_ranges[-1].t
        ranges = [m for m in self._init_ranges if m.t >= t_last - cfg.init_window_s]
        if len(ranges) < cfg.init_min_ranges or len({m.anchor_id for m in ranges}) < cfg.init_min_anchors:
            return
        t_ref = float(self._init_imu[-1].t)
        gyro = np.array([s.gyro_radps for s in self._init_imu])
        acc = np.array([s.accel_mps2 for s in self._init_imu])
        quiet = imu_quiet(cfg, gyro, acc)
        fix = multilaterate(cfg, self._anchors, ranges, t_ref, fit_velocity=False) if quiet else None
        static = fix is not None
        if fix is None:
            # Moving: a constant-velocity fit, over a full window (6 unknowns) and from 4 or more anchors.
            # With a quiet IMU only after the static fit has kept failing (uniform straight flight): a few
            # NLOS ranges can fake a velocity, and a vehicle that is waiting to take off is the usual case.
            if t_last - ranges[0].t < 0.8 * cfg.init_window_s:
                return
            if quiet and t_last - self._init_ranges[0].t < cfg.init_static_timeout_s:
                return
            fix = multilaterate(cfg, self._anchors, ranges, t_ref, fit_velocity=True)
            if fix is None or float(np.linalg.norm(fix.x[3:])) > cfg.init_max_speed_mps:
                return
        self._start(fix, gyro, acc, static)
        self._init_ranges.clear()
        self._init_imu.clear()

    def _start(self, fix: Fix, gyro: F64, acc: F64, static: bool) -> None:
        """The buffer's first entry: the initial state at the last IMU sample of the window."""
        cfg = self.cfg
        last = self._init_imu[-1]
        duration = max(float(last.t - self._init_imu[0].t), 1.0 / cfg.imu_rate_hz)
        init = initial_state(cfg, fix, gyro, acc, duration, static, self._yaw0, self._n_anchor, self._aug)
        buf = self._buf
        buf.head = 0
        buf.oldest = 0
        self._rest.on_ground = static and cfg.zero_velocity_before_take_off
        self._z_start = float(fix.x[2])
        buf.t[0] = last.t
        buf.x[0] = init.x
        buf.p[0] = init.p
        buf.gyro[0] = last.gyro_radps
        buf.acc[0] = last.accel_mps2
        buf.imu_py[0] = (*buf.gyro[0].tolist(), *buf.acc[0].tolist())
