"""A raster held as a numpy array or memmap (decoded images, ``.npy`` DSMs, in-memory maps).

Like every raster source, ``read`` and ``read_blocks`` are only called with in-bounds windows
(the :class:`~anyvisloc_ros.core.refmap.ReferenceMap` clips and pads); ortho -> (h, w, 3) uint8,
dsm -> (h, w) float32 with NaN for no-data.
"""
from __future__ import annotations

import threading
from pathlib import Path

import numpy as np

from anyvisloc_ros.errors import RefMapError

__all__ = ['STRIP_BYTES', 'ArrayRaster']

#: Working-set size for strip-wise conversion and block averaging.
STRIP_BYTES = 32 << 20


class ArrayRaster:
    """A numpy array or memmap (possibly loaded lazily on first access).  ``files``: the files whose
    bytes are its content (hashed as they are); ``backing``: a file the array is read from whose
    bytes are not hashed (a ``.npy``: its pixels are), which still identifies it on disk."""

    def __init__(self, kind: str, shape: tuple[int, int], array=None, loader=None, nodata=None,
                 files: tuple[Path, ...] = (), backing: tuple[Path, ...] = ()):
        self.kind, self.shape, self.files, self.nodata = kind, shape, files, nodata
        self.backing = backing or files
        self._array, self._loader, self._lock = array, loader, threading.Lock()

    @property
    def array(self) -> np.ndarray:
        if self._array is None:
            with self._lock:
                if self._array is None:
                    a = self._loader()
                    if tuple(a.shape[:2]) != tuple(self.shape):
                        raise RefMapError(f"{self.files[0] if self.files else 'raster'}: decoded shape "
                                          f"{a.shape[:2]} differs from its header {self.shape}")
                    self._array = a
        return self._array

    def _finish(self, a: np.ndarray) -> np.ndarray:
        if self.kind == 'ortho':
            return np.ascontiguousarray(a)
        a = np.array(a, dtype=np.float32)
        if self.nodata is not None and not np.isnan(self.nodata):
            a[a == self.nodata] = np.nan
        a[~np.isfinite(a)] = np.nan
        return a

    def read(self, r0: int, c0: int, h: int, w: int) -> np.ndarray:
        return self._finish(self.array[r0:r0 + h, c0:c0 + w])

    def gather(self, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
        # Fancy indexing a memmap only touches the pages it needs.
        return self._finish(self.array[rows, cols])

    def read_blocks(self, br0: int, bc0: int, nbr: int, nbc: int, ky: int, kx: int) -> np.ndarray:
        """Means of ky x kx blocks aligned to pixel (0, 0), read in strips to bound memory."""
        a = self.array
        bands = a.shape[2] if a.ndim == 3 else 1
        out = np.empty((nbr, nbc, bands), dtype=np.float32)
        rows_per_strip = max(1, STRIP_BYTES // max(1, ky * kx * nbc * bands * 4))
        for s in range(0, nbr, rows_per_strip):
            n = min(rows_per_strip, nbr - s)
            r = (br0 + s) * ky
            strip = self._finish(a[r:r + n * ky, bc0 * kx:(bc0 + nbc) * kx]).astype(np.float32)
            strip = strip.reshape(n, ky, nbc, kx, bands)
            if self.kind == 'ortho':
                out[s:s + n] = strip.mean(axis=(1, 3))
            else:  # mean of the valid samples; NaN only where the whole block is no-data
                valid = np.isfinite(strip)
                cnt = valid.sum(axis=(1, 3))
                tot = np.where(valid, strip, 0.0).sum(axis=(1, 3))
                with np.errstate(invalid='ignore', divide='ignore'):
                    out[s:s + n] = np.where(cnt > 0, tot / np.maximum(cnt, 1), np.nan)
        if self.kind == 'ortho':
            return np.clip(np.rint(out), 0, 255).astype(np.uint8)
        return out[..., 0]

    def iter_bytes(self):
        a = self.array
        step = max(1, STRIP_BYTES // max(1, a[0].nbytes))
        for r in range(0, a.shape[0], step):
            yield np.ascontiguousarray(a[r:r + step]).tobytes()

    def close(self):
        if self._loader is not None:  # a decoded image can be decoded again; free its memory
            self._array = None
