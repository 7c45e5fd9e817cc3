"""``anyvisloc bench models``: every extractor and matcher timed (median after warm-up) at several
image sizes and keypoint budgets, ONNX models beside SIFT and ORB in the same run; prints a
markdown table and writes JSON (``--out``)."""
from __future__ import annotations

import argparse
import statistics
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Callable

import cv2

from anyvisloc_ros.core import features as F
from anyvisloc_ros.core.onnx_models import ModelError
from anyvisloc_ros.tools.bench.benchkit import bench_image, load_average, machine_info, second_view
from anyvisloc_ros.tools.common.report import write_json

__all__ = ['Timing', 'configure', 'markdown_table', 'run']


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


def configure(p: argparse.ArgumentParser) -> None:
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
    p.add_argument('--flush-denormals', choices=('on', 'off'), default='on',
                   help="models.flush_denormals; compare the two in separate runs, since onnxruntime "
                        "sets the calling thread's flags only from the first session of a process")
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


def run(args) -> int:

    cv2.setNumThreads(max(1, args.threads))
    info = machine_info(args.threads)
    info['flush_denormals'] = args.flush_denormals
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
                                  models_dir=args.models_dir, flush_denormals=args.flush_denormals == 'on')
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
        write_json(out, {'machine': info, 'results': [asdict(r) for r in results]})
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
