"""Neighbour selection for dense stereo (recon/dense_views.py): the far-field neighbour that gives the
distant part of a view a long baseline, against geometry built by hand (points, cameras, angles)."""

from __future__ import annotations

import numpy as np
import pytest

from aerial_common.frames import look_at
from recon.dense_views import View, ViewSelectionConfig, _angle_deg, select_neighbours


def _view(name: str, centre, target, ids) -> View:
    K = np.array([[250.0, 0, 159.5], [0, 250.0, 119.5], [0, 0, 1]])
    return View(name, K, 320, 240, look_at(centre, target).matrix(), np.asarray(ids, dtype=np.int64))


def _scene(far_y_m: float = 20.0) -> tuple[np.ndarray, list[View]]:
    """A near wall (y = 5) and a far wall (y = far_y_m), cameras on a vertical line at x = 0 looking
    along +y: the near wall caps the regular neighbours' baseline, the far wall wants a longer one."""
    rng = np.random.default_rng(3)
    near = np.column_stack([rng.uniform(-2, 2, 300), np.full(300, 5.0), rng.uniform(-1, 1, 300)])
    far = np.column_stack([rng.uniform(-8, 8, 300), np.full(300, far_y_m), rng.uniform(-6, 6, 300)])
    pts = np.vstack([near, far])
    ids = np.arange(len(pts))
    views = [_view(f"z{z:+.1f}", (0, 0, z), (0, 10, z), ids) for z in (0.0, 0.5, 1.0, 1.5, 3.0, 5.0, 8.0)]
    return pts, views


def _far_angle(pts: np.ndarray, views: list[View], a: str, b: str, y: float) -> float:
    by = {v.name: v for v in views}
    p = pts[np.isclose(pts[:, 1], y)]
    return float(np.median(_angle_deg(p - by[a].centre_m, p - by[b].centre_m)))


def test_far_neighbour_adds_a_long_baseline_for_the_far_surface() -> None:
    pts, views = _scene()
    regular = select_neighbours(views, pts, ViewSelectionConfig(num_neighbors=2, far_neighbors=0))
    cfg = ViewSelectionConfig(num_neighbors=2, far_neighbors=1, far_depth_percentile=75.0)
    sel = select_neighbours(views, pts, cfg, roi_margin_m=25.0)
    reg_names = [n.name for n in regular.neighbours["z+0.0"]]
    names = [n.name for n in sel.neighbours["z+0.0"]]
    assert names[:2] == reg_names  # the regular neighbours stay, best first
    assert len(names) == 3
    far = sel.neighbours["z+0.0"][2]
    # At 20 m the regular neighbours (≤ 1.5 m: the near wall at 5 m caps them at 20°) triangulate at
    # ≤ 4.3°; the far one at 15° ± the score's width, within the far gate and `far_min_gain` wider.
    widest = max(_far_angle(pts, views, "z+0.0", n, 20.0) for n in reg_names)
    assert widest < 4.5
    assert far.name in ("z+5.0", "z+3.0")
    assert far.triangulation_deg == pytest.approx(_far_angle(pts, views, "z+0.0", far.name, 20.0), abs=0.5)
    assert cfg.far_min_gain * widest <= far.triangulation_deg <= cfg.far_max_triangulation_deg
    # The near wall seen from z+5.0 is 45° off: the regular gates would never take it.
    assert far.name not in [n.name for n in regular.neighbours["z+0.0"]]


def test_far_points_outside_the_cameras_box_are_not_used() -> None:
    # The far wall 20 m out is 10 m past the cameras' box grown by 10 m: fusion would crop it.
    pts, views = _scene()
    cfg = ViewSelectionConfig(num_neighbors=2, far_neighbors=1, far_depth_percentile=75.0)
    sel = select_neighbours(views, pts, cfg, roi_margin_m=10.0)
    assert len(sel.neighbours["z+0.0"]) == 2
    wide = select_neighbours(views, pts, cfg, roi_margin_m=25.0)
    assert len(wide.neighbours["z+0.0"]) == 3


def test_no_far_neighbour_when_the_regular_ones_are_wide_enough() -> None:
    # The far wall at 7 m: the regular neighbours already triangulate it at 8-12°, and 1.5x wider is
    # past the far gate (the candidates at 3 m and more see it at > 23°).
    pts, views = _scene(far_y_m=7.0)
    cfg = ViewSelectionConfig(num_neighbors=2, far_neighbors=1, far_max_triangulation_deg=20.0)
    sel = select_neighbours(views, pts, cfg, roi_margin_m=10.0)
    assert len(sel.neighbours["z+0.0"]) == 2


def test_far_neighbours_off_is_the_regular_selection() -> None:
    pts, views = _scene()
    off = select_neighbours(views, pts, ViewSelectionConfig(far_neighbors=0))
    for name, nbrs in off.neighbours.items():
        assert len(nbrs) <= ViewSelectionConfig().num_neighbors
        assert all(n.triangulation_deg <= 20.0 for n in nbrs), name


def test_far_config_is_validated() -> None:
    from aerial_common.config import from_dict

    with pytest.raises(Exception, match="far_max_triangulation_deg"):
        from_dict({"min_triangulation_deg": 10.0, "far_max_triangulation_deg": 5.0}, ViewSelectionConfig)


def _ring(step_deg: float, n: int) -> tuple[np.ndarray, list[View]]:
    """A tower (sparse points on a 2 m cylinder) and n cameras on a circle 9 m from its axis (7 m from
    the surface) looking at it, `step_deg` apart: the contour of an inspection flight. Each view
    observes the points on its side of the tower."""
    rng = np.random.default_rng(4)
    a = rng.uniform(0, 2 * np.pi, 3000)
    pts = np.column_stack([2.0 * np.cos(a), 2.0 * np.sin(a), rng.uniform(-3, 3, a.size)])
    views = []
    for k in range(n):
        b = np.radians(step_deg * k)
        c = np.array([9.0 * np.cos(b), 9.0 * np.sin(b), 0.0])
        facing = np.cos(a - b) > 0.3
        views.append(_view(f"v{k:02d}", c, (0.0, 0.0, 0.0), np.nonzero(facing)[0]))
    return pts, views


def _surface_angle(views: list[View], a: str, b: str) -> float:
    """Triangulation angle at the tower surface point facing view a."""
    by = {v.name: v for v in views}
    p = by[a].centre_m * (2.0 / 9.0)
    return float(_angle_deg(p - by[a].centre_m, p - by[b].centre_m))


def test_sparse_flight_views_take_wide_neighbours() -> None:
    # 20° apart at 9 m from the axis: ~24° at the surface, past the preferred 20° gate for every pair.
    pts, views = _ring(20.0, 8)
    strict = ViewSelectionConfig(wide_max_triangulation_deg=20.0)
    assert len(select_neighbours(views, pts, strict).no_neighbours) == len(views)
    cfg = ViewSelectionConfig()
    sel = select_neighbours(views, pts, cfg)
    assert not sel.no_neighbours and sorted(sel.wide) == sorted(v.name for v in views)
    for v in views:
        nbrs = sel.neighbours[v.name]
        # The nearest ring neighbours (one each side, one for the ends): the narrowest the flight has.
        k = int(v.name[1:])
        expected = {f"v{j:02d}" for j in (k - 1, k + 1) if 0 <= j < len(views)}
        assert {n.name for n in nbrs} == expected, v.name
        for n in nbrs:
            assert 20.0 < _surface_angle(views, v.name, n.name) <= cfg.wide_max_triangulation_deg


def test_dense_flights_select_as_without_the_wide_gate() -> None:
    # 8° apart (~10° at the surface): the preferred gate holds, the wide one changes nothing.
    pts, views = _ring(8.0, 10)
    off = select_neighbours(views, pts, ViewSelectionConfig(wide_max_triangulation_deg=20.0))
    sel = select_neighbours(views, pts, ViewSelectionConfig())
    assert not sel.wide and sel.neighbours == off.neighbours and len(sel.neighbours) == len(views)


def test_wide_gate_is_validated() -> None:
    from aerial_common.config import from_dict

    with pytest.raises(Exception, match="wide_max_triangulation_deg"):
        from_dict({"wide_max_triangulation_deg": 15.0}, ViewSelectionConfig)
