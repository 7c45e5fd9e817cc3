"""``anyvisloc bench`` -- the benchmark dispatcher.

Each benchmark is a module (:data:`BENCHMARKS`: name -> module path, optionally ``:suffix`` for a
``configure_<suffix>`` / ``run_<suffix>`` pair) defining ``configure(parser)`` and
``run(args) -> int``.  Modules are named as strings, so no benchmark imports another.
"""
from __future__ import annotations

import argparse
import importlib
import sys
from typing import Callable

__all__ = ['BENCHMARKS', 'configure', 'run']

#: benchmark name -> (module[:suffix], help)
BENCHMARKS: dict[str, tuple[str, str]] = {
    'models': ('anyvisloc_ros.tools.bench.models', 'latency of each extractor and matcher'),
    'localizer': ('anyvisloc_ros.tools.bench.localizer', 'end-to-end localizer latency and accuracy'),
    'prior-noise': ('anyvisloc_ros.tools.bench.prior_noise', 'accuracy under attitude-prior noise'),
    'gallery-memory': ('anyvisloc_ros.tools.bench.gallery', 'peak memory building the gallery of a huge map'),
    'onnx-memory': ('anyvisloc_ros.tools.bench.gallery:onnx', 'onnxruntime memory over hundreds of input shapes'),
    'latency': ('anyvisloc_ros.tools.bench.latency', 'per-frame latency over DDS beside in-process, same frames'),
    'soak': ('anyvisloc_ros.tools.bench.soak', 'a bag looped through the real nodes: RSS, fds, threads, latency'),
    'ray-overhead': ('anyvisloc_ros.tools.bench.ray', 'what Ray adds per sample of evaluate --ray (no localization)'),
    'integrity': ('anyvisloc_ros.tools.bench.integrity', 'false fixes and covariance coverage over the hard cases'),
    'city': ('anyvisloc_ros.tools.bench.city', 'a 40000 px city map: gallery build and localizer memory and start-up'),
    'compass': ('anyvisloc_ros.tools.bench.compass', 'flights flown again with compass errors, shipped defaults'),
    'scale': ('anyvisloc_ros.tools.bench.scale', 'per-frame time and memory against the number of tiles (1k-100k)'),
}


def configure(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest='benchmark', metavar='BENCHMARK')
    for name, (target, help_text) in BENCHMARKS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        p.set_defaults(_bench=name)
        _bench_module(target)[0](p)


def _bench_module(target: str) -> tuple[Callable, Callable]:
    module, _, suffix = target.partition(':')
    m = importlib.import_module(module)
    if suffix:
        return getattr(m, f'configure_{suffix}'), getattr(m, f'run_{suffix}')
    return m.configure, m.run


def run(args) -> int:
    name = getattr(args, '_bench', None)
    if not name:
        print("anyvisloc bench: name a benchmark: " + ', '.join(BENCHMARKS), file=sys.stderr)
        return 2
    return int(_bench_module(BENCHMARKS[name][0])[1](args) or 0)
