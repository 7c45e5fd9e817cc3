"""Autopilot telemetry -> the localizer's attitude and altitude inputs (ROS-free).

MAVLink ``ATTITUDE`` is the body FRD frame in local NED (roll, pitch, yaw; yaw from true north).
The localizer wants the ``base_link`` FLU frame in true-north ENU (REP-103/145).  With ``T`` the
NED<->ENU axis swap and ``F`` = diag(1, -1, -1) the FRD<->FLU flip, ``R_enu_flu = T R_ned_frd F``.

``GLOBAL_POSITION_INT`` gives ``alt`` (MSL, mm) and ``relative_alt`` (above home, mm); the
localizer's ``/altitude`` is the height above the map datum (docs/design.md, Frames).
"""
from __future__ import annotations

from dataclasses import dataclass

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
