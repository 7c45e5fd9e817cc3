"""The calibrated covariance of a fix (docs/design.md, Covariance).

The Jacobian covariance of the PnP refit alone is far too confident: the matches are
correlated, and the DSM and the rectification add errors it cannot see.  The model calibrated
by NEES (docs/benchmarks.md) scales it and adds to each horizontal variance a floor for the
map's georeferencing, a term that scales with the matched view's ground resolution, one that
scales with the DSM's cell size, and one that scales with the ground footprint of a camera pixel
at the inliers' depth (the rectified view is resampled to the gallery's GSD, so for a high or
oblique camera it upsamples, and its GSD hides how coarse the image really saw the ground).
"""
from __future__ import annotations

import numpy as np

from anyvisloc_ros.config import LocalizerConfig
from anyvisloc_ros.core import pnp
from anyvisloc_ros.core.camera import Camera, Pose


def horizontal_variance_floor(cfg: LocalizerConfig, view_gsd_m: float, dsm_cell_m: float,
                              query_gsd_m: float = 0.0) -> float:
    """Variance (m^2) added to x and to y: georeferencing floor + view-GSD term + DSM-cell term
    + query-pixel-footprint term."""
    return (cfg.sigma_floor_m ** 2 + (cfg.sigma_gsd_px * view_gsd_m) ** 2
            + (cfg.sigma_dsm_fraction * dsm_cell_m) ** 2 + (cfg.sigma_query_px * query_gsd_m) ** 2)


def query_gsd_m(pose: Pose, camera: Camera, xyz: np.ndarray) -> float:
    """Ground footprint (m) of one camera pixel at the inliers' median depth: depth / focal length."""
    depth = (np.asarray(xyz, dtype=np.float64).reshape(-1, 3) - pose.C) @ pose.R[:, 2]
    depth = depth[np.isfinite(depth) & (depth > 0)]
    if depth.size == 0:
        return 0.0
    return float(np.median(depth)) / float(np.sqrt(camera.K[0, 0] * camera.K[1, 1]))


def fix_covariance(pose: Pose, camera: Camera, uv: np.ndarray, xyz: np.ndarray, cfg: LocalizerConfig,
                   view_gsd_m: float, dsm_cell_m: float, query_gsd: float = 0.0) -> np.ndarray:
    """6x6 (x, y, z, rx, ry, rz) covariance of a pose solved from the inliers ``uv`` <-> ``xyz``;
    ``query_gsd`` is :func:`query_gsd_m` of the same pose and inliers."""
    cov = pnp.pose_covariance(pose, camera, uv, xyz) * cfg.covariance_scale
    floor = horizontal_variance_floor(cfg, view_gsd_m, dsm_cell_m, query_gsd)
    cov[0, 0] += floor
    cov[1, 1] += floor
    return cov
