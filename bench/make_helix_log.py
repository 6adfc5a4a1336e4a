"""A flight log made without flightsim's planner (bench tool): the synthetic scene of tests/synthetic_scene.py
(a textured cylinder tower, a box and a backdrop), a hand-written two-turn helix around it, rendered by
its ray caster and written as a ROS 2-only log by tests/ros2_fixture.py.

    python bench/make_helix_log.py OUT_DIR [--frames 60] [--size 480x360] [--seed 11]

Writes, for the same flight and images:
- `helix-body.mcap`: nav_msgs/Odometry of `drone1/base_link` + /tf_static base_link -> camera_link ->
  camera_optical_frame (the camera pitched 15° down), the correctly described log;
- `helix-camera.mcap`: PoseWithCovarianceStamped of the camera's optical frame, no /tf_static (the
  convention recon must measure from the images);
- `helix-truth.json`: the true `world_from_cam` per frame id (`drone1/000000`, … in image order).
Priors are the truth plus noise (5 cm per axis, 1° rotation); images every 0.5 s.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from aerial_common.frames import RigidTransform, body_from_cam
from tests.fixtures.ros2_log import write_ros2_log
from tests.fixtures.synthetic_scene import helix_poses, make_scene, perturb_pose, pinhole_K

T0_NS = 1_780_308_000_000_000_000


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("out", type=Path)
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--size", default="480x360")
    ap.add_argument("--seed", type=int, default=11)
    args = ap.parse_args()
    width, height = (int(v) for v in args.size.split("x"))
    rng = np.random.default_rng(args.seed)
    scene = make_scene(rng)
    K = pinhole_K(width, height)
    cams = helix_poses(args.frames, radius_m=5.5, z0_m=1.2, z1_m=5.5, turns=2.0, look_down_m=1.5)
    mount = body_from_cam(np.radians(15.0), (0.12, 0.0, -0.05))  # body_from_cam of the helix drone
    images, body_poses, cam_poses, truth = [], [], [], {}
    sigma = 0.05
    cov = np.diag([sigma**2] * 3 + [np.radians(1.0) ** 2] * 3)
    for i, c in enumerate(cams):
        t = T0_NS + i * 500_000_000
        rgb = scene.render(c, K, width, height, supersample=2)
        ok, jpg = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 92])
        assert ok
        images.append((t, jpg.tobytes()))
        noisy = perturb_pose(c, rng, sigma, 1.0)
        truth[f"drone1/{i:06d}"] = c.tolist()
        q_cam = Rotation.from_matrix(noisy[:3, :3]).as_quat()
        cam_poses.append((t, noisy[:3, 3], q_cam, cov))
        body = RigidTransform.from_matrix(noisy) @ mount.inverse()
        body_poses.append((t, body.translation, body.quat_xyzw, cov))
    args.out.mkdir(parents=True, exist_ok=True)
    common = dict(images=images, K=K, D=np.zeros(5), width=width, height=height, namespace="drone1")
    write_ros2_log(
        args.out / "helix-body.mcap", poses=body_poses, body_from_cam=mount, pose_kind="odometry", **common
    )
    write_ros2_log(
        args.out / "helix-camera.mcap", poses=cam_poses, body_from_cam=mount, with_tf_static=False, **common
    )
    (args.out / "helix-truth.json").write_text(json.dumps({"world_from_cam": truth}))
    print(f"wrote {args.out}/helix-body.mcap, helix-camera.mcap, helix-truth.json ({len(cams)} frames)")


if __name__ == "__main__":
    main()
