"""Benchmark of the UWB-inertial ESKF: µs per IMU propagation and per range update, beside a naive
baseline run in the same process (dense Van Loan matrix exponential for Φ and Q_d and scipy Rotation for
the attitude, each step, delayed ranges by re-propagation), and the position RMSE of all on a synthetic
helix around a tower. "fast" carries delayed corrections through the stored Φ's (the default), "fast-reprop"
is the same filter re-propagating instead (the previous default).

Run: .venv/bin/python bench/bench_eskf.py [--seconds 60] [--seed 0] [--repeats 3]

The closed loop runs on one core, so BLAS is pinned to one thread (multi-threaded BLAS made expm's tail
times explode under load). Calls are timed in process CPU time (the machine is shared: wall time would
count the other processes' turns); each case is repeated and the fastest repeat is reported.
"""

from __future__ import annotations

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import dataclasses  # noqa: E402
import math  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402
from scipy.spatial.transform import Rotation  # noqa: E402

from flightsim.estimation.config import EskfConfig  # noqa: E402
from flightsim.estimation.discretise import discretise_van_loan  # noqa: E402
from flightsim.estimation.eskf import Eskf  # noqa: E402
from flightsim.estimation.state import BA_, TH_, V_, X_BA, X_BG, X_P, X_R, X_V  # noqa: E402
from flightsim.interfaces import BodyState, RangeMeasurement  # noqa: E402
from flightsim.sensors.imu import Imu, ImuConfig  # noqa: E402
from flightsim.sensors.uwb import UwbConfig, UwbRanging  # noqa: E402

DT = 0.01
G = 9.81


class NaiveEskf(Eskf):
    """The same filter written the textbook way: fresh dense F, expm discretisation, scipy rotations."""

    def _step(self, src: int, dst: int) -> None:
        buf = self._buf
        size = buf.size
        s, d = src % size, dst % size
        dt = float(buf.t[d] - buf.t[s])
        x = buf.x[s]
        r = x[X_R].reshape(3, 3)
        w = 0.5 * (buf.gyro[s] + buf.gyro[d]) - x[X_BG]
        a0 = buf.acc[s] - x[X_BA]
        a1 = buf.acc[d] - x[X_BA]
        r1 = r @ Rotation.from_rotvec(w * dt).as_matrix()
        aw0 = r @ a0 + self._g
        aw1 = r1 @ a1 + self._g
        xn = x.copy()
        xn[X_V] = x[X_V] + 0.5 * dt * (aw0 + aw1)
        xn[X_P] = x[X_P] + dt * x[X_V] + dt * dt / 6.0 * (2.0 * aw0 + aw1)
        xn[X_R] = r1.ravel()
        buf.x[d] = xn
        n = self._ne
        f = np.zeros((n, n))
        f[0:3, 3:6] = np.eye(3)
        f[V_, TH_] = -r @ _skew(0.5 * (a0 + a1))
        f[V_, BA_] = -r
        f[TH_, TH_] = -_skew(w)
        f[6:9, 9:12] = -np.eye(3)
        phi, qd = discretise_van_loan(f, self._q, dt)
        buf.phi[d] = phi
        buf.p[d] = phi @ buf.p[s] @ phi.T + qd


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


def run(
    cls: type[Eskf], delayed: str, states: list[BodyState], seed: int, uwb_cfg: UwbConfig
) -> dict[str, float]:
    rng = np.random.default_rng(seed)
    imu = Imu(ImuConfig(), rng)
    uwb = UwbRanging(uwb_cfg, rng)
    yaw0 = math.atan2(states[0].world_from_body[1, 0], states[0].world_from_body[0, 0])
    cfg = EskfConfig(record_nis=False, delayed_update=delayed)  # type: ignore[arg-type]
    est = cls(cfg, uwb_cfg.anchors_m, initial_yaw_rad=yaw0)
    t_prop, t_upd, sq = [], [], []
    for st in states:
        sample = imu.measure(st)
        was_init = est.is_initialised
        t0 = time.process_time_ns()
        est.propagate(sample)
        t1 = time.process_time_ns()
        if was_init:
            t_prop.append(t1 - t0)
        for m in uwb.measure(st.t, st.position_m):
            t0 = time.process_time_ns()
            est.update_range(m)
            t1 = time.process_time_ns()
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
        "carried_per_s": float(est.stats.carried_steps) / sim_s,
    }


def delayed_range_cost(states: list[BodyState], seed: int, copies: int = 300) -> dict[str, float]:
    """µs to fuse one delayed range and bring the filter up to date (update_range + estimate, which pays
    a lazy re-propagation), per `delayed_update` mode and, as the floor, the same range fused on time.
    The filter flies the helix to 15 s; then the same late range is fused into `copies` copies of it, in
    both modes alternately, and the fastest tenth of the calls is averaged (robust to a shared machine)."""
    import copy

    rng = np.random.default_rng(seed)
    imu = Imu(ImuConfig(), rng)
    uwb_cfg = UwbConfig(latency_s=0.0, latency_jitter_s=0.0)
    uwb = UwbRanging(uwb_cfg, rng)
    yaw0 = math.atan2(states[0].world_from_body[1, 0], states[0].world_from_body[0, 0])
    est = Eskf(EskfConfig(record_nis=False), uwb_cfg.anchors_m, initial_yaw_rad=yaw0)
    held = None
    for st in states:
        est.propagate(imu.measure(st))
        for m in uwb.measure(st.t, st.position_m):
            if st.t >= 15.0 and held is None:
                held = m  # measured now, fused after three more IMU steps: a 30 ms latency
            else:
                est.update_range(m)
        if held is not None and st.t >= held.t + 0.03 - 1e-9:
            break
    assert held is not None
    times: dict[str, list[int]] = {"carry": [], "repropagate": [], "on time": []}
    late = {mode: [copy.deepcopy(est) for _ in range(copies)] for mode in ("carry", "repropagate")}
    for mode, fs in late.items():
        for f in fs:
            f.cfg = dataclasses.replace(f.cfg, delayed_update=mode)
    prompt = [copy.deepcopy(est) for _ in range(copies)]
    on_time = RangeMeasurement(
        est.estimate().t, est.estimate().t, held.anchor_id, held.range_m, held.sigma_m, held.nlos
    )
    for i in range(copies):
        for mode in ("carry", "repropagate", "on time"):
            f = prompt[i] if mode == "on time" else late[mode][i]
            m = on_time if mode == "on time" else held
            t0 = time.process_time_ns()
            f.update_range(m)
            f.estimate()
            times[mode].append(time.process_time_ns() - t0)
    out = {}
    for mode, ts in times.items():
        fast = np.sort(np.array(ts))[: max(len(ts) // 10, 1)]
        out[mode] = float(fast.mean()) / 1e3
    return out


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
    filters = (
        ("fast", Eskf, "carry"),
        ("fast-reprop", Eskf, "repropagate"),
        ("naive", NaiveEskf, "repropagate"),
    )
    best: dict[tuple[str, str], dict[str, float]] = {}
    for _ in range(max(args.repeats, 1)):  # interleaved, so slow spells of the machine hit all cases
        for label, ucfg in cases:
            for name, cls, delayed in filters:
                r = run(cls, delayed, states, args.seed, ucfg)
                key = (label, name)
                if key not in best or r["ms_per_sim_s"] < best[key]["ms_per_sim_s"]:
                    best[key] = r
    header = (
        f"{'filter':<12} {'ranges':<14} {'propagate µs med/mean':>22} {'update µs med/mean':>19} "
        f"{'ms per sim s':>13} {'re-prop/s':>9} {'carried/s':>9} {'RMSE m':>7}"
    )
    print(
        f"ESKF bench: {args.seconds:.0f} s helix, IMU 100 Hz, UWB round robin at the UwbConfig rate, "
        f"seed {args.seed}, "
        f"best of {args.repeats}"
    )
    print("naive = fresh dense F, Van Loan expm for Φ and Q_d, scipy Rotation; same filter otherwise.")
    print("With latency, a re-propagation a late range causes is paid by the next propagate (its mean);")
    print("a carried correction is paid by the range update itself.")
    print(header)
    print("-" * len(header))
    for label, _ in cases:
        for name, _, _ in filters:
            r = best[(label, name)]
            print(
                f"{name:<12} {label:<14} {r['prop_med']:>11.1f}/{r['prop_mean']:<10.1f} "
                f"{r['upd_med']:>9.1f}/{r['upd_mean']:<9.1f} {r['ms_per_sim_s']:>13.2f} "
                f"{r['reprop_per_s']:>9.0f} {r['carried_per_s']:>9.0f} {r['rmse']:>7.3f}"
            )
    for label, _ in cases:
        f, n = best[(label, "fast")], best[(label, "naive")]
        fr = best[(label, "fast-reprop")]
        print(
            f"speed-up ({label}): propagate ×{n['prop_med'] / f['prop_med']:.1f} (median), "
            f"estimator time per simulated second ×{n['ms_per_sim_s'] / f['ms_per_sim_s']:.1f} vs naive, "
            f"×{fr['ms_per_sim_s'] / f['ms_per_sim_s']:.2f} vs fast-reprop"
        )
    cost = delayed_range_cost(states, args.seed)
    extra_carry = cost["carry"] - cost["on time"]
    extra_reprop = cost["repropagate"] - cost["on time"]
    print(
        f"one range 30 ms late (3 IMU steps), fused and brought up to date, µs (fastest tenth of 300): "
        f"carry {cost['carry']:.1f}, repropagate {cost['repropagate']:.1f}, on time (floor) "
        f"{cost['on time']:.1f}; cost of the lateness: carry {extra_carry:.1f}, "
        f"repropagate {extra_reprop:.1f}"
    )


if __name__ == "__main__":
    main()
