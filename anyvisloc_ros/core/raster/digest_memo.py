"""A digest remembered on disk by its files' identity (docs/design.md, Gallery cache).

The gallery key needs the sha256 of every byte of the map, and a 3 km survey map is gigabytes:
hashing it took 27 s of each start; a city gallery's cache is gigabytes too, and checking every
byte of it once more at each start would cost as much.  Such a digest is therefore kept in the
user cache (one folder per ``kind``), keyed by each file's resolved path, size, modification
time (ns) and inode, and by the caller's parameters.  Any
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
from dataclasses import dataclass
from pathlib import Path

from anyvisloc_ros.core.raster.png_cache import user_cache_dir

__all__ = ['FileIdentity', 'file_identity', 'recall', 'remember', 'remembered_digest']

log = logging.getLogger(__name__)

#: Files modified more recently than this are hashed every time.
SETTLE_S = 2.0
#: The memo folder of the maps' content hashes.
MAP_HASHES = 'map_hashes'


@dataclass(frozen=True)
class FileIdentity:
    """The files and parameters a digest is remembered for, as they were when it was computed."""
    files: tuple[Path, ...]
    params: dict
    key: str
    newest_ns: int


def file_identity(files: Sequence[Path], params: dict) -> FileIdentity | None:
    """The identity of ``files`` as they are now; None when one cannot be stat'ed."""
    parts, newest = [], 0
    try:
        for f in files:
            st = os.stat(f)
            parts.append([str(Path(f).resolve()), st.st_size, st.st_mtime_ns, st.st_ino])
            newest = max(newest, st.st_mtime_ns)
    except OSError:
        return None
    key = hashlib.sha256(json.dumps({'files': parts, 'params': params}, sort_keys=True).encode()).hexdigest()
    return FileIdentity(tuple(Path(f) for f in files), params, key, newest)


def _memo_path(ident: FileIdentity, kind: str, cache_dir: Path | None) -> Path:
    return Path(cache_dir or user_cache_dir()) / kind / f'{ident.key}.json'


def recall(ident: FileIdentity | None, kind: str, cache_dir: Path | None = None) -> str | None:
    """The sha256 hex digest remembered for ``ident`` under ``kind``, or None."""
    if ident is None:
        return None
    path = _memo_path(ident, kind, cache_dir)
    try:
        digest = json.loads(path.read_text())['sha256']
    except (OSError, ValueError, KeyError, TypeError):
        return None
    if isinstance(digest, str) and len(digest) == 64 and all(c in '0123456789abcdef' for c in digest):
        return digest
    log.warning("%s memo %s is malformed; computing it again", kind, path)
    return None


def remember(ident: FileIdentity | None, kind: str, digest: str, cache_dir: Path | None = None) -> bool:
    """Remember ``digest`` for ``ident``, unless a file is too recent or changed since ``ident``
    was taken (then the digest may not describe the files as they are); True when written."""
    if ident is None:
        return False
    now = file_identity(ident.files, ident.params)
    if now is None or now.key != ident.key or time.time_ns() - ident.newest_ns <= SETTLE_S * 1e9:
        return False
    path = _memo_path(ident, kind, cache_dir)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(f'.{os.getpid()}.tmp')
        tmp.write_text(json.dumps({'sha256': digest, 'files': [str(f) for f in ident.files]}))
        tmp.replace(path)
    except OSError as e:
        log.info("%s memo not written (%s); the next start computes it again", kind, e)
        return False
    return True


def remembered_digest(files: Sequence[Path], grid: dict, compute: Callable[[], str],
                      cache_dir: Path | None = None) -> str:
    """``compute()``'s hex digest, or the one remembered for these exact files and ``grid``."""
    ident = file_identity(files, {'grid': grid})
    digest = recall(ident, MAP_HASHES, cache_dir)
    if digest is None:
        digest = compute()
        remember(ident, MAP_HASHES, digest, cache_dir)
    return digest
