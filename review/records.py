"""The inspector's records: a defect as stored, exported and shown, a frame's view of it, and what an export
shows of each defect (ExportData: every format renders it).

One definition shared by the store (review/store.py, SQLite), the pick and visibility code, the viewer and
every export format, so a field means the same thing everywhere.

Frames and units: positions in the site frame (origin at UWB anchor A1, z up, metres); normals are outward
unit vectors in the site frame; pixels in the OpenCV convention (x right, y down, the centre of the top-left
pixel at (0, 0)); times in UTC, ISO 8601 with a trailing Z.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any, Literal

from aerial_common.logcontract import Georeference

CATEGORIES: tuple[str, ...] = ("crack", "erosion", "corrosion", "coating_damage", "lightning", "other")
SEVERITIES: tuple[int, ...] = (1, 2, 3, 4, 5)

# "surface": the click ray met the reconstructed mesh (or dense points);
# "approximate": it met the approximate structure model (a hole in the mesh, or nothing reconstructed there)
# through the frame's UWB pose — metres rather than centimetres.
Confidence = Literal["surface", "approximate"]
CONFIDENCES: tuple[str, ...] = ("surface", "approximate")


@dataclass(frozen=True)
class Observation:
    """One frame that sees a defect: in its field of view, facing it and not occluded."""

    frame_id: str
    u_px: float  # where the defect projects in the frame, OpenCV pixels
    v_px: float
    distance_m: float  # camera centre to the defect
    angle_deg: float  # between the viewing ray and the surface normal (0: head-on)
    registered: bool  # the frame's pose is SfM-refined (else its UWB pose was used)

    def to_dict(self) -> dict[str, Any]:
        return {
            "frame_id": self.frame_id,
            "u_px": self.u_px,
            "v_px": self.v_px,
            "distance_m": self.distance_m,
            "angle_deg": self.angle_deg,
            "registered": self.registered,
        }


@dataclass(frozen=True)
class DefectRecord:
    """One defect an inspector recorded. `id` is assigned by the store (0 before it is stored)."""

    category: str
    severity: int
    position_m: tuple[float, float, float]
    normal: tuple[float, float, float]
    confidence: Confidence
    note: str = ""
    inspector: str = ""
    source_frame_id: str | None = None  # the frame clicked on; None when picked on the 3-D model
    source_pixel: tuple[float, float] | None = None
    id: int = 0
    created_utc: str = ""
    updated_utc: str = ""
    version: int = 0  # bumped by every stored change (optimistic concurrency between tabs)
    observations: tuple[Observation, ...] = field(default=(), compare=False)

    def __post_init__(self) -> None:
        if self.category not in CATEGORIES:
            raise ValueError(f"unknown category {self.category!r} (known: {', '.join(CATEGORIES)})")
        if self.severity not in SEVERITIES:
            raise ValueError(f"severity {self.severity!r} must be an integer 1-5")
        if self.confidence not in CONFIDENCES:
            raise ValueError(f"unknown confidence {self.confidence!r} (known: {', '.join(CONFIDENCES)})")
        object.__setattr__(self, "position_m", tuple(float(v) for v in self.position_m))
        object.__setattr__(self, "normal", tuple(float(v) for v in self.normal))
        if len(self.position_m) != 3 or len(self.normal) != 3:
            raise ValueError("position_m and normal must have 3 components")
        if self.source_pixel is not None:
            object.__setattr__(self, "source_pixel", tuple(float(v) for v in self.source_pixel))

    def replace(self, **changes: Any) -> DefectRecord:
        return replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        return {
            "id": self.id,
            "category": self.category,
            "severity": self.severity,
            "note": self.note,
            "inspector": self.inspector,
            "position_m": list(self.position_m),
            "normal": list(self.normal),
            "confidence": self.confidence,
            "source_frame_id": self.source_frame_id,
            "source_pixel": list(self.source_pixel) if self.source_pixel is not None else None,
            "created_utc": self.created_utc,
            "updated_utc": self.updated_utc,
            "version": self.version,
            "observations": [o.to_dict() for o in self.observations],
        }


@dataclass(frozen=True)
class ExportedDefect:
    """A stored defect with what the export derives from the run: its views, crop and WGS84 position."""

    record: DefectRecord
    observations: tuple[Observation, ...]
    best: Observation | None
    crop_jpeg: bytes | None  # best-view crop, JPEG
    wgs84: tuple[float, float, float] | None  # latitude (deg), longitude (deg), ellipsoidal height (m)

    @property
    def crop_name(self) -> str:
        return f"defect_{self.record.id:04d}.jpg"


@dataclass(frozen=True)
class ExportData:
    run_name: str
    run_created_utc: str | None
    mission: str | None
    mission_start_utc: str | None
    generated_utc: str
    site: dict[str, Any]  # anchors_m / anchor_names as in ingest/site.json
    georeference: Georeference | None
    defects: tuple[ExportedDefect, ...]
    warnings: tuple[str, ...] = field(default=())
