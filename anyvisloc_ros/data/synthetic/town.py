"""Deterministic procedural town: the project's own test bed and demo scene (no third-party data).

* :func:`make_layout` builds the vector description of a town from a seed: a road grid with arterial
  roads, lane markings, sidewalks and crossings, an organic ring road, buildings with real heights and
  flat / gable / hip roofs, trees, crop fields, parking lots with cars, a river or pond.
* :func:`rasterize` turns any window of it into an RGB orthophoto, a height field and a facade raster
  at the GSD of a mode (``'aerial'`` or ``'satellite'``), with hill shading and cast shadows computed
  from the height field for that mode's sun.
* :func:`generate_town` writes an AnyVisLoc scene folder with both modes, block by block, so a
  20000 x 20000 px map is produced in bounded memory.

Geometry lives in the AnyVisLoc scene-local frame (x east, y south, metres), whose origin is the centre
of aerial pixel (0, 0).  Textures are functions of world coordinates (``textures.py``) and every object
is drawn from the same fixed-point vertices in every window, so a block-wise render equals the
whole-map render exactly.

Satellite misregistration: satellite pixel (r, c) shows the world at local
``(c * satellite_gsd, r * satellite_gsd) + satellite_shift_m`` while the reference JSON states
``(c * satellite_gsd, r * satellite_gsd)``; the shift is recorded in the ``synthetic`` JSON block.
"""
from __future__ import annotations

import dataclasses
import math
import struct
import zlib
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import cv2
import numpy as np

from anyvisloc_ros.data.anyvisloc import MapMode, write_reference
from anyvisloc_ros.data.synthetic.textures import (hash01, pixel_grain, stripe, value_noise,
                                                     value_noise_at)

GENERATOR_VERSION = 1
MODES = ('aerial', 'satellite')
_SHIFT = 4                  # OpenCV sub-pixel bits for all vertices
_FP = 1 << _SHIFT

# Facade styles: the id is stored in ``<mode>_facade_style.png``; the table goes to the JSON.
FACADE_STYLES = {
    1: {'name': 'plaster_house', 'floor_height_m': 2.9, 'window_spacing_m': 2.8, 'window_size_m': [1.1, 1.3]},
    2: {'name': 'brick_house', 'floor_height_m': 2.9, 'window_spacing_m': 2.6, 'window_size_m': [1.0, 1.4]},
    3: {'name': 'timber_house', 'floor_height_m': 2.8, 'window_spacing_m': 3.0, 'window_size_m': [0.9, 1.2]},
    4: {'name': 'office_glass', 'floor_height_m': 3.4, 'window_spacing_m': 1.5, 'window_size_m': [1.4, 2.6]},
    5: {'name': 'concrete_block', 'floor_height_m': 3.2, 'window_spacing_m': 2.4, 'window_size_m': [1.4, 1.5]},
    6: {'name': 'industrial_metal', 'floor_height_m': 4.5, 'window_spacing_m': 6.0, 'window_size_m': [2.0, 1.0]},
    7: {'name': 'shed', 'floor_height_m': 2.4, 'window_spacing_m': 0.0, 'window_size_m': [0.0, 0.0]},
}


# --------------------------------------------------------------------------------------------- spec

def _int_ratio(num: float, den: float, num_name: str, den_name: str) -> int:
    k = num / den
    if k < 1 - 1e-9 or abs(k - round(k)) > 1e-6:
        raise ValueError(f"TownSpec.{num_name} ({num}) must be an integer multiple of TownSpec.{den_name} "
                         f"({den}): each DSM pixel covers k x k map pixels")
    return int(round(k))


@dataclass(frozen=True)
class TownSpec:
    seed: int = 0
    size_px: int = 2048            # aerial map is size_px x size_px
    gsd: float = 0.25              # aerial map metres/pixel
    dsm_gsd: float = 0.5           # aerial DSM ("fine")
    satellite_gsd: float = 0.4     # 0.3-0.5 m, as in the paper
    satellite_dsm_gsd: float = 30.0
    satellite_shift_m: tuple[float, float] | None = None   # None = seeded random of 1.3-2.7 m
    scene_id: str = 'L01'
    # Sun (azimuth clockwise from north, elevation), degrees.  The satellite's sun differs so its
    # shadows differ from the aerial ones.
    aerial_sun_deg: tuple[float, float] = (225.0, 52.0)
    satellite_sun_deg: tuple[float, float] = (160.0, 38.0)

    def __post_init__(self):
        if not isinstance(self.seed, (int, np.integer)) or self.seed < 0:
            raise ValueError(f"TownSpec.seed must be a non-negative integer, got {self.seed!r}")
        if int(self.size_px) < 32:
            raise ValueError(f"TownSpec.size_px must be >= 32, got {self.size_px}")
        for name in ('gsd', 'dsm_gsd', 'satellite_gsd', 'satellite_dsm_gsd'):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"TownSpec.{name} must be a positive number, got {v!r}")
        _int_ratio(self.dsm_gsd, self.gsd, 'dsm_gsd', 'gsd')
        _int_ratio(self.satellite_dsm_gsd, self.satellite_gsd, 'satellite_dsm_gsd', 'satellite_gsd')
        for name in ('aerial_sun_deg', 'satellite_sun_deg'):
            az, el = getattr(self, name)
            if not (5.0 <= el <= 85.0):
                raise ValueError(f"TownSpec.{name}: elevation must be in [5, 85] degrees, got {el}")
        if self.satellite_shift_m is not None and len(self.satellite_shift_m) != 2:
            raise ValueError(f"TownSpec.satellite_shift_m must be (dx, dy) metres, got {self.satellite_shift_m!r}")

    @property
    def extent_m(self) -> float:
        return self.size_px * self.gsd

    def mode_gsd(self, mode: str) -> float:
        return self.gsd if _check_mode(mode) == 'aerial' else self.satellite_gsd

    def mode_dsm_gsd(self, mode: str) -> float:
        return self.dsm_gsd if _check_mode(mode) == 'aerial' else self.satellite_dsm_gsd

    def dsm_factor(self, mode: str) -> int:
        return int(round(self.mode_dsm_gsd(mode) / self.mode_gsd(mode)))

    def mode_size_px(self, mode: str) -> int:
        if _check_mode(mode) == 'aerial':
            return int(self.size_px)
        return max(1, int(round(self.extent_m / self.satellite_gsd)))

    def resolved_shift(self) -> tuple[float, float]:
        """The satellite misregistration (dx east, dy south) in metres."""
        if self.satellite_shift_m is not None:
            return float(self.satellite_shift_m[0]), float(self.satellite_shift_m[1])
        rng = np.random.default_rng([int(self.seed), 0x5A7E])
        mag, ang = rng.uniform(1.3, 2.7), rng.uniform(0, 2 * np.pi)
        return round(float(mag * np.cos(ang)), 4), round(float(mag * np.sin(ang)), 4)

    def mode_offset(self, mode: str) -> tuple[float, float]:
        return (0.0, 0.0) if _check_mode(mode) == 'aerial' else self.resolved_shift()

    def mode_sun(self, mode: str) -> tuple[float, float]:
        return self.aerial_sun_deg if _check_mode(mode) == 'aerial' else self.satellite_sun_deg


def _check_mode(mode: str) -> str:
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
    return mode


# ------------------------------------------------------------------------------------------- layout

@dataclass(frozen=True)
class Terrain:
    """Gentle relief: a tilt plus three octaves of value noise (metres)."""

    seed: int
    centre: tuple[float, float]
    tilt: tuple[float, float]                      # dz/dx, dz/dy
    scales: tuple[float, ...] = (190.0, 63.0, 17.0)
    amplitudes: tuple[float, ...] = (1.8, 0.8, 0.25)

    def grid(self, xs: np.ndarray, ys: np.ndarray) -> np.ndarray:
        z = (self.tilt[0] * (xs - self.centre[0]))[None, :].astype(np.float32) \
            + (self.tilt[1] * (ys - self.centre[1]))[:, None].astype(np.float32)
        for k, (s, a) in enumerate(zip(self.scales, self.amplitudes)):
            z = z + np.float32(2 * a) * (value_noise(xs, ys, s, self.seed + 101 + k) - np.float32(0.5))
        return z

    def at(self, x, y) -> np.ndarray:
        x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
        z = (self.tilt[0] * (x - self.centre[0]) + self.tilt[1] * (y - self.centre[1])).astype(np.float32)
        for k, (s, a) in enumerate(zip(self.scales, self.amplitudes)):
            z = z + np.float32(2 * a) * (value_noise_at(x, y, s, self.seed + 101 + k) - np.float32(0.5))
        return z

    def lower_bound(self, radius: float) -> float:
        return -sum(self.amplitudes) - math.hypot(*self.tilt) * radius


@dataclass(frozen=True, eq=False)
class Road:
    points: np.ndarray          # (N, 2) centre line, local metres
    width: float                # asphalt width (m)
    sidewalk: float             # sidewalk width on each side (0: none)
    kind: str                   # 'main' | 'street' | 'country'
    curb: float = 0.3


@dataclass(frozen=True, eq=False)
class Markings:
    """Paint on the roads and parking lots, one straight stroke per row."""

    segments: np.ndarray        # (M, 4) x0, y0, x1, y1
    widths: np.ndarray          # (M,) metres
    brightness: np.ndarray      # (M,) 0-1 (worn paint is darker)


@dataclass(frozen=True, eq=False)
class Area:
    polygon: np.ndarray         # (N, 2)
    material: str               # one of _AREA_ORDER


@dataclass(frozen=True, eq=False)
class Line:
    points: np.ndarray          # (N, 2)
    width: float
    material: str               # 'track' | 'path' | 'hedge' | 'fence'
    height: float = 0.0         # above ground, in the DSM


@dataclass(frozen=True)
class RoofItem:
    kind: str                   # 'unit' (HVAC, lift housing) | 'solar' | 'skylight'
    u: float                    # centre along the building's long axis (m, building frame)
    v: float                    # centre across it
    lu: float
    lv: float
    height: float               # above the roof surface


@dataclass(frozen=True, eq=False)
class Building:
    id: int
    centre: tuple[float, float]
    angle: float                # direction of the long axis (rad, from +x towards +y)
    length: float               # along the long axis (>= width)
    width: float
    base_z: float               # ground level under the building
    eave_height: float          # above base_z
    height: float               # roof top above base_z (ridge for pitched roofs)
    roof: str                   # 'flat' | 'gable' | 'hip'
    roof_material: str          # 'tiles' | 'metal' | 'membrane' | 'gravel'
    roof_colour: tuple[int, int, int]
    facade_colour: tuple[int, int, int]
    style_id: int               # key of FACADE_STYLES
    items: tuple[RoofItem, ...] = ()

    @property
    def footprint(self) -> np.ndarray:
        return _rect_corners(self.centre, self.angle, self.length / 2, self.width / 2)


@dataclass(frozen=True, eq=False)
class Trees:
    xy: np.ndarray              # (N, 2)
    radius: np.ndarray          # (N,) crown radius (m)
    height: np.ndarray          # (N,) top above ground (m)
    base_z: np.ndarray          # (N,)
    colour: np.ndarray          # (N, 3) uint8, summer
    autumn_colour: np.ndarray   # (N, 3) uint8
    conifer: np.ndarray         # (N,) bool


@dataclass(frozen=True, eq=False)
class Cars:
    xy: np.ndarray              # (N, 2)
    angle: np.ndarray           # (N,) heading (rad)
    length: np.ndarray
    width: np.ndarray
    height: np.ndarray
    base_z: np.ndarray
    colour: np.ndarray          # (N, 3) uint8
    present: np.ndarray         # (N, 2) bool: seen in [aerial, satellite] (taken at different times)


@dataclass(frozen=True, eq=False)
class Field:
    polygon: np.ndarray
    row_angle: float            # direction of the crop rows (rad)
    row_spacing: float          # m
    tramline_spacing: float     # m between tractor tramline pairs
    kind: str                   # key of _CROPS, aerial season
    kind_satellite: str         # the satellite image shows another season
    tint: float


@dataclass(frozen=True, eq=False)
class WaterBody:
    kind: str                   # 'river' (points = centre line) | 'pond' (points = polygon)
    points: np.ndarray
    width: float                # river width (0 for ponds)
    level: float                # flat water surface (m)
    bank: float = 4.0           # bank slope width (m)


@dataclass(frozen=True, eq=False)
class _Index:
    """World bounding boxes (x0, y0, x1, y1) per object, to cull objects outside a window."""

    roads: np.ndarray
    marks: np.ndarray
    areas: np.ndarray
    lines: np.ndarray
    fields: np.ndarray
    water: np.ndarray
    buildings: np.ndarray
    trees: np.ndarray
    cars: np.ndarray


@dataclass(frozen=True, eq=False)
class TownLayout:
    spec: TownSpec
    terrain: Terrain
    centre: tuple[float, float]
    grid_angle: float
    roads: tuple[Road, ...]
    markings: Markings
    buildings: tuple[Building, ...]
    trees: Trees
    cars: Cars
    fields: tuple[Field, ...]
    areas: tuple[Area, ...]
    lines: tuple[Line, ...]
    water: tuple[WaterBody, ...]
    top_z: float                # highest DSM value anywhere
    bottom_z: float             # lowest ground or water level anywhere
    index: _Index = field(repr=False)


def _rect_corners(c, ang, a, b) -> np.ndarray:
    ca, sa = math.cos(ang), math.sin(ang)
    A, B = np.array([ca, sa]), np.array([-sa, ca])
    c = np.asarray(c, np.float64)
    return np.array([c - a * A - b * B, c + a * A - b * B, c + a * A + b * B, c - a * A + b * B])


def _seg_dist(p: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """Distance from points (N, 2) to a polyline (M, 2)."""
    p = np.atleast_2d(p)
    a, b = poly[:-1], poly[1:]
    ab = b - a
    L2 = np.maximum((ab ** 2).sum(1), 1e-12)
    out = np.full(len(p), np.inf)
    for s in range(0, len(p), 2048):
        q = p[s:s + 2048, None, :]
        t = np.clip(((q - a) * ab).sum(-1) / L2, 0, 1)
        d = np.sqrt(((a + t[..., None] * ab - q) ** 2).sum(-1)).min(1)
        out[s:s + 2048] = d
    return out


@dataclass
class _Rect:
    """An oriented rectangle: centre, long-axis angle, half sizes a (along) and b (across)."""

    c: np.ndarray
    ang: float
    a: float
    b: float

    def w(self, s, t) -> np.ndarray:
        ca, sa = math.cos(self.ang), math.sin(self.ang)
        s, t = np.asarray(s, float), np.asarray(t, float)
        return np.stack([self.c[0] + s * ca - t * sa, self.c[1] + s * sa + t * ca], -1)

    def sub(self, s0, s1, t0, t1) -> '_Rect':
        return _Rect(self.w((s0 + s1) / 2, (t0 + t1) / 2), self.ang, abs(s1 - s0) / 2, abs(t1 - t0) / 2)

    def corners(self) -> np.ndarray:
        return _rect_corners(self.c, self.ang, self.a, self.b)


_TILES = [(168, 78, 52), (150, 70, 48), (185, 98, 62), (122, 64, 46), (92, 62, 52), (72, 72, 78),
          (58, 61, 68), (112, 112, 118), (136, 62, 52), (160, 120, 90)]
_METAL = [(82, 112, 92), (96, 101, 110), (152, 154, 158), (62, 82, 112), (132, 52, 46), (175, 175, 170)]
_FLAT = [(152, 150, 144), (178, 175, 168), (122, 120, 117), (98, 98, 101), (192, 190, 182), (138, 130, 116)]
_PLASTER = [(236, 231, 216), (226, 214, 188), (240, 224, 178), (221, 190, 160), (212, 216, 221),
            (231, 201, 186), (201, 211, 191)]
_BRICK = [(150, 72, 56), (170, 92, 66), (131, 61, 50), (181, 112, 82)]
_TIMBER = [(142, 102, 72), (171, 131, 92)]
_GLASS = [(92, 122, 142), (72, 92, 112), (122, 142, 152)]
_CONCRETE = [(176, 172, 165), (151, 151, 151), (201, 196, 186)]
_METALWALL = [(181, 186, 191), (141, 151, 161), (122, 142, 132)]
_CAR_COLOURS = np.array([(226, 226, 222), (30, 30, 34), (170, 172, 176), (96, 98, 102), (40, 62, 122),
                         (162, 32, 30), (30, 40, 72), (42, 82, 52), (192, 176, 142), (212, 182, 42)])
_CAR_P = np.array([22, 18, 16, 14, 8, 8, 5, 3, 4, 2], float)
# crop colour, inter-row colour
_CROPS = {
    'green': ((78, 118, 44), (62, 92, 40)), 'young': ((92, 128, 52), (128, 104, 76)),
    'ploughed': ((114, 88, 66), (84, 64, 48)), 'wheat': ((198, 174, 102), (168, 146, 86)),
    'stubble': ((186, 170, 124), (150, 132, 96)), 'rapeseed': ((214, 198, 72), (150, 160, 60)),
    'grass': ((102, 134, 60), (88, 118, 52)),
}
_NEXT_SEASON = {'green': 'wheat', 'young': 'green', 'ploughed': 'young', 'wheat': 'stubble',
                'stubble': 'ploughed', 'rapeseed': 'green', 'grass': 'grass'}
_URBAN = ('residential', 'commercial', 'parking', 'park')


class _Builder:
    """Builds a :class:`TownLayout`; all randomness comes from one seeded generator, in a fixed order."""

    def __init__(self, spec: TownSpec):
        self.spec = spec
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
                ok[near] = _seg_dist(pts[near], poly) > half + margin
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
        z = float(self.terrain.at(x, y))
        self.trees.append((x, y, r, h, z, *np.clip(c, 0, 255), *np.clip(ca, 0, 255), conifer))

    def add_car(self, x, y, ang, occ_a, occ_s, big=False):
        rng = self.rng
        L = rng.uniform(6.5, 9.0) if big else rng.uniform(4.1, 4.9)
        Wd = 2.4 if big else rng.uniform(1.75, 1.95)
        H = rng.uniform(2.6, 3.2) if big else rng.uniform(1.4, 1.6)
        col = _CAR_COLOURS[rng.choice(len(_CAR_COLOURS), p=_CAR_P / _CAR_P.sum())] * rng.uniform(0.9, 1.1)
        pa = rng.random() < occ_a
        ps = pa if rng.random() < 0.6 else rng.random() < occ_s
        if not (pa or ps) or not self.clear([(x, y)], 1.0)[0]:
            return
        self.cars.append((x, y, ang, L, Wd, H, float(self.terrain.at(x, y)), *np.clip(col, 0, 255), pa, ps))

    def add_building(self, c, ang, length, width, roof, material, roof_colour, facade, style, eave,
                     height, items=()) -> bool:
        if width > length:
            length, width, ang = width, length, ang + math.pi / 2
        corners = _rect_corners(c, ang, length / 2, width / 2)
        if not self.clear(np.vstack([corners, [c]]), 0.8).all():
            return False
        base = float(self.terrain.at(corners[:, 0], corners[:, 1]).min())
        self.buildings.append(Building(
            id=len(self.buildings) + 1, centre=(float(c[0]), float(c[1])), angle=float(ang),
            length=float(length), width=float(width), base_z=base, eave_height=float(eave),
            height=float(height), roof=roof, roof_material=material, roof_colour=roof_colour,
            facade_colour=facade, style_id=int(style), items=tuple(items)))
        return True

    def mark(self, p0, p1, width, bright=1.0):
        self.marks.append((p0[0], p0[1], p1[0], p1[1], width, bright))

    # -- water
    def make_water(self):
        rng, W = self.rng, self.W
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
            pts = self.C + np.outer(t, d) + np.outer(off + lat, n)
            inside = (pts[:, 0] > -50) & (pts[:, 0] < W + 50) & (pts[:, 1] > -50) & (pts[:, 1] < W + 50)
            if inside.sum() >= 2:
                level = float(self.terrain.at(pts[inside, 0], pts[inside, 1]).min()) - 1.2
                self.water.append(WaterBody('river', pts, width, level, bank=4.0))
                self.obstacles.append((pts, width / 2 + 4.0))
                return
        # no river: a pond away from the centre
        r = float(min(0.07 * W + 5, 26))
        ang = rng.uniform(0, 2 * np.pi)
        c = self.C + rng.uniform(0.22, 0.32) * W * np.array([math.cos(ang), math.sin(ang)])
        c = np.clip(c, r + 4, W - r - 4)
        self.add_pond(c, r)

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
            pos.append(pos[-1] + (rng.uniform(55, 95) if abs(pos[-1]) < self.R * 1.1 else rng.uniform(110, 230)))
        while pos[0] > -D:
            pos.insert(0, pos[0] - (rng.uniform(55, 95) if abs(pos[0]) < self.R * 1.1 else rng.uniform(110, 230)))
        pos = np.array(pos)
        k0 = int(np.argmin(np.abs(pos - first)))
        phase = int(rng.integers(n_main_every))
        main = np.array([(k - k0 + phase) % n_main_every == 0 for k in range(len(pos))])
        return pos, main

    def build(self) -> TownLayout:
        rng = self.rng
        self.make_water()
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
            self._line_roads([seg_u[i][j] for j in range(nv - 1)],
                             lambda j, i=i: self.gw(up[i], vp[j]),
                             lambda j, i=i: trim_u(i, j), grid_segs)
        for j in range(nv):
            self._line_roads([seg_v[j][i] for i in range(nu - 1)],
                             lambda i, j=j: self.gw(up[i], vp[j]),
                             lambda i, j=j: trim_v(j, i), grid_segs)
        self._organic_road(grid_segs)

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
                    R = _Rect(c, self.theta, (u1 - u0) / 2, (v1 - v0) / 2)
                else:
                    R = _Rect(c, self.theta + math.pi / 2, (v1 - v0) / 2, (u1 - u0) / 2)
                getattr(self, '_' + t)(R, rho[i, j])
        return self._finish()

    def _line_roads(self, segs, node, trim, grid_segs):
        """Chains the existing segments of one grid line into roads; adds markings and parked cars."""
        rng = self.rng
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
            pts = np.array([node(m) for m in range(j, k + 2)])
            self.roads.append(Road(pts, float(w), float(sw), kind, 0.3 if sw > 0 else 0.0))
            for m in range(j, k + 1):
                self._segment_details(node(m), node(m + 1), trim(m), trim(m + 1), kind, w, sw)
                grid_segs.append((node(m), node(m + 1), w / 2 + sw))
            j = k + 1

    def _segment_details(self, p0, p1, t0, t1, kind, w, sw):
        rng = self.rng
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
                self.mark(P(s, o), P(s + dash, o), width, wear)
                s += dash + gap

        zebra = kind == 'main' or (kind == 'street' and rng.random() < 0.3)
        for end, tr in ((0, t0), (1, t1)):
            if tr > 0 and zebra:
                # zebra crossing just outside the intersection, then a stop line
                a = tr + 0.5
                z0, z1 = (a, a + 3.0) if end == 0 else (L - a - 3.0, L - a)
                for o in np.arange(-w / 2 + 0.6, w / 2 - 0.3, 1.0):
                    self.mark(P(z0, o), P(z1, o), 0.5, wear)
                sl = z1 + 0.8 if end == 0 else z0 - 0.8
                self.mark(P(sl, 0), P(sl, -w / 2 + 0.3) if end == 1 else P(sl, w / 2 - 0.3), 0.4, wear)
        if zebra:
            s0 = max(s0, t0 + 5.5) if t0 > 0 else s0
            s1 = min(s1, L - t1 - 5.5) if t1 > 0 else s1
        if s1 - s0 < 2:
            return
        if kind == 'main':
            for o in (-0.12, 0.12):
                self.mark(P(s0, o), P(s1, o), 0.12, wear)
            for o in (-w / 4, w / 4):
                dashes(s0, s1, o, 3.0, 6.0, 0.12)
            for o in (-(w / 2 - 0.35), w / 2 - 0.35):
                self.mark(P(s0, o), P(s1, o), 0.15, wear)
        elif kind == 'street':
            if w >= 6.8:
                dashes(s0, s1, 0.0, 2.5, 4.5, 0.12)
        else:
            dashes(s0, s1, 0.0, 3.0, 9.0, 0.12)
            for o in (-(w / 2 - 0.3), w / 2 - 0.3):
                self.mark(P(s0, o), P(s1, o), 0.15, wear)
        # cars: parked along the curbs of streets, driving on main and country roads
        if kind == 'street':
            for side in (-1, 1):
                for s in np.arange(s0 + 4, s1 - 4, 6.2):
                    q = P(s + rng.uniform(-0.4, 0.4), side * (w / 2 - 1.15))
                    self.add_car(q[0], q[1], ang + (0 if side > 0 else math.pi) + rng.normal(0, 0.03), 0.25, 0.25)
        else:
            for side in (-1, 1):
                for s in np.arange(s0 + 5, s1 - 5, 28.0):
                    q = P(s + rng.uniform(-8, 8), side * w / 4 if kind == 'main' else side * w / 4 * 0.9)
                    big = rng.random() < 0.08
                    if rng.random() < 0.5:
                        self.add_car(q[0], q[1], ang + (0 if side > 0 else math.pi), 0.5, 0.0, big)
                    else:
                        self.add_car(q[0], q[1], ang + (0 if side > 0 else math.pi), 0.0, 0.5, big)

    def _organic_road(self, grid_segs):
        """A winding ring road around the town: the non-grid part of the network."""
        rng = self.rng
        if self.W < 300:
            return
        r0 = self.R * rng.uniform(0.95, 1.25)
        a0 = rng.uniform(0, 2 * np.pi)
        span = rng.uniform(1.8, 3.5)
        phi = np.linspace(a0, a0 + span, max(20, int(span * r0 / 6)))
        rr = r0 * (1 + 0.06 * np.sin(3 * phi + rng.uniform(0, 7)) + 0.03 * np.sin(7 * phi + rng.uniform(0, 7)))
        pts = self.C + np.stack([rr * np.cos(phi), rr * np.sin(phi)], 1)
        keep = self.clear(pts, 6.0) & (pts[:, 0] > -100) & (pts[:, 0] < self.W + 100) \
            & (pts[:, 1] > -100) & (pts[:, 1] < self.W + 100)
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
        self.roads.append(Road(pts, w, 0.0, 'country', 0.0))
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
            self.mark(q0, q1, 0.12, 0.9)
        self.obstacles.append((pts, w / 2 + 1.0))

    # -- block contents
    def _street_trees(self, R: _Rect, p=0.45):
        rng = self.rng
        if rng.random() > p:
            return
        r, h = rng.uniform(2.0, 3.5), rng.uniform(7, 12)
        for t in (-R.b + 1.2, R.b - 1.2):
            for s in np.arange(-R.a + 3, R.a - 2, rng.uniform(9, 14)):
                q = R.w(s, t)
                self.add_tree(q[0], q[1], r * rng.uniform(0.8, 1.2), h * rng.uniform(0.85, 1.15))

    def _residential(self, R: _Rect, rho):
        rng = self.rng
        self.areas.append(Area(R.corners(), 'lawn'))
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
                self._house_lot(R, s, s + lw, tf, d, depth)
                s += lw
                bounds.append(s)
            # lot boundaries: hedges or fences
            tb = tf + d * depth
            for sb in bounds[1:-1]:
                kind = rng.choice(['hedge', 'fence', 'none'], p=[0.45, 0.4, 0.15])
                if kind != 'none':
                    self.lines.append(Line(R.w([sb, sb], [tf + d * 1.0, tb]), 0.9 if kind == 'hedge' else 0.2,
                                           str(kind), 1.6 if kind == 'hedge' else 1.1))
            if rows == 2 and row == 0 and rng.random() < 0.7:
                self.lines.append(Line(R.w([-R.a + 0.5, R.a - 0.5], [0.0, 0.0]), 0.9, 'hedge', 1.8))
        self._street_trees(R, 0.35)

    def _house_lot(self, R: _Rect, s0, s1, tf, d, depth):
        rng = self.rng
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
        style, facade = ((1, self.colour(_PLASTER)) if x < 0.6 else (2, self.colour(_BRICK)) if x < 0.9
                         else (3, self.colour(_TIMBER)))
        x = rng.random()
        roof = 'gable' if x < 0.55 else 'hip' if x < 0.85 else 'flat'
        floors = rng.choice([1, 2, 3], p=[0.4, 0.55, 0.05])
        eave = floors * 2.9 + 0.3
        items = []
        short = min(hwid, hdep)
        if roof == 'flat':
            mat, rc = ('gravel' if rng.random() < 0.5 else 'membrane'), self.colour(_FLAT)
            height = eave + 0.5
            for _ in range(rng.integers(0, 3)):
                items.append(RoofItem('unit', rng.uniform(-2, 2), rng.uniform(-1.5, 1.5), rng.uniform(0.8, 1.6),
                                      rng.uniform(0.8, 1.4), rng.uniform(0.5, 1.2)))
        else:
            mat = 'tiles' if rng.random() < 0.8 else 'metal'
            rc = self.colour(_TILES if mat == 'tiles' else _METAL)
            height = eave + short / 2 * math.tan(math.radians(rng.uniform(25, 42)))
            if rng.random() < 0.25:
                long_ = max(hwid, hdep)
                items.append(RoofItem('solar', rng.uniform(-0.15, 0.15) * long_, short / 4 * rng.choice([-1, 1]),
                                      long_ * rng.uniform(0.4, 0.7), short * 0.3, 0.12))
        ang = R.ang if hwid >= hdep else R.ang + math.pi / 2
        L_, W_ = max(hwid, hdep), min(hwid, hdep)
        if not self.add_building(R.w(sc, tc), ang, L_, W_, roof, mat, rc, facade, style, eave, height, items):
            return
        # garage and driveway on one side
        side = rng.choice([-1, 1])
        sg = sc + side * (hwid / 2 + 2.0)
        if abs(sg - (s0 + s1) / 2) + 1.8 < lw / 2:
            if rng.random() < 0.35:
                gc = R.w(sg, tf + d * (setback + 3.0))
                self.add_building(gc, R.ang, 3.6, 6.0, 'flat', 'membrane', self.colour(_FLAT), facade, style,
                                  2.6, 2.8)
                tdw = setback
            else:
                tdw = setback + rng.uniform(2, 6)
            self.areas.append(Area(R.sub(sg - 1.5, sg + 1.5, tf, tf + d * tdw).corners(), 'driveway'))
            if rng.random() < 0.4:
                q = R.w(sg, tf + d * (tdw / 2 if tdw > 5 else 2.6))
                self.add_car(q[0], q[1], R.ang + math.pi / 2 + rng.normal(0, 0.05), 0.8, 0.6)
        # back yard
        ty0, ty1 = tc + d * (hdep / 2 + 1.0), tf + d * (depth - 1.0)
        span = (ty1 - ty0) * d
        if span > 6 and rng.random() < 0.15 and lw > 12:
            ps = rng.uniform(-2, 2) + (s0 + s1) / 2
            pt = (ty0 + ty1) / 2
            self.areas.append(Area(R.sub(ps - 4.8, ps + 4.8, pt - 2.8, pt + 2.8).corners(), 'pool_rim'))
            self.areas.append(Area(R.sub(ps - 4.0, ps + 4.0, pt - 2.0, pt + 2.0).corners(), 'pool'))
        elif span > 4 and rng.random() < 0.25:
            ss = s0 + 2.5 if rng.random() < 0.5 else s1 - 2.5
            self.add_building(R.w(ss, ty1 - d * 2.0), R.ang, 3.0, 2.4, 'gable' if rng.random() < 0.5 else 'flat',
                              'metal', self.colour(_METAL + _FLAT), self.colour(_TIMBER), 7, 2.0, 2.6)
        for _ in range(rng.integers(0, 4)):
            if span > 2:
                q = R.w(rng.uniform(s0 + 1.5, s1 - 1.5), rng.uniform(min(ty0, ty1), max(ty0, ty1)))
                self.add_tree(q[0], q[1], rng.uniform(1.5, 4.0), rng.uniform(4, 12), rng.random() < 0.2)
        if setback > 4.5 and rng.random() < 0.3:
            q = R.w(rng.uniform(s0 + 2, s1 - 2), tf + d * setback / 2)
            self.add_tree(q[0], q[1], rng.uniform(1.2, 2.5), rng.uniform(3, 7))

    def _flat_items(self, L, Wd, big):
        rng = self.rng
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

    def _commercial(self, R: _Rect, rho):
        rng = self.rng
        self.areas.append(Area(R.corners(), 'paved'))
        n = int(np.clip(int(2 * R.a / rng.uniform(28, 55)), 1, 4))
        cuts = np.sort(np.concatenate([[-R.a, R.a], rng.uniform(-R.a * 0.6, R.a * 0.6, n - 1)]))
        downtown = rho > 0.78
        for p in range(n):
            a, b = cuts[p], cuts[p + 1]
            if b - a < 14:
                continue
            if n > 1 and rng.random() < 0.22:
                self._parking(R.sub(a + 1, b - 1, -R.b + 1, R.b - 1), rho, area=True)
                continue
            m = rng.uniform(1.5, 5.0, 4)
            sub = R.sub(a + m[0], b - m[1], -R.b + m[2], R.b - m[3])
            if sub.a < 4 or sub.b < 4:
                continue
            x = rng.random()
            if downtown:
                style, fac = ((4, self.colour(_GLASS)) if x < 0.45 else (5, self.colour(_CONCRETE)) if x < 0.85
                              else (2, self.colour(_BRICK)))
                floors = rng.integers(11, 16) if rng.random() < 0.1 else rng.integers(3, 10)
            else:
                style, fac = ((5, self.colour(_CONCRETE)) if x < 0.5 else (2, self.colour(_BRICK)) if x < 0.8
                              else (6, self.colour(_METALWALL)))
                floors = rng.integers(1, 5)
            fh = 3.4 if style != 6 else 4.5
            eave = floors * fh + 0.5
            L_, W_ = 2 * sub.a, 2 * sub.b
            if not downtown and floors <= 2 and rng.random() < 0.25:
                height = eave + min(L_, W_) / 2 * math.tan(math.radians(rng.uniform(12, 22)))
                self.add_building(sub.c, sub.ang, L_, W_, 'gable', 'metal', self.colour(_METAL), fac, style,
                                  eave, height)
            else:
                items = self._flat_items(max(L_, W_), min(L_, W_), floors > 4)
                self.add_building(sub.c, sub.ang, L_, W_, 'flat', rng.choice(['gravel', 'membrane']),
                                  self.colour(_FLAT), fac, style, eave, eave + 0.6, items)
        self._street_trees(R, 0.4)

    def _parking(self, R: _Rect, rho, area=True):
        rng = self.rng
        if area:
            self.areas.append(Area(R.corners(), 'asphalt_lot'))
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
                            self.add_tree(p[0], p[1], rng.uniform(1.5, 2.8), rng.uniform(5, 9))
            else:
                break
        stall = 2.6
        for ta, tb, facing in rows:
            s_edges = np.arange(-R.a + 1, R.a - 1 + 1e-9, stall)
            if len(s_edges) < 2:
                continue
            for s in s_edges:
                self.mark(R.w(s, ta), R.w(s, tb), 0.12, 0.95)
            back = ta if facing > 0 else tb
            self.mark(R.w(s_edges[0], back), R.w(s_edges[-1], back), 0.12, 0.95)
            for s in s_edges[:-1] + stall / 2:
                q = R.w(s + rng.normal(0, 0.12), (ta + tb) / 2 + rng.normal(0, 0.15))
                self.add_car(q[0], q[1], R.ang + math.pi / 2 + (0 if rng.random() < 0.5 else math.pi)
                             + rng.normal(0, 0.04), occ, occ_s, big=rng.random() < 0.03)

    def _park(self, R: _Rect, rho):
        rng = self.rng
        self.areas.append(Area(R.corners(), 'lawn'))
        for axis in range(rng.integers(1, 3)):
            k = np.linspace(-1, 1, 12)
            wob = rng.uniform(-0.3, 0.3) * np.sin(np.pi * k * rng.uniform(0.8, 1.6) + rng.uniform(0, 7))
            if axis == 0:
                pts = R.w(k * R.a, wob * R.b)
            else:
                pts = R.w(wob * R.a * 0.5, k * R.b)
            self.lines.append(Line(pts, rng.uniform(2.0, 3.0), 'path'))
        if R.a > 25 and R.b > 20 and rng.random() < 0.35:
            r = min(16.0, R.b * 0.55)
            self.add_pond(R.w(rng.uniform(-R.a / 3, R.a / 3), rng.uniform(-R.b / 4, R.b / 4)), r)
        if rng.random() < 0.25:
            s, t = rng.uniform(-R.a / 2, R.a / 2), rng.uniform(-R.b / 2, R.b / 2)
            self.areas.append(Area(R.sub(s - 6, s + 6, t - 4, t + 4).corners(), 'sand'))
        n = int(4 * R.a * R.b / 110)
        cl = R.w(rng.uniform(-R.a, R.a, 5), rng.uniform(-R.b, R.b, 5))
        for _ in range(n):
            q = cl[rng.integers(len(cl))] + rng.normal(0, 9, 2)
            loc = q - R.c
            ca, sa = math.cos(R.ang), math.sin(R.ang)
            if abs(loc[0] * ca + loc[1] * sa) < R.a - 2 and abs(-loc[0] * sa + loc[1] * ca) < R.b - 2:
                self.add_tree(q[0], q[1], rng.uniform(2.0, 5.0), rng.uniform(6, 17), rng.random() < 0.15)

    def _field(self, R: _Rect, rho):
        rng = self.rng
        n = int(rng.integers(1, 5))
        along = rng.random() < 0.7
        length = 2 * R.a if along else 2 * R.b
        cuts = np.sort(np.concatenate([[0, length], rng.uniform(0.15, 0.85, n - 1) * length]))
        kinds = list(_CROPS)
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
                self._farm(sub)
                continue
            corners = sub.corners()
            if rng.random() < 0.3:      # a cut corner: not every field is a rectangle
                ci = rng.integers(4)
                nb = corners[(ci + 1) % 4] - corners[ci]
                corners = np.insert(corners, ci + 1, corners[ci] + nb * rng.uniform(0.2, 0.5), axis=0)
                corners[ci] = corners[ci] + (corners[(ci - 1) % 5] - corners[ci]) * rng.uniform(0.2, 0.5)
            kind = kinds[rng.integers(len(kinds))]
            ra = sub.ang + (0 if rng.random() < 0.75 else math.pi / 2) + rng.normal(0, 0.02)
            self.fields.append(Field(corners, float(ra), float(rng.uniform(0.8, 2.6)), float(rng.uniform(18, 26)),
                                     kind, _NEXT_SEASON[kind] if rng.random() < 0.8 else kind,
                                     float(rng.uniform(0.88, 1.12))))
            if k < n - 1 and rng.random() < 0.4:     # hedgerow on the boundary to the next strip
                for s in np.arange(2, (2 * R.b if along else 2 * R.a) - 2, rng.uniform(5, 9)):
                    q = (R.w(-R.a + cuts[k + 1], -R.b + s) if along else R.w(-R.a + s, -R.b + cuts[k + 1]))
                    q = q + rng.normal(0, 0.7, 2)
                    self.add_tree(q[0], q[1], rng.uniform(2.0, 4.0), rng.uniform(6, 14))
            elif k < n - 1 and rng.random() < 0.35:
                ends = (R.w([-R.a + cuts[k + 1]] * 2, [-R.b + 1, R.b - 1]) if along
                        else R.w([-R.a + 1, R.a - 1], [-R.b + cuts[k + 1]] * 2))
                self.lines.append(Line(ends, 3.0, 'track'))

    def _farm(self, R: _Rect):
        rng = self.rng
        self.areas.append(Area(R.corners(), 'yard_dirt'))
        L_, W_ = min(2 * R.a - 6, rng.uniform(20, 40)), min(2 * R.b - 6, rng.uniform(11, 18))
        if L_ > 8 and W_ > 6:
            eave = rng.uniform(4, 6)
            self.add_building(R.w(-R.a + 3 + L_ / 2, 0), R.ang, L_, W_, 'gable', 'metal', self.colour(_METAL),
                              self.colour(_METALWALL), 6, eave, eave + W_ / 2 * math.tan(math.radians(18)))
        for _ in range(rng.integers(0, 3)):
            q = R.w(rng.uniform(-R.a + 3, R.a - 3), rng.uniform(-R.b + 3, R.b - 3))
            self.add_car(q[0], q[1], rng.uniform(0, 2 * np.pi), 0.7, 0.7, big=rng.random() < 0.5)

    def _forest(self, R: _Rect, rho):
        rng = self.rng
        self.areas.append(Area(R.corners(), 'forest_floor'))
        sp = rng.uniform(4.5, 6.0)
        con = rng.random() < 0.4
        for s in np.arange(-R.a + 2, R.a - 1, sp):
            for t in np.arange(-R.b + 2, R.b - 1, sp):
                if rng.random() < 0.08:
                    continue
                q = R.w(s + rng.uniform(-1.6, 1.6), t + rng.uniform(-1.6, 1.6))
                self.add_tree(q[0], q[1], rng.uniform(2.4, 4.2), rng.uniform(12, 24), con and rng.random() < 0.8)

    def _meadow(self, R: _Rect, rho):
        rng = self.rng
        for _ in range(int(4 * R.a * R.b / 700)):
            q = R.w(rng.uniform(-R.a, R.a), rng.uniform(-R.b, R.b))
            if rng.random() < 0.5:
                self.add_tree(q[0], q[1], rng.uniform(2.5, 5.0), rng.uniform(7, 15))
            else:
                self.add_tree(q[0], q[1], rng.uniform(0.9, 1.8), rng.uniform(1.5, 3.0))

    def _finish(self) -> TownLayout:
        tr = np.array([t[:11] for t in self.trees], np.float64).reshape(-1, 11)
        con = np.array([bool(t[11]) for t in self.trees], bool)
        trees = Trees(xy=tr[:, 0:2].copy(), radius=tr[:, 2].copy(), height=tr[:, 3].copy(), base_z=tr[:, 4].copy(),
                      colour=tr[:, 5:8].astype(np.uint8), autumn_colour=tr[:, 8:11].astype(np.uint8), conifer=con)
        cr = np.array([c[:10] for c in self.cars], np.float64).reshape(-1, 10)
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
        index = _Index(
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
                          top_z=float(top), bottom_z=float(bottom), index=index)


def make_layout(spec: TownSpec) -> TownLayout:
    """The vector description of the town for ``spec`` (deterministic in ``spec.seed``)."""
    return _Builder(spec).build()
