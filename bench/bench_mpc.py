"""Benchmark of the linear MPC's QP solve (flightsim.vehicle.mpc) in closed loop, against baselines on the
same QPs.

The controller flies the test double of tests/fixtures/mpc_double.py (point mass, first-order attitude lag,
thrust along body z) at 100 Hz through two scenarios: a 9 m circle at 1 m/s in a gusty wind (few active
constraints) and a train of 5 m position steps (tilt bounds active). At every step the QP the controller just
solved (`LinearMpc.last_qp()`) is solved again by two baselines, timed in the same step so machine load hits
all three alike:

- "set up every step, cold": a fresh OSQP object per step (setup + factorisation + solve, no warm start), as
  a naive implementation would do;
- "set up once, cold": the persistent solver with only q updated but warm starting off.

"ours" is the controller's own figure (q = F·π product + q update + warm-started solve). The table gives the
median and 99th percentile per step, the mean OSQP iterations, and the largest difference between the first
input of the baselines and ours (all three should agree to the solver tolerance). The last rows give the
whole `update()` call (reference sampling, observer, targets, QP, command).

Run from the repository root (the double is imported from tests/): `.venv/bin/python -m bench.bench_mpc
[--steps N]`. Timings on shared machines vary up to 2×: compare the ratios within one run.
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np
import osqp

from flightsim.vehicle.mpc import LinearMpc, MpcConfig
from tests.fixtures.mpc_double import MASS_KG, CircleReference, HoldReference, PointMassDouble

OK = {int(osqp.SolverStatus.OSQP_SOLVED), int(osqp.SolverStatus.OSQP_SOLVED_INACCURATE)}


def osqp_settings(cfg: MpcConfig, warm: bool) -> dict:
    return dict(
        verbose=False,
        eps_abs=cfg.osqp_eps_abs,
        eps_rel=cfg.osqp_eps_rel,
        max_iter=cfg.osqp_max_iter,
        check_termination=cfg.osqp_check_termination,
        polishing=False,
        warm_starting=warm,
    )


class StepTrain:
    """Position steps of 5 m, alternating in x and y, every `period_s`."""

    def __init__(self, period_s: float = 5.0) -> None:
        self.period_s = period_s
        self.duration_s = 1e9

    def sample(self, t: float):
        k = int(t // self.period_s)
        corners = [(0.0, 0.0), (5.0, 0.0), (5.0, 5.0), (0.0, 5.0)]
        x, y = corners[k % 4]
        return HoldReference((x, y, 10.0)).sample(t)


def run(name: str, ref, steps: int, gusty: bool) -> list[tuple[str, float, float, float, float]]:
    cfg = MpcConfig()
    ctrl = LinearMpc(cfg, MASS_KG)
    start = ref.sample(0.0)
    double = PointMassDouble(position_m=start.position_m.copy(), yaw_rad=start.yaw_rad)
    persistent = osqp.OSQP()
    qp0 = ctrl.last_qp()
    persistent.setup(P=qp0.p, q=qp0.q, A=qp0.a, l=qp0.l, u=qp0.u, **osqp_settings(cfg, warm=False))

    t_setup, t_once, t_update = [], [], []
    it_setup, it_once = [], []
    du_setup, du_once = 0.0, 0.0
    period = ctrl.period_s
    for i in range(steps):
        t = i * period
        if gusty:  # 3 N mean wind plus (1 − cos) gusts of 6 N every 8 s, lasting 3 s
            phase = (t % 8.0) / 3.0
            gust = 3.0 * (1.0 - math.cos(2.0 * math.pi * phase)) if phase < 1.0 else 0.0
            double.params.wind_force_n = (3.0 + gust, 1.0, 0.0)
        est = double.estimate(t)
        t0 = time.perf_counter()
        cmd = ctrl.update(t, est, ref)
        t_update.append(time.perf_counter() - t0)
        double.step(cmd, period)
        u_ours = ctrl.predicted_inputs()[0]
        qp = ctrl.last_qp()

        t0 = time.perf_counter()
        fresh = osqp.OSQP()
        fresh.setup(P=qp.p, q=qp.q, A=qp.a, l=qp.l, u=qp.u, **osqp_settings(cfg, warm=False))
        res = fresh.solve(raise_error=False)
        t_setup.append(time.perf_counter() - t0)
        it_setup.append(res.info.iter)
        if int(res.info.status_val) in OK:
            du_setup = max(du_setup, float(np.abs(res.x[:3] - u_ours).max()))

        t0 = time.perf_counter()
        persistent.update(q=qp.q)
        res = persistent.solve(raise_error=False)
        t_once.append(time.perf_counter() - t0)
        it_once.append(res.info.iter)
        if int(res.info.status_val) in OK:
            du_once = max(du_once, float(np.abs(res.x[:3] - u_ours).max()))

    st = ctrl.stats

    def pct(x: list[float]) -> tuple[float, float]:
        med, p99 = np.percentile(x, [50, 99]) * 1e3
        return float(med), float(p99)

    rows = [
        (f"{name}: ours (set up once, warm, q only)", *pct(st.solve_times_s), np.mean(st.iterations), 0.0),
        (f"{name}: set up once, cold", *pct(t_once), float(np.mean(it_once)), du_once),
        (f"{name}: set up every step, cold", *pct(t_setup), float(np.mean(it_setup)), du_setup),
        (f"{name}: whole update() (ours)", *pct(t_update), float("nan"), float("nan")),
    ]
    print(f"# {name}: {steps} steps, {st.fallbacks} fallbacks, median iters {np.median(st.iterations):.0f}")
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=3000, help="closed-loop steps per scenario (100 Hz)")
    args = parser.parse_args()
    rows = run("circle+gusts", CircleReference(centre_m=(13.0, 1.5, 10.0)), args.steps, gusty=True)
    rows += run("5 m steps", StepTrain(), args.steps, gusty=False)
    ours = {r[0].split(":")[0]: r[1] for r in rows if "ours (" in r[0]}
    print()
    print(f"{'method':<48} {'median ms':>10} {'p99 ms':>9} {'mean iter':>10} {'× ours':>7} {'max |Δu0|':>10}")
    for name, med, p99, iters, du in rows:
        ratio = med / ours[name.split(":")[0]]
        print(f"{name:<48} {med:>10.3f} {p99:>9.3f} {iters:>10.1f} {ratio:>7.1f} {du:>10.1e}")
    print("\ntarget: median QP solve ≤ 0.5 ms (ours).")


if __name__ == "__main__":
    main()
