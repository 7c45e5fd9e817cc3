"""The PX4 path of the bridge: GLOBAL_POSITION_SENSOR (fc/global_position.py), decoded by
pymavlink's own parser, and sent by the real ``gps_input`` node over DDS to a pymavlink
receiver.  PX4 has no GPS_INPUT handler, and its GLOBAL_POSITION_SENSOR handler reads no health
flag (docs/design.md, Flight-controller link), so the test that matters most is that a NO_FIX,
or a fix the bridge cannot convert, sends nothing at all."""
from __future__ import annotations

import math
import time

import pytest
import rclpy
from pymavlink import mavutil

from anyvisloc_ros.core.vertical import MslModel
from anyvisloc_ros.fc import Fix, GpsInputError, fix_to_global_position
from fc_helpers import MavReceiver, NodeProc, decoded, free_udp_port, ros_env, wait_for
from ros_helpers import ros_context

mavlink = mavutil.mavlink
MSL_47 = MslModel(None, 47.0)
COV = (4.0, 1.0, 0.0, 1.0, 9.0, 0.0, 0.0, 0.0, 16.0)
STAMP = 1700000000.25


def _decode(fields):
    return decoded(fields, 'global_position_sensor')


def test_fix_fields_decoded_by_pymavlink():
    fix = Fix(stamp_s=STAMP, ok=True, latitude=47.6071234567, longitude=14.1423456789, altitude=612.5,
              covariance_enu=COV)
    m = _decode(fix_to_global_position(fix, 7, MSL_47, STAMP + 0.180, target_system=3))
    assert m.lat == 476071235 and m.lon == 141423457
    # PX4 reads ``alt`` as MSL; the ellipsoidal height rides along for other readers
    assert m.alt == pytest.approx(612.5 - 47.0, abs=1e-3) and m.alt_ellipsoid == pytest.approx(612.5)
    # EKF2 uses eph as the horizontal 1-sigma: the covariance's largest axis, not the mean
    assert m.eph == pytest.approx(math.sqrt((13.0 + math.sqrt(25.0 + 4.0)) / 2.0), rel=1e-6)
    assert m.epv == pytest.approx(4.0, rel=1e-6)
    assert (m.id, m.source, m.flags) == (7, mavlink.GLOBAL_POSITION_SRC_VISION, 0)
    assert m.flags & mavlink.GLOBAL_POSITION_UNHEALTHY == 0
    assert m.time_usec == 1700000000250000 and m.processing_time == pytest.approx(180_000, abs=1)
    assert (m.target_system, m.target_component) == (3, 0)


def test_no_fix_is_never_a_message():
    assert fix_to_global_position(Fix(stamp_s=STAMP, ok=False), 1, MSL_47, STAMP) is None
    # a fix stamped after "now" (clock steps) still goes, with no negative processing time
    fix = Fix(stamp_s=STAMP, ok=True, latitude=1.0, longitude=2.0, altitude=3.0, covariance_enu=COV)
    assert _decode(fix_to_global_position(fix, 1, MSL_47, STAMP - 5.0)).processing_time == 0


@pytest.mark.parametrize('bad,match', [
    (dict(latitude=math.nan), 'latitude'),
    (dict(longitude=181.0), 'out of range'),
    (dict(covariance_enu=(math.nan,) * 9), 'position_covariance'),
    (dict(covariance_enu=(0.0,) * 9), 'positive'),
])
def test_bad_fix_is_refused_with_the_field(bad, match):
    kw = dict(stamp_s=STAMP, ok=True, latitude=1.0, longitude=2.0, altitude=3.0, covariance_enu=COV)
    kw.update(bad)
    with pytest.raises(GpsInputError, match=match):
        fix_to_global_position(Fix(**kw), 1, MSL_47, STAMP)
    with pytest.raises(GpsInputError, match='sensor id'):
        fix_to_global_position(Fix(**{**kw, **dict(latitude=1.0, longitude=2.0, covariance_enu=COV)}), 300,
                               MSL_47, STAMP)


@pytest.mark.ros
def test_the_node_sends_fixes_only_as_global_position_sensor(tmp_path):
    """Through the real node over DDS: two FIXes become GLOBAL_POSITION_SENSOR, a NO_FIX and a FIX
    with a NaN latitude become nothing, and no GPS_INPUT is sent at all."""
    from rclpy.executors import SingleThreadedExecutor
    from sensor_msgs.msg import NavSatFix, NavSatStatus

    env = ros_env()
    port = free_udp_port()
    autopilot = MavReceiver(f'udpin:127.0.0.1:{port}', source_system=1, source_component=1)
    bridge = NodeProc('gps_input_node', {'connection': f'udpout:127.0.0.1:{port}', 'message': 'global_position_sensor',
                                         'sensor_id': 7, 'geoid_undulation': 47.0, 'heartbeat_period_s': 0.3,
                                         'no_fix': 'send'}, 'gps_input', env, tmp_path)
    try:
        wait_for(lambda: autopilot.of('HEARTBEAT'), 60, "the bridge's heartbeat", [bridge])
        autopilot.conn.mav.heartbeat_send(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, 0, 0, 0)
        wait_for(lambda: 'autopilot 1 found' in bridge.log(), 20, 'the bridge seeing the autopilot', [bridge])
        with ros_context(env) as ctx:
            node = rclpy.create_node('px4_test_fixes', context=ctx)
            pub = node.create_publisher(NavSatFix, '/localizer/fix', 10)
            ex = SingleThreadedExecutor(context=ctx)
            ex.add_node(node)
            try:
                wait_for(lambda: (ex.spin_once(timeout_sec=0.05), pub.get_subscription_count() > 0)[1], 30,
                         'the bridge subscribing', [bridge])
                sent = []
                for k, (ok, lat) in enumerate([(True, 47.5), (False, 0.0), (True, math.nan), (True, 47.25)]):
                    msg = NavSatFix()
                    msg.header.stamp = node.get_clock().now().to_msg()
                    msg.header.frame_id = 'gps'
                    msg.status.status = NavSatStatus.STATUS_FIX if ok else NavSatStatus.STATUS_NO_FIX
                    msg.latitude, msg.longitude, msg.altitude = lat, 14.25, 600.0 + k
                    msg.position_covariance = list(COV)
                    msg.position_covariance_type = NavSatFix.COVARIANCE_TYPE_KNOWN
                    pub.publish(msg)
                    if ok and math.isfinite(lat):
                        sent.append(msg)
                    time.sleep(0.3)
                wait_for(lambda: len(autopilot.of('GLOBAL_POSITION_SENSOR')) >= 2, 10, 'two GLOBAL_POSITION_SENSOR',
                         [bridge])
                time.sleep(1.0)                    # anything more would have arrived by now
            finally:
                ex.shutdown()
                node.destroy_node()
    finally:
        bridge.stop()
        autopilot.close()
    got = autopilot.of('GLOBAL_POSITION_SENSOR')
    assert len(got) == 2 and not autopilot.of('GPS_INPUT')
    msl = MslModel.create('', 47.0)        # as the node builds it: the EGM96 grid when installed
    for m, f in zip(got, sent):
        assert m.lat == round(f.latitude * 1e7) and m.lon == 142500000
        assert m.alt == pytest.approx(msl.msl(f.latitude, f.longitude, f.altitude), abs=1e-3)
        assert (m.id, m.source, m.flags, m.target_system) == (7, mavlink.GLOBAL_POSITION_SRC_VISION, 0, 1)
        assert abs(m.time_usec - (f.header.stamp.sec * 1_000_000 + f.header.stamp.nanosec / 1000)) <= 1
    assert 'latitude of a FIX must be finite' in bridge.log() and 'not sent' in bridge.log()
    assert 'a NO_FIX sends nothing' in bridge.log()
