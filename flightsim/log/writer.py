"""MCAP flight-log writer: the simulator's LogSink, writing the contract of aerial_common.logcontract.

The only flightsim module that imports mcap. It turns the loop's records (SI units, sim time in seconds,
3x3 rotations) into Foxglove protobuf, ROS 2 CDR and JSON messages (quaternions x, y, z, w; time in integer
nanoseconds since the mission start epoch) so that Foxglove opens the file and recon reads it. See
docs/log-format.md for the contract.

Guarantees
- Atomic: everything goes to "<name>.part" and is renamed to the final name only by a successful close()
  (after flush + fsync). An exception inside `with McapLogWriter(...)` finishes the index of what was
  written and leaves it as "<name>.part" (readable, for debugging the failed run); a killed process leaves
  an unfinished "<name>.part". Nothing ever appears under the final name unless close() succeeded.
- Deterministic: no wall-clock time anywhere (header library string, attachment times and every message time
  derive from the inputs), protobuf serialised deterministically, JSON with sorted keys, single-threaded zstd
  or lz4 chunk compression — the same inputs give a byte-identical file.
- Per-topic log times never decrease; UWB ranges are logged at arrival (log_time) with the measurement time
  in their timestamp, reordered by arrival in a small buffer.
"""

from __future__ import annotations

import heapq
import json
import math
import os
from collections.abc import Iterable, Mapping
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, BinaryIO, Literal

import mcap
import numpy as np
import trimesh
from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
from foxglove_schemas_protobuf.Color_pb2 import Color
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.CubePrimitive_pb2 import CubePrimitive
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
from foxglove_schemas_protobuf.Point3_pb2 import Point3
from foxglove_schemas_protobuf.Pose_pb2 import Pose
from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame
from foxglove_schemas_protobuf.PosesInFrame_pb2 import PosesInFrame
from foxglove_schemas_protobuf.Quaternion_pb2 import Quaternion
from foxglove_schemas_protobuf.SceneEntity_pb2 import SceneEntity
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from foxglove_schemas_protobuf.SpherePrimitive_pb2 import SpherePrimitive
from foxglove_schemas_protobuf.TextPrimitive_pb2 import TextPrimitive
from foxglove_schemas_protobuf.TriangleListPrimitive_pb2 import TriangleListPrimitive
from foxglove_schemas_protobuf.Vector3_pb2 import Vector3
from google.protobuf.message import Message as ProtoMessage
from google.protobuf.timestamp_pb2 import Timestamp
from mcap.writer import CompressionType
from mcap.writer import Writer as McapWriter
from mcap_protobuf.schema import build_file_descriptor_set

# The ROS 2 CDR encoder is the one mcap_ros2.writer.Writer uses; that class owns its own mcap Writer and
# so cannot share a file with protobuf channels, hence the direct (underscore-module) import.
from mcap_ros2._dynamic import serialize_dynamic
from numpy.typing import ArrayLike, NDArray
from scipy.spatial.transform import Rotation

from aerial_common import logcontract as lc
from aerial_common.config import spec
from aerial_common.frames import RigidTransform
from aerial_common.geodesy import site_to_wgs84
from flightsim.interfaces import BodyState, GnssFix, ImuSample, NavEstimate, RangeMeasurement

__all__ = ["LogRates", "McapLogWriter", "SiteInfo"]

SiteInfo = lc.SiteInfo
F64 = NDArray[np.float64]
Compression = Literal["zstd", "lz4"] | None
_COMPRESSION = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, None: CompressionType.NONE}
LIBRARY = f"aerial-inspector flightsim contract/{lc.LOG_CONTRACT_VERSION}; mcap-python/{mcap.__version__}"


@dataclass(frozen=True)
class LogRates:
    """Logging rates (Hz) of the high-rate streams; 0 logs every sample the loop hands over.

    Decimation keeps the first sample in each 1/rate bin of sim time (a subsample, not an average).
    """

    estimate_hz: float = spec(50.0, lo=0.0, hi=1000.0, doc="/agentN/pose and /agentN/tf")
    nav_state_hz: float = spec(10.0, lo=0.0, hi=1000.0, doc="/agentN/nav_state (velocity, biases)")
    truth_hz: float = spec(50.0, lo=0.0, hi=1000.0, doc="/truth/agentN/pose")
    imu_hz: float = spec(100.0, lo=0.0, hi=10000.0, doc="/agentN/imu")


class _Decimator:
    def __init__(self, name: str, rate_hz: float) -> None:
        self._name = name
        self._rate = rate_hz
        self._last_bin = -1
        self._last_t = -math.inf

    def keep(self, t_s: float) -> bool:
        if t_s < self._last_t:
            raise ValueError(f"{self._name}: sim time went backwards ({t_s} s < {self._last_t} s)")
        self._last_t = t_s
        if self._rate <= 0.0:
            return True
        # The small epsilon keeps t = k / rate in bin k despite float rounding.
        b = math.floor(t_s * self._rate + 1e-6)
        if b > self._last_bin:
            self._last_bin = b
            return True
        return False


def _ts(t_ns: int) -> Timestamp:
    sec, nsec = lc.split_ns(t_ns)
    return Timestamp(seconds=sec, nanos=nsec)


def _ros_time(t_ns: int) -> dict[str, int]:
    sec, nsec = lc.split_ns(t_ns)
    return {"sec": sec, "nanosec": nsec}


def _json_time(t_ns: int) -> dict[str, int]:
    sec, nsec = lc.split_ns(t_ns)
    return {"sec": sec, "nsec": nsec}


def _pose(position: ArrayLike, q_xyzw: ArrayLike) -> Pose:
    p = np.asarray(position, dtype=float)
    q = np.asarray(q_xyzw, dtype=float)
    return Pose(
        position=Vector3(x=p[0], y=p[1], z=p[2]),
        orientation=Quaternion(x=q[0], y=q[1], z=q[2], w=q[3]),
    )


def _quat_xyzw(world_from_body: F64) -> F64:
    q = Rotation.from_matrix(world_from_body).as_quat()
    # One sign per rotation (w >= 0) so that equal rotations serialise to equal bytes.
    return -q if q[3] < 0.0 else q


_IDENTITY_Q = (0.0, 0.0, 0.0, 1.0)
_SEVERITY_RGB = {
    1: (0.3, 0.8, 0.3),
    2: (0.7, 0.85, 0.2),
    3: (1.0, 0.75, 0.1),
    4: (1.0, 0.45, 0.1),
    5: (0.9, 0.1, 0.1),
}


class _McapFile:
    """One MCAP file being written under a temporary name: schemas and channels registered on first use."""

    def __init__(self, path: Path, compression: Compression, chunk_size: int) -> None:
        self.path = path
        self.tmp_path = path.with_name(path.name + ".part")
        self.tmp_path.parent.mkdir(parents=True, exist_ok=True)
        self._stream: BinaryIO = open(self.tmp_path, "wb")  # closed by finish() or abort()
        self._writer = McapWriter(
            self._stream,
            chunk_size=chunk_size,
            compression=_COMPRESSION[compression],
            enable_crcs=True,
            enable_data_crcs=True,
        )
        # Profile "" (none): the file mixes protobuf, CDR and JSON channels, so neither "ros2" fits.
        self._writer.start(profile="", library=LIBRARY)
        self._schema_ids: dict[str, int] = {}
        self._channels: dict[str, tuple[int, lc.ChannelSpec]] = {}
        self._last_log_ns: dict[str, int] = {}
        self._ros2_encoders: dict[str, Any] = {}
        self.closed = False

    def _channel(self, topic: str, spec_: lc.ChannelSpec, schema_data: bytes) -> int:
        entry = self._channels.get(topic)
        if entry is not None:
            if entry[1] != spec_:
                raise ValueError(f"topic {topic} carries {entry[1].schema_name}, not {spec_.schema_name}")
            return entry[0]
        sid = self._schema_ids.get(spec_.schema_name)
        if sid is None:
            sid = self._writer.register_schema(spec_.schema_name, spec_.schema_encoding, schema_data)
            self._schema_ids[spec_.schema_name] = sid
        cid = self._writer.register_channel(topic, spec_.message_encoding, sid)
        self._channels[topic] = (cid, spec_)
        return cid

    def _add(self, topic: str, cid: int, log_ns: int, data: bytes) -> None:
        last = self._last_log_ns.get(topic)
        if last is not None and log_ns < last:
            raise ValueError(f"{topic}: log time went backwards ({log_ns} ns < {last} ns)")
        self._last_log_ns[topic] = log_ns
        self._writer.add_message(channel_id=cid, log_time=log_ns, data=data, publish_time=log_ns)

    def proto(self, topic: str, msg: ProtoMessage, log_ns: int) -> None:
        name = msg.DESCRIPTOR.full_name
        spec_ = lc.ChannelSpec(name, lc.ENC_PROTOBUF, lc.ENC_PROTOBUF)
        if topic not in self._channels:
            schema = build_file_descriptor_set(type(msg)).SerializeToString(deterministic=True)
        else:
            schema = b""
        self._add(
            topic, self._channel(topic, spec_, schema), log_ns, msg.SerializeToString(deterministic=True)
        )

    def ros2(self, topic: str, schema_name: str, msg: Mapping[str, Any], log_ns: int) -> None:
        text = lc.ROS2_MSGDEFS[schema_name]
        enc = self._ros2_encoders.get(schema_name)
        if enc is None:
            enc = self._ros2_encoders[schema_name] = serialize_dynamic(schema_name, text)[schema_name]
        cid = self._channel(topic, lc.ChannelSpec(schema_name, lc.ENC_ROS2MSG, lc.ENC_CDR), text.encode())
        self._add(topic, cid, log_ns, enc(msg))

    def json(self, topic: str, schema_name: str, msg: Mapping[str, Any], log_ns: int) -> None:
        spec_ = lc.ChannelSpec(schema_name, lc.ENC_JSONSCHEMA, lc.ENC_JSON)
        cid = self._channel(topic, spec_, lc.json_schema_bytes(schema_name))
        data = json.dumps(msg, sort_keys=True, separators=(",", ":"), allow_nan=False).encode()
        self._add(topic, cid, log_ns, data)

    def metadata(self, name: str, data: Mapping[str, str]) -> None:
        self._writer.add_metadata(name, dict(data))

    def attachment(self, name: str, media_type: str, data: bytes, log_ns: int) -> None:
        self._writer.add_attachment(
            create_time=log_ns, log_time=log_ns, name=name, media_type=media_type, data=data
        )

    def finish(self) -> Path:
        self._writer.finish()
        self._stream.flush()
        os.fsync(self._stream.fileno())
        self._stream.close()
        os.replace(self.tmp_path, self.path)
        _fsync_dir(self.path.parent)
        self.closed = True
        return self.path

    def abort(self, keep_partial: bool) -> None:
        """Stop writing. keep_partial: finish the index so "<name>.part" stays a readable (partial) log;
        otherwise delete it. Never renames."""
        if keep_partial and not self._stream.closed:
            try:
                self._writer.finish()
                self._stream.flush()
            except Exception:  # a broken stream (e.g. disk full) stays unfinished; salvage it by streaming
                pass
        if not self._stream.closed:
            self._stream.close()
        if not keep_partial:
            self.tmp_path.unlink(missing_ok=True)
        self.closed = True


def _fsync_dir(path: Path) -> None:
    # Make the rename itself durable; not every platform can open a directory.
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


class McapLogWriter:
    """LogSink writing one MCAP file (or one per agent with `split_per_agent=True`).

    Times at the API are sim seconds since mission start; they become ns since the Unix epoch counted from
    `site.start_time_utc`. `ground_truth=False` drops every truth call, giving a file shaped like a real log.
    `attitude_error_frame` says how the estimator's dtheta is defined: "body" (q_true = q_est * Exp(dtheta),
    the MSF / error-state convention) or "site" (q_true = Exp(dtheta) * q_est); the logged pose covariance
    is always about the site axes (the ROS convention for a pose in frame "site").
    """

    def __init__(
        self,
        path: str | Path,
        *,
        site: lc.SiteInfo,
        agents: Iterable[str],
        ground_truth: bool = True,
        compression: Compression = "zstd",
        split_per_agent: bool = False,
        rates: LogRates | None = None,
        attitude_error_frame: Literal["body", "site"] = "body",
        chunk_size_bytes: int = 1 << 20,
    ) -> None:
        self.agents = [lc.check_agent_name(a) for a in agents]
        if not self.agents or len(set(self.agents)) != len(self.agents):
            raise ValueError(f"agents must be a non-empty list of distinct names, got {self.agents}")
        if compression not in _COMPRESSION:
            raise ValueError(f"compression must be 'zstd', 'lz4' or None, got {compression!r}")
        if attitude_error_frame not in ("body", "site"):
            raise ValueError(f"attitude_error_frame must be 'body' or 'site', got {attitude_error_frame!r}")
        self.path = Path(path)
        self.site = site
        self.ground_truth = ground_truth
        self.split_per_agent = split_per_agent
        self.rates = rates or LogRates()
        self._attitude_body = attitude_error_frame == "body"
        self._start_ns = site.start_ns
        self._topics = {a: lc.agent_topics(a) for a in self.agents}
        targets = [lc.per_agent_path(self.path, a) for a in self.agents] if split_per_agent else [self.path]
        self._all_files: list[_McapFile] = []
        try:
            for target in targets:
                self._all_files.append(_McapFile(target, compression, chunk_size_bytes))
        except BaseException:
            for f in self._all_files:
                f.abort(keep_partial=False)
            raise
        if split_per_agent:
            self._files = dict(zip(self.agents, self._all_files))
        else:
            self._files = dict.fromkeys(self.agents, self._all_files[0])
        self._dec = {
            (a, s): _Decimator(f"{a} {s}", getattr(self.rates, f"{s}_hz"))
            for a in self.agents
            for s in ("estimate", "nav_state", "truth", "imu")
        }
        self._clock_ns = dict.fromkeys(self.agents, self._start_ns)
        self._uwb_queue: dict[str, list[tuple[int, int, RangeMeasurement]]] = {a: [] for a in self.agents}
        self._uwb_seq = 0
        self._defect_count: int | None = None
        self._closed = False
        try:
            for f in self._all_files:
                f.metadata(lc.METADATA_SITE, site.to_metadata())
                f.metadata(lc.METADATA_RECORDING, self._recording_metadata(f))
                if ground_truth:  # early, so a log cut short by a crash still says it holds truth
                    f.metadata(lc.METADATA_GROUND_TRUTH, self._ground_truth_metadata())
                f.proto(lc.TOPIC_SITE_ANCHORS, self._anchor_scene(), self._start_ns)
        except BaseException:
            self.abort()
            raise

    # --- LogSink ---------------------------------------------------------------------------------------
    def imu(self, agent: str, sample: ImuSample) -> None:
        t_ns = self._tick(agent, sample.t)
        if not self._dec[agent, "imu"].keep(sample.t):
            return
        g, a = np.asarray(sample.gyro_radps, float), np.asarray(sample.accel_mps2, float)
        msg = {
            "header": {"stamp": _ros_time(t_ns), "frame_id": lc.body_frame(agent)},
            "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0},
            # ROS convention: orientation_covariance[0] = -1 says "no orientation in this message"; all-zero
            # rate/acceleration covariances say "unknown" (the sink is not told the noise model).
            "orientation_covariance": [-1.0] + [0.0] * 8,
            "angular_velocity": {"x": g[0], "y": g[1], "z": g[2]},
            "angular_velocity_covariance": [0.0] * 9,
            "linear_acceleration": {"x": a[0], "y": a[1], "z": a[2]},
            "linear_acceleration_covariance": [0.0] * 9,
        }
        self._files[agent].ros2(self._topics[agent].imu, lc.SCHEMA_IMU, msg, t_ns)

    def uwb_range(self, agent: str, meas: RangeMeasurement) -> None:
        self._check_agent(agent)
        if meas.t_arrival < meas.t:
            raise ValueError(f"UWB range arrives ({meas.t_arrival} s) before it was measured ({meas.t} s)")
        self._uwb_seq += 1
        heapq.heappush(
            self._uwb_queue[agent], (lc.sim_to_ns(meas.t_arrival, self._start_ns), self._uwb_seq, meas)
        )
        self._tick(agent, meas.t)

    def gnss_fix(self, agent: str, fix: GnssFix) -> None:
        """A NavSatFix on /<agent>/gnss: WGS84 through the site's georeference, the receiver's σ as a
        diagonal ENU covariance (horizontal σ is the same on every horizontal axis, so the site axes' and
        ENU's agree); a lost fix is STATUS_NO_FIX with NaN position and unknown covariance."""
        geo = self.site.georeference
        if geo is None:
            raise ValueError("GNSS fixes need the site's georeference (SiteInfo.georeference)")
        t_ns = self._tick(agent, fix.t)
        lat, lon, h = site_to_wgs84(fix.position_m, geo)[0]
        status = lc.NAV_SAT_STATUS[fix.status]
        known = status >= 0
        sig = np.asarray(fix.sigma_m, float)
        msg = {
            "header": {"stamp": _ros_time(t_ns), "frame_id": lc.body_frame(agent)},
            "status": {"status": status, "service": 1},
            "latitude": float(lat),
            "longitude": float(lon),
            "altitude": float(h),
            "position_covariance": np.diag(sig**2).ravel().tolist() if known else [0.0] * 9,
            "position_covariance_type": 2 if known else 0,
        }
        self._files[agent].ros2(self._topics[agent].gnss, lc.SCHEMA_NAV_SAT_FIX, msg, t_ns)

    def estimate(self, agent: str, est: NavEstimate) -> None:
        t_ns = self._tick(agent, est.t)
        topics, f = self._topics[agent], self._files[agent]
        keep_pose = self._dec[agent, "estimate"].keep(est.t)
        keep_state = self._dec[agent, "nav_state"].keep(est.t)
        if keep_pose:
            q = _quat_xyzw(np.asarray(est.world_from_body, float))
            p = np.asarray(est.position_m, float)
            cov6 = self._pose_covariance(
                np.asarray(est.covariance, float), np.asarray(est.world_from_body, float)
            )
            msg = {
                "header": {"stamp": _ros_time(t_ns), "frame_id": lc.SITE_FRAME},
                "pose": {
                    "pose": {
                        "position": {"x": p[0], "y": p[1], "z": p[2]},
                        "orientation": {"x": q[0], "y": q[1], "z": q[2], "w": q[3]},
                    },
                    "covariance": cov6.ravel().tolist(),
                },
            }
            f.ros2(topics.pose, lc.SCHEMA_POSE_WITH_COV, msg, t_ns)
            tf = FrameTransform(
                timestamp=_ts(t_ns),
                parent_frame_id=lc.SITE_FRAME,
                child_frame_id=lc.body_frame(agent),
                translation=Vector3(x=p[0], y=p[1], z=p[2]),
                rotation=Quaternion(x=q[0], y=q[1], z=q[2], w=q[3]),
            )
            f.proto(topics.tf, tf, t_ns)
        if keep_state:
            cov = np.asarray(est.covariance, float)
            state = {
                "timestamp": _json_time(t_ns),
                "frame_id": lc.SITE_FRAME,
                "velocity_mps": np.asarray(est.velocity_mps, float).tolist(),
                "gyro_bias_radps": np.asarray(est.gyro_bias_radps, float).tolist(),
                "accel_bias_mps2": np.asarray(est.accel_bias_mps2, float).tolist(),
                "covariance_diagonal": np.diag(cov).tolist(),
            }
            f.json(topics.nav_state, lc.SCHEMA_NAV_STATE, state, t_ns)

    def truth(self, agent: str, state: BodyState) -> None:
        t_ns = self._tick(agent, state.t)
        if not self.ground_truth or not self._dec[agent, "truth"].keep(state.t):
            return
        msg = PoseInFrame(
            timestamp=_ts(t_ns),
            frame_id=lc.SITE_FRAME,
            pose=_pose(state.position_m, _quat_xyzw(np.asarray(state.world_from_body, float))),
        )
        self._files[agent].proto(self._topics[agent].truth_pose, msg, t_ns)

    @property
    def paths(self) -> list[Path]:
        """Final path(s) of the log: one, or one per agent when split."""
        return [f.path for f in self._all_files]

    def close(self) -> None:
        """Finish the file(s): flush queued ranges, write the index, fsync, rename to the final name(s)."""
        if self._closed:
            return
        try:
            self._write_final_records()
            for f in self._all_files:
                f.finish()
        except BaseException:
            self.abort()
            raise
        self._closed = True

    def abort(self, keep_partial: bool = False) -> None:
        """Stop without producing the final file(s). keep_partial=True leaves "<name>.part" as a finished,
        readable log of what was written so far (for debugging a failed run); False deletes it."""
        if keep_partial and not self._closed:
            try:
                self._write_final_records()
            except Exception:  # keep what is there; the partial file is still indexed below
                pass
        for f in self._all_files:
            if not f.closed:
                f.abort(keep_partial)
        self._closed = True

    def _write_final_records(self) -> None:
        """Queued ranges and the final ground_truth record: it repeats the one written at the start and adds
        the defect count, known only at the end (readers keep the last record of a name)."""
        for agent in self.agents:
            self._flush_uwb(agent, None)
        if not self.ground_truth:
            return
        for f in self._all_files:
            f.metadata(lc.METADATA_GROUND_TRUTH, self._ground_truth_metadata())

    def _ground_truth_metadata(self) -> dict[str, str]:
        gt = {"ground_truth": "true", "truth_prefix": lc.TRUTH_PREFIX}
        if self._defect_count is not None:
            gt["defects_attachment"] = lc.ATTACHMENT_DEFECTS_TRUTH
            gt["defect_count"] = str(self._defect_count)
        return gt

    def __enter__(self) -> McapLogWriter:
        return self

    def __exit__(self, exc_type: Any, exc: Any, tb: Any) -> None:
        if exc_type is None:
            self.close()
        else:
            # A failed run's log helps debug it: keep it, indexed, under the temporary name only.
            self.abort(keep_partial=True)

    # --- sensors and mission description --------------------------------------------------------------
    def camera_calibration(
        self,
        agent: str,
        t: float,
        K: ArrayLike,
        D: ArrayLike,
        width: int,
        height: int,
        distortion_model: str = "plumb_bob",
    ) -> None:
        """Intrinsics in the OpenCV/ROS convention (pixel centres at integer coordinates). Log it once at
        the start and again whenever it changes; readers take the latest one at or before each image."""
        t_ns = self._tick(agent, t)
        K = np.asarray(K, float).reshape(3, 3)
        D = np.asarray(D, float).ravel()
        if distortion_model not in lc.DISTORTION_MODELS:
            raise ValueError(f"distortion_model must be one of {lc.DISTORTION_MODELS}")
        if distortion_model == "plumb_bob" and D.size != 5:
            raise ValueError("plumb_bob takes 5 coefficients k1, k2, p1, p2, k3")
        if width <= 0 or height <= 0 or K[2, 2] != 1.0 or K[0, 0] <= 0 or K[1, 1] <= 0:
            raise ValueError(
                "camera calibration needs width, height > 0 and K = [[fx,s,cx],[0,fy,cy],[0,0,1]]"
            )
        P = np.hstack([K, np.zeros((3, 1))])
        msg = CameraCalibration(
            timestamp=_ts(t_ns),
            frame_id=lc.camera_frame(agent),
            width=int(width),
            height=int(height),
            distortion_model=distortion_model,
            D=D.tolist(),
            K=K.ravel().tolist(),
            R=np.eye(3).ravel().tolist(),
            P=P.ravel().tolist(),
        )
        self._files[agent].proto(self._topics[agent].calibration, msg, t_ns)

    def camera_extrinsic(self, agent: str, body_from_cam: RigidTransform) -> None:
        """Static body -> camera transform (parent base_link, child camera) on /tf_static at mission start."""
        self._check_agent(agent)
        q = body_from_cam.quat_xyzw
        q = -q if q[3] < 0 else q
        tr = np.asarray(body_from_cam.translation, float)
        tf = FrameTransform(
            timestamp=_ts(self._start_ns),
            parent_frame_id=lc.body_frame(agent),
            child_frame_id=lc.camera_frame(agent),
            translation=Vector3(x=tr[0], y=tr[1], z=tr[2]),
            rotation=Quaternion(x=q[0], y=q[1], z=q[2], w=q[3]),
        )
        self._files[agent].proto(lc.TOPIC_TF_STATIC, FrameTransforms(transforms=[tf]), self._start_ns)

    def image(self, agent: str, t: float, jpeg: bytes) -> None:
        """One JPEG frame exposed at sim time t (stamp = log time = t)."""
        t_ns = self._tick(agent, t)
        if not jpeg.startswith(b"\xff\xd8"):
            raise ValueError("image data is not a JPEG (missing SOI marker)")
        msg = CompressedImage(
            timestamp=_ts(t_ns), frame_id=lc.camera_frame(agent), data=bytes(jpeg), format="jpeg"
        )
        self._files[agent].proto(self._topics[agent].image, msg, t_ns)

    def planned_path(self, agent: str, t: float, positions: ArrayLike, yaws: ArrayLike) -> None:
        """The reference path (site frame, m) with body yaw (rad, about +z) at each waypoint."""
        t_ns = self._tick(agent, t)
        pos = np.asarray(positions, float).reshape(-1, 3)
        yaw = np.asarray(yaws, float).ravel()
        if yaw.size != pos.shape[0]:
            raise ValueError(f"planned_path: {pos.shape[0]} positions but {yaw.size} yaws")
        half = 0.5 * yaw
        poses = [_pose(p, (0.0, 0.0, math.sin(h), math.cos(h))) for p, h in zip(pos, half)]
        msg = PosesInFrame(timestamp=_ts(t_ns), frame_id=lc.SITE_FRAME, poses=poses)
        self._files[agent].proto(self._topics[agent].planned_path, msg, t_ns)

    def structure_model(self, mesh: trimesh.Trimesh) -> None:
        """The approximate structure model (site frame, m): a triangle list on /site/structure for Foxglove
        and a binary PLY attachment for tools."""
        self._check_open()
        v = np.asarray(mesh.vertices, float)
        faces = np.asarray(mesh.faces, np.int64)
        if v.size == 0 or faces.size == 0:
            raise ValueError("structure_model: empty mesh")
        entity = SceneEntity(
            timestamp=_ts(self._start_ns),
            frame_id=lc.SITE_FRAME,
            id="structure",
            frame_locked=True,
            triangles=[
                TriangleListPrimitive(
                    pose=_pose((0, 0, 0), _IDENTITY_Q),
                    points=[Point3(x=x, y=y, z=z) for x, y, z in v.tolist()],
                    color=Color(r=0.75, g=0.75, b=0.78, a=1.0),
                    indices=faces.ravel().tolist(),
                )
            ],
        )
        ply = trimesh.Trimesh(vertices=v, faces=faces, process=False).export(
            file_type="ply", encoding="binary"
        )
        for f in self._all_files:
            f.proto(lc.TOPIC_SITE_STRUCTURE, SceneUpdate(entities=[entity]), self._start_ns)
            f.attachment(lc.ATTACHMENT_STRUCTURE_PLY, lc.MEDIA_TYPE_PLY, ply, self._start_ns)

    def structure_truth(self, truth: lc.StructureTruth) -> None:
        """The simulator's truth about the structure model (part id per face, part names, texture classes):
        a JSON attachment for scoring, beside the structure.ply it describes."""
        self._check_open()
        if not self.ground_truth:
            return
        data = truth.to_json()
        for f in self._all_files:
            f.attachment(lc.ATTACHMENT_STRUCTURE_TRUTH, lc.MEDIA_TYPE_JSON, data, self._start_ns)

    def defects_truth(self, defects: Iterable[Mapping[str, Any]]) -> None:
        """Seeded defects (ground truth): a JSON attachment for scoring and /truth/defects for viewing."""
        self._check_open()
        items = [lc.DefectTruth.from_dict(d) for d in defects]
        if not self.ground_truth:
            return
        if self._defect_count is not None:
            raise ValueError("defects_truth may be called once per log")
        self._defect_count = len(items)
        entities = []
        for d in items:
            r, g, b = _SEVERITY_RGB[d.severity]
            size = max(d.extent_m, 0.05)
            text_at = np.asarray(d.position_m) + 0.5 * np.asarray(d.normal) + np.array([0.0, 0.0, 0.3])
            entities.append(
                SceneEntity(
                    timestamp=_ts(self._start_ns),
                    frame_id=lc.SITE_FRAME,
                    id=f"defect/{d.id}",
                    frame_locked=True,
                    spheres=[
                        SpherePrimitive(
                            pose=_pose(d.position_m, _IDENTITY_Q),
                            size=Vector3(x=size, y=size, z=size),
                            color=Color(r=r, g=g, b=b, a=0.8),
                        )
                    ],
                    texts=[
                        TextPrimitive(
                            pose=_pose(text_at, _IDENTITY_Q),
                            billboard=True,
                            font_size=14.0,
                            scale_invariant=True,
                            color=Color(r=r, g=g, b=b, a=1.0),
                            text=f"{d.id} {d.category} S{d.severity}",
                        )
                    ],
                )
            )
        data = lc.defects_to_json(items)
        for f in self._all_files:
            f.proto(lc.TOPIC_TRUTH_DEFECTS, SceneUpdate(entities=entities), self._start_ns)
            f.attachment(lc.ATTACHMENT_DEFECTS_TRUTH, lc.MEDIA_TYPE_JSON, data, self._start_ns)

    def metadata(self, name: str, data: Mapping[str, Any]) -> None:
        """An extra MCAP metadata record (values become strings; dicts and lists compact JSON)."""
        self._check_open()
        if name in (lc.METADATA_SITE, lc.METADATA_RECORDING, lc.METADATA_GROUND_TRUTH):
            raise ValueError(f"metadata name {name!r} is reserved by the log contract")
        out = {
            str(k): v if isinstance(v, str) else json.dumps(v, sort_keys=True, separators=(",", ":"))
            for k, v in data.items()
        }
        for f in self._all_files:
            f.metadata(name, out)

    # --- internals ------------------------------------------------------------------------------------
    def _check_open(self) -> None:
        if self._closed:
            raise ValueError(f"{self.path}: log already closed")

    def _check_agent(self, agent: str) -> None:
        self._check_open()
        if agent not in self._files:
            raise ValueError(f"unknown agent {agent!r}; this log was opened for {self.agents}")

    def _tick(self, agent: str, t_s: float) -> int:
        """Advance the agent's sim clock, release ranges that have arrived by now, return t in ns."""
        self._check_agent(agent)
        t_ns = lc.sim_to_ns(t_s, self._start_ns)
        if t_ns > self._clock_ns[agent]:
            self._clock_ns[agent] = t_ns
            self._flush_uwb(agent, t_ns)
        return t_ns

    def _flush_uwb(self, agent: str, until_ns: int | None) -> None:
        q, topics, f = self._uwb_queue[agent], self._topics[agent], self._files[agent]
        while q and (until_ns is None or q[0][0] <= until_ns):
            arrival_ns, _, m = heapq.heappop(q)
            stamp = _json_time(lc.sim_to_ns(m.t, self._start_ns))
            msg = {
                "timestamp": stamp,
                "tag_frame_id": lc.body_frame(agent),
                "anchor_id": int(m.anchor_id),
                "range_m": float(m.range_m),
                "sigma_m": float(m.sigma_m),
            }
            f.json(topics.uwb, lc.SCHEMA_UWB_RANGE, msg, arrival_ns)
            if self.ground_truth:
                truth = {"timestamp": stamp, "anchor_id": int(m.anchor_id), "nlos": bool(m.nlos)}
                f.json(topics.truth_uwb, lc.SCHEMA_UWB_RANGE_TRUTH, truth, arrival_ns)

    def _pose_covariance(self, cov15: F64, world_from_body: F64) -> F64:
        """6x6 [position, rotation] covariance about the site axes from the 15-state error covariance."""
        if cov15.shape != (15, 15):
            raise ValueError(f"NavEstimate.covariance must be 15x15, got {cov15.shape}")
        idx = np.r_[0:3, 6:9]
        c = cov15[np.ix_(idx, idx)]
        if self._attitude_body:
            # A body-frame attitude error maps to site axes through the attitude: dtheta_site = R dtheta_body.
            J = np.eye(6)
            J[3:, 3:] = world_from_body
            c = J @ c @ J.T
        return 0.5 * (c + c.T)

    def _recording_metadata(self, f: _McapFile) -> dict[str, str]:
        agents = [a for a in self.agents if self._files[a] is f]
        return {
            "contract_version": lc.LOG_CONTRACT_VERSION,
            "agents": json.dumps(agents),
            "all_agents": json.dumps(self.agents),
            "split_per_agent": "true" if self.split_per_agent else "false",
            "rates_hz": json.dumps(asdict(self.rates), sort_keys=True, separators=(",", ":")),
            "ground_truth": "true" if self.ground_truth else "false",
            "time_base": "log_time = publish_time = ns since Unix epoch; sim t = 0 at start_time_utc",
            "pose_covariance_frame": lc.SITE_FRAME,
            "writer": LIBRARY,
        }

    def _anchor_scene(self) -> SceneUpdate:
        entities = []
        for aid in sorted(self.site.anchors_m):
            xyz = np.asarray(self.site.anchors_m[aid], float)
            entities.append(
                SceneEntity(
                    timestamp=_ts(self._start_ns),
                    frame_id=lc.SITE_FRAME,
                    id=f"anchor/{aid}",
                    frame_locked=True,
                    cubes=[
                        CubePrimitive(
                            pose=_pose(xyz + np.array([0.0, 0.0, 0.15]), _IDENTITY_Q),
                            size=Vector3(x=0.3, y=0.3, z=0.3),
                            color=Color(r=0.1, g=0.5, b=1.0, a=1.0),
                        )
                    ],
                    texts=[
                        TextPrimitive(
                            pose=_pose(xyz + np.array([0.0, 0.0, 0.8]), _IDENTITY_Q),
                            billboard=True,
                            font_size=16.0,
                            scale_invariant=True,
                            color=Color(r=1.0, g=1.0, b=1.0, a=1.0),
                            text=self.site.anchor_label(aid),
                        )
                    ],
                )
            )
        return SceneUpdate(entities=entities)
