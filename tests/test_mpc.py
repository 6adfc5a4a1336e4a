"""Tests of the linear MPC position controller (flightsim.vehicle.mpc) in closed loop with a small test
double.

The double (tests/fixtures/mpc_double.py) is a point mass with first-order attitude and thrust lags, drag and
wind; the controller flies on a NavEstimate built from its state (true values unless a test adds noise).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np
import pytest

from aerial_common.frames import rotation_from_rpy, wrap_angle
from flightsim.interfaces import BodyState, NavEstimate
from flightsim.vehicle.attitude import AttitudeConfig, AttitudeController
from flightsim.vehicle.hexacopter import Hexacopter, VehicleConfig
from flightsim.vehicle.mpc import LinearMpc, MpcConfig, discretise, hover_model
from tests.fixtures.mpc_double import (
    MASS_KG,
    CircleReference,
    DoubleParams,
    G,
    HoldReference,
    PointMassDouble,
)


@dataclass
class Log:
    t: np.ndarray
    position_m: np.ndarray
    reference_m: np.ndarray
    roll_cmd: np.ndarray
    pitch_cmd: np.ndarray
    yaw_cmd: np.ndarray
    thrust_n: np.ndarray
    yaw_rad: np.ndarray


def fly(
    ctrl: LinearMpc,
    double: PointMassDouble,
    ref,
    duration_s: float,
    rng: np.random.Generator | None = None,
    sigma_m: float = 0.0,
    t0: float = 0.0,
) -> Log:
    period = ctrl.period_s
    n = int(round(duration_s / period))
    rows = []
    for i in range(n):
        t = t0 + i * period
        cmd = ctrl.update(t, double.estimate(t, rng, sigma_m), ref)
        rows.append(
            (
                t,
                *double.position_m,
                *ref.sample(t).position_m,
                cmd.roll_rad,
                cmd.pitch_rad,
                cmd.yaw_rad,
                cmd.thrust_n,
                double.yaw_rad,
            )
        )
        double.step(cmd, period)
    a = np.array(rows)
    return Log(a[:, 0], a[:, 1:4], a[:, 4:7], a[:, 7], a[:, 8], a[:, 9], a[:, 10], a[:, 11])


def make_mpc(**overrides) -> LinearMpc:
    return LinearMpc(dataclasses.replace(MpcConfig(), **overrides), MASS_KG, G)


def site_error(log: Log) -> np.ndarray:
    return np.linalg.norm(log.position_m - log.reference_m, axis=1)


# --------------------------------------------------------------------------------------- model and signs
@pytest.mark.parametrize("yaw", [0.0, math.pi / 2, -2.3])
def test_linear_model_matches_nonlinear_double_at_small_angles(yaw: float) -> None:
    cfg = MpcConfig()
    a, b, _ = hover_model(cfg, G)
    roll, pitch = 0.01, -0.02
    double = PointMassDouble(roll_rad=roll, pitch_rad=pitch, yaw_rad=yaw)
    accel_site = double.acceleration()
    heading_from_site = rotation_from_rpy(0.0, 0.0, yaw).T
    x = np.zeros(8)
    x[6:8] = roll, pitch
    accel_model = (a @ x)[3:6]
    # The double's thrust stays m·g, so its vertical acceleration is second order; the model's is zero.
    np.testing.assert_allclose(accel_model, heading_from_site @ accel_site, atol=3e-3)
    # Site-frame small-angle form stated in the module docstring.
    expect_x = G * (math.cos(yaw) * pitch + math.sin(yaw) * roll)
    expect_y = G * (math.sin(yaw) * pitch - math.cos(yaw) * roll)
    np.testing.assert_allclose(accel_site[:2], [expect_x, expect_y], atol=3e-3)
    # Attitude channels: static gain and time constant.
    np.testing.assert_allclose(-b[6, 0] / a[6, 6], cfg.roll_gain)
    np.testing.assert_allclose(-1.0 / a[7, 7], cfg.pitch_tau_s)


def test_discretisation_matches_scipy_cont2discrete() -> None:
    from scipy.signal import cont2discrete

    cfg = dataclasses.replace(MpcConfig(), drag_per_s=(0.1, 0.2, 0.3))
    a, b, _ = hover_model(cfg, G)
    ad, bd = discretise(a, b, cfg.dt_s)
    ad_ref, bd_ref, *_ = cont2discrete((a, b, np.eye(8), np.zeros((8, 3))), cfg.dt_s, method="zoh")
    np.testing.assert_allclose(ad, ad_ref, atol=1e-12)
    np.testing.assert_allclose(bd, bd_ref, atol=1e-12)


@pytest.mark.parametrize("yaw", [0.0, math.pi / 2])
def test_positive_x_error_tilts_thrust_towards_positive_x(yaw: float) -> None:
    ctrl = make_mpc()
    double = PointMassDouble(position_m=np.array([0.0, 0.0, 5.0]), yaw_rad=yaw)
    cmd = ctrl.update(0.0, double.estimate(0.0), HoldReference((1.0, 0.0, 5.0), yaw_rad=yaw))
    thrust_dir = rotation_from_rpy(cmd.roll_rad, cmd.pitch_rad, cmd.yaw_rad)[:, 2]
    assert thrust_dir[0] > 0.05
    assert abs(thrust_dir[1]) < 1e-6
    if yaw == 0.0:
        assert cmd.pitch_rad > 0.05 and abs(cmd.roll_rad) < 1e-6  # nose down accelerates +x
    else:
        assert cmd.roll_rad > 0.05 and abs(cmd.pitch_rad) < 1e-6  # body −y is site +x: roll right


# --------------------------------------------------------------------------------------- closed loop
def test_hover_holds_set_point_with_noisy_estimate() -> None:
    rng = np.random.default_rng(3)
    ctrl = make_mpc()
    double = PointMassDouble(position_m=np.array([4.0, -2.0, 8.0]))
    log = fly(ctrl, double, HoldReference((4.0, -2.0, 8.0)), 8.0, rng, sigma_m=0.01)
    assert site_error(log).max() < 0.03
    assert abs(np.mean(log.thrust_n) - MASS_KG * G) < 0.05
    assert ctrl.stats.fallbacks == 0


def test_position_step_converges_without_large_overshoot() -> None:
    ctrl = make_mpc()
    double = PointMassDouble(position_m=np.array([0.0, 0.0, 5.0]))
    target = np.array([1.0, -1.0, 6.0])
    log = fly(ctrl, double, HoldReference(tuple(target)), 6.0)
    progress = (
        (log.position_m - [0.0, 0.0, 5.0]) @ (target - [0.0, 0.0, 5.0]) / np.sum((target - [0, 0, 5]) ** 2)
    )
    assert progress.max() < 1.05  # overshoot below 5 % along the step
    err = site_error(log)
    assert err[log.t > 3.5].max() < 0.05
    assert err[-1] < 0.005


@pytest.mark.parametrize("attitude_gain_error", [False, True])
def test_constant_wind_leaves_no_offset_with_observer(attitude_gain_error: bool) -> None:
    wind_n = (5.0, -3.0, 1.0)
    params = DoubleParams(wind_force_n=wind_n)
    if attitude_gain_error:  # the attitude loop is 20 % off the model: the attitude disturbances absorb it
        params = dataclasses.replace(params, roll_gain=0.9, pitch_gain=0.62, roll_tau_s=0.3)
    ctrl = make_mpc()
    double = PointMassDouble(params, position_m=np.array([0.0, 0.0, 5.0]))
    log = fly(ctrl, double, HoldReference((0.0, 0.0, 5.0)), 12.0)
    assert site_error(log)[log.t > 8.0].max() < 0.01
    # The external-acceleration estimate is the wind force over the mass, up to the tilt nonlinearity
    # the linear model folds into it (tan θ ≈ θ, a few per cent at these tilts).
    np.testing.assert_allclose(ctrl.disturbance_site_mps2, np.array(wind_n) / MASS_KG, rtol=0.05, atol=0.02)


def test_constant_wind_leaves_an_offset_without_observer() -> None:
    ctrl = make_mpc(use_disturbance_observer=False)
    double = PointMassDouble(
        DoubleParams(wind_force_n=(5.0, -3.0, 1.0)), position_m=np.array([0.0, 0.0, 5.0])
    )
    log = fly(ctrl, double, HoldReference((0.0, 0.0, 5.0)), 12.0)
    offset = log.position_m[-1] - log.reference_m[-1]
    assert abs(offset[0]) > 0.2 and offset[0] > 0.0  # pushed downwind
    assert np.ptp(log.position_m[log.t > 8.0, 0]) < 0.01  # a steady offset, not a transient
    np.testing.assert_array_equal(ctrl.disturbance_site_mps2, 0.0)


def test_constraints_respected_on_a_20_m_step() -> None:
    ctrl = make_mpc()
    double = PointMassDouble(position_m=np.array([0.0, 0.0, 5.0]), yaw_rad=0.4)
    log = fly(ctrl, double, HoldReference((20.0, 0.0, 5.0), yaw_rad=0.4), 14.0)
    lim = ctrl.cfg.max_tilt_rad
    assert np.abs(log.roll_cmd).max() <= lim + 1e-9
    assert np.abs(log.pitch_cmd).max() <= lim + 1e-9
    assert np.hypot(log.roll_cmd, log.pitch_cmd).max() > 0.9 * lim  # the bound was active
    lo, hi = ctrl.thrust_limits_n
    assert lo - 1e-9 <= log.thrust_n.min() and log.thrust_n.max() <= hi + 1e-9
    err = site_error(log)
    assert err[-1] < 0.02
    assert log.position_m[:, 0].max() < 20.0 + 0.5
    assert ctrl.stats.fallbacks == 0


def _circle_rmse(params: DoubleParams, laps: float) -> tuple[float, LinearMpc]:
    ref = CircleReference()
    ctrl = make_mpc()
    start = ref.sample(0.0)
    double = PointMassDouble(params, position_m=start.position_m.copy(), yaw_rad=start.yaw_rad)
    duration = laps * 2.0 * math.pi * ref.radius_m / ref.speed_mps
    log = fly(ctrl, double, ref, duration)
    err = site_error(log)[log.t > 5.0]
    return float(np.sqrt(np.mean(err**2))), ctrl


def test_tracks_a_9_m_circle_at_1_mps_in_calm() -> None:
    rmse, ctrl = _circle_rmse(DoubleParams(), laps=1.0)
    assert rmse < 0.02
    assert ctrl.stats.fallbacks == 0


def test_tracks_the_circle_with_a_mismatched_attitude_loop_in_wind() -> None:
    # The heading turns by 180°, so the site-frame wind estimate must not turn with the body.
    params = DoubleParams(roll_tau_s=0.32, pitch_tau_s=0.2, roll_gain=0.85, wind_force_n=(4.0, 2.0, 0.0))
    rmse, _ = _circle_rmse(params, laps=0.5)
    assert rmse < 0.1


# --------------------------------------------------------------------------------------- fallback
def test_lqr_fallback_when_osqp_stops_after_one_iteration() -> None:
    ctrl = make_mpc(osqp_max_iter=1, accept_inaccurate=False)
    double = PointMassDouble(position_m=np.array([0.0, 0.0, 5.0]))
    log = fly(ctrl, double, HoldReference((1.0, 1.0, 5.5)), 8.0)
    assert ctrl.stats.fallbacks > 0.5 * ctrl.stats.updates
    assert site_error(log)[-1] < 0.01
    assert np.abs(log.pitch_cmd).max() <= ctrl.cfg.max_tilt_rad + 1e-9


def test_lqr_fallback_alone_stabilises(monkeypatch: pytest.MonkeyPatch) -> None:
    ctrl = make_mpc()
    real_solve = ctrl._qp.solve

    def failing_solve(raise_error: bool = False):
        res = real_solve(raise_error=raise_error)
        res.info.status_val = int(osqp_status("OSQP_MAX_ITER_REACHED"))
        return res

    monkeypatch.setattr(ctrl._qp, "solve", failing_solve)
    double = PointMassDouble(DoubleParams(wind_force_n=(2.0, 0.0, 0.0)), position_m=np.array([0.0, 0.0, 5.0]))
    log = fly(ctrl, double, HoldReference((2.0, -1.0, 5.0)), 10.0)
    assert ctrl.stats.fallbacks == ctrl.stats.updates
    assert site_error(log)[-1] < 0.01  # same targets and observer: offset-free too
    assert np.abs(log.roll_cmd).max() <= ctrl.cfg.max_tilt_rad + 1e-9


def osqp_status(name: str):
    import osqp

    return getattr(osqp.SolverStatus, name)


# --------------------------------------------------------------------------------------- yaw, rate, config
def test_yaw_command_wraps_the_short_way_and_is_rate_limited() -> None:
    ctrl = make_mpc(max_yaw_rate_radps=0.5)
    start, goal = math.radians(170.0), math.radians(-170.0)
    double = PointMassDouble(position_m=np.array([0.0, 0.0, 5.0]), yaw_rad=start)
    log = fly(ctrl, double, HoldReference((0.0, 0.0, 5.0), yaw_rad=goal), 3.0)
    steps = wrap_angle(np.diff(np.concatenate([[start], log.yaw_cmd])))
    assert np.all(steps >= -1e-12)  # through ±180°, not back through 0
    assert np.abs(steps).max() <= 0.5 * ctrl.period_s + 1e-12
    assert abs(wrap_angle(log.yaw_cmd[-1] - goal)) < 1e-9
    assert abs(wrap_angle(double.yaw_rad - goal)) < 0.01
    assert site_error(log).max() < 1e-3  # the turn does not disturb the position


def test_faster_calls_return_the_held_command() -> None:
    ctrl = make_mpc(rate_hz=50.0)
    double = PointMassDouble(position_m=np.array([0.0, 0.0, 5.0]))
    ref = HoldReference((0.5, 0.0, 5.0))
    cmds = [ctrl.update(i * 0.005, double.estimate(i * 0.005), ref) for i in range(40)]
    assert ctrl.stats.updates == 10
    assert cmds[1] is cmds[0] and cmds[4] is not cmds[0]


def test_config_is_strict_and_cross_checked() -> None:
    from aerial_common.config import from_dict
    from aerial_common.errors import ConfigError

    cfg = from_dict({"horizon_steps": 15, "r_delta": [80.0, 80.0, 1.0]}, MpcConfig)
    assert cfg.horizon_steps == 15 and cfg.r_delta == (80.0, 80.0, 1.0)
    with pytest.raises(ConfigError, match="q_position"):
        from_dict({"q_position": [1.0, 2.0]}, MpcConfig)
    with pytest.raises(ConfigError, match="unknown key"):
        from_dict({"horizon": 20}, MpcConfig)
    with pytest.raises(ConfigError, match="max_thrust_to_weight"):
        from_dict({"max_thrust_to_weight": 1.05, "max_tilt_rad": 0.5}, MpcConfig)
    with pytest.raises(ValueError, match="max thrust"):
        LinearMpc(MpcConfig(), MASS_KG, G, max_thrust_n=MASS_KG * G)


def test_predicted_horizon_respects_bounds_and_reaches_the_target() -> None:
    ctrl = make_mpc()
    double = PointMassDouble(position_m=np.array([0.0, 0.0, 5.0]))
    ctrl.update(0.0, double.estimate(0.0), HoldReference((3.0, 0.0, 5.0)))
    u = ctrl.predicted_inputs()
    assert np.all(u >= ctrl.u_min - 1e-6) and np.all(u <= ctrl.u_max + 1e-6)
    x = ctrl.predicted_states()
    assert x.shape == (ctrl.cfg.horizon_steps, 8)
    assert 0.5 < x[-1, 0] < 3.0 + 0.1 and x[0, 0] < 0.1  # moves towards the target, does not jump


def test_same_inputs_give_bit_identical_commands() -> None:
    runs = []
    for _ in range(2):
        ctrl = make_mpc()
        double = PointMassDouble(DoubleParams(wind_force_n=(2.0, 1.0, 0.0)), position_m=np.zeros(3))
        ref = HoldReference((2.0, -1.0, 1.0), yaw_rad=1.0)
        log = fly(ctrl, double, ref, 3.0, np.random.default_rng(7), sigma_m=0.01)
        runs.append(np.column_stack([log.roll_cmd, log.pitch_cmd, log.yaw_cmd, log.thrust_n]))
    np.testing.assert_array_equal(runs[0], runs[1])


def test_update_rejects_time_going_backwards() -> None:
    ctrl = make_mpc()
    double = PointMassDouble(position_m=np.array([0.0, 0.0, 5.0]))
    ref = HoldReference((0.0, 0.0, 5.0))
    ctrl.update(1.0, double.estimate(1.0), ref)
    with pytest.raises(ValueError, match="backwards"):
        ctrl.update(0.5, double.estimate(0.5), ref)


# ---------------------------------------------------------------------------------------- with the real plant
def test_holds_position_in_wind_with_the_hexacopter_and_attitude_loop() -> None:
    """Extra: the project's hexacopter and attitude controller in place of the double (ground-truth state as
    the estimate). The MPC keeps its attitude model (τ 0.26 s, gain 0.75–0.78) although this attitude loop
    is faster with unit gain: the attitude disturbances absorb the mismatch."""
    vcfg = VehicleConfig()
    plant = Hexacopter(vcfg, BodyState(t=0.0, position_m=np.array([0.0, 0.0, 10.0])))
    att = AttitudeController(AttitudeConfig(), vcfg)
    ctrl = LinearMpc(MpcConfig(), vcfg.total_mass_kg, vcfg.gravity_mps2, max_thrust_n=vcfg.max_thrust_n)
    ref = HoldReference((1.0, 0.0, 10.0), yaw_rad=0.5)
    wind_mps = np.array([8.0, 3.0, 0.0])
    err = []
    for k in range(1000):
        t = k * 0.01
        s = plant.state
        est = NavEstimate(t, s.position_m.copy(), s.velocity_mps.copy(), s.world_from_body.copy(),
                          np.zeros(3), np.zeros(3), np.eye(15) * 1e-4)  # fmt: skip
        rotor_cmd = att.update(ctrl.update(t, est, ref), s.world_from_body, s.omega_body_radps)
        for _ in range(5):
            plant.step(0.002, rotor_cmd, wind_mps)
        err.append(np.linalg.norm(plant.state.position_m - ref.position_m))
    assert max(err[700:]) < 0.01
    assert np.linalg.norm(ctrl.disturbance_site_mps2[:2]) > 1.0  # the wind was felt and estimated
    assert ctrl.stats.fallbacks == 0


def test_fast_euler_extraction_matches_frames() -> None:
    from aerial_common.frames import rpy_from_rotation
    from flightsim.vehicle.mpc import _rpy

    rng = np.random.default_rng(11)
    for roll, pitch, yaw in rng.uniform([-1.0, -1.2, -math.pi], [1.0, 1.2, math.pi], (50, 3)):
        r = rotation_from_rpy(roll, pitch, yaw)
        np.testing.assert_allclose(_rpy(r), rpy_from_rotation(r), atol=1e-12)


def test_reference_tabulated_on_the_loop_grid_matches_direct_sampling() -> None:
    """The simulator hands the MPC its reference tabulated on the loop's tick (flightsim.simulate): at the
    horizon's sample times that must give what evaluating the trajectory gives, after the end too (the
    landing descent), and times off the grid must fall back to evaluation."""
    from flightsim.planning.trajectory import SmoothTrajectory
    from flightsim.simulate import _ShiftedReference

    traj = SmoothTrajectory(
        [0.0, 4.0, 9.0, 12.0],
        [[0.0, 0.0, 0.0], [0.0, 0.0, 5.0], [6.0, 2.0, 6.0], [6.0, 2.0, 6.0]],
        [0.0, 0.0, 1.0, 1.0],
        (1.0, 0.5),
    )
    t0, dt = 3.0, 0.01
    direct = _ShiftedReference(traj, t0, 0.3)
    table = _ShiftedReference(traj, t0, 0.3, grid_s=dt)
    fields = ("position_m", "velocity_mps", "acceleration_mps2", "yaw_rad", "yaw_rate_radps")
    for k in (300, 301, 777, 1200, int((t0 + traj.duration_s) / dt) - 3):  # loop ticks, some past the end
        ts = k * dt + 0.1 * np.arange(21)
        a, b = direct.sample_many(ts), table.sample_many(ts)
        for name in fields:
            np.testing.assert_allclose(getattr(b, name), getattr(a, name), rtol=0.0, atol=1e-9, err_msg=name)
    assert table.sample_many(ts + 0.5 * dt).position_m[0] == pytest.approx(
        direct.sample_many(ts + 0.5 * dt).position_m[0], abs=1e-12
    )
    mid = table.sample_many(np.array([t0 + 5.005]))  # off the grid: evaluated, not the neighbouring row
    assert mid.position_m[0, 2] == pytest.approx(traj.sample(5.005).position_m[2], abs=1e-12)
    assert abs(mid.position_m[0, 2] - traj.sample(5.0).position_m[2]) > 1e-4
