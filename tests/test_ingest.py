"""Ingest of flight logs: the MCAP index, topic discovery by schema (Foxglove protobuf and JSON, ROS 2), pose
interpolation and the camera-centre covariance against analytic truth, images written byte for byte,
site data and truth, and every kind of bad input (truncated, damaged, not MCAP, no images, no poses, no
calibration, undecodable images, the same log twice).

`write_mission_log` (also used by tests/test_recon_cli.py) writes a small contract log with flightsim's
McapLogWriter: each agent flies a straight line at constant speed while yawing at a constant rate, so
linear position interpolation and slerp are exact between pose samples and the expected camera pose at
any image stamp is known in closed form.
"""

from __future__ import annotations

import base64
import json
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import pytest
import trimesh
from mcap.writer import Writer as McapWriter
from scipy.spatial.transform import Rotation

from aerial_common import logcontract as lc
from aerial_common.errors import InputFileError
from aerial_common.frames import RigidTransform, body_from_cam, rot_z
from aerial_common.run.frames import read_frames_json
from aerial_common.run.layout import RunLayout
from flightsim.interfaces import BodyState, NavEstimate
from flightsim.log.writer import LogRates, McapLogWriter
from recon import mcap_reader as mr
from recon.frame_tree import TransformTree
from recon.ingest import IngestConfig, describe_log, ingest
from recon.poses import PoseTrack, camera_centre_covariance
from recon.sources import plan_sources
from tests.fixtures.ros2_log import split_extrinsic, write_ros2_log

ANCHORS = {0: (0.0, 0.0, 0.0), 1: (26.1, 0.0, 0.0), 2: (6.6, 24.8, 0.0), 3: (19.5, 18.2, 0.0)}
SITE = lc.SiteInfo(anchors_m=ANCHORS, mission="ingest-test", seed=1, simulator="test")
K = np.array([[150.0, 0.0, 79.5], [0.0, 150.0, 59.5], [0.0, 0.0, 1.0]])
D = np.array([0.01, -0.02, 0.0, 0.0, 0.001])
W, H = 160, 120
EXTRINSIC = body_from_cam(np.deg2rad(10.0), (0.5, 0.2, -0.3))
TRUTH_OFFSET_M = np.array([0.3, -0.2, 0.1])  # truth = estimate + this, so scoring sees a known error
COV6 = np.diag([0.02, 0.03, 0.05, 0.04, 0.03, 0.05]) ** 2  # m², rad²; rotation about the site axes


def body_pose(agent_idx: int, t: float) -> tuple[np.ndarray, np.ndarray]:
    """Estimated site_from_body: a straight line at 0.8 m/s, yawing at 0.3 rad/s."""
    p0 = np.array([5.0 + 3.0 * agent_idx, -4.0, 6.0 + agent_idx])
    v = np.array([0.6, 0.4, 0.3 + 0.1 * agent_idx])
    return p0 + v * t, rot_z(0.2 + agent_idx + 0.3 * t)


def expected_world_from_cam(agent_idx: int, t: float, truth: bool = False) -> np.ndarray:
    p, r = body_pose(agent_idx, t)
    m = np.eye(4)
    m[:3, :3], m[:3, 3] = r, p + (TRUTH_OFFSET_M if truth else 0.0)
    return m @ EXTRINSIC.matrix()


def noise_jpeg(rng: np.random.Generator, w: int = W, h: int = H) -> bytes:
    ok, buf = cv2.imencode(
        ".jpg", rng.integers(0, 256, (h, w, 3), dtype=np.uint8), [cv2.IMWRITE_JPEG_QUALITY, 80]
    )
    assert ok
    return buf.tobytes()


@dataclass
class MissionLog:
    paths: list[Path]
    agents: list[str]
    image_times: dict[str, list[float]]
    jpegs: dict[str, list[bytes]] = field(repr=False)


def write_mission_log(
    path: Path,
    *,
    agents: tuple[str, ...] = ("agent1",),
    duration_s: float = 2.0,
    image_dt_s: float = 0.25,
    pose_dt_s: float = 0.1,
    calibration: bool = True,
    poses: bool = True,
    extrinsic: bool = True,
    truth: bool = True,
    bad_images: dict[int, bytes] | None = None,
    jpegs: dict[str, list[bytes]] | None = None,
    pose_of=body_pose,
    truth_of=None,
    cov6: np.ndarray = COV6,
    pose_end_s: float | None = None,
    camera: tuple[np.ndarray, np.ndarray, int, int] = (K, D, W, H),
    seed: int = 0,
    **writer_kw,
) -> MissionLog:
    """A contract log; images sit half-way between pose samples. `bad_images` replaces image k of every
    agent; `jpegs` gives the frames to log (else noise); `pose_of(agent_idx, t)` is the estimated body
    pose (logged with covariance `cov6`), `truth_of` the true one (default: the estimate shifted by
    TRUTH_OFFSET_M); estimates stop after `pose_end_s` when given; `camera` = (K, D, width, height)."""
    rng = np.random.default_rng(seed)
    n_img = int(round(duration_s / image_dt_s))
    img_t = [image_dt_s * (k + 0.5) for k in range(n_img)]
    n_pose = int(round(duration_s / pose_dt_s)) + 2
    sent = {a: list(jpegs[a]) if jpegs else [noise_jpeg(rng) for _ in range(n_img)] for a in agents}
    for a in agents:
        for k, data in (bad_images or {}).items():
            sent[a][k] = data
    kw = {"rates": LogRates(estimate_hz=0.0, nav_state_hz=0.0, truth_hz=0.0, imu_hz=0.0), **writer_kw}
    with McapLogWriter(
        path, site=SITE, agents=list(agents), ground_truth=truth, attitude_error_frame="site", **kw
    ) as log:
        mesh = trimesh.creation.cylinder(radius=2.0, height=10.0, sections=12)
        log.structure_model(mesh)
        log.defects_truth(
            [
                {
                    "id": "D1",
                    "category": "crack",
                    "severity": 3,
                    "position_m": [1.0, 2.0, 3.0],
                    "normal": [1, 0, 0],
                    "extent_m": 0.2,
                }
            ]
        )
        for a in agents:
            if calibration:
                log.camera_calibration(a, 0.0, *camera)
            if extrinsic:
                log.camera_extrinsic(a, EXTRINSIC)
            plan_xyz = np.column_stack([np.linspace(0, 4, 9), np.full(9, 1.0 + len(a)), np.linspace(1, 3, 9)])
            log.planned_path(a, 0.0, plan_xyz, np.zeros(9))
        events = sorted(
            [(k * pose_dt_s, 0, k) for k in range(n_pose)] + [(t, 1, k) for k, t in enumerate(img_t)]
        )
        cov15 = np.eye(15) * 1e-3
        cov15[np.ix_(np.r_[0:3, 6:9], np.r_[0:3, 6:9])] = cov6
        for t, kind, k in events:
            for i, a in enumerate(agents):
                if kind == 1:
                    log.image(a, t, sent[a][k])
                    continue
                p, r = pose_of(i, t)
                if truth:
                    tp, tr = truth_of(i, t) if truth_of else (p + TRUTH_OFFSET_M, r)
                    log.truth(a, BodyState(t=t, position_m=tp, world_from_body=tr))
                if poses and (pose_end_s is None or t <= pose_end_s + 1e-9):
                    est = NavEstimate(t, p, np.zeros(3), r, np.zeros(3), np.zeros(3), cov15)
                    log.estimate(a, est)
    paths = [lc.per_agent_path(path, a) for a in agents] if writer_kw.get("split_per_agent") else [path]
    return MissionLog(paths, list(agents), {a: img_t for a in agents}, sent)


@pytest.fixture(scope="module")
def two_agents(tmp_path_factory: pytest.TempPathFactory) -> tuple[MissionLog, RunLayout, object]:
    root = tmp_path_factory.mktemp("ingest")
    log = write_mission_log(root / "mission.mcap", agents=("agent1", "agent2"))
    layout = RunLayout(root / "run")
    out = ingest(log.paths, layout, IngestConfig())
    return log, layout, out


# --------------------------------------------------------------------------- the index


def test_index_comes_from_the_summary(two_agents) -> None:
    log, _, _ = two_agents
    idx = mr.read_index(log.paths[0])
    assert idx.indexed and not idx.truncated and idx.fingerprint.startswith("summary-sha256:")
    img = idx.channels["/agent1/camera/image"]
    assert img.kind == mr.KIND_IMAGE and img.count == len(log.image_times["agent1"])
    assert idx.channels["/agent2/pose"].kind == mr.KIND_POSE and idx.channels["/agent2/pose"].count == 22
    assert idx.channels["/tf_static"].kind == mr.KIND_TRANSFORM
    assert lc.METADATA_SITE in idx.metadata and {a.name for a in idx.attachments} >= {
        lc.ATTACHMENT_STRUCTURE_PLY
    }
    # Time range from the statistics: the mission start to the last pose sample.
    assert idx.start_ns == SITE.start_ns and idx.duration_s == pytest.approx(2.1, abs=1e-6)


def test_plan_pairs_topics_by_namespace(two_agents) -> None:
    log, _, _ = two_agents
    plan = plan_sources(mr.read_index(log.paths[0]), IngestConfig())
    assert [(s.agent, s.image_topic, s.calibration_topic, s.pose_topic, s.truth_topic) for s in plan] == [
        (a, f"/{a}/camera/image", f"/{a}/camera/calibration", f"/{a}/pose", f"/truth/{a}/pose")
        for a in ("agent1", "agent2")
    ]
    assert plan[0].pose_schema == lc.SCHEMA_POSE_WITH_COV  # preferred over /agent1/tf and /truth/...


# --------------------------------------------------------------------------- frames


def test_priors_are_interpolated_poses_with_the_extrinsic(two_agents) -> None:
    log, layout, out = two_agents
    assert out.has_priors and not out.warnings
    frames = {f.frame_id: f for f in out.frames}
    assert len(frames) == 2 * len(log.image_times["agent1"])
    for i, a in enumerate(log.agents):
        for k, t in enumerate(log.image_times[a]):
            f = frames[f"{a}/{k:06d}"]
            assert f.t_s == pytest.approx(t, abs=1e-9) and f.agent == a
            # Images lie half-way between pose samples: exact only if interpolation is linear + slerp.
            np.testing.assert_allclose(f.world_from_cam_prior, expected_world_from_cam(i, t), atol=1e-9)
            np.testing.assert_allclose(f.K, K)
            np.testing.assert_allclose(f.dist, D)
            assert (f.width, f.height, f.status) == (W, H, "pending")
    assert read_frames_json(layout.ingest_frames) == out.frames


def test_images_are_the_logged_bytes(two_agents) -> None:
    log, layout, out = two_agents
    for f in out.frames:
        a, k = f.frame_id.split("/")
        assert f.image_path == f"{a}/{k}.jpg"
        assert layout.image(f).read_bytes() == log.jpegs[a][int(k)]
    assert not layout.images_tmp_dir.exists()


def test_camera_centre_covariance_matches_sampling(two_agents) -> None:
    """Σ_c = A Σ6 Aᵀ checked against Monte Carlo: perturb the body pose with site-frame errors
    (R_true = Exp(δθ) R) and look where the camera centre goes."""
    _, _, out = two_agents
    f = out.frames[3]
    t = f.t_s
    p, r = body_pose(0, t)
    lever = EXTRINSIC.translation
    rng = np.random.default_rng(5)
    d = rng.multivariate_normal(np.zeros(6), COV6, size=40000)
    c = p + d[:, :3] + Rotation.from_rotvec(d[:, 3:]).apply(r @ lever)
    sampled = np.cov(c.T)
    np.testing.assert_allclose(f.position_cov_prior, sampled, atol=0.05 * np.abs(sampled).max())
    np.testing.assert_allclose(f.position_cov_prior, camera_centre_covariance(COV6, r, lever), atol=1e-12)
    assert not np.allclose(f.position_cov_prior, COV6[:3, :3], atol=1e-5)  # the lever arm matters here


def test_site_structure_and_truth(two_agents) -> None:
    log, layout, out = two_agents
    site = json.loads(layout.site_json.read_text())
    assert site["anchors_m"]["1"] == [26.1, 0.0, 0.0] and site["mission"] == "ingest-test"
    assert layout.structure_ply.read_bytes().startswith(b"ply")
    truth = json.loads(layout.truth_json.read_text())
    assert truth["defects"][0]["id"] == "D1"
    for i, a in enumerate(log.agents):
        for k, t in enumerate(log.image_times[a]):
            got = np.asarray(truth["world_from_cam"][f"{a}/{k:06d}"])
            np.testing.assert_allclose(got, expected_world_from_cam(i, t, truth=True), atol=1e-9)
    assert out.report["ground_truth"] and out.report["frames"] == len(out.frames)


def test_trajectories_keep_the_plan_and_the_estimate(two_agents) -> None:
    log, layout, _ = two_agents
    doc = json.loads(layout.trajectories_json.read_text())
    assert doc["frame"] == "site" and sorted(doc["agents"]) == log.agents
    for i, a in enumerate(log.agents):
        planned = np.asarray(doc["agents"][a]["planned"]["position_m"])
        np.testing.assert_allclose(planned[:, 1], 1.0 + len(a), atol=1e-6)
        assert planned.shape == (9, 3) and planned[-1, 0] == pytest.approx(4.0, abs=1e-6)
        est = doc["agents"][a]["estimated"]
        t = np.asarray(est["t_s"])
        # Thinned to <= 5 Hz (poses at 10 Hz); the last pose is always kept.
        assert len(t) >= 3 and np.all(np.diff(t[:-1]) >= 0.2 - 1e-6) and t[-1] == pytest.approx(2.1)
        for tk, pk in zip(t, est["position_m"]):
            np.testing.assert_allclose(pk, body_pose(i, tk)[0], atol=1e-3)


def test_time_offset_shifts_the_pose_lookup(tmp_path: Path) -> None:
    log = write_mission_log(tmp_path / "m.mcap", truth=False)
    out = ingest(log.paths, RunLayout(tmp_path / "run"), IngestConfig(time_offset_s=0.05))
    for k, f in enumerate(out.frames):
        t = log.image_times["agent1"][k]
        np.testing.assert_allclose(f.world_from_cam_prior, expected_world_from_cam(0, t + 0.05), atol=1e-9)
        assert f.t_s == pytest.approx(t)  # the frame keeps its own capture time


def test_split_logs_merge_and_duplicates_are_refused(tmp_path: Path) -> None:
    log = write_mission_log(tmp_path / "m.mcap", agents=("agent1", "agent2"), split_per_agent=True)
    assert [p.name for p in log.paths] == ["m_agent1.mcap", "m_agent2.mcap"]
    out = ingest(log.paths, RunLayout(tmp_path / "run"), IngestConfig())
    assert sorted({f.agent for f in out.frames}) == ["agent1", "agent2"] and not out.warnings
    with pytest.raises(InputFileError, match="given twice"):
        ingest([log.paths[0], log.paths[0]], RunLayout(tmp_path / "run2"), IngestConfig())
    # Two flights of the same agent: the second one's frames get their own name.
    other = write_mission_log(tmp_path / "other.mcap", seed=9)
    out2 = ingest([log.paths[0], other.paths[0]], RunLayout(tmp_path / "run3"), IngestConfig())
    assert sorted({f.agent for f in out2.frames}) == ["agent1", "agent1_2"]
    assert any("also appears in an earlier log" in w for w in out2.warnings)


# --------------------------------------------------------------------------- ROS 2 and JSON logs


def test_odometry_of_the_optical_frame_is_taken_as_the_camera_pose(tmp_path: Path) -> None:
    """Odometry whose child is the image's own frame, no /tf_static: the poses are the camera's
    (identity mount), not the body's with the default mount, and ingest does not warn about the mount."""
    rng = np.random.default_rng(4)
    t0, imgs, poses = _ros2_inputs(rng)
    path = write_ros2_log(
        tmp_path / "cam.mcap", images=imgs, poses=poses, body_from_cam=EXTRINSIC, K=K, D=D, width=W,
        height=H, pose_kind="odometry", with_tf_static=False, odometry_child="drone1/camera_optical_frame",
    )  # fmt: skip
    out = ingest([path], RunLayout(tmp_path / "run"), IngestConfig())
    assert not any("/tf_static" in w for w in out.warnings)
    rep = out.report["agents"][0]
    assert rep["extrinsic_source"] == "the pose is the camera's" and "the camera" in rep["pose_semantics"]
    for (t_ns, _), f in zip(imgs, out.frames):
        p, r = body_pose(0, (t_ns - t0) * 1e-9)
        np.testing.assert_allclose(f.world_from_cam_prior[:3, :3], r, atol=1e-9)
        np.testing.assert_allclose(f.world_from_cam_prior[:3, 3], p, atol=1e-9)


def _ros2_inputs(rng: np.random.Generator, n_img: int = 6):
    t0 = 1_700_000_000 * 10**9
    imgs = [(t0 + int((0.2 * k + 0.15) * 1e9), noise_jpeg(rng)) for k in range(n_img)]
    poses = []
    for k in range(int(0.2 * n_img / 0.1) + 3):
        p, r = body_pose(0, 0.1 * k)
        poses.append((t0 + int(0.1 * k * 1e9), p, Rotation.from_matrix(r).as_quat(), COV6))
    return t0, imgs, poses


@pytest.mark.parametrize("pose_kind", ["pose", "odometry"])
def test_ros2_log(tmp_path: Path, pose_kind: str) -> None:
    rng = np.random.default_rng(2)
    t0, imgs, poses = _ros2_inputs(rng)
    path = write_ros2_log(
        tmp_path / "ros2.mcap",
        images=imgs,
        poses=poses,
        body_from_cam=EXTRINSIC,
        K=K,
        D=D,
        width=W,
        height=H,
        pose_kind=pose_kind,
    )
    plan = plan_sources(mr.read_index(path), IngestConfig())
    topic = "/drone1/pose" if pose_kind == "pose" else "/drone1/odom"
    assert [(s.agent, s.pose_topic, s.calibration_topic) for s in plan] == [
        ("drone1", topic, "/drone1/camera/camera_info")
    ]
    layout = RunLayout(tmp_path / "run")
    out = ingest([path], layout, IngestConfig())
    # "map" is taken as the site frame, and said so; nothing else is wrong with this log.
    assert len(out.warnings) == 1 and "'map'" in out.warnings[0]
    assert len(out.frames) == len(imgs)
    for (t_ns, data), f in zip(imgs, out.frames):
        t = (t_ns - t0) * 1e-9
        # The extrinsic is the product of the two /tf_static links (base_link -> camera_link -> optical).
        np.testing.assert_allclose(f.world_from_cam_prior, expected_world_from_cam(0, t), atol=1e-9)
        np.testing.assert_allclose(f.K, K)
        assert layout.image(f).read_bytes() == data and f.position_cov_prior is not None


def test_ros2_without_namespace_tf_or_calibration(tmp_path: Path) -> None:
    rng = np.random.default_rng(3)
    _, imgs, poses = _ros2_inputs(rng, n_img=4)
    path = write_ros2_log(
        tmp_path / "flight_07.mcap", images=imgs, poses=poses, body_from_cam=EXTRINSIC, K=K, D=D, width=W,
        height=H, namespace="", pose_kind="odometry", with_calibration=False, with_tf_static=False,
    )  # fmt: skip
    out = ingest([path], RunLayout(tmp_path / "run"), IngestConfig(default_camera_tilt_down_deg=10.0))
    assert {f.agent for f in out.frames} == {"flight_07"}  # no namespace: named after the file
    assert all(f.K is None for f in out.frames)
    assert any("self-calibrates" in w for w in out.warnings)
    assert any("configured default" in w for w in out.warnings)
    # The default extrinsic (forward camera tilted 10°, no offset) replaces the missing /tf_static.
    f = out.frames[0]
    p, r = body_pose(0, f.t_s)
    np.testing.assert_allclose(f.world_from_cam_prior[:3, :3], r @ EXTRINSIC.rotation.as_matrix(), atol=1e-9)
    np.testing.assert_allclose(f.world_from_cam_prior[:3, 3], p, atol=1e-9)


def test_raw_ros2_image_becomes_png(tmp_path: Path) -> None:
    rng = np.random.default_rng(4)
    t0, _, poses = _ros2_inputs(rng, n_img=3)
    rgb = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
    path = write_ros2_log(
        tmp_path / "raw.mcap", images=[], poses=poses, body_from_cam=EXTRINSIC, K=K, D=D, width=W, height=H,
        raw_images=[(t0 + int(0.25e9), rgb)],
    )  # fmt: skip
    layout = RunLayout(tmp_path / "run")
    out = ingest([path], layout, IngestConfig())
    (f,) = out.frames
    assert f.image_path.endswith(".png")
    back = cv2.cvtColor(cv2.imread(str(layout.image(f))), cv2.COLOR_BGR2RGB)
    np.testing.assert_array_equal(back, rgb)


def test_foxglove_json_log(tmp_path: Path) -> None:
    """Foxglove schemas in JSON encoding: bytes as base64, times as {sec, nsec}."""
    rng = np.random.default_rng(6)
    path = tmp_path / "json.mcap"
    t0 = SITE.start_ns
    with open(path, "wb") as fh:
        w = McapWriter(fh)
        w.start()
        ids = {}
        channels = (
            ("/cam1/image", "foxglove.CompressedImage"),
            ("/cam1/pose", "foxglove.PoseInFrame"),
            ("/cam1/calibration", "foxglove.CameraCalibration"),
        )
        for topic, schema in channels:
            sid = w.register_schema(schema, "jsonschema", b"{}")
            ids[topic] = w.register_channel(topic, "json", sid)

        def put(topic: str, t_ns: int, msg: dict) -> None:
            w.add_message(ids[topic], log_time=t_ns, data=json.dumps(msg).encode(), publish_time=t_ns)

        def ts(t_ns: int) -> dict:
            return {"sec": t_ns // 10**9, "nsec": t_ns % 10**9}

        calib = {"timestamp": ts(t0), "frame_id": "cam1/camera", "width": W, "height": H}
        calib.update({"distortion_model": "plumb_bob", "D": D.tolist(), "K": K.ravel().tolist()})
        put("/cam1/calibration", t0, calib)
        jpgs = []
        for k in range(12):
            t = t0 + k * 10**8
            p, r = body_pose(0, k * 0.1)
            q = Rotation.from_matrix(r).as_quat()
            pose = {"position": dict(zip("xyz", p)), "orientation": dict(zip("xyzw", q))}
            put("/cam1/pose", t, {"timestamp": ts(t), "frame_id": "site", "pose": pose})
            if k % 3 == 1:
                jpgs.append(noise_jpeg(rng))
                data = base64.b64encode(jpgs[-1]).decode()
                t_img = t + 5 * 10**7
                img = {"timestamp": ts(t_img), "frame_id": "cam1/camera", "format": "jpeg", "data": data}
                put("/cam1/image", t_img, img)
        w.finish()
    layout = RunLayout(tmp_path / "run")
    out = ingest([path], layout, IngestConfig())
    assert [f.agent for f in out.frames] == ["cam1"] * 4
    assert [layout.image(f).read_bytes() for f in out.frames] == jpgs
    f = out.frames[1]
    # No /tf_static in this log: the configured default extrinsic (a forward camera, no offset) applies.
    p, r = body_pose(0, 0.45)
    want = np.eye(4)
    want[:3, :3], want[:3, 3] = r, p
    np.testing.assert_allclose(f.world_from_cam_prior, want @ body_from_cam(0.0).matrix(), atol=1e-9)
    assert f.t_s == pytest.approx(0.45)
    assert f.position_cov_prior is None and not out.report["ground_truth"]


# --------------------------------------------------------------------------- bad input


def test_not_mcap_and_missing(tmp_path: Path) -> None:
    bad = tmp_path / "notes.mcap"
    bad.write_text("this is not a flight log\n")
    with pytest.raises(InputFileError, match=r"notes.mcap: not an MCAP file"):
        mr.read_index(bad)
    with pytest.raises(InputFileError, match="no such file"):
        mr.read_index(tmp_path / "nope.mcap")
    with pytest.raises(InputFileError, match="is a directory"):
        mr.read_index(tmp_path)


def test_truncated_log_is_salvaged(tmp_path: Path) -> None:
    log = write_mission_log(tmp_path / "m.mcap", duration_s=4.0, chunk_size_bytes=4096, truth=False)
    data = log.paths[0].read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(0.6 * len(data))])
    idx = mr.read_index(cut)
    assert idx.truncated and not idx.indexed and idx.estimated_total >= idx.message_count > 0
    out = ingest([cut], RunLayout(tmp_path / "run"), IngestConfig())
    (w,) = [w for w in out.warnings if w.endswith("log is truncated")]
    assert w.startswith(f"{cut}: read ") and " of ~" in w and w.endswith("messages; log is truncated")
    n_read = out.report["logs"][0]["messages_read"]
    assert 0 < n_read < idx.estimated_total * 1.01
    assert 0 < len(out.frames) < len(log.image_times["agent1"])
    # What was read is right: the salvaged frames carry the same poses as in the full log.
    for f in out.frames:
        k = int(f.frame_id.split("/")[1])
        np.testing.assert_allclose(
            f.world_from_cam_prior, expected_world_from_cam(0, log.image_times["agent1"][k]), atol=1e-9
        )


def test_damaged_chunk_is_skipped(tmp_path: Path) -> None:
    log = write_mission_log(
        tmp_path / "m.mcap", duration_s=4.0, chunk_size_bytes=4096, truth=False, compression=None
    )
    data = bytearray(log.paths[0].read_bytes())
    data[len(data) // 2] ^= 0xFF
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    out = ingest([bad], RunLayout(tmp_path / "run"), IngestConfig())
    (w,) = [w for w in out.warnings if "damaged chunk" in w]
    assert "read " in w and " of " in w and "~" not in w  # the summary knows the exact count
    assert len(out.frames) >= len(log.image_times["agent1"]) - 2


def test_no_image_topic_lists_the_topics(tmp_path: Path) -> None:
    path = tmp_path / "poses.mcap"
    with McapLogWriter(path, site=SITE, agents=["agent1"]) as logw:
        for k in range(5):
            p, r = body_pose(0, 0.1 * k)
            logw.estimate(
                "agent1", NavEstimate(0.1 * k, p, np.zeros(3), r, np.zeros(3), np.zeros(3), np.eye(15))
            )
    with pytest.raises(
        InputFileError, match=r"poses.mcap: no image topic.*topics: .*/agent1/pose \(geometry_msgs"
    ):
        ingest([path], RunLayout(tmp_path / "run"), IngestConfig())
    d = describe_log(path, IngestConfig())
    assert not d.sources and "no image topic" in d.problem


def test_no_pose_topic_runs_without_priors(tmp_path: Path) -> None:
    log = write_mission_log(tmp_path / "m.mcap", poses=False, truth=False)
    out = ingest(log.paths, RunLayout(tmp_path / "run"), IngestConfig())
    assert not out.has_priors and len(out.frames) == len(log.image_times["agent1"])
    assert any("no pose topic" in w and "not metric" in w for w in out.warnings)


def test_no_calibration_means_self_calibration(tmp_path: Path) -> None:
    log = write_mission_log(tmp_path / "m.mcap", calibration=False, truth=False)
    out = ingest(log.paths, RunLayout(tmp_path / "run"), IngestConfig())
    assert all(f.K is None for f in out.frames)
    assert any("no camera calibration" in w and "self-calibrates" in w for w in out.warnings)


def test_undecodable_images_are_skipped_and_counted(tmp_path: Path) -> None:
    rng = np.random.default_rng(8)
    good = noise_jpeg(rng)
    bad = {1: b"\xff\xd8" + b"\x00garbage" * 50, 4: good[: len(good) // 2]}  # not a JPEG; a cut-off JPEG
    log = write_mission_log(tmp_path / "m.mcap", bad_images=bad, truth=False)
    layout = RunLayout(tmp_path / "run")
    out = ingest(log.paths, layout, IngestConfig())
    n = len(log.image_times["agent1"])
    assert len(out.frames) == n - 2 and {f.frame_id for f in out.frames}.isdisjoint(
        {"agent1/000001", "agent1/000004"}
    )
    (w,) = [w for w in out.warnings if "undecodable" in w]
    assert f"2 of {n} images undecodable" in w
    assert not (layout.images_dir / "agent1" / "000001.jpg").exists()


def test_frames_beyond_the_pose_stream_are_left_out(tmp_path: Path) -> None:
    log = write_mission_log(tmp_path / "m.mcap", truth=False, pose_end_s=1.0)
    out = ingest(log.paths, RunLayout(tmp_path / "run"), IngestConfig(max_pose_gap_s=0.2))
    # Poses end at 1.0 s; images at 0.125, 0.375, ... 1.875 s: those after 1.05 s (max_pose_hold_s) go.
    kept = [t for t in log.image_times["agent1"] if t <= 1.05]
    assert [f.t_s for f in out.frames] == pytest.approx(kept)
    n_out = len(log.image_times["agent1"]) - len(kept)
    assert any(f"{n_out} of 8 frames have no pose" in w for w in out.warnings)
    with pytest.raises(InputFileError, match="no usable frames"):
        ingest(log.paths, RunLayout(tmp_path / "run2"), IngestConfig(time_offset_s=-5.0))


# --------------------------------------------------------------------------- helpers


def _track(ts_s: list[float]) -> PoseTrack:
    msgs = []
    for t in ts_s:
        p, r = body_pose(0, t)
        msgs.append(
            mr.PoseMsg(
                "/p",
                int(t * 1e9),
                int(t * 1e9),
                "site",
                "",
                p,
                Rotation.from_matrix(r).as_quat(),
                COV6 * (1 + t),
            )
        )
    return PoseTrack.from_messages(msgs)


def test_pose_track_interpolates_holds_and_refuses_gaps() -> None:
    track = _track([0.0, 0.1, 0.2, 1.2, 1.3])  # a 1 s gap between 0.2 and 1.2
    q = np.array([0.05, 0.15, 0.7, 1.25, 1.32, -0.02, 1.5])
    valid, pos, rot, cov = track.sample((q * 1e9).astype(np.int64), max_gap_s=0.2, max_hold_s=0.05)
    np.testing.assert_array_equal(valid, [True, True, False, True, True, True, False])
    for k in (0, 1, 3):
        p, r = body_pose(0, q[k])
        np.testing.assert_allclose(pos[k], p, atol=1e-9)
        np.testing.assert_allclose(rot[k].as_matrix(), r, atol=1e-9)
        # Covariances grow linearly with t here: interpolation is exact.
        np.testing.assert_allclose(cov[k], COV6 * (1 + q[k]), atol=1e-12)
    np.testing.assert_allclose(pos[4], body_pose(0, 1.3)[0], atol=1e-9)  # held within max_hold_s


def test_static_tree_composes_chains() -> None:
    a, b = split_extrinsic(EXTRINSIC)

    def msg(parent: str, child: str, t: RigidTransform) -> mr.TransformMsg:
        return mr.TransformMsg("/tf_static", 0, 0, parent, child, t.translation, t.quat_xyzw)

    tree = TransformTree([msg("d/base_link", "d/camera_link", a), msg("d/camera_link", "d/optical", b)])
    root, t = tree.chain_at("d/optical", "d/base_link", np.zeros(2, dtype=np.int64))
    assert root == "d/base_link" and t.shape == (2, 4, 4)
    np.testing.assert_allclose(t[1], EXTRINSIC.matrix(), atol=1e-12)
    assert tree.chain_at("d/optical", None, np.zeros(1, dtype=np.int64))[0] == "d/base_link"  # the root
    assert tree.chain_at("elsewhere", None, np.zeros(1, dtype=np.int64)) is None
