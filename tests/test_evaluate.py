"""recon.evaluate: accuracy / completeness / F-score against a known surface, with known errors."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import trimesh

from aerial_common import logcontract as lc
from aerial_common.errors import InputFileError
from aerial_common.run.frames import FrameRecord, write_frames_json
from aerial_common.run.layout import RunLayout
from flightsim.world.structure import StructureConfig, build_turbine
from recon import evaluate as ev

L = 1.0  # box side, m
CENTRE = np.array([0.0, 0.0, 2.0])  # well above the ground-exclusion height


def _box() -> trimesh.Trimesh:
    box = trimesh.creation.box(extents=[L, L, L])
    box.apply_translation(CENTRE)
    return box


def _cfg(**kw) -> ev.EvalConfig:
    base = {"truth_spacing_m": 0.01, "band_edges_m": (0.6, 2.0), "num_threads": 1}
    base.update(kw)
    return ev.EvalConfig(**base)


def _surface_points(mesh: trimesh.Trimesh, spacing: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    pts, face = ev.sample_surface_stratified(mesh, spacing, np.random.default_rng(seed))
    return pts, np.asarray(mesh.face_normals)[face]


def test_exact_points_score_one() -> None:
    box = _box()
    pts, _ = _surface_points(box, 0.007, seed=5)
    r = ev.evaluate_points(pts, box, _cfg())
    o = r["overall"]
    assert o["accuracy_median_m"] < 1e-5
    for k in ("2cm", "5cm", "10cm"):
        assert o["precision"][k] == pytest.approx(1.0)
        assert o["recall"][k] > 0.999
        assert o["f_score"][k] > 0.999
    assert r["counts"]["excluded_ground"] == 0 and r["counts"]["excluded_outside_region"] == 0


def test_constant_offset_of_3cm() -> None:
    box = _box()
    pts, n = _surface_points(box, 0.007, seed=6)
    r = ev.evaluate_points(pts + 0.03 * n, box, _cfg())
    o = r["overall"]
    assert o["accuracy_median_m"] == pytest.approx(0.03, abs=1e-5)
    assert o["precision"]["2cm"] == 0.0
    assert o["precision"]["5cm"] == pytest.approx(1.0)
    # Every truth sample is ≥ 3 cm from the offset cloud.
    assert o["recall"]["2cm"] == 0.0
    assert o["recall"]["5cm"] > 0.99
    assert o["f_score"]["2cm"] == 0.0


def test_gaussian_noise_precision_matches_normal_law() -> None:
    box = _box()
    pts, n = _surface_points(box, 0.007, seed=7)
    sigma = 0.01
    noisy = pts + n * np.random.default_rng(8).normal(0.0, sigma, len(pts))[:, None]
    o = ev.evaluate_points(noisy, box, _cfg())["overall"]
    for t in (0.02, 0.05):
        expected = math.erf(t / sigma / math.sqrt(2.0))  # P(|N(0, σ)| < t)
        # Inward points near an edge may be closer to the neighbouring face: a small upward bias.
        assert o["precision"][f"{t * 100:g}cm"] == pytest.approx(expected, abs=0.01)
    assert o["accuracy_median_m"] == pytest.approx(0.6745 * sigma, rel=0.05)


def test_outlier_cluster_lowers_precision_only() -> None:
    box = _box()
    pts, _ = _surface_points(box, 0.007, seed=9)
    rng = np.random.default_rng(10)
    n_out = len(pts) // 10
    cluster = CENTRE + np.array([0.0, 0.0, 0.5 + 0.3]) + rng.normal(0.0, 0.02, (n_out, 3))  # 30 cm above
    r = ev.evaluate_points(np.vstack([pts, cluster]), box, _cfg())
    o = r["overall"]
    expected = len(pts) / (len(pts) + n_out)
    for k in ("2cm", "5cm", "10cm"):
        assert o["precision"][k] == pytest.approx(expected, abs=1e-3)
        assert o["recall"][k] > 0.999
    assert r["counts"]["evaluated_points"] == len(pts) + n_out  # floaters near the structure count


def test_missing_face_recall() -> None:
    """Drop every point of the +x face: its truth samples are covered only within t of its edges."""
    box = _box()
    pts, n = _surface_points(box, 0.005, seed=11)
    kept = pts[~(n[:, 0] > 0.9)]
    o = ev.evaluate_points(kept, box, _cfg(truth_spacing_m=0.01))["overall"]
    for t in (0.02, 0.05, 0.10):
        face_cover = 1.0 - (1.0 - 2.0 * t / L) ** 2
        expected = 5.0 / 6.0 + face_cover / 6.0
        k = f"{t * 100:g}cm"
        assert o["recall"][k] == pytest.approx(expected, abs=0.01)
        assert o["precision"][k] == pytest.approx(1.0)
        assert o["f_score"][k] == pytest.approx(2 * expected / (1 + expected), abs=0.01)


def test_empty_cloud() -> None:
    r = ev.evaluate_points(np.zeros((0, 3)), _box(), _cfg(truth_spacing_m=0.05))
    o = r["overall"]
    assert o["points"] == 0 and o["precision"]["5cm"] is None and o["accuracy_median_m"] is None
    assert o["recall"]["5cm"] == 0.0 and o["f_score"]["5cm"] is None
    assert "overall" in ev.format_eval(r)


def test_ground_and_background_are_excluded_and_counted() -> None:
    box = trimesh.creation.box(extents=[L, L, L])
    box.apply_translation([0.0, 0.0, 0.5 * L])  # standing on the ground, like the foundation
    pts, _ = _surface_points(box, 0.01, seed=12)
    rng = np.random.default_rng(13)
    r_m, a = rng.uniform(0.9, 1.4, 500), rng.uniform(0.0, 2 * np.pi, 500)  # ≥ 0.19 m beside the box
    ground = np.column_stack([r_m * np.cos(a), r_m * np.sin(a), rng.uniform(-0.05, 0.1, 500)])
    far = rng.uniform(20.0, 40.0, (300, 3))
    r = ev.evaluate_points(np.vstack([pts, ground, far]), box, _cfg())
    c = r["counts"]
    assert c["excluded_ground"] == 500
    assert c["excluded_outside_region"] == 300
    assert c["evaluated_points"] == len(pts)
    assert r["overall"]["precision"]["2cm"] == pytest.approx(1.0)


def _camera_views(n: int) -> list[tuple[np.ndarray, np.ndarray, int, int]]:
    """Cameras at x = 3 m looking along −x at the box (OpenCV axes: z forward, y down)."""
    K = np.array([[500.0, 0.0, 319.5], [0.0, 500.0, 239.5], [0.0, 0.0, 1.0]])
    views = []
    for k in range(n):
        pose = np.eye(4)
        pose[:3, :3] = np.column_stack([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [-1.0, 0.0, 0.0]])
        pose[:3, 3] = CENTRE + np.array([3.0, 0.1 * (k - 1), 0.05 * k])
        views.append((pose, K, 640, 480))
    return views


def test_observed_mask_excludes_unseen_faces() -> None:
    box = _box()
    cfg = _cfg(truth_spacing_m=0.02)
    samples = ev.truth_samples(box, None, cfg)
    counts = ev.observed_counts(samples, box, _camera_views(3), cfg)
    face_x = samples.normals[:, 0]
    assert np.all(counts[face_x > 0.9] == 3)  # the face the cameras look at, seen by all three
    # The far face and the faces seen from behind: unseen, but for the line-of-sight tolerance (1 cm)
    # at the seen face's edges.
    rim = samples.points_m[:, 0] > CENTRE[0] + 0.5 * L - 0.02
    assert np.all(counts[(face_x < 0.9) & ~rim] == 0)
    # Reconstructing only that face is complete over the observed truth, 1/6 over all of it.
    pts, n = _surface_points(box, 0.005, seed=14)
    o = ev.evaluate_points(pts[n[:, 0] > 0.9], box, cfg, counts >= 1, samples=samples)["overall"]
    assert o["recall"]["5cm"] > 0.99
    assert o["recall_all"]["5cm"] == pytest.approx(1 / 6 + (1 - (1 - 0.1) ** 2) * 4 / 6 / 4, abs=0.02)
    assert o["truth_observed"] == int((counts >= 1).sum()) <= int(((face_x > 0.9) | rim).sum())


def test_mesh_offset_by_3cm() -> None:
    box = _box()
    grown = trimesh.creation.box(extents=[L + 0.06] * 3)
    grown.apply_translation(CENTRE)
    r = ev.evaluate_mesh(grown, box, _cfg(mesh_spacing_m=0.01, truth_spacing_m=0.02))
    o = r["overall"]
    assert o["accuracy_median_m"] == pytest.approx(0.03, abs=1e-4)
    # Only the grown box's corners are farther than 5 cm (√3 · 3 cm).
    assert o["precision"]["2cm"] == 0.0 and o["precision"]["5cm"] == pytest.approx(1.0, abs=1e-3)
    assert o["completeness_median_m"] == pytest.approx(0.03, abs=1e-4)  # exact point-to-mesh distance
    assert o["recall"]["2cm"] == 0.0 and o["recall"]["5cm"] == pytest.approx(1.0)


def test_bands_and_textures() -> None:
    """A column from z = 0 to 4 m: points only above 2 m leave the lower bands empty of points."""
    col = trimesh.creation.box(extents=[1.0, 1.0, 4.0])
    col.apply_translation([0.0, 0.0, 2.0])
    cfg = _cfg(truth_spacing_m=0.02, band_edges_m=(0.6, 1.6, 2.0, 3.5), ground_z_max_m=-1.0)
    pts, _ = _surface_points(col, 0.007, seed=15)
    r = ev.evaluate_points(pts[pts[:, 2] > 2.0], col, cfg)
    bands = {b["band"]: b for b in r["bands"]}
    assert bands["foundation"]["texture"] == "textured" and bands["foundation"]["points"] == 0
    assert bands["z 0.6–1.6 m"]["texture"] == "textured"
    assert bands["z 1.6–2 m"]["texture"] == "mixed"
    assert bands["z 2–3.5 m"]["texture"] == "white" and bands["z > 3.5 m"]["texture"] == "white"
    assert bands["z 0.6–1.6 m"]["recall"]["2cm"] == 0.0
    assert bands["z 2–3.5 m"]["recall"]["2cm"] > 0.99
    assert r["textures"]["white"]["precision"]["2cm"] == pytest.approx(1.0)
    text = ev.format_eval(r)
    assert "overall" in text and "z 2–3.5 m" in text and "F@5cm" in text


def test_structure_parts_recognise_the_simulated_turbine(tmp_path) -> None:
    s = build_turbine(StructureConfig())
    mesh = trimesh.Trimesh(np.asarray(s.mesh.vertices, dtype=np.float32), s.mesh.faces, process=False)
    parts = ev.structure_parts(mesh)
    assert parts is not None and np.array_equal(parts, s.face_part)
    path = tmp_path / "structure.ply"
    mesh.export(path)
    _, fallback = ev.load_truth_mesh(path)  # no structure truth beside it: a log of contract 1
    assert fallback is not None and fallback.source == ev.FALLBACK_SOURCE and fallback.foundation == 0
    moved = mesh.copy()
    moved.apply_translation([0.01, 0.0, 0.0])
    assert ev.structure_parts(moved) is None


def test_evaluate_run(tmp_path) -> None:
    layout = RunLayout(tmp_path / "run")
    assert ev.evaluate_run(layout, _cfg()) is None  # no ground truth in the log
    box = _box()
    layout.structure_ply.parent.mkdir(parents=True)
    box.export(layout.structure_ply)
    views = _camera_views(3)
    frames, truth = [], {}
    for k, (pose, K, w, h) in enumerate(views):
        fid = f"agent1/{k:06d}"
        frames.append(
            FrameRecord(
                fid, "agent1", float(k), f"{fid}.jpg", w, h, K, np.zeros(4), pose, status="registered"
            )
        )
        truth[fid] = pose.tolist()
    layout.truth_json.write_text(json.dumps({"world_from_cam": truth}))
    layout.sfm_dir.mkdir(parents=True)
    write_frames_json(layout.sfm_frames, frames)
    pts, n = _surface_points(box, 0.005, seed=16)
    import open3d as o3d

    layout.dense_dir.mkdir(parents=True)
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts[n[:, 0] > 0.9] + [0.01, 0.0, 0.0]))
    o3d.io.write_point_cloud(str(layout.fused_ply), pcd)
    r = ev.evaluate_run(layout, _cfg(truth_spacing_m=0.02))
    assert r is not None and r["mesh"] is None and r["truth"]["views"] == 3
    f = r["fused"]["overall"]
    assert f["accuracy_median_m"] == pytest.approx(0.01, abs=1e-4)
    assert f["precision"]["2cm"] == pytest.approx(1.0) and f["recall"]["2cm"] > 0.99
    assert json.loads(layout.eval_json.read_text())["fused"]["overall"]["points"] == f["points"]
    assert "fused" in ev.format_eval(r)
    assert r["truth"]["parts_source"] is None
    assert any("no structure truth (log contract 1)" in w for w in r["warnings"])


def _box_truth(mesh: trimesh.Trimesh, bands: tuple[lc.TextureBand, ...]) -> lc.StructureTruth:
    """The box's bottom faces as the "foundation" part (id 7), the rest as the "tower" (id 3)."""
    face_part = np.where(np.asarray(mesh.face_normals)[:, 2] < -0.5, 7, 3)
    return lc.StructureTruth(tuple(int(p) for p in face_part), {7: "foundation", 3: "tower"}, bands)


def test_parts_and_textures_come_from_the_structure_truth(tmp_path) -> None:
    """The log's structure truth names the parts and the texture classes: nothing is rebuilt from the
    simulator (the part ids and names are ones flightsim does not use)."""
    box = _box()
    path = tmp_path / "structure.ply"
    box.export(path)
    truth = _box_truth(box, (lc.TextureBand("textured", None),))
    (tmp_path / lc.ATTACHMENT_STRUCTURE_TRUTH).write_bytes(truth.to_json())
    mesh, parts = ev.load_truth_mesh(path)
    assert parts is not None and parts.source == "log" and parts.foundation == 7
    np.testing.assert_array_equal(parts.face_part, truth.face_part)
    cfg = _cfg(band_edges_m=(0.6, 2.0, 2.4))
    pts, _ = _surface_points(mesh, 0.01, seed=3)
    r = ev.evaluate_points(pts, mesh, cfg, parts=parts)
    assert {b["texture"] for b in r["bands"]} == {"textured"}  # the textured look: every band
    assert set(r["parts"]) == {"foundation", "tower"}
    assert r["parts"]["tower"]["precision"]["2cm"] == pytest.approx(1.0)
    bottom = next(b for b in r["bands"] if b["band"] == "foundation")
    assert bottom["truth_samples"] > 0  # the foundation part's samples (z = 1.5 m) are in band 0
    white = _box_truth(
        mesh, (lc.TextureBand("textured", 1.6), lc.TextureBand("mixed", 2.0), lc.TextureBand("white", None))
    )
    (tmp_path / lc.ATTACHMENT_STRUCTURE_TRUTH).write_bytes(white.to_json())
    labels = ev.band_labels(cfg, ev.load_truth_mesh(path)[1])
    assert [t for _, _, t in labels] == ["textured", "mixed", "white", "white"]


def test_structure_truth_must_match_the_mesh(tmp_path) -> None:
    box = _box()
    path = tmp_path / "structure.ply"
    box.export(path)
    truth = _box_truth(box, (lc.TextureBand("white", None),))
    short = lc.StructureTruth(truth.face_part[:-1], truth.part_names, truth.texture_bands)
    (tmp_path / lc.ATTACHMENT_STRUCTURE_TRUTH).write_bytes(short.to_json())
    with pytest.raises(InputFileError, match="11 face part ids for the 12 faces"):
        ev.load_truth_mesh(path)
    (tmp_path / lc.ATTACHMENT_STRUCTURE_TRUTH).write_bytes(b'{"face_part": [1]}')
    with pytest.raises(InputFileError, match="malformed"):
        ev.load_truth_mesh(path)


def test_structure_truth_round_trip_and_bands() -> None:
    truth = lc.StructureTruth(
        (0, 1, 1),
        {0: "foundation", 1: "tower"},
        (lc.TextureBand("textured", 1.6), lc.TextureBand("white", None)),
    )
    assert lc.StructureTruth.from_json(truth.to_json()) == truth
    assert lc.texture_class_at(truth.texture_bands, 1.0) == "textured"
    assert lc.texture_class_at(truth.texture_bands, 8.0) == "white"
    assert lc.texture_class_at(truth.texture_bands, None) == "white"
    bad = lc.StructureTruth((0,), {0: "x"}, (lc.TextureBand("shiny", None),))
    with pytest.raises(ValueError, match="texture bands"):
        lc.StructureTruth.from_json(bad.to_json())
