"""Benchmark of the dense stage on a finished sparse run, beside its ground-truth ceiling.

On a run directory with a finished sfm stage and the simulated log's truth (default: a copy of
runs/sample made under runs/bench-dense; runs/sample itself is never written):
1. the dense stage as `recon run` runs it (recon.dense.run_dense with DenseConfig defaults): wall time of
   the whole stage and of its steps, seconds per depth map (median / mean from the stage report), peak
   memory of the process tree (psutil, sampled every 0.1 s: RSS of this process plus its worker
   processes summed; and getrusage's ru_maxrss of SELF and of the largest CHILD);
2. the ceiling: the same fusion and mesh (recon.mesh.fuse / build_mesh with the same configs) fed with
   ground-truth depth and normal maps (recon.truth_depth) ray-cast from the TRUE poses into a workspace
   whose sparse model holds the true poses — the baseline measured in the same run;
3. with --decompose, the two halves of the gap between them: the same stage on the TRUE poses (SGBM
   without pose error) and the ground-truth maps fused with the SfM poses (perfect depth, pose error
   left in);
4. the scores of all (recon.evaluate, ETH3D / Tanks-and-Temples style, the same truth samples and
   observed mask for all): F@2/5/10 cm, median accuracy and completeness, overall, pooled by texture
   class (textured base / mixed door band / white tower) and per height band.

Speed against a baseline (`--baseline TREE`, a source tree of the code to compare with, e.g.
`git archive HEAD | tar -x -C /tmp/base`): the dense stage of TREE and of this tree, each in its own
process (PYTHONPATH-style: TREE's `recon` is imported) on its own scratch run (symlinks to the run's
inputs, a fresh dense/ so every map is computed), on the same views — with `--views N` the N registered
views of lowest camera height (the issue's ~150-keyframe size), the others left out as unregistered —
one after the other in the same invocation. The table gives each sub-stage (photometric, geometric,
fusion, mesh), the stage total, the wall time per view, the median time per depth map (one worker's
photometric + geometric task), the peak memory and the products, with new / base ratios; then the scores
of both products.

Run: nice .venv/bin/python bench/bench_dense.py [RUN_DIR] [--json out.json] [--skip-dense]
     [--skip-ceiling] [--decompose] [--fresh] [--baseline TREE [--views N] [--every K] [--skip-eval]]
The script lowers its own priority (nice 10). Timings on the shared 2-core machines vary up to 2x between
runs: read the dense / ceiling (or new / base) ratios, measured in the same run, and say "loaded".
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import resource
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import trimesh

# A child process benchmarking another tree (--baseline) imports that tree's recon.
_TREE_ENV = "BENCH_DENSE_TREE"
sys.path.insert(0, os.environ.get(_TREE_ENV) or str(Path(__file__).resolve().parents[1]))

from aerial_common.run.frames import read_frames_json  # noqa: E402
from aerial_common.run.layout import RunLayout  # noqa: E402
from recon import evaluate as ev  # noqa: E402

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


def _cpu_s() -> float:
    """User + system CPU seconds of this process and of its finished children (the stage's pool
    workers end with the stage): on a shared machine the figure that wall time is not."""
    own, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


def prepare_run(run_dir: Path | None, fresh: bool) -> RunLayout:
    if run_dir is None:
        run_dir = ROOT / "runs" / "bench-dense"
        if fresh and run_dir.exists():
            shutil.rmtree(run_dir)
        if not run_dir.exists():
            if not SAMPLE.is_dir():
                sys.exit(f"{SAMPLE}: the sample run is missing (make sample)")
            shutil.copytree(SAMPLE, run_dir, ignore=shutil.ignore_patterns("dense", "bench_*"))
    if run_dir.resolve() == SAMPLE.resolve():
        sys.exit(f"{SAMPLE}: refusing to write into the shipped sample run; pass a copy")
    layout = RunLayout(run_dir)
    if not layout.sfm_frames.is_file():
        sys.exit(f"{layout.sfm_frames}: missing (the run has no finished sfm stage)")
    return layout


# --every K: only every K-th registered frame of each agent (in time) stays registered, as if the camera
# had triggered K times less often (set once by main, read by every frame selection below).
_EVERY = [1]


def thinned(frames: list[Any], every: int) -> list[Any]:
    """The frames with every `every`-th registered frame of each agent (by time) left registered."""
    if every <= 1:
        return frames
    rank: dict[Any, int] = {}
    for agent in {f.agent for f in frames}:
        mine = [f for f in frames if f.agent == agent and f.status == "registered"]
        reg = sorted(mine, key=lambda f: f.t_s)
        rank.update({f.frame_id: k for k, f in enumerate(reg)})
    return [
        f if f.status != "registered" or rank[f.frame_id] % every == 0 else f.replace(status="unregistered")
        for f in frames
    ]


def lowest_views(frames: list[Any], n: int | None) -> tuple[list[Any], float | None]:
    """The frames (thinned by --every) with only the `n` registered views of lowest camera height left
    registered (None: all), and that height limit (m, site z)."""
    frames = thinned(frames, _EVERY[0])
    reg = sorted((f for f in frames if f.status == "registered"), key=lambda f: float(f.world_from_cam[2, 3]))
    if n is None or n >= len(reg):
        return frames, None
    keep = {f.frame_id for f in reg[:n]}
    out = [
        f if f.status != "registered" or f.frame_id in keep else f.replace(status="unregistered")
        for f in frames
    ]
    return out, float(reg[n - 1].world_from_cam[2, 3])


def run_dense_stage(layout: RunLayout, num_views: int | None = None) -> dict[str, Any]:
    from recon.dense import DenseConfig, run_dense

    frames, _ = lowest_views(read_frames_json(layout.sfm_frames), num_views)
    cfg = DenseConfig()
    t0 = time.perf_counter()
    cpu0 = _cpu_s()
    with PeakMemory() as mem:
        report, warnings = run_dense(layout, frames, cfg)
    wall = time.perf_counter() - t0
    return {
        "wall_s": wall,
        "cpu_s": _cpu_s() - cpu0,
        "report": report,
        "warnings": warnings,
        "peak_tree_rss_mib": mem.peak_bytes / 2**20,
        **_rusage_mib(),
        "registered": sum(f.status == "registered" for f in frames),
    }


# --------------------------------------------------------------------------- new code against a baseline

_SCRATCH_OWN = {
    "dense", "logs", "review", "exports", "bench_ceiling", "bench_compare", "bench_true_poses",
    "bench_truth_sfm_poses",
}  # fmt: skip


def scratch_run(layout: RunLayout, dest: Path, own: set[str] | None = None) -> RunLayout:
    """A run directory at `dest` sharing `layout`'s inputs by symlink, with its own empty dense/ and
    logs/ (the source run is never written); entries named in `own` are left for the caller to make."""
    if dest.exists():
        shutil.rmtree(dest)
    dest.mkdir(parents=True)
    for entry in layout.root.iterdir():
        if entry.name not in _SCRATCH_OWN | (own or set()):
            (dest / entry.name).symlink_to(entry.resolve())
    (dest / "logs").mkdir()
    return RunLayout(dest)


def run_stage_in_tree(tree: Path, run: RunLayout, num_views: int | None, out_json: Path) -> dict[str, Any]:
    """The dense stage of the code in `tree`, in a child process (this script in --child mode)."""
    env = {**os.environ, _TREE_ENV: str(Path(tree).resolve())}
    env.pop("PYTHONPATH", None)
    cmd = [sys.executable, str(Path(__file__).resolve()), str(run.root), "--child-json", str(out_json)]
    if num_views is not None:
        cmd += ["--views", str(num_views)]
    cmd += ["--every", str(_EVERY[0])]
    subprocess.run(cmd, env=env, check=True)
    return json.loads(out_json.read_text(encoding="utf-8"))


def _row(label: str, base: float | None, new: float | None, fmt: str = "{:9.1f}") -> str:
    b = "–" if base is None else fmt.format(base)
    n = "–" if new is None else fmt.format(new)
    ratio = f"{new / base:9.2f}" if base and new is not None else f"{'–':>9}"
    return f"  {label:<34}{b:>10}{n:>10}{ratio}"


def print_compare(res: dict[str, Any]) -> None:
    b, n = res["base"], res["new"]
    rb, rn = b["report"], n["report"]
    tb, tn = rb.get("timings_s", {}), rn.get("timings_s", {})
    views = rn.get("views", 0)
    where = f"all {views} registered views"
    if res["z_max_m"] is not None:
        where = f"the {views} registered views of lowest camera height (z <= {res['z_max_m']:.2f} m)"
    print(f"\ndense stage, new against base ({res['baseline']}), {where}; wall s, loaded 2-core machine")
    print(f"  {'':<34}{'base':>10}{'new':>10}{'new/base':>9}")
    for key in ("workspace", "views", "photometric", "geometric", "fusion", "mesh", "total"):
        print(_row(key, tb.get(key), tn.get(key)))
    print(_row("run_dense wall", b["wall_s"], n["wall_s"]))
    print(_row("run_dense CPU s (all processes)", b.get("cpu_s"), n.get("cpu_s")))
    per_b = tb.get("total", 0.0) / max(rb.get("views", 0), 1)
    per_n = tn.get("total", 0.0) / max(views, 1)
    print(_row("total per view", per_b, per_n, "{:9.3f}"))
    sb, sn = rb.get("seconds_per_depth_map", {}), rn.get("seconds_per_depth_map", {})
    print(_row("depth map, one worker (median)", sb.get("median"), sn.get("median"), "{:9.3f}"))
    print(_row("depth map, one worker (mean)", sb.get("mean"), sn.get("mean"), "{:9.3f}"))
    pb, pn = rb.get("pair_seconds", {}), rn.get("pair_seconds", {})
    print(_row("photometric per pair (median)", pb.get("median"), pn.get("median"), "{:9.3f}"))
    print(_row("peak memory, process tree MiB", b["peak_tree_rss_mib"], n["peak_tree_rss_mib"], "{:9.0f}"))
    print(_row("depth maps written", rb["depth_maps"]["written"], rn["depth_maps"]["written"], "{:9.0f}"))
    nb, nn = rb["depth_maps"]["no_neighbours"], rn["depth_maps"]["no_neighbours"]
    print(_row("views without a neighbour", nb, nn, "{:9.0f}"))
    print(_row("pairs", rb.get("pairs"), rn.get("pairs"), "{:9.0f}"))
    print(_row("fused points", rb.get("fused_points"), rn.get("fused_points"), "{:9.0f}"))
    print(_row("mesh faces", rb.get("mesh_faces"), rn.get("mesh_faces"), "{:9.0f}"))
    if "fusion_preloaded" in rn:
        print(f"  fusion (new): {rn['fusion_memory_gb']:.2f} GB of maps and images, preloaded "
              f"{rn['fusion_preloaded']}")  # fmt: skip
    for label, r in (("base", b), ("new", n)):
        for w in r["warnings"]:
            print(f"  warning ({label}): {w}")


def run_compare(
    layout: RunLayout, baseline: Path, num_views: int | None, evaluate: bool, tasks: int
) -> dict[str, Any]:
    work = layout.root / "bench_compare"
    work.mkdir(exist_ok=True)
    _, z_max = lowest_views(read_frames_json(layout.sfm_frames), num_views)
    res: dict[str, Any] = {"baseline": str(baseline), "views_requested": num_views, "z_max_m": z_max}
    runs = {}
    for label, tree in (("base", baseline), ("new", ROOT)):
        runs[label] = scratch_run(layout, work / label)
        print(f"dense stage of {label} ({tree}) on {runs[label].root} ...", flush=True)
        res[label] = run_stage_in_tree(tree, runs[label], num_views, work / f"{label}.json")
    print_compare(res)
    if tasks > 0:
        res["tasks"] = interleaved_tasks(runs["new"], baseline, num_views, tasks)
        print_interleaved(res["tasks"])
    if evaluate:
        frames, _ = lowest_views(read_frames_json(layout.sfm_frames), num_views)
        frames = [f for f in frames if f.status == "registered"]  # the truth these views saw
        products: dict[str, tuple[str, Path | None]] = {}
        for label, run in runs.items():
            products[f"{label} fused"] = ("points", run.fused_ply)
            products[f"{label} mesh"] = ("mesh", run.mesh_ply)
        res["evaluation"] = evaluate_products(layout, products, frames)
        print_scores(res["evaluation"])
    return res


def _load_depth_module(tree: Path, alias: str) -> Any:
    """`recon/depth.py` of another source tree as module `alias` (it shares this tree's other modules)."""
    spec = importlib.util.spec_from_file_location(alias, Path(tree) / "recon" / "depth.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[alias] = mod  # dataclasses look their module up
    spec.loader.exec_module(mod)
    return mod


def interleaved_tasks(layout: RunLayout, baseline: Path, num_views: int | None, k: int) -> dict[str, Any]:
    """Per-view photometric and geometric tasks of the baseline's recon/depth.py and of this tree's,
    alternating base / new view by view in this one process (one OpenCV thread, as in a pool worker),
    so both see the same background load: `k` views spread over the benchmarked ones, plus their
    neighbours (whose photometric maps the geometric pass reads). Also how alike the maps come out."""
    import cv2

    from recon import depth as new_mod
    from recon.dense import DenseConfig, _point_depths
    from recon.dense_views import select_neighbours

    mods = {"base": _load_depth_module(baseline, "bench_base_depth"), "new": new_mod}
    cv2.setNumThreads(1)
    frames, _ = lowest_views(read_frames_json(layout.sfm_frames), num_views)
    registered = {f.image_path for f in frames if f.status == "registered"}
    views, points = new_mod.read_views(layout.dense_workspace / "sparse")
    views = [v for v in views if v.name in registered]
    cfg = DenseConfig()
    sel = select_neighbours(views, points, cfg.views, cfg.roi_margin_m)
    by_name = {v.name: v for v in views}
    names = sorted(sel.neighbours)
    picked = [names[i] for i in np.linspace(0, len(names) - 1, min(k, len(names))).round().astype(int)]
    need = sorted(set(picked) | {n.name for p in picked for n in sel.neighbours[p]} & set(names))
    images = layout.dense_workspace / "images"
    out = {lab: layout.root / "bench_compare" / "tasks" / lab for lab in mods}
    for d in out.values():
        shutil.rmtree(d, ignore_errors=True)

    def path(lab: str, name: str, kind: str) -> Path:
        return out[lab] / f"{name.replace('/', '_')}.{kind}.bin"

    def photo(lab: str, name: str) -> Any:
        m, v = mods[lab], by_name[name]
        nb = tuple(
            (o.name, images / o.name, o.K, o.world_from_cam, o.width, o.height)
            for o in (by_name[n.name] for n in sel.neighbours[name])
        )
        return m.PhotometricTask(
            name=name, image=images / name, K=v.K, world_from_cam=v.world_from_cam, width=v.width,
            height=v.height, neighbours=nb, depth_range_m=sel.depth_range_m[name],
            point_depths_m=_point_depths(v, points), out=path(lab, name, "photometric"),
            cfg=m.DepthConfig(),
        )  # fmt: skip

    def geo(lab: str, name: str) -> Any:
        m, v = mods[lab], by_name[name]
        nb = tuple(
            (path(lab, o.name, "photometric"), o.K, o.world_from_cam, o.width, o.height)
            for o in (by_name[n.name] for n in sel.neighbours[name])
        )
        return m.GeometricTask(
            name=name, K=v.K, width=v.width, height=v.height, world_from_cam=v.world_from_cam,
            photometric=path(lab, name, "photometric"), neighbours=nb,
            depth_out=path(lab, name, "geometric"), normal_out=path(lab, name, "normal"), cfg=m.DepthConfig(),
        )  # fmt: skip

    secs: dict[str, dict[str, list[float]]] = {lab: {"photometric": [], "geometric": []} for lab in mods}
    for kind, make, todo in (("photometric", photo, need), ("geometric", geo, picked)):
        for i, name in enumerate(todo):
            for lab in ("base", "new") if i % 2 == 0 else ("new", "base"):
                st = getattr(mods[lab], f"{kind}_task")(make(lab, name))
                secs[lab][kind].append(st.seconds)
    agree: dict[str, float] = {}
    for kind, todo in (("photometric", need), ("geometric", picked)):
        a = [new_mod.read_depth_map(path("base", n, kind)) for n in todo]
        b = [new_mod.read_depth_map(path("new", n, kind)) for n in todo]
        va = float(np.mean([np.mean(x > 0) for x in a]))
        vb = float(np.mean([np.mean(x > 0) for x in b]))
        both = sum(int(np.sum((x > 0) & (y > 0))) for x, y in zip(a, b))
        close = sum(
            int(np.sum(np.abs(x - y)[(x > 0) & (y > 0)] <= 1e-3 * x[(x > 0) & (y > 0)])) for x, y in zip(a, b)
        )
        either = sum(int(np.sum((x > 0) | (y > 0))) for x, y in zip(a, b))
        agree[kind] = {"valid_base": va, "valid_new": vb, "both_of_either": both / max(either, 1),
                       "within_0.1pct_of_both": close / max(both, 1)}  # fmt: skip
    for d in out.values():
        shutil.rmtree(d, ignore_errors=True)
    return {"views": picked, "photometric_views": len(need), "seconds": secs, "agreement": agree}


def print_interleaved(res: dict[str, Any]) -> None:
    s = res["seconds"]
    print(
        f"\nper-view tasks, base and new alternating in one process (1 OpenCV thread): photometric on "
        f"{res['photometric_views']} views, geometric on {len(res['views'])}; s, loaded"
    )
    print(f"  {'':<34}{'base':>10}{'new':>10}{'new/base':>9}")
    for kind in ("photometric", "geometric"):
        b, n = np.asarray(s["base"][kind]), np.asarray(s["new"][kind])
        print(_row(f"{kind} per view (median)", float(np.median(b)), float(np.median(n)), "{:9.3f}"))
        print(_row(f"{kind} per view (sum)", float(b.sum()), float(n.sum()), "{:9.2f}"))
    tb = np.median(s["base"]["photometric"]) + np.median(s["base"]["geometric"])
    tn = np.median(s["new"]["photometric"]) + np.median(s["new"]["geometric"])
    print(_row("depth map (both passes, medians)", float(tb), float(tn), "{:9.3f}"))
    for kind, a in res["agreement"].items():
        print(
            f"  {kind} maps: valid base {a['valid_base']:.4f}, new {a['valid_new']:.4f}; valid in both / in "
            f"either {a['both_of_either']:.3f}; of those in both, within 0.1 %: "
            f"{a['within_0.1pct_of_both']:.3f}"
        )


# --------------------------------------------------------------------------- the ceiling


def _fuse_and_mesh(ws: Path, out_dir: Path, t: dict[str, float]) -> dict[str, Any]:
    """The dense stage's fusion and mesh (DenseConfig defaults) on a workspace whose geometric maps are
    written; their timings go into `t`."""
    from recon.colmap import colmap_log
    from recon.dense import DenseConfig
    from recon.mesh import build_mesh, fuse

    cfg = DenseConfig()
    with colmap_log(out_dir / "colmap.log"):  # glog's per-image lines stay out of the table
        fres = fuse(ws, out_dir / "fused.ply", cfg.fusion)
    t["fusion"] = fres.seconds
    mres = None
    if fres.path is not None:
        mres = build_mesh(fres.path, out_dir / "mesh.ply", out_dir / "mesh_web.glb", cfg.mesh)
        t["mesh"] = mres.seconds
    return {
        "fused_points": fres.points,
        "fused_ply": fres.path,
        "mesh_ply": mres.mesh_path if mres else None,
        "mesh_faces": mres.faces if mres else 0,
        "mesh_warnings": mres.warnings if mres else [],
    }


def run_ceiling(layout: RunLayout, out_dir: Path) -> dict[str, Any]:
    from recon.truth_depth import build_truth_workspace, write_truth_maps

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
        products = _fuse_and_mesh(ws, out_dir, t)
    return {
        "images": images,
        "maps": maps,
        "timings_s": t,
        "seconds_per_truth_map": t["truth_maps"] / max(maps, 1),
        **products,
        "peak_tree_rss_mib": mem.peak_bytes / 2**20,
    }


# --------------------------------------------------------------------------- pose error against stereo error


def run_stereo_true_poses(layout: RunLayout, dest: Path) -> dict[str, Any]:
    """The dense stage (SGBM, DenseConfig defaults) on a scratch copy of the run whose SfM model holds the
    TRUE poses and intrinsics (`truth_posed_model`): what the matcher reaches without pose error."""
    from recon.truth_depth import truth_posed_model

    rec, kept = truth_posed_model(layout, read_frames_json(layout.sfm_frames))
    if any(np.any(f.dist) for f in kept.values()):
        # The model's cameras are made pinhole; the stage would then match the distorted images as such.
        raise SystemExit(f"{layout.root}: --decompose needs undistorted frames (the log has lens distortion)")
    scratch = scratch_run(layout, dest, own={"sfm"})
    scratch.sfm_dir.mkdir()
    for entry in layout.sfm_dir.iterdir():
        if entry.name != layout.model_dir.name:
            (scratch.sfm_dir / entry.name).symlink_to(entry.resolve())
    scratch.model_dir.mkdir()
    rec.write(scratch.model_dir)
    return {"layout": scratch, **run_dense_stage(scratch)}


def run_truth_maps_sfm_poses(layout: RunLayout, out_dir: Path) -> dict[str, Any]:
    """Ground-truth maps (ray-cast from the true poses) fused and meshed in the dense stage's own
    workspace model, i.e. with the SfM poses: what perfect depth reaches with the pose error left in.
    Needs the run's dense workspace (the dense stage run first)."""
    from recon.truth_depth import write_truth_maps

    src = layout.dense_workspace
    if not (src / "sparse" / "images.bin").is_file():
        raise SystemExit(f"{src}: no dense workspace (run the dense stage first, without --skip-dense)")
    ws = out_dir / "workspace"
    shutil.rmtree(ws, ignore_errors=True)
    shutil.copytree(src / "sparse", ws / "sparse")
    shutil.copytree(src / "images", ws / "images", copy_function=os.link)
    (ws / "stereo" / "depth_maps").mkdir(parents=True)
    (ws / "stereo" / "normal_maps").mkdir(parents=True)
    t: dict[str, float] = {}
    t0 = time.perf_counter()
    maps = write_truth_maps(layout, ws, read_frames_json(layout.sfm_frames))
    t["truth_maps"] = time.perf_counter() - t0
    return {"maps": maps, "timings_s": t, **_fuse_and_mesh(ws, out_dir, t)}


def evaluate_products(
    layout: RunLayout, products: dict[str, tuple[str, Path | None]], frames: list[Any] | None = None
) -> dict[str, Any]:
    """Scores of each product {label: ("points" | "mesh", path)} with one set of truth samples and one
    observed mask (the truth seen from `frames`, default: every frame of the run)."""
    cfg = ev.EvalConfig()
    t0 = time.perf_counter()
    truth, parts = ev.load_truth_mesh(layout.structure_ply)
    samples = ev.truth_samples(truth, parts, cfg)
    views = ev.truth_views(layout, frames if frames is not None else read_frames_json(layout.sfm_frames))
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
    sg, ts = result.get("stereo_true_poses"), result.get("truth_maps_sfm_poses")
    if sg:
        print(f"  true poses   dense stage {sg['wall_s']:.1f} s ({sg['report'].get('views', 0)} views)")
    if ts:
        print(
            f"  truth / SfM  truth maps {ts['timings_s']['truth_maps']:.1f} s ({ts['maps']} maps), fusion "
            f"{ts['timings_s']['fusion']:.1f} s, mesh {_f(ts['timings_s'].get('mesh'), digits=1)} s"
        )
    print_scores(result.get("evaluation", {}))


def print_scores(ev_all: dict[str, Any]) -> None:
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
    ap.add_argument(
        "--decompose",
        action="store_true",
        help="also the stage on the true poses and the truth maps on the SfM poses (pose vs stereo error)",
    )
    ap.add_argument("--fresh", action="store_true", help="recopy the sample run (default run dir only)")
    ap.add_argument("--baseline", type=Path, help="source tree to compare the dense stage against")
    ap.add_argument("--views", type=int, help="only the N registered views of lowest camera height")
    ap.add_argument(
        "--every", type=int, default=1, help="every K-th registered frame of each agent only (sparser flight)"
    )
    ap.add_argument("--skip-eval", action="store_true", help="with --baseline: timings only, no scores")
    ap.add_argument("--tasks", type=int, default=20, help="with --baseline: views for the interleaved A/B")
    ap.add_argument("--child-json", type=Path, help=argparse.SUPPRESS)  # one stage run, for --baseline
    args = ap.parse_args(argv)
    _EVERY[0] = max(args.every, 1)
    if args.child_json:
        layout = RunLayout(args.run_dir)
        stage = run_dense_stage(layout, args.views)
        # The stage report `recon eval` looks for (its existence marks the dense stage as run).
        layout.write_stage_report("dense", {"stage": "dense", "status": "done", **stage["report"]})
        args.child_json.write_text(json.dumps(stage, default=str), encoding="utf-8")
        return 0
    try:
        os.nice(10)
    except OSError:
        pass
    layout = prepare_run(args.run_dir, args.fresh)
    if args.baseline:
        result = run_compare(layout, args.baseline, args.views, not args.skip_eval, args.tasks)
        if args.json:
            layout.write_json(args.json, result)
            print(f"\nJSON: {args.json}")
        return 0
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
    if args.decompose:
        sgbm = run_stereo_true_poses(layout, layout.root / "bench_true_poses")
        truth_sfm = run_truth_maps_sfm_poses(layout, layout.root / "bench_truth_sfm_poses")
        sgbm_layout = sgbm.pop("layout")
        result["stereo_true_poses"] = sgbm
        result["truth_maps_sfm_poses"] = truth_sfm
        products["true-pose fused"] = ("points", sgbm_layout.fused_ply)
        products["true-pose mesh"] = ("mesh", sgbm_layout.mesh_ply)
        products["truth/SfM fused"] = ("points", truth_sfm["fused_ply"])
        products["truth/SfM mesh"] = ("mesh", truth_sfm["mesh_ply"])
    result["evaluation"] = evaluate_products(layout, products)
    print_tables(result)
    if args.json:
        layout.write_json(args.json, result)
        print(f"\nJSON: {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
