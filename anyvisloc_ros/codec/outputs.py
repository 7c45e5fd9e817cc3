"""The localizer's outputs: NavSatFix, PoseWithCovarianceStamped (field dicts, no header).

* ``NavSatFix``: lat/lon through the map's :class:`GeoAnchor`; altitude above the WGS84
  ellipsoid, always finite on a FIX (:mod:`anyvisloc_ros.core.vertical`: from a geoid grid, else
  with the vertical variance grown to cover the geoid); ``position_covariance`` in true ENU
  (m^2, the map-frame covariance turned by the grid convergence), type APPROXIMATED;
  ``status.service`` = 0: no GNSS constellation was used, so a GPS_INPUT/MAVLink bridge cannot
  mistake the source for a satellite receiver.  NO_FIX: status -1, NaN lat/lon/alt, covariance
  type UNKNOWN (docs/design.md, ROS interface).
* ``PoseWithCovarianceStamped`` in ``map``: the camera optical frame's pose or the body
  (``base_link``) pose ``R_base = R_cam @ mount^T`` (the mount is a pure rotation, so both share
  the position); the 6x6 row-major covariance is over (x, y, z, rot_x, rot_y, rot_z) with the
  rotation increments about the fixed ``map`` axes, which are the same for both frames.
"""
from __future__ import annotations

import math

import numpy as np

from anyvisloc_ros.codec.imu import quaternion_fields
from anyvisloc_ros.core.geo import GeoAnchor
from anyvisloc_ros.core.localizer import Result
from anyvisloc_ros.core.vertical import vertical_reference

# sensor_msgs/NavSatStatus and NavSatFix constants (the message definitions' values).
STATUS_NO_FIX, STATUS_FIX = -1, 0
COVARIANCE_TYPE_UNKNOWN, COVARIANCE_TYPE_APPROXIMATED = 0, 1
POSE_FRAMES = ('camera', 'base_link')


def no_fix_navsatfix_fields() -> dict:
    nan = math.nan
    return {'status': {'status': STATUS_NO_FIX, 'service': 0}, 'latitude': nan, 'longitude': nan, 'altitude': nan,
            'position_covariance': [0.0] * 9, 'position_covariance_type': COVARIANCE_TYPE_UNKNOWN}


def _finite_covariance(result: Result) -> np.ndarray | None:
    cov = None if result.covariance is None else np.asarray(result.covariance, dtype=np.float64)
    return cov if cov is not None and cov.shape == (6, 6) and np.all(np.isfinite(cov)) else None


def navsatfix_fields(result: Result, anchor: GeoAnchor) -> dict:
    """A FIX as NavSatFix fields (see the module docstring); a NO_FIX as :func:`no_fix_navsatfix_fields`.

    A FIX without a finite 6x6 covariance, or whose latitude/longitude is not finite, is sent as a
    NO_FIX: a flight controller must never fuse a fix it cannot weigh."""
    cov6 = _finite_covariance(result)
    if not result.ok or result.pose is None or cov6 is None:
        return no_fix_navsatfix_fields()
    C = result.pose.C
    lat, lon, _ = (float(v) for v in anchor.map_to_wgs84(C))
    vref = vertical_reference(anchor)
    alt = vref.ellipsoidal_height(lat, lon, float(C[2]) + anchor.height_offset)
    cov = cov6[:3, :3]
    cov_enu = anchor.covariance_to_true_enu(C[:2], 0.5 * (cov + cov.T))
    cov_enu[2, 2] += vref.extra_variance
    if not (math.isfinite(lat) and math.isfinite(lon) and np.all(np.isfinite(cov_enu))):
        return no_fix_navsatfix_fields()
    return {'status': {'status': STATUS_FIX, 'service': 0}, 'latitude': lat, 'longitude': lon, 'altitude': alt,
            'position_covariance': [float(v) for v in cov_enu.ravel()],
            'position_covariance_type': COVARIANCE_TYPE_APPROXIMATED}


def output_rotation(R_cam: np.ndarray, mount: np.ndarray, pose_frame: str) -> np.ndarray:
    """The published orientation: the camera's, or the body's ``R_cam @ mount^T``."""
    if pose_frame == 'camera':
        return np.asarray(R_cam, dtype=np.float64)
    if pose_frame == 'base_link':
        return np.asarray(R_cam, dtype=np.float64) @ np.asarray(mount, dtype=np.float64).T
    raise ValueError(f"pose_frame must be one of {list(POSE_FRAMES)}, got {pose_frame!r}")


def pose_fields(result: Result, mount: np.ndarray, pose_frame: str = 'base_link') -> dict:
    """PoseWithCovarianceStamped fields (no header) of a FIX.  A result without a pose or a
    finite 6x6 covariance raises ValueError (the node then publishes nothing for the frame)."""
    if result.pose is None:
        raise ValueError("result has no pose")
    cov = _finite_covariance(result)
    if cov is None:
        raise ValueError(f"result covariance is not a finite 6x6 matrix: {result.covariance!r}"[:200])
    C = result.pose.C
    return {'pose': {'pose': {'position': {'x': float(C[0]), 'y': float(C[1]), 'z': float(C[2])},
                              'orientation': quaternion_fields(output_rotation(result.pose.R, mount, pose_frame))},
                     'covariance': [float(v) for v in (0.5 * (cov + cov.T)).ravel()]}}
