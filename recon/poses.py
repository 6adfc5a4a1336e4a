"""Pose tracks and static transforms read from a log: interpolation at image stamps and the camera-centre
covariance of a body pose.

Frames: `frame_from_body` as logged (site frame, z up, m); rotations by scipy (Slerp between samples);
covariances 6x6 (position, then rotation about the site axes, per the log contract).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation, Slerp

from aerial_common.frames import skew
from recon import mcap_reader as mr

F64 = NDArray[np.float64]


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
