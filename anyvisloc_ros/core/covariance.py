"""The calibrated covariance of a fix (docs/design.md, Covariance).

The Jacobian covariance of the PnP refit alone is far too confident: the matches are
correlated, and the DSM and the rectification add errors it cannot see.  The model calibrated
by NEES (docs/benchmarks.md) scales it and adds to each horizontal variance a floor for the
map's georeferencing, a term that scales with the matched view's ground resolution and one
that scales with the DSM's cell size.
"""
from __future__ import annotations

import numpy as np

from anyvisloc_ros.config import LocalizerConfig
from anyvisloc_ros.core import pnp
from anyvisloc_ros.core.camera import Camera, Pose


def horizontal_variance_floor(cfg: LocalizerConfig, view_gsd_m: float, dsm_cell_m: float) -> float:
    """Variance (m^2) added to x and to y: georeferencing floor + view-GSD term + DSM-cell term."""
    return (cfg.sigma_floor_m ** 2 + (cfg.sigma_gsd_px * view_gsd_m) ** 2
            + (cfg.sigma_dsm_fraction * dsm_cell_m) ** 2)


def fix_covariance(pose: Pose, camera: Camera, uv: np.ndarray, xyz: np.ndarray, cfg: LocalizerConfig,
                   view_gsd_m: float, dsm_cell_m: float) -> np.ndarray:
    """6x6 (x, y, z, rx, ry, rz) covariance of a pose solved from the inliers ``uv`` <-> ``xyz``."""
    cov = pnp.pose_covariance(pose, camera, uv, xyz) * cfg.covariance_scale
    floor = horizontal_variance_floor(cfg, view_gsd_m, dsm_cell_m)
    cov[0, 0] += floor
    cov[1, 1] += floor
    return cov
