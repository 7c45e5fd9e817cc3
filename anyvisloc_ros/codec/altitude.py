"""The altitude input: geometry_msgs/PointStamped (``datum``) or sensor_msgs/Range (``agl``)."""
from __future__ import annotations

import math

from anyvisloc_ros.codec.errors import InputError
from anyvisloc_ros.interfaces import AltitudeRef

#: The message type that carries each altitude reference.
ALTITUDE_MSGTYPES = {AltitudeRef.DATUM: 'geometry_msgs/msg/PointStamped', AltitudeRef.AGL: 'sensor_msgs/msg/Range'}
RANGE_MIN_M, RANGE_MAX_M = 0.1, 2000.0
RANGE_FOV_RAD = 0.05
RANGE_INFRARED = 1


def altitude_ref_of(msg) -> AltitudeRef:
    """Which reference ``msg`` carries, told by its fields (a Range has ``range``)."""
    if hasattr(msg, 'range'):
        return AltitudeRef.AGL
    if hasattr(msg, 'point'):
        return AltitudeRef.DATUM
    raise InputError('bad_altitude', f"altitude message {type(msg).__name__} is neither PointStamped nor Range")


def altitude_value(msg) -> tuple[float, AltitudeRef]:
    """(value, reference).  A non-finite value, or a range outside the sensor's limits, is refused."""
    ref = altitude_ref_of(msg)
    if ref is AltitudeRef.DATUM:
        z = float(msg.point.z)
        if not math.isfinite(z):
            raise InputError('bad_altitude', f"PointStamped altitude z = {z!r} is not finite")
        return z, ref
    r = float(msg.range)
    if not math.isfinite(r) or r < 0:
        raise InputError('bad_altitude', f"Range {r!r} is not a finite distance >= 0 (out of range?)")
    lo, hi = float(msg.min_range), float(msg.max_range)
    if (math.isfinite(lo) and r < lo) or (math.isfinite(hi) and hi > 0 and r > hi):
        raise InputError('bad_altitude', f"Range {r:.2f} m is outside [{lo}, {hi}] m")
    return r, ref


def altitude_fields(value: float, ref: AltitudeRef, variance: float = 0.0) -> dict:
    """PointStamped (z = value, x/y NaN) or Range (a downward range finder) fields, no header."""
    if AltitudeRef(ref) is AltitudeRef.DATUM:
        return {'point': {'x': math.nan, 'y': math.nan, 'z': float(value)}}
    return {'radiation_type': RANGE_INFRARED, 'field_of_view': RANGE_FOV_RAD, 'min_range': RANGE_MIN_M,
            'max_range': RANGE_MAX_M, 'range': float(value), 'variance': float(variance)}
