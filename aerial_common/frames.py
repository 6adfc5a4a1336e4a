"""Frames, rotations and rigid transforms, one convention for the whole project.

- Site frame: origin at UWB anchor A1, x/y horizontal, z up, metres (ENU-like; +x heading is set by the
  optional georeference).
- Body frame: FLU (x forward, y left, z up), as in ROS REP 103.
- Camera frame: OpenCV (x right, y down, z forward).
- Transforms are named `a_from_b`: `p_a = a_from_b.apply(p_b)`.
- Quaternions say their order in the name: scipy, pycolmap and Foxglove fields are xyzw; viser is wxyz.

Built on scipy's `Rotation`; nothing here re-implements what it does.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial.transform import Rotation

__all__ = [
    "Rotation",
    "RigidTransform",
    "xyzw_to_wxyz",
    "wxyz_to_xyzw",
    "skew",
    "yaw_of",
    "rot_z",
    "rpy_from_rotation",
    "rotation_from_rpy",
    "wrap_angle",
    "look_at",
    "CAM_FROM_BODY_FORWARD",
    "body_from_cam",
]

F64 = NDArray[np.float64]


def xyzw_to_wxyz(q: ArrayLike) -> F64:
    q = np.asarray(q, dtype=float)
    return np.concatenate([q[..., 3:4], q[..., 0:3]], axis=-1)


def wxyz_to_xyzw(q: ArrayLike) -> F64:
    q = np.asarray(q, dtype=float)
    return np.concatenate([q[..., 1:4], q[..., 0:1]], axis=-1)


def skew(v: ArrayLike) -> F64:
    x, y, z = np.asarray(v, dtype=float)
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def wrap_angle(a: ArrayLike) -> F64 | float:
    """Wrap angle(s) to [-pi, pi). A Python float stays a float (same arithmetic, no array round trip:
    the controllers call this every step)."""
    if isinstance(a, float):
        return (a + math.pi) % (2.0 * math.pi) - math.pi
    return (np.asarray(a) + np.pi) % (2.0 * np.pi) - np.pi


def rot_z(yaw_rad: float) -> F64:
    c, s = np.cos(yaw_rad), np.sin(yaw_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def yaw_of(world_from_body: F64) -> float:
    """Heading of the body x axis in the site frame (ZYX yaw), radians."""
    return float(np.arctan2(world_from_body[1, 0], world_from_body[0, 0]))


def rpy_from_rotation(world_from_body: F64) -> F64:
    """Roll, pitch, yaw (intrinsic ZYX: R = Rz(yaw) Ry(pitch) Rx(roll)), radians."""
    yaw, pitch, roll = Rotation.from_matrix(world_from_body).as_euler("ZYX")
    return np.array([roll, pitch, yaw])


def rotation_from_rpy(roll: float, pitch: float, yaw: float) -> F64:
    return Rotation.from_euler("ZYX", [yaw, pitch, roll]).as_matrix()


@dataclass(frozen=True)
class RigidTransform:
    """A rigid transform `a_from_b`: p_a = rotation @ p_b + translation."""

    rotation: Rotation
    translation: F64

    @staticmethod
    def identity() -> RigidTransform:
        return RigidTransform(Rotation.identity(), np.zeros(3))

    @staticmethod
    def from_matrix(m: ArrayLike) -> RigidTransform:
        m = np.asarray(m, dtype=float)
        return RigidTransform(Rotation.from_matrix(m[:3, :3]), m[:3, 3].copy())

    @staticmethod
    def from_quat_xyzw(q_xyzw: ArrayLike, t: ArrayLike) -> RigidTransform:
        return RigidTransform(Rotation.from_quat(q_xyzw), np.asarray(t, dtype=float).copy())

    def matrix(self) -> F64:
        m = np.eye(4)
        m[:3, :3] = self.rotation.as_matrix()
        m[:3, 3] = self.translation
        return m

    def inverse(self) -> RigidTransform:
        r_inv = self.rotation.inv()
        return RigidTransform(r_inv, -r_inv.apply(self.translation))

    def __matmul__(self, other: RigidTransform) -> RigidTransform:
        return RigidTransform(
            self.rotation * other.rotation, self.rotation.apply(other.translation) + self.translation
        )

    def apply(self, points: ArrayLike) -> F64:
        return self.rotation.apply(np.asarray(points, dtype=float)) + self.translation

    @property
    def quat_xyzw(self) -> F64:
        return self.rotation.as_quat()

    @property
    def quat_wxyz(self) -> F64:
        return xyzw_to_wxyz(self.rotation.as_quat())


# A camera looking along the body's +x (forward): cam z = body x, cam x = -body y, cam y = -body z.
CAM_FROM_BODY_FORWARD = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])


def body_from_cam(tilt_down_rad: float = 0.0, translation_m: ArrayLike = (0.0, 0.0, 0.0)) -> RigidTransform:
    """Extrinsic of a forward camera pitched down by `tilt_down_rad` (positive looks down), mounted at
    `translation_m` in the body frame."""
    # Pitching the camera down is a positive rotation about body y in FLU.
    body_from_cam_fwd = CAM_FROM_BODY_FORWARD.T
    r = Rotation.from_euler("y", tilt_down_rad).as_matrix() @ body_from_cam_fwd
    return RigidTransform(Rotation.from_matrix(r), np.asarray(translation_m, dtype=float))


def look_at(eye: ArrayLike, target: ArrayLike, up: ArrayLike = (0.0, 0.0, 1.0)) -> RigidTransform:
    """`world_from_cam` for an OpenCV camera at `eye` looking at `target` with image-up close to `up`."""
    eye = np.asarray(eye, dtype=float)
    z = np.asarray(target, dtype=float) - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, np.asarray(up, dtype=float))
    if np.linalg.norm(x) < 1e-9:
        x = np.cross(z, np.array([1.0, 0.0, 0.0]))
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return RigidTransform(Rotation.from_matrix(np.column_stack([x, y, z])), eye)
