"""Local features and matchers behind one small interface.

An :class:`Extractor` turns an RGB image into :class:`Features`; a :class:`Matcher` turns two
``Features`` into :class:`Matches`.  Implementations:

* ONNX XFeat (``xfeat``, 2048 or 4096 keypoints) and ALIKED (``aliked_n16rot``, ``aliked_t16``),
  models exported by ``anyvisloc export-models`` and opened through :mod:`core.onnx_models`;
* OpenCV SIFT (RootSIFT descriptors) and ORB;
* matchers: mutual nearest neighbour (``mnn``, numpy), the ratio test (``ratio``, SIFT),
  Hamming cross-check (``hamming``, ORB), and the ONNX LightGlue family (``lighterglue`` for XFeat,
  ``lightglue`` for ALIKED).

Keypoints are always in pixels of the ORIGINAL image (OpenCV pixel-centre convention), whatever
resizing and padding happened inside.  DESIGN section 6: onnxruntime's CPU arena grows with every
new input shape, so ONNX inputs are padded to a small fixed set of bucket sizes.
"""
from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol, runtime_checkable

import cv2
import numpy as np

log = logging.getLogger(__name__)

MIN_IMAGE_SIDE = 32

#: Canvas sides an ONNX input is padded up to (each a multiple of 32).  Few sides -> few distinct
#: input shapes -> the onnxruntime arena stops growing after the first frames.
DEFAULT_BUCKETS = (256, 384, 512, 640, 768, 1024, 1280, 1536, 2048, 2560, 3072, 4096)

#: How :func:`prepare` fits an image to its canvas; part of every ONNX extractor's model id, so
#: cached tile features made another way are rebuilt.
PREPROCESSING = 'fill-reflect'

EXTRACTOR_NAMES = ('xfeat', 'aliked_n16rot', 'aliked_t16', 'sift', 'orb')
MATCHER_NAMES = ('mnn', 'lighterglue', 'lightglue', 'ratio', 'hamming')


# --------------------------------------------------------------------------------------------
# data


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
class FeatureConfig:
    """Settings shared by every extractor and matcher.

    * ``provider`` / ``threads``: onnxruntime execution provider ('cpu', 'cuda', 'tensorrt') and
      intra-op threads (0 = onnxruntime's default); a missing GPU provider falls back to CPU
      with a warning (handled in :mod:`core.onnx_models`).
    * ``max_size``: the longest image side is resized down to this before extraction (None: never).
    * ``top_k``: keypoints kept per image (None: the model's own; 4096 for SIFT and ORB).
    * ``buckets``: canvas sides ONNX inputs are zero-padded up to (memory stays flat, DESIGN 6).
    * ``min_similarity``: MNN drops pairs whose cosine similarity is below this.
    * ``ratio``: Lowe ratio for ``ratio`` (SIFT) and ``hamming`` (ORB); 1.0 disables it.
    * ``filter_threshold``: LightGlue match confidence; None takes the manifest's value.
    * ``match_multiple``: LightGlue-family matchers get keypoint counts truncated to a multiple
      of this (lowest scores dropped), which bounds the number of distinct matcher input shapes.
      1 (default) feeds every keypoint: core.onnx_models runs without the CPU arena, so varying
      keypoint counts do not grow memory; raise it for providers that keep per-shape state (TensorRT).
    """

    provider: str = 'cpu'
    threads: int = 0
    max_size: int | None = 1024
    top_k: int | None = None
    models_dir: str | Path | None = None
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


# --------------------------------------------------------------------------------------------
# protocols


@runtime_checkable
class Extractor(Protocol):
    name: str

    def extract(self, image: np.ndarray) -> Features: ...


@runtime_checkable
class Matcher(Protocol):
    name: str

    def match(self, a: Features, b: Features) -> Matches: ...


# --------------------------------------------------------------------------------------------
# image preprocessing


def validate_image(image) -> np.ndarray:
    """Check an RGB image and return it as a C-contiguous uint8 (H, W, 3) array.

    Grayscale (H, W) or (H, W, 1) is expanded to three channels.  Raises ValueError naming the
    problem for a wrong dtype, channel count, an empty or too small (< 32 px) image.
    """
    if image is None:
        raise ValueError("image is None")
    a = np.asarray(image)
    if a.dtype != np.uint8:
        raise ValueError(f"image must be uint8 RGB, got dtype {a.dtype} (convert with "
                         f"np.clip(img * 255, 0, 255).astype(np.uint8) for [0, 1] floats)")
    if a.size == 0:
        raise ValueError(f"image is empty (shape {a.shape})")
    if a.ndim == 3 and a.shape[2] == 1:
        a = a[:, :, 0]
    if a.ndim == 2:
        a = np.repeat(a[:, :, None], 3, axis=2)
    if a.ndim != 3 or a.shape[2] != 3:
        ch = a.shape[2] if a.ndim == 3 else None
        raise ValueError(f"image must be (H, W, 3) RGB or (H, W) grayscale, got shape {a.shape}"
                         + (f" ({ch} channels; drop alpha with image[..., :3])" if ch == 4 else ""))
    h, w = a.shape[:2]
    if min(h, w) < MIN_IMAGE_SIDE:
        raise ValueError(f"image is too small ({w}x{h} px); both sides must be >= {MIN_IMAGE_SIDE} px")
    return np.ascontiguousarray(a)


def bucket_side(n: int, buckets: tuple[int, ...] = DEFAULT_BUCKETS) -> int:
    """Smallest bucket >= n; beyond the largest bucket, the next multiple of 512."""
    for b in buckets:
        if b >= n:
            return b
    return int(-(-n // 512) * 512)


@dataclass(frozen=True)
class Prepared:
    """An image fitted to a network's canvas (see :func:`prepare`), and the map back to original pixels."""

    canvas: np.ndarray          # (Hc, Wc, 3) uint8, content in the top-left corner
    content_size: tuple[int, int]  # (w, h) of the resized content inside the canvas
    scale: tuple[float, float]  # (sx, sy): resized = (orig + 0.5) * s - 0.5
    original_size: tuple[int, int]

    def to_original(self, xy: np.ndarray) -> np.ndarray:
        s = np.asarray(self.scale, dtype=np.float32)
        return ((np.asarray(xy, dtype=np.float32) + 0.5) / s - 0.5).astype(np.float32)

    def inside(self, xy: np.ndarray) -> np.ndarray:
        """Keypoints on the content, not on the padding."""
        w, h = self.content_size
        return (xy[:, 0] >= -0.5) & (xy[:, 1] >= -0.5) & (xy[:, 0] <= w - 0.5) & (xy[:, 1] <= h - 0.5)


def resize_for(image: np.ndarray, max_size: int | None) -> tuple[np.ndarray, tuple[float, float]]:
    """Resize so the longest side is at most ``max_size``; returns the image and (sx, sy)."""
    h, w = image.shape[:2]
    if max_size is None or max(h, w) <= max_size:
        return image, (1.0, 1.0)
    s = max_size / max(h, w)
    nw, nh = max(MIN_IMAGE_SIDE, int(round(w * s))), max(MIN_IMAGE_SIDE, int(round(h * s)))
    out = cv2.resize(image, (nw, nh), interpolation=cv2.INTER_AREA)
    return out, (nw / w, nh / h)


def prepare(image: np.ndarray, max_size: int | None, buckets: tuple[int, ...] = DEFAULT_BUCKETS) -> Prepared:
    """Fit the image to bucketed sides (multiples of 32): shrink it so the longest side is at most
    ``max_size``, or enlarge it so the longest side fills its bucket (never beyond ``max_size``),
    then pad the rest of the canvas with the image's own reflection.

    Why not zero padding: XFeat instance-normalizes its input over the whole canvas, so a black
    margin flattens the content's contrast and its keypoints fall below the detection threshold:
    a 160-px crop of the test texture padded to 256 gave 465 keypoints against 1464 filled, and
    132 against 1489 at a quarter of the contrast (a one-off check; the low map levels' tiles are
    that small, docs/benchmarks.md).  Keypoints on the padding are dropped (``Prepared.inside``)."""
    img = validate_image(image)
    h0, w0 = img.shape[:2]
    res, scale = resize_for(img, max_size)
    h, w = res.shape[:2]
    target = bucket_side(max(h, w), buckets)
    if max_size is not None:
        target = min(target, int(max_size))
    if target > max(h, w):
        s = target / max(h, w)
        nw, nh = max(MIN_IMAGE_SIDE, int(round(w * s))), max(MIN_IMAGE_SIDE, int(round(h * s)))
        res = cv2.resize(res, (nw, nh), interpolation=cv2.INTER_CUBIC)
        scale = (scale[0] * nw / w, scale[1] * nh / h)
        h, w = nh, nw
    H, W = bucket_side(h, buckets), bucket_side(w, buckets)
    canvas = cv2.copyMakeBorder(res, 0, H - h, 0, W - w, cv2.BORDER_REFLECT_101) if (H, W) != (h, w) else res
    return Prepared(canvas=np.ascontiguousarray(canvas), content_size=(w, h), scale=scale, original_size=(w0, h0))


def to_tensor(rgb: np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8 -> (1, 3, H, W) float32 in [0, 1]."""
    return np.ascontiguousarray(rgb.transpose(2, 0, 1)[None], dtype=np.float32) * np.float32(1.0 / 255.0)


# --------------------------------------------------------------------------------------------
# ONNX extractors


def _family(model_name: str) -> str:
    """Descriptor family of an extractor model: xfeat_2048 and xfeat_4096 share one space."""
    return 'xfeat' if model_name.startswith('xfeat') else model_name


def _open(name: str, cfg: FeatureConfig):
    from . import onnx_models  # lazy: the classical parts work without onnx models present
    return onnx_models.open_model(name, models_dir=cfg.models_dir, provider=cfg.provider, threads=cfg.threads)


class OnnxExtractor:
    """Keypoint extractor from an ONNX graph with the fixed contract:
    ``image`` [1, 3, H, W] RGB [0, 1] -> ``keypoints`` [N, 2], ``scores`` [N], ``descriptors`` [N, D]."""

    def __init__(self, model_name: str, cfg: FeatureConfig | None = None):
        self.cfg = cfg or FeatureConfig()
        self.model = _open(model_name, self.cfg)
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


# --------------------------------------------------------------------------------------------
# OpenCV extractors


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


# --------------------------------------------------------------------------------------------
# matchers


def _check_pair(matcher: str, a: Features, b: Features, kinds: tuple[str, ...] | None = None,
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
        _check_pair(self.name, a, b)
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
        _check_pair(self.name, a, b)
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
        _check_pair(self.name, a, b, binary=True)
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


class OnnxLightGlueMatcher:
    """LightGlue-family ONNX matcher (LighterGlue for XFeat, LightGlue for ALIKED).

    The graph returns LightGlue's log-assignment with dustbins; matches are the mutual arg-max
    of the inner matrix whose probability exceeds ``filter_threshold`` (LightGlue's own rule).
    """

    def __init__(self, name: str, model_name: str, cfg: FeatureConfig | None = None):
        self.cfg = cfg or FeatureConfig()
        self.name = name
        self.model = _open(model_name, self.cfg)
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
        _check_pair(self.name, a, b, kinds=self.kinds)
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


# --------------------------------------------------------------------------------------------
# factories


def _xfeat_model(top_k: int | None) -> str:
    if top_k is None or top_k > 2048:
        return 'xfeat_4096'
    return 'xfeat_2048'


def create_extractor(name: str, cfg: FeatureConfig | None = None) -> Extractor:
    """'xfeat' (2048 or 4096 keypoints by ``cfg.top_k``), 'aliked_n16rot', 'aliked_t16', 'sift',
    'orb', or the name of any manifest extractor.  A missing ONNX model raises ModelError."""
    cfg = cfg or FeatureConfig()
    key = name.strip().lower()
    if key == 'sift':
        return SiftExtractor(cfg)
    if key == 'orb':
        return OrbExtractor(cfg)
    if key == 'xfeat':
        return OnnxExtractor(_xfeat_model(cfg.top_k), cfg)
    if key.startswith(('xfeat_', 'aliked')):
        return OnnxExtractor(key, cfg)
    raise ValueError(f"unknown extractor '{name}'; choose one of {', '.join(EXTRACTOR_NAMES)}")


def create_matcher(name: str, cfg: FeatureConfig | None = None) -> Matcher:
    """'mnn', 'ratio' (SIFT), 'hamming' (ORB), 'lighterglue' (XFeat) or 'lightglue' (ALIKED)."""
    cfg = cfg or FeatureConfig()
    key = name.strip().lower()
    if key == 'mnn':
        return MnnMatcher(cfg)
    if key == 'ratio':
        return RatioMatcher(cfg)
    if key == 'hamming':
        return HammingMatcher(cfg)
    if key == 'lighterglue':
        return OnnxLightGlueMatcher('lighterglue', 'lighterglue', cfg)
    if key in ('lightglue', 'aliked_lightglue'):
        return OnnxLightGlueMatcher('lightglue', 'aliked_lightglue', cfg)
    raise ValueError(f"unknown matcher '{name}'; choose one of {', '.join(MATCHER_NAMES)}")


def default_matcher_for(extractor: str) -> str:
    """The matcher that suits an extractor when none is named."""
    key = extractor.strip().lower()
    if key == 'sift':
        return 'ratio'
    if key == 'orb':
        return 'hamming'
    return 'mnn'
