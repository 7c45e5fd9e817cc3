"""``anyvisloc demo``: the main job on the embedded demo scene, from nothing.

1. generate the demo town (the project's own synthetic scene, both map modes) unless present;
2. take the sample bag ``bags/demo_town`` (made by the replayer from that town; regenerated with
   ``--make-bag`` or when missing);
3. start the real gallery node (it builds the gallery cache) and the localizer node, and replay
   the bag into them over DDS;
4. print A@5/10/20 m, the median error and the latency, and write the report with plots.

The scene and the bag are :mod:`anyvisloc_ros.tools.demo.scene`'s.
"""
from __future__ import annotations

import argparse
import logging
import sys
import time
from pathlib import Path

from anyvisloc_ros.tools.common.runner import config_from_args
from anyvisloc_ros.tools.demo.scene import DEMO_BAG, DEMO_OVERRIDES, ensure_scene, make_bag
from anyvisloc_ros.tools.evaluation.dds_eval import evaluate_bag

__all__ = ['configure', 'run']


def configure(p):
    p.add_argument('--dir', default='demo', help='working folder (scene, gallery cache, report)')
    p.add_argument('--bag', default=str(DEMO_BAG), help='bag to replay (default: the shipped sample bag)')
    p.add_argument('--make-bag', action='store_true', help='re-render the views and rewrite the sample bag')
    p.add_argument('--preset', default='fast', help='localizer preset (fast, accurate, sift)')
    p.add_argument('--no-progress', action='store_true')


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

    cfg = config_from_args(args.preset, None, DEMO_OVERRIDES)
    out = root / 'report'
    print(f"[demo] starting the gallery and localizer nodes and replaying the bag over DDS "
          f"(preset {args.preset}; the first run builds the gallery cache)...", flush=True)
    s = evaluate_bag(bag, cfg, out, map_path=str(scene), mode='aerial', rate='max',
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
