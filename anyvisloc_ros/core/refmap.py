"""Reference map: orthophoto + DSM in the ENU ``map`` frame, read in windows.

The map is format-free: it holds two raster sources (:mod:`anyvisloc_ros.core.raster`) and their
grids.  :meth:`ReferenceMap.open_geotiff` and :meth:`ReferenceMap.from_arrays` build one here;
the AnyVisLoc scene loader and the path dispatcher live in :mod:`anyvisloc_ros.data.maps`
(docs/design.md, Reference map).

Grid convention (both rasters): integer pixel coordinates are pixel *centres*; rows go south.
Pixel (r, c) of a :class:`RasterGrid` has its centre at ``(x0 + c*rx, y0 - r*ry)`` in the map
frame, and the ortho's pixel (0, 0) centre is the map origin.

Images are RGB uint8 everywhere.  Outside the map, ortho pixels are 0 and DSM values NaN.
"""
from __future__ import annotations

import hashlib
import json
import math
import threading
from pathlib import Path

import numpy as np

from anyvisloc_ros.core.geo import GeoAnchor
from anyvisloc_ros.core.raster import (ArrayRaster, RasterGrid, RasterioRaster, bilinear_separable, check_north_up,
                                       iter_file, open_rasterio, remembered_digest, snap, split_index)
from anyvisloc_ros.errors import RefMapError

__all__ = ['MAX_REGION_PX', 'RasterGrid', 'RefMapError', 'ReferenceMap']

#: Refuse region reads whose output would exceed this many pixels (an accidental whole-map read).
MAX_REGION_PX = 1 << 28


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
    def open_geotiff(cls, ortho_path, dsm_path, mode: str = 'aerial', geoid_undulation: float | None = None,
                     name: str | None = None) -> ReferenceMap:
        """Open an ortho + DSM GeoTIFF pair (north-up, same projected CRS).

        rasterio's transform is the outer corner of pixel (0, 0) in both PixelIsArea and
        PixelIsPoint files (GDAL shifts PixelIsPoint tie points by half a pixel unless
        GTIFF_POINT_GEO_IGNORE is set), so pixel centres are at +0.5 px.  The map origin (and
        the anchor origin) is the centre of ortho pixel (0, 0).

        A missing file raises FileNotFoundError; every other problem :class:`RefMapError` naming
        the file: GDAL cannot open it, no CRS, not north-up, CRSs differ, a non-finite
        geotransform, an ortho not 8-bit with 1/3/4 bands, and (when first read) damaged pixels."""
        ortho_path, dsm_path = Path(ortho_path), Path(dsm_path)
        ods = open_rasterio(ortho_path, 'ortho GeoTIFF')
        try:
            dds = open_rasterio(dsm_path, 'DSM GeoTIFF')
        except Exception:
            ods.close()
            raise
        try:
            for ds, p in ((ods, ortho_path), (dds, dsm_path)):
                if ds.crs is None:
                    raise RefMapError(f"{p}: the GeoTIFF has no CRS")
                check_north_up(ds, p)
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
            try:
                ortho = RasterGrid((ods.height, ods.width), (to.a, -to.e), (0.0, 0.0))
            except ValueError as e:
                raise RefMapError(f"{ortho_path}: {e}") from None
            try:
                dsm = RasterGrid((dds.height, dds.width), (td.a, -td.e),
                                 (td.c + 0.5 * td.a - e0, td.f + 0.5 * td.e - n0))
            except ValueError as e:
                raise RefMapError(f"{dsm_path}: {e}") from None
            osrc = RasterioRaster('ortho', ortho_path, ods)
            dsrc = RasterioRaster('dsm', dsm_path, dds)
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
        map-frame (x, y) of DSM pixel (0, 0) centre.  Resolutions: a number or (rx, ry).
        Arrays of the wrong dtype or shape, empty ones, and resolutions or an origin that are not
        finite (resolutions > 0) raise :class:`RefMapError`; the DSM may hold NaN (no data)."""
        o = np.asarray(ortho_rgb)
        if o.ndim != 3 or o.shape[2] != 3 or o.dtype != np.uint8 or o.size == 0:
            raise RefMapError(f"ortho_rgb must be a non-empty (H, W, 3) uint8 RGB array, got {o.dtype} {o.shape}")
        d = np.asarray(dsm)
        if d.ndim != 2 or d.dtype.kind not in 'iuf' or d.size == 0:
            raise RefMapError(f"dsm must be a non-empty 2-D array of real numbers, got {d.dtype} {d.shape}")

        def pair(v, what):
            try:
                v = np.broadcast_to(np.asarray(v, dtype=np.float64), (2,))
            except (TypeError, ValueError):
                raise RefMapError(f"{what} must be a number or two numbers, got {v!r}") from None
            return float(v[0]), float(v[1])
        try:
            ortho = RasterGrid(o.shape[:2], pair(ortho_res, 'ortho_res'), (0.0, 0.0))
            dgrid = RasterGrid(d.shape, pair(dsm_res, 'dsm_res'), pair(dsm_origin, 'dsm_origin'))
        except RefMapError:
            raise
        except ValueError as e:
            raise RefMapError(f"from_arrays: {e}") from None
        return cls(name=name, mode=mode, anchor=anchor, ortho=ortho, dsm=dgrid,
                   ortho_src=ArrayRaster('ortho', o.shape[:2], array=o),
                   dsm_src=ArrayRaster('dsm', d.shape, array=d))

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
        vals = bilinear_separable(win, u - c_lo, v - r_lo)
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
            c = np.clip(snap(cr[:, 0]), 0, W - 1)
            r = np.clip(snap(cr[:, 1]), 0, H - 1)
            ci, cf = split_index(c, W)
            ri, rf = split_index(r, H)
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
        """sha256 over the map's pixels (file bytes, streamed) and grid parameters; cached in the
        object, and for file-backed maps on disk too (:func:`~anyvisloc_ros.core.raster.remembered_digest`):
        reading a 6.6 GB city map took 27 s of every start (docs/design.md, Gallery cache)."""
        with self._hash_lock:
            if self._hash is None:
                srcs = (self._ortho_src, self._dsm_src)
                backing = [getattr(src, 'backing', None) or getattr(src, 'files', ()) for src in srcs]
                files = [f for b in backing for f in b]
                every_file = all(backing)
                grid = {'ortho': self.ortho.to_dict(), 'dsm': self.dsm.to_dict()}
                self._hash = (remembered_digest(files, grid, lambda: self._compute_hash(grid)) if every_file
                              else self._compute_hash(grid))
            return self._hash

    def _compute_hash(self, grid: dict) -> str:
        hsh = hashlib.sha256(b'anyvisloc_ros.refmap/1\n')
        hsh.update(json.dumps(grid, sort_keys=True).encode())
        for src in (self._ortho_src, self._dsm_src):
            files = getattr(src, 'files', ())
            chunks = (b for f in files for b in iter_file(f)) if files else src.iter_bytes()
            hsh.update(b'\0raster\0')
            for b in chunks:
                hsh.update(b)
        return hsh.hexdigest()
