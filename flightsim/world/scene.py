"""The renderable site: the turbine, a ground plane, the UWB anchor posts and a far background (sky,
tree line, far fields), with the per-part surface parameterisations the textures live in.

Built once (`build_scene`): every face of one combined mesh (a single open3d RaycastingScene geometry,
geometry id 0) carries a part id (`face_part`: the structure's PART_* plus PART_GROUND, PART_POST);
materials are baked into texture atlases over each part's parameterisation, with the defects painted in
at their true positions:
- tower: cylindrical (θ, z) — columns θ ∈ [0, 2π) around the axis, rows z from the top down;
- foundation: (θ, profile s) — s = z up the side, then h + (R − r) inwards across the top;
- blade k: (around-section arc length, span) — the section angle φ of the elliptic profile mapped to
  normalised arc length (trailing edge u = 0, leading edge u = 0.5), span fraction s root → tip;
- nacelle, hub, posts: a tiled panel texture by dominant-axis planar projection, × a per-face tint;
- ground: planar (x, y) tiled grass and gravel detail, blended by a low-frequency site map;
- far background: an (azimuth, elevation) map, shifted with camera height for the tree line's parallax.
Per frame (`Scene.shade`: `cast`, then per-part (u, v), normals and mip-mapped `cv2.remap` look-ups,
then Lambert shading with sun-shadow rays, and `background_linear` for the misses) nothing procedural
runs: no noise is evaluated per pixel.

Frames and units: site frame (z up), metres; radiance/albedo in linear units where named `_linear`
(sRGB is approximated as gamma 2.0: linear = srgb², cheap and close enough for a synthetic sensor).
"""

from __future__ import annotations

import math
import time
from collections import defaultdict
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass

import cv2
import numpy as np
import trimesh
from numpy.typing import NDArray

from aerial_common.config import spec
from flightsim.world import appearance as ap
from flightsim.world.defects import Defect, blade_frame, decal
from flightsim.world.structure import (
    PART_BLADE,
    PART_FOUNDATION,
    PART_HUB,
    PART_NACELLE,
    PART_NAMES,
    PART_TOWER,
    Structure,
)

F32 = NDArray[np.float32]

PART_GROUND = 10
PART_POST = 11
SCENE_PART_NAMES = {**PART_NAMES, PART_GROUND: "ground", PART_POST: "post"}
# Mip selection: footprint = t·α / cos^p (p = 1 would be the long axis: blurry at grazing angles).
_LOD_COS_EXPONENT = 0.75
NO_HIT = -1  # part id of a ray that hits nothing (sky / background)

PAPER_ANCHORS_M = ((0.0, 0.0, 0.0), (26.1, 0.0, 0.0), (6.6, 24.8, 0.0), (19.5, 18.2, 0.0), (14.6, -21.7, 0.0))


@dataclass(frozen=True)
class SceneConfig:
    preset: str = spec("white", choices=ap.PRESETS, doc="'white' (honest) or 'textured' (SfM experiments)")
    ground_size_m: float = spec(
        2000.0,
        lo=50.0,
        hi=10000.0,
        doc="side of the square ground, centred on the tower; the tree line stands at its edge",
    )
    anchors_m: tuple[tuple[float, float, float], ...] = spec(
        PAPER_ANCHORS_M, doc="UWB anchor posts, site frame"
    )
    post_height_m: float = spec(1.5, lo=0.0, hi=10.0)
    sun_azimuth_deg: float = spec(150.0, lo=-360.0, hi=360.0, doc="direction to the sun, CCW from +x")
    sun_elevation_deg: float = spec(35.0, lo=1.0, hi=90.0)
    sun_irradiance: float = spec(
        1.0, lo=0.0, hi=10.0, doc="relative to a white Lambertian at normal incidence"
    )
    ambient: float = spec(0.35, lo=0.0, hi=5.0, doc="sky light on an up-facing surface")
    cast_shadows: bool = spec(True, doc="one occlusion ray per sunlit pixel")
    tower_atlas_px: tuple[int, int] = spec((8192, 2048), lo=64, hi=16384, doc="rows (z) × columns (θ)")
    blade_atlas_px: tuple[int, int] = spec(
        (4096, 1024), lo=64, hi=16384, doc="rows (span) × columns (section)"
    )
    ground_texel_m: float = spec(0.01, lo=0.002, hi=0.1, doc="grass/gravel detail tile resolution")
    ground_tile_px: int = spec(1024, lo=64, hi=4096)
    raycast_threads: int = spec(1, lo=0, hi=256, doc="open3d ray-cast threads; 0 = all cores")

    def validate(self) -> None:
        for name in ("tower_atlas_px", "blade_atlas_px"):
            rows, cols = getattr(self, name)
            if cols & (cols - 1):
                raise ValueError(f"{name}: the column count must be a power of two (the atlas wraps)")


@dataclass(frozen=True)
class Hits:
    """First hits of a batch of rays (only the rays that hit within range), struct-of-arrays, sorted by
    part so that each part's hits are one contiguous slice (`parts[pid]`): per-part work is on views."""

    index: NDArray[np.int64]  # which rays hit
    t: F32  # distance along the (unit) ray direction, metres
    prim: NDArray[np.int64]  # face of `Scene.mesh`
    part: NDArray[np.int16]
    x: F32  # hit point, site frame
    y: F32
    z: F32
    dx: F32  # unit ray direction, site frame
    dy: F32
    dz: F32
    rays: F32  # (N, 6) all rays cast: origin, direction
    parts: dict[int, slice]  # part id → its slice of the arrays above


@dataclass(frozen=True)
class _Surface:
    albedo: NDArray[np.uint8]  # (M, 3) sRGB
    normals: tuple[F32, F32, F32]  # unit, outward
    tinted: list[slice]  # hits whose albedo is multiplied by the face tint


class StageTimer:
    """Accumulates wall time per named stage (bench/ reads `seconds`)."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = defaultdict(float)

    @contextmanager
    def __call__(self, name: str) -> Iterator[None]:
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.seconds[name] += time.perf_counter() - t0


_NULL_TIMER = StageTimer()


class Scene:
    """Renderable site: geometry (open3d), part ids, parameterisations and baked textures."""

    def __init__(
        self,
        structure: Structure,
        cfg: SceneConfig,
        rng: np.random.Generator,
        defects: Sequence[Defect] = (),
    ) -> None:
        import open3d as o3d

        self.structure = structure
        self.config = cfg
        self.defects = tuple(defects)
        self.look = ap.LOOKS[cfg.preset]
        sc = structure.config
        self._axis_xy = structure.axis_xy_m.astype(np.float32)
        self._tower_h = float(sc.tower_height_m)
        self._r_base = 0.5 * sc.base_diameter_m
        self._r_top = 0.5 * sc.top_diameter_m
        self._found_h = float(sc.foundation_height_m)
        self._found_r = 0.5 * float(sc.foundation_diameter_m)

        mesh, face_part, face_tint = _site_mesh(structure, cfg)
        self.mesh = mesh
        self.face_part = face_part
        self._face_tint_linear = (face_tint**2).astype(np.float32)
        self._face_normals = np.asarray(mesh.face_normals, dtype=np.float32)
        self._srgb_to_linear = ((np.arange(256, dtype=np.float32) / 255.0) ** 2).astype(np.float32)
        self.raycaster = o3d.t.geometry.RaycastingScene(nthreads=cfg.raycast_threads)
        self.raycaster.add_triangles(
            o3d.core.Tensor(np.asarray(mesh.vertices, dtype=np.float32)),
            o3d.core.Tensor(np.asarray(mesh.faces, dtype=np.uint32)),
        )

        # Blades: frames and the arc-length table of the elliptic section (same ratio along the span).
        self._blade_frames = [blade_frame(structure, k) for k in range(3)]
        phi = np.linspace(-np.pi, np.pi, 4097)
        ds = np.sqrt(np.sin(phi) ** 2 + (sc.thickness_ratio * np.cos(phi)) ** 2)
        arc = np.concatenate([[0.0], np.cumsum(0.5 * (ds[1:] + ds[:-1]) * np.diff(phi))])
        self._unit_perimeter = float(arc[-1])  # perimeter of the section with unit semi-chord
        self._phi_table = phi.astype(np.float32)
        self._arc_table = (arc / arc[-1]).astype(np.float32)

        self._bake_textures(rng)

    # ------------------------------------------------------------------ build
    def _bake_textures(self, rng: np.random.Generator) -> None:
        cfg, sc, look = self.config, self.structure.config, self.look
        rows, cols = cfg.tower_atlas_px
        mean_circ = math.pi * (self._r_base + self._r_top)
        tower_img = ap.paint_tower(
            (rows, cols),
            self._tower_h,
            mean_circ,
            2 * math.pi * self._r_base,
            self._found_h,
            look,
            rng,
            door_theta_rad=-math.pi / 2,
        )
        blade_rows, blade_cols = cfg.blade_atlas_px
        mean_chord = 0.5 * (sc.root_chord_m + sc.tip_chord_m)
        blade_imgs = [
            ap.paint_blade(
                (blade_rows, blade_cols),
                sc.blade_length_m,
                0.5 * mean_chord * self._unit_perimeter,
                look,
                rng,
                label=f"B{k + 1}-{int(rng.integers(1000, 9999))}",
            )
            for k in range(3)
        ]
        for d in self.defects:
            if d.part_id == PART_TOWER:
                self._paint_defect(tower_img, d)
            elif d.part_id >= PART_BLADE:
                self._paint_defect(blade_imgs[d.part_id - PART_BLADE], d)
        self.tower_tex = ap.Texture(tower_img, texel_m=self._tower_h / rows, wrap_x=True)
        self.blade_tex = [
            ap.Texture(img, texel_m=sc.blade_length_m / blade_rows, wrap_x=True) for img in blade_imgs
        ]

        found_cols = 2048
        found_texel = 2 * math.pi * max(self._found_r, 0.1) / found_cols
        found_rows = max(8, int(math.ceil((self._found_h + self._found_r) / found_texel)))
        self.foundation_tex = ap.Texture(
            ap.paint_concrete((found_rows, found_cols), found_texel, rng, wrap_x=True),
            found_texel,
            wrap_x=True,
        )
        panel_texel = 0.01
        self.panel_tex = ap.Texture(ap.paint_panel_tile(512, panel_texel, look, rng), panel_texel, wrap=True)
        gt = cfg.ground_texel_m
        self.grass_tex = ap.Texture(ap.paint_grass(cfg.ground_tile_px, gt, rng), gt, wrap=True)
        self.gravel_tex = ap.Texture(ap.paint_gravel(cfg.ground_tile_px, gt, rng), gt, wrap=True)
        # Two site maps: near (pad, track, metre-scale variation; 12 cm texels) and far (tens of metres).
        near_m = min(cfg.ground_size_m, 240.0)
        self.ground_near_tex = ap.Texture(
            ap.paint_ground_variation(2048, near_m, self._found_r + 5.0, rng, feature_m=10.0), near_m / 2048
        )
        self.ground_far_tex = ap.Texture(
            ap.paint_ground_variation(2048, cfg.ground_size_m, None, rng, feature_m=40.0),
            cfg.ground_size_m / 2048,
        )
        self.sky = ap.Texture(ap.paint_sky((1024, 4096), rng), 1.0, wrap_x=True)

    def _paint_defect(self, atlas: NDArray[np.uint8], d: Defect) -> None:
        """Warp the defect's metric decal into `atlas` around the texel of its position."""
        p = np.asarray(d.position_m, dtype=np.float64)
        x0, y0, e1, e2, su, sv = self._surface_frame(d.part_id, p)
        g = np.array([0.0, 0.0, -1.0])
        down = np.array([g @ e1, g @ e2])
        down = down / np.linalg.norm(down) if np.linalg.norm(down) > 1e-3 else np.array([0.0, 1.0])
        px_m = float(np.clip(0.5 / max(su, sv), 0.0005, 0.002))
        rgb, alpha = decal(d, px_m, (float(down[0]), float(down[1])))
        # Box-filter-like prefilter: the decal is finer than the atlas.
        sx, sy = 0.45 / (px_m * su), 0.45 / (px_m * sv)
        if max(sx, sy) > 0.5:
            rgb = cv2.GaussianBlur(rgb, (0, 0), sigmaX=max(sx, 0.3), sigmaY=max(sy, 0.3))
            alpha = cv2.GaussianBlur(alpha, (0, 0), sigmaX=max(sx, 0.3), sigmaY=max(sy, 0.3))
        n = (alpha.shape[0] - 1) / 2.0
        half_u, half_v = n * px_m * su + 2, n * px_m * sv + 2
        c0, c1 = int(math.floor(x0 - half_u)), int(math.ceil(x0 + half_u)) + 1
        r0, r1 = max(0, int(math.floor(y0 - half_v))), min(atlas.shape[0], int(math.ceil(y0 + half_v)) + 1)
        if r1 <= r0:
            return
        # Affine decal px → ROI texel: x = x0 + (i − n)·px_m·su − c0.
        m = np.array(
            [[px_m * su, 0.0, x0 - n * px_m * su - c0], [0.0, px_m * sv, y0 - n * px_m * sv - r0]],
            dtype=np.float64,
        )
        size = (c1 - c0, r1 - r0)
        w_rgb = cv2.warpAffine(rgb, m, size, flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
        w_a = cv2.warpAffine(alpha, m, size, flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)[
            ..., None
        ]
        cols = np.arange(c0, c1) % atlas.shape[1]  # the atlas wraps around the part
        roi = atlas[r0:r1][:, cols].astype(np.float32)
        out = roi * (1.0 - w_a) + w_rgb * 255.0 * w_a
        atlas[r0:r1, cols] = np.clip(out + 0.5, 0, 255).astype(np.uint8)

    def _surface_frame(self, part: int, p: NDArray[np.float64]):
        """Atlas texel (x, y) of surface point `p`, world tangents e1 (atlas +x), e2 (atlas +y) and
        texels per metre along them."""
        if part == PART_TOWER:
            rows, cols = self.config.tower_atlas_px
            dx, dy = p[0] - self._axis_xy[0], p[1] - self._axis_xy[1]
            theta = math.atan2(dy, dx) % (2 * math.pi)
            x = theta / (2 * math.pi) * cols - 0.5
            y = (self._tower_h - p[2]) / self._tower_h * rows - 0.5
            r = float(self.structure.tower_radius_at(p[2]))
            e1 = np.array([-math.sin(theta), math.cos(theta), 0.0])
            e2 = np.array([0.0, 0.0, -1.0])
            return x, y, e1, e2, cols / (2 * math.pi * r), rows / self._tower_h
        if part >= PART_BLADE:
            k = part - PART_BLADE
            sc = self.structure.config
            rows, cols = self.config.blade_atlas_px
            q = p.astype(np.float32)[:, None]
            xs, ys, s, phi, *_ = self._blade_map(k, q[0], q[1], q[2])
            rot, _ = self._blade_frames[k]
            pitch = np.deg2rad(sc.blade_pitch_deg)
            c_dir = np.array([math.sin(pitch), math.cos(pitch), 0.0])
            t_dir = np.array([-math.cos(pitch), math.sin(pitch), 0.0])
            ph = float(phi[0])
            e1 = rot @ (-math.sin(ph) * c_dir + sc.thickness_ratio * math.cos(ph) * t_dir)
            e1 /= np.linalg.norm(e1)
            e2 = rot @ np.array([0.0, 0.0, -1.0])
            chord = sc.root_chord_m + (sc.tip_chord_m - sc.root_chord_m) * float(np.clip(s[0], 0, 1))
            perimeter = 0.5 * chord * self._unit_perimeter
            return float(xs[0]), float(ys[0]), e1, e2, cols / perimeter, rows / sc.blade_length_m
        raise ValueError(f"defects are painted on the tower and blades only, not part {part}")

    # ------------------------------------------------------------------ per frame
    def shade(
        self,
        origin_m: NDArray[np.float64],
        world_from_cam_rot: NDArray[np.float64],
        dirs_cam: F32,
        pixel_angle_rad: float,
        max_range_m: float,
        timer: StageTimer | None = None,
    ) -> tuple[F32, F32, NDArray[np.int16]]:
        """Linear radiance (N, 3), ray distance t (N,) (inf: background) and part id (N,) for the rays
        of a camera at `origin_m` with unit directions `dirs_cam` (N, 3, camera frame) rotated into the
        site frame by `world_from_cam_rot`."""
        tm = timer or _NULL_TIMER
        n = dirs_cam.shape[0]
        with tm("raycast"):
            hits = self.cast(origin_m, world_from_cam_rot, dirs_cam, max_range_m)
        with tm("texture"):
            surf = self._surface(hits, pixel_angle_rad)
        with tm("shading"):
            radiance = np.empty((n, 3), dtype=np.float32)
            radiance[hits.index] = self._lit(hits, surf)
            miss = np.ones(n, dtype=bool)
            miss[hits.index] = False
            miss_idx = np.flatnonzero(miss)
            radiance[miss_idx] = self.background_linear(hits.rays[miss_idx, 3:], float(origin_m[2]))
            t = np.full(n, np.inf, dtype=np.float32)
            t[hits.index] = hits.t
            part = np.full(n, NO_HIT, dtype=np.int16)
            part[hits.index] = hits.part
        return radiance, t, part

    def cast(
        self,
        origin_m: NDArray[np.float64],
        world_from_cam_rot: NDArray[np.float64],
        dirs_cam: F32,
        max_range_m: float = np.inf,
    ) -> Hits:
        """First hits (within `max_range_m`) of rays from one origin; directions are given in a local
        frame (`dirs_cam`, unit, (N, 3)) and rotated into the site frame by `world_from_cam_rot`."""
        import open3d as o3d

        # One cv2.transform writes the whole (N, 6) ray buffer: origin (constant) and rotated direction.
        m = np.zeros((6, 4), dtype=np.float32)
        m[:3, 3] = origin_m
        m[3:, :3] = world_from_cam_rot
        rays = cv2.transform(dirs_cam.reshape(-1, 1, 3), m).reshape(-1, 6)
        res = self.raycaster.cast_rays(o3d.core.Tensor.from_numpy(rays), nthreads=self.config.raycast_threads)
        t = res["t_hit"].numpy()
        index = np.flatnonzero(t <= max_range_m)
        prim = res["primitive_ids"].numpy()[index].astype(np.int64)
        part = self.face_part[prim]
        order = np.argsort(part, kind="stable")  # radix sort of int16: ~1 ms
        index, prim, part = index[order], prim[order], part[order]
        counts = np.bincount(part - part.min(), minlength=1) if part.size else np.zeros(0, np.int64)
        bounds = np.concatenate([[0], np.cumsum(counts)])
        first = int(part.min()) if part.size else 0
        slices = {
            first + i: slice(int(bounds[i]), int(bounds[i + 1])) for i in range(len(counts)) if counts[i]
        }
        th = t[index]
        d = rays[index, 3:]
        dx, dy, dz = d[:, 0].copy(), d[:, 1].copy(), d[:, 2].copy()
        o = np.asarray(origin_m, dtype=np.float32)
        return Hits(
            index, th, prim, part, dx * th + o[0], dy * th + o[1], dz * th + o[2], dx, dy, dz, rays, slices
        )

    def _surface(self, hits: Hits, pixel_angle_rad: float) -> _Surface:
        """Shading normals and sRGB albedo (uint8) of every hit, part by part: first the (u, v), texel
        size and normal of each part's parameterisation, then the mip-mapped texture look-ups."""
        m = hits.index.shape[0]
        u = np.empty(m, dtype=np.float32)
        v = np.empty(m, dtype=np.float32)
        texel = np.empty(m, dtype=np.float32)
        nx = np.empty(m, dtype=np.float32)
        ny = np.empty(m, dtype=np.float32)
        nz = np.empty(m, dtype=np.float32)
        x, y, z, prim = hits.x, hits.y, hits.z, hits.prim
        groups: list[tuple[slice, ap.Texture | None]] = []
        tinted: list[slice] = []
        for pid, sl in hits.parts.items():
            if pid == PART_TOWER:
                u[sl], v[sl], texel[sl], nx[sl], ny[sl], nz[sl] = self._tower_map(
                    x[sl], y[sl], z[sl], prim[sl]
                )
                groups.append((sl, self.tower_tex))
            elif pid == PART_FOUNDATION:
                u[sl], v[sl], nx[sl], ny[sl], nz[sl] = self._foundation_map(x[sl], y[sl], z[sl], prim[sl])
                texel[sl] = self.foundation_tex.texel_m
                groups.append((sl, self.foundation_tex))
            elif PART_BLADE <= pid < PART_BLADE + 3:
                k = pid - PART_BLADE
                u[sl], v[sl], s, _, nx[sl], ny[sl], nz[sl] = self._blade_map(k, x[sl], y[sl], z[sl])
                texel[sl] = self._blade_texel(s)
                groups.append((sl, self.blade_tex[k]))
            elif pid == PART_GROUND:
                nx[sl], ny[sl], nz[sl] = 0.0, 0.0, 1.0
                texel[sl] = self.config.ground_texel_m
                groups.append((sl, None))
            elif pid in (PART_NACELLE, PART_HUB, PART_POST):  # tiled panel texture × face tint
                fn = self._face_normals[prim[sl]]
                nx[sl], ny[sl], nz[sl] = fn[:, 0], fn[:, 1], fn[:, 2]
                if pid == PART_HUB:  # a sphere: analytic normal instead of its facets
                    c = self.structure.hub_centre_m.astype(np.float32)
                    hx, hy, hz = x[sl] - c[0], y[sl] - c[1], z[sl] - c[2]
                    inv = np.float32(1.0) / np.sqrt(hx * hx + hy * hy + hz * hz)
                    nx[sl], ny[sl], nz[sl] = hx * inv, hy * inv, hz * inv
                u[sl], v[sl] = _planar_projection(x[sl], y[sl], z[sl], fn, self.panel_tex.texel_m)
                texel[sl] = self.panel_tex.texel_m
                groups.append((sl, self.panel_tex))
                tinted.append(sl)
            else:
                raise ValueError(f"no material for part {pid}")

        cos_inc = np.abs(nx * hits.dx + ny * hits.dy + nz * hits.dz)
        np.maximum(cos_inc, np.float32(0.02), out=cos_inc)
        # Footprint in texels, between the short (t·α) and long (t·α/cos) axes of the pixel's footprint.
        lod = hits.t * np.float32(pixel_angle_rad)
        lod /= cos_inc ** np.float32(_LOD_COS_EXPONENT)
        lod /= texel
        albedo = np.empty((m, 3), dtype=np.uint8)
        for sl, tex in groups:
            if tex is None:
                albedo[sl] = self._ground_albedo(x[sl], y[sl], lod[sl])
            else:
                albedo[sl] = tex.sample(u[sl], v[sl], lod[sl])
        return _Surface(albedo, (nx, ny, nz), tinted)

    def _lit(self, hits: Hits, surf: _Surface) -> F32:
        """Linear radiance (M, 3) = linear albedo × (sun · max(0, n·s) · visibility + ambient sky)."""
        cfg = self.config
        s = self.sun_direction.astype(np.float32)
        nx, ny, nz = surf.normals
        ndl = nx * s[0] + ny * s[1] + nz * s[2]
        np.maximum(ndl, 0.0, out=ndl)
        if cfg.cast_shadows:
            lit = np.flatnonzero(ndl > 0)
            if lit.size:
                import open3d as o3d

                eps = np.float32(0.01)  # off the surface, against self-shadowing at grazing sun
                rays = np.empty((lit.size, 6), dtype=np.float32)
                rays[:, 0] = hits.x[lit] + nx[lit] * eps
                rays[:, 1] = hits.y[lit] + ny[lit] * eps
                rays[:, 2] = hits.z[lit] + nz[lit] * eps
                rays[:, 3:] = s
                occ = self.raycaster.test_occlusions(
                    o3d.core.Tensor.from_numpy(rays), tnear=0.005, nthreads=cfg.raycast_threads
                ).numpy()
                ndl[lit[occ]] = 0.0
        e = ndl * np.float32(cfg.sun_irradiance)
        e += np.float32(0.6 * cfg.ambient) + np.float32(0.4 * cfg.ambient) * nz
        out = cv2.LUT(surf.albedo.reshape(-1, 1, 3), self._srgb_to_linear).reshape(-1, 3)
        for sl in surf.tinted:
            out[sl] *= self._face_tint_linear[hits.prim[sl]]
        out *= e[:, None]
        return out

    def background_linear(self, dirs: F32, camera_z_m: float) -> F32:
        """Linear radiance (K, 3) of the far background along unit directions (site frame)."""
        h, w = self.sky.shape
        az = np.arctan2(dirs[:, 1], dirs[:, 0])
        el = np.arcsin(np.clip(dirs[:, 2], -1.0, 1.0))
        # The tree line stands at the ground's edge: it sinks below the horizon as the camera climbs.
        el += np.float32(math.atan2(camera_z_m - 2.0, 0.5 * self.config.ground_size_m))
        x = (az + np.float32(math.pi)) * np.float32(w / (2 * math.pi)) - np.float32(0.5)
        el_span = math.radians(ap.SKY_EL_MAX_DEG - ap.SKY_EL_MIN_DEG)
        y = (np.float32(math.radians(ap.SKY_EL_MAX_DEG)) - el) * np.float32(h / el_span) - np.float32(0.5)
        out = self.sky.sample(x.astype(np.float32), y.astype(np.float32)).astype(np.float32)
        out *= np.float32(1.0 / 255.0)
        np.square(out, out=out)
        return out

    @property
    def sun_direction(self) -> NDArray[np.float64]:
        az, el = np.deg2rad(self.config.sun_azimuth_deg), np.deg2rad(self.config.sun_elevation_deg)
        return np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])

    # ------------------------------------------------------------------ parameterisations
    def _tower_map(self, x: F32, y: F32, z: F32, prim: NDArray[np.int64]):
        """Atlas (u, v), texel size (m) and outward normal of tower points."""
        rows, cols = self.config.tower_atlas_px
        dx = x - self._axis_xy[0]
        dy = y - self._axis_xy[1]
        theta = np.arctan2(dy, dx)
        u = theta * np.float32(cols / (2 * math.pi))
        u[u < 0] += np.float32(cols)
        u -= np.float32(0.5)
        v = (np.float32(self._tower_h) - z) * np.float32(rows / self._tower_h) - np.float32(0.5)
        f = np.clip(z * np.float32(1.0 / self._tower_h), 0.0, 1.0)
        r = np.float32(self._r_base) + np.float32(self._r_top - self._r_base) * f
        texel = np.sqrt(r * np.float32(2 * math.pi / cols * self._tower_h / rows))
        # Cone normal: radial, tilted up by the taper; the top cap faces up.
        slope = np.float32((self._r_base - self._r_top) / self._tower_h)
        inv_r = np.float32(1.0) / np.maximum(np.sqrt(dx * dx + dy * dy), np.float32(1e-6))
        k = np.float32(1.0 / math.sqrt(1.0 + float(slope) ** 2))
        nx, ny = dx * inv_r * k, dy * inv_r * k
        nz = np.full_like(nx, slope * k)
        cap = self._face_normals[prim, 2] > 0.7
        if cap.any():
            nx[cap], ny[cap], nz[cap] = 0.0, 0.0, 1.0
        return u, v, texel, nx, ny, nz

    def _foundation_map(self, x: F32, y: F32, z: F32, prim: NDArray[np.int64]):
        cols = self.foundation_tex.shape[1]
        dx = x - self._axis_xy[0]
        dy = y - self._axis_xy[1]
        theta = np.arctan2(dy, dx)
        u = theta * np.float32(cols / (2 * math.pi))
        u[u < 0] += np.float32(cols)
        u -= np.float32(0.5)
        r = np.sqrt(dx * dx + dy * dy)
        top = self._face_normals[prim, 2] > 0.7
        s = np.where(top, np.float32(self._found_h + self._found_r) - r, z)
        v = (s / np.float32(self.foundation_tex.texel_m) - np.float32(0.5)).astype(np.float32)
        inv_r = np.float32(1.0) / np.maximum(r, np.float32(1e-6))
        nx = np.where(top, np.float32(0.0), dx * inv_r)
        ny = np.where(top, np.float32(0.0), dy * inv_r)
        nz = top.astype(np.float32)
        return u, v, nx, ny, nz

    def _blade_map(self, k: int, x: F32, y: F32, z: F32):
        """Atlas (u, v), span fraction s, section angle φ and outward normal of points on blade k."""
        sc = self.structure.config
        rows, cols = self.config.blade_atlas_px
        rot, t = self._blade_frames[k]
        rot = rot.astype(np.float32)
        t = t.astype(np.float32)
        px, py, pz = x - t[0], y - t[1], z - t[2]
        lx = px * rot[0, 0] + py * rot[1, 0] + pz * rot[2, 0]  # local = rotᵀ (p − t)
        ly = px * rot[0, 1] + py * rot[1, 1] + pz * rot[2, 1]
        lz = px * rot[0, 2] + py * rot[1, 2] + pz * rot[2, 2]
        s = (-lz - np.float32(0.8 * sc.hub_radius_m)) * np.float32(1.0 / sc.blade_length_m)
        pitch = math.radians(sc.blade_pitch_deg)
        cx, cy = np.float32(math.sin(pitch)), np.float32(math.cos(pitch))
        a = lx * cx + ly * cy
        b = -lx * cy + ly * cx
        tr = np.float32(sc.thickness_ratio)
        phi = np.arctan2(b / tr, a)
        uu = np.interp(phi, self._phi_table, self._arc_table).astype(np.float32)
        u = uu * np.float32(cols) - np.float32(0.5)
        v = (np.clip(s, 0.0, 1.0) * np.float32(rows) - np.float32(0.5)).astype(np.float32)
        # Ellipse normal ∝ (a / A², b / B²) with B = t·A; then local (chord, thickness) → world.
        na, nb = a, b / (tr * tr)
        inv = np.float32(1.0) / np.maximum(np.sqrt(na * na + nb * nb), np.float32(1e-9))
        na *= inv
        nb *= inv
        nlx = na * cx - nb * cy
        nly = na * cy + nb * cx
        nx = rot[0, 0] * nlx + rot[0, 1] * nly
        ny = rot[1, 0] * nlx + rot[1, 1] * nly
        nz = rot[2, 0] * nlx + rot[2, 1] * nly
        return u, v, s, phi, nx, ny, nz

    def _blade_texel(self, s: F32) -> F32:
        sc = self.structure.config
        rows, cols = self.config.blade_atlas_px
        chord = np.float32(sc.root_chord_m) + np.float32(sc.tip_chord_m - sc.root_chord_m) * np.clip(
            s, 0.0, 1.0
        )
        texel_u = chord * np.float32(0.5 * self._unit_perimeter / cols)
        return np.sqrt(texel_u * np.float32(sc.blade_length_m / rows))

    def _site_map(self, tex: ap.Texture, x: F32, y: F32) -> NDArray[np.uint8]:
        """Sample a map centred on the tower axis spanning tex.shape × tex.texel_m metres."""
        half = np.float32(0.5 * tex.shape[1] * tex.texel_m)
        inv = np.float32(1.0 / tex.texel_m)
        return tex.sample(
            (x - self._axis_xy[0] + half) * inv - 0.5, (y - self._axis_xy[1] + half) * inv - 0.5
        )

    def _ground_albedo(self, x: F32, y: F32, lod: F32) -> NDArray[np.uint8]:
        """sRGB albedo of ground points; `lod` is the pixel footprint in detail-tile texels."""
        inv_gt = np.float32(1.0 / self.config.ground_texel_m)
        u = x * inv_gt
        v = y * inv_gt
        grass = self.grass_tex.sample(u, v, lod)
        gravel = self.gravel_tex.sample(u, v, lod)
        near = self._site_map(self.ground_near_tex, x, y)
        far = self._site_map(self.ground_far_tex, x, y)
        # Maps: R brightness ×128, G gravel weight ×255, B hue ×128 + 128 (appearance.paint_ground_variation).
        w = near[:, 1:2].astype(np.float32) * np.float32(1.0 / 255.0)
        out = grass.astype(np.float32)
        out += (gravel.astype(np.float32) - out) * w
        bright = near[:, 0].astype(np.float32) * far[:, 0].astype(np.float32)
        out *= (bright * np.float32(1.0 / 128.0**2))[:, None]
        hue = (near[:, 2].astype(np.float32) + far[:, 2].astype(np.float32)) * np.float32(1.0 / 128.0) - 2.0
        out[:, 0] *= np.float32(1.0) + np.float32(0.25) * hue * (np.float32(1.0) - w[:, 0])
        return cv2.convertScaleAbs(out).reshape(-1, 3) if out.size else out.astype(np.uint8)


def build_scene(
    structure: Structure, cfg: SceneConfig, rng: np.random.Generator, defects: Sequence[Defect] = ()
) -> Scene:
    """Build the renderable scene once (textures baked, defects painted in)."""
    return Scene(structure, cfg, rng, defects)


# ------------------------------------------------------------------ geometry helpers
def _site_mesh(structure: Structure, cfg: SceneConfig) -> tuple[trimesh.Trimesh, NDArray[np.int16], F32]:
    """Structure + ground + anchor posts as one mesh, with a part id and an sRGB tint per face."""
    meshes = [structure.mesh]
    parts = [structure.face_part.astype(np.int16)]
    white = np.array([0.93, 0.93, 0.925], dtype=np.float32)
    tints = [np.tile(white, (len(structure.mesh.faces), 1))]
    half = 0.5 * cfg.ground_size_m
    cx, cy = structure.axis_xy_m
    ground = trimesh.Trimesh(
        vertices=[
            [cx - half, cy - half, 0.0],
            [cx + half, cy - half, 0.0],
            [cx + half, cy + half, 0.0],
            [cx - half, cy + half, 0.0],
        ],
        faces=[[0, 1, 2], [0, 2, 3]],
        process=False,
    )
    meshes.append(ground)
    parts.append(np.full(2, PART_GROUND, dtype=np.int16))
    tints.append(np.ones((2, 3), dtype=np.float32))
    if cfg.post_height_m > 0:
        pole_rgb = np.array([0.45, 0.45, 0.47], dtype=np.float32)
        box_rgb = np.array([0.95, 0.50, 0.12], dtype=np.float32)
        for ax, ay, az in cfg.anchors_m:
            pole = trimesh.creation.box(extents=[0.06, 0.06, cfg.post_height_m])
            pole.apply_translation([ax, ay, az + 0.5 * cfg.post_height_m])
            box = trimesh.creation.box(extents=[0.14, 0.09, 0.2])
            box.apply_translation([ax, ay, az + cfg.post_height_m + 0.1])
            for m, rgb in ((pole, pole_rgb), (box, box_rgb)):
                meshes.append(m)
                parts.append(np.full(len(m.faces), PART_POST, dtype=np.int16))
                tints.append(np.tile(rgb, (len(m.faces), 1)))
    mesh = trimesh.util.concatenate(meshes)
    return mesh, np.concatenate(parts), np.concatenate(tints).astype(np.float32)


def _planar_projection(x: F32, y: F32, z: F32, n: F32, texel_m: float) -> tuple[F32, F32]:
    """Texel coordinates by projecting on the plane of the normal's dominant axis."""
    a = np.abs(n)
    inv = np.float32(1.0 / texel_m)
    u = np.where(a[:, 0] >= np.maximum(a[:, 1], a[:, 2]), y, x) * inv
    v = np.where(a[:, 2] >= np.maximum(a[:, 0], a[:, 1]), y, z) * inv
    return u.astype(np.float32), v.astype(np.float32)
