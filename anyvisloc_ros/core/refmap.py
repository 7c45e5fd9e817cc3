"""Reference map: orthophoto + DSM in the ENU ``map`` frame, read in windows.

Two on-disk forms give the same :class:`ReferenceMap`:

* an **AnyVisLoc scene** (``Lxx_reference.json`` + PNG map + ``.npy`` DSM, scene-local frame
  x east / y south; DESIGN.md section 4), optionally with a ``geo`` block;
* a **GeoTIFF pair** (ortho RGB + DSM), north-up, in a projected CRS.

Grid convention (both forms, both rasters): integer pixel coordinates are pixel *centres*;
rows go south.  Pixel (r, c) of a :class:`RasterGrid` has its centre at
``(x0 + c*rx, y0 - r*ry)`` in the map frame.  The ortho's pixel (0, 0) centre is the map
origin for AnyVisLoc scenes (``map_origin_local`` is honoured) and for GeoTIFFs.

Reads never load a whole large map: GeoTIFFs are read through rasterio windows; a PNG (which
cannot be read in windows) is loaded whole only below ``memmap_threshold_px`` and is
otherwise converted once into a memory-mappable ``.npy`` cache.

Images are RGB uint8 everywhere.  Outside the map, ortho pixels are 0 and DSM values NaN.
"""
from __future__ import annotations

import hashlib
import json
import logging
import math
import os
import threading
import warnings
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from anyvisloc_ros.core.camera import local_to_map
from anyvisloc_ros.core.geo import GeoAnchor
from anyvisloc_ros.data.anyvisloc import AnyVisLocFormatError, read_reference

log = logging.getLogger(__name__)

#: A PNG larger than this (pixels) is converted into a memory-mapped cache instead of loaded.
DEFAULT_MEMMAP_THRESHOLD_PX = 64_000_000
#: Refuse region reads whose output would exceed this many pixels (an accidental whole-map read).
MAX_REGION_PX = 1 << 28
#: A GeoTIFF DSM up to this size is decoded once for point queries (64 MB as float32).
_DSM_IN_MEMORY_PX = 16_000_000
#: Larger DSMs: point queries read their bounding window up to this size, else 512 px tiles.
_GATHER_WINDOW_PX = 4_000_000
_STRIP_BYTES = 32 << 20   # working-set size for strip-wise conversion and block averaging
_GEOTIFF_SUFFIXES = ('.tif', '.tiff')


class RefMapError(ValueError):
    """A reference map file is missing, unreadable or unsupported.  The message names it."""


# ---------------------------------------------------------------------------------------
@dataclass(frozen=True)
class RasterGrid:
    """Georeferencing of one north-up raster in the map frame (see the module docstring)."""

    shape: tuple[int, int]
    res: tuple[float, float]
    origin: tuple[float, float]

    def __post_init__(self):
        h, w = (int(v) for v in self.shape)
        rx, ry = (float(v) for v in self.res)
        x0, y0 = (float(v) for v in self.origin)
        if h <= 0 or w <= 0:
            raise ValueError(f"raster shape must be positive (H, W), got {self.shape}")
        if not (rx > 0 and ry > 0 and math.isfinite(rx) and math.isfinite(ry)):
            raise ValueError(f"raster resolution must be finite and > 0 (rx, ry), got {self.res}")
        if not (math.isfinite(x0) and math.isfinite(y0)):
            raise ValueError(f"raster origin must be finite, got {self.origin}")
        object.__setattr__(self, 'shape', (h, w))
        object.__setattr__(self, 'res', (rx, ry))
        object.__setattr__(self, 'origin', (x0 + 0.0, y0 + 0.0))  # + 0.0: no -0.0 in manifests

    @property
    def height(self) -> int:
        return self.shape[0]

    @property
    def width(self) -> int:
        return self.shape[1]

    def pixel_to_map(self, cr) -> np.ndarray:
        """(..., 2) (col, row) -> (..., 2) map (x, y) of those (fractional) pixel positions."""
        cr = np.asarray(cr, dtype=np.float64)
        x = self.origin[0] + cr[..., 0] * self.res[0]
        y = self.origin[1] - cr[..., 1] * self.res[1]
        return np.stack([x, y], axis=-1)

    def map_to_pixel(self, xy) -> np.ndarray:
        """(..., 2) map (x, y) -> (..., 2) fractional (col, row); integers are pixel centres."""
        xy = np.asarray(xy, dtype=np.float64)
        c = (xy[..., 0] - self.origin[0]) / self.res[0]
        r = (self.origin[1] - xy[..., 1]) / self.res[1]
        return np.stack([c, r], axis=-1)

    @property
    def bounds(self) -> tuple[float, float, float, float]:
        """(xmin, ymin, xmax, ymax) of the outer pixel edges."""
        (h, w), (rx, ry), (x0, y0) = self.shape, self.res, self.origin
        return (x0 - 0.5 * rx, y0 - (h - 0.5) * ry, x0 + (w - 0.5) * rx, y0 + 0.5 * ry)

    def contains(self, xy) -> np.ndarray:
        xy = np.asarray(xy, dtype=np.float64)
        xmin, ymin, xmax, ymax = self.bounds
        return (xy[..., 0] >= xmin) & (xy[..., 0] <= xmax) & (xy[..., 1] >= ymin) & (xy[..., 1] <= ymax)

    def to_dict(self) -> dict:
        return {'shape': list(self.shape), 'res': list(self.res), 'origin': list(self.origin)}


# ---------------------------------------------------------------------------------------
# Raster sources.  ``read`` and ``read_blocks`` are only called with in-bounds windows;
# ReferenceMap does the clipping and padding.  ortho -> (h, w, 3) uint8, dsm -> (h, w) float32.

class _ArrayRaster:
    """A numpy array or memmap (possibly loaded lazily on first access)."""

    def __init__(self, kind: str, shape: tuple[int, int], array=None, loader=None, nodata=None,
                 files: tuple[Path, ...] = ()):
        self.kind, self.shape, self.files, self.nodata = kind, shape, files, nodata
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
        rows_per_strip = max(1, _STRIP_BYTES // max(1, ky * kx * nbc * bands * 4))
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
        step = max(1, _STRIP_BYTES // max(1, a[0].nbytes))
        for r in range(0, a.shape[0], step):
            yield np.ascontiguousarray(a[r:r + step]).tobytes()

    def close(self):
        if self._loader is not None:  # a decoded image can be decoded again; free its memory
            self._array = None


class _RasterioRaster:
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

    def read(self, r0: int, c0: int, h: int, w: int) -> np.ndarray:
        from rasterio.windows import Window
        with self._lock:
            a = self._ds.read(self._indexes, window=Window(c0, r0, w, h))
        return self._finish(a)

    def read_blocks(self, br0: int, bc0: int, nbr: int, nbc: int, ky: int, kx: int) -> np.ndarray:
        # GDAL averages while decimating (and uses overviews when the file has them).
        from rasterio.enums import Resampling
        from rasterio.windows import Window
        with self._lock:
            a = self._ds.read(self._indexes, window=Window(bc0 * kx, br0 * ky, nbc * kx, nbr * ky),
                              out_shape=(len(self._indexes), nbr, nbc), resampling=Resampling.average)
        return self._finish(a)

    def gather(self, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
        if self.kind == 'dsm' and self.shape[0] * self.shape[1] <= _DSM_IN_MEMORY_PX:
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
        if (r1 - r0 + 1) * (c1 - c0 + 1) <= _GATHER_WINDOW_PX:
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
        yield from _iter_file(self.path)

    def close(self):
        with self._lock:
            self._ds.close()


def _iter_file(path: Path, chunk: int = 1 << 20):
    with open(path, 'rb') as f:
        while True:
            b = f.read(chunk)
            if not b:
                return
            yield b


# ---------------------------------------------------------------------------------------
# Sampling helpers

def _snap(u: np.ndarray) -> np.ndarray:
    """Snap coordinates within 1e-9 px of an integer, so a pixel centre does not pick up a
    zero-weight (possibly NaN) neighbour through floating-point noise."""
    r = np.rint(u)
    return np.where(np.abs(u - r) < 1e-9, r, u)


def _split(u: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Integer base index in [0, n-2] and fraction in [0, 1] for coordinates already clamped."""
    if n == 1:
        return np.zeros(u.shape, dtype=np.int64), np.zeros(u.shape)
    i0 = np.clip(np.floor(u).astype(np.int64), 0, n - 2)
    return i0, u - i0


def _lerp(a0: np.ndarray, a1: np.ndarray, f: np.ndarray) -> np.ndarray:
    # Zero-weight samples are left out entirely (0 * NaN would poison the result).
    return np.where(f <= 0.0, a0, np.where(f >= 1.0, a1, a0 * (1.0 - f) + a1 * f))


def _bilinear_separable(win: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Sample ``win`` (h, w[, C]) at columns ``u`` (out_w,) x rows ``v`` (out_h,), clamped to the
    window; NaN in any sample with non-zero weight gives NaN."""
    h, w = win.shape[:2]
    a = win.astype(np.float32) if win.dtype != np.float32 else win
    u = np.clip(_snap(u), 0, w - 1)
    v = np.clip(_snap(v), 0, h - 1)
    vi, vf = _split(v, h)
    ui, uf = _split(u, w)
    extra = (1,) * (a.ndim - 2)
    vf = vf.reshape((-1, 1) + extra).astype(np.float32)
    uf = uf.reshape((1, -1) + extra).astype(np.float32)
    rows = _lerp(a[vi], a[np.minimum(vi + 1, h - 1)], vf)             # (out_h, w[, C])
    return _lerp(rows[:, ui], rows[:, np.minimum(ui + 1, w - 1)], uf)  # (out_h, out_w[, C])


def _dir_writable(d: Path) -> bool:
    """Whether we may write under ``d``.  A directory without write bits (like /work/shared,
    mode 555) counts as read-only even for root, who would otherwise be allowed to write."""
    p = Path(d)
    while not p.exists():
        if p.parent == p:
            return False
        p = p.parent
    try:
        st = os.statvfs(p)
        if st.f_flag & os.ST_RDONLY:
            return False
        return os.access(p, os.W_OK) and bool(p.stat().st_mode & 0o222)
    except OSError:
        return False


def _xdg_cache_dir() -> Path:
    base = os.environ.get('XDG_CACHE_HOME') or str(Path.home() / '.cache')
    return Path(base) / 'anyvisloc_ros' / 'map_cache'


def _open_rasterio(path: Path, what: str):
    import rasterio
    from rasterio.errors import NotGeoreferencedWarning, RasterioIOError
    if not path.exists():
        raise FileNotFoundError(f"{what} not found: {path}")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter('ignore', NotGeoreferencedWarning)
            return rasterio.open(path)
    except RasterioIOError as e:
        raise RefMapError(f"{path}: cannot open the {what}: {e}") from None


def _rgb_from_bands(a: np.ndarray, path: Path) -> np.ndarray:
    """(bands, h, w) raster block -> (h, w, 3) uint8 RGB, the way cv2.IMREAD_COLOR decodes."""
    if a.dtype == np.uint16:
        a = (a >> 8).astype(np.uint8)
    elif a.dtype != np.uint8:
        raise RefMapError(f"{path}: map pixels must be 8- or 16-bit, are {a.dtype}")
    if a.shape[0] == 1:
        a = np.repeat(a, 3, axis=0)
    elif a.shape[0] >= 3:
        a = a[:3]
    else:
        raise RefMapError(f"{path}: map has {a.shape[0]} bands; need grey, RGB or RGBA")
    return np.moveaxis(a, 0, -1)


def _png_memmap(path: Path, shape: tuple[int, int], cache_dir: Path) -> tuple[np.ndarray, Path]:
    """Memory-map ``path`` as an (H, W, 3) RGB uint8 ``.npy``, converting it once if needed.

    The cache name carries the PNG's path hash, size and mtime, so an edited PNG gets a new
    cache (and the stale one is removed).  Conversion streams row strips through GDAL's PNG
    driver, so peak memory is one strip, not the image."""
    st = path.stat()
    tag = hashlib.sha256(str(path.resolve()).encode()).hexdigest()[:16]
    cache_dir.mkdir(parents=True, exist_ok=True)
    out = cache_dir / f"{path.stem}-{tag}-{st.st_size}-{st.st_mtime_ns}.rgb.npy"
    h, w = shape
    if out.exists():
        try:
            arr = np.load(out, mmap_mode='r')
            if arr.shape == (h, w, 3) and arr.dtype == np.uint8:
                log.info("reusing the memory-mapped cache %s for %s", out, path)
                return arr, out
        except (OSError, ValueError):
            pass
        log.warning("cache %s is unusable; rebuilding it", out)
    log.info("converting %s (%d x %d px) into a memory-mappable cache %s (once)", path, w, h, out)
    tmp = out.with_name(out.name + f".tmp{os.getpid()}")
    import rasterio
    from rasterio.windows import Window
    # GDAL's block cache defaults to 5 % of RAM; a strip-by-strip copy needs none of it.
    with rasterio.Env(GDAL_CACHEMAX=64):
        ds = _open_rasterio(path, 'map image')
        try:
            if (ds.height, ds.width) != (h, w):
                raise RefMapError(f"{path}: size changed while opening ({ds.height}x{ds.width} vs {h}x{w})")
            mm = np.lib.format.open_memmap(tmp, mode='w+', dtype=np.uint8, shape=(h, w, 3))
            step = max(1, _STRIP_BYTES // (w * 3))
            for r in range(0, h, step):   # top to bottom: the order a PNG decoder reads in
                n = min(step, h - r)
                mm[r:r + n] = _rgb_from_bands(ds.read(window=Window(0, r, w, n)), path)
            mm.flush()
            del mm
            os.replace(tmp, out)
        except BaseException:
            tmp.unlink(missing_ok=True)
            raise
        finally:
            ds.close()
    for stale in cache_dir.glob(f"{path.stem}-{tag}-*.rgb.npy"):
        if stale != out:
            stale.unlink(missing_ok=True)
    return np.load(out, mmap_mode='r'), out


def _load_image_rgb(path: Path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)  # BGR
    if img is None:
        raise RefMapError(f"{path}: OpenCV could not decode the map image")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def _image_size(path: Path) -> tuple[int, int]:
    """(H, W) from the header only (GDAL reads just the PNG IHDR)."""
    ds = _open_rasterio(path, 'map image')
    try:
        return ds.height, ds.width
    finally:
        ds.close()


def _check_north_up(ds, path: Path):
    t = ds.transform
    if abs(t.b) > 1e-12 * abs(t.a) or abs(t.d) > 1e-12 * abs(t.e):
        raise RefMapError(f"{path}: rotated/sheared geotransform {tuple(t)[:6]} is not supported; "
                          "warp it north-up first (gdalwarp)")
    if not (t.a > 0 and t.e < 0):
        raise RefMapError(f"{path}: geotransform must be north-up (pixel width > 0, height < 0), "
                          f"got a={t.a}, e={t.e}; warp it north-up first (gdalwarp)")


# ---------------------------------------------------------------------------------------
class ReferenceMap:
    """Orthophoto + DSM of one area, in the map frame.  Build it with an ``open*`` or
    :meth:`from_arrays` class method; use it as a context manager to close file handles."""

    def __init__(self, name: str, mode: str, anchor: GeoAnchor | None, ortho: RasterGrid,
                 dsm: RasterGrid, ortho_src, dsm_src, ortho_path: Path | None = None,
                 dsm_path: Path | None = None, ortho_cache_path: Path | None = None):
        self.name, self.mode, self.anchor = name, mode, anchor
        self.ortho, self.dsm = ortho, dsm
        self.ortho_path, self.dsm_path, self.ortho_cache_path = ortho_path, dsm_path, ortho_cache_path
        self._ortho_src, self._dsm_src = ortho_src, dsm_src
        self._hash: str | None = None
        self._hash_lock = threading.Lock()

    def __repr__(self) -> str:
        return (f"ReferenceMap(name={self.name!r}, mode={self.mode!r}, "
                f"ortho={self.ortho.shape}@{self.ortho.res}, "
                f"dsm={self.dsm.shape}@{self.dsm.res}, anchor={'yes' if self.anchor else 'none'})")

    # -- construction ---------------------------------------------------------------------
    @classmethod
    def open_anyvisloc(cls, scene, mode: str = 'aerial', cache_dir=None, anchor: GeoAnchor | None = None,
                       memmap_threshold_px: int = DEFAULT_MEMMAP_THRESHOLD_PX) -> ReferenceMap:
        """Open one mode of an AnyVisLoc scene (folder or ``*_reference.json``).

        The anchor is ``anchor`` if given, else the JSON's ``geo`` block, else None.  A map
        image above ``memmap_threshold_px`` pixels is cached as a memory-mappable ``.npy`` in
        ``cache_dir`` (default ``<scene>/.anyvisloc_cache``, or the XDG cache directory when
        the scene folder is read-only)."""
        ref = read_reference(scene)
        m = ref.mode(mode)
        if anchor is None and ref.geo is not None:
            anchor = GeoAnchor.from_geo_block(ref.geo, ref.path, source='reference-json')
        # Local (x east, y south) -> map (x east, y north); both grids count rows southwards.
        ox, oy = local_to_map(np.array(m.map_origin_local))
        dx, dy = local_to_map(np.array(m.map_origin_local) + np.array(m.dsm_origin_local))

        map_path = m.map_path
        cache_path = None
        if map_path.suffix.lower() in _GEOTIFF_SUFFIXES:
            osrc = _RasterioRaster('ortho', map_path, _open_rasterio(map_path, 'map image'))
        else:
            h, w = _image_size(map_path)
            if h * w > memmap_threshold_px:
                if cache_dir is None:
                    cache_dir = ref.folder / '.anyvisloc_cache'
                    if not _dir_writable(ref.folder):
                        cache_dir = _xdg_cache_dir()
                arr, cache_path = _png_memmap(map_path, (h, w), Path(cache_dir))
                osrc = _ArrayRaster('ortho', (h, w), array=arr, files=(map_path,))
            else:
                osrc = _ArrayRaster('ortho', (h, w), loader=lambda p=map_path: _load_image_rgb(p),
                                    files=(map_path,))
        ortho = RasterGrid(osrc.shape, m.map_resolution, (ox, oy))

        dsm_path = m.dsm_path
        if dsm_path.suffix.lower() in _GEOTIFF_SUFFIXES:
            dsrc = _RasterioRaster('dsm', dsm_path, _open_rasterio(dsm_path, 'DSM'))
        else:
            try:
                d = np.load(dsm_path, mmap_mode='r', allow_pickle=False)
            except (OSError, ValueError) as e:
                raise AnyVisLocFormatError(ref.path, f"modes.{mode}.dsm_path",
                                           f"cannot read {dsm_path}: {e}") from None
            if d.ndim == 3 and d.shape[2] == 1:
                d = d[..., 0]
            if d.ndim != 2 or not np.issubdtype(d.dtype, np.number):
                raise AnyVisLocFormatError(ref.path, f"modes.{mode}.dsm_path",
                                           f"{dsm_path}: DSM must be a 2-D numeric array, "
                                           f"got {d.dtype} {d.shape}")
            dsrc = _ArrayRaster('dsm', d.shape, array=d, files=(dsm_path,))
        dsm = RasterGrid(dsrc.shape, m.dsm_resolution, (dx, dy))
        return cls(name=ref.scene_id, mode=mode, anchor=anchor, ortho=ortho, dsm=dsm, ortho_src=osrc,
                   dsm_src=dsrc, ortho_path=map_path, dsm_path=dsm_path, ortho_cache_path=cache_path)

    @classmethod
    def open_geotiff(cls, ortho_path, dsm_path, mode: str = 'aerial', geoid_undulation: float | None = None,
                     name: str | None = None) -> ReferenceMap:
        """Open an ortho + DSM GeoTIFF pair (north-up, same projected CRS).

        rasterio's transform is the outer corner of pixel (0, 0) in both PixelIsArea and
        PixelIsPoint files (GDAL shifts PixelIsPoint tie points by half a pixel unless
        GTIFF_POINT_GEO_IGNORE is set), so pixel centres are at +0.5 px.  The map origin (and
        the anchor origin) is the centre of ortho pixel (0, 0)."""
        ortho_path, dsm_path = Path(ortho_path), Path(dsm_path)
        ods = _open_rasterio(ortho_path, 'ortho GeoTIFF')
        try:
            dds = _open_rasterio(dsm_path, 'DSM GeoTIFF')
        except Exception:
            ods.close()
            raise
        try:
            for ds, p in ((ods, ortho_path), (dds, dsm_path)):
                if ds.crs is None:
                    raise RefMapError(f"{p}: the GeoTIFF has no CRS")
                _check_north_up(ds, p)
            if ods.crs != dds.crs:
                raise RefMapError(f"{dsm_path}: DSM CRS {dds.crs.to_string()} differs from the ortho's "
                                  f"{ods.crs.to_string()} ({ortho_path}); reproject one of them")
            if dds.count < 1:
                raise RefMapError(f"{dsm_path}: DSM has no band")
            to = ods.transform
            e0, n0 = to.c + 0.5 * to.a, to.f + 0.5 * to.e
            try:
                anchor = GeoAnchor(crs=ods.crs.to_string(), origin_easting=e0, origin_northing=n0,
                                   geoid_undulation=geoid_undulation, source='geotiff')
            except ValueError as e:
                raise RefMapError(f"{ortho_path}: {e}") from None
            td = dds.transform
            ortho = RasterGrid((ods.height, ods.width), (to.a, -to.e), (0.0, 0.0))
            dsm = RasterGrid((dds.height, dds.width), (td.a, -td.e),
                             (td.c + 0.5 * td.a - e0, td.f + 0.5 * td.e - n0))
            osrc = _RasterioRaster('ortho', ortho_path, ods)
            dsrc = _RasterioRaster('dsm', dsm_path, dds)
        except Exception:
            ods.close()
            dds.close()
            raise
        return cls(name=name or ortho_path.stem, mode=mode, anchor=anchor, ortho=ortho, dsm=dsm,
                   ortho_src=osrc, dsm_src=dsrc, ortho_path=ortho_path, dsm_path=dsm_path)

    @classmethod
    def from_arrays(cls, ortho_rgb, dsm, ortho_res, dsm_res, dsm_origin=(0.0, 0.0),
                    anchor: GeoAnchor | None = None, name: str = 'array',
                    mode: str = 'aerial') -> ReferenceMap:
        """In-memory map.  Ortho pixel (0, 0) centre is the map origin; ``dsm_origin`` is the
        map-frame (x, y) of DSM pixel (0, 0) centre.  Resolutions: a number or (rx, ry)."""
        o = np.asarray(ortho_rgb)
        if o.ndim != 3 or o.shape[2] != 3 or o.dtype != np.uint8:
            raise ValueError(f"ortho_rgb must be an (H, W, 3) uint8 RGB array, got {o.dtype} {o.shape}")
        d = np.asarray(dsm)
        if d.ndim != 2 or not np.issubdtype(d.dtype, np.number):
            raise ValueError(f"dsm must be a 2-D numeric array, got {d.dtype} {d.shape}")

        def pair(v, what):
            try:
                v = np.broadcast_to(np.asarray(v, dtype=np.float64), (2,))
            except (TypeError, ValueError):
                raise ValueError(f"{what} must be a number or two numbers, got {v!r}") from None
            return float(v[0]), float(v[1])
        ortho = RasterGrid(o.shape[:2], pair(ortho_res, 'ortho_res'), (0.0, 0.0))
        dgrid = RasterGrid(d.shape, pair(dsm_res, 'dsm_res'), pair(dsm_origin, 'dsm_origin'))
        return cls(name=name, mode=mode, anchor=anchor, ortho=ortho, dsm=dgrid,
                   ortho_src=_ArrayRaster('ortho', o.shape[:2], array=o),
                   dsm_src=_ArrayRaster('dsm', d.shape, array=d))

    @classmethod
    def open(cls, path, mode: str = 'aerial', dsm_path=None, **kw) -> ReferenceMap:
        """Auto-detect: a scene folder / ``*_reference.json`` (AnyVisLoc), an ortho ``.tif``
        with ``dsm_path``, or a folder holding ``ortho.tif`` and ``dsm.tif``."""
        p = Path(path)
        if not p.exists():
            raise FileNotFoundError(f"reference map not found: {p}")
        if p.is_file() and p.suffix.lower() in _GEOTIFF_SUFFIXES:
            if dsm_path is None:
                raise ValueError(f"{p}: a GeoTIFF ortho needs dsm_path (the DSM GeoTIFF)")
            return cls.open_geotiff(p, dsm_path, mode=mode, **kw)
        if p.is_dir() and not list(p.glob('*_reference.json')):
            o, d = p / 'ortho.tif', p / 'dsm.tif'
            if o.exists() and d.exists():
                return cls.open_geotiff(o, d, mode=mode, **kw)
        return cls.open_anyvisloc(p, mode=mode, **kw)

    def close(self):
        for s in (self._ortho_src, self._dsm_src):
            s.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    # -- reading --------------------------------------------------------------------------
    @property
    def bounds(self) -> tuple[float, float, float, float]:
        """(xmin, ymin, xmax, ymax) of the ortho in the map frame (outer pixel edges)."""
        return self.ortho.bounds

    @property
    def dsm_cell_m(self) -> float:
        """The DSM's coarser cell side (m): what the covariance model's DSM term scales with."""
        return float(max(self.dsm.res))

    def read_ortho(self, col0: int, row0: int, width: int, height: int) -> np.ndarray:
        """RGB uint8 (height, width, 3) window of ortho pixels; pixels outside the map are 0."""
        col0, row0, width, height = int(col0), int(row0), int(width), int(height)
        if width <= 0 or height <= 0:
            raise ValueError(f"read_ortho: width and height must be > 0, got {width}x{height}")
        out = np.zeros((height, width, 3), dtype=np.uint8)
        H, W = self.ortho.shape
        r0, r1 = max(row0, 0), min(row0 + height, H)
        c0, c1 = max(col0, 0), min(col0 + width, W)
        if r1 > r0 and c1 > c0:
            out[r0 - row0:r1 - row0, c0 - col0:c1 - col0] = self._ortho_src.read(r0, c0, r1 - r0, c1 - c0)
        return out

    def read_ortho_region(self, xmin, ymin, xmax, ymax, gsd) -> tuple[np.ndarray, RasterGrid]:
        """The map-frame box resampled to ``gsd`` m/px: RGB uint8 and its grid.

        The output grid starts at (xmin, ymax) exactly (its pixel (0, 0) centre is at
        (xmin + gsd/2, ymax - gsd/2)) and spans round(extent / gsd) pixels, so xmin/ymax are
        honoured and xmax/ymin are snapped to whole output pixels.  Downsampling averages
        k x k source blocks (k = floor(gsd / res), blocks aligned to pixel (0, 0) like
        overviews) before a bilinear step; pixels whose centre is outside the map are 0.
        Within the last k-1 source pixels of the map edge (less than one output pixel) the
        outermost block's value is held rather than averaging a partial block."""
        return self._read_region(self._ortho_src, self.ortho, xmin, ymin, xmax, ymax, gsd, ortho=True)

    def read_dsm_region(self, xmin, ymin, xmax, ymax, gsd) -> tuple[np.ndarray, RasterGrid]:
        """Like :meth:`read_ortho_region` for the DSM: float32 heights, NaN = no data / outside."""
        return self._read_region(self._dsm_src, self.dsm, xmin, ymin, xmax, ymax, gsd, ortho=False)

    def _read_region(self, src, grid: RasterGrid, xmin, ymin, xmax, ymax, gsd, ortho: bool):
        xmin, ymin, xmax, ymax, gsd = (float(v) for v in (xmin, ymin, xmax, ymax, gsd))
        if not all(math.isfinite(v) for v in (xmin, ymin, xmax, ymax, gsd)) or gsd <= 0:
            raise ValueError(f"region and gsd must be finite with gsd > 0, got "
                             f"({xmin}, {ymin}, {xmax}, {ymax}) gsd={gsd}")
        if xmax <= xmin or ymax <= ymin:
            raise ValueError(f"empty region: xmin={xmin} xmax={xmax} ymin={ymin} ymax={ymax}")
        ow = max(1, int(round((xmax - xmin) / gsd)))
        oh = max(1, int(round((ymax - ymin) / gsd)))
        if ow * oh > MAX_REGION_PX:
            raise ValueError(f"region of {ow}x{oh} px at gsd={gsd} exceeds {MAX_REGION_PX} px; "
                             "use a coarser gsd or a smaller region")
        tgrid = RasterGrid((oh, ow), (gsd, gsd), (xmin + 0.5 * gsd, ymax - 0.5 * gsd))
        fill = 0 if ortho else np.nan
        out_dtype = np.uint8 if ortho else np.float32
        shape = (oh, ow, 3) if ortho else (oh, ow)

        # Area averaging: decimate by the whole factor k with block means aligned to pixel
        # (0, 0) (what overviews do), then a bilinear step covers the remaining factor < 2.
        H, W = grid.shape
        (rx, ry), (x0, y0) = grid.res, grid.origin
        kx = int(min(W, max(1, math.floor(gsd / rx + 1e-9))))
        ky = int(min(H, max(1, math.floor(gsd / ry + 1e-9))))
        nbr, nbc = H // ky, W // kx
        drx, dry = kx * rx, ky * ry
        dx0, dy0 = x0 + 0.5 * (kx - 1) * rx, y0 - 0.5 * (ky - 1) * ry
        tx = tgrid.origin[0] + np.arange(ow) * gsd
        ty = tgrid.origin[1] - np.arange(oh) * gsd
        u = (tx - dx0) / drx   # target centres in decimated-pixel coordinates
        v = (dy0 - ty) / dry
        c_lo = int(np.clip(np.floor(u[0]), 0, nbc - 1))
        c_hi = int(np.clip(np.floor(u[-1]) + 1, 0, nbc - 1))
        r_lo = int(np.clip(np.floor(v[0]), 0, nbr - 1))
        r_hi = int(np.clip(np.floor(v[-1]) + 1, 0, nbr - 1))
        xb0, yb0, xb1, yb1 = grid.bounds
        inside_x = (tx >= xb0) & (tx <= xb1)
        inside_y = (ty >= yb0) & (ty <= yb1)
        if not inside_x.any() or not inside_y.any():
            return np.full(shape, fill, dtype=out_dtype), tgrid
        if kx == 1 and ky == 1:
            win = src.read(r_lo, c_lo, r_hi - r_lo + 1, c_hi - c_lo + 1)
        else:
            win = src.read_blocks(r_lo, c_lo, r_hi - r_lo + 1, c_hi - c_lo + 1, ky, kx)
        vals = _bilinear_separable(win, u - c_lo, v - r_lo)
        if ortho:
            vals = np.clip(np.rint(vals), 0, 255).astype(np.uint8)
        else:
            vals = vals.astype(np.float32)
        vals[~inside_y, :] = fill
        vals[:, ~inside_x] = fill
        return vals, tgrid

    def dsm_height(self, xy) -> np.ndarray:
        """Bilinear DSM height at map points (..., 2) -> (...) float64.

        NaN outside the DSM's outer pixel edges, or where a sample with non-zero weight is
        no-data.  Between the outermost pixel centres and the outer edges the edge value is
        held (no extrapolation)."""
        xy = np.asarray(xy, dtype=np.float64)
        if xy.ndim == 0 or xy.shape[-1] < 2:
            raise ValueError(f"dsm_height: expected (..., 2) map points, got shape {xy.shape}")
        lead = xy.shape[:-1]
        pts = xy.reshape(-1, xy.shape[-1])[:, :2]
        H, W = self.dsm.shape
        out = np.full(len(pts), np.nan)
        ok = self.dsm.contains(pts) & np.all(np.isfinite(pts), axis=1)
        if ok.any():
            cr = self.dsm.map_to_pixel(pts[ok])
            c = np.clip(_snap(cr[:, 0]), 0, W - 1)
            r = np.clip(_snap(cr[:, 1]), 0, H - 1)
            ci, cf = _split(c, W)
            ri, rf = _split(r, H)
            c1, r1 = np.minimum(ci + 1, W - 1), np.minimum(ri + 1, H - 1)
            rows = np.stack([ri, ri, r1, r1], axis=1)
            cols = np.stack([ci, c1, ci, c1], axis=1)
            w = np.stack([(1 - cf) * (1 - rf), cf * (1 - rf), (1 - cf) * rf, cf * rf], axis=1)
            vals = self._dsm_src.gather(rows, cols).astype(np.float64)
            contrib = w > 0
            bad = np.any(contrib & ~np.isfinite(vals), axis=1)
            h = np.where(contrib, w * np.where(np.isfinite(vals), vals, 0.0), 0.0).sum(axis=1)
            h[bad] = np.nan
            out[ok] = h
        return out.reshape(lead)

    # -- identity -------------------------------------------------------------------------
    def content_hash(self) -> str:
        """sha256 over the map's pixels (file bytes, streamed) and grid parameters; cached."""
        with self._hash_lock:
            if self._hash is None:
                hsh = hashlib.sha256(b'anyvisloc_ros.refmap/1\n')
                hsh.update(json.dumps({'ortho': self.ortho.to_dict(), 'dsm': self.dsm.to_dict()},
                                      sort_keys=True).encode())
                for src in (self._ortho_src, self._dsm_src):
                    files = getattr(src, 'files', ())
                    chunks = (b for f in files for b in _iter_file(f)) if files else src.iter_bytes()
                    hsh.update(b'\0raster\0')
                    for b in chunks:
                        hsh.update(b)
                self._hash = hsh.hexdigest()
            return self._hash
