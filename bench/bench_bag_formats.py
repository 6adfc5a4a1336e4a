"""Benchmark: the same flight in every container recon reads — MCAP (the baseline, run twice for the
run-to-run spread), rosbag2 with .db3 storage, rosbag2 with .mcap storage and a ROS 1 .bag, the bags
written from the MCAP with rosbags' writers (recon.rosbag_writer).

First, ingest alone on every container (in this process): the frames must be the same as the MCAP's —
ids, stamps, priors, covariances, intrinsics and the image bytes. Then each container in `--sfm` goes
through `recon run` (SfM only: the smoother and dense stages off, since the bags carry no site record or UWB
ranges) in a subprocess under /usr/bin/time; an interrupted bench resumes its runs. The table gives frames,
registered, mean reprojection error, points, wall / CPU / peak RSS, and the camera centres of the frames
registered in both against the first MCAP run (median / max distance, m): a container is read the same when
its differences stay within those of the second MCAP run. Rows are printed as the runs finish.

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


def _run(log: Path, out: Path, cfg: Path, image_topics: list[str]) -> dict:
    recon = Path(sys.executable).parent / "recon"
    cmd = ["/usr/bin/time", "-f", "TIME %e %U %S %M", str(recon), "run", str(log), "-o", str(out)]
    cmd += ["--config", str(cfg)]
    for t in image_topics:
        cmd += ["--image-topic", t]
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
    ap.add_argument(
        "--sfm",
        default="mcap,ROS 1 .bag,mcap (again),rosbag2 .db3,rosbag2 .mcap",
        help="the containers that go through SfM, in this order (the first is the baseline)",
    )
    ap.add_argument(
        "--image-topics", default="", help="comma-separated image topics for the SfM runs (a subset)"
    )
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
    print("ingest alone, against the MCAP's frames:")
    ref = _ingest(args.log, wd / "ingest_ref")
    for label, path in inputs.items():
        if label.startswith("mcap"):
            continue
        print(f"  {label}: {_same_frames(ref, _ingest(path, wd / ('ingest_' + path.name)))}", flush=True)
    print()
    print("| input | frames | registered | reproj px | points | vs MCAP run 1: common, median m, max m "
          "| wall s | CPU s | peak RSS MB |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|---|", flush=True)
    base = None
    for label in args.sfm.split(","):
        path = inputs[label]
        topics = [t for t in args.image_topics.split(",") if t]
        name = "run_" + label.replace(" ", "_").replace(".", "").strip("()")
        r = _run(
            path,
            wd / (name + ("_" + "_".join(t.strip("/").split("/")[0] for t in topics) if topics else "")),
            cfg,
            topics,
        )
        base = base or r
        n, med, mx = _diff(base, r) if r is not base else (r["registered"], 0.0, 0.0)
        print(
            f"| {label} | {r['frames']} | {r['registered']} | {r['reproj']:.3f} | {r['points']} | "
            f"{n}, {med:.4f}, {mx:.4f} | {r['wall_s']:.0f} | {r['cpu_s']:.0f} | {r['rss_mb']:.0f} |",
            flush=True,
        )


def _ingest(path: Path, out: Path) -> tuple[list, Path]:
    from aerial_common.run.layout import RunLayout
    from recon.config import load_recon_config
    from recon.ingest import ingest

    cfg = load_recon_config(None, {"ingest": {"smoother": {"enabled": False}}}).ingest
    layout = RunLayout(out)
    return ingest([path], layout, cfg).frames, layout.images_dir


def _same_frames(a: tuple[list, Path], b: tuple[list, Path]) -> str:
    fa, fb = a[0], b[0]
    if [f.frame_id for f in fa] != [f.frame_id for f in fb]:
        return f"DIFFERENT frame ids ({len(fa)} vs {len(fb)} frames)"
    worst = {"t_s": 0.0, "prior": 0.0, "cov": 0.0, "K": 0.0}
    same_bytes = 0
    for f, g in zip(fa, fb):
        worst["t_s"] = max(worst["t_s"], abs(f.t_s - g.t_s))
        worst["prior"] = max(
            worst["prior"], float(np.abs(f.world_from_cam_prior - g.world_from_cam_prior).max())
        )
        if f.position_cov_prior is not None and g.position_cov_prior is not None:
            worst["cov"] = max(worst["cov"], float(np.abs(f.position_cov_prior - g.position_cov_prior).max()))
        if f.K is not None and g.K is not None:
            worst["K"] = max(worst["K"], float(np.abs(f.K - g.K).max()))
        same_bytes += (a[1] / f.image_path).read_bytes() == (b[1] / g.image_path).read_bytes()
    return (
        f"{len(fa)} frames, same ids; images byte-identical {same_bytes}/{len(fa)}; "
        f"max |Δ| t_s {worst['t_s']:.2g} s, "
        f"prior {worst['prior']:.2g}, covariance {worst['cov']:.2g} m², K {worst['K']:.2g} px"
    )


if __name__ == "__main__":
    main()
