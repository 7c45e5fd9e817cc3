"""A map's content hash remembered on disk by its files' identity (docs/design.md, Gallery cache).

The gallery key needs the sha256 of every byte of the map, and a 3 km survey map is gigabytes:
hashing it took 27 s of each start.  The hash is therefore kept in the user cache, keyed by each
file's resolved path, size, modification time (ns) and inode, and by the grid parameters.  Any
rewrite, replacement or touch of a file changes that key, and the hash is computed again; as
with make or rsync, a file changed in place while keeping its size and nanosecond mtime would
not be noticed.  As in git's index, a file modified in the last few seconds is not remembered
(a coarse clock could give its next rewrite the same mtime), nor one that changed while it was
hashed.  The memo is best-effort: an unreadable or unwritable cache only costs the computation.
"""
from __future__ import annotations

import hashlib
import json
import logging
import os
import time
from collections.abc import Callable, Sequence
from pathlib import Path

from anyvisloc_ros.core.raster.png_cache import user_cache_dir

__all__ = ['remembered_digest']

log = logging.getLogger(__name__)

#: Files modified more recently than this are hashed every time.
SETTLE_S = 2.0


def _identity(files: Sequence[Path], grid: dict) -> tuple[str, int]:
    """(key, newest mtime in ns) of the files as they are now."""
    parts, newest = [], 0
    for f in files:
        st = os.stat(f)
        parts.append([str(Path(f).resolve()), st.st_size, st.st_mtime_ns, st.st_ino])
        newest = max(newest, st.st_mtime_ns)
    key = hashlib.sha256(json.dumps({'files': parts, 'grid': grid}, sort_keys=True).encode()).hexdigest()
    return key, newest


def remembered_digest(files: Sequence[Path], grid: dict, compute: Callable[[], str],
                      cache_dir: Path | None = None) -> str:
    """``compute()``'s hex digest, or the one remembered for these exact files and ``grid``."""
    try:
        key, newest = _identity(files, grid)
    except OSError:
        return compute()
    path = Path(cache_dir or user_cache_dir()) / 'map_hashes' / f'{key}.json'
    try:
        digest = json.loads(path.read_text())['sha256']
        if isinstance(digest, str) and len(digest) == 64 and all(c in '0123456789abcdef' for c in digest):
            return digest
        log.warning("map hash memo %s is malformed; computing the hash again", path)
    except (OSError, ValueError, KeyError, TypeError):
        pass
    digest = compute()
    try:
        settled = time.time_ns() - newest > SETTLE_S * 1e9 and _identity(files, grid)[0] == key
    except OSError:
        settled = False
    if not settled:
        return digest
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(f'.{os.getpid()}.tmp')
        tmp.write_text(json.dumps({'sha256': digest, 'files': [str(f) for f in files]}))
        tmp.replace(path)
    except OSError as e:
        log.info("map hash not remembered (%s); the next start hashes the map again", e)
    return digest
