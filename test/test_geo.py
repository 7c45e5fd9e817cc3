"""GeoAnchor: CRS validation, map <-> projected <-> WGS84, grid convergence, geo-block errors."""
import json
import math
from pathlib import Path

import numpy as np
import pytest

from anyvisloc_ros.core.camera import local_to_map, map_to_local
from anyvisloc_ros.core.geo import GeoAnchor, GeoAnchorError, validate_crs
from anyvisloc_ros.errors import AnyVisLocFormatError

SHARED = Path(__file__).resolve().parents[2] / 'shared'
AUTZEN_JSON = SHARED / 'data' / 'autzen' / 'anyvisloc' / 'Scene_01' / 'L01_reference.json'

# Autzen-like anchor: UTM 10N, a little west of the central meridian (123 W).
UTM10 = dict(crs='EPSG:26910', origin_easting=494005.15, origin_northing=4878760.85)


def grid_points():
    xs, ys = np.meshgrid(np.linspace(-2000, 2000, 9), np.linspace(-3000, 1500, 7))
    zs = np.linspace(-50, 400, xs.size).reshape(xs.shape)
    return np.stack([xs, ys, zs], axis=-1).reshape(-1, 3)


# -- externally published values -----------------------------------------------------------

def test_snyder_transverse_mercator_example():
    """Snyder (1987), Map Projections -- A Working Manual, USGS PP 1395, p. 61 (numerical
    example for the ellipsoidal Transverse Mercator): Clarke 1866, phi = 40 deg 30' N,
    lambda = 73 deg 30' W, lambda0 = 75 W, k0 = 0.9996 gives x = 127,106.5 m,
    y = 4,484,124.4 m, k = 0.9997989.  That is UTM zone 18 on NAD27 (Clarke 1866, EPSG:26718)
    with the 500 km false easting added."""
    anchor = GeoAnchor(crs='EPSG:26718', origin_easting=627106.5, origin_northing=4484124.4)
    # The published point is the map origin, so its map coordinates are ~0 (to Snyder's 0.1 m).
    # Going through WGS84 adds NAD27's datum shift, so check the pure projection path instead:
    import pyproj
    t = pyproj.Transformer.from_crs('EPSG:4267', anchor.crs, always_xy=True)
    e, n = t.transform(-73.5, 40.5)
    xy = anchor.projected_to_map([e, n])
    assert abs(xy[0]) < 0.06 and abs(xy[1]) < 0.06
    # ... and the convergence is taken at the point's own geographic coordinates (the CRS's
    # NAD27 base, not WGS84: the datum shift of tens of metres would move it by ~3e-4 deg)
    gamma = pyproj.Proj(anchor.crs).get_factors(-73.5, 40.5).meridian_convergence
    assert anchor.grid_convergence_deg(xy) == pytest.approx(gamma, abs=1e-7)
    k = pyproj.Proj(anchor.crs).get_factors(-73.5, 40.5).meridional_scale
    assert k == pytest.approx(0.9997989, abs=1e-7)


def test_utm_origin_of_zone_is_central_meridian_on_equator():
    # By definition of UTM (northern zones): (E, N) = (500000, 0) is (lat 0, lon = CM).
    a = GeoAnchor(crs='EPSG:32633', origin_easting=500000.0, origin_northing=0.0, geoid_undulation=0.0)
    lat, lon, h = a.map_to_wgs84([0.0, 0.0, 12.5])
    assert lat == pytest.approx(0.0, abs=1e-9) and lon == pytest.approx(15.0, abs=1e-9)
    assert h == pytest.approx(12.5)
    # One degree of latitude along the central meridian is 110,574 m on WGS84 (times k0 = 0.9996),
    # the standard meridian-arc value from 0 to 1 deg (e.g. NGA/NIMA TR8350.2 tables).
    x, y, _ = a.wgs84_to_map([1.0, 15.0, 0.0])
    assert x == pytest.approx(0.0, abs=1e-6)
    assert y == pytest.approx(110574.4 * 0.9996, abs=1.0)


# -- round trips and signs --------------------------------------------------------------------

def test_map_projected_round_trip_and_offsets():
    a = GeoAnchor(**UTM10, height_offset=150.0)
    p = grid_points()
    en = a.map_to_projected(p)
    np.testing.assert_allclose(en[:, 0], p[:, 0] + UTM10['origin_easting'])
    np.testing.assert_allclose(en[:, 1], p[:, 1] + UTM10['origin_northing'])
    np.testing.assert_allclose(en[:, 2], p[:, 2] + 150.0)
    assert np.max(np.abs(a.projected_to_map(en) - p)) < 1e-6
    # 2-D input stays 2-D, and the input is not modified in place
    q = p[:, :2].copy()
    assert a.map_to_projected(q).shape == q.shape and np.array_equal(q, p[:, :2])


def test_map_wgs84_round_trip_below_a_millimetre():
    a = GeoAnchor(**UTM10, height_offset=130.0, geoid_undulation=-21.4)
    p = grid_points()
    llh = a.map_to_wgs84(p)
    assert llh.shape == p.shape
    assert np.all((llh[:, 0] > 43.9) & (llh[:, 0] < 44.1) & (llh[:, 1] > -123.2) & (llh[:, 1] < -123.0))
    # h = H + N with H = z + height_offset
    np.testing.assert_allclose(llh[:, 2], p[:, 2] + 130.0 - 21.4)
    back = a.wgs84_to_map(llh)
    assert np.max(np.abs(back - p)) < 1e-3
    # (..., 3) batches keep their shape
    assert a.map_to_wgs84(p.reshape(7, 9, 3)).shape == (7, 9, 3)


def test_unknown_undulation_gives_nan_altitude():
    a = GeoAnchor(**UTM10)
    llh = a.map_to_wgs84([[10.0, 20.0, 5.0]])
    assert np.isfinite(llh[0, :2]).all() and np.isnan(llh[0, 2])
    back = a.wgs84_to_map(llh)
    assert np.isnan(back[0, 2]) and np.allclose(back[0, :2], [10.0, 20.0], atol=1e-6)


def test_north_and_east_signs_and_local_y_flip():
    a = GeoAnchor(**UTM10)
    lat0, lon0, _ = a.map_to_wgs84([0.0, 0.0, 0.0])
    lat_n, lon_n, _ = a.map_to_wgs84([0.0, 100.0, 0.0])     # map +y = north
    lat_e, lon_e, _ = a.map_to_wgs84([100.0, 0.0, 0.0])     # map +x = east
    assert lat_n > lat0 and abs(lon_n - lon0) < 1e-4
    assert lon_e > lon0 and abs(lat_e - lat0) < 1e-4
    # a scene-local point 100 m "down the image" (y_local = +100) is 100 m south
    local = np.array([0.0, 100.0, 0.0])
    m = local_to_map(local)
    assert m[1] == -100.0 and np.array_equal(map_to_local(m), local)
    lat_s, _, _ = a.map_to_wgs84(m)
    assert lat_s < lat0
    # about 100 m of latitude (~0.0009 deg); grid scale and convergence change it by < 0.1 %
    assert (lat0 - lat_s) * 111_100 == pytest.approx(100.0, rel=2e-3)


# -- grid convergence -------------------------------------------------------------------------

def test_grid_convergence_zero_on_central_meridian_and_signs():
    cm = GeoAnchor(crs='EPSG:32633', origin_easting=500000.0, origin_northing=5_000_000.0)
    assert abs(cm.grid_convergence_deg([0.0, 0.0])) < 1e-9
    east, west = cm.grid_convergence_deg([[50_000.0, 0.0], [-50_000.0, 0.0]])
    # gamma ~ dlambda * sin(phi) (Snyder eq. 8-14 to first order); at 45 N, 50 km ~ 0.63 deg of
    # longitude -> ~0.45 deg.  East of the CM in the north, grid north is east of true north.
    assert east > 0 and west < 0 and east == pytest.approx(-west, rel=1e-6)
    lat, lon, _ = cm.map_to_wgs84([50_000.0, 0.0, 0.0])
    assert east == pytest.approx((lon - 15.0) * math.sin(math.radians(lat)), rel=0.01)
    # southern hemisphere flips the sign
    south = GeoAnchor(crs='EPSG:32733', origin_easting=550000.0, origin_northing=5_000_000.0)
    assert south.grid_convergence_deg([0.0, 0.0]) < 0


def test_grid_convergence_matches_direction_of_a_meridian():
    """Independent check of the sign: walk true north (along a meridian) and measure the
    grid azimuth of that walk; it must equal -gamma (true north is gamma anticlockwise of grid north)."""
    a = GeoAnchor(**UTM10)
    for xy in ([0.0, 0.0], [3000.0, -2000.0]):
        lat, lon, _ = a.map_to_wgs84([*xy, 0.0])
        p0 = a.wgs84_to_map([lat, lon, 0.0])
        p1 = a.wgs84_to_map([lat + 0.01, lon, 0.0])
        d = p1 - p0
        azimuth_grid = math.degrees(math.atan2(d[0], d[1]))
        assert azimuth_grid == pytest.approx(-a.grid_convergence_deg(xy), abs=2e-3)
    # Autzen is west of 123 W -> negative convergence, about -0.05 deg
    assert a.grid_convergence_deg([0.0, 0.0]) == pytest.approx(-0.052, abs=0.002)


def test_covariance_rotation_to_true_enu():
    a = GeoAnchor(crs='EPSG:32633', origin_easting=560000.0, origin_northing=5_000_000.0)
    g = math.radians(a.grid_convergence_deg([0.0, 0.0]))
    assert g > 0
    # A covariance elongated along grid north lies along true azimuth +gamma
    cov = np.diag([1.0, 100.0, 4.0])
    c = a.covariance_to_true_enu([0.0, 0.0], cov)
    w, v = np.linalg.eigh(c[:2, :2])
    major = v[:, np.argmax(w)] * np.sign(v[1, np.argmax(w)])
    assert math.degrees(math.atan2(major[0], major[1])) == pytest.approx(math.degrees(g), abs=1e-9)
    assert np.trace(c) == pytest.approx(np.trace(cov)) and c[2, 2] == 4.0
    with pytest.raises(ValueError, match='2x2 or 3x3'):
        a.covariance_to_true_enu([0.0, 0.0], np.eye(4))


# -- construction and errors ----------------------------------------------------------------

def test_validate_crs_rejects_geographic_feet_and_garbage():
    assert validate_crs('EPSG:26910').is_projected
    assert validate_crs('EPSG:26910+5703').is_projected      # compound: horizontal part used
    with pytest.raises(GeoAnchorError, match='not a projected CRS'):
        GeoAnchor(crs='EPSG:4326', origin_easting=0, origin_northing=0)
    with pytest.raises(GeoAnchorError, match='metres'):
        GeoAnchor(crs='EPSG:2264', origin_easting=0, origin_northing=0)   # NC State Plane, US ft
    with pytest.raises(GeoAnchorError, match='not a CRS'):
        GeoAnchor(crs='EPSG:99999999', origin_easting=0, origin_northing=0)
    with pytest.raises(GeoAnchorError, match='origin_easting'):
        GeoAnchor(crs='EPSG:26910', origin_easting=float('nan'), origin_northing=0)
    with pytest.raises(GeoAnchorError, match='geoid_undulation'):
        GeoAnchor(crs='EPSG:26910', origin_easting=0, origin_northing=0, geoid_undulation=500)


def test_axis_order_of_the_crs_does_not_matter():
    # EPSG:3035 declares northing first; with always_xy the anchor still takes (E, N).
    a = GeoAnchor(crs='EPSG:3035', origin_easting=4321000.0, origin_northing=3210000.0)
    lat, lon, _ = a.map_to_wgs84([0.0, 0.0, 0.0])
    assert lat == pytest.approx(52.0, abs=1e-6) and lon == pytest.approx(10.0, abs=1e-6)  # LAEA centre


@pytest.mark.parametrize('block, field, message', [
    ({'origin_easting': 1.0, 'origin_northing': 2.0}, 'geo.crs', 'missing key'),
    ({'crs': 'EPSG:26910', 'origin_northing': 2.0}, 'geo.origin_easting', 'missing key'),
    ({'crs': 'EPSG:26910', 'origin_easting': 'east', 'origin_northing': 2.0}, 'geo.origin_easting', 'number'),
    ({'crs': 'EPSG:4326', 'origin_easting': 1.0, 'origin_northing': 2.0}, 'geo.crs', 'projected'),
    ({'crs': 12, 'origin_easting': 1.0, 'origin_northing': 2.0}, 'geo.crs', 'CRS string'),
    ({'crs': 'EPSG:26910', 'origin_easting': 1.0, 'origin_northing': 2.0, 'height_offset': None,
      'geoid_undulation': float('inf')}, 'geo.geoid_undulation', 'finite'),
])
def test_bad_geo_blocks_name_file_and_field(block, field, message):
    with pytest.raises(AnyVisLocFormatError, match=message) as ei:
        GeoAnchor.from_geo_block(block, path='/scenes/L09_reference.json')
    assert ei.value.field == field
    assert 'L09_reference.json' in str(ei.value) and field in str(ei.value)


def test_geo_block_not_an_object():
    with pytest.raises(AnyVisLocFormatError, match='must be an object'):
        GeoAnchor.from_geo_block(['EPSG:26910'], path='x.json')


def test_to_dict_round_trip_and_parameters():
    a = GeoAnchor.from_parameters('EPSG:32633', 400000.0, 5000000.0, height_offset=3.0,
                                  geoid_undulation=float('nan'))
    assert a.geoid_undulation is None and a.source == 'parameter'
    d = a.to_dict()
    assert json.loads(json.dumps(d)) == d
    assert GeoAnchor.from_geo_block(d) == a
    b = GeoAnchor.from_geo_block({'crs': 'EPSG:32633', 'origin_easting': 1, 'origin_northing': 2})
    assert b.source == 'reference-json' and b.height_offset == 0.0


def test_autzen_geo_block():
    if not AUTZEN_JSON.exists():
        pytest.skip(f"shared autzen data not found at {AUTZEN_JSON}")
    block = json.loads(AUTZEN_JSON.read_text())['geo']
    a = GeoAnchor.from_geo_block(block, AUTZEN_JSON)
    assert (a.crs, a.origin_easting, a.origin_northing) == ('EPSG:26910', 494005.15, 4878760.85)
    lat, lon, _ = a.map_to_wgs84([0.0, 0.0, 0.0])
    # Autzen Stadium, Eugene, Oregon is near 44.06 N, 123.07 W
    assert lat == pytest.approx(44.06, abs=0.02) and lon == pytest.approx(-123.07, abs=0.02)
