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


def _densify(pts: np.ndarray, max_len: float) -> np.ndarray:
    """Insert vertices so no segment is longer than ``max_len`` (rendering stamps segments whole)."""
    out = [pts[:1]]
    for a, b in zip(pts[:-1], pts[1:]):
        n = max(1, int(math.ceil(float(np.hypot(*(b - a))) / max_len)))
        out.append(a + (b - a) * (np.arange(1, n + 1) / n)[:, None])
    return np.vstack(out)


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
        self.trees.append((x, y, r, h, 0.0, *np.clip(c, 0, 255), *np.clip(ca, 0, 255), conifer))   # z: _finish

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
        self.cars.append((x, y, ang, L, Wd, H, 0.0, *np.clip(col, 0, 255), pa, ps))    # z: _finish

    def add_building(self, c, ang, length, width, roof, material, roof_colour, facade, style, eave,
                     height, items=()) -> bool:
        if width > length:
            length, width, ang = width, length, ang + math.pi / 2
        for scale in (1.0, 0.8, 0.6):          # near water or the ring road: try a smaller building
            corners = _rect_corners(c, ang, length * scale / 2, width * scale / 2)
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
        if self.clear(_densify(np.asarray(pts, float), 2.0), width / 2 + 0.3).all():
            self.lines.append(Line(np.asarray(pts, float), float(width), material, float(height)))

    def add_area(self, R: '_Rect', material):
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
            pts = _densify(np.array([node(m) for m in range(j, k + 2)]), 40.0)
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
                    self.add_line(R.w([sb, sb], [tf + d * 1.0, tb]), 0.9 if kind == 'hedge' else 0.2,
                                  str(kind), 1.6 if kind == 'hedge' else 1.1)
            if rows == 2 and row == 0 and rng.random() < 0.7:
                self.add_line(R.w([-R.a + 0.5, R.a - 0.5], [0.0, 0.0]), 0.9, 'hedge', 1.8)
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
            self.add_area(R.sub(sg - 1.5, sg + 1.5, tf, tf + d * tdw), 'driveway')
            if rng.random() < 0.4:
                q = R.w(sg, tf + d * (tdw / 2 if tdw > 5 else 2.6))
                self.add_car(q[0], q[1], R.ang + math.pi / 2 + rng.normal(0, 0.05), 0.8, 0.6)
        # back yard
        ty0, ty1 = tc + d * (hdep / 2 + 1.0), tf + d * (depth - 1.0)
        span = (ty1 - ty0) * d
        if span > 6 and rng.random() < 0.15 and lw > 12:
            ps = rng.uniform(-2, 2) + (s0 + s1) / 2
            pt = (ty0 + ty1) / 2
            if self.add_area(R.sub(ps - 4.8, ps + 4.8, pt - 2.8, pt + 2.8), 'pool_rim'):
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
            self.lines.append(Line(pts, float(rng.uniform(2.0, 3.0)), 'path'))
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
                self.add_line(ends, 3.0, 'track')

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


# ---------------------------------------------------------------------------------------- rasterize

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


_AREA_ORDER = ('lawn', 'forest_floor', 'yard_dirt', 'sand', 'paved', 'asphalt_lot', 'driveway')
# summer colour, autumn colour
_MAT = {
    'meadow': ((88, 110, 52), (126, 120, 70)), 'meadow_dry': ((150, 138, 88), (164, 144, 96)),
    'lawn': ((84, 116, 54), (112, 120, 62)), 'forest_floor': ((62, 64, 42), (86, 74, 48)),
    'yard_dirt': ((134, 118, 94),) * 2, 'sand': ((198, 182, 142),) * 2, 'paved': ((168, 164, 154),) * 2,
    'asphalt': ((84, 84, 87),) * 2, 'asphalt_lot': ((100, 100, 102),) * 2, 'driveway': ((150, 146, 140),) * 2,
    'sidewalk': ((176, 172, 164),) * 2, 'curb': ((208, 206, 199),) * 2, 'track': ((148, 126, 94),) * 2,
    'path': ((178, 166, 140),) * 2, 'bank': ((140, 128, 100),) * 2, 'water': ((44, 70, 80), (50, 74, 82)),
    'pool': ((82, 176, 206),) * 2, 'pool_rim': ((216, 213, 206),) * 2, 'hedge': ((44, 80, 38), (96, 98, 48)),
    'fence': ((120, 102, 82),) * 2, 'paint': ((236, 236, 230),) * 2,
}
_LIGHT = {   # ambient, direct (RGB): the satellite scene is hazier, its shadows less deep
    'aerial': ((0.36, 0.40, 0.48), (0.70, 0.66, 0.58)),
    'satellite': ((0.44, 0.46, 0.52), (0.60, 0.58, 0.53)),
}
_HAZE = np.array([170, 176, 186], np.float32)


def sun_step(azimuth_deg: float) -> tuple[tuple[int, int], float]:
    """The integer pixel step (dcol, drow) towards the sun nearest ``azimuth_deg``, and its azimuth.

    Shadows are marched along an integer lattice direction so every sample is an exact pixel of
    the height field (no interpolation, identical in every window); the azimuth snaps to it.
    """
    az = math.radians(azimuth_deg)
    tx, ty = math.sin(az), -math.cos(az)            # towards the sun, in (x east, y south)
    best = None
    for a in range(-3, 4):
        for b in range(-3, 4):
            if (a, b) == (0, 0) or math.gcd(abs(a), abs(b)) != 1:
                continue
            err = math.acos(max(-1.0, min(1.0, (a * tx + b * ty) / math.hypot(a, b))))
            key = (round(err, 9), a * a + b * b)
            if best is None or key < best[0]:
                best = (key, (a, b))
    a, b = best[1]
    return (a, b), math.degrees(math.atan2(a, -b)) % 360.0


@dataclass
class _Ctx:
    layout: TownLayout
    spec: TownSpec
    mode: str
    R0: int                     # global row of array row 0
    C0: int
    H: int
    W: int

    def __post_init__(self):
        self.g = self.spec.mode_gsd(self.mode)
        self.off = self.spec.mode_offset(self.mode)
        self.season = 'summer' if self.mode == 'aerial' else 'autumn'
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


def _coords(ctx: _Ctx, rs, cs):
    """World x, y (float32, relative to the town centre) for slices (2-D) or pixel index arrays (1-D)."""
    X = (ctx.xs[cs] - ctx.layout.centre[0]).astype(np.float32)
    Y = (ctx.ys[rs] - ctx.layout.centre[1]).astype(np.float32)
    if isinstance(rs, slice):
        return X[None, :], Y[:, None]
    return X, Y


def _joints(ctx: _Ctx, rs, cs, spacing: float) -> np.ndarray:
    """Paving-slab joints on the town grid: 1 off a joint, <1 on it."""
    th = ctx.layout.grid_angle
    X, Y = _coords(ctx, rs, cs)
    U = X * np.float32(math.cos(th)) + Y * np.float32(math.sin(th))
    V = Y * np.float32(math.cos(th)) - X * np.float32(math.sin(th))
    du = np.abs(U / spacing - np.round(U / spacing)) * spacing
    dv = np.abs(V / spacing - np.round(V / spacing)) * spacing
    jw = max(0.08, 0.5 * ctx.g)
    return np.float32(1.0) - np.float32(0.16 * min(1.0, 0.16 / jw)) * (np.minimum(du, dv) < jw / 2)


def _tex(ctx: _Ctx, mat: str, rs, cs) -> np.ndarray:
    si = 0 if ctx.season == 'summer' else 1
    nb, nm, ns, nf, gr = (a[rs, cs] for a in ctx.noises)
    base = np.asarray(_MAT[mat][si], np.float32)
    f32 = np.float32
    if mat == 'meadow':
        dry = np.asarray(_MAT['meadow_dry'][si], np.float32)
        m = np.clip((nb * f32(0.7) + nm * f32(0.3) - f32(0.5)) * f32(4.0), 0, 1)[..., None]
        col = base + (dry - base) * m
        f = f32(0.74) + f32(0.2) * nm + f32(0.26) * ns + f32(0.2) * nf + f32(0.24) * gr
        return col * f[..., None]
    if mat == 'lawn':
        # worn / dry patches and darker clumps, so gardens are not flat green
        dry = np.asarray(_MAT['meadow_dry'][si], np.float32)
        m = np.clip((nb * f32(0.5) + nm * f32(0.5) - f32(0.52)) * f32(3.0), 0, 0.75)[..., None]
        col = base + (dry - base) * m
        f = (f32(0.88) + f32(0.24) * nb) * (f32(0.76) + f32(0.16) * nm + f32(0.2) * ns + f32(0.14) * nf
                                            + f32(0.2) * gr)
        return col * f[..., None]
    elif mat in ('asphalt', 'asphalt_lot'):
        f = f32(0.82) + f32(0.14) * nm + f32(0.12) * ns + f32(0.12) * nf + f32(0.32) * gr
        f = f * np.where(nb > 0.72, f32(0.86), f32(1.0)) * np.where(ns > 0.8, f32(0.9), f32(1.0))
    elif mat in ('paved', 'sidewalk', 'driveway'):
        f = f32(0.86) + f32(0.1) * nm + f32(0.1) * ns + f32(0.1) * nf + f32(0.2) * gr
        f = f * _joints(ctx, rs, cs, 2.0 if mat == 'paved' else 1.5 if mat == 'sidewalk' else 0.6)
    elif mat == 'water':
        f = f32(0.9) + f32(0.12) * nm + f32(0.06) * nf + f32(0.06) * gr
    elif mat == 'paint':
        f = f32(0.82) + f32(0.18) * ns + f32(0.1) * gr
    elif mat in ('hedge', 'forest_floor'):
        f = f32(0.6) + f32(0.2) * nm + f32(0.35) * ns + f32(0.35) * nf + f32(0.25) * gr
    else:
        f = f32(0.78) + f32(0.16) * nm + f32(0.18) * ns + f32(0.16) * nf + f32(0.26) * gr
    return base * f[..., None]


def _composite(ctx: _Ctx, rgb: np.ndarray, mask: np.ndarray, mat: str) -> None:
    """Blend material ``mat`` over ``rgb`` with alpha ``mask``, evaluating it only where covered."""
    r, c = np.nonzero(mask)
    if len(r) == 0:
        return
    a = mask[r, c].astype(np.float32) * np.float32(1 / 255)
    dst = rgb[r, c]
    rgb[r, c] = dst + (_tex(ctx, mat, r, c) - dst) * a[:, None]


def _draw_fields(ctx: _Ctx, rgb: np.ndarray) -> None:
    L = ctx.layout
    sel = ctx.select(L.index.fields)
    if len(sel) == 0:
        return
    fid = np.zeros((ctx.H, ctx.W), np.int32)
    mask = np.zeros((ctx.H, ctx.W), np.uint8)
    for k, i in enumerate(sel):
        r = ctx.stamp(L.fields[i].polygon, aa=False)
        if r is not None:
            fid[r[0]][r[1] > 0] = k + 1
        r = ctx.stamp(L.fields[i].polygon)
        if r is not None:
            np.maximum(mask[r[0]], r[1], out=mask[r[0]])
    rs, cs = np.nonzero(mask)
    if len(rs) == 0:
        return
    si = ctx.mode == 'satellite'
    n = len(sel) + 1
    cosr, sinr = np.ones(n, np.float32), np.zeros(n, np.float32)
    sp, tram, tint, amp = (np.ones(n, np.float32) for _ in range(4))
    crop = np.tile(np.asarray(_MAT['meadow'][0], np.float32), (n, 1))
    inter = crop.copy()
    for k, i in enumerate(sel, start=1):
        f = L.fields[i]
        cosr[k], sinr[k] = math.cos(f.row_angle), math.sin(f.row_angle)
        sp[k], tram[k], tint[k] = f.row_spacing, f.tramline_spacing, f.tint
        amp[k] = float(np.clip((f.row_spacing / ctx.g - 2.0) / 2.0, 0.0, 1.0))
        crop[k], inter[k] = _CROPS[f.kind_satellite if si else f.kind]
    ids = fid[rs, cs]
    X, Y = _coords(ctx, rs, cs)
    t = Y * cosr[ids] - X * sinr[ids]                 # across the rows
    rows = np.float32(0.5) + np.float32(0.5) * np.cos(np.float32(2 * np.pi) * t / sp[ids])
    rows = np.clip((rows - np.float32(0.5)) * np.float32(1.6), -0.5, 0.5) * amp[ids] + np.float32(0.5)
    col = inter[ids] + (crop[ids] - inter[ids]) * rows[..., None]
    d = np.mod(t, tram[ids])
    tr = (d < 0.5) | (np.abs(d - 2.0) < 0.25)
    col = np.where(tr[..., None], col * np.float32(0.55) + inter[ids] * np.float32(0.3), col)
    nb, nm, ns, nf, gr = (a[rs, cs] for a in ctx.noises)
    fac = tint[ids] * (np.float32(0.82) + np.float32(0.3) * nb) * (
        np.float32(0.84) + np.float32(0.14) * nm + np.float32(0.1) * ns + np.float32(0.1) * nf + np.float32(0.2) * gr)
    a = mask[rs, cs].astype(np.float32) * np.float32(1 / 255)
    dst = rgb[rs, cs]
    rgb[rs, cs] = dst + (col * fac[:, None] - dst) * a[:, None]


def _draw_water(ctx: _Ctx, rgb: np.ndarray, ground: np.ndarray) -> np.ndarray:
    """Banks sloping to each water body's flat level; returns the ground (water at its level)."""
    L = ctx.layout
    sel = ctx.select(L.index.water)
    if len(sel) == 0:
        return ground
    wgt = np.zeros((ctx.H, ctx.W), np.float32)
    lvl = np.zeros((ctx.H, ctx.W), np.float32)
    n_rings = 6

    def draw(img, wb, ext, value, aa=False):
        """Coverage of the water body grown by ``ext`` metres: max-merged if ``aa``, else ``value``."""
        if wb.kind == 'river':
            parts = list(ctx.stamp_line(wb.points, ctx.thickness(wb.width + 2 * ext), aa=aa))
        else:
            parts = [ctx.stamp(wb.points, aa=aa)]
            if ext > 0:
                ring = np.vstack([wb.points, wb.points[:1]])
                parts += list(ctx.stamp_line(ring, ctx.thickness(2 * ext), aa=aa))
        for r in parts:
            if r is None:
                continue
            if aa:
                np.maximum(img[r[0]], r[1], out=img[r[0]])
            else:
                img[r[0]][r[1] > 0] = value

    for i in sel:
        wb = L.water[i]
        for k in range(1, n_rings + 1):        # outer ring first: nested rings overwrite with more weight
            e = wb.bank * (n_rings - k) / n_rings
            draw(wgt, wb, e, float(k) / n_rings)
            draw(lvl, wb, e + ctx.g, float(wb.level))
    g2 = ground + wgt * (np.minimum(ground, lvl + np.float32(0.3)) - ground)
    bank = np.zeros((ctx.H, ctx.W), np.uint8)
    water = np.zeros((ctx.H, ctx.W), np.uint8)
    for i in sel:
        wb = L.water[i]
        draw(bank, wb, min(2.5, 0.6 * wb.bank), 255, aa=True)
        draw(water, wb, 0.0, 255, aa=True)
    _composite(ctx, rgb, bank, 'bank')
    _composite(ctx, rgb, water, 'water')
    hard = water >= 128
    g2[hard] = lvl[hard]
    return g2


def _draw_markings(ctx: _Ctx, rgb: np.ndarray) -> None:
    mk = ctx.layout.markings
    sel = ctx.select(ctx.layout.index.marks)
    if len(sel) == 0:
        return
    seg = mk.segments[sel]
    d = seg[:, 2:] - seg[:, :2]
    d /= np.maximum(np.hypot(d[:, 0], d[:, 1]), 1e-9)[:, None]
    nrm = np.stack([-d[:, 1], d[:, 0]], 1) * (mk.widths[sel] / 2)[:, None]
    quads = np.stack([seg[:, :2] - nrm, seg[:, 2:] - nrm, seg[:, 2:] + nrm, seg[:, :2] + nrm], 1)
    m = np.zeros((ctx.H, ctx.W), np.uint8)
    for k in range(len(quads)):
        r = ctx.stamp(quads[k])
        if r is not None:
            v = (r[1].astype(np.float32) * np.float32(mk.brightness[sel[k]])).astype(np.uint8)
            np.maximum(m[r[0]], v, out=m[r[0]])
    _composite(ctx, rgb, m, 'paint')


def _roof(ctx: _Ctx, b: Building, u, v, rs, cs):
    f32 = np.float32
    nb, nm, ns, nf, gr = (a[rs, cs] for a in ctx.noises)
    hl, hw = b.length / 2, b.width / 2
    au, av = np.abs(u), np.abs(v)
    eave, top = f32(b.eave_height), f32(b.height)
    ed = np.minimum(f32(hl) - au, f32(hw) - av)          # distance to the nearest eave
    ridge = parapet = None
    if b.roof == 'gable':
        z = eave + (top - eave) * np.clip(f32(1.0) - av / f32(hw), 0, 1)
        course = av
        ridge = av < 0.22
    elif b.roof == 'hip':
        z = np.minimum(eave + (top - eave) / f32(hw) * np.clip(ed, 0, None), top)
        course = np.clip(ed, 0, None)
        ridge = (np.abs((f32(hl) - au) - (f32(hw) - av)) < 0.18) | ((av < 0.2) & (f32(hl) - au > f32(hw)))
    else:
        parapet = ed < 0.45
        z = np.where(parapet, top + f32(0.35), top)
        course = None
    bid = b.id
    if b.roof_material == 'tiles':
        spc = 0.6 + 0.3 * float(hash01(np.array([bid]), np.array([17]), ctx.seed)[0])
        k = np.floor(course / f32(spc)).astype(np.int64)
        along = np.floor((u if b.roof == 'gable' else u + v) / f32(0.9)).astype(np.int64)
        rowv = hash01(k, bid, ctx.seed + 3)
        tile = hash01(k * 7919 + along, bid, ctx.seed + 4)
        f = (f32(0.9) + f32(0.16) * rowv) * (f32(0.92) + f32(0.14) * tile) \
            * (f32(0.86) + f32(0.22) * stripe(course, spc, spc / ctx.g)) \
            * (f32(0.84) + f32(0.14) * nm + f32(0.12) * ns + f32(0.08) * nf + f32(0.12) * gr)
    elif b.roof_material == 'metal':
        f = (f32(0.86) + f32(0.22) * stripe(u, 0.6, 0.6 / ctx.g, sharp=2.0)) \
            * (f32(0.9) + f32(0.1) * nm + f32(0.06) * nf + f32(0.08) * gr)
    else:
        gravel = b.roof_material == 'gravel'
        f = f32(0.82) + f32(0.12) * nm + f32(0.14) * ns + f32(0.14) * nf + f32(0.32 if gravel else 0.14) * gr
        f = f * np.where(nb > 0.68, f32(0.9), f32(1.0))
        if not gravel:
            f = f * (f32(0.96) + f32(0.08) * stripe(v, 1.0, 1.0 / ctx.g))
    col = np.asarray(b.roof_colour, np.float32) * f[..., None]
    if ridge is not None:
        col[ridge] *= f32(0.8)
    if parapet is not None:
        col[parapet] *= f32(1.16)
    for n_it, it in enumerate(b.items):
        du, dv = np.abs(u - f32(it.u)), np.abs(v - f32(it.v))
        inside = (du < it.lu / 2) & (dv < it.lv / 2)
        if not inside.any():
            continue
        if it.kind == 'unit':
            shade = 0.9 + 0.2 * float(hash01(np.array([bid]), np.array([n_it]), ctx.seed + 5)[0])
            ic = np.array([184, 186, 190], np.float32) * f32(shade)
            border = (du > it.lu / 2 - 0.25) | (dv > it.lv / 2 - 0.25)
            icol = ic * (f32(0.92) + f32(0.16) * stripe(u, 0.5, 0.5 / ctx.g))[..., None]
            icol[border] *= f32(0.7)
            z = np.where(inside, np.maximum(z, top + f32(it.height)), z)
        elif it.kind == 'solar':
            cell = (np.abs(np.mod(u, f32(1.0)) - f32(0.5)) > 0.44) | (np.abs(np.mod(v, f32(1.7)) - f32(0.85)) > 0.78)
            icol = np.where(cell[..., None], np.array([118, 124, 138], np.float32),
                            np.array([34, 44, 78], np.float32) * (f32(0.9) + f32(0.2) * nf)[..., None])
            z = np.where(inside, z + f32(it.height), z)
        else:
            icol = np.broadcast_to(np.array([152, 186, 206], np.float32), col.shape)
            z = np.where(inside, np.maximum(z, top + f32(it.height)), z)
        col[inside] = icol[inside]
    return z, col


def _draw_buildings(ctx: _Ctx, rgb, dsm, fac, sty) -> None:
    L = ctx.layout
    for i in ctx.select(L.index.buildings):
        b = L.buildings[i]
        st = ctx.stamp(b.footprint)
        if st is None or not st[1].any():
            continue
        (rsl, csl), m = st
        r0, r1, c0, c1 = rsl.start, rsl.stop, csl.start, csl.stop
        hard = m >= 128
        ca, sa = math.cos(b.angle), math.sin(b.angle)
        X = (ctx.xs[c0:c1] - b.centre[0])[None, :]
        Y = (ctx.ys[r0:r1] - b.centre[1])[:, None]
        u = (X * ca + Y * sa).astype(np.float32)
        v = (Y * ca - X * sa).astype(np.float32)
        z, col = _roof(ctx, b, u, v, slice(r0, r1), slice(c0, c1))
        a = m.astype(np.float32) * np.float32(1 / 255)
        dst = rgb[r0:r1, c0:c1]
        dst += (col - dst) * a[..., None]
        dd = dsm[r0:r1, c0:c1]
        np.copyto(dd, np.maximum(dd, np.float32(b.base_z) + z), where=hard)
        fac[r0:r1, c0:c1][hard] = b.facade_colour
        sty[r0:r1, c0:c1][hard] = b.style_id


def _draw_trees(ctx: _Ctx, rgb, dsm) -> None:
    T = ctx.layout.trees
    cols = T.colour if ctx.season == 'summer' else T.autumn_colour
    f32 = np.float32
    for i in ctx.select(ctx.layout.index.trees):
        x, y = T.xy[i]
        r = float(T.radius[i])
        q = ctx.px(np.array([[x - 1.3 * r, y - 1.3 * r], [x + 1.3 * r, y + 1.3 * r]]))
        c0, c1 = max(int(np.floor(q[0, 0])) - 1, 0), min(int(np.ceil(q[1, 0])) + 2, ctx.W)
        r0, r1 = max(int(np.floor(q[0, 1])) - 1, 0), min(int(np.ceil(q[1, 1])) + 2, ctx.H)
        if c0 >= c1 or r0 >= r1:
            continue
        rs, cs = slice(r0, r1), slice(c0, c1)
        nb, nm, ns, nf, gr = (a[rs, cs] for a in ctx.noises)
        dx = (ctx.xs[cs] - x).astype(np.float32)[None, :]
        dy = (ctx.ys[rs] - y).astype(np.float32)[:, None]
        d = np.sqrt(dx * dx + dy * dy) / f32(r)
        edge = f32(0.92) + f32(0.36) * (ns - f32(0.5)) + f32(0.26) * (nf - f32(0.5))   # lumpy crown outline
        q = d / edge
        inside = q < 1
        if not inside.any():
            continue
        if T.conifer[i]:
            prof = f32(1.0) - f32(0.75) * q
        else:
            prof = f32(0.45) + f32(0.55) * np.sqrt(np.clip(f32(1.0) - q * q, 0, 1))
        z = f32(T.base_z[i]) + f32(T.height[i]) * prof
        dd = dsm[rs, cs]
        np.copyto(dd, np.maximum(dd, z), where=inside)
        a = np.clip((f32(1.0) - q) * f32(r / ctx.g) * edge, 0, 1)
        leaf = f32(0.68) + f32(0.4) * nf + f32(0.16) * ns + f32(0.22) * gr
        col = cols[i].astype(np.float32) * leaf[..., None]
        dst = rgb[rs, cs]
        dst += (col - dst) * a[..., None]


def _draw_cars(ctx: _Ctx, rgb, dsm) -> None:
    C = ctx.layout.cars
    k = 0 if ctx.mode == 'aerial' else 1
    f32 = np.float32
    glass = np.array([32, 36, 44], np.float32)
    for i in ctx.select(ctx.layout.index.cars):
        if not C.present[i, k]:
            continue
        L_, W_ = float(C.length[i]), float(C.width[i])
        st = ctx.stamp(_rect_corners(C.xy[i], C.angle[i], L_ / 2, W_ / 2))
        if st is None or not st[1].any():
            continue
        (rsl, csl), m = st
        r0, r1, c0, c1 = rsl.start, rsl.stop, csl.start, csl.stop
        ca, sa = math.cos(C.angle[i]), math.sin(C.angle[i])
        X = (ctx.xs[c0:c1] - C.xy[i, 0])[None, :]
        Y = (ctx.ys[r0:r1] - C.xy[i, 1])[:, None]
        u = ((X * ca + Y * sa) / L_).astype(np.float32)
        v = ((Y * ca - X * sa) / W_).astype(np.float32)
        cab = (u > -0.3) & (u < 0.1)
        body = C.colour[i].astype(np.float32)
        col = np.broadcast_to(body, u.shape + (3,)).copy()
        win = ((u >= 0.1) & (u < 0.3)) | ((u <= -0.3) & (u > -0.43)) | (cab & (np.abs(v) >= 0.36))
        col[cab & (np.abs(v) < 0.36)] *= f32(1.06)
        col[win] = glass
        a = m.astype(np.float32) * np.float32(1 / 255)
        dst = rgb[r0:r1, c0:c1]
        dst += (col - dst) * a[..., None]
        z = f32(C.base_z[i]) + f32(C.height[i]) * np.where((u > -0.43) & (u < 0.3), f32(1.0), f32(0.7))
        dd = dsm[r0:r1, c0:c1]
        np.copyto(dd, np.maximum(dd, z), where=m >= 128)


def _shift(A: np.ndarray, dr: int, dc: int) -> np.ndarray:
    """out[r, c] = A[r + dr, c + dc], -inf where that falls outside."""
    out = np.full_like(A, -np.inf)
    H, W = A.shape
    rs_o = slice(max(0, -dr), min(H, H - dr))
    cs_o = slice(max(0, -dc), min(W, W - dc))
    rs_i = slice(max(0, dr), min(H, H + dr))
    cs_i = slice(max(0, dc), min(W, W + dc))
    if rs_o.start < rs_o.stop and cs_o.start < cs_o.stop:
        out[rs_o, cs_o] = A[rs_i, cs_i]
    return out


def _shadow_mask(dsm: np.ndarray, step: tuple[int, int], n_steps: int, drop: float) -> np.ndarray:
    """1 where the ray towards the sun meets higher ground within ``n_steps`` lattice steps.

    M_n(p) = max_{s=1..n} H(p + s d) - s t is built by doubling,
    M_{n+m}(p) = max(M_n(p), M_n(p + m d) - m t) with m <= n, so the cost is log2(n) passes.
    """
    a, b = step
    M = _shift(dsm, b, a) - np.float32(drop)
    n = 1
    while n < n_steps:
        m = min(n, n_steps - n)
        M = np.maximum(M, _shift(M, m * b, m * a) - np.float32(m * drop))
        n += m
    return (M > dsm + np.float32(0.05)).astype(np.float32)


def _shadow_params(layout: TownLayout, spec: TownSpec, mode: str):
    az, el = spec.mode_sun(mode)
    step, _ = sun_step(az)
    g = spec.mode_gsd(mode)
    drop = math.hypot(*step) * g * math.tan(math.radians(el))
    n = max(1, int(math.ceil((layout.top_z - layout.bottom_z) / drop)))
    return step, n, drop


def _light(ctx: _Ctx, rgb: np.ndarray, dsm: np.ndarray) -> np.ndarray:
    az_req, el = ctx.spec.mode_sun(ctx.mode)
    step, n, drop = _shadow_params(ctx.layout, ctx.spec, ctx.mode)
    az = math.radians(sun_step(az_req)[1])
    elr = math.radians(el)
    sx, sy, sz = math.cos(elr) * math.sin(az), -math.cos(elr) * math.cos(az), math.sin(elr)
    gy, gx = np.gradient(dsm, ctx.g)
    n2 = gx * gx + gy * gy
    lam = (np.float32(sz) - gx * np.float32(sx) - gy * np.float32(sy)) / np.sqrt(np.float32(1.0) + n2)
    rel = np.clip(lam / np.float32(sz), 0, 1.7)
    rel[n2 > 2.25] = 1.0          # wall pixels: the DSM's vertical steps are not surfaces
    sh = cv2.GaussianBlur(_shadow_mask(dsm, step, n, drop), (3, 3), 0.6)
    amb, dirc = (np.asarray(v, np.float32) for v in _LIGHT[ctx.mode])
    direct = (rel * (np.float32(1.0) - sh))[..., None]
    return rgb * (amb + dirc * direct)


def _pads(layout: TownLayout, spec: TownSpec, mode: str):
    base = 8
    (a, b), n, _ = _shadow_params(layout, spec, mode)
    return (base + (n * -b if b < 0 else 0), base + (n * b if b > 0 else 0),
            base + (n * -a if a < 0 else 0), base + (n * a if a > 0 else 0))


def _check_layout(layout: TownLayout, spec: TownSpec):
    ls = layout.spec
    if (ls.seed, ls.size_px, ls.gsd) != (spec.seed, spec.size_px, spec.gsd):
        raise ValueError(f"rasterize: the layout was made from TownSpec(seed={ls.seed}, size_px={ls.size_px}, "
                         f"gsd={ls.gsd}), not from the spec given (seed={spec.seed}, size_px={spec.size_px}, "
                         f"gsd={spec.gsd})")


def rasterize_window(layout: TownLayout, spec: TownSpec, window: Window | tuple | None = None,
                     mode: str = 'aerial') -> RasterWindow:
    """Render one window of a mode's map (all four rasters).  See :func:`rasterize`."""
    _check_mode(mode)
    _check_layout(layout, spec)
    n = spec.mode_size_px(mode)
    if window is None:
        window = Window(0, 0, n, n)
    elif not isinstance(window, Window):
        window = Window(*(int(v) for v in window))
    if (window.rows < 1 or window.cols < 1 or window.row0 < 0 or window.col0 < 0
            or window.row0 + window.rows > n or window.col0 + window.cols > n):
        raise ValueError(f"rasterize: window {window} is outside the {mode} map of {n} x {n} px")
    pt, pb, pl, pr = _pads(layout, spec, mode)
    ctx = _Ctx(layout, spec, mode, window.row0 - pt, window.col0 - pl,
               window.rows + pt + pb, window.cols + pl + pr)
    L = layout
    ground = L.terrain.grid(ctx.xs, ctx.ys)
    full = (slice(None), slice(None))
    rgb = _tex(ctx, 'meadow', *full)
    _draw_fields(ctx, rgb)
    areas = [L.areas[i] for i in ctx.select(L.index.areas)]
    for mat in _AREA_ORDER:
        polys = [a.polygon for a in areas if a.material == mat]
        if polys:
            _composite(ctx, rgb, ctx.poly_mask(polys), mat)
    lines = [L.lines[i] for i in ctx.select(L.index.lines)]
    for mat in ('track', 'path'):
        ls = [(ln.points, ln.width) for ln in lines if ln.material == mat]
        if ls:
            _composite(ctx, rgb, ctx.line_mask(ls), mat)
    dsm = _draw_water(ctx, rgb, ground)
    roads = [L.roads[i] for i in ctx.select(L.index.roads)]
    for mat, sel, width in (
            ('track', lambda r: r.kind == 'country', lambda r: r.width + 1.6),
            ('sidewalk', lambda r: r.sidewalk > 0, lambda r: r.width + 2 * (r.sidewalk + r.curb)),
            ('curb', lambda r: r.curb > 0, lambda r: r.width + 2 * r.curb),
            ('asphalt', lambda r: True, lambda r: r.width)):
        ls = [(r.points, width(r)) for r in roads if sel(r)]
        if ls:
            _composite(ctx, rgb, ctx.line_mask(ls), mat)
    _draw_markings(ctx, rgb)
    for mat in ('pool_rim', 'pool'):
        polys = [a.polygon for a in areas if a.material == mat]
        if polys:
            _composite(ctx, rgb, ctx.poly_mask(polys), mat)
    for mat in ('hedge', 'fence'):
        ls = [ln for ln in lines if ln.material == mat]
        if not ls:
            continue
        _composite(ctx, rgb, ctx.line_mask([(ln.points, ln.width) for ln in ls]), mat)
        himg = np.zeros((ctx.H, ctx.W), np.float32)
        for ln in ls:
            for sl, sub in ctx.stamp_line(ln.points, ctx.thickness(ln.width), aa=False):
                himg[sl][sub > 0] = ln.height
        np.copyto(dsm, np.maximum(dsm, dsm + himg), where=himg > 0)
    fac = np.zeros((ctx.H, ctx.W, 3), np.uint8)
    sty = np.zeros((ctx.H, ctx.W), np.uint8)
    _draw_cars(ctx, rgb, dsm)
    _draw_buildings(ctx, rgb, dsm, fac, sty)
    _draw_trees(ctx, rgb, dsm)
    rgb = _light(ctx, rgb, dsm)
    if mode == 'satellite':
        rgb = cv2.GaussianBlur(rgb, (0, 0), 0.8)
        grey = rgb.mean(axis=2, keepdims=True)
        rgb = (grey + np.float32(0.85) * (rgb - grey)) * np.float32(0.9) + np.float32(0.1) * _HAZE
    rgb += ctx.noises[4][..., None] * np.float32(5.0)
    cr = slice(pt, pt + window.rows), slice(pl, pl + window.cols)
    out = np.clip(rgb[cr] + np.float32(0.5), 0, 255).astype(np.uint8)
    return RasterWindow(rgb=out, dsm=np.ascontiguousarray(dsm[cr], np.float32),
                        facade=np.ascontiguousarray(fac[cr]), facade_style=np.ascontiguousarray(sty[cr]))


def rasterize(layout: TownLayout, spec: TownSpec, window=None, mode: str = 'aerial'
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One window of the mode's map: (RGB uint8, height field float32, facade RGB uint8).

    ``window`` is a :class:`Window` or ``(row0, col0, rows, cols)`` in the mode's map pixels (default:
    the whole map).  The height field is on the map's pixel grid (terrain + buildings + canopy + cars);
    :func:`generate_town` block-averages it to the mode's DSM resolution.  Windows render with a halo
    wide enough for the longest shadow, so adjacent windows join exactly.
    """
    r = rasterize_window(layout, spec, window, mode)
    return r.rgb, r.dsm, r.facade


# -------------------------------------------------------------------------------------------- write

class _PngStream:
    """Writes a PNG one band of rows at a time (the format's IDAT stream is just zlib).

    Used for maps too large to hold in memory: cv2.imwrite and GDAL's PNG driver both need the whole
    image (GDAL's PNG is CreateCopy-only, i.e. needs a complete temporary raster first).
    """

    def __init__(self, path: Path, width: int, height: int, channels: int):
        self.path, self.width, self.height, self.ch = Path(path), width, height, channels
        self.f = open(self.path, 'wb')
        self.f.write(b'\x89PNG\r\n\x1a\n')
        colour_type = {1: 0, 3: 2}[channels]
        self._chunk(b'IHDR', struct.pack('>IIBBBBB', width, height, 8, colour_type, 0, 0, 0))
        self.z = zlib.compressobj(6)
        self.rows = 0

    def _chunk(self, kind: bytes, data: bytes):
        self.f.write(struct.pack('>I', len(data)) + kind + data
                     + struct.pack('>I', zlib.crc32(kind + data) & 0xFFFFFFFF))

    def write_rows(self, rows: np.ndarray):
        rows = np.ascontiguousarray(rows, np.uint8).reshape(rows.shape[0], -1)
        if rows.shape[1] != self.width * self.ch:
            raise ValueError(f"{self.path}: row width {rows.shape[1]} != {self.width * self.ch}")
        out = np.empty((rows.shape[0], rows.shape[1] + 1), np.uint8)
        out[:, 0] = 1                                        # PNG filter 1 (Sub)
        out[:, 1:1 + self.ch] = rows[:, :self.ch]
        out[:, 1 + self.ch:] = rows[:, self.ch:] - rows[:, :-self.ch]   # uint8 wrap-around is the filter
        data = self.z.compress(out.tobytes())
        if data:
            self._chunk(b'IDAT', data)
        self.rows += rows.shape[0]

    def close(self):
        if self.rows != self.height:
            raise ValueError(f"{self.path}: wrote {self.rows} rows of {self.height}")
        self._chunk(b'IDAT', self.z.flush())
        self._chunk(b'IEND', b'')
        self.f.close()


def _block_mean(a: np.ndarray, k: int) -> np.ndarray:
    """k x k block means; a partial cell at the map's edge averages the pixels it has.  One code path
    for full and partial cells, so a block-wise run rounds exactly like a whole-map run."""
    if k == 1:
        return a.astype(np.float32)
    h, w = a.shape
    H, W = -(-h // k), -(-w // k)
    p = np.full((H * k, W * k), np.nan, np.float64)
    p[:h, :w] = a
    return np.nanmean(p.reshape(H, k, W, k), axis=(1, 3)).astype(np.float32)


def _geo_anchor(spec: TownSpec) -> dict:
    rng = np.random.default_rng([int(spec.seed), 0x6E0])
    return {'crs': 'EPSG:32633', 'origin_easting': 400000.0 + 1000.0 * int(rng.integers(0, 150)),
            'origin_northing': 5200000.0 + 1000.0 * int(rng.integers(0, 200)), 'synthetic': True}


def _write_rgb_png(path: Path, rgb: np.ndarray):
    img = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR) if rgb.ndim == 3 else rgb
    if not cv2.imwrite(str(path), img):
        raise OSError(f"cv2.imwrite failed for {path}")


def _write_mode(layout: TownLayout, spec: TownSpec, mode: str, out: Path, block_px, map_format: str,
                geo: dict) -> MapMode:
    n = spec.mode_size_px(mode)
    k = spec.dsm_factor(mode)
    g = spec.mode_gsd(mode)
    nd = -(-n // k)
    block = int(block_px) if block_px else (n if n <= 4096 else 2048)
    block = max(k, (block // k) * k)
    map_name = f'{mode}_map.png' if map_format == 'png' else f'{mode}_map.tif'
    paths = {'map': out / map_name, 'dsm': out / f'{mode}_dsm.npy', 'facade': out / f'{mode}_facade.png',
             'style': out / f'{mode}_facade_style.png'}
    dsm = np.lib.format.open_memmap(paths['dsm'], mode='w+', dtype=np.float32, shape=(nd, nd))
    single = block >= n
    tif = None
    if map_format == 'geotiff':
        import rasterio
        from rasterio.transform import Affine
        tif = rasterio.open(
            paths['map'], 'w', driver='GTiff', width=n, height=n, count=3, dtype='uint8', crs=geo['crs'],
            transform=Affine(g, 0.0, geo['origin_easting'] - g / 2, 0.0, -g, geo['origin_northing'] + g / 2),
            tiled=True, blockxsize=512, blockysize=512, compress='deflate', predictor=2, photometric='RGB',
            BIGTIFF='IF_SAFER')
    streams = {}
    if not single:
        if map_format == 'png':
            streams['map'] = _PngStream(paths['map'], n, n, 3)
        streams['facade'] = _PngStream(paths['facade'], n, n, 3)
        streams['style'] = _PngStream(paths['style'], n, n, 1)
    try:
        for r0 in range(0, n, block):
            rows = min(block, n - r0)
            strip = {'map': np.zeros((rows, n, 3), np.uint8), 'facade': np.zeros((rows, n, 3), np.uint8),
                     'style': np.zeros((rows, n), np.uint8)}
            for c0 in range(0, n, block):
                cols = min(block, n - c0)
                rw = rasterize_window(layout, spec, Window(r0, c0, rows, cols), mode)
                dm = _block_mean(rw.dsm, k)
                dsm[r0 // k:r0 // k + dm.shape[0], c0 // k:c0 // k + dm.shape[1]] = dm
                strip['map'][:, c0:c0 + cols] = rw.rgb
                strip['facade'][:, c0:c0 + cols] = rw.facade
                strip['style'][:, c0:c0 + cols] = rw.facade_style
                if tif is not None:
                    from rasterio.windows import Window as RWindow
                    tif.write(rw.rgb.transpose(2, 0, 1), window=RWindow(c0, r0, cols, rows))
            if single:
                if map_format == 'png':
                    _write_rgb_png(paths['map'], strip['map'])
                _write_rgb_png(paths['facade'], strip['facade'])
                _write_rgb_png(paths['style'], strip['style'])
            else:
                for key, s in streams.items():
                    s.write_rows(strip[key])
        for s in streams.values():
            s.close()
    finally:
        if tif is not None:
            tif.close()
        dsm.flush()
        del dsm
    off = (k - 1) / 2 * g
    return MapMode(name=mode, map_path=paths['map'], dsm_path=paths['dsm'], map_resolution=(g, g),
                   dsm_resolution=(k * g, k * g), map_origin_local=(0.0, 0.0), dsm_origin_local=(off, off),
                   extra={'facade_path': paths['facade'].name, 'facade_style_path': paths['style'].name})


def _spec_json(spec: TownSpec) -> dict:
    d = dataclasses.asdict(spec)
    return {k: (list(v) if isinstance(v, tuple) else v) for k, v in d.items()}


def generate_town(spec: TownSpec, out_dir, *, block_px: int | None = None, map_format: str = 'png') -> Path:
    """Write an AnyVisLoc scene folder for ``spec`` (both modes) and return it.

    Files: ``<mode>_map.png`` (or ``.tif``), ``<mode>_dsm.npy`` (float32), ``<mode>_facade.png`` (RGB wall
    colour per building footprint), ``<mode>_facade_style.png`` (uint8 FACADE_STYLES id) for
    mode in aerial / satellite, and ``<scene_id>_reference.json``.

    ``block_px``: the render block (default: the whole map up to 4096 px, else 2048 px blocks).  Maps
    of one block are written with cv2.imwrite; larger ones stream rows into the PNGs and write the
    DSM through a memory map, so memory stays bounded by one strip of blocks.
    ``map_format='geotiff'`` writes each map as a tiled, deflate-compressed GeoTIFF in the synthetic
    CRS instead of a PNG (readable window by window with rasterio, and by cv2.imread).
    """
    if map_format not in ('png', 'geotiff'):
        raise ValueError(f"generate_town: map_format must be 'png' or 'geotiff', got {map_format!r}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    layout = make_layout(spec)
    geo = _geo_anchor(spec)
    modes = {m: _write_mode(layout, spec, m, out, block_px, map_format, geo) for m in MODES}
    sun = {}
    for m in MODES:
        az, el = spec.mode_sun(m)
        sun[m] = {'azimuth_deg': round(sun_step(az)[1], 6), 'elevation_deg': el, 'requested_azimuth_deg': az}
    extra = {'synthetic': {
        'generator': 'anyvisloc_ros.data.synthetic.town', 'version': GENERATOR_VERSION,
        'spec': _spec_json(spec),
        'satellite_shift_m': list(spec.resolved_shift()),
        'satellite_shift_meaning': 'satellite pixel (r, c) shows local (c*res, r*res) + shift; '
                                   'the stated map_origin_local omits it (misregistration)',
        'sun': sun, 'season': {'aerial': 'summer', 'satellite': 'autumn'},
        'dsm_content': 'terrain + buildings + tree canopy + cars, block mean of a map-resolution height field',
        'facade_styles': {str(k): v for k, v in FACADE_STYLES.items()},
        'counts': {'buildings': len(layout.buildings), 'trees': int(len(layout.trees.radius)),
                   'cars': int(len(layout.cars.length)), 'roads': len(layout.roads),
                   'fields': len(layout.fields), 'water_bodies': len(layout.water)},
    }}
    write_reference(out, spec.scene_id, modes, geo=geo, extra=extra)
    return out
