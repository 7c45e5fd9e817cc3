"""What reaches the refine matcher (core/localizer.py ``_refine``), on the rendered scene of
localizer_scene.py: only the strongest ``refine_keypoints`` of each side, and nothing when the best
candidate already has ``refine_skip_inliers``; and the two leaves' validation."""
from __future__ import annotations

import numpy as np
import pytest
from localizer_scene import BASE, VIEWS, Scene, check_fix, prior_for, shared_scene

from anyvisloc_ros.config import PRESETS, Config, ConfigError, build_config, coerce, field_meta
from anyvisloc_ros.core.features import FeatureConfig, Features, Matches, create_matcher
from anyvisloc_ros.core.localizer import Localizer


class _Recording:
    """A real matcher that keeps the features it was given (what the localizer handed it)."""

    def __init__(self, name: str):
        self.inner = create_matcher(name, FeatureConfig())
        self.name = self.inner.name
        self.calls: list[tuple[Features, Features]] = []

    def match(self, a: Features, b: Features) -> Matches:
        self.calls.append((a, b))
        return self.inner.match(a, b)


@pytest.fixture(scope='module')
def scene(tmp_path_factory) -> Scene:
    return shared_scene(tmp_path_factory)


def _localize(scene: Scene, refine_keypoints: int = 0, refine_skip_inliers: int = 0):
    x, y, agl, tilt, yaw = VIEWS[2]
    pose = scene.pose((x, y), agl, tilt, yaw)
    cfg = build_config({'localizer': {**BASE, 'strategy': 'topn', 'top_n': 3, 'search_radius_m': 150.0,
                                      'refine_top': 2, 'refine_keypoints': refine_keypoints,
                                      'refine_skip_inliers': refine_skip_inliers}}).localizer
    primary, refine = _Recording('ratio'), _Recording('ratio')
    loc = Localizer(scene.refmap, scene.gallery, scene.descriptor, scene.extractor, primary, cfg,
                    refine_matcher=refine)
    res = loc.localize(scene.frame(pose), prior_for(pose, agl, sigma_m=15.0))
    check_fix(res, pose, f"refine_keypoints={refine_keypoints} refine_skip_inliers={refine_skip_inliers}")
    return res, primary, refine


def _same(a: Features, b: Features) -> bool:
    return len(a) == len(b) and np.array_equal(a.keypoints, b.keypoints) and np.array_equal(a.scores, b.scores)


def test_refine_gets_the_strongest_keypoints_of_each_side(scene):
    k = 300
    res, primary, refine = _localize(scene, k)
    query = primary.calls[0][0]                    # the primary matcher gets every query keypoint
    assert len(query) > k
    assert len(refine.calls) == min(2, len(res.candidates)) >= 1
    tiles = [scene.gallery.tile_features(c.tile_id) for c in res.candidates]
    for a, b in refine.calls:
        assert len(a) == k and len(b) == k
        assert _same(a, query.top(k))
        assert a.scores.min() >= np.sort(query.scores)[-k]
        full = next(t for t in tiles if _same(b, t.top(k)))
        assert len(full) > k and b.scores.min() >= np.sort(full.scores)[-k]


def test_zero_gives_the_refine_matcher_every_keypoint(scene):
    res, primary, refine = _localize(scene, 0)
    query = primary.calls[0][0]
    tiles = [scene.gallery.tile_features(c.tile_id) for c in res.candidates]
    assert len(refine.calls) == min(2, len(res.candidates)) >= 1
    for a, b in refine.calls:
        assert _same(a, query)
        assert any(_same(b, t) for t in tiles)


def test_no_refine_when_the_best_candidate_has_refine_skip_inliers(scene):
    res, _, refine = _localize(scene)
    best = max(c.primary_inliers for c in res.candidates)      # the primary matcher's best, before the refine
    assert best > 0 and len(refine.calls) == min(2, len(res.candidates))
    _, _, refine = _localize(scene, refine_skip_inliers=best)
    assert refine.calls == []
    _, _, refine = _localize(scene, refine_skip_inliers=best + 1)
    assert len(refine.calls) == min(2, len(res.candidates))


def test_refine_keypoints_validation():
    typ, meta = field_meta(Config)['localizer.refine_keypoints']
    assert typ is int and (meta['min'], meta['max']) == (0, 8192)
    assert build_config().localizer.refine_keypoints == 0           # default: every keypoint, as before
    assert coerce('512', typ, 'localizer.refine_keypoints', meta) == 512
    for bad, why in ((-1, 'below the minimum 0'), (8193, 'above the maximum 8192'), (1.5, 'expected int'),
                     ('many', 'expected int')):
        with pytest.raises(ConfigError, match=f"'localizer.refine_keypoints'.*{why}"):
            build_config({'localizer': {'refine_keypoints': bad}})


def test_refine_skip_inliers_validation():
    typ, meta = field_meta(Config)['localizer.refine_skip_inliers']
    assert typ is int and (meta['min'], meta['max']) == (0, 100000)
    assert build_config().localizer.refine_skip_inliers == 0        # default: always refine, as before
    for bad, why in ((-5, 'below the minimum 0'), (100001, 'above the maximum 100000'), (2.5, 'expected int')):
        with pytest.raises(ConfigError, match=f"'localizer.refine_skip_inliers'.*{why}"):
            build_config({'localizer': {'refine_skip_inliers': bad}})
