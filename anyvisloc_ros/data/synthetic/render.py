"""Render a camera view of a reference map by ray casting its DSM height field.

Every pixel's ray (through K *and* the lens distortion) is marched from the camera centre
through the DSM to its first intersection, so buildings occlude what lies behind them and the
ground truth (``xyz``, ``depth``) is exact for the surface the renderer draws.  The surface is
the DSM sampled bilinearly, the same surface :meth:`ReferenceMap.dsm_height` returns, which is
what the localizer lifts its matches onto.

The march skips empty space with a max-height pyramid of the DSM window (each ray steps by the
coarsest block that is certainly clear, dropping a level when it is not), then takes half-cell
steps near the surface and refines the crossing by bisection.  Where the surface jumps by more
than :data:`WALL_STEP_M` within one cell the ray has hit a wall: it is shaded as a facade
(windows, floors, doors) instead of stretching the roof texture down the wall.

Only the part of the map the view can see is read: the frustum is clipped to the map's height
range and bounds, and the ortho is read for the bounding box of the pixels that hit it, at a
ground resolution matched to the view, with a size cap so that a horizon view of a 43k x 43k map
stays bounded in memory.
"""
from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from scipy.ndimage import maximum_filter

from ..anyvisloc import AnyVisLocFormatError, read_reference
from ...core.camera import Camera, Pose

#: Per-pixel surface classes in :attr:`RenderResult.hit`.
HIT_SKY, HIT_GROUND, HIT_WALL, HIT_OFFMAP = 0, 1, 2, 3
#: A surface rising more than this within one DSM cell is drawn as a wall (metres).
WALL_STEP_M = 1.5
#: Colour of rays that would hit ground the map does not cover (RGB).
OFFMAP_RGB = (127, 127, 127)
SKY_ZENITH_RGB = (78, 128, 204)
SKY_HORIZON_RGB = (198, 212, 228)
#: Generic wall colours for maps without a facade raster (plaster, brick, concrete, sandstone...).
WALL_PALETTE = np.array([[222, 214, 196], [186, 98, 74], [168, 166, 160], [214, 188, 140],
                         [236, 232, 224], [150, 120, 96], [196, 170, 150], [120, 128, 136]],
                        dtype=np.float32)
# Largest window read from the map, per side.  Beyond this the view's far field is coarse anyway.
MAX_DSM_WINDOW = 2048
MAX_ORTHO_WINDOW = 4096
# Sun direction in the map frame (from the south-east, 45 deg up) for the wall lighting.
_SUN = np.array([0.5, -0.5, 0.7071])
_FLOOR_M = 3.0       # storey height
_BAY_M = 3.2         # window spacing along a wall


# --------------------------------------------------------------------------------------------
# plain-array part: a raster window on a north-up grid
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class GridArray:
    """A raster window: pixel (r, c) has its centre at map ``(x0 + c*rx, y0 - r*ry)``."""

    data: np.ndarray
    origin: tuple[float, float]
    res: tuple[float, float]

    @classmethod
    def from_grid(cls, data: np.ndarray, grid) -> GridArray:
        """From an array and a ``RasterGrid``-like object (``origin``, ``res``)."""
        return cls(data=data, origin=tuple(float(v) for v in grid.origin),
                   res=tuple(float(v) for v in grid.res))

    @property
    def shape(self) -> tuple[int, int]:
        return self.data.shape[:2]

    def to_pixel(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Map (x, y) -> fractional (col, row)."""
        return (x - self.origin[0]) / self.res[0], (self.origin[1] - y) / self.res[1]

    @property
    def bounds(self) -> tuple[float, float, float, float]:
        """(xmin, ymin, xmax, ymax) of the pixel centres."""
        h, w = self.shape
        return (self.origin[0], self.origin[1] - (h - 1) * self.res[1],
                self.origin[0] + (w - 1) * self.res[0], self.origin[1])


def _bilinear(z: np.ndarray, c: np.ndarray, r: np.ndarray, grad: bool = False):
    """Bilinear sample of a 2-D float32 array at fractional (col, row), clamped at the edges.

    float32 arithmetic (``take`` gathers): about twice as fast as float64 fancy indexing, and
    1e-7 relative is far below any DSM's accuracy."""
    H, W = z.shape
    c = np.clip(c, 0.0, W - 1.0)
    r = np.clip(r, 0.0, H - 1.0)
    c0 = np.minimum(c.astype(np.intp), W - 2)
    r0 = np.minimum(r.astype(np.intp), H - 2)
    fc = (c - c0).astype(np.float32)
    fr = (r - r0).astype(np.float32)
    flat = z.ravel()
    i = r0 * W + c0
    z00, z01 = flat.take(i), flat.take(i + 1)
    i += W
    z10, z11 = flat.take(i), flat.take(i + 1)
    top = z00 + (z01 - z00) * fc
    bot = z10 + (z11 - z10) * fc
    val = top + (bot - top) * fr
    if not grad:
        return val
    dzdc = (z01 - z00) * (1.0 - fr) + (z11 - z10) * fr
    dzdr = bot - top
    return val, dzdc, dzdr


def _pad_to_2(z: np.ndarray) -> np.ndarray:
    # The bilinear gather needs a 2x2 neighbourhood; a 1-pixel-wide window is repeated.
    if z.shape[0] < 2:
        z = np.concatenate([z, z], axis=0)
    if z.shape[1] < 2:
        z = np.concatenate([z, z], axis=1)
    return z


@dataclass(frozen=True)
class _Pyramid:
    flat: np.ndarray      # all levels, concatenated
    offset: np.ndarray    # (top+1,) start of each level in ``flat``
    width: np.ndarray     # (top+1,) blocks per row of each level
    top: int              # coarsest level


def _max_pyramid(z: np.ndarray) -> _Pyramid:
    """Conservative bounds: level L, block (i, j) bounds the bilinear surface over the 3x3
    blocks of 2^L cells around it, so a step of at most 2^L cells from block (i, j) is clear
    of the surface when the ray stays above that bound."""
    # Bilinear values inside cell (r, c) never exceed the max of its four corners.
    d = z.copy()
    d[:-1, :] = np.maximum(d[:-1, :], z[1:, :])
    d[:, :-1] = np.maximum(d[:, :-1], d[:, 1:])
    top = max(1, min(8, int(math.ceil(math.log2(max(z.shape))))))
    levels, offsets, widths = [], [], []
    cur, off = d, 0
    for level in range(top + 1):
        if level:
            h, w = cur.shape
            if h % 2 or w % 2:
                cur = np.pad(cur, ((0, h % 2), (0, w % 2)), mode='edge')
            cur = cur.reshape(cur.shape[0] // 2, 2, cur.shape[1] // 2, 2).max(axis=(1, 3))
        bound = maximum_filter(cur, size=3, mode='nearest')
        levels.append(bound.ravel())
        offsets.append(off)
        widths.append(bound.shape[1])
        off += bound.size
    return _Pyramid(flat=np.concatenate(levels), offset=np.array(offsets, dtype=np.intp),
                    width=np.array(widths, dtype=np.intp), top=top)


@dataclass(frozen=True)
class RayCast:
    """Where each ray first meets the height field.

    ``t`` is the range along the (unit) ray, NaN without a hit; ``kind`` uses the ``HIT_*``
    codes; ``normal`` is the horizontal outward wall normal (map frame) for wall hits, and
    ``wall_base`` / ``wall_top`` are the surface heights at the foot and top of that wall.
    """

    t: np.ndarray
    kind: np.ndarray
    normal: np.ndarray
    wall_base: np.ndarray
    wall_top: np.ndarray


def _exact_crossing(z: np.ndarray, c0: float, r0: float, z0: float, dc: np.ndarray, dr: np.ndarray,
                    dz: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """First point in [lo, hi] where the ray ``(c0 + t dc, r0 + t dr, z0 + t dz)`` meets the
    bilinear surface of ``z``; the ray is above it at ``lo`` and not above it at ``hi``.

    The bracket spans at most half a cell, so it crosses at most one column and one row
    boundary.  Split there, keep the first piece with a sign change: inside one cell the
    surface along the ray is a quadratic in t, solved in closed form (no iteration, exact at
    the kinks where a wall ramp meets a roof).
    """
    H, W = z.shape

    def excess(t):
        return z0 + t * dz - _bilinear(z, c0 + t * dc, r0 + t * dr)

    splits = []
    for p0, dp in ((c0, dc), (r0, dr)):
        pa, pb = p0 + lo * dp, p0 + hi * dp
        k = np.maximum(np.floor(pa), np.floor(pb))
        with np.errstate(divide='ignore', invalid='ignore'):
            ts = (k - p0) / dp
        crosses = (np.floor(pa) != np.floor(pb)) & (ts > lo) & (ts < hi)
        splits.append(np.where(crosses, ts, hi))
    s1, s2 = np.minimum(*splits), np.maximum(*splits)
    e1, e2 = excess(s1), excess(s2)
    # the first piece [a, b] whose end is not above the surface holds the first crossing
    a = np.where(e1 <= 0, lo, np.where(e2 <= 0, s1, s2))
    b = np.where(e1 <= 0, s1, np.where(e2 <= 0, s2, hi))

    tm = 0.5 * (a + b)
    cm = np.clip(c0 + tm * dc, 0.0, W - 1.0)
    rm = np.clip(r0 + tm * dr, 0.0, H - 1.0)
    ci = np.minimum(cm.astype(np.intp), W - 2)
    ri = np.minimum(rm.astype(np.intp), H - 2)
    flat = z.ravel()
    i = ri * W + ci
    z00, z01 = flat.take(i).astype(np.float64), flat.take(i + 1).astype(np.float64)
    z10, z11 = flat.take(i + W).astype(np.float64), flat.take(i + W + 1).astype(np.float64)
    # with t = a + s:  fc = p + dc s,  fr = q + dr s  (cell fractions, clamped rays excepted)
    p = c0 + a * dc - ci
    q = r0 + a * dr - ri
    gx, gy, gxy = z01 - z00, z10 - z00, z00 - z01 - z10 + z11
    # excess(s) = A + B s + Q s^2
    A = (z0 + a * dz) - (z00 + gx * p + gy * q + gxy * p * q)
    B = dz - (gx * dc + gy * dr + gxy * (p * dr + q * dc))
    Q = -gxy * dc * dr
    span = b - a
    with np.errstate(divide='ignore', invalid='ignore', over='ignore'):
        disc = np.sqrt(np.maximum(B * B - 4.0 * A * Q, 0.0))
        # numerically stable pair of roots
        qq = -0.5 * (B + np.copysign(disc, B))
        r_1 = qq / Q
        r_2 = A / qq
        lin = -A / B
    small_q = np.abs(Q) * np.maximum(span, 1e-12) < 1e-9 * np.maximum(np.abs(B), 1e-12)
    cand = np.stack([np.where(small_q, lin, r_1), np.where(small_q, lin, r_2)], axis=1)
    ok = np.isfinite(cand) & (cand >= -1e-9 * (1 + span[:, None])) & (cand <= span[:, None] * (1 + 1e-9) + 1e-12)
    root = np.where(ok, cand, np.inf).min(axis=1)
    # degenerate pieces (clamped at the window edge, or round-off): the secant of the piece
    ea, eb = excess(a), excess(b)
    with np.errstate(divide='ignore', invalid='ignore'):
        secant = np.where(ea - eb > 0, span * ea / (ea - eb), span)
    root = np.where(np.isfinite(root), root, np.clip(secant, 0.0, span))
    return a + np.clip(root, 0.0, span)


def cast_rays(dsm: GridArray, C: np.ndarray, dirs: np.ndarray, *, max_range: float | None = None,
              fine_step: float = 0.5, wall_step: float = WALL_STEP_M) -> RayCast:
    """March unit rays ``C + t * dirs`` (map frame) through a DSM window.

    NaN cells (no data) are lowered below the window's lowest surface; a ray that reaches them,
    or leaves the window while still descending, counts as off-map.  A ray with no hit before
    ``max_range``, or that climbs out of the height range, is sky.
    """
    C = np.asarray(C, dtype=np.float64).reshape(3)
    dirs = np.asarray(dirs, dtype=np.float64).reshape(-1, 3)
    n = len(dirs)
    z = np.ascontiguousarray(_pad_to_2(np.asarray(dsm.data, dtype=np.float32)))
    nodata = np.isnan(z)
    if nodata.all():
        kind = np.where(dirs[:, 2] < 0, HIT_OFFMAP, HIT_SKY).astype(np.uint8)
        nan = np.full(n, np.nan)
        return RayCast(nan, kind, np.full((n, 2), np.nan), nan.copy(), nan.copy())
    floor = float(np.nanmin(z)) - 1.0
    z = np.where(nodata, np.float32(floor), z)
    z_top = float(z.max()) + 1e-3
    if C[2] <= floor:
        raise ValueError(f"camera height {C[2]:.2f} m is below the map surface (lowest {floor + 1:.2f} m)")
    H, W = z.shape
    rx, ry = dsm.res
    c0 = (C[0] - dsm.origin[0]) / rx
    r0 = (dsm.origin[1] - C[1]) / ry
    dc, dr, dz = dirs[:, 0] / rx, -dirs[:, 1] / ry, dirs[:, 2]

    # Clip every ray to the slab [floor, z_top] and the window's box: [t0, t1].
    t0 = np.zeros(n)
    t1 = np.full(n, np.inf if max_range is None else float(max_range))
    with np.errstate(divide='ignore', invalid='ignore'):
        down, up = dz < -1e-12, dz > 1e-12
        t_top = (z_top - C[2]) / dz
        t_floor = (floor - C[2]) / dz
        t0 = np.where(down, np.maximum(t0, t_top), t0)
        t1 = np.where(down, np.minimum(t1, t_floor), t1)
        t1 = np.where(up, np.minimum(t1, t_top), t1)
        if C[2] > z_top:
            t1 = np.where(~down, -1.0, t1)
        for p0, dp, hi in ((c0, dc, W - 1.0), (r0, dr, H - 1.0)):
            pos, neg = dp > 1e-12, dp < -1e-12
            ta = np.where(pos, (0.0 - p0) / dp, np.where(neg, (hi - p0) / dp, -np.inf))
            tb = np.where(pos, (hi - p0) / dp, np.where(neg, (0.0 - p0) / dp, np.inf))
            if not 0.0 <= p0 <= hi:
                tb = np.where(pos | neg, tb, -1.0)   # parallel to the box side and outside it
            t0 = np.maximum(t0, ta)
            t1 = np.minimum(t1, tb)
    stopped_by_range = np.zeros(n, dtype=bool) if max_range is None else (t1 >= float(max_range) - 1e-9)

    pyr = _max_pyramid(z)
    flat = pyr.flat
    # level L steps 2^L cells; level 0 (the surface test) steps half a cell
    scale = 2.0 ** np.arange(pyr.top + 1)
    scale[0] = fine_step
    inv_v = 1.0 / np.maximum(np.maximum(np.abs(dc), np.abs(dr)), 1e-12)

    act = np.nonzero(t0 < t1)[0]
    t = t0[act]
    lev = np.full(act.size, pyr.top, dtype=np.intp)
    a_dc, a_dr, a_dz, a_t1, a_inv = dc[act], dr[act], dz[act], t1[act], inv_v[act]
    hit_idx, hit_ta, hit_tb = [], [], []

    while act.size:
        c = c0 + t * a_dc
        r = r0 + t * a_dr
        ci = np.clip(c, 0, W - 1).astype(np.intp) >> lev
        ri = np.clip(r, 0, H - 1).astype(np.intp) >> lev
        above = (C[2] + t * a_dz) - flat.take(pyr.offset[lev] + ri * pyr.width[lev] + ci)
        dt = np.minimum(scale[lev] * a_inv, a_t1 - t)
        # A descending ray is clear of the block bound until it sinks to it: it goes that far
        # even when the whole block step is not clear, then looks closer (one level down).
        with np.errstate(divide='ignore', invalid='ignore'):
            reach = np.where(a_dz < 0, above / -a_dz, np.inf)
        reach = np.where(above > 0, reach, 0.0)
        safe = reach >= dt
        fine = np.nonzero(~safe & (lev == 0))[0]
        t_new = t + np.minimum(reach, dt)
        lev = np.where(safe, np.minimum(lev + 1, pyr.top), np.maximum(lev - 1, 0))
        done = safe & (t_new >= a_t1 - 1e-9)
        if fine.size:
            # next to the surface: test the real (bilinear) surface half a cell ahead
            tn = t[fine] + dt[fine]
            below = C[2] + tn * a_dz[fine] <= _bilinear(z, c0 + tn * a_dc[fine], r0 + tn * a_dr[fine])
            fh = fine[below]
            hit_idx.append(act[fh])
            hit_ta.append(t[fh])
            hit_tb.append(tn[below])
            done[fh] = True
            fm = fine[~below]
            t_new[fm] = tn[~below]
            done[fm] = tn[~below] >= a_t1[fm] - 1e-9
        t = t_new
        if done.any():
            keep = ~done
            act, t, lev = act[keep], t[keep], lev[keep]
            a_dc, a_dr, a_dz, a_t1, a_inv = a_dc[keep], a_dr[keep], a_dz[keep], a_t1[keep], a_inv[keep]

    t_hit = np.full(n, np.nan)
    kind = np.where(down & ~stopped_by_range, HIT_OFFMAP, HIT_SKY).astype(np.uint8)
    normal = np.full((n, 2), np.nan)
    wall_base = np.full(n, np.nan)
    wall_top = np.full(n, np.nan)
    if not hit_idx:
        return RayCast(t_hit, kind, normal, wall_base, wall_top)
    idx = np.concatenate(hit_idx)
    ta, tb = np.concatenate(hit_ta), np.concatenate(hit_tb)
    hdc, hdr, hdz = dc[idx], dr[idx], dz[idx]

    h_a = _bilinear(z, c0 + ta * hdc, r0 + ta * hdr)
    h_b = _bilinear(z, c0 + tb * hdc, r0 + tb * hdr)
    th = _exact_crossing(z, c0, r0, C[2], hdc, hdr, hdz, ta, tb)
    ch, rh = c0 + th * hdc, r0 + th * hdr
    _, gc, gr = _bilinear(z, ch, rh, grad=True)
    # gradient in metres of height per metre of map; the step across one cell decides "wall"
    gx, gy = gc / rx, -gr / ry
    step = np.hypot(gc, gr)
    wall = (step > wall_step) | (h_b - h_a > wall_step)
    ci = np.clip(np.rint(ch), 0, W - 1).astype(np.intp)
    ri = np.clip(np.rint(rh), 0, H - 1).astype(np.intp)
    on_nodata = nodata[ri, ci]
    t_hit[idx] = th
    kind[idx] = np.where(on_nodata, HIT_OFFMAP, np.where(wall, HIT_WALL, HIT_GROUND))
    t_hit[idx[on_nodata]] = np.nan

    w = np.nonzero(wall & ~on_nodata)[0]
    if w.size:
        g = np.stack([gx[w], gy[w]], axis=1)
        nrm = -g / np.maximum(np.linalg.norm(g, axis=1, keepdims=True), 1e-12)
        # the surface one cell outwards / inwards gives the wall's foot and top
        xh = C[0] + th[w] * dirs[idx[w], 0]
        yh = C[1] + th[w] * dirs[idx[w], 1]
        cell = 0.5 * (rx + ry)
        base_c, base_r = dsm.to_pixel(xh + nrm[:, 0] * cell, yh + nrm[:, 1] * cell)
        top_c, top_r = dsm.to_pixel(xh - nrm[:, 0] * cell, yh - nrm[:, 1] * cell)
        normal[idx[w]] = nrm
        wall_base[idx[w]] = _bilinear(z, base_c, base_r)
        wall_top[idx[w]] = _bilinear(z, top_c, top_r)
    return RayCast(t_hit, kind, normal, wall_base, wall_top)


# --------------------------------------------------------------------------------------------
# shading
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class _Texture:
    """An RGB window and its 2x box-filtered pyramid (level l pixel = 2^l level-0 pixels)."""

    levels: tuple[np.ndarray, ...]
    grid: GridArray

    @classmethod
    def build(cls, img: np.ndarray, grid: GridArray, n_levels: int) -> _Texture:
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


def _hash01(*ints: np.ndarray) -> np.ndarray:
    """Deterministic per-cell pseudo-random numbers in [0, 1) (integer hash, no RNG state)."""
    h = np.full(np.shape(ints[0]), 0x9E3779B9, dtype=np.uint64)
    for v in ints:
        v = np.asarray(v).astype(np.int64).astype(np.uint64)
        h ^= v + np.uint64(0x7F4A7C15) + (h << np.uint64(6)) + (h >> np.uint64(2))
        h *= np.uint64(0xBF58476D1CE4E5B9)
        h ^= h >> np.uint64(31)
    return (h >> np.uint64(11)).astype(np.float64) / float(1 << 53)


def _is_vegetation(rgb: np.ndarray) -> np.ndarray:
    r, g, b = rgb[:, 0], rgb[:, 1], rgb[:, 2]
    return (2 * g - r - b > 18.0) & (g > 40.0)


def shade_facade(x, y, z, normal, base, top, wall_rgb) -> np.ndarray:
    """Procedural facade colour (float32 RGB) for wall hits.

    ``(x, y, z)`` is the hit point, ``normal`` the outward horizontal wall normal, ``base`` and
    ``top`` the surface heights at the wall's foot and top, ``wall_rgb`` the wall colour.
    Storeys of :data:`_FLOOR_M` and bays of :data:`_BAY_M` carry framed, bluish windows; the
    ground floor gets a door in some bays; the top gets a darker parapet band.
    """
    nx, ny = normal[:, 0], normal[:, 1]
    u = x * (-ny) + y * nx                      # along the wall
    s = z - base                                # height above the wall's foot
    height = np.maximum(top - base, 0.1)
    storey = np.floor(s / _FLOOR_M)
    fs = s - storey * _FLOOR_M                   # position within the storey
    bay = np.floor(u / _BAY_M)
    fu = u - bay * _BAY_M
    colour = wall_rgb.astype(np.float32).copy()
    # subtle per-storey plaster variation so walls are not flat
    colour *= (0.94 + 0.06 * _hash01(bay // 3, storey))[:, None].astype(np.float32)

    full_storey = s + (_FLOOR_M - fs) <= height - 0.4     # the storey ends below the parapet
    win_u = (fu > 0.9) & (fu < _BAY_M - 0.9)
    win_s = (fs > 0.9) & (fs < 2.3)
    ground = storey == 0
    door_bay = _hash01(np.floor(u / (_BAY_M * 4)), np.round(nx * 4), np.round(ny * 4)) < 0.6
    door = ground & door_bay & (np.floor(fu / (_BAY_M / 3)) == 1) & (bay % 4 == 1) & (s < 2.3)
    window = win_u & win_s & full_storey & ~(ground & door_bay & (bay % 4 == 1))
    frame = window & ((fu < 1.02) | (fu > _BAY_M - 1.02) | (fs < 1.02) | (fs > 2.18))
    pane = window & ~frame
    mullion = pane & (np.abs(fu - _BAY_M / 2) < 0.05)
    # windows reflect the sky: bluish, brighter on walls facing away from the sun
    pane_rgb = np.array([52, 70, 96], dtype=np.float32) + 30.0 * _hash01(bay, storey, 7)[:, None].astype(np.float32)
    colour[pane] = pane_rgb[pane]
    colour[frame | mullion] = np.array([214, 212, 204], dtype=np.float32)
    colour[door] = np.array([92, 62, 44], dtype=np.float32)
    parapet = (top - z) < 0.45
    colour[parapet] *= 0.8
    # Lambert on the wall orientation, with a strong ambient term (sky light)
    lit = 0.62 + 0.38 * np.clip(nx * _SUN[0] + ny * _SUN[1], 0.0, 1.0) / np.hypot(_SUN[0], _SUN[1])
    return colour * lit[:, None].astype(np.float32)


def _sky(dirs: np.ndarray) -> np.ndarray:
    e = np.clip(dirs[:, 2], 0.0, 1.0) ** 0.6
    zen = np.array(SKY_ZENITH_RGB, dtype=np.float32)
    hor = np.array(SKY_HORIZON_RGB, dtype=np.float32)
    return hor + (zen - hor) * e[:, None].astype(np.float32)


# --------------------------------------------------------------------------------------------
# the view
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class RenderResult:
    image: np.ndarray      # RGB uint8 (H, W, 3)
    xyz: np.ndarray        # (H, W, 3) float32 map-frame point seen by each pixel (NaN: none)
    depth: np.ndarray      # (H, W) float32 range along the optical axis (NaN = no hit)
    hit: np.ndarray        # (H, W) uint8: 0 sky/miss, 1 ground/roof, 2 wall, 3 off-map

    @property
    def valid_fraction(self) -> float:
        """Share of pixels that see mapped surface (ground, roof or wall)."""
        return float(np.mean((self.hit == HIT_GROUND) | (self.hit == HIT_WALL)))


def _map_bounds(refmap) -> tuple[float, float, float, float]:
    b = refmap.bounds
    b = (b.xmin, b.ymin, b.xmax, b.ymax) if hasattr(b, 'xmin') else tuple(b)
    return tuple(float(v) for v in b)


def _grid_res(grid) -> float:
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


def _capped_gsd(window, gsd: float, cap: int) -> float:
    side = max(window[2] - window[0], window[3] - window[1])
    return max(gsd, side / (cap - 4))


def _read_aligned(read, grid, window, gsd: float, read_native=None) -> GridArray:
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


def _read_dsm_window(refmap, C, dirs, max_range) -> GridArray | None:
    """Read the DSM under the frustum, growing the height slab until it holds the window's range.

    The DSM is read at its own resolution (the surface the renderer draws is then exactly the
    surface ``dsm_height`` samples), coarser only when the window would exceed the size cap.
    """
    bounds = _map_bounds(refmap)
    z_lo, z_hi = _initial_height_range(refmap, bounds)
    z_lo, z_hi = z_lo - 2.0, z_hi + 2.0
    native = _grid_res(refmap.dsm)
    dsm = None
    for _ in range(4):
        win = _ray_window(C, dirs, z_lo, z_hi, bounds, max_range)
        if win is None:
            return None
        gsd = _capped_gsd(win, native, MAX_DSM_WINDOW)
        pad = 2.0 * gsd
        win = (max(bounds[0], win[0] - pad), max(bounds[1], win[1] - pad),
               min(bounds[2], win[2] + pad), min(bounds[3], win[3] + pad))
        dsm = _read_aligned(refmap.read_dsm_region, refmap.dsm, win, gsd)
        data = dsm.data.astype(np.float32, copy=False)
        dsm = GridArray(data=data, origin=dsm.origin, res=dsm.res)
        if not np.any(np.isfinite(data)):
            return dsm
        lo, hi = float(np.nanmin(data)), float(np.nanmax(data))
        if lo - 1.0 >= z_lo and hi <= z_hi:
            return dsm
        z_lo, z_hi = min(z_lo, lo - 2.0), max(z_hi, hi + 2.0)
    return dsm


@functools.lru_cache(maxsize=4)
def _load_facade_raster(path: str) -> np.ndarray:
    p = Path(path)
    if p.suffix == '.npy':
        arr = np.load(p, mmap_mode='r')
    else:
        bgr = cv2.imread(str(p), cv2.IMREAD_COLOR)
        if bgr is None:
            raise AnyVisLocFormatError(p, 'facade_path', "facade raster is not a readable image")
        arr = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
    if arr.ndim != 3 or arr.shape[2] < 3:
        raise AnyVisLocFormatError(p, 'facade_path', f"facade raster must be RGB (H, W, 3), got {arr.shape}")
    return arr


def _auto_facade(refmap) -> np.ndarray | None:
    """The facade raster the scene declares (``facade_path`` of its map mode), if any.

    A ReferenceMap opened from an AnyVisLoc scene knows its map file and mode name; the scene's
    reference JSON next to the map file says whether a facade raster exists.
    """
    arr = getattr(refmap, 'facade', None)
    if isinstance(arr, np.ndarray):
        return arr
    map_path = getattr(refmap, 'ortho_path', None)
    mode = getattr(refmap, 'mode', None)
    if map_path is None or not isinstance(mode, str):
        return None
    try:
        ref = read_reference(Path(map_path).parent)
        m = ref.mode(mode)
    except AnyVisLocFormatError:
        return None   # a GeoTIFF pair, or a folder that is not a scene: no facade raster
    rel = m.extra.get('facade_path')
    if not rel:
        return None
    p = Path(rel) if Path(rel).is_absolute() else ref.folder / rel
    if not p.exists():
        raise AnyVisLocFormatError(ref.path, f"modes.{mode}.facade_path", f"file not found: {p}")
    arr = _load_facade_raster(str(p))
    if arr.shape[:2] != tuple(refmap.ortho.shape):
        raise AnyVisLocFormatError(ref.path, f"modes.{mode}.facade_path",
                                   f"facade raster is {arr.shape[:2]} but the map is {tuple(refmap.ortho.shape)}")
    return arr


def render_view(refmap, camera: Camera, pose: Pose, *, facade='auto', supersample: int = 1,
                max_range: float | None = None, mipmap: bool = True) -> RenderResult:
    """Render what ``camera`` at ``pose`` sees of ``refmap`` (a ``ReferenceMap``).

    ``facade``: ``'auto'`` uses the scene's facade raster when it declares one, an RGB array
    aligned with the ortho grid gives the wall colour of each building footprint, ``None``
    uses generic wall colours.  ``supersample`` k renders k x k rays per pixel and averages
    them (the geometry outputs are those of the pixel centre).  ``max_range`` turns surface
    beyond that range into sky.  ``mipmap`` filters the ortho by each pixel's ground footprint
    (off: plain bilinear at the read resolution).
    """
    k = int(supersample)
    if k < 1:
        raise ValueError(f"supersample must be >= 1, got {supersample!r}")
    if isinstance(facade, str):
        if facade != 'auto':
            raise ValueError(f"facade must be 'auto', None or an RGB array, got {facade!r}")
        facade = _auto_facade(refmap)
    elif facade is not None:
        facade = np.asarray(facade)
        if facade.ndim != 3 or facade.shape[2] < 3 or facade.shape[:2] != tuple(refmap.ortho.shape):
            raise ValueError(f"facade raster must be RGB with the ortho's shape {tuple(refmap.ortho.shape)}, "
                             f"got {facade.shape}")

    cam_k = camera.scaled(k) if k > 1 else camera
    w, h = camera.width, camera.height
    colour = _render_rays(refmap, cam_k, pose, facade, max_range, mipmap, want_colour=True)
    if k > 1:
        img = colour.image.reshape(h, k, w, k, 3).mean(axis=(1, 3))
        if k % 2 == 1:   # the middle sub-ray is the pixel centre's ray
            m = k // 2
            xyz = colour.xyz.reshape(h, k, w, k, 3)[:, m, :, m]
            depth = colour.depth.reshape(h, k, w, k)[:, m, :, m]
            hit = colour.hit.reshape(h, k, w, k)[:, m, :, m]
        else:
            geo = _render_rays(refmap, camera, pose, facade, max_range, mipmap, want_colour=False)
            xyz, depth, hit = geo.xyz, geo.depth, geo.hit
        image = np.clip(np.rint(img), 0, 255).astype(np.uint8)
        return RenderResult(image=image, xyz=np.ascontiguousarray(xyz), depth=np.ascontiguousarray(depth),
                            hit=np.ascontiguousarray(hit))
    return colour


def _render_rays(refmap, camera: Camera, pose: Pose, facade, max_range, mipmap, want_colour: bool):
    w, h = camera.width, camera.height
    uu, vv = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    rays_cam = camera.pixel_rays(np.stack([uu.ravel(), vv.ravel()], axis=1))
    dirs = rays_cam @ pose.R.T
    C = pose.C
    n = len(dirs)
    dsm = _read_dsm_window(refmap, C, dirs, max_range)
    if dsm is None:   # the frustum misses the map entirely
        kind = np.where(dirs[:, 2] < 0, HIT_OFFMAP, HIT_SKY).astype(np.uint8)
        cast = RayCast(np.full(n, np.nan), kind, np.full((n, 2), np.nan), np.full(n, np.nan), np.full(n, np.nan))
    else:
        cast = cast_rays(dsm, C, dirs, max_range=max_range)
    t = cast.t
    pts = C + t[:, None] * dirs
    depth = (t * rays_cam[:, 2]).astype(np.float32)
    xyz = pts.astype(np.float32)
    hit = cast.kind
    image = None
    if want_colour:
        image = _shade(refmap, camera, dirs, pts, t, cast, facade, mipmap)
        image = image.reshape(h, w, 3)
    return RenderResult(image=image, xyz=xyz.reshape(h, w, 3), depth=depth.reshape(h, w),
                        hit=hit.reshape(h, w))


def _shade(refmap, camera, dirs, pts, t, cast: RayCast, facade, mipmap) -> np.ndarray:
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
    native = _grid_res(refmap.ortho)
    bounds = _map_bounds(refmap)
    x, y = pts[surf, 0], pts[surf, 1]
    walls = kind[surf] == HIT_WALL
    # wall colour is looked up one DSM cell inside the footprint (the roof side)
    cell = max(_grid_res(refmap.dsm), native)
    xin, yin = x.copy(), y.copy()
    if walls.any():
        nrm = cast.normal[surf[walls]]
        xin[walls] -= nrm[:, 0] * cell
        yin[walls] -= nrm[:, 1] * cell
    xa, ya = np.concatenate([x, xin[walls]]), np.concatenate([y, yin[walls]])
    pad = 4.0 * cell
    win = (max(bounds[0], float(xa.min()) - pad), max(bounds[1], float(ya.min()) - pad),
           min(bounds[2], float(xa.max()) + pad), min(bounds[3], float(ya.max()) + pad))
    gsd = _capped_gsd(win, max(native, float(np.min(footprint))), MAX_ORTHO_WINDOW)
    ortho = _read_aligned(refmap.read_ortho_region, refmap.ortho, win, gsd, refmap.read_ortho)
    grid = ortho
    n_levels = 1 + max(0, int(math.ceil(math.log2(max(1.0, float(footprint.max()) / grid.res[0])))))
    tex = _Texture.build(ortho.data, ortho, n_levels if mipmap else 1)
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
            building = ~_is_vegetation(top_rgb)
        if wall_rgb is None:
            key = _hash01(np.floor(xin[walls] / 12.0), np.floor(yin[walls] / 12.0),
                          np.rint(cast.wall_top[ws] * 2))
            wall_rgb = WALL_PALETTE[(key * len(WALL_PALETTE)).astype(np.intp) % len(WALL_PALETTE)]
        col = shade_facade(x[walls], y[walls], pts[ws, 2], cast.normal[ws], cast.wall_base[ws],
                           cast.wall_top[ws], wall_rgb)
        # non-buildings (trees, terrain steps): the upper surface's colour, in shade
        foliage = top_rgb * 0.72 * (0.85 + 0.3 * _hash01(np.floor(x[walls] * 2), np.floor(pts[ws, 2] * 2),
                                                         np.floor(y[walls] * 2)))[:, None].astype(np.float32)
        out[ws] = np.where(building[:, None], col, foliage)
    return np.clip(np.rint(out), 0, 255).astype(np.uint8)
