"""Defect exports (csv, json, geojson, html) and revisit waypoints, written under RunLayout.exports_dir.

One library entry point for `recon export` and the viewer's export button: `export_defects` writes a file,
`export_bytes` returns a download. Each defect carries id, category, severity, note, inspector, site-frame
position (m) and outward unit normal, confidence, the frames that see it with the pixel it projects to
(review.visibility over every frame of the run), the best view and a JPEG crop of it; with a georeference
(the log's, from ingest/site.json, or one passed in from a config) also WGS84 latitude/longitude (degrees)
and ellipsoidal height (m) through review.geo (pyproj).

Formats
- csv: one row per defect; the frames that see it in one column, "frame_id:u_px:v_px;..." (split each item
  from the right: frame ids are "<agent>/<n>"); crops as JPEGs in "<name>_crops/" beside the table, the
  column `crop_path` relative to the table. Free-text cells starting with = + - @ get a leading apostrophe so
  that spreadsheets show them as text instead of evaluating them as formulas.
- json: the full nested document with a format/version header, the site frame definition, the georeference
  and each crop as base64 JPEG.
- geojson: RFC 7946 FeatureCollection of Point features [longitude, latitude, ellipsoidal height]; no "crs"
  member (RFC 7946 is WGS84 only), so a run without a georeference is refused with a UserError.
- html: a self-contained printable report (review/report_html.py).

Safety: a caller-chosen file name must be a plain name (letters, digits, ".", "_", "-"; no folder, no leading
dot, no "..") and the path must stay inside exports_dir, which must be a real folder of the run (not a
symbolic link elsewhere). Every file is written under a temporary name and renamed into place.
"""

from __future__ import annotations

import base64
import csv
import io
import json
import math
import re
import shutil
import tempfile
import zipfile
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from aerial_common.config import spec
from aerial_common.errors import InputFileError, UserError
from aerial_common.logcontract import SITE_FRAME, Georeference
from recon.frames import UMASK, FrameRecord, atomic_write_bytes, atomic_write_text, replace_dir
from recon.layout import RunLayout
from review import geo
from review.records import DefectRecord, Observation
from review.revisit import DefectTarget, RevisitConfig, StructureModel, plan_revisit

if TYPE_CHECKING:
    from review.surface import Surface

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

_SAFE_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,119}")
_CSV_FORMULA_START = ("=", "+", "-", "@", "\t", "\r")


@dataclass(frozen=True)
class ExportConfig:
    """`recon export` settings (a config section for the CLI): a georeference for runs whose log has none
    (or to correct it) and how revisit waypoints are placed."""

    georeference: geo.GeoreferenceConfig | None = spec(
        None, doc="WGS84 of the site origin + heading of +x; overrides the log's"
    )
    revisit: RevisitConfig = spec(default_factory=RevisitConfig, doc="revisit waypoint placement and checks")

    def georef(self) -> Georeference | None:
        return None if self.georeference is None else self.georeference.to_georeference()


# --------------------------------------------------------------------------- what every format shows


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


def _read_store(layout: RunLayout) -> list[DefectRecord]:
    if not layout.defects_db.exists():
        return []  # nobody has marked anything yet: do not create a database just to read it
    from review.store import DefectStore

    with DefectStore(layout.defects_db) as store:
        return store.list()


def encode_jpeg(image: np.ndarray, quality: int = CROP_JPEG_QUALITY) -> bytes:
    """An RGB (H, W, 3) or grey (H, W) uint8 image as JPEG bytes."""
    from PIL import Image

    a = np.asarray(image)
    if a.dtype != np.uint8:
        a = np.clip(a, 0, 255).astype(np.uint8)
    if a.ndim == 3 and a.shape[2] == 4:
        a = a[:, :, :3]
    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(a)).save(buf, format="JPEG", quality=quality)
    return buf.getvalue()


@dataclass(frozen=True)
class Loaded:
    """What the viewer already holds, so its export button does not read the run again (any may be None)."""

    frames: Sequence[FrameRecord] | None = None
    surface: Surface | None = None


def _views(
    layout: RunLayout,
    records: Sequence[DefectRecord],
    with_crops: bool,
    warn: Callable[[str], None],
    loaded: Loaded | None = None,
) -> list[tuple[tuple[Observation, ...], Observation | None, bytes | None]]:
    if not records:
        return []
    from review import visibility
    from review.surface import Surface

    loaded = loaded or Loaded()
    frames = loaded.frames
    if frames is None:
        try:
            frames = layout.load_frames()
        except InputFileError as exc:
            warn(f"no frames to show the defects in: {exc}")
            return [((), None, None) for _ in records]
    surface = loaded.surface
    if surface is None:
        try:
            surface = Surface.from_run(layout)
        except UserError as exc:
            warn(f"no surface to test visibility against: {exc}")
            return [((), None, None) for _ in records]
    by_id = {f.frame_id: f for f in frames}
    out = []
    for rec in records:
        obs = tuple(visibility.observations(np.array(rec.position_m), np.array(rec.normal), frames, surface))
        best = visibility.best_view(list(obs), by_id)
        jpeg = None
        if with_crops and best is not None:
            try:
                img = visibility.crop(layout, by_id[best.frame_id], best.u_px, best.v_px, CROP_SIZE_PX)
                jpeg = encode_jpeg(img)
            except (UserError, OSError, ValueError) as exc:
                warn(f"defect {rec.id}: no crop from frame {best.frame_id} ({exc})")
        out.append((obs, best, jpeg))
    return out


def check_run(layout: RunLayout) -> None:
    """InputFileError unless `layout.root` is a recon run (so that a mistyped path creates nothing)."""
    layout.read_manifest()


def collect(
    layout: RunLayout,
    georef: Georeference | None = None,
    *,
    with_crops: bool = True,
    loaded: Loaded | None = None,
) -> ExportData:
    """Everything an export shows, read from the run: the store, the frames, the surface, site.json."""
    check_run(layout)
    warnings: list[str] = []
    site = layout.read_json(layout.site_json) if layout.site_json.is_file() else {}
    if not isinstance(site, dict):
        site = {}
    georef = geo.run_georeference(layout, georef)
    records = _read_store(layout)
    views = _views(layout, records, with_crops, warnings.append, loaded)
    wgs = (
        geo.site_to_wgs84(np.array([r.position_m for r in records]), georef)
        if georef is not None and records
        else None
    )
    defects = tuple(
        ExportedDefect(
            record=rec,
            observations=obs,
            best=best,
            crop_jpeg=jpeg,
            wgs84=None if wgs is None else (float(wgs[i, 0]), float(wgs[i, 1]), float(wgs[i, 2])),
        )
        for i, (rec, (obs, best, jpeg)) in enumerate(zip(records, views, strict=True))
    )
    created = None
    if layout.manifest.is_file():
        try:
            created = layout.read_manifest().get("created_utc")
        except InputFileError:
            created = None
    return ExportData(
        run_name=layout.root.resolve().name,
        run_created_utc=created,
        mission=site.get("mission"),
        mission_start_utc=site.get("start_time_utc"),
        generated_utc=datetime.now(UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
        site={k: site[k] for k in ("anchors_m", "anchor_names") if k in site},
        georeference=georef,
        defects=defects,
        warnings=tuple(warnings),
    )


# --------------------------------------------------------------------------- renderers (bytes in memory)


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


def _dumps(doc: Any) -> str:
    return json.dumps(_plain(doc), indent=2, allow_nan=False, ensure_ascii=False) + "\n"


def render_json(data: ExportData) -> str:
    doc = _header(data)
    doc["warnings"] = list(data.warnings)
    doc["defects"] = [defect_dict(d, with_crop=True) for d in data.defects]
    return _dumps(doc)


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
    return _dumps(doc)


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


# --------------------------------------------------------------------------- paths


def export_path(layout: RunLayout, name: str) -> Path:
    """`exports_dir / name` after checking that `name` is a plain file name and that the result stays in the
    run's own exports folder (created when missing). UserError otherwise."""
    if not isinstance(name, str) or not _SAFE_NAME.fullmatch(name) or ".." in name:
        raise UserError(
            f"export file name {name!r}: use a plain file name of letters, digits, '.', '_' and '-' "
            "(no folders, no leading dot, no '..')"
        )
    exports = layout.exports_dir
    if exports.is_symlink():
        raise UserError(f"{exports}: is a symbolic link; exports must stay inside the run directory")
    try:
        exports.mkdir(parents=True, exist_ok=True)
    except (FileExistsError, NotADirectoryError):
        raise UserError(f"{exports}: exists and is not a folder") from None
    real = exports.resolve()
    if real != layout.root.resolve() / exports.name or not real.is_dir():
        raise UserError(f"{exports}: resolves to {real}, outside the run directory")
    target = real / name
    if target.is_symlink() or target.resolve().parent != real:
        raise UserError(f"{target}: is a symbolic link; exports must stay inside {exports}")
    if target.exists() and not target.is_file():
        raise UserError(f"{target}: exists and is not a file")
    return target


def _out_name(fmt: str, out_name: str | None) -> str:
    if out_name is None:
        return DEFAULT_NAMES[fmt]
    suffix = SUFFIXES[fmt]
    return out_name if out_name.lower().endswith(suffix) else out_name + suffix


def _check_format(fmt: str, allowed: Sequence[str]) -> None:
    if fmt not in allowed:
        raise UserError(f"unknown export format {fmt!r} (formats: {', '.join(allowed)})")


def _crops_dir_name(table_name: str) -> str:
    return f"{Path(table_name).stem}_crops"


# --------------------------------------------------------------------------- public entry points


def export_defects(
    layout: RunLayout,
    fmt: str,
    out_name: str | None = None,
    *,
    georef: Georeference | None = None,
    loaded: Loaded | None = None,
) -> Path:
    """Write the run's defects as `fmt` (one of FORMATS) to `exports_dir/out_name` (default DEFAULT_NAMES;
    the format's suffix is added when missing) and return the path. `georef` overrides the log's.

    Raises UserError on an unknown format, a file name that would leave exports_dir, or geojson without a
    georeference; InputFileError on an unreadable run file."""
    _check_format(fmt, FORMATS)
    check_run(layout)
    name = _out_name(fmt, out_name)
    target = export_path(layout, name)  # validate before the (slow) collection
    data = collect(layout, georef, with_crops=fmt != "geojson", loaded=loaded)
    crops_dir = _crops_dir_name(name)
    main, extra = render(data, fmt, crops_dir)
    if fmt == "csv":
        final = export_path(layout, crops_dir)
        tmp = Path(tempfile.mkdtemp(prefix=f".{crops_dir}.", dir=target.parent))
        tmp.chmod(0o777 & ~UMASK)  # mkdtemp makes it private; a shared report's crops must stay readable
        try:
            for fname, blob in extra.items():
                (tmp / fname).write_bytes(blob)
            replace_dir(tmp, final)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
    atomic_write_bytes(target, main)
    return target


def _safe_stem(s: str) -> str:
    s = re.sub(r"[^A-Za-z0-9._-]+", "_", s).strip("._-")
    return s or "run"


def export_bytes(
    layout: RunLayout, fmt: str, *, georef: Georeference | None = None, loaded: Loaded | None = None
) -> tuple[str, bytes]:
    """(download file name, content) for the viewer's export button; nothing is written. `fmt` is one of
    FORMATS or "revisit"; csv comes as a zip of the table and its crops folder."""
    _check_format(fmt, (*FORMATS, REVISIT))
    stem = _safe_stem(layout.root.resolve().name)
    if fmt == REVISIT:
        doc = revisit_document(layout, georef=georef, loaded=loaded)
        return f"{stem}-revisit.json", _dumps(doc).encode("utf-8")
    data = collect(layout, georef, with_crops=fmt != "geojson", loaded=loaded)
    if fmt == "csv":
        table = f"{stem}-defects.csv"
        crops_dir = _crops_dir_name(table)
        main, extra = render(data, fmt, crops_dir)
        buf = io.BytesIO()
        with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_DEFLATED) as z:
            z.writestr(table, main)
            for fname, blob in extra.items():
                z.writestr(f"{crops_dir}/{fname}", blob)
        return f"{stem}-defects-csv.zip", buf.getvalue()
    main, _ = render(data, fmt)
    names = {"json": "defects.json", "geojson": "defects.geojson", "html": "report.html"}
    return f"{stem}-{names[fmt]}", main


# --------------------------------------------------------------------------- revisit


def revisit_document(
    layout: RunLayout,
    standoff_m: float | None = None,
    *,
    georef: Georeference | None = None,
    cfg: RevisitConfig | None = None,
    loaded: Loaded | None = None,
) -> dict[str, Any]:
    """The revisit waypoint document (format in REVIEW_INTERFACES.md) of the run's defects."""
    check_run(layout)
    cfg = cfg or RevisitConfig()
    if standoff_m is not None and not (math.isfinite(standoff_m) and standoff_m > 0.0):
        raise UserError(f"standoff {standoff_m} m: must be a positive distance")
    georef = geo.run_georeference(layout, georef)
    records = _read_store(layout)
    warnings: list[str] = []
    views = _views(layout, records, False, warnings.append, loaded)
    targets = [
        DefectTarget(
            r.id, r.position_m, r.normal, tuple(o.distance_m for o in obs), tuple(o.angle_deg for o in obs)
        )
        for r, (obs, _, _) in zip(records, views, strict=True)
    ]
    structure = StructureModel.from_ply(layout.structure_ply) if records else None
    plan = plan_revisit(targets, structure, cfg, standoff_m)
    wps = []
    lla = (
        geo.site_to_wgs84(np.array([w.position_m for w in plan.waypoints]), georef)
        if georef is not None and plan.waypoints
        else None
    )
    for k, w in enumerate(plan.waypoints):
        d = w.to_dict()
        if lla is not None and georef is not None:
            d["latitude_deg"], d["longitude_deg"], d["height_m"] = (float(c) for c in lla[k])
            d["yaw_azimuth_deg"] = geo.site_yaw_to_azimuth_deg(w.yaw_rad, georef)
        wps.append(d)
    return {
        "format": REVISIT_FORMAT,
        "version": REVISIT_FORMAT_VERSION,
        "generated_utc": datetime.now(UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
        "run": layout.root.resolve().name,
        "frame": SITE_FRAME,
        "standoff_m": standoff_m,
        "standoff_rule": "given, else the median camera distance of the nearest views of the defect (those "
        f"within 1.25x the closest of the frames that saw it within {cfg.head_on_deg:g} deg of its normal, "
        f"or of all frames when none did), else {cfg.default_standoff_m:g} m",
        "georeference": geo.georeference_to_dict(georef),
        "yaw": "rad about +z from site +x, the camera facing look_at_m; yaw_azimuth_deg: compass bearing",
        "order": "greedy nearest neighbour from the first defect, then 2-opt; cost: straight-line length, "
        "legs through the structure charged pi/2 x",
        "tour_length_m": plan.tour_length_m,
        "input_order_length_m": plan.input_length_m,
        "tour_cost_m": plan.tour_cost_m,
        "input_order_cost_m": plan.input_cost_m,
        "safety_checked": plan.checked,
        "min_clearance_m": cfg.min_clearance_m,
        "min_height_m": cfg.min_height_m,
        "warnings": [*warnings, *plan.warnings],
        "waypoints": wps,
    }


def export_revisit(
    layout: RunLayout,
    out_name: str | None = None,
    standoff_m: float | None = None,
    *,
    georef: Georeference | None = None,
    cfg: RevisitConfig | None = None,
    loaded: Loaded | None = None,
) -> Path:
    """Write the revisit waypoints to `exports_dir/out_name` (default revisit.json) and return the path."""
    check_run(layout)
    target = export_path(layout, _out_name(REVISIT, out_name))
    doc = revisit_document(layout, standoff_m, georef=georef, cfg=cfg, loaded=loaded)
    atomic_write_text(target, _dumps(doc))
    return target
