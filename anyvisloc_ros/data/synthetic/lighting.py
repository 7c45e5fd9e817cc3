"""Sun light on the map: hill shading from the height field and cast shadows marched towards the sun."""
from __future__ import annotations

import math

import cv2
import numpy as np

from .canvas import Canvas
from .layout import TownLayout
from .palette import LIGHT
from .spec import TownSpec


def sun_step(azimuth_deg: float) -> tuple[tuple[int, int], float]:
    """The integer pixel step (dcol, drow) towards the sun nearest ``azimuth_deg``, and its azimuth.

    Shadows are marched along an integer lattice direction so every sample is an exact pixel of
    the height field (no interpolation, identical in every window); the azimuth snaps to it.
    """
    az = math.radians(azimuth_deg)
    tx, ty = math.sin(az), -math.cos(az)            # towards the sun, in (x east, y south)
    best = None
    for a in range(-3, 4):
        for b in range(-3, 4):
            if (a, b) == (0, 0) or math.gcd(abs(a), abs(b)) != 1:
                continue
            err = math.acos(max(-1.0, min(1.0, (a * tx + b * ty) / math.hypot(a, b))))
            key = (round(err, 9), a * a + b * b)
            if best is None or key < best[0]:
                best = (key, (a, b))
    a, b = best[1]
    return (a, b), math.degrees(math.atan2(a, -b)) % 360.0


def _shift(A: np.ndarray, dr: int, dc: int) -> np.ndarray:
    """out[r, c] = A[r + dr, c + dc], -inf where that falls outside."""
    out = np.full_like(A, -np.inf)
    H, W = A.shape
    rs_o = slice(max(0, -dr), min(H, H - dr))
    cs_o = slice(max(0, -dc), min(W, W - dc))
    rs_i = slice(max(0, dr), min(H, H + dr))
    cs_i = slice(max(0, dc), min(W, W + dc))
    if rs_o.start < rs_o.stop and cs_o.start < cs_o.stop:
        out[rs_o, cs_o] = A[rs_i, cs_i]
    return out


def shadow_mask(dsm: np.ndarray, step: tuple[int, int], n_steps: int, drop: float) -> np.ndarray:
    """1 where the ray towards the sun meets higher ground within ``n_steps`` lattice steps.

    M_n(p) = max_{s=1..n} H(p + s d) - s t is built by doubling,
    M_{n+m}(p) = max(M_n(p), M_n(p + m d) - m t) with m <= n, so the cost is log2(n) passes.
    """
    a, b = step
    M = _shift(dsm, b, a) - np.float32(drop)
    n = 1
    while n < n_steps:
        m = min(n, n_steps - n)
        M = np.maximum(M, _shift(M, m * b, m * a) - np.float32(m * drop))
        n += m
    return (M > dsm + np.float32(0.05)).astype(np.float32)


def shadow_params(layout: TownLayout, spec: TownSpec, mode: str):
    az, el = spec.mode_sun(mode)
    step, _ = sun_step(az)
    g = spec.mode_gsd(mode)
    drop = math.hypot(*step) * g * math.tan(math.radians(el))
    n = max(1, int(math.ceil((layout.top_z - layout.bottom_z) / drop)))
    return step, n, drop


def light(ctx: Canvas, rgb: np.ndarray, dsm: np.ndarray) -> np.ndarray:
    az_req, el = ctx.spec.mode_sun(ctx.mode)
    step, n, drop = shadow_params(ctx.layout, ctx.spec, ctx.mode)
    az = math.radians(sun_step(az_req)[1])
    elr = math.radians(el)
    sx, sy, sz = math.cos(elr) * math.sin(az), -math.cos(elr) * math.cos(az), math.sin(elr)
    gy, gx = np.gradient(dsm, ctx.g)
    n2 = gx * gx + gy * gy
    lam = (np.float32(sz) - gx * np.float32(sx) - gy * np.float32(sy)) / np.sqrt(np.float32(1.0) + n2)
    rel = np.clip(lam / np.float32(sz), 0, 1.7)
    rel[n2 > 2.25] = 1.0          # wall pixels: the DSM's vertical steps are not surfaces
    sh = cv2.GaussianBlur(shadow_mask(dsm, step, n, drop), (3, 3), 0.6)
    amb, dirc = (np.asarray(v, np.float32) for v in LIGHT[ctx.mode])
    direct = (rel * (np.float32(1.0) - sh))[..., None]
    return rgb * (amb + dirc * direct)


def pads(layout: TownLayout, spec: TownSpec, mode: str):
    base = 8
    (a, b), n, _ = shadow_params(layout, spec, mode)
    return (base + (n * -b if b < 0 else 0), base + (n * b if b > 0 else 0),
            base + (n * -a if a < 0 else 0), base + (n * a if a > 0 else 0))


__all__ = ['sun_step', 'shadow_mask', 'shadow_params', 'light', 'pads']
