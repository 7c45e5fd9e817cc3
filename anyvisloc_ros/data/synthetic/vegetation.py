"""Trees on the map: lumpy crowns, their canopy heights in the DSM, summer or autumn colours."""
from __future__ import annotations

import numpy as np

from .canvas import Canvas


def draw_trees(ctx: Canvas, rgb, dsm) -> None:
    T = ctx.layout.trees
    cols = T.colour if ctx.season == 'summer' else T.autumn_colour
    f32 = np.float32
    for i in ctx.select(ctx.layout.index.trees):
        x, y = T.xy[i]
        r = float(T.radius[i])
        q = ctx.px(np.array([[x - 1.3 * r, y - 1.3 * r], [x + 1.3 * r, y + 1.3 * r]]))
        c0, c1 = max(int(np.floor(q[0, 0])) - 1, 0), min(int(np.ceil(q[1, 0])) + 2, ctx.W)
        r0, r1 = max(int(np.floor(q[0, 1])) - 1, 0), min(int(np.ceil(q[1, 1])) + 2, ctx.H)
        if c0 >= c1 or r0 >= r1:
            continue
        rs, cs = slice(r0, r1), slice(c0, c1)
        nb, nm, ns, nf, gr = (a[rs, cs] for a in ctx.noises)
        dx = (ctx.xs[cs] - x).astype(np.float32)[None, :]
        dy = (ctx.ys[rs] - y).astype(np.float32)[:, None]
        d = np.sqrt(dx * dx + dy * dy) / f32(r)
        edge = f32(0.92) + f32(0.36) * (ns - f32(0.5)) + f32(0.26) * (nf - f32(0.5))   # lumpy crown outline
        q = d / edge
        inside = q < 1
        if not inside.any():
            continue
        if T.conifer[i]:
            prof = f32(1.0) - f32(0.75) * q
        else:
            prof = f32(0.45) + f32(0.55) * np.sqrt(np.clip(f32(1.0) - q * q, 0, 1))
        z = f32(T.base_z[i]) + f32(T.height[i]) * prof
        dd = dsm[rs, cs]
        np.copyto(dd, np.maximum(dd, z), where=inside)
        a = np.clip((f32(1.0) - q) * f32(r / ctx.g) * edge, 0, 1)
        leaf = f32(0.68) + f32(0.4) * nf + f32(0.16) * ns + f32(0.22) * gr
        col = cols[i].astype(np.float32) * leaf[..., None]
        dst = rgb[rs, cs]
        dst += (col - dst) * a[..., None]


__all__ = ['draw_trees']
