"""``anyvisloc bench`` -- benchmarks.

``anyvisloc bench models`` times every extractor and matcher (median after warm-up) at several
image sizes and keypoint budgets, ONNX models beside SIFT and ORB in the same run, prints a
markdown table and writes JSON (``--out``).

Other benchmarks plug in through :data:`BENCHMARKS`: name -> module path; the module defines
``configure(parser)`` and ``run(args) -> int`` (``models`` lives in this module).
"""
from __future__ import annotations

import argparse
import datetime as _dt
import importlib
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Callable

import cv2
import numpy as np

#: benchmark name -> (module, help).  A module that is not there yet makes its benchmark
#: report "not available" instead of breaking the others.
BENCHMARKS: dict[str, tuple[str, str]] = {
    'models': (__name__ + ':models', 'latency of each extractor and matcher'),
    'localizer': ('anyvisloc_ros.tools.bench_localizer', 'end-to-end localizer latency and accuracy'),
    'prior-noise': ('anyvisloc_ros.tools.bench_prior_noise', 'accuracy under attitude-prior noise'),
    'gallery-memory': ('anyvisloc_ros.tools.bench_gallery', 'peak memory building the gallery of a huge map'),
    'onnx-memory': ('anyvisloc_ros.tools.bench_gallery:onnx', 'onnxruntime memory over hundreds of input shapes'),
    'latency': ('anyvisloc_ros.tools.bag_eval:latency', 'per-frame latency over DDS beside in-process, same frames'),
    'soak': ('anyvisloc_ros.tools.bench_soak', 'a bag looped through the real nodes: RSS, fds, threads, latency'),
}


def configure(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest='benchmark', metavar='BENCHMARK')
    for name, (target, help_text) in BENCHMARKS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        p.set_defaults(_bench=name)
        mod = _bench_module(target)
        if mod is None:
            p.set_defaults(_bench_missing=True)
        else:
            mod[0](p)


def _bench_module(target: str) -> tuple[Callable, Callable] | None:
    if target == __name__ + ':models':
        return configure_models, run_models
    module, _, suffix = target.partition(':')
    try:
        m = importlib.import_module(module)
    except ModuleNotFoundError as e:
        if e.name != module:
            raise
        return None
    if suffix:
        return getattr(m, f'configure_{suffix}'), getattr(m, f'run_{suffix}')
    return m.configure, m.run


def run(args) -> int:
    name = getattr(args, '_bench', None)
    if not name:
        print("anyvisloc bench: name a benchmark: " + ', '.join(BENCHMARKS), file=sys.stderr)
        return 2
    if getattr(args, '_bench_missing', False):
        print(f"anyvisloc bench {name}: not available in this build", file=sys.stderr)
        return 2
    return int(_bench_module(BENCHMARKS[name][0])[1](args) or 0)


# --------------------------------------------------------------------------------------------
# test images


def procedural_texture(width: int, height: int, seed: int = 0) -> np.ndarray:
    """An aerial-looking RGB uint8 texture (fields, roofs, roads, trees, fine grain).

    Used when the synthetic town generator is not installed; corner-rich so every detector fills
    its keypoint budget.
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
    """The centre of a synthetic town's aerial orthophoto, or None when the generator is absent."""
    try:
        from anyvisloc_ros.data.synthetic import town
    except ImportError:
        return None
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
            raise RuntimeError("the synthetic town generator is not available")
    return procedural_texture(width, height, seed), 'procedural texture'


def second_view(image: np.ndarray, angle_deg: float = 10.0, scale: float = 0.95) -> np.ndarray:
    """A rotated, slightly zoomed copy: a realistic partner for matcher timing."""
    h, w = image.shape[:2]
    M = cv2.getRotationMatrix2D(((w - 1) / 2, (h - 1) / 2), angle_deg, scale)
    return cv2.warpAffine(image, M, (w, h), borderMode=cv2.BORDER_REFLECT)


# --------------------------------------------------------------------------------------------
# models benchmark


@dataclass
class Timing:
    stage: str          # 'extract' | 'match'
    name: str           # extractor, or matcher (extractor whose features it got)
    image: str          # 'WxH'
    top_k: int
    model: str = ''     # the model that ran (xfeat -> xfeat_2048 / xfeat_4096)
    keypoints: int | None = None     # extract: found; match: per side (first image)
    matches: int | None = None
    median_ms: float | None = None
    min_ms: float | None = None
    max_ms: float | None = None
    runs: int = 0
    note: str = ''


def _time(fn: Callable[[], object], warmup: int, repeats: int, budget_s: float) -> tuple[list[float], object]:
    out = None
    for _ in range(max(0, warmup)):
        out = fn()
    times: list[float] = []
    t_start = time.perf_counter()
    for i in range(max(1, repeats)):
        t0 = time.perf_counter()
        out = fn()
        times.append((time.perf_counter() - t0) * 1e3)
        # slow models (LightGlue at 4k keypoints: seconds) get fewer repeats, but at least three
        if i >= 2 and time.perf_counter() - t_start > budget_s:
            break
    return times, out


def _fill(t: Timing, times: list[float]) -> Timing:
    t.median_ms = round(statistics.median(times), 2)
    t.min_ms = round(min(times), 2)
    t.max_ms = round(max(times), 2)
    t.runs = len(times)
    return t


def _parse_size(s: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in s.lower().replace('×', 'x').split('x'))
    except ValueError:
        raise argparse.ArgumentTypeError(f"image size must look like 640x480, got {s!r}") from None
    return w, h


def _csv(s: str) -> list[str]:
    return [v.strip() for v in s.split(',') if v.strip()]


def configure_models(p: argparse.ArgumentParser) -> None:
    p.add_argument('--sizes', type=lambda s: [_parse_size(v) for v in _csv(s)],
                   default=[(640, 480), (1024, 768)], help='image sizes, e.g. 640x480,1024x768')
    p.add_argument('--top-k', type=lambda s: [int(v) for v in _csv(s)], default=[2048, 4096],
                   help='keypoint budgets (default 2048,4096)')
    p.add_argument('--extractors', type=_csv, default=['xfeat', 'aliked_t16', 'aliked_n16rot', 'sift', 'orb'])
    p.add_argument('--matchers', type=_csv, default=['mnn', 'lighterglue', 'lightglue', 'ratio', 'hamming'],
                   help='each is timed on features of the extractor it suits')
    p.add_argument('--repeats', type=int, default=7, help='timed runs per item (median reported)')
    p.add_argument('--warmup', type=int, default=1)
    p.add_argument('--budget', type=float, default=15.0,
                   help='seconds per item after which repeats stop (at least 3 runs)')
    p.add_argument('--threads', type=int, default=2, help='onnxruntime intra-op threads and OpenCV threads')
    p.add_argument('--provider', default='cpu', help='onnxruntime provider: cpu, cuda, tensorrt')
    p.add_argument('--models-dir', default=None, help='folder with manifest.json (default: models/)')
    p.add_argument('--image', default=None, help='an image file to use instead of a generated one')
    p.add_argument('--source', choices=('auto', 'town', 'texture'), default='auto',
                   help='generated image: synthetic town (if installed) or procedural texture')
    p.add_argument('--out', default=None, help='write the results as JSON here')


# matcher -> the extractors whose features it is timed on
_MATCHER_INPUTS = {
    'mnn': ('xfeat',),
    'lighterglue': ('xfeat',),
    'lightglue': ('aliked_n16rot',),
    'ratio': ('sift',),
    'hamming': ('orb',),
}


def machine_info(threads: int) -> dict:
    cpu = platform.processor() or platform.machine()
    try:
        out = subprocess.run(['lscpu'], capture_output=True, text=True, timeout=5).stdout
        for line in out.splitlines():
            if line.lower().startswith('model name'):
                cpu = line.split(':', 1)[1].strip()
    except (OSError, subprocess.SubprocessError):
        pass
    import onnxruntime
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
    print(json.dumps(out, indent=2))
    if path:
        Path(path).write_text(json.dumps(out if saved is None else saved, indent=2))


def load_average() -> list[float] | None:
    try:
        return [round(v, 2) for v in os.getloadavg()]
    except (AttributeError, OSError):
        return None


def run_models(args) -> int:
    from anyvisloc_ros.core import features as F
    try:
        from anyvisloc_ros.core.onnx_models import ModelError
    except ImportError:  # the ONNX layer is missing: classical parts still run
        ModelError = RuntimeError  # noqa: N806

    cv2.setNumThreads(max(1, args.threads))
    info = machine_info(args.threads)
    info['command'] = 'anyvisloc bench models ' + ' '.join(sys.argv[3:]) if len(sys.argv) > 2 else 'anyvisloc bench models'
    results: list[Timing] = []

    for (w, h) in args.sizes:
        if args.image:
            bgr = cv2.imread(args.image, cv2.IMREAD_COLOR)
            if bgr is None:
                print(f"bench: cannot read --image {args.image}", file=sys.stderr)
                return 2
            img = cv2.resize(bgr[:, :, ::-1], (w, h), interpolation=cv2.INTER_AREA)
            src = args.image
        else:
            img, src = bench_image(w, h, seed=0, source=args.source)
        img2 = second_view(img)
        info.setdefault('image_source', src)
        size = f"{w}x{h}"
        for k in args.top_k:
            cfg = F.FeatureConfig(provider=args.provider, threads=args.threads, max_size=None, top_k=k,
                                  models_dir=args.models_dir)
            feats: dict[str, tuple[F.Features, F.Features]] = {}
            for name in args.extractors:
                t = Timing('extract', name, size, k)
                try:
                    ex = F.create_extractor(name, cfg)
                except (ModelError, ImportError, FileNotFoundError, ValueError) as e:
                    results.append(_skip(t, e))
                    continue
                t.model = getattr(ex, 'name', name)
                times, fa = _time(lambda: ex.extract(img), args.warmup, args.repeats, args.budget)
                t.keypoints = len(fa)
                results.append(_fill(t, times))
                feats[name] = (fa, ex.extract(img2))
                _progress(results[-1])
            for mname in args.matchers:
                inputs = [e for e in _MATCHER_INPUTS.get(mname, ()) if e in feats][:1]
                if not inputs:
                    results.append(Timing('match', mname, size, k, note='skipped: no suitable features extracted'))
                    continue
                ename = inputs[0]
                fa, fb = feats[ename]
                t = Timing('match', f"{mname} ({ename})", size, k, keypoints=min(len(fa), len(fb)))
                try:
                    m = F.create_matcher(mname, cfg)
                except (ModelError, ImportError, FileNotFoundError, ValueError) as e:
                    results.append(_skip(t, e))
                    continue
                times, mm = _time(lambda: m.match(fa, fb), args.warmup, args.repeats, args.budget)
                t.matches = len(mm)
                results.append(_fill(t, times))
                _progress(results[-1])

    info['load_average_end'] = load_average()
    table = markdown_table(results)
    print()
    print(f"machine: {info['cpu']}, {info['cores']} cores; onnxruntime {info['onnxruntime']}, "
          f"threads {info['threads']}, image: {info.get('image_source')}; {info['date']}; "
          f"load average {info['load_average_start']} -> {info['load_average_end']}")
    print(table)
    if args.out:
        out = Path(args.out)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps({'machine': info, 'results': [asdict(r) for r in results]}, indent=2))
        print(f"wrote {out}")
    return 0


def _skip(t: Timing, e: Exception) -> Timing:
    t.note = f"skipped: {str(e).splitlines()[0]}"
    print(f"  {t.stage:7s} {t.name:28s} {t.image:9s} k={t.top_k}: {t.note}", file=sys.stderr)
    return t


def _progress(t: Timing) -> None:
    print(f"  {t.stage:7s} {t.name:28s} {t.image:9s} k={t.top_k}: {t.median_ms:8.1f} ms "
          f"({t.runs} runs, {t.keypoints} kpts" + (f", {t.matches} matches)" if t.matches is not None else ")"),
          file=sys.stderr, flush=True)


def markdown_table(results: list[Timing]) -> str:
    """One row per component, one column per (image size, keypoint budget): median ms."""
    cols: list[tuple[str, int]] = []
    rows: dict[tuple[str, str], dict[tuple[str, int], Timing]] = {}
    for r in results:
        if (r.image, r.top_k) not in cols:
            cols.append((r.image, r.top_k))
        rows.setdefault((r.stage, r.name), {})[(r.image, r.top_k)] = r
    head = '| stage | component | ' + ' | '.join(f"{im.replace('x', '×')}, {k}" for im, k in cols) + ' |'
    sep = '|---|---|' + '---:|' * len(cols)
    lines = [head, sep]
    for (stage, name), cells in rows.items():
        vals = []
        for c in cols:
            r = cells.get(c)
            if r is None or r.median_ms is None:
                vals.append('—')
            elif stage == 'extract':
                vals.append(f"{r.median_ms:.0f} ({r.keypoints})")
            else:
                vals.append(f"{r.median_ms:.0f} ({r.keypoints}/{r.matches})")
        lines.append(f"| {stage} | {name} | " + ' | '.join(vals) + ' |')
    lines.append('')
    lines.append('Median ms; extract: (keypoints found), match: (keypoints per side / matches).')
    return '\n'.join(lines)
