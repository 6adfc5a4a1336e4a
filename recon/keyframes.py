"""Keyframe selection: by pose first, then by sharpness, decoding as few images as possible.

1. Pose (no decoding): per agent in time order, a frame becomes a keyframe candidate when its camera
   centre is more than `baseline_m` from the last candidate's, or its optical axis has turned by more
   than `max_angle_deg`. The defaults follow from the overlap SfM needs: at working distance d a view
   spans 2·d·tan(fov/2) of surface, so keeping an overlap o allows a baseline (1 − o)·2·d·tan(fov/2)
   and a rotation (1 − o)·fov; fov is the narrower (vertical, for landscape images) field of view,
   because the camera may move along either image axis (a helix climbs as it turns).
2. Sharpness (decoding candidates only): variance of the Laplacian of the grey image downscaled to
   `sharpness_width_px`, compared with the median over the neighbouring candidates of the same agent
   (so a stretch of white, low-texture tower does not read as blurred). A candidate below
   `blur_ratio` x that median is suspect: its neighbours within `replace_window` frames are decoded
   and the sharpest replaces it when it is at least `min_gain` times sharper (the blurred original is
   then "rejected_blur"). Motion blur is transient, low texture is not: when no neighbour is markedly
   sharper, the candidate is kept.

Positions are metres in the site frame, angles degrees, poses 4x4 `world_from_cam` (OpenCV camera).
"""

from __future__ import annotations

import math
from collections import defaultdict
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import cv2
import numpy as np
from numpy.typing import NDArray

from aerial_common.config import spec
from aerial_common.run.frames import FrameRecord

Decode = Callable[[FrameRecord], np.ndarray]

# COLMAP's focal-length guess for an uncalibrated camera: 1.2 x the longer image side.
UNCALIBRATED_FOCAL_FACTOR = 1.2


@dataclass(frozen=True)
class KeyframeConfig:
    overlap: float = spec(0.8, lo=0.3, hi=0.98, doc="image overlap kept between consecutive keyframes")
    working_distance_m: float = spec(7.0, lo=0.5, hi=500.0, doc="camera-to-surface distance (paper: 7 m)")
    baseline_m: float | None = spec(None, lo=0.01, hi=1000.0, doc="None: (1 - overlap)·2·d·tan(fov/2)")
    max_angle_deg: float | None = spec(None, lo=0.1, hi=180.0, doc="None: (1 - overlap)·fov")
    sharpness_width_px: int = spec(320, lo=32, hi=8192, doc="width the grey image is downscaled to")
    blur_ratio: float = spec(0.5, lo=0.01, hi=1.0, doc="suspect when sharpness < ratio x local median")
    median_window: int = spec(4, lo=1, hi=1000, doc="candidates each side in the local median")
    replace_window: int = spec(2, lo=1, hi=100, doc="frames each side searched for a sharper replacement")
    min_gain: float = spec(1.5, lo=1.0, hi=100.0, doc="a replacement must be this many times sharper")


@dataclass(frozen=True)
class KeyframeSelection:
    frames: list[FrameRecord]  # every input frame, input order, status keyframe/not_keyframe/rejected_blur
    keyframes: list[FrameRecord]  # the keyframes, per agent in time order
    candidates: list[str]  # frame ids chosen by pose
    replaced: dict[str, str]  # blurred candidate id -> replacement id
    kept_suspect: list[str]  # suspect candidates kept (no sharper neighbour: low texture or long blur)
    sharpness: dict[str, float] = field(repr=False)  # every decoded frame
    n_decoded: int = 0

    def summary(self) -> dict[str, int]:
        return {
            "frames": len(self.frames),
            "candidates": len(self.candidates),
            "keyframes": len(self.keyframes),
            "replaced": len(self.replaced),
            "kept_suspect": len(self.kept_suspect),
            "decoded": self.n_decoded,
        }


def narrow_fov_rad(frame: FrameRecord) -> float:
    """The narrower of the horizontal and vertical fields of view (radians)."""
    if frame.K is None:
        fx = fy = UNCALIBRATED_FOCAL_FACTOR * max(frame.width, frame.height)
    else:
        fx, fy = float(frame.K[0, 0]), float(frame.K[1, 1])
    return min(2.0 * math.atan(frame.width / (2.0 * fx)), 2.0 * math.atan(frame.height / (2.0 * fy)))


def thresholds(frame: FrameRecord, cfg: KeyframeConfig) -> tuple[float, float]:
    """(baseline m, angle rad) for a new keyframe after `frame`: configured, or derived from the overlap."""
    fov = narrow_fov_rad(frame)
    baseline = cfg.baseline_m
    if baseline is None:
        baseline = (1.0 - cfg.overlap) * 2.0 * cfg.working_distance_m * math.tan(fov / 2.0)
    angle = math.radians(cfg.max_angle_deg) if cfg.max_angle_deg is not None else (1.0 - cfg.overlap) * fov
    return baseline, angle


def _axis_angle_rad(a: NDArray[np.float64], b: NDArray[np.float64]) -> float:
    return math.acos(float(np.clip(np.dot(a[:3, 2], b[:3, 2]), -1.0, 1.0)))


def select_by_pose(frames: Sequence[FrameRecord], cfg: KeyframeConfig) -> list[int]:
    """Indices (into `frames`, one agent, time order) of the pose-based keyframe candidates."""
    if not frames:
        return []
    chosen = [0]
    last = frames[0]
    baseline, angle = thresholds(last, cfg)
    for i in range(1, len(frames)):
        f = frames[i]
        moved = float(np.linalg.norm(f.centre_prior_m - last.centre_prior_m))
        if moved > baseline or _axis_angle_rad(last.world_from_cam_prior, f.world_from_cam_prior) > angle:
            chosen.append(i)
            last = f
            baseline, angle = thresholds(last, cfg)
    return chosen


def sharpness(image: np.ndarray, width_px: int = 320) -> float:
    """Variance of the Laplacian of the grey image downscaled (area filter) to `width_px` wide; the
    intensity is scaled to 0..255 whatever the input type."""
    img = np.asarray(image)
    if img.dtype == np.uint8:
        grey = img.astype(np.float32)
    elif img.dtype == np.uint16:
        grey = img.astype(np.float32) * np.float32(255.0 / 65535.0)
    else:
        grey = img.astype(np.float32)
        if float(np.max(grey, initial=0.0)) <= 1.0:
            grey *= 255.0  # float images on a 0..1 scale
    if grey.ndim == 3:
        grey = cv2.cvtColor(grey, cv2.COLOR_BGRA2GRAY if grey.shape[2] == 4 else cv2.COLOR_BGR2GRAY)
    h, w = grey.shape
    if w > width_px:
        grey = cv2.resize(grey, (width_px, max(1, round(h * width_px / w))), interpolation=cv2.INTER_AREA)
    return float(cv2.Laplacian(grey, cv2.CV_32F).var())


def select_keyframes(frames: Sequence[FrameRecord], decode: Decode, cfg: KeyframeConfig) -> KeyframeSelection:
    """Keyframes of all agents. `decode(frame)` returns the image (grey or BGR array); it is called
    for the pose candidates and for the neighbours of suspect ones only, each frame at most once."""
    sharp: dict[str, float] = {}

    def score(f: FrameRecord) -> float:
        if f.frame_id not in sharp:
            sharp[f.frame_id] = sharpness(decode(f), cfg.sharpness_width_px)
        return sharp[f.frame_id]

    by_agent: dict[str, list[FrameRecord]] = defaultdict(list)
    for f in frames:
        by_agent[f.agent].append(f)
    status: dict[str, str] = {f.frame_id: "not_keyframe" for f in frames}
    candidates: list[str] = []
    replaced: dict[str, str] = {}
    kept_suspect: list[str] = []
    keyframes: list[FrameRecord] = []
    for agent in sorted(by_agent):
        seq = sorted(by_agent[agent], key=lambda f: f.t_s)
        idx = select_by_pose(seq, cfg)
        candidates.extend(seq[i].frame_id for i in idx)
        s = np.array([score(seq[i]) for i in idx])
        for j, i in enumerate(idx):
            lo, hi = max(0, j - cfg.median_window), min(len(idx), j + cfg.median_window + 1)
            ref = float(np.median(s[lo:hi]))
            chosen = i
            if s[j] < cfg.blur_ratio * ref:
                # Stay strictly between the neighbouring candidates so no two keyframes coincide.
                first = max(i - cfg.replace_window, idx[j - 1] + 1 if j > 0 else 0)
                last = min(i + cfg.replace_window, idx[j + 1] - 1 if j + 1 < len(idx) else len(seq) - 1)
                neighbours = [k for k in range(first, last + 1) if k != i]
                best = max(neighbours, key=lambda k: score(seq[k]), default=None)
                if best is not None and score(seq[best]) >= cfg.min_gain * s[j]:
                    chosen = best
                    replaced[seq[i].frame_id] = seq[best].frame_id
                    status[seq[i].frame_id] = "rejected_blur"
                else:
                    kept_suspect.append(seq[i].frame_id)
            status[seq[chosen].frame_id] = "keyframe"
            keyframes.append(seq[chosen])
    out = [f.replace(status=status[f.frame_id]) for f in frames]
    by_id = {f.frame_id: f for f in out}
    return KeyframeSelection(
        frames=out,
        keyframes=[by_id[f.frame_id] for f in keyframes],
        candidates=candidates,
        replaced=replaced,
        kept_suspect=kept_suspect,
        sharpness=dict(sharp),
        n_decoded=len(sharp),
    )
