"""Low-level attitude controller of the hexacopter: attitude command → rotor speed commands.

Units: rad, rad/s, N, N·m. Frames: site frame z up, body FLU; `world_from_body` maps body to site.

The controller flies on what the vehicle knows, never on ground truth: the caller passes the ESTIMATED
attitude (from the estimator) and the MEASURED body rates (gyro minus estimated bias). It runs at the
IMU rate (100 Hz by default); its output is held constant over the plant steps in between (zero-order hold).

Structure (cascaded, as in PX4's multicopter attitude and rate controllers):

1. Desired attitude from the command's ZYX roll, pitch, yaw; the tilt of the desired thrust axis is limited
   to `max_tilt_deg`, keeping its direction and the commanded heading.
2. Tilt-prioritised attitude error (Brescianini & D'Andrea, "Tilt-prioritized quadrocopter attitude
   control", 2020): the shortest rotation taking the body z axis onto the desired one (roll/pitch part, in
   body axes) and the remaining rotation about the desired z axis (yaw part). A large heading error then
   never disturbs the tilt, which is what moves the vehicle.
3. P on each part → body-rate setpoint, with separate gains and rate limits for tilt and yaw.
4. Body-rate loop: τ = J·K_ω·(ω_d − ω) + ω × Jω (inertia scaling and gyroscopic compensation).
5. Mixer: the pseudo-inverse of the plant's allocation matrix, with saturation handled by priority:
   roll/pitch torque first (collective thrust is lowered near full power, the roll/pitch torque scaled
   near zero power), then thrust, and yaw torque only with the headroom that is left.

With the default gains the closed-loop roll and pitch step responses are close to a first-order lag of
unit gain and τ ≈ 0.2 s, without overshoot: deliberately smooth rather than fast (the source paper found
aggressive tuning made the vehicle jerky in wind). `identify_attitude_response` measures τ and the gain
from a simulated step for the MPC's prediction model.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import curve_fit

from aerial_common.config import spec
from flightsim.interfaces import AttitudeCommand, BodyState
from flightsim.vehicle.hexacopter import Hexacopter, VehicleConfig, allocation_matrix, hover_rotor_speed

F64 = NDArray[np.float64]


@dataclass(frozen=True)
class AttitudeConfig:
    """Gains and limits of the attitude and body-rate loops."""

    rate_hz: float = spec(100.0, lo=20.0, hi=1000.0, doc="update rate (the IMU rate); output held between")
    tilt_gain_per_s: float = spec(5.0, lo=0.5, hi=30.0, doc="roll/pitch angle error → body-rate setpoint")
    yaw_gain_per_s: float = spec(2.5, lo=0.2, hi=20.0, doc="heading error → yaw-rate setpoint")
    rate_gain_rp_per_s: float = spec(30.0, lo=1.0, hi=200.0, doc="roll/pitch body-rate loop bandwidth")
    rate_gain_yaw_per_s: float = spec(6.0, lo=0.5, hi=100.0, doc="yaw body-rate loop bandwidth")
    max_tilt_deg: float = spec(30.0, lo=5.0, hi=60.0, doc="limit on the commanded tilt of the thrust axis")
    max_tilt_rate_dps: float = spec(200.0, lo=10.0, hi=1000.0, doc="limit on the roll/pitch rate setpoint")
    max_yaw_rate_dps: float = spec(60.0, lo=5.0, hi=500.0, doc="limit on the yaw-rate setpoint")

    @property
    def period_s(self) -> float:
        return 1.0 / self.rate_hz

    def validate(self) -> None:
        if self.rate_gain_rp_per_s < 2.0 * self.tilt_gain_per_s:
            raise ValueError(
                "rate_gain_rp_per_s must be at least twice tilt_gain_per_s (inner loop faster than outer)"
            )


class AttitudeController:
    """Cascaded attitude → body-rate controller with a priority mixer for a `VehicleConfig` airframe."""

    def __init__(self, cfg: AttitudeConfig, vehicle: VehicleConfig) -> None:
        cfg.validate()
        vehicle.validate()
        self.cfg = cfg
        self.vehicle = vehicle
        self._j = vehicle.inertia_kgm2
        alloc = allocation_matrix(vehicle)
        mix = np.linalg.pinv(alloc)  # 6x4
        self._mix_thrust = mix[:, 0]
        self._mix_rp = mix[:, 1:3]
        self._mix_yaw = mix[:, 3]
        if np.ptp(self._mix_thrust) > 1e-9 * abs(self._mix_thrust).max():
            raise ValueError("the mixer assumes the collective thrust spreads equally over the rotors")
        # The mixer's columns as Python floats: `_mix` runs at the attitude rate on 6-vectors, where a numpy
        # call costs more than the arithmetic it does.
        self._mix_t0 = float(self._mix_thrust[0])
        self._mix_roll = tuple(self._mix_rp[:, 0].tolist())
        self._mix_pitch = tuple(self._mix_rp[:, 1].tolist())
        self._mix_yaw_py = tuple(self._mix_yaw.tolist())
        self._u_max = vehicle.max_rotor_speed_radps**2
        self._max_thrust = vehicle.max_thrust_n
        self._max_tilt = math.radians(cfg.max_tilt_deg)
        self._max_tilt_rate = math.radians(cfg.max_tilt_rate_dps)
        self._max_yaw_rate = math.radians(cfg.max_yaw_rate_dps)
        self.rate_setpoint_radps = np.zeros(3)
        self.torque_cmd_nm = np.zeros(3)
        self.saturated = False

    @property
    def period_s(self) -> float:
        return self.cfg.period_s

    def update(self, cmd: AttitudeCommand, world_from_body_est: F64, omega_body_meas_radps: F64) -> F64:
        """Rotor speed commands (6, rad/s) to hold until the next update.

        `world_from_body_est`: the estimator's attitude (3x3); `omega_body_meas_radps`: gyro minus the
        estimated bias, body axes. Never pass ground truth here outside of tests and identification.
        """
        rate_sp = self._rate_setpoint(cmd, world_from_body_est)
        wx, wy, wz = np.asarray(omega_body_meas_radps, dtype=float).tolist()
        jx, jy, jz = self._j
        kr, ky = self.cfg.rate_gain_rp_per_s, self.cfg.rate_gain_yaw_per_s
        tau = (
            jx * kr * (rate_sp[0] - wx) + (jz - jy) * wy * wz,
            jy * kr * (rate_sp[1] - wy) + (jx - jz) * wz * wx,
            jz * ky * (rate_sp[2] - wz) + (jy - jx) * wx * wy,
        )
        self.rate_setpoint_radps[:] = rate_sp
        self.torque_cmd_nm[:] = tau
        thrust = min(max(float(cmd.thrust_n), 0.0), self._max_thrust)
        return self._mix(thrust, tau)

    def _rate_setpoint(self, cmd: AttitudeCommand, world_from_body: F64) -> tuple[float, float, float]:
        lim = self._max_tilt
        roll = min(max(float(cmd.roll_rad), -lim), lim)
        pitch = min(max(float(cmd.pitch_rad), -lim), lim)
        cr, sr = math.cos(roll), math.sin(roll)
        cp, sp = math.cos(pitch), math.sin(pitch)
        cy, sy = math.cos(cmd.yaw_rad), math.sin(cmd.yaw_rad)
        # Third column of Rz(yaw) Ry(pitch) Rx(roll): the desired thrust axis.
        zdx, zdy, zdz = cy * sp * cr + sy * sr, sy * sp * cr - cy * sr, cp * cr
        if zdz < math.cos(lim):
            horiz = math.hypot(zdx, zdy)
            zdx, zdy, zdz = zdx / horiz * math.sin(lim), zdy / horiz * math.sin(lim), math.cos(lim)
        # Desired x axis: the commanded heading projected onto the plane normal to the desired z axis.
        ydx, ydy, ydz = -zdz * sy, zdz * cy, zdx * sy - zdy * cy  # z_d × (cos ψ, sin ψ, 0)
        n = math.sqrt(ydx * ydx + ydy * ydy + ydz * ydz)
        ydx, ydy, ydz = ydx / n, ydy / n, ydz / n
        xdx, xdy, xdz = ydy * zdz - ydz * zdy, ydz * zdx - ydx * zdz, ydx * zdy - ydy * zdx

        (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = np.asarray(world_from_body, dtype=float).tolist()
        # Tilt error: shortest rotation (site frame) taking the body z axis onto z_d.
        kx, ky, kz = r12 * zdz - r22 * zdy, r22 * zdx - r02 * zdz, r02 * zdy - r12 * zdx
        s = math.sqrt(kx * kx + ky * ky + kz * kz)
        c = r02 * zdx + r12 * zdy + r22 * zdz
        ang = math.atan2(s, c)
        if s > 1e-9:
            kx, ky, kz = kx / s, ky / s, kz / s
        elif c < 0.0:
            kx, ky, kz = r00, r10, r20  # upside down: any horizontal axis will do; roll about body x
        else:
            kx = ky = kz = 0.0
        # Body x axis after that rotation (Rodrigues), then the heading error about z_d.
        ca, sa = math.cos(ang), math.sin(ang)
        kdot = kx * r00 + ky * r10 + kz * r20
        xrx = r00 * ca + (ky * r20 - kz * r10) * sa + kx * kdot * (1.0 - ca)
        xry = r10 * ca + (kz * r00 - kx * r20) * sa + ky * kdot * (1.0 - ca)
        xrz = r20 * ca + (kx * r10 - ky * r00) * sa + kz * kdot * (1.0 - ca)
        cross_dot_z = (
            (xry * xdz - xrz * xdy) * zdx + (xrz * xdx - xrx * xdz) * zdy + (xrx * xdy - xry * xdx) * zdz
        )
        yaw_err = math.atan2(cross_dot_z, xrx * xdx + xry * xdy + xrz * xdz)

        # Tilt error in body axes (R^T k ang); its body-z part vanishes since k ⟂ body z.
        gain = self.cfg.tilt_gain_per_s * ang
        px = gain * (r00 * kx + r10 * ky + r20 * kz)
        py = gain * (r01 * kx + r11 * ky + r21 * kz)
        norm = math.hypot(px, py)
        if norm > self._max_tilt_rate:
            px, py = px * self._max_tilt_rate / norm, py * self._max_tilt_rate / norm
        pz = min(max(self.cfg.yaw_gain_per_s * yaw_err, -self._max_yaw_rate), self._max_yaw_rate)
        return px, py, pz

    def _mix(self, thrust: float, tau: tuple[float, float, float]) -> F64:
        # Plain floats over the six rotors (same operations, in the same order, as the matrix form
        # u = u_t + M_rp τ_rp + k M_yaw τ_z): this runs at the attitude rate.
        u_max = self._u_max
        u_t = self._mix_t0 * thrust  # same for every rotor (checked in __init__)
        t_roll, t_pitch, t_yaw = tau
        u_rp = [a * t_roll + b * t_pitch for a, b in zip(self._mix_roll, self._mix_pitch)]
        u_yaw = [m * t_yaw for m in self._mix_yaw_py]
        saturated = False
        rp_max, rp_min = max(u_rp), min(u_rp)
        spread = rp_max - rp_min
        if spread > u_max:
            scale = u_max / spread
            u_rp = [u * scale for u in u_rp]
            rp_max, rp_min = max(u_rp), min(u_rp)
            saturated = True
        top = u_t + rp_max
        if top > u_max:  # give up collective thrust to keep roll/pitch authority
            u_t -= top - u_max
            saturated = True
        low = u_t + rp_min
        if low < 0.0:  # near zero power: scale roll/pitch torque down rather than add thrust
            scale = min(1.0, min(u_t / -u for u in u_rp if u < 0.0))
            u_rp = [u * scale for u in u_rp]
            saturated = True
        base = [u_t + u for u in u_rp]
        # Largest fraction of the yaw torque that fits in the remaining headroom of every rotor.
        room = math.inf
        for b, y in zip(base, u_yaw):
            if y > 0.0:
                room = min(room, (u_max - b) / y)
            elif y < 0.0:
                room = min(room, -b / y)
        k_yaw = min(1.0, max(0.0, room))
        if k_yaw < 1.0:
            saturated = True
        self.saturated = saturated
        out = []
        for b, y in zip(base, u_yaw):
            u = b + k_yaw * y
            out.append(math.sqrt(0.0 if u < 0.0 else (u_max if u > u_max else u)))
        return np.array(out)


def _angle_of(world_from_body: F64, axis: str) -> float:
    r = world_from_body
    if axis == "roll":
        return math.atan2(r[2, 1], r[2, 2])
    if axis == "pitch":
        return math.asin(max(-1.0, min(1.0, -r[2, 0])))
    return math.atan2(r[1, 0], r[0, 0])


def simulate_attitude_step(
    vehicle_cfg: VehicleConfig | None = None,
    attitude_cfg: AttitudeConfig | None = None,
    axis: Literal["roll", "pitch", "yaw"] = "roll",
    step_rad: float = 0.1,
    duration_s: float = 2.0,
) -> tuple[F64, F64]:
    """Closed-loop step of one ZYX angle from hover in still air. Returns (t_s, angle_rad) per plant step.

    The controller sees the true attitude and rates here (a noise-free estimator), so this measures the
    attitude loop itself. The thrust is set to hold altitude at the commanded tilt.
    """
    vcfg = vehicle_cfg or VehicleConfig()
    acfg = attitude_cfg or AttitudeConfig()
    w_hover = hover_rotor_speed(vcfg)
    plant = Hexacopter(
        vcfg, BodyState(t=0.0, position_m=np.array([0.0, 0.0, 50.0]), rotor_speed_radps=np.full(6, w_hover))
    )
    ctrl = AttitudeController(acfg, vcfg)
    roll = step_rad if axis == "roll" else 0.0
    pitch = step_rad if axis == "pitch" else 0.0
    yaw = step_rad if axis == "yaw" else 0.0
    weight = vcfg.total_mass_kg * vcfg.gravity_mps2
    cmd = AttitudeCommand(roll, pitch, yaw, weight / (math.cos(roll) * math.cos(pitch)))
    n_sub = max(1, round(acfg.period_s / vcfg.dt_s))
    dt = acfg.period_s / n_sub
    n_ctrl = math.ceil(duration_s / acfg.period_s)
    wind = np.zeros(3)
    t_out = np.empty(n_ctrl * n_sub + 1)
    a_out = np.empty_like(t_out)
    t_out[0], a_out[0] = 0.0, 0.0
    k = 1
    for _ in range(n_ctrl):
        s = plant.state
        rotor_cmd = ctrl.update(cmd, s.world_from_body, s.omega_body_radps)
        for _ in range(n_sub):
            s = plant.step(dt, rotor_cmd, wind)
            t_out[k], a_out[k] = s.t, _angle_of(s.world_from_body, axis)
            k += 1
    return t_out, a_out


def identify_attitude_response(
    vehicle_cfg: VehicleConfig | None = None,
    attitude_cfg: AttitudeConfig | None = None,
    axis: Literal["roll", "pitch"] = "roll",
    step_rad: float = 0.1,
    duration_s: float = 2.0,
) -> tuple[float, float]:
    """Fit θ(t) = K·θ_cmd·(1 − e^{−t/τ}) to a simulated closed-loop step; returns (τ_s, K).

    This is the first-order model the linear MPC predicts roll and pitch with (mav_linear_mpc form
    θ̇ = (K θ_cmd − θ)/τ). The fit is least squares over the whole window, so the small dead time of the
    motors and the zero-order hold is folded into τ.
    """
    if step_rad == 0.0:
        raise ValueError("step_rad must be non-zero")
    t, angle = simulate_attitude_step(vehicle_cfg, attitude_cfg, axis, step_rad, duration_s)
    y = angle / step_rad

    def model(tt: F64, tau: float, gain: float) -> F64:
        return gain * (1.0 - np.exp(-tt / tau))

    (tau, gain), _ = curve_fit(model, t, y, p0=(0.2, 1.0), bounds=([1e-3, 0.1], [5.0, 2.0]))
    return float(tau), float(gain)
