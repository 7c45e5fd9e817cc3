"""What the quality gates judge, gathered from a frame's best candidate and the localizer's state
(docs/design.md, Quality gates): the altitude and attitude errors against the priors, the speed
implied by the last fix, and the rivals the ambiguity gate compares with."""
from __future__ import annotations

import math

import numpy as np

from anyvisloc_ros.config import LocalizerConfig
from anyvisloc_ros.core import attitude_search, gates
from anyvisloc_ros.core.gallery import Gallery
from anyvisloc_ros.core.heading import split_attitude_error_deg
from anyvisloc_ros.core.query import Hypothesis
from anyvisloc_ros.core.refmap import ReferenceMap
from anyvisloc_ros.core.result import Candidate, Prior, Result

__all__ = ['gate_inputs']


def gate_inputs(cfg: LocalizerConfig, refmap: ReferenceMap, gallery: Gallery, ground_median: float,
                last_fix: tuple[float, np.ndarray] | None, jump_rejections: int, res: Result, best: Candidate,
                candidates: list[Candidate], prior: Prior, stamp: float, h: float,
                hy: Hypothesis) -> gates.GateInputs:
    """``last_fix``: (stamp, x y) of the last FIX; ``h``: the prior's height above ground; ``hy``:
    the hypothesis the best candidate was found at."""
    C = best.pose.C
    if prior.altitude_ref == 'agl':
        ground = refmap.dsm_height(C[None, :2])[0]
        if not math.isfinite(ground):
            ground = ground_median
        alt_err = abs((C[2] - ground) - h)
    else:
        alt_err = abs(C[2] - prior.altitude)
    att = None
    if prior.camera_R is not None and cfg.prior != 'unknown':
        att = gates.attitude_errors(best.pose.R, prior.camera_R, cfg.prior,
                                    attitude_search.heading_sigma_deg(cfg, prior), cfg.tilt_sigma_deg, cfg.gates)
    search_heading = search_tilt = None
    if hy.heading_offset_deg is not None:
        search_heading = gates.heading_error_deg(best.pose.R, hy.R_wc)
    if hy.tilt_offset_deg is not None:
        search_tilt = split_attitude_error_deg(best.pose.R, hy.R_wc)[0]
    speed, dt = None, float('inf')
    if last_fix is not None and stamp > last_fix[0]:
        dt = stamp - last_fix[0]
        speed = float(np.linalg.norm(C[:2] - last_fix[1])) / dt
    # Scores come from the primary matcher for every candidate (or its 2D agreement when PnP
    # was skipped), so a refined winner is not compared with unrefined runner-ups.
    rivals = []
    if best.tile_id >= 0:
        g = gallery
        for o in candidates[1:]:
            if o.tile_id >= 0:
                rivals.append(gates.Rival(
                    tile_distance_m=g.tile_distance_m(o.tile_id, best.tile_id), tile_size_m=g.tile_size_m(o.tile_id),
                    pose_distance_m=None if o.pose is None else float(np.linalg.norm(o.pose.C[:2] - C[:2])),
                    score=o.floor_score))
    return gates.GateInputs(
        limits=cfg.gates, n_inliers=best.n_inliers, n_matches=best.n_matches, reproj_rms=best.reproj_rms,
        position=C, map_bounds=tuple(refmap.bounds), height_agl_m=h, altitude_error_m=alt_err,
        sigma_xy_m=res.sigma_xy, attitude_error_deg=None if att is None else att.error,
        attitude_tolerance_deg=None if att is None else att.tolerance,
        heading_error_deg=None if att is None else att.heading,
        heading_tolerance_deg=math.inf if att is None else att.heading_tolerance,
        search_heading_error_deg=search_heading,
        search_heading_tolerance_deg=attitude_search.search_heading_tolerance_deg(cfg),
        search_tilt_error_deg=search_tilt, search_tilt_tolerance_deg=attitude_search.search_tilt_tolerance_deg(cfg),
        implied_speed_mps=speed, since_last_fix_s=dt,
        jump_rejections=jump_rejections, best_score=best.primary_inliers or best.n_inliers,
        rivals=tuple(rivals))
