"""A big gallery cache is memory-mapped, and refused for the same damage as a read one
(core/npz.py, core/gallery_file.py; issue 13 item 4).

``mmap_min_bytes=0`` maps every per-tile and per-keypoint array of a small cache, so the mapped
path is exercised here on a file of a few kilobytes.
"""
from __future__ import annotations

import dataclasses
import io
import logging
import zipfile

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from helpers import ThumbnailDescriptor  # noqa: E402
from anyvisloc_ros.core.gallery import CACHE_VERSION, Gallery, GalleryKey, TileLevel
from anyvisloc_ros.core.gallery_build import build_gallery
from anyvisloc_ros.core.gallery_file import MAPPED_FIELDS
from anyvisloc_ros.core.npz import StreamedArray, write_npz
from anyvisloc_ros.errors import GalleryCacheError
from fuzz_helpers import mutated
from test_gallery import gallery_cfg, make_map

MAPPED = 0    # mmap_min_bytes that maps every mapped field


def _gallery() -> Gallery:
    rng = np.random.default_rng(9)
    n, per = 6, 5
    desc = rng.normal(size=(n, 8)).astype(np.float32)
    m = n * per
    return Gallery(levels=[TileLevel(0, 40.0, 64, 20.0)], centres=rng.uniform(-50, 50, (n, 2)),
                   heights=rng.uniform(0, 9, n), level_of=np.zeros(n, np.int64),
                   descriptors=desc / np.linalg.norm(desc, axis=1, keepdims=True),
                   key=GalleryKey(version=5, map_hash='cd' * 32, descriptor_id='thumbnail:4',
                                  extractor_id='xfeat:x:5', tiling='fedcba9876543210'),
                   feature_kind='xfeat', kp_offsets=np.arange(0, m + 1, per, dtype=np.int64),
                   keypoints=rng.uniform(0, 64, (m, 2)).astype(np.float32),
                   scores=np.tile(np.linspace(1.0, 0.2, per, dtype=np.float32), n),
                   local_desc=rng.normal(size=(m, 16)).astype(np.float16))


@pytest.fixture(scope='module')
def saved(tmp_path_factory):
    g = _gallery()
    path = g.save(tmp_path_factory.mktemp('mmap') / 'g.npz')
    return g, path, path.read_bytes()


def _same(a: Gallery, b: Gallery):
    assert a.key == b.key and a.levels == b.levels and a.feature_kind == b.feature_kind
    for name in ('centres', 'heights', 'level_of', 'descriptors', 'kp_offsets', 'keypoints', 'scores', 'local_desc'):
        x, y = getattr(a, name), getattr(b, name)
        assert x.dtype == y.dtype, name
        np.testing.assert_array_equal(x, y, err_msg=name)


def test_the_big_arrays_are_mapped_and_equal_what_was_saved(saved):
    g, path, _ = saved
    mapped = Gallery.load(path, expected=g.key, mmap_min_bytes=MAPPED)
    for name in MAPPED_FIELDS:
        assert isinstance(getattr(mapped, name), np.memmap), name
        assert not getattr(mapped, name).flags.writeable, name
    for name in ('centres', 'kp_offsets'):
        assert not isinstance(getattr(mapped, name), np.memmap), name
    _same(g, mapped)
    f = mapped.tile_features(3, limit=2)
    np.testing.assert_array_equal(f.descriptors, g.local_desc[15:17])
    read = Gallery.load(path)     # a small cache is read into memory, as before
    assert not any(isinstance(getattr(read, n), np.memmap) for n in MAPPED_FIELDS)
    _same(g, read)


def test_the_cache_is_an_uncompressed_npz_numpy_reads(saved):
    g, path, _ = saved
    with zipfile.ZipFile(path) as z:
        assert {i.compress_type for i in z.infolist()} == {zipfile.ZIP_STORED}
    with np.load(path, allow_pickle=False) as z:
        np.testing.assert_array_equal(z['local_desc'], g.local_desc)


@pytest.mark.timeout(120)
@settings(max_examples=150)
@given(data=st.data())
def test_damaged_bytes_of_a_mapped_cache_load_exactly_or_are_refused(saved, data, tmp_path_factory):
    g, _, raw = saved
    path = tmp_path_factory.getbasetemp() / 'damaged_mapped.npz'
    path.write_bytes(data.draw(mutated(raw)))
    try:
        got = Gallery.load(path, mmap_min_bytes=MAPPED)
    except GalleryCacheError as e:
        assert str(e).startswith(f"gallery cache {path}"), str(e)
        return
    _same(g, got)


def _edit_entry(raw: bytes, name: str, value_at: int, new: bytes) -> bytes:
    """``raw`` with bytes of entry ``name``'s array data replaced (CRC left as it was)."""
    with zipfile.ZipFile(io.BytesIO(raw)) as z:
        info = z.getinfo(f"{name}.npy")
    data = bytearray(raw)
    name_len, extra_len = int.from_bytes(raw[info.header_offset + 26:info.header_offset + 28], 'little'), \
        int.from_bytes(raw[info.header_offset + 28:info.header_offset + 30], 'little')
    start = info.header_offset + 30 + name_len + extra_len
    at = start + info.file_size - value_at
    data[at:at + len(new)] = new
    return bytes(data)


@pytest.mark.parametrize('name', MAPPED_FIELDS)
def test_a_flipped_value_in_a_mapped_array_is_refused_by_its_crc(saved, tmp_path, name):
    _, _, raw = saved
    path = tmp_path / 'flipped.npz'
    path.write_bytes(_edit_entry(raw, name, 2, b'\x01'))
    with pytest.raises(GalleryCacheError, match=f"field '{name}': .*CRC-32"):
        Gallery.load(path, mmap_min_bytes=MAPPED)


@pytest.mark.parametrize('name, value', [('descriptors', np.nan), ('keypoints', np.inf), ('scores', np.nan),
                                         ('local_desc', np.nan), ('local_desc', -np.inf)])
def test_a_non_finite_mapped_value_names_its_field(saved, tmp_path, name, value):
    g, _, _ = saved
    bad = getattr(g, name).copy()
    bad.reshape(-1)[-1] = value
    broken = Gallery(**{**g.__dict__, name: bad})
    path = broken.save(tmp_path / 'nan.npz')
    with pytest.raises(GalleryCacheError, match=f"gallery cache .*nan.npz: field '{name}': values must be finite"):
        Gallery.load(path, mmap_min_bytes=MAPPED)


def test_a_truncated_mapped_cache_is_refused(saved, tmp_path):
    _, _, raw = saved
    path = tmp_path / 'cut.npz'
    path.write_bytes(raw[:len(raw) * 2 // 3])
    with pytest.raises(GalleryCacheError, match=f"gallery cache {path}"):
        Gallery.load(path, mmap_min_bytes=MAPPED)


def test_a_stale_cache_is_told_from_its_key_alone(saved, tmp_path):
    """The key is read first: a stale cache is refused as stale even when its big arrays are
    damaged (they are not streamed)."""
    g, _, raw = saved
    path = tmp_path / 'stale.npz'
    path.write_bytes(_edit_entry(raw, 'local_desc', 2, b'\x01'))
    other = GalleryKey(**{**g.key.__dict__, 'tiling': '0' * 16})
    with pytest.raises(GalleryCacheError, match='is stale: tiling changed'):
        Gallery.load(path, expected=other, mmap_min_bytes=MAPPED)
    with pytest.raises(GalleryCacheError, match='CRC-32'):
        Gallery.load(path, expected=g.key, mmap_min_bytes=MAPPED)


def test_a_cache_of_the_previous_format_is_rebuilt_with_a_log_line(tmp_path, caplog):
    refmap, path = make_map(), tmp_path / 'g.npz'
    new = build_gallery(refmap, gallery_cfg(), ThumbnailDescriptor(), cache_path=path, progress=False)
    old = Gallery(**{**new.__dict__, 'key': dataclasses.replace(new.key, version=CACHE_VERSION - 1)})
    old.save(path)
    desc = ThumbnailDescriptor()
    with caplog.at_level(logging.INFO, logger='anyvisloc_ros.core'):
        g = build_gallery(refmap, gallery_cfg(), desc, cache_path=path, progress=False)
    assert desc.calls == len(g) and g.key.version == CACHE_VERSION == 5
    assert f"gallery cache {path} is stale: version changed; rebuilding" in caplog.text


def test_a_streamed_array_whose_chunks_do_not_add_up_leaves_no_file(tmp_path):
    a = StreamedArray((5, 2), np.float32, lambda: iter([np.zeros((2, 2)), np.ones((2, 2))]))
    with pytest.raises(ValueError, match="the chunks hold 4 rows, the header says 5"):
        write_npz(tmp_path / 'x.npz', {'a': a})
    assert list(tmp_path.iterdir()) == []
    b = StreamedArray((4, 2), np.float32, lambda: iter([np.zeros((2, 2)), np.ones((2, 2))]))
    with np.load(write_npz(tmp_path / 'y.npz', {'b': b})) as z:
        np.testing.assert_array_equal(z['b'], np.r_[np.zeros((2, 2)), np.ones((2, 2))].astype(np.float32))
