"""The ground station's MAVLink link to the autopilot (pymavlink): every message kept with its
arrival time, parameters set and confirmed, commands acknowledged, modes, arming and the mission
upload (the MAVLink mission protocol, MISSION_ITEM_INT).

It is not the bridge's link (:mod:`anyvisloc_ros.fc.link`): that one is the drone's companion
computer; this one is the operator's, and the flight's recorder.
"""
from __future__ import annotations

import math
import struct
import threading
import time
from collections import deque
from dataclasses import dataclass

__all__ = ['GroundLink', 'MissionItem', 'LinkError']

#: Messages kept, newest last (a 30-minute flight at the requested rates stays well under it).
MAX_MESSAGES = 400_000


class LinkError(RuntimeError):
    """The autopilot did not do what was asked; the message says what."""


@dataclass(frozen=True)
class MissionItem:
    command: int            # MAV_CMD_*
    lat: float = 0.0        # degrees
    lon: float = 0.0
    alt: float = 0.0        # metres above home (MAV_FRAME_GLOBAL_RELATIVE_ALT_INT)
    params: tuple = (0.0, 0.0, 0.0, 0.0)


class GroundLink:
    """A pymavlink connection read on a thread.  ``msgs`` holds ``(wall time, message)``."""

    def __init__(self, url: str, source_system: int = 250, source_component: int = 190):
        from pymavlink import mavutil
        self.mavutil = mavutil
        self.conn = mavutil.mavlink_connection(url, source_system=source_system, source_component=source_component)
        self.lock = threading.Lock()
        self.msgs: deque = deque(maxlen=MAX_MESSAGES)
        self._listeners: list = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name='ground-link', daemon=True)
        self._thread.start()
        self._last_hb = 0.0

    def _run(self):
        while not self._stop.is_set():
            try:
                m = self.conn.recv_match(blocking=True, timeout=0.1)
            except (OSError, struct.error, ValueError):
                continue
            now = time.monotonic()
            if now - self._last_hb > 1.0:       # a GCS heartbeat: the autopilot's GCS failsafe sees us
                self._last_hb = now
                self.conn.mav.heartbeat_send(self.mavutil.mavlink.MAV_TYPE_GCS,
                                             self.mavutil.mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
            if m is None or m.get_type() == 'BAD_DATA':
                continue
            with self.lock:
                self.msgs.append((now, m))
            for fn in list(self._listeners):
                fn(m)

    def listen(self, fn):
        """Call ``fn(message)`` on the reader thread for every message."""
        self._listeners.append(fn)

    def close(self):
        self._stop.set()
        self._thread.join(2)
        self.conn.close()

    # -- reading ---------------------------------------------------------------------------------
    def of(self, kind: str, since: float = -math.inf) -> list:
        with self.lock:
            return [m for t, m in self.msgs if t >= since and m.get_type() == kind]

    def timed(self, kind: str) -> list[tuple[float, object]]:
        with self.lock:
            return [(t, m) for t, m in self.msgs if m.get_type() == kind]

    def texts(self, since: float = -math.inf) -> list[str]:
        return [m.text for m in self.of('STATUSTEXT', since)]

    def wait(self, pred, timeout: float, what: str, poll: float = 0.1):
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            v = pred()
            if v:
                return v
            time.sleep(poll)
        raise LinkError(f"timed out after {timeout:.0f} s waiting for {what}")

    def wait_heartbeat(self, timeout: float = 90.0, since: float = -math.inf):
        hb = self.wait(lambda: [m for m in self.of('HEARTBEAT', since)
                                if m.autopilot != self.mavutil.mavlink.MAV_AUTOPILOT_INVALID], timeout,
                       'a heartbeat from the autopilot')
        self.conn.target_system, self.conn.target_component = hb[-1].get_srcSystem(), hb[-1].get_srcComponent()
        return hb[-1]

    # -- doing -----------------------------------------------------------------------------------
    def set_param(self, name: str, value: float, int32: bool = False, timeout: float = 10.0):
        """PARAM_SET until the autopilot echoes the value.  ``int32``: PX4 wants an INT32's bytes in
        the float field."""
        mav = self.mavutil.mavlink
        ptype = mav.MAV_PARAM_TYPE_INT32 if int32 else mav.MAV_PARAM_TYPE_REAL32
        wire = struct.unpack('<f', struct.pack('<i', int(value)))[0] if int32 else float(value)
        t0 = time.monotonic()
        end = t0 + timeout
        while time.monotonic() < end:
            self.conn.mav.param_set_send(self.conn.target_system, self.conn.target_component, name.encode(), wire,
                                         ptype)
            time.sleep(0.3)
            for m in self.of('PARAM_VALUE', t0):
                if m.param_id == name and (m.param_value == wire or math.isclose(m.param_value, float(value),
                                                                                 abs_tol=1e-4)):
                    return
        raise LinkError(f"the autopilot did not take {name} = {value}")

    def command(self, cmd: int, *params: float, timeout: float = 10.0, accept=(0,)) -> int:
        """COMMAND_LONG until its COMMAND_ACK; raises unless the result is in ``accept``."""
        p = list(params) + [0.0] * (7 - len(params))
        t0 = time.monotonic()
        end = t0 + timeout
        tries = 0
        while time.monotonic() < end:
            self.conn.mav.command_long_send(self.conn.target_system, self.conn.target_component, cmd, tries, *p)
            tries += 1
            try:
                ack = self.wait(lambda: [m for m in self.of('COMMAND_ACK', t0) if m.command == cmd], 2.0,
                                f"COMMAND_ACK {cmd}")
            except LinkError:
                continue
            result = int(ack[-1].result)
            if result not in accept:
                raise LinkError(f"command {cmd} refused (MAV_RESULT {result}); last texts: {self.texts(t0)[-5:]}")
            return result
        raise LinkError(f"no COMMAND_ACK for command {cmd}")

    def stream(self, msg_id: int, rate_hz: float):
        # A stream the autopilot does not have (PX4: GPS2_RAW, EKF_STATUS_REPORT) is not an error.
        self.command(self.mavutil.mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, 1e6 / rate_hz, accept=(0, 2, 3, 4))

    def set_mode(self, name: str, timeout: float = 15.0):
        mode_id = self.conn.mode_mapping()[name]
        t0 = time.monotonic()
        self.conn.set_mode(mode_id)
        self.wait(lambda: [m for m in self.of('HEARTBEAT', t0) if m.custom_mode == mode_id
                           and m.autopilot != self.mavutil.mavlink.MAV_AUTOPILOT_INVALID], timeout, f"mode {name}")

    def arm(self, timeout: float = 60.0):
        mav = self.mavutil.mavlink
        end = time.monotonic() + timeout
        last = ''
        while time.monotonic() < end:
            t0 = time.monotonic()
            try:
                self.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1)
                return
            except LinkError as e:
                last = f"{e}; {self.texts(t0)[-3:]}"
                time.sleep(2.0)
        raise LinkError(f"the vehicle would not arm: {last}")

    def upload_mission(self, items: list[MissionItem], timeout: float = 60.0):
        """The mission protocol: MISSION_COUNT, each MISSION_REQUEST(_INT) answered, MISSION_ACK.
        Tried again while the autopilot says it has no room yet (ArduPilot, just after a reboot:
        "Only 0 items are supported")."""
        end = time.monotonic() + timeout
        while True:
            try:
                return self._upload_once(items, min(30.0, max(1.0, end - time.monotonic())))
            except LinkError as e:
                if 'NO_SPACE' not in str(e) or time.monotonic() > end:
                    raise
                time.sleep(2.0)

    def _upload_once(self, items: list[MissionItem], timeout: float):
        mav = self.mavutil.mavlink
        t0 = time.monotonic()
        self.conn.mav.mission_count_send(self.conn.target_system, self.conn.target_component, len(items),
                                         mav.MAV_MISSION_TYPE_MISSION)
        handled, sent = 0, set()
        end = t0 + timeout
        while time.monotonic() < end:
            acks = self.of('MISSION_ACK', t0)
            if acks:
                if acks[-1].type != mav.MAV_MISSION_ACCEPTED:
                    name = mav.enums['MAV_MISSION_RESULT'][acks[-1].type].name
                    raise LinkError(f"mission refused ({name})")
                return
            with self.lock:
                reqs = [m for t, m in self.msgs if t >= t0 and m.get_type() in ('MISSION_REQUEST_INT',
                                                                                 'MISSION_REQUEST')]
            for r in reqs[handled:]:           # each request answered once, a repeated one again
                it = items[r.seq]
                self.conn.mav.mission_item_int_send(
                    self.conn.target_system, self.conn.target_component, r.seq,
                    mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, it.command, 0, 1, *it.params,
                    int(round(it.lat * 1e7)), int(round(it.lon * 1e7)), float(it.alt), mav.MAV_MISSION_TYPE_MISSION)
                sent.add(r.seq)
            handled = len(reqs)
            time.sleep(0.05)
        raise LinkError(f"mission upload timed out ({len(sent)} of {len(items)} items asked for)")
