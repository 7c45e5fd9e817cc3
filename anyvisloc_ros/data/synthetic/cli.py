"""``anyvisloc synth``: generate a synthetic town scene and render UAV views of it.

With ``--from-scene`` it renders views of an existing AnyVisLoc scene instead (for example the
Autzen scene in ../shared/data): only the sample NPZs and a ``source.json`` naming the scene are
written to ``--out``; the scene's maps are never copied.

With ``--hard-case`` the town written to ``--out`` is the reference *map*, and the views are
rendered from a *world* that differs from it in the named ways (``hard_cases.py``); the cases
that apply to each view are written to ``hard_cases.json`` beside the samples.

With ``--flight PATTERN`` the views are the frames of one continuous flight (``flight.py``) at
``--rate`` frames per second, in time order, and a ``flight.json`` beside them records the frame
times, the segments and the sensor model (``flight_record.py``); docs/design.md, Flights.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
from pathlib import Path


from .flight import PATTERNS, parse_segments
from .hard_case_spec import describe_cases, parse_hard_cases


def _hard_cases(text: str):
    try:
        return parse_hard_cases(text)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def _segments(text: str):
    try:
        return parse_segments(text)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument('-o', '--out', type=Path, required=True,
                        help='output folder: the scene folder (town), or the samples folder (--from-scene)')
    town = parser.add_argument_group('town (ignored with --from-scene)')
    town.add_argument('--seed', type=int, default=0, help='town layout seed (default 0)')
    town.add_argument('--size-px', type=int, default=2048, help='aerial map size in pixels (default 2048)')
    town.add_argument('--gsd', type=float, default=0.25, help='aerial map metres per pixel (default 0.25)')
    town.add_argument('--scene-id', default='L01', help='scene id, the prefix of the file names (default L01)')
    town.add_argument('--hard-case', type=_hard_cases, action='append', default=None, metavar='CASE[:AMOUNT],...',
                      help='the map differs from the world the views see (comma-separated or repeated): '
                           + describe_cases())
    parser.add_argument('--from-scene', type=Path, default=None,
                        help='render views of this existing AnyVisLoc scene instead of generating a town')
    views = parser.add_argument_group('views')
    views.add_argument('--views', type=int, default=20, help='number of views (default 20)')
    views.add_argument('--view-seed', type=int, default=0, help='view sampling seed (default 0)')
    views.add_argument('--mode', choices=('aerial', 'satellite'), default='aerial',
                       help='map to render the views from (default aerial)')
    views.add_argument('--width', type=int, default=None, help='(default 1024; 640 with --flight)')
    views.add_argument('--height', type=int, default=None, help='(default 768; 480 with --flight)')
    views.add_argument('--hfov', type=float, default=70.0, help='horizontal field of view, degrees')
    views.add_argument('--altitude-min', type=float, default=None,
                       help='metres above ground (default 30; 60 with --flight)')
    views.add_argument('--altitude-max', type=float, default=None,
                       help='metres above ground (default 300; 200 with --flight)')
    views.add_argument('--pitch-min', type=float, default=None,
                       help='optical axis to horizontal, degrees; 90 = nadir (default 20; 55 with --flight)')
    views.add_argument('--pitch-max', type=float, default=None, help='(default 90)')
    views.add_argument('--supersample', type=int, default=1, help='k x k rays per pixel (default 1)')
    views.add_argument('--jobs', type=int, default=1,
                       help='render in this many processes (default 1); the samples do not depend on it')
    views.add_argument('--no-photometric', action='store_true',
                       help='write the images as rendered (no exposure/colour/blur/noise/JPEG change)')
    flight = parser.add_argument_group('flight (instead of --views random views; --view-seed seeds it)')
    flight.add_argument('--flight', choices=PATTERNS, default=None,
                        help='render one continuous flight of this pattern instead of random views')
    flight.add_argument('--rate', type=float, default=10.0, help='camera frames per second (default 10)')
    flight.add_argument('--duration', type=float, default=60.0, help='flight length, seconds (default 60)')
    flight.add_argument('--segments', type=_segments, default=(), metavar='KIND@T0[:SECONDS],...',
                        help='camera_loss, horizon, water (for SECONDS, default 5) or kidnap (an instant) '
                             'at T0 seconds, e.g. kidnap@30,camera_loss@50:5')
    flight.add_argument('--level-noise', type=float, default=0.3, metavar='DEG', help='IMU roll/pitch noise (0.3)')
    flight.add_argument('--heading-bias', type=float, default=15.0, metavar='DEG',
                        help='IMU heading error at the start (default 15)')
    flight.add_argument('--heading-walk', type=float, default=0.05, metavar='DEG',
                        help='drift of the heading bias, deg/sqrt(s) (default 0.05)')
    flight.add_argument('--heading-noise', type=float, default=1.0, metavar='DEG', help='IMU heading noise (1)')
    flight.add_argument('--baro-bias', type=float, default=5.0, metavar='M', help='barometric altitude bias (5)')
    flight.add_argument('--baro-walk', type=float, default=0.05, metavar='M',
                        help='drift of the baro bias, m/sqrt(s) (default 0.05)')
    flight.add_argument('--baro-noise', type=float, default=0.3, metavar='M', help='barometric noise (0.3)')
    parser.add_argument('--quiet', action='store_true', help='no progress bar')


def _town_spec(args):
    from .town import TownSpec
    # the DSM cell must be a whole number of map pixels: the default 0.5 m if it is, else the
    # nearest multiple of the map GSD
    k = 0.5 / args.gsd
    dsm_gsd = 0.5 if abs(k - round(k)) < 1e-9 and round(k) >= 1 else args.gsd * max(1, round(k))
    return TownSpec(seed=args.seed, size_px=args.size_px, gsd=args.gsd, dsm_gsd=dsm_gsd, scene_id=args.scene_id)


_VIEW_DEFAULTS = {'width': 1024, 'height': 768, 'altitude_min': 30.0, 'altitude_max': 300.0, 'pitch_min': 20.0,
                  'pitch_max': 90.0}
_FLIGHT_DEFAULTS = {'width': 640, 'height': 480, 'altitude_min': 60.0, 'altitude_max': 200.0, 'pitch_min': 55.0,
                    'pitch_max': 90.0}


def run(args) -> int:
    out = Path(args.out)
    for k, v in (_FLIGHT_DEFAULTS if getattr(args, 'flight', None) else _VIEW_DEFAULTS).items():
        if getattr(args, k, None) is None:
            setattr(args, k, v)
    if args.jobs < 1:
        print(f"anyvisloc synth: --jobs must be >= 1, got {args.jobs}", file=sys.stderr)
        return 2
    cases = tuple(c for group in (args.hard_case or ()) for c in group)
    if len({c.name for c in cases}) != len(cases):
        print("anyvisloc synth: --hard-case: give each case once", file=sys.stderr)
        return 2
    if cases and args.from_scene is not None:
        print("anyvisloc synth: --hard-case draws a town; it does not apply to --from-scene", file=sys.stderr)
        return 2
    if cases:
        with tempfile.TemporaryDirectory(prefix='anyvisloc_world_') as tmp:
            return _run(args, out, cases, Path(tmp) / 'world')
    return _run(args, out, (), None)


def _run(args, out: Path, cases, world_dir) -> int:
    from ..maps import open_anyvisloc
    from ..anyvisloc import read_reference
    from .views import Photometric, ViewSamplingConfig, render_views, render_views_parallel, sample_views

    recorder = None
    if args.from_scene is not None:
        ref = read_reference(args.from_scene)
        scene_dir, scene_id = ref.folder, ref.scene_id
        ref.mode(args.mode)   # a clear error naming the available modes
        print(f"scene: {scene_dir} (existing; its maps stay there)")
    else:
        from .town import generate_town
        spec = _town_spec(args)
        print(f"generating town: seed {spec.seed}, {spec.size_px} px at {spec.gsd} m/px "
              f"({spec.extent_m:.0f} m square)")
        if cases:
            from .hard_cases import HardCaseRecorder, write_hard_case_town
            print("hard cases: " + ", ".join(c.name if c.amount is None else f"{c.name}:{c.amount:g}" for c in cases))
            recorder = HardCaseRecorder(write_hard_case_town(spec, cases, out, world_dir), args.mode)
            scene_dir = out
        else:
            scene_dir = generate_town(spec, out)
        scene_id = read_reference(scene_dir).scene_id
        print(f"scene: {scene_dir}" + (" (the map; the views see a world that differs from it)" if cases else ""))
    render_dir = world_dir if cases else scene_dir

    cfg = ViewSamplingConfig(n=args.views, seed=args.view_seed, altitude_range=(args.altitude_min, args.altitude_max),
                             pitch_range=(args.pitch_min, args.pitch_max), width=args.width, height=args.height,
                             hfov_deg=args.hfov, scene_id=scene_id)
    with open_anyvisloc(render_dir, args.mode) as refmap:
        for name, grid in (('ortho', refmap.ortho), ('dsm', refmap.dsm)):
            h, w = grid.shape
            print(f"  {args.mode} {name}: {w} x {h} px at {grid.res[0]:g} m/px "
                  f"({w * grid.res[0]:.0f} x {h * grid.res[1]:.0f} m)")
        flight = None
        if args.flight:
            try:
                flight, views = _flight(args, refmap, cfg)
            except ValueError as e:
                print(f"anyvisloc synth: --flight: {e}", file=sys.stderr)
                return 2
        else:
            views = sample_views(refmap, cfg)
        photometric = None if args.no_photometric else Photometric(seed=args.view_seed)
        if args.jobs > 1:
            paths, rows = render_views_parallel(render_dir, args.mode, views, out, scene_id, args.jobs, photometric,
                                                progress=not args.quiet, supersample=args.supersample,
                                                on_render=None if recorder is None else recorder.rows)
            if recorder is not None:
                for v, r in zip(views, rows):
                    recorder.record(v.sample_id, r)
        else:
            paths = render_views(refmap, views, out, scene_id, photometric=photometric, progress=not args.quiet,
                                 supersample=args.supersample, on_render=recorder)
    if recorder is not None:
        print(f"  per-view hard cases: {recorder.write(out)}")
    if flight is not None:
        print(f"  flight: {_write_flight(args, flight, out, scene_id)}")
    if args.from_scene is not None:
        (out / 'source.json').write_text(json.dumps({
            'scene': str(scene_dir.resolve()), 'scene_id': scene_id, 'mode': args.mode,
            'samples': [p.name for p in paths],
            'note': 'views rendered from this scene by anyvisloc synth; its maps are not copied here',
        }, indent=2) + "\n")

    def span(vals):
        return f"{min(vals):.1f}-{max(vals):.1f}" if vals else "-"
    print(f"views: {len(paths)} ({args.width} x {args.height}, hfov {args.hfov:g} deg) in {out}")
    if views:
        print(f"  altitude AGL {span([v.altitude_agl for v in views])} m, "
              f"pitch {span([v.pitch_deg for v in views])} deg (90 = nadir), "
              f"yaw {span([v.yaw_deg for v in views])} deg")
        if flight is None and not all(math.isfinite(c) for v in views for c in v.centre):
            print("  warning: some view centres are undefined")
    return 0


def _flight(args, refmap, cfg):
    from .flight import FlightSpec
    from .flight_scene import flight_views, fly_over
    spec = FlightSpec(pattern=args.flight, duration_s=args.duration, rate_hz=args.rate, seed=args.view_seed,
                      altitude_range=(args.altitude_min, args.altitude_max),
                      pitch_range=(args.pitch_min, args.pitch_max), segments=args.segments)
    flight = fly_over(refmap, spec)
    return flight, flight_views(flight, cfg.camera(), cfg.scene_id)


def _write_flight(args, flight, out: Path, scene_id: str) -> Path:
    from .flight_record import FLIGHT_FILE, SensorModel, write_flight_json
    sensor = SensorModel(level_sigma_deg=args.level_noise, heading_bias_deg=args.heading_bias,
                         heading_walk_deg=args.heading_walk, heading_sigma_deg=args.heading_noise,
                         baro_bias_m=args.baro_bias, baro_walk_m=args.baro_walk, baro_sigma_m=args.baro_noise,
                         seed=args.view_seed)
    path = write_flight_json(out / FLIGHT_FILE, flight, scene_id, sensor)
    lost = int((~flight.camera_on).sum())
    print(f"flight: {flight.spec.pattern}, {flight.n} frames at {flight.spec.rate_hz:g} Hz over "
          f"{flight.spec.duration_s:g} s" + (f", {lost} without image (camera loss)" if lost else '')
          + ''.join(f", {s.kind}@{s.t0:g}" + (f"-{s.t1:g}" if s.t1 > s.t0 else '') for s in flight.segments))
    return path
