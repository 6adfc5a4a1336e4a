"""GNSS + UWB + IMU against UWB + IMU in the recon smoother (recon/smoother.py), on a simulated log.

The baseline is the smoother on the IMU and the UWB ranges alone (what recon uses today); beside it the
same smoother with the log's GNSS fixes (NavSatFix, converted to the site frame through the log's
georeference), once more with the fixes taken as independent (no slow-error state), and on the IMU and
the fixes alone. Each is scored against the log's ground truth at the
image stamps (the SfM pose priors), per height band of the true position. One run, one table.

    flightsim fly configs/blade-gnss.toml -o /tmp/blade-gnss        # the blade mission, RTK fixes logged
    .venv/bin/python bench/bench_gnss.py /tmp/blade-gnss/mission.mcap

`--simulate-gnss standalone|rtk` replaces the log's fixes (or supplies them, e.g. for the shipped sample,
which has none) with flightsim's receiver model run on the log's true trajectory and structure mesh: the
same model as in flight (the onboard filter never reads the fixes, so the flight itself would not change).
"""

from __future__ import annotations

import argparse
import dataclasses
import resource
import time
from pathlib import Path

import numpy as np

from aerial_common import logcontract as lc
from recon import mcap_reader as mr
from recon.ingest import IngestConfig
from recon.poses import PoseTrack
from recon.smoother import (
    GnssSeries,
    ImuSeries,
    RangeSeries,
    SmootherConfig,
    smooth_trajectory,
    structure_blocker_from_ply,
)
from recon.sources import plan_sources

BANDS_M = ((0.0, 10.0), (10.0, 20.0), (20.0, 30.0), (30.0, 40.0), (40.0, 60.0))


def _rmse(d: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum(d**2, axis=1)))) if len(d) else float("nan")


def _simulated_fixes(
    truth: PoseTrack, mode: str, ply: bytes, georef: lc.Georeference, seed: int
) -> list[mr.GnssMsg]:
    """flightsim's receiver on the true trajectory, as the NavSatFix records the log writer would make."""
    import io

    import open3d as o3d
    import trimesh

    from aerial_common.geodesy import site_to_wgs84
    from flightsim.sensors.gnss import GnssConfig, GnssReceiver

    mesh = trimesh.load(io.BytesIO(ply), file_type="ply", process=False, force="mesh")
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor(np.asarray(mesh.vertices, np.float32)),
        o3d.core.Tensor(np.asarray(mesh.faces, np.uint32)),
    )
    rx = GnssReceiver(GnssConfig(enabled=True, mode=mode), np.random.default_rng(seed), scene=scene)
    t_ns = np.arange(truth.t_ns[0], truth.t_ns[-1], round(1e9 / rx.cfg.rate_hz), dtype=np.int64)
    _, pos, _, _ = truth.sample(t_ns, 1.0, 1.0)
    out = []
    for t, p in zip(t_ns, pos):
        fix = rx.measure((t - t_ns[0]) * 1e-9, p)
        lat, lon, h = site_to_wgs84(fix.position_m, georef)[0]
        cov = None if fix.status == "none" else np.diag(fix.sigma_m**2)
        out.append(
            mr.GnssMsg("/sim/gnss", int(t), int(t), "", lc.NAV_SAT_STATUS[fix.status], lat, lon, h, cov)
        )
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("log", type=Path)
    ap.add_argument("--simulate-gnss", choices=("standalone", "rtk"), default=None)
    ap.add_argument("--seed", type=int, default=0, help="receiver seed for --simulate-gnss")
    args = ap.parse_args()

    index = mr.read_index(args.log)
    site = lc.SiteInfo.from_metadata(index.metadata[lc.METADATA_SITE])
    if site.georeference is None:
        raise SystemExit(f"{args.log}: no georeference in the site metadata: GNSS fixes cannot be placed")
    anchors = {int(k): np.asarray(v, float) for k, v in site.anchors_m.items()}
    cfg = SmootherConfig()
    rows: list[tuple[str, str, list[float], list[int], str]] = []
    with mr.McapLog(args.log) as log:
        blocker = structure_blocker_from_ply(log.attachment(lc.ATTACHMENT_STRUCTURE_PLY))
        for src in plan_sources(index, IngestConfig()):
            gnss_topic = lc.agent_topics(src.agent).gnss
            if gnss_topic not in index.channels and args.simulate_gnss is None:
                raise SystemExit(
                    f"{args.log}: no {gnss_topic} topic (fly with [gnss] enabled, or --simulate-gnss)"
                )
            topics = [src.image_topic, src.pose_topic, src.truth_topic, src.imu_topic, src.range_topic]
            topics += [gnss_topic] if gnss_topic in index.channels else []
            got: dict[str, list] = {t: [] for t in topics}
            for m in log.messages(topics):
                got[m.topic].append(m)
            stamps = np.array(sorted(m.stamp_ns for m in got[src.image_topic]), dtype=np.int64)
            est = PoseTrack.from_messages(got[src.pose_topic])
            truth = PoseTrack.from_messages(got[src.truth_topic])
            _, p_true, _, _ = truth.sample(stamps, 1.0, 1.0)
            _, p_est, _, _ = est.sample(stamps, 1.0, 1.0)
            z = p_true[:, 2]
            bands = [(z >= lo) & (z < hi) for lo, hi in BANDS_M]
            counts = [int(b.sum()) for b in bands]

            def score(p: np.ndarray, p_true: np.ndarray = p_true, bands: list = bands) -> list[float]:
                d = p - p_true
                return [_rmse(d)] + [_rmse(d[b]) for b in bands]

            rows.append((src.agent, "logged estimator (onboard EKF, UWB)", score(p_est), counts, ""))
            imu = ImuSeries.from_messages(got[src.imu_topic])
            ranges = RangeSeries.from_messages(got[src.range_topic])
            no_ranges = RangeSeries(
                *(a[:0] for a in (ranges.t_ns, ranges.anchor_id, ranges.range_m, ranges.sigma_m))
            )
            if args.simulate_gnss:
                ply = log.attachment(lc.ATTACHMENT_STRUCTURE_PLY)
                fixes = _simulated_fixes(truth, args.simulate_gnss, ply, site.georeference, args.seed)
            else:
                fixes = [m for m in got[gnss_topic] if isinstance(m, mr.GnssMsg)]
            gnss = GnssSeries.from_messages(fixes, site.georeference, cfg.gnss_unknown_sigma_m)
            lost = len(fixes) - gnss.t_ns.size
            g_sig = np.sqrt(np.median(gnss.covariance[:, [0, 1, 2], [0, 1, 2]], axis=0))
            print(
                f"{src.agent}: {len(fixes)} GNSS fixes, {lost} without a solution; median reported σ "
                f"(x, y, z) = {g_sig[0]:.3f}, {g_sig[1]:.3f}, {g_sig[2]:.3f} m",
                flush=True,
            )
            independent = dataclasses.replace(cfg, gnss_bias_share=0.0)
            variants = [
                ("UWB + IMU (baseline)", ranges, None, cfg),
                ("GNSS + UWB + IMU", ranges, gnss, cfg),
                ("  fixes taken as independent", ranges, gnss, independent),
                ("GNSS + IMU", no_ranges, gnss, cfg),
            ]
            for name, rng_in, gnss_in, c in variants:
                print(f"{src.agent}: {name.strip()} ...", flush=True)
                c0, t0 = time.process_time(), time.perf_counter()
                sm = smooth_trajectory(est, imu, rng_in, anchors, stamps, c, blocker, gnss=gnss_in)
                cpu, wall = time.process_time() - c0, time.perf_counter() - t0
                if sm is None:
                    rows.append((src.agent, name, [float("nan")] * (1 + len(BANDS_M)), counts, "refused"))
                    continue
                p = np.where(sm.valid[:, None], sm.position_m, p_est)
                rows.append((src.agent, name, score(p), counts, f"{cpu:.1f} / {wall:.1f}"))
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    print(f"\n{args.log}: body-position RMSE at the image stamps against the truth (m), by true height\n")
    heads = " | ".join(f"{lo:g}–{hi:g} m" for lo, hi in BANDS_M)
    print(f"| agent | poses | all | {heads} | CPU / wall s |")
    print("|---|---|---|" + "---|" * len(BANDS_M) + "---|")
    for i, (agent, name, vals, counts, note) in enumerate(rows):
        cells = " | ".join("—" if n == 0 else f"{v:.3f}" for v, n in zip(vals[1:], counts))
        print(f"| {agent} | {name} | {vals[0]:.3f} | {cells} | {note} |")
        if i + 1 == len(rows) or rows[i + 1][0] != agent:  # each agent's image counts under its rows
            print(f"| {agent} | images per band | {sum(counts)} | " + " | ".join(map(str, counts)) + " | |")
    print(f"\npeak RSS {peak_mb:.0f} MB")


if __name__ == "__main__":
    main()
