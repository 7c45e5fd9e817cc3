"""The flight-controller link, ROS-free: fixes to MAVLink GPS_INPUT (ArduPilot) or
GLOBAL_POSITION_SENSOR (PX4), autopilot telemetry to the localizer's inputs, and the pymavlink
connection that carries them."""
from anyvisloc_ros.fc.gps_input import (Fix, GpsInputError, GpsInputFields, GpsInputOptions, Velocity,
                                        fix_to_gps_input, gps_week_ms, leap_seconds)
from anyvisloc_ros.fc.global_position import GlobalPositionFields, fix_to_global_position
from anyvisloc_ros.fc.link import LinkOptions, LinkStatus, MavLink
from anyvisloc_ros.fc.telemetry import (AltitudeReference, AttitudeUncertainty, TelemetryError,
                                        attitude_quaternion_xyzw, attitude_to_enu_flu, odometry_attitude_sigmas_deg)

__all__ = ['AltitudeReference', 'AttitudeUncertainty', 'Fix', 'GlobalPositionFields', 'GpsInputError', 'GpsInputFields', 'GpsInputOptions',
           'LinkOptions', 'LinkStatus', 'MavLink', 'TelemetryError', 'Velocity', 'attitude_quaternion_xyzw',
           'attitude_to_enu_flu', 'fix_to_global_position', 'fix_to_gps_input', 'gps_week_ms', 'leap_seconds',
           'odometry_attitude_sigmas_deg']
