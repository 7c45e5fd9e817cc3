"""``anyvisloc bench compass``: flights flown again with other compass errors, through the real
gallery and localizer nodes at the bag's own rate, with the shipped defaults (docs/benchmarks.md,
Flight-ready defaults).

Each flight folder (``anyvisloc synth --flight``) is copied as links with its ``flight.json``
rewritten to another heading bias at t = 0 (:func:`~anyvisloc_ros.data.synthetic.flight_record.rebias_flight_json`:
the drift and noise stay the frame's own), replayed into a bag and evaluated like ``anyvisloc
evaluate --bag --preset fast`` with no ``--set``.  The table gives per flight and compass error the
availability, the fixes more than 20 m off, the 2-sigma coverage, the rate, the NO_FIX reasons and
what the tracking status said of the compass.  Not a test: minutes per flight.
"""
from __future__ import annotations

import argparse
import json
import math
import shutil
from pathlib import Path

from anyvisloc_ros.data.synthetic.flight_record import FLIGHT_FILE, rebias_flight_json
from anyvisloc_ros.tools.common.runner import config_from_args
from anyvisloc_ros.tools.evaluation.dds_eval import evaluate_bag, map_from_bag
from anyvisloc_ros.tools.flight.report import flight_info, report_flight
from anyvisloc_ros.tools.replay.options import ReplayOptions
from anyvisloc_ros.tools.replay.writer import replay

__all__ = ['configure', 'run']


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument('flights', nargs='+', metavar='FLIGHT', help='flight folders (anyvisloc synth --flight)')
    parser.add_argument('--errors', default='0,5,15,30', metavar='DEG,...',
                        help='compass heading biases at t = 0, degrees (default 0,5,15,30)')
    parser.add_argument('--preset', default='fast', help='config preset (default fast); nothing else is set')
    parser.add_argument('--rate', choices=('recorded', 'max'), default='recorded',
                        help="bag playback: the recorded spacing (default) or as fast as the localizer answers")
    parser.add_argument('--out', default='runs/compass', help='output folder (default runs/compass)')
    parser.add_argument('--no-progress', action='store_true', help='no progress bars')


def _variant(flight: Path, out: Path, bias: float) -> Path:
    """``flight`` as links, its flight.json rebiased."""
    dst = out / f"{flight.name}_c{bias:g}"
    if dst.exists():
        shutil.rmtree(dst)
    dst.mkdir(parents=True)
    for entry in flight.iterdir():
        if entry.name not in (FLIGHT_FILE, '.anyvisloc_cache'):
            (dst / entry.name).symlink_to(entry.resolve())
    rebias_flight_json(flight / FLIGHT_FILE, dst / FLIGHT_FILE, bias)
    return dst


def _map_of(bag: Path, variant: Path, flight: Path) -> str:
    """The reference the bag names, read through the original folder (so that one gallery cache
    serves every variant of a flight)."""
    ref = map_from_bag(bag)
    if ref is None:
        raise ValueError(f"{bag} names no reference scene")
    ref_path = Path(ref).resolve() if Path(ref).is_absolute() else (bag / ref).resolve()
    try:
        return str(flight.resolve() / ref_path.relative_to(variant.resolve()))
    except ValueError:
        return str(ref_path)


def _row(name: str, bias: float, summary: dict, m: dict) -> dict:
    return {'flight': name, 'compass_error_deg': bias, 'frames': m['frames'], 'fixes': m['fixes'],
            'availability': m['availability'], 'availability_camera_on': m['availability_camera_on'],
            'fixes_over_20m': m['fixes_over_20m'], 'within_2sigma': m['within_2sigma'],
            'output_rate_hz': m['output_rate_hz'], 'latency_p50_ms': m['latency_p50_ms'],
            'latency_p95_ms': m['latency_p95_ms'], 'no_fix_reasons': summary.get('failures') or {},
            'compass': summary.get('compass', '')}


def _pct(v) -> str:
    return '-' if v is None or not math.isfinite(v) else f"{100 * v:.1f} %"


def table(rows: list[dict]) -> str:
    head = ("| flight | compass error | fixes / frames | availability | outside camera loss | > 20 m | in 2σ | "
            "output Hz | latency p50 / p95 ms | NO_FIX and drops by reason | tracking status on the compass |\n"
            "|---|---|---|---|---|---|---|---|---|---|---|\n")
    lines = []
    for r in rows:
        reasons = ', '.join(f"{k}: {v}" for k, v in sorted(r['no_fix_reasons'].items())) or '-'
        lat = (f"{r['latency_p50_ms']:.0f} / {r['latency_p95_ms']:.0f}" if r['latency_p50_ms'] is not None else '-')
        lines.append(f"| {r['flight']} | {r['compass_error_deg']:g}° | {r['fixes']} / {r['frames']} | "
                     f"{_pct(r['availability'])} | {_pct(r['availability_camera_on'])} | {r['fixes_over_20m']} | "
                     f"{_pct(r['within_2sigma'])} | {r['output_rate_hz']:.2f} | {lat} | {reasons} | "
                     f"{r['compass'] or '-'} |")
    return head + '\n'.join(lines) + '\n'


def run(args) -> int:
    errors = [float(v) for v in str(args.errors).split(',') if v.strip()]
    cfg = config_from_args(args.preset, None, [])
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    for flight in (Path(f) for f in args.flights):
        if not (flight / FLIGHT_FILE).is_file():
            print(f"anyvisloc bench compass: {flight} has no {FLIGHT_FILE}; make one with anyvisloc synth --flight")
            return 2
        for bias in errors:
            variant = _variant(flight, out / 'flights', bias)
            bag = out / 'bags' / variant.name
            replay([variant], bag, ReplayOptions(progress=not args.no_progress), overwrite=True)
            run_dir = out / variant.name
            stamped, track = [], []
            summary = evaluate_bag(bag, cfg, run_dir, map_path=_map_of(bag, variant, flight), rate=args.rate,
                                   progress=not args.no_progress, stamped_records=stamped, track_log=track)
            m = report_flight(run_dir, flight_info(bag), stamped, summary['map'], 'aerial', track)
            rows.append(_row(flight.name, bias, summary, m))
            (out / 'compass.json').write_text(json.dumps(rows, indent=1, allow_nan=False, default=str))
            print(table(rows[-1:]))
    text = table(rows)
    (out / 'compass.md').write_text(text)
    print(text)
    return 0
