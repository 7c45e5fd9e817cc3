"""The procedural town generator: determinism, the scene-folder contract, real heights in the DSM,
flat low water, the satellite mode's GSD / DSM / misregistration, seamless block rendering, and
enough texture for local feature matchers.  Small maps (256-512 px) keep it fast.
"""
from __future__ import annotations

import dataclasses
import json
import math

import cv2
import numpy as np
import pytest

from anyvisloc_ros.data.anyvisloc import read_reference
from anyvisloc_ros.data.synthetic.layout import seg_dist
from anyvisloc_ros.data.synthetic.lighting import shadow_mask
from anyvisloc_ros.data.synthetic.town import (MODES, TownSpec, Window, generate_town, make_layout, rasterize,
                                               rasterize_window, sun_step)

SPEC = TownSpec(seed=3, size_px=384)


@pytest.fixture(scope='module')
def scene(tmp_path_factory):
    out = tmp_path_factory.mktemp('town') / 'L01'
    generate_town(SPEC, out)
    return out


@pytest.fixture(scope='module')
def layout():
    return make_layout(SPEC)


def _files(folder):
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir())}


def test_same_seed_same_bytes_different_seed_different(scene, tmp_path):
    again = generate_town(SPEC, tmp_path / 'again')
    a, b = _files(scene), _files(again)
    assert sorted(a) == sorted(b)
    for name in a:
        assert a[name] == b[name], f"{name} differs between two runs with the same seed"
    other = generate_town(dataclasses.replace(SPEC, seed=4), tmp_path / 'other')
    assert (other / 'aerial_map.png').read_bytes() != a['aerial_map.png']
    assert not np.array_equal(np.load(other / 'aerial_dsm.npy'), np.load(scene / 'aerial_dsm.npy'))


def test_scene_folder_has_both_modes_as_specified(scene):
    ref = read_reference(scene)
    assert ref.scene_id == 'L01' and set(ref.modes) == set(MODES)
    extent = SPEC.size_px * SPEC.gsd
    expect = {'aerial': (SPEC.gsd, SPEC.dsm_gsd), 'satellite': (SPEC.satellite_gsd, SPEC.satellite_dsm_gsd)}
    for name, (gsd, dsm_gsd) in expect.items():
        m = ref.mode(name)
        assert m.map_resolution == pytest.approx((gsd, gsd))
        assert m.dsm_resolution == pytest.approx((dsm_gsd, dsm_gsd))
        k = round(dsm_gsd / gsd)
        assert m.map_origin_local == (0.0, 0.0)
        assert m.dsm_origin_local == pytest.approx(((k - 1) / 2 * gsd,) * 2)
        img = cv2.imread(str(m.map_path), cv2.IMREAD_UNCHANGED)
        n = round(extent / gsd)
        assert img.shape == (n, n, 3)
        dsm = np.load(m.dsm_path, mmap_mode='r')
        assert dsm.dtype == np.float32 and dsm.shape == (math.ceil(n / k),) * 2
        assert np.isfinite(dsm).all()
        facade = cv2.imread(str(scene / m.extra['facade_path']), cv2.IMREAD_UNCHANGED)
        style = cv2.imread(str(scene / m.extra['facade_style_path']), cv2.IMREAD_UNCHANGED)
        assert facade.shape == (n, n, 3) and style.shape == (n, n)
        assert (style > 0).any() and ((style > 0) == facade.any(axis=2)).mean() > 0.99
    # the satellite DSM is the block mean of the fine one (30 m cells), not an independent field
    sat = np.load(ref.mode('satellite').dsm_path)
    assert sat.shape == (math.ceil(extent / 30.0),) * 2
    assert ref.geo['crs'].startswith('EPSG:') and ref.geo['synthetic'] is True
    raw = json.loads(ref.path.read_text())
    assert raw['synthetic']['spec']['seed'] == SPEC.seed
    assert set(raw['synthetic']['facade_styles']) >= {str(v) for v in np.unique(style) if v}


def _dsm_at(dsm, gsd, k, x, y):
    """DSM value at local (x, y) metres for a DSM of k-map-pixel cells (nearest cell)."""
    r = int(np.clip(round((y - (k - 1) / 2 * gsd) / (k * gsd)), 0, dsm.shape[0] - 1))
    c = int(np.clip(round((x - (k - 1) / 2 * gsd) / (k * gsd)), 0, dsm.shape[1] - 1))
    return float(dsm[r, c])


def test_dsm_has_building_heights_and_facades(scene, layout):
    dsm = np.load(scene / 'aerial_dsm.npy')
    facade = cv2.cvtColor(cv2.imread(str(scene / 'aerial_facade.png')), cv2.COLOR_BGR2RGB)
    style = cv2.imread(str(scene / 'aerial_facade_style.png'), cv2.IMREAD_UNCHANGED)
    extent = SPEC.size_px * SPEC.gsd
    checked, isolated = 0, []
    for b in layout.buildings:
        x, y = b.centre
        if not (3 < x < extent - 3 and 3 < y < extent - 3) or b.height < 4.0:
            continue
        ground = float(layout.terrain.at(x, y))
        roof = _dsm_at(dsm, SPEC.gsd, 2, x, y)
        assert roof - ground >= 4.0, f"building {b.id}: roof {roof:.1f} m only {roof - ground:.1f} m above ground"
        assert roof == pytest.approx(b.base_z + b.height, abs=1.0) or roof > b.base_z + b.height
        r, c = round(y / SPEC.gsd), round(x / SPEC.gsd)
        others = [o for o in layout.buildings if o is not b and np.hypot(o.centre[0] - x, o.centre[1] - y)
                  < (o.length + b.length) / 2]
        if not others:   # where footprints are near each other the raster holds the nearer one's
            isolated.append(tuple(facade[r, c]) == b.facade_colour and style[r, c] == b.style_id)
        checked += 1
    assert checked >= 3, "the test town should hold several buildings"
    assert len(isolated) >= 2 and all(isolated), f"facade / style rasters at isolated buildings: {isolated}"
    # the DSM is 2.5D: gentle terrain relief, and roofs well above it
    assert np.percentile(dsm, 99) - np.percentile(dsm, 1) > 5.0


def test_building_height_range_of_a_full_town():
    buildings = make_layout(TownSpec(seed=1)).buildings
    # houses and larger (garages and garden sheds are small and low on purpose)
    heights = np.array([b.height for b in buildings if b.length >= 7.0])
    assert len(heights) > 100
    assert np.percentile(heights, 5) >= 4.0 and heights.max() >= 25.0
    assert {b.roof for b in buildings} == {'flat', 'gable', 'hip'}
    assert len({b.roof_colour for b in buildings}) > 50 and len({b.style_id for b in buildings}) >= 4


def test_water_is_flat_and_below_the_land(scene, layout):
    dsm = np.load(scene / 'aerial_dsm.npy')
    gsd, k = SPEC.gsd, 2
    ys, xs = np.mgrid[0:dsm.shape[0], 0:dsm.shape[1]]
    px = np.stack([xs.ravel(), ys.ravel()], 1) * (k * gsd) + (k - 1) / 2 * gsd
    assert layout.water, "every town has a river or a pond"
    found = 0
    for wb in layout.water:
        if wb.kind == 'river':
            inside = seg_dist(px, wb.points) < wb.width / 2 - 1.5
        else:
            from matplotlib.path import Path as MPath
            c = wb.points.mean(0)
            inside = MPath(c + (wb.points - c) * 0.8).contains_points(px)
        vals = dsm.ravel()[inside]
        if len(vals) < 20:
            continue
        found += 1
        assert np.allclose(vals, wb.level, atol=1e-4), "water surface must be flat at its level"
        land = np.median(dsm)
        assert wb.level < land - 1.0, f"water level {wb.level:.2f} not below the land ({land:.2f})"
    assert found >= 1


@pytest.mark.parametrize('seed', [0, 1, 2, 5, 11])
def test_misregistration_is_one_to_three_metres(seed):
    dx, dy = TownSpec(seed=seed).resolved_shift()
    assert 1.0 <= math.hypot(dx, dy) <= 3.0
    assert TownSpec(seed=seed, satellite_shift_m=(0.5, -2.0)).resolved_shift() == (0.5, -2.0)


def test_satellite_content_is_shifted_by_the_recorded_amount(tmp_path):
    spec = TownSpec(seed=3, size_px=512, satellite_shift_m=(2.0, -1.2))
    layout = make_layout(spec)
    aer, _, _ = rasterize(layout, spec, mode='aerial')
    sat, _, _ = rasterize(layout, spec, mode='satellite')
    n = sat.shape[0]
    # aerial resampled to the satellite grid (pixel centres agree to 0.075 m)
    a = cv2.resize(cv2.cvtColor(aer, cv2.COLOR_RGB2GRAY), (n, n), interpolation=cv2.INTER_AREA)
    s = cv2.cvtColor(sat, cv2.COLOR_RGB2GRAY)
    a = cv2.Laplacian(cv2.GaussianBlur(a.astype(np.float32), (0, 0), 1.0), cv2.CV_32F)
    s = cv2.Laplacian(cv2.GaussianBlur(s.astype(np.float32), (0, 0), 1.0), cv2.CV_32F)
    win = cv2.createHanningWindow((n, n), cv2.CV_32F)
    (sx, sy), _ = cv2.phaseCorrelate(s, a, win)
    # satellite pixel p shows the world at p + shift: the aerial content sits +shift/gsd further on
    assert (sx * spec.satellite_gsd, sy * spec.satellite_gsd) == pytest.approx((2.0, -1.2), abs=0.35)


def test_block_rendering_equals_whole_map():
    spec = TownSpec(seed=7, size_px=320)
    layout = make_layout(spec)
    for mode in MODES:
        whole = rasterize_window(layout, spec, None, mode)
        n = spec.mode_size_px(mode)
        cuts = [0, n // 3 + 5, 2 * n // 3 - 3, n]
        for r0, r1 in zip(cuts[:-1], cuts[1:]):
            for c0, c1 in zip(cuts[:-1], cuts[1:]):
                part = rasterize_window(layout, spec, Window(r0, c0, r1 - r0, c1 - c0), mode)
                sl = (slice(r0, r1), slice(c0, c1))
                assert np.array_equal(part.rgb, whole.rgb[sl]), f"{mode} rgb window {(r0, c0)}"
                assert np.array_equal(part.dsm, whole.dsm[sl]), f"{mode} dsm window {(r0, c0)}"
                assert np.array_equal(part.facade, whole.facade[sl])
                assert np.array_equal(part.facade_style, whole.facade_style[sl])


def test_streamed_blocks_write_the_same_scene(scene, tmp_path):
    """block_px smaller than the map takes the bounded-memory path (row-streamed PNGs)."""
    out = generate_town(SPEC, tmp_path / 'blocks', block_px=150)
    for mode in MODES:
        for name in (f'{mode}_map.png', f'{mode}_facade.png', f'{mode}_facade_style.png'):
            a = cv2.imread(str(scene / name), cv2.IMREAD_UNCHANGED)
            b = cv2.imread(str(out / name), cv2.IMREAD_UNCHANGED)
            assert b is not None and np.array_equal(a, b), name
        assert np.array_equal(np.load(scene / f'{mode}_dsm.npy'), np.load(out / f'{mode}_dsm.npy'))


def test_geotiff_option(scene, tmp_path):
    rasterio = pytest.importorskip('rasterio')
    out = generate_town(SPEC, tmp_path / 'tif', map_format='geotiff', block_px=200)
    ref = read_reference(out)
    m = ref.mode('aerial')
    assert m.map_path.suffix == '.tif'
    png = cv2.imread(str(scene / 'aerial_map.png'))
    assert np.array_equal(cv2.imread(str(m.map_path)), png)
    with rasterio.open(m.map_path) as ds:
        assert ds.crs.to_string() == ref.geo['crs']
        assert ds.profile.get('tiled') and ds.count == 3
        # pixel (0, 0) centre is the geo origin
        x, y = ds.xy(0, 0)
        assert (x, y) == pytest.approx((ref.geo['origin_easting'], ref.geo['origin_northing']))
        window = ds.read(window=((100, 164), (50, 114)))
    assert np.array_equal(window.transpose(1, 2, 0), png[100:164, 50:114, ::-1])


def test_enough_texture_for_feature_matchers():
    spec = TownSpec(seed=2, size_px=512)
    layout = make_layout(spec)
    sift = cv2.SIFT_create()
    for mode in MODES:
        rgb, _, _ = rasterize(layout, spec, mode=mode)
        grey = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
        n = grey.shape[0]
        counts = [len(sift.detect(grey[r:r + 256, c:c + 256], None))
                  for r in range(0, n - 255, 128) for c in range(0, n - 255, 128)]
        assert np.mean(np.array(counts) > 150) >= 0.8, f"{mode}: SIFT keypoints per 256 px window {counts}"
        gx = cv2.Sobel(grey, cv2.CV_32F, 1, 0)
        gy = cv2.Sobel(grey, cv2.CV_32F, 0, 1)
        energy = np.hypot(gx, gy)
        t = 32
        tiles = energy[:n // t * t, :n // t * t].reshape(n // t, t, n // t, t).mean(axis=(1, 3))
        assert np.mean(tiles > 8.0) >= 0.97, f"{mode}: near-uniform tiles {np.sum(tiles <= 8.0)}"
        std = grey[:n // t * t, :n // t * t].reshape(n // t, t, n // t, t).std(axis=(1, 3))
        assert std.min() > 2.0, f"{mode}: a perfectly uniform {t} px tile"


def test_shadow_falls_away_from_the_sun():
    g = 0.25
    dsm = np.zeros((400, 400), np.float32)
    dsm[190:210, 190:210] = 20.0                     # a 5 m x 5 m tower, 20 m tall
    step, az = sun_step(225.0)                       # sun in the south-west
    assert step == (-1, 1) and az == pytest.approx(225.0)
    drop = math.hypot(*step) * g * math.tan(math.radians(45.0))
    sh = shadow_mask(dsm, step, int(math.ceil(20.0 / drop)), drop)
    d = int(10.0 / (g * math.sqrt(2)))               # 10 m along the diagonal, in pixels per axis
    assert sh[190 - d, 209 + d] == 1.0               # north-east of the tower: shadow
    assert sh[209 + d, 190 - d] == 0.0               # south-west: lit
    far = int(25.0 / (g * math.sqrt(2)))
    assert sh[190 - far, 209 + far] == 0.0           # beyond height / tan(elevation): lit again
    assert sh[190:210, 190:210].max() == 0.0         # the roof itself is lit


def test_bad_spec_and_window_are_refused():
    with pytest.raises(ValueError, match='dsm_gsd'):
        TownSpec(gsd=0.25, dsm_gsd=0.6)
    with pytest.raises(ValueError, match='satellite_dsm_gsd'):
        TownSpec(satellite_gsd=0.4, satellite_dsm_gsd=29.0)
    spec = TownSpec(seed=0, size_px=64)
    layout = make_layout(spec)
    with pytest.raises(ValueError, match='outside'):
        rasterize(layout, spec, (0, 0, 65, 10))
    with pytest.raises(ValueError, match='mode'):
        rasterize(layout, spec, None, 'drone')
    with pytest.raises(ValueError, match='layout was made'):
        rasterize(layout, dataclasses.replace(spec, seed=1))
