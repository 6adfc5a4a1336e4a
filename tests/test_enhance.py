"""CLAHE enhancement: luminance stretched, colour, size and type kept, originals untouched, atomic and
resumable writes."""

from __future__ import annotations

import hashlib
from pathlib import Path

import cv2
import numpy as np
import pytest

from aerial_common.errors import InputFileError
from aerial_common.run.frames import FrameRecord
from recon.enhance import MANIFEST, EnhanceConfig, enhance_frames, enhance_image
from tests.fixtures.synthetic_scene import noise_texture


def _white_texture(
    rng: np.random.Generator, h: int = 240, w: int = 320, contrast: float = 0.06
) -> np.ndarray:
    """A white, low-contrast BGR surface with a faint colour tint (the paper's tower)."""
    tex = noise_texture(rng, h, w).astype(np.float32)
    img = 225.0 + contrast * (tex - tex.mean()) + np.array([0.0, 3.0, 8.0], np.float32)
    return np.clip(img, 0, 255).astype(np.uint8)


def test_clahe_stretches_luminance_and_keeps_colour() -> None:
    img = _white_texture(np.random.default_rng(1))
    out = enhance_image(img, EnhanceConfig(clip_limit=3.0, tile_grid=8))
    assert out.shape == img.shape and out.dtype == img.dtype
    lab_in = cv2.cvtColor(img, cv2.COLOR_BGR2LAB).astype(float)
    lab_out = cv2.cvtColor(out, cv2.COLOR_BGR2LAB).astype(float)
    # The luminance histogram spreads: more than twice the spread of the input.
    assert lab_out[..., 0].std() > 2.0 * lab_in[..., 0].std()
    hist_in = np.histogram(lab_in[..., 0], bins=64, range=(0, 256))[0]
    hist_out = np.histogram(lab_out[..., 0], bins=64, range=(0, 256))[0]
    assert np.count_nonzero(hist_out) > 2 * np.count_nonzero(hist_in)
    # Chroma (a, b) moves by at most a couple of levels: only luminance was equalised.
    assert np.abs(lab_out[..., 1:] - lab_in[..., 1:]).mean() < 2.0


def test_grey_bgra_and_16_bit_images() -> None:
    rng = np.random.default_rng(2)
    bgr = _white_texture(rng)
    grey = cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY)
    out = enhance_image(grey, EnhanceConfig())
    assert out.shape == grey.shape and out.dtype == np.uint8 and out.std() > 2 * grey.std()
    bgra = np.dstack([bgr, np.full(bgr.shape[:2], 77, np.uint8)])
    out = enhance_image(bgra, EnhanceConfig())
    assert out.shape == bgra.shape and np.all(out[..., 3] == 77)
    bgr16 = bgr.astype(np.uint16) * 257
    out = enhance_image(bgr16, EnhanceConfig(colour_space="lab"))  # 16-bit goes through YCrCb
    assert out.dtype == np.uint16 and out.shape == bgr16.shape
    y_in = cv2.cvtColor(bgr16, cv2.COLOR_BGR2YCrCb)[..., 0].astype(float)
    y_out = cv2.cvtColor(out, cv2.COLOR_BGR2YCrCb)[..., 0].astype(float)
    assert y_out.std() > 2 * y_in.std()
    with pytest.raises(ValueError, match="uint8 or uint16"):
        enhance_image(bgr.astype(np.float32), EnhanceConfig())


def _frames(root: Path, rng: np.random.Generator, n: int = 4) -> list[FrameRecord]:
    frames = []
    for i in range(n):
        rel = f"agent1/{i:06d}.png" if i % 2 == 0 else f"agent1/{i:06d}.jpg"
        (root / rel).parent.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(root / rel), _white_texture(rng))
        frames.append(
            FrameRecord(
                frame_id=f"agent1/{i:06d}",
                agent="agent1",
                t_s=float(i),
                image_path=rel,
                width=320,
                height=240,
                K=np.eye(3),
                dist=np.zeros(4),
                world_from_cam_prior=np.eye(4),
            )
        )
    return frames


def _digest(p: Path) -> str:
    return hashlib.sha256(p.read_bytes()).hexdigest()


def test_enhance_frames_writes_copies_and_resumes(tmp_path: Path) -> None:
    src, out = tmp_path / "images", tmp_path / "enhanced"
    frames = _frames(src, np.random.default_rng(3))
    before = {f.image_path: _digest(src / f.image_path) for f in frames}
    cfg = EnhanceConfig(num_threads=2)
    rep = enhance_frames(frames, src, out, cfg)
    assert sorted(rep.written) == sorted(f.image_path for f in frames) and rep.skipped == []
    assert {f.image_path: _digest(src / f.image_path) for f in frames} == before  # originals untouched
    for f in frames:
        img = cv2.imread(str(out / f.image_path), cv2.IMREAD_UNCHANGED)
        orig = cv2.imread(str(src / f.image_path), cv2.IMREAD_UNCHANGED)
        assert img.shape == orig.shape and img.dtype == orig.dtype
        grey = lambda a: cv2.cvtColor(a, cv2.COLOR_BGR2GRAY).astype(float)  # noqa: E731
        assert grey(img).std() > 1.5 * grey(orig).std()
    assert not [p for p in out.rglob("*") if p.name.endswith(".tmp")]  # no temporary files left
    stamp = {p: p.stat().st_mtime_ns for p in out.rglob("*.*") if p.name != MANIFEST}

    # Same settings: everything skipped, nothing rewritten.
    rep = enhance_frames(frames, src, out, cfg)
    assert rep.written == [] and len(rep.skipped) == len(frames)
    assert {p: p.stat().st_mtime_ns for p in stamp} == stamp

    # A lost output is redone alone.
    (out / frames[1].image_path).unlink()
    rep = enhance_frames(frames, src, out, cfg)
    assert rep.written == [frames[1].image_path] and len(rep.skipped) == len(frames) - 1

    # Other settings redo everything, with a visibly different result.
    old = cv2.imread(str(out / frames[0].image_path)).astype(float)
    rep = enhance_frames(frames, src, out, EnhanceConfig(clip_limit=6.0))
    assert len(rep.written) == len(frames)
    new = cv2.imread(str(out / frames[0].image_path)).astype(float)
    assert new.std() > old.std()


def test_missing_source_image_is_reported(tmp_path: Path) -> None:
    frames = _frames(tmp_path / "images", np.random.default_rng(4), n=2)
    (tmp_path / "images" / frames[1].image_path).unlink()
    with pytest.raises(InputFileError, match="000001"):
        enhance_frames(frames, tmp_path / "images", tmp_path / "out", EnhanceConfig())
    # The image done before the failure is kept and recorded, so a rerun resumes.
    assert (tmp_path / "out" / frames[0].image_path).is_file()
