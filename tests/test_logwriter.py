"""Tests of flightsim.log.writer against the log contract, read back through the MCAP decoders.

A synthetic 2-agent mission (circle trajectories, noisy JPEG frames, UWB ranges with latency, a small
mesh, seeded defects) is written in tmp_path and checked by tests/fixtures/logcheck.py, then values are
compared with what went in.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import trimesh
from mcap.reader import make_reader
from scipy.spatial.transform import Rotation

from aerial_common import logcontract as lc
from aerial_common.frames import body_from_cam, rot_z
from flightsim.interfaces import BodyState, ImuSample, NavEstimate, RangeMeasurement
from flightsim.log.writer import LogRates, McapLogWriter
from tests.fixtures.logcheck import LogCheckError, check_log, read_messages

# Anchor ids are the sensor's 0-based indices; the labels are the paper's names.
ANCHORS = {
    0: (0.0, 0.0, 0.0),
    1: (26.1, 0.0, 0.0),
    2: (6.6, 24.8, 0.0),
    3: (19.5, 18.2, 0.0),
    4: (14.6, -21.7, 0.0),
}
AGENTS = ["agent1", "agent2"]
SITE = lc.SiteInfo(
    anchors_m=ANCHORS,
    mission="synthetic-tower",
    seed=7,
    georeference=lc.Georeference(65.617, 22.137, 12.5, 90.0),
    simulator="flightsim test",
    anchor_names={i: f"A{i + 1}" for i in ANCHORS},
)
K = np.array([[500.0, 0.0, 319.5], [0.0, 500.0, 239.5], [0.0, 0.0, 1.0]])
D = np.array([0.01, -0.02, 0.0, 0.0, 0.001])
DEFECTS = [  # as flightsim.world.defects.Defect.to_dict() makes them: the contract keys plus extra ones
    {"id": "D1", "category": "crack", "severity": 4, "position_m": [13.0, -0.8, 20.0],
     "normal": [0.0, -1.0, 0.0], "extent_m": 0.4, "part": "tower", "part_id": 1, "look_seed": 11},
    {"id": "D2", "category": "erosion", "severity": 2, "position_m": [14.1, 1.5, 50.0],
     "normal": [1.0, 0.0, 0.0], "extent_m": 0.3, "part": "blade1", "part_id": 4, "look_seed": 12},
]  # fmt: skip
DURATION_S = 4.0
SIM_DT_S = 0.01  # 100 Hz loop: IMU and estimator every step, truth every step
CAMERA_DT_S = 0.5
W, H = 160, 120  # small frames keep the test fast; the size figure in the report used 640x480


def _circle_pose(agent_idx: int, t: float) -> tuple[np.ndarray, np.ndarray]:
    r, w = 7.0 + agent_idx, 0.2
    ang = w * t + np.pi * agent_idx
    pos = np.array([13.0 + r * np.cos(ang), 1.5 + r * np.sin(ang), 10.0 + 0.5 * t])
    R = rot_z(ang + np.pi) @ Rotation.from_euler("xy", [0.02 * np.sin(t), 0.03 * np.cos(t)]).as_matrix()
    return pos, R


def _cov15(rng: np.random.Generator) -> np.ndarray:
    a = rng.normal(size=(15, 15)) * 0.05
    return a @ a.T + np.eye(15) * 1e-4


def _jpegs(n: int, rng: np.random.Generator) -> list[bytes]:
    out = []
    for _ in range(n):
        img = rng.integers(0, 256, size=(H, W, 3), dtype=np.uint8)
        ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 80])
        assert ok
        out.append(buf.tobytes())
    return out


def _mesh() -> trimesh.Trimesh:
    m = trimesh.creation.cylinder(radius=2.0, height=64.0, sections=24)
    m.apply_translation([13.0, 1.5, 32.0])
    return m


def write_mission(path: Path, seed: int = 3, **writer_kwargs) -> dict:
    """Write the synthetic mission; return what went in, for comparisons."""
    rng = np.random.default_rng(seed)
    n_steps = int(round(DURATION_S / SIM_DT_S))
    n_images = int(round(DURATION_S / CAMERA_DT_S))
    steps_per_image = int(round(CAMERA_DT_S / SIM_DT_S))
    jpegs = {a: _jpegs(n_images, rng) for a in AGENTS}
    ext = body_from_cam(np.deg2rad(10.0), (0.15, 0.0, -0.05))
    sent: dict = {"estimates": {a: [] for a in AGENTS}, "ranges": {a: [] for a in AGENTS}, "jpegs": jpegs}
    with McapLogWriter(path, site=SITE, agents=AGENTS, **writer_kwargs) as log:
        log.structure_model(_mesh())
        log.defects_truth(DEFECTS)
        log.metadata("mission_config", {"planner": "c-cpp", "safety_distance_m": 7.0})
        for i, a in enumerate(AGENTS):
            log.camera_calibration(a, 0.0, K, D, W, H)
            log.camera_extrinsic(a, ext)
            ts = np.linspace(0.0, DURATION_S, 9)
            path_xyz = np.array([_circle_pose(i, t)[0] for t in ts])
            log.planned_path(a, 0.0, path_xyz, [np.pi * k / 8 for k in range(ts.size)])
        for k in range(n_steps + 1):
            t = k * SIM_DT_S
            for i, a in enumerate(AGENTS):
                pos, R = _circle_pose(i, t)
                log.truth(a, BodyState(t=t, position_m=pos, world_from_body=R))
                log.imu(
                    a,
                    ImuSample(t, rng.normal(0, 0.01, 3), np.array([0.0, 0.0, 9.81]) + rng.normal(0, 0.1, 3)),
                )
                est = NavEstimate(
                    t=t,
                    position_m=pos + rng.normal(0, 0.05, 3),
                    velocity_mps=rng.normal(0, 0.1, 3),
                    world_from_body=R,
                    gyro_bias_radps=np.full(3, 1e-3),
                    accel_bias_mps2=np.full(3, 2e-2),
                    covariance=_cov15(rng),
                )
                log.estimate(a, est)
                sent["estimates"][a].append(est)
                if k % 5 == 0:  # 20 Hz ranges, random latency 0-120 ms: arrivals come out of order
                    aid = int(rng.integers(0, 5))
                    rng_m = float(np.linalg.norm(pos - np.asarray(ANCHORS[aid])) + rng.normal(0, 0.05))
                    m = RangeMeasurement(
                        t, t + float(rng.uniform(0.0, 0.12)), aid, rng_m, 0.05, bool(aid == 2)
                    )
                    log.uwb_range(a, m)
                    sent["ranges"][a].append(m)
                if k % steps_per_image == 0 and k // steps_per_image < n_images:
                    log.image(a, t, jpegs[a][k // steps_per_image])
    return sent


@pytest.fixture(scope="module")
def mission(tmp_path_factory) -> tuple[Path, dict]:
    path = tmp_path_factory.mktemp("log") / "mission.mcap"
    sent = write_mission(path)
    return path, sent


def test_log_passes_the_checker_with_expected_counts(mission):
    path, _ = mission
    s = check_log(path)
    assert s.agents == AGENTS and s.ground_truth
    n_steps = int(round(DURATION_S / SIM_DT_S)) + 1
    for a in AGENTS:
        t = lc.agent_topics(a)
        # 100 Hz in, decimated to 50 Hz (pose, tf, truth) and 10 Hz (nav_state); IMU kept at 100 Hz.
        assert s.count(t.imu) == n_steps
        assert s.count(t.pose) == s.count(t.tf) == s.count(t.truth_pose) == 201
        assert s.count(t.nav_state) == 41
        assert s.count(t.image) == 8 and s.count(t.calibration) == 1
        assert s.count(t.uwb) == s.count(t.truth_uwb) == 81
        assert s.max_image_pose_gap_s[a] == pytest.approx(0.0, abs=1e-9)
    assert s.count(lc.TOPIC_TF_STATIC) == 2 and s.count(lc.TOPIC_SITE_ANCHORS) == 1
    # The summary's statistics alone (no scan) give the per-channel counts a reader indexes with.
    assert s.stats_counts == {topic: ch.count for topic, ch in s.channels.items()}
    assert s.start_ns == SITE.start_ns and DURATION_S <= s.duration_s <= DURATION_S + 0.12
    assert not Path(str(path) + ".part").exists()


def test_index_serves_a_time_window_without_a_scan(mission):
    path, _ = mission
    t0 = lc.sim_to_ns(1.0, SITE.start_ns)
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert len(summary.chunk_indexes) >= 1 and summary.statistics.channel_message_counts
        it = reader.iter_messages(topics=["/agent1/pose"], starting_at=t0, ending_before=t0 + 10**9)
        window = [m.log_time for _, _, m in it]
    assert len(window) == 50 and window[0] == t0 and window[-1] == t0 + 980_000_000


def test_channels_carry_the_contract_schemas(mission):
    path, _ = mission
    s = check_log(path)
    assert s.channels["/agent1/camera/image"].schema_name == "foxglove.CompressedImage"
    assert s.channels["/agent1/pose"].schema_name == "geometry_msgs/msg/PoseWithCovarianceStamped"
    assert s.channels["/agent1/pose"].message_encoding == "cdr"
    assert s.channels["/agent2/uwb"].message_encoding == "json"
    assert s.channels["/truth/agent2/pose"].schema_name == "foxglove.PoseInFrame"


def test_poses_and_covariance_round_trip(mission):
    path, sent = mission
    est_by_ns = {lc.sim_to_ns(e.t, SITE.start_ns): e for e in sent["estimates"]["agent2"]}
    msgs = list(read_messages(path, ["/agent2/pose", "/agent2/tf", "/agent2/nav_state"]))
    poses = [(t, m) for topic, t, m in msgs if topic == "/agent2/pose"]
    assert len(poses) == 201
    for t_ns, m in poses[::37]:
        e = est_by_ns[t_ns]
        p = m.pose.pose.position
        np.testing.assert_allclose([p.x, p.y, p.z], e.position_m, atol=1e-12)
        o = m.pose.pose.orientation
        np.testing.assert_allclose(
            Rotation.from_quat([o.x, o.y, o.z, o.w]).as_matrix(), e.world_from_body, atol=1e-12
        )
        cov = np.asarray(m.pose.covariance).reshape(6, 6)
        # Body-frame attitude error rotated to site axes: position block unchanged, rotation block R P R^T.
        idx = np.r_[0:3, 6:9]
        c = e.covariance[np.ix_(idx, idx)]
        R = e.world_from_body
        np.testing.assert_allclose(cov[:3, :3], c[:3, :3], atol=1e-15)
        np.testing.assert_allclose(cov[3:, 3:], R @ c[3:, 3:] @ R.T, atol=1e-14)
        np.testing.assert_allclose(cov[:3, 3:], c[:3, 3:] @ R.T, atol=1e-14)
    tfs = {t: m for topic, t, m in msgs if topic == "/agent2/tf"}
    t0, m0 = poses[10]
    assert tfs[t0].parent_frame_id == "site" and tfs[t0].child_frame_id == "agent2/base_link"
    assert tfs[t0].translation.x == m0.pose.pose.position.x
    state = next(m for topic, t, m in msgs if topic == "/agent2/nav_state")
    np.testing.assert_allclose(state["velocity_mps"], sent["estimates"]["agent2"][0].velocity_mps)
    np.testing.assert_allclose(
        state["covariance_diagonal"], np.diag(sent["estimates"]["agent2"][0].covariance)
    )


def test_truth_poses_match_the_trajectory(mission):
    path, _ = mission
    for _, t_ns, m in read_messages(path, ["/truth/agent1/pose"]):
        pos, R = _circle_pose(0, lc.ns_to_sim(t_ns, SITE.start_ns))
        p, o = m.pose.position, m.pose.orientation
        np.testing.assert_allclose([p.x, p.y, p.z], pos, atol=1e-9)
        assert abs(abs(np.dot([o.x, o.y, o.z, o.w], Rotation.from_matrix(R).as_quat())) - 1.0) < 1e-9


def test_images_calibration_and_extrinsic_round_trip(mission):
    path, sent = mission
    imgs = [(t, m) for _, t, m in read_messages(path, ["/agent1/camera/image"])]
    assert [m.data for _, m in imgs] == sent["jpegs"]["agent1"]
    assert all(m.frame_id == "agent1/camera" and m.format == "jpeg" for _, m in imgs)
    decoded = cv2.imdecode(np.frombuffer(imgs[3][1].data, np.uint8), cv2.IMREAD_COLOR)
    assert decoded.shape == (H, W, 3)
    assert lc.ns_to_sim(imgs[3][0], SITE.start_ns) == pytest.approx(1.5, abs=1e-9)
    (_, _, cal) = next(read_messages(path, ["/agent1/camera/calibration"]))
    np.testing.assert_array_equal(np.asarray(cal.K).reshape(3, 3), K)
    np.testing.assert_array_equal(cal.D, D)
    assert (cal.width, cal.height, cal.distortion_model) == (W, H, "plumb_bob")
    np.testing.assert_array_equal(np.asarray(cal.P).reshape(3, 4)[:, :3], K)
    statics = [tf for _, _, m in read_messages(path, ["/tf_static"]) for tf in m.transforms]
    tf = next(x for x in statics if x.child_frame_id == "agent2/camera")
    assert tf.parent_frame_id == "agent2/base_link"
    ext = body_from_cam(np.deg2rad(10.0), (0.15, 0.0, -0.05))
    q = [tf.rotation.x, tf.rotation.y, tf.rotation.z, tf.rotation.w]
    np.testing.assert_allclose(Rotation.from_quat(q).as_matrix(), ext.rotation.as_matrix(), atol=1e-12)
    np.testing.assert_allclose([tf.translation.x, tf.translation.y, tf.translation.z], ext.translation)
    # A camera tilted down 10 degrees looks forward-and-down: its optical axis in the body has x > 0, z < 0.
    axis = Rotation.from_quat(q).apply([0.0, 0.0, 1.0])
    assert axis[0] > 0.9 and axis[2] == pytest.approx(-np.sin(np.deg2rad(10.0)), abs=1e-9)


def test_uwb_ranges_logged_at_arrival_in_order(mission):
    path, sent = mission
    got = [(t, m) for _, t, m in read_messages(path, ["/agent1/uwb"])]
    truth = [m for _, _, m in read_messages(path, ["/truth/agent1/uwb"])]
    want = sorted(sent["ranges"]["agent1"], key=lambda r: r.t_arrival)
    assert len(got) == len(want) == len(truth)
    arrivals = [t for t, _ in got]
    assert arrivals == sorted(arrivals)
    n_reordered = sum(1 for a, b in zip(sent["ranges"]["agent1"], want) if a is not b)
    assert n_reordered > 0  # the random latency did reorder some ranges, so the buffer was exercised
    for (t_ns, m), r, tr in zip(got, want, truth):
        assert t_ns == lc.sim_to_ns(r.t_arrival, SITE.start_ns)
        assert lc.join_ns(m["timestamp"]["sec"], m["timestamp"]["nsec"]) == lc.sim_to_ns(r.t, SITE.start_ns)
        assert (m["anchor_id"], m["range_m"], m["sigma_m"]) == (r.anchor_id, r.range_m, r.sigma_m)
        assert m["tag_frame_id"] == "agent1/base_link"
        assert tr["nlos"] == r.nlos and tr["anchor_id"] == r.anchor_id


def test_site_metadata_structure_and_defect_truth(mission):
    path, _ = mission
    s = check_log(path)
    assert s.site == SITE
    assert s.site.anchors_m[2] == (6.6, 24.8, 0.0) and s.site.anchor_label(2) == "A3"
    assert s.site.georeference.heading_deg == 90.0
    assert json.loads(s.metadata["mission_config"]["safety_distance_m"]) == 7.0
    assert [d.to_dict() for d in lc.defects_from_json(s.attachments["ground_truth_defects.json"])] == DEFECTS
    assert s.metadata["ground_truth"]["defect_count"] == "2"
    ply = trimesh.load(
        trimesh.util.wrap_as_stream(s.attachments["structure.ply"]), file_type="ply", process=False
    )
    mesh = _mesh()
    np.testing.assert_allclose(ply.vertices, mesh.vertices, atol=1e-5)  # PLY stores float32
    np.testing.assert_array_equal(ply.faces, mesh.faces)
    (_, _, scene) = next(read_messages(path, ["/site/structure"]))
    tri = scene.entities[0].triangles[0]
    assert len(tri.indices) == 3 * len(mesh.faces) and tri.points[5].z == mesh.vertices[5, 2]
    (_, _, anchors) = next(read_messages(path, ["/site/anchors"]))
    by_id = {e.id: e for e in anchors.entities}
    assert by_id["anchor/1"].texts[0].text == "A2" and by_id["anchor/1"].cubes[0].pose.position.x == 26.1
    (_, _, defects) = next(read_messages(path, ["/truth/defects"]))
    assert {e.id for e in defects.entities} == {"defect/D1", "defect/D2"}
    (_, _, plan) = next(read_messages(path, ["/agent1/planned_path"]))
    o = plan.poses[4].orientation  # yaw pi/2
    assert Rotation.from_quat([o.x, o.y, o.z, o.w]).as_euler("ZYX")[0] == pytest.approx(np.pi / 2)


def test_seeded_writes_are_byte_identical(tmp_path, mission):
    path, _ = mission
    again = tmp_path / "again.mcap"
    write_mission(again)
    assert again.read_bytes() == path.read_bytes()
    other = tmp_path / "other.mcap"
    write_mission(other, seed=4)
    assert other.read_bytes() != path.read_bytes()


def test_one_file_per_agent(tmp_path):
    write_mission(tmp_path / "m.mcap", split_per_agent=True, compression="lz4")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m_agent1.mcap", "m_agent2.mcap"]
    for a in AGENTS:
        s = check_log(lc.per_agent_path(tmp_path / "m.mcap", a))
        assert s.agents == [a]
        assert json.loads(s.recording["agents"]) == [a] and json.loads(s.recording["all_agents"]) == AGENTS
        other = lc.agent_topics("agent2" if a == "agent1" else "agent1")
        assert s.count(other.image) == 0 and s.count(other.truth_pose) == 0
        assert s.count(lc.agent_topics(a).image) == 8
        # Site topics, metadata and attachments are in every file.
        assert s.count(lc.TOPIC_SITE_STRUCTURE) == 1 and s.count(lc.TOPIC_TRUTH_DEFECTS) == 1
        assert s.count(lc.TOPIC_TF_STATIC) == 1 and s.site == SITE
        assert "structure.ply" in s.attachments


def test_crash_before_close_leaves_nothing_under_the_final_name(tmp_path):
    final = tmp_path / "crash.mcap"
    with pytest.raises(RuntimeError, match="boom"):
        with McapLogWriter(final, site=SITE, agents=AGENTS) as log:
            log.imu("agent1", ImuSample(0.0, np.zeros(3), np.array([0.0, 0.0, 9.81])))
            log.truth("agent1", BodyState(t=0.0, position_m=np.ones(3)))
            log.uwb_range("agent1", RangeMeasurement(0.0, 0.05, 0, 2.0, 0.1))
            assert (tmp_path / "crash.mcap.part").exists() and not final.exists()
            raise RuntimeError("boom")
    # The failed run's log stays readable under the temporary name only.
    assert [p.name for p in tmp_path.iterdir()] == ["crash.mcap.part"]
    partial = check_log(tmp_path / "crash.mcap.part")
    assert partial.ground_truth and partial.count("/agent1/imu") == partial.count("/agent1/uwb") == 1
    (tmp_path / "crash.mcap.part").unlink()
    # A writer that is never closed (a killed process) leaves only the .part file.
    log = McapLogWriter(final, site=SITE, agents=AGENTS)
    log.imu("agent1", ImuSample(0.0, np.zeros(3), np.array([0.0, 0.0, 9.81])))
    assert not final.exists()
    with pytest.raises(LogCheckError, match="unreadable index|no summary"):
        check_log(tmp_path / "crash.mcap.part")
    log.abort()
    assert list(tmp_path.iterdir()) == []


def test_a_truncated_log_still_declares_its_ground_truth(tmp_path):
    from typer.testing import CliRunner

    from recon import mcap_reader as mr
    from recon.cli import app as recon_app

    path = tmp_path / "small-chunks.mcap"  # chunks flushed as they fill, so a cut loses the file's end
    write_mission(path, chunk_size_bytes=16384)
    full = mr.read_index(path).metadata[lc.METADATA_GROUND_TRUTH]
    assert full["defect_count"] == str(len(DEFECTS))  # the closing record, with the defect count, wins
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    idx = mr.read_index(cut)
    assert idx.truncated and idx.metadata[lc.METADATA_GROUND_TRUTH]["ground_truth"] == "true"
    res = CliRunner().invoke(recon_app, ["info", str(cut)])
    assert res.exit_code == 0 and "ground truth: yes" in res.output, res.output


def test_without_ground_truth_the_log_has_no_truth(tmp_path):
    path = tmp_path / "real.mcap"
    write_mission(path, ground_truth=False, rates=LogRates(estimate_hz=0.0, nav_state_hz=0.0, truth_hz=0.0))
    s = check_log(path)
    assert not s.ground_truth and "ground_truth" not in s.metadata
    assert not any(topic.startswith("/truth/") for topic in s.channels)
    assert "ground_truth_defects.json" not in s.attachments
    assert s.count("/agent1/pose") == 401  # rate 0 keeps every estimate


def test_checker_rejects_a_contract_violation(tmp_path):
    path = tmp_path / "bad.mcap"
    with McapLogWriter(path, site=SITE, agents=["agent1"], rates=LogRates(estimate_hz=5.0)) as log:
        for k in range(11):
            t = 0.1 * k
            log.estimate(
                "agent1",
                NavEstimate(
                    t, np.zeros(3), np.zeros(3), np.eye(3), np.zeros(3), np.zeros(3), np.eye(15) * 1e-2
                ),
            )
        log.image("agent1", 0.55, _jpegs(1, np.random.default_rng(0))[0])
    # Poses at 5 Hz (0, 0.2, ...): an image at 0.55 s is 0.05 s from the nearest; allow less and it fails.
    assert check_log(path).max_image_pose_gap_s["agent1"] == pytest.approx(0.05, abs=1e-9)
    with pytest.raises(LogCheckError, match="from the nearest pose"):
        check_log(path, max_image_pose_gap_s=0.01)


def test_writer_rejects_bad_input(tmp_path):
    log = McapLogWriter(tmp_path / "x.mcap", site=SITE, agents=["agent1"])
    with pytest.raises(ValueError, match="unknown agent"):
        log.image("agent9", 0.0, b"\xff\xd8")
    with pytest.raises(ValueError, match="not a JPEG"):
        log.image("agent1", 0.0, b"PNG")
    log.imu("agent1", ImuSample(1.0, np.zeros(3), np.zeros(3)))
    with pytest.raises(ValueError, match="backwards"):
        log.imu("agent1", ImuSample(0.5, np.zeros(3), np.zeros(3)))
    with pytest.raises(ValueError, match="reserved"):
        log.metadata("site", {})
    log.abort()
    with pytest.raises(ValueError, match="agent name"):
        McapLogWriter(tmp_path / "y.mcap", site=SITE, agents=["Agent 1"])


def test_checker_rejects_a_wrong_schema_and_an_unknown_topic(tmp_path):
    from mcap.writer import Writer

    path = tmp_path / "foreign.mcap"
    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        w.add_metadata(lc.METADATA_SITE, SITE.to_metadata())
        w.add_metadata(lc.METADATA_RECORDING, {"contract_version": lc.LOG_CONTRACT_VERSION})
        sid = w.register_schema("foxglove.PoseInFrame", "jsonschema", b"{}")
        for topic in ("/agent1/pose", "/agent1/lidar"):
            cid = w.register_channel(topic, "json", sid)
            w.add_message(cid, log_time=SITE.start_ns, data=b"{}", publish_time=SITE.start_ns)
        w.finish()
    with pytest.raises(LogCheckError) as info:
        check_log(path)
    assert "/agent1/pose: carries" in str(info.value) and "/agent1/lidar: topic not in" in str(info.value)
