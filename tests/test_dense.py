"""The dense stage end to end on a rendered scene with known cameras (a COLMAP model built from the true
poses and true surface points): fused points on the true surface, a mesh, resuming, the neighbour
selection's gates, and bad input (no model, one view, no neighbours, empty fusion, CUDA asked for
without CUDA) giving warnings, never a crash or a stale artifact."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import cv2  # noqa: F401 - before pycolmap (recon/depth.py)
import numpy as np
import pycolmap
import pytest

from aerial_common.errors import UserError
from aerial_common.run.frames import FrameRecord
from aerial_common.run.layout import RunLayout
from recon import depth as dm
from recon.dense import DenseConfig, resolve_backend, run_dense
from recon.dense_views import View, ViewSelectionConfig, select_neighbours
from recon.depth import DepthConfig, pixel_rays
from recon.mesh import FusionConfig, MeshConfig
from tests.fixtures.synthetic_scene import helix_poses, make_scene, render_dataset

W, H = 320, 240


def _true_points(scene, ds, step_px: int = 12) -> tuple[np.ndarray, list[list[tuple[int, np.ndarray]]]]:
    """Surface points hit by a sparse pixel grid of every view, with the views that see them
    (projection inside, depth equal to that view's true depth there: not occluded)."""
    import open3d as o3d

    frames = ds.frames
    poses = [ds.world_from_cam_true[f.frame_id] for f in frames]
    rays = pixel_rays(ds.K, W, H)[::step_px, ::step_px].reshape(-1, 3)
    pts = []
    for T in poses:
        d = rays @ T[:3, :3].T
        r = np.hstack([np.broadcast_to(T[:3, 3], d.shape), d]).astype(np.float32)
        t = scene._raycaster.cast_rays(o3d.core.Tensor(r))["t_hit"].numpy()
        ok = np.isfinite(t) & (t < 15.0)  # structure and near ground only: SfM-like
        pts.append(T[:3, 3] + d[ok] * t[ok, None])
    pts = np.vstack(pts)
    obs: list[list[tuple[int, np.ndarray]]] = [[] for _ in pts]
    for k, T in enumerate(poses):
        X = (pts - T[:3, 3]) @ T[:3, :3]
        uv = X @ ds.K.T
        uv = uv[:, :2] / uv[:, 2:]
        inside = (X[:, 2] > 0) & (uv[:, 0] > 0) & (uv[:, 1] > 0) & (uv[:, 0] < W - 1) & (uv[:, 1] < H - 1)
        idx = np.nonzero(inside)[0]
        dirs = np.column_stack([uv[idx], np.ones(idx.size)]) @ np.linalg.inv(ds.K).T @ T[:3, :3].T
        r = np.hstack([np.broadcast_to(T[:3, 3], dirs.shape), dirs]).astype(np.float32)
        t = scene._raycaster.cast_rays(o3d.core.Tensor(r))["t_hit"].numpy()
        for i, tt, z, p in zip(idx, t, X[idx, 2], uv[idx]):
            if abs(tt - z) < 0.01 * z:
                obs[i].append((k, p))
    return pts, obs


def _write_model(model_dir: Path, ds, pts: np.ndarray, obs, keep: list[int]) -> None:
    """A COLMAP model of the frames `keep` with their true poses and the points seen by two of them."""
    rec = pycolmap.Reconstruction()
    K = ds.K
    cam = pycolmap.Camera(
        model="PINHOLE", width=W, height=H, params=[K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5]
    )
    cam.camera_id = 1
    rec.add_camera_with_trivial_rig(cam)
    per_image: dict[int, list[tuple[int, np.ndarray]]] = {k: [] for k in keep}
    for i, o in enumerate(obs):
        seen = [(k, p) for k, p in o if k in per_image]
        if len(seen) >= 2:
            for k, p in seen:
                per_image[k].append((i, p))
    tracks: dict[int, list[pycolmap.TrackElement]] = {}
    for image_id, k in enumerate(keep, start=1):
        f = ds.frames[k]
        T = ds.world_from_cam_true[f.frame_id]
        im = pycolmap.Image(name=f.image_path, camera_id=1, image_id=image_id)
        im.points2D = [pycolmap.Point2D(p + 0.5) for _, p in per_image[k]]
        cam_from_world = np.linalg.inv(T)[:3, :]
        rec.add_image_with_trivial_frame(im, pycolmap.Rigid3d(cam_from_world))
        for j, (i, _) in enumerate(per_image[k]):
            tracks.setdefault(i, []).append(pycolmap.TrackElement(image_id, j))
    for i, elems in tracks.items():
        rec.add_point3D(pts[i], pycolmap.Track(elems))
    model_dir.mkdir(parents=True, exist_ok=True)
    rec.write(model_dir)


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory):
    root = tmp_path_factory.mktemp("dense")
    rng = np.random.default_rng(5)
    scene = make_scene(rng)
    poses = helix_poses(36, turns=1.0, z0_m=1.6, z1_m=2.2)[:8]  # 10° apart around the tower
    ds = render_dataset(root / "images", rng, width=W, height=H, poses=poses, scene=scene)
    pts, obs = _true_points(scene, ds)
    return root, scene, ds, pts, obs


def _run_dir(world, name: str, keep: list[int] | None = None) -> tuple[RunLayout, list[FrameRecord]]:
    root, _, ds, pts, obs = world
    layout = RunLayout(root / name)
    layout.root.mkdir()
    (layout.root / "images").symlink_to(ds.image_dir, target_is_directory=True)
    keep = list(range(len(ds.frames))) if keep is None else keep
    if keep:
        _write_model(layout.model_dir, ds, pts, obs, keep)
    frames = [
        f.replace(status="registered", world_from_cam_refined=ds.world_from_cam_true[f.frame_id])
        if k in keep
        else f.replace(status="unregistered")
        for k, f in enumerate(ds.frames)
    ]
    return layout, frames


FAST = DenseConfig(
    num_workers=1,
    depth=DepthConfig(scale=1.0),
    fusion=FusionConfig(min_num_pixels=3, num_threads=1),
    mesh=MeshConfig(min_points=500, poisson_depth=8, num_threads=1),
)


def test_dense_stage_reconstructs_the_true_surface(world) -> None:
    _, scene, ds, _, _ = world
    import open3d as o3d

    layout, frames = _run_dir(world, "full")
    layout.dense_dir.mkdir(parents=True)
    layout.web_mesh.write_bytes(b"stale")  # an earlier run's leftover must not survive
    report, warnings = run_dense(layout, frames, FAST)
    assert report["backend"] == "cpu"
    assert report["views"] == 8
    assert report["depth_maps"]["written"] == 8 and report["depth_maps"]["no_neighbours"] == 0
    assert report["valid_fraction"]["median"] > 0.3
    assert report["fused_points"] > 5000
    pcd = o3d.io.read_point_cloud(str(layout.fused_ply))
    xyz = np.asarray(pcd.points)
    dist = scene._raycaster.compute_distance(o3d.core.Tensor(xyz.astype(np.float32))).numpy()
    assert np.median(dist) < 0.01  # metres: the points lie on the true surface
    assert np.mean(dist < 0.05) > 0.95
    assert (layout.dense_workspace / "stereo" / "fusion.cfg").read_text().count("\n") == 8
    assert not list(layout.dense_workspace.rglob("*.photometric.bin"))  # removed after the pass
    assert layout.mesh_ply.is_file() == (report["mesh_faces"] > 0)
    assert not layout.web_mesh.is_file() or layout.web_mesh.read_bytes() != b"stale"
    assert not [w for w in warnings if "neighbour" in w or "no depth" in w]

    # Rerun: every map is kept (resumed), the cloud rebuilt the same.
    again, _ = run_dense(layout, frames, FAST)
    assert again["workspace_resumed"] and again["depth_maps"]["resumed"] == 8
    assert again["depth_maps"]["written"] == 0
    assert again["seconds_per_depth_map"]["median"] is None  # no pair was matched again
    assert again["fused_points"] == report["fused_points"]
    # A changed depth setting rebuilds the maps.
    changed = dataclasses.replace(FAST, depth=DepthConfig(scale=1.0, geom_rel_tol=0.02))
    third, _ = run_dense(layout, frames, changed)
    assert not third["workspace_resumed"] and third["depth_maps"]["written"] == 8


def test_fresh_recomputes_and_stale_temporaries_go(world) -> None:
    """`fresh` (`recon run --from dense`) recomputes every map although the key matches; the 0-byte
    temporaries a killed stage leaves beside the maps are removed by the next run."""
    cfg = dataclasses.replace(FAST, mesh=dataclasses.replace(FAST.mesh, min_points=10**8))  # no mesh needed
    layout, frames = _run_dir(world, "fresh", keep=[0, 1, 2, 3])
    first, _ = run_dense(layout, frames, cfg)
    assert first["depth_maps"]["written"] == 4
    maps = layout.dense_workspace / "stereo" / "depth_maps"
    done = next(maps.rglob("*.geometric.bin"))  # under the image name's folders
    killed = [done.with_name(f".{done.name}.4242.tmp"),
              layout.dense_workspace / "stereo" / "normal_maps" / ".x.geometric.bin.4243.tmp"]  # fmt: skip
    for p in killed:
        p.write_bytes(b"")
    resumed, _ = run_dense(layout, frames, cfg)
    assert resumed["depth_maps"] == {**first["depth_maps"], "written": 0, "resumed": 4}
    assert resumed["stale_temporaries_removed"] == 2 and not any(p.exists() for p in killed)
    redone, _ = run_dense(layout, frames, cfg, fresh=True)
    assert not redone["workspace_resumed"]
    assert redone["depth_maps"]["written"] == 4 and redone["depth_maps"]["resumed"] == 0
    assert redone["fused_points"] == first["fused_points"]
    assert not list(layout.root.rglob("*.tmp"))


@pytest.fixture(scope="module")
def wide_world(world, tmp_path_factory: pytest.TempPathFactory):
    """Four views 28° apart around the same tower (~33° at its surface): a contour flown with a frame
    every ~3 m, where no pair passes the preferred 20° gate."""
    root = tmp_path_factory.mktemp("dense_wide")
    rng = np.random.default_rng(6)
    scene = world[1]
    poses = helix_poses(14, turns=1.0, z0_m=1.8, z1_m=2.2)[:4]
    ds = render_dataset(root / "images", rng, width=W, height=H, poses=poses, scene=scene)
    pts, obs = _true_points(scene, ds)
    return root, scene, ds, pts, obs


def test_sparse_views_all_get_depth_maps_on_the_surface(wide_world) -> None:
    import open3d as o3d

    _, scene, _, _, _ = wide_world
    cfg = dataclasses.replace(FAST, mesh=dataclasses.replace(FAST.mesh, min_points=10**8))  # no mesh needed
    strict = dataclasses.replace(cfg, views=ViewSelectionConfig(wide_max_triangulation_deg=20.0))
    layout, frames = _run_dir(wide_world, "strict")
    report, _ = run_dense(layout, frames, strict)
    assert report["views_with_depth"] == 0 and report["depth_maps"]["no_neighbours"] == 4
    layout, frames = _run_dir(wide_world, "wide")
    report, warnings = run_dense(layout, frames, cfg)
    assert report["views"] == 4 and report["views_with_depth"] == 4 and report["neighbour_wide"] == 4
    assert report["valid_fraction"]["median"] > 0.2  # measured 0.32
    assert not [w for w in warnings if "neighbour" in w]
    xyz = np.asarray(o3d.io.read_point_cloud(str(layout.fused_ply)).points, dtype=np.float32)
    dist = scene._raycaster.compute_distance(o3d.core.Tensor(xyz)).numpy()
    assert xyz.shape[0] > 2000
    assert np.median(dist) < 0.01 and np.mean(dist < 0.05) > 0.95


def test_process_pool_writes_the_same_maps(world) -> None:
    """Both passes through one pool of 2 spawned workers give the maps of the in-process run."""
    cfg = dataclasses.replace(FAST, mesh=dataclasses.replace(FAST.mesh, min_points=10**8))  # no mesh needed
    maps = {}
    for workers in (1, 2):
        layout, frames = _run_dir(world, f"pool{workers}", keep=[0, 1, 2, 3])
        report, _ = run_dense(layout, frames, dataclasses.replace(cfg, num_workers=workers))
        assert report["depth_maps"]["written"] == 4
        maps[workers] = {
            p.relative_to(layout.dense_workspace): dm.read_colmap_array(p)
            for p in sorted(layout.dense_workspace.rglob("*.geometric.bin"))
        }
    assert maps[1].keys() == maps[2].keys() and len(maps[1]) == 8  # depth and normal maps
    for key, depth in maps[1].items():
        np.testing.assert_array_equal(maps[2][key], depth)


def test_empty_fusion_is_reported_and_not_meshed(world) -> None:
    layout, frames = _run_dir(world, "empty", keep=[0, 1, 2])
    cfg = dataclasses.replace(FAST, fusion=FusionConfig(min_num_pixels=50, num_threads=1))
    report, warnings = run_dense(layout, frames, cfg)
    assert report["fused_points"] == 0
    assert not layout.fused_ply.exists() and not layout.mesh_ply.exists() and not layout.web_mesh.exists()
    assert any("fusion produced no point" in w for w in warnings)


def test_bad_input_gives_warnings_not_crashes(world) -> None:
    # No model at all; a stale fused cloud from an earlier run goes.
    layout, frames = _run_dir(world, "nomodel", keep=[])
    layout.dense_dir.mkdir(parents=True)
    layout.fused_ply.write_bytes(b"old")
    report, warnings = run_dense(layout, frames, FAST)
    assert report["fused_points"] == 0 and not layout.fused_ply.exists()
    assert any("no sparse model" in w for w in warnings)
    # One registered view.
    layout, frames = _run_dir(world, "one", keep=[3])
    report, warnings = run_dense(layout, frames, FAST)
    assert report["views"] == 0 and any("1 registered view" in w for w in warnings)
    assert not layout.dense_workspace.exists()
    # Views whose only neighbours fail the gates (angle gate far too tight): no maps, no fusion.
    layout, frames = _run_dir(world, "nonbr", keep=[0, 1, 2])
    tight = dataclasses.replace(FAST, views=ViewSelectionConfig(max_view_angle_deg=1.0))
    report, warnings = run_dense(layout, frames, tight)
    assert report["depth_maps"]["no_neighbours"] == 3 and report["depth_maps"]["written"] == 0
    assert any("no usable neighbour" in w for w in warnings)
    assert any("no depth map was produced" in w for w in warnings)
    assert not layout.fused_ply.exists()


def test_cuda_without_cuda_is_a_user_error() -> None:
    if pycolmap.has_cuda:
        pytest.skip("this pycolmap has CUDA")
    with pytest.raises(UserError, match="no CUDA"):
        resolve_backend("cuda")
    assert resolve_backend("auto") == "cpu"


def _view(name: str, centre, target, ids) -> View:
    from aerial_common.frames import look_at

    K = np.array([[250.0, 0, 159.5], [0, 250.0, 119.5], [0, 0, 1]])
    return View(name, K, 320, 240, look_at(centre, target).matrix(), np.asarray(ids, dtype=np.int64))


def test_selection_gates_baseline_angle_and_direction() -> None:
    rng = np.random.default_rng(0)
    # A wall of points 10 m ahead (y = 10), cameras along x looking at it.
    pts = np.column_stack([rng.uniform(-6, 6, 400), np.full(400, 10.0), rng.uniform(-3, 3, 400)])
    ids = np.arange(400)
    views = [_view(f"x{x:+.1f}", (x, 0, 0), (x, 10, 0), ids) for x in (0.0, 0.1, 1.0, 2.0, 8.0)]
    views.append(_view("fwd", (0, 2, 0), (0, 10, 0), ids))  # straight ahead of x+0.0: epipole in view
    views.append(_view("blind", (0, 0, 0), (0, -10, 0), []))  # sees no sparse point
    sel = select_neighbours(views, pts, ViewSelectionConfig(num_neighbors=3))
    names = [n.name for n in sel.neighbours["x+0.0"]]
    assert sorted(names) == ["x+1.0", "x+2.0"]  # 6° and 11°, not 0.6° (too small) nor 44° (too wide)
    assert "x+0.1" not in names and "x+8.0" not in names and "fwd" not in names
    assert all(1.5 <= n.triangulation_deg <= 20 for n in sel.neighbours["x+0.0"])
    assert "blind" in sel.no_depth_range
    near, far = sel.depth_range_m["x+0.0"]
    assert near < 10.0 < far  # around the wall's depths with the margin


def test_fusion_reads_maps_in_the_map_grid_convention(world, tmp_path: Path) -> None:
    """True depth written on `MapGrid` (map pixel (c, r) = ray map_K⁻¹ (c, r, 1)) fuses onto the true
    surface exactly; the same maps cast through (c + 0.5, r + 0.5) land ~7 mm off (measured)."""
    import open3d as o3d

    from recon import depth as dm
    from recon.dense import prepare_workspace
    from recon.mesh import fuse

    root, scene, ds, pts, obs = world
    _write_model(tmp_path / "model", ds, pts, obs, [0, 1, 2, 3])
    ws = tmp_path / "ws"
    prepare_workspace(tmp_path / "model", ds.image_dir, ws, "key")
    views, _ = dm.read_views(ws / "sparse")
    for v in views:
        g = dm.map_grid(v.K, v.width, v.height, 1.0)
        rays = dm.pixel_rays(g.map_K, g.width, g.height).reshape(-1, 3) @ v.world_from_cam[:3, :3].T
        r = np.hstack([np.broadcast_to(v.world_from_cam[:3, 3], rays.shape), rays]).astype(np.float32)
        t = scene._raycaster.cast_rays(o3d.core.Tensor(r))["t_hit"].numpy().reshape(g.height, g.width)
        depth = np.where(np.isfinite(t) & (t < 15.0), t, 0.0).astype(np.float32)
        dm.write_depth_map(dm.depth_map_path(ws, v.name, "geometric"), depth)
        dm.write_normal_map(
            dm.normal_map_path(ws, v.name, "geometric"), dm.normals_from_depth(depth, g.map_K, 1, 0.03)
        )
    (ws / "stereo" / "fusion.cfg").write_text("".join(f"{v.name}\n" for v in views))
    res = fuse(ws, tmp_path / "fused.ply", FusionConfig(min_num_pixels=3, num_threads=1))
    assert res.points > 5000
    xyz = np.asarray(o3d.io.read_point_cloud(str(tmp_path / "fused.ply")).points, dtype=np.float32)
    dist = scene._raycaster.compute_distance(o3d.core.Tensor(xyz)).numpy()
    assert np.median(dist) < 0.001


def test_workspace_undistorts_a_distorted_model(world, tmp_path: Path) -> None:
    from recon import depth as dm
    from recon.dense import prepare_workspace

    _, _, ds, pts, obs = world
    _write_model(tmp_path / "model", ds, pts, obs, [0, 1, 2])
    rec = pycolmap.Reconstruction(tmp_path / "model")
    cam = rec.cameras[1]
    f, _, cx, cy = cam.params
    rec.cameras[1] = pycolmap.Camera(
        model="OPENCV", width=W, height=H, params=[f, f, cx, cy, -0.05, 0.01, 0, 0]
    )
    rec.write(tmp_path / "model")
    ws = tmp_path / "ws"
    assert not prepare_workspace(tmp_path / "model", ds.image_dir, ws, "k1")
    views, points = dm.read_views(ws / "sparse")  # pinhole after undistortion (raises otherwise)
    assert len(views) == 3 and len(points) > 0
    assert all((ws / "images" / v.name).is_file() for v in views)
    assert prepare_workspace(tmp_path / "model", ds.image_dir, ws, "k1")  # same key: kept
