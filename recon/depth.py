"""CPU depth and normal maps for the dense stage: rectified stereo (OpenCV SGBM) between each reference
view and its neighbours, a per-pixel median of the pairs that agree, a geometric consistency filter
across views, normals from the depth map, written into a COLMAP dense workspace.

Conventions: depth in metres along +z of the reference camera (OpenCV axes, which COLMAP shares);
normals unit vectors in the camera frame pointing towards the camera; K in the OpenCV pixel-centre
convention (pixel (u, v) has its centre at integer u, v). COLMAP puts centres at +0.5, so K read from a
COLMAP model loses 0.5 on cx, cy here (`read_views`); a map's pixel (row r, column c) is then the ray
through OpenCV pixel (c, r), which is COLMAP's (c + 0.5, r + 0.5), as fusion expects. Poses are 4x4
`world_from_cam` in the site frame.

Two passes, both per view and independent, hence run in a process pool by recon/dense.py:
1. photometric (`photometric_task`): SGBM on each (reference, neighbour) pair → depth in the reference,
   the pairs combined per pixel (the mean of those that agree, each weighted by (f·baseline)², its
   inverse depth variance), none where the reference is textureless (`min_texture_std`: SGBM's
   smoothness term fills blank paint with guesses) or where the matched blocks do not correlate
   (`min_match_ncc`, the match's own confidence) → `<name>.photometric.bin`;
2. geometric (`geometric_task`): each reference depth reprojected into the neighbours' photometric
   maps, kept where at least `min_consistent` agree within `geom_rel_tol`; normals from it →
   `<name>.geometric.bin` depth and normal maps (the ones `stereo_fusion` reads).
Every map is written under a temporary name and renamed. A task whose output exists is skipped, which
makes the passes resumable; recon/dense.py wipes the maps when the inputs or settings change.

Speed (2 cores, 640x480): SGBM is most of the photometric pass, so it is fed only the part of the
rectified pair where the reference can match (one `warpPerspective` per image does rectification,
transpose / mirror, the disparity shift and the crop); the geometric pass is whole-map float32 array
work (`cv2.transform`, `cv2.remap`) rather than per-point gathers; the map files are written and read
with numpy (the format is a 3-number text header and planar float32, byte-identical to pycolmap's).

Traps handled here: `stereoRectify` wants the translation shaped (3, 1); SGBM leaves its
leftmost numDisparities columns invalid (the window starts that far left of the reference); COLMAP's
normal maps are planar (channel-major), which `pycolmap.NormalMap.from_array` silently assumes of its
input (`write_normal_map` writes the planes). Import cv2 before pycolmap: with the reverse order cv2's
PNG writer crashed the process (libpng/zlib clash, seen with cv2 5.1 / pycolmap 4.2.1).
"""

from __future__ import annotations

import functools
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import cv2  # before pycolmap (see the module docstring)
import numpy as np
import pycolmap
from numpy.typing import NDArray

from aerial_common.config import spec
from aerial_common.errors import InputFileError
from aerial_common.run.atomic import atomic_path
from recon.dense_views import View

F32 = NDArray[np.float32]
F64 = NDArray[np.float64]

_SGBM_MODES = {
    "sgbm": cv2.STEREO_SGBM_MODE_SGBM,
    "sgbm_3way": cv2.STEREO_SGBM_MODE_SGBM_3WAY,
    "hh": cv2.STEREO_SGBM_MODE_HH,
}


@dataclass(frozen=True)
class DepthConfig:
    mode: Literal["sgbm", "sgbm_3way", "hh"] = spec(
        "sgbm_3way", doc="OpenCV SGBM variant (3way: 5 paths, fastest; hh: 8 paths, slowest)"
    )
    block_size: int = spec(5, lo=1, hi=15, doc="SGBM matching block, px (odd)")
    p1: float = spec(8.0, lo=0.0, hi=1000.0, doc="SGBM P1 = p1 x block² (small disparity changes)")
    p2: float = spec(32.0, lo=0.0, hi=4000.0, doc="SGBM P2 = p2 x block² (jumps); must exceed p1")
    uniqueness_ratio: int = spec(10, lo=0, hi=100, doc="SGBM: best cost must beat the second by this %")
    speckle_window_px: int = spec(100, lo=0, hi=10000, doc="SGBM speckle filter region size (0: off)")
    speckle_range_px: int = spec(2, lo=0, hi=64, doc="SGBM speckle filter disparity variation")
    disp12_max_diff_px: int = spec(1, lo=-1, hi=64, doc="SGBM left-right check, px (-1: off)")
    pre_filter_cap: int = spec(31, lo=1, hi=63, doc="SGBM prefilter clip")
    scale: float = spec(
        1.0,
        lo=0.1,
        hi=1.0,
        doc="image scale for matching; maps are written at this scale (fusion rescales). Measured on the "
        "sample (true poses, 80 low views): 1.0 → 2.9 cm median accuracy, 0.75 → 4.2 cm, 0.5 → 8.4 cm at "
        "about 3.3x, 1.5x, 1x the time",
    )
    clahe_clip: float = spec(0.0, lo=0.0, hi=40.0, doc="CLAHE on the grey images before matching (0: off)")
    max_num_disparities: int = spec(
        192,
        lo=16,
        hi=1024,
        doc="disparity search width cap, px (a wider range keeps the window holding most sparse points)",
    )
    max_rectified_growth: float = spec(
        1.25, lo=1.0, hi=3.0, doc="rectified image may grow by this per side to keep the resolution"
    )
    min_disparity_px: float = spec(0.5, lo=0.0, hi=100.0, doc="smaller disparities (far, noisy) dropped")
    pair_rel_tol: float = spec(0.02, lo=1e-4, hi=0.5, doc="pairs agree when within this of their median")
    min_pair_agree: int = spec(1, lo=1, hi=16, doc="agreeing pairs a pixel needs in the photometric map")
    pair_weighting: Literal["equal", "baseline"] = spec(
        "baseline",
        doc="mean of the agreeing pairs weighted equally, or by (f x baseline)², their inverse depth "
        "variance (a wide pair's depth is that much more precise)",
    )
    min_match_ncc: float = spec(
        0.3,
        lo=-1.0,
        hi=1.0,
        doc="no depth where the reference block and its matched neighbour block correlate less than "
        "this (zero-mean NCC over the matching block at SGBM's disparity; -1: off): on blank paint the "
        "blocks share only sensor noise. With min_texture_std 1.0 against 2.0 alone, same sparse models: "
        "textured control mesh F@5 0.793 -> 0.830, sample defect picks 1.8 -> 1.5 cm median",
    )
    min_texture_std: float = spec(
        1.0,
        lo=0.0,
        hi=64.0,
        doc="no depth where the reference image's grey-level standard deviation over the matching block "
        "is below this (0: off): block matching on blank paint returns the smoothness term's guess, "
        "not a measurement. Sample (5x5 blocks): white tower median 1.2, foundation 4.7; 2.0 alone "
        "dropped 22 % of the correct depths on the textured control mission (min_match_ncc does the rest)",
    )
    geom_rel_tol: float = spec(0.01, lo=1e-4, hi=0.5, doc="geometric filter: relative depth agreement")
    min_consistent: int = spec(1, lo=1, hi=16, doc="geometric filter: neighbour maps that must agree")
    normal_window_px: int = spec(5, lo=1, hi=31, doc="masked box average of the points before normals, px")
    max_depth_jump: float = spec(0.03, lo=1e-3, hi=1.0, doc="relative depth step that breaks a surface")
    min_component_px: int = spec(30, lo=0, hi=100000, doc="valid regions smaller than this are dropped")

    def validate(self) -> None:
        if self.block_size % 2 == 0:
            raise ValueError("block_size must be odd")
        if self.p2 <= self.p1:
            raise ValueError("p2 must exceed p1")


# --------------------------------------------------------------------------- reading the sparse model


def read_views(model_dir: Path) -> tuple[list[View], F64]:
    """Registered views of an undistorted (pinhole) COLMAP model and its sparse points (site frame).
    Point ids index the returned points array. Raises InputFileError for a non-pinhole camera."""
    rec = pycolmap.Reconstruction(Path(model_dir))
    ids = sorted(rec.points3D.keys())
    index = {pid: k for k, pid in enumerate(ids)}
    points = np.array([rec.points3D[p].xyz for p in ids], dtype=float).reshape(-1, 3)
    views = []
    for image in sorted(rec.images.values(), key=lambda im: im.name):
        if not image.has_pose:
            continue
        cam = rec.cameras[image.camera_id]
        if cam.model.name not in ("PINHOLE", "SIMPLE_PINHOLE"):
            raise InputFileError(f"{model_dir}: camera {cam.camera_id} is {cam.model.name}, not undistorted")
        K = np.asarray(cam.calibration_matrix(), dtype=float).copy()
        K[0, 2] -= 0.5
        K[1, 2] -= 0.5
        world_from_cam = np.eye(4)
        world_from_cam[:3, :] = np.asarray(image.cam_from_world().inverse().matrix(), dtype=float)
        pids = np.array([index[p.point3D_id] for p in image.points2D if p.has_point3D()], dtype=np.int64)
        views.append(View(image.name, K, int(cam.width), int(cam.height), world_from_cam, pids))
    return views, points


# --------------------------------------------------------------------------- map files


def depth_map_path(workspace: Path, name: str, kind: str) -> Path:
    return Path(workspace) / "stereo" / "depth_maps" / f"{name}.{kind}.bin"


def normal_map_path(workspace: Path, name: str, kind: str) -> Path:
    return Path(workspace) / "stereo" / "normal_maps" / f"{name}.{kind}.bin"


def write_colmap_array(path: Path, planes: F32) -> None:
    """A COLMAP .bin map (text header "W&H&C&", then the C planes of H x W little-endian float32, the
    layout of COLMAP's Mat<float>::Write, which pycolmap's DepthMap / NormalMap read) from (C, H, W),
    atomically. Written here rather than through pycolmap's from_array + write, which took 10x longer
    (35 ms for a 640x480 normal map)."""
    data = np.ascontiguousarray(planes, dtype="<f4")
    c, h, w = data.shape
    with atomic_path(path) as tmp, tmp.open("wb") as f:
        f.write(f"{w}&{h}&{c}&".encode("ascii"))
        f.write(data.tobytes())


def write_depth_map(path: Path, depth_m: F32) -> None:
    """COLMAP depth map (metres along +z_cam, 0 = none), atomically."""
    write_colmap_array(path, np.asarray(depth_m, dtype=np.float32)[None])


def write_normal_map(path: Path, normals: F32) -> None:
    """COLMAP normal map (H, W, 3) camera frame, atomically. COLMAP stores the channels as planes (the
    trap of `pycolmap.NormalMap.from_array`, which copies raw memory in that layout)."""
    write_colmap_array(path, np.asarray(normals, dtype=np.float32).transpose(2, 0, 1))


def read_depth_map(path: Path) -> F32:
    """(H, W) float32 depth map of a COLMAP .bin file."""
    return read_colmap_array(path)[..., 0]


def read_colmap_array(path: Path) -> F32:
    """Any COLMAP .bin map as (H, W, C) float32, parsed from the file (header "W&H&C&", planar data)."""
    raw = Path(path).read_bytes()
    head, pos = [], 0
    for _ in range(3):
        amp = raw.index(b"&", pos)
        head.append(int(raw[pos:amp]))
        pos = amp + 1
    w, h, c = head
    if len(raw) - pos != 4 * w * h * c:
        raise InputFileError(f"{path}: damaged COLMAP map ({w}x{h}x{c}, {len(raw)} bytes)")
    data = np.frombuffer(raw, dtype="<f4", count=w * h * c, offset=pos)
    return np.ascontiguousarray(data.reshape(c, h, w).transpose(1, 2, 0), dtype=np.float32)


def load_grey(path: Path, clahe_clip: float = 0.0) -> NDArray[np.uint8]:
    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if img is None:
        raise InputFileError(f"{path}: missing or unreadable image")
    if clahe_clip > 0:
        img = cv2.createCLAHE(clipLimit=clahe_clip, tileGridSize=(8, 8)).apply(img)
    return img


# --------------------------------------------------------------------------- stereo on one pair


@dataclass(frozen=True)
class MapGrid:
    """A view at matching scale: the image size, the OpenCV K of the resized image, and the K under
    which COLMAP's fusion reads the maps — it back-projects map pixel (column c, row r) as
    K_colmap⁻¹ (c, r, 1) with K_colmap the camera's COLMAP K scaled by map size / image size
    (src/colmap/mvs/fusion.cc), i.e. through OpenCV coordinate (c - 0.5, r - 0.5), not (c, r)."""

    width: int
    height: int
    image_K: F64  # OpenCV convention for the resized image array
    map_K: F64  # rays of map pixels: map_K⁻¹ (c, r, 1)


def map_grid(K: F64, width: int, height: int, scale: float) -> MapGrid:
    """The grid at `scale` of an image with OpenCV intrinsics K."""
    w = max(1, round(width * scale))
    h = max(1, round(height * scale))
    sx, sy = w / width, h / height
    colmap_K = np.asarray(K, dtype=float).copy()
    colmap_K[:2, 2] += 0.5
    map_K = np.diag([sx, sy, 1.0]) @ colmap_K
    image_K = map_K.copy()
    image_K[:2, 2] -= 0.5
    return MapGrid(w, h, image_K, map_K)


def load_scaled(path: Path, grid: MapGrid, clahe_clip: float = 0.0) -> NDArray[np.uint8]:
    img = load_grey(path, clahe_clip)
    if img.shape != (grid.height, grid.width):
        img = cv2.resize(img, (grid.width, grid.height), interpolation=cv2.INTER_AREA)
    return img


def pixel_rays(K: F64, width: int, height: int, offset_px: float = 0.0) -> F64:
    """(H, W, 3) rays K⁻¹ [c + offset, r + offset, 1] (z = 1) for every pixel (column c, row r)."""
    u, v = np.meshgrid(np.arange(width, dtype=float) + offset_px, np.arange(height, dtype=float) + offset_px)
    Ki = np.linalg.inv(K)
    return np.stack([u, v, np.ones_like(u)], axis=-1) @ Ki.T


@functools.lru_cache(maxsize=8)
def _rays32_cached(K_bytes: bytes, width: int, height: int) -> F32:
    K = np.frombuffer(K_bytes, dtype=np.float64).reshape(3, 3)
    rays = pixel_rays(K, width, height).astype(np.float32)
    rays.setflags(write=False)
    return rays


def _rays32(K: F64, width: int, height: int) -> F32:
    """`pixel_rays(K, width, height)` in float32, cached: a worker sees the same few cameras."""
    return _rays32_cached(np.ascontiguousarray(K, dtype=np.float64).tobytes(), width, height)


@dataclass(frozen=True)
class PairStats:
    num_disparities: int
    min_disparity: int
    capped: bool  # the depth range needed more disparities than allowed: the far end was cut
    seconds: float
    focal_baseline_px_m: float = 0.0  # rectified f x baseline: depth = this / disparity (0: no pair)


def pair_depth(
    ref: NDArray[np.uint8],
    nbr: NDArray[np.uint8],
    K_ref: F64,
    K_nbr: F64,
    nbr_from_ref: F64,
    depth_range_m: tuple[float, float],
    cfg: DepthConfig,
    point_depths_m: F64 | None = None,
) -> tuple[F32, PairStats]:
    """Depth (H, W) of the reference view from SGBM on the rectified pair; 0 where none. K_ref, K_nbr
    are the OpenCV intrinsics of the image arrays; the output pixel (c, r) holds the depth along
    the ray through OpenCV (c - 0.5, r - 0.5), the map convention of COLMAP's fusion (`MapGrid`).
    When the depth range needs more than `max_num_disparities`, the search window is the one that
    holds most of `point_depths_m` (the view's sparse points), else the near end.

    The pair is rectified with `stereoRectify` (zero disparity at infinity); a mostly vertical baseline
    is matched on transposed images and a neighbour on the left on mirrored ones, so SGBM always sees
    the reference as the left image with positive disparities. With no lens distortion (an undistorted
    workspace) rectification is a homography per image, so transposing, mirroring, the shift of the
    neighbour by the smallest disparity and the crop are all folded into one `warpPerspective` per
    image: SGBM gets only the rows and columns of the reference's footprint that the neighbour's can
    match, plus the search width to their left (SGBM leaves the leftmost numDisparities columns
    unmatched), from both images. Each
    reference pixel then takes the disparity at its rectified position (nearest: no blending across
    depth edges)."""
    t0 = time.perf_counter()
    h, w = ref.shape
    R = np.asarray(nbr_from_ref[:3, :3], dtype=float)
    T = np.asarray(nbr_from_ref[:3, 3], dtype=float).reshape(3, 1)
    R1, R2, P1, P2, *_ = cv2.stereoRectify(
        K_ref, None, K_nbr, None, (w, h), R, T, flags=cv2.CALIB_ZERO_DISPARITY, alpha=1.0
    )
    # Rectification turns both image planes (in-plane for a diagonal baseline, out of plane when the
    # baseline leaves the image plane); alpha = 1 keeps every pixel by zooming out. Grow the output
    # (up to max_rectified_growth per side) so the rectified focal length stays near the original.
    grow = min(float(min(K_ref[0, 0], K_nbr[0, 0]) / max(P1[0, 0], 1e-9)), cfg.max_rectified_growth)
    size = (w, h)
    if grow > 1.02:
        size = (int(math.ceil(w * grow)), int(math.ceil(h * grow)))
        R1, R2, P1, P2, *_ = cv2.stereoRectify(
            K_ref, None, K_nbr, None, (w, h), R, T, flags=cv2.CALIB_ZERO_DISPARITY, alpha=1.0,
            newImageSize=size,
        )  # fmt: skip
    vertical = abs(P2[1, 3]) > abs(P2[0, 3])
    f = float(P1[0, 0])
    if not f > 0.5 * min(K_ref[0, 0], K_nbr[0, 0]):
        # Rectification degenerated (baseline close to an optical axis): no usable pair.
        return np.zeros((h, w), np.float32), PairStats(0, 0, False, time.perf_counter() - t0)
    tx = float(P2[1, 3] if vertical else P2[0, 3]) / f  # rectified baseline, signed, m
    mirror = tx > 0
    baseline_m = abs(tx)

    # Image pixel -> SGBM pixel: rectifying homography, then transpose and / or mirror.
    sgbm_w, sgbm_h = (size[1], size[0]) if vertical else size
    S = np.eye(3)
    if vertical:
        S = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    if mirror:
        S = np.array([[-1.0, 0.0, sgbm_w - 1.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]) @ S
    H_ref = S @ P1[:3, :3] @ R1 @ np.linalg.inv(K_ref)
    H_nbr = S @ P2[:3, :3] @ R2 @ np.linalg.inv(K_nbr)

    # Disparity range: depth in the rectified frame is the reference depth times (R1 ray)_z; bound it
    # over the image corners and centre.
    rays = np.array([[0, 0, 1], [w - 1, 0, 1], [0, h - 1, 1], [w - 1, h - 1, 1], [w / 2, h / 2, 1]], float)
    rz = (rays @ np.linalg.inv(K_ref).T @ R1.T)[:, 2]
    near, far = depth_range_m
    d_hi = f * baseline_m / (near * max(float(rz.min()), 1e-3))
    d_lo = f * baseline_m / (far * float(rz.max()))
    d_lo = max(d_lo, cfg.min_disparity_px)
    if not d_hi > d_lo:  # the whole range is farther than the smallest usable disparity
        return np.zeros((h, w), np.float32), PairStats(0, 0, False, time.perf_counter() - t0)
    min_disp = int(math.floor(d_lo))
    num = max(16, int(math.ceil((d_hi - min_disp + 1) / 16.0) * 16))
    capped = num > cfg.max_num_disparities
    if capped:
        num = cfg.max_num_disparities
        min_disp = _best_window(f * baseline_m, point_depths_m, d_lo, d_hi, num)
    if min_disp >= sgbm_w:
        return np.zeros((h, w), np.float32), PairStats(num, min_disp, capped, time.perf_counter() - t0)

    # Match only where a reference pixel can find a neighbour pixel: the reference's footprint in SGBM
    # pixels (a homography keeps each image a quadrilateral), cut to the rows of the neighbour's and to
    # the columns its footprint reaches over the search [min_disp, min_disp + num).
    rc0, rc1, rr0, rr1 = _footprint(H_ref, w, h)
    nc0, nc1, nr0, nr1 = _footprint(H_nbr, *nbr.shape[::-1])
    c0 = max(rc0, nc0 + min_disp, 0)
    c1 = min(rc1, nc1 + min_disp + num, sgbm_w)
    r0 = max(rr0, nr0, 0)
    r1 = min(rr1, nr1, sgbm_h)
    if c1 <= c0 or r1 <= r0:
        return np.zeros((h, w), np.float32), PairStats(num, min_disp, capped, time.perf_counter() - t0)
    block = cfg.block_size
    padw = num + block  # SGBM leaves about numDisparities + block/2 columns on the left unmatched
    s = c0 - padw  # first SGBM column of the window, may be negative (zeros)
    win = (c1 - s, r1 - r0)
    # Window of the reference from SGBM column s; of the neighbour from s - min_disp (the shift that
    # makes the search [0, num)).
    W_ref = _translate(-s, -r0) @ H_ref
    W_nbr = _translate(-(s - min_disp), -r0) @ H_nbr
    L = cv2.warpPerspective(ref, W_ref, win, flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
    Rn = cv2.warpPerspective(nbr, W_nbr, win, flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
    ones_ref = np.full(ref.shape, 255, np.uint8)
    ones_nbr = ones_ref if nbr.shape == ref.shape else np.full(nbr.shape, 255, np.uint8)
    mL = cv2.warpPerspective(ones_ref, W_ref, win, flags=cv2.INTER_NEAREST, borderValue=0)[:, padw:] > 0
    mR = cv2.warpPerspective(ones_nbr, W_nbr, win, flags=cv2.INTER_NEAREST, borderValue=0) > 0
    sgbm = cv2.StereoSGBM.create(
        minDisparity=0,
        numDisparities=num,
        blockSize=block,
        P1=int(cfg.p1 * block * block),
        P2=int(cfg.p2 * block * block),
        disp12MaxDiff=cfg.disp12_max_diff_px,
        preFilterCap=cfg.pre_filter_cap,
        uniquenessRatio=cfg.uniqueness_ratio,
        speckleWindowSize=cfg.speckle_window_px,
        speckleRange=cfg.speckle_range_px,
        mode=_SGBM_MODES[cfg.mode],
    )
    raw = sgbm.compute(L, Rn)[:, padw:].astype(np.float32) * np.float32(1.0 / 16.0)
    ok = (raw >= 0) & mL
    # The matched neighbour pixel must be a real (not border) pixel: window column k - disparity.
    rr, kk = np.nonzero(ok)
    nc = kk + padw - np.round(raw[rr, kk]).astype(np.intp)
    ok[rr, kk] = mR[rr, nc]
    if cfg.min_match_ncc > -1.0:
        ok &= match_ncc(L[:, padw:], Rn, raw, padw, block) >= cfg.min_match_ncc
    disp = np.where(ok, raw + np.float32(min_disp), np.float32(0.0))
    disp[disp < cfg.min_disparity_px] = 0.0

    # Back to the reference map grid (rays through OpenCV (c - 0.5, r - 0.5)): nearest disparity at
    # each map pixel's position in the output window.
    back = _translate(-c0, -r0) @ H_ref @ _translate(-0.5, -0.5)
    d = cv2.warpPerspective(
        disp, back, (w, h), flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_CONSTANT,
        borderValue=0,
    )  # fmt: skip
    # Depth along the reference axis = rectified depth / (R1 ray)_z, with ray = K⁻¹ (c - 0.5, r - 0.5, 1).
    g = (R1 @ np.linalg.inv(K_ref))[2]
    cols = (np.arange(w, dtype=np.float64) - 0.5) * g[0]
    rows = (np.arange(h, dtype=np.float64) - 0.5) * g[1] + g[2]
    ray_z = (rows[:, None] + cols[None, :]).astype(np.float32)
    with np.errstate(divide="ignore", invalid="ignore"):
        depth = np.float32(f * baseline_m) / (d * ray_z)
    depth[~(d > 0) | ~np.isfinite(depth) | (depth < 0)] = 0.0
    return depth.astype(np.float32, copy=False), PairStats(
        num, min_disp, capped, time.perf_counter() - t0, f * baseline_m
    )


def match_ncc(
    left: NDArray[np.uint8], right: NDArray[np.uint8], disp: F32, offset: int, window_px: int
) -> F32:
    """(H, W) zero-mean normalised cross-correlation over window_px x window_px between `left` and
    `right` sampled at each pixel's own match (column c + offset - disp, linear): how much of the
    windows' contrast the match explains. -1 where the disparity is invalid (< 0) or a window is flat.

    A confidence measure of the match, independent of the matcher: on blank paint the two windows
    share only their sensor noise and SGBM's disparity is its smoothness term's guess (NCC near 0);
    faint real texture still correlates (the measurement SGBM made)."""
    h, w = disp.shape
    cols = np.arange(w, dtype=np.float32)[None, :] + np.float32(offset) - disp
    rows = np.broadcast_to(np.arange(h, dtype=np.float32)[:, None], (h, w))
    valid = disp >= 0
    map_x = np.where(valid, cols, np.float32(-10.0)).astype(np.float32)
    S = cv2.remap(right.astype(np.float32), map_x, np.ascontiguousarray(rows), cv2.INTER_LINEAR,
                  borderMode=cv2.BORDER_CONSTANT, borderValue=0)  # fmt: skip
    Lf = left.astype(np.float32)
    k = (window_px, window_px)
    box = functools.partial(cv2.boxFilter, ddepth=-1, ksize=k, borderType=cv2.BORDER_REFLECT)
    ml, ms = box(Lf), box(S)
    vl = box(Lf * Lf) - ml * ml
    vs = box(S * S) - ms * ms
    cov = box(Lf * S) - ml * ms
    den = vl * vs
    out = np.full((h, w), -1.0, np.float32)
    good = valid & (den > 1e-6)
    out[good] = cov[good] / np.sqrt(den[good])
    return out


def _footprint(H: F64, w: int, h: int) -> tuple[int, int, int, int]:
    """Column and row bounds [c0, c1), [r0, r1) of a w x h image's pixels (edges at -0.5 and w - 0.5)
    mapped by the homography H."""
    edges = np.array([[[-0.5, -0.5]], [[w - 0.5, -0.5]], [[-0.5, h - 0.5]], [[w - 0.5, h - 0.5]]], np.float64)
    xy = cv2.perspectiveTransform(edges, H).reshape(4, 2)
    lo = np.floor(xy.min(axis=0)).astype(int)
    hi = np.ceil(xy.max(axis=0)).astype(int) + 1
    return int(lo[0]), int(hi[0]), int(lo[1]), int(hi[1])


def _translate(dx: float, dy: float) -> F64:
    return np.array([[1.0, 0.0, dx], [0.0, 1.0, dy], [0.0, 0.0, 1.0]])


def _best_window(fb: float, point_depths_m: F64 | None, d_lo: float, d_hi: float, num: int) -> int:
    """Start of the `num`-wide disparity window inside [d_lo, d_hi] holding most sparse points
    (disparity = fb / depth); the near end without points."""
    top = max(int(math.ceil(d_hi)) + 1 - num, 0)
    if point_depths_m is None or len(point_depths_m) == 0:
        return top
    d = np.sort(fb / np.asarray(point_depths_m, dtype=float))
    starts = np.clip(np.floor(d).astype(int), int(math.floor(d_lo)), top)
    counts = np.searchsorted(d, starts + num, side="left") - np.searchsorted(d, starts, side="left")
    return int(starts[int(np.argmax(counts))])


# --------------------------------------------------------------------------- combining and filtering


def texture_std(image: NDArray[np.uint8], window_px: int) -> F32:
    """(H, W) standard deviation of the grey levels over the window_px x window_px block around each
    pixel (box filters of I and I²; borders replicated)."""
    img = np.asarray(image, dtype=np.float32)
    k = (window_px, window_px)
    mean = cv2.boxFilter(img, -1, k, borderType=cv2.BORDER_REPLICATE)
    mean_sq = cv2.boxFilter(img * img, -1, k, borderType=cv2.BORDER_REPLICATE)
    return np.sqrt(np.maximum(mean_sq - mean * mean, 0.0)).astype(np.float32, copy=False)


def combine_pairs(
    depths: Sequence[F32], rel_tol: float, min_agree: int, weights: Sequence[float] | None = None
) -> F32:
    """Per pixel: the mean of the pair depths within `rel_tol` of their median, weighted by `weights`
    (one per pair; None: equal), where at least `min_agree` pairs do; 0 elsewhere."""
    stack = [np.asarray(d, dtype=np.float32) for d in depths]
    k = len(stack)
    valid = [d > 0 for d in stack]
    n_valid = np.sum(valid, axis=0)
    # Median of the valid depths per pixel: invalid ones sort last as +inf; an elementwise
    # transposition sort (k passes of min / max) is much faster than np.sort along a short axis.
    srt = [np.where(v, d, np.float32(np.inf)) for d, v in zip(stack, valid)]
    for p in range(k):
        for i in range(p % 2, k - 1, 2):
            a, b = srt[i], srt[i + 1]
            srt[i], srt[i + 1] = np.minimum(a, b), np.maximum(a, b)
    lo_idx = np.maximum((n_valid - 1) // 2, 0)
    hi_idx = np.minimum(n_valid // 2, k - 1)
    lo = np.choose(lo_idx, srt) if k > 1 else srt[0]
    hi = np.choose(hi_idx, srt) if k > 1 else srt[0]
    med = np.where(n_valid > 0, np.float32(0.5) * (lo + hi), np.float32(0.0))
    tol = np.float32(rel_tol) * med
    total = np.zeros_like(med)
    wsum = np.zeros_like(med)
    n = np.zeros(med.shape, np.int32)
    wts = [1.0] * k if weights is None else [float(x) for x in weights]
    if len(wts) != k or not all(x > 0 and math.isfinite(x) for x in wts):
        raise ValueError("combine_pairs: one positive finite weight per pair")
    for d, v, wt in zip(stack, valid, wts):
        agree = v & (np.abs(d - med) <= tol)
        w_px = np.where(agree, np.float32(wt), np.float32(0.0))
        total += w_px * d
        wsum += w_px
        n += agree
    with np.errstate(divide="ignore", invalid="ignore"):
        mean = total / wsum
    out = np.where(n >= max(min_agree, 1), mean, np.float32(0.0))
    return out.astype(np.float32, copy=False)


def consistency_counts(
    depth_ref: F32,
    K_ref: F64,
    world_from_ref: F64,
    others: Sequence[tuple[F32, F64, F64]],
    rel_tol: float,
) -> NDArray[np.int32]:
    """For each reference pixel with depth: how many of the other views' depth maps `(depth, K,
    world_from_cam)` see its 3-D point at the same depth (relative `rel_tol`; the best of the 2x2 pixels
    around its projection, so slanted surfaces are not penalised for the sampling). K are map
    intrinsics (`MapGrid.map_K`: map pixel (c, r) is the ray K⁻¹ (c, r, 1)).

    Vectorised over the whole map in float32: a point at depth d on ray r projects into view o at
    (d·a + t) with a = K_o R r and t = K_o t_o_from_ref (a per view pair, t per neighbour), and the
    2x2 neighbour depths are gathered with nearest-pixel `cv2.remap` at integer positions."""
    h, w = depth_ref.shape
    count = np.zeros((h, w), np.int32)
    d = np.asarray(depth_ref, dtype=np.float32)
    valid = d > 0
    if not valid.any():
        return count
    rays = _rays32(K_ref, w, h)
    ref_from_world = np.linalg.inv(np.asarray(world_from_ref, dtype=float))
    for depth_o, K_o, world_from_o in others:
        ho, wo = depth_o.shape
        o_from_ref = np.linalg.inv(np.asarray(world_from_o, dtype=float)) @ np.linalg.inv(ref_from_world)
        A = np.asarray(K_o, dtype=float) @ o_from_ref[:3, :3]
        t = (np.asarray(K_o, dtype=float) @ o_from_ref[:3, 3]).astype(np.float32)
        a = cv2.transform(rays, A.astype(np.float32))  # (h, w, 3): K_o R ray
        z = d * a[..., 2] + t[2]
        front = valid & (z > 0)
        with np.errstate(divide="ignore", invalid="ignore"):
            inv_z = np.where(front, 1.0 / z, 0.0).astype(np.float32)
        u0 = np.floor((d * a[..., 0] + t[0]) * inv_z)
        v0 = np.floor((d * a[..., 1] + t[1]) * inv_z)
        inside = front & (u0 >= 0) & (v0 >= 0) & (u0 < wo - 1) & (v0 < ho - 1)
        u0[~inside] = -10.0  # samples the (zero) border: no match
        v0[~inside] = -10.0
        tol = np.float32(rel_tol) * z
        hit = np.zeros((h, w), bool)
        src = np.ascontiguousarray(depth_o, dtype=np.float32)
        for du in (0.0, 1.0):
            for dv in (0.0, 1.0):
                s = cv2.remap(src, u0 + du, v0 + dv, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT,
                              borderValue=0)  # fmt: skip
                hit |= (s > 0) & (np.abs(s - z) <= tol)
        count += hit & inside
    return count


def _drop_small_components(depth: F32, max_jump: float, min_px: int) -> F32:
    """Remove connected valid regions (4-neighbours, depth steps under `max_jump`) smaller than
    `min_px` — isolated mismatches that survive the filters."""
    if min_px <= 1:
        return depth
    d = depth.astype(np.float32)
    valid = d > 0
    # 4-neighbour pairs of valid pixels on one surface (`same_*`) or across a depth step (`step_*`); a
    # hole's edge is neither (counting it as a step eroded every region by a pixel, 7 % of the correct
    # depths on the textured control mission).
    pair_x, pair_y = valid[:, 1:] & valid[:, :-1], valid[1:, :] & valid[:-1, :]
    with np.errstate(divide="ignore", invalid="ignore"):
        same_x = pair_x & (np.abs(d[:, 1:] - d[:, :-1]) <= max_jump * np.maximum(d[:, 1:], d[:, :-1]))
        same_y = pair_y & (np.abs(d[1:, :] - d[:-1, :]) <= max_jump * np.maximum(d[1:, :], d[:-1, :]))
    # Break the mask at the steps (the pixel right of / below each one leaves the core), so a small
    # floater touching a large surface is still separated; label the core (label 0 off it).
    core = valid.copy()
    core[:, 1:] &= ~(pair_x & ~same_x)
    core[1:, :] &= ~(pair_y & ~same_y)
    n, labels, stats, _ = cv2.connectedComponentsWithStats(core.astype(np.uint8), connectivity=4)
    # A pixel that left the core joins the region of a core 4-neighbour on its own side of the step:
    # the step's pixel belongs to one of the two surfaces, not to neither.
    fill = np.zeros_like(labels)
    for dst, src, ok in (
        ((slice(None), slice(1, None)), (slice(None), slice(None, -1)), same_x),  # from the left
        ((slice(None), slice(None, -1)), (slice(None), slice(1, None)), same_x),  # from the right
        ((slice(1, None), slice(None)), (slice(None, -1), slice(None)), same_y),  # from above
        ((slice(None, -1), slice(None)), (slice(1, None), slice(None)), same_y),  # from below
    ):
        take = ok & (fill[dst] == 0) & (labels[src] > 0)
        fill[dst] = np.where(take, labels[src], fill[dst])
    labels = np.where(core, labels, fill)  # fill is 0 off the valid pixels (`same_*` needs both valid)
    keep = np.zeros(n, bool)
    keep[1:] = stats[1:, cv2.CC_STAT_AREA] >= min_px
    out = depth.copy()
    out[~keep[labels]] = 0.0
    return out


def normals_from_depth(depth: F32, K: F64, window_px: int, max_jump: float) -> F32:
    """(H, W, 3) unit normals in the camera frame, facing the camera (n · X < 0): central differences of
    the back-projected points after a masked box average of the points (an average of coplanar points
    stays on the plane, so a plane keeps its exact normal, holes and borders included); zero where the
    3x3 neighbourhood is not one surface (a relative depth step over `max_jump` to a neighbour or to its
    averaged point, or a neighbour with no averaged point; with `window_px` 1, any missing neighbour).
    K: map intrinsics (`MapGrid.map_K`). Works on x, y, z planes (float32)."""
    d = np.asarray(depth, dtype=np.float32)
    h, w = d.shape
    n = np.zeros((h, w, 3), np.float32)
    if h < 3 or w < 3:
        return n
    valid = (d > 0).astype(np.float32)
    rays = _rays32(K, w, h)
    P = [rays[..., i] * d for i in range(3)]  # the back-projected points, one plane per axis
    if window_px > 1:
        k = (window_px, window_px)
        den = cv2.boxFilter(valid, -1, k, normalize=False, borderType=cv2.BORDER_CONSTANT)
        inv = np.zeros_like(den)
        np.divide(1.0, den, out=inv, where=den > 0)
        # P is already 0 where the depth is missing, so the box sum of P is the masked sum.
        Ps = [cv2.boxFilter(p, -1, k, normalize=False, borderType=cv2.BORDER_CONSTANT) * inv for p in P]
    else:
        Ps = P
    dx = [p[1:-1, 2:] - p[1:-1, :-2] for p in Ps]
    dy = [p[2:, 1:-1] - p[:-2, 1:-1] for p in Ps]
    c = [dx[1] * dy[2] - dx[2] * dy[1], dx[2] * dy[0] - dx[0] * dy[2], dx[0] * dy[1] - dx[1] * dy[0]]
    zc = d[1:-1, 1:-1]
    ok = zc > 0
    tol = np.float32(max_jump) * zc
    for sl in ((slice(1, -1), slice(2, None)), (slice(1, -1), slice(None, -2)),
               (slice(2, None), slice(1, -1)), (slice(None, -2), slice(1, -1))):  # fmt: skip
        zn = d[sl]
        if window_px > 1:
            # A missing neighbour is fine where its averaged point exists (the differences use those):
            # requiring every neighbour eroded each hole's rim, 8 % of the correct depths on the
            # textured control mission. A present neighbour across a depth step still breaks the surface.
            zs = Ps[2][sl]
            ok &= ((zn == 0) | (np.abs(zn - zc) <= tol)) & (zs > 0) & (np.abs(zs - zc) <= tol)
        else:
            ok &= (zn > 0) & (np.abs(zn - zc) <= tol)
    norm = np.sqrt(c[0] * c[0] + c[1] * c[1] + c[2] * c[2])
    ok &= norm > 0
    # Unit length, zero where not one surface, and flipped to face the camera (n · X < 0).
    scale = np.where(ok, np.float32(1.0) / np.maximum(norm, np.float32(1e-12)), np.float32(0.0))
    facing = c[0] * P[0][1:-1, 1:-1] + c[1] * P[1][1:-1, 1:-1] + c[2] * P[2][1:-1, 1:-1]
    scale[facing > 0] *= -1.0
    for i in range(3):
        n[1:-1, 1:-1, i] = c[i] * scale
    return n


# --------------------------------------------------------------------------- the per-view tasks


@dataclass(frozen=True)
class PhotometricTask:
    """One reference view's photometric pass (picklable: plain paths and arrays)."""

    name: str
    image: Path
    K: F64
    world_from_cam: F64
    width: int
    height: int
    neighbours: tuple[tuple[str, Path, F64, F64, int, int], ...]  # (name, image, K, world_from_cam, w, h)
    depth_range_m: tuple[float, float]
    point_depths_m: F64  # depths of (a sample of) the sparse points the view sees
    out: Path
    cfg: DepthConfig
    done: Path | None = None  # the view's final (geometric) map: when it exists there is nothing to do


@dataclass(frozen=True)
class GeometricTask:
    name: str
    K: F64  # OpenCV, full-size image
    width: int
    height: int
    world_from_cam: F64
    photometric: Path
    neighbours: tuple[tuple[Path, F64, F64, int, int], ...]  # (photometric map, K, world_from_cam, w, h)
    depth_out: Path
    normal_out: Path
    cfg: DepthConfig


@dataclass(frozen=True)
class TaskStats:
    name: str
    skipped: bool  # the output existed (resumed)
    seconds: float
    valid_fraction: float  # of the map written (nan when skipped)
    pairs: int = 0
    capped_pairs: int = 0


def photometric_task(task: PhotometricTask) -> TaskStats:
    if task.out.is_file() or (task.done is not None and task.done.is_file()):
        return TaskStats(task.name, True, 0.0, float("nan"))
    t0 = time.perf_counter()
    cfg = task.cfg
    grid = map_grid(task.K, task.width, task.height, cfg.scale)
    ref = load_scaled(task.image, grid, cfg.clahe_clip)
    depths, capped = [], 0
    fbs: list[float] = []
    for _, path, K_n, world_from_n, w_n, h_n in task.neighbours:
        grid_n = map_grid(K_n, w_n, h_n, cfg.scale)
        nbr = load_scaled(path, grid_n, cfg.clahe_clip)
        nbr_from_ref = np.linalg.inv(world_from_n) @ task.world_from_cam
        d, st = pair_depth(
            ref, nbr, grid.image_K, grid_n.image_K, nbr_from_ref, task.depth_range_m, cfg, task.point_depths_m
        )
        depths.append(d)
        fbs.append(st.focal_baseline_px_m if st.focal_baseline_px_m > 0 else 1.0)  # 0: no depth at all
        capped += st.capped
    weights = None
    if cfg.pair_weighting == "baseline" and fbs:
        # Inverse variance: a disparity error σ_d gives σ_z = z² σ_d / (f b) at a pixel of depth z, the
        # same z for every pair, so each pair weighs (f b)² (relative: scaled by the largest).
        weights = [(x / max(fbs)) ** 2 for x in fbs]
    depth = combine_pairs(depths, cfg.pair_rel_tol, min(cfg.min_pair_agree, len(depths)), weights)
    if cfg.min_texture_std > 0:
        depth[texture_std(ref, cfg.block_size) < cfg.min_texture_std] = 0.0
    write_depth_map(task.out, depth)
    return TaskStats(
        task.name, False, time.perf_counter() - t0, float(np.mean(depth > 0)), len(depths), capped
    )


def geometric_task(task: GeometricTask) -> TaskStats:
    if task.depth_out.is_file() and task.normal_out.is_file():
        return TaskStats(task.name, True, 0.0, float("nan"))
    t0 = time.perf_counter()
    cfg = task.cfg
    grid = map_grid(task.K, task.width, task.height, cfg.scale)
    depth = read_depth_map(task.photometric)
    others = [
        (read_depth_map(p), map_grid(K, w, h, cfg.scale).map_K, T)
        for p, K, T, w, h in task.neighbours
        if p.is_file()
    ]
    count = consistency_counts(depth, grid.map_K, task.world_from_cam, others, cfg.geom_rel_tol)
    depth = np.where(count >= min(cfg.min_consistent, max(len(others), 1)), depth, 0.0).astype(np.float32)
    if not others:
        depth[:] = 0.0
    depth = _drop_small_components(depth, cfg.max_depth_jump, cfg.min_component_px)
    normals = normals_from_depth(depth, grid.map_K, cfg.normal_window_px, cfg.max_depth_jump)
    depth[~np.any(normals != 0, axis=-1)] = 0.0
    # Normals first: fusion lists a view by its depth map, so the depth map is the "done" marker.
    write_normal_map(task.normal_out, normals)
    write_depth_map(task.depth_out, depth)
    return TaskStats(task.name, False, time.perf_counter() - t0, float(np.mean(depth > 0)))


def init_worker() -> None:
    """Pool initialiser: one OpenCV thread per worker process (the pool is the parallelism)."""
    cv2.setNumThreads(1)
