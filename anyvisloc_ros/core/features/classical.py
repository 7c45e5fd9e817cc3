"""OpenCV extractors: SIFT (RootSIFT descriptors) and ORB (binary)."""
from __future__ import annotations

import cv2
import numpy as np

from anyvisloc_ros.core.features.image import resize_for, validate_image
from anyvisloc_ros.core.features.types import FeatureConfig, Features


def _cv_keypoints(kps, prep_scale: tuple[float, float]) -> tuple[np.ndarray, np.ndarray]:
    if not kps:
        return np.zeros((0, 2), np.float32), np.zeros(0, np.float32)
    xy = np.array([k.pt for k in kps], np.float32)
    resp = np.array([k.response for k in kps], np.float32)
    s = np.asarray(prep_scale, np.float32)
    return ((xy + 0.5) / s - 0.5).astype(np.float32), resp


class _OpenCVExtractor:
    """Shared body of the OpenCV detectors: resize cap, grey conversion, keypoints back to the
    original pixels, and the ``top_k`` cap (OpenCV may return a few more than asked, on ties)."""

    name = kind = ''
    empty = np.zeros((0, 0), np.float32)

    def __init__(self, cfg: FeatureConfig | None = None):
        self.cfg = cfg or FeatureConfig()
        self.top_k = int(self.cfg.top_k or 4096)
        self._cv = self._create()

    def _create(self):
        raise NotImplementedError

    def _descriptors(self, desc: np.ndarray) -> np.ndarray:
        return desc

    @property
    def model_id(self) -> str:
        return f"{self.name}:opencv{cv2.__version__}:max{self.cfg.max_size}:k{self.top_k}"

    def extract(self, image: np.ndarray) -> Features:
        img = validate_image(image)
        res, scale = resize_for(img, self.cfg.max_size)
        kps, desc = self._cv.detectAndCompute(cv2.cvtColor(res, cv2.COLOR_RGB2GRAY), None)
        xy, resp = _cv_keypoints(kps, scale)
        desc = self.empty if desc is None or not len(xy) else self._descriptors(desc)
        h, w = img.shape[:2]
        return Features(xy, resp, desc, (w, h), self.kind).top(self.top_k)


class SiftExtractor(_OpenCVExtractor):
    """OpenCV SIFT with RootSIFT descriptors (L1-normalize, square root: Arandjelovic 2012)."""

    name = kind = 'sift'
    empty = np.zeros((0, 128), np.float32)

    def _create(self):
        return cv2.SIFT_create(nfeatures=self.top_k)

    def _descriptors(self, desc: np.ndarray) -> np.ndarray:
        desc = desc.astype(np.float32)
        desc /= np.maximum(desc.sum(axis=1, keepdims=True), 1e-12)
        return np.sqrt(desc)  # unit L2 norm by construction, so dot products are cosines


class OrbExtractor(_OpenCVExtractor):
    """OpenCV ORB (binary 256-bit descriptors, uint8 (N, 32)); rotation invariant and fast."""

    name = kind = 'orb'
    empty = np.zeros((0, 32), np.uint8)

    def _create(self):
        return cv2.ORB_create(nfeatures=self.top_k, fastThreshold=int(self.cfg.orb_fast_threshold))
