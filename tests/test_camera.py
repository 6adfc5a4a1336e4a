"""Camera model and renderer: projection/depth against independent geometry, sensor effects, JPEG."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from aerial_common.config import from_dict
from aerial_common.errors import ConfigError
from aerial_common.frames import RigidTransform, body_from_cam, look_at
from flightsim.sensors.camera import Camera, CameraConfig, decode_jpeg
from flightsim.world.scene import NO_HIT, PART_GROUND, SceneConfig, build_scene
from flightsim.world.structure import PART_TOWER, StructureConfig, build_turbine

DISTORTIONS = [(0.0, 0.0), (-0.18, 0.06)]


@pytest.fixture(scope="module")
def structure():
    return build_turbine(StructureConfig())


@pytest.fixture(scope="module")
def white_scene(structure):
    return build_scene(structure, SceneConfig(preset="white"), np.random.default_rng(7))


@pytest.fixture(scope="module")
def textured_scene(structure):
    return build_scene(structure, SceneConfig(preset="textured"), np.random.default_rng(7))


def small_camera(k1: float = 0.0, k2: float = 0.0, **kw) -> Camera:
    # Off-centre principal point so the pixel-centre convention is exercised.
    cfg = dict(width=320, height=240, vfov_deg=50.0, cx_px=150.3, cy_px=125.7, k1=k1, k2=k2)
    cfg.update(kw)
    return Camera(CameraConfig(**cfg))


def tower_view(structure, distance_m: float = 5.0, z: float = 20.0) -> RigidTransform:
    """A camera `distance_m` from the tower surface, rolled and yawed a little off the axis."""
    axis = np.array([*structure.axis_xy_m, z])
    r = float(structure.tower_radius_at(z))
    eye = axis + np.array([0.3, -(r + distance_m), 0.4])
    return look_at(eye, axis + np.array([0.2, 0.0, 0.0]), up=(0.25, 0.0, 1.0))


def undistort_by_hand(xd: np.ndarray, yd: np.ndarray, k1: float, k2: float) -> tuple[np.ndarray, np.ndarray]:
    """Invert x·(1 + k1 r² + k2 r⁴) = x_d by fixed-point iteration (independent of OpenCV)."""
    x, y = xd.copy(), yd.copy()
    for _ in range(200):
        r2 = x * x + y * y
        f = 1.0 + k1 * r2 + k2 * r2 * r2
        x, y = xd / f, yd / f
    return x, y


def first_hit(tri: np.ndarray, origin: np.ndarray, direction: np.ndarray) -> float:
    """Möller–Trumbore against all triangles (T, 3, 3): the nearest hit distance along `direction`."""
    e1 = tri[:, 1] - tri[:, 0]
    e2 = tri[:, 2] - tri[:, 0]
    p = np.cross(direction, e2)
    det = np.einsum("ij,ij->i", e1, p)
    ok = np.abs(det) > 1e-12
    inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
    s = origin - tri[:, 0]
    u = np.einsum("ij,ij->i", s, p) * inv
    q = np.cross(s, e1)
    v = (q @ direction) * inv
    t = np.einsum("ij,ij->i", e2, q) * inv
    hit = ok & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 1e-6)
    return float(t[hit].min()) if hit.any() else math.inf


def test_intrinsics_and_pixel_centre_convention():
    cam = Camera(CameraConfig())
    f = 240.0 / math.tan(math.radians(49.4) / 2)
    assert cam.K[0, 0] == pytest.approx(f) and cam.K[1, 1] == pytest.approx(f)
    # Pixel (0, 0)'s centre is at (0, 0): the image centre is ((W−1)/2, (H−1)/2).
    assert cam.K[0, 2] == pytest.approx(319.5) and cam.K[1, 2] == pytest.approx(239.5)
    pose = look_at([0.0, 0.0, 10.0], [5.0, 0.0, 10.0])
    uv, depth, valid = cam.project([[5.0, 0.0, 10.0]], pose)
    np.testing.assert_allclose(uv[0], [319.5, 239.5], atol=1e-9)
    assert depth[0] == pytest.approx(5.0) and valid[0]


def test_extrinsic_is_the_stated_mount():
    cam = Camera(CameraConfig(tilt_down_deg=30.0, mount_translation_m=(0.1, 0.02, -0.05)))
    ref = body_from_cam(math.radians(30.0), (0.1, 0.02, -0.05))
    np.testing.assert_allclose(cam.body_from_cam.matrix(), ref.matrix(), atol=1e-12)
    # Level body heading +x: the optical axis looks 30° down, forward.
    world_from_cam = cam.world_from_cam(RigidTransform.identity())
    np.testing.assert_allclose(
        world_from_cam.rotation.apply([0.0, 0.0, 1.0]),
        [math.cos(math.pi / 6), 0.0, -math.sin(math.pi / 6)],
        atol=1e-12,
    )


@pytest.mark.parametrize("k1,k2", DISTORTIONS)
def test_project_matches_the_opencv_radial_model_by_hand(k1, k2):
    cam = small_camera(k1, k2)
    rng = np.random.default_rng(3)
    pts_cam = np.column_stack(
        [rng.uniform(-1.5, 1.5, 200), rng.uniform(-1.0, 1.0, 200), rng.uniform(2.0, 9.0, 200)]
    )
    pose = look_at([1.0, 2.0, 3.0], [4.0, 6.0, 2.0])
    uv, depth, valid = cam.project(pose.apply(pts_cam), pose)
    x, y = pts_cam[:, 0] / pts_cam[:, 2], pts_cam[:, 1] / pts_cam[:, 2]
    r2 = x * x + y * y
    radial = 1.0 + k1 * r2 + k2 * r2 * r2
    expect = np.column_stack([cam.K[0, 0] * x * radial + cam.K[0, 2], cam.K[1, 1] * y * radial + cam.K[1, 2]])
    np.testing.assert_allclose(uv, expect, atol=1e-6)
    np.testing.assert_allclose(depth, pts_cam[:, 2], atol=1e-9)
    inside = (expect[:, 0] >= -0.5) & (expect[:, 0] < 319.5) & (expect[:, 1] >= -0.5) & (expect[:, 1] < 239.5)
    np.testing.assert_array_equal(valid, inside)
    # Behind the camera is never valid.
    assert not cam.project(pose.apply([[0.0, 0.0, -2.0]]), pose)[2][0]


@pytest.mark.parametrize("k1,k2", DISTORTIONS)
def test_every_pixel_ray_projects_back_onto_its_pixel(k1, k2):
    cam = small_camera(k1, k2)
    pose = look_at([0.0, 0.0, 0.0], [1.0, 0.0, 0.0])
    dirs = cam.ray_directions_cam().reshape(-1, 3).astype(np.float64)
    uv, _, valid = cam.project(pose.apply(dirs * 7.0), pose)
    vv, uu = np.mgrid[0 : cam.height, 0 : cam.width]
    assert valid.all()
    err = np.linalg.norm(uv - np.column_stack([uu.ravel(), vv.ravel()]), axis=1)
    assert err.max() < 0.01


@pytest.mark.parametrize("k1,k2", DISTORTIONS)
def test_known_tower_point_lands_on_its_pixel_with_true_depth(structure, white_scene, k1, k2):
    cam = small_camera(k1, k2)
    pose = tower_view(structure)
    result = cam.render(white_scene, pose, rng=None)
    tower_tri = structure.mesh.triangles[structure.face_part == PART_TOWER]
    rot = pose.rotation.as_matrix()
    checked = 0
    for i, j in [(i, j) for i in range(100, 220, 15) for j in range(10, 240, 45)]:
        # The true surface point seen through pixel (i, j): undistort by hand, intersect the mesh.
        xd = (i - cam.K[0, 2]) / cam.K[0, 0]
        yd = (j - cam.K[1, 2]) / cam.K[1, 1]
        x, y = undistort_by_hand(np.array([xd]), np.array([yd]), k1, k2)
        d_cam = np.array([x[0], y[0], 1.0])
        t = first_hit(tower_tri, pose.translation, rot @ (d_cam / np.linalg.norm(d_cam)))
        if not math.isfinite(t):
            continue
        point = pose.translation + t * rot @ (d_cam / np.linalg.norm(d_cam))
        true_depth = pose.inverse().apply(point)[2]
        uv, depth, valid = cam.project(point[None, :], pose)
        assert valid[0]
        assert np.hypot(uv[0, 0] - i, uv[0, 1] - j) < 0.5
        assert depth[0] == pytest.approx(true_depth, abs=1e-9)
        assert result.part_id[j, i] == PART_TOWER
        assert abs(float(result.depth_m[j, i]) - true_depth) < 0.01
        checked += 1
    assert checked >= 25


def test_depth_is_inf_exactly_where_nothing_is_hit(structure, white_scene):
    cam = small_camera()
    pose = look_at([-20.0, -30.0, 30.0], [*structure.axis_xy_m, 40.0])
    r = cam.render(white_scene, pose)
    sky = r.part_id == NO_HIT
    assert sky.any() and (~sky).any()
    assert np.isinf(r.depth_m[sky]).all() and np.isfinite(r.depth_m[~sky]).all()
    assert (r.part_id == PART_TOWER).any() and (r.part_id == PART_GROUND).any()


def test_render_is_deterministic_for_a_seed(structure, white_scene):
    cam = small_camera()
    pose = tower_view(structure)
    a = cam.render(white_scene, pose, [0.1, 0.3, 0.0], np.random.default_rng(11)).image_rgb
    b = cam.render(white_scene, pose, [0.1, 0.3, 0.0], np.random.default_rng(11)).image_rgb
    c = cam.render(white_scene, pose, [0.1, 0.3, 0.0], np.random.default_rng(12)).image_rgb
    np.testing.assert_array_equal(a, b)
    assert np.abs(a.astype(int) - c.astype(int)).max() > 0  # the sensor noise follows the seed
    # Scene textures follow their seed too.
    s2 = build_scene(
        structure,
        SceneConfig(tower_atlas_px=(1024, 256), blade_atlas_px=(512, 128)),
        np.random.default_rng(5),
    )
    s3 = build_scene(
        structure,
        SceneConfig(tower_atlas_px=(1024, 256), blade_atlas_px=(512, 128)),
        np.random.default_rng(5),
    )
    np.testing.assert_array_equal(cam.render(s2, pose).image_rgb, cam.render(s3, pose).image_rgb)


def test_structure_pixels_differ_from_sky(structure, white_scene):
    cam = small_camera()
    r = cam.render(white_scene, look_at([-10.0, -25.0, 25.0], [*structure.axis_xy_m, 35.0]), rng=None)
    grey = cv2.cvtColor(r.image_rgb, cv2.COLOR_RGB2GRAY).astype(float)
    tower = grey[r.part_id == PART_TOWER]
    sky = r.image_rgb[r.part_id == NO_HIT].astype(float)
    assert tower.size > 500 and sky.size > 500
    assert grey.std() > 10.0
    # Blue sky vs. white/grey paint: the colour differs, not only the brightness.
    sky_blue_excess = float(np.mean(sky[:, 2] - sky[:, 0]))
    tower_rgb = r.image_rgb[r.part_id == PART_TOWER].astype(float)
    assert sky_blue_excess - float(np.mean(tower_rgb[:, 2] - tower_rgb[:, 0])) > 20.0


def laplacian_energy(image: np.ndarray, mask: np.ndarray) -> float:
    grey = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY).astype(np.float32)
    lap = cv2.Laplacian(grey, cv2.CV_32F, ksize=3)
    inner = cv2.erode(mask.astype(np.uint8), np.ones((7, 7), np.uint8)).astype(bool)
    assert inner.sum() > 2000
    return float(lap[inner].var())


def test_white_tower_has_little_texture_and_the_textured_preset_much_more(
    structure, white_scene, textured_scene
):
    cam = small_camera()
    pose = tower_view(structure, distance_m=6.0, z=30.0)
    white = cam.render(white_scene, pose, rng=None)
    white_noisy = cam.render(white_scene, pose, rng=np.random.default_rng(2))
    textured = cam.render(textured_scene, pose, rng=None)
    e_white = laplacian_energy(white.image_rgb, white.part_id == PART_TOWER)
    e_noisy = laplacian_energy(white_noisy.image_rgb, white_noisy.part_id == PART_TOWER)
    e_textured = laplacian_energy(textured.image_rgb, textured.part_id == PART_TOWER)
    # Some texture (paint noise, seams), yet well below the sensor's own noise: honest white paint.
    assert 0.5 < e_white < 0.2 * e_noisy
    assert e_textured > 10.0 * e_white


def test_motion_blur_lowers_sharpness_as_the_rate_grows(structure, textured_scene):
    cam = small_camera(exposure_time_s=0.01)
    pose = tower_view(structure, distance_m=6.0, z=30.0)
    energies = []
    for rate in (0.0, 1.0, 4.0):  # 0, 2.6 and 10 px of blur
        r = cam.render(textured_scene, pose, omega_body_radps=[0.0, rate, 0.0], rng=None)
        gx = cv2.Sobel(cv2.cvtColor(r.image_rgb, cv2.COLOR_RGB2GRAY).astype(np.float32), cv2.CV_32F, 0, 1)
        energies.append(float(np.mean(gx[r.part_id == PART_TOWER] ** 2)))
    assert energies[0] > 1.2 * energies[1]
    assert energies[1] > 1.5 * energies[2]
    # Blur length: |ω|·T·f at the centre for a pitch rate, up to the corners' (1 + y²) factor.
    f = cam.K[1, 1]
    length = cam.blur_length_px([0.0, 1.0, 0.0])
    assert 1.0 * 0.01 * f <= length <= 1.3 * 0.01 * f
    # Body roll spins the image about the principal point: the farthest corner moves |ω|·T·r.
    r_corner = max(np.hypot(x - cam.K[0, 2], y - cam.K[1, 2]) for x in (0, 319) for y in (0, 239))
    assert cam.blur_length_px([1.0, 0.0, 0.0]) == pytest.approx(0.01 * r_corner, rel=0.02)


def test_jpeg_round_trip(structure, white_scene):
    cam = small_camera(jpeg_quality=90)
    image = cam.render(white_scene, tower_view(structure), rng=np.random.default_rng(1)).image_rgb
    data = cam.encode_jpeg(image)
    assert data[:2] == b"\xff\xd8"
    back = decode_jpeg(data)
    assert back.shape == image.shape and back.dtype == np.uint8
    assert np.abs(back.astype(float) - image.astype(float)).mean() < 3.0
    with pytest.raises(ValueError):
        decode_jpeg(b"not a jpeg")


def test_camera_config_is_strict():
    with pytest.raises(ConfigError, match="exposure_time_s"):
        from_dict({"fps": 20.0, "exposure_time_s": 0.1}, CameraConfig)
    with pytest.raises(ConfigError, match="unknown key"):
        from_dict({"focal": 500.0}, CameraConfig)
    with pytest.raises(ConfigError, match="out of range"):
        from_dict({"jpeg_quality": 0}, CameraConfig)
