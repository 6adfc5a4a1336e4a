"""The viewer in a real browser: headless Debian Chromium driven by Playwright with software WebGL
(SwiftShader). The page loads, the canvas renders, a real mouse click on the box mesh (camera set to a known
view) and the "Add defect" button create a defect at the point the click's pixel sees (computed here from the
camera model); "View from this frame" moves the browser's camera to the frame's pose; a click on the selected
frame's frustum image gives the pixel whose colour is under the mouse."""

from __future__ import annotations

import io
import math
import os
import time
from pathlib import Path

import numpy as np
import pytest
import viser
import viser.transforms
from PIL import Image

from review.app import ReviewApp, Session

# The Makefile passes the browser it found or installed (Debian chromium by default).
CHROMIUM = Path(os.environ.get("AERIAL_CHROMIUM", "/usr/bin/chromium"))
pytestmark = pytest.mark.skipif(
    not CHROMIUM.exists(),
    reason=f"needs chromium at {CHROMIUM} (make test installs it: apt-get install chromium)",
)
SOFTWARE_GL = [
    "--use-gl=angle",
    "--use-angle=swiftshader-webgl",
    "--enable-unsafe-swiftshader",
    "--ignore-gpu-blocklist",
]
VIEW_W, VIEW_H = 640, 480
TWO_FRAMES = "() => new Promise(r => requestAnimationFrame(() => requestAnimationFrame(r)))"


def _wait(cond, timeout_s: float, what: str) -> None:  # a predicate
    deadline = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s:.0f} s waiting for {what}")
        time.sleep(0.05)


def _pixel_ray(eye, target, fov_rad, x_px, y_px, w_px, h_px) -> tuple[np.ndarray, np.ndarray]:
    """The site-frame ray of a canvas pixel for a pinhole camera at `eye` looking at `target`, z up."""
    f = np.asarray(target, float) - eye
    f /= np.linalg.norm(f)
    r = np.cross(f, [0.0, 0.0, 1.0])
    r /= np.linalg.norm(r)
    u = np.cross(r, f)
    t = math.tan(0.5 * fov_rad)
    ndc_x, ndc_y = 2.0 * x_px / w_px - 1.0, 1.0 - 2.0 * y_px / h_px
    d = f + ndc_x * t * (w_px / h_px) * r + ndc_y * t * u
    return np.asarray(eye, float), d / np.linalg.norm(d)


def _click_until(page, x: float, y: float, done, what: str, prepare=None, tries: int = 3) -> None:
    """A real click, repeated (up to `tries`) while nothing arrives: under load, software WebGL can still be
    drawing the first frames when the first click lands, and the client can move its camera after the test set
    it. Before each retry `prepare()` puts the view back; the same pixel is clicked each time."""
    for k in range(tries):
        if k and prepare is not None:
            prepare()
        page.mouse.click(x, y)
        try:
            _wait(done, 15.0, what)
            return
        except AssertionError:
            if k == tries - 1:
                raise


def test_click_on_the_model_in_chromium_creates_the_defect(tmp_path: Path) -> None:
    playwright = pytest.importorskip("playwright.sync_api")
    from tests.test_review_app import BOX_CENTRE, BOX_EXTENTS, H, W, make_run

    make_run(tmp_path / "run", n_per_agent=2)
    app = ReviewApp(tmp_path / "run", port=0)
    try:
        with playwright.sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=str(CHROMIUM), headless=True, args=SOFTWARE_GL)
            try:
                page = browser.new_page(viewport={"width": VIEW_W, "height": VIEW_H})
                page.goto(app.url, timeout=60_000)
                canvas = page.locator("canvas").first
                canvas.wait_for(timeout=60_000)
                _wait(lambda: bool(app._sessions), 30.0, "the tab's session")
                session: Session = next(iter(app._sessions.values()))
                _wait(lambda: session.client.camera.update_timestamp > 0, 30.0, "the tab's camera")

                # A known view: 6 m in front of the box's -y face, looking straight at it.
                eye_site = np.array([42.5, 18.0, 5.0])
                target_site = np.array([42.5, 24.0, 5.0])
                fov = math.radians(60.0)
                o = app.static.origin
                cam = session.client.camera
                reports: list[tuple[np.ndarray, np.ndarray]] = []
                cam.on_update(lambda c: reports.append((np.array(c.position), np.array(c.wxyz))))

                def known_view() -> None:
                    n0 = len(reports)
                    with session.client.atomic():
                        cam.up_direction = (0.0, 0.0, 1.0)
                        cam.position = tuple(o.to_scene(eye_site))
                        cam.look_at = tuple(o.to_scene(target_site))
                        cam.fov = fov
                    # The browser reports its camera back once it has applied the new view.
                    _wait(
                        lambda: any(np.allclose(p, o.to_scene(eye_site), atol=1e-3) for p, _ in reports[n0:]),
                        30.0,
                        "the browser to report the known view",
                    )
                    page.evaluate(TWO_FRAMES)

                known_view()

                box = canvas.bounding_box()
                shot = np.asarray(
                    Image.open(io.BytesIO(canvas.screenshot(timeout=60_000))).convert("L"), float
                )
                # The 3-D part: left of the control panel, below the "software WebGL" toast (HTML overlays
                # would make even a blank canvas look busy).
                h_px, w_px = shot.shape
                scene_part = shot[int(0.35 * h_px) :, : int(0.35 * w_px)]
                assert scene_part.std() > 8.0, f"canvas looks blank (grey-level std {scene_part.std():.1f})"

                # Click a quarter of the way across (clear of the control panel), on the box's face.
                x_px, y_px = 0.25 * box["width"], 0.5 * box["height"]
                ray_o, ray_d = _pixel_ray(eye_site, target_site, fov, x_px, y_px, box["width"], box["height"])
                s = (24.0 - ray_o[1]) / ray_d[1]
                expected = ray_o + s * ray_d
                assert 39.0 < expected[0] < 43.0 and 0.0 < expected[2] < 10.0  # the click is on the face
                _click_until(
                    page, box["x"] + x_px, box["y"] + y_px, lambda: session.defects.pending is not None,
                    "the pick from the click", prepare=known_view,
                )  # fmt: skip
                np.testing.assert_allclose(session.last_click[0], eye_site, atol=0.01)  # the view was used
                np.testing.assert_allclose(session.defects.pending.position_m, expected, atol=0.05)

                page.get_by_role("button", name="Add defect").click(timeout=30_000)
                _wait(lambda: len(app.store.list()) == 1, 20.0, "the defect in the store")
                rec = app.store.list()[0]
                np.testing.assert_allclose(rec.position_m, expected, atol=0.05)
                assert rec.confidence == "surface" and rec.normal == pytest.approx((0.0, -1.0, 0.0), abs=1e-6)
                _wait(lambda: rec.id in app.markers.shown_ids, 10.0, "the defect's marker")

                # "View from this frame": the browser's camera takes the frame's pose.
                frame = next(f for f in app.data.frames if f.status == "registered")
                session.frames.select(frame.frame_id)
                n0 = len(reports)
                session.frames.move_camera()
                want = o.to_scene(frame.world_from_cam[:3, 3])
                _wait(
                    lambda: any(np.allclose(p, want, atol=1e-3) for p, _ in reports[n0:]),
                    30.0,
                    "the browser camera at the frame's pose",
                )
                wxyz = next(q for p, q in reversed(reports) if np.allclose(p, want, atol=1e-3))
                axis = viser.transforms.SO3(wxyz).as_matrix()[:, 2]
                np.testing.assert_allclose(axis, frame.world_from_cam[:3, 2], atol=1e-3)

                # A pixel on the selected frame: look over the frame camera's shoulder at its highlighted
                # frustum image and click where the box shows. The fixture's images encode the pixel in the
                # colour (red = u, green = v), so the rendered colour under the mouse says which pixel the
                # click must give, independently of the frustum geometry the app mirrors.
                for label, checkbox in app.layers.items():  # nothing between the eye and the image (paths!)
                    if "paths" in label or "anchors" in label:
                        checkbox.value = False
                pose = frame.world_from_cam
                eye2 = pose[:3, 3] - 0.5 * pose[:3, 2] + 2.2 * pose[:3, 0]
                n0 = len(reports)
                with session.client.atomic():
                    cam.up_direction = tuple(-pose[:3, 1])
                    cam.position = tuple(o.to_scene(eye2))
                    cam.look_at = tuple(o.to_scene(eye2 + 5.0 * pose[:3, 2]))
                    cam.fov = fov
                _wait(
                    lambda: any(np.allclose(p, o.to_scene(eye2), atol=1e-3) for p, _ in reports[n0:]),
                    30.0,
                    "the over-the-shoulder view",
                )
                page.evaluate(TWO_FRAMES)
                x2, y2 = round(0.2 * box["width"]), round(0.62 * box["height"])
                patch = page.screenshot(
                    clip={"x": box["x"] + x2 - 1, "y": box["y"] + y2 - 1, "width": 3, "height": 3}
                )
                rgb = np.asarray(Image.open(io.BytesIO(patch)).convert("RGB"), float)[1, 1]
                u_seen, v_seen = rgb[0] / 255.0 * (W - 1), rgb[1] / 255.0 * (H - 1)
                session.defects.clear()
                _click_until(
                    page, box["x"] + x2, box["y"] + y2, lambda: session.defects.pending is not None,
                    "the pixel pick",
                )  # fmt: skip
                src = session.defects.pending_source
                assert src[0] == frame.frame_id
                assert abs(src[1] - u_seen) < 1.5 and abs(src[2] - v_seen) < 1.5, (src, u_seen, v_seen)
                # The picked point is on the box and re-projects to that pixel through the frame's K.
                pick = session.defects.pending
                c = np.linalg.inv(pose) @ np.r_[pick.position_m, 1.0]
                np.testing.assert_allclose((frame.K @ (c[:3] / c[2]))[:2], src[1:], atol=0.05)
                assert pick.hit == "mesh" and np.all(
                    np.abs(pick.position_m - BOX_CENTRE) <= BOX_EXTENTS / 2 + 1e-3
                )
            finally:
                browser.close()
    finally:
        app.close()
