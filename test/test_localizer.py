"""End-to-end localization (core/localizer.py) on the rendered scene of localizer_scene.py.

Besides accuracy this checks integrity: every bad input and every failed gate is a NO_FIX with
the right reason, never an exception, and a view of a different map never gives a FIX.
test_reasons.py produces every NO_FIX reason; test_gates.py tests each gate on its own.
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from localizer_scene import (BASE, CAMERA, MAX_ERR_M, VIEWS, Scene, check_fix, no_fix, prior_for,
                             shared_scene)

from anyvisloc_ros.config import build_config
from anyvisloc_ros.core.camera import attitude_to_R
from anyvisloc_ros.core.localizer import Frame, Localizer, Prior, Reason, Status


@pytest.fixture(scope='module')
def scene(tmp_path_factory) -> Scene:
    return shared_scene(tmp_path_factory)


@pytest.mark.parametrize('view', VIEWS, ids=[f"tilt{v[3]:.0f}_yaw{v[4]:.0f}_agl{v[2]:.0f}" for v in VIEWS])
def test_rendered_views_localize(scene, view):
    x, y, agl, tilt, yaw = view
    pose = scene.pose((x, y), agl, tilt, yaw)
    res = scene.localizer().localize(scene.frame(pose), prior_for(pose, agl))
    check_fix(res, pose, f"view {view}")
    # the fix carries its evidence and a sane calibrated covariance
    assert res.n_inliers >= 25 and len(res.inliers_uv) == len(res.inliers_xyz) == res.n_inliers
    cov = res.covariance
    assert cov.shape == (6, 6) and np.allclose(cov, cov.T) and np.linalg.eigvalsh(cov).min() > 0
    assert 0.5 <= res.sigma_xy < 5.0     # the 0.5 m floor, and not absurdly large
    assert res.candidates and res.candidates[0].n_inliers == res.n_inliers
    assert 0 <= res.level < len(scene.gallery.levels)


@pytest.mark.parametrize('view', [VIEWS[0], VIEWS[2]], ids=['nadir', 'tilt32'])
def test_topn_with_position_prior(scene, view):
    x, y, agl, tilt, yaw = view
    pose = scene.pose((x, y), agl, tilt, yaw)
    loc = scene.localizer(strategy='topn', top_n=5, search_radius_m=150.0)
    res = loc.localize(scene.frame(pose), prior_for(pose, agl, sigma_m=15.0))
    check_fix(res, pose, f"topn {view}")
    assert len(res.candidates) <= 5 and res.retrieved


def test_overlapping_candidates_get_one_pnp(scene):
    """overlap_solve_ratio=1: once a candidate has a pose, the tiles overlapping it get no PnP
    (the ambiguity gate ignores them), and the fix is still right."""
    x, y, agl, tilt, yaw = VIEWS[0]
    pose = scene.pose((x, y), agl, tilt, yaw)
    frame, prior = scene.frame(pose), prior_for(pose, agl, sigma_m=15.0)
    every = scene.localizer(strategy='topn', top_n=5, search_radius_m=150.0).localize(frame, prior)
    fewer = scene.localizer(strategy='topn', top_n=5, search_radius_m=150.0,
                            overlap_solve_ratio=1.0).localize(frame, prior)
    check_fix(every, pose, 'every candidate solved')
    check_fix(fewer, pose, 'overlapping ones skipped')
    g = scene.gallery

    def overlap(a, b):
        return np.linalg.norm(g.centres[a.tile_id] - g.centres[b.tile_id]) <= g.levels[int(g.level_of[a.tile_id])].size_m

    posed_every = [c for c in every.candidates if c.pose is not None]
    posed_fewer = [c for c in fewer.candidates if c.pose is not None]
    assert sum(overlap(a, b) for i, a in enumerate(posed_every) for b in posed_every[i + 1:]) >= 1
    assert not any(overlap(a, b) for i, a in enumerate(posed_fewer) for b in posed_fewer[i + 1:])
    assert len(posed_fewer) < len(posed_every)
    # the posed one is the best-agreeing candidate
    assert posed_fewer[0].n_agree == max(c.n_agree for c in fewer.candidates)
    # at 0.8, an overlapping candidate is solved only when it agrees almost as well as the best
    some = scene.localizer(strategy='topn', top_n=5, search_radius_m=150.0,
                           overlap_solve_ratio=0.8).localize(frame, prior)
    check_fix(some, pose, 'overlapping ones at 0.8')
    top = max(some.candidates, key=lambda c: c.n_agree)
    for c in some.candidates:
        if c is not top and overlap(c, top):
            assert (c.pose is not None) == (c.n_agree >= 0.8 * top.n_agree)


class _FixedQuery:
    """A global descriptor whose every query is [1, 0]: with the gallery descriptors below, the
    retrieval ranks tiles by their distance from the truth, farthest first."""

    model_id = 'fixed'

    def describe(self, image):
        return np.array([1.0, 0.0], np.float32)


def test_shortlist_screen_finds_a_tile_retrieval_ranked_last(scene):
    x, y, agl, tilt, yaw = VIEWS[2]
    pose = scene.pose((x, y), agl, tilt, yaw)
    frame = scene.frame(pose)
    prior = Prior(attitude=pose.R, altitude=agl)   # no position prior: the whole level is searched
    g = scene.gallery
    d = np.linalg.norm(g.centres - pose.C[:2], axis=1)
    a = d / d.max()
    gallery = dataclasses.replace(g, descriptors=np.stack([a, np.sqrt(1 - a * a)], axis=1).astype(np.float32))

    def run(shortlist):
        cfg = build_config({'localizer': {**BASE, 'strategy': 'topn', 'top_n': 3, 'search_radius_m': 0.0,
                                          'shortlist': shortlist}}).localizer
        return Localizer(scene.refmap, gallery, _FixedQuery(), scene.extractor, scene.matcher, cfg).localize(frame,
                                                                                                            prior)

    res = run(0)
    pool = g.tiles_of_level(res.level)
    assert len(pool) > 20     # a real search, not a handful of tiles
    assert not res.ok and res.detail   # the three farthest tiles: no fix, and above all no wrong one
    res = run(len(pool))
    check_fix(res, pose, 'screened shortlist')
    assert 'screen' in res.timings_ms and len(res.candidates) == 3
    assert res.candidates[0].rank >= len(pool) - 10   # it came from the bottom of the retrieval list


def test_baseline_geometry_runs(scene):
    x, y, agl, tilt, yaw = VIEWS[0]
    pose = scene.pose((x, y), agl, tilt, yaw)
    res = scene.localizer(geometry='baseline').localize(scene.frame(pose), prior_for(pose, agl))
    # at nadir the paper's yaw-rotated crop is a fine query too
    check_fix(res, pose, 'baseline nadir')
    x, y, agl, tilt, yaw = VIEWS[2]
    pose = scene.pose((x, y), agl, tilt, yaw)
    res = scene.localizer(geometry='baseline').localize(scene.frame(pose), prior_for(pose, agl))
    # tilted 32 deg the paper's crop still fixes this view (0.2 m off when measured)
    check_fix(res, pose, 'baseline tilt32')


def test_timings_have_every_stage(scene):
    x, y, agl, tilt, yaw = VIEWS[2]
    pose = scene.pose((x, y), agl, tilt, yaw)
    # the search radius from the prior's sigma (3 sigma + the tile size), not a fixed one
    res = scene.localizer(search_radius_m=0.0).localize(scene.frame(pose, stamp=12.5), prior_for(pose, agl))
    assert res.ok and res.stamp == 12.5
    t = res.timings_ms
    for k in ('rectify', 'extract', 'describe', 'retrieve', 'tile_features', 'match', 'pnp', 'gates', 'total'):
        assert k in t and t[k] >= 0.0, k
    stages = sum(v for k, v in t.items() if k != 'total')
    assert stages <= t['total'] * 1.001 + 0.01


# --------------------------------------------------------------------------------------------
# bad inputs: NO_FIX with the right reason, never an exception

@pytest.fixture(scope='module')
def good(scene):
    """One good frame, its pose and prior."""
    x, y, agl, tilt, yaw = VIEWS[0]
    pose = scene.pose((x, y), agl, tilt, yaw)
    return scene.frame(pose), pose, prior_for(pose, agl), agl


BAD_IMAGES = {
    'empty': lambda img: np.zeros((0, 0, 3), np.uint8),
    'float': lambda img: img.astype(np.float32) / 255.0,
    'uint16': lambda img: img.astype(np.uint16) * 256,
    'rgba_wrong_size': lambda img: np.zeros((img.shape[0], img.shape[1], 4), np.uint8),
    'half_size': lambda img: np.ascontiguousarray(img[::2, ::2]),
    'transposed': lambda img: np.ascontiguousarray(img.transpose(1, 0, 2)),
    'none': lambda img: None,
}


@pytest.mark.parametrize('kind', sorted(BAD_IMAGES))
def test_bad_image(scene, good, kind):
    frame, _, prior, _ = good
    bad = Frame(image=BAD_IMAGES[kind](frame.image), camera=CAMERA)
    no_fix(scene.localizer().localize(bad, prior), Reason.BAD_IMAGE)


def _rot_nan():
    R = attitude_to_R(0, 0, 0)
    R[1, 1] = np.nan
    return R


BAD_PRIORS = {
    'nan_altitude': lambda p: Prior(attitude=p.attitude, altitude=float('nan'), position=p.position),
    'inf_altitude': lambda p: Prior(attitude=p.attitude, altitude=float('inf'), position=p.position),
    'nan_attitude': lambda p: Prior(attitude=_rot_nan(), altitude=p.altitude, position=p.position),
    'scaled_attitude': lambda p: Prior(attitude=2.0 * np.asarray(p.attitude), altitude=p.altitude),
    'reflection': lambda p: Prior(attitude=np.asarray(p.attitude) @ np.diag([1.0, 1.0, -1.0]), altitude=p.altitude),
    'not_3x3': lambda p: Prior(attitude=np.eye(4), altitude=p.altitude),
    'no_attitude_with_yp': lambda p: Prior(attitude=None, altitude=p.altitude, position=p.position),
    'nan_position': lambda p: Prior(attitude=p.attitude, altitude=p.altitude, position=np.array([np.nan, 1.0])),
    'nan_position_cov': lambda p: Prior(attitude=p.attitude, altitude=p.altitude, position=p.position,
                                        position_cov=np.full((2, 2), np.nan)),
    'position_cov_3x3': lambda p: Prior(attitude=p.attitude, altitude=p.altitude, position=p.position,
                                        position_cov=np.eye(3)),
    'bad_altitude_ref': lambda p: Prior(attitude=p.attitude, altitude=p.altitude, altitude_ref='msl'),
    'zero_height': lambda p: Prior(attitude=p.attitude, altitude=0.0, position=p.position),
    'negative_height': lambda p: Prior(attitude=p.attitude, altitude=-30.0, position=p.position),
}


@pytest.mark.parametrize('kind', sorted(BAD_PRIORS))
def test_bad_prior(scene, good, kind):
    frame, _, prior, _ = good
    no_fix(scene.localizer().localize(frame, BAD_PRIORS[kind](prior)), Reason.BAD_PRIOR)


def test_view_of_the_sky(scene, good):
    """Looking up (tilt 130: no ray reaches the ground) is NO_GROUND; looking just above the
    horizon (tilt 95: only a far, grazing strip of ground) is some NO_FIX."""
    frame, pose, _, agl = good
    up = Prior(attitude=attitude_to_R(0.0, 130.0, 40.0), altitude=agl, position=pose.C[:2])
    no_fix(scene.localizer().localize(frame, up), Reason.NO_GROUND)
    sky_pose = scene.pose(pose.C[:2], agl, 95.0, 40.0)
    sky = scene.frame(sky_pose)
    res = scene.localizer().localize(sky, Prior(attitude=sky_pose.R, altitude=agl, position=sky_pose.C[:2]))
    assert res.status is Status.NO_FIX and res.reason is not None


def test_noise_image(scene, good):
    _, _, prior, _ = good
    img = np.random.default_rng(3).integers(0, 256, (CAMERA.height, CAMERA.width, 3), dtype=np.uint8)
    res = scene.localizer().localize(Frame(image=img, camera=CAMERA), prior)
    assert res.status is Status.NO_FIX and res.reason is not None


@pytest.mark.parametrize('view', [VIEWS[0], VIEWS[3]], ids=['nadir', 'tilt44'])
def test_view_of_another_map_gives_no_fix(scene, view):
    """Integrity: a textured view of ground that is not in the map must not give a FIX."""
    x, y, agl, tilt, yaw = view
    pose = scene.pose((x, y), agl, tilt, yaw, refmap=scene.other_map)
    frame = scene.frame(pose, refmap=scene.other_map)
    for strategy in ('all', 'topn'):
        res = scene.localizer(strategy=strategy).localize(frame, prior_for(pose, agl))
        assert res.status is Status.NO_FIX, f"{strategy}: FIX on a foreign view ({res.n_inliers} inliers)"
        assert res.reason is not None
    # and with no position prior: every tile of the level is a candidate
    res = scene.localizer(strategy='all').localize(frame, Prior(attitude=pose.R, altitude=agl))
    assert len(res.candidates) == len(scene.gallery.tiles_of_level(res.level))
    assert res.status is Status.NO_FIX, f"no prior: FIX on a foreign view ({res.n_inliers} inliers)"


# --------------------------------------------------------------------------------------------
# gates

def test_min_inliers_gate(scene, good):
    frame, pose, prior, _ = good
    ok = scene.localizer().localize(frame, prior)
    assert ok.ok
    # one more inlier than this frame has (and fewer than its keypoints, so matching still runs)
    res = scene.localizer(gates={'min_inliers': ok.n_inliers + 1}).localize(frame, prior)
    no_fix(res, Reason.FEW_INLIERS)
    # the solution is still reported for diagnostics, and it is right
    assert res.pose is not None and np.linalg.norm(res.pose.C[:2] - pose.C[:2]) < MAX_ERR_M
    assert res.n_inliers == ok.n_inliers


@pytest.mark.parametrize('factor', [0.5, 1.6])
def test_altitude_gate(scene, good, factor):
    """A height prior 50 % low or 60 % high: SIFT still matches (scale invariant) and PnP finds
    the true pose, whose height disagrees with the prior.  The view rectified at half its height
    keeps 33 distinct inliers, so the inlier minimum is lowered to let the altitude gate speak."""
    frame, pose, _, agl = good
    wrong = Prior(attitude=pose.R, altitude=agl * factor, position=pose.C[:2])
    res = scene.localizer(gates={'min_inliers': 25}).localize(frame, wrong)
    no_fix(res, Reason.ALTITUDE_MISMATCH)
    assert res.gates['altitude_error_m'] == pytest.approx(abs(factor - 1.0) * agl, abs=3.0)


def test_wrong_yaw_prior_is_rejected(scene):
    """Yaw off by 40 deg with prior 'yp': SIFT still matches the rotated view, so PnP finds the
    true pose, whose attitude is 40 deg from the IMU's: ATTITUDE_MISMATCH."""
    for x, y, agl, tilt, yaw in (VIEWS[0], VIEWS[2]):
        pose = scene.pose((x, y), agl, tilt, yaw)
        R_wrong = attitude_to_R(0.0, tilt, yaw + 40.0)
        res = scene.localizer(prior='yp').localize(scene.frame(pose), prior_for(pose, agl, R=R_wrong))
        no_fix(res, Reason.ATTITUDE_MISMATCH)
        assert np.linalg.norm(res.pose.C[:2] - pose.C[:2]) < MAX_ERR_M
        assert res.gates['attitude_error_deg'] == pytest.approx(40.0, abs=1.5)


def test_pitch_only_prior_tries_four_yaws(scene):
    x, y, agl, tilt, yaw = VIEWS[0]
    pose = scene.pose((x, y), agl, tilt, yaw)
    R_noyaw = attitude_to_R(0.0, tilt, 0.0)
    res = scene.localizer(prior='p').localize(scene.frame(pose), prior_for(pose, agl, R=R_noyaw))
    check_fix(res, pose, "prior 'p'")


def test_jump_gate(scene):
    """A second frame 500 m from the first, 1 s later, is a JUMP; after three rejections in a
    row the last fix is taken to be the outlier and the new position is accepted."""
    loc = scene.localizer()
    a = scene.pose((110.0, -110.0), 130.0, 0.0, 15.0)
    off = 500.0 / math.sqrt(2)
    b = scene.pose((110.0 + off, -110.0 - off), 130.0, 0.0, 75.0)
    assert np.linalg.norm(a.C[:2] - b.C[:2]) == pytest.approx(500.0, abs=1e-6)
    fa, fb = scene.frame(a), scene.frame(b)
    r = loc.localize(Frame(fa.image, CAMERA, stamp=100.0), prior_for(a, 130.0))
    check_fix(r, a, 'first frame')
    for k in range(3):
        r = loc.localize(Frame(fb.image, CAMERA, stamp=101.0 + k), prior_for(b, 130.0))
        no_fix(r, Reason.JUMP)
        assert r.gates['implied_speed_mps'] > 100.0
        assert np.linalg.norm(r.pose.C[:2] - b.C[:2]) < MAX_ERR_M    # the solution itself was right
    r = loc.localize(Frame(fb.image, CAMERA, stamp=104.0), prior_for(b, 130.0))
    check_fix(r, b, 'after three rejections')
    # and from the new fix, a small step is fine and the big jump back is rejected again
    r = loc.localize(Frame(fb.image, CAMERA, stamp=105.0), prior_for(b, 130.0))
    check_fix(r, b, 'same place 1 s later')
    r = loc.localize(Frame(fa.image, CAMERA, stamp=106.0), prior_for(a, 130.0))
    no_fix(r, Reason.JUMP)
    loc.reset()
    r = loc.localize(Frame(fa.image, CAMERA, stamp=107.0), prior_for(a, 130.0))
    check_fix(r, a, 'after reset')


def test_same_place_tiles_are_matched_only_when_needed(scene):
    """With the screen on, a tile at the same place as a better-screened one is not even matched
    (screen.defer_same_place) while another candidate gets a pose; when none does, the deferred
    tiles are matched and solved after all."""
    x, y, agl, tilt, yaw = VIEWS[0]
    pose = scene.pose((x, y), agl, tilt, yaw)
    frame, prior = scene.frame(pose), prior_for(pose, agl, sigma_m=15.0)
    kw = dict(strategy='topn', top_n=5, search_radius_m=150.0, shortlist=40)
    every = scene.localizer(**kw).localize(frame, prior)
    fewer = scene.localizer(**kw, overlap_solve_ratio=0.8).localize(frame, prior)
    check_fix(every, pose, 'every candidate matched')
    check_fix(fewer, pose, 'same-place tiles deferred')
    assert len(every.candidates) == 5 and 1 <= len(fewer.candidates) < 5
    assert {c.tile_id for c in fewer.candidates} < {c.tile_id for c in every.candidates}
    assert fewer.pose.C == pytest.approx(every.pose.C, abs=1.0)
    # Nothing can be posed (an inlier gate no candidate reaches): every deferred tile is matched too.
    unreachable = max(c.n_inliers for c in every.candidates) + 1
    none = scene.localizer(**kw, overlap_solve_ratio=0.8, gates={'min_inliers': unreachable}).localize(frame, prior)
    assert none.status is Status.NO_FIX
    assert {c.tile_id for c in none.candidates} == {c.tile_id for c in every.candidates}
