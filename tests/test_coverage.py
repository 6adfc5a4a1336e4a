"""Coverage metric: analytic cases on a cylinder (incidence, range, GSD, occlusion) and the tower mission."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest
import trimesh

from aerial_common.frames import RigidTransform, body_from_cam, look_at
from flightsim.planning.coverage import (
    CoverageConfig,
    PinholeIntrinsics,
    camera_poses_from_reference,
    compute_coverage,
    planned_camera_poses,
    sample_inspected_surface,
)
from flightsim.planning.planner import PlannerConfig, plan_mission
from flightsim.planning.trajectory import SmoothTrajectory
from flightsim.world.structure import PART_TOWER, Structure, StructureConfig, build_turbine

R, D = 1.0, 10.0  # cylinder radius, camera distance from its axis
BAND = (-0.1, 0.1)  # thin band at the camera's height: rays are horizontal to within 0.6°
WIDE = PinholeIntrinsics.from_vertical_fov(800, 800, 120.0)


def _structure(*meshes: trimesh.Trimesh) -> Structure:
    mesh = trimesh.util.concatenate(list(meshes))
    part = np.concatenate([np.full(len(m.faces), k, dtype=np.int64) for k, m in enumerate(meshes)])
    return Structure(mesh=mesh, face_part=part, config=StructureConfig())


@pytest.fixture(scope="module")
def cylinder() -> Structure:
    return _structure(trimesh.creation.cylinder(radius=R, height=0.6, sections=512))


def _camera_at(azimuth_rad: float) -> np.ndarray:
    eye = D * np.array([math.cos(azimuth_rad), math.sin(azimuth_rad), 0.0])
    return look_at(eye, [0.0, 0.0, 0.0]).matrix()


def _azimuth(samples) -> np.ndarray:
    return np.abs(np.arctan2(samples.points_m[:, 1], samples.points_m[:, 0]))


def test_single_camera_incidence_range_and_far_side(cylinder: Structure) -> None:
    rng = np.random.default_rng(3)
    s = sample_inspected_surface(cylinder, 0.01, rng, z_range_m=BAND)
    assert len(s.points_m) > 5000
    phi = _azimuth(s)
    pose = _camera_at(0.0)
    loose = dict(max_distance_m=100.0, max_gsd_mm_per_px=1e4)

    # Incidence 90°: only line of sight limits (|cos| lets back faces through; the ray cast must stop them).
    rep = compute_coverage(cylinder, pose, WIDE, s, CoverageConfig(max_incidence_deg=90.0, **loose))
    assert rep.fraction_seen_1 == pytest.approx(math.acos(R / D) / math.pi, abs=0.01)
    assert rep.views[phi > math.acos(R / D) + 0.02].max() == 0  # the far side is not counted
    assert rep.fraction_seen_2 == 0.0

    # Incidence 60°: cos i(φ) = (D cos φ − R) / sqrt(D² + R² − 2DR cos φ).
    grid = np.linspace(0.0, math.pi / 2, 200001)
    cos_i = (D * np.cos(grid) - R) / np.sqrt(D**2 + R**2 - 2 * D * R * np.cos(grid))
    phi60 = grid[np.argmax(cos_i < 0.5)]
    rep = compute_coverage(cylinder, pose, WIDE, s, CoverageConfig(max_incidence_deg=60.0, **loose))
    assert rep.fraction_seen_1 == pytest.approx(phi60 / math.pi, abs=0.01)

    # Range 9.5 m: |c − p|² = D² + R² − 2DR cos φ <= 9.5².
    phi_r = math.acos((D**2 + R**2 - 9.5**2) / (2 * D * R))
    rep = compute_coverage(
        cylinder,
        pose,
        WIDE,
        s,
        CoverageConfig(max_distance_m=9.5, max_incidence_deg=90.0, max_gsd_mm_per_px=1e4),
    )
    assert rep.fraction_seen_1 == pytest.approx(phi_r / math.pi, abs=0.01)

    # GSD: the nearest point is at D − R, head on: 1000 (D − R) / f mm/px. Just below it nothing counts.
    gsd0 = 1000.0 * (D - R) / WIDE.fx
    below = CoverageConfig(max_distance_m=100.0, max_incidence_deg=90.0, max_gsd_mm_per_px=0.99 * gsd0)
    above = CoverageConfig(max_distance_m=100.0, max_incidence_deg=90.0, max_gsd_mm_per_px=1.05 * gsd0)
    assert compute_coverage(cylinder, pose, WIDE, s, below).fraction_seen_1 == 0.0
    assert compute_coverage(cylinder, pose, WIDE, s, above).fraction_seen_1 > 0.02


def test_occluder_shadow_matches_geometry() -> None:
    # A thin post between the camera and the cylinder hides the points whose ray passes through it.
    post_xy, post_r = np.array([5.0, 0.3]), 0.4
    post = trimesh.creation.cylinder(radius=post_r, height=2.0, sections=256)
    post.apply_translation([*post_xy, 0.0])
    scene = _structure(trimesh.creation.cylinder(radius=R, height=0.6, sections=512), post)
    s = sample_inspected_surface(scene, 0.01, np.random.default_rng(5), parts=[0], z_range_m=BAND)
    cam = np.array([D, 0.0])
    rep = compute_coverage(
        scene,
        _camera_at(0.0),
        WIDE,
        s,
        CoverageConfig(max_distance_m=100, max_incidence_deg=90, max_gsd_mm_per_px=1e4),
    )
    p = s.points_m[:, :2]
    front = p @ (cam / D) > R**2 / D + 1e-3  # in front of the tangent plane seen from the camera
    d = p - cam
    u = np.clip(((post_xy - cam) @ d.T) / np.sum(d * d, axis=1), 0.0, 1.0)
    shadow = np.linalg.norm(cam + u[:, None] * d - post_xy, axis=1) < post_r
    expected = front & ~shadow
    assert shadow[front].mean() > 0.1  # the case is not trivial
    assert np.mean((rep.views > 0) == expected) > 0.99


def test_ring_of_cameras_and_report(cylinder: Structure) -> None:
    s = sample_inspected_surface(cylinder, 0.02, np.random.default_rng(1), z_range_m=BAND)
    poses = [RigidTransform.from_matrix(_camera_at(a)) for a in np.deg2rad(np.arange(0, 360, 45))]
    cfg = CoverageConfig(
        max_distance_m=100.0, max_incidence_deg=60.0, max_gsd_mm_per_px=1e4, band_height_m=0.05
    )
    rep = compute_coverage(cylinder, poses, WIDE, s, cfg, z_range_m=BAND)
    # Cameras every 45° and points visible within ±54° of a camera: every point seen at least twice.
    assert rep.fraction_seen_1 == 1.0 and rep.fraction_seen_2 == 1.0
    assert rep.n_frames == 8 and len(rep.band_fraction_seen_2) == 4
    np.testing.assert_allclose(rep.band_edges_m, [-0.1, -0.05, 0.0, 0.05, 0.1], atol=1e-12)
    assert rep.band_area_m2.sum() == pytest.approx(rep.area_m2)
    assert rep.area_m2 == pytest.approx(2 * math.pi * R * 0.2, rel=0.05)
    d = json.loads(json.dumps(rep.to_dict()))
    assert d["fraction_seen_2"] == 1.0 and d["limits"]["max_incidence_deg"] == 60.0
    # The same poses as 4x4 matrices give the same answer.
    again = compute_coverage(cylinder, np.stack([t.matrix() for t in poses]), WIDE, s, cfg, z_range_m=BAND)
    np.testing.assert_array_equal(again.views, rep.views)


def test_planned_camera_pose_from_reference() -> None:
    # Hovering with yaw 90°: the forward camera (tilt 0) looks along +y, image x along +x... right = -body y.
    ref = SmoothTrajectory([0.0, 5.0], [[1, 2, 3], [1, 2, 3]], [math.pi / 2, math.pi / 2], (1.0, 0.5))
    m = camera_poses_from_reference(ref, body_from_cam(0.0, (0.1, 0.0, 0.0)), [2.0])[0]
    np.testing.assert_allclose(m[:3, 2], [0.0, 1.0, 0.0], atol=1e-12)  # optical axis
    np.testing.assert_allclose(m[:3, 0], [1.0, 0.0, 0.0], atol=1e-12)  # image right
    np.testing.assert_allclose(m[:3, 3], [1.0, 2.1, 3.0], atol=1e-12)  # lever arm rotated with the body


def test_tower_mission_planned_coverage() -> None:
    turbine = build_turbine(StructureConfig())
    plan = plan_mission(turbine, PlannerConfig())
    cam = PinholeIntrinsics.from_vertical_fov(640, 480, plan.config.camera_aperture_deg)
    poses = planned_camera_poses(plan, body_from_cam(0.0), rate_hz=2.0)
    s = sample_inspected_surface(
        turbine, 0.2, np.random.default_rng(0), parts=plan.inspected_parts, z_range_m=plan.z_band_m
    )
    assert plan.inspected_parts == (PART_TOWER,)
    rep = compute_coverage(turbine, poses, cam, s, CoverageConfig(), z_range_m=plan.z_band_m)
    print("\ntower coverage:", rep.to_dict())
    assert rep.fraction_seen_2 >= 0.99
    assert np.nanmin(rep.band_fraction_seen_2) >= 0.98
    # Control: one agent's half alone leaves the far side of the tower unseen.
    half = planned_camera_poses(dataclasses.replace(plan, agents=plan.agents[:1]), body_from_cam(0.0), 2.0)
    alone = compute_coverage(turbine, half, cam, s, CoverageConfig(), z_range_m=plan.z_band_m)
    assert 0.5 < alone.fraction_seen_1 < 0.8
