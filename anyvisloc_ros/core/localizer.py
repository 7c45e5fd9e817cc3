"""``localize(frame, prior) -> Result``: rectify -> retrieve -> screen -> match -> DSM-PnP -> gated fix.

Each stage is a module the evaluator can switch (docs/design.md, Data flow): query geometry and
attitude prior (:mod:`.query`: ``rectify`` / ``baseline``, ``yp`` / ``p`` / ``unknown``), the
candidate strategy (``top1`` / ``topn`` / ``all`` / ``none``, screened by :mod:`.screen`), the
PnP solver (:mod:`.pnp`), the covariance model (:mod:`.covariance`) and the quality gates
(:mod:`.gates`).  A fix is only declared when every gate passes; every NO_FIX names its reason.
"""
from __future__ import annotations

import logging
from collections import OrderedDict

import numpy as np

from anyvisloc_ros.config import LocalizerConfig
from anyvisloc_ros.core import attitude_search, gates, pnp, query, screen
from anyvisloc_ros.core.camera import Camera
from anyvisloc_ros.core.covariance import fix_covariance, query_gsd_m
from anyvisloc_ros.core.covisible import covisible
from anyvisloc_ros.core.features import Extractor, Features, Matcher, match_each, validate_image
from anyvisloc_ros.core.gallery import Gallery, read_tile
from anyvisloc_ros.core.gate_inputs import gate_inputs
from anyvisloc_ros.core.query import Hypothesis, Shortlist
from anyvisloc_ros.core.rectify import QueryGeometryError
from anyvisloc_ros.core.refmap import ReferenceMap
from anyvisloc_ros.core.result import Candidate, Frame, Prior, Reason, Result, Status
from anyvisloc_ros.core.retrieval import search
from anyvisloc_ros.core.screen import Correspondences
from anyvisloc_ros.core.stage_timer import StageTimer
from anyvisloc_ros.core.tilt_prior import refit_with_tilt_prior

__all__ = ['Candidate', 'Frame', 'Localizer', 'Prior', 'Reason', 'Result', 'Status']

log = logging.getLogger(__name__)


def _no_fix(reason: Reason, detail: str, **kw) -> Result:
    return Result(Status.NO_FIX, reason, detail, **kw)


class Localizer:
    """Holds the map, gallery and models; ``localize`` is one call per frame."""

    def __init__(self, refmap: ReferenceMap, gallery: Gallery, descriptor, extractor: Extractor, matcher: Matcher,
                 cfg: LocalizerConfig | None = None, tile_cache: int = 64, refine_matcher: Matcher | None = None):
        self.refmap = refmap
        # A slower, stronger matcher run only on the best few candidates (docs/design.md, Candidate choice:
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

    # -- the call ---------------------------------------------------------------------------
    def localize(self, frame: Frame, prior: Prior) -> Result:
        timer = StageTimer()
        res = self._localize(frame, prior, timer)
        res.timings_ms = timer.total()
        res.stamp = frame.stamp
        if res.ok:
            self._last_fix = (frame.stamp, res.pose.C[:2].copy())
            self._jump_rejections = 0
        elif res.reason is Reason.JUMP:
            self._jump_rejections += 1
        return res

    def _localize(self, frame: Frame, prior: Prior, timer: StageTimer) -> Result:
        cfg = self.cfg
        image = self._check_inputs(frame, prior)
        if isinstance(image, Result):
            return image
        h = query.height_agl(prior, self.refmap, self._ground_median)
        if not h > 1.0:
            return _no_fix(Reason.BAD_PRIOR, f"height above ground {h:.1f} m is not usable")
        try:
            hyps = self._hypotheses(image, frame.camera, prior, h, timer)
        except QueryGeometryError as e:
            return _no_fix(Reason.NO_GROUND, str(e))
        level = hyps[0].level
        if all(len(hy.feats) < cfg.gates.min_inliers for hy in hyps):
            return _no_fix(Reason.FEW_MATCHES, f"only {max(len(hy.feats) for hy in hyps)} keypoints in the view "
                           f"(sky, water or blur?)", level=level)
        if cfg.strategy == 'none':
            candidates, retrieved = self._region_candidates(hyps, prior, frame.camera, timer), []
        else:
            candidates, retrieved = self._tile_candidates(hyps, prior, frame.camera, timer)
        if not candidates:
            return _no_fix(Reason.OFF_MAP, "no gallery tiles in the search region", level=level)
        candidates.sort(key=lambda c: c.n_inliers, reverse=True)
        if self.refine_matcher is not None and cfg.strategy != 'none':
            self._refine(candidates[:cfg.refine_top], hyps, frame.camera)
            timer.lap('refine')
            candidates.sort(key=lambda c: c.n_inliers, reverse=True)
        best = candidates[0]
        if best.solution is not None and attitude_search.rerectifies(cfg, best.pose.R, hyps[best.hypothesis].R_wc):
            self._rerectify(best, image, frame.camera, h, timer)
        level = hyps[best.hypothesis].level
        res = Result(Status.NO_FIX, None, candidates=candidates, retrieved=retrieved, level=level,
                     n_matches=best.n_matches, n_inliers=best.n_inliers, reproj_rms=best.reproj_rms)
        if best.solution is None:
            res.reason, res.detail = gates.unsolved(best, candidates, screen.min_agreement(cfg))
            return res
        view = hyps[best.hypothesis].view
        if attitude_search.tilt_prior_sigma_deg(cfg) > 0 and prior.camera_R is not None and cfg.prior != 'unknown':
            self._refit_tilt(best, frame.camera, prior.camera_R)
            res.reproj_rms = best.reproj_rms
        res.pose = best.pose
        res.query_gsd_m = query_gsd_m(best.pose, frame.camera, best.inlier_xyz)
        res.covariance = fix_covariance(best.pose, frame.camera, best.inlier_uv, best.inlier_xyz, cfg, view.gsd,
                                        self.refmap.dsm_cell_m, res.query_gsd_m)
        res.view_gsd_m = float(view.gsd)
        res.inliers_uv, res.inliers_xyz = best.inlier_uv, best.inlier_xyz
        verdict = gates.judge(gate_inputs(cfg, self.refmap, self.gallery, self._ground_median, self._last_fix,
                                          self._jump_rejections, res, best, candidates, prior, frame.stamp, h,
                                          hyps[best.hypothesis]))
        res.gates = verdict.values
        res.status = Status.FIX if verdict.reason is None else Status.NO_FIX
        res.reason, res.detail = verdict.reason, verdict.detail
        timer.lap('gates')
        return res

    # -- stages ---------------------------------------------------------------------------
    def _check_inputs(self, frame: Frame, prior: Prior) -> np.ndarray | Result:
        """The frame's image as the extractors take it, or the BAD_IMAGE / BAD_PRIOR NO_FIX."""
        try:
            image = validate_image(frame.image)
        except ValueError as e:
            return _no_fix(Reason.BAD_IMAGE, str(e))
        if (image.shape[1], image.shape[0]) != (frame.camera.width, frame.camera.height):
            return _no_fix(Reason.BAD_IMAGE, f"image is {image.shape[1]}x{image.shape[0]} but the camera info says "
                           f"{frame.camera.width}x{frame.camera.height}")
        try:
            prior.validate()
            if self.cfg.prior != 'unknown' and prior.camera_R is None:
                raise ValueError(f"prior mode {self.cfg.prior!r} needs an attitude")
        except ValueError as e:
            return _no_fix(Reason.BAD_PRIOR, str(e))
        return image

    def _hypotheses(self, image, camera: Camera, prior: Prior, h: float, timer: StageTimer) -> list[Hypothesis]:
        """The query views to match: the prior's attitude, and with an uncertain one the searched
        turns and tilts the screen ranks best (docs/design.md, Attitude search).  Raises
        QueryGeometryError when no attitude tried sees the ground."""
        offsets = attitude_search.attitude_offsets(self.cfg, prior)
        turned = len({d for d, _ in offsets}) > 1
        tilted = len({t for _, t in offsets}) > 1
        hyps: list[Hypothesis] = []
        first_error = None
        for (d, t), R in zip(offsets, query.attitude_hypotheses(prior, self.cfg.prior, offsets)):
            try:
                view, level = query.make_view(image, camera, R, h, self.gallery, self.cfg)
            except QueryGeometryError as e:
                # a searched tilt may look past the horizon; the prior's own failing is the answer
                first_error = first_error or e
                if not tilted:
                    raise
                continue
            timer.lap('rectify')
            feats = query.view_features(self.extractor, view)
            timer.lap('extract')
            hyps.append(Hypothesis(view=view, feats=feats, R_wc=R, level=level,
                                   heading_offset_deg=d if turned else None, tilt_offset_deg=t if tilted else None))
        if not hyps:
            raise first_error
        if len(hyps) > 1 and (turned or tilted):
            lists = [self._shortlist(hy, prior, timer, 'attitude_search') for hy in hyps]
            if all(sl is None or sl.agreement is not None for sl in lists):
                # ranked by each view's best screen agreement; without the screen every one goes on
                scores = [0 if sl is None else int(sl.agreement.max(initial=0)) for sl in lists]
                hyps = [hyps[i] for i in attitude_search.keep_best(np.asarray(scores), self.cfg.heading_search_keep)]
        return hyps

    def _shortlist(self, hy: Hypothesis, prior: Prior, timer: StageTimer, lap: str | None = None) -> Shortlist | None:
        """Retrieval and, where it applies, the screen for one hypothesis; computed once, whether
        the heading search or the candidate stage asks first (None: no tiles in the search region).
        ``lap``: one timer name for all of it (the heading search's), else one per stage."""
        if hy.shortlist is not None:
            return hy.shortlist
        cfg = self.cfg
        pool = query.search_pool(self.gallery, hy.level, hy.view, prior, cfg.search_radius_m)
        if len(pool) == 0:
            return None
        qd = self.descriptor.describe(hy.view.image)
        timer.lap(lap or 'describe')
        n_take = self._n_take(len(pool))
        n_screen = cfg.shortlist if screen.screens(cfg, self._use_cached, self.gallery) and cfg.shortlist > n_take \
            else 0
        idx, sim = search(qd, self.gallery.descriptors_of(pool), min(max(n_take, n_screen, 5), len(pool)))
        ranked = pool[idx]
        timer.lap(lap or 'retrieve')
        agree = None
        if n_screen:
            agree = screen.shortlist_scores(hy.feats, self.gallery, ranked[:n_screen], cfg.shortlist_keypoints)
            timer.lap(lap or 'screen')
        hy.shortlist = Shortlist(ranked=ranked, similarity=sim, agreement=agree)
        return hy.shortlist

    def _n_take(self, pool_size: int) -> int:
        return {'top1': 1, 'topn': self.cfg.top_n, 'all': pool_size}[self.cfg.strategy]

    def _region_candidates(self, hyps: list[Hypothesis], prior: Prior, camera: Camera,
                           timer: StageTimer) -> list[Candidate]:
        """Strategy 'none': match against the whole search region read as one image."""
        out = []
        for k, hy in enumerate(hyps):
            lv = self.gallery.levels[hy.level]
            xmin, ymin, xmax, ymax = self.refmap.bounds
            if prior.position is not None:
                c = np.asarray(prior.position) + hy.view.centre_ground()
                r = self.cfg.search_radius_m or 2.0 * lv.size_m
                xmin, ymin = max(xmin, c[0] - r), max(ymin, c[1] - r)
                xmax, ymax = min(xmax, c[0] + r), min(ymax, c[1] + r)
            gsd = max(lv.gsd, max(xmax - xmin, ymax - ymin) / 2048.0)
            img, grid = self.refmap.read_ortho_region(xmin, ymin, xmax, ymax, gsd)
            feats = self.extractor.extract(img)
            timer.lap('extract')
            corr = screen.correspondences(self.matcher.match(hy.feats, feats), hy.feats, hy.view, feats, grid,
                                          self.refmap, self.cfg)
            timer.lap('match')
            cand = Candidate(tile_id=-1, rank=0, similarity=float('nan'), hypothesis=k, n_matches=corr.n_matches)
            self._solve(cand, corr, camera)
            timer.lap('pnp')
            out.append(cand)
        return out

    def _tile_candidates(self, hyps: list[Hypothesis], prior: Prior, camera: Camera,
                         timer: StageTimer) -> tuple[list[Candidate], list[int]]:
        """Retrieval (and the screen) pick tiles for each hypothesis; those worth it get PnP.  A
        tile at the same place as a better-screened one is matched only if no candidate gets a
        pose without it (``screen.defer_same_place``)."""
        cfg = self.cfg
        pending: list[tuple[Candidate, Correspondences]] = []
        deferred: list[tuple[int, int]] = []
        retrieved: list[int] = []
        for k, hy in enumerate(hyps):
            sl = self._shortlist(hy, prior, timer)
            if sl is None:
                continue
            if k == 0:
                retrieved = [int(t) for t in sl.ranked]
            ranks = np.arange(len(sl.ranked)) if sl.agreement is None else np.argsort(-sl.agreement, kind='stable')
            take = [int(r) for r in ranks[:self._n_take(len(sl.ranked))]]
            if sl.agreement is not None:
                take, later = screen.defer_same_place(take, sl.ranked, sl.agreement, self.gallery,
                                                      cfg.overlap_solve_ratio)
                deferred += [(k, r) for r in later]
            pending += self._match_rows(k, hy, sl, take, timer)
        posed = self._solve_pending(pending, camera)
        timer.lap('pnp')
        if not posed and deferred:
            more = [p for k in sorted({k for k, _ in deferred})
                    for p in self._match_rows(k, hyps[k], hyps[k].shortlist, [r for j, r in deferred if j == k], timer)]
            self._solve_pending(more, camera)
            pending += more
            timer.lap('pnp')
        return [c for c, _ in pending], retrieved

    def _match_rows(self, k: int, hy: Hypothesis, sl: Shortlist, rows: list[int],
                    timer: StageTimer) -> list[tuple[Candidate, Correspondences]]:
        """Hypothesis ``k``'s view matched to the shortlist tiles at ``rows``, in one batched product
        (docs/design.md, Matching)."""
        tids = [int(sl.ranked[r]) for r in rows]
        tfs = [self._tile_features(t) for t in tids]
        timer.lap('tile_features')
        out = []
        for r, tid, tf, m in zip(rows, tids, tfs, match_each(self.matcher, hy.feats, tfs)):
            corr = screen.correspondences(m, hy.feats, hy.view, tf, self.gallery.tile_grid(tid), self.refmap, self.cfg)
            out.append((Candidate(tile_id=tid, rank=r, similarity=float(sl.similarity[r]), hypothesis=k,
                                  n_matches=corr.n_matches, n_agree=corr.n_agree), corr))
        timer.lap('match')
        return out

    def _solve_pending(self, pending: list[tuple[Candidate, Correspondences]], camera: Camera) -> list[Candidate]:
        """PnP on the matched candidates worth it, the best-agreeing first; returns those posed."""
        best_agree = max((c.n_agree for c, _ in pending), default=-1)
        posed: list[Candidate] = []
        for cand, corr in sorted(pending, key=lambda p: -p[0].n_agree):
            if not screen.worth_solving(cand.n_agree, best_agree, self.cfg.gates.ambiguity_ratio):
                continue
            if screen.overshadowed(cand.tile_id, cand.n_agree, ((p.tile_id, p.n_agree) for p in posed),
                                   self.gallery, self.cfg.overlap_solve_ratio):
                continue
            self._solve(cand, corr, camera)
            if cand.n_inliers >= self.cfg.gates.min_inliers:
                posed.append(cand)
        return posed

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

    def _solve(self, cand: Candidate, corr: Correspondences, camera: Camera):
        if len(corr.uv) < 6:
            return
        c = self.cfg
        sol = pnp.solve(corr.uv, corr.xyz, camera, solver=c.pnp, reproj_px=c.ransac_reproj_px,
                        iterations=c.ransac_iterations, confidence=c.ransac_confidence, refine=c.refine,
                        covariance=False)
        if sol is None:
            return
        cand.solution = sol
        cand.pose = sol.pose
        cand.n_inliers = len(sol.inliers)
        cand.primary_inliers = cand.primary_inliers or cand.n_inliers
        cand.reproj_rms = sol.reproj_rms
        cand.inlier_uv = corr.uv[sol.inliers]
        cand.inlier_xyz = corr.xyz[sol.inliers]

    def _refit_tilt(self, best: Candidate, camera: Camera, R_prior: np.ndarray) -> None:
        fit = refit_with_tilt_prior(best.pose, camera, best.inlier_uv, best.inlier_xyz, R_prior,
                                    attitude_search.tilt_prior_sigma_deg(self.cfg), self.cfg.tilt_prior_n_eff)
        if fit.applied:
            best.pose = fit.pose
            err = pnp.reprojection_errors(fit.pose, camera, best.inlier_uv, best.inlier_xyz)
            best.reproj_rms = float(np.sqrt(np.mean(err ** 2)))

    def _rerectify(self, best: Candidate, image: np.ndarray, camera: Camera, h: float, timer: StageTimer) -> None:
        """The best candidate's tile matched again from a view rectified with its PnP attitude; the
        new solution replaces the old only with more inliers (docs/design.md, Attitude search)."""
        tid = best.tile_id
        if tid < 0:
            return
        try:
            view = query.view_at_level(image, camera, best.pose.R, h, self.gallery, int(self.gallery.level_of[tid]),
                                       self.cfg)
        except QueryGeometryError:
            return
        feats = query.view_features(self.extractor, view)
        tf = self._tile_features(tid)
        corr = screen.correspondences((self.refine_matcher or self.matcher).match(feats, tf), feats, view, tf,
                                      self.gallery.tile_grid(tid), self.refmap, self.cfg)
        self._solve_again(best, corr, camera)
        timer.lap('rerectify')

    def _refine(self, cands: list[Candidate], hyps: list[Hypothesis], camera: Camera):
        skip = self.cfg.refine_skip_inliers
        if skip and cands and cands[0].n_inliers >= skip:
            return
        margin = self.cfg.refine_covisible_margin
        for cand in cands:
            hy = hyps[cand.hypothesis]
            feats, tf = hy.feats, self._tile_features(cand.tile_id)
            grid = self.gallery.tile_grid(cand.tile_id)
            if margin > 0 and cand.pose is not None:
                co = covisible(cand.pose, camera, hy.view, feats, tf, grid, self.refmap, margin)
                feats, tf = feats.subset(co.query_idx), tf.subset(co.tile_idx)
            corr = screen.correspondences(self.refine_matcher.match(feats, tf), feats, hy.view, tf, grid,
                                          self.refmap, self.cfg)
            if self.cfg.refine_union and cand.inlier_uv is not None:
                corr = screen.merged(corr, cand.inlier_uv, cand.inlier_xyz)
            self._solve_again(cand, corr, camera)

    def _solve_again(self, cand: Candidate, corr: Correspondences, camera: Camera) -> None:
        """PnP on new correspondences for ``cand``'s tile; their solution replaces its own only
        with more inliers (its primary inlier count, which the ambiguity gate compares, stays)."""
        trial = Candidate(tile_id=cand.tile_id, rank=cand.rank, similarity=cand.similarity,
                          hypothesis=cand.hypothesis, n_matches=corr.n_matches)
        self._solve(trial, corr, camera)
        if trial.n_inliers > cand.n_inliers:
            for f in ('n_matches', 'n_inliers', 'reproj_rms', 'pose', 'solution', 'inlier_uv', 'inlier_xyz'):
                setattr(cand, f, getattr(trial, f))
