"""``anyvisloc bench integrity``: the integrity benchmark over the hard cases (docs/benchmarks.md,
Integrity over hard cases).

For each seed and each case of :data:`CASES` (``none`` is the control: map and world alike) one town
is drawn with ``anyvisloc synth --hard-case CASE`` and views of it rendered; each preset then
localizes them, and the report gives per case, per preset and overall what
:mod:`anyvisloc_ros.tools.evaluation.integrity` computes (FIX rate, false fixes > 20 m and > 3 sigma with their
one-sided 95 % Clopper-Pearson upper bounds, 2-sigma coverage, NO_FIX reasons), and a verdict
against the targets (:data:`TARGET_FALSE_FIX_RATE`, :data:`TARGET_COVERAGE`).

The same seed draws the same town for every case, so each case is paired with its control.  The
benchmark's seeds are held out: no gate or covariance term is tuned on them; :data:`DEV_SEED` is the
seed to look at while developing.  Everything is kept under ``--out`` and reused when the command is
run again (a scene or a run counts once its ``.complete`` marker is written), so an interrupted run
resumes, and a run with more seeds adds to one with fewer.
"""
from __future__ import annotations

import argparse
import math
import platform
import sys
import time
from pathlib import Path

from anyvisloc_ros.data.priors import PriorNoise
from anyvisloc_ros.data.synthetic import cli as synth_cli
from anyvisloc_ros.data.synthetic.hard_case_spec import CASES as HARD_CASES
from anyvisloc_ros.tools.common.report import json_text, write_report
from anyvisloc_ros.tools.common.runner import collect_sample_paths, config_from_args, run_config
from anyvisloc_ros.tools.evaluation.integrity import (CHI2_2DOF_3SIGMA, FALSE_FIX_M, OVERALL, annotate_run,
                                                      declared_map_sigma_m, group_stats, outcomes_from_csv, per_case)

__all__ = ['CASES', 'DEV_SEED', 'HELD_OUT_SEEDS', 'configure', 'run', 'scene_config']

CONTROL = 'none'
#: the control, then every hard case of ``anyvisloc synth`` at its default amount
CASES = (CONTROL, *HARD_CASES)
HELD_OUT_SEEDS = '3001-3009'
DEV_SEED = 2001
TARGET_FALSE_FIX_RATE = 0.001
TARGET_COVERAGE = 0.90
#: the scenes: 256 m towns at 0.25 m/px, 512 x 384 views (70 deg hfov) 30-150 m above ground
SYNTH_ARGS = ['--size-px', '1024', '--width', '512', '--height', '384', '--altitude-min', '30', '--altitude-max', '150']
DONE = '.complete'


def configure(p):
    p.add_argument('--out', type=Path, default=Path('runs/integrity'), help='working folder and report (reused)')
    p.add_argument('--seeds', default=HELD_OUT_SEEDS,
                   help=f'town seeds, e.g. 3001-3009,3012 (default {HELD_OUT_SEEDS}: held out; dev seed {DEV_SEED})')
    p.add_argument('--views-per-case', type=int, default=360,
                   help='views per case, split evenly over the seeds (default 360: 3240 views in all)')
    p.add_argument('--presets', default='fast,accurate', metavar='PRESET[:N],...',
                   help='presets to run; PRESET:N localizes only the first N views of each scene with it')
    p.add_argument('--cases', default=','.join(CASES), help=f'cases (default: all; {CONTROL} is the control)')
    p.add_argument('--jobs', type=int, default=1, help='render processes per scene (default 1)')
    p.add_argument('--report-only', action='store_true',
                   help='render and localize nothing: report the runs already complete, name the missing ones')
    p.add_argument('--quiet', action='store_true', help='no progress bars')


def run(args) -> int:
    try:
        seeds = _parse_seeds(args.seeds)
        presets = _parse_presets(args.presets)
        cases = _parse_cases(args.cases)
        if args.views_per_case < 1 or args.jobs < 1:
            raise ValueError("--views-per-case and --jobs must be >= 1")
    except ValueError as e:
        print(f"anyvisloc bench integrity: {e}", file=sys.stderr)
        return 2
    per_scene = math.ceil(args.views_per_case / len(seeds))
    out = Path(args.out)
    t0 = time.perf_counter()
    for seed in seeds if not args.report_only else ():
        for case in cases:
            scene = _ensure_scene(out / 'scenes', case, seed, per_scene, args.jobs, args.quiet)
            for preset, cap in presets:
                _ensure_run(_run_dir(out, preset, cap, scene.name), preset, scene, cap, args.quiet)
    report = _report(out, seeds, cases, presets, per_scene, args)
    report['wall_s'] = time.perf_counter() - t0
    (out / 'integrity.json').write_text(json_text(report) + '\n')
    text = _markdown(report)
    (out / 'integrity.md').write_text(text)
    print(text)
    print(f"report: {out / 'integrity.md'}")
    return 0


def _parse_seeds(text: str) -> list[int]:
    seeds: list[int] = []
    for item in filter(None, (s.strip() for s in str(text).split(','))):
        lo, _, hi = item.partition('-')
        try:
            a, b = int(lo), int(hi or lo)
        except ValueError:
            raise ValueError(f"--seeds: {item!r} is not N or N-M") from None
        if b < a:
            raise ValueError(f"--seeds: {item!r} is an empty range")
        seeds.extend(s for s in range(a, b + 1) if s not in seeds)
    if not seeds:
        raise ValueError("--seeds: give at least one seed")
    return seeds


def _parse_presets(text: str) -> list[tuple[str, int | None]]:
    out = []
    for item in filter(None, (s.strip() for s in str(text).split(','))):
        name, _, cap = item.partition(':')
        try:
            n = int(cap) if cap else None
        except ValueError:
            raise ValueError(f"--presets: {item!r}: N must be a whole number") from None
        if n is not None and n < 1:
            raise ValueError(f"--presets: {item!r}: N must be >= 1")
        config_from_args(name, None, [])   # an unknown preset fails here, before any work
        out.append((name, n))
    if not out:
        raise ValueError("--presets: give at least one preset")
    return out


def _parse_cases(text: str) -> list[str]:
    cases = [c.strip() for c in str(text).split(',') if c.strip()]
    unknown = [c for c in cases if c not in CASES]
    if unknown or not cases:
        raise ValueError(f"--cases: unknown {unknown}; known: {', '.join(CASES)}")
    return cases


def _ensure_scene(root: Path, case: str, seed: int, views: int, jobs: int, quiet: bool) -> Path:
    scene = root / f"{case}-s{seed}-n{views}"
    if (scene / DONE).is_file():
        return scene
    print(f"[integrity] rendering {scene.name}", flush=True)
    argv = ['-o', str(scene), '--seed', str(seed), '--views', str(views), '--view-seed', str(seed),
            '--jobs', str(jobs), *SYNTH_ARGS] + (['--quiet'] if quiet else [])
    if case != CONTROL:
        argv += ['--hard-case', case]
    parser = argparse.ArgumentParser(prog='anyvisloc synth')
    synth_cli.configure(parser)
    rc = synth_cli.run(parser.parse_args(argv))
    if rc:
        raise RuntimeError(f"anyvisloc synth {' '.join(argv)} failed ({rc})")
    (scene / DONE).touch()
    return scene


def _run_dir(out: Path, preset: str, cap: int | None, scene: str) -> Path:
    return out / 'runs' / (preset if cap is None else f"{preset}-first{cap}") / scene


def _ensure_run(run_dir: Path, preset: str, scene: Path, cap: int | None, quiet: bool) -> None:
    if (run_dir / DONE).is_file():
        return
    print(f"[integrity] {preset} on {scene.name}", flush=True)
    scenes = collect_sample_paths(scene, cap)
    records, summary, bad, refmap = run_config(preset, scene_config(preset, scene), scenes, map_arg=None,
                                               mode='aerial', noise=PriorNoise(), progress=not quiet)
    annotate_run(records, scenes, bad, summary)
    write_report(run_dir, records, summary, refmap, bad, plots=False)
    (run_dir / DONE).touch()


def scene_config(preset: str, scene: Path):
    """The preset's config, with the map's declared georeferencing accuracy as the covariance floor
    where the scene's map is shifted or rotated (what the README tells a user to set): without it
    such a map gives fixes as wrong as the map and as confident as a good one."""
    cfg = config_from_args(preset, None, [])
    sigma = declared_map_sigma_m(scene)
    if sigma is not None and sigma > cfg.localizer.sigma_floor_m:
        cfg = config_from_args(preset, None, [f"localizer.sigma_floor_m={sigma:.3f}"])
    return cfg


def _report(out: Path, seeds, cases, presets, per_scene: int, args) -> dict:
    by_preset = {}
    everything, missing = [], []
    for preset, cap in presets:
        by_case, views = {}, []
        for case in cases:
            group = []
            for seed in seeds:
                run_dir = _run_dir(out, preset, cap, f"{case}-s{seed}-n{per_scene}")
                if (run_dir / DONE).is_file():
                    group += outcomes_from_csv(run_dir / 'samples.csv')
                else:
                    missing.append(f"{preset} {case} seed {seed}")
            by_case[case] = group_stats(group)
            views += group
        by_case[OVERALL] = group_stats(views)
        everything += views
        by_preset[preset] = {'views_per_scene': cap or per_scene, 'by_scene_case': by_case,
                             'by_view_case': per_case(views), 'verdict': _verdict(by_case)}
    overall = group_stats(everything)
    return {
        'command': 'anyvisloc bench integrity ' + ' '.join(_argv(args)),
        'date_utc': time.strftime('%Y-%m-%d %H:%M', time.gmtime()),
        'machine': f"{platform.machine()}, {platform.processor() or 'cpu'}, python {platform.python_version()}",
        'seeds': seeds, 'held_out': DEV_SEED not in seeds, 'dev_seed': DEV_SEED, 'cases': cases,
        'views_per_scene': per_scene,
        'false_fix_m': FALSE_FIX_M, 'false_fix_mahalanobis2': CHI2_2DOF_3SIGMA,
        'targets': {'false_fix_rate': TARGET_FALSE_FIX_RATE, 'coverage_2sigma': TARGET_COVERAGE},
        'presets': by_preset, 'missing_runs': missing,
        'all_presets': {'stats': overall, 'verdict': _verdict({OVERALL: overall}, short=[
            f"{preset} {case}" for preset, p in by_preset.items() for case in p['verdict']['coverage_short_in']])},
    }


def _argv(args) -> list[str]:
    return [f"--out {args.out}", f"--seeds {args.seeds}", f"--views-per-case {args.views_per_case}",
            f"--presets {args.presets}", f"--cases {args.cases}", f"--jobs {args.jobs}"] \
        + (['--report-only'] if args.report_only else [])


def _verdict(by_case: dict, short: list[str] | None = None) -> dict:
    """The targets: the false-fix rate overall (per view; > 20 m and > 3 sigma), the 2-sigma coverage in each case
    (a case without a fix meets it: no fix was given); ``short`` lists the cases short of it where
    ``by_case`` holds only the overall figures."""
    if short is None:
        short = [c for c, s in by_case.items()
                 if c != OVERALL and s['fixes'] and not s['coverage_2sigma'] >= TARGET_COVERAGE]
    out = {}
    for kind in ('false_fix_20m', 'false_fix_3sigma'):
        o = by_case[OVERALL][kind]['per_view']
        out[kind] = {'rate_met': bool(o['n']) and o['rate'] <= TARGET_FALSE_FIX_RATE,
                     'bound_within_target': bool(o['n']) and o['upper95'] <= TARGET_FALSE_FIX_RATE}
    return out | {'coverage_met': not short, 'coverage_short_in': short}


def _pct(x, digits=1) -> str:
    return '-' if x is None or not math.isfinite(x) else f"{x * 100:.{digits}f}"


def _row(case: str, s: dict) -> str:
    if not s['n']:
        return f"| {case} | 0 |" + " - |" * 9
    f20, f3 = s['false_fix_20m'], s['false_fix_3sigma']
    reasons = ', '.join(f"{k} {v}" for k, v in list(s['no_fix_reasons'].items())[:3]) or '-'
    return (f"| {case} | {s['n']} | {_pct(s['fix_rate'])} (>= {_pct(s['fix_rate_lower95'])}) | "
            f"{f20['per_view']['k']} | {_pct(f20['per_view']['rate'], 2)} (<= {_pct(f20['per_view']['upper95'], 2)}) | "
            f"{_pct(f20['per_fix']['rate'], 2)} (<= {_pct(f20['per_fix']['upper95'], 2)}) | "
            f"{f3['per_fix']['k']} | {_pct(f3['per_view']['rate'], 2)} (<= {_pct(f3['per_view']['upper95'], 2)}) | "
            f"{_pct(f3['per_fix']['rate'], 2)} (<= {_pct(f3['per_fix']['upper95'], 2)}) | "
            f"{_pct(s['coverage_2sigma'])} | {reasons} |")


HEADER = ("| case | views | FIX % (95 % lower) | > 20 m | > 20 m % of views (95 % upper) | > 20 m % of fixes (upper) | "
          "> 3σ | > 3σ % of views (upper) | > 3σ % of fixes (upper) | 2σ coverage % | top NO_FIX reasons |\n"
          "|---|---|---|---|---|---|---|---|---|---|---|")


def _verdict_line(v: dict) -> str:
    # The rate target is on the > 20 m false fixes.  Beyond 3 sigma is reported beside it, but a
    # consistent Gaussian covariance puts 1.1 % of fixes there, so 0.1 % is no target for it: what
    # says whether the covariance is honest is the 2-sigma coverage.
    kind = 'false_fix_20m'
    ff = ('NOT met' if not v[kind]['rate_met'] else 'met, and its 95 % bound is within it'
          if v[kind]['bound_within_target'] else 'met, but its 95 % bound is above it')
    cov = 'met in every case' if v['coverage_met'] else f"NOT met in {', '.join(v['coverage_short_in'])}"
    return (f"false fixes > 20 m <= {TARGET_FALSE_FIX_RATE * 100:g} % of views: {ff}; "
            f"2σ coverage >= {TARGET_COVERAGE * 100:g} %: {cov}.")


def _span(seeds) -> str:
    return ', '.join(map(str, seeds)) if len(seeds) < 3 else f"{seeds[0]}-{seeds[-1]}"


def _markdown(r: dict) -> str:
    lines = [f"# Integrity over hard cases ({r['date_utc']} UTC)", '',
             f"`{r['command']}`", '',
             f"Seeds {_span(r['seeds'])} ({len(r['seeds'])} towns; "
             + ('held out: the dev seed ' + str(r['dev_seed']) + ' is not among them' if r['held_out']
                else 'NOT held out: the dev seed is among them') + f"); machine: {r['machine']}.",
             f"A false fix is a FIX more than {r['false_fix_m']:g} m off, or more than 3σ off (Mahalanobis "
             "distance 3 in its horizontal covariance; a consistent covariance still has 1.1 % of fixes "
             "beyond it, so the 0.1 % target is on the > 20 m rate).  Bounds are one-sided 95 % Clopper-Pearson.",
             "The shifted and rotated maps are localized with their declared georeferencing accuracy as "
             "`localizer.sigma_floor_m` (the RMS displacement per axis; README, Covariance), as a user is told "
             "to set it: no single image can see a rigid displacement of the whole map.", '']
    if r['missing_runs']:
        lines += [f"Not run (left out of every figure below): {', '.join(r['missing_runs'])}.", '']
    for preset, p in r['presets'].items():
        lines += [f"## {preset} ({p['views_per_scene']} views per town and case)", '', HEADER]
        lines += [_row(c, s) for c, s in p['by_scene_case'].items()]
        lines += ['', f"Verdict ({preset}): {_verdict_line(p['verdict'])}", '']
    s = r['all_presets']['stats']
    lines += ['## both presets', '', HEADER, _row(OVERALL, s), '',
              f"Verdict (all {s['n']} localized views): {_verdict_line(r['all_presets']['verdict'])}", '']
    return '\n'.join(lines)
