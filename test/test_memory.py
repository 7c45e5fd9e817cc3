"""core.memory: the glibc malloc settings of the localizer process, read back from glibc itself."""
from __future__ import annotations

import json
import os
import platform
import subprocess
import sys

import numpy as np
import pytest

from anyvisloc_ros.core import memory

glibc = pytest.mark.skipif(platform.libc_ver()[0] != 'glibc', reason='glibc malloc only')

_PROBE = """
import json, numpy as np
from anyvisloc_ros.core import memory
applied = memory.configure_malloc()
before = memory.native_heap()
a = np.ones(6 << 20 >> 3)            # 6 MiB: above the fixed threshold, below glibc's 32 MiB cap
held = memory.native_heap()
del a
after = memory.native_heap()
print(json.dumps({'applied': applied, 'before': before, 'held': held, 'after': after}))
"""


def _probe(env_extra: dict) -> dict:
    env = {k: v for k, v in os.environ.items() if not k.startswith('MALLOC_')}
    env.update(env_extra)
    out = subprocess.run([sys.executable, '-c', _PROBE], env=env, capture_output=True, text=True, timeout=60,
                         check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


@glibc
def test_configure_malloc_fixes_the_threshold_and_big_blocks_are_mmapped():
    r = _probe({})
    assert r['applied'] == {'MALLOC_MMAP_THRESHOLD_': memory.MMAP_THRESHOLD}
    # A freed 6 MiB block went back to the kernel: mmapped while held, gone after.
    assert r['held']['mmap_mib'] - r['before']['mmap_mib'] == pytest.approx(6.0, abs=0.1)
    assert r['after']['mmap_mib'] == pytest.approx(r['before']['mmap_mib'], abs=0.1)


@glibc
def test_the_environment_wins_over_configure_malloc():
    assert _probe({'MALLOC_MMAP_THRESHOLD_': '65536'})['applied'] == {}
    assert _probe({'LD_PRELOAD': '/usr/lib/x86_64-linux-gnu/libjemalloc.so.2'})['applied'] == {}


@glibc
def test_native_heap_counts_a_live_array():
    before = memory.native_heap()
    a = np.ones(40 << 20 >> 3)          # 40 MiB: mmapped whatever the threshold
    during = memory.native_heap()
    assert during['in_use_mib'] - before['in_use_mib'] == pytest.approx(40.0, abs=1.0)
    assert during['free_mib'] >= 0
    del a
    assert memory.native_heap()['in_use_mib'] == pytest.approx(before['in_use_mib'], abs=1.0)
