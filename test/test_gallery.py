"""The gallery (core/gallery.py): tile sizes, coverage, tile georeferencing, and a cache that is
never silently reused when stale or corrupt.

No ONNX model is needed: the global descriptor is :class:`ThumbnailDescriptor`, a downsampled
grey image (a legitimate, deterministic descriptor, weak but enough for these tests).
"""
from __future__ import annotations

import logging
import math
import zipfile

import numpy as np
import pytest

from helpers import ThumbnailDescriptor  # noqa: E402
from anyvisloc_ros.config import GalleryConfig, build_config
from anyvisloc_ros.core.features import FeatureConfig, create_extractor
from anyvisloc_ros.core.gallery import (CACHE_VERSION, OBLIQUE_FOOTPRINT_FACTOR, Gallery, GalleryCacheError,
                                        plan_levels, read_tile, tile_centres)
from anyvisloc_ros.core.gallery_build import build_gallery
from anyvisloc_ros.core.refmap import ReferenceMap
from anyvisloc_ros.tools.bench.benchkit import procedural_texture

MAP_PX, MAP_GSD = 320, 0.5      # 160 m square


def make_map(seed: int = 5, touch: bool = False) -> ReferenceMap:
    ortho = procedural_texture(MAP_PX, MAP_PX, seed=seed)
    if touch:   # one pixel differs: a different map
        ortho[10, 10] ^= 1
    yy, xx = np.mgrid[0:80, 0:80] / 80.0
    dsm = (2.0 * np.sin(2 * np.pi * xx) + 1.5 * np.cos(2 * np.pi * yy) + 12.0).astype(np.float32)
    return ReferenceMap.from_arrays(ortho, dsm, MAP_GSD, 2.0, name='gtest')


def gallery_cfg(tmp_path=None, **over) -> GalleryConfig:
    g = {'altitude_min_m': 45.0, 'altitude_max_m': 80.0, 'hfov_deg': 60.0, 'tile_px': 128,
         'cache_local_features': False, **over}
    if tmp_path is not None:
        g['cache_dir'] = str(tmp_path)
    return build_config({'gallery': g}).gallery


@pytest.fixture(scope='module')
def refmap() -> ReferenceMap:
    return make_map()


# --------------------------------------------------------------------------------------------
# tiling

def test_plan_levels_steps_by_sqrt2_from_nadir_footprint_to_cap(refmap):
    cfg = gallery_cfg()
    levels = plan_levels(refmap, cfg)
    span = 2 * math.tan(math.radians(cfg.hfov_deg) / 2)
    xmin, ymin, xmax, ymax = refmap.bounds
    cap = min(cfg.altitude_max_m * span * OBLIQUE_FOOTPRINT_FACTOR, xmax - xmin, ymax - ymin)
    sizes = np.array([lv.size_m for lv in levels])
    assert sizes[0] == pytest.approx(cfg.altitude_min_m * span)
    assert sizes[-1] == pytest.approx(cap), "the largest tile is the oblique footprint or the map, whichever is less"
    ratios = sizes[1:] / sizes[:-1]
    np.testing.assert_allclose(ratios[:-1], math.sqrt(2), rtol=1e-9)
    assert 1.0 < ratios[-1] <= math.sqrt(2) + 1e-9
    assert [lv.index for lv in levels] == list(range(len(levels)))
    for lv in levels:
        assert lv.tile_px % 32 == 0 and 32 <= lv.tile_px <= cfg.tile_px
        assert lv.stride_m == pytest.approx(lv.size_m * (1 - cfg.overlap))
        assert lv.gsd == pytest.approx(lv.size_m / lv.tile_px)


def test_plan_levels_caps_at_the_oblique_footprint_on_a_large_map():
    big = ReferenceMap.from_arrays(np.zeros((4000, 4000, 3), np.uint8), np.zeros((10, 10), np.float32), 0.5, 200.0)
    cfg = gallery_cfg(altitude_min_m=50.0, altitude_max_m=100.0)
    levels = plan_levels(big, cfg)
    span = 2 * math.tan(math.radians(cfg.hfov_deg) / 2)
    assert levels[-1].size_m == pytest.approx(100.0 * span * OBLIQUE_FOOTPRINT_FACTOR)
    assert levels[0].size_m == pytest.approx(50.0 * span)
    assert all(lv.size_m < 2000.0 for lv in levels)
    assert plan_levels(big, gallery_cfg(altitude_min_m=50.0, altitude_max_m=100.0, max_levels=2))[-1].index == 1


def test_tiles_cover_the_map_with_half_overlap(refmap):
    cfg = gallery_cfg()
    xmin, ymin, xmax, ymax = refmap.bounds
    gx, gy = np.meshgrid(np.linspace(xmin, xmax, 97), np.linspace(ymin, ymax, 97))
    probe = np.stack([gx.ravel(), gy.ravel()], axis=1)
    for lv in plan_levels(refmap, cfg):
        c = tile_centres(refmap, lv)
        half = lv.size_m / 2 + 1e-9
        # every map point lies inside some tile of this level
        inside = np.all(np.abs(probe[:, None, :] - c[None, :, :]) <= half, axis=2).any(axis=1)
        assert inside.all(), f"level {lv.index}: {np.sum(~inside)} map points in no tile"
        # tiles stay inside the map (edge tiles are pulled in)
        assert np.all(c[:, 0] - half >= xmin - 1e-6) and np.all(c[:, 0] + half <= xmax + 1e-6)
        assert np.all(c[:, 1] - half >= ymin - 1e-6) and np.all(c[:, 1] + half <= ymax + 1e-6)
        # a regular grid, north row first, neighbours no further apart than the 50 % stride
        xs, ys = np.unique(c[:, 0]), np.unique(c[:, 1])
        assert len(c) == len(xs) * len(ys) and c[0, 1] == ys.max()
        for axis_vals in (xs, ys):
            if len(axis_vals) > 1:
                steps = np.diff(axis_vals)
                assert np.all(steps <= lv.stride_m + 1e-9), f"level {lv.index}: gap {steps.max():.2f} > stride"
                np.testing.assert_allclose(steps, steps[0], rtol=1e-9)   # evenly spaced


def test_tile_grid_agrees_with_read_ortho_region(refmap, tmp_path):
    cfg = gallery_cfg(tmp_path)
    g = build_gallery(refmap, cfg, ThumbnailDescriptor(), progress=False)
    rng = np.random.default_rng(0)
    for tid in [0, len(g) - 1, *rng.choice(len(g), 6, replace=False)]:
        lv = g.levels[int(g.level_of[tid])]
        bounds = g.tile_bounds(tid)
        img, grid = refmap.read_ortho_region(*bounds, lv.gsd)
        tg = g.tile_grid(tid)
        assert tg.shape == grid.shape == (lv.tile_px, lv.tile_px)
        np.testing.assert_allclose(tg.res, grid.res, rtol=1e-12)
        np.testing.assert_allclose(tg.origin, grid.origin, atol=1e-9)
        np.testing.assert_allclose(tg.bounds, bounds, atol=1e-9)
        # and the tile image is that region, pixel for pixel
        assert np.array_equal(read_tile(refmap, g.centres[tid], lv), img)
        # the tile centre pixel is the tile centre
        np.testing.assert_allclose(tg.pixel_to_map([(lv.tile_px - 1) / 2] * 2), g.centres[tid], atol=1e-9)


# --------------------------------------------------------------------------------------------
# the cache

def _arrays(g: Gallery) -> dict:
    return {k: getattr(g, k) for k in ('centres', 'heights', 'level_of', 'descriptors', 'kp_offsets', 'keypoints',
                                       'scores', 'local_desc', 'vlad_centroids')}


def assert_same_gallery(a: Gallery, b: Gallery):
    assert a.key == b.key and a.levels == b.levels and a.feature_kind == b.feature_kind
    for name, va in _arrays(a).items():
        vb = getattr(b, name)
        if va is None:
            assert vb is None, name
        else:
            assert vb is not None and va.dtype == vb.dtype, name
            assert np.array_equal(va, vb, equal_nan=va.dtype.kind == 'f'), name


@pytest.fixture(scope='module')
def feature_gallery(refmap, tmp_path_factory):
    """A gallery with cached SIFT features (built once; tests copy its file)."""
    path = tmp_path_factory.mktemp('gal') / 'with_features.npz'
    ext = create_extractor('sift', FeatureConfig(max_size=None, top_k=256))
    g = build_gallery(refmap, gallery_cfg(cache_local_features=True), ThumbnailDescriptor(), ext,
                      cache_path=path, progress=False)
    return g, path, ext


def test_cache_round_trip_with_features(refmap, feature_gallery):
    g, path, ext = feature_gallery
    assert g.has_features and g.key.extractor_id and g.feature_kind == 'sift'
    assert g.key.version == CACHE_VERSION and g.key.map_hash == refmap.content_hash()
    loaded = Gallery.load(path, expected=g.key)
    assert_same_gallery(g, loaded)
    assert loaded.manifest() == g.manifest()
    # cached tile features are the extractor's output on the tile image, stored strongest first
    tid = len(g) // 2
    f = loaded.tile_features(tid)
    direct = ext.extract(read_tile(refmap, g.centres[tid], g.levels[int(g.level_of[tid])]))
    direct = direct.subset(np.argsort(-direct.scores, kind='stable'))
    assert len(f) > 10 and np.all(np.diff(f.scores) <= 0)
    np.testing.assert_allclose(f.keypoints, direct.keypoints, atol=1e-4)
    top = loaded.tile_features(tid, limit=10)     # the shortlist screen's slice: the 10 strongest
    assert len(top) == 10 and np.array_equal(top.keypoints, direct.top(10).keypoints)
    assert len(loaded.tile_features(tid, limit=10 ** 6)) == len(f)
    np.testing.assert_allclose(f.descriptors, direct.descriptors, atol=2e-3)  # cached as float16
    # descriptors are L2-normalized, and heights are the DSM at the tile centres
    np.testing.assert_allclose(np.linalg.norm(loaded.descriptors, axis=1), 1.0, atol=1e-5)
    np.testing.assert_allclose(loaded.heights, refmap.dsm_height(loaded.centres), atol=1e-9)


def test_an_older_cache_with_unsorted_features_loads_strongest_first(tmp_path, feature_gallery):
    import dataclasses

    g, _, _ = feature_gallery
    rng = np.random.default_rng(0)
    perm = np.concatenate([a + rng.permutation(b - a) for a, b in zip(g.kp_offsets[:-1], g.kp_offsets[1:])])
    old = dataclasses.replace(g, keypoints=g.keypoints[perm], scores=g.scores[perm], local_desc=g.local_desc[perm])
    path = old.save(tmp_path / 'old.npz')
    loaded = Gallery.load(path, expected=g.key)
    for tid in range(len(g)):
        a, b = loaded.tile_features(tid), g.tile_features(tid)
        assert np.all(np.diff(a.scores) <= 0)
        np.testing.assert_array_equal(np.sort(a.scores), np.sort(b.scores))
    tid = int(np.argmax(np.diff(g.kp_offsets)))
    np.testing.assert_array_equal(loaded.tile_features(tid, limit=5).scores, g.tile_features(tid, limit=5).scores)


def test_cache_needs_no_pickle(feature_gallery):
    _, path, _ = feature_gallery
    with np.load(path, allow_pickle=False) as z:
        for k in z.files:
            a = z[k]
            assert a.dtype != object, f"{k} is an object array"


def test_second_build_loads_the_cache(refmap, tmp_path, caplog):
    cfg = gallery_cfg(tmp_path)
    d1 = ThumbnailDescriptor()
    g1 = build_gallery(refmap, cfg, d1, progress=False)
    files = list(tmp_path.glob('*.npz'))
    assert len(files) == 1 and d1.calls == len(g1)
    before = files[0].read_bytes()
    d2 = ThumbnailDescriptor()
    with caplog.at_level(logging.INFO, logger='anyvisloc_ros.core'):
        g2 = build_gallery(refmap, cfg, d2, progress=False)
    assert d2.calls == 0, "a matching cache was rebuilt"
    assert 'loaded' in caplog.text
    assert files[0].read_bytes() == before
    assert_same_gallery(g1, g2)


def _build_into(path, refmap, cfg, desc, caplog):
    caplog.clear()
    with caplog.at_level(logging.INFO, logger='anyvisloc_ros.core'):
        return build_gallery(refmap, cfg, desc, cache_path=path, progress=False)


@pytest.mark.parametrize('change', ['descriptor', 'tiling', 'map', 'tile_px'])
def test_stale_cache_is_rebuilt(refmap, tmp_path, caplog, change):
    path = tmp_path / 'gallery.npz'
    cfg = gallery_cfg()
    old = _build_into(path, refmap, cfg, ThumbnailDescriptor(), caplog)
    old_bytes = path.read_bytes()
    m2, cfg2, desc2 = refmap, cfg, ThumbnailDescriptor()
    if change == 'descriptor':
        desc2 = ThumbnailDescriptor(side=8)              # new model_id and different vectors
    elif change == 'tiling':
        cfg2 = gallery_cfg(overlap=0.6)
    elif change == 'map':
        m2 = make_map(touch=True)
    else:
        cfg2 = gallery_cfg(tile_px=160)
        if plan_levels(refmap, cfg2) == plan_levels(refmap, cfg):
            pytest.skip("tile_px change does not change this map's levels")
    new = _build_into(path, m2, cfg2, desc2, caplog)
    assert desc2.calls == len(new), "the stale cache was used instead of rebuilt"
    field = {'descriptor': 'descriptor_id', 'tiling': 'tiling', 'map': 'map_hash', 'tile_px': 'tiling'}[change]
    assert 'stale' in caplog.text and field in caplog.text and 'rebuilding' in caplog.text
    assert getattr(new.key, field) != getattr(old.key, field)
    assert path.read_bytes() != old_bytes
    assert Gallery.load(path).key == new.key          # the file now holds the new gallery
    with pytest.raises(GalleryCacheError, match=field):
        Gallery.load(path, expected=old.key)


def _rewrite_npz(path, drop=(), replace=None):
    with np.load(path, allow_pickle=False) as z:
        data = {k: z[k] for k in z.files if k not in drop}
    data.update(replace or {})
    np.savez(path, **data)


CORRUPTIONS = {
    'truncated': lambda p: p.write_bytes(p.read_bytes()[: len(p.read_bytes()) // 2]),
    'truncated_tail': lambda p: p.write_bytes(p.read_bytes()[:-200]),
    'garbage': lambda p: p.write_bytes(b'not a zip file at all' * 10),
    'empty': lambda p: p.write_bytes(b''),
    'no_descriptors': lambda p: _rewrite_npz(p, drop=('descriptors',)),
    'no_key': lambda p: _rewrite_npz(p, drop=('key',)),
    'no_keypoints': lambda p: _rewrite_npz(p, drop=('keypoints',)),
    'no_kp_offsets': lambda p: _rewrite_npz(p, drop=('kp_offsets',)),
    'short_descriptors': lambda p: _rewrite_npz(p, replace={'descriptors': np.load(p)['descriptors'][:-1]}),
    'nan_descriptors': lambda p: _rewrite_npz(p, replace={'descriptors': np.full_like(np.load(p)['descriptors'],
                                                                                      np.nan)}),
    'bad_level_of': lambda p: _rewrite_npz(p, replace={'level_of': np.load(p)['level_of'] + 50}),
    'bad_key_json': lambda p: _rewrite_npz(p, replace={'key': np.array('{"version": 3')}),
}


@pytest.mark.parametrize('kind', sorted(CORRUPTIONS))
def test_corrupt_cache_is_detected_and_rebuilt(refmap, feature_gallery, tmp_path, caplog, kind):
    good, src, ext = feature_gallery
    path = tmp_path / 'gallery.npz'
    path.write_bytes(src.read_bytes())
    CORRUPTIONS[kind](path)
    with pytest.raises(GalleryCacheError):
        Gallery.load(path, expected=good.key)
    desc = ThumbnailDescriptor()
    caplog.clear()
    with caplog.at_level(logging.INFO, logger='anyvisloc_ros.core'):
        g = build_gallery(refmap, gallery_cfg(cache_local_features=True), desc, ext, cache_path=path, progress=False)
    assert desc.calls == len(good), "a corrupt cache was used instead of rebuilt"
    assert 'rebuilding' in caplog.text
    assert_same_gallery(good, g)
    assert_same_gallery(good, Gallery.load(path, expected=good.key))


def test_save_is_atomic_and_leaves_no_temp_files(refmap, tmp_path):
    g = build_gallery(refmap, gallery_cfg(), ThumbnailDescriptor(), cache_path=tmp_path / 'a.npz', progress=False)
    g.save(tmp_path / 'sub' / 'b.npz')
    # a.npz.lock: the build lock beside a built cache (docs/design.md, Gallery cache)
    assert sorted(p.name for p in tmp_path.rglob('*') if p.is_file()) == ['a.npz', 'a.npz.lock', 'b.npz']
    assert zipfile.is_zipfile(tmp_path / 'sub' / 'b.npz')


def test_gallery_queries(refmap, tmp_path):
    g = build_gallery(refmap, gallery_cfg(), ThumbnailDescriptor(), cache_path=tmp_path / 'g.npz', progress=False)
    sizes = [lv.size_m for lv in g.levels]
    for i, s in enumerate(sizes):
        assert g.level_for_size(s) == i
        assert g.level_for_size(s * 1.04) == i and g.level_for_size(s / 1.04) == i
    assert g.level_for_size(1.0) == 0 and g.level_for_size(1e6) == len(sizes) - 1
    c = g.centres[5]
    near = g.tiles_near(c, 1.0)
    assert 5 in near and np.all(np.linalg.norm(g.centres[near] - c, axis=1) <= 1.0)
    lvl = g.tiles_near(c, 50.0, level=1)
    assert len(lvl) and np.all(g.level_of[lvl] == 1)
    assert sum(len(g.tiles_of_level(i)) for i in range(len(g.levels))) == len(g)
    np.testing.assert_allclose(g.sizes_m, np.array(sizes)[g.level_of])
    with pytest.raises(GalleryCacheError):
        g.tile_features(0)     # built without local features


def test_a_build_names_the_other_caches_of_its_map(refmap, tmp_path, caplog):
    """Cache files are named by key: a new tiling leaves the old file; the build says so, and
    deletes nothing."""
    build_gallery(refmap, gallery_cfg(tmp_path), ThumbnailDescriptor(), progress=False)
    (first,) = tmp_path.glob('gallery_*.npz')
    caplog.clear()
    with caplog.at_level(logging.INFO, logger='anyvisloc_ros.core'):
        build_gallery(refmap, gallery_cfg(tmp_path, overlap=0.6), ThumbnailDescriptor(), progress=False)
    assert len(list(tmp_path.glob('gallery_*.npz'))) == 2 and first.exists()
    assert 'not used by this configuration' in caplog.text and first.name in caplog.text
