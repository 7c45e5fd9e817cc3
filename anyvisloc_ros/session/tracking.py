"""Tracking and heading-bias correction between the session's prior and the localizer
(docs/design.md, Tracking and heading bias).

:meth:`FrameTracking.prior` turns the sensors' prior for a frame into the one the localizer is
given: the track's prediction as the position prior (None while the track is lost: a global
search), and the attitude turned by the estimated heading bias, with that estimate's sigma as
the heading uncertainty.  :meth:`FrameTracking.record` feeds the outcome back: a FIX updates the
track and measures the bias against the raw prior, a NO_FIX counts as a miss.  The state the
frame was localized in goes into its ``Result.track``; the state after it into the "tracking"
diagnostics status.
"""
from __future__ import annotations

import dataclasses

from anyvisloc_ros.config import TrackingConfig
from anyvisloc_ros.core.heading import BiasEstimate, HeadingBias, heading_offset_deg, turn_heading
from anyvisloc_ros.core.result import Prior, Result
from anyvisloc_ros.core.tracking import Prediction, Source, Track, TrackInfo, TrackState
from anyvisloc_ros.session.diagnostics import Level, Status


def _fmt(v: float | None, digits: int = 1) -> str:
    return 'n/a' if v is None else f"{v:.{digits}f}"


class FrameTracking:
    """One localizer's track and heading-bias estimate.  ``prior`` and ``record`` are called by
    the worker for each localized frame; ``status`` by the diagnostics timer (it reads a snapshot)."""

    def __init__(self, cfg: TrackingConfig):
        self.cfg = cfg
        self.track = Track(cfg)
        self.bias = HeadingBias(cfg.heading_noise_deg, cfg.heading_drift_deg_s)
        self._frame_info = TrackInfo(TrackState.LOST)
        self.info = self._frame_info

    def reset(self):
        """Forget the track and the bias (the clock jumped back)."""
        self.track.reset()
        self.bias.reset()
        self.info = self._snapshot(None)

    def prior(self, prior: Prior, t: float) -> Prior:
        """The prior the localizer gets for a frame at ``t``."""
        odometry = None
        if prior.position is not None and prior.position_cov is not None:
            # An odometry prior without a covariance says nothing of its error: the track predicts.
            odometry = Prediction(prior.position, prior.position_cov, Source.ODOMETRY)
        pred = self.track.predict(t, odometry)
        changes = {'position': None if pred is None else pred.position,
                   'position_cov': None if pred is None else pred.cov}
        est = self.bias.at(t) if self.cfg.estimate_heading_bias else None
        if est is not None and prior.attitude is not None:
            changes['attitude'] = turn_heading(prior.attitude, est.bias_deg)
            changes['heading_sigma_deg'] = est.sigma_deg
        self._frame_info = self._snapshot(pred, est)
        return dataclasses.replace(prior, **changes)

    def record(self, t: float, prior: Prior, res: Result):
        """The outcome of the frame at ``t`` (``prior``: the sensors' own, before :meth:`prior`)."""
        res.track = self._frame_info
        if res.ok:
            self.track.fix(t, res.pose.C[:2], res.covariance[:2, :2])
            if self.cfg.estimate_heading_bias and prior.camera_R is not None:
                self.bias.update(heading_offset_deg(res.pose.R, prior.camera_R), t)
        else:
            self.track.miss()
            if self.track.trouble:
                self.bias.reset()
        self.info = self._snapshot(self._frame_info.prediction, self.bias.at(t))

    def _snapshot(self, pred: Prediction | None, est: BiasEstimate | None = None) -> TrackInfo:
        tr = self.track
        return TrackInfo(tr.state, pred, tr.misses, tr.fixes, tr.losses,
                         None if est is None else est.bias_deg, None if est is None else est.sigma_deg)

    def status(self, name: str, hardware_id: str = '') -> Status:
        i = self.info
        values = {
            'state': i.state.value, 'misses_in_a_row': str(i.misses), 'fixes_in_a_row': str(i.fixes),
            'track_losses': str(i.losses),
            'prediction_source': 'none' if i.prediction is None else i.prediction.source.value,
            'predicted_sigma_m': _fmt(None if i.prediction is None else i.prediction.sigma_m),
            'heading_bias_deg': _fmt(i.heading_bias_deg), 'heading_bias_sigma_deg': _fmt(i.heading_bias_sigma_deg),
            'heading_bias_restarts': str(self.bias.restarts),
        }
        compass = self._compass(i)
        if compass is not None:
            values['compass'] = compass[1]
        if i.state is TrackState.TRACKING:
            level, msg = Level.OK, 'tracking'
            if compass is not None:
                level, msg = max(level, compass[0]), f"tracking; {compass[1]}"
        elif i.state is TrackState.RELOCALIZING:
            level, msg = Level.OK, f"relocalizing ({i.fixes} of {self.cfg.confirm_fixes} fixes)"
        elif i.losses:
            level, msg = Level.WARN, f"lost {i.losses} times: searching globally"
        else:
            level, msg = Level.OK, 'no track yet: searching globally'
        return Status(name, level, msg, hardware_id, values)

    def _compass(self, i: TrackInfo) -> tuple[Level, str] | None:
        """What the fixes say of the IMU's heading: its offset and sigma, and WARN past
        ``heading_bias_warn_deg`` (a compass that needs calibrating); None before an estimate."""
        if i.heading_bias_deg is None or i.heading_bias_sigma_deg is None:
            return None
        b = i.heading_bias_deg      # the turn, clockwise, that takes the IMU's heading to the fixes'
        side = 'anticlockwise' if b > 0 else 'clockwise'
        text = f"IMU heading {abs(b):.1f} ± {i.heading_bias_sigma_deg:.1f} deg off the fixes ({side} of them)"
        if abs(i.heading_bias_deg) > self.cfg.heading_bias_warn_deg:
            return Level.WARN, f"{text}: calibrate the compass"
        return Level.OK, text
