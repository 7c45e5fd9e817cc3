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


def test_query_gsd_is_the_pixel_footprint_at_the_inliers_median_depth():
    from anyvisloc_ros.core.covariance import query_gsd_m
    rng = np.random.default_rng(3)
    _, X = ground_points(300, 0.0, rng)
    depth = (X - TRUE_POSE.C) @ TRUE_POSE.R[:, 2]
    f = np.sqrt(CAMERA.K[0, 0] * CAMERA.K[1, 1])
    assert query_gsd_m(TRUE_POSE, CAMERA, X) == pytest.approx(np.median(depth) / f, rel=1e-12)
    # a camera 150 m over flat ground at 30 deg tilt: the median depth is near 150 / cos(30 deg)
    assert 150.0 / np.cos(np.radians(30)) / f * 0.8 < query_gsd_m(TRUE_POSE, CAMERA, X) < 150.0 / f * 1.6
    # points behind the camera or not finite are not depths; none at all gives no term
    assert query_gsd_m(TRUE_POSE, CAMERA, np.full((4, 3), np.nan)) == 0.0


def test_the_query_term_adds_its_variance_on_x_and_y_only():
    rng = np.random.default_rng(5)
    uv, X = ground_points(200, 6.0, rng)
    base = LocalizerConfig(sigma_floor_m=0.5, sigma_gsd_px=2.5, sigma_dsm_fraction=0.2, sigma_query_px=0.0)
    cfg = LocalizerConfig(sigma_floor_m=0.5, sigma_gsd_px=2.5, sigma_dsm_fraction=0.2, sigma_query_px=2.0)
    a = fix_covariance(TRUE_POSE, CAMERA, uv, X, base, view_gsd_m=0.2, dsm_cell_m=0.5, query_gsd=0.4)
    b = fix_covariance(TRUE_POSE, CAMERA, uv, X, cfg, view_gsd_m=0.2, dsm_cell_m=0.5, query_gsd=0.4)
    added = b - a
    np.testing.assert_allclose(np.diag(added)[:2], [0.64, 0.64], rtol=1e-12)    # (2 px * 0.4 m)^2
    added[0, 0] = added[1, 1] = 0.0
    assert np.all(added == 0.0)
