"""Injected surface defects with ground truth, and their look (decals painted into the texture atlases).

`inject_defects(structure, cfg, rng)` places defects on the inspected parts of the turbine: exactly on
the mesh surface (a random point of a mesh face), with the face's outward normal, a category, a
severity 1–5 and a size (`extent_m`, the largest dimension of the mark, 5–50 cm by default). Leading-edge
erosion goes on the blades' leading edges (outer span); the other categories anywhere on the tower
(within a height band) or the blades. Defects keep a minimum separation so each is seen on its own.

`decal(defect, px_m, down_xy)` draws a defect's look in its own metric frame (x along the surface's
first tangent, y along the part's long axis; `px_m` metres per decal pixel) as sRGB colour + alpha:
- crack: dark thin branching line (through the defect's position),
- erosion: rough grey/brown patch with pits, elongated along the span,
- corrosion: orange-brown rust with a run-off streak downwards,
- coating_loss: exposed grey primer with a sharp, dark-rimmed edge and flakes,
- lightning: dark burn mark with a star of scorch rays and a pit at the centre.
The scene maps the decal into the part's atlas at the defect's true position (scene.py).

Severity grades the size: each grade takes one fifth of the (log-uniform) size range, and the mark's
opacity grows with it. Frames and units: site frame (z up), metres. Randomness: only the injected
Generator; each defect stores the seed of its own look so it is painted identically in every scene.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Literal

import cv2
import numpy as np
from numpy.typing import NDArray

from aerial_common.config import spec
from aerial_common.logcontract import DefectTruth
from flightsim.world.appearance import value_noise
from flightsim.world.structure import PART_BLADE, PART_NAMES, PART_TOWER, Structure

Category = Literal["crack", "erosion", "corrosion", "coating_loss", "lightning"]
CATEGORIES: tuple[str, ...] = ("crack", "erosion", "corrosion", "coating_loss", "lightning")


@dataclass(frozen=True)
class DefectConfig:
    total_count: int = spec(10, lo=0, hi=1000, doc="defects to inject (categories cycle, shuffled)")
    count_per_category: int | None = spec(None, lo=0, hi=200, doc="if set: this many of each category")
    categories: tuple[str, ...] = spec(CATEGORIES, doc="any of: " + ", ".join(CATEGORIES))
    size_range_m: tuple[float, float] = spec((0.05, 0.5), lo=0.01, hi=2.0, doc="extent, log-uniform")
    parts: tuple[str, ...] = spec(("tower", "blades"), doc="any of: tower, blades")
    tower_z_range_m: tuple[float, float] = spec((2.0, 60.0), lo=0.0, hi=300.0, doc="height band on the tower")
    blade_fraction: float = spec(0.4, lo=0.0, hi=1.0, doc="share of non-erosion defects on the blades")
    erosion_span_range: tuple[float, float] = spec((0.4, 0.97), lo=0.0, hi=1.0, doc="span fraction")
    min_separation_m: float = spec(0.6, lo=0.0, hi=20.0, doc="between the edges of two defects")

    def validate(self) -> None:
        if self.size_range_m[0] >= self.size_range_m[1]:
            raise ValueError("size_range_m must be (min, max) with min < max")
        if self.tower_z_range_m[0] >= self.tower_z_range_m[1]:
            raise ValueError("tower_z_range_m must be (low, high) with low < high")
        if self.erosion_span_range[0] >= self.erosion_span_range[1]:
            raise ValueError("erosion_span_range must be (low, high) with low < high")
        if not self.categories:
            raise ValueError("categories must not be empty")
        if not self.parts:
            raise ValueError("parts must not be empty")
        for c in self.categories:
            if c not in CATEGORIES:
                raise ValueError(f"categories: {c!r} is not one of: {', '.join(CATEGORIES)}")
        for p in self.parts:
            if p not in ("tower", "blades"):
                raise ValueError(f"parts: {p!r} is not one of: tower, blades")
        if "erosion" in self.categories and "blades" not in self.parts and self.n_total() > 0:
            raise ValueError("leading-edge erosion needs 'blades' in parts")

    def n_total(self) -> int:
        if self.count_per_category is not None:
            return self.count_per_category * len(self.categories)
        return self.total_count


@dataclass(frozen=True)
class Defect:
    """One injected defect (ground truth). Position on the surface and outward unit normal in the site
    frame; `extent_m` is the largest dimension of the visible mark; `look_seed` fixes its drawing."""

    id: str
    category: Category
    severity: int
    position_m: tuple[float, float, float]
    normal: tuple[float, float, float]
    extent_m: float
    part: str
    part_id: int
    look_seed: int

    def to_dict(self) -> dict[str, Any]:
        """The log contract's ground-truth record (logcontract.DefectTruth), with the simulator's extras."""
        extra = {"part": self.part, "part_id": self.part_id, "look_seed": self.look_seed}
        return DefectTruth(
            self.id, self.category, self.severity, self.position_m, self.normal, self.extent_m, extra
        ).to_dict()

    @staticmethod
    def from_dict(d: dict[str, Any]) -> Defect:
        return Defect(
            id=str(d["id"]),
            category=d["category"],
            severity=int(d["severity"]),
            position_m=tuple(float(v) for v in d["position_m"]),
            normal=tuple(float(v) for v in d["normal"]),
            extent_m=float(d["extent_m"]),
            part=str(d["part"]),
            part_id=int(d["part_id"]),
            look_seed=int(d["look_seed"]),
        )


# --------------------------------------------------------------------------------------------------
# Placement
# --------------------------------------------------------------------------------------------------


def blade_local_coords(structure: Structure, k: int, points_m: NDArray[np.float64]) -> NDArray[np.float64]:
    """(span fraction s, section angle φ) of site-frame points on blade k (φ = 0 at the leading edge,
    ±π at the trailing edge), inverting the transform `build_turbine` places the blade with."""
    rot, t = blade_frame(structure, k)
    local = (points_m - t) @ rot  # rot is world_from_local
    cfg = structure.config
    r0 = cfg.hub_radius_m * 0.8
    s = (-local[:, 2] - r0) / cfg.blade_length_m
    c_dir, t_dir = _section_axes(cfg.blade_pitch_deg)
    a = local[:, :2] @ c_dir
    b = local[:, :2] @ t_dir
    phi = np.arctan2(b / cfg.thickness_ratio, a)
    return np.column_stack([s, phi])


def blade_frame(structure: Structure, k: int) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """world_from_local rotation (3x3) and translation of blade k's local frame (span along local −z,
    chord along (sin pitch, cos pitch, 0)), as in flightsim.world.structure.build_turbine."""
    cfg = structure.config
    h = np.deg2rad(cfg.rotor_heading_deg)
    axis = np.array([np.cos(h), np.sin(h), 0.0])
    heading = math.atan2(axis[1], axis[0])
    rz = np.array(
        [[math.cos(heading), -math.sin(heading), 0], [math.sin(heading), math.cos(heading), 0], [0, 0, 1]]
    )
    ang = np.deg2rad(cfg.rotor_angle_deg + 120.0 * k)
    rx = np.array([[1, 0, 0], [0, math.cos(ang), -math.sin(ang)], [0, math.sin(ang), math.cos(ang)]])
    return rz @ rx, structure.hub_centre_m


def _section_axes(pitch_deg: float) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    p = np.deg2rad(pitch_deg)
    cx, cy = math.sin(p), math.cos(p)
    return np.array([cx, cy]), np.array([-cy, cx])


def inject_defects(structure: Structure, cfg: DefectConfig, rng: np.random.Generator) -> list[Defect]:
    """Place `cfg`'s defects on the structure; ids D001, D002, … in placement order."""
    n = cfg.n_total()
    if n == 0:
        return []
    cats = _category_sequence(cfg, n, rng)
    mesh = structure.mesh
    tri = mesh.triangles
    area = mesh.area_faces
    normals = mesh.face_normals
    centres = mesh.triangles_center
    part = structure.face_part
    z_lo, z_hi = cfg.tower_z_range_m
    tower_faces = np.flatnonzero(
        (part == PART_TOWER) & (np.abs(normals[:, 2]) < 0.9) & (centres[:, 2] > z_lo) & (centres[:, 2] < z_hi)
    )
    blade_faces = np.flatnonzero(part >= PART_BLADE)
    blade_sphi = np.zeros((len(part), 2))
    for k in range(3):
        sel = np.flatnonzero(part == PART_BLADE + k)
        blade_sphi[sel] = blade_local_coords(structure, k, centres[sel])
    s_all, phi_all = blade_sphi[:, 0], blade_sphi[:, 1]
    blade_faces = blade_faces[(s_all[blade_faces] > 0.05) & (s_all[blade_faces] < 0.95)]
    e_lo, e_hi = cfg.erosion_span_range
    edge_faces = np.flatnonzero(
        (part >= PART_BLADE) & (np.abs(phi_all) < np.deg2rad(20.0)) & (s_all > e_lo) & (s_all < e_hi)
    )
    use_tower = "tower" in cfg.parts and len(tower_faces) > 0
    use_blades = "blades" in cfg.parts and len(blade_faces) > 0
    if not (use_tower or use_blades):
        raise ValueError("no inspected surface to place defects on (check parts and tower_z_range_m)")

    placed: list[Defect] = []
    lo, hi = cfg.size_range_m
    for i, cat in enumerate(cats):
        severity = int(rng.integers(1, 6))
        # Severity sets the size band (log-uniform within the range, one fifth per grade).
        frac = (severity - 1 + rng.random()) / 5.0
        extent = float(lo * (hi / lo) ** frac)
        if cat == "erosion":
            pool = edge_faces
        elif use_blades and (not use_tower or rng.random() < cfg.blade_fraction):
            pool = blade_faces
        else:
            pool = tower_faces
        if len(pool) == 0:
            raise ValueError(f"no faces to place a '{cat}' defect on")
        weights = area[pool] / area[pool].sum()
        for _attempt in range(500):
            f = int(pool[rng.choice(len(pool), p=weights)])
            u, v = rng.random(2)
            if u + v > 1.0:
                u, v = 1.0 - u, 1.0 - v
            p = tri[f, 0] + u * (tri[f, 1] - tri[f, 0]) + v * (tri[f, 2] - tri[f, 0])
            pid = int(part[f])
            if pid == PART_TOWER and not z_lo <= p[2] <= z_hi:
                continue
            if pid >= PART_BLADE and not _fits_on_blade(structure, pid - PART_BLADE, p, extent):
                continue
            if all(
                np.linalg.norm(p - np.asarray(d.position_m))
                > 0.5 * (extent + d.extent_m) + cfg.min_separation_m
                for d in placed
            ):
                break
        else:
            raise ValueError(
                f"could not place defect {i + 1} ({cat}) with min_separation_m={cfg.min_separation_m}"
            )
        nrm = normals[f] / np.linalg.norm(normals[f])
        placed.append(
            Defect(
                id=f"D{i + 1:03d}",
                category=cat,  # type: ignore[arg-type]
                severity=severity,
                position_m=tuple(float(x) for x in p),
                normal=tuple(float(x) for x in nrm),
                extent_m=extent,
                part=PART_NAMES[pid],
                part_id=pid,
                look_seed=int(rng.integers(0, 2**31 - 1)),
            )
        )
    return placed


def _category_sequence(cfg: DefectConfig, n: int, rng: np.random.Generator) -> list[str]:
    if cfg.count_per_category is not None:
        seq = [c for c in cfg.categories for _ in range(cfg.count_per_category)]
        rng.shuffle(seq)
        return seq
    # Cycle through shuffled rounds of all categories: every category appears once n >= len(categories).
    seq: list[str] = []
    while len(seq) < n:
        round_ = list(cfg.categories)
        rng.shuffle(round_)
        seq.extend(round_)
    return seq[:n]


def _fits_on_blade(structure: Structure, k: int, p: NDArray[np.float64], extent_m: float) -> bool:
    """A mark must not wrap most of the way around a slender section near the tip."""
    s = float(blade_local_coords(structure, k, p[None, :])[0, 0])
    cfg = structure.config
    chord = cfg.root_chord_m + (cfg.tip_chord_m - cfg.root_chord_m) * np.clip(s, 0.0, 1.0)
    return extent_m < 0.6 * chord


# --------------------------------------------------------------------------------------------------
# Look: decals in the defect's metric frame
# --------------------------------------------------------------------------------------------------

_RUST_DARK = np.array([0.33, 0.15, 0.07], dtype=np.float32)
_RUST_LIGHT = np.array([0.70, 0.36, 0.12], dtype=np.float32)
_EROSION_GREY = np.array([0.55, 0.53, 0.50], dtype=np.float32)
_EROSION_BROWN = np.array([0.46, 0.38, 0.28], dtype=np.float32)
_PRIMER = np.array([0.55, 0.57, 0.58], dtype=np.float32)
_SOOT = np.array([0.08, 0.07, 0.06], dtype=np.float32)
_CRACK = np.array([0.12, 0.11, 0.10], dtype=np.float32)


def decal(
    defect: Defect, px_m: float, down_xy: tuple[float, float] = (0.0, 1.0)
) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
    """sRGB colour (h, w, 3) and alpha (h, w) of the defect's mark, float32, centred on the defect:
    the centre of pixel ((w−1)/2, (h−1)/2) is the defect's position. `down_xy`: gravity in decal axes."""
    rng = np.random.default_rng(defect.look_seed)
    half = 0.5 * defect.extent_m
    n = int(math.ceil(1.1 * half / px_m))
    size = 2 * n + 1
    yy, xx = np.mgrid[-n : n + 1, -n : n + 1].astype(np.float32) * np.float32(px_m)
    strength = 0.65 + 0.07 * defect.severity
    painter = {
        "crack": _crack,
        "erosion": _erosion,
        "corrosion": _corrosion,
        "coating_loss": _coating_loss,
        "lightning": _lightning,
    }[defect.category]
    rgb, alpha = painter(xx, yy, half, px_m, size, rng, np.asarray(down_xy, dtype=np.float32))
    alpha = np.clip(alpha * strength, 0.0, 1.0).astype(np.float32)
    return rgb.astype(np.float32), alpha


def _blob(xx, yy, rx, ry, rng, size, roughness=0.35, cells=6.0):
    """Irregular filled shape: an ellipse whose radius is perturbed by smooth noise; 1 at the centre."""
    noise = value_noise((size, size), (size / cells, size / cells), rng)
    r = np.sqrt((xx / rx) ** 2 + (yy / ry) ** 2)
    # The edge radius varies in [(1 − ρ)/(1 + ρ), 1]: never beyond (rx, ry).
    edge = (1.0 + roughness * np.tanh(noise)) / (1.0 + roughness)
    return np.clip((edge - r) / 0.08, 0.0, 1.0), noise


def _crack(xx, yy, half, px_m, size, rng, down):
    mask = np.zeros((size, size), dtype=np.uint8)
    c = (size - 1) / 2.0
    # Visible cracks are 2–10 mm wide at the surface, wider with severity (set by the caller via half).
    width_px = max(1, int(round(min(0.002 + 0.03 * half, 0.01) / px_m)))
    theta0 = rng.uniform(0, math.pi)
    lines = []
    r_max = half / px_m - 2.0 * width_px
    for direction in (theta0, theta0 + math.pi):  # grow both ways from the centre
        lines.append(_random_walk(c, c, direction, half, px_m, rng, c, r_max))
    for _ in range(int(rng.integers(1, 4))):
        base = lines[int(rng.integers(len(lines)))]
        if len(base) < 3:
            continue
        j = int(rng.integers(len(base) // 4, max(len(base) // 4 + 1, len(base) - 1)))
        ang = math.atan2(base[-1][1] - base[0][1], base[-1][0] - base[0][0]) + rng.choice(
            [-1, 1]
        ) * rng.uniform(0.4, 1.1)
        lines.append(
            _random_walk(base[j][0], base[j][1], ang, half * rng.uniform(0.25, 0.55), px_m, rng, c, r_max)
        )
    for k, pts in enumerate(lines):
        poly = np.round(np.asarray(pts) * 16).astype(np.int32).reshape(-1, 1, 2)
        cv2.polylines(mask, [poly], False, 255, width_px if k < 2 else max(1, width_px - 1), cv2.LINE_AA, 4)
    core = mask.astype(np.float32) / 255.0
    halo = cv2.GaussianBlur(core, (0, 0), max(1.0, 2.5 * width_px)) * 0.45
    alpha = np.maximum(core, np.clip(halo * 1.5, 0.0, 0.35))
    rgb = np.broadcast_to(_CRACK, (size, size, 3))
    return rgb, alpha


def _random_walk(x0, y0, theta, length_m, px_m, rng, centre, r_max_px):
    """A wandering polyline of `length_m` from (x0, y0) (decal pixels), stopped at `r_max_px` from
    `centre` so the mark stays within its extent."""
    step = max(1.0, 0.01 / px_m)
    n = max(2, int(length_m / px_m / step))
    pts = [(x0, y0)]
    x, y = x0, y0
    for _ in range(n):
        theta += rng.normal(0.0, 0.25)
        nx, ny = x + step * math.cos(theta), y + step * math.sin(theta)
        if math.hypot(nx - centre, ny - centre) > r_max_px:
            break
        x, y = nx, ny
        pts.append((x, y))
    return pts


def _erosion(xx, yy, half, px_m, size, rng, down):
    # Elongated along the span (decal y), rough edge, grey laminate with brown patches and dark pits.
    shape_, noise = _blob(xx, yy, 0.45 * half, half, rng, size, roughness=0.45)
    mix = np.clip(0.5 + 0.5 * noise, 0.0, 1.0)[..., None]
    rgb = _EROSION_GREY * (1 - mix) + _EROSION_BROWN * mix
    pits = rng.random((size, size)) > 0.965
    rgb = np.where(pits[..., None], rgb * 0.45, rgb)
    speck = rng.random((size, size)).astype(np.float32)
    alpha = shape_ * (0.75 + 0.25 * speck)
    return rgb, alpha


def _corrosion(xx, yy, half, px_m, size, rng, down):
    # Rust spot of ~0.8 extent across with satellite pits; a run-off streak down to the extent's edge.
    spot, noise = _blob(xx, yy, 0.4 * half, 0.4 * half, rng, size, roughness=0.5)
    for _ in range(int(rng.integers(3, 7))):
        r, a = rng.uniform(0.45, 0.8) * half, rng.uniform(0, 2 * math.pi)
        rad = rng.uniform(0.04, 0.1) * half
        pit = np.clip(1.0 - np.hypot(xx - r * math.cos(a), yy - r * math.sin(a)) / (rad + px_m), 0.0, 1.0)
        spot = np.maximum(spot, np.clip(3.0 * pit, 0.0, 1.0))
    along = xx * down[0] + yy * down[1]
    across = -xx * down[1] + yy * down[0]
    streak_w = 0.22 * half * (1.0 + 0.3 * np.clip(along / half, 0, 1))
    streak = np.clip(1.0 - np.abs(across) / streak_w, 0.0, 1.0) * np.clip(1.0 - along / half, 0.0, 1.0)
    streak *= (along > 0).astype(np.float32) * 0.7
    mix = np.clip(0.5 + 0.6 * noise, 0.0, 1.0)[..., None]
    rgb = _RUST_DARK * (1 - mix) + _RUST_LIGHT * mix
    alpha = np.maximum(spot * (0.85 + 0.15 * np.clip(noise, -1, 1)), streak)
    return rgb, alpha


def _coating_loss(xx, yy, half, px_m, size, rng, down):
    ratio = rng.uniform(0.55, 1.0)
    shape_, noise = _blob(xx, yy, half * ratio, half, rng, size, roughness=0.35, cells=8.0)
    sharp = (shape_ > 0.5).astype(np.float32)
    rim = np.clip(cv2.GaussianBlur(sharp, (0, 0), max(1.0, 0.006 / px_m)) - sharp, 0.0, 1.0) * 2.0
    rgb = np.empty((size, size, 3), dtype=np.float32)
    rgb[:] = _PRIMER * (1.0 + 0.05 * noise[..., None])
    rgb = np.where((rim > 0.05)[..., None], _PRIMER * 0.45, rgb)
    alpha = np.clip(np.maximum(sharp * 0.95, rim), 0.0, 1.0)
    return rgb, alpha


def _lightning(xx, yy, half, px_m, size, rng, down):
    r = np.sqrt(xx**2 + yy**2)
    burn = np.clip(1.0 - r / (0.45 * half), 0.0, 1.0) ** 0.7
    c = (size - 1) / 2.0
    rays = np.zeros((size, size), dtype=np.uint8)
    for a in np.linspace(0, 2 * math.pi, int(rng.integers(6, 11)), endpoint=False) + rng.uniform(0, 1):
        length = half * rng.uniform(0.6, 1.0) / px_m
        pts = [(c, c)]
        ang = a
        for k in range(1, 6):
            ang += rng.normal(0, 0.15)
            pts.append((c + length * k / 5 * math.cos(ang), c + length * k / 5 * math.sin(ang)))
        poly = np.round(np.asarray(pts) * 16).astype(np.int32).reshape(-1, 1, 2)
        cv2.polylines(rays, [poly], False, 255, max(1, int(0.006 / px_m)), cv2.LINE_AA, 4)
    ray_a = rays.astype(np.float32) / 255.0 * np.clip(1.0 - r / half, 0.0, 1.0) * 0.8
    pit = (r < 0.06 * half + px_m).astype(np.float32)
    alpha = np.clip(np.maximum(np.maximum(burn, ray_a), pit), 0.0, 1.0)
    rgb = np.empty((size, size, 3), dtype=np.float32)
    rgb[:] = _SOOT
    rgb[pit > 0] = 0.02
    return rgb, alpha
