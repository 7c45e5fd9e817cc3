"""Run a config over AnyVisLoc samples in this process: what ``anyvisloc evaluate`` and the
benchmarks share besides the report (docs/design.md, Replay and evaluation)."""
from __future__ import annotations

import logging
import time
from dataclasses import asdict
from pathlib import Path

import yaml

from anyvisloc_ros.config import ConfigError, Config, build_config, load_yaml, unflatten
from anyvisloc_ros.core.localizer import Frame
from anyvisloc_ros.core.pipeline import make_localizer
from anyvisloc_ros.data.anyvisloc import AnyVisLocFormatError, find_scenes, iter_samples, open_scene
from anyvisloc_ros.data.maps import open_map, resolve_map
from anyvisloc_ros.data.priors import PriorNoise, make_prior
from anyvisloc_ros.tools.report import SampleRecord, score_sample, summarize

__all__ = ['collect_sample_paths', 'config_from_args', 'run_config']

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


def run_config(name: str, cfg: Config, scenes, *, map_arg: str | None, mode: str, noise: PriorNoise,
               altitude_ref: str = 'datum', progress: bool = True, localizers: dict | None = None):
    """Localize and score every sample -> (records, summary, bad samples, last map).

    ``localizers`` (map path -> (refmap, Localizer)) lets a caller that runs one config many times
    (the prior-noise study) build each map's gallery and models once."""
    from tqdm import tqdm  # noqa: PLC0415 - progress bars only where a run shows them

    records: list[SampleRecord] = []
    bad: list[dict] = []
    refmap = None
    for scene_dir, paths in scenes:
        map_path = resolve_map(scene_dir, map_arg)
        t0 = time.perf_counter()
        key = (str(map_path), mode)
        if localizers is not None and key in localizers:
            refmap, loc = localizers[key]
        else:
            refmap = open_map(map_path, mode)
            loc = make_localizer(refmap, cfg, progress=progress)
            if localizers is not None:
                localizers[key] = (refmap, loc)
        build_s = time.perf_counter() - t0
        rng = noise.rng()
        for path, item in tqdm(iter_samples(paths), total=len(paths), desc=f"{name} {scene_dir.name}",
                               disable=not progress, unit='img'):
            if isinstance(item, AnyVisLocFormatError):
                log.warning("skipping %s: %s", path, item)
                bad.append({'sample': str(path), 'reason': 'bad_sample', 'detail': str(item)})
                continue
            loc.reset()  # dataset samples are independent views, not a trajectory
            prior = make_prior(item, refmap, noise, rng, altitude_ref)
            res = loc.localize(Frame(image=item.image, camera=item.camera, stamp=0.0), prior)
            records.append(score_sample(item, res, loc, refmap))
        log.info("%s: gallery ready in %.1f s (%d tiles)", scene_dir, build_s, len(loc.gallery))
    summary = summarize(records, cfg, {'name': name, 'bad_samples': len(bad),
                                       'prior_noise': asdict(noise), 'map_mode': mode,
                                       'altitude_ref': altitude_ref})
    return records, summary, bad, refmap
