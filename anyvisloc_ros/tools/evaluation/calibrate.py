"""``anyvisloc calibrate RUN_DIR``: refit one term of the covariance model on an evaluation run.

The localizer's horizontal covariance is the PnP Jacobian term plus an isotropic variance
``sigma_floor_m² + (sigma_gsd_px · view GSD)² + (sigma_dsm_fraction · DSM cell)²
+ (sigma_query_px · query GSD)²``
(docs/benchmarks.md).  From a *dev* run's ``samples.csv`` (the covariance and the error of every
FIX) this finds the smallest value of one term that puts a target share of the fixes' truths inside
their 2σ ellipse, the other terms as the run had them.  Adding isotropic variance only shrinks
every Mahalanobis distance, so the share grows with the value and a bisection finds it.
"""
from __future__ import annotations

import csv
import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from anyvisloc_ros.tools.common.report import CHI2_2DOF_2SIGMA

__all__ = ['TERMS', 'Fixes', 'configure', 'coverage', 'fit', 'load_fixes', 'run']

#: term -> (config key under localizer, the per-fix quantity the value multiplies)
TERMS = {'dsm': ('sigma_dsm_fraction', 'dsm_cell_m'), 'gsd': ('sigma_gsd_px', 'view_gsd_m'),
         'query': ('sigma_query_px', 'query_gsd_m'), 'floor': ('sigma_floor_m', None)}


@dataclass(frozen=True)
class Fixes:
    error: np.ndarray     # (N, 2) predicted - true, m
    cov: np.ndarray       # (N, 2, 2) horizontal covariance the run published, m^2
    unit: np.ndarray      # (N,) what the term's value multiplies (m), 1 for the floor

    def __len__(self) -> int:
        return len(self.error)


def load_fixes(run_dir: Path, term: str) -> Fixes:
    col = TERMS[term][1]
    err, cov, unit = [], [], []
    with open(Path(run_dir) / 'samples.csv', newline='') as fh:
        for r in csv.DictReader(fh):
            if r['status'] != 'FIX':
                continue
            if 'cov_xx' not in r:
                raise ValueError(f"{run_dir}/samples.csv has no covariance columns: rerun `anyvisloc evaluate`")
            c = [float(r[k]) for k in ('cov_xx', 'cov_xy', 'cov_yy')]
            u = 1.0 if col is None else float(r[col])
            e = [float(r['pred_x']) - float(r['true_x']), float(r['pred_y']) - float(r['true_y'])]
            if not all(map(math.isfinite, c + e + [u])):
                continue
            err.append(e)
            cov.append([[c[0], c[1]], [c[1], c[2]]])
            unit.append(u)
    if not err:
        raise ValueError(f"{run_dir}: no FIX with a finite covariance")
    return Fixes(np.array(err), np.array(cov), np.array(unit))


def coverage(f: Fixes, value: float, base: float) -> tuple[float, float]:
    """(share inside the 2σ ellipse, NEES) with the term at ``value`` instead of ``base``."""
    add = (value ** 2 - base ** 2) * f.unit ** 2
    C = f.cov + add[:, None, None] * np.eye(2)
    d2 = np.einsum('ni,ni->n', f.error, np.linalg.solve(C, f.error[..., None])[..., 0])
    return float(np.mean(d2 <= CHI2_2DOF_2SIGMA)), float(np.mean(d2) / 2.0)


def fit(f: Fixes, base: float, target: float, tol: float = 1e-3) -> float:
    """Smallest value (>= 0, to ``tol``) whose coverage reaches ``target``."""
    if not 0.0 < target < 1.0:
        raise ValueError("target must be a share in (0, 1)")
    # Removing the term must keep every covariance positive definite.
    lo_ok = np.all(np.linalg.eigvalsh(f.cov - (base ** 2 * f.unit ** 2)[:, None, None] * np.eye(2)) > 0)
    lo = 0.0 if lo_ok else base
    if coverage(f, lo, base)[0] >= target:
        return lo
    hi = max(base, lo, tol) * 2.0
    while coverage(f, hi, base)[0] < target:
        hi *= 2.0
        if hi > 1e6:
            raise ValueError("no value of the term reaches the target (errors beyond any isotropic term?)")
    while hi - lo > tol:
        mid = 0.5 * (lo + hi)
        lo, hi = (lo, mid) if coverage(f, mid, base)[0] >= target else (mid, hi)
    return math.ceil(hi / tol) * tol


def configure(p):
    p.add_argument('run_dir', type=Path, nargs='+',
                   help="evaluation run folders (or one config's folder of a --compare run); with several, the "
                        "value must bring every one of them to the target (one per hard case, say)")
    p.add_argument('--term', choices=sorted(TERMS), default='dsm', help="which term to refit (default: dsm)")
    p.add_argument('--target', type=float, default=0.95, help="share of fixes inside 2σ to reach (default: 0.95)")


def run(args) -> int:
    key = TERMS[args.term][0]
    fitted = []
    for run_dir in args.run_dir:
        try:
            summary = json.loads((run_dir / 'summary.json').read_text())
            base = float(summary['config']['localizer'][key])
            f = load_fixes(run_dir, args.term)
            value = fit(f, base, args.target)
        except (OSError, KeyError, ValueError) as e:
            print(f"anyvisloc calibrate: {run_dir}: {e!r}")
            return 2
        fitted.append((run_dir, f, base, value))
    value = max(v for *_, v in fitted)
    for run_dir, f, base, own in fitted:
        inside, nees = coverage(f, base, base)
        print(f"{run_dir}: {len(f)} fixes; {key} = {base:g} (the run's): {inside * 100:.1f} % inside 2σ, "
              f"NEES {nees:.2f}; this run alone needs {own:.3f}")
        for v in sorted({0.5 * value, 0.75 * value, value, 1.25 * value, 1.5 * value}):
            inside, nees = coverage(f, v, base)
            print(f"  {key} = {v:.3f}: {inside * 100:.1f} % inside 2σ, NEES {nees:.2f}")
    print(f"smallest {key} with >= {args.target * 100:.0f} % inside 2σ"
          + (f" in each of {len(fitted)} runs" if len(fitted) > 1 else '') + f": {value:.3f}")
    return 0
