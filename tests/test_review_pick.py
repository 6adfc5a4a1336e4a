"""review.surface (click ray -> site-frame point) and review.visibility (which frames see a point, best view,
crop), against exact geometry; and the issue's ground-truth localisation: the true defect's pixel, clicked
in a frame through the same pick function the GUI uses, lands within 5 cm (median) of the true defect on the
reconstructed surface and within 25 cm through the approximate structure model and the UWB pose."""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from aerial_common.errors import InputFileError, UserError
from aerial_common.frames import look_at
from aerial_common.run.frames import FrameRecord, write_frames_json
from aerial_common.run.layout import RunLayout
from flightsim.world.structure import PART_BLADE, PART_TOWER, StructureConfig, build_turbine
from review.surface import Surface, SurfaceConfig, TriangleMesh, pixel_ray
from review.visibility import best_view, crop, observations, view_scores

W, H = 640, 480
K = np.array([[520.0, 0.0, 319.5], [0.0, 520.0, 239.5], [0.0, 0.0, 1.0]])
DIST = np.array([-0.08, 0.02, 0.0005, -0.0004, 0.0])  # mild barrel distortion: exercises undistortion


def plane(
    z_m: float, half_m: float = 5.0, n: int = 20, hole: tuple[float, float] | None = None
) -> TriangleMesh:
    """A square in the plane z = z_m (n x n cells, two triangles each), optionally without the cells whose
    centre lies within hole = (centre x, radius) on the x axis."""
    xs = np.linspace(-half_m, half_m, n + 1)
    gx, gy = np.meshgrid(xs, xs, indexing="ij")
    verts = np.column_stack([gx.ravel(), gy.ravel(), np.full(gx.size, z_m)])
    faces = []
    for i in range(n):
        for j in range(n):
            a, b = i * (n + 1) + j, (i + 1) * (n + 1) + j
            c, d = b + 1, a + 1
            cx, cy = (xs[i] + xs[i + 1]) / 2, (xs[j] + xs[j + 1]) / 2
            if hole is not None and math.hypot(cx - hole[0], cy) < hole[1]:
                continue
            faces += [(a, b, c), (a, c, d)]
    return TriangleMesh(verts, np.array(faces, dtype=np.int64))


def frame(
    fid: str,
    world_from_cam: np.ndarray,
    *,
    prior: np.ndarray | None = None,
    registered: bool = True,
    t_s: float = 0.0,
    dist: np.ndarray = DIST,
) -> FrameRecord:
    return FrameRecord(
        frame_id=fid,
        agent=fid.split("/")[0],
        t_s=t_s,
        image_path=f"{fid}.jpg",
        width=W,
        height=H,
        K=K,
        dist=dist,
        world_from_cam_prior=world_from_cam if prior is None else prior,
        status="registered" if registered else "unregistered",
        world_from_cam_refined=world_from_cam if registered else None,
    )


def project(world_from_cam: np.ndarray, x_m: np.ndarray, dist: np.ndarray = DIST) -> tuple[float, float]:
    cam_from_world = np.linalg.inv(world_from_cam)
    rvec, _ = cv2.Rodrigues(cam_from_world[:3, :3])
    px, _ = cv2.projectPoints(np.asarray(x_m, float).reshape(1, 1, 3), rvec, cam_from_world[:3, 3], K, dist)
    return float(px[0, 0, 0]), float(px[0, 0, 1])


# --------------------------------------------------------------------------- rays and picks


def test_pixel_ray_inverts_the_distorted_projection() -> None:
    pose = look_at([1.0, -6.0, 2.0], [0.3, 0.0, 1.5]).matrix()
    f = frame("a/1", pose)
    rng = np.random.default_rng(3)
    for x in rng.uniform([-3, -1, 0], [3, 1, 3], (20, 3)):
        u, v = project(pose, x)
        o, d = pixel_ray(f, u, v, pose)
        assert np.allclose(o, pose[:3, 3])
        assert abs(np.linalg.norm(d) - 1.0) < 1e-12
        off = (x - o) - ((x - o) @ d) * d  # the point's distance from the ray
        assert np.linalg.norm(off) < 1e-5 * np.linalg.norm(x - o)


def test_pick_ray_on_a_mesh_gives_the_exact_point_and_a_normal_facing_the_ray() -> None:
    s = Surface(mesh=plane(0.0), structure=plane(0.0))
    for origin, target in (([0.3, 0.2, 4.0], [1.0, -2.0, 0.0]), ([0.0, 0.0, -3.0], [2.5, 1.5, 0.0])):
        o, x = np.array(origin), np.array(target)
        p = s.pick_ray(o, x - o)
        assert p is not None and p.hit == "mesh" and p.confidence == "surface"
        assert np.linalg.norm(p.position_m - x) < 1e-4
        assert abs(p.distance_m - np.linalg.norm(x - o)) < 1e-4
        assert np.allclose(p.normal, [0, 0, np.sign(o[2])], atol=1e-6)  # towards the side the ray came from
    assert s.pick_ray([0.0, 0.0, 4.0], [0.0, 0.0, 1.0]) is None  # looking away
    assert s.pick_ray([20.0, 0.0, 4.0], [0.0, 0.0, -1.0]) is None  # beside the plane
    with pytest.raises(ValueError):
        s.pick_ray([0.0, 0.0, 4.0], [0.0, 0.0, 0.0])


def test_structure_model_is_the_fallback_and_bridges_holes_in_the_mesh() -> None:
    # The mesh (z = 0) has a hole around x = 0 and a far wall (z = -3) behind it; the structure is whole.
    mesh = plane(0.0, hole=(0.0, 1.5))
    wall = plane(-3.0, half_m=8.0)
    both = TriangleMesh(
        np.vstack([mesh.vertices_m, wall.vertices_m]),
        np.vstack([mesh.triangles, wall.triangles + len(mesh.vertices_m)]),
    )
    s = Surface(mesh=both, structure=plane(0.02))
    p = s.pick_ray([3.0, 0.0, 5.0], [0.0, 0.0, -1.0])  # outside the hole: the mesh
    assert p.hit == "mesh" and abs(p.position_m[2]) < 1e-5
    p = s.pick_ray([0.0, 0.0, 5.0], [0.0, 0.0, -1.0])  # through the hole: the far wall is not the answer
    assert p.hit == "structure" and p.confidence == "approximate" and abs(p.position_m[2] - 0.02) < 1e-5
    p = s.pick_ray([6.5, 0.0, 5.0], [0.0, 0.0, -1.0])  # beside the structure model: the wall is real
    assert p.hit == "mesh" and abs(p.position_m[2] + 3.0) < 1e-5
    only_structure = Surface(structure=plane(0.0))
    p = only_structure.pick_ray([1.0, 1.0, 2.0], [0.0, 0.0, -1.0])
    assert p.hit == "structure" and p.confidence == "approximate"
    assert Surface().pick_ray([0, 0, 1], [0, 0, -1]) is None


def test_points_pick_lands_on_the_sampled_surface_and_ignores_a_lone_point_in_front() -> None:
    rng = np.random.default_rng(5)
    pts = np.column_stack(
        [rng.uniform(-3, 3, 20000), rng.uniform(-3, 3, 20000), rng.normal(0.0, 0.003, 20000)]
    )
    pts = np.vstack([pts, [[0.5, 0.5, 1.0]]])  # triangulation noise between the camera and the surface
    s = Surface(points_m=pts)
    assert s.has_points and not s.has_mesh
    errors = []
    for target in rng.uniform(-2, 2, (30, 2)):
        o = np.array([0.4, -0.3, 6.0])
        x = np.array([*target, 0.0])
        p = s.pick_ray(o, x - o)
        assert p is not None and p.hit == "points" and p.confidence == "surface"
        errors.append(np.linalg.norm(p.position_m - x))
        assert p.normal[2] > 0.98  # PCA normal of the neighbourhood, facing the camera
    assert np.median(errors) < 0.01
    p = s.pick_ray([0.5, 0.5, 6.0], [0.0, 0.0, -1.0])
    assert abs(p.position_m[2]) < 0.02  # through the lone point onto the surface
    assert s.pick_ray([0.0, 0.0, 6.0], [0.0, 0.0, 1.0]) is None


def test_pick_pixel_uses_the_refined_pose_on_the_surface_and_the_prior_on_the_structure() -> None:
    true_pose = look_at([0.5, -1.0, 6.0], [0.0, 0.0, 0.0]).matrix()
    shifted = true_pose.copy()
    shifted[:3, 3] += [0.3, 0.0, 0.0]  # a UWB pose 30 cm off
    x = np.array([0.7, 0.4, 0.0])
    u, v = project(true_pose, x)
    s = Surface(mesh=plane(0.0), structure=plane(0.0))
    reg = frame("a/1", true_pose, prior=shifted, registered=True)
    p = s.pick_pixel(reg, u, v)
    assert p.hit == "mesh" and p.confidence == "surface" and np.linalg.norm(p.position_m - x) < 1e-4
    assert p.pose == "refined" and s.pick_ray(p.position_m + [0, 0, 1], [0, 0, -1]).pose is None
    unreg = frame("a/1", true_pose, prior=shifted, registered=False)
    p = s.pick_pixel(unreg, u, v)
    assert p.hit == "structure" and p.confidence == "approximate" and p.pose == "prior"
    assert abs(np.linalg.norm(p.position_m - x) - 0.3) < 1e-3  # the prior's offset, exactly
    # No structure model: the prior's ray meets the reconstruction, but the pick stays approximate.
    p = Surface(mesh=plane(0.0)).pick_pixel(unreg, u, v)
    assert p.hit == "mesh" and p.confidence == "approximate"
    with pytest.raises(UserError, match="calibration"):
        s.pick_pixel(unreg.replace(K=None), u, v)


def test_visible_is_blocked_by_an_occluder_but_not_by_the_surface_the_point_lies_on() -> None:
    s = Surface(mesh=plane(0.0, half_m=1.0), structure=None)
    below, above = np.array([0.0, 0.0, -2.0]), np.array([0.2, 0.1, 3.0])
    assert not s.visible(below, above)
    assert s.visible(np.array([0.2, 0.1, 0.0]), above)  # on the plane itself
    assert s.visible(np.array([3.0, 0.0, -2.0]), above)  # beside the occluder
    got = s.visible_from(below, np.array([above, [0.0, 0.0, -5.0], [4.0, 0.0, 3.0]]))
    assert got.tolist() == [False, True, True]
    assert Surface().visible(below, above)  # nothing known that could hide it


def test_from_run_reads_mesh_else_points_and_the_structure_and_refuses_damaged_files(tmp_path: Path) -> None:
    layout = RunLayout(tmp_path / "run")
    assert not Surface.from_run(layout).has_reconstruction
    t = build_turbine(StructureConfig(radial_segments=24))
    layout.structure_ply.parent.mkdir(parents=True)
    t.mesh.export(layout.structure_ply)
    layout.points_ply.parent.mkdir(parents=True)
    trimesh.PointCloud(t.mesh.sample(3000, seed=1)).export(layout.points_ply)
    s = Surface.from_run(layout)
    assert s.has_structure and s.has_points and not s.has_mesh and len(s.points_m) == 3000
    layout.mesh_ply.parent.mkdir(parents=True)
    t.mesh.export(layout.mesh_ply)
    s = Surface.from_run(layout)
    assert s.has_mesh and not s.has_points
    layout.mesh_ply.write_bytes(b"not a mesh at all")
    with pytest.raises(InputFileError, match="mesh.ply"):
        Surface.from_run(layout)
    layout.mesh_ply.write_bytes(b"ply\nformat ascii 1.0\nelement vertex 0\nend_header\n")
    with pytest.raises(InputFileError, match="mesh.ply"):
        Surface.from_run(layout)


# --------------------------------------------------------------------------- visibility


def cylinder(radius_m: float = 2.0, height_m: float = 10.0) -> TriangleMesh:
    m = trimesh.creation.cylinder(radius=radius_m, height=height_m, sections=96)
    m.apply_translation([0.0, 0.0, height_m / 2])
    return TriangleMesh(np.asarray(m.vertices, float), np.asarray(m.faces, np.int64))


def ring_frames(n: int, radius_m: float = 8.0, z_m: float = 5.0) -> list[FrameRecord]:
    out = []
    for k in range(n):
        a = 2 * math.pi * k / n
        eye = [radius_m * math.cos(a), radius_m * math.sin(a), z_m]
        out.append(
            frame(f"a/{k:03d}", look_at(eye, [0.0, 0.0, z_m]).matrix(), t_s=float(k), registered=k % 2 == 0)
        )
    return out


def test_observations_match_a_brute_force_check_over_every_frame() -> None:
    cyl = cylinder()
    s = Surface(mesh=cyl)
    frames = ring_frames(72)
    frames += [frame("b/away", look_at([0.0, -8.0, 5.0], [0.0, -20.0, 5.0]).matrix(), t_s=100.0)]
    frames += [frame("b/high", look_at([0.0, -8.0, 30.0], [0.0, 0.0, 30.0]).matrix(), t_s=101.0)]
    x = np.array([0.0, -2.0, 5.0])  # on the cylinder, facing -y
    n = np.array([0.0, -1.0, 0.0])
    obs = observations(x, n, frames, s, max_angle_deg=75.0)
    got = {o.frame_id for o in obs}
    expected = set()
    for f in frames:
        pose = f.world_from_cam
        z = (np.linalg.inv(pose) @ [*x, 1.0])[2]
        u, v = project(pose, x)
        ray = x - pose[:3, 3]
        angle = math.degrees(math.acos(-(ray @ n) / np.linalg.norm(ray)))
        inside = -0.5 <= u <= W - 0.5 and -0.5 <= v <= H - 0.5
        if z > 0 and inside and angle <= 75.0 and s.visible(x, pose[:3, 3]):
            expected.add(f.frame_id)
    assert got == expected
    assert 10 <= len(got) <= 36  # a band of the ring on the -y side; the far side is hidden by the cylinder
    assert "b/away" not in got and "b/high" not in got
    assert [o.frame_id for o in obs] == sorted(
        got, key=lambda fid: next(f.t_s for f in frames if f.frame_id == fid)
    )
    for o in obs:
        f = next(f for f in frames if f.frame_id == o.frame_id)
        assert np.allclose((o.u_px, o.v_px), project(f.world_from_cam, x), atol=1e-6)
        assert abs(o.distance_m - np.linalg.norm(x - f.world_from_cam[:3, 3])) < 1e-9
        assert o.registered == (f.status == "registered")
    # Without the occluder (structure-less, mesh-less surface) the back side's frames are still refused by
    # the angle test: the defect faces away from them.
    assert {o.frame_id for o in observations(x, n, frames, Surface())} == got


def test_best_view_prefers_registered_head_on_close_centred() -> None:
    frames = ring_frames(72)
    x, n = np.array([0.0, -2.0, 5.0]), np.array([0.0, -1.0, 0.0])
    obs = observations(x, n, frames, Surface(mesh=cylinder()))
    best = best_view(obs, frames)
    assert best is not None and best.registered and best.angle_deg < 6.0
    assert best.frame_id == "a/054"  # the camera straight out along -y (k = 54 of 72, registered)
    scores = view_scores(obs, {f.frame_id: f for f in frames})
    assert scores.argmax() == obs.index(best)
    assert best_view([]) is None
    # An unregistered head-on view loses to a registered one slightly off axis.
    head_on = next(f for f in frames if f.frame_id == "a/054")
    unreg = [f for f in frames if f is not head_on]
    unreg.append(head_on.replace(status="unregistered", world_from_cam_refined=None))
    best2 = best_view(observations(x, n, unreg, Surface(mesh=cylinder())), unreg)
    assert best2.registered and best2.frame_id in ("a/052", "a/056")


def test_crop_is_centred_on_the_pixel_and_padded_outside_the_image(tmp_path: Path) -> None:
    layout = RunLayout(tmp_path)
    f = frame("a/000001", np.eye(4))
    img = np.zeros((H, W, 3), np.uint8)
    img[..., 0] = (np.arange(W) % 256)[None, :]  # red = column, green = row: the crop's origin is readable
    img[..., 1] = (np.arange(H) % 256)[:, None]
    layout.image(f).parent.mkdir(parents=True)
    assert cv2.imwrite(str(layout.image(f).with_suffix(".png")), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    f = f.replace(image_path="a/000001.png")
    c = crop(layout, f, 100.2, 50.7, size_px=40)
    assert c.shape == (40, 40, 3) and c.dtype == np.uint8
    assert c[20, 20, 0] == 100 and c[20, 20, 1] == 51  # the clicked pixel sits at the centre
    assert np.array_equal(c, img[31:71, 80:120])
    c = crop(layout, f, 3.0, 470.0, size_px=40)  # at the bottom-left corner
    assert c[20, 20, 0] == 3 and c[20, 20, 1] == 470 % 256
    assert np.all(c[:, :17] == 128) and np.all(c[30:] == 128)  # outside the image: mid-grey
    assert np.array_equal(c[:30, 17:], img[450:, :23])
    with pytest.raises(InputFileError, match="a/000002"):
        crop(layout, f.replace(frame_id="a/000002", image_path="a/000002.jpg"), 10, 10)


# --------------------------------------------------------------------------- ground-truth localisation

# Pose errors like those measured on runs/sample against its truth.json (medians): SfM-refined camera centres
# 4.3 cm and orientations 0.14 deg, white (per-axis sigma = median / 1.54, the median of |N(0, s^2 I3)| being
# 1.54 s); UWB priors 4.6 cm and 0.97 deg, mostly a slow drift of the estimate (world-frame attitude and
# position errors, sinusoids of 1-3 minute periods) plus a little white noise.
REFINED_SIGMA_M, REFINED_SIGMA_DEG = 0.043 / 1.54, 0.14 / 1.54
PRIOR_MEDIAN_M, PRIOR_MEDIAN_DEG = 0.046, 0.97
MESH_NOISE_M = 0.01  # the "reconstructed" mesh: the true surface with 1 cm noise on its vertices
FRAME_DT_S = 2.0
UNREGISTERED_EVERY = 4  # every 4th frame failed to register in SfM: it keeps its UWB pose only


def drift(t_s: np.ndarray, median: float, rng: np.random.Generator) -> np.ndarray:
    """(N, 3) slowly varying errors (plus 10 % white noise) scaled to the given median norm."""
    period = rng.uniform(60.0, 180.0, 3)
    phase = rng.uniform(0.0, 2 * math.pi, 3)
    e = np.sin(2 * math.pi * t_s[:, None] / period + phase) + 0.1 * rng.standard_normal((len(t_s), 3))
    return e * median / np.median(np.linalg.norm(e, axis=1))


@pytest.fixture(scope="module")
def simulated_run(tmp_path_factory: pytest.TempPathFactory) -> dict:
    """A tiny simulated inspection written as a run directory: the flightsim turbine as the approximate
    structure model (exact, as the simulator logs it), the same surface with vertex noise as the dense mesh
    (a stand-in until a dense reconstruction of a simulated run is cheap enough for a unit test), frames at
    the paper's 7 m standoff around the tower (agent1) and 9 m from the down-pointing blade (agent2), with
    true poses, SfM-like refined poses and drifting UWB-like priors; every 4th frame unregistered."""
    rng = np.random.default_rng(2026)
    layout = RunLayout(tmp_path_factory.mktemp("sim") / "run")
    turbine = build_turbine(StructureConfig(radial_segments=48))
    mesh = turbine.mesh.copy()
    layout.structure_ply.parent.mkdir(parents=True)
    mesh.export(layout.structure_ply)
    fine = mesh.subdivide()
    noisy = fine.vertices + rng.normal(0.0, MESH_NOISE_M, fine.vertices.shape) * fine.vertex_normals
    layout.mesh_ply.parent.mkdir(parents=True)
    trimesh.Trimesh(noisy, fine.faces, process=False).export(layout.mesh_ply)
    cx, cy = turbine.axis_xy_m
    hub = turbine.hub_centre_m
    true_poses: dict[str, dict[str, np.ndarray]] = {"agent1": {}, "agent2": {}}
    for k, z in enumerate(np.arange(4.0, 26.0, 2.0)):  # rings of 6 views, one level per ring
        for j in range(6):
            a = 2 * math.pi * (j + 0.5 * (k % 2)) / 6
            r = float(turbine.tower_radius_at(z)) + 7.0
            eye = [cx + r * math.cos(a), cy + r * math.sin(a), z]
            true_poses["agent1"][f"agent1/{6 * k + j:04d}"] = look_at(eye, [cx, cy, z - 0.5]).matrix()
    for j, z in enumerate(np.arange(46.0, 62.0, 1.5)):  # the blade pointing down, seen from upwind
        eye = [hub[0] + 9.0, hub[1] + (1.5 if j % 2 else -1.5), z]
        true_poses["agent2"][f"agent2/{j:04d}"] = look_at(eye, [hub[0], hub[1], z]).matrix()
    frames = []
    for agent, poses in true_poses.items():
        t_s = FRAME_DT_S * np.arange(len(poses))
        d_rot = drift(t_s, math.radians(PRIOR_MEDIAN_DEG), rng)
        d_pos = drift(t_s, PRIOR_MEDIAN_M, rng)
        for i, (fid, pose) in enumerate(poses.items()):
            prior = pose.copy()
            prior[:3, :3] = Rotation.from_rotvec(d_rot[i]).as_matrix() @ pose[:3, :3]
            prior[:3, 3] += d_pos[i]
            refined = pose.copy()
            refined[:3, :3] = (
                Rotation.from_rotvec(rng.normal(0.0, math.radians(REFINED_SIGMA_DEG), 3)).as_matrix()
                @ pose[:3, :3]
            )
            refined[:3, 3] += rng.normal(0.0, REFINED_SIGMA_M, 3)
            registered = i % UNREGISTERED_EVERY != UNREGISTERED_EVERY - 1
            frames.append(
                FrameRecord(
                    fid,
                    agent,
                    float(t_s[i]),
                    f"{fid}.jpg",
                    W,
                    H,
                    K,
                    DIST,
                    prior,
                    status="registered" if registered else "unregistered",
                    world_from_cam_refined=refined if registered else None,
                )
            )
    write_frames_json(layout.frames_json, frames)
    pts, normals, parts = turbine.sample_surface(0.5, rng)
    tower = (parts == PART_TOWER) & (pts[:, 2] > 3.0) & (pts[:, 2] < 26.0)
    keep = tower | (parts >= PART_BLADE) & (pts[:, 2] < 60.0)
    pick = rng.choice(np.flatnonzero(keep), 60, replace=False)
    truth = {fid: pose for poses in true_poses.values() for fid, pose in poses.items()}
    return {"layout": layout, "true_poses": truth, "defects": list(zip(pts[pick], normals[pick]))}


def clicks(run: dict, frames: list[FrameRecord]) -> list[tuple[np.ndarray, FrameRecord, float, float]]:
    """(true defect, recorded frame, u, v): each true defect projected with the TRUE pose into every one of
    `frames` that sees it (in view, facing it within 60 deg, not hidden by the true structure)."""
    structure = Surface.from_run(run["layout"]).structure
    truth = Surface(structure=structure)
    true_frames = [
        f.replace(status="registered", world_from_cam_refined=run["true_poses"][f.frame_id]) for f in frames
    ]
    by_id = {f.frame_id: f for f in frames}
    return [
        (x, by_id[o.frame_id], o.u_px, o.v_px)
        for x, n in run["defects"]
        for o in observations(x, n, true_frames, truth, max_angle_deg=60.0)
    ]


def pick_errors(surface: Surface, cases: list) -> tuple[np.ndarray, list]:
    """Distance (m) from each click's pick (Surface.pick_pixel, the GUI's pick) to the true defect."""
    picks = [surface.pick_pixel(f, u, v) for _, f, u, v in cases]
    errors = [
        np.inf if p is None else float(np.linalg.norm(p.position_m - x)) for p, (x, *_) in zip(picks, cases)
    ]
    return np.array(errors), picks


def test_defect_localisation_on_the_reconstructed_surface_within_5_cm(simulated_run: dict) -> None:
    layout: RunLayout = simulated_run["layout"]
    registered = [f for f in layout.load_frames() if f.status == "registered"]
    cases = clicks(simulated_run, registered)
    assert len(cases) >= 150
    errors, picks = pick_errors(Surface.from_run(layout), cases)
    assert sum(p is not None and p.confidence == "surface" for p in picks) >= 0.95 * len(picks)
    assert np.median(errors) <= 0.05, f"median {np.median(errors):.3f} m over {len(errors)} clicks"
    assert np.mean(errors < 0.15) >= 0.9


def test_defect_localisation_on_the_approximate_model_via_uwb_pose_within_25_cm(simulated_run: dict) -> None:
    # Every frame as if SfM had registered none: the UWB pose and the structure model are all there is.
    layout: RunLayout = simulated_run["layout"]
    frames = [f.replace(status="unregistered", world_from_cam_refined=None) for f in layout.load_frames()]
    cases = clicks(simulated_run, frames)
    assert len(cases) >= 150
    errors, picks = pick_errors(Surface.from_run(layout, SurfaceConfig(drift_max_gap_s=0.0)), cases)
    assert all(p is not None and (p.hit, p.confidence) == ("structure", "approximate") for p in picks)
    assert np.median(errors) <= 0.25, f"median {np.median(errors):.3f} m over {len(errors)} clicks"
    # Worse than on the surface: a degree of UWB attitude error moves the ray by ~12 cm at the standoff.
    assert np.median(errors) > 0.06


def test_unregistered_frames_between_registered_ones_get_their_drift_corrected(simulated_run: dict) -> None:
    layout: RunLayout = simulated_run["layout"]
    unregistered = [f for f in layout.load_frames() if f.status == "unregistered"]
    cases = clicks(simulated_run, unregistered)
    assert len(cases) >= 30
    corrected = Surface.from_run(layout)
    kinds = [corrected.pose_of(f)[1] for _, f, _, _ in cases]
    # A sequence's last frame has no later neighbour to interpolate from.
    assert kinds.count("corrected") >= 0.8 * len(kinds)
    with_drift, picks = pick_errors(corrected, cases)
    assert all(p is not None and p.confidence == "approximate" for p in picks)
    uwb_only, _ = pick_errors(Surface.from_run(layout, SurfaceConfig(drift_max_gap_s=0.0)), cases)
    assert np.median(with_drift) < 0.6 * np.median(uwb_only)
    assert np.median(with_drift) <= 0.08


def test_drift_correction_interpolates_between_registered_neighbours_only() -> None:
    truth = [look_at([8.0 * math.cos(a), 8.0 * math.sin(a), 5.0], [0.0, 0.0, 5.0]).matrix() for a in range(6)]
    offset = np.eye(4)
    offset[:3, :3] = Rotation.from_rotvec([0.0, 0.0, math.radians(1.0)]).as_matrix()
    offset[:3, 3] = [0.05, -0.02, 0.03]
    frames = []
    for i, pose in enumerate(truth):
        prior = pose.copy()
        prior[:3, :3] = offset[:3, :3].T @ pose[:3, :3]  # a constant world-frame drift
        prior[:3, 3] -= offset[:3, 3]
        frames.append(
            frame(f"a/{i}", pose, prior=prior, registered=i in (0, 1, 3, 5), t_s=[0, 2, 4, 6, 8, 30][i])
        )
    s = Surface(frames=frames, config=SurfaceConfig(drift_max_gap_s=6.0))
    poses, kinds = s.poses_of(frames)
    assert kinds == ["refined", "refined", "corrected", "refined", "prior", "refined"]
    assert np.allclose(poses[2], truth[2], atol=1e-9)  # a constant drift is removed exactly
    assert np.array_equal(poses[4], frames[4].world_from_cam_prior)  # neighbours 8 s and 22 s away: too far
    assert s.pose_of(frames[5])[1] == "refined"
    assert s.pose_of(frames[4].replace(t_s=40.0))[1] == "prior"  # after the last registered frame
    off = Surface(frames=frames, config=SurfaceConfig(drift_max_gap_s=0.0))
    assert off.poses_of(frames)[1][2] == "prior"
