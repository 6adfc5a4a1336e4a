"""GNSS end to end: the simulated receiver's error model (open sky, masked sky beside a wall), its NavSatFix
log records read back into the site frame, and the smoother fusing the fixes with the IMU and UWB."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import trimesh

from aerial_common import logcontract as lc
from aerial_common.geodesy import site_to_wgs84
from flightsim.interfaces import GnssFix
from flightsim.log.writer import McapLogWriter
from flightsim.sensors.gnss import GnssConfig, GnssReceiver
from recon import mcap_reader as mr
from recon.smoother import GnssSeries, RangeSeries, SmootherConfig, smooth_trajectory
from tests.test_ingest import SITE
from tests.test_smoother import ANCHORS, _inputs, _ns, _rmse, synthetic_flight, truth_at

GEO = lc.Georeference(64.6185, 21.2150, 40.0, 120.0)  # a heading that is not ENU: the rotation is exercised


def _series(rx: GnssReceiver, duration_s: float, position=(5.0, 5.0, 20.0)) -> list[GnssFix]:
    """The fixes over `duration_s`, the receiver called at twice its rate (every other call is between
    fixes)."""
    out = []
    step = 0.5 / rx.cfg.rate_hz
    for k in range(int(round(duration_s / step))):
        fix = rx.measure(k * step, np.asarray(position, float))
        if fix is not None:
            out.append(fix)
    return out


def test_open_sky_errors_have_the_configured_size_and_correlation() -> None:
    cfg = GnssConfig(enabled=True, rate_hz=5.0, correlation_s=2.0, white_fraction=0.2)
    fixes = _series(GnssReceiver(cfg, np.random.default_rng(1)), 1200)  # 600 correlation times
    assert len(fixes) == pytest.approx(6000, abs=2)
    err = np.array([f.position_m for f in fixes]) - [5.0, 5.0, 20.0]
    std = err.std(axis=0)
    np.testing.assert_allclose(std, [1.0, 1.0, 1.8], rtol=0.12)
    np.testing.assert_allclose(fixes[0].sigma_m, [1.0, 1.0, 1.8], rtol=1e-9)  # the σ the receiver reports
    # Gauss–Markov part: lag-τ autocorrelation e⁻¹ of its 80 % of the variance; the white part none.
    lag = int(2.0 * 5.0)
    rho = np.corrcoef(err[:-lag, 0], err[lag:, 0])[0, 1]
    assert rho == pytest.approx(0.8 * math.exp(-1.0), abs=0.07)
    assert all(f.status == "single" for f in fixes)
    rtk = _series(GnssReceiver(GnssConfig(enabled=True, mode="rtk"), np.random.default_rng(2)), 600)
    err = np.array([f.position_m for f in rtk]) - [5.0, 5.0, 20.0]
    assert np.abs(err).max() < 0.15 and all(f.status == "rtk" for f in rtk)


def _wall_scene(height_m: float):
    import open3d as o3d

    wall = trimesh.creation.box(extents=[1.0, 40.0, height_m])  # x 9.5..10.5, y -20..20, z 0..h
    wall.apply_translation([10.0, 0.0, height_m / 2])
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor(np.asarray(wall.vertices, np.float32)),
        o3d.core.Tensor(np.asarray(wall.faces, np.uint32)),
    )
    return scene


def test_a_wall_masks_the_sky_and_adds_multipath() -> None:
    cfg = GnssConfig(enabled=True, mode="rtk", n_satellites=16)
    rx = GnssReceiver(cfg, np.random.default_rng(4), scene=_wall_scene(30.0))
    beside, far, above = (9.0, 0.0, 5.0), (-60.0, 0.0, 5.0), (10.0, 0.0, 31.0)
    assert rx.visible_satellites(far) == rx.visible_satellites(above) == 16
    n_beside = rx.visible_satellites(beside)
    assert 4 <= n_beside <= 12  # about half the sky is behind the wall
    fixes = _series(rx, 60, beside)
    statuses = {f.status for f in fixes}
    if n_beside < cfg.min_satellites:
        assert statuses == {"none"} and all(np.isnan(f.position_m).all() for f in fixes)
    else:
        assert statuses <= {"float", "rtk"}
        sig = fixes[0].sigma_m
        assert sig[0] > 0.3  # fewer satellites and multipath at 0.5 m from the wall: far above RTK's 1.5 cm
    clear = _series(GnssReceiver(cfg, np.random.default_rng(4), scene=_wall_scene(30.0)), 60, far)
    assert all(f.status == "rtk" and f.sigma_m[0] < 0.02 for f in clear)


def test_navsatfix_records_round_trip_into_the_site_frame(tmp_path: Path) -> None:
    site = lc.SiteInfo(**{**SITE.__dict__, "georeference": GEO})
    path = tmp_path / "gnss.mcap"
    rng = np.random.default_rng(5)
    truth = rng.uniform(-30.0, 30.0, (20, 3))
    with McapLogWriter(path, site=site, agents=("agent1",)) as log:
        for k, p in enumerate(truth):
            status = "none" if k == 7 else "rtk"
            pos = np.full(3, np.nan) if status == "none" else p
            log.gnss_fix("agent1", GnssFix(0.2 * k, pos, np.array([0.02, 0.02, 0.03]), status, 12))
    index = mr.read_index(path)
    (ch,) = index.of_kind(mr.KIND_GNSS)
    assert ch.topic == lc.agent_topics("agent1").gnss and ch.count == 20
    with mr.McapLog(path) as log:
        msgs = list(log.messages([ch.topic]))
    assert [m.status for m in msgs].count(-1) == 1 and msgs[7].covariance_enu is None
    lat, lon, h = site_to_wgs84(truth[0], GEO)[0]
    assert msgs[0].lat_deg == pytest.approx(lat, abs=1e-12) and msgs[0].alt_m == pytest.approx(h)
    series = GnssSeries.from_messages(msgs, GEO, 3.0)
    keep = np.arange(20) != 7
    assert series.t_ns.size == 19
    np.testing.assert_allclose(series.position_m, truth[keep], atol=1e-6)
    np.testing.assert_allclose(
        np.sqrt(np.diagonal(series.covariance, axis1=1, axis2=2)), [[0.02, 0.02, 0.03]] * 19
    )


def _rtk_fixes(t_s: np.ndarray, rng: np.random.Generator, sigma_m: float = 0.02) -> GnssSeries:
    p = truth_at(t_s)[0] + rng.normal(0.0, sigma_m, (t_s.size, 3))
    return GnssSeries(_ns(t_s), p, np.tile(np.eye(3) * sigma_m**2, (t_s.size, 1, 1)))


def test_smoother_fuses_gnss_where_the_ranges_are_too_few() -> None:
    est, imu, ranges = _inputs(synthetic_flight(np.random.default_rng(3), duration_s=20.0))
    q_t = np.arange(2.0, 18.0, 1.0)
    p_true = truth_at(q_t)[0]
    # Two anchors only: the ranges leave the horizontal position undetermined along a line.
    two = np.isin(ranges.anchor_id, [0, 1])
    weak = RangeSeries(ranges.t_ns[two], ranges.anchor_id[two], ranges.range_m[two], ranges.sigma_m[two])
    cfg = SmootherConfig()
    uwb = smooth_trajectory(est, imu, weak, ANCHORS, _ns(q_t), cfg)
    rng = np.random.default_rng(6)
    gnss = _rtk_fixes(np.arange(0.0, 20.0, 0.2), rng)
    gnss.position_m[::37] += 8.0  # a few gross fixes (a wrong ambiguity fix): the Huber loss holds them
    fused = smooth_trajectory(est, imu, weak, ANCHORS, _ns(q_t), cfg, gnss=gnss)
    assert uwb is not None and fused is not None
    e_uwb, e_fused = _rmse(uwb.position_m - p_true), _rmse(fused.position_m - p_true)
    assert fused.report["gnss_used"] == 100
    assert e_fused < 0.03 and e_fused < 0.5 * e_uwb, (e_fused, e_uwb)


def test_a_slow_gnss_offset_does_not_pull_a_good_uwb_solution() -> None:
    est, imu, ranges = _inputs(synthetic_flight(np.random.default_rng(3), duration_s=20.0))
    q_t = np.arange(2.0, 18.0, 1.0)
    p_true = truth_at(q_t)[0]
    t_fix = np.arange(0.0, 20.0, 0.2)
    # A standalone receiver: 1 m σ reported, the error one slow offset of that size (plus a little noise).
    rng = np.random.default_rng(8)
    p_fix = truth_at(t_fix)[0] + [0.8, -0.6, 1.0] + rng.normal(0.0, 0.1, (t_fix.size, 3))
    gnss = GnssSeries(_ns(t_fix), p_fix, np.tile(np.eye(3), (t_fix.size, 1, 1)))
    cfg = SmootherConfig()
    uwb = smooth_trajectory(est, imu, ranges, ANCHORS, _ns(q_t), cfg)
    fused = smooth_trajectory(est, imu, ranges, ANCHORS, _ns(q_t), cfg, gnss=gnss)
    naive = smooth_trajectory(
        est, imu, ranges, ANCHORS, _ns(q_t), replace(cfg, gnss_bias_share=0.0), gnss=gnss
    )
    e_uwb, e_fused, e_naive = (_rmse(s.position_m - p_true) for s in (uwb, fused, naive))
    # The offset goes into the slow-error state; 100 fixes taken as independent pull the flight towards it.
    assert e_fused < 1.2 * e_uwb and e_naive > 1.5 * e_fused, (e_uwb, e_fused, e_naive)


@pytest.mark.slow  # a full ingest of a 20 s flight
def test_ingest_fuses_the_logged_fixes(tmp_path: Path) -> None:
    from aerial_common.run.layout import RunLayout
    from recon.ingest import IngestConfig, ingest
    from tests.test_smoother import _write_log

    fl = synthetic_flight(np.random.default_rng(3), duration_s=20.0)
    t_fix = np.arange(0.0, 20.0, 0.2)
    p_fix = truth_at(t_fix)[0] + np.random.default_rng(7).normal(0.0, 0.02, (t_fix.size, 3))
    fixes = [GnssFix(t, p, np.array([0.02, 0.02, 0.02]), "rtk", 12) for t, p in zip(t_fix, p_fix)]
    fixes[5] = GnssFix(fixes[5].t, np.full(3, np.nan), np.full(3, np.nan), "none", 3)
    log = tmp_path / "gnss.mcap"
    _write_log(log, fl, site=lc.SiteInfo(**{**SITE.__dict__, "georeference": GEO}), gnss=fixes)
    out = ingest([log], RunLayout(tmp_path / "run"), IngestConfig())
    (agent,) = out.report["agents"]
    assert agent["gnss_topic"] == "/agent1/gnss"
    rep = agent["smoother"]
    assert rep["used"] and rep["gnss_fixes"] == 99 and rep["gnss_used"] == 99  # the NO_FIX one is dropped
