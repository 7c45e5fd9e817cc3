"""``anyvisloc bench city``: a city-size gallery (issue 13 item 4).

Makes (or reuses) the 40000 x 40000 px, 0.07 m/px city map with its DSM (tools/bench/citykit.py), then
in two fresh processes, so that each one's peak memory is its own:

* **build**: the gallery with local features at the 'fast' preset (plus ``--set`` overrides):
  build time, tiles, cache size on disk, peak memory (VmHWM, and RssAnon / VmRSS sampled every
  50 ms).  An interrupted build resumes (run the command again).
* **serve**: a Localizer on that cache: start-up time (map open, map hash, gallery load) and
  memory after N rendered views, localized with and without a position prior.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from anyvisloc_ros.tools.bench.benchkit import emit_json, machine_info
from anyvisloc_ros.tools.bench.citykit import CitySpec, MemorySampler, city_views, make_city, status_kb
from anyvisloc_ros.tools.common.runner import config_from_args

__all__ = ['configure', 'run']

#: Position prior of the served views, metres (1 sigma).
PRIOR_SIGMA_M = 20.0


def configure(p):
    p.add_argument('--dir', default='runs/city', help='where the city map lives (kept for reruns)')
    p.add_argument('--set', action='append', default=[], metavar='KEY=VALUE',
                   help="config overrides on the 'fast' preset (default: none, the default tiling)")
    p.add_argument('--views', type=int, default=10, help='rendered views the localizer serves')
    p.add_argument('--stage', choices=['all', 'build', 'serve'], default='all',
                   help="'all' runs build and serve, each in a fresh process")
    p.add_argument('--out', help='write the figures as JSON here')


def _mib(kb: int) -> float:
    return round(kb / 1024.0, 1)


def _memory(sampler: MemorySampler | None = None) -> dict:
    out = {'vm_hwm_mib': _mib(status_kb('VmHWM')), 'vm_rss_mib': _mib(status_kb('VmRSS')),
           'rss_anon_mib': _mib(status_kb('RssAnon')), 'rss_file_mib': _mib(status_kb('RssFile'))}
    if sampler is not None:
        out.update(peak_rss_anon_mib=_mib(sampler.peak_anon), peak_vm_rss_mib=_mib(sampler.peak_rss))
    return out


def _build(args, city: Path) -> dict:
    from anyvisloc_ros.core.pipeline import make_gallery
    from anyvisloc_ros.data.maps import open_map
    cfg = config_from_args('fast', None, args.set)
    with MemorySampler() as mem:
        t = time.perf_counter()
        refmap = open_map(city, 'aerial')
        open_s = time.perf_counter() - t
        t = time.perf_counter()
        refmap.content_hash()
        hash_s = time.perf_counter() - t
        t = time.perf_counter()
        g = make_gallery(refmap, cfg, progress=True)
        build_s = time.perf_counter() - t
    cache = sorted((city / '.anyvisloc_cache').glob('gallery_*.npz'), key=lambda p: p.stat().st_mtime)[-1]
    return {'map_open_s': open_s, 'map_hash_s': hash_s, 'build_s': build_s, 'tiles': len(g),
            'levels': [round(lv.size_m, 1) for lv in g.levels], 'keypoints': int(g.kp_offsets[-1]),
            'cache': str(cache), 'cache_mib': round(cache.stat().st_size / 2 ** 20, 1),
            'tiles_per_s': len(g) / build_s, **_memory(mem)}


def _serve(args, city: Path) -> dict:
    from anyvisloc_ros.core.pipeline import make_gallery, make_localizer
    from anyvisloc_ros.core.result import Status
    from anyvisloc_ros.data.maps import open_map
    cfg = config_from_args('fast', None, args.set)
    t0 = time.perf_counter()
    refmap = open_map(city, 'aerial')
    t_open = time.perf_counter()
    refmap.content_hash()
    t_hash = time.perf_counter()
    g = make_gallery(refmap, cfg, progress=False)
    t_gallery = time.perf_counter()
    loc = make_localizer(refmap, cfg, gallery=g)
    t_ready = time.perf_counter()
    started = _memory()
    views = city_views(refmap, args.views, Path(args.dir) / f"views_{args.views}.npz")
    loc.localize(views[0].frame, views[0].prior(PRIOR_SIGMA_M))     # warm-up: first ONNX runs
    rows = []
    for v in views:
        for sigma in (PRIOR_SIGMA_M, None):
            loc.reset()   # the views are far apart: each one is a first fix, not a jump
            t = time.perf_counter()
            res = loc.localize(v.frame, v.prior(sigma))
            ms = (time.perf_counter() - t) * 1e3
            err = float(np.linalg.norm(res.pose.C[:2] - v.pose.C[:2])) if res.status is Status.FIX else None
            rows.append({'view': int(v.frame.stamp), 'prior': sigma is not None, 'ms': ms,
                         'status': res.status.name, 'reason': None if res.reason is None else res.reason.name,
                         'error_m': err})
    out = {'startup_s': t_ready - t0, 'map_open_s': t_open - t0, 'map_hash_s': t_hash - t_open,
           'gallery_load_s': t_gallery - t_hash, 'models_s': t_ready - t_gallery, 'tiles': len(loc.gallery),
           'memory_after_start': started, 'memory_after_frames': _memory(), 'frames': len(rows)}
    for prior in (True, False):
        sel = [r for r in rows if r['prior'] == prior]
        ms = np.array([r['ms'] for r in sel])
        errs = [r['error_m'] for r in sel if r['error_m'] is not None]
        out['with_prior' if prior else 'without_prior'] = {
            'frames': len(sel), 'fixes': len(errs), 'ms_p50': float(np.percentile(ms, 50)),
            'ms_p95': float(np.percentile(ms, 95)), 'error_m_median': float(np.median(errs)) if errs else None}
    out['rows'] = rows
    return out


def _child(args, stage: str) -> dict:
    out = Path(args.dir) / f"city_{stage}.json"
    cmd = [sys.executable, '-m', 'anyvisloc_ros.cli', 'bench', 'city', '--dir', args.dir, '--stage', stage,
           '--views', str(args.views), '--out', str(out)]
    for s in args.set:
        cmd += ['--set', s]
    # GDAL's block cache would otherwise grow to 5 % of RAM while tiles are read from the GeoTIFF.
    subprocess.run(cmd, check=True, env={**os.environ, 'GDAL_CACHEMAX': os.environ.get('GDAL_CACHEMAX', '64')})
    return json.loads(out.read_text())


def run(args) -> int:
    city, made = make_city(args.dir, CitySpec())
    if args.stage != 'all':
        out = (_build if args.stage == 'build' else _serve)(args, city)
        emit_json(out, args.out)
        return 0
    out = {'machine': machine_info(threads=0), 'map': str(city), 'map_px': CitySpec().size_px,
           'gsd_m': CitySpec().gsd, 'make_map_s': made, 'overrides': args.set,
           'build': _child(args, 'build'), 'serve': _child(args, 'serve')}
    emit_json({k: v for k, v in out.items() if k != 'serve'} | {'serve': {k: v for k, v in out['serve'].items()
                                                                           if k != 'rows'}}, None)
    if args.out:
        Path(args.out).write_text(json.dumps(out, indent=2) + '\n')
    b, s = out['build'], out['serve']
    print(f"\ncity {out['map_px']} px at {out['gsd_m']} m/px: {b['tiles']} tiles built in {b['build_s']:.0f} s, "
          f"cache {b['cache_mib']:.0f} MiB, build VmHWM {b['vm_hwm_mib']:.0f} MiB (heap peak "
          f"{b['peak_rss_anon_mib']:.0f} MiB); localizer up in {s['startup_s']:.1f} s, VmRSS "
          f"{s['memory_after_frames']['vm_rss_mib']:.0f} MiB after {s['frames']} frames")
    return 0
