"""Frame conventions: quaternion order, transform algebra, camera mounting, look_at."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from aerial_common.frames import (
    RigidTransform,
    Rotation,
    body_from_cam,
    look_at,
    rotation_from_rpy,
    rpy_from_rotation,
    wxyz_to_xyzw,
    xyzw_to_wxyz,
    yaw_of,
)


def test_quaternion_order_round_trip():
    q_xyzw = Rotation.from_euler("xyz", [0.1, -0.4, 1.2]).as_quat()
    q_wxyz = xyzw_to_wxyz(q_xyzw)
    assert q_wxyz[0] == q_xyzw[3]
    np.testing.assert_allclose(wxyz_to_xyzw(q_wxyz), q_xyzw)


def test_transform_compose_inverse_apply():
    rng = np.random.default_rng(0)
    a_from_b = RigidTransform(Rotation.random(random_state=1), rng.normal(size=3))
    b_from_c = RigidTransform(Rotation.random(random_state=2), rng.normal(size=3))
    p_c = rng.normal(size=(5, 3))
    np.testing.assert_allclose((a_from_b @ b_from_c).apply(p_c), a_from_b.apply(b_from_c.apply(p_c)))
    np.testing.assert_allclose((a_from_b.inverse() @ a_from_b).matrix(), np.eye(4), atol=1e-12)
    np.testing.assert_allclose(RigidTransform.from_matrix(a_from_b.matrix()).apply(p_c), a_from_b.apply(p_c))


def test_rpy_zyx_and_yaw():
    r = rotation_from_rpy(0.1, -0.2, 2.5)
    np.testing.assert_allclose(rpy_from_rotation(r), [0.1, -0.2, 2.5], atol=1e-12)
    assert abs(yaw_of(r) - 2.5) < 1e-12
    # positive pitch in FLU tips the nose down: body x gains a negative z component
    assert rotation_from_rpy(0.0, 0.3, 0.0)[:, 0][2] < 0


def test_camera_mount_and_look_at():
    fwd = body_from_cam(0.0)
    np.testing.assert_allclose(fwd.rotation.apply([0, 0, 1]), [1, 0, 0], atol=1e-12)  # optical axis = body x
    np.testing.assert_allclose(
        fwd.rotation.apply([1, 0, 0]), [0, -1, 0], atol=1e-12
    )  # image right = body right
    tilted = body_from_cam(np.deg2rad(45)).rotation.apply([0, 0, 1])
    np.testing.assert_allclose(tilted, [np.sqrt(0.5), 0, -np.sqrt(0.5)], atol=1e-12)  # looks down
    cam = look_at([0, 0, 5], [10, 0, 5])
    np.testing.assert_allclose(cam.rotation.apply([0, 0, 1]), [1, 0, 0], atol=1e-12)
    np.testing.assert_allclose(
        cam.rotation.apply([0, 1, 0]), [0, 0, -1], atol=1e-12
    )  # image down = world down


def test_atomic_writes_get_the_permissions_of_a_plain_open(tmp_path: Path) -> None:
    from aerial_common.run.atomic import UMASK, atomic_write_text

    atomic_write_text(tmp_path / "a.json", "{}")
    (tmp_path / "b.json").write_text("{}")
    mode = (tmp_path / "a.json").stat().st_mode & 0o777
    assert mode == (tmp_path / "b.json").stat().st_mode & 0o777 == 0o666 & ~UMASK
