"""Shared test helpers (not a test module)."""
from __future__ import annotations

import cv2
import numpy as np


class ThumbnailDescriptor:
    """Global descriptor for tests: the image in grey, area-resized to side x side, zero-mean, L2-normalized."""

    name = 'thumbnail'

    def __init__(self, side: int = 16, model_id: str | None = None):
        self.side = side
        self.dim = side * side
        self.model_id = model_id or f"thumbnail:{side}"
        self.calls = 0   # images described, to tell a cache load from a rebuild

    def describe(self, image: np.ndarray) -> np.ndarray:
        self.calls += 1
        g = cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_RGB2GRAY)
        v = cv2.resize(g, (self.side, self.side), interpolation=cv2.INTER_AREA).astype(np.float32).ravel()
        v -= v.mean()
        return v / max(float(np.linalg.norm(v)), 1e-6)

    def describe_batch(self, images) -> np.ndarray:
        if not len(images):
            return np.zeros((0, self.dim), np.float32)
        return np.stack([self.describe(im) for im in images])
