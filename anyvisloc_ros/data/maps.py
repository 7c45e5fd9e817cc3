"""Open a reference map from disk: an AnyVisLoc scene, a GeoTIFF pair, or a folder holding one.

The AnyVisLoc scene is read here, in ``data``, because it needs the scene reader; the
:class:`~anyvisloc_ros.core.refmap.ReferenceMap` it builds is format-free (docs/design.md,
Reference map).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from anyvisloc_ros.core.camera import local_to_map
from anyvisloc_ros.core.geo import GeoAnchor
from anyvisloc_ros.core.npz import NPY_READ_ERRORS
from anyvisloc_ros.core.raster import (GEOTIFF_SUFFIXES, ArrayRaster, RasterGrid, RasterioRaster, dir_writable,
                                       image_size, load_image_rgb, open_rasterio, png_memmap, user_cache_dir)
from anyvisloc_ros.core.refmap import ReferenceMap
from anyvisloc_ros.data.anyvisloc import is_views_folder, read_reference, views_source
from anyvisloc_ros.errors import AnyVisLocFormatError

__all__ = ['DEFAULT_MEMMAP_THRESHOLD_PX', 'open_anyvisloc', 'open_map', 'resolve_map']

#: A PNG larger than this (pixels) is converted into a memory-mapped cache instead of loaded.
DEFAULT_MEMMAP_THRESHOLD_PX = 64_000_000


def open_anyvisloc(scene, mode: str = 'aerial', cache_dir=None, anchor: GeoAnchor | None = None,
                   memmap_threshold_px: int = DEFAULT_MEMMAP_THRESHOLD_PX) -> ReferenceMap:
    """Open one mode of an AnyVisLoc scene (folder or ``*_reference.json``).

    The anchor is ``anchor`` if given, else the JSON's ``geo`` block, else None.  A map
    image above ``memmap_threshold_px`` pixels is cached as a memory-mappable ``.npy`` in
    ``cache_dir`` (default ``<scene>/.anyvisloc_cache``, or the XDG cache directory when
    the scene folder is read-only).

    Errors: :class:`AnyVisLocFormatError` for the reference JSON and the ``.npy`` DSM (naming the
    JSON and ``modes.<mode>.<key>``: unreadable, an archive, not a non-empty 2-D real array, a
    header that claims more than the file holds); :class:`RefMapError` naming a map image or
    GeoTIFF GDAL/OpenCV cannot open or decode (also when first read), or a PNG whose header
    claims more pixels than its bytes can hold; FileNotFoundError for a missing GeoTIFF."""
    ref = read_reference(scene)
    m = ref.mode(mode)
    if anchor is None and ref.geo is not None:
        anchor = GeoAnchor.from_geo_block(ref.geo, ref.path, source='reference-json')
    # Local (x east, y south) -> map (x east, y north); both grids count rows southwards.
    ox, oy = local_to_map(np.array(m.map_origin_local))
    dx, dy = local_to_map(np.array(m.map_origin_local) + np.array(m.dsm_origin_local))

    map_path = m.map_path
    cache_path = None
    if map_path.suffix.lower() in GEOTIFF_SUFFIXES:
        osrc = RasterioRaster('ortho', map_path, open_rasterio(map_path, 'map image'))
    else:
        h, w = image_size(map_path)
        if h * w > memmap_threshold_px:
            if cache_dir is None:
                cache_dir = ref.folder / '.anyvisloc_cache'
                if not dir_writable(ref.folder):
                    cache_dir = user_cache_dir()
            arr, cache_path = png_memmap(map_path, (h, w), Path(cache_dir))
            osrc = ArrayRaster('ortho', (h, w), array=arr, files=(map_path,))
        else:
            osrc = ArrayRaster('ortho', (h, w), loader=lambda p=map_path: load_image_rgb(p),
                                files=(map_path,))
    ortho = _grid(ref.path, f"modes.{mode}.map_path", map_path, osrc.shape, m.map_resolution, (ox, oy))

    dsm_path = m.dsm_path
    if dsm_path.suffix.lower() in GEOTIFF_SUFFIXES:
        dsrc = RasterioRaster('dsm', dsm_path, open_rasterio(dsm_path, 'DSM'))
    else:
        dsrc = ArrayRaster('dsm', *_npy_dsm(ref.path, f"modes.{mode}.dsm_path", dsm_path), backing=(dsm_path,))
    dsm = _grid(ref.path, f"modes.{mode}.dsm_path", dsm_path, dsrc.shape, m.dsm_resolution, (dx, dy))
    return ReferenceMap(name=ref.scene_id, mode=mode, anchor=anchor, ortho=ortho, dsm=dsm, ortho_src=osrc,
               dsm_src=dsrc, ortho_path=map_path, dsm_path=dsm_path, ortho_cache_path=cache_path)


def _npy_dsm(ref_path: Path, field_name: str, path: Path) -> tuple[tuple[int, int], np.ndarray]:
    """A ``.npy`` DSM, memory-mapped: (shape, array).  The header is checked against the file size
    by the memory map itself, so a header that claims more than the file holds is refused."""
    try:
        d = np.load(path, mmap_mode='r', allow_pickle=False)
    except NPY_READ_ERRORS as e:
        raise AnyVisLocFormatError(ref_path, field_name, f"cannot read {path}: {type(e).__name__}: "
                                                         f"{str(e)[:200]}") from None
    if not isinstance(d, np.ndarray):
        d.close()   # an npz archive, not one array
        raise AnyVisLocFormatError(ref_path, field_name, f"{path}: DSM must be one .npy array, not an archive")
    if d.ndim == 3 and d.shape[2] == 1:
        d = d[..., 0]
    if d.ndim != 2 or d.dtype.kind not in 'iuf' or d.size == 0:
        raise AnyVisLocFormatError(ref_path, field_name, f"{path}: DSM must be a non-empty 2-D array of "
                                                         f"real numbers, got {d.dtype} {d.shape}")
    return d.shape, d


def _grid(ref_path: Path, field_name: str, path: Path, shape, res, origin) -> RasterGrid:
    try:
        return RasterGrid(shape, res, origin)
    except ValueError as e:
        raise AnyVisLocFormatError(ref_path, field_name, f"{path}: {e}") from None


def open_map(path, mode: str = 'aerial', dsm_path=None, **kw) -> ReferenceMap:
    """Auto-detect: a scene folder / ``*_reference.json`` (AnyVisLoc), an ortho ``.tif``
    with ``dsm_path``, or a folder holding ``ortho.tif`` and ``dsm.tif``."""
    p = Path(path)
    if not p.exists():
        raise FileNotFoundError(f"reference map not found: {p}")
    if p.is_file() and p.suffix.lower() in GEOTIFF_SUFFIXES:
        if dsm_path is None:
            raise ValueError(f"{p}: a GeoTIFF ortho needs dsm_path (the DSM GeoTIFF)")
        return ReferenceMap.open_geotiff(p, dsm_path, mode=mode, **kw)
    if p.is_dir() and not list(p.glob('*_reference.json')):
        o, d = p / 'ortho.tif', p / 'dsm.tif'
        if o.exists() and d.exists():
            return ReferenceMap.open_geotiff(o, d, mode=mode, **kw)
    return open_anyvisloc(p, mode=mode, **kw)


def resolve_map(samples_dir: Path, map_arg: str | None) -> Path:
    """The reference scene for a folder of samples: ``map_arg``, a source.json beside them, or the folder."""
    if map_arg:
        return Path(map_arg)
    return views_source(samples_dir) if is_views_folder(samples_dir) else samples_dir
