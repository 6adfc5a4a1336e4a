"""The working resolution: the size rule, decoding at the working size (geometry exact, memory bounded), SfM
on working-size copies with the model written at the original size (cameras, keypoints, reprojection), the
dense workspace at its own working size, and COLMAP's log kept off the terminal."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest

from aerial_common.errors import InputFileError
from aerial_common.run.frames import image_name
from recon import colmap
from recon.dense import prepare_workspace
from recon.enhance import EnhanceConfig, enhance_frames
from recon.sfm import SfmConfig, run_sfm
from recon.worksize import _reduction, image_size, read_image, working_size
from tests.fixtures.synthetic_scene import pinhole_K, render_dataset

GLOG = re.compile(r"^[IWEF]\d{4,8} \d\d:\d\d:\d\d", re.MULTILINE)
W, H = 640, 480  # the "camera"
WORK = 320  # SfM's working size in these tests
FAST = SfmConfig(sift_max_num_features=1000, num_threads=2, seed=0, max_image_size_px=WORK)


def test_working_size_rule() -> None:
    assert working_size(640, 480, 0) == (640, 480)
    assert working_size(640, 480, 640) == (640, 480)
    assert working_size(640, 480, 320) == (320, 240)
    assert working_size(480, 640, 320) == (240, 320)
    assert working_size(5472, 3648, 2000) == (2000, 1333)  # 1333.33
    assert working_size(2832, 2128, 1600) == (1600, 1202)  # 1202.26
    assert working_size(101, 51, 50) == (50, 25)  # 25.25
    assert working_size(100, 3, 50) == (50, 2)  # 1.5 rounds half away from zero, as COLMAP


def _dot_jpeg(path: Path, w: int, h: int, centre: tuple[float, float]) -> None:
    """A grey JPEG with a smooth bright blob centred at `centre` (OpenCV pixel-centre coordinates)."""
    x, y = np.meshgrid(np.arange(w), np.arange(h))
    img = 40 + 200 * np.exp(-((x - centre[0]) ** 2 + (y - centre[1]) ** 2) / (2 * 24.0**2))
    cv2.imwrite(str(path), img.astype(np.uint8), [cv2.IMWRITE_JPEG_QUALITY, 98])


def _centroid(img: np.ndarray) -> np.ndarray:
    g = img.astype(float) if img.ndim == 2 else img.astype(float).mean(axis=2)
    g = np.clip(g - 60.0, 0, None)
    y, x = np.indices(g.shape)
    return np.array([(g * x).sum(), (g * y).sum()]) / g.sum()


@pytest.mark.parametrize("size", [(400, 300), (200, 150), (150, 113), (100, 75)])
def test_read_image_keeps_the_geometry(tmp_path: Path, size: tuple[int, int]) -> None:
    """Reduced JPEG decoding + area averaging: the blob lands where the scale puts it (pixel edges map
    onto pixel edges), as with a full decode and cv2.resize."""
    path = tmp_path / "dot.jpg"
    centre = (517.3, 211.8)
    _dot_jpeg(path, 800, 600, centre)
    img = read_image(path, size)
    assert (img.shape[1], img.shape[0]) == size
    s = np.array([size[0] / 800, size[1] / 600])
    want = (np.array(centre) + 0.5) * s - 0.5
    assert np.abs(_centroid(img) - want).max() < 0.05 * 800 / size[0] + 0.02
    full = cv2.resize(cv2.imread(str(path), cv2.IMREAD_UNCHANGED), size, interpolation=cv2.INTER_AREA)
    assert np.abs(img.astype(float).mean(axis=2) - full.astype(float)).mean() < 1.5
    assert read_image(path, (800, 600)).shape == (600, 800)  # the file's own size: no resampling
    assert read_image(path, size, grey=True).ndim == 2


def test_reduction_needs_exact_block_multiples() -> None:
    assert _reduction(5472, 3648, (2000, 1333)) == 2
    assert _reduction(5472, 3648, (684, 456)) == 8
    assert _reduction(5470, 3648, (684, 456)) == 2  # 5470 / 4 is not whole: coarser grids would shift pixels
    assert _reduction(5471, 3648, (684, 456)) == 1
    assert _reduction(800, 600, (700, 500)) == 1


# VmHWM (peak RSS of this process image, kB): ru_maxrss would carry the forking pytest process's peak.
_PEAK_RSS = """
import re, sys
import cv2
from recon.worksize import read_image
if sys.argv[2] == "full":
    img = cv2.imread(sys.argv[1], cv2.IMREAD_UNCHANGED)
else:
    img = read_image(sys.argv[1], (750, 500))
print(re.search(r"VmHWM:\\s+(\\d+) kB", open("/proc/self/status").read()).group(1))
"""


def test_decoding_at_the_working_size_never_holds_the_full_image(tmp_path: Path) -> None:
    """A 24 MP JPEG read at 750 px: the process peaks tens of MB below a full decode (72 MB of pixels)."""
    rng = np.random.default_rng(0)
    small = rng.integers(0, 255, (500, 750, 3), dtype=np.uint8)
    big = cv2.resize(small, (6000, 4000), interpolation=cv2.INTER_LINEAR)
    path = tmp_path / "big.jpg"
    cv2.imwrite(str(path), big, [cv2.IMWRITE_JPEG_QUALITY, 80])
    del big
    root = Path(__file__).resolve().parents[1]
    rss = {}
    for mode in ("full", "working"):
        out = subprocess.run(
            [sys.executable, "-c", _PEAK_RSS, str(path), mode],
            capture_output=True, text=True, check=True, cwd=root, env={"PYTHONPATH": str(root)},
        )  # fmt: skip
        rss[mode] = int(out.stdout.split()[-1]) / 1024.0  # MiB
    assert rss["full"] - rss["working"] > 50.0, rss


# --------------------------------------------------------------------------- SfM at the working size


@pytest.fixture(scope="module")
def large_scene(tmp_path_factory: pytest.TempPathFactory):
    """14 frames of 640x480 (twice the working size: rendered at 320x240 and upsampled, which keeps their
    geometry that of 640x480 pinhole cameras), working-size copies written as the enhance stage writes
    them, and the SfM run on those."""
    root = tmp_path_factory.mktemp("worksize")
    rng = np.random.default_rng(5)
    small = render_dataset(root / "images", rng, n=14, width=W // 2, height=H // 2, turns=0.5, supersample=1)
    for f in small.frames:
        path = small.image_dir / image_name(f)
        cv2.imwrite(str(path), cv2.resize(cv2.imread(str(path)), (W, H), interpolation=cv2.INTER_CUBIC))
    K = pinhole_K(W, H)
    ds = replace(small, frames=[f.replace(width=W, height=H, K=K) for f in small.frames], K=K)
    rep = enhance_frames(ds.frames, ds.image_dir, root / "work", EnhanceConfig(), WORK, clahe=False)
    assert len(rep.written) == 14
    cfg = replace(FAST, write_text_model=True)
    res = run_sfm(ds.frames, root / "work", root / "sfm", cfg, None)
    return root, ds, res


def _text_model(model_dir: Path) -> tuple[dict, dict, dict]:
    """cameras, images (name -> (qvec, tvec, camera id, points2D (N, 3): x, y, point id)), points (id -> xyz)
    from COLMAP's text model, as a COLMAP user reads it."""
    cams = {}
    for line in (model_dir / "cameras.txt").read_text().splitlines():
        if line and not line.startswith("#"):
            p = line.split()
            cams[int(p[0])] = (p[1], int(p[2]), int(p[3]), np.array(p[4:], dtype=float))
    images = {}
    lines = [ln for ln in (model_dir / "images.txt").read_text().splitlines() if not ln.startswith("#")]
    for head, pts in zip(lines[::2], lines[1::2]):
        p = head.split()
        obs = np.array(pts.split(), dtype=float).reshape(-1, 3) if pts.strip() else np.zeros((0, 3))
        images[p[9]] = (np.array(p[1:5], dtype=float), np.array(p[5:8], dtype=float), int(p[8]), obs)
    points = {}
    for line in (model_dir / "points3D.txt").read_text().splitlines():
        if line and not line.startswith("#"):
            p = line.split()
            points[int(p[0])] = np.array(p[1:4], dtype=float)
    return cams, images, points


def _rotation(qvec: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    w, x, y, z = qvec
    return Rotation.from_quat([x, y, z, w]).as_matrix()


def test_model_is_written_at_the_original_size(large_scene) -> None:
    """Cameras at 640x480 with the frames' own intrinsics; keypoints in original pixels (they reach past
    the working size); every observation reprojects onto its keypoint in original pixels at twice the
    working-size error, as the scale says."""
    _, ds, res = large_scene
    assert res.num_registered >= 12
    assert res.stats["cameras"][0]["width"] == WORK  # SfM itself ran at the working size
    cams, images, points = _text_model(res.model_dir)
    want = colmap.camera_from_opencv(ds.K, np.zeros(4), W, H)
    for model, width, height, params in cams.values():
        assert (model, width, height) == (want.model, W, H)
        np.testing.assert_allclose(params, want.params, rtol=1e-9)
    errors, xs = [], []
    for qvec, tvec, _, obs in images.values():
        seen = obs[obs[:, 2] >= 0]
        xyz = np.array([points[int(i)] for i in seen[:, 2]])
        cam = xyz @ _rotation(qvec).T + tvec
        uv = cam[:, :2] / cam[:, 2:] @ np.diag(want.params[:2]) + np.array(want.params[2:4])
        errors.append(np.linalg.norm(uv - seen[:, :2], axis=1))
        xs.append(obs[:, 0])
    err = np.concatenate(errors)
    assert np.concatenate(xs).max() > 1.5 * WORK and np.concatenate(xs).min() >= 0.0
    working = res.stats["mean_reprojection_error_px"]
    assert 0.05 < working < 1.0
    assert np.mean(err) == pytest.approx(2.0 * working, rel=0.1)
    assert res.stats["mean_reprojection_error_original_px"] == pytest.approx(np.mean(err), rel=0.05)


def test_self_calibrated_camera_is_written_at_the_original_size(large_scene) -> None:
    root, ds, _ = large_scene
    frames = [f.replace(K=None) for f in ds.frames]
    res = run_sfm(frames, root / "work", root / "sfm_selfcal", FAST, None)
    assert res.num_registered >= 12
    for cam in colmap.read_model(res.model_dir).cameras().values():
        assert (cam.model, cam.width, cam.height) == ("SIMPLE_RADIAL", W, H)
        # Found at the working size (started from 1.2 x 320 px), written for 640 px images.
        assert cam.params[0] == pytest.approx(ds.K[0, 0], rel=0.03)
        assert cam.params[1:3] == pytest.approx((W / 2, H / 2), abs=1e-6)


def test_images_not_at_the_working_size_are_refused(large_scene, tmp_path: Path) -> None:
    _, ds, _ = large_scene
    cfg = SfmConfig(max_image_size_px=WORK)
    with pytest.raises(InputFileError, match=r"640x480 px, SfM works at 320x240"):
        run_sfm(ds.frames[:4], ds.image_dir, tmp_path, cfg, None)


def test_working_size_copies(large_scene, tmp_path: Path) -> None:
    root, ds, _ = large_scene
    f = ds.frames[0]
    assert image_size(root / "work" / image_name(f)) == (WORK, WORK * 3 // 4)
    # Already small enough: a plain copy is a hard link of the original, not a re-encoded image.
    rep = enhance_frames(ds.frames[:2], ds.image_dir, tmp_path / "same", EnhanceConfig(), W, clahe=False)
    assert len(rep.written) == 2
    assert (tmp_path / "same" / image_name(f)).stat().st_ino == (ds.image_dir / image_name(f)).stat().st_ino
    # CLAHE at the working size.
    enhance_frames(ds.frames[:1], ds.image_dir, tmp_path / "clahe", EnhanceConfig(), 200)
    assert image_size(tmp_path / "clahe" / image_name(f)) == (200, 150)


# --------------------------------------------------------------------------- dense workspace, COLMAP's log


def test_dense_workspace_at_its_working_size_and_the_log_off_the_terminal(
    large_scene, tmp_path: Path, capfd: pytest.CaptureFixture[str]
) -> None:
    """Pinhole cameras larger than the dense working size go through COLMAP's undistorter at that size;
    its glog lines land in the log file, none on the terminal (file descriptors 1 and 2)."""
    _, ds, res = large_scene
    log = tmp_path / "logs" / "colmap.log"
    ws = tmp_path / "ws"
    capfd.readouterr()
    assert not prepare_workspace(res.model_dir, ds.image_dir, ws, "k", 200, log)
    out, err = capfd.readouterr()
    assert not GLOG.search(out) and not GLOG.search(err), (out + err)[:500]
    assert GLOG.search(log.read_text())
    rec = colmap.read_model(ws / "sparse")
    for name, cam in rec.cameras().items():
        assert (cam.width, cam.height) == (200, 150)
        assert cam.params[0] == pytest.approx(ds.K[0, 0] * 200 / W, rel=1e-6)
        assert image_size(ws / "images" / name) == (200, 150)
    assert json.loads((ws / "dense_key.json").read_text())["key"] == "k"
    # At or below the working size, pinhole images are linked as they are.
    ws2 = tmp_path / "ws2"
    prepare_workspace(res.model_dir, ds.image_dir, ws2, "k2", 0, log)
    name = next(iter(rec.cameras()))
    assert (ws2 / "images" / name).stat().st_ino == (ds.image_dir / name).stat().st_ino
