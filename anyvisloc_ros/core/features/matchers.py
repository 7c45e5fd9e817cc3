"""Matchers on numpy/OpenCV: mutual nearest neighbour (``mnn``), Lowe's ratio test (``ratio``,
SIFT) and the Hamming cross-check (``hamming``, ORB); and the mutual-nearest helpers they share
with the ONNX LightGlue family and the localizer's shortlist screen."""
from __future__ import annotations

import threading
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
    Without it, a row's best is mutual when it reaches its column's maximum (a column-wise max
    is a fast row-by-row reduction, unlike the arg-max), the first such row per column; the
    pairs equal the arg-max rule's, exact float ties aside.
    """
    if sim.size == 0:
        return np.zeros((0, 2), np.int64), np.zeros(0, np.float32)
    nn01 = sim.argmax(axis=1)
    i = np.arange(sim.shape[0])
    s = sim[i, nn01]
    if sim_t is not None:
        mutual = sim_t.argmax(axis=1)[nn01] == i
    else:
        rows = np.flatnonzero(s >= sim.max(axis=0)[nn01])
        mutual = np.zeros(len(i), bool)
        mutual[rows[np.unique(nn01[rows], return_index=True)[1]]] = True
    if min_similarity is not None:
        mutual &= s > min_similarity
    return np.stack([i[mutual], nn01[mutual]], axis=1).astype(np.int64), s[mutual].astype(np.float32)


#: Bound on the similarity matrix of one :func:`mutual_nearest_batch` product (float32 cells):
#: 8 Mi cells = 32 MiB, e.g. 2048 query keypoints against two tiles of 2048.
MAX_SIMILARITY_CELLS = 1 << 23

_workspace = threading.local()


def _similarity_buffer(rows: int, cols: int) -> np.ndarray:
    """A reused (rows, cols) float32 buffer.  A fresh matrix of tens of MB is a fresh mmap, and its
    page faults cost more than the product itself (measured in docs/benchmarks.md, Profile of the
    fast preset); one buffer per thread, grown to the largest chunk, avoids them."""
    buf = getattr(_workspace, 'buf', None)
    if buf is None or buf.size < rows * cols:
        buf = _workspace.buf = np.empty(rows * cols, dtype=np.float32)
    return buf[:rows * cols].reshape(rows, cols)


def mutual_nearest_batch(q: np.ndarray, blocks: Sequence[np.ndarray], min_similarity: float | None = None,
                         max_cells: int = MAX_SIMILARITY_CELLS) -> list[tuple[np.ndarray, np.ndarray]]:
    """Mutual nearest neighbours of one float descriptor set (Nq, D) against each of ``blocks``.

    Returns one (idx (M, 2), similarities (M,)) per block, ordered by query index, the same pairs
    as :func:`mutual_nearest` on each block alone (exact float ties aside).  The blocks are stacked and one product
    ``blocks @ q.T`` serves them all: its rows are the block keypoints, so both arg-max
    directions are cheap (a row arg-max for the block side, a per-block column max for the query
    side) and no transposed copy is made.  Chunks of blocks keep the matrix within ``max_cells``.
    """
    q = np.ascontiguousarray(q, dtype=np.float32)
    out: list[tuple[np.ndarray, np.ndarray]] = []
    chunk: list[np.ndarray] = []
    longest = 0
    for b in blocks:
        if chunk and (len(chunk) + 1) * max(longest, len(b)) * len(q) > max_cells:
            out += _mnn_chunk(q, chunk, min_similarity)
            chunk, longest = [], 0
        chunk.append(b)
        longest = max(longest, len(b))
    return out + _mnn_chunk(q, chunk, min_similarity) if chunk else out


def _mnn_chunk(q: np.ndarray, blocks: list[np.ndarray], min_similarity: float | None):
    sizes = np.array([len(b) for b in blocks], dtype=np.int64)
    n = int(sizes.max(initial=0))
    if not len(q) or n == 0:
        return [(np.zeros((0, 2), np.int64), np.zeros(0, np.float32)) for _ in blocks]
    # Blocks padded to one length, so every step below is one vectorized pass over the chunk.
    T = np.zeros((len(blocks), n, q.shape[1]), dtype=np.float32)
    valid = np.arange(n)[None, :] < sizes[:, None]
    for k, b in enumerate(blocks):
        T[k, :len(b)] = b
    S = _similarity_buffer(len(blocks) * n, len(q))
    np.matmul(T.reshape(-1, q.shape[1]), q.T, out=S)
    S[~valid.ravel()] = -np.inf                          # a padding row is nobody's nearest
    nn = S.argmax(axis=1)                                # each block keypoint's nearest query keypoint
    s = np.take_along_axis(S, nn[:, None], axis=1)[:, 0]
    col_max = S.reshape(len(blocks), n, len(q)).max(axis=1)   # each query keypoint's best, per block
    block = np.repeat(np.arange(len(blocks)), n)
    # A block keypoint is its query keypoint's nearest when it reaches that column's maximum.
    ok = valid.ravel() & (s >= col_max[block, nn])
    if min_similarity is not None:
        ok &= s > min_similarity
    r = np.flatnonzero(ok)
    blk, i, j = block[r], nn[r], r - block[r] * n
    order = np.lexsort((j, i, blk))
    blk, i, j, sim = blk[order], i[order], j[order], s[r][order]
    first = np.ones(len(i), dtype=bool)
    first[1:] = (i[1:] != i[:-1]) | (blk[1:] != blk[:-1])     # a tie keeps the first, as an arg-max does
    blk, i, j, sim = blk[first], i[first], j[first], sim[first]
    cut = np.searchsorted(blk, np.arange(len(blocks) + 1))
    return [(np.stack([i[a:b], j[a:b]], axis=1).astype(np.int64), sim[a:b].astype(np.float32))
            for a, b in zip(cut[:-1], cut[1:])]


class MnnMatcher:
    """Mutual nearest neighbours by cosine similarity (one matrix product, arg-max both ways)."""

    name = 'mnn'

    def __init__(self, cfg: FeatureConfig | None = None):
        self.cfg = cfg or FeatureConfig()

    def match(self, a: Features, b: Features) -> Matches:
        return self.match_many(a, [b])[0]

    def match_many(self, a: Features, bs: Sequence[Features]) -> list[Matches]:
        """``match`` against each of ``bs`` in one batched product (the localizer's top-N)."""
        for b in bs:
            check_pair(self.name, a, b)
        thr = self.cfg.min_similarity if self.cfg.min_similarity > 0 else None
        pairs = mutual_nearest_batch(a.descriptors, [b.descriptors for b in bs], thr)
        return [Matches(idx, s) for idx, s in pairs]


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


def match_each(matcher, a: Features, bs: Sequence[Features]) -> list[Matches]:
    """``matcher.match(a, b)`` for each of ``bs``; batched where the matcher can (MNN)."""
    if isinstance(matcher, MnnMatcher):
        return matcher.match_many(a, bs)
    return [matcher.match(a, b) for b in bs]
