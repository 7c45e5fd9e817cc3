"""Georeferencing of one north-up raster in the map frame.

Integer pixel coordinates are pixel *centres*; rows go south.  Pixel (r, c) has its centre at
``(x0 + c*rx, y0 - r*ry)`` (docs/design.md, Frames).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ['RasterGrid']


@dataclass(frozen=True)
class RasterGrid:
    """Shape, resolution (rx, ry) and map-frame centre of pixel (0, 0) of a north-up raster."""

    shape: tuple[int, int]
    res: tuple[float, float]
    origin: tuple[float, float]

    def __post_init__(self):
        h, w = (int(v) for v in self.shape)
        rx, ry = (float(v) for v in self.res)
        x0, y0 = (float(v) for v in self.origin)
        if h <= 0 or w <= 0:
            raise ValueError(f"raster shape must be positive (H, W), got {self.shape}")
        if not (rx > 0 and ry > 0 and math.isfinite(rx) and math.isfinite(ry)):
            raise ValueError(f"raster resolution must be finite and > 0 (rx, ry), got {self.res}")
        if not (math.isfinite(x0) and math.isfinite(y0)):
            raise ValueError(f"raster origin must be finite, got {self.origin}")
        object.__setattr__(self, 'shape', (h, w))
        object.__setattr__(self, 'res', (rx, ry))
        object.__setattr__(self, 'origin', (x0 + 0.0, y0 + 0.0))  # + 0.0: no -0.0 in manifests

    @property
    def height(self) -> int:
        return self.shape[0]

    @property
    def width(self) -> int:
        return self.shape[1]

    def pixel_to_map(self, cr) -> np.ndarray:
        """(..., 2) (col, row) -> (..., 2) map (x, y) of those (fractional) pixel positions."""
        cr = np.asarray(cr, dtype=np.float64)
        x = self.origin[0] + cr[..., 0] * self.res[0]
        y = self.origin[1] - cr[..., 1] * self.res[1]
        return np.stack([x, y], axis=-1)

    def map_to_pixel(self, xy) -> np.ndarray:
        """(..., 2) map (x, y) -> (..., 2) fractional (col, row); integers are pixel centres."""
        xy = np.asarray(xy, dtype=np.float64)
        c = (xy[..., 0] - self.origin[0]) / self.res[0]
        r = (self.origin[1] - xy[..., 1]) / self.res[1]
        return np.stack([c, r], axis=-1)

    @property
    def bounds(self) -> tuple[float, float, float, float]:
        """(xmin, ymin, xmax, ymax) of the outer pixel edges."""
        (h, w), (rx, ry), (x0, y0) = self.shape, self.res, self.origin
        return (x0 - 0.5 * rx, y0 - (h - 0.5) * ry, x0 + (w - 0.5) * rx, y0 + 0.5 * ry)

    def contains(self, xy) -> np.ndarray:
        xy = np.asarray(xy, dtype=np.float64)
        xmin, ymin, xmax, ymax = self.bounds
        return (xy[..., 0] >= xmin) & (xy[..., 0] <= xmax) & (xy[..., 1] >= ymin) & (xy[..., 1] <= ymax)

    def to_dict(self) -> dict:
        return {'shape': list(self.shape), 'res': list(self.res), 'origin': list(self.origin)}

