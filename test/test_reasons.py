"""Every NO_FIX reason, produced through ``Localizer.localize`` on the rendered scene.

Each case is a real input that should give that reason: a bad image or prior, a view with no
ground or no texture, a view of ground that is not in the map, a map without heights under the
view, a prior that disagrees with what the camera sees, or a gate set so that a good frame
falls on the wrong side of it.  The table must cover every member of :class:`Reason`.
"""
from __future__ import annotations

import numpy as np
import pytest
from localizer_scene import CAMERA, MAP_PX, VIEWS, Scene, make_map, no_fix, prior_for, shared_scene

from anyvisloc_ros.core.camera import attitude_to_R
from anyvisloc_ros.core.features import FeatureConfig, create_matcher
from anyvisloc_ros.core.localizer import Frame, Prior, Reason


class Case:
    """The scene, one good nadir frame of it, and a view of ground that is not in the map."""

    def __init__(self, scene: Scene):
        self.scene = scene
        x, y, agl, tilt, yaw = VIEWS[0]
        self.agl = agl
        self.pose = scene.pose((x, y), agl, tilt, yaw)
        self.frame = scene.frame(self.pose, stamp=100.0)
        self.prior = prior_for(self.pose, agl)
        x, y, agl, tilt, yaw = VIEWS[3]
        self.foreign_pose = scene.pose((x, y), agl, tilt, yaw, refmap=scene.other_map)
        self.foreign = scene.frame(self.foreign_pose, refmap=scene.other_map)
        self.foreign_prior = prior_for(self.foreign_pose, agl)


def _jump(c: Case):
    """A fix 225 m away one second earlier: 225 m/s implied."""
    loc = c.scene.localizer()
    x, y, agl, tilt, yaw = VIEWS[1]
    other = c.scene.pose((x, y), agl, tilt, yaw)
    first = loc.localize(c.scene.frame(other, stamp=99.0), prior_for(other, agl))
    assert first.ok, f"{first.reason}: {first.detail}"
    return loc.localize(c.frame, c.prior)


def _few_inliers(c: Case):
    ok = c.scene.localizer().localize(c.frame, c.prior)
    assert ok.ok
    return c.scene.localizer(gates={'min_inliers': ok.n_inliers + 1}).localize(c.frame, c.prior)


CASES = {
    Reason.BAD_IMAGE: lambda c: c.scene.localizer().localize(
        Frame(image=c.frame.image.astype(np.float32) / 255.0, camera=CAMERA), c.prior),
    Reason.BAD_PRIOR: lambda c: c.scene.localizer().localize(
        c.frame, Prior(attitude=c.pose.R, altitude=float('nan'), position=c.prior.position)),
    # looking up: no ray reaches the ground
    Reason.NO_GROUND: lambda c: c.scene.localizer().localize(
        c.frame, Prior(attitude=attitude_to_R(0.0, 130.0, 40.0), altitude=c.agl, position=c.pose.C[:2])),
    # a position prior 5 km off the map: no tiles to search
    Reason.OFF_MAP: lambda c: c.scene.localizer().localize(
        c.frame, Prior(attitude=c.pose.R, altitude=c.agl, position=np.array([5000.0, 5000.0]),
                       position_cov=np.eye(2))),
    # a uniform grey image has no keypoints
    Reason.FEW_MATCHES: lambda c: c.scene.localizer().localize(
        Frame(image=np.full((CAMERA.height, CAMERA.width, 3), 128, np.uint8), camera=CAMERA), c.prior),
    # the right tiles are matched, but the map has no heights there: no 2D-3D correspondences
    Reason.PNP_FAILED: lambda c: c.scene.localizer(
        refmap=make_map(11, 'loc_a_no_dsm', dsm=np.full((MAP_PX // 4, MAP_PX // 4), np.nan, np.float32))
    ).localize(c.frame, c.prior),
    # ground that is not in the map, matched without the ratio test: many matches, none agreeing
    Reason.NO_CONSISTENT_CANDIDATE: lambda c: c.scene.localizer(
        matcher=create_matcher('ratio', FeatureConfig(ratio=1.0))).localize(c.foreign, c.foreign_prior),
    Reason.FEW_INLIERS: _few_inliers,
    Reason.LOW_INLIER_RATIO: lambda c: c.scene.localizer(gates={'min_inlier_ratio': 1.0}).localize(c.frame, c.prior),
    Reason.HIGH_REPROJECTION: lambda c: c.scene.localizer(gates={'max_reproj_rms_px': 0.1}).localize(c.frame, c.prior),
    Reason.ATTITUDE_MISMATCH: lambda c: c.scene.localizer().localize(
        c.frame, prior_for(c.pose, c.agl, R=attitude_to_R(0.0, 0.0, VIEWS[0][4] + 40.0))),
    Reason.ALTITUDE_MISMATCH: lambda c: c.scene.localizer().localize(
        c.frame, Prior(attitude=c.pose.R, altitude=1.6 * c.agl, position=c.pose.C[:2])),
    Reason.JUMP: _jump,
    # with ratio 0 any runner-up elsewhere (300 m search radius) makes the frame ambiguous
    Reason.AMBIGUOUS: lambda c: c.scene.localizer(search_radius_m=300.0, gates={'ambiguity_ratio': 0.0}).localize(
        c.frame, c.prior),
    Reason.UNCERTAIN: lambda c: c.scene.localizer(gates={'max_sigma_m': 0.01}).localize(c.frame, c.prior),
}


@pytest.fixture(scope='module')
def case(tmp_path_factory) -> Case:
    return Case(shared_scene(tmp_path_factory))


def test_every_reason_has_a_case():
    assert sorted(CASES, key=lambda r: r.value) == sorted(Reason, key=lambda r: r.value)


@pytest.mark.parametrize('reason', list(Reason), ids=[r.value for r in Reason])
def test_reason_is_produced(case, reason):
    res = CASES[reason](case)
    no_fix(res, reason)
    assert (res.pose is not None) == (reason in _SOLVED), res.detail


#: Reasons given after PnP: the solution stays in the result for diagnostics.
_SOLVED = {Reason.FEW_INLIERS, Reason.LOW_INLIER_RATIO, Reason.HIGH_REPROJECTION, Reason.ATTITUDE_MISMATCH,
           Reason.ALTITUDE_MISMATCH, Reason.JUMP, Reason.AMBIGUOUS, Reason.UNCERTAIN}
