"""Heights: the map's vertical datum -> WGS84 ellipsoidal height (NavSatFix) and MSL (MAVLink).

NavSatFix altitude is height above the WGS84 ellipsoid; MAVLink ``GPS_INPUT.alt`` is height above
mean sea level; map heights are in the map's own vertical datum (docs/design.md, Frames).  The
link between them is the geoid height ``N`` (ellipsoid minus geoid): ``h = H + N``.  ``N`` comes
from a real geoid grid through PROJ's ``vgridshift`` (EGM96: ``egm96_15.gtx`` from Debian's
``proj-data``; EGM2008: ``egm08_25.gtx``; or a grid file the user names), never from a table
written here.

What the anchor declares (:attr:`GeoAnchor.vertical_datum`):

* ``ellipsoidal`` -- map heights are already ellipsoidal, ``N`` = 0 for the NavSatFix;
* ``egm96`` / ``egm2008`` -- orthometric heights on that geoid; ``N`` from its grid;
* ``unknown`` -- ``N`` is the anchor's ``geoid_undulation`` when given.

When ``N`` cannot be had (unknown datum without an undulation, or the grid file is missing) the
heights are taken as orthometric with ``N`` = 0, so the altitude stays finite, and the vertical
variance grows by ``GEOID_SIGMA_M**2`` so that it covers the geoid's whole world range; one
warning says so (:func:`vertical_reference`, cached per anchor).

MSL for MAVLink is ``h - N_EGM96`` (EGM96 is the MSL model of GNSS receivers and of autopilots);
without the EGM96 grid the fallback undulation is used and the vertical accuracy is widened the
same way (:class:`MslModel`).
"""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np
import pyproj
import pyproj.datadir

log = logging.getLogger(__name__)

VERTICAL_DATUMS = ('ellipsoidal', 'egm96', 'egm2008', 'unknown')

#: Grid files each geoid is shipped as: PROJ's old .gtx name (Debian proj-data) and the PROJ-data CDN name.
GEOID_GRIDS = {'egm96': ('egm96_15.gtx', 'us_nga_egm96_15.tif'),
               'egm2008': ('egm08_25.gtx', 'us_nga_egm08_25.tif')}

#: The geoid stays within about -106.2 m (Indian Ocean) .. +85.8 m (New Guinea) of the ellipsoid
#: (EGM2008 extremes; EGM96 is within a metre of them).  A 1-sigma of this size covers it.
GEOID_SIGMA_M = 107.0

#: Where grids are looked for besides pyproj's own data dir (its wheel ships none).
SYSTEM_PROJ_DIRS = (Path('/usr/share/proj'), Path('/usr/local/share/proj'))


class GeoidError(ValueError):
    """A geoid grid the user named cannot be used.  The message names the file."""


def find_grid(datum: str, user_grid: str = '') -> Path | None:
    """The grid file for ``datum``: ``user_grid`` if given (must exist), else the first standard
    name found in pyproj's data dirs or the system PROJ dirs; None when there is none."""
    if user_grid:
        p = Path(user_grid).expanduser()
        if not p.is_file():
            raise GeoidError(f"geoid grid {user_grid!r} does not exist")
        return p
    if datum not in GEOID_GRIDS:
        return None
    dirs = [Path(d) for d in pyproj.datadir.get_data_dir().split(':') if d] + list(SYSTEM_PROJ_DIRS)
    for name in GEOID_GRIDS[datum]:
        for d in dirs:
            if (d / name).is_file():
                return d / name
    return None


@lru_cache(maxsize=8)
def _grid_transformer(path: str) -> pyproj.Transformer:
    # vgridshift forward adds the grid value: orthometric H -> ellipsoidal h = H + N.
    pipeline = ('+proj=pipeline +step +proj=axisswap +order=2,1 '
                '+step +proj=unitconvert +xy_in=deg +xy_out=rad '
                f'+step +proj=vgridshift +grids={path} +multiplier=1 '
                '+step +proj=unitconvert +xy_in=rad +xy_out=deg +step +proj=axisswap +order=2,1')
    try:
        return pyproj.Transformer.from_pipeline(pipeline)
    except pyproj.exceptions.ProjError as e:
        raise GeoidError(f"geoid grid {path}: PROJ cannot use it: {e}") from None


def geoid_height(grid: Path, lat, lon):
    """Geoid height ``N`` (m) from ``grid`` at WGS84 ``lat``/``lon`` (degrees, scalars or arrays)."""
    lat_a, lon_a = np.broadcast_arrays(np.asarray(lat, np.float64), np.asarray(lon, np.float64))
    try:
        _, _, n = _grid_transformer(str(grid)).transform(lat_a, lon_a, np.zeros_like(lat_a), errcheck=True)
    except pyproj.exceptions.ProjError as e:
        raise GeoidError(f"geoid grid {grid}: no value at lat {lat}, lon {lon}: {e}") from None
    n = np.asarray(n, np.float64)
    return float(n) if n.ndim == 0 else n


@dataclass(frozen=True)
class VerticalReference:
    """How map heights become ellipsoidal ones: ``h = H + N(lat, lon)``, plus a variance term."""

    datum: str
    grid: Path | None = None          # N from this grid, else ``undulation``
    undulation: float = 0.0
    extra_variance: float = 0.0       # m^2 added to the vertical variance (N unknown)
    warning: str = ''                 # why the altitude is uncertain ('' when it is not)

    def undulation_at(self, lat, lon):
        if self.grid is not None:
            return geoid_height(self.grid, lat, lon)
        return self.undulation

    def ellipsoidal_height(self, lat, lon, height):
        """Map-datum height -> WGS84 ellipsoidal height (m)."""
        h = np.asarray(height, np.float64) + np.asarray(self.undulation_at(lat, lon), np.float64)
        return float(h) if h.ndim == 0 else h


def _reference(datum: str, undulation: float | None, grid_name: str) -> VerticalReference:
    if datum not in VERTICAL_DATUMS:
        raise GeoidError(f"vertical datum {datum!r} is not one of {list(VERTICAL_DATUMS)}")
    if datum == 'ellipsoidal':
        return VerticalReference(datum)
    if datum in GEOID_GRIDS or grid_name:
        grid = find_grid(datum, grid_name)
        if grid is not None:
            return VerticalReference(datum, grid=grid)
        if undulation is not None:
            return VerticalReference(datum, undulation=undulation)
        return VerticalReference(
            datum, extra_variance=GEOID_SIGMA_M ** 2,
            warning=f"map heights are {datum} but no {datum} geoid grid was found ({' or '.join(GEOID_GRIDS[datum])} "
                    f"in {', '.join(map(str, SYSTEM_PROJ_DIRS))}; install proj-data or set the grid path): "
                    f"NavSatFix altitude = map height (N = 0), vertical sigma widened by {GEOID_SIGMA_M:.0f} m")
    if undulation is not None:
        return VerticalReference(datum, undulation=undulation)
    return VerticalReference(
        datum, extra_variance=GEOID_SIGMA_M ** 2,
        warning="the map's vertical datum is unknown and no geoid undulation is set: NavSatFix altitude = map "
                f"height (taken as MSL, N = 0), vertical sigma widened by {GEOID_SIGMA_M:.0f} m to cover the "
                "geoid; set anchor.vertical_datum (egm96, egm2008, ellipsoidal) or anchor.geoid_undulation")


@lru_cache(maxsize=32)
def _cached_reference(datum: str, undulation: float | None, grid_name: str) -> VerticalReference:
    ref = _reference(datum, undulation, grid_name)
    if ref.warning:
        log.warning(ref.warning)   # once per declaration, thanks to the cache
    return ref


def vertical_reference(anchor) -> VerticalReference:
    """The :class:`VerticalReference` of a :class:`~anyvisloc_ros.core.geo.GeoAnchor` (cached; its
    warning, if any, is logged the first time)."""
    return _cached_reference(anchor.vertical_datum, anchor.geoid_undulation, anchor.geoid_grid)


@dataclass(frozen=True)
class MslModel:
    """Ellipsoidal height -> MSL (EGM96), for MAVLink ``alt`` fields."""

    grid: Path | None
    undulation: float = 0.0       # used without a grid
    extra_variance: float = 0.0

    @classmethod
    def create(cls, grid_name: str = '', undulation: float | None = None) -> MslModel:
        grid = find_grid('egm96', grid_name)
        if grid is not None:
            return cls(grid)
        if undulation is not None and math.isfinite(undulation):
            return cls(None, float(undulation))
        return cls(None, 0.0, GEOID_SIGMA_M ** 2)

    @property
    def warning(self) -> str:
        if self.grid is not None or not self.extra_variance:
            return ''
        return ("no EGM96 grid (egm96_15.gtx; apt-get install proj-data) and no geoid undulation set: MSL altitude "
                f"= ellipsoidal height, vertical accuracy widened by {GEOID_SIGMA_M:.0f} m")

    def msl(self, lat: float, lon: float, h_ellipsoid: float) -> float:
        n = geoid_height(self.grid, lat, lon) if self.grid is not None else self.undulation
        return float(h_ellipsoid) - float(n)
