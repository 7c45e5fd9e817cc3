"""The town's vector description: terrain, roads, markings, areas, lines, buildings, trees, cars, fields,
water, and the per-object bounding boxes that cull them per render window.

Geometry lives in the AnyVisLoc scene-local frame (x east, y south, metres), whose origin is the centre
of aerial pixel (0, 0).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .spec import TownSpec
from .textures import value_noise, value_noise_at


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
    material: str               # one of AREA_ORDER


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
        return rect_corners(self.centre, self.angle, self.length / 2, self.width / 2)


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
    kind: str                   # key of CROPS, in summer
    kind_satellite: str         # in autumn (the satellite image's season)
    tint: float


@dataclass(frozen=True, eq=False)
class WaterBody:
    kind: str                   # 'river' (points = centre line) | 'pond' (points = polygon)
    points: np.ndarray
    width: float                # river width (0 for ponds)
    level: float                # flat water surface (m)
    bank: float = 4.0           # bank slope width (m)


@dataclass(frozen=True, eq=False)
class LayoutIndex:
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
    index: LayoutIndex = field(repr=False)
    # (x, y, radius, 'water' | 'bare'): the open areas of a hard-case town (LayoutBuilder.open_fraction)
    open_areas: tuple[tuple[float, float, float, str], ...] = ()


def rect_corners(c, ang, a, b) -> np.ndarray:
    ca, sa = math.cos(ang), math.sin(ang)
    A, B = np.array([ca, sa]), np.array([-sa, ca])
    c = np.asarray(c, np.float64)
    return np.array([c - a * A - b * B, c + a * A - b * B, c + a * A + b * B, c - a * A + b * B])


def seg_dist(p: np.ndarray, poly: np.ndarray) -> np.ndarray:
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


def densify(pts: np.ndarray, max_len: float) -> np.ndarray:
    """Insert vertices so no segment is longer than ``max_len`` (rendering stamps segments whole)."""
    out = [pts[:1]]
    for a, b in zip(pts[:-1], pts[1:]):
        n = max(1, int(math.ceil(float(np.hypot(*(b - a))) / max_len)))
        out.append(a + (b - a) * (np.arange(1, n + 1) / n)[:, None])
    return np.vstack(out)


@dataclass
class Rect:
    """An oriented rectangle: centre, long-axis angle, half sizes a (along) and b (across)."""

    c: np.ndarray
    ang: float
    a: float
    b: float

    def w(self, s, t) -> np.ndarray:
        ca, sa = math.cos(self.ang), math.sin(self.ang)
        s, t = np.asarray(s, float), np.asarray(t, float)
        return np.stack([self.c[0] + s * ca - t * sa, self.c[1] + s * sa + t * ca], -1)

    def sub(self, s0, s1, t0, t1) -> 'Rect':
        return Rect(self.w((s0 + s1) / 2, (t0 + t1) / 2), self.ang, abs(s1 - s0) / 2, abs(t1 - t0) / 2)

    def corners(self) -> np.ndarray:
        return rect_corners(self.c, self.ang, self.a, self.b)


__all__ = ['Terrain', 'Road', 'Markings', 'Area', 'Line', 'RoofItem', 'Building', 'Trees', 'Cars', 'Field',
           'WaterBody', 'LayoutIndex', 'TownLayout', 'Rect', 'rect_corners', 'seg_dist', 'densify']
