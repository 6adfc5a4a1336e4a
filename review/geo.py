"""Site frame <-> WGS84 for exports: latitude, longitude (degrees) and ellipsoidal height (m).

The site frame (origin at UWB anchor A1, z up, metres) is tied to the Earth by a Georeference
(aerial_common.logcontract): the WGS84 position of the origin and `heading_deg`, the azimuth of the site +x
axis in degrees clockwise from true north (90: +x east, +y north, the site frame is then local ENU).

site -> local ENU at the origin (a rotation about z by the heading) -> geodetic through a PROJ pipeline
(inverse topocentric, inverse geocentric "cart", both on the WGS84 ellipsoid), so the curvature of the Earth
is exact at any distance, not a flat-Earth approximation. Heights are ellipsoidal (WGS84), not above the
sea level.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from functools import lru_cache
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from pyproj import Transformer

from aerial_common.config import spec
from aerial_common.errors import InputFileError
from aerial_common.logcontract import Georeference
from aerial_common.run.layout import RunLayout

F64 = NDArray[np.float64]


@dataclass(frozen=True)
class GeoreferenceConfig:
    """[georeference] of a config: the WGS84 position of the site origin (anchor A1) and the compass heading
    of the site +x axis; overrides (or supplies) the log's georeference for exports."""

    latitude_deg: float = spec(lo=-90.0, hi=90.0, doc="WGS84 latitude of the site origin")
    longitude_deg: float = spec(lo=-180.0, hi=180.0, doc="WGS84 longitude of the site origin")
    height_m: float = spec(0.0, lo=-500.0, hi=9000.0, doc="ellipsoidal height of the origin")
    heading_deg: float = spec(90.0, lo=0.0, hi=360.0, doc="compass bearing of +x (90 = +x points east)")

    def to_georeference(self) -> Georeference:
        return Georeference(self.latitude_deg, self.longitude_deg, self.height_m, self.heading_deg)


def enu_from_site(heading_deg: float) -> F64:
    """3x3 rotation taking site-frame vectors to local east/north/up at the origin.

    +x has azimuth h, +y (90° counter-clockwise from +x seen from above) has azimuth h - 90°:
    east = x sin h - y cos h, north = x cos h + y sin h, up = z.
    """
    h = math.radians(heading_deg)
    s, c = math.sin(h), math.cos(h)
    return np.array([[s, -c, 0.0], [c, s, 0.0], [0.0, 0.0, 1.0]])


@lru_cache(maxsize=16)
def _enu_to_geodetic(lat_deg: float, lon_deg: float, h_m: float) -> Transformer:
    """ENU (m) at the given WGS84 origin -> (lon°, lat°, h m); inverse direction goes back."""
    return Transformer.from_pipeline(
        "+proj=pipeline"
        f" +step +inv +proj=topocentric +ellps=WGS84 +lat_0={lat_deg!r} +lon_0={lon_deg!r} +h_0={h_m!r}"
        " +step +inv +proj=cart +ellps=WGS84"
        " +step +proj=unitconvert +xy_in=rad +xy_out=deg"
    )


def _as_points(points: ArrayLike) -> F64:
    p = np.asarray(points, dtype=float)
    if p.ndim == 1:
        p = p.reshape(1, -1)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"points must have shape (N, 3), got {np.shape(points)}")
    return p


def site_to_wgs84(points_m: ArrayLike, georef: Georeference) -> F64:
    """(N, 3) site-frame points (m) -> (N, 3) latitude (deg), longitude (deg), ellipsoidal height (m)."""
    p = _as_points(points_m)
    enu = p @ enu_from_site(georef.heading_deg).T
    t = _enu_to_geodetic(float(georef.latitude_deg), float(georef.longitude_deg), float(georef.height_m))
    lon, lat, h = t.transform(enu[:, 0], enu[:, 1], enu[:, 2])
    return np.column_stack([np.asarray(lat, float), np.asarray(lon, float), np.asarray(h, float)])


def wgs84_to_site(lat_lon_h: ArrayLike, georef: Georeference) -> F64:
    """(N, 3) latitude (deg), longitude (deg), ellipsoidal height (m) -> (N, 3) site-frame points (m)."""
    g = _as_points(lat_lon_h)
    t = _enu_to_geodetic(float(georef.latitude_deg), float(georef.longitude_deg), float(georef.height_m))
    e, n, u = t.transform(g[:, 1], g[:, 0], g[:, 2], direction="INVERSE")
    enu = np.column_stack([np.asarray(e, float), np.asarray(n, float), np.asarray(u, float)])
    return enu @ enu_from_site(georef.heading_deg)  # R orthonormal: site = R^T enu


def site_yaw_to_azimuth_deg(yaw_rad: float, georef: Georeference) -> float:
    """A heading in the site frame (rad about +z from +x) as a compass azimuth (deg clockwise from north,
    [0, 360)) at the origin. Grid convergence over a site of a few hundred metres is far below 0.01°."""
    return (georef.heading_deg - math.degrees(yaw_rad)) % 360.0


def georeference_from_dict(d: Mapping[str, Any], source: str) -> Georeference:
    try:
        return Georeference(
            latitude_deg=float(d["latitude_deg"]),
            longitude_deg=float(d["longitude_deg"]),
            height_m=float(d.get("height_m", 0.0)),
            heading_deg=float(d.get("heading_deg", 90.0)),
        )
    except (KeyError, TypeError, ValueError) as exc:
        raise InputFileError(f"{source}: georeference is malformed ({exc})") from None


def run_georeference(layout: RunLayout, override: Georeference | None = None) -> Georeference | None:
    """The georeference to export with: `override` (from a config) when given, else the log's (site.json),
    else None."""
    if override is not None:
        return override
    if not layout.site_json.is_file():
        return None
    doc = layout.read_json(layout.site_json)
    geo = doc.get("georeference") if isinstance(doc, dict) else None
    if not geo:
        return None
    return georeference_from_dict(geo, str(layout.site_json))


def georeference_to_dict(georef: Georeference | None) -> dict[str, float] | None:
    if georef is None:
        return None
    return {
        "latitude_deg": float(georef.latitude_deg),
        "longitude_deg": float(georef.longitude_deg),
        "height_m": float(georef.height_m),
        "heading_deg": float(georef.heading_deg),
    }
