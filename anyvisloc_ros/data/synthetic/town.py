"""Deterministic procedural town: the project's own test bed and demo scene (no third-party data).

* :func:`make_layout` (``builder.py``, ``streets.py``, ``blocks.py``) builds the vector description of a
  town from a seed (``layout.py``): a road grid with arterial roads, lane markings, sidewalks and
  crossings, an organic ring road, buildings with real heights and flat / gable / hip roofs, trees,
  crop fields, parking lots with cars, a river or pond.
* :func:`rasterize` (``ortho.py``) turns any window of it into an RGB orthophoto, a height field and a
  facade raster at the GSD of a mode (``'aerial'`` or ``'satellite'``): ground textures
  (``ground.py``), buildings, trees and cars, then hill shading and cast shadows computed from the
  height field for that mode's sun (``lighting.py``).
* :func:`generate_town` (``writer.py``) writes an AnyVisLoc scene folder with both modes, block by
  block, so a 20000 x 20000 px map is produced in bounded memory.

Textures are functions of world coordinates (``textures.py``) and every object is drawn from the same
fixed-point vertices in every window (``canvas.py``), so a block-wise render equals the whole-map
render exactly.  This module names the town's public surface in one place.
"""
from __future__ import annotations

from .builder import make_layout
from .canvas import RasterWindow, Window
from .layout import TownLayout
from .lighting import sun_step
from .ortho import rasterize, rasterize_window
from .spec import FACADE_STYLES, GENERATOR_VERSION, MODES, TownSpec
from .writer import generate_town

__all__ = ['TownSpec', 'MODES', 'FACADE_STYLES', 'GENERATOR_VERSION', 'TownLayout', 'make_layout', 'Window',
           'RasterWindow', 'rasterize', 'rasterize_window', 'sun_step', 'generate_town']
