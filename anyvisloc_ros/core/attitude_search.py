"""Heading and tilt hypotheses for an uncertain attitude prior, and re-rectification from a first
PnP (docs/design.md, Attitude search).

Rectifying with a heading off by more than the matchers' in-plane tolerance (about 45 degrees
for XFeat + MNN, 20-30 in practice) rotates the view away from the north-up tiles, and the frame
is lost.  When the prior declares its heading uncertain, the query is rectified at a few heading
turns as well (:func:`heading_offsets`), out to 2 sigmas (``search_sigmas``) and never past the
heading gate's tolerance, so the search never tries a heading the gate would refuse.  The shortlist screen (2D agreement
of the strongest keypoints against the retrieved tiles) ranks them, and only the best few go
on to full matching and PnP (:func:`keep_best`).  The heading a fix was found at then bounds
its PnP heading (:func:`search_heading_tolerance_deg`): a wrong tile cannot pass merely because
some hypothesis allowed its heading.

A tilt error distorts the rectified view instead of turning it: a view rectified 10-25 degrees
off in tilt still matched, one 30-60 degrees off did not, or looked past the horizon.  With a
declared tilt uncertainty the query is also rectified at a few tilts (:func:`tilt_offsets`),
and the screen ranks them together with the heading turns (:func:`attitude_offsets`).

For a smaller tilt (or heading) error, re-rectification (off by default): after a first PnP
the best candidate's view is rectified again with the PnP attitude and matched to its tile
once more (:func:`rerectifies`); the new solution is kept only when it has more inliers.
"""
from __future__ import annotations

import math

import numpy as np

from anyvisloc_ros.catalog import ROTATION_INVARIANT
from anyvisloc_ros.config import LocalizerConfig
from anyvisloc_ros.core.camera import angle_between_rotations_deg
from anyvisloc_ros.core.result import Prior

__all__ = ['attitude_offsets', 'heading_offsets', 'heading_sigma_deg', 'keep_best', 'rerectifies',
           'search_heading_tolerance_deg', 'search_tilt_tolerance_deg', 'tilt_offsets', 'tilt_prior_sigma_deg']


def heading_sigma_deg(cfg: LocalizerConfig, prior: Prior) -> float:
    """The heading 1-sigma the frame is judged with: the prior's own, else the configured one."""
    return cfg.heading_sigma_deg if prior.heading_sigma_deg is None else float(prior.heading_sigma_deg)


def tilt_prior_sigma_deg(cfg: LocalizerConfig) -> float:
    """The tilt 1-sigma of the refit's IMU prior: ``tilt_prior_sigma_deg``, or the declared tilt
    uncertainty when that is larger (0: no refit)."""
    if cfg.tilt_prior_sigma_deg <= 0:
        return 0.0
    return max(cfg.tilt_prior_sigma_deg, cfg.tilt_sigma_deg)


def heading_offsets(sigma_deg: float, cfg: LocalizerConfig) -> tuple[float, ...]:
    """Heading turns (degrees, clockwise) to rectify the query at: 0 first, then +-step, +-2 step ...
    out to max_attitude_error_deg + search_sigmas x sigma (never past the heading gate's
    tolerance; at most the full circle).  Just (0,) without a yaw prior, when ``sigma_deg`` is below the search
    threshold, or for a rotation-invariant extractor (its matches do not need the turn, and the
    search-heading gate would refuse its right fixes found at a neighbouring turn)."""
    if not _searches(cfg, sigma_deg, cfg.heading_search_sigma_deg) or cfg.extractor in ROTATION_INVARIANT:
        return (0.0,)
    step = cfg.heading_search_step_deg
    span = _span_deg(cfg, sigma_deg, 180.0)
    out = [0.0]
    for k in range(1, int(span // step) + 1):
        for d in (k * step, -k * step):
            # past a half turn both signs meet: each heading once
            if all(abs((d - o + 180.0) % 360.0 - 180.0) > 1e-6 for o in out):
                out.append(float(d))
    return tuple(out)


def tilt_offsets(sigma_deg: float, cfg: LocalizerConfig) -> tuple[float, ...]:
    """Tilt changes (degrees, away from nadir positive) to rectify the query at: 0 first, then
    +-step, +-2 step ... out to max_attitude_error_deg + search_sigmas x sigma (never past the tilt
    check's tolerance); just (0,) below ``tilt_search_sigma_deg`` or without a yaw prior."""
    if not _searches(cfg, sigma_deg, cfg.tilt_search_sigma_deg):
        return (0.0,)
    step = cfg.tilt_search_step_deg
    span = _span_deg(cfg, sigma_deg, 90.0)
    out = [0.0]
    for k in range(1, int(span // step) + 1):
        out += [float(k * step), float(-k * step)]
    return tuple(out)


def _searches(cfg: LocalizerConfig, sigma_deg: float, threshold_deg: float) -> bool:
    """An axis is searched with a yaw prior whose declared sigma reaches the axis' threshold (> 0)."""
    return cfg.prior == 'yp' and threshold_deg > 0 and sigma_deg >= threshold_deg


def _span_deg(cfg: LocalizerConfig, sigma_deg: float, cap_deg: float) -> float:
    # a hypothesis the gate would refuse is never tried
    return min(cfg.gates.max_attitude_error_deg + min(cfg.search_sigmas, cfg.gates.prior_sigmas) * sigma_deg,
               cap_deg)


def attitude_offsets(cfg: LocalizerConfig, prior: Prior) -> tuple[tuple[float, float], ...]:
    """(heading turn, tilt change) pairs to rectify the query at, the prior's own (0, 0) first;
    every heading turn at every tilt, nearest first (in steps of each axis), at most
    ``search_max_hypotheses``: a prior uncertain on both axes (yaw sigma 60 and tilt sigma 30 cross
    9 x 9) would otherwise cost seconds a frame."""
    headings = heading_offsets(heading_sigma_deg(cfg, prior), cfg)
    tilts = tilt_offsets(cfg.tilt_sigma_deg, cfg)
    pairs = [(h, t) for t in tilts for h in headings]
    if len(pairs) > cfg.search_max_hypotheses:
        def steps(p):
            return abs(p[0]) / cfg.heading_search_step_deg + abs(p[1]) / cfg.tilt_search_step_deg
        pairs = sorted(pairs, key=steps)[:cfg.search_max_hypotheses]   # stable: (0, 0) stays first
    return tuple(pairs)


def keep_best(scores: np.ndarray, keep: int) -> list[int]:
    """Indices of the ``keep`` best-scoring hypotheses, best first; ties keep the order of
    :func:`heading_offsets` (the smaller turn first)."""
    order = np.argsort(-np.asarray(scores), kind='stable')
    return [int(i) for i in order[:max(keep, 1)]]


def search_heading_tolerance_deg(cfg: LocalizerConfig) -> float:
    """How far a fix's PnP heading may be from the searched hypothesis it was found at: the
    attitude gate's limit plus one step.  Half a step (the farthest the true heading is from the
    nearest hypothesis) was too tight: on the dev town at yaw sigma 10, 3 of 30 right fixes
    (0.3-0.4 m off) were found at the neighbouring hypothesis, 26-29 deg from their heading."""
    return cfg.gates.max_attitude_error_deg + cfg.heading_search_step_deg


def search_tilt_tolerance_deg(cfg: LocalizerConfig) -> float:
    """How far a fix's PnP tilt may be from the searched tilt hypothesis it was found at: the
    attitude gate's limit plus one step, as for the heading."""
    return cfg.gates.max_attitude_error_deg + cfg.tilt_search_step_deg


def rerectifies(cfg: LocalizerConfig, R_pnp: np.ndarray, R_view: np.ndarray | None) -> bool:
    """Whether the PnP attitude is far enough from the one the view was rectified with to warp
    the query again (rectified geometry only)."""
    if cfg.geometry != 'rectify' or cfg.rerectify_deg <= 0 or R_view is None:
        return False
    angle = angle_between_rotations_deg(R_pnp, R_view)
    return math.isfinite(angle) and angle > cfg.rerectify_deg
