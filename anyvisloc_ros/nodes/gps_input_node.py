"""gps_input bridge: the localizer's ``~/fix`` -> MAVLink GPS_INPUT (ArduPilot) or
GLOBAL_POSITION_SENSOR (PX4, ``message``); optionally the autopilot's ATTITUDE /
GLOBAL_POSITION_INT -> ``/imu/data`` and ``/altitude`` for the localizer.

A thin adapter over :mod:`anyvisloc_ros.fc`: the callbacks convert ROS messages to the fc
dataclasses and back, the :class:`~anyvisloc_ros.fc.MavLink` thread owns the connection.  A fix
the bridge cannot convert (NaN fields, no covariance) is logged and sent as ``fix_type`` 0 (or
not at all, and never anything to PX4, which reads no health flag): never as a 3D fix.
``/diagnostics`` carries the link state.
"""
from __future__ import annotations

import math
import sys
import threading
import time

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import PointStamped
from nav_msgs.msg import Odometry
from rclpy.node import Node
from rclpy.qos import qos_profile_sensor_data
from sensor_msgs.msg import Imu, NavSatFix, NavSatStatus

from anyvisloc_ros import interfaces as itf
from anyvisloc_ros.config import ConfigError
from anyvisloc_ros.core.vertical import GeoidError, MslModel
from anyvisloc_ros.fc import (AltitudeReference, AttitudeUncertainty, Fix, GpsInputError, GpsInputOptions, LinkOptions, MavLink,
                              TelemetryError, Velocity, attitude_quaternion_xyzw, fix_to_global_position,
                              fix_to_gps_input)
from anyvisloc_ros.codec import stamp_to_sec
from anyvisloc_ros.nodes.gallery_node import run
from anyvisloc_ros.nodes.params import NodeParam, declare_own, read_own

#: Rate asked of the autopilot for ODOMETRY (sigmas_from_autopilot).
ODOMETRY_RATE_HZ = 2.0

GPS_INPUT_PARAMS = [
    NodeParam('fix_topic', '/localizer/fix', "sensor_msgs/NavSatFix from the localizer."),
    NodeParam('connection', 'udpout:127.0.0.1:14550', "pymavlink connection string: udpout:HOST:PORT, "
              "udpin:HOST:PORT, tcp:HOST:PORT or a serial device (/dev/ttyACM0; baud from 'baud')."),
    NodeParam('baud', 921600, "Serial baud rate.", lo=1200),
    NodeParam('source_system', 1, "Our MAVLink system id (the autopilot's, as for a companion computer).",
              lo=1, hi=255),
    NodeParam('source_component', 191, "Our MAVLink component id (191 = MAV_COMP_ID_ONBOARD_COMPUTER).",
              lo=1, hi=255),
    NodeParam('message', 'gps_input', "What carries the fix: 'gps_input' (GPS_INPUT: ArduPilot's GPS_TYPE 14) or "
              "'global_position_sensor' (GLOBAL_POSITION_SENSOR: PX4's auxiliary global position, EKF2_AGP*; a "
              "NO_FIX is never sent, whatever no_fix says, as PX4 reads no health flag).",
              choices=('gps_input', 'global_position_sensor')),
    NodeParam('sensor_id', 1, "GLOBAL_POSITION_SENSOR id: the autopilot's EKF2_AGP0_ID.", lo=0, hi=255),
    NodeParam('no_fix', 'send', "On a NO_FIX send GPS_INPUT with fix_type 0 ('send': the autopilot sees the "
              "GPS lose its fix at once) or nothing ('skip': it times the GPS out).", choices=('send', 'skip')),
    NodeParam('satellites_visible', 10, "satellites_visible of a GPS_INPUT FIX (ArduPilot checks it).", lo=0, hi=255),
    NodeParam('gps_id', 0, "GPS_INPUT gps_id (0 = the first GPS).", lo=0, hi=255),
    NodeParam('uere_m', 5.0, "Metres of 1-sigma per unit DOP: hdop = horiz_accuracy / uere_m (so DOP checks "
              "agree with the accuracies).", lo=0.01),
    NodeParam('geoid_grid', '', "EGM96 grid for the MSL altitude ('' = egm96_15.gtx in the PROJ data dirs)."),
    NodeParam('geoid_undulation', float('nan'), "Geoid height N used for MSL without a grid (NaN = none: MSL = "
              "ellipsoidal height, vert_accuracy widened).", allow_nan=True, lo=-120.0, hi=120.0),
    NodeParam('velocity_topic', '', "nav_msgs/Odometry whose twist gives GPS_INPUT velocity ('' = none: velocity "
              "flagged ignored).  Its world frame must be true-north ENU.  GLOBAL_POSITION_SENSOR has no velocity."),
    NodeParam('velocity_max_age_s', 0.5, "Odometry older than this (to the fix stamp) is not used.", lo=0.0),
    NodeParam('publish_telemetry', False, "Publish the autopilot's ATTITUDE as Imu and GLOBAL_POSITION_INT as "
              "the localizer's altitude."),
    NodeParam('imu_topic', itf.TOPIC_IMU, "Where the Imu from ATTITUDE goes."),
    NodeParam('altitude_topic', itf.TOPIC_ALTITUDE, "Where the PointStamped altitude (map datum) goes."),
    NodeParam('imu_frame_id', itf.FRAME_BASE, "frame_id of the Imu (the autopilot's body, FLU)."),
    NodeParam('tilt_sigma_deg', 1.0, "Tilt 1-sigma the Imu declares (about both horizontal axes) when the "
              "autopilot gives none (ATTITUDE carries no covariance).", lo=0.01, hi=45.0),
    NodeParam('heading_sigma_deg', 10.0, "Heading 1-sigma the Imu declares (about the up axis) when the autopilot "
              "gives none: a calibrated magnetometer in flight is good to a few degrees, near motors or steel "
              "5-30; ArduPilot streams no attitude covariance.", lo=0.01, hi=180.0),
    NodeParam('sigmas_from_autopilot', True, "Ask a PX4 autopilot for ODOMETRY and declare its EKF's own "
              "roll/pitch/yaw variances while they are fresher than 2 s (ArduPilot is not asked: it denies the "
              "stream, and the parameters stand).  The localizer floors the heading at its "
              "imu_heading_sigma_floor_deg."),
    NodeParam('stream_rate_hz', 20.0, "Rate asked of the autopilot for ATTITUDE and GLOBAL_POSITION_INT "
              "(publish_telemetry).", lo=0.1, hi=200.0),
    NodeParam('altitude_source', 'msl', "'msl': GLOBAL_POSITION_INT.alt + msl_to_datum_m - height_offset; "
              "'relative': relative_alt + home_datum_height_m.", choices=('msl', 'relative')),
    NodeParam('msl_to_datum_m', 0.0, "Map-datum height minus MSL (0 for EGM96/MSL maps; N for an ellipsoidal "
              "map).", lo=-120.0, hi=120.0),
    NodeParam('height_offset', 0.0, "The map anchor's height_offset (map z = datum height - height_offset)."),
    NodeParam('home_datum_height_m', 0.0, "Map z of the autopilot's home point ('relative')."),
    NodeParam('heartbeat_period_s', 1.0, "Period of our HEARTBEAT.", lo=0.1),
    NodeParam('link_timeout_s', 3.0, "No autopilot heartbeat for this long: link lost (diagnostics WARN).",
              lo=0.5),
    NodeParam('reconnect_period_s', 2.0, "Wait between attempts to reopen the connection.", lo=0.1),
    NodeParam('diagnostics_period_s', 1.0, "Period of /diagnostics.", lo=0.05),
    NodeParam('log_throttle_s', 2.0, "Each bad-input reason is logged at most once per this period.", lo=0.0),
]


def navsatfix_to_fix(msg: NavSatFix) -> Fix:
    ok = msg.status.status >= NavSatStatus.STATUS_FIX
    if ok and msg.position_covariance_type == NavSatFix.COVARIANCE_TYPE_UNKNOWN:
        raise GpsInputError("a FIX with position_covariance_type UNKNOWN has no accuracy to send")
    return Fix(stamp_s=stamp_to_sec(msg.header.stamp), ok=ok, latitude=msg.latitude, longitude=msg.longitude,
               altitude=msg.altitude, covariance_enu=tuple(msg.position_covariance))


def odometry_velocity(msg: Odometry) -> Velocity:
    """Twist (child frame) -> true NED velocity, through the pose orientation."""
    q = msg.pose.pose.orientation
    from scipy.spatial.transform import Rotation  # noqa: PLC0415
    v = Rotation.from_quat([q.x, q.y, q.z, q.w]).apply([msg.twist.twist.linear.x, msg.twist.twist.linear.y,
                                                       msg.twist.twist.linear.z])
    cov = np.asarray(msg.twist.covariance, np.float64).reshape(6, 6)
    s_acc = math.sqrt(max(float(np.max(np.diag(cov)[:3])), 0.0))
    if not (np.all(np.isfinite(v)) and math.isfinite(s_acc)):
        raise GpsInputError("odometry twist is not finite")
    return Velocity(vn=float(v[1]), ve=float(v[0]), vd=float(-v[2]), speed_accuracy=s_acc)


class GpsInputNode(Node):
    def __init__(self):
        super().__init__('gps_input')
        declare_own(self, GPS_INPUT_PARAMS)
        self.p = read_own(self, GPS_INPUT_PARAMS)
        und = self.p['geoid_undulation']
        try:
            self.msl = MslModel.create(self.p['geoid_grid'], None if math.isnan(und) else und)
        except GeoidError as e:
            raise ConfigError(f"parameter 'geoid_grid': {e}") from None
        if self.msl.warning:
            self.get_logger().warning(self.msl.warning)
        self.options = GpsInputOptions(satellites_visible=self.p['satellites_visible'], gps_id=self.p['gps_id'],
                                       uere_m=self.p['uere_m'], no_fix=self.p['no_fix'])
        self.alt_ref = AltitudeReference(self.p['altitude_source'], self.p['msl_to_datum_m'],
                                         self.p['height_offset'], self.p['home_datum_height_m'])
        self._log_times: dict[str, float] = {}
        self._lock = threading.Lock()
        self.counts = {'fixes_sent': 0, 'no_fix_sent': 0, 'no_fix_skipped': 0, 'bad_fixes': 0, 'not_sent': 0,
                       'imu_published': 0, 'altitude_published': 0, 'bad_telemetry': 0}
        self._velocity: tuple[float, Velocity] | None = None
        self.pub_diag = self.create_publisher(DiagnosticArray, '/diagnostics', 10)
        self.pub_imu = self.pub_alt = None
        self.attitude_sigmas = AttitudeUncertainty(self.p['tilt_sigma_deg'], self.p['heading_sigma_deg'],
                                                   self.p['sigmas_from_autopilot'])
        if self.p['publish_telemetry']:
            self.pub_imu = self.create_publisher(Imu, self.p['imu_topic'], qos_profile_sensor_data)
            self.pub_alt = self.create_publisher(PointStamped, self.p['altitude_topic'], qos_profile_sensor_data)
        self.create_subscription(NavSatFix, self.p['fix_topic'], self._on_fix, 10)
        if self.p['velocity_topic']:
            self.create_subscription(Odometry, self.p['velocity_topic'], self._on_odometry, qos_profile_sensor_data)
        self.create_timer(self.p['diagnostics_period_s'], self._publish_diagnostics)
        opts = LinkOptions(source_system=self.p['source_system'], source_component=self.p['source_component'],
                           heartbeat_period_s=self.p['heartbeat_period_s'], link_timeout_s=self.p['link_timeout_s'],
                           reconnect_period_s=self.p['reconnect_period_s'], baud=self.p['baud'],
                           stream_rate_hz=self.p['stream_rate_hz'] if self.p['publish_telemetry'] else 0.0,
                           odometry_rate_hz=ODOMETRY_RATE_HZ if self.p['publish_telemetry']
                           and self.p['sigmas_from_autopilot'] else 0.0)
        self._px4 = self.p['message'] == 'global_position_sensor'   # never a NO_FIX on the wire
        if self._px4:
            self.get_logger().info("GLOBAL_POSITION_SENSOR (PX4): a NO_FIX sends nothing (PX4 reads no health "
                                   "flag), so no_fix does not apply; EKF2 drops the source after 5 s of silence")
            if self.p['velocity_topic']:
                self.get_logger().warning(f"velocity_topic {self.p['velocity_topic']!r} is not used: "
                                          "GLOBAL_POSITION_SENSOR carries no velocity")
        self.link = MavLink(self.p['connection'], self._on_mavlink, self._log_link, opts)
        self.link.start()
        self.get_logger().info(f"gps_input: {self.p['fix_topic']} -> {self.p['message'].upper()} on "
                               f"{self.p['connection']}"
                               + (f"; telemetry -> {self.p['imu_topic']}, {self.p['altitude_topic']}"
                                  if self.p['publish_telemetry'] else ''))

    def close(self):
        self.link.close()

    # -- logging ------------------------------------------------------------------------------
    def _log_link(self, level: str, text: str):
        # One call site per severity: rclpy refuses a call site whose severity changes between
        # calls ("Logger severity cannot be changed between calls"), which ended the link's thread
        # at its first warning after an info line.
        log = self.get_logger()
        if level == 'error':
            log.error(text)
        elif level == 'warn':
            log.warning(text)
        else:
            log.info(text)

    def _warn_throttled(self, reason: str, text: str):
        now = time.monotonic()
        if now - self._log_times.get(reason, -1e9) >= self.p['log_throttle_s']:
            self._log_times[reason] = now
            self.get_logger().warning(f"{reason}: {text}")

    def _count(self, key: str):
        with self._lock:
            self.counts[key] += 1

    # -- fixes -> GPS_INPUT ----------------------------------------------------------------------
    def _on_odometry(self, msg: Odometry):
        try:
            self._velocity = (stamp_to_sec(msg.header.stamp), odometry_velocity(msg))
        except GpsInputError as e:
            self._warn_throttled('bad_odometry', str(e))

    def _on_fix(self, msg: NavSatFix):
        velocity = None
        if self._velocity is not None and abs(self._velocity[0] - stamp_to_sec(msg.header.stamp)) <= \
                self.p['velocity_max_age_s']:
            velocity = self._velocity[1]
        try:
            fields = self._fields(navsatfix_to_fix(msg), velocity)
        except GpsInputError as e:
            self._count('bad_fixes')
            self._warn_throttled('bad_fix', f"{e}; {'not sent' if self._px4 else 'sent as no fix'}")
            try:
                fields = self._fields(Fix(stamp_s=stamp_to_sec(msg.header.stamp), ok=False), None)
            except GpsInputError as e2:
                self._warn_throttled('bad_stamp', str(e2))
                return
        if fields is None:
            self._count('no_fix_skipped')
            return
        if not self.link.send(fields):
            self._count('not_sent')
            self._warn_throttled('not_sent', f"{self.p['message'].upper()} not sent: no MAVLink connection "
                                             f"({self.link.status().last_error})")
            return
        self._count('fixes_sent' if fields.is_fix else 'no_fix_sent')

    def _fields(self, fix: Fix, velocity: Velocity | None):
        if self._px4:
            now_s = self.get_clock().now().nanoseconds * 1e-9     # the stamps' clock (sim time too)
            return fix_to_global_position(fix, self.p['sensor_id'], self.msl, now_s,
                                          self.link.status().autopilot_system)
        return fix_to_gps_input(fix, self.options, self.msl, velocity)

    # -- telemetry -> localizer inputs -------------------------------------------------------------
    def _on_mavlink(self, msg):
        if self.pub_imu is None:
            return
        kind = msg.get_type()
        try:
            if kind == 'ATTITUDE':
                q = attitude_quaternion_xyzw(msg.roll, msg.pitch, msg.yaw)
                imu = Imu()
                imu.header.stamp = self.get_clock().now().to_msg()
                imu.header.frame_id = self.p['imu_frame_id']
                imu.orientation.x, imu.orientation.y, imu.orientation.z, imu.orientation.w = (float(v) for v in q)
                imu.orientation_covariance = self.attitude_sigmas.covariance(time.monotonic())
                imu.angular_velocity_covariance[0] = -1.0      # REP-145: not provided
                imu.linear_acceleration_covariance[0] = -1.0
                self.pub_imu.publish(imu)
                self._count('imu_published')
            elif kind == 'ODOMETRY':
                if not self.attitude_sigmas.on_odometry(msg.pose_covariance, time.monotonic()):
                    self._warn_throttled('odometry_covariance', "ODOMETRY declares no attitude variance: the Imu "
                                                                "declares tilt_sigma_deg and heading_sigma_deg")
            elif kind == 'GLOBAL_POSITION_INT':
                pt = PointStamped()
                pt.header.stamp = self.get_clock().now().to_msg()
                pt.header.frame_id = itf.FRAME_MAP
                pt.point.x = pt.point.y = float('nan')
                pt.point.z = self.alt_ref.datum_height(msg.alt, msg.relative_alt)
                self.pub_alt.publish(pt)
                self._count('altitude_published')
        except TelemetryError as e:
            self._count('bad_telemetry')
            self._warn_throttled('bad_telemetry', str(e))

    # -- diagnostics -------------------------------------------------------------------------------
    def diagnostic_status(self) -> DiagnosticStatus:
        s = self.link.status()
        with self._lock:
            counts = dict(self.counts)
        st = DiagnosticStatus()
        st.name = f"{self.get_name()}: MAVLink link"
        st.hardware_id = s.url
        if s.state == 'ok':
            st.level, st.message = DiagnosticStatus.OK, f"autopilot {s.autopilot_system} connected"
        elif s.state == 'waiting':
            st.level, st.message = DiagnosticStatus.WARN, 'waiting for an autopilot heartbeat'
        elif s.state == 'lost':
            st.level, st.message = DiagnosticStatus.WARN, f"link lost ({s.last_error or 'no heartbeat'})"
        else:
            st.level, st.message = DiagnosticStatus.ERROR, f"not connected: {s.last_error}"
        values = {'state': s.state, 'connection': s.url, 'heartbeat_age_s': f"{s.heartbeat_age_s:.1f}",
                  'messages_received': str(s.messages), 'bad_data': str(s.bad_data), 'sent': str(s.sent),
                  'reconnects': str(s.reconnects), 'last_error': s.last_error}
        values.update({k: str(v) for k, v in counts.items()})
        if self.pub_imu is not None:
            tilt, heading, source = self.attitude_sigmas.sigmas_deg(time.monotonic())
            values.update({'imu_tilt_sigma_deg': f"{tilt:.2f}", 'imu_heading_sigma_deg': f"{heading:.2f}",
                           'imu_sigma_source': source})
        st.values = [KeyValue(key=k, value=v) for k, v in values.items()]
        return st

    def _publish_diagnostics(self):
        arr = DiagnosticArray()
        arr.header.stamp = self.get_clock().now().to_msg()
        arr.status = [self.diagnostic_status()]
        self.pub_diag.publish(arr)


def main(args=None):
    sys.exit(run(GpsInputNode, 'gps_input', args))


if __name__ == '__main__':
    main()
