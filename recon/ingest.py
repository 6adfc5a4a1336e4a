"""Ingest stage: flight logs -> frames with UWB pose priors, images on disk, site data (truth kept apart).

For each log, from its index alone (`plan_sources`): the image topics (Foxglove CompressedImage / RawImage,
ROS 2 sensor_msgs CompressedImage / Image), and for each the calibration topic (CameraCalibration /
CameraInfo) and the pose topic (PoseWithCovarianceStamped > Odometry > PoseStamped > PoseInFrame > the
agent's FrameTransform), paired by shared topic namespace ("/agent1/..."), or all together when the log
holds one camera. Topics can be named instead (`IngestConfig.image_topics` / `pose_topics` /
`calibration_topics`). The agent is the namespace, else the log's `recording.agents` entry, else the file
name; several logs (one per agent, or one per flight) merge into one set of frames.

Then one pass over the wanted topics (`recon.mcap_reader`): each image's bytes are checked (decoded at 1/8
scale) and written unchanged to `images/<agent>/<n>.jpg` (PNG for raw images); each frame is tagged with
  world_from_cam = site_from_body(t + time_offset_s) · body_from_cam,
the body pose interpolated at the image stamp (position linearly, rotation by scipy Slerp, the 6x6 pose
covariance as a convex combination of its neighbours) and the body->camera extrinsic composed along
/tf_static (else the configured default), and with the camera-centre covariance
  Σ_c = A Σ6 Aᵀ,  A = [I | −[R t_bc]×]  (rotation errors about the site axes, per the log contract).
Ground truth (simulated logs) is read only into `ingest/truth.json`, for the report's scoring: it never
reaches SfM.

Frames: site frame (z up, m); camera OpenCV; K in the OpenCV pixel-centre convention as logged; time
`t_s` in seconds since the mission start (site.start_time_utc), else since the earliest message.
"""

from __future__ import annotations

import io
import json
import math
import os
import re
import shutil
from collections import defaultdict
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray
from PIL import Image, UnidentifiedImageError
from scipy.spatial.transform import Rotation, Slerp

from aerial_common import logcontract as lc
from aerial_common.config import spec
from aerial_common.errors import InputFileError
from aerial_common.frames import RigidTransform, body_from_cam, skew
from recon import mcap_reader as mr
from recon.frames import FrameRecord, atomic_write_bytes, replace_dir, write_frames_json
from recon.layout import InputLog, RunLayout
from recon.trajectories import AgentTrajectory, trajectories_doc

F64 = NDArray[np.float64]
Advance = Callable[[int], None]


@dataclass(frozen=True)
class IngestConfig:
    image_topics: tuple[str, ...] = spec((), doc="image topics to use; empty: every image topic found")
    pose_topics: tuple[str, ...] = spec((), doc="pose topics to use; empty: found by schema and namespace")
    calibration_topics: tuple[str, ...] = spec((), doc="calibration topics; empty: found like poses")
    time_offset_s: float = spec(
        0.0, lo=-60.0, hi=60.0, doc="added to each image stamp before its pose is looked up (camera lag)"
    )
    max_pose_gap_s: float = spec(
        0.5, lo=0.001, hi=60.0, doc="longest pose gap interpolated over; frames in a longer gap are left out"
    )
    max_pose_hold_s: float = spec(
        0.05, lo=0.0, hi=10.0, doc="a frame this close before the first / after the last pose takes that pose"
    )
    default_camera_tilt_down_deg: float = spec(
        0.0, lo=-90.0, hi=90.0, doc="body->camera extrinsic when /tf_static has none: forward camera tilt"
    )
    default_camera_translation_m: tuple[float, ...] = spec(
        (0.0, 0.0, 0.0), lo=-10.0, hi=10.0, doc="... and its mounting offset in the body frame"
    )
    verify_images: bool = spec(True, doc="decode each image (at 1/8 scale) to skip undecodable ones")
    read_ground_truth: bool = spec(True, doc="read /truth/* of simulated logs into ingest/truth.json")

    def validate(self) -> None:
        if len(self.default_camera_translation_m) != 3:
            raise ValueError("default_camera_translation_m needs 3 values (x, y, z in the body frame, m)")


# --------------------------------------------------------------------------- planning (index only)


@dataclass(frozen=True)
class AgentSource:
    """What ingest reads for one camera (one agent) of one log."""

    agent: str
    log: Path
    namespace: str | None  # the shared topic prefix ("agent1" of "/agent1/..."), if any
    image_topic: str
    n_images: int
    calibration_topic: str | None
    pose_topic: str | None
    pose_schema: str | None
    truth_topic: str | None  # simulated logs only
    path_topic: str | None = None  # the planned path (PosesInFrame / nav_msgs/Path), for review

    def to_dict(self) -> dict[str, Any]:
        return {k: str(v) if isinstance(v, Path) else v for k, v in self.__dict__.items()}


def _namespace(topic: str) -> str | None:
    parts = topic.split("/")
    if len(parts) >= 3 and parts[0] == "" and lc.AGENT_NAME_RE.match(parts[1]):
        if parts[1] not in ("site", "truth", "tf_static"):
            return parts[1]
    return None


def _common_prefix(a: str, b: str) -> int:
    return len(os.path.commonprefix([a, b]))


def _is_truth(topic: str) -> bool:
    return topic.startswith(lc.TRUTH_PREFIX)


def _recording_agents(index: mr.LogIndex) -> list[str]:
    try:
        agents = json.loads(index.metadata.get(lc.METADATA_RECORDING, {}).get("agents", "[]"))
    except ValueError:
        return []
    return [a for a in agents if isinstance(a, str) and lc.AGENT_NAME_RE.match(a)]


def _agent_from_file(path: Path) -> str:
    name = re.sub(r"[^a-z0-9_]+", "_", path.stem.lower()).strip("_") or "agent"
    if not name[0].isalpha():
        name = "a_" + name
    return name[:32]


def _topic_list(index: mr.LogIndex) -> str:
    return ", ".join(f"{c.topic} ({c.schema_name or 'no schema'})" for c in index.channels.values()) or "none"


def _pick(
    image_topic: str,
    candidates: list[mr.ChannelInfo],
    single_camera: bool,
    rank: Callable[[mr.ChannelInfo], int],
) -> mr.ChannelInfo | None:
    """The candidate for `image_topic`: same namespace, or any when the log has one camera; best rank,
    then the longest shared topic prefix, then the most messages."""
    ns = _namespace(image_topic)
    same = [c for c in candidates if ns is not None and _namespace(c.topic) == ns]
    pool = same or (candidates if single_camera else [])
    if not pool:
        return None

    def key(c: mr.ChannelInfo) -> tuple:
        # A stream (tens of messages or more) before one-off messages such as RViz's /initialpose.
        return (c.count < few, rank(c), -_common_prefix(image_topic, c.topic), -c.count, c.topic)

    few = min(10, max(2, max(c.count for c in pool) // 10))
    return min(pool, key=key)


def plan_sources(index: mr.LogIndex, cfg: IngestConfig) -> list[AgentSource]:
    """The cameras of one log and, for each, its calibration, pose and truth topics (index only)."""
    path = index.path
    kinds = (mr.KIND_IMAGE, mr.KIND_RAW_IMAGE)
    if cfg.image_topics:
        images = [index.channels[t] for t in cfg.image_topics if t in index.channels]
        bad = [c.topic for c in images if c.kind not in kinds]
        if bad:
            raise InputFileError(
                f"{path}: topic {bad[0]} carries {index.channels[bad[0]].schema_name}, not images"
            )
    else:
        images = [c for c in index.channels.values() if c.kind in kinds and not _is_truth(c.topic)]
    images = [c for c in images if c.count > 0]
    if not images:
        wanted = f" named {', '.join(cfg.image_topics)}" if cfg.image_topics else ""
        raise InputFileError(f"{path}: no image topic{wanted} with messages; topics: {_topic_list(index)}")
    single = len(images) == 1

    if cfg.pose_topics:
        poses = [index.channels[t] for t in cfg.pose_topics if t in index.channels]
        bad = [c for c in poses if c.kind not in (mr.KIND_POSE, mr.KIND_TRANSFORM)]
        if bad:
            raise InputFileError(f"{path}: topic {bad[0].topic} carries {bad[0].schema_name}, not poses")
    else:
        poses = [c for c in index.of_kind(mr.KIND_POSE) if not _is_truth(c.topic)]
        # The contract's per-agent FrameTransform (site -> body) is a pose source of last resort.
        poses += [
            c
            for c in index.of_kind(mr.KIND_TRANSFORM)
            if _namespace(c.topic) and c.topic == f"/{_namespace(c.topic)}{lc.SUFFIX_TF}"
        ]
    poses = [c for c in poses if c.count > 0]
    if cfg.calibration_topics:
        calibs = [index.channels[t] for t in cfg.calibration_topics if t in index.channels]
    else:
        calibs = index.of_kind(mr.KIND_CALIBRATION)
    calibs = [c for c in calibs if c.count > 0 and c.kind == mr.KIND_CALIBRATION]
    paths = [c for c in index.of_kind(mr.KIND_PATH) if c.count > 0 and not _is_truth(c.topic)]
    truth_on = index.metadata.get(lc.METADATA_GROUND_TRUTH, {}).get("ground_truth") == "true"
    recorded = _recording_agents(index)

    out = []
    for img in sorted(images, key=lambda c: c.topic):
        ns = _namespace(img.topic)
        pose = _pick(img.topic, poses, single, lambda c: mr.pose_rank(c.schema_name))
        calib = _pick(img.topic, calibs, single, lambda c: 0)
        planned = _pick(img.topic, paths, single, lambda c: 0)
        if ns and (not single or (pose and _namespace(pose.topic) == ns) or ns in recorded):
            agent = ns
        elif len(recorded) == 1:
            agent = recorded[0]
        else:
            agent = _agent_from_file(path)
        truth = None
        if truth_on:
            t = lc.TRUTH_PREFIX + f"{ns or agent}{lc.SUFFIX_TRUTH_POSE}"
            if t in index.channels and index.channels[t].kind == mr.KIND_POSE:
                truth = t
        out.append(
            AgentSource(
                agent=agent,
                log=path,
                namespace=ns,
                image_topic=img.topic,
                n_images=img.count,
                calibration_topic=calib.topic if calib else None,
                pose_topic=pose.topic if pose else None,
                pose_schema=pose.schema_name if pose else None,
                truth_topic=truth,
                path_topic=planned.topic if planned else None,
            )
        )
    names = [s.agent for s in out]
    if len(set(names)) != len(names):
        # Cameras without distinct namespaces: number them so frame ids stay unique.
        out = [s.__class__(**{**s.__dict__, "agent": f"{s.agent}_cam{i + 1}"}) for i, s in enumerate(out)]
    return out


def planned_images(paths: Sequence[Path], cfg: IngestConfig) -> int:
    """How many image messages ingest will read (index only; for progress bars)."""
    return sum(s.n_images for p in paths for s in plan_sources(mr.read_index(p), cfg))


def static_topics(index: mr.LogIndex) -> list[str]:
    return [c.topic for c in index.of_kind(mr.KIND_TRANSFORM) if c.topic.rstrip("/").endswith("tf_static")]


# --------------------------------------------------------------------------- poses


@dataclass(frozen=True)
class PoseTrack:
    """Time-sorted `frame_from_body` poses (one frame id), with optional 6x6 covariances."""

    t_ns: NDArray[np.int64]
    position_m: F64  # (N, 3)
    rotation: Rotation  # N rotations, frame_from_body
    covariance: F64 | None  # (N, 6, 6) or None
    frame_id: str
    child_frame_id: str

    @staticmethod
    def from_messages(msgs: Sequence[mr.PoseMsg | mr.TransformMsg]) -> PoseTrack:
        msgs = sorted(msgs, key=lambda m: m.stamp_ns)
        t = np.array([m.stamp_ns for m in msgs], dtype=np.int64)
        t, first = np.unique(t, return_index=True)  # a repeated stamp keeps its first pose
        msgs = [msgs[i] for i in first]
        pos = np.array([m.position_m if isinstance(m, mr.PoseMsg) else m.translation_m for m in msgs])
        rot = Rotation.from_quat(np.array([m.q_xyzw for m in msgs]))
        covs = [m.covariance if isinstance(m, mr.PoseMsg) else None for m in msgs]
        cov = np.array(covs) if all(c is not None for c in covs) else None
        m0 = msgs[0]
        parent = m0.frame_id if isinstance(m0, mr.PoseMsg) else m0.parent_frame_id
        child = m0.child_frame_id
        return PoseTrack(t, pos.reshape(-1, 3), rot, cov, parent, child)

    def sample(
        self, t_ns: NDArray[np.int64], max_gap_s: float, max_hold_s: float = 0.0
    ) -> tuple[NDArray[np.bool_], F64, Rotation, F64 | None]:
        """(valid, positions, rotations, covariances) at `t_ns`. Inside a gap of at most `max_gap_s`
        between samples the pose is interpolated; within `max_hold_s` beyond either end it is held."""
        t0 = int(self.t_ns[0])
        ts = (self.t_ns - t0) * 1e-9
        q = (np.asarray(t_ns, dtype=np.int64) - t0) * 1e-9
        n = ts.size
        qc = np.clip(q, ts[0], ts[-1])
        j = np.searchsorted(ts, qc, side="right")
        i0, i1 = np.clip(j - 1, 0, n - 1), np.clip(j, 0, n - 1)
        inside = (q >= ts[0]) & (q <= ts[-1])
        gap_ok = (ts[i1] - ts[i0]) <= max_gap_s + 1e-12
        held = (~inside) & (np.minimum(np.abs(q - ts[0]), np.abs(q - ts[-1])) <= max_hold_s + 1e-12)
        valid = (inside & gap_ok) | held
        pos = np.column_stack([np.interp(qc, ts, self.position_m[:, k]) for k in range(3)])
        rot = Slerp(ts, self.rotation)(qc) if n > 1 else Rotation.concatenate([self.rotation] * q.size)
        cov = None
        if self.covariance is not None:
            span = ts[i1] - ts[i0]
            w = np.divide(qc - ts[i0], span, out=np.zeros_like(qc), where=span > 0)[:, None, None]
            cov = (1.0 - w) * self.covariance[i0] + w * self.covariance[i1]
        return valid, pos, rot, cov


def camera_centre_covariance(cov6: F64, site_from_body_rot: F64, t_body_cam_m: F64) -> F64:
    """3x3 covariance of the camera centre c = p + R t from the 6x6 body pose covariance (position, then
    rotation about the site axes): δc = δp + δθ × (R t) = [I | −[R t]×] [δp; δθ]."""
    a = np.hstack([np.eye(3), -skew(site_from_body_rot @ t_body_cam_m)])
    c = a @ cov6 @ a.T
    return 0.5 * (c + c.T)


class StaticTree:
    """/tf_static as child -> (parent, parent_from_child)."""

    def __init__(self, msgs: Sequence[mr.TransformMsg]) -> None:
        self.parent: dict[str, tuple[str, RigidTransform]] = {}
        for m in msgs:
            self.parent[m.child_frame_id] = (
                m.parent_frame_id,
                RigidTransform.from_quat_xyzw(m.q_xyzw, m.translation_m),
            )

    def chain(self, child: str, stop_at: str | None) -> tuple[str, RigidTransform] | None:
        """(ancestor, ancestor_from_child): up to `stop_at` when it is an ancestor, else to the root.
        None when `child` has no static parent."""
        if child not in self.parent:
            return None
        frame, acc = child, RigidTransform.identity()
        for _ in range(64):  # guards against a cycle in a malformed tree
            if frame == stop_at or frame not in self.parent:
                break
            parent, t = self.parent[frame]
            acc, frame = t @ acc, parent
        return frame, acc


# --------------------------------------------------------------------------- images


@dataclass(frozen=True)
class StoredImage:
    stamp_ns: int
    rel_path: str
    width: int
    height: int
    frame_id: str


def _check_encoded(data: bytes, verify: bool) -> tuple[str, int, int]:
    """(extension, width, height) of JPEG / PNG bytes; raises ValueError when they do not decode."""
    try:
        im = Image.open(io.BytesIO(data))
        fmt, (w, h) = im.format, im.size
        if fmt not in ("JPEG", "PNG"):
            raise ValueError(f"{fmt} images are not supported (JPEG or PNG)")
        if verify:
            if fmt == "JPEG":
                im.draft("L", (max(1, w // 8), max(1, h // 8)))  # DCT scaling: checks the data, fast
            im.load()
    except (OSError, UnidentifiedImageError, SyntaxError) as exc:
        raise ValueError(str(exc) or type(exc).__name__) from None
    return (".jpg" if fmt == "JPEG" else ".png"), int(w), int(h)


_RAW_CHANNELS = {
    "rgb8": 3,
    "bgr8": 3,
    "rgba8": 4,
    "bgra8": 4,
    "mono8": 1,
    "8UC1": 1,
    "8UC3": 3,
    "mono16": 1,
    "16UC1": 1,
}


def _raw_to_png(msg: mr.RawImageMsg) -> tuple[bytes, int, int]:
    ch = _RAW_CHANNELS.get(msg.encoding)
    if ch is None:
        raise ValueError(f"raw image encoding {msg.encoding!r} is not supported")
    dtype = (
        np.dtype(">u2" if msg.is_bigendian else "<u2")
        if msg.encoding in ("mono16", "16UC1")
        else np.dtype(np.uint8)
    )
    row = msg.width * ch * dtype.itemsize
    step = msg.step or row
    if step < row or len(msg.data) < step * msg.height:
        raise ValueError(f"raw image data too short for {msg.width}x{msg.height} {msg.encoding}")
    buf = np.frombuffer(msg.data, np.uint8, count=step * msg.height).reshape(msg.height, step)[:, :row]
    img = (
        np.ascontiguousarray(buf)
        .view(dtype)
        .reshape(msg.height, msg.width, ch)
        .astype(dtype.newbyteorder("="))
    )
    conv = {"rgb8": cv2.COLOR_RGB2BGR, "rgba8": cv2.COLOR_RGBA2BGRA}.get(msg.encoding)
    img = cv2.cvtColor(img, conv) if conv is not None else img
    ok, png = cv2.imencode(".png", img if ch > 1 else img[:, :, 0])
    if not ok:
        raise ValueError("PNG encoding failed")
    return png.tobytes(), msg.width, msg.height


def _store(msg: mr.ImageMsg | mr.RawImageMsg, out_dir: Path, stem: str, verify: bool) -> StoredImage:
    """Write the image under `out_dir/stem.<ext>`: compressed bytes unchanged, raw pixels as PNG."""
    if isinstance(msg, mr.RawImageMsg):
        data, w, h = _raw_to_png(msg)
        ext = ".png"
    else:
        try:
            ext, w, h = _check_encoded(msg.data, verify)
            data = msg.data
        except ValueError:
            # Other formats (WebP, ...) OpenCV can read become PNG; anything else is undecodable.
            img = cv2.imdecode(np.frombuffer(msg.data, np.uint8), cv2.IMREAD_UNCHANGED)
            if img is None:
                raise
            ok, png = cv2.imencode(".png", img)
            if not ok:
                raise
            data, ext, (h, w) = png.tobytes(), ".png", img.shape[:2]
    rel = stem + ext
    path = out_dir / rel
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(data)  # made durable by one sync before the directory is renamed into place
    return StoredImage(msg.stamp_ns, rel, int(w), int(h), msg.frame_id)


# --------------------------------------------------------------------------- calibration


def _calibration(msg: mr.CalibrationMsg, warn: Callable[[str], None], where: str) -> tuple[F64 | None, F64]:
    """(K, dist) for FrameRecord: OpenCV (k1, k2, p1, p2[, k3]); K None where recon cannot model the lens."""
    model = msg.distortion_model.lower()
    K = np.asarray(msg.K, dtype=float)
    if not (np.all(np.isfinite(K)) and K[0, 0] > 0 and K[1, 1] > 0 and K[2, 2] == 1.0):
        warn(f"{where}: calibration K is malformed; SfM self-calibrates")
        return None, np.zeros(4)
    d = np.asarray(msg.D, dtype=float).ravel()
    if model in ("equidistant", "fisheye", "kannala_brandt"):
        warn(f"{where}: distortion model {msg.distortion_model!r} is not supported; SfM self-calibrates")
        return None, np.zeros(4)
    if d.size in (4, 5):
        return K, d
    if d.size == 0:
        return K, np.zeros(4)
    if d.size >= 8 and np.any(np.abs(d[5:8]) > 1e-9):
        warn(f"{where}: rational_polynomial k4..k6 dropped (recon models k1, k2, p1, p2, k3)")
    elif d.size not in (8, 12, 14):
        warn(f"{where}: {d.size} distortion coefficients; using the first five")
    out = np.zeros(5)
    out[: min(5, d.size)] = d[:5]
    return K, out


# --------------------------------------------------------------------------- the stage


@dataclass
class IngestOutput:
    """What the ingest stage wrote and found."""

    frames: list[FrameRecord]
    has_priors: bool  # False: no pose topic anywhere, priors are placeholders and the model is not metric
    report: dict[str, Any]
    warnings: list[str] = field(default_factory=list)
    inputs: list[InputLog] = field(default_factory=list)


def describe_inputs(paths: Sequence[Path]) -> list[InputLog]:
    out = []
    for p in paths:
        idx = mr.read_index(p)
        out.append(InputLog(str(Path(p).resolve()), idx.size_bytes, idx.fingerprint))
    dup = {i.fingerprint for i in out if sum(j.fingerprint == i.fingerprint for j in out) > 1}
    if dup:
        names = [i.path for i in out if i.fingerprint in dup]
        raise InputFileError(f"{names[1]}: the same log as {names[0]} (given twice)")
    return out


def check_inputs(paths: Sequence[Path], cfg: IngestConfig) -> list[InputLog]:
    """Everything ingest can tell from the indexes alone, before a run directory is touched: each log
    readable, none given twice, each with an image topic, every named topic in some log."""
    if not paths:
        raise InputFileError("no input logs given")
    inputs = describe_inputs(paths)
    indexes = [mr.read_index(p) for p in paths]
    for ix in indexes:
        plan_sources(ix, cfg)
    named = set(cfg.image_topics) | set(cfg.pose_topics) | set(cfg.calibration_topics)
    missing = sorted(t for t in named if not any(t in ix.channels for ix in indexes))
    if missing:
        raise InputFileError(
            f"{paths[0]}: topic {missing[0]} is in none of the logs; topics: {_topic_list(indexes[0])}"
        )
    return inputs


@dataclass
class _AgentData:
    source: AgentSource
    images: list[StoredImage] = field(default_factory=list)
    undecodable: int = 0
    first_bad: str = ""
    calibrations: list[mr.CalibrationMsg] = field(default_factory=list)
    poses: list[mr.PoseMsg] = field(default_factory=list)
    pose_transforms: dict[str, list[mr.TransformMsg]] = field(default_factory=lambda: defaultdict(list))
    truth: list[mr.PoseMsg] = field(default_factory=list)
    planned: mr.PathMsg | None = None  # the latest plan


def _resolve_agent_names(
    plans: list[list[AgentSource]], warn: Callable[[str], None]
) -> list[list[AgentSource]]:
    taken: set[str] = set()
    out = []
    for plan in plans:
        renamed = []
        for s in plan:
            name, k = s.agent, 2
            while name in taken:
                name, k = f"{s.agent}_{k}", k + 1
            if name != s.agent:
                warn(
                    f"{s.log}: agent {s.agent!r} also appears in an earlier log; "
                    f"its frames are named {name!r}"
                )
            taken.add(name)
            renamed.append(s.__class__(**{**s.__dict__, "agent": name}))
        out.append(renamed)
    return out


def ingest(
    log_paths: Sequence[Path],
    layout: RunLayout,
    cfg: IngestConfig,
    advance: Advance | None = None,
) -> IngestOutput:
    """Read the logs into the run: images under layout.images_dir, ingest/frames.json, site.json,
    structure.ply and truth.json (when the logs have them). Returns the frames and the stage report."""
    warnings: list[str] = []
    warn = warnings.append
    advance = advance or (lambda n: None)
    paths = [Path(p) for p in log_paths]
    inputs = check_inputs(paths, cfg)
    indexes = [mr.read_index(p) for p in paths]
    plans = _resolve_agent_names([plan_sources(ix, cfg) for ix in indexes], warn)

    site, site_md = _site(indexes, warn)
    t0_ns = site.start_ns if site is not None else min(ix.start_ns for ix in indexes if ix.message_count)

    tmp = layout.images_tmp_dir
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    agents: list[_AgentData] = []
    extrinsics: dict[str, tuple[RigidTransform, str]] = {}
    log_reports = []
    structure: bytes | None = None
    defects: list[dict[str, Any]] = []
    for path, index, plan in zip(paths, indexes, plans):
        data = {s.image_topic: _AgentData(s) for s in plan}
        statics: list[mr.TransformMsg] = []
        rep, ply, dfs = _read_log(path, index, plan, data, statics, tmp, cfg, advance, warn)
        log_reports.append(rep)
        structure = structure or ply
        defects = defects or dfs
        tree = StaticTree(statics)
        for ad in data.values():
            extrinsics[ad.source.agent] = _extrinsic(ad, tree, cfg, warn)
        agents.extend(data.values())

    with_pose = [a for a in agents if a.poses or a.pose_transforms]
    has_priors = bool(with_pose)
    if not has_priors:
        warn(
            f"{paths[0]}: no pose topic (PoseWithCovarianceStamped, Odometry, PoseStamped, PoseInFrame, tf); "
            "running SfM without priors: the model is not metric and not in the site frame"
        )
    frames: list[FrameRecord] = []
    truth_poses: dict[str, list[list[float]]] = {}
    agent_reports = []
    for ad in agents:
        s = ad.source
        b_from_c, ext_src = extrinsics[s.agent]
        rep: dict[str, Any] = {**s.to_dict(), "images_read": len(ad.images) + ad.undecodable}
        rep["undecodable"] = ad.undecodable
        rep["extrinsic_source"] = ext_src
        if ad.undecodable:
            warn(
                f"{s.log}: {s.image_topic}: {ad.undecodable} of {rep['images_read']} images undecodable, "
                f"skipped ({ad.first_bad})"
            )
        if has_priors and not (ad.poses or ad.pose_transforms):
            warn(f"{s.log}: agent {s.agent}: no pose topic; its {len(ad.images)} frames are left out")
            for im in ad.images:
                (tmp / im.rel_path).unlink(missing_ok=True)
            rep["frames"] = 0
            agent_reports.append(rep)
            continue
        fr, tr, r = _agent_frames(ad, b_from_c, t0_ns, has_priors, cfg, warn)
        for f in {im.rel_path for im in ad.images} - {f.image_path for f in fr}:
            (tmp / f).unlink(missing_ok=True)
        frames.extend(fr)
        truth_poses.update(tr)
        agent_reports.append({**rep, **r})
    if not frames:
        raise InputFileError(f"{paths[0]}: no usable frames (every image undecodable or without a pose)")

    has_truth = bool(truth_poses)
    tracks = []
    for a in agents:
        if a.source.agent not in {f.agent for f in frames}:
            continue
        track = _pose_track(a) if has_priors else None
        tracks.append(
            AgentTrajectory(
                a.source.agent,
                None if track is None else track.t_ns,
                None if track is None else track.position_m,
                None if track is None else track.rotation.as_quat(),
                None if a.planned is None else a.planned.positions_m,
            )
        )
    _publish(layout, tmp, frames, site_md, structure, truth_poses if has_truth else None, defects)
    layout.write_json(layout.trajectories_json, trajectories_doc(tracks, t0_ns))
    report = {
        "logs": log_reports,
        "agents": agent_reports,
        "frames": len(frames),
        "has_priors": has_priors,
        "metric": has_priors,
        "ground_truth": has_truth,
        "site": site is not None,
        "structure_model": structure is not None,
        "mission_start_ns": t0_ns,
        "time_offset_s": cfg.time_offset_s,
    }
    # ROS drivers publish CameraInfo with every image: say each problem once.
    return IngestOutput(frames, has_priors, report, list(dict.fromkeys(warnings)), inputs)


def _publish(
    layout: RunLayout,
    images_tmp: Path,
    frames: list[FrameRecord],
    site_md: dict | None,
    structure: bytes | None,
    truth_poses: dict[str, list[list[float]]] | None,
    defects: list[dict[str, Any]],
) -> None:
    """Put the stage's artifacts in place: the images first (one sync makes every file durable before the
    directory is renamed in), then the tables; artifacts a previous run left and this one lacks go."""
    os.sync()
    replace_dir(images_tmp, layout.images_dir)
    write_frames_json(layout.ingest_frames, frames)
    layout.write_json(
        layout.site_json, site_md if site_md is not None else {"anchors_m": {}, "present": False}
    )
    if structure is not None:
        atomic_write_bytes(layout.structure_ply, structure)
    else:
        layout.structure_ply.unlink(missing_ok=True)
    if truth_poses is not None:
        note = "ground truth of a simulated log; used for scoring only"
        layout.write_json(
            layout.truth_json, {"note": note, "world_from_cam": truth_poses, "defects": defects}
        )
    else:
        layout.truth_json.unlink(missing_ok=True)


def _site(
    indexes: Sequence[mr.LogIndex], warn: Callable[[str], None]
) -> tuple[lc.SiteInfo | None, dict | None]:
    site, md_out = None, None
    for ix in indexes:
        md = ix.metadata.get(lc.METADATA_SITE)
        if md is None:
            continue
        try:
            s = lc.SiteInfo.from_metadata(md)
        except ValueError as exc:
            warn(f"{ix.path}: {exc}; site data ignored")
            continue
        if site is None:
            site = s
            geo = s.georeference
            md_out = {
                "present": True,
                "source": str(ix.path),
                "mission": s.mission,
                "start_time_utc": s.start_time_utc,
                "simulator": s.simulator,
                "anchors_m": {str(k): list(v) for k, v in sorted(s.anchors_m.items())},
                "anchor_names": {str(k): v for k, v in sorted(s.anchor_names.items())},
                "georeference": None if geo is None else geo.__dict__.copy(),
                "frame": lc.SITE_FRAME,
            }
        elif dict(s.anchors_m) != dict(site.anchors_m):
            warn(f"{ix.path}: its UWB anchors differ from those of {md_out['source']}; using the first log's")
    return site, md_out


def _read_log(
    path: Path,
    index: mr.LogIndex,
    plan: list[AgentSource],
    data: dict[str, _AgentData],
    statics: list[mr.TransformMsg],
    tmp: Path,
    cfg: IngestConfig,
    advance: Advance,
    warn: Callable[[str], None],
) -> tuple[dict[str, Any], bytes | None, list[dict[str, Any]]]:
    by_calib = defaultdict(list)
    by_pose = defaultdict(list)
    by_truth = defaultdict(list)
    by_path = defaultdict(list)
    for ad in data.values():
        s = ad.source
        if s.calibration_topic:
            by_calib[s.calibration_topic].append(ad)
        if s.pose_topic:
            by_pose[s.pose_topic].append(ad)
        if s.truth_topic and cfg.read_ground_truth:
            by_truth[s.truth_topic].append(ad)
        if s.path_topic:
            by_path[s.path_topic].append(ad)
    stat_topics = set(static_topics(index))
    topics = set(data) | set(by_calib) | set(by_pose) | set(by_truth) | set(by_path) | stat_topics
    counters = dict.fromkeys(data, 0)
    bad_other: dict[str, int] = defaultdict(int)
    with mr.McapLog(path) as log:
        for m in log.messages(sorted(topics)):
            if m.topic in data:
                ad = data[m.topic]
                advance(1)
                if isinstance(m, mr.BadMsg):
                    ad.undecodable += 1
                    ad.first_bad = ad.first_bad or m.reason
                    continue
                if not isinstance(m, mr.ImageMsg | mr.RawImageMsg):
                    continue
                stem = f"{ad.source.agent}/{counters[m.topic]:06d}"
                counters[m.topic] += 1
                try:
                    ad.images.append(_store(m, tmp, stem, cfg.verify_images))
                except ValueError as exc:
                    ad.undecodable += 1
                    ad.first_bad = ad.first_bad or str(exc)
                continue
            if isinstance(m, mr.BadMsg):
                bad_other[m.topic] += 1
                continue
            if isinstance(m, mr.TransformMsg) and m.topic in stat_topics:
                statics.append(m)
            if isinstance(m, mr.CalibrationMsg):
                for ad in by_calib.get(m.topic, ()):
                    ad.calibrations.append(m)
            elif isinstance(m, mr.PoseMsg):
                for ad in by_pose.get(m.topic, ()):
                    ad.poses.append(m)
                for ad in by_truth.get(m.topic, ()):
                    ad.truth.append(m)
            elif isinstance(m, mr.TransformMsg):
                for ad in by_pose.get(m.topic, ()):
                    ad.pose_transforms[m.child_frame_id].append(m)
            elif isinstance(m, mr.PathMsg):
                for ad in by_path.get(m.topic, ()):
                    if ad.planned is None or m.log_ns >= ad.planned.log_ns:
                        ad.planned = m
        rr = log.read_report
        ply = log.attachment(lc.ATTACHMENT_STRUCTURE_PLY)
        dfs: list[dict[str, Any]] = []
        if cfg.read_ground_truth and any(a.name == lc.ATTACHMENT_DEFECTS_TRUTH for a in index.attachments):
            try:
                dfs = [
                    d.to_dict()
                    for d in lc.defects_from_json(log.attachment(lc.ATTACHMENT_DEFECTS_TRUTH) or b"[]")
                ]
            except ValueError as exc:
                warn(f"{path}: {lc.ATTACHMENT_DEFECTS_TRUTH}: {exc}; defects truth ignored")
    if index.truncated:
        warn(f"{path}: {rr.describe()}; log is truncated")
    elif not rr.complete:
        warn(f"{path}: {rr.describe()}; {rr.chunks_skipped} damaged chunk(s) skipped ({rr.error})")
    elif not index.indexed:
        warn(f"{path}: {index.problem}; read by scanning the whole file")
    for topic, n in sorted(bad_other.items()):
        warn(f"{path}: {topic}: {n} message(s) do not decode, skipped")
    report = {
        "path": str(path),
        "indexed": index.indexed,
        "truncated": index.truncated,
        "messages_read": rr.read,
        "messages_expected": rr.expected,
        "expected_is_estimate": rr.expected_is_estimate,
        "damaged_chunks": rr.chunks_skipped,
        "read_problem": rr.error,
        "duration_s": index.duration_s,
    }
    return report, ply, dfs


def _extrinsic(
    ad: _AgentData, tree: StaticTree, cfg: IngestConfig, warn: Callable[[str], None]
) -> tuple[RigidTransform, str]:
    """body_from_cam of one agent's camera and where it came from."""
    s = ad.source
    cam = next((im.frame_id for im in ad.images if im.frame_id), "")
    cam = cam or next((c.frame_id for c in ad.calibrations if c.frame_id), "")
    body = _body_frame(ad)
    found = tree.chain(cam, body) if cam else None
    if found is not None:
        root, t = found
        if body is not None and root != body:
            warn(
                f"{s.log}: camera frame {cam!r} is not below {body!r} in /tf_static; "
                f"using its transform from {root!r}"
            )
        return t, f"/tf_static {root} -> {cam}"
    default = body_from_cam(math.radians(cfg.default_camera_tilt_down_deg), cfg.default_camera_translation_m)
    warn(
        f"{s.log}: no body->camera transform for camera frame {cam or '(unnamed)'!r} on /tf_static; "
        "using the "
        f"configured default (forward camera tilted {cfg.default_camera_tilt_down_deg:g} deg down)"
    )
    return default, "config default"


def _body_frame(ad: _AgentData) -> str | None:
    """The frame the agent's poses locate: named by the pose messages (Odometry, transforms), else the
    contract's <agent>/base_link."""
    contract = lc.body_frame(ad.source.namespace) if ad.source.namespace else None
    if ad.poses:
        return ad.poses[0].child_frame_id or contract
    if ad.pose_transforms:
        # A transform topic carries several children: the contract's body frame, else the most frequent.
        if contract in ad.pose_transforms:
            return contract
        return max(ad.pose_transforms, key=lambda c: len(ad.pose_transforms[c]))
    return contract


def _pose_track(ad: _AgentData) -> PoseTrack | None:
    if ad.poses:
        return PoseTrack.from_messages(ad.poses)
    body = _body_frame(ad)
    if body in ad.pose_transforms:
        return PoseTrack.from_messages(ad.pose_transforms[body])
    return None


def _agent_frames(
    ad: _AgentData,
    b_from_c: RigidTransform,
    t0_ns: int,
    has_priors: bool,
    cfg: IngestConfig,
    warn: Callable[[str], None],
) -> tuple[list[FrameRecord], dict[str, list[list[float]]], dict[str, Any]]:
    s = ad.source
    images = sorted(ad.images, key=lambda im: im.stamp_ns)
    report: dict[str, Any] = {"frames": 0}
    if not images:
        return [], {}, report
    stamps = np.array([im.stamp_ns for im in images], dtype=np.int64)
    offset_ns = round(cfg.time_offset_s * 1e9)
    cam_m = b_from_c.matrix()

    valid = np.ones(len(images), bool)
    world_from_cam = np.tile(np.eye(4), (len(images), 1, 1))
    cov_c: list[F64 | None] = [None] * len(images)
    if has_priors:
        track = _pose_track(ad)
        assert track is not None
        if track.frame_id and track.frame_id != lc.SITE_FRAME:
            warn(f"{s.log}: {s.pose_topic}: poses are in frame {track.frame_id!r}, taken as the site frame")
        valid, pos, rot, cov6 = track.sample(stamps + offset_ns, cfg.max_pose_gap_s, cfg.max_pose_hold_s)
        r = rot.as_matrix()
        world_from_cam[:, :3, :3] = r @ cam_m[:3, :3]
        world_from_cam[:, :3, 3] = pos + r @ cam_m[:3, 3]
        if cov6 is not None:
            cov_c = [camera_centre_covariance(cov6[i], r[i], cam_m[:3, 3]) for i in range(len(images))]
        report["pose_covariance"] = cov6 is not None
        report["pose_range_s"] = [(int(track.t_ns[0]) - t0_ns) * 1e-9, (int(track.t_ns[-1]) - t0_ns) * 1e-9]
        dropped = int((~valid).sum())
        if dropped:
            warn(
                f"{s.log}: agent {s.agent}: {dropped} of {len(images)} frames have no pose within "
                f"{cfg.max_pose_gap_s:g} s (outside the pose stream or in a gap) and are left out"
            )
        report["no_pose"] = dropped

    calibs = sorted(ad.calibrations, key=lambda c: c.stamp_ns)
    cal_stamps = np.array([c.stamp_ns for c in calibs], dtype=np.int64)
    converted: dict[int, tuple[F64 | None, F64]] = {}
    where = f"{s.log}: {s.calibration_topic}"
    if not calibs:
        warn(f"{s.log}: agent {s.agent}: no camera calibration; SfM self-calibrates the camera")
    size_warned = False

    truth_track = PoseTrack.from_messages(ad.truth) if ad.truth else None
    truth_out: dict[str, list[list[float]]] = {}
    if truth_track is not None:
        tvalid, tpos, trot, _ = truth_track.sample(stamps, cfg.max_pose_gap_s, cfg.max_pose_hold_s)
        tr = trot.as_matrix()

    frames = []
    for i, im in enumerate(images):
        if not valid[i]:
            continue
        K, dist = None, np.zeros(4)
        if calibs:
            # The latest calibration at or before the image (the first one for images before any).
            ci = max(int(np.searchsorted(cal_stamps, im.stamp_ns, side="right")) - 1, 0)
            if ci not in converted:
                converted[ci] = _calibration(calibs[ci], warn, where)
            K, dist = converted[ci]
            c = calibs[ci]
            if K is not None and (c.width, c.height) != (im.width, im.height):
                if not size_warned:
                    warn(
                        f"{where}: calibration is for {c.width}x{c.height} images, frames are "
                        f"{im.width}x{im.height}; SfM self-calibrates"
                    )
                    size_warned = True
                K, dist = None, np.zeros(4)
        frame_id = im.rel_path.rsplit(".", 1)[0]
        frames.append(
            FrameRecord(
                frame_id=frame_id,
                agent=s.agent,
                t_s=(im.stamp_ns - t0_ns) * 1e-9,
                image_path=im.rel_path,
                width=im.width,
                height=im.height,
                K=K,
                dist=dist,
                world_from_cam_prior=world_from_cam[i],
                position_cov_prior=cov_c[i],
            )
        )
        if truth_track is not None and tvalid[i]:
            m = np.eye(4)
            m[:3, :3] = tr[i] @ cam_m[:3, :3]
            m[:3, 3] = tpos[i] + tr[i] @ cam_m[:3, 3]
            truth_out[frame_id] = m.tolist()
    report["frames"] = len(frames)
    report["calibrated"] = bool(calibs) and any(f.K is not None for f in frames)
    if frames:
        report["time_range_s"] = [frames[0].t_s, frames[-1].t_s]
    return frames, truth_out, report


# --------------------------------------------------------------------------- recon info


@dataclass(frozen=True)
class LogDescription:
    """What `recon info` shows: the index and what ingest would pick (summary only)."""

    index: mr.LogIndex
    sources: list[AgentSource]
    static_topics: list[str]
    problem: str = ""  # why ingest could not pick anything, when it could not


def describe_log(path: Path, cfg: IngestConfig) -> LogDescription:
    index = mr.read_index(path)
    try:
        sources = plan_sources(index, cfg)
        problem = ""
    except InputFileError as exc:
        sources, problem = [], str(exc)
    return LogDescription(index, sources, static_topics(index), problem)
