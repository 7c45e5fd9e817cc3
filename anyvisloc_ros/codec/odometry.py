"""nav_msgs/Odometry -> a horizontal position prior."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from anyvisloc_ros.codec.errors import InputError
from anyvisloc_ros.codec.fields import stamp_to_sec


@dataclass(frozen=True)
class PositionPrior:
    stamp: float                  # seconds
    frame_id: str
    xy: np.ndarray                # (2,)
    cov: np.ndarray | None        # 2x2 m^2; None when the EKF declares none (all zero) or it is not finite


def odometry_position(msg) -> PositionPrior:
    """The horizontal position and its covariance.  A non-finite position or a covariance that is
    not 36 values raises :class:`InputError` (``bad_odometry``); a covariance that is all zero
    or not finite is given as None (unknown)."""
    p = msg.pose.pose.position
    xy = np.array([float(p.x), float(p.y)])
    if not np.all(np.isfinite(xy)):
        raise InputError('bad_odometry', f"Odometry position ({p.x}, {p.y}) is not finite")
    cov = np.asarray(list(msg.pose.covariance), dtype=np.float64).ravel()
    if cov.size != 36:
        raise InputError('bad_odometry', f"Odometry pose.covariance has {cov.size} values, expected 36")
    cov = cov.reshape(6, 6)[:2, :2]
    return PositionPrior(stamp_to_sec(msg.header.stamp), str(msg.header.frame_id), xy,
                         cov if np.all(np.isfinite(cov)) and np.any(cov) else None)
