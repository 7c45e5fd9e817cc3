"""The map's content hash remembered on disk (core/raster/digest_memo.py): the same value as a
fresh computation, recomputed whenever a file's identity changes, harmless when the memo is
damaged or cannot be written."""
from __future__ import annotations

import logging
import os
import time

import numpy as np
from test_refmap import ramp_dsm, random_ortho, write_scene

from anyvisloc_ros.core.raster import remembered_digest
from anyvisloc_ros.data.maps import open_map


class Counting:
    """The computation the memo stands in for, counting its calls."""

    def __init__(self, value: str):
        self.value, self.calls = value, 0

    def __call__(self) -> str:
        self.calls += 1
        return self.value


def _settled(path, seconds_ago=10.0):
    t = time.time() - seconds_ago
    os.utime(path, (t, t))


def test_remembered_until_a_file_changes(tmp_path):
    f = tmp_path / 'map.tif'
    f.write_bytes(b'x' * 1000)
    _settled(f)
    cache, grid = tmp_path / 'cache', {'res': 0.5}
    c = Counting('a' * 64)
    assert remembered_digest([f], grid, c, cache) == 'a' * 64 and c.calls == 1
    assert remembered_digest([f], grid, c, cache) == 'a' * 64 and c.calls == 1     # from the memo
    assert len(list((cache / 'map_hashes').glob('*.json'))) == 1
    # another grid is another key
    assert remembered_digest([f], {'res': 0.25}, c, cache) == 'a' * 64 and c.calls == 2
    # same size, other content, other mtime: computed again
    f.write_bytes(b'y' * 1000)
    _settled(f, 5.0)
    d = Counting('b' * 64)
    assert remembered_digest([f], grid, d, cache) == 'b' * 64 and d.calls == 1
    # replaced by rename (new inode), mtime set back to the old one: computed again
    g = tmp_path / 'new.tif'
    g.write_bytes(b'y' * 1000)
    os.utime(g, ns=(f.stat().st_atime_ns, f.stat().st_mtime_ns))
    g.replace(f)
    e = Counting('c' * 64)
    assert remembered_digest([f], grid, e, cache) == 'c' * 64 and e.calls == 1


def test_recent_files_are_not_remembered(tmp_path):
    f = tmp_path / 'map.tif'
    f.write_bytes(b'x' * 10)
    c = Counting('a' * 64)
    remembered_digest([f], {}, c, tmp_path / 'cache')
    remembered_digest([f], {}, c, tmp_path / 'cache')
    assert c.calls == 2 and not (tmp_path / 'cache' / 'map_hashes').exists()


def test_damaged_or_unwritable_memo_costs_only_the_computation(tmp_path, caplog):
    f = tmp_path / 'map.tif'
    f.write_bytes(b'x' * 10)
    _settled(f)
    cache = tmp_path / 'cache'
    c = Counting('a' * 64)
    remembered_digest([f], {}, c, cache)
    memo, = (cache / 'map_hashes').glob('*.json')
    memo.write_text('{"sha256": "not a hash"}')
    with caplog.at_level(logging.WARNING):
        assert remembered_digest([f], {}, c, cache) == 'a' * 64 and c.calls == 2
    assert 'malformed' in caplog.text
    blocked = tmp_path / 'file_not_dir'
    blocked.write_text('')
    d = Counting('d' * 64)
    assert remembered_digest([f], {}, d, blocked) == 'd' * 64
    assert remembered_digest([tmp_path / 'missing.tif'], {}, d, cache) == 'd' * 64 and d.calls == 2


def test_map_hash_is_the_same_remembered_or_not(tmp_path, monkeypatch):
    monkeypatch.setenv('XDG_CACHE_HOME', str(tmp_path / 'xdg'))
    dsm = ramp_dsm()
    write_scene(tmp_path / 's', random_ortho(), dsm)
    fresh = open_map(tmp_path / 's').content_hash()         # files just written: not remembered
    assert not (tmp_path / 'xdg').exists() or not list((tmp_path / 'xdg').rglob('map_hashes/*.json'))
    for p in (tmp_path / 's').iterdir():
        _settled(p)
    first = open_map(tmp_path / 's').content_hash()
    assert list((tmp_path / 'xdg').rglob('map_hashes/*.json'))
    assert open_map(tmp_path / 's').content_hash() == first == fresh
    dsm2 = dsm.copy()
    dsm2[5, 5] += 0.01
    np.save(tmp_path / 's' / 'aerial_dsm.npy', dsm2)
    assert open_map(tmp_path / 's').content_hash() != first
