"""Colours of a view's rays: the ortho sampled with a footprint-matched mip level on the ground, facades
on walls, a sky gradient above the horizon, a flat grey off the map."""
from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from .dsm_window import capped_gsd, grid_res, map_bounds, read_aligned
from .facades import WALL_PALETTE, cell_hash01, is_vegetation, shade_facade
from .raycast import HIT_GROUND, HIT_OFFMAP, HIT_SKY, HIT_WALL, GridArray, RayCast

#: Colour of rays that would hit ground the map does not cover (RGB).
OFFMAP_RGB = (127, 127, 127)
SKY_ZENITH_RGB = (78, 128, 204)
SKY_HORIZON_RGB = (198, 212, 228)
MAX_ORTHO_WINDOW = 4096


@dataclass(frozen=True)
class Texture:
    """An RGB window and its 2x box-filtered pyramid (level l pixel = 2^l level-0 pixels)."""

    levels: tuple[np.ndarray, ...]
    grid: GridArray

    @classmethod
    def build(cls, img: np.ndarray, grid: GridArray, n_levels: int) -> Texture:
        levels = [np.ascontiguousarray(img[..., :3])]
        for _ in range(1, n_levels):
            h, w = levels[-1].shape[:2]
            if min(h, w) < 4:
                break
            levels.append(cv2.resize(levels[-1], (max(1, w // 2), max(1, h // 2)),
                                     interpolation=cv2.INTER_AREA))
        return cls(levels=tuple(levels), grid=grid)

    def sample(self, x: np.ndarray, y: np.ndarray, level: np.ndarray | None = None) -> np.ndarray:
        """Bilinear (and, with ``level``, trilinear between pyramid levels) RGB, float32 (N, 3)."""
        col, row = self.grid.to_pixel(x, y)
        if level is None or len(self.levels) == 1:
            return _remap(self.levels[0], col, row)
        level = np.clip(level, 0.0, len(self.levels) - 1.0)
        l0 = np.floor(level).astype(np.intp)
        out = np.zeros((len(x), 3), dtype=np.float32)
        for li in np.unique(l0):
            sel = np.nonzero(l0 == li)[0]
            s = 2.0 ** li
            a = _remap(self.levels[li], (col[sel] + 0.5) / s - 0.5, (row[sel] + 0.5) / s - 0.5)
            if li + 1 < len(self.levels):
                b = _remap(self.levels[li + 1], (col[sel] + 0.5) / (2 * s) - 0.5,
                           (row[sel] + 0.5) / (2 * s) - 0.5)
                wgt = (level[sel] - li).astype(np.float32)[:, None]
                a = a + (b - a) * wgt
            out[sel] = a
        return out


def _remap(img: np.ndarray, col: np.ndarray, row: np.ndarray) -> np.ndarray:
    """cv2.remap on a point list (reshaped to rows of 4096: remap wants 2-D maps)."""
    n = len(col)
    if n == 0:
        return np.zeros((0, 3), dtype=np.float32)
    width = 4096
    rows = -(-n // width)
    mx = np.full(rows * width, -1.0, dtype=np.float32)
    my = np.full(rows * width, -1.0, dtype=np.float32)
    mx[:n] = col
    my[:n] = row
    out = cv2.remap(img, mx.reshape(rows, width), my.reshape(rows, width), cv2.INTER_LINEAR,
                    borderMode=cv2.BORDER_REPLICATE)
    return out.reshape(-1, img.shape[2] if img.ndim == 3 else 1)[:n].astype(np.float32)


def _sky(dirs: np.ndarray) -> np.ndarray:
    e = np.clip(dirs[:, 2], 0.0, 1.0) ** 0.6
    zen = np.array(SKY_ZENITH_RGB, dtype=np.float32)
    hor = np.array(SKY_HORIZON_RGB, dtype=np.float32)
    return hor + (zen - hor) * e[:, None].astype(np.float32)


def shade(refmap, camera, dirs, pts, t, cast: RayCast, facade, mipmap) -> np.ndarray:
    n = len(dirs)
    out = np.empty((n, 3), dtype=np.float32)
    kind = cast.kind
    sky = kind == HIT_SKY
    out[sky] = _sky(dirs[sky])
    out[kind == HIT_OFFMAP] = np.array(OFFMAP_RGB, dtype=np.float32)
    surf = np.nonzero((kind == HIT_GROUND) | (kind == HIT_WALL))[0]
    if surf.size == 0:
        return np.clip(np.rint(out), 0, 255).astype(np.uint8)

    # ground footprint of each pixel: range / f, stretched by the grazing angle
    cos_inc = np.maximum(np.abs(dirs[surf, 2]), 0.05)
    footprint = t[surf] / camera.fx / np.sqrt(cos_inc)
    native = grid_res(refmap.ortho)
    bounds = map_bounds(refmap)
    x, y = pts[surf, 0], pts[surf, 1]
    walls = kind[surf] == HIT_WALL
    # wall colour is looked up one DSM cell inside the footprint (the roof side)
    cell = max(grid_res(refmap.dsm), native)
    xin, yin = x.copy(), y.copy()
    if walls.any():
        nrm = cast.normal[surf[walls]]
        xin[walls] -= nrm[:, 0] * cell
        yin[walls] -= nrm[:, 1] * cell
    xa, ya = np.concatenate([x, xin[walls]]), np.concatenate([y, yin[walls]])
    pad = 4.0 * cell
    win = (max(bounds[0], float(xa.min()) - pad), max(bounds[1], float(ya.min()) - pad),
           min(bounds[2], float(xa.max()) + pad), min(bounds[3], float(ya.max()) + pad))
    gsd = capped_gsd(win, max(native, float(np.min(footprint))), MAX_ORTHO_WINDOW)
    ortho = read_aligned(refmap.read_ortho_region, refmap.ortho, win, gsd, refmap.read_ortho)
    grid = ortho
    n_levels = 1 + max(0, int(math.ceil(math.log2(max(1.0, float(footprint.max()) / grid.res[0])))))
    tex = Texture.build(ortho.data, ortho, n_levels if mipmap else 1)
    level = np.log2(np.maximum(footprint / float(max(grid.res)), 1.0)) if mipmap else None
    ground = ~walls
    out[surf[ground]] = tex.sample(x[ground], y[ground], None if level is None else level[ground])

    if walls.any():
        ws = surf[walls]
        top_rgb = tex.sample(xin[walls], yin[walls], None)
        wall_rgb = None
        building = np.ones(len(ws), dtype=bool)
        if facade is not None:
            ogrid = refmap.ortho
            col, row = ogrid.map_to_pixel(np.stack([xin[walls], yin[walls]], axis=1)).T
            H, W = facade.shape[:2]
            ci = np.clip(np.rint(col), 0, W - 1).astype(np.intp)
            ri = np.clip(np.rint(row), 0, H - 1).astype(np.intp)
            wall_rgb = np.asarray(facade[ri, ci, :3], dtype=np.float32)
            building = wall_rgb.max(axis=1) > 0
        else:
            # without a facade raster, steps under green canopy are trees, not buildings
            building = ~is_vegetation(top_rgb)
        if wall_rgb is None:
            key = cell_hash01(np.floor(xin[walls] / 12.0), np.floor(yin[walls] / 12.0),
                          np.rint(cast.wall_top[ws] * 2))
            wall_rgb = WALL_PALETTE[(key * len(WALL_PALETTE)).astype(np.intp) % len(WALL_PALETTE)]
        col = shade_facade(x[walls], y[walls], pts[ws, 2], cast.normal[ws], cast.wall_base[ws],
                           cast.wall_top[ws], wall_rgb)
        # non-buildings (trees, terrain steps): the upper surface's colour, in shade
        foliage = top_rgb * 0.72 * (0.85 + 0.3 * cell_hash01(np.floor(x[walls] * 2), np.floor(pts[ws, 2] * 2),
                                                         np.floor(y[walls] * 2)))[:, None].astype(np.float32)
        out[ws] = np.where(building[:, None], col, foliage)
    return np.clip(np.rint(out), 0, 255).astype(np.uint8)


__all__ = ['OFFMAP_RGB', 'SKY_ZENITH_RGB', 'SKY_HORIZON_RGB', 'MAX_ORTHO_WINDOW', 'Texture', 'shade']
