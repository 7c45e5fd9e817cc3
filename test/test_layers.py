"""The import contracts in setup.cfg hold (layers one-way, no ROS under the node adapters, no tool
entry point importing another), checked by import-linter on this tree."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
CONTRACTS = ('layers are one-way', 'the layers under the adapters import no ROS',
             'no tool entry point imports another')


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
