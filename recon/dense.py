"""The dense stage: sparse model + registered frames → depth and normal maps → fused point cloud →
surface mesh and its browser copy, all in the site frame (z up, metres).

    report, warnings = run_dense(layout, frames, DenseConfig(), advance)

Steps (each timed in the report):
1. workspace: a COLMAP dense workspace under `layout.dense_workspace` from `layout.model_dir` and the
   original images at the dense working size (`max_image_size_px`) — `undistort_images` when a camera
   has distortion or is larger, else the model and hard links (or copies) of the images, which is
   lossless and instant;
2. views: neighbours and depth ranges per registered view from the sparse model (recon/dense_views.py);
3. depth maps: CPU — SGBM pairs, then the geometric consistency pass (recon/depth.py) in a process pool
   of `num_workers`, each task loading its few images / maps and returning small stats, so memory stays
   bounded by the workers, not the number of views; CUDA (pycolmap.has_cuda) — COLMAP PatchMatch with
   geometric consistency on the same workspace;
4. fusion (recon.mesh.fuse → layout.fused_ply) and meshing (recon.mesh.build_mesh → layout.mesh_ply,
   layout.web_mesh).

Resuming: the workspace records a key (sparse model files, registered views, view and depth settings,
backend); on a mismatch it is rebuilt from scratch, otherwise maps already written (atomically) are
kept, so a killed stage resumes map by map (the temporaries a kill left behind are removed first);
`fresh` (`--from dense`) rebuilds the workspace whatever its key. The fused cloud and meshes are removed
first on every run: nothing from an earlier run survives next to a new report.

Bad input never raises: no model, fewer than 2 views, views without neighbours, an empty fusion (the
mesher is then not called), an empty mesh — each is a warning in the returned list and the report says
what was produced. Only `backend = "cuda"` without a CUDA build is a UserError (a setting to change).

Progress: `advance(1)` per view and pass (2 x registered views in all; see `planned_steps`).

The pool starts its workers with "spawn" (the parent holds pycolmap / open3d / OpenCV threads that a fork
would copy mid-state), so a script calling `run_dense` with num_workers > 1 needs the usual
`if __name__ == "__main__":` guard; console entry points and pytest need nothing.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import multiprocessing
import os
import shutil
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import cv2  # before pycolmap (recon/depth.py)
import numpy as np
import pycolmap

from aerial_common.config import spec, to_dict
from aerial_common.errors import InputFileError, UserError
from aerial_common.run.atomic import atomic_write_text, replace_dir
from aerial_common.run.frames import FrameRecord, image_name
from aerial_common.run.layout import RunLayout
from recon import depth as depth_mod
from recon.colmap import colmap_log
from recon.dense_views import Selection, View, ViewSelectionConfig, select_neighbours
from recon.depth import DepthConfig, GeometricTask, PhotometricTask, TaskStats
from recon.mesh import FusionConfig, MeshConfig, build_mesh, fuse
from recon.worksize import needs_resize

WORKSPACE_VERSION = 2  # bump when the maps' meaning or their filters change (2: hole rims kept)


@dataclass(frozen=True)
class DenseConfig:
    enabled: bool = spec(True, doc="run the dense stage (depth maps, fusion, mesh)")
    backend: Literal["auto", "cpu", "cuda"] = spec(
        "auto", doc="auto: COLMAP PatchMatch when pycolmap has CUDA, else CPU SGBM; cuda without it: error"
    )
    num_workers: int = spec(2, lo=1, hi=256, doc="processes for the CPU depth maps (1: in this process)")
    keep_photometric: bool = spec(False, doc="keep the per-view SGBM maps (*.photometric.bin) afterwards")
    views: ViewSelectionConfig = spec(default_factory=ViewSelectionConfig, doc="neighbour views, depth range")
    depth: DepthConfig = spec(default_factory=DepthConfig, doc="SGBM, pair combination, consistency filter")
    max_image_size_px: int = spec(
        1600,
        lo=0,
        hi=100000,
        doc="the dense working size: the workspace's images are resampled to this long side when larger "
        "(cameras scaled with them); depth maps, fusion and mesh colours work there. 0: full size",
    )
    cuda_max_image_size: int = spec(-1, lo=-1, hi=100000, doc="PatchMatch image size cap, px (-1: full)")
    cuda_window_radius: int = spec(5, lo=1, hi=32, doc="PatchMatch window radius, px (COLMAP default 5)")
    roi_margin_m: float = spec(
        10.0,
        lo=0.0,
        hi=10000.0,
        doc="fuse only inside the registered cameras' box grown by this (0: everything); "
        "without it far terrain sets Poisson's octree and the structure comes out at 0.7 m cells",
    )
    fusion: FusionConfig = spec(default_factory=FusionConfig, doc="COLMAP stereo_fusion")
    mesh: MeshConfig = spec(default_factory=MeshConfig, doc="Poisson mesh, cleaning, web copy")


def planned_steps(frames: Sequence[FrameRecord]) -> int:
    """How many `advance(1)` calls `run_dense` makes (for a progress bar)."""
    return 2 * sum(f.status == "registered" for f in frames)


def resolve_backend(backend: str) -> str:
    """ "cpu" or "cuda"; UserError when CUDA is asked for and pycolmap has none."""
    has_cuda = bool(getattr(pycolmap, "has_cuda", False))
    if backend == "cuda" and not has_cuda:
        raise UserError(
            "dense.backend = 'cuda': this pycolmap has no CUDA (install pycolmap-cuda12); use 'auto' or 'cpu'"
        )
    return "cuda" if backend == "cuda" or (backend == "auto" and has_cuda) else "cpu"


# --------------------------------------------------------------------------- the workspace


def _model_digest(model_dir: Path) -> str:
    h = hashlib.sha256()
    for p in sorted(Path(model_dir).glob("*.bin")):
        h.update(p.name.encode())
        h.update(p.read_bytes())
    return h.hexdigest()


def _workspace_key(layout: RunLayout, cfg: DenseConfig, backend: str, names: Iterable[str]) -> str:
    doc = {
        "version": WORKSPACE_VERSION,
        "model": _model_digest(layout.model_dir),
        "views": sorted(names),
        "backend": backend,
        "selection": to_dict(cfg.views),
        "depth": to_dict(cfg.depth),
        "cuda": (cfg.cuda_max_image_size, cfg.cuda_window_radius),
        "max_image_size_px": cfg.max_image_size_px,
    }
    return hashlib.sha256(json.dumps(doc, sort_keys=True, default=str).encode()).hexdigest()[:32]


def _key_path(workspace: Path) -> Path:
    return workspace / "dense_key.json"


def _link_or_copy(src: Path, dst: Path) -> None:
    if not src.is_file():
        raise InputFileError(f"{src}: image of the sparse model missing; rerun with --from ingest")
    dst.parent.mkdir(parents=True, exist_ok=True)
    try:
        os.link(src, dst)
    except OSError:
        shutil.copy2(src, dst)


def prepare_workspace(
    model_dir: Path,
    image_dir: Path,
    workspace: Path,
    key: str,
    max_image_size_px: int = 0,
    log: Path | None = None,
) -> bool:
    """A dense workspace for the model (see DENSE_INTERFACES.md); an existing one with the same key is
    kept (returns True: resumed). Built beside its final place and renamed.

    Pinhole cameras at no more than `max_image_size_px` (0: any size): the model and hard links of the
    images. Otherwise COLMAP's undistorter writes undistorted images and cameras at that size, one image at
    a time (one full-size decode in memory), each warped at full resolution and then resized (no aliasing);
    its log goes to `log`."""
    workspace = Path(workspace)
    try:
        if json.loads(_key_path(workspace).read_text(encoding="utf-8")).get("key") == key:
            return True
    except (FileNotFoundError, ValueError, UnicodeDecodeError, AttributeError):
        pass
    tmp = workspace.with_name(f".{workspace.name}.tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    rec = pycolmap.Reconstruction(Path(model_dir))
    pinhole = all(c.model.name in ("PINHOLE", "SIMPLE_PINHOLE") for c in rec.cameras.values())
    small = all(not needs_resize(c.width, c.height, max_image_size_px) for c in rec.cameras.values())
    names = sorted(im.name for im in rec.images.values() if im.has_pose)
    if pinhole and small:
        (tmp / "sparse").mkdir(parents=True)
        (tmp / "stereo").mkdir()
        rec.write(tmp / "sparse")
        for name in names:
            _link_or_copy(Path(image_dir) / name, tmp / "images" / name)
    else:
        tmp.mkdir(parents=True)
        opts = pycolmap.UndistortCameraOptions()
        opts.max_image_size = max_image_size_px if max_image_size_px > 0 else -1
        opts.warp_options.direct_warp_min_scale = 1.0
        with colmap_log(log):
            pycolmap.undistort_images(
                tmp, Path(model_dir), Path(image_dir), image_names=names, undistort_options=opts,
                num_threads=1,
            )  # fmt: skip
    for sub in ("depth_maps", "normal_maps"):
        (tmp / "stereo" / sub).mkdir(parents=True, exist_ok=True)
    atomic_write_text(_key_path(tmp), json.dumps({"key": key}) + "\n")
    workspace.parent.mkdir(parents=True, exist_ok=True)
    replace_dir(tmp, workspace)
    return False


def remove_stale_temporaries(workspace: Path) -> int:
    """Delete the maps' temporary files (`.<map>.<pid>.tmp`, see recon.depth) a killed stage left in the
    workspace; returns how many. Only this stage writes there, and it calls this before its workers start."""
    n = 0
    for sub in ("depth_maps", "normal_maps"):
        for p in (Path(workspace) / "stereo" / sub).rglob(".*.tmp"):  # image names may hold folders
            p.unlink(missing_ok=True)
            n += 1
    return n


def _write_cfg(path: Path, lines: Iterable[str]) -> None:
    atomic_write_text(path, "".join(f"{line}\n" for line in lines))


# --------------------------------------------------------------------------- running tasks


@contextlib.contextmanager
def _executor(num_workers: int, num_tasks: int) -> Iterator[ProcessPoolExecutor | None]:
    """One process pool for both passes (None: run in this process). Spawn, not fork: the parent holds
    pycolmap / open3d threads that a fork would copy mid-state."""
    if num_workers <= 1 or num_tasks <= 1:
        saved = cv2.getNumThreads()
        cv2.setNumThreads(1)
        try:
            yield None
        finally:
            cv2.setNumThreads(saved)
        return
    ctx = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(
        max_workers=min(num_workers, num_tasks), mp_context=ctx, initializer=depth_mod.init_worker
    ) as pool:
        yield pool


def _run_tasks(
    fn: Callable[[Any], TaskStats],
    tasks: Sequence[Any],
    pool: ProcessPoolExecutor | None,
    advance: Callable[[int], None],
) -> list[TaskStats]:
    out = []
    for st in pool.map(fn, tasks, chunksize=1) if pool is not None else map(fn, tasks):
        out.append(st)
        advance(1)
    return out


def _point_depths(view: View, points: np.ndarray, keep: int = 256) -> np.ndarray:
    """Depths of the view's sparse points in front of it, thinned to `keep` evenly spaced quantiles."""
    z = np.sort(view.depths_m(points[view.point_ids])) if view.point_ids.size else np.zeros(0)
    z = z[z > 0]
    if z.size > keep:
        z = z[np.linspace(0, z.size - 1, keep).round().astype(int)]
    return z


def _cpu_maps(
    workspace: Path,
    views: dict[str, View],
    points: np.ndarray,
    sel: Selection,
    cfg: DenseConfig,
    advance: Callable[[int], None],
    timings: dict[str, float],
) -> tuple[list[TaskStats], list[TaskStats]]:
    images = workspace / "images"
    photo = [
        PhotometricTask(
            name=name,
            image=images / name,
            K=views[name].K,
            world_from_cam=views[name].world_from_cam,
            width=views[name].width,
            height=views[name].height,
            neighbours=tuple(
                (
                    n.name,
                    images / n.name,
                    views[n.name].K,
                    views[n.name].world_from_cam,
                    views[n.name].width,
                    views[n.name].height,
                )
                for n in nbrs
            ),
            depth_range_m=sel.depth_range_m[name],
            point_depths_m=_point_depths(views[name], points),
            out=depth_mod.depth_map_path(workspace, name, "photometric"),
            cfg=cfg.depth,
            done=depth_mod.depth_map_path(workspace, name, "geometric"),
        )
        for name, nbrs in sel.neighbours.items()
    ]
    geo = [
        GeometricTask(
            name=name,
            K=views[name].K,
            width=views[name].width,
            height=views[name].height,
            world_from_cam=views[name].world_from_cam,
            photometric=depth_mod.depth_map_path(workspace, name, "photometric"),
            neighbours=tuple(
                (
                    depth_mod.depth_map_path(workspace, n.name, "photometric"),
                    views[n.name].K,
                    views[n.name].world_from_cam,
                    views[n.name].width,
                    views[n.name].height,
                )
                for n in nbrs
            ),
            depth_out=depth_mod.depth_map_path(workspace, name, "geometric"),
            normal_out=depth_mod.normal_map_path(workspace, name, "geometric"),
            cfg=cfg.depth,
        )
        for name, nbrs in sel.neighbours.items()
    ]
    with _executor(cfg.num_workers, len(photo)) as pool:
        t0 = time.perf_counter()
        photo_stats = _run_tasks(depth_mod.photometric_task, photo, pool, advance)
        timings["photometric"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        geo_stats = _run_tasks(depth_mod.geometric_task, geo, pool, advance)
        timings["geometric"] = time.perf_counter() - t0
    if not cfg.keep_photometric:
        for t in photo:
            t.out.unlink(missing_ok=True)
    return photo_stats, geo_stats


def _cuda_maps(workspace: Path, sel: Selection, cfg: DenseConfig, log: Path | None) -> None:
    """COLMAP PatchMatch (geometric consistency on) over the workspace; its own view selection."""
    names = sorted(sel.neighbours)
    _write_cfg(workspace / "stereo" / "patch-match.cfg", (x for n in names for x in (n, "__auto__, 20")))
    opts = pycolmap.PatchMatchOptions()
    opts.geom_consistency = True
    opts.max_image_size = cfg.cuda_max_image_size
    opts.window_radius = cfg.cuda_window_radius
    with colmap_log(log):
        pycolmap.patch_match_stereo(workspace, workspace_format="COLMAP", options=opts)


# --------------------------------------------------------------------------- the stage


def _stats(values: Sequence[float]) -> dict[str, float | None]:
    v = np.asarray([x for x in values if np.isfinite(x)], dtype=float)
    if v.size == 0:
        return {"mean": None, "median": None}
    return {"mean": float(v.mean()), "median": float(np.median(v))}


def run_dense(
    layout: RunLayout,
    frames: list[FrameRecord],
    cfg: DenseConfig,
    advance: Callable[[int], None] | None = None,
    fresh: bool = False,
) -> tuple[dict[str, Any], list[str]]:
    """The dense stage body (see the module docstring): returns (report, warnings). `fresh`: rebuild the
    workspace and recompute every map even where the key matches (`recon run --from dense`)."""
    step = advance or (lambda n: None)
    warnings: list[str] = []
    backend = resolve_backend(cfg.backend)  # a UserError before anything is touched
    for p in (layout.fused_ply, layout.mesh_ply, layout.web_mesh):
        p.unlink(missing_ok=True)
    registered = {image_name(f) for f in frames if f.status == "registered"}
    report: dict[str, Any] = {
        "enabled": cfg.enabled,
        "backend": backend,
        "views": 0,
        "views_with_depth": 0,
        "depth_maps": {"written": 0, "resumed": 0, "no_neighbours": 0, "no_depth_range": 0},
        "fused_points": 0,
        "mesh_faces": 0,
        "web_faces": 0,
        "fused_ply": None,
        "mesh_ply": None,
        "web_mesh": None,
    }
    timings: dict[str, float] = {}
    report["timings_s"] = timings
    t_all = time.perf_counter()
    if not cfg.enabled:
        shutil.rmtree(layout.dense_workspace, ignore_errors=True)
        return report, warnings
    model_ok = (layout.model_dir / "images.bin").is_file()
    n_model = 0
    if model_ok:
        n_model = sum(im.has_pose for im in pycolmap.Reconstruction(layout.model_dir).images.values())
    if not model_ok or n_model < 2:
        shutil.rmtree(layout.dense_workspace, ignore_errors=True)
        what = "no sparse model" if not model_ok else f"{n_model} registered view(s) in the sparse model"
        warnings.append(f"{layout.model_dir}: {what}: at least 2 are needed; no dense reconstruction")
        step(2 * len(registered))
        return report, warnings

    t0 = time.perf_counter()
    key = _workspace_key(layout, cfg, backend, registered)
    if fresh:
        _key_path(layout.dense_workspace).unlink(missing_ok=True)  # no key: prepare_workspace rebuilds
    resumed = prepare_workspace(
        layout.model_dir, layout.images_dir, layout.dense_workspace, key, cfg.max_image_size_px,
        layout.colmap_log,
    )  # fmt: skip
    ws = layout.dense_workspace
    report["stale_temporaries_removed"] = remove_stale_temporaries(ws)
    timings["workspace"] = time.perf_counter() - t0
    report["workspace_resumed"] = resumed

    t0 = time.perf_counter()
    all_views, points = depth_mod.read_views(ws / "sparse")
    views = {v.name: v for v in all_views if v.name in registered}
    if len(views) < len(all_views):
        warnings.append(
            f"{layout.model_dir}: {len(all_views) - len(views)} model image(s) not registered in the frames "
            "table; left out of the dense stage"
        )
    sel = select_neighbours(list(views.values()), points, cfg.views, cfg.roi_margin_m)
    timings["views"] = time.perf_counter() - t0
    report["views"] = len(views)
    report["pairs"] = sel.pairs()
    report["neighbour_fallback"] = len(sel.fallback)
    report["neighbour_wide"] = len(sel.wide)
    maps = report["depth_maps"]
    maps["no_neighbours"] = len(sel.no_neighbours)
    maps["no_depth_range"] = len(sel.no_depth_range)
    if sel.no_depth_range:
        warnings.append(
            f"dense: {len(sel.no_depth_range)} view(s) see fewer than {cfg.views.min_view_points} "
            f"sparse points (no depth range): no depth map (e.g. {sel.no_depth_range[0]})"
        )
    if sel.no_neighbours:
        warnings.append(
            f"dense: {len(sel.no_neighbours)} view(s) have no usable neighbour (baseline / angle gates): "
            f"no depth map (e.g. {sel.no_neighbours[0]})"
        )
    skipped = 2 * (len(registered) - len(sel.neighbours))
    step(skipped)

    if backend == "cuda":
        t0 = time.perf_counter()
        _cuda_maps(ws, sel, cfg, layout.colmap_log)
        timings["patch_match"] = time.perf_counter() - t0
        step(2 * len(sel.neighbours))
        geo_stats: list[TaskStats] = []
    else:
        photo_stats, geo_stats = _cpu_maps(ws, views, points, sel, cfg, step, timings)
        per_view = {s.name: s.seconds for s in photo_stats if not s.skipped}
        for s in geo_stats:
            if not s.skipped and s.name in per_view:
                per_view[s.name] += s.seconds
        report["seconds_per_depth_map"] = _stats(list(per_view.values()))
        report["pair_seconds"] = _stats(
            [s.seconds / s.pairs for s in photo_stats if not s.skipped and s.pairs]
        )
        report["capped_pairs"] = sum(s.capped_pairs for s in photo_stats)
        report["photometric_valid_fraction"] = _stats([s.valid_fraction for s in photo_stats])
        maps["written"] = sum(not s.skipped for s in geo_stats)
        maps["resumed"] = sum(s.skipped for s in geo_stats)

    with_maps = [n for n in sorted(sel.neighbours) if depth_mod.depth_map_path(ws, n, "geometric").is_file()]
    if backend == "cuda":
        maps["written"] = len(with_maps)
    report["views_with_depth"] = len(with_maps)  # of report["views"]: the registered views in the model
    valid = [s.valid_fraction for s in geo_stats if not s.skipped]
    report["valid_fraction"] = _stats(valid)
    _write_cfg(ws / "stereo" / "fusion.cfg", with_maps)
    if not with_maps:
        warnings.append("dense: no depth map was produced; no fused cloud, no mesh")
        timings["total"] = time.perf_counter() - t_all
        return report, warnings

    fusion_cfg = cfg.fusion
    if fusion_cfg.bounding_box_m is None and cfg.roi_margin_m > 0:
        centres = np.array([f.world_from_cam[:3, 3] for f in frames if image_name(f) in registered])
        lo, hi = centres.min(axis=0) - cfg.roi_margin_m, centres.max(axis=0) + cfg.roi_margin_m
        fusion_cfg = dataclasses.replace(fusion_cfg, bounding_box_m=(*lo.tolist(), *hi.tolist()))
    report["fusion_box_m"] = fusion_cfg.bounding_box_m
    try:
        with colmap_log(layout.colmap_log):
            fres = fuse(ws, layout.fused_ply, fusion_cfg)
    except InputFileError as exc:
        warnings.append(f"dense: fusion impossible: {exc}")
        timings["total"] = time.perf_counter() - t_all
        return report, warnings
    timings["fusion"] = fres.seconds
    report["fused_points"] = fres.points
    report["fusion_memory_gb"] = round(fres.workspace_gb, 3)
    report["fusion_preloaded"] = fres.preloaded
    if fres.points == 0 or fres.path is None:
        layout.fused_ply.unlink(missing_ok=True)
        warnings.append("dense: fusion produced no point (depth maps inconsistent or too sparse); no mesh")
        timings["total"] = time.perf_counter() - t_all
        return report, warnings
    report["fused_ply"] = _rel(layout, fres.path)

    mres = build_mesh(fres.path, layout.mesh_ply, layout.web_mesh, cfg.mesh)
    timings["mesh"] = mres.seconds
    warnings.extend(mres.warnings)
    report["mesh_vertices"] = mres.vertices
    report["mesh_faces"] = mres.faces
    report["web_faces"] = mres.web_faces
    report["mesh_ply"] = _rel(layout, mres.mesh_path)
    report["web_mesh"] = _rel(layout, mres.web_path)
    if mres.mesh_path is None and not mres.warnings:
        warnings.append("dense: the mesh came out empty; the fused cloud is the dense result")
    timings["total"] = time.perf_counter() - t_all
    return report, warnings


def _rel(layout: RunLayout, p: Path | None) -> str | None:
    if p is None:
        return None
    try:
        return str(Path(p).relative_to(layout.root))
    except ValueError:
        return str(p)
