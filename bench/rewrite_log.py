"""Rewrite a flight log into another pose convention, the same flight and the same images (bench tool).

    python bench/rewrite_log.py IN.mcap OUT.mcap --as camera_pose|mount90|mount180|px4

Every image, calibration, site topic, metadata record and attachment is copied as it is (raw bytes);
the pose topic of each agent is re-expressed and the topics that would contradict it are dropped:

- `camera_pose`: `/<a>/pose` becomes the camera's optical-frame pose (PoseWithCovarianceStamped,
  site_from_cam, covariance carried to the camera centre); no /tf_static.
- `mount90` / `mount180`: the camera is said to be mounted rotated 90° / 180° about the body z axis from
  the configured default (a forward camera, no offset), so the logged body pose is the camera's rotation
  times that mount's inverse, at the camera centre; no /tf_static.
- `px4`: `/<a>/fmu/out/vehicle_odometry` (px4_msgs/VehicleOdometry, NED world / FRD body, q = w x y z,
  float32, µs since boot) in place of `/<a>/pose`; /tf_static (FLU base_link -> camera) kept.

Dropped in every variant: `/<a>/tf` (the same estimate as a transform), the IMU, UWB and nav-state topics
(the smoother fuses them in the body frame, which these variants re-define), and the ground truth
(`/truth/*`, its metadata and attachment: it is body truth of the original convention); score the
rewritten runs against the original log's run instead. The rewritten poses are exactly the original
estimate re-expressed, so a correctly resolved log gives the same camera priors.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
from mcap.reader import make_reader
from mcap.writer import Writer
from mcap_ros2._dynamic import serialize_dynamic
from mcap_ros2.decoder import DecoderFactory
from scipy.spatial.transform import Rotation

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from aerial_common import logcontract as lc
from aerial_common.frames import body_from_cam, skew
from recon import mcap_reader as mr
from recon.frame_tree import ENU_FROM_NED, FRD_FROM_FLU

VARIANTS = ("camera_pose", "mount90", "mount180", "px4")
ORIGINAL = "original"  # no rewrite: only the time window (and everything else kept, truth included)
PX4_ODOMETRY = "px4_msgs/msg/VehicleOdometry"
PX4_MSGDEF = """uint64 timestamp
uint64 timestamp_sample
uint8 pose_frame
float32[3] position
float32[4] q
uint8 velocity_frame
float32[3] velocity
float32[3] angular_velocity
float32[3] position_variance
float32[3] orientation_variance
float32[3] velocity_variance
uint8 reset_counter
int8 quality
"""
_DROP_SUFFIXES = (lc.SUFFIX_TF, "/imu", "/uwb", "/nav_state")


def _dropped(topic: str, variant: str) -> bool:
    if variant == ORIGINAL:
        return False
    if topic.startswith(lc.TRUTH_PREFIX):
        return True
    if topic.rstrip("/").endswith("tf_static"):
        return variant != "px4"
    return any(topic.endswith(s) and topic.count("/") == 2 for s in _DROP_SUFFIXES)


def _extrinsics(path: Path) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """agent -> (body_from_cam rotation, translation) from the log's /tf_static."""
    out = {}
    with mr.McapLog(path) as log:
        for m in log.messages(["/tf_static"]):
            if isinstance(m, mr.TransformMsg):
                agent = m.child_frame_id.split("/")[0]
                out[agent] = (Rotation.from_quat(m.q_xyzw).as_matrix(), np.asarray(m.translation_m))
    return out


def rewrite(src: Path, dst: Path, variant: str, until_s: float | None = None) -> None:
    """Write `src` as `variant` to `dst`; with `until_s`, only the messages of the first `until_s`
    seconds of the log (a shorter flight, same everything else)."""
    if variant not in (*VARIANTS, ORIGINAL):
        raise SystemExit(f"--as {variant}: one of {', '.join(VARIANTS)}, {ORIGINAL}")
    ext = _extrinsics(src)
    mount_deg = {"mount90": 90.0, "mount180": 180.0}.get(variant)
    default_r = body_from_cam(0.0).rotation.as_matrix()
    enc_pose = serialize_dynamic(lc.SCHEMA_POSE_WITH_COV, lc.ROS2_MSGDEFS[lc.SCHEMA_POSE_WITH_COV])[
        lc.SCHEMA_POSE_WITH_COV
    ]
    enc_px4 = serialize_dynamic(PX4_ODOMETRY, PX4_MSGDEF)[PX4_ODOMETRY]
    tmp = dst.with_name(dst.name + ".part")
    with open(src, "rb") as fin, open(tmp, "wb") as fout:
        reader = make_reader(fin)
        summary = reader.get_summary()
        assert summary is not None
        w = Writer(fout)
        w.start(profile="", library="aerial-inspector bench/rewrite_log.py")
        schema_ids: dict[int, int] = {}
        channel_ids: dict[int, int] = {}
        for sid, sch in summary.schemas.items():
            schema_ids[sid] = w.register_schema(sch.name, sch.encoding, sch.data)
        pose_channels: dict[int, str] = {}
        for cid, ch in summary.channels.items():
            if _dropped(ch.topic, variant):
                continue
            agent = ch.topic.split("/")[1]
            if ch.topic == f"/{agent}{lc.SUFFIX_POSE}":
                pose_channels[cid] = agent
                if variant == "px4":
                    sid = w.register_schema(PX4_ODOMETRY, "ros2msg", PX4_MSGDEF.encode())
                    channel_ids[cid] = w.register_channel(f"/{agent}/fmu/out/vehicle_odometry", "cdr", sid)
                    continue
            channel_ids[cid] = w.register_channel(
                ch.topic, ch.message_encoding, schema_ids.get(ch.schema_id, 0)
            )
        for m in reader.iter_metadata():
            if m.name != lc.METADATA_GROUND_TRUTH or variant == ORIGINAL:
                w.add_metadata(m.name, dict(m.metadata))
        for a in reader.iter_attachments():
            if a.name != lc.ATTACHMENT_DEFECTS_TRUTH or variant == ORIGINAL:
                w.add_attachment(a.log_time, a.create_time, a.name, a.media_type, a.data)
        end_ns = None if until_s is None else summary.statistics.message_start_time + round(until_s * 1e9)
        if variant == ORIGINAL:
            pose_channels = {}
        _copy(
            reader,
            w,
            channel_ids,
            pose_channels,
            ext,
            variant,
            mount_deg,
            default_r,
            enc_pose,
            enc_px4,
            end_ns,
        )
        w.finish()
    tmp.replace(dst)


def _copy(
    reader, w, channel_ids, pose_channels, ext, variant, mount_deg, default_r, enc_pose, enc_px4, end_ns
):
    """Every kept message up to `end_ns` in log-time order; the pose messages re-expressed for `variant`."""
    decode = {}
    factory = DecoderFactory()
    for schema, channel, message in reader.iter_messages(end_time=end_ns, log_time_order=True):
        cid = channel_ids.get(channel.id)
        if cid is None:
            continue
        if channel.id not in pose_channels:
            w.add_message(cid, message.log_time, message.data, message.publish_time, message.sequence)
            continue
        agent = pose_channels[channel.id]
        if channel.id not in decode:
            decode[channel.id] = factory.decoder_for(channel.message_encoding, schema)
        msg = decode[channel.id](message.data)
        pose = msg.pose.pose
        p = np.array([pose.position.x, pose.position.y, pose.position.z])
        q = [pose.orientation.x, pose.orientation.y, pose.orientation.z, pose.orientation.w]
        b = Rotation.from_quat(q).as_matrix()
        cov6 = np.asarray(msg.pose.covariance, dtype=float).reshape(6, 6)
        r_bc, t_bc = ext[agent]
        cam_r, cam_c = b @ r_bc, p + b @ t_bc
        # Rotation errors are about the site axes: moving the point to the camera centre shears the
        # position block, the rotation block stays.
        j = np.eye(6)
        j[:3, 3:] = -skew(b @ t_bc)
        cov_c = j @ cov6 @ j.T
        if variant == "camera_pose":
            out_r, out_p, out_cov = cam_r, cam_c, cov_c
        elif variant in ("mount90", "mount180"):
            mount = Rotation.from_euler("z", mount_deg, degrees=True).as_matrix() @ default_r
            out_r, out_p, out_cov = cam_r @ mount.T, cam_c, cov_c
        else:
            out_r, out_p, out_cov = b, p, cov6
        if variant == "px4":
            r_ned_frd = ENU_FROM_NED @ out_r @ FRD_FROM_FLU
            x, y, z, wq = Rotation.from_matrix(r_ned_frd).as_quat()
            us = message.log_time // 1000
            data = enc_px4(
                {
                    "timestamp": us, "timestamp_sample": us, "pose_frame": 1,
                    "position": (ENU_FROM_NED @ out_p).tolist(), "q": [wq, x, y, z],
                    "velocity_frame": 1, "velocity": [0.0] * 3, "angular_velocity": [0.0] * 3,
                    "position_variance": np.diag(out_cov)[[1, 0, 2]].tolist(),
                    "orientation_variance": np.diag(out_cov)[[4, 3, 5]].tolist(),
                    "velocity_variance": [0.0] * 3, "reset_counter": 0, "quality": 100,
                }
            )  # fmt: skip
        else:
            qo = Rotation.from_matrix(out_r).as_quat()
            if qo[3] < 0:
                qo = -qo
            data = enc_pose(
                {
                    "header": {
                        "stamp": {"sec": msg.header.stamp.sec, "nanosec": msg.header.stamp.nanosec},
                        "frame_id": msg.header.frame_id,
                    },
                    "pose": {
                        "pose": {
                            "position": dict(zip("xyz", map(float, out_p))),
                            "orientation": dict(zip("xyzw", map(float, qo))),
                        },
                        "covariance": [float(v) for v in (0.5 * (out_cov + out_cov.T)).ravel()],
                    },
                }
            )
        w.add_message(cid, message.log_time, data, message.publish_time, message.sequence)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("src", type=Path)
    ap.add_argument("dst", type=Path)
    ap.add_argument("--as", dest="variant", required=True, choices=(*VARIANTS, ORIGINAL))
    ap.add_argument("--until-s", type=float, default=None, help="keep the first N seconds only")
    args = ap.parse_args()
    rewrite(args.src, args.dst, args.variant, args.until_s)
    print(f"wrote {args.dst}")


if __name__ == "__main__":
    main()
