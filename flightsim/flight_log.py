"""Fly a mission (or a revisit of review's waypoints) and write its MCAP flight log: the simulation loop
with the camera and the log writer plugged in. What a real aircraft would record (images, calibration,
estimator pose with covariance, IMU, UWB ranges, extrinsic, planned path, site) goes on the contract's
topics; ground truth (true poses, defects) on /truth/... topics, so recon can score itself and a real log
simply lacks them."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from aerial_common.frames import RigidTransform, Rotation
from aerial_common.logcontract import Georeference, SiteInfo, StructureTruth
from flightsim.interfaces import BodyState, NavEstimate
from flightsim.log.writer import McapLogWriter
from flightsim.mission import MissionConfig
from flightsim.mission_coverage import defect_views, mission_coverage
from flightsim.planning.planner import MissionPlan, plan_mission
from flightsim.planning.revisit import RevisitPlan, load_revisit, plan_revisit
from flightsim.sensors.camera import Camera
from flightsim.simulate import AgentRun, FrameGate, SimulationResult, simulate
from flightsim.world.appearance import texture_bands
from flightsim.world.defects import Defect, inject_defects
from flightsim.world.scene import Scene, build_scene
from flightsim.world.structure import PART_NAMES, Structure, build_turbine

SIMULATOR = "flightsim 0.1"


@dataclass
class FlightLog:
    result: SimulationResult
    paths: list[Path]
    defects: list[Defect]
    frames_logged: dict[str, int]
    coverage: dict
    defect_views: dict[str, int]


@dataclass
class RevisitFlight:
    result: SimulationResult
    paths: list[Path]
    defects: list[Defect]
    frames_logged: dict[str, int]
    defect_views: dict[str, int]
    revisit: RevisitPlan
    waypoints: list[dict]  # per waypoint: errors during its hold, frames that see its look-at point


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


def build_world(
    cfg: MissionConfig, structure: Structure | None = None
) -> tuple[Structure, list[Defect], Scene]:
    """The turbine, its injected defects and the rendered scene, each from its own seeded stream."""
    structure = structure or build_turbine(cfg.structure)
    defect_rng, scene_rng = np.random.default_rng([cfg.seed, 101]).spawn(2)
    defects = inject_defects(structure, cfg.defects, defect_rng)
    scene = build_scene(structure, cfg.scene, scene_rng, defects)
    return structure, defects, scene


def fly_and_log(
    cfg: MissionConfig, log_path: Path, *, progress: Callable[[float, float], None] | None = None
) -> FlightLog:
    """Plan the C-CPP mission, fly it and log it; score planned vs flown coverage."""
    structure, defects, scene = build_world(cfg)
    plan = plan_mission(structure, cfg.planner)
    result, writer, frames, shots = _fly_logged(cfg, structure, defects, scene, plan, log_path, progress)
    camera, poses, views = _shot_views(cfg, structure, defects, shots)
    coverage = mission_coverage(
        structure, plan, camera, poses, cfg.log.camera_rate_hz, cfg.coverage, cfg.seed
    )
    return FlightLog(
        result=result,
        paths=list(writer.paths),
        defects=defects,
        frames_logged=frames,
        coverage=coverage,
        defect_views=views,
    )


def _shot_views(
    cfg: MissionConfig,
    structure: Structure,
    defects: list[Defect],
    shots: list[tuple[str, float, np.ndarray]],
) -> tuple[Camera, np.ndarray, dict[str, int]]:
    """(camera, world_from_cam of every logged frame (N, 4, 4), how many frames see each defect)."""
    camera = Camera(cfg.camera)
    poses = np.array([m for _, _, m in shots]).reshape(-1, 4, 4)
    return camera, poses, defect_views(structure, camera, poses, defects, cfg.coverage)


def fly_revisit_and_log(
    cfg: MissionConfig,
    waypoints_path: Path,
    log_path: Path,
    *,
    progress: Callable[[float, float], None] | None = None,
) -> RevisitFlight:
    """Fly the revisit waypoints in `waypoints_path` (review's export) with one agent and log it; frames
    during the holds (or all flight: `revisit.frames`). Raises RevisitError before flying when the file or
    a waypoint is unusable."""
    waypoints = load_revisit(waypoints_path, cfg.revisit)
    structure = build_turbine(cfg.structure)
    revisit = plan_revisit(cfg, structure, waypoints, waypoints_path)  # checks before the slow scene
    structure, defects, scene = build_world(cfg, structure)
    gate = None if cfg.revisit.frames == "all" else (lambda _agent, t_ref: revisit.in_hold(t_ref))
    result, writer, frames, shots = _fly_logged(
        cfg, structure, defects, scene, revisit.plan, log_path, progress, frame_gate=gate
    )
    camera, _, views = _shot_views(cfg, structure, defects, shots)
    report = revisit_report(revisit, result.agents[0], camera, structure, shots)
    return RevisitFlight(
        result=result,
        paths=list(writer.paths),
        defects=defects,
        frames_logged=frames,
        defect_views=views,
        revisit=revisit,
        waypoints=report,
    )


def revisit_report(
    revisit: RevisitPlan,
    agent: AgentRun,
    camera: Camera,
    structure: Structure,
    shots: list[tuple[str, float, np.ndarray]],
) -> list[dict]:
    """Per waypoint, from ground truth: how far the vehicle was from it and from its yaw during the hold,
    and how many frames of the hold see the look-at point (in the image, in range, not occluded)."""
    tr = agent.track.arrays()
    t0 = agent.t_start if agent.t_start is not None else float("nan")
    out = []
    for h in revisit.holds:
        w = h.waypoint
        sel = (tr["t"] - t0 >= h.t_start_s) & (tr["t"] - t0 <= h.t_end_s)
        err = np.linalg.norm(tr["truth"][sel] - np.asarray(w.position_m), axis=1)
        yaw_err = np.abs(np.angle(np.exp(1j * (tr["yaw_truth"][sel] - w.yaw_rad))))
        in_hold = [m for _, t, m in shots if h.t_start_s <= t - t0 <= h.t_end_s]
        seeing = sum(_sees(camera, structure, RigidTransform.from_matrix(m), w.look_at_m) for m in in_hold)
        out.append(
            {
                "waypoint": w.index,
                "defect_id": w.defect_id,
                "hold_s": w.hold_s,
                "reached": bool(sel.any()),
                "position_error_max_m": float(err.max()) if err.size else None,
                "position_error_rms_m": float(np.sqrt(np.mean(err**2))) if err.size else None,
                "yaw_error_max_deg": float(np.degrees(yaw_err.max())) if yaw_err.size else None,
                "frames": len(in_hold),
                "frames_seeing_look_at": int(seeing),
            }
        )
    return out


def _sees(camera: Camera, structure: Structure, world_from_cam: RigidTransform, point_m: tuple) -> bool:
    import open3d as o3d

    p = np.asarray(point_m, dtype=float)
    _, _, valid = camera.project(p[None], world_from_cam)
    if not valid[0]:
        return False
    origin = world_from_cam.translation
    d = p - origin
    dist = float(np.linalg.norm(d))
    ray = np.concatenate([origin, d / dist]).astype(np.float32)[None]
    t_hit = float(structure.raycasting_scene.cast_rays(o3d.core.Tensor(ray))["t_hit"].numpy()[0])
    return t_hit >= dist - 0.05  # the look-at point lies on the surface: the first hit is the point itself


def _fly_logged(
    cfg: MissionConfig,
    structure: Structure,
    defects: list[Defect],
    scene: Scene,
    plan: MissionPlan,
    log_path: Path,
    progress: Callable[[float, float], None] | None,
    frame_gate: FrameGate | None = None,
) -> tuple[SimulationResult, McapLogWriter, dict[str, int], list[tuple[str, float, np.ndarray]]]:
    """Fly `plan` with the camera and the log writer plugged in. Returns the result, the (closed) writer,
    the frame count per agent and (agent, t, true world_from_cam 4x4) of every frame."""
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
    shots: list[tuple[str, float, np.ndarray]] = []
    noise_rng = np.random.default_rng([cfg.seed, 202])

    def on_frame(agent: str, t: float, state: BodyState, est: NavEstimate) -> None:
        world_from_body = RigidTransform(Rotation.from_matrix(state.world_from_body), state.position_m.copy())
        world_from_cam = camera.world_from_cam(world_from_body)
        shots.append((agent, t, world_from_cam.matrix()))
        render = camera.render(scene, world_from_cam, state.omega_body_radps, noise_rng)
        writer.image(agent, t, camera.encode_jpeg(render.image_rgb))
        frames[agent] += 1

    with writer:
        for a in plan.agents:
            writer.camera_calibration(a.name, 0.0, camera.K, camera.dist, camera.width, camera.height)
            writer.camera_extrinsic(a.name, camera.body_from_cam)
            writer.planned_path(a.name, 0.0, a.waypoints_m, a.yaw_rad)
        writer.structure_model(structure.mesh)
        writer.structure_truth(structure_truth(structure, cfg.scene.preset))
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
            frame_gate=frame_gate,
        )
    return result, writer, frames, shots


def structure_truth(structure: Structure, scene_preset: str) -> StructureTruth:
    """The log's truth about the structure: the part of each face (in the order of the logged mesh), the
    part names, and the texture classes the scene's look paints by height."""
    return StructureTruth(
        face_part=tuple(int(p) for p in structure.face_part),
        part_names=dict(PART_NAMES),
        texture_bands=texture_bands(scene_preset, structure.config.foundation_height_m),
    )
