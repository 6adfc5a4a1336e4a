"""Where each frame came from, and where it is on the Earth: the `lat_deg`, `lon_deg`, `ellipsoid_height_m`
and `source` columns of frames.csv.

Ingest writes `ingest/sources.json`: frame id -> {"source": the original file, or "<log>:<topic>@<stamp ns>",
"position_prior": whether the frame has a position prior of its own}. When the run has a georeference
(ingest/site.json), each frame with a pose (its refined pose when registered, else its own prior) gets the
WGS84 position of its camera centre, through aerial_common.geodesy.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

from aerial_common import logcontract as lc
from aerial_common.geodesy import site_to_wgs84

if TYPE_CHECKING:
    from aerial_common.run.frames import FrameRecord

COLUMNS = ("lat_deg", "lon_deg", "ellipsoid_height_m", "source")


class RunPaths(Protocol):
    """The paths of the run layout this module needs (the layout publishes the columns, so it cannot be
    imported here without a cycle)."""

    @property
    def ingest_frames(self) -> Path: ...

    @property
    def site_json(self) -> Path: ...

    def write_json(self, path: Path, doc: Any) -> object: ...


def sources_path(layout: RunPaths) -> Path:
    return layout.ingest_frames.parent / "sources.json"


def write_sources(layout: RunPaths, sources: Mapping[str, Mapping[str, Any]]) -> None:
    layout.write_json(sources_path(layout), {"frames": dict(sources)})


def _read(path: Path) -> Any:
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None


def georeference(layout: RunPaths) -> lc.Georeference | None:
    """The run's georeference from ingest/site.json, None when it has none (or the file is unreadable)."""
    doc = _read(layout.site_json)
    g = doc.get("georeference") if isinstance(doc, dict) else None
    if not isinstance(g, dict):
        return None
    try:
        return lc.Georeference(
            float(g["latitude_deg"]), float(g["longitude_deg"]), float(g["height_m"]), float(g["heading_deg"])
        )
    except (KeyError, TypeError, ValueError):
        return None


def columns(layout: RunPaths, frames: Sequence[FrameRecord]) -> dict[str, dict[str, str]] | None:
    """frame id -> the extra CSV columns; None when the run has neither sources nor a georeference."""
    doc = _read(sources_path(layout))
    sources = doc.get("frames", {}) if isinstance(doc, dict) else {}
    geo = georeference(layout)
    if not sources and geo is None:
        return None
    out: dict[str, dict[str, str]] = {}
    for f in frames:
        s = sources.get(f.frame_id, {})
        out[f.frame_id] = {**dict.fromkeys(COLUMNS, ""), "source": str(s.get("source", ""))}
    if geo is not None:
        posed = [
            f
            for f in frames
            if f.world_from_cam_refined is not None or sources.get(f.frame_id, {}).get("position_prior", True)
        ]
        if posed:
            wgs = site_to_wgs84(np.array([f.world_from_cam[:3, 3] for f in posed]), geo)
            for f, (lat, lon, h) in zip(posed, wgs):
                out[f.frame_id].update(
                    lat_deg=f"{lat:.9f}", lon_deg=f"{lon:.9f}", ellipsoid_height_m=f"{h:.4f}"
                )
    return out
