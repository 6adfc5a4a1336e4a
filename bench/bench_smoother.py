"""The UWB-inertial smoother (recon/smoother.py) against the logged estimator, on a simulated log.

For each agent: the camera-frame body positions of the logged estimate (the baseline: what the aircraft flew
on) and of the smoother in its shipped configuration and with each rejection / bias term switched off,
scored against the log's ground truth — at every image, and at the images taken above `--min-height-m`
(near the ground, anchors on the ground give no vertical information). One run, one table.

    .venv/bin/python bench/bench_smoother.py sample_data/tower-sample.mcap
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path

import numpy as np

from aerial_common import logcontract as lc
from recon import mcap_reader as mr
from recon.ingest import IngestConfig
from recon.poses import PoseTrack
from recon.smoother import (
    ImuSeries,
    RangeSeries,
    SmootherConfig,
    smooth_trajectory,
    structure_blocker_from_ply,
)
from recon.sources import plan_sources

VARIANTS: list[tuple[str, dict]] = [
    ("smoother (shipped)", {}),
    ("  no structure line-of-sight test", {"map_line_of_sight": False}),
    ("  no anchor range biases", {"range_bias_sigma_m": 0.0}),
    ("  neither", {"map_line_of_sight": False, "range_bias_sigma_m": 0.0}),
    ("  no re-gating", {"regate_sigma": 0.0}),
]


def _rmse(d: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum(d**2, axis=1)))) if len(d) else float("nan")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("log", type=Path)
    ap.add_argument("--min-height-m", type=float, default=3.0)
    args = ap.parse_args()

    index = mr.read_index(args.log)
    site = lc.SiteInfo.from_metadata(index.metadata[lc.METADATA_SITE])
    anchors = {int(k): np.asarray(v, float) for k, v in site.anchors_m.items()}
    rows = []
    with mr.McapLog(args.log) as log:
        ply = log.attachment(lc.ATTACHMENT_STRUCTURE_PLY)
        blocker = structure_blocker_from_ply(ply)
        for src in plan_sources(index, IngestConfig()):
            topics = [src.image_topic, src.pose_topic, src.truth_topic, src.imu_topic, src.range_topic]
            got: dict[str, list] = {t: [] for t in topics}
            for m in log.messages([t for t in topics if t]):
                got[m.topic].append(m)
            stamps = np.array(sorted(m.stamp_ns for m in got[src.image_topic]), dtype=np.int64)
            est = PoseTrack.from_messages(got[src.pose_topic])
            truth = PoseTrack.from_messages(got[src.truth_topic])
            _, p_true, _, _ = truth.sample(stamps, 1.0, 1.0)
            _, p_est, _, _ = est.sample(stamps, 1.0, 1.0)
            high = p_true[:, 2] > args.min_height_m
            imu = ImuSeries.from_messages(got[src.imu_topic])
            ranges = RangeSeries.from_messages(got[src.range_topic])
            rows.append(
                (
                    src.agent,
                    "logged estimator (baseline)",
                    _rmse(p_est - p_true),
                    _rmse((p_est - p_true)[high]),
                    "",
                    "",
                )
            )
            for name, change in VARIANTS:
                cfg = dataclasses.replace(SmootherConfig(), **change)
                print(f"{src.agent}: {name.strip()} ...", flush=True)
                t0 = time.perf_counter()
                sm = smooth_trajectory(est, imu, ranges, anchors, stamps, cfg, blocker)
                dt = time.perf_counter() - t0
                if sm is None:
                    rows.append((src.agent, name, float("nan"), float("nan"), f"{dt:.1f}", "refused"))
                    continue
                p = np.where(sm.valid[:, None], sm.position_m, p_est)
                r = sm.report
                gated = r["ranges_gated"] + r["ranges_regated"]
                note = f"{r['ranges_used']} used, {r['ranges_blocked_by_structure']} blocked, {gated} gated"
                rows.append(
                    (src.agent, name, _rmse(p - p_true), _rmse((p - p_true)[high]), f"{dt:.1f}", note)
                )
    print(f"\n{args.log}: body-position RMSE at the image stamps against the truth (m)\n")
    print(f"| agent | poses | all images | images above {args.min_height_m:g} m | seconds | ranges |")
    print("|---|---|---|---|---|---|")
    for agent, name, a, h, s, note in rows:
        print(f"| {agent} | {name} | {a:.4f} | {h:.4f} | {s} | {note} |")


if __name__ == "__main__":
    main()
