"""``anyvisloc demo``: the main job on the embedded demo scene, from nothing.

1. generate the demo town (the project's own synthetic scene, both map modes) unless present;
2. take the sample bag ``bags/demo_town`` (made by the replayer from that town; regenerated with
   ``--make-bag`` or when missing);
3. start the real gallery node (it builds the gallery cache) and the localizer node, and replay
   the bag into them over DDS;
4. print A@5/10/20 m, the median error and the latency, and write the report with plots.

The town is deterministic (seed, size and GSD fixed here), so the bag's ground truth and the
regenerated map agree byte for byte; the localizer checks the map hash against the gallery.
"""
from __future__ import annotations

import argparse
import json
import logging
import shutil
import sys
import tempfile
import time
from pathlib import Path

DEMO_SEED = 1
DEMO_SIZE_PX = 2048
DEMO_GSD = 0.25
DEMO_VIEWS = 12
DEMO_VIEW_SEED = 11
#: The demo flies 80-200 m above ground, so the gallery only needs those tile sizes.
DEMO_ALTITUDE = (80.0, 200.0)
DEMO_PITCH = (35.0, 90.0)
DEMO_OVERRIDES = [f'gallery.altitude_min_m={DEMO_ALTITUDE[0]}', f'gallery.altitude_max_m={DEMO_ALTITUDE[1]}']
REPO = Path(__file__).resolve().parents[2]
DEMO_BAG = REPO / 'bags' / 'demo_town'


def configure(p):
    p.add_argument('--dir', default='demo', help='working folder (scene, gallery cache, report)')
    p.add_argument('--bag', default=str(DEMO_BAG), help='bag to replay (default: the shipped sample bag)')
    p.add_argument('--make-bag', action='store_true', help='re-render the views and rewrite the sample bag')
    p.add_argument('--preset', default='fast', help='localizer preset (fast, accurate, sift)')
    p.add_argument('--no-progress', action='store_true')


def ensure_scene(root: Path) -> Path:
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
    generate_town(TownSpec(seed=DEMO_SEED, size_px=DEMO_SIZE_PX, gsd=DEMO_GSD), scene)
    print(f"[demo] scene: town seed {DEMO_SEED}, {DEMO_SIZE_PX} px at {DEMO_GSD} m/px "
          f"({DEMO_SIZE_PX * DEMO_GSD:.0f} m square, aerial + satellite) in {time.perf_counter() - t0:.1f} s -> {scene}")
    return scene


def make_bag(scene: Path, bag: Path, progress: bool) -> Path:
    """Render the demo views of ``scene`` and replay them into ``bag`` (what bags/README.md says)."""
    from anyvisloc_ros.core.refmap import ReferenceMap
    from anyvisloc_ros.data.synthetic.views import ViewSamplingConfig, render_views, sample_views
    from anyvisloc_ros.tools.replay import ReplayOptions, replay

    refmap = ReferenceMap.open_anyvisloc(scene, 'aerial')
    views = sample_views(refmap, ViewSamplingConfig(n=DEMO_VIEWS, seed=DEMO_VIEW_SEED, altitude_range=DEMO_ALTITUDE,
                                                    pitch_range=DEMO_PITCH))
    with tempfile.TemporaryDirectory() as tmp:
        samples = Path(tmp) / 'views'
        render_views(refmap, views, samples, 'L01', progress=progress)
        (samples / 'source.json').write_text(json.dumps({'scene': str(scene.resolve()), 'mode': 'aerial'}))
        if bag.exists():
            shutil.rmtree(bag)
        replay([samples], bag, ReplayOptions(jpeg_quality=85, progress=progress))
    size = sum(f.stat().st_size for f in bag.iterdir())
    print(f"[demo] bag: {len(views)} frames -> {bag} ({size / 1e6:.1f} MB)")
    return bag


def run(args) -> int:
    logging.basicConfig(level=logging.WARNING, format='%(levelname)s %(name)s: %(message)s')
    root = Path(args.dir)
    root.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    scene = ensure_scene(root)
    bag = Path(args.bag)
    if args.make_bag or not (bag / 'metadata.yaml').exists():
        make_bag(scene, bag, not args.no_progress)
    else:
        print(f"[demo] bag: {bag} (shipped sample bag)")

    from anyvisloc_ros.tools import bag_eval, evaluate

    cfg = evaluate.config_from_args(args.preset, None, DEMO_OVERRIDES)
    out = root / 'report'
    print(f"[demo] starting the gallery and localizer nodes and replaying the bag over DDS "
          f"(preset {args.preset}; the first run builds the gallery cache)...", flush=True)
    s = bag_eval.evaluate_bag(bag, cfg, out, map_path=str(scene), mode='aerial', rate='max',
                              progress=not args.no_progress)
    a = s['accuracy']
    lat = s.get('latency_dds_ms', {})
    print("\n[demo] result: the demo bag through the real nodes over DDS")
    print(f"  frames {s['samples']}, FIX {s['fixes']}")
    print(f"  A@5m {a['A@5m']*100:.1f}%  A@10m {a['A@10m']*100:.1f}%  A@20m {a['A@20m']*100:.1f}%  "
          f"median error {s['median_error_m']:.2f} m")
    print(f"  latency (image published -> NavSatFix received): p50 {lat.get('p50', float('nan')):.0f} ms, "
          f"p95 {lat.get('p95', float('nan')):.0f} ms")
    print(f"  report with plots: {out}  (node outputs recorded in {out / 'outputs'}; "
          f"total {time.perf_counter() - t0:.0f} s)")
    return 0


if __name__ == '__main__':
    p = argparse.ArgumentParser()
    configure(p)
    sys.exit(run(p.parse_args()))
