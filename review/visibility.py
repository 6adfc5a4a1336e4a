"""Which frames see a defect, which of them shows it best, and an image crop around it.

A frame sees a site-frame point (metres) when the point is in front of the camera, projects inside the image
(cv2.projectPoints with the frame's K and distortion, OpenCV pixels: the centre of the top-left pixel at
(0, 0)), the angle between the viewing ray and the surface normal is at most `max_angle_deg`, and no surface
lies between the camera and the point (Surface.visible_from: the reconstructed mesh where there is one, else
the approximate structure model). Each frame's best known pose is used (Surface.poses_of: refined when SfM
registered it, else the drift-corrected UWB pose where registered neighbours allow, else the UWB prior).
Every frame counts, keyframes and the others; the cheap tests are vectorised over all frames, the exact
projection and the ray cast only run for the frames that pass them.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from aerial_common.errors import InputFileError
from aerial_common.run.frames import FrameRecord
from aerial_common.run.layout import RunLayout
from review.records import Observation
from review.surface import Surface

F64 = NDArray[np.float64]
MIN_DEPTH_M = 0.05
# A pinhole pre-test with this margin (fraction of the image size) keeps points that distortion pulls into
# the image, and drops those far outside the field of view, where the polynomial model folds back.
_PREFILTER_MARGIN = 0.25

# best_view weights: a registered pose matters most (its pixel is right), then head-on, close, centred.
W_REGISTERED = 1.0
W_HEAD_ON = 1.0
W_CLOSE = 0.75
W_CENTRED = 0.5


def observations(
    rec_position_m: ArrayLike,
    normal: ArrayLike,
    frames: Sequence[FrameRecord],
    surface: Surface,
    *,
    max_angle_deg: float = 75.0,
) -> list[Observation]:
    """Every frame that sees the point (in view, facing it, not occluded), in capture-time order.

    A zero `normal` skips the angle test (the facing direction is unknown); frames without a calibration
    (K is None) cannot be projected into and are left out."""
    x = np.asarray(rec_position_m, dtype=float).reshape(3)
    n = np.asarray(normal, dtype=float).reshape(3)
    n_len = float(np.linalg.norm(n))
    usable = [f for f in frames if f.K is not None]
    if not usable:
        return []
    poses, _ = surface.poses_of(usable)
    rot = poses[:, :3, :3]
    centres = poses[:, :3, 3]
    ray = x - centres
    dist = np.linalg.norm(ray, axis=1)
    p_cam = np.einsum("nji,nj->ni", rot, ray)  # cam_from_world rotation = world_from_cam rotation transposed
    z = p_cam[:, 2]
    ok = z > MIN_DEPTH_M
    cos_max = math.cos(math.radians(max_angle_deg))
    if n_len > 1e-12:
        cos_view = -(ray @ (n / n_len)) / np.maximum(dist, 1e-12)
        ok &= cos_view >= cos_max
    else:
        cos_view = np.ones(len(usable))
    k = np.stack([f.K for f in usable])
    w = np.array([f.width for f in usable], dtype=float)
    h = np.array([f.height for f in usable], dtype=float)
    zs = np.where(ok, z, 1.0)
    u0 = k[:, 0, 0] * p_cam[:, 0] / zs + k[:, 0, 2]
    v0 = k[:, 1, 1] * p_cam[:, 1] / zs + k[:, 1, 2]
    ok &= (u0 > -_PREFILTER_MARGIN * w) & (u0 < (1 + _PREFILTER_MARGIN) * w)
    ok &= (v0 > -_PREFILTER_MARGIN * h) & (v0 < (1 + _PREFILTER_MARGIN) * h)
    uv = np.full((len(usable), 2), np.nan)
    # The point is already in each camera's frame: one cv2.projectPoints call per calibration (usually one
    # or two cameras in a mission) projects it into every candidate frame at once.
    groups: dict[tuple[bytes, bytes], list[int]] = {}
    for i in np.flatnonzero(ok):
        groups.setdefault((usable[i].K.tobytes(), usable[i].dist.tobytes()), []).append(int(i))
    zero = np.zeros(3)
    for members in groups.values():
        f = usable[members[0]]
        pts = p_cam[members].reshape(-1, 1, 3)
        px, _ = cv2.projectPoints(pts, zero, zero, f.K, np.asarray(f.dist, dtype=float))
        uv[members] = px.reshape(-1, 2)
    inside = (uv[:, 0] >= -0.5) & (uv[:, 0] <= w - 0.5) & (uv[:, 1] >= -0.5) & (uv[:, 1] <= h - 0.5)
    idx = np.flatnonzero(ok & inside)
    if idx.size == 0:
        return []
    idx = idx[surface.visible_from(x, centres[idx])]
    angle = np.degrees(np.arccos(np.clip(cos_view, -1.0, 1.0)))
    out = [
        Observation(
            frame_id=usable[i].frame_id,
            u_px=float(uv[i, 0]),
            v_px=float(uv[i, 1]),
            distance_m=float(dist[i]),
            angle_deg=float(angle[i]),
            registered=usable[i].status == "registered",
        )
        for i in idx
    ]
    order = np.argsort([usable[i].t_s for i in idx], kind="stable")
    return [out[j] for j in order]


def view_scores(
    obs: Sequence[Observation], frames: Mapping[str, FrameRecord] | Sequence[FrameRecord] | None = None
) -> F64:
    """The best_view score of each observation (higher is better); `frames` (by id) adds the centring term."""
    if not obs:
        return np.zeros(0)
    by_id = _by_id(frames)
    d = np.array([o.distance_m for o in obs])
    score = W_REGISTERED * np.array([o.registered for o in obs], dtype=float)
    score += W_HEAD_ON * np.cos(np.radians([o.angle_deg for o in obs]))
    score += W_CLOSE * d.min() / np.maximum(d, 1e-9)
    for j, o in enumerate(obs):
        f = by_id.get(o.frame_id)
        if f is not None:
            cx, cy = (f.width - 1) / 2.0, (f.height - 1) / 2.0
            r = math.hypot(o.u_px - cx, o.v_px - cy) / math.hypot(cx + 0.5, cy + 0.5)
            score[j] += W_CENTRED * (1.0 - min(r, 1.0))
    return score


def best_view(
    obs: Sequence[Observation], frames: Mapping[str, FrameRecord] | Sequence[FrameRecord] | None = None
) -> Observation | None:
    """The observation that shows the defect best: registered, head-on, close and (given `frames`, by id or
    as a list, for their image sizes) near the image centre. None when nothing sees it."""
    if not obs:
        return None
    return obs[int(np.argmax(view_scores(obs, frames)))]


def _by_id(frames: Mapping[str, FrameRecord] | Sequence[FrameRecord] | None) -> Mapping[str, FrameRecord]:
    if frames is None:
        return {}
    if isinstance(frames, Mapping):
        return frames
    return {f.frame_id: f for f in frames}


def crop(layout: RunLayout, frame: FrameRecord, u_px: float, v_px: float, size_px: int = 160) -> np.ndarray:
    """An RGB uint8 (size_px, size_px, 3) crop of the frame's full-resolution image centred on pixel (u, v):
    the pixel lands at (size_px // 2, size_px // 2); what falls outside the image is mid-grey."""
    if size_px <= 0:
        raise ValueError(f"size_px must be positive, got {size_px}")
    path = layout.image(frame)
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise InputFileError(f"{path}: missing or not a readable image (frame {frame.frame_id})")
    h, w = bgr.shape[:2]
    half = size_px // 2
    x0 = int(round(u_px)) - half
    y0 = int(round(v_px)) - half
    out = np.full((size_px, size_px, 3), 128, np.uint8)
    sx0, sy0 = max(x0, 0), max(y0, 0)
    sx1, sy1 = min(x0 + size_px, w), min(y0 + size_px, h)
    if sx1 > sx0 and sy1 > sy0:
        out[sy0 - y0 : sy1 - y0, sx0 - x0 : sx1 - x0] = cv2.cvtColor(bgr[sy0:sy1, sx0:sx1], cv2.COLOR_BGR2RGB)
    return out
