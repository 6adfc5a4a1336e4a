"""GNSS fixes (sensor_msgs/NavSatFix) as camera-position priors: WGS84 -> the site frame through
aerial_common.geodesy (the conversion photo priors and exports use), with the fix's own covariance.

A fix with status NO_FIX (-1) or a non-finite position is ignored. The covariance the message carries is in
ENU (m², ROS convention); where it says "unknown" the configured consumer-GPS σ stands in. The attitude is not
known from a fix: the pose records carry an identity orientation with a zero rotation covariance, and ingest
marks such priors positions-only, so SfM registers the cameras from the images.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from aerial_common import logcontract as lc
from aerial_common.geodesy import enu_from_site, wgs84_to_site
from recon import mcap_reader as mr

NO_FIX = -1


def usable(fixes: Sequence[mr.GnssMsg]) -> list[mr.GnssMsg]:
    """The fixes with a position: NO_FIX and non-finite ones left out."""
    return [
        f
        for f in fixes
        if f.status != NO_FIX and all(math.isfinite(v) for v in (f.lat_deg, f.lon_deg, f.alt_m))
    ]


def origin(fixes: Sequence[mr.GnssMsg]) -> lc.Georeference:
    """A georeference at the first usable fix: the site frame is local ENU there (heading 90)."""
    f = min(fixes, key=lambda m: m.stamp_ns)
    return lc.Georeference(f.lat_deg, f.lon_deg, f.alt_m, 90.0)


def pose_messages(
    fixes: Sequence[mr.GnssMsg], georef: lc.Georeference, sigma_h_m: float, sigma_v_m: float
) -> list[mr.PoseMsg]:
    """Each usable fix as a site-frame PoseMsg (position and 6x6 covariance; orientation identity)."""
    good = usable(fixes)
    if not good:
        return []
    site = wgs84_to_site([[f.lat_deg, f.lon_deg, f.alt_m] for f in good], georef)
    r = enu_from_site(georef.heading_deg).T  # site <- ENU
    default = np.diag([sigma_h_m**2, sigma_h_m**2, sigma_v_m**2])
    out = []
    for f, p in zip(good, site):
        cov6 = np.zeros((6, 6))
        c = default if f.covariance_enu is None else 0.5 * (f.covariance_enu + f.covariance_enu.T)
        cov6[:3, :3] = r @ c @ r.T
        out.append(
            mr.PoseMsg(f.topic, f.log_ns, f.stamp_ns, lc.SITE_FRAME, "", p, np.array([0, 0, 0, 1.0]), cov6)
        )
    return out
