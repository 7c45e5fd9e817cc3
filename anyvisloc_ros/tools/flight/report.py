"""The flight part of a bag report: ``flight_metrics.json``, the path and error-against-time plots,
and the printed lines (:mod:`~anyvisloc_ros.tools.flight.metrics` computes the numbers)."""
from __future__ import annotations

import dataclasses
import json
import logging
import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from anyvisloc_ros.data.synthetic.flight import Segment
from anyvisloc_ros.errors import BagReadError
from anyvisloc_ros.tools.common.bagio import read_replay_info
from anyvisloc_ros.tools.flight.metrics import BAD_FIX_M, GOOD_FIX_M, FlightMetrics, FrameResult, flight_metrics

log = logging.getLogger(__name__)
_SEGMENT_COLOURS = {'camera_loss': 'tab:grey', 'horizon': 'tab:orange', 'water': 'tab:blue', 'kidnap': 'tab:red'}


def flight_info(bag: Path) -> dict | None:
    """The flight block a replayed flight's info topic carries; None for a bag of samples."""
    try:
        return read_replay_info(bag).get('flight')
    except BagReadError:
        return None


def report_flight(out: Path, flight: dict, stamped: list, map_path, mode: str, track: list) -> dict:
    """The flight metrics of one evaluated bag (:func:`~anyvisloc_ros.tools.evaluation.dds_eval.evaluate_bag`'s
    stamped records and track log): printed, and written beside its report."""
    from anyvisloc_ros.data.maps import open_map
    frames = flight_frames(stamped, int(flight['start_time_ns']))
    segments = flight_segments(flight)
    # the track log counts from the first frame sent; the flight's clock from its start
    first = (min(int(st) for st, _ in stamped) - int(flight['start_time_ns'])) / 1e9 if stamped else 0.0
    track = [dataclasses.replace(r, t_s=r.t_s + first) for r in track]
    m = flight_metrics(frames, float(flight['duration_s']), segments, track=track)
    for line in flight_lines(m):
        print(line)
    refmap = None
    try:
        refmap = open_map(Path(map_path), mode=mode)
    except Exception:  # noqa: BLE001 -- the plot backdrop is optional
        pass
    write_flight_report(out, m, frames, segments, refmap)
    return m.to_json()


def flight_frames(stamped_records, start_time_ns: int) -> list[FrameResult]:
    """``(stamp ns, SampleRecord)`` pairs of a bag evaluation -> :class:`FrameResult` in flight time."""
    out = []
    for stamp, r in sorted(stamped_records, key=lambda p: p[0]):
        out.append(FrameResult(t_s=(int(stamp) - int(start_time_ns)) / 1e9, fixed=r.status == 'FIX',
                               error_m=float(r.error_m), mahalanobis2=float(r.mahalanobis2),
                               latency_ms=float(r.timings_ms.get('total', math.nan)),
                               true_xy=(float(r.true_x), float(r.true_y)), pred_xy=(float(r.pred_x), float(r.pred_y))))
    return out


def flight_segments(flight_info: dict) -> tuple[Segment, ...]:
    """The segments of a replay info's ``flight`` block."""
    return tuple(Segment(str(s['kind']), float(s['t0']), float(s['t1'])) for s in flight_info.get('segments') or ())


def write_flight_report(out_dir: Path, metrics: FlightMetrics, frames: Sequence[FrameResult],
                        segments: Sequence[Segment], refmap=None) -> list[Path]:
    """``flight_metrics.json``, ``flight_path.png`` and ``flight_error.png`` in ``out_dir``."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    js = out_dir / 'flight_metrics.json'
    js.write_text(json.dumps(metrics.to_json(), indent=2, allow_nan=False) + "\n")
    return [js, *plot_flight(out_dir, frames, segments, refmap)]


def plot_flight(out_dir: Path, frames: Sequence[FrameResult], segments: Sequence[Segment], refmap=None) -> list[Path]:
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    t = np.array([f.t_s for f in frames])
    true = np.array([f.true_xy for f in frames]).reshape(-1, 2)
    pred = np.array([f.pred_xy for f in frames]).reshape(-1, 2)
    fixed = np.array([f.fixed for f in frames], dtype=bool)
    err = np.array([f.error_m for f in frames])

    fig, ax = plt.subplots(figsize=(7, 7))
    if refmap is not None:
        draw_backdrop(ax, refmap)
    ax.plot(true[:, 0], true[:, 1], '-', lw=1.2, color='k', label='true path')
    for lo, hi, colour, label in ((-1.0, GOOD_FIX_M, 'tab:green', f'FIX <= {GOOD_FIX_M:g} m'),
                                  (GOOD_FIX_M, BAD_FIX_M, 'tab:orange', f'FIX {GOOD_FIX_M:g}-{BAD_FIX_M:g} m'),
                                  (BAD_FIX_M, np.inf, 'tab:red', f'FIX > {BAD_FIX_M:g} m')):
        sel = fixed & (err > lo) & (err <= hi)
        if sel.any():
            ax.scatter(pred[sel, 0], pred[sel, 1], s=10, color=colour, label=label, zorder=3)
    ax.set_aspect('equal')
    ax.set_xlabel('x (m)')
    ax.set_ylabel('y (m)')
    ax.legend(fontsize=8, loc='best')
    fig.tight_layout()
    path_png = out_dir / 'flight_path.png'
    fig.savefig(path_png, dpi=110)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(9, 4))
    for s in segments:
        colour = _SEGMENT_COLOURS.get(s.kind, 'tab:purple')
        if s.t1 > s.t0:
            ax.axvspan(s.t0, s.t1, color=colour, alpha=0.2, label=s.kind)
        else:
            ax.axvline(s.t0, color=colour, lw=1.5, label=s.kind)
    if fixed.any():
        ax.scatter(t[fixed], np.clip(err[fixed], 1e-2, None), s=8, color='tab:green', label='FIX error')
    if (~fixed).any():
        ax.scatter(t[~fixed], np.full(int((~fixed).sum()), 1e3), s=8, marker='x', color='tab:red',
                   label='NO_FIX (drawn at 1 km)')
    for y in (GOOD_FIX_M, BAD_FIX_M):
        ax.axhline(y, color='k', lw=0.6, ls='--')
    ax.set_yscale('log')
    ax.set_xlabel('flight time (s)')
    ax.set_ylabel('horizontal error (m)')
    handles, labels = ax.get_legend_handles_labels()
    uniq = dict(zip(labels, handles))
    ax.legend(uniq.values(), uniq.keys(), fontsize=8, loc='upper right')
    ax.grid(alpha=0.3)
    fig.tight_layout()
    err_png = out_dir / 'flight_error.png'
    fig.savefig(err_png, dpi=110)
    plt.close(fig)
    return [path_png, err_png]


def draw_backdrop(ax, refmap):
    """The map's ortho under a plot in map coordinates (nothing, with a warning, if it cannot be read)."""
    xmin, ymin, xmax, ymax = refmap.bounds
    try:
        img, _ = refmap.read_ortho_region(xmin, ymin, xmax, ymax, max(xmax - xmin, ymax - ymin) / 800.0)
        ax.imshow(img, extent=(xmin, xmax, ymin, ymax))
    except Exception as exc:  # noqa: BLE001 -- a plot must never fail the run
        log.warning("map backdrop unavailable: %s", exc)


def flight_lines(m: FlightMetrics) -> list[str]:
    """The flight metrics as printed lines."""
    def s(v, unit='s', fmt='.1f'):
        return 'never' if v is None else f"{v:{fmt}} {unit}"
    lines = [f"flight: {m.duration_s:g} s, {m.frames} frames, {m.fixes} FIX ({m.output_rate_hz:.2f} Hz)",
             f"  availability (1 s windows with a FIX <= {GOOD_FIX_M:g} m): {m.availability * 100:.1f}%"
             + ('' if m.availability_camera_on is None else
                f" ({m.availability_camera_on * 100:.1f}% outside camera loss)"),
             f"  time to first fix: {s(m.time_to_first_fix_s)}; FIX > {BAD_FIX_M:g} m off: {m.fixes_over_20m}; "
             + ('within 2-sigma: -' if m.within_2sigma is None else f"within 2-sigma: {m.within_2sigma * 100:.1f}%"),
             "  latency: " + ('-' if m.latency_p50_ms is None else
                              f"p50 {m.latency_p50_ms:.0f} ms, p95 {m.latency_p95_ms:.0f} ms")]
    if m.gaps_s:
        lines.append("  no good fix outside the camera loss in the windows from " + ', '.join(f"{t:g}" for t in m.gaps_s)
                     + " s")
    for r in m.relocalizations:
        said = '' if r.lost_after_s is None else f" (the track declared itself lost {r.lost_after_s:.1f} s after it)"
        lines.append(f"  re-localized {s(r.after_s)} after the {r.kind} at {r.t_s:g} s{said}")
    if m.track_state_share is not None:
        shares = ', '.join(f"{k} {v * 100:.0f}%" for k, v in m.track_state_share.items())
        lines.append(f"  track (diagnostics reports): {shares}; lost {m.track_losses} times")
    return lines


__all__ = ['draw_backdrop', 'flight_frames', 'flight_info', 'flight_lines', 'flight_segments', 'plot_flight', 'report_flight',
           'write_flight_report']
