"""The closed-loop flight's parts without an autopilot: the survey plan, the truth log's clock and
lookup, and the report's numbers from a recorded flight (``anyvisloc fly``; the loop itself is in
test_fly_sitl.py)."""
from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest

from anyvisloc_ros.tools.fly.camera import SIM_EPOCH_S, TruthLog
from anyvisloc_ros.tools.fly.outcome import FlightRecord, analyse
from anyvisloc_ros.tools.fly.survey import plan_survey


def test_the_survey_stays_inside_the_margin_and_is_long_enough():
    s = plan_survey((0.0, 0.0, 600.0, 500.0), 1500.0, 100.0, 80.0, spacing_m=80.0)
    assert s.length_m >= 1500.0
    assert np.all(s.waypoints_xy >= 80.0 - 1e-9) and np.all(s.waypoints_xy[:, 0] <= 520.0 + 1e-9)
    assert np.all(s.waypoints_xy[:, 1] <= 420.0 + 1e-9)
    # legs alternate along x, rows 80 m apart
    legs = np.diff(s.waypoints_xy, axis=0)
    assert all(abs(d[0]) < 1e-9 or abs(d[1]) < 1e-9 for d in legs)
    assert s.leg_end_m(1) == pytest.approx(440.0)
    with pytest.raises(ValueError, match='too small'):
        plan_survey((0.0, 0.0, 150.0, 150.0), 1500.0, 100.0, 80.0)


def _msg(kind, **fields):
    return SimpleNamespace(get_type=lambda: kind, to_dict=lambda: {'mavpackettype': kind, **fields}, **fields)


def test_truth_takes_the_simulators_clock_and_is_found_by_time():
    log = TruthLog()
    log.on_message(_msg('SIM_STATE', lat_int=1, lon_int=1, alt=1.0, roll=0.0, pitch=0.0, yaw=0.0))
    assert log.latest() is None                     # no simulated time yet: no truth
    for k in range(10):
        log.on_message(_msg('ATTITUDE', time_boot_ms=1000 + 100 * k))
        log.on_message(_msg('SIM_STATE', lat_int=440000000 + k, lon_int=-1230000000, alt=200.0 + k, roll=0.0,
                            pitch=0.0, yaw=0.1))
    assert log.sim_t == pytest.approx(1.9) and log.latest().alt_msl == 209.0
    assert log.at(1.42).alt_msl == 204.0 and log.at(5.0) is None


def test_the_report_judges_the_ekf_against_the_truth_after_the_gnss_loss():
    from anyvisloc_ros.tools.fly.survey import Survey
    survey = Survey(np.array([[0.0, 0.0], [100.0, 0.0]]), np.array([100.0, 0.0]), 100.0)
    r = FlightRecord(survey=survey, home=(44.0, -123.0, 100.0, 0.0), speedup=0.25, camera_rate_hz=5.0)
    truth = TruthLog()
    m_per_deg = 111_132.0
    for k in range(200):                                  # 20 s at 10 Hz, flying north at 5 m/s
        t = k * 0.1
        truth.on_message(_msg('ATTITUDE', time_boot_ms=int(t * 1000)))
        lat = 44.0 + 5.0 * t / m_per_deg
        truth.on_message(_msg('SIM_STATE', lat_int=int(round(lat * 1e7)), lon_int=-1230000000, alt=200.0, roll=0.0,
                              pitch=0.0, yaw=0.0))
        r.on_mavlink(_msg('ATTITUDE', time_boot_ms=int(t * 1000)), t)
        if k == 50:
            r.event('gnss_lost')
        # the EKF 2 m east of the truth after the loss
        east = 2.0 / (m_per_deg * math.cos(math.radians(44.0))) if k >= 50 else 0.0
        r.on_mavlink(_msg('GLOBAL_POSITION_INT', time_boot_ms=int(t * 1000), lat=int(round(lat * 1e7)),
                          lon=int(round((-123.0 + east) * 1e7)), relative_alt=100000), t)
        if k % 2 == 0:
            stamp = SimpleNamespace(sec=int(SIM_EPOCH_S + t), nanosec=int(round((t % 1) * 1e9)))
            r.on_fix(SimpleNamespace(header=SimpleNamespace(stamp=stamp), status=SimpleNamespace(status=0),
                                     latitude=lat, longitude=-123.0, position_covariance=[4.0, 0, 0, 0, 4.0, 0, 0, 0, 9]))
    r.event('landed')
    r.take(truth)
    s = analyse(r)
    e = s['ekf_error_denied_m']
    assert e['n'] == 150 and e['p50'] == pytest.approx(2.0, abs=0.05) and e['max'] == pytest.approx(2.0, abs=0.05)
    assert s['ekf_error_all_m']['n'] == 200            # the whole flight, the 50 samples on the truth too
    assert s['gnss_denied_s'] == pytest.approx(14.9, abs=0.11)
    assert s['fixes']['denied_fix'] == 75 and s['fixes']['over_20m'] == 0
    assert s['fixes']['error_denied_m']['max'] < 0.1
