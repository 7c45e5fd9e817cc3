"""Geoid heights from a real grid (PROJ vgridshift) and the fallbacks when there is none."""
from __future__ import annotations

import logging
import math

import numpy as np
import pytest

from anyvisloc_ros.core import vertical
from anyvisloc_ros.core.geo import GeoAnchor, GeoAnchorError
from anyvisloc_ros.core.vertical import GEOID_SIGMA_M, GeoidError, MslModel, find_grid, geoid_height, \
    vertical_reference
from anyvisloc_ros.data.anyvisloc import AnyVisLocFormatError

EGM96 = find_grid('egm96')
needs_egm96 = pytest.mark.skipif(EGM96 is None, reason="EGM96 grid egm96_15.gtx not found (apt-get install "
                                                       "proj-data, or `make geoid`)")

# NGA's EGM96 test points (the OUTINTPT.DAT sample output of the EGM96 interpolation program
# INTPT.F shipped with WW15MGH.GRD; the same values are quoted in GeographicLib's Geoid docs):
# (lat, lon east, N in metres).  A 15' grid interpolated bilinearly agrees within a decimetre.
NGA_EGM96 = [(38.6281550, 269.7791550, -31.628), (-14.6212170, 305.0211140, -2.969),
             (46.8743190, 102.4487290, -43.575), (-23.6174460, 133.8747120, 15.871),
             (38.6254730, 359.9995000, 50.066), (-0.4667440, 0.0023000, 17.329)]


def _anchor(**kw):
    return GeoAnchor(crs='EPSG:32633', origin_easting=436000.0, origin_northing=5272000.0, **kw)


@needs_egm96
@pytest.mark.parametrize('lat,lon,n', NGA_EGM96)
def test_egm96_grid_matches_nga_test_points(lat, lon, n):
    lon = lon - 360.0 if lon > 180.0 else lon
    assert geoid_height(EGM96, lat, lon) == pytest.approx(n, abs=0.1)


@needs_egm96
def test_egm96_anchor_gives_ellipsoidal_height():
    ref = vertical_reference(_anchor(vertical_datum='egm96'))
    lat, lon = NGA_EGM96[2][:2]
    assert ref.extra_variance == 0.0 and ref.warning == ''
    assert ref.ellipsoidal_height(lat, lon, 1000.0) == pytest.approx(1000.0 - 43.575, abs=0.1)
    # Arrays too, one N per point.
    h = ref.ellipsoidal_height(np.array([NGA_EGM96[0][0], lat]), np.array([NGA_EGM96[0][1] - 360.0, lon]),
                               np.array([0.0, 0.0]))
    np.testing.assert_allclose(h, [-31.628, -43.575], atol=0.1)


@needs_egm96
def test_msl_model_inverts_the_geoid():
    lat, lon, n = NGA_EGM96[5]
    m = MslModel.create()
    assert m.extra_variance == 0.0 and m.warning == ''
    assert m.msl(lat, lon, 117.329) == pytest.approx(100.0, abs=0.1)


def test_user_named_grid_file_is_used_and_a_missing_one_is_an_error(tmp_path):
    with pytest.raises(GeoidError, match='nope.gtx'):
        find_grid('egm96', str(tmp_path / 'nope.gtx'))
    if EGM96 is not None:
        ref = vertical_reference(_anchor(vertical_datum='egm96', geoid_grid=str(EGM96)))
        assert ref.grid == EGM96


def test_ellipsoidal_datum_adds_nothing():
    ref = vertical_reference(_anchor(vertical_datum='ellipsoidal'))
    assert ref.ellipsoidal_height(47.6, 14.2, 512.5) == 512.5 and ref.extra_variance == 0.0


def test_unknown_datum_with_undulation_uses_it():
    ref = vertical_reference(_anchor(geoid_undulation=45.0))
    assert ref.ellipsoidal_height(47.6, 14.2, 500.0) == 545.0 and ref.extra_variance == 0.0


def test_unknown_datum_stays_finite_widens_the_variance_and_warns_once(caplog):
    vertical._cached_reference.cache_clear()
    with caplog.at_level(logging.WARNING, logger='anyvisloc_ros.core.vertical'):
        for _ in range(3):
            ref = vertical_reference(_anchor())
    assert ref.ellipsoidal_height(47.6, 14.2, 500.0) == 500.0
    assert ref.extra_variance == GEOID_SIGMA_M ** 2 and math.sqrt(ref.extra_variance) >= 106.2
    warnings = [r for r in caplog.records if 'vertical datum is unknown' in r.getMessage()]
    assert len(warnings) == 1


def test_egm2008_without_its_grid_falls_back_with_a_warning(monkeypatch):
    monkeypatch.setattr(vertical, 'SYSTEM_PROJ_DIRS', ())
    vertical._cached_reference.cache_clear()
    if find_grid('egm2008') is not None:
        pytest.skip('an EGM2008 grid is installed in pyproj\'s data dir')
    ref = vertical_reference(_anchor(vertical_datum='egm2008'))
    assert 'egm08_25.gtx' in ref.warning and ref.extra_variance == GEOID_SIGMA_M ** 2
    assert ref.ellipsoidal_height(10.0, 10.0, 3.0) == 3.0
    vertical._cached_reference.cache_clear()


def test_msl_without_grid_uses_the_undulation_or_widens(monkeypatch):
    monkeypatch.setattr(vertical, 'SYSTEM_PROJ_DIRS', ())
    if find_grid('egm96') is not None:
        pytest.skip("an EGM96 grid is installed in pyproj's own data dir")
    assert MslModel.create(undulation=47.0).msl(47.6, 14.2, 547.0) == 500.0
    m = MslModel.create()
    assert m.msl(47.6, 14.2, 547.0) == 547.0 and m.extra_variance == GEOID_SIGMA_M ** 2 and 'EGM96' in m.warning


def test_bad_vertical_datum_is_named():
    with pytest.raises(GeoAnchorError, match='vertical_datum'):
        _anchor(vertical_datum='navd88')
    with pytest.raises(AnyVisLocFormatError, match='geo.vertical_datum'):
        GeoAnchor.from_geo_block({'crs': 'EPSG:32633', 'origin_easting': 1.0, 'origin_northing': 2.0,
                                  'vertical_datum': 'msl'}, path='x_reference.json')


def test_geo_block_round_trip_keeps_the_datum():
    a = GeoAnchor.from_geo_block({'crs': 'EPSG:32633', 'origin_easting': 1.0, 'origin_northing': 2.0,
                                  'vertical_datum': 'egm96'})
    assert a.vertical_datum == 'egm96'
    assert GeoAnchor.from_geo_block(a.to_dict()) == a
