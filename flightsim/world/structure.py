"""Parametric wind turbine in the site frame (metres, z up), with the paper's dimensions.

Parts: a tapered tower on a concrete foundation, a nacelle box, a hub, and three blades locked in a
"star" (one pointing down). The blades are feathered (pitch 90°): the chord runs along the rotor axis
with the trailing edge towards the tower, as in the paper's blade inspection. Every face carries a part
id (`PART_*`) so the renderer can texture parts and the planner can tell them apart.

The mesh is what the planner slices, what UWB line-of-sight tests are cast against, what frames are
rendered from, and (logged as the approximate structure model) what review falls back on.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np
import trimesh
from numpy.typing import NDArray

from aerial_common.config import spec

PART_FOUNDATION = 0
PART_TOWER = 1
PART_NACELLE = 2
PART_HUB = 3
PART_BLADE = 4  # blades are PART_BLADE + k, k = 0, 1, 2
PART_NAMES = {0: "foundation", 1: "tower", 2: "nacelle", 3: "hub", 4: "blade1", 5: "blade2", 6: "blade3"}


@dataclass(frozen=True)
class StructureConfig:
    base_xy_m: tuple[float, float] = spec((13.0, 1.5), doc="tower axis in the site frame")
    tower_height_m: float = spec(64.0, lo=5.0, hi=200.0)
    base_diameter_m: float = spec(4.5, lo=0.5, hi=20.0)
    top_diameter_m: float = spec(1.5, lo=0.3, hi=20.0)
    foundation_diameter_m: float = spec(6.5, lo=0.0, hi=40.0)
    foundation_height_m: float = spec(0.6, lo=0.0, hi=5.0)
    nacelle_length_m: float = spec(4.0, lo=0.5, hi=20.0)
    nacelle_width_m: float = spec(2.0, lo=0.5, hi=10.0)
    nacelle_height_m: float = spec(2.2, lo=0.5, hi=10.0)
    hub_radius_m: float = spec(0.9, lo=0.1, hi=5.0)
    blade_length_m: float = spec(22.0, lo=1.0, hi=120.0)
    root_chord_m: float = spec(2.0, lo=0.1, hi=10.0)
    tip_chord_m: float = spec(0.2, lo=0.02, hi=5.0)
    thickness_ratio: float = spec(0.22, lo=0.05, hi=0.6, doc="blade thickness / chord")
    rotor_heading_deg: float = spec(0.0, lo=-360.0, hi=360.0, doc="direction the hub faces, CCW from +x")
    rotor_angle_deg: float = spec(0.0, lo=-360.0, hi=360.0, doc="0: one blade points straight down")
    blade_pitch_deg: float = spec(90.0, lo=0.0, hi=90.0, doc="90: feathered, chord along rotor axis")
    radial_segments: int = spec(72, lo=8, hi=512)

    def validate(self) -> None:
        if self.top_diameter_m > self.base_diameter_m:
            raise ValueError("top_diameter_m must not exceed base_diameter_m (the tower tapers upward)")


def _frustum(r0: float, r1: float, z0: float, z1: float, n: int, rings: int, cap: bool) -> trimesh.Trimesh:
    """Open tapered tube (optionally capped on top) around the z axis, `rings` height divisions."""
    theta = np.linspace(0.0, 2 * np.pi, n, endpoint=False)
    zs = np.linspace(z0, z1, rings + 1)
    rs = np.linspace(r0, r1, rings + 1)
    verts = np.concatenate(
        [np.column_stack([r * np.cos(theta), r * np.sin(theta), np.full(n, z)]) for r, z in zip(rs, zs)]
    )
    faces = []
    for k in range(rings):
        a = k * n + np.arange(n)
        b = k * n + (np.arange(n) + 1) % n
        faces.append(np.column_stack([a, b, b + n]))
        faces.append(np.column_stack([a, b + n, a + n]))
    faces = np.concatenate(faces)
    if cap:
        centre = len(verts)
        verts = np.vstack([verts, [0.0, 0.0, z1]])
        top = rings * n + np.arange(n)
        faces = np.vstack([faces, np.column_stack([top, np.roll(top, -1), np.full(n, centre)])])
    return trimesh.Trimesh(verts, faces, process=False)


def _blade(cfg: StructureConfig, n_span: int = 44, n_section: int = 24) -> trimesh.Trimesh:
    """One blade in its local frame: span along -z from the hub centre, chord along x (rotor axis),
    thickness along y. Elliptical sections with chord tapering linearly root → tip."""
    s = np.linspace(0.0, 1.0, n_span + 1)
    r = cfg.hub_radius_m * 0.8 + s * cfg.blade_length_m
    chord = cfg.root_chord_m + (cfg.tip_chord_m - cfg.root_chord_m) * s
    phi = np.linspace(0.0, 2 * np.pi, n_section, endpoint=False)
    pitch = np.deg2rad(cfg.blade_pitch_deg)
    # At pitch 90° the chord lies along x (rotor axis); at 0° along y (in the rotor plane).
    cx, cy = np.sin(pitch), np.cos(pitch)
    verts = []
    for ri, ci in zip(r, chord):
        a = 0.5 * ci * np.cos(phi)  # along chord
        b = 0.5 * ci * cfg.thickness_ratio * np.sin(phi)  # across chord
        verts.append(np.column_stack([a * cx - b * cy, a * cy + b * cx, np.full(n_section, -ri)]))
    verts = np.concatenate(verts)
    faces = []
    for k in range(n_span):
        a = k * n_section + np.arange(n_section)
        b = k * n_section + (np.arange(n_section) + 1) % n_section
        faces.append(np.column_stack([a, b + n_section, b]))
        faces.append(np.column_stack([a, a + n_section, b + n_section]))
    faces = np.concatenate(faces)
    tip = len(verts)
    verts = np.vstack([verts, [0.0, 0.0, -(r[-1] + 0.05)]])
    last = n_span * n_section + np.arange(n_section)
    faces = np.vstack([faces, np.column_stack([last, np.full(n_section, tip), np.roll(last, -1)])])
    return trimesh.Trimesh(verts, faces, process=False)


@dataclass(frozen=True)
class Structure:
    """The turbine mesh (site frame) with a part id per face."""

    mesh: trimesh.Trimesh
    face_part: NDArray[np.int64]
    config: StructureConfig

    @property
    def hub_centre_m(self) -> NDArray[np.float64]:
        return _hub_centre(self.config)

    @property
    def axis_xy_m(self) -> NDArray[np.float64]:
        return np.asarray(self.config.base_xy_m, dtype=float)

    def tower_radius_at(self, z: float | NDArray[np.float64]) -> NDArray[np.float64]:
        c = self.config
        f = np.clip(np.asarray(z, dtype=float) / c.tower_height_m, 0.0, 1.0)
        return 0.5 * (c.base_diameter_m + (c.top_diameter_m - c.base_diameter_m) * f)

    def sample_surface(self, spacing_m: float, rng: np.random.Generator) -> tuple[NDArray, NDArray, NDArray]:
        """Roughly uniform surface samples: points (N,3), unit normals (N,3), part ids (N,)."""
        area = float(self.mesh.area)
        n = max(int(area / spacing_m**2), 100)
        tri = self.mesh.triangles
        face_area = self.mesh.area_faces
        face = rng.choice(len(tri), size=n, p=face_area / face_area.sum())
        u = rng.random((n, 2))
        flip = u.sum(axis=1) > 1.0
        u[flip] = 1.0 - u[flip]
        t = tri[face]
        pts = t[:, 0] + u[:, :1] * (t[:, 1] - t[:, 0]) + u[:, 1:] * (t[:, 2] - t[:, 0])
        return pts, self.mesh.face_normals[face], self.face_part[face]

    @cached_property
    def raycasting_scene(self):  # open3d type, imported lazily
        """open3d RaycastingScene of the mesh (line of sight, rendering, distances)."""
        import open3d as o3d

        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(
            o3d.core.Tensor(np.asarray(self.mesh.vertices, dtype=np.float32)),
            o3d.core.Tensor(np.asarray(self.mesh.faces, dtype=np.uint32)),
        )
        return scene


def _rotor_axis(cfg: StructureConfig) -> NDArray[np.float64]:
    h = np.deg2rad(cfg.rotor_heading_deg)
    return np.array([np.cos(h), np.sin(h), 0.0])


def _hub_centre(cfg: StructureConfig) -> NDArray[np.float64]:
    base = np.array([*cfg.base_xy_m, 0.0])
    z_hub = cfg.tower_height_m + 0.5 * cfg.nacelle_height_m
    return (
        base
        + np.array([0.0, 0.0, z_hub])
        + _rotor_axis(cfg) * (0.5 * cfg.nacelle_length_m + 0.6 * cfg.hub_radius_m)
    )


def build_turbine(cfg: StructureConfig) -> Structure:
    parts: list[tuple[trimesh.Trimesh, int]] = []
    n = cfg.radial_segments
    if cfg.foundation_height_m > 0 and cfg.foundation_diameter_m > 0:
        foundation = _frustum(
            cfg.foundation_diameter_m / 2,
            cfg.foundation_diameter_m / 2,
            0.0,
            cfg.foundation_height_m,
            n,
            1,
            cap=True,
        )
        foundation.apply_translation([*cfg.base_xy_m, 0.0])
        parts.append((foundation, PART_FOUNDATION))
    rings = max(int(cfg.tower_height_m / 2.0), 1)
    tower = _frustum(
        cfg.base_diameter_m / 2, cfg.top_diameter_m / 2, 0.0, cfg.tower_height_m, n, rings, cap=True
    )
    tower.apply_translation([*cfg.base_xy_m, 0.0])
    parts.append((tower, PART_TOWER))
    axis = _rotor_axis(cfg)
    heading = np.arctan2(axis[1], axis[0])
    rz = trimesh.transformations.rotation_matrix(heading, [0, 0, 1])
    nacelle = trimesh.creation.box(extents=[cfg.nacelle_length_m, cfg.nacelle_width_m, cfg.nacelle_height_m])
    nacelle.apply_transform(rz)
    nacelle.apply_translation([*cfg.base_xy_m, cfg.tower_height_m + 0.5 * cfg.nacelle_height_m])
    nacelle.apply_translation(axis * 0.15 * cfg.nacelle_length_m)
    parts.append((nacelle, PART_NACELLE))
    hub_c = _hub_centre(cfg)
    hub = trimesh.creation.icosphere(subdivisions=2, radius=cfg.hub_radius_m)
    hub.apply_translation(hub_c)
    parts.append((hub, PART_HUB))
    blade = _blade(cfg)
    for k in range(3):
        angle = np.deg2rad(cfg.rotor_angle_deg + 120.0 * k)
        spin = trimesh.transformations.rotation_matrix(angle, [1, 0, 0])  # about the rotor axis (local x)
        b = blade.copy()
        b.apply_transform(spin)
        b.apply_transform(rz)
        b.apply_translation(hub_c)
        parts.append((b, PART_BLADE + k))
    mesh = trimesh.util.concatenate([m for m, _ in parts])
    face_part = np.concatenate([np.full(len(m.faces), pid, dtype=np.int64) for m, pid in parts])
    return Structure(mesh=mesh, face_part=face_part, config=cfg)
