"""The import contracts in setup.cfg hold (layers one-way, no ROS under the node adapters, no tool
entry point importing another, the tool groups layered), checked by import-linter on this tree."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
CONTRACTS = ('layers are one-way', 'the layers under the adapters import no ROS',
             'no tool entry point imports another', 'tool groups are layered')


def test_import_contracts_are_kept():
    exe = Path(sys.executable).with_name('lint-imports')
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get('PYTHONPATH', ''))
    proc = subprocess.run([str(exe), '--no-cache'], cwd=ROOT, env=env, capture_output=True, text=True,
                          timeout=300)
    out = proc.stdout + proc.stderr
    assert proc.returncode == 0, out
    for name in CONTRACTS:
        assert f"{name} KEPT" in out, out
    assert f"Contracts: {len(CONTRACTS)} kept, 0 broken." in out, out


def test_every_tool_entry_point_is_under_the_independence_contract():
    """A subcommand or benchmark module missing from setup.cfg's list would be free to import
    another entry point without the contract noticing."""
    import configparser

    from anyvisloc_ros import cli
    from anyvisloc_ros.tools.bench import cli as bench
    cfg = configparser.ConfigParser()
    cfg.read(ROOT / 'setup.cfg')
    listed = set(cfg['importlinter:contract:tool-entry-points']['modules'].split())
    entry_points = ({m for m, _ in cli.COMMANDS.values()} | set(cli.ROUTES.values())
                    | {m.split(':')[0] for m, _ in bench.BENCHMARKS.values()})   # 'module:variant'
    tools = {m for m in entry_points if m.startswith('anyvisloc_ros.tools.')}
    assert len(tools) >= 15 and tools <= listed, sorted(tools - listed)
