"""Global image descriptors for tile retrieval, and nearest-neighbour search over a gallery.

* :class:`OnnxGlobalDescriptor` -- any manifest model of kind ``global`` (the shipped
  EfficientNet-Lite0 + GeM, or a user's VPR model): resize to the declared input size, normalize as
  the manifest says, one L2-normalized vector per image.
* :class:`VladDescriptor` -- VLAD over XFeat dense features.  It needs no trained retrieval
  weights: its codebook is learned by k-means from the reference map's own tiles.

Every descriptor has a ``model_id`` that changes whenever its output would change (model
sha256, codebook hash), so a gallery cache can tell when it is stale.
"""
from __future__ import annotations

import hashlib
import logging
from dataclasses import dataclass
from typing import Iterable, Protocol, Sequence, runtime_checkable

import cv2
import numpy as np

from .features import to_tensor, validate_image
from .onnx_session import SessionSettings, open_model

log = logging.getLogger(__name__)

DEFAULT_GLOBAL = 'effnet_lite0_gem'
DENSE_MODEL = 'xfeat_dense'


@runtime_checkable
class GlobalDescriptor(Protocol):
    name: str
    dim: int
    model_id: str

    def describe(self, image: np.ndarray) -> np.ndarray: ...

    def describe_batch(self, images: Sequence[np.ndarray]) -> np.ndarray: ...


@dataclass(frozen=True)
class RetrievalConfig(SessionSettings):
    """The model session's settings (:class:`~anyvisloc_ros.core.onnx_session.SessionSettings`), and
    for VLAD: ``vlad_clusters`` (K), ``vlad_input_size`` (H, W) every image is resized to (one
    input shape: flat ORT memory),
    ``vlad_max_samples`` dense descriptors drawn for k-means, ``seed`` for k-means."""

    vlad_clusters: int = 64
    vlad_input_size: tuple[int, int] = (384, 384)
    vlad_max_samples: int = 100_000
    seed: int = 0

    def __post_init__(self):
        if int(self.vlad_clusters) < 2:
            raise ValueError(f"RetrievalConfig.vlad_clusters must be >= 2, got {self.vlad_clusters}")
        h, w = (int(v) for v in self.vlad_input_size)
        if h < 32 or w < 32 or h % 32 or w % 32:
            raise ValueError(f"RetrievalConfig.vlad_input_size must be multiples of 32 (>= 32), got {self.vlad_input_size}")
        object.__setattr__(self, 'vlad_input_size', (h, w))


def l2_normalize(x: np.ndarray, axis: int = -1) -> np.ndarray:
    x = np.asarray(x, np.float32)
    return x / np.maximum(np.linalg.norm(x, axis=axis, keepdims=True), 1e-12)


# --------------------------------------------------------------------------------------------
# ONNX global descriptor


@dataclass(frozen=True)
class GlobalPreprocess:
    """What a global model expects (manifest ``preprocess``): ``input_size`` (H, W); pixel values
    times ``scale`` (default 1/255), minus ``mean``, divided by ``std``; ``colour`` 'rgb' or 'bgr'."""

    input_size: tuple[int, int]
    mean: tuple[float, float, float] = (0.0, 0.0, 0.0)
    std: tuple[float, float, float] = (1.0, 1.0, 1.0)
    colour: str = 'rgb'
    scale: float = 1.0 / 255.0

    @classmethod
    def from_spec(cls, spec) -> GlobalPreprocess:
        pp = getattr(spec, 'preprocess', None) or {}
        get = pp.get if isinstance(pp, dict) else (lambda k, d=None: getattr(pp, k, d))
        name = getattr(spec, 'name', '?')
        size = get('input_size')
        if size is None or len(size) != 2:
            raise ValueError(f"global model '{name}': manifest preprocess.input_size must be [H, W], got {size!r}")
        mean = tuple(float(v) for v in (get('mean') or (0.0, 0.0, 0.0)))
        std = tuple(float(v) for v in (get('std') or (1.0, 1.0, 1.0)))
        colour = str(get('colour') or get('color') or 'rgb').lower()
        if len(mean) != 3 or len(std) != 3 or min(std) <= 0:
            raise ValueError(f"global model '{name}': preprocess mean/std must be 3 values, std > 0")
        if colour not in ('rgb', 'bgr'):
            raise ValueError(f"global model '{name}': preprocess.colour must be 'rgb' or 'bgr', got {colour!r}")
        scale = get('scale')
        if scale is None:
            # no declared scale: statistics written on the 0-255 scale mean raw pixel values
            scale = 1.0 if max(mean) > 1.5 or max(std) > 1.5 else 1.0 / 255.0
        if not float(scale) > 0:
            raise ValueError(f"global model '{name}': preprocess.scale must be > 0, got {scale!r}")
        return cls(input_size=(int(size[0]), int(size[1])), mean=mean, std=std, colour=colour,
                   scale=float(scale))

    def __call__(self, image: np.ndarray) -> np.ndarray:
        img = validate_image(image)
        h, w = self.input_size
        if img.shape[:2] != (h, w):
            shrink = img.shape[0] > h or img.shape[1] > w
            img = cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)
        if self.colour == 'bgr':
            img = img[:, :, ::-1]
        x = np.ascontiguousarray(img.transpose(2, 0, 1)[None], dtype=np.float32) * np.float32(self.scale)
        x -= np.asarray(self.mean, np.float32).reshape(1, 3, 1, 1)
        x /= np.asarray(self.std, np.float32).reshape(1, 3, 1, 1)
        return x


class OnnxGlobalDescriptor:
    """A manifest model of kind 'global': ``image`` [1, 3, H, W] -> ``descriptor`` [1, D]."""

    def __init__(self, model_name: str = DEFAULT_GLOBAL, cfg: RetrievalConfig | None = None):
        self.cfg = cfg or RetrievalConfig()
        self.model = open_model(model_name, self.cfg)
        spec = self.model.spec
        kind = getattr(spec, 'kind', 'global')
        if kind != 'global':
            raise ValueError(f"model '{model_name}' is of kind '{kind}', not a global descriptor")
        self.name = model_name
        self.preprocess = GlobalPreprocess.from_spec(spec)
        self.model_id = f"{model_name}:{getattr(spec, 'sha256', '') or 'unknown'}"
        dim = getattr(spec, 'descriptor_dim', None)
        self.dim = int(dim) if dim else int(self.describe(np.zeros((64, 64, 3), np.uint8)).shape[0])

    def describe(self, image: np.ndarray) -> np.ndarray:
        out = self.model.run({'image': self.preprocess(image)})['descriptor']
        d = np.asarray(out, np.float32).reshape(-1)
        return l2_normalize(d)  # re-normalize: a user model may not

    def describe_batch(self, images: Sequence[np.ndarray]) -> np.ndarray:
        # One image per run: the exported graphs have batch 1, and one shape keeps memory flat.
        out = [self.describe(im) for im in images]
        return np.stack(out) if out else np.zeros((0, getattr(self, 'dim', 0)), np.float32)


# --------------------------------------------------------------------------------------------
# VLAD over XFeat dense features


@dataclass(frozen=True)
class VladCodebook:
    """k-means centroids (K, D) of dense local descriptors."""

    centroids: np.ndarray

    def __post_init__(self):
        c = np.ascontiguousarray(self.centroids, dtype=np.float32)
        if c.ndim != 2 or c.shape[0] < 2 or not np.all(np.isfinite(c)):
            raise ValueError(f"VladCodebook: centroids must be a finite (K >= 2, D) array, got shape {c.shape}")
        object.__setattr__(self, 'centroids', c)

    @property
    def k(self) -> int:
        return int(self.centroids.shape[0])

    @property
    def dim(self) -> int:
        return int(self.centroids.shape[1])

    @property
    def fingerprint(self) -> str:
        return hashlib.sha256(self.centroids.tobytes()).hexdigest()[:16]

    def to_arrays(self, prefix: str = 'vlad_') -> dict[str, np.ndarray]:
        """Plain arrays for an npz cache (no pickle)."""
        return {prefix + 'centroids': self.centroids}

    @classmethod
    def from_arrays(cls, arrays, prefix: str = 'vlad_') -> VladCodebook:
        key = prefix + 'centroids'
        if key not in arrays:
            raise ValueError(f"VladCodebook: no '{key}' array in the cache")
        return cls(np.asarray(arrays[key]))


def vlad_aggregate(desc: np.ndarray, centroids: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """VLAD (Jegou 2010) with intra-normalization (Arandjelovic 2013), signed square root and L2.

    ``desc`` (M, D) local descriptors, ``centroids`` (K, D); returns (K*D,) float32.
    """
    desc = np.asarray(desc, np.float32)
    c = np.asarray(centroids, np.float32)
    K, D = c.shape
    if len(desc) == 0:
        return np.zeros(K * D, np.float32)
    # nearest centroid by Euclidean distance; |x|^2 is the same for every centroid
    assign = np.argmax(desc @ c.T - 0.5 * np.sum(c * c, axis=1), axis=1)
    w = np.ones(len(desc), np.float32) if weights is None else np.asarray(weights, np.float32).reshape(-1)
    v = np.zeros((K, D), np.float32)
    np.add.at(v, assign, (desc - c[assign]) * w[:, None])
    v = l2_normalize(v, axis=1)  # intra-normalization: no single bursty cluster dominates
    v = v.reshape(-1)
    v = np.sign(v) * np.sqrt(np.abs(v))
    return l2_normalize(v)


class VladDescriptor:
    """VLAD over ``xfeat_dense`` features (64-D per 8x8 cell), weighted by their reliability.

    Call :meth:`fit` on the map's tiles (or pass a saved :class:`VladCodebook`) before describing.
    """

    name = 'vlad'

    def __init__(self, cfg: RetrievalConfig | None = None, codebook: VladCodebook | None = None):
        self.cfg = cfg or RetrievalConfig()
        self.model = open_model(DENSE_MODEL, self.cfg)
        self.codebook = codebook
        self._dense_id = getattr(self.model.spec, 'sha256', '') or 'unknown'

    @property
    def dim(self) -> int:
        if self.codebook is None:
            return int(self.cfg.vlad_clusters) * 64  # xfeat_dense features are 64-D
        return self.codebook.k * self.codebook.dim

    @property
    def model_id(self) -> str:
        cb = self.codebook.fingerprint if self.codebook else 'unfitted'
        k = self.codebook.k if self.codebook else int(self.cfg.vlad_clusters)
        return f"vlad:{DENSE_MODEL}:{self._dense_id}:k{k}:{cb}"

    def dense(self, image: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Dense descriptors (M, 64) and reliabilities (M,) of an image resized to the fixed size."""
        img = validate_image(image)
        h, w = self.cfg.vlad_input_size
        if img.shape[:2] != (h, w):
            img = cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA)
        out = self.model.run({'image': to_tensor(img)})
        feats = np.asarray(out['features'], np.float32)[0]          # (64, h/8, w/8)
        rel = np.asarray(out['reliability'], np.float32).reshape(-1)  # (h/8 * w/8,)
        desc = feats.reshape(feats.shape[0], -1).T
        return l2_normalize(desc), rel

    def fit(self, images: Iterable[np.ndarray], k: int | None = None) -> VladCodebook:
        """Learn the codebook by k-means (k-means++ seeding) on dense features of ``images``."""
        k = int(k or self.cfg.vlad_clusters)
        rng = np.random.default_rng(self.cfg.seed)
        chunks = [self.dense(im)[0] for im in images]
        if not chunks:
            raise ValueError("VladDescriptor.fit: no images given")
        X = np.concatenate(chunks)
        if len(X) > self.cfg.vlad_max_samples:
            X = X[rng.choice(len(X), self.cfg.vlad_max_samples, replace=False)]
        if len(X) < k:
            raise ValueError(f"VladDescriptor.fit: {len(X)} descriptors are too few for {k} clusters")
        cv2.setRNGSeed(int(self.cfg.seed))
        crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 50, 1e-4)
        _, _, centres = cv2.kmeans(np.ascontiguousarray(X, np.float32), k, None, crit, 1, cv2.KMEANS_PP_CENTERS)
        self.codebook = VladCodebook(centres)
        return self.codebook

    def describe(self, image: np.ndarray) -> np.ndarray:
        if self.codebook is None:
            raise RuntimeError("VladDescriptor has no codebook: call fit(tiles) or pass codebook=")
        desc, rel = self.dense(image)
        return vlad_aggregate(desc, self.codebook.centroids, np.clip(rel, 0.0, None))

    def describe_batch(self, images: Sequence[np.ndarray]) -> np.ndarray:
        out = [self.describe(im) for im in images]
        return np.stack(out) if out else np.zeros((0, self.dim), np.float32)


# --------------------------------------------------------------------------------------------
# factory and search


def create_descriptor(name: str = 'effnet_gem', cfg: RetrievalConfig | None = None,
                      codebook: VladCodebook | None = None) -> GlobalDescriptor:
    """'effnet_gem' (default), 'vlad' (optionally with a saved codebook), or any manifest model of
    kind 'global'.  A missing model raises ModelError telling to run ``anyvisloc export-models``."""
    cfg = cfg or RetrievalConfig()
    key = name.strip()
    if key.lower() in ('effnet_gem', 'effnet', DEFAULT_GLOBAL):
        return OnnxGlobalDescriptor(DEFAULT_GLOBAL, cfg)
    if key.lower() == 'vlad':
        return VladDescriptor(cfg, codebook)
    return OnnxGlobalDescriptor(key, cfg)


def search(query: np.ndarray, db: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Top-``k`` rows of ``db`` (N, D) by cosine similarity to ``query`` (D,), best first.

    Both are expected L2-normalized (then a dot product is the cosine).  Returns
    (indices int64 (min(k, N),), similarities float32).
    """
    q = np.asarray(query, np.float32).reshape(-1)
    db = np.asarray(db, np.float32)
    if db.ndim != 2:
        raise ValueError(f"search: db must be (N, D), got shape {db.shape}")
    if db.shape[1] != q.shape[0]:
        raise ValueError(f"search: query has {q.shape[0]} dims but db has {db.shape[1]}")
    if int(k) < 1:
        raise ValueError(f"search: k must be >= 1, got {k}")
    n = db.shape[0]
    if n == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.float32)
    sims = db @ q
    k = min(int(k), n)
    if k < n:
        top = np.argpartition(-sims, k - 1)[:k]
    else:
        top = np.arange(n)
    order = top[np.argsort(-sims[top], kind='stable')]
    return order.astype(np.int64), sims[order].astype(np.float32)
