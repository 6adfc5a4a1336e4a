"""Site frame <-> WGS84: latitude, longitude (degrees) and ellipsoidal height (m), through pyproj.

The site frame (origin at UWB anchor A1, z up, metres) is tied to the Earth by a Georeference
(aerial_common.logcontract): the WGS84 position of the origin and `heading_deg`, the azimuth of the site +x
axis in degrees clockwise from true north (90: +x east, +y north, the site frame is then local ENU).

site -> local ENU at the origin (a rotation about z by the heading) -> geodetic through a PROJ pipeline
(inverse topocentric, inverse geocentric "cart", both on the WGS84 ellipsoid), so the curvature of the Earth
is exact at any distance, not a flat-Earth approximation. Heights are ellipsoidal (WGS84), not above the
sea level. The simulator (GNSS fixes), recon (NavSatFix priors) and the exports all convert here.
"""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np
from numpy.typing import ArrayLike, NDArray
from pyproj import Transformer

from aerial_common.logcontract import Georeference

F64 = NDArray[np.float64]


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
