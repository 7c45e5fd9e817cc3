"""``anyvisloc evaluate``: run every sample of AnyVisLoc scenes through the core and score it.

Writes a run folder with ``summary.json``, ``samples.csv``, ``failed.jsonl`` and PNG plots
(:mod:`anyvisloc_ros.tools.common.report`), and ``records.jsonl``, from which a rerun into the same
``--out`` resumes.  ``--compare`` runs a second config on the very same samples and writes both
side by side (``anyvisloc sweep`` runs any number); ``--ray`` spreads the samples over Ray workers
(:mod:`anyvisloc_ros.tools.evaluation.evaljob`); ``--bag`` goes through the real nodes instead
(:mod:`anyvisloc_ros.tools.evaluation.bag_eval`, which the CLI dispatches to).

Two accuracies are reported, because the paper and a flight controller want different things:

* ``accuracy`` -- the product: only FIX results count, a NO_FIX is a miss;
* ``accuracy_ungated`` -- the paper's protocol: the best PnP pose is taken whatever the gates
  say (only a frame with no PnP solution at all is a miss).
"""
from __future__ import annotations

import logging
import sys
from pathlib import Path

from anyvisloc_ros.errors import AnyVisLocError
from anyvisloc_ros.tools.common.runner import config_from_args
from anyvisloc_ros.tools.evaluation.evaljob import RunSpec, add_run_arguments, evaluate_samples, run_options

__all__ = ['configure', 'run']


def configure(p):
    p.add_argument('scenes', nargs='?',
                   help='an AnyVisLoc scene folder (or a folder of samples with source.json), or a root')
    p.add_argument('--bag', help='evaluate a replayer bag through the real nodes over DDS instead')
    p.add_argument('--rate', default='max', choices=('max', 'recorded'),
                   help='--bag: as fast as the localizer keeps up, or at the recorded rate')
    p.add_argument('--preset', default='fast', help='config preset: fast, accurate, sift')
    p.add_argument('--config', help='YAML config (plain or ROS form)')
    p.add_argument('--set', action='append', default=[], metavar='KEY=VALUE', help='override a config leaf')
    p.add_argument('--compare', metavar='PRESET_OR_YAML', help='second config run on the same samples')
    p.add_argument('--compare-set', action='append', default=[], metavar='KEY=VALUE')
    add_run_arguments(p)


def _specs(args) -> list[RunSpec]:
    specs = [RunSpec(args.preset if not args.config else Path(args.config).stem,
                     config_from_args(args.preset, args.config, args.set))]
    if args.compare:
        is_yaml = args.compare.endswith(('.yaml', '.yml'))
        cfg_b = (config_from_args(None, args.compare, args.compare_set) if is_yaml
                 else config_from_args(args.compare, None, args.compare_set))
        name = Path(args.compare).stem if is_yaml else args.compare
        specs.append(RunSpec(name + '-b' if name == specs[0].name else name, cfg_b))
    return specs


def run(args) -> int:
    logging.basicConfig(level=logging.INFO, format='%(levelname)s %(name)s: %(message)s')
    if not args.scenes:
        print("anyvisloc evaluate: give SCENE_OR_ROOT or --bag BAG", file=sys.stderr)
        return 2
    try:
        opts = run_options(args)
        specs = _specs(args)
        out = evaluate_samples('anyvisloc evaluate', Path(args.scenes), specs, args, opts)
        if out is None:
            return 2
    except AnyVisLocError as e:
        print(f"anyvisloc evaluate: {e}", file=sys.stderr)
        return 2
    print(f"report: {out}")
    return 0
