"""Synthetic image sets with known cameras for the recon tests and benches (a test fixture, not the
project's renderer).

The scene sits in the site frame (z up, metres): a textured tower-like cylinder standing at site
xy (13.0, 1.5), a textured box beside it, a textured ground plane at z = 0 and a distant textured
ring (trees / buildings) so that every view has texture. Albedo comes from periodic multi-scale
(1/f) noise textures looked up with bilinear interpolation (cv2.remap) at the ray hit, so images
are view-independent, like a matte surface. Rays are cast with open3d's RaycastingScene through
OpenCV pixel centres (pixel (u, v) has its centre at integer u, v), so a point projects with the K
given here in the OpenCV convention. Cameras follow a helix around the tower looking at its axis.

`render_dataset` writes PNG images and returns FrameRecords with true and noisy (prior) poses.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from aerial_common.frames import look_at
from aerial_common.run.frames import FrameRecord, image_name

TOWER_XY_M = (13.0, 1.5)
F64 = NDArray[np.float64]


def noise_texture(rng: np.random.Generator, height: int, width: int, beta: float = 2.0) -> NDArray[np.uint8]:
    """Periodic RGB noise with a 1/f^beta power spectrum (band-limited below Nyquist), uint8."""
    white = rng.standard_normal((height, width, 3))
    fy = np.fft.fftfreq(height)[:, None]
    fx = np.fft.fftfreq(width)[None, :]
    f = np.hypot(fx, fy)
    f[0, 0] = 1.0
    # The Gaussian roll-off keeps texel-scale aliasing out of the rendered images.
    gain = f ** (-beta / 2.0) * np.exp(-((f / 0.3) ** 2))
    gain[0, 0] = 0.0
    tex = np.real(np.fft.ifft2(np.fft.fft2(white, axes=(0, 1)) * gain[..., None], axes=(0, 1)))
    # Mix channels so colours are correlated (natural-looking) but not grey.
    mix = np.array([[0.8, 0.15, 0.05], [0.3, 0.6, 0.1], [0.1, 0.3, 0.6]])
    tex = tex @ mix.T
    lo, hi = np.percentile(tex, [1.0, 99.0])
    return np.clip((tex - lo) / (hi - lo) * 235.0 + 10.0, 0, 255).astype(np.uint8)


def _lookup(tex: NDArray[np.uint8], u_px: F64, v_px: F64) -> F64:
    """Bilinear, wrapping texture lookup at fractional texel coordinates; returns (N, 3) floats."""
    n = u_px.size
    cols = 1024  # cv2.remap wants maps under 32767 rows: lay the samples out as a 2-D grid
    rows = -(-n // cols)
    mx = np.zeros(rows * cols, np.float32)
    my = np.zeros(rows * cols, np.float32)
    mx[:n] = np.mod(u_px, tex.shape[1])
    my[:n] = np.mod(v_px, tex.shape[0])
    out = cv2.remap(
        tex, mx.reshape(rows, cols), my.reshape(rows, cols), cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP
    )
    return out.reshape(-1, 3)[:n].astype(np.float64)


@dataclass
class SyntheticScene:
    """Tower, box, ground and backdrop with their textures. Build with `make_scene`."""

    tower_radius_m: float
    tower_height_m: float
    backdrop_radius_m: float
    backdrop_height_m: float
    box_min_m: F64
    box_max_m: F64
    textures: dict[str, NDArray[np.uint8]]
    texel_m: dict[str, float]
    tower_contrast: float
    _raycaster: object = field(repr=False)
    _ids: dict[int, str] = field(repr=False)

    def render(
        self, world_from_cam: F64, K: F64, width: int, height: int, supersample: int = 2
    ) -> NDArray[np.uint8]:
        """RGB uint8 image seen by an OpenCV camera `world_from_cam` (4x4) with intrinsics K."""
        import open3d as o3d

        s = supersample
        # Sub-pixel sample offsets around the OpenCV pixel centre (integer coordinates).
        offs = (np.arange(s) + 0.5) / s - 0.5
        us = (np.arange(width)[:, None] + offs[None, :]).ravel()
        vs = (np.arange(height)[:, None] + offs[None, :]).ravel()
        uu, vv = np.meshgrid(us, vs)
        pix = np.stack([uu.ravel(), vv.ravel(), np.ones(uu.size)], axis=0)
        dirs_cam = np.linalg.solve(K, pix)
        dirs_w = (world_from_cam[:3, :3] @ dirs_cam).T
        origin = np.broadcast_to(world_from_cam[:3, 3], dirs_w.shape)
        rays = o3d.core.Tensor(np.hstack([origin, dirs_w]).astype(np.float32))
        hit = self._raycaster.cast_rays(rays)
        t = hit["t_hit"].numpy().astype(np.float64)
        gid = hit["geometry_ids"].numpy()
        colour = np.empty((t.size, 3))
        colour[:] = (235.0, 222.0, 200.0)  # featureless sky
        pts = origin + dirs_w * np.where(np.isfinite(t), t, 0.0)[:, None]
        for geometry_id, name in self._ids.items():
            m = gid == geometry_id
            if not np.any(m):
                continue
            colour[m] = self._albedo(name, pts[m])
        img = colour.reshape(height * s, width * s, 3)
        if s > 1:
            img = img.reshape(height, s, width, s, 3).mean(axis=(1, 3))
        return np.clip(img + 0.5, 0, 255).astype(np.uint8)

    def _albedo(self, name: str, p: F64) -> F64:
        tex, texel = self.textures[name], self.texel_m[name]
        cx, cy = TOWER_XY_M
        if name in ("tower", "backdrop"):
            radius = self.tower_radius_m if name == "tower" else self.backdrop_radius_m
            arc_m = np.arctan2(p[:, 1] - cy, p[:, 0] - cx) * radius
            rgb = _lookup(tex, arc_m / texel, p[:, 2] / texel)
            if name == "tower":
                # A white tower with faint texture mimics the paper's low-texture surface.
                rgb = 235.0 + self.tower_contrast * (rgb - rgb.mean(axis=1, keepdims=True).mean())
            return rgb
        if name == "box":
            # Tri-planar lookup: pick the face's two tangent coordinates from the dominant axis.
            c = 0.5 * (self.box_min_m + self.box_max_m)
            half = 0.5 * (self.box_max_m - self.box_min_m)
            axis = np.argmax(np.abs(p - c) / half, axis=1)
            u = np.where(axis == 0, p[:, 1], p[:, 0]) + 7.0 * axis
            v = np.where(axis == 2, p[:, 1], p[:, 2])
            return _lookup(tex, u / texel, v / texel)
        return _lookup(tex, p[:, 0] / texel, p[:, 1] / texel)  # ground


def _open_cylinder(cx: float, cy: float, radius_m: float, height_m: float, n: int):  # noqa: ANN202 - open3d
    """A cylinder wall without caps (a cap of the backdrop would cover the ground)."""
    import open3d as o3d

    a = np.linspace(0.0, 2.0 * np.pi, n, endpoint=False)
    ring = np.column_stack([cx + radius_m * np.cos(a), cy + radius_m * np.sin(a)])
    verts = np.vstack([np.column_stack([ring, np.zeros(n)]), np.column_stack([ring, np.full(n, height_m)])])
    i = np.arange(n)
    j = (i + 1) % n
    tris = np.vstack([np.column_stack([i, j, i + n]), np.column_stack([j, j + n, i + n])])
    mesh = o3d.geometry.TriangleMesh()
    mesh.vertices = o3d.utility.Vector3dVector(verts)
    mesh.triangles = o3d.utility.Vector3iVector(tris)
    return mesh


def make_scene(
    rng: np.random.Generator,
    tower_radius_m: float = 1.2,
    tower_height_m: float = 8.0,
    backdrop_radius_m: float = 22.0,
    tower_contrast: float = 1.0,
) -> SyntheticScene:
    """Build the meshes and textures. `tower_contrast` 1 keeps the tower fully textured; ~0.03 gives
    an almost white tower (low texture)."""
    import open3d as o3d

    cx, cy = TOWER_XY_M
    backdrop_h = 12.0
    texel = {"tower": 0.01, "box": 0.01, "ground": 0.03, "backdrop": 0.05}
    sizes = {
        "tower": (round(tower_height_m / texel["tower"]), round(2 * np.pi * tower_radius_m / texel["tower"])),
        "box": (512, 1024),
        "ground": (1024, 1024),
        "backdrop": (
            round(backdrop_h / texel["backdrop"]),
            round(2 * np.pi * backdrop_radius_m / texel["backdrop"]),
        ),
    }
    textures = {name: noise_texture(rng, h, w) for name, (h, w) in sizes.items()}

    tower = o3d.geometry.TriangleMesh.create_cylinder(
        radius=tower_radius_m, height=tower_height_m, resolution=96
    )
    tower.translate((cx, cy, tower_height_m / 2.0))
    box_min = np.array([cx + 2.2, cy - 2.6, 0.0])
    box_max = box_min + np.array([1.4, 1.2, 1.1])
    box = o3d.geometry.TriangleMesh.create_box(*(box_max - box_min))
    box.translate(box_min)
    ground = o3d.geometry.TriangleMesh()
    r = 2.0 * backdrop_radius_m
    ground.vertices = o3d.utility.Vector3dVector(
        np.array([[cx - r, cy - r, 0], [cx + r, cy - r, 0], [cx + r, cy + r, 0], [cx - r, cy + r, 0]], float)
    )
    ground.triangles = o3d.utility.Vector3iVector(np.array([[0, 1, 2], [0, 2, 3]]))
    backdrop = _open_cylinder(cx, cy, backdrop_radius_m, backdrop_h, 180)

    raycaster = o3d.t.geometry.RaycastingScene()
    ids = {}
    for name, mesh in (("tower", tower), ("box", box), ("ground", ground), ("backdrop", backdrop)):
        ids[raycaster.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))] = name
    return SyntheticScene(
        tower_radius_m=tower_radius_m,
        tower_height_m=tower_height_m,
        backdrop_radius_m=backdrop_radius_m,
        backdrop_height_m=backdrop_h,
        box_min_m=box_min,
        box_max_m=box_max,
        textures=textures,
        texel_m=texel,
        tower_contrast=tower_contrast,
        _raycaster=raycaster,
        _ids=ids,
    )


def pinhole_K(width: int, height: int, hfov_deg: float = 65.0) -> F64:
    """OpenCV intrinsics (pixel centres at integer coordinates) for a given horizontal field of view."""
    f = 0.5 * width / np.tan(np.radians(hfov_deg) / 2.0)
    return np.array([[f, 0.0, (width - 1) / 2.0], [0.0, f, (height - 1) / 2.0], [0.0, 0.0, 1.0]])


def helix_poses(
    n: int,
    radius_m: float = 6.0,
    z0_m: float = 1.6,
    z1_m: float = 4.0,
    turns: float = 1.0,
    phase_rad: float = 0.0,
    look_down_m: float = 0.8,
) -> list[F64]:
    """`world_from_cam` (4x4) on a helix around the tower axis, each looking at the axis slightly below
    the camera height (so the ground shows in the lower part of the image)."""
    cx, cy = TOWER_XY_M
    out = []
    for i in range(n):
        s = i / max(n - 1, 1)
        a = phase_rad + 2.0 * np.pi * turns * s
        z = z0_m + (z1_m - z0_m) * s
        eye = np.array([cx + radius_m * np.cos(a), cy + radius_m * np.sin(a), z])
        out.append(look_at(eye, (cx, cy, z - look_down_m)).matrix())
    return out


def perturb_pose(
    world_from_cam: F64, rng: np.random.Generator, sigma_pos_m: float, sigma_rot_deg: float
) -> F64:
    """A noisy copy of a pose (isotropic Gaussian position and rotation-vector noise)."""
    from scipy.spatial.transform import Rotation

    out = world_from_cam.copy()
    out[:3, 3] += rng.normal(0.0, sigma_pos_m, 3)
    dr = Rotation.from_rotvec(np.radians(rng.normal(0.0, sigma_rot_deg, 3)))
    out[:3, :3] = dr.as_matrix() @ world_from_cam[:3, :3]
    return out


@dataclass(frozen=True)
class SyntheticDataset:
    image_dir: Path
    frames: list[FrameRecord]
    world_from_cam_true: dict[str, F64]
    K: F64


def render_dataset(
    out_dir: Path,
    rng: np.random.Generator,
    n: int = 24,
    width: int = 320,
    height: int = 240,
    prior_sigma_m: float = 0.3,
    prior_sigma_deg: float = 2.0,
    agents: int = 1,
    turns: float = 1.0,
    supersample: int = 2,
    scene: SyntheticScene | None = None,
    poses: list[F64] | None = None,
) -> SyntheticDataset:
    """Render `n` frames along a helix (split into `agents` consecutive legs, each its own agent) into
    `out_dir/<agent>/<index>.png`; priors are the true poses plus Gaussian noise."""
    scene = scene or make_scene(rng)
    K = pinhole_K(width, height)
    poses = poses if poses is not None else helix_poses(n, turns=turns)
    per_agent = int(np.ceil(len(poses) / agents))
    frames, truth = [], {}
    for i, world_from_cam in enumerate(poses):
        agent = f"agent{i // per_agent + 1}"
        frame_id = f"{agent}/{i:06d}"
        record = FrameRecord(
            frame_id=frame_id,
            agent=agent,
            t_s=0.5 * i,
            image_path=f"{frame_id}.png",
            width=width,
            height=height,
            K=K,
            dist=np.zeros(4),
            world_from_cam_prior=perturb_pose(world_from_cam, rng, prior_sigma_m, prior_sigma_deg),
            position_cov_prior=np.eye(3) * prior_sigma_m**2,
        )
        path = out_dir / image_name(record)
        path.parent.mkdir(parents=True, exist_ok=True)
        rgb = scene.render(world_from_cam, K, width, height, supersample=supersample)
        cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
        frames.append(record)
        truth[frame_id] = world_from_cam
    return SyntheticDataset(image_dir=out_dir, frames=frames, world_from_cam_true=truth, K=K)
