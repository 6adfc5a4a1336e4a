"""Conventions table: one flight logged in several pose conventions, each through recon up to SfM.

    python bench/bench_conventions.py [--log sample_data/tower-sample.mcap] [--work /tmp/conventions]
        [--variants camera_pose,mount90,mount180,px4] [--until-s SECONDS] [--extra OTHER.mcap ...]

The log is rewritten (bench/rewrite_log.py) as
- camera_pose: the pose topic is the camera's optical-frame pose (PoseWithCovarianceStamped), no /tf_static;
- mount90 / mount180: the camera mounted 90° / 180° (about body z) from the configured default, no
  /tf_static;
- px4: PX4 NED/FRD body poses (px4_msgs/VehicleOdometry), /tf_static kept;
and each log (the original first: the correctly configured baseline, measured in the same run) goes
through the pipeline's ingest, keyframes, enhance and sfm stages (recon.pipeline's stage functions; no
dense), one at a time. The rewrites carry no IMU / UWB topics, so the smoother is off for every run,
the baseline included: all runs use the same logged estimate as priors.

Per run: keyframes, registered (and %), the rotation-prior decision per agent (logged / estimated with the
angle / positions only), the mapper used, camera-centre RMSE against the truth (the baseline run's
ingest/truth.json; frame ids are the same in every rewrite), its ratio to the baseline's, and the RMS
distance of each run's registered centres from the baseline's. Pass: ≥ 95 % registered and a centre
RMSE within 10 % (or 0.5 cm) of the baseline's. Times are wall and CPU seconds of this process (the
machine may be shared: compare within one run); peak RSS of the process so far.

`--extra` logs (a different structure and flight, e.g. bench/make_helix_log.py's) run the same stages as
they are, scored against their own truth (ingest/truth.json, else `--extra-truth`), in a separate table;
`--variants ""` runs only them.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import resource
import shutil
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from aerial_common.run.frames import read_frames_json
from aerial_common.run.layout import RunLayout
from bench.rewrite_log import ORIGINAL, VARIANTS, rewrite
from recon import ingest as ingest_mod
from recon import pipeline
from recon.config import load_recon_config

STAGES = (
    ("ingest", pipeline.stage_ingest),
    ("keyframes", pipeline.stage_keyframes),
    ("enhance", pipeline.stage_enhance),
    ("sfm", pipeline.stage_sfm),
)


def run_to_sfm(log: Path, out: Path) -> dict[str, Any]:
    """ingest -> sfm for one log in a fresh run directory; times and the sfm report."""
    cfg = load_recon_config(None)
    cfg = dataclasses.replace(
        cfg,
        ingest=dataclasses.replace(
            cfg.ingest, smoother=dataclasses.replace(cfg.ingest.smoother, enabled=False)
        ),
    )
    shutil.rmtree(out, ignore_errors=True)
    inputs = ingest_mod.check_inputs([log], cfg.ingest)
    layout = RunLayout(out)
    layout.claim(inputs, force=True)
    ctx = pipeline._Context(layout, cfg, [log], pipeline.NullProgress())
    times: dict[str, tuple[float, float]] = {}
    warnings: list[str] = []
    for name, fn in STAGES:
        ctx.warnings = []
        t0, c0 = time.perf_counter(), time.process_time()
        body = fn(ctx)
        times[name] = (time.perf_counter() - t0, time.process_time() - c0)
        layout.write_stage_report(name, {"stage": name, "status": "done", **body, "warnings": ctx.warnings})
        warnings += ctx.warnings
    return {"layout": layout, "times": times, "warnings": warnings, "sfm": layout.read_stage_report("sfm")}


def centres(layout: RunLayout) -> dict[str, np.ndarray]:
    return {
        f.frame_id: np.asarray(f.world_from_cam_refined)[:3, 3]
        for f in read_frames_json(layout.sfm_frames)
        if f.status == "registered" and f.world_from_cam_refined is not None
    }


def keyframe_count(layout: RunLayout) -> int:
    return sum(f.status in ("registered", "unregistered") for f in read_frames_json(layout.sfm_frames))


def truth_centres(layout: RunLayout) -> dict[str, np.ndarray]:
    if not layout.truth_json.is_file():
        return {}
    doc = json.loads(layout.truth_json.read_text())
    poses = doc.get("world_from_cam", doc)
    return {k: np.asarray(v)[:3, 3] for k, v in poses.items() if isinstance(v, list)}


def rmse(a: dict[str, np.ndarray], b: dict[str, np.ndarray]) -> tuple[float, int]:
    common = sorted(set(a) & set(b))
    if not common:
        return float("nan"), 0
    d = np.array([a[k] - b[k] for k in common])
    return float(np.sqrt(np.mean(np.sum(d**2, axis=1)))), len(common)


def decisions(sfm: dict[str, Any]) -> str:
    rp = sfm.get("rotation_priors", {})
    out = []
    for agent, r in sorted(rp.get("agents", {}).items()):
        d = r["decision"]
        out.append(f"{agent} {d}" + (f" {r['difference_deg']:.1f}°" if d == "estimated" else ""))
    return ", ".join(out) or "not checked"


def run_extras(args: argparse.Namespace) -> None:
    print("\nOther logs (not tuned on): as logged, smoother off\n")
    print(f"{'log':<32} {'keyframes':>9} {'registered':>12} {'centre RMSE':>11}  rotation priors (mapper)")
    for log in args.extra:
        r = run_to_sfm(log, args.work / f"run-extra-{log.stem}")
        lay = r["layout"]
        c = centres(lay)
        n_kf = keyframe_count(lay)
        t_extra = truth_centres(lay)
        if not t_extra and args.extra_truth is not None:
            doc = json.loads(args.extra_truth.read_text())["world_from_cam"]
            t_extra = {k: np.asarray(v)[:3, 3] for k, v in doc.items()}
        e, _ = rmse(c, t_extra)
        print(
            f"{log.name:<32} {n_kf:>9} {len(c):>5} ({len(c) / max(n_kf, 1):>4.0%}) {e * 100:>8.2f} cm  "
            f"{decisions(r['sfm'])} ({r['sfm'].get('mapper', '?')})"
        )
        for w in r["warnings"]:
            if "mount" in w or "position priors" in w:
                print(f"  {w}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--log", type=Path, default=Path("sample_data/tower-sample.mcap"))
    ap.add_argument("--work", type=Path, default=Path("/tmp/conventions"))
    ap.add_argument("--variants", default=",".join(VARIANTS))
    ap.add_argument("--extra", type=Path, nargs="*", default=[])
    ap.add_argument(
        "--extra-truth",
        type=Path,
        default=None,
        help="JSON {world_from_cam: {frame id: 4x4}} for --extra logs",
    )
    ap.add_argument("--until-s", type=float, default=None, help="the first N seconds of the flight only")
    args = ap.parse_args()
    args.work.mkdir(parents=True, exist_ok=True)
    runs: list[tuple[str, dict[str, Any]]] = []
    if args.variants == "" and args.extra:
        run_extras(args)
        return
    original = args.log
    if args.until_s is not None:
        original = args.work / f"{args.log.stem}-original.mcap"
        rewrite(args.log, original, ORIGINAL, args.until_s)
    base = run_to_sfm(original, args.work / "run-original")
    runs.append(("original (baseline)", base))
    truth = truth_centres(base["layout"])
    base_c = centres(base["layout"])
    base_rmse, _ = rmse(base_c, truth)
    for v in [v for v in args.variants.split(",") if v]:
        log = args.work / f"{args.log.stem}-{v}.mcap"
        rewrite(args.log, log, v, args.until_s)
        runs.append((v, run_to_sfm(log, args.work / f"run-{v}")))
    window = "" if args.until_s is None else f" (first {args.until_s:g} s)"
    print(
        f"\nConventions table: {args.log}{window} rewritten, ingest -> sfm, smoother off "
        "(machine shared: see CPU s)\n"
    )
    head = (
        f"{'log':<20} {'keyframes':>9} {'registered':>12} {'centre RMSE':>11} {'vs base':>8} "
        f"{'Δ base':>8} {'pass':>5}  {'sfm wall/CPU s':>14}  rotation priors (mapper)"
    )
    print(head)
    print("-" * len(head))
    for name, r in runs:
        lay = r["layout"]
        c = centres(lay)
        n_kf = keyframe_count(lay)
        e, _ = rmse(c, truth)
        d, _ = rmse(c, base_c)
        frac = len(c) / max(n_kf, 1)
        ok = frac >= 0.95 and (e <= 1.1 * base_rmse or e <= base_rmse + 0.005)
        w, cpu = r["times"]["sfm"]
        print(
            f"{name:<20} {n_kf:>9} {len(c):>5} ({frac:>4.0%}) {e * 100:>8.2f} cm {e / base_rmse:>7.2f}x "
            f"{d * 100:>5.2f} cm {'yes' if ok else 'NO':>5}  {w:>6.0f}/{cpu:<6.0f}  "
            f"{decisions(r['sfm'])} ({r['sfm'].get('mapper', '?')})"
        )
    for name, r in runs:
        mount_lines = [w for w in r["warnings"] if "mount" in w or "lever arm" in w or "position priors" in w]
        for w in mount_lines:
            print(f"  {name}: {w}")
    if args.extra:
        run_extras(args)
    print(f"\npeak RSS {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MB")


if __name__ == "__main__":
    main()
