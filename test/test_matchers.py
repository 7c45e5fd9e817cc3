"""The numpy matchers and the mutual-nearest helpers they share (core/features/matchers.py):
MNN, the batched MNN over many blocks, the ratio test, and the refusal of foreign features."""
from __future__ import annotations

import numpy as np
import pytest
from helpers import descriptor_features as _feats

from anyvisloc_ros.core import features as F
from anyvisloc_ros.core.features import FeatureConfig, Features, create_matcher


# --------------------------------------------------------------------------------------------
# matchers on hand-made descriptors




def test_mnn_recovers_a_permutation_and_drops_non_mutual():
    rng = np.random.default_rng(1)
    d = rng.normal(size=(50, 64)).astype(np.float32)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    perm = rng.permutation(50)
    noisy = d[perm] + rng.normal(scale=0.05, size=d.shape).astype(np.float32)
    noisy /= np.linalg.norm(noisy, axis=1, keepdims=True)
    m = create_matcher('mnn').match(_feats(d), _feats(noisy))
    assert len(m) == 50
    # b[j] = a[perm[j]]  ->  a index perm[j] matches b index j
    assert np.array_equal(perm[m.idx[:, 1]], m.idx[:, 0])
    assert np.all(m.scores > 0.9)

    # a0 and a1 both prefer b0; only the mutual pair (a0, b0) survives, a1 gets nothing
    A = np.array([[1, 0, 0], [0.8, 0.6, 0], [0, 0, 1]], np.float32)
    B = np.array([[1, 0, 0], [0, 0, 1]], np.float32)
    m = create_matcher('mnn').match(_feats(A), _feats(B))
    assert sorted(map(tuple, m.idx.tolist())) == [(0, 0), (2, 1)]
    strict = create_matcher('mnn', FeatureConfig(min_similarity=0.99)).match(
        _feats(A), _feats(np.array([[1, 0, 0], [0, 0.2, 0.98]], np.float32)))
    assert strict.idx.tolist() == [[0, 0]]


@pytest.mark.parametrize('shape', [(1, 4), (6, 3), (300, 100), (2048, 2048)])
def test_column_max_rule_gives_the_two_way_arg_max_pairs(shape):
    """Without a transposed copy, mutual pairs come from the column maxima (the LightGlue
    matchers' path): the same pairs and scores as the two-way arg-max, on a strided view of a
    log-assignment with dustbins, and on a tie the first row of the column wins, as with arg-max."""
    rng = np.random.default_rng(shape[0])
    la = rng.standard_normal((shape[0] + 1, shape[1] + 1)).astype(np.float32)
    inner = la[:-1, :-1]
    idx, s = F.mutual_nearest(inner)
    want, want_s = F.mutual_nearest(inner, sim_t=np.ascontiguousarray(inner.T))
    assert len(idx) > 0
    np.testing.assert_array_equal(idx, want)
    np.testing.assert_array_equal(s, want_s)
    tie = np.array([[1, 0], [1, 0], [0, 1]], np.float32)
    assert F.mutual_nearest(tie)[0].tolist() == F.mutual_nearest(tie, sim_t=np.ascontiguousarray(tie.T))[0].tolist() \
        == [[0, 0], [2, 1]]


def test_batched_mnn_equals_mutual_nearest_on_each_block():
    rng = np.random.default_rng(3)
    q = rng.normal(size=(300, 64)).astype(np.float32)
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    blocks = []
    for n in (512, 37, 0, 300):
        b = rng.normal(size=(n, 64)).astype(np.float32)
        if n >= 300:   # plant true pairs among the noise
            b[:150] = q[:150] + 0.05 * rng.normal(size=(150, 64))
        b /= np.maximum(np.linalg.norm(b, axis=1, keepdims=True), 1e-9)
        blocks.append(b.astype(np.float16))
    got = F.mutual_nearest_batch(q, blocks)
    for b, (idx, s) in zip(blocks, got):
        b32 = b.astype(np.float32)
        want, want_s = F.mutual_nearest(q @ b32.T)     # the plain mutual rule on one block
        assert np.array_equal(idx, want)
        np.testing.assert_allclose(s, want_s, rtol=1e-5)
    assert len(got[0][0]) >= 150 and len(got[3][0]) >= 150 and len(got[2][0]) == 0
    assert np.array_equal(got[3][0][:150], np.stack([np.arange(150)] * 2, axis=1))
    # chunked (a bound of one block's rows per product) gives the same pairs
    for (a, _), (b, _) in zip(F.mutual_nearest_batch(q, blocks, max_cells=300 * 300), got):
        assert np.array_equal(a, b)
    assert F.mutual_nearest_batch(q[:0], blocks)[0][0].shape == (0, 2)
    # the matcher's batched call is the same as one call per block
    m = F.MnnMatcher()
    fq = Features(np.zeros((300, 2)), np.zeros(300), q, (64, 64), 'x')
    fbs = [Features(np.zeros((len(b), 2)), np.zeros(len(b)), b, (64, 64), 'x') for b in blocks]
    for many, fb in zip(m.match_many(fq, fbs), fbs):
        assert np.array_equal(many.idx, m.match(fq, fb).idx)


def test_batched_mnn_ties_keep_the_first_block_keypoint():
    q = np.eye(4, dtype=np.float32)
    b = np.array([[0, 1, 0, 0], [1, 0, 0, 0], [1, 0, 0, 0], [0, 0, 0, 1]], dtype=np.float32)
    (idx, s), = F.mutual_nearest_batch(q, [b])
    want, _ = F.mutual_nearest(q @ b.T)
    assert idx.tolist() == want.tolist() == [[0, 1], [1, 0], [3, 3]]
    # min_similarity drops the weak pairs
    (idx, _), = F.mutual_nearest_batch(q, [0.5 * b], min_similarity=0.6)
    assert len(idx) == 0


def test_mnn_is_fast_enough_shape_wise_on_4k():
    # 4096 x 4096: a matrix product and two arg-max passes; checks shape handling, not time
    rng = np.random.default_rng(2)
    d = rng.normal(size=(4096, 64)).astype(np.float32)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    m = create_matcher('mnn').match(_feats(d), _feats(d[::-1].copy()))
    assert len(m) == 4096 and np.array_equal(m.idx[:, 1], 4095 - m.idx[:, 0])


def test_ratio_test_rejects_ambiguous_descriptors():
    A = np.array([[1, 0, 0], [0, 1, 0]], np.float32)
    # b0 == a0 exactly; b1 and b2 are equally close to a1 -> a1 is ambiguous and rejected
    B = np.array([[1, 0, 0], [0, 0.95, 0.312], [0, 0.95, -0.312]], np.float32)
    B /= np.linalg.norm(B, axis=1, keepdims=True)
    m = create_matcher('ratio').match(_feats(A, 'sift'), _feats(B, 'sift'))
    assert m.idx.tolist() == [[0, 0]]
    loose = create_matcher('ratio', FeatureConfig(ratio=1.0)).match(_feats(A, 'sift'), _feats(B, 'sift'))
    assert len(loose) == 2


def test_matchers_refuse_foreign_features():
    rng = np.random.default_rng(0)
    x = _feats(rng.normal(size=(5, 64)).astype(np.float32), 'xfeat')
    s = _feats(rng.normal(size=(5, 128)).astype(np.float32), 'sift')
    with pytest.raises(ValueError, match="'xfeat' features against 'sift'"):
        create_matcher('mnn').match(x, s)
    orb = _feats(rng.integers(0, 255, (5, 32), dtype=np.uint8), 'orb')
    with pytest.raises(ValueError, match='binary'):
        create_matcher('hamming').match(x, x)
    with pytest.raises(ValueError, match='float'):
        create_matcher('mnn').match(orb, orb)
