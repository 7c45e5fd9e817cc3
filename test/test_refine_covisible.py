"""The refine's co-visible keypoints (core/covisible.py) and its union solve (screen.merged,
``localizer.refine_union``) on the rendered scene of localizer_scene.py."""
from __future__ import annotations

import numpy as np
import pytest
from localizer_scene import BASE, CAMERA, VIEWS, RecordingMatcher, Scene, check_fix, prior_for, shared_scene

from anyvisloc_ros.config import ConfigError, build_config
from anyvisloc_ros.core import query, screen
from anyvisloc_ros.core.camera import Pose
from anyvisloc_ros.core.covisible import covisible
from anyvisloc_ros.core.features import Features, Matches
from anyvisloc_ros.core.localizer import Localizer
from anyvisloc_ros.core.screen import Correspondences
from anyvisloc_ros.data.synthetic import render


@pytest.fixture(scope='module')
def scene(tmp_path_factory) -> Scene:
    return shared_scene(tmp_path_factory)


@pytest.fixture(scope='module', params=[2, 3])
def pair(scene, request):
    """An oblique view, the tile under its optical axis, both feature sets and the true pose."""
    x, y, agl, tilt, yaw = VIEWS[request.param]
    pose = scene.pose((x, y), agl, tilt, yaw)
    image = render.render_view(scene.refmap, CAMERA, pose).image
    cfg = build_config({'localizer': BASE}).localizer
    view, level = query.make_view(image, CAMERA, pose.R, agl, scene.gallery, cfg)
    feats = query.view_features(scene.extractor, view)
    ids = np.flatnonzero(scene.gallery.level_of == level)
    centre = pose.C[:2] + view.centre_ground()          # the view's ground centre, map frame
    tid = int(ids[np.argmin(np.linalg.norm(scene.gallery.centres[ids] - centre, axis=1))])
    return view, feats, scene.gallery.tile_features(tid), scene.gallery.tile_grid(tid), pose


def _true_pairs(scene, view, feats, tile, grid, pose, px: float = 3.0):
    """Ratio-test matches that the true pose confirms to ``px``: (query index, tile index)."""
    m = scene.matcher.match(feats, tile)
    q_xy, t_xy = m.points(feats, tile)
    XY = grid.pixel_to_map(t_xy.astype(np.float64))
    Z = scene.refmap.dsm_height(XY)
    uv, front = pose.project(np.concatenate([XY, Z[:, None]], axis=1), CAMERA)
    ok = front & (np.linalg.norm(uv - view.to_raw(q_xy), axis=1) < px)
    return m.idx[ok]


def test_covisible_keeps_every_true_correspondence(scene, pair):
    view, feats, tile, grid, pose = pair
    true = _true_pairs(scene, view, feats, tile, grid, pose)
    assert len(true) >= 30, "the scene gives too few true matches to judge the filter"
    # a pose a few metres and a degree off, as MNN's is
    off = Pose(R=pose.R, C=pose.C + np.array([3.0, -2.0, 1.5]))
    for p in (pose, off):
        co = covisible(p, CAMERA, view, feats, tile, grid, scene.refmap, 0.1)
        kept_q, kept_t = np.isin(true[:, 0], co.query_idx), np.isin(true[:, 1], co.tile_idx)
        assert np.all(kept_q & kept_t), f"{np.sum(~(kept_q & kept_t))} of {len(true)} true matches dropped"
        assert 0 < len(co.query_idx) <= len(feats) and 0 < len(co.tile_idx) <= len(tile)


def test_covisible_grows_with_the_margin_and_drops_all_far_away(scene, pair):
    view, feats, tile, grid, pose = pair
    cuts = [covisible(pose, CAMERA, view, feats, tile, grid, scene.refmap, m) for m in (0.0, 0.1, 0.5)]
    for a, b in zip(cuts, cuts[1:]):
        assert set(a.query_idx) <= set(b.query_idx) and set(a.tile_idx) <= set(b.tile_idx)
    assert len(cuts[0].tile_idx) < len(tile) or len(cuts[0].query_idx) < len(feats), \
        "nothing outside either frame: no test"
    far = Pose(R=pose.R, C=pose.C + np.array([2000.0, 0.0, 0.0]))
    co = covisible(far, CAMERA, view, feats, tile, grid, scene.refmap, 0.1)
    assert len(co.query_idx) == 0 and len(co.tile_idx) == 0


def test_merged_holds_each_point_pair_once():
    rng = np.random.default_rng(3)
    uv, xyz = rng.uniform(0, 500, (20, 2)), rng.uniform(0, 100, (20, 3))
    a = Correspondences(uv[:12], xyz[:12], n_matches=15, n_agree=11)
    m = screen.merged(a, uv[8:], xyz[8:])          # 4 pairs in both
    assert len(m.uv) == len(m.xyz) == m.n_matches == 20 and m.n_agree == 11
    got = {tuple(r) for r in np.concatenate([m.uv, m.xyz], axis=1)}
    assert got == {tuple(r) for r in np.concatenate([uv, xyz], axis=1)}
    empty = Correspondences(np.zeros((0, 2)), np.zeros((0, 3)), n_matches=0)
    assert len(screen.merged(empty, uv[:3], xyz[:3]).uv) == 3
    # the same pairs give the same rows in the same order, whichever side they came from
    b = Correspondences(uv[8:], xyz[8:], n_matches=12)
    swapped = screen.merged(b, uv[:12], xyz[:12])
    assert np.array_equal(swapped.uv, m.uv) and np.array_equal(swapped.xyz, m.xyz)


def test_merged_keeps_the_pose_pairs_repeats_and_all():
    """The union never drops one of the pose's pairs, even a repeated one (screen.correspondences
    keeps each pair once, but a merge must not depend on that), or the solve would see fewer than
    the pose had."""
    rng = np.random.default_rng(4)
    uv, xyz = rng.uniform(0, 500, (10, 2)), rng.uniform(0, 100, (10, 3))
    pose_uv, pose_xyz = np.concatenate([uv[:6], uv[:2]]), np.concatenate([xyz[:6], xyz[:2]])   # 2 repeats
    refine = Correspondences(uv[4:], xyz[4:], n_matches=6)     # 2 pairs shared with the pose's
    m = screen.merged(refine, pose_uv, pose_xyz)
    assert len(m.uv) == 8 + 4                                  # all 8 of the pose's, the 4 new ones
    rows = [tuple(r) for r in np.concatenate([m.uv, m.xyz], axis=1)]
    assert rows.count(tuple(np.concatenate([uv[0], xyz[0]]))) == 2


class EveryOtherMatch(RecordingMatcher):
    """A refine that finds half of what the real matcher finds: matches of its own that are
    neither a superset nor a subset of the primary's (as LighterGlue's are of MNN's)."""

    def match(self, a: Features, b: Features) -> Matches:
        m = super().match(a, b)
        return Matches(m.idx[::2], m.scores[::2])


def _localize(scene: Scene, refine_matcher: str | None = 'ratio', refine_cls=RecordingMatcher, **over):
    x, y, agl, tilt, yaw = VIEWS[2]
    pose = scene.pose((x, y), agl, tilt, yaw)
    cfg = build_config({'localizer': {**BASE, 'strategy': 'topn', 'top_n': 3, 'search_radius_m': 150.0,
                                      'refine_top': 1, **over}}).localizer
    refine = refine_cls(refine_matcher) if refine_matcher else None
    loc = Localizer(scene.refmap, scene.gallery, scene.descriptor, scene.extractor, scene.matcher, cfg,
                    refine_matcher=refine)
    res = loc.localize(scene.frame(pose), prior_for(pose, agl, sigma_m=15.0))
    check_fix(res, pose, str(over))
    return res, refine


def test_the_refine_matcher_gets_the_covisible_keypoints_and_the_fix_holds(scene):
    _, full = _localize(scene)
    res, cut = _localize(scene, refine_covisible_margin=0.1)
    (qa, ta), (qb, tb) = full.calls[0], cut.calls[0]
    assert len(qb) <= len(qa) and len(tb) <= len(ta) and len(qb) * len(tb) < len(qa) * len(ta)
    # a subset of the same keypoints, in the same image frame
    assert qb.image_size == qa.image_size and tb.image_size == ta.image_size
    assert {tuple(p) for p in qb.keypoints} <= {tuple(p) for p in qa.keypoints}


def test_the_union_solve_keeps_the_primary_inliers_in_play(scene):
    """With a refine of its own matches over the ratio test's, the winner is solved on both: more
    support than its primary matches alone, and a solution of its own, not the refine's."""
    primary, _ = _localize(scene, refine_matcher=None)
    alone, _ = _localize(scene, refine_matcher='mnn', refine_cls=EveryOtherMatch)
    res, _ = _localize(scene, refine_matcher='mnn', refine_cls=EveryOtherMatch, refine_union=True)
    best, first, refined = (max(r.candidates, key=lambda c: c.n_inliers) for r in (res, primary, alone))
    assert best.n_inliers >= best.primary_inliers > 0
    assert best.n_matches >= best.n_inliers
    assert best.n_inliers > first.n_inliers
    assert (best.n_inliers, best.n_matches) != (refined.n_inliers, refined.n_matches)


def test_refine_leaves_validation():
    acc = build_config(preset='accurate').localizer
    assert (acc.refine_union, acc.refine_covisible_margin) == (True, 0.1)
    base = build_config().localizer
    assert (base.refine_union, base.refine_covisible_margin) == (False, 0.0)
    for bad in (-0.1, 2.5, 'wide'):
        with pytest.raises(ConfigError, match="'localizer.refine_covisible_margin'"):
            build_config({'localizer': {'refine_covisible_margin': bad}})
