"""Candidate screening and correspondences (core/screen.py): the 2D agreement count, who gets
PnP, and matches lifted onto the DSM, on hand-made features with a known 2D similarity."""
from __future__ import annotations

import numpy as np
import pytest

from anyvisloc_ros.config import GateConfig, LocalizerConfig
from anyvisloc_ros.core import screen
from anyvisloc_ros.core.camera import Camera
from anyvisloc_ros.core.features import Features, MnnMatcher
from anyvisloc_ros.core.rectify import QueryView
from anyvisloc_ros.core.refmap import RasterGrid, ReferenceMap

TILE_PX = 200
GRID = RasterGrid(shape=(TILE_PX, TILE_PX), res=(0.5, 0.5), origin=(20.0, -20.0))


def similarity(xy: np.ndarray, deg=25.0, scale=1.2, shift=(30.0, -10.0)) -> np.ndarray:
    a = np.radians(deg)
    R = scale * np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    return xy @ R.T + np.asarray(shift)


def pair(n_true: int, n_false: int, rng):
    """Query points, tile points: the first ``n_true`` related by one similarity, the rest random."""
    q = rng.uniform(20.0, 120.0, (n_true + n_false, 2))
    t = np.concatenate([similarity(q[:n_true]), rng.uniform(0.0, TILE_PX - 1.0, (n_false, 2))])
    return q, t


def test_agreement_counts_the_matches_of_one_similarity():
    q, t = pair(60, 40, np.random.default_rng(1))
    assert 58 <= screen.agreement_2d(q, t, TILE_PX) <= 62
    assert screen.agreement_2d(q[:2], t[:2], TILE_PX) == 0      # too few for a similarity
    q, t = pair(0, 100, np.random.default_rng(2))
    assert screen.agreement_2d(q, t, TILE_PX) < 10


def test_min_agreement_is_half_the_inlier_gate_but_at_least_six():
    assert screen.min_agreement(LocalizerConfig()) == 17
    assert screen.min_agreement(LocalizerConfig(gates=GateConfig(min_inliers=8))) == 6


@pytest.mark.parametrize('n_agree, best, solve', [
    (24, 100, False), (25, 100, True),    # half of the 0.5 ambiguity share of the best's 100
    (-1, 100, True),                      # not checked
    (0, 0, True),                         # nobody agreed on anything: PnP decides
])
def test_worth_solving(n_agree, best, solve):
    assert screen.worth_solving(n_agree, best, 0.5) is solve


def test_checks_2d_needs_a_rectified_view():
    assert screen.checks_2d(LocalizerConfig()) is True
    assert screen.checks_2d(LocalizerConfig(geometry='baseline')) is False
    assert screen.checks_2d(LocalizerConfig(verify_2d=False)) is False


def _features(xy: np.ndarray, desc: np.ndarray) -> Features:
    return Features(xy.astype(np.float32), np.ones(len(xy), np.float32), desc, (TILE_PX, TILE_PX), 'xfeat')


@pytest.fixture(scope='module')
def setting():
    rng = np.random.default_rng(7)
    q, t = pair(60, 0, rng)
    desc = rng.normal(size=(60, 64)).astype(np.float32)
    desc /= np.linalg.norm(desc, axis=1, keepdims=True)
    dsm = np.full((200, 200), 30.0, np.float32)
    dsm[:, 60:] = np.nan                  # no heights east of x = 60 m
    refmap = ReferenceMap.from_arrays(np.full((400, 400, 3), 90, np.uint8), dsm, 0.5, 1.0)
    offset = np.array([10.0, 20.0])
    view = QueryView(image=np.zeros((TILE_PX, TILE_PX, 3), np.uint8), mask=np.ones((TILE_PX, TILE_PX), bool),
                     gsd=0.5, origin_xy=np.zeros(2), kind='baseline', camera=Camera.from_fov(640, 480, 60.0),
                     R_wc=None, height=100.0, affine=np.array([[1.0, 0.0, offset[0]], [0.0, 1.0, offset[1]]]))
    return q, t, desc, refmap, view, offset


def test_correspondences_lift_the_matches_onto_the_dsm(setting):
    q, t, desc, refmap, view, offset = setting
    fq, ft = _features(q, desc), _features(t, desc)
    c = screen.correspondences(MnnMatcher().match(fq, ft), fq, view, ft, GRID, refmap,
                               LocalizerConfig())
    assert c.n_matches == 60 and c.n_agree >= 58
    XY = GRID.pixel_to_map(t)
    on_dsm = np.isfinite(refmap.dsm_height(XY))
    assert 10 < on_dsm.sum() < 60 and len(c.uv) == len(c.xyz) <= 60
    np.testing.assert_allclose(np.sort(c.uv[:, 0]), np.sort(q[on_dsm, 0] + offset[0]), atol=1e-4)
    assert np.all(c.xyz[:, 0] <= 60.0) and np.allclose(c.xyz[:, 2], 30.0)
    # each map point is the tile point of its query point
    order = np.argsort(c.uv[:, 0])
    ref = np.argsort(q[on_dsm, 0] + offset[0])
    np.testing.assert_allclose(c.xyz[order, :2], XY[on_dsm][ref], atol=1e-4)


def test_correspondences_of_a_disagreeing_tile_are_empty(setting):
    q, _, desc, refmap, view, _ = setting
    t = np.random.default_rng(8).uniform(0.0, TILE_PX - 1.0, (60, 2))
    feats, tile = _features(q, desc), _features(t, desc)
    c = screen.correspondences(MnnMatcher().match(feats, tile), feats, view, tile, GRID, refmap, LocalizerConfig())
    assert c.n_matches == 60 and 0 <= c.n_agree < 17 and len(c.uv) == 0 and c.xyz.shape == (0, 3)
    # without the 2D check every match with a height goes to PnP
    c = screen.correspondences(MnnMatcher().match(feats, tile), feats, view, tile, GRID, refmap,
                               LocalizerConfig(verify_2d=False))
    assert c.n_agree == -1 and len(c.uv) == int(np.isfinite(refmap.dsm_height(GRID.pixel_to_map(t))).sum()) > 0


def _line_gallery():
    """Five 40 m tiles of one level along x: 0, 10, 20, 100 and 300 m."""
    from anyvisloc_ros.core.gallery import Gallery, GalleryKey, TileLevel
    centres = np.array([[0.0, 0.0], [10.0, 0.0], [20.0, 0.0], [100.0, 0.0], [300.0, 0.0]])
    return Gallery(levels=[TileLevel(0, 40.0, 64, 20.0)], centres=centres, heights=np.zeros(5),
                   level_of=np.zeros(5, np.int64), descriptors=np.eye(5, dtype=np.float32),
                   key=GalleryKey(version=5, map_hash='ab' * 32, descriptor_id='d', extractor_id='',
                                  tiling='0123456789abcdef'))


def test_defer_same_place_keeps_one_per_place_unless_close_in_agreement():
    g = _line_gallery()
    ranked = np.array([2, 0, 1, 3, 4])            # shortlist position -> tile id
    agree = np.array([100, 90, 50, 95, 10])       # per shortlist position
    # tile 0 (90) and tile 1 (50) are within 40 m of tile 2 (100): 0 is kept at 0.8, 1 is deferred
    assert screen.defer_same_place([0, 3, 1, 2, 4], ranked, agree, g, 0.8) == ([0, 3, 1, 4], [2])
    # at ratio 1 tile 0 is deferred as well; tiles 3 and 4 are other places and always kept
    assert screen.defer_same_place([0, 3, 1, 2, 4], ranked, agree, g, 1.0) == ([0, 3, 4], [1, 2])
    # off: every row now, in the given order
    assert screen.defer_same_place([0, 3, 1, 2, 4], ranked, agree, g, 0.0) == ([0, 3, 1, 2, 4], [])
    # a deferred tile does not defer others: only those kept now count
    assert screen.defer_same_place([0, 2, 1], ranked, np.array([100, 60, 70, 0, 0]), g, 0.8) == ([0], [2, 1])


def test_each_matched_point_pair_counts_once():
    """OpenCV SIFT puts one keypoint per dominant orientation, so a place can match the same tile
    point twice; the correspondences, and the match count the gates read, hold each pair once."""
    from anyvisloc_ros.core.features import FeatureConfig, create_extractor, create_matcher
    from anyvisloc_ros.tools.bench.benchkit import procedural_texture
    texture = procedural_texture(TILE_PX + 40, TILE_PX + 40, seed=3)
    sift = create_extractor('sift', FeatureConfig(max_size=None, top_k=4096))
    fq, ft = sift.extract(texture[:TILE_PX, :TILE_PX]), sift.extract(texture[17:TILE_PX + 17, 23:TILE_PX + 23])
    m = create_matcher('ratio', FeatureConfig()).match(fq, ft)
    raw = np.concatenate(m.points(fq, ft), axis=1)
    distinct = np.unique(raw, axis=0)
    assert len(distinct) < len(raw)                   # the repeats this guards against are real
    refmap = ReferenceMap.from_arrays(np.full((400, 400, 3), 90, np.uint8), np.full((200, 200), 30.0, np.float32),
                                      0.5, 1.0)
    view = QueryView(image=np.zeros((TILE_PX, TILE_PX, 3), np.uint8), mask=np.ones((TILE_PX, TILE_PX), bool),
                     gsd=0.5, origin_xy=np.zeros(2), kind='baseline', camera=Camera.from_fov(640, 480, 60.0),
                     R_wc=None, height=100.0, affine=np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]))
    c = screen.correspondences(m, fq, view, ft, GRID, refmap, LocalizerConfig(verify_2d=False))
    rows = np.concatenate([c.uv, c.xyz], axis=1)
    assert c.n_matches == len(distinct) == len(rows) == len(np.unique(rows, axis=0))
    # in first-seen order, so a learned extractor's rows (never repeated) are untouched
    q_xy, t_xy = screen.distinct_pairs(*m.points(fq, ft))
    first = sorted(np.unique(raw, axis=0, return_index=True)[1])
    np.testing.assert_array_equal(np.concatenate([q_xy, t_xy], axis=1), raw[first])
    fx = _features(*_unique_pair())
    assert screen.distinct_pairs(fx.keypoints, fx.keypoints)[0] is fx.keypoints


def _unique_pair():
    rng = np.random.default_rng(9)
    return rng.uniform(0, TILE_PX, (50, 2)), rng.normal(size=(50, 64)).astype(np.float32)
