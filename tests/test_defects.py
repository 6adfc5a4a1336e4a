"""Injected defects: ground truth on the surface, sizes and categories, and visible in rendered frames."""

from __future__ import annotations

import json
import math

import numpy as np
import open3d as o3d
import pytest

from aerial_common.config import from_dict
from aerial_common.errors import ConfigError
from aerial_common.frames import look_at
from flightsim.sensors.camera import Camera, CameraConfig
from flightsim.world.defects import (
    CATEGORIES,
    Defect,
    DefectConfig,
    blade_frame,
    blade_local_coords,
    decal,
    inject_defects,
)
from flightsim.world.scene import SceneConfig, build_scene
from flightsim.world.structure import PART_BLADE, PART_TOWER, StructureConfig, build_turbine


@pytest.fixture(scope="module")
def structure():
    return build_turbine(StructureConfig())


@pytest.fixture(scope="module")
def defects(structure):
    return inject_defects(structure, DefectConfig(count_per_category=4), np.random.default_rng(21))


def test_blade_frames_invert_the_structure_builder(structure):
    cfg = structure.config
    n_section = 24  # as flightsim.world.structure._blade builds it
    heading = math.radians(cfg.rotor_heading_deg)
    for k in range(3):
        idx = np.unique(structure.mesh.faces[structure.face_part == PART_BLADE + k])
        sphi = blade_local_coords(structure, k, np.asarray(structure.mesh.vertices)[idx])
        tip = np.argmax(sphi[:, 0])  # the builder's tip vertex, 5 cm beyond the last section
        assert sphi[tip, 0] == pytest.approx(1.0 + 0.05 / cfg.blade_length_m, abs=1e-9)
        rings = np.delete(sphi, tip, axis=0)
        assert rings[:, 0].min() == pytest.approx(0.0, abs=1e-9)
        assert rings[:, 0].max() == pytest.approx(1.0, abs=1e-9)
        # Section angles are the builder's φ grid (multiples of 2π/24), leading edge φ = 0.
        steps = rings[:, 1] / (2 * math.pi / n_section)
        np.testing.assert_allclose(steps, np.round(steps), atol=1e-6)
        # Feathered blades: the chord (leading edge, local +x) points along the rotor axis, to the front.
        rot, _ = blade_frame(structure, k)
        assert rot @ [1.0, 0.0, 0.0] @ [math.cos(heading), math.sin(heading), 0.0] > 0.99


def test_defects_lie_on_the_surface_with_outward_unit_normals(structure, defects):
    pts = np.array([d.position_m for d in defects])
    dist = structure.raycasting_scene.compute_distance(o3d.core.Tensor(pts.astype(np.float32))).numpy()
    assert dist.max() < 0.01
    for d in defects:
        n = np.asarray(d.normal)
        p = np.asarray(d.position_m)
        assert np.linalg.norm(n) == pytest.approx(1.0, abs=1e-9)
        if d.part_id == PART_TOWER:
            radial = np.array([*(p[:2] - structure.axis_xy_m), 0.0])
            assert n @ radial / np.linalg.norm(radial) > 0.95
        else:
            # Outward from the blade's section centre at that span.
            rot, hub = blade_frame(structure, d.part_id - PART_BLADE)
            local = rot.T @ (p - hub)
            centre = hub + rot @ np.array([0.0, 0.0, local[2]])
            assert n @ (p - centre) > 0.0


def test_sizes_severities_ids_and_categories(defects):
    assert [d.id for d in defects] == [f"D{i + 1:03d}" for i in range(len(defects))]
    assert {d.category for d in defects} == set(CATEGORIES)
    assert all(0.05 <= d.extent_m <= 0.5 for d in defects)
    assert all(isinstance(d.severity, int) and 1 <= d.severity <= 5 for d in defects)
    # Severity sets the size band: a grade-5 mark is never smaller than a grade-1 one.
    sizes = {s: [d.extent_m for d in defects if d.severity == s] for s in range(1, 6)}
    present = [s for s in sizes if sizes[s]]
    assert max(sizes[present[0]]) <= min(sizes[present[-1]])


def test_a_modest_total_count_still_covers_every_category(structure):
    got = inject_defects(structure, DefectConfig(total_count=5), np.random.default_rng(0))
    assert sorted(d.category for d in got) == sorted(CATEGORIES)


def test_leading_edge_erosion_and_tower_height_band(structure):
    cfg = DefectConfig(count_per_category=5, tower_z_range_m=(10.0, 30.0), blade_fraction=0.3)
    got = inject_defects(structure, cfg, np.random.default_rng(5))
    for d in got:
        if d.category == "erosion":
            assert d.part_id >= PART_BLADE
            s, phi = blade_local_coords(structure, d.part_id - PART_BLADE, np.array([d.position_m]))[0]
            assert abs(phi) < math.radians(25.0)
            assert cfg.erosion_span_range[0] - 0.03 <= s <= cfg.erosion_span_range[1] + 0.03
        if d.part_id == PART_TOWER:
            assert 10.0 <= d.position_m[2] <= 30.0
    assert any(d.part_id == PART_TOWER for d in got) and any(d.part_id >= PART_BLADE for d in got)


def test_min_separation_between_defect_edges(defects):
    cfg = DefectConfig()
    for i, a in enumerate(defects):
        for b in defects[i + 1 :]:
            gap = np.linalg.norm(np.subtract(a.position_m, b.position_m)) - 0.5 * (a.extent_m + b.extent_m)
            assert gap > cfg.min_separation_m - 1e-9


def test_injection_is_reproducible_and_round_trips_through_json(structure, defects):
    again = inject_defects(structure, DefectConfig(count_per_category=4), np.random.default_rng(21))
    assert again == defects
    other = inject_defects(structure, DefectConfig(count_per_category=4), np.random.default_rng(22))
    assert other != defects
    text = json.dumps([d.to_dict() for d in defects])
    assert [Defect.from_dict(x) for x in json.loads(text)] == defects


def test_config_is_validated(structure):
    with pytest.raises(ConfigError, match="size_range_m"):
        from_dict({"size_range_m": [0.4, 0.1]}, DefectConfig)
    with pytest.raises(ConfigError, match="erosion"):
        from_dict({"parts": ["tower"]}, DefectConfig)
    with pytest.raises(ConfigError, match="not one of"):
        from_dict({"categories": ["dent"]}, DefectConfig)
    assert inject_defects(structure, DefectConfig(total_count=0), np.random.default_rng(0)) == []


@pytest.mark.parametrize("category", CATEGORIES)
def test_decal_covers_its_centre_and_stays_within_its_extent(category):
    d = Defect("D001", category, 3, (0.0, 0.0, 0.0), (1.0, 0.0, 0.0), 0.3, "tower", PART_TOWER, 1234)
    px = 0.002
    rgb, alpha = decal(d, px)
    n = (alpha.shape[0] - 1) // 2
    assert alpha[n, n] > 0.3
    yy, xx = np.mgrid[-n : n + 1, -n : n + 1] * px
    outside = np.hypot(xx, yy) > 0.5 * d.extent_m + 0.01
    assert alpha[outside].max(initial=0.0) < 0.1
    assert rgb.shape == (*alpha.shape, 3) and 0.0 <= rgb.min() and rgb.max() <= 1.0


def test_every_defect_is_visible_at_its_projected_pixel(structure, defects):
    """A camera 4 m off each defect, along its normal, sees a colour change at the defect's pixel
    compared with the same scene (same seed) without defects."""
    cfg = SceneConfig(preset="white")
    with_defects = build_scene(structure, cfg, np.random.default_rng(3), defects)
    without = build_scene(structure, cfg, np.random.default_rng(3), ())
    cam = Camera(CameraConfig(width=96, height=96, fx_px=521.0, fy_px=521.0))
    for d in defects:
        p, n = np.asarray(d.position_m), np.asarray(d.normal)
        up = (0.0, 0.0, 1.0) if abs(n[2]) < 0.9 else (1.0, 0.0, 0.0)
        pose = look_at(p + 4.0 * n, p, up=up)
        uv, depth, valid = cam.project(p[None, :], pose)
        assert valid[0] and depth[0] == pytest.approx(4.0, abs=1e-6)
        a = cam.render(with_defects, pose).image_rgb.astype(int)
        b = cam.render(without, pose).image_rgb.astype(int)
        i, j = np.round(uv[0]).astype(int)
        change = np.abs(a - b).sum(axis=2)[j - 1 : j + 2, i - 1 : i + 2].max()
        assert change > 40, f"{d.id} ({d.category}, {d.extent_m:.2f} m) barely visible: {change}"
        # Away from the mark nothing changed.
        far = np.abs(a - b).sum(axis=2)
        yy, xx = np.mgrid[0:96, 0:96]
        radius_px = 0.5 * d.extent_m / 4.0 * 521.0 + 3
        assert far[np.hypot(xx - uv[0, 0], yy - uv[0, 1]) > radius_px].max(initial=0) <= 3
