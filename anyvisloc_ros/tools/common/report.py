"""Shared report code: score each sample, summarize a run, write and plot the report.

Used by ``anyvisloc evaluate`` (offline and ``--bag``), the benchmarks and the demo, so one run
reads the same whichever command made it (docs/design.md, Replay and evaluation).  ``summary.json`` and the
other JSON files are strict JSON: a metric that is not a number (no fixes, no covariance) is
``null``, never ``NaN``.
"""
from __future__ import annotations

import csv
import json
import logging
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from anyvisloc_ros.config import Config, to_dict
from anyvisloc_ros.core import metrics
from anyvisloc_ros.core.camera import Pose, R_to_attitude
from anyvisloc_ros.core.localizer import Localizer, Result
from anyvisloc_ros.core.refmap import ReferenceMap
from anyvisloc_ros.data.anyvisloc import Sample

__all__ = ['CHI2_2DOF_2SIGMA', 'PITCH_BANDS', 'SampleRecord', 'compare_csv', 'compare_rows', 'compare_table',
           'json_text', 'plot_report',
           'print_summary', 'score_sample', 'strict_json', 'summarize', 'view_centre', 'write_json', 'write_report']

log = logging.getLogger(__name__)

PITCH_BANDS = {'pitch>=45': (45.0, 90.1), 'pitch20-45': (20.0, 45.0), 'pitch<60': (0.0, 60.0), 'all': (-1.0, 91.0)}
CHI2_2DOF_2SIGMA = 4.0   # the "2-sigma ellipse": Mahalanobis distance 2 in two dimensions


# -- strict JSON ----------------------------------------------------------------------------

def strict_json(obj):
    """``obj`` with every non-finite float (and numpy scalar or array) made JSON-representable:
    NaN and +-inf become None, so ``json.dumps(..., allow_nan=False)`` accepts it."""
    if isinstance(obj, dict):
        return {k: strict_json(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [strict_json(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return strict_json(obj.tolist())
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def json_text(obj, indent: int | None = 2) -> str:
    """Strict JSON text of ``obj`` (see :func:`strict_json`)."""
    return json.dumps(strict_json(obj), indent=indent, allow_nan=False)


def write_json(path: Path, obj) -> None:
    Path(path).write_text(json_text(obj) + '\n')


def view_centre(pose: Pose, refmap: ReferenceMap) -> np.ndarray:
    """Where the optical axis meets the DSM (a few fixed-point steps); NaN if it points up."""
    d = pose.R[:, 2]
    if d[2] > -0.02:
        return np.array([np.nan, np.nan])
    z = refmap.dsm_height(pose.C[None, :2])[0]
    z = z if math.isfinite(z) else 0.0
    p = pose.C
    for _ in range(6):
        p = pose.C + d * (pose.C[2] - z) / -d[2]
        zz = refmap.dsm_height(p[None, :2])[0]
        if not math.isfinite(zz):
            break
        z = zz
    return p[:2]


# -- per sample ---------------------------------------------------------------------------

@dataclass
class SampleRecord:
    sample_id: str
    scene: str
    status: str
    reason: str
    detail: str
    error_m: float            # FIX only (inf otherwise)
    error_ungated_m: float    # best PnP pose whatever the gates said
    pred_x: float
    pred_y: float
    true_x: float
    true_y: float
    altitude_m: float
    pitch_deg: float
    yaw_deg: float
    n_inliers: int
    n_matches: int
    reproj_rms: float
    sigma_xy_m: float
    mahalanobis2: float
    level: int
    view_gsd_m: float = float('nan')
    recall1: float = float('nan')
    recall3: float = float('nan')
    recall5: float = float('nan')
    pdm1: float = float('nan')
    pdm3: float = float('nan')
    pdm5: float = float('nan')
    # Rank of the nearest tile in the global-descriptor ranking (-1: beyond the ranked list, which
    # is as long as the shortlist screen; NaN: not scored).
    retrieval_rank: float = float('nan')
    retrieved_len: int = 0
    retrieved_all: bool = False   # the ranked list held every tile of the level
    # The horizontal covariance of the result (m^2) and the map's DSM cell: what `anyvisloc
    # calibrate` refits the covariance model's terms from.
    cov_xx: float = float('nan')
    cov_xy: float = float('nan')
    cov_yy: float = float('nan')
    dsm_cell_m: float = float('nan')
    query_gsd_m: float = float('nan')   # one camera pixel's ground footprint at the inliers' depth
    attitude_error_deg: float = float('nan')   # PnP against the prior camera attitude (the gate's value)
    hard_cases: str | None = None   # the view's hard cases, '+'-joined (tools/evaluation/integrity.py); None: not known
    timings_ms: dict = field(default_factory=dict)


def _gate_value(res: Result, key: str) -> float:
    v = res.gates.get(key)
    return float('nan') if v is None else float(v)


def score_sample(sample: Sample, res: Result, loc: Localizer, refmap: ReferenceMap) -> SampleRecord:
    true = sample.pose.C
    _, tilt, yaw = R_to_attitude(sample.pose.R)
    pred = res.pose.C if res.pose is not None else np.full(3, np.nan)
    e_any = float(metrics.horizontal_error(pred[:2], true[:2])[0])
    e_fix = e_any if res.ok else math.inf
    m2 = float('nan')
    if res.covariance is not None and res.pose is not None and np.all(np.isfinite(res.covariance[:2, :2])):
        d = pred[:2] - true[:2]
        try:
            m2 = float(d @ np.linalg.solve(res.covariance[:2, :2], d))
        except np.linalg.LinAlgError:
            m2 = math.inf
    ground = refmap.dsm_height(true[None, :2])[0]
    rec = SampleRecord(
        sample_id=sample.sample_id, scene=sample.scene_id, status=res.status.value,
        reason=res.reason.value if res.reason else '', detail=res.detail, error_m=e_fix, error_ungated_m=e_any,
        pred_x=float(pred[0]), pred_y=float(pred[1]), true_x=float(true[0]), true_y=float(true[1]),
        altitude_m=float(true[2] - (ground if math.isfinite(ground) else 0.0)), pitch_deg=90.0 - tilt, yaw_deg=yaw,
        n_inliers=res.n_inliers, n_matches=res.n_matches, reproj_rms=res.reproj_rms, sigma_xy_m=res.sigma_xy,
        mahalanobis2=m2, level=res.level, view_gsd_m=res.view_gsd_m, dsm_cell_m=refmap.dsm_cell_m,
        query_gsd_m=res.query_gsd_m,
        attitude_error_deg=_gate_value(res, 'attitude_error_deg'),
        timings_ms=dict(res.timings_ms))
    if res.covariance is not None:
        rec.cov_xx, rec.cov_xy, rec.cov_yy = (float(res.covariance[i, j]) for i, j in ((0, 0), (0, 1), (1, 1)))
    if res.retrieved and res.level >= 0:
        g = loc.gallery
        vc = view_centre(sample.pose, refmap)
        if np.all(np.isfinite(vc)):
            level_tiles = g.tiles_of_level(res.level)
            sc = metrics.score_retrieval(res.retrieved, g.centres, g.sizes_m, vc, candidate_ids=level_tiles)
            rec.recall1, rec.recall3, rec.recall5 = (float(sc.recall[k]) for k in (1, 3, 5))
            rec.pdm1, rec.pdm3, rec.pdm5 = (sc.pdm[k] for k in (1, 3, 5))
            rec.retrieval_rank, rec.retrieved_len = float(sc.nearest_rank), len(res.retrieved)
            rec.retrieved_all = len(res.retrieved) >= len(level_tiles)
    return rec


# -- aggregation ----------------------------------------------------------------------------

def _acc(errors) -> dict[str, float]:
    return {f"A@{int(t)}m": v for t, v in metrics.accuracy_at(errors).items()}


def summarize(records: list[SampleRecord], cfg: Config, extra: dict | None = None) -> dict:
    e = np.array([r.error_m for r in records], dtype=np.float64)
    eu = np.array([r.error_ungated_m for r in records], dtype=np.float64)
    pitch = np.array([r.pitch_deg for r in records])
    fixed = np.array([r.status == 'FIX' for r in records])
    out: dict = {'samples': len(records), 'fixes': int(fixed.sum()),
                 'accuracy': _acc(e), 'accuracy_ungated': _acc(eu)}
    fin = e[np.isfinite(e)]
    finu = eu[np.isfinite(eu)]
    out['median_error_m'] = float(np.median(fin)) if fin.size else float('nan')
    out['mean_error_m'] = float(np.mean(fin)) if fin.size else float('nan')
    out['median_error_ungated_m'] = float(np.median(finu)) if finu.size else float('nan')
    out['bands'] = {}
    for name, (lo, hi) in PITCH_BANDS.items():
        sel = (pitch >= lo) & (pitch < hi)
        out['bands'][name] = {'n': int(sel.sum()), 'accuracy': _acc(e[sel]), 'accuracy_ungated': _acc(eu[sel])}
    for key in ('recall1', 'recall3', 'recall5', 'pdm1', 'pdm3', 'pdm5'):
        v = np.array([getattr(r, key) for r in records], dtype=np.float64)
        v = v[np.isfinite(v)]
        out[key.replace('recall', 'R@').replace('pdm', 'PDM@')] = float(v.mean()) if v.size else float('nan')
    # Recall deeper than 5: what a longer shortlist could still find (only where every scored
    # sample ranked at least K tiles).
    rank = np.array([r.retrieval_rank for r in records], dtype=np.float64)
    deep = np.array([r.retrieved_len for r in records])
    whole = np.array([r.retrieved_all for r in records], dtype=bool)
    scored = np.isfinite(rank)
    if scored.any():
        for k in (10, 20, 50, 100, 200):
            if np.all((deep[scored] >= k) | whole[scored]):
                out[f'R@{k}'] = float(np.mean((rank[scored] >= 0) & (rank[scored] < k)))
    reasons: dict[str, int] = {}
    for r in records:
        if r.status != 'FIX':
            reasons[r.reason or 'unknown'] = reasons.get(r.reason or 'unknown', 0) + 1
    out['failures'] = reasons
    # Integrity of what a flight controller would receive.
    if fixed.any():
        ef = e[fixed]
        m2 = np.array([r.mahalanobis2 for r in records])[fixed]
        out['integrity'] = {
            'fix_rate': float(fixed.mean()),
            'fixes_over_20m': float(np.mean(ef > 20.0)),
            'fixes_over_5m': float(np.mean(ef > 5.0)),
            'within_2sigma': float(np.mean(m2 <= CHI2_2DOF_2SIGMA)),
            'nees': float(np.mean(m2[np.isfinite(m2)]) / 2.0) if np.any(np.isfinite(m2)) else float('nan'),
        }
        # What the covariance model's sigma_gsd_px is calibrated from (docs/benchmarks.md): the
        # error of the fixes in pixels of the view they were matched in.
        gsd = np.array([r.view_gsd_m for r in records])[fixed]
        px = ef[np.isfinite(gsd) & (gsd > 0)] / gsd[np.isfinite(gsd) & (gsd > 0)]
        if px.size:
            out['integrity']['error_in_view_px'] = {f"p{q}": float(np.percentile(px, q)) for q in (50, 90, 95)}
    stages: dict[str, list[float]] = {}
    for r in records:
        for k, v in r.timings_ms.items():
            stages.setdefault(k, []).append(v)
    out['timing_ms'] = {k: {'p50': float(np.percentile(v, 50)), 'p95': float(np.percentile(v, 95)),
                            'mean': float(np.mean(v))} for k, v in stages.items()}
    out['config'] = to_dict(cfg)
    if extra:
        out.update(extra)
    return out


# -- report files -------------------------------------------------------------------------------

def write_report(out_dir: Path, records: list[SampleRecord], summary: dict, refmap: ReferenceMap | None = None,
                 bad: list[dict] | None = None, plots: bool = True):
    out_dir.mkdir(parents=True, exist_ok=True)
    write_json(out_dir / 'summary.json', summary)
    skip = {'timings_ms'} | (set() if any(r.hard_cases is not None for r in records) else {'hard_cases'})
    cols = [f for f in SampleRecord.__dataclass_fields__ if f not in skip] + ['total_ms']
    with open(out_dir / 'samples.csv', 'w', newline='') as fh:
        w = csv.writer(fh)
        w.writerow(cols)
        for r in records:
            d = asdict(r)
            d['total_ms'] = r.timings_ms.get('total', float('nan'))
            w.writerow([d[c] for c in cols])
    with open(out_dir / 'failed.jsonl', 'w') as fh:
        for r in records:
            if r.status != 'FIX':
                fh.write(json_text({'sample_id': r.sample_id, 'reason': r.reason, 'detail': r.detail,
                                    'error_ungated_m': r.error_ungated_m}, indent=None) + '\n')
        for b in bad or []:
            fh.write(json_text(b, indent=None) + '\n')
    if plots:
        plot_report(out_dir, records, refmap)


def plot_report(out_dir: Path, records: list[SampleRecord], refmap: ReferenceMap | None):
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    e = np.array([r.error_m for r in records])
    eu = np.array([r.error_ungated_m for r in records])
    ts = np.linspace(0, 50, 201)
    fig, ax = plt.subplots(figsize=(6, 4))
    for arr, label in ((e, 'FIX only (NO_FIX = miss)'), (eu, 'ungated (paper protocol)')):
        ax.plot(ts, [np.mean(arr <= t) * 100 if len(arr) else 0 for t in ts], label=label)
    ax.set_xlabel('threshold T (m)')
    ax.set_ylabel('A@T (%)')
    ax.set_ylim(0, 100)
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(out_dir / 'success_rate.png', dpi=110)
    plt.close(fig)

    for key, label, fname in (('pitch_deg', 'pitch from horizontal (deg)', 'error_vs_pitch.png'),
                              ('altitude_m', 'height above ground (m)', 'error_vs_altitude.png')):
        fig, ax = plt.subplots(figsize=(6, 4))
        x = np.array([getattr(r, key) for r in records])
        fix = np.array([r.status == 'FIX' for r in records])
        eplot = np.clip(np.where(np.isfinite(eu), eu, 1e3), 1e-2, 1e3)
        ax.scatter(x[fix], eplot[fix], s=10, label='FIX')
        ax.scatter(x[~fix], eplot[~fix], s=10, marker='x', label='NO_FIX (best PnP, or 1 km if none)')
        ax.set_yscale('log')
        ax.set_xlabel(label)
        ax.set_ylabel('horizontal error (m)')
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
        fig.tight_layout()
        fig.savefig(out_dir / fname, dpi=110)
        plt.close(fig)

    fig, ax = plt.subplots(figsize=(6, 6))
    if refmap is not None:
        xmin, ymin, xmax, ymax = refmap.bounds
        gsd = max(xmax - xmin, ymax - ymin) / 800.0
        try:
            img, _ = refmap.read_ortho_region(xmin, ymin, xmax, ymax, gsd)
            ax.imshow(img, extent=(xmin, xmax, ymin, ymax))
        except Exception as exc:  # a plot must never fail the run
            log.warning("map backdrop unavailable: %s", exc)
    for r in records:
        ok = r.status == 'FIX'
        ax.plot([r.true_x], [r.true_y], 'o', color='lime', ms=3)
        if math.isfinite(r.pred_x):
            ax.plot([r.true_x, r.pred_x], [r.true_y, r.pred_y], '-', color='yellow' if ok else 'red', lw=0.8)
    ax.set_title('truth (green) -> predicted (yellow FIX, red NO_FIX)')
    ax.set_xlabel('x east (m)')
    ax.set_ylabel('y north (m)')
    fig.tight_layout()
    fig.savefig(out_dir / 'positions.png', dpi=110)
    plt.close(fig)


def compare_rows(summaries: list[dict]) -> list[tuple[str, str, list]]:
    """The comparison of ``summaries`` (in memory, or read back from summary.json, where a metric
    that is not a number is null): (metric, number format, one value per summary) rows.
    Accuracies are in percent."""
    getters = [('samples', 'd', 1, lambda s: s['samples']), ('fixes', 'd', 1, lambda s: s['fixes'])]
    for key in ('A@1m', 'A@5m', 'A@10m', 'A@20m'):
        getters.append((f"{key} (FIX)", '.1f', 100, lambda s, k=key: s['accuracy'][k]))
        getters.append((f"{key} (ungated)", '.1f', 100, lambda s, k=key: s['accuracy_ungated'][k]))
    for band in ('pitch>=45', 'pitch20-45', 'pitch<60'):
        getters.append((f"A@5m {band} (FIX)", '.1f', 100, lambda s, b=band: s['bands'][b]['accuracy']['A@5m']))
    for key in ('R@1', 'R@5', 'PDM@1', 'median_error_m'):
        getters.append((key, '.3f', 1, lambda s, k=key: s[k]))
    getters.append(('total ms p50', '.0f', 1, lambda s: s['timing_ms'].get('total', {}).get('p50', float('nan'))))
    rows = []
    for label, fmt, scale, get in getters:
        values = [get(s) for s in summaries]
        rows.append((label, fmt, [float('nan') if v is None else v * scale for v in values]))
    return rows


def compare_table(*summaries: dict) -> str:
    """Summaries side by side as a markdown table, one column each (``evaluate --compare``: two;
    ``sweep``: one per run)."""
    lines = ['| metric | ' + ' | '.join(s['name'] for s in summaries) + ' |',
             '|---|' + '---|' * len(summaries)]
    for label, fmt, values in compare_rows(list(summaries)):
        lines.append(f"| {label} | " + ' | '.join(format(v, fmt) for v in values) + ' |')
    return '\n'.join(lines) + '\n'


def compare_csv(path: Path, summaries: list[dict]) -> None:
    """The rows of :func:`compare_table` as CSV, unrounded (empty cell: not a number)."""
    with open(path, 'w', newline='') as fh:
        w = csv.writer(fh)
        w.writerow(['metric'] + [s['name'] for s in summaries])
        for label, _, values in compare_rows(summaries):
            w.writerow([label] + ['' if isinstance(v, float) and not math.isfinite(v) else v for v in values])


def print_summary(s: dict):
    acc = s['accuracy']
    print(f"[{s['name']}] {s['samples']} samples, {s['fixes']} FIX | "
          + ' '.join(f"{k}={v*100:.1f}%" for k, v in acc.items())
          + f" | median {s['median_error_m']:.2f} m | R@1 {s['R@1']:.2f} R@5 {s['R@5']:.2f}"
          + ''.join(f" R@{k} {s[f'R@{k}']:.2f}" for k in (20, 100) if f'R@{k}' in s)
          + f" | p50 {s['timing_ms'].get('total', {}).get('p50', float('nan')):.0f} ms")
    if s.get('failures'):
        print(f"  NO_FIX reasons: {s['failures']}")
    if 'integrity' in s:
        i = s['integrity']
        print(f"  integrity: {i['fixes_over_20m']*100:.1f}% of fixes > 20 m, "
              f"{i['within_2sigma']*100:.1f}% within 2-sigma, NEES {i['nees']:.2f}")
