"""Bilinear sampling that keeps no-data (NaN) out of every zero-weight sample."""
from __future__ import annotations

import numpy as np

__all__ = ['bilinear_separable', 'lerp', 'snap', 'split_index']


def snap(u: np.ndarray) -> np.ndarray:
    """Snap coordinates within 1e-9 px of an integer, so a pixel centre does not pick up a
    zero-weight (possibly NaN) neighbour through floating-point noise."""
    r = np.rint(u)
    return np.where(np.abs(u - r) < 1e-9, r, u)


def split_index(u: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Integer base index in [0, n-2] and fraction in [0, 1] for coordinates already clamped."""
    if n == 1:
        return np.zeros(u.shape, dtype=np.int64), np.zeros(u.shape)
    i0 = np.clip(np.floor(u).astype(np.int64), 0, n - 2)
    return i0, u - i0


def lerp(a0: np.ndarray, a1: np.ndarray, f: np.ndarray) -> np.ndarray:
    # Zero-weight samples are left out entirely (0 * NaN would poison the result).
    return np.where(f <= 0.0, a0, np.where(f >= 1.0, a1, a0 * (1.0 - f) + a1 * f))


def bilinear_separable(win: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Sample ``win`` (h, w[, C]) at columns ``u`` (out_w,) x rows ``v`` (out_h,), clamped to the
    window; NaN in any sample with non-zero weight gives NaN."""
    h, w = win.shape[:2]
    a = win.astype(np.float32) if win.dtype != np.float32 else win
    u = np.clip(snap(u), 0, w - 1)
    v = np.clip(snap(v), 0, h - 1)
    vi, vf = split_index(v, h)
    ui, uf = split_index(u, w)
    extra = (1,) * (a.ndim - 2)
    vf = vf.reshape((-1, 1) + extra).astype(np.float32)
    uf = uf.reshape((1, -1) + extra).astype(np.float32)
    rows = lerp(a[vi], a[np.minimum(vi + 1, h - 1)], vf)             # (out_h, w[, C])
    return lerp(rows[:, ui], rows[:, np.minimum(ui + 1, w - 1)], uf)  # (out_h, out_w[, C])
