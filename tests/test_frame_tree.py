"""recon.frame_tree: what a pose describes for each logging convention, on synthetic messages: Odometry
whose child is the camera, body poses with a static chain to an optical frame, a time-varying gimbal on
/tf, PX4 NED/FRD through the MCAP reader, and a pose topic that names nothing."""

from __future__ import annotations

import numpy as np
from mcap_ros2.writer import Writer
from scipy.spatial.transform import Rotation

from aerial_common.frames import body_from_cam
from bench.rewrite_log import PX4_MSGDEF
from recon import frame_tree as ft
from recon import mcap_reader as mr

T0 = 1_780_308_000_000_000_000


def _pose(child: str = "", frame: str = "map", t: int = T0) -> mr.PoseMsg:
    return mr.PoseMsg("/odom", t, t, frame, child, np.zeros(3), np.array([0.0, 0.0, 0.0, 1.0]), None)


def _tf(parent: str, child: str, q_xyzw, t_m=(0.0, 0.0, 0.0), t: int = T0) -> mr.TransformMsg:
    return mr.TransformMsg("/tf", t, t, parent, child, np.asarray(t_m, float), np.asarray(q_xyzw, float))


OPTICAL_IN_LINK = Rotation.from_matrix(body_from_cam(0.0).rotation.as_matrix()).as_quat()  # REP 103 optical


def test_odometry_of_the_camera_frame_is_the_camera_pose() -> None:
    tree = ft.TransformTree([])
    sem = ft.resolve([_pose("d/camera_optical_frame")], "d/camera_optical_frame", "d/base_link", tree)
    assert sem.describes == "camera" and sem.mount_source == "the pose is the camera's"
    # An optical frame that is not the image's own but is not above it either: still the camera.
    sem = ft.resolve([_pose("cam_optical")], "d/camera", "d/base_link", tree)
    assert sem.describes == "camera"


def test_body_pose_with_a_static_chain_to_the_optical_frame() -> None:
    static = [
        _tf("d/base_link", "d/camera_link", [0, 0, 0, 1], (0.1, 0.0, -0.03)),
        _tf("d/camera_link", "d/camera_optical_frame", OPTICAL_IN_LINK),
    ]
    tree = ft.TransformTree(static)
    sem = ft.resolve([_pose()], "d/camera_optical_frame", "d/base_link", tree)  # PoseStamped: no child
    assert sem.describes == "body" and not sem.time_varying
    assert sem.mount_source == "/tf_static d/base_link -> d/camera_optical_frame"
    root, m = tree.chain_at("d/camera_optical_frame", "d/base_link", np.array([T0]))
    expected = body_from_cam(0.0, (0.1, 0.0, -0.03)).matrix()
    assert root == "d/base_link"
    np.testing.assert_allclose(m[0], expected, atol=1e-12)
    # Odometry naming its child: the chain starts there.
    sem = ft.resolve([_pose("d/base_link")], "d/camera_optical_frame", None, tree)
    assert sem.describes == "body" and sem.pose_frame == "d/base_link"


def test_gimbal_on_tf_is_interpolated_at_the_image_stamp() -> None:
    """base_link -> gimbal pitches from 0 to 60° over 2 s on /tf; gimbal -> optical is static."""
    static = [_tf("d/gimbal", "d/cam_optical", OPTICAL_IN_LINK)]
    dynamic = [
        _tf("d/base_link", "d/gimbal", Rotation.from_euler("y", a, degrees=True).as_quat(), t=T0 + k * 10**9)
        for k, a in enumerate((0.0, 30.0, 60.0))
    ]
    tree = ft.TransformTree(static, dynamic)
    sem = ft.resolve([_pose()], "d/cam_optical", "d/base_link", tree)
    assert sem.describes == "body" and sem.time_varying and sem.mount_source.startswith("/tf (time-varying)")
    _, m = tree.chain_at("d/cam_optical", "d/base_link", np.array([T0 + 500_000_000, T0 + 3 * 10**9]))
    for got, pitch in zip(m, (15.0, 60.0)):  # halfway between samples; held after the last one
        want = (
            Rotation.from_euler("y", pitch, degrees=True).as_matrix()
            @ body_from_cam(0.0).rotation.as_matrix()
        )
        np.testing.assert_allclose(got[:3, :3], want, atol=1e-9)


def test_unnamed_pose_without_a_tree_falls_back_to_the_default() -> None:
    sem = ft.resolve([_pose()], "d/camera", "d/base_link", ft.TransformTree([]))
    assert sem.describes == "unknown" and sem.mount_source == "config default"


def test_px4_vehicle_odometry_decodes_and_converts_to_enu_flu(tmp_path) -> None:
    """A level vehicle facing north: NED q = identity; in ENU/FLU it is yawed +90° (x forward = north = +y).
    NED position (1, 2, -3) is ENU (2, 1, 3)."""
    path = tmp_path / "px4.mcap"
    with open(path, "wb") as f:
        w = Writer(f)
        schema = w.register_msgdef("px4_msgs/msg/VehicleOdometry", PX4_MSGDEF)
        msg = {
            "timestamp": 12_000_000, "timestamp_sample": 12_000_000, "pose_frame": 1,
            "position": [1.0, 2.0, -3.0], "q": [1.0, 0.0, 0.0, 0.0], "velocity_frame": 1,
            "velocity": [0.0] * 3, "angular_velocity": [0.0] * 3, "position_variance": [0.01, 0.04, 0.09],
            "orientation_variance": [1e-4, 1e-4, 4e-4], "velocity_variance": [0.0] * 3,
            "reset_counter": 0, "quality": 100,
        }  # fmt: skip
        w.write_message("/fmu/out/vehicle_odometry", schema, msg, log_time=T0, publish_time=T0)
        w.finish()
    index = mr.read_index(path)
    assert index.channels["/fmu/out/vehicle_odometry"].kind == mr.KIND_POSE
    with mr.McapLog(path) as log:
        (raw,) = list(log.messages(["/fmu/out/vehicle_odometry"]))
    assert isinstance(raw, mr.PoseMsg) and ft.is_px4(raw) and raw.stamp_ns == T0  # boot time: log time
    (enu,) = ft.to_enu_flu([raw])
    np.testing.assert_allclose(enu.position_m, [2.0, 1.0, 3.0], atol=1e-6)
    yaw_north = Rotation.from_euler("z", 90, degrees=True).as_matrix()
    np.testing.assert_allclose(Rotation.from_quat(enu.q_xyzw).as_matrix(), yaw_north, atol=1e-7)
    np.testing.assert_allclose(np.diag(enu.covariance)[:3], [0.04, 0.01, 0.09], atol=1e-9)
    sem = ft.resolve([enu], "agent1/camera", "agent1/base_link", ft.TransformTree([]), px4=True)
    assert sem.convention.startswith("NED/FRD") and sem.describes == "unknown"
    # Pitch up 10° in FRD (nose up about body y = right) is pitch up in FLU too: nose +z in ENU.
    q = Rotation.from_euler("y", 10, degrees=True).as_quat()
    nose_up = ft.px4_to_enu_flu(mr.PoseMsg("/x", T0, T0, "px4/ned", mr.PX4_BODY_FRAME, np.zeros(3), q, None))
    forward = Rotation.from_quat(nose_up.q_xyzw).apply([1.0, 0.0, 0.0])
    np.testing.assert_allclose(forward, [0.0, np.cos(np.radians(10)), np.sin(np.radians(10))], atol=1e-9)
