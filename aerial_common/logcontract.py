"""The flight-log contract shared by the MCAP writer (flightsim) and the readers (recon, review, tests).

Everything a reader needs to find and interpret a message lives here as constants and small dataclasses:
topic names, schema names and encodings, frame ids, metadata and attachment names, the time base and the
ROS 2 / JSON schema texts. No mcap import here (only flightsim/log/writer.py and the readers import mcap).
docs/log-format.md is the prose version of this module; keep the two in step.

Conventions (see aerial_common.frames):
- Site frame "site": origin at UWB anchor A1, z up, metres. Body "<agent>/base_link": FLU.
  Camera "<agent>/camera": OpenCV (x right, y down, z forward), pixel centres at integer coordinates.
- Foxglove FrameTransform / ROS TF: parent_frame_id = a, child_frame_id = b carries `a_from_b`
  (translation = origin of b in a, rotation = orientation of b in a).
- Quaternions in messages are x, y, z, w fields.
- Time: log_time = publish_time = sim time in integer nanoseconds since the Unix epoch, counted from a fixed,
  documented mission start (`SiteInfo.start_time_utc`). header.stamp / timestamp = measurement time.
"""

from __future__ import annotations

import json
import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

LOG_CONTRACT_VERSION = "2"
# Versions a reader accepts. 2 adds the structure truth attachment (part ids and texture classes); a
# version-1 log is read the same, without it.
LOG_CONTRACT_VERSIONS_READ = ("1", "2")

# --- frames ---------------------------------------------------------------------------------------------
SITE_FRAME = "site"
AGENT_NAME_RE = re.compile(r"^[a-z][a-z0-9_]{0,31}$")


def body_frame(agent: str) -> str:
    return f"{agent}/base_link"


def camera_frame(agent: str) -> str:
    return f"{agent}/camera"


# --- encodings -------------------------------------------------------------------------------------------
ENC_PROTOBUF = "protobuf"  # message encoding and schema encoding
ENC_CDR = "cdr"  # ROS 2 message encoding
ENC_ROS2MSG = "ros2msg"  # ROS 2 schema encoding
ENC_JSON = "json"  # message encoding
ENC_JSONSCHEMA = "jsonschema"  # schema encoding

# --- schema names ----------------------------------------------------------------------------------------
SCHEMA_COMPRESSED_IMAGE = "foxglove.CompressedImage"
SCHEMA_CAMERA_CALIBRATION = "foxglove.CameraCalibration"
SCHEMA_FRAME_TRANSFORM = "foxglove.FrameTransform"
SCHEMA_FRAME_TRANSFORMS = "foxglove.FrameTransforms"
SCHEMA_POSE_IN_FRAME = "foxglove.PoseInFrame"
SCHEMA_POSES_IN_FRAME = "foxglove.PosesInFrame"
SCHEMA_SCENE_UPDATE = "foxglove.SceneUpdate"
SCHEMA_POSE_WITH_COV = "geometry_msgs/msg/PoseWithCovarianceStamped"
SCHEMA_IMU = "sensor_msgs/msg/Imu"
SCHEMA_NAV_SAT_FIX = "sensor_msgs/msg/NavSatFix"
# NavSatStatus.status of a simulated receiver's solution: no fix, standalone, RTK float, RTK fixed (GBAS).
NAV_SAT_STATUS = {"none": -1, "single": 0, "float": 0, "rtk": 2}
SCHEMA_UWB_RANGE = "aerial_inspector.UwbRange"
SCHEMA_UWB_RANGE_TRUTH = "aerial_inspector.UwbRangeTruth"
SCHEMA_NAV_STATE = "aerial_inspector.NavState"


@dataclass(frozen=True)
class ChannelSpec:
    """What a topic carries: schema name, schema encoding and message encoding."""

    schema_name: str
    schema_encoding: str
    message_encoding: str


def _proto(name: str) -> ChannelSpec:
    return ChannelSpec(name, ENC_PROTOBUF, ENC_PROTOBUF)


def _ros2(name: str) -> ChannelSpec:
    return ChannelSpec(name, ENC_ROS2MSG, ENC_CDR)


def _json(name: str) -> ChannelSpec:
    return ChannelSpec(name, ENC_JSONSCHEMA, ENC_JSON)


# --- topics ----------------------------------------------------------------------------------------------
TOPIC_TF_STATIC = "/tf_static"
TOPIC_SITE_ANCHORS = "/site/anchors"
TOPIC_SITE_STRUCTURE = "/site/structure"
TOPIC_TRUTH_DEFECTS = "/truth/defects"
TRUTH_PREFIX = "/truth/"

# Per-agent topic suffixes (the topic is f"/{agent}{suffix}"; truth topics f"/truth/{agent}{suffix}").
SUFFIX_IMAGE = "/camera/image"
SUFFIX_CALIBRATION = "/camera/calibration"
SUFFIX_POSE = "/pose"
SUFFIX_TF = "/tf"
SUFFIX_NAV_STATE = "/nav_state"
SUFFIX_IMU = "/imu"
SUFFIX_UWB = "/uwb"
SUFFIX_GNSS = "/gnss"
SUFFIX_PLANNED_PATH = "/planned_path"
SUFFIX_TRUTH_POSE = "/pose"
SUFFIX_TRUTH_UWB = "/uwb"

AGENT_CHANNELS: dict[str, ChannelSpec] = {
    SUFFIX_IMAGE: _proto(SCHEMA_COMPRESSED_IMAGE),
    SUFFIX_CALIBRATION: _proto(SCHEMA_CAMERA_CALIBRATION),
    SUFFIX_POSE: _ros2(SCHEMA_POSE_WITH_COV),
    SUFFIX_TF: _proto(SCHEMA_FRAME_TRANSFORM),
    SUFFIX_NAV_STATE: _json(SCHEMA_NAV_STATE),
    SUFFIX_IMU: _ros2(SCHEMA_IMU),
    SUFFIX_UWB: _json(SCHEMA_UWB_RANGE),
    SUFFIX_GNSS: _ros2(SCHEMA_NAV_SAT_FIX),
    SUFFIX_PLANNED_PATH: _proto(SCHEMA_POSES_IN_FRAME),
}
TRUTH_AGENT_CHANNELS: dict[str, ChannelSpec] = {
    SUFFIX_TRUTH_POSE: _proto(SCHEMA_POSE_IN_FRAME),
    SUFFIX_TRUTH_UWB: _json(SCHEMA_UWB_RANGE_TRUTH),
}
SITE_CHANNELS: dict[str, ChannelSpec] = {
    TOPIC_TF_STATIC: _proto(SCHEMA_FRAME_TRANSFORMS),
    TOPIC_SITE_ANCHORS: _proto(SCHEMA_SCENE_UPDATE),
    TOPIC_SITE_STRUCTURE: _proto(SCHEMA_SCENE_UPDATE),
    TOPIC_TRUTH_DEFECTS: _proto(SCHEMA_SCENE_UPDATE),
}


@dataclass(frozen=True)
class AgentTopics:
    """The full topic names of one agent."""

    agent: str
    image: str
    calibration: str
    pose: str
    tf: str
    nav_state: str
    imu: str
    uwb: str
    gnss: str
    planned_path: str
    truth_pose: str
    truth_uwb: str


def check_agent_name(agent: str) -> str:
    if not AGENT_NAME_RE.match(agent):
        raise ValueError(f"agent name {agent!r} must match {AGENT_NAME_RE.pattern} (e.g. 'agent1')")
    if agent in ("site", "truth", "tf_static"):
        raise ValueError(f"agent name {agent!r} is reserved")
    return agent


def agent_topics(agent: str) -> AgentTopics:
    check_agent_name(agent)
    p, tp = f"/{agent}", f"{TRUTH_PREFIX}{agent}"
    return AgentTopics(
        agent=agent,
        image=p + SUFFIX_IMAGE,
        calibration=p + SUFFIX_CALIBRATION,
        pose=p + SUFFIX_POSE,
        tf=p + SUFFIX_TF,
        nav_state=p + SUFFIX_NAV_STATE,
        imu=p + SUFFIX_IMU,
        uwb=p + SUFFIX_UWB,
        gnss=p + SUFFIX_GNSS,
        planned_path=p + SUFFIX_PLANNED_PATH,
        truth_pose=tp + SUFFIX_TRUTH_POSE,
        truth_uwb=tp + SUFFIX_TRUTH_UWB,
    )


def parse_topic(topic: str) -> tuple[str | None, str, bool]:
    """Split a contract topic into (agent or None, suffix or site topic, is_truth).

    "/agent1/camera/image" -> ("agent1", "/camera/image", False); "/truth/agent2/pose" -> ("agent2", "/pose",
    True); "/site/anchors" -> (None, "/site/anchors", False). Unknown shapes come back as (None, topic, ...).
    """
    if topic in SITE_CHANNELS:
        return None, topic, topic.startswith(TRUTH_PREFIX)
    is_truth = topic.startswith(TRUTH_PREFIX)
    rest = topic[len(TRUTH_PREFIX) - 1 :] if is_truth else topic
    parts = rest.split("/", 2)
    if len(parts) == 3 and parts[0] == "" and AGENT_NAME_RE.match(parts[1]):
        return parts[1], "/" + parts[2], is_truth
    return None, topic, is_truth


def expected_channel(topic: str) -> ChannelSpec | None:
    """The schema/encoding the contract prescribes for `topic`, or None for a topic outside the contract."""
    if topic in SITE_CHANNELS:
        return SITE_CHANNELS[topic]
    agent, suffix, is_truth = parse_topic(topic)
    if agent is None:
        return None
    return (TRUTH_AGENT_CHANNELS if is_truth else AGENT_CHANNELS).get(suffix)


def per_agent_path(path: str | Path, agent: str) -> Path:
    """File name of one agent's log in one-file-per-agent mode: mission.mcap -> mission_agent1.mcap."""
    path = Path(path)
    return path.with_name(f"{path.stem}_{check_agent_name(agent)}{path.suffix or '.mcap'}")


# --- metadata and attachments ----------------------------------------------------------------------------
METADATA_SITE = "site"  # keys: see SiteInfo.to_metadata
METADATA_RECORDING = "recording"  # contract_version, agents, rates, writer
METADATA_GROUND_TRUTH = "ground_truth"  # present only in simulated logs: {"ground_truth": "true", ...}
ATTACHMENT_STRUCTURE_PLY = "structure.ply"
MEDIA_TYPE_PLY = "application/x-ply"
ATTACHMENT_DEFECTS_TRUTH = "ground_truth_defects.json"
ATTACHMENT_STRUCTURE_TRUTH = "structure_truth.json"  # simulated logs from contract 2: StructureTruth
MEDIA_TYPE_JSON = "application/json"

CAMERA_FORMAT_JPEG = "jpeg"
DISTORTION_MODELS = ("plumb_bob", "rational_polynomial")
# Foxglove / ROS CameraInfo put pixel centres at integer coordinates (as OpenCV); COLMAP adds 0.5.
PIXEL_CENTRE_OFFSET_COLMAP_MINUS_LOG = 0.5

# Rows/cols of the 6x6 pose covariance: x, y, z (m, site axes), then rotation about site x, y, z (rad).
POSE_COVARIANCE_ORDER = ("x", "y", "z", "rot_x", "rot_y", "rot_z")
# NavState.covariance_diagonal order (the estimator's 15-state error vector).
NAV_STATE_ORDER = (
    "dp_x", "dp_y", "dp_z", "dv_x", "dv_y", "dv_z", "dth_x", "dth_y", "dth_z",
    "dbg_x", "dbg_y", "dbg_z", "dba_x", "dba_y", "dba_z",
)  # fmt: skip

# --- time ------------------------------------------------------------------------------------------------
DEFAULT_START_TIME_UTC = "2026-06-01T10:00:00Z"


def parse_utc_ns(text: str) -> int:
    """ISO 8601 UTC time ("2026-06-01T10:00:00Z") to integer nanoseconds since the Unix epoch."""
    try:
        dt = datetime.fromisoformat(text.replace("Z", "+00:00"))
    except ValueError:
        raise ValueError(f"start time {text!r} is not ISO 8601 (e.g. {DEFAULT_START_TIME_UTC})") from None
    if dt.tzinfo is None:
        raise ValueError(f"start time {text!r} needs a time zone (append 'Z' for UTC)")
    dt = dt.astimezone(UTC)
    whole = int((dt.replace(microsecond=0) - datetime(1970, 1, 1, tzinfo=UTC)).total_seconds())
    return whole * 1_000_000_000 + dt.microsecond * 1000


def sim_to_ns(t_s: float, start_ns: int) -> int:
    """Sim time (s since mission start) to log time (ns since the Unix epoch); rounded, not truncated."""
    if t_s < 0.0:
        raise ValueError(f"sim time {t_s} s is before the mission start")
    return start_ns + round(t_s * 1e9)


def ns_to_sim(t_ns: int, start_ns: int) -> float:
    return (t_ns - start_ns) * 1e-9


def split_ns(t_ns: int) -> tuple[int, int]:
    """(sec, nsec) as carried by foxglove Timestamp, builtin_interfaces/Time and the JSON {sec, nsec}."""
    return divmod(int(t_ns), 1_000_000_000)


def join_ns(sec: int, nsec: int) -> int:
    return int(sec) * 1_000_000_000 + int(nsec)


# --- site description ------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Georeference:
    """WGS84 position of the site origin (anchor A1) and the heading of the site +x axis.

    height_m is ellipsoidal (WGS84) height. heading_deg is the azimuth of +x, degrees clockwise from true
    north (90: +x points east, then +y points north and the site frame is ENU).
    """

    latitude_deg: float
    longitude_deg: float
    height_m: float
    heading_deg: float

    def __post_init__(self) -> None:
        if not -90.0 <= self.latitude_deg <= 90.0:
            raise ValueError(f"latitude {self.latitude_deg} outside [-90, 90]")
        if not -180.0 <= self.longitude_deg <= 180.0:
            raise ValueError(f"longitude {self.longitude_deg} outside [-180, 180]")


@dataclass(frozen=True)
class SiteInfo:
    """What the log says about the site and the mission (MCAP metadata record "site").

    anchors_m: UWB anchor id (as in UwbRange.anchor_id) -> position in the site frame, metres.
    """

    anchors_m: Mapping[int, tuple[float, float, float]]
    mission: str = "mission"
    seed: int | None = None
    georeference: Georeference | None = None
    start_time_utc: str = DEFAULT_START_TIME_UTC
    simulator: str = ""  # "flightsim <version>" for simulated logs, the autopilot's name for real ones
    extra: Mapping[str, str] = field(default_factory=dict)  # free-form strings, stored as-is
    anchor_names: Mapping[int, str] = field(default_factory=dict)  # display labels, e.g. {0: "A1"}

    def __post_init__(self) -> None:
        for aid, xyz in self.anchors_m.items():
            if not isinstance(aid, int) or len(tuple(xyz)) != 3:
                raise ValueError(f"anchor {aid!r}: ids are ints and positions (x, y, z) in metres")
        parse_utc_ns(self.start_time_utc)
        unknown = set(self.anchor_names) - set(self.anchors_m)
        if unknown:
            raise ValueError(f"anchor_names has ids {sorted(unknown)} that are not in anchors_m")
        reserved = set(_SITE_KEYS) & set(self.extra)
        if reserved:
            raise ValueError(f"SiteInfo.extra may not use reserved keys {sorted(reserved)}")

    @property
    def start_ns(self) -> int:
        return parse_utc_ns(self.start_time_utc)

    def anchor_label(self, anchor_id: int) -> str:
        return self.anchor_names.get(anchor_id, f"anchor {anchor_id}")

    def to_metadata(self) -> dict[str, str]:
        """MCAP metadata is string -> string; structured values are compact JSON."""
        anchors = {str(k): [float(c) for c in self.anchors_m[k]] for k in sorted(self.anchors_m)}
        md = {
            "anchors_m": json.dumps(anchors, separators=(",", ":")),
            "frame": SITE_FRAME,
            "mission": self.mission,
            "seed": "" if self.seed is None else str(int(self.seed)),
            "start_time_utc": self.start_time_utc,
            "simulator": self.simulator,
        }
        if self.georeference is not None:
            g = self.georeference
            md["georeference"] = json.dumps(
                {
                    "latitude_deg": float(g.latitude_deg),
                    "longitude_deg": float(g.longitude_deg),
                    "height_m": float(g.height_m),
                    "heading_deg": float(g.heading_deg),
                },
                separators=(",", ":"),
            )
        if self.anchor_names:
            names = {str(k): str(self.anchor_names[k]) for k in sorted(self.anchor_names)}
            md["anchor_names"] = json.dumps(names, separators=(",", ":"))
        md.update({k: str(v) for k, v in sorted(self.extra.items())})
        return md

    @staticmethod
    def from_metadata(md: Mapping[str, str]) -> SiteInfo:
        try:
            anchors = {int(k): _xyz(v) for k, v in json.loads(md["anchors_m"]).items()}
            geo = json.loads(md["georeference"]) if md.get("georeference") else None
            return SiteInfo(
                anchors_m=anchors,
                mission=md.get("mission", ""),
                seed=int(md["seed"]) if md.get("seed") else None,
                georeference=Georeference(**geo) if geo else None,
                start_time_utc=md.get("start_time_utc", DEFAULT_START_TIME_UTC),
                simulator=md.get("simulator", ""),
                extra={k: v for k, v in md.items() if k not in _SITE_KEYS},
                anchor_names={int(k): v for k, v in json.loads(md.get("anchor_names") or "{}").items()},
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"metadata record '{METADATA_SITE}' is malformed: {exc}") from None


def _xyz(v: Any) -> tuple[float, float, float]:
    """Three coordinates from a JSON array (ValueError for another length)."""
    x, y, z = (float(c) for c in v)
    return x, y, z


_SITE_KEYS = (
    "anchors_m", "anchor_names", "frame", "mission", "seed", "start_time_utc", "simulator", "georeference",
)  # fmt: skip


# --- ground truth of the structure ------------------------------------------------------------------------
TEXTURE_CLASSES = ("textured", "mixed", "white")


@dataclass(frozen=True)
class TextureBand:
    """Surface up to `z_top_m` (site z, m; None: no top) and above the band below has texture `texture`
    (one of TEXTURE_CLASSES). The structure's foundation part is "textured" whatever its height."""

    texture: str
    z_top_m: float | None


@dataclass(frozen=True)
class StructureTruth:
    """What the simulator knows of its structure: the part id of each face of the structure.ply
    attachment (in face order), the part names, and the texture classes of the surface by height, bottom
    up (the last band has no top)."""

    face_part: tuple[int, ...]
    part_names: Mapping[int, str]
    texture_bands: tuple[TextureBand, ...]

    def to_json(self) -> bytes:
        doc = {
            "face_part": list(self.face_part),
            "part_names": {str(k): v for k, v in sorted(self.part_names.items())},
            "texture_bands": [{"texture": b.texture, "z_top_m": b.z_top_m} for b in self.texture_bands],
        }
        return json.dumps(doc, separators=(",", ":")).encode()

    @staticmethod
    def from_json(data: bytes) -> StructureTruth:
        """ValueError (one line) for a malformed document."""
        try:
            doc = json.loads(data)
            truth = StructureTruth(
                face_part=tuple(int(p) for p in doc["face_part"]),
                part_names={int(k): str(v) for k, v in doc["part_names"].items()},
                texture_bands=tuple(
                    TextureBand(str(b["texture"]), None if b["z_top_m"] is None else float(b["z_top_m"]))
                    for b in doc["texture_bands"]
                ),
            )
        except (KeyError, TypeError, ValueError, AttributeError) as exc:
            raise ValueError(f"{ATTACHMENT_STRUCTURE_TRUTH} is malformed: {exc!r}") from None
        bands = truth.texture_bands
        if not bands or any(b.texture not in TEXTURE_CLASSES for b in bands):
            raise ValueError(f"{ATTACHMENT_STRUCTURE_TRUTH}: texture bands must be among {TEXTURE_CLASSES}")
        if bands[-1].z_top_m is not None or any(b.z_top_m is None for b in bands[:-1]):
            raise ValueError(f"{ATTACHMENT_STRUCTURE_TRUTH}: only the last texture band is open above")
        return truth


def texture_class_at(bands: tuple[TextureBand, ...], z_top_m: float | None) -> str:
    """Texture class of a height band whose top is `z_top_m` (None: open above): the class of the lowest
    texture band that reaches the band's top."""
    for b in bands:
        if b.z_top_m is None or (z_top_m is not None and z_top_m <= b.z_top_m + 1e-9):
            return b.texture
    return bands[-1].texture


# --- ground-truth defects --------------------------------------------------------------------------------
_DEFECT_KEYS = ("id", "category", "severity", "position_m", "normal", "extent_m")


@dataclass(frozen=True)
class DefectTruth:
    """One seeded defect (ground truth): site-frame position on the surface and outward unit normal,
    `extent_m` the largest dimension of the visible mark (m). `extra` keeps any further keys the simulator
    records (e.g. part, part_id, look_seed) as JSON values."""

    id: str
    category: str
    severity: int  # 1 (cosmetic) .. 5 (critical), as in inspection tools
    position_m: tuple[float, float, float]
    normal: tuple[float, float, float]
    extent_m: float
    extra: Mapping[str, Any] = field(default_factory=dict)

    @staticmethod
    def from_dict(d: Mapping[str, Any]) -> DefectTruth:
        missing = set(_DEFECT_KEYS) - set(d)
        if missing:
            raise ValueError(f"defect {d.get('id')!r}: missing keys {sorted(missing)}")
        out = DefectTruth(
            id=str(d["id"]),
            category=str(d["category"]),
            severity=int(d["severity"]),
            position_m=tuple(float(c) for c in d["position_m"]),  # type: ignore[arg-type]
            normal=tuple(float(c) for c in d["normal"]),  # type: ignore[arg-type]
            extent_m=float(d["extent_m"]),
            extra={k: d[k] for k in sorted(d) if k not in _DEFECT_KEYS},
        )
        if len(out.position_m) != 3 or len(out.normal) != 3:
            raise ValueError(f"defect {out.id!r}: position_m and normal need 3 values")
        if not 1 <= out.severity <= 5:
            raise ValueError(f"defect {out.id!r}: severity {out.severity} outside 1..5")
        if not out.extent_m > 0.0:
            raise ValueError(f"defect {out.id!r}: extent_m must be > 0")
        return out

    def to_dict(self) -> dict[str, Any]:
        core = {
            "id": self.id,
            "category": self.category,
            "severity": self.severity,
            "position_m": list(self.position_m),
            "normal": list(self.normal),
            "extent_m": self.extent_m,
        }
        return {**core, **{k: v for k, v in self.extra.items() if k not in core}}


def defects_to_json(defects: list[DefectTruth]) -> bytes:
    return json.dumps([d.to_dict() for d in defects], sort_keys=True, separators=(",", ":")).encode()


def defects_from_json(data: bytes | str) -> list[DefectTruth]:
    return [DefectTruth.from_dict(d) for d in json.loads(data)]


# --- schema texts ----------------------------------------------------------------------------------------
_SEP = "=" * 80
_ROS2_DEPS = {
    "std_msgs/Header": "builtin_interfaces/Time stamp\nstring frame_id",
    "builtin_interfaces/Time": "int32 sec\nuint32 nanosec",
    "geometry_msgs/PoseWithCovariance": "geometry_msgs/Pose pose\nfloat64[36] covariance",
    "geometry_msgs/Pose": "geometry_msgs/Point position\ngeometry_msgs/Quaternion orientation",
    "geometry_msgs/Point": "float64 x\nfloat64 y\nfloat64 z",
    "geometry_msgs/Quaternion": "float64 x 0\nfloat64 y 0\nfloat64 z 0\nfloat64 w 1",
    "geometry_msgs/Vector3": "float64 x\nfloat64 y\nfloat64 z",
    "sensor_msgs/NavSatStatus": "int8 STATUS_NO_FIX=-1\nint8 STATUS_FIX=0\nint8 STATUS_SBAS_FIX=1\n"
    "int8 STATUS_GBAS_FIX=2\nint8 status\nuint16 SERVICE_GPS=1\nuint16 service",
}


def _ros2_msgdef(body: str, deps: tuple[str, ...]) -> str:
    # ROS 2 message definitions in MCAP carry every dependency inline, each after a separator line.
    return "\n".join([body] + [f"{_SEP}\nMSG: {d}\n{_ROS2_DEPS[d]}" for d in deps]) + "\n"


ROS2_MSGDEFS: dict[str, str] = {
    SCHEMA_POSE_WITH_COV: _ros2_msgdef(
        "std_msgs/Header header\ngeometry_msgs/PoseWithCovariance pose",
        (
            "std_msgs/Header",
            "builtin_interfaces/Time",
            "geometry_msgs/PoseWithCovariance",
            "geometry_msgs/Pose",
            "geometry_msgs/Point",
            "geometry_msgs/Quaternion",
        ),
    ),
    SCHEMA_IMU: _ros2_msgdef(
        "std_msgs/Header header\n"
        "geometry_msgs/Quaternion orientation\n"
        "float64[9] orientation_covariance\n"
        "geometry_msgs/Vector3 angular_velocity\n"
        "float64[9] angular_velocity_covariance\n"
        "geometry_msgs/Vector3 linear_acceleration\n"
        "float64[9] linear_acceleration_covariance",
        ("std_msgs/Header", "builtin_interfaces/Time", "geometry_msgs/Quaternion", "geometry_msgs/Vector3"),
    ),
    # position_covariance: ENU at the fix, m², row-major; position_covariance_type 2 = diagonal known.
    SCHEMA_NAV_SAT_FIX: _ros2_msgdef(
        "uint8 COVARIANCE_TYPE_UNKNOWN=0\nuint8 COVARIANCE_TYPE_APPROXIMATED=1\n"
        "uint8 COVARIANCE_TYPE_DIAGONAL_KNOWN=2\nuint8 COVARIANCE_TYPE_KNOWN=3\n"
        "std_msgs/Header header\nsensor_msgs/NavSatStatus status\n"
        "float64 latitude\nfloat64 longitude\nfloat64 altitude\n"
        "float64[9] position_covariance\nuint8 position_covariance_type",
        ("std_msgs/Header", "builtin_interfaces/Time", "sensor_msgs/NavSatStatus"),
    ),
}

_TIME_SCHEMA = {
    "type": "object",
    "properties": {"sec": {"type": "integer", "minimum": 0}, "nsec": {"type": "integer", "minimum": 0}},
    "required": ["sec", "nsec"],
}


def _vec(n: int, desc: str) -> dict[str, Any]:
    return {"type": "array", "items": {"type": "number"}, "minItems": n, "maxItems": n, "description": desc}


JSON_SCHEMAS: dict[str, dict[str, Any]] = {
    SCHEMA_UWB_RANGE: {
        "title": SCHEMA_UWB_RANGE,
        "description": "One UWB two-way range from the agent's tag to an anchor. log_time = arrival at the "
        "estimator; timestamp = when the range was measured.",
        "type": "object",
        "properties": {
            "timestamp": {**_TIME_SCHEMA, "description": "measurement time"},
            "tag_frame_id": {"type": "string", "description": "frame of the tag antenna"},
            "anchor_id": {"type": "integer", "description": "key of the anchor in metadata site.anchors_m"},
            "range_m": {"type": "number", "description": "measured range, metres"},
            "sigma_m": {"type": "number", "description": "1-sigma range noise the sensor reports, metres"},
        },
        "required": ["timestamp", "tag_frame_id", "anchor_id", "range_m", "sigma_m"],
    },
    SCHEMA_UWB_RANGE_TRUTH: {
        "title": SCHEMA_UWB_RANGE_TRUTH,
        "description": "Ground truth for one UWB range (simulated logs only).",
        "type": "object",
        "properties": {
            "timestamp": {**_TIME_SCHEMA, "description": "measurement time (matches UwbRange.timestamp)"},
            "anchor_id": {"type": "integer"},
            "nlos": {"type": "boolean", "description": "the structure blocked the line of sight"},
        },
        "required": ["timestamp", "anchor_id", "nlos"],
    },
    SCHEMA_NAV_STATE: {
        "title": SCHEMA_NAV_STATE,
        "description": "Estimator state beyond the pose: velocity, IMU biases, error-state variances.",
        "type": "object",
        "properties": {
            "timestamp": {**_TIME_SCHEMA, "description": "time of the estimate"},
            "frame_id": {"type": "string", "description": "frame of the velocity (site)"},
            "velocity_mps": _vec(3, "velocity in the site frame, m/s"),
            "gyro_bias_radps": _vec(3, "gyro bias, body frame, rad/s"),
            "accel_bias_mps2": _vec(3, "accelerometer bias, body frame, m/s^2"),
            "covariance_diagonal": _vec(15, "error-state variances in NAV_STATE_ORDER (SI units squared)"),
        },
        "required": ["timestamp", "frame_id", "velocity_mps", "gyro_bias_radps", "accel_bias_mps2"],
    },
}


def json_schema_bytes(name: str) -> bytes:
    """Deterministic bytes of a JSON schema (sorted keys, no whitespace)."""
    return json.dumps(JSON_SCHEMAS[name], sort_keys=True, separators=(",", ":")).encode()
