"""recon.truth_depth: ground-truth depth / normal maps from the true poses, in the workspace format."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pycolmap
import pytest
import trimesh

from aerial_common.errors import InputFileError
from aerial_common.frames import look_at
from aerial_common.run.frames import FrameRecord
from aerial_common.run.layout import RunLayout
from recon import truth_depth as td
from recon.colmap import camera_from_opencv
from recon.depth import depth_map_path, normal_map_path, read_colmap_array

W, H = 96, 72
K_CV = np.array([[80.0, 0.0, (W - 1) / 2.0 + 1.3], [0.0, 82.0, (H - 1) / 2.0 - 0.7], [0.0, 0.0, 1.0]])


def _k_colmap() -> np.ndarray:
    spec = camera_from_opencv(K_CV, np.zeros(4), W, H)
    fx, fy, cx, cy = spec.params
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def _pose(eye, target) -> np.ndarray:
    return look_at(np.asarray(eye, dtype=float), np.asarray(target, dtype=float)).matrix()


def test_depth_of_a_tilted_plane_follows_colmap_mvs_pixels() -> None:
    """Map pixel (r, c) is COLMAP image point (c, r) — OpenCV point (c − 0.5, r − 0.5) — as COLMAP's
    fusion back-projects it; pixel_offset 0.5 gives OpenCV's pixel centres. On a steep plane a half-pixel
    slip is a relative depth error of ~1e-3."""
    n = np.array([1.0, 0.0, 1.0]) / np.sqrt(2.0)
    d0 = 6.0
    u_axis = np.cross(n, [0.0, 1.0, 0.0])
    v_axis = np.array([0.0, 1.0, 0.0])
    corners = [d0 * n + 50 * (a * u_axis + b * v_axis) for a, b in ((-1, -1), (1, -1), (1, 1), (-1, 1))]
    plane = trimesh.Trimesh(np.array(corners), [[0, 1, 2], [0, 2, 3]], process=False)
    scene = td.structure_scene(plane)
    pose = _pose([0.0, 0.0, 0.0], [1.0, 0.3, 0.2])
    cols, rows = np.meshgrid(np.arange(W), np.arange(H))
    for offset, shift in ((0.0, -0.5), (0.5, 0.0)):
        depth, normals = td.render_truth_depth(scene, _k_colmap(), W, H, pose, pixel_offset=offset)
        pix = np.stack([cols + shift, rows + shift, np.ones_like(cols)], axis=-1)
        d_cam = pix @ np.linalg.inv(K_CV).T
        expected = d0 / (d_cam @ (pose[:3, :3].T @ n))  # n · (s · R d) = d0, camera at the origin
        assert np.all(depth > 0)
        np.testing.assert_allclose(depth, expected, rtol=2e-6)
    n_cam = pose[:3, :3].T @ n
    n_cam = -n_cam if n_cam[2] > 0 else n_cam  # facing the camera
    np.testing.assert_allclose(normals.reshape(-1, 3), np.broadcast_to(n_cam, (W * H, 3)), atol=1e-5)


def _structure() -> trimesh.Trimesh:
    box = trimesh.creation.box(extents=[2.0, 2.0, 3.0])
    box.apply_translation([13.0, 1.5, 1.5])
    cyl = trimesh.creation.cylinder(radius=0.6, height=4.0, sections=48)
    cyl.apply_translation([13.0, 1.5, 5.0])
    return trimesh.util.concatenate([box, cyl])


def _run(tmp_path) -> tuple[RunLayout, list[FrameRecord], dict[str, np.ndarray]]:
    """A run with a structure, true poses, images and an SfM model whose poses are off by centimetres."""
    layout = RunLayout(tmp_path / "run")
    layout.structure_ply.parent.mkdir(parents=True)
    _structure().export(layout.structure_ply)
    rng = np.random.default_rng(3)
    frames, truth = [], {}
    for k, (ang, z) in enumerate(((0.0, 2.0), (0.5, 2.5), (1.0, 3.0))):
        eye = np.array([13.0 + 6.0 * np.cos(ang), 1.5 + 6.0 * np.sin(ang), z])
        pose = _pose(eye, [13.0, 1.5, 2.5])
        fid = f"agent1/{k:06d}"
        truth[fid] = pose
        img = layout.images_dir / f"{fid}.png"
        img.parent.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(img), rng.integers(0, 255, (H, W, 3), dtype=np.uint8))
        sfm_pose = pose.copy()
        sfm_pose[:3, 3] += rng.normal(0.0, 0.04, 3)
        frames.append(
            FrameRecord(
                fid,
                "agent1",
                float(k),
                f"{fid}.png",
                W,
                H,
                K_CV,
                np.zeros(4),
                pose,
                None,
                "registered",
                sfm_pose,
            )
        )
    layout.truth_json.write_text(json.dumps({"world_from_cam": {k: v.tolist() for k, v in truth.items()}}))
    rec = pycolmap.Reconstruction()
    spec = camera_from_opencv(K_CV, np.zeros(4), W, H)
    cam = pycolmap.Camera(model=spec.model, width=W, height=H, params=list(spec.params))
    cam.camera_id = 1
    rec.add_camera_with_trivial_rig(cam)
    # Sparse points seen by every image: COLMAP's fusion picks an image's neighbours from shared points.
    xyz = np.array([[13.0 + dx, 1.5 + dy, z] for dx, dy in ((1.0, 0.0), (0.7, 0.7)) for z in (1.0, 2.0, 2.8)])
    for k, f in enumerate(frames, start=1):
        cam_from_world = np.linalg.inv(f.world_from_cam_refined)
        pc = xyz @ cam_from_world[:3, :3].T + cam_from_world[:3, 3]
        uv = pc[:, :2] / pc[:, 2:] * [K_CV[0, 0], K_CV[1, 1]] + [K_CV[0, 2] + 0.5, K_CV[1, 2] + 0.5]
        im = pycolmap.Image(name=f.image_path, keypoints=uv, camera_id=1, image_id=k)
        rec.add_image_with_trivial_frame(im, pycolmap.Rigid3d(cam_from_world[:3, :]))
    for j, p in enumerate(xyz):
        track = pycolmap.Track()
        for k in range(1, len(frames) + 1):
            track.add_element(k, j)
        rec.add_point3D(p, track)
    layout.model_dir.mkdir(parents=True)
    rec.write(layout.model_dir)
    return layout, frames, truth


def test_truth_maps_round_trip(tmp_path) -> None:
    layout, frames, truth = _run(tmp_path)
    ws = tmp_path / "ceiling" / "workspace"
    assert td.build_truth_workspace(layout, ws, frames) == 3
    model = pycolmap.Reconstruction(ws / "sparse")
    for im in model.images.values():
        world_from_cam = np.eye(4)
        world_from_cam[:3, :] = im.cam_from_world().inverse().matrix()
        np.testing.assert_allclose(world_from_cam, truth[im.name.removesuffix(".png")], atol=1e-9)
        assert (ws / "images" / im.name).is_file()
    assert td.write_truth_maps(layout, ws, frames) == 3
    listed = (ws / "stereo" / "fusion.cfg").read_text().split()
    assert sorted(listed) == sorted(f.image_path for f in frames)

    scene = td.structure_scene(_structure())
    import open3d as o3d

    Kc = _k_colmap()
    for f in frames:
        depth = read_colmap_array(depth_map_path(ws, f.image_path, "geometric"))[..., 0]
        normals = read_colmap_array(normal_map_path(ws, f.image_path, "geometric"))  # planar on disk
        valid = depth > 0
        assert valid.mean() > 0.2
        rows, cols = np.nonzero(valid)
        rays = (
            np.stack([cols, rows, np.ones_like(cols, dtype=float)], axis=-1)
            @ np.linalg.inv(Kc).T  # as fusion does
        )
        pose = truth[f.frame_id]
        pts = (rays * depth[valid][:, None]) @ pose[:3, :3].T + pose[:3, 3]
        dist = scene.compute_distance(o3d.core.Tensor(pts.astype(np.float32))).numpy()
        assert dist.max() < 1e-3  # back-projected with the true pose: on the surface
        n = normals[valid]
        np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-5)
        assert np.all(np.einsum("ij,ij->i", n, rays) < 0)  # facing the camera
        # Against the surface normal at the point (closest triangle), in the camera frame.
        q = scene.compute_closest_points(o3d.core.Tensor(pts.astype(np.float32)))
        n_true = q["primitive_normals"].numpy() @ pose[:3, :3]
        assert np.all(np.abs(np.einsum("ij,ij->i", n, n_true)) > 0.999)


def test_missing_truth_is_reported(tmp_path) -> None:
    layout, frames, _ = _run(tmp_path)
    ws = tmp_path / "ws"
    td.build_truth_workspace(layout, ws, frames)
    layout.truth_json.unlink()
    with pytest.raises(InputFileError, match="truth.json"):
        td.write_truth_maps(layout, ws, frames)
    with pytest.raises(InputFileError, match="no COLMAP model"):
        td.write_truth_maps(layout, tmp_path / "nowhere", frames)


def test_fusion_of_truth_maps_lands_on_the_surface(tmp_path) -> None:
    """The property the ceiling needs: COLMAP's fusion of these maps puts its points on the true surface."""
    import open3d as o3d

    layout, frames, _ = _run(tmp_path)
    ws = tmp_path / "ws"
    td.build_truth_workspace(layout, ws, frames)
    td.write_truth_maps(layout, ws, frames)
    opts = pycolmap.StereoFusionOptions(num_threads=1, min_num_pixels=2)
    out = tmp_path / "fused.ply"
    rec = pycolmap.stereo_fusion(out, ws, input_type="geometric", options=opts, output_type="ply")
    assert rec.num_points3D() > 500
    pts = np.asarray(o3d.io.read_point_cloud(str(out)).points)
    dist = td.structure_scene(_structure()).compute_distance(o3d.core.Tensor(pts.astype(np.float32))).numpy()
    assert np.percentile(dist, 99) < 1e-3
