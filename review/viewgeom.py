"""Geometry the viewer needs between frames, the browser's frustums and its camera.

Frames and units: the viewer draws the site frame shifted by a constant offset (`SceneOrigin`: scene =
site - origin, same axes, metres) so the browser's float32/float16 buffers keep their precision; every value
shown to an inspector or stored is converted back to the site frame here. Cameras are OpenCV (x right,
y down, z forward); pixels are OpenCV (the centre of the top-left pixel at (0, 0)); viser quaternions
are wxyz.

The frustum geometry mirrors viser 1.1.1's client (CameraFrustumVariants.tsx): the image plane of a frustum
with vertical field of view `fov`, aspect `a` and scale `s` lies at camera z = s / k with half-height
s * tan(fov / 2) / k and half-width a times that, where k = cbrt(a * tan²(fov / 2) / 3) normalises the
frustum's volume. The thumbnail spans that rectangle, its top row at camera -y.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial.transform import Rotation

from aerial_common.frames import xyzw_to_wxyz
from aerial_common.run.frames import FrameRecord

F64 = NDArray[np.float64]


@dataclass(frozen=True)
class SceneOrigin:
    """The constant shift between the site frame and what the browser draws (scene = site - origin_m)."""

    origin_m: tuple[float, float, float]

    @staticmethod
    def near(points_m: ArrayLike) -> SceneOrigin:
        """An origin at the centre of the points' bounding box on the ground, rounded to whole metres (so
        scene coordinates stay readable)."""
        p = np.asarray(points_m, dtype=float).reshape(-1, 3)
        p = p[np.all(np.isfinite(p), axis=1)]
        if p.size == 0:
            return SceneOrigin((0.0, 0.0, 0.0))
        c = 0.5 * (p.min(axis=0) + p.max(axis=0))
        return SceneOrigin((float(np.round(c[0])), float(np.round(c[1])), 0.0))

    @property
    def vec(self) -> F64:
        return np.asarray(self.origin_m, dtype=float)

    def to_scene(self, site_m: ArrayLike) -> F64:
        return np.asarray(site_m, dtype=float) - self.vec

    def to_site(self, scene_m: ArrayLike) -> F64:
        return np.asarray(scene_m, dtype=float) + self.vec


def fov_aspect(frame: FrameRecord) -> tuple[float, float]:
    """(vertical field of view in radians, width / height) of a frame; 60° when it has no calibration."""
    aspect = frame.width / frame.height
    if frame.K is None:
        return math.radians(60.0), aspect
    return 2.0 * math.atan2(0.5 * frame.height, float(frame.K[1, 1])), aspect


def pose_wxyz_position(world_from_cam: F64, origin: SceneOrigin) -> tuple[F64, F64]:
    """A 4x4 site-frame pose as viser wants it: (wxyz, scene position)."""
    q_xyzw = Rotation.from_matrix(world_from_cam[:3, :3]).as_quat()
    return xyzw_to_wxyz(q_xyzw), origin.to_scene(world_from_cam[:3, 3])


@dataclass(frozen=True)
class ImagePlane:
    """A frustum's image rectangle in its camera frame (see the module docstring)."""

    z: float
    half_w: float
    half_h: float

    @staticmethod
    def of(fov_rad: float, aspect: float, scale: float) -> ImagePlane:
        t = math.tan(0.5 * fov_rad)
        k = (aspect * t * t / 3.0) ** (1.0 / 3.0)
        return ImagePlane(z=scale / k, half_w=scale * aspect * t / k, half_h=scale * t / k)


def ray_hits_image(
    world_from_cam: F64,
    plane: ImagePlane,
    origin_m: ArrayLike,
    direction: ArrayLike,
    width_px: int,
    height_px: int,
) -> tuple[float, float, float] | None:
    """Where a ray (site frame) crosses a frustum's image: (u_px, v_px, distance along the ray) in the
    frame's own pixels, or None when it misses the rectangle or meets it from behind the origin."""
    R = world_from_cam[:3, :3]
    o = R.T @ (np.asarray(origin_m, dtype=float) - world_from_cam[:3, 3])
    d = R.T @ np.asarray(direction, dtype=float)
    if abs(d[2]) < 1e-12:
        return None
    s = (plane.z - o[2]) / d[2]
    if s <= 0.0:
        return None
    p = o + s * d
    xn = 0.5 * (p[0] / plane.half_w + 1.0)
    yn = 0.5 * (p[1] / plane.half_h + 1.0)
    if not (0.0 <= xn <= 1.0 and 0.0 <= yn <= 1.0):
        return None
    return xn * width_px - 0.5, yn * height_px - 0.5, float(s * np.linalg.norm(direction))


def rays_hit_planes(world_from_cams: F64, planes: F64, origin_m: ArrayLike, direction: ArrayLike) -> F64:
    """Vectorised `ray_hits_image` distance for many frustums: `world_from_cams` (N, 4, 4), `planes` (N, 3)
    of (z, half_w, half_h); returns (N,) distances along the ray, +inf where it misses."""
    R = world_from_cams[:, :3, :3]
    rel = np.asarray(origin_m, dtype=float)[None, :] - world_from_cams[:, :3, 3]
    o = np.einsum("nji,nj->ni", R, rel)
    d = np.einsum("nji,j->ni", R, np.asarray(direction, dtype=float))
    with np.errstate(divide="ignore", invalid="ignore"):
        s = (planes[:, 0] - o[:, 2]) / d[:, 2]
        p = o + s[:, None] * d
        ok = (
            (s > 0.0) & (np.abs(p[:, 0]) <= planes[:, 1]) & (np.abs(p[:, 1]) <= planes[:, 2]) & np.isfinite(s)
        )
    return np.where(ok, s * float(np.linalg.norm(direction)), np.inf)


@dataclass(frozen=True)
class ViewAngles:
    """A camera's orientation in the site frame, as an inspector reads it (degrees)."""

    heading_deg: float  # of the optical axis, counter-clockwise from site +x
    elevation_deg: float  # of the optical axis above the horizontal (negative: looking down)
    roll_deg: float  # of the image's x axis out of the horizontal plane
    q_wxyz: tuple[float, float, float, float]  # site_from_cam


def view_angles(world_from_cam: F64) -> ViewAngles:
    R = world_from_cam[:3, :3]
    axis = R[:, 2]
    heading = math.degrees(math.atan2(axis[1], axis[0]))
    elevation = math.degrees(math.asin(float(np.clip(axis[2], -1.0, 1.0))))
    roll = math.degrees(math.asin(float(np.clip(R[2, 0], -1.0, 1.0))))
    q = xyzw_to_wxyz(Rotation.from_matrix(R).as_quat())
    return ViewAngles(heading, elevation, roll, (float(q[0]), float(q[1]), float(q[2]), float(q[3])))


def severity_rgb(severity: int) -> tuple[int, int, int]:
    """Marker colour: 1 green through 5 red."""
    table = {1: (46, 160, 67), 2: (160, 200, 40), 3: (240, 190, 20), 4: (240, 120, 20), 5: (215, 30, 30)}
    return table.get(int(severity), (128, 128, 128))
