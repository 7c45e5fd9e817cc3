"""Reading an ``.npz`` archive from outside, with memory bounded by what the file can hold.

``numpy.load`` allocates the array an entry's header declares before it reads a byte of it, so
a header that says 10^6 x 10^6 (a corrupt or hostile file) asks for terabytes.  Here each
entry's header is read first and checked against the sizes the zip directory gives, and those
against the archive's size: an entry may not claim more bytes than deflate can expand its
compressed bytes into (1032:1), and an array may not claim more bytes than its entry holds.
Memory is then bounded by the entry's data, not by its header (docs/design.md, Bad input).
"""
from __future__ import annotations

import math
import struct
import tokenize
import zipfile
import zlib
from collections.abc import Callable
from pathlib import Path

import numpy as np

__all__ = ['DEFLATE_MAX_RATIO', 'NPY_READ_ERRORS', 'load_npz']

#: The most deflate can expand its input (258-byte matches from 2-bit codes); more is a lie.
DEFLATE_MAX_RATIO = 1032
#: Every way a damaged zip entry or ``.npy`` header fails in zipfile, zlib and numpy.format (which
#: parses the header with ``tokenize`` and ``ast``).
NPY_READ_ERRORS = (OSError, EOFError, ValueError, TypeError, KeyError, IndexError, zipfile.BadZipFile, zlib.error,
                   NotImplementedError, RuntimeError, struct.error, OverflowError, MemoryError, SyntaxError,
                   tokenize.TokenError)
_HEADER_READERS = {(1, 0): np.lib.format.read_array_header_1_0, (2, 0): np.lib.format.read_array_header_2_0}
_NPY_MAGIC = b'\x93NUMPY'

#: ``error(key, problem)`` -> the caller's own exception; ``key`` is None for the whole file.
ErrorFactory = Callable[[str | None, str], Exception]


def load_npz(path, error: ErrorFactory, *, allow_pickle: bool = False, pickle_hint: str = '') -> dict[str, np.ndarray]:
    """Every array of the archive at ``path``, eagerly, so that damage surfaces here.

    Every problem raises ``error(key, problem)``: ``key`` None for the file (missing, not a
    zip, truncated), else the entry's key (unreadable, truncated, a header that claims more than
    the entry holds, an object array when ``allow_pickle`` is False; ``pickle_hint`` is added).
    """
    path = Path(path)
    hint = f"; {pickle_hint}" if pickle_hint else ''
    try:
        size = path.stat().st_size
        zf = zipfile.ZipFile(path)
    except FileNotFoundError:
        raise error(None, "file not found") from None
    except NPY_READ_ERRORS as e:
        raise error(None, _not_a_zip(path, e, allow_pickle, hint)) from None
    out = {}
    with zf:
        for info in zf.infolist():
            key = info.filename[:-4] if info.filename.endswith('.npy') else info.filename
            out[key] = _read_entry(zf, info, key, size, error, allow_pickle, hint)
    return out


def _not_a_zip(path: Path, e: Exception, allow_pickle: bool, hint: str) -> str:
    try:
        with open(path, 'rb') as f:
            head = f.read(8)
    except OSError:
        head = b''
    if head.startswith(_NPY_MAGIC):
        return "is a single .npy array, not an npz archive"
    if head[:1] == b'\x80' and not allow_pickle:
        return f"is a pickle, not an npz archive{hint}"
    return f"not a readable npz archive (truncated or corrupt?): {type(e).__name__}: {e}"


def _read_entry(zf: zipfile.ZipFile, info: zipfile.ZipInfo, key: str, archive_size: int, error: ErrorFactory,
                allow_pickle: bool, hint: str) -> np.ndarray:
    if info.compress_type not in (zipfile.ZIP_STORED, zipfile.ZIP_DEFLATED):
        raise error(key, f"compression method {info.compress_type} is not one numpy writes")
    most = info.compress_size if info.compress_type == zipfile.ZIP_STORED else \
        info.compress_size * DEFLATE_MAX_RATIO + 64
    if info.compress_size > archive_size or info.file_size > most:
        raise error(key, f"the zip directory claims {info.file_size} bytes from {info.compress_size} stored "
                         f"in a {archive_size}-byte file (truncated or corrupt?)")
    try:
        with zf.open(info) as fh:
            version = np.lib.format.read_magic(fh)
            header = _HEADER_READERS.get(version)
            if header is not None:
                shape, _, dtype = header(fh)
                data_bytes = info.file_size - fh.tell()
    except NPY_READ_ERRORS as e:
        raise error(key, _unreadable(e, allow_pickle, hint)) from None
    if header is None:
        raise error(key, f"unsupported .npy format version {version}")
    if dtype.hasobject:
        if not allow_pickle:
            raise error(key, f"is an object array that needs pickle{hint}")
    elif math.prod(shape) * dtype.itemsize > data_bytes:
        raise error(key, f"header says shape {shape} of {dtype} ({math.prod(shape) * dtype.itemsize} bytes) "
                         f"but the entry holds {data_bytes} bytes (truncated or corrupt?)")
    try:
        with zf.open(info) as fh:
            return np.lib.format.read_array(fh, allow_pickle=allow_pickle)
    except NPY_READ_ERRORS as e:
        raise error(key, _unreadable(e, allow_pickle, hint)) from None


def _unreadable(e: Exception, allow_pickle: bool, hint: str) -> str:
    if isinstance(e, ValueError) and 'pickle' in str(e).lower() and not allow_pickle:
        return f"is an object array that needs pickle{hint}"
    return f"unreadable array (truncated or corrupt?): {type(e).__name__}: {e}"
