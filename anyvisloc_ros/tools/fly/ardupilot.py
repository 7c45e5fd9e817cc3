"""ArduCopter SITL for a closed-loop flight (its README in ``../shared/tools/ardupilot-sitl``).

Links: SERIAL0 goes to the bridge (``udpin:127.0.0.1:14550``, the drone's companion computer),
SERIAL1 to the ground station (:class:`~.link.GroundLink` on ``udpin:127.0.0.1:14560``).

GNSS: this firmware (4.7-dev) has a second GPS whose ``GPS2_TYPE`` 14 is MAVLink's GPS_INPUT, and
``GPS_AUTO_SWITCH`` 1 makes the better-fixed receiver the primary one.  The vehicle takes off on
the simulator's GPS 1 with the bridge's fixes on GPS 2 (``gps_id`` 1); ``SIM_GPS1_ENABLE`` 0 then
takes the simulated GPS away, and EKF3 goes on with GPS 2 alone.  GPS 2 has no fix on the ground
(the camera sees no map from there), so the GPS-lock arming check is off; the EKF's position
check, which AUTO needs, is not.
"""
from __future__ import annotations

import subprocess
import time
from dataclasses import dataclass
from pathlib import Path

from anyvisloc_ros.tools.fly.link import GroundLink, MissionItem

__all__ = ['ARDUPILOT_BRIDGE_URL', 'ArduPilotSitl', 'SETUP_PARAMS']

#: Where the bridge listens (the autopilot's SERIAL0 sends there).
ARDUPILOT_BRIDGE_URL = 'udpin:127.0.0.1:14550'
_GROUND_PORT = 14560

#: Set before the reboot that makes GPS 2 a MAVLink GPS.
SETUP_PARAMS = {
    'GPS2_TYPE': 14,            # MAV: GPS_INPUT from the bridge
    'GPS_AUTO_SWITCH': 1,       # the receiver with the better fix is the primary
    'SIM_GPS2_ENABLE': 0,       # no second simulated receiver: GPS 2 is ours
    'LOG_DISARMED': 0,
    # Every arming check but the GPS lock's (bit 8 of 1..2^20): GPS 2 is the camera, which has no
    # fix on the ground ("Arm: GPS 2: Bad fix").  The EKF's position check that AUTO needs stays.
    'ARMING_CHECK': (2 ** 21 - 2) - 8,
    'WPNAV_SPEED': 800,         # cm/s: 8 m/s over the survey
    'RTL_ALT': 0,               # return at the current altitude
    # EKF3 source set 2, taken when the GNSS goes: position from the GPS (then GPS 2, ours), no GPS
    # velocity.  GPS_INPUT carries none (the localizer has no velocity to give), and AP_GPS_MAV
    # then keeps the velocity it last had, zero: fused, it made "GPS Glitch" and an EKF failsafe.
    'EK3_SRC2_POSXY': 3, 'EK3_SRC2_VELXY': 0, 'EK3_SRC2_POSZ': 1, 'EK3_SRC2_VELZ': 0, 'EK3_SRC2_YAW': 1,
    # The landing's last metres are flown without fixes: below about 12 m a 0.25 m/px map gives
    # the camera no texture.  Landing at 0.5 m/s from 10 m, EKF3 dead-reckoned 30 s, declared an
    # EKF variance failsafe 7 s after the last fix, and the vehicle touched down 11 m off.  So
    # the descent is fast to 3 m and firm below it: about 6 s without fixes.
    'LAND_SPEED_HIGH': 300,     # cm/s above LAND_ALT_LOW
    'LAND_ALT_LOW': 300,        # cm
    'LAND_SPEED': 150,          # cm/s below it
}
#: MAV_CMD_SET_EKF_SOURCE_SET (ArduPilot's dialect).
_SET_EKF_SOURCE_SET = 42007


@dataclass
class ArduPilotSitl:
    binary: Path
    defaults: Path
    workdir: Path
    home: tuple[float, float, float, float]     # lat, lon, alt MSL, heading (deg)
    speedup: float = 1.0
    fix_delay_ms: int = 0
    proc: subprocess.Popen | None = None

    @classmethod
    def from_folder(cls, folder: Path, workdir: Path, home, speedup: float, fix_delay_ms: int = 0) -> ArduPilotSitl:
        folder = Path(folder)
        binary, defaults = folder / 'arducopter', folder / 'copter.parm'
        if not binary.is_file() or not defaults.is_file():
            raise FileNotFoundError(f"{folder} has no arducopter and copter.parm (the ArduPilot SITL folder, e.g. "
                                    "../shared/tools/ardupilot-sitl)")
        return cls(binary, defaults, Path(workdir), tuple(home), float(speedup), int(fix_delay_ms))

    @property
    def ground_url(self) -> str:
        return f'udpin:127.0.0.1:{_GROUND_PORT}'

    def start(self):
        lat, lon, alt, hdg = self.home
        self.workdir.mkdir(parents=True, exist_ok=True)
        self.proc = subprocess.Popen(
            [str(self.binary), '-w', '--model', '+', '--speedup', f'{self.speedup:g}', '--defaults', str(self.defaults),
             '-I0', '--home', f'{lat:.8f},{lon:.8f},{alt:.2f},{hdg:.1f}',
             '--serial0', 'udpclient:127.0.0.1:14550', '--serial1', f'udpclient:127.0.0.1:{_GROUND_PORT}'],
            cwd=str(self.workdir), stdout=open(self.workdir / 'sitl.log', 'w'), stderr=subprocess.STDOUT)

    def configure(self, link: GroundLink):
        """The GPS set-up, then a reboot so that GPS 2's type takes effect."""
        link.wait_heartbeat()
        # GPS2_DELAY_MS: the fixes' age when they arrive (image -> fix), in simulated ms.
        for name, value in {**SETUP_PARAMS, 'GPS2_DELAY_MS': self.fix_delay_ms}.items():
            link.set_param(name, value)
        t0 = time.monotonic()
        mav = link.mavutil.mavlink
        link.conn.mav.command_long_send(link.conn.target_system, link.conn.target_component,
                                        mav.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, 0, 1, 0, 0, 0, 0, 0, 0)
        time.sleep(3.0)
        link.wait_heartbeat(since=t0 + 2.0)

    name = 'ardupilot'
    truth_message = 'SIM_STATE'

    def bridge_params(self) -> dict:
        # GPS 2 (gps_id 1); a NO_FIX is sent as fix_type 0, so the GPS says at once it has none.
        return {'connection': ARDUPILOT_BRIDGE_URL, 'message': 'gps_input', 'gps_id': 1, 'no_fix': 'send',
                'satellites_visible': 10}

    def mission(self, takeoff: MissionItem, items: list[MissionItem]) -> list[MissionItem]:
        return [MissionItem(16, takeoff.lat, takeoff.lon, 0.0), takeoff, *items]   # item 0 is home

    def ready(self, link: GroundLink) -> bool:
        return any('is using GPS' in t for t in link.texts())

    def start_mission(self, link: GroundLink):
        mav = link.mavutil.mavlink
        link.set_mode('GUIDED')
        link.arm()
        link.set_mode('AUTO')
        link.command(mav.MAV_CMD_MISSION_START, 0, 0)

    def lose_gnss(self, link: GroundLink):
        # The source set first, so that no GPS 2 velocity is ever fused once GPS 2 is the primary.
        link.command(_SET_EKF_SOURCE_SET, 2)
        link.set_param('SIM_GPS1_ENABLE', 0)

    def stop(self):
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()

    def logs(self) -> list[Path]:
        """The dataflash logs it wrote (what an autopilot engineer opens first)."""
        return sorted((self.workdir / 'logs').glob('*.BIN'))
