"""Which topics ingest reads, from a log's index alone: per camera (agent) its images, calibration,
pose and (simulated logs) truth topics, paired by shared topic namespace ("/agent1/...").

Image topics: Foxglove CompressedImage / RawImage, ROS 2 sensor_msgs CompressedImage / Image; calibration:
CameraCalibration / CameraInfo; pose: PoseWithCovarianceStamped > Odometry > PoseStamped > PoseInFrame > the
agent's FrameTransform. Topics can be named instead (`IngestConfig.image_topics` / `pose_topics` /
`calibration_topics`). The agent is the namespace, else the log's `recording.agents` entry, else the
file name.
"""

from __future__ import annotations

import json
import os
import re
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

from aerial_common import logcontract as lc
from aerial_common.errors import InputFileError
from recon import logs, photos
from recon import mcap_reader as mr


class TopicChoice(Protocol):
    """The topics a user named (recon.ingest.IngestConfig has these fields); empty: found in the index."""

    @property
    def image_topics(self) -> tuple[str, ...]: ...
    @property
    def pose_topics(self) -> tuple[str, ...]: ...
    @property
    def calibration_topics(self) -> tuple[str, ...]: ...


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
    imu_topic: str | None = None  # sensor_msgs/Imu: with the ranges, for the UWB-inertial smoother
    range_topic: str | None = None  # aerial_inspector.UwbRange
    gnss_topic: str | None = None  # sensor_msgs/NavSatFix, fused by the smoother

    def to_dict(self) -> dict[str, Any]:
        return {k: str(v) if isinstance(v, Path) else v for k, v in self.__dict__.items()}


def namespace(topic: str) -> str | None:
    parts = topic.split("/")
    if len(parts) >= 3 and parts[0] == "" and lc.AGENT_NAME_RE.match(parts[1]):
        if parts[1] not in ("site", "truth", "tf_static"):
            return parts[1]
    return None


def _common_prefix(a: str, b: str) -> int:
    return len(os.path.commonprefix([a, b]))


def is_truth(topic: str) -> bool:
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


def topic_list(index: mr.LogIndex) -> str:
    return ", ".join(f"{c.topic} ({c.schema_name or 'no schema'})" for c in index.channels.values()) or "none"


def _pick(
    image_topic: str,
    candidates: list[mr.ChannelInfo],
    single_camera: bool,
    rank: Callable[[mr.ChannelInfo], int],
) -> mr.ChannelInfo | None:
    """The candidate for `image_topic`: same namespace, or any when the log has one camera; best rank,
    then the longest shared topic prefix, then the most messages."""
    ns = namespace(image_topic)
    same = [c for c in candidates if ns is not None and namespace(c.topic) == ns]
    pool = same or (candidates if single_camera else [])
    if not pool:
        return None

    def key(c: mr.ChannelInfo) -> tuple:
        # A stream (tens of messages or more) before one-off messages such as RViz's /initialpose.
        return (c.count < few, rank(c), -_common_prefix(image_topic, c.topic), -c.count, c.topic)

    few = min(10, max(2, max(c.count for c in pool) // 10))
    return min(pool, key=key)


def plan_sources(index: mr.LogIndex, cfg: TopicChoice) -> list[AgentSource]:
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
        images = [c for c in index.channels.values() if c.kind in kinds and not is_truth(c.topic)]
    images = [c for c in images if c.count > 0]
    if not images:
        wanted = f" named {', '.join(cfg.image_topics)}" if cfg.image_topics else ""
        raise InputFileError(f"{path}: no image topic{wanted} with messages; topics: {topic_list(index)}")
    single = len(images) == 1

    if cfg.pose_topics:
        poses = [index.channels[t] for t in cfg.pose_topics if t in index.channels]
        bad = [c for c in poses if c.kind not in (mr.KIND_POSE, mr.KIND_TRANSFORM, mr.KIND_GNSS)]
        if bad:
            raise InputFileError(f"{path}: topic {bad[0].topic} carries {bad[0].schema_name}, not poses")
    else:
        poses = [c for c in index.of_kind(mr.KIND_POSE) if not is_truth(c.topic)]
        # The contract's per-agent FrameTransform (site -> body) is a pose source of last resort.
        poses += [
            c
            for c in index.of_kind(mr.KIND_TRANSFORM)
            if namespace(c.topic) and c.topic == f"/{namespace(c.topic)}{lc.SUFFIX_TF}"
        ]
        # GNSS fixes (sensor_msgs/NavSatFix) give position priors where nothing better is logged.
        poses += [c for c in index.of_kind(mr.KIND_GNSS) if not is_truth(c.topic)]
    poses = [c for c in poses if c.count > 0]
    if cfg.calibration_topics:
        calibs = [index.channels[t] for t in cfg.calibration_topics if t in index.channels]
    else:
        calibs = index.of_kind(mr.KIND_CALIBRATION)
    calibs = [c for c in calibs if c.count > 0 and c.kind == mr.KIND_CALIBRATION]
    paths = [c for c in index.of_kind(mr.KIND_PATH) if c.count > 0 and not is_truth(c.topic)]
    imus = [c for c in index.of_kind(mr.KIND_IMU) if c.count > 0 and not is_truth(c.topic)]
    ranges = [c for c in index.of_kind(mr.KIND_RANGE) if c.count > 0 and not is_truth(c.topic)]
    fixes = [c for c in index.of_kind(mr.KIND_GNSS) if c.count > 0 and not is_truth(c.topic)]
    truth_on = index.metadata.get(lc.METADATA_GROUND_TRUTH, {}).get("ground_truth") == "true"
    recorded = _recording_agents(index)

    out = []
    for img in sorted(images, key=lambda c: c.topic):
        ns = namespace(img.topic)
        pose = _pick(img.topic, poses, single, lambda c: mr.pose_rank(c.schema_name))
        calib = _pick(img.topic, calibs, single, lambda c: 0)
        planned = _pick(img.topic, paths, single, lambda c: 0)
        imu = _pick(img.topic, imus, single, lambda c: 0)
        rng = _pick(img.topic, ranges, single, lambda c: 0)
        fix = _pick(img.topic, fixes, single, lambda c: 0)
        if ns and (not single or (pose and namespace(pose.topic) == ns) or ns in recorded):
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
                imu_topic=imu.topic if imu else None,
                range_topic=rng.topic if rng else None,
                gnss_topic=fix.topic if fix else None,
            )
        )
    names = [s.agent for s in out]
    if len(set(names)) != len(names):
        # Cameras without distinct namespaces: number them so frame ids stay unique.
        out = [s.__class__(**{**s.__dict__, "agent": f"{s.agent}_cam{i + 1}"}) for i, s in enumerate(out)]
    return out


def planned_images(paths: Sequence[Path], cfg: TopicChoice) -> int:
    """How many image messages ingest will read (index only; for progress bars)."""
    if photos.is_photo_input(paths):
        return len(photos.list_photos(paths))
    return sum(s.n_images for p in paths for s in plan_sources(logs.read_index(p), cfg))


def static_topics(index: mr.LogIndex) -> list[str]:
    return [c.topic for c in index.of_kind(mr.KIND_TRANSFORM) if c.topic.rstrip("/").endswith("tf_static")]


def dynamic_tf_topics(index: mr.LogIndex) -> list[str]:
    """ROS's time-varying transform topics (tf2_msgs/TFMessage on "/tf" or "/<ns>/tf"): a gimbal, a
    camera on a moving mount."""
    return [
        c.topic
        for c in index.of_kind(mr.KIND_TRANSFORM)
        if c.count > 0
        and c.topic.rstrip("/").rsplit("/", 1)[-1] == "tf"
        and mr.normalise_schema_name(c.schema_name) == "tf2_msgs/TFMessage"
    ]
