"""What a closed-loop flight did: the EKF against the truth, the fixes, the autopilot's words, the
landing; ``summary.json`` (strict JSON), ``summary.md`` and the plots (docs/design.md,
Closed-loop flight)."""
from __future__ import annotations

import json
import logging
import math
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from anyvisloc_ros.tools.flight.report import draw_backdrop
from anyvisloc_ros.tools.fly.camera import SIM_EPOCH_S, TruthLog, nearest_truth
from anyvisloc_ros.tools.fly.survey import Survey

__all__ = ['FlightRecord', 'write_outcome']

log = logging.getLogger(__name__)
EKF_POS_HORIZ_ABS = 16          # MAVLink EKF_STATUS_FLAGS
_KEPT = ('GLOBAL_POSITION_INT', 'EKF_STATUS_REPORT', 'STATUSTEXT', 'GPS_RAW_INT', 'GPS2_RAW', 'MISSION_CURRENT')


@dataclass
class FlightRecord:
    survey: Survey
    home: tuple
    speedup: float
    camera_rate_hz: float
    events: dict = field(default_factory=dict)          # name -> simulated s
    failure: str = ''
    completed: bool = False
    mavlink: list = field(default_factory=list)          # (sim t, type, dict)
    fixes: list = field(default_factory=list)            # (sim t, ok, lat, lon, sigma_m, age on arrival s)
    truth: list = field(default_factory=list)
    camera_frames: list = field(default_factory=list)
    render_s: list = field(default_factory=list)
    _sim_t: float = 0.0
    _lock: threading.Lock = field(default_factory=threading.Lock)
    started_wall: float = field(default_factory=time.monotonic)

    def on_mavlink(self, m, sim_t: float | None):
        if sim_t is not None:
            self._sim_t = sim_t
        if m.get_type() in _KEPT:
            with self._lock:
                self.mavlink.append((self._sim_t, m.get_type(), m.to_dict()))

    def on_fix(self, msg):
        t = msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9 - SIM_EPOCH_S
        ok = msg.status.status >= 0
        sigma = math.sqrt(max(msg.position_covariance[0], msg.position_covariance[4], 0.0)) if ok else math.nan
        with self._lock:
            self.fixes.append((t, ok, msg.latitude, msg.longitude, sigma, self._sim_t - t))

    def event(self, name: str):
        self.events[name] = self._sim_t
        print(f"anyvisloc fly: {name} at {self._sim_t:.1f} s simulated ({time.monotonic() - self.started_wall:.0f} s "
              f"wall)", flush=True)

    def t(self, name: str) -> float | None:
        return self.events.get(name)

    def of(self, kind: str) -> list[tuple[float, dict]]:
        with self._lock:
            return [(t, d) for t, k, d in self.mavlink if k == kind]

    def take(self, truth: TruthLog):
        with truth.lock:
            self.truth = list(truth.samples)


def _geod():
    from pyproj import Geod
    return Geod(ellps='WGS84')


def _stats(v: list[float]) -> dict:
    a = np.asarray(v, dtype=np.float64)
    a = a[np.isfinite(a)]
    if not a.size:
        return {'p50': None, 'p95': None, 'max': None, 'n': 0}
    return {'p50': float(np.percentile(a, 50)), 'p95': float(np.percentile(a, 95)), 'max': float(a.max()),
            'n': int(a.size)}


def analyse(r: FlightRecord) -> dict:
    geod = _geod()
    truth = r.truth
    ts = [s.t for s in truth]
    texts = [(t, d['text']) for t, d in r.of('STATUSTEXT')]
    t_loss = r.t('gnss_lost')
    # The flight ends at touchdown (ArduPilot's SITL says it; else the disarm): the EKF on the
    # ground, and what it says at the impact, is not the flight's.
    touchdown = [t for t, x in texts if x.startswith('SIM Hit ground')]
    t_land = touchdown[0] if touchdown else r.t('landed')
    ekf = []
    for t, d in r.of('GLOBAL_POSITION_INT'):
        s = nearest_truth(truth, ts, d['time_boot_ms'] / 1000.0)
        if s is None or d['lat'] == 0:
            continue
        err = geod.inv(s.lon, s.lat, d['lon'] / 1e7, d['lat'] / 1e7)[2]
        ekf.append((d['time_boot_ms'] / 1000.0, float(err), d['lat'] / 1e7, d['lon'] / 1e7))
    denied = [e for t, e, *_ in ekf if t_loss is not None and t >= t_loss and (t_land is None or t <= t_land)]
    fixes = []
    for t, ok, lat, lon, sigma, _ in r.fixes:
        s = nearest_truth(truth, ts, t)
        err = geod.inv(s.lon, s.lat, lon, lat)[2] if ok and s is not None else math.nan
        fixes.append((t, ok, float(err), sigma))
    in_denied = [f for f in fixes if t_loss is not None and f[0] >= t_loss and (t_land is None or f[0] <= t_land)]
    ok_denied = [f for f in in_denied if f[1]]
    denied_s = ((t_land if t_land is not None else (ekf[-1][0] if ekf else 0.0)) - t_loss) if t_loss else 0.0
    flags = [(t, int(d['flags'])) for t, d in r.of('EKF_STATUS_REPORT')]
    flags_denied = [f for t, f in flags if t_loss is not None and t >= t_loss and (t_land is None or t <= t_land)]
    failsafes = [x for t, x in texts if 'failsafe' in x.lower() and (t_land is None or t < t_land - 0.5)]
    at_touchdown = [x for t, x in texts if 'failsafe' in x.lower() and t_land is not None and t >= t_land - 0.5]
    landing_m = None
    if t_land is not None and truth:
        landing_m = {'truth_lat': truth[-1].lat, 'truth_lon': truth[-1].lon, 'planned': r.survey.land_xy.tolist()}
    gps2 = [d['fix_type'] for t, d in r.of('GPS2_RAW') if t_loss is not None and t >= t_loss]
    return {
        'completed': bool(r.completed), 'failure': r.failure, 'speedup': r.speedup,
        'camera_rate_hz': r.camera_rate_hz, 'survey_length_m': r.survey.length_m,
        'height_agl_m': r.survey.height_agl_m, 'events_sim_s': dict(r.events),
        'gnss_denied_s': float(denied_s),
        'ekf_error_denied_m': _stats(denied),
        'ekf_error_all_m': _stats([e for _, e, *_ in ekf]),
        'fixes': {'published': len(fixes), 'fix': sum(1 for f in fixes if f[1]),
                  'denied_fix': len(ok_denied), 'denied_no_fix': len(in_denied) - len(ok_denied),
                  'denied_fix_rate_hz': len(ok_denied) / denied_s if denied_s > 0 else None,
                  'error_denied_m': _stats([f[2] for f in ok_denied]),
                  'over_20m': sum(1 for f in fixes if f[1] and f[2] > 20.0),
                  # simulated s from the image to the fix reaching this process (the bridge's
                  # GPS lag parameter should match it)
                  'age_s': _stats([f[5] for f in r.fixes if f[1]])},
        'gps2_fix_type_denied': {str(k): gps2.count(k) for k in sorted(set(gps2))},
        'ekf_flags_denied': {'samples': len(flags_denied),
                             'without_pos_horiz_abs': sum(1 for f in flags_denied if not f & EKF_POS_HORIZ_ABS)},
        'failsafes': failsafes, 'failsafes_at_touchdown': at_touchdown, 'touchdown_sim_s': t_land,
        'statustext': [[round(t, 2), x] for t, x in texts],
        'camera_frames': len(r.camera_frames),
        'render_ms_p50': float(np.median(r.render_s) * 1e3) if r.render_s else None,
        'landing': landing_m,
        '_series': {'ekf': ekf, 'fixes': fixes, 'truth': [(s.t, s.lat, s.lon) for s in truth]},
    }


def _landing(summary: dict, r: FlightRecord, anchor) -> None:
    land = summary.get('landing')
    if not land:
        return
    xy = anchor.wgs84_to_map(np.array([land['truth_lat'], land['truth_lon'], 0.0]))[:2]
    land['error_m'] = float(np.linalg.norm(xy - r.survey.land_xy))


def _md(s: dict) -> str:
    e, f = s['ekf_error_denied_m'], s['fixes']

    def m(v):
        return '-' if v is None else f"{v:.2f}"
    lines = [
        '# Closed-loop flight', '',
        f"- completed: **{s['completed']}**" + (f" ({s['failure']})" if s['failure'] else ''),
        f"- speedup {s['speedup']:g} (simulated s per wall s), camera {s['camera_rate_hz']:g} Hz simulated, "
        f"survey {s['survey_length_m']:.0f} m at {s['height_agl_m']:.0f} m",
        f"- without GNSS: {s['gnss_denied_s']:.0f} s simulated",
        f"- EKF horizontal error without GNSS: p50 {m(e['p50'])} m, p95 {m(e['p95'])} m, max {m(e['max'])} m "
        f"({e['n']} samples)",
        f"- fixes: {f['fix']} FIX of {f['published']} published; without GNSS {f['denied_fix']} FIX, "
        f"{f['denied_no_fix']} NO_FIX, {m(f['denied_fix_rate_hz'])} FIX/s; error p50 {m(f['error_denied_m']['p50'])}"
        f" m, p95 {m(f['error_denied_m']['p95'])} m; {f['over_20m']} more than 20 m off; age on arrival p50 "
        f"{m(f['age_s']['p50'])} s simulated",
        f"- EKF status without GNSS: {s['ekf_flags_denied']['without_pos_horiz_abs']} of "
        f"{s['ekf_flags_denied']['samples']} reports without POS_HORIZ_ABS",
        f"- failsafes in the air: {s['failsafes'] or 'none'}; at touchdown (within 0.5 s of it): "
        f"{s['failsafes_at_touchdown'] or 'none'}",
        f"- landing: {m((s.get('landing') or {}).get('error_m'))} m from the planned point",
        f"- render p50 {m(s['render_ms_p50'])} ms, {s['camera_frames']} frames", '',
        '## Autopilot messages (STATUSTEXT, simulated s)', '',
    ]
    lines += [f"- {t:.1f} s: {x}" for t, x in s['statustext']]
    return '\n'.join(lines) + '\n'


def _plots(out: Path, s: dict, r: FlightRecord, refmap, anchor):
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    ser = s['_series']
    t_loss = r.t('gnss_lost')

    def xy(lat, lon):
        return anchor.wgs84_to_map(np.column_stack([lat, lon, np.zeros(len(lat))]))[:, :2]
    fig, ax = plt.subplots(figsize=(8, 8))
    draw_backdrop(ax, refmap)
    if ser['truth']:
        tr = np.array(ser['truth'])
        p = xy(tr[:, 1], tr[:, 2])
        ax.plot(p[:, 0], p[:, 1], 'w-', lw=1.5, label='truth')
    if ser['ekf']:
        ek = np.array(ser['ekf'])
        p = xy(ek[:, 2], ek[:, 3])
        ax.plot(p[:, 0], p[:, 1], 'c--', lw=1, label='EKF')
    fx = [f for f in r.fixes if f[1]]
    if fx:
        p = xy(np.array([f[2] for f in fx]), np.array([f[3] for f in fx]))
        ax.plot(p[:, 0], p[:, 1], 'm.', ms=2, label='fixes')
    ax.plot(*r.survey.land_xy, 'yx', ms=10, label='planned landing')
    ax.legend(loc='upper right')
    ax.set_title('truth, EKF and fixes')
    fig.savefig(out / 'fly_path.png', dpi=110)
    plt.close(fig)
    fig, ax = plt.subplots(figsize=(10, 4))
    if ser['ekf']:
        ek = np.array(ser['ekf'])
        ax.plot(ek[:, 0], ek[:, 1], 'b-', lw=1, label='EKF horizontal error')
    f = np.array([(t, e) for t, ok, e, _ in ser['fixes'] if ok]) if ser['fixes'] else np.zeros((0, 2))
    if len(f):
        ax.plot(f[:, 0], f[:, 1], 'g.', ms=2, label='fix error')
    if t_loss is not None:
        ax.axvline(t_loss, color='r', ls=':', label='GNSS lost')
    ax.set_xlabel('simulated s')
    ax.set_ylabel('m')
    ax.set_ylim(0, max(10.0, min(50.0, s['ekf_error_all_m']['max'] or 10.0)))
    ax.legend()
    fig.savefig(out / 'fly_error.png', dpi=110)
    plt.close(fig)


def write_outcome(out: Path, r: FlightRecord, refmap, anchor, logs: list[Path]) -> dict:
    s = analyse(r)
    _landing(s, r, anchor)
    s['autopilot_logs'] = [str(p) for p in logs]
    # PX4 says its failsafes as EVENTs that pymavlink does not decode; its console says them as text.
    for p in logs:
        if p.name == 'px4.log' and p.exists():
            lines = p.read_text(errors='replace').splitlines()
            s['failsafes'] += [x.strip() for x in lines if 'failsafe' in x.lower() and 'WARN' in x]
            s['autopilot_warnings'] = [x.strip() for x in lines if x.startswith(('WARN', 'ERROR'))][-40:]
    try:
        _plots(out, s, r, refmap, anchor)
    except Exception as e:  # noqa: BLE001 -- a plot must not lose the numbers
        log.warning(f"plots failed: {e}")
    series = s.pop('_series')
    (out / 'series.json').write_text(json.dumps(series, allow_nan=True))
    (out / 'summary.json').write_text(json.dumps(s, indent=1, allow_nan=False, default=_finite))
    (out / 'summary.md').write_text(_md(s))
    print(_md(s))
    return s


def _finite(v):
    return str(v)
