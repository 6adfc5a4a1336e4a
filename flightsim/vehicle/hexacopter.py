"""Hexacopter plant: rigid body, first-order motors, rotor and body drag, gravity and ground contact.

Units: SI (m, s, rad, N, kg). Frames: site frame z up (ground at z = 0), body FLU (x forward, y left,
z up); `world_from_body` maps body vectors to the site frame. Rotor speeds in rad/s.

Model (figures from the AscTec NEO as in RotorS `neo11`):

- Six rotors on arms of length `arm_length_m` at 30°, 90°, …, 330° from body +x, spinning alternately
  counter-clockwise (rotor 0, front left) and clockwise, all thrusting along body +z. RotorS tilts the
  neo11 rotors by ±5°; they are vertical here, so yaw authority comes from the reaction torques alone.
- Rotor i: thrust k_F ω_i², reaction torque −s_i k_M k_F ω_i² about body z (s_i = +1 counter-clockwise).
- Motors: first-order lag of time constant τ_m towards the saturated command, discretised exactly
  (ω ← ω_cmd + (ω − ω_cmd) e^{−dt/τ_m}).
- Rotor drag (RotorS motor plugin): F = −c_D Σ|ω_i| v_⊥, with v_⊥ the air-relative body velocity
  perpendicular to the rotor axis (body x, y components).
- Body drag: quadratic, F_j = −½ ρ (C_D A)_j |v_air| v_air,j per body axis.
- Wind enters only through the air-relative velocity v_air = v − v_wind.
- Rigid body: m v̇ = R f_b + m g, J ω̇ = τ − ω × Jω. Rotor gyroscopic and rotor-inertia torques are
  neglected (they are small against the body inertia of this size of vehicle).

Integrator: explicit midpoint at a fixed step (default 2 ms, nine steps per motor time constant). Forces
and torques are evaluated at mid-step: mid-step rotor speeds from the exactly discretised motor lag, the
midpoint body rate of Euler's equations, the attitude half-way along it and the mid-step velocity
(extrapolated with the previous step's acceleration, so one force evaluation per step suffices). The
attitude advances by exact quaternion exponentials (renormalised every step), the position by the
trapezoid rule. The step is second order: torque-free tumbling keeps its angular momentum and free fall
is exact. bench/bench_plant.py measures the error against a tight-tolerance `solve_ivp` reference and the
cost against a plain numpy/scipy-Rotation RK4. The inner loop is plain float arithmetic: numpy calls on
3-vectors cost more than the arithmetic they do, and this step runs 500 times per simulated second per
vehicle.

Ground contact: a kinematic landing-gear constraint, not a contact-dynamics model. The body cannot go
below z = 0; while it touches the ground and the net vertical force presses it down it rests there
(velocity and body rates zero, attitude levelled keeping the heading), so sitting on the ground is stable
and a take-off starts once thrust exceeds weight.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from aerial_common.config import spec
from flightsim.interfaces import BodyState

F64 = NDArray[np.float64]

N_ROTORS = 6
# neo11 rotor order: front-left (ccw), left (cw), back-left (ccw), back-right (cw), right (ccw),
# front-right (cw).
ROTOR_ANGLES_RAD: tuple[float, ...] = tuple(math.radians(30.0 + 60.0 * i) for i in range(N_ROTORS))
ROTOR_SPIN: tuple[float, ...] = (1.0, -1.0, 1.0, -1.0, 1.0, -1.0)  # +1: counter-clockwise seen from above


@dataclass(frozen=True)
class VehicleConfig:
    """Physical figures of the hexacopter (defaults: AscTec NEO / RotorS neo11)."""

    mass_kg: float = spec(3.42, lo=0.1, hi=50.0, doc="airframe mass without payload")
    payload_mass_kg: float = spec(0.0, lo=0.0, hi=10.0, doc="extra mass at the centre of mass")
    inertia_kgm2: tuple[float, float, float] = spec(
        (0.0609, 0.0688, 0.1489), lo=1e-5, hi=10.0, doc="principal inertia Jxx, Jyy, Jzz (body axes)"
    )
    arm_length_m: float = spec(0.2895, lo=0.05, hi=2.0)
    rotor_thrust_constant: float = spec(1.269e-5, lo=1e-8, hi=1e-2, doc="k_F, N/(rad/s)^2")
    rotor_moment_constant_m: float = spec(0.016754, lo=0.0, hi=1.0, doc="k_M: reaction torque / thrust, m")
    motor_time_constant_s: float = spec(0.0182, lo=1e-4, hi=1.0)
    max_rotor_speed_radps: float = spec(1047.2, lo=10.0, hi=1e4)
    rotor_drag_coefficient: float = spec(2.0673e-4, lo=0.0, hi=1e-2, doc="c_D, N/(m/s)/(rad/s)")
    body_drag_area_m2: tuple[float, float, float] = spec(
        (0.05, 0.05, 0.10), lo=0.0, hi=5.0, doc="C_D·A per body axis x, y, z for the quadratic body drag"
    )
    air_density_kgpm3: float = spec(1.225, lo=0.5, hi=1.5)
    gravity_mps2: float = spec(9.81, lo=9.7, hi=9.9)
    dt_s: float = spec(0.002, lo=1e-4, hi=0.01, doc="plant integration step; longer steps are subdivided")

    @property
    def total_mass_kg(self) -> float:
        return self.mass_kg + self.payload_mass_kg

    @property
    def max_thrust_n(self) -> float:
        return N_ROTORS * self.rotor_thrust_constant * self.max_rotor_speed_radps**2

    def validate(self) -> None:
        weight = self.total_mass_kg * self.gravity_mps2
        if self.max_thrust_n <= 1.1 * weight:
            raise ValueError(
                f"max thrust {self.max_thrust_n:.1f} N cannot lift {self.total_mass_kg:.2f} kg with margin "
                f"(needs > {1.1 * weight:.1f} N)"
            )


def allocation_matrix(cfg: VehicleConfig) -> F64:
    """4x6 map from squared rotor speeds (rad/s)^2 to [thrust N, roll, pitch, yaw torque N·m] in body axes."""
    k_f, l_arm, k_m = cfg.rotor_thrust_constant, cfg.arm_length_m, cfg.rotor_moment_constant_m
    ang = np.asarray(ROTOR_ANGLES_RAD)
    spin = np.asarray(ROTOR_SPIN)
    return k_f * np.vstack([np.ones(N_ROTORS), l_arm * np.sin(ang), -l_arm * np.cos(ang), -k_m * spin])


def hover_rotor_speed(cfg: VehicleConfig) -> float:
    """Rotor speed (rad/s, all rotors equal) whose thrust balances the weight, payload included."""
    return math.sqrt(cfg.total_mass_kg * cfg.gravity_mps2 / (N_ROTORS * cfg.rotor_thrust_constant))


class Hexacopter:
    """The plant. `step` advances the true state, which is updated in place in `self.state`."""

    def __init__(self, cfg: VehicleConfig, initial: BodyState | None = None) -> None:
        cfg.validate()
        self.cfg = cfg
        self._m = cfg.total_mass_kg
        self._g = cfg.gravity_mps2
        self._jx, self._jy, self._jz = cfg.inertia_kgm2
        self._kf = cfg.rotor_thrust_constant
        self._kfm = cfg.rotor_thrust_constant * cfg.rotor_moment_constant_m
        self._wmax = cfg.max_rotor_speed_radps
        self._cd = cfg.rotor_drag_coefficient
        half_rho = 0.5 * cfg.air_density_kgpm3
        self._bx, self._by, self._bz = (half_rho * a for a in cfg.body_drag_area_m2)
        self._roll_arm = tuple(cfg.arm_length_m * math.sin(a) for a in ROTOR_ANGLES_RAD)
        self._pitch_arm = tuple(-cfg.arm_length_m * math.cos(a) for a in ROTOR_ANGLES_RAD)
        self._alpha_dt = -1.0
        self._alpha = 0.0
        self._alpha_half = 0.0
        self.state = BodyState(t=0.0)
        self.reset(initial if initial is not None else BodyState(t=0.0))

    def reset(self, state: BodyState) -> None:
        """Put the plant in `state` (copied; the attitude is re-orthonormalised through a quaternion)."""
        s = self.state
        s.t = float(state.t)
        s.position_m = np.array(state.position_m, dtype=float)
        s.velocity_mps = np.array(state.velocity_mps, dtype=float)
        s.omega_body_radps = np.array(state.omega_body_radps, dtype=float)
        s.acceleration_mps2 = np.array(state.acceleration_mps2, dtype=float)
        s.rotor_speed_radps = np.clip(np.array(state.rotor_speed_radps, dtype=float), 0.0, self._wmax)
        self._p = s.position_m.tolist()
        self._v = s.velocity_mps.tolist()
        self._w = s.omega_body_radps.tolist()
        self._rotors = s.rotor_speed_radps.tolist()
        self._acc_prev = tuple(s.acceleration_mps2.tolist())
        x, y, z, w = Rotation.from_matrix(np.asarray(state.world_from_body, dtype=float)).as_quat().tolist()
        self._q = (w, x, y, z)
        s.world_from_body = np.array(self._rotation(), dtype=float)
        self._on_ground = False

    @property
    def on_ground(self) -> bool:
        """True while the landing-gear constraint holds the vehicle on the ground."""
        return self._on_ground

    def allocation_matrix(self) -> F64:
        return allocation_matrix(self.cfg)

    def hover_rotor_speed(self) -> float:
        return hover_rotor_speed(self.cfg)

    def _rotation(self) -> tuple[tuple[float, float, float], ...]:
        w, x, y, z = self._q
        return (
            (1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y - w * z), 2.0 * (x * z + w * y)),
            (2.0 * (x * y + w * z), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z - w * x)),
            (2.0 * (x * z - w * y), 2.0 * (y * z + w * x), 1.0 - 2.0 * (x * x + y * y)),
        )

    def step(self, dt: float, rotor_cmd_radps: F64, wind_mps: F64) -> BodyState:
        """Advance by `dt` seconds holding the rotor speed commands and the wind (site frame, m/s).

        Steps longer than `cfg.dt_s` are split into equal substeps.
        """
        if dt <= 0.0:
            raise ValueError(f"plant step must be positive, got {dt}")
        n = max(1, math.ceil(dt / self.cfg.dt_s - 1e-9))
        h = dt / n
        wmax = self._wmax
        cmd = [0.0 if c < 0.0 else (wmax if c > wmax else c) for c in np.asarray(rotor_cmd_radps).tolist()]
        if len(cmd) != N_ROTORS or not all(math.isfinite(c) for c in cmd):
            raise ValueError(f"rotor command must be {N_ROTORS} finite speeds, got {rotor_cmd_radps!r}")
        wind = np.asarray(wind_mps, dtype=float).tolist()
        v_start = tuple(self._v)
        self._integrate(n, h, cmd, wind)
        s = self.state
        # The IMU integrates over its sample period: report the mean acceleration of the whole step,
        # (v_end - v_start)/dt, which also carries touch-down impulses at their true size.
        s.acceleration_mps2[:] = [(ve - vs) / dt for ve, vs in zip(self._v, v_start)]
        s.t += dt
        s.position_m[:] = self._p
        s.velocity_mps[:] = self._v
        s.omega_body_radps[:] = self._w
        s.rotor_speed_radps[:] = self._rotors
        s.world_from_body[:] = self._rotation()
        return s

    def _integrate(self, n: int, dt: float, cmd: list[float], wind: list[float]) -> None:
        """`n` explicit-midpoint steps of `dt`: forces and torques are evaluated at t + dt/2 (mid-step rotor
        speeds from the exact motor lag, mid-step body rate, attitude and velocity): second order
        throughout. The state lives in local floats for the whole loop and the six rotors are written
        out: the per-substep cost is then the arithmetic itself, not attribute look-ups and list
        comprehensions (this runs 500 times per simulated second per vehicle)."""
        if dt != self._alpha_dt:
            self._alpha_dt = dt
            self._alpha = math.exp(-dt / self.cfg.motor_time_constant_s)
            self._alpha_half = math.exp(-0.5 * dt / self.cfg.motor_time_constant_s)
        a, a_half = self._alpha, self._alpha_half
        c0, c1, c2, c3, c4, c5 = cmd
        o0, o1, o2, o3, o4, o5 = self._rotors
        ra0, ra1, ra2, ra3, ra4, ra5 = self._roll_arm
        pa0, pa1, pa2, pa3, pa4, pa5 = self._pitch_arm
        kf, kfm, cd = self._kf, self._kfm, self._cd
        jx, jy, jz = self._jx, self._jy, self._jz
        cx, cy, cz = (jz - jy) / jx, (jx - jz) / jy, (jy - jx) / jz
        bx, by, bz = self._bx, self._by, self._bz
        inv_m = 1.0 / self._m
        grav = self._g
        w_x, w_y, w_z = wind
        wx, wy, wz = self._w
        qw, qx, qy, qz = self._q
        vx, vy, vz = self._v
        px, py, pz = self._p
        lx, ly, lz = self._acc_prev
        hdt = 0.5 * dt
        on_ground = False
        for _ in range(n):
            # Motors: exact first-order lag towards the command, at the step's end and its middle.
            d0, d1, d2, d3, d4, d5 = o0 - c0, o1 - c1, o2 - c2, o3 - c3, o4 - c4, o5 - c5
            m0, m1, m2 = c0 + d0 * a_half, c1 + d1 * a_half, c2 + d2 * a_half
            m3, m4, m5 = c3 + d3 * a_half, c4 + d4 * a_half, c5 + d5 * a_half
            o0, o1, o2, o3, o4, o5 = (
                c0 + d0 * a,
                c1 + d1 * a,
                c2 + d2 * a,
                c3 + d3 * a,
                c4 + d4 * a,
                c5 + d5 * a,
            )
            s0, s1, s2, s3, s4, s5 = m0 * m0, m1 * m1, m2 * m2, m3 * m3, m4 * m4, m5 * m5
            thrust = kf * (s0 + s1 + s2 + s3 + s4 + s5)
            tau_x = kf * (ra0 * s0 + ra1 * s1 + ra2 * s2 + ra3 * s3 + ra4 * s4 + ra5 * s5)
            tau_y = kf * (pa0 * s0 + pa1 * s1 + pa2 * s2 + pa3 * s3 + pa4 * s4 + pa5 * s5)
            tau_z = -kfm * (s0 - s1 + s2 - s3 + s4 - s5)

            # Euler's equations by the midpoint rule (a first-order scheme drifts the angular momentum of
            # a body tumbling at 2 rad/s by ~2 % per second).
            ex, ey, ez = tau_x / jx, tau_y / jy, tau_z / jz
            mx = wx + hdt * (ex - cx * wy * wz)
            my = wy + hdt * (ey - cy * wz * wx)
            mz = wz + hdt * (ez - cz * wx * wy)
            wx, wy, wz = (
                wx + dt * (ex - cx * my * mz),
                wy + dt * (ey - cy * mz * mx),
                wz + dt * (ez - cz * mx * my),
            )

            # Attitude: two half-step exact exponentials of the midpoint rate; the first gives the
            # mid-step attitude the forces are rotated with.
            rate = math.sqrt(mx * mx + my * my + mz * mz)
            quarter = 0.25 * rate * dt
            if quarter > 1e-12:
                c, k = math.cos(quarter), math.sin(quarter) / rate
            else:
                c, k = 1.0, 0.25 * dt
            dx, dy, dz = k * mx, k * my, k * mz
            hw = qw * c - qx * dx - qy * dy - qz * dz
            hx = qw * dx + qx * c + qy * dz - qz * dy
            hy = qw * dy - qx * dz + qy * c + qz * dx
            hz = qw * dz + qx * dy - qy * dx + qz * c
            nw = hw * c - hx * dx - hy * dy - hz * dz
            nx = hw * dx + hx * c + hy * dz - hz * dy
            ny = hw * dy - hx * dz + hy * c + hz * dx
            nz = hw * dz + hx * dy - hy * dx + hz * c
            inv_n = 1.0 / math.sqrt(nw * nw + nx * nx + ny * ny + nz * nz)
            qw, qx, qy, qz = nw * inv_n, nx * inv_n, ny * inv_n, nz * inv_n

            r00, r01, r02 = (
                1.0 - 2.0 * (hy * hy + hz * hz),
                2.0 * (hx * hy - hw * hz),
                2.0 * (hx * hz + hw * hy),
            )
            r10, r11, r12 = (
                2.0 * (hx * hy + hw * hz),
                1.0 - 2.0 * (hx * hx + hz * hz),
                2.0 * (hy * hz - hw * hx),
            )
            r20, r21, r22 = (
                2.0 * (hx * hz - hw * hy),
                2.0 * (hy * hz + hw * hx),
                1.0 - 2.0 * (hx * hx + hy * hy),
            )
            # Mid-step velocity for the drag, extrapolated with the previous step's acceleration (an
            # O(dt²) estimate, so the step stays second order without a second force evaluation).
            ax_ = vx + hdt * lx - w_x
            ay_ = vy + hdt * ly - w_y
            az_ = vz + hdt * lz - w_z
            # Air-relative velocity in body axes (R^T v_air).
            ubx = r00 * ax_ + r10 * ay_ + r20 * az_
            uby = r01 * ax_ + r11 * ay_ + r21 * az_
            ubz = r02 * ax_ + r12 * ay_ + r22 * az_
            speed = math.sqrt(ubx * ubx + uby * uby + ubz * ubz)
            c_rot = cd * (m0 + m1 + m2 + m3 + m4 + m5)
            fbx = -(c_rot + bx * speed) * ubx
            fby = -(c_rot + by * speed) * uby
            fbz = thrust - bz * speed * ubz
            acc_x = (r00 * fbx + r01 * fby + r02 * fbz) * inv_m
            acc_y = (r10 * fbx + r11 * fby + r12 * fbz) * inv_m
            acc_z = (r20 * fbx + r21 * fby + r22 * fbz) * inv_m - grav

            nvx, nvy, nvz = vx + acc_x * dt, vy + acc_y * dt, vz + acc_z * dt
            px, py, pz = px + 0.5 * (vx + nvx) * dt, py + 0.5 * (vy + nvy) * dt, pz + 0.5 * (vz + nvz) * dt

            on_ground = False
            if pz <= 0.0:
                pz = 0.0
                if nvz < 0.0:
                    nvz = 0.0
                if acc_z <= 0.0:
                    # Resting on the gear: no sliding, no tipping; keep the heading.
                    on_ground = True
                    nvx = nvy = nvz = 0.0
                    wx = wy = wz = 0.0
                    yaw = math.atan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))
                    qw, qx, qy, qz = math.cos(0.5 * yaw), 0.0, 0.0, math.sin(0.5 * yaw)
            lx, ly, lz = (nvx - vx) / dt, (nvy - vy) / dt, (nvz - vz) / dt
            vx, vy, vz = nvx, nvy, nvz
        self._on_ground = on_ground
        self._rotors = [o0, o1, o2, o3, o4, o5]
        self._w = [wx, wy, wz]
        self._q = (qw, qx, qy, qz)
        self._acc_prev = (lx, ly, lz)
        self._v = [vx, vy, vz]
        self._p = [px, py, pz]
