"""Raster backends of the reference map: one north-up raster each, read in windows.

Every source has ``shape``, ``read``, ``read_blocks``, ``gather``, ``iter_bytes`` and ``close``
and answers in-bounds windows only: ortho -> (h, w, 3) RGB uint8, dsm -> (h, w) float32 with NaN
for no-data.
"""
from anyvisloc_ros.core.raster.array import STRIP_BYTES, ArrayRaster
from anyvisloc_ros.core.raster.geotiff import (DSM_IN_MEMORY_PX, GATHER_WINDOW_PX, GEOTIFF_SUFFIXES, RasterioRaster,
                                               check_north_up, iter_file, open_rasterio)
from anyvisloc_ros.core.raster.digest_memo import FileIdentity, file_identity, recall, remember, remembered_digest
from anyvisloc_ros.core.raster.grid import RasterGrid
from anyvisloc_ros.core.raster.png_cache import (dir_writable, image_size, load_image_rgb, png_memmap, rgb_from_bands,
                                                 user_cache_dir)
from anyvisloc_ros.core.raster.sampling import bilinear_separable, lerp, snap, split_index

__all__ = ['DSM_IN_MEMORY_PX', 'GATHER_WINDOW_PX', 'GEOTIFF_SUFFIXES', 'STRIP_BYTES', 'ArrayRaster', 'FileIdentity',
           'RasterGrid', 'RasterioRaster', 'bilinear_separable', 'check_north_up', 'dir_writable', 'file_identity',
           'image_size', 'iter_file', 'lerp', 'load_image_rgb', 'open_rasterio', 'png_memmap', 'recall', 'remember',
           'remembered_digest', 'rgb_from_bands', 'snap',
           'split_index', 'user_cache_dir']
