"""``anyvisloc bench latency``: the same bag frames over DDS (real nodes) and in-process, one run."""
from __future__ import annotations

import json
import math
import time
from pathlib import Path

import numpy as np

from anyvisloc_ros import interfaces as itf
from anyvisloc_ros.config import Config
from anyvisloc_ros.core.localizer import Frame, Prior
from anyvisloc_ros.core.pipeline import make_localizer
from anyvisloc_ros.data.maps import open_map
from anyvisloc_ros.tools.common.bagio import iter_frames
from anyvisloc_ros.tools.common.runner import config_from_args
from anyvisloc_ros.tools.demo import scene as demo_scene
from anyvisloc_ros.tools.evaluation.dds_eval import bag_anchor, evaluate_bag, map_from_bag

__all__ = ['configure', 'in_process_latency', 'run']


def in_process_latency(bag: Path, cfg: Config, map_path: str, mode: str = 'aerial') -> dict:
    """The same bag frames through the core in this process: per-frame ``localize`` latency and
    accuracy, for the side-by-side comparison with the DDS figures."""
    refmap = open_map(map_path, mode)
    loc = make_localizer(refmap, cfg, progress=False)
    anchor = bag_anchor(bag, refmap)
    mount = itf.default_mount()
    lat, errs = [], []
    for f in iter_frames(bag):
        if f.image is None or f.camera is None or f.imu_R is None or f.altitude is None:
            continue
        conv = float(anchor.grid_convergence_deg(f.gt_pose.C[:2])) if anchor is not None else 0.0
        R_wc = itf.imu_to_camera_R(f.imu_R, mount, conv)
        loc.reset()
        prior = Prior(attitude=R_wc, altitude=f.altitude, altitude_ref='datum' if f.altitude_form == 'datum' else 'agl')
        t = time.perf_counter()
        res = loc.localize(Frame(image=f.image, camera=f.camera, stamp=f.stamp_ns * 1e-9), prior)
        lat.append((time.perf_counter() - t) * 1e3)
        errs.append(float(np.linalg.norm(res.pose.C[:2] - f.gt_pose.C[:2])) if res.ok else math.inf)
    e = np.array(errs)
    return {'frames': len(lat), 'fixes': int(np.isfinite(e).sum()),
            'A@5m': float(np.mean(e <= 5.0)) if len(e) else float('nan'),
            'latency_ms': {'p50': float(np.percentile(lat, 50)), 'p95': float(np.percentile(lat, 95))} if lat else {}}


def configure(p):
    p.add_argument('bag', nargs='?', default=None, help='replayer bag (default: the demo sample bag)')
    p.add_argument('--map', help='reference scene (default: the demo town, generated if missing)')
    p.add_argument('--preset', default='fast')
    p.add_argument('--set', action='append', default=[], metavar='KEY=VALUE')
    p.add_argument('--out', default='runs/latency')


def run(args) -> int:
    """``anyvisloc bench latency``: the same frames over DDS (real nodes) and in-process, one run."""
    if args.bag is None:
        scene = demo_scene.ensure_scene(Path('demo'))
        bag, overrides = demo_scene.DEMO_BAG, demo_scene.DEMO_OVERRIDES + list(args.set)
    else:
        bag, overrides, scene = Path(args.bag), list(args.set), None
    map_path = args.map or (str(scene) if scene else map_from_bag(bag))
    cfg = config_from_args(args.preset, None, overrides)
    inproc = in_process_latency(bag, cfg, map_path)
    dds = evaluate_bag(bag, cfg, Path(args.out), map_path=map_path, rate='max', progress=False)
    lat = dds.get('latency_dds_ms', {})
    rows = [
        '| path | frames | FIX | A@5m | latency p50 (ms) | latency p95 (ms) |', '|---|---|---|---|---|---|',
        f"| in-process `Localizer.localize` | {inproc['frames']} | {inproc['fixes']} | {inproc['A@5m']*100:.0f}% | "
        f"{inproc['latency_ms'].get('p50', float('nan')):.0f} | {inproc['latency_ms'].get('p95', float('nan')):.0f} |",
        f"| over DDS: image published -> NavSatFix received | {dds['samples']} | {dds['fixes']} | "
        f"{dds['accuracy']['A@5m']*100:.0f}% | {lat.get('p50', float('nan')):.0f} | {lat.get('p95', float('nan')):.0f} |",
    ]
    table = '\n'.join(rows) + '\n'
    print(table)
    Path(args.out).mkdir(parents=True, exist_ok=True)
    (Path(args.out) / 'latency.md').write_text(table)
    (Path(args.out) / 'latency.json').write_text(json.dumps({'in_process': inproc, 'dds': lat}, indent=2))
    return 0
