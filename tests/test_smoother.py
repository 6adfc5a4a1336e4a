"""The UWB-inertial smoother against a known flight: a circle around a cylinder "tower" with exact IMU
samples (plus noise and constant biases), ranges with noise, per-anchor biases and NLOS excess paths where
the cylinder blocks the line, and a "logged estimate" that is the truth plus a slowly wandering error of
the size a causal filter leaves (~5 cm). Scored against the truth at frame times."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from aerial_common.run.frames import read_frames_json
from aerial_common.run.layout import RunLayout
from flightsim.interfaces import BodyState, ImuSample, NavEstimate, RangeMeasurement
from flightsim.log.writer import LogRates, McapLogWriter
from recon.ingest import IngestConfig, ingest
from recon.poses import PoseTrack
from recon.smoother import ImuSeries, RangeSeries, SmootherConfig, smooth_trajectory, structure_blocker
from tests.test_ingest import EXTRINSIC, SITE, D, H, K, W, noise_jpeg

ANCHORS = {k: np.asarray(v, float) for k, v in SITE.anchors_m.items()}
CENTRE = np.array([13.0, 10.0])
RADIUS_M, OMEGA, G = 7.0, 2 * np.pi / 40.0, 9.81
TOWER = trimesh.creation.cylinder(radius=2.0, height=40.0, sections=24)
TOWER.apply_translation([CENTRE[0], CENTRE[1], 20.0])


def truth_at(t: np.ndarray) -> tuple[np.ndarray, np.ndarray, Rotation]:
    """Position, acceleration (site) and site_from_body: circling the tower, climbing, facing it, with a
    small roll/pitch sway."""
    ang = OMEGA * t
    p = np.column_stack(
        [CENTRE[0] + RADIUS_M * np.cos(ang), CENTRE[1] + RADIUS_M * np.sin(ang), 6.0 + 0.1 * t]
    )
    a = np.column_stack(
        [-RADIUS_M * OMEGA**2 * np.cos(ang), -RADIUS_M * OMEGA**2 * np.sin(ang), np.zeros_like(t)]
    )
    yaw = ang + np.pi
    rot = Rotation.from_euler("ZYX", np.column_stack([yaw, 0.03 * np.sin(0.7 * t), 0.04 * np.sin(0.5 * t)]))
    return p, a, rot


def synthetic_flight(rng: np.random.Generator, duration_s: float = 40.0) -> dict:
    t_imu = np.arange(0.0, duration_s, 0.01)
    p, a, rot = truth_at(t_imu)
    h = 1e-4
    body_rate = (truth_at(t_imu - h)[2].inv() * truth_at(t_imu + h)[2]).as_rotvec() / (2 * h)
    accel_bias, gyro_bias = np.array([0.08, -0.05, 0.1]), np.array([0.002, -0.001, 0.0015])
    f_site = a + np.array([0.0, 0.0, G])
    accel = rot.inv().apply(f_site) + accel_bias + rng.normal(0, 4e-3 / np.sqrt(0.01), t_imu.shape + (3,))
    gyro = body_rate + gyro_bias + rng.normal(0, 3.4e-4 / np.sqrt(0.01), t_imu.shape + (3,))

    t_rng = np.arange(0.0, duration_s, 0.025)
    ids = np.arange(t_rng.size) % len(ANCHORS)
    pr = truth_at(t_rng)[0]
    anchor_xyz = np.array([ANCHORS[int(i)] for i in ids])
    true_range = np.linalg.norm(pr - anchor_xyz, axis=1)
    blocked = structure_blocker(TOWER.vertices, TOWER.faces)(pr, anchor_xyz)
    anchor_bias = rng.normal(0, 0.02, len(ANCHORS))
    meas = true_range + anchor_bias[ids] + rng.normal(0, 0.05, t_rng.size)
    meas[blocked] += rng.exponential(0.8, int(blocked.sum())) + rng.normal(0, 0.15, int(blocked.sum()))

    t_est = np.arange(0.0, duration_s, 0.05)
    pe, _, re = truth_at(t_est)
    # A causal filter's error: smooth, ~5 cm per axis, correlated over seconds.
    walk = np.cumsum(rng.normal(0, 1.0, (t_est.size, 3)), axis=0)
    kernel = np.exp(-0.5 * (np.arange(-40, 41) / 15.0) ** 2)
    err = np.column_stack([np.convolve(walk[:, k], kernel / kernel.sum(), mode="same") for k in range(3)])
    err = 0.05 * (err - err.mean(0)) / err.std(0)
    rot_err = Rotation.from_rotvec(rng.normal(0, np.deg2rad(0.7), (t_est.size, 3)))
    return {
        "t_imu": t_imu,
        "gyro": gyro,
        "accel": accel,
        "t_rng": t_rng,
        "ids": ids,
        "range": meas,
        "blocked": blocked,
        "t_est": t_est,
        "p_est": pe + err,
        "r_est": rot_err * re,
    }


def _ns(t_s: np.ndarray) -> np.ndarray:
    return np.round(np.asarray(t_s) * 1e9).astype(np.int64)


def _inputs(fl: dict) -> tuple[PoseTrack, ImuSeries, RangeSeries]:
    cov = np.tile(np.diag([0.05**2] * 3 + [0.012**2] * 3), (fl["t_est"].size, 1, 1))
    est = PoseTrack(_ns(fl["t_est"]), fl["p_est"], fl["r_est"], cov, "site", "base_link")
    imu = ImuSeries(_ns(fl["t_imu"]), fl["gyro"], fl["accel"])
    sigma = np.full(fl["ids"].size, 0.05)
    rng = RangeSeries(_ns(fl["t_rng"]), fl["ids"].astype(np.int64), fl["range"], sigma)
    return est, imu, rng


@pytest.fixture(scope="module")
def flight() -> dict:
    return synthetic_flight(np.random.default_rng(3))


def _rmse(d: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum(d**2, axis=1))))


def test_smoothed_poses_beat_the_logged_estimate(flight) -> None:
    est, imu, rng = _inputs(flight)
    q_t = np.arange(2.0, 38.0, 1.0)
    blocker = structure_blocker(TOWER.vertices, TOWER.faces)
    sm = smooth_trajectory(est, imu, rng, ANCHORS, _ns(q_t), SmootherConfig(), blocker)
    assert sm is not None and sm.valid.all()
    p_true, _, r_true = truth_at(q_t)
    _, p_est, r_est, _ = est.sample(_ns(q_t), 1.0)
    e_sm, e_est = _rmse(sm.position_m - p_true), _rmse(p_est - p_true)
    assert e_est > 0.06  # the synthetic estimate is as bad as a filter's
    assert e_sm < 0.04 and e_sm < 0.45 * e_est  # measured: 0.030 against 0.086
    rot_sm = np.rad2deg(np.linalg.norm((sm.rotation * r_true.inv()).as_rotvec(), axis=1))
    rot_est = np.rad2deg(np.linalg.norm((r_est * r_true.inv()).as_rotvec(), axis=1))
    # Yaw is weakly observable on a constant-rate circle (the only horizontal acceleration is 0.17 m/s²
    # centripetal): the smoother keeps the attitude near the estimate's level, it does not improve it here
    # (on the sample flight it does: 0.52° against 0.98°). SfM fixes rotations.
    assert np.max(rot_sm) < 2.5 and np.median(rot_sm) < 2.0 * np.median(rot_est)
    # The covariance is the marginal of the solve: errors mostly within 3 σ on each axis.
    sig = np.sqrt(np.stack([np.diag(c)[:3] for c in sm.covariance]))
    assert np.mean(np.abs(sm.position_m - p_true) < 3 * sig) > 0.8
    # The test runs from the estimate's positions, not the truth: a grazing line or two may differ.
    assert abs(sm.report["ranges_blocked_by_structure"] - int(flight["blocked"].sum())) <= 3
    assert flight["blocked"].sum() > 20


def test_nlos_ranges_without_the_map_are_caught_by_the_gates(flight) -> None:
    est, imu, rng = _inputs(flight)
    q_t = np.arange(2.0, 38.0, 1.0)
    cfg = SmootherConfig(map_line_of_sight=False)
    sm = smooth_trajectory(est, imu, rng, ANCHORS, _ns(q_t), cfg)
    assert sm is not None
    assert sm.report["ranges_blocked_by_structure"] == 0
    assert sm.report["ranges_gated"] + sm.report["ranges_regated"] > 0.5 * flight["blocked"].sum()
    assert _rmse(sm.position_m - truth_at(q_t)[0]) < 0.05


def test_too_little_data_is_refused(flight) -> None:
    est, imu, rng = _inputs(flight)
    few = RangeSeries(rng.t_ns[:10], rng.anchor_id[:10], rng.range_m[:10], rng.sigma_m[:10])
    assert smooth_trajectory(est, imu, few, ANCHORS, _ns([5.0]), SmootherConfig()) is None
    short = ImuSeries(imu.t_ns[:5], imu.gyro_radps[:5], imu.accel_mps2[:5])
    assert smooth_trajectory(est, short, rng, ANCHORS, _ns([5.0]), SmootherConfig()) is None


def _write_log(path: Path, fl: dict, site=SITE, gnss: list | None = None) -> None:
    """The synthetic flight as a contract log; `gnss`: GnssFix records to log too (needs a georeferenced
    `site`)."""
    rates = LogRates(estimate_hz=0.0, nav_state_hz=0.0, truth_hz=0.0, imu_hz=0.0)
    rng = np.random.default_rng(0)
    with McapLogWriter(
        path, site=site, agents=["agent1"], ground_truth=True, attitude_error_frame="site", rates=rates
    ) as log:
        log.structure_model(TOWER)
        log.camera_calibration("agent1", 0.0, K, D, W, H)
        log.camera_extrinsic("agent1", EXTRINSIC)
        est_cov = np.eye(15) * 1e-4
        events = (
            [(t, 0, i) for i, t in enumerate(fl["t_imu"])]
            + [(t, 1, i) for i, t in enumerate(fl["t_rng"])]
            + [(t, 2, i) for i, t in enumerate(fl["t_est"])]
            + [(t, 3, i) for i, t in enumerate(np.arange(2.5, fl["t_imu"][-1] - 1.99, 1.0))]
            + [(f.t, 4, i) for i, f in enumerate(gnss or [])]
        )
        for t, kind, i in sorted(events):
            if kind == 0:
                log.imu("agent1", ImuSample(t, fl["gyro"][i], fl["accel"][i]))
            elif kind == 1:
                r = RangeMeasurement(t, t + 0.03, int(fl["ids"][i]), float(fl["range"][i]), 0.05)
                log.uwb_range("agent1", r)
            elif kind == 2:
                p, r = fl["p_est"][i], fl["r_est"][i].as_matrix()
                log.estimate("agent1", NavEstimate(t, p, np.zeros(3), r, np.zeros(3), np.zeros(3), est_cov))
                tp, _, tr = truth_at(np.array([t]))
                log.truth("agent1", BodyState(t=t, position_m=tp[0], world_from_body=tr[0].as_matrix()))
            elif kind == 3:
                log.image("agent1", t, noise_jpeg(rng))
            else:
                log.gnss_fix("agent1", gnss[i])


def test_ingest_smooths_the_priors_and_keeps_the_estimator_pose(tmp_path: Path, flight) -> None:
    log = tmp_path / "flight.mcap"
    _write_log(log, flight)
    layout = RunLayout(tmp_path / "run")
    out = ingest([log], layout, IngestConfig())
    rep = out.report["agents"][0]["smoother"]
    assert rep["used"] and rep["ranges_blocked_by_structure"] > 20
    frames = read_frames_json(layout.ingest_frames)
    assert len(frames) == 36 and all(f.world_from_cam_estimator is not None for f in frames)
    truth = layout.read_json(layout.truth_json)["world_from_cam"]
    c_true = np.array([np.asarray(truth[f.frame_id])[:3, 3] for f in frames])
    e_prior = _rmse(np.array([f.centre_prior_m for f in frames]) - c_true)
    e_est = _rmse(np.array([f.world_from_cam_estimator[:3, 3] for f in frames]) - c_true)
    # Camera centres: the 0.6 m lever arm carries the (unimproved, see above) attitude error too.
    assert e_prior < 0.75 * e_est  # measured: 0.056 against 0.088 m
    # The viewer's path is the smoothed flight, not the logged estimate.
    path = layout.read_json(layout.trajectories_json)["agents"]["agent1"]["estimated"]
    t_path = np.asarray(path["t_s"])
    inner = (t_path > 2.0) & (t_path < 38.0)
    p_true = truth_at(t_path[inner])[0]
    e_path = _rmse(np.asarray(path["position_m"])[inner] - p_true)
    e_est_path = _rmse(flight["p_est"] - truth_at(flight["t_est"])[0])
    assert e_path < 0.6 * e_est_path  # measured: 0.043 against 0.086
    # Off: the logged estimate is the prior again.
    off = ingest([log], RunLayout(tmp_path / "off"), IngestConfig(smoother=SmootherConfig(enabled=False)))
    assert all(f.world_from_cam_estimator is None for f in off.frames)
    assert np.allclose(
        [f.centre_prior_m for f in off.frames], [f.world_from_cam_estimator[:3, 3] for f in frames]
    )
