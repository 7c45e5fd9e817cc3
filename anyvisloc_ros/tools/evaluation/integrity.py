"""Integrity statistics of a run, per hard case: what a flight controller fusing the output is promised.

For a group of views: the FIX rate; the false-fix count, both as "more than 20 m off" and as "more than
3 sigma off" (Mahalanobis distance of the horizontal error in the reported covariance); the 2-sigma
coverage of the fixes; the NO_FIX reasons.  Every rate comes with its exact one-sided 95 %
Clopper-Pearson bound, because a run that saw no false fix still only bounds the rate (0 of 3000
views bounds it by 0.1 %).  docs/benchmarks.md, Integrity over hard cases.

The hard cases of a view are those ``anyvisloc synth --hard-case`` recorded in ``hard_cases.json``
beside its sample; a view with none is counted under :data:`NO_CASE`.
"""
from __future__ import annotations

import csv
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Sequence

from scipy.stats import beta

from anyvisloc_ros.data.synthetic import HARD_CASES_FILE
from anyvisloc_ros.errors import AnyVisLocFormatError
from anyvisloc_ros.tools.common.report import CHI2_2DOF_2SIGMA

__all__ = ['CASE_SEPARATOR', 'CHI2_2DOF_3SIGMA', 'CONFIDENCE', 'FALSE_FIX_M', 'NO_CASE', 'OVERALL', 'Outcome',
           'annotate_run', 'case_labels', 'clopper_pearson_lower', 'clopper_pearson_upper', 'declared_map_sigma_m',
           'group_stats', 'outcomes_from_csv', 'per_case', 'read_case_table']

NO_CASE = 'none'
OVERALL = 'overall'
CONFIDENCE = 0.95
FALSE_FIX_M = 20.0
# Mahalanobis distance 3 in two dimensions.  A consistent Gaussian covariance still puts
# exp(-9/2) = 1.1 % of fixes beyond it (and exp(-2) = 13.5 % beyond 2 sigma).
CHI2_2DOF_3SIGMA = 9.0
CASE_SEPARATOR = '+'                  # joins a view's cases in samples.csv's hard_cases column


def clopper_pearson_upper(k: int, n: int, confidence: float = CONFIDENCE) -> float:
    """Exact one-sided upper confidence bound of a binomial rate seen as ``k`` of ``n``
    (Clopper & Pearson, Biometrika 26 (1934) 404-413): the rate p at which seeing ``k`` or fewer
    has probability 1 - confidence.  For k = 0 it is 1 - (1 - confidence)^(1/n), ~3/n at 95 %.
    NaN for n = 0."""
    k, n = _counts(k, n)
    if n == 0:
        return math.nan
    if k >= n:
        return 1.0
    return float(beta.ppf(confidence, k + 1, n - k))


def clopper_pearson_lower(k: int, n: int, confidence: float = CONFIDENCE) -> float:
    """Exact one-sided lower bound (the mirror of :func:`clopper_pearson_upper`); NaN for n = 0."""
    k, n = _counts(k, n)
    if n == 0:
        return math.nan
    if k == 0:
        return 0.0
    return float(beta.ppf(1.0 - confidence, k, n - k + 1))


def _counts(k, n) -> tuple[int, int]:
    k, n = int(k), int(n)
    if n < 0 or not 0 <= k <= n:
        raise ValueError(f"binomial counts need 0 <= k <= n, got k={k}, n={n}")
    return k, n


@dataclass(frozen=True)
class Outcome:
    """What integrity needs of one scored view (a :class:`~anyvisloc_ros.tools.common.report.SampleRecord`
    carries the same fields)."""

    status: str
    reason: str
    error_m: float        # FIX only (inf otherwise)
    mahalanobis2: float   # NaN when the result had no usable covariance
    hard_cases: str = ''  # the view's cases joined by CASE_SEPARATOR; '' for none


def outcomes_from_csv(path: Path) -> list[Outcome]:
    """The outcomes of a run's ``samples.csv`` (the ``hard_cases`` column is optional)."""
    with open(path, newline='') as fh:
        return [Outcome(status=row['status'], reason=row['reason'], error_m=float(row['error_m']),
                        mahalanobis2=float(row['mahalanobis2']), hard_cases=row.get('hard_cases', ''))
                for row in csv.DictReader(fh)]


def _rate(k: int, n: int) -> dict:
    return {'k': k, 'n': n, 'rate': k / n if n else math.nan, 'upper95': clopper_pearson_upper(k, n)}


def group_stats(views: Sequence) -> dict:
    """Integrity of a group of views (objects with ``status``, ``reason``, ``error_m``,
    ``mahalanobis2``).  False-fix rates are given per view (what the issue's target is stated in)
    and per fix (what the flight controller sees: the chance that a fix it receives is wrong)."""
    n = len(views)
    fixes = [v for v in views if v.status == 'FIX']
    nf = len(fixes)
    over_20 = sum(1 for v in fixes if not v.error_m <= FALSE_FIX_M)
    # a fix without a usable covariance cannot vouch for itself: it counts as beyond 3 sigma
    over_3s = sum(1 for v in fixes if not v.mahalanobis2 <= CHI2_2DOF_3SIGMA)
    within_2s = sum(1 for v in fixes if v.mahalanobis2 <= CHI2_2DOF_2SIGMA)
    reasons: dict[str, int] = {}
    for v in views:
        if v.status != 'FIX':
            reasons[v.reason or 'unknown'] = reasons.get(v.reason or 'unknown', 0) + 1
    return {
        'n': n, 'fixes': nf,
        'fix_rate': nf / n if n else math.nan,
        'fix_rate_lower95': clopper_pearson_lower(nf, n), 'fix_rate_upper95': clopper_pearson_upper(nf, n),
        'false_fix_20m': {'per_view': _rate(over_20, n), 'per_fix': _rate(over_20, nf)},
        'false_fix_3sigma': {'per_view': _rate(over_3s, n), 'per_fix': _rate(over_3s, nf)},
        'coverage_2sigma': within_2s / nf if nf else math.nan,
        'coverage_2sigma_lower95': clopper_pearson_lower(within_2s, nf),
        'no_fix_reasons': dict(sorted(reasons.items(), key=lambda kv: (-kv[1], kv[0]))),
    }


def per_case(views: Sequence, cases_of: Iterable[Iterable[str]] | None = None) -> dict:
    """case -> :func:`group_stats` of the views it applies to, :data:`NO_CASE` for views without any,
    and :data:`OVERALL` for all.  A view with two cases counts in both.  ``cases_of`` gives each
    view's cases (default: its ``hard_cases`` field split at CASE_SEPARATOR)."""
    if cases_of is None:
        cases_of = [[c for c in getattr(v, 'hard_cases', '').split(CASE_SEPARATOR) if c] for v in views]
    groups: dict[str, list] = {}
    for v, cases in zip(views, cases_of, strict=True):
        for c in (list(cases) or [NO_CASE]):
            groups.setdefault(c, []).append(v)
    out = {c: group_stats(groups[c]) for c in sorted(groups, key=lambda c: (c == NO_CASE, c))}
    out[OVERALL] = group_stats(views)
    return out


def read_case_table(path: Path) -> dict[str, tuple[str, ...]]:
    """sample id -> its hard cases, from a ``hard_cases.json``; AnyVisLocFormatError names the file
    and the field where it is malformed."""
    try:
        samples = json.loads(Path(path).read_text())['samples']
    except (OSError, ValueError) as e:
        raise AnyVisLocFormatError(path, None, f"unreadable ({e})") from None
    except (KeyError, TypeError):
        raise AnyVisLocFormatError(path, 'samples', "missing") from None
    if not isinstance(samples, dict):
        raise AnyVisLocFormatError(path, 'samples', f"expected an object, got {type(samples).__name__}")
    table = {}
    for sid, entries in samples.items():
        if not (isinstance(entries, list) and all(isinstance(e, dict) and isinstance(e.get('name'), str)
                                                  for e in entries)):
            raise AnyVisLocFormatError(path, f'samples.{sid}', "expected a list of {name, amount} objects")
        table[sid] = tuple(e['name'] for e in entries)
    return table


def case_labels(scenes, records: Sequence, bad: Sequence[dict] = ()) -> list[tuple[str, ...]] | None:
    """Each record's hard cases, from the ``hard_cases.json`` of its scene folder; None when no scene
    has one.  ``scenes`` is what the run went through ((folder, sample paths) in order), ``bad``
    the samples it skipped; the records are in that order."""
    tables = {Path(d): read_case_table(Path(d) / HARD_CASES_FILE)
              for d, _ in scenes if (Path(d) / HARD_CASES_FILE).is_file()}
    if not tables:
        return None
    skipped = {str(b.get('sample')) for b in bad}
    owners = [Path(d) for d, paths in scenes for p in paths if str(p) not in skipped]
    if len(owners) != len(records):
        raise ValueError(f"{len(records)} records for {len(owners)} readable samples: cannot pair them "
                         "with their hard cases")
    return [tables.get(owner, {}).get(rec.sample_id, ()) for rec, owner in zip(records, owners)]


def annotate_run(records: Sequence, scenes, bad: Sequence[dict], summary: dict) -> bool:
    """Where the samples have hard cases: set each record's ``hard_cases`` and add a ``per_case``
    block to ``summary``.  False (and nothing changed) where none has."""
    labels = case_labels(scenes, records, bad)
    if labels is None:
        return False
    for rec, cases in zip(records, labels):
        rec.hard_cases = CASE_SEPARATOR.join(cases)
    summary['per_case'] = per_case(records, labels)
    return True


def declared_map_sigma_m(scene_dir: Path) -> float | None:
    """The 1-sigma georeferencing accuracy per horizontal axis that an honest producer of a shifted or
    rotated map (``map_displacement`` in the scene's ``hard_cases.json``) would state: the RMS of its
    displacement over the map's area, split evenly over the two axes.  None for a scene whose map is
    not displaced.

    A rigid displacement of the whole reference cannot be seen from one image matched against that
    reference (image, orthophoto and DSM agree with each other), so the covariance can carry it only
    as the map's declared accuracy (``localizer.sigma_floor_m``; docs/design.md, Covariance)."""
    path = Path(scene_dir) / HARD_CASES_FILE
    if not path.is_file():
        return None
    try:
        disp = json.loads(path.read_text()).get('map_displacement') or {}
        dx, dy = (float(v) for v in disp.get('shift_m', (0.0, 0.0)))
        theta = math.radians(float(disp.get('rotate_deg', 0.0)))
    except (OSError, ValueError, TypeError, AttributeError) as e:
        raise AnyVisLocFormatError(path, 'map_displacement', f"unreadable ({e})") from None
    if dx == dy == theta == 0.0:
        return None
    side = _map_side_m(Path(scene_dir)) if theta else 0.0
    # a square of side L turned about its centre: mean squared radius L^2 / 6
    rms = math.sqrt(dx * dx + dy * dy + theta * theta * side * side / 6.0)
    return rms / math.sqrt(2.0)


def _map_side_m(scene_dir: Path) -> float:
    for ref in sorted(scene_dir.glob('*_reference.json')):
        try:
            spec = json.loads(ref.read_text())['synthetic']['spec']
            return float(spec['size_px']) * float(spec['gsd'])
        except (OSError, ValueError, KeyError, TypeError) as e:
            raise AnyVisLocFormatError(ref, 'synthetic.spec', f"no map size ({e})") from None
    raise AnyVisLocFormatError(scene_dir, None, "a rotated map needs its *_reference.json for the map size")
