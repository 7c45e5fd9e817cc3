"""One evaluation job: a list of configs run over the same samples into a run folder, serially or
on Ray workers, resumable (docs/design.md, Evaluation).  Shared by ``anyvisloc evaluate`` (one
config, or two with ``--compare``) and ``anyvisloc sweep`` (a grid of them).

Each config's report (``summary.json``, ``samples.csv``, ``failed.jsonl``, plots) is written from
its ``records.jsonl`` checkpoint, in the serial sample order, so a Ray run, a serial run and a
resumed run of the same samples write the same rows.  With more than one config, each gets a
sub-folder and ``compare.md`` / ``compare.csv`` / ``compare.json`` put them side by side.
"""
from __future__ import annotations

import logging
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

from anyvisloc_ros.config import Config, to_dict
from anyvisloc_ros.data.maps import open_map, resolve_map
from anyvisloc_ros.data.priors import PriorNoise
from anyvisloc_ros.errors import ConfigError
from anyvisloc_ros.tools.common.report import (compare_csv, compare_table, print_summary, summarize, write_json,
                                               write_report)
from anyvisloc_ros.tools.common.runner import RunOptions, SampleWorker, collect_sample_paths, plan_jobs, run_extra
from anyvisloc_ros.tools.evaluation.checkpoint import Checkpoint
from anyvisloc_ros.tools.evaluation.integrity import annotate_run
from anyvisloc_ros.tools.evaluation.ray_eval import INSTALL_HINT, RayPool, ray_installed

__all__ = ['RunSpec', 'add_run_arguments', 'default_out', 'evaluate_run', 'evaluate_runs', 'open_pool',
           'run_options']

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class RunSpec:
    """A config to run and the name its report and table column carry."""

    name: str
    cfg: Config


def add_run_arguments(p) -> None:
    """The options every evaluation command takes besides its configs."""
    p.add_argument('--map', help='reference scene folder / reference JSON / ortho GeoTIFF (default: from the samples)')
    p.add_argument('--mode', default='aerial', choices=('aerial', 'satellite'), help='reference map mode')
    p.add_argument('--limit', type=int, help='at most this many samples')
    p.add_argument('--out', default=None,
                   help='run folder (default runs/<timestamp>); a rerun into it skips the samples already done')
    p.add_argument('--prior-noise', type=float, nargs=3, default=(0.0, 0.0, 0.0),
                   metavar=('YAW_DEG', 'PITCH_DEG', 'ALT_M'),
                   help='Gaussian sigma added to the priors (each sample seeded from --seed and its place in its scene)')
    p.add_argument('--position-prior', type=float, default=-1.0, metavar='SIGMA_M',
                   help='give a position prior with this sigma (default: none, search the whole map)')
    p.add_argument('--altitude-ref', default='datum', choices=('datum', 'agl'))
    p.add_argument('--seed', type=int, default=0)
    p.add_argument('--ray', nargs='?', const='', default=None, metavar='ADDRESS',
                   help="spread the samples over Ray workers: a private local Ray instance, or join the cluster "
                        "at ADDRESS ('auto': the one on this node).  Needs pip install '.[scale]'")
    p.add_argument('--workers', type=int, help='--ray: worker actors (default: one per worker-cpus CPUs)')
    p.add_argument('--worker-cpus', type=float, default=1.0, help='--ray: CPUs each worker reserves')
    p.add_argument('--no-progress', action='store_true')


def run_options(args) -> RunOptions:
    noise = PriorNoise(*args.prior_noise, position_m=args.position_prior, seed=args.seed)
    return RunOptions(map_arg=args.map, mode=args.mode, noise=noise, altitude_ref=args.altitude_ref)


def default_out(args) -> Path:
    return Path(args.out or f"runs/{time.strftime('%Y%m%d-%H%M%S')}")


def open_pool(args) -> RayPool | None:
    """The Ray pool ``--ray`` asks for, or None without it; ConfigError with
    :data:`INSTALL_HINT` when Ray is not installed."""
    if args.ray is None:
        return None
    if not ray_installed():
        raise ConfigError(f"--ray: {INSTALL_HINT}")
    return RayPool(args.ray or None, workers=args.workers, worker_cpus=args.worker_cpus)


def _header(cfg: Config, opts: RunOptions) -> dict:
    return {'config': to_dict(cfg), 'map': opts.map_arg, 'mode': opts.mode, 'altitude_ref': opts.altitude_ref,
            'prior_noise': asdict(opts.noise)}


def evaluate_run(spec: RunSpec, scenes, out_dir: Path, opts: RunOptions, pool: RayPool | None = None,
                 progress: bool = True) -> dict:
    """Run ``spec`` over every sample not yet in ``out_dir``'s checkpoint, then write the report
    of all of them -> the summary."""
    from tqdm import tqdm  # noqa: PLC0415 - progress bars only where a run shows them

    jobs = plan_jobs(scenes)
    ckpt = Checkpoint(out_dir, _header(spec.cfg, opts))
    pending = [j for j in jobs if j not in ckpt]
    maps: dict = {}
    bar = tqdm(total=len(jobs), initial=len(jobs) - len(pending), desc=spec.name, unit='img', disable=not progress,
               smoothing=0.05)

    def done(outcome):
        ckpt.add(outcome)
        bar.update()

    try:
        if pending and pool is not None:
            maps = pool.start(spec.cfg, opts, sorted({j.scene_dir for j in pending}), progress)
            try:
                pool.run(pending, done)
            finally:
                pool.stop()
        elif pending:
            worker = SampleWorker(spec.cfg, opts, progress=progress)
            for job in pending:
                done(worker.run(job))
            maps = {k: refmap for k, (refmap, _) in worker.localizers.items()}
    finally:
        bar.close()
        ckpt.close()
    # Every report row comes from the checkpoint, whoever computed it: one form for all runs.
    outcomes = [ckpt.outcome(j) for j in jobs]
    records = [o.record for o in outcomes if o.record is not None]
    bad = [o.bad for o in outcomes if o.record is None]
    retried = [{'sample_id': o.record.sample_id if o.record else o.bad['sample'], 'sample': o.job.key,
                'reason': 'retried', 'attempts': o.attempts,
                'detail': 'a worker died while holding it; it was run again elsewhere'}
               for o in outcomes if o.attempts > 1 and (o.bad or {}).get('reason') != 'worker_died']
    summary = summarize(records, spec.cfg, run_extra(spec.name, len(bad), opts))
    annotate_run(records, scenes, bad, summary)   # per hard case, where the samples have them
    refmap = None
    if jobs:
        map_key = (str(resolve_map(jobs[-1].scene_dir, opts.map_arg)), opts.mode)
        refmap = maps[map_key] if map_key in maps else open_map(*map_key)
    write_report(out_dir, records, summary, refmap, bad + retried)
    return summary


def evaluate_runs(specs: list[RunSpec], scenes, out: Path, opts: RunOptions, pool: RayPool | None = None,
                  progress: bool = True, compare: bool | None = None) -> list[dict]:
    """Every config over the same samples.  ``compare`` (default: more than one config) -> each in
    its sub-folder, and the comparison files."""
    compare = len(specs) > 1 if compare is None else compare
    summaries = []
    for spec in specs:
        summary = evaluate_run(spec, scenes, out / spec.name if compare else out, opts, pool, progress)
        print_summary(summary)
        summaries.append(summary)
    if compare:
        table = compare_table(*summaries)
        (out / 'compare.md').write_text(table)
        compare_csv(out / 'compare.csv', summaries)
        write_json(out / 'compare.json', summaries)
        print(table)
    return summaries


def evaluate_samples(prog: str, root: Path, specs: list[RunSpec], args, opts: RunOptions,
                     compare: bool | None = None) -> Path | None:
    """What ``evaluate`` and ``sweep`` share: collect the samples under ``root`` and run every config
    over them (on Ray when ``args`` asks), into :func:`default_out`; None, after saying so, when
    there is no sample."""
    scenes = collect_sample_paths(root, args.limit)
    if not any(p for _, p in scenes):
        print(f"{prog}: no samples under {root}", file=sys.stderr)
        return None
    out = default_out(args)
    pool = open_pool(args)
    try:
        evaluate_runs(specs, scenes, out, opts, pool, progress=not args.no_progress, compare=compare)
    finally:
        if pool is not None:
            pool.shutdown()
    return out
