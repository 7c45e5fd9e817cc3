"""What a flight asks of the localizer, from its per-frame answers (``anyvisloc evaluate --bag`` on a
flight bag; docs/design.md, Flights).  ROS-free: plain numbers in, plain numbers out.

* ``availability``: the share of the flight's 1 s windows with at least one FIX within 5 m (a
  ``good`` fix); ``availability_camera_on`` leaves out the windows that overlap a camera loss;
* ``time_to_first_fix_s``: from the start to the first good fix;
* ``relocalizations``: per kidnap (from its instant) and per outage (``camera_loss``, ``horizon``,
  ``water``; from its end), the time to the next good fix (None: never);
* ``gaps_s``: the windows outside a camera loss that hold no good fix (their start times);
* ``fixes_over_20m``: FIXes more than 20 m off (what would mislead an autopilot);
* ``within_2sigma``: share of FIXes inside their 2-sigma ellipse (the report's ``CHI2_2DOF_2SIGMA``);
* ``output_rate_hz``: FIXes per second of flight; ``latency_p50_ms`` / ``latency_p95_ms``: image
  published -> answer received, over the frames that were answered;
* with tracking on, from the localizer's "tracking" diagnostics status (about 1 Hz): the share of
  reports in each track state, the track losses it counted, and per kidnap how long the track
  took to declare itself lost (``Relocalization.lost_after_s``).
"""
from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass

import numpy as np

from anyvisloc_ros.data.synthetic.flight import Segment
from anyvisloc_ros.tools.common.report import CHI2_2DOF_2SIGMA

GOOD_FIX_M = 5.0
BAD_FIX_M = 20.0
WINDOW_S = 1.0
OUTAGES = ('camera_loss', 'horizon', 'water')


@dataclass(frozen=True)
class FrameResult:
    """The localizer's answer to one frame, scored against the truth."""

    t_s: float                  # since the flight's start
    fixed: bool                 # a FIX (else NO_FIX or no answer)
    error_m: float              # horizontal; inf without a FIX
    mahalanobis2: float = math.nan   # of the error under the FIX's covariance
    latency_ms: float = math.nan     # NaN: no answer
    true_xy: tuple[float, float] = (math.nan, math.nan)
    pred_xy: tuple[float, float] = (math.nan, math.nan)


@dataclass(frozen=True)
class TrackReport:
    """One "tracking" diagnostics status as the evaluator received it."""

    t_s: float                  # since the flight's start
    state: str                  # tracking / lost / relocalizing
    losses: int                 # track losses so far


@dataclass(frozen=True)
class Relocalization:
    kind: str                   # kidnap, camera_loss, horizon, water
    t_s: float                  # the kidnap's instant, or the outage's end
    after_s: float | None       # to the next good fix; None: none came
    lost_after_s: float | None = None   # kidnap with tracking: to the report counting a new loss


@dataclass(frozen=True)
class FlightMetrics:
    duration_s: float
    frames: int
    fixes: int
    availability: float
    availability_camera_on: float | None     # None: every window overlaps a camera loss
    time_to_first_fix_s: float | None
    relocalizations: tuple[Relocalization, ...]
    fixes_over_20m: int
    within_2sigma: float | None              # None: no FIX
    output_rate_hz: float
    latency_p50_ms: float | None
    latency_p95_ms: float | None
    gaps_s: tuple[float, ...] = ()   # starts of the windows outside a camera loss without a good fix
    track_state_share: dict[str, float] | None = None   # None: no tracking reports
    track_losses: int | None = None

    def to_json(self) -> dict:
        d = asdict(self)
        d['relocalizations'] = [asdict(r) for r in self.relocalizations]
        return d


def flight_metrics(frames: Sequence[FrameResult], duration_s: float, segments: Sequence[Segment] = (),
                   good_m: float = GOOD_FIX_M, bad_m: float = BAD_FIX_M, window_s: float = WINDOW_S,
                   track: Sequence[TrackReport] = ()) -> FlightMetrics:
    if not (math.isfinite(duration_s) and duration_s > 0):
        raise ValueError(f"flight_metrics: duration_s must be > 0, got {duration_s!r}")
    t = np.array([f.t_s for f in frames], dtype=np.float64)
    fixed = np.array([f.fixed for f in frames], dtype=bool)
    err = np.array([f.error_m for f in frames], dtype=np.float64)
    good = fixed & (err <= good_m)
    t_good = np.sort(t[good])

    n_win = int(math.ceil(duration_s / window_s - 1e-9))
    starts = np.arange(n_win) * window_s
    win = np.floor(t_good / window_s).astype(int)
    has_good = np.zeros(n_win, dtype=bool)
    has_good[win[(win >= 0) & (win < n_win)]] = True
    lost = np.zeros(n_win, dtype=bool)
    for s in segments:
        if s.kind == 'camera_loss':
            lost |= (starts < s.t1) & (starts + window_s > s.t0)
    camera_on = None if lost.all() else float(has_good[~lost].mean())

    def next_good(after: float) -> float | None:
        k = int(np.searchsorted(t_good, after, side='left'))
        return float(t_good[k] - after) if k < len(t_good) else None

    track = sorted(track, key=lambda r: r.t_s)

    def lost_after(t0: float) -> float | None:
        before = [r.losses for r in track if r.t_s <= t0]
        base = before[-1] if before else 0
        return next((r.t_s - t0 for r in track if r.t_s > t0 and r.losses > base), None)

    relocs = tuple(Relocalization(s.kind, s.t0 if s.kind == 'kidnap' else s.t1,
                                  next_good(s.t0 if s.kind == 'kidnap' else s.t1),
                                  lost_after(s.t0) if s.kind == 'kidnap' and track else None)
                   for s in sorted(segments, key=lambda s: s.t0) if s.kind == 'kidnap' or s.kind in OUTAGES)
    share = None
    if track:
        states = [r.state for r in track]
        share = {st: states.count(st) / len(states) for st in sorted(set(states))}
    m2 = np.array([f.mahalanobis2 for f in frames], dtype=np.float64)[fixed]
    lat = np.array([f.latency_ms for f in frames], dtype=np.float64)
    lat = lat[np.isfinite(lat)]
    return FlightMetrics(
        duration_s=float(duration_s), frames=len(frames), fixes=int(fixed.sum()),
        availability=float(has_good.mean()) if n_win else 0.0, availability_camera_on=camera_on,
        time_to_first_fix_s=float(t_good[0]) if len(t_good) else None, relocalizations=relocs,
        fixes_over_20m=int((fixed & (err > bad_m)).sum()),
        within_2sigma=float(np.mean(m2 <= CHI2_2DOF_2SIGMA)) if len(m2) else None,
        output_rate_hz=float(fixed.sum() / duration_s),
        latency_p50_ms=float(np.percentile(lat, 50)) if len(lat) else None,
        latency_p95_ms=float(np.percentile(lat, 95)) if len(lat) else None,
        gaps_s=tuple(float(v) for v in starts[~has_good & ~lost]),
        track_state_share=share, track_losses=track[-1].losses if track else None)


__all__ = ['BAD_FIX_M', 'GOOD_FIX_M', 'OUTAGES', 'WINDOW_S', 'FlightMetrics', 'FrameResult', 'Relocalization',
           'TrackReport', 'flight_metrics']
