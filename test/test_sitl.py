"""Closed loop with a real autopilot: ArduCopter SITL (EKF3) fuses the bridge's GPS_INPUT.

The scenario (test/sitl_scenario.py) runs inside ``../shared/tools/ardupilot-sitl/in-netns`` (a
loopback-only network namespace) and records what SITL said; this test judges it:

* "EKF3 IMU0 is using GPS", and POS_HORIZ_ABS in EKF_STATUS_REPORT after it;
* GLOBAL_POSITION_INT, once fused, within the fixes' own error of the true hover point;
* after a stretch of NO_FIX (fix_type 0), "EKF3 IMU0 stopped aiding", without a jump.

Skipped, with the reason, where ``../shared`` (the SITL build), root (``unshare -n``) or the
global descriptor model is missing.  About 2-3 minutes.
"""
from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from fc_helpers import sitl_skip_reason

pytestmark = pytest.mark.ros

ROOT = Path(__file__).resolve().parents[1]
SITL_DIR = ROOT.parent / 'shared' / 'tools' / 'ardupilot-sitl'
EKF_POS_HORIZ_ABS = 16      # MAVLink EKF_STATUS_FLAGS


def _skip_reason() -> str | None:
    return sitl_skip_reason(SITL_DIR, 'arducopter')


def _metres(lat0: float, lon0: float, lat: float, lon: float) -> float:
    from pyproj import Geod
    return float(Geod(ellps='WGS84').inv(lon0, lat0, lon, lat)[2])


@pytest.mark.skipif(_skip_reason() is not None, reason=_skip_reason() or '')
def test_arducopter_sitl_fuses_the_bridge(tmp_path):
    out = tmp_path / 'result.json'
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get('PYTHONPATH', '')]))
    r = subprocess.run([str(SITL_DIR / 'in-netns'), sys.executable, str(ROOT / 'test' / 'sitl_scenario.py'),
                        str(out), str(tmp_path), str(SITL_DIR)], env=env, capture_output=True, text=True,
                       timeout=420)
    assert out.exists(), f"the scenario wrote nothing (rc {r.returncode})\n{r.stdout[-3000:]}\n{r.stderr[-3000:]}"
    res = json.loads(out.read_text())
    texts = res['statustext']
    ctx = (f"rc {r.returncode}\n{r.stderr[-2000:]}\nSTATUSTEXT: {texts}\nphases: {res.get('phases')}\n"
           f"bridge: {res.get('bridge_log', '')[-1500:]}\nlocalizer: {res.get('localizer_log', '')[-1500:]}")
    assert r.returncode == 0, ctx
    assert any('GPS 1: detected MAV' in t for _, t in texts), ctx
    using = [t for t, s in texts if 'IMU0 is using GPS' in s]
    assert using, ctx
    t_using = using[0]
    flags_after = [f for t, f in res['ekf'] if t > t_using + 1.0 and t < res['phases']['no_fix_start_s']]
    assert flags_after and all(f & EKF_POS_HORIZ_ABS for f in flags_after), ctx

    # The fixes' own horizontal error and sigma about the true hover point.
    truth = res['truth']
    fixes = [f for f in res['fixes'] if f['ok'] and f['phase'] == 'fix']
    assert len(fixes) >= 5, ctx
    errs = [_metres(truth['lat'], truth['lon'], f['lat'], f['lon']) for f in fixes]
    sigma = max(math.sqrt(max(np.linalg.eigvalsh(np.array(f['cov']).reshape(3, 3)[:2, :2]))) for f in fixes)
    bound = max(max(errs), 3.0 * sigma)
    fused = [(t, la, lo) for t, la, lo, _ in res['global_position']
             if t_using + 2.0 < t < res['phases']['no_fix_start_s']]
    assert fused, ctx
    worst = max(_metres(truth['lat'], truth['lon'], la, lo) for _, la, lo in fused)
    assert worst <= bound, f"GLOBAL_POSITION_INT {worst:.2f} m from the truth, fixes' error {bound:.2f} m\n{ctx}"

    # NO_FIX: the bridge sent fix_type 0 (never 3), the EKF stopped aiding and did not jump.
    nofix = [f for f in res['fixes'] if f['phase'] == 'no_fix']
    assert nofix and not any(f['ok'] for f in nofix), ctx
    stopped = [t for t, s in texts if 'IMU0 stopped aiding' in s and t > res['phases']['no_fix_start_s']]
    assert stopped, ctx
    last_fused = fused[-1]
    during = [(la, lo) for t, la, lo, _ in res['global_position'] if res['phases']['no_fix_start_s'] < t <= stopped[0]]
    drift = max(_metres(last_fused[1], last_fused[2], la, lo) for la, lo in during)
    assert drift < 10.0, f"the position jumped {drift:.1f} m during NO_FIX\n{ctx}"
