"""Cars on the map: body, cabin and windows, and their heights in the DSM."""
from __future__ import annotations

import math

import numpy as np

from .canvas import Canvas
from .layout import rect_corners


def draw_cars(ctx: Canvas, rgb, dsm) -> None:
    C = ctx.layout.cars
    k = 0 if ctx.mode == 'aerial' else 1
    f32 = np.float32
    glass = np.array([32, 36, 44], np.float32)
    for i in ctx.select(ctx.layout.index.cars):
        if not C.present[i, k]:
            continue
        L_, W_ = float(C.length[i]), float(C.width[i])
        st = ctx.stamp(rect_corners(C.xy[i], C.angle[i], L_ / 2, W_ / 2))
        if st is None or not st[1].any():
            continue
        (rsl, csl), m = st
        r0, r1, c0, c1 = rsl.start, rsl.stop, csl.start, csl.stop
        ca, sa = math.cos(C.angle[i]), math.sin(C.angle[i])
        X = (ctx.xs[c0:c1] - C.xy[i, 0])[None, :]
        Y = (ctx.ys[r0:r1] - C.xy[i, 1])[:, None]
        u = ((X * ca + Y * sa) / L_).astype(np.float32)
        v = ((Y * ca - X * sa) / W_).astype(np.float32)
        cab = (u > -0.3) & (u < 0.1)
        body = C.colour[i].astype(np.float32)
        col = np.broadcast_to(body, u.shape + (3,)).copy()
        win = ((u >= 0.1) & (u < 0.3)) | ((u <= -0.3) & (u > -0.43)) | (cab & (np.abs(v) >= 0.36))
        col[cab & (np.abs(v) < 0.36)] *= f32(1.06)
        col[win] = glass
        a = m.astype(np.float32) * np.float32(1 / 255)
        dst = rgb[r0:r1, c0:c1]
        dst += (col - dst) * a[..., None]
        z = f32(C.base_z[i]) + f32(C.height[i]) * np.where((u > -0.43) & (u < 0.3), f32(1.0), f32(0.7))
        dd = dsm[r0:r1, c0:c1]
        np.copyto(dd, np.maximum(dd, z), where=m >= 128)


__all__ = ['draw_cars']
