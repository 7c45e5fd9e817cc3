"""``anyvisloc bench scale``: per-frame time and memory against the number of tiles (issue 13 item 3).

The galleries are made from the city gallery that ``anyvisloc bench city`` built (same ``--set``):
its own tiles, and for larger sizes its tiles again, each copy 1 cm east of the last (distinct
positions, the same global descriptor and the same cached local features, copied in the file), up
to the number asked.  So every tile is a real tile of the city map, and a gallery of N tiles costs
what any N-tile cache costs: its file size, its load, its retrieval over N descriptors.  A copy ties
with its original in retrieval; the number of candidates matched per frame stays the preset's.

Each size runs in a fresh process (its memory is its own): the gallery is loaded (memory-mapped),
then the same rendered views are localized with a position prior (20 m, 1 sigma) and without one.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from anyvisloc_ros.core.gallery import Gallery
from anyvisloc_ros.core.npz import StreamedArray, write_npz
from anyvisloc_ros.tools.bench.benchkit import emit_json, machine_info
from anyvisloc_ros.tools.bench.citykit import CitySpec, city_views, make_city, status_kb
from anyvisloc_ros.tools.common.runner import config_from_args

__all__ = ['configure', 'run', 'scaled_cache']

PRIOR_SIGMA_M = 20.0
#: Copies of one tile sit this far apart (east).
COPY_STEP_M = 0.01
_CHUNK = 512


def configure(p):
    p.add_argument('--dir', default='runs/city', help="the city map's folder (anyvisloc bench city)")
    p.add_argument('--set', action='append', default=[], metavar='KEY=VALUE',
                   help="the config overrides the city gallery was built with")
    p.add_argument('--tiles', default='1000,10000,100000', help='gallery sizes, comma-separated')
    p.add_argument('--views', type=int, default=20)
    p.add_argument('--size', type=int, help=argparse.SUPPRESS)   # one size, in the child process
    p.add_argument('--out', help='write the figures as JSON here')


def _source_tiles(g: Gallery, n: int) -> np.ndarray:
    """Which city tile each of the ``n`` tiles is: all of them, round after round; fewer than the
    city has: those nearest the map's centre (the gallery of a smaller map)."""
    n0 = len(g)
    if n <= n0:
        mid = (g.centres.min(axis=0) + g.centres.max(axis=0)) / 2.0
        order = np.argsort(np.abs(g.centres - mid).max(axis=1), kind='stable')
        return np.sort(order[:n])
    return np.arange(n) % n0


def scaled_cache(g: Gallery, n: int, path: Path) -> Path:
    """A cache of ``n`` tiles made of ``g``'s (see the module doc), written chunk by chunk."""
    src = _source_tiles(g, n)
    copy = np.arange(n) // len(g) if n > len(g) else np.zeros(n, np.int64)
    centres = g.centres[src] + np.stack([copy * COPY_STEP_M, np.zeros(n)], axis=1)
    counts = np.diff(g.kp_offsets)[src]
    key = dataclasses.replace(g.key, tiling=f"scale{n}-{g.key.tiling}")
    m = int(counts.sum())

    def rows(name):
        for a in range(0, n, _CHUNK):
            ids = src[a:a + _CHUNK]
            if name == 'descriptors':
                yield np.asarray(g.descriptors[ids])
            else:
                arr = getattr(g, name)
                yield np.concatenate([arr[g.kp_offsets[t]:g.kp_offsets[t + 1]] for t in ids])

    arrays = {'key': np.array(key.to_json()),
              'levels': np.array([[lv.index, lv.size_m, lv.tile_px, lv.stride_m] for lv in g.levels]),
              'centres': centres, 'heights': g.heights[src], 'level_of': g.level_of[src],
              'feature_kind': np.array(g.feature_kind),
              'descriptors': StreamedArray((n, g.descriptors.shape[1]), np.float32, lambda: rows('descriptors')),
              'kp_offsets': np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)}
    for name in ('keypoints', 'scores', 'local_desc'):
        a = getattr(g, name)
        arrays[name] = StreamedArray((m, *a.shape[1:]), a.dtype, lambda nm=name: rows(nm))
    return write_npz(path, arrays)


def _mib(kb: int) -> float:
    return round(kb / 1024.0, 1)


def _one(args, city: Path) -> dict:
    from anyvisloc_ros.core.localizer import Localizer
    from anyvisloc_ros.core.pipeline import make_descriptor, make_extractor, make_matcher, make_refine_matcher
    from anyvisloc_ros.data.maps import open_map
    cfg = config_from_args('fast', None, args.set)
    refmap = open_map(city, 'aerial')
    desc, ext, mat = make_descriptor(cfg), make_extractor(cfg), make_matcher(cfg)
    views = city_views(refmap, args.views, Path(args.dir) / f"views_scale_{args.views}.npz", seed=1, inner=0.4)
    t = time.perf_counter()
    g = Gallery.load(_cache_path(args, args.size))
    load_s = time.perf_counter() - t
    # The next start: the file is remembered as checked (docs/design.md, Gallery cache).
    t = time.perf_counter()
    Gallery.load(_cache_path(args, args.size))
    load_again_s = time.perf_counter() - t
    loc = Localizer(refmap, g, desc, ext, mat, cfg.localizer, refine_matcher=make_refine_matcher(cfg))
    before = {'vm_rss_mib': _mib(status_kb('VmRSS')), 'rss_anon_mib': _mib(status_kb('RssAnon'))}
    loc.localize(views[0].frame, views[0].prior(PRIOR_SIGMA_M))     # warm-up: first ONNX runs
    out = {'tiles': len(g), 'cache_mib': round(_cache_path(args, args.size).stat().st_size / 2 ** 20, 1),
           'load_s': load_s, 'load_again_s': load_again_s, 'memory_after_load': before}
    for prior in (PRIOR_SIGMA_M, None):
        ms, retrieve, fixes = [], [], 0
        for v in views:
            loc.reset()
            t = time.perf_counter()
            res = loc.localize(v.frame, v.prior(prior))
            ms.append((time.perf_counter() - t) * 1e3)
            retrieve.append(res.timings_ms.get('retrieve', 0.0))
            fixes += bool(res.ok)
        out['with_prior' if prior else 'without_prior'] = {
            'frames': len(ms), 'fixes': fixes, 'ms_p50': float(np.percentile(ms, 50)),
            'ms_p95': float(np.percentile(ms, 95)), 'retrieve_ms_p50': float(np.percentile(retrieve, 50))}
    out['memory_after_frames'] = {'vm_rss_mib': _mib(status_kb('VmRSS')), 'rss_anon_mib': _mib(status_kb('RssAnon')),
                                  'rss_file_mib': _mib(status_kb('RssFile')), 'vm_hwm_mib': _mib(status_kb('VmHWM'))}
    return out


def _cache_path(args, n: int) -> Path:
    return Path(args.dir) / 'scale' / f"gallery_{n}.npz"


def run(args) -> int:
    city, _ = make_city(args.dir, CitySpec())
    if args.size:
        emit_json(_one(args, city), args.out)
        return 0
    from anyvisloc_ros.core.pipeline import make_gallery
    from anyvisloc_ros.data.maps import open_map
    cfg = config_from_args('fast', None, args.set)
    g = make_gallery(open_map(city, 'aerial'), cfg, progress=True)
    rows = []
    for n in (int(v) for v in args.tiles.split(',')):
        path = _cache_path(args, n)
        if not path.exists():
            t = time.perf_counter()
            scaled_cache(g, n, path)
            print(f"wrote the {n}-tile cache in {time.perf_counter() - t:.0f} s", flush=True)
        out = Path(args.dir) / 'scale' / f"scale_{n}.json"
        cmd = [sys.executable, '-m', 'anyvisloc_ros.cli', 'bench', 'scale', '--dir', args.dir, '--size', str(n),
               '--views', str(args.views), '--out', str(out)]
        for s in args.set:
            cmd += ['--set', s]
        subprocess.run(cmd, check=True, env={**os.environ, 'GDAL_CACHEMAX': os.environ.get('GDAL_CACHEMAX', '64')})
        rows.append(json.loads(out.read_text()))
    result = {'machine': machine_info(threads=0), 'city_tiles': len(g), 'overrides': args.set,
              'views': args.views, 'prior_sigma_m': PRIOR_SIGMA_M, 'sizes': rows}
    emit_json(result, args.out)
    for r in rows:
        w, wo = r['with_prior'], r['without_prior']
        print(f"{r['tiles']:>7} tiles  cache {r['cache_mib']:>8.0f} MiB  load {r['load_s']:5.1f} s, "
              f"again {r.get('load_again_s', float('nan')):4.1f} s  "
              f"prior p50/p95 {w['ms_p50']:.0f}/{w['ms_p95']:.0f} ms  none {wo['ms_p50']:.0f}/{wo['ms_p95']:.0f} ms  "
              f"VmRSS {r['memory_after_frames']['vm_rss_mib']:.0f} MiB  RssAnon "
              f"{r['memory_after_frames']['rss_anon_mib']:.0f} MiB")
    return 0
