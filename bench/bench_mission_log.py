"""Whole simulated tower mission with the camera and the MCAP log, against the same mission without them
(the baseline, same process): wall time relative to flight time, frames rendered, log size per minute.

Usage: .venv/bin/python bench/bench_mission_log.py [--config configs/tower.toml] [--camera-rate 1.0]
"""

from __future__ import annotations

import argparse
import dataclasses
import tempfile
import time
from pathlib import Path

from flightsim.flight_log import fly_and_log
from flightsim.mission import load_mission
from flightsim.simulate import simulate


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--config", default="configs/tower.toml")
    ap.add_argument("--camera-rate", type=float, default=1.0, help="logged frames per second per agent")
    args = ap.parse_args()
    cfg = load_mission(args.config)
    cfg = dataclasses.replace(cfg, log=dataclasses.replace(cfg.log, camera_rate_hz=args.camera_rate))

    t0 = time.perf_counter()
    simulate(cfg)
    t_base = time.perf_counter() - t0
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        flight = fly_and_log(cfg, Path(tmp) / "mission.mcap")
        t_full = time.perf_counter() - t0
        size = sum(p.stat().st_size for p in flight.paths)
    flight_s = max(a.plan.reference.duration_s for a in flight.result.agents)
    frames = sum(flight.frames_logged.values())
    print(
        f"\n{cfg.name}: {len(flight.result.agents)} agents, flight {flight_s:.0f} s, "
        f"camera {args.camera_rate:g} Hz per agent"
    )
    print(f"{'run':34} {'wall s':>8} {'wall/flight':>12} {'frames':>7} {'log MB':>7} {'MB/min':>7}")
    print(f"{'loop only (baseline)':34} {t_base:8.1f} {t_base / flight_s:12.2f} {0:7d} {'-':>7} {'-':>7}")
    print(
        f"{'loop + camera + MCAP log':34} {t_full:8.1f} {t_full / flight_s:12.2f} {frames:7d} "
        f"{size / 1e6:7.1f} {size / 1e6 / (flight.result.sim_time_s / 60):7.1f}"
    )
    print(
        f"camera + log cost: {(t_full - t_base) / max(frames, 1) * 1e3:.0f} ms per logged frame "
        "(render, JPEG, writing all topics)"
    )


if __name__ == "__main__":
    main()
