"""The frame record: one camera image with its calibration, its UWB pose prior and, after SfM, its
refined pose and status; plus the frames table (JSON / CSV) that recon writes and review reads.

Conventions (see aerial_common/frames.py):
- Poses are 4x4 `world_from_cam` in the site frame (origin at anchor A1, z up, metres); the camera
  frame is OpenCV (x right, y down, z forward).
- Intrinsics K are OpenCV pixel-centre convention (the centre of pixel (0, 0) is at (0, 0)); the shift
  to COLMAP's (+0.5) convention happens in recon/colmap.py only.
- `dist` is OpenCV's (k1, k2, p1, p2[, k3]).
- Quaternions in the tables are xyzw (scipy / pycolmap order), named `q*_xyzw` columns.
- `position_cov_prior` is the 3x3 covariance of the camera centre prior in m² (site frame).
- A frame without a prior (a log without poses) has `has_prior` False; its `world_from_cam_prior` is an
  identity placeholder that the tables do not write (JSON null, empty CSV cells).
- `sfm_camera_model` / `sfm_camera_params` are the SfM model's camera of a registered frame in COLMAP's
  convention (model name and parameters as in cameras.txt): the calibration the refined pose goes with,
  self-calibrated or refined ones included.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path, PurePosixPath
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial.transform import Rotation

from aerial_common.errors import InputFileError
from aerial_common.run.atomic import atomic_write_text

F64 = NDArray[np.float64]

FrameStatus = Literal[
    "pending",  # ingested, not yet through keyframe selection
    "not_keyframe",  # skipped by the pose-based selection (still reviewable with its prior pose)
    "keyframe",  # chosen for SfM
    "rejected_blur",  # a keyframe candidate too blurred, with no sharp neighbour to replace it
    "registered",  # SfM registered it: world_from_cam_refined is set (site frame)
    "unregistered",  # went to SfM but was not registered: keeps its prior pose only
]
STATUSES: tuple[str, ...] = FrameStatus.__args__  # type: ignore[attr-defined]

TABLE_VERSION = 1


def _mat(a: ArrayLike | None, shape: tuple[int, ...], name: str) -> F64 | None:
    if a is None:
        return None
    m = np.array(a, dtype=float)
    if m.shape != shape or not np.all(np.isfinite(m)):
        raise ValueError(f"{name} must be a finite array of shape {shape}, got {m.shape}")
    m.setflags(write=False)
    return m


@dataclass(frozen=True, eq=False)
class FrameRecord:
    """One image of the mission. Arrays are stored read-only; build a changed copy with `replace`."""

    frame_id: str  # stable id, "<agent>/<index>", e.g. "agent1/000123"
    agent: str
    t_s: float  # capture time, seconds on the mission clock
    image_path: str  # the original image, relative to the run's image root (posix) or absolute
    width: int
    height: int
    K: F64 | None  # 3x3 OpenCV intrinsics; None when no calibration is known (SfM self-calibrates)
    dist: F64  # (k1, k2, p1, p2[, k3]) OpenCV distortion
    world_from_cam_prior: F64  # 4x4, site frame: UWB estimate composed with the body→camera extrinsic
    position_cov_prior: F64 | None = None  # 3x3 camera-centre covariance, m²; None: use the config σ
    status: FrameStatus = "pending"
    world_from_cam_refined: F64 | None = None  # 4x4 site frame, set only when status == "registered"
    # 4x4: the logged estimator's pose, kept when the prior is ingest's smoothed trajectory instead
    world_from_cam_estimator: F64 | None = None
    has_prior: bool = True  # False: no pose was logged; world_from_cam_prior is a placeholder
    sfm_camera_model: str | None = None  # registered frames: the model's camera (COLMAP model name) ...
    sfm_camera_params: F64 | None = None  # ... and its parameters (COLMAP convention, cameras.txt order)

    def __post_init__(self) -> None:
        if not self.frame_id or self.frame_id != self.frame_id.strip():
            raise ValueError(f"frame_id {self.frame_id!r} must be a non-empty id without surrounding spaces")
        if self.width <= 0 or self.height <= 0:
            raise ValueError(f"{self.frame_id}: image size must be positive, got {self.width}x{self.height}")
        if self.status not in STATUSES:
            raise ValueError(
                f"{self.frame_id}: unknown status {self.status!r} (known: {', '.join(STATUSES)})"
            )
        dist = np.array(self.dist, dtype=float).ravel()
        if dist.size not in (4, 5):
            raise ValueError(f"{self.frame_id}: dist must have 4 or 5 coefficients (k1, k2, p1, p2[, k3])")
        dist.setflags(write=False)
        object.__setattr__(self, "dist", dist)
        object.__setattr__(self, "K", _mat(self.K, (3, 3), f"{self.frame_id}: K"))
        object.__setattr__(
            self, "world_from_cam_prior", _mat(self.world_from_cam_prior, (4, 4), f"{self.frame_id}: prior")
        )
        object.__setattr__(
            self, "position_cov_prior", _mat(self.position_cov_prior, (3, 3), f"{self.frame_id}: covariance")
        )
        object.__setattr__(
            self,
            "world_from_cam_refined",
            _mat(self.world_from_cam_refined, (4, 4), f"{self.frame_id}: refined pose"),
        )
        object.__setattr__(
            self,
            "world_from_cam_estimator",
            _mat(self.world_from_cam_estimator, (4, 4), f"{self.frame_id}: estimator pose"),
        )
        object.__setattr__(self, "t_s", float(self.t_s))
        if self.sfm_camera_params is not None:
            params = np.array(self.sfm_camera_params, dtype=float).ravel()
            if not np.all(np.isfinite(params)):
                raise ValueError(f"{self.frame_id}: SfM camera parameters must be finite")
            params.setflags(write=False)
            object.__setattr__(self, "sfm_camera_params", params)
        if (self.sfm_camera_model is None) != (self.sfm_camera_params is None):
            raise ValueError(f"{self.frame_id}: SfM camera model and parameters go together")

    def replace(self, **changes: Any) -> FrameRecord:
        return dataclasses.replace(self, **changes)

    @property
    def centre_prior_m(self) -> F64:
        return self.world_from_cam_prior[:3, 3]

    @property
    def world_from_cam(self) -> F64:
        """The best pose known: refined when registered, else the prior."""
        return (
            self.world_from_cam_refined
            if self.world_from_cam_refined is not None
            else self.world_from_cam_prior
        )

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, FrameRecord):
            return NotImplemented
        return frame_to_dict(self) == frame_to_dict(other)

    __hash__ = None  # type: ignore[assignment]


def image_name(frame: FrameRecord) -> str:
    """The image's name inside an image directory (originals or enhanced copies): the relative path
    when `image_path` is relative, else `<frame_id><suffix>`."""
    p = PurePosixPath(Path(frame.image_path).as_posix())
    if p.is_absolute():
        return f"{frame.frame_id}{p.suffix}"
    if ".." in p.parts:
        raise ValueError(f"{frame.frame_id}: image path {frame.image_path!r} must not leave the image root")
    return str(p)


# --------------------------------------------------------------------------- pose <-> position + quaternion


def pose_to_pq(world_from_cam: F64) -> tuple[F64, F64]:
    """(position (3,), quaternion xyzw (4,)) of a 4x4 pose."""
    return world_from_cam[:3, 3].copy(), Rotation.from_matrix(world_from_cam[:3, :3]).as_quat()


def pose_from_pq(position: ArrayLike, q_xyzw: ArrayLike) -> F64:
    m = np.eye(4)
    m[:3, :3] = Rotation.from_quat(np.asarray(q_xyzw, dtype=float)).as_matrix()
    m[:3, 3] = np.asarray(position, dtype=float)
    return m


# --------------------------------------------------------------------------- JSON (lossless)


def _list(a: F64 | None) -> Any:
    return None if a is None else np.asarray(a).tolist()


def frame_to_dict(frame: FrameRecord) -> dict[str, Any]:
    """Plain JSON-ready dict (matrices as nested lists, poses also as position + quaternion xyzw)."""
    d: dict[str, Any] = {
        "frame_id": frame.frame_id,
        "agent": frame.agent,
        "t_s": frame.t_s,
        "image_path": frame.image_path,
        "width": frame.width,
        "height": frame.height,
        "K": _list(frame.K),
        "dist": _list(frame.dist),
        "status": frame.status,
        "world_from_cam_prior": _list(frame.world_from_cam_prior) if frame.has_prior else None,
        "position_cov_prior": _list(frame.position_cov_prior),
        "world_from_cam_refined": _list(frame.world_from_cam_refined),
        "world_from_cam_estimator": _list(frame.world_from_cam_estimator),
        "sfm_camera_model": frame.sfm_camera_model,
        "sfm_camera_params": _list(frame.sfm_camera_params),
    }
    return d


def frame_from_dict(d: dict[str, Any]) -> FrameRecord:
    try:
        prior = d["world_from_cam_prior"]
        return FrameRecord(
            frame_id=str(d["frame_id"]),
            agent=str(d["agent"]),
            t_s=float(d["t_s"]),
            image_path=str(d["image_path"]),
            width=int(d["width"]),
            height=int(d["height"]),
            K=d.get("K"),
            dist=d.get("dist", [0.0, 0.0, 0.0, 0.0]),
            world_from_cam_prior=np.eye(4) if prior is None else prior,
            position_cov_prior=d.get("position_cov_prior"),
            status=d.get("status", "pending"),
            world_from_cam_refined=d.get("world_from_cam_refined"),
            world_from_cam_estimator=d.get("world_from_cam_estimator"),
            has_prior=prior is not None,
            sfm_camera_model=d.get("sfm_camera_model"),
            sfm_camera_params=d.get("sfm_camera_params"),
        )
    except KeyError as exc:
        raise ValueError(f"frame record {d.get('frame_id', '?')!r} lacks the field {exc.args[0]!r}") from None


def write_frames_json(path: Path, frames: Sequence[FrameRecord]) -> None:
    doc = {"version": TABLE_VERSION, "frames": [frame_to_dict(f) for f in frames]}
    atomic_write_text(path, json.dumps(doc, indent=1) + "\n")


def read_frames_json(path: Path) -> list[FrameRecord]:
    path = Path(path)
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
        if doc.get("version") != TABLE_VERSION:
            raise ValueError(f"unsupported frames table version {doc.get('version')!r}")
        return [frame_from_dict(d) for d in doc["frames"]]
    except FileNotFoundError:
        raise InputFileError(f"{path}: frames table not found") from None
    except (ValueError, KeyError, TypeError, AttributeError) as exc:
        raise InputFileError(f"{path}: not a valid frames table ({exc})") from None


# --------------------------------------------------------------------------- CSV (one flat row per frame)

_POSE_COLS = ("x_m", "y_m", "z_m", "qx", "qy", "qz", "qw")
CSV_COLUMNS: tuple[str, ...] = (
    "frame_id",
    "agent",
    "t_s",
    "status",
    "image_path",
    "width",
    "height",
    "fx",
    "fy",
    "cx",
    "cy",
    "k1",
    "k2",
    "p1",
    "p2",
    "k3",
    *(f"prior_{c}" for c in _POSE_COLS),
    *(f"prior_cov_{a}{b}" for a, b in ("xx", "xy", "xz", "yy", "yz", "zz")),
    *(f"refined_{c}" for c in _POSE_COLS),
    *(f"estimator_{c}" for c in _POSE_COLS),
    "sfm_camera_model",
    "sfm_camera_params",
)
# Columns added after the first version of the table: optional when reading.
_OPTIONAL_PREFIXES = ("estimator_", "sfm_camera_")
_COV_IDX = ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))


def _fmt(v: float) -> str:
    return repr(float(v))


def frame_to_row(frame: FrameRecord) -> dict[str, str]:
    """One CSV row: time, agent, status, calibration, prior, refined and estimator pose (position + xyzw)."""
    row = {
        "frame_id": frame.frame_id,
        "agent": frame.agent,
        "t_s": _fmt(frame.t_s),
        "status": frame.status,
        "image_path": frame.image_path,
        "width": str(frame.width),
        "height": str(frame.height),
    }
    K = frame.K
    if K is None:
        row.update({"fx": "", "fy": "", "cx": "", "cy": ""})
    else:
        row.update({"fx": _fmt(K[0, 0]), "fy": _fmt(K[1, 1]), "cx": _fmt(K[0, 2]), "cy": _fmt(K[1, 2])})
    dist = np.zeros(5)
    dist[: frame.dist.size] = frame.dist
    for key, val in zip(("k1", "k2", "p1", "p2", "k3"), dist):
        row[key] = _fmt(val)
    if frame.dist.size == 4:
        row["k3"] = ""
    poses = (
        ("prior", frame.world_from_cam_prior if frame.has_prior else None),
        ("refined", frame.world_from_cam_refined),
        ("estimator", frame.world_from_cam_estimator),
    )
    for prefix, pose in poses:
        if pose is None:
            row.update({f"{prefix}_{c}": "" for c in _POSE_COLS})
        else:
            p, q = pose_to_pq(pose)
            row.update({f"{prefix}_{c}": _fmt(v) for c, v in zip(_POSE_COLS, (*p, *q))})
    cov = frame.position_cov_prior
    for (i, j), (a, b) in zip(_COV_IDX, ("xx", "xy", "xz", "yy", "yz", "zz")):
        row[f"prior_cov_{a}{b}"] = "" if cov is None else _fmt(cov[i, j])
    row.update(_camera_cells(frame))
    return row


def _camera_cells(frame: FrameRecord) -> dict[str, str]:
    """The SfM model's camera: its COLMAP model name and its parameters, space-separated (cameras.txt)."""
    params = frame.sfm_camera_params
    return {
        "sfm_camera_model": frame.sfm_camera_model or "",
        "sfm_camera_params": "" if params is None else " ".join(_fmt(v) for v in params),
    }


def frame_from_row(row: dict[str, str]) -> FrameRecord:
    def pose(prefix: str) -> F64 | None:
        vals = [row.get(f"{prefix}_{c}", "") for c in _POSE_COLS]
        if all(v == "" for v in vals):
            return None
        v = [float(x) for x in vals]
        return pose_from_pq(v[:3], v[3:])

    K = None
    if row["fx"] != "":
        fx, fy, cx, cy = (float(row[k]) for k in ("fx", "fy", "cx", "cy"))
        K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    dist = np.array(
        [float(row[k]) for k in ("k1", "k2", "p1", "p2")] + ([float(row["k3"])] if row["k3"] != "" else [])
    )
    cov = None
    if row["prior_cov_xx"] != "":
        cov = np.zeros((3, 3))
        for (i, j), (a, b) in zip(_COV_IDX, ("xx", "xy", "xz", "yy", "yz", "zz")):
            cov[i, j] = cov[j, i] = float(row[f"prior_cov_{a}{b}"])
    prior = pose("prior")
    model = row.get("sfm_camera_model", "")
    params = row.get("sfm_camera_params", "")
    return FrameRecord(
        frame_id=row["frame_id"],
        agent=row["agent"],
        t_s=float(row["t_s"]),
        image_path=row["image_path"],
        width=int(row["width"]),
        height=int(row["height"]),
        K=K,
        dist=dist,
        world_from_cam_prior=np.eye(4) if prior is None else prior,
        position_cov_prior=cov,
        status=row["status"],  # type: ignore[arg-type]
        world_from_cam_refined=pose("refined"),
        world_from_cam_estimator=pose("estimator"),
        has_prior=prior is not None,
        sfm_camera_model=model or None,
        sfm_camera_params=np.array([float(v) for v in params.split()]) if model else None,
    )


def frames_to_csv(frames: Iterable[FrameRecord], extra: dict[str, dict[str, str]] | None = None) -> str:
    """The CSV table; `extra` (frame id -> more columns, e.g. frame_geo's) adds columns at the end."""
    buf = io.StringIO()
    more = list(next(iter(extra.values()), {})) if extra else []
    w = csv.DictWriter(buf, fieldnames=[*CSV_COLUMNS, *more], lineterminator="\n")
    w.writeheader()
    for f in frames:
        w.writerow({**frame_to_row(f), **(extra or {}).get(f.frame_id, dict.fromkeys(more, ""))})
    return buf.getvalue()


def write_frames_csv(
    path: Path, frames: Iterable[FrameRecord], extra: dict[str, dict[str, str]] | None = None
) -> None:
    atomic_write_text(path, frames_to_csv(frames, extra))


def read_frames_csv(path: Path) -> list[FrameRecord]:
    path = Path(path)
    try:
        with path.open(newline="", encoding="utf-8") as f:
            reader = csv.DictReader(f)
            required = {c for c in CSV_COLUMNS if not c.startswith(_OPTIONAL_PREFIXES)}
            missing = required - set(reader.fieldnames or ())
            if missing:
                raise ValueError(f"missing columns: {', '.join(sorted(missing))}")
            return [frame_from_row(r) for r in reader]
    except FileNotFoundError:
        raise InputFileError(f"{path}: frames table not found") from None
    except (ValueError, KeyError) as exc:
        raise InputFileError(f"{path}: not a valid frames CSV ({exc})") from None


def rotation_difference_deg(world_from_a: F64, world_from_b: F64) -> float:
    """Angle of the rotation between two orientations (3x3, or the rotation part of 4x4), degrees."""
    r = world_from_a[:3, :3].T @ world_from_b[:3, :3]
    return math.degrees(Rotation.from_matrix(r).magnitude())
