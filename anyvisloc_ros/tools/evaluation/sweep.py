"""``anyvisloc sweep GRID.yaml``: a grid of config overrides run over the same samples, one
comparison table (docs/design.md, Evaluation).

The grid file::

    scenes: ../evaldata/town_heldout    # optional; relative to this file; the SCENES argument wins
    base:                               # what every run starts from (all optional)
      preset: fast
      config: my.yaml                   # relative to this file
      set: {gallery.cache_dir: /shared/cache}
    grid:                               # every combination of these values is one run
      preset: [fast, accurate]
      localizer.top_n: [3, 5]
    runs:                               # and/or runs named one by one
      - {name: strict, set: {localizer.gates.min_inliers: 40}}

A grid run is named after its values (``preset=fast,localizer.top_n=3``).  The runs go one after
another, each over all the samples: on Ray workers with ``--ray`` (a fresh set of workers per run,
as each loads its own config's models), else in this process.  Each run writes its usual report
into ``OUT/<run name>/``; ``OUT/compare.md``, ``compare.csv`` and ``compare.json`` put them side
by side (``evaluate --compare`` is the two-run case).  A rerun into the same ``--out`` skips every
sample already done, run by run.
"""
from __future__ import annotations

import itertools
import json
import logging
import re
import sys
from pathlib import Path

import yaml

from anyvisloc_ros.config import Config
from anyvisloc_ros.errors import AnyVisLocError, ConfigError
from anyvisloc_ros.tools.common.runner import config_from_args
from anyvisloc_ros.tools.evaluation.evaljob import RunSpec, add_run_arguments, evaluate_samples, run_options

__all__ = ['configure', 'read_grid', 'run']

_TOP = {'scenes', 'base', 'grid', 'runs'}
_RUN = {'name', 'preset', 'config', 'set'}


def configure(p):
    p.add_argument('grid', help='the grid YAML (scenes, base, grid, runs)')
    p.add_argument('scenes', nargs='?', help="scene folder or root (default: the grid file's scenes)")
    add_run_arguments(p)


def _sets(path: Path, where: str, value) -> list[str]:
    if value is None:
        return []
    if isinstance(value, dict):
        return [f"{k}={json.dumps(v)}" for k, v in value.items()]
    if isinstance(value, list) and all(isinstance(s, str) for s in value):
        return list(value)
    raise ConfigError(f"{path} [{where}.set]: a mapping of config leaves, or a list of key=value")


def _run_entry(path: Path, where: str, entry, allowed: set) -> dict:
    if not isinstance(entry, dict):
        raise ConfigError(f"{path} [{where}]: must be a mapping")
    unknown = set(entry) - allowed
    if unknown:
        raise ConfigError(f"{path} [{where}]: unknown keys {sorted(unknown)} (known: {sorted(allowed)})")
    return entry


def _safe_name(name: str) -> str:
    """A run name that is also a folder name."""
    return re.sub(r'[^A-Za-z0-9._=,+-]', '_', name)


def _config(path: Path, where: str, preset, cfg_path, sets) -> Config:
    try:
        return config_from_args(preset, cfg_path, sets)
    except ConfigError as e:
        raise ConfigError(f"{path} [{where}]: {e}") from None


def read_grid(path) -> tuple[list[RunSpec], Path | None]:
    """The runs a grid file names, and its scenes (None if it names none)."""
    path = Path(path)
    try:
        doc = yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError) as e:
        raise ConfigError(f"{path}: cannot read the grid ({e})") from None
    doc = _run_entry(path, 'top level', doc if doc is not None else {}, _TOP)
    here = path.parent
    base = _run_entry(path, 'base', doc.get('base') or {}, _RUN - {'name'})
    base_cfg = str(here / base['config']) if base.get('config') else None
    base_sets = _sets(path, 'base', base.get('set'))
    specs = []
    grid = doc.get('grid') or {}
    if not isinstance(grid, dict) or not all(isinstance(v, list) and v for v in grid.values()):
        raise ConfigError(f"{path} [grid]: a mapping of config leaf (or preset) -> non-empty list of values")
    if grid:
        keys = list(grid)
        for values in itertools.product(*(grid[k] for k in keys)):
            combo = dict(zip(keys, values))
            preset = combo.pop('preset', base.get('preset'))
            name = ','.join(f"{k}={v}" for k, v in zip(keys, values))
            specs.append(RunSpec(_safe_name(name), _config(path, name, preset, base_cfg,
                                                           base_sets + _sets(path, 'grid', combo))))
    for i, entry in enumerate(doc.get('runs') or []):
        entry = _run_entry(path, f"runs[{i}]", entry, _RUN)
        if not entry.get('name'):
            raise ConfigError(f"{path} [runs[{i}].name]: each listed run needs a name")
        cfg_path = str(here / entry['config']) if entry.get('config') else base_cfg
        specs.append(RunSpec(_safe_name(str(entry['name'])), _config(
            path, f"runs[{i}]", entry.get('preset', base.get('preset')), cfg_path,
            base_sets + _sets(path, f"runs[{i}]", entry.get('set')))))
    if not specs:
        raise ConfigError(f"{path}: names no runs (give grid: and/or runs:)")
    names = [s.name for s in specs]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise ConfigError(f"{path}: run names must differ, {dup} repeat")
    scenes = doc.get('scenes')
    return specs, (here / scenes if scenes else None)


def run(args) -> int:
    logging.basicConfig(level=logging.INFO, format='%(levelname)s %(name)s: %(message)s')
    try:
        opts = run_options(args)
        specs, grid_scenes = read_grid(args.grid)
        root = Path(args.scenes) if args.scenes else grid_scenes
        if root is None:
            print("anyvisloc sweep: give SCENES or scenes: in the grid file", file=sys.stderr)
            return 2
        out = evaluate_samples('anyvisloc sweep', root, specs, args, opts, compare=True)
        if out is None:
            return 2
    except AnyVisLocError as e:
        print(f"anyvisloc sweep: {e}", file=sys.stderr)
        return 2
    print(f"report: {out} ({len(specs)} runs; compare.md, compare.csv)")
    return 0
