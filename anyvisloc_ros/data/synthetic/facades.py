"""Walls in a rendered view: the procedural facade (storeys, windows, doors, parapet) and the wall colour
raster a scene may declare (``facade_path`` of its map mode)."""
from __future__ import annotations

import functools
from pathlib import Path

import cv2
import numpy as np

from ..anyvisloc import AnyVisLocFormatError, read_reference

#: Generic wall colours for maps without a facade raster (plaster, brick, concrete, sandstone...).
WALL_PALETTE = np.array([[222, 214, 196], [186, 98, 74], [168, 166, 160], [214, 188, 140],
                         [236, 232, 224], [150, 120, 96], [196, 170, 150], [120, 128, 136]],
                        dtype=np.float32)
# Sun direction in the map frame (from the south-east, 45 deg up) for the wall lighting.
_SUN = np.array([0.5, -0.5, 0.7071])
_FLOOR_M = 3.0       # storey height
_BAY_M = 3.2         # window spacing along a wall


def cell_hash01(*ints: np.ndarray) -> np.ndarray:
    """Deterministic per-cell pseudo-random numbers in [0, 1) (integer hash, no RNG state)."""
    h = np.full(np.shape(ints[0]), 0x9E3779B9, dtype=np.uint64)
    for v in ints:
        v = np.asarray(v).astype(np.int64).astype(np.uint64)
        h ^= v + np.uint64(0x7F4A7C15) + (h << np.uint64(6)) + (h >> np.uint64(2))
        h *= np.uint64(0xBF58476D1CE4E5B9)
        h ^= h >> np.uint64(31)
    return (h >> np.uint64(11)).astype(np.float64) / float(1 << 53)


def is_vegetation(rgb: np.ndarray) -> np.ndarray:
    r, g, b = rgb[:, 0], rgb[:, 1], rgb[:, 2]
    return (2 * g - r - b > 18.0) & (g > 40.0)


def shade_facade(x, y, z, normal, base, top, wall_rgb) -> np.ndarray:
    """Procedural facade colour (float32 RGB) for wall hits.

    ``(x, y, z)`` is the hit point, ``normal`` the outward horizontal wall normal, ``base`` and
    ``top`` the surface heights at the wall's foot and top, ``wall_rgb`` the wall colour.
    Storeys of :data:`_FLOOR_M` and bays of :data:`_BAY_M` carry framed, bluish windows; the
    ground floor gets a door in some bays; the top gets a darker parapet band.
    """
    nx, ny = normal[:, 0], normal[:, 1]
    u = x * (-ny) + y * nx                      # along the wall
    s = z - base                                # height above the wall's foot
    height = np.maximum(top - base, 0.1)
    storey = np.floor(s / _FLOOR_M)
    fs = s - storey * _FLOOR_M                   # position within the storey
    bay = np.floor(u / _BAY_M)
    fu = u - bay * _BAY_M
    colour = wall_rgb.astype(np.float32).copy()
    # subtle per-storey plaster variation so walls are not flat
    colour *= (0.94 + 0.06 * cell_hash01(bay // 3, storey))[:, None].astype(np.float32)

    full_storey = s + (_FLOOR_M - fs) <= height - 0.4     # the storey ends below the parapet
    win_u = (fu > 0.9) & (fu < _BAY_M - 0.9)
    win_s = (fs > 0.9) & (fs < 2.3)
    ground = storey == 0
    door_bay = cell_hash01(np.floor(u / (_BAY_M * 4)), np.round(nx * 4), np.round(ny * 4)) < 0.6
    door = ground & door_bay & (np.floor(fu / (_BAY_M / 3)) == 1) & (bay % 4 == 1) & (s < 2.3)
    window = win_u & win_s & full_storey & ~(ground & door_bay & (bay % 4 == 1))
    frame = window & ((fu < 1.02) | (fu > _BAY_M - 1.02) | (fs < 1.02) | (fs > 2.18))
    pane = window & ~frame
    mullion = pane & (np.abs(fu - _BAY_M / 2) < 0.05)
    # windows reflect the sky: bluish, brighter on walls facing away from the sun
    pane_rgb = np.array([52, 70, 96], dtype=np.float32) + 30.0 * cell_hash01(bay, storey, 7)[:, None].astype(np.float32)
    colour[pane] = pane_rgb[pane]
    colour[frame | mullion] = np.array([214, 212, 204], dtype=np.float32)
    colour[door] = np.array([92, 62, 44], dtype=np.float32)
    parapet = (top - z) < 0.45
    colour[parapet] *= 0.8
    # Lambert on the wall orientation, with a strong ambient term (sky light)
    lit = 0.62 + 0.38 * np.clip(nx * _SUN[0] + ny * _SUN[1], 0.0, 1.0) / np.hypot(_SUN[0], _SUN[1])
    return colour * lit[:, None].astype(np.float32)


@functools.lru_cache(maxsize=4)
def _load_facade_raster(path: str) -> np.ndarray:
    p = Path(path)
    if p.suffix == '.npy':
        arr = np.load(p, mmap_mode='r')
    else:
        bgr = cv2.imread(str(p), cv2.IMREAD_COLOR)
        if bgr is None:
            raise AnyVisLocFormatError(p, 'facade_path', "facade raster is not a readable image")
        arr = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
    if arr.ndim != 3 or arr.shape[2] < 3:
        raise AnyVisLocFormatError(p, 'facade_path', f"facade raster must be RGB (H, W, 3), got {arr.shape}")
    return arr


def auto_facade(refmap) -> np.ndarray | None:
    """The facade raster the scene declares (``facade_path`` of its map mode), if any.

    A ReferenceMap opened from an AnyVisLoc scene knows its map file and mode name; the scene's
    reference JSON next to the map file says whether a facade raster exists.
    """
    arr = getattr(refmap, 'facade', None)
    if isinstance(arr, np.ndarray):
        return arr
    map_path = getattr(refmap, 'ortho_path', None)
    mode = getattr(refmap, 'mode', None)
    if map_path is None or not isinstance(mode, str):
        return None
    try:
        ref = read_reference(Path(map_path).parent)
        m = ref.mode(mode)
    except AnyVisLocFormatError:
        return None   # a GeoTIFF pair, or a folder that is not a scene: no facade raster
    rel = m.extra.get('facade_path')
    if not rel:
        return None
    p = Path(rel) if Path(rel).is_absolute() else ref.folder / rel
    if not p.exists():
        raise AnyVisLocFormatError(ref.path, f"modes.{mode}.facade_path", f"file not found: {p}")
    arr = _load_facade_raster(str(p))
    if arr.shape[:2] != tuple(refmap.ortho.shape):
        raise AnyVisLocFormatError(ref.path, f"modes.{mode}.facade_path",
                                   f"facade raster is {arr.shape[:2]} but the map is {tuple(refmap.ortho.shape)}")
    return arr


__all__ = ['WALL_PALETTE', 'cell_hash01', 'is_vegetation', 'shade_facade', 'auto_facade']
