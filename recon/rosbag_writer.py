"""A flight log rewritten as a ROS bag with rosbags' writers: rosbag2 (.db3 or .mcap storage) or ROS 1 .bag.

What recon reads is carried over, as the nearest standard ROS message: images (sensor_msgs CompressedImage /
Image), calibration (CameraInfo), poses (PoseWithCovarianceStamped, Odometry children as
PoseWithCovarianceStamped; PoseStamped otherwise), transforms (tf2_msgs/TFMessage), IMU (sensor_msgs/Imu).
MCAP metadata and attachments have no place in a bag and are dropped. Used to check that recon reads the same
flight the same way in every container.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any, Literal

import numpy as np
from rosbags.rosbag1 import Writer as Writer1
from rosbags.rosbag2 import StoragePlugin
from rosbags.rosbag2 import Writer as Writer2
from rosbags.typesys import Stores, get_typestore

from recon import logs
from recon import mcap_reader as mr

BagFormat = Literal["ros1", "db3", "mcap"]


def build(store: Any, msgtype: str, value: dict[str, Any]) -> Any:
    """A rosbags message of `msgtype` from a dict in ROS 2 spelling: field names match case-insensitively
    (ROS 1 spells CameraInfo's matrices K, D), missing fields take zero values."""
    lower = {k.lower(): v for k, v in value.items()}
    kwargs = {
        name: _field(store, node.name, spec, lower.get(name.lower()))
        for name, (node, spec) in store.fielddefs[msgtype][1]
    }
    return store.types[msgtype](**kwargs)


def _field(store: Any, node: str, spec: Any, v: Any) -> Any:
    if node == "NAME":
        return build(store, spec, v or {})
    if node == "BASE":
        typ = spec[0]
        if typ == "string":
            return "" if v is None else str(v)
        if typ == "bool":
            return bool(v)
        return type(np.zeros(1, dtype=_NP[typ])[0].item())(v or 0)
    inner, size = spec
    if inner[0].name == "BASE" and inner[1][0] in _NP:
        dtype = _NP[inner[1][0]]
        if v is None:
            return np.zeros(size, dtype=dtype)
        if isinstance(v, bytes | bytearray | memoryview):
            return np.frombuffer(bytes(v), dtype=np.uint8).copy()
        return np.asarray(v, dtype=dtype)
    return [_field(store, inner[0].name, inner[1], x) for x in (v or [])]


_NP = {
    "float64": np.float64, "float32": np.float32, "uint8": np.uint8, "int8": np.int8, "uint16": np.uint16,
    "int16": np.int16, "uint32": np.uint32, "int32": np.int32, "uint64": np.uint64, "int64": np.int64,
    "byte": np.uint8, "char": np.uint8, "octet": np.uint8,
}  # fmt: skip


def _time(ns: int) -> dict[str, int]:
    s, n = divmod(int(ns), 1_000_000_000)
    return {"sec": s, "nanosec": n}


def _hdr(ns: int, frame: str) -> dict[str, Any]:
    return {"stamp": _time(ns), "frame_id": frame}


def _xyz(v: Any) -> dict[str, float]:
    return dict(zip("xyz", map(float, v)))


def _quat(q: Any) -> dict[str, float]:
    return dict(zip("xyzw", map(float, q)))


def _tf(m: mr.TransformMsg) -> dict[str, Any]:
    return {
        "header": _hdr(m.stamp_ns, m.parent_frame_id),
        "child_frame_id": m.child_frame_id,
        "transform": {"translation": _xyz(m.translation_m), "rotation": _quat(m.q_xyzw)},
    }


def ros_message(m: mr.LogMessage) -> tuple[str, dict[str, Any]] | None:
    """(ROS message type, value in ROS 2 spelling) for one normalised record, None for what is not carried."""
    if isinstance(m, mr.ImageMsg):
        return "sensor_msgs/msg/CompressedImage", {
            "header": _hdr(m.stamp_ns, m.frame_id), "format": m.format, "data": m.data,
        }  # fmt: skip
    if isinstance(m, mr.RawImageMsg):
        return "sensor_msgs/msg/Image", {
            "header": _hdr(m.stamp_ns, m.frame_id), "height": m.height, "width": m.width,
            "encoding": m.encoding, "is_bigendian": int(m.is_bigendian), "step": m.step, "data": m.data,
        }  # fmt: skip
    if isinstance(m, mr.CalibrationMsg):
        K = np.asarray(m.K, float)
        return "sensor_msgs/msg/CameraInfo", {
            "header": _hdr(m.stamp_ns, m.frame_id), "height": m.height, "width": m.width,
            "distortion_model": m.distortion_model or "plumb_bob", "d": np.asarray(m.D, float).tolist(),
            "k": K.ravel().tolist(), "r": np.eye(3).ravel().tolist(),
            "p": np.hstack([K, np.zeros((3, 1))]).ravel().tolist(),
        }  # fmt: skip
    if isinstance(m, mr.PoseMsg):
        pose = {"position": _xyz(m.position_m), "orientation": _quat(m.q_xyzw)}
        if m.covariance is None:
            return "geometry_msgs/msg/PoseStamped", {"header": _hdr(m.stamp_ns, m.frame_id), "pose": pose}
        cov = np.asarray(m.covariance, float).ravel().tolist()
        return "geometry_msgs/msg/PoseWithCovarianceStamped", {
            "header": _hdr(m.stamp_ns, m.frame_id), "pose": {"pose": pose, "covariance": cov},
        }  # fmt: skip
    if isinstance(m, mr.TransformMsg):
        return "tf2_msgs/msg/TFMessage", {"transforms": [_tf(m)]}
    if isinstance(m, mr.ImuMsg):
        return "sensor_msgs/msg/Imu", {
            "header": _hdr(m.stamp_ns, m.frame_id), "orientation": {"w": 1.0},
            "angular_velocity": _xyz(m.gyro_radps), "linear_acceleration": _xyz(m.accel_mps2),
        }  # fmt: skip
    return None


def write_bag(messages: Iterable[tuple[str, int, str, dict[str, Any]]], out: Path, fmt: BagFormat) -> Path:
    """Write (topic, log time ns, ROS message type, value) in order as a bag at `out` (a directory for
    rosbag2, a .bag file for ROS 1). `out` must not exist."""
    ros1 = fmt == "ros1"
    store = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    if ros1:
        # Noetic's store lacks tf2_msgs/TFMessage; its definition is the same in ROS 1 and ROS 2.
        tf = "tf2_msgs/msg/TFMessage"
        store.register({tf: get_typestore(Stores.ROS2_HUMBLE).fielddefs[tf]})
        writer: Any = Writer1(out)
    else:
        plugin = StoragePlugin.MCAP if fmt == "mcap" else StoragePlugin.SQLITE3
        writer = Writer2(out, version=9, storage_plugin=plugin)
    conns: dict[tuple[str, str], Any] = {}
    with writer:
        for topic, t_ns, msgtype, value in messages:
            key = (topic, msgtype)
            if key not in conns:
                conns[key] = writer.add_connection(topic, msgtype, typestore=store)
            msg = build(store, msgtype, value)
            data = store.serialize_ros1(msg, msgtype) if ros1 else store.serialize_cdr(msg, msgtype)
            writer.write(conns[key], int(t_ns), data)
    return out


def convert_log(src: Path, out: Path, fmt: BagFormat) -> Path:
    """Every record recon reads from the log `src`, written as a bag at `out`; the transforms of one logged
    message stay one TFMessage."""
    index = logs.read_index(src)

    def records() -> Iterator[tuple[str, int, str, dict[str, Any]]]:
        tfs: list[mr.TransformMsg] = []

        def flush() -> Iterator[tuple[str, int, str, dict[str, Any]]]:
            if tfs:
                value = {"transforms": [_tf(t) for t in tfs]}
                yield tfs[0].topic, tfs[0].log_ns, "tf2_msgs/msg/TFMessage", value
                tfs.clear()

        with logs.open_log(src) as log:
            for m in log.messages(sorted(index.channels)):
                if isinstance(m, mr.TransformMsg):
                    if tfs and (tfs[0].topic, tfs[0].log_ns) != (m.topic, m.log_ns):
                        yield from flush()
                    tfs.append(m)
                    continue
                yield from flush()
                got = None if isinstance(m, mr.BadMsg) else ros_message(m)
                if got is not None:
                    yield m.topic, m.log_ns, got[0], got[1]
            yield from flush()

    return write_bag(records(), out, fmt)
