"""Run a config over AnyVisLoc samples in this process: what ``anyvisloc evaluate`` (serial and on
Ray workers) and the benchmarks share besides the report (docs/design.md, Replay and evaluation).

The unit of work is one :class:`SampleJob`; a :class:`SampleWorker` turns it into an
:class:`Outcome`.  A sample's outcome depends on the sample alone (its prior noise is seeded from
its place in its scene), so any worker may run any sample in any order and the run is the same.
"""
from __future__ import annotations

import logging
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import yaml

from anyvisloc_ros.config import ConfigError, Config, build_config, load_yaml, unflatten
from anyvisloc_ros.core.localizer import Frame, Localizer
from anyvisloc_ros.core.pipeline import make_localizer
from anyvisloc_ros.core.refmap import ReferenceMap
from anyvisloc_ros.data.anyvisloc import AnyVisLocFormatError, find_scenes, open_scene, read_sample
from anyvisloc_ros.data.maps import open_map, resolve_map
from anyvisloc_ros.data.priors import PriorNoise, make_prior
from anyvisloc_ros.tools.common.report import SampleRecord, score_sample, summarize

__all__ = ['Outcome', 'RunOptions', 'SampleJob', 'SampleWorker', 'collect_sample_paths', 'config_from_args',
           'plan_jobs', 'run_config', 'run_extra']

log = logging.getLogger(__name__)


def config_from_args(preset: str | None, config_path: str | None, sets: list[str]) -> Config:
    """The config of a command line: a preset, then a YAML file, then ``--set key=value`` leaves."""
    layers = []
    if config_path:
        layers.append(load_yaml(config_path))
    flat = {}
    for s in sets or []:
        if '=' not in s:
            raise ConfigError(f"--set expects key=value, got {s!r}")
        k, v = s.split('=', 1)
        flat[k.strip()] = yaml.safe_load(v)
    if flat:
        layers.append(unflatten(flat))
    return build_config(*layers, preset=preset)


def collect_sample_paths(root: Path, limit: int | None) -> list[tuple[Path, list[Path]]]:
    """(scene folder, its sample paths) for a scene folder or a root of several."""
    out = []
    for scene_dir in find_scenes(root):
        paths = open_scene(scene_dir).sample_paths
        out.append((scene_dir, paths))
    if limit:
        left = limit
        trimmed = []
        for d, p in out:
            trimmed.append((d, p[:left]))
            left -= len(trimmed[-1][1])
            if left <= 0:
                break
        out = trimmed
    return out


@dataclass(frozen=True)
class RunOptions:
    """How samples are turned into priors and which map they are matched against (the options of
    a run besides its config)."""

    map_arg: str | None = None
    mode: str = 'aerial'
    noise: PriorNoise = PriorNoise()
    altitude_ref: str = 'datum'


@dataclass(frozen=True)
class SampleJob:
    """One sample to localize: ``index`` orders the whole job's outcomes (the serial order),
    ``scene_index`` is its place in its scene and seeds its prior noise."""

    index: int
    scene_dir: Path
    path: Path
    scene_index: int

    @property
    def key(self) -> str:
        """What names the sample in a checkpoint (absolute, so a rerun from another folder matches)."""
        return str(self.path.absolute())


@dataclass
class Outcome:
    """A job's result: a scored ``record``, or ``bad`` (a failed.jsonl entry) when the sample file
    could not be used.  ``attempts`` > 1: a worker died while holding it and it was run again."""

    job: SampleJob
    record: SampleRecord | None = None
    bad: dict | None = None
    attempts: int = 1


def plan_jobs(scenes) -> list[SampleJob]:
    """The jobs of ``collect_sample_paths`` output, in the serial order."""
    jobs = []
    for scene_dir, paths in scenes:
        for i, path in enumerate(paths):
            jobs.append(SampleJob(index=len(jobs), scene_dir=Path(scene_dir), path=Path(path), scene_index=i))
    return jobs


class SampleWorker:
    """Localizes and scores single samples with one config.  A map's localizer (models and
    gallery) is made on its first sample and kept while the samples are of that map: jobs come
    scene by scene, and a gallery can be a gigabyte, so only the current one stays in memory.
    ``localizers`` (map key -> (refmap, Localizer)), a caller's dict, keeps every map's instead,
    for a caller that runs one config many times (the prior-noise study)."""

    def __init__(self, cfg: Config, opts: RunOptions, *, progress: bool = False, localizers: dict | None = None):
        self.cfg = cfg
        self.opts = opts
        self.progress = progress
        self._keep_all = localizers is not None
        self.localizers = {} if localizers is None else localizers

    def localizer(self, scene_dir: Path) -> tuple[ReferenceMap, Localizer]:
        map_path = resolve_map(Path(scene_dir), self.opts.map_arg)
        key = (str(map_path), self.opts.mode)
        if key not in self.localizers:
            if not self._keep_all:
                self.localizers.clear()
            t0 = time.perf_counter()
            refmap = open_map(map_path, self.opts.mode)
            loc = make_localizer(refmap, self.cfg, progress=self.progress)
            self.localizers[key] = (refmap, loc)
            log.info("%s: gallery ready in %.1f s (%d tiles)", map_path, time.perf_counter() - t0, len(loc.gallery))
        return self.localizers[key]

    def run(self, job: SampleJob) -> Outcome:
        refmap, loc = self.localizer(job.scene_dir)
        try:
            sample = read_sample(job.path)
        except AnyVisLocFormatError as e:
            log.warning("skipping %s: %s", job.path, e)
            return Outcome(job, bad={'sample': str(job.path), 'reason': 'bad_sample', 'detail': str(e)})
        loc.reset()  # dataset samples are independent views, not a trajectory
        prior = make_prior(sample, refmap, self.opts.noise, self.opts.noise.rng(job.scene_index),
                           self.opts.altitude_ref)
        res = loc.localize(Frame(image=sample.image, camera=sample.camera, stamp=0.0), prior)
        return Outcome(job, record=score_sample(sample, res, loc, refmap))


def run_extra(name: str, n_bad: int, opts: RunOptions) -> dict:
    """The run facts ``summary.json`` carries besides the metrics."""
    return {'name': name, 'bad_samples': n_bad, 'prior_noise': asdict(opts.noise), 'map_mode': opts.mode,
            'altitude_ref': opts.altitude_ref}


def run_config(name: str, cfg: Config, scenes, *, map_arg: str | None, mode: str, noise: PriorNoise,
               altitude_ref: str = 'datum', progress: bool = True, localizers: dict | None = None):
    """Localize and score every sample in this process -> (records, summary, bad samples, last map).

    ``localizers`` (map key -> (refmap, Localizer)) lets a caller that runs one config many times
    (the prior-noise study) build each map's gallery and models once."""
    from tqdm import tqdm  # noqa: PLC0415 - progress bars only where a run shows them

    opts = RunOptions(map_arg=map_arg, mode=mode, noise=noise, altitude_ref=altitude_ref)
    worker = SampleWorker(cfg, opts, progress=progress, localizers=localizers)
    records: list[SampleRecord] = []
    bad: list[dict] = []
    refmap = None
    for job in tqdm(plan_jobs(scenes), desc=name, disable=not progress, unit='img'):
        out = worker.run(job)
        refmap = worker.localizer(job.scene_dir)[0]
        if out.record is not None:
            records.append(out.record)
        else:
            bad.append(out.bad)
    summary = summarize(records, cfg, run_extra(name, len(bad), opts))
    return records, summary, bad, refmap
