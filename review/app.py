"""The inspector's viewer: one run loaded once, one viser server (the only module that creates one), a shared
3-D scene and per-tab panels.

- Shared by every tab: the static scene (review/scene.py), the defect markers, the layer toggles.
- Per tab (`Session`, rebuilt on every connect): the Frames panel, the Defects panel, the export buttons,
  the pending pick marker and the highlighted frame.
- A background thread polls `DefectStore.revision()` (every `poll_s`) so changes by other tabs, inspectors
  or processes appear everywhere; every change goes through the store at once (it is durable on return).

Frames and units: every coordinate shown or stored is in the site frame (origin at anchor A1, z up, metres);
the browser draws scene = site - `SceneOrigin` (review/viewgeom.py); click rays arrive in scene coordinates
and are shifted back before they meet the surface. Binds 127.0.0.1 unless another host is asked for.
"""

from __future__ import annotations

import logging
import signal
import threading
import time
from collections import deque
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import viser
from numpy.typing import ArrayLike

from aerial_common.errors import UserError
from review import visibility
from review.defect_markers import DefectMarkers
from review.defects_panel import DefectsPanel
from review.frames_panel import FramesPanel
from review.host import ReviewConfig
from review.panels import populate_export, populate_layers
from review.records import DefectRecord, Observation
from review.rundata import RunData, load_display_model, load_run, load_structure
from review.scene import StaticScene, build_scene, start_thumbnails
from review.store import DefectStore
from review.surface import Pick, Surface
from review.viewgeom import rays_hit_planes

log = logging.getLogger(__name__)
DEFAULT_HOST = "127.0.0.1"


def _unit(v: ArrayLike) -> np.ndarray:
    v = np.asarray(v, dtype=float).reshape(3)
    n = float(np.linalg.norm(v))
    if not np.isfinite(n) or n < 1e-12:
        raise ValueError(f"ray direction {v} is not a direction")
    return v / n


class Session:
    """One browser tab (or, with `client=None`, a headless session on the shared GUI, for tests)."""

    def __init__(self, app: ReviewApp, client: viser.ClientHandle | None, inspector: str = "") -> None:
        self.app = app
        self.client = client
        self.name = "headless" if client is None else f"c{client.client_id}"
        self.inspector = inspector
        # What the tab was told and sent (the latest few, for scripts and tests; the browser shows its own).
        self.notifications: deque[tuple[str, str, bool]] = deque(maxlen=100)
        self.last_click: tuple[np.ndarray, np.ndarray] | None = None  # site-frame ray of the latest click
        self.downloads: deque[tuple[str, int]] = deque(maxlen=100)
        gui = app.server.gui if client is None else client.gui
        self.scene = app.server.scene if client is None else client.scene
        tabs = gui.add_tab_group()
        with tabs.add_tab("Defects", icon=viser.Icon.ALERT_TRIANGLE):
            self.defects = DefectsPanel(self, gui, self.scene)
        with tabs.add_tab("Frames", icon=viser.Icon.PHOTO):
            self.frames = FramesPanel(app, gui, self.scene, client, on_pixel=self.defects.pick_pixel)
        with tabs.add_tab("Export", icon=viser.Icon.DOWNLOAD):
            self.export_buttons = populate_export(self, gui)

    def on_scene_click(self, ray_origin_scene: ArrayLike, ray_direction: ArrayLike) -> Pick | None:
        """A click in the 3-D view (scene coordinates): the pending pick where it meets the surface, unless a
        frustum's image is in front (its own click handler takes it)."""
        o = self.app.static.origin.to_site(ray_origin_scene)
        d = _unit(ray_direction)
        self.last_click = (o, d)
        pick = self.app.surface.pick_ray(o, d)
        in_front = min(
            self.app.frustum_distance(o, d, skip=self._shadowed()), self.frames.highlight_distance(o, d)
        )
        if pick is not None and pick.distance_m > in_front:
            return None
        if pick is None:
            if not np.isfinite(in_front):
                self.defects.status.content = "_that click met neither the model nor the structure_"
            return None
        self.defects.set_pending(pick, None)
        return pick

    def _shadowed(self) -> str | None:
        sel = self.frames.selected
        return sel.frame_id if sel is not None and self.client is not None else None

    def notify(self, title: str, body: str, error: bool = False) -> None:
        self.notifications.append((title, body, error))
        if self.client is not None:
            self.client.add_notification(title, body, auto_close_seconds=8.0, color="red" if error else None)
        else:
            log.info("%s: %s", title, body)

    def send_file(self, name: str, data: bytes) -> None:
        self.downloads.append((name, len(data)))
        if self.client is not None:
            self.client.send_file_download(name, data)


class ReviewApp:
    """Load a run, start the server, wire the scene and the panels. `close()` stops everything."""

    def __init__(
        self,
        run_dir: Path,
        *,
        host: str = DEFAULT_HOST,
        port: int = 8080,
        config: ReviewConfig | None = None,
        inspector: str = "",
        verbose: bool = False,
    ) -> None:
        t0 = time.perf_counter()
        self.config = config or ReviewConfig()
        self.inspector = inspector
        self.data: RunData = load_run(Path(run_dir))
        layout = self.data.layout
        cfg = self.config.scene
        # The pick surface (open3d BVH) and the browser model read the same files: load them side by side.
        with ThreadPoolExecutor(max_workers=2) as pool:
            surface_future = pool.submit(Surface.from_run, layout)
            model = load_display_model(layout, cfg.max_faces, cfg.max_points)
            structure = load_structure(layout)
            self.surface: Surface = surface_future.result()
        self.store = DefectStore(layout.defects_db)
        t_loaded = time.perf_counter()
        self._sessions: dict[int, Session] = {}
        self._lock = threading.RLock()
        self._stop = threading.Event()
        self._rev = -1
        self.server = viser.ViserServer(host=host, port=port, verbose=verbose)
        try:
            self.server.gui.configure_theme(control_width="large", show_share_button=False)
            self.static: StaticScene = build_scene(self.server, self.data, model, structure, cfg)
            self.markers = DefectMarkers(self.server, self.static.origin)
            self.layers = populate_layers(self.server.gui, self.static)
            self._set_initial_camera()
            self.server.scene.on_click()(self._on_scene_click)
            for fid, handle in self.static.frustums.items():
                handle.on_click(lambda ev, fid=fid: self._on_frustum_click(ev, fid))
            self.server.on_client_connect(self._on_connect)
            self.server.on_client_disconnect(self._on_disconnect)
            self.headless: Session | None = None
            self.refresh_defects()
            t_scene = time.perf_counter()
            self._thumbs = start_thumbnails(
                self.server, layout, self.data.keyframes, self.static, cfg, stop=self._stop
            )
            self._poller = threading.Thread(target=self._poll, name="review-poll", daemon=True)
            self._poller.start()
        except BaseException:
            self.server.stop()
            self.store.close()
            raise
        self.timings = {"load_s": t_loaded - t0, "scene_s": t_scene - t_loaded, "ready_s": t_scene - t0}

    # ------------------------------------------------------------------ server
    @property
    def host(self) -> str:
        return self.server.get_host()

    @property
    def port(self) -> int:
        return self.server.get_port()

    @property
    def url(self) -> str:
        return f"http://{self.host}:{self.port}"

    def _set_initial_camera(self) -> None:
        c, r = self.static.centre_scene_m, self.static.radius_m
        cam = self.server.initial_camera
        cam.position = tuple(c + np.array([1.4 * r, -1.4 * r, 0.6 * r]))
        cam.look_at = tuple(c)
        cam.up = (0.0, 0.0, 1.0)
        cam.far = max(1000.0, 20.0 * r)

    def wait_thumbnails(self, timeout_s: float | None = None) -> bool:
        return self.static.thumbnails_done.wait(timeout_s)

    def close(self) -> None:
        self._stop.set()
        for t in (getattr(self, "_thumbs", None), getattr(self, "_poller", None)):
            if t is not None:
                t.join(timeout=5.0)
        self.server.stop()
        self.store.close()

    def __enter__(self) -> ReviewApp:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ sessions
    def open_session(self, client: viser.ClientHandle | None = None) -> Session:
        """A tab's panels (`client` None: one headless session on the shared GUI, for tests and scripts)."""
        if client is None and self.headless is not None:
            return self.headless
        s = Session(self, client, self.inspector)
        with self._lock:
            if client is None:
                self.headless = s
            else:
                self._sessions[client.client_id] = s
            s.defects.refresh(self.store.list())
        return s

    def sessions(self) -> list[Session]:
        with self._lock:
            out = list(self._sessions.values())
        return out + ([self.headless] if self.headless is not None else [])

    def _on_connect(self, client: viser.ClientHandle) -> None:
        self.open_session(client)

    def _on_disconnect(self, client: viser.ClientHandle) -> None:
        with self._lock:
            self._sessions.pop(client.client_id, None)

    def session_for(self, client_id: int) -> Session | None:
        with self._lock:
            return self._sessions.get(client_id)

    # ------------------------------------------------------------------ clicks
    def _on_scene_click(self, ev: viser.SceneClickEvent) -> None:
        s = self.session_for(ev.client_id)
        if s is not None:
            s.on_scene_click(ev.ray_origin, ev.ray_direction)

    def _on_frustum_click(self, ev: viser.SceneNodePointerEvent, frame_id: str) -> None:
        s = self.session_for(ev.client_id)
        if s is not None:
            s.frames.select(frame_id)

    def frustum_distance(self, origin_m: np.ndarray, direction: np.ndarray, skip: str | None = None) -> float:
        """Distance along a site-frame ray to the nearest keyframe frustum image (inf: none in the way)."""
        st = self.static
        if not st.frustum_ids or not self.layers_visible("Keyframe frustums"):
            return float("inf")
        dist = rays_hit_planes(st.frustum_poses, st.frustum_planes, origin_m, direction)
        if skip is not None and skip in st.frustums:
            dist[st.frustum_ids.index(skip)] = np.inf
        return float(dist.min())

    def layers_visible(self, label: str) -> bool:
        box = self.layers.get(label)
        return True if box is None else bool(box.value)

    # ------------------------------------------------------------------ defects
    def refresh_defects(self) -> list[DefectRecord]:
        """Re-read the store; redraw markers and every tab's list."""
        with self._lock:
            rev = self.store.revision()
            records = self.store.list()
            self.markers.sync(records)
            for s in self.sessions():
                s.defects.refresh(records)
            self._rev = rev
        return records

    def _poll(self) -> None:
        while not self._stop.wait(self.config.poll_s):
            try:
                if self.store.revision() != self._rev:
                    self.refresh_defects()
            except UserError as exc:  # the store was closed under us (shutdown) or the file is gone
                if not self._stop.is_set():
                    log.warning("defect store poll: %s", exc)
            except Exception:  # keep polling; one bad refresh must not freeze every tab
                log.exception("defect store poll failed")

    def observations(self, rec: DefectRecord) -> tuple[list[Observation], Observation | None]:
        obs = visibility.observations(
            np.asarray(rec.position_m),
            np.asarray(rec.normal),
            list(self.data.frames),
            self.surface,
            max_angle_deg=self.config.max_view_angle_deg,
        )
        # The same scoring as the exports (with the image-centre term), so both name the same best view.
        return obs, visibility.best_view(obs, list(self.data.frames))

    def crop(self, obs: Observation) -> np.ndarray:
        return visibility.crop(
            self.data.layout, self.data.frame(obs.frame_id), obs.u_px, obs.v_px, size_px=self.config.crop_px
        )


def _raise_interrupt(signum: int, _frame: object) -> None:
    raise KeyboardInterrupt


def serve(
    run_dir: Path,
    host: str = DEFAULT_HOST,
    port: int = 8080,
    config: ReviewConfig | None = None,
    inspector: str = "",
    on_ready: Callable[[ReviewApp], None] | None = None,
) -> None:
    """Run the viewer until interrupted (Ctrl-C or SIGTERM: KeyboardInterrupt propagates after a clean
    shutdown; the store is durable at every change anyway)."""
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, _raise_interrupt)
    app = ReviewApp(run_dir, host=host, port=port, config=config, inspector=inspector)
    try:
        if on_ready is not None:
            on_ready(app)
        while True:
            time.sleep(3600.0)
    finally:
        app.close()
