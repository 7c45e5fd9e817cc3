"""Shared strategies and checks of the fuzz tests (not a test module).

Byte mutations damage a real file the way disks, copies and downloads do: truncation, flipped
bits, overwritten runs.  Array strategies give the wrong dtypes, wrong shapes and non-finite
values a field can arrive with.  :func:`peak_bytes` measures what a reader allocated, so a test
can show that a header claiming terabytes is refused before anything is allocated.
"""
from __future__ import annotations

import tracemalloc
from contextlib import contextmanager

import numpy as np
from hypothesis import strategies as st

#: A reader may allocate about this much while refusing a file that claims a huge size.
REFUSAL_MEMORY_BYTES = 64 << 20


@st.composite
def mutated(draw, raw: bytes) -> bytes:
    """``raw`` truncated, with bits flipped, or with a run overwritten (one to three edits)."""
    data = bytearray(raw)
    for _ in range(draw(st.integers(1, 3))):
        if not data:
            break
        kind = draw(st.sampled_from(['truncate', 'flip', 'flip', 'overwrite']))
        if kind == 'truncate':
            del data[draw(st.integers(0, len(data) - 1)):]
        elif kind == 'flip':
            i = draw(st.integers(0, len(data) - 1))
            data[i] ^= 1 << draw(st.integers(0, 7))
        else:
            i = draw(st.integers(0, len(data) - 1))
            run = draw(st.binary(min_size=1, max_size=16))
            data[i:i + len(run)] = run
    return bytes(data)


DTYPES = ['uint8', 'int8', 'int16', 'uint16', 'int32', 'int64', 'float16', 'float32', 'float64', 'complex64',
          'bool', '<U3', 'S4', 'datetime64[s]']


@st.composite
def odd_arrays(draw, max_side: int = 6) -> np.ndarray:
    """Any small array: a dtype from :data:`DTYPES`, 0 to 4 dimensions (some of them empty), filled
    by repeating a few drawn values; floating values include NaN, +-inf and huge magnitudes."""
    dtype = np.dtype(draw(st.sampled_from(DTYPES)))
    shape = tuple(draw(st.lists(st.integers(0, max_side), min_size=0, max_size=4)))
    if dtype.kind in 'fc':
        pool = [0.0, 1.0, -1.0, 0.5, 3.0, 1e308, -1e308, np.nan, np.inf, -np.inf]
    elif dtype.kind in 'iu':
        info = np.iinfo(dtype)
        pool = [0, 1, 2, 3, int(info.max), int(info.min)]
    elif dtype.kind == 'b':
        pool = [False, True]
    else:
        return np.zeros(shape, dtype=dtype) if dtype.kind == 'M' else np.full(shape, 'ab', dtype=dtype)
    vals = draw(st.lists(st.sampled_from(pool), min_size=1, max_size=8))
    with np.errstate(over='ignore', invalid='ignore'):
        return np.resize(np.array(vals).astype(dtype), shape)


def finite_floats(lo: float = -1e6, hi: float = 1e6):
    return st.floats(lo, hi, allow_nan=False, allow_infinity=False)


#: Floats as outside data carries them: ordinary, zero, huge, NaN and the infinities.
any_floats = st.one_of(finite_floats(), st.sampled_from([0.0, -0.0, 1e308, -1e308, np.nan, np.inf, -np.inf]))


class Peak:
    bytes = 0


@contextmanager
def peak_bytes():
    """``with peak_bytes() as peak:`` ...; afterwards ``peak.bytes`` is the most the block had
    allocated (tracemalloc sees numpy's buffers as well as Python objects)."""
    peak = Peak()
    tracemalloc.start()
    try:
        yield peak
    finally:
        peak.bytes = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()


def npy_header(shape, dtype='<f8') -> bytes:
    """A version-1.0 ``.npy`` header that declares ``shape`` (the data need not follow)."""
    header = repr({'descr': dtype, 'fortran_order': False, 'shape': tuple(shape)}).encode('latin1')
    pad = 64 - (10 + len(header) + 1) % 64
    header += b' ' * pad + b'\n'
    return b'\x93NUMPY\x01\x00' + len(header).to_bytes(2, 'little') + header


def json_paths(value, prefix=()):
    """Every key path of a JSON-like value (dicts and lists), the root first."""
    yield prefix
    if isinstance(value, dict):
        for k, v in value.items():
            yield from json_paths(v, prefix + (k,))
    elif isinstance(value, list):
        for i, v in enumerate(value):
            yield from json_paths(v, prefix + (i,))
