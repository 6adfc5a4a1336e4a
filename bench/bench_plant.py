"""Benchmark of the hexacopter plant, the attitude controller and the wind query.

Prints two tables:
1. cost: µs per plant step (flightsim.vehicle.hexacopter) against naive baselines run in the same
   process — the same model written the straightforward way with numpy and scipy's Rotation and integrated
   by RK4 at the same step, and `scipy.integrate.solve_ivp` (RK45) over each step; µs per attitude-controller
   update and per
   wind query; and the real-time factor of plant + attitude loop alone (500 plant steps and 100 controller
   updates per simulated second, one vehicle).
2. accuracy: the closed-loop attitude manoeuvre (roll, pitch and yaw steps in a 5 m/s wind) integrated by
   the plant at several steps and by the RK4 baseline, against a `solve_ivp` DOP853 reference at
   rtol 1e-10 on the same model with the same held rotor commands.

Run: `.venv/bin/python bench/bench_plant.py`. Timings on shared machines vary up to 2×: compare the ratios
within one run.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable

import numpy as np
from scipy.integrate import solve_ivp
from scipy.spatial.transform import Rotation

from flightsim.interfaces import AttitudeCommand, BodyState
from flightsim.vehicle.attitude import AttitudeConfig, AttitudeController
from flightsim.vehicle.hexacopter import Hexacopter, VehicleConfig, allocation_matrix, hover_rotor_speed
from flightsim.world.wind import WindConfig, make_wind

CFG = VehicleConfig()
ATT = AttitudeConfig()
WIND = np.array([5.0, -1.0, 0.3])


class NaivePlant:
    """The same physics as flightsim.vehicle.hexacopter, written plainly: numpy, scipy Rotation, RK4."""

    def __init__(self, cfg: VehicleConfig, y0: np.ndarray) -> None:
        self.cfg = cfg
        self.alloc = allocation_matrix(cfg)
        self.j = np.asarray(cfg.inertia_kgm2)
        self.cda = np.asarray(cfg.body_drag_area_m2)
        self.y = y0.copy()

    def deriv(self, y: np.ndarray, cmd: np.ndarray, wind: np.ndarray) -> np.ndarray:
        cfg = self.cfg
        v, q_xyzw, w, rotors = y[3:6], y[6:10], y[10:13], y[13:19]
        rot = Rotation.from_quat(q_xyzw)
        wrench = self.alloc @ rotors**2
        air_body = rot.inv().apply(v - wind)
        drag = -cfg.rotor_drag_coefficient * np.sum(np.abs(rotors)) * air_body * np.array([1.0, 1.0, 0.0])
        drag -= 0.5 * cfg.air_density_kgpm3 * self.cda * np.linalg.norm(air_body) * air_body
        force_body = np.array([0.0, 0.0, wrench[0]]) + drag
        acc = rot.apply(force_body) / cfg.total_mass_kg - np.array([0.0, 0.0, cfg.gravity_mps2])
        w_dot = (wrench[1:] - np.cross(w, self.j * w)) / self.j
        qx, qy, qz, qw = q_xyzw
        omega = np.array([[qw, -qz, qy], [qz, qw, -qx], [-qy, qx, qw], [-qx, -qy, -qz]])
        q_dot = 0.5 * omega @ w
        rotor_dot = (np.clip(cmd, 0.0, cfg.max_rotor_speed_radps) - rotors) / cfg.motor_time_constant_s
        return np.concatenate([v, acc, q_dot, w_dot, rotor_dot])

    def step(self, dt: float, cmd: np.ndarray, wind: np.ndarray) -> np.ndarray:
        y = self.y
        k1 = self.deriv(y, cmd, wind)
        k2 = self.deriv(y + 0.5 * dt * k1, cmd, wind)
        k3 = self.deriv(y + 0.5 * dt * k2, cmd, wind)
        k4 = self.deriv(y + dt * k3, cmd, wind)
        y = y + dt / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        y[6:10] /= np.linalg.norm(y[6:10])
        self.y = y
        return y


def _hover_state() -> tuple[BodyState, np.ndarray]:
    w_h = hover_rotor_speed(CFG)
    state = BodyState(t=0.0, position_m=np.array([0.0, 0.0, 50.0]), rotor_speed_radps=np.full(6, w_h))
    y0 = np.concatenate(
        [state.position_m, state.velocity_mps, [0.0, 0.0, 0.0, 1.0], np.zeros(3), np.full(6, w_h)]
    )
    return state, y0


def _per_call_us(fn: Callable[[], object], n: int, repeats: int = 3) -> float:
    best = math.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(n):
            fn()
        best = min(best, (time.perf_counter() - t0) / n)
    return best * 1e6


def _command(t: float) -> AttitudeCommand:
    weight = CFG.total_mass_kg * CFG.gravity_mps2
    roll = 0.2 if 0.5 <= t < 2.0 else 0.0
    pitch = -0.15 if 1.0 <= t < 3.0 else 0.0
    yaw = 1.0 if t >= 2.5 else 0.0
    return AttitudeCommand(roll, pitch, yaw, weight / (math.cos(roll) * math.cos(pitch)))


def _closed_loop(step_fn: Callable, get_rot_rate: Callable, dt: float, duration: float) -> np.ndarray:
    """Run the manoeuvre; returns per-controller-tick [position(3), rotation vector(3)]."""
    ctrl = AttitudeController(ATT, CFG)
    n_sub = max(1, round(ATT.period_s / dt))
    out = []
    for k in range(round(duration * ATT.rate_hz)):
        rot, rate, pos = get_rot_rate()
        out.append(np.concatenate([pos, Rotation.from_matrix(rot).as_rotvec()]))
        cmd = ctrl.update(_command(k * ATT.period_s), rot, rate)
        for _ in range(n_sub):
            step_fn(ATT.period_s / n_sub, cmd)
    return np.array(out)


def _run_plant(dt: float, duration: float) -> np.ndarray:
    state, _ = _hover_state()
    plant = Hexacopter(VehicleConfig(dt_s=dt), state)
    s = plant.state
    return _closed_loop(
        lambda h, c: plant.step(h, c, WIND),
        lambda: (s.world_from_body, s.omega_body_radps, s.position_m.copy()),
        dt,
        duration,
    )


def _run_naive(dt: float, duration: float) -> np.ndarray:
    _, y0 = _hover_state()
    naive = NaivePlant(CFG, y0)

    def view() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return Rotation.from_quat(naive.y[6:10]).as_matrix(), naive.y[10:13], naive.y[0:3].copy()

    return _closed_loop(lambda h, c: naive.step(h, c, WIND), view, dt, duration)


def _run_reference(duration: float) -> np.ndarray:
    _, y0 = _hover_state()
    naive = NaivePlant(CFG, y0)

    def segment(h: float, cmd: np.ndarray) -> None:
        sol = solve_ivp(
            lambda _t, y: naive.deriv(y, cmd, WIND),
            (0.0, h),
            naive.y,
            method="DOP853",
            rtol=1e-10,
            atol=1e-12,
        )
        naive.y = sol.y[:, -1]
        naive.y[6:10] /= np.linalg.norm(naive.y[6:10])

    def view() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return Rotation.from_quat(naive.y[6:10]).as_matrix(), naive.y[10:13], naive.y[0:3].copy()

    return _closed_loop(segment, view, ATT.period_s, duration)


def cost_table() -> None:
    state, y0 = _hover_state()
    cmd = np.full(6, hover_rotor_speed(CFG)) + np.array([5.0, -3.0, 2.0, -4.0, 1.0, 0.0])
    plant = Hexacopter(CFG, state)
    naive = NaivePlant(CFG, y0)
    dt = CFG.dt_s
    t_plant = _per_call_us(lambda: plant.step(dt, cmd, WIND), 20000)
    n_sub = round(ATT.period_s / dt)
    t_plant_held = _per_call_us(lambda: plant.step(ATT.period_s, cmd, WIND), 4000) / n_sub
    t_naive = _per_call_us(lambda: naive.step(dt, cmd, WIND), 2000)
    naive_ivp = NaivePlant(CFG, y0)

    def ivp_step() -> None:
        sol = solve_ivp(lambda _t, y: naive_ivp.deriv(y, cmd, WIND), (0.0, dt), naive_ivp.y, method="RK45")
        naive_ivp.y = sol.y[:, -1]

    t_ivp = _per_call_us(ivp_step, 200)
    ctrl = AttitudeController(ATT, CFG)
    att_cmd = AttitudeCommand(0.1, -0.05, 0.4, 36.0)
    rot, rate = plant.state.world_from_body.copy(), np.array([0.02, -0.01, 0.05])
    t_att = _per_call_us(lambda: ctrl.update(att_cmd, rot, rate), 20000)
    wind = make_wind(WindConfig(preset="gusty"), np.random.default_rng(0))
    pos = np.array([10.0, 0.0, 30.0])
    clock = iter(np.arange(0.0, 1e6, dt))
    t_wind = _per_call_us(lambda: wind.velocity(next(clock), pos), 20000)

    steps_per_s = round(1.0 / dt)
    per_sim_s = steps_per_s * t_plant + ATT.rate_hz * t_att
    per_sim_s_held = steps_per_s * t_plant_held + ATT.rate_hz * t_att
    per_sim_s_naive = steps_per_s * t_naive + ATT.rate_hz * t_att
    per_sim_s_wind = per_sim_s + steps_per_s * t_wind
    print(f"Cost (dt = {dt * 1e3:g} ms, attitude loop {ATT.rate_hz:g} Hz; best of 3)")
    print(f"{'item':52s} {'µs/call':>10s} {'vs plant':>9s}")
    rows = [
        ("plant step: flightsim.vehicle.hexacopter (midpoint, floats)", t_plant),
        (f"  same, per substep of one {ATT.period_s * 1e3:g} ms call", t_plant_held),
        ("plant step: naive numpy + scipy Rotation, RK4", t_naive),
        ("plant step: naive model, solve_ivp RK45 per step", t_ivp),
        ("attitude controller update", t_att),
        ("wind query (gusty preset)", t_wind),
    ]
    for name, us in rows:
        print(f"{name:52s} {us:10.1f} {us / t_plant:8.1f}x")
    print()
    print(f"{'real-time factor, one vehicle':52s} {'x real time':>10s}")
    print(f"{'plant + attitude (this code)':52s} {1e6 / per_sim_s:10.0f}")
    print(f"{'  same, plant stepped once per controller tick':52s} {1e6 / per_sim_s_held:10.0f}")
    print(f"{'plant + attitude + wind query every plant step':52s} {1e6 / per_sim_s_wind:10.0f}")
    print(f"{'naive RK4 plant + attitude':52s} {1e6 / per_sim_s_naive:10.0f}")


def accuracy_table() -> None:
    duration = 5.0
    t0 = time.perf_counter()
    ref = _run_reference(duration)
    t_ref = time.perf_counter() - t0
    print()
    print(f"Accuracy: closed-loop manoeuvre, {duration:g} s, wind {WIND.tolist()} m/s;")
    print(f"reference solve_ivp DOP853 rtol 1e-10 ({t_ref:.1f} s). Errors: max over controller ticks.")
    print(f"{'integrator':44s} {'pos err m':>11s} {'att err deg':>12s} {'run s':>7s}")
    cases = [
        (f"flightsim.vehicle.hexacopter dt = {dt * 1e3:g} ms", lambda dt=dt: _run_plant(dt, duration))
        for dt in (0.001, 0.002, 0.005, 0.01)
    ]
    cases.append(("naive RK4 dt = 2 ms", lambda: _run_naive(0.002, duration)))
    for name, run in cases:
        t0 = time.perf_counter()
        out = run()
        elapsed = time.perf_counter() - t0
        pos_err = np.abs(out[:, :3] - ref[:, :3]).max()
        att_err = max(
            (Rotation.from_rotvec(a).inv() * Rotation.from_rotvec(b)).magnitude()
            for a, b in zip(out[:, 3:], ref[:, 3:])
        )
        print(f"{name:44s} {pos_err:11.2e} {math.degrees(att_err):12.2e} {elapsed:7.2f}")


if __name__ == "__main__":
    cost_table()
    accuracy_table()
