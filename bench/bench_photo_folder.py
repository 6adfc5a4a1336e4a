"""Benchmark: photo folders through `recon run` (recon.photos), on a simulated geotagged folder and on a real
one.

`sim`: a finished run of a simulated log (default: the shipped sample's) gives each frame's image and its
true camera pose (ingest/truth.json). Each frame becomes a JPEG with EXIF GPS at its true camera centre plus
consumer-GPS noise (σ east/north and up, seeded), converted to WGS84 through the log's georeference
(aerial_common.geodesy, i.e. pyproj in reverse), the capture time, the focal length with
FocalPlaneXResolution, and DJI-style XMP gimbal yaw / pitch / roll from the true rotation; each drone is
one camera (its own serial). `recon run FOLDER` (SfM only) then builds its own georeference from the
photos. The table compares, in the same run, the GPS priors (the baseline: what the photos alone say) and
the refined camera centres with the truth, both in the photo run's site frame (truth -> WGS84 through the
log's georeference -> the run's frame through its own). The GeoJSON check: one defect is stored at the
refined centre of a registered frame, `recon export --format geojson` is parsed back, and its coordinates
are compared with that frame's true centre in WGS84.

`real`: a folder of geotagged photos (e.g. an OpenDroneMap sample set; `--limit` takes the first N by
name). Registered, |refined camera centre − its own GPS| (median, p90), wall / CPU / peak RSS.

Run: .venv/bin/python bench/bench_photo_folder.py sim [--from-run runs/sample] [--sigma-h 1.5]
         [--sigma-v 3.0] [--seed 0] [--workdir DIR]
     .venv/bin/python bench/bench_photo_folder.py real --folder DIR [--limit 30] [--workdir DIR]
The machine may be shared: wall times vary; CPU seconds and RSS are per run.
"""

from __future__ import annotations

import argparse
import csv
import json
import shutil
import subprocess
import sys
from datetime import datetime, timedelta
from pathlib import Path

import numpy as np
from PIL import Image

from aerial_common import logcontract as lc
from aerial_common.geodesy import enu_from_site, site_to_wgs84, wgs84_to_site
from aerial_common.run.frame_geo import georeference
from aerial_common.run.frames import read_frames_json
from aerial_common.run.layout import RunLayout
from recon.photos import gimbal_angles
from tests.fixtures.photo_fixture import dji_xmp, write_photo

CONFIG = """
[dense]
enabled = false
"""


def _recon(folder: Path, out: Path, cfg: Path) -> dict[str, float]:
    recon = Path(sys.executable).parent / "recon"
    cmd = ["/usr/bin/time", "-f", "TIME %e %U %S %M", str(recon), "run", str(folder), "-o", str(out)]
    cmd += ["--config", str(cfg), "--force"]
    p = subprocess.run(cmd, capture_output=True, text=True)
    warn = [ln for ln in p.stderr.splitlines() if ln.startswith(("warning:", "error:"))]
    for ln in warn[:12]:
        print("  " + ln)
    if p.returncode != 0:
        print(p.stderr[-3000:], file=sys.stderr)
        raise SystemExit(f"recon run {folder} failed ({p.returncode})")
    line = next(ln for ln in p.stderr.splitlines() if ln.startswith("TIME "))
    wall, user, sys_s, rss = line.split()[1:]
    return {"wall_s": float(wall), "cpu_s": float(user) + float(sys_s), "rss_mb": int(rss) / 1024}


def _stats(d: np.ndarray) -> str:
    if d.size == 0:
        return "n 0"
    return (
        f"n {d.size}, RMSE {np.sqrt(np.mean(d**2)):.3f}, median {np.median(d):.3f}, "
        f"p90 {np.percentile(d, 90):.3f}, max {d.max():.3f}"
    )


def simulate(args: argparse.Namespace) -> None:
    src = RunLayout(args.from_run)
    frames = read_frames_json(src.frames_json)
    truth = json.loads(src.truth_json.read_text())["world_from_cam"]
    site = json.loads(src.site_json.read_text())
    g = site["georeference"]
    log_geo = lc.Georeference(g["latitude_deg"], g["longitude_deg"], g["height_m"], g["heading_deg"])
    start = datetime.fromisoformat((site.get("start_time_utc") or "2026-06-01T10:00:00").rstrip("Z"))
    wd = args.workdir
    folder = wd / "photos"
    shutil.rmtree(folder, ignore_errors=True)
    folder.mkdir(parents=True)
    rng = np.random.default_rng(args.seed)
    sigma = np.array([args.sigma_h, args.sigma_h, args.sigma_v])
    to_enu = enu_from_site(log_geo.heading_deg)
    names: dict[str, str] = {}
    agents = set(args.agents.split(",")) if args.agents else None
    for k, f in enumerate(frames):
        if f.frame_id not in truth or (agents and f.agent not in agents) or k % args.every:
            continue
        T = np.asarray(truth[f.frame_id])
        noisy_enu = to_enu @ T[:3, 3] + rng.normal(0.0, sigma)
        lat, lon, h = site_to_wgs84(to_enu.T @ noisy_enu, log_geo)[0]
        rgb = np.asarray(Image.open(src.image(f)).convert("RGB"))
        fx = float(f.K[0, 0])
        focal_mm = 4.5
        serial = {"agent1": "SIM0001", "agent2": "SIM0002"}.get(f.agent, f.agent)
        name = f"{f.agent}_{f.frame_id.split('/')[-1]}.JPG"
        names[name] = f.frame_id
        write_photo(
            folder / name, rgb, lat_lon_alt=(lat, lon, h), time=start + timedelta(seconds=f.t_s),
            make="SIM", model=f"FLIGHTSIM {serial}", focal_mm=focal_mm, focal_plane_px_per_mm=fx / focal_mm,
            xmp=dji_xmp(gimbal_angles(to_enu @ T[:3, :3])), quality=95,
        )  # fmt: skip
    print(
        f"wrote {len(names)} photos to {folder} "
        f"(GPS noise σ {args.sigma_h} m horizontal, {args.sigma_v} m up)"
    )
    cfg = wd / "sfm_only.toml"
    cfg.write_text(CONFIG)
    out = wd / "run"
    cost = _recon(folder, out, cfg)
    layout = RunLayout(out)
    run_geo = georeference(layout)
    assert run_geo is not None, "the photo run has no georeference"
    rows = {r["frame_id"]: r for r in csv.DictReader(layout.frames_csv.open())}
    got = read_frames_json(layout.frames_json)
    true_c, prior_c, ref_c, ids = [], [], [], []
    for fr in got:
        src_name = Path(rows[fr.frame_id]["source"]).name
        T = np.asarray(truth[names[src_name]])
        wgs = site_to_wgs84(T[:3, 3], log_geo)
        c = wgs84_to_site(wgs, run_geo)[0]
        true_c.append(c)
        prior_c.append(fr.centre_prior_m)
        ref_c.append(
            np.full(3, np.nan) if fr.world_from_cam_refined is None else fr.world_from_cam_refined[:3, 3]
        )
        ids.append((fr.frame_id, names[src_name]))
    true_c, prior_c, ref_c = np.array(true_c), np.array(prior_c), np.array(ref_c)
    reg = ~np.isnan(ref_c[:, 0])
    rep = json.loads(layout.report_json.read_text()) if layout.report_json.is_file() else {}
    print()
    print(f"| photo run | registered {int(reg.sum())} / {len(got)} | reproj "
          f"{rep.get('mean_reprojection_error_px', float('nan')):.3f} px | wall {cost['wall_s']:.0f} s | "
          f"CPU {cost['cpu_s']:.0f} s | peak RSS {cost['rss_mb']:.0f} MB |")  # fmt: skip
    print("| camera centres vs truth (m, run's own georeference) | all 3-D | horizontal | vertical |")
    print("|---|---|---|---|")
    for label, c, m in (
        ("GPS priors, all frames (baseline)", prior_c, np.ones(len(got), bool)),
        ("GPS priors, registered frames", prior_c, reg),
        ("refined, registered frames", ref_c, reg),
    ):
        d = c[m] - true_c[m]
        print(f"| {label} | {_stats(np.linalg.norm(d, axis=1))} | {_stats(np.linalg.norm(d[:, :2], axis=1))} "
              f"| {_stats(np.abs(d[:, 2]))} |")  # fmt: skip
    geojson_check(layout, got, reg, ids, truth, log_geo)


def geojson_check(layout, got, reg, ids, truth, log_geo) -> None:
    from review.export import export_defects
    from review.store import DefectRecord, DefectStore

    k = int(np.flatnonzero(reg)[len(np.flatnonzero(reg)) // 2])
    fr = got[k]
    with DefectStore(layout.defects_db) as store:
        store.add(
            DefectRecord(
                category="crack", severity=3, position_m=tuple(fr.world_from_cam_refined[:3, 3]),
                normal=(0.0, 0.0, 1.0), confidence="approximate", note="bench: at a refined camera centre",
                inspector="bench", source_frame_id=fr.frame_id, source_pixel=(10.0, 10.0),
            )
        )  # fmt: skip
    path = export_defects(layout, "geojson", "bench.geojson")
    doc = json.loads(Path(path).read_text())
    (feat,) = doc["features"]
    lon, lat, *h = feat["geometry"]["coordinates"]
    t_lat, t_lon, t_h = site_to_wgs84(np.asarray(truth[ids[k][1]])[:3, 3], log_geo)[0]
    en = wgs84_to_site([[lat, lon, h[0] if h else t_h]], lc.Georeference(t_lat, t_lon, t_h, 90.0))[0]
    print(
        f"GeoJSON {path.name}: {doc['type']}, {len(doc['features'])} feature, point ({lat:.7f}, {lon:.7f}"
        f"{', ' + format(h[0], '.2f') if h else ''}); the frame's true centre ({t_lat:.7f}, {t_lon:.7f}, "
        f"{t_h:.2f}): {np.linalg.norm(en[:2]):.3f} m horizontally, {en[2]:+.3f} m vertically"
    )


def real(args: argparse.Namespace) -> None:
    wd = args.workdir
    files = sorted(
        p for p in args.folder.rglob("*") if p.suffix.lower() in (".jpg", ".jpeg", ".tif", ".tiff")
    )
    if args.limit:
        files = files[: args.limit]
    folder = wd / "photos"
    shutil.rmtree(folder, ignore_errors=True)
    folder.mkdir(parents=True)
    for p in files:
        (folder / p.name).symlink_to(p.resolve())
    print("| set | mapper | GPS priors | photos | registered | reproj px | |camera − own GPS| m | wall s "
          "| CPU s | peak RSS MB |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|---|---|")
    for mapper in args.mappers.split(","):
        cfg = wd / f"{mapper}.toml"
        extra = f"\n[ingest.photos]\nuse_gps = {'false' if args.no_gps else 'true'}\n"
        cfg.write_text(
            CONFIG.replace("[dense]", f'[sfm]\nmapper = "{mapper}"\n{args.extra_toml}\n[dense]') + extra
        )
        out = wd / f"run_{mapper}"
        cost = _recon(folder, out, cfg)
        layout = RunLayout(out)
        got = read_frames_json(layout.frames_json)
        srcs = json.loads((layout.ingest_frames.parent / "sources.json").read_text())["frames"]
        d = np.array(
            [
                np.linalg.norm(f.world_from_cam_refined[:3, 3] - f.centre_prior_m)
                for f in got
                if f.world_from_cam_refined is not None and srcs[f.frame_id]["position_prior"]
            ]
        )
        sfm = json.loads((out / "sfm" / "report.json").read_text())
        reg = sfm.get("registered", 0)
        reproj = sfm.get("mean_reprojection_error_px") or float("nan")
        gps = f"median {np.median(d):.2f}, p90 {np.percentile(d, 90):.2f}" if d.size else "–"
        print(f"| {args.folder.name} | {mapper} | {'no' if args.no_gps else 'yes'} | {len(got)} | {reg} | "
              f"{reproj:.3f} | {gps} | {cost['wall_s']:.0f} | {cost['cpu_s']:.0f} | {cost['rss_mb']:.0f} |",
              flush=True)  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="mode", required=True)
    s = sub.add_parser("sim")
    s.add_argument("--from-run", type=Path, default=Path("runs/sample"))
    s.add_argument("--sigma-h", type=float, default=1.5)
    s.add_argument("--sigma-v", type=float, default=3.0)
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--agents", default="", help="comma-separated agents to take (default: all)")
    s.add_argument("--every", type=int, default=1, help="take every n-th frame")
    s.add_argument("--workdir", type=Path, default=Path("runs/bench_photo_sim"))
    r = sub.add_parser("real")
    r.add_argument("--folder", type=Path, required=True)
    r.add_argument("--limit", type=int, default=0)
    r.add_argument("--extra-toml", default="", help="TOML appended to the run's config")
    r.add_argument("--mappers", default="incremental", help="comma-separated sfm.mapper values to compare")
    r.add_argument(
        "--no-gps", action="store_true", help="ignore the GPS tags (ingest.photos.use_gps = false)"
    )
    r.add_argument("--workdir", type=Path, default=Path("runs/bench_photo_real"))
    args = ap.parse_args()
    args.workdir.mkdir(parents=True, exist_ok=True)
    simulate(args) if args.mode == "sim" else real(args)


if __name__ == "__main__":
    main()
