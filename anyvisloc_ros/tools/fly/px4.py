"""PX4 SITL with its SIH simulator and EKF2 for a closed-loop flight (its README in
``../shared/tools/px4-sitl``).

Links: PX4 sends its onboard link to 14540, where the bridge listens, and its GCS link to 14550,
where the ground station listens.  GNSS: the bridge's GLOBAL_POSITION_SENSOR is EKF2's auxiliary
global position (``EKF2_AGP0_ID`` 1 = the message's ``id``, ``EKF2_AGP0_CTRL`` 1), fused beside the
simulated GNSS from take-off; ``SIM_GPS_USED`` 0 then takes the GNSS away (MAV_CMD_INJECT_FAILURE
does nothing under SIH).  The truth is SIH's HIL_STATE_QUATERNION, asked on the GCS link.

The package's ``bin/`` holds the shell clients as links to ``px4``; a copy that lost them (a
read-only share does) is copied to the work folder and the links made again.
"""
from __future__ import annotations

import os
import shutil
import subprocess
from dataclasses import dataclass
from pathlib import Path

from anyvisloc_ros.tools.fly.link import GroundLink, MissionItem

__all__ = ['PX4_BRIDGE_URL', 'Px4Sitl']

PX4_BRIDGE_URL = 'udpin:0.0.0.0:14540'
_GROUND_URL = 'udpin:0.0.0.0:14550'


def _runnable_copy(pkg: Path, work: Path) -> Path:
    """``pkg`` itself when its bin/ links are links, else a copy with them made again."""
    probe = pkg / 'bin' / 'px4-param'
    if probe.is_symlink() and os.access(probe, os.X_OK):
        return pkg
    dst = work / 'px4-sitl'
    if not (dst / 'bin' / 'px4').is_file():
        shutil.copytree(pkg, dst, symlinks=True, dirs_exist_ok=True)
        for f in (dst / 'bin').iterdir():
            if f.name.startswith('px4-') and f.name != 'px4-alias.sh':
                f.unlink()
                f.symlink_to('px4')
        for f in dst.rglob('*'):
            if f.is_file() and not f.is_symlink():
                f.chmod(f.stat().st_mode | 0o200)
    return dst


@dataclass
class Px4Sitl:
    package: Path
    workdir: Path
    home: tuple[float, float, float, float]
    speedup: float = 1.0
    fix_delay_ms: int = 0
    proc: subprocess.Popen | None = None

    @classmethod
    def from_folder(cls, folder: Path, workdir: Path, home, speedup: float, fix_delay_ms: int = 0) -> Px4Sitl:
        folder = Path(folder).resolve()
        if not (folder / 'bin' / 'px4').is_file() or not (folder / 'etc').is_dir():
            raise FileNotFoundError(f"{folder} has no bin/px4 and etc/ (the PX4 SITL folder, e.g. "
                                    "../shared/tools/px4-sitl)")
        return cls(folder, Path(workdir), tuple(home), float(speedup), int(fix_delay_ms))

    @property
    def ground_url(self) -> str:
        return _GROUND_URL

    def start(self):
        self.workdir.mkdir(parents=True, exist_ok=True)
        pkg = _runnable_copy(self.package, self.workdir)
        lat, lon, alt, _ = self.home
        env = dict(os.environ, PX4_SYS_AUTOSTART='10040', PX4_SIM_MODEL='sihsim_quadx', PX4_HOME_LAT=f'{lat:.8f}',
                   PX4_HOME_LON=f'{lon:.8f}', PX4_HOME_ALT=f'{alt:.2f}', PX4_PARAM_EKF2_AGP0_ID='1',
                   PX4_PARAM_EKF2_AGP0_CTRL='1', PX4_PARAM_EKF2_AGP0_DELAY=str(self.fix_delay_ms),
                   PX4_PARAM_COM_RC_IN_MODE='4', PX4_PARAM_NAV_DLL_ACT='0',
                   PX4_PARAM_COM_DL_LOSS_T='30')
        if self.speedup != 1.0:
            env['PX4_SIM_SPEED_FACTOR'] = f'{self.speedup:g}'
        self._bin = pkg / 'bin'
        self.proc = subprocess.Popen([str(pkg / 'bin' / 'px4'), '-d', str(pkg / 'etc')], cwd=str(self.workdir),
                                     env=env, stdout=open(self.workdir / 'px4.log', 'w'), stderr=subprocess.STDOUT)

    def configure(self, link: GroundLink):
        link.wait_heartbeat()

    name = 'px4'
    truth_message = 'HIL_STATE_QUATERNION'

    def bridge_params(self) -> dict:
        # A NO_FIX is never sent to PX4 (it reads no health flag); EKF2 drops the source after 5 s.
        return {'connection': PX4_BRIDGE_URL, 'message': 'global_position_sensor', 'sensor_id': 1}

    def mission(self, takeoff: MissionItem, items: list[MissionItem]) -> list[MissionItem]:
        return [takeoff, *items]                        # PX4's item 0 is a mission item

    def ready(self, link: GroundLink) -> bool:
        return bool(link.of('HOME_POSITION')) and any(m.lat != 0 for m in link.of('GLOBAL_POSITION_INT')[-3:])

    def start_mission(self, link: GroundLink):
        mav = link.mavutil.mavlink
        # PX4's custom mode: main 4 (AUTO), sub 4 (MISSION); arming then starts the mission.
        link.command(mav.MAV_CMD_DO_SET_MODE, mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4, 4)
        link.arm()

    def lose_gnss(self, link: GroundLink):
        link.set_param('SIM_GPS_USED', 0, int32=True)

    def shell(self, *args: str, timeout: float = 10.0) -> str:
        """A PX4 shell client (``px4-listener``, ``px4-param`` ...); '' when it fails."""
        try:
            r = subprocess.run([str(self._bin / f'px4-{args[0]}'), *args[1:]], capture_output=True, text=True,
                               timeout=timeout, cwd=str(self.workdir))
            return r.stdout
        except (OSError, subprocess.TimeoutExpired):
            return ''

    def stop(self):
        if self.proc is not None and self.proc.poll() is None:
            self.shell('shutdown')
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()

    def logs(self) -> list[Path]:
        return sorted(self.workdir.glob('log/**/*.ulg')) + [self.workdir / 'px4.log']
