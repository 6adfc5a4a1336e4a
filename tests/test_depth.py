"""CPU depth maps against ground truth: SGBM pairs (left, right and vertical neighbours) on rendered images
with known poses, the pair combination, the geometric consistency filter on injected wrong depths,
normals of a known plane, the map convention of COLMAP's fusion, and the map files (the NormalMap
planar-layout trap)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from aerial_common.frames import look_at
from recon import depth as dm
from recon.depth import DepthConfig
from tests.fixtures.synthetic_scene import TOWER_XY_M, helix_poses, make_scene, pinhole_K

W, H = 320, 240


def true_depth(scene, world_from_cam: np.ndarray, K: np.ndarray, w: int, h: int) -> np.ndarray:
    """Depth along +z_cam through every map pixel (rays map_K⁻¹ (c, r, 1)); 0 where the ray misses."""
    import open3d as o3d

    rays_cam = dm.pixel_rays(K, w, h).reshape(-1, 3)
    dirs = rays_cam @ world_from_cam[:3, :3].T
    rays = np.hstack([np.broadcast_to(world_from_cam[:3, 3], dirs.shape), dirs]).astype(np.float32)
    t = scene._raycaster.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy().reshape(h, w)
    return np.where(np.isfinite(t), t, 0.0).astype(np.float32)  # rays have z = 1: t is the depth


@pytest.fixture(scope="module")
def scene():
    rng = np.random.default_rng(7)
    sc = make_scene(rng)
    K = pinhole_K(W, H)
    poses = helix_poses(24, turns=1.0)[3:8]
    # A view straight above the middle one: a vertical baseline (transposed matching).
    above = look_at(poses[2][:3, 3] + [0.0, 0.0, 1.2], (*TOWER_XY_M, poses[2][2, 3] - 0.2)).matrix()
    poses.append(above)
    grey = [cv2.cvtColor(sc.render(T, K, W, H), cv2.COLOR_RGB2GRAY) for T in poses]
    return sc, K, poses, grey


def _rel_err(d: np.ndarray, gt: np.ndarray) -> tuple[float, float, float]:
    m = (d > 0) & (gt > 0)
    err = np.abs(d[m] - gt[m]) / gt[m]
    return float(np.median(err)), float(m.mean()), float(np.mean(err > 0.05))


@pytest.mark.parametrize(
    ("nbr", "max_median"), [(1, 0.006), (3, 0.006), (5, 0.012)], ids=["left", "right", "above"]
)
def test_pair_depth_matches_truth(scene, nbr: int, max_median: float) -> None:
    sc, K, poses, grey = scene
    grid = dm.map_grid(K, W, H, 1.0)
    gt = true_depth(sc, poses[2], grid.map_K, W, H)
    T = np.linalg.inv(poses[nbr]) @ poses[2]
    d, st = dm.pair_depth(
        grey[2], grey[nbr], grid.image_K, grid.image_K, T, (3.0, 32.0), DepthConfig(scale=1.0)
    )
    med, valid, bad = _rel_err(d, gt)
    assert not st.capped
    # f x baseline of the rectified pair (the pair's weight in the combination): the baseline is the
    # pose's, the rectified focal length between half the image's (else no pair) and the growth cap
    # (measured: 0.89 left / right, 0.75 above).
    baseline_m = float(np.linalg.norm(T[:3, 3]))
    assert 0.5 <= st.focal_baseline_px_m / (K[0, 0] * baseline_m) <= DepthConfig().max_rectified_growth
    assert med < max_median  # left/right measured 0.45 %, above (transposed) 0.8 %
    assert valid > 0.45
    assert bad < 0.15


@pytest.mark.parametrize("step_deg", [20.0, 30.0])
def test_wide_angle_pair_depth_matches_truth(scene, step_deg: float) -> None:
    """Neighbours 20° and 30° apart around the tower (24° and 36° at its surface, a frame every 2-3 m
    of an inspection contour): the rectified pair still measures the tower, fewer pixels of it than a
    narrow pair but as precisely (measured: 0.18 % / 0.15 % median error on 68 % / 49 % of the
    tower's pixels, 2.7 % / 3.3 % of them off by over 5 %; at 10°: 0.26 % on 84 %, 1.5 %)."""
    sc, K, _, _ = scene
    grid = dm.map_grid(K, W, H, 1.0)
    cx, cy = TOWER_XY_M
    poses = []
    for a in (0.0, np.radians(step_deg)):
        eye = np.array([cx + 6.0 * np.cos(a), cy + 6.0 * np.sin(a), 2.5])
        poses.append(look_at(eye, (cx, cy, 1.7)).matrix())
    ref, nbr = (cv2.cvtColor(sc.render(T, K, W, H), cv2.COLOR_RGB2GRAY) for T in poses)
    gt = true_depth(sc, poses[0], grid.map_K, W, H)
    d, _ = dm.pair_depth(
        ref, nbr, grid.image_K, grid.image_K, np.linalg.inv(poses[1]) @ poses[0], (3.0, 32.0),
        DepthConfig(scale=1.0),
    )  # fmt: skip
    tower = (gt > 0) & (gt < 6.0)
    med, _, bad = _rel_err(np.where(tower, d, 0.0), gt)
    assert med < 0.004
    assert np.mean(d[tower] > 0) > 0.4
    assert bad < 0.06


def test_half_scale_pairs_and_combination(scene) -> None:
    sc, K, poses, grey = scene
    cfg = DepthConfig(scale=0.5)
    grid = dm.map_grid(K, W, H, 0.5)
    small = [cv2.resize(g, (grid.width, grid.height), interpolation=cv2.INTER_AREA) for g in grey]
    gt = true_depth(sc, poses[2], grid.map_K, grid.width, grid.height)
    pairs = [
        dm.pair_depth(small[2], small[j], grid.image_K, grid.image_K, np.linalg.inv(poses[j]) @ poses[2],
                      (3.0, 32.0), cfg)[0]
        for j in (1, 3)
    ]  # fmt: skip
    both = dm.combine_pairs(pairs, rel_tol=0.02, min_agree=2)
    one = dm.combine_pairs(pairs, rel_tol=0.02, min_agree=1)
    med2, valid2, bad2 = _rel_err(both, gt)
    med1, valid1, bad1 = _rel_err(one, gt)
    assert med2 < 0.012 and med1 < 0.015
    assert valid1 > valid2 > 0.3  # requiring agreement trades coverage ...
    assert bad2 < 0.5 * bad1  # ... for fewer gross errors


def test_combine_pairs_median_of_consistent() -> None:
    a = np.array([[10.0, 10.0, 0.0, 5.0]], np.float32)
    b = np.array([[10.1, 20.0, 0.0, 0.0]], np.float32)
    c = np.array([[9.9, 10.05, 0.0, 0.0]], np.float32)
    out = dm.combine_pairs([a, b, c], rel_tol=0.02, min_agree=2)
    assert out[0, 0] == pytest.approx(10.0, abs=1e-4)
    assert out[0, 1] == pytest.approx(10.025, abs=1e-4)  # 20 rejected, the other two averaged
    assert out[0, 2] == 0.0 and out[0, 3] == 0.0  # none / only one


def test_combine_pairs_weights_the_agreeing_pairs() -> None:
    a = np.array([[10.0, 10.0, 10.0]], np.float32)
    b = np.array([[10.1, 0.0, 30.0]], np.float32)
    c = np.array([[10.1, 10.2, 0.0]], np.float32)
    out = dm.combine_pairs([a, b, c], rel_tol=0.02, min_agree=1, weights=[8.0, 1.0, 1.0])
    assert out[0, 0] == pytest.approx((8 * 10.0 + 10.1 + 10.1) / 10, abs=1e-4)
    assert out[0, 1] == pytest.approx((8 * 10.0 + 10.2) / 9, abs=1e-4)
    # Two valid (10, 30): their median 20 is within 2 % of neither, so nothing agrees.
    assert out[0, 2] == 0.0
    equal = dm.combine_pairs([a, b, c], rel_tol=0.02, min_agree=1)
    assert equal[0, 0] == pytest.approx((10.0 + 10.1 + 10.1) / 3, abs=1e-4)
    with pytest.raises(ValueError, match="weight"):
        dm.combine_pairs([a, b], rel_tol=0.02, min_agree=1, weights=[1.0, 0.0])
    with pytest.raises(ValueError, match="weight"):
        dm.combine_pairs([a, b], rel_tol=0.02, min_agree=1, weights=[1.0])


def test_texture_std_of_known_images() -> None:
    flat = np.full((40, 50), 200, np.uint8)
    assert np.all(dm.texture_std(flat, 5) < 1e-3)
    rng = np.random.default_rng(2)
    noise = np.clip(128 + rng.normal(0, 6.0, (200, 200)), 0, 255).astype(np.uint8)
    assert np.median(dm.texture_std(noise, 9)) == pytest.approx(6.0, rel=0.1)
    step = np.zeros((20, 20), np.uint8)
    step[:, 10:] = 100
    sd = dm.texture_std(step, 5)
    assert sd[10, 2] < 1e-3 and sd[10, 17] < 1e-3  # flat away from the edge
    assert sd[10, 10] == pytest.approx(np.std([0] * 10 + [100] * 15), rel=1e-3)  # 2 of 5 columns dark


def test_blank_paint_gets_no_depth_with_the_texture_threshold(scene, tmp_path: Path) -> None:
    sc, K, poses, grey = scene
    ref = grey[2].copy()
    ref[80:160, 120:200] = 180  # a patch of blank paint on the reference only
    paths = []
    for i, img in ((2, ref), (1, grey[1]), (3, grey[3])):
        paths.append(tmp_path / f"{i}.png")
        cv2.imwrite(str(paths[-1]), img)

    def run(cfg: DepthConfig, out: str) -> np.ndarray:
        task = dm.PhotometricTask(
            "ref", paths[0], K, poses[2], W, H,
            tuple((str(i), paths[k], K, poses[i], W, H) for k, i in ((1, 1), (2, 3))),
            (3.0, 32.0), np.zeros(0), tmp_path / out, cfg,
        )  # fmt: skip
        dm.photometric_task(task)
        return dm.read_depth_map(tmp_path / out)

    plain = run(DepthConfig(min_texture_std=0.0, min_match_ncc=-1.0), "plain.bin")
    masked = run(DepthConfig(min_texture_std=2.0, min_match_ncc=-1.0), "masked.bin")
    inner = (slice(84, 156), slice(124, 196))  # the patch less half a block
    assert np.mean(plain[inner] > 0) > 0.05  # SGBM fills some blank paint (measured 10 %) ...
    assert np.all(masked[inner] == 0)  # ... the threshold leaves it empty
    textured = plain > 0
    textured[76:164, 116:204] = False
    assert np.mean(masked[textured] > 0) > 0.9  # and keeps the textured rest
    assert np.array_equal(masked[textured & (masked > 0)], plain[textured & (masked > 0)])


def test_match_ncc_separates_texture_from_noise() -> None:
    rng = np.random.default_rng(4)
    left = np.clip(128 + rng.normal(0, 20, (60, 90)), 0, 255).astype(np.uint8)
    right = np.roll(left, -3, axis=1)  # left column c is right column c - 3
    disp = np.full(left.shape, 3.0, np.float32)
    disp[:, :5] = -1.0  # invalid
    ncc = dm.match_ncc(left, right, disp, 0, 5)
    inner = (slice(3, -3), slice(8, -8))
    assert np.all(ncc[inner] > 0.999)
    assert np.all(ncc[:, :5] == -1.0)
    wrong = dm.match_ncc(left, right, disp + 2.0, 0, 5)  # two pixels off: random texture decorrelates
    assert np.median(np.abs(wrong[inner])) < 0.2
    # Blank paint: the same grey level plus independent sensor noise in each image.
    paint = lambda: np.clip(200 + rng.normal(0, 1.2, (60, 90)), 0, 255).astype(np.uint8)  # noqa: E731
    noise = dm.match_ncc(paint(), paint(), np.full((60, 90), 3.0, np.float32), 0, 5)
    assert np.mean(noise[inner] >= 0.3) < 0.1
    # Faint texture (std 2) above the same noise still correlates at its match.
    faint = 200 + rng.normal(0, 2.0, (60, 90))
    a = np.clip(faint + rng.normal(0, 1.2, faint.shape), 0, 255).astype(np.uint8)
    b = np.clip(np.roll(faint, -3, axis=1) + rng.normal(0, 1.2, faint.shape), 0, 255).astype(np.uint8)
    assert np.mean(dm.match_ncc(a, b, disp, 0, 5)[inner] >= 0.3) > 0.8


def test_blank_noisy_paint_gets_no_depth_with_the_match_ncc(scene, tmp_path: Path) -> None:
    sc, K, poses, grey = scene
    rng = np.random.default_rng(6)
    imgs = {}
    for i in (1, 2, 3):
        img = grey[i].astype(np.float64)
        if i == 2:
            img[80:160, 120:200] = 180.0  # blank paint on the reference only ...
        imgs[i] = np.clip(img + rng.normal(0, 1.2, img.shape), 0, 255).astype(np.uint8)  # ... and noise
    paths = {}
    for i, img in imgs.items():
        paths[i] = tmp_path / f"{i}.png"
        cv2.imwrite(str(paths[i]), img)

    def run(cfg: DepthConfig, out: str) -> np.ndarray:
        task = dm.PhotometricTask(
            "ref", paths[2], K, poses[2], W, H, tuple((str(i), paths[i], K, poses[i], W, H) for i in (1, 3)),
            (3.0, 32.0), np.zeros(0), tmp_path / out, cfg,
        )  # fmt: skip
        dm.photometric_task(task)
        return dm.read_depth_map(tmp_path / out)

    plain = run(DepthConfig(min_texture_std=0.0, min_match_ncc=-1.0), "plain.bin")
    ncc = run(DepthConfig(min_texture_std=0.0, min_match_ncc=0.3), "ncc.bin")
    inner = (slice(84, 156), slice(124, 196))
    assert np.mean(plain[inner] > 0) > 0.02  # SGBM matches the noise on the paint (measured 4.5 %) ...
    assert np.mean(ncc[inner] > 0) < 0.01  # ... the correlation of the match rejects it
    textured = plain > 0
    textured[76:164, 116:204] = False
    assert np.mean(ncc[textured] > 0) > 0.85  # and keeps the textured rest


def test_consistency_filter_rejects_injected_depths(scene) -> None:
    sc, K, poses, _ = scene
    grid = dm.map_grid(K, W, H, 1.0)
    maps = {i: true_depth(sc, poses[i], grid.map_K, W, H) for i in (1, 2, 3)}
    ref = maps[2].copy()
    rng = np.random.default_rng(1)
    wrong = np.zeros(ref.shape, bool)
    wrong[60:140, 100:220] = True
    wrong &= ref > 0
    ref[wrong] *= rng.uniform(1.1, 1.5, wrong.sum()).astype(np.float32)
    others = [(maps[i], grid.map_K, poses[i]) for i in (1, 3)]
    count = dm.consistency_counts(ref, grid.map_K, poses[2], others, rel_tol=0.01)
    good = (ref > 0) & ~wrong
    assert np.mean(count[wrong] >= 1) < 0.02
    assert np.mean(count[good] >= 1) > 0.85  # the rest: occluded or outside both neighbours


def _count_at(depth, K, world_from_ref, others, rel_tol, r, c) -> int:
    """consistency_counts for one pixel, written out plainly (the reference for the vectorised one)."""
    X_w = world_from_ref @ np.append(np.linalg.inv(K) @ [c, r, 1.0] * depth[r, c], 1.0)
    n = 0
    for d_o, K_o, world_from_o in others:
        X_o = (np.linalg.inv(world_from_o) @ X_w)[:3]
        if X_o[2] <= 0:
            continue
        u, v = (K_o @ X_o)[:2] / X_o[2]
        u0, v0 = int(np.floor(u)), int(np.floor(v))
        if not (0 <= u0 < d_o.shape[1] - 1 and 0 <= v0 < d_o.shape[0] - 1):
            continue
        near = d_o[v0 : v0 + 2, u0 : u0 + 2]
        n += bool(np.any((near > 0) & (np.abs(near - X_o[2]) <= rel_tol * X_o[2])))
    return n


def test_consistency_counts_match_the_per_pixel_rule(scene) -> None:
    sc, K, poses, _ = scene
    grid = dm.map_grid(K, W, H, 1.0)
    rng = np.random.default_rng(3)
    maps = {i: true_depth(sc, poses[i], grid.map_K, W, H) for i in (1, 2, 3)}
    ref = maps[2] * rng.choice([1.0, 1.004, 1.03], size=maps[2].shape).astype(np.float32)  # some off
    others = [(maps[i], grid.map_K, poses[i]) for i in (1, 3)]
    count = dm.consistency_counts(ref, grid.map_K, poses[2], others, rel_tol=0.01)
    assert set(np.unique(count[ref > 0])) == {0, 1, 2}
    assert np.all(count[ref == 0] == 0)
    rr, cc = np.nonzero(ref > 0)
    pick = rng.choice(rr.size, 400, replace=False)
    want = [_count_at(ref, grid.map_K, poses[2], others, 0.01, rr[k], cc[k]) for k in pick]
    # float32 against float64 may flip a pixel whose error sits on the tolerance
    assert np.mean(count[rr[pick], cc[pick]] == np.array(want)) > 0.99


def test_normals_of_a_plane_face_the_camera() -> None:
    K = pinhole_K(160, 120)
    grid = dm.map_grid(K, 160, 120, 1.0)
    n_true = np.array([0.3, -0.2, -1.0])
    n_true /= np.linalg.norm(n_true)
    rays = dm.pixel_rays(grid.map_K, 160, 120)
    # Plane n·X = -5 (5 m from the camera, facing it): depth = -5 / (n·ray).
    depth = (-5.0 / (rays @ n_true)).astype(np.float32)
    depth[:, :20] = 0.0  # a hole: none inside, and its rim keeps the plane's normal
    depth[60, 80] = 0.0  # a one-pixel hole: its four neighbours keep theirs
    n = dm.normals_from_depth(depth, grid.map_K, window_px=5, max_jump=0.03)
    ok = np.any(n != 0, axis=-1)
    assert ok.mean() > 0.8
    assert not ok[:, :20].any()
    assert ok[1:-1, 20].all()
    assert ok[59, 80] and ok[61, 80] and ok[60, 79] and ok[60, 81] and not ok[60, 80]
    # Without the box average the differences need every neighbour: the rim is dropped.
    n1 = dm.normals_from_depth(depth, grid.map_K, window_px=1, max_jump=0.03)
    assert not np.any(n1[:, 20] != 0)
    cos = n[ok] @ n_true
    assert np.min(cos) > np.cos(np.radians(0.5))
    P = rays * depth[..., None]
    assert np.all(np.sum(n[ok] * P[ok], axis=-1) < 0)  # towards the camera


def test_normals_break_at_a_depth_step() -> None:
    K = pinhole_K(160, 120)
    grid = dm.map_grid(K, 160, 120, 1.0)
    rays = dm.pixel_rays(grid.map_K, 160, 120)
    depth = (5.0 / rays[..., 2]).astype(np.float32)  # the plane z = 5 m ...
    depth[:, 80:] *= 1.2  # ... and, from column 80, z = 6 m: two surfaces
    n = dm.normals_from_depth(depth, grid.map_K, window_px=5, max_jump=0.03)
    ok = np.any(n != 0, axis=-1)
    assert not ok[:, 79:81].any()  # no normal bridges the step
    np.testing.assert_allclose(n[ok], np.broadcast_to([0.0, 0.0, -1.0], n[ok].shape), atol=1e-4)


def test_small_components_go_and_hole_rims_stay() -> None:
    rng = np.random.default_rng(5)
    depth = np.full((60, 80), 5.0, np.float32) + rng.normal(0.0, 0.005, (60, 80)).astype(np.float32)
    depth[:, 30:34] = 0.0  # a hole splitting the map into two large regions
    depth[10:13, 50:53] = 9.0  # a 9-pixel floater on the right region, separated by its depth step
    out = dm._drop_small_components(depth, max_jump=0.03, min_px=30)
    assert np.all(out[10:13, 50:53] == 0.0)  # the floater is gone ...
    rest = np.ones(depth.shape, bool)
    rest[10:13, 50:53] = False
    rest[:, 30:34] = False
    # ... and every other pixel stays: the hole's rims, and the surface pixels across the floater's step
    np.testing.assert_array_equal(out[rest], depth[rest])


def test_map_grid_follows_fusion_convention() -> None:
    K = np.array([[500.0, 0.0, 319.5], [0.0, 500.0, 239.5], [0.0, 0.0, 1.0]])
    g = dm.map_grid(K, 640, 480, 0.5)
    assert (g.width, g.height) == (320, 240)
    # COLMAP K (cx + 0.5 = 320) scaled by map size / image size, as fusion scales it.
    np.testing.assert_allclose(g.map_K, [[250.0, 0, 160.0], [0, 250.0, 120.0], [0, 0, 1]])
    np.testing.assert_allclose(g.image_K[:2, 2], [159.5, 119.5])  # OpenCV K of the resized image


def test_map_files_round_trip_in_colmap_layout(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    depth = rng.uniform(1.0, 9.0, (30, 40)).astype(np.float32)
    depth[0, 0] = 0.0
    normals = rng.normal(size=(30, 40, 3)).astype(np.float32)
    normals /= np.linalg.norm(normals, axis=-1, keepdims=True)
    dpath = tmp_path / "stereo" / "depth_maps" / "a" / "x.jpg.geometric.bin"
    npath = tmp_path / "stereo" / "normal_maps" / "a" / "x.jpg.geometric.bin"
    dm.write_depth_map(dpath, depth)
    dm.write_normal_map(npath, normals)
    np.testing.assert_array_equal(dm.read_depth_map(dpath), depth)
    np.testing.assert_array_equal(dm.read_colmap_array(dpath)[..., 0], depth)
    # The file holds the planes (what COLMAP reads): channel k of pixel (r, c) is normals[r, c, k].
    np.testing.assert_array_equal(dm.read_colmap_array(npath), normals)
    assert sorted(p.name for p in dpath.parent.iterdir()) == ["x.jpg.geometric.bin"]  # no temp left
    # Byte for byte what pycolmap writes (the files are written without it, for speed).
    import pycolmap

    ref_d, ref_n = tmp_path / "ref_depth.bin", tmp_path / "ref_normal.bin"
    pycolmap.DepthMap.from_array(depth, 0.0, float(depth.max())).write(ref_d)
    planar = np.ascontiguousarray(normals.transpose(2, 0, 1)).reshape(30, 40, 3)  # from_array's layout trap
    pycolmap.NormalMap.from_array(planar).write(ref_n)
    assert dpath.read_bytes() == ref_d.read_bytes()
    assert npath.read_bytes() == ref_n.read_bytes()
    back = pycolmap.DepthMap()
    back.read(dpath)
    np.testing.assert_array_equal(np.asarray(back.to_array()), depth)
