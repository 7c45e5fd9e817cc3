"""A mapped gallery cache's bytes are checked on its first load only (core/gallery_file.py,
core/raster/digest_memo.py; issue 13 item 4: a city's 10 GB cache must start in seconds).

The memo is keyed by the file's identity and its zip directory: any rewrite is checked again,
and a file too recent to trust its mtime is never remembered."""
from __future__ import annotations

import os
import time

import numpy as np
import pytest

from anyvisloc_ros.core.gallery import Gallery
from anyvisloc_ros.core.gallery_file import CHECKED_CACHES
from anyvisloc_ros.errors import GalleryCacheError
from test_gallery_mmap import MAPPED, _edit_entry, _gallery, _same


def _settle(path, seconds_ago=30.0):
    t = time.time() - seconds_ago
    os.utime(path, (t, t))
    return path.stat().st_mtime_ns


def _memos(memo):
    return sorted((memo / CHECKED_CACHES).glob('*.json'))


def test_a_settled_cache_is_remembered_after_one_full_check(tmp_path):
    g, memo = _gallery(), tmp_path / 'memo'
    path = g.save(tmp_path / 'g.npz')
    _settle(path)
    first = Gallery.load(path, mmap_min_bytes=MAPPED, memo_dir=memo)
    assert len(_memos(memo)) == 1
    second = Gallery.load(path, mmap_min_bytes=MAPPED, memo_dir=memo)
    _same(g, first)
    _same(g, second)
    assert isinstance(second.local_desc, np.memmap)
    # Another mapping threshold is another way of reading the file: its own entry.
    Gallery.load(path, mmap_min_bytes=1, memo_dir=memo)
    assert len(_memos(memo)) == 2


def test_a_rewritten_cache_is_checked_again(tmp_path):
    g, memo = _gallery(), tmp_path / 'memo'
    path = g.save(tmp_path / 'g.npz')
    _settle(path)
    Gallery.load(path, mmap_min_bytes=MAPPED, memo_dir=memo)
    # Damage written the ordinary way (a new mtime): refused, memo or not.
    path.write_bytes(_edit_entry(path.read_bytes(), 'local_desc', 2, b'\x01'))
    _settle(path, 5.0)
    with pytest.raises(GalleryCacheError, match="field 'local_desc': .*CRC-32"):
        Gallery.load(path, mmap_min_bytes=MAPPED, memo_dir=memo)


def test_what_the_memo_cannot_see(tmp_path):
    """The stated limit (as for make or rsync): bytes changed in place with the size, mtime and
    inode kept are not read again. The same file with its mtime moved is."""
    g, memo = _gallery(), tmp_path / 'memo'
    path = g.save(tmp_path / 'g.npz')
    mtime = _settle(path)
    Gallery.load(path, mmap_min_bytes=MAPPED, memo_dir=memo)
    damaged = _edit_entry(path.read_bytes(), 'local_desc', 2, b'\x01')
    with open(path, 'r+b') as fh:          # in place: same inode and size
        fh.write(damaged)
    os.utime(path, ns=(mtime, mtime))
    assert not np.array_equal(Gallery.load(path, mmap_min_bytes=MAPPED, memo_dir=memo).local_desc, g.local_desc)
    os.utime(path, ns=(mtime + 1, mtime + 1))
    with pytest.raises(GalleryCacheError, match='CRC-32'):
        Gallery.load(path, mmap_min_bytes=MAPPED, memo_dir=memo)


def test_a_fresh_file_or_a_read_cache_is_not_remembered(tmp_path):
    g, memo = _gallery(), tmp_path / 'memo'
    path = g.save(tmp_path / 'g.npz')       # written just now: its mtime may not be trusted yet
    Gallery.load(path, mmap_min_bytes=MAPPED, memo_dir=memo)
    assert _memos(memo) == []
    _settle(path)
    Gallery.load(path, memo_dir=memo)        # small: read into memory, nothing to remember
    assert _memos(memo) == []


def _damage_in_place(path, mtime):
    damaged = _edit_entry(path.read_bytes(), 'scores', 2, b'\x01')
    with open(path, 'r+b') as fh:
        fh.write(damaged)
    os.utime(path, ns=(mtime, mtime))


@pytest.mark.parametrize('memo_text', ['{"sha256": "not a digest"}', '{"sha256": "' + 'ab' * 32 + '"}', 'garbage'])
def test_a_damaged_or_foreign_memo_means_a_full_check(tmp_path, memo_text):
    """Only a memo naming this very zip directory skips the check: here the bytes were damaged
    in place (the memo could not see it), and a damaged memo brings the full check back."""
    g, memo = _gallery(), tmp_path / 'memo'
    path = g.save(tmp_path / 'g.npz')
    mtime = _settle(path)
    Gallery.load(path, mmap_min_bytes=MAPPED, memo_dir=memo)
    _damage_in_place(path, mtime)
    (entry,) = _memos(memo)
    entry.write_text(memo_text)
    with pytest.raises(GalleryCacheError, match="field 'scores': .*CRC-32"):
        Gallery.load(path, mmap_min_bytes=MAPPED, memo_dir=memo)
