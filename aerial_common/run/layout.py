"""The run directory: where every artifact of `recon run` lives. recon writes through this module and review
reads through it; no other code builds paths inside a run. docs/run-layout.md is the prose version.

    <run>/run.json              which logs the run was made from (path, size, fingerprint) — its identity
    <run>/config.resolved.json  the configuration every stage ran with
    <run>/frames.json|.csv      frames table of the latest finished stage (every frame, UWB + refined pose)
    <run>/images/<agent>/<n>.jpg  the original images, bytes as logged (frame id "<agent>/<n>")
    <run>/logs/colmap.log       COLMAP's own log
    <run>/<stage>/report.json   a stage's report, written last: its presence (with the right key) means "done"
    <run>/ingest/…  keyframes/…  enhance/…  sfm/…  report/…   each stage's artifacts (see the properties)

Every file is written under a temporary name and renamed (aerial_common.run.atomic), directories are
built beside their final name and renamed, so a killed job leaves either the old artifact or the new one.
Paths are plain `pathlib.Path`s; frames' `image_path` values are posix paths relative to `images_dir`.
"""

from __future__ import annotations

import json
import math
import shutil
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from aerial_common.errors import InputFileError, UserError
from aerial_common.run import frame_geo
from aerial_common.run.atomic import atomic_write_text
from aerial_common.run.frames import FrameRecord, read_frames_json, write_frames_csv, write_frames_json

STAGES: tuple[str, ...] = ("ingest", "keyframes", "enhance", "sfm", "dense", "report")
RUN_FORMAT = "aerial-inspector recon run"
RUN_FORMAT_VERSION = 1


@dataclass(frozen=True)
class InputLog:
    """One input log as the run records it. `fingerprint` (recon.mcap_reader) identifies the content."""

    path: str
    size_bytes: int
    fingerprint: str

    def to_dict(self) -> dict[str, Any]:
        return {"path": self.path, "size_bytes": self.size_bytes, "fingerprint": self.fingerprint}


@dataclass(frozen=True)
class RunLayout:
    root: Path

    def __post_init__(self) -> None:
        object.__setattr__(self, "root", Path(self.root))

    # --- top level ----------------------------------------------------------------------------------
    @property
    def manifest(self) -> Path:
        return self.root / "run.json"

    @property
    def config(self) -> Path:
        return self.root / "config.resolved.json"

    @property
    def frames_json(self) -> Path:
        return self.root / "frames.json"

    @property
    def frames_csv(self) -> Path:
        return self.root / "frames.csv"

    @property
    def images_dir(self) -> Path:
        """Original images; a frame's file is `images_dir / frame.image_path`."""
        return self.root / "images"

    @property
    def images_tmp_dir(self) -> Path:
        return self.root / ".images.tmp"

    @property
    def logs_dir(self) -> Path:
        return self.root / "logs"

    @property
    def colmap_log(self) -> Path:
        return self.logs_dir / "colmap.log"

    def stage_dir(self, stage: str) -> Path:
        if stage not in STAGES:
            raise ValueError(f"unknown stage {stage!r} (stages: {', '.join(STAGES)})")
        return self.root / stage

    def stage_report(self, stage: str) -> Path:
        return self.stage_dir(stage) / "report.json"

    def image(self, frame: FrameRecord) -> Path:
        return self.images_dir / frame.image_path

    # --- ingest ---------------------------------------------------------------------------------------
    @property
    def ingest_frames(self) -> Path:
        return self.stage_dir("ingest") / "frames.json"

    @property
    def site_json(self) -> Path:
        """Site metadata of the log: anchors (m, site frame), georeference, mission, start time."""
        return self.stage_dir("ingest") / "site.json"

    @property
    def structure_ply(self) -> Path:
        """The approximate structure model attached to the log (site frame, m), when it had one."""
        return self.stage_dir("ingest") / "structure.ply"

    @property
    def truth_json(self) -> Path:
        """Ground truth from a simulated log (true camera poses per frame id, defects). Scoring only."""
        return self.stage_dir("ingest") / "truth.json"

    @property
    def trajectories_json(self) -> Path:
        """Per agent: the planned path and the UWB-estimated poses (site frame, m), for review."""
        return self.stage_dir("ingest") / "trajectories.json"

    # --- keyframes, enhance ---------------------------------------------------------------------------
    @property
    def keyframes_frames(self) -> Path:
        return self.stage_dir("keyframes") / "frames.json"

    @property
    def enhanced_dir(self) -> Path:
        """CLAHE copies of the keyframes, same relative names as under images_dir."""
        return self.stage_dir("enhance") / "images"

    # --- sfm ------------------------------------------------------------------------------------------
    @property
    def sfm_dir(self) -> Path:
        return self.stage_dir("sfm")

    @property
    def model_dir(self) -> Path:
        """COLMAP binary model (cameras.bin, images.bin, points3D.bin, ...), site frame when metric."""
        return self.sfm_dir / "model"

    @property
    def points_ply(self) -> Path:
        return self.sfm_dir / "points.ply"

    @property
    def database(self) -> Path:
        return self.sfm_dir / "database.db"

    @property
    def sfm_stats(self) -> Path:
        return self.sfm_dir / "sfm_stats.json"

    @property
    def sfm_frames(self) -> Path:
        return self.sfm_dir / "frames.json"

    # --- dense ----------------------------------------------------------------------------------------
    @property
    def dense_dir(self) -> Path:
        return self.stage_dir("dense")

    @property
    def dense_workspace(self) -> Path:
        """COLMAP dense workspace: images/ (undistorted), sparse/, stereo/{depth_maps,normal_maps}/."""
        return self.dense_dir / "workspace"

    @property
    def fused_ply(self) -> Path:
        """The fused dense point cloud (site frame, m) with normals and colours."""
        return self.dense_dir / "fused.ply"

    @property
    def mesh_ply(self) -> Path:
        """The cleaned surface mesh (site frame, m)."""
        return self.dense_dir / "mesh.ply"

    @property
    def web_mesh(self) -> Path:
        """A decimated copy of the mesh for the browser (binary glTF, site frame, m)."""
        return self.dense_dir / "mesh_web.glb"

    @property
    def eval_json(self) -> Path:
        """Accuracy / completeness / F-score of the dense cloud and mesh against the true surface."""
        return self.dense_dir / "eval.json"

    # --- review (inspectors' work: never removed by recon, not even by --force) -------------------------
    @property
    def review_dir(self) -> Path:
        return self.root / "review"

    @property
    def defects_db(self) -> Path:
        """The inspectors' defects (SQLite, WAL): the one file in a run that recon never rewrites."""
        return self.review_dir / "defects.sqlite"

    @property
    def exports_dir(self) -> Path:
        """Where `review export` and the viewer's export button write (names cannot leave this folder)."""
        return self.root / "exports"

    # --- report ---------------------------------------------------------------------------------------
    @property
    def report_json(self) -> Path:
        return self.stage_report("report")

    @property
    def summary_txt(self) -> Path:
        return self.stage_dir("report") / "summary.txt"

    def plot(self, name: str) -> Path:
        return self.stage_dir("report") / f"{name}.png"

    # --- ownership ------------------------------------------------------------------------------------
    def owned(self) -> list[Path]:
        """Every top-level entry a run may create (what --force removes; nothing else is touched)."""
        top = [self.manifest, self.config, self.frames_json, self.frames_csv, self.images_dir]
        return [*top, self.images_tmp_dir, self.logs_dir, *(self.stage_dir(s) for s in STAGES)]

    def is_run(self) -> bool:
        return self.manifest.is_file()

    def clear(self) -> None:
        """Remove what a run wrote (for --force); other files in the directory stay."""
        for p in self.owned():
            if p.is_dir() and not p.is_symlink():
                shutil.rmtree(p)
            elif p.exists() or p.is_symlink():
                p.unlink()

    # --- the manifest ---------------------------------------------------------------------------------
    def read_manifest(self) -> dict[str, Any]:
        try:
            doc = json.loads(self.manifest.read_text(encoding="utf-8"))
        except FileNotFoundError:
            raise InputFileError(f"{self.root}: not a recon run directory (no run.json)") from None
        except (ValueError, UnicodeDecodeError):
            raise InputFileError(f"{self.manifest}: damaged (not JSON)") from None
        if not isinstance(doc, dict) or doc.get("format") != RUN_FORMAT:
            raise InputFileError(f"{self.manifest}: not a recon run manifest")
        return doc

    def recorded_inputs(self) -> list[InputLog]:
        doc = self.read_manifest()
        try:
            return [
                InputLog(str(d["path"]), int(d["size_bytes"]), str(d["fingerprint"])) for d in doc["inputs"]
            ]
        except (KeyError, TypeError, ValueError):
            raise InputFileError(f"{self.manifest}: damaged (inputs unreadable)") from None

    def claim(self, inputs: Sequence[InputLog], force: bool, tool: str = "recon") -> bool:
        """Make `root` the run of `inputs`. Returns True when an existing run of the same logs is resumed.

        A directory holding a run of other logs, or other files, is refused (UserError) unless `force`,
        which removes what a run owns (`owned()`) and starts afresh; nothing is touched before that check.
        """
        if self.root.exists() and not self.root.is_dir():
            raise UserError(f"{self.root}: exists and is not a directory")
        same = False
        if self.is_run():
            try:
                old = self.recorded_inputs()
            except InputFileError:
                if not force:
                    raise
                old = []
            same = sorted(i.fingerprint for i in old) == sorted(i.fingerprint for i in inputs)
            if not same and not force:
                names = ", ".join(Path(i.path).name for i in old) or "unknown logs"
                raise UserError(
                    f"{self.root}: holds a run made from other logs ({names}); "
                    "choose another output directory or pass --force to replace it"
                )
        elif self.root.is_dir() and any(self.root.iterdir()) and not force:
            raise UserError(
                f"{self.root}: exists, is not empty and is not a recon run; "
                "choose another output directory or pass --force to write into it"
            )
        if force and not same:
            self.clear()
        self.root.mkdir(parents=True, exist_ok=True)
        if not same:
            doc = {
                "format": RUN_FORMAT,
                "version": RUN_FORMAT_VERSION,
                "tool": tool,
                "created_utc": datetime.now(UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
                "inputs": [i.to_dict() for i in inputs],
            }
            atomic_write_text(self.manifest, json.dumps(doc, indent=2) + "\n")
        return same

    # --- stage reports --------------------------------------------------------------------------------
    def read_stage_report(self, stage: str) -> dict[str, Any] | None:
        """The stage's report, or None when the stage has not finished (or its report is unreadable)."""
        try:
            doc = json.loads(self.stage_report(stage).read_text(encoding="utf-8"))
        except (FileNotFoundError, ValueError, UnicodeDecodeError):
            return None
        return doc if isinstance(doc, dict) else None

    def stage_done(self, stage: str, key: str) -> bool:
        doc = self.read_stage_report(stage)
        return doc is not None and doc.get("key") == key and doc.get("status") == "done"

    def write_stage_report(self, stage: str, report: Mapping[str, Any]) -> Path:
        path = self.stage_report(stage)
        atomic_write_text(path, json.dumps(_json_ready(report), indent=2, allow_nan=False) + "\n")
        return path

    def invalidate(self, stage: str) -> None:
        """Forget that `stage` finished (its artifacts stay until the stage rewrites them)."""
        self.stage_report(stage).unlink(missing_ok=True)

    # --- frames tables --------------------------------------------------------------------------------
    def publish_frames(self, frames: Sequence[FrameRecord]) -> None:
        """The run's frames table (JSON + CSV) that users and review open."""
        write_frames_json(self.frames_json, frames)
        # With the sources and the WGS84 columns, when the run has them.
        write_frames_csv(self.frames_csv, frames, frame_geo.columns(self, frames))

    def load_frames(self) -> list[FrameRecord]:
        return read_frames_json(self.frames_json)

    def write_json(self, path: Path, doc: Any) -> Path:
        atomic_write_text(path, json.dumps(_json_ready(doc), indent=2, allow_nan=False) + "\n")
        return path

    def read_json(self, path: Path) -> Any:
        try:
            return json.loads(Path(path).read_text(encoding="utf-8"))
        except FileNotFoundError:
            raise InputFileError(f"{path}: missing (rerun the stage that writes it)") from None
        except (ValueError, UnicodeDecodeError):
            raise InputFileError(f"{path}: damaged (not JSON)") from None


def _json_ready(x: Any) -> Any:
    """JSON-safe copy: non-finite floats become null, tuples lists, numpy scalars/arrays plain values."""
    if isinstance(x, Mapping):
        return {str(k): _json_ready(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_json_ready(v) for v in x]
    if isinstance(x, np.ndarray):
        return _json_ready(x.tolist())
    if isinstance(x, np.generic):
        return _json_ready(x.item())
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, Path):
        return str(x)
    return x
