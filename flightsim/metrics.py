"""Scores of a simulated mission: tracking (truth vs reference), estimation (EKF vs truth), separation,
controller and estimator statistics, real-time factor. All distances in metres, times in seconds."""

from __future__ import annotations

from typing import Any

import numpy as np

from flightsim.simulate import AgentRun, SimulationResult

FLIGHT_PHASES = ("transit", "inspect")  # airborne phases scored for tracking (take-off/landing excluded)


def _rmse(err: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum(err**2, axis=-1)))) if len(err) else float("nan")


def agent_metrics(a: AgentRun) -> dict[str, Any]:
    tr = a.track.arrays()
    phase = tr["phase"]
    airborne = phase != "ground"
    flying = np.isin(phase, FLIGHT_PHASES)
    inspect = phase == "inspect"
    track_err = tr["truth"] - tr["reference"]
    est_err = tr["estimate"] - tr["truth"]
    est_air = est_err[airborne]
    # NEES-like check of the reported position covariance (diagonal only; what the log carries).
    sig = tr["sigma_position"][airborne]
    z2 = np.sum((est_air / np.maximum(sig, 1e-9)) ** 2, axis=1)
    mpc_t = a.mpc.stats.solve_time_percentiles_s((50.0, 99.0))
    return {
        "agent": a.name,
        "flight_time_s": float(a.plan.reference.duration_s),
        "tracking_rmse_m": _rmse(track_err[flying]),
        "tracking_rmse_inspection_m": _rmse(track_err[inspect]),
        "tracking_max_m": float(np.max(np.linalg.norm(track_err[flying], axis=1))) if flying.any() else None,
        "estimation_rmse_3d_m": _rmse(est_air),
        "estimation_rmse_vertical_m": _rmse(est_air[:, 2:3]),
        "estimation_rmse_horizontal_m": _rmse(est_air[:, :2]),
        "position_nees_mean_diag": float(np.mean(z2)) if len(z2) else None,
        "mpc_solve_median_ms": float(mpc_t[0] * 1e3),
        "mpc_solve_p99_ms": float(mpc_t[1] * 1e3),
        "mpc_fallbacks": int(a.mpc.stats.fallbacks),
        "uwb_ranges": a.ranges,
        "uwb_nlos_fraction": a.nlos_ranges / max(a.ranges, 1),
        "uwb_rejected": int(a.ekf.rejected_count),
        "landed": bool(a.finished),
    }


def min_separation_m(result: SimulationResult) -> float | None:
    """Smallest true distance between any two airborne agents at the record instants."""
    agents = result.agents
    if len(agents) < 2:
        return None
    best = np.inf
    for i in range(len(agents)):
        for j in range(i + 1, len(agents)):
            ti, tj = agents[i].track.arrays(), agents[j].track.arrays()
            n = min(len(ti["t"]), len(tj["t"]))
            both = (ti["phase"][:n] != "ground") & (tj["phase"][:n] != "ground")
            both &= (ti["truth"][:n, 2] > 1.0) & (tj["truth"][:n, 2] > 1.0)
            if both.any():
                d = np.linalg.norm(ti["truth"][:n][both] - tj["truth"][:n][both], axis=1)
                best = min(best, float(d.min()))
    return None if not np.isfinite(best) else best


def mission_metrics(result: SimulationResult) -> dict[str, Any]:
    per_agent = [agent_metrics(a) for a in result.agents]
    return {
        "mission": result.config.name,
        "seed": result.config.seed,
        "wind_preset": result.config.wind.preset,
        "sim_time_s": result.sim_time_s,
        "wall_time_s": result.wall_time_s,
        "real_time_factor": result.real_time_factor,
        "min_agent_separation_m": min_separation_m(result),
        "tracking_rmse_m": _pooled(result, "tracking"),
        "estimation_rmse_3d_m": _pooled(result, "estimation"),
        "agents": per_agent,
        "plan_notes": list(getattr(result.plan, "notes", ())),
    }


def _pooled(result: SimulationResult, kind: str) -> float:
    errs = []
    for a in result.agents:
        tr = a.track.arrays()
        if kind == "tracking":
            m = np.isin(tr["phase"], FLIGHT_PHASES)
            errs.append((tr["truth"] - tr["reference"])[m])
        else:
            m = tr["phase"] != "ground"
            errs.append((tr["estimate"] - tr["truth"])[m])
    return _rmse(np.concatenate(errs)) if errs else float("nan")
