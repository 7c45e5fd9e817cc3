"""Geo anchor: the link from the ENU ``map`` frame to a projected CRS and to WGS84.

The ``map`` frame (docs/design.md, Frames) is a local ENU frame whose axes are the *grid* axes of
a projected CRS (x = easting, y = northing, metres) and whose origin is the AnyVisLoc
scene-local origin, i.e. the centre of map pixel (0, 0).  So::

    E = origin_easting + x        N = origin_northing + y        H = z + height_offset

Everything that leaves the grid (latitude/longitude, true north) goes through pyproj; no
projection maths is written here.  Two things a NavSatFix needs that the grid does not give:

* **true north** -- grid north differs from true north by the meridian convergence
  (:meth:`GeoAnchor.grid_convergence_deg`), so covariances must be rotated
  (:meth:`GeoAnchor.covariance_to_true_enu`);
* **ellipsoidal height** -- map heights are in the map's vertical datum (orthometric for
  AnyVisLoc and most DSMs), declared by :attr:`GeoAnchor.vertical_datum`.  :meth:`map_to_wgs84`
  adds only a caller-supplied undulation ``N`` (NaN when unknown); the NavSatFix altitude comes
  from :mod:`anyvisloc_ros.core.vertical`, which reads ``N`` from a geoid grid and is finite always.

Latitude/longitude are converted to WGS84 (EPSG:4326) with the operation PROJ chooses; for
NAD83 and ETRS89 frames that is usually a null (ballpark, ~1 m) datum shift, far below
visual localization errors.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import pyproj
from pyproj.enums import TransformDirection

from anyvisloc_ros.core.vertical import VERTICAL_DATUMS
from anyvisloc_ros.errors import AnyVisLocFormatError, GeoAnchorError

WGS84 = 'EPSG:4326'
GEO_SOURCES = ('reference-json', 'geotiff', 'parameter')


# -- cached pyproj objects ---------------------------------------------------------------
# Building a CRS / Transformer costs milliseconds to tens of milliseconds (database look-ups),
# so they are built once per CRS string.  pyproj >= 3.1 makes CRS, Proj and Transformer
# safe to share between threads.

@lru_cache(maxsize=32)
def _horizontal_crs(crs: str) -> pyproj.CRS:
    """Validated projected, metric, 2D CRS for ``crs`` (a compound CRS gives its horizontal part)."""
    try:
        c = pyproj.CRS.from_user_input(crs)
    except pyproj.exceptions.CRSError as e:
        raise GeoAnchorError(f"crs {crs!r} is not a CRS pyproj understands: {e}") from None
    if c.is_compound:
        horiz = [s for s in c.sub_crs_list if s.is_projected or s.is_geographic]
        if not horiz:
            raise GeoAnchorError(f"crs {crs!r}: compound CRS without a horizontal component")
        c = horiz[0]
    if not c.is_projected:
        raise GeoAnchorError(
            f"crs {crs!r} ({c.name}) is not a projected CRS; the map frame needs easting/northing "
            "in metres (e.g. a UTM zone such as EPSG:326xx)")
    axes = c.axis_info[:2]
    bad = [a for a in axes if abs(a.unit_conversion_factor - 1.0) > 1e-12]
    if len(axes) < 2 or bad:
        units = ', '.join(f"{a.name}: {a.unit_name}" for a in axes)
        raise GeoAnchorError(f"crs {crs!r} ({c.name}) must have axes in metres, has {units}")
    dirs = {a.direction.lower() for a in axes}
    if dirs != {'east', 'north'}:
        raise GeoAnchorError(
            f"crs {crs!r} ({c.name}) must have east/north axes for a north-up map, has {sorted(dirs)}")
    return c


@lru_cache(maxsize=32)
def _to_wgs84(crs: str) -> pyproj.Transformer:
    # always_xy: (easting, northing) -> (lon, lat) whatever the CRS's declared axis order.
    return pyproj.Transformer.from_crs(_horizontal_crs(crs), WGS84, always_xy=True)


@lru_cache(maxsize=32)
def _to_geodetic(crs: str) -> pyproj.Transformer:
    """Projected -> the CRS's own geographic base (what Proj.get_factors expects)."""
    c = _horizontal_crs(crs)
    return pyproj.Transformer.from_crs(c, c.geodetic_crs, always_xy=True)


@lru_cache(maxsize=32)
def _proj(crs: str) -> pyproj.Proj:
    return pyproj.Proj(_horizontal_crs(crs))


def validate_crs(crs: str) -> pyproj.CRS:
    """The horizontal :class:`pyproj.CRS` of ``crs``; raises :class:`GeoAnchorError` if unusable."""
    return _horizontal_crs(str(crs))


def _finite(name: str, v, where: str) -> float:
    try:
        f = float(v)
    except (TypeError, ValueError):
        raise GeoAnchorError(f"{where}{name} must be a number, got {v!r}") from None
    if not math.isfinite(f):
        raise GeoAnchorError(f"{where}{name} must be finite, got {v!r}")
    return f


def _as_points(a, dims: tuple[int, ...], what: str) -> np.ndarray:
    arr = np.asarray(a, dtype=np.float64)
    if arr.ndim == 0 or arr.shape[-1] not in dims:
        raise ValueError(f"{what}: expected an array of shape (..., {'|'.join(map(str, dims))}), "
                         f"got {arr.shape}")
    return arr


@dataclass(frozen=True)
class GeoAnchor:
    """Where the ``map`` frame sits in a projected CRS (see the module docstring)."""

    crs: str
    origin_easting: float
    origin_northing: float
    height_offset: float = 0.0
    geoid_undulation: float | None = None
    source: str = 'parameter'
    vertical_datum: str = 'unknown'   # one of core.vertical.VERTICAL_DATUMS
    geoid_grid: str = ''              # a geoid grid file for it ('' = the datum's standard grid)

    def __post_init__(self):
        crs = str(self.crs).strip()
        validate_crs(crs)
        object.__setattr__(self, 'crs', crs)
        for name in ('origin_easting', 'origin_northing', 'height_offset'):
            object.__setattr__(self, name, _finite(name, getattr(self, name), 'geo anchor '))
        if self.geoid_undulation is not None:
            n = _finite('geoid_undulation', self.geoid_undulation, 'geo anchor ')
            if abs(n) > 120.0:  # the geoid stays within about -106..+85 m of the ellipsoid
                raise GeoAnchorError(f"geo anchor geoid_undulation {n} m is not a plausible geoid height")
            object.__setattr__(self, 'geoid_undulation', n)
        if self.source not in GEO_SOURCES:
            raise GeoAnchorError(f"geo anchor source must be one of {GEO_SOURCES}, got {self.source!r}")
        if self.vertical_datum not in VERTICAL_DATUMS:
            raise GeoAnchorError(f"geo anchor vertical_datum must be one of {list(VERTICAL_DATUMS)}, "
                                 f"got {self.vertical_datum!r}")
        if not isinstance(self.geoid_grid, str):
            raise GeoAnchorError(f"geo anchor geoid_grid must be a file path, got {self.geoid_grid!r}")

    # -- construction ---------------------------------------------------------------------
    @classmethod
    def from_geo_block(cls, block: dict, path=None, source: str = 'reference-json') -> GeoAnchor:
        """From the reference JSON's ``geo`` block (or :meth:`to_dict` output).

        Required: ``crs``, ``origin_easting``, ``origin_northing``.  Optional: ``height_offset``,
        ``geoid_undulation``, ``vertical_datum`` (default ``unknown``), ``geoid_grid``.  Other keys (descriptions such as ``height_datum``) are ignored.
        Errors are :class:`AnyVisLocFormatError` naming ``path`` and ``geo.<field>``.
        """
        if not isinstance(block, dict):
            raise AnyVisLocFormatError(path, 'geo', f"must be an object, got {type(block).__name__}")
        for key in ('crs', 'origin_easting', 'origin_northing'):
            if key not in block:
                raise AnyVisLocFormatError(path, f'geo.{key}', "missing key")
        if not isinstance(block['crs'], str) or not block['crs'].strip():
            raise AnyVisLocFormatError(path, 'geo.crs', f"must be a CRS string such as 'EPSG:32633', "
                                                        f"got {block['crs']!r}")
        try:
            validate_crs(block['crs'])
        except GeoAnchorError as e:
            raise AnyVisLocFormatError(path, 'geo.crs', str(e)) from None
        values = {}
        for key, default in (('origin_easting', None), ('origin_northing', None),
                             ('height_offset', 0.0), ('geoid_undulation', None)):
            v = block.get(key, default)
            if v is None:
                values[key] = None
                continue
            try:
                values[key] = _finite(key, v, '')
            except GeoAnchorError as e:
                raise AnyVisLocFormatError(path, f'geo.{key}', str(e)) from None
        # A manifest written by to_dict() keeps its source; a hand-written block gets ``source``.
        if block.get('source') in GEO_SOURCES:
            source = block['source']
        datum = block.get('vertical_datum', 'unknown')
        if datum not in VERTICAL_DATUMS:
            raise AnyVisLocFormatError(path, 'geo.vertical_datum', f"must be one of {list(VERTICAL_DATUMS)}, "
                                                                   f"got {datum!r}")
        grid = block.get('geoid_grid') or ''
        if not isinstance(grid, str):
            raise AnyVisLocFormatError(path, 'geo.geoid_grid', f"must be a file path, got {grid!r}")
        try:
            return cls(crs=block['crs'], origin_easting=values['origin_easting'],
                       origin_northing=values['origin_northing'], height_offset=values['height_offset'],
                       geoid_undulation=values['geoid_undulation'], source=source, vertical_datum=datum,
                       geoid_grid=grid)
        except GeoAnchorError as e:
            raise AnyVisLocFormatError(path, 'geo', str(e)) from None

    @classmethod
    def from_parameters(cls, crs: str, origin_easting: float, origin_northing: float,
                        height_offset: float = 0.0, geoid_undulation: float | None = None,
                        vertical_datum: str = 'unknown', geoid_grid: str = '') -> GeoAnchor:
        """From node parameters; NaN ``geoid_undulation`` means unknown (ROS params have no None)."""
        if isinstance(geoid_undulation, float) and math.isnan(geoid_undulation):
            geoid_undulation = None
        return cls(crs=crs, origin_easting=origin_easting, origin_northing=origin_northing,
                   height_offset=height_offset, geoid_undulation=geoid_undulation, source='parameter',
                   vertical_datum=vertical_datum, geoid_grid=geoid_grid)

    def to_dict(self) -> dict:
        return {'crs': self.crs, 'origin_easting': self.origin_easting,
                'origin_northing': self.origin_northing, 'height_offset': self.height_offset,
                'geoid_undulation': self.geoid_undulation, 'source': self.source,
                'vertical_datum': self.vertical_datum, 'geoid_grid': self.geoid_grid}

    # -- map <-> projected ----------------------------------------------------------------
    def map_to_projected(self, xy) -> np.ndarray:
        """Map ENU (..., 2|3) -> (E, N[, H]) in :attr:`crs` (H in its vertical datum)."""
        p = _as_points(xy, (2, 3), 'map_to_projected').copy()
        p[..., 0] += self.origin_easting
        p[..., 1] += self.origin_northing
        if p.shape[-1] == 3:
            p[..., 2] += self.height_offset
        return p

    def projected_to_map(self, en) -> np.ndarray:
        p = _as_points(en, (2, 3), 'projected_to_map').copy()
        p[..., 0] -= self.origin_easting
        p[..., 1] -= self.origin_northing
        if p.shape[-1] == 3:
            p[..., 2] -= self.height_offset
        return p

    # -- map <-> WGS84 --------------------------------------------------------------------
    def map_to_wgs84(self, xyz) -> np.ndarray:
        """Map ENU (..., 3) -> (lat, lon, h_ellipsoid) in degrees/metres; h is NaN if N is unknown."""
        enh = self.map_to_projected(_as_points(xyz, (3,), 'map_to_wgs84'))
        lon, lat = _to_wgs84(self.crs).transform(enh[..., 0], enh[..., 1], errcheck=True)
        und = np.nan if self.geoid_undulation is None else self.geoid_undulation
        return np.stack([np.asarray(lat, dtype=np.float64), np.asarray(lon, dtype=np.float64),
                         enh[..., 2] + und], axis=-1)

    def wgs84_to_map(self, lat_lon_h) -> np.ndarray:
        """(lat, lon, h_ellipsoid) (..., 3) -> map ENU; z is NaN if the geoid undulation is unknown."""
        llh = _as_points(lat_lon_h, (3,), 'wgs84_to_map')
        e, n = _to_wgs84(self.crs).transform(llh[..., 1], llh[..., 0], direction=TransformDirection.INVERSE,
                                             errcheck=True)
        und = np.nan if self.geoid_undulation is None else self.geoid_undulation
        enh = np.stack([np.asarray(e, dtype=np.float64), np.asarray(n, dtype=np.float64),
                        llh[..., 2] - und], axis=-1)
        return self.projected_to_map(enh)

    # -- grid north vs true north ---------------------------------------------------------
    def grid_convergence_deg(self, xy):
        """Meridian convergence at map points (..., 2|3): the angle from true north to grid north,
        degrees, positive clockwise (grid north east of true north, as east of a UTM central
        meridian in the northern hemisphere).  A scalar for a single point."""
        p = self.map_to_projected(_as_points(xy, (2, 3), 'grid_convergence_deg'))
        lon, lat = _to_geodetic(self.crs).transform(p[..., 0], p[..., 1], errcheck=True)
        gamma = np.asarray(_proj(self.crs).get_factors(lon, lat, errcheck=True).meridian_convergence,
                           dtype=np.float64)
        return float(gamma) if gamma.ndim == 0 else gamma

    def grid_to_true_rotation(self, xy) -> np.ndarray:
        """2x2 rotation taking a horizontal vector from grid (map) axes to true east/north axes."""
        g = math.radians(float(np.asarray(self.grid_convergence_deg(xy)).ravel()[0]))
        c, s = math.cos(g), math.sin(g)
        # A grid azimuth a becomes the true azimuth a + gamma: a clockwise turn by gamma in (E, N).
        return np.array([[c, s], [-s, c]])

    def covariance_to_true_enu(self, xy, cov) -> np.ndarray:
        """Rotate a map-frame 2x2 or 3x3 position covariance (E, N[, U]) into true ENU at ``xy``."""
        cov = np.asarray(cov, dtype=np.float64)
        if cov.shape not in ((2, 2), (3, 3)):
            raise ValueError(f"covariance must be 2x2 or 3x3, got {cov.shape}")
        R = np.eye(cov.shape[0])
        R[:2, :2] = self.grid_to_true_rotation(xy)
        return R @ cov @ R.T
