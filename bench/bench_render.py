"""Frames per second of the camera renderer at 640×480 on one core, against a naive baseline.

Usage: python bench/bench_render.py [--frames N] [--preset white|textured]

The process is pinned to one CPU core (os.sched_setaffinity) with OpenCV, OpenBLAS and OpenMP limited to
one thread, and open3d casts with nthreads=1, so "one core" is literal. Both renderers cast the same rays
with open3d; they differ in what happens after the cast:
- ours (flightsim.sensors.camera): textures baked once per scene, per frame (u, v) from hit points +
  cv2.remap,
  Lambert shading with sun shadows, sensor model, JPEG;
- naive baseline (the first prototype's approach): multi-octave 3-D value noise evaluated per pixel per
  frame at the hit points in numpy, flat per-part colours, Lambert shading, the same sensor model and JPEG.
Wall time on a shared machine swings with load; CPU time (process_time) is printed beside it — compare
ratios within one run.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import math  # noqa: E402
import time  # noqa: E402

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from aerial_common.frames import RigidTransform, look_at  # noqa: E402
from flightsim.sensors.camera import Camera, CameraConfig, StageTimer  # noqa: E402
from flightsim.world.defects import DefectConfig, inject_defects  # noqa: E402
from flightsim.world.scene import PART_GROUND, Scene, SceneConfig, build_scene  # noqa: E402
from flightsim.world.structure import StructureConfig, build_turbine  # noqa: E402


def inspection_poses(structure, n: int) -> list[RigidTransform]:
    """Views of the paper's missions: tower orbit at 7 m standoff (8 → 24 m), blade at 9 m (30 → 45 m)."""
    axis = np.array([*structure.axis_xy_m, 0.0])
    poses = []
    for k in range(n):
        f = k / max(n - 1, 1)
        if k % 3 < 2:  # tower orbit
            z = 8.0 + 16.0 * f
            r = float(structure.tower_radius_at(z)) + 7.0
            a = 2 * math.pi * f * 1.5
            eye = axis + np.array([r * math.cos(a), r * math.sin(a), z])
            poses.append(look_at(eye, axis + np.array([0.0, 0.0, z])))
        else:  # blade (pointing down, in front of the tower), trailing edge towards the tower
            z = 30.0 + 15.0 * f
            target = structure.hub_centre_m.copy()
            target[2] = max(z, target[2] - 20.0)
            a = math.pi * (0.25 + 0.5 * f)
            eye = target + np.array([9.0 * math.cos(a) + 2.0, 9.0 * math.sin(a) - 4.5, 0.0])
            poses.append(look_at(eye, target))
    return poses


# --------------------------------------------------------------------------------------------- baseline
_PART_RGB = {0: (0.6, 0.6, 0.57), 1: (0.91, 0.91, 0.9), 2: (0.92, 0.92, 0.92), 3: (0.92, 0.92, 0.92)}


def _hash01(ix: np.ndarray, iy: np.ndarray, iz: np.ndarray) -> np.ndarray:
    h = (ix * 73856093) ^ (iy * 19349663) ^ (iz * 83492791)
    h = (h ^ (h >> 13)) * 1274126177
    return (h & 0xFFFF).astype(np.float64) / 65535.0


def value_noise_3d(p: np.ndarray, cell_m: float, octaves: int) -> np.ndarray:
    """Per-point 3-D value noise (trilinear lattice, smoothstep), summed over octaves: the per-pixel
    procedural texturing the first prototype did every frame."""
    total = np.zeros(len(p))
    amp, norm = 1.0, 0.0
    for o in range(octaves):
        q = p / (cell_m * 0.5**o)
        i = np.floor(q).astype(np.int64)
        f = q - i
        f = f * f * (3.0 - 2.0 * f)
        acc = np.zeros(len(p))
        for dx in (0, 1):
            wx = f[:, 0] if dx else 1.0 - f[:, 0]
            for dy in (0, 1):
                wy = f[:, 1] if dy else 1.0 - f[:, 1]
                for dz in (0, 1):
                    wz = f[:, 2] if dz else 1.0 - f[:, 2]
                    acc += wx * wy * wz * _hash01(i[:, 0] + dx, i[:, 1] + dy, i[:, 2] + dz)
        total += amp * (acc - 0.5)
        norm += amp
        amp *= 0.55
    return total / norm


def render_naive(scene: Scene, cam: Camera, pose: RigidTransform, rng: np.random.Generator, tm: StageTimer):
    import open3d as o3d

    with tm("raycast"):
        dirs = cam.ray_directions_cam().reshape(-1, 3) @ pose.rotation.as_matrix().T.astype(np.float32)
        rays = np.concatenate([np.broadcast_to(pose.translation.astype(np.float32), dirs.shape), dirs], 1)
        res = scene.raycaster.cast_rays(o3d.core.Tensor(np.ascontiguousarray(rays, np.float32)), nthreads=1)
        t = res["t_hit"].numpy()
        hit = np.isfinite(t)
        prim = res["primitive_ids"].numpy()[hit].astype(np.int64)
        nrm = res["primitive_normals"].numpy()[hit].astype(np.float64)
        p = pose.translation + dirs[hit].astype(np.float64) * t[hit, None]
    with tm("texture"):
        part = scene.face_part[prim]
        base = np.array([_PART_RGB.get(int(k), (0.9, 0.9, 0.9)) for k in range(16)])[np.clip(part, 0, 15)]
        ground = part == PART_GROUND
        base[ground] = (0.3, 0.42, 0.17)
        n = value_noise_3d(p, 0.5, 4)
        fine = value_noise_3d(p, 0.02, 2)
        albedo = base * (1.0 + 0.3 * n + 0.1 * fine)[:, None]
    with tm("shading"):
        s = scene.sun_direction
        ndl = np.clip(nrm @ s, 0.0, None)
        img = np.empty((len(t), 3))
        img[hit] = albedo**2 * (ndl + 0.3)[:, None]
        d = dirs[~hit].astype(np.float64)
        el = np.clip(d[:, 2], 0.0, 1.0)[:, None]
        img[~hit] = (np.array([0.74, 0.82, 0.92]) * (1 - el) + np.array([0.32, 0.52, 0.85]) * el) ** 2
    with tm("sensor"):
        img = img.reshape(cam.height, cam.width, 3) * 0.8
        img += rng.normal(0.0, 0.01, img.shape) * np.sqrt(np.clip(img, 0, 1))
        out = (np.sqrt(np.clip(img, 0.0, 1.0)) * 255 + 0.5).astype(np.uint8)
    with tm("jpeg"):
        cam.encode_jpeg(out)
    return out


def render_ours(scene: Scene, cam: Camera, pose: RigidTransform, omega, rng, tm: StageTimer):
    r = cam.render(scene, pose, omega, rng, timer=tm)
    with tm("jpeg"):
        cam.encode_jpeg(r.image_rgb)
    return r.image_rgb


def run_interleaved(renderers: dict, poses: list, frames: int, baseline_every: int = 3) -> list[dict]:
    """Time every renderer frame by frame, round-robin, so load swings hit all of them alike. The
    baseline (last entry) renders every `baseline_every`-th frame only (it is slow)."""
    names = list(renderers)
    timers = {n: StageTimer() for n in names}
    wall: dict[str, list[float]] = {n: [] for n in names}
    cpu: dict[str, list[float]] = {n: [] for n in names}
    for n in names:
        renderers[n](poses[0], StageTimer())  # warm-up
    for k in range(frames):
        for n in names:
            if n == names[-1] and k % baseline_every:
                continue
            t0, c0 = time.perf_counter(), time.process_time()
            renderers[n](poses[k % len(poses)], timers[n])
            wall[n].append(time.perf_counter() - t0)
            cpu[n].append(time.process_time() - c0)
    rows = []
    for n in names:
        count = len(wall[n])
        rows.append(
            {
                "label": n,
                "wall": float(np.median(wall[n])),
                "cpu": float(np.mean(cpu[n])),
                **{k: v / count for k, v in timers[n].seconds.items()},
            }
        )
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=24)
    ap.add_argument("--preset", default="white", choices=("white", "textured"))
    args = ap.parse_args()
    core = min(os.sched_getaffinity(0))
    os.sched_setaffinity(0, {core})
    cv2.setNumThreads(1)

    structure = build_turbine(StructureConfig())
    rng = np.random.default_rng(0)
    defects = inject_defects(structure, DefectConfig(total_count=20), rng)
    t0 = time.perf_counter()
    scene = build_scene(structure, SceneConfig(preset=args.preset), rng, defects)
    build_s = time.perf_counter() - t0
    tex_mb = (
        sum(
            t.nbytes
            for t in (
                scene.tower_tex,
                *scene.blade_tex,
                scene.foundation_tex,
                scene.panel_tex,
                scene.grass_tex,
                scene.gravel_tex,
                scene.ground_near_tex,
                scene.ground_far_tex,
                scene.sky,
            )
        )
        / 2**20
    )
    no_shadow = build_scene(
        structure, SceneConfig(preset=args.preset, cast_shadows=False), np.random.default_rng(0)
    )
    cam = Camera(CameraConfig())
    poses = inspection_poses(structure, 12)
    hover = np.array([0.03, -0.05, 0.02])  # rad/s: below half a pixel of blur
    gusty = np.array([0.6, 0.4, 0.1])  # rad/s: the blade flight's rolling and pitching
    frng = np.random.default_rng(1)
    renderers = {
        "ours (shadows, hover rates)": lambda p, tm: render_ours(scene, cam, p, hover, frng, tm),
        "ours, no shadows": lambda p, tm: render_ours(no_shadow, cam, p, hover, frng, tm),
        f"ours, motion blur ({cam.blur_length_px(gusty):.1f} px)": lambda p, tm: render_ours(
            scene, cam, p, gusty, frng, tm
        ),
        "naive per-pixel noise baseline": lambda p, tm: render_naive(scene, cam, p, frng, tm),
    }
    rows = run_interleaved(renderers, poses, args.frames)
    print(f"640x480, one core (cpu {core}), preset '{args.preset}', {len(poses)} inspection poses")
    print(
        f"scene build (textures baked, 20 defects painted): {build_s:.2f} s, texture memory {tex_mb:.0f} MiB"
    )
    cols = ("raycast", "texture", "shading", "sensor", "jpeg")
    head = f"{'renderer':<34} {'fps wall':>8} {'fps cpu':>8} {'ms wall':>8} " + " ".join(
        f"{c:>8}" for c in cols
    )
    print(head)
    print("-" * len(head))
    for r in rows:
        split = " ".join(f"{1000 * r.get(c, 0.0):8.1f}" for c in cols)
        print(f"{r['label']:<34} {1 / r['wall']:8.2f} {1 / r['cpu']:8.2f} {1000 * r['wall']:8.1f} {split}")
    print("fps wall: from the median frame time; fps cpu: from the mean process CPU time per frame.")
    print("Stage columns: mean wall ms per frame; 'raycast' includes building the ray buffer, the sun-shadow")
    print("rays are part of 'shading'. Target: >= 8 fps.")
    base, ours = rows[-1], rows[0]
    speed_wall, speed_cpu = base["wall"] / ours["wall"], base["cpu"] / ours["cpu"]
    print(f"speed-up over the naive baseline: {speed_wall:.1f}x wall, {speed_cpu:.1f}x cpu")


if __name__ == "__main__":
    main()
