"""Scoring of the dense reconstruction against the true structure surface, in the style of
ETH3D and Tanks and Temples: accuracy, completeness and F-score at distance thresholds, overall and per
height band / structure part. Only simulated logs carry the truth (`ingest/structure.ply` is the exact
simulated surface, `ingest/truth.json` the true camera poses); for a real flight `evaluate_run` returns None.

Definitions (site frame, z up, metres; thresholds t, default 2, 5, 10 cm):
- accuracy of a reconstructed point = its distance to the true surface (open3d RaycastingScene closest
  point, exact point-to-triangle distance). precision@t = share of evaluated points with accuracy < t.
- completeness of a truth sample = its distance to the nearest reconstructed point (scipy cKDTree; for a
  mesh the exact distance to the reconstructed surface). recall@t = share of truth samples with
  completeness < t. F@t = 2·P·R / (P + R).
- Truth samples: the true surface sampled at `truth_spacing_m`, stratified by face (each triangle gets
  round(area / spacing²) samples, the fraction drawn at random, uniform inside the triangle), seeded.
- The evaluation region. The ground, the anchor posts and the far background are not part of the truth,
  so points there would count as "inaccurate" only because the truth is incomplete. A point is excluded
  (and counted) when (a) it is outside the structure's bounding box grown by `region_margin_m` (far
  background), or (b) it lies below `ground_z_max_m` and farther than max(thresholds) from the structure
  (the ground plane: the foundation's concrete meets the ground at z = 0). Every other point counts,
  however far it is from the surface: floaters near the tower are real errors.
- Observed truth. Completeness is reported over the truth samples the mission observed (seen from at least
  `min_views` keyframes' TRUE poses: inside the image, in front of the camera, not occluded by the
  structure — a ray cast from the camera centre — and viewed less obliquely than `max_incidence_deg`), and
  over all samples. "All" includes surface nobody can see (the tower wall inside the foundation, the
  foundation's top under the tower, the blades above the flight), so it is a lower bound.
- Bands and parts. A reconstructed point belongs to the band / part of its closest true surface point; a
  truth sample to its own. The "foundation" band is the foundation part (the concrete plinth, 0.6 m high,
  its top included), plus anything below the first band edge; the other bands are z slices
  [edge_i, edge_i+1) and [last edge, ∞).
- Parts and texture classes are the simulator's truth: the log's structure truth attachment (copied by
  ingest to ingest/structure_truth.json) gives the part of every face of the true mesh, the part names
  and the texture class of the surface by height ("textured", "mixed" — the white look's base with its
  door —, "white", the surface on which the paper's SfM failed). A band takes the class of the lowest
  texture band that reaches its top; the foundation band is "textured". A log of contract 1 has no such
  attachment: then parts are found only when the truth mesh is the default simulated turbine (matched
  vertex by vertex against flightsim's), texture classes come from `textured_top_m` and `door_top_m`,
  and the result's warnings say so.
The aggregate rows "textured" and "white" pool the bands of that class.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import trimesh
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from aerial_common import logcontract as lc
from aerial_common.config import spec
from aerial_common.errors import InputFileError
from aerial_common.run.frames import FrameRecord, read_frames_json
from aerial_common.run.layout import RunLayout

F64 = NDArray[np.float64]

PART_UNKNOWN = -1


@dataclass(frozen=True)
class EvalConfig:
    thresholds_m: tuple[float, ...] = spec((0.02, 0.05, 0.10), lo=1e-4, hi=10.0, doc="F-score thresholds, m")
    band_edges_m: tuple[float, ...] = spec(
        (0.6, 1.6, 3.1, 8.0, 16.0, 24.0, 43.0),
        lo=0.0,
        hi=10000.0,
        doc="increasing z edges of the height bands; below the first edge (and the foundation part): "
        "the 'foundation' band",
    )
    textured_top_m: float = spec(1.6, lo=0.0, hi=1000.0, doc="bands ending at or below this z: 'textured'")
    door_top_m: float = spec(3.1, lo=0.0, hi=1000.0, doc="bands ending at or below this z: 'mixed'")
    truth_spacing_m: float = spec(0.02, lo=0.002, hi=1.0, doc="spacing of the truth surface samples, m")
    mesh_spacing_m: float = spec(0.01, lo=0.001, hi=1.0, doc="spacing of the points sampled on a mesh, m")
    max_mesh_samples: int = spec(
        3_000_000, lo=1000, hi=100_000_000, doc="cap on the mesh samples (the spacing grows to fit)"
    )
    region_margin_m: float = spec(1.0, lo=0.0, hi=1000.0, doc="growth of the structure's bounding box, m")
    ground_z_max_m: float = spec(
        0.15, lo=-10.0, hi=10.0, doc="points below this z far from the structure: ground"
    )
    min_views: int = spec(1, lo=1, hi=1000, doc="keyframes that must see a truth sample to count it observed")
    max_incidence_deg: float = spec(85.0, lo=1.0, hi=90.0, doc="view ray vs surface normal, degrees")
    occlusion_tolerance_m: float = spec(0.01, lo=0.0, hi=1.0, doc="slack of the line-of-sight ray cast, m")
    seed: int = spec(0, lo=0, hi=2**31 - 1, doc="seed of the truth / mesh samples")
    num_threads: int = spec(0, lo=0, hi=256, doc="threads for ray casting and k-d tree queries (0: all)")

    def validate(self) -> None:
        e = self.band_edges_m
        if not e or any(b <= a for a, b in zip(e, e[1:])):
            raise ValueError("band_edges_m must be a non-empty, strictly increasing list of heights")
        if not self.thresholds_m or any(b <= a for a, b in zip(self.thresholds_m, self.thresholds_m[1:])):
            raise ValueError("thresholds_m must be a non-empty, strictly increasing list")


@dataclass(frozen=True)
class TruthSamples:
    """Samples of the true surface: points (N, 3), unit normals (N, 3), part id (N,), band index (N,)."""

    points_m: F64
    normals: F64
    part: NDArray[np.int64]
    band: NDArray[np.int64]


@dataclass(frozen=True)
class TruthParts:
    """Per-face part ids of the truth mesh with the part names, and the texture classes by height (None:
    from the configuration). `source` says where they came from."""

    face_part: NDArray[np.int64]
    names: dict[int, str]
    texture_bands: tuple[lc.TextureBand, ...] | None
    source: str

    @property
    def foundation(self) -> int | None:
        return next((p for p, n in self.names.items() if n == "foundation"), None)


# --------------------------------------------------------------------------- truth: mesh, parts, samples


def load_truth_mesh(path: Path) -> tuple[trimesh.Trimesh, TruthParts | None]:
    """The true surface (site frame) and its parts: from the structure truth beside it
    (lc.ATTACHMENT_STRUCTURE_TRUTH, as ingest copies it), else — a log of contract 1 — by matching the
    simulated default turbine; None when neither applies."""
    path = Path(path)
    try:
        mesh = trimesh.load(path, process=False, force="mesh")
    except (OSError, ValueError) as exc:
        raise InputFileError(f"{path}: cannot read the structure mesh ({exc})") from None
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise InputFileError(f"{path}: no triangles in the structure mesh")
    truth_path = path.with_name(lc.ATTACHMENT_STRUCTURE_TRUTH)
    if truth_path.is_file():
        try:
            truth = lc.StructureTruth.from_json(truth_path.read_bytes())
        except (OSError, ValueError) as exc:
            raise InputFileError(f"{truth_path}: {exc}") from None
        if len(truth.face_part) != len(mesh.faces):
            raise InputFileError(
                f"{truth_path}: {len(truth.face_part)} face part ids for the {len(mesh.faces)} faces "
                f"of {path}"
            )
        parts = TruthParts(
            np.asarray(truth.face_part, dtype=np.int64), dict(truth.part_names), truth.texture_bands, "log"
        )
        return mesh, parts
    face_part = structure_parts(mesh)
    if face_part is None:
        return mesh, None
    from flightsim.world.structure import PART_NAMES

    return mesh, TruthParts(face_part, dict(PART_NAMES), None, FALLBACK_SOURCE)


FALLBACK_SOURCE = "default simulated turbine (the log has no structure truth: log contract 1)"


def structure_parts(mesh: trimesh.Trimesh) -> NDArray[np.int64] | None:
    """Per-face part ids (flightsim.world.structure PART_*) when `mesh` is, vertex for vertex, the default
    simulated turbine: the fallback for logs without the structure truth; None otherwise."""
    from flightsim.world.structure import StructureConfig, build_turbine

    ref = build_turbine(StructureConfig())
    v, f = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    if v.shape != ref.mesh.vertices.shape or f.shape != ref.mesh.faces.shape:
        return None
    # The PLY holds float32 vertices: compare at that precision.
    if not np.array_equal(f, ref.mesh.faces) or np.abs(v - ref.mesh.vertices).max() > 1e-4:
        return None
    return ref.face_part.copy()


def part_names(parts: TruthParts | None) -> dict[int, str]:
    """Names of the parts present in the mesh."""
    if parts is None:
        return {}
    return {int(p): parts.names.get(int(p), f"part{p}") for p in np.unique(parts.face_part)}


def sample_surface_stratified(
    mesh: trimesh.Trimesh, spacing_m: float, rng: np.random.Generator
) -> tuple[F64, NDArray[np.int64]]:
    """Points on `mesh` at a uniform density of 1 / spacing² (stratified by face: each triangle gets
    floor(area/spacing² + U) samples), and the face of each."""
    area = np.asarray(mesh.area_faces, dtype=float)
    count = np.floor(area / spacing_m**2 + rng.random(area.size)).astype(np.int64)
    face = np.repeat(np.arange(area.size), count)
    u = rng.random((face.size, 2))
    flip = u.sum(axis=1) > 1.0
    u[flip] = 1.0 - u[flip]
    tri = np.asarray(mesh.triangles, dtype=float)[face]
    pts = tri[:, 0] + u[:, :1] * (tri[:, 1] - tri[:, 0]) + u[:, 1:] * (tri[:, 2] - tri[:, 0])
    return pts, face


def band_index(
    z_m: F64, part: NDArray[np.int64], edges_m: Sequence[float], foundation_part: int | None
) -> NDArray[np.int64]:
    """0 = foundation (the foundation part, or below the first edge); k ≥ 1 = [edge_k-1, edge_k), the last
    band open above."""
    b = np.searchsorted(np.asarray(edges_m, dtype=float), z_m, side="right").astype(np.int64)
    if foundation_part is not None:
        b[part == foundation_part] = 0
    return b


def band_labels(
    cfg: EvalConfig, parts: TruthParts | None = None
) -> list[tuple[str, tuple[float, float | None], str]]:
    """(name, (z_lo, z_hi or None), texture class) per band, index = band number. The texture classes are
    the structure truth's when `parts` carries them, else the configuration's."""
    bands = parts.texture_bands if parts is not None else None
    e = cfg.band_edges_m
    out: list[tuple[str, tuple[float, float | None], str]] = [("foundation", (0.0, e[0]), "textured")]
    for k in range(len(e)):
        hi = e[k + 1] if k + 1 < len(e) else None
        name = f"z {e[k]:g}–{hi:g} m" if hi is not None else f"z > {e[k]:g} m"
        texture = band_texture(hi, cfg) if bands is None else lc.texture_class_at(bands, hi)
        out.append((name, (e[k], hi), texture))
    return out


def band_texture(z_top_m: float | None, cfg: EvalConfig) -> str:
    """Texture class of a band above the foundation from its top, for logs without the structure truth:
    "textured" up to `textured_top_m`, "mixed" up to `door_top_m`, "white" above."""
    if z_top_m is not None and z_top_m <= cfg.textured_top_m + 1e-9:
        return "textured"
    if z_top_m is not None and z_top_m <= cfg.door_top_m + 1e-9:
        return "mixed"
    return "white"


def _scene(mesh: trimesh.Trimesh):  # open3d type, imported lazily
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor(np.ascontiguousarray(mesh.vertices, dtype=np.float32)),
        o3d.core.Tensor(np.ascontiguousarray(mesh.faces, dtype=np.uint32)),
    )
    return scene


def truth_samples(mesh: trimesh.Trimesh, parts: TruthParts | None, cfg: EvalConfig) -> TruthSamples:
    rng = np.random.default_rng(cfg.seed)
    pts, face = sample_surface_stratified(mesh, cfg.truth_spacing_m, rng)
    normals = np.asarray(mesh.face_normals, dtype=float)[face]
    part = parts.face_part[face] if parts is not None else np.full(face.size, PART_UNKNOWN, dtype=np.int64)
    foundation = parts.foundation if parts is not None else None
    return TruthSamples(pts, normals, part, band_index(pts[:, 2], part, cfg.band_edges_m, foundation))


# --------------------------------------------------------------------------- observed truth


def observed_counts(
    samples: TruthSamples,
    truth_mesh: trimesh.Trimesh,
    views: Sequence[tuple[F64, F64, int, int]],
    cfg: EvalConfig,
    scene: Any = None,
    cell_m: float = 1.0,
) -> NDArray[np.int64]:
    """How many of `views` — (world_from_cam 4x4, OpenCV K 3x3, width, height), undistorted pinhole —
    see each truth sample: inside the image, in front, not occluded by the structure (a ray from the
    camera centre to the sample hits nothing closer than the sample minus the tolerance) and at an
    incidence below `max_incidence_deg`.

    Samples are bucketed into `cell_m` cubes; a view tests only the samples of cells whose bounding
    sphere meets its viewing frustum (a view sees a few per cent of a tower), then casts one ray per
    remaining sample."""
    import open3d as o3d

    scene = _scene(truth_mesh) if scene is None else scene
    p = np.asarray(samples.points_m, dtype=float)
    count = np.zeros(len(p), dtype=np.int64)
    if len(p) == 0:
        return count
    cell = np.floor(p / cell_m).astype(np.int64)
    base = cell.min(axis=0)
    cell -= base
    dims = cell.max(axis=0) + 1
    key = (cell[:, 0] * dims[1] + cell[:, 1]) * dims[2] + cell[:, 2]
    order = np.argsort(key, kind="stable")  # samples grouped by cell
    cell_key, cell_size = np.unique(key[order], return_counts=True)
    cell_ijk = np.column_stack(np.unravel_index(cell_key, tuple(dims)))
    centres = (cell_ijk + base + 0.5) * cell_m
    radius = 0.5 * math.sqrt(3.0) * cell_m
    p = p[order]
    p32 = p.astype(np.float32)
    n32 = np.asarray(samples.normals, dtype=np.float32)[order]
    cos_max = math.cos(math.radians(cfg.max_incidence_deg))
    for world_from_cam, K, width, height in views:
        R, c = world_from_cam[:3, :3], world_from_cam[:3, 3]
        cc = (centres - c) @ R  # cell centres in the camera frame
        fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
        # Side planes of the frustum through the camera centre (inward normals), OpenCV pixel edges.
        planes = np.array(
            [
                [fx, 0.0, 0.5 + cx],
                [-fx, 0.0, width - 0.5 - cx],
                [0.0, fy, 0.5 + cy],
                [0.0, -fy, height - 0.5 - cy],
            ]
        )
        planes /= np.linalg.norm(planes, axis=1, keepdims=True)
        near = np.all(cc @ planes.T > -radius, axis=1) & (cc[:, 2] > -radius)
        if not near.any():
            continue
        idx = np.flatnonzero(np.repeat(near, cell_size))  # into the cell-sorted samples
        Rf, cf = R.astype(np.float32), c.astype(np.float32)
        ray = p32[idx] - cf
        pc = ray @ Rf
        z = pc[:, 2]
        ok = z > 1e-3
        zs = np.where(ok, z, 1.0)
        u = (K[0, 0] * pc[:, 0] + K[0, 1] * pc[:, 1]) / zs + K[0, 2]
        v = K[1, 1] * pc[:, 1] / zs + K[1, 2]
        # OpenCV pixel centres at integers: the image spans [-0.5, w - 0.5).
        ok &= (u >= -0.5) & (u < width - 0.5) & (v >= -0.5) & (v < height - 0.5)
        dist = np.linalg.norm(ray, axis=1)
        ok &= np.abs(np.einsum("ij,ij->i", ray, n32[idx])) >= cos_max * dist
        idx, ray, dist = idx[ok], ray[ok], dist[ok]
        if idx.size == 0:
            continue
        rays = np.hstack([np.broadcast_to(cf, ray.shape), ray]).astype(np.float32)
        t = scene.cast_rays(o3d.core.Tensor(rays), nthreads=cfg.num_threads)["t_hit"].numpy()
        # t is in units of the ray length (|ray| = dist): the sample itself is at t = 1.
        visible = t * dist >= dist - cfg.occlusion_tolerance_m
        count[order[idx[visible]]] += 1
    return count


# --------------------------------------------------------------------------- scoring


def _key(t: float) -> str:
    return f"{t * 100:g}cm"


def _metrics(acc: F64, comp_obs: F64, comp_all: F64, thresholds: Sequence[float]) -> dict[str, Any]:
    """Scores of one region from the accuracies of its points and the completeness distances of its
    observed and of all truth samples."""
    out: dict[str, Any] = {
        "points": int(acc.size),
        "truth_samples": int(comp_all.size),
        "truth_observed": int(comp_obs.size),
        "accuracy_median_m": float(np.median(acc)) if acc.size else None,
        "accuracy_mean_m": float(np.mean(acc)) if acc.size else None,
        "accuracy_p90_m": float(np.percentile(acc, 90)) if acc.size else None,
        "completeness_median_m": float(np.median(comp_obs)) if comp_obs.size else None,
        "completeness_median_all_m": float(np.median(comp_all)) if comp_all.size else None,
        "precision": {},
        "recall": {},
        "recall_all": {},
        "f_score": {},
        "f_score_all": {},
    }
    for t in thresholds:
        k = _key(t)
        p = float(np.mean(acc < t)) if acc.size else None
        r = float(np.mean(comp_obs < t)) if comp_obs.size else None
        ra = float(np.mean(comp_all < t)) if comp_all.size else None
        out["precision"][k] = p
        out["recall"][k] = r
        out["recall_all"][k] = ra
        out["f_score"][k] = _f(p, r)
        out["f_score_all"][k] = _f(p, ra)
    return out


def _f(p: float | None, r: float | None) -> float | None:
    if p is None or r is None:
        return None
    return 0.0 if p + r == 0 else 2.0 * p * r / (p + r)


def _region_mask(
    points: F64, dist: F64, truth_mesh: trimesh.Trimesh, cfg: EvalConfig
) -> tuple[NDArray[np.bool_], NDArray[np.bool_]]:
    """(outside the structure's box + margin, ground plane) masks over `points` (module docstring)."""
    lo, hi = np.asarray(truth_mesh.bounds, dtype=float)
    m = cfg.region_margin_m
    outside = np.any(points < lo - m, axis=1) | np.any(points > hi + m, axis=1)
    ground = ~outside & (points[:, 2] < cfg.ground_z_max_m) & (dist > max(cfg.thresholds_m))
    return outside, ground


def _score(
    points: F64,
    completeness: Any,
    truth_mesh: trimesh.Trimesh,
    cfg: EvalConfig,
    samples: TruthSamples,
    observed: NDArray[np.bool_] | None,
    parts: TruthParts | None,
    scene: Any,
) -> dict[str, Any]:
    """`completeness(kept_points) -> distances (N_samples,)` is the reconstruction-to-truth direction."""
    import open3d as o3d

    t0 = time.perf_counter()
    points = np.asarray(points, dtype=float).reshape(-1, 3)
    points = points[np.all(np.isfinite(points), axis=1)]
    if len(points):
        q = scene.compute_closest_points(o3d.core.Tensor(points.astype(np.float32)), nthreads=cfg.num_threads)
        closest = q["points"].numpy().astype(float)
        prim = q["primitive_ids"].numpy().astype(np.int64)
    else:
        closest, prim = np.zeros((0, 3)), np.zeros(0, dtype=np.int64)
    dist = np.linalg.norm(points - closest, axis=1)
    outside, ground = _region_mask(points, dist, truth_mesh, cfg)
    keep = ~(outside | ground)
    acc = dist[keep]
    p_part = (
        parts.face_part[prim[keep]] if parts is not None else np.full(acc.size, PART_UNKNOWN, dtype=np.int64)
    )
    p_band = band_index(closest[keep, 2], p_part, cfg.band_edges_m, parts.foundation if parts else None)
    comp = completeness(points[keep])
    obs = np.ones(len(comp), dtype=bool) if observed is None else np.asarray(observed, dtype=bool)
    if obs.shape != comp.shape:
        raise ValueError(f"observed_truth has {obs.size} entries for {comp.size} truth samples")

    th = cfg.thresholds_m
    result: dict[str, Any] = {
        "thresholds_m": list(th),
        "counts": {
            "input_points": int(len(points)),
            "evaluated_points": int(keep.sum()),
            "excluded_outside_region": int(outside.sum()),
            "excluded_ground": int(ground.sum()),
            "truth_samples": int(len(comp)),
            "truth_observed": int(obs.sum()),
        },
        "overall": _metrics(acc, comp[obs], comp, th),
    }
    labels = band_labels(cfg, parts)
    bands = []
    for b, (name, (z_lo, z_hi), texture) in enumerate(labels):
        pm, tm = p_band == b, samples.band == b
        if not pm.any() and not tm.any():
            continue
        row = {"band": name, "z_lo_m": z_lo, "z_hi_m": z_hi, "texture": texture}
        row.update(_metrics(acc[pm], comp[tm & obs], comp[tm], th))
        bands.append(row)
    result["bands"] = bands
    groups = {}
    for texture in ("textured", "mixed", "white"):
        ids = [b for b, lab in enumerate(labels) if lab[2] == texture]
        pm, tm = np.isin(p_band, ids), np.isin(samples.band, ids)
        if pm.any() or tm.any():
            groups[texture] = _metrics(acc[pm], comp[tm & obs], comp[tm], th)
    result["textures"] = groups
    if parts is not None:
        result["parts"] = {
            name: _metrics(
                acc[p_part == pid], comp[(samples.part == pid) & obs], comp[samples.part == pid], th
            )
            for pid, name in part_names(parts).items()
        }
    result["seconds"] = time.perf_counter() - t0
    return result


def evaluate_points(
    points_m: NDArray[np.floating],
    truth_mesh: trimesh.Trimesh,
    cfg: EvalConfig,
    observed_truth: NDArray[np.bool_] | None = None,
    *,
    parts: TruthParts | None = None,
    samples: TruthSamples | None = None,
) -> dict[str, Any]:
    """Accuracy / completeness / F-score of a point cloud (N, 3), site frame, against `truth_mesh`.

    `observed_truth` is a mask over the truth samples (`truth_samples(truth_mesh, parts, cfg)`, or the
    `samples` given) — e.g. `observed_counts(...) >= cfg.min_views`; None: every sample counts as observed.
    `parts` are the parts of `truth_mesh` (`load_truth_mesh`; None: bands only). Returns a JSON-ready
    dict: counts, "overall", "bands" (list), "textures" (textured / mixed / white pooled), "parts" (when
    known).
    """
    samples = truth_samples(truth_mesh, parts, cfg) if samples is None else samples
    scene = _scene(truth_mesh)

    def completeness(kept: F64) -> F64:
        if len(kept) == 0:
            return np.full(len(samples.points_m), np.inf)
        tree = cKDTree(kept)
        d, _ = tree.query(samples.points_m, k=1, workers=cfg.num_threads or -1)
        return np.asarray(d, dtype=float)

    return _score(points_m, completeness, truth_mesh, cfg, samples, observed_truth, parts, scene)


def evaluate_mesh(
    mesh: trimesh.Trimesh,
    truth_mesh: trimesh.Trimesh,
    cfg: EvalConfig,
    observed_truth: NDArray[np.bool_] | None = None,
    *,
    parts: TruthParts | None = None,
    samples: TruthSamples | None = None,
) -> dict[str, Any]:
    """As `evaluate_points` for a reconstructed mesh: accuracy over points sampled (seeded) on the faces
    whose centroid is inside the structure's bounding box + margin, at `mesh_spacing_m` or coarser to
    stay within `max_mesh_samples`; completeness = exact distance from each truth sample to the whole
    reconstructed surface (RaycastingScene on the mesh)."""
    import open3d as o3d

    samples = truth_samples(truth_mesh, parts, cfg) if samples is None else samples
    scene = _scene(truth_mesh)
    rng = np.random.default_rng(cfg.seed + 1)
    # Sample only the faces that can be inside the evaluation region (Poisson meshes extend over the
    # ground), and no more than the cap; the cropped-away area is reported.
    lo, hi = np.asarray(truth_mesh.bounds, dtype=float)
    m = cfg.region_margin_m + 1e-6
    centroids = np.asarray(mesh.triangles_center) if len(mesh.faces) else np.zeros((0, 3))
    inside = np.all((centroids >= lo - m) & (centroids <= hi + m), axis=1)
    region = mesh.submesh([np.flatnonzero(inside)], append=True) if inside.any() else None
    spacing = cfg.mesh_spacing_m
    if region is None:
        pts = np.zeros((0, 3))
    else:
        spacing = max(spacing, math.sqrt(float(region.area) / cfg.max_mesh_samples))
        pts, _ = sample_surface_stratified(region, spacing, rng)

    def completeness(kept: F64) -> F64:
        if len(mesh.faces) == 0:
            return np.full(len(samples.points_m), np.inf)
        rec = _scene(mesh)
        q = rec.compute_distance(
            o3d.core.Tensor(samples.points_m.astype(np.float32)), nthreads=cfg.num_threads
        )
        return q.numpy().astype(float)

    result = _score(pts, completeness, truth_mesh, cfg, samples, observed_truth, parts, scene)
    result["counts"]["mesh_faces"] = int(len(mesh.faces))
    result["counts"]["mesh_area_m2"] = float(mesh.area)
    result["counts"]["mesh_area_in_region_m2"] = float(region.area) if region is not None else 0.0
    result["counts"]["mesh_sample_spacing_m"] = spacing
    return result


# --------------------------------------------------------------------------- a run


def truth_views(layout: RunLayout, frames: Sequence[FrameRecord]) -> list[tuple[F64, F64, int, int]]:
    """(true world_from_cam, K, width, height) of the keyframes that went to SfM and have a true pose and a
    calibration."""
    doc = layout.read_json(layout.truth_json)
    truth = doc.get("world_from_cam", {}) if isinstance(doc, dict) else {}
    views = []
    for f in frames:
        if f.status not in ("registered", "unregistered") or f.K is None or f.frame_id not in truth:
            continue
        views.append((np.asarray(truth[f.frame_id], dtype=float), np.asarray(f.K), f.width, f.height))
    return views


def read_points(path: Path) -> F64:
    """Points (N, 3) of a point-cloud PLY, site frame."""
    import open3d as o3d

    pcd = o3d.io.read_point_cloud(str(path))
    return np.asarray(pcd.points, dtype=float)


def evaluate_run(layout: RunLayout, cfg: EvalConfig) -> dict[str, Any] | None:
    """Score the run's dense outputs against the truth the simulated log carried; None when it carried
    none (no ingest/truth.json or no ingest/structure.ply).

    Evaluates `layout.fused_ply` (points) and `layout.mesh_ply` (mesh), each when present. Observed truth:
    seen by ≥ `min_views` keyframes (registered or not: what the mission saw) from their TRUE poses.
    Writes the result to `layout.eval_json` (atomic, via layout.write_json) and returns it; nothing else
    is written."""
    if not (layout.truth_json.is_file() and layout.structure_ply.is_file()):
        return None
    t0 = time.perf_counter()
    truth_mesh, parts = load_truth_mesh(layout.structure_ply)
    frames_path = layout.sfm_frames if layout.sfm_frames.is_file() else layout.frames_json
    frames = read_frames_json(frames_path)
    views = truth_views(layout, frames)
    samples = truth_samples(truth_mesh, parts, cfg)
    counts = observed_counts(samples, truth_mesh, views, cfg)
    observed = counts >= cfg.min_views
    result: dict[str, Any] = {
        "truth": {
            "mesh": str(layout.structure_ply.relative_to(layout.root)),
            "faces": int(len(truth_mesh.faces)),
            "area_m2": float(truth_mesh.area),
            "parts_known": parts is not None,
            "parts_source": parts.source if parts is not None else None,
            "samples": int(len(samples.points_m)),
            "spacing_m": cfg.truth_spacing_m,
            "observed": int(observed.sum()),
            "observed_area_m2": float(observed.sum() * cfg.truth_spacing_m**2),
            "views": len(views),
            "min_views": cfg.min_views,
        },
        "fused": None,
        "mesh": None,
        "warnings": [],
    }
    if parts is None or parts.texture_bands is None:
        result["warnings"].append(
            f"{layout.structure_ply}: the log carried no structure truth (log contract 1): "
            + ("parts from the " + FALLBACK_SOURCE.split(" (")[0] if parts is not None else "no parts")
            + "; texture classes from [evaluate] textured_top_m and door_top_m"
        )
    if layout.fused_ply.is_file():
        pts = read_points(layout.fused_ply)
        if len(pts) == 0:
            result["warnings"].append(f"{layout.fused_ply}: no points")
        result["fused"] = evaluate_points(pts, truth_mesh, cfg, observed, parts=parts, samples=samples)
    else:
        result["warnings"].append(
            f"{layout.fused_ply}: missing (the dense stage did not run or fused nothing)"
        )
    if layout.mesh_ply.is_file():
        try:
            mesh = trimesh.load(layout.mesh_ply, process=False, force="mesh")
        except (OSError, ValueError) as exc:
            raise InputFileError(f"{layout.mesh_ply}: cannot read the mesh ({exc})") from None
        result["mesh"] = evaluate_mesh(mesh, truth_mesh, cfg, observed, parts=parts, samples=samples)
    else:
        result["warnings"].append(f"{layout.mesh_ply}: missing")
    result["seconds"] = time.perf_counter() - t0
    layout.write_json(layout.eval_json, result)
    return result


# --------------------------------------------------------------------------- the table


def _fmt(v: Any, scale: float = 1.0, digits: int = 3) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "–"
    return f"{v * scale:.{digits}f}"


def _rows(name: str, texture: str, m: dict[str, Any], th: Sequence[float]) -> list[str]:
    f = [_fmt(m["f_score"].get(_key(t))) for t in th]
    mid = _key(th[len(th) // 2])
    return [
        name,
        texture,
        str(m["points"]),
        str(m["truth_observed"]),
        _fmt(m["accuracy_median_m"], 100, 2),
        _fmt(m["completeness_median_m"], 100, 2),
        _fmt(m["precision"].get(mid)),
        _fmt(m["recall"].get(mid)),
        *f,
    ]


def _line(cells: list[str], widths: list[int]) -> str:
    return "  ".join(c.ljust(w) if i < 2 else c.rjust(w) for i, (c, w) in enumerate(zip(cells, widths)))


def format_eval(result: dict[str, Any]) -> str:
    """Plain-text tables of an `evaluate_points` / `evaluate_mesh` result, or of an `evaluate_run` result
    (one table per evaluated product). Accuracy and completeness medians in cm; P, R at the middle
    threshold; F over observed truth."""
    if "overall" in result:
        sections = [("", result)]
    else:
        sections = [(k, result[k]) for k in ("fused", "mesh") if result.get(k)]
        if not sections:
            return "no dense output to evaluate\n" + "".join(f"  {w}\n" for w in result.get("warnings", []))
    lines: list[str] = []
    for title, r in sections:
        th = r["thresholds_m"]
        mid = _key(th[len(th) // 2])
        head = ["region", "texture", "points", "truth obs", "acc med", "cmp med", f"P@{mid}", f"R@{mid}"]
        head += [f"F@{_key(t)}" for t in th]
        rows = [_rows("overall", "", r["overall"], th)]
        rows += [_rows(t, "(pooled)", m, th) for t, m in r.get("textures", {}).items()]
        rows += [_rows(b["band"], b["texture"], b, th) for b in r.get("bands", [])]
        rows += [
            _rows(f"part {p}", "", m, th)
            for p, m in r.get("parts", {}).items()
            if m["points"] or m["truth_observed"]
        ]
        widths = [max(len(x[i]) for x in [head, *rows]) for i in range(len(head))]

        c = r["counts"]
        label = f"{title}: " if title else ""
        lines.append(
            f"{label}{c['evaluated_points']} of {c['input_points']} points evaluated "
            f"({c['excluded_ground']} ground, {c['excluded_outside_region']} outside the region excluded); "
            f"{c['truth_observed']} of {c['truth_samples']} truth samples observed"
        )
        lines.append(_line(head, widths))
        lines.append("  ".join("-" * w for w in widths))
        lines.extend(_line(x, widths) for x in rows)
        lines.append("accuracy / completeness medians in cm; F over the observed truth")
        lines.append("")
    return "\n".join(lines)
