"""Closed-loop flight figures for the paper's missions (issue: flight stack).

Prints, from seeded runs of the tower and blade missions in calm and gusty wind:
- tracking RMSE (truth vs reference, airborne transit + inspection), beside the paper's field figures;
- estimation RMSE (EKF vs truth), 3-D and vertical, with line of sight only and with NLOS ranges;
- MPC solve time (median, p99);
- real-time factor of the closed loop without camera, beside a naive loop measured in the same run
  (MPC sampling its horizon point by point, EKF discretised with the exact Van Loan matrix exponential);
- the whole tower mission (calm, 2 agents) with the EKF's delayed ranges carried through the stored Φ's
  (`delayed_update = "carry"`, the default) beside the exact re-propagation it replaced, interleaved
  repeats in one process: real-time factor (best of the repeats) and the accuracy figures of both.

With `--against DIR` (another checkout of the project, e.g. `git archive HEAD | tar -x -C DIR`), only the
real-time factor of every row above is measured, for that tree and for this one: each row in its own
process, the two trees interleaved, under the same nice level, CPU-time RTF (best of `--repeats`) and the
ratio, beside both trees' accuracy figures (which a pure speed change must leave unchanged).

Usage: .venv/bin/python bench/bench_flight.py [--quick] [--seed N] [--delayed-only] [--repeats N]
       .venv/bin/python bench/bench_flight.py --against DIR [--quick] [--seed N] [--repeats N]
"""

from __future__ import annotations

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")  # the loop runs on one core: CPU time then measures it alone

import argparse  # noqa: E402
import dataclasses  # noqa: E402
import json  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from flightsim.metrics import mission_metrics  # noqa: E402
from flightsim.mission import MissionConfig, load_mission  # noqa: E402
from flightsim.simulate import simulate  # noqa: E402

PAPER = {"tower": 0.5464, "blade": 1.368}
TARGET_TRACK = {
    ("tower", "calm"): 0.15,
    ("blade", "calm"): 0.15,
    ("tower", "gusty"): 0.55,
    ("blade", "gusty"): 1.37,
}


def _with(cfg: MissionConfig, **sections: dict) -> MissionConfig:
    out = cfg
    for name, changes in sections.items():
        out = dataclasses.replace(out, **{name: dataclasses.replace(getattr(out, name), **changes)})
    return out


class _PointwiseReference:
    """Hides `sample_many`: the MPC then samples its horizon one point at a time (the naive way)."""

    def __init__(self, ref) -> None:
        self._ref = ref

    @property
    def duration_s(self) -> float:
        return self._ref.duration_s

    def sample(self, t: float):
        return self._ref.sample(t)


def run(cfg: MissionConfig, **kw) -> dict:
    t0 = time.perf_counter()
    result = simulate(cfg, **kw)
    m = mission_metrics(result)
    m["wall_s"] = time.perf_counter() - t0
    m["cpu_rtf"] = result.cpu_real_time_factor
    return m


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="tower only")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--delayed-only", action="store_true", help="only the delayed-update comparison")
    ap.add_argument("--repeats", type=int, default=2, help="repeats of the delayed-update comparison")
    ap.add_argument("--against", type=Path, help="another checkout: RTF of both trees, row by row")
    ap.add_argument("--row", nargs=2, metavar=("MISSION", "WIND"), help=argparse.SUPPRESS)  # child process
    args = ap.parse_args()
    if args.row:
        print(json.dumps(_row_figures(*args.row, args.seed)))
        return
    if args.against:
        against_table(args.against, ("tower",) if args.quick else ("tower", "blade"), args.seed, args.repeats)
        return
    if args.delayed_only:
        delayed_update_table(args.seed, args.repeats)
        return
    missions = ("tower",) if args.quick else ("tower", "blade")
    rows = []
    for name in missions:
        base = load_mission(f"configs/{name}.toml", {"seed": args.seed})
        for wind in ("calm", "gusty"):
            cfg = _with(base, wind={"preset": wind})
            nlos = run(cfg)
            los = run(_with(cfg, sim={"nlos": False}))
            rows.append((name, wind, los, nlos))

    print("\nTracking (truth vs reference) and estimation (EKF vs truth), seed", args.seed)
    hdr = (
        f"{'mission':7} {'wind':6} {'track RMSE m':>13} {'target':>7} {'paper':>6} {'est3D LOS':>10} "
        f"{'estZ LOS':>9} {'est3D NLOS':>11} {'estZ NLOS':>10} {'MPC med ms':>11} {'MPC p99 ms':>11} "
        f"{'RTF':>6} {'CPU RTF':>8} {'min sep m':>10}"
    )
    print(hdr)
    print("-" * len(hdr))
    for name, wind, los, nlos in rows:
        med = np.median([a["mpc_solve_median_ms"] for a in nlos["agents"]])
        p99 = np.max([a["mpc_solve_p99_ms"] for a in nlos["agents"]])
        z_los = max(a["estimation_rmse_vertical_m"] for a in los["agents"])
        z_nlos = max(a["estimation_rmse_vertical_m"] for a in nlos["agents"])
        sep = nlos["min_agent_separation_m"]
        print(
            f"{name:7} {wind:6} {nlos['tracking_rmse_m']:13.3f} {TARGET_TRACK[(name, wind)]:7.2f} "
            f"{PAPER[name] if wind == 'gusty' else float('nan'):6.3f} {los['estimation_rmse_3d_m']:10.3f} "
            f"{z_los:9.3f} {nlos['estimation_rmse_3d_m']:11.3f} {z_nlos:10.3f} {med:11.3f} {p99:11.3f} "
            f"{nlos['real_time_factor']:6.1f} {nlos['cpu_rtf']:8.1f} "
            f"{sep if sep is not None else float('nan'):10.1f}"
        )
    print(
        "targets: calm track <= 0.15 m; gusty tower <= 0.55, blade <= 1.37; "
        "est 3-D <= 0.10 (LOS), <= 0.20 (NLOS); MPC median <= 0.5 ms; RTF >= 10 (no camera, one core)"
    )
    print(
        "RTF: simulated s per wall s of the loop; CPU RTF: per CPU s of this process (what the loop gets on "
        "a core of its own; on a shared machine wall RTF also counts other processes' turns)"
    )

    # Real-time factor: our loop vs the naive loop, same mission segment, same process.
    cfg = load_mission("configs/tower.toml", {"seed": args.seed})
    seg = 60.0
    ours = simulate(cfg, max_sim_s=seg)
    from flightsim import simulate as sim_mod

    naive_cfg = _with(cfg, estimator={"discretisation": "van_loan"})
    original = sim_mod._ShiftedReference
    # The naive loop samples the plan's own reference point by point (no table on the loop's grid either).
    sim_mod._ShiftedReference = lambda ref, t0, v, **_: _PointwiseReference(original(ref, t0, v))  # type: ignore[assignment]
    try:
        naive = simulate(naive_cfg, max_sim_s=seg)
    finally:
        sim_mod._ShiftedReference = original  # type: ignore[assignment]
    n_agents = len(ours.agents)
    print(
        f"\nReal-time factor, first {seg:.0f} s of the tower mission ({n_agents} agents, no camera, "
        "one process)"
    )
    print(f"{'loop':28} {'sim s':>6} {'wall s':>7} {'RTF':>6} {'CPU RTF':>8}")
    for label, r in (("ours", ours), ("naive (pointwise MPC ref, Van Loan EKF)", naive)):
        print(
            f"{label:28} {r.sim_time_s:6.1f} {r.wall_time_s:7.2f} {r.real_time_factor:6.1f} "
            f"{r.cpu_real_time_factor:8.1f}"
        )
    print(f"speed-up {naive.wall_time_s / ours.wall_time_s:.1f}×")
    delayed_update_table(args.seed, args.repeats)


REPO = Path(__file__).resolve().parents[1]


def _row_figures(mission: str, wind: str, seed: int) -> dict:
    """One row (NLOS on, as in the table) in this process, for `--against`: whichever tree's flightsim
    PYTHONPATH puts first."""
    import flightsim

    cfg = _with(load_mission(REPO / "configs" / f"{mission}.toml", {"seed": seed}), wind={"preset": wind})
    r = simulate(cfg)
    m = mission_metrics(r)
    return {
        "flightsim": str(Path(flightsim.__file__).resolve().parent),
        "rtf": r.real_time_factor,
        "cpu_rtf": r.cpu_real_time_factor,
        "track": m["tracking_rmse_m"],
        "est3d": m["estimation_rmse_3d_m"],
        "estz": max(a["estimation_rmse_vertical_m"] for a in m["agents"]),
        "mpc_med": float(np.median([a["mpc_solve_median_ms"] for a in m["agents"]])),
        "mpc_p99": float(np.max([a["mpc_solve_p99_ms"] for a in m["agents"]])),
    }


def against_table(other: Path, missions: tuple[str, ...], seed: int, repeats: int) -> None:
    """CPU-time real-time factor of every row for `other` (a checkout) and this tree, each run in its own
    process (same nice level as this one), interleaved and alternating which goes first."""
    trees = {"other": other.resolve(), "this": REPO}
    rows = [(m, w) for m in missions for w in ("calm", "gusty")]
    runs: dict[tuple[str, str], dict[str, list[dict]]] = {}
    for i in range(max(repeats, 1)):
        for row in rows:
            for which in ("other", "this") if i % 2 == 0 else ("this", "other"):
                env = dict(os.environ, PYTHONPATH=str(trees[which]))
                out = subprocess.run(
                    [sys.executable, __file__, "--row", *row, "--seed", str(seed)],
                    env=env,
                    capture_output=True,
                    text=True,
                    check=True,
                )
                fig = json.loads(out.stdout.strip().splitlines()[-1])
                if Path(fig["flightsim"]) != trees[which] / "flightsim":
                    raise RuntimeError(f"{which} run imported {fig['flightsim']}, not {trees[which]}")
                runs.setdefault(row, {}).setdefault(which, []).append(fig)
                print(f"  {which:5} {row[0]}/{row[1]}: CPU RTF {fig['cpu_rtf']:.1f}", flush=True)
    print(
        f"\nReal-time factor, {other} (other) vs {REPO} (this), seed {seed}, NLOS on, no camera; best of "
        f"{max(repeats, 1)} interleaved runs per tree (CPU RTF: simulated s per CPU s of the loop)"
    )
    hdr = (
        f"{'mission':7} {'wind':6} {'CPU RTF other':>13} {'this':>6} {'ratio':>6} {'RTF other':>10} "
        f"{'this':>6} {'track m other/this':>19} {'est3D m other/this':>19} {'MPC med ms o/t':>15} "
        f"{'p99 ms o/t':>12}"
    )
    print(hdr)
    print("-" * len(hdr))
    for (mission, wind), d in runs.items():
        o, t = d["other"], d["this"]
        co, ct = max(f["cpu_rtf"] for f in o), max(f["cpu_rtf"] for f in t)
        wo, wt = max(f["rtf"] for f in o), max(f["rtf"] for f in t)
        print(
            f"{mission:7} {wind:6} {co:13.1f} {ct:6.1f} {ct / co:6.2f} {wo:10.1f} {wt:6.1f} "
            f"{o[0]['track']:9.4f}/{t[0]['track']:<9.4f} {o[0]['est3d']:9.4f}/{t[0]['est3d']:<9.4f} "
            f"{o[0]['mpc_med']:7.3f}/{t[0]['mpc_med']:<7.3f} {o[0]['mpc_p99']:5.2f}/{t[0]['mpc_p99']:<6.2f}"
        )


def delayed_update_table(seed: int, repeats: int) -> None:
    """Whole tower mission, calm: carried corrections vs re-propagation, interleaved in one process. On a
    shared machine wall time swings with the load, so CPU time of this process is reported beside it."""
    base = load_mission("configs/tower.toml", {"seed": seed, "wind": {"preset": "calm"}})
    modes = ("carry", "repropagate")
    best: dict[str, dict] = {}
    for i in range(max(repeats, 1)):
        for mode in modes if i % 2 == 0 else modes[::-1]:
            r = simulate(_with(base, estimator={"delayed_update": mode}))
            m = mission_metrics(r)
            m["cpu_rtf"] = r.cpu_real_time_factor
            m["reprop"] = sum(a.ekf.stats.repropagated_steps for a in r.agents)
            m["carried"] = sum(a.ekf.stats.carried_steps for a in r.agents)
            m["props"] = sum(a.ekf.stats.propagations for a in r.agents)
            if mode not in best:
                best[mode] = m
            else:
                best[mode]["real_time_factor"] = max(best[mode]["real_time_factor"], m["real_time_factor"])
                best[mode]["cpu_rtf"] = max(best[mode]["cpu_rtf"], m["cpu_rtf"])
    print(
        f"\nDelayed UWB ranges (30–35 ms): whole tower mission, calm, seed {seed}, 2 agents, no camera; "
        f"best of {max(repeats, 1)} interleaved repeats (RTF: wall; CPU RTF: CPU time; the loop only)"
    )
    hdr = (
        f"{'delayed_update':14} {'sim s':>6} {'RTF':>6} {'CPU RTF':>8} {'track RMSE m':>13} {'est3D m':>8} "
        f"{'estZ m':>7} {'NEES diag':>9} {'reprop/step':>11} {'carried/step':>12}"
    )
    print(hdr)
    print("-" * len(hdr))
    for mode in modes:
        m = best[mode]
        print(
            f"{mode:14} {m['sim_time_s']:6.1f} {m['real_time_factor']:6.2f} {m['cpu_rtf']:8.2f} "
            f"{m['tracking_rmse_m']:13.4f} {m['estimation_rmse_3d_m']:8.4f} "
            f"{max(a['estimation_rmse_vertical_m'] for a in m['agents']):7.4f} "
            f"{max(a['position_nees_mean_diag'] for a in m['agents']):9.2f} "
            f"{m['reprop'] / m['props']:11.2f} {m['carried'] / m['props']:12.2f}"
        )
    c, r = best["carry"], best["repropagate"]
    print(
        f"ratio carry / repropagate: RTF {c['real_time_factor'] / r['real_time_factor']:.3f}, "
        f"CPU RTF {c['cpu_rtf'] / r['cpu_rtf']:.3f}"
    )


if __name__ == "__main__":
    main()
