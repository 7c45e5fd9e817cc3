"""The Imu the bridge publishes from the autopilot's ATTITUDE declares what the autopilot knows.

ATTITUDE carries no covariance, so the bridge declares its ``tilt_sigma_deg`` and
``heading_sigma_deg`` (ArduPilot: it denies the ODOMETRY stream); where the autopilot streams
ODOMETRY (PX4: EKF2's roll, pitch and yaw variances) the Imu declares those.  Messages are packed
and parsed by pymavlink; the node case runs the real bridge process against a pymavlink autopilot
over UDP loopback and reads the Imu over DDS.
"""
from __future__ import annotations

import math
import threading
import time

import pytest

from anyvisloc_ros.fc import AttitudeUncertainty, TelemetryError, odometry_attitude_sigmas_deg

mavutil = pytest.importorskip('pymavlink.mavutil', reason='pymavlink is not installed')
mavlink2 = pytest.importorskip('pymavlink.dialects.v20.common', reason='pymavlink is not installed')


def _odometry(roll_var: float, pitch_var: float, yaw_var: float, first=0.01):
    """An ODOMETRY message through pymavlink's packer and parser, as the bridge receives it."""
    cov = [0.0] * 21
    cov[0], cov[15], cov[18], cov[20] = first, roll_var, pitch_var, yaw_var
    mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    msg = mavlink2.MAVLink_odometry_message(0, 1, 8, 0, 0, 0, [1, 0, 0, 0], 0, 0, 0, 0, 0, 0, cov, [math.nan] + [0] * 20,
                                            0, 0)
    buf = msg.pack(mav)
    parser = mavlink2.MAVLink(None)
    return parser.parse_char(buf)


def test_odometry_variances_give_the_tilt_and_heading_sigmas():
    m = _odometry(math.radians(1.1) ** 2, math.radians(0.8) ** 2, math.radians(10.0) ** 2)
    assert m.get_type() == 'ODOMETRY'
    tilt, heading = odometry_attitude_sigmas_deg(m.pose_covariance)
    assert tilt == pytest.approx(1.1, abs=1e-3) and heading == pytest.approx(10.0, abs=1e-3)
    # "unknown" (NaN first element, the message's own convention), and unusable variances
    assert odometry_attitude_sigmas_deg(_odometry(1e-4, 1e-4, 1e-2, first=math.nan).pose_covariance) is None
    assert odometry_attitude_sigmas_deg(_odometry(1e-4, 1e-4, 0.0).pose_covariance) is None
    assert odometry_attitude_sigmas_deg(_odometry(1e-4, math.inf, 1e-2).pose_covariance) is None


def test_the_autopilot_estimate_stands_while_fresh_then_the_parameters():
    u = AttitudeUncertainty(1.0, 10.0, use_autopilot=True, max_age_s=2.0)
    assert u.sigmas_deg(0.0) == (1.0, 10.0, 'parameters')
    assert u.on_odometry(_odometry(math.radians(0.5) ** 2, math.radians(0.5) ** 2,
                                   math.radians(3.0) ** 2).pose_covariance, 10.0)
    tilt, heading, source = u.sigmas_deg(11.0)
    assert source == 'autopilot' and tilt == pytest.approx(0.5) and heading == pytest.approx(3.0)
    cov = u.covariance(11.0)
    assert cov[0] == cov[4] == pytest.approx(math.radians(0.5) ** 2) and cov[8] == pytest.approx(math.radians(3) ** 2)
    assert u.sigmas_deg(12.5)[2] == 'parameters'                 # stale
    assert not u.on_odometry(_odometry(1e-4, 1e-4, 1e-2, first=math.nan).pose_covariance, 13.0)
    off = AttitudeUncertainty(1.0, 10.0, use_autopilot=False)
    off.on_odometry(_odometry(1e-4, 1e-4, 1e-4).pose_covariance, 0.0)
    assert off.sigmas_deg(0.0)[2] == 'parameters'
    for bad in (0.0, math.nan, -1.0):
        with pytest.raises(TelemetryError):
            AttitudeUncertainty(bad, 10.0)


@pytest.mark.ros
def test_the_bridge_imu_declares_the_parameters_then_the_autopilot_estimate(tmp_path):
    rclpy = pytest.importorskip('rclpy', reason='rclpy (ros-jazzy-rclpy) is not installed')
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import qos_profile_sensor_data
    from sensor_msgs.msg import Imu

    from anyvisloc_ros import codec
    from anyvisloc_ros import interfaces as itf
    from fc_helpers import MavReceiver, NodeProc, free_udp_port, ros_env, wait_for
    from ros_helpers import ros_context

    env = ros_env()
    port = free_udp_port()
    ap = MavReceiver(f'udpin:127.0.0.1:{port}', source_system=1, source_component=1)
    odometry_yaw_deg: list[float] = []          # empty: the autopilot streams no ODOMETRY (ArduPilot)
    stop = threading.Event()

    def autopilot():
        mav, k, t0 = ap.conn.mav, 0, time.monotonic()
        while not stop.wait(0.05):
            boot_ms = int((time.monotonic() - t0) * 1000)
            if k % 10 == 0:
                mav.heartbeat_send(mavutil.mavlink.MAV_TYPE_QUADROTOR, mavutil.mavlink.MAV_AUTOPILOT_PX4, 0, 0, 0)
            k += 1
            if k in (40, 41, 42):
                # Garbage on the link: the bridge warns after its info lines, from one call site;
                # rclpy once refused that and the link's thread died with the Imu.
                ap.conn.write(b'\xfd\x09\x00\x00garbage-not-mavlink' * 4)
            mav.attitude_send(boot_ms, 0.02, -0.01, 1.2, 0.0, 0.0, 0.0)
            if odometry_yaw_deg and k % 5 == 0:
                cov = [0.0] * 21
                cov[15] = cov[18] = math.radians(0.7) ** 2
                cov[20] = math.radians(odometry_yaw_deg[0]) ** 2
                mav.odometry_send(boot_ms * 1000, 1, 8, 0, 0, 0, [1, 0, 0, 0], 0, 0, 0, 0, 0, 0, cov,
                                  [math.nan] + [0] * 20, 0, 0)
    threading.Thread(target=autopilot, daemon=True).start()
    bridge = NodeProc('gps_input_node', {'connection': f'udpout:127.0.0.1:{port}', 'publish_telemetry': True,
                                         'heartbeat_period_s': 0.5, 'tilt_sigma_deg': 1.0, 'heading_sigma_deg': 10.0,
                                         'geoid_undulation': 0.0}, 'gps_input', env, tmp_path)
    imus: list = []
    try:
        with ros_context(env) as ctx:
            ex = SingleThreadedExecutor(context=ctx)
            try:
                node = rclpy.create_node('bridge_imu_reader', context=ctx)
                node.create_subscription(Imu, itf.TOPIC_IMU, imus.append, qos_profile_sensor_data)
                ex.add_node(node)
                threading.Thread(target=ex.spin, daemon=True).start()
                wait_for(lambda: len(imus) >= 60, 60, 'the Imu from ATTITUDE, after the garbage too', [bridge])
                first = imus[-1]
                asked = [m.param1 for m in ap.of('COMMAND_LONG')
                         if m.command == mavutil.mavlink.MAV_CMD_SET_MESSAGE_INTERVAL]
                odometry_yaw_deg.append(4.0)
                wait_for(lambda: codec.imu_heading_sigma_deg(imus[-1]) is not None
                         and abs(codec.imu_heading_sigma_deg(imus[-1]) - 4.0) < 1e-3, 30,
                         "the autopilot's heading sigma in the Imu", [bridge])
                later = imus[-1]
            finally:
                ex.shutdown()
    finally:
        stop.set()
        ap.close()
        bridge.stop()
    # Without ODOMETRY: the parameters, tilt about both horizontal axes, heading about up.
    cov = list(first.orientation_covariance)
    assert cov[0] == pytest.approx(math.radians(1.0) ** 2) and cov[4] == pytest.approx(math.radians(1.0) ** 2)
    assert codec.imu_heading_sigma_deg(first) == pytest.approx(10.0)
    assert mavutil.mavlink.MAVLINK_MSG_ID_ODOMETRY in asked
    assert 'garbage' in bridge.log() and 'Traceback' not in bridge.log()
    # With it: the EKF's own variances.
    cov = list(later.orientation_covariance)
    assert cov[0] == pytest.approx(math.radians(0.7) ** 2, rel=1e-3)
    assert codec.imu_heading_sigma_deg(later) == pytest.approx(4.0, abs=1e-3)
