"""The keypoints of a query view and a map tile that a candidate's pose says can see each other.

LighterGlue's cost grows with the product of the two keypoint counts, and every keypoint that
lies outside the other image's footprint can only be matched to a dustbin.  MNN's PnP pose is
good to a few metres, so the refine step hands LighterGlue only the co-visible keypoints, with a
margin for that error and for relief (docs/design.md, Co-visible refine).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from anyvisloc_ros.core.camera import Camera, Pose
from anyvisloc_ros.core.features import Features
from anyvisloc_ros.core.raster import RasterGrid
from anyvisloc_ros.core.rectify import QueryView
from anyvisloc_ros.core.refmap import ReferenceMap

__all__ = ['Covisible', 'covisible']


@dataclass(frozen=True)
class Covisible:
    """Indices into the view's and the tile's features."""

    query_idx: np.ndarray
    tile_idx: np.ndarray


def _inside(xy: np.ndarray, width: float, height: float, margin: float) -> np.ndarray:
    return ((xy[:, 0] >= -margin) & (xy[:, 0] <= width - 1 + margin)
            & (xy[:, 1] >= -margin) & (xy[:, 1] <= height - 1 + margin))


def covisible(pose: Pose, camera: Camera, view: QueryView, feats: Features, tile_feats: Features,
              grid: RasterGrid, refmap: ReferenceMap, margin: float) -> Covisible:
    """Query keypoints whose ground point (their ray through ``pose`` meets the tile's median DSM
    height) falls on the tile, and tile keypoints (lifted onto the DSM) that ``pose`` projects into
    the raw image; ``margin`` widens both frames by that share of their larger side."""
    tile_xy = grid.pixel_to_map(tile_feats.keypoints.astype(np.float64))
    z = refmap.dsm_height(tile_xy)
    finite = np.isfinite(z)
    if not finite.any():            # no height to place the tile at: nothing can be judged
        return Covisible(np.arange(len(feats)), np.arange(len(tile_feats)))
    z0 = float(np.median(z[finite]))
    z = np.where(finite, z, z0)
    uv, in_front = pose.project(np.concatenate([tile_xy, z[:, None]], axis=1), camera)
    m_raw = margin * max(camera.width, camera.height)
    keep_t = in_front & np.all(np.isfinite(uv), axis=1) & _inside(uv, camera.width, camera.height, m_raw)

    rays = camera.pixel_rays(view.to_raw(feats.keypoints)) @ np.asarray(pose.R).T
    down = rays[:, 2] < -1e-6
    t = np.where(down, (z0 - pose.C[2]) / np.where(down, rays[:, 2], -1.0), np.nan)
    ground = pose.C[:2] + t[:, None] * rays[:, :2]
    px = grid.map_to_pixel(ground)
    rows, cols = grid.shape
    keep_q = down & (t > 0) & np.all(np.isfinite(px), axis=1) & _inside(px, cols, rows, margin * max(rows, cols))
    return Covisible(np.flatnonzero(keep_q), np.flatnonzero(keep_t))
