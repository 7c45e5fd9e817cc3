"""Autopilot telemetry -> the localizer's attitude and altitude inputs (ROS-free).

MAVLink ``ATTITUDE`` is the body FRD frame in local NED (roll, pitch, yaw; yaw from true north).
The localizer wants the ``base_link`` FLU frame in true-north ENU (REP-103/145).  With ``T`` the
NED<->ENU axis swap and ``F`` = diag(1, -1, -1) the FRD<->FLU flip, ``R_enu_flu = T R_ned_frd F``.

The Imu's orientation covariance says what the autopilot knows (docs/design.md, Attitude priors in
flight): ATTITUDE carries none, so the tilt and heading 1-sigmas are parameters, unless the
autopilot streams ``ODOMETRY`` with its EKF's attitude variances.  PX4 does (EKF2's roll, pitch
and yaw variance, seen on the SITL: about 1 deg of tilt and 10 deg of heading before the heading
converges); ArduPilot 4.7 denies the ODOMETRY stream, and its EKF_STATUS_REPORT has only a
compass test ratio, no sigma.

``GLOBAL_POSITION_INT`` gives ``alt`` (MSL, mm) and ``relative_alt`` (above home, mm); the
localizer's ``/altitude`` is the height above the map datum (docs/design.md, Frames).
"""
from __future__ import annotations

from dataclasses import dataclass

import math

import numpy as np
from scipy.spatial.transform import Rotation

_NED_TO_ENU = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
_FRD_TO_FLU = np.diag([1.0, -1.0, -1.0])
ALTITUDE_SOURCES = ('msl', 'relative')


class TelemetryError(ValueError):
    """A telemetry value the bridge cannot use.  The message names the field."""


def attitude_to_enu_flu(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """3x3 rotation of body FLU in true-north ENU from MAVLink ATTITUDE angles (rad)."""
    vals = np.array([roll, pitch, yaw], dtype=np.float64)
    if not np.all(np.isfinite(vals)):
        raise TelemetryError(f"ATTITUDE roll/pitch/yaw must be finite, got {vals.tolist()}")
    R_ned_frd = Rotation.from_euler('ZYX', [yaw, pitch, roll]).as_matrix()
    return _NED_TO_ENU @ R_ned_frd @ _FRD_TO_FLU


def attitude_quaternion_xyzw(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """The same rotation as a unit quaternion (x, y, z, w), w >= 0."""
    q = Rotation.from_matrix(attitude_to_enu_flu(roll, pitch, yaw)).as_quat()
    return q if q[3] >= 0 else -q


@dataclass(frozen=True)
class AltitudeReference:
    """How ``GLOBAL_POSITION_INT`` becomes a height above the map datum.

    ``msl``: ``alt`` (MSL) + ``msl_to_datum_m`` (0 for a map on EGM96 heights; N for an ellipsoidal
    map) - ``height_offset`` (the map anchor's).  ``relative``: ``relative_alt`` + ``home_datum_height_m``,
    the map-datum height of the home point (for autopilots whose MSL is not trusted)."""

    source: str = 'msl'
    msl_to_datum_m: float = 0.0
    height_offset: float = 0.0
    home_datum_height_m: float = 0.0

    def __post_init__(self):
        if self.source not in ALTITUDE_SOURCES:
            raise TelemetryError(f"altitude source must be one of {list(ALTITUDE_SOURCES)}, got {self.source!r}")

    def datum_height(self, alt_mm: int, relative_alt_mm: int) -> float:
        if self.source == 'msl':
            return alt_mm / 1000.0 + self.msl_to_datum_m - self.height_offset
        return relative_alt_mm / 1000.0 + self.home_datum_height_m


#: ODOMETRY.pose_covariance is the upper triangle of the 6x6 over (x, y, z, roll, pitch, yaw),
#: row by row: the roll, pitch and yaw variances are its entries 15, 18 and 20.
_ROLL_VAR, _PITCH_VAR, _YAW_VAR = 15, 18, 20


def odometry_attitude_sigmas_deg(pose_covariance) -> tuple[float, float] | None:
    """(tilt, heading) 1-sigma in degrees from MAVLink ODOMETRY's ``pose_covariance``; None when
    the autopilot declares none (NaN first element, as the message defines "unknown") or gives
    variances that are not finite and positive."""
    c = [float(v) for v in pose_covariance]
    if len(c) != 21 or math.isnan(c[0]):
        return None
    roll, pitch, yaw = c[_ROLL_VAR], c[_PITCH_VAR], c[_YAW_VAR]
    if not all(math.isfinite(v) and v > 0.0 for v in (roll, pitch, yaw)):
        return None
    return math.degrees(math.sqrt(max(roll, pitch))), math.degrees(math.sqrt(yaw))


class AttitudeUncertainty:
    """The orientation covariance the bridge's Imu declares.

    The autopilot's own estimate (:meth:`on_odometry`) while it is fresher than ``max_age_s``,
    else the parameters.  The tilt is about a horizontal axis that turns with the heading, so both
    horizontal axes of the fixed ENU frame get its variance (REP-145 covariances are about the
    fixed axes); the heading variance is about the up axis."""

    def __init__(self, tilt_sigma_deg: float, heading_sigma_deg: float, use_autopilot: bool = True,
                 max_age_s: float = 2.0):
        for name, v in (('tilt', tilt_sigma_deg), ('heading', heading_sigma_deg)):
            if not (math.isfinite(v) and v > 0.0):
                raise TelemetryError(f"the {name} 1-sigma must be finite and > 0, got {v!r}")
        self.parameters = (float(tilt_sigma_deg), float(heading_sigma_deg))
        self.use_autopilot = bool(use_autopilot)
        self.max_age_s = float(max_age_s)
        self._estimate: tuple[float, float] | None = None
        self._estimate_t = -math.inf

    def on_odometry(self, pose_covariance, now: float) -> bool:
        """Take the autopilot's ODOMETRY attitude variances; False when they say nothing usable."""
        sig = odometry_attitude_sigmas_deg(pose_covariance)
        if sig is None:
            return False
        self._estimate, self._estimate_t = sig, float(now)
        return True

    def sigmas_deg(self, now: float) -> tuple[float, float, str]:
        """(tilt, heading, source) with source 'autopilot' or 'parameters'."""
        if self.use_autopilot and self._estimate is not None and now - self._estimate_t <= self.max_age_s:
            return self._estimate[0], self._estimate[1], 'autopilot'
        return self.parameters[0], self.parameters[1], 'parameters'

    def covariance(self, now: float) -> list[float]:
        """The Imu's 9 orientation_covariance values (rad^2, row-major, about fixed ENU axes)."""
        tilt, heading, _ = self.sigmas_deg(now)
        t, h = math.radians(tilt) ** 2, math.radians(heading) ** 2
        return [t, 0.0, 0.0, 0.0, t, 0.0, 0.0, 0.0, h]
