"""``anyvisloc demo``: the main job on the embedded demo scene, from nothing.

1. generate the demo town (the project's own synthetic scene, both map modes) unless present;
2. render drone views of it with exact ground truth (AnyVisLoc samples);
3. build the gallery (cached) and localize every view through the core;
4. print A@5/10/20 m, the median error and the latency, and write the report with plots.

Every step is skipped when its output is already there and current, so a second run is quick.
"""
from __future__ import annotations

import argparse
import logging
import sys
import time
from pathlib import Path

DEMO_SEED = 1
DEMO_VIEW_SEED = 11


def configure(p):
    p.add_argument('--dir', default='demo', help='working folder (scene, views, report)')
    p.add_argument('--views', type=int, default=24, help='number of drone views to render')
    p.add_argument('--size-px', type=int, default=2048, help='demo town size in pixels')
    p.add_argument('--gsd', type=float, default=0.25, help='demo town ground sampling distance (m/px)')
    p.add_argument('--preset', default='fast', help='localizer preset (fast, accurate, sift)')
    p.add_argument('--no-progress', action='store_true')


def _ensure_scene(root: Path, args) -> Path:
    from anyvisloc_ros.data.anyvisloc import find_reference_json
    from anyvisloc_ros.data.synthetic.town import TownSpec, generate_town

    scene = root / 'scene'
    try:
        find_reference_json(scene)
        print(f"[demo] scene: {scene} (already generated)")
        return scene
    except ValueError:
        pass
    t0 = time.perf_counter()
    scene = Path(generate_town(TownSpec(seed=DEMO_SEED, size_px=args.size_px, gsd=args.gsd), scene))
    print(f"[demo] scene: generated town seed {DEMO_SEED}, {args.size_px} px at {args.gsd} m/px "
          f"({args.size_px * args.gsd:.0f} m square) in {time.perf_counter() - t0:.1f} s -> {scene}")
    return scene


def _ensure_views(scene: Path, args) -> int:
    from anyvisloc_ros.core.refmap import ReferenceMap
    from anyvisloc_ros.data.anyvisloc import open_scene
    from anyvisloc_ros.data.synthetic.views import ViewSamplingConfig, render_views, sample_views

    have = len(open_scene(scene).sample_paths)
    if have >= args.views:
        print(f"[demo] views: {have} in {scene} (already rendered)")
        return have
    t0 = time.perf_counter()
    refmap = ReferenceMap.open_anyvisloc(scene, 'aerial')
    views = sample_views(refmap, ViewSamplingConfig(n=args.views, seed=DEMO_VIEW_SEED))
    render_views(refmap, views, scene, open_scene(scene).reference.scene_id, progress=not args.no_progress)
    print(f"[demo] views: rendered {len(views)} drone views (altitude 30-300 m, pitch 20-90 deg) "
          f"in {time.perf_counter() - t0:.1f} s")
    return len(views)


def run(args) -> int:
    logging.basicConfig(level=logging.WARNING, format='%(levelname)s %(name)s: %(message)s')
    root = Path(args.dir)
    root.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    scene = _ensure_scene(root, args)
    _ensure_views(scene, args)

    from anyvisloc_ros.tools import evaluate

    ev = argparse.Namespace(scenes=str(scene), map=None, mode='aerial', preset=args.preset, config=None, set=[],
                            compare=None, compare_set=[], limit=None, out=str(root / 'report'),
                            prior_noise=(0.0, 0.0, 0.0), position_prior=-1.0, altitude_ref='datum', seed=0,
                            no_progress=args.no_progress)
    rc = evaluate.run(ev)
    if rc:
        return rc
    import json
    s = json.loads((root / 'report' / 'summary.json').read_text())
    a = s['accuracy']
    lat = s['timing_ms'].get('total', {})
    print("\n[demo] result on the demo town (core, in-process):")
    print(f"  A@5m {a['A@5m']*100:.1f}%  A@10m {a['A@10m']*100:.1f}%  A@20m {a['A@20m']*100:.1f}%  "
          f"median error {s['median_error_m']:.2f} m  latency p50 {lat.get('p50', float('nan')):.0f} ms "
          f"p95 {lat.get('p95', float('nan')):.0f} ms")
    print(f"  report with plots: {root / 'report'}  (total {time.perf_counter() - t0:.0f} s)")
    return 0


if __name__ == '__main__':
    p = argparse.ArgumentParser()
    configure(p)
    sys.exit(run(p.parse_args()))
