"""``anyvisloc evaluate --bag BAG``: a replayer bag through the real gallery and localizer nodes over
DDS (:mod:`anyvisloc_ros.tools.evaluation.dds_eval`), reported like the offline evaluation.  A flight bag
(``anyvisloc synth --flight`` replayed) also gets the flight metrics and plots
(:mod:`~anyvisloc_ros.tools.flight.metrics`, :mod:`~anyvisloc_ros.tools.flight.report`)."""
from __future__ import annotations

import sys
import time
from pathlib import Path

from anyvisloc_ros.tools.common.report import compare_table, print_summary
from anyvisloc_ros.tools.common.runner import config_from_args
from anyvisloc_ros.tools.evaluation.dds_eval import evaluate_bag, map_from_bag
from anyvisloc_ros.tools.flight.report import flight_info, report_flight

__all__ = ['run']


def run(args) -> int:
    """``--bag BAG`` through the nodes; ``--compare`` takes a second bag or a second config (preset or
    YAML) and writes both reports side by side."""
    cfg = config_from_args(args.preset, args.config, args.set)
    bag = Path(args.bag)
    runs = [(args.preset if not args.config else Path(args.config).stem, bag, cfg)]
    if args.compare:
        other = Path(args.compare)
        if (other / 'metadata.yaml').exists():
            runs.append((f"{other.name}", other, cfg))
        elif args.compare.endswith(('.yaml', '.yml')):
            runs.append((other.stem, bag, config_from_args(None, args.compare, args.compare_set)))
        else:
            runs.append((args.compare, bag, config_from_args(args.compare, None, args.compare_set)))
        if runs[1][0] == runs[0][0]:
            runs[1] = (runs[1][0] + '-b',) + runs[1][1:]
    out = Path(args.out or f"runs/bag-{time.strftime('%Y%m%d-%H%M%S')}")
    summaries = []
    for name, b, c in runs:
        map_path = args.map or map_from_bag(b)
        if not map_path:
            print(f"anyvisloc evaluate --bag: {b} names no reference scene; pass --map", file=sys.stderr)
            return 2
        sub = out / name if len(runs) > 1 else out
        stamped, track = [], []
        s = evaluate_bag(b, c, sub, map_path=map_path, mode=args.mode, rate=args.rate, progress=not args.no_progress,
                         stamped_records=stamped, track_log=track)
        s['name'] = name
        print_summary(s)
        if s.get('latency_dds_ms'):
            print(f"  latency over DDS (image published -> NavSatFix received): p50 {s['latency_dds_ms']['p50']:.0f} "
                  f"ms, p95 {s['latency_dds_ms']['p95']:.0f} ms")
        if s.get('compass'):
            print(f"  compass (the localizer's tracking status at the end): {s['compass']}")
        flight = flight_info(b)
        if flight is not None:
            s['flight'] = report_flight(sub, flight, stamped, map_path, args.mode, track)
        summaries.append(s)
    if len(summaries) == 2:
        table = compare_table(*summaries)
        (out / 'compare.md').write_text(table)
        print(table)
    print(f"report: {out}  (node outputs recorded in outputs/ beside each report)")
    return 0

