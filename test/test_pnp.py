"""DSM-backed PnP (core/pnp.py) on synthetic correspondences with a known pose.

Ground points are the intersections of random pixel rays with terrain a few metres high (or
flat ground, the failure mode in docs/design.md, DSM-PnP), seen from an oblique drone camera at about
150 m; 0.5 px of noise on the inliers and 40 % gross outliers.
"""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from anyvisloc_ros.core import pnp
from anyvisloc_ros.core.camera import Camera, Pose, angle_between_rotations_deg

CAMERA = Camera.from_fov(640, 480, 60.0, dist=[-0.08, 0.02, 0.0005, -0.0005, 0.0])
# Map coordinates of hundreds of metres, as on a real map (P3P loses digits there).
TRUE_POSE = Pose.from_attitude([412.0, -655.0, 31.0 + 150.0], 2.0, 30.0, 47.0)
NOISE_PX = 0.5
OUTLIER_SHARE = 0.4


def ground_points(n: int, relief_m: float, rng, pose: Pose = TRUE_POSE) -> tuple[np.ndarray, np.ndarray]:
    """Exact raw pixels (n, 2) and their map points (n, 3) on ground of random height in
    [31, 31 + relief_m] m under random pixels of the view."""
    uv = np.stack([rng.uniform(5, CAMERA.width - 6, n), rng.uniform(5, CAMERA.height - 6, n)], axis=1)
    rays = CAMERA.pixel_rays(uv) @ pose.R.T
    z = 31.0 + rng.uniform(0.0, relief_m, n)
    t = (z - pose.C[2]) / rays[:, 2]
    X = pose.C + rays * t[:, None]
    proj, front = pose.project(X, CAMERA)
    assert np.all(front) and np.allclose(proj, uv, atol=1e-6)   # the generator itself
    return uv, X


def corrupt(uv: np.ndarray, rng, noise_px: float = NOISE_PX, outlier_share: float = OUTLIER_SHARE):
    """Noisy pixels plus outliers at least 30 px from their true position; (uv, true inlier ids)."""
    n = len(uv)
    out = uv + rng.normal(0.0, noise_px, uv.shape)
    bad = rng.choice(n, int(round(outlier_share * n)), replace=False)
    for i in bad:
        while True:
            p = rng.uniform([0, 0], [CAMERA.width - 1, CAMERA.height - 1])
            if np.linalg.norm(p - uv[i]) > 30.0:
                out[i] = p
                break
    return out, np.setdiff1d(np.arange(n), bad)


def pose_errors(p: Pose, truth: Pose = TRUE_POSE) -> tuple[float, float]:
    return float(np.linalg.norm(p.C - truth.C)), angle_between_rotations_deg(p.R, truth.R)


@pytest.mark.parametrize('solver', sorted(pnp.SOLVERS))
def test_recovers_pose_and_true_inliers(solver):
    rng = np.random.default_rng(10)
    uv, X = ground_points(300, relief_m=6.0, rng=rng)
    noisy, true_in = corrupt(uv, rng)
    sol = pnp.solve(noisy, X, CAMERA, solver=solver)
    assert sol is not None
    dc, da = pose_errors(sol.pose)
    assert dc < 0.1 and da < 0.1, f"{solver}: {dc:.3f} m, {da:.3f} deg from the true pose"
    assert np.array_equal(np.sort(sol.inliers), true_in), (
        f"{solver}: {len(set(sol.inliers) - set(true_in))} false and {len(set(true_in) - set(sol.inliers))} "
        "missed inliers")
    assert sol.reproj_rms == pytest.approx(NOISE_PX * np.sqrt(2), rel=0.25)   # 2-D error of 0.5 px per axis
    assert sol.refined in ('sqpnp', 'lm', 'ransac')


@pytest.mark.parametrize('seed', [11, 20, 21])
@pytest.mark.parametrize('solver', sorted(pnp.SOLVERS))
def test_near_planar_ground(solver, seed):
    """Flat ground, where OpenCV's final EPnP refit flips to a mirror pose 150+ m away that
    explains ~15 of 120 inliers (docs/design.md, DSM-PnP); the planar-safe refit must recover."""
    rng = np.random.default_rng(seed)
    uv, X = ground_points(200, relief_m=0.0, rng=rng)
    noisy, true_in = corrupt(uv, rng)
    sol = pnp.solve(noisy, X, CAMERA, solver=solver)
    assert sol is not None
    dc, da = pose_errors(sol.pose)
    assert dc < 0.5 and da < 0.3, f"{solver} on flat ground: {dc:.3f} m, {da:.3f} deg ({len(sol.inliers)} inliers)"
    assert np.array_equal(np.sort(sol.inliers), true_in)


@pytest.mark.parametrize('seed', [12, 20])
@pytest.mark.parametrize('refine', ['sqpnp', 'lm', 'none'])
def test_refit_choices_on_flat_ground(refine, seed):
    rng = np.random.default_rng(seed)
    uv, X = ground_points(200, relief_m=0.0, rng=rng)
    noisy, true_in = corrupt(uv, rng)
    sol = pnp.solve(noisy, X, CAMERA, refine=refine)
    assert sol is not None
    if refine == 'none':
        # OpenCV's own pose, unchecked: it may be the mirror pose, but then it explains few points
        assert sol.refined == 'ransac'
        assert pose_errors(sol.pose)[0] < 0.5 or len(sol.inliers) < 0.5 * len(true_in)
    else:
        assert pose_errors(sol.pose)[0] < 0.5
        assert np.array_equal(np.sort(sol.inliers), true_in)
    # the reported RMS is that of the reported inliers under the reported pose
    e = pnp.reprojection_errors(sol.pose, CAMERA, noisy, X)
    np.testing.assert_array_equal(np.flatnonzero(e <= 8.0), np.sort(sol.inliers))
    assert sol.reproj_rms == pytest.approx(float(np.sqrt(np.mean(e[sol.inliers] ** 2))), rel=1e-9)


def test_covariance_is_spd_and_matches_the_empirical_spread():
    """NEES sanity: predicted sigmas within ~2x of the spread of 30 noise draws (no outliers,
    so the inlier set and the Jacobian are the same in every draw)."""
    rng = np.random.default_rng(13)
    uv, X = ground_points(150, relief_m=6.0, rng=rng)
    errs, covs = [], []
    for _ in range(30):
        noisy = uv + rng.normal(0.0, NOISE_PX, uv.shape)
        sol = pnp.solve(noisy, X, CAMERA)
        assert sol is not None and len(sol.inliers) == len(uv)
        cov = sol.covariance
        assert cov.shape == (6, 6) and np.all(np.isfinite(cov))
        np.testing.assert_allclose(cov, cov.T, rtol=1e-6, atol=1e-12)
        assert np.linalg.eigvalsh(0.5 * (cov + cov.T)).min() > 0, "covariance is not positive definite"
        # error in the covariance's parameters: centre, then the world-frame rotation increment w
        # with R_est = exp(w) R_true (the Jacobian's convention)
        w, _ = cv2.Rodrigues(sol.pose.R @ TRUE_POSE.R.T)
        errs.append(np.concatenate([sol.pose.C - TRUE_POSE.C, w.ravel()]))
        covs.append(cov)
    errs, covs = np.array(errs), np.array(covs)
    emp = errs.std(axis=0)
    pred = np.sqrt(np.mean([np.diag(c) for c in covs], axis=0))
    ratio = pred / emp
    names = ['Cx', 'Cy', 'Cz', 'rx', 'ry', 'rz']
    assert np.all((ratio > 0.5) & (ratio < 2.0)), (
        "predicted/empirical sigma: " + ', '.join(f"{n} {r:.2f}" for n, r in zip(names, ratio)))
    # and the full 6-D NEES averages near its 6 degrees of freedom
    nees = np.mean([e @ np.linalg.solve(c, e) for e, c in zip(errs, covs)])
    assert 3.0 < nees < 12.0, f"mean NEES {nees:.1f}, expected about 6"


def test_covariance_scales_with_noise():
    rng = np.random.default_rng(14)
    uv, X = ground_points(150, relief_m=6.0, rng=rng)
    sig = []
    for noise in (0.3, 1.2):
        sol = pnp.solve(uv + rng.normal(0.0, noise, uv.shape), X, CAMERA)
        sig.append(np.sqrt(np.diag(sol.covariance)[:3]))
    assert np.all(sig[1] / sig[0] > 2.5) and np.all(sig[1] / sig[0] < 6.5)   # about 4x


def test_too_few_points_gives_none():
    rng = np.random.default_rng(15)
    uv, X = ground_points(5, relief_m=5.0, rng=rng)
    assert pnp.solve(uv, X, CAMERA) is None
    assert pnp.solve(np.zeros((0, 2)), np.zeros((0, 3)), CAMERA) is None


def test_pure_outliers_give_no_confident_solution():
    """Random pixels against random map points: no pose explains many of them."""
    rng = np.random.default_rng(16)
    _, X = ground_points(200, relief_m=5.0, rng=rng)
    uv = np.stack([rng.uniform(0, 639, 200), rng.uniform(0, 479, 200)], axis=1)
    sol = pnp.solve(uv, X, CAMERA)
    assert sol is None or len(sol.inliers) < 20
