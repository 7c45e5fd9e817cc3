"""DSM-backed PnP: RANSAC with a minimal solver at the paper's defaults, a planar-safe refit, and a
covariance from the reprojection Jacobian.

docs/design.md, DSM-PnP: OpenCV's RANSAC with a final EPnP refit on near-planar ground once returned
a pose 90 m off with 160+ good inliers.  So the refit uses SQPnP (globally optimal, fine on
planes) followed by LM, and is only kept when it explains the RANSAC inliers at least as well.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from anyvisloc_ros.core.camera import Camera, Pose

SOLVERS = {'p3p': cv2.SOLVEPNP_P3P, 'ap3p': cv2.SOLVEPNP_AP3P, 'epnp': cv2.SOLVEPNP_EPNP}


@dataclass(frozen=True)
class PnPSolution:
    pose: Pose
    inliers: np.ndarray          # indices into the correspondences
    reproj_rms: float            # inlier RMS, raw pixels
    covariance: np.ndarray | None  # 6x6 over (C_x, C_y, C_z, rot_x, rot_y, rot_z), map frame, unscaled
    refined: str                 # which refit was kept


def reprojection_errors(pose: Pose, camera: Camera, uv: np.ndarray, X: np.ndarray) -> np.ndarray:
    proj, front = pose.project(X, camera)
    err = np.linalg.norm(proj - uv, axis=1)
    err[~front] = np.inf
    return err


def _pose_jacobian(pose: Pose, camera: Camera, uv: np.ndarray, X: np.ndarray, eps: float = 1e-6):
    """Residuals (2N,) and their Jacobian (2N, 6) w.r.t. (C, world-frame rotation increment)."""
    def resid(p: Pose):
        proj, _ = p.project(X, camera)
        return (proj - uv).ravel()

    r0 = resid(pose)
    J = np.empty((r0.size, 6))
    for k in range(3):
        dC = np.zeros(3)
        dC[k] = eps
        J[:, k] = (resid(Pose(R=pose.R, C=pose.C + dC)) - r0) / eps
    for k in range(3):
        w = np.zeros(3)
        w[k] = eps
        dR, _ = cv2.Rodrigues(w)
        J[:, 3 + k] = (resid(Pose(R=dR @ pose.R, C=pose.C)) - r0) / eps
    return r0, J


def pose_covariance(pose: Pose, camera: Camera, uv: np.ndarray, X: np.ndarray) -> np.ndarray:
    """sigma^2 (J^T J)^-1 with sigma^2 the residual variance (docs/design.md, Covariance)."""
    r, J = _pose_jacobian(pose, camera, uv, X)
    dof = max(r.size - 6, 1)
    sigma2 = float(r @ r) / dof
    JtJ = J.T @ J
    try:
        return sigma2 * np.linalg.inv(JtJ)
    except np.linalg.LinAlgError:
        return np.full((6, 6), np.inf)


def solve(uv: np.ndarray, X: np.ndarray, camera: Camera, *, solver: str = 'p3p', reproj_px: float = 8.0,
          iterations: int = 2000, confidence: float = 0.999, refine: str = 'sqpnp',
          covariance: bool = True) -> PnPSolution | None:
    """RANSAC PnP on raw pixels ``uv`` (N, 2) and map points ``X`` (N, 3); None when it fails."""
    uv = np.ascontiguousarray(uv, dtype=np.float64).reshape(-1, 2)
    X = np.ascontiguousarray(X, dtype=np.float64).reshape(-1, 3)
    if len(uv) < 6:
        return None
    # Centre the object points: P3P in OpenCV loses digits on coordinates of hundreds of metres.
    centre = X.mean(axis=0)
    Xc = X - centre
    ok, rvec, tvec, inl = cv2.solvePnPRansac(Xc, uv, camera.K, camera.dist, flags=SOLVERS[solver],
                                             reprojectionError=float(reproj_px), iterationsCount=int(iterations),
                                             confidence=float(confidence))
    if not ok or inl is None or len(inl) < 4:
        return None
    inl = inl.ravel()
    best = Pose.from_rvec_tvec(rvec, tvec)
    best = Pose(R=best.R, C=best.C + centre)
    err = reprojection_errors(best, camera, uv, X)
    inliers = np.flatnonzero(err <= reproj_px)
    # OpenCV refits RANSAC's consensus set with EPnP before returning, and on near-planar ground
    # that refit can flip to a mirror pose explaining only a handful of points (docs/design.md,
    # DSM-PnP): refit from the consensus set itself when it is the larger.
    seed = inl if len(inl) > len(inliers) else inliers
    used = 'ransac'
    if refine != 'none' and len(seed) >= 6:
        cands = []
        if refine == 'sqpnp':
            ok2, r2, t2 = cv2.solvePnP(Xc[seed], uv[seed], camera.K, camera.dist, flags=cv2.SOLVEPNP_SQPNP)
            if ok2:
                cands.append(('sqpnp', r2, t2))
        r0, t0 = Pose(R=best.R, C=best.C - centre).rvec_tvec()
        cands.append(('lm', r0.reshape(3, 1).copy(), t0.reshape(3, 1).copy()))
        for name, r, t in cands:
            fit = seed
            for _ in range(3):
                # A fit to a small consensus set is only roughly right: refit on the inliers it
                # gained until the set stops growing (a local-optimisation step).
                r, t = cv2.solvePnPRefineLM(Xc[fit], uv[fit], camera.K, camera.dist, r, t)
                p = Pose.from_rvec_tvec(r, t)
                p = Pose(R=p.R, C=p.C + centre)
                e = reprojection_errors(p, camera, uv, X)
                gained = np.flatnonzero(e <= reproj_px)
                if len(gained) <= len(fit):
                    break
                fit = gained
            # Keep a refit only if it explains at least as many correspondences, more tightly.
            old_mse = np.mean(err[inliers] ** 2) if len(inliers) else np.inf
            if len(gained) >= max(len(inliers), 1) and np.mean(e[gained] ** 2) <= old_mse + 1e-9:
                best, err, inliers, used = p, e, gained, name
    if len(inliers) < 4:
        return None
    rms = float(np.sqrt(np.mean(err[inliers] ** 2)))
    # Callers ranking many candidates ask for the covariance of the winner only.
    cov = pose_covariance(best, camera, uv[inliers], X[inliers]) if covariance else None
    return PnPSolution(pose=best, inliers=inliers, reproj_rms=rms, covariance=cov, refined=used)
