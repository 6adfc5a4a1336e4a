"""Coverage of a flown mission: the inspected surface seen by ≥ 1 and ≥ 2 logged frames (true poses) vs the
planned poses at the same camera rate, and how many frames see each injected defect."""

from __future__ import annotations

from typing import Any

import numpy as np

from flightsim.planning.coverage import (
    CoverageConfig,
    PinholeIntrinsics,
    SurfaceSamples,
    compute_coverage,
    planned_camera_poses,
    sample_inspected_surface,
)
from flightsim.planning.planner import MissionPlan
from flightsim.sensors.camera import Camera
from flightsim.world.defects import Defect
from flightsim.world.structure import Structure


def intrinsics_of(camera: Camera) -> PinholeIntrinsics:
    k = camera.K
    return PinholeIntrinsics(
        float(k[0, 0]), float(k[1, 1]), float(k[0, 2]), float(k[1, 2]), camera.width, camera.height
    )


def mission_coverage(
    structure: Structure,
    plan: MissionPlan,
    camera: Camera,
    flown_world_from_cam: np.ndarray,
    rate_hz: float,
    cfg: CoverageConfig,
    seed: int,
) -> dict[str, Any]:
    """Planned vs flown coverage of the inspected parts in the plan's height band."""
    intr = intrinsics_of(camera)
    z0, z1 = plan.z_band_m
    if z1 - z0 < 1.0:  # a single slice: score the metre around it
        z0, z1 = z0 - 0.5, z1 + 0.5
    samples = sample_inspected_surface(
        structure,
        cfg.surface_spacing_m,
        np.random.default_rng([seed, 303]),
        parts=plan.inspected_parts,
        z_range_m=(z0, z1),
    )
    planned = planned_camera_poses(plan, camera.body_from_cam, rate_hz, labels=None)
    out = {}
    for name, poses in (("planned", planned), ("flown", flown_world_from_cam)):
        out[name] = compute_coverage(structure, poses, intr, samples, cfg, z_range_m=(z0, z1)).to_dict()
    return out


def defect_views(
    structure: Structure,
    camera: Camera,
    world_from_cam: np.ndarray,
    defects: list[Defect],
    cfg: CoverageConfig,
) -> dict[str, int]:
    """Frames that see each defect centre (in the image, within the distance/incidence/GSD limits, and not
    occluded by the structure)."""
    if not defects:
        return {}
    samples = SurfaceSamples(
        points_m=np.array([d.position_m for d in defects], dtype=float),
        normals=np.array([d.normal for d in defects], dtype=float),
        parts=np.array([getattr(d, "part_id", 0) for d in defects], dtype=np.int64),
        area_m2=np.ones(len(defects)),
    )
    report = compute_coverage(structure, world_from_cam, intrinsics_of(camera), samples, cfg)
    return {d.id: int(v) for d, v in zip(defects, report.views)}
