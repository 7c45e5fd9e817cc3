"""sensor_msgs/Imu <-> attitude (REP-145: orientation of the IMU frame in true-north ENU)."""
from __future__ import annotations

import numpy as np

from anyvisloc_ros.codec.errors import InputError
from anyvisloc_ros.core.camera import R_to_quat_xyzw, quat_xyzw_to_R


def quaternion_to_R(q, what: str = 'orientation') -> np.ndarray:
    try:
        return quat_xyzw_to_R([q.x, q.y, q.z, q.w])
    except ValueError as e:
        raise InputError('bad_attitude', f"{what}: {e}") from None


def imu_rotation(msg) -> np.ndarray:
    """Imu orientation -> rotation matrix.  An Imu that declares no orientation is refused."""
    if float(msg.orientation_covariance[0]) == -1.0:
        raise InputError('bad_attitude', "Imu has no orientation (orientation_covariance[0] == -1)")
    return quaternion_to_R(msg.orientation, 'Imu orientation')


def imu_orientation_cov(msg) -> np.ndarray:
    """The declared 3x3 orientation covariance (rad^2, about the fixed ENU axes)."""
    c = np.asarray(list(msg.orientation_covariance), dtype=np.float64).ravel()
    if c.size != 9 or not np.all(np.isfinite(c)):
        raise InputError('bad_attitude', f"Imu orientation_covariance must be 9 finite values, got {c.tolist()[:12]}")
    return c.reshape(3, 3)


def imu_heading_sigma_deg(msg) -> float | None:
    """The heading 1-sigma the Imu declares (degrees): the root of its orientation variance about the
    up axis (REP-145 covariances are about the fixed ENU axes).  None when it declares nothing (an
    all-zero covariance means "unknown", REP-145) or something unusable (NaN, negative)."""
    try:
        c = imu_orientation_cov(msg)
    except InputError:
        return None
    var = float(c[2, 2])
    if not np.any(c) or not var > 0.0:
        return None
    return float(np.degrees(np.sqrt(var)))


def quaternion_fields(R: np.ndarray) -> dict:
    x, y, z, w = (float(v) for v in R_to_quat_xyzw(R))
    return {'x': x, 'y': y, 'z': z, 'w': w}


def imu_fields(R: np.ndarray, orientation_cov: np.ndarray | None = None) -> dict:
    """Imu fields (no header): the orientation, its covariance (zeros when None), and angular
    velocity and linear acceleration marked "not provided" (covariance[0] = -1)."""
    not_given = [-1.0] + [0.0] * 8
    cov = np.zeros(9) if orientation_cov is None else np.asarray(orientation_cov, np.float64).reshape(9)
    zero = {'x': 0.0, 'y': 0.0, 'z': 0.0}
    return {'orientation': quaternion_fields(R), 'orientation_covariance': cov.tolist(),
            'angular_velocity': dict(zero), 'angular_velocity_covariance': list(not_given),
            'linear_acceleration': dict(zero), 'linear_acceleration_covariance': list(not_given)}
