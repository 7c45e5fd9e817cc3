"""Fuzzed fixes into both bridge messages (fc/gps_input.py, fc/global_position.py): whatever the
NavSatFix carries, a message is either refused with GpsInputError or has finite, in-range fields,
and a NO_FIX never becomes a 3D fix (GPS_INPUT fix_type 0, GLOBAL_POSITION_SENSOR not sent).
Every message that comes out also packs with pymavlink (a NaN or an overflowing field would not)."""
from __future__ import annotations

import math

from hypothesis import given, settings
from hypothesis import strategies as st

from anyvisloc_ros.core.vertical import MslModel
from anyvisloc_ros.fc import Fix, GpsInputError, GpsInputOptions, fix_to_global_position, fix_to_gps_input
from fc_helpers import decoded
from fuzz_helpers import any_floats

MSL = MslModel(None, 47.0)
fixes = st.builds(Fix, stamp_s=st.one_of(st.floats(1e9, 4e9), any_floats), ok=st.booleans(),
                  latitude=any_floats, longitude=any_floats, altitude=any_floats,
                  covariance_enu=st.one_of(st.lists(any_floats, min_size=9, max_size=9).map(tuple),
                                           st.lists(any_floats, max_size=12).map(tuple)))


def _finite(fields) -> bool:
    return all(math.isfinite(v) for v in vars(fields).values() if isinstance(v, (int, float)))


@settings(max_examples=300, deadline=None)
@given(fixes, st.sampled_from(['send', 'skip']))
def test_gps_input_is_refused_or_sound(fix, no_fix):
    try:
        f = fix_to_gps_input(fix, GpsInputOptions(no_fix=no_fix), MSL)
    except GpsInputError:
        return
    if f is None:
        assert not fix.ok and no_fix == 'skip'
        return
    assert (f.fix_type == 3) == fix.ok and f.is_fix == fix.ok
    assert _finite(f) and -900_000_000 <= f.lat <= 900_000_000 and -1_800_000_000 <= f.lon <= 1_800_000_000
    if fix.ok:
        assert f.horiz_accuracy > 0 and f.vert_accuracy > 0
    assert decoded(f, 'gps_input').fix_type == f.fix_type


@settings(max_examples=300, deadline=None)
@given(fixes, st.floats(1e9, 4e9))
def test_global_position_sensor_is_refused_absent_or_sound(fix, now_s):
    try:
        f = fix_to_global_position(fix, 1, MSL, now_s)
    except GpsInputError:
        assert fix.ok
        return
    if f is None:
        assert not fix.ok
        return
    assert fix.ok and _finite(f) and f.flags == 0
    assert abs(f.lat) <= 900_000_000 and abs(f.lon) <= 1_800_000_000 and f.eph > 0 and f.epv > 0
    assert decoded(f, 'global_position_sensor').lat == f.lat
