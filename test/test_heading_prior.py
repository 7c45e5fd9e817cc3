"""The heading 1-sigma of a frame's prior in flight (docs/design.md, Attitude priors in flight):
the Imu's declared one, floored by ``imu_heading_sigma_floor_deg``; and the tracking status's word
on the compass.  The session is the node's own logic, fed real ROS messages without DDS."""
from __future__ import annotations

import logging
import math

import numpy as np
import pytest

pytest.importorskip('rclpy', reason='rclpy (ros-jazzy-rclpy) is not installed')

from geometry_msgs.msg import PointStamped  # noqa: E402
from std_msgs.msg import Header  # noqa: E402

from anyvisloc_ros import codec  # noqa: E402
from anyvisloc_ros.config import TrackingConfig  # noqa: E402
from anyvisloc_ros.core.camera import attitude_to_R  # noqa: E402
from anyvisloc_ros.core.tracking import TrackInfo, TrackState  # noqa: E402
from anyvisloc_ros.nodes import messages  # noqa: E402
from anyvisloc_ros.session import LocalizerSession, SessionSettings  # noqa: E402
from anyvisloc_ros.session.diagnostics import Level  # noqa: E402
from anyvisloc_ros.session.tracking import FrameTracking  # noqa: E402


def _imu_cov(heading_deg: float | None) -> np.ndarray | None:
    if heading_deg is None:
        return None                       # all zero: "unknown" (REP-145)
    t = math.radians(1.0) ** 2
    return np.diag([t, t, math.radians(heading_deg) ** 2])


def _prior(settings: SessionSettings, heading_deg: float | None):
    s = LocalizerSession(settings, None, None, logger=logging.getLogger('test_heading_prior'))
    R = attitude_to_R(0.0, 30.0, 100.0) @ np.linalg.inv(s.s.mount)
    for t in (9.99, 10.01):
        s.on_imu(messages.imu(R, messages.stamp(t), 'base_link', _imu_cov(heading_deg)))
        p = PointStamped(header=Header(stamp=messages.stamp(t), frame_id='x'))
        p.point.z = 150.0
        s.on_altitude(p)
    return s.prior_at(10.0)


@pytest.mark.parametrize('declared, floor, expected', [
    (2.0, 15.0, 15.0),        # an ordinary magnetometer over-claims: the floor
    (25.0, 15.0, 25.0),       # an Imu that says it is worse than the floor is believed
    (None, 15.0, 15.0),       # no declaration: the floor
    (2.0, 0.0, 2.0),          # no floor: the declaration as it is
    (None, 0.0, None),        # neither: the localizer's own heading_sigma_deg
])
def test_the_heading_sigma_is_the_imus_floored(declared, floor, expected):
    prior = _prior(SessionSettings(imu_heading_sigma_floor_deg=floor), declared)
    assert prior.heading_sigma_deg == (None if expected is None else pytest.approx(expected, abs=1e-9))


def test_off_the_prior_is_exact_as_for_dataset_samples():
    assert _prior(SessionSettings(heading_from_imu=False), 30.0).heading_sigma_deg is None


def test_the_imu_codec_reads_the_heading_variance_about_up():
    msg = messages.imu(np.eye(3), messages.stamp(1.0), 'base_link', _imu_cov(12.0))
    assert codec.imu_heading_sigma_deg(msg) == pytest.approx(12.0)
    assert codec.imu_heading_sigma_deg(messages.imu(np.eye(3), messages.stamp(1.0), 'base_link')) is None
    msg.orientation_covariance[8] = float('nan')
    assert codec.imu_heading_sigma_deg(msg) is None


def test_the_tracking_status_names_the_compass_offset_and_warns_past_the_threshold():
    ft = FrameTracking(TrackingConfig(heading_bias_warn_deg=10.0))
    ft.info = TrackInfo(TrackState.TRACKING, None, 0, 12, 0, 15.1, 0.6)
    st = ft.status('loc: tracking')
    assert st.level is Level.WARN
    assert st.message == ('tracking; IMU heading 15.1 ± 0.6 deg off the fixes (anticlockwise of them): '
                          'calibrate the compass')
    assert st.values['compass'].startswith('IMU heading 15.1 ± 0.6 deg')
    ft.info = TrackInfo(TrackState.TRACKING, None, 0, 12, 0, -4.0, 0.5)
    st = ft.status('loc: tracking')
    assert st.level is Level.OK and st.message == 'tracking; IMU heading 4.0 ± 0.5 deg off the fixes (clockwise of them)'
    ft.info = TrackInfo(TrackState.TRACKING, None, 0, 0, 0, None, None)
    assert ft.status('loc: tracking').message == 'tracking' and 'compass' not in ft.status('x').values
