"""Contents of the town's blocks: houses with gardens, commercial blocks, parking lots, parks, fields,
farms, forests and meadows.

Functions of the :class:`~.builder.LayoutBuilder` (``town``), drawing from its generator in a fixed order.
"""
from __future__ import annotations

import math

import numpy as np

from .layout import Area, Field, Line, Rect, RoofItem
from .palette import (BRICK, CONCRETE, CROPS, FLAT, GLASS, METAL, METALWALL, NEXT_SEASON, PLASTER, TILES,
                      TIMBER)


def _street_trees(town, R: Rect, p=0.45):
    rng = town.rng
    if rng.random() > p:
        return
    r, h = rng.uniform(2.0, 3.5), rng.uniform(7, 12)
    for t in (-R.b + 1.2, R.b - 1.2):
        for s in np.arange(-R.a + 3, R.a - 2, rng.uniform(9, 14)):
            q = R.w(s, t)
            town.add_tree(q[0], q[1], r * rng.uniform(0.8, 1.2), h * rng.uniform(0.85, 1.15))


def _residential(town, R: Rect, rho):
    rng = town.rng
    town.areas.append(Area(R.corners(), 'lawn'))
    rows = 2 if 2 * R.b >= 26 else 1
    depth = 2 * R.b / rows
    for row in range(rows):
        if rows == 1:
            tf, d = (-R.b, 1) if rng.random() < 0.5 else (R.b, -1)
        else:
            tf, d = (-R.b, 1) if row == 0 else (R.b, -1)
        s = -R.a
        bounds = [s]
        while s < R.a - 8:
            lw = rng.uniform(13, 22)
            if R.a - (s + lw) < 9:
                lw = R.a - s
            _house_lot(town, R, s, s + lw, tf, d, depth)
            s += lw
            bounds.append(s)
        # lot boundaries: hedges or fences
        tb = tf + d * depth
        for sb in bounds[1:-1]:
            kind = rng.choice(['hedge', 'fence', 'none'], p=[0.45, 0.4, 0.15])
            if kind != 'none':
                town.add_line(R.w([sb, sb], [tf + d * 1.0, tb]), 0.9 if kind == 'hedge' else 0.2,
                              str(kind), 1.6 if kind == 'hedge' else 1.1)
        if rows == 2 and row == 0 and rng.random() < 0.7:
            town.add_line(R.w([-R.a + 0.5, R.a - 0.5], [0.0, 0.0]), 0.9, 'hedge', 1.8)
    _street_trees(town, R, 0.35)


def _house_lot(town, R: Rect, s0, s1, tf, d, depth):
    rng = town.rng
    lw = s1 - s0
    gap = rng.uniform(1.5, 3.2)
    hwid = float(np.clip(lw - 2 * gap, 6, 16))
    setback = rng.uniform(3.0, 6.5)
    hdep = min(rng.uniform(8, 12.5), depth - setback - 3)
    if hdep < 6 or lw < 9:
        return
    sc = (s0 + s1) / 2 + rng.uniform(-1, 1) * max(0.0, (lw - 2 * gap - hwid) / 2)
    tc = tf + d * (setback + hdep / 2)
    x = rng.random()
    style, facade = ((1, town.colour(PLASTER)) if x < 0.6 else (2, town.colour(BRICK)) if x < 0.9
                     else (3, town.colour(TIMBER)))
    x = rng.random()
    roof = 'gable' if x < 0.55 else 'hip' if x < 0.85 else 'flat'
    floors = rng.choice([1, 2, 3], p=[0.4, 0.55, 0.05])
    eave = floors * 2.9 + 0.3
    items = []
    short = min(hwid, hdep)
    if roof == 'flat':
        mat, rc = ('gravel' if rng.random() < 0.5 else 'membrane'), town.colour(FLAT)
        height = eave + 0.5
        for _ in range(rng.integers(0, 3)):
            items.append(RoofItem('unit', rng.uniform(-2, 2), rng.uniform(-1.5, 1.5), rng.uniform(0.8, 1.6),
                                  rng.uniform(0.8, 1.4), rng.uniform(0.5, 1.2)))
    else:
        mat = 'tiles' if rng.random() < 0.8 else 'metal'
        rc = town.colour(TILES if mat == 'tiles' else METAL)
        height = eave + short / 2 * math.tan(math.radians(rng.uniform(25, 42)))
        if rng.random() < 0.25:
            long_ = max(hwid, hdep)
            items.append(RoofItem('solar', rng.uniform(-0.15, 0.15) * long_, short / 4 * rng.choice([-1, 1]),
                                  long_ * rng.uniform(0.4, 0.7), short * 0.3, 0.12))
    ang = R.ang if hwid >= hdep else R.ang + math.pi / 2
    L_, W_ = max(hwid, hdep), min(hwid, hdep)
    if not town.add_building(R.w(sc, tc), ang, L_, W_, roof, mat, rc, facade, style, eave, height, items):
        return
    # garage and driveway on one side
    side = rng.choice([-1, 1])
    sg = sc + side * (hwid / 2 + 2.0)
    if abs(sg - (s0 + s1) / 2) + 1.8 < lw / 2:
        if rng.random() < 0.35:
            gc = R.w(sg, tf + d * (setback + 3.0))
            town.add_building(gc, R.ang, 3.6, 6.0, 'flat', 'membrane', town.colour(FLAT), facade, style,
                              2.6, 2.8)
            tdw = setback
        else:
            tdw = setback + rng.uniform(2, 6)
        town.add_area(R.sub(sg - 1.5, sg + 1.5, tf, tf + d * tdw), 'driveway')
        if rng.random() < 0.4:
            q = R.w(sg, tf + d * (tdw / 2 if tdw > 5 else 2.6))
            town.add_car(q[0], q[1], R.ang + math.pi / 2 + rng.normal(0, 0.05), 0.8, 0.6)
    # back yard
    ty0, ty1 = tc + d * (hdep / 2 + 1.0), tf + d * (depth - 1.0)
    span = (ty1 - ty0) * d
    if span > 6 and rng.random() < 0.15 and lw > 12:
        ps = rng.uniform(-2, 2) + (s0 + s1) / 2
        pt = (ty0 + ty1) / 2
        if town.add_area(R.sub(ps - 4.8, ps + 4.8, pt - 2.8, pt + 2.8), 'pool_rim'):
            town.areas.append(Area(R.sub(ps - 4.0, ps + 4.0, pt - 2.0, pt + 2.0).corners(), 'pool'))
    elif span > 4 and rng.random() < 0.25:
        ss = s0 + 2.5 if rng.random() < 0.5 else s1 - 2.5
        town.add_building(R.w(ss, ty1 - d * 2.0), R.ang, 3.0, 2.4, 'gable' if rng.random() < 0.5 else 'flat',
                          'metal', town.colour(METAL + FLAT), town.colour(TIMBER), 7, 2.0, 2.6)
    for _ in range(rng.integers(0, 4)):
        if span > 2:
            q = R.w(rng.uniform(s0 + 1.5, s1 - 1.5), rng.uniform(min(ty0, ty1), max(ty0, ty1)))
            town.add_tree(q[0], q[1], rng.uniform(1.5, 4.0), rng.uniform(4, 12), rng.random() < 0.2)
    if setback > 4.5 and rng.random() < 0.3:
        q = R.w(rng.uniform(s0 + 2, s1 - 2), tf + d * setback / 2)
        town.add_tree(q[0], q[1], rng.uniform(1.2, 2.5), rng.uniform(3, 7))


def _flat_items(town, L, Wd, big):
    rng = town.rng
    items = []
    for _ in range(min(14, int(rng.integers(1, 3 + int(L * Wd / 150))))):
        lu, lv = rng.uniform(1.2, 4.0), rng.uniform(1.2, 3.0)
        items.append(RoofItem('unit', rng.uniform(-L / 2 + lu / 2 + 1.2, L / 2 - lu / 2 - 1.2),
                              rng.uniform(-Wd / 2 + lv / 2 + 1.2, Wd / 2 - lv / 2 - 1.2), lu, lv,
                              rng.uniform(0.8, 2.8)))
    if big and rng.random() < 0.5:
        items.append(RoofItem('unit', rng.uniform(-L / 4, L / 4), rng.uniform(-Wd / 6, Wd / 6), 4.5, 5.0, 3.4))
    if Wd > 11 and rng.random() < 0.3:
        for k in range(int((Wd - 4) // 3)):
            items.append(RoofItem('solar', rng.uniform(-1, 1), -Wd / 2 + 2.5 + 3 * k, L * 0.55, 1.7, 0.5))
    elif rng.random() < 0.2:
        for k in range(int(L // 6)):
            items.append(RoofItem('skylight', -L / 2 + 3 + 6 * k, 0.0, 2.0, min(4.0, Wd * 0.3), 0.3))
    return items


def _commercial(town, R: Rect, rho):
    rng = town.rng
    town.areas.append(Area(R.corners(), 'paved'))
    n = int(np.clip(int(2 * R.a / rng.uniform(28, 55)), 1, 4))
    cuts = np.sort(np.concatenate([[-R.a, R.a], rng.uniform(-R.a * 0.6, R.a * 0.6, n - 1)]))
    downtown = rho > 0.78
    for p in range(n):
        a, b = cuts[p], cuts[p + 1]
        if b - a < 14:
            continue
        if n > 1 and rng.random() < 0.22:
            _parking(town, R.sub(a + 1, b - 1, -R.b + 1, R.b - 1), rho, area=True)
            continue
        m = rng.uniform(1.5, 5.0, 4)
        sub = R.sub(a + m[0], b - m[1], -R.b + m[2], R.b - m[3])
        if sub.a < 4 or sub.b < 4:
            continue
        x = rng.random()
        if downtown:
            style, fac = ((4, town.colour(GLASS)) if x < 0.45 else (5, town.colour(CONCRETE)) if x < 0.85
                          else (2, town.colour(BRICK)))
            floors = rng.integers(11, 16) if rng.random() < 0.1 else rng.integers(3, 10)
        else:
            style, fac = ((5, town.colour(CONCRETE)) if x < 0.5 else (2, town.colour(BRICK)) if x < 0.8
                          else (6, town.colour(METALWALL)))
            floors = rng.integers(1, 5)
        fh = 3.4 if style != 6 else 4.5
        eave = floors * fh + 0.5
        L_, W_ = 2 * sub.a, 2 * sub.b
        if not downtown and floors <= 2 and rng.random() < 0.25:
            height = eave + min(L_, W_) / 2 * math.tan(math.radians(rng.uniform(12, 22)))
            town.add_building(sub.c, sub.ang, L_, W_, 'gable', 'metal', town.colour(METAL), fac, style,
                              eave, height)
        else:
            items = _flat_items(town, max(L_, W_), min(L_, W_), floors > 4)
            town.add_building(sub.c, sub.ang, L_, W_, 'flat', rng.choice(['gravel', 'membrane']),
                              town.colour(FLAT), fac, style, eave, eave + 0.6, items)
    _street_trees(town, R, 0.4)


def _parking(town, R: Rect, rho, area=True):
    rng = town.rng
    if area:
        town.areas.append(Area(R.corners(), 'asphalt_lot'))
    occ = rng.uniform(0.35, 0.9)
    occ_s = float(np.clip(occ + rng.uniform(-0.3, 0.3), 0.1, 0.95))
    t = -R.b + 0.5
    rows = []
    while t + 5 <= R.b - 0.5:
        rows.append((t, t + 5, 1))
        t += 5
        if t + 6.5 + 5 <= R.b - 0.5:
            rows.append((t + 6.5, t + 11.5, -1))
            t += 11.5 + 1.5
            if t < R.b - 6:
                q = np.arange(-R.a + 3, R.a - 2, 8.0)
                for s in q:
                    if rng.random() < 0.5:
                        p = R.w(s, t - 0.75)
                        town.add_tree(p[0], p[1], rng.uniform(1.5, 2.8), rng.uniform(5, 9))
        else:
            break
    stall = 2.6
    for ta, tb, facing in rows:
        s_edges = np.arange(-R.a + 1, R.a - 1 + 1e-9, stall)
        if len(s_edges) < 2:
            continue
        for s in s_edges:
            town.mark(R.w(s, ta), R.w(s, tb), 0.12, 0.95)
        back = ta if facing > 0 else tb
        town.mark(R.w(s_edges[0], back), R.w(s_edges[-1], back), 0.12, 0.95)
        for s in s_edges[:-1] + stall / 2:
            q = R.w(s + rng.normal(0, 0.12), (ta + tb) / 2 + rng.normal(0, 0.15))
            town.add_car(q[0], q[1], R.ang + math.pi / 2 + (0 if rng.random() < 0.5 else math.pi)
                         + rng.normal(0, 0.04), occ, occ_s, big=rng.random() < 0.03)


def _park(town, R: Rect, rho):
    rng = town.rng
    town.areas.append(Area(R.corners(), 'lawn'))
    for axis in range(rng.integers(1, 3)):
        k = np.linspace(-1, 1, 12)
        wob = rng.uniform(-0.3, 0.3) * np.sin(np.pi * k * rng.uniform(0.8, 1.6) + rng.uniform(0, 7))
        if axis == 0:
            pts = R.w(k * R.a, wob * R.b)
        else:
            pts = R.w(wob * R.a * 0.5, k * R.b)
        town.lines.append(Line(pts, float(rng.uniform(2.0, 3.0)), 'path'))
    if R.a > 25 and R.b > 20 and rng.random() < 0.35:
        r = min(16.0, R.b * 0.55)
        town.add_pond(R.w(rng.uniform(-R.a / 3, R.a / 3), rng.uniform(-R.b / 4, R.b / 4)), r)
    if rng.random() < 0.25:
        s, t = rng.uniform(-R.a / 2, R.a / 2), rng.uniform(-R.b / 2, R.b / 2)
        town.areas.append(Area(R.sub(s - 6, s + 6, t - 4, t + 4).corners(), 'sand'))
    n = int(4 * R.a * R.b / 110)
    cl = R.w(rng.uniform(-R.a, R.a, 5), rng.uniform(-R.b, R.b, 5))
    for _ in range(n):
        q = cl[rng.integers(len(cl))] + rng.normal(0, 9, 2)
        loc = q - R.c
        ca, sa = math.cos(R.ang), math.sin(R.ang)
        if abs(loc[0] * ca + loc[1] * sa) < R.a - 2 and abs(-loc[0] * sa + loc[1] * ca) < R.b - 2:
            town.add_tree(q[0], q[1], rng.uniform(2.0, 5.0), rng.uniform(6, 17), rng.random() < 0.15)


def _field(town, R: Rect, rho):
    rng = town.rng
    n = int(rng.integers(1, 5))
    along = rng.random() < 0.7
    length = 2 * R.a if along else 2 * R.b
    cuts = np.sort(np.concatenate([[0, length], rng.uniform(0.15, 0.85, n - 1) * length]))
    kinds = list(CROPS)
    farm = rho > 0.12 and rng.random() < 0.15 and R.a > 30 and R.b > 22
    for k in range(n):
        a, b = cuts[k] + 1.5, cuts[k + 1] - 1.5
        if b - a < 6:
            continue
        if along:
            sub = R.sub(-R.a + a, -R.a + b, -R.b + 0.5, R.b - 0.5)
        else:
            sub = R.sub(-R.a + 0.5, R.a - 0.5, -R.b + a, -R.b + b)
        if farm and k == 0:
            _farm(town, sub)
            continue
        corners = sub.corners()
        if rng.random() < 0.3:      # a cut corner: not every field is a rectangle
            ci = rng.integers(4)
            nb = corners[(ci + 1) % 4] - corners[ci]
            corners = np.insert(corners, ci + 1, corners[ci] + nb * rng.uniform(0.2, 0.5), axis=0)
            corners[ci] = corners[ci] + (corners[(ci - 1) % 5] - corners[ci]) * rng.uniform(0.2, 0.5)
        kind = kinds[rng.integers(len(kinds))]
        ra = sub.ang + (0 if rng.random() < 0.75 else math.pi / 2) + rng.normal(0, 0.02)
        town.fields.append(Field(corners, float(ra), float(rng.uniform(0.8, 2.6)), float(rng.uniform(18, 26)),
                                 kind, NEXT_SEASON[kind] if rng.random() < 0.8 else kind,
                                 float(rng.uniform(0.88, 1.12))))
        if k < n - 1 and rng.random() < 0.4:     # hedgerow on the boundary to the next strip
            for s in np.arange(2, (2 * R.b if along else 2 * R.a) - 2, rng.uniform(5, 9)):
                q = (R.w(-R.a + cuts[k + 1], -R.b + s) if along else R.w(-R.a + s, -R.b + cuts[k + 1]))
                q = q + rng.normal(0, 0.7, 2)
                town.add_tree(q[0], q[1], rng.uniform(2.0, 4.0), rng.uniform(6, 14))
        elif k < n - 1 and rng.random() < 0.35:
            ends = (R.w([-R.a + cuts[k + 1]] * 2, [-R.b + 1, R.b - 1]) if along
                    else R.w([-R.a + 1, R.a - 1], [-R.b + cuts[k + 1]] * 2))
            town.add_line(ends, 3.0, 'track')


def _farm(town, R: Rect):
    rng = town.rng
    town.areas.append(Area(R.corners(), 'yard_dirt'))
    L_, W_ = min(2 * R.a - 6, rng.uniform(20, 40)), min(2 * R.b - 6, rng.uniform(11, 18))
    if L_ > 8 and W_ > 6:
        eave = rng.uniform(4, 6)
        town.add_building(R.w(-R.a + 3 + L_ / 2, 0), R.ang, L_, W_, 'gable', 'metal', town.colour(METAL),
                          town.colour(METALWALL), 6, eave, eave + W_ / 2 * math.tan(math.radians(18)))
    for _ in range(rng.integers(0, 3)):
        q = R.w(rng.uniform(-R.a + 3, R.a - 3), rng.uniform(-R.b + 3, R.b - 3))
        town.add_car(q[0], q[1], rng.uniform(0, 2 * np.pi), 0.7, 0.7, big=rng.random() < 0.5)


def _forest(town, R: Rect, rho):
    rng = town.rng
    town.areas.append(Area(R.corners(), 'forest_floor'))
    sp = rng.uniform(4.5, 6.0)
    con = rng.random() < 0.4
    for s in np.arange(-R.a + 2, R.a - 1, sp):
        for t in np.arange(-R.b + 2, R.b - 1, sp):
            if rng.random() < 0.08:
                continue
            q = R.w(s + rng.uniform(-1.6, 1.6), t + rng.uniform(-1.6, 1.6))
            town.add_tree(q[0], q[1], rng.uniform(2.4, 4.2), rng.uniform(12, 24), con and rng.random() < 0.8)


def _meadow(town, R: Rect, rho):
    rng = town.rng
    for _ in range(int(4 * R.a * R.b / 700)):
        q = R.w(rng.uniform(-R.a, R.a), rng.uniform(-R.b, R.b))
        if rng.random() < 0.5:
            town.add_tree(q[0], q[1], rng.uniform(2.5, 5.0), rng.uniform(7, 15))
        else:
            town.add_tree(q[0], q[1], rng.uniform(0.9, 1.8), rng.uniform(1.5, 3.0))


_FILLERS = {'residential': _residential, 'commercial': _commercial, 'parking': _parking, 'park': _park,
            'field': _field, 'forest': _forest, 'meadow': _meadow}


def fill_block(town, kind: str, R: Rect, rho: float) -> None:
    """Fill block ``R`` (an oriented rectangle inside its roads) with contents of ``kind`` at density ``rho``."""
    _FILLERS[kind](town, R, rho)


__all__ = ['fill_block']
