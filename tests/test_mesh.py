"""Fusion and meshing (recon.mesh) against known surfaces: a cylinder segment (a piece of tower) standing on
a ground plane. Fusion runs on a tiny COLMAP workspace built here from exact ray-cast depth/normal maps;
meshing on noisy samples of the same kind of surface."""

from __future__ import annotations

import dataclasses
import shutil
from pathlib import Path

import numpy as np
import open3d as o3d
import pycolmap
import pytest
import trimesh
from PIL import Image
from scipy.spatial.transform import Rotation

from aerial_common.errors import InputFileError
from recon.mesh import FusionConfig, MeshConfig, _simplify, build_mesh, fuse

RADIUS_M = 2.0
HEIGHT_M = 4.0


# --------------------------------------------------------------------------- true surfaces


def _surface(arc_deg: float = 120.0, plane_xy: tuple[float, ...] | None = None) -> trimesh.Trimesh:
    """A vertical cylinder segment of radius RADIUS_M about the z axis (facing +x, normals outward) and,
    optionally, a ground patch z = 0 over (xmin, xmax, ymin, ymax) outside it (normals up)."""
    a = np.deg2rad(np.linspace(-arc_deg / 2, arc_deg / 2, 121))
    z = np.linspace(0.0, HEIGHT_M, 41)
    aa, zz = np.meshgrid(a, z)
    v = np.stack([RADIUS_M * np.cos(aa), RADIUS_M * np.sin(aa), zz], -1).reshape(-1, 3)
    faces = _grid_faces(len(z), len(a))
    parts = [trimesh.Trimesh(v, faces, process=False)]
    if plane_xy is not None:
        x0, x1, y0, y1 = plane_xy
        xx, yy = np.meshgrid(np.linspace(x0, x1, 30), np.linspace(y0, y1, 30))
        pv = np.stack([xx, yy, np.zeros_like(xx)], -1).reshape(-1, 3)
        parts.append(trimesh.Trimesh(pv, _grid_faces(30, 30), process=False))
    mesh = trimesh.util.concatenate(parts)
    # make normals point outward (cylinder) / up (plane) whatever the grid's winding
    centre = np.c_[np.zeros((len(mesh.faces), 2)), mesh.triangles_center[:, 2:]]
    out = np.where(
        np.abs(mesh.triangles_center[:, 2:3]) < 1e-9, [[0, 0, 1.0]], mesh.triangles_center - centre
    )
    flip = np.sum(mesh.face_normals * out, axis=1) < 0
    mesh.faces[flip] = mesh.faces[flip][:, ::-1]
    return trimesh.Trimesh(mesh.vertices, mesh.faces, process=False)


def _grid_faces(rows: int, cols: int) -> np.ndarray:
    r, c = np.meshgrid(np.arange(rows - 1), np.arange(cols - 1), indexing="ij")
    i = (r * cols + c).ravel()
    return np.concatenate([np.c_[i, i + 1, i + cols], np.c_[i + 1, i + cols + 1, i + cols]])


def _scene(mesh: trimesh.Trimesh) -> o3d.t.geometry.RaycastingScene:
    scene = o3d.t.geometry.RaycastingScene()
    vertices = o3d.core.Tensor(np.asarray(mesh.vertices, np.float32))
    scene.add_triangles(vertices, o3d.core.Tensor(np.asarray(mesh.faces, np.uint32)))
    return scene


def _distance(scene: o3d.t.geometry.RaycastingScene, points: np.ndarray) -> np.ndarray:
    return scene.compute_distance(o3d.core.Tensor(np.asarray(points, np.float32))).numpy()


def _write_cloud(path: Path, xyz: np.ndarray, normals: np.ndarray | None, rgb: np.ndarray | None) -> Path:
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz))
    if normals is not None:
        pcd.normals = o3d.utility.Vector3dVector(normals)
    if rgb is not None:
        pcd.colors = o3d.utility.Vector3dVector(rgb)
    assert o3d.io.write_point_cloud(str(path), pcd)
    return path


def _noisy_samples(mesh: trimesh.Trimesh, count: int, sigma_m: float, rng: np.random.Generator):
    pts, face = trimesh.sample.sample_surface(mesh, count, seed=int(rng.integers(2**31)))
    nrm = mesh.face_normals[face]
    return pts + rng.normal(0.0, sigma_m, (count, 1)) * nrm, nrm


# --------------------------------------------------------------------------- meshing

PLANE = (2.3, 6.0, -3.0, 3.0)
BLOB_CENTRE = np.array([4.0, 0.0, 3.0])  # 1 m above the ground patch, 2 m from the cylinder
MESH_CFG = MeshConfig(poisson_depth=7, min_points=500, web_max_faces=4000)


@pytest.fixture(scope="module")
def meshed(tmp_path_factory: pytest.TempPathFactory):
    """A noisy cloud (σ 5 mm) of cylinder + ground, green and red, with a small floating blob; meshed."""
    rng = np.random.default_rng(7)
    truth = _surface(plane_xy=PLANE)
    xyz, nrm = _noisy_samples(truth, 20_000, 0.005, rng)
    rgb = np.where(np.abs(xyz[:, 2:3]) < 0.03, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
    blob = rng.normal(size=(400, 3))
    blob /= np.linalg.norm(blob, axis=1, keepdims=True)
    xyz = np.concatenate([xyz, BLOB_CENTRE + 0.08 * blob])
    nrm = np.concatenate([nrm, blob])
    rgb = np.concatenate([rgb, np.full((400, 3), 0.5)])
    d = tmp_path_factory.mktemp("mesh")
    fused = _write_cloud(d / "fused.ply", xyz, nrm, rgb)
    res = build_mesh(fused, d / "mesh.ply", d / "web.glb", MESH_CFG)
    return truth, fused, d, res


def _interior(pts: np.ndarray) -> np.ndarray:
    """Points over the inside of the fixture's surfaces, 0.3 m or more from their rims (where Poisson
    leaves a skirt up to max_distance_m wide)."""
    r = np.linalg.norm(pts[:, :2], axis=1)
    wall = (r < RADIUS_M + 0.1) & (pts[:, 2] > 0.3) & (pts[:, 2] < HEIGHT_M - 0.3)
    wall &= np.abs(np.arctan2(pts[:, 1], pts[:, 0])) < np.deg2rad(50)
    x0, x1, y0, y1 = PLANE
    ground = (pts[:, 0] > x0 + 0.3) & (pts[:, 0] < x1 - 0.3) & (np.abs(pts[:, 1]) < y1 - 0.3)
    return wall | (ground & (pts[:, 2] < 0.1))


def test_mesh_lies_on_the_true_surface(meshed) -> None:
    truth, _, d, res = meshed
    assert res.mesh_path == d / "mesh.ply" and res.mesh_path.is_file()
    mesh = trimesh.load(res.mesh_path, process=False)
    assert len(mesh.faces) == res.faces > 5000 and len(mesh.vertices) == res.vertices
    inner = _interior(mesh.vertices)
    assert inner.mean() > 0.5
    err = _distance(_scene(truth), mesh.vertices[inner])
    assert np.median(err) < 0.004  # noise σ 5 mm
    assert np.percentile(err, 95) < 0.012
    # completeness: the inside of the true surface is covered by the mesh
    pts, _ = trimesh.sample.sample_surface(truth, 5000, seed=3)
    cover = _distance(_scene(mesh), pts[_interior(pts)])
    assert np.mean(cover < 0.02) > 0.99


def test_invented_surfaces_and_floating_clusters_are_removed(meshed, tmp_path: Path) -> None:
    truth, fused, _, res = meshed
    mesh = trimesh.load(res.mesh_path, process=False)
    err = _distance(_scene(truth), mesh.vertices)
    blob_dist = np.linalg.norm(mesh.vertices - BLOB_CENTRE, axis=1)
    assert np.max(err[blob_dist > 0.5]) < MESH_CFG.max_distance_m + 0.02  # + noise
    assert np.min(blob_dist) > 0.5  # the blob is a separate small component: gone
    assert res.stats["components_removed"] >= 1
    # the same cloud without cleaning: Poisson closes the open surface far from any point, and keeps the blob
    raw = build_mesh(
        fused,
        tmp_path / "raw.ply",
        tmp_path / "raw.glb",
        MeshConfig(
            poisson_depth=7,
            min_points=500,
            density_trim_quantile=0.0,
            max_distance_m=0.0,
            min_component_area_m2=0.0,
        ),
    )
    raw_v = trimesh.load(raw.mesh_path, process=False).vertices
    assert np.max(_distance(_scene(truth), raw_v)) > 0.5
    assert np.min(np.linalg.norm(raw_v - BLOB_CENTRE, axis=1)) < 0.2


def test_colours_come_from_the_nearest_points(meshed) -> None:
    _, _, _, res = meshed
    mesh = trimesh.load(res.mesh_path, process=False)
    rgb = np.asarray(mesh.visual.vertex_colors)[:, :3].astype(int)
    ground = np.abs(mesh.vertices[:, 2]) < 0.01
    wall = mesh.vertices[:, 2] > 0.5
    assert ground.sum() > 100 and wall.sum() > 100
    assert np.mean(np.all(rgb[ground] == [255, 0, 0], axis=1)) > 0.95
    assert np.mean(np.all(rgb[wall] == [0, 255, 0], axis=1)) > 0.95


def test_web_copy_is_decimated_glb_in_the_site_frame(meshed) -> None:
    _, _, d, res = meshed
    assert res.web_path == d / "web.glb"
    scene = trimesh.load(res.web_path, file_type="glb")
    assert isinstance(scene, trimesh.Scene)
    assert scene.metadata.get("frame") == "site" and scene.metadata.get("up") == "+z"
    web = scene.to_geometry()
    assert 0.5 * MESH_CFG.web_max_faces < len(web.faces) == res.web_faces <= MESH_CFG.web_max_faces
    full = trimesh.load(res.mesh_path, process=False)
    np.testing.assert_allclose(web.bounds, full.bounds, atol=0.1)  # not re-centred, not rotated
    assert res.stats["web_bytes"] == res.web_path.stat().st_size


@pytest.mark.parametrize("method", ["clustering", "quadric"])
def test_simplify_keeps_the_surface_within_budget(meshed, method: str) -> None:
    truth, _, _, res = meshed
    mesh = o3d.io.read_triangle_mesh(str(res.mesh_path))
    web = _simplify(mesh, 3000, method)
    assert 2000 < len(web.triangles) <= 3000
    err = _distance(_scene(truth), np.asarray(web.vertices))
    assert np.median(err) < 0.01


@pytest.mark.parametrize("points", [0, 50])
def test_too_small_cloud_warns_and_writes_nothing(tmp_path: Path, points: int) -> None:
    fused = tmp_path / "fused.ply"
    if points == 0:  # what stereo_fusion writes when nothing fused (Open3D refuses to write it)
        fused.write_bytes(
            b"ply\nformat binary_little_endian 1.0\nelement vertex 0\nproperty float x\n"
            b"property float y\nproperty float z\nend_header\n"
        )
    else:
        xyz = np.random.default_rng(1).uniform(-1, 1, (points, 3))
        _write_cloud(fused, xyz, np.tile([0, 0, 1.0], (points, 1)), None)
    mesh_ply, web = tmp_path / "mesh.ply", tmp_path / "web.glb"
    mesh_ply.write_text("stale")  # an older mesh must not survive beside a result that says "no mesh"
    res = build_mesh(fused, mesh_ply, web, MeshConfig(min_points=100))
    assert res.mesh_path is None and res.web_path is None and res.faces == 0
    assert len(res.warnings) == 1 and "fewer than 100" in res.warnings[0]
    assert not mesh_ply.exists() and not web.exists()


def test_cloud_of_one_repeated_point_is_not_meshed(tmp_path: Path) -> None:
    up = np.tile([0, 0, 1.0], (2000, 1))
    fused = _write_cloud(tmp_path / "fused.ply", np.full((2000, 3), 5.0), up, None)
    res = build_mesh(fused, tmp_path / "m.ply", tmp_path / "w.glb", MeshConfig(min_points=100))
    assert res.faces == 0 and "span" in res.warnings[0]  # Open3D's Poisson would segfault here


def test_mesh_empty_after_cleaning_warns(tmp_path: Path) -> None:
    rng = np.random.default_rng(2)
    xyz, nrm = _noisy_samples(_surface(arc_deg=60), 3000, 0.003, rng)
    fused = _write_cloud(tmp_path / "fused.ply", xyz, nrm, None)
    # every component is smaller than the absolute floor
    res = build_mesh(
        fused,
        tmp_path / "m.ply",
        tmp_path / "w.glb",
        MeshConfig(poisson_depth=6, min_points=100, min_component_area_m2=1e6),
    )
    assert res.mesh_path is None and res.faces == 0
    assert "empty after cleaning" in res.warnings[-1]
    assert not (tmp_path / "m.ply").exists() and not (tmp_path / "w.glb").exists()


def test_cloud_without_normals_gets_estimated_ones(tmp_path: Path) -> None:
    rng = np.random.default_rng(3)
    xyz, _ = _noisy_samples(_surface(arc_deg=90), 4000, 0.003, rng)
    fused = _write_cloud(tmp_path / "fused.ply", xyz, None, None)
    cfg = MeshConfig(poisson_depth=7, min_points=100)
    res = build_mesh(fused, tmp_path / "m.ply", tmp_path / "w.glb", cfg)
    assert any("normals" in w for w in res.warnings)
    err = _distance(_scene(_surface(arc_deg=90)), trimesh.load(res.mesh_path, process=False).vertices)
    assert res.faces > 1000 and np.median(err) < 0.01


def test_voxel_downsample_before_poisson(tmp_path: Path, meshed) -> None:
    truth, fused, _, _ = meshed
    cfg = dataclasses.replace(MESH_CFG, voxel_size_m=0.08)
    res = build_mesh(fused, tmp_path / "m.ply", tmp_path / "w.glb", cfg)
    assert res.stats["points_meshed"] < 0.5 * res.stats["points_in"]
    err = _distance(_scene(truth), trimesh.load(res.mesh_path, process=False).vertices)
    assert np.median(err) < 0.015


def test_missing_or_foreign_cloud_is_an_input_error(tmp_path: Path) -> None:
    with pytest.raises(InputFileError, match="not found"):
        build_mesh(tmp_path / "nope.ply", tmp_path / "m.ply", tmp_path / "w.glb", MeshConfig())
    (tmp_path / "x.ply").write_text("hello")
    with pytest.raises(InputFileError, match="not a PLY"):
        build_mesh(tmp_path / "x.ply", tmp_path / "m.ply", tmp_path / "w.glb", MeshConfig())


# --------------------------------------------------------------------------- fusion

W, H, F = 80, 60, 60.0


def _look_at(centre: np.ndarray, target: np.ndarray) -> np.ndarray:
    """world_from_cam rotation of an OpenCV camera at `centre` looking at `target`, image x horizontal."""
    z = (target - centre) / np.linalg.norm(target - centre)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(z, x), z], axis=1)


def _write_workspace(ws: Path, truth: trimesh.Trimesh, n_views: int = 8, scale: float = 1.0) -> list[str]:
    """A COLMAP dense workspace with exact geometric depth/normal maps of `truth` seen from an arc of views,
    the maps `scale` times the images' size.

    COLMAP fusion unprojects map entry (row, col) through full-size image point (col / scale, row / scale),
    so the rays are cast there. Images share sparse points (tie points sampled from the depth maps), from
    which COLMAP derives each image's fusion partners."""
    for sub in ("images", "sparse", "stereo/depth_maps", "stereo/normal_maps"):
        (ws / sub).mkdir(parents=True)
    scene = _scene(truth)
    w, h = round(W * scale), round(H * scale)
    cols, rows = np.meshgrid(np.arange(w) / scale, np.arange(h) / scale)
    ray_cam = np.stack([(cols - W / 2) / F, (rows - H / 2) / F, np.ones_like(cols)], -1)
    views = []
    for i in range(n_views):
        a = np.deg2rad(-50 + 100 * i / (n_views - 1))
        centre = np.array([9 * np.cos(a), 9 * np.sin(a), 3.5])
        world_from_cam = _look_at(centre, np.array([0.0, 0.0, 1.5]))
        rays = np.concatenate([np.broadcast_to(centre, ray_cam.shape), ray_cam @ world_from_cam.T], -1)
        hit = scene.cast_rays(o3d.core.Tensor(rays.reshape(-1, 6).astype(np.float32)))
        t = hit["t_hit"].numpy().reshape(h, w)  # ray_cam has z = 1, so t is the depth along +z_cam
        depth = np.where(np.isfinite(t), t, 0.0).astype(np.float32)
        n_cam = hit["primitive_normals"].numpy().reshape(h, w, 3) @ world_from_cam
        n_cam *= -np.sign(np.sum(n_cam * ray_cam, -1, keepdims=True) + 1e-12)  # COLMAP: towards the camera
        n_cam[depth == 0] = 0
        views.append((f"v{i:02d}.png", world_from_cam, centre, depth, n_cam.astype(np.float32)))
    tie = []
    for _, r, c, depth, _ in views:
        rr, cc = np.mgrid[1:h:4, 1:w:4]
        ok = depth[rr, cc] > 0
        tie.append(c + (ray_cam[rr, cc][ok] * depth[rr, cc][ok][:, None]) @ r.T)
    tie_xyz = np.concatenate(tie)
    keypoints: list[list[np.ndarray]] = [[] for _ in views]
    tracks: list[list[tuple[int, int]]] = [[] for _ in tie_xyz]
    for k, (_, r, c, depth, _) in enumerate(views):
        p = (tie_xyz - c) @ r
        uv = p[:, :2] / p[:, 2:] * F + [W / 2, H / 2]
        col, row = np.round(uv * scale).astype(int).T
        inside = (p[:, 2] > 0) & (col >= 0) & (col < w) & (row >= 0) & (row < h)
        for j in np.flatnonzero(inside):
            if abs(depth[row[j], col[j]] - p[j, 2]) < 0.02 * p[j, 2]:
                tracks[j].append((k + 1, len(keypoints[k])))
                keypoints[k].append(uv[j])
    rec = pycolmap.Reconstruction()
    rec.add_camera_with_trivial_rig(
        pycolmap.Camera(model="PINHOLE", width=W, height=H, params=[F, F, W / 2, H / 2], camera_id=1)
    )
    rng = np.random.default_rng(5)
    for k, (name, r, c, depth, n_cam) in enumerate(views):
        Image.fromarray(rng.integers(0, 255, (H, W, 3), dtype=np.uint8)).save(ws / "images" / name)
        lo, hi = float(depth[depth > 0].min()), float(depth.max())
        pycolmap.DepthMap.from_array(depth, lo, hi).write(ws / "stereo/depth_maps" / f"{name}.geometric.bin")
        planar = np.ascontiguousarray(n_cam.transpose(2, 0, 1)).reshape(h, w, 3)  # COLMAP's layout
        pycolmap.NormalMap.from_array(planar).write(ws / "stereo/normal_maps" / f"{name}.geometric.bin")
        image = pycolmap.Image(
            name=name, keypoints=np.array(keypoints[k], float).reshape(-1, 2), camera_id=1, image_id=k + 1
        )
        cam_from_world = pycolmap.Rigid3d(pycolmap.Rotation3d(Rotation.from_matrix(r.T).as_quat()), -r.T @ c)
        rec.add_image_with_trivial_frame(image, cam_from_world)
    for j, track in enumerate(tracks):
        if len(track) >= 2:
            rec.add_point3D(tie_xyz[j], pycolmap.Track([pycolmap.TrackElement(k, i) for k, i in track]))
    rec.write(ws / "sparse")
    names = [v[0] for v in views]
    (ws / "stereo" / "fusion.cfg").write_text("\n".join(names) + "\n")
    return names


@pytest.fixture(scope="module")
def workspace(tmp_path_factory: pytest.TempPathFactory):
    truth = _surface(arc_deg=200, plane_xy=(-8.0, 12.0, -10.0, 10.0))
    ws = tmp_path_factory.mktemp("ws") / "workspace"
    _write_workspace(ws, truth)
    return truth, ws


def test_fusion_of_exact_maps_lies_on_the_surface(workspace, tmp_path: Path) -> None:
    truth, ws = workspace
    out = tmp_path / "dense" / "fused.ply"
    res = fuse(ws, out, FusionConfig(min_num_pixels=3, num_threads=1))
    assert res.path == out and res.images == 8 and res.points > 1000
    assert sorted(p.name for p in out.parent.iterdir()) == ["fused.ply"]  # no temp or .vis left behind
    pcd = o3d.io.read_point_cloud(str(out))
    assert len(pcd.points) == res.points and pcd.has_normals() and pcd.has_colors()
    err = _distance(_scene(truth), np.asarray(pcd.points))
    assert np.median(err) < 1e-3 and np.percentile(err, 99) < 5e-3
    # both surfaces are there: the wall and the ground in front of it
    xyz = np.asarray(pcd.points)
    assert np.sum(xyz[:, 2] > 0.5) > 300 and np.sum(np.abs(xyz[:, 2]) < 1e-3) > 300
    # normals are unit vectors facing the cameras (outward on the wall)
    n = np.asarray(pcd.normals)
    wall = xyz[:, 2] > 0.5
    radial = xyz[wall, :2] / np.linalg.norm(xyz[wall, :2], axis=1, keepdims=True)
    assert np.median(np.sum(n[wall, :2] * radial, axis=1)) > 0.95


def test_fusion_preloads_what_fits_else_caches(workspace, tmp_path: Path) -> None:
    """A workspace within cache_size_gb is preloaded (COLMAP fuses it multi-threaded); a larger one goes
    through the single-threaded LRU cache. Both fuse the same surface."""
    truth, ws = workspace
    held = fuse(ws, tmp_path / "held.ply", FusionConfig(min_num_pixels=3, num_threads=2))
    cached = fuse(ws, tmp_path / "cached.ply", FusionConfig(min_num_pixels=3, cache_size_gb=1e-6))
    assert held.preloaded and not cached.preloaded
    # 8 views of 3 float32 normal + 1 depth channels and RGB images
    assert 0 < held.workspace_gb == cached.workspace_gb < 0.1
    assert abs(held.points - cached.points) <= 0.02 * cached.points  # threads race on shared pixels
    for res in (held, cached):
        err = _distance(_scene(truth), np.asarray(o3d.io.read_point_cloud(str(res.path)).points))
        assert np.median(err) < 1e-3 and np.percentile(err, 99) < 5e-3


def test_fusion_of_half_size_maps(tmp_path: Path) -> None:
    truth = _surface(arc_deg=200, plane_xy=(-8.0, 12.0, -10.0, 10.0))
    _write_workspace(tmp_path / "ws", truth, scale=0.5)
    res = fuse(tmp_path / "ws", tmp_path / "fused.ply", FusionConfig(min_num_pixels=3))
    assert res.points > 200
    err = _distance(_scene(truth), np.asarray(o3d.io.read_point_cloud(str(res.path)).points))
    assert np.median(err) < 1e-3 and np.percentile(err, 99) < 5e-3


def test_fusion_needs_agreeing_views(workspace, tmp_path: Path) -> None:
    _, ws = workspace
    out = tmp_path / "fused.ply"
    out.write_text("stale")
    res = fuse(ws, out, FusionConfig(min_num_pixels=100, max_num_pixels=1000))  # more views than exist
    assert res.points == 0 and res.path is None and not out.exists()
    assert list(tmp_path.iterdir()) == []


def test_fused_workspace_meshes(workspace, tmp_path: Path) -> None:
    truth, ws = workspace
    fused = fuse(ws, tmp_path / "fused.ply", FusionConfig(min_num_pixels=3))
    cfg = MeshConfig(poisson_depth=7, min_points=500)
    res = build_mesh(fused.path, tmp_path / "m.ply", tmp_path / "w.glb", cfg)
    assert res.faces > 500
    err = _distance(_scene(truth), trimesh.load(res.mesh_path, process=False).vertices)
    assert np.median(err) < 0.02


def _copy(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    return dst


def test_bad_workspaces_are_input_errors(workspace, tmp_path: Path) -> None:
    _, ws = workspace
    out = tmp_path / "fused.ply"
    with pytest.raises(InputFileError, match="not found"):
        fuse(tmp_path / "none", out, FusionConfig())

    a = _copy(ws, tmp_path / "a")
    (a / "stereo" / "fusion.cfg").unlink()
    with pytest.raises(InputFileError, match=r"fusion\.cfg: missing"):
        fuse(a, out, FusionConfig())
    (a / "stereo" / "fusion.cfg").write_text("\n")
    with pytest.raises(InputFileError, match="lists no images"):
        fuse(a, out, FusionConfig())

    b = _copy(ws, tmp_path / "b")
    (b / "stereo" / "depth_maps" / "v03.png.geometric.bin").unlink()
    with pytest.raises(InputFileError, match=r"v03\.png\.geometric\.bin: missing"):
        fuse(b, out, FusionConfig())

    c = _copy(ws, tmp_path / "c")
    m = c / "stereo" / "normal_maps" / "v02.png.geometric.bin"
    m.write_bytes(m.read_bytes()[:-100])
    with pytest.raises(InputFileError, match=r"v02\.png\.geometric\.bin: damaged"):
        fuse(c, out, FusionConfig())

    d = _copy(ws, tmp_path / "d")
    rec = pycolmap.Reconstruction(d / "sparse")
    for pid in list(rec.points3D):
        rec.delete_point3D(pid)
    rec.write(d / "sparse")
    with pytest.raises(InputFileError, match="no 3D points"):
        fuse(d, out, FusionConfig())
    assert not out.exists()
