"""review.geo: site frame <-> WGS84 through pyproj, checked against pyproj.Geod (an independent geodesic
solver) and against the heading convention of aerial_common.logcontract.Georeference."""

from __future__ import annotations

import json

import numpy as np
import pyproj
import pytest

from aerial_common.errors import InputFileError
from aerial_common.logcontract import Georeference
from aerial_common.run.layout import RunLayout
from review.geo import enu_from_site, run_georeference, site_to_wgs84, site_yaw_to_azimuth_deg, wgs84_to_site

GEOD = pyproj.Geod(ellps="WGS84")
BUREA = Georeference(latitude_deg=64.6185, longitude_deg=21.215, height_m=0.0, heading_deg=90.0)


def _geod_distance_az(g: Georeference, lat_lon_h: np.ndarray) -> tuple[float, float]:
    az, _, dist = GEOD.inv(g.longitude_deg, g.latitude_deg, lat_lon_h[1], lat_lon_h[0])
    return dist, az % 360.0


@pytest.mark.parametrize("heading_deg", [0.0, 37.5, 90.0, 211.0])
@pytest.mark.parametrize("lat_deg, lon_deg", [(64.6185, 21.215), (-33.9, 151.2), (0.0, -179.9), (89.5, 10.0)])
def test_round_trip_below_a_millimetre(heading_deg: float, lat_deg: float, lon_deg: float) -> None:
    g = Georeference(lat_deg, lon_deg, 123.4, heading_deg)
    rng = np.random.default_rng(7)
    p = rng.uniform([-1000.0, -1000.0, -20.0], [1000.0, 1000.0, 300.0], size=(50, 3))
    back = wgs84_to_site(site_to_wgs84(p, g), g)
    assert np.max(np.linalg.norm(back - p, axis=1)) < 1e-3


def test_origin_maps_to_the_georeference() -> None:
    g = Georeference(64.6185, 21.215, 40.0, 90.0)
    lat, lon, h = site_to_wgs84(np.zeros(3), g)[0]
    assert lat == pytest.approx(g.latitude_deg, abs=1e-10)
    assert lon == pytest.approx(g.longitude_deg, abs=1e-10)
    assert h == pytest.approx(g.height_m, abs=1e-6)


def test_100_m_east_with_heading_90_matches_the_geodesic() -> None:
    lat, lon, h = site_to_wgs84([[100.0, 0.0, 0.0]], BUREA)[0]
    lon_geod, lat_geod, _ = GEOD.fwd(BUREA.longitude_deg, BUREA.latitude_deg, 90.0, 100.0)
    # 100 m along a parallel at 64.6° N is about 0.0021°; the tangent-plane point and the geodesic agree to
    # far below a millimetre at this range.
    assert lon - BUREA.longitude_deg == pytest.approx(0.00208998, abs=1e-7)
    assert lon == pytest.approx(lon_geod, abs=1e-9)
    assert lat == pytest.approx(lat_geod, abs=1e-9)
    dist, az = _geod_distance_az(BUREA, np.array([lat, lon, h]))
    assert dist == pytest.approx(100.0, abs=1e-5)
    assert az == pytest.approx(90.0, abs=1e-6)
    # The straight tangent line rises above the curved ellipsoid by d² / 2R ≈ 0.8 mm.
    assert h == pytest.approx(100.0**2 / (2 * 6.39e6), abs=1e-4)


def test_heading_0_puts_x_north_and_y_west() -> None:
    g = Georeference(64.6185, 21.215, 0.0, 0.0)
    north = site_to_wgs84([[250.0, 0.0, 0.0]], g)[0]
    west = site_to_wgs84([[0.0, 250.0, 0.0]], g)[0]
    d_n, az_n = _geod_distance_az(g, north)
    d_w, az_w = _geod_distance_az(g, west)
    assert d_n == pytest.approx(250.0, abs=1e-4) and az_n == pytest.approx(0.0, abs=1e-6)
    assert d_w == pytest.approx(250.0, abs=1e-4) and az_w == pytest.approx(270.0, abs=1e-6)
    assert north[0] > g.latitude_deg and north[1] == pytest.approx(g.longitude_deg, abs=1e-12)
    assert west[1] < g.longitude_deg


@pytest.mark.parametrize("heading_deg", [0.0, 30.0, 90.0, 180.0, 300.0])
def test_any_heading_is_the_azimuth_of_x(heading_deg: float) -> None:
    g = Georeference(-20.0, 30.0, 500.0, heading_deg)
    p = site_to_wgs84([[80.0, 0.0, 0.0], [0.0, 80.0, 0.0]], g)
    _, az_x = _geod_distance_az(g, p[0])
    _, az_y = _geod_distance_az(g, p[1])
    # 1e-4° at 80 m is 0.14 mm; the tangent-plane line and the geodesic differ by ~1e-5° (normal section).
    assert (az_x - heading_deg + 180.0) % 360.0 - 180.0 == pytest.approx(0.0, abs=1e-4)
    assert (az_y - (heading_deg - 90.0) + 180.0) % 360.0 - 180.0 == pytest.approx(0.0, abs=1e-4)
    r = enu_from_site(heading_deg)
    assert np.allclose(r @ r.T, np.eye(3)) and np.linalg.det(r) == pytest.approx(1.0)
    assert site_yaw_to_azimuth_deg(0.0, g) == pytest.approx(heading_deg % 360.0)
    assert site_yaw_to_azimuth_deg(np.pi / 2, g) == pytest.approx((heading_deg - 90.0) % 360.0)


def test_up_is_ellipsoidal_height() -> None:
    g = Georeference(64.6185, 21.215, 40.0, 90.0)
    lat, lon, h = site_to_wgs84([[0.0, 0.0, 65.0]], g)[0]
    assert (lat, lon) == pytest.approx((g.latitude_deg, g.longitude_deg), abs=1e-10)
    assert h == pytest.approx(105.0, abs=1e-6)


def test_run_georeference_from_site_json_and_override(tmp_path) -> None:
    layout = RunLayout(tmp_path / "run")
    assert run_georeference(layout) is None  # no site.json at all
    layout.write_json(layout.site_json, {"anchors_m": {}, "georeference": None})
    assert run_georeference(layout) is None
    assert run_georeference(layout, BUREA) == BUREA
    layout.write_json(layout.site_json, {"georeference": {"latitude_deg": 1.0, "longitude_deg": 2.0}})
    g = run_georeference(layout)
    assert g == Georeference(1.0, 2.0, 0.0, 90.0)
    layout.site_json.write_text(json.dumps({"georeference": {"latitude_deg": "north"}}))
    with pytest.raises(InputFileError, match="georeference is malformed"):
        run_georeference(layout)


def test_bad_shapes_are_refused() -> None:
    with pytest.raises(ValueError, match="shape"):
        site_to_wgs84(np.zeros((4, 2)), BUREA)
