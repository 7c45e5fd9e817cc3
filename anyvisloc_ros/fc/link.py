"""The MAVLink connection of the bridge: pymavlink underneath, kept alive whatever arrives.

One reader thread owns the connection.  It sends our HEARTBEAT (an onboard computer), reads
messages, counts garbage (pymavlink's ``BAD_DATA``) instead of failing on it, declares the link
lost when the autopilot's heartbeat stops, and reopens the connection after an I/O error (a
serial adapter unplugged, a socket closed).  On every new autopilot heartbeat after a loss it
asks again for the telemetry streams, since a rebooted autopilot forgets them.  Each state
change is one log line; nothing here raises into the caller.
"""
from __future__ import annotations

import os
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

# MAVLink 2: GPS_INPUT's yaw is a v2 extension, and GLOBAL_POSITION_SENSOR (id 296) exists only in
# v2.  pymavlink picks the wire version from this variable when it loads a dialect (its documented switch).
os.environ.setdefault('MAVLINK20', '1')
from pymavlink import mavutil  # noqa: E402

from anyvisloc_ros.fc.global_position import GlobalPositionFields  # noqa: E402
from anyvisloc_ros.fc.gps_input import GpsInputFields  # noqa: E402

if mavutil.mavlink.WIRE_PROTOCOL_VERSION != '2.0':   # mavutil was imported before us without it
    mavutil.set_dialect('ardupilotmega')
mavlink = mavutil.mavlink

LINK_STATES = ('closed', 'waiting', 'ok', 'lost')


@dataclass
class LinkStatus:
    state: str = 'closed'            # one of LINK_STATES
    url: str = ''
    autopilot_system: int = 0
    heartbeat_age_s: float = float('inf')
    messages: int = 0
    bad_data: int = 0
    sent: int = 0
    reconnects: int = 0
    last_error: str = ''


@dataclass(frozen=True)
class LinkOptions:
    source_system: int = 1
    source_component: int = mavlink.MAV_COMP_ID_ONBOARD_COMPUTER
    heartbeat_period_s: float = 1.0
    link_timeout_s: float = 3.0
    reconnect_period_s: float = 2.0
    stream_rate_hz: float = 0.0      # > 0: ask for ATTITUDE and GLOBAL_POSITION_INT at this rate
    odometry_rate_hz: float = 0.0    # > 0: ask for ODOMETRY (the EKF's attitude variances) at this rate
    baud: int = 921600               # serial devices without ",BAUD" in the URL


class MavLink:
    """``on_message(msg)`` is called on the reader thread for every decoded message but our own
    and the heartbeats; ``log(level, text)`` gets one line per state change ('info'/'warn'/'error')."""

    def __init__(self, url: str, on_message: Callable, log: Callable[[str, str], None],
                 options: LinkOptions = LinkOptions()):
        self.url, self.opts, self._on_message, self._log_fn = url, options, on_message, log
        self._conn = None
        self._write_lock = threading.Lock()
        self._status = LinkStatus(url=url)
        self._last_hb = None
        self._last_sent_hb = 0.0
        self._last_bad_log = -1e9
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name='mavlink-link', daemon=True)

    def _log(self, level: str, text: str) -> None:
        # The reader thread is the bridge: a logger that raises must not end it.
        try:
            self._log_fn(level, text)
        except Exception:  # noqa: BLE001
            pass

    # -- public ----------------------------------------------------------------------------------
    def start(self) -> None:
        self._thread.start()

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=3.0)
        self._drop('closed')

    def status(self) -> LinkStatus:
        s = LinkStatus(**vars(self._status))
        if self._last_hb is not None:
            s.heartbeat_age_s = time.monotonic() - self._last_hb
        return s

    def send(self, fields: GpsInputFields | GlobalPositionFields) -> bool:
        """Send one message (its fields' own ``send``); False (and no exception) when there is no
        connection."""
        return self._write(lambda mav: fields.send(mav))

    # -- internals ----------------------------------------------------------------------------
    def _write(self, fn) -> bool:
        with self._write_lock:
            conn = self._conn
            if conn is None:
                return False
            try:
                fn(conn.mav)
            except OSError as e:
                self._status.last_error = f"write failed: {e}"
                return False
            self._status.sent += 1
            return True

    def _open(self) -> bool:
        try:
            conn = mavutil.mavlink_connection(self.url, baud=self.opts.baud, source_system=self.opts.source_system,
                                              source_component=self.opts.source_component, robust_parsing=True,
                                              autoreconnect=True)
        except Exception as e:  # noqa: BLE001 - pymavlink raises OSError, SerialException, ValueError
            self._status.last_error = f"cannot open {self.url}: {e}"
            self._log('error', f"MAVLink {self._status.last_error}; retrying every {self.opts.reconnect_period_s} s")
            return False
        with self._write_lock:
            self._conn = conn
        self._status.state = 'waiting'
        self._log('info', f"MAVLink {self.url} open; waiting for an autopilot heartbeat")
        return True

    def _drop(self, state: str) -> None:
        with self._write_lock:
            conn, self._conn = self._conn, None
        if conn is not None:
            try:
                conn.close()
            except OSError:
                pass
        self._status.state = state

    def _request_streams(self, target: int, autopilot: int) -> None:
        streams = []
        if self.opts.stream_rate_hz > 0:
            streams += [(m, self.opts.stream_rate_hz) for m in (mavlink.MAVLINK_MSG_ID_ATTITUDE,
                                                              mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT)]
        if self.opts.odometry_rate_hz > 0 and autopilot == mavlink.MAV_AUTOPILOT_PX4:
            # Only PX4 streams it.  ArduPilot denies it, then says "No ap_message for mavlink id
            # (331)" in a STATUSTEXT every second for the rest of the flight.
            # A slow stream: the variances change slowly, and ODOMETRY is 230 bytes on a radio link.
            streams.append((mavlink.MAVLINK_MSG_ID_ODOMETRY, self.opts.odometry_rate_hz))
        for msg_id, rate_hz in streams:
            self._write(lambda mav, m=msg_id, us=1e6 / rate_hz: mav.command_long_send(
                target, 0, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0, m, us, 0, 0, 0, 0, 0))

    def _heartbeat_due(self, now: float) -> None:
        if now - self._last_sent_hb >= self.opts.heartbeat_period_s:
            self._last_sent_hb = now
            self._write(lambda mav: mav.heartbeat_send(mavlink.MAV_TYPE_ONBOARD_CONTROLLER,
                                                       mavlink.MAV_AUTOPILOT_INVALID, 0, 0, mavlink.MAV_STATE_ACTIVE))

    def _on_heartbeat(self, msg, now: float) -> None:
        if msg.autopilot == mavlink.MAV_AUTOPILOT_INVALID:
            return   # a GCS or another companion, not the autopilot
        was = self._status.state
        self._last_hb = now
        self._status.autopilot_system = msg.get_srcSystem()
        if was != 'ok':
            self._status.state = 'ok'
            found = was == 'waiting'
            self._log('info' if found else 'warn',
                      f"MAVLink autopilot {msg.get_srcSystem()} {'found' if found else 'back'} on {self.url}")
            self._request_streams(msg.get_srcSystem(), msg.autopilot)

    def _read_one(self, now: float) -> None:
        msg = self._conn.recv_match(blocking=True, timeout=0.1)
        if msg is None:
            return
        kind = msg.get_type()
        if kind == 'BAD_DATA':
            self._status.bad_data += 1
            if now - self._last_bad_log >= 5.0:
                self._last_bad_log = now
                self._log('warn', f"MAVLink garbage on {self.url} ({self._status.bad_data} bad packets so far); "
                                  "skipped")
            return
        self._status.messages += 1
        if kind == 'HEARTBEAT':
            self._on_heartbeat(msg, now)
        else:
            self._on_message(msg)

    def _run(self) -> None:
        while not self._stop.is_set():
            now = time.monotonic()
            if self._conn is None:
                if not self._open():
                    self._stop.wait(self.opts.reconnect_period_s)
                    continue
            self._heartbeat_due(now)
            try:
                self._read_one(now)
            except Exception as e:  # noqa: BLE001 - an I/O error of any transport: reopen, never die
                self._status.last_error = f"{type(e).__name__}: {e}"
                self._status.reconnects += 1
                self._log('error', f"MAVLink {self.url}: {self._status.last_error}; reconnecting")
                self._drop('lost')
                self._stop.wait(self.opts.reconnect_period_s)
                continue
            if self._status.state == 'ok' and now - self._last_hb > self.opts.link_timeout_s:
                self._status.state = 'lost'
                self._log('warn', f"MAVLink autopilot heartbeat lost on {self.url} for {now - self._last_hb:.1f} s")
