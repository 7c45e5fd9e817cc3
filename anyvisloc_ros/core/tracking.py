"""Temporal tracking of the fixes (docs/design.md, Tracking and heading bias).

A drone flies a continuous path, so the last fixes predict where the next frame is.  The
:class:`ConstantVelocity` filter (state x, y, vx, vy in the map frame) propagates them with
their covariance; when the session has a fresh odometry prior (the EKF's position), that is the
prediction instead.  :class:`Track` is the state machine that decides whether a prediction is
given to the localizer as its position prior (which then searches only the tiles within the
prediction's 3 sigma) or whether the frame is searched globally:

* ``lost`` (also at start): no track; every frame is searched globally.
* ``relocalizing``: a global search gave a fix; the next frames are searched around the track,
  and ``confirm_fixes`` fixes in a row make it ``tracking``.
* ``tracking``: searched around the prediction.

``max_misses`` NO_FIX frames in a row, or a predicted 1-sigma past ``max_sigma_m``, lose the
track.  Losing a relocalizing track, or ``max_misses`` global searches in a row without a fix,
is "relocalization trouble" (:attr:`Track.trouble`), on which the session restarts its heading
bias estimate: a wrong bias may be what keeps the frames from matching.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from enum import Enum

import numpy as np

from anyvisloc_ros.config import TrackingConfig


class TrackState(str, Enum):
    """The values are what diagnostics and records show."""

    TRACKING = 'tracking'
    LOST = 'lost'
    RELOCALIZING = 'relocalizing'


class Source(str, Enum):
    """Where a prediction came from."""

    CONSTANT_VELOCITY = 'constant_velocity'
    ODOMETRY = 'odometry'


@dataclass(frozen=True)
class Prediction:
    position: np.ndarray        # map (x, y)
    cov: np.ndarray             # 2x2, m^2
    source: Source

    @property
    def sigma_m(self) -> float:
        """1-sigma of the major axis (m)."""
        return float(math.sqrt(max(np.linalg.eigvalsh(self.cov).max(), 0.0)))


@dataclass(frozen=True)
class TrackInfo:
    """What the track was when a frame was localized; goes into its Result and the diagnostics."""

    state: TrackState
    prediction: Prediction | None = None     # None: the frame was searched globally
    misses: int = 0                          # NO_FIX frames in a row
    fixes: int = 0                           # fixes in a row
    losses: int = 0                          # times the track was lost so far
    heading_bias_deg: float | None = None    # the heading correction applied (None: none known)
    heading_bias_sigma_deg: float | None = None


class ConstantVelocity:
    """Kalman filter of a constant-velocity (white-acceleration) motion in the map plane."""

    def __init__(self, speed_sigma_mps: float, accel_sigma_mps2: float):
        self.speed_sigma_mps = float(speed_sigma_mps)
        self.accel_sigma_mps2 = float(accel_sigma_mps2)
        self.t: float | None = None
        self.x = np.zeros(4)
        self.P = np.eye(4)

    def start(self, t: float, xy, cov):
        """A new track at fix ``xy`` (covariance ``cov``, 2x2) with an unknown velocity."""
        self.t = float(t)
        self.x = np.array([xy[0], xy[1], 0.0, 0.0], dtype=np.float64)
        self.P = np.zeros((4, 4))
        self.P[:2, :2] = np.asarray(cov, dtype=np.float64)
        self.P[2:, 2:] = np.eye(2) * self.speed_sigma_mps ** 2

    def _propagated(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        dt = max(0.0, float(t) - self.t)
        F = np.eye(4)
        F[0, 2] = F[1, 3] = dt
        q = self.accel_sigma_mps2 ** 2
        Q = np.zeros((4, 4))
        Q[:2, :2] = np.eye(2) * q * dt ** 3 / 3.0
        Q[:2, 2:] = Q[2:, :2] = np.eye(2) * q * dt ** 2 / 2.0
        Q[2:, 2:] = np.eye(2) * q * dt
        return F @ self.x, F @ self.P @ F.T + Q

    def predict(self, t: float) -> Prediction:
        """The position at ``t`` and its covariance (the filter itself is not moved)."""
        if self.t is None:
            raise RuntimeError("predict before the first fix")
        x, P = self._propagated(t)
        return Prediction(x[:2].copy(), 0.5 * (P[:2, :2] + P[:2, :2].T), Source.CONSTANT_VELOCITY)

    def innovation_m2(self, t: float, xy, cov) -> float:
        """Squared Mahalanobis distance of the fix ``xy`` (covariance ``cov``) from the prediction
        at ``t``, under both covariances."""
        pred = self.predict(t)
        d = np.asarray(xy, dtype=np.float64) - pred.position
        S = pred.cov + np.asarray(cov, dtype=np.float64)
        return float(d @ np.linalg.solve(S, d))

    def update(self, t: float, xy, cov):
        """Fuse the fix ``xy`` (covariance ``cov``) made at ``t``."""
        if self.t is None:
            return self.start(t, xy, cov)
        x, P = self._propagated(t)
        H = np.zeros((2, 4))
        H[0, 0] = H[1, 1] = 1.0
        S = H @ P @ H.T + np.asarray(cov, dtype=np.float64)
        K = P @ H.T @ np.linalg.inv(S)
        self.x = x + K @ (np.asarray(xy, dtype=np.float64) - H @ x)
        self.P = (np.eye(4) - K @ H) @ P
        self.P = 0.5 * (self.P + self.P.T)
        self.t = max(self.t, float(t))


class Track:
    """The tracking state machine over a :class:`ConstantVelocity` filter."""

    def __init__(self, cfg: TrackingConfig):
        self.cfg = cfg
        self.state = TrackState.LOST
        self.filter = ConstantVelocity(cfg.speed_sigma_mps, cfg.accel_sigma_mps2)
        self.misses = 0
        self.fixes = 0
        self.losses = 0
        self.trouble = False       # the last frame made relocalization trouble (see the module doc)

    def reset(self):
        """Forget the track (e.g. the clock jumped back); the loss count stays."""
        self.state = TrackState.LOST
        self.misses = self.fixes = 0
        self.trouble = False
        self.filter = ConstantVelocity(self.cfg.speed_sigma_mps, self.cfg.accel_sigma_mps2)

    def predict(self, t: float, odometry: Prediction | None = None) -> Prediction | None:
        """The position prior for a frame at ``t``: the odometry when given, else the filter's;
        None when the frame is to be searched globally.  A prediction past ``max_sigma_m`` loses
        the track first."""
        if self.state is TrackState.LOST:
            return None
        pred = odometry if odometry is not None else self.filter.predict(t)
        if not pred.sigma_m <= self.cfg.max_sigma_m:
            self._lose()
            return None
        return pred

    def fix(self, t: float, xy, cov):
        """A FIX at ``t``: position ``xy`` with its 2x2 covariance.  One the track cannot explain
        (past ``jump_sigmas`` from its prediction: a kidnap, or the drone was never where the track
        said) loses the track and starts a new one there, so the loss is reported, not smoothed over."""
        self.trouble = False
        if self.state is not TrackState.LOST and self.cfg.jump_sigmas > 0 and self.filter.t is not None \
                and not self.filter.innovation_m2(t, xy, cov) <= self.cfg.jump_sigmas ** 2:
            self._lose()
        if self.state is TrackState.LOST:
            self.filter.start(t, xy, cov)
            self.state, self.fixes = TrackState.RELOCALIZING, 0
        else:
            self.filter.update(t, xy, cov)
        self.fixes += 1
        self.misses = 0
        if self.state is TrackState.RELOCALIZING and self.fixes >= self.cfg.confirm_fixes:
            self.state = TrackState.TRACKING

    def miss(self):
        """A NO_FIX."""
        self.trouble = False
        self.misses += 1
        self.fixes = 0
        if self.misses < self.cfg.max_misses:
            return
        if self.state is TrackState.LOST:
            self.trouble, self.misses = True, 0
        else:
            self.trouble = self.state is TrackState.RELOCALIZING
            self._lose()

    def _lose(self):
        trouble = self.trouble
        self.reset()
        self.trouble = trouble
        self.losses += 1
