"""Error-state EKF on synthetic flights: analytic helices around a virtual tower, sensed by the project's
IMU and UWB models, scored against the analytic truth (position RMSE, NEES, gating, delays, initialisation,
bias estimation)."""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
import pytest
from scipy import stats
from scipy.spatial.transform import Rotation

from aerial_common.frames import yaw_of
from flightsim.estimation.config import EskfConfig, NotInitialisedError
from flightsim.estimation.discretise import discretise_series, discretise_van_loan, exp_so3
from flightsim.estimation.eskf import Eskf
from flightsim.estimation.state import BA_, BG_, TH_, V_
from flightsim.interfaces import BodyState, ImuSample, RangeMeasurement
from flightsim.sensors.imu import Imu, ImuConfig
from flightsim.sensors.uwb import UwbConfig, UwbRanging

G = 9.81
DT = 0.01
TOWER_XY = (13.0, 1.5)


# ------------------------------------------------------------------------------------------- truth
def _ramp(tau: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Quintic smoothstep s, its integral S and its derivative ds on clipped tau."""
    u = np.clip(tau, 0.0, 1.0)
    inside = (tau > 0.0) & (tau < 1.0)
    s = 10 * u**3 - 15 * u**4 + 6 * u**5
    big_s = 2.5 * u**4 - 3 * u**5 + u**6
    ds = np.where(inside, 30 * u**2 - 60 * u**3 + 30 * u**4, 0.0)
    return s, big_s, ds


@dataclass(frozen=True)
class Helix:
    """Rest (hover or on the ground) for t_static, then a smooth ramp up to a climbing circle around the
    tower, yaw facing the tower axis. Attitude follows the thrust direction of a multirotor."""

    radius_m: float = 8.0
    z0_m: float = 5.0
    speed_mps: float = 1.5
    climb_mps: float = 0.2
    t_static_s: float = 2.0
    t_ramp_s: float = 4.0
    theta0_rad: float = -math.pi / 2

    def _kinematics(self, t: np.ndarray) -> tuple[np.ndarray, ...]:
        w = self.speed_mps / self.radius_m
        tau = (t - self.t_static_s) / self.t_ramp_s
        s, big_s, ds = _ramp(tau)
        lin = self.t_ramp_s * big_s + np.maximum(0.0, t - self.t_static_s - self.t_ramp_s)
        th = self.theta0_rad + w * lin
        thd = w * s
        thdd = w * ds / self.t_ramp_s
        c, sn = np.cos(th), np.sin(th)
        r = self.radius_m
        p = np.column_stack([TOWER_XY[0] + r * c, TOWER_XY[1] + r * sn, self.z0_m + self.climb_mps * lin])
        v = np.column_stack([-r * thd * sn, r * thd * c, self.climb_mps * s])
        a = np.column_stack(
            [r * (-thdd * sn - thd**2 * c), r * (thdd * c - thd**2 * sn), self.climb_mps * ds / self.t_ramp_s]
        )
        return p, v, a, th + math.pi

    def _rotation(self, t: np.ndarray) -> np.ndarray:
        _, _, a, yaw = self._kinematics(t)
        zb = a + np.array([0.0, 0.0, G])
        zb /= np.linalg.norm(zb, axis=1, keepdims=True)
        xc = np.column_stack([np.cos(yaw), np.sin(yaw), np.zeros_like(yaw)])
        yb = np.cross(zb, xc)
        yb /= np.linalg.norm(yb, axis=1, keepdims=True)
        return np.stack([np.cross(yb, zb), yb, zb], axis=2)  # columns: body axes in the site frame

    def states(self, duration_s: float) -> list[BodyState]:
        t = np.arange(int(round(duration_s / DT))) * DT
        p, v, a, _ = self._kinematics(t)
        rot = self._rotation(t)
        h = 1e-4  # ω_b = vee(R(t−h)ᵀ R(t+h)) / 2h, accurate to O(h²)
        m = np.einsum("nji,njk->nik", self._rotation(t - h), self._rotation(t + h))
        omega = np.column_stack([m[:, 2, 1] - m[:, 1, 2], m[:, 0, 2] - m[:, 2, 0], m[:, 1, 0] - m[:, 0, 1]])
        omega /= 4.0 * h
        return [
            BodyState(t=float(t[k]), position_m=p[k], velocity_mps=v[k], world_from_body=rot[k],
                      omega_body_radps=omega[k], acceleration_mps2=a[k])
            for k in range(len(t))
        ]  # fmt: skip


_TRUTH_CACHE: dict[tuple[Helix, float], list[BodyState]] = {}


def truth(helix: Helix, duration_s: float) -> list[BodyState]:
    key = (helix, duration_s)
    if key not in _TRUTH_CACHE:
        _TRUTH_CACHE[key] = helix.states(duration_s)
    return _TRUTH_CACHE[key]


@dataclass
class Run:
    t: np.ndarray
    err_m: np.ndarray  # (N, 3) estimate − truth, from initialisation on
    nees: np.ndarray  # position NEES per step
    est: Eskf
    imu: Imu
    uwb: UwbRanging
    fused: list[tuple[RangeMeasurement, bool]]
    last_truth: BodyState

    def rmse(self, after_s: float = 5.0) -> float:
        sel = self.t >= after_s
        return float(np.sqrt(np.mean(np.sum(self.err_m[sel] ** 2, axis=1))))


def fly(
    seed: int,
    duration_s: float = 30.0,
    helix: Helix = Helix(),
    uwb_cfg: UwbConfig | None = None,
    eskf_cfg: EskfConfig | None = None,
    scene: object | None = None,
    yaw_error_rad: float = 0.03,
) -> Run:
    rng = np.random.default_rng(seed)
    states = truth(helix, duration_s)
    imu = Imu(ImuConfig(), rng)
    uwb_cfg = uwb_cfg or UwbConfig()
    uwb = UwbRanging(uwb_cfg, rng, scene)
    yaw0 = yaw_of(states[0].world_from_body) + yaw_error_rad
    est = Eskf(eskf_cfg or EskfConfig(), uwb_cfg.anchors_m, initial_yaw_rad=yaw0)
    ts, errs, nees, fused = [], [], [], []
    for st in states:
        est.propagate(imu.measure(st))
        for m in uwb.measure(st.t, st.position_m):
            fused.append((m, est.update_range(m)))
        if est.is_initialised:
            e = est.estimate()
            d = e.position_m - st.position_m
            ts.append(st.t)
            errs.append(d)
            nees.append(float(d @ np.linalg.solve(e.covariance[:3, :3], d)))
    return Run(np.array(ts), np.array(errs), np.array(nees), est, imu, uwb, fused, states[-1])


# --------------------------------------------------------------------------------------- pieces
def test_exp_so3_matches_scipy() -> None:
    rng = np.random.default_rng(0)
    for phi in [*rng.normal(0, 1.0, (5, 3)), np.array([1e-9, -2e-9, 0.0]), np.zeros(3)]:
        np.testing.assert_allclose(exp_so3(*phi), Rotation.from_rotvec(phi).as_matrix(), atol=1e-12)


def test_series_discretisation_matches_van_loan() -> None:
    cfg = EskfConfig()
    est = Eskf(cfg, UwbConfig().anchors_m)
    f = est._f.copy()
    rot = Rotation.from_euler("ZYX", [0.7, 0.1, -0.05]).as_matrix()
    acc = np.array([0.3, -0.2, 9.9])
    w = np.array([0.05, -0.1, 0.3])
    skew = lambda v: np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])  # noqa: E731
    f[V_, TH_] = -rot @ skew(acc)
    f[V_, BA_] = -rot
    f[TH_, TH_] = -skew(w)
    phi_s, qd_s = discretise_series(f, est._q, DT)
    phi_e, qd_e = discretise_van_loan(f, est._q, DT)
    # Both series are truncated after the dt² (Φ) and dt³ (Q_d) terms; the rest is ~|F dt| smaller again.
    assert np.max(np.abs(phi_s - phi_e)) < 1e-5
    scale = np.sqrt(np.outer(np.diag(qd_e), np.diag(qd_e)))  # compare each entry with its correlation scale
    assert np.max(np.abs(qd_s - qd_e) / scale) < 5e-4
    np.testing.assert_allclose(np.diag(qd_s), np.diag(qd_e), rtol=5e-4)


def test_estimate_before_initialisation_raises() -> None:
    est = Eskf(EskfConfig(), UwbConfig().anchors_m)
    assert not est.is_initialised
    with pytest.raises(NotInitialisedError):
        est.estimate()


# ------------------------------------------------------------------------------- whole flights
def test_line_of_sight_accuracy_and_nees_consistency() -> None:
    """Monte-Carlo over 4 seeds. For M runs the average of M position NEES values at one instant is
    χ²(3M)/M distributed; its two-sided 95 % interval for M = 4 is [1.10, 5.84]. The mean over time of such
    averages has no larger a spread than one instant's, so it must lie in that interval too."""
    m_runs = 4
    runs = [fly(seed) for seed in range(m_runs)]
    for r in runs:
        assert r.rmse() <= 0.10
    lo = stats.chi2.ppf(0.025, 3 * m_runs) / m_runs
    hi = stats.chi2.ppf(0.975, 3 * m_runs) / m_runs
    mean_nees = float(np.mean([r.nees[r.t >= 5.0].mean() for r in runs]))
    assert lo <= mean_nees <= hi, (lo, mean_nees, hi)


def test_noisier_ranges_still_within_ten_centimetres() -> None:
    r = fly(10, uwb_cfg=UwbConfig(sigma_m=0.1))
    assert r.rmse() <= 0.10


def _cylinder_scene(radius_m: float = 2.25, height_m: float = 60.0):
    import open3d as o3d
    import trimesh

    mesh = trimesh.creation.cylinder(radius=radius_m, height=height_m, sections=48)
    mesh.apply_translation([TOWER_XY[0], TOWER_XY[1], 0.5 * height_m])
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor(np.asarray(mesh.vertices, dtype=np.float32)),
        o3d.core.Tensor(np.asarray(mesh.faces, dtype=np.uint32)),
    )
    return scene


def test_nlos_behind_a_tower_is_gated() -> None:
    r = fly(3, duration_s=40.0, scene=_cylinder_scene(), uwb_cfg=UwbConfig(outlier_prob=0.0))
    nlos = [(m, ok) for m, ok in r.fused if m.nlos and m.t > 5.0]
    los = [(m, ok) for m, ok in r.fused if not m.nlos and m.t > 5.0]
    assert len(nlos) > 50  # the circle takes the tag behind the tower for some anchors
    rejected_nlos = sum(not ok for _, ok in nlos) / len(nlos)
    rejected_los = sum(not ok for _, ok in los) / len(los)
    assert rejected_nlos > 0.6
    assert rejected_los < 0.05
    assert r.rmse() <= 0.20


def test_gross_outliers_are_rejected() -> None:
    r = fly(4, uwb_cfg=UwbConfig(outlier_prob=0.08, outlier_min_m=1.0))
    states = {round(s.t / DT): s for s in truth(Helix(), 30.0)}
    gross = []
    for m, ok in r.fused:
        true_range = np.linalg.norm(states[round(m.t / DT)].position_m - r.uwb.anchors_m[m.anchor_id])
        if abs(m.range_m - true_range) > 0.9 and m.t > 5.0:
            gross.append(ok)
    assert len(gross) > 20
    assert not any(gross)
    assert r.est.rejected_count >= len(gross)
    assert r.rmse() <= 0.10


def test_delayed_ranges_are_fused_at_their_measurement_time() -> None:
    # No jitter, so the three runs draw the same noise and differ only in the delay and its handling.
    prompt = fly(5, uwb_cfg=UwbConfig(latency_s=0.0, latency_jitter_s=0.0))
    late = UwbConfig(latency_s=0.15, latency_jitter_s=0.0)
    handled = fly(5, uwb_cfg=late)
    naive = fly(5, uwb_cfg=late, eskf_cfg=EskfConfig(handle_delay=False))
    assert handled.rmse() <= 1.15 * prompt.rmse() + 0.005
    assert naive.rmse() > 2.0 * handled.rmse()
    assert handled.est.stats.carried_steps > 0
    exact = fly(5, uwb_cfg=late, eskf_cfg=EskfConfig(delayed_update="repropagate"))
    assert exact.est.stats.repropagated_steps > 0 and exact.est.stats.carried_steps == 0
    assert abs(handled.rmse() - exact.rmse()) < 0.002


def test_jittered_out_of_order_ranges() -> None:
    r = fly(6, uwb_cfg=UwbConfig(rate_hz=40.0, latency_s=0.05, latency_jitter_s=0.06))
    arrival_t = [m.t for m, _ in r.fused]
    assert any(b < a for a, b in zip(arrival_t, arrival_t[1:]))  # some did arrive out of order
    assert r.rmse() <= 0.10


def _late_and_on_time(mode: str, max_delay_s: float) -> tuple[Eskf, Eskf]:
    """The same IMU samples and ranges fused on time by one filter and, by another, each range delayed by
    up to `max_delay_s` (so out of order), with `delayed_update = mode`; both compared at the same time."""
    states = truth(Helix(), 12.0)
    rng = np.random.default_rng(17)
    imu, uwb_cfg = Imu(ImuConfig(), rng), UwbConfig(latency_s=0.0, latency_jitter_s=0.0)
    uwb = UwbRanging(uwb_cfg, rng)
    samples = [imu.measure(st) for st in states]
    ranges = [uwb.measure(st.t, st.position_m) for st in states]
    delays = np.random.default_rng(18).uniform(0.0, max_delay_s, sum(len(r) for r in ranges))
    yaw0 = yaw_of(states[0].world_from_body)
    on_time = Eskf(EskfConfig(), uwb_cfg.anchors_m, initial_yaw_rad=yaw0)
    late = Eskf(EskfConfig(delayed_update=mode), uwb_cfg.anchors_m, initial_yaw_rad=yaw0)
    pending: list[tuple[float, RangeMeasurement]] = []
    n = 0
    for sample, due in zip(samples, ranges):
        on_time.propagate(sample)
        late.propagate(sample)
        for m in due:
            on_time.update_range(m)
            delay = delays[n] if m.t > 3.0 else 0.0  # the initialiser takes the first ranges as they come
            pending.append((m.t + delay, m))
            n += 1
        pending.sort(key=lambda p: p[0])
        while pending and pending[0][0] <= sample.t + 1e-9:
            late.update_range(pending.pop(0)[1])
    for _, m in pending:  # the stragglers, then compare at the same time
        late.update_range(m)
    assert late.stats.accepted == on_time.stats.accepted  # the same gate decisions
    return on_time, late


def test_late_out_of_order_ranges_give_the_on_time_result() -> None:
    """The buffer's contract: a range fused late, into the past, with the later ranges replayed over the
    re-propagated states, leaves the filter where fusing everything on time would have."""
    on_time, late = _late_and_on_time("repropagate", 0.3)
    a, b = on_time.estimate(), late.estimate()
    assert late.stats.repropagated_steps > 100
    np.testing.assert_allclose(b.position_m, a.position_m, atol=1e-9)
    np.testing.assert_allclose(b.velocity_mps, a.velocity_mps, atol=1e-9)
    np.testing.assert_allclose(b.covariance, a.covariance, atol=1e-12)


@pytest.mark.parametrize("max_delay_s", [0.05, 0.3])
def test_carried_corrections_give_the_on_time_result_to_first_order(max_delay_s: float) -> None:
    """The default: the late correction carried through the stored Φ's, across the later updates, with no
    re-propagation. It equals the on-time result up to the re-linearisation of Φ (second order in the
    correction): sub-millimetre, and the σ's within 1 %. Carried without rewriting the later updates' records
    (Φ's only), the 0.3 s case ends 6 mm and 5 % (σ) off: these tolerances tell the two apart."""
    on_time, late = _late_and_on_time("carry", max_delay_s)
    a, b = on_time.estimate(), late.estimate()
    assert late.stats.carried_steps > 100 and late.stats.repropagated_steps == 0
    np.testing.assert_allclose(b.position_m, a.position_m, atol=5e-4)
    np.testing.assert_allclose(b.velocity_mps, a.velocity_mps, atol=5e-4)
    sig_a, sig_b = np.sqrt(np.diag(a.covariance)), np.sqrt(np.diag(b.covariance))
    np.testing.assert_allclose(sig_b, sig_a, rtol=0.01)
    corr = b.covariance / np.outer(sig_b, sig_b) - a.covariance / np.outer(sig_a, sig_a)
    assert np.abs(corr).max() < 0.01


def test_ranges_older_than_the_buffer_are_dropped() -> None:
    r = fly(7, duration_s=8.0)
    est = r.est
    now = est.estimate().t
    old = RangeMeasurement(t=now - 2.0, t_arrival=now, anchor_id=0, range_m=10.0, sigma_m=0.05)
    assert est.update_range(old) is False
    assert est.stats.stale == 1


# ------------------------------------------------------------------------------------ initialisation
def test_initialises_above_the_anchor_plane_without_a_height_prior() -> None:
    """Hovering 0.5 m above the anchors' plane the ranges barely tell +z from −z: the fix must not take
    the mirror solution below the plane."""
    helix = Helix(z0_m=0.5, climb_mps=1.0, t_static_s=2.0, t_ramp_s=5.0, speed_mps=1.0)
    r = fly(8, duration_s=25.0, helix=helix)
    assert r.t[0] <= 1.5
    assert r.err_m[0, 2] + 0.5 >= 0.0  # the estimated height is not below the plane
    assert np.linalg.norm(r.err_m[0, :2]) < 0.3
    assert r.rmse(after_s=12.0) <= 0.10


def test_take_off_from_the_ground_with_nlos() -> None:
    """The closed loop's start: on the ground at z = 0 (on the anchors' plane, where ranges cannot hold the
    vertical), pad height given as a prior, two anchors hidden by the tower; zero-velocity updates until
    the IMU shows the take-off, then a climbing orbit."""
    helix = Helix(z0_m=0.0, climb_mps=1.0, t_static_s=3.0, t_ramp_s=5.0, speed_mps=1.0)
    cfg = EskfConfig(init_height_prior_m=0.0)
    r = fly(8, duration_s=25.0, helix=helix, eskf_cfg=cfg, scene=_cylinder_scene())
    assert any(m.nlos for m, _ in r.fused if m.t < 1.0)
    assert r.t[0] <= 2.0
    assert np.linalg.norm(r.err_m[0]) < 0.2
    on_ground = r.t < 3.0
    assert np.abs(r.err_m[on_ground, 2]).max() < 0.1  # held by the zero-velocity updates
    assert r.est.stats.zero_velocity_updates >= 10 and not r.est._rest.on_ground
    assert np.abs(r.err_m[:, 2]).max() < 0.6  # the weak vertical while climbing out of the plane
    assert r.rmse(after_s=12.0) <= 0.10


def test_zero_velocity_updates_hold_the_height_while_waiting_on_the_ground() -> None:
    helix = Helix(z0_m=0.0, t_static_s=30.0)  # 15 s on the ground, never taking off
    cfg = EskfConfig(init_height_prior_m=0.0)
    held = fly(16, duration_s=15.0, helix=helix, eskf_cfg=cfg)
    no_zupt = replace(cfg, zero_velocity_before_take_off=False, zero_velocity_after_landing=False)
    drift = fly(16, duration_s=15.0, helix=helix, eskf_cfg=no_zupt)
    assert held.est._rest.on_ground and held.est.stats.zero_velocity_updates > 100
    assert np.abs(held.err_m[:, 2]).max() < 0.05
    assert np.abs(drift.err_m[:, 2]).max() > 0.2  # vertical is unobservable from ranges in the plane


def _hop(duration_s: float, height_m: float = 3.0) -> list[BodyState]:
    """On the ground, up to `height_m` (2–6 s), hover, back down (8–12 s), on the ground again; level,
    fixed heading, at a spot with line of sight to every anchor."""
    t = np.arange(int(round(duration_s / DT))) * DT
    move = 4.0

    def profile(tt: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        u = np.clip(tt / move, 0.0, 1.0)
        inside = (tt > 0.0) & (tt < move)
        s = 10 * u**3 - 15 * u**4 + 6 * u**5
        ds = np.where(inside, (30 * u**2 - 60 * u**3 + 30 * u**4) / move, 0.0)
        dds = np.where(inside, (60 * u - 180 * u**2 + 120 * u**3) / move**2, 0.0)
        return s, ds, dds

    (s1, d1, dd1), (s2, d2, dd2) = profile(t - 2.0), profile(t - 8.0)
    z, vz, az = height_m * (s1 - s2), height_m * (d1 - d2), height_m * (dd1 - dd2)
    rot = Rotation.from_euler("z", 0.4).as_matrix()
    out = []
    for k in range(len(t)):
        p, v, a = np.array([5.0, -8.0, z[k]]), np.array([0.0, 0.0, vz[k]]), np.array([0.0, 0.0, az[k]])
        out.append(BodyState(float(t[k]), p, v, rot, np.zeros(3), a))
    return out


def _fly_states(states: list[BodyState], seed: int, cfg: EskfConfig) -> tuple[np.ndarray, Eskf]:
    rng = np.random.default_rng(seed)
    imu, uwb_cfg = Imu(ImuConfig(), rng), UwbConfig()
    uwb = UwbRanging(uwb_cfg, rng)
    est = Eskf(cfg, uwb_cfg.anchors_m, initial_yaw_rad=yaw_of(states[0].world_from_body))
    errs = []
    for st in states:
        est.propagate(imu.measure(st))
        for m in uwb.measure(st.t, st.position_m):
            est.update_range(m)
        errs.append(est.estimate().position_m - st.position_m if est.is_initialised else np.full(3, np.nan))
    return np.array(errs), est


def test_zero_velocity_updates_resume_after_landing() -> None:
    states = _hop(30.0)
    t = np.array([s.t for s in states])
    cfg = EskfConfig(init_height_prior_m=0.0)
    err, est = _fly_states(states, 1, cfg)
    assert est.stats.landings == 1
    assert np.nanmax(np.abs(err[t > 14.0, 2])) < 0.1
    err_off, _ = _fly_states(states, 1, replace(cfg, zero_velocity_after_landing=False))
    assert np.nanmax(np.abs(err_off[t > 14.0, 2])) > 0.5  # on the plane the ranges cannot hold it
    airborne = (t > 2.5) & (t < 11.5)
    assert np.abs(err[airborne]).max() < 0.3  # no zero-velocity update fired during the hover at 3 m


def test_initialises_in_flight_with_velocity() -> None:
    """Start while already circling (the IMU is quiet in a steady turn but its mean rate is not zero): the
    constant-velocity multilateration supplies the velocity; nothing supplies the gyro bias, which the
    filter must then learn from the ranges — slowly, as a steady orbit excites it little."""
    helix = Helix(t_static_s=-10.0)
    r = fly(9, duration_s=40.0, helix=helix)
    assert r.t[0] <= 1.5
    assert np.linalg.norm(r.err_m[0]) < 0.3
    assert r.rmse(after_s=10.0) <= 0.10
    est = r.est.estimate()
    err_v = est.velocity_mps - r.last_truth.velocity_mps
    assert np.linalg.norm(err_v) < 0.1
    err_bg = est.gyro_bias_radps - r.imu.true_biases.gyro_radps
    sigma_bg = np.sqrt(np.diag(est.covariance[BG_, BG_]))
    assert np.all(sigma_bg < 0.5 * ImuConfig().gyro_turn_on_bias_sigma)  # learnt from the prior's 0.0087
    assert np.all(np.abs(err_bg) < 3.0 * sigma_bg)


def test_gate_lockout_recovers() -> None:
    """Knock the filter 1.5 m off: every range is then gated out, which must trigger the covariance
    inflation that lets the ranges back in."""
    helix = Helix()
    states = truth(helix, 30.0)
    rng = np.random.default_rng(15)
    imu, uwb_cfg = Imu(ImuConfig(), rng), UwbConfig()
    uwb = UwbRanging(uwb_cfg, rng)
    est = Eskf(EskfConfig(), uwb_cfg.anchors_m, initial_yaw_rad=yaw_of(states[0].world_from_body))
    errors = {}
    for st in states:
        est.propagate(imu.measure(st))
        if abs(st.t - 10.0) < 1e-9:
            est._buf.x[est._buf.head % est._buf.size, 0:3] += np.array(
                [1.0, -1.0, 0.5]
            )  # white-box: the kidnap
        for m in uwb.measure(st.t, st.position_m):
            est.update_range(m)
        if est.is_initialised:
            errors[round(st.t, 2)] = np.linalg.norm(est.estimate().position_m - st.position_m)
    assert errors[10.05] > 1.0
    assert est.stats.gate_recoveries >= 1
    assert max(v for t, v in errors.items() if t >= 12.0) < 0.2  # back within two seconds


def test_accelerometer_bias_is_learnt() -> None:
    r = fly(11, duration_s=40.0)
    est = r.est.estimate()
    true_ba = r.imu.true_biases.accel_mps2
    # At rest only the vertical component is observable; the turns make the horizontal one observable.
    assert np.linalg.norm(est.accel_bias_mps2 - true_ba) < 0.35 * np.linalg.norm(true_ba)
    sigma_ba = np.sqrt(np.diag(est.covariance[BA_, BA_]))
    assert np.all(np.abs(est.accel_bias_mps2 - true_ba) < 4.0 * sigma_ba)
    assert np.all(np.sqrt(np.diag(est.covariance[BG_, BG_])) < 1e-3)


def test_range_biases_are_estimated_when_augmented() -> None:
    uwb_cfg = UwbConfig(bias_sigma_m=0.15)
    cfg = EskfConfig(estimate_range_biases=True, range_bias_sigma_m=0.2)
    r = fly(12, duration_s=60.0, uwb_cfg=uwb_cfg, eskf_cfg=cfg, helix=Helix(climb_mps=0.3))
    true_b = r.uwb.true_biases_m
    est_b = r.est.range_biases_m()
    assert np.sqrt(np.mean((est_b - true_b) ** 2)) < 0.5 * np.sqrt(np.mean(true_b**2))
    plain = fly(12, duration_s=60.0, uwb_cfg=uwb_cfg, helix=Helix(climb_mps=0.3))
    assert r.rmse() < plain.rmse()


def test_update_returns_false_for_unknown_anchor() -> None:
    r = fly(13, duration_s=6.0)
    now = r.est.estimate().t
    assert not r.est.update_range(RangeMeasurement(now, now, 99, 5.0, 0.05))


def test_duplicate_imu_sample_is_ignored() -> None:
    r = fly(14, duration_s=6.0)
    before = r.est.estimate()
    r.est.propagate(ImuSample(before.t, np.zeros(3), np.array([0.0, 0.0, G])))
    after = r.est.estimate()
    np.testing.assert_array_equal(before.position_m, after.position_m)


def test_config_helper_copies_imu_noise() -> None:
    from flightsim.estimation.config import with_imu_noise

    imu = replace(ImuConfig(), accel_noise_density=0.01, rate_hz=200.0)
    cfg = with_imu_noise(EskfConfig(), imu)
    assert cfg.accel_noise_density == 0.01 and cfg.imu_rate_hz == 200.0
