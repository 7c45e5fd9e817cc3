"""Matchers on numpy/OpenCV: mutual nearest neighbour (``mnn``), Lowe's ratio test (``ratio``,
SIFT) and the Hamming cross-check (``hamming``, ORB); and the mutual-nearest helpers they share
with the ONNX LightGlue family and the localizer's shortlist screen."""
from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np

from anyvisloc_ros.core.features.types import FeatureConfig, Features, Matches


def check_pair(matcher: str, a: Features, b: Features, kinds: tuple[str, ...] | None = None,
                binary: bool = False) -> None:
    if a.kind != b.kind:
        raise ValueError(f"{matcher}: cannot match '{a.kind}' features against '{b.kind}' features")
    if kinds is not None and a.kind not in kinds:
        raise ValueError(f"{matcher}: matches {', '.join(kinds)} features, got '{a.kind}'")
    if a.dim != b.dim:
        raise ValueError(f"{matcher}: descriptor sizes differ ({a.dim} vs {b.dim})")
    is_bin = a.descriptors.dtype == np.uint8
    if is_bin != binary:
        raise ValueError(f"{matcher}: needs {'binary (uint8)' if binary else 'float'} descriptors, "
                         f"'{a.kind}' has {a.descriptors.dtype}")


def mutual_nearest(sim: np.ndarray, min_similarity: float | None = None,
                   sim_t: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Mutual arg-max pairs of a similarity matrix (N0, N1): (idx (M, 2), their similarities).

    ``sim_t`` is the same matrix transposed and C-contiguous, if the caller has it: a column-wise
    arg-max over a row-major matrix is ~20x slower than a second matrix product plus a row-wise one.
    """
    if sim.size == 0:
        return np.zeros((0, 2), np.int64), np.zeros(0, np.float32)
    nn01 = sim.argmax(axis=1)
    nn10 = sim_t.argmax(axis=1) if sim_t is not None else sim.argmax(axis=0)
    i = np.arange(sim.shape[0])
    mutual = nn10[nn01] == i
    s = sim[i, nn01]
    if min_similarity is not None:
        mutual &= s > min_similarity
    return np.stack([i[mutual], nn01[mutual]], axis=1).astype(np.int64), s[mutual].astype(np.float32)


def mutual_nearest_batch(q: np.ndarray, blocks: Sequence[np.ndarray],
                         min_similarity: float | None = None, chunk: int = 64) -> list[np.ndarray]:
    """Mutual nearest neighbours of one float descriptor set (Nq, D) against each of ``blocks``.

    One matrix product covers ``chunk`` blocks at once (the blocks are zero-padded to one length;
    a padding column has similarity 0 and is dropped if it wins), which is several times faster
    than a product pair per block when screening many gallery tiles; the chunks bound the
    similarity matrix (16 MB for 256 x 64 x 256).  Returns one (M, 2) index array per block.
    """
    if len(blocks) > chunk:
        return [m for i in range(0, len(blocks), chunk)
                for m in mutual_nearest_batch(q, blocks[i:i + chunk], min_similarity, chunk)]
    q = np.ascontiguousarray(q, dtype=np.float32)
    n = max((len(b) for b in blocks), default=0)
    if not len(q) or n == 0:
        return [np.zeros((0, 2), np.int64) for _ in blocks]
    t = np.zeros((len(blocks), n, q.shape[1]), dtype=np.float32)
    valid = np.zeros((len(blocks), n), dtype=bool)
    for i, b in enumerate(blocks):
        t[i, :len(b)] = b
        valid[i, :len(b)] = True
    sim = q @ t.reshape(-1, q.shape[1]).T                        # (Nq, B * n)
    nn_t = sim.argmax(axis=0).reshape(len(blocks), n)            # (B, n)
    sim = sim.reshape(len(q), len(blocks), n)
    nn_q = sim.argmax(axis=2)                                    # (Nq, B)
    iq = np.arange(len(q))
    out = []
    for i in range(len(blocks)):
        j = nn_q[:, i]
        keep = valid[i, j] & (nn_t[i, j] == iq)
        if min_similarity is not None:
            keep &= sim[iq, i, j] > min_similarity
        out.append(np.stack([iq[keep], j[keep]], axis=1).astype(np.int64))
    return out


class MnnMatcher:
    """Mutual nearest neighbours by cosine similarity (one matrix product, arg-max both ways)."""

    name = 'mnn'

    def __init__(self, cfg: FeatureConfig | None = None):
        self.cfg = cfg or FeatureConfig()

    def match(self, a: Features, b: Features) -> Matches:
        check_pair(self.name, a, b)
        if not len(a) or not len(b):
            return Matches.empty()
        sim = a.descriptors @ b.descriptors.T
        sim_t = b.descriptors @ a.descriptors.T
        idx, s = mutual_nearest(sim, self.cfg.min_similarity if self.cfg.min_similarity > 0 else None, sim_t)
        return Matches(idx, s)


def _two_nearest(sim: np.ndarray, axis: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Best index, best and second-best similarity along ``axis``."""
    if sim.shape[axis] < 2:
        best = sim.argmax(axis=axis)
        s1 = np.take_along_axis(sim, np.expand_dims(best, axis), axis).squeeze(axis)
        return best, s1, np.full_like(s1, -np.inf)
    part = np.argpartition(-sim, 1, axis=axis)
    top2 = np.take(part, [0, 1], axis=axis)
    v = np.take_along_axis(sim, top2, axis)
    first = np.take(v, 0, axis=axis) >= np.take(v, 1, axis=axis)
    best = np.where(first, np.take(top2, 0, axis=axis), np.take(top2, 1, axis=axis))
    s1 = np.maximum(np.take(v, 0, axis=axis), np.take(v, 1, axis=axis))
    s2 = np.minimum(np.take(v, 0, axis=axis), np.take(v, 1, axis=axis))
    return best, s1, s2


class RatioMatcher:
    """Lowe's ratio test (distance ratio, default 0.8) plus a mutual check, for SIFT/RootSIFT.

    With unit descriptors the Euclidean distance is sqrt(2 - 2 cos), so one matrix product serves.
    """

    name = 'ratio'

    def __init__(self, cfg: FeatureConfig | None = None):
        self.cfg = cfg or FeatureConfig()

    def match(self, a: Features, b: Features) -> Matches:
        check_pair(self.name, a, b)
        if not len(a) or not len(b):
            return Matches.empty()
        sim = a.descriptors @ b.descriptors.T
        best, s1, s2 = _two_nearest(sim, axis=1)
        d1 = np.sqrt(np.maximum(2.0 - 2.0 * s1, 0.0))
        d2 = np.sqrt(np.maximum(2.0 - 2.0 * s2, 0.0))
        ok = d1 < self.cfg.ratio * d2 if self.cfg.ratio < 1.0 else np.ones(len(best), bool)
        back = sim.argmax(axis=0)
        i = np.arange(len(best))
        ok &= back[best] == i
        return Matches(np.stack([i[ok], best[ok]], axis=1), s1[ok])


class HammingMatcher:
    """Binary descriptors (ORB): Hamming nearest neighbours, mutual check and ratio test."""

    name = 'hamming'

    def __init__(self, cfg: FeatureConfig | None = None):
        self.cfg = cfg or FeatureConfig()
        self._bf = cv2.BFMatcher(cv2.NORM_HAMMING)

    def match(self, a: Features, b: Features) -> Matches:
        check_pair(self.name, a, b, binary=True)
        if len(a) < 2 or len(b) < 2:
            return Matches.empty()
        fwd = self._bf.knnMatch(a.descriptors, b.descriptors, k=2)
        bwd = self._bf.match(b.descriptors, a.descriptors)
        back = np.full(len(b), -1, np.int64)
        for m in bwd:
            back[m.queryIdx] = m.trainIdx
        pairs, scores = [], []
        nbits = 8.0 * a.dim
        for m in fwd:
            if len(m) < 2:
                continue
            m1, m2 = m
            if m1.distance >= self.cfg.ratio * m2.distance and self.cfg.ratio < 1.0:
                continue
            if back[m1.trainIdx] != m1.queryIdx:
                continue
            pairs.append((m1.queryIdx, m1.trainIdx))
            scores.append(1.0 - m1.distance / nbits)
        if not pairs:
            return Matches.empty()
        return Matches(np.array(pairs), np.array(scores))
