"""GNSS receiver on the vehicle: position fixes at a fixed rate, with the errors seen in the field.

Units: metres, seconds. Frame: site frame (origin at anchor A1, z up). The antenna sits at the body origin
(as the UWB tag; log contract), so a fix measures the body position. The log writer turns the fixes into
WGS84 (sensor_msgs/NavSatFix) through the mission's georeference.

Error model per fix:
- a slow, correlated error: a first-order Gauss–Markov process per axis (correlation time `correlation_s`,
  stationary σ: horizontal per axis and vertical), plus white noise; σ of the mode: `standalone` (~1–2 m,
  a consumer receiver) or `rtk` (~2 cm, carrier-phase fixed);
- a masked sky near the structure: `n_satellites` satellites at fixed azimuths and elevations above
  `elevation_mask_deg`, drawn at start; a satellite whose line of sight from the antenna meets the
  structure mesh (open3d occlusion test, the line-of-sight machinery the UWB model uses) is lost. The
  error σ grows as sqrt(n_satellites / n_visible) (fewer satellites, weaker geometry); below
  `min_satellites` there is no fix (logged as NO_FIX); in `rtk` mode below `rtk_min_satellites` the
  solution drops to a float one (σ `rtk_float_sigma_m`);
- multipath near the structure: an extra white error, σ `multipath_sigma_m` at the surface falling
  linearly to zero at `multipath_range_m`.

The receiver reports its model σ (what a receiver's covariance estimate does), not the error it made.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from aerial_common.config import spec
from flightsim.interfaces import GnssFix

F64 = NDArray[np.float64]


@dataclass(frozen=True)
class GnssConfig:
    enabled: bool = spec(False, doc="log GNSS fixes (needs the mission's [georeference])")
    mode: Literal["standalone", "rtk"] = spec("standalone", doc="consumer receiver or RTK fixed")
    rate_hz: float = spec(5.0, lo=0.5, hi=20.0, doc="fixes per second")
    standalone_sigma_h_m: float = spec(1.0, lo=0.0, hi=50.0, doc="standalone: σ per horizontal axis")
    standalone_sigma_v_m: float = spec(1.8, lo=0.0, hi=50.0, doc="standalone: vertical σ")
    rtk_sigma_h_m: float = spec(0.015, lo=0.0, hi=5.0, doc="RTK fixed: σ per horizontal axis")
    rtk_sigma_v_m: float = spec(0.025, lo=0.0, hi=5.0, doc="RTK fixed: vertical σ")
    rtk_float_sigma_m: float = spec(0.3, lo=0.0, hi=10.0, doc="RTK float (too few satellites): σ per axis")
    white_fraction: float = spec(0.2, lo=0.0, hi=1.0, doc="share of the error variance that is white")
    correlation_s: float = spec(60.0, lo=0.1, hi=3600.0, doc="Gauss–Markov correlation time")
    n_satellites: int = spec(12, lo=4, hi=60, doc="satellites above the elevation mask")
    elevation_mask_deg: float = spec(15.0, lo=0.0, hi=60.0)
    min_satellites: int = spec(5, lo=4, hi=60, doc="fewer visible: no fix")
    rtk_min_satellites: int = spec(7, lo=4, hi=60, doc="fewer visible: the RTK solution is a float one")
    multipath_sigma_m: float = spec(0.5, lo=0.0, hi=20.0, doc="extra σ at the structure's surface")
    multipath_range_m: float = spec(10.0, lo=0.1, hi=100.0, doc="multipath fades out at this distance")

    def validate(self) -> None:
        if self.min_satellites > self.n_satellites:
            raise ValueError("min_satellites must not exceed n_satellites")

    def sigmas_m(self) -> tuple[float, float]:
        """(horizontal per axis, vertical) σ of the open-sky solution of the mode."""
        if self.mode == "rtk":
            return self.rtk_sigma_h_m, self.rtk_sigma_v_m
        return self.standalone_sigma_h_m, self.standalone_sigma_v_m


class GnssReceiver:
    """Simulated receiver. `scene`: an open3d `RaycastingScene` of the structure for the sky mask and the
    multipath distance, or None (open sky everywhere)."""

    def __init__(self, cfg: GnssConfig, rng: np.random.Generator, scene: Any = None) -> None:
        cfg.validate()
        self.cfg = cfg
        self._rng = rng
        self._scene = scene
        self._o3d: Any = None
        if scene is not None:
            import open3d as o3d  # lazily: only a mesh-backed model needs it

            self._o3d = o3d
        # Satellites: azimuth uniform, elevation with the density of a uniform sky above the mask.
        az = rng.uniform(0.0, 2.0 * math.pi, cfg.n_satellites)
        s0 = math.sin(math.radians(cfg.elevation_mask_deg))
        el = np.arcsin(rng.uniform(s0, 1.0, cfg.n_satellites))
        self._sky = np.column_stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
        self._period_s = 1.0 / cfg.rate_hz
        self._next_t: float | None = None
        self._t_last: float | None = None
        sig_h, sig_v = cfg.sigmas_m()
        self._gm_sigma = np.sqrt(1.0 - cfg.white_fraction) * np.array([sig_h, sig_h, sig_v])
        self._white_sigma = np.sqrt(cfg.white_fraction) * np.array([sig_h, sig_h, sig_v])
        self._gm = self._gm_sigma * rng.standard_normal(3)  # stationary from the start
        self._float_gm = cfg.rtk_float_sigma_m * rng.standard_normal(3)

    def visible_satellites(self, position_m: ArrayLike) -> int:
        """How many satellites the structure does not hide from `position_m`."""
        if self._scene is None:
            return self.cfg.n_satellites
        p = np.asarray(position_m, dtype=float)
        rays = np.hstack([np.tile(p, (len(self._sky), 1)), self._sky]).astype(np.float32)
        occluded = self._scene.test_occlusions(self._o3d.core.Tensor(rays), tnear=1e-3, nthreads=1).numpy()
        return int(len(self._sky) - occluded.astype(bool).sum())

    def _distance_to_structure(self, p: F64) -> float:
        if self._scene is None:
            return math.inf
        q = self._o3d.core.Tensor(p.reshape(1, 3).astype(np.float32))
        return float(self._scene.compute_distance(q, nthreads=1).numpy()[0])

    def _advance_gm(self, state: F64, sigma: F64 | float, dt: float) -> F64:
        phi = math.exp(-dt / self.cfg.correlation_s)
        return phi * state + np.sqrt(1.0 - phi * phi) * np.asarray(sigma) * self._rng.standard_normal(3)

    def measure(self, t: float, position_m: ArrayLike) -> GnssFix | None:
        """The fix due at `t` (true antenna position `position_m`), or None between fixes."""
        if self._next_t is None:
            self._next_t = t
        if t + 1e-9 < self._next_t:
            return None
        self._next_t += self._period_s
        c = self.cfg
        dt = self._period_s if self._t_last is None else t - self._t_last
        self._t_last = t
        self._gm = self._advance_gm(self._gm, self._gm_sigma, dt)
        self._float_gm = self._advance_gm(self._float_gm, c.rtk_float_sigma_m, dt)
        p = np.asarray(position_m, dtype=float)
        n_vis = self.visible_satellites(p)
        if n_vis < c.min_satellites:
            return GnssFix(t, np.full(3, math.nan), np.full(3, math.nan), "none", n_vis)
        dop = math.sqrt(c.n_satellites / n_vis)
        if c.mode == "rtk" and n_vis < c.rtk_min_satellites:
            status, slow, white = "float", self._float_gm, np.zeros(3)
            sigma = np.full(3, c.rtk_float_sigma_m)
        else:
            status, slow = ("rtk" if c.mode == "rtk" else "single"), self._gm
            white = self._white_sigma * self._rng.standard_normal(3)
            sigma = np.sqrt(self._gm_sigma**2 + self._white_sigma**2)
        d = self._distance_to_structure(p)
        mp = c.multipath_sigma_m * max(0.0, 1.0 - d / c.multipath_range_m)
        err = dop * (slow + white) + mp * self._rng.standard_normal(3)
        sigma = np.sqrt((dop * sigma) ** 2 + mp**2)
        return GnssFix(t, p + err, sigma, status, n_vis)
