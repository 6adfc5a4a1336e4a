"""Photo folders as input: a folder of geotagged drone photos (or a list of image files) read like a log.

Per photo, through Pillow (`Image.getexif()` for EXIF, `Image.getxmp()` with defusedxml for XMP):
- EXIF GPS latitude, longitude and altitude, and the capture time (DateTimeOriginal + SubSecTimeOriginal);
- the camera: make, model, serial, lens, focal length; the focal in pixels from FocalPlaneXResolution
  (pixels per unit of the sensor plane), else from FocalLengthIn35mmFilm (the 35 mm equivalent is defined
  over the frame diagonal, 43.27 mm), else unknown (SfM self-calibrates);
- DJI's XMP (drone-dji namespace) when present: gimbal yaw / pitch / roll, flight yaw / pitch / roll,
  RelativeAltitude, RtkFlag and RtkStdLon / RtkStdLat / RtkStdHgt.

Priors. The site frame is local ENU (x east, y north, z up, heading 90°) at the first usable GPS fix, through
aerial_common.geodesy (PROJ); that origin is the run's georeference (ingest/site.json), so WGS84 exports and
GeoJSON work as for a simulated log. The camera-centre σ is the photo's RTK standard deviations when its
RtkFlag says fixed or float, else the configured consumer-GPS σ (looser vertically); SfM's robust (Cauchy)
prior loss keeps a wrong fix from pulling the image model apart. The heights are the EXIF GPS altitude as
the camera wrote it (DJI writes it above the ellipsoid or above the sea level depending on the model): a
constant offset moves the whole model and nothing else.

The gimbal angles (DJI: degrees, NED, yaw-pitch-roll of a frame whose x is the optical axis) give the
prior's rotation; they are not verified against the images, so SfM uses the positions only (the ingest
report says `rotation_priors: "gimbal, unverified"`). Without gimbal angles the rotation is a nadir view.

Bad input: a photo without GPS in a geotagged set is kept without a position prior (its prior centre is the
nearest-in-time fix with a 10 km σ, so SfM places it from the images alone) and counted; a fix at (0, 0) or
farther than `max_fix_distance_m` from the median of the set is rejected, named, and the photo kept the same
way; a photo that does not decode is skipped and counted; a folder without images is an error. Each camera
(make, model, serial, lens, focal length, image size) is one agent, so one COLMAP camera; one camera with
several image sizes is said once.
"""

from __future__ import annotations

import math
import re
import shutil
from collections import Counter, defaultdict
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from PIL import ExifTags, Image, UnidentifiedImageError
from scipy.spatial.transform import Rotation

from aerial_common import logcontract as lc
from aerial_common.config import spec
from aerial_common.errors import InputFileError
from aerial_common.geodesy import wgs84_to_site
from aerial_common.run.frames import FrameRecord
from aerial_common.run.layout import InputLog, RunLayout

F64 = NDArray[np.float64]
IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".tif", ".tiff")
NO_PRIOR_SIGMA_M = 10_000.0  # the σ of a photo without a usable fix: no pull on SfM
_DIAGONAL_35MM = math.hypot(36.0, 24.0)
# DJI RtkFlag: 0 none, 16 single point, 34 float, 50 fixed; float and fixed carry meaningful std devs.
_RTK_FLAGS_WITH_SIGMA = (34, 50)
# FocalPlaneResolutionUnit -> millimetres per unit (EXIF: 2 inch, 3 cm, 4 mm, 5 µm).
_UNIT_MM = {2: 25.4, 3: 10.0, 4: 1.0, 5: 0.001}
# DJI gimbal frame (x optical axis, y right, z down) -> OpenCV camera (x right, y down, z forward).
_GIMBAL_FROM_CAM = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
_ENU_FROM_NED = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])


@dataclass(frozen=True)
class PhotoConfig:
    gps_sigma_horizontal_m: float = spec(3.0, lo=0.001, hi=1000.0, doc="consumer-GPS σ east/north (m)")
    gps_sigma_vertical_m: float = spec(6.0, lo=0.001, hi=1000.0, doc="consumer-GPS σ up (m)")
    rtk_sigma_floor_m: float = spec(0.01, lo=0.0, hi=10.0, doc="smallest RTK σ accepted (m)")
    max_fix_distance_m: float = spec(
        2000.0, lo=1.0, hi=1e6, doc="a fix farther than this from the median of the set is rejected"
    )
    verify_images: bool = spec(True, doc="decode each photo (reduced scale) to skip corrupt ones")
    use_gps: bool = spec(True, doc="false: ignore the GPS tags (SfM without priors, not georeferenced)")


@dataclass
class PhotoMeta:
    """What one photo says about itself (None: not in the file)."""

    path: Path
    width: int
    height: int
    make: str = ""
    model: str = ""
    serial: str = ""
    lens: str = ""
    focal_mm: float | None = None
    focal_px: float | None = None
    time: datetime | None = None
    lat_deg: float | None = None
    lon_deg: float | None = None
    alt_m: float | None = None
    gimbal_ypr_deg: tuple[float, float, float] | None = None
    flight_ypr_deg: tuple[float, float, float] | None = None
    relative_altitude_m: float | None = None
    rtk_flag: int | None = None
    rtk_std_m: tuple[float, float, float] | None = None  # east (lon), north (lat), up

    @property
    def has_gps(self) -> bool:
        return self.lat_deg is not None and self.lon_deg is not None

    def camera_key(self) -> tuple[Any, ...]:
        return (self.make, self.model, self.serial, self.lens, self.focal_mm, self.width, self.height)


# --------------------------------------------------------------------------- which inputs are photos


def is_photo_input(paths: Sequence[Path]) -> bool:
    """A folder holding images (and no rosbag2 metadata), or image files only."""
    paths = [Path(p) for p in paths]
    if not paths:
        return False
    if all(p.suffix.lower() in IMAGE_SUFFIXES for p in paths):
        return True
    if len(paths) == 1 and paths[0].is_dir() and not (paths[0] / "metadata.yaml").exists():
        return not any(p.suffix in (".db3", ".mcap") for p in paths[0].iterdir())
    return False


def list_photos(paths: Sequence[Path]) -> list[Path]:
    """The image files: those given, or every image under the folder (sorted by path)."""
    paths = [Path(p) for p in paths]
    if len(paths) == 1 and paths[0].is_dir():
        folder = paths[0]
        found = sorted(p for p in folder.rglob("*") if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES)
        if not found:
            raise InputFileError(f"{folder}: no images ({', '.join(IMAGE_SUFFIXES)}) in the folder")
        return found
    for p in paths:
        if not p.is_file():
            raise InputFileError(f"{p}: no such file")
    dup = [p for p, n in Counter(p.resolve() for p in paths).items() if n > 1]
    if dup:
        raise InputFileError(f"{dup[0]}: given twice")
    return paths


def describe_photos(paths: Sequence[Path]) -> list[InputLog]:
    """The run's inputs: one entry per photo (path, size, a content fingerprint)."""
    import hashlib

    out = []
    for p in list_photos(paths):
        st = p.stat()
        h = hashlib.sha256(p.read_bytes()).hexdigest()
        out.append(InputLog(str(p.resolve()), st.st_size, f"file-sha256:{h}"))
    return out


# --------------------------------------------------------------------------- reading one photo


def _ratio(v: Any) -> float | None:
    try:
        f = float(v)
    except (TypeError, ValueError, ZeroDivisionError):
        return None
    return f if math.isfinite(f) else None


def _dms(v: Any, ref: Any, negative: str) -> float | None:
    try:
        d, m, s = (float(x) for x in v)
    except (TypeError, ValueError, ZeroDivisionError):
        return None
    deg = d + m / 60.0 + s / 3600.0
    ref = ref.decode() if isinstance(ref, bytes) else str(ref or "")
    return -deg if ref.strip().upper() == negative else deg


def _text(v: Any) -> str:
    if isinstance(v, bytes):
        v = v.decode(errors="replace")
    return str(v or "").strip().strip("\x00").strip()


def _time(exif_ifd: Mapping[int, Any], ifd0: Mapping[int, Any]) -> datetime | None:
    raw = _text(exif_ifd.get(ExifTags.Base.DateTimeOriginal) or ifd0.get(ExifTags.Base.DateTime))
    try:
        t = datetime.strptime(raw, "%Y:%m:%d %H:%M:%S")
    except ValueError:
        return None
    sub = _text(exif_ifd.get(ExifTags.Base.SubsecTimeOriginal))
    if sub.isdigit():
        t = t.replace(microsecond=int((sub + "000000")[:6]))
    return t


def _xmp_values(xmp: Any) -> dict[str, str]:
    """Every scalar attribute / element of Pillow's XMP dict by local name (namespaces dropped)."""
    out: dict[str, str] = {}

    def walk(x: Any) -> None:
        if isinstance(x, dict):
            for k, v in x.items():
                if isinstance(v, dict | list):
                    walk(v)
                else:
                    out.setdefault(str(k).split("}")[-1].split(":")[-1], str(v))
        elif isinstance(x, list):
            for v in x:
                walk(v)

    walk(xmp)
    return out


def _num(values: Mapping[str, str], name: str) -> float | None:
    return _ratio(values.get(name, "").strip().lstrip("+")) if name in values else None


def read_photo(path: Path, verify: bool = True) -> PhotoMeta:
    """The photo's metadata; ValueError when the image does not open or decode."""
    try:
        with Image.open(path) as im:
            width, height = im.size
            exif = im.getexif()
            try:
                xmp = im.getxmp() if hasattr(im, "getxmp") else {}
            except Exception:  # malformed XMP costs the XMP tags only
                xmp = {}
            if verify:
                im.draft("RGB", (max(1, width // 8), max(1, height // 8)))
                im.load()
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError) as exc:
        raise ValueError(f"does not decode ({type(exc).__name__}: {exc})") from None
    ifd0 = dict(exif)
    sub = dict(exif.get_ifd(ExifTags.IFD.Exif))
    gps = dict(exif.get_ifd(ExifTags.IFD.GPSInfo))
    meta = PhotoMeta(path, width, height)
    meta.make = _text(ifd0.get(ExifTags.Base.Make))
    meta.model = _text(ifd0.get(ExifTags.Base.Model))
    meta.serial = _text(sub.get(ExifTags.Base.BodySerialNumber))
    meta.lens = _text(sub.get(ExifTags.Base.LensModel))
    meta.focal_mm = _ratio(sub.get(ExifTags.Base.FocalLength))
    meta.time = _time(sub, ifd0)
    meta.focal_px = _focal_px(meta, sub)
    if gps:
        meta.lat_deg = _dms(gps.get(ExifTags.GPS.GPSLatitude), gps.get(ExifTags.GPS.GPSLatitudeRef), "S")
        meta.lon_deg = _dms(gps.get(ExifTags.GPS.GPSLongitude), gps.get(ExifTags.GPS.GPSLongitudeRef), "W")
        alt = _ratio(gps.get(ExifTags.GPS.GPSAltitude))
        if alt is not None and gps.get(ExifTags.GPS.GPSAltitudeRef) in (1, b"\x01"):
            alt = -alt  # below the reference
        meta.alt_m = alt
    x = _xmp_values(xmp)
    ypr = [_num(x, f"Gimbal{a}Degree") for a in ("Yaw", "Pitch", "Roll")]
    if all(v is not None for v in ypr):
        meta.gimbal_ypr_deg = (ypr[0], ypr[1], ypr[2])  # type: ignore[assignment]
    fpr = [_num(x, f"Flight{a}Degree") for a in ("Yaw", "Pitch", "Roll")]
    if all(v is not None for v in fpr):
        meta.flight_ypr_deg = (fpr[0], fpr[1], fpr[2])  # type: ignore[assignment]
    meta.relative_altitude_m = _num(x, "RelativeAltitude")
    flag = _num(x, "RtkFlag")
    meta.rtk_flag = None if flag is None else int(flag)
    std = [_num(x, f"RtkStd{a}") for a in ("Lon", "Lat", "Hgt")]
    if all(v is not None and v > 0 for v in std):
        meta.rtk_std_m = (std[0], std[1], std[2])  # type: ignore[assignment]
    return meta


def _focal_px(meta: PhotoMeta, sub: Mapping[int, Any]) -> float | None:
    """Focal length in pixels: from the sensor-plane resolution, else the 35 mm equivalent, else None."""
    f = meta.focal_mm
    res = _ratio(sub.get(ExifTags.Base.FocalPlaneXResolution))
    unit = _UNIT_MM.get(int(sub.get(ExifTags.Base.FocalPlaneResolutionUnit, 2) or 2))
    if f and res and unit and f > 0 and res > 0:
        return f * res / unit
    f35 = _ratio(sub.get(ExifTags.Base.FocalLengthIn35mmFilm))
    if f35 and f35 > 0:
        return f35 / _DIAGONAL_35MM * math.hypot(meta.width, meta.height)
    return None


def world_from_cam_gimbal(yaw_deg: float, pitch_deg: float, roll_deg: float) -> F64:
    """3x3 rotation, ENU site frame <- OpenCV camera, of DJI gimbal angles (NED yaw-pitch-roll, degrees;
    pitch -90 looks straight down)."""
    ned_from_gimbal = Rotation.from_euler("ZYX", [yaw_deg, pitch_deg, roll_deg], degrees=True).as_matrix()
    return _ENU_FROM_NED @ ned_from_gimbal @ _GIMBAL_FROM_CAM


def gimbal_angles(world_from_cam: F64) -> tuple[float, float, float]:
    """DJI gimbal yaw, pitch, roll (degrees) of an ENU <- OpenCV camera rotation: the inverse of
    `world_from_cam_gimbal` (for writing simulated photos)."""
    ned_from_gimbal = _ENU_FROM_NED.T @ np.asarray(world_from_cam) @ _GIMBAL_FROM_CAM.T
    y, p, r = Rotation.from_matrix(ned_from_gimbal).as_euler("ZYX", degrees=True)
    return float(y), float(p), float(r)


# --------------------------------------------------------------------------- the stage


@dataclass
class PhotoIngest:
    frames: list[FrameRecord]
    has_priors: bool
    report: dict[str, Any]
    warnings: list[str] = field(default_factory=list)
    sources: dict[str, dict[str, Any]] = field(default_factory=dict)  # frame id -> original file, prior
    site: dict[str, Any] | None = None  # ingest/site.json (with the georeference) when geotagged


def _slug(text: str) -> str:
    s = re.sub(r"[^a-z0-9_]+", "_", text.lower()).strip("_") or "camera"
    return ("cam_" + s if not s[0].isalpha() else s)[:32]


def _camera_names(metas: Sequence[PhotoMeta]) -> dict[tuple[Any, ...], str]:
    keys = list(dict.fromkeys(m.camera_key() for m in metas))
    base = {k: _slug(f"{k[0]}_{k[1]}" if (k[0] or k[1]) else "camera") for k in keys}
    count = Counter(base.values())
    seen: dict[str, int] = defaultdict(int)
    out = {}
    for k in keys:
        name = base[k]
        if count[name] > 1:
            seen[name] += 1
            name = f"{name[:28]}_{seen[name]}"
        out[k] = name
    return out


def _bad_fixes(metas: Sequence[PhotoMeta], cfg: PhotoConfig) -> dict[Path, str]:
    """Photos whose fix is rejected, and why: (0, 0), or far from the median of the set."""
    bad: dict[Path, str] = {}
    fixes = [m for m in metas if m.has_gps]
    for m in fixes:
        if abs(m.lat_deg or 0.0) < 1e-9 and abs(m.lon_deg or 0.0) < 1e-9:
            bad[m.path] = "GPS fix at (0, 0)"
    good = [m for m in fixes if m.path not in bad]
    if good:
        lat = float(np.median([m.lat_deg for m in good]))
        lon = float(np.median([m.lon_deg for m in good]))
        ref = lc.Georeference(lat, lon, 0.0, 90.0)
        en = wgs84_to_site([[m.lat_deg, m.lon_deg, 0.0] for m in good], ref)[:, :2]
        for m, d in zip(good, np.linalg.norm(en, axis=1)):
            if d > cfg.max_fix_distance_m:
                bad[m.path] = f"GPS fix {d / 1000.0:.1f} km from the median of the set"
    return bad


def ingest_photos(
    paths: Sequence[Path], layout: RunLayout, cfg: PhotoConfig, advance: Callable[[int], None] | None = None
) -> PhotoIngest:
    """Read the photos into the run: images/<camera>/<n>.<ext> (the original bytes), the frames with their
    GPS priors in the local ENU site frame, and the georeference. Returns the frames and the report."""
    advance = advance or (lambda n: None)
    files = list_photos(paths)
    where = Path(paths[0]) if len(paths) == 1 else Path(paths[0]).parent
    warnings: list[str] = []
    metas: list[PhotoMeta] = []
    corrupt: list[tuple[Path, str]] = []
    for p in files:
        advance(1)
        try:
            m = read_photo(p, cfg.verify_images)
            if not cfg.use_gps:
                m.lat_deg = m.lon_deg = m.alt_m = None
            metas.append(m)
        except ValueError as exc:
            corrupt.append((p, str(exc)))
    if corrupt:
        warnings.append(
            f"{where}: {len(corrupt)} of {len(files)} photos do not decode, skipped "
            f"(first: {corrupt[0][0].name}: {corrupt[0][1]})"
        )
    if not metas:
        raise InputFileError(f"{where}: no usable photos (every image undecodable)")

    bad = _bad_fixes(metas, cfg)
    for p, why in bad.items():
        warnings.append(f"{p}: {why}: rejected; the photo is kept without a position prior")
    fixed = [m for m in metas if m.has_gps and m.path not in bad]
    no_gps = [m for m in metas if not m.has_gps]
    has_priors = bool(fixed)
    if has_priors and no_gps:
        warnings.append(
            f"{where}: {len(no_gps)} of {len(metas)} photos have no GPS (first: {no_gps[0].path.name}); "
            "kept without a position prior"
        )
    if not has_priors:
        warnings.append(
            f"{where}: no photo has a usable GPS fix; running SfM without priors: the model is not metric "
            "and not georeferenced"
        )

    # Time order (capture time, else file order); t_s from the earliest capture.
    order = sorted(range(len(metas)), key=lambda i: (metas[i].time or datetime.max, str(metas[i].path)))
    metas = [metas[i] for i in order]
    times = [m.time for m in metas if m.time is not None]
    t0 = min(times) if times else None

    georef = None
    enu = np.zeros((len(metas), 3))
    if has_priors:
        first = fixed[0] if not times else min(fixed, key=lambda m: (m.time or datetime.max, str(m.path)))
        georef = lc.Georeference(first.lat_deg, first.lon_deg, first.alt_m or 0.0, 90.0)  # type: ignore[arg-type]
        ok = [i for i, m in enumerate(metas) if m.has_gps and m.path not in bad]
        pts = [[metas[i].lat_deg, metas[i].lon_deg, metas[i].alt_m or 0.0] for i in ok]
        enu[ok] = wgs84_to_site(pts, georef)

    names = _camera_names(metas)
    by_model: dict[tuple[str, str], set[tuple[int, int]]] = defaultdict(set)
    for m in metas:
        by_model[(m.make, m.model)].add((m.width, m.height))
    for (make, model), sizes in by_model.items():
        if len(sizes) > 1:
            listed = ", ".join(f"{w}x{h}" for w, h in sorted(sizes))
            warnings.append(
                f"{where}: camera {(make + ' ' + model).strip() or '(unnamed)'} has photos of "
                f"{len(sizes)} sizes ({listed}); each size is calibrated separately"
            )
    no_focal = sorted({names[m.camera_key()] for m in metas if m.focal_px is None})
    if no_focal:
        warnings.append(
            f"{where}: no focal length in pixels for camera(s) {', '.join(no_focal)} "
            "(no FocalPlaneXResolution or FocalLengthIn35mmFilm); SfM self-calibrates"
        )

    tmp = layout.images_tmp_dir
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    has_fix = np.array([m.has_gps and m.path not in bad for m in metas])
    t_all = np.array(
        [(m.time - t0).total_seconds() if (m.time and t0) else float(i) for i, m in enumerate(metas)]
    )
    counters: dict[str, int] = defaultdict(int)
    frames: list[FrameRecord] = []
    sources: dict[str, dict[str, Any]] = {}
    n_rtk = n_gimbal = 0
    for i, m in enumerate(metas):
        agent = names[m.camera_key()]
        n = counters[agent]
        counters[agent] += 1
        rel = f"{agent}/{n:06d}{m.path.suffix.lower()}"
        (tmp / agent).mkdir(exist_ok=True)
        shutil.copyfile(m.path, tmp / rel)
        pose = np.eye(4)
        if m.gimbal_ypr_deg is not None:
            pose[:3, :3] = world_from_cam_gimbal(*m.gimbal_ypr_deg)
            n_gimbal += 1
        else:
            pose[:3, :3] = world_from_cam_gimbal(0.0, -90.0, 0.0)
        cov = None
        if has_fix[i]:
            pose[:3, 3] = enu[i]
            if m.rtk_std_m is not None and m.rtk_flag in _RTK_FLAGS_WITH_SIGMA:
                sig = np.maximum(np.array(m.rtk_std_m), cfg.rtk_sigma_floor_m)
                n_rtk += 1
            else:
                h, v = cfg.gps_sigma_horizontal_m, cfg.gps_sigma_vertical_m
                sig = np.array([h, h, v])
            cov = np.diag(sig**2)
        elif has_priors:
            # No usable fix: the nearest-in-time fix as the centre, with a σ that leaves SfM free.
            j = int(np.flatnonzero(has_fix)[np.argmin(np.abs(t_all[has_fix] - t_all[i]))])
            pose[:3, 3] = enu[j]
            cov = np.eye(3) * NO_PRIOR_SIGMA_M**2
        K = None
        if m.focal_px is not None:
            K = np.array(
                [[m.focal_px, 0, (m.width - 1) / 2.0], [0, m.focal_px, (m.height - 1) / 2.0], [0, 0, 1]]
            )
        fid = rel.rsplit(".", 1)[0]
        frames.append(
            FrameRecord(
                frame_id=fid, agent=agent, t_s=float(t_all[i]), image_path=rel, width=m.width,
                height=m.height, K=K, dist=np.zeros(4), world_from_cam_prior=pose, position_cov_prior=cov,
            )
        )  # fmt: skip
        sources[fid] = {
            "source": str(m.path),
            "position_prior": bool(has_fix[i]),
            "gimbal_ypr_deg": m.gimbal_ypr_deg,
            "flight_ypr_deg": m.flight_ypr_deg,
            "relative_altitude_m": m.relative_altitude_m,
            "rtk_flag": m.rtk_flag,
            "rtk_std_m": m.rtk_std_m,
            "gps": None if not m.has_gps else [m.lat_deg, m.lon_deg, m.alt_m],
        }
    site = None
    if georef is not None:
        site = {
            "present": True,
            "source": str(where),
            "mission": None,
            "start_time_utc": None if t0 is None else t0.isoformat(),
            "simulator": None,
            "anchors_m": {},
            "anchor_names": {},
            "georeference": georef.__dict__.copy(),
            "georeference_from": "the first photo's GPS fix (EXIF); site frame = local ENU there",
            "frame": lc.SITE_FRAME,
        }
    cameras = Counter(f.agent for f in frames)
    report = {
        "input": "photos",
        "folder": str(where),
        "photos": len(files),
        "undecodable": len(corrupt),
        "frames": len(frames),
        "with_gps": len(fixed),
        "without_gps": len(no_gps),
        "rejected_fixes": len(bad),
        "rtk_sigma": n_rtk,
        "gimbal": n_gimbal,
        "rotation_priors": "gimbal, unverified" if n_gimbal else "none",
        "positions_only": True,
        "cameras": dict(cameras),
        "focal_from_exif": sum(f.K is not None for f in frames),
        "has_priors": has_priors,
        "metric": has_priors,
        "georeference": None if georef is None else georef.__dict__.copy(),
        "ground_truth": False,
        "site": site is not None,
        "structure_model": False,
    }
    return PhotoIngest(frames, has_priors, report, list(dict.fromkeys(warnings)), sources, site)
