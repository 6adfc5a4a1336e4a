"""UWB two-way ranging from a tag on the vehicle to fixed anchors, with the errors seen in the field.

Units: metres, seconds. Frame: site frame (origin at anchor A1, z up).

Anchor heights: the anchors' coordinates are the antenna phase centres and are used exactly as given; the
default is the paper's table, where all five lie at z = 0. Antennas on tripods are modelled by giving their
real z in `anchors_m` — the estimator must then be given the same coordinates (it takes them from this
config), so sensor and estimator can never disagree on where the anchors are.

Error model per range (what UWB two-way ranging shows in the field):
- line of sight: Gaussian noise σ plus a constant per-anchor bias drawn at start (antenna delay calibration);
- non-line-of-sight, when the structure mesh blocks the anchor→tag segment (an open3d RaycastingScene
  occlusion test, one ray per range): a positive, exponentially distributed extra path length, a larger noise
  and a higher dropout probability;
- dropouts, rare gross outliers (either sign), a maximum range;
- latency: a range measured at `t` reaches the estimator at `t_arrival = t + latency (+ jitter)`.

Scheduling: one tag ranges to the anchors in turn (`round_robin`, `rate_hz` ranges per second in total) or
to all anchors at each slot (`all`, `rate_hz` per anchor). `measure(t, position_m)` is called by the loop
with the true tag position at t; ranges due since the previous call are taken at t and queued, and the call
returns the queued ranges whose arrival time has come (so with latency, what comes back was measured
earlier). The `nlos` flag of each range is ground truth for scoring; an estimator must not read it.
"""

from __future__ import annotations

import heapq
import math
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from aerial_common.config import spec
from flightsim.interfaces import RangeMeasurement

F64 = NDArray[np.float64]

# The paper's anchor table (site frame, metres).
PAPER_ANCHORS_M: tuple[tuple[float, float, float], ...] = (
    (0.0, 0.0, 0.0),
    (26.1, 0.0, 0.0),
    (6.6, 24.8, 0.0),
    (19.5, 18.2, 0.0),
    (14.6, -21.7, 0.0),
)


@dataclass(frozen=True)
class UwbConfig:
    anchors_m: tuple[tuple[float, float, float], ...] = spec(
        PAPER_ANCHORS_M, doc="antenna phase centres, site frame; default the paper's table (all z = 0)"
    )
    rate_hz: float = spec(20.0, lo=0.1, hi=1000.0, doc="ranges per second in total (per anchor for 'all')")
    schedule: Literal["round_robin", "all"] = spec("round_robin")
    sigma_m: float = spec(0.05, lo=0.0, hi=5.0, doc="line-of-sight noise σ (also reported to the estimator)")
    bias_sigma_m: float = spec(0.02, lo=0.0, hi=2.0, doc="σ of the constant per-anchor bias drawn at start")
    nlos_bias_mean_m: float = spec(0.8, lo=0.0, hi=20.0, doc="mean of the exponential NLOS extra path")
    nlos_sigma_m: float = spec(0.15, lo=0.0, hi=5.0, doc="noise σ when the path is blocked")
    dropout_prob: float = spec(0.02, lo=0.0, hi=1.0, doc="probability a scheduled range is lost (LOS)")
    nlos_dropout_prob: float = spec(0.2, lo=0.0, hi=1.0, doc="probability a blocked range is lost")
    outlier_prob: float = spec(0.005, lo=0.0, hi=1.0, doc="probability of a gross error")
    outlier_min_m: float = spec(1.0, lo=0.0, hi=100.0)
    outlier_max_m: float = spec(8.0, lo=0.0, hi=100.0)
    max_range_m: float = spec(120.0, lo=1.0, hi=1000.0, doc="no range beyond this distance")
    latency_s: float = spec(0.03, lo=0.0, hi=2.0, doc="delay from measurement to arrival")
    latency_jitter_s: float = spec(0.005, lo=0.0, hi=1.0, doc="extra uniform delay in [0, jitter]")

    def validate(self) -> None:
        if len(self.anchors_m) < 3:
            raise ValueError("at least 3 anchors are needed for ranging")
        if self.outlier_max_m < self.outlier_min_m:
            raise ValueError("outlier_max_m must be at least outlier_min_m")

    @property
    def anchors_array_m(self) -> F64:
        return np.asarray(self.anchors_m, dtype=float).reshape(-1, 3)


class UwbRanging:
    """Simulated UWB tag. `scene`: an open3d `RaycastingScene` for line of sight, or None (never blocked)."""

    def __init__(self, cfg: UwbConfig, rng: np.random.Generator, scene: Any = None) -> None:
        cfg.validate()
        self.cfg = cfg
        self._rng = rng
        self._anchors = cfg.anchors_array_m
        self._anchors_py: list[tuple[float, ...]] = [tuple(a) for a in self._anchors.tolist()]
        self._n = len(self._anchors)
        self._bias_m = rng.normal(0.0, cfg.bias_sigma_m, self._n)
        self._scene = scene
        self._o3d: Any = None
        if scene is not None:
            import open3d as o3d  # lazily: only a mesh-backed model needs it

            self._o3d = o3d
        self._period_s = 1.0 / cfg.rate_hz
        self._next_slot_t: float | None = None
        self._next_anchor = 0
        self._pending: list[tuple[float, int, RangeMeasurement]] = []
        self._seq = 0

    @property
    def anchors_m(self) -> F64:
        return self._anchors.copy()

    @property
    def true_biases_m(self) -> F64:
        """The constant per-anchor biases (ground truth for scoring an estimator)."""
        return self._bias_m.copy()

    def line_of_sight(self, position_m: ArrayLike, anchor_ids: ArrayLike | None = None) -> NDArray[np.bool_]:
        """True where the segment anchor→position is free of the structure (all anchors by default)."""
        px, py, pz = np.asarray(position_m, dtype=float).tolist()
        ids = range(self._n) if anchor_ids is None else np.asarray(anchor_ids, dtype=int).tolist()
        if self._scene is None or len(ids) == 0:
            return np.ones(len(ids), dtype=bool)
        return self._line_of_sight(px, py, pz, ids)

    def _line_of_sight(self, px: float, py: float, pz: float, ids: list[int] | range) -> NDArray[np.bool_]:
        # One ray per anchor, built from Python floats in one call (the differences in float64, then stored
        # as float32). Direction is the whole segment, so t in [0, 1] spans anchor to tag; a hair is trimmed
        # at both ends so a tag touching a surface (or an anchor on the ground) does not count as blocked.
        # `from_numpy` shares the (fresh) array instead of copying it: this runs for every range.
        rays = np.array(
            [(ax, ay, az, px - ax, py - ay, pz - az) for ax, ay, az in (self._anchors_py[i] for i in ids)],
            dtype=np.float32,
        )
        occluded = self._scene.test_occlusions(
            self._o3d.core.Tensor.from_numpy(rays), tnear=1e-4, tfar=1.0 - 1e-4, nthreads=1
        ).numpy()
        return ~occluded.astype(bool, copy=False)

    def anchors_in_reach(self, position_m: ArrayLike) -> int:
        """How many anchors are within max range and in line of sight of `position_m`."""
        p = np.asarray(position_m, dtype=float)
        in_range = np.linalg.norm(self._anchors - p, axis=1) <= self.cfg.max_range_m
        if not in_range.any():
            return 0
        return int(self.line_of_sight(p, np.flatnonzero(in_range)).sum())

    def _due_anchors(self, t: float) -> list[int]:
        if self._next_slot_t is None:
            self._next_slot_t = t
        due: list[int] = []
        # A small tolerance keeps slots that land on the caller's step (float sums of 1/rate) from slipping.
        while self._next_slot_t <= t + 1e-9:
            if self.cfg.schedule == "all":
                due.extend(range(self._n))
            else:
                due.append(self._next_anchor)
                self._next_anchor = (self._next_anchor + 1) % self._n
            self._next_slot_t += self._period_s
        return due

    def _range(self, t: float, anchor: int, true_range: float, los: bool) -> RangeMeasurement | None:
        c = self.cfg
        rng = self._rng
        if rng.random() < (c.dropout_prob if los else c.nlos_dropout_prob):
            return None
        r = true_range + self._bias_m[anchor]
        if los:
            r += c.sigma_m * rng.standard_normal()
        else:
            r += rng.exponential(c.nlos_bias_mean_m) if c.nlos_bias_mean_m > 0 else 0.0
            r += c.nlos_sigma_m * rng.standard_normal()
        if rng.random() < c.outlier_prob:
            r += rng.choice((-1.0, 1.0)) * rng.uniform(c.outlier_min_m, c.outlier_max_m)
        # low + (high − low)·U is what Generator.uniform computes, draw for draw, without its argument
        # handling (a few µs a call).
        delay = c.latency_s + (0.0 + c.latency_jitter_s * rng.random() if c.latency_jitter_s > 0 else 0.0)
        return RangeMeasurement(
            t=t,
            t_arrival=t + delay,
            anchor_id=anchor,
            range_m=max(r, 0.0),
            sigma_m=c.sigma_m,
            nlos=not los,
        )

    def measure(self, t: float, position_m: ArrayLike) -> list[RangeMeasurement]:
        """Take the ranges due at t (true tag position `position_m`) and return those that have arrived."""
        due = self._due_anchors(t)
        if due:
            # Distances on Python floats (usually one anchor is due: numpy on a 3-vector costs more).
            px, py, pz = np.asarray(position_m, dtype=float).tolist()
            max_range = self.cfg.max_range_m
            reach: list[tuple[int, float]] = []
            for anchor in due:
                ax, ay, az = self._anchors_py[anchor]
                dx, dy, dz = ax - px, ay - py, az - pz
                d = math.sqrt(dx * dx + dy * dy + dz * dz)
                if d <= max_range:
                    reach.append((anchor, d))
            if reach:
                if self._scene is not None:
                    los = self._line_of_sight(px, py, pz, [anchor for anchor, _ in reach]).tolist()
                else:
                    los = [True] * len(reach)
                for (anchor, d), lo in zip(reach, los):
                    m = self._range(t, anchor, d, lo)
                    if m is not None:
                        heapq.heappush(self._pending, (m.t_arrival, self._seq, m))
                        self._seq += 1
        out: list[RangeMeasurement] = []
        while self._pending and self._pending[0][0] <= t + 1e-9:
            out.append(heapq.heappop(self._pending)[2])
        return out
