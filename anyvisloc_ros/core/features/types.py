"""What extractors and matchers hand over: :class:`Features`, :class:`Matches`, their settings
(:class:`FeatureConfig`) and the two protocols.

Keypoints are always in pixels of the ORIGINAL image (OpenCV pixel-centre convention), whatever
resizing and padding happened inside.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

from anyvisloc_ros.core.onnx_session import SessionSettings

MIN_IMAGE_SIDE = 32

#: Canvas sides an ONNX input is padded up to (each a multiple of 32).  Few sides -> few distinct
#: input shapes -> the onnxruntime arena stops growing after the first frames (docs/design.md,
#: Matching).
DEFAULT_BUCKETS = (256, 384, 512, 640, 768, 1024, 1280, 1536, 2048, 2560, 3072, 4096)


@dataclass(frozen=True)
class Features:
    """Keypoints (N, 2) float32 in original-image pixels, scores (N,), descriptors (N, D).

    ``descriptors`` are float32 L2-normalized, or uint8 (packed binary) for ORB.  ``kind`` names the
    descriptor family (``xfeat``, ``aliked_n16rot``, ``sift``, ``orb`` ...) so that a matcher can
    refuse features from a foreign descriptor space.  ``image_size`` is (width, height).
    """

    keypoints: np.ndarray
    scores: np.ndarray
    descriptors: np.ndarray
    image_size: tuple[int, int]
    kind: str

    def __post_init__(self):
        kp = np.ascontiguousarray(self.keypoints, dtype=np.float32).reshape(-1, 2)
        sc = np.ascontiguousarray(self.scores, dtype=np.float32).reshape(-1)
        d = np.asarray(self.descriptors)
        if d.dtype != np.uint8:
            d = d.astype(np.float32, copy=False)
        if d.ndim != 2:
            raise ValueError(f"Features: descriptors must be (N, D), got shape {d.shape}")
        d = np.ascontiguousarray(d)
        if len(sc) != len(kp) or len(d) != len(kp):
            raise ValueError(f"Features: {len(kp)} keypoints but {len(sc)} scores and {len(d)} descriptors")
        w, h = (int(v) for v in self.image_size)
        object.__setattr__(self, 'keypoints', kp)
        object.__setattr__(self, 'scores', sc)
        object.__setattr__(self, 'descriptors', d)
        object.__setattr__(self, 'image_size', (w, h))

    def __len__(self) -> int:
        return len(self.keypoints)

    @property
    def dim(self) -> int:
        return int(self.descriptors.shape[1]) if self.descriptors.ndim == 2 else 0

    def top(self, k: int) -> Features:
        """The ``k`` highest-scoring keypoints (all of them if there are fewer), in score order."""
        if k >= len(self):
            return self
        keep = np.argsort(-self.scores, kind='stable')[:k]
        return self.subset(keep)

    def subset(self, idx: np.ndarray) -> Features:
        return Features(self.keypoints[idx], self.scores[idx], self.descriptors[idx], self.image_size, self.kind)


@dataclass(frozen=True)
class Matches:
    """``idx`` (M, 2) int64: index into the first and the second ``Features``; ``scores`` (M,)."""

    idx: np.ndarray
    scores: np.ndarray

    def __post_init__(self):
        idx = np.ascontiguousarray(self.idx, dtype=np.int64).reshape(-1, 2)
        sc = np.ascontiguousarray(self.scores, dtype=np.float32).reshape(-1)
        if len(sc) != len(idx):
            raise ValueError(f"Matches: {len(idx)} index pairs but {len(sc)} scores")
        object.__setattr__(self, 'idx', idx)
        object.__setattr__(self, 'scores', sc)

    def __len__(self) -> int:
        return len(self.idx)

    @classmethod
    def empty(cls) -> Matches:
        return cls(np.zeros((0, 2), np.int64), np.zeros(0, np.float32))

    def points(self, a: Features, b: Features) -> tuple[np.ndarray, np.ndarray]:
        """Matched keypoint coordinates ((M, 2) in a, (M, 2) in b)."""
        return a.keypoints[self.idx[:, 0]], b.keypoints[self.idx[:, 1]]


@dataclass(frozen=True)
class FeatureConfig(SessionSettings):
    """Settings shared by every extractor and matcher; the ONNX ones open their models with the
    :class:`~anyvisloc_ros.core.onnx_session.SessionSettings` fields.
    * ``max_size``: the longest image side is resized down to this before extraction (None: never).
    * ``top_k``: keypoints kept per image (None: the model's own; 4096 for SIFT and ORB).
    * ``buckets``: canvas sides ONNX inputs are zero-padded up to (memory stays flat, docs/design.md, Matching).
    * ``min_similarity``: MNN drops pairs whose cosine similarity is below this.
    * ``ratio``: Lowe ratio for ``ratio`` (SIFT) and ``hamming`` (ORB); 1.0 disables it.
    * ``filter_threshold``: LightGlue match confidence; None takes the manifest's value.
    * ``match_multiple``: LightGlue-family matchers get keypoint counts truncated to a multiple
      of this (lowest scores dropped), which bounds the number of distinct matcher input shapes.
      1 (default) feeds every keypoint: core.onnx_session runs without the CPU arena, so varying
      keypoint counts do not grow memory; raise it for providers that keep per-shape state (TensorRT).
    """

    max_size: int | None = 1024
    top_k: int | None = None
    buckets: tuple[int, ...] = DEFAULT_BUCKETS
    min_similarity: float = 0.0
    ratio: float = 0.8
    filter_threshold: float | None = None
    match_multiple: int = 1
    orb_fast_threshold: int = 10

    def __post_init__(self):
        if self.max_size is not None and int(self.max_size) < MIN_IMAGE_SIDE:
            raise ValueError(f"FeatureConfig.max_size must be >= {MIN_IMAGE_SIDE} or None, got {self.max_size}")
        if self.top_k is not None and int(self.top_k) <= 0:
            raise ValueError(f"FeatureConfig.top_k must be positive or None, got {self.top_k}")
        b = tuple(sorted(int(v) for v in self.buckets))
        if not b or any(v <= 0 or v % 32 for v in b):
            raise ValueError(f"FeatureConfig.buckets must be positive multiples of 32, got {self.buckets}")
        object.__setattr__(self, 'buckets', b)
        if not 0.0 < float(self.ratio) <= 1.0:
            raise ValueError(f"FeatureConfig.ratio must be in (0, 1], got {self.ratio}")
        if int(self.match_multiple) < 1:
            raise ValueError(f"FeatureConfig.match_multiple must be >= 1, got {self.match_multiple}")




@runtime_checkable
class Extractor(Protocol):
    name: str

    def extract(self, image: np.ndarray) -> Features: ...


@runtime_checkable
class Matcher(Protocol):
    name: str

    def match(self, a: Features, b: Features) -> Matches: ...
