"""Fuzzed gallery cache reader (issue 16, item 4).

A damaged cache either loads as exactly what was saved or raises :class:`GalleryCacheError`
naming the file (and the field when one is at fault); a gallery that loads can be used (tile
features, grids, queries) without an exception.  :func:`build_gallery` turns the refusal into a
rebuild (test_gallery.py covers that path).
"""
from __future__ import annotations

import io
import zipfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from anyvisloc_ros.core.gallery import Gallery, GalleryKey, TileLevel
from anyvisloc_ros.errors import GalleryCacheError
from fuzz_helpers import REFUSAL_MEMORY_BYTES, mutated, npy_header, odd_arrays, peak_bytes

FIELDS = ('key', 'levels', 'centres', 'heights', 'level_of', 'descriptors', 'feature_kind', 'kp_offsets',
          'keypoints', 'scores', 'local_desc', 'vlad_centroids')

GROUPS = (('key', 'kp_offsets', 'keypoints', 'scores', 'local_desc'),   # the key says whether features exist
          ('centres', 'heights', 'level_of', 'descriptors', 'kp_offsets'), ('levels', 'level_of'),
          ('feature_kind',), ('vlad_centroids',))


def _gallery() -> Gallery:
    rng = np.random.default_rng(4)
    levels = [TileLevel(0, 40.0, 64, 20.0), TileLevel(1, 56.6, 96, 28.3)]
    n = 7
    counts = rng.integers(0, 5, n)
    m = int(counts.sum())
    desc = rng.normal(size=(n, 16)).astype(np.float32)
    return Gallery(levels=levels, centres=rng.uniform(-100, 100, (n, 2)),
                   heights=np.r_[rng.uniform(0, 50, n - 1), np.nan], level_of=np.array([0, 0, 0, 0, 1, 1, 1]),
                   descriptors=desc / np.linalg.norm(desc, axis=1, keepdims=True),
                   key=GalleryKey(version=4, map_hash='ab' * 32, descriptor_id='thumbnail:4', extractor_id='orb:x:64',
                                  tiling='0123456789abcdef'),
                   feature_kind='orb', kp_offsets=np.r_[0, np.cumsum(counts)].astype(np.int64),
                   keypoints=rng.uniform(0, 64, (m, 2)).astype(np.float32),
                   scores=-np.sort(-rng.uniform(0, 1, m)).astype(np.float32),
                   local_desc=rng.integers(0, 256, (m, 32), dtype=np.uint8),
                   vlad_centroids=rng.normal(size=(3, 16)).astype(np.float32))


@pytest.fixture(scope='module')
def saved(tmp_path_factory):
    d = tmp_path_factory.mktemp('fuzz_gallery')
    g = _gallery()
    path = g.save(d / 'gallery.npz')
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files}
    return d, g, path.read_bytes(), arrays


def _use(g: Gallery):
    """What the localizer does with a loaded gallery."""
    for i in range(len(g)):
        g.tile_grid(i)
        g.tile_bounds(i)
        if g.has_features:
            f = g.tile_features(i, limit=2)
            assert len(f.keypoints) == len(f.scores) == len(f.descriptors) <= 2
    if len(g):
        g.level_for_size(50.0)
        g.tiles_near(g.centres[0], 10.0, level=0)
        g.manifest()


def _load_or_refuse(path: Path) -> Gallery | None:
    try:
        g = Gallery.load(path)
    except GalleryCacheError as e:
        assert str(e).startswith(f"gallery cache {path}"), str(e)
        return None
    _use(g)
    return g


def _same(a: Gallery, b: Gallery):
    assert a.key == b.key and a.levels == b.levels and a.feature_kind == b.feature_kind
    for name in ('centres', 'heights', 'level_of', 'descriptors', 'kp_offsets', 'keypoints', 'scores', 'local_desc',
                 'vlad_centroids'):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)


@pytest.mark.timeout(120)
@settings(max_examples=150)
@given(data=st.data())
def test_damaged_cache_bytes_load_exactly_or_are_refused(saved, data):
    d, g, raw, _ = saved
    path = d / 'damaged.npz'
    path.write_bytes(data.draw(mutated(raw)))
    got = _load_or_refuse(path)
    if got is not None:
        _same(got, g)


def _save_raw(path: Path, arrays: dict) -> Path:
    with open(path, 'wb') as fh:
        np.savez(fh, **arrays)
    return path


@pytest.mark.timeout(120)
@settings(max_examples=200)
@given(name=st.sampled_from(FIELDS), value=st.one_of(odd_arrays(max_side=8), st.none()))
def test_any_array_in_any_field_loads_usably_or_names_the_field(saved, name, value):
    d, _, _, arrays = saved
    changed = {k: v for k, v in arrays.items() if k != name}
    if value is not None:
        changed[name] = value
    path = _save_raw(d / 'field.npz', changed)
    try:
        _use(Gallery.load(path))
    except GalleryCacheError as e:
        msg = str(e)
        assert msg.startswith(f"gallery cache {path}"), msg
        # The field itself, or one that must agree with it (counts per tile, per keypoint, per level).
        related = next(g for g in GROUPS if name in g)
        assert any(f"field {f!r}" in msg for f in related) or 'incomplete local-feature' in msg, msg


@pytest.mark.parametrize('name, value, contains', [
    ('levels', np.array([[0, 40.0, 1e300, 20.0]]), 'tile_px'),
    ('levels', np.array([[0, np.inf, 64, 20.0]]), 'finite'),
    ('level_of', np.array([0, 0, 0, 0, 1, 1, -1]), 'spans'),
    ('level_of', np.zeros(7, np.float64), 'integer'),
    ('centres', np.full((7, 2), np.nan), 'finite'),
    ('heights', np.full(7, np.inf), 'finite or NaN'),
    ('kp_offsets', np.arange(8) * 1000, 'rise from 0'),
    ('descriptors', np.zeros((7, 16), np.complex64), 'real numbers'),
    ('key', np.array('{"version": "4", "map_hash": "", "descriptor_id": "", "extractor_id": "", "tiling": ""}'),
     'version must be a int'),
    ('key', np.array('[' * 100_000), 'not JSON'),
])
def test_specific_corruptions_name_their_field(saved, name, value, contains):
    d, _, _, arrays = saved
    path = _save_raw(d / 'specific.npz', {**arrays, name: value})
    with pytest.raises(GalleryCacheError, match=f"field '{name}'") as info:
        Gallery.load(path)
    assert contains in str(info.value)


@pytest.mark.timeout(60)
@pytest.mark.parametrize('name', ['descriptors', 'keypoints', 'local_desc'])
def test_a_header_claiming_terabytes_is_refused_before_allocating(saved, name):
    d, _, _, arrays = saved
    buf = io.BytesIO()
    np.savez(buf, **{k: v for k, v in arrays.items() if k != name})
    with zipfile.ZipFile(buf, 'a') as z:
        z.writestr(f"{name}.npy", npy_header((10**7, 10**6), '<f4') + b'\0' * 256)
    path = d / 'huge.npz'
    path.write_bytes(buf.getvalue())
    with peak_bytes() as peak:
        with pytest.raises(GalleryCacheError, match=f"field '{name}': header says shape"):
            Gallery.load(path)
    assert peak.bytes < REFUSAL_MEMORY_BYTES
