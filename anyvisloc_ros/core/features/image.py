"""Image checks and the fitting of an image to an ONNX network's canvas."""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from anyvisloc_ros.core.features.types import DEFAULT_BUCKETS, MIN_IMAGE_SIDE

#: How :func:`prepare` fits an image to its canvas; part of every ONNX extractor's model id, so
#: cached tile features made another way are rebuilt.
PREPROCESSING = 'fill-reflect'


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
