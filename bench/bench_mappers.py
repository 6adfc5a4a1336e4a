"""Benchmark: COLMAP's incremental mapper against pycolmap's global mapper (GLOMAP's method) on the same
matched database, without pose priors — what `[sfm] mapper = "incremental"` / `"global"` run for photos
without usable GPS.

The database of a finished run (its `sfm/database.db`: keypoints, matches, two-view geometries) is copied
once per mapper, so both map the very same matches; the incremental mapper is the baseline, measured in the
same run. The table gives the time (wall and CPU of this process), models, registered images of the
largest, its points and mean reprojection error.

Run: .venv/bin/python bench/bench_mappers.py RUN_DIR [--image-dir DIR] [--seed 0] [--workdir DIR]
The machine may be shared: compare the two rows of one run.
"""

from __future__ import annotations

import argparse
import shutil
import time
from pathlib import Path

from recon import colmap


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run", type=Path)
    ap.add_argument("--image-dir", type=Path, default=None, help="default: the run's images/")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--workdir", type=Path, default=Path("runs/bench_mappers"))
    args = ap.parse_args()
    images = args.image_dir or args.run / "images"
    args.workdir.mkdir(parents=True, exist_ok=True)
    opts = colmap.MapperOptions(use_prior_position=False, num_threads=args.threads, seed=args.seed)
    print("| mapper | wall s | CPU s | models | registered | points | mean reprojection px |")
    print("|---|---|---|---|---|---|---|")
    for name, fn in (("incremental (baseline)", colmap.incremental_map), ("global", colmap.global_map)):
        db = args.workdir / f"{name.split()[0]}.db"
        shutil.copyfile(args.run / "sfm" / "database.db", db)
        t0, c0 = time.perf_counter(), time.process_time()
        models = fn(db, images, args.workdir / f"{name.split()[0]}_out", opts)
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        if not models:
            print(f"| {name} | {wall:.1f} | {cpu:.1f} | 0 | 0 | 0 | – |")
            continue
        m = models[0]
        print(
            f"| {name} | {wall:.1f} | {cpu:.1f} | {len(models)} | {m.num_registered} | {m.num_points} | "
            f"{m.mean_reprojection_error_px:.3f} |",
            flush=True,
        )


if __name__ == "__main__":
    main()
