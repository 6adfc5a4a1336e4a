"""The inspection camera: pinhole + radial distortion (OpenCV model), mounted on the body, rendering
frames of a `Scene` by ray casting, with exposure, vignetting, motion blur, sensor noise and JPEG.

Defaults follow the paper's PlayStation Eye (forward-facing, 640×480 at 20 fps; its wide lens setting,
75° diagonal field of view → 49.4° vertical, fx = fy ≈ 521 px). The field of view is given as the
vertical FOV (square pixels) unless fx/fy are set explicitly. Distortion is off by default (k1 = k2 = 0)
and can be switched on for calibration-aware pipelines.

Conventions: camera frame OpenCV (x right, y down, z forward); pixel (0, 0)'s centre is at (0, 0)
(COLMAP puts it at (0.5, 0.5): convert at the pycolmap seam). `depth_m` is z-depth (along the optical
axis), inf where nothing is hit. The extrinsic is `aerial_common.frames.body_from_cam(tilt, t)` with body
FLU. Image colours are sRGB uint8 RGB; the sensor model works in linear units (gamma 2.0 approximation).

Rendering: camera rays are computed once (the distorted pixel grid undistorted with
`cv2.undistortPoints`, iterated to convergence), rotated per pose and cast with open3d (single-threaded
by default); texture sampling, shading and sensor effects are vectorised numpy/cv2 in float32 (see
scene.py). Sensor model, in order: exposure gain × vignetting, motion blur, shot + read noise (luminance
plus half-resolution chroma, as after demosaicing), clipping, gamma, 8-bit quantisation; JPEG on request.
Motion blur averages homography-warped copies of the sharp frame over the exposure (a rotating camera
sees a homography K Rᵀ K⁻¹ of the mid-exposure image): exact for pure rotation including roll, ignoring
translation and distortion during the exposure.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial.transform import Rotation

from aerial_common.config import spec
from aerial_common.frames import RigidTransform, body_from_cam
from flightsim.world.scene import Scene, StageTimer

__all__ = ["Camera", "CameraConfig", "RenderResult", "StageTimer", "decode_jpeg"]

F32 = NDArray[np.float32]


@dataclass(frozen=True)
class CameraConfig:
    width: int = spec(640, lo=16, hi=8192)
    height: int = spec(480, lo=16, hi=8192)
    vfov_deg: float = spec(49.4, lo=5.0, hi=150.0, doc="vertical field of view; fx = fy from it unless set")
    fx_px: float | None = spec(None, lo=1.0, hi=1e5, doc="explicit focal length (overrides vfov_deg)")
    fy_px: float | None = spec(None, lo=1.0, hi=1e5)
    cx_px: float | None = spec(None, lo=-1e4, hi=1e4, doc="principal point; None = image centre (W−1)/2")
    cy_px: float | None = spec(None, lo=-1e4, hi=1e4)
    k1: float = spec(0.0, lo=-1.0, hi=1.0, doc="OpenCV radial distortion")
    k2: float = spec(0.0, lo=-1.0, hi=1.0)
    fps: float = spec(20.0, lo=0.1, hi=240.0)
    tilt_down_deg: float = spec(0.0, lo=-90.0, hi=90.0, doc="camera pitched down from the body x axis")
    mount_translation_m: tuple[float, float, float] = spec(
        (0.10, 0.0, -0.03), lo=-2.0, hi=2.0, doc="body FLU"
    )
    exposure_gain: float = spec(0.8, lo=0.01, hi=100.0, doc="linear scene radiance → sensor full scale")
    vignetting: float = spec(0.15, lo=0.0, hi=0.9, doc="relative light loss at the image corners")
    read_noise: float = spec(0.003, lo=0.0, hi=0.2, doc="σ in linear full-scale units")
    shot_noise: float = spec(0.012, lo=0.0, hi=0.2, doc="σ at full scale; σ² ∝ signal")
    motion_blur: bool = spec(True)
    exposure_time_s: float = spec(0.008, lo=0.0, hi=1.0)
    max_blur_samples: int = spec(24, lo=2, hi=256)
    jpeg_quality: int = spec(90, lo=1, hi=100)
    max_range_m: float = spec(2000.0, lo=0.1, hi=1e6, doc="hits beyond are background")

    def validate(self) -> None:
        if self.exposure_time_s * self.fps > 1.0:
            raise ValueError("exposure_time_s must not exceed the frame period 1/fps")


@dataclass(frozen=True)
class RenderResult:
    image_rgb: NDArray[np.uint8]  # (H, W, 3) sRGB
    depth_m: F32  # (H, W) z-depth, inf where background
    part_id: NDArray[np.int16]  # (H, W) scene part per pixel, NO_HIT (-1) for background


class Camera:
    """Intrinsics, extrinsic and the frame renderer of one camera."""

    def __init__(self, cfg: CameraConfig) -> None:
        self.config = cfg
        w, h = cfg.width, cfg.height
        f_v = 0.5 * h / math.tan(math.radians(cfg.vfov_deg) / 2)
        fx = cfg.fx_px if cfg.fx_px is not None else f_v
        fy = cfg.fy_px if cfg.fy_px is not None else (cfg.fx_px if cfg.fx_px is not None else f_v)
        cx = cfg.cx_px if cfg.cx_px is not None else (w - 1) / 2.0
        cy = cfg.cy_px if cfg.cy_px is not None else (h - 1) / 2.0
        self.K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
        self.dist = np.array([cfg.k1, cfg.k2, 0.0, 0.0, 0.0])
        self.body_from_cam: RigidTransform = body_from_cam(
            math.radians(cfg.tilt_down_deg), cfg.mount_translation_m
        )

        uu, vv = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
        pix = np.stack([uu.ravel(), vv.ravel()], axis=1).reshape(-1, 1, 2)
        if np.any(self.dist):
            # OpenCV's default is a fixed 5 iterations: iterate to convergence instead.
            crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)
            xy = cv2.undistortPoints(pix, self.K, self.dist, None, None, None, crit).reshape(-1, 2)
        else:
            xy = (pix.reshape(-1, 2) - self.K[:2, 2]) / np.array([fx, fy])
        dirs = np.column_stack([xy, np.ones(len(xy))])
        dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
        self._dirs_cam = dirs.astype(np.float32)  # (H·W, 3) unit rays, row-major pixels
        # Beyond this normalised radius the polynomial model may fold back into the image.
        self._r2_max = float((xy**2).sum(axis=1).max()) * 1.1
        self.pixel_angle_rad = 1.0 / math.sqrt(fx * fy)
        r2 = ((uu - cx) / fx) ** 2 + ((vv - cy) / fy) ** 2
        vig = 1.0 - cfg.vignetting * r2 / r2.max()
        self._gain_map = (cfg.exposure_gain * vig).astype(np.float32)[..., None]

    @property
    def width(self) -> int:
        return self.config.width

    @property
    def height(self) -> int:
        return self.config.height

    def world_from_cam(self, world_from_body: RigidTransform) -> RigidTransform:
        return world_from_body @ self.body_from_cam

    def ray_directions_cam(self) -> F32:
        """Unit ray direction of every pixel centre, camera frame, (H, W, 3)."""
        return self._dirs_cam.reshape(self.height, self.width, 3)

    def project(
        self, points_world: ArrayLike, world_from_cam: RigidTransform
    ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.bool_]]:
        """Pixel coordinates (N, 2), z-depth (N,) and visibility in the image (N,) of site points.
        Occlusion is not tested (cast a ray for that)."""
        p = np.atleast_2d(np.asarray(points_world, dtype=float))
        pc = world_from_cam.inverse().apply(p)
        z = pc[:, 2]
        front = z > 1e-6
        uv = np.full((len(p), 2), np.nan)
        if front.any():
            pts = pc[front]
            img, _ = cv2.projectPoints(pts.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), self.K, self.dist)
            uv[front] = img.reshape(-1, 2)
        r2 = np.where(front, (pc[:, 0] ** 2 + pc[:, 1] ** 2) / np.maximum(z, 1e-6) ** 2, np.inf)
        valid = (
            front
            & (r2 <= self._r2_max)
            & (uv[:, 0] >= -0.5)
            & (uv[:, 0] < self.width - 0.5)
            & (uv[:, 1] >= -0.5)
            & (uv[:, 1] < self.height - 0.5)
            & (np.linalg.norm(pc, axis=1) <= self.config.max_range_m)
        )
        return uv, z, valid

    def render(
        self,
        scene: Scene,
        world_from_cam: RigidTransform,
        omega_body_radps: ArrayLike | None = None,
        rng: np.random.Generator | None = None,
        timer: StageTimer | None = None,
    ) -> RenderResult:
        """Render one frame. `omega_body_radps` (body rates, FLU) drives motion blur; `rng` the sensor
        noise (None: no noise, deterministic)."""
        cfg = self.config
        tm = timer if timer is not None else StageTimer()
        h, w = cfg.height, cfg.width
        radiance, t, part = scene.shade(
            world_from_cam.translation,
            world_from_cam.rotation.as_matrix(),
            self._dirs_cam,
            self.pixel_angle_rad,
            cfg.max_range_m,
            tm,
        )
        with tm("shading"):
            depth = t * self._dirs_cam[:, 2]  # along-ray distance → z-depth
        with tm("sensor"):
            img = radiance.reshape(h, w, 3)
            img *= self._gain_map
            if cfg.motion_blur and omega_body_radps is not None:
                img = self._motion_blur(img, np.asarray(omega_body_radps, dtype=float))
            if rng is not None and (cfg.read_noise > 0 or cfg.shot_noise > 0):
                img += self._noise(img, rng)
            np.clip(img, 0.0, 1.0, out=img)
            np.sqrt(img, out=img)  # linear → sRGB (gamma 2.0)
            image = cv2.convertScaleAbs(img, alpha=255.0)
        return RenderResult(image, depth.reshape(h, w), part.reshape(h, w))

    def _noise(self, img: F32, rng: np.random.Generator) -> F32:
        """Shot + read noise, σ² = read² + shot²·signal, in linear units. Demosaicing correlates a colour
        sensor's noise: a full-resolution luminance part plus a half-resolution chroma part (unit
        variance per channel), which also halves the Gaussian draws."""
        cfg = self.config
        h, w = img.shape[:2]
        lum = rng.standard_normal((h, w, 1), dtype=np.float32)
        chroma = rng.standard_normal(((h + 1) // 2, (w + 1) // 2, 3), dtype=np.float32)
        chroma = cv2.resize(chroma, ((w + 1) // 2 * 2, (h + 1) // 2 * 2), interpolation=cv2.INTER_NEAREST)[
            :h, :w
        ]
        noise = chroma
        noise *= np.float32(0.6)
        noise += np.float32(0.8) * lum
        sigma = np.maximum(img, 0.0)
        sigma *= np.float32(cfg.shot_noise**2)
        sigma += np.float32(cfg.read_noise**2)
        np.sqrt(sigma, out=sigma)
        noise *= sigma
        return noise

    def blur_length_px(self, omega_body_radps: ArrayLike) -> float:
        """Largest image motion over the exposure (pixels) for a body angular rate, over the image."""
        omega_cam = self.body_from_cam.rotation.inv().apply(np.asarray(omega_body_radps, dtype=float))
        hmat = self._rotation_homography(omega_cam, self.config.exposure_time_s)
        corners = np.array(
            [
                [0, 0],
                [self.width - 1, 0],
                [0, self.height - 1],
                [self.width - 1, self.height - 1],
                [self.K[0, 2], self.K[1, 2]],
            ],
            dtype=np.float64,
        )
        moved = cv2.perspectiveTransform(corners.reshape(-1, 1, 2), hmat).reshape(-1, 2)
        return float(np.max(np.linalg.norm(moved - corners, axis=1)))

    def _rotation_homography(self, omega_cam: NDArray[np.float64], dt: float) -> NDArray[np.float64]:
        # A static direction d seen from a camera rotated by R = exp(ω dt) appears at Rᵀ d.
        r = Rotation.from_rotvec(omega_cam * dt).as_matrix()
        return self.K @ r.T @ np.linalg.inv(self.K)

    def _motion_blur(self, img: F32, omega_body: NDArray[np.float64]) -> F32:
        cfg = self.config
        length = self.blur_length_px(omega_body)
        if length < 0.5:
            return img
        omega_cam = self.body_from_cam.rotation.inv().apply(omega_body)
        n = int(min(cfg.max_blur_samples, max(2, math.ceil(length) + 1)))
        acc = np.zeros_like(img)
        size = (self.width, self.height)
        for tau in (np.arange(n) + 0.5) / n - 0.5:
            hmat = self._rotation_homography(omega_cam, tau * cfg.exposure_time_s)
            acc += cv2.warpPerspective(
                img, hmat, size, flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE
            )
        acc *= np.float32(1.0 / n)
        return acc

    def encode_jpeg(self, image_rgb: NDArray[np.uint8]) -> bytes:
        ok, buf = cv2.imencode(
            ".jpg",
            cv2.cvtColor(image_rgb, cv2.COLOR_RGB2BGR),
            [cv2.IMWRITE_JPEG_QUALITY, self.config.jpeg_quality],
        )
        if not ok:
            raise RuntimeError("JPEG encoding failed")
        return buf.tobytes()


def decode_jpeg(data: bytes) -> NDArray[np.uint8]:
    """RGB uint8 image from JPEG bytes."""
    img = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_COLOR)
    if img is None:
        raise ValueError("not a decodable JPEG")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
