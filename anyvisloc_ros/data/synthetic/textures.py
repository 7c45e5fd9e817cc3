"""Procedural texture primitives, evaluated in global (world or global-pixel) coordinates.

Every function here is a pure function of its coordinates and a seed, never of the window it is
asked for, so a map rendered block by block joins without seams and equals the whole-map render
bit for bit.  Value noise is computed separably: the lattice values of the window's rows are first
interpolated along x, then along y, so one octave costs a few passes over the window.
"""
from __future__ import annotations

import numpy as np

_MX = np.uint32(0x8DA6B343)
_MY = np.uint32(0xD8163841)
_MS = np.uint32(0x9E3779B9)
_MIX1 = np.uint32(0x7FEB352D)
_MIX2 = np.uint32(0x846CA68B)


def hash_u32(ix, iy, seed: int) -> np.ndarray:
    """A well-mixed 32-bit hash of integer lattice coordinates (any broadcastable int arrays)."""
    ix = np.asarray(ix, dtype=np.int64).astype(np.uint32)   # wraps negatives: intended
    iy = np.asarray(iy, dtype=np.int64).astype(np.uint32)
    s = np.uint32((int(seed) * 0x9E3779B9 + 0x632BE59B) & 0xFFFFFFFF)
    with np.errstate(over='ignore'):     # modular 32-bit arithmetic is the point
        h = (ix * _MX) ^ (iy * _MY) ^ (s * _MS)
        h ^= h >> np.uint32(16)
        h *= _MIX1
        h ^= h >> np.uint32(15)
        h *= _MIX2
        h ^= h >> np.uint32(16)
    return h


def hash01(ix, iy, seed: int) -> np.ndarray:
    """Uniform float32 in [0, 1) from integer coordinates."""
    return (hash_u32(ix, iy, seed) >> np.uint32(8)).astype(np.float32) * np.float32(1.0 / (1 << 24))


def _smooth(f: np.ndarray) -> np.ndarray:
    return f * f * (np.float32(3.0) - np.float32(2.0) * f)


def _axis(coords: np.ndarray, scale: float):
    t = np.asarray(coords, dtype=np.float64) / float(scale)
    i0 = np.floor(t)
    f = _smooth((t - i0).astype(np.float32))
    return i0.astype(np.int64), f


def value_noise(xs: np.ndarray, ys: np.ndarray, scale: float, seed: int) -> np.ndarray:
    """Smooth value noise in [0, 1] on the grid ``ys x xs`` (1-D world coordinates, metres).

    ``scale`` is the lattice spacing in metres.  Returns float32 of shape (len(ys), len(xs)).
    """
    ix, fx = _axis(xs, scale)
    iy, fy = _axis(ys, scale)
    x_lo, y_lo = int(ix.min()), int(iy.min())
    gx = np.arange(x_lo, int(ix.max()) + 2)
    gy = np.arange(y_lo, int(iy.max()) + 2)
    lattice = hash01(gx[None, :], gy[:, None], seed)            # (ny_l, nx_l)
    jx = ix - x_lo
    rows = lattice[:, jx] * (np.float32(1.0) - fx) + lattice[:, jx + 1] * fx   # (ny_l, W)
    jy = iy - y_lo
    out = rows[jy] * (np.float32(1.0) - fy)[:, None] + rows[jy + 1] * fy[:, None]
    return out


def value_noise_at(x, y, scale: float, seed: int) -> np.ndarray:
    """The same field as :func:`value_noise`, at scattered points (for layout-time queries)."""
    ix, fx = _axis(np.ravel(x), scale)
    iy, fy = _axis(np.ravel(y), scale)
    a = hash01(ix, iy, seed)
    b = hash01(ix + 1, iy, seed)
    c = hash01(ix, iy + 1, seed)
    d = hash01(ix + 1, iy + 1, seed)
    one = np.float32(1.0)
    top = a * (one - fx) + b * fx
    bot = c * (one - fx) + d * fx
    return (top * (one - fy) + bot * fy).reshape(np.shape(x))


def pixel_grain(cols: np.ndarray, rows: np.ndarray, seed: int) -> np.ndarray:
    """White noise in [-0.5, 0.5) keyed on global pixel indices (sensor grain, per-pixel clutter)."""
    return hash01(np.asarray(cols)[None, :], np.asarray(rows)[:, None], seed) - np.float32(0.5)


def stripe(t: np.ndarray, period: float, period_px: float, sharp: float = 1.0) -> np.ndarray:
    """A cosine stripe pattern in [0, 1] along coordinate ``t`` (metres) with the given period.

    Its amplitude fades to 0 as the period approaches 2 pixels (``period_px``), so fine stripes
    (crop rows, roof courses) thin out instead of aliasing at a coarser GSD.
    """
    amp = float(np.clip((period_px - 2.0) / 2.0, 0.0, 1.0))
    if amp == 0.0:
        return np.full(np.shape(t), 0.5, np.float32)
    s = np.float32(0.5) + np.float32(0.5) * np.cos(np.float32(2 * np.pi / period) * t.astype(np.float32))
    if sharp != 1.0:
        s = np.clip((s - np.float32(0.5)) * np.float32(sharp) + np.float32(0.5), 0.0, 1.0)
    return np.float32(0.5) + (s - np.float32(0.5)) * np.float32(amp)
