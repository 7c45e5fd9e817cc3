"""``anyvisloc synth``: generate a synthetic town scene and render UAV views of it.

With ``--from-scene`` it renders views of an existing AnyVisLoc scene instead (for example the
Autzen scene in ../shared/data): only the sample NPZs and a ``source.json`` naming the scene are
written to ``--out``; the scene's maps are never copied.

With ``--hard-case`` the town written to ``--out`` is the reference *map*, and the views are
rendered from a *world* that differs from it in the named ways (``hard_cases.py``); the cases
that apply to each view are written to ``hard_cases.json`` beside the samples.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
from pathlib import Path


from .hard_case_spec import describe_cases, parse_hard_cases


def _hard_cases(text: str):
    try:
        return parse_hard_cases(text)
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
    views.add_argument('--width', type=int, default=1024)
    views.add_argument('--height', type=int, default=768)
    views.add_argument('--hfov', type=float, default=70.0, help='horizontal field of view, degrees')
    views.add_argument('--altitude-min', type=float, default=30.0, help='metres above ground (default 30)')
    views.add_argument('--altitude-max', type=float, default=300.0, help='metres above ground (default 300)')
    views.add_argument('--pitch-min', type=float, default=20.0,
                       help='optical axis to horizontal, degrees; 90 = nadir (default 20)')
    views.add_argument('--pitch-max', type=float, default=90.0, help='(default 90)')
    views.add_argument('--supersample', type=int, default=1, help='k x k rays per pixel (default 1)')
    views.add_argument('--jobs', type=int, default=1,
                       help='render in this many processes (default 1); the samples do not depend on it')
    views.add_argument('--no-photometric', action='store_true',
                       help='write the images as rendered (no exposure/colour/blur/noise/JPEG change)')
    parser.add_argument('--quiet', action='store_true', help='no progress bar')


def _town_spec(args):
    from .town import TownSpec
    # the DSM cell must be a whole number of map pixels: the default 0.5 m if it is, else the
    # nearest multiple of the map GSD
    k = 0.5 / args.gsd
    dsm_gsd = 0.5 if abs(k - round(k)) < 1e-9 and round(k) >= 1 else args.gsd * max(1, round(k))
    return TownSpec(seed=args.seed, size_px=args.size_px, gsd=args.gsd, dsm_gsd=dsm_gsd, scene_id=args.scene_id)


def run(args) -> int:
    out = Path(args.out)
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
        if not all(math.isfinite(c) for v in views for c in v.centre):
            print("  warning: some view centres are undefined")
    return 0
