"""``anyvisloc evaluate``: run every sample of AnyVisLoc scenes through the core and score it.

Writes a run folder with ``summary.json``, ``samples.csv``, ``failed.jsonl`` and PNG plots
(:mod:`anyvisloc_ros.tools.report`).  ``--compare`` runs a second config on the very same samples
and writes both side by side; ``--bag`` goes through the real nodes instead
(:mod:`anyvisloc_ros.tools.bag_eval`, which the CLI dispatches to).

Two accuracies are reported, because the paper and a flight controller want different things:

* ``accuracy`` -- the product: only FIX results count, a NO_FIX is a miss;
* ``accuracy_ungated`` -- the paper's protocol: the best PnP pose is taken whatever the gates
  say (only a frame with no PnP solution at all is a miss).
"""
from __future__ import annotations

import logging
import sys
import time
from pathlib import Path

from anyvisloc_ros import config
from anyvisloc_ros.data.priors import PriorNoise
from anyvisloc_ros.errors import ConfigError
from anyvisloc_ros.tools.integrity import annotate_run
from anyvisloc_ros.tools.report import compare_table, print_summary, write_json, write_report
from anyvisloc_ros.tools.runner import collect_sample_paths, config_from_args, run_config

__all__ = ['configure', 'run']


def configure(p):
    p.add_argument('scenes', nargs='?',
                   help='an AnyVisLoc scene folder (or a folder of samples with source.json), or a root')
    p.add_argument('--bag', help='evaluate a replayer bag through the real nodes over DDS instead')
    p.add_argument('--rate', default='max', choices=('max', 'recorded'),
                   help='--bag: as fast as the localizer keeps up, or at the recorded rate')
    p.add_argument('--map', help='reference scene folder / reference JSON / ortho GeoTIFF (default: from the samples)')
    p.add_argument('--mode', default='aerial', choices=('aerial', 'satellite'), help='reference map mode')
    p.add_argument('--preset', default='fast', help='config preset: fast, accurate, sift')
    p.add_argument('--config', help='YAML config (plain or ROS form)')
    p.add_argument('--set', action='append', default=[], metavar='KEY=VALUE', help='override a config leaf')
    p.add_argument('--compare', metavar='PRESET_OR_YAML', help='second config run on the same samples')
    p.add_argument('--compare-set', action='append', default=[], metavar='KEY=VALUE')
    p.add_argument('--limit', type=int, help='at most this many samples')
    p.add_argument('--out', default=None, help='run folder (default runs/<timestamp>)')
    p.add_argument('--prior-noise', type=float, nargs=3, default=(0.0, 0.0, 0.0),
                   metavar=('YAW_DEG', 'PITCH_DEG', 'ALT_M'), help='Gaussian sigma added to the priors')
    p.add_argument('--position-prior', type=float, default=-1.0, metavar='SIGMA_M',
                   help='give a position prior with this sigma (default: none, search the whole map)')
    p.add_argument('--altitude-ref', default='datum', choices=('datum', 'agl'))
    p.add_argument('--seed', type=int, default=0)
    p.add_argument('--no-progress', action='store_true')


def run(args) -> int:
    logging.basicConfig(level=logging.INFO, format='%(levelname)s %(name)s: %(message)s')
    if not args.scenes:
        print("anyvisloc evaluate: give SCENE_OR_ROOT or --bag BAG", file=sys.stderr)
        return 2
    try:
        noise = PriorNoise(*args.prior_noise, position_m=args.position_prior, seed=args.seed)
        cfg_a = config_from_args(args.preset, args.config, args.set)
        cfg_b = None
        if args.compare:
            if args.compare.endswith(('.yaml', '.yml')):
                cfg_b = config_from_args(None, args.compare, args.compare_set)
            else:
                cfg_b = config_from_args(args.compare, None, args.compare_set)
    except (ConfigError, config.ConfigError) as e:  # one class once config.py takes errors.ConfigError
        print(f"anyvisloc evaluate: {e}", file=sys.stderr)
        return 2
    root = Path(args.scenes)
    scenes = collect_sample_paths(root, args.limit)
    if not any(p for _, p in scenes):
        print(f"anyvisloc evaluate: no samples under {root}", file=sys.stderr)
        return 2
    out = Path(args.out or f"runs/{time.strftime('%Y%m%d-%H%M%S')}")
    progress = not args.no_progress
    runs = [(args.preset if not args.config else Path(args.config).stem, cfg_a)]
    if cfg_b is not None:
        runs.append((args.compare if not args.compare.endswith(('.yaml', '.yml')) else Path(args.compare).stem,
                     cfg_b))
    summaries = []
    for i, (name, cfg) in enumerate(runs):
        if len(runs) > 1 and name == runs[0][0] and i == 1:
            name = name + '-b'
        records, summary, bad, refmap = run_config(name, cfg, scenes, map_arg=args.map, mode=args.mode, noise=noise,
                                                   altitude_ref=args.altitude_ref, progress=progress)
        annotate_run(records, scenes, bad, summary)   # per hard case, where the samples have them
        sub = out / name if len(runs) > 1 else out
        write_report(sub, records, summary, refmap, bad)
        print_summary(summary)
        summaries.append(summary)
    if len(summaries) == 2:
        table = compare_table(*summaries)
        (out / 'compare.md').write_text(table)
        write_json(out / 'compare.json', summaries)
        print(table)
    print(f"report: {out}")
    return 0
