"""Reading an ``.npz`` archive from outside, with memory bounded by what the file can hold.

``numpy.load`` allocates the array an entry's header declares before it reads a byte of it, so
a header that says 10^6 x 10^6 (a corrupt or hostile file) asks for terabytes.  Here each
entry's header is read first and checked against the sizes the zip directory gives, and those
against the archive's size: an entry may not claim more bytes than deflate can expand its
compressed bytes into (1032:1), and an array may not claim more bytes than its entry holds.
Memory is then bounded by the entry's data, not by its header (docs/design.md, Bad input).

Big entries can instead be memory-mapped (``mmap_keys``, ``mmap_min_bytes``): an uncompressed
(stored) entry is one contiguous run of the file, so ``np.memmap`` opens it where it lies.  Its
bytes are still checked once, streamed through plain reads in bounded chunks (the zip CRC-32 and
the caller's ``check_chunk``), so a mapped entry is refused for the same damage as a read one
while the mapping itself costs no memory until pages are touched (docs/design.md, Gallery cache).
:func:`write_npz` writes such archives, streaming big arrays chunk by chunk.
"""
from __future__ import annotations

import math
import os
import struct
import tempfile
import tokenize
import zipfile
import zlib
from collections.abc import Callable, Iterable
from pathlib import Path

import numpy as np

__all__ = ['DEFLATE_MAX_RATIO', 'NPY_READ_ERRORS', 'StreamedArray', 'load_npz', 'write_npz']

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
#: ``check_chunk(key, values)`` -> what is wrong with these values of a mapped entry, or None.
ChunkCheck = Callable[[str, np.ndarray], str | None]
#: Bytes read at a time while a mapped entry is checked.
_STREAM_BYTES = 16 << 20
_LOCAL_HEADER = struct.Struct('<4s22xHH')   # signature ... name length, extra length


def load_npz(path, error: ErrorFactory, *, allow_pickle: bool = False, pickle_hint: str = '',
             only: Iterable[str] | None = None, mmap_keys: Iterable[str] = (), mmap_min_bytes: int = 0,
             check_chunk: ChunkCheck | None = None, mapped_checked: bool = False) -> dict[str, np.ndarray]:
    """Every array of the archive at ``path`` (or those named in ``only``), checked here, so that
    damage surfaces here.

    Entries in ``mmap_keys`` holding at least ``mmap_min_bytes`` of data, stored uncompressed,
    come back as read-only ``np.memmap`` after their bytes were streamed through the CRC-32 and
    ``check_chunk``; every other entry is read into memory.  With ``mapped_checked`` the caller
    vouches that those bytes already passed (an earlier load of this very file): the mapped
    entries' headers and extents are still checked, their bytes are not read.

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
    wanted = None if only is None else set(only)
    mapped = set(mmap_keys)
    out = {}
    with zf:
        for info in zf.infolist():
            key = info.filename[:-4] if info.filename.endswith('.npy') else info.filename
            if wanted is not None and key not in wanted:
                continue
            if key in mapped and info.compress_type == zipfile.ZIP_STORED and info.file_size >= mmap_min_bytes:
                out[key] = _map_entry(path, info, key, size, error, check_chunk, mapped_checked)
            else:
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


def _map_entry(path: Path, info: zipfile.ZipInfo, key: str, archive_size: int, error: ErrorFactory,
               check_chunk: ChunkCheck | None, checked: bool = False) -> np.ndarray:
    """A stored entry as a read-only memory map, after its bytes passed the CRC and ``check_chunk``
    (unless ``checked``: they passed before)."""
    try:
        with open(path, 'rb') as fh:
            fh.seek(info.header_offset)
            sig, name_len, extra_len = _LOCAL_HEADER.unpack(fh.read(_LOCAL_HEADER.size))
            if sig != b'PK\x03\x04':
                raise zipfile.BadZipFile("bad local file header")
            start = info.header_offset + _LOCAL_HEADER.size + name_len + extra_len
            if start + info.file_size > archive_size:
                raise EOFError(f"the entry ends at byte {start + info.file_size} of a {archive_size}-byte file")
            fh.seek(start)
            version = np.lib.format.read_magic(fh)
            header = _HEADER_READERS.get(version)
            if header is None:
                raise _Refused(f"unsupported .npy format version {version}")
            shape, fortran, dtype = header(fh)
            offset = fh.tell()
            if dtype.hasobject:
                raise _Refused("is an object array that needs pickle")
            nbytes = math.prod(shape) * dtype.itemsize
            if nbytes > start + info.file_size - offset:
                raise _Refused(f"header says shape {shape} of {dtype} ({nbytes} bytes) but the entry holds "
                                 f"{start + info.file_size - offset} bytes (truncated or corrupt?)")
            if checked:
                crc = info.CRC
            else:
                fh.seek(start)
                crc = zlib.crc32(fh.read(offset - start))
                crc = _stream_values(fh, key, dtype, nbytes, crc, check_chunk)
                rest = start + info.file_size - fh.tell()
                crc = zlib.crc32(fh.read(rest), crc) if rest else crc
    except _Refused as e:
        raise error(key, str(e)) from None
    except NPY_READ_ERRORS as e:
        raise error(key, _unreadable(e, False, '')) from None
    if crc != info.CRC:
        raise error(key, f"unreadable array (truncated or corrupt?): CRC-32 {crc:08x} != {info.CRC:08x}")
    if nbytes == 0:
        return np.zeros(shape, dtype)
    return np.memmap(path, dtype=dtype, mode='r', offset=offset, shape=shape, order='F' if fortran else 'C')


def _stream_values(fh, key: str, dtype: np.dtype, nbytes: int, crc: int, check_chunk: ChunkCheck | None) -> int:
    step = max(dtype.itemsize, _STREAM_BYTES // dtype.itemsize * dtype.itemsize)
    buf = bytearray(step)
    left = nbytes
    while left:
        view = memoryview(buf)[:min(step, left)]
        got = fh.readinto(view)
        if got != len(view):
            raise EOFError(f"{left - got} bytes missing")
        crc = zlib.crc32(view, crc)
        problem = None if check_chunk is None else check_chunk(key, np.frombuffer(view, dtype))
        if problem:
            raise _Refused(problem)
        left -= got
    return crc


class _Refused(Exception):
    """A problem found while mapping an entry (numpy's own errors are caught beside it)."""


class StreamedArray:
    """An array :func:`write_npz` writes from ``chunks()``: (rows, ...) pieces of ``dtype`` that
    stack along the first axis to ``shape``."""

    def __init__(self, shape: tuple, dtype, chunks: Callable[[], Iterable[np.ndarray]]):
        self.shape, self.dtype, self.chunks = tuple(int(v) for v in shape), np.dtype(dtype), chunks


def write_npz(path, arrays: dict[str, np.ndarray | StreamedArray]) -> Path:
    """Write an uncompressed ``.npz`` (loadable by ``np.load``, mappable by :func:`load_npz`)
    atomically: a temporary file in the same folder, renamed over ``path`` once complete.  A
    :class:`StreamedArray` is written chunk by chunk, so it never needs to be in memory whole."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, suffix='.tmp.npz')
    os.close(fd)
    try:
        with zipfile.ZipFile(tmp, 'w', compression=zipfile.ZIP_STORED, allowZip64=True) as zf:
            for name, a in arrays.items():
                with zf.open(f"{name}.npy", 'w', force_zip64=True) as fh:
                    if isinstance(a, StreamedArray):
                        _write_streamed(fh, name, a)
                    else:
                        np.lib.format.write_array(fh, np.asanyarray(a), allow_pickle=False)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return path


def _write_streamed(fh, name: str, a: StreamedArray) -> None:
    np.lib.format.write_array_header_1_0(
        fh, {'descr': np.lib.format.dtype_to_descr(a.dtype), 'fortran_order': False, 'shape': a.shape})
    rows, tail = 0, a.shape[1:]
    for c in a.chunks():
        c = np.ascontiguousarray(c, dtype=a.dtype)
        if c.shape[1:] != tail:
            raise ValueError(f"write_npz: {name}: a chunk of shape {c.shape} does not stack to {a.shape}")
        fh.write(memoryview(c).cast('B'))
        rows += len(c)
    if rows != a.shape[0]:
        raise ValueError(f"write_npz: {name}: the chunks hold {rows} rows, the header says {a.shape[0]}")
