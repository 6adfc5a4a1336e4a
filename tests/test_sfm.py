"""SfM with UWB pose priors on rendered images with known poses: registration, accuracy against ground
truth versus the priors, the site frame without alignment, a featureless frame, the no-prior path,
self-calibration; plus the frames table and the pycolmap seam conventions."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from aerial_common.config import from_dict
from aerial_common.errors import ConfigError, InputFileError
from aerial_common.run.frames import (
    FrameRecord,
    frames_to_csv,
    image_name,
    read_frames_csv,
    read_frames_json,
    rotation_difference_deg,
    write_frames_csv,
    write_frames_json,
)
from recon import colmap
from recon.sfm import SfmConfig, pose_errors, run_sfm, sequential_pairs, spatial_radius_m
from tests.fixtures.synthetic_scene import TOWER_XY_M, perturb_pose, render_dataset

FAST = dict(sift_max_num_features=1500, num_threads=2, seed=0)


@pytest.fixture(scope="module")
def scene(tmp_path_factory: pytest.TempPathFactory):
    root = tmp_path_factory.mktemp("sfm")
    rng = np.random.default_rng(3)
    ds = render_dataset(root / "images", rng, n=28, agents=2, prior_sigma_m=0.3)
    # A featureless white frame (camera pointing at fog, say) with a prior like any other.
    truth = dict(ds.world_from_cam_true)
    truth["agent2/white"] = truth[ds.frames[-1].frame_id]
    white = ds.frames[-1].replace(
        frame_id="agent2/white",
        t_s=ds.frames[-1].t_s + 0.5,
        image_path="agent2/white.png",
        world_from_cam_prior=perturb_pose(truth["agent2/white"], rng, 0.3, 2.0),
    )
    cv2.imwrite(str(root / "images" / "agent2" / "white.png"), np.full((240, 320, 3), 255, np.uint8))
    return root, ds, [*ds.frames, white], truth


@pytest.fixture(scope="module")
def prior_run(scene):
    root, ds, frames, _ = scene
    return run_sfm(frames, ds.image_dir, root / "run_priors", SfmConfig(**FAST), root / "colmap.log")


def test_priors_register_and_beat_the_priors(scene, prior_run) -> None:
    _, ds, frames, truth = scene
    res = prior_run
    textured = [f.frame_id for f in ds.frames]
    registered = [f for f in res.frames if f.status == "registered"]
    assert len([f for f in registered if f.frame_id in textured]) >= 0.9 * len(textured)
    assert res.georegistration == "pose_priors" and res.metric
    ref = pose_errors(res.frames, truth, "refined")
    pri = pose_errors(res.frames, truth, "prior", frame_ids=[f.frame_id for f in registered])
    # Priors are 0.3 m per axis; the refined centres are markedly closer to the truth.
    assert ref.centre_median_m <= 0.5 * pri.centre_median_m
    assert ref.centre_rmse_m <= 0.5 * pri.centre_rmse_m
    assert ref.rotation_median_deg < pri.rotation_median_deg
    assert res.stats["mean_reprojection_error_px"] < 1.0
    assert res.stats["points"] > 1000 and res.stats["mean_track_length"] > 2.5


def test_model_is_in_the_site_frame_without_alignment(scene, prior_run) -> None:
    """The model's points lie on the true tower surface, in site coordinates, as mapped."""
    res = prior_run
    xyz = colmap.read_model(res.model_dir).points_xyz()
    r = np.hypot(xyz[:, 0] - TOWER_XY_M[0], xyz[:, 1] - TOWER_XY_M[1])
    # Tolerances are those of the gauge the priors fix (about 0.1 m here); an arbitrary frame would
    # be metres off.
    tower = xyz[(r < 2.0) & (xyz[:, 2] > 0.3) & (xyz[:, 2] < 8.0)]
    assert len(tower) > 200
    # Algebraic circle fit of the tower section: centre and radius (true: 1.2 m at site xy 13.0, 1.5).
    a = np.column_stack([tower[:, 0], tower[:, 1], np.ones(len(tower))])
    sol = np.linalg.lstsq(a, tower[:, 0] ** 2 + tower[:, 1] ** 2, rcond=None)[0]
    centre = sol[:2] / 2.0
    radius = np.sqrt(sol[2] + centre @ centre)
    assert np.linalg.norm(centre - TOWER_XY_M) < 0.15 and abs(radius - 1.2) < 0.05
    box = (xyz[:, 0] > TOWER_XY_M[0] + 2.0) & (xyz[:, 1] < TOWER_XY_M[1] - 1.2)
    ground = (r > 2.5) & (r < 12.0) & ~box & (np.abs(xyz[:, 2]) < 0.5)
    assert ground.sum() > 100 and abs(np.median(xyz[ground, 2])) < 0.1  # the ground is z = 0


def test_artifacts_and_stats(prior_run) -> None:
    res = prior_run
    assert {p.name for p in res.model_dir.iterdir()} >= {"cameras.bin", "images.bin", "points3D.bin"}
    assert res.ply_path.stat().st_size > 1000 and res.ply_path.read_bytes().startswith(b"ply")
    stats = json.loads(res.stats_path.read_text())
    assert stats["registered"] == res.num_registered and stats["georegistration"] == "pose_priors"
    assert set(stats["timings_s"]) >= {"extract", "match_spatial", "match_sequential", "mapping", "total"}
    # The mapping's parts, wall and CPU, lie inside the mapping step.
    for key in ("timings_s", "cpu_s"):
        parts = stats[key]["mapping_triangulate"] + stats[key]["mapping_ba"]
        assert 0.0 < parts <= stats[key]["mapping"] + 1e-6
    assert stats["pairing"]["spatial_pairs"] > 0 and stats["pairing"]["verified_pairs"] > 0
    assert stats["refined_minus_prior"]["position_m"]["median"] > 0.1  # the priors were 0.3 m off
    # One intermediate prior BA per round, then the final one; both converge below the cap.
    cfg = SfmConfig(**FAST)
    assert stats["mapper"] == "prior_poses" and len(stats["mapping_ba"]) == cfg.prior_pose_rounds
    for report in [*stats["mapping_ba"], stats["final_ba"]]:
        assert report["usable"] and report["termination"] == "CONVERGENCE"
        assert 0 < report["iterations"] < cfg.ba_max_num_iterations
    assert not list(res.model_dir.parent.glob(".*tmp*"))
    # sfm/model holds exactly the registered frames, each with its pose and the model's camera.
    model = colmap.read_model(res.model_dir)
    reg = {image_name(f): f for f in res.frames if f.status == "registered"}
    assert set(model.world_from_cam()) == set(reg)
    for name, cam in model.cameras().items():
        assert reg[name].sfm_camera_model == cam.model
        np.testing.assert_array_equal(reg[name].sfm_camera_params, cam.params)
        np.testing.assert_allclose(reg[name].world_from_cam_refined, model.world_from_cam()[name])


def test_a_registration_far_from_its_prior_leaves_the_model(scene) -> None:
    """A frame whose prior is 5 m off registers by its images (incremental mapper), lands outside the
    prior gate and is rejected: unregistered in the frames and absent from the written model."""
    root, ds, frames, _ = scene
    subset = list(ds.frames[:12])
    moved = subset[5].world_from_cam_prior.copy()
    moved[:3, 3] += (0.0, 0.0, 5.0)
    subset[5] = subset[5].replace(world_from_cam_prior=moved)
    cfg = SfmConfig(**FAST, mapper="incremental")
    res = run_sfm(subset, ds.image_dir, root / "run_gate", cfg, None)
    assert res.stats["rejected_prior_disagreement"] == 1
    bad = res.frames[5]
    assert bad.status == "unregistered" and bad.world_from_cam_refined is None
    assert bad.sfm_camera_model is None
    names = set(colmap.read_model(res.model_dir).world_from_cam())
    assert image_name(bad) not in names
    assert names == {image_name(f) for f in res.frames if f.status == "registered"} and len(names) >= 10
    assert res.stats["registered"] == len(names)


def test_featureless_frame_stays_unregistered_with_its_prior(scene, prior_run) -> None:
    _, _, frames, _ = scene
    white = next(f for f in prior_run.frames if f.frame_id == "agent2/white")
    assert white.status == "unregistered" and white.world_from_cam_refined is None
    original = next(f for f in frames if f.frame_id == "agent2/white")
    np.testing.assert_array_equal(white.world_from_cam, original.world_from_cam_prior)


def test_without_priors_the_model_is_not_metric(scene) -> None:
    root, ds, frames, truth = scene
    subset = frames[:16]
    cfg = SfmConfig(**FAST, use_prior_position=False)
    res = run_sfm(subset, ds.image_dir, root / "run_free", cfg, None)
    assert res.model_dir is not None and res.model_dir.is_dir()
    assert res.num_registered >= 14 and res.georegistration == "none" and not res.metric
    # Registered frames carry the model's pose (in its own frame, not the site's) and the model's camera.
    reg = [f for f in res.frames if f.status == "registered"]
    assert all(f.world_from_cam_refined is not None and f.sfm_camera_model == "PINHOLE" for f in reg)
    assert set(colmap.read_model(res.model_dir).world_from_cam()) == {image_name(f) for f in reg}
    # The same with a similarity onto the priors afterwards (the plain-COLMAP baseline path).
    aligned = run_sfm(
        subset,
        ds.image_dir,
        root / "run_sim3",
        SfmConfig(**FAST, use_prior_position=False, align_without_priors=True),
        None,
    )
    assert aligned.georegistration == "sim3" and aligned.metric
    assert pose_errors(aligned.frames, truth, "refined").centre_median_m < 0.5


def test_self_calibration_without_intrinsics(scene) -> None:
    root, ds, frames, truth = scene
    subset = [f.replace(K=None) for f in ds.frames[:16]]
    res = run_sfm(subset, ds.image_dir, root / "run_selfcal", SfmConfig(**FAST), None)
    assert res.num_registered >= 14
    cams = set(colmap.read_model(res.model_dir).cameras().values())
    assert len(cams) == 2  # one per agent: each flies its own camera
    for cam in cams:
        assert cam.model == "SIMPLE_RADIAL"
        # Started from COLMAP's guess (1.2 x 320 px = 384 px), the focal length was found.
        assert cam.params[0] == pytest.approx(ds.K[0, 0], rel=0.03)
    assert pose_errors(res.frames, truth, "refined").centre_median_m < 0.3


def test_mapping_from_prior_poses_without_incremental_registration(scene) -> None:
    """The prior_poses mapper (triangulate at the UWB poses, then prior BA and re-triangulation)
    registers the textured frames in the site frame, beats the priors, and leaves the featureless
    frame unregistered (no observations) with its prior pose."""
    root, ds, frames, truth = scene
    subset = [*ds.frames[:16], frames[-1]]
    cfg = SfmConfig(**FAST, mapper="prior_poses", sift_first_octave=0)
    res = run_sfm(subset, ds.image_dir, root / "run_prior_poses", cfg, root / "colmap.log")
    assert res.georegistration == "pose_priors" and res.stats["models"][0]["registered"] >= 15
    white = next(f for f in res.frames if f.frame_id == "agent2/white")
    assert white.status == "unregistered" and white.world_from_cam_refined is None
    assert res.stats["unregistered_few_observations"] >= 1
    registered = [f.frame_id for f in res.frames if f.status == "registered"]
    assert len(registered) >= 15
    ref = pose_errors(res.frames, truth, "refined")
    pri = pose_errors(res.frames, truth, "prior", frame_ids=registered)
    assert ref.centre_rmse_m <= 0.5 * pri.centre_rmse_m
    assert ref.rotation_median_deg < pri.rotation_median_deg
    # The absolute rotation is only as good as the 0.3 m priors on a short arc make the gauge; the
    # relative rotations between frames (gauge-free) are the mapper's own work, and precise.
    by_id = {f.frame_id: f for f in res.frames if f.status == "registered"}
    rel = [
        rotation_difference_deg(
            np.linalg.inv(truth[a]) @ truth[b],
            np.linalg.inv(by_id[a].world_from_cam_refined) @ by_id[b].world_from_cam_refined,
        )
        for a, b in zip(registered, registered[1:])
    ]
    assert np.median(rel) < 0.1 and max(rel) < 0.5
    assert res.stats["mean_reprojection_error_px"] < 1.0


@pytest.mark.slow
def test_wrong_rotation_priors_fall_back_to_the_positions(scene) -> None:
    """Rotation priors each off by a different 30-60° (no fixed mount explains them): SfM maps from the
    position priors only and still registers the textured frames, metric, near the truth."""
    root, ds, frames, truth = scene
    rng = np.random.default_rng(8)
    subset = ds.frames[:16]
    bad = []
    for f in subset:
        m = np.array(f.world_from_cam_prior)
        axis = rng.normal(size=3)
        angle = np.radians(rng.uniform(30.0, 60.0))
        m[:3, :3] = m[:3, :3] @ Rotation.from_rotvec(axis / np.linalg.norm(axis) * angle).as_matrix()
        bad.append(f.replace(world_from_cam_prior=m))
    res = run_sfm(bad, ds.image_dir, root / "run_bad_rotations", SfmConfig(**FAST), root / "colmap.log")
    rp = res.stats["rotation_priors"]
    assert rp["checked"] and not rp["used"] and res.stats["mapper"] == "incremental"
    assert res.georegistration == "pose_priors" and res.num_registered >= 14
    ref = pose_errors(res.frames, truth, "refined")
    assert ref.centre_rmse_m < 0.2  # the priors are 0.3 m per axis


def test_missing_image_is_an_input_error(scene, tmp_path: Path) -> None:
    _, ds, frames, _ = scene
    bad = frames[0].replace(frame_id="agent1/ghost", image_path="agent1/ghost.png")
    with pytest.raises(InputFileError, match="ghost"):
        run_sfm([*frames[:3], bad], ds.image_dir, tmp_path, SfmConfig(), None)
    with pytest.raises(InputFileError, match="more than once"):
        run_sfm([frames[0], frames[0]], ds.image_dir, tmp_path, SfmConfig(), None)


# --------------------------------------------------------------------------- no COLMAP run needed


def test_pairing_helpers() -> None:
    centres = np.array([[0.0, 0, 0], [1.0, 0, 0], [2.0, 0, 0], [3.0, 0, 0]])
    cfg = SfmConfig(spatial_distance_factor=3.0)
    assert spatial_radius_m(centres, np.full(4, 0.1), cfg) == pytest.approx(3.0 + 2 * np.sqrt(2) * 0.1)
    assert spatial_radius_m(centres, np.full(4, 0.1), SfmConfig(spatial_max_distance_m=7.0)) == 7.0
    base = FrameRecord("a/0", "a", 0.0, "a/0.png", 10, 10, np.eye(3), np.zeros(4), np.eye(4))
    frames = [
        base.replace(frame_id=f"{ag}/{i}", agent=ag, t_s=float(t))
        for ag, i, t in [("a", 0, 2), ("b", 0, 0), ("a", 1, 0), ("b", 1, 1), ("a", 2, 1)]
    ]
    names = [f.frame_id for f in frames]
    # Time order within each agent, never across agents.
    assert sequential_pairs(frames, names, 1) == [("a/1", "a/2"), ("a/2", "a/0"), ("b/0", "b/1")]
    assert len(sequential_pairs(frames, names, 5)) == 3 + 1


def test_opencv_to_colmap_camera_seam() -> None:
    K = np.array([[500.0, 0, 319.5], [0, 502.0, 239.5], [0, 0, 1]])
    cam = colmap.camera_from_opencv(K, np.zeros(4), 640, 480)
    assert cam.model == "PINHOLE" and cam.params == (500.0, 502.0, 320.0, 240.0)
    cam = colmap.camera_from_opencv(K, np.array([0.1, -0.05, 1e-3, 2e-3]), 640, 480)
    assert cam.model == "OPENCV" and cam.params[4:] == (0.1, -0.05, 1e-3, 2e-3)
    cam = colmap.camera_from_opencv(K, np.array([0.1, -0.05, 0, 0, 0.01]), 640, 480)
    assert cam.model == "FULL_OPENCV" and cam.params[8] == 0.01
    np.testing.assert_allclose(colmap.opencv_K_from_camera(cam), K)


def test_opencv_sift_writes_colmap_conventions(tmp_path: Path) -> None:
    """OpenCV's SIFT in the database: blob keypoints at the same place, scale and descriptor norm as
    COLMAP's own SIFT finds them (pixel centres at +0.5, RootSIFT bytes of L2 norm 512)."""
    yy, xx = np.mgrid[0:120, 0:160].astype(float)
    img = np.full((120, 160), 40.0)
    centres = [(40.3, 50.7), (110.6, 70.2), (80.0, 30.5)]
    for u, v in centres:
        img += 180.0 * np.exp(-((xx - u) ** 2 + (yy - v) ** 2) / (2 * 3.0**2))
    cv2.imwrite(str(tmp_path / "a.png"), np.clip(img, 0, 255).astype(np.uint8))
    K = np.array([[100.0, 0, 79.5], [0, 100, 59.5], [0, 0, 1]])
    cam = colmap.camera_from_opencv(K, np.zeros(4), 160, 120)
    found = {}
    for name, extract in (("opencv", colmap.extract_sift_opencv), ("colmap", colmap.extract_sift)):
        db = tmp_path / f"{name}.db"
        colmap.create_database(db, [cam], [colmap.ImageSpec("a.png", 0)])
        extract(db, tmp_path, ["a.png"], colmap.SiftOptions(num_threads=1))
        kp, desc = colmap.read_features(db, "a.png")
        assert desc.dtype == np.uint8 and desc.shape == (len(kp), 128)
        np.testing.assert_allclose(np.linalg.norm(desc.astype(float), axis=1), 512.0, rtol=0.01)
        rows = []
        for u, v in centres:
            j = int(np.argmin(np.hypot(kp[:, 0] - (u + 0.5), kp[:, 1] - (v + 0.5))))
            rows.append([kp[j, 0], kp[j, 1], np.hypot(kp[j, 2], kp[j, 3])])
        found[name] = np.array(rows)
    np.testing.assert_allclose(found["colmap"][:, :2], np.array(centres) + 0.5, atol=0.05)
    np.testing.assert_allclose(found["opencv"], found["colmap"], atol=0.05)


def test_sfm_config_ranges() -> None:
    assert from_dict({"pairing": "exhaustive"}, SfmConfig).pairing == "exhaustive"
    with pytest.raises(ConfigError, match="pairing"):
        from_dict({"pairing": "vocab"}, SfmConfig)
    with pytest.raises(ConfigError, match="prior_sigma_m"):
        from_dict({"prior_sigma_m": 0.0}, SfmConfig)
    with pytest.raises(ConfigError, match="reprojection_loss"):
        from_dict({"reprojection_loss": "tukey"}, SfmConfig)
    with pytest.raises(ConfigError, match="mapping_ba_function_tolerance"):
        from_dict({"mapping_ba_function_tolerance": 0.5}, SfmConfig)
    # The BA between the triangulations stops early; the final one runs to the tighter tolerance.
    assert SfmConfig().mapping_ba_function_tolerance > SfmConfig().ba_function_tolerance


def test_frames_table_round_trip(tmp_path: Path, scene, prior_run) -> None:
    frames = prior_run.frames
    write_frames_json(tmp_path / "frames.json", frames)
    assert read_frames_json(tmp_path / "frames.json") == frames
    write_frames_csv(tmp_path / "frames.csv", frames)
    back = read_frames_csv(tmp_path / "frames.csv")
    assert [f.frame_id for f in back] == [f.frame_id for f in frames]
    for a, b in zip(frames, back):
        assert a.status == b.status and a.t_s == b.t_s
        np.testing.assert_allclose(b.world_from_cam_prior, a.world_from_cam_prior, atol=1e-12)
        if a.world_from_cam_refined is None:
            assert b.world_from_cam_refined is None
        else:
            np.testing.assert_allclose(b.world_from_cam_refined, a.world_from_cam_refined, atol=1e-12)
        np.testing.assert_allclose(b.K, a.K)
    header = frames_to_csv(frames[:1]).splitlines()[0].split(",")
    assert header[:4] == ["frame_id", "agent", "t_s", "status"] and "refined_qw" in header
    (tmp_path / "bad.json").write_text('{"version": 99, "frames": []}')
    with pytest.raises(InputFileError, match="version"):
        read_frames_json(tmp_path / "bad.json")
