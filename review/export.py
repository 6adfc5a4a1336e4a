"""Defect exports (csv, json, geojson, html) and revisit waypoints, written under RunLayout.exports_dir.

One library entry point for `review export` and the viewer's export button: `export_defects` writes a file,
`export_bytes` returns a download. Each defect carries id, category, severity, note, inspector, site-frame
position (m) and outward unit normal, confidence, the frames that see it with the pixel it projects to
(review.visibility over every frame of the run), the best view and a JPEG crop of it; with a georeference
(the log's, from ingest/site.json, or one passed in from a config) also WGS84 latitude/longitude (degrees)
and ellipsoidal height (m) through review.geo (pyproj).

The formats themselves (csv with a crops folder, json, geojson) are rendered by review/formats.py, the html
report by review/report_html.py.

Safety: a caller-chosen file name must be a plain name (letters, digits, ".", "_", "-"; no folder, no leading
dot, no "..") and the path must stay inside exports_dir, which must be a real folder of the run (not a
symbolic link elsewhere). Every file is written under a temporary name and renamed into place.
"""

from __future__ import annotations

import io
import math
import re
import shutil
import tempfile
import zipfile
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from aerial_common.config import spec
from aerial_common.errors import InputFileError, UserError
from aerial_common.logcontract import SITE_FRAME, Georeference
from aerial_common.run.atomic import UMASK, atomic_write_bytes, atomic_write_text, replace_dir
from aerial_common.run.frames import FrameRecord
from aerial_common.run.layout import RunLayout
from review import geo
from review.formats import (
    CROP_JPEG_QUALITY,
    CROP_SIZE_PX,
    DEFAULT_NAMES,
    FORMATS,
    REVISIT,
    REVISIT_FORMAT,
    REVISIT_FORMAT_VERSION,
    SUFFIXES,
    dumps,
    render,
)
from review.records import DefectRecord, ExportData, ExportedDefect, Observation
from review.revisit import DefectTarget, RevisitConfig, StructureModel, plan_revisit

if TYPE_CHECKING:
    from review.surface import Surface

_SAFE_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,119}")


@dataclass(frozen=True)
class ExportConfig:
    """`review export` settings (a config section for the CLI): a georeference for runs whose log has none
    (or to correct it) and how revisit waypoints are placed."""

    georeference: geo.GeoreferenceConfig | None = spec(
        None, doc="WGS84 of the site origin + heading of +x; overrides the log's"
    )
    revisit: RevisitConfig = spec(default_factory=RevisitConfig, doc="revisit waypoint placement and checks")

    def georef(self) -> Georeference | None:
        return None if self.georeference is None else self.georeference.to_georeference()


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
        return f"{stem}-revisit.json", dumps(doc).encode("utf-8")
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
    atomic_write_text(target, dumps(doc))
    return target
