"""An interrupted gallery build resumes where it stopped (core/gallery_chunks.py, issue 13 item 4).

The build is interrupted by an extractor that raises after a number of tiles (what Ctrl-C or a
crash does to the loop); the run after it must extract only the tiles after the last whole chunk
and write the same cache, value for value, as a build that was never interrupted.
"""
from __future__ import annotations

import logging

import numpy as np
import pytest

from helpers import ThumbnailDescriptor  # noqa: E402
from anyvisloc_ros.core.features import FeatureConfig, create_extractor
from anyvisloc_ros.core.gallery import Gallery, plan_levels, tile_centres
from anyvisloc_ros.core.gallery_build import build_gallery
from test_gallery import assert_same_gallery, gallery_cfg, make_map

CHUNK = 16


class Interrupted(Exception):
    pass


class CountingExtractor:
    """The real SIFT extractor, counting its calls; with ``fail_after``, it raises on that call."""

    def __init__(self, fail_after: int | None = None):
        self.inner = create_extractor('sift', FeatureConfig(max_size=None, top_k=64))
        self.fail_after = fail_after
        self.calls = 0

    def __getattr__(self, name):
        return getattr(self.inner, name)

    def extract(self, image):
        if self.fail_after is not None and self.calls >= self.fail_after:
            raise Interrupted(f"interrupted after {self.calls} tiles")
        self.calls += 1
        return self.inner.extract(image)


@pytest.fixture(scope='module')
def refmap():
    return make_map()


@pytest.fixture(scope='module')
def fresh(refmap, tmp_path_factory):
    """The gallery built in one go."""
    path = tmp_path_factory.mktemp('fresh') / 'g.npz'
    ext = CountingExtractor()
    g = build_gallery(refmap, gallery_cfg(cache_local_features=True), ThumbnailDescriptor(), ext,
                      cache_path=path, progress=False, chunk_tiles=CHUNK)
    assert ext.calls == len(g)
    return g


def _interrupt(refmap, path, after: int, cfg=None):
    with pytest.raises(Interrupted):
        build_gallery(refmap, cfg or gallery_cfg(cache_local_features=True), ThumbnailDescriptor(),
                      CountingExtractor(fail_after=after), cache_path=path, progress=False, chunk_tiles=CHUNK)
    return path.with_name(path.name + '.partial')


def test_the_map_needs_several_chunks(refmap, fresh):
    cfg = gallery_cfg(cache_local_features=True)
    n = sum(len(tile_centres(refmap, lv)) for lv in plan_levels(refmap, cfg))
    assert len(fresh) == n and n > 3 * CHUNK


def test_an_interrupted_build_resumes_after_its_last_whole_chunk(refmap, fresh, tmp_path, caplog):
    path = tmp_path / 'g.npz'
    partial = _interrupt(refmap, path, after=2 * CHUNK + 5)
    assert not path.exists()
    assert sorted(p.name for p in partial.glob('chunk_*.npz')) == ['chunk_000000.npz', 'chunk_000001.npz']
    ext, desc = CountingExtractor(), ThumbnailDescriptor()
    with caplog.at_level(logging.INFO, logger='anyvisloc_ros.core'):
        g = build_gallery(refmap, gallery_cfg(cache_local_features=True), desc, ext, cache_path=path,
                          progress=False, chunk_tiles=CHUNK)
    assert ext.calls == desc.calls == len(fresh) - 2 * CHUNK, "the resumed build extracted finished tiles again"
    assert f"resuming after {2 * CHUNK} of {len(fresh)} tiles" in caplog.text
    assert f"({len(fresh) - 2 * CHUNK} tiles extracted, {2 * CHUNK} resumed)" in caplog.text
    assert not partial.exists()
    assert_same_gallery(fresh, g)
    assert_same_gallery(fresh, Gallery.load(path, expected=fresh.key))
    for tid in (0, 2 * CHUNK, len(fresh) - 1):   # before, at and after the interruption
        a, b = fresh.tile_features(tid), g.tile_features(tid)
        np.testing.assert_array_equal(a.keypoints, b.keypoints)
        np.testing.assert_array_equal(a.descriptors, b.descriptors)


def test_a_damaged_chunk_is_extracted_again(refmap, fresh, tmp_path, caplog):
    path = tmp_path / 'g.npz'
    partial = _interrupt(refmap, path, after=3 * CHUNK + 1)
    last = partial / 'chunk_000002.npz'
    last.write_bytes(last.read_bytes()[:-100])    # e.g. a disk that filled up
    ext = CountingExtractor()
    with caplog.at_level(logging.INFO, logger='anyvisloc_ros.core'):
        g = build_gallery(refmap, gallery_cfg(cache_local_features=True), ThumbnailDescriptor(), ext,
                          cache_path=path, progress=False, chunk_tiles=CHUNK)
    assert ext.calls == len(fresh) - 2 * CHUNK
    assert str(last) in caplog.text and 'extracting its tiles again' in caplog.text
    assert_same_gallery(fresh, g)


def test_a_partial_build_of_another_key_is_discarded(refmap, tmp_path, caplog):
    path = tmp_path / 'g.npz'
    partial = _interrupt(refmap, path, after=2 * CHUNK)
    assert len(list(partial.glob('chunk_*.npz'))) == 2
    other = gallery_cfg(cache_local_features=True, overlap=0.4)    # another tiling: another key
    ext = CountingExtractor()
    with caplog.at_level(logging.INFO, logger='anyvisloc_ros.core'):
        g = build_gallery(refmap, other, ThumbnailDescriptor(), ext, cache_path=path, progress=False,
                          chunk_tiles=CHUNK)
    assert ext.calls == len(g), "chunks of another key were kept"
    assert 'discarding a partial build of another key or tiling' in caplog.text
    assert not partial.exists()


class SlowExtractor(CountingExtractor):
    def extract(self, image):
        import time
        time.sleep(0.01)
        return super().extract(image)


def test_two_builders_of_one_cache_build_it_once(refmap, fresh, tmp_path, caplog):
    """A second builder of the same cache file (another node or evaluation sharing the folder)
    waits for the first and loads what it wrote, instead of resuming from its chunks and
    removing them under it."""
    import threading
    import time
    path = tmp_path / 'g.npz'
    first, second = SlowExtractor(), CountingExtractor()
    out: dict = {}

    def build(name, ext):
        out[name] = build_gallery(refmap, gallery_cfg(cache_local_features=True), ThumbnailDescriptor(), ext,
                                  cache_path=path, progress=False, chunk_tiles=CHUNK)

    with caplog.at_level(logging.INFO, logger='anyvisloc_ros.core'):
        a = threading.Thread(target=build, args=('first', first))
        a.start()
        partial = path.with_name(path.name + '.partial')
        deadline = time.monotonic() + 60
        while not partial.exists() and time.monotonic() < deadline:
            time.sleep(0.005)
        assert partial.exists() and a.is_alive(), "the first build should still be running"
        build('second', second)
        a.join()
    assert first.calls == len(fresh) and second.calls == 0, "the cache was built twice"
    assert 'another process is building it; waiting' in caplog.text
    assert not partial.exists()
    assert_same_gallery(fresh, out['first'])
    assert_same_gallery(fresh, out['second'])
