"""The mission over the map: a lawnmower survey inside the map, take-off at home, land at a
planned point (docs/design.md, Closed-loop flight).

Everything is planned in the map frame and turned into WGS84 through the map's geo anchor, so the
legs stay where the camera sees the map: the margin keeps the camera footprint (at the gimbal pitch
and height) on it.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ['Survey', 'plan_survey']


@dataclass(frozen=True)
class Survey:
    waypoints_xy: np.ndarray     # (n, 2) map frame, the first is home
    land_xy: np.ndarray          # (2,)
    height_agl_m: float

    @property
    def length_m(self) -> float:
        pts = np.vstack([self.waypoints_xy, self.land_xy[None]])
        return float(np.linalg.norm(np.diff(pts, axis=0), axis=1).sum())

    def leg_end_m(self, k: int) -> float:
        """Distance along the path to waypoint ``k``."""
        return float(np.linalg.norm(np.diff(self.waypoints_xy[:k + 1], axis=0), axis=1).sum())


def plan_survey(bounds, length_m: float, height_agl_m: float, margin_m: float, spacing_m: float = 80.0,
                max_legs: int = 40) -> Survey:
    """Legs along x, ``spacing_m`` apart, inside ``bounds`` (xmin, ymin, xmax, ymax) less ``margin_m``,
    until the path is at least ``length_m`` long (back and forth over the area if it must be); home
    at the first leg's start, the landing at the last leg's end."""
    xmin, ymin, xmax, ymax = (float(v) for v in bounds)
    x0, x1, y0, y1 = xmin + margin_m, xmax - margin_m, ymin + margin_m, ymax - margin_m
    if x1 - x0 < 50 or y1 - y0 < 2 * spacing_m:
        raise ValueError(f"the map ({xmax - xmin:.0f} x {ymax - ymin:.0f} m) is too small for a survey with a "
                         f"{margin_m:.0f} m margin and {spacing_m:.0f} m between legs")
    n_rows = int(math.floor((y1 - y0) / spacing_m)) + 1
    rows = [y0 + i * spacing_m for i in range(n_rows)]
    pts = [(x0, rows[0])]
    k, total, direction = 0, 0.0, 1
    while total < length_m and k < max_legs:
        i = k % (2 * n_rows - 2) if n_rows > 1 else 0
        row = rows[i if i < n_rows else 2 * n_rows - 2 - i]
        start = pts[-1]
        if start[1] != row:
            pts.append((start[0], row))
        pts.append((x1 if direction > 0 else x0, row))
        direction = -direction
        k += 1
        total = float(np.linalg.norm(np.diff(np.array(pts), axis=0), axis=1).sum())
    wp = np.array(pts, dtype=np.float64)
    return Survey(waypoints_xy=wp, land_xy=wp[-1].copy(), height_agl_m=float(height_agl_m))
