"""Benchmark of the dense stage (issue 5) on a finished sparse run, beside its ground-truth ceiling.

On a run directory with a finished sfm stage and the simulated log's truth (default: a copy of
runs/sample made under runs/bench-dense; runs/sample itself is never written):
1. the dense stage as `recon run` runs it (recon.dense.run_dense with DenseConfig defaults): wall time of
   the whole stage and of its steps, seconds per depth map (median / mean from the stage report), peak
   memory of the process tree (psutil, sampled every 0.1 s: RSS of this process plus its worker
   processes summed; and getrusage's ru_maxrss of SELF and of the largest CHILD);
2. the ceiling: the same fusion and mesh (recon.mesh.fuse / build_mesh with the same configs) fed with
   ground-truth depth and normal maps (recon.truth_depth) ray-cast from the TRUE poses into a workspace
   whose sparse model holds the true poses — the baseline measured in the same run;
3. the scores of both (recon.evaluate, ETH3D / Tanks-and-Temples style, the same truth samples and
   observed mask for all): F@2/5/10 cm, median accuracy and completeness, overall, pooled by texture
   class (textured base / mixed door band / white tower) and per height band.

Run: nice .venv/bin/python bench/bench_dense.py [RUN_DIR] [--json out.json] [--skip-dense]
     [--skip-ceiling] [--fresh]
The script lowers its own priority (nice 10). Timings on the shared 2-core machines vary up to 2x between
runs: read the dense / ceiling ratios, measured in the same run, and say "loaded".
"""

from __future__ import annotations

import argparse
import os
import resource
import shutil
import sys
import threading
import time
from pathlib import Path
from typing import Any

import trimesh

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from recon import evaluate as ev  # noqa: E402
from recon.frames import read_frames_json  # noqa: E402
from recon.layout import RunLayout  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / "runs" / "sample"


class PeakMemory:
    """Peak summed RSS of this process and its descendants, sampled in a thread (psutil)."""

    def __init__(self, period_s: float = 0.1) -> None:
        self.period_s = period_s
        self.peak_bytes = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _sample(self) -> int:
        try:
            import psutil  # installed in the venv, but not a declared dependency
        except ImportError:
            return 0  # the getrusage figures printed beside it remain

        me = psutil.Process()
        total = 0
        for p in [me, *me.children(recursive=True)]:
            try:
                total += p.memory_info().rss
            except (psutil.NoSuchProcess, psutil.AccessDenied):
                pass
        return total

    def _run(self) -> None:
        while not self._stop.is_set():
            self.peak_bytes = max(self.peak_bytes, self._sample())
            self._stop.wait(self.period_s)

    def __enter__(self) -> PeakMemory:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join()
        self.peak_bytes = max(self.peak_bytes, self._sample())


def _rusage_mib() -> dict[str, float]:
    return {
        "self_maxrss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
        "largest_child_maxrss_mib": resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024.0,
    }


def prepare_run(run_dir: Path | None, fresh: bool) -> RunLayout:
    if run_dir is None:
        run_dir = ROOT / "runs" / "bench-dense"
        if fresh and run_dir.exists():
            shutil.rmtree(run_dir)
        if not run_dir.exists():
            if not SAMPLE.is_dir():
                sys.exit(f"{SAMPLE}: the sample run is missing (make sample-run)")
            shutil.copytree(SAMPLE, run_dir, ignore=shutil.ignore_patterns("dense", "bench_ceiling"))
    if run_dir.resolve() == SAMPLE.resolve():
        sys.exit(f"{SAMPLE}: refusing to write into the shipped sample run; pass a copy")
    layout = RunLayout(run_dir)
    if not layout.sfm_frames.is_file():
        sys.exit(f"{layout.sfm_frames}: missing (the run has no finished sfm stage)")
    return layout


def run_dense_stage(layout: RunLayout) -> dict[str, Any]:
    from recon.dense import DenseConfig, run_dense

    frames = read_frames_json(layout.sfm_frames)
    cfg = DenseConfig()
    t0 = time.perf_counter()
    with PeakMemory() as mem:
        report, warnings = run_dense(layout, frames, cfg)
    wall = time.perf_counter() - t0
    return {
        "wall_s": wall,
        "report": report,
        "warnings": warnings,
        "peak_tree_rss_mib": mem.peak_bytes / 2**20,
        **_rusage_mib(),
        "registered": sum(f.status == "registered" for f in frames),
    }


def run_ceiling(layout: RunLayout, out_dir: Path) -> dict[str, Any]:
    from recon.colmap import colmap_log
    from recon.dense import DenseConfig
    from recon.mesh import build_mesh, fuse
    from recon.truth_depth import build_truth_workspace, write_truth_maps

    cfg = DenseConfig()
    frames = read_frames_json(layout.sfm_frames)
    ws = out_dir / "workspace"
    t: dict[str, float] = {}
    t0 = time.perf_counter()
    with PeakMemory() as mem:
        images = build_truth_workspace(layout, ws, frames)
        t["workspace"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        maps = write_truth_maps(layout, ws, frames)
        t["truth_maps"] = time.perf_counter() - t0
        with colmap_log(out_dir / "colmap.log"):  # glog's per-image lines stay out of the table
            fres = fuse(ws, out_dir / "fused.ply", cfg.fusion)
        t["fusion"] = fres.seconds
        mres = None
        if fres.path is not None:
            mres = build_mesh(fres.path, out_dir / "mesh.ply", out_dir / "mesh_web.glb", cfg.mesh)
            t["mesh"] = mres.seconds
    return {
        "images": images,
        "maps": maps,
        "timings_s": t,
        "seconds_per_truth_map": t["truth_maps"] / max(maps, 1),
        "fused_points": fres.points,
        "fused_ply": fres.path,
        "mesh_ply": mres.mesh_path if mres else None,
        "mesh_faces": mres.faces if mres else 0,
        "mesh_warnings": mres.warnings if mres else [],
        "peak_tree_rss_mib": mem.peak_bytes / 2**20,
    }


def evaluate_products(layout: RunLayout, products: dict[str, tuple[str, Path | None]]) -> dict[str, Any]:
    """Scores of each product {label: ("points" | "mesh", path)} with one set of truth samples and one
    observed mask."""
    cfg = ev.EvalConfig()
    t0 = time.perf_counter()
    truth, parts = ev.load_truth_mesh(layout.structure_ply)
    samples = ev.truth_samples(truth, parts, cfg)
    views = ev.truth_views(layout, read_frames_json(layout.sfm_frames))
    observed = ev.observed_counts(samples, truth, views, cfg) >= cfg.min_views
    out: dict[str, Any] = {"observed_seconds": time.perf_counter() - t0, "products": {}}
    for label, (kind, path) in products.items():
        if path is None or not Path(path).is_file():
            out["products"][label] = None
            continue
        if kind == "points":
            pts = ev.read_points(Path(path))
            out["products"][label] = ev.evaluate_points(
                pts, truth, cfg, observed, parts=parts, samples=samples
            )
        else:
            mesh = trimesh.load(path, process=False, force="mesh")
            out["products"][label] = ev.evaluate_mesh(
                mesh, truth, cfg, observed, parts=parts, samples=samples
            )
    return out


def _g(d: dict[str, Any] | None, *keys: str) -> Any:
    for k in keys:
        if d is None:
            return None
        d = d.get(k) if isinstance(d, dict) else None
    return d


def _f(v: Any, scale: float = 1.0, digits: int = 3) -> str:
    return "–" if v is None else f"{v * scale:.{digits}f}"


def print_tables(result: dict[str, Any]) -> None:
    d, c = result.get("dense"), result.get("ceiling")
    print("\ntimings (wall, s; loaded 2-core machine)")
    if d:
        r = d["report"]
        tim = r.get("timings_s", {})
        spm = r.get("seconds_per_depth_map", {})
        print(
            f"  dense stage  {d['wall_s']:8.1f} s for {r.get('views', 0)} views "
            f"({d['registered']} registered), maps written {r['depth_maps'].get('written')}, "
            f"per depth map median {_f(spm.get('median'), digits=2)} s, "
            f"mean {_f(spm.get('mean'), digits=2)} s"
        )
        print("    steps: " + ", ".join(f"{k} {v:.1f}" for k, v in tim.items()))
        print(
            f"    peak memory: process tree {d['peak_tree_rss_mib']:.0f} MiB (sampled), ru_maxrss self "
            f"{d['self_maxrss_mib']:.0f} MiB, largest child {d['largest_child_maxrss_mib']:.0f} MiB"
        )
        for w in d["warnings"]:
            print(f"    warning: {w}")
    if c:
        print(
            f"  ceiling      truth maps {c['timings_s']['truth_maps']:.1f} s "
            f"({c['seconds_per_truth_map']:.2f} s per map, {c['maps']} maps), fusion "
            f"{c['timings_s']['fusion']:.1f} s, mesh {_f(c['timings_s'].get('mesh'), digits=1)} s, "
            f"peak tree {c['peak_tree_rss_mib']:.0f} MiB"
        )
        if d and d["report"].get("timings_s", {}).get("fusion"):
            print(
                f"    fusion time dense / ceiling: "
                f"{d['report']['timings_s']['fusion'] / c['timings_s']['fusion']:.2f}"
            )
    ev_all = result.get("evaluation", {})
    ev_res = ev_all.get("products", {})
    secs = ", ".join(f"{k} {v['seconds']:.1f}" for k, v in ev_res.items() if v)
    print(f"  evaluation   observed mask {ev_all.get('observed_seconds', 0.0):.1f} s; scoring {secs}")
    print("\nscores against the true surface (F over the observed truth; accuracy / completeness in cm)")
    head = (
        f"{'product':<16}{'points':>10}{'acc med':>9}{'cmp med':>9}{'F@2cm':>8}{'F@5cm':>8}{'F@10cm':>8}"
        f"{'F@5 tex':>9}{'F@5 mix':>9}{'F@5 wht':>9}{'acc tex':>9}"
    )
    print(head)
    for label, r in ev_res.items():
        if r is None:
            print(f"{label:<16}{'(none)':>10}")
            continue
        o = r["overall"]
        tx = r.get("textures", {})
        print(
            f"{label:<16}{r['counts']['evaluated_points']:>10}{_f(o['accuracy_median_m'], 100, 2):>9}"
            f"{_f(o['completeness_median_m'], 100, 2):>9}{_f(o['f_score']['2cm']):>8}"
            f"{_f(o['f_score']['5cm']):>8}{_f(o['f_score']['10cm']):>8}"
            f"{_f(_g(tx, 'textured', 'f_score', '5cm')):>9}{_f(_g(tx, 'mixed', 'f_score', '5cm')):>9}"
            f"{_f(_g(tx, 'white', 'f_score', '5cm')):>9}"
            f"{_f(_g(tx, 'textured', 'accuracy_median_m'), 100, 2):>9}"
        )
    for label, r in ev_res.items():
        if r is not None:
            print(f"\n== {label}")
            print(ev.format_eval(r))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run_dir", nargs="?", type=Path, help="a run with a finished sfm stage (default: a copy)")
    ap.add_argument("--json", type=Path, help="write the results as JSON")
    ap.add_argument("--skip-dense", action="store_true", help="score the run's existing dense outputs")
    ap.add_argument("--skip-ceiling", action="store_true")
    ap.add_argument("--fresh", action="store_true", help="recopy the sample run (default run dir only)")
    args = ap.parse_args(argv)
    try:
        os.nice(10)
    except OSError:
        pass
    layout = prepare_run(args.run_dir, args.fresh)
    if not (layout.truth_json.is_file() and layout.structure_ply.is_file()):
        sys.exit(f"{layout.root}: the log carried no ground truth (ingest/truth.json, structure.ply)")
    print(f"run: {layout.root}")
    result: dict[str, Any] = {"run": str(layout.root)}
    if not args.skip_dense:
        result["dense"] = run_dense_stage(layout)
    ceiling_dir = layout.root / "bench_ceiling"
    if not args.skip_ceiling:
        result["ceiling"] = run_ceiling(layout, ceiling_dir)
    products: dict[str, tuple[str, Path | None]] = {
        "dense fused": ("points", layout.fused_ply),
        "dense mesh": ("mesh", layout.mesh_ply),
    }
    if not args.skip_ceiling:
        products["ceiling fused"] = ("points", result["ceiling"]["fused_ply"])
        products["ceiling mesh"] = ("mesh", result["ceiling"]["mesh_ply"])
    result["evaluation"] = evaluate_products(layout, products)
    print_tables(result)
    if args.json:
        layout.write_json(args.json, result)
        print(f"\nJSON: {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
