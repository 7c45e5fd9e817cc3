"""The ``~/debug_image`` picture: the query with the PnP inliers drawn."""
from __future__ import annotations

import cv2
import numpy as np

from anyvisloc_ros.core.localizer import Result


def draw_debug(rgb: np.ndarray, result: Result | None, text: str = '') -> np.ndarray:
    """The query with the PnP inliers drawn (green on a FIX, red on a NO_FIX) and a status line."""
    img = np.ascontiguousarray(rgb, dtype=np.uint8).copy()
    colour = (0, 255, 0) if result is not None and result.ok else (255, 64, 64)
    if result is not None and result.inliers_uv is not None:
        for u, v in np.asarray(result.inliers_uv).reshape(-1, 2):
            cv2.circle(img, (int(round(u)), int(round(v))), 3, colour, 1, cv2.LINE_AA)
    if result is not None and not text:
        text = 'FIX' if result.ok else f"NO_FIX {result.reason.value if result.reason else ''}"
        text += f"  inliers {result.n_inliers}"
    cv2.putText(img, text, (8, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.5, colour, 1, cv2.LINE_AA)
    return img
