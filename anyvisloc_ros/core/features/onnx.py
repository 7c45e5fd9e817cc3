"""ONNX extractors (XFeat, ALIKED) and the LightGlue-family matchers (LighterGlue for XFeat,
LightGlue for ALIKED), models exported by ``anyvisloc export-models`` and opened through
:mod:`core.onnx_session`.

onnxruntime's CPU arena grows with every new input shape, so ONNX inputs are padded to a small
fixed set of bucket sizes (docs/design.md, Matching).
"""
from __future__ import annotations

import numpy as np

from anyvisloc_ros.core.features.image import PREPROCESSING, prepare, to_tensor
from anyvisloc_ros.core.features.matchers import check_pair, mutual_nearest
from anyvisloc_ros.core.features.types import FeatureConfig, Features, Matches
from anyvisloc_ros.core.onnx_session import open_model


def _family(model_name: str) -> str:
    """Descriptor family of an extractor model: xfeat_2048 and xfeat_4096 share one space."""
    return 'xfeat' if model_name.startswith('xfeat') else model_name


class OnnxExtractor:
    """Keypoint extractor from an ONNX graph with the fixed contract:
    ``image`` [1, 3, H, W] RGB [0, 1] -> ``keypoints`` [N, 2], ``scores`` [N], ``descriptors`` [N, D]."""

    def __init__(self, model_name: str, cfg: FeatureConfig | None = None):
        self.cfg = cfg or FeatureConfig()
        self.model = open_model(model_name, self.cfg)
        self.name = model_name
        self.kind = _family(model_name)
        self.shapes_seen: set[tuple[int, ...]] = set()

    @property
    def spec(self):
        return self.model.spec

    @property
    def model_id(self) -> str:
        """Changes whenever the features would (weights, resize cap, keypoint budget): a cache key."""
        sha = (getattr(self.spec, 'sha256', '') or 'unknown')[:16]
        return f"{self.name}:{sha}:max{self.cfg.max_size}:k{self.cfg.top_k}:{PREPROCESSING}"

    def extract(self, image: np.ndarray) -> Features:
        prep = prepare(image, self.cfg.max_size, self.cfg.buckets)
        x = to_tensor(prep.canvas)
        self.shapes_seen.add(x.shape)
        out = self.model.run({'image': x})
        kp = np.asarray(out['keypoints'], np.float32).reshape(-1, 2)
        sc = np.asarray(out['scores'], np.float32).reshape(-1)
        desc = np.asarray(out['descriptors'], np.float32)
        # A blank tile (no-data border, water, sky) yields no keypoints: empty, not an error.
        desc = desc.reshape(len(kp), -1) if len(kp) else np.zeros((0, int(self.spec.descriptor_dim or 1)), np.float32)
        keep = prep.inside(kp) & np.isfinite(kp).all(axis=1) & np.isfinite(sc)
        feats = Features(prep.to_original(kp[keep]), sc[keep], desc[keep], prep.original_size, self.kind)
        return feats.top(self.cfg.top_k) if self.cfg.top_k else feats



class OnnxLightGlueMatcher:
    """LightGlue-family ONNX matcher (LighterGlue for XFeat, LightGlue for ALIKED).

    The graph returns LightGlue's log-assignment with dustbins; matches are the mutual arg-max
    of the inner matrix whose probability exceeds ``filter_threshold`` (LightGlue's own rule).
    """

    def __init__(self, name: str, model_name: str, cfg: FeatureConfig | None = None):
        self.cfg = cfg or FeatureConfig()
        self.name = name
        self.model = open_model(model_name, self.cfg)
        spec = self.model.spec
        served = getattr(spec, 'matcher_for', None) or ()
        served = (served,) if isinstance(served, str) else tuple(served)
        self.kinds = tuple(sorted({_family(k) for k in served})) or None
        thr = self.cfg.filter_threshold
        if thr is None:
            thr = getattr(spec, 'filter_threshold', None)
        self.filter_threshold = float(0.1 if thr is None else thr)
        self.shapes_seen: set[tuple[int, int]] = set()

    def match(self, a: Features, b: Features) -> Matches:
        check_pair(self.name, a, b, kinds=self.kinds)
        if not len(a) or not len(b):
            return Matches.empty()
        # Keep score order stable but remember where each kept keypoint came from.
        ia = self._kept(a)
        ib = self._kept(b)
        fa, fb = a.subset(ia), b.subset(ib)
        self.shapes_seen.add((len(fa), len(fb)))
        feeds = {
            'kpts0': fa.keypoints[None], 'kpts1': fb.keypoints[None],
            'desc0': fa.descriptors[None], 'desc1': fb.descriptors[None],
            'size0': np.array([fa.image_size], np.float32), 'size1': np.array([fb.image_size], np.float32),
        }
        scores = np.asarray(self.model.run(feeds)['log_assignment'], np.float32)[0]
        inner = scores[:-1, :-1]
        idx, s = mutual_nearest(inner)
        p = np.exp(s)
        ok = p > self.filter_threshold
        idx = idx[ok]
        return Matches(np.stack([ia[idx[:, 0]], ib[idx[:, 1]]], axis=1), p[ok])

    def _kept(self, f: Features) -> np.ndarray:
        m = int(self.cfg.match_multiple)
        n = len(f)
        if m <= 1 or n <= m or n % m == 0:
            return np.arange(n)
        return np.sort(np.argsort(-f.scores, kind='stable')[: n - n % m])
