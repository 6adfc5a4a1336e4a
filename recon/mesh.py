"""Dense fusion and surface meshing: depth maps -> fused cloud -> cleaned mesh -> browser mesh.

`fuse` runs COLMAP's stereo fusion (pycolmap.stereo_fusion, CPU) over a COLMAP dense workspace whose
geometric depth/normal maps were written by recon.depth (or recon.truth_depth, or PatchMatch with CUDA):

    <workspace>/images/<name>   <workspace>/sparse/{cameras,images,points3D}.bin
    <workspace>/stereo/{depth_maps,normal_maps}/<name>.geometric.bin   <workspace>/stereo/fusion.cfg

COLMAP picks each image's fusion partners from the sparse points the images share, so the workspace's
sparse model must keep its 3D points. Fusion unprojects the map entry at (row, col) through the COLMAP
camera at image point (col, row) — no +0.5 — so a depth map must hold, at (row, col), the depth of the ray
through COLMAP image point (col, row) (OpenCV pixel (col - 0.5, row - 0.5)). A map smaller than its image
(scale s = map width / image width) is unprojected with K scaled by s (fx, cx, fy, cy times s): its entry
(row, col) is the ray through the full-size COLMAP image point (col / s, row / s).

`build_mesh` turns the fused cloud into a surface with Open3D's screened Poisson reconstruction and cleans
it: vertices of low Poisson density (extrapolated surface), vertices farther than `max_distance_m` from
every input point (Poisson closes the surface and invents far sheets), and small connected components
(floating noise) are removed. Vertex colours come from the nearest input point. A copy decimated to at
most `web_max_faces` triangles is written as binary glTF (GLB) for the browser.

Frames and units: everything is in the site frame (x east-ish, y, z up), metres, as the workspace's
sparse model. The GLB keeps site coordinates unchanged (glTF viewers assume +y up: a viewer must rotate it
to z-up itself); the scene's `extras` record {"frame": "site", "up": "+z", "units": "m"}.

Every file is written under a temporary name in its final directory and renamed. A result with nothing
to write (0 fused points, too few points to mesh, a mesh empty after cleaning) writes no file and removes
an older file at that path, so the run directory never shows stale output beside a fresh report.
"""

from __future__ import annotations

import contextlib
import math
import struct
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from aerial_common.config import spec
from aerial_common.errors import InputFileError
from aerial_common.run.atomic import atomic_path, atomic_write_bytes

__all__ = ["FusionConfig", "MeshConfig", "FusionResult", "MeshResult", "fuse", "build_mesh"]

F64 = NDArray[np.float64]


# --------------------------------------------------------------------------- configuration


@dataclass(frozen=True)
class FusionConfig:
    """COLMAP stereo fusion (pycolmap.StereoFusionOptions); defaults are COLMAP's unless noted."""

    min_num_pixels: int = spec(5, lo=1, hi=100, doc="pixels (over all views) that must agree for a point")
    max_num_pixels: int = spec(10000, lo=1, hi=1_000_000, doc="pixels merged into one point at most")
    max_traversal_depth: int = spec(100, lo=1, hi=10000, doc="depth of the consistency-graph traversal")
    max_reproj_error_px: float = spec(2.0, lo=0.01, hi=50.0, doc="reprojection error to join a point, px")
    max_depth_error: float = spec(0.01, lo=1e-5, hi=1.0, doc="relative depth difference to join a point")
    max_normal_error_deg: float = spec(10.0, lo=0.1, hi=180.0, doc="normal angle to join a point, degrees")
    check_num_images: int = spec(50, lo=1, hi=10000, doc="overlapping images checked per reference pixel")
    max_image_size: int = spec(-1, lo=-1, hi=100000, doc="fuse maps downscaled to this size, px (-1: full)")
    cache_size_gb: float = spec(
        2.0,
        lo=0.0,
        hi=256.0,
        doc="memory for the maps and images, GB: a workspace that fits is preloaded and fused on "
        "num_threads; a larger one goes through an LRU cache of this size on 1 thread (COLMAP's cached "
        "fusion is single-threaded) (0: always preload)",
    )
    bounding_box_m: tuple[float, ...] | None = spec(
        None, doc="keep points inside (xmin, ymin, zmin, xmax, ymax, zmax), site frame, m (None: all)"
    )
    num_threads: int = spec(-1, lo=-1, hi=256, doc="threads (-1: all cores)")

    def validate(self) -> None:
        if self.max_num_pixels < self.min_num_pixels:
            raise ValueError("max_num_pixels must be >= min_num_pixels")
        if self.bounding_box_m is not None:
            box = self.bounding_box_m
            if len(box) != 6 or not all(math.isfinite(v) for v in box):
                raise ValueError("bounding_box_m must be 6 finite numbers (min xyz, then max xyz)")
            if not all(box[i] < box[i + 3] for i in range(3)):
                raise ValueError("bounding_box_m: each minimum must be below its maximum")


@dataclass(frozen=True)
class MeshConfig:
    """Screened Poisson reconstruction (Open3D), its cleaning and the decimated browser copy."""

    poisson_depth: int = spec(10, lo=5, hi=13, doc="octree depth of the Poisson solve (cell = extent/2^d)")
    poisson_scale: float = spec(1.1, lo=1.0, hi=2.0, doc="octree cube size relative to the cloud's extent")
    linear_fit: bool = spec(False, doc="Poisson iso-surface by linear interpolation of the implicit function")
    voxel_size_m: float = spec(
        0.0, lo=0.0, hi=1.0, doc="average the cloud on this voxel grid before Poisson, m (0: off)"
    )
    min_points: int = spec(1000, lo=100, hi=100_000_000, doc="fewer usable points: no mesh, a warning")
    normal_neighbours: int = spec(20, lo=3, hi=200, doc="k for normals when the cloud has none")
    density_trim_quantile: float = spec(
        0.005, lo=0.0, hi=0.9, doc="remove vertices below this quantile of Poisson density (0: off)"
    )
    max_distance_m: float = spec(
        0.10,
        lo=0.0,
        hi=100.0,
        doc="remove vertices farther than this from every input point (floor: 2 point spacings), m (0: off)",
    )
    min_component_area_m2: float = spec(
        0.25, lo=0.0, hi=1e6, doc="remove connected components of smaller surface area, m² (0: off)"
    )
    min_component_fraction: float = spec(
        0.0, lo=0.0, hi=0.5, doc="... or with fewer faces than this share of the largest component (0: off)"
    )
    web_max_faces: int = spec(200_000, lo=100, hi=50_000_000, doc="face budget of the browser copy (GLB)")
    web_simplify: Literal["clustering", "quadric"] = spec(
        "clustering",
        choices=("clustering", "quadric"),
        doc="browser copy by vertex clustering (fast) or quadric decimation (keeps edges, ~10x slower)",
    )
    num_threads: int = spec(-1, lo=-1, hi=256, doc="threads for the Poisson solve (-1: all cores)")


# --------------------------------------------------------------------------- results


@dataclass(frozen=True)
class FusionResult:
    points: int
    seconds: float
    path: Path | None
    images: int = 0  # images listed in stereo/fusion.cfg
    workspace_gb: float = 0.0  # what the maps and images take in memory
    preloaded: bool = False  # all held in memory and fused multi-threaded (else the 1-thread LRU cache)


@dataclass(frozen=True)
class MeshResult:
    vertices: int
    faces: int
    web_faces: int
    seconds: float
    mesh_path: Path | None
    web_path: Path | None
    warnings: list[str] = field(default_factory=list)
    # points_in, points_meshed, poisson_cell_m, poisson_faces, faces_after_density, faces_after_distance,
    # faces_after_components, components_removed, web_bytes, and seconds per step (read_s, poisson_s, ...)
    stats: dict[str, float] = field(default_factory=dict)


# --------------------------------------------------------------------------- fusion


def fuse(workspace: Path, out_ply: Path, cfg: FusionConfig) -> FusionResult:
    """Fuse the workspace's geometric depth/normal maps into `out_ply` (binary PLY: x y z, normals, RGB).

    Raises InputFileError (naming the path) for a workspace without stereo/fusion.cfg, with no images in
    it, a listed image whose map or image file is missing or damaged, or a sparse model with no 3D points.
    0 fused points: no file (an older `out_ply` is removed) and `points == 0`. COLMAP logs through glog
    to stderr; wrap the call in recon.colmap.colmap_log to send that to the run's log.

    Memory and threads: COLMAP fuses on `num_threads` only with every map and image preloaded; its LRU
    cache (`use_cache`) runs on one thread. A workspace that fits in `cache_size_gb` would end up whole in
    the cache anyway, so it is preloaded (the same memory, 2.3x faster on the 235-view sample with
    2 cores); a larger one goes through the cache, keeping memory bounded by `cache_size_gb`. Threads
    race on shared pixels, so a multi-threaded fusion varies by a few points from run to run.
    """
    t0 = time.perf_counter()
    workspace, out_ply = Path(workspace), Path(out_ply)
    names = _check_workspace(workspace)
    need_gb = workspace_gb(workspace, names)
    preload = not 0 < cfg.cache_size_gb < need_gb
    with atomic_path(out_ply, suffix=".tmp.ply") as tmp:
        vis = Path(f"{tmp}.vis")  # stereo_fusion writes point->image visibility beside the PLY; not used here
        try:
            points = _stereo_fusion(workspace, tmp, cfg, use_cache=not preload)
        finally:
            vis.unlink(missing_ok=True)
        if points == 0:  # nothing to publish: no fused.ply rather than an empty one
            tmp.unlink(missing_ok=True)
            out_ply.unlink(missing_ok=True)
    return FusionResult(
        points=points,
        seconds=time.perf_counter() - t0,
        path=out_ply if points > 0 else None,
        images=len(names),
        workspace_gb=need_gb,
        preloaded=preload,
    )


def workspace_gb(workspace: Path, names: list[str]) -> float:
    """Memory COLMAP's fusion needs to hold the listed images' maps and RGB bitmaps, GB (its Workspace
    keeps float32 depth and normal maps and 8-bit RGB images)."""
    from PIL import Image

    total = 0
    for name in names:
        for kind in ("depth_maps", "normal_maps"):
            total += (Path(workspace) / "stereo" / kind / f"{name}.geometric.bin").stat().st_size
        try:
            with Image.open(Path(workspace) / "images" / name) as im:  # reads the header only
                total += 3 * im.width * im.height
        except OSError as exc:
            raise InputFileError(f"{Path(workspace) / 'images' / name}: unreadable image ({exc})") from None
    return total / 1e9


def _stereo_fusion(workspace: Path, out_tmp: Path, cfg: FusionConfig, use_cache: bool) -> int:
    import pycolmap  # only fusion needs it; recon.colmap is the project's general pycolmap seam

    opts = pycolmap.StereoFusionOptions(
        num_threads=cfg.num_threads,
        max_image_size=cfg.max_image_size,
        min_num_pixels=cfg.min_num_pixels,
        max_num_pixels=cfg.max_num_pixels,
        max_traversal_depth=cfg.max_traversal_depth,
        max_reproj_error=cfg.max_reproj_error_px,
        max_depth_error=cfg.max_depth_error,
        max_normal_error=cfg.max_normal_error_deg,
        check_num_images=cfg.check_num_images,
        use_cache=use_cache,
        cache_size=max(cfg.cache_size_gb, 0.05),
    )
    if cfg.bounding_box_m is not None:
        b = np.asarray(cfg.bounding_box_m, dtype=np.float32)
        opts.bounding_box = (b[:3], b[3:])
    try:
        rec = pycolmap.stereo_fusion(
            output_path=out_tmp,
            workspace_path=workspace,
            workspace_format="COLMAP",
            input_type="geometric",
            options=opts,
            output_type="ply",
        )
    except (RuntimeError, ValueError) as exc:
        raise InputFileError(f"{workspace}: stereo fusion failed ({_first_line(exc)})") from None
    return int(rec.num_points3D())


def _first_line(exc: BaseException) -> str:
    lines = [ln.strip() for ln in str(exc).splitlines() if ln.strip()]
    return lines[-1] if lines else type(exc).__name__


def _check_workspace(ws: Path) -> list[str]:
    """The images listed in stereo/fusion.cfg, after checking every file fusion will open."""
    if not ws.is_dir():
        raise InputFileError(f"{ws}: dense workspace not found")
    cfg_path = ws / "stereo" / "fusion.cfg"
    try:
        names = [ln.strip() for ln in cfg_path.read_text(encoding="utf-8").splitlines() if ln.strip()]
    except FileNotFoundError:
        raise InputFileError(f"{cfg_path}: missing (no depth maps were written into the workspace)") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputFileError(f"{cfg_path}: unreadable ({exc})") from None
    if not names:
        raise InputFileError(f"{cfg_path}: lists no images (no depth maps to fuse)")
    sparse = ws / "sparse"
    n_points = _sparse_points(sparse)
    if n_points == 0:
        raise InputFileError(
            f"{sparse}: the model has no 3D points (COLMAP fusion picks each image's partners from them)"
        )
    for name in names:
        if not (ws / "images" / name).is_file():
            raise InputFileError(f"{ws / 'images' / name}: image listed in {cfg_path.name} is missing")
        for kind, channels in (("depth_maps", 1), ("normal_maps", 3)):
            _check_map(ws / "stereo" / kind / f"{name}.geometric.bin", channels)
    return names


def _sparse_points(sparse: Path) -> int:
    """Number of 3D points of the COLMAP model in `sparse` (binary or text), reading only what it needs."""
    for required in ("cameras", "images"):
        if not ((sparse / f"{required}.bin").is_file() or (sparse / f"{required}.txt").is_file()):
            raise InputFileError(f"{sparse}: no COLMAP model ({required}.bin missing)")
    binary, text = sparse / "points3D.bin", sparse / "points3D.txt"
    if binary.is_file():
        with binary.open("rb") as f:
            head = f.read(8)
        if len(head) != 8:
            raise InputFileError(f"{binary}: damaged (shorter than its header)")
        return int(struct.unpack("<Q", head)[0])
    if text.is_file():
        with text.open(encoding="utf-8", errors="replace") as f:
            return sum(1 for ln in f if ln.strip() and not ln.startswith("#"))
    raise InputFileError(f"{sparse}: no COLMAP model (points3D.bin missing)")


def _check_map(path: Path, channels: int) -> None:
    """A COLMAP map file is the text header "W&H&C&" then W*H*C little-endian float32 values."""
    try:
        size = path.stat().st_size
        with path.open("rb") as f:
            head = f.read(64)
    except FileNotFoundError:
        raise InputFileError(f"{path}: missing (listed in stereo/fusion.cfg)") from None
    parts = head.split(b"&")
    try:
        w, h, c = (int(p) for p in parts[:3])
    except ValueError:
        raise InputFileError(f"{path}: not a COLMAP map file") from None
    header = len(b"&".join(parts[:3])) + 1
    if w <= 0 or h <= 0 or c != channels or size != header + 4 * w * h * c:
        raise InputFileError(f"{path}: damaged ({w}x{h}x{c} map, {size} bytes)")


# --------------------------------------------------------------------------- meshing


def build_mesh(fused_ply: Path, mesh_ply: Path, web_glb: Path, cfg: MeshConfig) -> MeshResult:
    """Poisson-mesh `fused_ply` (site frame, m), clean it, write `mesh_ply` (binary PLY with vertex colours
    and normals) and the decimated `web_glb`.

    A missing or unreadable `fused_ply` raises InputFileError. Too few points (< cfg.min_points) or a mesh
    empty after cleaning is not an error: the result carries a warning, 0 counts and no paths, and no file
    is written (older files at those paths are removed). Poisson is never called on too small a cloud.
    """
    import open3d as o3d

    t0 = time.perf_counter()
    fused_ply, mesh_ply, web_glb = Path(fused_ply), Path(mesh_ply), Path(web_glb)
    warnings: list[str] = []
    stats: dict[str, float] = {}

    def nothing(reason: str) -> MeshResult:
        mesh_ply.unlink(missing_ok=True)
        web_glb.unlink(missing_ok=True)
        warnings.append(reason)
        return MeshResult(0, 0, 0, time.perf_counter() - t0, None, None, warnings, stats)

    with _quiet(o3d):
        pcd = _read_cloud(o3d, fused_ply)
        stats["points_in"] = len(pcd.points)
        pcd = _usable(o3d, pcd)
        full = pcd  # distances and colours are taken from every point, Poisson may see fewer
        if cfg.voxel_size_m > 0 and len(pcd.points) > 0:
            pcd = pcd.voxel_down_sample(cfg.voxel_size_m)
            if pcd.has_normals():
                pcd.normalize_normals()
        n = len(pcd.points)
        stats["points_meshed"] = n
        stats["read_s"] = time.perf_counter() - t0
        if n < cfg.min_points:
            return nothing(f"{fused_ply}: {n} usable points, fewer than {cfg.min_points}: no mesh built")
        extent = float(np.max(pcd.get_max_bound() - pcd.get_min_bound()))
        if not extent >= 1e-3:  # Open3D's Poisson segfaults on a cloud of one repeated point
            return nothing(f"{fused_ply}: the points span {extent:.2g} m: no mesh built")
        if not pcd.has_normals():
            warnings.append(f"{fused_ply}: no usable normals; estimated ({cfg.normal_neighbours} neighbours)")
            pcd.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(cfg.normal_neighbours))
            pcd.orient_normals_consistent_tangent_plane(cfg.normal_neighbours)

        t = time.perf_counter()
        stats["poisson_cell_m"] = extent * cfg.poisson_scale / 2**cfg.poisson_depth
        mesh, density = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(
            pcd,
            depth=cfg.poisson_depth,
            scale=cfg.poisson_scale,
            linear_fit=cfg.linear_fit,
            n_threads=cfg.num_threads,
        )
        stats["poisson_s"] = time.perf_counter() - t
        stats["poisson_faces"] = len(mesh.triangles)

        t = time.perf_counter()
        mesh = _clean(o3d, mesh, np.asarray(density), full, cfg, stats)
        stats["clean_s"] = time.perf_counter() - t
        if len(mesh.triangles) == 0:
            return nothing(f"{fused_ply}: the mesh is empty after cleaning: no mesh written")

        t = time.perf_counter()
        mesh.compute_vertex_normals()
        _write_mesh_ply(o3d, mesh, mesh_ply)
        web = _simplify(mesh, cfg.web_max_faces, cfg.web_simplify)
        glb = _glb_bytes(web)
        atomic_write_bytes(web_glb, glb)
        stats["write_s"] = time.perf_counter() - t
        stats["web_bytes"] = len(glb)

    return MeshResult(
        vertices=len(mesh.vertices),
        faces=len(mesh.triangles),
        web_faces=len(web.triangles),
        seconds=time.perf_counter() - t0,
        mesh_path=mesh_ply,
        web_path=web_glb,
        warnings=warnings,
        stats=stats,
    )


@contextlib.contextmanager
def _quiet(o3d: Any) -> Iterator[None]:
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        yield


def _read_cloud(o3d: Any, path: Path) -> Any:
    if not path.is_file():
        raise InputFileError(f"{path}: fused point cloud not found")
    with path.open("rb") as f:
        if f.read(3) != b"ply":
            raise InputFileError(f"{path}: not a PLY file")
    # An empty or damaged PLY reads as an empty cloud (Open3D only warns): treated as "too few points".
    return o3d.io.read_point_cloud(str(path), format="ply")


def _usable(o3d: Any, pcd: Any) -> Any:
    """Drop points with non-finite coordinates. Normals: drop the few points with an unusable one, or
    all normals (to be estimated) when many are unusable (e.g. a PLY with zero-filled normal fields)."""
    xyz = np.asarray(pcd.points)
    keep = np.isfinite(xyz).all(axis=1)
    if pcd.has_normals():
        nrm = np.nan_to_num(np.asarray(pcd.normals), nan=0.0, posinf=0.0, neginf=0.0)
        good = np.linalg.norm(nrm, axis=1) > 1e-6
        if np.count_nonzero(~good[keep]) > 0.01 * max(1, np.count_nonzero(keep)):
            pcd.normals = o3d.utility.Vector3dVector(np.zeros((0, 3)))
        else:
            keep &= good
    if not keep.all():
        pcd = pcd.select_by_index(np.flatnonzero(keep).tolist())
    return pcd


def _clean(o3d: Any, mesh: Any, density: F64, pcd: Any, cfg: MeshConfig, stats: dict[str, float]) -> Any:
    """Remove low-density vertices, vertices far from the cloud and small components; colour the rest."""
    from scipy.spatial import cKDTree

    drop = np.zeros(len(mesh.vertices), dtype=bool)
    if cfg.density_trim_quantile > 0 and len(density):
        drop |= density < np.quantile(density, cfg.density_trim_quantile)
    _remove_vertices(mesh, drop)
    stats["faces_after_density"] = len(mesh.triangles)

    cloud = np.asarray(pcd.points)
    tree = cKDTree(cloud)
    dist, nearest = tree.query(np.asarray(mesh.vertices), k=1, workers=-1)
    far = np.zeros(len(dist), dtype=bool)
    if cfg.max_distance_m > 0:
        # A threshold below the cloud's own point spacing would cut the true surface into pieces.
        probe = cloud[:: max(1, len(cloud) // 20000)]
        spacing = float(np.median(tree.query(probe, k=2, workers=-1)[0][:, 1]))
        threshold = max(cfg.max_distance_m, 2.0 * spacing)
        stats["point_spacing_m"], stats["distance_threshold_m"] = spacing, threshold
        far = dist > threshold
    if pcd.has_colors():
        mesh.vertex_colors = o3d.utility.Vector3dVector(np.asarray(pcd.colors)[nearest])
    _remove_vertices(mesh, far)
    stats["faces_after_distance"] = len(mesh.triangles)

    removed = 0
    if len(mesh.triangles) and (cfg.min_component_area_m2 > 0 or cfg.min_component_fraction > 0):
        labels, sizes, areas = (np.asarray(x) for x in mesh.cluster_connected_triangles())
        small = (areas < cfg.min_component_area_m2) | (sizes < cfg.min_component_fraction * sizes.max())
        removed = int(small.sum())
        if removed:
            mesh.remove_triangles_by_mask(small[labels])
            mesh.remove_unreferenced_vertices()
    stats["faces_after_components"] = len(mesh.triangles)
    stats["components_removed"] = removed
    mesh.remove_degenerate_triangles()
    mesh.remove_unreferenced_vertices()
    return mesh


def _remove_vertices(mesh: Any, mask: NDArray[np.bool_]) -> None:
    if mask.any():
        mesh.remove_vertices_by_mask(mask)


def _simplify(mesh: Any, max_faces: int, method: str) -> Any:
    """A copy with at most `max_faces` triangles (the mesh itself when it is already small enough)."""
    if len(mesh.triangles) <= max_faces:
        return mesh
    if method == "quadric":
        web = mesh.simplify_quadric_decimation(target_number_of_triangles=max_faces)
    else:
        # A surface of area A meshed on a grid of step v has about 2 A / v² triangles.
        voxel = math.sqrt(2.0 * mesh.get_surface_area() / max_faces)
        web = mesh.simplify_vertex_clustering(voxel)
        while len(web.triangles) > max_faces:
            voxel *= 1.1
            web = mesh.simplify_vertex_clustering(voxel)
    web.remove_degenerate_triangles()
    web.remove_unreferenced_vertices()
    web.compute_vertex_normals()
    return web


def _write_mesh_ply(o3d: Any, mesh: Any, path: Path) -> None:
    # Open3D picks the writer from the extension, so the temporary name must end in .ply.
    with atomic_path(path, suffix=".tmp.ply") as tmp:
        if not o3d.io.write_triangle_mesh(str(tmp), mesh, write_ascii=False, compressed=False):
            raise OSError(f"{path}: Open3D could not write the mesh")


def _glb_bytes(mesh: Any) -> bytes:
    import trimesh

    colors = np.asarray(mesh.vertex_colors)
    tm = trimesh.Trimesh(
        vertices=np.asarray(mesh.vertices, dtype=np.float64),
        faces=np.asarray(mesh.triangles, dtype=np.int64),
        vertex_normals=np.asarray(mesh.vertex_normals) if mesh.has_vertex_normals() else None,
        vertex_colors=(np.clip(colors, 0, 1) * 255).round().astype(np.uint8) if len(colors) else None,
        process=False,
    )
    scene = trimesh.Scene(tm)
    scene.metadata.update({"frame": "site", "up": "+z", "units": "m", "producer": "aerial-inspector recon"})
    return bytes(scene.export(file_type="glb"))
