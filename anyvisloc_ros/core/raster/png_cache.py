"""PNG maps: decoded whole when small, else converted once into a memory-mappable ``.npy`` cache.

A PNG cannot be read in windows, so a large one is streamed strip by strip through GDAL's PNG
driver into the cache (peak memory: one strip) and memory-mapped from there.
"""
from __future__ import annotations

import hashlib
import logging
import os
from pathlib import Path

import cv2
import numpy as np

from anyvisloc_ros.core.raster.array import STRIP_BYTES
from anyvisloc_ros.core.npz import DEFLATE_MAX_RATIO
from anyvisloc_ros.core.raster.geotiff import READ_ERRORS, open_rasterio
from anyvisloc_ros.errors import RefMapError

__all__ = ['dir_writable', 'image_size', 'load_image_rgb', 'png_memmap', 'rgb_from_bands', 'user_cache_dir']

log = logging.getLogger(__name__)


def dir_writable(d: Path) -> bool:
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


def user_cache_dir() -> Path:
    base = os.environ.get('XDG_CACHE_HOME') or str(Path.home() / '.cache')
    return Path(base) / 'anyvisloc_ros' / 'map_cache'


def rgb_from_bands(a: np.ndarray, path: Path) -> np.ndarray:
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


def png_memmap(path: Path, shape: tuple[int, int], cache_dir: Path) -> tuple[np.ndarray, Path]:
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
    from rasterio.errors import RasterioError
    from rasterio.windows import Window
    # GDAL's block cache defaults to 5 % of RAM; a strip-by-strip copy needs none of it.
    with rasterio.Env(GDAL_CACHEMAX=64):
        ds = open_rasterio(path, 'map image')
        try:
            if (ds.height, ds.width) != (h, w):
                raise RefMapError(f"{path}: size changed while opening ({ds.height}x{ds.width} vs {h}x{w})")
            mm = np.lib.format.open_memmap(tmp, mode='w+', dtype=np.uint8, shape=(h, w, 3))
            step = max(1, STRIP_BYTES // (w * 3))
            for r in range(0, h, step):   # top to bottom: the order a PNG decoder reads in
                n = min(step, h - r)
                try:
                    block = ds.read(window=Window(0, r, w, n))
                except (RasterioError, *READ_ERRORS) as e:
                    raise RefMapError(f"{path}: cannot decode rows {r}..{r + n - 1} (corrupt or truncated "
                                      f"PNG?): {type(e).__name__}: {str(e)[:200]}") from None
                mm[r:r + n] = rgb_from_bands(block, path)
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


def load_image_rgb(path: Path) -> np.ndarray:
    """The whole image, RGB uint8; :class:`RefMapError` naming it when OpenCV cannot decode it."""
    try:
        img = cv2.imread(str(path), cv2.IMREAD_COLOR)  # BGR
    except cv2.error as e:
        raise RefMapError(f"{path}: OpenCV could not decode the map image: {str(e).strip()[:200]}") from None
    if img is None:
        raise RefMapError(f"{path}: OpenCV could not decode the map image (corrupt, truncated or not an image?)")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def image_size(path: Path) -> tuple[int, int]:
    """(H, W) from the header only (GDAL reads just the PNG IHDR).

    A PNG whose header declares more pixels than its bytes can hold (deflate expands at most
    1032:1) is refused with :class:`RefMapError` before anything is allocated or cached."""
    ds = open_rasterio(path, 'map image')
    try:
        h, w, bands, driver = ds.height, ds.width, ds.count, ds.driver
    finally:
        ds.close()
    raw = h * (w * bands + 1)   # + 1: the filter byte of each row
    size = path.stat().st_size
    if driver == 'PNG' and raw > DEFLATE_MAX_RATIO * size:
        raise RefMapError(f"{path}: the PNG header says {w}x{h} px x {bands} bands ({raw} bytes), more than "
                          f"its {size} bytes can hold (corrupt or hostile file)")
    return h, w
