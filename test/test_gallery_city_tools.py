"""The city benchmarks' own parts (tools/bench/citykit.py, tools/bench/scale.py): the upsampled city map
lies where the town it comes from lies, and a scaled gallery is made of the city's real tiles."""
from __future__ import annotations

import numpy as np
import pytest

from helpers import ThumbnailDescriptor  # noqa: E402
from anyvisloc_ros.core.features import FeatureConfig, create_extractor
from anyvisloc_ros.core.gallery import Gallery
from anyvisloc_ros.core.gallery_build import build_gallery
from anyvisloc_ros.data.maps import open_map
from anyvisloc_ros.tools.bench.citykit import CitySpec, make_city
from anyvisloc_ros.tools.bench.scale import COPY_STEP_M, scaled_cache
from test_gallery import gallery_cfg, make_map


@pytest.fixture(scope='module')
def small(tmp_path_factory):
    ext = create_extractor('sift', FeatureConfig(max_size=None, top_k=32))
    return build_gallery(make_map(), gallery_cfg(cache_local_features=True), ThumbnailDescriptor(), ext,
                         cache_path=tmp_path_factory.mktemp('g') / 'g.npz', progress=False)


def test_a_larger_scaled_gallery_repeats_every_tile_a_step_east(small, tmp_path):
    n0 = len(small)
    n = 2 * n0 + 3
    big = Gallery.load(scaled_cache(small, n, tmp_path / 'big.npz'), mmap_min_bytes=0)
    assert len(big) == n and big.key.tiling.startswith(f"scale{n}-")
    for i in (0, n0 - 1, n0, 2 * n0 + 2):
        src, copy = i % n0, i // n0
        np.testing.assert_allclose(big.centres[i], small.centres[src] + [copy * COPY_STEP_M, 0.0], atol=1e-9)
        np.testing.assert_array_equal(big.descriptors[i], small.descriptors[src])
        a, b = big.tile_features(i), small.tile_features(src)
        np.testing.assert_array_equal(a.keypoints, b.keypoints)
        np.testing.assert_array_equal(a.descriptors, b.descriptors)
        assert big.level_of[i] == small.level_of[src]


def test_a_smaller_scaled_gallery_is_the_tiles_nearest_the_centre(small, tmp_path):
    n = len(small) // 2
    sub = Gallery.load(scaled_cache(small, n, tmp_path / 'sub.npz'))
    mid = (small.centres.min(axis=0) + small.centres.max(axis=0)) / 2.0
    dist = np.sort(np.abs(small.centres - mid).max(axis=1))
    assert len(sub) == n
    np.testing.assert_allclose(np.sort(np.abs(sub.centres - mid).max(axis=1)), dist[:n])
    for i in range(n):    # each kept tile is one of the city's, whole
        same = np.flatnonzero(np.all(small.centres == sub.centres[i], axis=1) & (small.level_of == sub.level_of[i]))
        assert len(same) == 1
        np.testing.assert_array_equal(sub.descriptors[i], small.descriptors[same[0]])
        np.testing.assert_array_equal(sub.tile_features(i).keypoints, small.tile_features(same[0]).keypoints)


def test_the_upsampled_city_map_lies_on_the_town(tmp_path):
    spec = CitySpec(seed=3, base_px=96, base_gsd=0.28, factor=4)
    city, made = make_city(tmp_path, spec, log=lambda s: None)
    fine, town = open_map(city, 'aerial'), open_map(tmp_path / 'town_96_0.28', 'aerial')
    assert fine.ortho.shape == (384, 384) and fine.ortho.res == (0.07, 0.07)
    np.testing.assert_allclose(fine.bounds, town.bounds, atol=1e-9)
    np.testing.assert_allclose(fine.dsm.bounds, town.dsm.bounds, atol=1e-9)
    # On the city map's own pixels: the town interpolated on the fly equals what was stored
    # (cv2's fixed-point bilinear rounds within 1 of the float one).
    x0, y1 = -0.14 + 0.07 * 80, 0.14 - 0.07 * 80
    a, _ = fine.read_ortho_region(x0, y1 - 14.0, x0 + 14.0, y1, 0.07)
    b, _ = town.read_ortho_region(x0, y1 - 14.0, x0 + 14.0, y1, 0.07)
    assert a.shape == (200, 200, 3) and np.abs(a.astype(int) - b.astype(int)).max() <= 1
    xy = np.array([[7.3, -11.9], [20.1, -3.3]])
    np.testing.assert_array_equal(fine.dsm_height(xy), town.dsm_height(xy))
    assert set(made) == {'render_town_s', 'upsample_s'}
    assert make_city(tmp_path, spec)[1] == {}, "an existing city was made again"
