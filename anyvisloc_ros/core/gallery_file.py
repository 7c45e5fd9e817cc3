"""Reading and checking the arrays of a gallery cache file (docs/design.md, Bad input).

A cache is outside data like any other: it may be truncated, hand-edited or written by another
version.  Every field is checked here for its dtype, shape, range and finiteness, so that what
:meth:`~anyvisloc_ros.core.gallery.Gallery.load` builds from it can be used without a check.

The per-tile and per-keypoint arrays (:data:`MAPPED_FIELDS`) of a big cache are memory-mapped,
not read (docs/design.md, Gallery cache); their values are checked as they stream past once, so
the same damage is refused either way.  That check reads every byte, a minute for a city's
10 GB, so a file that passed it is remembered by its identity (path, size, mtime, inode) and its
zip directory (every entry's CRC-32, size and offset), and is not read again at the next start
until one of those changes.
"""
from __future__ import annotations

import hashlib
import json
import logging
import zipfile
from pathlib import Path

import numpy as np

from anyvisloc_ros.core.npz import NPY_READ_ERRORS, load_npz
from anyvisloc_ros.core.raster import file_identity, recall, remember
from anyvisloc_ros.errors import GalleryCacheError

__all__ = ['CHECKED_CACHES', 'KEY_FIELDS', 'MAPPED_FIELDS', 'MAX_TILE_PX', 'MMAP_MIN_BYTES', 'read_cache_arrays', 'read_cache_key']

log = logging.getLogger(__name__)

#: The fields of the cache key, with their JSON types.
KEY_FIELDS = {'version': int, 'map_hash': str, 'descriptor_id': str, 'extractor_id': str, 'tiling': str}
#: No level's tile image is larger than this (a bigger value is corruption, not a setting).
MAX_TILE_PX = 1 << 14
_FEATURES = ('kp_offsets', 'keypoints', 'scores', 'local_desc')
#: The arrays that grow with the map: memory-mapped when big.
MAPPED_FIELDS = ('descriptors', 'keypoints', 'scores', 'local_desc')
#: An entry of at least this many bytes is memory-mapped (smaller ones are simply read).
MMAP_MIN_BYTES = 32 << 20
#: The memo folder of the cache files whose mapped bytes passed every check once.
CHECKED_CACHES = 'checked_galleries'


def _error_factory(path: Path):
    def error(name, problem):
        where = f"gallery cache {path}" + (f": field {name!r}" if name else '')
        return GalleryCacheError(f"{where}: {problem}")
    return error


def read_cache_key(path) -> dict:
    """The key fields of the cache at ``path``, reading nothing else (a stale cache is told
    before its big arrays are streamed)."""
    path = Path(path)
    error = _error_factory(path)
    data = load_npz(path, error, only=('key',))
    if 'key' not in data:
        raise error('key', f"missing (the file has {sorted(data)})")
    return _key(data['key'], error)


def _finite_values(key: str, values: np.ndarray) -> str | None:
    if values.dtype == np.float16 and values.size:
        # Inf and NaN are the magnitudes from 0x7C00 up (all exponent bits set); one masked max
        # over the bits is four times quicker than isfinite on float16, which widens each value.
        bad = int((values.view(np.uint16) & np.uint16(0x7FFF)).max()) >= 0x7C00
    else:
        bad = values.dtype.kind == 'f' and not np.all(np.isfinite(values))
    return "values must be finite" if bad else None


def _directory_digest(path: Path) -> str | None:
    """sha256 of the zip directory: every entry's name, CRC-32, sizes and offset."""
    try:
        with zipfile.ZipFile(path) as zf:
            rows = [[i.filename, i.CRC, i.file_size, i.compress_size, i.compress_type, i.header_offset]
                    for i in zf.infolist()]
    except NPY_READ_ERRORS:
        return None
    return hashlib.sha256(json.dumps(rows).encode()).hexdigest()


def read_cache_arrays(path, mmap_min_bytes: int = MMAP_MIN_BYTES,
                      memo_dir: Path | None = None) -> tuple[dict, dict[str, np.ndarray]]:
    """(key fields, arrays) of the cache at ``path``, every field checked; the
    :data:`MAPPED_FIELDS` of at least ``mmap_min_bytes`` come back memory-mapped.  Their bytes
    are read only on the first load of the file: a file that passed is remembered in
    ``memo_dir`` (default: the user cache).

    Raises :class:`GalleryCacheError` naming the file and the field: unreadable or truncated
    (memory bounded as in :func:`~anyvisloc_ros.core.npz.load_npz`), a missing field, a wrong
    dtype or shape, non-finite values, tile levels out of range, ragged feature offsets that do
    not index the feature arrays, or feature arrays only partly present.
    """
    path = Path(path)
    error = _error_factory(path)
    ident = file_identity([path], {'mmap_min_bytes': mmap_min_bytes})
    directory = _directory_digest(path)
    checked = directory is not None and recall(ident, CHECKED_CACHES, memo_dir) == directory
    data = load_npz(path, error, mmap_keys=MAPPED_FIELDS, mmap_min_bytes=mmap_min_bytes, check_chunk=_finite_values,
                    mapped_checked=checked)
    if checked:
        log.info("gallery cache %s: its big arrays passed every check at an earlier load of this file; "
                 "mapped without reading them again", path)
    for name in ('key', 'levels', 'centres', 'heights', 'level_of', 'descriptors', 'feature_kind'):
        if name not in data:
            raise error(name, f"missing (the file has {sorted(data)})")
    key = _key(data['key'], error)
    _text(data, 'feature_kind', error)
    levels = _real(data, 'levels', error, ndim=2, finite=True)
    if levels.shape[0] < 1 or levels.shape[1] != 4:
        raise error('levels', f"must be (L >= 1, 4) rows of [index, size_m, tile_px, stride_m], got {levels.shape}")
    idx, size_m, tile_px, stride_m = levels.T
    if not (np.array_equal(idx, np.arange(len(levels))) and np.all(size_m > 0) and np.all(stride_m > 0)
            and np.all(tile_px == np.round(tile_px)) and np.all((tile_px >= 1) & (tile_px <= MAX_TILE_PX))):
        raise error('levels', f"rows must be [0, 1, ...], sizes and strides > 0, tile_px in 1..{MAX_TILE_PX}; "
                              f"got {levels.tolist()[:8]}")
    centres = _real(data, 'centres', error, ndim=2, finite=True)
    n = len(centres)
    _shape(centres, (n, 2), 'centres', error)
    heights = _real(data, 'heights', error, ndim=1)
    _shape(heights, (n,), 'heights', error)
    if np.any(np.isinf(heights)):
        raise error('heights', "must be finite or NaN (no height)")
    level_of = _integers(data, 'level_of', error)
    _shape(level_of, (n,), 'level_of', error)
    if n and (level_of.min() < 0 or level_of.max() >= len(levels)):
        raise error('level_of', f"spans {level_of.min()}..{level_of.max()} but there are {len(levels)} levels")
    desc = _real(data, 'descriptors', error, ndim=2, finite=True)
    if desc.shape[0] != n or desc.shape[1] < 1:
        raise error('descriptors', f"must be ({n}, D >= 1), got {desc.shape}")
    present = [f for f in _FEATURES if f in data]
    if 0 < len(present) < len(_FEATURES) or (not present and key['extractor_id']):
        raise error(None, f"incomplete local-feature arrays: has {present} of {list(_FEATURES)}, and the key's "
                          f"extractor_id is {key['extractor_id']!r}")
    if present:
        _features(data, n, error)
    if 'vlad_centroids' in data:
        _real(data, 'vlad_centroids', error, ndim=2, finite=True)
    if not checked and directory is not None and any(isinstance(v, np.memmap) for v in data.values()):
        remember(ident, CHECKED_CACHES, directory, memo_dir)
    return key, data


def _key(a: np.ndarray, error) -> dict:
    if a.dtype.kind != 'U' or a.shape != ():
        raise error('key', f"must be one JSON string, got {a.dtype} {a.shape}")
    try:
        key = json.loads(str(a))
    except (ValueError, RecursionError) as e:
        raise error('key', f"is not JSON: {str(e)[:200]}") from None
    if not isinstance(key, dict) or set(key) != set(KEY_FIELDS):
        raise error('key', f"must be an object with {sorted(KEY_FIELDS)}, got "
                           f"{sorted(key) if isinstance(key, dict) else type(key).__name__}")
    for name, kind in KEY_FIELDS.items():
        if type(key[name]) is not kind:
            raise error('key', f"{name} must be a {kind.__name__}, got {key[name]!r}")
    return key


def _text(data: dict, name: str, error) -> None:
    a = data[name]
    if a.dtype.kind != 'U' or a.shape != ():
        raise error(name, f"must be one string, got {a.dtype} {a.shape}")


def _real(data: dict, name: str, error, *, ndim: int, finite: bool = False) -> np.ndarray:
    a = data[name]
    if a.dtype.kind not in 'iuf' or a.ndim != ndim:
        raise error(name, f"must be a {ndim}-D array of real numbers, got {a.dtype} {a.shape}")
    # A mapped array's values were checked as they streamed past (read_cache_arrays).
    if finite and a.dtype.kind == 'f' and not isinstance(a, np.memmap) and not np.all(np.isfinite(a)):
        raise error(name, "values must be finite")
    return a


def _integers(data: dict, name: str, error) -> np.ndarray:
    a = data[name]
    if a.dtype.kind not in 'iu' or a.ndim != 1:
        raise error(name, f"must be a 1-D integer array, got {a.dtype} {a.shape}")
    return a.astype(np.int64)


def _shape(a: np.ndarray, shape: tuple, name: str, error) -> None:
    if a.shape != shape:
        raise error(name, f"must have shape {shape}, got {a.shape}")


def _features(data: dict, n: int, error) -> None:
    off = _integers(data, 'kp_offsets', error)
    _shape(off, (n + 1,), 'kp_offsets', error)
    kps = _real(data, 'keypoints', error, ndim=2, finite=True)
    m = len(kps)
    if off[0] != 0 or off[-1] != m or np.any(np.diff(off) < 0):
        raise error('kp_offsets', f"must rise from 0 to the {m} keypoints, got {off[0]}..{off[-1]}")
    _shape(kps, (m, 2), 'keypoints', error)
    _shape(_real(data, 'scores', error, ndim=1, finite=True), (m,), 'scores', error)
    ld = _real(data, 'local_desc', error, ndim=2, finite=True)
    if ld.shape[0] != m:
        raise error('local_desc', f"must have {m} rows (one per keypoint), got {ld.shape}")
