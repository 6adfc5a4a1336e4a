"""Photo folders: EXIF / XMP read through Pillow, GPS priors in the local ENU site frame, the georeference,
frames.csv's WGS84 and source columns, and the bad-input cases."""

from __future__ import annotations

import csv
from datetime import datetime, timedelta
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from typer.testing import CliRunner

from aerial_common import logcontract as lc
from aerial_common.errors import InputFileError
from aerial_common.geodesy import site_to_wgs84
from aerial_common.run.frame_geo import georeference
from aerial_common.run.frames import read_frames_csv
from aerial_common.run.layout import RunLayout
from recon.cli import EXIT_STAGE_FAILED, app
from recon.ingest import IngestConfig, ingest
from recon.photos import gimbal_angles, read_photo, world_from_cam_gimbal
from tests.fixtures.photo_fixture import dji_xmp, write_photo

ORIGIN = (47.3769, 8.5417, 480.0)
T0 = datetime(2024, 6, 1, 9, 30, 0)
W, H = 160, 120
PX_PER_MM = 20.0  # focal 8.8 mm -> 176 px


def _rgb(rng: np.random.Generator, w: int = W, h: int = H) -> np.ndarray:
    return rng.integers(0, 256, (h, w, 3), dtype=np.uint8)


def _folder(tmp_path: Path, n: int = 5, **kw) -> tuple[Path, np.ndarray]:
    """n photos along +east at 10 m spacing, 30 m up; returns the folder and the true ENU centres."""
    rng = np.random.default_rng(1)
    folder = tmp_path / "photos"
    folder.mkdir()
    geo = lc.Georeference(*ORIGIN, 90.0)
    enu = np.array([[10.0 * i, 2.0 * i, 30.0] for i in range(n)])
    wgs = site_to_wgs84(enu, geo)
    for i in range(n):
        xmp = dji_xmp((90.0, -45.0, 0.0), (88.0, 1.0, 0.5), 30.0, (50, 0.02, 0.02, 0.04) if i == 0 else None)
        t = T0 + timedelta(seconds=2 * i)
        write_photo(
            folder / f"DJI_{i:04d}.JPG", _rgb(rng), lat_lon_alt=tuple(wgs[i]), time=t,
            focal_plane_px_per_mm=PX_PER_MM, xmp=xmp, **kw,
        )  # fmt: skip
    return folder, enu


def test_geotagged_folder_priors_and_georeference(tmp_path: Path) -> None:
    folder, enu = _folder(tmp_path)
    layout = RunLayout(tmp_path / "run")
    out = ingest([folder], layout, IngestConfig())
    assert out.warnings == []
    assert out.has_priors and len(out.frames) == 5
    geo = georeference(layout)
    assert geo is not None  # the first photo's fix is the origin, the site frame local ENU there
    assert (geo.latitude_deg, geo.longitude_deg, geo.heading_deg) == pytest.approx(
        (*ORIGIN[:2], 90.0), abs=1e-7
    )
    centres = np.array([f.centre_prior_m for f in out.frames])
    np.testing.assert_allclose(centres, enu - enu[0], atol=2e-3)  # EXIF keeps ~1e-6" of arc and mm
    # σ: the RTK standard deviations where the photo has an RTK fix, else the consumer-GPS default.
    np.testing.assert_allclose(np.sqrt(np.diag(out.frames[0].position_cov_prior)), [0.02, 0.02, 0.04])
    np.testing.assert_allclose(np.sqrt(np.diag(out.frames[1].position_cov_prior)), [3.0, 3.0, 6.0])
    f = out.frames[0]
    assert f.K[0, 0] == pytest.approx(8.8 * PX_PER_MM) and f.agent == "dji_fc6310"
    # Gimbal yaw 90 (east), pitch -45: the optical axis points east and down at 45°.
    np.testing.assert_allclose(f.world_from_cam_prior[:3, 2], [np.sqrt(0.5), 0.0, -np.sqrt(0.5)], atol=1e-9)
    assert out.report["rotation_priors"] == "gimbal, unverified" and out.report["rtk_sigma"] == 1
    assert layout.image(f).read_bytes() == (folder / "DJI_0000.JPG").read_bytes()
    assert [fr.t_s for fr in out.frames] == pytest.approx([0.0, 2.0, 4.0, 6.0, 8.0])


def test_gimbal_rotation_convention() -> None:
    down = world_from_cam_gimbal(0.0, -90.0, 0.0)
    np.testing.assert_allclose(down[:, 2], [0, 0, -1], atol=1e-12)  # optical axis straight down
    np.testing.assert_allclose(down[:, 1], [0, -1, 0], atol=1e-12)  # image down = south (top of image north)
    north = world_from_cam_gimbal(0.0, 0.0, 0.0)
    np.testing.assert_allclose(north, [[1, 0, 0], [0, 0, 1], [0, -1, 0]], atol=1e-12)
    west = world_from_cam_gimbal(-90.0, 0.0, 0.0)
    np.testing.assert_allclose(west[:, 2], [-1, 0, 0], atol=1e-12)
    for R in Rotation.random(5, random_state=2).as_matrix():  # gimbal_angles inverts it
        np.testing.assert_allclose(world_from_cam_gimbal(*gimbal_angles(R)), R, atol=1e-9)


def test_frames_csv_wgs84_and_source(tmp_path: Path) -> None:
    folder, enu = _folder(tmp_path, n=3)
    write_photo(
        folder / "DJI_9999.JPG",
        _rgb(np.random.default_rng(5)),
        lat_lon_alt=None,
        time=T0 + timedelta(seconds=7),
    )
    layout = RunLayout(tmp_path / "run")
    out = ingest([folder], layout, IngestConfig())
    layout.publish_frames(out.frames)
    rows = {r["frame_id"]: r for r in csv.DictReader(layout.frames_csv.open())}
    geo = lc.Georeference(*ORIGIN, 90.0)
    truth = site_to_wgs84(enu, geo)
    for i, f in enumerate(out.frames[:3]):
        r = rows[f.frame_id]
        assert r["source"] == str(folder / f"DJI_{i:04d}.JPG")
        got = [float(r["lat_deg"]), float(r["lon_deg"]), float(r["ellipsoid_height_m"])]
        np.testing.assert_allclose(got[:2], truth[i, :2], atol=1e-7)
        assert got[2] == pytest.approx(truth[i, 2], abs=2e-3)
    last = rows[out.frames[3].frame_id]  # no GPS, not registered: no position
    assert last["lat_deg"] == "" and last["source"].endswith("DJI_9999.JPG")
    back = read_frames_csv(layout.frames_csv)  # the extra columns do not disturb reading the table
    assert [f.frame_id for f in back] == [f.frame_id for f in out.frames]


def test_bad_photos(tmp_path: Path) -> None:
    folder, _ = _folder(tmp_path, n=4)
    rng = np.random.default_rng(9)
    write_photo(folder / "nogps.jpg", _rgb(rng), lat_lon_alt=None, time=T0 + timedelta(seconds=1))
    write_photo(folder / "zero.jpg", _rgb(rng), lat_lon_alt=(0.0, 0.0, 0.0), time=T0 + timedelta(seconds=3))
    lat5 = site_to_wgs84(  # 5 km north of the set
        [[0.0, 5000.0, 30.0]], lc.Georeference(*ORIGIN, 90.0)
    )[0]
    write_photo(folder / "jump.jpg", _rgb(rng), lat_lon_alt=tuple(lat5), time=T0 + timedelta(seconds=5))
    (folder / "broken.jpg").write_bytes((folder / "DJI_0000.JPG").read_bytes()[:300])
    write_photo(folder / "small.jpg", _rgb(rng, 80, 60), lat_lon_alt=None, time=T0 + timedelta(seconds=9))
    out = ingest([folder], RunLayout(tmp_path / "run"), IngestConfig())
    w = "\n".join(out.warnings)
    assert len(out.frames) == 8  # 4 good + no GPS + (0,0) + jump + other size; the broken one skipped
    assert "1 of 9 photos do not decode, skipped (first: broken.jpg" in w
    assert "2 of 8 photos have no GPS" in w
    assert f"{folder / 'zero.jpg'}: GPS fix at (0, 0): rejected" in w
    assert f"{folder / 'jump.jpg'}: GPS fix 5.0 km from the median of the set: rejected" in w
    assert "camera DJI FC6310 has photos of 2 sizes (80x60, 160x120)" in w
    assert all("\n" not in x for x in out.warnings)
    rep = out.report
    assert (rep["with_gps"], rep["without_gps"], rep["rejected_fixes"], rep["undecodable"]) == (4, 2, 2, 1)
    unposed = [f for f in out.frames if np.trace(f.position_cov_prior) > 1e6]
    assert len(unposed) == 4  # kept, with no pull on SfM
    assert len({f.agent for f in out.frames}) == 2  # one COLMAP camera per camera and size


def test_no_focal_self_calibrates_and_35mm(tmp_path: Path) -> None:
    rng = np.random.default_rng(3)
    p = write_photo(tmp_path / "a.jpg", _rgb(rng), lat_lon_alt=ORIGIN, focal_mm=None)
    assert read_photo(p).focal_px is None
    q = write_photo(tmp_path / "b.jpg", _rgb(rng), lat_lon_alt=ORIGIN, focal_35mm=24.0)
    assert read_photo(q).focal_px == pytest.approx(24.0 / np.hypot(36, 24) * np.hypot(W, H))


def test_empty_folder_and_no_gps_at_all(tmp_path: Path) -> None:
    empty = tmp_path / "empty"
    empty.mkdir()
    (empty / "notes.txt").write_text("x")
    r = CliRunner().invoke(app, ["run", str(empty), "-o", str(tmp_path / "run")])
    assert r.exit_code == 2
    assert [ln for ln in r.stderr.splitlines() if ln.startswith("error: ")] == [
        f"error: {empty}: no images (.jpg, .jpeg, .png, .tif, .tiff) in the folder"
    ]
    assert not (tmp_path / "run").exists()
    plain = tmp_path / "plain"
    plain.mkdir()
    rng = np.random.default_rng(4)
    for i in range(3):
        write_photo(plain / f"{i}.jpg", _rgb(rng), lat_lon_alt=None)
    r = CliRunner().invoke(app, ["info", str(plain)])
    assert r.exit_code == 2 and f"error: {plain}: a photo folder, not a log" in r.stderr
    out = ingest([plain], RunLayout(tmp_path / "run2"), IngestConfig())
    assert not out.has_priors and any("no photo has a usable GPS fix" in w for w in out.warnings)
    with pytest.raises(InputFileError, match="no such file"):
        ingest([tmp_path / "missing.jpg"], RunLayout(tmp_path / "run3"), IngestConfig())


@pytest.mark.slow
def test_recon_run_on_a_photo_folder(tmp_path: Path) -> None:
    """The whole chain on a tiny folder of noise photos: SfM finds nothing (the run says so in its verdict and
    exit code), every stage still completes, the
    run is georeferenced, frames.csv carries the WGS84 and source columns, and a rerun resumes."""
    folder, enu = _folder(tmp_path, n=6)
    cfg = tmp_path / "fast.toml"
    cfg.write_text("[sfm]\nsift_max_num_features = 500\nnum_threads = 2\n[dense]\nenabled = false\n")
    out = tmp_path / "run"
    runner = CliRunner()
    r = runner.invoke(app, ["run", str(folder), "-o", str(out), "--config", str(cfg)])
    assert r.exit_code == EXIT_STAGE_FAILED and "sfm: failed: 0 of 6 keyframes registered" in r.output, (
        r.output
    )
    assert "every frame keeps its GPS position" in r.output and "UWB" not in r.output
    layout = RunLayout(out)
    rep = layout.read_stage_report("ingest")
    assert rep["input"] == "photos" and rep["has_priors"] and rep["frames"] == 6
    assert layout.read_stage_report("keyframes")["keyframes"] == 6  # every photo goes to SfM
    assert layout.read_stage_report("report") is not None
    rows = list(csv.DictReader(layout.frames_csv.open()))
    assert [r["source"] for r in rows] == [str(folder / f"DJI_{i:04d}.JPG") for i in range(6)]
    truth = site_to_wgs84(enu, lc.Georeference(*ORIGIN, 90.0))
    np.testing.assert_allclose([float(r["lat_deg"]) for r in rows], truth[:, 0], atol=1e-7)
    r2 = runner.invoke(app, ["run", str(folder), "-o", str(out), "--config", str(cfg)])
    assert (
        r2.exit_code == EXIT_STAGE_FAILED and layout.read_stage_report("ingest")["seconds"] == rep["seconds"]
    )
