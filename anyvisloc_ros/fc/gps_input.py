"""A localizer fix -> the field values of MAVLink ``GPS_INPUT`` (ROS-free).

What ArduPilot (``AP_GPS_MAV``) reads from it, and the parameters it needs, are in the README
("Feeding the flight controller"); PX4 has no GPS_INPUT handler (fc/global_position.py).
The rules here:

* ``time_usec`` is the image stamp (Unix epoch, us); ``time_week`` / ``time_week_ms`` are the same
  instant in GPS time (GPS = UTC + leap seconds; ArduPilot uses them for its jitter correction).
* ``fix_type`` 3 only for a FIX; a NO_FIX is ``fix_type`` 0 with lat/lon 0 or nothing at all
  (:attr:`GpsInputOptions.no_fix`), so it can never pass for a 3D fix.
* ``alt`` is MSL (the MAVLink definition), from the fix's ellipsoidal height through
  :class:`~anyvisloc_ros.core.vertical.MslModel`.
* ``horiz_accuracy`` is the largest 1-sigma of the horizontal covariance (both autopilots treat it
  as a standard deviation), ``vert_accuracy`` the vertical 1-sigma; ``hdop``/``vdop`` are those
  divided by ``uere_m`` so that DOP-based checks agree with the accuracies.
* ``ignore_flags`` marks every field not filled: velocity and speed accuracy unless a velocity
  is given.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np
from pymavlink.dialects.v20 import common as mavlink   # the flag values only

from anyvisloc_ros.core.vertical import MslModel

GPS_EPOCH_UNIX_S = 315964800          # 1980-01-06T00:00:00Z
SECONDS_PER_WEEK = 7 * 86400
LAST_STAMP_UNIX_S = 2 ** 32            # 2106-02-07: a ROS stamp's seconds are a uint32
MAX_ACCURACY_M = 1e5

#: GPS - UTC in seconds from each Unix time on (IERS Bulletin C; unchanged since 2017-01-01).
LEAP_SECONDS = ((362793600, 1), (394329600, 2), (425865600, 3), (489024000, 4), (567993600, 5),
                (631152000, 6), (662688000, 7), (709948800, 8), (741484800, 9), (773020800, 10),
                (820454400, 11), (867715200, 12), (915148800, 13), (1136073600, 14), (1230768000, 15),
                (1341100800, 16), (1435708800, 17), (1483228800, 18))

IGNORE_VELOCITY = (mavlink.GPS_INPUT_IGNORE_FLAG_VEL_HORIZ | mavlink.GPS_INPUT_IGNORE_FLAG_VEL_VERT
                   | mavlink.GPS_INPUT_IGNORE_FLAG_SPEED_ACCURACY)
IGNORE_ALL = IGNORE_VELOCITY | (mavlink.GPS_INPUT_IGNORE_FLAG_ALT | mavlink.GPS_INPUT_IGNORE_FLAG_HDOP
                                | mavlink.GPS_INPUT_IGNORE_FLAG_VDOP
                                | mavlink.GPS_INPUT_IGNORE_FLAG_HORIZONTAL_ACCURACY
                                | mavlink.GPS_INPUT_IGNORE_FLAG_VERTICAL_ACCURACY)
NO_FIX_MODES = ('send', 'skip')


class GpsInputError(ValueError):
    """A fix that cannot become a GPS_INPUT.  The message names the field."""


def leap_seconds(unix_s: float) -> int:
    """GPS - UTC (s) at the UTC instant ``unix_s``."""
    n = 0
    for t, leap in LEAP_SECONDS:
        if unix_s >= t:
            n = leap
    return n


def check_stamp(unix_s: float) -> None:
    """Raise :class:`GpsInputError` unless ``unix_s`` lies between the GPS epoch and 2106 (where a
    ROS stamp's unsigned seconds end); beyond, the week and microsecond fields would overflow."""
    if not (math.isfinite(unix_s) and GPS_EPOCH_UNIX_S <= unix_s < LAST_STAMP_UNIX_S):
        raise GpsInputError(f"stamp {unix_s!r} s is not between the GPS epoch (1980-01-06) and 2106")


def gps_week_ms(unix_s: float) -> tuple[int, int]:
    """(GPS week, milliseconds of the week) of the UTC instant ``unix_s``."""
    check_stamp(unix_s)
    gps_ms = int(round((unix_s - GPS_EPOCH_UNIX_S + leap_seconds(unix_s)) * 1000.0))
    week, ms = divmod(gps_ms, SECONDS_PER_WEEK * 1000)
    return int(week), int(ms)


@dataclass(frozen=True)
class Fix:
    """The parts of a NavSatFix the bridge uses (ROS-free)."""

    stamp_s: float                 # Unix epoch of the image
    ok: bool                       # status >= STATUS_FIX
    latitude: float = math.nan
    longitude: float = math.nan
    altitude: float = math.nan     # above the WGS84 ellipsoid
    covariance_enu: tuple = ()     # 9 values, row-major, true ENU, m^2


@dataclass(frozen=True)
class Velocity:
    """Velocity in true NED (m/s) and its 1-sigma speed accuracy."""

    vn: float
    ve: float
    vd: float
    speed_accuracy: float


@dataclass(frozen=True)
class GpsInputOptions:
    satellites_visible: int = 10   # ArduPilot checks it (e.g. >= 6 to arm)
    gps_id: int = 0
    uere_m: float = 5.0            # 1-sigma per unit DOP: hdop = horiz_accuracy / uere_m
    no_fix: str = 'send'           # 'send': fix_type 0; 'skip': no message


@dataclass(frozen=True)
class GpsInputFields:
    """Keyword arguments of pymavlink's ``gps_input_send`` / ``MAVLink_gps_input_message``."""

    time_usec: int
    gps_id: int
    ignore_flags: int
    time_week_ms: int
    time_week: int
    fix_type: int
    lat: int
    lon: int
    alt: float
    hdop: float
    vdop: float
    vn: float
    ve: float
    vd: float
    speed_accuracy: float
    horiz_accuracy: float
    vert_accuracy: float
    satellites_visible: int
    yaw: int = 0

    @property
    def is_fix(self) -> bool:
        return self.fix_type >= 3

    def send(self, mav) -> None:
        """Send on a pymavlink ``MAVLink`` object (``connection.mav``)."""
        mav.gps_input_send(**asdict(self))


def accuracies(fix: Fix, msl: MslModel) -> tuple[float, float]:
    """(horizontal, vertical) 1-sigma in metres: the largest of the horizontal covariance's axes,
    and the vertical one widened by the MSL model's own uncertainty."""
    cov = np.asarray(fix.covariance_enu, dtype=np.float64)
    if cov.size != 9 or not np.all(np.isfinite(cov)):
        raise GpsInputError(f"position_covariance must be 9 finite values, got {list(fix.covariance_enu)}")
    cov = cov.reshape(3, 3)
    en = 0.5 * cov[:2, :2] + 0.5 * cov[:2, :2].T       # halves first: a sum of two 1e308 overflows
    lam = float(np.linalg.eigvalsh(en)[-1])
    var_u = float(cov[2, 2]) + msl.extra_variance
    if not (lam > 0.0 and var_u > 0.0):
        raise GpsInputError(f"position_covariance must be positive, got diag {np.diag(cov).tolist()}")
    h_acc, v_acc = math.sqrt(lam), math.sqrt(var_u)
    # A 1-sigma past 100 km says nothing about where the drone is, and the float32 fields of
    # both messages end near 3e38: such a "fix" goes out as no fix instead.
    if not (h_acc <= MAX_ACCURACY_M and v_acc <= MAX_ACCURACY_M):
        raise GpsInputError(f"position_covariance gives a 1-sigma of {h_acc:.3g} m horizontal, {v_acc:.3g} m "
                            f"vertical (> {MAX_ACCURACY_M:.0f} m): not a fix")
    return h_acc, v_acc


def check_position(fix: Fix) -> None:
    """Raise :class:`GpsInputError` naming the field unless the FIX's position is finite and in range."""
    for name in ('latitude', 'longitude', 'altitude'):
        if not math.isfinite(getattr(fix, name)):
            raise GpsInputError(f"{name} of a FIX must be finite, got {getattr(fix, name)!r}")
    if not (-90.0 <= fix.latitude <= 90.0 and -180.0 <= fix.longitude <= 180.0):
        raise GpsInputError(f"latitude/longitude {fix.latitude}, {fix.longitude} are out of range")


def fix_to_gps_input(fix: Fix, options: GpsInputOptions, msl: MslModel,
                     velocity: Velocity | None = None) -> GpsInputFields | None:
    """The GPS_INPUT for ``fix`` (see the module docstring); None for a NO_FIX in 'skip' mode."""
    if options.no_fix not in NO_FIX_MODES:
        raise GpsInputError(f"no_fix must be one of {list(NO_FIX_MODES)}, got {options.no_fix!r}")
    week, week_ms = gps_week_ms(fix.stamp_s)
    time_usec = int(round(fix.stamp_s * 1e6))
    if not fix.ok:
        if options.no_fix == 'skip':
            return None
        return GpsInputFields(time_usec=time_usec, gps_id=options.gps_id, ignore_flags=IGNORE_ALL,
                              time_week_ms=week_ms, time_week=week, fix_type=0, lat=0, lon=0, alt=0.0,
                              hdop=0.0, vdop=0.0, vn=0.0, ve=0.0, vd=0.0, speed_accuracy=0.0,
                              horiz_accuracy=0.0, vert_accuracy=0.0, satellites_visible=0)
    check_position(fix)
    h_acc, v_acc = accuracies(fix, msl)
    ignore = IGNORE_VELOCITY
    vn = ve = vd = s_acc = 0.0
    if velocity is not None:
        ignore = 0
        vn, ve, vd, s_acc = velocity.vn, velocity.ve, velocity.vd, velocity.speed_accuracy
    return GpsInputFields(
        time_usec=time_usec, gps_id=options.gps_id, ignore_flags=ignore, time_week_ms=week_ms, time_week=week,
        fix_type=3, lat=int(round(fix.latitude * 1e7)), lon=int(round(fix.longitude * 1e7)),
        alt=msl.msl(fix.latitude, fix.longitude, fix.altitude),
        hdop=h_acc / options.uere_m, vdop=v_acc / options.uere_m, vn=vn, ve=ve, vd=vd, speed_accuracy=s_acc,
        horiz_accuracy=h_acc, vert_accuracy=v_acc, satellites_visible=options.satellites_visible)
