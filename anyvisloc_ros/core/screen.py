"""Candidate screening and correspondences (docs/design.md, Shortlist screen).

A 2D similarity between the rectified view and a tile is cheap (RANSAC, about 1 ms) and tells
a hopeless tile from a promising one.  It re-orders the retrieval shortlist
(:func:`shortlist_scores`), keeps PnP off candidates whose matches agree on nothing, and, for
the others, turns matches into 2D-3D correspondences against the DSM (:func:`correspondences`).
"""
from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import cv2
import numpy as np

from anyvisloc_ros.config import LocalizerConfig
from anyvisloc_ros.core.gates import same_place
from anyvisloc_ros.core.features import Features, Matches, mutual_nearest_batch
from anyvisloc_ros.core.gallery import Gallery
from anyvisloc_ros.core.rectify import QueryView
from anyvisloc_ros.core.refmap import RasterGrid, ReferenceMap


@dataclass(frozen=True)
class Correspondences:
    """A query view matched to one map image: raw-pixel points ``uv`` (N, 2) and their map points
    ``xyz`` (N, 3); ``n_matches`` the distinct point pairs matched, before the 2D check and the DSM
    lookup; ``n_agree`` the matches agreeing on one 2D similarity (-1: not checked)."""

    uv: np.ndarray
    xyz: np.ndarray
    n_matches: int
    n_agree: int = -1


def checks_2d(cfg: LocalizerConfig) -> bool:
    """The 2D check needs a rectified (north-up, GSD-matched) view."""
    return cfg.geometry == 'rectify' and cfg.verify_2d


def agreement_2d(q_xy: np.ndarray, t_xy: np.ndarray, tile_px: int) -> int:
    """Matches agreeing on one 2D similarity between the rectified view and the tile.  PnP still
    gets every match of a candidate that passes, so rooftops displaced by parallax are not lost."""
    if len(q_xy) < 3:
        return 0
    _, inl = cv2.estimateAffinePartial2D(q_xy.astype(np.float32), t_xy.astype(np.float32), method=cv2.RANSAC,
                                         ransacReprojThreshold=max(3.0, 0.01 * tile_px), maxIters=500,
                                         confidence=0.99)
    return 0 if inl is None else int(inl.sum())


def min_agreement(cfg: LocalizerConfig) -> int:
    """Fewest 2D-agreeing matches for a candidate to get PnP.  Measured on the dev town: most
    wrong tiles reach 8-17 agreeing matches at 1 % of the tile width, right ones 29-480; half
    the inlier gate keeps a margin for parallax."""
    return max(6, cfg.gates.min_inliers // 2)


def screens(cfg: LocalizerConfig, uses_cached: bool, gallery: Gallery) -> bool:
    # The screen reads cached float descriptors: extracting tens of tiles per frame, or binary
    # (ORB) descriptors, are not what it is for.
    return (cfg.strategy == 'topn' and checks_2d(cfg) and uses_cached
            and gallery.local_desc.dtype != np.uint8)


def shortlist_scores(feats: Features, gallery: Gallery, tile_ids: np.ndarray, n_keypoints: int) -> np.ndarray:
    """Each tile's 2D agreement with the view on the strongest ``n_keypoints`` of both; the
    localizer re-orders the retrieval shortlist by it (ties keep the retrieval order).

    The ImageNet-trained global descriptor often ranks the right tile far down (80 dev views
    of Autzen: R@5 0.63, R@50 0.84, R@100 0.87); a north-up, GSD-matched rectified view lets a
    2D similarity on MNN matches of the strongest keypoints (about 0.5 ms a tile) find it
    there."""
    qf = feats.top(n_keypoints)
    # Slices of the cache's arrays, not Features: building and checking a hundred of those per
    # frame cost as much as the screen's matching (docs/design.md, Shortlist screen).
    tile_ids = np.asarray(tile_ids, dtype=np.int64)
    start = gallery.kp_offsets[tile_ids].astype(np.int64)
    stop = np.minimum(gallery.kp_offsets[tile_ids + 1].astype(np.int64), start + n_keypoints)
    pairs = mutual_nearest_batch(qf.descriptors, [gallery.local_desc[a:b] for a, b in zip(start, stop)])
    score = np.zeros(len(tile_ids), dtype=np.int64)
    for i, (t, a, (idx, _)) in enumerate(zip(tile_ids, start, pairs)):
        if len(idx) >= 3:
            px = gallery.levels[int(gallery.level_of[t])].tile_px
            score[i] = agreement_2d(qf.keypoints[idx[:, 0]], gallery.keypoints[a + idx[:, 1]], px)
    return score


def overshadowed(tile_id: int, agree: float, by: Iterable[tuple[int, float]], gallery: Gallery,
                 ratio: float) -> bool:
    """Whether tile ``tile_id`` (2D agreement ``agree``) is at the same place as one of ``by``
    (tile, agreement) that agrees clearly better, under ``ratio`` of its agreement: its PnP would
    give the same pose with fewer inliers, and it is no rival for the ambiguity gate.  The
    overlap rule, before matching (:func:`defer_same_place`) and before PnP (the localizer); on
    the dev views, at 0.8 the winner never changed (docs/design.md, Candidate choice)."""
    if ratio <= 0 or agree < 0:
        return False
    size = gallery.tile_size_m(tile_id)
    return any(agree < ratio * a and same_place(gallery.tile_distance_m(tile_id, t), size) for t, a in by)


def defer_same_place(rows: list[int], tile_ids: np.ndarray, agreement: np.ndarray, gallery: Gallery,
                     ratio: float) -> tuple[list[int], list[int]]:
    """``rows`` (shortlist positions, in screen order) split into those matched now and those
    deferred: tiles :func:`overshadowed`, on the screen's scores, by one kept now.  Such a tile
    would be matched (2048 keypoints against 2048) only for PnP to skip it."""
    now: list[int] = []
    later: list[int] = []
    for r in rows:
        kept = ((int(tile_ids[p]), agreement[p]) for p in now)
        (later if overshadowed(int(tile_ids[r]), agreement[r], kept, gallery, ratio) else now).append(r)
    return now, later


def worth_solving(n_agree: int, best_agree: int, ambiguity_ratio: float) -> bool:
    """RANSAC runs its full iterations on a wrong tile, so PnP is the costliest stage; a candidate
    whose 2D agreement is below half the ambiguity share of the best one's can neither win nor
    make the frame ambiguous (its agreement stands in as its score)."""
    return not (best_agree > 0 and 0 <= n_agree < 0.5 * ambiguity_ratio * best_agree)


def correspondences(m: Matches, feats: Features, view: QueryView, tile_feats: Features, grid: RasterGrid,
                    refmap: ReferenceMap, cfg: LocalizerConfig) -> Correspondences:
    """Lift the matches ``m`` of the view's features to a map image's onto the DSM.  With the 2D
    check on, a candidate below :func:`min_agreement` gets no correspondences."""
    none = (np.zeros((0, 2)), np.zeros((0, 3)))
    if len(m) == 0:
        return Correspondences(*none, n_matches=0)
    q_xy, t_xy = distinct_pairs(*m.points(feats, tile_feats))
    agree = agreement_2d(q_xy, t_xy, grid.shape[0]) if checks_2d(cfg) else -1
    if agree >= 0 and agree < min_agreement(cfg):
        return Correspondences(*none, n_matches=len(q_xy), n_agree=agree)
    XY = grid.pixel_to_map(t_xy.astype(np.float64))
    Z = refmap.dsm_height(XY)
    ok = np.isfinite(Z)
    uv = view.to_raw(q_xy[ok])
    return Correspondences(uv, np.concatenate([XY[ok], Z[ok, None]], axis=1), n_matches=len(q_xy),
                           n_agree=agree)


def distinct_pairs(q_xy: np.ndarray, t_xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Each matched point pair once, in first-seen order.

    SIFT gives one keypoint per dominant orientation, so a quarter to a third of its keypoints
    share a place with another (docs/design.md, Matching); two of them matched to the same tile
    point are one piece of evidence, and counted twice they would inflate every inlier count the
    gates compare.  Learned extractors place no two keypoints alike, so this keeps all their rows."""
    rows = np.concatenate([q_xy, t_xy], axis=1)
    _, first = np.unique(rows, axis=0, return_index=True)
    if len(first) == len(rows):
        return q_xy, t_xy
    keep = np.sort(first)
    return q_xy[keep], t_xy[keep]


def merged(corr: Correspondences, uv: np.ndarray, xyz: np.ndarray) -> Correspondences:
    """The point pairs (``uv``, ``xyz``) a candidate's pose rests on, and those of ``corr`` that are
    not among them.  Every pair of the first stays, repeats included (none come from
    :func:`correspondences`, which keeps each pair once), so the solve sees a superset of the
    candidate's inliers; rows in lexicographic order, so the same pairs give the same RANSAC
    whichever side they came from."""
    base = np.concatenate([uv, xyz], axis=1)
    new = np.concatenate([corr.uv, corr.xyz], axis=1)
    known = {r.tobytes() for r in base}
    both = np.concatenate([base, new[[r.tobytes() not in known for r in new]]])
    both = both[np.lexsort(both.T[::-1])]
    return Correspondences(both[:, :2], both[:, 2:], n_matches=len(both), n_agree=corr.n_agree)
