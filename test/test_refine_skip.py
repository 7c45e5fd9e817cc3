"""``localizer.refine_skip_inliers`` (core/localizer.py ``_refine``) on the rendered scene of
localizer_scene.py: the refine matcher runs only when the best candidate has fewer PnP inliers than
the leaf says; and the leaf's validation."""
from __future__ import annotations

import pytest
from localizer_scene import BASE, RecordingMatcher, Scene, VIEWS, check_fix, prior_for, shared_scene

from anyvisloc_ros.config import PRESETS, Config, ConfigError, build_config, coerce, field_meta
from anyvisloc_ros.core.localizer import Localizer


@pytest.fixture(scope='module')
def scene(tmp_path_factory) -> Scene:
    return shared_scene(tmp_path_factory)


def _localize(scene: Scene, refine_skip_inliers: int):
    x, y, agl, tilt, yaw = VIEWS[2]
    pose = scene.pose((x, y), agl, tilt, yaw)
    cfg = build_config({'localizer': {**BASE, 'strategy': 'topn', 'top_n': 3, 'search_radius_m': 150.0,
                                      'refine_top': 2, 'refine_skip_inliers': refine_skip_inliers}}).localizer
    refine = RecordingMatcher('ratio')
    loc = Localizer(scene.refmap, scene.gallery, scene.descriptor, scene.extractor, scene.matcher, cfg,
                    refine_matcher=refine)
    res = loc.localize(scene.frame(pose), prior_for(pose, agl, sigma_m=15.0))
    check_fix(res, pose, f"refine_skip_inliers={refine_skip_inliers}")
    return res, refine


def test_refine_runs_only_below_refine_skip_inliers(scene):
    res, refine = _localize(scene, 0)
    best = max(c.primary_inliers for c in res.candidates)      # the primary matcher's best, before the refine
    assert best > 0 and len(res.candidates) >= 2
    assert [len(b) for _, b in refine.calls] == [len(scene.gallery.tile_features(c.tile_id))
                                                 for c in sorted(res.candidates, key=lambda c: -c.primary_inliers)[:2]]
    _, refine = _localize(scene, best)                          # the winner has exactly that many: no refine
    assert refine.calls == []
    res_more, refine = _localize(scene, best + 1)
    assert len(refine.calls) == 2
    assert [c.n_inliers for c in res_more.candidates] == [c.n_inliers for c in res.candidates]


def test_refine_skip_inliers_validation():
    typ, meta = field_meta(Config)['localizer.refine_skip_inliers']
    assert typ is int and (meta['min'], meta['max']) == (0, 100000)
    assert build_config().localizer.refine_skip_inliers == 0        # default: always refine, as before
    # accurate refines MNN's winner on every frame (docs/benchmarks.md, The accurate preset under 600 ms)
    acc = build_config(preset='accurate').localizer
    assert (acc.refine_skip_inliers, acc.refine_top, acc.refine_matcher) == (0, 1, 'lighterglue')
    assert 'refine_skip_inliers' not in PRESETS['accurate']['localizer']
    assert coerce('300', typ, 'localizer.refine_skip_inliers', meta) == 300
    for bad, why in ((-5, 'below the minimum 0'), (100001, 'above the maximum 100000'), (2.5, 'expected int'),
                     ('many', 'expected int')):
        with pytest.raises(ConfigError, match=f"'localizer.refine_skip_inliers'.*{why}"):
            build_config({'localizer': {'refine_skip_inliers': bad}})
