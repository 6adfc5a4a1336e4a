"""Site frame <-> WGS84 for exports: latitude, longitude (degrees) and ellipsoidal height (m); the conversion
itself is aerial_common.geodesy's (re-exported here).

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
from typing import Any

import numpy as np
from numpy.typing import NDArray

from aerial_common.config import spec
from aerial_common.errors import InputFileError
from aerial_common.geodesy import enu_from_site, site_to_wgs84, wgs84_to_site
from aerial_common.logcontract import Georeference
from aerial_common.run.layout import RunLayout

__all__ = [
    "GeoreferenceConfig",
    "enu_from_site",
    "georeference_from_dict",
    "georeference_to_dict",
    "run_georeference",
    "site_to_wgs84",
    "site_yaw_to_azimuth_deg",
    "wgs84_to_site",
]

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
