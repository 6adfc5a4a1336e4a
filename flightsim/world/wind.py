"""Wind at the inspection site: mean wind with a height profile, Dryden turbulence and discrete gusts.

Units: m/s, m, s. Frame: site frame (z up, metres). Heights are z above the ground (z = 0). Directions are
given as the azimuth the wind blows TOWARD, counter-clockwise from site +x (the site frame has no north
unless a georeference is configured, so no meteorological "from" convention is used here).

Three parts add up:

1. Mean wind: `mean_speed_mps` at `ref_height_m`, optionally scaled with height by the power law
   V(h) = V_ref (h / h_ref)^α (α ≈ 0.10–0.15 over open country), horizontal, along `toward_deg`.
2. Dryden turbulence, MIL-F-8785C low-altitude form (h in feet, 10 ft ≤ h ≤ 1000 ft):
       L_w = h,  L_u = L_v = h / (0.177 + 0.000823 h)^1.2
       σ_w = 0.1 W20,  σ_u = σ_v = σ_w / (0.177 + 0.000823 h)^0.4
   with W20 the wind speed at 20 ft: 15 / 30 / 45 kt for light / moderate / severe turbulence, or taken
   from the mean-wind profile itself (`turbulence = "mean_wind"`), which is how the standard defines it.
   (MIL-HDBK-1797 uses scale lengths half as long; they are not mixed here.) Components are in the
   mean-wind-aligned frame: u along the wind, v horizontal to its left, w vertical, then rotated to site.
   Shaping filters driven by white noise (T = L / V):
       H_u(s) ∝ 1 / (1 + T_u s),   H_v,w(s) ∝ (1 + √3 T s) / (1 + T s)²
   Each filter is realised in coordinates whose stationary covariance is the identity and is discretised
   exactly for the turbulence step: x_{k+1} = A_d x_k + chol(I − A_d A_dᵀ) n_k, A_d = expm(A Δt). That is
   the exact sampled process (no Euler error, no variance bias at any step), and because the state is
   always unit-white, the filter parameters can change with the vehicle's height without transients.
   The output is scaled by σ(h) at the queried height. Between turbulence samples (default every 10 ms)
   the velocity is interpolated linearly.
   Frozen-turbulence (Taylor) speed V = max(mean wind at h, `airspeed_floor_mps`): the spatial spectrum is
   turned into time by the speed at which the air sweeps past the vehicle. An inspection drone nearly
   hovers, so that speed is the mean wind; in a near calm it would tend to zero and freeze the
   turbulence (infinite time constants), hence the floor.
3. Discrete gusts, MIL-F-8785C (1 − cos) shape: v = V_m/2 (1 − cos(π t / t_ramp)) rising over t_ramp, held
   at V_m for t_hold, falling symmetrically (t_hold = 0 gives the full-wave 1 − cos pulse). The standard
   gives the ramp as a length d_m swept at V (t_ramp = d_m / V); it is given in seconds here because the
   vehicle hovers. Gusts arrive as a Poisson process, with amplitude, ramp and hold drawn uniformly from
   their ranges and a horizontal direction spread around the mean wind.

Presets (see `PRESETS`): "calm" (no wind at all), "light" (2.5 m/s, turbulence from that wind), "moderate"
(5 m/s, light MIL turbulence, occasional gusts), "gusty" (the source paper's blade-inspection conditions:
6 m/s at 10 m rising to ≈ 7 m/s at 40 m, moderate MIL turbulence, about one 2–4 m/s gust a minute, so the
wind speed peaks near 13 m/s over a few minutes).

Limits: the turbulence is a single-point time series (no spatial field): one `WindField` is meant for one
vehicle, and its filter time constants follow the height of the latest query (rounded to 0.5 m). Give
each agent its own field (own `rng`) for independent turbulence. No structure-induced wake or tower
shadow; gusts are horizontal.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Literal

import numpy as np
from numpy.typing import NDArray
from scipy.linalg import cholesky, solve_continuous_lyapunov
from scipy.signal import tf2ss

from aerial_common.config import spec
from flightsim.interfaces import WindField

F64 = NDArray[np.float64]

FT_M = 0.3048
KT_MPS = 1852.0 / 3600.0
MIN_ALTITUDE_M = 10.0 * FT_M  # validity of the low-altitude Dryden model
MAX_ALTITUDE_M = 1000.0 * FT_M
W20_BY_SEVERITY_MPS = {"light": 15.0 * KT_MPS, "moderate": 30.0 * KT_MPS, "severe": 45.0 * KT_MPS}

Turbulence = Literal["none", "mean_wind", "light", "moderate", "severe"]
PresetName = Literal["calm", "light", "moderate", "gusty"]


@dataclass(frozen=True)
class WindParams:
    """Fully resolved wind figures (a preset with its overrides applied)."""

    mean_speed_mps: float
    toward_deg: float
    ref_height_m: float
    shear_exponent: float
    turbulence: Turbulence
    turbulence_w20_mps: float | None  # explicit W20; overrides `turbulence` when set
    airspeed_floor_mps: float
    gust_rate_per_min: float
    gust_amplitude_mps: tuple[float, float]
    gust_ramp_s: tuple[float, float]
    gust_hold_s: tuple[float, float]
    gust_direction_spread_deg: float
    turbulence_dt_s: float

    def w20_mps(self) -> float:
        """W20 used for the turbulence intensities (0 when turbulence is off)."""
        if self.turbulence_w20_mps is not None:
            return self.turbulence_w20_mps
        if self.turbulence == "none":
            return 0.0
        if self.turbulence == "mean_wind":
            return self.mean_speed_at(20.0 * FT_M)
        return W20_BY_SEVERITY_MPS[self.turbulence]

    def mean_speed_at(self, height_m: float) -> float:
        h = max(height_m, MIN_ALTITUDE_M)
        if self.shear_exponent == 0.0:
            return self.mean_speed_mps
        return self.mean_speed_mps * (h / self.ref_height_m) ** self.shear_exponent

    def is_calm(self) -> bool:
        return self.mean_speed_mps == 0.0 and self.w20_mps() == 0.0 and self.gust_rate_per_min == 0.0


_BASE = WindParams(
    mean_speed_mps=0.0,
    toward_deg=0.0,
    ref_height_m=10.0,
    shear_exponent=0.0,
    turbulence="none",
    turbulence_w20_mps=None,
    airspeed_floor_mps=1.5,
    gust_rate_per_min=0.0,
    gust_amplitude_mps=(0.0, 0.0),
    gust_ramp_s=(1.0, 3.0),
    gust_hold_s=(0.0, 2.0),
    gust_direction_spread_deg=20.0,
    turbulence_dt_s=0.01,
)

PRESETS: dict[str, WindParams] = {
    "calm": _BASE,
    "light": replace(_BASE, mean_speed_mps=2.5, shear_exponent=0.12, turbulence="mean_wind"),
    "moderate": replace(
        _BASE,
        mean_speed_mps=5.0,
        shear_exponent=0.12,
        turbulence="light",
        gust_rate_per_min=0.5,
        gust_amplitude_mps=(1.0, 3.0),
    ),
    # Calibrated so that, over 4 minutes at 15–40 m, the peak wind speed is 12–14 m/s (median of 16
    # seeds; 10th–90th percentile ≈ 12–15 m/s), the paper's "up to 13 m/s".
    "gusty": replace(
        _BASE,
        mean_speed_mps=6.0,
        shear_exponent=0.10,
        turbulence="moderate",
        gust_rate_per_min=1.0,
        gust_amplitude_mps=(2.0, 4.0),
        gust_ramp_s=(1.0, 3.0),
        gust_hold_s=(0.0, 3.0),
    ),
}


@dataclass(frozen=True)
class WindConfig:
    """A named preset plus optional overrides (None keeps the preset's value)."""

    preset: PresetName = spec("calm", doc="calm | light | moderate | gusty (see flightsim.world.wind)")
    mean_speed_mps: float | None = spec(None, lo=0.0, hi=40.0, doc="mean wind at ref_height_m")
    toward_deg: float | None = spec(
        None, lo=-360.0, hi=360.0, doc="azimuth the wind blows toward, CCW from +x"
    )
    ref_height_m: float | None = spec(None, lo=1.0, hi=300.0)
    shear_exponent: float | None = spec(None, lo=0.0, hi=0.6, doc="power-law α; 0 = same wind at all heights")
    turbulence: Turbulence | None = spec(None, doc="none | mean_wind | light | moderate | severe")
    turbulence_w20_mps: float | None = spec(None, lo=0.0, hi=40.0, doc="explicit W20; wins over `turbulence`")
    airspeed_floor_mps: float | None = spec(None, lo=0.5, hi=20.0, doc="least frozen-turbulence speed")
    gust_rate_per_min: float | None = spec(None, lo=0.0, hi=60.0)
    gust_amplitude_mps: tuple[float, float] | None = spec(None, lo=0.0, hi=30.0)
    gust_ramp_s: tuple[float, float] | None = spec(None, lo=0.05, hi=60.0)
    gust_hold_s: tuple[float, float] | None = spec(None, lo=0.0, hi=60.0)
    gust_direction_spread_deg: float | None = spec(
        None, lo=0.0, hi=180.0, doc="σ of gust azimuth about the wind"
    )
    turbulence_dt_s: float | None = spec(None, lo=1e-3, hi=0.1)

    def resolved(self) -> WindParams:
        if self.preset not in PRESETS:
            raise ValueError(f"unknown wind preset {self.preset!r} (known: {', '.join(PRESETS)})")
        over = {
            name: getattr(self, name)
            for name in WindParams.__dataclass_fields__
            if getattr(self, name, None) is not None
        }
        return replace(PRESETS[self.preset], **over)

    def validate(self) -> None:
        p = self.resolved()
        for name in ("gust_amplitude_mps", "gust_ramp_s", "gust_hold_s"):
            lo, hi = getattr(p, name)
            if lo > hi:
                raise ValueError(f"{name}: lower bound {lo} exceeds upper bound {hi}")


def dryden_low_altitude(height_m: float, w20_mps: float) -> tuple[F64, F64]:
    """MIL-F-8785C low-altitude Dryden intensities σ (u, v, w; m/s) and scale lengths L (u, v, w; m).

    `height_m` is clamped to the model's validity, 10–1000 ft.
    """
    h_ft = min(max(height_m, MIN_ALTITUDE_M), MAX_ALTITUDE_M) / FT_M
    base = 0.177 + 0.000823 * h_ft
    l_u_ft = h_ft / base**1.2
    sigma_w = 0.1 * w20_mps
    sigma_u = sigma_w / base**0.4
    return np.array([sigma_u, sigma_u, sigma_w]), np.array([l_u_ft, l_u_ft, h_ft]) * FT_M


def _sigma_ratio_uw(height_m: float) -> float:
    # σ_u / σ_w of the low-altitude model (plain float: evaluated on every query).
    h_ft = min(max(height_m, MIN_ALTITUDE_M), MAX_ALTITUDE_M) / FT_M
    return (0.177 + 0.000823 * h_ft) ** -0.4


def discrete_gust_shape(t_s: float, ramp_s: float, hold_s: float) -> float:
    """Fraction (0–1) of a MIL-F-8785C (1 − cos) gust at time `t_s` after its onset: rise, hold, fall."""
    if t_s <= 0.0:
        return 0.0
    if t_s < ramp_s:
        return 0.5 * (1.0 - math.cos(math.pi * t_s / ramp_s))
    if t_s <= ramp_s + hold_s:
        return 1.0
    t_fall = t_s - ramp_s - hold_s
    if t_fall < ramp_s:
        return 0.5 * (1.0 + math.cos(math.pi * t_fall / ramp_s))
    return 0.0


@dataclass(frozen=True)
class GustEvent:
    """One discrete gust: onset time, shape durations and peak velocity vector (site frame)."""

    t_start_s: float
    ramp_s: float
    hold_s: float
    peak_mps: tuple[float, float, float]

    @property
    def t_end_s(self) -> float:
        return self.t_start_s + 2.0 * self.ramp_s + self.hold_s

    def velocity(self, t: float) -> tuple[float, float, float]:
        f = discrete_gust_shape(t - self.t_start_s, self.ramp_s, self.hold_s)
        return (f * self.peak_mps[0], f * self.peak_mps[1], f * self.peak_mps[2])


@dataclass(frozen=True)
class _Filters:
    """Exactly discretised unit-variance shaping filters for one height bin."""

    a_u: float
    b_u: float
    a_v: tuple[float, float, float, float]  # 2x2 A_d row-major
    l_v: tuple[float, float, float]  # lower Cholesky of I - A_d A_dᵀ: l11, l21, l22
    c_v: tuple[float, float]
    a_w: tuple[float, float, float, float]
    l_w: tuple[float, float, float]
    c_w: tuple[float, float]


def _second_order_filter(t_s: float, dt: float) -> tuple[tuple, tuple, tuple]:
    # Dryden v/w form (1 + √3 T s) / (1 + T s)^2, rewritten with a stationary state covariance of I.
    a, b, c, _ = tf2ss([math.sqrt(3.0) * t_s, 1.0], [t_s * t_s, 2.0 * t_s, 1.0])
    p = solve_continuous_lyapunov(a, -b @ b.T)
    l_p = cholesky(p, lower=True)
    a_n = np.linalg.solve(l_p, a @ l_p)
    c_n = c @ l_p
    c_n /= np.linalg.norm(c_n)  # unit output variance, since the state covariance is I
    # Both poles sit at −1/T, so A + I/T is nilpotent ((A + I/T)² = 0, Cayley–Hamilton) and the exponential
    # is exactly e^{−dt/T} (I + (A + I/T) dt). Written out rather than scipy.linalg.expm: with a
    # multi-threaded OpenBLAS (the default outside the benches) expm of this 2×2 took ~12 ms a call
    # against ~25 µs single-threaded, and a new height bin needs two; the test suite checks it against expm.
    a_d = math.exp(-dt / t_s) * (np.eye(2) + (a_n + np.eye(2) / t_s) * dt)
    q = np.eye(2) - a_d @ a_d.T
    q = 0.5 * (q + q.T)
    l_q = cholesky(q + 1e-15 * np.eye(2), lower=True)
    return (
        tuple(a_d.ravel().tolist()),
        (float(l_q[0, 0]), float(l_q[1, 0]), float(l_q[1, 1])),
        tuple(c_n.ravel().tolist()),
    )


class CalmWind:
    """No wind at all."""

    def velocity(self, t: float, position_m: F64) -> F64:
        return np.zeros(3)


class SiteWind:
    """Mean wind + Dryden turbulence + discrete gusts. Query with non-decreasing t."""

    _HEIGHT_BIN_M = 0.5
    _NOISE_BLOCK = 4096

    def __init__(self, params: WindParams, rng: np.random.Generator) -> None:
        self.params = params
        self._rng_turb, self._rng_gust = rng.spawn(2)
        toward = math.radians(params.toward_deg)
        self._cos, self._sin = math.cos(toward), math.sin(toward)
        self._w20 = params.w20_mps()
        self._dt = params.turbulence_dt_s
        self._filters: dict[int, _Filters] = {}
        self._noise: list[list[float]] = []
        self._noise_i = 0
        self._t_last = -math.inf
        # Stationary start: the unit-white state is drawn from N(0, I).
        self._x_cur = self._rng_turb.standard_normal(5).tolist() if self._w20 > 0.0 else [0.0] * 5
        self._x_prev = list(self._x_cur)
        self._k_cur = 0  # index of the latest turbulence sample, at t = k dt
        self._t_cur = 0.0
        self.gust_events: list[GustEvent] = []  # every gust drawn so far, in onset order
        self._active: list[GustEvent] = []
        self._t_next_gust = self._draw_gust_interval(0.0)

    # -- turbulence ---------------------------------------------------------------------------------
    def _filters_at(self, height_m: float) -> _Filters:
        key = int(round(min(max(height_m, MIN_ALTITUDE_M), MAX_ALTITUDE_M) / self._HEIGHT_BIN_M))
        f = self._filters.get(key)
        if f is None:
            h = key * self._HEIGHT_BIN_M
            _, scale_m = dryden_low_altitude(h, self._w20)
            v = max(self.params.mean_speed_at(h), self.params.airspeed_floor_mps)
            t_u, t_v, t_w = scale_m / v
            a_u = math.exp(-self._dt / t_u)
            a_v, l_v, c_v = _second_order_filter(float(t_v), self._dt)
            a_w, l_w, c_w = _second_order_filter(float(t_w), self._dt)
            f = _Filters(a_u, math.sqrt(1.0 - a_u * a_u), a_v, l_v, c_v, a_w, l_w, c_w)
            self._filters[key] = f
        return f

    def _advance_turbulence(self, t: float, height_m: float) -> tuple[float, float, float]:
        if self._w20 <= 0.0:
            return (0.0, 0.0, 0.0)
        f = self._filters_at(height_m)
        x = self._x_cur
        while self._t_cur < t:
            if self._noise_i >= len(self._noise):
                self._noise = self._rng_turb.standard_normal((self._NOISE_BLOCK, 5)).tolist()
                self._noise_i = 0
            n = self._noise[self._noise_i]
            self._noise_i += 1
            av, lv, aw, lw = f.a_v, f.l_v, f.a_w, f.l_w
            self._x_prev = x
            x = [
                f.a_u * x[0] + f.b_u * n[0],
                av[0] * x[1] + av[1] * x[2] + lv[0] * n[1],
                av[2] * x[1] + av[3] * x[2] + lv[1] * n[1] + lv[2] * n[2],
                aw[0] * x[3] + aw[1] * x[4] + lw[0] * n[3],
                aw[2] * x[3] + aw[3] * x[4] + lw[1] * n[3] + lw[2] * n[4],
            ]
            self._k_cur += 1
            self._t_cur = self._k_cur * self._dt
        self._x_cur = x
        frac = 1.0 - (self._t_cur - t) / self._dt
        frac = 0.0 if frac < 0.0 else (1.0 if frac > 1.0 else frac)
        p = self._x_prev
        y = [pi + (xi - pi) * frac for pi, xi in zip(p, x)]
        return (
            y[0],
            f.c_v[0] * y[1] + f.c_v[1] * y[2],
            f.c_w[0] * y[3] + f.c_w[1] * y[4],
        )

    # -- gusts --------------------------------------------------------------------------------------
    def _draw_gust_interval(self, t_from: float) -> float:
        rate_per_s = self.params.gust_rate_per_min / 60.0
        if rate_per_s <= 0.0:
            return math.inf
        return t_from + float(self._rng_gust.exponential(1.0 / rate_per_s))

    def _gusts(self, t: float) -> tuple[float, float, float]:
        p = self.params
        while self._t_next_gust <= t:
            g = self._rng_gust
            amp = float(g.uniform(*p.gust_amplitude_mps))
            ramp = float(g.uniform(*p.gust_ramp_s))
            hold = float(g.uniform(*p.gust_hold_s))
            az = math.radians(p.toward_deg) + math.radians(p.gust_direction_spread_deg) * float(
                g.standard_normal()
            )
            ev = GustEvent(self._t_next_gust, ramp, hold, (amp * math.cos(az), amp * math.sin(az), 0.0))
            self.gust_events.append(ev)
            self._active.append(ev)
            self._t_next_gust = self._draw_gust_interval(self._t_next_gust)
        if not self._active:
            return (0.0, 0.0, 0.0)
        self._active = [ev for ev in self._active if ev.t_end_s > t]
        gx = gy = gz = 0.0
        for ev in self._active:
            vx, vy, vz = ev.velocity(t)
            gx, gy, gz = gx + vx, gy + vy, gz + vz
        return (gx, gy, gz)

    # -- WindField ----------------------------------------------------------------------------------
    def velocity(self, t: float, position_m: F64) -> F64:
        if t < self._t_last - 1e-12:
            raise ValueError(f"wind queried at t = {t} s after t = {self._t_last} s; time must not go back")
        self._t_last = t
        h = float(position_m[2])
        mean = self.params.mean_speed_at(h)
        tu, tv, tw = self._advance_turbulence(t, h)
        if self._w20 > 0.0:
            sigma_w = 0.1 * self._w20
            sigma_u = sigma_w * _sigma_ratio_uw(h)
            tu, tv, tw = tu * sigma_u, tv * sigma_u, tw * sigma_w
        along = mean + tu
        gx, gy, gz = self._gusts(t)
        return np.array(
            [along * self._cos - tv * self._sin + gx, along * self._sin + tv * self._cos + gy, tw + gz]
        )


def make_wind(cfg: WindConfig, rng: np.random.Generator) -> WindField:
    """The wind field for `cfg`; a given seed reproduces it exactly for the same query times."""
    params = cfg.resolved()
    if params.is_calm():
        return CalmWind()
    return SiteWind(params, rng)
