"""Linear MPC position controller (the structure of ETH's mav_linear_mpc) producing attitude and thrust
references for the low-level attitude loop.

Units: SI (m, s, rad, N). Frames: site frame z up, body FLU (aerial_common.frames). Roll and pitch are the
ZYX Euler angles of `world_from_body = Rz(ψ) Ry(θ) Rx(φ)`.

Model (yaw-free frame). The MPC works in the heading frame h = Rz(ψ̂)ᵀ·site, ψ̂ the estimated yaw, so the
translational dynamics do not depend on yaw. The thrust direction is R e_z; in the heading frame
Ry(θ) Rx(φ) e_z = (sin θ cos φ, −sin φ, cos θ cos φ). Linearised about hover (thrust m·g, φ = θ = 0):

    ṗ   = v
    v̇_x =  g·θ − D_x v_x + d_x          positive pitch tilts the nose down and accelerates +x_h
    v̇_y = −g·φ − D_y v_y + d_y          positive roll (right side down) accelerates −y_h
    v̇_z =  a_z − D_z v_z + d_z
    φ̇   = (k_φ φ_cmd − φ)/τ_φ + d_φ      first-order closed attitude loop (τ, gain from config)
    θ̇   = (k_θ θ_cmd − θ)/τ_θ + d_θ

In the site frame that is ẍ ≈ g(cos ψ·θ + sin ψ·φ), ÿ ≈ g(sin ψ·θ − cos ψ·φ).
State x = (p_h, v_h, φ, θ) (8), input u = (φ_cmd, θ_cmd, a_z) (3) where a_z (m/s²) is the collective
vertical acceleration above hover: the command's thrust is T = m(g + a_z)/(cos φ̂ cos θ̂) N along body z,
φ̂, θ̂ the estimated attitude. D is an optional linear drag (1/s).

Disturbances w = (d_x, d_y, d_z, d_φ, d_θ): external accelerations (wind, model error; m/s², kept in the
site frame between steps) and attitude-loop offsets (rad/s; they absorb gain and trim errors of the attitude
loop). A steady-state Kalman filter on the model augmented with w, fed the estimated position, velocity and
roll/pitch and the applied inputs, estimates them. Each measured channel that must be offset-free has its
integrating disturbance (Pannocchia & Rawlings' offset-free conditions), so a constant wind and a wrong
attitude-loop gain both leave no steady position offset.

Tracking: the reference is sampled at t + k·dt, k = 0..N. For each sample the target (x_ref, u_ref) is the
quasi-steady state that makes the model's velocity derivative equal the reference acceleration under the
estimated disturbance (steady-state target calculation with acceleration feed-forward). The QP, condensed
onto the N·3 inputs, minimises

    Σ_{k=1}^{N−1} |x_k − x_ref,k|²_Q + Σ_{k=0}^{N−1} |u_k − u_ref,k|²_R + |δu_k − δu_{k−1}|²_{R_Δ} + V_f

with δu_k = u_k − u_ref,k (the first difference is u_0 − u_prev, the input applied last) and V_f the
infinite-horizon cost of [x_N − x_ref,N; δu_{N−1}] from the DARE of the model augmented with the previous
input, so the input-rate weight R_Δ (the paper's "weight on angular rate") shapes the tail too. Inputs are
boxed: |φ_cmd|, |θ_cmd| ≤ max tilt, a_z within the thrust limits at full tilt. OSQP is set up once (sparse,
block-diagonal Hessian: the axes decouple); each step updates only q and warm-starts from the last solution.
A failed or late solve falls back to the LQR of the same augmented model with the same targets, saturated,
and is counted.

Yaw is handled outside the MPC: the reference yaw is followed through a rate limiter with wrap-around, and the
roll/pitch commands are re-expressed in the commanded yaw frame so the thrust direction the MPC chose is the
one the attitude loop builds from (roll, pitch, yaw_cmd).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np
import osqp
import scipy.linalg as sla
import scipy.sparse as sp
from numpy.typing import NDArray

from aerial_common.config import spec
from aerial_common.errors import ConfigError
from aerial_common.frames import wrap_angle
from flightsim.interfaces import AttitudeCommand, NavEstimate, Reference

F64 = NDArray[np.float64]

__all__ = ["MpcConfig", "MpcStats", "QpProblem", "LinearMpc", "hover_model", "discretise"]

NX, NU, NW, NY = 8, 3, 5, 8  # states, inputs, disturbances, observer measurements (p, v, φ, θ)
_OK_STATUS = {int(osqp.SolverStatus.OSQP_SOLVED)}
_INACCURATE_STATUS = int(osqp.SolverStatus.OSQP_SOLVED_INACCURATE)


@dataclass(frozen=True)
class MpcConfig:
    """Linear MPC tuning. Weights are per unit² of the state/input (m, m/s, rad, m/s²)."""

    rate_hz: float = spec(100.0, lo=5.0, hi=1000.0, doc="control rate; update() decimates faster calls")
    horizon_steps: int = spec(20, lo=2, hi=100, doc="prediction horizon N")
    dt_s: float = spec(0.1, lo=0.005, hi=1.0, doc="prediction sampling time")
    q_position: tuple[float, ...] = spec((40.0, 40.0, 60.0), lo=0.0, hi=1e6, doc="x, y, z")
    q_velocity: tuple[float, ...] = spec((20.0, 20.0, 30.0), lo=0.0, hi=1e6, doc="x, y, z")
    q_attitude: tuple[float, ...] = spec((5.0, 5.0), lo=0.0, hi=1e6, doc="roll, pitch")
    r_input: tuple[float, ...] = spec((100.0, 100.0, 1.0), lo=1e-6, hi=1e6, doc="roll cmd, pitch cmd, a_z")
    r_delta: tuple[float, ...] = spec(
        (100.0, 100.0, 0.5),
        lo=0.0,
        hi=1e6,
        doc="input-rate weight (per step of dt); raise it for smoother attitude in gusts",
    )
    roll_tau_s: float = spec(0.257, lo=0.01, hi=2.0, doc="closed attitude loop time constant")
    roll_gain: float = spec(0.75, lo=0.1, hi=2.0, doc="closed attitude loop static gain")
    pitch_tau_s: float = spec(0.259, lo=0.01, hi=2.0)
    pitch_gain: float = spec(0.78, lo=0.1, hi=2.0)
    drag_per_s: tuple[float, ...] = spec((0.0, 0.0, 0.0), lo=0.0, hi=10.0, doc="linear drag x, y, z")
    max_tilt_rad: float = spec(
        0.5,
        lo=0.02,
        hi=1.0,
        doc="bound on |roll cmd| and |pitch cmd|; keep it within the attitude loop's tilt limit",
    )
    min_thrust_to_weight: float = spec(0.3, lo=0.0, hi=1.0)
    max_thrust_to_weight: float = spec(1.8, lo=1.05, hi=5.0, doc="capped by max_thrust_n if given")
    max_yaw_rate_radps: float = spec(1.0, lo=0.01, hi=10.0, doc="rate limit of the yaw command")
    use_disturbance_observer: bool = spec(True)
    obs_position_sigma_m: float = spec(0.05, lo=1e-5, hi=10.0, doc="measurement noise of the estimate")
    obs_velocity_sigma_mps: float = spec(0.1, lo=1e-5, hi=10.0)
    obs_attitude_sigma_rad: float = spec(0.01, lo=1e-5, hi=1.0)
    obs_accel_noise: float = spec(0.1, lo=1e-5, hi=100.0, doc="m/s²/√Hz, unmodelled acceleration")
    obs_attitude_noise: float = spec(0.05, lo=1e-5, hi=10.0, doc="rad/s/√Hz, unmodelled attitude motion")
    obs_disturbance_rw: float = spec(1.0, lo=1e-5, hi=100.0, doc="m/s²/√s, random walk of d_xyz")
    obs_attitude_disturbance_rw: float = spec(0.05, lo=1e-5, hi=10.0, doc="rad/s/√s, of d_φ, d_θ")
    max_disturbance_mps2: float = spec(6.0, lo=0.0, hi=50.0, doc="clamp on the estimated d_xyz")
    max_attitude_disturbance_radps: float = spec(0.5, lo=0.0, hi=10.0)
    osqp_eps_abs: float = spec(1e-5, lo=1e-9, hi=1.0)
    osqp_eps_rel: float = spec(1e-5, lo=0.0, hi=1.0)
    osqp_max_iter: int = spec(200, lo=1, hi=100000)
    osqp_check_termination: int = spec(5, lo=1, hi=1000, doc="iterations between termination checks")
    osqp_time_limit_s: float = spec(
        0.0,
        lo=0.0,
        hi=1.0,
        doc="OSQP wall-clock limit; 0 disables it so a simulation is bit-reproducible (max_iter bounds work)",
    )
    accept_inaccurate: bool = spec(True, doc="use OSQP's 'solved inaccurate' result instead of the fallback")

    def validate(self) -> None:
        for name, n in (("q_position", 3), ("q_velocity", 3), ("q_attitude", 2), ("r_input", 3)):
            if len(getattr(self, name)) != n:
                raise ValueError(f"{name} must have {n} elements")
        for name in ("r_delta", "drag_per_s"):
            if len(getattr(self, name)) != 3:
                raise ValueError(f"{name} must have 3 elements")
        if self.min_thrust_to_weight >= 1.0:
            raise ValueError("min_thrust_to_weight must be below 1 (hover)")
        if self.max_thrust_to_weight * math.cos(self.max_tilt_rad) ** 2 <= 1.0:
            raise ValueError("max_thrust_to_weight·cos²(max_tilt_rad) must exceed 1 to hover at full tilt")
        if self.dt_s < 1.0 / self.rate_hz - 1e-12:
            raise ValueError("dt_s must not be shorter than the control period 1/rate_hz")


@dataclass
class MpcStats:
    """Running statistics of the controller (mutable, updated by LinearMpc)."""

    solve_times_s: list[float] = field(default_factory=list)  # wall time of q update + OSQP solve
    iterations: list[int] = field(default_factory=list)
    updates: int = 0
    fallbacks: int = 0
    last_status: str = "none"

    def solve_time_percentiles_s(self, pct: tuple[float, ...] = (50.0, 99.0)) -> F64:
        if not self.solve_times_s:
            return np.full(len(pct), np.nan)
        return np.percentile(np.asarray(self.solve_times_s), pct)


@dataclass(frozen=True)
class QpProblem:
    """One step's QP in OSQP form: min ½xᵀPx + qᵀx s.t. l ≤ Ax ≤ u (P upper triangle, CSC)."""

    p: sp.csc_matrix
    q: F64
    a: sp.csc_matrix
    l: F64
    u: F64


def hover_model(cfg: MpcConfig, gravity: float = 9.81) -> tuple[F64, F64, F64]:
    """Continuous-time (A, B, E) of the hover-linearised model in the module docstring: ẋ = Ax + Bu + Ew."""
    a = np.zeros((NX, NX))
    b = np.zeros((NX, NU))
    e = np.zeros((NX, NW))
    a[0:3, 3:6] = np.eye(3)
    a[3:6, 3:6] = -np.diag(cfg.drag_per_s)
    a[3, 7] = gravity
    a[4, 6] = -gravity
    b[5, 2] = 1.0
    a[6, 6] = -1.0 / cfg.roll_tau_s
    a[7, 7] = -1.0 / cfg.pitch_tau_s
    b[6, 0] = cfg.roll_gain / cfg.roll_tau_s
    b[7, 1] = cfg.pitch_gain / cfg.pitch_tau_s
    e[3:8, 0:5] = np.eye(5)
    return a, b, e


def discretise(a: F64, b: F64, dt: float) -> tuple[F64, F64]:
    """Exact zero-order-hold discretisation through the matrix exponential of [[A, B], [0, 0]]·dt."""
    n, m = b.shape
    blk = np.zeros((n + m, n + m))
    blk[:n, :n] = a
    blk[:n, n:] = b
    phi = sla.expm(blk * dt)
    return phi[:n, :n], phi[:n, n:]


def _augmented_lqr(ad: F64, bd: F64, q: F64, r: F64, r_delta: F64) -> tuple[F64, F64]:
    """DARE of the model augmented with the previous input, ξ = [x; u_prev], cost |x|²_Q + |u|²_R +
    |u − u_prev|²_{R_Δ}. Returns (P_ξ, K_ξ) with u = −K_ξ ξ."""
    n, m = bd.shape
    a_x = np.zeros((n + m, n + m))
    a_x[:n, :n] = ad
    b_x = np.vstack([bd, np.eye(m)])
    q_x = sla.block_diag(q, r_delta)
    r_x = r + r_delta
    s_x = np.vstack([np.zeros((n, m)), -r_delta])
    p = sla.solve_discrete_are(a_x, b_x, q_x, r_x, s=s_x)
    k = np.linalg.solve(r_x + b_x.T @ p @ b_x, b_x.T @ p @ a_x + s_x.T)
    return p, k


class _Condensed:
    """The condensed QP: min ½UᵀHU + (F·π)ᵀU over U = (u_0..u_{N−1}), π = (x0, w, X_ref, U_ref, u_prev)."""

    def __init__(self, ad: F64, bd: F64, ed: F64, q: F64, r: F64, r_delta: F64, p_term: F64, n: int):
        nx, nu, nw = NX, NU, NW
        self.n = n
        nU = n * nu
        # Prediction x_k = Φ_k x0 + Γ_k U + Γw_k w, k = 1..N.
        phi = np.zeros((n * nx, nx))
        gam = np.zeros((n * nx, nU))
        gamw = np.zeros((n * nx, nw))
        a_pow = np.eye(nx)
        for k in range(1, n + 1):
            rows = slice((k - 1) * nx, k * nx)
            prev_gamw = gamw[(k - 2) * nx : (k - 1) * nx] if k > 1 else np.zeros((nx, nw))
            gamw[rows] = ad @ prev_gamw + ed
            if k > 1:
                gam[rows, : (k - 1) * nu] = ad @ gam[(k - 2) * nx : (k - 1) * nx, : (k - 1) * nu]
            gam[rows, (k - 1) * nu : k * nu] = bd
            a_pow = ad @ a_pow
            phi[rows] = a_pow
        self.phi, self.gam, self.gamw = phi, gam, gamw

        # Parameter layout of π.
        self.i_x0 = slice(0, nx)
        self.i_w = slice(nx, nx + nw)
        self.i_xr = slice(nx + nw, nx + nw + n * nx)
        self.i_ur = slice(self.i_xr.stop, self.i_xr.stop + nU)
        self.i_up = slice(self.i_ur.stop, self.i_ur.stop + nu)
        n_par = self.i_up.stop

        g_blocks: list[F64] = []
        h_blocks: list[F64] = []
        w_blocks: list[F64] = []

        def add(g: F64, h: F64, weight: F64) -> None:
            g_blocks.append(g)
            h_blocks.append(h)
            w_blocks.append(weight)

        def state_residual(k: int) -> tuple[F64, F64]:
            rows = slice((k - 1) * nx, k * nx)
            h = np.zeros((nx, n_par))
            h[:, self.i_x0] = phi[rows]
            h[:, self.i_w] = gamw[rows]
            h[:, self.i_xr.start + (k - 1) * nx : self.i_xr.start + k * nx] = -np.eye(nx)
            return gam[rows], h

        def input_residual(k: int) -> tuple[F64, F64]:
            g = np.zeros((nu, nU))
            g[:, k * nu : (k + 1) * nu] = np.eye(nu)
            h = np.zeros((nu, n_par))
            h[:, self.i_ur.start + k * nu : self.i_ur.start + (k + 1) * nu] = -np.eye(nu)
            return g, h

        for k in range(1, n):
            add(*state_residual(k), q)
        gx, hx = state_residual(n)
        gu, hu = input_residual(n - 1)
        add(np.vstack([gx, gu]), np.vstack([hx, hu]), p_term)
        for k in range(n):
            add(*input_residual(k), r)
        # Rate of the input deviation; the first difference is u_0 − u_prev.
        for k in range(n):
            g, h = input_residual(k)
            if k == 0:
                h = np.zeros((nu, n_par))
                h[:, self.i_up] = -np.eye(nu)
            else:
                g_prev, h_prev = input_residual(k - 1)
                g, h = g - g_prev, h - h_prev
            add(g, h, r_delta)

        g_all = np.vstack(g_blocks)
        h_all = np.vstack(h_blocks)
        w_all = sla.block_diag(*w_blocks)
        hess = g_all.T @ w_all @ g_all
        hess = 0.5 * (hess + hess.T)
        # Exact zeros stay zeros (the axes are decoupled); drop round-off so OSQP sees the block structure.
        hess[np.abs(hess) < 1e-12 * np.abs(hess).max()] = 0.0
        self.hessian = hess
        self.f = g_all.T @ w_all @ h_all

    def predict(self, x0: F64, w: F64, u: F64) -> F64:
        """Predicted states x_1..x_N (N, 8) for the stacked inputs u."""
        return (self.phi @ x0 + self.gam @ u + self.gamw @ w).reshape(self.n, NX)


class _DisturbanceObserver:
    """Steady-state Kalman filter on s = (p, v, φ, θ, d_xyz, d_φ, d_θ) in the heading frame of each step.

    Between steps the state is kept in the heading frame of the last step together with that heading, and
    the prediction is rotated into the new heading frame: p, v and d_xyz stay fixed to the site (the wind
    is), so a yaw turn does not carry the disturbance round with the body. `state_site` reads it in the
    site frame."""

    def __init__(self, cfg: MpcConfig, a: F64, b: F64, e: F64, period_s: float) -> None:
        ns = NX + NW
        self._a_c = np.zeros((ns, ns))
        self._a_c[:NX, :NX] = a
        self._a_c[:NX, NX:] = e
        self._b_c = np.vstack([b, np.zeros((NW, NU))])
        self._cache: dict[float, tuple[F64, F64]] = {}
        ad, bd = self._matrices(period_s)
        c = np.zeros((NY, ns))
        c[:, :NX] = np.eye(NX)
        qc = np.concatenate(
            [
                np.full(3, 1e-6),
                np.full(3, cfg.obs_accel_noise**2),
                np.full(2, cfg.obs_attitude_noise**2),
                np.full(3, cfg.obs_disturbance_rw**2),
                np.full(2, cfg.obs_attitude_disturbance_rw**2),
            ]
        )
        r = np.diag(
            np.concatenate(
                [
                    np.full(3, cfg.obs_position_sigma_m**2),
                    np.full(3, cfg.obs_velocity_sigma_mps**2),
                    np.full(2, cfg.obs_attitude_sigma_rad**2),
                ]
            )
        )
        # First-order discretisation of the white process noise (Q_d ≈ Q_c·dt) is ample for a tuning knob.
        p = sla.solve_discrete_are(ad.T, c.T, np.diag(qc * period_s), r)
        self.gain = p @ c.T @ np.linalg.inv(c @ p @ c.T + r)
        self._c = c
        self._d_max = cfg.max_disturbance_mps2
        self._datt_max = cfg.max_attitude_disturbance_radps
        self.state_heading = np.zeros(ns)  # in the heading frame of the last step
        self.heading = (1.0, 0.0)  # that heading as (cos ψ, sin ψ)
        self.initialised = False

    @property
    def state_site(self) -> F64:
        """The state with p, v and d_xyz in the site frame; attitude parts as they are."""
        return np.array(self._rotate(self.state_heading.tolist(), *self.heading))

    def _matrices(self, dt: float) -> tuple[F64, F64]:
        key = round(dt, 6)
        hit = self._cache.get(key)
        if hit is None:
            hit = discretise(self._a_c, self._b_c, key)
            if len(self._cache) < 32:
                self._cache[key] = hit
        return hit

    @staticmethod
    def _rotate(s: list[float], c: float, sn: float) -> list[float]:
        """Rotate the vector parts (p, v, d_xyz) of s about z by the angle of (cos, sin) = (c, sn); roll,
        pitch and d_φ, d_θ are frame-free here. On Python floats: the frames differ by a yaw only, and a
        numpy call on a 3-vector costs more than these few products."""
        out = list(s)
        for i in (0, 3, 8):
            x, y = s[i], s[i + 1]
            out[i] = c * x - sn * y
            out[i + 1] = sn * x + c * y
        return out

    def reset(self, y_heading: F64, heading: tuple[float, float]) -> None:
        """Start from the measurement y (p, v, φ, θ), given in the heading frame `heading` (cos ψ, sin ψ),
        with zero disturbances."""
        self.state_heading[:] = 0.0
        self.state_heading[:NY] = y_heading
        self.heading = heading
        self.initialised = True

    def step(self, dt: float, u_prev: F64, y_heading: F64, heading: tuple[float, float]) -> None:
        """Predict over dt with the input applied in the previous heading frame, then correct with the
        measurement y (p, v, φ, θ) given in the current heading frame `heading` (cos ψ, sin ψ)."""
        ad, bd = self._matrices(dt)
        cp, sp = self.heading
        c, sn = heading
        s_pred = (ad @ self.state_heading + bd @ u_prev).tolist()
        # From the previous heading frame to the current one: a rotation by ψ_prev − ψ.
        s_h = np.array(self._rotate(s_pred, cp * c + sp * sn, sp * c - cp * sn))
        s_h += self.gain @ (y_heading - s_h[:NY])
        dx, dy, dz = s_h[8:11].tolist()
        norm = math.sqrt(dx * dx + dy * dy + dz * dz)
        if norm > self._d_max:
            s_h[8:11] *= self._d_max / norm
        lim = self._datt_max
        s_h[11:13] = np.minimum(np.maximum(s_h[11:13], -lim), lim)
        self.state_heading = s_h
        self.heading = heading

    def disturbance_heading(self, heading: tuple[float, float]) -> F64:
        """(d_xyz in the heading frame `heading` = (cos ψ, sin ψ), d_φ, d_θ)."""
        if heading == self.heading:
            return self.state_heading[NX:].copy()
        cp, sp = self.heading
        c, sn = heading
        cr, sr = cp * c + sp * sn, sp * c - cp * sn  # rotation by ψ_state − ψ
        dx, dy, dz, d_roll, d_pitch = self.state_heading[NX:].tolist()
        return np.array([cr * dx - sr * dy, sr * dx + cr * dy, dz, d_roll, d_pitch])


def _rpy(world_from_body: F64) -> tuple[float, float, float]:
    """ZYX roll, pitch, yaw, as aerial_common.frames.rpy_from_rotation; written out because scipy's
    Rotation round trip costs several times the QP solve at this rate."""
    r = world_from_body
    pitch = -math.asin(max(-1.0, min(1.0, float(r[2, 0]))))
    return math.atan2(float(r[2, 1]), float(r[2, 2])), pitch, math.atan2(float(r[1, 0]), float(r[0, 0]))


class LinearMpc:
    """Linear MPC position controller; implements flightsim.interfaces.Controller.

    `update(t, estimate, reference)` flies on the estimate only and returns the roll, pitch, yaw and
    collective thrust (N, along body z) for the attitude loop. Calls faster than `cfg.rate_hz` return the
    held command. `max_thrust_n` (the vehicle's limit) caps `cfg.max_thrust_to_weight`·m·g when given."""

    def __init__(
        self,
        cfg: MpcConfig,
        mass_kg: float,
        gravity: float = 9.81,
        *,
        max_thrust_n: float | None = None,
    ) -> None:
        cfg.validate()
        if mass_kg <= 0.0:
            raise ConfigError(f"mass_kg must be positive, got {mass_kg}")
        self.cfg = cfg
        self.mass_kg = float(mass_kg)
        self.gravity = float(gravity)
        self.period_s = 1.0 / cfg.rate_hz
        n = cfg.horizon_steps

        weight_n = self.mass_kg * self.gravity
        thrust_max = cfg.max_thrust_to_weight * weight_n
        if max_thrust_n is not None:
            thrust_max = min(thrust_max, float(max_thrust_n))
        self._cos2_tilt = math.cos(cfg.max_tilt_rad) ** 2  # worst cos φ·cos θ with both at the bound
        if thrust_max * self._cos2_tilt <= weight_n:
            raise ConfigError(
                f"max thrust {thrust_max:.1f} N cannot hold {self.mass_kg} kg "
                f"at max_tilt_rad {cfg.max_tilt_rad}"
            )
        self.thrust_limits_n = (cfg.min_thrust_to_weight * weight_n, thrust_max)
        # a_z bounds chosen so the tilt-compensated thrust stays within limits at any tilt up to max_tilt.
        az_lo = self.thrust_limits_n[0] / self.mass_kg - self.gravity
        az_hi = thrust_max * self._cos2_tilt / self.mass_kg - self.gravity
        self.u_min = np.array([-cfg.max_tilt_rad, -cfg.max_tilt_rad, az_lo])
        self.u_max = np.array([cfg.max_tilt_rad, cfg.max_tilt_rad, az_hi])

        a, b, e = hover_model(cfg, self.gravity)
        self._a_c, self._b_c, self._e_c = a, b, e
        ae = np.hstack([b, e])
        ad, bed = discretise(a, ae, cfg.dt_s)
        self.a_d, self.b_d, self.e_d = ad, bed[:, :NU], bed[:, NU:]
        q = np.diag([*cfg.q_position, *cfg.q_velocity, *cfg.q_attitude])
        r = np.diag(cfg.r_input)
        r_delta = np.diag(cfg.r_delta)
        self.p_terminal, self.k_lqr = _augmented_lqr(self.a_d, self.b_d, q, r, r_delta)
        self._qp_data = _Condensed(self.a_d, self.b_d, self.e_d, q, r, r_delta, self.p_terminal, n)

        # Quasi-steady targets: solve rows v̇ (3) and φ̇, θ̇ (2) of ẋ = Ax + Bu + Ew for (φ, θ, u).
        m_ss = np.hstack([a[3:8, 6:8], b[3:8, :]])
        self._m_ss_inv = np.linalg.inv(m_ss)
        self._a_ss_pv = a[3:8, 0:6]
        self._e_ss = e[3:8, :]
        # The same targets as one linear map per horizon sample, in row form: [x_ref; u_ref]ᵀ (11) =
        # [p_h, v_h, a_h]ᵀ (9) · W + bᵀ(w), with b(w) = −M⁻¹ E w on the (φ, θ, u) part.
        k_ss = np.vstack([-self._a_ss_pv.T, np.eye(3, 5)]) @ self._m_ss_inv.T  # (9, 5)
        self._w_targets = np.hstack([np.eye(9, 6), k_ss])  # (9, 11)
        self._b_targets = np.zeros((NW, NX + NU))
        self._b_targets[:, 6:] = -(self._m_ss_inv @ self._e_ss).T  # bᵀ = wᵀ · this
        self._horizon_s = cfg.dt_s * np.arange(n + 1)
        # blockdiag(Rz(ψ̂), Rz(ψ̂), Rz(ψ̂)) for rows [p, v, a]; its xy entries are written each step.
        self._rot9 = np.eye(9)
        self._rot9_idx = np.array(
            [[9 * (i + r) + i + k for r, k in ((0, 0), (0, 1), (1, 0), (1, 1))] for i in (0, 3, 6)]
        ).ravel()

        self._observer = _DisturbanceObserver(cfg, a, b, e, self.period_s)

        n_u = n * NU
        self._lb = np.tile(self.u_min, n)
        self._ub = np.tile(self.u_max, n)
        self._p_csc = sp.triu(sp.csc_matrix(self._qp_data.hessian), format="csc")
        self._a_csc = sp.identity(n_u, format="csc")
        self._q = np.zeros(n_u)
        self._qp = osqp.OSQP()
        self._qp.setup(
            P=self._p_csc,
            q=self._q,
            A=self._a_csc,
            l=self._lb,
            u=self._ub,
            verbose=False,
            eps_abs=cfg.osqp_eps_abs,
            eps_rel=cfg.osqp_eps_rel,
            max_iter=cfg.osqp_max_iter,
            check_termination=cfg.osqp_check_termination,
            time_limit=cfg.osqp_time_limit_s if cfg.osqp_time_limit_s > 0.0 else 1e10,  # OSQP's 'off'
            polishing=False,
            warm_starting=True,
        )
        # OSQP counts the setup time into the first solve's time limit: spend the first solve here.
        self._qp.solve(raise_error=False)

        self._par = np.zeros(self._qp_data.i_up.stop)
        self.stats = MpcStats()
        self._u_prev = np.zeros(NU)
        self._yaw_cmd: float | None = None
        self._t_last: float | None = None
        self._last_cmd: AttitudeCommand | None = None
        self._last_x0 = np.zeros(NX)
        self._last_w = np.zeros(NW)
        self._last_u = np.zeros(n_u)

    # ---------------------------------------------------------------- public read-outs
    @property
    def disturbance_site_mps2(self) -> F64:
        """Estimated external acceleration (site frame, m/s²); zeros without the observer."""
        return self._observer.state_site[NX : NX + 3].copy()

    @property
    def attitude_disturbance_radps(self) -> F64:
        """Estimated attitude-loop offsets (d_φ, d_θ), rad/s."""
        return self._observer.state_site[NX + 3 :].copy()

    @property
    def yaw_command_rad(self) -> float | None:
        return self._yaw_cmd

    def predicted_states(self) -> F64:
        """The last step's predicted (p, v, φ, θ) at t + k·dt, k = 1..N, in the heading frame of that step."""
        return self._qp_data.predict(self._last_x0, self._last_w, self._last_u)

    def predicted_inputs(self) -> F64:
        """The last step's planned (φ_cmd, θ_cmd, a_z) over the horizon (N, 3), heading frame."""
        return self._last_u.reshape(self.cfg.horizon_steps, NU).copy()

    def last_qp(self) -> QpProblem:
        """The QP the last update solved (for benchmarks and debugging)."""
        return QpProblem(self._p_csc, self._q.copy(), self._a_csc, self._lb.copy(), self._ub.copy())

    # ---------------------------------------------------------------- the loop
    def update(self, t: float, estimate: NavEstimate, reference: Reference) -> AttitudeCommand:
        """One control step at time t (s, non-decreasing); returns the held command between periods."""
        if self._t_last is not None and self._last_cmd is not None:
            if t < self._t_last - 1e-9:
                raise ValueError(f"update() time went backwards: {t} after {self._t_last}")
            if t < self._t_last + self.period_s - 1e-9:
                return self._last_cmd
        dt_since = self.period_s if self._t_last is None else t - self._t_last
        self._t_last = t
        cfg = self.cfg
        n = cfg.horizon_steps

        wfb = estimate.world_from_body
        roll, pitch, yaw = _rpy(wfb)
        heading = (math.cos(yaw), math.sin(yaw))  # site_from_heading = Rz(ψ̂)
        c, sn = heading
        px, py, pz = estimate.position_m.tolist()
        vx, vy, vz = estimate.velocity_mps.tolist()
        x0 = np.array(
            [c * px + sn * py, -sn * px + c * py, pz, c * vx + sn * vy, -sn * vx + c * vy, vz, roll, pitch]
        )

        obs = self._observer
        if cfg.use_disturbance_observer:
            if not obs.initialised:
                obs.reset(x0, heading)
            else:
                obs.step(dt_since, self._u_prev, x0, heading)
            w = obs.disturbance_heading(heading)
        else:
            w = np.zeros(NW)

        # Reference over the horizon, in the heading frame, and its quasi-steady targets.
        ts = t + self._horizon_s
        sample_many = getattr(reference, "sample_many", None)
        if sample_many is not None:  # one vectorised call: 20× cheaper than sampling point by point
            many = sample_many(ts)
            pos_s, vel_s, acc_s, yaw0 = (
                many.position_m,
                many.velocity_mps,
                many.acceleration_mps2,
                many.yaw_rad[0],
            )
        else:
            samples = [reference.sample(tk) for tk in ts]
            pos_s = np.array([s.position_m for s in samples])
            vel_s = np.array([s.velocity_mps for s in samples])
            acc_s = np.array([s.acceleration_mps2 for s in samples])
            yaw0 = samples[0].yaw_rad
        # Rows k = 0..N of [p_h, v_h, a_h] (each row vector times Rz(ψ̂) is Rz(ψ̂)ᵀ times the column).
        self._rot9.put(self._rot9_idx, (c, -sn, sn, c) * 3)
        pva_h = np.concatenate((pos_s, vel_s, acc_s), axis=1) @ self._rot9
        targets = pva_h @ self._w_targets
        targets += w @ self._b_targets  # (N+1, 11): x_ref (8) | u_ref (3)

        par = self._par
        qd = self._qp_data
        par[qd.i_x0] = x0
        par[qd.i_w] = w
        par[qd.i_xr] = targets[1:, :NX].ravel()
        par[qd.i_ur] = targets[:n, NX:].ravel()
        par[qd.i_up] = self._u_prev

        t0 = time.perf_counter()
        self._q = qd.f @ par
        self._qp.update(q=self._q)
        res = self._qp.solve(raise_error=False)
        self.stats.solve_times_s.append(time.perf_counter() - t0)
        info = res.info
        status = int(info.status_val)
        self.stats.iterations.append(int(info.iter))
        self.stats.last_status = str(info.status)
        self.stats.updates += 1
        ok = status in _OK_STATUS or (cfg.accept_inaccurate and status == _INACCURATE_STATUS)
        u_all = res.x
        if ok and np.isfinite(u_all).all():
            # Clipped as np.clip does (its Python wrapper costs more than the two ufuncs).
            self._last_u = np.minimum(np.maximum(u_all, self._lb), self._ub)
            u0 = self._last_u[:NU].copy()
        else:
            self.stats.fallbacks += 1
            x_ref0, u_ref0 = targets[0, :NX], targets[0, NX:]
            xi = np.concatenate([x0 - x_ref0, self._u_prev - u_ref0])
            u0 = np.minimum(np.maximum(u_ref0 - self.k_lqr @ xi, self.u_min), self.u_max)
            self._last_u = np.tile(u0, n)
        self._last_x0, self._last_w = x0, w
        self._u_prev = u0

        cmd = self._command(u0, yaw, float(wfb[2, 2]), float(yaw0))
        self._last_cmd = cmd
        return cmd

    def _command(self, u0: F64, yaw_est: float, cos_tilt_est: float, yaw_ref: float) -> AttitudeCommand:
        """`cos_tilt_est`: R₂₂ of the estimated attitude, cos φ̂ cos θ̂. Plain floats: this runs at
        the control rate on 3-vectors."""
        cfg = self.cfg
        if self._yaw_cmd is None:
            self._yaw_cmd = yaw_est
        step = cfg.max_yaw_rate_radps * self.period_s
        err = wrap_angle(yaw_ref - self._yaw_cmd)
        self._yaw_cmd = wrap_angle(self._yaw_cmd + min(max(err, -step), step))

        # Thrust direction chosen in the estimated-heading frame, re-expressed in the commanded-yaw frame.
        roll_c, pitch_c, a_z = u0.tolist()
        bx, by, bz = (
            math.sin(pitch_c) * math.cos(roll_c),
            -math.sin(roll_c),
            math.cos(pitch_c) * math.cos(roll_c),
        )
        d_yaw = yaw_est - self._yaw_cmd
        cd, sd = math.cos(d_yaw), math.sin(d_yaw)
        bcx, bcy = cd * bx - sd * by, sd * bx + cd * by  # Rz(ψ̂ − ψ_cmd) b_h
        roll_out = -math.asin(max(-1.0, min(1.0, bcy)))
        pitch_out = math.atan2(bcx, bz)
        lim = cfg.max_tilt_rad
        roll_out = min(max(roll_out, -lim), lim)
        pitch_out = min(max(pitch_out, -lim), lim)

        cos_tilt = max(cos_tilt_est, self._cos2_tilt)  # cos φ̂ cos θ̂, bounded as a_z is
        thrust = self.mass_kg * (self.gravity + a_z) / cos_tilt
        thrust = min(max(thrust, self.thrust_limits_n[0]), self.thrust_limits_n[1])
        return AttitudeCommand(roll_rad=roll_out, pitch_rad=pitch_out, yaw_rad=self._yaw_cmd, thrust_n=thrust)
