"""The ground of the map: material textures, crop fields, water with its banks, and road paint."""
from __future__ import annotations

import math

import numpy as np

from .canvas import Canvas, coords
from .palette import CROPS, MATERIALS


def _joints(ctx: Canvas, rs, cs, spacing: float) -> np.ndarray:
    """Paving-slab joints on the town grid: 1 off a joint, <1 on it."""
    th = ctx.layout.grid_angle
    X, Y = coords(ctx, rs, cs)
    U = X * np.float32(math.cos(th)) + Y * np.float32(math.sin(th))
    V = Y * np.float32(math.cos(th)) - X * np.float32(math.sin(th))
    du = np.abs(U / spacing - np.round(U / spacing)) * spacing
    dv = np.abs(V / spacing - np.round(V / spacing)) * spacing
    jw = max(0.08, 0.5 * ctx.g)
    return np.float32(1.0) - np.float32(0.16 * min(1.0, 0.16 / jw)) * (np.minimum(du, dv) < jw / 2)


def texture(ctx: Canvas, mat: str, rs, cs) -> np.ndarray:
    si = 0 if ctx.season == 'summer' else 1
    nb, nm, ns, nf, gr = (a[rs, cs] for a in ctx.noises)
    base = np.asarray(MATERIALS[mat][si], np.float32)
    f32 = np.float32
    if mat == 'meadow':
        dry = np.asarray(MATERIALS['meadow_dry'][si], np.float32)
        m = np.clip((nb * f32(0.7) + nm * f32(0.3) - f32(0.5)) * f32(4.0), 0, 1)[..., None]
        col = base + (dry - base) * m
        f = f32(0.74) + f32(0.2) * nm + f32(0.26) * ns + f32(0.2) * nf + f32(0.24) * gr
        return col * f[..., None]
    if mat == 'lawn':
        # worn / dry patches and darker clumps, so gardens are not flat green
        dry = np.asarray(MATERIALS['meadow_dry'][si], np.float32)
        m = np.clip((nb * f32(0.5) + nm * f32(0.5) - f32(0.52)) * f32(3.0), 0, 0.75)[..., None]
        col = base + (dry - base) * m
        f = (f32(0.88) + f32(0.24) * nb) * (f32(0.76) + f32(0.16) * nm + f32(0.2) * ns + f32(0.14) * nf
                                            + f32(0.2) * gr)
        return col * f[..., None]
    elif mat in ('asphalt', 'asphalt_lot'):
        f = f32(0.82) + f32(0.14) * nm + f32(0.12) * ns + f32(0.12) * nf + f32(0.32) * gr
        f = f * np.where(nb > 0.72, f32(0.86), f32(1.0)) * np.where(ns > 0.8, f32(0.9), f32(1.0))
    elif mat in ('paved', 'sidewalk', 'driveway'):
        f = f32(0.86) + f32(0.1) * nm + f32(0.1) * ns + f32(0.1) * nf + f32(0.2) * gr
        f = f * _joints(ctx, rs, cs, 2.0 if mat == 'paved' else 1.5 if mat == 'sidewalk' else 0.6)
    elif mat == 'water':
        f = f32(0.9) + f32(0.12) * nm + f32(0.06) * nf + f32(0.06) * gr
    elif mat == 'paint':
        f = f32(0.82) + f32(0.18) * ns + f32(0.1) * gr
    elif mat in ('hedge', 'forest_floor'):
        f = f32(0.6) + f32(0.2) * nm + f32(0.35) * ns + f32(0.35) * nf + f32(0.25) * gr
    else:
        f = f32(0.78) + f32(0.16) * nm + f32(0.18) * ns + f32(0.16) * nf + f32(0.26) * gr
    return base * f[..., None]


def composite(ctx: Canvas, rgb: np.ndarray, mask: np.ndarray, mat: str) -> None:
    """Blend material ``mat`` over ``rgb`` with alpha ``mask``, evaluating it only where covered."""
    r, c = np.nonzero(mask)
    if len(r) == 0:
        return
    a = mask[r, c].astype(np.float32) * np.float32(1 / 255)
    dst = rgb[r, c]
    rgb[r, c] = dst + (texture(ctx, mat, r, c) - dst) * a[:, None]


def draw_fields(ctx: Canvas, rgb: np.ndarray) -> None:
    L = ctx.layout
    sel = ctx.select(L.index.fields)
    if len(sel) == 0:
        return
    fid = np.zeros((ctx.H, ctx.W), np.int32)
    mask = np.zeros((ctx.H, ctx.W), np.uint8)
    for k, i in enumerate(sel):
        r = ctx.stamp(L.fields[i].polygon, aa=False)
        if r is not None:
            fid[r[0]][r[1] > 0] = k + 1
        r = ctx.stamp(L.fields[i].polygon)
        if r is not None:
            np.maximum(mask[r[0]], r[1], out=mask[r[0]])
    rs, cs = np.nonzero(mask)
    if len(rs) == 0:
        return
    autumn = ctx.season == 'autumn'
    n = len(sel) + 1
    cosr, sinr = np.ones(n, np.float32), np.zeros(n, np.float32)
    sp, tram, tint, amp = (np.ones(n, np.float32) for _ in range(4))
    crop = np.tile(np.asarray(MATERIALS['meadow'][0], np.float32), (n, 1))
    inter = crop.copy()
    for k, i in enumerate(sel, start=1):
        f = L.fields[i]
        cosr[k], sinr[k] = math.cos(f.row_angle), math.sin(f.row_angle)
        sp[k], tram[k], tint[k] = f.row_spacing, f.tramline_spacing, f.tint
        amp[k] = float(np.clip((f.row_spacing / ctx.g - 2.0) / 2.0, 0.0, 1.0))
        crop[k], inter[k] = CROPS[f.kind_satellite if autumn else f.kind]
    ids = fid[rs, cs]
    X, Y = coords(ctx, rs, cs)
    t = Y * cosr[ids] - X * sinr[ids]                 # across the rows
    rows = np.float32(0.5) + np.float32(0.5) * np.cos(np.float32(2 * np.pi) * t / sp[ids])
    rows = np.clip((rows - np.float32(0.5)) * np.float32(1.6), -0.5, 0.5) * amp[ids] + np.float32(0.5)
    col = inter[ids] + (crop[ids] - inter[ids]) * rows[..., None]
    d = np.mod(t, tram[ids])
    tr = (d < 0.5) | (np.abs(d - 2.0) < 0.25)
    col = np.where(tr[..., None], col * np.float32(0.55) + inter[ids] * np.float32(0.3), col)
    nb, nm, ns, nf, gr = (a[rs, cs] for a in ctx.noises)
    fac = tint[ids] * (np.float32(0.82) + np.float32(0.3) * nb) * (
        np.float32(0.84) + np.float32(0.14) * nm + np.float32(0.1) * ns + np.float32(0.1) * nf + np.float32(0.2) * gr)
    a = mask[rs, cs].astype(np.float32) * np.float32(1 / 255)
    dst = rgb[rs, cs]
    rgb[rs, cs] = dst + (col * fac[:, None] - dst) * a[:, None]


def draw_water(ctx: Canvas, rgb: np.ndarray, ground: np.ndarray) -> np.ndarray:
    """Banks sloping to each water body's flat level; returns the ground (water at its level)."""
    L = ctx.layout
    sel = ctx.select(L.index.water)
    if len(sel) == 0:
        return ground
    wgt = np.zeros((ctx.H, ctx.W), np.float32)
    lvl = np.zeros((ctx.H, ctx.W), np.float32)
    n_rings = 6

    def draw(img, wb, ext, value, aa=False):
        """Coverage of the water body grown by ``ext`` metres: max-merged if ``aa``, else ``value``."""
        if wb.kind == 'river':
            parts = list(ctx.stamp_line(wb.points, ctx.thickness(wb.width + 2 * ext), aa=aa))
        else:
            parts = [ctx.stamp(wb.points, aa=aa)]
            if ext > 0:
                ring = np.vstack([wb.points, wb.points[:1]])
                parts += list(ctx.stamp_line(ring, ctx.thickness(2 * ext), aa=aa))
        for r in parts:
            if r is None:
                continue
            if aa:
                np.maximum(img[r[0]], r[1], out=img[r[0]])
            else:
                img[r[0]][r[1] > 0] = value

    for i in sel:
        wb = L.water[i]
        for k in range(1, n_rings + 1):        # outer ring first: nested rings overwrite with more weight
            e = wb.bank * (n_rings - k) / n_rings
            draw(wgt, wb, e, float(k) / n_rings)
            draw(lvl, wb, e + ctx.g, float(wb.level))
    g2 = ground + wgt * (np.minimum(ground, lvl + np.float32(0.3)) - ground)
    bank = np.zeros((ctx.H, ctx.W), np.uint8)
    water = np.zeros((ctx.H, ctx.W), np.uint8)
    for i in sel:
        wb = L.water[i]
        draw(bank, wb, min(2.5, 0.6 * wb.bank), 255, aa=True)
        draw(water, wb, 0.0, 255, aa=True)
    composite(ctx, rgb, bank, 'bank')
    composite(ctx, rgb, water, 'water')
    hard = water >= 128
    g2[hard] = lvl[hard]
    return g2


def draw_markings(ctx: Canvas, rgb: np.ndarray) -> None:
    mk = ctx.layout.markings
    sel = ctx.select(ctx.layout.index.marks)
    if len(sel) == 0:
        return
    seg = mk.segments[sel]
    d = seg[:, 2:] - seg[:, :2]
    d /= np.maximum(np.hypot(d[:, 0], d[:, 1]), 1e-9)[:, None]
    nrm = np.stack([-d[:, 1], d[:, 0]], 1) * (mk.widths[sel] / 2)[:, None]
    quads = np.stack([seg[:, :2] - nrm, seg[:, 2:] - nrm, seg[:, 2:] + nrm, seg[:, :2] + nrm], 1)
    m = np.zeros((ctx.H, ctx.W), np.uint8)
    for k in range(len(quads)):
        r = ctx.stamp(quads[k])
        if r is not None:
            v = (r[1].astype(np.float32) * np.float32(mk.brightness[sel[k]])).astype(np.uint8)
            np.maximum(m[r[0]], v, out=m[r[0]])
    composite(ctx, rgb, m, 'paint')


__all__ = ['texture', 'composite', 'draw_fields', 'draw_water', 'draw_markings']
