"""The camera mount measured from the images: the rotation between what the pose priors say each camera's
rotation is and what the verified two-view geometries say, estimated robustly and used to decide whether
SfM may trust the rotation priors.

The priors give each frame `world_from_cam_prior` = P_i (the logged pose composed with the logged or
default mount). If the true camera rotation is C_i = P_i · Yᵀ for one fixed rotation Y per camera
(a mount error: a camera rotated 90° on its mount, a pose topic that already is the camera's pose), each
verified pair (i → j) with relative rotation R_ji = cam_j_from_cam_i measured from its essential matrix
satisfies the hand-eye relation

    R_ji = Y · (P_jᵀ P_i) · Yᵀ,

so the rotation axis of R_ji is Y times the axis of the priors' relative rotation, and the pair's
translation direction (camera i's centre seen from camera j) is Y times the priors' direction
P_jᵀ (c_i − c_j) / |…| (exact for the camera centres; with the centres of the priors the lever-arm error
enters only as |Δt| / baseline). Axis and direction vectors of many pairs fix all three degrees of freedom
of Y even when the aircraft only yaws (every axis about the vertical; the directions then fix the
rest). Y is found by RANSAC over two-pair samples (scipy's `Rotation.align_vectors`), then refined on
the inliers by robust least squares on the rotation and direction residuals (scipy's `least_squares`).

Decision (`check_rotation_priors`):
- "logged": the logged mount explains the pairs (identity within `max_mount_error_deg` of the estimate,
  or the estimate not better): priors are used as they are;
- "estimated": the estimate explains most pairs, the logged mount does not: every frame's rotation prior
  is re-derived with it (`world_from_cam_prior · Yᵀ`); positions are kept;
- "positions_only": neither explains enough pairs (a rotation prior that does not hold frame to frame,
  e.g. an unlogged gimbal), or there are too few pairs to tell while the logged mount does not fit:
  SfM must use the position priors only.

Also a sanity check of the lever arm after SfM (`lever_arm_check`): the registered cameras' refined
centres against their prior centres, in camera axes, robustly averaged; reported, not applied.

Frames: rotations are 3x3 matrices; Y is `cam_from_assumed_cam` (the true camera from the camera the
priors assumed); angles in degrees in reports.
"""

from __future__ import annotations

import math
from collections import defaultdict
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

F64 = NDArray[np.float64]


@dataclass(frozen=True)
class PairMeasurement:
    """One verified pair: the images' relative rotation and direction, and the priors' for the same pair.

    `r_meas` = cam_j_from_cam_i from the images, `d_meas` = unit direction of camera i's centre seen from
    camera j (camera j axes); `r_prior`, `d_prior` the same from the priors."""

    i: int
    j: int
    r_meas: F64
    d_meas: F64
    r_prior: F64
    d_prior: F64
    baseline_m: float
    sigma_m: float = 0.0  # σ of the difference of the two prior centres (m)


@dataclass(frozen=True)
class MountOptions:
    min_pairs: int = 10  # fewer usable pairs: the mount cannot be measured
    rotation_inlier_deg: float = 6.0  # a pair agrees with a mount when its rotation residual is below ...
    direction_inlier_deg: float = 10.0  # ... and its direction residual below this plus the angle that
    # 3 σ of the prior centres subtend at the pair's baseline
    min_inlier_fraction: float = 0.5  # a mount must explain at least this fraction of the pairs
    max_mount_error_deg: float = 2.0  # an estimate this close to the logged mount confirms it
    min_rotation_deg: float = 2.0  # a pair whose rotation is smaller contributes no axis
    iterations: int = 300
    seed: int = 0


@dataclass(frozen=True)
class MountEstimate:
    """The fit of one camera's mount correction Y (cam_from_assumed_cam) to its pairs."""

    pairs: int
    correction: F64  # Y, 3x3
    inliers: int  # pairs the estimate explains
    logged_inliers: int  # pairs the logged mount (Y = identity) explains
    difference_deg: float  # angle of Y: how far the estimate is from the logged mount
    rotation_residual_deg: float  # median over the inliers
    logged_rotation_residual_deg: float  # median over all pairs, for the logged mount
    well_conditioned: bool  # the inlier vectors span three dimensions

    @property
    def inlier_fraction(self) -> float:
        return self.inliers / self.pairs if self.pairs else 0.0

    @property
    def logged_inlier_fraction(self) -> float:
        return self.logged_inliers / self.pairs if self.pairs else 0.0


def angle_deg(r: F64) -> float:
    """Rotation angle of a 3x3 rotation matrix (degrees)."""
    c = (float(np.trace(r)) - 1.0) / 2.0
    return math.degrees(math.acos(min(1.0, max(-1.0, c))))


def _angles_deg(r: F64) -> F64:
    c = (np.trace(r, axis1=-2, axis2=-1) - 1.0) / 2.0
    return np.degrees(np.arccos(np.clip(c, -1.0, 1.0)))


def _vec_angle_deg(a: F64, b: F64) -> F64:
    c = np.sum(a * b, axis=-1) / (np.linalg.norm(a, axis=-1) * np.linalg.norm(b, axis=-1) + 1e-300)
    return np.degrees(np.arccos(np.clip(c, -1.0, 1.0)))


def residuals_deg(y: F64, pairs: Sequence[PairMeasurement]) -> tuple[F64, F64]:
    """Per pair: the rotation residual angle(R_measᵀ · Y R_prior Yᵀ) and the direction residual
    angle(d_meas, Y d_prior), degrees."""
    rm = np.array([p.r_meas for p in pairs])
    rp = np.array([p.r_prior for p in pairs])
    pred = y @ rp @ y.T
    rot = _angles_deg(np.transpose(rm, (0, 2, 1)) @ pred)
    dm = np.array([p.d_meas for p in pairs])
    dp = np.array([p.d_prior for p in pairs]) @ y.T
    return rot, _vec_angle_deg(dm, dp)


def _direction_weight(p: PairMeasurement) -> float:
    """How much a pair's prior direction means: 1 for a baseline long against the prior noise."""
    return p.baseline_m**2 / (p.baseline_m**2 + (3.0 * p.sigma_m) ** 2)


def _vectors(pairs: Sequence[PairMeasurement], min_rot_deg: float) -> tuple[F64, F64, F64]:
    """Corresponding vectors (measured, prior, weight): each pair's direction (weighted by how well the
    priors know it), and its rotation axis where the pair rotates enough for the axis to mean something
    (weighted by the rotation angle, up to 10°)."""
    meas, prior, w = [], [], []
    for p in pairs:
        meas.append(p.d_meas)
        prior.append(p.d_prior)
        w.append(_direction_weight(p))
        rv_m = Rotation.from_matrix(p.r_meas).as_rotvec()
        rv_p = Rotation.from_matrix(p.r_prior).as_rotvec()
        ang = math.degrees(float(np.linalg.norm(rv_m)))
        if ang >= min_rot_deg and np.linalg.norm(rv_p) > 1e-9:
            meas.append(rv_m / np.linalg.norm(rv_m))
            prior.append(rv_p / np.linalg.norm(rv_p))
            w.append(min(1.0, ang / 10.0))
    return np.array(meas).reshape(-1, 3), np.array(prior).reshape(-1, 3), np.array(w)


def _inliers(y: F64, pairs: Sequence[PairMeasurement], opts: MountOptions) -> NDArray[np.bool_]:
    rot, dirn = residuals_deg(y, pairs)
    base = np.array([p.baseline_m for p in pairs])
    sig = np.array([p.sigma_m for p in pairs])
    tol = opts.direction_inlier_deg + np.degrees(np.arctan2(3.0 * sig, base))
    return (rot <= opts.rotation_inlier_deg) & (dirn <= tol)


def _refine(y0: F64, pairs: Sequence[PairMeasurement], opts: MountOptions) -> F64:
    """Robust least squares on the inliers' rotation residual vectors and direction cross products."""
    rm = np.array([p.r_meas for p in pairs])
    rp = np.array([p.r_prior for p in pairs])
    dm = np.array([p.d_meas for p in pairs])
    dp = np.array([p.d_prior for p in pairs])
    wd = np.array([_direction_weight(p) for p in pairs])

    def fun(x: F64) -> F64:
        y = Rotation.from_rotvec(x).as_matrix() @ y0
        err = Rotation.from_matrix(np.transpose(rm, (0, 2, 1)) @ (y @ rp @ y.T)).as_rotvec()
        cross = np.cross(dm, dp @ y.T) * wd[:, None]
        return np.concatenate([err.ravel(), cross.ravel()])

    scale = math.radians(opts.rotation_inlier_deg) / 2.0
    sol = least_squares(fun, np.zeros(3), loss="soft_l1", f_scale=scale)
    return Rotation.from_rotvec(sol.x).as_matrix() @ y0


def estimate_mount(
    pairs: Sequence[PairMeasurement], opts: MountOptions | None = None
) -> MountEstimate | None:
    """Y (cam_from_assumed_cam) from the pairs of one camera: RANSAC over two-pair samples, then a robust
    refinement on the inliers. None with fewer than `opts.min_pairs` pairs."""
    opts = opts or MountOptions()
    n = len(pairs)
    if n < max(2, opts.min_pairs):
        return None
    rng = np.random.default_rng(opts.seed)
    best_y, best_count = np.eye(3), int(_inliers(np.eye(3), pairs, opts).sum())
    for _ in range(opts.iterations):
        a, b = rng.choice(n, size=2, replace=False)
        meas, prior, w = _vectors([pairs[a], pairs[b]], opts.min_rotation_deg)
        if len(meas) < 2:
            continue
        try:
            rot, _ = Rotation.align_vectors(meas, prior, weights=w)
        except (ValueError, np.linalg.LinAlgError):
            continue
        y = rot.as_matrix()
        count = int(_inliers(y, pairs, opts).sum())
        if count > best_count:
            best_y, best_count = y, count
    inl = _inliers(best_y, pairs, opts)
    y = best_y
    for _ in range(2):  # refine, re-select the inliers, refine again
        if inl.sum() < 2:
            break
        y = _refine(y, [p for p, k in zip(pairs, inl) if k], opts)
        inl = _inliers(y, pairs, opts)
    rot, _ = residuals_deg(y, pairs)
    rot_logged, _ = residuals_deg(np.eye(3), pairs)
    meas, _, w = _vectors([p for p, k in zip(pairs, inl) if k], opts.min_rotation_deg)
    sv = np.linalg.svd(meas * w[:, None], compute_uv=False) if len(meas) >= 3 else np.zeros(3)
    well = bool(len(sv) == 3 and sv[0] > 0 and sv[2] / sv[0] > 0.05)
    return MountEstimate(
        pairs=n,
        correction=y,
        inliers=int(inl.sum()),
        logged_inliers=int(_inliers(np.eye(3), pairs, opts).sum()),
        difference_deg=angle_deg(y),
        rotation_residual_deg=float(np.median(rot[inl])) if inl.any() else float("nan"),
        logged_rotation_residual_deg=float(np.median(rot_logged)),
        well_conditioned=well,
    )


def lever_arm_check(frames: Sequence[Any], min_frames: int = 6) -> dict[str, dict[str, Any]]:
    """Per agent, the offset (camera axes, m) between the registered frames' refined camera centres and
    their prior centres, C_iᵀ (c_refined − c_prior): its median, and the σ of that median
    (1.4826 · MAD / √n per axis). A lever arm missing from the priors shows as a median several σ
    from zero; UWB noise averages out. Agents with fewer than `min_frames` registered frames are left out."""
    by_agent: dict[str, list[F64]] = defaultdict(list)
    for f in frames:
        if f.status != "registered" or f.world_from_cam_refined is None:
            continue
        ref = np.asarray(f.world_from_cam_refined)
        prior = np.asarray(f.world_from_cam_prior)
        by_agent[f.agent].append(ref[:3, :3].T @ (ref[:3, 3] - prior[:3, 3]))
    out = {}
    for agent, offsets in sorted(by_agent.items()):
        if len(offsets) < min_frames:
            continue
        d = np.array(offsets)
        med = np.median(d, axis=0)
        sigma = 1.4826 * np.median(np.abs(d - med), axis=0) / math.sqrt(len(d))
        out[agent] = {"offset_m": med.tolist(), "sigma_m": sigma.tolist(), "frames": len(d)}
    return out


def lever_arm_warnings(check: dict[str, dict[str, Any]], min_offset_m: float = 0.05) -> list[str]:
    """A line per agent whose offset is both larger than `min_offset_m` and more than 3 σ from zero."""
    out = []
    for agent, c in check.items():
        off, sig = np.asarray(c["offset_m"]), np.asarray(c["sigma_m"])
        dist = float(np.linalg.norm(off))
        if dist > min_offset_m and np.any(np.abs(off) > 3.0 * sig + 1e-9):
            x, y, z = off
            out.append(
                f"agent {agent}: the refined camera centres sit {dist:.3f} m from the priors' on average "
                f"(camera axes x {x:+.3f}, y {y:+.3f}, z {z:+.3f} m): the log's lever arm looks wrong"
            )
    return out


# --------------------------------------------------------------------------- the SfM-side check


@dataclass(frozen=True)
class RotationPriorCheck:
    """What `check_rotation_priors` decided, per agent, and the frames with their rotation priors
    re-derived where a mount was estimated."""

    frames: list[Any]
    trusted: bool  # False: SfM uses the position priors only
    report: dict[str, Any] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)


def pair_measurements(
    world_from_cam: Sequence[F64],
    index: dict[str, int],
    relative: Sequence[Any],
    sigma_m: Sequence[float] | None = None,
) -> list[PairMeasurement]:
    """PairMeasurements from COLMAP relative poses (`name1`, `name2`, `rotation` = cam2_from_cam1,
    `direction` of camera 1's centre in camera 2) and the priors' world_from_cam of the named frames
    (`sigma_m`: each prior centre's σ, m)."""
    out = []
    for rp in relative:
        i, j = index.get(rp.name1), index.get(rp.name2)
        if i is None or j is None:
            continue
        pi, pj = np.asarray(world_from_cam[i]), np.asarray(world_from_cam[j])
        delta = pi[:3, 3] - pj[:3, 3]
        base = float(np.linalg.norm(delta))
        if base < 1e-6:
            continue
        r_prior = pj[:3, :3].T @ pi[:3, :3]
        d_prior = pj[:3, :3].T @ delta / base
        sig = 0.0 if sigma_m is None else math.hypot(sigma_m[i], sigma_m[j])
        out.append(
            PairMeasurement(
                i, j, np.asarray(rp.rotation), np.asarray(rp.direction), r_prior, d_prior, base, sig
            )
        )
    return out


def _decide(est: MountEstimate | None, opts: MountOptions) -> tuple[str, str]:
    if est is None:
        return "untested", "too few verified pairs to measure the mount"
    if est.logged_inlier_fraction >= opts.min_inlier_fraction and (
        est.difference_deg <= opts.max_mount_error_deg or est.inliers <= est.logged_inliers * 1.1
    ):
        return "logged", "the logged mount agrees with the images"
    if est.inlier_fraction >= opts.min_inlier_fraction and est.well_conditioned:
        why = f"camera mount estimated from the images: differs from the log's by {est.difference_deg:.1f}°"
        return "estimated", why
    return "positions_only", (
        f"neither the logged mount ({est.logged_inlier_fraction:.0%} of {est.pairs} pairs) nor an estimated "
        f"one ({est.inlier_fraction:.0%}) explains the images' relative rotations"
    )


def check_rotation_priors(
    frames: Sequence[Any],
    names: Sequence[str],
    relative: Sequence[Any],
    sigma_m: Sequence[float] | None = None,
    opts: MountOptions | None = None,
) -> RotationPriorCheck:
    """Measure each agent's camera mount from its own verified pairs (`relative`: colmap.RelativePose)
    against the frames' rotation priors (FrameRecord.world_from_cam_prior; `sigma_m` the σ of each
    frame's prior centre), re-derive the rotation priors
    of agents whose mount was estimated, and say whether SfM may trust the rotation priors at all."""
    opts = opts or MountOptions()
    frames = list(frames)
    by_agent: dict[str, list[int]] = defaultdict(list)
    for k, f in enumerate(frames):
        by_agent[f.agent].append(k)
    index = {n: k for k, n in enumerate(names)}
    poses = [np.asarray(f.world_from_cam_prior, dtype=float) for f in frames]
    all_pairs = pair_measurements(poses, index, relative, sigma_m)
    trusted = True
    report: dict[str, Any] = {}
    warnings: list[str] = []
    for agent, members in sorted(by_agent.items()):
        mine = set(members)
        pairs = [p for p in all_pairs if p.i in mine and p.j in mine]
        est = estimate_mount(pairs, opts)
        decision, why = _decide(est, opts)
        rep: dict[str, Any] = {"decision": decision, "why": why, "pairs": len(pairs)}
        if est is not None:
            rep.update(
                {
                    "inlier_fraction": est.inlier_fraction,
                    "logged_inlier_fraction": est.logged_inlier_fraction,
                    "difference_deg": est.difference_deg,
                    "rotation_residual_deg": est.rotation_residual_deg,
                    "logged_rotation_residual_deg": est.logged_rotation_residual_deg,
                    "correction_quat_xyzw": Rotation.from_matrix(est.correction).as_quat().tolist(),
                    "well_conditioned": est.well_conditioned,
                }
            )
        if decision == "estimated":
            assert est is not None
            yt = est.correction.T
            for k in members:
                m = poses[k].copy()
                m[:3, :3] = m[:3, :3] @ yt
                frames[k] = frames[k].replace(world_from_cam_prior=m)
            warnings.append(f"agent {agent}: {why}; its rotation priors are re-derived with the estimate")
        elif decision == "positions_only":
            trusted = False
            warnings.append(f"agent {agent}: {why}; SfM uses the position priors only")
        elif decision == "untested":
            rep["why"] = why
        report[agent] = rep
    return RotationPriorCheck(frames, trusted, report, warnings)


def rederive_priors(frames: Sequence[Any], check: dict[str, Any], skip: set[str]) -> list[Any]:
    """`frames` with the rotation priors of agents whose mount SfM estimated (`check`: the sfm stats'
    "rotation_priors") re-derived the same way, except the frame ids in `skip` (already done)."""
    fix = {
        agent: Rotation.from_quat(r["correction_quat_xyzw"]).as_matrix().T
        for agent, r in check.get("agents", {}).items()
        if r.get("decision") == "estimated"
    }
    out = []
    for f in frames:
        yt = fix.get(f.agent)
        if yt is not None and f.frame_id not in skip:
            m = np.array(f.world_from_cam_prior, dtype=float)
            m[:3, :3] = m[:3, :3] @ yt
            f = f.replace(world_from_cam_prior=m)
        out.append(f)
    return out


def mount_from_model(
    logged: Sequence[Any], names: Sequence[str], posed: dict[str, F64], max_spread_deg: float = 5.0
) -> dict[str, F64]:
    """Per agent, the mount correction Y that the registered model implies: C_i = P_i Yᵀ for the logged
    rotation priors P_i and the refined rotations C_i, so Y = C_iᵀ P_i for every frame; their robust mean
    (scipy `Rotation.mean`, frames more than `max_spread_deg` from a first mean dropped). Much tighter than
    the two-view estimate: it averages every registered frame after bundle adjustment. Agents with fewer
    than 3 registered frames are left out."""
    by_agent: dict[str, list[F64]] = defaultdict(list)
    for f, n in zip(logged, names):
        if n in posed:
            c = np.asarray(posed[n])[:3, :3]
            by_agent[f.agent].append(c.T @ np.asarray(f.world_from_cam_prior)[:3, :3])
    out = {}
    for agent, ys in by_agent.items():
        if len(ys) < 3:
            continue
        rots = Rotation.from_matrix(np.array(ys))
        mean = rots.mean()
        keep = (rots * mean.inv()).magnitude() <= np.radians(max_spread_deg)
        if keep.sum() >= 3:
            mean = rots[keep].mean()
        out[agent] = mean.as_matrix()
    return out


def adopt_model_mount(
    frames: Sequence[Any], logged: Sequence[Any], implied: dict[str, F64], reports: dict[str, dict[str, Any]]
) -> tuple[list[Any], list[str]]:
    """Record the model's mount (`mount_from_model`) in each agent's report; agents whose mount was
    estimated get their rotation priors re-derived from the logged ones with the model's correction
    (the frames SfM did not register included). Returns the frames and the warnings to show."""
    fixed: dict[str, dict[str, Any]] = {}
    warnings = []
    for agent, y in sorted(implied.items()):
        rep = reports.get(agent)
        if rep is None:
            continue
        rep["model_difference_deg"] = angle_deg(y)
        rep["model_correction_quat_xyzw"] = Rotation.from_matrix(y).as_quat().tolist()
        if rep["decision"] == "estimated":
            rep["correction_quat_xyzw"] = rep["model_correction_quat_xyzw"]
            fixed[agent] = rep
            warnings.append(
                f"agent {agent}: camera mount measured by the registered model: differs from the log's by "
                f"{rep['model_difference_deg']:.1f}°"
            )
    redone = rederive_priors(logged, {"agents": fixed}, set())
    return [r if f.agent in fixed else f for f, r in zip(frames, redone)], warnings
