"""Hexacopter plant and attitude loop: hover, free fall, torques, motors, drag, ground, step responses."""

from __future__ import annotations

import math

import numpy as np
import pytest

from aerial_common.config import from_dict
from aerial_common.errors import ConfigError
from flightsim.interfaces import AttitudeCommand, BodyState
from flightsim.vehicle.attitude import (
    AttitudeConfig,
    AttitudeController,
    identify_attitude_response,
    simulate_attitude_step,
)
from flightsim.vehicle.hexacopter import Hexacopter, VehicleConfig, allocation_matrix, hover_rotor_speed

CFG = VehicleConfig()
G = CFG.gravity_mps2
WEIGHT_N = CFG.total_mass_kg * G
CALM = np.zeros(3)


def _plant(
    cfg: VehicleConfig = CFG, z: float = 20.0, rotor: float | None = None, **kw: np.ndarray
) -> Hexacopter:
    w = hover_rotor_speed(cfg) if rotor is None else rotor
    state = BodyState(t=0.0, position_m=np.array([1.0, 2.0, z]), rotor_speed_radps=np.full(6, w), **kw)
    return Hexacopter(cfg, state)


def _rotor_cmd_for(wrench: np.ndarray, cfg: VehicleConfig = CFG) -> np.ndarray:
    """Exact rotor speeds for [thrust, τx, τy, τz] (no saturation) via the allocation pseudo-inverse."""
    u = np.linalg.pinv(allocation_matrix(cfg)) @ wrench
    assert u.min() > 0.0
    return np.sqrt(u)


def test_hover_speed_thrust_and_hold() -> None:
    w_h = hover_rotor_speed(CFG)
    assert w_h == pytest.approx(664.0, abs=1.0)
    wrench = allocation_matrix(CFG) @ np.full(6, w_h**2)
    np.testing.assert_allclose(wrench, [WEIGHT_N, 0.0, 0.0, 0.0], atol=1e-9)
    plant = _plant()
    for _ in range(2500):  # 5 s
        s = plant.step(CFG.dt_s, np.full(6, w_h), CALM)
    assert s.t == pytest.approx(5.0)
    np.testing.assert_allclose(s.position_m, [1.0, 2.0, 20.0], atol=1e-6)
    np.testing.assert_allclose(s.acceleration_mps2, 0.0, atol=1e-6)
    np.testing.assert_allclose(s.world_from_body, np.eye(3), atol=1e-9)


def test_hover_with_payload_needs_more_speed() -> None:
    heavy = VehicleConfig(payload_mass_kg=1.0)
    w_h = hover_rotor_speed(heavy)
    assert w_h == pytest.approx(664.0 * math.sqrt(4.42 / 3.42), rel=1e-3)
    plant = _plant(heavy)
    s = plant.step(0.5, np.full(6, w_h), CALM)
    assert abs(s.position_m[2] - 20.0) < 1e-6


def test_free_fall_with_rotors_off() -> None:
    no_drag = VehicleConfig(body_drag_area_m2=(0.0, 0.0, 0.0))
    plant = _plant(no_drag, z=50.0, rotor=0.0)
    for _ in range(500):  # 1 s
        s = plant.step(no_drag.dt_s, np.zeros(6), CALM)
    np.testing.assert_allclose(s.acceleration_mps2, [0.0, 0.0, -G], atol=1e-9)
    np.testing.assert_allclose(s.velocity_mps, [0.0, 0.0, -G], atol=1e-9)
    assert s.position_m[2] == pytest.approx(50.0 - 0.5 * G, abs=1e-9)  # trapezoid rule: exact here


def test_body_drag_limits_the_fall_speed() -> None:
    plant = _plant(z=2000.0, rotor=0.0)
    s = plant.step(20.0, np.zeros(6), CALM)
    cda_z = CFG.body_drag_area_m2[2]
    v_terminal = math.sqrt(2.0 * WEIGHT_N / (CFG.air_density_kgpm3 * cda_z))
    assert -s.velocity_mps[2] == pytest.approx(v_terminal, rel=1e-3)


@pytest.mark.parametrize("axis", [0, 1, 2])
def test_torque_spins_up_about_the_right_axis(axis: int) -> None:
    torque = np.zeros(3)
    torque[axis] = [0.3, 0.3, 0.1][axis]
    cmd = _rotor_cmd_for(np.concatenate([[WEIGHT_N], torque]))
    plant = _plant(rotor=0.0)
    plant.reset(BodyState(t=0.0, position_m=np.array([0.0, 0.0, 20.0]), rotor_speed_radps=cmd))
    t = 0.05
    s = plant.step(t, cmd, CALM)
    expected = torque / np.asarray(CFG.inertia_kgm2) * t  # J ω̇ = τ, no gyroscopic term about one axis
    np.testing.assert_allclose(s.omega_body_radps, expected, rtol=1e-6, atol=1e-12)


def test_rotor_geometry_and_spin_from_first_principles() -> None:
    # neo11: rotor 0 front-left at 30°, counter-clockwise; the six alternate in spin, 60° apart.
    alloc = allocation_matrix(CFG)
    k_f, k_m, arm = CFG.rotor_thrust_constant, CFG.rotor_moment_constant_m, CFG.arm_length_m
    for i in range(6):
        ang = math.radians(30.0 + 60.0 * i)
        r = arm * np.array([math.cos(ang), math.sin(ang), 0.0])
        force = np.array([0.0, 0.0, k_f])
        ccw = 1.0 if i % 2 == 0 else -1.0
        torque = np.cross(r, force) + np.array([0.0, 0.0, -ccw * k_m * k_f])  # reaction opposes the spin
        np.testing.assert_allclose(alloc[:, i], np.concatenate([[k_f], torque]), atol=1e-15)
    # Speeding up rotor 0 alone: left side up (roll +), nose up (pitch −), clockwise reaction (yaw −).
    w_h = hover_rotor_speed(CFG)
    cmd = np.full(6, w_h)
    cmd[0] += 20.0
    plant = _plant()
    plant.reset(BodyState(t=0.0, position_m=np.array([0.0, 0.0, 20.0]), rotor_speed_radps=cmd))
    w = plant.step(0.02, cmd, CALM).omega_body_radps
    assert w[0] > 0.0 and w[1] < 0.0 and w[2] < 0.0


def test_gyroscopic_coupling_conserves_angular_momentum() -> None:
    plant = _plant(rotor=0.0, omega_body_radps=np.array([1.0, 0.5, 2.0]))
    cfg = plant.cfg
    j = np.asarray(cfg.inertia_kgm2)
    s0 = plant.state
    h0 = s0.world_from_body @ (j * s0.omega_body_radps)
    s = plant.step(0.5, np.zeros(6), CALM)  # no torque: world angular momentum is constant
    h1 = s.world_from_body @ (j * s.omega_body_radps)
    np.testing.assert_allclose(h1, h0, rtol=1e-5)
    np.testing.assert_allclose(s.world_from_body.T @ s.world_from_body, np.eye(3), atol=1e-12)


def test_motor_first_order_response() -> None:
    tau = CFG.motor_time_constant_s
    plant = _plant(rotor=0.0)
    s = plant.step(tau, np.full(6, 800.0), CALM)
    np.testing.assert_allclose(s.rotor_speed_radps, 800.0 * (1.0 - math.exp(-1.0)), rtol=1e-12)
    s = plant.step(2.0 * tau, np.full(6, 800.0), CALM)
    np.testing.assert_allclose(s.rotor_speed_radps, 800.0 * (1.0 - math.exp(-3.0)), rtol=1e-12)


def test_motor_saturation() -> None:
    plant = _plant()
    cmd = np.array([5000.0, 2000.0, 1047.2, -50.0, 0.0, 1e9])
    s = plant.step(0.5, cmd, CALM)
    w_max = CFG.max_rotor_speed_radps
    assert s.rotor_speed_radps.max() <= w_max
    np.testing.assert_allclose(s.rotor_speed_radps[[0, 1, 2, 5]], w_max, rtol=1e-6)
    np.testing.assert_allclose(s.rotor_speed_radps[[3, 4]], 0.0, atol=1e-3)


def test_drag_brings_the_vehicle_to_the_wind_velocity() -> None:
    w_h = hover_rotor_speed(CFG)
    plant = _plant()
    wind = np.array([5.0, -2.0, 0.0])
    s = plant.step(CFG.dt_s, np.full(6, w_h), wind)
    # First step: rotor drag c_D Σω |v_air| plus quadratic body drag, level body, v_air = −wind.
    air = np.linalg.norm(wind)
    c_rotor = CFG.rotor_drag_coefficient * 6 * w_h
    c_body = 0.5 * CFG.air_density_kgpm3 * CFG.body_drag_area_m2[0] * air
    np.testing.assert_allclose(
        s.acceleration_mps2[:2], (c_rotor + c_body) * wind[:2] / CFG.total_mass_kg, rtol=1e-6
    )
    speeds = []
    for _ in range(150):  # 30 s in 0.2 s steps
        s = plant.step(0.2, np.full(6, w_h), wind)
        speeds.append(np.linalg.norm(s.velocity_mps[:2] - wind[:2]))
    assert np.all(np.diff(speeds) <= 1e-12)  # monotone approach, never overshooting the wind
    np.testing.assert_allclose(s.velocity_mps[:2], wind[:2], atol=0.01)
    assert abs(s.position_m[2] - 20.0) < 1e-6


def test_ground_contact_rest_drop_and_take_off() -> None:
    plant = _plant(z=0.0, rotor=0.0)
    for _ in range(500):
        s = plant.step(CFG.dt_s, np.zeros(6), CALM)
        assert s.position_m[2] == 0.0
    assert plant.on_ground
    np.testing.assert_array_equal(s.velocity_mps, 0.0)
    np.testing.assert_array_equal(s.acceleration_mps2, 0.0)  # so an IMU at rest reads +g
    # Dropped from 1 m it lands and stays, never below the ground.
    plant = _plant(z=1.0, rotor=0.0)
    zs = [plant.step(CFG.dt_s, np.zeros(6), CALM).position_m[2] for _ in range(1000)]
    assert min(zs) == 0.0 and zs[-1] == 0.0 and plant.on_ground
    # Thrust of 1.2 × weight lifts it off: z ≈ 0.2 g t² / 2 after the motors spin up.
    w_lift = hover_rotor_speed(CFG) * math.sqrt(1.2)
    plant = _plant(z=0.0, rotor=w_lift)
    s = plant.step(1.0, np.full(6, w_lift), CALM)
    assert not plant.on_ground
    assert s.position_m[2] == pytest.approx(0.5 * 0.2 * G, rel=0.05)


def test_step_rejects_bad_input() -> None:
    plant = _plant()
    with pytest.raises(ValueError):
        plant.step(0.0, np.zeros(6), CALM)
    with pytest.raises(ValueError):
        plant.step(0.01, np.zeros(4), CALM)
    with pytest.raises(ValueError):
        plant.step(0.01, np.full(6, np.nan), CALM)


def test_vehicle_config_validation() -> None:
    cfg = from_dict({"payload_mass_kg": 2.0, "dt_s": 0.001}, VehicleConfig)
    assert cfg.total_mass_kg == pytest.approx(5.42)
    with pytest.raises(ConfigError):
        from_dict({"mass_kg": 15.0}, VehicleConfig)  # cannot lift itself
    with pytest.raises(ConfigError):
        from_dict({"arm_length": 0.3}, VehicleConfig)


# -- attitude controller -----------------------------------------------------------------------


@pytest.mark.parametrize("axis", ["roll", "pitch"])
def test_attitude_step_response_is_first_order(axis: str) -> None:
    tau, gain = identify_attitude_response(axis=axis)
    assert 0.1 <= tau <= 0.26
    assert gain == pytest.approx(1.0, abs=0.03)
    t, angle = simulate_attitude_step(axis=axis, step_rad=0.2, duration_s=3.0)
    y = angle / 0.2
    assert y.max() < 1.03  # no overshoot beyond a few %
    assert y[-1] == pytest.approx(1.0, abs=0.005)
    fit = gain * (1.0 - np.exp(-t / tau))
    assert np.sqrt(np.mean((y - fit) ** 2)) < 0.04  # a first-order lag describes it


def test_softer_gain_gives_slower_response() -> None:
    tau_default, _ = identify_attitude_response()
    tau_soft, _ = identify_attitude_response(attitude_cfg=AttitudeConfig(tilt_gain_per_s=3.0))
    assert tau_soft > 1.4 * tau_default


def test_yaw_step_converges() -> None:
    t, yaw = simulate_attitude_step(axis="yaw", step_rad=1.0, duration_s=4.0)
    assert np.all(np.abs(yaw[t >= 2.0] - 1.0) < 0.03)
    assert yaw.max() < 1.05


def _closed_loop(
    cmd: AttitudeCommand, initial: BodyState, seconds: float, att: AttitudeConfig | None = None
) -> tuple[Hexacopter, list[np.ndarray]]:
    acfg = att or AttitudeConfig()
    plant = Hexacopter(CFG, initial)
    ctrl = AttitudeController(acfg, CFG)
    n_sub = round(acfg.period_s / CFG.dt_s)
    tilts = []
    for _ in range(round(seconds * acfg.rate_hz)):
        s = plant.state
        rotor_cmd = ctrl.update(cmd, s.world_from_body, s.omega_body_radps)
        for _ in range(n_sub):
            plant.step(CFG.dt_s, rotor_cmd, CALM)
        tilts.append(s.world_from_body[:, 2].copy())
    return plant, tilts


def test_attitude_loop_holds_hover_and_recovers_level() -> None:
    w_h = hover_rotor_speed(CFG)
    start = BodyState(t=0.0, position_m=np.array([0.0, 0.0, 30.0]), rotor_speed_radps=np.full(6, w_h))
    plant, _ = _closed_loop(AttitudeCommand(0.0, 0.0, 0.0, WEIGHT_N), start, 10.0)
    s = plant.state
    np.testing.assert_allclose(s.position_m, [0.0, 0.0, 30.0], atol=1e-3)
    np.testing.assert_allclose(s.world_from_body, np.eye(3), atol=1e-6)
    # From 15° of roll, 10° of pitch and a tumble rate it returns level and to the commanded heading.
    c, s_ = math.cos, math.sin
    r, p = math.radians(15.0), math.radians(10.0)
    tilted = np.array(
        [[c(p), s_(p) * s_(r), s_(p) * c(r)], [0.0, c(r), -s_(r)], [-s_(p), c(p) * s_(r), c(p) * c(r)]]
    )
    start = BodyState(
        t=0.0,
        position_m=np.array([0.0, 0.0, 30.0]),
        world_from_body=tilted,
        omega_body_radps=np.array([1.0, -0.5, 0.3]),
        rotor_speed_radps=np.full(6, w_h),
    )
    plant, tilts = _closed_loop(AttitudeCommand(0.0, 0.0, 0.5, WEIGHT_N), start, 3.0)
    tilt_deg = [math.degrees(math.acos(min(1.0, z[2]))) for z in tilts]
    assert tilt_deg[-1] < 0.1
    assert max(tilt_deg[10:]) < 20.0  # no wild excursion on the way back
    r_end = plant.state.world_from_body
    assert math.atan2(r_end[1, 0], r_end[0, 0]) == pytest.approx(0.5, abs=0.02)


def test_yaw_step_leaves_tilt_alone() -> None:
    w_h = hover_rotor_speed(CFG)
    start = BodyState(t=0.0, position_m=np.array([0.0, 0.0, 30.0]), rotor_speed_radps=np.full(6, w_h))
    _, tilts = _closed_loop(AttitudeCommand(0.0, 0.0, 2.5, WEIGHT_N), start, 4.0)
    tilt_deg = [math.degrees(math.acos(min(1.0, z[2]))) for z in tilts]
    assert max(tilt_deg) < 0.5


def test_max_tilt_is_enforced() -> None:
    w_h = hover_rotor_speed(CFG)
    start = BodyState(t=0.0, position_m=np.array([0.0, 0.0, 100.0]), rotor_speed_radps=np.full(6, w_h))
    cmd = AttitudeCommand(
        math.radians(50.0), math.radians(40.0), 0.0, WEIGHT_N / math.cos(math.radians(30.0))
    )
    _, tilts = _closed_loop(cmd, start, 2.0)
    tilt_deg = [math.degrees(math.acos(min(1.0, z[2]))) for z in tilts]
    assert tilt_deg[-1] == pytest.approx(30.0, abs=0.3)
    assert max(tilt_deg) < 30.5


def test_mixer_keeps_thrust_and_roll_pitch_before_yaw() -> None:
    ctrl = AttitudeController(AttitudeConfig(), CFG)
    alloc = allocation_matrix(CFG)
    level = np.eye(3)
    # A huge yaw-rate error: the yaw torque is cut to what fits; thrust and roll torque are exact.
    cmd = AttitudeCommand(0.0, 0.0, 0.0, 1.8 * WEIGHT_N)
    w = ctrl.update(cmd, level, np.array([0.5, 0.0, 8.0]))
    wrench = alloc @ w**2
    assert wrench[0] == pytest.approx(1.8 * WEIGHT_N, rel=1e-9)
    np.testing.assert_allclose(wrench[1:3], ctrl.torque_cmd_nm[:2], rtol=1e-9, atol=1e-12)
    assert ctrl.saturated
    assert 0.0 > wrench[3] > ctrl.torque_cmd_nm[2]
    # Asking for more than full thrust: roll/pitch torque is still delivered, thrust gives way.
    cmd = AttitudeCommand(0.0, 0.0, 0.0, 10.0 * WEIGHT_N)
    w = ctrl.update(cmd, level, np.array([0.3, -0.2, 0.0]))
    wrench = alloc @ w**2
    np.testing.assert_allclose(wrench[1:3], ctrl.torque_cmd_nm[:2], rtol=1e-9)
    assert ctrl.saturated
    assert 0.8 * CFG.max_thrust_n < wrench[0] < CFG.max_thrust_n
    assert w.max() <= CFG.max_rotor_speed_radps + 1e-9
    # Unsaturated: the mixer is the exact inverse of the allocation.
    cmd = AttitudeCommand(0.0, 0.0, 0.0, WEIGHT_N)
    w = ctrl.update(cmd, level, np.array([0.1, 0.1, 0.1]))
    assert not ctrl.saturated
    np.testing.assert_allclose(alloc @ w**2, np.concatenate([[WEIGHT_N], ctrl.torque_cmd_nm]), rtol=1e-9)


def test_attitude_config_validation() -> None:
    with pytest.raises(ConfigError):
        from_dict({"tilt_gain_per_s": 10.0, "rate_gain_rp_per_s": 12.0}, AttitudeConfig)
    assert from_dict({"max_tilt_deg": 25.0}, AttitudeConfig).max_tilt_deg == 25.0
