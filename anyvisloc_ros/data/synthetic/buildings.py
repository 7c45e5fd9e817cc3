"""Buildings on the map: roof shapes and materials, roof fixtures, their heights in the DSM and their
facade colour / style rasters."""
from __future__ import annotations

import math

import numpy as np

from .canvas import Canvas
from .layout import Building
from .textures import hash01, stripe


def _roof(ctx: Canvas, b: Building, u, v, rs, cs):
    f32 = np.float32
    nb, nm, ns, nf, gr = (a[rs, cs] for a in ctx.noises)
    hl, hw = b.length / 2, b.width / 2
    au, av = np.abs(u), np.abs(v)
    eave, top = f32(b.eave_height), f32(b.height)
    ed = np.minimum(f32(hl) - au, f32(hw) - av)          # distance to the nearest eave
    ridge = parapet = None
    if b.roof == 'gable':
        z = eave + (top - eave) * np.clip(f32(1.0) - av / f32(hw), 0, 1)
        course = av
        ridge = av < 0.22
    elif b.roof == 'hip':
        z = np.minimum(eave + (top - eave) / f32(hw) * np.clip(ed, 0, None), top)
        course = np.clip(ed, 0, None)
        ridge = (np.abs((f32(hl) - au) - (f32(hw) - av)) < 0.18) | ((av < 0.2) & (f32(hl) - au > f32(hw)))
    else:
        parapet = ed < 0.45
        z = np.where(parapet, top + f32(0.35), top)
        course = None
    bid = b.id
    if b.roof_material == 'tiles':
        spc = 0.6 + 0.3 * float(hash01(np.array([bid]), np.array([17]), ctx.seed)[0])
        k = np.floor(course / f32(spc)).astype(np.int64)
        along = np.floor((u if b.roof == 'gable' else u + v) / f32(0.9)).astype(np.int64)
        rowv = hash01(k, bid, ctx.seed + 3)
        tile = hash01(k * 7919 + along, bid, ctx.seed + 4)
        f = (f32(0.9) + f32(0.16) * rowv) * (f32(0.92) + f32(0.14) * tile) \
            * (f32(0.86) + f32(0.22) * stripe(course, spc, spc / ctx.g)) \
            * (f32(0.84) + f32(0.14) * nm + f32(0.12) * ns + f32(0.08) * nf + f32(0.12) * gr)
    elif b.roof_material == 'metal':
        f = (f32(0.86) + f32(0.22) * stripe(u, 0.6, 0.6 / ctx.g, sharp=2.0)) \
            * (f32(0.9) + f32(0.1) * nm + f32(0.06) * nf + f32(0.08) * gr)
    else:
        gravel = b.roof_material == 'gravel'
        f = f32(0.82) + f32(0.12) * nm + f32(0.14) * ns + f32(0.14) * nf + f32(0.32 if gravel else 0.14) * gr
        f = f * np.where(nb > 0.68, f32(0.9), f32(1.0))
        if not gravel:
            f = f * (f32(0.96) + f32(0.08) * stripe(v, 1.0, 1.0 / ctx.g))
    col = np.asarray(b.roof_colour, np.float32) * f[..., None]
    if ridge is not None:
        col[ridge] *= f32(0.8)
    if parapet is not None:
        col[parapet] *= f32(1.16)
    for n_it, it in enumerate(b.items):
        du, dv = np.abs(u - f32(it.u)), np.abs(v - f32(it.v))
        inside = (du < it.lu / 2) & (dv < it.lv / 2)
        if not inside.any():
            continue
        if it.kind == 'unit':
            shade = 0.9 + 0.2 * float(hash01(np.array([bid]), np.array([n_it]), ctx.seed + 5)[0])
            ic = np.array([184, 186, 190], np.float32) * f32(shade)
            border = (du > it.lu / 2 - 0.25) | (dv > it.lv / 2 - 0.25)
            icol = ic * (f32(0.92) + f32(0.16) * stripe(u, 0.5, 0.5 / ctx.g))[..., None]
            icol[border] *= f32(0.7)
            z = np.where(inside, np.maximum(z, top + f32(it.height)), z)
        elif it.kind == 'solar':
            cell = (np.abs(np.mod(u, f32(1.0)) - f32(0.5)) > 0.44) | (np.abs(np.mod(v, f32(1.7)) - f32(0.85)) > 0.78)
            icol = np.where(cell[..., None], np.array([118, 124, 138], np.float32),
                            np.array([34, 44, 78], np.float32) * (f32(0.9) + f32(0.2) * nf)[..., None])
            z = np.where(inside, z + f32(it.height), z)
        else:
            icol = np.broadcast_to(np.array([152, 186, 206], np.float32), col.shape)
            z = np.where(inside, np.maximum(z, top + f32(it.height)), z)
        col[inside] = icol[inside]
    return z, col


def draw_buildings(ctx: Canvas, rgb, dsm, fac, sty) -> None:
    L = ctx.layout
    for i in ctx.select(L.index.buildings):
        b = L.buildings[i]
        st = ctx.stamp(b.footprint)
        if st is None or not st[1].any():
            continue
        (rsl, csl), m = st
        r0, r1, c0, c1 = rsl.start, rsl.stop, csl.start, csl.stop
        hard = m >= 128
        ca, sa = math.cos(b.angle), math.sin(b.angle)
        X = (ctx.xs[c0:c1] - b.centre[0])[None, :]
        Y = (ctx.ys[r0:r1] - b.centre[1])[:, None]
        u = (X * ca + Y * sa).astype(np.float32)
        v = (Y * ca - X * sa).astype(np.float32)
        z, col = _roof(ctx, b, u, v, slice(r0, r1), slice(c0, c1))
        a = m.astype(np.float32) * np.float32(1 / 255)
        dst = rgb[r0:r1, c0:c1]
        dst += (col - dst) * a[..., None]
        dd = dsm[r0:r1, c0:c1]
        np.copyto(dd, np.maximum(dd, np.float32(b.base_z) + z), where=hard)
        fac[r0:r1, c0:c1][hard] = b.facade_colour
        sty[r0:r1, c0:c1][hard] = b.style_id


__all__ = ['draw_buildings']
