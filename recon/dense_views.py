"""Source-view selection for dense stereo: for each registered (reference) view, the few neighbour views
to match against, and the depth range to search, from the sparse model alone.

Geometry is in the site frame (z up, metres); cameras are OpenCV (x right, y down, z forward), poses
4x4 `world_from_cam`, intrinsics K in the OpenCV pixel-centre convention. Pure numpy: the pycolmap
reading lives in recon/depth.py (`read_views`).

Scoring follows MVSNet's view selection (Yao et al., ECCV 2018): a pair scores the sum, over the sparse
points both views observe, of a piecewise Gaussian of the point's triangulation angle θ,
exp(-(θ - θ0)² / (2σ²)) with σ = σ_below under θ0 and σ_above over it. Hard gates before scoring:
- the median shared-point angle at least `min_triangulation_deg` (smaller: depth is noise);
- the angle at the nearest surface (the largest shared-point angle, and the angle at the view's near
  depth on its optical axis) at most `max_triangulation_deg`: an inspection view sees the structure near
  and the terrain far, and a baseline chosen for the far points alone is far too wide for the structure
  (the images too different, the disparity search too wide) — worse, a white structure has hardly any
  sparse points, so only the near depth speaks for it. A view with no neighbour under it (a flight
  with frames sparser than the sample's: one every 3 m at 7 m is ~24° at the structure) takes the ones
  under `wide_max_triangulation_deg` instead, still best-scored (the narrowest first); SGBM on such a
  rectified pair matches fewer pixels, each more precisely (synthetic textured tower, one pair: 10°
  0.26 % median depth error on 84 % of the tower's pixels, 20° 0.18 % on 68 %, 30° 0.15 % on 49 %);
- the optical axes within `max_view_angle_deg`, and the baseline at least `min_baseline_axis_deg` from
  either optical axis (rectification turns each image plane parallel to the baseline).
A view that shares too few sparse points with every candidate falls back to the same angle gates at one
scene point: its optical axis at the geometric mean of its depth range, which must project into the
neighbour's image.

Far-field neighbours (`far_neighbors`): the nearest-surface gate keeps every regular neighbour's
baseline short, and depth error grows with depth² over the baseline — on the sample the textured base
is seen only from the transit views ~19 m out, whose near end is the ground a few metres ahead, and
their regular neighbours (1.4-2 m, 4-6° there) gave 7-12 cm median pair error on the foundation where
5.6 m ones (16°) gave 3.6-4.6 cm (view agent2/000119, SGBM against the true surface). So each view
may get extra neighbours scored on the shared sparse points around its far depth (a percentile of
its own points' depths, only points inside the cameras' box grown by `dense.roi_margin_m`, which is
all fusion keeps) around `far_best_triangulation_deg`, with the nearest-surface gate left out, when
they triangulate those points `far_min_gain` times wider than the regular neighbours. Their matches
on the near part are wrong or outside their disparity window; the pair combination (recon/depth.py,
weighted by baseline²) and the consistency filter drop them.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from aerial_common.config import spec

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]


@dataclass(frozen=True)
class ViewSelectionConfig:
    num_neighbors: int = spec(
        3, lo=1, hi=16, doc="source views per reference view (SGBM pairs per map; measured: 3 beats 2)"
    )
    min_triangulation_deg: float = spec(
        1.5, lo=0.1, hi=45.0, doc="median shared-point triangulation angle at least (smaller: depth is noise)"
    )
    max_triangulation_deg: float = spec(
        20.0,
        lo=1.0,
        hi=90.0,
        doc="triangulation angle at the nearest surface (nearest shared point, and the view's near depth "
        "on its axis) at most: larger, the images look too different for block matching and the "
        "disparity search gets wide",
    )
    wide_max_triangulation_deg: float = spec(
        40.0,
        lo=1.0,
        hi=90.0,
        doc="a view with no neighbour under max_triangulation_deg takes its neighbours under this instead "
        "(equal to it: off): a flight with a frame every 3 m at 7 m from the structure has none closer "
        "than ~24°, and SGBM on the rectified pair still measures there (fewer pixels, each more precise)",
    )
    best_triangulation_deg: float = spec(6.0, lo=0.5, hi=45.0, doc="θ0 of the score (MVSNet: 5)")
    sigma_below_deg: float = spec(1.5, lo=0.1, hi=45.0, doc="score width under θ0 (MVSNet: 1)")
    sigma_above_deg: float = spec(10.0, lo=0.1, hi=90.0, doc="score width over θ0 (MVSNet: 10)")
    max_view_angle_deg: float = spec(35.0, lo=1.0, hi=90.0, doc="angle between the optical axes at most")
    min_baseline_axis_deg: float = spec(
        60.0,
        lo=0.0,
        hi=89.0,
        doc="baseline at least this far from either optical axis: rectification turns each image plane "
        "parallel to the baseline, by 90° minus this at most",
    )
    far_neighbors: int = spec(
        1,
        lo=0,
        hi=8,
        doc="extra long-baseline neighbours for the far part of the view (0: off): depth error grows with "
        "depth² over the baseline, and the neighbours above, chosen for the nearest surface, are a short "
        "baseline at the far one",
    )
    far_depth_percentile: float = spec(
        50.0, lo=0.0, hi=100.0, doc="the view's far depth: this percentile of its sparse points' depths"
    )
    far_depth_ratio: float = spec(
        1.5, lo=1.01, hi=10.0, doc="a far neighbour is scored on the shared points within this ratio of it"
    )
    far_best_triangulation_deg: float = spec(
        15.0, lo=0.5, hi=45.0, doc="θ0 of the far score, at the far points"
    )
    far_sigma_deg: float = spec(
        4.0, lo=0.1, hi=45.0, doc="width of the far score each side of its θ0 (wider fails in matching)"
    )
    far_max_triangulation_deg: float = spec(
        25.0, lo=1.0, hi=90.0, doc="median angle at the far points at most (wider: block matching fails)"
    )
    far_min_gain: float = spec(
        1.5,
        lo=1.0,
        hi=10.0,
        doc="a far neighbour is added only when its angle at the far points is this many times the widest "
        "regular neighbour's (else the regular ones already triangulate the far part)",
    )
    min_shared_points: int = spec(8, lo=1, hi=10000, doc="fewer shared sparse points: geometric fallback")
    min_view_points: int = spec(5, lo=1, hi=10000, doc="sparse points a view must see for its depth range")
    depth_percentiles: tuple[float, ...] = spec(
        (2.0, 98.0), doc="(low, high) percentiles of the view's sparse-point depths for its depth range"
    )
    depth_margin: float = spec(0.25, lo=0.0, hi=0.95, doc="depth range widened by this fraction each way")
    depth_min_m: float | None = spec(
        None, lo=0.01, hi=1e5, doc="fixed near limit instead of the sparse points' (None: from points)"
    )
    depth_max_m: float | None = spec(None, lo=0.02, hi=1e6, doc="fixed far limit (None: from points)")

    def validate(self) -> None:
        if self.min_triangulation_deg >= self.max_triangulation_deg:
            raise ValueError("min_triangulation_deg must be below max_triangulation_deg")
        if self.wide_max_triangulation_deg < self.max_triangulation_deg:
            raise ValueError("wide_max_triangulation_deg must be at least max_triangulation_deg")
        if self.min_triangulation_deg >= self.far_max_triangulation_deg:
            raise ValueError("min_triangulation_deg must be below far_max_triangulation_deg")
        lo_hi = self.depth_percentiles
        if len(lo_hi) != 2 or not 0.0 <= lo_hi[0] < lo_hi[1] <= 100.0:
            raise ValueError("depth_percentiles must be (low, high) with 0 <= low < high <= 100")
        if self.depth_min_m is not None and self.depth_max_m is not None:
            if self.depth_min_m >= self.depth_max_m:
                raise ValueError("depth_min_m must be below depth_max_m")


@dataclass(frozen=True, eq=False)
class View:
    """A registered, undistorted (pinhole) view: name = image name in the workspace, K OpenCV."""

    name: str
    K: F64
    width: int
    height: int
    world_from_cam: F64
    point_ids: I64 = field(default_factory=lambda: np.zeros(0, np.int64))  # sparse points it observes

    @property
    def centre_m(self) -> F64:
        return self.world_from_cam[:3, 3]

    @property
    def axis(self) -> F64:
        return self.world_from_cam[:3, 2]

    def depths_m(self, points_m: F64) -> F64:
        """Depth (along +z_cam) of world points in this camera."""
        R, c = self.world_from_cam[:3, :3], self.world_from_cam[:3, 3]
        return (np.asarray(points_m, dtype=float) - c) @ R[:, 2]

    def project(self, points_m: F64) -> tuple[F64, F64]:
        """(pixels (N, 2) OpenCV, depth (N,)) of world points."""
        R, c = self.world_from_cam[:3, :3], self.world_from_cam[:3, 3]
        x = (np.asarray(points_m, dtype=float) - c) @ R
        z = x[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = (x @ self.K.T)[:, :2] / z[:, None]
        return uv, z


@dataclass(frozen=True)
class Neighbour:
    name: str
    score: float
    triangulation_deg: float  # median over the shared points (or at the fallback scene point)
    shared_points: int


@dataclass(frozen=True)
class Selection:
    neighbours: dict[
        str, list[Neighbour]
    ]  # reference name -> its neighbours, best first (only views with any)
    depth_range_m: dict[str, tuple[float, float]]  # reference name -> (near, far) along +z_cam
    no_neighbours: list[str]  # views with a depth range but no usable neighbour
    no_depth_range: list[str]  # views that see too few sparse points (and no fixed range configured)
    fallback: list[str]  # views whose neighbours came from the geometric fallback
    wide: list[str] = field(default_factory=list)  # views that needed the wide nearest-surface gate

    def pairs(self) -> int:
        return sum(len(v) for v in self.neighbours.values())


def _angle_deg(a: F64, b: F64) -> F64:
    """Angle between row vectors (broadcast), degrees."""
    na = np.linalg.norm(a, axis=-1)
    nb = np.linalg.norm(b, axis=-1)
    with np.errstate(divide="ignore", invalid="ignore"):
        c = np.sum(a * b, axis=-1) / (na * nb)
    return np.degrees(np.arccos(np.clip(np.nan_to_num(c, nan=1.0), -1.0, 1.0)))


def depth_range(view: View, points_m: F64, cfg: ViewSelectionConfig) -> tuple[float, float] | None:
    """(near, far) in metres along +z_cam from the view's own sparse points, widened by the margin;
    configured fixed limits override either end. None: too few points and no fixed range."""
    near, far = cfg.depth_min_m, cfg.depth_max_m
    if near is None or far is None:
        if view.point_ids.size < cfg.min_view_points:
            return None
        z = view.depths_m(points_m[view.point_ids])
        z = z[z > 0]
        if z.size < cfg.min_view_points:
            return None
        lo, hi = np.percentile(z, cfg.depth_percentiles)
        near = near if near is not None else float(lo) * (1.0 - cfg.depth_margin)
        far = far if far is not None else float(hi) * (1.0 + cfg.depth_margin)
    if not far > near > 0:
        return None
    return float(near), float(far)


def _covisibility(sets: Sequence[I64], num_points: int) -> NDArray[np.int64]:
    """(V, V) number of sparse points each pair of views both observe."""
    from scipy.sparse import csr_matrix

    rows = np.concatenate([np.full(s.size, k) for k, s in enumerate(sets)] or [np.zeros(0, int)])
    cols = np.concatenate(list(sets) or [np.zeros(0, int)])
    a = csr_matrix((np.ones(rows.size), (rows, cols)), shape=(len(sets), max(num_points, 1)))
    return np.asarray((a @ a.T).toarray(), dtype=np.int64)


def _score(
    theta_deg: F64,
    cfg: ViewSelectionConfig,
    best_deg: float | None = None,
    sigmas_deg: tuple[float, float] | None = None,
) -> float:
    """MVSNet's piecewise Gaussian summed over the angles, around `best_deg` with widths `sigmas_deg`
    (below, above) (defaults: cfg's θ0 and widths)."""
    best = cfg.best_triangulation_deg if best_deg is None else best_deg
    below, above = (cfg.sigma_below_deg, cfg.sigma_above_deg) if sigmas_deg is None else sigmas_deg
    sigma = np.where(theta_deg <= best, below, above)
    return float(np.sum(np.exp(-((theta_deg - best) ** 2) / (2.0 * sigma**2))))


def _gates(ref: View, others: Sequence[View], cfg: ViewSelectionConfig) -> NDArray[np.bool_]:
    """Pose-only gates: optical-axis angle and baseline direction (vectorised over `others`)."""
    axes = np.array([o.axis for o in others])
    base = np.array([o.centre_m for o in others]) - ref.centre_m
    ok = _angle_deg(axes, ref.axis[None, :]) <= cfg.max_view_angle_deg
    ok &= np.linalg.norm(base, axis=1) > 1e-6
    for ax in (ref.axis[None, :], axes):
        a = _angle_deg(base, ax)
        ok &= np.minimum(a, 180.0 - a) >= cfg.min_baseline_axis_deg
    return ok


def select_neighbours(
    views: Sequence[View], points_m: F64, cfg: ViewSelectionConfig, roi_margin_m: float = 0.0
) -> Selection:
    """Neighbours and depth ranges for every view (see the module docstring)."""
    points_m = np.asarray(points_m, dtype=float).reshape(-1, 3)
    neighbours: dict[str, list[Neighbour]] = {}
    ranges: dict[str, tuple[float, float]] = {}
    no_nbr, no_range, fallback, wide = [], [], [], []
    sets = [np.unique(v.point_ids) for v in views]
    shared_counts = _covisibility(sets, len(points_m))
    in_roi = np.ones(len(points_m), bool)
    if roi_margin_m > 0 and views:
        centres = np.array([v.centre_m for v in views])
        lo, hi = centres.min(axis=0) - roi_margin_m, centres.max(axis=0) + roi_margin_m
        in_roi = np.all((points_m >= lo) & (points_m <= hi), axis=1)
    for i, ref in enumerate(views):
        rng = depth_range(ref, points_m, cfg)
        if rng is None:
            no_range.append(ref.name)
            continue
        ranges[ref.name] = rng
        others = [j for j in range(len(views)) if j != i]
        if not others:
            no_nbr.append(ref.name)
            continue
        gated = [j for j, ok in zip(others, _gates(ref, [views[j] for j in others], cfg)) if ok]
        # The nearest surface the view sees (un-widened near end) on its optical axis: the structure,
        # which sparse points often miss (white tower) while the far terrain is full of them.
        near_point = ref.centre_m + ref.axis * rng[0] / (1.0 - cfg.depth_margin)
        near_theta = np.zeros(len(views))
        if gated:
            centres = np.array([views[j].centre_m for j in gated])
            near_theta[gated] = _angle_deg(near_point - ref.centre_m, near_point[None, :] - centres)
        cands: list[Neighbour] = []
        # The preferred nearest-surface gate first; only a view with no neighbour under it (frames
        # sparser than ~20° at the structure) tries the wide one, so denser flights select as before.
        for max_tri in dict.fromkeys((cfg.max_triangulation_deg, cfg.wide_max_triangulation_deg)):
            for j in gated:
                if shared_counts[i, j] < cfg.min_shared_points:
                    continue
                shared = np.intersect1d(sets[i], sets[j], assume_unique=True)
                p = points_m[shared]
                theta = _angle_deg(p - ref.centre_m, p - views[j].centre_m)
                med = float(np.median(theta))
                near = max(float(np.max(theta)), float(near_theta[j]))
                if med >= cfg.min_triangulation_deg and near <= max_tri:
                    cands.append(Neighbour(views[j].name, _score(theta, cfg), med, int(shared.size)))
            if not cands:
                cands = _fallback(ref, [views[j] for j in gated], rng, cfg, max_tri)
                if cands:
                    fallback.append(ref.name)
            if cands:
                if max_tri > cfg.max_triangulation_deg:
                    wide.append(ref.name)
                break
        if not cands:
            no_nbr.append(ref.name)
            continue
        cands.sort(key=lambda n: (-n.score, n.name))
        chosen = cands[: cfg.num_neighbors]
        if cfg.far_neighbors > 0:
            chosen += _far(i, views, points_m, sets, shared_counts, gated, chosen, in_roi, cfg)
        neighbours[ref.name] = chosen
    return Selection(neighbours, ranges, no_nbr, no_range, fallback, wide)


def _far(
    i: int,
    views: Sequence[View],
    points_m: F64,
    sets: Sequence[I64],
    shared_counts: NDArray[np.int64],
    gated: Sequence[int],
    chosen: Sequence[Neighbour],
    in_roi: NDArray[np.bool_],
    cfg: ViewSelectionConfig,
) -> list[Neighbour]:
    """Long-baseline neighbours for the far part of view i: scored like the regular ones but only on
    the shared sparse points near the view's far depth (so the neighbour sees them), around a wider θ0,
    with the nearest-surface gate left out — the near part of such a pair mismatches or falls outside
    its disparity window, and the pair combination and the consistency filter drop it there. Added
    only where they triangulate the far points `far_min_gain` times wider than the regular
    neighbours do. Far points are those inside `in_roi` (the cameras' box grown by the margin) only:
    far terrain beyond it would be matched only for fusion to crop it."""
    ref = views[i]
    own = sets[i][in_roi[sets[i]]]
    if own.size < cfg.min_view_points:
        return []
    z_own = ref.depths_m(points_m[own])
    front = z_own > 0
    if np.count_nonzero(front) < cfg.min_view_points:
        return []
    z_far = float(np.percentile(z_own[front], cfg.far_depth_percentile))
    far_ids = own[front & (z_own >= z_far / cfg.far_depth_ratio) & (z_own <= z_far * cfg.far_depth_ratio)]
    if far_ids.size < cfg.min_shared_points:
        return []
    by_name = {v.name: j for j, v in enumerate(views)}
    taken = {n.name for n in chosen}

    def far_angles(j: int) -> F64:
        shared = np.intersect1d(far_ids, sets[j], assume_unique=True)
        p = points_m[shared]
        return _angle_deg(p - ref.centre_m, p - views[j].centre_m)

    # The widest regular neighbour at the far points (a fallback neighbour: at its one scene point).
    widest = 0.0
    for n in chosen:
        theta = far_angles(by_name[n.name])
        widest = max(widest, float(np.median(theta)) if theta.size else n.triangulation_deg)
    lowest = max(cfg.min_triangulation_deg, cfg.far_min_gain * widest)
    cands = []
    for j in gated:
        if views[j].name in taken or shared_counts[i, j] < cfg.min_shared_points:
            continue
        theta = far_angles(j)
        if theta.size < cfg.min_shared_points:
            continue
        med = float(np.median(theta))
        if not lowest <= med <= cfg.far_max_triangulation_deg:
            continue
        score = _score(theta, cfg, cfg.far_best_triangulation_deg, (cfg.far_sigma_deg, cfg.far_sigma_deg))
        cands.append(Neighbour(views[j].name, score, med, int(theta.size)))
    cands.sort(key=lambda n: (-n.score, n.name))
    return cands[: cfg.far_neighbors]


def _fallback(
    ref: View, others: Sequence[View], rng: tuple[float, float], cfg: ViewSelectionConfig, max_tri: float
) -> list[Neighbour]:
    """Angle gates at one scene point on the reference's optical axis (geometric mean depth of its
    range, which for a range from sparse points sits near their median) that must project inside the
    neighbour's image; `max_tri` is the nearest-surface gate in force."""
    point = ref.centre_m + ref.axis * math.sqrt(rng[0] * rng[1])
    out = []
    for o in others:
        theta = float(_angle_deg(point - ref.centre_m, point - o.centre_m))
        if not cfg.min_triangulation_deg <= theta <= max_tri:
            continue
        uv, z = o.project(point[None, :])
        if not (z[0] > 0 and 0 <= uv[0, 0] < o.width and 0 <= uv[0, 1] < o.height):
            continue
        out.append(Neighbour(o.name, _score(np.array([theta]), cfg), theta, 0))
    return out
