"""Water and open ground of the town: a river across it or a pond, and the hard-case lake and empty
meadow (``LayoutBuilder.open_fraction``) that no road or block enters.

Functions of the :class:`~.builder.LayoutBuilder` (``town``), drawing from its generator in a fixed order.
"""
from __future__ import annotations

import math

import numpy as np

from .layout import Rect, WaterBody, seg_dist


def make_water(town) -> None:
    """A meandering river across the map (most towns), else a pond away from the centre."""
    rng, W = town.rng, town.W
    if W >= 120 and rng.random() < 0.65:
        ang = rng.uniform(0, np.pi)
        d = np.array([math.cos(ang), math.sin(ang)])
        n = np.array([-d[1], d[0]])
        width = float(rng.uniform(12, 26) if W > 250 else rng.uniform(8, 14))
        off = rng.choice([-1, 1]) * (rng.uniform(0.25, 0.4) * W + width / 2)
        L = 0.9 * W + 150
        t = np.arange(-L, L + 1e-9, 6.0)
        lat = np.zeros_like(t)
        for _ in range(3):
            lam = rng.uniform(120, 420)
            lat += rng.uniform(0.02, 0.08) * min(lam, 0.6 * W) * np.sin(2 * np.pi * t / lam + rng.uniform(0, 7))
        pts = town.C + np.outer(t, d) + np.outer(off + lat, n)
        inside = (pts[:, 0] > -50) & (pts[:, 0] < W + 50) & (pts[:, 1] > -50) & (pts[:, 1] < W + 50)
        if inside.sum() >= 2:
            level = float(town.terrain.at(pts[inside, 0], pts[inside, 1]).min()) - 1.2
            town.water.append(WaterBody('river', pts, width, level, bank=4.0))
            town.obstacles.append((pts, width / 2 + 4.0))
            return
    # no river: a pond away from the centre
    r = float(min(0.07 * W + 5, 26))
    ang = rng.uniform(0, 2 * np.pi)
    c = town.C + rng.uniform(0.22, 0.32) * W * np.array([math.cos(ang), math.sin(ang)])
    c = np.clip(c, r + 4, W - r - 4)
    town.add_pond(c, r)


def make_open_areas(town) -> None:
    """A lake and an empty meadow of ``open_fraction / 2`` of the map each, clear of the river and
    of each other where a few draws find room (else overlapping: still open, not a town)."""
    W = town.W
    r = math.sqrt(town.open_fraction / 2 * W * W / math.pi)
    lake = _open_spot(town, r)
    town.add_pond(lake, r)
    bare = _open_spot(town, r)
    town.circles.append((bare, r))
    town.open_areas += [(float(lake[0]), float(lake[1]), r, 'water'),
                        (float(bare[0]), float(bare[1]), r, 'bare')]


def _open_spot(town, r: float) -> np.ndarray:
    lo, hi = r + 4.0, town.W - r - 4.0
    best, room = None, -math.inf
    for _ in range(60):
        c = town.rng.uniform(lo, hi, 2)
        gap = min([seg_dist(c[None], poly)[0] - half for poly, half in town.obstacles]
                  + [float(np.hypot(*(c - cc))) - rr for cc, rr in town.circles] + [math.inf])
        if gap > room:
            best, room = c, gap
        if room > r + 2.0:
            break
    return best


def in_open_area(town, R: Rect) -> bool:
    """Whether block ``R`` reaches into an open area (it is then left empty)."""
    ca, sa = math.cos(R.ang), math.sin(R.ang)
    for x, y, r, _ in town.open_areas:
        dx, dy = x - R.c[0], y - R.c[1]
        out_a = max(abs(dx * ca + dy * sa) - R.a, 0.0)        # the circle centre outside the block
        out_b = max(abs(dy * ca - dx * sa) - R.b, 0.0)
        if math.hypot(out_a, out_b) < r + 2.0:
            return True
    return False


__all__ = ['make_water', 'make_open_areas', 'in_open_area']
