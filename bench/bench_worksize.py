"""Memory and time of `recon run` on a photo set at the working resolution, against the same photos at full
size, measured in the same invocation.

Usage:
    python bench/bench_worksize.py PHOTO_DIR [--work /tmp/bench-worksize] [--skip-full] [--json out.json]
    python bench/bench_worksize.py --generate DIR --count 100 --megapixels 20 [--seed 0]
    python bench/bench_worksize.py --log DIR/mission.mcap [--config cfg.toml] [--skip-full]

PHOTO_DIR holds JPEG photos without poses or calibration (e.g. a public photo set; never commit one). They
are packed, bytes unchanged and in name order, into a pose-less MCAP log (one camera, one photo per second,
Foxglove CompressedImage), which `recon run` reads like any log without poses: every photo is a keyframe,
SfM self-calibrates and runs without priors, the model is not metric.

Each configuration runs as its own `recon run` process: the default configuration (the working size of
configs/recon.toml) and, unless --skip-full, the full size (`sfm.max_image_size_px = 0`,
`dense.max_image_size_px = 0`). For each: wall time, CPU seconds of the process and its workers
(getrusage of the finished children), the peak memory of the process tree (bench_dense's sampler: RSS of
the recon process and its workers summed, sampled every 0.2 s), and the products from the run's report.
The terminal output (stdout + stderr) of each run is checked for COLMAP's glog lines (`I20261222 …`):
there should be none.

--generate writes COUNT synthetic photos of ~MEGAPIXELS (3:2) to DIR/photos and a log of them with their
poses and calibration to DIR/mission.mcap, for the memory check at camera sizes without shipping a data
set: the textured turbine scene (flightsim.world.scene) shot along a climbing orbit of the tower at 7 m
standoff, 10° and 0.5 m apart (rendered at a quarter of the size and upsampled, see `generate`), JPEG
quality 90.

Wall times on the shared 2-core machines swing with the load: read CPU seconds and the ratios of the rows
measured in the same invocation.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import re
import resource
import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

GLOG_LINE = re.compile(r"^[IWEF]\d{4,8} \d\d:\d\d:\d\d", re.MULTILINE)
FULL_SIZE_TOML = """
[sfm]
max_image_size_px = 0

[dense]
max_image_size_px = 0
"""


def pack_photos(photo_dir: Path, log: Path) -> int:
    """The JPEGs of `photo_dir` (name order) as a pose-less MCAP log with one camera; returns the count."""
    from aerial_common import logcontract as lc
    from flightsim.log.writer import McapLogWriter

    photos = sorted(p for p in photo_dir.iterdir() if p.suffix.lower() in (".jpg", ".jpeg"))
    if not photos:
        raise SystemExit(f"error: {photo_dir}: no .jpg / .jpeg photos")
    site = lc.SiteInfo(anchors_m={}, mission=photo_dir.name, simulator="bench_worksize (photos)")
    log.parent.mkdir(parents=True, exist_ok=True)
    with McapLogWriter(log, site=site, agents=["camera"], ground_truth=False, compression=None) as w:
        for k, p in enumerate(photos):
            w.image("camera", float(k), p.read_bytes())
    return len(photos)


def _peak_memory() -> type:
    """bench_dense's sampler of this process tree's summed RSS (the recon process is a child of this one)."""
    spec = importlib.util.spec_from_file_location("bench_dense", Path(__file__).with_name("bench_dense.py"))
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.PeakMemory


def run_recon(log: Path, out: Path, config: Path | None) -> dict[str, Any]:
    """`recon run LOG -o OUT` in its own process: wall, CPU (its own and its workers'), peak tree RSS."""
    shutil.rmtree(out, ignore_errors=True)
    cmd = [sys.executable, "-m", "recon.cli", "run", str(log), "-o", str(out)]
    if config is not None:
        cmd += ["--config", str(config)]
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    import psutil  # installed in the venv, not a declared dependency

    own = psutil.Process().memory_info().rss  # this (idle) process is in the sampled tree: subtracted
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    with _peak_memory()(period_s=0.2) as peak:
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
        stdout, stderr = proc.communicate()
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if proc.returncode != 0:
        raise SystemExit(f"error: recon run failed ({proc.returncode}):\n{stderr[-3000:]}")
    report = json.loads((out / "report" / "report.json").read_text())
    dense = report.get("dense") or {}
    sfm = json.loads((out / "sfm" / "report.json").read_text())
    return {
        "wall_s": wall,
        "cpu_s": (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime),
        "peak_tree_rss_mib": (peak.peak_bytes - own) / 2**20,
        "glog_lines_on_terminal": len(GLOG_LINE.findall(stdout + stderr)),
        "stage_s": {k: round(v, 1) for k, v in (report.get("timings_s") or {}).items()},
        "keyframes": report.get("keyframes"),
        "registered": report.get("registered"),
        "points": report.get("points"),
        "mean_reprojection_error_px": report.get("mean_reprojection_error_px"),
        "cameras": sfm.get("cameras"),
        "depth_maps": (dense.get("depth_maps") or {}).get("written"),
        "fused_points": dense.get("fused_points"),
        "mesh_faces": dense.get("mesh_faces"),
        "seconds_per_depth_map": (dense.get("seconds_per_depth_map") or {}).get("median"),
    }


def generate(out_dir: Path, count: int, megapixels: float, seed: int) -> Path:
    """COUNT photos of ~MEGAPIXELS (3:2) of the textured turbine tower and a log of them with poses and
    calibration (see the module docstring); returns the log's path."""
    import math

    import cv2

    from aerial_common.frames import RigidTransform, look_at
    from flightsim.sensors.camera import Camera, CameraConfig
    from flightsim.world.scene import SceneConfig, build_scene
    from flightsim.world.structure import StructureConfig, build_turbine
    from tests.test_ingest import EXTRINSIC, write_mission_log

    width = int(round(math.sqrt(megapixels * 1e6 * 1.5) / 32.0)) * 32
    height = int(round(width / 1.5 / 32.0)) * 32
    rng = np.random.default_rng(seed)
    structure = build_turbine(StructureConfig())
    scene = build_scene(structure, SceneConfig(preset="textured"), rng)
    # A 20 MP inspection camera's field of view (1" sensor, 8.8 mm lens: ~62° x 44°), rendered at a
    # quarter of the size and upsampled 4x (bicubic): the files, their decoding and every buffer sized
    # by the camera are those of the full size; the detail is that of the quarter.
    small = Camera(CameraConfig(width=width // 4, height=height // 4, vfov_deg=44.0, motion_blur=False))
    f = 4.0 * small.K[0, 0]
    K = np.array([[f, 0.0, (width - 1) / 2.0], [0.0, f, (height - 1) / 2.0], [0.0, 0.0, 1.0]])
    axis = np.array([*structure.axis_xy_m, 0.0])

    def world_from_cam(s: float) -> np.ndarray:
        z = 8.0 + 0.5 * s
        r = float(structure.tower_radius_at(z)) + 7.0
        a = math.radians(10.0 * s)
        eye = axis + np.array([r * math.cos(a), r * math.sin(a), z])
        return look_at(eye, axis + np.array([0.0, 0.0, z])).matrix()

    photos = out_dir / "photos"
    photos.mkdir(parents=True, exist_ok=True)
    jpegs = []
    t0 = time.perf_counter()
    for k in range(count):
        pose = RigidTransform.from_matrix(world_from_cam(float(k)))
        rgb = small.render(scene, pose, rng=rng).image_rgb
        big = cv2.resize(cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), (width, height), interpolation=cv2.INTER_CUBIC)
        ok, buf = cv2.imencode(".jpg", big, [cv2.IMWRITE_JPEG_QUALITY, 90])
        (photos / f"img_{k:04d}.jpg").write_bytes(buf.tobytes())
        jpegs.append(buf.tobytes())
        print(f"  {k + 1}/{count} {width}x{height} {time.perf_counter() - t0:.0f} s", flush=True)

    body_from_cam_inv = EXTRINSIC.inverse().matrix()

    def body(_agent: int, t: float) -> tuple[np.ndarray, np.ndarray]:
        m = world_from_cam(t - 0.5) @ body_from_cam_inv  # image k is logged at t = k + 0.5
        return m[:3, 3], m[:3, :3]

    log = out_dir / "mission.mcap"
    write_mission_log(
        log, agents=("agent1",), duration_s=float(count), image_dt_s=1.0, pose_dt_s=0.1,
        jpegs={"agent1": jpegs}, pose_of=body, truth=False, camera=(K, np.zeros(5), width, height),
    )  # fmt: skip
    return log


def _row(name: str, values: list[Any], fmt: str) -> str:
    cells = [("-" if v is None else fmt.format(v)).rjust(12) for v in values]
    return f"{name:<34}" + "".join(cells)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("photos", type=Path, nargs="?")
    ap.add_argument("--log", type=Path, help="run on this log instead of packing PHOTO_DIR")
    ap.add_argument("--config", type=Path, help="a recon configuration for both runs")
    ap.add_argument("--work", type=Path, default=Path("/tmp/bench-worksize"))
    ap.add_argument("--skip-full", action="store_true", help="only the working size")
    ap.add_argument("--json", type=Path)
    ap.add_argument("--generate", type=Path, help="write synthetic photos to this folder and stop")
    ap.add_argument("--count", type=int, default=100)
    ap.add_argument("--megapixels", type=float, default=20.0)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    if args.generate is not None:
        print(f"wrote {generate(args.generate, args.count, args.megapixels, args.seed)}")
        return
    if args.photos is None and args.log is None:
        ap.error("PHOTO_DIR or --log is needed (or --generate)")
    os.nice(10)
    work: Path = args.work
    work.mkdir(parents=True, exist_ok=True)
    if args.log is not None:
        log, n = args.log, None
    else:
        log = work / "photos.mcap"
        n = pack_photos(args.photos, log)
    full_cfg = work / "full-size.toml"
    base = f"extends = {json.dumps(str(args.config.resolve()))}\n" if args.config else ""
    full_cfg.write_text(base + FULL_SIZE_TOML)
    configs: list[tuple[str, Path | None]] = [("working size", args.config)]
    if not args.skip_full:
        configs.append(("full size", full_cfg))
    results = {}
    for name, cfg in configs:
        print(f"running {name} …", flush=True)
        results[name] = run_recon(log, work / name.replace(" ", "-"), cfg)
    names = list(results)
    rows = [results[k] for k in names]
    what = f"{n} photos from {args.photos}" if n is not None else str(log)
    print(f"\n{what} (machine shared: compare CPU seconds and ratios)")
    print(f"{'':<34}" + "".join(k.rjust(12) for k in names))
    cams = [r["cameras"][0] if r["cameras"] else {} for r in rows]
    print(_row("SfM camera (working) px", [f"{c.get('width')}x{c.get('height')}" for c in cams], "{}"))
    print(_row("registered / keyframes", [f"{r['registered']}/{r['keyframes']}" for r in rows], "{}"))
    print(_row("sparse points", [r["points"] for r in rows], "{:d}"))
    print(_row("mean reprojection error px", [r["mean_reprojection_error_px"] for r in rows], "{:.3f}"))
    print(_row("depth maps", [r["depth_maps"] for r in rows], "{:d}"))
    print(_row("s per depth map (median)", [r["seconds_per_depth_map"] for r in rows], "{:.2f}"))
    print(_row("fused points", [r["fused_points"] for r in rows], "{:d}"))
    print(_row("mesh faces", [r["mesh_faces"] for r in rows], "{:d}"))
    print(_row("wall s", [r["wall_s"] for r in rows], "{:.1f}"))
    print(_row("CPU s (process + workers)", [r["cpu_s"] for r in rows], "{:.1f}"))
    print(_row("peak memory, process tree MiB", [r["peak_tree_rss_mib"] for r in rows], "{:.0f}"))
    print(_row("glog lines on the terminal", [r["glog_lines_on_terminal"] for r in rows], "{:d}"))
    for k, r in zip(names, rows):
        print(f"  {k}: stage wall s {r['stage_s']}")
    if args.json:
        args.json.write_text(json.dumps({"input": what, "runs": results}, indent=2))


if __name__ == "__main__":
    main()
