"""Edits that make a reference map differ from the world: buildings and cars left out of one of
the two layouts, and a scene's rasters displaced (shifted and turned) after they are written.

The displacement is expressed in the scene-local frame (x east, y south, metres): a feature the
world has at stated position ``p`` appears on the displaced map at
``centre + R(rotate) (p - centre) + shift``, with ``R`` turning the map content clockwise as seen
north-up.  The reference JSON keeps the stated registration, so the map is misregistered by
exactly that much.
"""
from __future__ import annotations

import dataclasses
import math

import cv2
import numpy as np

from ..anyvisloc import AnyVisLocFormatError, read_reference
from .layout import TownLayout


def without_buildings(layout: TownLayout, drop: np.ndarray) -> TownLayout:
    """``layout`` without the buildings where ``drop`` (bool, one per building) is set."""
    drop = np.asarray(drop, bool)
    if drop.shape != (len(layout.buildings),):
        raise ValueError(f"without_buildings: drop must have one flag per building ({len(layout.buildings)}), "
                         f"got shape {drop.shape}")
    keep = ~drop
    return dataclasses.replace(
        layout, buildings=tuple(b for b, k in zip(layout.buildings, keep) if k),
        index=dataclasses.replace(layout.index, buildings=layout.index.buildings[keep]))


def with_car_presence(layout: TownLayout, present: np.ndarray) -> TownLayout:
    """``layout`` with each car's presence per mode (N, 2) bool: [aerial, satellite] replaced."""
    present = np.asarray(present, bool)
    if present.shape != layout.cars.present.shape:
        raise ValueError(f"with_car_presence: present must be {layout.cars.present.shape}, got {present.shape}")
    return dataclasses.replace(layout, cars=dataclasses.replace(layout.cars, present=present))


def displacement_matrix(origin, res: float, centre, shift_m, rotate_deg: float) -> np.ndarray:
    """The 2 x 3 affine from source to displaced pixel (col, row) of a raster whose pixel (0, 0)
    centre is at local ``origin`` and whose pixels are ``res`` metres."""
    th = math.radians(rotate_deg)
    A = np.array([[math.cos(th), -math.sin(th)], [math.sin(th), math.cos(th)]])
    o, c, d = (np.asarray(v, np.float64) for v in (origin, centre, shift_m))
    t = (A @ (o - c) + c + d - o) / res
    return np.hstack([A, t[:, None]])


def _warp(img: np.ndarray, M: np.ndarray, nearest: bool) -> np.ndarray:
    h, w = img.shape[:2]
    return cv2.warpAffine(img, M, (w, h), flags=cv2.INTER_NEAREST if nearest else cv2.INTER_LINEAR,
                          borderMode=cv2.BORDER_REPLICATE)


def displace_scene(scene_dir, shift_m: tuple[float, float], rotate_deg: float, centre) -> None:
    """Displace every mode's map, DSM and facade rasters of a written scene in place, turning about
    the local point ``centre``.

    Each raster is read whole (the hard-case towns are small; the block-wise writer is not needed).
    The ortho and DSM are resampled bilinearly, the facade rasters by nearest neighbour (they hold
    ids and flat colours); the border is replicated.
    """
    ref = read_reference(scene_dir)
    for name, m in ref.modes.items():
        if max(abs(m.map_resolution[0] - m.map_resolution[1]), abs(m.dsm_resolution[0] - m.dsm_resolution[1])) > 1e-9:
            raise AnyVisLocFormatError(ref.path, f"modes.{name}", "displace_scene needs square pixels")
        M = displacement_matrix(m.map_origin_local, m.map_resolution[0], centre, shift_m, rotate_deg)
        rasters = [(m.map_path, False)] + [(ref.folder / m.extra[k], True)
                                           for k in ('facade_path', 'facade_style_path') if k in m.extra]
        for path, nearest in rasters:
            img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
            if img is None or not cv2.imwrite(str(path), _warp(img, M, nearest)):
                raise AnyVisLocFormatError(path, None, "could not read and rewrite the raster")
        dsm_origin = np.add(m.map_origin_local, m.dsm_origin_local)
        Md = displacement_matrix(dsm_origin, m.dsm_resolution[0], centre, shift_m, rotate_deg)
        dsm = np.load(m.dsm_path)
        np.save(m.dsm_path, _warp(np.ascontiguousarray(dsm, np.float32), Md, False))


__all__ = ['without_buildings', 'with_car_presence', 'displacement_matrix', 'displace_scene']
