"""The Frames panel of one browser tab: a timeline over every frame (filtered by agent), the selected frame at
full resolution with its time, agent, site-frame pose and registration status, its frustum highlighted in the
scene (clicking that frustum's image places a defect at the clicked pixel), and a button that moves the tab's
camera to the frame's view.

Frames and units: positions in the site frame (metres), angles in degrees, times in seconds on the mission
clock; the scene is the site frame shifted by `SceneOrigin`. Loading an image can take longer than a slider
step, so requests coalesce: whoever arrives while a frame is loading only leaves the newest request behind.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable

import numpy as np
import viser
from numpy.typing import NDArray

from aerial_common.run.frames import FrameRecord
from review.host import Viewer
from review.scene import SELECTED_RGB, read_image
from review.viewgeom import ImagePlane, fov_aspect, pose_wxyz_position, ray_hits_image, view_angles

log = logging.getLogger(__name__)
ALL_AGENTS = "all agents"
POSE_SOURCE = {True: "SfM refined", False: "UWB prior (not refined)"}


def frame_markdown(frame: FrameRecord) -> str:
    pose = frame.world_from_cam
    p = pose[:3, 3]
    a = view_angles(pose)
    w, x, y, z = a.q_wxyz
    return "\n".join(
        [
            f"**{frame.frame_id}** · {frame.agent} · t = {frame.t_s:.2f} s",
            "",
            f"status: **{frame.status}** — pose: {POSE_SOURCE[frame.world_from_cam_refined is not None]}",
            "",
            f"position (site, m): x {p[0]:.3f}, y {p[1]:.3f}, z {p[2]:.3f}",
            "",
            f"view heading {a.heading_deg:.1f}°, elevation {a.elevation_deg:.1f}°, roll {a.roll_deg:.1f}°",
            "",
            f"q site←cam (w, x, y, z): {w:.4f}, {x:.4f}, {y:.4f}, {z:.4f}",
            "",
            f"image {frame.width}×{frame.height} px",
        ]
    )


class FramesPanel:
    def __init__(
        self,
        app: Viewer,
        gui: viser.GuiApi,
        scene: viser.SceneApi,
        client: viser.ClientHandle | None,
        on_pixel: Callable[[FrameRecord, float, float], None],
    ):
        self.app = app
        self.on_pixel = on_pixel
        self.scene = scene
        self.client = client
        self.selected: FrameRecord | None = None
        self._lock = threading.Lock()
        self._want: str | None = None
        self._busy = False
        self._syncing = False
        self._highlight: viser.CameraFrustumHandle | None = None
        self._highlight_plane: ImagePlane | None = None
        data = app.data
        self._ids: list[str] = [f.frame_id for f in data.frames]

        with gui.add_folder("Frames"):
            self.agent = gui.add_dropdown("Agent", (ALL_AGENTS, *data.agents), initial_value=ALL_AGENTS)
            self.timeline = gui.add_slider(
                "Timeline",
                min=0,
                max=max(1, len(self._ids) - 1),
                step=1,
                initial_value=0,
                hint="every frame of the flight, by time",
            )
            self.step = gui.add_button_group("Step", ("◀ previous", "next ▶"))
            self.image = gui.add_image(
                np.full((48, 64, 3), 40, np.uint8), label="frame", format="jpeg", jpeg_quality=90
            )
            self.info = gui.add_markdown("Select a frame: click a frustum or move the timeline.")
            self.view_button = gui.add_button("View from this frame", icon=viser.Icon.CAMERA)

        self.agent.on_update(lambda _: self._on_agent())
        self.timeline.on_update(lambda _: self._on_timeline())
        self.step.on_click(lambda ev: self.step_by(-1 if ev.target.value.startswith("◀") else 1))
        self.view_button.on_click(lambda _: self.move_camera())

    # ------------------------------------------------------------------ timeline
    def _on_agent(self) -> None:
        agent = self.agent.value
        frames = self.app.data.frames
        self._ids = [f.frame_id for f in frames if agent == ALL_AGENTS or f.agent == agent]
        with self._guard():
            self.timeline.max = max(1, len(self._ids) - 1)
            self.timeline.value = 0
        if self._ids:
            self.select(self._ids[0])

    def _on_timeline(self) -> None:
        if self._syncing or not self._ids:
            return
        self.select(self._ids[int(np.clip(self.timeline.value, 0, len(self._ids) - 1))])

    def step_by(self, n: int) -> None:
        if not self._ids:
            return
        i = (
            self._ids.index(self.selected.frame_id)
            if self.selected and self.selected.frame_id in self._ids
            else -1
        )
        self.select(self._ids[int(np.clip(i + n, 0, len(self._ids) - 1))])

    def _guard(self):  # a tiny context manager
        panel = self

        class _G:
            def __enter__(self) -> None:
                panel._syncing = True

            def __exit__(self, *exc: object) -> None:
                panel._syncing = False

        return _G()

    # ------------------------------------------------------------------ selection
    def select(self, frame_id: str) -> None:
        """Show a frame (coalescing: a call while another frame loads only queues the newest id)."""
        with self._lock:
            self._want = frame_id
            if self._busy:
                return
            self._busy = True
        try:
            while True:
                with self._lock:
                    want = self._want
                    if self.selected is not None and want == self.selected.frame_id:
                        self._busy = False
                        return
                self._show(self.app.data.frame(want))
        except BaseException:
            with self._lock:
                self._busy = False
            raise

    def _show(self, frame: FrameRecord) -> None:
        app = self.app
        cfg = app.config
        try:
            full = read_image(app.data.layout, frame, cfg.panel_image_px)
            preview: NDArray[np.uint8] | None = read_image(app.data.layout, frame, cfg.selected_frustum_px)
            note = ""
        except OSError as exc:
            log.warning("%s: unreadable (%s)", app.data.layout.image(frame), exc)
            full, preview = np.full((48, 64, 3), 40, np.uint8), None
            note = f"\n\n**image unreadable**: {app.data.layout.image(frame).name}"
        fov, aspect = fov_aspect(frame)
        wxyz, pos = pose_wxyz_position(frame.world_from_cam, app.static.origin)
        scale = 2.0 * cfg.scene.frustum_scale_m
        # In a tab's own scene the highlight takes the keyframe frustum's name, so it shadows (replaces)
        # that frustum for this tab only; the shared scene of a headless session keeps its own name.
        name = f"/keyframes/{frame.frame_id}" if self.client is not None else "/selected_frame"
        with app.server.atomic():
            if self._highlight is not None:
                self._highlight.remove()
            self._highlight = self.scene.add_camera_frustum(
                name,
                fov=fov,
                aspect=aspect,
                scale=scale,
                color=SELECTED_RGB,
                image=preview,
                format="jpeg",
                jpeg_quality=85,
                wxyz=wxyz,
                position=pos,
                thickness=0.04,
                cast_shadow=False,
                receive_shadow=False,
            )
            self._highlight_plane = ImagePlane.of(fov, aspect, scale)
            self._highlight.on_click(self._on_highlight_click)
            self.image.image = full
            self.info.content = frame_markdown(frame) + note
            if frame.frame_id in self._ids:
                with self._guard():
                    self.timeline.value = self._ids.index(frame.frame_id)
        self.selected = frame

    # ------------------------------------------------------------------ camera
    def move_camera(self) -> None:
        """Put this tab's camera at the selected frame's pose with its vertical field of view."""
        if self.client is None or self.selected is None:
            return
        wxyz, pos = pose_wxyz_position(self.selected.world_from_cam, self.app.static.origin)
        fov, _ = fov_aspect(self.selected)
        cam = self.client.camera
        with self.client.atomic():
            cam.position = pos
            cam.wxyz = wxyz
            cam.fov = fov

    # ------------------------------------------------------------------ pixel picks on the highlight
    def highlight_distance(self, origin_m: NDArray[np.float64], direction: NDArray[np.float64]) -> float:
        """Distance along a site-frame ray to the highlighted frustum's image (inf when it misses)."""
        f, plane = self.selected, self._highlight_plane
        if f is None or plane is None:
            return float("inf")
        hit = ray_hits_image(f.world_from_cam, plane, origin_m, direction, f.width, f.height)
        return float("inf") if hit is None else hit[2]

    def pixel_of_ray(
        self, origin_m: NDArray[np.float64], direction: NDArray[np.float64]
    ) -> tuple[float, float] | None:
        f, plane = self.selected, self._highlight_plane
        if f is None or plane is None:
            return None
        hit = ray_hits_image(f.world_from_cam, plane, origin_m, direction, f.width, f.height)
        return None if hit is None else (hit[0], hit[1])

    def _on_highlight_click(self, ev: viser.SceneNodePointerEvent) -> None:
        o = self.app.static.origin.to_site(ev.ray_origin)
        d = np.asarray(ev.ray_direction, dtype=float)
        uv = self.pixel_of_ray(o, d)
        if uv is not None and self.selected is not None:
            self.on_pixel(self.selected, *uv)
