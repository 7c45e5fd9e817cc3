"""Builds a :class:`TownLayout` from a :class:`TownSpec`: the water, the road grid and its blocks.

All randomness comes from one seeded generator drawn in a fixed order, so a spec always gives the same
town; the water (``water.py``), the roads (``streets.py``) and the block contents (``blocks.py``) draw
from the same generator.
"""
from __future__ import annotations

import math

import numpy as np

from .blocks import fill_block
from .layout import (Area, Building, Cars, Field, Line, LayoutIndex, Markings, Rect, Road, Terrain, TownLayout,
                     Trees, WaterBody, densify, rect_corners, seg_dist)
from .palette import CAR_COLOURS, CAR_P
from .spec import TownSpec
from .streets import line_roads, organic_road
from .textures import value_noise_at
from .water import in_open_area, make_open_areas, make_water

_URBAN = ('residential', 'commercial', 'parking', 'park')


class LayoutBuilder:
    """Builds a :class:`TownLayout`; all randomness comes from one seeded generator, in a fixed order.

    ``repetitive``: blocks on a regular grid, urban ones all residential and rural ones all fields,
    every block of a kind filled from the same seed, so the town repeats itself.  ``open_fraction``:
    a lake and an empty meadow, each covering half that share of the map, that no road or block
    enters.  Both are hard cases for a localizer (``hard_cases.py``); the defaults build the
    ordinary town.
    """

    def __init__(self, spec: TownSpec, *, repetitive: bool = False, open_fraction: float = 0.0):
        if not 0.0 <= open_fraction <= 0.5:
            raise ValueError(f"open_fraction must be in [0, 0.5], got {open_fraction!r}")
        self.spec = spec
        self.repetitive = bool(repetitive)
        self.open_fraction = float(open_fraction)
        self.open_areas: list[tuple[float, float, float, str]] = []   # (x, y, radius, 'water' | 'bare')
        self.W = spec.extent_m
        self.rng = np.random.default_rng([int(spec.seed), 0x70776E])
        rng = self.rng
        W = self.W
        self.C = np.array([W / 2, W / 2]) + rng.uniform(-0.08, 0.08, 2) * W
        self.terrain = Terrain(seed=int(spec.seed) * 7 + 3, centre=(float(self.C[0]), float(self.C[1])),
                               tilt=tuple(float(t) for t in rng.normal(0, 0.0025, 2)),
                               amplitudes=tuple(a * float(rng.uniform(0.7, 1.3)) for a in (1.8, 0.8, 0.25)))
        self.theta = float(rng.uniform(-0.45, 0.45))
        self.U = np.array([math.cos(self.theta), math.sin(self.theta)])
        self.V = np.array([-math.sin(self.theta), math.cos(self.theta)])
        self.R = float(np.clip(0.45 * W, 60, 1300))
        self.centres = [(self.C, self.R)]
        for _ in range(int(W // 1500)):
            self.centres.append((rng.uniform(0.1, 0.9, 2) * W, float(rng.uniform(220, 420))))
        self.buildings: list[Building] = []
        self.trees: list[tuple] = []
        self.cars: list[tuple] = []
        self.fields: list[Field] = []
        self.areas: list[Area] = []
        self.lines: list[Line] = []
        self.water: list[WaterBody] = []
        self.roads: list[Road] = []
        self.marks: list[tuple] = []
        self.obstacles: list[tuple[np.ndarray, float]] = []    # polylines objects keep clear of
        self.circles: list[tuple[np.ndarray, float]] = []      # round obstacles (ponds)

    # -- helpers
    def gw(self, u, v) -> np.ndarray:
        return self.C + np.multiply.outer(u, self.U) + np.multiply.outer(v, self.V)

    def density(self, p) -> float:
        p = np.asarray(p, float)
        d = max(math.exp(-(np.hypot(*(p - c)) / r) ** 2) for c, r in self.centres)
        return d + 0.3 * (float(value_noise_at(p[0], p[1], 170.0, self.spec.seed + 7)) - 0.5)

    def in_map(self, pts, margin=20.0) -> bool:
        pts = np.atleast_2d(pts)
        return bool(pts[:, 0].max() > -margin and pts[:, 0].min() < self.W + margin
                    and pts[:, 1].max() > -margin and pts[:, 1].min() < self.W + margin)

    def clear(self, pts, margin: float) -> np.ndarray:
        pts = np.atleast_2d(np.asarray(pts, float))
        ok = np.ones(len(pts), bool)
        for poly, half in self.obstacles:
            lo, hi = poly.min(0) - half - margin, poly.max(0) + half + margin
            near = np.all((pts > lo) & (pts < hi), 1) & ok
            if near.any():
                ok[near] = seg_dist(pts[near], poly) > half + margin
        for c, r in self.circles:
            ok &= np.hypot(*(pts - c).T) > r + margin
        return ok

    def colour(self, palette, jitter=0.06) -> tuple[int, int, int]:
        c = np.asarray(palette[self.rng.integers(len(palette))], float)
        c = c * self.rng.uniform(1 - jitter, 1 + jitter) * self.rng.uniform(1 - jitter / 2, 1 + jitter / 2, 3)
        return tuple(int(v) for v in np.clip(c, 0, 255))

    def add_tree(self, x, y, r, h, conifer=False):
        if not self.clear([(x, y)], r * 0.6)[0]:
            return
        rng = self.rng
        if conifer:
            c = np.array([36, 62, 42]) * rng.uniform(0.85, 1.15, 3)
            ca = c
        else:
            c = np.array([rng.uniform(42, 72), rng.uniform(72, 112), rng.uniform(30, 56)])
            pal = np.array([(150, 112, 42), (172, 92, 40), (122, 102, 52), (92, 94, 46), (70, 96, 44)])
            ca = pal[rng.integers(len(pal))] * rng.uniform(0.85, 1.15, 3)
        self.trees.append((x, y, r, h, 0.0, *np.clip(c, 0, 255), *np.clip(ca, 0, 255), conifer))   # z: _finish

    def add_car(self, x, y, ang, occ_a, occ_s, big=False):
        rng = self.rng
        L = rng.uniform(6.5, 9.0) if big else rng.uniform(4.1, 4.9)
        Wd = 2.4 if big else rng.uniform(1.75, 1.95)
        H = rng.uniform(2.6, 3.2) if big else rng.uniform(1.4, 1.6)
        col = CAR_COLOURS[rng.choice(len(CAR_COLOURS), p=CAR_P / CAR_P.sum())] * rng.uniform(0.9, 1.1)
        pa = rng.random() < occ_a
        ps = pa if rng.random() < 0.6 else rng.random() < occ_s
        if not (pa or ps) or not self.clear([(x, y)], 1.0)[0]:
            return
        self.cars.append((x, y, ang, L, Wd, H, 0.0, *np.clip(col, 0, 255), pa, ps))    # z: _finish

    def add_building(self, c, ang, length, width, roof, material, roof_colour, facade, style, eave,
                     height, items=()) -> bool:
        if width > length:
            length, width, ang = width, length, ang + math.pi / 2
        for scale in (1.0, 0.8, 0.6):          # near water or the ring road: try a smaller building
            corners = rect_corners(c, ang, length * scale / 2, width * scale / 2)
            if self.clear(np.vstack([corners, [c]]), 0.8).all():
                length, width = length * scale, width * scale
                break
        else:
            return False
        items = [it for it in items if abs(it.u) + it.lu / 2 < length / 2 and abs(it.v) + it.lv / 2 < width / 2]
        base = float(self.terrain.at(corners[:, 0], corners[:, 1]).min())
        self.buildings.append(Building(
            id=len(self.buildings) + 1, centre=(float(c[0]), float(c[1])), angle=float(ang),
            length=float(length), width=float(width), base_z=base, eave_height=float(eave),
            height=float(height), roof=roof, roof_material=material, roof_colour=roof_colour,
            facade_colour=facade, style_id=int(style), items=tuple(items)))
        return True

    def add_line(self, pts, width, material, height=0.0):
        if self.clear(densify(np.asarray(pts, float), 2.0), width / 2 + 0.3).all():
            self.lines.append(Line(np.asarray(pts, float), float(width), material, float(height)))

    def add_area(self, R: 'Rect', material):
        """Small areas (driveways, pools) must not sit in the water or on the ring road."""
        c = R.corners()
        if self.clear(np.vstack([c, [R.c]]), 0.3).all():
            self.areas.append(Area(c, material))
            return True
        return False

    def mark(self, p0, p1, width, bright=1.0):
        n = max(1, int(math.ceil(float(np.hypot(*(np.asarray(p1) - p0))) / 30.0)))   # short pieces: small patches
        for k in range(n):
            a = np.asarray(p0) + (np.asarray(p1) - p0) * (k / n)
            b = np.asarray(p0) + (np.asarray(p1) - p0) * ((k + 1) / n)
            self.marks.append((a[0], a[1], b[0], b[1], width, bright))

    def add_pond(self, c, r):
        rng = self.rng
        phi = np.linspace(0, 2 * np.pi, 40, endpoint=False)
        rad = np.ones_like(phi)
        for k in (2, 3, 5):
            rad += rng.uniform(0.03, 0.12) * np.sin(k * phi + rng.uniform(0, 7))
        rad *= r / rad.max()
        poly = np.stack([c[0] + rad * np.cos(phi), c[1] + rad * np.sin(phi)], 1)
        level = float(self.terrain.at(poly[:, 0], poly[:, 1]).min()) - 1.0
        self.water.append(WaterBody('pond', poly, 0.0, level, bank=3.0))
        self.circles.append((np.asarray(c, float), float(r) + 3.0))

    # -- grid
    def positions(self, n_main_every=4):
        rng = self.rng
        D = 0.85 * self.W + 80
        s0 = rng.uniform(58, 95)
        first = -rng.uniform(0.35, 0.65) * s0
        pos = [first]
        while pos[-1] < D:
            pos.append(pos[-1] + self._spacing(pos[-1]))
        while pos[0] > -D:
            pos.insert(0, pos[0] - self._spacing(pos[0]))
        pos = np.array(pos)
        k0 = int(np.argmin(np.abs(pos - first)))
        phase = int(rng.integers(n_main_every))
        main = np.array([(k - k0 + phase) % n_main_every == 0 for k in range(len(pos))])
        return pos, main

    def _spacing(self, pos: float) -> float:
        if self.repetitive:
            return 80.0
        return self.rng.uniform(55, 95) if abs(pos) < self.R * 1.1 else self.rng.uniform(110, 230)

    def build(self) -> TownLayout:
        rng = self.rng
        make_water(self)
        if self.open_fraction > 0:
            make_open_areas(self)
        up, umain = self.positions()
        vp, vmain = self.positions()
        nu, nv = len(up), len(vp)
        # per-line widths
        uw = [rng.uniform(10.5, 12.5) if m else rng.uniform(6.4, 7.6) for m in umain]
        vw = [rng.uniform(10.5, 12.5) if m else rng.uniform(6.4, 7.6) for m in vmain]
        types = np.full((nu - 1, nv - 1), None, dtype=object)
        rho = np.zeros((nu - 1, nv - 1))
        for i in range(nu - 1):
            for j in range(nv - 1):
                corners = self.gw(np.array([up[i], up[i + 1], up[i + 1], up[i]]),
                                  np.array([vp[j], vp[j], vp[j + 1], vp[j + 1]]))
                if not self.in_map(corners):
                    continue
                p = self.gw((up[i] + up[i + 1]) / 2, (vp[j] + vp[j + 1]) / 2)
                rho[i, j] = r = self.density(p)
                x = rng.random()
                if r > 0.78:
                    t = 'commercial' if x < 0.62 else 'parking' if x < 0.78 else 'park' if x < 0.88 else 'residential'
                elif r > 0.5:
                    t = 'residential' if x < 0.72 else 'commercial' if x < 0.82 else 'park' if x < 0.91 else 'parking'
                elif r > 0.33:
                    t = 'residential' if x < 0.55 else 'field' if x < 0.85 else 'park'
                else:
                    t = 'field' if x < 0.72 else 'forest' if x < 0.88 else 'meadow'
                if self.repetitive:
                    t = 'residential' if r > 0.33 else 'field'
                types[i, j] = t

        def urban(i, j):
            return 0 <= i < nu - 1 and 0 <= j < nv - 1 and types[i, j] in _URBAN

        def seg_ok(p0, p1, half):
            if not self.in_map(np.array([p0, p1]), 60):
                return False
            n = max(2, int(np.hypot(*(p1 - p0)) / 5))
            pts = p0 + np.linspace(0, 1, n)[:, None] * (p1 - p0)
            return bool(self.clear(pts, half + 2.0).all())

        # seg_u[i][j]: road along u = up[i] between vp[j] and vp[j+1]; seg_v[j][i] likewise
        seg_u = [[None] * (nv - 1) for _ in range(nu)]
        seg_v = [[None] * (nu - 1) for _ in range(nv)]
        for i in range(nu):
            for j in range(nv - 1):
                adj = urban(i - 1, j) or urban(i, j)
                if not (adj or umain[i]):
                    continue
                kind = 'main' if umain[i] and adj else 'country' if umain[i] else 'street'
                w = 6.5 if kind == 'country' else uw[i]
                if seg_ok(self.gw(up[i], vp[j]), self.gw(up[i], vp[j + 1]), w / 2):
                    seg_u[i][j] = (kind, w, {'main': 3.0, 'street': 2.0, 'country': 0.0}[kind])
        for j in range(nv):
            for i in range(nu - 1):
                adj = urban(i, j - 1) or urban(i, j)
                if not (adj or vmain[j]):
                    continue
                kind = 'main' if vmain[j] and adj else 'country' if vmain[j] else 'street'
                w = 6.5 if kind == 'country' else vw[j]
                if seg_ok(self.gw(up[i], vp[j]), self.gw(up[i + 1], vp[j]), w / 2):
                    seg_v[j][i] = (kind, w, {'main': 3.0, 'street': 2.0, 'country': 0.0}[kind])

        def ext(s):
            return 0.0 if s is None else s[1] / 2 + s[2]

        # node half-extent of the crossing road, seen from each line
        def trim_u(i, j):      # at node (i, j) for a road along u-line i
            return max(ext(seg_v[j][i - 1]) if i > 0 else 0.0, ext(seg_v[j][i]) if i < nu - 1 else 0.0)

        def trim_v(j, i):
            return max(ext(seg_u[i][j - 1]) if j > 0 else 0.0, ext(seg_u[i][j]) if j < nv - 1 else 0.0)

        grid_segs = []      # (p0, p1, half extent) for the organic road's marking trims
        for i in range(nu):
            line_roads(self, [seg_u[i][j] for j in range(nv - 1)],
                       lambda j, i=i: self.gw(up[i], vp[j]),
                       lambda j, i=i: trim_u(i, j), grid_segs)
        for j in range(nv):
            line_roads(self, [seg_v[j][i] for i in range(nu - 1)],
                       lambda i, j=j: self.gw(up[i], vp[j]),
                       lambda i, j=j: trim_v(j, i), grid_segs)
        organic_road(self, grid_segs)

        for i in range(nu - 1):
            for j in range(nv - 1):
                t = types[i, j]
                if t is None:
                    continue
                ins = [ext(seg_u[i][j]), ext(seg_u[i + 1][j]), ext(seg_v[j][i]), ext(seg_v[j + 1][i])]
                ins = [x + 0.5 if x > 0 else 1.5 for x in ins]
                u0, u1 = up[i] + ins[0], up[i + 1] - ins[1]
                v0, v1 = vp[j] + ins[2], vp[j + 1] - ins[3]
                if u1 - u0 < 10 or v1 - v0 < 10:
                    continue
                c = self.gw((u0 + u1) / 2, (v0 + v1) / 2)
                if u1 - u0 >= v1 - v0:
                    R = Rect(c, self.theta, (u1 - u0) / 2, (v1 - v0) / 2)
                else:
                    R = Rect(c, self.theta + math.pi / 2, (v1 - v0) / 2, (u1 - u0) / 2)
                if in_open_area(self, R):
                    continue
                if self.repetitive:     # every block of a kind draws the same contents
                    kind = _URBAN.index(t) if t in _URBAN else len(_URBAN)
                    self.rng = np.random.default_rng([int(self.spec.seed), 0x8E9E47, kind])
                fill_block(self, t, R, rho[i, j])
        return self._finish()

    def _finish(self) -> TownLayout:
        tr = np.array([t[:11] for t in self.trees], np.float64).reshape(-1, 11)
        tr[:, 4] = self.terrain.at(tr[:, 0], tr[:, 1])           # ground under each object, in one pass
        con = np.array([bool(t[11]) for t in self.trees], bool)
        trees = Trees(xy=tr[:, 0:2].copy(), radius=tr[:, 2].copy(), height=tr[:, 3].copy(), base_z=tr[:, 4].copy(),
                      colour=tr[:, 5:8].astype(np.uint8), autumn_colour=tr[:, 8:11].astype(np.uint8), conifer=con)
        cr = np.array([c[:10] for c in self.cars], np.float64).reshape(-1, 10)
        cr[:, 6] = self.terrain.at(cr[:, 0], cr[:, 1])
        pres = np.array([c[10:12] for c in self.cars], bool).reshape(-1, 2)
        cars = Cars(xy=cr[:, 0:2].copy(), angle=cr[:, 2].copy(), length=cr[:, 3].copy(), width=cr[:, 4].copy(),
                    height=cr[:, 5].copy(), base_z=cr[:, 6].copy(), colour=cr[:, 7:10].astype(np.uint8),
                    present=pres)
        mk = np.array(self.marks, np.float64).reshape(-1, 6)
        marks = Markings(segments=mk[:, :4].copy(), widths=mk[:, 4].copy(), brightness=mk[:, 5].copy())

        def bb(pts, pad=0.0):
            pts = np.asarray(pts)
            return [pts[:, 0].min() - pad, pts[:, 1].min() - pad, pts[:, 0].max() + pad, pts[:, 1].max() + pad]

        def arr(rows):
            return np.array(rows, np.float64).reshape(-1, 4)

        mseg = mk[:, :4]
        index = LayoutIndex(
            roads=arr([bb(r.points, r.width / 2 + r.sidewalk + r.curb + 1.0) for r in self.roads]),
            marks=np.stack([np.minimum(mseg[:, 0], mseg[:, 2]) - 1, np.minimum(mseg[:, 1], mseg[:, 3]) - 1,
                            np.maximum(mseg[:, 0], mseg[:, 2]) + 1, np.maximum(mseg[:, 1], mseg[:, 3]) + 1], 1),
            areas=arr([bb(a.polygon, 0.5) for a in self.areas]),
            lines=arr([bb(ln.points, ln.width + 0.5) for ln in self.lines]),
            fields=arr([bb(f.polygon, 0.5) for f in self.fields]),
            water=arr([bb(w.points, w.width / 2 + w.bank + 1.0) for w in self.water]),
            buildings=arr([bb(b.footprint, 0.5) for b in self.buildings]),
            trees=np.stack([trees.xy[:, 0] - 1.4 * trees.radius - 0.5, trees.xy[:, 1] - 1.4 * trees.radius - 0.5,
                            trees.xy[:, 0] + 1.4 * trees.radius + 0.5, trees.xy[:, 1] + 1.4 * trees.radius + 0.5], 1),
            cars=np.stack([cars.xy[:, 0] - cars.length, cars.xy[:, 1] - cars.length,
                           cars.xy[:, 0] + cars.length, cars.xy[:, 1] + cars.length], 1),
        )
        tops = [0.0]
        tops += [b.base_z + b.height + max([it.height for it in b.items], default=0.0) + 0.5
                 for b in self.buildings]
        if len(trees.height):
            tops.append(float((trees.base_z + trees.height).max()))
        if len(cars.height):
            tops.append(float((cars.base_z + cars.height).max()))
        lb = self.terrain.lower_bound(1.2 * self.W)
        bottom = min([lb] + [w.level for w in self.water])
        top = max(max(tops), -lb)
        return TownLayout(spec=self.spec, terrain=self.terrain, centre=(float(self.C[0]), float(self.C[1])),
                          grid_angle=self.theta, roads=tuple(self.roads), markings=marks,
                          buildings=tuple(self.buildings), trees=trees, cars=cars, fields=tuple(self.fields),
                          areas=tuple(self.areas), lines=tuple(self.lines), water=tuple(self.water),
                          top_z=float(top), bottom_z=float(bottom), index=index,
                          open_areas=tuple(self.open_areas))


def make_layout(spec: TownSpec, *, repetitive: bool = False, open_fraction: float = 0.0) -> TownLayout:
    """The vector description of the town for ``spec`` (deterministic in ``spec.seed``); see
    :class:`LayoutBuilder` for ``repetitive`` and ``open_fraction``."""
    return LayoutBuilder(spec, repetitive=repetitive, open_fraction=open_fraction).build()


__all__ = ['LayoutBuilder', 'make_layout']
