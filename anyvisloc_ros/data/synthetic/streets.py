"""Roads of the town: grid-line roads with their markings, crossings and cars, and the winding ring road.

Functions of the :class:`~.builder.LayoutBuilder` (``town``), drawing from its generator in a fixed order.
"""
from __future__ import annotations

import math

import numpy as np

from .layout import Road, densify


def line_roads(town, segs, node, trim, grid_segs):
    """Chains the existing segments of one grid line into roads; adds markings and parked cars."""
    n = len(segs)
    j = 0
    while j < n:
        if segs[j] is None:
            j += 1
            continue
        k = j
        while k + 1 < n and segs[k + 1] is not None and segs[k + 1][0] == segs[j][0]:
            k += 1
        kind, w, sw = segs[j]
        pts = densify(np.array([node(m) for m in range(j, k + 2)]), 40.0)
        town.roads.append(Road(pts, float(w), float(sw), kind, 0.3 if sw > 0 else 0.0))
        for m in range(j, k + 1):
            _segment_details(town, node(m), node(m + 1), trim(m), trim(m + 1), kind, w, sw)
            grid_segs.append((node(m), node(m + 1), w / 2 + sw))
        j = k + 1


def _segment_details(town, p0, p1, t0, t1, kind, w, sw):
    rng = town.rng
    L = float(np.hypot(*(p1 - p0)))
    e = (p1 - p0) / max(L, 1e-9)
    nrm = np.array([-e[1], e[0]])
    ang = math.atan2(e[1], e[0])
    s0 = t0 + 1.0 if t0 > 0 else 0.0
    s1 = L - (t1 + 1.0 if t1 > 0 else 0.0)
    wear = rng.uniform(0.75, 1.0)

    def P(s, o):
        return p0 + s * e + o * nrm

    def dashes(a, b, o, dash, gap, width):
        s = a
        while s + dash <= b:
            town.mark(P(s, o), P(s + dash, o), width, wear)
            s += dash + gap

    zebra = kind == 'main' or (kind == 'street' and rng.random() < 0.3)
    for end, tr in ((0, t0), (1, t1)):
        if tr > 0 and zebra:
            # zebra crossing just outside the intersection, then a stop line
            a = tr + 0.5
            z0, z1 = (a, a + 3.0) if end == 0 else (L - a - 3.0, L - a)
            for o in np.arange(-w / 2 + 0.6, w / 2 - 0.3, 1.0):
                town.mark(P(z0, o), P(z1, o), 0.5, wear)
            sl = z1 + 0.8 if end == 0 else z0 - 0.8
            town.mark(P(sl, 0), P(sl, -w / 2 + 0.3) if end == 1 else P(sl, w / 2 - 0.3), 0.4, wear)
    if zebra:
        s0 = max(s0, t0 + 5.5) if t0 > 0 else s0
        s1 = min(s1, L - t1 - 5.5) if t1 > 0 else s1
    if s1 - s0 < 2:
        return
    if kind == 'main':
        for o in (-0.12, 0.12):
            town.mark(P(s0, o), P(s1, o), 0.12, wear)
        for o in (-w / 4, w / 4):
            dashes(s0, s1, o, 3.0, 6.0, 0.12)
        for o in (-(w / 2 - 0.35), w / 2 - 0.35):
            town.mark(P(s0, o), P(s1, o), 0.15, wear)
    elif kind == 'street':
        if w >= 6.8:
            dashes(s0, s1, 0.0, 2.5, 4.5, 0.12)
    else:
        dashes(s0, s1, 0.0, 3.0, 9.0, 0.12)
        for o in (-(w / 2 - 0.3), w / 2 - 0.3):
            town.mark(P(s0, o), P(s1, o), 0.15, wear)
    # cars: parked along the curbs of streets, driving on main and country roads
    if kind == 'street':
        for side in (-1, 1):
            for s in np.arange(s0 + 4, s1 - 4, 6.2):
                q = P(s + rng.uniform(-0.4, 0.4), side * (w / 2 - 1.15))
                town.add_car(q[0], q[1], ang + (0 if side > 0 else math.pi) + rng.normal(0, 0.03), 0.25, 0.25)
    else:
        for side in (-1, 1):
            for s in np.arange(s0 + 5, s1 - 5, 28.0):
                q = P(s + rng.uniform(-8, 8), side * w / 4 if kind == 'main' else side * w / 4 * 0.9)
                big = rng.random() < 0.08
                if rng.random() < 0.5:
                    town.add_car(q[0], q[1], ang + (0 if side > 0 else math.pi), 0.5, 0.0, big)
                else:
                    town.add_car(q[0], q[1], ang + (0 if side > 0 else math.pi), 0.0, 0.5, big)


def organic_road(town, grid_segs):
    """A winding ring road around the town: the non-grid part of the network."""
    rng = town.rng
    if town.W < 300:
        return
    r0 = town.R * rng.uniform(0.95, 1.25)
    a0 = rng.uniform(0, 2 * np.pi)
    span = rng.uniform(1.8, 3.5)
    phi = np.linspace(a0, a0 + span, max(20, int(span * r0 / 6)))
    rr = r0 * (1 + 0.06 * np.sin(3 * phi + rng.uniform(0, 7)) + 0.03 * np.sin(7 * phi + rng.uniform(0, 7)))
    pts = town.C + np.stack([rr * np.cos(phi), rr * np.sin(phi)], 1)
    keep = town.clear(pts, 6.0) & (pts[:, 0] > -100) & (pts[:, 0] < town.W + 100) \
        & (pts[:, 1] > -100) & (pts[:, 1] < town.W + 100)
    # the longest run of kept points
    best, cur = (0, 0), None
    for k, ok in enumerate(list(keep) + [False]):
        if ok and cur is None:
            cur = k
        elif not ok and cur is not None:
            if k - cur > best[1] - best[0]:
                best = (cur, k)
            cur = None
    pts = pts[best[0]:best[1]]
    if len(pts) < 5:
        return
    w = 6.0
    town.roads.append(Road(pts, w, 0.0, 'country', 0.0))
    # centre dashes, skipped where another road crosses
    if grid_segs:
        a = np.array([s[0] for s in grid_segs])
        b = np.array([s[1] for s in grid_segs])
        half = np.array([s[2] for s in grid_segs])
    seglen = np.hypot(*np.diff(pts, axis=0).T)
    cum = np.concatenate([[0], np.cumsum(seglen)])
    for s in np.arange(2.0, cum[-1] - 3.0, 12.0):
        q0 = np.array([np.interp(s, cum, pts[:, 0]), np.interp(s, cum, pts[:, 1])])
        q1 = np.array([np.interp(s + 3, cum, pts[:, 0]), np.interp(s + 3, cum, pts[:, 1])])
        if grid_segs:
            mid = (q0 + q1) / 2
            ab = b - a
            t = np.clip(((mid - a) * ab).sum(1) / np.maximum((ab ** 2).sum(1), 1e-9), 0, 1)
            d = np.hypot(*(a + t[:, None] * ab - mid).T)
            if (d < half + 3.0).any():
                continue
        town.mark(q0, q1, 0.12, 0.9)
    town.obstacles.append((pts, w / 2 + 1.0))

# -- block contents


__all__ = ['line_roads', 'organic_road']
