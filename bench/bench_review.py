"""Viewer benchmarks: time from start to a ready scene, and server-side pick latency on a big mesh.

    .venv/bin/python bench/bench_review.py [RUN_DIR] [--faces 1300000] [--rays 200] [--browser]

1. Startup of review.app.ReviewApp on RUN_DIR (default: a copy of runs/sample made in a temporary folder, so
   the run itself is never written) and on the same run with a synthetic dense mesh of about `--faces`
   triangles added: load (frames, site, surface BVH, model), scene built (server up, nodes sent), thumbnails
   decoded; plus selecting a frame (full-resolution image + highlight) and the pick of a click. Baseline in
   the same process: reading frames.json alone and starting an empty viser server. With --browser, also the
   time until headless Chromium (software WebGL) shows the page, connects and draws its first frames.
2. Pick latency of Surface.pick_ray over `--rays` rays from viewpoints around a tower-like mesh (an icosphere
   subdivided 8 times, stretched to 2 m x 2 m x 70 m: 1.31 M triangles), median and p95; baselines on the same
   mesh and rays: one open3d RaycastingScene.cast_rays call per ray (the engine under Surface, no wrapper),
   the same batched, trimesh's ray.intersects_location (needs rtree or embreex; reported when absent), and a
   vectorised numpy Moller-Trumbore over all triangles (few rays: it is slow).

Prints tables; numbers are wall-clock on whatever machine runs it (say so when it is shared and loaded).
"""

from __future__ import annotations

import argparse
import shutil
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import trimesh

REPO = Path(__file__).resolve().parents[1]


def tower_mesh(centre_xy: tuple[float, float] = (13.0, 1.5), subdivisions: int = 8) -> trimesh.Trimesh:
    m = trimesh.creation.icosphere(subdivisions=subdivisions)
    m.apply_scale((2.0, 2.0, 35.0))
    m.apply_translation((centre_xy[0], centre_xy[1], 35.0))
    return m


def copy_run(src: Path, dst: Path) -> Path:
    # The COLMAP database is large and the viewer never reads it.
    shutil.copytree(src, dst, ignore=shutil.ignore_patterns("database.db", "review", "exports"))
    return dst


def pct(xs: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(xs), q))


def bench_startup(run: Path, label: str) -> dict[str, float | str]:
    from review.app import ReviewApp

    t0 = time.perf_counter()
    app = ReviewApp(run, port=0)
    try:
        t_ready = time.perf_counter() - t0
        app.wait_thumbnails(120.0)
        t_thumbs = time.perf_counter() - t0
        s = app.open_session()
        frame = app.data.keyframes[len(app.data.keyframes) // 2]
        t1 = time.perf_counter()
        s.frames.select(frame.frame_id)
        t_select = time.perf_counter() - t1
        c = app.static.centre_scene_m
        o = c + np.array([0.0, -25.0, 0.0])
        t1 = time.perf_counter()
        s.on_scene_click(o, c - o)
        t_click = time.perf_counter() - t1
        return {
            "run": label,
            "model": app.static.model_kind,
            "frames": len(app.data.frames),
            "frustums": len(app.static.frustums),
            "load_s": app.timings["load_s"],
            "scene_s": app.timings["scene_s"],
            "ready_s": t_ready,
            "thumbs_s": t_thumbs,
            "select_ms": 1e3 * t_select,
            "click_ms": 1e3 * t_click,
        }
    finally:
        app.close()


def bench_browser(run: Path) -> dict[str, float] | None:
    """Start to a rendered page in headless Chromium (software WebGL: slow, and CPU-bound like the rest)."""
    if not Path("/usr/bin/chromium").exists():
        return None
    from playwright.sync_api import sync_playwright

    from review.app import ReviewApp

    t0 = time.perf_counter()
    app = ReviewApp(run, port=0)
    try:
        t_ready = time.perf_counter() - t0
        with sync_playwright() as pw:
            browser = pw.chromium.launch(
                executable_path="/usr/bin/chromium",
                headless=True,
                args=["--use-gl=angle", "--use-angle=swiftshader-webgl", "--enable-unsafe-swiftshader"],
            )
            try:
                page = browser.new_page(viewport={"width": 1024, "height": 768})
                page.goto(app.url, timeout=120_000)
                page.locator("canvas").first.wait_for(timeout=120_000)
                t_canvas = time.perf_counter() - t0
                while not app.sessions() and time.perf_counter() - t0 < 120:
                    time.sleep(0.02)
                t_session = time.perf_counter() - t0
                page.evaluate("() => new Promise(r => requestAnimationFrame(() => requestAnimationFrame(r)))")
                t_frame = time.perf_counter() - t0
            finally:
                browser.close()
    finally:
        app.close()
    return {"ready_s": t_ready, "canvas_s": t_canvas, "session_s": t_session, "frame_s": t_frame}


def bench_baseline_startup(run: Path) -> dict[str, float]:
    import viser

    from aerial_common.run.layout import RunLayout

    t0 = time.perf_counter()
    RunLayout(run).load_frames()
    t_frames = time.perf_counter() - t0
    t0 = time.perf_counter()
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    t_server = time.perf_counter() - t0
    server.stop()
    return {"frames_json_s": t_frames, "empty_server_s": t_server}


def make_rays(n: int, rng: np.random.Generator, centre_xy=(13.0, 1.5)) -> tuple[np.ndarray, np.ndarray]:
    ang = rng.uniform(0.0, 2 * np.pi, n)
    rad = rng.uniform(8.0, 15.0, n)
    z = rng.uniform(5.0, 65.0, n)
    origins = np.column_stack([centre_xy[0] + rad * np.cos(ang), centre_xy[1] + rad * np.sin(ang), z])
    targets = np.column_stack(
        [
            centre_xy[0] + rng.normal(0, 0.5, n),
            centre_xy[1] + rng.normal(0, 0.5, n),
            z + rng.normal(0, 2.0, n),
        ]
    )
    d = targets - origins
    return origins, d / np.linalg.norm(d, axis=1, keepdims=True)


def numpy_moller_trumbore(tri: np.ndarray, o: np.ndarray, d: np.ndarray) -> float:
    """Nearest hit distance of one ray against every triangle (vectorised, no acceleration structure)."""
    v0, e1, e2 = tri[:, 0], tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    p = np.cross(d, e2)
    det = np.einsum("ij,ij->i", e1, p)
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / det
        s = o - v0
        u = np.einsum("ij,ij->i", s, p) * inv
        q = np.cross(s, e1)
        v = (q @ d) * inv
        t = np.einsum("ij,ij->i", e2, q) * inv
    ok = (np.abs(det) > 1e-12) & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 0)
    return float(t[ok].min()) if ok.any() else float("inf")


def bench_pick(faces_target: int, n_rays: int, tmp: Path) -> list[tuple[str, int, float, float, int]]:
    import open3d as o3d

    from aerial_common.run.layout import RunLayout
    from review.surface import Surface

    sub = int(max(1, round(np.log(faces_target / 20.0) / np.log(4.0))))
    mesh = tower_mesh(subdivisions=sub)
    layout = RunLayout(tmp / "pick-run")
    layout.dense_dir.mkdir(parents=True)
    mesh.export(layout.mesh_ply)
    t0 = time.perf_counter()
    surface = Surface.from_run(layout)
    t_build = time.perf_counter() - t0
    print(f"pick mesh: {len(mesh.faces):,} triangles; Surface.from_run (read + BVH) {t_build:.2f} s")

    rng = np.random.default_rng(0)
    origins, dirs = make_rays(n_rays, rng)
    rows: list[tuple[str, int, float, float, int]] = []

    times, hits = [], 0
    for o, d in zip(origins, dirs):
        t0 = time.perf_counter()
        pk = surface.pick_ray(o, d)
        times.append(1e3 * (time.perf_counter() - t0))
        hits += pk is not None
    rows.append(("Surface.pick_ray (review.surface)", n_rays, statistics.median(times), pct(times, 95), hits))

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor(np.asarray(mesh.vertices, np.float32)),
        o3d.core.Tensor(np.asarray(mesh.faces, np.uint32)),
    )
    scene.cast_rays(o3d.core.Tensor(np.zeros((1, 6), np.float32)))  # build the BVH outside the timing
    times, hits = [], 0
    for o, d in zip(origins, dirs):
        t0 = time.perf_counter()
        out = scene.cast_rays(o3d.core.Tensor(np.r_[o, d][None].astype(np.float32)))
        th = out["t_hit"].numpy()[0]
        times.append(1e3 * (time.perf_counter() - t0))
        hits += bool(np.isfinite(th))
    rows.append(("open3d cast_rays, 1 ray per call", n_rays, statistics.median(times), pct(times, 95), hits))

    t0 = time.perf_counter()
    out = scene.cast_rays(o3d.core.Tensor(np.hstack([origins, dirs]).astype(np.float32)))
    per = 1e3 * (time.perf_counter() - t0) / n_rays
    rows.append(
        (
            "open3d cast_rays, all rays in 1 call (per ray)",
            n_rays,
            per,
            per,
            int(np.isfinite(out["t_hit"].numpy()).sum()),
        )
    )

    try:
        t0 = time.perf_counter()
        mesh.ray.intersects_location(origins[:1], dirs[:1], multiple_hits=False)
        t_first = time.perf_counter() - t0
        times, hits = [], 0
        for o, d in zip(origins[:50], dirs[:50]):
            t0 = time.perf_counter()
            loc, _, _ = mesh.ray.intersects_location(o[None], d[None], multiple_hits=False)
            times.append(1e3 * (time.perf_counter() - t0))
            hits += len(loc) > 0
        rows.append(
            (
                f"trimesh intersects_location (first call {t_first:.1f} s)",
                50,
                statistics.median(times),
                pct(times, 95),
                hits,
            )
        )
    except (ImportError, ModuleNotFoundError, ValueError) as exc:
        print(f"trimesh ray baseline unavailable here: {type(exc).__name__}: {exc}")

    tri = np.asarray(mesh.triangles, dtype=np.float64)
    times, hits = [], 0
    for o, d in zip(origins[:10], dirs[:10]):
        t0 = time.perf_counter()
        hits += np.isfinite(numpy_moller_trumbore(tri, o, d))
        times.append(1e3 * (time.perf_counter() - t0))
    rows.append(("numpy Moller-Trumbore, all triangles", 10, statistics.median(times), pct(times, 95), hits))
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument(
        "run", nargs="?", type=Path, default=None, help="run directory (default: copy of runs/sample)"
    )
    ap.add_argument("--faces", type=int, default=1_300_000, help="pick mesh size (triangles)")
    ap.add_argument("--rays", type=int, default=200)
    ap.add_argument("--browser", action="store_true", help="also time a headless Chromium page load")
    args = ap.parse_args()

    with tempfile.TemporaryDirectory(prefix="bench_review_") as tmpdir:
        tmp = Path(tmpdir)
        run = args.run or copy_run(REPO / "runs" / "sample", tmp / "sample")
        if (
            args.run is not None
        ):  # never write into the caller's run: the viewer creates review/defects.sqlite
            run = copy_run(args.run, tmp / "run")
        base = bench_baseline_startup(run)
        rows = [bench_startup(run, run.name)]
        meshed = copy_run(run, tmp / f"{run.name}+mesh")
        (meshed / "dense").mkdir(exist_ok=True)
        tower_mesh().export(meshed / "dense" / "mesh.ply")
        rows.append(bench_startup(meshed, f"{run.name} + 1.31M-tri mesh"))

        print("\nstartup (review.app.ReviewApp, server side; ready = server up and scene nodes sent)")
        print(
            f"  baseline: frames.json read {base['frames_json_s']:.3f} s, empty viser server "
            f"{base['empty_server_s']:.3f} s"
        )
        hdr = (
            f"{'run':32} {'model':9} {'frames':>6} {'frust':>5} {'load s':>7} {'scene s':>7} {'ready s':>7} "
        )
        hdr += f"{'thumbs s':>8} {'select ms':>9} {'click ms':>8}"
        print(hdr)
        for r in rows:
            print(
                f"{r['run']:32} {r['model']:9} {r['frames']:>6} {r['frustums']:>5} {r['load_s']:>7.2f} "
                f"{r['scene_s']:>7.2f} {r['ready_s']:>7.2f} {r['thumbs_s']:>8.2f} {r['select_ms']:>9.1f} "
                f"{r['click_ms']:>8.1f}"
            )

        if args.browser:
            b = bench_browser(run)
            if b is None:
                print("browser: /usr/bin/chromium not found")
            else:
                print(
                    f"browser (headless Chromium, SwiftShader, {run.name}): "
                    f"server ready {b['ready_s']:.2f} s, "
                    f"canvas {b['canvas_s']:.2f} s, tab connected {b['session_s']:.2f} s, "
                    f"first frames drawn {b['frame_s']:.2f} s after start"
                )

        pick_rows = bench_pick(args.faces, args.rays, tmp)
        print(f"\npick latency on the same mesh and rays ({args.rays} rays; target <= 50 ms per pick)")
        print(f"{'method':52} {'rays':>5} {'median ms':>10} {'p95 ms':>8} {'hits':>5}")
        for name, n, med, p95, hits in pick_rows:
            print(f"{name:52} {n:>5} {med:>10.3f} {p95:>8.3f} {hits:>5}")


if __name__ == "__main__":
    main()
