"""Ingest stage: flight logs -> frames with UWB pose priors, images on disk, site data (truth kept apart).

For each log, from its index alone (`plan_sources`): the image topics (Foxglove CompressedImage / RawImage,
ROS 2 sensor_msgs CompressedImage / Image), and for each the calibration topic (CameraCalibration /
CameraInfo) and the pose topic (PoseWithCovarianceStamped > Odometry > PoseStamped > PoseInFrame > the
agent's FrameTransform), paired by shared topic namespace ("/agent1/..."), or all together when the log
holds one camera. Topics can be named instead (`IngestConfig.image_topics` / `pose_topics` /
`calibration_topics`). The agent is the namespace, else the log's `recording.agents` entry, else the file
name; several logs (one per agent, or one per flight) merge into one set of frames.

Then one pass over the wanted topics (`recon.mcap_reader`): each image's bytes are checked (decoded at 1/8
scale) and written unchanged to `images/<agent>/<n>.jpg` (PNG for raw images); each frame is tagged with
  world_from_cam = site_from_body(t + time_offset_s) · body_from_cam,
the body pose interpolated at the image stamp (position linearly, rotation by scipy Slerp, the 6x6 pose
covariance as a convex combination of its neighbours) and the body->camera extrinsic composed along
/tf_static (else the configured default), and with the camera-centre covariance
  Σ_c = A Σ6 Aᵀ,  A = [I | −[R t_bc]×]  (rotation errors about the site axes, per the log contract).
Ground truth (simulated logs) is read only into `ingest/truth.json`, for the report's scoring: it never
reaches SfM.

Frames: site frame (z up, m); camera OpenCV; K in the OpenCV pixel-centre convention as logged; time
`t_s` in seconds since the mission start (site.start_time_utc), else since the earliest message.
"""

from __future__ import annotations

import math
import os
import shutil
from collections import defaultdict
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from aerial_common import logcontract as lc
from aerial_common.config import spec
from aerial_common.errors import InputFileError
from aerial_common.frames import body_from_cam
from aerial_common.run import frame_geo
from aerial_common.run.atomic import atomic_write_bytes, replace_dir
from aerial_common.run.frames import FrameRecord, write_frames_json
from aerial_common.run.layout import InputLog, RunLayout
from recon import frame_tree, gnss_priors, logs, photos
from recon import mcap_reader as mr
from recon.frame_tree import PoseSemantics, TransformTree
from recon.poses import PoseTrack, camera_centre_covariance
from recon.smoother import (
    Blocker,
    GnssSeries,
    ImuSeries,
    RangeSeries,
    SmoothedPoses,
    SmootherConfig,
    smooth_trajectory,
    structure_blocker_from_ply,
)
from recon.sources import AgentSource, dynamic_tf_topics, plan_sources, static_topics, topic_list
from recon.stored_images import StoredImage, store_image
from recon.trajectories import AgentTrajectory, trajectories_doc

F64 = NDArray[np.float64]
Advance = Callable[[int], None]


@dataclass(frozen=True)
class IngestConfig:
    image_topics: tuple[str, ...] = spec((), doc="image topics to use; empty: every image topic found")
    pose_topics: tuple[str, ...] = spec((), doc="pose topics to use; empty: found by schema and namespace")
    calibration_topics: tuple[str, ...] = spec((), doc="calibration topics; empty: found like poses")
    time_offset_s: float = spec(
        0.0, lo=-60.0, hi=60.0, doc="added to each image stamp before its pose is looked up (camera lag)"
    )
    max_pose_gap_s: float = spec(
        0.5, lo=0.001, hi=60.0, doc="longest pose gap interpolated over; frames in a longer gap are left out"
    )
    max_pose_hold_s: float = spec(
        0.05, lo=0.0, hi=10.0, doc="a frame this close before the first / after the last pose takes that pose"
    )
    default_camera_tilt_down_deg: float = spec(
        0.0, lo=-90.0, hi=90.0, doc="body->camera extrinsic when /tf_static has none: forward camera tilt"
    )
    default_camera_translation_m: tuple[float, ...] = spec(
        (0.0, 0.0, 0.0), lo=-10.0, hi=10.0, doc="... and its mounting offset in the body frame"
    )
    verify_images: bool = spec(True, doc="decode each image (at 1/8 scale) to skip undecodable ones")
    read_ground_truth: bool = spec(True, doc="read /truth/* of simulated logs into ingest/truth.json")
    smoother: SmootherConfig = spec(
        default_factory=SmootherConfig, doc="recon.smoother: the pose priors re-estimated from IMU + UWB"
    )
    photos: photos.PhotoConfig = spec(
        default_factory=photos.PhotoConfig, doc="recon.photos: photo folders (EXIF / XMP GPS priors)"
    )

    def validate(self) -> None:
        if len(self.default_camera_translation_m) != 3:
            raise ValueError("default_camera_translation_m needs 3 values (x, y, z in the body frame, m)")


# --------------------------------------------------------------------------- calibration


def _calibration(msg: mr.CalibrationMsg, warn: Callable[[str], None], where: str) -> tuple[F64 | None, F64]:
    """(K, dist) for FrameRecord: OpenCV (k1, k2, p1, p2[, k3]); K None where recon cannot model the lens."""
    model = msg.distortion_model.lower()
    K = np.asarray(msg.K, dtype=float)
    if not (np.all(np.isfinite(K)) and K[0, 0] > 0 and K[1, 1] > 0 and K[2, 2] == 1.0):
        warn(f"{where}: calibration K is malformed; SfM self-calibrates")
        return None, np.zeros(4)
    d = np.asarray(msg.D, dtype=float).ravel()
    if model in ("equidistant", "fisheye", "kannala_brandt"):
        warn(f"{where}: distortion model {msg.distortion_model!r} is not supported; SfM self-calibrates")
        return None, np.zeros(4)
    if d.size in (4, 5):
        return K, d
    if d.size == 0:
        return K, np.zeros(4)
    if d.size >= 8 and np.any(np.abs(d[5:8]) > 1e-9):
        warn(f"{where}: rational_polynomial k4..k6 dropped (recon models k1, k2, p1, p2, k3)")
    elif d.size not in (8, 12, 14):
        warn(f"{where}: {d.size} distortion coefficients; using the first five")
    out = np.zeros(5)
    out[: min(5, d.size)] = d[:5]
    return K, out


# --------------------------------------------------------------------------- the stage


@dataclass
class IngestOutput:
    """What the ingest stage wrote and found."""

    frames: list[FrameRecord]
    has_priors: bool  # False: no pose topic anywhere, priors are placeholders and the model is not metric
    report: dict[str, Any]
    warnings: list[str] = field(default_factory=list)
    inputs: list[InputLog] = field(default_factory=list)


def describe_inputs(paths: Sequence[Path]) -> list[InputLog]:
    out = []
    for p in paths:
        idx = logs.read_index(p)
        out.append(InputLog(str(Path(p).resolve()), idx.size_bytes, idx.fingerprint))
    dup = {i.fingerprint for i in out if sum(j.fingerprint == i.fingerprint for j in out) > 1}
    if dup:
        names = [i.path for i in out if i.fingerprint in dup]
        raise InputFileError(f"{names[1]}: the same log as {names[0]} (given twice)")
    return out


def check_inputs(paths: Sequence[Path], cfg: IngestConfig) -> list[InputLog]:
    """Everything ingest can tell from the indexes alone, before a run directory is touched: each log
    readable, none given twice, each with an image topic, every named topic in some log."""
    if not paths:
        raise InputFileError("no input logs given")
    if photos.is_photo_input(paths):
        return photos.describe_photos(paths)
    inputs = describe_inputs(paths)
    indexes = [logs.read_index(p) for p in paths]
    for ix in indexes:
        plan_sources(ix, cfg)
    named = set(cfg.image_topics) | set(cfg.pose_topics) | set(cfg.calibration_topics)
    missing = sorted(t for t in named if not any(t in ix.channels for ix in indexes))
    if missing:
        raise InputFileError(
            f"{paths[0]}: topic {missing[0]} is in none of the logs; topics: {topic_list(indexes[0])}"
        )
    return inputs


@dataclass
class _AgentData:
    source: AgentSource
    images: list[StoredImage] = field(default_factory=list)
    undecodable: int = 0
    first_bad: str = ""
    calibrations: list[mr.CalibrationMsg] = field(default_factory=list)
    poses: list[mr.PoseMsg] = field(default_factory=list)
    pose_transforms: dict[str, list[mr.TransformMsg]] = field(default_factory=lambda: defaultdict(list))
    truth: list[mr.PoseMsg] = field(default_factory=list)
    planned: mr.PathMsg | None = None  # the latest plan
    imu: list[mr.ImuMsg] = field(default_factory=list)
    ranges: list[mr.RangeMsg] = field(default_factory=list)
    gnss: list[mr.GnssMsg] = field(default_factory=list)
    smoothed: PoseTrack | None = None  # the smoother's whole flight, when it ran
    px4: bool = False  # the poses were PX4 NED/FRD (converted to ENU/FLU on reading)
    semantics: PoseSemantics | None = None


def _resolve_agent_names(
    plans: list[list[AgentSource]], warn: Callable[[str], None]
) -> list[list[AgentSource]]:
    taken: set[str] = set()
    out = []
    for plan in plans:
        renamed = []
        for s in plan:
            name, k = s.agent, 2
            while name in taken:
                name, k = f"{s.agent}_{k}", k + 1
            if name != s.agent:
                warn(
                    f"{s.log}: agent {s.agent!r} also appears in an earlier log; "
                    f"its frames are named {name!r}"
                )
            taken.add(name)
            renamed.append(s.__class__(**{**s.__dict__, "agent": name}))
        out.append(renamed)
    return out


def ingest(
    log_paths: Sequence[Path],
    layout: RunLayout,
    cfg: IngestConfig,
    advance: Advance | None = None,
) -> IngestOutput:
    """Read the logs into the run: images under layout.images_dir, ingest/frames.json, site.json,
    structure.ply and truth.json (when the logs have them). Returns the frames and the stage report."""
    warnings: list[str] = []
    warn = warnings.append
    advance = advance or (lambda n: None)
    paths = [Path(p) for p in log_paths]
    inputs = check_inputs(paths, cfg)
    if photos.is_photo_input(paths):
        return _ingest_photos(paths, layout, cfg, advance, inputs)
    indexes = [logs.read_index(p) for p in paths]
    plans = _resolve_agent_names([plan_sources(ix, cfg) for ix in indexes], warn)

    site, site_md = _site(indexes, warn)
    t0_ns = site.start_ns if site is not None else min(ix.start_ns for ix in indexes if ix.message_count)

    tmp = layout.images_tmp_dir
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    agents: list[_AgentData] = []
    extrinsics: dict[str, tuple[Extrinsic, str]] = {}
    log_reports = []
    structure: bytes | None = None
    defects: list[dict[str, Any]] = []
    for path, index, plan in zip(paths, indexes, plans):
        data = {s.image_topic: _AgentData(s) for s in plan}
        statics: list[mr.TransformMsg] = []
        dynamics: list[mr.TransformMsg] = []
        rep, ply, dfs = _read_log(path, index, plan, data, (statics, dynamics), tmp, cfg, advance, warn)
        log_reports.append(rep)
        structure = structure or ply
        defects = defects or dfs
        tree = TransformTree(statics, dynamics)
        for ad in data.values():
            if ad.poses and frame_tree.is_px4(ad.poses[0]):
                ad.px4 = True
                ad.poses = frame_tree.to_enu_flu(ad.poses)
            # Without poses the camera mount places nothing: no warning about its default.
            posed = bool(ad.poses or ad.pose_transforms)
            extrinsics[ad.source.agent] = _extrinsic(ad, tree, cfg, warn if posed else lambda _: None)
        agents.extend(data.values())

    site_md = _gnss_poses(agents, site_md, cfg, warn)
    with_pose = [a for a in agents if a.poses or a.pose_transforms]
    has_priors = bool(with_pose)
    if not has_priors:
        warn(
            f"{paths[0]}: no pose topic (PoseWithCovarianceStamped, Odometry, PoseStamped, PoseInFrame, tf); "
            "running SfM without priors: the model is not metric and not in the site frame"
        )
    anchors = {} if site is None else {int(k): np.asarray(v, float) for k, v in site.anchors_m.items()}
    blocker = None
    if cfg.smoother.enabled and cfg.smoother.map_line_of_sight and structure is not None:
        blocker = _structure_blocker(structure, paths[0], warn)
    frames: list[FrameRecord] = []
    truth_poses: dict[str, list[list[float]]] = {}
    agent_reports = []
    for ad in agents:
        s = ad.source
        b_from_c, ext_src = extrinsics[s.agent]
        rep: dict[str, Any] = {**s.to_dict(), "images_read": len(ad.images) + ad.undecodable}
        rep["undecodable"] = ad.undecodable
        rep["extrinsic_source"] = ext_src
        if ad.semantics is not None:
            rep["pose_semantics"] = ad.semantics.describe()
        if ad.undecodable:
            warn(
                f"{s.log}: {s.image_topic}: {ad.undecodable} of {rep['images_read']} images undecodable, "
                f"skipped ({ad.first_bad})"
            )
        if has_priors and not (ad.poses or ad.pose_transforms):
            warn(f"{s.log}: agent {s.agent}: no pose topic; its {len(ad.images)} frames are left out")
            for im in ad.images:
                (tmp / im.rel_path).unlink(missing_ok=True)
            rep["frames"] = 0
            agent_reports.append(rep)
            continue
        gnss = _gnss_series(ad, site, cfg.smoother, warn)
        fr, tr, r = _agent_frames(ad, b_from_c, t0_ns, has_priors, cfg, warn, anchors, blocker, gnss)
        for f in {im.rel_path for im in ad.images} - {f.image_path for f in fr}:
            (tmp / f).unlink(missing_ok=True)
        frames.extend(fr)
        truth_poses.update(tr)
        agent_reports.append({**rep, **r})
    if not frames:
        raise InputFileError(f"{paths[0]}: no usable frames (every image undecodable or without a pose)")

    has_truth = bool(truth_poses)
    tracks = []
    for a in agents:
        if a.source.agent not in {f.agent for f in frames}:
            continue
        track = (a.smoothed or _pose_track(a)) if has_priors else None
        tracks.append(
            AgentTrajectory(
                a.source.agent,
                None if track is None else track.t_ns,
                None if track is None else track.position_m,
                None if track is None else track.rotation.as_quat(),
                None if a.planned is None else a.planned.positions_m,
            )
        )
    _publish(layout, tmp, frames, site_md, structure, truth_poses if has_truth else None, defects)
    _publish_structure_truth(layout, paths, indexes, cfg.read_ground_truth)
    layout.write_json(layout.trajectories_json, trajectories_doc(tracks, t0_ns))
    frame_geo.write_sources(layout, _log_sources(agents, {f.image_path: f.frame_id for f in frames}))
    report = {
        "logs": log_reports,
        "agents": agent_reports,
        "frames": len(frames),
        "has_priors": has_priors,
        "metric": has_priors,
        "ground_truth": has_truth,
        "site": site is not None,
        "structure_model": structure is not None,
        "mission_start_ns": t0_ns,
        # GNSS fixes carry no attitude: SfM registers such cameras from the images (positions-only priors).
        "positions_only": any(a.gnss for a in agents),
        "time_offset_s": cfg.time_offset_s,
    }
    # ROS drivers publish CameraInfo with every image: say each problem once.
    return IngestOutput(frames, has_priors, report, list(dict.fromkeys(warnings)), inputs)


def _gnss_poses(
    agents: Sequence[_AgentData], site_md: dict | None, cfg: IngestConfig, warn: Callable[[str], None]
) -> dict | None:
    """Agents whose pose topic is a NavSatFix: their fixes become site-frame pose records (recon.gnss_priors),
    in the log's georeference, else one at the first fix (then recorded as the run's site record)."""
    with_fixes = [a for a in agents if a.gnss]
    for a in with_fixes:
        n_bad = len(a.gnss) - len(gnss_priors.usable(a.gnss))
        if n_bad:
            warn(f"{a.source.log}: {a.source.pose_topic}: {n_bad} of {len(a.gnss)} fixes NO_FIX, ignored")
    good = [f for a in with_fixes for f in gnss_priors.usable(a.gnss)]
    if not good:
        return site_md
    geo_doc = (site_md or {}).get("georeference")
    if geo_doc:
        geo = lc.Georeference(**geo_doc)
    else:
        geo = gnss_priors.origin(good)
        site_md = {
            **(site_md or {"present": True, "anchors_m": {}, "anchor_names": {}, "frame": lc.SITE_FRAME}),
            "source": str(with_fixes[0].source.log),
            "georeference": geo.__dict__.copy(),
            "georeference_from": "the first GNSS fix; site frame = local ENU there",
        }
    p = cfg.photos
    for a in with_fixes:
        a.poses = gnss_priors.pose_messages(a.gnss, geo, p.gps_sigma_horizontal_m, p.gps_sigma_vertical_m)
    return site_md


def _log_sources(agents: Sequence[_AgentData], frame_of: dict[str, str]) -> dict[str, dict[str, Any]]:
    """frame id -> where its image came from: the log, the topic and the image stamp (ns)."""
    out = {}
    for ad in agents:
        for im in ad.images:
            if im.rel_path in frame_of:
                src = f"{ad.source.log.name}:{ad.source.image_topic}@{im.stamp_ns}"
                out[frame_of[im.rel_path]] = {"source": src, "position_prior": True}
    return out


def _ingest_photos(
    paths: Sequence[Path], layout: RunLayout, cfg: IngestConfig, advance: Advance, inputs: list[InputLog]
) -> IngestOutput:
    """A photo folder (recon.photos): the frames, the georeference as the site record, their sources."""
    out = photos.ingest_photos(paths, layout, cfg.photos, advance)
    _publish(layout, layout.images_tmp_dir, out.frames, out.site, None, None, [])
    tracks = []
    for agent in dict.fromkeys(f.agent for f in out.frames):
        own = [f for f in out.frames if f.agent == agent and out.sources[f.frame_id]["position_prior"]]
        if not own:
            tracks.append(AgentTrajectory(agent, None, None, None, None))
            continue
        t = np.array([round(f.t_s * 1e9) for f in own], dtype=np.int64)
        pos = np.array([f.centre_prior_m for f in own]).reshape(-1, 3)
        quat = Rotation.from_matrix([f.world_from_cam_prior[:3, :3] for f in own]).as_quat().reshape(-1, 4)
        tracks.append(AgentTrajectory(agent, t, pos, quat, None))
    layout.write_json(layout.trajectories_json, trajectories_doc(tracks, 0))
    frame_geo.write_sources(layout, out.sources)
    return IngestOutput(out.frames, out.has_priors, out.report, out.warnings, inputs)


def _publish_structure_truth(
    layout: RunLayout, paths: Sequence[Path], indexes: Sequence[mr.LogIndex], read_truth: bool
) -> None:
    """The simulator's structure truth (part ids per face, texture classes), copied verbatim beside
    structure.ply under its attachment name, for scoring; a log without one (a real log, or one of log
    contract 1) leaves none."""
    target = layout.structure_ply.with_name(lc.ATTACHMENT_STRUCTURE_TRUTH)
    for path, index in zip(paths, indexes):
        if read_truth and any(a.name == lc.ATTACHMENT_STRUCTURE_TRUTH for a in index.attachments):
            with logs.open_log(path) as log:
                data = log.attachment(lc.ATTACHMENT_STRUCTURE_TRUTH)
            if data is not None:
                atomic_write_bytes(target, data)
                return
    target.unlink(missing_ok=True)


def _publish(
    layout: RunLayout,
    images_tmp: Path,
    frames: list[FrameRecord],
    site_md: dict | None,
    structure: bytes | None,
    truth_poses: dict[str, list[list[float]]] | None,
    defects: list[dict[str, Any]],
) -> None:
    """Put the stage's artifacts in place: the images first (one sync makes every file durable before the
    directory is renamed in), then the tables; artifacts a previous run left and this one lacks go."""
    os.sync()
    replace_dir(images_tmp, layout.images_dir)
    write_frames_json(layout.ingest_frames, frames)
    layout.write_json(
        layout.site_json, site_md if site_md is not None else {"anchors_m": {}, "present": False}
    )
    if structure is not None:
        atomic_write_bytes(layout.structure_ply, structure)
    else:
        layout.structure_ply.unlink(missing_ok=True)
    if truth_poses is not None:
        note = "ground truth of a simulated log; used for scoring only"
        layout.write_json(
            layout.truth_json, {"note": note, "world_from_cam": truth_poses, "defects": defects}
        )
    else:
        layout.truth_json.unlink(missing_ok=True)


def _site(
    indexes: Sequence[mr.LogIndex], warn: Callable[[str], None]
) -> tuple[lc.SiteInfo | None, dict | None]:
    site, md_out = None, None
    for ix in indexes:
        md = ix.metadata.get(lc.METADATA_SITE)
        if md is None:
            continue
        try:
            s = lc.SiteInfo.from_metadata(md)
        except ValueError as exc:
            warn(f"{ix.path}: {exc}; site data ignored")
            continue
        if site is None:
            site = s
            geo = s.georeference
            md_out = {
                "present": True,
                "source": str(ix.path),
                "mission": s.mission,
                "start_time_utc": s.start_time_utc,
                "simulator": s.simulator,
                "anchors_m": {str(k): list(v) for k, v in sorted(s.anchors_m.items())},
                "anchor_names": {str(k): v for k, v in sorted(s.anchor_names.items())},
                "georeference": None if geo is None else geo.__dict__.copy(),
                "frame": lc.SITE_FRAME,
            }
        elif dict(s.anchors_m) != dict(site.anchors_m):
            warn(f"{ix.path}: its UWB anchors differ from those of {md_out['source']}; using the first log's")
    return site, md_out


def _read_log(
    path: Path,
    index: mr.LogIndex,
    plan: list[AgentSource],
    data: dict[str, _AgentData],
    transforms: tuple[list[mr.TransformMsg], list[mr.TransformMsg]],
    tmp: Path,
    cfg: IngestConfig,
    advance: Advance,
    warn: Callable[[str], None],
) -> tuple[dict[str, Any], bytes | None, list[dict[str, Any]]]:
    by_calib = defaultdict(list)
    by_pose = defaultdict(list)
    by_truth = defaultdict(list)
    by_path = defaultdict(list)
    by_imu = defaultdict(list)
    by_range = defaultdict(list)
    by_gnss = defaultdict(list)
    for ad in data.values():
        s = ad.source
        if s.calibration_topic:
            by_calib[s.calibration_topic].append(ad)
        if s.pose_topic:
            by_pose[s.pose_topic].append(ad)
        if s.truth_topic and cfg.read_ground_truth:
            by_truth[s.truth_topic].append(ad)
        if s.path_topic:
            by_path[s.path_topic].append(ad)
        if cfg.smoother.enabled and s.imu_topic and s.range_topic:
            by_imu[s.imu_topic].append(ad)
            by_range[s.range_topic].append(ad)
            if cfg.smoother.gnss and s.gnss_topic:
                by_gnss[s.gnss_topic].append(ad)
    statics, dynamics = transforms
    stat_topics = set(static_topics(index))
    dyn_topics = set(dynamic_tf_topics(index)) - set(by_pose)
    topics = set(data) | set(by_calib) | set(by_pose) | set(by_truth) | set(by_path)
    topics |= stat_topics | dyn_topics
    topics |= set(by_imu) | set(by_range) | set(by_gnss)
    counters = dict.fromkeys(data, 0)
    bad_other: dict[str, int] = defaultdict(int)
    with logs.open_log(path) as log:
        for m in log.messages(sorted(topics)):
            if m.topic in data:
                ad = data[m.topic]
                advance(1)
                if isinstance(m, mr.BadMsg):
                    ad.undecodable += 1
                    ad.first_bad = ad.first_bad or m.reason
                    continue
                if not isinstance(m, mr.ImageMsg | mr.RawImageMsg):
                    continue
                stem = f"{ad.source.agent}/{counters[m.topic]:06d}"
                counters[m.topic] += 1
                try:
                    ad.images.append(store_image(m, tmp, stem, cfg.verify_images))
                except ValueError as exc:
                    ad.undecodable += 1
                    ad.first_bad = ad.first_bad or str(exc)
                continue
            if isinstance(m, mr.BadMsg):
                bad_other[m.topic] += 1
                continue
            if isinstance(m, mr.TransformMsg) and m.topic in stat_topics:
                statics.append(m)
            elif isinstance(m, mr.TransformMsg) and m.topic in dyn_topics:
                dynamics.append(m)
            if isinstance(m, mr.CalibrationMsg):
                for ad in by_calib.get(m.topic, ()):
                    ad.calibrations.append(m)
            elif isinstance(m, mr.PoseMsg):
                for ad in by_pose.get(m.topic, ()):
                    ad.poses.append(m)
                for ad in by_truth.get(m.topic, ()):
                    ad.truth.append(m)
            elif isinstance(m, mr.TransformMsg):
                for ad in by_pose.get(m.topic, ()):
                    ad.pose_transforms[m.child_frame_id].append(m)
            elif isinstance(m, mr.PathMsg):
                for ad in by_path.get(m.topic, ()):
                    if ad.planned is None or m.log_ns >= ad.planned.log_ns:
                        ad.planned = m
            elif isinstance(m, mr.ImuMsg):
                for ad in by_imu.get(m.topic, ()):
                    ad.imu.append(m)
            elif isinstance(m, mr.RangeMsg):
                for ad in by_range.get(m.topic, ()):
                    ad.ranges.append(m)
            elif isinstance(m, mr.GnssMsg):
                # A GNSS topic can be the agent's pose topic (priors from the fixes) and the smoother's.
                for ad in {id(a): a for a in (*by_pose.get(m.topic, ()), *by_gnss.get(m.topic, ()))}.values():
                    ad.gnss.append(m)
        rr = log.read_report
        ply = log.attachment(lc.ATTACHMENT_STRUCTURE_PLY)
        dfs: list[dict[str, Any]] = []
        if cfg.read_ground_truth and any(a.name == lc.ATTACHMENT_DEFECTS_TRUTH for a in index.attachments):
            try:
                dfs = [
                    d.to_dict()
                    for d in lc.defects_from_json(log.attachment(lc.ATTACHMENT_DEFECTS_TRUTH) or b"[]")
                ]
            except ValueError as exc:
                warn(f"{path}: {lc.ATTACHMENT_DEFECTS_TRUTH}: {exc}; defects truth ignored")
    if index.truncated:
        warn(f"{path}: {rr.describe()}; log is truncated")
    elif not rr.complete:
        warn(f"{path}: {rr.describe()}; {rr.chunks_skipped} damaged chunk(s) skipped ({rr.error})")
    elif not index.indexed:
        warn(f"{path}: {index.problem}; read by scanning the whole file")
    for topic, n in sorted(bad_other.items()):
        warn(f"{path}: {topic}: {n} message(s) do not decode, skipped")
    report = {
        "path": str(path),
        "indexed": index.indexed,
        "truncated": index.truncated,
        "messages_read": rr.read,
        "messages_expected": rr.expected,
        "expected_is_estimate": rr.expected_is_estimate,
        "damaged_chunks": rr.chunks_skipped,
        "read_problem": rr.error,
        "duration_s": index.duration_s,
    }
    return report, ply, dfs


Extrinsic = Callable[[NDArray[np.int64]], F64]  # image stamps (ns) -> body_from_cam (N, 4, 4)


def _extrinsic(
    ad: _AgentData, tree: TransformTree, cfg: IngestConfig, warn: Callable[[str], None]
) -> tuple[Extrinsic, str]:
    """body_from_cam of one agent's camera as a function of the image stamps, and where it came from
    (recon.frame_tree: the pose is the camera's, a static or time-varying chain, else the default)."""
    s = ad.source
    cam = next((im.frame_id for im in ad.images if im.frame_id), "")
    cam = cam or next((c.frame_id for c in ad.calibrations if c.frame_id), "")
    body = _body_frame(ad)
    track_msgs: Sequence[mr.PoseMsg | mr.TransformMsg] = ad.poses or ad.pose_transforms.get(body or "", [])
    sem = frame_tree.resolve(track_msgs, cam, body, tree, ad.px4)
    ad.semantics = sem
    if sem.describes == "camera":
        return (lambda t: np.tile(np.eye(4), (len(t), 1, 1))), sem.mount_source
    if sem.mount_source != "config default":
        chain = tree.chain_at(cam, body, np.zeros(1, dtype=np.int64))
        assert chain is not None
        root = chain[0]
        if body is not None and root != body:
            warn(
                f"{s.log}: camera frame {cam!r} is not below {body!r} in the transform tree; "
                f"using its transform from {root!r}"
            )

        def at(t: NDArray[np.int64]) -> F64:
            found = tree.chain_at(cam, body, t)
            assert found is not None
            return found[1]

        return at, sem.mount_source
    default = body_from_cam(math.radians(cfg.default_camera_tilt_down_deg), cfg.default_camera_translation_m)
    warn(
        f"{s.log}: no body->camera transform for camera frame {cam or '(unnamed)'!r} on /tf_static; "
        "using the "
        f"configured default (forward camera tilted {cfg.default_camera_tilt_down_deg:g} deg down); "
        "SfM checks it against the images"
    )
    m = default.matrix()
    return (lambda t: np.tile(m, (len(t), 1, 1))), "config default"


def _body_frame(ad: _AgentData) -> str | None:
    """The frame the agent's poses locate: named by the pose messages (Odometry, transforms), else the
    contract's <agent>/base_link."""
    contract = lc.body_frame(ad.source.namespace) if ad.source.namespace else None
    if ad.poses:
        return ad.poses[0].child_frame_id or contract
    if ad.pose_transforms:
        # A transform topic carries several children: the contract's body frame, else the most frequent.
        if contract in ad.pose_transforms:
            return contract
        return max(ad.pose_transforms, key=lambda c: len(ad.pose_transforms[c]))
    return contract


def _pose_track(ad: _AgentData) -> PoseTrack | None:
    if ad.poses:
        return PoseTrack.from_messages(ad.poses)
    body = _body_frame(ad)
    if body in ad.pose_transforms:
        return PoseTrack.from_messages(ad.pose_transforms[body])
    return None


def _structure_blocker(ply: bytes, log: Path, warn: Callable[[str], None]) -> Blocker | None:
    try:
        return structure_blocker_from_ply(ply)
    except Exception as exc:  # a damaged attachment costs the map test, not the run
        warn(
            f"{log}: {lc.ATTACHMENT_STRUCTURE_PLY}: unreadable ({exc}); "
            "UWB ranges are not tested for line of sight"
        )
        return None


def _gnss_series(
    ad: _AgentData, site: lc.SiteInfo | None, cfg: SmootherConfig, warn: Callable[[str], None]
) -> GnssSeries | None:
    """The agent's GNSS fixes in the site frame, or None: none logged, or no georeference to place them."""
    if not ad.gnss:
        return None
    if site is None or site.georeference is None:
        where = f"{ad.source.log}: {ad.source.gnss_topic}"
        warn(f"{where}: no site georeference to place the GNSS fixes; they are ignored")
        return None
    return GnssSeries.from_messages(ad.gnss, site.georeference, cfg.gnss_unknown_sigma_m)


def _smoothed(
    ad: _AgentData,
    track: PoseTrack,
    query_ns: NDArray[np.int64],
    cfg: IngestConfig,
    anchors: dict[int, F64],
    blocker: Blocker | None,
    warn: Callable[[str], None],
    gnss: GnssSeries | None = None,
) -> tuple[SmoothedPoses | None, dict[str, Any]]:
    """The smoothed poses at `query_ns` (None when the log cannot carry the smoother) and its report."""
    s = ad.source
    if not (ad.imu and ad.ranges):
        return None, {"used": False, "reason": "no IMU and UWB range topics"}
    if not anchors:
        return None, {"used": False, "reason": "no anchor positions (site metadata)"}
    imu_series, ranges = ImuSeries.from_messages(ad.imu), RangeSeries.from_messages(ad.ranges)
    try:
        sm = smooth_trajectory(track, imu_series, ranges, anchors, query_ns, cfg.smoother, blocker, gnss)
    except RuntimeError as exc:  # GTSAM: an indeterminate system (e.g. ranges to too few anchors)
        warn(f"{s.log}: agent {s.agent}: the UWB-inertial smoother failed ({exc}); the logged poses are kept")
        return None, {"used": False, "reason": str(exc)}
    if sm is None:
        warn(f"{s.log}: agent {s.agent}: too little IMU / UWB data to smooth; the logged poses are kept")
        return None, {"used": False, "reason": "too little IMU / UWB data"}
    return sm, {"used": True, **sm.report}


def _agent_frames(
    ad: _AgentData,
    b_from_c: Extrinsic,
    t0_ns: int,
    has_priors: bool,
    cfg: IngestConfig,
    warn: Callable[[str], None],
    anchors: dict[int, F64] | None = None,
    blocker: Blocker | None = None,
    gnss: GnssSeries | None = None,
) -> tuple[list[FrameRecord], dict[str, list[list[float]]], dict[str, Any]]:
    s = ad.source
    images = sorted(ad.images, key=lambda im: im.stamp_ns)
    report: dict[str, Any] = {"frames": 0}
    if not images:
        return [], {}, report
    stamps = np.array([im.stamp_ns for im in images], dtype=np.int64)
    offset_ns = round(cfg.time_offset_s * 1e9)
    cam_m = b_from_c(stamps + offset_ns)  # (N, 4, 4): a gimbal moves with time
    cam_r, cam_t = cam_m[:, :3, :3], cam_m[:, :3, 3]

    valid = np.ones(len(images), bool)
    world_from_cam = np.tile(np.eye(4), (len(images), 1, 1))
    estimator_from_cam = None
    cov_c: list[F64 | None] = [None] * len(images)
    if has_priors:
        track = _pose_track(ad)
        assert track is not None
        if track.frame_id and track.frame_id != lc.SITE_FRAME:
            warn(f"{s.log}: {s.pose_topic}: poses are in frame {track.frame_id!r}, taken as the site frame")
        valid, pos, rot, cov6 = track.sample(stamps + offset_ns, cfg.max_pose_gap_s, cfg.max_pose_hold_s)
        r = rot.as_matrix()
        if cfg.smoother.enabled:
            q_ns = stamps + offset_ns
            sm, report["smoother"] = _smoothed(ad, track, q_ns, cfg, anchors or {}, blocker, warn, gnss)
            if sm is not None:
                ad.smoothed = sm.track
                estimator_from_cam = np.tile(np.eye(4), (len(images), 1, 1))
                estimator_from_cam[:, :3, :3] = r @ cam_r
                estimator_from_cam[:, :3, 3] = pos + np.einsum("nij,nj->ni", r, cam_t)
                use = sm.valid
                pos = np.where(use[:, None], sm.position_m, pos)
                r = np.where(use[:, None, None], sm.rotation.as_matrix(), r)
                cov6 = sm.covariance if cov6 is None else np.where(use[:, None, None], sm.covariance, cov6)
        world_from_cam[:, :3, :3] = r @ cam_r
        world_from_cam[:, :3, 3] = pos + np.einsum("nij,nj->ni", r, cam_t)
        if cov6 is not None:
            cov_c = [camera_centre_covariance(cov6[i], r[i], cam_t[i]) for i in range(len(images))]
        report["pose_covariance"] = cov6 is not None
        report["pose_range_s"] = [(int(track.t_ns[0]) - t0_ns) * 1e-9, (int(track.t_ns[-1]) - t0_ns) * 1e-9]
        dropped = int((~valid).sum())
        if dropped:
            warn(
                f"{s.log}: agent {s.agent}: {dropped} of {len(images)} frames have no pose within "
                f"{cfg.max_pose_gap_s:g} s (outside the pose stream or in a gap) and are left out"
            )
        report["no_pose"] = dropped

    calibs = sorted(ad.calibrations, key=lambda c: c.stamp_ns)
    cal_stamps = np.array([c.stamp_ns for c in calibs], dtype=np.int64)
    converted: dict[int, tuple[F64 | None, F64]] = {}
    where = f"{s.log}: {s.calibration_topic}"
    if not calibs:
        warn(f"{s.log}: agent {s.agent}: no camera calibration; SfM self-calibrates the camera")
    size_warned = False

    truth_track = PoseTrack.from_messages(ad.truth) if ad.truth else None
    truth_out: dict[str, list[list[float]]] = {}
    if truth_track is not None:
        tvalid, tpos, trot, _ = truth_track.sample(stamps, cfg.max_pose_gap_s, cfg.max_pose_hold_s)
        tr = trot.as_matrix()

    frames = []
    for i, im in enumerate(images):
        if not valid[i]:
            continue
        K, dist = None, np.zeros(4)
        if calibs:
            # The latest calibration at or before the image (the first one for images before any).
            ci = max(int(np.searchsorted(cal_stamps, im.stamp_ns, side="right")) - 1, 0)
            if ci not in converted:
                converted[ci] = _calibration(calibs[ci], warn, where)
            K, dist = converted[ci]
            c = calibs[ci]
            if K is not None and (c.width, c.height) != (im.width, im.height):
                if not size_warned:
                    warn(
                        f"{where}: calibration is for {c.width}x{c.height} images, frames are "
                        f"{im.width}x{im.height}; SfM self-calibrates"
                    )
                    size_warned = True
                K, dist = None, np.zeros(4)
        frame_id = im.rel_path.rsplit(".", 1)[0]
        frames.append(
            FrameRecord(
                frame_id=frame_id,
                agent=s.agent,
                t_s=(im.stamp_ns - t0_ns) * 1e-9,
                image_path=im.rel_path,
                width=im.width,
                height=im.height,
                K=K,
                dist=dist,
                world_from_cam_prior=world_from_cam[i],
                position_cov_prior=cov_c[i],
                world_from_cam_estimator=None if estimator_from_cam is None else estimator_from_cam[i],
                has_prior=has_priors,
            )
        )
        if truth_track is not None and tvalid[i]:
            m = np.eye(4)
            m[:3, :3] = tr[i] @ cam_r[i]
            m[:3, 3] = tpos[i] + tr[i] @ cam_t[i]
            truth_out[frame_id] = m.tolist()
    report["frames"] = len(frames)
    report["calibrated"] = bool(calibs) and any(f.K is not None for f in frames)
    if frames:
        report["time_range_s"] = [frames[0].t_s, frames[-1].t_s]
    return frames, truth_out, report


# --------------------------------------------------------------------------- recon info


@dataclass(frozen=True)
class LogDescription:
    """What `recon info` shows: the index and what ingest would pick (summary only), and what each agent's
    poses describe (from a few messages)."""

    index: mr.LogIndex
    sources: list[AgentSource]
    static_topics: list[str]
    problem: str = ""  # why ingest could not pick anything, when it could not
    pose_semantics: dict[str, PoseSemantics] = field(default_factory=dict)


def describe_log(path: Path, cfg: IngestConfig) -> LogDescription:
    if photos.is_photo_input([path]):
        raise InputFileError(f"{path}: a photo folder, not a log: `recon run {path} -o RUN` reads it")
    index = logs.read_index(path)
    try:
        sources = plan_sources(index, cfg)
        problem = ""
    except InputFileError as exc:
        sources, problem = [], str(exc)
    semantics = pose_semantics_preview(index, sources) if sources else {}
    return LogDescription(index, sources, static_topics(index), problem, semantics)


_PREVIEW_TF = 2000  # time-varying transforms read for the preview: enough to see every edge of a tree


def pose_semantics_preview(index: mr.LogIndex, sources: Sequence[AgentSource]) -> dict[str, PoseSemantics]:
    """Agent -> what its poses describe (recon.frame_tree), from the first pose and image messages, the
    static transforms and the first time-varying ones, in one pass that stops as soon as it has them:
    a few chunks, not the whole log."""
    statics_t, dyn_t = set(static_topics(index)), set(dynamic_tf_topics(index))
    firsts = {t for s in sources for t in (s.pose_topic, s.image_topic) if t}
    want_static = sum(index.channels[t].count for t in statics_t)
    found: dict[str, mr.LogMessage] = {}
    statics: list[mr.TransformMsg] = []
    dynamics: list[mr.TransformMsg] = []
    n_static = 0
    with logs.open_log(index.path) as log:
        for m in log.messages(sorted(statics_t | dyn_t | firsts)):
            if m.topic in statics_t:
                n_static += 1
                if isinstance(m, mr.TransformMsg):
                    statics.append(m)
            elif m.topic in dyn_t and isinstance(m, mr.TransformMsg) and len(dynamics) < _PREVIEW_TF:
                dynamics.append(m)
            if m.topic in firsts and not isinstance(m, mr.BadMsg):
                found.setdefault(m.topic, m)
            done_dyn = not dyn_t or len(dynamics) >= _PREVIEW_TF
            if len(found) == len(firsts) and n_static >= want_static and done_dyn:
                break
    tree = TransformTree(statics, dynamics)
    out: dict[str, PoseSemantics] = {}
    for s in sources:
        pose = found.get(s.pose_topic or "")
        if not isinstance(pose, mr.PoseMsg | mr.TransformMsg):
            continue
        img = found.get(s.image_topic)
        cam = img.frame_id if isinstance(img, mr.ImageMsg | mr.RawImageMsg) else ""
        contract = lc.body_frame(s.namespace) if s.namespace else None
        px4 = isinstance(pose, mr.PoseMsg) and frame_tree.is_px4(pose)
        if px4:
            assert isinstance(pose, mr.PoseMsg)
            pose = frame_tree.px4_to_enu_flu(pose)
        out[s.agent] = frame_tree.resolve([pose], cam, contract, tree, px4)
    return out
