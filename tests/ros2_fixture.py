"""A flight log written with ROS 2 messages only (a test fixture): what a real ROS 2 drone records.

`write_ros2_log` writes, with mcap-ros2-support's writer (CDR, schema encoding ros2msg, profile ros2):
  /<ns>/camera/image_raw/compressed  sensor_msgs/msg/CompressedImage   (JPEG, frame <ns>/camera_optical_frame)
  /<ns>/camera/camera_info           sensor_msgs/msg/CameraInfo        (plumb_bob)
  /<ns>/pose                         geometry_msgs/msg/PoseWithCovarianceStamped   (pose_kind "pose")
  /<ns>/odom                         nav_msgs/msg/Odometry                         (pose_kind "odometry")
  /tf_static                         tf2_msgs/msg/TFMessage: <ns>/base_link -> <ns>/camera_link ->
                                     <ns>/camera_optical_frame (a two-link chain, as ROS camera drivers do)
Poses are `map_from_body` in frame "map" (taken as the site frame), times integer ns; quaternions x, y, z, w.
An empty `namespace` writes un-prefixed topics (/camera/..., /odom), as a single-robot bag does.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Literal

import numpy as np
from mcap_ros2.writer import Writer
from numpy.typing import ArrayLike, NDArray

from aerial_common import logcontract as lc
from aerial_common.frames import RigidTransform

_SEP = "=" * 80
_DEPS = {
    "std_msgs/Header": "builtin_interfaces/Time stamp\nstring frame_id",
    "builtin_interfaces/Time": "int32 sec\nuint32 nanosec",
    "sensor_msgs/RegionOfInterest": (
        "uint32 x_offset\nuint32 y_offset\nuint32 height\nuint32 width\nbool do_rectify"
    ),
    "geometry_msgs/PoseWithCovariance": "geometry_msgs/Pose pose\nfloat64[36] covariance",
    "geometry_msgs/TwistWithCovariance": "geometry_msgs/Twist twist\nfloat64[36] covariance",
    "geometry_msgs/Twist": "geometry_msgs/Vector3 linear\ngeometry_msgs/Vector3 angular",
    "geometry_msgs/Pose": "geometry_msgs/Point position\ngeometry_msgs/Quaternion orientation",
    "geometry_msgs/Point": "float64 x\nfloat64 y\nfloat64 z",
    "geometry_msgs/Quaternion": "float64 x 0\nfloat64 y 0\nfloat64 z 0\nfloat64 w 1",
    "geometry_msgs/Vector3": "float64 x\nfloat64 y\nfloat64 z",
    "geometry_msgs/TransformStamped": (
        "std_msgs/Header header\nstring child_frame_id\ngeometry_msgs/Transform transform"
    ),
    "geometry_msgs/Transform": "geometry_msgs/Vector3 translation\ngeometry_msgs/Quaternion rotation",
}


def _msgdef(body: str, deps: Sequence[str]) -> str:
    return "\n".join([body] + [f"{_SEP}\nMSG: {d}\n{_DEPS[d]}" for d in deps]) + "\n"


_HEADER = ("std_msgs/Header", "builtin_interfaces/Time")
MSGDEFS = {
    "sensor_msgs/msg/CompressedImage": _msgdef(
        "std_msgs/Header header\nstring format\nuint8[] data", _HEADER
    ),
    "sensor_msgs/msg/Image": _msgdef(
        "std_msgs/Header header\nuint32 height\nuint32 width\nstring encoding\nuint8 is_bigendian\n"
        "uint32 step\nuint8[] data",
        _HEADER,
    ),
    "sensor_msgs/msg/CameraInfo": _msgdef(
        "std_msgs/Header header\nuint32 height\nuint32 width\nstring distortion_model\nfloat64[] d\n"
        "float64[9] k\nfloat64[9] r\nfloat64[12] p\nuint32 binning_x\nuint32 binning_y\n"
        "sensor_msgs/RegionOfInterest roi",
        (*_HEADER, "sensor_msgs/RegionOfInterest"),
    ),
    "geometry_msgs/msg/PoseWithCovarianceStamped": lc.ROS2_MSGDEFS[lc.SCHEMA_POSE_WITH_COV],
    "nav_msgs/msg/Odometry": _msgdef(
        "std_msgs/Header header\nstring child_frame_id\ngeometry_msgs/PoseWithCovariance pose\n"
        "geometry_msgs/TwistWithCovariance twist",
        (
            *_HEADER,
            "geometry_msgs/PoseWithCovariance",
            "geometry_msgs/Pose",
            "geometry_msgs/Point",
            "geometry_msgs/Quaternion",
            "geometry_msgs/TwistWithCovariance",
            "geometry_msgs/Twist",
            "geometry_msgs/Vector3",
        ),  # fmt: skip
    ),
    "tf2_msgs/msg/TFMessage": _msgdef(
        "geometry_msgs/TransformStamped[] transforms",
        (
            "geometry_msgs/TransformStamped",
            *_HEADER,
            "geometry_msgs/Transform",
            "geometry_msgs/Vector3",
            "geometry_msgs/Quaternion",
        ),  # fmt: skip
    ),
}

# camera_link is the camera body (x forward, ROS convention); the optical frame is x right, y down, z forward.
LINK_FROM_OPTICAL = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


def _time(t_ns: int) -> dict[str, int]:
    sec, nsec = divmod(int(t_ns), 1_000_000_000)
    return {"sec": sec, "nanosec": nsec}


def _header(t_ns: int, frame: str) -> dict:
    return {"stamp": _time(t_ns), "frame_id": frame}


def _xyz(v: ArrayLike) -> dict[str, float]:
    v = np.asarray(v, dtype=float)
    return {"x": float(v[0]), "y": float(v[1]), "z": float(v[2])}


def _q(q_xyzw: ArrayLike) -> dict[str, float]:
    q = np.asarray(q_xyzw, dtype=float)
    return {"x": float(q[0]), "y": float(q[1]), "z": float(q[2]), "w": float(q[3])}


def _tf(t_ns: int, parent: str, child: str, t: RigidTransform) -> dict:
    return {
        "header": _header(t_ns, parent),
        "child_frame_id": child,
        "transform": {"translation": _xyz(t.translation), "rotation": _q(t.quat_xyzw)},
    }


def split_extrinsic(body_from_cam: RigidTransform) -> tuple[RigidTransform, RigidTransform]:
    """(base_link_from_camera_link, camera_link_from_optical) whose product is `body_from_cam`."""
    link_from_optical = RigidTransform.from_matrix(
        np.vstack([np.hstack([LINK_FROM_OPTICAL, [[0.02], [0.0], [0.0]]]), [0, 0, 0, 1]])
    )
    return body_from_cam @ link_from_optical.inverse(), link_from_optical


def write_ros2_log(
    path: Path,
    *,
    images: Sequence[tuple[int, bytes]],
    poses: Sequence[tuple[int, ArrayLike, ArrayLike, NDArray[np.float64] | None]],
    body_from_cam: RigidTransform,
    K: ArrayLike,
    D: ArrayLike,
    width: int,
    height: int,
    namespace: str = "drone1",
    pose_kind: Literal["pose", "odometry"] = "pose",
    with_calibration: bool = True,
    with_tf_static: bool = True,
    raw_images: Sequence[tuple[int, NDArray[np.uint8]]] = (),
    odometry_child: str | None = None,
) -> Path:
    """Write the log. images: (stamp ns, JPEG bytes); poses: (stamp ns, position m, q_xyzw, 6x6 cov or
    None) of `map_from_body`; raw_images: (stamp ns, RGB uint8 array) on /<ns>/camera/image_raw;
    odometry_child: the Odometry's child_frame_id (default the body frame)."""
    p = f"/{namespace}" if namespace else ""
    fp = f"{namespace}/" if namespace else ""
    body, link, optical = f"{fp}base_link", f"{fp}camera_link", f"{fp}camera_optical_frame"
    t0 = min([t for t, _ in images] + [t for t, *_ in poses] + [t for t, _ in raw_images])
    with open(path, "wb") as f:
        w = Writer(f, chunk_size=16 * 1024)
        schemas = {name: w.register_msgdef(name, text) for name, text in MSGDEFS.items()}
        if with_tf_static:
            a, b = split_extrinsic(body_from_cam)
            msg = {"transforms": [_tf(t0, body, link, a), _tf(t0, link, optical, b)]}
            w.write_message("/tf_static", schemas["tf2_msgs/msg/TFMessage"], msg, log_time=t0)
        if with_calibration:
            Km = np.asarray(K, dtype=float).reshape(3, 3)
            info = {
                "header": _header(t0, optical),
                "height": height,
                "width": width,
                "distortion_model": "plumb_bob",
                "d": [float(x) for x in np.asarray(D, dtype=float)],
                "k": Km.ravel().tolist(),
                "r": np.eye(3).ravel().tolist(),
                "p": np.hstack([Km, np.zeros((3, 1))]).ravel().tolist(),
                "binning_x": 0,
                "binning_y": 0,
                "roi": {"x_offset": 0, "y_offset": 0, "height": 0, "width": 0, "do_rectify": False},
            }
            w.write_message(
                f"{p}/camera/camera_info", schemas["sensor_msgs/msg/CameraInfo"], info, log_time=t0
            )
        events: list[tuple[int, int, object]] = []
        events += [(t, 0, ("pose", pos, q, cov)) for t, pos, q, cov in poses]
        events += [(t, 1, ("image", data)) for t, data in images]
        events += [(t, 2, ("raw", img)) for t, img in raw_images]
        for t, _, ev in sorted(events, key=lambda e: (e[0], e[1])):
            if ev[0] == "pose":
                _, pos, q, cov = ev
                pwc = {
                    "pose": {"position": _xyz(pos), "orientation": _q(q)},
                    "covariance": (np.zeros(36) if cov is None else np.asarray(cov, float).ravel()).tolist(),
                }
                if pose_kind == "pose":
                    msg = {"header": _header(t, "map"), "pose": pwc}
                    w.write_message(
                        f"{p}/pose", schemas["geometry_msgs/msg/PoseWithCovarianceStamped"], msg, log_time=t
                    )
                else:
                    zero = {"x": 0.0, "y": 0.0, "z": 0.0}
                    msg = {
                        "header": _header(t, "map"),
                        "child_frame_id": body if odometry_child is None else odometry_child,
                        "pose": pwc,
                        "twist": {"twist": {"linear": zero, "angular": zero}, "covariance": [0.0] * 36},
                    }
                    w.write_message(f"{p}/odom", schemas["nav_msgs/msg/Odometry"], msg, log_time=t)
            elif ev[0] == "image":
                msg = {"header": _header(t, optical), "format": "jpeg", "data": ev[1]}
                w.write_message(
                    f"{p}/camera/image_raw/compressed",
                    schemas["sensor_msgs/msg/CompressedImage"],
                    msg,
                    log_time=t,
                )
            else:
                img = np.ascontiguousarray(ev[1])
                h, wd = img.shape[:2]
                msg = {
                    "header": _header(t, optical),
                    "height": h,
                    "width": wd,
                    "encoding": "rgb8",
                    "is_bigendian": 0,
                    "step": wd * 3,
                    "data": img.tobytes(),
                }
                w.write_message(f"{p}/camera/image_raw", schemas["sensor_msgs/msg/Image"], msg, log_time=t)
        w.finish()
    return path
