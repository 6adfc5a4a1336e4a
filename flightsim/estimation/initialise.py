"""Initialisation of the filter from its first data: multilateration, levelling and the initial covariance.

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
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import least_squares

from aerial_common.frames import rotation_from_rpy
from flightsim.estimation.config import EskfConfig
from flightsim.estimation.discretise import skew
from flightsim.estimation.state import BA_, BG_, N_CORE, NX_CORE, P_, TH_, V_, X_BA, X_BG, X_P, X_R, X_V
from flightsim.interfaces import RangeMeasurement

F64 = NDArray[np.float64]


@dataclass(frozen=True)
class Fix:
    """A multilateration fix: (position[, velocity]) at the reference time and its covariance."""

    x: F64
    cov: F64


@dataclass(frozen=True)
class InitialState:
    x: F64  # nominal state (see flightsim.estimation.state)
    p: F64  # error-state covariance


def imu_quiet(cfg: EskfConfig, gyro: F64, acc: F64) -> bool:
    """Small gyro and accelerometer spread and a small mean rate over the window. The IMU cannot tell rest
    from uniform straight flight, and in a steady turn it is quiet too (only the mean rate gives that
    away), so a quiet IMU makes "at rest" the hypothesis the ranges must pass."""
    return (
        float(np.max(gyro.std(axis=0))) <= cfg.static_gyro_std_radps
        and float(np.max(acc.std(axis=0))) <= cfg.static_accel_std_mps2
        and float(np.linalg.norm(gyro.mean(axis=0))) <= cfg.static_gyro_mean_radps
    )


def multilaterate(
    cfg: EskfConfig, all_anchors_m: F64, ranges: list[RangeMeasurement], t_ref: float, fit_velocity: bool
) -> Fix | None:
    """Robust least-squares fix at t_ref from `ranges` to `all_anchors_m` (indexed by anchor id), or None."""
    anchors = all_anchors_m[[m.anchor_id for m in ranges]]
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

    centre = all_anchors_m.mean(axis=0)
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
    return Fix(sol.x.copy(), (evecs * var) @ evecs.T)


def initial_state(
    cfg: EskfConfig,
    found: Fix,
    gyro: F64,
    acc: F64,
    duration_s: float,
    static: bool,
    yaw0_rad: float,
    n_anchor: int,
    augmented: bool,
) -> InitialState:
    """Nominal state and error covariance from a fix and the IMU samples of the window (`static`: at rest,
    the fix is of position alone; otherwise of position and velocity). See the module docstring."""
    fix, fix_cov = found.x, found.cov
    duration = duration_s
    f_mean = acc.mean(axis=0)
    g = cfg.gravity_mps2
    up_b = f_mean / np.linalg.norm(f_mean)  # the site's up axis seen in the body frame
    roll = math.atan2(up_b[1], up_b[2])
    pitch = math.atan2(-up_b[0], math.hypot(up_b[1], up_b[2]))
    r0 = rotation_from_rpy(roll, pitch, yaw0_rad)

    n = N_CORE + (n_anchor if augmented else 0)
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
        j_th = skew(*up_b.tolist()) @ basis / g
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
    if augmented:
        p0[N_CORE:, N_CORE:] = cfg.range_bias_sigma_m**2 * np.eye(n_anchor)

    x0 = np.zeros(NX_CORE + (n_anchor if augmented else 0))
    x0[X_P] = fix[:3]
    x0[X_V] = v0
    x0[X_R] = r0.ravel()
    x0[X_BG] = bg0
    x0[X_BA] = ba0
    return InitialState(x0, p0)
