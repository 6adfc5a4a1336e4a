"""Benchmark of the UWB-inertial ESKF: µs per IMU propagation and per range update, beside a naive
baseline run in the same process (dense Van Loan matrix exponential for Φ and Q_d and scipy Rotation for
the attitude, each step), and the position RMSE of both on a synthetic helix around a tower.

Run: .venv/bin/python bench/bench_eskf.py [--seconds 60] [--seed 0] [--repeats 3]

The closed loop runs on one core, so BLAS is pinned to one thread (multi-threaded BLAS made expm's tail
times explode under load). Each case is repeated and the fastest repeat is reported (the machine is shared;
its noise only ever adds time).
"""

from __future__ import annotations

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import math  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402
from scipy.spatial.transform import Rotation  # noqa: E402

from flightsim.eskf import (  # noqa: E402
    _XBA,
    _XBG,
    _XP,
    _XR,
    _XV,
    BA_,
    TH_,
    V_,
    Eskf,
    EskfConfig,
    discretise_van_loan,
)  # fmt: skip
from flightsim.imu import Imu, ImuConfig  # noqa: E402
from flightsim.interfaces import BodyState  # noqa: E402
from flightsim.uwb import UwbConfig, UwbRanging  # noqa: E402

DT = 0.01
G = 9.81


class NaiveEskf(Eskf):
    """The same filter written the textbook way: fresh dense F, expm discretisation, scipy rotations."""

    def _step(self, src: int, dst: int) -> None:
        size = self._size
        s, d = src % size, dst % size
        dt = float(self._t[d] - self._t[s])
        x = self._x[s]
        r = x[_XR].reshape(3, 3)
        w = 0.5 * (self._gyro[s] + self._gyro[d]) - x[_XBG]
        a0 = self._acc[s] - x[_XBA]
        a1 = self._acc[d] - x[_XBA]
        r1 = r @ Rotation.from_rotvec(w * dt).as_matrix()
        aw0 = r @ a0 + self._g
        aw1 = r1 @ a1 + self._g
        xn = x.copy()
        xn[_XV] = x[_XV] + 0.5 * dt * (aw0 + aw1)
        xn[_XP] = x[_XP] + dt * x[_XV] + dt * dt / 6.0 * (2.0 * aw0 + aw1)
        xn[_XR] = r1.ravel()
        self._x[d] = xn
        n = self._ne
        f = np.zeros((n, n))
        f[0:3, 3:6] = np.eye(3)
        f[V_, TH_] = -r @ _skew(0.5 * (a0 + a1))
        f[V_, BA_] = -r
        f[TH_, TH_] = -_skew(w)
        f[6:9, 9:12] = -np.eye(3)
        phi, qd = discretise_van_loan(f, self._q, dt)
        self._p[d] = phi @ self._p[s] @ phi.T + qd


def _skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def helix_states(duration_s: float) -> list[BodyState]:
    """Hover 2 s at 5 m, ramp over 4 s into a 1.5 m/s circle of radius 8 m around (13, 1.5) climbing at
    0.2 m/s, facing the axis; attitude along the thrust direction."""
    t = np.arange(int(round(duration_s / DT))) * DT
    r, w, vz, ts, tr = 8.0, 1.5 / 8.0, 0.2, 2.0, 4.0

    def kin(tt: np.ndarray) -> tuple[np.ndarray, ...]:
        u = np.clip((tt - ts) / tr, 0.0, 1.0)
        inside = (u > 0.0) & (u < 1.0)
        sm = 10 * u**3 - 15 * u**4 + 6 * u**5
        lin = tr * (2.5 * u**4 - 3 * u**5 + u**6) + np.maximum(0.0, tt - ts - tr)
        dsm = np.where(inside, 30 * u**2 - 60 * u**3 + 30 * u**4, 0.0) / tr
        th = -math.pi / 2 + w * lin
        c, s = np.cos(th), np.sin(th)
        p = np.column_stack([13.0 + r * c, 1.5 + r * s, 5.0 + vz * lin])
        v = np.column_stack([-r * w * sm * s, r * w * sm * c, vz * sm])
        a = np.column_stack(
            [r * (-w * dsm * s - (w * sm) ** 2 * c), r * (w * dsm * c - (w * sm) ** 2 * s), vz * dsm]
        )
        zb = a + [0.0, 0.0, G]
        zb /= np.linalg.norm(zb, axis=1, keepdims=True)
        yaw = th + math.pi
        yb = np.cross(zb, np.column_stack([np.cos(yaw), np.sin(yaw), 0 * yaw]))
        yb /= np.linalg.norm(yb, axis=1, keepdims=True)
        return p, v, a, np.stack([np.cross(yb, zb), yb, zb], axis=2)

    p, v, a, rot = kin(t)
    h = 1e-4
    m = np.einsum("nji,njk->nik", kin(t - h)[3], kin(t + h)[3])
    omega = np.column_stack([m[:, 2, 1] - m[:, 1, 2], m[:, 0, 2] - m[:, 2, 0], m[:, 1, 0] - m[:, 0, 1]]) / (
        4 * h
    )
    return [BodyState(float(t[k]), p[k], v[k], rot[k], omega[k], a[k]) for k in range(len(t))]


def run(cls: type[Eskf], states: list[BodyState], seed: int, uwb_cfg: UwbConfig) -> dict[str, float]:
    rng = np.random.default_rng(seed)
    imu = Imu(ImuConfig(), rng)
    uwb = UwbRanging(uwb_cfg, rng)
    yaw0 = math.atan2(states[0].world_from_body[1, 0], states[0].world_from_body[0, 0])
    est = cls(EskfConfig(record_nis=False), uwb_cfg.anchors_m, initial_yaw_rad=yaw0)
    t_prop, t_upd, sq = [], [], []
    for st in states:
        sample = imu.measure(st)
        was_init = est.is_initialised
        t0 = time.perf_counter_ns()
        est.propagate(sample)
        t1 = time.perf_counter_ns()
        if was_init:
            t_prop.append(t1 - t0)
        for m in uwb.measure(st.t, st.position_m):
            t0 = time.perf_counter_ns()
            est.update_range(m)
            t1 = time.perf_counter_ns()
            if was_init:
                t_upd.append(t1 - t0)
        if est.is_initialised and st.t >= 5.0:
            sq.append(float(np.sum((est.estimate().position_m - st.position_m) ** 2)))
    prop = np.array(t_prop) / 1e3
    upd = np.array(t_upd) / 1e3
    sim_s = states[-1].t - states[0].t
    return {
        "prop_med": float(np.median(prop)),
        "prop_mean": float(prop.mean()),
        "upd_med": float(np.median(upd)),
        "upd_mean": float(upd.mean()),
        "ms_per_sim_s": float((prop.sum() + upd.sum()) / 1e3 / sim_s),
        "rmse": math.sqrt(float(np.mean(sq))),
        "reprop_per_s": float(est.stats.repropagated_steps) / sim_s,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    states = helix_states(args.seconds)
    cases = [
        ("zero latency", UwbConfig(latency_s=0.0, latency_jitter_s=0.0)),
        ("30 ms latency", UwbConfig()),
    ]
    filters = (("fast", Eskf), ("naive", NaiveEskf))
    best: dict[tuple[str, str], dict[str, float]] = {}
    for _ in range(max(args.repeats, 1)):  # interleaved, so slow spells of the machine hit all cases
        for label, ucfg in cases:
            for name, cls in filters:
                r = run(cls, states, args.seed, ucfg)
                key = (label, name)
                if key not in best or r["ms_per_sim_s"] < best[key]["ms_per_sim_s"]:
                    best[key] = r
    header = (
        f"{'filter':<7} {'ranges':<14} {'propagate µs med/mean':>22} {'update µs med/mean':>19} "
        f"{'ms per sim s':>13} {'re-prop/s':>9} {'RMSE m':>7}"
    )
    print(
        f"ESKF bench: {args.seconds:.0f} s helix, IMU 100 Hz, UWB 20 Hz round robin, seed {args.seed}, "
        f"best of {args.repeats}"
    )
    print("naive = fresh dense F, Van Loan expm for Φ and Q_d, scipy Rotation; same filter otherwise.")
    print("With latency the re-propagation a late range causes is paid by the next propagate (its mean).")
    print(header)
    print("-" * len(header))
    for label, _ in cases:
        for name, _ in filters:
            r = best[(label, name)]
            print(
                f"{name:<7} {label:<14} {r['prop_med']:>11.1f}/{r['prop_mean']:<10.1f} "
                f"{r['upd_med']:>9.1f}/{r['upd_mean']:<9.1f} {r['ms_per_sim_s']:>13.2f} "
                f"{r['reprop_per_s']:>9.0f} {r['rmse']:>7.3f}"
            )
    for label, _ in cases:
        f, n = best[(label, "fast")], best[(label, "naive")]
        print(
            f"speed-up ({label}): propagate ×{n['prop_med'] / f['prop_med']:.1f} (median), "
            f"estimator time per simulated second ×{n['ms_per_sim_s'] / f['ms_per_sim_s']:.1f}"
        )


if __name__ == "__main__":
    main()
