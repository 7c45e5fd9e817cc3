"""GeoTIFF (any GDAL raster) sources, read through rasterio windows."""
from __future__ import annotations

import threading
import warnings
from pathlib import Path

import numpy as np

from anyvisloc_ros.errors import RefMapError

__all__ = ['DSM_IN_MEMORY_PX', 'GATHER_WINDOW_PX', 'GEOTIFF_SUFFIXES', 'READ_ERRORS', 'RasterioRaster',
           'check_north_up', 'iter_file', 'open_rasterio']

#: A GeoTIFF DSM up to this size is decoded once for point queries (64 MB as float32).
DSM_IN_MEMORY_PX = 16_000_000
#: Larger DSMs: point queries read their bounding window up to this size, else 512 px tiles.
GATHER_WINDOW_PX = 4_000_000
GEOTIFF_SUFFIXES = ('.tif', '.tiff')
# What GDAL raises through rasterio for a damaged file, besides rasterio's own RasterioError.
READ_ERRORS = (OSError, ValueError, RuntimeError, MemoryError)


class RasterioRaster:
    """A GeoTIFF (or any GDAL raster) read through windows; one handle, reads under a lock."""

    def __init__(self, kind: str, path: Path, dataset):
        self.kind, self.path, self.files = kind, path, (path,)
        self._ds, self._lock = dataset, threading.Lock()
        self._full, self._full_lock = None, threading.Lock()
        self.shape = (dataset.height, dataset.width)
        self.nodata = dataset.nodata
        if kind == 'ortho':
            if dataset.count not in (1, 3, 4):
                raise RefMapError(f"{path}: an ortho needs 1, 3 or 4 bands (grey/RGB/RGBA), "
                                  f"has {dataset.count}")
            if dataset.dtypes[0] != 'uint8':
                raise RefMapError(f"{path}: ortho must be 8-bit, is {dataset.dtypes[0]}; convert it, e.g. "
                                  "gdal_translate -ot Byte -scale")
            self._indexes = [1, 1, 1] if dataset.count == 1 else [1, 2, 3]
        else:
            self._indexes = [1]

    def _finish(self, a: np.ndarray) -> np.ndarray:
        if self.kind == 'ortho':
            return np.ascontiguousarray(np.moveaxis(a, 0, -1))
        a = a[0].astype(np.float32)
        if self.nodata is not None and not np.isnan(self.nodata):
            a[a == np.float32(self.nodata)] = np.nan
        a[~np.isfinite(a)] = np.nan
        return a

    def _read(self, **kw) -> np.ndarray:
        from rasterio.errors import RasterioError
        with self._lock:
            try:
                return self._ds.read(self._indexes, **kw)
            except (RasterioError, *READ_ERRORS) as e:   # a damaged tile or strip, found when first read
                raise RefMapError(f"{self.path}: cannot read the {self.kind} pixels (corrupt or truncated "
                                  f"file?): {type(e).__name__}: {str(e)[:200]}") from None

    def read(self, r0: int, c0: int, h: int, w: int) -> np.ndarray:
        from rasterio.windows import Window
        return self._finish(self._read(window=Window(c0, r0, w, h)))

    def read_blocks(self, br0: int, bc0: int, nbr: int, nbc: int, ky: int, kx: int) -> np.ndarray:
        # GDAL averages while decimating (and uses overviews when the file has them).
        from rasterio.enums import Resampling
        from rasterio.windows import Window
        return self._finish(self._read(window=Window(bc0 * kx, br0 * ky, nbc * kx, nbr * ky),
                                       out_shape=(len(self._indexes), nbr, nbc), resampling=Resampling.average))

    def gather(self, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
        if self.kind == 'dsm' and self.shape[0] * self.shape[1] <= DSM_IN_MEMORY_PX:
            # Point queries come every frame; decoding windows each time would dominate, and a
            # DSM this size is a few tens of MB, so keep it decoded once.
            if self._full is None:
                with self._full_lock:
                    if self._full is None:
                        self._full = self.read(0, 0, *self.shape)
            return self._full[rows, cols]
        out = np.empty(rows.shape, dtype=np.float32 if self.kind == 'dsm' else np.uint8)
        if rows.size == 0:
            return out
        r0, r1, c0, c1 = rows.min(), rows.max(), cols.min(), cols.max()
        if (r1 - r0 + 1) * (c1 - c0 + 1) <= GATHER_WINDOW_PX:
            win = self.read(int(r0), int(c0), int(r1 - r0 + 1), int(c1 - c0 + 1))
            return win[rows - r0, cols - c0]
        tile = 512  # scattered queries over a big raster: read only the tiles that are hit
        key = (rows // tile) * (self.shape[1] // tile + 1) + cols // tile
        for k in np.unique(key):
            sel = key == k
            rr, cc = rows[sel], cols[sel]
            tr, tc = int(rr.min()), int(cc.min())
            win = self.read(tr, tc, int(rr.max()) - tr + 1, int(cc.max()) - tc + 1)
            out[sel] = win[rr - tr, cc - tc]
        return out

    def iter_bytes(self):
        yield from iter_file(self.path)

    def close(self):
        with self._lock:
            self._ds.close()


def iter_file(path: Path, chunk: int = 1 << 20):
    with open(path, 'rb') as f:
        while True:
            b = f.read(chunk)
            if not b:
                return
            yield b


def open_rasterio(path: Path, what: str):
    """``rasterio.open(path)``; a missing file raises FileNotFoundError, one GDAL cannot open
    (damaged, truncated, not a raster) :class:`RefMapError` naming it."""
    import rasterio
    from rasterio.errors import NotGeoreferencedWarning, RasterioError
    if not path.exists():
        raise FileNotFoundError(f"{what} not found: {path}")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter('ignore', NotGeoreferencedWarning)
            return rasterio.open(path)
    except (RasterioError, *READ_ERRORS) as e:
        raise RefMapError(f"{path}: cannot open the {what}: {type(e).__name__}: {str(e)[:200]}") from None



def check_north_up(ds, path: Path):
    t = ds.transform
    if abs(t.b) > 1e-12 * abs(t.a) or abs(t.d) > 1e-12 * abs(t.e):
        raise RefMapError(f"{path}: rotated/sheared geotransform {tuple(t)[:6]} is not supported; "
                          "warp it north-up first (gdalwarp)")
    if not (t.a > 0 and t.e < 0):
        raise RefMapError(f"{path}: geotransform must be north-up (pixel width > 0, height < 0), "
                          f"got a={t.a}, e={t.e}; warp it north-up first (gdalwarp)")
