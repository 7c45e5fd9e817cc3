"""``anyvisloc gallery-cache``: the gallery caches of one map, and pruning those nothing can use.

A cache file is named by its key (docs/design.md, Gallery cache), so a new model, tiling or map
leaves the old file beside the new one, and a city's is gigabytes.  A build never deletes one,
since another configuration may use it.  This command tells each cache of the map (and each
partial build) by its key, read without streaming the arrays:

* ``in use``: the key of the configuration given (preset, --config, --set); never deleted;
* ``map changed``: built from other map content; nothing can load it again;
* ``old format``: an earlier cache version, which this code refuses;
* ``unreadable``: its key cannot be read (truncated, corrupt);
* ``other configuration``: the same map under another descriptor, extractor or tiling.

``--prune`` deletes the first three kinds of the list after ``in use``; with
``--prune-other-configs`` it also deletes the other configurations' files.  A cache whose build
lock is held (a build running now) is left alone.  Deleting a file a running localizer has mapped
is safe on Linux: the mapping keeps the inode until it is closed.
"""
from __future__ import annotations

import contextlib
import json
import logging
import shutil
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from anyvisloc_ros.core.gallery import CACHE_VERSION, cache_glob
from anyvisloc_ros.core.gallery_build import cache_plan
from anyvisloc_ros.core.gallery_chunks import build_lock, lock_path
from anyvisloc_ros.core.gallery_file import read_cache_key
from anyvisloc_ros.core.pipeline import make_descriptor, make_extractor
from anyvisloc_ros.data.maps import open_map
from anyvisloc_ros.errors import GalleryCacheError
from anyvisloc_ros.tools.common.runner import config_from_args

IN_USE, MAP_CHANGED, OLD_FORMAT, UNREADABLE, OTHER = ('in use', 'map changed', 'old format', 'unreadable',
                                                      'other configuration')
#: Kinds that no configuration of this code and map can load again.
DEAD = (MAP_CHANGED, OLD_FORMAT, UNREADABLE)


@dataclass(frozen=True)
class CacheEntry:
    path: Path
    kind: str
    size: int
    partial: bool = False
    detail: str = ''


def classify(key: dict | None, current: dict) -> str:
    """The kind of a cache whose key fields are ``key`` (None: unreadable), against ``current``."""
    if key is None:
        return UNREADABLE
    if key.get('version') != CACHE_VERSION:
        return OLD_FORMAT
    if key.get('map_hash') != current['map_hash']:
        return MAP_CHANGED
    return IN_USE if key == current else OTHER


def _size(path: Path) -> int:
    if path.is_dir():
        return sum(p.stat().st_size for p in path.rglob('*') if p.is_file())
    return path.stat().st_size


def _partial_key(folder: Path) -> dict | None:
    try:
        key = json.loads(json.loads((folder / 'plan.json').read_text())['key'])
    except (OSError, ValueError, KeyError, TypeError):
        return None
    return key if isinstance(key, dict) else None


def scan(folder: Path, pattern: str, current: dict) -> list[CacheEntry]:
    """Every cache file and partial build matching ``pattern`` in ``folder``, classified."""
    out = []
    for p in sorted(folder.glob(pattern)):
        try:
            key, detail = read_cache_key(p), ''
        except (GalleryCacheError, OSError, ValueError) as e:
            key, detail = None, str(e).split(': ', 1)[-1]
        out.append(CacheEntry(p, classify(key, current), _size(p), detail=detail))
    for p in sorted(folder.glob(pattern + '.partial')):
        out.append(CacheEntry(p, classify(_partial_key(p), current), _size(p), partial=True))
    return out


@contextlib.contextmanager
def _unless_building(path: Path):
    """Yield True holding the build lock of this entry's cache, or False when a build holds it now."""
    cache = path.with_name(path.name.removesuffix('.partial'))
    if not lock_path(cache).exists():   # never built under a lock, and no build running: nothing to hold
        yield True
        return
    with build_lock(cache, wait=False) as held:
        yield held


def prune(entries: list[CacheEntry], kinds: tuple[str, ...]) -> tuple[list[CacheEntry], list[CacheEntry]]:
    """Delete the entries of ``kinds`` (never ``in use``); (deleted, left because a build holds them)."""
    deleted, busy = [], []
    for e in entries:
        if e.kind == IN_USE or e.kind not in kinds:
            continue
        with _unless_building(e.path) as free:
            if not free:
                busy.append(e)
                continue
            if e.partial:
                shutil.rmtree(e.path, ignore_errors=True)
            else:
                e.path.unlink(missing_ok=True)
        deleted.append(e)
    return deleted, busy


def _mib(n: int) -> str:
    return f"{n / 2 ** 20:,.0f} MiB"


def configure(p):
    p.add_argument('map', help='the reference map: an AnyVisLoc scene folder, a *_reference.json, or a folder '
                               'with ortho.tif and dsm.tif')
    p.add_argument('--mode', default='aerial', choices=('aerial', 'satellite'), help='reference map mode')
    p.add_argument('--preset', default='fast', help="the configuration whose cache is 'in use': fast, accurate, sift")
    p.add_argument('--config', help='YAML config (plain or ROS form)')
    p.add_argument('--set', action='append', default=[], metavar='KEY=VALUE', help='override a config leaf')
    p.add_argument('--prune', action='store_true',
                   help="delete the caches no configuration can load (map changed, old format, unreadable)")
    p.add_argument('--prune-other-configs', action='store_true',
                   help="with --prune, also delete the caches of other configurations of this map")


def run(args) -> int:
    logging.basicConfig(level=logging.WARNING, format='%(levelname)s %(name)s: %(message)s')
    cfg = config_from_args(args.preset, args.config, args.set)
    try:
        refmap = open_map(args.map, args.mode)
    except (OSError, ValueError) as e:
        print(f"anyvisloc gallery-cache: {e}", file=sys.stderr)
        return 2
    extractor = make_extractor(cfg) if cfg.gallery.cache_local_features else None
    key, path = cache_plan(refmap, cfg.gallery, make_descriptor(cfg), extractor)
    current = json.loads(key.to_json())
    entries = scan(path.parent, cache_glob(refmap), current)
    print(f"gallery caches of {refmap.name}/{refmap.mode} in {path.parent} "
          f"(this configuration's: {path.name}{'' if path.exists() else ', not built'})")
    for e in entries:
        built = time.strftime('%Y-%m-%d %H:%M', time.localtime(e.path.stat().st_mtime))
        name = e.path.name + (' (partial build)' if e.partial else '')
        print(f"  {e.kind:<20} {_mib(e.size):>11}  {built}  {name}" + (f"  [{e.detail}]" if e.detail else ''))
    kinds = DEAD + ((OTHER,) if args.prune_other_configs else ())
    chosen = [e for e in entries if e.kind in kinds]
    if not args.prune:
        if chosen:
            print(f"{len(chosen)} deletable ({_mib(sum(e.size for e in chosen))}): run again with --prune"
                  + ('' if args.prune_other_configs else "; --prune-other-configs also takes "
                     f"{sum(e.kind == OTHER for e in entries)} of other configurations"))
        return 0
    deleted, busy = prune(entries, kinds)
    for e in busy:
        print(f"  left {e.path.name}: a build holds its lock now")
    print(f"deleted {len(deleted)} ({_mib(sum(e.size for e in deleted))})")
    return 0
