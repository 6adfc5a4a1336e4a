"""Benchmark of the SfM stage (recon.sfm) against pycolmap's plain path, and of CLAHE's effect on SIFT.

Part 1 — SfM. Keyframes are rendered (tests/fixtures/synthetic_scene.py, 640x480, ray cast) along a helix
around a textured tower, N frames per turn at a constant pitch (1.5 m per turn); the runs take the first
k·N frames (k turns) for each k of `--scales` (default N, 2N, 4N): a mission k times as long. The
camera-centre priors are the true centres plus Gaussian noise (σ per axis, default 0.3 m).
On the same images, in the same run:
- ours (SfmConfig defaults): known intrinsics, priors with covariance, OpenCV SIFT, spatial matching
  on the priors (3-D) plus per-agent sequential neighbours, mapping from the prior poses
  (triangulation, robust prior-weighted BA, re-triangulation), final robust prior BA;
- baseline (plain COLMAP): the same database and intrinsics, COLMAP's default SIFT (first_octave -1),
  exhaustive matching, incremental mapping without priors, then a robust similarity onto the prior
  positions (align_reconstruction_to_locations). It runs for `--baseline-scales` only (default N and
  2N and 4N; at 4N it takes ~10 CPU-minutes here, ~25 minutes wall on 2 loaded cores).
`--ours-incremental` also runs our pairing and priors with COLMAP's incremental mapper and default
SIFT (the previous pipeline), to separate the effect of the SIFT settings and of the mapper.
The tables give registered frames, verified pairs per frame, camera-centre error against the truth
(RMSE / median / max) for each method and the priors, the time per sub-step (wall and CPU of all
threads), our CPU time per frame (flat when our cost is linear in the frames) and the ratios
baseline / ours per N.

Scaling: ours costs about a constant per verified pair (matching, triangulation, BA observations), and
the pairs per frame grow until the spatial neighbourhood is full: one turn has only along-track
neighbours (~3 pairs per frame), two turns add the turn above or below (~6), from four turns on
interior frames see both (~9-10, bounded by spatial_max_neighbors). Between N and 2N both methods'
matching therefore grows about 4x; from 2N on ours grows linearly and the exhaustive baseline
quadratically.

Part 2 — CLAHE. Close-up frames (with sensor noise) of a textured tower and of a white (3 % contrast)
tower: COLMAP SIFT keypoints per frame and SfM registration on the originals and on the CLAHE copies.

Run from the repository root (the scene helper is imported from tests/): .venv/bin/python -m bench.bench_sfm
[--n 40] [--scales 1,2,4] [--baseline-scales 1,2,4] [--sigma 0.3]
     [--seed 0] [--workdir DIR] [--skip-clahe]
Timings on shared machines vary up to 2x between runs: compare ratios within one run.
"""

from __future__ import annotations

import argparse
import dataclasses
import resource
import shutil
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from aerial_common.run.frames import image_name
from recon import colmap
from recon.enhance import EnhanceConfig, enhance_frames
from recon.sfm import SfmConfig, SfmResult, pose_errors, run_sfm
from tests.fixtures.synthetic_scene import helix_poses, make_scene, render_dataset

STEPS = ("extract", "match", "mapping", "triangulate", "mapping BA", "align/final BA", "total")


def _peak_rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _steps(res: SfmResult, key: str = "timings_s") -> dict[str, float]:
    t = res.stats[key]
    return {
        "extract": t.get("extract", 0.0),
        "match": t.get("match", 0.0) + t.get("match_spatial", 0.0) + t.get("match_sequential", 0.0),
        "mapping": t.get("mapping", 0.0),
        # inside "mapping", prior_poses mapper only
        "triangulate": t.get("mapping_triangulate", 0.0),
        "mapping BA": t.get("mapping_ba", 0.0),
        "align/final BA": t.get("align", 0.0) + t.get("final_ba", 0.0),
        "total": t["total"],
    }


PITCH_M = 1.5  # helix rise per turn


def bench_sfm(
    root: Path,
    n: int,
    scales: list[int],
    baseline_scales: list[int],
    sigma_m: float,
    seed: int,
    max_features: int,
    with_incremental: bool,
) -> None:
    rng = np.random.default_rng(seed)
    scene = make_scene(rng)
    turns = max(scales)
    poses = helix_poses(turns * n, radius_m=6.0, z0_m=1.5, z1_m=1.5 + PITCH_M * turns, turns=float(turns))
    t0 = time.perf_counter()
    ds = render_dataset(
        root / "images",
        rng,
        width=640,
        height=480,
        prior_sigma_m=sigma_m,
        supersample=1,
        scene=scene,
        poses=poses,
    )
    print(f"rendered {len(ds.frames)} frames at 640x480 in {time.perf_counter() - t0:.1f} s")
    # The rendered texture yields ~7500 SIFT features per frame, far more than real footage (measured:
    # ~580 at 640x480 on a turbine); both methods get the same cap so the bench runs in minutes.
    ours_cfg = SfmConfig(num_threads=2, seed=seed, sift_max_num_features=max_features)
    base_cfg = dataclasses.replace(
        ours_cfg,
        sift_extractor="colmap",
        sift_first_octave=-1,  # COLMAP's default
        mapper="incremental",
        reprojection_loss="trivial",
        pairing="exhaustive",
        use_prior_position=False,
        align_without_priors=True,
        sequential_overlap=0,
        ba_global_ratio=1.1,  # COLMAP's default
    )
    methods = [("baseline", base_cfg), ("ours", ours_cfg)]
    if with_incremental:
        inc_cfg = dataclasses.replace(
            ours_cfg, sift_extractor="colmap", mapper="incremental", reprojection_loss="trivial"
        )
        methods.append(("ours-inc", inc_cfg))
    rows = []
    for k in sorted(scales):
        count = k * n
        frames = ds.frames[:count]
        log = root / f"colmap_{count}.log"
        res = {}
        for name, cfg in methods:
            if name != "ours" and k not in baseline_scales:
                continue
            res[name] = run_sfm(frames, ds.image_dir, root / f"{name}_{count}", cfg, log)
            print(
                f"  N={count} {name}: done in {res[name].stats['timings_s']['total']:.1f} s, "
                f"peak RSS {_peak_rss_mib():.0f} MiB",
                flush=True,
            )
        rows.append((count, res, [f.frame_id for f in frames]))

    truth = ds.world_from_cam_true
    print()
    print(
        f"SfM on rendered keyframes, 640x480, {n} frames per helix turn, priors σ = {sigma_m} m per axis, "
        f"SIFT cap {max_features}, 2 threads"
    )
    print(
        f"{'N':>4} {'method':<9}{'registered':>11}{'models':>8}{'kp/frame':>9}{'pairs':>7}{'pairs/fr':>9}"
        f"{'points':>8}{'reproj px':>10}{'RMSE m':>9}{'median m':>9}{'max m':>8}"
        f"{'rot med°':>9}{'rot max°':>9}"
    )
    for count, res, ids in rows:
        for name, r in res.items():
            e = pose_errors(r.frames, truth, "refined")
            models = "/".join(str(m["registered"]) for m in r.stats["models"]) or "-"
            pairs = r.stats["pairing"]["verified_pairs"]
            print(
                f"{count:>4} {name:<9}{r.num_registered:>11}{models:>8}"
                f"{r.stats['keypoints'] / len(r.frames):>9.0f}{pairs:>7}{pairs / count:>9.1f}"
                f"{r.stats['points']:>8}{r.stats['mean_reprojection_error_px']:>10.3f}"
                f"{e.centre_rmse_m:>9.3f}{e.centre_median_m:>9.3f}{e.centre_max_m:>8.3f}"
                f"{e.rotation_median_deg:>9.3f}{e.rotation_max_deg:>9.3f}"
            )
        p = pose_errors(res["ours"].frames, truth, "prior", frame_ids=ids)
        print(
            f"{count:>4} {'priors':<9}{'':>62}{p.centre_rmse_m:>9.3f}{p.centre_median_m:>9.3f}"
            f"{p.centre_max_m:>8.3f}{p.rotation_median_deg:>9.3f}{p.rotation_max_deg:>9.3f}"
        )
    for key, label in (("timings_s", "wall time"), ("cpu_s", "CPU time, all threads")):
        print()
        print(f"{label} per sub-step, s")
        print(f"{'N':>4} {'method':<9}" + "".join(f"{s:>15}" for s in STEPS) + f"{'per frame':>11}")
        for count, res, _ in rows:
            for name, r in res.items():
                st = _steps(r, key)
                print(
                    f"{count:>4} {name:<9}"
                    + "".join(f"{st[s]:>15.2f}" for s in STEPS)
                    + f"{st['total'] / count:>11.3f}"
                )
    print()
    print("ratio baseline / ours")
    print(
        f"{'N':>4} {'method':<9}{'CPU total':>12}{'wall total':>12}{'CPU match+map':>15}{'CPU extract':>13}"
        f"{'CPU match':>11}"
    )
    for count, res, _ in rows:
        if "baseline" not in res:
            continue
        b, bw = _steps(res["baseline"], "cpu_s"), _steps(res["baseline"], "timings_s")
        for name in [m for m in res if m != "baseline"]:
            o, ow = _steps(res[name], "cpu_s"), _steps(res[name], "timings_s")
            mm_b = b["match"] + b["mapping"] + b["align/final BA"]
            mm_o = o["match"] + o["mapping"] + o["align/final BA"]
            print(
                f"{count:>4} {name:<9}{b['total'] / o['total']:>12.2f}{bw['total'] / ow['total']:>12.2f}"
                f"{mm_b / mm_o:>15.2f}{b['extract'] / o['extract']:>13.2f}{b['match'] / o['match']:>11.2f}"
            )
    print()
    print("summary: baseline against ours, same frames, same run (s; registered; centre RMSE vs truth, m)")
    print(
        f"{'N':>4}{'base CPU':>10}{'base wall':>10}{'ours CPU':>10}{'ours wall':>10}{'ratio CPU':>10}"
        f"{'ratio wall':>11}{'reg base':>9}{'reg ours':>9}{'RMSE base':>10}{'RMSE ours':>10}"
    )
    for count, res, _ in rows:
        if "baseline" not in res:
            continue
        b, o = res["baseline"], res["ours"]
        bc, bw = b.stats["cpu_s"]["total"], b.stats["timings_s"]["total"]
        oc, ow = o.stats["cpu_s"]["total"], o.stats["timings_s"]["total"]
        print(
            f"{count:>4}{bc:>10.1f}{bw:>10.1f}{oc:>10.1f}{ow:>10.1f}{bc / oc:>10.2f}{bw / ow:>11.2f}"
            f"{b.num_registered:>9}{o.num_registered:>9}"
            f"{pose_errors(b.frames, truth, 'refined').centre_rmse_m:>10.3f}"
            f"{pose_errors(o.frames, truth, 'refined').centre_rmse_m:>10.3f}"
        )
    print()
    print("growth of the CPU time from the previous N (x; 2.0 = linear when N doubles)")
    print(f"{'N':>4} {'frames x':>9}" + "".join(f"{m:>10}" for m, _ in methods))
    for (c0, r0, _), (c1, r1, _) in zip(rows, rows[1:]):
        cells = []
        for name, _ in methods:
            if name in r0 and name in r1:
                cells.append(f"{r1[name].stats['cpu_s']['total'] / r0[name].stats['cpu_s']['total']:>10.2f}")
            else:
                cells.append(f"{'-':>10}")
        print(f"{c1:>4} {c1 / c0:>9.1f}" + "".join(cells))
    print(f"peak RSS {_peak_rss_mib():.0f} MiB (ru_maxrss, whole process)")


def bench_clahe(root: Path, seed: int, n: int = 12, noise_dn: float = 1.0) -> None:
    """Close-ups where the tower fills the image, with sensor noise (σ = noise_dn grey levels) added
    because CLAHE amplifies noise as well as texture. SIFT is uncapped here (16384) so that the
    keypoint counts are not truncated."""
    rng = np.random.default_rng(seed + 1)
    cfg = EnhanceConfig()
    default_peak = SfmConfig().sift_peak_threshold
    print()
    print(
        f"CLAHE (clip {cfg.clip_limit}, {cfg.tile_grid}x{cfg.tile_grid} tiles) on {n} close-ups (640x480, "
        f"the tower fills the image, sensor noise σ {noise_dn} DN):\n"
        "COLMAP SIFT keypoints per frame (mean), frames registered by SfM with priors, median centre error"
    )
    print(
        f"{'surface':<20}{'grey std':>9}{'CLAHE':>7}{'SIFT peak':>11}{'keypoints':>11}"
        f"{'registered':>12}{'err m':>8}"
    )
    for label, contrast in (("textured tower", 1.0), ("white tower (3 %)", 0.03)):
        scene = make_scene(rng, tower_radius_m=3.0, tower_contrast=contrast)
        # 2 m from a 3 m radius tower, looking level: its surface fills the whole image.
        poses = helix_poses(n, radius_m=5.0, z0_m=4.0, z1_m=4.6, turns=0.15, look_down_m=0.0)
        d = root / f"clahe_{contrast}"
        ds = render_dataset(
            d / "orig", rng, n=n, width=640, height=480, supersample=1, scene=scene, poses=poses
        )
        names = [image_name(f) for f in ds.frames]
        for nm in names:
            img = cv2.imread(str(d / "orig" / nm)).astype(np.float64)
            img += rng.normal(0.0, noise_dn, img.shape)
            cv2.imwrite(str(d / "orig" / nm), np.clip(np.round(img), 0, 255).astype(np.uint8))
        enhance_frames(ds.frames, d / "orig", d / "clahe", cfg)
        grey = cv2.imread(str(d / "orig" / names[0]), cv2.IMREAD_GRAYSCALE).astype(float)
        peaks = (default_peak,) if contrast == 1.0 else (default_peak, 0.002)
        for peak in peaks:
            for kind in ("orig", "clahe"):
                sfm_cfg = SfmConfig(
                    num_threads=2,
                    seed=seed,
                    sift_extractor="colmap",  # the keypoint counts are COLMAP's SIFT's
                    sift_max_num_features=16384,
                    sift_peak_threshold=peak,
                )
                res = run_sfm(ds.frames, d / kind, d / f"sfm_{kind}_{peak}", sfm_cfg, d / "colmap.log")
                kp = float(np.mean(list(colmap.keypoint_counts(res.database_path).values())))
                err = pose_errors(res.frames, ds.world_from_cam_true, "refined").centre_median_m
                print(
                    f"{label:<20}{grey.std():>9.1f}{'on' if kind == 'clahe' else 'off':>7}{peak:>11.4f}"
                    f"{kp:>11.0f}{res.num_registered:>9}/{n:<2}{err:>8.3f}"
                )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--n", type=int, default=40, help="frames per helix turn (N)")
    ap.add_argument("--scales", default="1,2,4", help="run k·N frames (k turns) for each k")
    ap.add_argument("--baseline-scales", default="1,2,4", help="the k at which the baseline also runs")
    ap.add_argument("--sigma", type=float, default=0.3, help="prior noise per axis, m")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--features", type=int, default=2048, help="SIFT features per frame, both methods")
    ap.add_argument("--workdir", type=Path, default=None, help="keep the artifacts here")
    ap.add_argument("--skip-clahe", action="store_true")
    ap.add_argument("--ours-incremental", action="store_true", help="also run the previous pipeline")
    args = ap.parse_args()
    root = args.workdir or Path(tempfile.mkdtemp(prefix="bench_sfm_"))
    root.mkdir(parents=True, exist_ok=True)
    try:
        scales = sorted({int(k) for k in args.scales.split(",")})
        baseline_scales = [int(k) for k in args.baseline_scales.split(",") if k]
        if not set(baseline_scales) <= set(scales):
            ap.error("--baseline-scales must be a subset of --scales")
        bench_sfm(
            root,
            args.n,
            scales,
            baseline_scales,
            args.sigma,
            args.seed,
            args.features,
            args.ours_incremental,
        )
        if not args.skip_clahe:
            bench_clahe(root, args.seed)
    finally:
        if args.workdir is None:
            shutil.rmtree(root, ignore_errors=True)


if __name__ == "__main__":
    main()
