"""ReferenceMap / RasterGrid: grids, windowed and resampled reads, DSM sampling, the PNG
memmap cache, content hashes, errors, and the real Autzen map in both of its forms.

Over 400 lines on purpose: one test file for the reference map and its raster backends.
"""
import logging
import os
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import cv2
import numpy as np
import pytest
import rasterio
from rasterio.transform import Affine

from anyvisloc_ros.core.raster import RasterGrid
from anyvisloc_ros.core.refmap import ReferenceMap
from anyvisloc_ros.data.anyvisloc import MapMode, write_reference
from anyvisloc_ros.data.maps import open_anyvisloc, open_map
from anyvisloc_ros.errors import AnyVisLocFormatError, RefMapError

SHARED = Path(__file__).resolve().parents[2] / 'shared'
AUTZEN = SHARED / 'data' / 'autzen'


def random_ortho(h=60, w=80, seed=0):
    return np.random.default_rng(seed).integers(0, 256, size=(h, w, 3), dtype=np.uint8)


def ramp_dsm(h=30, w=40):
    r, c = np.mgrid[0:h, 0:w]
    return (100.0 + 2.0 * c - 0.5 * r).astype(np.float32)


def write_scene(folder: Path, ortho_rgb, dsm, map_res=0.5, dsm_res=1.0, dsm_origin_local=(0.25, 0.25),
                geo=None) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(folder / 'aerial_map.png'), cv2.cvtColor(ortho_rgb, cv2.COLOR_RGB2BGR))
    np.save(folder / 'aerial_dsm.npy', dsm)
    mode = MapMode(name='aerial', map_path=folder / 'aerial_map.png', dsm_path=folder / 'aerial_dsm.npy',
                   map_resolution=(map_res, map_res), dsm_resolution=(dsm_res, dsm_res),
                   dsm_origin_local=dsm_origin_local)
    return write_reference(folder, 7, {'aerial': mode}, geo=geo)


def write_geotiff(path: Path, data, transform, crs='EPSG:32633', nodata=None, **tags):
    data = np.asarray(data)
    bands = np.moveaxis(data, -1, 0) if data.ndim == 3 else data[None]
    with rasterio.open(path, 'w', driver='GTiff', height=bands.shape[1], width=bands.shape[2],
                       count=bands.shape[0], dtype=bands.dtype, crs=crs, transform=transform,
                       nodata=nodata) as ds:
        ds.write(bands)
        if tags:
            ds.update_tags(**tags)


# -- RasterGrid -------------------------------------------------------------------------------

def test_raster_grid_convention():
    g = RasterGrid(shape=(4, 5), res=(0.5, 2.0), origin=(10.0, 20.0))
    # pixel (r, c) centre = (x0 + c*rx, y0 - r*ry): rows go south
    np.testing.assert_allclose(g.pixel_to_map([[0, 0], [4, 3]]), [[10.0, 20.0], [12.0, 14.0]])
    xy = np.random.default_rng(1).uniform(-5, 5, size=(50, 2))
    np.testing.assert_allclose(g.pixel_to_map(g.map_to_pixel(xy)), xy, atol=1e-12)
    assert g.bounds == (9.75, 13.0, 12.25, 21.0)
    assert g.contains([[9.75, 21.0], [12.26, 15.0]]).tolist() == [True, False]
    with pytest.raises(ValueError, match='resolution'):
        RasterGrid(shape=(4, 5), res=(0.0, 1.0), origin=(0, 0))
    with pytest.raises(ValueError, match='shape'):
        RasterGrid(shape=(0, 5), res=(1.0, 1.0), origin=(0, 0))


# -- windowed and resampled reads on an array map -----------------------------------------------

@pytest.fixture
def amap():
    return ReferenceMap.from_arrays(random_ortho(), ramp_dsm(), ortho_res=0.5, dsm_res=1.0,
                                    dsm_origin=(0.25, -0.25))


def test_read_ortho_windows_match_full_read(amap):
    full = amap.read_ortho(0, 0, 80, 60)
    assert full.dtype == np.uint8 and np.array_equal(full, random_ortho())
    for c0, r0, w, h in [(0, 0, 10, 7), (13, 22, 31, 17), (70, 50, 10, 10), (-5, -3, 12, 9),
                         (75, 55, 20, 20), (-10, 10, 100, 5)]:
        win = amap.read_ortho(c0, r0, w, h)
        assert win.shape == (h, w, 3)
        ref = np.zeros((h, w, 3), np.uint8)
        for r in range(h):
            for c in range(w):
                if 0 <= r0 + r < 60 and 0 <= c0 + c < 80:
                    ref[r, c] = full[r0 + r, c0 + c]
        assert np.array_equal(win, ref), (c0, r0, w, h)
    assert not amap.read_ortho(200, 200, 4, 4).any()           # entirely outside: zeros
    with pytest.raises(ValueError, match='width and height'):
        amap.read_ortho(0, 0, 0, 5)


def test_read_ortho_region_native_and_block_average(amap):
    full = amap.read_ortho(0, 0, 80, 60)
    # native GSD, aligned to pixel edges: exactly the pixels (pixel (r, c) edge at x = c*0.5 - 0.25)
    edge = lambda i: i * 0.5 - 0.25                       # noqa: E731  x of pixel i's left edge
    img, grid = amap.read_ortho_region(edge(10), -edge(30), edge(30), -edge(10), 0.5)
    assert grid.shape == (20, 20) and grid.res == (0.5, 0.5)
    np.testing.assert_allclose(grid.origin, (5.0, -5.0))
    assert np.array_equal(img, full[10:30, 10:30])
    # 2x downsampling aligned to 2x2 blocks from pixel 0 is the rounded block mean
    img2, grid2 = amap.read_ortho_region(-0.25, 0.25 - 60 * 0.5, -0.25 + 80 * 0.5, 0.25, 1.0)
    ref = np.rint(full.reshape(30, 2, 40, 2, 3).astype(np.float64).mean(axis=(1, 3)))
    assert img2.shape == (30, 40, 3) and np.array_equal(img2, ref.astype(np.uint8))
    np.testing.assert_allclose(grid2.pixel_to_map([[0, 0]])[0], (0.25, -0.25))
    # region partly outside the map: the outside part is zero, the inside part is filled
    img3, grid3 = amap.read_ortho_region(-10.25, -5.25, 4.75, 0.25, 0.5)
    cols_outside = grid3.pixel_to_map(np.stack([np.arange(30), np.zeros(30)], 1))[:, 0] < -0.25
    assert not img3[:, cols_outside].any()
    assert np.array_equal(img3[:, ~cols_outside], full[0:11, 0:10])


def test_read_ortho_region_non_integer_factor_keeps_smooth_content():
    # a linear ramp must stay the same ramp whatever the factor (no shift: area means and
    # bilinear steps of a linear function are exact, up to the uint8 rounding)
    h, w, res = 200, 250, 0.2
    ortho = np.repeat(np.tile(np.arange(w, dtype=np.uint8), (h, 1))[..., None], 3, axis=2)
    m = ReferenceMap.from_arrays(ortho, np.zeros((10, 10), np.float32), res, 6.0)
    for gsd in (0.3, 0.7, 1.1, 2.3):
        img, grid = m.read_ortho_region(5.0, -30.0, 45.0, -5.0, gsd)
        xy = grid.pixel_to_map(np.stack([np.arange(grid.width), np.zeros(grid.width)], 1))
        expected = xy[:, 0] / res                  # the ramp's value at the output centres
        assert np.max(np.abs(img[0, :, 0].astype(float) - expected)) <= 0.51, gsd
        assert grid.res == (gsd, gsd) and grid.origin[0] == pytest.approx(5.0 + gsd / 2)
    with pytest.raises(ValueError, match='gsd'):
        m.read_ortho_region(0, 0, 10, 10, 0.0)
    with pytest.raises(ValueError, match='empty region'):
        m.read_ortho_region(10, 0, 0, 10, 1.0)


def test_dsm_height_bilinear_hand_computed():
    dsm = np.array([[10.0, 20.0, 30.0],
                    [40.0, 50.0, np.nan],
                    [70.0, 80.0, 90.0]], np.float32)
    m = ReferenceMap.from_arrays(random_ortho(8, 8), dsm, 1.0, 2.0, dsm_origin=(1.0, 3.0))
    # DSM pixel (r, c) centre = (1 + 2c, 3 - 2r)
    pts = np.array([
        [1.0, 3.0],            # pixel (0,0) centre -> 10
        [2.0, 3.0],            # halfway (0,0)-(0,1) -> 15
        [1.5, 2.0],            # c=0.25, r=0.5: rows 0/1 at c=.25 -> 12.5, 42.5 -> 27.5
        [3.0, 1.0],            # pixel (1,1) centre, next to a NaN with zero weight -> 50
        [4.0, 1.0],            # halfway (1,1)-(1,2) where (1,2) is NaN -> NaN
        [5.0, -1.0],           # pixel (2,2) centre -> 90
        [5.4, -1.0],           # inside the outer half pixel: edge value held -> 90
        [6.1, -1.0],           # beyond the outer edge (x max = 6) -> NaN
        [np.nan, 0.0],         # non-finite query -> NaN
    ])
    expected = [10.0, 15.0, 27.5, 50.0, np.nan, 90.0, 90.0, np.nan, np.nan]
    np.testing.assert_allclose(m.dsm_height(pts), expected, atol=1e-9, equal_nan=True)
    assert m.dsm_height(pts.reshape(3, 3, 2)).shape == (3, 3)
    assert m.dsm_height(pts).dtype == np.float64


def test_read_dsm_region_nan_propagation_and_outside():
    dsm = ramp_dsm()
    dsm[10, 10] = np.nan
    m = ReferenceMap.from_arrays(random_ortho(), dsm, 0.5, 1.0)
    # native GSD aligned with pixel centres: same values, NaN only where the DSM is NaN
    d, grid = m.read_dsm_region(-0.5, -29.5, 39.5, 0.5, 1.0)
    assert d.dtype == np.float32 and d.shape == dsm.shape
    np.testing.assert_array_equal(d, dsm)
    # half-pixel shifted: the 4 output pixels that touch the NaN are NaN, the rest exact means
    d2, _ = m.read_dsm_region(0.0, -29.0, 39.0, 0.0, 1.0)
    nan_r, nan_c = np.nonzero(np.isnan(d2))
    assert sorted(zip(nan_r, nan_c)) == [(9, 9), (9, 10), (10, 9), (10, 10)]
    assert d2[0, 0] == pytest.approx(dsm[0:2, 0:2].mean())
    # out of the DSM -> NaN; inside, a 2x decimated read of a linear ramp equals dsm_height
    # (exact for a linear field) up to the last 2x2 block centre (x = 38.5); beyond it, within
    # the raster, the edge block's value is held (documented edge behaviour)
    d3, g3 = m.read_dsm_region(30.0, -10.0, 50.0, 0.0, 2.0)
    xy = g3.pixel_to_map(np.stack(np.meshgrid(np.arange(g3.width), np.arange(g3.height)), -1).reshape(-1, 2))
    h = m.dsm_height(xy).reshape(d3.shape)
    x = xy[:, 0].reshape(d3.shape)
    inner = x <= 38.5
    np.testing.assert_allclose(d3[inner], h[inner], rtol=1e-6)
    edge = (x > 38.5) & (x <= 39.5)
    assert edge.any() and np.all(np.abs(d3[edge] - h[edge]) <= 2.0 * 1.0 / 2 + 1e-6)  # < half an output px
    assert np.isnan(d3[x > 39.5]).all() and np.isnan(h[x > 39.5]).all()


def test_dsm_region_decimation_ignores_isolated_nodata():
    dsm = np.full((40, 40), 5.0, np.float32)
    dsm[::4, ::4] = np.nan     # one no-data sample per 4x4 block: block means stay 5
    m = ReferenceMap.from_arrays(random_ortho(), dsm, 0.5, 1.0)
    d, _ = m.read_dsm_region(-0.5, -39.5, 39.5, 0.5, 4.0)
    assert d.shape == (10, 10) and np.allclose(d, 5.0)


# -- AnyVisLoc scene on disk, the PNG memmap cache, content hash -----------------------------

def test_anyvisloc_scene_grids_and_same_pixels_as_arrays(tmp_path):
    ortho, dsm = random_ortho(), ramp_dsm()
    geo = {'crs': 'EPSG:32633', 'origin_easting': 400000.25, 'origin_northing': 5000000.75}
    write_scene(tmp_path / 's', ortho, dsm, geo=geo)
    with open_map(tmp_path / 's') as m:
        assert m.name == 'L07' and m.mode == 'aerial' and m.anchor.source == 'reference-json'
        assert m.anchor.origin_easting == 400000.25
        assert m.ortho == RasterGrid((60, 80), (0.5, 0.5), (0.0, 0.0))
        # dsm_origin_local (0.25, 0.25) is x east, y south -> map (0.25, -0.25)
        assert m.dsm == RasterGrid((30, 40), (1.0, 1.0), (0.25, -0.25))
        assert np.array_equal(m.read_ortho(0, 0, 80, 60), ortho)          # RGB, not BGR
        np.testing.assert_allclose(m.dsm_height([[0.25 + 3, -0.25 - 2]]), [dsm[2, 3]])
        assert m.ortho_cache_path is None                                  # small PNG: loaded


def test_png_memmap_cache_forced_identical_and_reused(tmp_path, caplog):
    ortho = random_ortho(90, 70, seed=3)
    write_scene(tmp_path / 's', ortho, ramp_dsm())
    cache = tmp_path / 'cache'
    with caplog.at_level(logging.INFO, logger='anyvisloc_ros.core.raster'):
        m1 = open_anyvisloc(tmp_path / 's', cache_dir=cache, memmap_threshold_px=0)
    assert m1.ortho_cache_path is not None and m1.ortho_cache_path.parent == cache
    assert 'converting' in caplog.text
    assert isinstance(m1._ortho_src.array, np.memmap)
    plain = open_anyvisloc(tmp_path / 's')
    assert np.array_equal(m1.read_ortho(-3, 5, 80, 90), plain.read_ortho(-3, 5, 80, 90))
    assert np.array_equal(m1.read_ortho(0, 0, 70, 90), ortho)
    r1, _ = m1.read_ortho_region(2, -30, 20, -3, 1.3)
    r2, _ = plain.read_ortho_region(2, -30, 20, -3, 1.3)
    assert np.array_equal(r1, r2)
    assert m1.content_hash() == plain.content_hash()       # the hash is of the PNG, not the cache
    mtime = m1.ortho_cache_path.stat().st_mtime_ns
    caplog.clear()
    with caplog.at_level(logging.INFO, logger='anyvisloc_ros.core.raster'):
        m2 = open_anyvisloc(tmp_path / 's', cache_dir=cache, memmap_threshold_px=0)
    assert 'reusing' in caplog.text and 'converting' not in caplog.text
    assert m2.ortho_cache_path == m1.ortho_cache_path and m2.ortho_cache_path.stat().st_mtime_ns == mtime
    # an edited PNG gets a fresh cache and the stale one goes
    edited = ortho.copy()
    edited[0, 0] = 255 - edited[0, 0]
    cv2.imwrite(str(tmp_path / 's' / 'aerial_map.png'), cv2.cvtColor(edited, cv2.COLOR_RGB2BGR))
    os.utime(tmp_path / 's' / 'aerial_map.png', ns=(mtime + 10**9, mtime + 10**9))
    m3 = open_anyvisloc(tmp_path / 's', cache_dir=cache, memmap_threshold_px=0)
    assert m3.ortho_cache_path != m1.ortho_cache_path
    assert np.array_equal(m3.read_ortho(0, 0, 70, 90), edited)
    assert sorted(p.name for p in cache.iterdir()) == [m3.ortho_cache_path.name]


def test_png_cache_default_dirs(tmp_path, monkeypatch):
    scene = tmp_path / 'writable'
    write_scene(scene, random_ortho(), ramp_dsm())
    m = open_anyvisloc(scene, memmap_threshold_px=0)
    assert m.ortho_cache_path.parent == scene / '.anyvisloc_cache'
    ro = tmp_path / 'readonly'
    write_scene(ro, random_ortho(seed=5), ramp_dsm())
    monkeypatch.setenv('XDG_CACHE_HOME', str(tmp_path / 'xdg'))
    ro.chmod(0o555)
    try:
        m2 = open_anyvisloc(ro, memmap_threshold_px=0)
        assert str(m2.ortho_cache_path).startswith(str(tmp_path / 'xdg'))
        assert not (ro / '.anyvisloc_cache').exists()
        assert np.array_equal(m2.read_ortho(0, 0, 80, 60), random_ortho(seed=5))
    finally:
        ro.chmod(0o755)


def test_content_hash_stable_and_sensitive(tmp_path):
    dsm = ramp_dsm()
    write_scene(tmp_path / 's', random_ortho(), dsm)
    h1 = open_map(tmp_path / 's').content_hash()
    m = open_map(tmp_path / 's')
    assert m.content_hash() == h1 == m.content_hash() and len(h1) == 64
    dsm2 = dsm.copy()
    dsm2[5, 5] += 0.01
    np.save(tmp_path / 's' / 'aerial_dsm.npy', dsm2)
    assert open_map(tmp_path / 's').content_hash() != h1
    a = ReferenceMap.from_arrays(random_ortho(), dsm, 0.5, 1.0)
    b = ReferenceMap.from_arrays(random_ortho(), dsm, 0.5, 1.0)
    c = ReferenceMap.from_arrays(random_ortho(), dsm, 0.5, 1.0, dsm_origin=(0.1, 0.0))   # grid change
    assert a.content_hash() == b.content_hash() != c.content_hash()


def test_missing_and_bad_files(tmp_path):
    with pytest.raises(FileNotFoundError, match='reference map not found'):
        open_map(tmp_path / 'nope')
    write_scene(tmp_path / 's', random_ortho(), ramp_dsm())
    (tmp_path / 's' / 'aerial_dsm.npy').unlink()
    with pytest.raises(AnyVisLocFormatError, match='dsm_path'):
        open_anyvisloc(tmp_path / 's')
    np.save(tmp_path / 's' / 'aerial_dsm.npy', np.zeros((2, 3, 4), np.float32))
    with pytest.raises(AnyVisLocFormatError, match='2-D'):
        open_anyvisloc(tmp_path / 's')
    with pytest.raises(AnyVisLocFormatError, match="no mode 'satellite'"):
        open_anyvisloc(tmp_path / 's', mode='satellite')
    with pytest.raises(FileNotFoundError, match='ortho GeoTIFF not found'):
        ReferenceMap.open_geotiff(tmp_path / 'o.tif', tmp_path / 'd.tif')
    with pytest.raises(ValueError, match='dsm_path'):
        write_geotiff(tmp_path / 'o.tif', random_ortho(), Affine(1, 0, 1000, 0, -1, 2000))
        open_map(tmp_path / 'o.tif')
    with pytest.raises(ValueError, match='uint8'):
        ReferenceMap.from_arrays(np.zeros((4, 4, 3), np.float32), np.zeros((2, 2)), 1, 1)


# -- GeoTIFF ----------------------------------------------------------------------------------

def test_geotiff_pair_matches_anyvisloc_scene(tmp_path):
    """The same rasters as a GeoTIFF pair (corner tie point) and an AnyVisLoc scene (centre
    convention) give the same map: the half-pixel is handled, decimated reads agree."""
    ortho, dsm = random_ortho(120, 160, seed=7), ramp_dsm(60, 80)
    dsm[7, 9] = -9999.0
    e0, n0 = 400000.0, 5000000.0                # outer corner of ortho pixel (0, 0)
    write_geotiff(tmp_path / 'ortho.tif', ortho, Affine(0.5, 0, e0, 0, -0.5, n0))
    write_geotiff(tmp_path / 'dsm.tif', dsm, Affine(1.0, 0, e0, 0, -1.0, n0), nodata=-9999.0)
    g = open_map(tmp_path)             # folder with ortho.tif + dsm.tif
    assert g.anchor.source == 'geotiff' and g.anchor.crs == 'EPSG:32633'
    assert (g.anchor.origin_easting, g.anchor.origin_northing) == (e0 + 0.25, n0 - 0.25)
    assert g.dsm.origin == (0.25, -0.25)
    dsm_nan = dsm.copy()
    dsm_nan[7, 9] = np.nan
    geo = {'crs': 'EPSG:32633', 'origin_easting': e0 + 0.25, 'origin_northing': n0 - 0.25}
    write_scene(tmp_path / 's', ortho, dsm_nan, geo=geo)
    a = open_map(tmp_path / 's')
    assert a.ortho == g.ortho and a.dsm == g.dsm
    assert a.anchor.to_dict() | {'source': 'geotiff'} == g.anchor.to_dict()
    assert np.array_equal(g.read_ortho(-4, 100, 50, 40), a.read_ortho(-4, 100, 50, 40))
    pts = np.random.default_rng(0).uniform([-1, -31], [80, 1], size=(500, 2))
    np.testing.assert_allclose(g.dsm_height(pts), a.dsm_height(pts), atol=1e-5, equal_nan=True)
    assert np.isnan(g.dsm_height([[9.25, -7.25]]))[0]            # nodata -9999 is NaN
    for gsd in (0.5, 0.8, 1.5, 3.0):
        ig, gg = g.read_ortho_region(3.0, -50.0, 70.0, -2.0, gsd)
        ia, ga = a.read_ortho_region(3.0, -50.0, 70.0, -2.0, gsd)
        assert gg == ga
        assert np.max(np.abs(ig.astype(int) - ia)) <= 1, gsd    # GDAL vs numpy rounding of means
        dg, _ = g.read_dsm_region(3.0, -50.0, 70.0, -2.0, gsd)
        da, _ = a.read_dsm_region(3.0, -50.0, 70.0, -2.0, gsd)
        np.testing.assert_allclose(dg, da, atol=1e-3, equal_nan=True)
        assert np.array_equal(np.isnan(dg), np.isnan(da))
    g.close()


def test_geotiff_reads_are_thread_safe(tmp_path):
    ortho = random_ortho(256, 256, seed=11)
    write_geotiff(tmp_path / 'o.tif', ortho, Affine(1, 0, 1000, 0, -1, 2000))
    write_geotiff(tmp_path / 'd.tif', ramp_dsm(64, 64), Affine(4, 0, 0, 0, -4, 0))
    with ReferenceMap.open_geotiff(tmp_path / 'o.tif', tmp_path / 'd.tif') as g:
        jobs = [(c, r) for c in range(0, 200, 25) for r in range(0, 200, 25)]
        with ThreadPoolExecutor(4) as ex:
            wins = list(ex.map(lambda cr: g.read_ortho(cr[0], cr[1], 40, 30), jobs))
        for (c, r), w in zip(jobs, wins):
            assert np.array_equal(w, ortho[r:r + 30, c:c + 40])


def test_geotiff_dsm_point_queries_all_read_paths(tmp_path, monkeypatch):
    """Small GeoTIFF DSMs are decoded once; big ones are read by bounding window or by tiles.
    All three paths must give the same heights."""
    from anyvisloc_ros.core.raster import geotiff
    dsm = np.random.default_rng(2).normal(50, 10, size=(1100, 1300)).astype(np.float32)
    dsm[500:520, 600:650] = -9999.0
    write_geotiff(tmp_path / 'o.tif', random_ortho(16, 16), Affine(100, 0, 1000, 0, -100, 2000))
    write_geotiff(tmp_path / 'd.tif', dsm, Affine(1, 0, 1000, 0, -1, 2000), nodata=-9999.0)
    pts = np.random.default_rng(3).uniform([0, -1100], [1300, 0], size=(400, 2))
    pts[:5] = [[625.2, -510.3], [0.1, -0.1], [1299.9, -1099.9], [651.0, -499.0], [3.3, -7.7]]
    pts += [-50.0, 50.0]   # offsets from the DSM's corner -> map frame (origin: ortho pixel (0,0) centre)
    heights = []
    for in_memory, window in ((10**9, 10**9), (0, 10**9), (0, 1000)):
        monkeypatch.setattr(geotiff, 'DSM_IN_MEMORY_PX', in_memory)
        monkeypatch.setattr(geotiff, 'GATHER_WINDOW_PX', window)
        with ReferenceMap.open_geotiff(tmp_path / 'o.tif', tmp_path / 'd.tif') as g:
            heights.append(g.dsm_height(pts))
    a = ReferenceMap.from_arrays(random_ortho(16, 16), np.where(dsm == -9999.0, np.nan, dsm), 100.0, 1.0,
                                 dsm_origin=(0.5 - 50, -0.5 + 50))
    expected = a.dsm_height(pts)
    assert np.isnan(expected[0]) and np.isfinite(expected[1:5]).all()
    for h in heights:
        np.testing.assert_allclose(h, expected, rtol=1e-6, equal_nan=True)


def test_geotiff_refusals(tmp_path):
    ortho = random_ortho(20, 20)
    write_geotiff(tmp_path / 'rot.tif', ortho, Affine(1.0, 0.2, 0, 0.2, -1.0, 0))
    write_geotiff(tmp_path / 'south_up.tif', ortho, Affine(1.0, 0, 1000, 0, 1.0, 2000))
    write_geotiff(tmp_path / 'ok.tif', ortho, Affine(1.0, 0, 1000, 0, -1.0, 2000))
    write_geotiff(tmp_path / 'dsm_other_crs.tif', ramp_dsm(5, 5), Affine(4, 0, 0, 0, -4, 0), crs='EPSG:32632')
    write_geotiff(tmp_path / 'geographic.tif', ortho, Affine(1e-5, 0, 10, 0, -1e-5, 45), crs='EPSG:4326')
    write_geotiff(tmp_path / 'dsm.tif', ramp_dsm(5, 5), Affine(4, 0, 0, 0, -4, 0))
    with pytest.raises(RefMapError, match='rotated'):
        ReferenceMap.open_geotiff(tmp_path / 'rot.tif', tmp_path / 'dsm.tif')
    with pytest.raises(RefMapError, match='north-up'):
        ReferenceMap.open_geotiff(tmp_path / 'south_up.tif', tmp_path / 'dsm.tif')
    with pytest.raises(RefMapError, match='differs'):
        ReferenceMap.open_geotiff(tmp_path / 'ok.tif', tmp_path / 'dsm_other_crs.tif')
    write_geotiff(tmp_path / 'dsm4326.tif', ramp_dsm(5, 5), Affine(4e-5, 0, 10, 0, -4e-5, 45),
                  crs='EPSG:4326')
    with pytest.raises(RefMapError, match='projected'):
        ReferenceMap.open_geotiff(tmp_path / 'geographic.tif', tmp_path / 'dsm4326.tif')
    write_geotiff(tmp_path / 'float_ortho.tif', ortho.astype(np.float32), Affine(1.0, 0, 1000, 0, -1.0, 2000))
    with pytest.raises(RefMapError, match='8-bit'):
        ReferenceMap.open_geotiff(tmp_path / 'float_ortho.tif', tmp_path / 'dsm.tif')


# -- the real Autzen map, both forms ----------------------------------------------------------

@pytest.fixture(scope='module')
def autzen():
    scene, tifs = AUTZEN / 'anyvisloc' / 'Scene_01', AUTZEN / 'geotiff'
    if not (scene.exists() and (tifs / 'ortho.tif').exists()):
        pytest.skip(f"shared autzen data not found under {AUTZEN}")
    a = open_map(scene)
    g = ReferenceMap.open_geotiff(tifs / 'ortho.tif', tifs / 'dsm.tif')
    yield a, g
    a.close()
    g.close()


def test_autzen_forms_agree_on_anchor_and_grids(autzen):
    a, g = autzen
    assert a.anchor.crs == 'EPSG:26910' and g.anchor.crs == 'EPSG:26910'
    assert a.anchor.origin_easting == pytest.approx(g.anchor.origin_easting, abs=1e-6)
    assert a.anchor.origin_northing == pytest.approx(g.anchor.origin_northing, abs=1e-6)
    assert a.ortho.shape == g.ortho.shape == (4336, 3146)
    np.testing.assert_allclose(a.bounds, g.bounds, atol=1e-6)
    np.testing.assert_allclose(a.dsm.origin, (0.35, -0.35), atol=1e-9)   # README: local (0.35, 0.35)
    np.testing.assert_allclose(g.dsm.origin, (0.35, -0.35), atol=1e-6)


def test_autzen_same_pixels_and_heights_at_utm_points(autzen):
    a, g = autzen
    # UTM points inside both maps (ortho and DSM cover the same area here)
    xmin, ymin, xmax, ymax = a.bounds
    e0, n0 = a.anchor.origin_easting, a.anchor.origin_northing
    rng = np.random.default_rng(42)
    en = np.stack([rng.uniform(e0 + xmin + 1, e0 + xmax - 1, 300),
                   rng.uniform(n0 + ymin + 1, n0 + ymax - 1, 300)], axis=1)
    xa, xg = a.anchor.projected_to_map(en), g.anchor.projected_to_map(en)
    pa = np.rint(a.ortho.map_to_pixel(xa)).astype(int)
    pg = np.rint(g.ortho.map_to_pixel(xg)).astype(int)
    assert np.array_equal(pa, pg)
    va = np.stack([a.read_ortho(c, r, 1, 1)[0, 0] for c, r in pa])
    vg = np.stack([g.read_ortho(c, r, 1, 1)[0, 0] for c, r in pg])
    assert np.array_equal(va, vg) and va.std() > 10                 # real, varied content
    ha, hg = a.dsm_height(xa), g.dsm_height(xg)
    assert np.isfinite(ha).all() and np.all((ha > 100) & (ha < 200))  # Eugene, OR: ~120-180 m NAVD88
    np.testing.assert_allclose(ha, hg, atol=1e-3)


def test_autzen_region_reads_agree(autzen):
    a, g = autzen
    box = (200.0, -1100.0, 500.0, -800.0)
    ia, ga = a.read_ortho_region(*box, 1.0)
    ig, gg = g.read_ortho_region(*box, 1.0)
    assert ga == gg and ia.shape == (300, 300, 3)
    assert np.mean(np.abs(ia.astype(int) - ig)) < 0.1 and np.max(np.abs(ia.astype(int) - ig)) <= 2
    da, _ = a.read_dsm_region(*box, 2.0)
    dg, _ = g.read_dsm_region(*box, 2.0)
    np.testing.assert_allclose(da, dg, atol=1e-3)
