"""Thin wrappers over pycolmap 4.x — the only module in the project that imports pycolmap.

Conventions are converted here and nowhere else:
- Pixel centres: OpenCV puts the centre of pixel (0, 0) at (0, 0), COLMAP at (0.5, 0.5): cx, cy gain
  +0.5 on the way in (`camera_from_opencv`).
- Distortion: OpenCV (k1, k2, p1, p2[, k3]) maps onto COLMAP's OPENCV (no k3) or FULL_OPENCV model.
- Poses: pycolmap gives `cam_from_world`; callers get 4x4 `world_from_cam` numpy arrays.
- Pose priors are CARTESIAN camera centres in the site frame (metres) with a 3x3 covariance (m²), so
  prior-weighted bundle adjustment leaves the model in the site frame, metric.

Working size (recon.worksize): SfM runs on images no larger than its working size, with cameras scaled to
it (`scale_camera`: focal lengths and principal point by the per-axis ratios of the sizes, distortion
unchanged), so every pixel threshold keeps its meaning whatever the camera; `SparseModel.rescale_images`
scales the model's cameras and keypoints back to the original image size before it is written.

COLMAP's glog output goes to a file: `colmap_log(path)` routes glog to stderr and points file
descriptor 2 at the file for the duration (glog's own file sink appends a time stamp and pid to the
name, so it cannot write a given path). Anything else the process writes to fd 2 meanwhile lands
there too.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import sys
from collections.abc import Iterator, Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pycolmap
from numpy.typing import NDArray

from aerial_common.errors import InputFileError

F64 = NDArray[np.float64]

__all__ = [
    "CameraSpec",
    "ImageSpec",
    "SiftOptions",
    "MapperOptions",
    "TriangulationOptions",
    "Similarity",
    "SparseModel",
    "camera_from_opencv",
    "opencv_K_from_camera",
    "self_calibration_camera",
    "scale_camera",
    "colmap_log",
    "create_database",
    "extract_sift",
    "extract_sift_opencv",
    "match_spatial",
    "match_pairs",
    "match_exhaustive",
    "database_counts",
    "keypoint_counts",
    "read_features",
    "relative_poses",
    "RelativePose",
    "incremental_map",
    "seed_from_poses",
    "read_model",
]


# --------------------------------------------------------------------------- cameras


@dataclass(frozen=True)
class CameraSpec:
    """A COLMAP camera: model name, image size and parameters in COLMAP's convention."""

    model: str
    width: int
    height: int
    params: tuple[float, ...]
    has_prior_focal_length: bool = True


def camera_from_opencv(K: F64, dist: F64, width: int, height: int) -> CameraSpec:
    """COLMAP camera for OpenCV intrinsics K (pixel centres at integer coordinates) and distortion
    (k1, k2, p1, p2[, k3]): PINHOLE without distortion, OPENCV, or FULL_OPENCV when k3 != 0."""
    fx, fy = float(K[0, 0]), float(K[1, 1])
    cx, cy = float(K[0, 2]) + 0.5, float(K[1, 2]) + 0.5
    d = np.zeros(5)
    d[: len(dist)] = dist
    if not np.any(d):
        return CameraSpec("PINHOLE", width, height, (fx, fy, cx, cy))
    if d[4] == 0.0:
        return CameraSpec("OPENCV", width, height, (fx, fy, cx, cy, *map(float, d[:4])))
    return CameraSpec("FULL_OPENCV", width, height, (fx, fy, cx, cy, *map(float, d), 0.0, 0.0, 0.0))


def self_calibration_camera(width: int, height: int, focal_factor: float = 1.2) -> CameraSpec:
    """Uncalibrated start for self-calibration: SIMPLE_RADIAL, focal = factor x the longer side (the
    COLMAP default guess), principal point at the image centre, no prior on the focal length."""
    f = focal_factor * max(width, height)
    return CameraSpec("SIMPLE_RADIAL", width, height, (f, width / 2.0, height / 2.0, 0.0), False)


def scale_camera(spec: CameraSpec, width: int, height: int) -> CameraSpec:
    """The camera for the same images resampled to `width` x `height` (COLMAP's Camera.rescale: focal
    lengths and principal point scaled per axis; one focal length by the mean of the two ratios)."""
    if (spec.width, spec.height) == (width, height):
        return spec
    cam = _camera(spec)
    cam.rescale(int(width), int(height))
    return _spec(cam)


def opencv_K_from_camera(spec: CameraSpec) -> F64:
    """OpenCV K of a COLMAP camera (inverse of the +0.5 shift)."""
    cam = _camera(spec)
    K = np.asarray(cam.calibration_matrix(), dtype=float).copy()
    K[0, 2] -= 0.5
    K[1, 2] -= 0.5
    return K


def _camera(spec: CameraSpec) -> pycolmap.Camera:
    cam = pycolmap.Camera(model=spec.model, width=spec.width, height=spec.height, params=list(spec.params))
    cam.has_prior_focal_length = spec.has_prior_focal_length
    return cam


def _spec(cam: pycolmap.Camera) -> CameraSpec:
    return CameraSpec(
        cam.model.name,
        int(cam.width),
        int(cam.height),
        tuple(map(float, cam.params)),
        cam.has_prior_focal_length,
    )


# --------------------------------------------------------------------------- logging


@contextlib.contextmanager
def colmap_log(path: Path | None) -> Iterator[None]:
    """Send COLMAP's log (glog) to `path` (appending) while the block runs; None leaves it alone."""
    if path is None:
        yield
        return
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    log = pycolmap.logging
    saved_flags = (log.logtostderr, log.minloglevel)
    sys.stderr.flush()
    saved_fd = os.dup(2)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
    try:
        log.logtostderr = True
        log.minloglevel = 0
        os.dup2(fd, 2)
        yield
    finally:
        sys.stderr.flush()
        os.dup2(saved_fd, 2)
        os.close(saved_fd)
        os.close(fd)
        log.logtostderr, log.minloglevel = saved_flags


# --------------------------------------------------------------------------- database


@dataclass(frozen=True)
class ImageSpec:
    """An image to put in the database: its name under the image directory, the index of its camera in
    the camera list, and an optional position prior (camera centre, site frame, m; covariance m²)."""

    name: str
    camera_index: int
    prior_position_m: F64 | None = None
    prior_covariance_m2: F64 | None = None


def create_database(
    db_path: Path, cameras: Sequence[CameraSpec], images: Sequence[ImageSpec]
) -> dict[str, int]:
    """A fresh COLMAP 4.x database with one trivial rig per camera, one trivial frame per image and the
    position priors. Returns image name -> image id. Feature extraction later fills these images
    (it finds them by name and keeps their cameras)."""
    db_path = Path(db_path)
    db_path.unlink(missing_ok=True)
    ids: dict[str, int] = {}
    with pycolmap.Database.open(db_path) as db:
        cams, rig_ids = [], []
        for spec in cameras:
            cam = _camera(spec)
            cam.camera_id = db.write_camera(cam)
            rig = pycolmap.Rig()
            rig.add_ref_sensor(cam.sensor_id)
            cams.append(cam)
            rig_ids.append(db.write_rig(rig))
        for spec in images:
            cam = cams[spec.camera_index]
            image = pycolmap.Image(name=spec.name, camera_id=cam.camera_id)
            image.image_id = db.write_image(image)
            frame = pycolmap.Frame()
            frame.rig_id = rig_ids[spec.camera_index]
            frame.add_data_id(image.data_id)
            db.write_frame(frame)
            if spec.prior_position_m is not None:
                cov = spec.prior_covariance_m2 if spec.prior_covariance_m2 is not None else np.eye(3)
                db.write_pose_prior(
                    pycolmap.PosePrior(
                        corr_data_id=image.data_id,
                        position=np.asarray(spec.prior_position_m, dtype=float),
                        position_covariance=np.asarray(cov, dtype=float),
                        coordinate_system=pycolmap.PosePriorCoordinateSystem.CARTESIAN,
                    )
                )
            ids[spec.name] = int(image.image_id)
    return ids


def database_counts(db_path: Path) -> dict[str, int]:
    """Table sizes; `verified_pairs` counts image pairs whose geometric verification kept inliers."""
    with pycolmap.Database.open(Path(db_path)) as db:
        _, geometries = db.read_two_view_geometries()
        return {
            "images": int(db.num_images()),
            "cameras": int(db.num_cameras()),
            "pose_priors": int(db.num_pose_priors()),
            "keypoints": int(db.num_keypoints()),
            "matched_pairs": int(db.num_matched_image_pairs()),
            "verified_pairs": sum(len(g.inlier_matches) > 0 for g in geometries),
        }


@dataclass(frozen=True)
class RelativePose:
    """A verified pair's relative pose from its essential matrix: `cam2_from_cam1` rotation and the unit
    direction of its translation (camera 1's centre seen from camera 2, in camera 2's axes)."""

    name1: str
    name2: str
    rotation: F64  # 3x3, cam2_from_cam1
    direction: F64  # (3,), unit
    num_inliers: int


def relative_poses(db_path: Path) -> list[RelativePose]:
    """The relative poses of the calibrated (essential-matrix) verified pairs of the database; pairs
    without one (planar, panoramic, degenerate, uncalibrated) are left out."""
    out = []
    with pycolmap.Database.open(Path(db_path)) as db:
        names = {im.image_id: im.name for im in db.read_all_images()}
        pair_ids, geometries = db.read_two_view_geometries()
        for pid, g in zip(pair_ids, geometries):
            if g.config != pycolmap.TwoViewGeometryConfiguration.CALIBRATED or len(g.inlier_matches) == 0:
                continue
            t = np.asarray(g.cam2_from_cam1.translation, dtype=float)
            n = float(np.linalg.norm(t))
            if not np.isfinite(n) or n < 1e-12:
                continue
            i1, i2 = pycolmap.pair_id_to_image_pair(int(pid))
            r = np.asarray(g.cam2_from_cam1.rotation.matrix(), dtype=float)
            out.append(RelativePose(names[i1], names[i2], r, t / n, len(g.inlier_matches)))
    return out


def read_features(db_path: Path, name: str) -> tuple[F64, NDArray[np.uint8]]:
    """Keypoints (N, 6: x, y in COLMAP pixels and the affine frame a11 a12 a21 a22) and descriptors
    (N, 128 bytes) of the named image."""
    with pycolmap.Database.open(Path(db_path)) as db:
        image = db.read_image_with_name(name)
        kp = np.asarray(db.read_keypoints(image.image_id), dtype=float)
        desc = np.asarray(db.read_descriptors(image.image_id).data, dtype=np.uint8)
    return kp, desc


def keypoint_counts(db_path: Path) -> dict[str, int]:
    """Image name -> number of SIFT keypoints."""
    with pycolmap.Database.open(Path(db_path)) as db:
        return {im.name: int(db.num_keypoints_for_image(im.image_id)) for im in db.read_all_images()}


# --------------------------------------------------------------------------- features and matching


@dataclass(frozen=True)
class SiftOptions:
    num_threads: int = 2  # 0: all cores
    max_num_features: int = 8192
    peak_threshold: float = 0.02 / 3.0  # COLMAP's default
    # 0: full size; else SIFT on the image downscaled to this long side, keypoints scaled back to the
    # image's size (COLMAP's extractor scales them to the camera's size, which must equal the image's)
    max_image_size: int = 0
    first_octave: int = -1  # COLMAP's default -1 upsamples the image 2x first; 0 does not (4x less work)


def _threads(n: int) -> int:
    return -1 if n <= 0 else n


def extract_sift(db_path: Path, image_dir: Path, names: Sequence[str], opts: SiftOptions) -> None:
    """CPU SIFT for the named images, which must already be in the database (`create_database`)."""
    eo = pycolmap.FeatureExtractionOptions()
    eo.num_threads = _threads(opts.num_threads)
    eo.use_gpu = False
    eo.max_image_size = opts.max_image_size if opts.max_image_size > 0 else -1
    eo.sift.max_num_features = opts.max_num_features
    eo.sift.peak_threshold = opts.peak_threshold
    eo.sift.first_octave = opts.first_octave
    pycolmap.extract_features(
        Path(db_path),
        Path(image_dir),
        image_names=list(names),
        reader_options=pycolmap.ImageReaderOptions(),
        extraction_options=eo,
        device=pycolmap.Device.cpu,
    )


def _opencv_sift(
    path: Path, opts: SiftOptions, camera_size: tuple[int, int]
) -> tuple[np.ndarray, np.ndarray]:
    grey = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if grey is None:
        raise InputFileError(f"{path}: not a readable image")
    if (grey.shape[1], grey.shape[0]) != camera_size:
        # Keypoints are in the camera's pixels: an image of another size would misplace all of them.
        raise InputFileError(
            f"{path}: {grey.shape[1]}x{grey.shape[0]} px, but its camera is {camera_size[0]}x{camera_size[1]}"
        )
    factor = 1.0
    if opts.max_image_size > 0 and max(grey.shape) > opts.max_image_size:
        factor = opts.max_image_size / max(grey.shape)
        size = (round(grey.shape[1] * factor), round(grey.shape[0] * factor))
        grey = cv2.resize(grey, size, interpolation=cv2.INTER_AREA)
    # OpenCV divides contrastThreshold by the number of layers per octave; VLFeat's (COLMAP's) peak
    # threshold is the DoG value itself: same detector threshold at 3x (measured: similar counts).
    # enable_precise_upscale: the default 2x upsampling shifts every keypoint by +0.25 px (measured
    # against COLMAP's SIFT on Gaussian blobs at known centres).
    sift = cv2.SIFT_create(
        nfeatures=opts.max_num_features,
        contrastThreshold=3.0 * opts.peak_threshold,
        edgeThreshold=10.0,
        enable_precise_upscale=True,
    )
    kps, desc = sift.detectAndCompute(grey, None)
    if not kps:
        return np.zeros((0, 6), np.float32), np.zeros((0, 128), np.uint8)
    # COLMAP: pixel centres at +0.5 (pixel edges at integers, so a downscale maps by the factor alone).
    xy = (np.array([k.pt for k in kps], dtype=np.float64) + 0.5) / factor
    # OpenCV's size is the diameter of the neighbourhood; its angle is in degrees, clockwise in the
    # image (y down) — the same sense as COLMAP's affine frame columns.
    scale = np.array([k.size for k in kps]) / (2.0 * factor)
    ang = np.radians([k.angle for k in kps])
    c, s = scale * np.cos(ang), scale * np.sin(ang)
    keypoints = np.column_stack([xy, c, -s, s, c]).astype(np.float32)
    # RootSIFT (COLMAP's L1_ROOT normalisation) scaled to COLMAP's unsigned-byte range: 512 x unit L2.
    d = np.asarray(desc, dtype=np.float64)
    d /= np.maximum(d.sum(axis=1, keepdims=True), 1e-12)
    d = np.sqrt(d)
    return keypoints, np.minimum(np.round(512.0 * d), 255).astype(np.uint8)


def extract_sift_opencv(db_path: Path, image_dir: Path, names: Sequence[str], opts: SiftOptions) -> None:
    """SIFT by OpenCV (about 3x less CPU than COLMAP's CPU SIFT at 640x480, measured) written into the
    database in COLMAP's conventions: keypoints as affine frames with pixel centres at +0.5, RootSIFT
    descriptors as unsigned bytes. OpenCV's SIFT always works on the 2x upsampled image (COLMAP's
    first_octave -1); `first_octave` is ignored. The descriptor layout differs from COLMAP's, so
    every image of a database must come from the same extractor."""
    image_dir = Path(image_dir)
    with pycolmap.Database.open(Path(db_path)) as db:
        cams = {c.camera_id: (int(c.width), int(c.height)) for c in db.read_all_cameras()}
        images = db.read_all_images()
        ids = {im.name: im.image_id for im in images}
        sizes = {im.name: cams[im.camera_id] for im in images}
    missing = [n for n in names if n not in ids]
    if missing:
        raise ValueError(f"{db_path}: image {missing[0]!r} is not in the database")
    saved = cv2.getNumThreads()
    cv2.setNumThreads(1)  # parallel over images instead: no nested thread pools
    try:
        workers = opts.num_threads if opts.num_threads > 0 else (os.cpu_count() or 1)
        with ThreadPoolExecutor(max_workers=workers) as pool:
            results = pool.map(lambda n: _opencv_sift(image_dir / n, opts, sizes[n]), names)
            with pycolmap.Database.open(Path(db_path)) as db:
                for name, (kp, desc) in zip(names, results):
                    db.write_keypoints(ids[name], kp)
                    db.write_descriptors(
                        ids[name], pycolmap.FeatureDescriptors(pycolmap.FeatureExtractorType.SIFT, desc)
                    )
    finally:
        cv2.setNumThreads(saved)


def _matching(num_threads: int) -> pycolmap.FeatureMatchingOptions:
    mo = pycolmap.FeatureMatchingOptions()
    mo.num_threads = _threads(num_threads)
    mo.use_gpu = False
    return mo


def _verification(min_num_inliers: int) -> pycolmap.TwoViewGeometryOptions:
    vo = pycolmap.TwoViewGeometryOptions()
    vo.min_num_inliers = min_num_inliers
    # The relative pose of each verified pair (decomposed E, cheirality-checked): the images' own
    # measurement of the camera rotations, against which recon.mount checks the logged mount.
    vo.compute_relative_pose = True
    return vo


def match_spatial(
    db_path: Path, max_distance_m: float, max_num_neighbors: int, num_threads: int, min_num_inliers: int = 15
) -> None:
    """Match each image with its nearest neighbours by prior position, in 3-D (ignore_z False: a tower
    mission stacks views vertically)."""
    po = pycolmap.SpatialPairingOptions(
        ignore_z=False, max_distance=float(max_distance_m), max_num_neighbors=int(max_num_neighbors)
    )
    po.num_threads = _threads(num_threads)
    pycolmap.match_spatial(
        Path(db_path),
        matching_options=_matching(num_threads),
        pairing_options=po,
        verification_options=_verification(min_num_inliers),
        device=pycolmap.Device.cpu,
    )


def match_pairs(
    db_path: Path,
    pairs: Sequence[tuple[str, str]],
    pairs_path: Path,
    num_threads: int,
    min_num_inliers: int = 15,
) -> None:
    """Match an explicit list of image-name pairs (written to `pairs_path`). Pairs already matched in
    the database are skipped by COLMAP, so this adds to an earlier matching pass."""
    pairs_path = Path(pairs_path)
    pairs_path.write_text("".join(f"{a} {b}\n" for a, b in pairs), encoding="utf-8")
    if not pairs:
        return
    pycolmap.match_image_pairs(
        Path(db_path),
        matching_options=_matching(num_threads),
        pairing_options=pycolmap.ImportedPairingOptions(match_list_path=pairs_path),
        verification_options=_verification(min_num_inliers),
        device=pycolmap.Device.cpu,
    )


def match_exhaustive(db_path: Path, num_threads: int, min_num_inliers: int = 15) -> None:
    pycolmap.match_exhaustive(
        Path(db_path),
        matching_options=_matching(num_threads),
        verification_options=_verification(min_num_inliers),
        device=pycolmap.Device.cpu,
    )


# --------------------------------------------------------------------------- models


@dataclass(frozen=True)
class Similarity:
    """new_from_old: p_new = scale * rotation @ p_old + translation."""

    scale: float
    rotation: F64
    translation: F64


class SparseModel:
    """A reconstruction (wraps pycolmap.Reconstruction); poses and points are plain numpy."""

    def __init__(self, rec: pycolmap.Reconstruction) -> None:
        self._rec = rec

    @property
    def num_registered(self) -> int:
        return int(self._rec.num_reg_images())

    @property
    def num_points(self) -> int:
        return int(self._rec.num_points3D())

    @property
    def mean_reprojection_error_px(self) -> float:
        return float(self._rec.compute_mean_reprojection_error()) if self.num_points else float("nan")

    @property
    def mean_track_length(self) -> float:
        return float(self._rec.compute_mean_track_length()) if self.num_points else float("nan")

    def world_from_cam(self) -> dict[str, F64]:
        """Image name -> 4x4 world_from_cam (OpenCV camera axes, which COLMAP shares) of registered images."""
        out = {}
        for image in self._rec.images.values():
            if image.has_pose:
                m = np.eye(4)
                m[:3, :] = np.asarray(image.cam_from_world().inverse().matrix(), dtype=float)
                out[image.name] = m
        return out

    def cameras(self) -> dict[str, CameraSpec]:
        """Image name -> its (possibly refined) camera."""
        return {im.name: _spec(self._rec.cameras[im.camera_id]) for im in self._rec.images.values()}

    def points_xyz(self) -> F64:
        if not self.num_points:
            return np.zeros((0, 3))
        return np.array([p.xyz for p in self._rec.points3D.values()], dtype=float)

    def align_to_locations(
        self, names: Sequence[str], xyz_m: F64, max_error_m: float, min_common_images: int = 3, seed: int = 0
    ) -> Similarity | None:
        """Robust similarity (LO-RANSAC on camera centres) taking this model onto `xyz_m` (site frame);
        applied in place. None when fewer than `min_common_images` agree."""
        ro = pycolmap.RANSACOptions()
        ro.max_error = float(max_error_m)  # COLMAP refuses a max_error of 0
        ro.random_seed = int(seed)
        sim = pycolmap.align_reconstruction_to_locations(
            self._rec, list(names), np.asarray(xyz_m, dtype=float), int(min_common_images), ro
        )
        if sim is None:
            return None
        self._rec.transform(sim)
        m = np.asarray(sim.matrix(), dtype=float)
        scale = float(sim.scale)
        return Similarity(scale, m[:3, :3] / scale, m[:3, 3].copy())

    def refine_with_priors(
        self,
        db_path: Path,
        robust: bool,
        refine_intrinsics: bool,
        num_threads: int,
        reprojection_loss: str = "trivial",
        reprojection_loss_scale_px: float = 1.0,
        prior_sigma_floor_m: float = 0.0,
        max_num_iterations: int = 100,
        function_tolerance: float = 1e-6,
        inner_iterations: bool = False,
    ) -> dict[str, float | str]:
        """One more global bundle adjustment of all registered images with the database's position
        priors, run to convergence. The mapper's last adjustment leaves the model short of the
        prior-weighted optimum in its gauge (7 similarity degrees of freedom that only the priors
        fix); measured on the synthetic tower: camera-centre error 0.23 → 0.17 m with 0.3 m priors.

        `reprojection_loss` ("trivial", "cauchy", "soft_l1", "huber"; scale in pixels) bounds the
        pull of wrong matches that survived the mapper's 4 px filter; `prior_sigma_floor_m` raises the
        priors' covariance eigenvalues to at least that σ (an over-confident estimator otherwise pins
        the cameras to its own correlated errors). `function_tolerance` 1e-6 is Ceres' own default:
        with COLMAP's 0 the robust BA ran into the iteration cap (measured on the sample: 101
        iterations and 13.8 s CPU against 39 and 5.9 s, the same camera centres to 0.1 mm).

        `inner_iterations`: Ceres' inner iterations (after each Levenberg-Marquardt step, the points,
        an independent set, are re-optimised one by one). From a near-converged start the robust BA
        otherwise creeps: every step takes about half of the cost decrease it could (trust-region
        ratio ~2) for tens of iterations, moving the points, not the cameras; with them it stops in a
        few (measured on the bench helix, 80 frames: 35 -> 9 iterations, 4.3 -> 2.2 s CPU; centres
        0.6 mm rms from the fully converged ones, against 0.001 mm without). From a far start (UWB
        attitudes) they cost more than they save."""
        with pycolmap.Database.open(Path(db_path)) as db:
            priors = [_floored(p, prior_sigma_floor_m) for p in db.read_all_pose_priors()]
        opts = pycolmap.BundleAdjustmentOptions()
        opts.refine_principal_point = False
        opts.refine_focal_length = True
        opts.refine_extra_params = True
        opts.print_summary = False
        opts.ceres.loss_function_type = _loss(reprojection_loss)
        opts.ceres.loss_function_scale = float(reprojection_loss_scale_px)
        opts.ceres.solver_options.num_threads = _threads(num_threads)
        opts.ceres.solver_options.max_num_iterations = int(max_num_iterations)
        opts.ceres.solver_options.function_tolerance = float(function_tolerance)
        opts.ceres.solver_options.use_inner_iterations = bool(inner_iterations)
        config = pycolmap.BundleAdjustmentConfig()
        for image_id in self._rec.reg_image_ids():
            config.add_image(image_id)
        for camera_id, cam in self._rec.cameras.items():
            if cam.has_prior_focal_length and not refine_intrinsics:
                config.set_constant_cam_intrinsics(camera_id)
        prior_opts = pycolmap.PosePriorBundleAdjustmentOptions()
        if robust:
            prior_opts.ceres.prior_position_loss_function_type = pycolmap.LossFunctionType.CAUCHY
        adjuster = pycolmap.create_pose_prior_bundle_adjuster(opts, prior_opts, config, priors, self._rec)
        summary = adjuster.solve()
        self._rec.update_point_3d_errors()
        return {
            "termination": str(summary.termination_type).split(".")[-1],
            "usable": bool(summary.is_solution_usable()),
            "iterations": _iterations(summary),
        }

    def triangulate(
        self, db_path: Path, image_dir: Path, scratch_dir: Path, opts: TriangulationOptions
    ) -> None:
        """Re-triangulate all points from the database's verified matches with the current poses held
        fixed (COLMAP's point triangulator: triangulation, track completion and merging, point-only
        bundle adjustment, filtering). Replaces this model's points."""
        scratch_dir = Path(scratch_dir)
        shutil.rmtree(scratch_dir, ignore_errors=True)
        scratch_dir.mkdir(parents=True)
        po = pycolmap.IncrementalPipelineOptions()
        po.num_threads = _threads(opts.num_threads)
        po.random_seed = opts.seed
        po.triangulation.random_seed = opts.seed
        po.min_num_matches = opts.min_num_matches
        po.extract_colors = True
        po.ba_global_max_refinements = 1
        tri = po.triangulation
        tri.create_max_angle_error = tri.continue_max_angle_error = opts.max_angle_error_deg
        tri.merge_max_reproj_error = tri.complete_max_reproj_error = opts.max_reproj_error_px
        po.mapper.filter_max_reproj_error = opts.max_reproj_error_px
        po.mapper.filter_min_tri_angle = opts.min_tri_angle_deg
        tri.min_angle = opts.min_tri_angle_deg
        self._rec = pycolmap.triangulate_points(
            self._rec, Path(db_path), Path(image_dir), scratch_dir, clear_points=True, options=po
        )
        shutil.rmtree(scratch_dir, ignore_errors=True)

    def rescale_images(self, sizes: dict[str, tuple[int, int]]) -> None:
        """Scale the cameras and keypoints to the image sizes (image name -> (width, height)) in place, e.g.
        from SfM's working size back to the originals; the points' reprojection errors are recomputed (in
        pixels of the new size). Images not named keep their camera's size."""
        target: dict[int, tuple[int, int]] = {}
        for im in self._rec.images.values():
            if im.name in sizes:
                size = tuple(int(v) for v in sizes[im.name])
                if target.setdefault(im.camera_id, size) != size:
                    raise ValueError(f"camera {im.camera_id}: its images differ in size, e.g. {im.name!r}")
        ratios: dict[int, F64] = {}
        for camera_id, (w, h) in target.items():
            cam = self._rec.cameras[camera_id]
            if (int(cam.width), int(cam.height)) != (w, h):
                ratios[camera_id] = np.array([w / cam.width, h / cam.height])
                cam.rescale(w, h)
        if not ratios:
            return
        for im in self._rec.images.values():
            ratio = ratios.get(im.camera_id)
            if ratio is not None:
                for p in im.points2D:
                    p.xy = np.asarray(p.xy) * ratio
        self._rec.update_point_3d_errors()

    def observations_per_image(self) -> dict[str, int]:
        """Image name -> number of its keypoints that are observations of a 3-D point."""
        return {im.name: int(im.num_points3D) for im in self._rec.images.values() if im.has_pose}

    def deregister(self, names: Sequence[str]) -> None:
        """Remove the named images' poses and observations (points left with < 2 views are deleted)."""
        wanted = set(names)
        for image in list(self._rec.images.values()):
            if image.name in wanted and image.has_pose:
                self._rec.deregister_frame(image.frame_id)

    def write(self, model_dir: Path, text: bool = False) -> None:
        """Binary model (cameras, images, points3D, rigs, frames .bin) into an existing directory, plus
        the .txt files when `text`."""
        self._rec.write(Path(model_dir))
        if text:
            self._rec.write_text(Path(model_dir))

    def export_ply(self, path: Path) -> None:
        self._rec.export_PLY(Path(path))


def _iterations(summary: pycolmap.BundleAdjustmentSummary) -> int:
    """Ceres' iteration count (successful + unsuccessful steps); -1 without a Ceres summary."""
    ceres = getattr(summary, "ceres_summary", None)
    if ceres is None:
        return -1
    return int(ceres.num_successful_steps + ceres.num_unsuccessful_steps)


def _loss(name: str) -> pycolmap.LossFunctionType:
    return getattr(pycolmap.LossFunctionType, name.upper())


def _floored(prior: pycolmap.PosePrior, sigma_floor_m: float) -> pycolmap.PosePrior:
    if sigma_floor_m <= 0.0:
        return prior
    cov = np.asarray(prior.position_covariance, dtype=float)
    w, v = np.linalg.eigh(0.5 * (cov + cov.T))
    return pycolmap.PosePrior(
        corr_data_id=prior.corr_data_id,
        position=np.asarray(prior.position, dtype=float),
        position_covariance=(v * np.maximum(w, sigma_floor_m**2)) @ v.T,
        coordinate_system=prior.coordinate_system,
    )


@dataclass(frozen=True)
class TriangulationOptions:
    num_threads: int = 2
    seed: int = 0
    min_num_matches: int = 15
    max_angle_error_deg: float = 2.0  # COLMAP's default
    max_reproj_error_px: float = 4.0  # COLMAP's default
    min_tri_angle_deg: float = 1.5  # COLMAP's default


def seed_from_poses(db_path: Path, world_from_cam: dict[str, F64]) -> SparseModel:
    """A model with the database's cameras and images, each image registered at the given 4x4
    `world_from_cam` (image name -> pose; images not named are left out) and no points: the start of
    mapping from known (prior) poses. Images carry their database keypoints."""
    rec = pycolmap.Reconstruction()
    with pycolmap.Database.open(Path(db_path)) as db:
        for cam in db.read_all_cameras():
            rec.add_camera_with_trivial_rig(cam)
        for im in db.read_all_images():
            pose = world_from_cam.get(im.name)
            if pose is None:
                continue
            r = np.asarray(pose, dtype=float)[:3, :3]
            cam_from_world = pycolmap.Rigid3d(
                pycolmap.Rotation3d(r.T), -r.T @ np.asarray(pose, dtype=float)[:3, 3]
            )
            keypoints = np.asarray(db.read_keypoints(im.image_id), dtype=float)[:, :2]
            image = pycolmap.Image(
                name=im.name, keypoints=keypoints, camera_id=im.camera_id, image_id=im.image_id
            )
            # Trivial frames share the image's id (create_database writes frames in image order).
            rec.add_image_with_trivial_frame(image, cam_from_world)
    return SparseModel(rec)


def read_model(model_dir: Path) -> SparseModel:
    return SparseModel(pycolmap.Reconstruction(Path(model_dir)))


@dataclass(frozen=True)
class MapperOptions:
    use_prior_position: bool = True
    robust_prior_loss: bool = True
    refine_intrinsics: bool = False  # cameras without a prior focal length are always refined
    num_threads: int = 2
    seed: int = 0
    min_num_matches: int = 15
    min_model_size: int = 5
    multiple_models: bool = True
    ba_global_ratio: float = 1.1  # global BA each time the model grows by this factor (COLMAP's default)


def _emptied(directory: Path) -> Path:
    """`directory`, created empty (a mapper's scratch output)."""
    directory = Path(directory)
    shutil.rmtree(directory, ignore_errors=True)
    directory.mkdir(parents=True)
    return directory


def _largest_first(recs: Mapping[int, pycolmap.Reconstruction]) -> list[SparseModel]:
    models = [SparseModel(r) for r in recs.values()]
    return sorted(models, key=lambda m: m.num_registered, reverse=True)


def incremental_map(
    db_path: Path, image_dir: Path, scratch_dir: Path, opts: MapperOptions
) -> list[SparseModel]:
    """COLMAP's incremental mapper (prior-weighted BA when `use_prior_position`). Returns the models,
    largest first. `scratch_dir` receives COLMAP's own output and is emptied first."""
    scratch_dir = _emptied(scratch_dir)
    po = pycolmap.IncrementalPipelineOptions()
    po.use_prior_position = opts.use_prior_position
    po.use_robust_loss_on_prior_position = opts.robust_prior_loss
    po.min_num_matches = opts.min_num_matches
    po.min_model_size = opts.min_model_size
    po.multiple_models = opts.multiple_models
    po.ba_global_frames_ratio = opts.ba_global_ratio
    po.ba_global_points_ratio = opts.ba_global_ratio
    po.num_threads = _threads(opts.num_threads)
    po.random_seed = opts.seed
    po.extract_colors = True
    refine = opts.refine_intrinsics
    po.ba_refine_focal_length = refine
    po.ba_refine_extra_params = refine
    po.ba_refine_principal_point = False
    po.mapper.abs_pose_refine_focal_length = refine
    po.mapper.abs_pose_refine_extra_params = refine
    po.mapper.num_threads = _threads(opts.num_threads)
    po.mapper.random_seed = opts.seed
    po.triangulation.random_seed = opts.seed
    # COLMAP only refines the intrinsics of cameras flagged as lacking a prior focal length when the
    # flags are on; for self-calibrated cameras turn them on (the calibrated ones stay constant below).
    with pycolmap.Database.open(Path(db_path)) as db:
        cams = db.read_all_cameras()
    uncalibrated = [c.camera_id for c in cams if not c.has_prior_focal_length]
    if uncalibrated and not refine:
        po.ba_refine_focal_length = True
        po.ba_refine_extra_params = True
        po.mapper.abs_pose_refine_focal_length = True
        po.mapper.abs_pose_refine_extra_params = True
        constant = {c.camera_id for c in cams if c.has_prior_focal_length}
        po.constant_cameras = constant
        po.mapper.constant_cameras = constant
    pycolmap.set_random_seed(opts.seed)
    recs = pycolmap.incremental_mapping(Path(db_path), Path(image_dir), scratch_dir, options=po)
    return _largest_first(recs)


def global_map(db_path: Path, image_dir: Path, scratch_dir: Path, opts: MapperOptions) -> list[SparseModel]:
    """pycolmap's global mapper (GLOMAP's method: rotation averaging, then global positioning of cameras
    and points, then bundle adjustment and re-triangulation). It ignores pose priors: the model is in an
    arbitrary frame and scale. Returns the models, largest first; `scratch_dir` is emptied first."""
    scratch_dir = _emptied(scratch_dir)
    po = pycolmap.GlobalPipelineOptions()
    po.min_num_matches = opts.min_num_matches
    po.min_model_size = opts.min_model_size
    po.multiple_models = opts.multiple_models
    po.num_threads = _threads(opts.num_threads)
    po.random_seed = opts.seed
    po.mapper.num_threads = _threads(opts.num_threads)
    po.mapper.random_seed = opts.seed
    po.mapper.global_positioning.use_gpu = False
    po.mapper.bundle_adjustment.ceres.use_gpu = False
    pycolmap.set_random_seed(opts.seed)
    recs = pycolmap.global_mapping(Path(db_path), Path(image_dir), scratch_dir, options=po)
    return _largest_first(recs)
