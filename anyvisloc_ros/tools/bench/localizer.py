"""``anyvisloc bench localizer``: end-to-end per-frame latency of the core, plus retrieval speed.

Speed targets (issue 4): CPU, 2 cores, 1024-px query, top-5 re-rank, cached tile features,
1,000+ tiles: median <= 300 ms and p95 <= 600 ms per frame; retrieval over 10,000 tiles <= 10 ms.
The frames come from an AnyVisLoc scene's samples (e.g. the demo town), localized with the
attitude and altitude priors and no position prior, so retrieval searches the whole map.
"""
from __future__ import annotations

import logging
import time
from pathlib import Path

import numpy as np

from anyvisloc_ros.core.localizer import Frame
from anyvisloc_ros.core.pipeline import make_localizer
from anyvisloc_ros.core.retrieval import l2_normalize, search
from anyvisloc_ros.data.anyvisloc import iter_samples, open_scene
from anyvisloc_ros.data.maps import open_map, resolve_map
from anyvisloc_ros.data.priors import PriorNoise, make_prior
from anyvisloc_ros.tools.bench.benchkit import emit_json, load_average, machine_info
from anyvisloc_ros.tools.common.runner import config_from_args

__all__ = ['configure', 'retrieval_latency', 'run']


def configure(p):
    p.add_argument('scene', help='AnyVisLoc scene (or samples folder with source.json)')
    p.add_argument('--map', help='reference scene (default: from the samples)')
    p.add_argument('--mode', default='aerial')
    p.add_argument('--preset', default='fast')
    p.add_argument('--set', action='append', default=[], metavar='KEY=VALUE')
    p.add_argument('--frames', type=int, default=40)
    p.add_argument('--warmup', type=int, default=3)
    p.add_argument('--out', help='write the figures as JSON here')


def retrieval_latency(dim: int, n: int = 10_000, repeats: int = 200, k: int = 20) -> dict:
    rng = np.random.default_rng(0)
    db = l2_normalize(rng.normal(size=(n, dim)).astype(np.float32))
    q = l2_normalize(rng.normal(size=dim).astype(np.float32))
    for _ in range(10):
        search(q, db, k)
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        search(q, db, k)
        ts.append((time.perf_counter() - t) * 1e3)
    return {'tiles': n, 'dim': dim, 'k': k, 'p50_ms': float(np.median(ts)), 'p95_ms': float(np.percentile(ts, 95))}


def run(args) -> int:
    logging.basicConfig(level=logging.WARNING)
    cfg = config_from_args(args.preset, None, args.set)
    machine = machine_info(cfg.models.threads)   # before the run: its load average is the start's
    scene = Path(args.scene)
    refmap = open_map(resolve_map(scene, args.map), args.mode)
    t0 = time.perf_counter()
    loc = make_localizer(refmap, cfg)
    build_s = time.perf_counter() - t0
    noise = PriorNoise()
    rng = noise.rng()
    paths = open_scene(scene).sample_paths[: args.frames + args.warmup]
    totals, stages, fixes = [], {}, 0
    for i, (_, s) in enumerate(iter_samples(paths)):
        if isinstance(s, Exception):
            continue
        loc.reset()
        prior = make_prior(s, refmap, noise, rng)
        res = loc.localize(Frame(image=s.image, camera=s.camera), prior)
        if i < args.warmup:
            continue
        totals.append(res.timings_ms['total'])
        fixes += res.ok
        for k, v in res.timings_ms.items():
            stages.setdefault(k, []).append(v)
    out = {
        'machine': machine,
        'preset': args.preset, 'overrides': args.set, 'tiles': len(loc.gallery),
        'cached_tile_features': loc.gallery.has_features, 'frames': len(totals), 'fixes': fixes,
        'query_size': f"{s.camera.width}x{s.camera.height}", 'gallery_build_s': build_s,
        'per_frame_ms': {'p50': float(np.median(totals)), 'p95': float(np.percentile(totals, 95)),
                         'mean': float(np.mean(totals))},
        'stages_ms_p50': {k: float(np.median(v)) for k, v in stages.items()},
        'retrieval_10k': retrieval_latency(int(loc.gallery.descriptors.shape[1])),
    }
    out['machine']['load_average_end'] = load_average()
    emit_json(out, args.out)
    print(f"\nper frame: p50 {out['per_frame_ms']['p50']:.0f} ms, p95 {out['per_frame_ms']['p95']:.0f} ms over "
          f"{len(totals)} frames ({len(loc.gallery)} tiles, {args.preset}); retrieval over 10k tiles: "
          f"p50 {out['retrieval_10k']['p50_ms']:.2f} ms")
    return 0
