"""The viewer without a browser: a tiny run in tmp_path (a box as the dense mesh, a cylinder as the
approximate structure, a ring of cameras around it), the click handlers driven with synthetic rays, results
read back from the defect store."""

from __future__ import annotations

import socket
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import trimesh
from PIL import Image
from typer.testing import CliRunner

from aerial_common.frames import look_at
from aerial_common.run.frames import FrameRecord
from aerial_common.run.layout import InputLog, RunLayout
from review.app import ReviewApp, ReviewConfig
from review.cli import app as cli_app
from review.cli import exposure_warning
from review.rundata import load_run
from review.store import DefectStore
from review.viewgeom import ImagePlane, fov_aspect, ray_hits_image, rays_hit_planes

BOX_CENTRE = np.array([41.0, 26.0, 5.0])
BOX_EXTENTS = np.array([4.0, 4.0, 10.0])  # x 39..43, y 24..28, z 0..10
W, H, F_PX = 64, 48, 50.0


def make_run(root: Path, *, mesh: bool = True, n_per_agent: int = 6) -> RunLayout:
    """A run directory: box mesh (optional), cylinder structure, 2 agents circling the box."""
    layout = RunLayout(root)
    layout.claim([InputLog("synthetic.mcap", 1, "fixture")], force=False)
    K = np.array([[F_PX, 0.0, (W - 1) / 2], [0.0, F_PX, (H - 1) / 2], [0.0, 0.0, 1.0]])
    rng = np.random.default_rng(7)
    frames = []
    statuses = ("registered", "registered", "unregistered", "not_keyframe")
    for a, agent in enumerate(("agent1", "agent2")):
        for i in range(n_per_agent):
            ang = np.radians(15.0 + 30.0 * (2 * i + a))  # never on the -y axis the model-click test uses
            eye = BOX_CENTRE + np.array([12.0 * np.cos(ang), 12.0 * np.sin(ang), -2.0 + i])
            prior = look_at(eye, BOX_CENTRE).matrix()
            status = statuses[i % len(statuses)]
            refined = None
            if status == "registered":
                refined = prior.copy()
                refined[:3, 3] += rng.normal(0.0, 0.02, 3)
            fid = f"{agent}/{i:06d}"
            rel = f"{agent}/{i:06d}.jpg"
            img = np.zeros((H, W, 3), np.uint8)
            img[..., 0] = np.linspace(0, 255, W, dtype=np.uint8)[None, :]
            img[..., 1] = np.linspace(0, 255, H, dtype=np.uint8)[:, None]
            img[..., 2] = 40 * a
            (layout.images_dir / agent).mkdir(parents=True, exist_ok=True)
            Image.fromarray(img).save(layout.images_dir / rel, quality=90)
            frames.append(
                FrameRecord(fid, agent, 2.0 * i + a, rel, W, H, K, np.zeros(4), prior, None, status, refined)
            )
    layout.publish_frames(frames)
    layout.stage_dir("ingest").mkdir(parents=True, exist_ok=True)
    layout.write_json(
        layout.site_json,
        {
            "anchors_m": {"0": [0.0, 0.0, 0.0], "1": [26.1, 0.0, 0.0], "2": [6.6, 24.8, 0.0]},
            "anchor_names": {"0": "A1", "1": "A2", "2": "A3"},
            "georeference": None,
        },
    )
    cyl = trimesh.creation.cylinder(radius=1.8, height=12.0, sections=48)  # inside the box
    cyl.apply_translation(BOX_CENTRE + [0.0, 0.0, 1.0])
    cyl.export(layout.structure_ply)
    if mesh:
        layout.dense_dir.mkdir(parents=True, exist_ok=True)
        box = trimesh.creation.box(extents=BOX_EXTENTS)
        box.apply_translation(BOX_CENTRE)
        box.export(layout.mesh_ply)
    return layout


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("review_app") / "run"
    make_run(root)
    return root


@pytest.fixture()
def app(run_dir: Path):
    a = ReviewApp(run_dir, port=0, config=ReviewConfig(poll_s=0.1))
    try:
        yield a
    finally:
        a.close()
        RunLayout(run_dir).defects_db.unlink(missing_ok=True)
        for suffix in ("-wal", "-shm"):
            Path(str(RunLayout(run_dir).defects_db) + suffix).unlink(missing_ok=True)


def test_scene_is_recentred_near_the_structure(app: ReviewApp) -> None:
    assert app.static.origin.origin_m == (41.0, 26.0, 0.0)
    assert app.static.model_kind == "mesh"
    # 10 keyframes (registered + unregistered) get frustums; the 2 not_keyframe frames are timeline-only.
    assert len(app.static.frustums) == 10 and len(app.data.frames) == 12
    assert app.wait_thumbnails(20.0)
    assert all(h.image is not None and max(h.image.shape[:2]) <= 128 for h in app.static.frustums.values())


def test_click_on_the_model_stores_a_defect_at_the_hit_point(app: ReviewApp) -> None:
    s = app.open_session()
    origin_site = np.array([41.5, 20.0, 6.0])
    pick = s.on_scene_click(
        app.static.origin.to_scene(origin_site), (0.0, 3.0, 0.0)
    )  # unnormalised on purpose
    assert pick is not None
    np.testing.assert_allclose(pick.position_m, [41.5, 24.0, 6.0], atol=1e-4)
    assert pick.confidence == "surface"
    s.defects.category.value = "crack"
    s.defects.severity.value = 4
    s.defects.note.value = "hairline | <b>not bold</b>"
    s.defects.inspector.value = "Ada <script>|x"
    rec = s.defects.add_pending()
    assert rec is not None and rec.id >= 1
    stored = app.store.get(rec.id)
    np.testing.assert_allclose(stored.position_m, [41.5, 24.0, 6.0], atol=1e-4)
    np.testing.assert_allclose(stored.normal, [0.0, -1.0, 0.0], atol=1e-6)
    assert (stored.category, stored.severity, stored.source_frame_id) == ("crack", 4, None)
    assert stored.inspector == "Ada <script>|x" and stored.note == "hairline | <b>not bold</b>"
    assert app.markers.shown_ids == [rec.id]
    # Inspector text is shown literally: no HTML, no extra table cell.
    assert "<script>" not in s.defects.table.content and "\\<script\\>\\|x" in s.defects.table.content
    assert s.defects.pending is None


def test_click_in_empty_space_or_behind_a_frustum_places_nothing(app: ReviewApp) -> None:
    s = app.open_session()
    assert s.on_scene_click(app.static.origin.to_scene([41.0, 20.0, 40.0]), (0.0, 0.0, 1.0)) is None
    assert s.defects.pending is None
    # A ray through a keyframe frustum's image towards the box: the frustum is in front, no pick.
    f = app.data.frame(app.static.frustum_ids[0])
    fov, aspect = fov_aspect(f)
    plane = ImagePlane.of(fov, aspect, app.config.scene.frustum_scale_m)
    centre_on_plane = f.world_from_cam[:3, :3] @ np.array([0.0, 0.0, plane.z]) + f.world_from_cam[:3, 3]
    start = f.world_from_cam[:3, 3] - 3.0 * f.world_from_cam[:3, 2]
    direction = centre_on_plane - start
    assert app.surface.pick_ray(start, direction) is not None
    assert s.on_scene_click(app.static.origin.to_scene(start), direction) is None


def test_pixel_on_the_selected_frame_gives_that_pixels_surface_point(app: ReviewApp) -> None:
    s = app.open_session()
    frame = next(f for f in app.data.frames if f.status == "registered")
    s.frames.select(frame.frame_id)
    assert s.frames.selected.frame_id == frame.frame_id
    u, v = 20.0, 30.0
    # The world point of pixel (u, v) on the highlighted frustum's image plane, and a click ray through it.
    fov, aspect = fov_aspect(frame)
    plane = ImagePlane.of(fov, aspect, 2.0 * app.config.scene.frustum_scale_m)
    p_cam = np.array(
        [((u + 0.5) / W * 2 - 1) * plane.half_w, ((v + 0.5) / H * 2 - 1) * plane.half_h, plane.z]
    )
    pose = frame.world_from_cam
    p_world = pose[:3, :3] @ p_cam + pose[:3, 3]
    start = pose[:3, 3] - 2.0 * pose[:3, 2] + np.array([0.3, -0.2, 0.1])
    ev = SimpleNamespace(
        ray_origin=tuple(app.static.origin.to_scene(start)), ray_direction=tuple(p_world - start)
    )
    s.frames._on_highlight_click(ev)
    pick = s.defects.pending
    assert pick is not None and s.defects.pending_source[0] == frame.frame_id
    np.testing.assert_allclose(s.defects.pending_source[1:], (u, v), atol=1e-6)
    # The picked point re-projects to the clicked pixel through the frame's own K and pose.
    cam = np.linalg.inv(pose) @ np.r_[pick.position_m, 1.0]
    uv = frame.K @ (cam[:3] / cam[2])
    np.testing.assert_allclose(uv[:2], (u, v), atol=1e-3)
    assert pick.confidence == "surface"
    rec = s.defects.add_pending()
    assert rec.source_frame_id == frame.frame_id
    np.testing.assert_allclose(rec.source_pixel, (u, v), atol=1e-6)


def test_edit_conflict_and_delete(app: ReviewApp) -> None:
    app._stop.set()  # no polling here: the edit must meet the other inspector's change, not its refresh
    app._poller.join()
    s = app.open_session()
    s.on_scene_click(app.static.origin.to_scene([40.0, 20.0, 3.0]), (0.0, 1.0, 0.0))
    rec = s.defects.add_pending()
    assert s.defects.selected.id == rec.id
    # Another inspector changes it behind this tab's back.
    other = DefectStore(app.data.layout.defects_db)
    other.update(rec.id, rec.version, severity=5)
    other.close()
    s.defects.note.value = "my edit"
    assert s.defects.save_changes() is None
    assert any(err and "changed by another" in body for _, body, err in s.notifications)
    assert app.store.get(rec.id).severity == 5
    # The refresh after the refusal loaded the new version into the form; now the edit goes through.
    assert s.defects.selected.version == rec.version + 1 and s.defects.severity.value == 5
    s.defects.note.value = "my edit"
    new = s.defects.save_changes()
    assert new is not None and new.note == "my edit" and new.severity == 5 and new.version == rec.version + 2
    assert s.defects.delete_selected()
    assert app.store.get(rec.id) is None
    assert rec.id not in app.markers.shown_ids


def test_other_processes_changes_appear_by_polling(app: ReviewApp) -> None:
    s = app.open_session()
    other = DefectStore(app.data.layout.defects_db)
    try:
        pick = app.surface.pick_ray([42.0, 20.0, 2.0], [0.0, 1.0, 0.0])
        from review.records import DefectRecord

        rec = other.add(
            DefectRecord("erosion", 2, tuple(pick.position_m), tuple(pick.normal), pick.confidence)
        )
    finally:
        other.close()
    deadline = time.monotonic() + 10.0
    while rec.id not in app.markers.shown_ids and time.monotonic() < deadline:
        time.sleep(0.05)
    assert rec.id in app.markers.shown_ids
    assert f"#{rec.id} erosion S2" in s.defects.choice.options


def test_timeline_and_agent_filter(app: ReviewApp) -> None:
    s = app.open_session()
    frames = app.data.frames
    assert [f.t_s for f in frames] == sorted(f.t_s for f in frames)
    s.frames.timeline.value = 5
    assert s.frames.selected.frame_id == frames[5].frame_id
    assert frames[5].frame_id in s.frames.info.content and "position (site, m)" in s.frames.info.content
    assert s.frames.image.image.shape == (H, W, 3)  # full resolution in the panel
    s.frames.agent.value = "agent2"
    assert s.frames.selected.agent == "agent2" and s.frames.timeline.max == 5
    s.frames.step_by(+1)
    assert s.frames.selected.frame_id == "agent2/000001"
    # An unregistered frame is still reviewable, with its UWB pose.
    s.frames.select("agent1/000002")
    assert "unregistered" in s.frames.info.content and "UWB prior" in s.frames.info.content


def test_binds_loopback_by_default(app: ReviewApp) -> None:
    assert app.host == "127.0.0.1"
    with socket.create_connection(("127.0.0.1", app.port), timeout=2.0):
        pass
    assert exposure_warning("127.0.0.1") is None and exposure_warning("::1") is None
    assert exposure_warning("localhost") is None
    assert "warning" in exposure_warning("0.0.0.0")


def test_without_a_mesh_picks_fall_back_to_the_structure(tmp_path: Path) -> None:
    make_run(tmp_path / "run", mesh=False)
    with ReviewApp(tmp_path / "run", port=0) as a:
        assert a.static.model_kind == "none"
        s = a.open_session()
        pick = s.on_scene_click(a.static.origin.to_scene([41.0, 20.0, 5.0]), (0.0, 1.0, 0.0))
        assert pick is not None and pick.confidence == "approximate" and pick.hit == "structure"
        np.testing.assert_allclose(pick.position_m[1], 26.0 - 1.8, atol=0.05)  # the cylinder's face
        # No trajectories.json: each agent's UWB path comes from its frames' prior centres.
        assert all(p.estimated is not None and p.planned is None for p in a.data.paths)


def test_bad_run_dir_is_one_line_exit_2(tmp_path: Path) -> None:
    runner = CliRunner()
    res = runner.invoke(cli_app, ["serve", str(tmp_path / "nope")])
    assert res.exit_code == 2
    assert res.output.strip().startswith("error:") and len(res.output.strip().splitlines()) == 1
    (tmp_path / "empty").mkdir()
    res = runner.invoke(cli_app, ["serve", str(tmp_path / "empty")])
    assert res.exit_code == 2 and "run.json" in res.output
    with pytest.raises(Exception, match="no such run directory"):
        load_run(tmp_path / "nope")


def test_frustum_plane_hit_matches_the_vectorised_version() -> None:
    pose = look_at([0.0, -5.0, 2.0], [0.0, 0.0, 2.0]).matrix()
    fr = SimpleNamespace(width=640, height=480, K=np.array([[500.0, 0, 319.5], [0, 500.0, 239.5], [0, 0, 1]]))
    plane = ImagePlane.of(*fov_aspect(fr), 1.0)
    o = np.array([0.2, -8.0, 2.1])
    d = np.array([0.0, 1.0, 0.0])
    u, v, dist = ray_hits_image(pose, plane, o, d, 640, 480)
    many = rays_hit_planes(pose[None], np.array([[plane.z, plane.half_w, plane.half_h]]), o, d)
    assert dist == pytest.approx(many[0]) and dist == pytest.approx(3.0 + plane.z, abs=1e-9)
    # x right in the image is +x in the site here (camera looking +y with z up): u grows with x.
    assert u > 319.5 and v < 239.5  # ray above the centre (z 2.1 > 2.0) hits the upper half


def test_selected_defect_lists_the_frames_that_see_it_and_exports(app: ReviewApp) -> None:
    import json

    from review.panels import download

    s = app.open_session()
    point = np.array([41.5, 24.0, 6.0])
    s.on_scene_click(app.static.origin.to_scene(point - [0.0, 4.0, 0.0]), (0.0, 1.0, 0.0))
    rec = s.defects.add_pending()
    assert s.defects.selected.id == rec.id
    # Independent check: the box is convex, so a frame sees the point on its -y face when the point is in
    # front of it, inside its image and viewed within 75 degrees of the face normal.
    expected = set()
    for f in app.data.frames:
        cam = np.linalg.inv(f.world_from_cam) @ np.r_[point, 1.0]
        u, v, _ = f.K @ (cam[:3] / cam[2])
        to_cam = f.world_from_cam[:3, 3] - point
        angle = np.degrees(np.arccos(-to_cam[1] / np.linalg.norm(to_cam)))
        if cam[2] > 0 and 0 <= u < W and 0 <= v < H and angle < 75.0:
            expected.add(f.frame_id)
    assert len(expected) >= 3
    assert set(s.defects.observers.options[1:]) == expected
    assert f"seen by **{len(expected)}** frames" in s.defects.observations.content
    assert s.defects.crop.image.shape[:2] != (32, 32)  # the best view's crop replaced the placeholder
    s.defects.observers.value = sorted(expected)[0]
    assert s.frames.selected.frame_id == sorted(expected)[0]

    name, data = download(s, "json")
    assert name.endswith(".json") and s.downloads[-1] == (name, len(data))
    doc = json.loads(data)
    assert rec.id in [d["id"] for d in doc["defects"]]
    assert download(s, "geojson") is None  # the fixture has no georeference
    assert s.notifications[-1][2] is True and "georeference" in s.notifications[-1][1].lower()


def test_serving_beyond_loopback_warns(run_dir: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import review.app

    seen = {}

    def fake_serve(run, host, port, inspector, on_ready):  # stands in for review.app.serve
        seen.update(run=run, host=host, port=port)

    monkeypatch.setattr(review.app, "serve", fake_serve)
    res = CliRunner().invoke(cli_app, ["serve", str(run_dir), "--host", "0.0.0.0", "--port", "9000"])
    assert res.exit_code == 0 and "warning: serving on 0.0.0.0" in res.output
    assert seen == {"run": run_dir, "host": "0.0.0.0", "port": 9000}
    res = CliRunner().invoke(cli_app, ["serve", str(run_dir)])
    assert res.exit_code == 0 and "warning" not in res.output and seen["host"] == "127.0.0.1"


@pytest.mark.parametrize(
    ("host", "fragment"),
    [
        ("nosuchhost.invalid", "--host nosuchhost.invalid: cannot resolve this name"),
        ("192.0.2.99", "--host 192.0.2.99: cannot listen on 192.0.2.99: "),  # a documentation address
    ],
)
def test_a_host_that_cannot_be_bound_fails_in_one_line(
    run_dir: Path, monkeypatch: pytest.MonkeyPatch, host: str, fragment: str
) -> None:
    import review.app

    def never(*args, **kwargs):
        raise AssertionError("the server started")

    monkeypatch.setattr(review.app, "serve", never)
    res = CliRunner().invoke(cli_app, ["serve", str(run_dir), "--host", host, "--port", "0"])
    assert res.exit_code == 2, res.output
    lines = res.output.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"error: {fragment}"), res.output


def test_sigterm_stops_the_server_cleanly(run_dir: Path) -> None:
    import os
    import signal
    import subprocess
    import sys

    code = "from review.cli import app; app()"
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
    proc = subprocess.Popen(
        [sys.executable, "-c", code, "serve", str(run_dir), "--port", "0"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
    )  # fmt: skip
    try:
        assert proc.stdout is not None
        for line in proc.stdout:
            if "Ctrl-C to stop" in line:
                break
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=30)
    finally:
        proc.kill()
    assert proc.returncode == 0, err
    assert "Traceback" not in err and "review: stopped" in err


@pytest.mark.parametrize("kind", ["web_mesh", "sparse"])
def test_model_fallbacks_are_drawn_recentred(tmp_path: Path, kind: str) -> None:
    layout = make_run(tmp_path / "run", mesh=False, n_per_agent=2)
    box = trimesh.creation.box(extents=BOX_EXTENTS)
    box.apply_translation(BOX_CENTRE)
    if kind == "web_mesh":  # the dense stage writes the browser's GLB beside the full mesh
        layout.dense_dir.mkdir(parents=True, exist_ok=True)
        box.export(layout.web_mesh)
        box.export(layout.mesh_ply)
    else:
        layout.sfm_dir.mkdir(parents=True, exist_ok=True)
        pts, _ = trimesh.sample.sample_surface(box, 20000, seed=3)
        trimesh.PointCloud(pts, colors=np.tile([200, 90, 40, 255], (len(pts), 1))).export(layout.points_ply)
    with ReviewApp(tmp_path / "run", port=0) as a:
        assert a.static.model_kind == kind
        if kind == "sparse":
            assert a.static.model.precision == "float32"
            np.testing.assert_allclose(
                a.static.model.points.mean(axis=0) + a.static.origin.vec, pts.mean(axis=0), atol=1e-3
            )
        # Clicks land on the reconstruction (in front of the structure model), back in the site frame.
        pick = a.open_session().on_scene_click(a.static.origin.to_scene([41.5, 20.0, 6.0]), (0.0, 1.0, 0.0))
        assert pick is not None and pick.hit == ("mesh" if kind == "web_mesh" else "points"), pick
        assert abs(pick.position_m[1] - 24.0) < (1e-3 if kind == "web_mesh" else 0.1)


def test_paths_come_from_trajectories_json_when_present(tmp_path: Path) -> None:
    layout = make_run(tmp_path / "run", mesh=False, n_per_agent=2)
    planned = [[30.0, 20.0, 2.0], [35.0, 15.0, 4.0], [45.0, 15.0, 4.0]]
    est = {
        "t_s": [0.0, 1.0],
        "position_m": [[30.1, 20.0, 2.0], [35.0, 15.1, 4.0]],
        "q_xyzw": [[0, 0, 0, 1]] * 2,
    }
    layout.write_json(
        layout.trajectories_json,
        {"frame": "site", "agents": {"agent1": {"planned": {"position_m": planned}, "estimated": est}}},
    )
    paths = {p.agent: p for p in load_run(layout.root).paths}
    np.testing.assert_allclose(paths["agent1"].planned.position_m, planned)
    np.testing.assert_allclose(paths["agent1"].estimated.position_m, est["position_m"])
    np.testing.assert_allclose(paths["agent1"].estimated.t_s, est["t_s"])
    # agent2 is not in the file: its UWB path falls back to its frames' prior centres; refined from SfM.
    frames2 = [f for f in load_run(layout.root).frames if f.agent == "agent2"]
    np.testing.assert_allclose(paths["agent2"].estimated.position_m, [f.centre_prior_m for f in frames2])
    assert paths["agent2"].planned is None
    np.testing.assert_allclose(
        paths["agent1"].refined.position_m,
        [f.world_from_cam_refined[:3, 3] for f in load_run(layout.root).frames if f.agent == "agent1"],
    )
