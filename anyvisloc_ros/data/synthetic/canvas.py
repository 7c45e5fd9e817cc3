"""The render window of a mode's map (:class:`Canvas`): its world coordinates, its noise fields, and
shapes stamped whole in global fixed-point pixels so that a block-wise render equals the whole-map
render exactly."""
from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import cv2
import numpy as np

from .layout import TownLayout
from .spec import TownSpec
from .textures import pixel_grain, value_noise

_SHIFT = 4                  # OpenCV sub-pixel bits for all vertices
_FP = 1 << _SHIFT


@dataclass(frozen=True)
class Window:
    """A window of a mode's map grid, in that mode's pixels."""

    row0: int
    col0: int
    rows: int
    cols: int


@dataclass(frozen=True, eq=False)
class RasterWindow:
    rgb: np.ndarray             # (rows, cols, 3) uint8, RGB order
    dsm: np.ndarray             # (rows, cols) float32 heights on the map's own pixel grid
    facade: np.ndarray          # (rows, cols, 3) uint8 wall colour of the building covering the pixel, else 0
    facade_style: np.ndarray    # (rows, cols) uint8 FACADE_STYLES id, else 0


@dataclass
class Canvas:
    layout: TownLayout
    spec: TownSpec
    mode: str
    R0: int                     # global row of array row 0
    C0: int
    H: int
    W: int
    season: str | None = None   # 'summer' | 'autumn'; None: the mode's own (aerial summer, satellite autumn)

    def __post_init__(self):
        self.g = self.spec.mode_gsd(self.mode)
        self.off = self.spec.mode_offset(self.mode)
        self.season = self.season or ('summer' if self.mode == 'aerial' else 'autumn')
        self.xs = (self.C0 + np.arange(self.W)) * self.g + self.off[0]
        self.ys = (self.R0 + np.arange(self.H)) * self.g + self.off[1]
        self.rect = (self.xs[0] - self.g, self.ys[0] - self.g, self.xs[-1] + self.g, self.ys[-1] + self.g)
        self.seed = int(self.spec.seed)

    def select(self, bb: np.ndarray) -> np.ndarray:
        x0, y0, x1, y1 = self.rect
        if len(bb) == 0:
            return np.zeros(0, int)
        return np.nonzero((bb[:, 2] >= x0) & (bb[:, 0] <= x1) & (bb[:, 3] >= y0) & (bb[:, 1] <= y1))[0]

    def px(self, pts) -> np.ndarray:
        pts = np.asarray(pts, np.float64)
        return (pts - self.off) / self.g - np.array([self.C0, self.R0])

    def thickness(self, width_m: float) -> int:
        return max(1, int(round(width_m / self.g)))

    @cached_property
    def noises(self):
        s = self.seed
        rows = self.R0 + np.arange(self.H)
        cols = self.C0 + np.arange(self.W)
        return (value_noise(self.xs, self.ys, 23.0, s + 11), value_noise(self.xs, self.ys, 6.1, s + 12),
                value_noise(self.xs, self.ys, 1.7, s + 13), value_noise(self.xs, self.ys, 0.55, s + 14),
                pixel_grain(cols, rows, s + 15 + (0 if self.mode == 'aerial' else 1000)))

    def stamp(self, pts, thickness: int | None = None, closed: bool = False, aa: bool = True):
        """Draw one polygon (``thickness`` None) or thick polyline as 0-255 coverage.

        OpenCV's anti-aliasing changes where a shape is clipped by the image border, so each shape
        is drawn whole, into a patch aligned to global pixels, and only the overlap with this
        window is returned: ``((row slice, col slice) of the window, coverage uint8)`` or None.
        """
        q = np.round((np.asarray(pts, np.float64) - self.off) / self.g * _FP).astype(np.int64)
        pad = (thickness or 0) // 2 + 2
        c_lo, c_hi = int(q[:, 0].min() // _FP) - pad, int(-(-q[:, 0].max() // _FP)) + pad + 1
        r_lo, r_hi = int(q[:, 1].min() // _FP) - pad, int(-(-q[:, 1].max() // _FP)) + pad + 1
        a_c0, a_c1 = max(c_lo, self.C0), min(c_hi, self.C0 + self.W)
        a_r0, a_r1 = max(r_lo, self.R0), min(r_hi, self.R0 + self.H)
        if a_c0 >= a_c1 or a_r0 >= a_r1:
            return None
        patch = np.zeros((r_hi - r_lo, c_hi - c_lo), np.uint8)
        local = (q - np.array([c_lo * _FP, r_lo * _FP], np.int64)).astype(np.int32)
        lt = cv2.LINE_AA if aa else cv2.LINE_8
        if thickness is None:
            cv2.fillPoly(patch, [local], 255, lt, _SHIFT)
        else:
            cv2.polylines(patch, [local], closed, 255, int(thickness), lt, _SHIFT)
        sub = patch[a_r0 - r_lo:a_r1 - r_lo, a_c0 - c_lo:a_c1 - c_lo]
        return (slice(a_r0 - self.R0, a_r1 - self.R0), slice(a_c0 - self.C0, a_c1 - self.C0)), sub

    def stamp_line(self, pts, thickness: int, aa: bool = True):
        """A polyline as separate segments (each stamped whole, so patches stay small)."""
        pts = np.asarray(pts, np.float64)
        x0, y0, x1, y1 = self.rect
        m = thickness * self.g
        for k in range(len(pts) - 1):
            a, b = pts[k], pts[k + 1]
            if (max(a[0], b[0]) + m < x0 or min(a[0], b[0]) - m > x1
                    or max(a[1], b[1]) + m < y0 or min(a[1], b[1]) - m > y1):
                continue
            r = self.stamp(pts[k:k + 2], thickness, aa=aa)
            if r is not None:
                yield r

    def poly_mask(self, polys) -> np.ndarray:
        m = np.zeros((self.H, self.W), np.uint8)
        for p in polys:
            r = self.stamp(p)
            if r is not None:
                np.maximum(m[r[0]], r[1], out=m[r[0]])
        return m

    def line_mask(self, lines) -> np.ndarray:
        m = np.zeros((self.H, self.W), np.uint8)
        for pts, width in lines:
            for sl, sub in self.stamp_line(pts, self.thickness(width)):
                np.maximum(m[sl], sub, out=m[sl])
        return m


def coords(ctx: Canvas, rs, cs):
    """World x, y (float32, relative to the town centre) for slices (2-D) or pixel index arrays (1-D)."""
    X = (ctx.xs[cs] - ctx.layout.centre[0]).astype(np.float32)
    Y = (ctx.ys[rs] - ctx.layout.centre[1]).astype(np.float32)
    if isinstance(rs, slice):
        return X[None, :], Y[:, None]
    return X, Y


__all__ = ['Window', 'RasterWindow', 'Canvas', 'coords']
