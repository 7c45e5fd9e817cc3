"""The covariance model of a fix (core/covariance.py): the scaled Jacobian covariance of the
PnP refit, plus a horizontal floor from the georeferencing, the view's GSD and the DSM cell."""
from __future__ import annotations

import numpy as np
import pytest
from test_pnp import CAMERA, TRUE_POSE, ground_points

from anyvisloc_ros.config import LocalizerConfig
from anyvisloc_ros.core import pnp
from anyvisloc_ros.core.covariance import fix_covariance, horizontal_variance_floor


def test_floor_terms():
    cfg = LocalizerConfig(sigma_floor_m=0.5, sigma_gsd_px=2.5, sigma_dsm_fraction=0.2)
    # 0.5^2 + (2.5 * 0.4)^2 + (0.2 * 30)^2 = 0.25 + 1 + 36
    assert horizontal_variance_floor(cfg, view_gsd_m=0.4, dsm_cell_m=30.0) == pytest.approx(37.25, rel=1e-12)
    assert horizontal_variance_floor(LocalizerConfig(sigma_floor_m=0.0, sigma_gsd_px=0.0, sigma_dsm_fraction=0.0),
                                     0.4, 30.0) == 0.0


def test_fix_covariance_is_the_scaled_jacobian_plus_the_floor_on_x_and_y():
    rng = np.random.default_rng(5)
    uv, X = ground_points(200, 6.0, rng)
    uv = uv + rng.normal(0.0, 0.5, uv.shape)
    cfg = LocalizerConfig(covariance_scale=3.0, sigma_floor_m=0.5, sigma_gsd_px=2.5, sigma_dsm_fraction=0.2)
    jac = pnp.pose_covariance(TRUE_POSE, CAMERA, uv, X)
    cov = fix_covariance(TRUE_POSE, CAMERA, uv, X, cfg, view_gsd_m=0.2, dsm_cell_m=0.5)
    floor = 0.25 + 0.25 + 0.01
    expect = 3.0 * jac
    expect[0, 0] += floor
    expect[1, 1] += floor
    np.testing.assert_allclose(cov, expect, rtol=1e-12, atol=0.0)
    assert cov[2, 2] == pytest.approx(3.0 * jac[2, 2], rel=1e-12)   # height: no floor
    # half a pixel of noise at ~150 m: the Jacobian part alone is centimetres; the floor dominates
    assert 3.0 * jac[0, 0] < 0.05 < floor
