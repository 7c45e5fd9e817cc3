"""Reads only the part of a reference map a view can see: the frustum clipped to the map's height range
and bounds, at the raster's own resolution where it can (unresampled), coarser under a size cap."""
from __future__ import annotations

import math

import numpy as np

from .raycast import GridArray

# Largest window read from the map, per side.  Beyond this the view's far field is coarse anyway.
MAX_DSM_WINDOW = 2048


def map_bounds(refmap) -> tuple[float, float, float, float]:
    b = refmap.bounds
    b = (b.xmin, b.ymin, b.xmax, b.ymax) if hasattr(b, 'xmin') else tuple(b)
    return tuple(float(v) for v in b)


def grid_res(grid) -> float:
    return float(max(grid.res))


def _initial_height_range(refmap, bounds) -> tuple[float, float]:
    """Height range from a coarse point sample: cheap for any map size; refined per window."""
    xs = np.linspace(bounds[0], bounds[2], 48)
    ys = np.linspace(bounds[1], bounds[3], 48)
    gx, gy = np.meshgrid(xs, ys)
    h = np.asarray(refmap.dsm_height(np.stack([gx.ravel(), gy.ravel()], axis=1)), dtype=np.float64)
    if not np.any(np.isfinite(h)):
        return 0.0, 1.0
    return float(np.nanmin(h)), float(np.nanmax(h))


def _ray_window(C, dirs, z_lo, z_hi, bounds, max_range):
    """Bounding box (xmin, ymin, xmax, ymax) of the ray segments inside the slab, clipped to the map."""
    xmin, ymin, xmax, ymax = bounds
    far = math.hypot(max(abs(C[0] - xmin), abs(C[0] - xmax)), max(abs(C[1] - ymin), abs(C[1] - ymax)))
    far += abs(C[2] - z_lo) + abs(C[2] - z_hi) + 1.0
    t_cap = far if max_range is None else min(far, float(max_range))
    dz = dirs[:, 2]
    with np.errstate(divide='ignore', invalid='ignore'):
        t_a = np.where(dz < -1e-12, (z_hi - C[2]) / dz, 0.0)
        t_b = np.where(dz < -1e-12, (z_lo - C[2]) / dz, np.where(dz > 1e-12, (z_hi - C[2]) / dz, t_cap))
    t_a = np.clip(t_a, 0.0, t_cap)
    t_b = np.clip(t_b, 0.0, t_cap)
    ok = t_b > t_a
    if C[2] > z_hi:
        ok &= dz < 0
    if not ok.any():
        return None
    pts = np.concatenate([C[:2] + t_a[ok, None] * dirs[ok, :2], C[:2] + t_b[ok, None] * dirs[ok, :2]])
    lo = np.maximum(pts.min(axis=0), [xmin, ymin])
    hi = np.minimum(pts.max(axis=0), [xmax, ymax])
    if np.any(hi < lo):
        return None
    return float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1])


def capped_gsd(window, gsd: float, cap: int) -> float:
    side = max(window[2] - window[0], window[3] - window[1])
    return max(gsd, side / (cap - 4))


def read_aligned(read, grid, window, gsd: float, read_native=None) -> GridArray:
    """``read(xmin, ymin, xmax, ymax, gsd)`` for ``window``; at the raster's own (square)
    resolution the window is snapped to its pixel edges, so the read returns the stored pixels
    unresampled (a half-pixel-shifted resample would blur the DSM surface and the texture).
    ``read_native(col0, row0, w, h)``, where the map offers one, reads those pixels directly."""
    (rx, ry), (x0, y0) = grid.res, grid.origin
    xmin, ymin, xmax, ymax = window
    if abs(rx - ry) < 1e-9 * rx and abs(gsd - rx) < 1e-9 * rx:
        c_lo = math.floor((xmin - x0) / rx + 1e-9)
        c_hi = math.ceil((xmax - x0) / rx - 1e-9)
        r_lo = math.floor((y0 - ymax) / ry + 1e-9)
        r_hi = math.ceil((y0 - ymin) / ry - 1e-9)
        xmin, xmax = x0 + (c_lo - 0.5) * rx, x0 + (max(c_hi, c_lo + 1) + 0.5) * rx
        ymax, ymin = y0 - (r_lo - 0.5) * ry, y0 - (max(r_hi, r_lo + 1) + 0.5) * ry
        if read_native is not None:   # the stored pixels themselves, no resampling pass
            c_hi, r_hi = max(c_hi, c_lo + 1), max(r_hi, r_lo + 1)
            data = read_native(c_lo, r_lo, c_hi - c_lo + 1, r_hi - r_lo + 1)
            return GridArray(data=np.asarray(data), origin=(x0 + c_lo * rx, y0 - r_lo * ry), res=(rx, ry))
    data, g = read(xmin, ymin, xmax, ymax, gsd)
    return GridArray.from_grid(np.asarray(data), g)


def read_dsm_window(refmap, C, dirs, max_range) -> GridArray | None:
    """Read the DSM under the frustum, growing the height slab until it holds the window's range.

    The DSM is read at its own resolution (the surface the renderer draws is then exactly the
    surface ``dsm_height`` samples), coarser only when the window would exceed the size cap.
    """
    bounds = map_bounds(refmap)
    z_lo, z_hi = _initial_height_range(refmap, bounds)
    z_lo, z_hi = z_lo - 2.0, z_hi + 2.0
    native = grid_res(refmap.dsm)
    dsm = None
    for _ in range(4):
        win = _ray_window(C, dirs, z_lo, z_hi, bounds, max_range)
        if win is None:
            return None
        gsd = capped_gsd(win, native, MAX_DSM_WINDOW)
        pad = 2.0 * gsd
        win = (max(bounds[0], win[0] - pad), max(bounds[1], win[1] - pad),
               min(bounds[2], win[2] + pad), min(bounds[3], win[3] + pad))
        dsm = read_aligned(refmap.read_dsm_region, refmap.dsm, win, gsd)
        data = dsm.data.astype(np.float32, copy=False)
        dsm = GridArray(data=data, origin=dsm.origin, res=dsm.res)
        if not np.any(np.isfinite(data)):
            return dsm
        lo, hi = float(np.nanmin(data)), float(np.nanmax(data))
        if lo - 1.0 >= z_lo and hi <= z_hi:
            return dsm
        z_lo, z_hi = min(z_lo, lo - 2.0), max(z_hi, hi + 2.0)
    return dsm


__all__ = ['MAX_DSM_WINDOW', 'map_bounds', 'grid_res', 'capped_gsd', 'read_aligned', 'read_dsm_window']
