"""The seed paper's metrics (docs/design.md, Metrics), exactly as defined there.

* A@T over **all** attempted queries: a failed query counts as a miss (error = inf).
* Recall@K: the gallery tile whose centre is nearest the true view centre is in the top K.
* PDM@K: rank-weighted sigmoid of the distance relative to the tile width (lambda=6, alpha=0.9).
* SDM@K: rank-weighted exp(-s * d), DenseUAV's definition (s = 5e-3 per metre).
"""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

DEFAULT_THRESHOLDS_M = (1.0, 3.0, 5.0, 10.0, 20.0)
PDM_LAMBDA = 6.0
PDM_ALPHA = 0.9
SDM_SCALE = 5e-3


def horizontal_error(pred_xy, true_xy) -> np.ndarray:
    """Euclidean error in the horizontal plane; NaN predictions (failures) give inf."""
    p = np.asarray(pred_xy, dtype=np.float64).reshape(-1, 2)
    t = np.asarray(true_xy, dtype=np.float64).reshape(-1, 2)
    e = np.linalg.norm(p - t, axis=1)
    return np.where(np.isfinite(e), e, np.inf)


def accuracy_at(errors, thresholds: Sequence[float] = DEFAULT_THRESHOLDS_M) -> dict[float, float]:
    """A@T = N(e <= T) / N, N = every attempted query (inf/NaN = failed = miss)."""
    e = np.asarray(errors, dtype=np.float64).ravel()
    if e.size == 0:
        return {float(t): float('nan') for t in thresholds}
    e = np.where(np.isnan(e), np.inf, e)
    return {float(t): float(np.mean(e <= t)) for t in thresholds}


def _rank_weights(k: int) -> np.ndarray:
    return np.arange(k, 0, -1, dtype=np.float64)  # K - i + 1 for i = 1..K


def pdm_at_k(distances_m, tile_widths_m, k: int, lam: float = PDM_LAMBDA, alpha: float = PDM_ALPHA) -> float:
    """PDM@K for one query.

    ``distances_m[i]``: distance from the i-th retrieved tile centre to the true view centre;
    ``tile_widths_m[i]``: that tile's width in metres (w_i * r).  Fewer than K retrieved tiles
    count as s = 0 in the missing ranks.
    """
    d = np.asarray(distances_m, dtype=np.float64).ravel()[:k]
    w = np.asarray(tile_widths_m, dtype=np.float64).ravel()[:k]
    if d.shape != w.shape:
        raise ValueError("distances and tile widths must have the same length")
    if np.any(w <= 0):
        raise ValueError("tile widths must be positive")
    s = np.zeros(k)
    s[:d.size] = 1.0 / (1.0 + np.exp(lam * (d / w - alpha)))
    wts = _rank_weights(k)
    return float(np.sum(wts * s) / np.sum(wts))


def sdm_at_k(distances_m, k: int, scale: float = SDM_SCALE) -> float:
    d = np.asarray(distances_m, dtype=np.float64).ravel()[:k]
    s = np.zeros(k)
    s[:d.size] = np.exp(-scale * d)
    wts = _rank_weights(k)
    return float(np.sum(wts * s) / np.sum(wts))


def recall_at_k(retrieved_ids, nearest_id: int, k: int) -> bool:
    """True when the tile nearest the true view centre is among the first K retrieved."""
    return int(nearest_id) in [int(i) for i in list(retrieved_ids)[:k]]


@dataclass(frozen=True)
class RetrievalScore:
    """Per-query retrieval metrics for K = 1, 3, 5."""

    recall: dict[int, bool]
    pdm: dict[int, float]
    sdm: dict[int, float]
    nearest_rank: int = -1     # where the nearest tile is in the ranked list (-1: not in it)


def score_retrieval(retrieved_ids, tile_centres_xy, tile_widths_m, true_centre_xy,
                    ks: Sequence[int] = (1, 3, 5), candidate_ids=None) -> RetrievalScore:
    """Score one query's ranked retrieval against the gallery.

    ``candidate_ids`` restricts which tiles may be "the nearest" (e.g. the scale level the query
    was searched at); by default every gallery tile.
    """
    centres = np.asarray(tile_centres_xy, dtype=np.float64).reshape(-1, 2)
    widths = np.asarray(tile_widths_m, dtype=np.float64).ravel()
    truth = np.asarray(true_centre_xy, dtype=np.float64).reshape(2)
    pool = np.arange(len(centres)) if candidate_ids is None else np.asarray(candidate_ids, dtype=int)
    nearest = int(pool[np.argmin(np.linalg.norm(centres[pool] - truth, axis=1))])
    ids = np.asarray(retrieved_ids, dtype=int).ravel()
    d = np.linalg.norm(centres[ids] - truth, axis=1) if ids.size else np.zeros(0)
    w = widths[ids] if ids.size else np.zeros(0)
    hit = np.flatnonzero(ids == nearest)
    return RetrievalScore(
        recall={k: recall_at_k(ids, nearest, k) for k in ks},
        pdm={k: pdm_at_k(d, w, k) for k in ks},
        sdm={k: sdm_at_k(d, k) for k in ks},
        nearest_rank=int(hit[0]) if hit.size else -1,
    )
