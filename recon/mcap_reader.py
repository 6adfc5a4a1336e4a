"""Reading flight logs (MCAP): the index from the summary, messages decoded into plain records, salvage of
damaged files. The only recon module that imports mcap (and the protobuf / ROS 2 decoders).

What it gives the rest of recon
- `read_index(path) -> LogIndex`: channels (topic, schema, encodings, message count, time range), metadata,
  attachment names and a fingerprint, from the summary section alone (no scan). A log without a usable
  summary (truncated by a crash, or written without an index) is scanned once with the streaming reader
  instead, and the index says so (`indexed`, `truncated`).
- `McapLog(path).messages(topics)`: the messages of some topics in file order, each decoded and normalised
  into a small record (`ImageMsg`, `RawImageMsg`, `CalibrationMsg`, `PoseMsg`, `TransformMsg`, or `BadMsg`
  for a message that does not decode) whatever the family it was written in: Foxglove protobuf, Foxglove
  JSON (bytes as base64, time as {sec, nsec}) or ROS 2 CDR (`sensor_msgs`, `geometry_msgs`, `nav_msgs`,
  `tf2_msgs`). Indexed logs are read chunk by chunk through the chunk index with CRC checks, so a damaged
  chunk costs its own messages only; unindexed logs are streamed until the first unreadable record.
  `McapLog.read_report` then says how many messages were read out of how many (known or estimated).

Units and conventions: times are integer nanoseconds as logged (`log_ns`; `stamp_ns` is the measurement
time the message carries, falling back to log time when it carries none); positions metres; quaternions
x, y, z, w; a transform `parent -> child` is `parent_from_child`; intrinsics K are 3x3 in the OpenCV/ROS
pixel-centre convention as logged; pose covariances are the 6x6 ROS matrix (x, y, z, rot x, y, z), or None
when the log carries none (ROS uses all zeros for "unknown").
"""

from __future__ import annotations

import base64
import hashlib
import io
import json
import struct
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np
from mcap.data_stream import ReadDataStream
from mcap.decoder import DecoderFactory
from mcap.exceptions import EndOfFile, McapError
from mcap.reader import FOOTER_SIZE, make_reader
from mcap.records import Attachment, Channel, Chunk, Footer, Header, Message, Metadata, Schema
from mcap.stream_reader import MAGIC_SIZE, StreamReader, breakup_chunk
from mcap_protobuf.decoder import DecoderFactory as ProtobufDecoderFactory
from mcap_ros2.decoder import DecoderFactory as Ros2DecoderFactory
from numpy.typing import NDArray

from aerial_common.errors import InputFileError

F64 = NDArray[np.float64]

__all__ = [
    "KIND_CALIBRATION",
    "KIND_IMAGE",
    "KIND_POSE",
    "KIND_RAW_IMAGE",
    "KIND_TRANSFORM",
    "AttachmentInfo",
    "BadMsg",
    "CalibrationMsg",
    "ChannelInfo",
    "ImageMsg",
    "GnssMsg",
    "ImuMsg",
    "LogIndex",
    "McapLog",
    "PoseMsg",
    "RangeMsg",
    "RawImageMsg",
    "ReadReport",
    "TransformMsg",
    "normalise_schema_name",
    "pose_rank",
    "read_index",
    "schema_kind",
]

# --- what a schema carries ----------------------------------------------------------------------------
KIND_IMAGE = "image"  # compressed image (JPEG / PNG bytes)
KIND_RAW_IMAGE = "raw_image"  # uncompressed pixels
KIND_CALIBRATION = "calibration"
KIND_POSE = "pose"
KIND_TRANSFORM = "transform"
KIND_PATH = "path"  # a planned path: a list of poses in one message
KIND_IMU = "imu"  # gyro + specific force in the body frame
KIND_RANGE = "range"  # one UWB two-way range to one anchor (the log contract's own JSON schema)
KIND_GNSS = "gnss"  # a WGS84 fix (sensor_msgs/NavSatFix)

_SCHEMA_KINDS: dict[str, str] = {
    "foxglove.CompressedImage": KIND_IMAGE,
    "sensor_msgs/CompressedImage": KIND_IMAGE,
    "foxglove.RawImage": KIND_RAW_IMAGE,
    "sensor_msgs/Image": KIND_RAW_IMAGE,
    "foxglove.CameraCalibration": KIND_CALIBRATION,
    "sensor_msgs/CameraInfo": KIND_CALIBRATION,
    "geometry_msgs/PoseWithCovarianceStamped": KIND_POSE,
    "nav_msgs/Odometry": KIND_POSE,
    "geometry_msgs/PoseStamped": KIND_POSE,
    "foxglove.PoseInFrame": KIND_POSE,
    "px4_msgs/VehicleOdometry": KIND_POSE,
    "foxglove.FrameTransform": KIND_TRANSFORM,
    "foxglove.FrameTransforms": KIND_TRANSFORM,
    "tf2_msgs/TFMessage": KIND_TRANSFORM,
    "geometry_msgs/TransformStamped": KIND_TRANSFORM,
    "foxglove.PosesInFrame": KIND_PATH,
    "nav_msgs/Path": KIND_PATH,
    "sensor_msgs/Imu": KIND_IMU,
    "aerial_inspector.UwbRange": KIND_RANGE,
    "sensor_msgs/NavSatFix": KIND_GNSS,
}
# Preference among pose sources of one agent: a covariance beats none, a pose message beats a transform.
_POSE_RANK = {
    "geometry_msgs/PoseWithCovarianceStamped": 0,
    "nav_msgs/Odometry": 1,
    "px4_msgs/VehicleOdometry": 1,
    "geometry_msgs/PoseStamped": 2,
    "foxglove.PoseInFrame": 3,
    "foxglove.FrameTransform": 4,
    "foxglove.FrameTransforms": 5,
    "tf2_msgs/TFMessage": 5,
    "geometry_msgs/TransformStamped": 5,
    "sensor_msgs/NavSatFix": 6,  # positions only: the last resort
}


def normalise_schema_name(name: str) -> str:
    """ROS 2 writes 'pkg/msg/Type', ROS 1 style 'pkg/Type'; Foxglove 'foxglove.Type'. One spelling."""
    parts = name.split("/")
    if len(parts) == 3 and parts[1] == "msg":
        return f"{parts[0]}/{parts[2]}"
    return name


def schema_kind(schema_name: str) -> str | None:
    """KIND_* of a schema, or None for one recon does not read."""
    return _SCHEMA_KINDS.get(normalise_schema_name(schema_name))


def pose_rank(schema_name: str) -> int:
    """Lower is better: pose-with-covariance first, transforms last."""
    return _POSE_RANK.get(normalise_schema_name(schema_name), 99)


# --- the index --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class ChannelInfo:
    topic: str
    schema_name: str
    schema_encoding: str
    message_encoding: str
    count: int
    # Bounds from the chunk index: the union of the time ranges of the chunks holding this channel, so
    # possibly wider than the channel's own first and last message.
    start_ns: int
    end_ns: int

    @property
    def kind(self) -> str | None:
        return schema_kind(self.schema_name)


@dataclass(frozen=True)
class AttachmentInfo:
    name: str
    media_type: str
    size_bytes: int


@dataclass(frozen=True)
class LogIndex:
    """What a log holds, from its summary (`indexed`) or from one streaming scan.

    `truncated`: the file ends before its footer (a crashed or still-running writer); the counts are then
    those of the readable part, and `estimated_total` extrapolates the message count to the file size.
    `fingerprint` identifies the content: SHA-256 of the header and the summary section (which holds the
    data section's CRC) when there is one, else of the whole file.
    """

    path: Path
    size_bytes: int
    library: str
    profile: str
    channels: dict[str, ChannelInfo]
    metadata: dict[str, dict[str, str]]
    attachments: list[AttachmentInfo]
    message_count: int
    start_ns: int
    end_ns: int
    indexed: bool
    truncated: bool
    fingerprint: str
    estimated_total: int | None = None
    problem: str = ""  # why the index could not be used, when it could not

    def of_kind(self, kind: str) -> list[ChannelInfo]:
        return [c for c in self.channels.values() if c.kind == kind]

    @property
    def duration_s(self) -> float:
        return max(0, self.end_ns - self.start_ns) * 1e-9


# --- normalised messages -----------------------------------------------------------------------------------
@dataclass(frozen=True)
class ImageMsg:
    topic: str
    log_ns: int
    stamp_ns: int
    frame_id: str
    format: str  # as logged, lower case: "jpeg", "png", ...
    data: bytes = field(repr=False)


@dataclass(frozen=True)
class RawImageMsg:
    topic: str
    log_ns: int
    stamp_ns: int
    frame_id: str
    width: int
    height: int
    encoding: str  # ROS / Foxglove encoding name: rgb8, bgr8, mono8, mono16, ...
    step: int
    is_bigendian: bool
    data: bytes = field(repr=False)


@dataclass(frozen=True)
class CalibrationMsg:
    topic: str
    log_ns: int
    stamp_ns: int
    frame_id: str
    width: int
    height: int
    K: F64  # 3x3, OpenCV pixel centres
    D: F64
    distortion_model: str


@dataclass(frozen=True)
class PoseMsg:
    """`frame_id_from_child` pose: position (m) and orientation of the child (body) in `frame_id`."""

    topic: str
    log_ns: int
    stamp_ns: int
    frame_id: str
    child_frame_id: str  # "" where the message does not say (PoseStamped, PoseInFrame, ...)
    position_m: F64
    q_xyzw: F64
    covariance: F64 | None  # 6x6 (x, y, z, rot_x, rot_y, rot_z), None when not logged


@dataclass(frozen=True)
class TransformMsg:
    topic: str
    log_ns: int
    stamp_ns: int
    parent_frame_id: str
    child_frame_id: str
    translation_m: F64
    q_xyzw: F64


@dataclass(frozen=True)
class PathMsg:
    """A path (planned route): poses of the body in `frame_id`, in order."""

    topic: str
    log_ns: int
    stamp_ns: int
    frame_id: str
    positions_m: F64  # (N, 3)
    q_xyzw: F64  # (N, 4)


@dataclass(frozen=True)
class ImuMsg:
    """One IMU sample in the body frame `frame_id`: angular velocity (rad/s) and specific force (m/s²)."""

    topic: str
    log_ns: int
    stamp_ns: int
    frame_id: str
    gyro_radps: F64
    accel_mps2: F64


@dataclass(frozen=True)
class RangeMsg:
    """One two-way range from the tag on `frame_id` to anchor `anchor_id` (positions in the site metadata)."""

    topic: str
    log_ns: int
    stamp_ns: int
    frame_id: str
    anchor_id: int
    range_m: float
    sigma_m: float


@dataclass(frozen=True)
class GnssMsg:
    """One GNSS fix (sensor_msgs/NavSatFix): WGS84 latitude / longitude (deg), ellipsoidal altitude (m), the
    fix status (-1 NO_FIX, 0 FIX, 1 SBAS, 2 GBAS) and the 3x3 position covariance (m², ENU), None when the
    message says it is unknown."""

    topic: str
    log_ns: int
    stamp_ns: int
    frame_id: str
    status: int
    lat_deg: float
    lon_deg: float
    alt_m: float
    covariance_enu: F64 | None


@dataclass(frozen=True)
class BadMsg:
    """A message that did not decode; `kind` is what its channel should have carried."""

    topic: str
    log_ns: int
    kind: str | None
    reason: str


LogMessage = (
    ImageMsg
    | RawImageMsg
    | CalibrationMsg
    | PoseMsg
    | TransformMsg
    | PathMsg
    | ImuMsg
    | RangeMsg
    | GnssMsg
    | BadMsg
)


@dataclass
class ReadReport:
    """How much of the requested topics one `messages()` pass read."""

    read: int = 0
    expected: int | None = None  # from the statistics; None when unknown
    expected_is_estimate: bool = False
    chunks_skipped: int = 0
    error: str = ""  # what stopped or damaged the reading, "" when nothing did

    @property
    def complete(self) -> bool:
        return (
            not self.error
            and self.chunks_skipped == 0
            and (self.expected is None or self.read >= self.expected)
        )

    def describe(self) -> str:
        """'read 480 of ~500 messages' (the caller says why)."""
        if self.expected is None:
            return f"read {self.read} messages"
        return f"read {self.read} of {'~' if self.expected_is_estimate else ''}{self.expected} messages"


# --- decoding -----------------------------------------------------------------------------------------------
class _JsonDecoderFactory(DecoderFactory):
    """mcap ships no JSON decoder: message encoding "json" decodes to plain Python objects."""

    def decoder_for(self, message_encoding: str, schema: Schema | None) -> Callable[[bytes], Any] | None:
        if message_encoding != "json":
            return None
        return lambda data: json.loads(data)


_MISSING = object()


def _g(obj: Any, name: str, default: Any = _MISSING) -> Any:
    """Field `name` of a protobuf / ROS 2 message object or a JSON dict."""
    if isinstance(obj, dict):
        if name in obj:
            return obj[name]
    elif hasattr(obj, name):
        return getattr(obj, name)
    if default is _MISSING:
        raise KeyError(name)
    return default


def _has(obj: Any, name: str) -> bool:
    return _g(obj, name, None) is not None


def _time_ns(t: Any) -> int:
    """Nanoseconds of a protobuf Timestamp (seconds, nanos), a ROS 2 Time (sec, nanosec) or a JSON
    {sec, nsec}."""
    for s, n in (("seconds", "nanos"), ("sec", "nanosec"), ("sec", "nsec")):
        if _has(t, s) and _has(t, n):
            return int(_g(t, s)) * 1_000_000_000 + int(_g(t, n))
    raise KeyError("time")


def _stamp(msg: Any, log_ns: int) -> int:
    """The measurement time a message carries (header.stamp or timestamp), else its log time."""
    try:
        if _has(msg, "header"):
            ns = _time_ns(_g(_g(msg, "header"), "stamp"))
        elif _has(msg, "timestamp"):
            ns = _time_ns(_g(msg, "timestamp"))
        else:
            return log_ns
    except KeyError:
        return log_ns
    return ns if ns > 0 else log_ns


def _vec3(v: Any) -> F64:
    return np.array([float(_g(v, "x")), float(_g(v, "y")), float(_g(v, "z"))])


def _quat(q: Any) -> F64:
    out = np.array([float(_g(q, c, 0.0)) for c in "xyz"] + [float(_g(q, "w"))])
    n = float(np.linalg.norm(out))
    if not np.isfinite(n) or n < 1e-9:
        raise ValueError("zero or non-finite quaternion")
    return out / n


def _bytes(v: Any) -> bytes:
    if isinstance(v, str):  # Foxglove JSON carries bytes as base64
        return base64.b64decode(v)
    return bytes(v)


def _covariance(values: Any) -> F64 | None:
    c = np.asarray(list(values), dtype=float)
    if c.size != 36 or not np.all(np.isfinite(c)) or not np.any(c):
        return None
    c = c.reshape(6, 6)
    return 0.5 * (c + c.T)


def _frame(msg: Any) -> str:
    if _has(msg, "header"):
        return str(_g(_g(msg, "header"), "frame_id", ""))
    return str(_g(msg, "frame_id", ""))


def _normalise(topic: str, schema: str, log_ns: int, msg: Any) -> list[LogMessage]:
    """Decoded message of a known schema -> normalised record(s)."""
    t = _stamp(msg, log_ns)
    if schema in ("foxglove.CompressedImage", "sensor_msgs/CompressedImage"):
        fmt = str(_g(msg, "format", "")).strip().lower()
        return [ImageMsg(topic, log_ns, t, _frame(msg), fmt, _bytes(_g(msg, "data")))]
    if schema in ("foxglove.RawImage", "sensor_msgs/Image"):
        return [
            RawImageMsg(
                topic, log_ns, t, _frame(msg), int(_g(msg, "width")), int(_g(msg, "height")),
                str(_g(msg, "encoding")), int(_g(msg, "step")), bool(_g(msg, "is_bigendian", False)),
                _bytes(_g(msg, "data")),
            )
        ]  # fmt: skip
    if schema in ("foxglove.CameraCalibration", "sensor_msgs/CameraInfo"):
        # ROS 2 spells the matrices k, d; Foxglove and ROS 1 K, D.
        K = np.asarray(list(_g(msg, "K", None) or _g(msg, "k", [])), dtype=float)
        D = np.asarray(list(_g(msg, "D", None) or _g(msg, "d", [])), dtype=float)
        if K.size != 9:
            raise ValueError(f"calibration K has {K.size} values, not 9")
        return [
            CalibrationMsg(
                topic, log_ns, t, _frame(msg), int(_g(msg, "width")), int(_g(msg, "height")),
                K.reshape(3, 3), D, str(_g(msg, "distortion_model", "")),
            )
        ]  # fmt: skip
    if schema == "geometry_msgs/PoseWithCovarianceStamped":
        pwc = _g(msg, "pose")
        pose = _g(pwc, "pose")
        p, q = _vec3(_g(pose, "position")), _quat(_g(pose, "orientation"))
        return [PoseMsg(topic, log_ns, t, _frame(msg), "", p, q, _covariance(_g(pwc, "covariance")))]
    if schema == "nav_msgs/Odometry":
        pwc = _g(msg, "pose")
        pose = _g(pwc, "pose")
        p, q = _vec3(_g(pose, "position")), _quat(_g(pose, "orientation"))
        child = str(_g(msg, "child_frame_id", ""))
        return [PoseMsg(topic, log_ns, t, _frame(msg), child, p, q, _covariance(_g(pwc, "covariance")))]
    if schema in ("geometry_msgs/PoseStamped", "foxglove.PoseInFrame"):
        pose = _g(msg, "pose")
        p, q = _vec3(_g(pose, "position")), _quat(_g(pose, "orientation"))
        return [PoseMsg(topic, log_ns, t, _frame(msg), "", p, q, None)]
    if schema == "px4_msgs/VehicleOdometry":
        return [_px4_odometry(topic, log_ns, msg)]
    if schema in ("foxglove.PosesInFrame", "nav_msgs/Path"):
        # Foxglove lists poses; nav_msgs/Path lists PoseStamped (each with its own header).
        poses = [_g(ps, "pose", ps) if schema == "nav_msgs/Path" else ps for ps in _g(msg, "poses")]
        pos = np.array([_vec3(_g(ps, "position")) for ps in poses], dtype=float).reshape(-1, 3)
        quat = np.array([_quat(_g(ps, "orientation")) for ps in poses], dtype=float).reshape(-1, 4)
        return [PathMsg(topic, log_ns, t, _frame(msg), pos, quat)]
    if schema == "sensor_msgs/Imu":
        gyro, acc = _vec3(_g(msg, "angular_velocity")), _vec3(_g(msg, "linear_acceleration"))
        return [ImuMsg(topic, log_ns, t, _frame(msg), gyro, acc)]
    if schema == "aerial_inspector.UwbRange":
        return [
            RangeMsg(
                topic, log_ns, t, str(_g(msg, "tag_frame_id", "")), int(_g(msg, "anchor_id")),
                float(_g(msg, "range_m")), float(_g(msg, "sigma_m")),
            )
        ]  # fmt: skip
    if schema == "sensor_msgs/NavSatFix":
        cov = np.asarray(list(_g(msg, "position_covariance", [])), dtype=float)
        known = int(_g(msg, "position_covariance_type", 0)) > 0 and cov.size == 9 and np.all(np.isfinite(cov))
        return [
            GnssMsg(
                topic, log_ns, t, _frame(msg), int(_g(_g(msg, "status"), "status")),
                float(_g(msg, "latitude")), float(_g(msg, "longitude")), float(_g(msg, "altitude")),
                cov.reshape(3, 3) if known else None,
            )
        ]  # fmt: skip
    if schema in ("foxglove.FrameTransforms", "tf2_msgs/TFMessage"):
        out: list[LogMessage] = []
        for tf in _g(msg, "transforms"):
            out.extend(_normalise(topic, _single_transform_schema(tf), log_ns, tf))
        return out
    if schema == "foxglove.FrameTransform":
        return [
            TransformMsg(
                topic, log_ns, t, str(_g(msg, "parent_frame_id")), str(_g(msg, "child_frame_id")),
                _vec3(_g(msg, "translation")), _quat(_g(msg, "rotation")),
            )
        ]  # fmt: skip
    if schema == "geometry_msgs/TransformStamped":
        tr = _g(msg, "transform")
        return [
            TransformMsg(
                topic, log_ns, t, _frame(msg), str(_g(msg, "child_frame_id")),
                _vec3(_g(tr, "translation")), _quat(_g(tr, "rotation")),
            )
        ]  # fmt: skip
    return []


# PX4's frame ids as recon.frame_tree names them (it converts NED/FRD to ENU/FLU).
PX4_POSE_FRAMES = {1: "px4/ned", 2: "px4/frd_world"}
PX4_BODY_FRAME = "px4/frd"


def _px4_odometry(topic: str, log_ns: int, msg: Any) -> PoseMsg:
    """px4_msgs/VehicleOdometry as logged: NED (or FRD-world) position, q (w, x, y, z) of the FRD body;
    variances on the diagonal. Its stamps count from the autopilot's boot, so the log time is used."""
    frame = PX4_POSE_FRAMES.get(int(_g(msg, "pose_frame", 1)))
    if frame is None:
        raise ValueError(f"pose_frame {_g(msg, 'pose_frame')} is neither NED (1) nor FRD (2)")
    w, x, y, z = (float(v) for v in _g(msg, "q"))
    q = _quat({"x": x, "y": y, "z": z, "w": w})
    p = np.array([float(v) for v in _g(msg, "position")])
    var = np.array([float(v) for k in ("position_variance", "orientation_variance") for v in _g(msg, k, [])])
    cov = np.diag(var) if var.size == 6 and np.all(np.isfinite(var)) and np.any(var > 0) else None
    if not np.all(np.isfinite(p)):
        raise ValueError("non-finite position")
    return PoseMsg(topic, log_ns, log_ns, frame, PX4_BODY_FRAME, p, q, cov)


def _single_transform_schema(tf: Any) -> str:
    # tf2_msgs/TFMessage holds geometry_msgs/TransformStamped; foxglove.FrameTransforms FrameTransform.
    return "geometry_msgs/TransformStamped" if _has(tf, "transform") else "foxglove.FrameTransform"


# --- files -------------------------------------------------------------------------------------------------
_READ_ERRORS = (McapError, struct.error, ValueError, EOFError, OSError, MemoryError, KeyError)


def _describe(exc: BaseException) -> str:
    """A reading failure in words (a truncated file raises EndOfFile or struct.error mid-record)."""
    if isinstance(exc, EndOfFile | struct.error):
        return "the file ends in the middle of a record"
    return f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__


def _open(path: Path) -> BinaryIO:
    if not path.exists():
        raise InputFileError(f"{path}: no such file")
    if path.is_dir():
        raise InputFileError(f"{path}: is a directory, not an MCAP log")
    try:
        return open(path, "rb")
    except OSError as exc:
        raise InputFileError(f"{path}: cannot be read ({exc.strerror or exc})") from None


def _check_magic(f: BinaryIO, path: Path) -> None:
    head = f.read(MAGIC_SIZE)
    f.seek(0)
    if len(head) < MAGIC_SIZE or not head.startswith(b"\x89MCAP"):
        raise InputFileError(f"{path}: not an MCAP file (it does not start with the MCAP magic bytes)")


def _read_footer(f: BinaryIO) -> Footer | None:
    try:
        f.seek(-(FOOTER_SIZE + MAGIC_SIZE), io.SEEK_END)
        rec = next(StreamReader(f, skip_magic=True).records)
    except (*_READ_ERRORS, StopIteration):
        return None
    return rec if isinstance(rec, Footer) else None


def _fingerprint(f: BinaryIO, size: int, footer: Footer | None) -> str:
    h = hashlib.sha256()
    h.update(str(size).encode())
    f.seek(0)
    if footer is not None and footer.summary_start > 0:
        h.update(f.read(min(size, 4096)))
        # The DataEnd record (13 bytes) just before the summary carries the CRC of the whole data section.
        f.seek(max(0, footer.summary_start - 13))
        h.update(b"summary")
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
        return "summary-sha256:" + h.hexdigest()
    for block in iter(lambda: f.read(1 << 20), b""):
        h.update(block)
    return "file-sha256:" + h.hexdigest()


def _channel_info(ch: Channel, schema: Schema | None, count: int, start: int, end: int) -> ChannelInfo:
    return ChannelInfo(
        topic=ch.topic,
        schema_name=schema.name if schema else "",
        schema_encoding=schema.encoding if schema else "",
        message_encoding=ch.message_encoding,
        count=count,
        start_ns=start,
        end_ns=end,
    )


_INDEX_CACHE: dict[tuple[str, int, int], LogIndex] = {}


def read_index(path: str | Path) -> LogIndex:
    """The log's index: from the summary when there is a usable one, else from one streaming scan.
    Cached per process by (path, size, modification time): an unindexed log is scanned once."""
    path = Path(path)
    try:
        st = path.stat()
        key = (str(path.resolve()), st.st_size, st.st_mtime_ns)
    except OSError:
        key = None
    if key is not None and key in _INDEX_CACHE:
        return _INDEX_CACHE[key]
    index = _read_index(path)
    if key is not None:
        if len(_INDEX_CACHE) > 64:
            _INDEX_CACHE.clear()
        _INDEX_CACHE[key] = index
    return index


def _read_index(path: Path) -> LogIndex:
    with _open(path) as f:
        _check_magic(f, path)
        size = path.stat().st_size
        footer = _read_footer(f)
        fingerprint = _fingerprint(f, size, footer)
        f.seek(0)
        problem = ""
        if footer is None:
            problem = "no footer (the file is truncated or still being written)"
        elif footer.summary_start == 0:
            problem = "no summary section (written without an index)"
        else:
            try:
                return _index_from_summary(f, path, size, fingerprint)
            except _Unindexed as exc:
                problem = str(exc)
            except _READ_ERRORS as exc:
                problem = f"unreadable summary ({type(exc).__name__}: {exc})"
        f.seek(0)
        return _index_by_scan(f, path, size, fingerprint, problem)


class _Unindexed(Exception):
    pass


def _header(f: BinaryIO) -> Header | None:
    f.seek(0)
    try:
        rec = next(StreamReader(f, skip_magic=False).records)
    except (*_READ_ERRORS, StopIteration):
        return None
    return rec if isinstance(rec, Header) else None


def _index_from_summary(f: BinaryIO, path: Path, size: int, fingerprint: str) -> LogIndex:
    header = _header(f)
    f.seek(0)
    reader = make_reader(f)
    summary = reader.get_summary()
    if summary is None or summary.statistics is None:
        raise _Unindexed("summary without statistics")
    if not summary.chunk_indexes and summary.statistics.message_count > 0:
        raise _Unindexed("messages outside chunks (no chunk index)")
    stats = summary.statistics
    # Per-channel time ranges: the union over the chunks that hold each channel (chunk index only).
    start: dict[int, int] = {}
    end: dict[int, int] = {}
    for ci in summary.chunk_indexes:
        for cid in ci.message_index_offsets:
            start[cid] = min(start.get(cid, ci.message_start_time), ci.message_start_time)
            end[cid] = max(end.get(cid, ci.message_end_time), ci.message_end_time)
    channels: dict[str, ChannelInfo] = {}
    for cid, ch in sorted(summary.channels.items()):
        schema = summary.schemas.get(ch.schema_id)
        n = int(stats.channel_message_counts.get(cid, 0))
        info = _channel_info(ch, schema, n, start.get(cid, 0), end.get(cid, 0))
        channels[ch.topic] = _merge_channel(channels.get(ch.topic), info)
    metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
    attachments = [AttachmentInfo(a.name, a.media_type, int(a.data_size)) for a in summary.attachment_indexes]
    return LogIndex(
        path=path,
        size_bytes=size,
        library=header.library if header else "",
        profile=header.profile if header else "",
        channels=channels,
        metadata=metadata,
        attachments=attachments,
        message_count=int(stats.message_count),
        start_ns=int(stats.message_start_time),
        end_ns=int(stats.message_end_time),
        indexed=True,
        truncated=False,
        fingerprint=fingerprint,
    )


def _merge_channel(old: ChannelInfo | None, new: ChannelInfo) -> ChannelInfo:
    """Two channels on one topic (rare) count as one; the first one's schema names the topic."""
    if old is None:
        return new
    starts = [s for s in (old.start_ns, new.start_ns) if s]
    return ChannelInfo(
        old.topic, old.schema_name, old.schema_encoding, old.message_encoding, old.count + new.count,
        min(starts) if starts else 0, max(old.end_ns, new.end_ns),
    )  # fmt: skip


@dataclass
class _ScanState:
    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    counts: dict[int, int] = field(default_factory=dict)
    start: dict[int, int] = field(default_factory=dict)
    end: dict[int, int] = field(default_factory=dict)
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    attachments: dict[str, Attachment] = field(default_factory=dict)
    header: Header | None = None
    reached_footer: bool = False
    consumed_bytes: int = 0
    error: str = ""


def _scan(f: BinaryIO, on_message: Callable[[Schema | None, Channel, Message], None] | None) -> _ScanState:
    """One pass of the streaming reader over the whole file, stopping at the first unreadable record."""
    st = _ScanState()
    f.seek(0)
    try:
        for rec in StreamReader(f, skip_magic=False, validate_crcs=True).records:
            if isinstance(rec, Message):
                ch = st.channels.get(rec.channel_id)
                if ch is None:
                    continue
                cid = rec.channel_id
                st.counts[cid] = st.counts.get(cid, 0) + 1
                st.start[cid] = min(st.start.get(cid, rec.log_time), rec.log_time)
                st.end[cid] = max(st.end.get(cid, rec.log_time), rec.log_time)
                st.consumed_bytes = f.tell()
                if on_message is not None:
                    on_message(st.schemas.get(ch.schema_id), ch, rec)
            elif isinstance(rec, Schema):
                st.schemas[rec.id] = rec
            elif isinstance(rec, Channel):
                st.channels[rec.id] = rec
            elif isinstance(rec, Metadata):
                st.metadata[rec.name] = dict(rec.metadata)
            elif isinstance(rec, Attachment):
                st.attachments[rec.name] = rec
            elif isinstance(rec, Header):
                st.header = rec
            elif isinstance(rec, Footer):
                st.reached_footer = True
            st.consumed_bytes = max(st.consumed_bytes, f.tell())
    except _READ_ERRORS as exc:
        st.error = _describe(exc)
    return st


def _declared_end(f: BinaryIO, offset: int, size: int) -> int:
    """End offset the record starting at `offset` declares (opcode, 8-byte length), or the file size."""
    f.seek(offset)
    head = f.read(9)
    if len(head) < 9:
        return size
    (length,) = struct.unpack("<Q", head[1:])
    return max(size, offset + 9 + length) if length < (1 << 40) else size


def _index_by_scan(f: BinaryIO, path: Path, size: int, fingerprint: str, problem: str) -> LogIndex:
    st = _scan(f, None)
    channels: dict[str, ChannelInfo] = {}
    for cid, ch in sorted(st.channels.items()):
        info = _channel_info(
            ch, st.schemas.get(ch.schema_id), st.counts.get(cid, 0), st.start.get(cid, 0), st.end.get(cid, 0)
        )
        channels[ch.topic] = _merge_channel(channels.get(ch.topic), info)
    total = sum(st.counts.values())
    truncated = not st.reached_footer
    estimate = None
    if truncated and st.consumed_bytes > 0:
        # The record cut short (usually a chunk) still declares its length: assume it held messages at
        # the density of the complete part. What lay beyond it is unknowable.
        estimate = max(total, round(total * _declared_end(f, st.consumed_bytes, size) / st.consumed_bytes))
    starts = [v for v in st.start.values()]
    ends = [v for v in st.end.values()]
    return LogIndex(
        path=path,
        size_bytes=size,
        library=st.header.library if st.header else "",
        profile=st.header.profile if st.header else "",
        channels=channels,
        metadata=st.metadata,
        attachments=[AttachmentInfo(a.name, a.media_type, len(a.data)) for a in st.attachments.values()],
        message_count=total,
        start_ns=min(starts) if starts else 0,
        end_ns=max(ends) if ends else 0,
        indexed=False,
        truncated=truncated,
        fingerprint=fingerprint,
        estimated_total=estimate,
        problem=problem + (f"; reading stopped at {st.error}" if st.error and truncated else ""),
    )


def _may_hold(chunk_channel_ids: Any, wanted_ids: set[int]) -> bool:
    return not chunk_channel_ids or bool(wanted_ids & set(chunk_channel_ids))


class McapLog:
    """An open flight log: its index, its messages (normalised), its attachments.

    Use as a context manager. `messages()` may be called several times; each call reads the requested
    topics in file order and leaves its ReadReport in `read_report`.
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.index = read_index(self.path)
        self._f = _open(self.path)
        self.read_report = ReadReport()

    def close(self) -> None:
        self._f.close()

    def __enter__(self) -> McapLog:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # --- messages -----------------------------------------------------------------------------------
    def messages(self, topics: Iterable[str]) -> Iterator[LogMessage]:
        """Normalised messages of `topics` (schemas recon knows) in file order."""
        wanted = set(topics)
        report = ReadReport()
        self.read_report = report
        expected = sum(c.count for t, c in self.index.channels.items() if t in wanted)
        if self.index.truncated:
            total, est = self.index.message_count, self.index.estimated_total
            report.expected = round(expected * est / total) if total and est else None
            report.expected_is_estimate = True
        else:
            report.expected = expected
        # New factories per pass: the ROS 2 and protobuf factories cache decoders by schema id.
        factories: list[DecoderFactory] = [
            ProtobufDecoderFactory(),
            Ros2DecoderFactory(),
            _JsonDecoderFactory(),
        ]
        decoders: dict[int, Callable[[bytes], Any] | None] = {}

        def decode(schema: Schema | None, channel: Channel, message: Message) -> list[LogMessage]:
            name = normalise_schema_name(schema.name) if schema else ""
            kind = schema_kind(name)
            if channel.id not in decoders:
                found = None
                for fac in factories:
                    try:
                        found = fac.decoder_for(channel.message_encoding, schema)
                    except Exception:  # a broken schema record: every message of it is undecodable
                        found = None
                    if found is not None:
                        break
                decoders[channel.id] = found
            dec = decoders[channel.id]
            if dec is None:
                why = f"no decoder for {channel.message_encoding} / {name or 'no schema'}"
                return [BadMsg(channel.topic, message.log_time, kind, why)]
            try:
                return _normalise(channel.topic, name, message.log_time, dec(message.data))
            except Exception as exc:  # any decoding failure is one bad message, not a failed run
                return [BadMsg(channel.topic, message.log_time, kind, f"{type(exc).__name__}: {exc}")]

        if self.index.indexed:
            yield from self._indexed(wanted, decode, report)
        else:
            yield from self._streamed(wanted, decode, report)

    def _indexed(
        self,
        wanted: set[str],
        decode: Callable[[Schema | None, Channel, Message], list[LogMessage]],
        report: ReadReport,
    ) -> Iterator[LogMessage]:
        self._f.seek(0)
        summary = make_reader(self._f).get_summary()
        assert summary is not None  # the index said so
        ids = {cid for cid, ch in summary.channels.items() if ch.topic in wanted}
        # A chunk without message indexes may hold anything; others are read only if they hold a topic.
        chunks = [c for c in summary.chunk_indexes if _may_hold(c.message_index_offsets.keys(), ids)]
        chunks.sort(key=lambda c: c.chunk_start_offset)
        for ci in chunks:
            try:
                # Skip the chunk record's opcode (1 byte) and length (8 bytes), as mcap's own reader does.
                self._f.seek(ci.chunk_start_offset + 1 + 8)
                records = breakup_chunk(Chunk.read(ReadDataStream(self._f)), validate_crc=True)
            except _READ_ERRORS as exc:
                report.chunks_skipped += 1
                where = f"damaged chunk at byte {ci.chunk_start_offset} ({type(exc).__name__})"
                report.error = report.error or where
                continue
            for rec in records:
                if isinstance(rec, Message) and rec.channel_id in ids:
                    ch = summary.channels[rec.channel_id]
                    report.read += 1
                    yield from decode(summary.schemas.get(ch.schema_id), ch, rec)

    def _streamed(
        self,
        wanted: set[str],
        decode: Callable[[Schema | None, Channel, Message], list[LogMessage]],
        report: ReadReport,
    ) -> Iterator[LogMessage]:
        schemas: dict[int, Schema] = {}
        channels: dict[int, Channel] = {}
        reached_footer = False
        self._f.seek(0)
        try:
            for rec in StreamReader(self._f, skip_magic=False, validate_crcs=True).records:
                if isinstance(rec, Message):
                    ch = channels.get(rec.channel_id)
                    if ch is not None and ch.topic in wanted:
                        report.read += 1
                        yield from decode(schemas.get(ch.schema_id), ch, rec)
                elif isinstance(rec, Schema):
                    schemas[rec.id] = rec
                elif isinstance(rec, Channel):
                    channels[rec.id] = rec
                elif isinstance(rec, Footer):
                    reached_footer = True
        except _READ_ERRORS as exc:
            report.error = _describe(exc)
        if not reached_footer and not report.error:
            report.error = "the file ends before its footer"

    # --- attachments ---------------------------------------------------------------------------------
    def attachment(self, name: str) -> bytes | None:
        """The data of the attachment `name`, or None when the log has none by that name."""
        if not any(a.name == name for a in self.index.attachments):
            return None
        self._f.seek(0)
        if self.index.indexed:
            reader = make_reader(self._f)
            for a in reader.iter_attachments():
                if a.name == name:
                    return bytes(a.data)
            return None
        st = _scan(self._f, None)
        a = st.attachments.get(name)
        return bytes(a.data) if a is not None else None
