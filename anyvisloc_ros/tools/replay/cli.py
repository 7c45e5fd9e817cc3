"""``anyvisloc replay``: AnyVisLoc scenes -> a rosbag2 MCAP bag (the command; the writer is
:mod:`~anyvisloc_ros.tools.replay.writer`, the topics and messages are described there)."""
from __future__ import annotations

import argparse
import logging
import sys
from decimal import Decimal, InvalidOperation

from anyvisloc_ros import interfaces as itf
from anyvisloc_ros.errors import ConfigError
from anyvisloc_ros.interfaces import AltitudeRef
from anyvisloc_ros.tools.replay.options import DEFAULT_PLACEHOLDER_ANCHOR, DEFAULT_START_TIME_NS
from anyvisloc_ros.tools.replay.writer import (TOPIC_REPLAY_INFO, PriorNoise, ReplayError, ReplayOptions, ReplayReport,
                                               replay, replay_info, resolve_scenes)

__all__ = ['TOPIC_REPLAY_INFO', 'PriorNoise', 'ReplayError', 'ReplayOptions', 'ReplayReport', 'configure',
           'replay', 'replay_info', 'resolve_scenes', 'run']


# ---------------------------------------------------------------------------------------------
# CLI
# ---------------------------------------------------------------------------------------------

def _start_time(text: str) -> int:
    try:
        ns = int(Decimal(text) * 10**9)
    except InvalidOperation:
        raise argparse.ArgumentTypeError(f"start time must be seconds since the epoch, got {text!r}") from None
    if ns < 0:
        raise argparse.ArgumentTypeError(f"start time must be >= 0, got {text!r}")
    return ns


def configure(parser: argparse.ArgumentParser) -> None:
    parser.description = ("Convert AnyVisLoc scenes to a rosbag2 MCAP bag (images, CameraInfo, Imu attitude, "
                          "altitude, ground-truth pose and fix).")
    parser.add_argument('scenes', nargs='+', metavar='SCENE_OR_ROOT',
                        help='scene folder(s), roots of several, or views folders with a source.json '
                             '(anyvisloc synth --from-scene)')
    parser.add_argument('-o', '--output', required=True, metavar='BAG', help='bag folder to create')
    parser.add_argument('--overwrite', action='store_true', help='replace an existing bag folder')
    parser.add_argument('--raw', action='store_true', help=f'write {itf.TOPIC_IMAGE_RAW} (rgb8) instead of JPEG')
    parser.add_argument('--jpeg-quality', type=int, default=90, help='JPEG quality 1..100 (default 90)')
    parser.add_argument('--altitude', choices=[r.value for r in AltitudeRef], default=AltitudeRef.DATUM.value,
                        help="datum: PointStamped z above the map datum (default); "
                             "agl: Range, height above the DSM")
    parser.add_argument('--map-mode', default='aerial', help="map mode whose DSM --altitude agl uses (default aerial)")
    parser.add_argument('--rate', type=float, default=2.0,
                        help="samples per second of bag time (default 2); a flight scene keeps its own frame times")
    parser.add_argument('--start-time', type=_start_time, default=DEFAULT_START_TIME_NS, metavar='SECONDS',
                        help='stamp of the first sample, seconds since the epoch (default 1700000000)')
    parser.add_argument('--noise-yaw', type=float, default=0.0, metavar='DEG', help='yaw prior noise sigma (deg)')
    parser.add_argument('--noise-pitch', type=float, default=0.0, metavar='DEG', help='tilt prior noise sigma (deg)')
    parser.add_argument('--noise-alt', type=float, default=0.0, metavar='M', help='altitude prior noise sigma (m)')
    parser.add_argument('--seed', type=int, default=0, help='noise seed (default 0)')
    parser.add_argument('--placeholder-anchor', default=DEFAULT_PLACEHOLDER_ANCHOR, metavar='CRS,E,N[,H]',
                        help=f'anchor for scenes without a geo block (default {DEFAULT_PLACEHOLDER_ANCHOR}); '
                             f'recorded in {TOPIC_REPLAY_INFO}')
    parser.add_argument('--mount-rpy', type=float, nargs=3, default=list(itf.DEFAULT_MOUNT_RPY_DEG),
                        metavar=('ROLL', 'PITCH', 'YAW'),
                        help='base_link -> camera optical rotation, degrees (default REP-103 -90 0 -90)')
    parser.add_argument('--limit', type=int, default=None, metavar='N', help='write at most N samples')
    parser.add_argument('--samples', default=None, metavar='GLOB',
                        help="only samples whose file stem matches, e.g. 'L01_00*'")
    parser.add_argument('--bag-version', type=int, choices=(8, 9), default=9,
                        help='rosbag2 metadata version: 9 for Jazzy (default), 8 for Iron')
    parser.add_argument('--no-progress', action='store_true', help='no progress bar')


def run(args) -> int:
    logging.basicConfig(level=logging.INFO, format='%(levelname)s %(name)s: %(message)s')
    try:
        options = ReplayOptions(
            raw=args.raw, jpeg_quality=args.jpeg_quality, altitude=args.altitude, rate_hz=args.rate,
            start_time_ns=args.start_time,
            noise=PriorNoise(yaw_deg=args.noise_yaw, pitch_deg=args.noise_pitch, altitude_m=args.noise_alt,
                             seed=args.seed),
            placeholder_anchor=args.placeholder_anchor, mount_rpy_deg=tuple(args.mount_rpy),
            map_mode=args.map_mode, limit=args.limit, samples_glob=args.samples,
            bag_version=args.bag_version, progress=not args.no_progress)
        report = replay(args.scenes, args.output, options, overwrite=args.overwrite)
    except (ReplayError, ConfigError) as e:
        print(f"anyvisloc replay: {e}", file=sys.stderr)
        return 2
    skipped = f", skipped {len(report.skipped)}" if report.skipped else ''
    print(f"wrote {report.bag}: {len(report.written)} samples{skipped}")
    for s in report.skipped:
        print(f"  skipped {s.path}: {s.reason}")
    return 0

