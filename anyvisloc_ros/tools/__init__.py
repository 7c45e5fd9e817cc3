"""The ``anyvisloc`` command-line tools, one subpackage per concern (docs/design.md, Layers).

From the top down, each imports only the ones below it (setup.cfg, contract "tool groups are
layered"): :mod:`.bench` (the benchmarks); :mod:`.demo` (the demo scene and ``anyvisloc demo``);
:mod:`.evaluation`, :mod:`.replay`, :mod:`.export` and :mod:`.gallery`, which do not import each
other; :mod:`.flight` (the flight metrics); :mod:`.common` (what several groups share: scoring and
the report, the in-process runner, bag reading, DDS domains).  The subcommand modules are named as
strings in :mod:`anyvisloc_ros.cli` and :mod:`.bench.cli`, and none imports another.
"""

__all__ = ['bench', 'common', 'demo', 'evaluation', 'export', 'flight', 'gallery', 'replay']
