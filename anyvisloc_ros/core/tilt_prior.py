"""A refit of the chosen pose with the IMU's tilt as a prior (docs/design.md, DSM-PnP).

Seen from high up and near nadir, a tilt of the camera by d and a shift of its centre by about
h * d move the image alike, so the matches pin the tilt down poorly: on the hard-case dev town
the worst fixes (4-5 m at 120-140 m, hundreds of inliers) had PnP tilts 1.5-3 degrees off, with
an IMU that knew the tilt exactly.  An AHRS knows the gravity direction to a degree or better,
whatever its heading error, so the refit adds that direction as a measurement with the declared
``sigma``; the inliers count as ``n_eff`` independent ones, since matches on one image share
their errors and would otherwise outvote any prior.

A PnP tilt further than ``max_sigmas`` sigmas from the IMU's is not pulled to it: one of the two
is wrong, and the attitude gate decides.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
from scipy.optimize import least_squares

from anyvisloc_ros.core.camera import Camera, Pose

__all__ = ['TiltRefit', 'gravity_angle_deg', 'refit_with_tilt_prior']

DOWN = np.array([0.0, 0.0, -1.0])


@dataclass(frozen=True)
class TiltRefit:
    pose: Pose
    applied: bool            # False: the PnP tilt disagreed with the IMU's, the pose is unchanged
    tilt_before_deg: float   # angle between the PnP and the IMU gravity directions, before
    tilt_after_deg: float    # ... and after the refit


def gravity_angle_deg(R_a: np.ndarray, R_b: np.ndarray) -> float:
    """Angle between the gravity directions two camera attitudes (camera -> map) see; heading-free."""
    ga, gb = np.asarray(R_a).T @ DOWN, np.asarray(R_b).T @ DOWN
    return math.degrees(math.acos(float(np.clip(ga @ gb, -1.0, 1.0))))


def refit_with_tilt_prior(pose: Pose, camera: Camera, uv: np.ndarray, xyz: np.ndarray, R_prior: np.ndarray,
                          sigma_deg: float, n_eff: float, max_sigmas: float = 3.0) -> TiltRefit:
    """MAP refit of ``pose`` over its inliers ``uv`` <-> ``xyz`` with the gravity direction of the
    prior camera attitude ``R_prior`` as a measurement of 1-sigma ``sigma_deg``."""
    before = gravity_angle_deg(pose.R, R_prior)
    if not before <= max_sigmas * sigma_deg or len(uv) < 6:
        return TiltRefit(pose, False, before, before)
    uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
    X = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
    r0 = (pose.project(X, camera)[0] - uv).ravel()
    # each inlier's pixel sigma, inflated so that all of them weigh as n_eff independent ones
    sigma_px = max(float(np.sqrt(np.mean(r0 ** 2))), 0.5) * math.sqrt(len(uv) / max(min(n_eff, len(uv)), 1.0))
    g_prior = np.asarray(R_prior).T @ DOWN
    sigma_rad = math.radians(sigma_deg)

    def at(p: np.ndarray) -> Pose:
        dR, _ = cv2.Rodrigues(p[3:].reshape(3, 1))
        return Pose(R=dR @ pose.R, C=pose.C + p[:3])

    X3 = X.reshape(-1, 1, 3)

    def residuals(p: np.ndarray) -> np.ndarray:
        # Pose.project's arithmetic without building a checked Pose: least_squares calls this
        # about 25 times a frame, and the checks cost as much as the projection.
        dR, _ = cv2.Rodrigues(p[3:].reshape(3, 1))
        R_cw = (dR @ pose.R).T
        rvec, _ = cv2.Rodrigues(R_cw)
        tvec = -R_cw @ (pose.C + p[:3])
        proj, _ = cv2.projectPoints(X3, rvec.reshape(3), tvec.reshape(3), camera.K, camera.dist)
        reproj = (proj.reshape(-1, 2) - uv).ravel() / sigma_px
        tilt = np.cross(R_cw @ DOWN, g_prior) / sigma_rad
        return np.concatenate([reproj, tilt])

    sol = least_squares(residuals, np.zeros(6), method='lm', x_scale=np.array([1.0, 1.0, 1.0, 1e-2, 1e-2, 1e-2]))
    refit = at(sol.x) if sol.success and np.all(np.isfinite(sol.x)) else pose
    return TiltRefit(refit, refit is not pose, before, gravity_angle_deg(refit.R, R_prior))
