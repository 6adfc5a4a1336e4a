"""recon.mount: the camera mount recovered from synthetic relative rotations and directions (with noise and
outliers), the trust decision on the rotation priors, and the lever-arm check."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from aerial_common.run.frames import FrameRecord
from recon import mount


def _flight(rng: np.random.Generator, n: int) -> list[np.ndarray]:
    """True world_from_cam of a forward camera on a drone circling a tower: yaw follows the orbit, roll and
    pitch a few degrees (the rotation axes between views are all close to vertical)."""
    out = []
    fwd = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])  # body_from_cam, forward camera
    for k in range(n):
        a = 2 * np.pi * k / n
        body = Rotation.from_euler("ZYX", [a + np.pi, rng.normal(0, 0.05), rng.normal(0, 0.05)]).as_matrix()
        m = np.eye(4)
        m[:3, :3] = body @ fwd
        m[:3, 3] = [7.0 * np.cos(a), 7.0 * np.sin(a), 3.0 + 0.05 * k]
        out.append(m)
    return out


class _Rel:
    def __init__(self, name1: str, name2: str, rotation: np.ndarray, direction: np.ndarray) -> None:
        self.name1, self.name2, self.rotation, self.direction = name1, name2, rotation, direction


def _relative(
    truth: list[np.ndarray], rng: np.random.Generator, outliers: float, noise_deg: float = 0.5
) -> list[_Rel]:
    """What two-view geometry measures between neighbours (up to 3 apart): cam_j_from_cam_i and camera i's
    centre direction seen from j, with noise; a fraction `outliers` replaced by random ones."""
    out = []
    for i in range(len(truth)):
        for j in range(i + 1, min(len(truth), i + 4)):
            ci, cj = truth[i], truth[j]
            r = cj[:3, :3].T @ ci[:3, :3]
            d = cj[:3, :3].T @ (ci[:3, 3] - cj[:3, 3])
            noise = Rotation.from_rotvec(rng.normal(0, np.radians(noise_deg), 3)).as_matrix()
            r = noise @ r
            d = d / np.linalg.norm(d) + rng.normal(0, np.radians(noise_deg), 3)
            if rng.random() < outliers:
                r = Rotation.random(random_state=int(rng.integers(1 << 30))).as_matrix()
                d = rng.normal(size=3)
            out.append(_Rel(f"f{i}", f"f{j}", r, d / np.linalg.norm(d)))
    return out


def _priors(truth: list[np.ndarray], y: np.ndarray) -> list[np.ndarray]:
    """Priors that assumed the wrong mount: true C = P · Yᵀ, so P = C · Y."""
    out = []
    for c in truth:
        p = c.copy()
        p[:3, :3] = c[:3, :3] @ y
        out.append(p)
    return out


def _frames(poses: list[np.ndarray], agent: str = "a") -> list[FrameRecord]:
    return [
        FrameRecord(f"{agent}/{k:03d}", agent, float(k), f"{k}.jpg", 64, 48, None, np.zeros(4), p)
        for k, p in enumerate(poses)
    ]


@pytest.mark.parametrize(
    "mount_rot",
    [
        Rotation.from_euler("z", 90, degrees=True),  # camera looking sideways (about body z = image -y)
        Rotation.from_euler("y", 180, degrees=True),  # camera looking backwards
        Rotation.from_euler("z", 90, degrees=True) * Rotation.from_euler("x", 30, degrees=True),
    ],
)
def test_mount_recovered_with_outliers(mount_rot: Rotation) -> None:
    rng = np.random.default_rng(7)
    truth = _flight(rng, 40)
    y = mount_rot.as_matrix()
    rel = _relative(truth, rng, outliers=0.3)
    pairs = mount.pair_measurements(_priors(truth, y), {f"f{k}": k for k in range(40)}, rel)
    est = mount.estimate_mount(pairs)
    assert est is not None and est.well_conditioned
    assert mount.angle_deg(est.correction.T @ y) < 1.0
    assert abs(est.difference_deg - mount.angle_deg(y)) < 1.0
    assert 0.55 <= est.inlier_fraction <= 0.85 and est.logged_inlier_fraction < 0.2


def test_check_reports_and_rederives_the_rotation_priors() -> None:
    rng = np.random.default_rng(1)
    truth = _flight(rng, 40)
    y = Rotation.from_euler("z", 90, degrees=True).as_matrix()
    frames = _frames(_priors(truth, y))
    names = [f"f{k}" for k in range(40)]
    check = mount.check_rotation_priors(frames, names, _relative(truth, rng, outliers=0.2))
    rep = check.report["a"]
    assert check.trusted and rep["decision"] == "estimated" and abs(rep["difference_deg"] - 90.0) < 1.0
    assert any("differs from the log's by 90." in w for w in check.warnings)
    for f, c in zip(check.frames, truth):
        assert mount.angle_deg(f.world_from_cam_prior[:3, :3].T @ c[:3, :3]) < 1.0
        np.testing.assert_allclose(f.world_from_cam_prior[:3, 3], c[:3, 3])  # positions kept
    # Frames SfM did not see (non-keyframes) get the same correction from the report alone.
    report = {"agents": check.report}
    others = mount.rederive_priors(frames, report, skip={frames[0].frame_id})
    assert np.array_equal(others[0].world_from_cam_prior, frames[0].world_from_cam_prior)
    for a, b in zip(others[1:], check.frames[1:]):
        np.testing.assert_allclose(a.world_from_cam_prior, b.world_from_cam_prior, atol=1e-9)


def test_correct_priors_are_kept() -> None:
    rng = np.random.default_rng(2)
    truth = _flight(rng, 30)
    frames = _frames(truth)
    check = mount.check_rotation_priors(frames, [f"f{k}" for k in range(30)], _relative(truth, rng, 0.2))
    assert check.trusted and check.report["a"]["decision"] == "logged" and not check.warnings
    assert all(
        np.array_equal(a.world_from_cam_prior, b.world_from_cam_prior) for a, b in zip(check.frames, frames)
    )


def test_rotation_priors_that_do_not_hold_mean_positions_only() -> None:
    """A rotation prior off by a different 20-60° in every frame (an unlogged gimbal): no fixed mount
    explains the images, so SfM must use the positions only."""
    rng = np.random.default_rng(3)
    truth = _flight(rng, 40)
    bad = []
    for c in truth:
        p = c.copy()
        axis = rng.normal(size=3)
        p[:3, :3] = (
            c[:3, :3]
            @ Rotation.from_rotvec(axis / np.linalg.norm(axis) * np.radians(rng.uniform(20, 60))).as_matrix()
        )
        bad.append(p)
    check = mount.check_rotation_priors(
        _frames(bad), [f"f{k}" for k in range(40)], _relative(truth, rng, 0.1)
    )
    assert not check.trusted and check.report["a"]["decision"] == "positions_only"
    assert any("position priors only" in w for w in check.warnings)


def test_too_few_pairs_leave_the_priors_untested() -> None:
    rng = np.random.default_rng(4)
    truth = _flight(rng, 4)
    check = mount.check_rotation_priors(_frames(truth), [f"f{k}" for k in range(4)], _relative(truth, rng, 0))
    assert check.trusted and check.report["a"]["decision"] == "untested"


def test_lever_arm_check_finds_a_missing_offset() -> None:
    rng = np.random.default_rng(5)
    truth = _flight(rng, 30)
    delta = np.array([0.0, 0.03, 0.12])  # camera axes: the camera 12 cm ahead of where the priors say
    frames = []
    for f, c in zip(_frames(truth), truth):
        ref = c.copy()
        ref[:3, 3] = c[:3, 3] + c[:3, :3] @ delta + rng.normal(0, 0.01, 3)
        frames.append(f.replace(status="registered", world_from_cam_refined=ref))
    check = mount.lever_arm_check(frames)
    np.testing.assert_allclose(check["a"]["offset_m"], delta, atol=0.01)
    assert len(mount.lever_arm_warnings(check)) == 1
    exact = [f.replace(world_from_cam_refined=f.world_from_cam_prior) for f in frames]
    assert mount.lever_arm_warnings(mount.lever_arm_check(exact)) == []


def test_registered_model_gives_the_mount_to_a_fraction_of_a_degree() -> None:
    rng = np.random.default_rng(6)
    truth = _flight(rng, 30)
    y = Rotation.from_euler("z", 180, degrees=True).as_matrix()
    logged = _frames(_priors(truth, y))
    names = [f"f{k}" for k in range(30)]
    posed = {}
    for n, c in zip(names[:20], truth):  # 20 registered, 1 of them badly
        m = c.copy()
        m[:3, :3] = Rotation.from_rotvec(rng.normal(0, np.radians(0.2), 3)).as_matrix() @ c[:3, :3]
        posed[n] = m
    posed["f0"][:3, :3] = Rotation.from_euler("x", 40, degrees=True).as_matrix() @ truth[0][:3, :3]
    implied = mount.mount_from_model(logged, names, posed)
    assert mount.angle_deg(implied["a"].T @ y) < 0.2
    reports = {"a": {"decision": "estimated"}}
    frames, warnings = mount.adopt_model_mount(logged, logged, implied, reports)
    assert abs(reports["a"]["model_difference_deg"] - 180.0) < 0.2
    assert "measured by the registered model: differs from the log's by 1" in warnings[0]
    for f, c in zip(frames, truth):  # every frame, registered or not
        assert mount.angle_deg(f.world_from_cam_prior[:3, :3].T @ c[:3, :3]) < 0.2
    kept, _ = mount.adopt_model_mount(logged, logged, implied, {"a": {"decision": "logged"}})
    assert all(np.array_equal(a.world_from_cam_prior, b.world_from_cam_prior) for a, b in zip(kept, logged))
