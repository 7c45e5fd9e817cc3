"""The native heap of a long-running process (glibc malloc), ROS-free.

glibc only: elsewhere (musl, macOS) :func:`configure_malloc` changes nothing and
:func:`native_heap` returns NaNs.
"""
from __future__ import annotations

import ctypes
import ctypes.util
import logging
import math
import os

log = logging.getLogger(__name__)

# mallopt(3) parameters
M_MMAP_THRESHOLD = -3

#: A fixed threshold: blocks from 1 MiB up (images, feature maps, similarity matrices) are mmap'ed
#: and go back to the kernel when freed.  glibc's default threshold rises to the largest block
#: freed so far (up to 32 MiB), after which those blocks come from the arenas and their holes stay.
MMAP_THRESHOLD = 1 << 20


class _Mallinfo2(ctypes.Structure):
    _fields_ = [(name, ctypes.c_size_t) for name in
                ('arena', 'ordblks', 'smblks', 'hblks', 'hblkhd', 'usmblks', 'fsmblks', 'uordblks',
                 'fordblks', 'keepcost')]


def _libc():
    try:
        libc = ctypes.CDLL(ctypes.util.find_library('c') or 'libc.so.6')
        libc.mallopt, libc.mallinfo2  # noqa: B018 -- glibc >= 2.33 has both
    except (OSError, AttributeError):
        return None
    libc.mallinfo2.restype = _Mallinfo2
    libc.mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    return libc


_LIBC = _libc()


def configure_malloc(mmap_threshold: int = MMAP_THRESHOLD) -> dict[str, int]:
    """Keep glibc malloc from holding freed big blocks in a long-running process; call it first
    thing in ``main``.

    Returns the settings applied: empty when not glibc, or when the environment already sets
    ``MALLOC_MMAP_THRESHOLD_`` or preloads another allocator (those win).
    """
    if _LIBC is None:
        log.info('malloc settings left alone: not glibc')
        return {}
    if 'MALLOC_MMAP_THRESHOLD_' in os.environ or 'malloc' in os.environ.get('LD_PRELOAD', ''):
        return {}
    if _LIBC.mallopt(M_MMAP_THRESHOLD, int(mmap_threshold)) != 1:
        log.warning('mallopt(M_MMAP_THRESHOLD=%d) refused', mmap_threshold)
        return {}
    return {'MALLOC_MMAP_THRESHOLD_': int(mmap_threshold)}


def native_heap() -> dict[str, float]:
    """glibc's view of the heap (MiB): ``in_use`` (allocated), ``free`` (held, not in use), ``mmap``."""
    if _LIBC is None:
        return {'in_use_mib': math.nan, 'free_mib': math.nan, 'mmap_mib': math.nan}
    m = _LIBC.mallinfo2()
    mib = 1 << 20
    return {'in_use_mib': (m.uordblks + m.hblkhd) / mib, 'free_mib': m.fordblks / mib, 'mmap_mib': m.hblkhd / mib}

