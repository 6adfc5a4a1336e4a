"""Keyframe selection: pose thresholds, the overlap they keep, blur replacement with minimal decoding,
and white (low-texture) stretches not mistaken for blur."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from aerial_common.config import from_dict
from aerial_common.errors import ConfigError
from aerial_common.frames import RigidTransform, Rotation, look_at
from aerial_common.run.frames import FrameRecord
from recon.keyframes import KeyframeConfig, narrow_fov_rad, select_by_pose, select_keyframes, thresholds
from tests.fixtures.synthetic_scene import noise_texture

W, H, F = 320, 240, 250.0
K = np.array([[F, 0.0, (W - 1) / 2], [0.0, F, (H - 1) / 2], [0.0, 0.0, 1.0]])
PX_PER_M = 160.0


def _frame(
    i: int, world_from_cam: np.ndarray, agent: str = "agent1", t_s: float | None = None
) -> FrameRecord:
    return FrameRecord(
        frame_id=f"{agent}/{i:06d}",
        agent=agent,
        t_s=0.1 * i if t_s is None else t_s,
        image_path=f"{agent}/{i:06d}.png",
        width=W,
        height=H,
        K=K,
        dist=np.zeros(4),
        world_from_cam_prior=world_from_cam,
    )


def _line(n: int, step_m: float, agent: str = "agent1") -> list[FrameRecord]:
    """Camera sliding along +x at y = 0, looking at a wall (y = 7 m)."""
    return [
        _frame(i, look_at((i * step_m, 0.0, 2.0), (i * step_m, 7.0, 2.0)).matrix(), agent) for i in range(n)
    ]


class CropDecoder:
    """Frames are crops of one texture shifted with the camera's x; counts every decode."""

    def __init__(self, rng: np.random.Generator, contrast: dict[str, float] | None = None) -> None:
        self.texture = cv2.cvtColor(noise_texture(rng, H + 8, 4096), cv2.COLOR_RGB2GRAY)
        self.blurred: set[str] = set()
        self.contrast = contrast or {}
        self.calls: list[str] = []

    def __call__(self, frame: FrameRecord) -> np.ndarray:
        self.calls.append(frame.frame_id)
        x0 = round(frame.centre_prior_m[0] * PX_PER_M)
        img = self.texture[4 : 4 + H, x0 : x0 + W].astype(np.float32)
        c = self.contrast.get(frame.frame_id, 1.0)
        img = 235.0 + c * (img - img.mean())
        if frame.frame_id in self.blurred:
            img = cv2.GaussianBlur(img, (0, 0), 2.5)
        return np.clip(img, 0, 255).astype(np.uint8)


def test_baseline_threshold_spacing() -> None:
    frames = _line(40, 0.07)
    cfg = KeyframeConfig(baseline_m=0.5, max_angle_deg=45.0)
    idx = select_by_pose(frames, cfg)
    centres = np.array([f.centre_prior_m for f in frames])
    assert idx == [0, 8, 16, 24, 32]  # 0.07 m steps: a keyframe every 8th frame (0.56 m > 0.5 m)
    gaps = np.linalg.norm(np.diff(centres[idx], axis=0), axis=1)
    assert np.all(gaps > 0.5) and np.all(gaps <= 0.5 + 0.07 + 1e-9)
    # No frame is farther than the baseline from the keyframe before it (nothing was skipped late).
    for i in range(len(frames)):
        last = max(k for k in idx if k <= i)
        assert np.linalg.norm(centres[i] - centres[last]) <= 0.5 + 1e-9 or i == last


def test_angle_threshold_spacing() -> None:
    eye = np.array([0.0, 0.0, 2.0])
    base = look_at(eye, (0.0, 7.0, 2.0))
    frames = []
    for i in range(30):
        yaw = RigidTransform(Rotation.from_euler("z", math.radians(1.5 * i)), np.zeros(3))
        m = (yaw @ RigidTransform(base.rotation, np.zeros(3))).matrix()
        m[:3, 3] = eye
        frames.append(_frame(i, m))
    idx = select_by_pose(frames, KeyframeConfig(baseline_m=0.5, max_angle_deg=10.0))
    assert idx == [0, 7, 14, 21, 28]  # 7 x 1.5 deg = 10.5 deg > 10 deg


def test_derived_thresholds_keep_the_overlap() -> None:
    """Climbing along the narrow image axis at the working distance, consecutive keyframes overlap by
    the configured fraction (less at most one frame step); the angle threshold is that fraction of
    the narrow field of view."""
    cfg = KeyframeConfig(overlap=0.8, working_distance_m=7.0)
    f0 = _frame(0, look_at((0.0, 0.0, 2.0), (0.0, 7.0, 2.0)).matrix())
    baseline, angle = thresholds(f0, cfg)
    vfov = narrow_fov_rad(f0)
    assert vfov == pytest.approx(2 * math.atan(H / (2 * F)))
    # Climb vertically (the image's narrow axis) in 2 cm steps in front of a wall 7 m away.
    step = 0.02
    frames = [
        _frame(i, look_at((0.0, 0.0, 2.0 + i * step), (0.0, 7.0, 2.0 + i * step)).matrix())
        for i in range(300)
    ]
    idx = select_by_pose(frames, cfg)
    footprint = 2 * 7.0 * math.tan(vfov / 2)  # wall height seen by one image
    z = np.array([frames[i].centre_prior_m[2] for i in idx])
    overlap = 1.0 - np.diff(z) / footprint
    assert len(idx) >= 4
    assert np.all(overlap >= 0.8 - step / footprint - 1e-9) and np.all(overlap < 0.8)
    assert angle == pytest.approx(0.2 * vfov)
    assert baseline == pytest.approx(0.2 * footprint)


def test_blurred_candidate_replaced_by_sharpest_neighbour_decoding_little() -> None:
    frames = _line(40, 0.07)
    decoder = CropDecoder(np.random.default_rng(5))
    cfg = KeyframeConfig(baseline_m=0.5, max_angle_deg=45.0, replace_window=2)
    plain = select_keyframes(frames, decoder, cfg)
    assert plain.replaced == {} and plain.n_decoded == len(plain.candidates) == 5
    victim = plain.candidates[2]
    decoder = CropDecoder(np.random.default_rng(5))
    decoder.blurred.add(victim)
    sel = select_keyframes(frames, decoder, cfg)
    assert sel.candidates == plain.candidates
    assert victim in sel.replaced
    new = sel.replaced[victim]
    vi, ni = int(victim[-6:]), int(new[-6:])
    assert 1 <= abs(ni - vi) <= 2
    neighbours = [f"agent1/{k:06d}" for k in range(vi - 2, vi + 3) if k != vi]
    assert sel.sharpness[new] == max(sel.sharpness[n] for n in neighbours)
    assert sel.sharpness[victim] < 0.5 * sel.sharpness[new]
    by_id = {f.frame_id: f for f in sel.frames}
    assert by_id[victim].status == "rejected_blur" and by_id[new].status == "keyframe"
    assert [f.frame_id for f in sel.keyframes] == [new if c == victim else c for c in sel.candidates]
    # Only the candidates and the victim's four neighbours were decoded, each once.
    assert sorted(decoder.calls) == sorted(set(decoder.calls))
    assert sel.n_decoded == len(decoder.calls) == len(sel.candidates) + 4 < len(frames)


def test_white_low_texture_frames_are_not_blurred() -> None:
    frames = _line(60, 0.07)
    # All frames white (3 % contrast): relative to the local median nothing is suspect.
    white = {f.frame_id: 0.03 for f in frames}
    decoder = CropDecoder(np.random.default_rng(6), white)
    sel = select_keyframes(frames, decoder, KeyframeConfig(baseline_m=0.5, max_angle_deg=45.0))
    assert sel.replaced == {} and sel.kept_suspect == [] and sel.n_decoded == len(sel.candidates)
    # Textured first half, white second half (the tower losing texture higher up): white candidates
    # next to textured ones look suspect, but no neighbour is sharper, so they stay keyframes.
    half = {f.frame_id: 0.03 for f in frames[30:]}
    decoder = CropDecoder(np.random.default_rng(6), half)
    sel = select_keyframes(frames, decoder, KeyframeConfig(baseline_m=0.5, max_angle_deg=45.0))
    assert sel.replaced == {}
    assert sel.kept_suspect and all(int(k[-6:]) >= 30 for k in sel.kept_suspect)
    assert [f.frame_id for f in sel.keyframes] == sel.candidates
    assert not any(f.status == "rejected_blur" for f in sel.frames)


def test_agents_are_selected_independently() -> None:
    a = _line(24, 0.07, "agent1")
    b = [f.replace(t_s=f.t_s + 0.05) for f in _line(24, 0.07, "agent2")]
    interleaved = [f for pair in zip(a, b) for f in pair]
    decoder = CropDecoder(np.random.default_rng(7))
    cfg = KeyframeConfig(baseline_m=0.5, max_angle_deg=45.0)
    sel = select_keyframes(interleaved, decoder, cfg)
    single = [a[i].frame_id for i in select_by_pose(a, cfg)]
    assert [c for c in sel.candidates if c.startswith("agent1")] == single
    assert [c[7:] for c in sel.candidates if c.startswith("agent2")] == [c[7:] for c in single]
    assert [f.frame_id for f in sel.frames] == [f.frame_id for f in interleaved]


def test_config_ranges_are_enforced() -> None:
    assert from_dict({"overlap": 0.7}, KeyframeConfig).overlap == 0.7
    with pytest.raises(ConfigError, match="overlap"):
        from_dict({"overlap": 1.5}, KeyframeConfig)
    with pytest.raises(ConfigError, match="unknown key"):
        from_dict({"baseline": 1.0}, KeyframeConfig)
