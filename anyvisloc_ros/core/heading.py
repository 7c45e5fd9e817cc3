"""The attitude prior's heading bias, estimated online from accepted fixes (docs/design.md,
Tracking and heading bias).

A magnetometer heading is often 5-30 degrees off, and the error is mostly a slowly varying bias.
Each FIX measures it: the heading turn about the map's up axis that takes the prior's camera
attitude to the PnP one.  :class:`HeadingBias` fuses those measurements in a scalar Kalman filter
(a random-walk bias), on the circle: every difference is wrapped to [-180, 180), so a bias near
+-180 degrees is estimated as well as one near 0.  It is robust: a measurement past
:data:`HUBER_SIGMAS` of the expected spread weighs less (Huber), one past
:data:`OUTLIER_SIGMAS` is not fused at all, and a run of those means the bias itself has changed,
so the estimate restarts from the newest.  Headings are clockwise from north, as :mod:`.camera`'s yaw.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from anyvisloc_ros.core.camera import angle_between_rotations_deg

#: Innovations past this many sigmas (estimate and measurement together) are down-weighted ...
HUBER_SIGMAS = 2.0
#: ... and past this many not fused.
OUTLIER_SIGMAS = 4.0
#: Outliers in a row after which the estimate restarts from the newest measurement.
MAX_OUTLIERS = 3


def wrap_deg(a: float) -> float:
    """``a`` in [-180, 180)."""
    return float((a + 180.0) % 360.0 - 180.0)


def turn_heading(R: np.ndarray, deg: float) -> np.ndarray:
    """``R`` (any attitude in the map frame) turned ``deg`` clockwise about the up axis."""
    a = math.radians(deg)
    c, s = math.cos(a), math.sin(a)
    # Clockwise seen from above is a negative rotation about +z (ENU).
    Rz = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])
    return Rz @ np.asarray(R, dtype=np.float64)


def heading_offset_deg(R_measured: np.ndarray, R_prior: np.ndarray) -> float:
    """The clockwise turn about the up axis that best takes ``R_prior`` to ``R_measured``, in
    [-180, 180).  Unlike a difference of optical-axis yaws it is defined at nadir too."""
    D = np.asarray(R_measured, dtype=np.float64) @ np.asarray(R_prior, dtype=np.float64).T
    # The z-rotation closest to D (its twist about z): counter-clockwise angle, hence the sign.
    return wrap_deg(-math.degrees(math.atan2(D[1, 0] - D[0, 1], D[0, 0] + D[1, 1])))


def split_attitude_error_deg(R_measured: np.ndarray, R_prior: np.ndarray) -> tuple[float, float]:
    """(tilt error, heading error) of ``R_measured`` against ``R_prior``: the attitude error left
    once the best heading turn is applied, and the size of that turn, both in degrees."""
    offset = heading_offset_deg(R_measured, R_prior)
    return angle_between_rotations_deg(R_measured, turn_heading(R_prior, offset)), abs(offset)


@dataclass(frozen=True)
class BiasEstimate:
    bias_deg: float          # add to the prior's heading (clockwise)
    sigma_deg: float         # 1-sigma of bias_deg
    fixes: int               # measurements fused since the last (re)start


class HeadingBias:
    """Scalar Kalman filter of the heading bias, wrap-around safe and robust to outliers."""

    def __init__(self, noise_deg: float, drift_deg_s: float):
        if not noise_deg > 0 or not drift_deg_s >= 0:
            raise ValueError(f"noise_deg must be > 0 and drift_deg_s >= 0, got {noise_deg!r}, {drift_deg_s!r}")
        self.noise_deg = float(noise_deg)
        self.drift_deg_s = float(drift_deg_s)
        self.restarts = 0
        self._outliers = 0
        self.reset()

    def reset(self):
        """Forget the estimate (the next measurement starts a new one)."""
        self._bias = 0.0
        self._var = math.inf
        self._fixes = 0
        self._t: float | None = None
        self._outliers = 0

    @property
    def estimate(self) -> BiasEstimate | None:
        """The estimate as of the last measurement (None: no measurement yet)."""
        if self._fixes == 0:
            return None
        return BiasEstimate(self._bias, math.sqrt(self._var), self._fixes)

    def at(self, t: float) -> BiasEstimate | None:
        """The estimate at time ``t``, its uncertainty grown by the drift since the last measurement."""
        est = self.estimate
        if est is None:
            return None
        return BiasEstimate(est.bias_deg, math.sqrt(self._var_at(t)), est.fixes)

    def _var_at(self, t: float) -> float:
        dt = max(0.0, t - self._t) if self._t is not None else 0.0
        return self._var + (self.drift_deg_s ** 2) * dt

    def update(self, offset_deg: float, t: float) -> bool:
        """Fuse one measured heading offset (PnP minus prior, degrees) at time ``t``; False when it
        was taken as an outlier."""
        if not math.isfinite(offset_deg):
            raise ValueError(f"heading offset must be finite, got {offset_deg!r}")
        r = self.noise_deg ** 2
        if self._fixes == 0:
            self._start(offset_deg, t)
            return True
        var = self._var_at(t)
        innovation = wrap_deg(offset_deg - self._bias)
        spread = math.sqrt(var + r)
        if abs(innovation) > OUTLIER_SIGMAS * spread:
            self._outliers += 1
            if self._outliers >= MAX_OUTLIERS:
                self.restarts += 1
                self._start(offset_deg, t)
            return False
        # Huber: past HUBER_SIGMAS the measurement's variance grows so its pull stays bounded.
        r /= min(1.0, HUBER_SIGMAS * spread / max(abs(innovation), 1e-12))
        gain = var / (var + r)
        self._bias = wrap_deg(self._bias + gain * innovation)
        self._var = (1.0 - gain) * var
        self._fixes += 1
        self._t = t
        self._outliers = 0
        return True

    def _start(self, offset_deg: float, t: float):
        self._bias = wrap_deg(offset_deg)
        self._var = self.noise_deg ** 2
        self._fixes = 1
        self._t = t
        self._outliers = 0
