"""Fly a mission and write its MCAP flight log: the simulation loop with the camera and the log writer
plugged in. What a real aircraft would record (images, calibration, estimator pose with covariance, IMU,
UWB ranges, extrinsic, planned path, site) goes on the contract's topics; ground truth (true poses, defects)
on /truth/... topics, so recon can score itself and a real log simply lacks them."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from aerial_common.frames import RigidTransform, Rotation
from aerial_common.logcontract import Georeference, SiteInfo
from flightsim.camera import Camera
from flightsim.defects import Defect, inject_defects
from flightsim.interfaces import BodyState, NavEstimate
from flightsim.logwriter import McapLogWriter
from flightsim.mission import MissionConfig
from flightsim.mission_coverage import defect_views, mission_coverage
from flightsim.planner import plan_mission
from flightsim.scene import Scene, build_scene
from flightsim.simulate import SimulationResult, simulate
from flightsim.structure import Structure, build_turbine

SIMULATOR = "flightsim 0.1"


@dataclass
class FlightLog:
    result: SimulationResult
    paths: list[Path]
    defects: list[Defect]
    frames_logged: dict[str, int]
    coverage: dict
    defect_views: dict[str, int]


def site_info(cfg: MissionConfig) -> SiteInfo:
    geo = cfg.georeference
    return SiteInfo(
        anchors_m={i: tuple(a) for i, a in enumerate(cfg.uwb.anchors_m)},
        anchor_names={i: f"A{i + 1}" for i in range(len(cfg.uwb.anchors_m))},
        mission=cfg.name,
        seed=cfg.seed,
        georeference=None
        if geo is None
        else Georeference(geo.latitude_deg, geo.longitude_deg, geo.height_m, geo.heading_deg),
        start_time_utc=cfg.log.start_time_utc,
        simulator=SIMULATOR,
    )


def build_world(cfg: MissionConfig) -> tuple[Structure, list[Defect], Scene]:
    """The turbine, its injected defects and the rendered scene, each from its own seeded stream."""
    structure = build_turbine(cfg.structure)
    defect_rng, scene_rng = np.random.default_rng([cfg.seed, 101]).spawn(2)
    defects = inject_defects(structure, cfg.defects, defect_rng)
    scene = build_scene(structure, cfg.scene, scene_rng, defects)
    return structure, defects, scene


def fly_and_log(
    cfg: MissionConfig, log_path: Path, *, progress: Callable[[float, float], None] | None = None
) -> FlightLog:
    structure, defects, scene = build_world(cfg)
    plan = plan_mission(structure, cfg.planner)
    camera = Camera(cfg.camera)
    agents = [a.name for a in plan.agents]
    writer = McapLogWriter(
        log_path,
        site=site_info(cfg),
        agents=agents,
        ground_truth=cfg.log.ground_truth,
        compression=None if cfg.log.compression == "none" else cfg.log.compression,
        split_per_agent=cfg.log.split_per_agent,
        rates=cfg.log.rates,
    )
    frames = dict.fromkeys(agents, 0)
    flown_poses: list[np.ndarray] = []
    noise_rng = np.random.default_rng([cfg.seed, 202])

    def on_frame(agent: str, t: float, state: BodyState, est: NavEstimate) -> None:
        world_from_body = RigidTransform(Rotation.from_matrix(state.world_from_body), state.position_m.copy())
        world_from_cam = camera.world_from_cam(world_from_body)
        flown_poses.append(world_from_cam.matrix())
        render = camera.render(scene, world_from_cam, state.omega_body_radps, noise_rng)
        writer.image(agent, t, camera.encode_jpeg(render.image_rgb))
        frames[agent] += 1

    with writer:
        for a in plan.agents:
            writer.camera_calibration(a.name, 0.0, camera.K, camera.dist, camera.width, camera.height)
            writer.camera_extrinsic(a.name, camera.body_from_cam)
            writer.planned_path(a.name, 0.0, a.waypoints_m, a.yaw_rad)
        writer.structure_model(structure.mesh)
        if cfg.log.ground_truth:
            writer.defects_truth([d.to_dict() for d in defects])
        result = simulate(
            cfg,
            sink=writer,
            frame_hook=on_frame,
            frame_rate_hz=cfg.log.camera_rate_hz,
            progress=progress,
            structure=structure,
            plan=plan,
        )
    poses = np.array(flown_poses).reshape(-1, 4, 4)
    coverage = mission_coverage(
        structure, plan, camera, poses, cfg.log.camera_rate_hz, cfg.coverage, cfg.seed
    )
    views = defect_views(structure, camera, poses, defects, cfg.coverage)
    return FlightLog(
        result=result,
        paths=list(writer.paths),
        defects=defects,
        frames_logged=frames,
        coverage=coverage,
        defect_views=views,
    )
