"""SfM stage: keyframes with UWB pose priors → a metric sparse model in the site frame.

Steps (each timed): a COLMAP database with the known intrinsics (or a self-calibrating camera when a
frame has no calibration) and the camera-centre priors with their covariance; SIFT (OpenCV's, written
into the database, or COLMAP's CPU SIFT); spatial matching on the priors in 3-D plus sequential
neighbours of each agent (or exhaustive matching, the plain baseline); mapping, either

- "prior_poses" (default): every frame starts at its UWB pose; points are triangulated from the
  verified matches with a ray tolerance wide enough for the UWB attitude error, then robust
  prior-weighted bundle adjustment and strict re-triangulation alternate. Its cost is linear in
  the verified pairs (matches, observations). No incremental
  registration: the cost is a few triangulations and BAs, and frames with weak texture cannot split
  the model (measured on the sample with the sparser first_octave-0 features: 230/240 frames
  registered where the incremental mapper kept 109 in its largest model). Frames with fewer than
  `min_observations` triangulated keypoints end unregistered. It needs the intrinsics of every
  frame; without them (self-calibration) or without priors the incremental mapper runs; or
- "incremental": COLMAP's incremental mapper with prior-weighted BA.

Cartesian priors put the model in the site frame (z up, metres, origin at anchor A1) without any
alignment. With priors off the incremental mapper runs, the model is in an arbitrary frame and
scale; it can then be brought onto the priors by a robust similarity (the baseline's path) or left
as it is and reported as not metric.

The BA between the two triangulations stops early (`mapping_ba_function_tolerance`, 1e-3): it only
has to bring the UWB attitudes within the strict ray tolerance, and the strict re-triangulation and
the final BA start from there.

A last prior-weighted global bundle adjustment (run to convergence) follows the mapper, with a robust
(Cauchy, 1 px) loss on the reprojection errors: wrong matches that survived the 4 px filters
otherwise pull weakly constrained cameras by decimetres (measured on the sample: refined centre RMSE
0.068 → 0.045 m, max 0.38 → 0.20 m, on the same incremental model).

SfM works at a working size (`max_image_size_px`, recon.worksize): cameras, keypoints and every pixel
tolerance are at the size of the images in `image_dir` (the enhance stage resamples larger keyframes), and
the model is scaled back to the original image size before it is written, so sfm/model opens with the
original photos and frames.csv gets intrinsics at the original size; `mean_reprojection_error_px` stays in
working-size pixels (`mean_reprojection_error_original_px` beside it).

Frames that the kept (largest) model does not register keep their prior pose with status
"unregistered"; so do frames registered far from their prior (the prior gate), which leave the model
before it is written: sfm/model holds exactly the registered frames. Registered frames carry the
model's pose (site frame when metric, the model's own frame otherwise) and the model's camera.
Everything pycolmap-specific lives in recon/colmap.py; this module handles FrameRecords,
configuration, artifacts and statistics.

Artifacts in `work_dir`: database.db, model/ (COLMAP binary model, .txt on request), points.ply,
sfm_stats.json; the model directory and files are written under temporary names, then renamed.
"""

from __future__ import annotations

import errno
import json
import math
import shutil
import time
from collections import defaultdict
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from aerial_common.config import spec, to_dict
from aerial_common.errors import InputFileError
from aerial_common.run.atomic import atomic_path, atomic_write_text, replace_dir
from aerial_common.run.frames import FrameRecord, image_name, rotation_difference_deg
from recon import colmap, mount
from recon.worksize import image_size, working_size

F64 = NDArray[np.float64]
Georegistration = Literal["pose_priors", "sim3", "none"]


@dataclass(frozen=True)
class SfmConfig:
    use_prior_position: bool = spec(
        True, doc="prior-weighted bundle adjustment (model lands in the site frame)"
    )
    robust_prior_loss: bool = spec(True, doc="robust (Cauchy) loss on the position priors: UWB outliers")
    prior_sigma_m: float = spec(
        0.5, lo=0.001, hi=100.0, doc="camera-centre prior σ for frames without covariance"
    )
    prior_sigma_floor_m: float = spec(
        0.01,
        lo=0.0,
        hi=10.0,
        doc="smallest prior σ accepted (filters can be over-confident). The smoother's marginals are ~1 cm: "
        "on the sample a 1 cm floor gave refined 0.0188/0.0187 m RMSE against 0.0208/0.0214 m at 2 cm",
    )
    pairing: Literal["spatial", "exhaustive"] = spec("spatial", doc="spatial: pairs from the priors")
    spatial_max_distance_m: float | None = spec(
        None, lo=0.01, hi=1000.0, doc="radius of spatial pairing; None: derived from the keyframe spacing"
    )
    spatial_distance_factor: float = spec(
        3.0,
        lo=1.0,
        hi=50.0,
        doc="derived radius = factor x median nearest-keyframe spacing + prior noise margin",
    )
    spatial_max_neighbors: int = spec(20, lo=1, hi=1000)
    sequential_overlap: int = spec(
        3, lo=0, hi=100, doc="also match each keyframe with its next N of the same agent"
    )
    refine_intrinsics: bool = spec(False, doc="refine focal length and distortion of calibrated cameras too")
    sift_max_num_features: int = spec(8192, lo=64, hi=65536)
    sift_peak_threshold: float = spec(0.02 / 3.0, lo=1e-4, hi=0.1, doc="lower: more features on weak texture")
    sift_extractor: Literal["colmap", "opencv"] = spec(
        "opencv", doc="opencv: OpenCV's SIFT written into the database (about 3x less CPU, measured)"
    )
    sift_first_octave: int = spec(
        -1, lo=-1, hi=1, doc="-1: upsample 2x first (COLMAP's default, small-scale features); 0: 4x less work"
    )
    max_image_size_px: int = spec(
        1600,
        lo=0,
        hi=100000,
        doc="SfM's working size: images with a longer side are resampled to it (recon.enhance) and SIFT, "
        "matching and bundle adjustment run there; sfm/model is scaled back to the original size. "
        "0: full size",
    )
    min_num_inliers: int = spec(15, lo=5, hi=1000, doc="verified inliers for an image pair to count")
    min_model_size: int = spec(5, lo=2, hi=100000)
    mapper: Literal["incremental", "prior_poses", "global"] = spec(
        "prior_poses",
        doc="incremental: COLMAP's mapper with prior-weighted BA; prior_poses: triangulate from the UWB "
        "poses, then alternate prior-weighted BA and re-triangulation (without priors or without "
        "intrinsics for every frame, the incremental mapper runs); global: pycolmap's global mapper "
        "(GLOMAP), for images without usable priors (with priors its model is aligned to them, then BA)",
    )
    prior_pose_rounds: int = spec(1, lo=1, hi=10, doc="prior_poses: BA + re-triangulation rounds")
    prior_pose_angle_error_deg: float = spec(
        4.0,
        lo=0.5,
        hi=20.0,
        doc="prior_poses: ray tolerance of the first triangulation (UWB attitude)",
    )
    min_observations: int = spec(
        30, lo=3, hi=100000, doc="prior_poses: a frame with fewer triangulated keypoints is unregistered"
    )
    check_rotation_priors: bool = spec(
        True,
        doc="measure each camera's mount from the verified pairs' relative rotations (recon.mount): "
        "re-derive the rotation priors with a mount that differs from the log's, and map from the "
        "position priors only where no mount explains the images",
    )
    min_prior_pose_fraction: float = spec(
        0.8,
        lo=0.0,
        hi=1.0,
        doc="prior_poses registering fewer keyframes than this: the incremental mapper (position "
        "priors only) runs too and the model that registers more is kept (0: never)",
    )
    multiple_models: bool = spec(True, doc="let the mapper start new models; the largest is kept")
    ba_global_ratio: float = spec(
        1.5,
        lo=1.01,
        hi=10.0,
        doc="global BA when the model has grown by this factor (COLMAP: 1.1); the priors and the final "
        "prior BA hold the model in between (measured: mapping 1.7x faster, same accuracy)",
    )
    prior_gate_m: float = spec(1.0, lo=0.01, hi=1e6, doc="refined centre farther than this and ...")
    prior_gate_sigma: float = spec(8.0, lo=1.0, hi=1000.0, doc="... this many prior σ from the UWB: rejected")
    final_prior_ba: bool = spec(
        True, doc="a last prior-weighted global BA to convergence (the mapper stops short of it)"
    )
    reprojection_loss: Literal["trivial", "cauchy", "soft_l1", "huber"] = spec(
        "cauchy", doc="loss on the reprojection errors of the final (and prior_poses) BA: wrong matches"
    )
    reprojection_loss_scale_px: float = spec(1.0, lo=0.01, hi=100.0)
    ba_max_num_iterations: int = spec(100, lo=1, hi=10000, doc="final (and prior_poses) BA iteration cap")
    ba_function_tolerance: float = spec(
        1e-6,
        lo=0.0,
        hi=0.1,
        doc="relative cost change that ends the final BA (COLMAP: 0; Ceres: 1e-6). 1e-5 halves the "
        "iterations with the same camera RMSE; on the sample, defect picks through the dense mesh were "
        "3.1-3.8 cm median in 4 fresh runs at 1e-5 against 2.6-3.0 cm in 2 at 1e-6 (runs vary)",
    )
    mapping_ba_function_tolerance: float = spec(
        1e-3,
        lo=0.0,
        hi=0.1,
        doc="prior_poses: the same for the BA between the loose and the strict triangulation, which only "
        "has to bring the UWB attitudes within the strict ray tolerance; the final BA converges from there "
        "(measured: 94 -> 11 iterations on the sample, the same final poses: centre RMSE 0.0439 m both)",
    )
    final_ba_inner_iterations: bool = spec(
        True,
        doc="final BA: Ceres inner iterations (points re-optimised after each step); without them the "
        "robust BA creeps to the tolerance in ~35 small steps that move the points (measured: 35 -> 9-17 "
        "iterations; centres 0.3-0.6 mm rms from those without, the same RMSE against the truth)",
    )
    align_without_priors: bool = spec(
        False, doc="with use_prior_position off: similarity-align the model to the priors afterwards"
    )
    align_max_error_m: float = spec(1.0, lo=0.001, hi=100.0, doc="inlier threshold of that alignment")
    num_threads: int = spec(2, lo=0, hi=1024, doc="0: all cores")
    seed: int = spec(0, lo=0, hi=2**31 - 1)
    write_text_model: bool = spec(False, doc="also write cameras/images/points3D .txt")


@dataclass(frozen=True)
class SfmResult:
    frames: list[FrameRecord]  # input order; status registered/unregistered, refined pose in the site frame
    model_dir: Path | None  # None when nothing could be reconstructed
    ply_path: Path | None
    database_path: Path
    stats_path: Path
    georegistration: Georegistration
    stats: dict[str, Any] = field(repr=False)

    @property
    def metric(self) -> bool:
        """True when poses and points are in the site frame in metres."""
        return self.georegistration != "none"

    @property
    def num_registered(self) -> int:
        return sum(f.status == "registered" for f in self.frames)


# --------------------------------------------------------------------------- inputs


def _check_inputs(frames: Sequence[FrameRecord], image_dir: Path, max_side_px: int) -> list[str]:
    if not frames:
        raise InputFileError("sfm: no frames given")
    ids = [f.frame_id for f in frames]
    if len(set(ids)) != len(ids):
        dup = next(i for i in ids if ids.count(i) > 1)
        raise InputFileError(f"sfm: frame id {dup!r} appears more than once")
    names = [image_name(f) for f in frames]
    for name in names:
        if any(c.isspace() for c in name):
            raise InputFileError(
                f"sfm: image name {name!r} contains white space (COLMAP pair lists cannot hold it)"
            )
    missing = [n for n in names if not (image_dir / n).is_file()]
    if missing:
        raise InputFileError(f"{image_dir}: {len(missing)} keyframe image(s) missing, first {missing[0]!r}")
    for f, name in zip(frames, names):
        want, got = working_size(f.width, f.height, max_side_px), image_size(image_dir / name)
        if got != want:
            raise InputFileError(
                f"{image_dir / name}: {got[0]}x{got[1]} px, SfM works at {want[0]}x{want[1]} for this "
                f"{f.width}x{f.height} frame (sfm.max_image_size_px = {max_side_px}; the enhance stage "
                "writes them)"
            )
    return names


def _prior_covariance(frame: FrameRecord, cfg: SfmConfig) -> F64:
    cov = (
        frame.position_cov_prior if frame.position_cov_prior is not None else np.eye(3) * cfg.prior_sigma_m**2
    )
    cov = 0.5 * (cov + cov.T)
    w, v = np.linalg.eigh(cov)
    w = np.maximum(w, cfg.prior_sigma_floor_m**2)
    return (v * w) @ v.T


def _cameras(frames: Sequence[FrameRecord], max_side_px: int) -> tuple[list[colmap.CameraSpec], list[int]]:
    """One COLMAP camera per distinct calibration, at the working size; frames without K get one
    self-calibrated camera per agent and image size (each agent flies one physical camera)."""
    specs: list[colmap.CameraSpec] = []
    index: dict[Any, int] = {}
    per_frame = []
    for f in frames:
        size = working_size(f.width, f.height, max_side_px)
        if f.K is None:
            key: Any = ("uncalibrated", f.agent, f.width, f.height)
            make = lambda size=size: colmap.self_calibration_camera(*size)  # noqa: E731
        else:
            key = ("calibrated", f.width, f.height, f.K.tobytes(), f.dist.tobytes())
            make = lambda f=f, size=size: colmap.scale_camera(  # noqa: E731
                colmap.camera_from_opencv(f.K, f.dist, f.width, f.height), *size
            )
        if key not in index:
            index[key] = len(specs)
            specs.append(make())
        per_frame.append(index[key])
    return specs, per_frame


def spatial_radius_m(centres_m: F64, sigmas_m: F64, cfg: SfmConfig) -> float:
    """Spatial pairing radius: the configured one, or factor x the median nearest-neighbour spacing of
    the prior camera centres plus a margin for the prior noise (two σ of a difference of two priors)."""
    if cfg.spatial_max_distance_m is not None:
        return float(cfg.spatial_max_distance_m)
    if len(centres_m) < 2:
        return 1.0
    d, _ = cKDTree(centres_m).query(centres_m, k=2)
    spacing = float(np.median(d[:, 1]))
    return cfg.spatial_distance_factor * max(spacing, 1e-3) + 2.0 * math.sqrt(2.0) * float(
        np.median(sigmas_m)
    )


def sequential_pairs(
    frames: Sequence[FrameRecord], names: Sequence[str], overlap: int
) -> list[tuple[str, str]]:
    """Each frame with the next `overlap` frames of the same agent, in time order."""
    by_agent: dict[str, list[tuple[float, str]]] = defaultdict(list)
    for f, n in zip(frames, names):
        by_agent[f.agent].append((f.t_s, n))
    pairs = []
    for seq in by_agent.values():
        seq.sort()
        for i in range(len(seq)):
            for k in range(1, overlap + 1):
                if i + k < len(seq):
                    pairs.append((seq[i][1], seq[i + k][1]))
    return pairs


# --------------------------------------------------------------------------- artifacts


_WRITE_MARGIN_BYTES = 1 << 20  # less free space than this after a write: the write may have been cut short


def _write_model(model: colmap.SparseModel, work_dir: Path, text: bool) -> tuple[Path, Path]:
    model_dir, ply = work_dir / "model", work_dir / "points.ply"
    tmp = work_dir / ".model.tmp"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir()
    model.write(tmp, text=text)
    # COLMAP writes through C++ streams, which fail silently on a full disk: read the model back.
    try:
        back = colmap.read_model(tmp)
        complete = (back.num_registered, back.num_points) == (model.num_registered, model.num_points)
    except (RuntimeError, ValueError):
        complete = False
    if not complete:
        if shutil.disk_usage(work_dir).free < _WRITE_MARGIN_BYTES:
            raise OSError(errno.ENOSPC, "No space left on device (the model came out incomplete)", str(tmp))
        raise RuntimeError(f"{tmp}: the model written by COLMAP does not read back")
    with atomic_path(ply, suffix=".tmp.ply") as ply_tmp:
        model.export_ply(ply_tmp)
        if shutil.disk_usage(work_dir).free < _WRITE_MARGIN_BYTES:
            raise OSError(errno.ENOSPC, "No space left on device (the PLY may be incomplete)", str(ply_tmp))
        replace_dir(tmp, model_dir)
    return model_dir, ply


def _summary(values: Sequence[float]) -> dict[str, float]:
    if not values:
        return {"median": float("nan"), "max": float("nan")}
    a = np.asarray(values, dtype=float)
    return {"median": float(np.median(a)), "max": float(np.max(a))}


def _json_ready(x: Any) -> Any:
    if isinstance(x, dict):
        return {str(k): _json_ready(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_json_ready(v) for v in x]
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, np.generic):
        return _json_ready(x.item())
    return x


# --------------------------------------------------------------------------- the stage


def _disagreeing_with_priors(
    frames: Sequence[FrameRecord], names: Sequence[str], posed: Mapping[str, F64], cfg: SfmConfig
) -> list[str]:
    """The registered frames whose refined centre is outside the prior gate (`_agrees_with_prior`)."""
    return [
        n
        for f, n in zip(frames, names)
        if n in posed and f.has_prior and not _agrees_with_prior(f, posed[n], cfg)
    ]


def _agrees_with_prior(f: FrameRecord, world_from_cam: np.ndarray, cfg: SfmConfig) -> bool:
    """The refined camera centre lies within max(prior_gate_m, prior_gate_sigma·σ) of the UWB prior."""
    cov = f.position_cov_prior
    sigma = cfg.prior_sigma_m if cov is None else float(np.sqrt(max(np.trace(np.asarray(cov)) / 3.0, 0.0)))
    gate = max(cfg.prior_gate_m, cfg.prior_gate_sigma * max(sigma, cfg.prior_sigma_floor_m))
    return float(np.linalg.norm(np.asarray(world_from_cam)[:3, 3] - f.centre_prior_m)) <= gate


def _prior_ba(
    model: colmap.SparseModel,
    db_path: Path,
    cfg: SfmConfig,
    function_tolerance: float,
    inner_iterations: bool = False,
) -> dict[str, Any]:
    return model.refine_with_priors(
        db_path,
        cfg.robust_prior_loss,
        cfg.refine_intrinsics,
        cfg.num_threads,
        reprojection_loss=cfg.reprojection_loss,
        reprojection_loss_scale_px=cfg.reprojection_loss_scale_px,
        max_num_iterations=cfg.ba_max_num_iterations,
        function_tolerance=function_tolerance,
        inner_iterations=inner_iterations,
    )


def _map_from_prior_poses(
    frames: Sequence[FrameRecord],
    names: Sequence[str],
    db_path: Path,
    image_dir: Path,
    work_dir: Path,
    cfg: SfmConfig,
    timings: dict[str, float],
    cpu: dict[str, float],
) -> tuple[colmap.SparseModel, list[dict[str, Any]]]:
    """Mapping without incremental registration: every frame starts at its UWB pose, points are
    triangulated from the verified matches with a ray tolerance wide enough for the UWB attitude
    error, then prior-weighted (robust) BA and strict re-triangulation alternate. The final BA of
    run_sfm follows. Frames the matches do not reach end with no observations (unregistered there)."""
    model = colmap.seed_from_poses(db_path, {n: f.world_from_cam_prior for f, n in zip(frames, names)})
    # Pixel tolerances are at the working size, where the keypoints are.
    focal_px = [
        float(f.K[0, 0]) * working_size(f.width, f.height, cfg.max_image_size_px)[0] / f.width
        for f in frames
        if f.K is not None
    ]
    loose_deg = cfg.prior_pose_angle_error_deg
    loose = colmap.TriangulationOptions(
        num_threads=cfg.num_threads,
        seed=cfg.seed,
        min_num_matches=cfg.min_num_inliers,
        max_angle_error_deg=loose_deg,
        max_reproj_error_px=max(4.0, float(np.median(focal_px)) * math.tan(math.radians(loose_deg))),
    )
    strict = colmap.TriangulationOptions(
        num_threads=cfg.num_threads, seed=cfg.seed, min_num_matches=cfg.min_num_inliers
    )
    scratch = work_dir / ".triangulator"
    for key in ("mapping_triangulate", "mapping_ba"):
        timings[key] = cpu[key] = 0.0

    def lap(key: str, t0: tuple[float, float]) -> tuple[float, float]:
        t1 = (time.perf_counter(), time.process_time())
        timings[key] += t1[0] - t0[0]
        cpu[key] += t1[1] - t0[1]
        return t1

    t = (time.perf_counter(), time.process_time())
    model.triangulate(db_path, image_dir, scratch, loose)
    t = lap("mapping_triangulate", t)
    ba_reports = []
    for _ in range(cfg.prior_pose_rounds):
        ba_reports.append(_prior_ba(model, db_path, cfg, cfg.mapping_ba_function_tolerance))
        t = lap("mapping_ba", t)
        model.triangulate(db_path, image_dir, scratch, strict)
        t = lap("mapping_triangulate", t)
    return model, ba_reports


def run_sfm(
    frames: Sequence[FrameRecord], image_dir: Path, work_dir: Path, cfg: SfmConfig, log_path: Path | None
) -> SfmResult:
    """Reconstruct the keyframes `frames` whose images are `image_dir / image_name(frame)`. COLMAP's
    log goes to `log_path` (appended). Reruns start from scratch in `work_dir`."""
    image_dir, work_dir = Path(image_dir), Path(work_dir)
    names = _check_inputs(frames, image_dir, cfg.max_image_size_px)
    work_dir.mkdir(parents=True, exist_ok=True)
    db_path = work_dir / "database.db"
    # Wall time, and CPU time of the whole process (all threads): on a shared machine the CPU time
    # is the steadier measure of the work done.
    timings: dict[str, float] = {}
    cpu: dict[str, float] = {}
    t_start, c_start = time.perf_counter(), time.process_time()

    def lap(step: str, t0: tuple[float, float]) -> tuple[float, float]:
        t1 = (time.perf_counter(), time.process_time())
        timings[step] = t1[0] - t0[0]
        cpu[step] = t1[1] - t0[1]
        return t1

    centres = np.array([f.centre_prior_m for f in frames])
    covs = [_prior_covariance(f, cfg) for f in frames]
    sigmas = np.array([math.sqrt(float(np.trace(c)) / 3.0) for c in covs])
    cam_specs, cam_index = _cameras(frames, cfg.max_image_size_px)
    images = [
        colmap.ImageSpec(n, ci, c, cov) if f.has_prior else colmap.ImageSpec(n, ci)
        for f, n, ci, c, cov in zip(frames, names, cam_index, centres, covs)
    ]
    # Spatial pairing needs positions: frames without any prior are matched exhaustively.
    pairing_mode = cfg.pairing if any(f.has_prior for f in frames) else "exhaustive"
    pairing: dict[str, Any] = {"mode": pairing_mode}
    # Triangulating at the prior poses needs the intrinsics too: self-calibrating cameras (a focal
    # length guessed to 20 %) go through the incremental mapper.
    from_prior_poses = (
        cfg.mapper == "prior_poses" and cfg.use_prior_position and all(f.K is not None for f in frames)
    )
    with colmap.colmap_log(log_path):
        t = (t_start, c_start)
        colmap.create_database(db_path, cam_specs, images)
        t = lap("database", t)
        extract = colmap.extract_sift_opencv if cfg.sift_extractor == "opencv" else colmap.extract_sift
        extract(
            db_path,
            image_dir,
            names,
            colmap.SiftOptions(
                cfg.num_threads,
                cfg.sift_max_num_features,
                cfg.sift_peak_threshold,
                0,  # the images are at the working size already
                cfg.sift_first_octave,
            ),
        )
        t = lap("extract", t)
        if pairing_mode == "exhaustive":
            colmap.match_exhaustive(db_path, cfg.num_threads, cfg.min_num_inliers)
            t = lap("match", t)
            pairing["matched_pairs"] = colmap.database_counts(db_path)["matched_pairs"]
        else:
            radius = spatial_radius_m(centres, sigmas, cfg)
            colmap.match_spatial(
                db_path, radius, cfg.spatial_max_neighbors, cfg.num_threads, cfg.min_num_inliers
            )
            t = lap("match_spatial", t)
            pairing["spatial_radius_m"] = radius
            pairing["spatial_pairs"] = colmap.database_counts(db_path)["matched_pairs"]
            seq = sequential_pairs(frames, names, cfg.sequential_overlap)
            colmap.match_pairs(
                db_path, seq, work_dir / "sequential_pairs.txt", cfg.num_threads, cfg.min_num_inliers
            )
            t = lap("match_sequential", t)
            pairing["sequential_pairs_listed"] = len(seq)
            pairing["matched_pairs"] = colmap.database_counts(db_path)["matched_pairs"]
        counts = colmap.database_counts(db_path)
        pairing["verified_pairs"] = counts["verified_pairs"]
        rotation_priors: dict[str, Any] = {"checked": False}
        logged_frames = list(frames)
        if cfg.check_rotation_priors and cfg.use_prior_position:
            # The rotation priors decide where prior_poses triangulates: check them against the images.
            check = mount.check_rotation_priors(frames, names, colmap.relative_poses(db_path), sigmas)
            frames = check.frames
            rotation_priors = {"checked": True, "trusted": check.trusted, "agents": check.report}
            mount_warnings = check.warnings
            if from_prior_poses and not check.trusted:
                from_prior_poses = False
            t = lap("mount_check", t)
        else:
            mount_warnings = []
        rotation_priors["used"] = from_prior_poses
        mapping_ba: list[dict[str, Any]] = []
        incremental_opts = colmap.MapperOptions(
            use_prior_position=cfg.use_prior_position,
            robust_prior_loss=cfg.robust_prior_loss,
            refine_intrinsics=cfg.refine_intrinsics,
            num_threads=cfg.num_threads,
            seed=cfg.seed,
            min_num_matches=cfg.min_num_inliers,
            min_model_size=cfg.min_model_size,
            multiple_models=cfg.multiple_models,
            ba_global_ratio=cfg.ba_global_ratio,
        )
        if from_prior_poses:
            sub: dict[str, float] = {}
            sub_cpu: dict[str, float] = {}
            prior_model, mapping_ba = _map_from_prior_poses(
                frames, names, db_path, image_dir, work_dir, cfg, sub, sub_cpu
            )
            models = [prior_model]
            enough = sum(k >= cfg.min_observations for k in prior_model.observations_per_image().values())
            if enough < cfg.min_prior_pose_fraction * len(frames):
                # A wrong rotation prior must not fail a solvable log: map from the positions too.
                alt = colmap.incremental_map(db_path, image_dir, work_dir / ".mapper", incremental_opts)
                if alt and alt[0].num_registered > enough:
                    from_prior_poses = False
                    models, mapping_ba = alt, []
                    mount_warnings.append(
                        f"prior-pose mapping registered {enough} of {len(frames)} keyframes; the mapper from "
                        f"the position priors only registered {alt[0].num_registered}: its model is kept"
                    )
                rotation_priors["fallback_registered"] = alt[0].num_registered if alt else 0
                rotation_priors["used"] = from_prior_poses
        else:
            mapper_fn = colmap.global_map if cfg.mapper == "global" else colmap.incremental_map
            models = mapper_fn(db_path, image_dir, work_dir / ".mapper", incremental_opts)
        t = lap("mapping", t)
        if from_prior_poses:
            timings.update(sub)  # the mapping's parts (inside "mapping")
            cpu.update(sub_cpu)
        georeg: Georegistration = "none"
        reprojection_error_px = float("nan")
        alignment: dict[str, Any] | None = None
        final_ba: dict[str, Any] | None = None
        few_observations = 0
        rejected: list[str] = []
        model = models[0] if models else None
        if model is not None:
            if cfg.use_prior_position and cfg.mapper == "global":
                # The global mapper ignores the priors: bring its model onto them before the prior BA.
                posed = model.world_from_cam()
                reg = [i for i, n in enumerate(names) if n in posed]
                model.align_to_locations(
                    [names[i] for i in reg], centres[reg], cfg.align_max_error_m, seed=cfg.seed
                )
            if cfg.use_prior_position:
                georeg = "pose_priors"
                if cfg.final_prior_ba:
                    final_ba = _prior_ba(
                        model, db_path, cfg, cfg.ba_function_tolerance, cfg.final_ba_inner_iterations
                    )
                    t = lap("final_ba", t)
                if from_prior_poses:
                    weak = [n for n, k in model.observations_per_image().items() if k < cfg.min_observations]
                    model.deregister(weak)
                    few_observations = len(weak)
                rejected = _disagreeing_with_priors(frames, names, model.world_from_cam(), cfg)
                # Registered far from where the UWB says the camera was: a wrong registration (repetitive,
                # symmetric structure) is worse than none. It leaves the model before the model is written,
                # so sfm/model holds exactly the frames the frames table calls registered.
                model.deregister(rejected)
            elif cfg.align_without_priors:
                posed = model.world_from_cam()
                reg = [i for i, n in enumerate(names) if n in posed and frames[i].has_prior]
                sim = model.align_to_locations(
                    [names[i] for i in reg], centres[reg], cfg.align_max_error_m, seed=cfg.seed
                )
                if sim is not None:
                    georeg = "sim3"
                    alignment = {"scale": sim.scale, "translation_m": sim.translation.tolist()}
                t = lap("align", t)
            if model.num_registered == 0:
                model = None
        if model is not None:
            # Everything after this line sees the model at the original image size (cameras, keypoints;
            # poses and points do not change); the statistics keep the working size's pixels.
            reprojection_error_px = model.mean_reprojection_error_px
            model.rescale_images({n: (f.width, f.height) for f, n in zip(frames, names)})
            model_dir, ply = _write_model(model, work_dir, cfg.write_text_model)
            t = lap("write", t)
        else:
            model_dir = ply = None
            # A model left by an earlier run must not pass for this run's.
            shutil.rmtree(work_dir / "model", ignore_errors=True)
            (work_dir / "points.ply").unlink(missing_ok=True)
    shutil.rmtree(work_dir / ".mapper", ignore_errors=True)
    timings["total"] = time.perf_counter() - t_start
    cpu["total"] = time.process_time() - c_start

    posed = model.world_from_cam() if model is not None else {}
    if rotation_priors.get("checked") and georeg == "pose_priors":
        # The registered model measures the mount far better than the pairs did (every frame, after BA).
        implied = mount.mount_from_model(logged_frames, names, posed)
        frames, more = mount.adopt_model_mount(frames, logged_frames, implied, rotation_priors["agents"])
        mount_warnings += more
    cameras = model.cameras() if model is not None else {}
    out_frames, d_pos, d_rot = [], [], []
    for f, n in zip(frames, names):
        if n not in posed:
            out_frames.append(f.replace(status="unregistered", world_from_cam_refined=None))
            continue
        # The refined pose is in the site frame when the model is metric, else in the model's own frame.
        cam = cameras[n]
        out_frames.append(
            f.replace(
                status="registered",
                world_from_cam_refined=posed[n],
                sfm_camera_model=cam.model,
                sfm_camera_params=cam.params,
            )
        )
        if georeg != "none" and f.has_prior:
            d_pos.append(float(np.linalg.norm(posed[n][:3, 3] - f.centre_prior_m)))
            d_rot.append(rotation_difference_deg(f.world_from_cam_prior, posed[n]))

    lever_arm = mount.lever_arm_check(out_frames) if georeg == "pose_priors" else {}
    mount_warnings += mount.lever_arm_warnings(lever_arm)
    stats: dict[str, Any] = {
        "frames": len(frames),
        "registered": len(posed),
        "unregistered": len(frames) - len(posed),
        "rejected_prior_disagreement": len(rejected),
        "unregistered_few_observations": few_observations,
        "mapper": "prior_poses" if from_prior_poses else "incremental",
        "rotation_priors": {**rotation_priors, "lever_arm": lever_arm},
        "warnings": mount_warnings,
        "georegistration": georeg,
        "metric": georeg != "none",
        "alignment": alignment,
        "mapping_ba": mapping_ba,
        "final_ba": final_ba,
        "cameras": [{"model": c.model, "width": c.width, "height": c.height} for c in cam_specs],
        "keypoints": counts["keypoints"],
        "pairing": pairing,
        "models": [{"registered": m.num_registered, "points": m.num_points} for m in models],
        # Frames only the smaller models registered: reported, left unregistered (their models are not kept).
        "registered_only_in_other_models": len(
            {n for m in models[1:] for n in m.world_from_cam()} - set(posed)
        ),
        "points": model.num_points if model else 0,
        "mean_reprojection_error_px": reprojection_error_px,  # at the working size
        "mean_reprojection_error_original_px": model.mean_reprojection_error_px if model else float("nan"),
        "max_image_size_px": cfg.max_image_size_px,
        "mean_track_length": model.mean_track_length if model else float("nan"),
        "refined_minus_prior": {"position_m": _summary(d_pos), "rotation_deg": _summary(d_rot)},
        "timings_s": timings,
        "cpu_s": cpu,
        "config": to_dict(cfg),
    }
    stats_path = work_dir / "sfm_stats.json"
    atomic_write_text(stats_path, json.dumps(_json_ready(stats), indent=2) + "\n")
    return SfmResult(out_frames, model_dir, ply, db_path, stats_path, georeg, stats)


# --------------------------------------------------------------------------- scoring against ground truth


@dataclass(frozen=True)
class PoseErrors:
    n: int
    centre_rmse_m: float
    centre_median_m: float
    centre_max_m: float
    rotation_median_deg: float
    rotation_max_deg: float


def pose_errors(
    frames: Sequence[FrameRecord],
    world_from_cam_true: Mapping[str, F64],
    which: Literal["refined", "prior"],
    frame_ids: Sequence[str] | None = None,
) -> PoseErrors:
    """Camera-centre and rotation errors of the refined poses (frames that have one) or of the priors,
    against the true `world_from_cam` per frame id (restricted to `frame_ids` when given)."""
    keep = set(frame_ids) if frame_ids is not None else None
    dc, dr = [], []
    for f in frames:
        if f.frame_id not in world_from_cam_true or (keep is not None and f.frame_id not in keep):
            continue
        pose = f.world_from_cam_refined if which == "refined" else f.world_from_cam_prior
        if pose is None:
            continue
        truth = np.asarray(world_from_cam_true[f.frame_id], dtype=float)
        dc.append(float(np.linalg.norm(pose[:3, 3] - truth[:3, 3])))
        dr.append(rotation_difference_deg(truth, pose))
    if not dc:
        nan = float("nan")
        return PoseErrors(0, nan, nan, nan, nan, nan)
    c = np.asarray(dc)
    return PoseErrors(
        n=len(dc),
        centre_rmse_m=float(np.sqrt(np.mean(c**2))),
        centre_median_m=float(np.median(c)),
        centre_max_m=float(np.max(c)),
        rotation_median_deg=float(np.median(dr)),
        rotation_max_deg=float(np.max(dr)),
    )
