"""Ray casting through a DSM height field: where each ray first meets the bilinear DSM surface.

The march skips empty space with a max-height pyramid of the DSM window (each ray steps by the
coarsest block that is certainly clear, dropping a level when it is not), then takes half-cell
steps near the surface and refines the crossing in closed form.  Where the surface jumps by more
than :data:`WALL_STEP_M` within one cell the ray has hit a wall.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.ndimage import maximum_filter

#: Per-pixel surface classes in :attr:`RenderResult.hit`.
HIT_SKY, HIT_GROUND, HIT_WALL, HIT_OFFMAP = 0, 1, 2, 3
#: A surface rising more than this within one DSM cell is drawn as a wall (metres).
WALL_STEP_M = 1.5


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


__all__ = ['HIT_SKY', 'HIT_GROUND', 'HIT_WALL', 'HIT_OFFMAP', 'WALL_STEP_M', 'GridArray', 'RayCast', 'cast_rays']
