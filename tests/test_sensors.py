"""IMU and UWB sensor models against their stated statistics (seeded; tolerances from the sample sizes)."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from aerial_common.config import from_dict
from aerial_common.errors import ConfigError
from aerial_common.frames import rotation_from_rpy
from flightsim.interfaces import BodyState
from flightsim.sensors.imu import Imu, ImuConfig
from flightsim.sensors.uwb import PAPER_ANCHORS_M, UwbConfig, UwbRanging

G = 9.81

QUIET_IMU = ImuConfig(
    gyro_bias_random_walk=0.0, accel_bias_random_walk=0.0, gyro_turn_on_bias_sigma=0.0,
    accel_turn_on_bias_sigma=0.0,
)  # fmt: skip


def _samples(imu: Imu, state: BodyState, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    gyro, acc, bg, ba = [], [], [], []
    dt = imu.cfg.dt_s
    for k in range(n):
        state.t = k * dt
        s = imu.measure(state)
        gyro.append(s.gyro_radps)
        acc.append(s.accel_mps2)
        b = imu.true_biases
        bg.append(b.gyro_radps)
        ba.append(b.accel_mps2)
    return np.array(gyro), np.array(acc), np.array(bg), np.array(ba)


# ------------------------------------------------------------------------------------------------ IMU
def test_imu_at_rest_reads_gravity_up_plus_bias() -> None:
    imu = Imu(ImuConfig(), np.random.default_rng(1))
    n = 4000
    gyro, acc, bg, ba = _samples(imu, BodyState(t=0.0), n)
    cfg = imu.cfg
    # Mean of (reading − bias) is the true value to within the white noise's standard error.
    tol_a = 5 * cfg.accel_noise_density / math.sqrt(cfg.dt_s) / math.sqrt(n)
    tol_g = 5 * cfg.gyro_noise_density / math.sqrt(cfg.dt_s) / math.sqrt(n)
    np.testing.assert_allclose((acc - ba).mean(axis=0), [0.0, 0.0, G], atol=tol_a)
    np.testing.assert_allclose((gyro - bg).mean(axis=0), 0.0, atol=tol_g)
    # The configured turn-on bias is present (not zero) and of the configured size.
    assert 0.0 < np.linalg.norm(ba[0]) < 5 * cfg.accel_turn_on_bias_sigma
    assert np.abs(acc.mean(axis=0) - [0.0, 0.0, G] - ba.mean(axis=0)).max() < tol_a


def test_imu_tilted_body_sees_gravity_in_body_axes() -> None:
    imu = Imu(QUIET_IMU, np.random.default_rng(2))
    r = rotation_from_rpy(math.pi / 2, 0.0, 0.3)  # rolled onto its left side
    _, acc, _, _ = _samples(imu, BodyState(t=0.0, world_from_body=r), 2000)
    np.testing.assert_allclose(acc.mean(axis=0), r.T @ [0.0, 0.0, G], atol=0.01)
    assert acc.mean(axis=0)[1] == pytest.approx(G, abs=0.01)  # up is body +y after rolling by +90°


def test_imu_accelerating_body_reads_specific_force() -> None:
    imu = Imu(QUIET_IMU, np.random.default_rng(3))
    st = BodyState(
        t=0.0, acceleration_mps2=np.array([2.0, 0.0, -9.81]), omega_body_radps=np.array([0, 0, 1.0])
    )
    gyro, acc, _, _ = _samples(imu, st, 2000)
    np.testing.assert_allclose(acc.mean(axis=0), [2.0, 0.0, 0.0], atol=0.01)  # free fall + push: only x
    np.testing.assert_allclose(gyro.mean(axis=0), [0.0, 0.0, 1.0], atol=1e-3)


def test_imu_white_noise_is_density_over_root_dt() -> None:
    for rate in (100.0, 400.0):
        cfg = replace(QUIET_IMU, rate_hz=rate)
        imu = Imu(cfg, np.random.default_rng(4))
        n = 20000
        gyro, acc, _, _ = _samples(imu, BodyState(t=0.0), n)
        rel = 4.0 / math.sqrt(2 * n)  # 4 standard errors of a sample std
        np.testing.assert_allclose(gyro.std(axis=0), cfg.gyro_noise_density * math.sqrt(rate), rtol=rel)
        np.testing.assert_allclose(acc.std(axis=0), cfg.accel_noise_density * math.sqrt(rate), rtol=rel)


def test_imu_bias_random_walk_increments() -> None:
    cfg = replace(ImuConfig(), bias_model="random_walk", gyro_noise_density=0.0, accel_noise_density=0.0)
    imu = Imu(cfg, np.random.default_rng(5))
    n = 20000
    _, _, bg, ba = _samples(imu, BodyState(t=0.0), n)
    rel = 4.0 / math.sqrt(2 * 3 * n)
    assert np.diff(bg, axis=0).std() == pytest.approx(
        cfg.gyro_bias_random_walk * math.sqrt(cfg.dt_s), rel=rel
    )
    assert np.diff(ba, axis=0).std() == pytest.approx(
        cfg.accel_bias_random_walk * math.sqrt(cfg.dt_s), rel=rel
    )


def test_imu_gauss_markov_bias_is_stationary_with_its_correlation_time() -> None:
    tau = 0.5
    cfg = replace(
        QUIET_IMU, gyro_noise_density=0.0, accel_noise_density=0.0, accel_bias_random_walk=0.02,
        accel_bias_correlation_s=tau,
    )  # fmt: skip
    imu = Imu(cfg, np.random.default_rng(6))
    n = 60000  # 600 s = 1200 correlation times
    _, _, _, ba = _samples(imu, BodyState(t=0.0), n)
    b = ba[n // 10 :]
    # Stationary variance σ_b² τ / 2 and lag-1 autocorrelation e^{−dt/τ}.
    assert b.var() == pytest.approx(0.02**2 * tau / 2, rel=0.12)
    lag1 = np.mean([np.corrcoef(b[:-1, i], b[1:, i])[0, 1] for i in range(3)])
    assert lag1 == pytest.approx(math.exp(-cfg.dt_s / tau), abs=2e-3)


def test_imu_config_is_strict() -> None:
    assert from_dict({"rate_hz": 200}, ImuConfig).rate_hz == 200.0
    with pytest.raises(ConfigError):
        from_dict({"rate_hz": 0.0}, ImuConfig)
    with pytest.raises(ConfigError):
        from_dict({"bias_model": "pink"}, ImuConfig)


# ------------------------------------------------------------------------------------------------ UWB
def _collect(uwb: UwbRanging, position: np.ndarray, duration_s: float, dt: float = 0.01) -> list:
    out = []
    for k in range(int(round(duration_s / dt)) + 1):
        out.extend(uwb.measure(k * dt, position))
    return out


def test_uwb_defaults_are_the_paper_anchors() -> None:
    assert UwbConfig().anchors_m == PAPER_ANCHORS_M
    assert np.all(UwbConfig().anchors_array_m[:, 2] == 0.0)
    cfg = from_dict({"anchors_m": [[0, 0, 1.5], [10, 0, 1.5], [0, 10, 1.5]]}, UwbConfig)
    assert cfg.anchors_array_m.shape == (3, 3)
    with pytest.raises(ConfigError):
        from_dict({"anchors_m": [[0, 0, 0], [1, 0, 0]]}, UwbConfig)


def test_uwb_line_of_sight_noise_bias_and_schedule() -> None:
    cfg = UwbConfig(
        dropout_prob=0.0, outlier_prob=0.0, latency_s=0.0, latency_jitter_s=0.0, bias_sigma_m=0.05
    )
    uwb = UwbRanging(cfg, np.random.default_rng(7))
    p = np.array([12.0, 3.0, 10.0])
    ms = _collect(uwb, p, 250.0)
    assert len(ms) == pytest.approx(cfg.rate_hz * 250.0, abs=2)
    ids = np.array([m.anchor_id for m in ms])
    assert np.all(np.diff(ids) % 5 == 1)  # round robin
    true = np.linalg.norm(uwb.anchors_m[ids] - p, axis=1)
    err = np.array([m.range_m for m in ms]) - true
    n_per = len(ms) / 5
    for a in range(5):
        e = err[ids == a]
        assert e.mean() == pytest.approx(uwb.true_biases_m[a], abs=5 * cfg.sigma_m / math.sqrt(n_per))
        assert e.std() == pytest.approx(cfg.sigma_m, rel=5 / math.sqrt(2 * n_per))
    assert not any(m.nlos for m in ms)
    assert all(m.sigma_m == cfg.sigma_m for m in ms)


def test_uwb_dropout_and_outlier_rates() -> None:
    cfg = UwbConfig(dropout_prob=0.1, outlier_prob=0.05, latency_s=0.0, latency_jitter_s=0.0, rate_hz=50.0)
    uwb = UwbRanging(cfg, np.random.default_rng(8))
    p = np.array([5.0, 5.0, 8.0])
    slots = int(cfg.rate_hz * 400.0)
    ms = _collect(uwb, p, 400.0)
    n = len(ms)
    assert n / slots == pytest.approx(1 - cfg.dropout_prob, abs=4 * math.sqrt(0.09 / slots))
    ids = np.array([m.anchor_id for m in ms])
    err = np.array([m.range_m for m in ms]) - np.linalg.norm(uwb.anchors_m[ids] - p, axis=1)
    gross = np.abs(err - uwb.true_biases_m[ids]) > 0.9
    assert gross.mean() == pytest.approx(cfg.outlier_prob, abs=4 * math.sqrt(0.05 * 0.95 / n))
    assert np.abs(err[gross]).max() <= cfg.outlier_max_m + 0.5


def test_uwb_max_range() -> None:
    cfg = UwbConfig(max_range_m=20.0, dropout_prob=0.0, latency_s=0.0, latency_jitter_s=0.0)
    uwb = UwbRanging(cfg, np.random.default_rng(9))
    p = np.array([1.0, 1.0, 2.0])  # only A1 within 20 m
    ms = _collect(uwb, p, 10.0)
    assert {m.anchor_id for m in ms} == {0}
    assert uwb.anchors_in_reach(p) == 1
    assert uwb.anchors_in_reach(np.array([500.0, 0.0, 0.0])) == 0


def test_uwb_latency_delays_arrival() -> None:
    cfg = UwbConfig(latency_s=0.1, latency_jitter_s=0.02, dropout_prob=0.0)
    uwb = UwbRanging(cfg, np.random.default_rng(10))
    out = []
    for k in range(1001):
        t = k * 0.01
        for m in uwb.measure(t, np.array([10.0, 0.0, 5.0])):
            out.append((t, m))
    delays = np.array([m.t_arrival - m.t for _, m in out])
    assert delays.min() >= 0.1 - 1e-12 and delays.max() <= 0.12 + 1e-12
    assert delays.mean() == pytest.approx(0.11, abs=0.003)
    # Each range is handed over at the first call at or after its arrival, never before.
    assert all(m.t_arrival <= t + 1e-9 and t - m.t_arrival < 0.01 + 1e-9 for t, m in out)
    assert out[0][0] >= 0.1


def _box_scene(centre: np.ndarray, extents: np.ndarray):
    import open3d as o3d
    import trimesh

    box = trimesh.creation.box(extents=extents)
    box.apply_translation(centre)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor(np.asarray(box.vertices, dtype=np.float32)),
        o3d.core.Tensor(np.asarray(box.faces, dtype=np.uint32)),
    )
    return scene


def test_uwb_nlos_bias_is_positive_only_when_blocked() -> None:
    tag = np.array([13.0, 6.0, 3.0])
    # A wall between A1 (origin) and the tag, far from the other anchors' lines of sight.
    scene = _box_scene(np.array([6.5, 3.0, 3.0]), np.array([1.0, 1.0, 10.0]))
    cfg = UwbConfig(
        dropout_prob=0.0, nlos_dropout_prob=0.0, outlier_prob=0.0, latency_s=0.0, latency_jitter_s=0.0,
        bias_sigma_m=0.0, nlos_bias_mean_m=0.8,
    )  # fmt: skip
    uwb = UwbRanging(cfg, np.random.default_rng(11), scene=scene)
    los = uwb.line_of_sight(tag)
    assert list(los) == [False, True, True, True, True]
    assert uwb.anchors_in_reach(tag) == 4
    ms = _collect(uwb, tag, 200.0)
    ids = np.array([m.anchor_id for m in ms])
    err = np.array([m.range_m for m in ms]) - np.linalg.norm(uwb.anchors_m[ids] - tag, axis=1)
    blocked = ids == 0
    assert all(m.nlos for m in ms if m.anchor_id == 0) and not any(m.nlos for m in ms if m.anchor_id != 0)
    n_b = blocked.sum()
    assert err[blocked].mean() == pytest.approx(
        0.8, abs=5 * math.hypot(0.8, cfg.nlos_sigma_m) / math.sqrt(n_b)
    )
    assert np.median(err[blocked]) > 0.3  # exponential: median 0.55 m
    assert abs(err[~blocked].mean()) < 5 * cfg.sigma_m / math.sqrt((~blocked).sum())
    # Without a scene nothing is ever blocked.
    assert UwbRanging(cfg, np.random.default_rng(12)).anchors_in_reach(tag) == 5


def test_uwb_all_schedule_ranges_every_anchor_each_slot() -> None:
    cfg = UwbConfig(schedule="all", rate_hz=10.0, dropout_prob=0.0, latency_s=0.0, latency_jitter_s=0.0)
    uwb = UwbRanging(cfg, np.random.default_rng(13))
    ms = _collect(uwb, np.array([10.0, 2.0, 5.0]), 1.0)
    assert len(ms) == 5 * 11  # slots at 0.0, 0.1, ..., 1.0
    assert {m.anchor_id for m in ms[:5]} == set(range(5))
