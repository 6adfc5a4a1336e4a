"""ROS bags (rosbag2 .db3 / .mcap, ROS 1 .bag) read through rosbags: the same frames as the MCAP they were
converted from, and the damaged-bag cases."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from aerial_common.errors import InputFileError
from aerial_common.run.layout import RunLayout
from recon import logs
from recon.ingest import IngestConfig, check_inputs, ingest
from recon.rosbag_writer import convert_log
from tests.fixtures.ros2_log import write_ros2_log
from tests.test_ingest import EXTRINSIC, D, H, K, W, _ros2_inputs


def _mcap(tmp_path: Path) -> Path:
    _, imgs, poses = _ros2_inputs(np.random.default_rng(7), n_img=5)
    return write_ros2_log(
        tmp_path / "flight.mcap", images=imgs, poses=poses, body_from_cam=EXTRINSIC, K=K, D=D, width=W,
        height=H,
    )  # fmt: skip


@pytest.mark.parametrize("fmt", ["db3", "mcap", "ros1"])
def test_bag_reads_like_the_mcap(tmp_path: Path, fmt: str) -> None:
    src = _mcap(tmp_path)
    bag = convert_log(src, tmp_path / ("flight.bag" if fmt == "ros1" else f"flight_{fmt}"), fmt)
    a, b = logs.read_index(src), logs.read_index(bag)
    assert b.indexed and not b.truncated
    for topic, ch in a.channels.items():
        assert b.channels[topic].count == ch.count  # same topics, same counts, type by schema
        assert b.channels[topic].kind == ch.kind
    ref = ingest([src], RunLayout(tmp_path / "run_mcap"), IngestConfig())
    out = ingest([bag], RunLayout(tmp_path / "run_bag"), IngestConfig())
    assert [f.frame_id for f in out.frames] == [f.frame_id for f in ref.frames]
    for f, g in zip(out.frames, ref.frames):
        np.testing.assert_allclose(f.world_from_cam_prior, g.world_from_cam_prior, atol=1e-9)
        np.testing.assert_allclose(f.K, g.K)
        np.testing.assert_allclose(f.position_cov_prior, g.position_cov_prior, atol=1e-12)
        assert f.t_s == pytest.approx(g.t_s, abs=1e-9)


def test_rosbag2_without_metadata_or_storage(tmp_path: Path) -> None:
    bag = convert_log(_mcap(tmp_path), tmp_path / "b2", "db3")
    broken = tmp_path / "no_meta"
    shutil.copytree(bag, broken)
    (broken / "metadata.yaml").unlink()
    with pytest.raises(InputFileError, match=r"no_meta: no metadata\.yaml"):
        check_inputs([broken], IngestConfig())
    gone = tmp_path / "no_storage"
    shutil.copytree(bag, gone)
    for p in gone.glob("*.db3"):
        p.unlink()
    with pytest.raises(InputFileError, match=r"no_storage: storage file .*\.db3 named by metadata\.yaml"):
        check_inputs([gone], IngestConfig())


def test_truncated_ros1_bag_is_salvaged(tmp_path: Path) -> None:
    src = _mcap(tmp_path)
    bag = convert_log(src, tmp_path / "whole.bag", "ros1")
    full = logs.read_index(bag)
    cut = tmp_path / "cut.bag"
    data = bag.read_bytes()
    cut.write_bytes(data[: int(len(data) * 0.7)])  # the index at the end and the last chunks are lost
    idx = logs.read_index(cut)
    assert not idx.indexed and idx.truncated and "record by record" in idx.problem
    assert 0 < idx.message_count < full.message_count
    out = ingest([cut], RunLayout(tmp_path / "run"), IngestConfig())
    assert 0 < len(out.frames) < 5
    assert any("cut.bag" in w and "truncated" in w for w in out.warnings)
    ref = ingest([bag], RunLayout(tmp_path / "ref"), IngestConfig())
    by_id = {f.frame_id: f for f in ref.frames}
    for f in out.frames:  # what was salvaged is what the whole bag holds
        np.testing.assert_allclose(f.world_from_cam_prior, by_id[f.frame_id].world_from_cam_prior, atol=1e-9)


def test_not_a_bag(tmp_path: Path) -> None:
    junk = tmp_path / "junk.bag"
    junk.write_bytes(b"not a bag at all\n" * 10)
    with pytest.raises(InputFileError, match=r"junk\.bag: not a readable ROS 1 bag"):
        logs.read_index(junk)


def _fix(t_ns: int, lat: float, lon: float, alt: float, status: int, var: float | None) -> dict:
    cov = [0.0] * 9 if var is None else [var, 0, 0, 0, var, 0, 0, 0, 4 * var]
    return {
        "header": {"stamp": {"sec": t_ns // 10**9, "nanosec": t_ns % 10**9}, "frame_id": "gps"},
        "status": {"status": status, "service": 1},
        "latitude": lat, "longitude": lon, "altitude": alt,
        "position_covariance": cov, "position_covariance_type": 0 if var is None else 2,
    }  # fmt: skip


def test_navsatfix_priors(tmp_path: Path) -> None:
    """A bag with images and NavSatFix only: the fixes are the priors (their covariance, ENU at the first
    usable fix), NO_FIX fixes are ignored and counted, the run is georeferenced and positions-only."""
    from aerial_common import logcontract as lc
    from aerial_common.geodesy import site_to_wgs84
    from aerial_common.run.frame_geo import georeference
    from recon.rosbag_writer import write_bag
    from tests.test_ingest import noise_jpeg

    rng = np.random.default_rng(11)
    t0 = 1_700_000_000_000_000_000
    geo = lc.Georeference(60.0, 25.0, 30.0, 90.0)
    # Flying east at 2 m/s, 10 m up; fixes at 10 Hz, the first two NO_FIX (and far off).
    msgs = []
    for k in range(40):
        t = t0 + k * 100_000_000
        lat, lon, h = site_to_wgs84([[0.2 * k, 0.0, 10.0]], geo)[0]
        status = -1 if k < 2 else 0
        msgs.append(
            ("/gps/fix", t, "sensor_msgs/msg/NavSatFix", _fix(t, lat + 0.01 * (k < 2), lon, h, status, 0.25))
        )
    for i in range(3):
        t = t0 + (5 + 10 * i) * 100_000_000 + 50_000_000
        data = noise_jpeg(rng)
        hdr = {"stamp": {"sec": t // 10**9, "nanosec": t % 10**9}, "frame_id": "camera"}
        msgs.append(("/camera/image/compressed", t, "sensor_msgs/msg/CompressedImage",
                     {"header": hdr, "format": "jpeg", "data": data}))  # fmt: skip
    msgs.sort(key=lambda m: m[1])
    bag = write_bag(msgs, tmp_path / "gnss_bag", "mcap")
    layout = RunLayout(tmp_path / "run")
    out = ingest([bag], layout, IngestConfig())
    assert any("/gps/fix: 2 of 40 fixes NO_FIX, ignored" in w for w in out.warnings)
    assert out.has_priors and out.report["positions_only"] and len(out.frames) == 3
    g = georeference(layout)
    first = site_to_wgs84([[0.4, 0.0, 10.0]], geo)[0]  # the first usable fix is the origin
    assert (g.latitude_deg, g.longitude_deg, g.height_m) == pytest.approx(tuple(first), abs=1e-9)
    for i, f in enumerate(out.frames):
        x = 0.2 * (5 + 10 * i + 0.5) - 0.4  # interpolated between the fixes, relative to the origin
        np.testing.assert_allclose(f.centre_prior_m, [x, 0.0, 0.0], atol=1e-3)
        np.testing.assert_allclose(np.diag(f.position_cov_prior), [0.25, 0.25, 1.0], atol=1e-9)


def test_recon_info_on_a_bag(tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from recon.cli import app

    bag = convert_log(_mcap(tmp_path), tmp_path / "flight.bag", "ros1")
    r = CliRunner().invoke(app, ["info", str(bag)])
    assert r.exit_code == 0, r.output
    assert "/drone1/camera/image_raw/compressed" in r.output and "sensor_msgs/msg/CompressedImage" in r.output
    assert "images of drone1" in r.output
