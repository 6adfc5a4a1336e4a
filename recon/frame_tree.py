"""What a logged pose describes, resolved from the log's own frame ids and transform trees.

A pose message says `frame_id_from_child`; which physical thing the child is decides how a camera pose is
made from it:

- nav_msgs/Odometry and transforms name their child (`child_frame_id`). A child that is the image's frame
  (or a camera optical frame, REP 103 `*_optical*`) is the camera itself: the mount is the identity. A
  child that is an ancestor of the image's frame in the transform tree gives the mount by composing the
  tree from it down to the camera (static edges from /tf_static, time-varying edges such as a gimbal from
  /tf, interpolated at the image stamp by scipy's Slerp).
- PoseWithCovarianceStamped / PoseStamped / PoseInFrame name no child: the contract's `<agent>/base_link`
  is assumed, and the mount comes from the tree below it, else from the configuration. recon.mount then
  checks that assumption against the images.
- PX4's px4_msgs/VehicleOdometry is NED (world) / FRD (body), q = w, x, y, z; it is converted here to
  ENU / FLU (REP 103/105): p_enu = R p_ned, R_enu_from_flu = R · R_ned_from_frd · F with
  R = [[0, 1, 0], [1, 0, 0], [0, 0, −1]] (ENU from NED, its own inverse) and F = diag(1, −1, −1) (FRD
  from FLU, also its own inverse). The converted poses are local ENU with PX4's origin; the site frame
  of the log contract is ENU-like, so they are taken as site poses (with a warning when the frame ids
  differ).

Transforms are `parent_from_child` (REP 105 / the log contract); quaternions x, y, z, w; times ns.
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation, Slerp

from aerial_common.frames import RigidTransform
from recon import mcap_reader as mr

F64 = NDArray[np.float64]

ENU_FROM_NED = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
FRD_FROM_FLU = np.diag([1.0, -1.0, -1.0])
ENU_FROM_PX4 = "local ENU (converted from PX4 NED/FRD)"


def is_px4(pose: mr.PoseMsg) -> bool:
    return pose.child_frame_id == mr.PX4_BODY_FRAME


def px4_to_enu_flu(pose: mr.PoseMsg) -> mr.PoseMsg:
    """A VehicleOdometry pose (NED world, FRD body) as an ENU / FLU pose; covariances rotated alike."""
    r_ned_frd = Rotation.from_quat(pose.q_xyzw).as_matrix()
    r = ENU_FROM_NED @ r_ned_frd @ FRD_FROM_FLU
    cov = None
    if pose.covariance is not None:
        # Position block in world axes; the attitude variances PX4 logs are taken about the world axes.
        j = np.zeros((6, 6))
        j[:3, :3] = j[3:, 3:] = ENU_FROM_NED
        cov = j @ pose.covariance @ j.T
    return replace(
        pose,
        frame_id=ENU_FROM_PX4,
        child_frame_id="",
        position_m=ENU_FROM_NED @ pose.position_m,
        q_xyzw=Rotation.from_matrix(r).as_quat(),
        covariance=cov,
    )


def to_enu_flu(poses: Sequence[mr.PoseMsg]) -> list[mr.PoseMsg]:
    """Poses in REP 103 conventions: PX4 NED/FRD ones converted, others as they are."""
    return [px4_to_enu_flu(p) if is_px4(p) else p for p in poses]


def is_optical(frame_id: str) -> bool:
    """REP 103's camera optical frames (`*_optical_frame`, `*_optical`)."""
    return "optical" in frame_id.rsplit("/", 1)[-1]


class TransformTree:
    """/tf_static and /tf as child -> parent edges; static edges fixed, dynamic ones interpolated."""

    def __init__(self, static: Sequence[mr.TransformMsg], dynamic: Sequence[mr.TransformMsg] = ()) -> None:
        self.static: dict[str, tuple[str, RigidTransform]] = {}
        for m in static:
            tf = RigidTransform.from_quat_xyzw(m.q_xyzw, m.translation_m)
            self.static[m.child_frame_id] = (m.parent_frame_id, tf)
        by_edge: dict[tuple[str, str], list[mr.TransformMsg]] = defaultdict(list)
        for m in dynamic:
            if m.child_frame_id not in self.static:
                by_edge[(m.parent_frame_id, m.child_frame_id)].append(m)
        self.dynamic: dict[str, tuple[str, NDArray[np.int64], F64, Rotation]] = {}
        for (parent, child), msgs in by_edge.items():
            msgs = sorted(msgs, key=lambda m: m.stamp_ns)
            t, first = np.unique(np.array([m.stamp_ns for m in msgs], dtype=np.int64), return_index=True)
            pos = np.array([msgs[i].translation_m for i in first]).reshape(-1, 3)
            rot = Rotation.from_quat(np.array([msgs[i].q_xyzw for i in first]))
            if child not in self.dynamic or len(t) > len(self.dynamic[child][1]):
                self.dynamic[child] = (parent, t, pos, rot)

    def parent(self, frame: str) -> str | None:
        if frame in self.static:
            return self.static[frame][0]
        if frame in self.dynamic:
            return self.dynamic[frame][0]
        return None

    def ancestors(self, frame: str) -> list[str]:
        out = []
        for _ in range(64):  # a cycle in a malformed tree stops here
            p = self.parent(frame)
            if p is None or p in out:
                break
            out.append(p)
            frame = p
        return out

    def is_time_varying(self, child: str, stop_at: str | None) -> bool:
        frame = child
        for _ in range(64):
            if frame == stop_at or self.parent(frame) is None:
                return False
            if frame in self.dynamic:
                return True
            frame = self.parent(frame) or ""
        return False

    def chain_at(self, child: str, stop_at: str | None, t_ns: NDArray[np.int64]) -> tuple[str, F64] | None:
        """(ancestor, ancestor_from_child as (N, 4, 4) at the times `t_ns`): up to `stop_at` when it is an
        ancestor, else to the root. Dynamic edges are interpolated (held beyond their ends). None when
        `child` has no parent."""
        t_ns = np.asarray(t_ns, dtype=np.int64)
        if self.parent(child) is None:
            return None
        acc = np.tile(np.eye(4), (t_ns.size, 1, 1))
        frame = child
        for _ in range(64):
            if frame == stop_at or self.parent(frame) is None:
                break
            if frame in self.static:
                parent, tf = self.static[frame]
                m = np.broadcast_to(tf.matrix(), acc.shape)
            else:
                parent, ts, pos, rot = self.dynamic[frame]
                m = np.tile(np.eye(4), (t_ns.size, 1, 1))
                q = np.clip(t_ns, ts[0], ts[-1])
                rel = (q - ts[0]) * 1e-9
                knots = (ts - ts[0]) * 1e-9
                m[:, :3, :3] = (Slerp(knots, rot)(rel) if len(ts) > 1 else rot[[0] * t_ns.size]).as_matrix()
                m[:, :3, 3] = np.column_stack([np.interp(rel, knots, pos[:, k]) for k in range(3)])
            acc = m @ acc
            frame = parent
        return frame, acc


@dataclass(frozen=True)
class PoseSemantics:
    """What one agent's poses describe and how a camera pose follows from them."""

    describes: str  # "camera" (the pose is the camera's own), "body" (a frame above the camera), "unknown"
    convention: str  # "ENU/FLU" or "NED/FRD (PX4, converted)"
    pose_frame: str  # the frame the poses locate (child), "" when the messages do not say
    camera_frame: str  # the image's frame id
    mount_source: str  # "pose is the camera", "/tf_static a -> b", "/tf (time-varying) ...", "config default"
    time_varying: bool = False

    def describe(self) -> str:
        what = {"camera": "the camera", "body": "the body", "unknown": "a frame the log does not name"}
        child = f" ({self.pose_frame})" if self.pose_frame else ""
        return f"poses of {what[self.describes]}{child}, {self.convention}; mount: {self.mount_source}"


def resolve(
    poses: Sequence[mr.PoseMsg | mr.TransformMsg],
    camera_frame: str,
    body_default: str | None,
    tree: TransformTree,
    px4: bool = False,
) -> PoseSemantics:
    """What `poses` (one agent's pose topic, already in ENU/FLU) describe, given the image frame id, the
    frame the poses are taken to locate (`body_default`) and the transform trees; `px4`: they were
    converted from NED/FRD."""
    convention = "NED/FRD (PX4, converted to ENU/FLU)" if px4 else "ENU/FLU"
    child = poses[0].child_frame_id if poses else ""
    anc = tree.ancestors(camera_frame) if camera_frame else []
    if child and camera_frame and (child == camera_frame or (is_optical(child) and child not in anc)):
        return PoseSemantics("camera", convention, child, camera_frame, "the pose is the camera's")
    body = child or body_default or ""
    if anc:
        root = body if body in anc else anc[-1]
        varying = tree.is_time_varying(camera_frame, root)
        src = f"{'/tf (time-varying)' if varying else '/tf_static'} {root} -> {camera_frame}"
        what = "body" if root == body else "unknown"
        return PoseSemantics(what, convention, body, camera_frame, src, varying)
    return PoseSemantics("body" if child else "unknown", convention, body, camera_frame, "config default")
