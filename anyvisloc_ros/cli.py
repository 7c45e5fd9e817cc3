"""``anyvisloc`` -- the user CLI.  Each subcommand lives in its own module and is imported lazily,
so a broken optional part never stops the others from running."""
from __future__ import annotations

import argparse
import importlib
import sys

# subcommand -> module.  Each module defines ``configure(parser)`` and ``run(args) -> int``.
COMMANDS = {
    'synth': ('anyvisloc_ros.data.synthetic.cli', 'generate a synthetic town scene and views'),
    'export-models': ('anyvisloc_ros.tools.export_models', 'export the ONNX models from PyPI weights'),
    'replay': ('anyvisloc_ros.tools.replay', 'convert AnyVisLoc scenes to an MCAP bag'),
    'evaluate': ('anyvisloc_ros.tools.evaluate', 'localize every sample and score it'),
    'calibrate': ('anyvisloc_ros.tools.calibrate', 'refit a covariance-model term on an evaluation run'),
    'bench': ('anyvisloc_ros.tools.bench', 'benchmarks (models, localizer, prior noise)'),
    'demo': ('anyvisloc_ros.tools.demo', 'run the main job on the embedded demo scene'),
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog='anyvisloc', description=__doc__.split('\n')[0])
    sub = parser.add_subparsers(dest='command', metavar='COMMAND')
    for name, (module, help_text) in COMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        p.set_defaults(_module=module)
        try:
            importlib.import_module(module).configure(p)
        except ModuleNotFoundError as e:
            if e.name != module:
                raise
            p.set_defaults(_missing=True)
    return parser


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not args.command:
        parser.print_help()
        return 2
    if getattr(args, '_missing', False):
        print(f"anyvisloc {args.command}: not available in this build", file=sys.stderr)
        return 2
    return int(importlib.import_module(args._module).run(args) or 0)


if __name__ == '__main__':
    sys.exit(main())
