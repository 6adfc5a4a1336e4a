"""Geotagged photos for tests and benches: JPEGs with EXIF (GPS, time, camera, focal) and DJI-style XMP,
written with Pillow."""

from __future__ import annotations

from datetime import datetime
from pathlib import Path

import numpy as np
from numpy.typing import NDArray
from PIL import ExifTags, Image
from PIL.TiffImagePlugin import IFDRational


def _dms(deg: float) -> tuple[IFDRational, IFDRational, IFDRational]:
    a = abs(deg)
    d = int(a)
    m = int((a - d) * 60)
    s = (a - d - m / 60) * 3600
    return IFDRational(d, 1), IFDRational(m, 1), IFDRational(round(s * 1e6), 1_000_000)


def dji_xmp(
    gimbal_ypr_deg: tuple[float, float, float] | None = None,
    flight_ypr_deg: tuple[float, float, float] | None = None,
    relative_altitude_m: float | None = None,
    rtk: tuple[int, float, float, float] | None = None,
) -> bytes:
    """An XMP packet with DJI's drone-dji attributes (as DJI cameras write them)."""
    attrs = []
    if gimbal_ypr_deg is not None:
        for k, v in zip(("Yaw", "Pitch", "Roll"), gimbal_ypr_deg):
            attrs.append(f'drone-dji:Gimbal{k}Degree="{v:+.2f}"')
    if flight_ypr_deg is not None:
        for k, v in zip(("Yaw", "Pitch", "Roll"), flight_ypr_deg):
            attrs.append(f'drone-dji:Flight{k}Degree="{v:+.2f}"')
    if relative_altitude_m is not None:
        attrs.append(f'drone-dji:RelativeAltitude="{relative_altitude_m:+.3f}"')
    if rtk is not None:
        flag, slon, slat, shgt = rtk
        attrs += [f'drone-dji:RtkFlag="{flag}"', f'drone-dji:RtkStdLon="{slon:.5f}"']
        attrs += [f'drone-dji:RtkStdLat="{slat:.5f}"', f'drone-dji:RtkStdHgt="{shgt:.5f}"']
    body = " ".join(attrs)
    return (
        '<?xpacket begin="\ufeff" id="W5M0MpCehiHzreSzNTczkc9d"?>'
        '<x:xmpmeta xmlns:x="adobe:ns:meta/"><rdf:RDF xmlns:rdf="http://www.w3.org/1999/02/22-rdf-syntax-ns#">'
        f'<rdf:Description rdf:about="" xmlns:drone-dji="http://www.dji.com/drone-dji/1.0/" {body}/>'
        '</rdf:RDF></x:xmpmeta><?xpacket end="w"?>'
    ).encode()


def write_photo(
    path: Path,
    rgb: NDArray[np.uint8],
    *,
    lat_lon_alt: tuple[float, float, float] | None,
    time: datetime | None = None,
    make: str = "DJI",
    model: str = "FC6310",
    focal_mm: float | None = 8.8,
    focal_plane_px_per_mm: float | None = None,
    focal_35mm: float | None = None,
    xmp: bytes | None = None,
    quality: int = 90,
) -> Path:
    exif = Image.Exif()
    exif[ExifTags.Base.Make] = make
    exif[ExifTags.Base.Model] = model
    sub = exif.get_ifd(ExifTags.IFD.Exif)
    if time is not None:
        sub[ExifTags.Base.DateTimeOriginal] = time.strftime("%Y:%m:%d %H:%M:%S")
        sub[ExifTags.Base.SubsecTimeOriginal] = f"{time.microsecond // 1000:03d}"
    if focal_mm is not None:
        sub[ExifTags.Base.FocalLength] = IFDRational(round(focal_mm * 1000), 1000)
    if focal_plane_px_per_mm is not None:
        sub[ExifTags.Base.FocalPlaneXResolution] = IFDRational(round(focal_plane_px_per_mm * 1000), 1000)
        sub[ExifTags.Base.FocalPlaneYResolution] = IFDRational(round(focal_plane_px_per_mm * 1000), 1000)
        sub[ExifTags.Base.FocalPlaneResolutionUnit] = 4  # millimetres
    if focal_35mm is not None:
        sub[ExifTags.Base.FocalLengthIn35mmFilm] = int(round(focal_35mm))
    if lat_lon_alt is not None:
        lat, lon, alt = lat_lon_alt
        gps = exif.get_ifd(ExifTags.IFD.GPSInfo)
        gps[ExifTags.GPS.GPSVersionID] = b"\x02\x03\x00\x00"
        gps[ExifTags.GPS.GPSLatitudeRef] = "N" if lat >= 0 else "S"
        gps[ExifTags.GPS.GPSLatitude] = _dms(lat)
        gps[ExifTags.GPS.GPSLongitudeRef] = "E" if lon >= 0 else "W"
        gps[ExifTags.GPS.GPSLongitude] = _dms(lon)
        gps[ExifTags.GPS.GPSAltitudeRef] = 0 if alt >= 0 else 1
        gps[ExifTags.GPS.GPSAltitude] = IFDRational(round(abs(alt) * 1000), 1000)
    kwargs = {"exif": exif, "quality": quality}
    if xmp is not None:
        kwargs["xmp"] = xmp
    Image.fromarray(rgb).save(path, "JPEG", **kwargs)
    return path
