"""Export formats of the defect list, rendered in memory: csv, json, geojson (html: review/report_html.py).

What every format shows is `ExportData` (built by review.export.collect from the store and the run): each
defect's id, category, severity, note, inspector, site-frame position (m) and outward unit normal,
confidence, the frames that see it with the pixel it projects to, the best view and its JPEG crop, and with a
georeference WGS84 latitude/longitude (degrees) and ellipsoidal height (m).

- csv: one row per defect; the frames that see it in one column, "frame_id:u_px:v_px;..." (split each item
  from the right: frame ids are "<agent>/<n>"); crops as JPEGs in "<name>_crops/" beside the table, the
  column `crop_path` relative to the table. Free-text cells starting with = + - @ get a leading apostrophe so
  that spreadsheets show them as text instead of evaluating them as formulas.
- json: the full nested document with a format/version header, the site frame definition, the georeference
  and each crop as base64 JPEG.
- geojson: RFC 7946 FeatureCollection of Point features [longitude, latitude, ellipsoidal height]; no "crs"
  member (RFC 7946 is WGS84 only), so a run without a georeference is refused with a UserError.
"""

from __future__ import annotations

import base64
import csv
import io
import json
import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from aerial_common.errors import UserError
from aerial_common.logcontract import SITE_FRAME
from review import geo
from review.records import ExportData, ExportedDefect, Observation

FORMATS: tuple[str, ...] = ("csv", "geojson", "json", "html")
REVISIT = "revisit"
DEFECTS_FORMAT = "aerial-inspector defects"
DEFECTS_FORMAT_VERSION = 1
REVISIT_FORMAT = "aerial-inspector revisit"
REVISIT_FORMAT_VERSION = 1
CROP_SIZE_PX = 160
CROP_JPEG_QUALITY = 90

SUFFIXES: dict[str, str] = {
    "csv": ".csv",
    "geojson": ".geojson",
    "json": ".json",
    "html": ".html",
    REVISIT: ".json",
}
DEFAULT_NAMES: dict[str, str] = {
    "csv": "defects.csv",
    "geojson": "defects.geojson",
    "json": "defects.json",
    "html": "report.html",
    REVISIT: "revisit.json",
}
SITE_FRAME_DOC: dict[str, Any] = {
    "name": SITE_FRAME,
    "origin": "UWB anchor A1",
    "axes": "right-handed, z up; x as given by georeference.heading_deg (azimuth of +x from true north)",
    "units": "m",
    "normals": "outward unit vectors in the site frame",
    "pixels": "OpenCV: x right, y down, centre of the top-left pixel at (0, 0)",
}
WGS84_DOC: dict[str, str] = {
    "datum": "WGS84 (EPSG:4979)",
    "height": "ellipsoidal (above the WGS84 ellipsoid, not above sea level)",
    "method": "pyproj: site -> local ENU at the origin (heading) -> inverse topocentric -> geodetic",
}
_CSV_FORMULA_START = ("=", "+", "-", "@", "\t", "\r")


def _num(v: float | None, digits: int | None = None) -> str:
    if v is None or not math.isfinite(v):
        return ""
    return repr(float(v)) if digits is None else f"{v:.{digits}f}"


def _csv_text(s: str | None) -> str:
    s = s or ""
    return "'" + s if s.startswith(_CSV_FORMULA_START) else s


def frames_column(obs: Sequence[Observation]) -> str:
    """The csv "frames" cell: "frame_id:u_px:v_px;..." (pixels to 0.1 px)."""
    return ";".join(f"{o.frame_id}:{o.u_px:.1f}:{o.v_px:.1f}" for o in obs)


def parse_frames_column(cell: str) -> list[tuple[str, float, float]]:
    out = []
    for item in filter(None, cell.split(";")):
        fid, u, v = item.rsplit(":", 2)
        out.append((fid, float(u), float(v)))
    return out


CSV_COLUMNS: tuple[str, ...] = (
    "id", "category", "severity", "confidence", "x_m", "y_m", "z_m", "normal_x", "normal_y", "normal_z",
    "latitude_deg", "longitude_deg", "height_m", "note", "inspector", "source_frame_id", "source_u_px",
    "source_v_px", "created_utc", "updated_utc", "version", "n_frames", "frames", "best_frame_id",
    "best_u_px", "best_v_px", "best_distance_m", "best_angle_deg", "crop_path",
)  # fmt: skip


def render_csv(data: ExportData, crops_dir: str) -> tuple[str, dict[str, bytes]]:
    """(the table, {crop file name: JPEG}) — crop paths in the table are `crops_dir/<name>`."""
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=CSV_COLUMNS, lineterminator="\r\n")  # RFC 4180 line ends
    w.writeheader()
    crops: dict[str, bytes] = {}
    for d in data.defects:
        r = d.record
        lat, lon, h = d.wgs84 if d.wgs84 is not None else (None, None, None)
        b = d.best
        if d.crop_jpeg is not None:
            crops[d.crop_name] = d.crop_jpeg
        w.writerow(
            {
                "id": r.id,
                "category": r.category,
                "severity": r.severity,
                "confidence": r.confidence,
                **{k: _num(v) for k, v in zip(("x_m", "y_m", "z_m"), r.position_m)},
                **{k: _num(v) for k, v in zip(("normal_x", "normal_y", "normal_z"), r.normal)},
                "latitude_deg": _num(lat),
                "longitude_deg": _num(lon),
                "height_m": _num(h),
                "note": _csv_text(r.note),
                "inspector": _csv_text(r.inspector),
                "source_frame_id": _csv_text(r.source_frame_id),
                "source_u_px": _num(r.source_pixel[0]) if r.source_pixel else "",
                "source_v_px": _num(r.source_pixel[1]) if r.source_pixel else "",
                "created_utc": r.created_utc,
                "updated_utc": r.updated_utc,
                "version": r.version,
                "n_frames": len(d.observations),
                "frames": _csv_text(frames_column(d.observations)),
                "best_frame_id": _csv_text(b.frame_id) if b else "",
                "best_u_px": _num(b.u_px, 1) if b else "",
                "best_v_px": _num(b.v_px, 1) if b else "",
                "best_distance_m": _num(b.distance_m, 3) if b else "",
                "best_angle_deg": _num(b.angle_deg, 1) if b else "",
                "crop_path": f"{crops_dir}/{d.crop_name}" if d.crop_jpeg is not None else "",
            }
        )
    return buf.getvalue(), crops


def _wgs84_dict(w: tuple[float, float, float] | None) -> dict[str, float] | None:
    return None if w is None else {"latitude_deg": w[0], "longitude_deg": w[1], "height_m": w[2]}


def _header(data: ExportData) -> dict[str, Any]:
    return {
        "format": DEFECTS_FORMAT,
        "version": DEFECTS_FORMAT_VERSION,
        "generated_utc": data.generated_utc,
        "run": {
            "name": data.run_name,
            "created_utc": data.run_created_utc,
            "mission": data.mission,
            "mission_start_utc": data.mission_start_utc,
        },
        "frame": {**SITE_FRAME_DOC, **data.site},
        "georeference": geo.georeference_to_dict(data.georeference),
        "wgs84": WGS84_DOC if data.georeference is not None else None,
    }


def defect_dict(d: ExportedDefect, *, with_crop: bool) -> dict[str, Any]:
    doc = d.record.to_dict()
    doc["observations"] = [o.to_dict() for o in d.observations]
    doc["best_view"] = d.best.to_dict() if d.best else None
    doc["wgs84"] = _wgs84_dict(d.wgs84)
    if with_crop:
        doc["crop"] = (
            None
            if d.crop_jpeg is None or d.best is None
            else {
                "frame_id": d.best.frame_id,
                "u_px": d.best.u_px,
                "v_px": d.best.v_px,
                "size_px": CROP_SIZE_PX,
                "media_type": "image/jpeg",
                "data_base64": base64.b64encode(d.crop_jpeg).decode("ascii"),
            }
        )
    return doc


def _plain(x: Any) -> Any:
    """JSON-safe copy: numpy values to plain ones, tuples to lists, non-finite floats to null."""
    if isinstance(x, dict):
        return {str(k): _plain(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_plain(v) for v in x]
    if isinstance(x, np.ndarray):
        return _plain(x.tolist())
    if isinstance(x, np.generic):
        return _plain(x.item())
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def dumps(doc: Any) -> str:
    return json.dumps(_plain(doc), indent=2, allow_nan=False, ensure_ascii=False) + "\n"


def render_json(data: ExportData) -> str:
    doc = _header(data)
    doc["warnings"] = list(data.warnings)
    doc["defects"] = [defect_dict(d, with_crop=True) for d in data.defects]
    return dumps(doc)


def no_georeference_error() -> UserError:
    return UserError(
        "GeoJSON is WGS84 (RFC 7946): this run has no georeference; add [georeference] (latitude_deg, "
        "longitude_deg, height_m, heading_deg of the site origin) to the config, or export csv/json/html"
    )


def render_geojson(data: ExportData) -> str:
    """RFC 7946 FeatureCollection: Point [lon, lat, ellipsoidal h]; properties carry the rest."""
    if data.georeference is None:
        raise no_georeference_error()
    features = []
    for d in data.defects:
        assert d.wgs84 is not None
        r = d.record
        lat, lon, h = d.wgs84
        features.append(
            {
                "type": "Feature",
                "id": r.id,
                "geometry": {"type": "Point", "coordinates": [lon, lat, h]},
                "properties": {
                    "id": r.id,
                    "category": r.category,
                    "severity": r.severity,
                    "confidence": r.confidence,
                    "note": r.note,
                    "inspector": r.inspector,
                    "site_position_m": list(r.position_m),
                    "normal": list(r.normal),
                    "source_frame_id": r.source_frame_id,
                    "created_utc": r.created_utc,
                    "updated_utc": r.updated_utc,
                    "frames": [
                        {"frame_id": o.frame_id, "u_px": o.u_px, "v_px": o.v_px} for o in d.observations
                    ],
                    "best_view": d.best.to_dict() if d.best else None,
                },
            }
        )
    doc = {
        "type": "FeatureCollection",
        # A foreign member (RFC 7946 §6.1): what the file is and how the site frame maps to WGS84.
        "aerial_inspector": {k: v for k, v in _header(data).items() if k != "wgs84"},
        "features": features,
    }
    return dumps(doc)


def render(data: ExportData, fmt: str, crops_dir: str = "defects_crops") -> tuple[bytes, dict[str, bytes]]:
    """(main file bytes, extra files for csv) of one format."""
    if fmt == "csv":
        text, crops = render_csv(data, crops_dir)
        return text.encode("utf-8"), crops
    if fmt == "json":
        return render_json(data).encode("utf-8"), {}
    if fmt == "geojson":
        return render_geojson(data).encode("utf-8"), {}
    if fmt == "html":
        from review.report_html import render_report

        return render_report(data).encode("utf-8"), {}
    raise UserError(f"unknown export format {fmt!r} (formats: {', '.join(FORMATS)})")
