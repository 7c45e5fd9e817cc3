"""The bridge's MAVLink bytes, decoded by the MAVLink C library that the autopilots compile in.

ArduPilot and PX4 both parse MAVLink with the C headers that ``mavgen`` generates from the
message XML. This test generates them (pymavlink's own mavgen, from the common.xml pymavlink
ships; nothing is committed). It compiles a small decoder on ``mavlink_frame_char`` (what
``mavlink_parse_char`` wraps, so frames with a failed CRC can be counted) and the
``mavlink_msg_*_decode`` functions, and feeds it what the bridge's ``fields.send`` writes. The
CRC extra, the field order and the MAVLink 2 framing are then checked by the consumers' parser,
not by pymavlink reading its own output. Skips without a C compiler."""
from __future__ import annotations

import io
import math
import os
import shutil
import subprocess

import pytest

from anyvisloc_ros.core.vertical import MslModel
from anyvisloc_ros.fc import Fix, GpsInputOptions, Velocity, fix_to_global_position, fix_to_gps_input
from anyvisloc_ros.fc.link import mavutil            # MAVLink 2, as the bridge sets it

COV = (4.0, 1.0, 0.0, 1.0, 9.0, 0.0, 0.0, 0.0, 16.0)
DECODER = r'''
#include <stdio.h>
#include "common/mavlink.h"
int main(void) {
    mavlink_message_t msg; mavlink_status_t st; int c; unsigned bad_crc = 0;
    while ((c = getchar()) != EOF) {
        uint8_t r = mavlink_frame_char(MAVLINK_COMM_0, (uint8_t)c, &msg, &st);
        if (r == MAVLINK_FRAMING_BAD_CRC) bad_crc++;
        if (r != MAVLINK_FRAMING_OK) continue;
        if (msg.msgid == MAVLINK_MSG_ID_GLOBAL_POSITION_SENSOR) {
            mavlink_global_position_sensor_t p; mavlink_msg_global_position_sensor_decode(&msg, &p);
            printf("GLOBAL_POSITION_SENSOR v%d sys=%u target_system=%u target_component=%u id=%u time_usec=%llu "
                   "processing_time=%u source=%u flags=%u lat=%d lon=%d alt_ellipsoid=%.9g alt=%.9g eph=%.9g "
                   "epv=%.9g\n", msg.magic == MAVLINK_STX ? 2 : 1, msg.sysid, p.target_system, p.target_component,
                   p.id, (unsigned long long)p.time_usec, p.processing_time, p.source, p.flags, p.lat, p.lon,
                   p.alt_ellipsoid, p.alt, p.eph, p.epv);
        } else if (msg.msgid == MAVLINK_MSG_ID_GPS_INPUT) {
            mavlink_gps_input_t g; mavlink_msg_gps_input_decode(&msg, &g);
            printf("GPS_INPUT v%d sys=%u time_usec=%llu gps_id=%u ignore_flags=%u time_week_ms=%u time_week=%u "
                   "fix_type=%u lat=%d lon=%d alt=%.9g hdop=%.9g vdop=%.9g vn=%.9g ve=%.9g vd=%.9g "
                   "speed_accuracy=%.9g horiz_accuracy=%.9g vert_accuracy=%.9g satellites_visible=%u yaw=%u\n",
                   msg.magic == MAVLINK_STX ? 2 : 1, msg.sysid, (unsigned long long)g.time_usec, g.gps_id,
                   g.ignore_flags, g.time_week_ms, g.time_week, g.fix_type, g.lat, g.lon, g.alt, g.hdop, g.vdop,
                   g.vn, g.ve, g.vd, g.speed_accuracy, g.horiz_accuracy, g.vert_accuracy, g.satellites_visible,
                   g.yaw);
        } else {
            printf("OTHER %u\n", msg.msgid);
        }
    }
    printf("BAD_CRC %u\n", bad_crc);
    return 0;
}
'''


@pytest.fixture(scope='module')
def decoder(tmp_path_factory):
    cc = shutil.which(os.environ.get('CC', 'cc')) or shutil.which('gcc')
    if cc is None:
        pytest.skip('no C compiler (cc or gcc) to build the MAVLink C decoder')
    import pymavlink
    from pymavlink.generator import mavgen
    root = tmp_path_factory.mktemp('mavlink_c')
    xml = os.path.join(os.path.dirname(pymavlink.__file__), 'dialects', 'v20', 'common.xml')
    assert mavgen.mavgen(mavgen.Opts(output=str(root / 'include'), wire_protocol='2.0', language='C',
                                     validate=False), [xml])
    (root / 'decode.c').write_text(DECODER)
    subprocess.run([cc, '-O1', '-w', '-I', str(root / 'include'), '-o', str(root / 'decode'), str(root / 'decode.c')],
                   check=True, capture_output=True)
    return root / 'decode'


def _wire(fields_list) -> bytes:
    """The bytes the bridge writes: each fields' own ``send`` on a pymavlink MAVLink object."""
    buf = io.BytesIO()
    mav = mavutil.mavlink.MAVLink(buf, srcSystem=1, srcComponent=191)
    for f in fields_list:
        f.send(mav)
    return buf.getvalue()


def _decode(decoder, data: bytes) -> tuple[list[dict], int]:
    out = subprocess.run([str(decoder)], input=data, capture_output=True, check=True).stdout.decode()
    msgs, dropped = [], -1
    for line in out.splitlines():
        kind, *rest = line.split()
        if kind == 'BAD_CRC':
            dropped = int(rest[0])
            continue
        msgs.append({'type': kind, **{k: float(v) for k, v in (kv.split('=') for kv in rest if '=' in kv)},
                     'wire': rest[0] if rest else ''})
    return msgs, dropped


def test_both_messages_decode_in_the_autopilots_c_library(decoder):
    msl = MslModel(None, 47.0)
    fix = Fix(stamp_s=1700000000.25, ok=True, latitude=47.6071234567, longitude=-122.1423456789, altitude=612.5,
              covariance_enu=COV)
    sent = [fix_to_global_position(fix, 7, msl, 1700000000.43, target_system=1),
            fix_to_gps_input(fix, GpsInputOptions(satellites_visible=12), msl, Velocity(1.5, -2.0, 0.25, 0.3)),
            fix_to_gps_input(Fix(stamp_s=1700000001.0, ok=False), GpsInputOptions(), msl)]
    got, dropped = _decode(decoder, _wire(sent))
    assert dropped == 0 and [m['type'] for m in got] == ['GLOBAL_POSITION_SENSOR', 'GPS_INPUT', 'GPS_INPUT']
    assert all(m['wire'] == 'v2' and m['sys'] == 1 for m in got)     # MAVLink 2 frames, CRC accepted
    for m, f in zip(got, sent):
        for name, value in vars(f).items():
            assert m[name] == pytest.approx(value, rel=1e-6, abs=1e-6), (m['type'], name)
    gps = got[0]
    assert gps['lat'] == 476071235 and gps['lon'] == -1221423457 and gps['alt'] == pytest.approx(565.5)
    assert got[2]['fix_type'] == 0 and got[2]['lat'] == 0


def test_a_corrupted_frame_is_dropped_not_misread(decoder):
    """One flipped payload byte fails the CRC in the C parser: the autopilot drops that frame
    and reads the next one whole."""
    msl = MslModel(None, 47.0)
    fix = Fix(stamp_s=1700000000.0, ok=True, latitude=10.0, longitude=20.0, altitude=30.0, covariance_enu=COV)
    one = _wire([fix_to_global_position(fix, 1, msl, 1700000000.0)])
    bad = bytearray(one)
    bad[12] ^= 0x40                                         # inside the payload
    got, dropped = _decode(decoder, bytes(bad) + one)
    assert dropped == 1 and len(got) == 1 and got[0]['lat'] == 100000000
    assert not math.isnan(got[0]['eph'])
