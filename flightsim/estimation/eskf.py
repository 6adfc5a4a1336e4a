"""UWB-inertial error-state EKF (MSF style) at the IMU rate, with delayed-measurement handling.

Units: SI (m, s, rad). Frames: site frame (z up) for position and velocity, body FLU for the IMU, and
`world_from_body` (3x3) for attitude. Gravity g_w = (0, 0, −g).

State. Nominal: position p, velocity v, attitude R = world_from_body, gyro bias b_g, accel bias b_a and,
with `estimate_range_biases`, one constant range bias per anchor. Error state (in this order, the order of
`NavEstimate.covariance`): δp, δv, δθ, δb_g, δb_a [, δb_r]. The attitude error is local (body frame):
R_true = R · Exp(δθ), as in MSF and Solà's "Quaternion kinematics for the error-state Kalman filter".

Propagation (`propagate`, every IMU sample): the nominal state is integrated with the mean of the previous
and the current sample (attitude by the exact SO(3) exponential, velocity/position by the trapezoid). The
error dynamics δẋ = F δx + G n with white gyro/accel noise and random-walk biases (densities as in
`ImuConfig`; the filter models the bias as a random walk — the Gauss–Markov correlation times of the
sensor, 300–1000 s, are longer than a mission) is discretised as
    Φ = I + F dt + (F dt)²/2,
    Q_d = Q_c dt + (F Q_c + Q_c Fᵀ) dt²/2 + (F Q_c Fᵀ + (F² Q_c + Q_c F²ᵀ)/2) dt³/3
(the integral ∫ Φ(s) Q_c Φ(s)ᵀ ds to third order in dt, with Φ(s) ≈ I + F s + F² s²/2; G Q_c Gᵀ is
diagonal because R Rᵀ = I). The test suite checks it against the exact Van Loan matrix exponential
(`discretisation = "van_loan"`, the slow reference).

Ranges (`update_range`): h = ‖p − a‖ (+ b_r), scalar sequential updates with a χ² innovation gate
(ν²/S ≤ gate_sigma², one degree of freedom; 3.5 σ by default). A gate can lock a filter out: once it is
confidently wrong it rejects the good ranges that would correct it. So when more than
`recovery_reject_fraction` of the last `recovery_window` ranges were rejected — more than NLOS behind a tower
explains — the position and velocity variances are widened by the median rejected innovation squared (m²,
and m²/s² for velocity), so the ranges pass again and pull the filter back.

Delayed measurements: the filter keeps a ring buffer (`buffer_s`) of nominal states, covariances, IMU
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

Initialisation (automatic, from the first data). Once `init_min_imu_samples` IMU samples and ranges from
`init_min_anchors` distinct anchors within `init_window_s` are in, a fix comes from robust least-squares
multilateration (scipy.optimize.least_squares: soft-L1, then trimmed ordinary fits on the 3 σ inliers) with
covariance (JᵀJ)⁻¹ from the Jacobian of the last fit.
- At rest or moving: if the IMU is quiet (small gyro/accel spread and a small mean rate) the fix is of
  position alone; otherwise, or if a quiet IMU's static fit keeps failing for `init_static_timeout_s`
  (uniform straight flight), it is of position and a constant velocity over the window.
- The mirror: all the paper's anchors lie at z = 0, so a tag at height z and its mirror image at −z give the
  same ranges, and near the anchors' plane the vertical is unobservable to first order (∂r/∂z = z/r) — a few
  centimetres of positive range bias map into decimetres of height. The mirror is excluded by bounding
  z ≥ `init_min_height_m` (the vehicle is above the anchors' plane); the vertical σ is capped at
  `init_position_sigma_max_m`; a take-off from the ground should give the pad height as
  `init_height_prior_m`, which the fix uses once as a prior.
- Attitude: roll and pitch from levelling the mean specific force. At rest the mean gyro is the gyro bias and
  the accelerometer bias along gravity is |f̄| − g; the horizontal accelerometer bias is indistinguishable
  from tilt, and the initial covariance carries that correlation. Yaw is the operator's known take-off
  heading (`initial_yaw_rad`, σ `initial_yaw_sigma_rad`): UWB ranges plus an IMU observe yaw only under
  horizontal acceleration that changes direction in the body frame (a steady orbit facing the structure
  leaves yaw and the lateral accelerometer bias hard to separate), and magnetometers fail near a steel tower
  (the paper's lesson), so none is used.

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
from collections import deque
from dataclasses import dataclass, field, replace
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.linalg import expm
from scipy.optimize import least_squares

from aerial_common.config import spec
from aerial_common.frames import rotation_from_rpy
from flightsim.interfaces import HeightMeasurement, ImuSample, NavEstimate, RangeMeasurement
from flightsim.sensors.imu import ImuConfig

F64 = NDArray[np.float64]

# Error-state slices.
P_, V_, TH_, BG_, BA_ = slice(0, 3), slice(3, 6), slice(6, 9), slice(9, 12), slice(12, 15)
N_CORE = 15
# Nominal-state layout: p(3) v(3) R(9, row-major) bg(3) ba(3) [br(n)].
_XP, _XV, _XR, _XBG, _XBA = slice(0, 3), slice(3, 6), slice(6, 15), slice(15, 18), slice(18, 21)
_NX_CORE = 21
_EV_RANGE, _EV_ZUPT, _EV_INFLATE, _EV_HEIGHT = 0, 1, 2, 3
_F_BLOCKS = ((V_, TH_), (V_, BA_), (TH_, TH_))  # the blocks of F that change with every IMU sample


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
    nis: list[tuple[float, int, float, bool]] = field(default_factory=list)


# ---------------------------------------------------------------------------------------------- small math
def exp_so3(x: float, y: float, z: float) -> F64:
    """Rodrigues' formula for Exp([x, y, z]). Hand-written: scipy's Rotation.from_rotvec(...).as_matrix()
    took ~26 µs a call here against ~4 µs for this; the test suite checks it against scipy."""
    return np.array(_exp_so3_entries(x, y, z)).reshape(3, 3)


def _exp_so3_entries(x: float, y: float, z: float) -> tuple[float, ...]:
    """Exp([x, y, z]) as nine Python floats, row-major (the propagation works on floats: see `_step`)."""
    th2 = x * x + y * y + z * z
    if th2 < 1e-12:
        a = 1.0 - th2 / 6.0
        b = 0.5 - th2 / 24.0
    else:
        th = math.sqrt(th2)
        a = math.sin(th) / th
        b = (1.0 - math.cos(th)) / th2
    return (
        1.0 - b * (y * y + z * z), -a * z + b * x * y, a * y + b * x * z,
        a * z + b * x * y, 1.0 - b * (x * x + z * z), -a * x + b * y * z,
        -a * y + b * x * z, a * x + b * y * z, 1.0 - b * (x * x + y * y),
    )  # fmt: skip


def _skew(x: float, y: float, z: float) -> F64:
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def discretise_series(f: F64, q: F64, dt: float) -> tuple[F64, F64]:
    """(Φ, Q_d) for δẋ = F δx + w, E[w wᵀ] = diag(q) δ(t): Φ to O(dt²), Q_d to O(dt³) (module docstring)."""
    n = len(q)
    eye = _EYE.get(n)
    if eye is None:
        eye = _EYE[n] = np.eye(n)
    a = f * dt
    a2 = np.dot(a, a)  # F² dt²
    phi = a2 * 0.5
    phi += a
    phi += eye
    # Q_d = Q_c dt + C + Cᵀ with C = F Q_c dt²/2 + F² Q_c dt³/6 + F Q_c Fᵀ dt³/6: the series above, written
    # with as few numpy calls as possible (their overhead, not the flops, is the cost at 15×15).
    fq = f * q  # F · diag(q)
    c = fq * (0.5 * dt * dt)
    c += (a2 * q) * (dt / 6.0)
    c += np.dot(fq, a.T) * (dt * dt / 6.0)
    qd = c + c.T
    qd.flat[:: n + 1] += q * dt
    return phi, qd


_EYE: dict[int, F64] = {}


def discretise_van_loan(f: F64, q: F64, dt: float) -> tuple[F64, F64]:
    """Exact (Φ, Q_d) for constant F over dt by Van Loan's matrix exponential (reference, slow)."""
    n = len(q)
    m = np.zeros((2 * n, 2 * n))
    m[:n, :n] = -f
    m[:n, n:] = np.diag(q)
    m[n:, n:] = f.T
    e = expm(m * dt)
    phi = e[n:, n:].T
    qd = phi @ e[:n, n:]
    return phi, 0.5 * (qd + qd.T)


# --------------------------------------------------------------------------------------------- the filter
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
        self._nx = _NX_CORE + (self._n_anchor if self._aug else 0)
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
                for r, c in _F_BLOCKS
            ]
        )

        # Ring buffer indexed by a monotonic step counter k (slot k % size).
        size = max(int(math.ceil(cfg.buffer_s * cfg.imu_rate_hz)) + 2, 4)
        self._size = size
        self._t = np.zeros(size)
        self._x = np.zeros((size, self._nx))
        self._p = np.zeros((size, n, n))
        self._phi = np.zeros((size, n, n))  # Φ of the step that produced each entry
        self._g_reset = np.eye(n)  # attitude-reset Jacobian, its off-diagonal attitude block set per use
        self._gyro = np.zeros((size, 3))
        self._acc = np.zeros((size, 3))
        self._imu_py: list[tuple[float, ...]] = [(0.0,) * 6] * size  # the same samples as Python floats
        # What was fused into each entry after its propagation, replayed when the entry is re-propagated:
        # (_EV_RANGE, meas, dt_extra) | (_EV_ZUPT,) | (_EV_INFLATE, variance).
        self._events: list[list[tuple]] = [[] for _ in range(size)]
        # The linear record of each update fused into an entry, in order: [H, P⁻Hᵀ, S, ν] (scalar updates),
        # or None for an update the carried correction cannot pass (a zero-velocity update).
        self._lin: list[list[list | None]] = [[] for _ in range(size)]
        self._head = -1  # k of the newest entry
        self._oldest = 0
        self._dirty = None  # smallest k whose entry must be re-propagated, or None

        self._init_imu: deque[ImuSample] = deque(maxlen=max(cfg.init_min_imu_samples, 1) * 4)
        self._init_ranges: deque[RangeMeasurement] = deque(maxlen=2000)
        self._init_new_range = False
        self._on_ground = False  # resting on the ground: zero-velocity updates apply
        self._rest_detection = cfg.zero_velocity_before_take_off or cfg.zero_velocity_after_landing
        self._quiet_windows = 0
        self._z_start = 0.0
        # Running sums (specific force xyz, rate xyz) over the current rest-test window, as Python floats: the
        # window is summed in arrival order and divided by its length, as np.mean over the samples does.
        self._still_len = max(int(round(cfg.zupt_period_s * cfg.imu_rate_hz)), 2)
        self._still_n = 0
        self._still_sum = [0.0] * 6

    # ------------------------------------------------------------------------------------------ interface
    @property
    def is_initialised(self) -> bool:
        return self._head >= 0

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
        self._ensure(self._head)
        src = self._head
        if imu.t <= self._t[src % self._size]:
            return  # duplicate or out-of-order sample: nothing to integrate
        dst = src + 1
        d = dst % self._size
        self._events[d].clear()
        self._lin[d].clear()
        gyro = np.asarray(imu.gyro_radps, dtype=float).tolist()
        acc = np.asarray(imu.accel_mps2, dtype=float).tolist()
        self._gyro[d] = gyro
        self._acc[d] = acc
        self._imu_py[d] = (*gyro, *acc)
        self._t[d] = imu.t
        self._step(src, dst)
        self._head = dst
        self._oldest = max(self._oldest, dst - self._size + 1)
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
            k = self._find(meas.t)
            if k is None:
                self.stats.stale += 1
                return False
            self._ensure(k)
            dt_extra = meas.t - float(self._t[k % self._size])  # a Python float: scalar maths below
        else:
            k = self._head
            self._ensure(k)
            dt_extra = 0.0
        event = (_EV_RANGE, meas, dt_extra)
        self._events[k % self._size].append(event)
        if not self._fuse_range(k, event, replay=False):
            return False
        self._bring_forward(k)
        return True

    def update_height(self, meas: HeightMeasurement) -> bool:
        """Fuse a barometric height above the take-off pad (the pad is the initialisation height).
        Before initialisation it is ignored. False when gated out."""
        if not self.is_initialised:
            return False
        k = self._find(meas.t) if self.cfg.handle_delay else self._head
        if k is None:
            self.stats.stale += 1
            return False
        self._ensure(k)
        event = (_EV_HEIGHT, meas)
        self._events[k % self._size].append(event)
        if not self._fuse_height(k, event, replay=False):
            return False
        self._bring_forward(k)
        return True

    def _fuse_height(self, k: int, event: tuple, replay: bool) -> bool:
        meas = event[1]
        s = k % self._size
        p_cov = self._p[s]
        pht = p_cov[:, 2].copy()  # H = e_z on position
        s_inn = float(pht[2]) + meas.sigma_m * meas.sigma_m
        nu = meas.height_m - (float(self._x[s, 2]) - self._z_start)
        if not replay and nu * nu / s_inn > self.cfg.gate_chi2:
            return False
        h_row = np.zeros(self._ne)
        h_row[2] = 1.0
        self._lin[s].append([h_row, pht, s_inn, nu])
        p_cov -= (pht[:, None] * pht) * (1.0 / s_inn)
        self._inject(s, pht * (nu / s_inn))
        return True

    def estimate(self) -> NavEstimate:
        if not self.is_initialised:
            raise NotInitialisedError("the estimator has not initialised yet (needs IMU samples and ranges)")
        self._ensure(self._head)
        s = self._head % self._size
        x = self._x[s, :_NX_CORE].copy()  # one copy; the fields are views of it (called every step)
        return NavEstimate(
            t=float(self._t[s]),
            position_m=x[_XP],
            velocity_mps=x[_XV],
            world_from_body=x[_XR].reshape(3, 3),
            gyro_bias_radps=x[_XBG],
            accel_bias_mps2=x[_XBA],
            covariance=self._p[s, :N_CORE, :N_CORE].copy(),
        )

    def range_biases_m(self) -> F64:
        """Estimated per-anchor range biases (zeros when the state is not augmented)."""
        if not self._aug or not self.is_initialised:
            return np.zeros(self._n_anchor)
        self._ensure(self._head)
        return self._x[self._head % self._size, _NX_CORE:].copy()

    def full_covariance(self) -> F64:
        """The whole error-state covariance, range biases included."""
        if not self.is_initialised:
            raise NotInitialisedError("the estimator has not initialised yet")
        self._ensure(self._head)
        return self._p[self._head % self._size].copy()

    # ------------------------------------------------------------------------------------ propagation
    def _step(self, src: int, dst: int) -> None:
        """Entry dst from entry src and the IMU samples stored in both.

        The nominal state and F's state-dependent blocks are computed on Python floats: for 3-vectors and
        3×3 matrices a numpy call costs more than the arithmetic, and this runs at the IMU rate (and again
        for re-propagated entries). Φ, Q_d and the covariance stay numpy (15×15)."""
        size = self._size
        s, d = src % size, dst % size
        dt = float(self._t[d] - self._t[s])
        x = self._x[s]
        xn = self._x[d]
        (px, py, pz, vx, vy, vz, r00, r01, r02, r10, r11, r12, r20, r21, r22,
         bgx, bgy, bgz, bax, bay, baz) = x[:_NX_CORE].tolist()  # fmt: skip
        g0x, g0y, g0z, f0x, f0y, f0z = self._imu_py[s]
        g1x, g1y, g1z, f1x, f1y, f1z = self._imu_py[d]
        wx = 0.5 * (g0x + g1x) - bgx
        wy = 0.5 * (g0y + g1y) - bgy
        wz = 0.5 * (g0z + g1z) - bgz
        a0x, a0y, a0z = f0x - bax, f0y - bay, f0z - baz
        a1x, a1y, a1z = f1x - bax, f1y - bay, f1z - baz
        e00, e01, e02, e10, e11, e12, e20, e21, e22 = _exp_so3_entries(wx * dt, wy * dt, wz * dt)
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
            xn[_NX_CORE:] = x[_NX_CORE:]
        xn[:_NX_CORE] = (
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
        # One scatter into the three blocks (row-major within each; see `_F_BLOCKS`).
        f.put(self._f_idx, (
            r02 * amy - r01 * amz, r00 * amz - r02 * amx, r01 * amx - r00 * amy,
            r12 * amy - r11 * amz, r10 * amz - r12 * amx, r11 * amx - r10 * amy,
            r22 * amy - r21 * amz, r20 * amz - r22 * amx, r21 * amx - r20 * amy,
            -r00, -r01, -r02, -r10, -r11, -r12, -r20, -r21, -r22,
            0.0, wz, -wy, -wz, 0.0, wx, wy, -wx, 0.0,
        ))  # fmt: skip
        phi, qd = self._discretise(f, self._q, dt)
        self._phi[d] = phi
        pn = phi @ self._p[s] @ phi.T
        pn += qd
        self._p[d] = pn
        if dst % 256 == 0:  # keep R orthonormal against round-off (one Newton step of the polar factor)
            r1 = xn[_XR].reshape(3, 3)
            xn[_XR] = (1.5 * r1 - 0.5 * r1 @ r1.T @ r1).ravel()
            self._p[d] = 0.5 * (pn + pn.T)

    def _ensure(self, k: int) -> None:
        """Re-propagate buffer entries up to k after a correction further back."""
        if self._dirty is None or self._dirty > k:
            return
        for j in range(self._dirty, k + 1):
            self._step(j - 1, j)
            self.stats.repropagated_steps += 1
            self._lin[j % self._size].clear()
            for event in self._events[j % self._size]:
                self._replay(j, event)
        self._dirty = k + 1 if k < self._head else None

    def _find(self, t: float) -> int | None:
        """Newest buffer entry at or before t (the newest one for t in the future)."""
        k = self._head
        ts = self._t
        size = self._size
        while k >= self._oldest:
            if ts[k % size] <= t + 1e-9:
                return k
            k -= 1
        return None

    def _replay(self, k: int, event: tuple) -> None:
        kind = event[0]
        if kind == _EV_RANGE:
            self._fuse_range(k, event, replay=True)
        elif kind == _EV_ZUPT:
            self._zero_velocity_update(k, replay=True)
        elif kind == _EV_HEIGHT:
            self._fuse_height(k, event, replay=True)
        else:
            idx = np.arange(6)
            self._p[k % self._size][idx, idx] += event[1]

    # ---------------------------------------------------------------------------------------- update
    def _fuse_range(self, k: int, event: tuple, replay: bool) -> bool:
        """Fuse a range event at entry k. A replay (after re-propagation) is gated again but not counted."""
        _, meas, dt_extra = event
        cfg = self.cfg
        s = k % self._size
        x = self._x[s]
        p_cov = self._p[s]
        j = meas.anchor_id
        # The tag position at the measurement time and the line of sight on Python floats (3-vectors).
        px, py, pz, vx, vy, vz = x[:6].tolist()
        ax, ay, az = self._anchors_py[j]
        ex, ey, ez = px + dt_extra * vx - ax, py + dt_extra * vy - ay, pz + dt_extra * vz - az
        dist = math.sqrt(ex * ex + ey * ey + ez * ez)
        if dist < 1e-6:
            return False
        ux, uy, uz = ex / dist, ey / dist, ez / dist
        pred = dist + (x[_NX_CORE + j] if self._aug else 0.0)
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
                self.stats.nis.append((meas.t, j, nis, accepted))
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
        self._lin[s].append([h_row, pht, s_inn, nu])
        dx = pht * (nu / s_inn)
        # outer(pht, pht)/S rather than outer(K, pht): bit-exactly symmetric, so no symmetrising needed.
        p_cov -= (pht[:, None] * pht) * (1.0 / s_inn)
        self._inject(s, dx)
        return True

    # ------------------------------------------------------------------------------ delayed updates
    def _bring_forward(self, k: int) -> None:
        """After an update fused into buffer entry k, bring the later entries up to date: carry the
        correction through the stored Φ's (see the module docstring), or else re-propagate them."""
        if k >= self._head:
            return
        if self.cfg.delayed_update == "repropagate" or not self._carry(k):
            self._mark_dirty(k)

    def _carry(self, k: int) -> bool:
        """Carry the update last fused into entry k forward to the head, as the linearised filter would
        have had it on time. False (nothing changed) where it cannot: entries pending re-propagation, or a
        zero-velocity update in between."""
        size, head = self._size, self._head
        if self._dirty is not None:
            return False
        lin = self._lin
        for j in range(k + 1, head + 1):
            if None in lin[j % size]:
                return False
        _, a, s_z, nu_z = lin[k % size][-1]
        a = a.copy()  # cov(δx_j, z̃): z̃ is the delayed update's innovation
        for j in range(k + 1, head + 1):
            s = j % size
            a = self._phi[s] @ a
            for rec in lin[s]:
                h_row, pht, s_ev, nu_ev = rec
                c = float(h_row @ a)  # cov(H_ev δx_j, z̃)
                if c == 0.0:
                    continue
                # The later update's record as if the delayed one had come first (so a later delayed
                # update can pass it too), then the delayed innovation as seen after the later update.
                rec[1] = pht - a * (c / s_z)
                rec[2] = s_ev - c * c / s_z
                rec[3] = nu_ev - c * nu_z / s_z
                a = a - pht * (c / s_ev)
                nu_z -= c * nu_ev / s_ev
                s_z -= c * c / s_ev
            self._p[s] -= (a[:, None] * a) * (1.0 / s_z)
            self._inject(s, a * (nu_z / s_z))
        self.stats.carried_steps += head - k
        return True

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
        event = (_EV_INFLATE, miss * miss)
        self._events[k % self._size].append(event)
        self._replay(k, event)
        recent.clear()
        self.stats.gate_recoveries += 1
        self._mark_dirty(k)

    def _inject(self, s: int, dx: F64) -> None:
        """Add the error-state correction to buffer slot s's nominal state and reset the error."""
        x = self._x[s]
        p_cov = self._p[s]
        # On Python floats, as in `_step`: R ← R Exp(δθ), the rest added.
        (px, py, pz, vx, vy, vz, r00, r01, r02, r10, r11, r12, r20, r21, r22,
         bgx, bgy, bgz, bax, bay, baz) = x[:_NX_CORE].tolist()  # fmt: skip
        d0, d1, d2, d3, d4, d5, tx, ty, tz, d9, d10, d11, d12, d13, d14 = dx[:N_CORE].tolist()
        e00, e01, e02, e10, e11, e12, e20, e21, e22 = _exp_so3_entries(tx, ty, tz)
        x[:_NX_CORE] = (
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
            x[_NX_CORE:] += dx[N_CORE:]
        if tx * tx + ty * ty + tz * tz > 1e-8:
            # Reset Jacobian G = I − [δθ/2]x of the attitude error; below 1e-4 rad it changes P by < 1e-4
            # relative, which is not worth two matrix products per range. G P Gᵀ as two dense products
            # (the error state is small): fewer numpy calls than block-wise, which is what costs here.
            g = self._g_reset
            g[6, 7], g[6, 8] = 0.5 * tz, -0.5 * ty
            g[7, 6], g[7, 8] = -0.5 * tz, 0.5 * tx
            g[8, 6], g[8, 7] = 0.5 * ty, -0.5 * tx
            self._p[s] = g @ p_cov @ g.T

    # ---------------------------------------------------------------------------------- on the ground
    def _rest_detector(self, gyro: list[float], acc: list[float]) -> None:
        """Zero-velocity updates while the vehicle rests on the ground (see module docstring). Fed the
        IMU sample as Python floats: this runs at the IMU rate for a test every `zupt_period_s`."""
        cfg = self.cfg
        sums = self._still_sum
        sums[0] += acc[0]
        sums[1] += acc[1]
        sums[2] += acc[2]
        sums[3] += gyro[0]
        sums[4] += gyro[1]
        sums[5] += gyro[2]
        self._still_n += 1
        if self._still_n < self._still_len:
            return
        s = self._head % self._size
        x = self._x[s]
        n = self._still_n
        bgx, bgy, bgz, bax, bay, baz = x[_XBG.start : _XBA.stop].tolist()
        fx, fy, fz = sums[0] / n - bax, sums[1] / n - bay, sums[2] / n - baz
        wx, wy, wz = sums[3] / n - bgx, sums[4] / n - bgy, sums[5] / n - bgz
        self._still_sum = [0.0] * 6
        self._still_n = 0
        quiet = (
            abs(math.sqrt(fx * fx + fy * fy + fz * fz) - cfg.gravity_mps2) <= cfg.motion_accel_mps2
            and math.sqrt(wx * wx + wy * wy + wz * wz) <= cfg.motion_gyro_radps
        )
        if not quiet:
            self._on_ground = False
            self._quiet_windows = 0
            return
        if not self._on_ground:
            # After a landing: quiet for a while, and back near the height it started from.
            self._quiet_windows += 1
            if (
                not cfg.zero_velocity_after_landing
                or self._quiet_windows * cfg.zupt_period_s < cfg.landed_quiet_s
                or x[2] > self._z_start + cfg.landed_height_tolerance_m
            ):
                return
            self._on_ground = True
            self.stats.landings += 1
        k = self._head
        self._events[s].append((_EV_ZUPT,))
        if not self._zero_velocity_update(k, replay=False):
            self._events[s].pop()
            self._on_ground = False  # the velocity is not zero after all: it is moving
            self._quiet_windows = 0

    def _zero_velocity_update(self, k: int, replay: bool) -> bool:
        s = k % self._size
        p_cov = self._p[s]
        s_inn = p_cov[V_, V_] + self.cfg.zupt_sigma_mps**2 * np.eye(3)
        nu = -self._x[s, _XV]
        if not replay and float(nu @ np.linalg.solve(s_inn, nu)) > 16.27:  # χ²(3) 99.9 %
            return False
        gain = np.linalg.solve(s_inn, p_cov[V_, :]).T
        p_cov -= gain @ p_cov[V_, :]
        self._p[s] = 0.5 * (p_cov + p_cov.T)
        self._inject(s, gain @ nu)
        self._lin[s].append(None)
        if not replay:
            self.stats.zero_velocity_updates += 1
        self._mark_dirty(k)
        return True

    def _mark_dirty(self, k: int) -> None:
        if k < self._head:
            self._dirty = k + 1 if self._dirty is None else min(self._dirty, k + 1)

    # ------------------------------------------------------------------------------------ initialisation
    def _try_initialise(self) -> None:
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
        # The IMU cannot tell rest from uniform straight flight, and in a steady turn it is quiet too (only
        # the mean rate gives that away), so a quiet IMU makes "at rest" the hypothesis the ranges must pass.
        imu_quiet = (
            float(np.max(gyro.std(axis=0))) <= cfg.static_gyro_std_radps
            and float(np.max(acc.std(axis=0))) <= cfg.static_accel_std_mps2
            and float(np.linalg.norm(gyro.mean(axis=0))) <= cfg.static_gyro_mean_radps
        )
        fix = self._multilaterate(ranges, t_ref, fit_velocity=False) if imu_quiet else None
        static = fix is not None
        if fix is None:
            # Moving: a constant-velocity fit, over a full window (6 unknowns) and from 4 or more anchors.
            # With a quiet IMU only after the static fit has kept failing (uniform straight flight): a few
            # NLOS ranges can fake a velocity, and a vehicle that is waiting to take off is the usual case.
            if t_last - ranges[0].t < 0.8 * cfg.init_window_s:
                return
            if imu_quiet and t_last - self._init_ranges[0].t < cfg.init_static_timeout_s:
                return
            fix = self._multilaterate(ranges, t_ref, fit_velocity=True)
            if fix is None or float(np.linalg.norm(fix[0][3:])) > cfg.init_max_speed_mps:
                return
        self._start(fix[0], fix[1], gyro, acc, static)
        self._init_ranges.clear()
        self._init_imu.clear()

    def _multilaterate(
        self, ranges: list[RangeMeasurement], t_ref: float, fit_velocity: bool
    ) -> tuple[F64, F64] | None:
        """Robust least-squares fix at t_ref: (position[, velocity]) and its covariance, or None."""
        cfg = self.cfg
        anchors = self._anchors[[m.anchor_id for m in ranges]]
        z_obs = np.array([m.range_m for m in ranges])
        sig = np.array([cfg.range_sigma_m or m.sigma_m for m in ranges])
        dts = np.array([m.t - t_ref for m in ranges])[:, None]
        prior = cfg.init_height_prior_m
        n_par = 6 if fit_velocity else 3

        def positions(x: F64) -> F64:
            return x[:3] + dts * x[3:] if fit_velocity else np.broadcast_to(x[:3], anchors.shape)

        def residuals(x: F64) -> F64:
            res = (np.linalg.norm(positions(x) - anchors, axis=1) - z_obs) / sig
            if prior is not None:
                res = np.append(res, (x[2] - prior) / cfg.init_height_prior_sigma_m)
            return res

        def jacobian(x: F64) -> F64:
            diff = positions(x) - anchors
            u = diff / (np.linalg.norm(diff, axis=1, keepdims=True) * sig[:, None])
            jac = np.hstack([u, u * dts]) if fit_velocity else u
            if prior is not None:
                row = np.zeros(n_par)
                row[2] = 1.0 / cfg.init_height_prior_sigma_m
                jac = np.vstack([jac, row])
            return jac

        centre = self._anchors.mean(axis=0)
        x0 = np.zeros(n_par)
        x0[:3] = centre[0], centre[1], max(cfg.init_min_height_m + 1.0, prior if prior is not None else 0.0)
        lower = np.full(n_par, -np.inf)
        lower[2] = cfg.init_min_height_m  # the anchors' mirror image below their plane is excluded
        upper = np.full(n_par, np.inf)
        # Robust first (soft-L1 so NLOS ranges and outliers do not drag the fix), then an ordinary fit on
        # the inliers: that one's Jacobian gives the covariance the filter starts from.
        sol = least_squares(residuals, x0, jac=jacobian, bounds=(lower, upper), loss="soft_l1", f_scale=3.0)
        if not sol.success:
            return None
        keep = np.abs(residuals(sol.x)[: len(z_obs)]) <= cfg.init_inlier_sigma
        n_keep = np.count_nonzero(keep)
        if (
            n_keep < cfg.init_min_ranges
            or n_keep < cfg.init_min_inlier_fraction * len(keep)
            or len(np.unique(anchors[keep], axis=0)) < (4 if fit_velocity else 3)
        ):
            return None
        all_anchors, all_z, all_sig, all_dts = anchors, z_obs, sig, dts
        for _ in range(3):  # trimmed least squares: refit on the inliers until the inlier set settles
            anchors, z_obs, sig, dts = all_anchors[keep], all_z[keep], all_sig[keep], all_dts[keep]
            sol = least_squares(residuals, sol.x, jac=jacobian, bounds=(lower, upper))
            if not sol.success:
                return None
            anchors, z_obs, sig, dts = all_anchors, all_z, all_sig, all_dts
            new_keep = np.abs(residuals(sol.x)[: len(all_z)]) <= cfg.init_inlier_sigma
            if np.array_equal(new_keep, keep) or np.count_nonzero(new_keep) < cfg.init_min_ranges:
                break
            keep = new_keep
        anchors, z_obs, sig, dts = all_anchors[keep], all_z[keep], all_sig[keep], all_dts[keep]
        res = residuals(sol.x)[: len(z_obs)]
        if math.sqrt(float(np.mean(res**2))) > cfg.init_max_residual_sigma:
            return None
        jtj = sol.jac.T @ sol.jac
        # Near the anchors' plane JᵀJ is close to singular in z: invert on its eigenbasis with a cap.
        evals, evecs = np.linalg.eigh(jtj)
        var = 1.0 / np.maximum(evals, 1.0 / cfg.init_position_sigma_max_m**2)
        return sol.x.copy(), (evecs * var) @ evecs.T

    def _start(self, fix: F64, fix_cov: F64, gyro: F64, acc: F64, static: bool) -> None:
        cfg = self.cfg
        last = self._init_imu[-1]
        duration = max(float(last.t - self._init_imu[0].t), 1.0 / cfg.imu_rate_hz)
        f_mean = acc.mean(axis=0)
        g = cfg.gravity_mps2
        up_b = f_mean / np.linalg.norm(f_mean)  # the site's up axis seen in the body frame
        roll = math.atan2(up_b[1], up_b[2])
        pitch = math.atan2(-up_b[0], math.hypot(up_b[1], up_b[2]))
        r0 = rotation_from_rpy(roll, pitch, self._yaw0)

        n = self._ne
        p0 = np.zeros((n, n))
        p0[P_, P_] = fix_cov[:3, :3]
        bg0 = np.zeros(3)
        v0 = np.zeros(3)
        ba0 = np.zeros(3)
        # Two unit vectors spanning the body-frame plane normal to up.
        e1 = np.cross(up_b, [1.0, 0.0, 0.0] if abs(up_b[0]) < 0.9 else [0.0, 1.0, 0.0])
        e1 /= np.linalg.norm(e1)
        basis = np.column_stack([e1, np.cross(up_b, e1)])
        if static:
            bg0 = gyro.mean(axis=0)
            ba0 = (np.linalg.norm(f_mean) - g) * up_b
            p0[V_, V_] = cfg.init_velocity_sigma_mps**2 * np.eye(3)
            p0[BG_, BG_] = (cfg.gyro_noise_density**2 / duration + 1e-4**2) * np.eye(3)
            # A horizontal accel bias b⊥ tilts the levelled attitude by δθ = (up × b⊥)/g: fully correlated.
            j_th = _skew(*up_b.tolist()) @ basis / g
            sb2 = cfg.accel_turn_on_bias_sigma**2
            p0[TH_, TH_] = sb2 * (j_th @ j_th.T)
            p0[TH_, BA_] = sb2 * (j_th @ basis.T)
            p0[BA_, TH_] = p0[TH_, BA_].T
            par = cfg.accel_noise_density**2 / duration + 0.01**2
            p0[BA_, BA_] = sb2 * (basis @ basis.T) + par * np.outer(up_b, up_b)
        else:
            v0 = fix[3:6]
            p0[P_, V_] = fix_cov[:3, 3:]
            p0[V_, P_] = fix_cov[3:, :3]
            p0[V_, V_] = fix_cov[3:, 3:] + cfg.init_moving_velocity_sigma_mps**2 * np.eye(3)
            p0[BG_, BG_] = cfg.gyro_turn_on_bias_sigma**2 * np.eye(3)
            p0[BA_, BA_] = cfg.accel_turn_on_bias_sigma**2 * np.eye(3)
            p0[TH_, TH_] = cfg.init_moving_tilt_sigma_rad**2 * (basis @ basis.T)
        # Heading about the site's vertical: in the local error that is the axis up_b.
        p0[TH_, TH_] += cfg.initial_yaw_sigma_rad**2 * np.outer(up_b, up_b) + 1e-8 * np.eye(3)
        if self._aug:
            p0[N_CORE:, N_CORE:] = cfg.range_bias_sigma_m**2 * np.eye(self._n_anchor)

        x0 = np.zeros(self._nx)
        x0[_XP] = fix[:3]
        x0[_XV] = v0
        x0[_XR] = r0.ravel()
        x0[_XBG] = bg0
        x0[_XBA] = ba0
        self._head = 0
        self._oldest = 0
        self._on_ground = static and cfg.zero_velocity_before_take_off
        self._z_start = float(fix[2])
        self._t[0] = last.t
        self._x[0] = x0
        self._p[0] = p0
        self._gyro[0] = last.gyro_radps
        self._acc[0] = last.accel_mps2
        self._imu_py[0] = (*self._gyro[0].tolist(), *self._acc[0].tolist())
