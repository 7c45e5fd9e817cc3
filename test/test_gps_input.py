"""GPS_INPUT fields, GPS time, frame conversions and the pymavlink link, decoded by pymavlink."""
from __future__ import annotations

import math
import socket
import time

import numpy as np
import pytest
from pymavlink import mavutil

from anyvisloc_ros.core.vertical import GEOID_SIGMA_M, MslModel
from anyvisloc_ros.fc import (AltitudeReference, Fix, GpsInputError, GpsInputOptions, LinkOptions, MavLink,
                              TelemetryError, Velocity, attitude_quaternion_xyzw, attitude_to_enu_flu,
                              fix_to_gps_input, gps_week_ms, leap_seconds)
from anyvisloc_ros.fc.gps_input import IGNORE_VELOCITY
from fc_helpers import decoded

mavlink = mavutil.mavlink
MSL_47 = MslModel(None, 47.0)   # a fixed N: no grid needed for these tests
COV = (4.0, 1.0, 0.0, 1.0, 9.0, 0.0, 0.0, 0.0, 16.0)


def _decode(fields):
    return decoded(fields, 'gps_input')


def test_gps_time_with_leap_seconds():
    # 2023-11-14T22:13:20Z is Tuesday of GPS week 2288 (which began 2023-11-12); GPS - UTC = 18 s.
    assert gps_week_ms(1700000000.5) == (2288, (2 * 86400 + 22 * 3600 + 13 * 60 + 20 + 18) * 1000 + 500)
    assert leap_seconds(1483228799.0) == 17 and leap_seconds(1483228800.0) == 18
    assert gps_week_ms(315964800.0) == (0, 0)
    with pytest.raises(GpsInputError, match='GPS epoch'):
        gps_week_ms(1000.0)


def test_fix_fields_decoded_by_pymavlink():
    fix = Fix(stamp_s=1700000000.25, ok=True, latitude=47.6071234567, longitude=14.1423456789, altitude=612.5,
              covariance_enu=COV)
    f = fix_to_gps_input(fix, GpsInputOptions(satellites_visible=12, uere_m=2.0), MSL_47)
    m = _decode(f)
    assert m.fix_type == 3 and m.satellites_visible == 12
    assert m.lat == 476071235 and m.lon == 141423457
    assert m.alt == pytest.approx(612.5 - 47.0, abs=1e-3)                 # MSL, not ellipsoidal
    lam = np.linalg.eigvalsh(np.array([[4.0, 1.0], [1.0, 9.0]]))[-1]
    assert m.horiz_accuracy == pytest.approx(math.sqrt(lam), rel=1e-6)    # the largest 1-sigma
    assert m.vert_accuracy == pytest.approx(4.0, rel=1e-6)
    assert m.hdop == pytest.approx(math.sqrt(lam) / 2.0, rel=1e-6) and m.vdop == pytest.approx(2.0, rel=1e-6)
    assert m.ignore_flags == IGNORE_VELOCITY == (8 | 16 | 32)
    assert (m.time_week, m.time_week_ms) == gps_week_ms(1700000000.25)
    assert m.time_usec == 1700000000250000


def test_velocity_clears_the_ignore_flags():
    fix = Fix(stamp_s=1700000000.0, ok=True, latitude=1.0, longitude=2.0, altitude=3.0, covariance_enu=COV)
    m = _decode(fix_to_gps_input(fix, GpsInputOptions(), MSL_47, Velocity(1.5, -2.0, 0.25, 0.3)))
    assert m.ignore_flags == 0
    assert (m.vn, m.ve, m.vd, m.speed_accuracy) == pytest.approx((1.5, -2.0, 0.25, 0.3))


def test_no_fix_is_fix_type_0_or_nothing():
    nf = Fix(stamp_s=1700000000.0, ok=False)
    m = _decode(fix_to_gps_input(nf, GpsInputOptions(no_fix='send'), MSL_47))
    assert m.fix_type == 0 and m.lat == 0 and m.lon == 0 and m.satellites_visible == 0
    assert fix_to_gps_input(nf, GpsInputOptions(no_fix='skip'), MSL_47) is None


@pytest.mark.parametrize('bad,match', [
    (dict(latitude=math.nan), 'latitude'),
    (dict(altitude=math.inf), 'altitude'),
    (dict(covariance_enu=(math.nan,) * 9), 'position_covariance'),
    (dict(covariance_enu=(0.0,) * 9), 'positive'),
    (dict(covariance_enu=()), 'position_covariance'),
    (dict(latitude=95.0), 'out of range'),
    (dict(covariance_enu=(1e308, 0.0, 0.0, 0.0, 1e308, 0.0, 0.0, 0.0, 1.0)), 'not a fix'),
    (dict(covariance_enu=(1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1e11)), 'not a fix'),
    (dict(stamp_s=1e308), 'GPS epoch'),
])
def test_bad_fix_is_refused_with_the_field(bad, match):
    kw = dict(stamp_s=1700000000.0, ok=True, latitude=1.0, longitude=2.0, altitude=3.0, covariance_enu=COV)
    kw.update(bad)
    with pytest.raises(GpsInputError, match=match):
        fix_to_gps_input(Fix(**kw), GpsInputOptions(), MSL_47)


def test_msl_fallback_widens_vert_accuracy():
    fix = Fix(stamp_s=1700000000.0, ok=True, latitude=1.0, longitude=2.0, altitude=3.0, covariance_enu=COV)
    f = fix_to_gps_input(fix, GpsInputOptions(), MslModel(None, 0.0, GEOID_SIGMA_M ** 2))
    assert f.alt == 3.0 and f.vert_accuracy == pytest.approx(math.sqrt(16.0 + GEOID_SIGMA_M ** 2))


def test_attitude_ned_frd_to_enu_flu():
    R = attitude_to_enu_flu(0.0, 0.0, 0.0)                 # level, nose north
    np.testing.assert_allclose(R @ [1, 0, 0], [0, 1, 0], atol=1e-12)   # forward = north
    np.testing.assert_allclose(R @ [0, 1, 0], [-1, 0, 0], atol=1e-12)  # left = west
    np.testing.assert_allclose(R @ [0, 0, 1], [0, 0, 1], atol=1e-12)   # up = up
    R = attitude_to_enu_flu(0.0, 0.0, math.radians(90.0))  # nose east
    np.testing.assert_allclose(R @ [1, 0, 0], [1, 0, 0], atol=1e-12)
    R = attitude_to_enu_flu(0.0, math.radians(10.0), 0.0)  # nose up 10 deg
    np.testing.assert_allclose(R @ [1, 0, 0], [0, math.cos(math.radians(10)), math.sin(math.radians(10))],
                               atol=1e-12)
    R = attitude_to_enu_flu(math.radians(10.0), 0.0, 0.0)  # right wing down: the left wing rises
    assert (R @ [0, 1, 0])[2] == pytest.approx(math.sin(math.radians(10.0)))
    q = attitude_quaternion_xyzw(0.0, 0.0, math.radians(90.0))
    # ENU yaw of a nose-east body is 0: the identity rotation.
    np.testing.assert_allclose(q, [0, 0, 0, 1], atol=1e-12)
    with pytest.raises(TelemetryError, match='ATTITUDE'):
        attitude_to_enu_flu(math.nan, 0.0, 0.0)


def test_altitude_reference():
    assert AltitudeReference('msl', 0.0, 100.0).datum_height(612_500, 12_000) == pytest.approx(512.5)
    assert AltitudeReference('msl', 47.0, 0.0).datum_height(500_000, 0) == pytest.approx(547.0)
    assert AltitudeReference('relative', home_datum_height_m=400.0).datum_height(0, 120_000) == pytest.approx(520.0)
    with pytest.raises(TelemetryError, match='altitude source'):
        AltitudeReference('baro')


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(('127.0.0.1', 0))
        return s.getsockname()[1]


def _wait(pred, timeout: float, what: str):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        v = pred()
        if v:
            return v
        time.sleep(0.02)
    raise AssertionError(f"timed out waiting for {what}")


def test_link_survives_garbage_loss_and_decodes_gps_input():
    port = _free_port()
    autopilot = mavutil.mavlink_connection(f'udpin:127.0.0.1:{port}', source_system=1, source_component=1)
    logs: list[tuple[str, str]] = []
    got: list = []
    link = MavLink(f'udpout:127.0.0.1:{port}', got.append, lambda lvl, t: logs.append((lvl, t)),
                   LinkOptions(heartbeat_period_s=0.2, link_timeout_s=0.8, stream_rate_hz=10.0))
    link.start()
    try:
        hb = autopilot.recv_match(type='HEARTBEAT', blocking=True, timeout=5)
        assert hb is not None and hb.type == mavlink.MAV_TYPE_ONBOARD_CONTROLLER
        assert link.status().state == 'waiting'
        autopilot.mav.heartbeat_send(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0, 0)
        _wait(lambda: link.status().state == 'ok', 5, 'link ok')
        # It asks for the telemetry streams once the autopilot is seen.
        cmds = [autopilot.recv_match(type='COMMAND_LONG', blocking=True, timeout=5) for _ in range(2)]
        assert sorted(int(c.param1) for c in cmds) == [30, 33] and cmds[0].param2 == pytest.approx(1e5)
        # Garbage: counted, logged, the link keeps going.
        autopilot.write(b'\xfd\x09garbage-not-mavlink' * 20)
        autopilot.mav.attitude_send(1000, 0.1, 0.2, 0.3, 0, 0, 0)
        _wait(lambda: any(m.get_type() == 'ATTITUDE' for m in got), 5, 'the ATTITUDE after garbage')
        assert link.status().bad_data >= 1 and any('garbage' in t for _, t in logs)
        fix = Fix(stamp_s=1700000000.0, ok=True, latitude=47.5, longitude=14.25, altitude=600.0, covariance_enu=COV)
        assert link.send(fix_to_gps_input(fix, GpsInputOptions(), MSL_47))
        m = autopilot.recv_match(type='GPS_INPUT', blocking=True, timeout=5)
        assert m.lat == 475000000 and m.lon == 142500000 and m.fix_type == 3
        # No heartbeat any more: lost, with a log line; a heartbeat again: back.
        _wait(lambda: link.status().state == 'lost', 5, 'link lost')
        assert any('heartbeat lost' in t for _, t in logs)
        autopilot.mav.heartbeat_send(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0, 0)
        _wait(lambda: link.status().state == 'ok', 5, 'link back')
        assert any('back' in t for _, t in logs)
    finally:
        link.close()
        autopilot.close()
    assert link.status().state == 'closed'
    assert not link.send(fix_to_gps_input(Fix(stamp_s=1700000000.0, ok=False), GpsInputOptions(), MSL_47))


def test_link_reports_an_unopenable_device_and_keeps_trying():
    logs: list = []
    link = MavLink('/dev/nonexistent-tty-for-test', lambda m: None, lambda lvl, t: logs.append((lvl, t)),
                   LinkOptions(reconnect_period_s=0.1))
    link.start()
    try:
        _wait(lambda: sum(1 for lvl, _ in logs if lvl == 'error') >= 2, 5, 'two failed opens')
        assert 'nonexistent-tty-for-test' in link.status().last_error and link.status().state == 'closed'
    finally:
        link.close()


def test_odometry_velocity_is_rotated_to_ned():
    from nav_msgs.msg import Odometry

    from anyvisloc_ros.nodes.gps_input_node import odometry_velocity
    m = Odometry()
    s = math.sin(math.radians(45.0))
    m.pose.pose.orientation.z, m.pose.pose.orientation.w = s, s     # body x (forward) points north
    m.twist.twist.linear.x, m.twist.twist.linear.z = 2.0, 1.0       # 2 m/s forward, climbing 1 m/s
    m.twist.covariance = [0.04 if i in (0, 7, 14) else 0.0 for i in range(36)]
    v = odometry_velocity(m)
    assert (v.vn, v.ve, v.vd) == pytest.approx((2.0, 0.0, -1.0), abs=1e-12)
    assert v.speed_accuracy == pytest.approx(0.2)
    m.twist.twist.linear.y = math.nan
    with pytest.raises(GpsInputError, match='twist'):
        odometry_velocity(m)
