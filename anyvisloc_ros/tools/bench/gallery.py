"""``anyvisloc bench gallery-memory``: peak memory while building the gallery of a map bigger than
one wants in memory (default: a generated 20000 x 20000 px town, 5 x 5 km at 0.25 m/px).

Memory is sampled from /proc/self/status every 50 ms: ``RssAnon`` (heap: what must stay bounded)
and ``VmRSS`` (also counts file-backed pages of the memory-mapped map, which the kernel drops under
pressure).  The map's in-memory size (H x W x 3 bytes + DSM) is printed beside them.
"""
from __future__ import annotations

import time
from pathlib import Path

from anyvisloc_ros.core.pipeline import make_gallery
from anyvisloc_ros.data.anyvisloc import find_reference_json
from anyvisloc_ros.data.maps import open_map
from anyvisloc_ros.data.synthetic.town import TownSpec, generate_town
from anyvisloc_ros.tools.bench.benchkit import emit_json, procedural_texture
from anyvisloc_ros.tools.bench.citykit import MemorySampler, status_kb
from anyvisloc_ros.tools.common.runner import config_from_args

__all__ = ['configure', 'configure_onnx', 'run', 'run_onnx']


def configure(p):
    p.add_argument('--dir', default='runs/bigmap', help='where the generated map lives (kept for reruns)')
    p.add_argument('--size-px', type=int, default=20000)
    p.add_argument('--gsd', type=float, default=0.25)
    p.add_argument('--seed', type=int, default=5)
    p.add_argument('--set', action='append', default=['gallery.altitude_min_m=150', 'gallery.cache_local_features=false'],
                   metavar='KEY=VALUE', help='config overrides (default: 150-300 m tiling, no local features)')
    p.add_argument('--out', help='write the figures as JSON here')


def run(args) -> int:
    root = Path(args.dir)
    scene = root / f"town_{args.size_px}"
    t0 = time.perf_counter()
    try:
        find_reference_json(scene)
        gen_s = 0.0
    except ValueError:
        with MemorySampler() as gen_mem:
            generate_town(TownSpec(seed=args.seed, size_px=args.size_px, gsd=args.gsd), scene)
        gen_s = time.perf_counter() - t0
        print(f"generated {args.size_px} px town in {gen_s:.0f} s (peak RssAnon {gen_mem.peak_anon / 1024:.0f} MiB)")
    cfg = config_from_args('fast', None, args.set)
    base_anon = status_kb('RssAnon')
    t1 = time.perf_counter()
    with MemorySampler() as mem:
        refmap = open_map(scene, 'aerial')
        g = make_gallery(refmap, cfg, progress=True)
    build_s = time.perf_counter() - t1
    h, w = refmap.ortho.shape
    dh, dw = refmap.dsm.shape
    whole_mib = (h * w * 3 + dh * dw * 4) / 2 ** 20
    out = {'map_px': [h, w], 'map_in_memory_mib': whole_mib, 'tiles': len(g), 'levels': len(g.levels),
           'build_s': build_s, 'generate_s': gen_s, 'rss_anon_before_mib': base_anon / 1024,
           'peak_rss_anon_mib': mem.peak_anon / 1024, 'peak_vm_rss_mib': mem.peak_rss / 1024,
           'overrides': args.set, 'date': time.strftime('%Y-%m-%d')}
    emit_json(out, args.out)
    print(f"\n{h}x{w} px map ({whole_mib:.0f} MiB if loaded whole): {len(g)} tiles in {build_s:.0f} s, "
          f"peak heap (RssAnon) {mem.peak_anon / 1024:.0f} MiB, peak RSS incl. mapped map pages "
          f"{mem.peak_rss / 1024:.0f} MiB")
    return 0


# -- onnxruntime memory over many input shapes (docs/design.md, Concurrency and bounds) ---------------------

def configure_onnx(p):
    p.add_argument('--frames', type=int, default=300)
    p.add_argument('--extractor', default='xfeat')
    p.add_argument('--matcher', default='lighterglue')
    p.add_argument('--out')


def run_onnx(args) -> int:
    """RssAnon after each of N frames of random size (and random keypoint counts for the matcher)."""
    import numpy as np

    from anyvisloc_ros.core.features import FeatureConfig, create_extractor, create_matcher

    rng = np.random.default_rng(0)
    cfg = FeatureConfig(max_size=None, top_k=2048)
    ext = create_extractor(args.extractor, cfg)
    mat = create_matcher(args.matcher, cfg) if args.matcher else None
    base = procedural_texture(1200, 1000, seed=1)
    trace = []
    prev = None
    for i in range(args.frames):
        h, w = int(rng.integers(240, 1000)), int(rng.integers(320, 1200))
        f = ext.extract(np.ascontiguousarray(base[:h, :w]))
        if mat is not None:
            k = int(rng.integers(200, len(f) + 1)) if len(f) > 200 else len(f)
            cur = f.top(k)
            if prev is not None:
                mat.match(prev, cur)
            prev = cur
        trace.append(status_kb('RssAnon') / 1024)
        if (i + 1) % 50 == 0:
            print(f"frame {i + 1}: RssAnon {trace[-1]:.0f} MiB", flush=True)
    warm = trace[min(20, len(trace) - 1)]
    out = {'frames': len(trace), 'extractor': args.extractor, 'matcher': args.matcher,
           'rss_anon_mib_after_20': warm, 'rss_anon_mib_last': trace[-1], 'rss_anon_mib_max': max(trace),
           'growth_after_warmup_mib': trace[-1] - warm, 'date': time.strftime('%Y-%m-%d')}
    emit_json(out, args.out, saved={'summary': out, 'trace_mib': trace})
    return 0
