"""sensor_msgs/CameraInfo <-> :class:`~anyvisloc_ros.core.camera.Camera`."""
from __future__ import annotations

import numpy as np

from anyvisloc_ros.codec.errors import InputError
from anyvisloc_ros.core.camera import Camera

#: distortion_model -> number of coefficients in D
DISTORTION_MODELS = {'plumb_bob': 5, 'rational_polynomial': 8}


def _floats(v) -> np.ndarray:
    return np.asarray(list(v) if not isinstance(v, np.ndarray) else v, dtype=np.float64).ravel()


def camera_from_info(msg) -> Camera:
    """CameraInfo (plumb_bob or rational_polynomial, no binning/ROI) -> Camera.

    Raises :class:`InputError`: ``uncalibrated`` for an all-zero K, ``bad_camera_info`` for a K
    that is not 9 finite values with fx, fy > 0, another distortion model or coefficient count,
    non-finite coefficients, binning, a region of interest or a zero size."""
    k = _floats(msg.k)
    if k.size != 9:
        raise InputError('bad_camera_info', f"CameraInfo k has {k.size} values, expected 9")
    K = k.reshape(3, 3)
    if not np.any(K):
        raise InputError('uncalibrated', "CameraInfo K is all zero: camera not calibrated")
    model = str(msg.distortion_model).strip()
    d = _floats(msg.d)
    if model and model not in DISTORTION_MODELS:
        raise InputError('bad_camera_info', f"CameraInfo distortion_model {model!r} is not supported "
                                            f"(plumb_bob or rational_polynomial)")
    if model == '' and np.any(d):
        raise InputError('bad_camera_info', "CameraInfo has distortion coefficients but no distortion_model")
    if d.size == 0 or model == '':
        d = np.zeros(5)
    elif d.size != DISTORTION_MODELS[model]:
        raise InputError('bad_camera_info', f"CameraInfo {model} needs {DISTORTION_MODELS[model]} "
                                            f"coefficients in D, got {d.size}")
    if int(msg.binning_x) > 1 or int(msg.binning_y) > 1:
        raise InputError('bad_camera_info', f"CameraInfo binning {msg.binning_x}x{msg.binning_y} is not supported")
    roi = msg.roi
    if (roi.width or roi.height) and (roi.x_offset or roi.y_offset or roi.width != msg.width
                                      or roi.height != msg.height):
        raise InputError('bad_camera_info', "CameraInfo with a region of interest is not supported")
    try:
        return Camera(K=K, width=int(msg.width), height=int(msg.height), dist=d)
    except ValueError as e:
        raise InputError('bad_camera_info', f"CameraInfo: {e}") from None


def distortion_fields(camera: Camera) -> tuple[str, np.ndarray]:
    """(distortion_model, D).  OpenCV's 4/5 coefficients are plumb_bob (padded to 5), 8 are
    rational_polynomial; 12/14 (thin prism, tilted) have no ROS model and are refused."""
    d = np.asarray(camera.dist, dtype=np.float64).ravel()
    if d.size in (4, 5):
        return 'plumb_bob', np.concatenate([d, np.zeros(5 - d.size)])
    if d.size == 8:
        return 'rational_polynomial', d
    raise ValueError(f"{d.size} OpenCV distortion coefficients have no sensor_msgs/CameraInfo model "
                     "(plumb_bob takes 5, rational_polynomial 8)")


def camera_info_fields(camera: Camera) -> dict:
    """CameraInfo fields (no header): size, model, D, K, ``R = I``, ``P = [K | 0]``, no binning or ROI."""
    model, d = distortion_fields(camera)
    P = np.zeros((3, 4))
    P[:, :3] = camera.K
    return {'width': int(camera.width), 'height': int(camera.height), 'distortion_model': model,
            'd': d.tolist(), 'k': np.asarray(camera.K, np.float64).ravel().tolist(),
            'r': np.eye(3).ravel().tolist(), 'p': P.ravel().tolist(), 'binning_x': 0, 'binning_y': 0,
            'roi': {'x_offset': 0, 'y_offset': 0, 'height': 0, 'width': 0, 'do_rectify': False}}
