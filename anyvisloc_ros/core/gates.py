"""The quality gates between a PnP solution and a FIX (docs/design.md, Quality gates).

Each gate is a small function of one :class:`GateInputs` record returning ``None`` (passed) or
``(Reason, detail)``; :data:`GATES` holds them in the order they are tried, and the first
failure names the frame's NO_FIX.  A wrong fix is worse than no fix: every gate only removes.
"""
from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from anyvisloc_ros.config import GateConfig
from anyvisloc_ros.core.camera import angle_between_rotations_deg, R_to_attitude
from anyvisloc_ros.core.heading import heading_offset_deg, split_attitude_error_deg
from anyvisloc_ros.core.result import Candidate, Reason

Outcome = tuple[Reason, str] | None


@dataclass(frozen=True)
class Rival:
    """A runner-up candidate at another gallery tile, as the ambiguity gate sees it."""

    tile_distance_m: float              # between its tile centre and the best's
    tile_size_m: float                  # its tile's ground size
    pose_distance_m: float | None       # between the two solved positions (None: it has no PnP solution)
    score: int                          # its :attr:`Candidate.floor_score`


@dataclass(frozen=True)
class GateInputs:
    """What the gates judge: the best candidate's evidence and solution, what the priors say,
    and the thresholds (``limits``)."""

    limits: GateConfig
    n_inliers: int
    n_matches: int
    reproj_rms: float
    position: np.ndarray                   # solved camera centre (x, y, z), map frame
    map_bounds: tuple[float, float, float, float]
    height_agl_m: float                    # the prior's height above ground
    altitude_error_m: float                # |PnP height - prior height|
    sigma_xy_m: float                      # 1-sigma of the calibrated horizontal covariance
    attitude_error_deg: float | None = None    # None: no attitude prior is used; tilt only when split
    attitude_tolerance_deg: float | None = None  # None: limits.max_attitude_error_deg
    heading_error_deg: float | None = None     # split attitude gate only (None: one combined gate)
    heading_tolerance_deg: float = math.inf
    search_heading_error_deg: float | None = None  # heading search: PnP heading vs the hypothesis' (None: off)
    search_heading_tolerance_deg: float = math.inf
    search_tilt_error_deg: float | None = None  # tilt search: PnP tilt vs the hypothesis' (None: off)
    search_tilt_tolerance_deg: float = math.inf
    implied_speed_mps: float | None = None     # from the last fix (None: none, or not earlier)
    since_last_fix_s: float = math.inf
    jump_rejections: int = 0               # JUMPs in a row just before this frame
    best_score: int = 0                    # the best's ambiguity score (primary-matcher inliers)
    rivals: tuple[Rival, ...] = ()

    @property
    def inlier_ratio(self) -> float:
        return self.n_inliers / max(self.n_matches, 1)

    @property
    def runner_up_score(self) -> int | None:
        """Score of the first rival that makes the frame ambiguous (None: none does)."""
        g = self.limits
        for r in self.rivals:
            far = not same_place(r.tile_distance_m, r.tile_size_m)
            if r.pose_distance_m is not None:
                far = far and r.pose_distance_m > g.ambiguity_distance_m
            if far and r.score >= g.ambiguity_ratio * self.best_score:
                return r.score
        return None


def same_place(tile_distance_m: float, tile_size_m: float) -> bool:
    """Two tiles whose centres are within a tile size overlap: one place, not a rival (the
    ambiguity gate), and not worth a second PnP (the localizer's overlap rule)."""
    return tile_distance_m <= tile_size_m


def inlier_gate(v: GateInputs) -> Outcome:
    if v.n_inliers < v.limits.min_inliers:
        return Reason.FEW_INLIERS, f"{v.n_inliers} inliers < {v.limits.min_inliers}"
    return None


def inlier_ratio_gate(v: GateInputs) -> Outcome:
    if v.inlier_ratio < v.limits.min_inlier_ratio:
        return Reason.LOW_INLIER_RATIO, f"inlier ratio {v.inlier_ratio:.2f} < {v.limits.min_inlier_ratio}"
    return None


def reprojection_gate(v: GateInputs) -> Outcome:
    if v.reproj_rms > v.limits.max_reproj_rms_px:
        return Reason.HIGH_REPROJECTION, f"inlier RMS {v.reproj_rms:.2f} px > {v.limits.max_reproj_rms_px}"
    return None


def map_gate(v: GateInputs) -> Outcome:
    xmin, ymin, xmax, ymax = v.map_bounds
    x, y = v.position[0], v.position[1]
    if not (xmin <= x <= xmax and ymin <= y <= ymax):
        return Reason.OFF_MAP, f"solved position ({x:.0f}, {y:.0f}) is off the map"
    return None


def _angle_within(error: float | None, tolerance: float, what: str, reference: str) -> Outcome:
    if error is not None and error > tolerance:
        return Reason.ATTITUDE_MISMATCH, (f"PnP {what} is {error:.1f} deg from {reference} "
                                          f"(tolerance {tolerance:.1f} deg)")
    return None


def attitude_gate(v: GateInputs) -> Outcome:
    tol = v.limits.max_attitude_error_deg if v.attitude_tolerance_deg is None else v.attitude_tolerance_deg
    return _angle_within(v.attitude_error_deg, tol, 'attitude', "the IMU's")


def heading_gate(v: GateInputs) -> Outcome:
    # The split gate's heading half: its tolerance grows with the prior's declared heading
    # uncertainty, while the tilt (attitude_gate) stays tight (docs/design.md, Tracking and heading bias).
    return _angle_within(v.heading_error_deg, v.heading_tolerance_deg, 'heading', "the prior's")


# A searched hypothesis vouches only for attitudes near its own: a wrong tile whose PnP heading or
# tilt some other hypothesis would have allowed is not a fix (docs/design.md, Attitude search).
def search_heading_gate(v: GateInputs) -> Outcome:
    return _angle_within(v.search_heading_error_deg, v.search_heading_tolerance_deg, 'heading',
                         'the searched hypothesis it was found at')


def search_tilt_gate(v: GateInputs) -> Outcome:
    return _angle_within(v.search_tilt_error_deg, v.search_tilt_tolerance_deg, 'tilt',
                         'the searched hypothesis it was found at')


def altitude_gate(v: GateInputs) -> Outcome:
    # Height priors (baro, rangefinder) err in proportion to the height: the tolerance grows with it.
    if v.altitude_error_m > v.limits.max_altitude_error_m + 0.1 * v.height_agl_m:
        return Reason.ALTITUDE_MISMATCH, f"PnP height differs from the prior by {v.altitude_error_m:.1f} m"
    return None


def jump_gate(v: GateInputs) -> Outcome:
    # A run of rejections means the last fix, not this one, was the outlier: let it go.
    speed = v.implied_speed_mps
    if speed is not None and speed > v.limits.max_speed_mps and v.since_last_fix_s < 30.0 \
            and v.jump_rejections < 3:
        return Reason.JUMP, f"{speed:.0f} m/s implied by the jump from the last fix"
    return None


def ambiguity_gate(v: GateInputs) -> Outcome:
    # The runner-ups at other places measure this frame's noise floor (repetitive towns give
    # wrong tiles 20-50 inliers): the best must stand well clear of it.
    score = v.runner_up_score
    if score is not None:
        return Reason.AMBIGUOUS, (f"a tile elsewhere scores {score} against the best's {v.best_score} "
                                  f"(ratio gate {v.limits.ambiguity_ratio})")
    return None


def sigma_gate(v: GateInputs) -> Outcome:
    if not v.sigma_xy_m <= v.limits.max_sigma_m:
        return Reason.UNCERTAIN, f"1-sigma {v.sigma_xy_m:.1f} m > {v.limits.max_sigma_m}"
    return None


#: The gates in order, each with the :class:`GateInputs` value it reports in ``Result.gates``
#: once it is reached (the first three values are always reported).
GATES: tuple[tuple[Callable[[GateInputs], Outcome], str | None], ...] = (
    (inlier_gate, None),
    (inlier_ratio_gate, None),
    (reprojection_gate, None),
    (map_gate, None),
    (attitude_gate, 'attitude_error_deg'),
    (heading_gate, 'heading_error_deg'),
    (search_heading_gate, 'search_heading_error_deg'),
    (search_tilt_gate, 'search_tilt_error_deg'),
    (altitude_gate, 'altitude_error_m'),
    (jump_gate, 'implied_speed_mps'),
    (ambiguity_gate, 'runner_up_score'),
    (sigma_gate, 'sigma_xy_m'),
)


@dataclass(frozen=True)
class Verdict:
    """The first failed gate (``reason`` None: all passed) and the values the gates looked at."""

    reason: Reason | None
    detail: str
    values: dict[str, float]


def judge(v: GateInputs) -> Verdict:
    values: dict[str, float] = {'inliers': v.n_inliers, 'inlier_ratio': v.inlier_ratio, 'reproj_rms': v.reproj_rms}
    for gate, reports in GATES:
        if reports is not None and getattr(v, reports) is not None:
            values[reports] = getattr(v, reports)
        failed = gate(v)
        if failed is not None:
            return Verdict(failed[0], failed[1], values)
    return Verdict(None, '', values)


def attitude_error_deg(R_pnp: np.ndarray, R_prior: np.ndarray, mode: str) -> float:
    """Angle between the PnP and the prior camera attitude; with prior mode 'p' only the tilt is known."""
    if mode == 'yp':
        return angle_between_rotations_deg(R_pnp, R_prior)
    return abs(R_to_attitude(R_pnp)[1] - R_to_attitude(R_prior)[1])


def heading_error_deg(R_pnp: np.ndarray, R_ref: np.ndarray) -> float:
    """Size of the heading turn about the up axis between two camera attitudes, degrees."""
    return abs(heading_offset_deg(R_pnp, R_ref))


@dataclass(frozen=True)
class AttitudeErrors:
    """What the attitude gates compare: ``error`` within ``tolerance``, and when the gate is split
    the heading turn ``heading`` within ``heading_tolerance`` (``error`` then the tilt left)."""

    error: float
    tolerance: float
    heading: float | None = None
    heading_tolerance: float = math.inf


def attitude_errors(R_pnp: np.ndarray, R_prior: np.ndarray, mode: str, heading_sigma_deg: float,
                    tilt_sigma_deg: float, limits: GateConfig) -> AttitudeErrors:
    """The attitude gates' inputs.  With a declared heading or tilt uncertainty (> 0) and a yaw
    prior the gate is split: the tilt error left after the best heading turn, and that turn, each
    allowed max_attitude_error_deg plus ``prior_sigmas`` of its sigma.  Otherwise one combined
    error within max_attitude_error_deg (the tilt alone for prior 'p', allowing for its sigma)."""
    tilt_tol = limits.max_attitude_error_deg + limits.prior_sigmas * tilt_sigma_deg
    if mode == 'yp' and (heading_sigma_deg > 0 or tilt_sigma_deg > 0):
        tilt, heading = split_attitude_error_deg(R_pnp, R_prior)
        return AttitudeErrors(tilt, tilt_tol, heading,
                              limits.max_attitude_error_deg + limits.prior_sigmas * heading_sigma_deg)
    return AttitudeErrors(attitude_error_deg(R_pnp, R_prior, mode), tilt_tol if mode == 'p' else
                          limits.max_attitude_error_deg)


def unsolved(best: Candidate, candidates: list[Candidate], min_agreement: int) -> tuple[Reason, str]:
    """Why no candidate has a PnP solution."""
    if best.n_matches < 6:
        return Reason.FEW_MATCHES, f"best candidate: {best.n_matches} matches"
    if all(0 <= c.n_agree < min_agreement for c in candidates):
        # Every retrieved tile failed the 2D check: most likely the right tile was not retrieved.
        return Reason.NO_CONSISTENT_CANDIDATE, (f"no candidate's matches agree on one 2D similarity (best: "
                                                f"{max(c.n_agree for c in candidates)} of {best.n_matches}); "
                                                f"retrieval missed?")
    return Reason.PNP_FAILED, f"best candidate: {best.n_matches} matches, no PnP solution"
