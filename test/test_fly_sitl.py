"""A short closed loop with the real autopilots (``anyvisloc fly``): take off on the simulator's
GNSS, lose it after the first leg, fly on to the next waypoints on the localizer's fixes alone,
land, and stay within the bounds.  The report's summary.json is what the asserts judge.

Each run is a few minutes of wall time, the autopilot in its loopback-only namespace.  Skipped,
with the reason, where ``../shared`` (the SITL builds), root (``unshare -n``) or the global
descriptor model is missing.
"""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from fc_helpers import sitl_skip_reason

pytestmark = pytest.mark.ros

ROOT = Path(__file__).resolve().parents[1]
TOOLS = ROOT.parent / 'shared' / 'tools'


_BINARY = {'ardupilot': 'arducopter', 'px4': 'bin/px4'}


@pytest.fixture(scope='module')
def town(tmp_path_factory):
    from anyvisloc_ros.data.synthetic.town import TownSpec, generate_town
    return generate_town(TownSpec(seed=11, size_px=1600, gsd=0.25, dsm_gsd=0.5), tmp_path_factory.mktemp('fly') / 'town')


@pytest.mark.parametrize('autopilot', ['ardupilot'])
def test_a_short_gnss_denied_leg_in_closed_loop(autopilot, town, tmp_path):
    why = sitl_skip_reason(TOOLS / f'{autopilot}-sitl', _BINARY[autopilot])
    if why:
        pytest.skip(why)
    out = tmp_path / 'fly'
    # A 320 x 240 camera renders in about 0.15 s, so the simulation keeps real time (the benchmark
    # flies 640 x 480 at a quarter of it).
    cmd = [sys.executable, '-m', 'anyvisloc_ros.cli', 'fly', '--autopilot', autopilot, '--autopilot-path',
           str(TOOLS / f'{autopilot}-sitl'), '--map', str(town), '--out', str(out), '--height', '60',
           '--length', '400', '--spacing', '60', '--speedup', '1', '--camera-rate', '2', '--camera-size', '320x240',
           '--timeout', '300']
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=420, cwd=str(ROOT))
    assert (out / 'summary.json').exists(), f"no summary (rc {r.returncode})\n{r.stdout[-3000:]}\n{r.stderr[-3000:]}"
    s = json.loads((out / 'summary.json').read_text())
    assert s['completed'], (s['failure'], s['statustext'][-10:])
    assert s['gnss_denied_s'] >= 30.0
    assert s['fixes']['denied_fix'] >= 20 and s['fixes']['over_20m'] == 0
    e = s['ekf_error_denied_m']
    assert e['n'] > 50 and e['p95'] <= 5.0 and e['max'] <= 10.0, e
    assert not s['failsafes'], s['failsafes']
    # The last ~12 m of the descent have no fixes (the map has no texture that close): in this
    # short, real-time flight the touchdown was 3.0-5.4 m off over three runs, so the test holds
    # it to the max-error bound; the benchmark's 5 m target is judged on the benchmark flight.
    assert s['landing']['error_m'] <= 10.0, s['landing']
    for name in ('summary.md', 'fly_path.png', 'fly_error.png'):
        assert (out / name).exists(), name
