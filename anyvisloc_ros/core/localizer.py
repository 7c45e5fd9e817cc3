"""``localize(frame, prior) -> Result``: rectify -> retrieve -> match -> DSM-PnP -> gated fix.

The stages are small functions so the evaluator can switch each one (DESIGN.md section 5):
query geometry (``rectify`` / ``baseline``), attitude prior (``yp`` / ``p`` / ``unknown``),
candidate strategy (``top1`` / ``topn`` / ``all`` / ``none``) and the PnP solver.  A fix is
only declared when every quality gate passes; every NO_FIX names its reason.
"""
from __future__ import annotations

import logging
import math
import time
from collections import OrderedDict
from dataclasses import dataclass, field
from enum import Enum

import cv2
import numpy as np

from anyvisloc_ros.config import LocalizerConfig
from anyvisloc_ros.core import pnp
from anyvisloc_ros.core.camera import Camera, Pose, angle_between_rotations_deg, attitude_to_R, R_to_attitude
from anyvisloc_ros.core.features import Extractor, Features, Matcher, mutual_nearest_batch, validate_image
from anyvisloc_ros.core.gallery import Gallery, read_tile
from anyvisloc_ros.core.rectify import (QueryGeometryError, QueryView, axis_ground_offset, baseline_query,
                                         footprint, rectify_query)
from anyvisloc_ros.core.refmap import RasterGrid, ReferenceMap
from anyvisloc_ros.core.retrieval import search

log = logging.getLogger(__name__)


class Status(str, Enum):
    FIX = 'FIX'
    NO_FIX = 'NO_FIX'


class Reason(str, Enum):
    """Why a frame gave no fix.  The values are what logs, CSVs and diagnostics show."""

    BAD_IMAGE = 'bad_image'
    BAD_PRIOR = 'bad_prior'
    NO_GROUND = 'no_ground_in_view'
    OFF_MAP = 'off_map'
    NO_CANDIDATES = 'no_candidates'
    FEW_MATCHES = 'few_matches'
    PNP_FAILED = 'pnp_failed'
    NO_CONSISTENT_CANDIDATE = 'no_consistent_candidate'
    FEW_INLIERS = 'few_inliers'
    LOW_INLIER_RATIO = 'low_inlier_ratio'
    HIGH_REPROJECTION = 'high_reprojection_error'
    ATTITUDE_MISMATCH = 'attitude_mismatch'
    ALTITUDE_MISMATCH = 'altitude_mismatch'
    JUMP = 'jump_from_last_fix'
    AMBIGUOUS = 'ambiguous'
    UNCERTAIN = 'uncertain'


@dataclass(frozen=True)
class Frame:
    image: np.ndarray          # RGB uint8 (H, W, 3)
    camera: Camera
    stamp: float = 0.0         # seconds


@dataclass(frozen=True)
class Prior:
    """What the drone's own sensors say.

    ``attitude`` is the body attitude in the map frame (R_wb, e.g. IMU orientation corrected for
    grid convergence); ``mount`` the body -> camera-optical rotation.  ``altitude`` is the
    height above ground (``altitude_ref='agl'``) or above the map datum (``'datum'``).
    """

    attitude: np.ndarray | None
    altitude: float
    altitude_ref: str = 'agl'
    mount: np.ndarray = field(default_factory=lambda: np.eye(3))
    position: np.ndarray | None = None       # map (x, y)
    position_cov: np.ndarray | None = None   # 2x2, m^2

    @property
    def camera_R(self) -> np.ndarray | None:
        return None if self.attitude is None else np.asarray(self.attitude) @ np.asarray(self.mount)

    def validate(self):
        if not math.isfinite(self.altitude):
            raise ValueError(f"altitude prior is not finite ({self.altitude!r})")
        if self.altitude_ref not in ('agl', 'datum'):
            raise ValueError(f"altitude_ref must be 'agl' or 'datum', got {self.altitude_ref!r}")
        for name, R in (('attitude', self.attitude), ('mount', self.mount)):
            if R is None:
                continue
            R = np.asarray(R, dtype=np.float64)
            if R.shape != (3, 3) or not np.all(np.isfinite(R)) or not np.allclose(R.T @ R, np.eye(3), atol=1e-3) \
                    or np.linalg.det(R) < 0:
                raise ValueError(f"{name} prior is not a finite proper rotation")
        if self.position is not None:
            p = np.asarray(self.position, dtype=np.float64)
            if p.shape != (2,) or not np.all(np.isfinite(p)):
                raise ValueError("position prior must be two finite numbers")
        if self.position_cov is not None:
            # It sizes the search region: NaN there would empty it and read as "off the map".
            P = np.asarray(self.position_cov, dtype=np.float64)
            if P.shape != (2, 2) or not np.all(np.isfinite(P)):
                raise ValueError(f"position prior covariance must be a finite 2x2 matrix (m^2), got shape {P.shape}")


@dataclass
class Candidate:
    tile_id: int
    rank: int                   # retrieval rank within its hypothesis (0 = best)
    similarity: float
    hypothesis: int             # index of the yaw hypothesis
    n_matches: int = 0
    n_inliers: int = 0
    reproj_rms: float = float('nan')
    pose: Pose | None = None
    solution: pnp.PnPSolution | None = field(default=None, repr=False)
    inlier_uv: np.ndarray | None = field(default=None, repr=False)
    inlier_xyz: np.ndarray | None = field(default=None, repr=False)
    n_agree: int = -1            # matches agreeing on a 2D similarity (-1: not checked)
    primary_inliers: int = 0     # PnP inliers with the primary matcher, before any refinement

    @property
    def floor_score(self) -> int:
        """Comparable evidence for the ambiguity gate, whether or not PnP ran."""
        return self.primary_inliers if self.pose is not None or self.n_agree < 0 else self.n_agree


@dataclass
class Result:
    status: Status
    reason: Reason | None
    detail: str = ''
    pose: Pose | None = None                 # camera pose in the map frame
    covariance: np.ndarray | None = None     # 6x6 (x, y, z, rx, ry, rz), map frame, calibrated
    n_inliers: int = 0
    n_matches: int = 0
    reproj_rms: float = float('nan')
    inliers_uv: np.ndarray | None = None     # raw pixels of the inliers
    inliers_xyz: np.ndarray | None = None    # their map points
    candidates: list[Candidate] = field(default_factory=list)
    retrieved: list[int] = field(default_factory=list)   # ranked tile ids (first hypothesis)
    level: int = -1
    view_gsd_m: float = float('nan')          # ground resolution of the matched query view
    timings_ms: dict[str, float] = field(default_factory=dict)
    gates: dict[str, float] = field(default_factory=dict)
    stamp: float = 0.0

    @property
    def ok(self) -> bool:
        return self.status is Status.FIX

    @property
    def position(self) -> np.ndarray | None:
        return None if self.pose is None else self.pose.C

    @property
    def sigma_xy(self) -> float:
        """1-sigma of the horizontal error ellipse's major axis (m)."""
        if self.covariance is None:
            return float('nan')
        return float(math.sqrt(max(np.linalg.eigvalsh(self.covariance[:2, :2]).max(), 0.0)))


class _Timer:
    def __init__(self):
        self.ms: dict[str, float] = {}
        self._t = time.perf_counter()
        self._t0 = self._t

    def lap(self, name: str):
        t = time.perf_counter()
        self.ms[name] = self.ms.get(name, 0.0) + (t - self._t) * 1e3
        self._t = t

    def total(self):
        self.ms['total'] = (time.perf_counter() - self._t0) * 1e3
        return self.ms


@dataclass(frozen=True)
class _Hypothesis:
    view: QueryView
    feats: Features
    R_wc: np.ndarray | None


class Localizer:
    """Holds the map, gallery and models; ``localize`` is one call per frame."""

    def __init__(self, refmap: ReferenceMap, gallery: Gallery, descriptor, extractor: Extractor, matcher: Matcher,
                 cfg: LocalizerConfig | None = None, tile_cache: int = 64, refine_matcher: Matcher | None = None):
        self.refmap = refmap
        # A slower, stronger matcher run only on the best few candidates (DESIGN.md section 6:
        # LighterGlue belongs to the final candidate, MNN to the re-ranking).
        self.refine_matcher = refine_matcher
        self.gallery = gallery
        self.descriptor = descriptor
        self.extractor = extractor
        self.matcher = matcher
        self.cfg = cfg or LocalizerConfig()
        self._tile_feats: OrderedDict[int, Features] = OrderedDict()
        self._tile_cache = tile_cache
        self._ground_median = float(np.nanmedian(gallery.heights)) if np.any(np.isfinite(gallery.heights)) else 0.0
        self._last_fix: tuple[float, np.ndarray] | None = None
        self._jump_rejections = 0
        # Cached tile features are only usable when they come from this extractor's family.
        kind = getattr(extractor, 'kind', gallery.feature_kind)
        self._use_cached = gallery.has_features and gallery.feature_kind == kind
        if gallery.has_features and not self._use_cached:
            log.warning("gallery features are %r but the extractor gives %r: tiles will be re-extracted",
                        gallery.feature_kind, kind)

    def reset(self):
        """Forget the last fix (e.g. after a relocalization request)."""
        self._last_fix = None
        self._jump_rejections = 0

    # -- stages ---------------------------------------------------------------------------
    def _height_agl(self, prior: Prior) -> float:
        if prior.altitude_ref == 'agl':
            return float(prior.altitude)
        ground = self._ground_median
        if prior.position is not None:
            g = self.refmap.dsm_height(np.asarray(prior.position, dtype=np.float64).reshape(1, 2))[0]
            if math.isfinite(g):
                ground = float(g)
        return float(prior.altitude) - ground

    def _attitude_hypotheses(self, prior: Prior) -> list[np.ndarray]:
        R = prior.camera_R
        mode = self.cfg.prior
        if mode == 'yp' and R is not None:
            return [R]
        if mode == 'p' and R is not None:
            roll, tilt, _ = R_to_attitude(R)
        else:
            roll, tilt = 0.0, 0.0
        # Without a yaw prior, the four 90-degree turns (DESIGN.md section 6): learned matchers
        # hold about +-45 degrees of in-plane rotation.
        return [attitude_to_R(roll, tilt, yaw) for yaw in (0.0, 90.0, 180.0, 270.0)]

    def _make_view(self, image, camera: Camera, R_wc: np.ndarray, h: float) -> tuple[QueryView, int]:
        g = self.gallery
        cfg = self.cfg
        _, tilt, yaw = R_to_attitude(R_wc)
        q_gsd = h / max(math.cos(math.radians(tilt)), 0.05) / camera.fx
        slant_size = q_gsd * min(camera.width, camera.height)
        if cfg.geometry == 'rectify' and cfg.view_extent == 'footprint':
            pts = footprint(camera, R_wc, h, cfg.max_gsd_degradation)
            level = g.level_for_size(float(np.max(pts.max(axis=0) - pts.min(axis=0))))
            view = rectify_query(image, camera, R_wc, h, g.levels[level].gsd, max_px=cfg.query_max_px,
                                 max_degradation=cfg.max_gsd_degradation)
            return view, level
        level = g.level_for_size(slant_size)
        lv = g.levels[level]
        if cfg.geometry == 'rectify':
            # A tile-sized square around the optical axis's ground point: the query then looks
            # like a tile to the global descriptor (no black, trapezoid-shaped margins).
            view = rectify_query(image, camera, R_wc, h, lv.gsd, max_px=cfg.query_max_px,
                                 max_degradation=cfg.max_gsd_degradation, size_m=lv.size_m,
                                 centre=axis_ground_offset(R_wc, h))
            return view, level
        return baseline_query(image, camera, yaw, tilt, h, lv.gsd, lv.tile_px), level

    def _view_features(self, view: QueryView) -> Features:
        f = self.extractor.extract(view.image)
        if not len(f):
            return f
        # Drop keypoints on or next to the black border of the warp.
        m = cv2.erode(view.mask.astype(np.uint8), np.ones((7, 7), np.uint8)).astype(bool)
        xy = np.round(f.keypoints).astype(int)
        h, w = m.shape
        ok = (xy[:, 0] >= 0) & (xy[:, 1] >= 0) & (xy[:, 0] < w) & (xy[:, 1] < h)
        ok[ok] = m[xy[ok, 1], xy[ok, 0]]
        return f.subset(np.flatnonzero(ok))

    def _tile_features(self, tile_id: int) -> Features:
        if self._use_cached:
            return self.gallery.tile_features(tile_id)
        f = self._tile_feats.get(tile_id)
        if f is None:
            lv = self.gallery.levels[int(self.gallery.level_of[tile_id])]
            f = self.extractor.extract(read_tile(self.refmap, self.gallery.centres[tile_id], lv))
            self._tile_feats[tile_id] = f
            if len(self._tile_feats) > self._tile_cache:
                self._tile_feats.popitem(last=False)
        else:
            self._tile_feats.move_to_end(tile_id)
        return f

    def _search_pool(self, level: int, view: QueryView, prior: Prior) -> np.ndarray:
        pool = self.gallery.tiles_of_level(level)
        if prior.position is None:
            return pool
        centre = np.asarray(prior.position, dtype=np.float64) + view.centre_ground()
        radius = self.cfg.search_radius_m
        if radius <= 0:
            sig = 50.0
            if prior.position_cov is not None:
                sig = math.sqrt(max(np.linalg.eigvalsh(np.asarray(prior.position_cov)).max(), 0.0))
            radius = 3.0 * sig + self.gallery.levels[level].size_m
        return self.gallery.tiles_near(centre, radius, level=level)

    def _agreement_2d(self, q_xy: np.ndarray, t_xy: np.ndarray, tile_px: int) -> int | None:
        """Matches agreeing on one 2D similarity between the rectified view and the tile (RANSAC,
        ~1 ms); None when the check is off.  Used to skip PnP on hopeless candidates (PnP still
        gets every match, so rooftops displaced by parallax are not lost) and as the noise-floor
        score of skipped candidates in the ambiguity gate."""
        if self.cfg.geometry != 'rectify' or not self.cfg.verify_2d:
            return None
        if len(q_xy) < 3:
            return 0
        _, inl = cv2.estimateAffinePartial2D(q_xy.astype(np.float32), t_xy.astype(np.float32), method=cv2.RANSAC,
                                             ransacReprojThreshold=max(3.0, 0.01 * tile_px), maxIters=500,
                                             confidence=0.99)
        return 0 if inl is None else int(inl.sum())

    @property
    def _min_agreement(self) -> int:
        """Fewest 2D-agreeing matches for a candidate to get PnP.  Measured on the dev town: most
        wrong tiles reach 8-17 agreeing matches at 1 % of the tile width, right ones 29-480; half
        the inlier gate keeps a margin for parallax."""
        return max(6, self.cfg.gates.min_inliers // 2)

    def _screens(self) -> bool:
        # The screen reads cached float descriptors: extracting tens of tiles per frame, or binary
        # (ORB) descriptors, are not what it is for.
        return (self.cfg.strategy == 'topn' and self.cfg.geometry == 'rectify' and self.cfg.verify_2d
                and self._use_cached and self.gallery.local_desc.dtype != np.uint8)

    def _screen(self, hyp: _Hypothesis, tile_ids: np.ndarray) -> np.ndarray:
        """Retrieval ranks of ``tile_ids`` re-ordered by 2D agreement on their strongest keypoints.

        The ImageNet-trained global descriptor often ranks the right tile far down (80 dev views
        of Autzen: R@5 0.63, R@50 0.84, R@100 0.87); a north-up, GSD-matched rectified view lets a
        2D similarity on MNN matches of the strongest keypoints (about 0.5 ms a tile) find it
        there.  Ties keep the retrieval order."""
        n = self.cfg.shortlist_keypoints
        qf = hyp.feats.top(n)
        tiles = [self.gallery.tile_features(int(t), limit=n) for t in tile_ids]
        pairs = mutual_nearest_batch(qf.descriptors, [tf.descriptors for tf in tiles])
        score = np.zeros(len(tile_ids), dtype=np.int64)
        for i, (tf, idx) in enumerate(zip(tiles, pairs)):
            if len(idx) >= 3:
                score[i] = self._agreement_2d(qf.keypoints[idx[:, 0]], tf.keypoints[idx[:, 1]], tf.image_size[0]) or 0
        return np.argsort(-score, kind='stable')

    def _correspondences(self, hyp: _Hypothesis, tile_feats: Features, grid: RasterGrid, matcher=None,
                         cand: Candidate | None = None):
        m = (matcher or self.matcher).match(hyp.feats, tile_feats)
        if cand is not None:
            cand.n_matches = len(m)
        if len(m) == 0:
            return np.zeros((0, 2)), np.zeros((0, 3)), 0
        q_xy, t_xy = m.points(hyp.feats, tile_feats)
        agree = self._agreement_2d(q_xy, t_xy, grid.shape[0])
        if cand is not None and agree is not None:
            cand.n_agree = agree
        if agree is not None and agree < self._min_agreement:
            return np.zeros((0, 2)), np.zeros((0, 3)), len(m)
        XY = grid.pixel_to_map(t_xy.astype(np.float64))
        Z = self.refmap.dsm_height(XY)
        ok = np.isfinite(Z)
        uv = hyp.view.to_raw(q_xy[ok])
        return uv, np.concatenate([XY[ok], Z[ok, None]], axis=1), len(m)

    def _solve(self, uv, X, camera: Camera) -> pnp.PnPSolution | None:
        c = self.cfg
        return pnp.solve(uv, X, camera, solver=c.pnp, reproj_px=c.ransac_reproj_px, iterations=c.ransac_iterations,
                         confidence=c.ransac_confidence, refine=c.refine, covariance=False)

    def _region_candidate(self, hyp: _Hypothesis, level: int, prior: Prior):
        """Strategy 'none': match against the whole search region read as one image."""
        lv = self.gallery.levels[level]
        xmin, ymin, xmax, ymax = self.refmap.bounds
        if prior.position is not None:
            c = np.asarray(prior.position) + hyp.view.centre_ground()
            r = self.cfg.search_radius_m or 2.0 * lv.size_m
            xmin, ymin, xmax, ymax = max(xmin, c[0] - r), max(ymin, c[1] - r), min(xmax, c[0] + r), min(ymax, c[1] + r)
        gsd = max(lv.gsd, max(xmax - xmin, ymax - ymin) / 2048.0)
        img, grid = self.refmap.read_ortho_region(xmin, ymin, xmax, ymax, gsd)
        return self.extractor.extract(img), grid

    # -- the call ---------------------------------------------------------------------------
    def localize(self, frame: Frame, prior: Prior) -> Result:
        timer = _Timer()
        res = self._localize(frame, prior, timer)
        res.timings_ms = timer.total()
        res.stamp = frame.stamp
        if res.ok:
            self._last_fix = (frame.stamp, res.pose.C[:2].copy())
            self._jump_rejections = 0
        return res

    def _localize(self, frame: Frame, prior: Prior, timer: _Timer) -> Result:
        cfg = self.cfg
        try:
            image = validate_image(frame.image)
        except ValueError as e:
            return Result(Status.NO_FIX, Reason.BAD_IMAGE, str(e))
        if (image.shape[1], image.shape[0]) != (frame.camera.width, frame.camera.height):
            return Result(Status.NO_FIX, Reason.BAD_IMAGE,
                          f"image is {image.shape[1]}x{image.shape[0]} but the camera info says "
                          f"{frame.camera.width}x{frame.camera.height}")
        try:
            prior.validate()
            if cfg.prior != 'unknown' and prior.camera_R is None:
                raise ValueError(f"prior mode {cfg.prior!r} needs an attitude")
        except ValueError as e:
            return Result(Status.NO_FIX, Reason.BAD_PRIOR, str(e))
        h = self._height_agl(prior)
        if not h > 1.0:
            return Result(Status.NO_FIX, Reason.BAD_PRIOR, f"height above ground {h:.1f} m is not usable")

        hyps: list[_Hypothesis] = []
        level = -1
        for R in self._attitude_hypotheses(prior):
            try:
                view, level = self._make_view(image, frame.camera, R, h)
            except QueryGeometryError as e:
                return Result(Status.NO_FIX, Reason.NO_GROUND, str(e))
            timer.lap('rectify')
            feats = self._view_features(view)
            timer.lap('extract')
            hyps.append(_Hypothesis(view=view, feats=feats, R_wc=R))
        if all(len(hy.feats) < cfg.gates.min_inliers for hy in hyps):
            return Result(Status.NO_FIX, Reason.FEW_MATCHES,
                          f"only {max(len(hy.feats) for hy in hyps)} keypoints in the view (sky, water or blur?)",
                          level=level)

        candidates: list[Candidate] = []
        retrieved: list[int] = []
        if cfg.strategy == 'none':
            for k, hy in enumerate(hyps):
                feats, grid = self._region_candidate(hy, level, prior)
                timer.lap('extract')
                uv, X, nm = self._correspondences(hy, feats, grid)
                timer.lap('match')
                cand = Candidate(tile_id=-1, rank=0, similarity=float('nan'), hypothesis=k, n_matches=nm)
                self._evaluate_candidate(cand, uv, X, frame.camera)
                timer.lap('pnp')
                candidates.append(cand)
        else:
            pending: list[tuple[Candidate, np.ndarray, np.ndarray]] = []
            for k, hy in enumerate(hyps):
                pool = self._search_pool(level, hy.view, prior)
                if len(pool) == 0:
                    continue
                qd = self.descriptor.describe(hy.view.image)
                timer.lap('describe')
                n_take = {'top1': 1, 'topn': cfg.top_n, 'all': len(pool)}[cfg.strategy]
                n_screen = cfg.shortlist if self._screens() and cfg.shortlist > n_take else 0
                idx, sim = search(qd, self.gallery.descriptors[pool], min(max(n_take, n_screen, 5), len(pool)))
                ranked = pool[idx]
                timer.lap('retrieve')
                if k == 0:
                    retrieved = [int(t) for t in ranked]
                ranks = np.arange(len(ranked))
                if n_screen:
                    ranks = self._screen(hy, ranked[:n_screen])
                    timer.lap('screen')
                for r in ranks[:n_take]:
                    tid, s = ranked[r], sim[r]
                    cand = Candidate(tile_id=int(tid), rank=int(r), similarity=float(s), hypothesis=k)
                    tf = self._tile_features(int(tid))
                    timer.lap('tile_features')
                    uv, X, _ = self._correspondences(hy, tf, self.gallery.tile_grid(int(tid)), cand=cand)
                    timer.lap('match')
                    pending.append((cand, uv, X))
            # RANSAC runs its full 2000 iterations on a wrong tile, so PnP is the costliest stage;
            # a candidate whose 2D agreement is below half the ambiguity share of the best one's
            # can neither win nor make the frame ambiguous (its agreement stands in as its score).
            best_agree = max((c.n_agree for c, _, _ in pending), default=-1)
            for cand, uv, X in pending:
                if not (best_agree > 0 and 0 <= cand.n_agree < 0.5 * cfg.gates.ambiguity_ratio * best_agree):
                    self._evaluate_candidate(cand, uv, X, frame.camera)
                candidates.append(cand)
            timer.lap('pnp')
        if not candidates:
            return Result(Status.NO_FIX, Reason.OFF_MAP, "no gallery tiles in the search region", level=level)
        candidates.sort(key=lambda c: c.n_inliers, reverse=True)
        if self.refine_matcher is not None and cfg.strategy != 'none':
            self._refine(candidates[:cfg.refine_top], hyps, frame.camera)
            timer.lap('refine')
            candidates.sort(key=lambda c: c.n_inliers, reverse=True)
        best = candidates[0]
        res = Result(Status.NO_FIX, None, candidates=candidates, retrieved=retrieved, level=level,
                     n_matches=best.n_matches, n_inliers=best.n_inliers, reproj_rms=best.reproj_rms)
        if best.solution is None:
            if best.n_matches < 6:
                res.reason, res.detail = Reason.FEW_MATCHES, f"best candidate: {best.n_matches} matches"
            elif all(0 <= c.n_agree < self._min_agreement for c in candidates):
                # Every retrieved tile failed the 2D check: most likely the right tile was not retrieved.
                res.reason = Reason.NO_CONSISTENT_CANDIDATE
                res.detail = (f"no candidate's matches agree on one 2D similarity (best: "
                              f"{max(c.n_agree for c in candidates)} of {best.n_matches}); retrieval missed?")
            else:
                res.reason, res.detail = Reason.PNP_FAILED, f"best candidate: {best.n_matches} matches, no PnP solution"
            return res
        sol = best.solution
        res.pose = sol.pose
        # The Jacobian covariance alone is far too confident (correlated matches, DSM and
        # rectification error); the calibrated model (docs/benchmarks.md, NEES) adds a term that
        # scales with the view's ground resolution, one that scales with the DSM's cell size and a
        # floor for the map's georeferencing.
        cov = pnp.pose_covariance(sol.pose, frame.camera, best.inlier_uv, best.inlier_xyz) * cfg.covariance_scale
        floor = (cfg.sigma_floor_m ** 2 + (cfg.sigma_gsd_px * hyps[best.hypothesis].view.gsd) ** 2
                 + (cfg.sigma_dsm_fraction * self.refmap.dsm_cell_m) ** 2)
        cov[0, 0] += floor
        cov[1, 1] += floor
        res.covariance = cov
        hyp = hyps[best.hypothesis]
        res.view_gsd_m = float(hyp.view.gsd)
        self._gate(res, best, candidates, hyp, prior, frame, h)
        timer.lap('gates')
        return res

    def _refine(self, cands: list[Candidate], hyps: list[_Hypothesis], camera: Camera):
        for cand in cands:
            hy = hyps[cand.hypothesis]
            tf = self._tile_features(cand.tile_id)
            uv, X, n = self._correspondences(hy, tf, self.gallery.tile_grid(cand.tile_id), self.refine_matcher)
            trial = Candidate(tile_id=cand.tile_id, rank=cand.rank, similarity=cand.similarity,
                              hypothesis=cand.hypothesis, n_matches=n)
            self._evaluate_candidate(trial, uv, X, camera)
            if trial.n_inliers > cand.n_inliers:
                for f in ('n_matches', 'n_inliers', 'reproj_rms', 'pose', 'solution', 'inlier_uv', 'inlier_xyz'):
                    setattr(cand, f, getattr(trial, f))

    def _evaluate_candidate(self, cand: Candidate, uv, X, camera: Camera):
        if len(uv) < 6:
            return
        sol = self._solve(uv, X, camera)
        if sol is None:
            return
        cand.solution = sol
        cand.pose = sol.pose
        cand.n_inliers = len(sol.inliers)
        cand.primary_inliers = cand.primary_inliers or cand.n_inliers
        cand.reproj_rms = sol.reproj_rms
        cand.inlier_uv = uv[sol.inliers]
        cand.inlier_xyz = X[sol.inliers]

    def _gate(self, res: Result, best: Candidate, cands: list[Candidate], hyp: _Hypothesis, prior: Prior,
              frame: Frame, h: float):
        g = self.cfg.gates
        pose = best.pose
        res.inliers_uv = best.inlier_uv
        res.inliers_xyz = best.inlier_xyz
        ratio = best.n_inliers / max(best.n_matches, 1)
        res.gates = {'inliers': best.n_inliers, 'inlier_ratio': ratio, 'reproj_rms': best.reproj_rms}

        def fail(reason: Reason, detail: str):
            res.status, res.reason, res.detail = Status.NO_FIX, reason, detail
            return res

        if best.n_inliers < g.min_inliers:
            return fail(Reason.FEW_INLIERS, f"{best.n_inliers} inliers < {g.min_inliers}")
        if ratio < g.min_inlier_ratio:
            return fail(Reason.LOW_INLIER_RATIO, f"inlier ratio {ratio:.2f} < {g.min_inlier_ratio}")
        if best.reproj_rms > g.max_reproj_rms_px:
            return fail(Reason.HIGH_REPROJECTION, f"inlier RMS {best.reproj_rms:.2f} px > {g.max_reproj_rms_px}")
        xmin, ymin, xmax, ymax = self.refmap.bounds
        if not (xmin <= pose.C[0] <= xmax and ymin <= pose.C[1] <= ymax):
            return fail(Reason.OFF_MAP, f"solved position ({pose.C[0]:.0f}, {pose.C[1]:.0f}) is off the map")
        R_prior = prior.camera_R
        if R_prior is not None and self.cfg.prior != 'unknown':
            if self.cfg.prior == 'yp':
                att = angle_between_rotations_deg(pose.R, R_prior)
            else:  # only the tilt is known
                att = abs(R_to_attitude(pose.R)[1] - R_to_attitude(R_prior)[1])
            res.gates['attitude_error_deg'] = att
            if att > g.max_attitude_error_deg:
                return fail(Reason.ATTITUDE_MISMATCH, f"PnP attitude is {att:.1f} deg from the IMU's")
        if prior.altitude_ref == 'agl':
            ground = self.refmap.dsm_height(pose.C[None, :2])[0]
            if not math.isfinite(ground):
                ground = self._ground_median
            alt_err = abs((pose.C[2] - ground) - h)
        else:
            alt_err = abs(pose.C[2] - prior.altitude)
        res.gates['altitude_error_m'] = alt_err
        if alt_err > g.max_altitude_error_m + 0.1 * h:
            return fail(Reason.ALTITUDE_MISMATCH, f"PnP height differs from the prior by {alt_err:.1f} m")
        if self._last_fix is not None and frame.stamp > self._last_fix[0]:
            dt = frame.stamp - self._last_fix[0]
            speed = float(np.linalg.norm(pose.C[:2] - self._last_fix[1])) / dt
            res.gates['implied_speed_mps'] = speed
            # A run of rejections means the last fix, not this one, was the outlier: let it go.
            if speed > g.max_speed_mps and dt < 30.0 and self._jump_rejections < 3:
                self._jump_rejections += 1
                return fail(Reason.JUMP, f"{speed:.0f} m/s implied by the jump from the last fix")
        # The runner-ups at other places measure this frame's noise floor (repetitive towns give
        # wrong tiles 20-50 inliers): the best must stand well clear of it.  Scores come from the
        # primary matcher for every candidate (or its 2D agreement when PnP was skipped), so a
        # refined winner is not compared with unrefined runner-ups.
        best_score = best.primary_inliers or best.n_inliers
        if best.tile_id >= 0:
            c_best = self.gallery.centres[best.tile_id]
            for other in cands[1:]:
                if other.tile_id < 0:
                    continue
                size = self.gallery.levels[int(self.gallery.level_of[other.tile_id])].size_m
                far = np.linalg.norm(self.gallery.centres[other.tile_id] - c_best) > size
                if other.pose is not None:
                    far &= np.linalg.norm(other.pose.C[:2] - pose.C[:2]) > g.ambiguity_distance_m
                if far and other.floor_score >= g.ambiguity_ratio * best_score:
                    res.gates['runner_up_score'] = other.floor_score
                    return fail(Reason.AMBIGUOUS, f"a tile elsewhere scores {other.floor_score} against the best's "
                                                  f"{best_score} (ratio gate {g.ambiguity_ratio})")
        sigma = res.sigma_xy
        res.gates['sigma_xy_m'] = sigma
        if not sigma <= g.max_sigma_m:
            return fail(Reason.UNCERTAIN, f"1-sigma {sigma:.1f} m > {g.max_sigma_m}")
        res.status, res.reason = Status.FIX, None
        return res
