"""The ROS-facing conventions shared by the replayer (which writes bags with ``rosbags``) and the
nodes (which use rclpy).  Pure numpy: no ROS import here, so both sides and the tests agree.

Topics (defaults; remappable):

=============================== =========================================== ==========================
topic                           type                                        meaning
=============================== =========================================== ==========================
/camera/image_raw/compressed    sensor_msgs/CompressedImage (jpeg)          camera frames
/camera/image_raw               sensor_msgs/Image (rgb8/bgr8/mono8)         camera frames (raw form)
/camera/camera_info             sensor_msgs/CameraInfo (plumb_bob)          intrinsics
/imu/data                       sensor_msgs/Imu                             attitude, ENU (REP-145)
/altitude                       geometry_msgs/PointStamped (``datum``)      z = height above map datum
                                or sensor_msgs/Range (``agl``)              range = height above ground
/odometry/filtered              nav_msgs/Odometry (optional)                EKF position prior
/ground_truth/pose              geometry_msgs/PoseStamped (map)             replayer only
/ground_truth/fix               sensor_msgs/NavSatFix                       replayer only
/anyvisloc/gallery              sensor_msgs/PointCloud2 (latched)           one point per tile
/anyvisloc/gallery_manifest     std_msgs/String (JSON, latched)             what the gallery is
=============================== =========================================== ==========================

Attitude.  ``Imu.orientation`` is the rotation of the IMU's frame (``base_link``) in a true-north
ENU frame.  The camera mount is the fixed rotation base_link -> camera optical frame.  The
default mount is REP-103's ``camera_link -> camera_optical_frame`` (roll -90, yaw -90): the IMU
frame is then the camera head's forward-left-up frame, which is what a gimbal reports.  The
``map`` frame is aligned with the map CRS's grid, which differs from true north by the meridian
convergence; :func:`imu_to_camera_R` and :func:`camera_R_to_imu` apply it.
"""
from __future__ import annotations

from enum import Enum

import numpy as np
from scipy.spatial.transform import Rotation

TOPIC_IMAGE_COMPRESSED = '/camera/image_raw/compressed'
TOPIC_IMAGE_RAW = '/camera/image_raw'
TOPIC_CAMERA_INFO = '/camera/camera_info'
TOPIC_IMU = '/imu/data'
TOPIC_ALTITUDE = '/altitude'
TOPIC_ODOMETRY = '/odometry/filtered'
TOPIC_GT_POSE = '/ground_truth/pose'
TOPIC_GT_FIX = '/ground_truth/fix'
TOPIC_GALLERY = '/anyvisloc/gallery'
TOPIC_GALLERY_MANIFEST = '/anyvisloc/gallery_manifest'



class AltitudeRef(str, Enum):
    """What an altitude value is measured from: the one word for it in the node parameter
    ``altitude_type``, the replayer's ``--altitude``, the codec and core's ``Prior.altitude_ref``."""

    DATUM = 'datum'   # geometry_msgs/PointStamped z: height above the map's vertical datum
    AGL = 'agl'       # sensor_msgs/Range: height above the ground under the camera

    @classmethod
    def parse(cls, value, field: str = 'altitude_type') -> AltitudeRef:
        """``value`` as an AltitudeRef; ValueError naming ``field`` otherwise."""
        try:
            return cls(value)
        except ValueError:
            hint = " (a range finder's height above ground is 'agl')" if value == 'range' else ''
            raise ValueError(f"{field}: {value!r} is not one of {[r.value for r in cls]}{hint}") from None


FRAME_MAP = 'map'
FRAME_BASE = 'base_link'
FRAME_CAMERA = 'camera_optical_frame'

#: REP-103 camera_link (x forward, y left, z up) -> optical (x right, y down, z forward).
DEFAULT_MOUNT_RPY_DEG = (-90.0, 0.0, -90.0)


def rpy_to_R(rpy_deg) -> np.ndarray:
    """ROS fixed-axis roll, pitch, yaw (degrees) -> rotation matrix (R = Rz(y) Ry(p) Rx(r))."""
    return Rotation.from_euler('xyz', np.asarray(rpy_deg, dtype=np.float64), degrees=True).as_matrix()


def default_mount() -> np.ndarray:
    return rpy_to_R(DEFAULT_MOUNT_RPY_DEG)


def _rz(deg: float) -> np.ndarray:
    return Rotation.from_euler('z', deg, degrees=True).as_matrix()


def true_to_grid(convergence_deg: float) -> np.ndarray:
    """Rotation taking true-ENU vectors to grid (map) vectors.

    ``convergence_deg`` is the angle from true north to grid north, positive clockwise (as
    :meth:`GeoAnchor.grid_convergence_deg` gives it).  Grid north points ``convergence``
    clockwise of true north, so a true-north vector appears rotated counter-clockwise in the
    grid: a rotation by +convergence about up.
    """
    return _rz(float(convergence_deg))


def imu_to_camera_R(R_imu_true_enu: np.ndarray, mount: np.ndarray, convergence_deg: float = 0.0) -> np.ndarray:
    """Camera-to-map rotation from an Imu orientation, the mount, and the grid convergence."""
    return true_to_grid(convergence_deg) @ np.asarray(R_imu_true_enu) @ np.asarray(mount)


def camera_R_to_imu(R_wc: np.ndarray, mount: np.ndarray, convergence_deg: float = 0.0) -> np.ndarray:
    """Inverse of :func:`imu_to_camera_R`: the Imu orientation a replayer writes."""
    return true_to_grid(convergence_deg).T @ np.asarray(R_wc) @ np.asarray(mount).T
