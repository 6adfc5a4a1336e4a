"""Ground-truth depth and normal maps (the dense stage's ceiling): the exact simulated structure
surface (`ingest/structure.ply`) ray-cast from the TRUE camera poses (`ingest/truth.json`), written in the
COLMAP dense workspace format the dense stage uses, so that the same fusion and meshing fed with perfect
depth show what the rest of the pipeline can reach.

Conventions:
- Site frame (z up, metres); camera frame OpenCV (x right, y down, z forward); depth is metres along +z_cam.
- Pixel coordinates. The workspace camera is COLMAP's (principal point in the +0.5 pixel-centre
  convention of SfM). COLMAP's MVS, however, treats map pixel (row r, column c) as image point (c, r)
  with no +0.5: fusion back-projects it as inv(P)·(c·d, r·d, d) (src/colmap/mvs/fusion.cc, StereoFusion::
  Fuse). The truth maps are cast through exactly those rays, so fusion puts every pixel back on the true
  surface. (A map holding the depth at pixel centres — OpenCV's convention, e.g. SGBM on the
  undistorted images — is back-projected half a pixel off: an error of half a pixel times the depth
  gradient, large on surfaces seen obliquely such as the foundation's top. Measured on the sample run:
  ceiling points on the foundation top 1.9 cm high with pixel-centre maps.)
- Normals are unit vectors in the camera frame, oriented towards the camera (n · ray < 0, as COLMAP's
  PatchMatch writes them); pixels that miss the structure (ground, sky: not part of the truth) have
  depth 0 and normal 0, which fusion skips.
- Maps are written with the dense stage's writers (recon.depth: atomic, COLMAP's planar normal layout).

Pose consistency. The maps are rendered from the true poses, and fusion back-projects them with the
poses of the workspace's sparse model. In the dense stage's own workspace those are the SfM poses
(centres ~4 cm from the truth on the sample run), which would smear perfect depth by the SfM error. The
ceiling therefore uses its own workspace built by `build_truth_workspace`: the SfM model with every pose
replaced by the true one (and the cameras by the frames' true intrinsics), its tracks kept because fusion
picks each image's neighbours from shared 3-D points, the run's images. `write_truth_maps` always
renders from the true poses; on a workspace with other poses the maps are exact but fusion is not.
"""

from __future__ import annotations

import os
import shutil
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np
import pycolmap
import trimesh
from numpy.typing import NDArray

from aerial_common.errors import InputFileError, UserError
from aerial_common.run.atomic import atomic_write_text, replace_dir
from aerial_common.run.frames import FrameRecord, image_name
from aerial_common.run.layout import RunLayout
from recon.colmap import camera_from_opencv
from recon.depth import depth_map_path, normal_map_path, write_depth_map, write_normal_map

F32 = NDArray[np.float32]
F64 = NDArray[np.float64]


def structure_scene(mesh: trimesh.Trimesh):  # open3d type, imported lazily
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor(np.ascontiguousarray(mesh.vertices, dtype=np.float32)),
        o3d.core.Tensor(np.ascontiguousarray(mesh.faces, dtype=np.uint32)),
    )
    return scene


def render_truth_depth(
    scene: object,
    K_colmap: F64,
    width: int,
    height: int,
    world_from_cam: F64,
    nthreads: int = 0,
    pixel_offset: float = 0.0,
) -> tuple[F32, F32]:
    """Depth (H, W) along +z_cam, metres (0: no structure), and unit normals (H, W, 3) in the camera
    frame facing the camera, for a pinhole camera with COLMAP-convention intrinsics `K_colmap`.

    Map pixel (row r, column c) is cast through image point (c + pixel_offset, r + pixel_offset) of
    `K_colmap`. The default 0 is what COLMAP's MVS does (fusion back-projects a map pixel as
    inv(P)·(c·d, r·d, d): no +0.5), so fusion puts every pixel of these maps back on the surface;
    0.5 would be the pixel centres of COLMAP's SfM convention."""
    import open3d as o3d

    Kinv = np.linalg.inv(np.asarray(K_colmap, dtype=float))
    cols, rows = np.meshgrid(
        np.arange(width, dtype=np.float64) + pixel_offset, np.arange(height, dtype=np.float64) + pixel_offset
    )
    # K^-1 (u, v, 1): the z component is 1, so the hit parameter t is the depth along +z_cam.
    d_cam = np.stack(
        [
            Kinv[0, 0] * cols + Kinv[0, 1] * rows + Kinv[0, 2],
            Kinv[1, 1] * rows + Kinv[1, 2],
            np.ones_like(cols),
        ],
        axis=-1,
    ).reshape(-1, 3)
    R = np.asarray(world_from_cam[:3, :3], dtype=float)
    c = np.asarray(world_from_cam[:3, 3], dtype=float)
    d_world = d_cam @ R.T
    rays = np.empty((d_world.shape[0], 6), dtype=np.float32)
    rays[:, :3] = c
    rays[:, 3:] = d_world
    hit = scene.cast_rays(o3d.core.Tensor(rays), nthreads=nthreads)  # type: ignore[attr-defined]
    t = hit["t_hit"].numpy()
    n_world = hit["primitive_normals"].numpy()
    valid = np.isfinite(t)
    n_cam = (n_world.astype(np.float64) @ R).astype(np.float32)  # R^T n, row-wise
    # Face the camera: the ray direction in the camera frame is d_cam.
    facing = np.einsum("ij,ij->i", n_cam, d_cam.astype(np.float32)) > 0
    n_cam[facing] *= -1.0
    n_cam /= np.maximum(np.linalg.norm(n_cam, axis=1, keepdims=True), 1e-12)
    depth = np.where(valid, t, 0.0).astype(np.float32).reshape(height, width)
    normals = np.where(valid[:, None], n_cam, 0.0).astype(np.float32).reshape(height, width, 3)
    return depth, normals


def write_maps(workspace: Path, name: str, depth: F32, normals: F32) -> None:
    """One image's geometric depth and normal maps, with the dense stage's own writers (atomic; COLMAP's
    planar normal layout)."""
    write_depth_map(depth_map_path(workspace, name, "geometric"), depth)
    write_normal_map(normal_map_path(workspace, name, "geometric"), normals)


def _truth_poses(layout: RunLayout) -> dict[str, F64]:
    if not layout.truth_json.is_file():
        raise InputFileError(f"{layout.truth_json}: missing (the log carried no ground truth)")
    doc = layout.read_json(layout.truth_json)
    poses = doc.get("world_from_cam") if isinstance(doc, dict) else None
    if not isinstance(poses, dict):
        raise InputFileError(f"{layout.truth_json}: no 'world_from_cam' table of true poses")
    return {k: np.asarray(v, dtype=float) for k, v in poses.items()}


def _load_structure(layout: RunLayout) -> trimesh.Trimesh:
    path = layout.structure_ply
    if not path.is_file():
        raise InputFileError(f"{path}: missing (the log carried no structure model)")
    mesh = trimesh.load(path, process=False, force="mesh")
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise InputFileError(f"{path}: no triangles in the structure mesh")
    return mesh


def write_truth_maps(layout: RunLayout, workspace: Path, frames: Sequence[FrameRecord]) -> int:
    """Render and write the ground-truth geometric depth / normal maps of every image of the workspace's
    sparse model that is one of `frames` and has a true pose, plus stereo/fusion.cfg listing them.
    Returns the number of images with maps. Raises InputFileError when the truth or the workspace model is
    missing."""
    workspace = Path(workspace)
    sparse = workspace / "sparse"
    if not (sparse / "images.bin").is_file() and not (sparse / "images.txt").is_file():
        raise InputFileError(f"{sparse}: no COLMAP model in the dense workspace")
    rec = pycolmap.Reconstruction(sparse)
    truth = _truth_poses(layout)
    scene = structure_scene(_load_structure(layout))
    by_name = {image_name(f): f for f in frames}
    written: list[str] = []
    for image in sorted(rec.images.values(), key=lambda im: im.name):
        frame = by_name.get(image.name)
        if frame is None or frame.frame_id not in truth:
            continue
        cam = rec.cameras[image.camera_id]
        if cam.model.name not in ("PINHOLE", "SIMPLE_PINHOLE"):
            raise UserError(f"{sparse}: camera {image.camera_id} is {cam.model.name}, not undistorted")
        K = np.asarray(cam.calibration_matrix(), dtype=float)
        depth, normals = render_truth_depth(scene, K, int(cam.width), int(cam.height), truth[frame.frame_id])
        if not np.any(depth > 0):
            continue
        write_maps(workspace, image.name, depth, normals)
        written.append(image.name)
    atomic_write_text(workspace / "stereo" / "fusion.cfg", "".join(f"{n}\n" for n in written))
    return len(written)


def truth_posed_model(
    layout: RunLayout, frames: Sequence[FrameRecord]
) -> tuple[pycolmap.Reconstruction, dict[str, FrameRecord]]:
    """The run's SfM model (`layout.model_dir`) with every pose replaced by the TRUE one and the cameras
    made pinhole with the frames' own (true) intrinsics, its tracks kept (COLMAP's fusion picks each
    image's neighbours from the 3-D points they share, and the dense stage its neighbour views), the
    images that are not registered `frames` with a true pose and calibration deregistered. Returns the
    model and its registered images' frames by image name. Raises InputFileError / UserError when the
    truth or the model is missing or fewer than two images are left."""
    truth = _truth_poses(layout)
    if not (layout.model_dir / "images.bin").is_file():
        raise InputFileError(f"{layout.model_dir}: no SfM model (run the sfm stage first)")
    rec = pycolmap.Reconstruction(layout.model_dir)
    usable = {
        image_name(f): f
        for f in frames
        if f.status == "registered" and f.frame_id in truth and f.K is not None
    }
    kept = [im for im in rec.images.values() if im.has_pose and im.name in usable]
    if len(kept) < 2:
        raise UserError(
            f"{layout.model_dir}: fewer than 2 registered images with a true pose and calibration"
        )
    keep_ids = {im.image_id for im in kept}
    for im in list(rec.images.values()):
        if im.has_pose and im.image_id not in keep_ids:
            rec.deregister_frame(im.frame_id)
    for im in kept:
        f = usable[im.name]
        spec = camera_from_opencv(np.asarray(f.K), np.zeros(4), f.width, f.height)
        cam = rec.camera(im.camera_id)
        if (int(cam.width), int(cam.height)) != (f.width, f.height):
            raise UserError(f"{layout.model_dir}: camera {im.camera_id} size differs from frame {f.frame_id}")
        # Cameras are shared by frames of one calibration; the frames' K are the simulator's exact ones.
        cam.model = spec.model
        cam.params = list(spec.params)
        rec.frame(im.frame_id).set_cam_from_world(
            im.camera_id, pycolmap.Rigid3d(np.linalg.inv(truth[f.frame_id])[:3, :])
        )
    return rec, {im.name: usable[im.name] for im in kept}


def build_truth_workspace(
    layout: RunLayout, workspace: Path, frames: Sequence[FrameRecord], image_dir: Path | None = None
) -> int:
    """A dense workspace for the ceiling: sparse/ is `truth_posed_model` (the SfM model with the true
    poses and intrinsics), images/ the run's images (`image_dir`, default the run's original images;
    undistorted with OpenCV when a frame has distortion). Replaces `workspace` as a whole (built beside
    it, renamed). Returns the number of images kept."""
    workspace = Path(workspace)
    image_dir = layout.images_dir if image_dir is None else Path(image_dir)
    rec, kept = truth_posed_model(layout, frames)
    tmp = workspace.with_name(f".{workspace.name}.tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    (tmp / "sparse").mkdir(parents=True)
    (tmp / "stereo" / "depth_maps").mkdir(parents=True)
    (tmp / "stereo" / "normal_maps").mkdir(parents=True)
    for name, f in kept.items():
        src = image_dir / name
        if not src.is_file():
            raise InputFileError(f"{src}: image of frame {f.frame_id} missing")
        dst = tmp / "images" / name
        dst.parent.mkdir(parents=True, exist_ok=True)
        if np.any(f.dist):
            img = cv2.imread(str(src), cv2.IMREAD_UNCHANGED)
            if img is None:
                raise InputFileError(f"{src}: not a readable image")
            cv2.imwrite(str(dst), cv2.undistort(img, np.asarray(f.K), np.asarray(f.dist)))
        else:
            try:
                os.link(src, dst)
            except OSError:
                shutil.copyfile(src, dst)
    rec.write(tmp / "sparse")
    replace_dir(tmp, workspace)
    return len(kept)
