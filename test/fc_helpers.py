"""Shared by the bridge's end-to-end tests (not a test module): node processes given their
parameters, a pymavlink receiver thread, the nadir camera mount, and a scene declaring its
vertical datum; ``ros_env`` and ``wait_for`` come from ros_helpers."""
from __future__ import annotations

import json
import math
import socket
import sys
import threading
import time
from pathlib import Path

import numpy as np
import ros_helpers
from ros_helpers import ros_env, wait_for

from anyvisloc_ros import interfaces as itf
from anyvisloc_ros.core.vertical import find_grid

__all__ = ['FALLBACK_N', 'NADIR_MOUNT_RPY_DEG', 'MavReceiver', 'NodeProc', 'camera_to_attitude', 'chi2_2dof',
           'declare_vertical_datum', 'decoded', 'free_udp_port', 'horizontal_error_m', 'ros_env', 'sitl_skip_reason',
           'wait_for']

#: A camera looking straight down from a level body, image top towards the nose.
NADIR_MOUNT_RPY_DEG = (180.0, 0.0, -90.0)
#: Geoid height given to the scene when no EGM96 grid is installed.
FALLBACK_N = 45.0
_NED_FRD = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])


def declare_vertical_datum(scene: Path) -> dict:
    """Make the scene's reference JSON declare EGM96 heights (or a fixed N without the grid)."""
    ref = next(scene.glob('*_reference.json'))
    data = json.loads(ref.read_text())
    if find_grid('egm96') is not None:
        data['geo']['vertical_datum'] = 'egm96'
    else:
        data['geo']['geoid_undulation'] = FALLBACK_N
    ref.write_text(json.dumps(data))
    return data['geo']


def decoded(fields, message: str):
    """``fields`` packed as ``message`` (e.g. 'gps_input') by pymavlink, then parsed back by
    pymavlink's own parser: what an autopilot's MAVLink library would read."""
    from pymavlink import mavutil
    out = mavutil.mavlink.MAVLink(None, srcSystem=1, srcComponent=191)
    buf = getattr(out, f'{message}_encode')(**vars(fields)).pack(out)
    msgs = mavutil.mavlink.MAVLink(None).parse_buffer(buf)
    assert len(msgs) == 1 and msgs[0].get_type() == message.upper(), msgs
    return msgs[0]


def sitl_skip_reason(folder: Path, binary: str) -> str | None:
    """Why a closed loop with the SITL in ``folder`` cannot run here (None: it can): the build,
    root for its network namespace, or the global descriptor model missing."""
    import os
    import shutil

    from anyvisloc_ros.core.onnx_models import ModelError, load_manifest
    if not (folder / binary).is_file() or not (folder / 'in-netns').is_file():
        return f"the SITL is not at {folder} (../shared is absent)"
    if os.geteuid() != 0 or shutil.which('unshare') is None:
        return "in-netns needs root and util-linux unshare"
    try:
        if 'effnet_lite0_gem' not in load_manifest():
            return "the global descriptor model effnet_lite0_gem is missing (run `anyvisloc export-models`)"
    except ModelError as e:
        return f"the global descriptor model is missing ({e})"
    return None


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(('127.0.0.1', 0))
        return s.getsockname()[1]


class NodeProc(ros_helpers.NodeProc):
    """A node as ``python -m anyvisloc_ros.nodes.<module>``, its parameters written for
    ``/**/<node>`` to ``<workdir>/<node>_params.yaml``."""

    def __init__(self, module: str, params: dict, node: str, env: dict, workdir: Path, prefix=()):
        pfile = workdir / f'{node}_params.yaml'
        pfile.write_text(json.dumps({f'/**/{node}': {'ros__parameters': params}}))   # JSON is YAML
        super().__init__(node, [*prefix, sys.executable, '-m', f'anyvisloc_ros.nodes.{module}'], pfile, env, workdir)


class MavReceiver:
    """A pymavlink connection read on a thread; every decoded message is kept with its arrival time."""

    def __init__(self, url: str, **kw):
        from pymavlink import mavutil
        self.conn = mavutil.mavlink_connection(url, **kw)
        self.lock = threading.Lock()
        self.msgs: list[tuple[float, object]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self):
        while not self._stop.is_set():
            m = self.conn.recv_match(blocking=True, timeout=0.1)
            if m is not None:
                with self.lock:
                    self.msgs.append((time.monotonic(), m))

    def of(self, kind: str) -> list:
        with self.lock:
            return [m for _, m in self.msgs if m.get_type() == kind]

    def close(self):
        self._stop.set()
        self._thread.join(2)
        self.conn.close()


def camera_to_attitude(R_wc: np.ndarray, convergence_deg: float) -> tuple[float, float, float]:
    """The MAVLink ATTITUDE (roll, pitch, yaw; rad) of a body carrying the nadir mount whose camera
    has map rotation ``R_wc``: the inverse of the bridge's NED/FRD -> ENU/FLU conversion."""
    from scipy.spatial.transform import Rotation
    R_enu_flu = itf.camera_R_to_imu(R_wc, itf.rpy_to_R(NADIR_MOUNT_RPY_DEG), convergence_deg)
    R_ned_frd = _NED_FRD @ R_enu_flu @ np.diag([1.0, -1.0, -1.0])
    yaw, pitch, roll = Rotation.from_matrix(R_ned_frd).as_euler('ZYX')
    return float(roll), float(pitch), float(yaw)


def horizontal_error_m(anchor, lat: float, lon: float, true_xy) -> np.ndarray:
    xy = anchor.wgs84_to_map(np.array([lat, lon, 0.0]))[:2]
    return xy - np.asarray(true_xy)[:2]


def chi2_2dof(p: float) -> float:
    return -2.0 * math.log(1.0 - p)
