"""What the benchmarks share: test images and the machine a figure was measured on."""
from __future__ import annotations

import datetime as _dt
import os
import platform
import subprocess
import sys
import tempfile
from pathlib import Path

import cv2
import numpy as np
import onnxruntime

from anyvisloc_ros.data.synthetic import town
from anyvisloc_ros.tools.common.report import json_text, write_json

__all__ = ['bench_image', 'emit_json', 'load_average', 'machine_info', 'procedural_texture', 'second_view',
           'town_image']


def procedural_texture(width: int, height: int, seed: int = 0) -> np.ndarray:
    """An aerial-looking RGB uint8 texture (fields, roofs, roads, trees, fine grain).

    Corner-rich, so every detector fills its keypoint budget; the fallback when the town
    generator fails, and the tests' quick texture.
    """
    rng = np.random.default_rng(seed)
    img = np.zeros((height, width, 3), np.float32)
    for octave in range(1, 7):  # value noise: fields and soil at several scales
        c = 2 ** octave + 1
        n = rng.random((c, max(2, c * width // height + 1), 3)).astype(np.float32)
        img += cv2.resize(n, (width, height), interpolation=cv2.INTER_CUBIC) * (0.6 ** octave)
    img = (img - img.min()) / max(float(np.ptp(img)), 1e-6) * 140 + 40
    img += rng.normal(0, 6, img.shape).astype(np.float32)  # grain
    img = np.clip(img, 0, 255).astype(np.uint8)
    area = width * height
    for _ in range((width + height) // 60):  # roads
        p = rng.integers(0, [width, height], size=(2, 2))
        cv2.line(img, (int(p[0, 0]), int(p[0, 1])), (int(p[1, 0]), int(p[1, 1])), (90, 90, 95),
                 int(rng.integers(2, 7)), cv2.LINE_AA)
    for _ in range(area // 3000):  # roofs
        cx, cy = rng.integers(0, width), rng.integers(0, height)
        w, h = rng.integers(6, 40, size=2)
        box = cv2.boxPoints(((float(cx), float(cy)), (float(w), float(h)), float(rng.uniform(0, 180))))
        box = box.astype(np.int32)
        col = tuple(int(v) for v in rng.integers(0, 256, 3))
        cv2.fillPoly(img, [box], col, cv2.LINE_AA)
        cv2.polylines(img, [box], True, tuple(int(v * 0.5) for v in col), 1, cv2.LINE_AA)
    for _ in range(area // 900):  # trees
        c = (int(rng.integers(0, width)), int(rng.integers(0, height)))
        g = (int(rng.integers(20, 60)), int(rng.integers(70, 130)), int(rng.integers(20, 50)))
        cv2.circle(img, c, int(rng.integers(2, 6)), g, -1, cv2.LINE_AA)
    for _ in range(area // 1500):  # cars, sheds: small high-contrast blobs
        c = (int(rng.integers(0, width)), int(rng.integers(0, height)))
        col = tuple(int(v) for v in rng.integers(0, 256, 3))
        cv2.rectangle(img, c, (c[0] + int(rng.integers(2, 5)), c[1] + int(rng.integers(2, 5))), col, -1)
    return img


def town_image(width: int, height: int, seed: int = 0) -> np.ndarray | None:
    """The centre of a synthetic town's aerial orthophoto, or None when the generator fails."""
    side = int(max(width, height) * 1.25) // 32 * 32 + 32
    try:
        with tempfile.TemporaryDirectory(prefix='anyvisloc_bench_') as tmp:
            scene = Path(town.generate_town(town.TownSpec(seed=seed, size_px=side), Path(tmp)))
            bgr = cv2.imread(str(scene / 'aerial_map.png'), cv2.IMREAD_COLOR)
    except Exception as e:  # a generator bug must not stop the benchmark; say so and fall back
        print(f"bench: synthetic town unavailable ({type(e).__name__}: {e}); using a procedural texture",
              file=sys.stderr)
        return None
    if bgr is None or bgr.shape[0] < height or bgr.shape[1] < width:
        return None
    y0, x0 = (bgr.shape[0] - height) // 2, (bgr.shape[1] - width) // 2
    return np.ascontiguousarray(bgr[y0:y0 + height, x0:x0 + width, ::-1])


def bench_image(width: int, height: int, seed: int = 0, source: str = 'auto') -> tuple[np.ndarray, str]:
    """(image, where it came from): the town when available (``source`` auto/town), else a texture."""
    if source in ('auto', 'town'):
        img = town_image(width, height, seed)
        if img is not None:
            return img, 'synthetic town'
        if source == 'town':
            raise RuntimeError("the synthetic town generator failed (see above)")
    return procedural_texture(width, height, seed), 'procedural texture'


def second_view(image: np.ndarray, angle_deg: float = 10.0, scale: float = 0.95) -> np.ndarray:
    """A rotated, slightly zoomed copy: a realistic partner for matcher timing."""
    h, w = image.shape[:2]
    M = cv2.getRotationMatrix2D(((w - 1) / 2, (h - 1) / 2), angle_deg, scale)
    return cv2.warpAffine(image, M, (w, h), borderMode=cv2.BORDER_REFLECT)


def machine_info(threads: int) -> dict:
    cpu = platform.processor() or platform.machine()
    try:
        out = subprocess.run(['lscpu'], capture_output=True, text=True, timeout=5).stdout
        for line in out.splitlines():
            if line.lower().startswith('model name'):
                cpu = line.split(':', 1)[1].strip()
    except (OSError, subprocess.SubprocessError):
        pass
    return {
        'cpu': cpu, 'cores': os.cpu_count(), 'threads': threads, 'python': platform.python_version(),
        'onnxruntime': onnxruntime.__version__, 'opencv': cv2.__version__, 'numpy': np.__version__,
        'date': _dt.datetime.now(_dt.timezone.utc).strftime('%Y-%m-%d %H:%M UTC'),
        # a shared machine's load inflates every figure: record it beside them
        'load_average_start': load_average(),
    }


def emit_json(out: dict, path: str | None, saved: dict | None = None) -> None:
    """Print a benchmark's figures as JSON and, with ``path``, write them there (``saved``, when
    given, is what the file gets instead: e.g. the figures plus a full trace)."""
    print(json_text(out))
    if path:
        write_json(Path(path), out if saved is None else saved)


def load_average() -> list[float] | None:
    try:
        return [round(v, 2) for v in os.getloadavg()]
    except (AttributeError, OSError):
        return None
