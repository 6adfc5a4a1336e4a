"""UWB-inertial batch smoother: every IMU sample, every UWB range and every GNSS fix of a flight in one
factor graph.

The logged estimate comes from a causal filter: each pose saw only the measurements before it, and the
filter does not know the anchors' range biases or which ranges the structure blocked. Offline we have the
whole flight, so ingest re-estimates the trajectory from the logged IMU and ranges and uses that as the SfM
pose prior (the logged estimate stays in the frames table as the estimator's pose).

The graph (GTSAM, the standard library for this; `gtsam.CombinedImuFactor` is Forster et al.'s on-manifold
preintegration): states (pose `site_from_body`, velocity in the site frame, IMU biases) at knots every
`knot_interval_s` and at every query time (the camera frames); an IMU factor between consecutive knots (bias
random walk inside); one range factor per accepted UWB range, at the nearest knot with the knot's velocity
carrying it to the range's own time, plus a constant per-anchor range bias with a prior (antenna-delay
calibration error); a prior on the first knot from the logged estimate, a weak one (1 m) on every other.
Ranges are rejected three ways, all before or between solves (the NLOS ranges of a tower carry an extra path
of decimetres to metres):
  1. the line from the tag to the anchor passes through the log's structure model (map-aided NLOS);
  2. the range is more than `range_gate_m` from the logged estimate's;
  3. after a first solve, the range is more than `regate_sigma` σ from that solution's.
Accepted ranges carry a Huber loss. GNSS fixes (when the log has them) are position factors on the nearest
knot's pose, the fix carried to the knot's time by the initial velocity, robust (Huber), weighted by the
covariance the receiver reported, of which a share is a slow error state shared by neighbouring fixes
(`_add_gnss`); a fix without a solution (NO_FIX) is dropped. The solve is
Gauss-Newton on GTSAM's sparse elimination (a step-halving guard is ours: `gtsam.GaussNewtonOptimizer` runs
~100x slower with Python range factors).

Frames: site frame (z up, m); body FLU; the IMU, the UWB tag and the GNSS antenna at the body origin;
covariances out in the log's convention (position, then rotation about the site axes).
"""

from __future__ import annotations

import io
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import gtsam
import numpy as np
import trimesh
from gtsam.symbol_shorthand import A, B, G, V, X
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from aerial_common.config import spec
from aerial_common.geodesy import enu_from_site, wgs84_to_site
from aerial_common.logcontract import Georeference
from recon import mcap_reader as mr
from recon.poses import PoseTrack

F64 = NDArray[np.float64]
Blocker = Callable[[F64, F64], NDArray[np.bool_]]  # (tag positions (N,3), anchors (N,3)) -> blocked


@dataclass(frozen=True)
class SmootherConfig:
    """Defaults: the IMU noise of the simulated vehicle's datasheet class (set yours from the IMU's
    datasheet or an Allan variance) and DW1000-class ranging."""

    enabled: bool = spec(True, doc="re-estimate the trajectory from the logged IMU and UWB ranges")
    knot_interval_s: float = spec(0.1, lo=0.01, hi=2.0, doc="state spacing besides the frame times")
    gyro_noise_density: float = spec(3.394e-4, lo=1e-7, hi=1.0, doc="rad/s/√Hz")
    accel_noise_density: float = spec(4.0e-3, lo=1e-6, hi=10.0, doc="m/s²/√Hz")
    gyro_bias_random_walk: float = spec(3.8785e-5, lo=1e-9, hi=1.0, doc="rad/s²/√Hz")
    accel_bias_random_walk: float = spec(6.0e-3, lo=1e-8, hi=10.0, doc="m/s³/√Hz")
    gyro_bias_sigma: float = spec(0.01, lo=1e-6, hi=1.0, doc="prior σ of the initial gyro bias, rad/s")
    accel_bias_sigma: float = spec(0.2, lo=1e-5, hi=10.0, doc="prior σ of the initial accel bias, m/s²")
    gravity_mps2: float = spec(9.81, lo=9.7, hi=9.9)
    range_bias_sigma_m: float = spec(0.02, lo=0.0, hi=1.0, doc="prior σ of an anchor's range bias (0: off)")
    map_line_of_sight: bool = spec(True, doc="drop ranges whose line to the anchor the structure blocks")
    range_gate_m: float = spec(0.3, lo=0.01, hi=100.0, doc="drop ranges this far from the logged estimate's")
    regate_sigma: float = spec(3.5, lo=0.0, hi=100.0, doc="re-solve without ranges beyond this σ (0: off)")
    huber_k: float = spec(1.345, lo=0.1, hi=100.0, doc="Huber threshold of a range residual, in σ")
    gnss: bool = spec(True, doc="fuse the log's GNSS fixes (NavSatFix) when it has them")
    gnss_huber_k: float = spec(1.345, lo=0.1, hi=100.0, doc="Huber threshold of a GNSS residual, in σ")
    gnss_unknown_sigma_m: float = spec(
        3.0, lo=0.01, hi=100.0, doc="σ per axis of a fix that reports no covariance (vertical 1.5×)"
    )
    gnss_bias_share: float = spec(
        0.8, lo=0.0, hi=0.99, doc="share of a fix's variance that is a slow error shared by its neighbours"
    )
    gnss_bias_interval_s: float = spec(5.0, lo=0.5, hi=600.0, doc="spacing of the slow GNSS error's states")
    gnss_bias_correlation_s: float = spec(60.0, lo=1.0, hi=3600.0, doc="correlation time of that error")
    max_iterations: int = spec(20, lo=1, hi=200)
    min_ranges: int = spec(50, lo=1, hi=10**9, doc="fewer accepted ranges: keep the logged estimate")


@dataclass(frozen=True)
class ImuSeries:
    t_ns: NDArray[np.int64]  # (N,) increasing
    gyro_radps: F64  # (N, 3) body
    accel_mps2: F64  # (N, 3) specific force, body

    @staticmethod
    def from_messages(msgs: Sequence[mr.ImuMsg]) -> ImuSeries:
        """Time-sorted; a repeated stamp keeps its first sample."""
        msgs = sorted(msgs, key=lambda m: m.stamp_ns)
        t, first = np.unique(np.array([m.stamp_ns for m in msgs], dtype=np.int64), return_index=True)
        return ImuSeries(
            t,
            np.array([msgs[i].gyro_radps for i in first], dtype=float).reshape(-1, 3),
            np.array([msgs[i].accel_mps2 for i in first], dtype=float).reshape(-1, 3),
        )


@dataclass(frozen=True)
class RangeSeries:
    t_ns: NDArray[np.int64]  # (M,) measurement times
    anchor_id: NDArray[np.int64]
    range_m: F64
    sigma_m: F64

    @staticmethod
    def from_messages(msgs: Sequence[mr.RangeMsg]) -> RangeSeries:
        return RangeSeries(
            np.array([m.stamp_ns for m in msgs], dtype=np.int64),
            np.array([m.anchor_id for m in msgs], dtype=np.int64),
            np.array([m.range_m for m in msgs], dtype=float),
            np.array([m.sigma_m for m in msgs], dtype=float),
        )


@dataclass(frozen=True)
class GnssSeries:
    t_ns: NDArray[np.int64]  # (G,) fix times
    position_m: F64  # (G, 3) site frame
    covariance: F64  # (G, 3, 3) site axes, m²

    @staticmethod
    def from_messages(msgs: Sequence[mr.GnssMsg], georef: Georeference, unknown_sigma_m: float) -> GnssSeries:
        """The fixes with a solution (status ≥ 0, finite), in the site frame of `georef`; a fix without a
        covariance gets `unknown_sigma_m` (1.5× vertically). ENU covariances are turned to the site axes."""
        ok = [m for m in msgs if m.status >= 0 and np.isfinite([m.lat_deg, m.lon_deg, m.alt_m]).all()]
        lla = np.array([[m.lat_deg, m.lon_deg, m.alt_m] for m in ok], dtype=float).reshape(-1, 3)
        pos = wgs84_to_site(lla, georef) if ok else np.zeros((0, 3))
        r = enu_from_site(georef.heading_deg)  # enu = R site, so C_site = Rᵀ C_enu R
        unknown = np.diag([unknown_sigma_m**2] * 2 + [(1.5 * unknown_sigma_m) ** 2])
        cov = np.array(
            [r.T @ (unknown if m.covariance_enu is None else m.covariance_enu) @ r for m in ok]
        ).reshape(-1, 3, 3)
        return GnssSeries(np.array([m.stamp_ns for m in ok], dtype=np.int64), pos, cov)


@dataclass(frozen=True)
class SmoothedPoses:
    """The smoothed `site_from_body` at the query times; `valid` False where the IMU did not cover one
    (keep the logged estimate there)."""

    valid: NDArray[np.bool_]
    position_m: F64  # (Q, 3)
    rotation: Rotation  # Q rotations
    covariance: F64  # (Q, 6, 6): position, rotation about the site axes
    report: dict[str, Any]
    track: PoseTrack  # the whole smoothed flight at its knots (no covariances): what the viewer draws


def _velocity(track: PoseTrack, t_s: F64, t0_ns: int, half_window_s: float = 0.5) -> F64:
    """Initial velocities: central differences of the logged positions over ±`half_window_s` (the raw
    20-50 Hz estimate is too noisy to difference sample by sample)."""
    ts = (track.t_ns - t0_ns) * 1e-9
    lo = np.clip(t_s - half_window_s, ts[0], ts[-1])
    hi = np.clip(t_s + half_window_s, ts[0], ts[-1])
    span = np.maximum(hi - lo, 1e-3)
    p = track.position_m
    cols = [(np.interp(hi, ts, p[:, k]) - np.interp(lo, ts, p[:, k])) / span for k in range(3)]
    return np.column_stack(cols)


def _imu_params(cfg: SmootherConfig) -> Any:
    p = gtsam.PreintegrationCombinedParams.MakeSharedU(cfg.gravity_mps2)
    eye = np.eye(3)
    p.setAccelerometerCovariance(eye * cfg.accel_noise_density**2)
    p.setGyroscopeCovariance(eye * cfg.gyro_noise_density**2)
    p.setIntegrationCovariance(eye * 1e-8)
    p.setBiasAccCovariance(eye * cfg.accel_bias_random_walk**2)
    p.setBiasOmegaCovariance(eye * cfg.gyro_bias_random_walk**2)
    return p


def _range_factor(keys: list[int], noise: Any, anchor: F64, dt_s: float, range_m: float) -> Any:
    """r = |p_k + v_k dt − a| (+ b_anchor). Pose3's tangent is (ω, v) in the body frame: ∂p = R ∂v."""
    with_bias = len(keys) == 3

    def error(this: Any, values: Any, jac: list[F64] | None) -> F64:
        pose = values.atPose3(this.keys()[0])
        vel = values.atVector(this.keys()[1])
        q = pose.translation() + vel * dt_s - anchor
        dist = float(np.linalg.norm(q))
        u = q / dist
        bias = float(values.atVector(this.keys()[2])[0]) if with_bias else 0.0
        if jac is not None:
            jac[0] = np.concatenate([np.zeros(3), u @ pose.rotation().matrix()]).reshape(1, 6)
            jac[1] = (u * dt_s).reshape(1, 3)
            if with_bias:
                jac[2] = np.ones((1, 1))
        return np.array([dist + bias - range_m])

    return gtsam.CustomFactor(noise, keys, error)


def _solve(graph: Any, values: Any, max_iterations: int) -> tuple[Any, int]:
    """Gauss-Newton; a step that does not lower the cost is halved, down to 1/16, else the solve stops."""
    err = graph.error(values)
    for it in range(1, max_iterations + 1):
        dx = graph.linearize(values).optimize()
        for step in (1.0, 0.5, 0.25, 0.125, 0.0625):
            cand = values.retract(dx if step == 1.0 else dx.scale(step))
            new = graph.error(cand)
            if math.isfinite(new) and new <= err:
                break
        else:
            return values, it
        rel = (err - new) / max(err, 1e-12)
        values, err = cand, new
        if rel < 1e-6:
            return values, it
    return values, max_iterations


def smooth_trajectory(
    estimate: PoseTrack,
    imu: ImuSeries,
    ranges: RangeSeries,
    anchors_m: dict[int, F64],
    query_ns: NDArray[np.int64],
    cfg: SmootherConfig,
    blocker: Blocker | None = None,
    gnss: GnssSeries | None = None,
) -> SmoothedPoses | None:
    """The flight re-estimated from its IMU, ranges and GNSS fixes (if given and `cfg.gnss`), sampled at
    `query_ns`; None (with nothing changed) when the data cannot carry a solve: no IMU overlap, or fewer
    than `min_ranges` ranges left and as few GNSS fixes."""
    started = time.perf_counter()
    t0 = int(max(estimate.t_ns[0], imu.t_ns[0]))
    t1 = int(min(estimate.t_ns[-1], imu.t_ns[-1]))
    q = np.asarray(query_ns, dtype=np.int64)
    inside = (q >= t0) & (q <= t1)
    if t1 - t0 < 2 * cfg.knot_interval_s * 1e9:
        return None
    step_ns = round(cfg.knot_interval_s * 1e9)
    grid = np.arange(t0, t1 + 1, step_ns, dtype=np.int64)
    if t1 - grid[-1] > step_ns // 2:
        grid = np.append(grid, t1)
    # Grid knots closer than a quarter interval to a frame knot go: an IMU factor over a few milliseconds
    # weighs ~1e4x the others and leaves the system nearly indeterminate (seen at landing on the sample).
    special = np.unique(q[inside])
    if special.size:
        j = np.clip(np.searchsorted(special, grid), 0, special.size - 1)
        near = np.minimum(np.abs(special[j] - grid), np.abs(special[np.maximum(j - 1, 0)] - grid))
        grid = grid[near >= step_ns // 4]
    knots_ns = np.unique(np.concatenate([grid, special]))
    ks = (knots_ns - t0) * 1e-9
    n = ks.size

    _, p0, r0, cov0 = estimate.sample(knots_ns, max_gap_s=np.inf, max_hold_s=np.inf)
    v0 = _velocity(estimate, ks, t0)
    values = gtsam.Values()
    rmat = r0.as_matrix()
    zero_bias = gtsam.imuBias.ConstantBias(np.zeros(3), np.zeros(3))
    for k in range(n):
        values.insert(X(k), gtsam.Pose3(gtsam.Rot3(rmat[k]), p0[k]))
        values.insert(V(k), v0[k])
        values.insert(B(k), zero_bias)
    graph = gtsam.NonlinearFactorGraph()
    # The first knot: the logged estimate, σ from its covariance's diagonal (site axes, used on the body's:
    # equal up to the yaw for a level vehicle on the pad, and loose enough that it does not matter).
    if cov0 is not None:
        sig_p = np.sqrt(np.clip(np.diag(cov0[0])[:3], 1e-6, None))
        sig_r = np.sqrt(np.clip(np.diag(cov0[0])[3:], 1e-8, None))
    else:
        sig_p, sig_r = np.full(3, 0.1), np.full(3, 0.05)
    prior_sig = np.concatenate([np.maximum(sig_r, 0.005), np.maximum(sig_p, 0.01)])
    graph.add(gtsam.PriorFactorPose3(X(0), values.atPose3(X(0)), gtsam.noiseModel.Diagonal.Sigmas(prior_sig)))
    graph.add(gtsam.PriorFactorVector(V(0), v0[0], gtsam.noiseModel.Isotropic.Sigma(3, 0.5)))
    # Every knot: the logged pose, weakly (1 m, 1 rad). It leaves what the ranges and the IMU determine
    # (centimetres) alone and keeps what they cannot (height near ground anchors at take-off and landing,
    # a knot whose ranges were all rejected) from making the system indeterminate.
    weak = gtsam.noiseModel.Isotropic.Sigma(6, 1.0)
    for k in range(1, n):
        graph.add(gtsam.PriorFactorPose3(X(k), values.atPose3(X(k)), weak))
    bias_sig = np.array([cfg.accel_bias_sigma] * 3 + [cfg.gyro_bias_sigma] * 3)
    graph.add(gtsam.PriorFactorConstantBias(B(0), zero_bias, gtsam.noiseModel.Diagonal.Sigmas(bias_sig)))

    # IMU: zero-order hold of each sample over its interval, split at the knots.
    params = _imu_params(cfg)
    ti = (imu.t_ns - t0) * 1e-9
    j = max(int(np.searchsorted(ti, 0.0, side="right")) - 1, 0)
    for k in range(n - 1):
        pim = gtsam.PreintegratedCombinedMeasurements(params, zero_bias)
        t, tb = ks[k], ks[k + 1]
        while t < tb - 1e-9:
            while j + 1 < ti.size and ti[j + 1] <= t + 1e-9:
                j += 1
            tn = min(tb, ti[j + 1]) if j + 1 < ti.size else tb
            pim.integrateMeasurement(imu.accel_mps2[j], imu.gyro_radps[j], tn - t)
            t = tn
        graph.add(gtsam.CombinedImuFactor(X(k), V(k), X(k + 1), V(k + 1), B(k), B(k + 1), pim))

    # Ranges: at the nearest knot; rejected by the map, then by the gate against the logged estimate.
    tr = (ranges.t_ns - t0) * 1e-9
    known = np.array([int(a) in anchors_m for a in ranges.anchor_id], dtype=bool)
    use = (tr >= 0.0) & (tr <= ks[-1]) & known & (ranges.sigma_m > 0)
    idx = np.nonzero(use)[0]
    kk = np.clip(np.searchsorted(ks, tr[idx]), 1, n - 1)
    kk = np.where(np.abs(ks[kk - 1] - tr[idx]) <= np.abs(ks[kk] - tr[idx]), kk - 1, kk)
    anchor_xyz = np.array([anchors_m[int(a)] for a in ranges.anchor_id[idx]]).reshape(-1, 3)
    dt = tr[idx] - ks[kk]
    pred = np.linalg.norm(p0[kk] + v0[kk] * dt[:, None] - anchor_xyz, axis=1)
    blocked = np.zeros(idx.size, bool)
    if cfg.map_line_of_sight and blocker is not None and idx.size:
        blocked = blocker(p0[kk], anchor_xyz)
    gated = ~blocked & (np.abs(ranges.range_m[idx] - pred) > cfg.range_gate_m)
    keep = ~blocked & ~gated
    report: dict[str, Any] = {
        "knots": int(n),
        "imu_samples": int(imu.t_ns.size),
        "ranges": int(ranges.t_ns.size),
        "ranges_blocked_by_structure": int(blocked.sum()),
        "ranges_gated": int(gated.sum()),
    }
    g_rows = np.zeros(0, dtype=np.intp)
    if gnss is not None and cfg.gnss:
        tg = (gnss.t_ns - t0) * 1e-9
        g_rows = np.nonzero((tg >= 0.0) & (tg <= ks[-1]))[0]
        report["gnss_fixes"] = int(gnss.t_ns.size)
        report["gnss_used"] = int(g_rows.size)
    if int(keep.sum()) < cfg.min_ranges and g_rows.size < cfg.min_ranges:
        report["skipped"] = f"{int(keep.sum())} ranges left (< {cfg.min_ranges})"
        return None
    est_bias = cfg.range_bias_sigma_m > 0
    if est_bias:
        bias_noise = gtsam.noiseModel.Isotropic.Sigma(1, cfg.range_bias_sigma_m)
        for a in sorted({int(a) for a in ranges.anchor_id[idx[keep]]}):
            values.insert(A(a), np.zeros(1))
            graph.add(gtsam.PriorFactorVector(A(a), np.zeros(1), bias_noise))
    if g_rows.size:
        _add_gnss(graph, values, gnss, g_rows, ks, v0, t0, cfg)
    n_base = graph.size()
    noise_cache: dict[float, Any] = {}
    range_rows = np.nonzero(keep)[0]
    for r in range_rows:
        i = idx[r]
        sig = float(ranges.sigma_m[i])
        if sig not in noise_cache:
            huber = gtsam.noiseModel.mEstimator.Huber.Create(cfg.huber_k)
            noise_cache[sig] = gtsam.noiseModel.Robust.Create(huber, gtsam.noiseModel.Isotropic.Sigma(1, sig))
        a = int(ranges.anchor_id[i])
        keys = [X(int(kk[r])), V(int(kk[r]))] + ([A(a)] if est_bias else [])
        factor = _range_factor(keys, noise_cache[sig], anchor_xyz[r], float(dt[r]), float(ranges.range_m[i]))
        graph.add(factor)
    result, its = _solve(graph, values, cfg.max_iterations)
    report["iterations"] = its
    regated = 0
    if cfg.regate_sigma > 0 and range_rows.size:
        pos = np.array([result.atPose3(X(int(k))).translation() for k in kk[range_rows]])
        vel = np.array([result.atVector(V(int(k))) for k in kk[range_rows]])
        ids = ranges.anchor_id[idx[range_rows]]
        bias = np.array([float(result.atVector(A(int(a)))[0]) if est_bias else 0.0 for a in ids])
        res = (
            np.linalg.norm(pos + vel * dt[range_rows, None] - anchor_xyz[range_rows], axis=1)
            + bias
            - ranges.range_m[idx[range_rows]]
        )
        drop = np.abs(res) > cfg.regate_sigma * ranges.sigma_m[idx[range_rows]]
        regated = int(drop.sum())
        if regated:
            kept = gtsam.NonlinearFactorGraph()
            for f in range(n_base):
                kept.add(graph.at(f))
            for f, d in enumerate(drop):
                if not d:
                    kept.add(graph.at(n_base + f))
            graph = kept
            result, its2 = _solve(graph, result, cfg.max_iterations)
            report["iterations"] = its + its2
    report["ranges_regated"] = regated
    report["ranges_used"] = int(range_rows.size - regated)
    if est_bias:
        report["anchor_range_bias_m"] = {
            str(a): round(float(result.atVector(A(a))[0]), 4)
            for a in sorted({int(a) for a in ranges.anchor_id[idx[keep]]})
        }

    # Marginals at the query knots, in the log's convention: δp = R δv, δθ_site = R δω.
    marginals = gtsam.Marginals(graph, result)
    qk = np.searchsorted(knots_ns, q[inside])
    pos_q = np.zeros((q.size, 3))
    rot_q = np.tile(np.eye(3), (q.size, 1, 1))
    cov_q = np.tile(np.eye(6), (q.size, 1, 1))
    for row, k in zip(np.nonzero(inside)[0], qk):
        pose = result.atPose3(X(int(k)))
        rm = pose.rotation().matrix()
        pos_q[row] = pose.translation()
        rot_q[row] = rm
        s = marginals.marginalCovariance(X(int(k)))
        jac = np.zeros((6, 6))
        jac[:3, 3:] = rm
        jac[3:, :3] = rm
        c = jac @ s @ jac.T
        cov_q[row] = 0.5 * (c + c.T)
    report["seconds"] = round(time.perf_counter() - started, 2)
    poses = [result.atPose3(X(k)) for k in range(n)]
    track = PoseTrack(
        knots_ns,
        np.array([p.translation() for p in poses]),
        Rotation.from_matrix(np.array([p.rotation().matrix() for p in poses])),
        None,
        estimate.frame_id,
        estimate.child_frame_id,
    )
    return SmoothedPoses(inside, pos_q, Rotation.from_matrix(rot_q), cov_q, report, track)


def _gnss_bias_factor(keys: list[int], noise: Any, z_m: F64) -> Any:
    """z = p_k + b_j: the fix as the knot's position plus the slow GNSS error state. ∂p = R ∂v."""

    def error(this: Any, values: Any, jac: list[F64] | None) -> F64:
        pose = values.atPose3(this.keys()[0])
        bias = values.atVector(this.keys()[1])
        if jac is not None:
            jac[0] = np.hstack([np.zeros((3, 3)), pose.rotation().matrix()])
            jac[1] = np.eye(3)
        return pose.translation() + bias - z_m

    return gtsam.CustomFactor(noise, keys, error)


def _add_gnss(
    graph: Any,
    values: Any,
    gnss: GnssSeries,
    rows: NDArray[np.intp],
    ks: F64,
    v0: F64,
    t0: int,
    cfg: SmootherConfig,
) -> None:
    """One factor per fix on the nearest knot, the fix carried to the knot's time by the initial velocity
    (a knot is at most half an interval away: a few centimetres at flight speed, an RTK fix's whole σ).

    A receiver's error is mostly slow (multipath, atmosphere, orbits: correlated over a minute), so fixes
    a fifth of a second apart are not independent: weighting each by its full covariance would let five
    fixes a second pull the flight towards a wandering offset. With `gnss_bias_share` > 0 that share of
    the variance is a state of its own (every `gnss_bias_interval_s`, a random walk whose step matches a
    Gauss–Markov process of `gnss_bias_correlation_s`, its size from the fixes' median covariance), and
    each fix carries the rest. Without it, each fix is a plain `gtsam.GPSFactor`."""
    tg = (gnss.t_ns[rows] - t0) * 1e-9
    n = ks.size
    kk = np.clip(np.searchsorted(ks, tg), 1, n - 1)
    kk = np.where(np.abs(ks[kk - 1] - tg) <= np.abs(ks[kk] - tg), kk - 1, kk)
    huber = gtsam.noiseModel.mEstimator.Huber.Create(cfg.gnss_huber_k)
    share = cfg.gnss_bias_share
    cov_all = 0.5 * (gnss.covariance[rows] + np.swapaxes(gnss.covariance[rows], 1, 2))
    if share > 0.0:
        jb = np.rint((tg - tg[0]) / cfg.gnss_bias_interval_s).astype(int)
        c_bias = share * np.median(cov_all, axis=0) + np.eye(3) * 1e-8
        phi = math.exp(-cfg.gnss_bias_interval_s / cfg.gnss_bias_correlation_s)
        graph.add(gtsam.PriorFactorVector(G(0), np.zeros(3), gtsam.noiseModel.Gaussian.Covariance(c_bias)))
        step = gtsam.noiseModel.Gaussian.Covariance(c_bias * (1.0 - phi * phi))
        for j in range(int(jb.max()) + 1):
            values.insert(G(j), np.zeros(3))
            if j:
                graph.add(gtsam.BetweenFactorVector(G(j - 1), G(j), np.zeros(3), step))
    for i, (row, knot, t) in enumerate(zip(rows, kk, tg)):
        cov = (1.0 - share) * cov_all[i] + np.eye(3) * 1e-8
        noise = gtsam.noiseModel.Robust.Create(huber, gtsam.noiseModel.Gaussian.Covariance(cov))
        at_knot = gnss.position_m[row] - v0[knot] * (t - ks[knot])
        if share > 0.0:
            graph.add(_gnss_bias_factor([X(int(knot)), G(int(jb[i]))], noise, at_knot))
        else:
            graph.add(gtsam.GPSFactor(X(int(knot)), gtsam.Point3(*at_knot), noise))


def structure_blocker_from_ply(ply: bytes) -> Blocker:
    """`structure_blocker` of a PLY mesh (the log's structure attachment); trimesh's errors pass through."""
    mesh = trimesh.load(io.BytesIO(ply), file_type="ply", process=False, force="mesh")
    return structure_blocker(np.asarray(mesh.vertices), np.asarray(mesh.faces))


def structure_blocker(vertices_m: F64, faces: NDArray[np.int64], clearance_m: float = 0.05) -> Blocker:
    """Line-of-sight test against a triangle mesh (open3d's ray casting): a range is blocked when the
    segment from the tag to the anchor meets the mesh more than `clearance_m` before the anchor."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor(np.asarray(vertices_m, np.float32)), o3d.core.Tensor(np.asarray(faces, np.uint32))
    )

    def blocked(tags_m: F64, anchors_m: F64) -> NDArray[np.bool_]:
        d = anchors_m - tags_m
        length = np.linalg.norm(d, axis=1)
        rays = np.hstack([tags_m, d / np.maximum(length, 1e-9)[:, None]]).astype(np.float32)
        hit = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
        return hit < length - clearance_m

    return blocked
