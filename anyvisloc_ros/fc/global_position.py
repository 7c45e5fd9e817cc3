"""A localizer fix -> the field values of MAVLink ``GLOBAL_POSITION_SENSOR`` (id 296), for PX4.

PX4 has no GPS_INPUT handler; its MAVLink receiver turns GLOBAL_POSITION_SENSOR into the uORB
``aux_global_position`` that EKF2 fuses as an auxiliary global position (docs/design.md,
Flight-controller link, where the PX4 sources read for this are named).  What that receiver does
decides the rules here:

* It copies ``lat``, ``lon``, ``alt`` (MSL), ``eph``, ``epv``, ``id`` and ``source`` and stamps the
  sample on receipt; ``time_usec``, ``processing_time``, ``alt_ellipsoid`` and ``flags`` are not
  read.  So the latency is the autopilot's parameter (``EKF2_AGP0_DELAY``), not ``time_usec``.
* It ignores ``flags``, so ``GLOBAL_POSITION_UNHEALTHY`` would still be fused: a NO_FIX is never
  sent (:func:`fix_to_global_position` returns None); EKF2 drops the source after 5 s of silence.
* EKF2 takes ``max(eph, EKF2_AGP0_NOISE)`` as the 1-sigma of the horizontal position, so ``eph``
  is the largest horizontal 1-sigma and ``epv`` the vertical one, as in GPS_INPUT's accuracies.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

from pymavlink.dialects.v20 import common as mavlink   # the enum values only

from anyvisloc_ros.core.vertical import MslModel
from anyvisloc_ros.fc.gps_input import Fix, GpsInputError, accuracies, check_position, check_stamp

UINT32_MAX = 2 ** 32 - 1


@dataclass(frozen=True)
class GlobalPositionFields:
    """Keyword arguments of pymavlink's ``global_position_sensor_send``."""

    target_system: int
    target_component: int
    id: int
    time_usec: int
    processing_time: int
    source: int
    flags: int
    lat: int
    lon: int
    alt_ellipsoid: float
    alt: float
    eph: float
    epv: float

    @property
    def is_fix(self) -> bool:
        return True        # a NO_FIX never becomes one of these

    def send(self, mav) -> None:
        """Send on a pymavlink ``MAVLink`` object (``connection.mav``)."""
        mav.global_position_sensor_send(**asdict(self))


def fix_to_global_position(fix: Fix, sensor_id: int, msl: MslModel, now_s: float,
                           target_system: int = 0) -> GlobalPositionFields | None:
    """The GLOBAL_POSITION_SENSOR for a FIX (see the module docstring); None for a NO_FIX.

    ``now_s`` is the send time on the fix's clock (``processing_time`` = now - image stamp, for
    logs and other readers: PX4 does not read it).  Raises :class:`GpsInputError` naming the field
    of a FIX that cannot be sent."""
    if not fix.ok:
        return None
    if not 0 <= sensor_id <= 255:
        raise GpsInputError(f"sensor id must be 0..255, got {sensor_id}")
    check_stamp(fix.stamp_s)
    check_position(fix)
    h_acc, v_acc = accuracies(fix, msl)
    processing_us = min(max(int(round((now_s - fix.stamp_s) * 1e6)), 0), UINT32_MAX)
    return GlobalPositionFields(
        target_system=target_system, target_component=0, id=sensor_id, time_usec=int(round(fix.stamp_s * 1e6)),
        processing_time=processing_us, source=mavlink.GLOBAL_POSITION_SRC_VISION, flags=0,
        lat=int(round(fix.latitude * 1e7)), lon=int(round(fix.longitude * 1e7)), alt_ellipsoid=float(fix.altitude),
        alt=msl.msl(fix.latitude, fix.longitude, fix.altitude), eph=h_acc, epv=v_acc)
