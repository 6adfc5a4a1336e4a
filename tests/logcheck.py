"""A checking reader for flight logs, used by tests: reads an MCAP file back through the MCAP decoders
(protobuf, ROS 2 CDR, JSON) and verifies it against aerial_common.logcontract.

`check_log(path)` raises `LogCheckError` listing every problem found, or returns a `LogSummary` with the
per-topic counts and time ranges, the site record and what else a test wants to assert on. Checks:
- a summary section with statistics exists and its per-channel counts and time range match a full scan;
- every topic is one the contract knows, with the contract's schema name and encodings;
- log times never decrease on any topic (in file order); stamps equal log times where the contract says so
  (UWB: measured no later than it arrived);
- quaternions are unit, covariances symmetric and positive semi-definite, images are JPEG in the agent's
  camera frame, UWB anchor ids exist in the site record;
- every image has an estimator pose within one estimator period of its stamp;
- truth topics appear only in a log whose metadata says it carries ground truth.
Times in the summary are nanoseconds since the Unix epoch unless a name ends in `_s` (sim seconds).
"""

from __future__ import annotations

import json
import struct
from collections import defaultdict
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from mcap.decoder import DecoderFactory
from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.records import Schema
from mcap_protobuf.decoder import DecoderFactory as ProtobufDecoderFactory
from mcap_ros2.decoder import DecoderFactory as Ros2DecoderFactory

from aerial_common import logcontract as lc


class JsonDecoderFactory(DecoderFactory):
    """mcap ships no JSON decoder: message encoding "json" decodes to plain Python objects."""

    def decoder_for(self, message_encoding: str, schema: Schema | None) -> Callable[[bytes], Any] | None:
        if message_encoding != lc.ENC_JSON:
            return None
        return lambda data: json.loads(data)


def decoder_factories() -> list[DecoderFactory]:
    return [ProtobufDecoderFactory(), Ros2DecoderFactory(), JsonDecoderFactory()]


class LogCheckError(AssertionError):
    """The log breaks the contract; the message lists every problem."""


@dataclass(frozen=True)
class ChannelSummary:
    topic: str
    schema_name: str
    message_encoding: str
    count: int
    start_ns: int
    end_ns: int


@dataclass
class LogSummary:
    path: Path
    channels: dict[str, ChannelSummary]
    stats_counts: dict[str, int]  # per-topic counts read from the summary's statistics (no scan)
    site: lc.SiteInfo
    recording: dict[str, str]
    ground_truth: bool
    agents: list[str]
    metadata: dict[str, dict[str, str]]
    attachments: dict[str, bytes]
    max_image_pose_gap_s: dict[str, float] = field(default_factory=dict)
    start_ns: int = 0
    end_ns: int = 0

    def count(self, topic: str) -> int:
        ch = self.channels.get(topic)
        return ch.count if ch else 0

    @property
    def duration_s(self) -> float:
        return (self.end_ns - self.start_ns) * 1e-9


def read_messages(path: str | Path, topics: Iterable[str] | None = None) -> Iterator[tuple[str, int, Any]]:
    """(topic, log_time_ns, decoded message) in log-time order, decoded with the contract's decoders."""
    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True, decoder_factories=decoder_factories())
        for _schema, channel, message, decoded in reader.iter_decoded_messages(
            topics=list(topics) if topics is not None else None
        ):
            yield channel.topic, message.log_time, decoded


def _stamp_ns(topic_suffix: str, msg: Any) -> int | None:
    """The measurement time a message carries, in ns (None where it carries none)."""
    if hasattr(msg, "timestamp") and hasattr(msg.timestamp, "seconds"):
        return msg.timestamp.seconds * 1_000_000_000 + msg.timestamp.nanos
    if hasattr(msg, "header"):
        return lc.join_ns(msg.header.stamp.sec, msg.header.stamp.nanosec)
    if isinstance(msg, dict) and "timestamp" in msg:
        return lc.join_ns(msg["timestamp"]["sec"], msg["timestamp"]["nsec"])
    return None


def _unit(q: Any) -> bool:
    return abs(q.x * q.x + q.y * q.y + q.z * q.z + q.w * q.w - 1.0) < 1e-6


def _psd(c: np.ndarray) -> bool:
    return bool(
        np.allclose(c, c.T, atol=1e-12) and np.linalg.eigvalsh(c).min() >= -1e-9 * max(1.0, np.abs(c).max())
    )


def _check_message(
    topic: str, schema_name: str, t: int, msg: Any, site: lc.SiteInfo, err: Callable[[str], None]
) -> int | None:
    """Content checks of one decoded message on a conforming channel; returns its stamp (ns) or None."""
    agent, suffix, is_truth = lc.parse_topic(topic)
    stamp = _stamp_ns(suffix, msg)
    if suffix == lc.SUFFIX_UWB and agent is not None:
        if stamp is None or stamp > t:
            err(f"{topic}: range measured at {stamp} after it arrived at {t}")
        if msg["anchor_id"] not in site.anchors_m:
            err(f"{topic}: anchor {msg['anchor_id']} not in site.anchors_m")
        if not is_truth and not (msg["range_m"] >= 0.0 and msg["sigma_m"] > 0.0):
            err(f"{topic}: range_m {msg['range_m']} / sigma_m {msg['sigma_m']} out of range")
    elif stamp is not None and stamp != t and topic not in lc.SITE_CHANNELS:
        err(f"{topic}: stamp {stamp} != log_time {t}")
    if schema_name == lc.SCHEMA_COMPRESSED_IMAGE:
        if msg.format != lc.CAMERA_FORMAT_JPEG or not msg.data.startswith(b"\xff\xd8"):
            err(f"{topic}: image is not JPEG (format {msg.format!r})")
        if msg.frame_id != lc.camera_frame(agent or ""):
            err(f"{topic}: frame_id {msg.frame_id!r}")
    elif schema_name == lc.SCHEMA_POSE_WITH_COV:
        if msg.header.frame_id != lc.SITE_FRAME or not _unit(msg.pose.pose.orientation):
            err(f"{topic}: frame {msg.header.frame_id!r} or non-unit quaternion")
        if not _psd(np.asarray(msg.pose.covariance, float).reshape(6, 6)):
            err(f"{topic}: covariance not symmetric positive semi-definite at {t}")
    elif schema_name == lc.SCHEMA_FRAME_TRANSFORM:
        if not _unit(msg.rotation) or msg.parent_frame_id != lc.SITE_FRAME:
            err(f"{topic}: bad transform {msg.parent_frame_id}->{msg.child_frame_id}")
    elif schema_name == lc.SCHEMA_FRAME_TRANSFORMS:
        for tf in msg.transforms:
            if not _unit(tf.rotation):
                err(f"{topic}: non-unit rotation {tf.parent_frame_id}->{tf.child_frame_id}")
    elif schema_name == lc.SCHEMA_POSE_IN_FRAME:
        if msg.frame_id != lc.SITE_FRAME or not _unit(msg.pose.orientation):
            err(f"{topic}: frame {msg.frame_id!r} or non-unit quaternion")
    elif schema_name == lc.SCHEMA_CAMERA_CALIBRATION:
        K = np.asarray(msg.K, float)
        if K.size != 9 or K[8] != 1.0 or msg.width <= 0 or msg.height <= 0:
            err(f"{topic}: malformed calibration")
    elif schema_name == lc.SCHEMA_IMU:
        if msg.header.frame_id != lc.body_frame(agent or ""):
            err(f"{topic}: frame_id {msg.header.frame_id!r}")
    return stamp


def _max_image_pose_gap_s(images_ns: list[int], poses_ns: list[int]) -> float:
    """Largest distance from an image stamp to the nearest pose stamp, seconds."""
    poses = np.sort(np.asarray(poses_ns, dtype=np.int64))
    im = np.asarray(images_ns, dtype=np.int64)
    j = np.clip(np.searchsorted(poses, im), 0, poses.size - 1)
    nearest = np.minimum(np.abs(poses[j] - im), np.abs(poses[np.maximum(j - 1, 0)] - im))
    return float(nearest.max()) * 1e-9


def check_log(
    path: str | Path,
    *,
    allow_extra_topics: bool = False,
    max_image_pose_gap_s: float | None = None,
) -> LogSummary:
    """Read `path` through the decoders and check it against the contract (see the module docstring).

    `max_image_pose_gap_s` defaults to one estimator period (1 / recording.rates_hz.estimate_hz, or the
    median pose spacing when the rate is 0 or absent).
    """
    path = Path(path)
    errors: list[str] = []

    def err(msg: str) -> None:
        if len(errors) < 50:
            errors.append(msg)

    with open(path, "rb") as f:
        try:
            reader = make_reader(f, validate_crcs=True)
            summary = reader.get_summary()
        except (McapError, struct.error) as exc:
            raise LogCheckError(f"{path}: unreadable index ({type(exc).__name__}: {exc})") from None
        if summary is None or summary.statistics is None:
            raise LogCheckError(f"{path}: no summary/statistics section (the writer did not finish)")
        metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        attachments = {a.name: bytes(a.data) for a in reader.iter_attachments()}
        stats = summary.statistics
        stats_counts = {summary.channels[cid].topic: n for cid, n in stats.channel_message_counts.items()}

        if lc.METADATA_SITE not in metadata:
            raise LogCheckError(f"{path}: metadata record '{lc.METADATA_SITE}' missing")
        site = lc.SiteInfo.from_metadata(metadata[lc.METADATA_SITE])
        recording = metadata.get(lc.METADATA_RECORDING, {})
        gt_md = metadata.get(lc.METADATA_GROUND_TRUTH, {})
        ground_truth = gt_md.get("ground_truth") == "true"
        if recording.get("contract_version") != lc.LOG_CONTRACT_VERSION:
            err(f"contract_version {recording.get('contract_version')!r}, expected {lc.LOG_CONTRACT_VERSION}")

        # Channel contract; only conforming channels get decoded and content-checked.
        agents: set[str] = set()
        decoders: dict[int, Callable[[bytes], Any]] = {}
        factories = decoder_factories()
        for ch in summary.channels.values():
            schema = summary.schemas.get(ch.schema_id)
            want = lc.expected_channel(ch.topic)
            agent, _suffix, is_truth = lc.parse_topic(ch.topic)
            if agent is not None and not is_truth:
                agents.add(agent)
            if is_truth and not ground_truth:
                err(f"{ch.topic}: truth topic in a log without metadata ground_truth=true")
            if want is None:
                if not allow_extra_topics:
                    err(f"{ch.topic}: topic not in the log contract")
                continue
            got = lc.ChannelSpec(
                schema.name if schema else "", schema.encoding if schema else "", ch.message_encoding
            )
            if got != want:
                err(f"{ch.topic}: carries {got}, contract says {want}")
                continue
            found = (fa.decoder_for(ch.message_encoding, schema) for fa in factories)
            decoder = next(filter(None, found), None)
            if decoder is None:
                err(f"{ch.topic}: no decoder for {got}")
            else:
                decoders[ch.id] = decoder

        # Full scan in file order: counts, monotonic log times, per-message content.
        counts: dict[str, int] = defaultdict(int)
        first: dict[str, int] = {}
        last: dict[str, int] = {}
        image_stamps: dict[str, list[int]] = defaultdict(list)
        pose_stamps: dict[str, list[int]] = defaultdict(list)
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            topic, t = channel.topic, message.log_time
            counts[topic] += 1
            if topic in last and t < last[topic]:
                err(f"{topic}: log time decreases ({t} < {last[topic]})")
            first.setdefault(topic, t)
            last[topic] = t
            if message.publish_time != t:
                err(f"{topic}: publish_time {message.publish_time} != log_time {t}")
            if t < site.start_ns:
                err(f"{topic}: log time {t} before the mission start {site.start_ns}")
            decoder = decoders.get(channel.id)
            if decoder is None or schema is None:
                continue
            try:
                msg = decoder(message.data)
            except Exception as exc:  # any decode failure is a finding, not a crash
                err(f"{topic}: message at {t} does not decode ({type(exc).__name__}: {exc})")
                continue
            stamp = _check_message(topic, schema.name, t, msg, site, err)
            agent = lc.parse_topic(topic)[0] or ""
            if schema.name == lc.SCHEMA_COMPRESSED_IMAGE:
                image_stamps[agent].append(t if stamp is None else stamp)
            elif schema.name == lc.SCHEMA_POSE_WITH_COV:
                pose_stamps[agent].append(t if stamp is None else stamp)

        channels = {}
        for ch in summary.channels.values():
            schema = summary.schemas.get(ch.schema_id)
            n = counts.get(ch.topic, 0)
            if stats_counts.get(ch.topic, 0) != n:
                err(f"{ch.topic}: statistics count {stats_counts.get(ch.topic, 0)}, the scan found {n}")
            channels[ch.topic] = ChannelSummary(
                ch.topic, schema.name if schema else "", ch.message_encoding, n, first.get(ch.topic, 0),
                last.get(ch.topic, 0),
            )  # fmt: skip
        if sum(counts.values()) != stats.message_count:
            err(f"statistics message_count {stats.message_count} != scanned {sum(counts.values())}")
        span = (min(first.values()), max(last.values())) if counts else (0, 0)
        if counts and (stats.message_start_time, stats.message_end_time) != span:
            err("statistics time range does not match the messages")

    # Images against estimator poses.
    gaps: dict[str, float] = {}
    rates = json.loads(recording.get("rates_hz") or "{}")
    for agent, imgs in image_stamps.items():
        poses = pose_stamps.get(agent, [])
        if not poses:
            err(f"{agent}: images but no estimator poses")
            continue
        limit = max_image_pose_gap_s
        if limit is None:
            rate = float(rates.get("estimate_hz", 0.0))
            if rate > 0:
                limit = 1.0 / rate
            else:
                limit = float(np.median(np.diff(np.sort(poses)))) * 1e-9 if len(poses) > 1 else 0.0
        gaps[agent] = _max_image_pose_gap_s(imgs, poses)
        if gaps[agent] > limit + 1e-9:
            err(f"{agent}: an image is {gaps[agent]:.4f} s from the nearest pose (limit {limit:.4f} s)")

    if ground_truth and gt_md.get("defects_attachment"):
        name = gt_md["defects_attachment"]
        if name not in attachments:
            err(f"ground_truth names attachment {name!r}, which is missing")
        elif len(lc.defects_from_json(attachments[name])) != int(gt_md.get("defect_count", -1)):
            err("defect attachment count differs from metadata ground_truth.defect_count")

    if errors:
        raise LogCheckError(f"{path}: {len(errors)} problem(s):\n  " + "\n  ".join(errors))
    return LogSummary(
        path=path,
        channels=channels,
        stats_counts=stats_counts,
        site=site,
        recording=recording,
        ground_truth=ground_truth,
        agents=sorted(agents),
        metadata=metadata,
        attachments=attachments,
        max_image_pose_gap_s=gaps,
        start_ns=stats.message_start_time,
        end_ns=stats.message_end_time,
    )
