"""The static 3-D scene of a run: model, approximate structure, flight paths, UWB anchors and the keyframes'
camera frustums, drawn once on the server's shared scene (every browser sees the same nodes).

Frames and units: nodes are placed in scene coordinates = site frame - `SceneOrigin` (metres, z up); frustums
follow the OpenCV camera convention, viser quaternions are wxyz. Thumbnails are decoded in a background thread
after the scene is up (JPEG draft mode: the decoder downscales by 1/2..1/8 while decoding), so the first view
appears before every image is read.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import viser
from numpy.typing import NDArray
from PIL import Image

from aerial_common.config import spec
from aerial_common.run.frames import FrameRecord
from aerial_common.run.layout import RunLayout
from review.rundata import DisplayModel, RunData
from review.viewgeom import ImagePlane, SceneOrigin, fov_aspect, pose_wxyz_position

F64 = NDArray[np.float64]
log = logging.getLogger(__name__)

STATUS_RGB: dict[str, tuple[int, int, int]] = {
    "registered": (30, 150, 60),
    "unregistered": (230, 120, 20),
}
OTHER_RGB = (120, 120, 120)
SELECTED_RGB = (250, 210, 0)
AGENT_RGB: tuple[tuple[int, int, int], ...] = ((40, 110, 230), (200, 50, 160), (20, 170, 170), (140, 90, 30))


@dataclass(frozen=True)
class SceneConfig:
    thumbnail_px: int = spec(128, lo=16, hi=1024, doc="longest side of a frustum thumbnail, pixels")
    frustum_scale_m: float = spec(1.0, lo=0.05, hi=20.0, doc="size of a keyframe frustum, metres")
    max_faces: int = spec(2_000_000, lo=1_000, hi=20_000_000, doc="most mesh faces sent to the browser")
    max_points: int = spec(1_000_000, lo=1_000, hi=20_000_000, doc="points sent to the browser")
    point_size_m: float = spec(0.08, lo=0.001, hi=2.0, doc="rendered point size, metres")
    structure_opacity: float = spec(0.3, lo=0.05, hi=1.0, doc="opacity of the approximate structure model")
    thumbnail_threads: int = spec(2, lo=1, hi=32, doc="threads decoding thumbnails")


def read_image(layout: RunLayout, frame: FrameRecord, max_px: int | None = None) -> NDArray[np.uint8]:
    """A frame's image as RGB uint8, optionally downscaled so its longest side is at most `max_px`."""
    with Image.open(layout.image(frame)) as im:
        if max_px is not None:
            im.draft("RGB", (max_px, max_px))  # JPEG: decode at reduced size (fast path for thumbnails)
        im = im.convert("RGB")
        if max_px is not None and max(im.size) > max_px:
            im.thumbnail((max_px, max_px), Image.Resampling.BILINEAR)
        return np.asarray(im)


@dataclass
class StaticScene:
    """Handles of the shared nodes, plus what the click code needs to test rays against the frustums."""

    origin: SceneOrigin
    model_kind: str
    model: object | None = None
    structure: viser.MeshHandle | None = None
    paths: dict[str, list[object]] = field(default_factory=dict)  # "planned" / "estimated" / "refined"
    anchors: list[object] = field(default_factory=list)
    frustums: dict[str, viser.CameraFrustumHandle] = field(default_factory=dict)
    frustum_ids: tuple[str, ...] = ()
    frustum_poses: F64 = field(default_factory=lambda: np.zeros((0, 4, 4)))  # site frame
    frustum_planes: F64 = field(default_factory=lambda: np.zeros((0, 3)))  # (z, half_w, half_h)
    thumbnails_done: threading.Event = field(default_factory=threading.Event)
    centre_scene_m: F64 = field(default_factory=lambda: np.zeros(3))
    radius_m: float = 30.0


def choose_origin(data: RunData, model: DisplayModel, structure: tuple[F64, object] | None) -> SceneOrigin:
    if structure is not None:
        return SceneOrigin.near(structure[0])
    if len(model.vertices_m):
        return SceneOrigin.near(model.vertices_m)
    return SceneOrigin.near(np.array([f.world_from_cam[:3, 3] for f in data.frames]))


def build_scene(
    server: viser.ViserServer,
    data: RunData,
    model: DisplayModel,
    structure: tuple[F64, NDArray[np.int64]] | None,
    cfg: SceneConfig,
) -> StaticScene:
    origin = choose_origin(data, model, structure)
    st = StaticScene(origin=origin, model_kind=model.kind)
    scene = server.scene
    scene.set_up_direction("+z")
    # Shadows add nothing to an inspection and cost a shadow-map pass per frame (slow in software WebGL).
    scene.configure_default_lights(enabled=True, cast_shadow=False)
    with server.atomic():
        # Scene z = site z (the origin sits on the ground), so the grid lies on the site's z = 0.
        scene.add_grid("/ground", width=120.0, height=120.0, plane="xy", cell_size=1.0, section_size=10.0)
        st.model = _add_model(scene, model, origin, cfg)
        if structure is not None:
            v, f = structure
            st.structure = scene.add_mesh_simple(
                "/structure",
                origin.to_scene(v).astype(np.float32),
                f.astype(np.uint32),
                color=(175, 180, 200),
                opacity=cfg.structure_opacity,
                side="double",
                cast_shadow=False,
                receive_shadow=False,
            )
        _add_paths(scene, data, origin, st)
        for name, p in data.anchors_m.items():
            pos = tuple(origin.to_scene(p))
            st.anchors.append(
                scene.add_icosphere(f"/anchors/{name}", radius=0.35, color=(255, 140, 0), position=pos)
            )
            st.anchors.append(
                scene.add_label(
                    f"/anchors/{name}/label", name, position=(0.0, 0.0, 0.6), anchor="bottom-center"
                )
            )
        _add_frustums(scene, data, origin, cfg, st)
    pts = _extent_points(data, model, structure)
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    st.centre_scene_m = origin.to_scene(0.5 * (lo + hi))
    st.radius_m = float(max(5.0, 0.5 * np.linalg.norm(hi - lo)))
    return st


def _extent_points(data: RunData, model: DisplayModel, structure: tuple[F64, object] | None) -> F64:
    if structure is not None:
        return structure[0]
    if len(model.vertices_m):
        return model.vertices_m
    return np.array([f.world_from_cam[:3, 3] for f in data.frames])


def _add_model(
    scene: viser.SceneApi, model: DisplayModel, origin: SceneOrigin, cfg: SceneConfig
) -> object | None:
    if model.kind == "web_mesh":
        glb = model.glb.copy()
        glb.apply_translation(-origin.vec)
        return scene.add_mesh_trimesh("/model", glb, cast_shadow=False, receive_shadow=False)
    if model.kind == "mesh":
        v = origin.to_scene(model.vertices_m).astype(np.float32)
        if model.colors_u8 is not None:
            import trimesh

            tm = trimesh.Trimesh(v, model.faces, vertex_colors=model.colors_u8, process=False)
            return scene.add_mesh_trimesh("/model", tm, cast_shadow=False, receive_shadow=False)
        return scene.add_mesh_simple(
            "/model",
            v,
            model.faces.astype(np.uint32),
            color=(200, 200, 205),
            cast_shadow=False,
            receive_shadow=False,
        )
    if model.kind in ("fused", "sparse"):
        size = cfg.point_size_m * (1.0 if model.kind == "fused" else 2.0)
        return scene.add_point_cloud(
            "/model",
            origin.to_scene(model.vertices_m).astype(np.float32),
            model.colors_u8,
            point_size=size,
            precision="float32",
            point_shape="rounded",
        )
    return None


def _polyline(p: F64) -> F64:
    return np.stack([p[:-1], p[1:]], axis=1)


def _add_paths(scene: viser.SceneApi, data: RunData, origin: SceneOrigin, st: StaticScene) -> None:
    st.paths = {"planned": [], "estimated": [], "refined": []}
    for i, ap in enumerate(data.paths):
        base = np.asarray(AGENT_RGB[i % len(AGENT_RGB)], dtype=float)
        shades = {
            "planned": tuple(int(c) for c in 0.45 * base + 0.55 * 255),  # pale: what was intended
            "estimated": tuple(int(c) for c in base),
            "refined": tuple(int(c) for c in 0.55 * base),  # dark: the SfM camera centres
        }
        thickness = {"planned": 0.04, "estimated": 0.06, "refined": 0.05}
        for kind, path in (("planned", ap.planned), ("estimated", ap.estimated), ("refined", ap.refined)):
            if path is None:
                continue
            seg = _polyline(origin.to_scene(path.position_m)).astype(np.float32)
            st.paths[kind].append(
                scene.add_line_segments(
                    f"/paths/{kind}/{ap.agent}", seg, shades[kind], thickness=thickness[kind]
                )
            )


def _add_frustums(
    scene: viser.SceneApi, data: RunData, origin: SceneOrigin, cfg: SceneConfig, st: StaticScene
) -> None:
    ids, poses, planes = [], [], []
    for f in data.keyframes:
        fov, aspect = fov_aspect(f)
        wxyz, pos = pose_wxyz_position(f.world_from_cam, origin)
        st.frustums[f.frame_id] = scene.add_camera_frustum(
            f"/keyframes/{f.frame_id}",
            fov=fov,
            aspect=aspect,
            scale=cfg.frustum_scale_m,
            color=STATUS_RGB.get(f.status, OTHER_RGB),
            wxyz=wxyz,
            position=pos,
            format="jpeg",
            jpeg_quality=80,
            thickness=0.02,
            cast_shadow=False,
            receive_shadow=False,
        )
        pl = ImagePlane.of(fov, aspect, cfg.frustum_scale_m)
        ids.append(f.frame_id)
        poses.append(f.world_from_cam)
        planes.append((pl.z, pl.half_w, pl.half_h))
    st.frustum_ids = tuple(ids)
    st.frustum_poses = np.array(poses).reshape(-1, 4, 4)
    st.frustum_planes = np.array(planes, dtype=float).reshape(-1, 3)


def start_thumbnails(
    server: viser.ViserServer,
    layout: RunLayout,
    frames: Sequence[FrameRecord],
    st: StaticScene,
    cfg: SceneConfig,
    stop: threading.Event | None = None,
) -> threading.Thread:
    """Decode the keyframes' thumbnails in the background and put them on their frustums in batches
    (until `stop` is set)."""
    from concurrent.futures import ThreadPoolExecutor

    def work() -> None:
        try:
            with ThreadPoolExecutor(max_workers=cfg.thumbnail_threads) as pool:
                batch: list[tuple[str, NDArray[np.uint8]]] = []

                def one(f: FrameRecord) -> tuple[str, NDArray[np.uint8] | None]:
                    try:
                        return f.frame_id, read_image(layout, f, cfg.thumbnail_px)
                    except OSError as exc:
                        log.warning("%s: thumbnail unreadable (%s)", layout.image(f), exc)
                        return f.frame_id, None

                for fid, img in pool.map(one, frames):
                    if stop is not None and stop.is_set():
                        return
                    if img is not None and fid in st.frustums:
                        batch.append((fid, img))
                    if len(batch) >= 32:
                        _flush(server, st, batch)
                _flush(server, st, batch)
        finally:
            st.thumbnails_done.set()

    t = threading.Thread(target=work, name="review-thumbnails", daemon=True)
    t.start()
    return t


def _flush(server: viser.ViserServer, st: StaticScene, batch: list[tuple[str, NDArray[np.uint8]]]) -> None:
    with server.atomic():
        for fid, img in batch:
            st.frustums[fid].image = img
    batch.clear()
