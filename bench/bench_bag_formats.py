"""Benchmark: the same flight in every container recon reads — MCAP (the baseline, run twice for the
run-to-run spread), rosbag2 with .db3 storage, rosbag2 with .mcap storage and a ROS 1 .bag, the bags
written from the MCAP with rosbags' writers (recon.rosbag_writer).

Each container goes through `recon run` (SfM only: the smoother and dense stages off, since the bags carry
no site record or UWB ranges) in a subprocess under /usr/bin/time. The table gives frames, registered,
mean reprojection error, points, wall / CPU / peak RSS, and the camera centres of the frames registered in
both against the first MCAP run (median / max distance, m): a container is read the same when its
differences stay within those of the second MCAP run.

Run: .venv/bin/python bench/bench_bag_formats.py [--log sample_data/tower-sample.mcap] [--workdir DIR]
Timings on shared machines vary up to 2x between runs: compare within one run.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from aerial_common.run.frames import read_frames_json
from recon.rosbag_writer import convert_log

CONFIG = """
[ingest.smoother]
enabled = false

[dense]
enabled = false
"""


def _run(log: Path, out: Path, cfg: Path) -> dict:
    recon = Path(sys.executable).parent / "recon"
    cmd = ["/usr/bin/time", "-f", "TIME %e %U %S %M", str(recon), "run", str(log), "-o", str(out)]
    cmd += ["--config", str(cfg), "--force"]
    p = subprocess.run(cmd, capture_output=True, text=True)
    line = next((ln for ln in p.stderr.splitlines() if ln.startswith("TIME ")), "TIME nan nan nan 0")
    wall, user, sys_s, rss = line.split()[1:]
    if p.returncode != 0:
        print(p.stderr[-2000:], file=sys.stderr)
        raise SystemExit(f"recon run {log} failed ({p.returncode})")
    rep = json.loads((out / "report" / "report.json").read_text())
    frames = {f.frame_id: f for f in read_frames_json(out / "frames.json")}
    return {
        "wall_s": float(wall), "cpu_s": float(user) + float(sys_s), "rss_mb": int(rss) / 1024,
        "frames": len(frames), "registered": rep.get("registered"),
        "reproj": rep.get("mean_reprojection_error_px"), "points": rep.get("points"), "by_id": frames,
    }  # fmt: skip


def _diff(a: dict, b: dict) -> tuple[int, float, float]:
    common = [
        k
        for k, f in a["by_id"].items()
        if f.world_from_cam_refined is not None
        and k in b["by_id"]
        and b["by_id"][k].world_from_cam_refined is not None
    ]
    if not common:
        return 0, float("nan"), float("nan")
    d = [
        float(
            np.linalg.norm(
                a["by_id"][k].world_from_cam_refined[:3, 3] - b["by_id"][k].world_from_cam_refined[:3, 3]
            )
        )
        for k in common
    ]
    return len(common), float(np.median(d)), float(np.max(d))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--log", type=Path, default=Path("sample_data/tower-sample.mcap"))
    ap.add_argument("--workdir", type=Path, default=Path("runs/bench_bag_formats"))
    args = ap.parse_args()
    wd = args.workdir
    wd.mkdir(parents=True, exist_ok=True)
    cfg = wd / "sfm_only.toml"
    cfg.write_text(CONFIG)
    inputs = {"mcap": args.log, "mcap (again)": args.log}
    for fmt, name in (("db3", "bag_db3"), ("mcap", "bag_mcap"), ("ros1", "flight.bag")):
        path = wd / name
        if not path.exists():
            t = time.perf_counter()
            convert_log(args.log, path, fmt)
            print(f"wrote {path} ({fmt}) in {time.perf_counter() - t:.0f} s", flush=True)
        inputs[{"db3": "rosbag2 .db3", "mcap": "rosbag2 .mcap", "ros1": "ROS 1 .bag"}[fmt]] = path
    results = {}
    for label, path in inputs.items():
        results[label] = _run(path, wd / ("run_" + label.replace(" ", "_").replace(".", "").strip("()")), cfg)
        print(f"{label}: done in {results[label]['wall_s']:.0f} s", flush=True)
    base = results["mcap"]
    print()
    print("| input | frames | registered | reproj px | points | vs MCAP run 1: common, median m, max m "
          "| wall s | CPU s | peak RSS MB |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|---|")
    for label, r in results.items():
        n, med, mx = _diff(base, r) if r is not base else (r["registered"], 0.0, 0.0)
        print(
            f"| {label} | {r['frames']} | {r['registered']} | {r['reproj']:.3f} | {r['points']} | "
            f"{n}, {med:.4f}, {mx:.4f} | {r['wall_s']:.0f} | {r['cpu_s']:.0f} | {r['rss_mb']:.0f} |"
        )


if __name__ == "__main__":
    main()
