"""The query side of a frame: its height above ground, the attitude hypotheses to try, and for
each a view warped to look like a gallery tile, with its local features (docs/design.md,
Query geometry)."""
from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from anyvisloc_ros.config import LocalizerConfig
from anyvisloc_ros.core.camera import Camera, R_to_attitude, attitude_to_R, perturb_attitude
from anyvisloc_ros.core.features import Extractor, Features
from anyvisloc_ros.core.gallery import Gallery
from anyvisloc_ros.core.rectify import QueryView, axis_ground_offset, baseline_query, footprint, rectify_query
from anyvisloc_ros.core.refmap import ReferenceMap
from anyvisloc_ros.core.result import Prior


@dataclass(frozen=True)
class Shortlist:
    """A hypothesis' retrieved tiles, best first, their descriptor similarities, and the screen's
    2D agreement of the first ones (None: not screened)."""

    ranked: np.ndarray
    similarity: np.ndarray
    agreement: np.ndarray | None


@dataclass
class Hypothesis:
    """One attitude tried for the frame: its query view, the gallery level it is compared with and
    the view's features; ``heading_offset_deg`` / ``tilt_offset_deg`` the change from the prior's
    heading / tilt when it is one of an attitude search (None: that axis is not searched);
    ``shortlist`` once retrieval has run for it (the search and the candidate stage share it)."""

    view: QueryView
    feats: Features
    R_wc: np.ndarray | None
    level: int = 0
    heading_offset_deg: float | None = None
    tilt_offset_deg: float | None = None
    shortlist: Shortlist | None = None


def height_agl(prior: Prior, refmap: ReferenceMap, ground_median: float) -> float:
    """The prior's height above the ground: as given ('agl'), or above the DSM under the position
    prior (the map's median ground height without one) for a 'datum' altitude."""
    if prior.altitude_ref == 'agl':
        return float(prior.altitude)
    ground = ground_median
    if prior.position is not None:
        g = refmap.dsm_height(np.asarray(prior.position, dtype=np.float64).reshape(1, 2))[0]
        if math.isfinite(g):
            ground = float(g)
    return float(prior.altitude) - ground


def attitude_hypotheses(prior: Prior, mode: str,
                        offsets: tuple[tuple[float, float], ...] = ((0.0, 0.0),)) -> list[np.ndarray]:
    """Camera attitudes to try: the prior's own turned and tilted by each (heading, tilt) of
    ``offsets`` ('yp'), or four yaws at its tilt ('p') or at nadir."""
    R = prior.camera_R
    if mode == 'yp' and R is not None:
        return [R if (d, t) == (0, 0) else perturb_attitude(R, d, t) for d, t in offsets]
    if mode == 'p' and R is not None:
        roll, tilt, _ = R_to_attitude(R)
    else:
        roll, tilt = 0.0, 0.0
    # Without a yaw prior, the four 90-degree turns (docs/design.md, Query geometry): learned matchers
    # hold about +-45 degrees of in-plane rotation.
    return [attitude_to_R(roll, tilt, yaw) for yaw in (0.0, 90.0, 180.0, 270.0)]


def make_view(image: np.ndarray, camera: Camera, R_wc: np.ndarray, h: float, gallery: Gallery,
              cfg: LocalizerConfig) -> tuple[QueryView, int]:
    """The query view for one attitude and the gallery level whose tiles it is compared with.
    Raises QueryGeometryError when no ground is in view."""
    g = gallery
    _, tilt, yaw = R_to_attitude(R_wc)
    q_gsd = h / max(math.cos(math.radians(tilt)), 0.05) / camera.fx
    slant_size = q_gsd * min(camera.width, camera.height)
    if cfg.geometry == 'rectify' and cfg.view_extent == 'footprint':
        pts = footprint(camera, R_wc, h, cfg.max_gsd_degradation)
        level = g.level_for_size(float(np.max(pts.max(axis=0) - pts.min(axis=0))))
    else:
        level = g.level_for_size(slant_size)
    return view_at_level(image, camera, R_wc, h, gallery, level, cfg), level


def view_at_level(image: np.ndarray, camera: Camera, R_wc: np.ndarray, h: float, gallery: Gallery, level: int,
                  cfg: LocalizerConfig) -> QueryView:
    """The query view for one attitude, made to compare with the tiles of gallery ``level``."""
    lv = gallery.levels[level]
    if cfg.geometry == 'rectify' and cfg.view_extent == 'footprint':
        return rectify_query(image, camera, R_wc, h, lv.gsd, max_px=cfg.query_max_px,
                             max_degradation=cfg.max_gsd_degradation)
    if cfg.geometry == 'rectify':
        # A tile-sized square around the optical axis's ground point: the query then looks
        # like a tile to the global descriptor (no black, trapezoid-shaped margins).
        return rectify_query(image, camera, R_wc, h, lv.gsd, max_px=cfg.query_max_px,
                             max_degradation=cfg.max_gsd_degradation, size_m=lv.size_m,
                             centre=axis_ground_offset(R_wc, h))
    _, tilt, yaw = R_to_attitude(R_wc)
    return baseline_query(image, camera, yaw, tilt, h, lv.gsd, lv.tile_px)


def view_features(extractor: Extractor, view: QueryView) -> Features:
    """The view's features, less those on or next to the black border of the warp."""
    f = extractor.extract(view.image)
    if not len(f):
        return f
    m = cv2.erode(view.mask.astype(np.uint8), np.ones((7, 7), np.uint8)).astype(bool)
    xy = np.round(f.keypoints).astype(int)
    h, w = m.shape
    ok = (xy[:, 0] >= 0) & (xy[:, 1] >= 0) & (xy[:, 0] < w) & (xy[:, 1] < h)
    ok[ok] = m[xy[ok, 1], xy[ok, 0]]
    return f.subset(np.flatnonzero(ok))


def search_pool(gallery: Gallery, level: int, view: QueryView, prior: Prior, radius_m: float) -> np.ndarray:
    """The tiles of ``level`` retrieval searches: all of them without a position prior; else those
    within ``radius_m`` (0: 3 sigma of the prior, 50 m without its covariance, plus a tile) of the
    ground point the view looks at."""
    pool = gallery.tiles_of_level(level)
    if prior.position is None:
        return pool
    centre = np.asarray(prior.position, dtype=np.float64) + view.centre_ground()
    if radius_m <= 0:
        sig = 50.0
        if prior.position_cov is not None:
            sig = math.sqrt(max(np.linalg.eigvalsh(np.asarray(prior.position_cov)).max(), 0.0))
        radius_m = 3.0 * sig + gallery.levels[level].size_m
    return gallery.tiles_near(centre, radius_m, level=level)
