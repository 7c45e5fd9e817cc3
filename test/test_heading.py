"""The heading-bias estimate and the split attitude gate (core/heading.py, core/gates.py): the
heading offset between two attitudes at every tilt and across +-180 degrees, the estimator's
convergence under noise, its wrap-around, outliers and restarts, and the split gate next to the
combined one it leaves the default."""
from __future__ import annotations

import math

import numpy as np
import pytest

from anyvisloc_ros.config import GateConfig, build_config
from anyvisloc_ros.core import gates
from anyvisloc_ros.core.camera import R_to_attitude, attitude_to_R
from anyvisloc_ros.core.heading import (HeadingBias, heading_offset_deg, split_attitude_error_deg, turn_heading,
                                        wrap_deg)
from anyvisloc_ros.core.result import Prior, Reason

LIMITS = GateConfig(prior_sigmas=2.0)     # max_attitude_error_deg 10; 2 sigmas keep the arithmetic below plain


def test_wrap():
    assert [wrap_deg(a) for a in (0.0, 180.0, -180.0, 190.0, -190.0, 359.0, 720.5)] == \
        [0.0, -180.0, -180.0, -170.0, 170.0, -1.0, 0.5]


@pytest.mark.parametrize('tilt', [0.0, 0.3, 30.0, 60.0])
@pytest.mark.parametrize('yaw, turn', [(10.0, 15.0), (350.0, 20.0), (170.0, 175.0), (5.0, -179.0), (90.0, -15.0)])
def test_heading_offset(tilt, yaw, turn):
    """The offset is the heading turn, whatever the tilt (nadir included) and across +-180."""
    R_prior = attitude_to_R(4.0, tilt, yaw)
    R_turned = attitude_to_R(4.0, tilt, yaw + turn)
    assert heading_offset_deg(R_turned, R_prior) == pytest.approx(wrap_deg(turn), abs=1e-6)
    np.testing.assert_allclose(turn_heading(R_prior, turn), R_turned, atol=1e-9)
    tilt_err, heading_err = split_attitude_error_deg(R_turned, R_prior)
    assert tilt_err == pytest.approx(0.0, abs=1e-4) and heading_err == pytest.approx(abs(wrap_deg(turn)), abs=1e-6)


def test_turn_heading_turns_only_the_heading():
    R = attitude_to_R(3.0, 35.0, 200.0)
    roll, tilt, yaw = R_to_attitude(turn_heading(R, 15.0))
    assert (roll, tilt, yaw) == (pytest.approx(3.0), pytest.approx(35.0), pytest.approx(215.0))


@pytest.mark.parametrize('tilt', [0.0, 35.0])
def test_split_error_of_a_tilt_change_is_tilt(tilt):
    tilt_err, heading_err = split_attitude_error_deg(attitude_to_R(0.0, tilt + 12.0, 70.0),
                                                     attitude_to_R(0.0, tilt, 70.0))
    assert tilt_err == pytest.approx(12.0, abs=1e-6) and heading_err == pytest.approx(0.0, abs=1e-6)


def _fixes(bias: float, noise: float, n: int, seed: int):
    rng = np.random.default_rng(seed)
    return [wrap_deg(bias + rng.normal(0.0, noise)) for _ in range(n)]


@pytest.mark.parametrize('seed', range(5))
def test_bias_converges_to_15_deg_within_5_fixes(seed):
    """Measurements 15 deg +- 2 deg (1-sigma): within 5 fixes the estimate is within 2 deg and
    its sigma under 1 deg (2 / sqrt(5) = 0.9); its sigma shrinks with every fix."""
    est = HeadingBias(noise_deg=2.0, drift_deg_s=0.05)
    assert est.estimate is None and est.at(0.0) is None
    sigmas = []
    for k, z in enumerate(_fixes(15.0, 2.0, 5, seed)):
        assert est.update(z, float(k))
        sigmas.append(est.estimate.sigma_deg)
    assert abs(est.estimate.bias_deg - 15.0) < 2.0
    assert est.estimate.sigma_deg < 1.0 and est.estimate.fixes == 5
    assert sigmas == sorted(sigmas, reverse=True) and sigmas[0] == pytest.approx(2.0)


@pytest.mark.parametrize('bias', [178.0, -179.0, 180.0])
def test_bias_near_180_wraps(bias):
    """Measurements straddle +-180: the estimate stays next to the bias on the circle (a plain
    mean of the numbers would land near 0)."""
    est = HeadingBias(noise_deg=3.0, drift_deg_s=0.0)
    zs = _fixes(bias, 3.0, 20, seed=4)
    assert min(zs) < -170.0 and max(zs) > 170.0
    for k, z in enumerate(zs):
        assert est.update(z, float(k))
    assert abs(wrap_deg(est.estimate.bias_deg - bias)) < 2.0
    assert -180.0 <= est.estimate.bias_deg < 180.0


def test_outliers_are_not_fused_and_a_run_of_them_restarts():
    est = HeadingBias(noise_deg=2.0, drift_deg_s=0.0)
    for k, z in enumerate(_fixes(15.0, 2.0, 6, seed=1)):
        est.update(z, float(k))
    before = est.estimate
    assert not est.update(70.0, 10.0)
    assert est.estimate == before                     # one outlier moves nothing
    assert est.update(before.bias_deg + 1.0, 11.0)    # and a good one is still fused
    pulled, var = est.estimate.bias_deg, est.estimate.sigma_deg ** 2
    # 7 deg off: past the Huber bound (2 sigmas) but inside the outlier one (4): fused with less weight
    assert 2.0 * math.sqrt(var + 4.0) < 7.0 < 4.0 * math.sqrt(var + 4.0)
    assert est.update(pulled + 7.0, 12.0)
    plain_kalman = var / (var + 4.0) * 7.0
    assert 0.0 < est.estimate.bias_deg - pulled < 0.8 * plain_kalman
    assert not est.update(-40.0, 13.0) and not est.update(-40.5, 14.0) and est.restarts == 0
    assert not est.update(-39.5, 15.0)                # the third in a row: the bias has changed
    assert est.restarts == 1 and est.estimate.bias_deg == pytest.approx(-39.5) and est.estimate.fixes == 1


def test_drift_grows_the_sigma_and_reset_forgets():
    est = HeadingBias(noise_deg=2.0, drift_deg_s=0.1)
    est.update(15.0, 0.0)
    assert est.at(0.0).sigma_deg == pytest.approx(2.0)
    assert est.at(100.0).sigma_deg == pytest.approx(math.sqrt(4.0 + 0.01 * 100.0))
    est.reset()
    assert est.estimate is None
    with pytest.raises(ValueError, match='finite'):
        est.update(float('nan'), 1.0)
    with pytest.raises(ValueError, match='noise_deg'):
        HeadingBias(noise_deg=0.0, drift_deg_s=0.0)


# -- the split attitude gate -------------------------------------------------------------------

def _verdict(R_pnp, R_prior, sigma, mode='yp', tilt_sigma=0.0):
    att = gates.attitude_errors(R_pnp, R_prior, mode, sigma, tilt_sigma, LIMITS)
    v = gates.GateInputs(limits=LIMITS, n_inliers=100, n_matches=200, reproj_rms=1.0,
                         position=np.array([50.0, -50.0, 130.0]), map_bounds=(0.0, -100.0, 100.0, 0.0),
                         height_agl_m=100.0, altitude_error_m=1.0, sigma_xy_m=2.0, attitude_error_deg=att.error,
                         attitude_tolerance_deg=att.tolerance, heading_error_deg=att.heading,
                         heading_tolerance_deg=att.heading_tolerance)
    return gates.judge(v)


def test_split_gate_takes_a_declared_heading_error_and_still_rejects_tilt():
    R_true = attitude_to_R(0.0, 30.0, 115.0)
    R_imu = attitude_to_R(0.0, 30.0, 100.0)               # 15 deg heading error
    combined = _verdict(R_true, R_imu, 0.0)
    assert combined.reason is Reason.ATTITUDE_MISMATCH and combined.values['attitude_error_deg'] == pytest.approx(15.0)
    assert 'heading_error_deg' not in combined.values
    split = _verdict(R_true, R_imu, 10.0)                # tolerance 10 + 2 x 10 = 30 deg
    assert split.reason is None
    assert split.values['heading_error_deg'] == pytest.approx(15.0)
    assert split.values['attitude_error_deg'] == pytest.approx(0.0, abs=1e-4)
    tilted = _verdict(attitude_to_R(0.0, 42.0, 115.0), R_imu, 10.0)   # 12 deg of tilt on top
    assert tilted.reason is Reason.ATTITUDE_MISMATCH and 'attitude' in tilted.detail
    assert tilted.values['attitude_error_deg'] == pytest.approx(12.0, abs=0.5)
    far = _verdict(attitude_to_R(0.0, 30.0, 135.0), R_imu, 10.0)      # 35 deg > 30
    assert far.reason is Reason.ATTITUDE_MISMATCH and 'heading' in far.detail and 'tolerance 30.0' in far.detail
    assert _verdict(attitude_to_R(0.0, 30.0, 125.0), R_imu, 5.0).reason is Reason.ATTITUDE_MISMATCH   # 25 > 20


def test_a_declared_tilt_sigma_widens_the_tilt_check_only():
    """tilt_sigma_deg 10: the tilt may be 10 + 2 x 10 = 30 deg off; the heading stays at 10."""
    R_imu = attitude_to_R(0.0, 30.0, 100.0)
    tilted = attitude_to_R(0.0, 55.0, 100.0)                            # 25 deg of tilt
    assert _verdict(tilted, R_imu, 0.0).reason is Reason.ATTITUDE_MISMATCH
    ok = _verdict(tilted, R_imu, 0.0, tilt_sigma=10.0)
    assert ok.reason is None and ok.values['attitude_error_deg'] == pytest.approx(25.0, abs=0.5)
    far = _verdict(attitude_to_R(0.0, 65.0, 100.0), R_imu, 0.0, tilt_sigma=10.0)   # 35 > 30
    assert far.reason is Reason.ATTITUDE_MISMATCH and 'tolerance 30.0' in far.detail
    turned = _verdict(attitude_to_R(0.0, 30.0, 115.0), R_imu, 0.0, tilt_sigma=10.0)  # 15 deg heading, none declared
    assert turned.reason is Reason.ATTITUDE_MISMATCH and 'heading' in turned.detail


def test_split_gate_needs_a_yaw_prior():
    """Prior mode 'p' compares the tilt only, as before, whatever the heading sigma; a declared
    tilt sigma widens it."""
    R_pnp, R_prior = attitude_to_R(0.0, 30.0, 100.0), attitude_to_R(0.0, 34.0, 10.0)
    assert gates.attitude_errors(R_pnp, R_prior, 'p', 10.0, 0.0, LIMITS) == \
        gates.AttitudeErrors(gates.attitude_error_deg(R_pnp, R_prior, 'p'), LIMITS.max_attitude_error_deg)
    assert gates.attitude_errors(R_pnp, R_prior, 'p', 0.0, 5.0, LIMITS).tolerance == pytest.approx(20.0)


def test_default_config_keeps_the_combined_gate():
    """At the defaults (heading_sigma_deg 0: the offline samples' exact prior) the attitude decision
    is the combined angle, no heading check, over random attitude pairs and both prior modes."""
    cfg = build_config().localizer
    assert cfg.heading_sigma_deg == 0.0 and cfg.tilt_sigma_deg == 0.0
    assert Prior(None, 1.0).heading_sigma_deg is None
    rng = np.random.default_rng(3)
    for _ in range(200):
        a, b = rng.uniform([-10, 0, 0], [10, 60, 360]), rng.uniform([-10, 0, 0], [10, 60, 360])
        Ra, Rb = attitude_to_R(*a), attitude_to_R(*b)
        for mode in ('yp', 'p'):
            assert gates.attitude_errors(Ra, Rb, mode, cfg.heading_sigma_deg, cfg.tilt_sigma_deg, cfg.gates) == \
                gates.AttitudeErrors(gates.attitude_error_deg(Ra, Rb, mode), cfg.gates.max_attitude_error_deg)


@pytest.mark.parametrize('bad', [float('nan'), float('inf'), -1.0])
def test_a_bad_heading_sigma_is_a_bad_prior(bad):
    with pytest.raises(ValueError, match='heading sigma'):
        Prior(attitude=np.eye(3), altitude=100.0, heading_sigma_deg=bad).validate()
    Prior(attitude=np.eye(3), altitude=100.0, heading_sigma_deg=0.0).validate()
