"""The flight paths a run keeps for review: per agent the planned path and the estimated body poses (the
UWB-inertial smoothed flight where ingest smoothed it, else the logged estimate).

ingest writes them to `ingest/trajectories.json` (RunLayout.trajectories_json); the viewer draws them beside
the refined camera centres of the frames table. Site frame, metres; quaternions x, y, z, w (body in site);
times `t_s` in seconds since the mission start, like the frames table. The estimate is thinned to at most
`max_rate_hz` (a 20 Hz estimate over a 30-minute flight would otherwise be a 36 000-row polyline).

    {"frame": "site", "agents": {"agent1": {"planned": {"position_m": [[x, y, z], ...]} | null,
                                            "estimated": {"t_s": [...], "position_m": [...],
                                                          "q_xyzw": [...]} | null}}}
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

F64 = NDArray[np.float64]


@dataclass(frozen=True)
class AgentTrajectory:
    agent: str
    t_ns: NDArray[np.int64] | None  # estimated poses: stamps, positions (N, 3), orientations (N, 4) xyzw
    position_m: F64 | None
    q_xyzw: F64 | None
    planned_m: F64 | None  # (M, 3) the latest plan, in order


def thin(t_ns: NDArray[np.int64], max_rate_hz: float) -> NDArray[np.intp]:
    """Indices of samples at most 1/max_rate_hz apart in time (the first and the last always kept)."""
    if t_ns.size == 0:
        return np.zeros(0, dtype=np.intp)
    step_ns = 1e9 / max_rate_hz
    bins = np.floor((t_ns - t_ns[0]) / step_ns).astype(np.int64)
    keep = np.flatnonzero(np.r_[True, bins[1:] != bins[:-1]])
    if keep[-1] != t_ns.size - 1:
        keep = np.r_[keep, t_ns.size - 1]
    return keep


def trajectories_doc(
    tracks: Sequence[AgentTrajectory], t0_ns: int, max_rate_hz: float = 5.0
) -> dict[str, Any]:
    agents: dict[str, Any] = {}
    for tr in tracks:
        est = None
        if tr.t_ns is not None and tr.position_m is not None and tr.q_xyzw is not None and tr.t_ns.size:
            k = thin(np.asarray(tr.t_ns, dtype=np.int64), max_rate_hz)
            est = {
                "t_s": ((tr.t_ns[k] - t0_ns) * 1e-9).round(4).tolist(),
                "position_m": np.round(tr.position_m[k], 4).tolist(),
                "q_xyzw": np.round(tr.q_xyzw[k], 6).tolist(),
            }
        planned = None if tr.planned_m is None else {"position_m": np.round(tr.planned_m, 4).tolist()}
        agents[tr.agent] = {"planned": planned, "estimated": est}
    return {"frame": "site", "agents": agents}
