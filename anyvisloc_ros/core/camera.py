"""Camera model, camera poses and the attitude conventions shared by every module.

Frames (docs/design.md, Frames):

* ``map``   -- ENU, right-handed: x east, y north, z up (metres).  All core geometry is here.
* ``local`` -- the AnyVisLoc scene-local frame: x east, y south, z up.  Left-handed; it only
  appears at the I/O boundary (reference JSON, sample NPZ).  ``y_map = -y_local``.
* camera optical frame -- x right, y down, z forward (OpenCV, REP-103 ``*_optical``).

Attitude is given the way the AnyVisLoc code and the drone's gimbal give it:

* ``tilt``  -- angle of the optical axis from nadir in degrees (0 = looking straight down).
  The issues and the paper quote *pitch from the horizontal*, which is ``90 - tilt``.
* ``yaw``   -- heading of the optical axis, clockwise from north, degrees.
* ``roll``  -- rotation about the optical axis, degrees (positive turns the image clockwise
  as seen by the viewer, i.e. a right-handed rotation about +z_cam).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

#: local (x east, y south) <-> map (x east, y north): the same reflection both ways.
FLIP_Y = np.diag([1.0, -1.0, 1.0])

# Camera at nadir with the image top pointing north: x_cam = east, y_cam = south, z_cam = down.
_NADIR_NORTH_UP = np.array([[1.0, 0.0, 0.0],
                            [0.0, -1.0, 0.0],
                            [0.0, 0.0, -1.0]])


def local_to_map(xyz: np.ndarray) -> np.ndarray:
    """Scene-local (x east, y south, z up) -> map ENU; works on (..., 3) or (..., 2)."""
    out = np.array(xyz, dtype=np.float64, copy=True)
    out[..., 1] *= -1.0
    return out


map_to_local = local_to_map  # the reflection is its own inverse


def pitch_to_tilt(pitch_from_horizontal_deg: float) -> float:
    return 90.0 - float(pitch_from_horizontal_deg)


def tilt_to_pitch(tilt_from_nadir_deg: float) -> float:
    return 90.0 - float(tilt_from_nadir_deg)


def _rx(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]], dtype=np.float64)


def _rz(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]], dtype=np.float64)


def attitude_to_R(roll_deg: float, tilt_deg: float, yaw_deg: float) -> np.ndarray:
    """Camera-to-map rotation (columns are the camera axes in ENU) from roll/tilt/yaw."""
    r, t, y = np.radians([roll_deg, tilt_deg, yaw_deg])
    # Yaw clockwise from north is a negative rotation about the up axis.
    return _rz(-y) @ _NADIR_NORTH_UP @ _rx(t) @ _rz(r)


def R_to_attitude(R_wc: np.ndarray) -> tuple[float, float, float]:
    """Inverse of :func:`attitude_to_R`: (roll, tilt, yaw) in degrees, yaw in [0, 360)."""
    R = np.asarray(R_wc, dtype=np.float64)
    z = R[:, 2]
    tilt = np.degrees(np.arccos(np.clip(-z[2], -1.0, 1.0)))
    if np.hypot(z[0], z[1]) > 1e-9:
        yaw = np.degrees(np.arctan2(z[0], z[1]))
    else:  # at nadir the heading is the image-top direction (-y_cam)
        yaw = np.degrees(np.arctan2(-R[0, 1], -R[1, 1]))
    base = _rz(-np.radians(yaw)) @ _NADIR_NORTH_UP @ _rx(np.radians(tilt))
    rz = base.T @ R
    roll = np.degrees(np.arctan2(rz[1, 0], rz[0, 0]))
    return float(roll), float(tilt), float(yaw % 360.0)


def perturb_attitude(R_wc: np.ndarray, d_yaw_deg: float, d_pitch_deg: float) -> np.ndarray:
    """The camera rotation with its optical axis tilted ``d_pitch`` further from nadir and turned
    ``d_yaw`` clockwise about the vertical; roll about the optical axis is kept.  The prior-noise
    model of the replayer and the evaluator."""
    roll, tilt, yaw = R_to_attitude(R_wc)
    return attitude_to_R(roll, tilt + float(d_pitch_deg), yaw + float(d_yaw_deg))


def optical_axis_tilt_heading(R_wc: np.ndarray) -> tuple[float, float]:
    """Tilt from nadir and heading (clockwise from north) of the optical axis, degrees."""
    _, tilt, yaw = R_to_attitude(R_wc)
    return tilt, yaw


def angle_between_rotations_deg(Ra: np.ndarray, Rb: np.ndarray) -> float:
    c = (np.trace(np.asarray(Ra).T @ np.asarray(Rb)) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def quat_xyzw_to_R(q) -> np.ndarray:
    """ROS quaternion (x, y, z, w) to a rotation matrix.  Raises ValueError on NaN or non-unit."""
    q = np.asarray(q, dtype=np.float64)
    if q.shape != (4,) or not np.all(np.isfinite(q)):
        raise ValueError(f"quaternion must be 4 finite numbers, got {q!r}")
    n = np.linalg.norm(q)
    if abs(n - 1.0) > 1e-3:
        raise ValueError(f"quaternion is not unit length (|q| = {n:.6f})")
    return Rotation.from_quat(q / n).as_matrix()


def R_to_quat_xyzw(R: np.ndarray) -> np.ndarray:
    return Rotation.from_matrix(np.asarray(R, dtype=np.float64)).as_quat()


@dataclass(frozen=True)
class Camera:
    """Pinhole camera with OpenCV plumb_bob distortion (k1, k2, p1, p2, k3)."""

    K: np.ndarray
    width: int
    height: int
    dist: np.ndarray = field(default_factory=lambda: np.zeros(5))

    def __post_init__(self):
        K = np.asarray(self.K, dtype=np.float64)
        d = np.zeros(5) if self.dist is None else np.asarray(self.dist, dtype=np.float64).ravel()
        if K.shape != (3, 3) or not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
            raise ValueError(f"camera matrix K must be a finite 3x3 with fx, fy > 0, got {K.tolist()}")
        if d.size not in (4, 5, 8, 12, 14) or not np.all(np.isfinite(d)):
            raise ValueError(f"distortion must be 4/5/8/12/14 finite OpenCV coefficients, got {d.tolist()}")
        if int(self.width) <= 0 or int(self.height) <= 0:
            raise ValueError(f"image size must be positive, got {self.width}x{self.height}")
        object.__setattr__(self, 'K', K)
        object.__setattr__(self, 'dist', d)
        object.__setattr__(self, 'width', int(self.width))
        object.__setattr__(self, 'height', int(self.height))

    @classmethod
    def from_fov(cls, width: int, height: int, hfov_deg: float, dist=None) -> Camera:
        f = 0.5 * width / np.tan(np.radians(hfov_deg) / 2.0)
        K = np.array([[f, 0, (width - 1) / 2.0], [0, f, (height - 1) / 2.0], [0, 0, 1]])
        return cls(K=K, width=width, height=height, dist=np.zeros(5) if dist is None else dist)

    @property
    def fx(self) -> float:
        return float(self.K[0, 0])

    @property
    def has_distortion(self) -> bool:
        return bool(np.any(self.dist != 0))

    def scaled(self, s: float) -> Camera:
        """The same camera with the image resized by ``s`` (pixel-centre convention)."""
        K = self.K.copy()
        K[0, 0] *= s
        K[1, 1] *= s
        K[0, 2] = (K[0, 2] + 0.5) * s - 0.5
        K[1, 2] = (K[1, 2] + 0.5) * s - 0.5
        return Camera(K=K, width=int(round(self.width * s)), height=int(round(self.height * s)), dist=self.dist)

    def undistort_to_normalized(self, uv: np.ndarray) -> np.ndarray:
        """Raw pixels (N, 2) -> normalized image coordinates (N, 2) on the z=1 plane."""
        uv = np.asarray(uv, dtype=np.float64).reshape(-1, 1, 2)
        return cv2.undistortPoints(uv, self.K, self.dist).reshape(-1, 2)

    def pixel_rays(self, uv: np.ndarray) -> np.ndarray:
        """Unit rays (N, 3) in the camera frame for raw pixels (N, 2)."""
        xy = self.undistort_to_normalized(uv)
        rays = np.concatenate([xy, np.ones((len(xy), 1))], axis=1)
        return rays / np.linalg.norm(rays, axis=1, keepdims=True)


_I3 = np.eye(3)


@dataclass(frozen=True)
class Pose:
    """Camera pose in the map frame: ``X_map = R @ X_cam + C``."""

    R: np.ndarray
    C: np.ndarray

    def __post_init__(self):
        R = np.asarray(self.R, dtype=np.float64)
        C = np.asarray(self.C, dtype=np.float64).reshape(3)
        if R.shape != (3, 3) or not np.all(np.isfinite(R)) or not np.all(np.isfinite(C)):
            raise ValueError("pose must have a finite 3x3 rotation and a finite centre")
        # plain array arithmetic: a pose is built tens of times per frame, np.allclose costs 10x more
        if abs(np.linalg.det(R) - 1.0) > 1e-4 or np.abs(R.T @ R - _I3).max() > 1e-4:
            raise ValueError(f"pose rotation is not a proper rotation (det = {np.linalg.det(R):.6f})")
        object.__setattr__(self, 'R', R)
        object.__setattr__(self, 'C', C)

    @classmethod
    def from_attitude(cls, C, roll_deg: float, tilt_deg: float, yaw_deg: float) -> Pose:
        return cls(R=attitude_to_R(roll_deg, tilt_deg, yaw_deg), C=np.asarray(C, dtype=np.float64))

    @classmethod
    def from_rvec_tvec(cls, rvec, tvec) -> Pose:
        """From OpenCV's world-to-camera (rvec, tvec)."""
        R_cw, _ = cv2.Rodrigues(np.asarray(rvec, dtype=np.float64).reshape(3, 1))
        t = np.asarray(tvec, dtype=np.float64).reshape(3)
        return cls(R=R_cw.T, C=-R_cw.T @ t)

    def rvec_tvec(self) -> tuple[np.ndarray, np.ndarray]:
        R_cw = self.R.T
        rvec, _ = cv2.Rodrigues(R_cw)
        return rvec.reshape(3), (-R_cw @ self.C).reshape(3)

    @property
    def attitude(self) -> tuple[float, float, float]:
        return R_to_attitude(self.R)

    def c2w(self) -> np.ndarray:
        M = np.eye(4)
        M[:3, :3] = self.R
        M[:3, 3] = self.C
        return M

    def w2c(self) -> np.ndarray:
        M = np.eye(4)
        M[:3, :3] = self.R.T
        M[:3, 3] = -self.R.T @ self.C
        return M

    def world_to_camera(self, X: np.ndarray) -> np.ndarray:
        return (np.asarray(X, dtype=np.float64) - self.C) @ self.R

    def project(self, X: np.ndarray, camera: Camera) -> tuple[np.ndarray, np.ndarray]:
        """Project map points (N, 3) to raw pixels with distortion.  Returns (uv, in_front)."""
        X = np.asarray(X, dtype=np.float64).reshape(-1, 3)
        Xc = self.world_to_camera(X)
        in_front = Xc[:, 2] > 1e-6
        rvec, tvec = self.rvec_tvec()
        uv, _ = cv2.projectPoints(X.reshape(-1, 1, 3), rvec, tvec, camera.K, camera.dist)
        return uv.reshape(-1, 2), in_front
