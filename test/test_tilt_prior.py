"""The IMU tilt prior in the chosen pose's refit (core/tilt_prior.py)."""
from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
from test_pnp import CAMERA, ground_points

from anyvisloc_ros.core.camera import Pose
from anyvisloc_ros.core.tilt_prior import gravity_angle_deg, refit_with_tilt_prior

# high and near nadir: where a tilt and a shift of the centre look alike
NADIR = Pose.from_attitude([412.0, -655.0, 31.0 + 130.0], 1.0, 6.0, 47.0)


def _tilted(pose: Pose, deg: float) -> Pose:
    """The pose turned ``deg`` about the map's x axis, its centre moved to keep the view's centre
    on the same ground point: the ambiguity the prior resolves."""
    dR, _ = cv2.Rodrigues(np.array([math.radians(deg), 0.0, 0.0]).reshape(3, 1))
    R = dR @ pose.R
    h = pose.C[2] - 31.0
    ground = pose.C + pose.R[:, 2] * h / -pose.R[2, 2]
    return Pose(R=R, C=ground - R[:, 2] * h / -R[2, 2])


def test_gravity_angle_ignores_the_heading():
    a = Pose.from_attitude([0, 0, 100], 2.0, 20.0, 10.0).R
    b = Pose.from_attitude([0, 0, 100], 2.0, 20.0, 130.0).R
    assert gravity_angle_deg(a, b) == pytest.approx(0.0, abs=1e-6)
    c = Pose.from_attitude([0, 0, 100], 2.0, 23.0, 10.0).R
    assert gravity_angle_deg(a, c) == pytest.approx(3.0, abs=1e-6)


def test_a_tilt_traded_for_a_shift_is_pulled_back_by_the_prior():
    rng = np.random.default_rng(11)
    uv, X = ground_points(400, 3.0, rng, pose=NADIR)
    uv = uv + rng.normal(0.0, 1.0, uv.shape)
    wrong = _tilted(NADIR, 2.0)
    assert np.linalg.norm(wrong.C[:2] - NADIR.C[:2]) > 3.0     # 2 deg at 130 m: metres off
    fit = refit_with_tilt_prior(wrong, CAMERA, uv, X, NADIR.R, sigma_deg=1.0, n_eff=50.0)
    assert fit.applied and fit.tilt_before_deg == pytest.approx(2.0, abs=1e-6)
    assert fit.tilt_after_deg < 0.3
    assert np.linalg.norm(fit.pose.C[:2] - NADIR.C[:2]) < 0.5
    # the heading is the data's, not the prior's: a prior 20 deg off in heading changes nothing
    off_heading = Pose.from_attitude(NADIR.C, 1.0, 6.0, 67.0).R
    fit2 = refit_with_tilt_prior(wrong, CAMERA, uv, X, off_heading, sigma_deg=1.0, n_eff=50.0)
    assert np.linalg.norm(fit2.pose.C[:2] - fit.pose.C[:2]) < 0.05


def test_a_prior_far_from_the_pnp_tilt_is_not_applied():
    rng = np.random.default_rng(12)
    uv, X = ground_points(200, 3.0, rng, pose=NADIR)
    far = _tilted(NADIR, 5.0).R
    fit = refit_with_tilt_prior(NADIR, CAMERA, uv, X, far, sigma_deg=1.0, n_eff=50.0)
    assert not fit.applied and fit.pose is NADIR
    assert fit.tilt_before_deg == fit.tilt_after_deg == pytest.approx(5.0, abs=1e-6)
