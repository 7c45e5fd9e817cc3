"""Writes a town as an AnyVisLoc scene folder, block by block, so a 20000 x 20000 px map is produced in
bounded memory."""
from __future__ import annotations

import dataclasses
import struct
import zlib
from pathlib import Path

import cv2
import numpy as np

from ..anyvisloc import MapMode, write_reference
from .builder import make_layout
from .canvas import Window
from .layout import TownLayout
from .lighting import sun_step
from .ortho import rasterize_window
from .spec import FACADE_STYLES, GENERATOR_VERSION, MODES, TownSpec

_SEASONS = {'aerial': 'summer', 'satellite': 'autumn'}


class PngStream:
    """Writes a PNG one band of rows at a time (the format's IDAT stream is just zlib).

    Used for maps too large to hold in memory: cv2.imwrite and GDAL's PNG driver both need the whole
    image (GDAL's PNG is CreateCopy-only, i.e. needs a complete temporary raster first).
    """

    def __init__(self, path: Path, width: int, height: int, channels: int):
        self.path, self.width, self.height, self.ch = Path(path), width, height, channels
        self.f = open(self.path, 'wb')
        self.f.write(b'\x89PNG\r\n\x1a\n')
        colour_type = {1: 0, 3: 2}[channels]
        self._chunk(b'IHDR', struct.pack('>IIBBBBB', width, height, 8, colour_type, 0, 0, 0))
        self.z = zlib.compressobj(6)
        self.rows = 0

    def _chunk(self, kind: bytes, data: bytes):
        self.f.write(struct.pack('>I', len(data)) + kind + data
                     + struct.pack('>I', zlib.crc32(kind + data) & 0xFFFFFFFF))

    def write_rows(self, rows: np.ndarray):
        rows = np.ascontiguousarray(rows, np.uint8).reshape(rows.shape[0], -1)
        if rows.shape[1] != self.width * self.ch:
            raise ValueError(f"{self.path}: row width {rows.shape[1]} != {self.width * self.ch}")
        out = np.empty((rows.shape[0], rows.shape[1] + 1), np.uint8)
        out[:, 0] = 1                                        # PNG filter 1 (Sub)
        out[:, 1:1 + self.ch] = rows[:, :self.ch]
        out[:, 1 + self.ch:] = rows[:, self.ch:] - rows[:, :-self.ch]   # uint8 wrap-around is the filter
        data = self.z.compress(out.tobytes())
        if data:
            self._chunk(b'IDAT', data)
        self.rows += rows.shape[0]

    def close(self):
        if self.rows != self.height:
            raise ValueError(f"{self.path}: wrote {self.rows} rows of {self.height}")
        self._chunk(b'IDAT', self.z.flush())
        self._chunk(b'IEND', b'')
        self.f.close()


def block_mean(a: np.ndarray, k: int) -> np.ndarray:
    """k x k block means; a partial cell at the map's edge averages the pixels it has.  One code path
    for full and partial cells, so a block-wise run rounds exactly like a whole-map run."""
    if k == 1:
        return a.astype(np.float32)
    h, w = a.shape
    H, W = -(-h // k), -(-w // k)
    p = np.full((H * k, W * k), np.nan, np.float64)
    p[:h, :w] = a
    return np.nanmean(p.reshape(H, k, W, k), axis=(1, 3)).astype(np.float32)


def geo_anchor(spec: TownSpec) -> dict:
    rng = np.random.default_rng([int(spec.seed), 0x6E0])
    return {'crs': 'EPSG:32633', 'origin_easting': 400000.0 + 1000.0 * int(rng.integers(0, 150)),
            'origin_northing': 5200000.0 + 1000.0 * int(rng.integers(0, 200)), 'synthetic': True}


def write_rgb_png(path: Path, rgb: np.ndarray):
    img = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR) if rgb.ndim == 3 else rgb
    if not cv2.imwrite(str(path), img):
        raise OSError(f"cv2.imwrite failed for {path}")


def write_mode(layout: TownLayout, spec: TownSpec, mode: str, out: Path, block_px, map_format: str,
               geo: dict, season: str) -> MapMode:
    n = spec.mode_size_px(mode)
    k = spec.dsm_factor(mode)
    g = spec.mode_gsd(mode)
    nd = -(-n // k)
    block = int(block_px) if block_px else (n if n <= 4096 else 2048)
    block = max(k, (block // k) * k)
    map_name = f'{mode}_map.png' if map_format == 'png' else f'{mode}_map.tif'
    paths = {'map': out / map_name, 'dsm': out / f'{mode}_dsm.npy', 'facade': out / f'{mode}_facade.png',
             'style': out / f'{mode}_facade_style.png'}
    dsm = np.lib.format.open_memmap(paths['dsm'], mode='w+', dtype=np.float32, shape=(nd, nd))
    single = block >= n
    tif = None
    if map_format == 'geotiff':
        import rasterio
        from rasterio.transform import Affine
        tif = rasterio.open(
            paths['map'], 'w', driver='GTiff', width=n, height=n, count=3, dtype='uint8', crs=geo['crs'],
            transform=Affine(g, 0.0, geo['origin_easting'] - g / 2, 0.0, -g, geo['origin_northing'] + g / 2),
            tiled=True, blockxsize=512, blockysize=512, compress='deflate', predictor=2, photometric='RGB',
            BIGTIFF='IF_SAFER')
    streams = {}
    if not single:
        if map_format == 'png':
            streams['map'] = PngStream(paths['map'], n, n, 3)
        streams['facade'] = PngStream(paths['facade'], n, n, 3)
        streams['style'] = PngStream(paths['style'], n, n, 1)
    try:
        for r0 in range(0, n, block):
            rows = min(block, n - r0)
            strip = {'map': np.zeros((rows, n, 3), np.uint8), 'facade': np.zeros((rows, n, 3), np.uint8),
                     'style': np.zeros((rows, n), np.uint8)}
            for c0 in range(0, n, block):
                cols = min(block, n - c0)
                rw = rasterize_window(layout, spec, Window(r0, c0, rows, cols), mode, season=season)
                dm = block_mean(rw.dsm, k)
                dsm[r0 // k:r0 // k + dm.shape[0], c0 // k:c0 // k + dm.shape[1]] = dm
                strip['map'][:, c0:c0 + cols] = rw.rgb
                strip['facade'][:, c0:c0 + cols] = rw.facade
                strip['style'][:, c0:c0 + cols] = rw.facade_style
                if tif is not None:
                    from rasterio.windows import Window as RWindow
                    tif.write(rw.rgb.transpose(2, 0, 1), window=RWindow(c0, r0, cols, rows))
            if single:
                if map_format == 'png':
                    write_rgb_png(paths['map'], strip['map'])
                write_rgb_png(paths['facade'], strip['facade'])
                write_rgb_png(paths['style'], strip['style'])
            else:
                for key, s in streams.items():
                    s.write_rows(strip[key])
        for s in streams.values():
            s.close()
    finally:
        if tif is not None:
            tif.close()
        dsm.flush()
        del dsm
    off = (k - 1) / 2 * g
    return MapMode(name=mode, map_path=paths['map'], dsm_path=paths['dsm'], map_resolution=(g, g),
                   dsm_resolution=(k * g, k * g), map_origin_local=(0.0, 0.0), dsm_origin_local=(off, off),
                   extra={'facade_path': paths['facade'].name, 'facade_style_path': paths['style'].name})


def spec_json(spec: TownSpec) -> dict:
    d = dataclasses.asdict(spec)
    return {k: (list(v) if isinstance(v, tuple) else v) for k, v in d.items()}


def generate_town(spec: TownSpec, out_dir, *, block_px: int | None = None, map_format: str = 'png',
                  layout: TownLayout | None = None, seasons: dict[str, str] | None = None,
                  extra: dict | None = None) -> Path:
    """Write an AnyVisLoc scene folder for ``spec`` (both modes) and return it.

    Files: ``<mode>_map.png`` (or ``.tif``), ``<mode>_dsm.npy`` (float32), ``<mode>_facade.png`` (RGB wall
    colour per building footprint), ``<mode>_facade_style.png`` (uint8 FACADE_STYLES id) for
    mode in aerial / satellite, and ``<scene_id>_reference.json``.

    ``block_px``: the render block (default: the whole map up to 4096 px, else 2048 px blocks).  Maps
    of one block are written with cv2.imwrite; larger ones stream rows into the PNGs and write the
    DSM through a memory map, so memory stays bounded by one strip of blocks.
    ``map_format='geotiff'`` writes each map as a tiled, deflate-compressed GeoTIFF in the synthetic
    CRS instead of a PNG (readable window by window with rasterio, and by cv2.imread).
    ``layout`` (default ``make_layout(spec)``) and ``seasons`` (mode -> 'summer' | 'autumn', default
    aerial summer and satellite autumn) let a hard case draw a changed town (``hard_cases.py``);
    ``extra`` entries are added to the ``synthetic`` block of the reference JSON.
    """
    if map_format not in ('png', 'geotiff'):
        raise ValueError(f"generate_town: map_format must be 'png' or 'geotiff', got {map_format!r}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    layout = make_layout(spec) if layout is None else layout
    seasons = {**_SEASONS, **(seasons or {})}
    geo = geo_anchor(spec)
    modes = {m: write_mode(layout, spec, m, out, block_px, map_format, geo, seasons[m]) for m in MODES}
    sun = {}
    for m in MODES:
        az, el = spec.mode_sun(m)
        sun[m] = {'azimuth_deg': round(sun_step(az)[1], 6), 'elevation_deg': el, 'requested_azimuth_deg': az}
    extra = {'synthetic': {
        'generator': 'anyvisloc_ros.data.synthetic.town', 'version': GENERATOR_VERSION,
        'spec': spec_json(spec),
        'satellite_shift_m': list(spec.resolved_shift()),
        'satellite_shift_meaning': 'satellite pixel (r, c) shows local (c*res, r*res) + shift; '
                                   'the stated map_origin_local omits it (misregistration)',
        'sun': sun, 'season': {m: seasons[m] for m in MODES},
        'dsm_content': 'terrain + buildings + tree canopy + cars, block mean of a map-resolution height field',
        'facade_styles': {str(k): v for k, v in FACADE_STYLES.items()},
        'counts': {'buildings': len(layout.buildings), 'trees': int(len(layout.trees.radius)),
                   'cars': int(len(layout.cars.length)), 'roads': len(layout.roads),
                   'fields': len(layout.fields), 'water_bodies': len(layout.water)},
        **(extra or {}),
    }}
    write_reference(out, spec.scene_id, modes, geo=geo, extra=extra)
    return out


__all__ = ['PngStream', 'generate_town']
