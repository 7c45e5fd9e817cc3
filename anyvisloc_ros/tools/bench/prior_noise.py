"""``anyvisloc bench prior-noise``: the paper's attitude-prior noise study on our data.

Yaw sigma in {0, 5, 10, 20, 30, 50, 60} deg (pitch exact), then pitch sigma in
{0, 3, 5, 7, 10, 20, 30} deg (yaw exact), each on the same samples with the same seed.  The
noise model is the replayer's (``core.camera.perturb_attitude``): tilt and heading of the optical axis.
"""
from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import numpy as np

from anyvisloc_ros.data.priors import PriorNoise
from anyvisloc_ros.tools.common.report import write_json, write_report
from anyvisloc_ros.tools.common.runner import collect_sample_paths, config_from_args, run_config

__all__ = ['configure', 'run']

YAW_SIGMAS = (0, 5, 10, 20, 30, 50, 60)
PITCH_SIGMAS = (0, 3, 5, 7, 10, 20, 30)
#: AnyVisLoc paper, aerial map, CAMP + RoMa + Top-5: A@5 loss at yaw sigma 30, 50 and 60 (docs/design.md, Replay and evaluation).
PAPER_YAW_LOSS = {30: 4.1, 50: 13.7, 60: 25.7}
#: ... and at pitch sigma 10 and 30.
PAPER_PITCH_LOSS = {10: 2.5, 30: 4.9}


def configure(p):
    p.add_argument('scene', help='AnyVisLoc scene (or samples folder with source.json)')
    p.add_argument('--map')
    p.add_argument('--mode', default='aerial')
    p.add_argument('--preset', default='fast')
    p.add_argument('--set', action='append', default=[], metavar='KEY=VALUE')
    p.add_argument('--limit', type=int, default=60)
    p.add_argument('--yaw', type=float, nargs='*', default=list(YAW_SIGMAS))
    p.add_argument('--pitch', type=float, nargs='*', default=list(PITCH_SIGMAS))
    p.add_argument('--out', default='runs/prior-noise')
    p.add_argument('--declare-sigma', action='store_true',
                   help="declare each row's noise sigma as the prior's heading sigma "
                        "(localizer.heading_sigma_deg, yaw rows) or tilt sigma (localizer.tilt_sigma_deg, pitch "
                        "rows), as an honest AHRS would: the split attitude gate and the attitude search use it")
    p.add_argument('--no-progress', action='store_true')


def run(args) -> int:
    cfg = config_from_args(args.preset, None, args.set)
    scenes = collect_sample_paths(Path(args.scene), args.limit)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    localizers: dict = {}   # one gallery load for all noise levels: only the priors change
    grid = [('yaw', s, (s, 0.0, 0.0)) for s in args.yaw] + [('pitch', s, (0.0, s, 0.0)) for s in args.pitch if s]
    t0 = time.perf_counter()
    for axis, sigma, noise in grid:
        row_cfg = _declared(cfg, noise[0], noise[1]) if args.declare_sigma else cfg
        for _, loc in localizers.values():   # the cached localizers keep their config: give them this row's
            loc.cfg = row_cfg.localizer
        records, summary, bad, refmap = run_config(
            f"{axis}{sigma:g}", row_cfg, scenes, map_arg=args.map, mode=args.mode, noise=PriorNoise(*noise),
            progress=not args.no_progress, localizers=localizers)
        # each row's samples.csv / failed.jsonl, for reading why a view was lost
        write_report(out / f"{axis}{sigma:g}", records, summary, refmap, bad, plots=False)
        acc = summary['accuracy_ungated']
        accf = summary['accuracy']
        rows.append({'axis': axis, 'sigma_deg': sigma, 'samples': summary['samples'],
                     'A@5m': acc['A@5m'], 'A@10m': acc['A@10m'], 'A@20m': acc['A@20m'],
                     'A@5m_fix': accf['A@5m'], 'fix_rate': summary['fixes'] / max(summary['samples'], 1),
                     'fixes_over_20m': summary.get('integrity', {}).get('fixes_over_20m', float('nan')),
                     'worst_fix_m': max((r.error_m for r in records if r.status == 'FIX'), default=float('nan')),
                     'median_ms': float(np.median([r.timings_ms.get('total', np.nan) for r in records]))
                     if records else float('nan')})
        print(f"{axis} sigma {sigma:>4g} deg: A@5/10/20 = {acc['A@5m']*100:.1f} / {acc['A@10m']*100:.1f} / "
              f"{acc['A@20m']*100:.1f} (ungated), FIX-only A@5 {accf['A@5m']*100:.1f}", flush=True)
    base = next((r['A@5m'] for r in rows if r['sigma_deg'] == 0), float('nan'))
    lines = ['| prior | sigma (deg) | A@5m | A@10m | A@20m | A@5m loss (points) | paper A@5m loss | FIX A@5m | '
             'fixes > 20 m | worst FIX (m) | median ms/frame |', '|---|---|---|---|---|---|---|---|---|---|---|']
    for r in rows:
        paper = (PAPER_YAW_LOSS if r['axis'] == 'yaw' else PAPER_PITCH_LOSS).get(int(r['sigma_deg']))
        lines.append(f"| {r['axis']} | {r['sigma_deg']:g} | {r['A@5m']*100:.1f} | {r['A@10m']*100:.1f} | "
                     f"{r['A@20m']*100:.1f} | {(base - r['A@5m'])*100:.1f} | "
                     f"{'' if paper is None else f'{paper:.1f}'} | {r['A@5m_fix']*100:.1f} | "
                     f"{r['fixes_over_20m']*100:.1f}% | {r['worst_fix_m']:.2f} | {r['median_ms']:.0f} |")
    table = '\n'.join(lines) + '\n'
    (out / 'prior_noise.md').write_text(table)
    write_json(out / 'prior_noise.json', rows)
    print(table)
    print(f"({time.perf_counter() - t0:.0f} s; {out})")
    return 0


def _declared(cfg, yaw_sigma_deg: float, pitch_sigma_deg: float):
    """``cfg`` with the yaw and pitch noise declared as the heading's and the tilt's 1-sigma."""
    return dataclasses.replace(cfg, localizer=dataclasses.replace(cfg.localizer, heading_sigma_deg=yaw_sigma_deg,
                                                                  tilt_sigma_deg=pitch_sigma_deg))
