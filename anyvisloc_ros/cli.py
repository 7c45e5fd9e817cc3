"""``anyvisloc`` -- the user CLI.

Each subcommand lives in its own module, named here as a string, so no command module imports
another."""
from __future__ import annotations

import argparse
import importlib
import sys

__all__ = ['COMMANDS', 'ROUTES', 'build_parser', 'main']

# subcommand -> module.  Each module defines ``configure(parser)`` and ``run(args) -> int``.
COMMANDS = {
    'synth': ('anyvisloc_ros.data.synthetic.cli', 'generate a synthetic town scene and views'),
    'export-models': ('anyvisloc_ros.tools.export.models', 'export the ONNX models from PyPI weights'),
    'replay': ('anyvisloc_ros.tools.replay.cli', 'convert AnyVisLoc scenes to an MCAP bag'),
    'evaluate': ('anyvisloc_ros.tools.evaluation.evaluate', 'localize every sample and score it'),
    'sweep': ('anyvisloc_ros.tools.evaluation.sweep', 'run a grid of config overrides over the same samples, one table'),
    'calibrate': ('anyvisloc_ros.tools.evaluation.calibrate', 'refit a covariance-model term on an evaluation run'),
    'gallery-cache': ('anyvisloc_ros.tools.gallery.cache', "list a map's gallery caches; prune those nothing can use"),
    'bench': ('anyvisloc_ros.tools.bench.cli', 'benchmarks (models, localizer, prior noise)'),
    'fly': ('anyvisloc_ros.tools.fly.cli', 'fly a GNSS-denied mission in closed loop with an autopilot in SITL'),
    'demo': ('anyvisloc_ros.tools.demo.cli', 'run the main job on the embedded demo scene'),
}
#: (subcommand, option) -> the module that runs the subcommand when the option is given:
#: ``evaluate --bag`` goes through the real nodes instead of the in-process core.
ROUTES = {('evaluate', 'bag'): 'anyvisloc_ros.tools.evaluation.bag_eval'}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog='anyvisloc', description=__doc__.split('\n')[0])
    sub = parser.add_subparsers(dest='command', metavar='COMMAND')
    for name, (module, help_text) in COMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        p.set_defaults(_module=module)
        importlib.import_module(module).configure(p)
    return parser


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    # The command line as given (a command that re-runs itself elsewhere, as fly in its network
    # namespace, needs it; sys.argv is the host program's when main() is called from Python).
    args._argv = list(sys.argv[1:] if argv is None else argv)
    if not args.command:
        parser.print_help()
        return 2
    module = next((m for (cmd, opt), m in ROUTES.items() if cmd == args.command and getattr(args, opt, None)),
                  args._module)
    return int(importlib.import_module(module).run(args) or 0)


if __name__ == '__main__':
    sys.exit(main())
