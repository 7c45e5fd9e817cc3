"""Heading and tilt search, and re-rectification (core/attitude_search.py and its hooks in core/localizer.py).

The localizer cases use XFeat + MNN (real ONNX), whose descriptors are not rotation invariant: a
view rectified 70 degrees off the true heading finds no tile, which is what the search is for.
The scene is the localizer tests' textured map (test/localizer_scene.py) with an XFeat gallery.
"""
from __future__ import annotations

import numpy as np
import pytest
from helpers import ThumbnailDescriptor
from localizer_scene import CAMERA, GALLERY, MAX_ERR_M, make_map

from anyvisloc_ros.config import GateConfig, LocalizerConfig, build_config
from anyvisloc_ros.core import attitude_search, gates
from anyvisloc_ros.core.camera import Pose, attitude_to_R, perturb_attitude
from anyvisloc_ros.core.features import FeatureConfig, create_extractor, create_matcher
from anyvisloc_ros.core.gallery_build import build_gallery
from anyvisloc_ros.core.heading import heading_offset_deg
from anyvisloc_ros.core.localizer import Frame, Localizer, Prior, Reason, Status
from anyvisloc_ros.core.tilt_prior import gravity_angle_deg
from anyvisloc_ros.data.synthetic import render
from test_gates import passing

# --------------------------------------------------------------------------------------------
# the pure parts


def test_offsets_span_the_heading_gate_and_no_further():
    cfg = LocalizerConfig()          # threshold 15, step 30; gate 10 + 2 sigma
    assert attitude_search.heading_offsets(0.0, cfg) == (0.0,)
    assert attitude_search.heading_offsets(14.9, cfg) == (0.0,)
    # sigma 15: the gate allows 40 deg, one step each way
    assert attitude_search.heading_offsets(15.0, cfg) == (0.0, 30.0, -30.0)
    # sigma 30: the gate allows 70 deg
    assert attitude_search.heading_offsets(30.0, cfg) == (0.0, 30.0, -30.0, 60.0, -60.0)
    # sigma 90: the whole circle, each heading once (+180 and -180 are one)
    full = attitude_search.heading_offsets(90.0, cfg)
    assert len(full) == 12 and 180.0 in full and -180.0 not in full
    assert sorted(d % 360.0 for d in full) == [30.0 * k for k in range(12)]


def test_offsets_only_for_a_yaw_prior_and_an_enabled_search():
    assert attitude_search.heading_offsets(30.0, LocalizerConfig(prior='p')) == (0.0,)
    assert attitude_search.heading_offsets(30.0, LocalizerConfig(heading_search_sigma_deg=0.0)) == (0.0,)
    cfg = LocalizerConfig(heading_search_step_deg=45.0, gates=GateConfig(prior_sigmas=3.0))
    assert attitude_search.heading_offsets(20.0, cfg) == (0.0, 45.0, -45.0)


def test_heading_sigma_is_the_priors_own_first():
    R = attitude_to_R(0.0, 10.0, 40.0)
    cfg = LocalizerConfig(heading_sigma_deg=5.0)
    assert attitude_search.heading_sigma_deg(cfg, Prior(attitude=R, altitude=100.0)) == 5.0
    assert attitude_search.heading_sigma_deg(cfg, Prior(attitude=R, altitude=100.0, heading_sigma_deg=25.0)) == 25.0


def test_tilt_offsets_span_the_tilt_check():
    cfg = LocalizerConfig(tilt_sigma_deg=10.0)   # threshold 5, step 20; tilt check 10 + 2 sigma = 30
    assert attitude_search.tilt_offsets(4.9, cfg) == (0.0,)
    assert attitude_search.tilt_offsets(10.0, cfg) == (0.0, 20.0, -20.0)
    assert attitude_search.tilt_offsets(30.0, cfg) == (0.0, 20.0, -20.0, 40.0, -40.0, 60.0, -60.0)
    assert attitude_search.tilt_offsets(30.0, LocalizerConfig(prior='p')) == (0.0,)
    assert attitude_search.tilt_offsets(30.0, LocalizerConfig(tilt_search_sigma_deg=0.0)) == (0.0,)


def test_attitude_offsets_cross_headings_and_tilts_prior_first():
    R = attitude_to_R(0.0, 30.0, 100.0)
    prior = Prior(attitude=R, altitude=100.0)
    assert attitude_search.attitude_offsets(LocalizerConfig(), prior) == ((0.0, 0.0),)
    both = attitude_search.attitude_offsets(LocalizerConfig(heading_sigma_deg=15.0, tilt_sigma_deg=10.0), prior)
    assert both[0] == (0.0, 0.0) and len(both) == 9 and len(set(both)) == 9
    assert {t for _, t in both} == {0.0, 20.0, -20.0} and {d for d, _ in both} == {0.0, 30.0, -30.0}
    # yaw sigma 60 and tilt sigma 30 cross 9 x 7: the 16 nearest are kept, the prior's own first
    wide = attitude_search.attitude_offsets(LocalizerConfig(heading_sigma_deg=60.0, tilt_sigma_deg=30.0), prior)
    assert len(wide) == 16 and wide[0] == (0.0, 0.0)
    assert {(30.0, 0.0), (-30.0, 0.0), (0.0, 20.0), (0.0, -20.0), (30.0, 20.0)} <= set(wide)
    assert (0.0, 60.0) not in wide and (120.0, 0.0) not in wide


def test_the_refit_trusts_the_tilt_no_more_than_declared():
    assert attitude_search.tilt_prior_sigma_deg(LocalizerConfig()) == 1.0
    assert attitude_search.tilt_prior_sigma_deg(LocalizerConfig(tilt_sigma_deg=10.0)) == 10.0
    assert attitude_search.tilt_prior_sigma_deg(LocalizerConfig(tilt_prior_sigma_deg=0.0, tilt_sigma_deg=10.0)) == 0.0


def test_keep_best_prefers_the_smaller_turn_on_ties():
    assert attitude_search.keep_best(np.array([12, 40, 40, 3]), 2) == [1, 2]
    assert attitude_search.keep_best(np.array([30, 30, 8]), 1) == [0]
    assert attitude_search.keep_best(np.array([5, 9]), 0) == [1]


def test_rerectifies_past_its_threshold_only():
    cfg = LocalizerConfig(rerectify_deg=5.0)
    R = attitude_to_R(0.0, 30.0, 100.0)
    assert not attitude_search.rerectifies(LocalizerConfig(), perturb_attitude(R, 0.0, 30.0), R)   # off by default
    assert not attitude_search.rerectifies(cfg, perturb_attitude(R, 0.0, 4.0), R)
    assert attitude_search.rerectifies(cfg, perturb_attitude(R, 0.0, 6.0), R)
    assert not attitude_search.rerectifies(LocalizerConfig(rerectify_deg=0.0), perturb_attitude(R, 0.0, 30.0), R)
    baseline = LocalizerConfig(geometry='baseline', rerectify_deg=5.0)
    assert not attitude_search.rerectifies(baseline, perturb_attitude(R, 0.0, 30.0), R)
    assert not attitude_search.rerectifies(cfg, R, None)


def test_search_heading_gate():
    cfg = LocalizerConfig()
    tol = attitude_search.search_heading_tolerance_deg(cfg)
    assert tol == 40.0
    R = attitude_to_R(0.0, 30.0, 100.0)
    err = gates.heading_error_deg(perturb_attitude(R, 20.0, 0.0), R)
    assert err == pytest.approx(20.0, abs=1e-6)
    v = passing(search_heading_error_deg=err, search_heading_tolerance_deg=tol)
    verdict = gates.judge(v)
    assert verdict.reason is None and verdict.values['search_heading_error_deg'] == pytest.approx(20.0)
    verdict = gates.judge(passing(search_heading_error_deg=41.0, search_heading_tolerance_deg=tol))
    assert verdict.reason is Reason.ATTITUDE_MISMATCH and 'searched hypothesis' in verdict.detail


# --------------------------------------------------------------------------------------------
# the localizer with XFeat + MNN

AGL = 150.0


@pytest.fixture(scope='module')
def xscene(tmp_path_factory):
    try:
        extractor = create_extractor('xfeat', FeatureConfig(max_size=None, top_k=2048, threads=2))
    except Exception as e:   # an outside thing: the exported ONNX models
        pytest.skip(f"XFeat is not exported (run `anyvisloc export-models`): {str(e).splitlines()[0]}")
    refmap = make_map(11, 'loc_a')
    descriptor = ThumbnailDescriptor()
    cfg = build_config({'gallery': {**GALLERY, 'cache_dir': str(tmp_path_factory.mktemp('xgallery'))}})
    gallery = build_gallery(refmap, cfg.gallery, descriptor, extractor, progress=False)
    return refmap, gallery, descriptor, extractor, create_matcher('mnn', FeatureConfig())


def _localize(xscene, pose: Pose, R_prior, heading_sigma=None, **over):
    refmap, gallery, descriptor, extractor, matcher = xscene
    cfg = build_config({'localizer': {'extractor': 'xfeat', 'matcher': 'mnn', 'strategy': 'topn', 'top_n': 3,
                                      'shortlist': 100, 'search_radius_m': 150.0, **over}}).localizer
    loc = Localizer(refmap, gallery, descriptor, extractor, matcher, cfg)
    frame = Frame(image=render.render_view(refmap, CAMERA, pose).image, camera=CAMERA, stamp=0.0)
    prior = Prior(attitude=R_prior, altitude=AGL, altitude_ref='agl', position=pose.C[:2] + np.array([6.0, -4.0]),
                  position_cov=np.eye(2) * 100.0, heading_sigma_deg=heading_sigma)
    return loc.localize(frame, prior)


def _pose(refmap, xy, tilt, yaw) -> Pose:
    ground = float(refmap.dsm_height(np.asarray(xy, np.float64)[None])[0])
    return Pose.from_attitude([xy[0], xy[1], ground + AGL], 0.0, tilt, yaw)


def test_heading_search_recovers_a_heading_70_deg_off(xscene):
    pose = _pose(xscene[0], (300.0, -330.0), 20.0, 128.0)
    R_prior = perturb_attitude(pose.R, 70.0, 0.0)
    # without the search the view is rectified 70 deg off: no fix (and no wrong one)
    res = _localize(xscene, pose, R_prior, heading_sigma=35.0, heading_search_sigma_deg=0.0)
    assert res.status is Status.NO_FIX and res.reason is not None
    # searched (sigma 35: turns out to 80 deg), the -60 turn matches and PnP finds the true heading
    res = _localize(xscene, pose, R_prior, heading_sigma=35.0)
    assert res.status is Status.FIX, f"{res.reason} {res.detail}"
    assert float(np.linalg.norm(res.pose.C[:2] - pose.C[:2])) < MAX_ERR_M
    assert abs(heading_offset_deg(res.pose.R, pose.R)) < 1.0
    assert res.gates['heading_error_deg'] == pytest.approx(70.0, abs=1.5)
    assert res.gates['search_heading_error_deg'] == pytest.approx(10.0, abs=1.5)
    assert 'attitude_search' in res.timings_ms


def test_tilt_search_recovers_a_tilt_50_deg_off(xscene):
    """An oblique view (60 deg from nadir) whose prior says 10: rectified at the prior no
    candidate agrees; with the tilt sigma declared (25: hypotheses out to 60 deg) the +40 and +60
    tilts match and PnP finds the true tilt."""
    pose = _pose(xscene[0], (300.0, -330.0), 60.0, 128.0)
    R_prior = perturb_attitude(pose.R, 0.0, -50.0)
    res = _localize(xscene, pose, R_prior, tilt_sigma_deg=25.0, tilt_search_sigma_deg=0.0)
    assert res.status is Status.NO_FIX and res.pose is None
    res = _localize(xscene, pose, R_prior, tilt_sigma_deg=25.0)
    assert res.status is Status.FIX, f"{res.reason} {res.detail}"
    assert float(np.linalg.norm(res.pose.C[:2] - pose.C[:2])) < MAX_ERR_M
    assert gravity_angle_deg(res.pose.R, pose.R) < 2.0
    assert res.gates['attitude_error_deg'] == pytest.approx(50.0, abs=2.0)   # the IMU is still the reference
    assert res.gates['search_tilt_error_deg'] <= 10.5
    assert 'attitude_search' in res.timings_ms


def test_search_tilt_gate():
    tol = attitude_search.search_tilt_tolerance_deg(LocalizerConfig())
    assert tol == 30.0
    assert gates.judge(passing(search_tilt_error_deg=29.0, search_tilt_tolerance_deg=tol)).reason is None
    verdict = gates.judge(passing(search_tilt_error_deg=31.0, search_tilt_tolerance_deg=tol))
    assert verdict.reason is Reason.ATTITUDE_MISMATCH and 'tilt' in verdict.detail


def test_rerectification_corrects_a_tilt_error(xscene):
    pose = _pose(xscene[0], (380.0, -250.0), 40.0, 305.0)
    R_prior = perturb_attitude(pose.R, 0.0, 8.0)      # the prior's tilt 8 deg too far from nadir
    before = _localize(xscene, pose, R_prior, tilt_prior_sigma_deg=0.0)     # the default: off
    after = _localize(xscene, pose, R_prior, rerectify_deg=5.0, tilt_prior_sigma_deg=0.0)
    assert before.pose is not None and after.pose is not None
    assert 'rerectify' in after.timings_ms and 'rerectify' not in before.timings_ms
    assert after.n_inliers > before.n_inliers
    assert gravity_angle_deg(after.pose.R, pose.R) < 1.0
    assert float(np.linalg.norm(after.pose.C[:2] - pose.C[:2])) < MAX_ERR_M
    # the gate's reference stays the IMU: the 8 deg are what it measures
    assert after.gates['attitude_error_deg'] == pytest.approx(8.0, abs=1.0)
