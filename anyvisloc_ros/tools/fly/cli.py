"""``anyvisloc fly``: a GNSS-denied survey in closed loop with ArduCopter SITL (docs/design.md,
Closed-loop flight; README, Flying without GNSS in SITL).

Run as root it re-runs itself inside the autopilot folder's ``in-netns`` (a network namespace with
loopback only), since the simulator listens on every address.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

__all__ = ['configure', 'run']

_IN_NETNS = 'ANYVISLOC_FLY_IN_NETNS'


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument('--autopilot', choices=('ardupilot', 'px4'), default='ardupilot',
                        help='ArduCopter SITL with EKF3, or PX4 SITL (SIH) with EKF2 (default ardupilot; with PX4 '
                             'the vehicle flies on GNSS, but blind-lands at the GNSS loss: not yet working)')
    parser.add_argument('--autopilot-path', default=None, metavar='DIR',
                        help='the SITL folder with its in-netns (default ../shared/tools/ardupilot-sitl or '
                             '../shared/tools/px4-sitl)')
    parser.add_argument('--map', required=True, metavar='SCENE', help='reference scene the vehicle flies over')
    parser.add_argument('--map-mode', default='aerial', choices=('aerial', 'satellite'))
    parser.add_argument('--out', default=None, help='output folder (default runs/fly-<time>)')
    parser.add_argument('--preset', default='fast', help='localizer preset (default fast)')
    parser.add_argument('--set', action='append', default=[], metavar='KEY=VALUE', help='config override')
    parser.add_argument('--speedup', type=float, default=0.25,
                        help='simulated seconds per wall second (default 0.25: the renderer, about 0.6 s a frame, '
                             'and the localizer keep up with a 3 Hz camera on 2 cores)')
    parser.add_argument('--camera-rate', type=float, default=3.0, help='frames per simulated second (default 3)')
    parser.add_argument('--camera-size', default='640x480', metavar='WxH',
                        help='rendered image size (default 640x480; hfov 70 degrees)')
    parser.add_argument('--fix-delay-ms', type=int, default=None,
                        help="the fixes' age on arrival, simulated ms, for the autopilot's GPS lag parameter "
                             "(default: 850 ms of wall time, the render and the localizer, times the speedup)")
    parser.add_argument('--height', type=float, default=100.0, help='survey height above home, m (default 100)')
    parser.add_argument('--pitch', type=float, default=70.0,
                        help='gimbal pitch below the horizon, degrees (90 = nadir; default 70)')
    parser.add_argument('--length', type=float, default=1500.0, help='survey path length, m (default 1500)')
    parser.add_argument('--spacing', type=float, default=80.0, help='distance between survey legs, m')
    parser.add_argument('--gnss-loss-waypoint', type=int, default=2,
                        help='the simulated GPS is lost when the vehicle heads for this waypoint (default 2: after '
                             'the first leg)')
    parser.add_argument('--timeout', type=float, default=3600.0, help='wall-clock limit, s (default 3600)')


def run(args) -> int:
    sitl_dir = Path(args.autopilot_path or f"../shared/tools/{args.autopilot}-sitl")
    binary = sitl_dir / ('arducopter' if args.autopilot == 'ardupilot' else 'bin/px4')
    if not binary.is_file() or not (sitl_dir / 'in-netns').is_file():
        print(f"anyvisloc fly: no {args.autopilot} SITL at {sitl_dir} (no {binary.name} or in-netns there); give "
              "--autopilot-path", file=sys.stderr)
        return 2
    if not Path(args.map).exists():
        print(f"anyvisloc fly: --map {args.map} does not exist", file=sys.stderr)
        return 2
    out = Path(args.out or f"runs/fly-{time.strftime('%Y%m%d-%H%M%S')}").resolve()
    if os.geteuid() == 0 and not os.environ.get(_IN_NETNS):
        # The simulator binds every address: keep it and every node in a loopback-only namespace.
        env = dict(os.environ, **{_IN_NETNS: '1'})
        argv = [a if a != args.out else str(out) for a in args._argv]
        if args.out is None:
            argv += ['--out', str(out)]
        return subprocess.call([str(sitl_dir / 'in-netns'), sys.executable, '-m', 'anyvisloc_ros.cli', *argv], env=env)
    from anyvisloc_ros.tools.fly.mission import fly_mission
    summary = fly_mission(args, sitl_dir, out)
    print(f"report: {out / 'summary.md'}")
    return 0 if summary.get('completed') else 1
