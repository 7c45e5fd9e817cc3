"""Integrity statistics per hard case (tools/evaluation/integrity.py) and ``anyvisloc bench integrity``."""
from __future__ import annotations

import csv
import json
import math

import pytest
from scipy.stats import binom

from anyvisloc_ros.cli import main
from anyvisloc_ros.errors import AnyVisLocFormatError
from anyvisloc_ros.tools.common.report import SampleRecord, write_report
from anyvisloc_ros.tools.evaluation.integrity import (NO_CASE, OVERALL, Outcome, annotate_run, case_labels,
                                                      declared_map_sigma_m, clopper_pearson_lower,
                                                      clopper_pearson_upper, group_stats, outcomes_from_csv, per_case)


def _no_nan(name):
    raise ValueError(f"not strict JSON: {name}")


# -- Clopper-Pearson -------------------------------------------------------------------------------

@pytest.mark.parametrize('k, n, upper', [
    # k = 0: 1 - 0.05^(1/n), the exact form of the "rule of three" 3/n (Hanley & Lippman-Hand,
    # JAMA 249 (1983) 1743-1745); 0 of 3000 -> 0.000998 is the figure issue 16 quotes.
    (0, 3000, 0.000998), (0, 200, 0.014867), (0, 10, 0.258866),
    # k > 0: the one-sided 95 % upper limits of Clopper & Pearson, Biometrika 26 (1934) 404-413 (the
    # upper end of their two-sided 90 % interval), solved here by bisection of the binomial sum
    # sum_{i<=k} C(n,i) p^i (1-p)^(n-i) = 0.05 in exact integer binomials.
    (1, 10, 0.394163), (5, 100, 0.102253), (3, 3000, 0.002583),
])
def test_clopper_pearson_upper_known_values(k, n, upper):
    assert clopper_pearson_upper(k, n) == pytest.approx(upper, abs=2e-6)


@pytest.mark.parametrize('k, n', [(0, 3000), (1, 10), (7, 50), (49, 50)])
def test_clopper_pearson_bounds_are_where_the_binomial_tail_is_5_percent(k, n):
    # the definition, checked with the binomial CDF rather than the beta quantile the code uses
    assert binom.cdf(k, n, clopper_pearson_upper(k, n)) == pytest.approx(0.05, abs=1e-9)
    if k:
        assert binom.sf(k - 1, n, clopper_pearson_lower(k, n)) == pytest.approx(0.05, abs=1e-9)


def test_clopper_pearson_edges():
    assert clopper_pearson_upper(10, 10) == 1.0
    assert clopper_pearson_lower(0, 10) == 0.0
    assert clopper_pearson_lower(10, 10) == pytest.approx(0.05 ** 0.1)   # mirror of 0 of 10
    assert math.isnan(clopper_pearson_upper(0, 0)) and math.isnan(clopper_pearson_lower(0, 0))
    with pytest.raises(ValueError, match='k=4, n=3'):
        clopper_pearson_upper(4, 3)


# -- aggregation ------------------------------------------------------------------------------------

def _fix(error, m2, cases=''):
    return Outcome('FIX', '', error, m2, cases)


def _nofix(reason, cases=''):
    return Outcome('NO_FIX', reason, math.inf, math.nan, cases)


def test_group_stats_hand_computed():
    views = [_fix(1.0, 1.0), _fix(2.0, 3.9), _fix(25.0, 400.0), _fix(4.0, 10.0), _fix(3.0, math.nan),
             _nofix('few_inliers'), _nofix('few_inliers'), _nofix('off_map')]
    s = group_stats(views)
    assert (s['n'], s['fixes'], s['fix_rate']) == (8, 5, 5 / 8)
    assert s['false_fix_20m']['per_view'] == {'k': 1, 'n': 8, 'rate': 1 / 8, 'upper95': clopper_pearson_upper(1, 8)}
    assert s['false_fix_20m']['per_fix']['n'] == 5 and s['false_fix_20m']['per_fix']['rate'] == 1 / 5
    # beyond 3 sigma: m2 400 and 10, and the fix without a covariance
    assert s['false_fix_3sigma']['per_fix']['k'] == 3
    assert s['coverage_2sigma'] == 2 / 5                        # m2 1.0 and 3.9 are within 4
    assert s['coverage_2sigma_lower95'] == clopper_pearson_lower(2, 5)
    assert list(s['no_fix_reasons'].items()) == [('few_inliers', 2), ('off_map', 1)]
    assert s['fix_rate_lower95'] < 5 / 8 < s['fix_rate_upper95']


def test_group_stats_of_no_views_and_no_fixes():
    empty = group_stats([])
    assert empty['n'] == 0 and math.isnan(empty['fix_rate'])
    assert math.isnan(empty['false_fix_20m']['per_view']['upper95'])
    s = group_stats([_nofix('few_matches')] * 3)
    assert s['fixes'] == 0 and math.isnan(s['coverage_2sigma']) and s['false_fix_20m']['per_view']['k'] == 0
    assert s['false_fix_20m']['per_view']['upper95'] == pytest.approx(1 - 0.05 ** (1 / 3))


def test_per_case_counts_a_view_in_each_of_its_cases():
    views = [_fix(1.0, 1.0, 'shift'), _fix(30.0, 50.0, 'shift+water'), _nofix('few_inliers', 'water'),
             _fix(2.0, 2.0), _fix(1.0, 0.5, '')]
    t = per_case(views)
    assert list(t) == ['shift', 'water', NO_CASE, OVERALL]
    assert (t['shift']['n'], t['shift']['fixes'], t['shift']['false_fix_20m']['per_view']['k']) == (2, 2, 1)
    assert (t['water']['n'], t['water']['fixes'], t['water']['no_fix_reasons']) == (2, 1, {'few_inliers': 1})
    assert t[NO_CASE]['n'] == 2 and t[NO_CASE]['coverage_2sigma'] == 1.0
    assert t[OVERALL]['n'] == 5 and t[OVERALL]['false_fix_20m']['per_view']['k'] == 1
    assert per_case(views[:2], [['a'], []])['a']['n'] == 1


# -- hard_cases.json and samples.csv ---------------------------------------------------------------

def _record(sample_id, status='FIX', error=1.0, m2=1.0) -> SampleRecord:
    return SampleRecord(sample_id=sample_id, scene='L01', status=status, reason='' if status == 'FIX' else 'off_map',
                        detail='', error_m=error if status == 'FIX' else math.inf, error_ungated_m=error,
                        pred_x=error, pred_y=0.0, true_x=0.0, true_y=0.0, altitude_m=100.0, pitch_deg=80.0,
                        yaw_deg=0.0, n_inliers=50, n_matches=80, reproj_rms=1.0, sigma_xy_m=1.0, mahalanobis2=m2,
                        level=0, timings_ms={'total': 10.0})


def _case_file(folder, samples):
    folder.mkdir(parents=True, exist_ok=True)
    (folder / 'hard_cases.json').write_text(json.dumps({'version': 1, 'samples': samples}))


def test_case_labels_pair_records_with_their_scene_and_skip_bad_samples(tmp_path):
    a, b = tmp_path / 'a', tmp_path / 'b'   # two scenes with the same sample ids, different cases
    _case_file(a, {'L01_0001': [{'name': 'shift', 'amount': 3.0}], 'L01_0002': []})
    _case_file(b, {'L01_0001': [{'name': 'water', 'amount': 0.15, 'view_fraction': 0.3},
                                {'name': 'rotate', 'amount': 1.5}]})
    scenes = [(a, [a / 'L01_0001.npz', a / 'L01_0002.npz', a / 'L01_0003.npz']), (b, [b / 'L01_0001.npz'])]
    bad = [{'sample': str(a / 'L01_0003.npz'), 'reason': 'bad_sample'}]
    records = [_record('L01_0001'), _record('L01_0002'), _record('L01_0001', 'NO_FIX')]
    assert case_labels(scenes, records, bad) == [('shift',), (), ('water', 'rotate')]
    summary = {}
    assert annotate_run(records, scenes, bad, summary)
    assert [r.hard_cases for r in records] == ['shift', '', 'water+rotate']
    assert summary['per_case']['water']['n'] == 1 and summary['per_case']['water']['fixes'] == 0
    assert summary['per_case'][NO_CASE]['n'] == 1 and summary['per_case'][OVERALL]['n'] == 3
    with pytest.raises(ValueError, match='2 records for 3'):
        case_labels(scenes, records[:2], bad)


def test_no_hard_cases_changes_nothing(tmp_path):
    records = [_record('L01_0001')]
    summary = {}
    assert case_labels([(tmp_path, [tmp_path / 'L01_0001.npz'])], records) is None
    assert not annotate_run(records, [(tmp_path, [tmp_path / 'L01_0001.npz'])], [], summary)
    assert summary == {} and records[0].hard_cases is None
    write_report(tmp_path / 'run', records, {'samples': 1}, plots=False)
    with open(tmp_path / 'run' / 'samples.csv') as fh:
        assert 'hard_cases' not in next(csv.reader(fh))


@pytest.mark.parametrize('text, field', [
    ('{"samples": [1, 2]}', 'samples'),
    ('{"version": 1}', 'samples'),
    ('{"samples": {"L01_0001": [{"amount": 3}]}}', 'samples.L01_0001'),
    ('{"samples": {"L01_0001": "shift"}}', 'samples.L01_0001'),
    ('{"samp', None),
])
def test_malformed_hard_cases_file_names_file_and_field(tmp_path, text, field):
    (tmp_path / 'hard_cases.json').write_text(text)
    with pytest.raises(AnyVisLocFormatError) as e:
        case_labels([(tmp_path, [tmp_path / 'L01_0001.npz'])], [_record('L01_0001')])
    assert 'hard_cases.json' in str(e.value)
    assert e.value.field == field


def test_samples_csv_round_trip_with_the_case_column(tmp_path):
    records = [_record('L01_0001', error=25.0, m2=30.0), _record('L01_0002', 'NO_FIX', m2=math.nan)]
    records[0].hard_cases, records[1].hard_cases = 'shift+cars', ''
    write_report(tmp_path, records, {'samples': 2}, plots=False)
    back = outcomes_from_csv(tmp_path / 'samples.csv')
    assert back[0] == Outcome('FIX', '', 25.0, 30.0, 'shift+cars')
    assert (back[1].status, back[1].reason, back[1].error_m, back[1].hard_cases) == ('NO_FIX', 'off_map', math.inf, '')
    assert math.isnan(back[1].mahalanobis2)
    assert not (tmp_path / 'success_rate.png').exists()   # plots=False


@pytest.mark.parametrize('shift, rotate_deg, want', [
    ((3.0, 4.0), 0.0, 5.0 / math.sqrt(2.0)),
    # 1.5 deg about the centre of a 256 m square: RMS radius 256 / sqrt(6) m
    ((0.0, 0.0), 1.5, math.radians(1.5) * 256.0 / math.sqrt(6.0) / math.sqrt(2.0)),
])
def test_declared_map_sigma_is_the_rms_displacement_per_axis(tmp_path, shift, rotate_deg, want):
    (tmp_path / 'hard_cases.json').write_text(json.dumps(
        {'samples': {}, 'map_displacement': {'shift_m': list(shift), 'rotate_deg': rotate_deg}}))
    (tmp_path / 'L01_reference.json').write_text(json.dumps({'synthetic': {'spec': {'size_px': 1024, 'gsd': 0.25}}}))
    assert declared_map_sigma_m(tmp_path) == pytest.approx(want, rel=1e-9)


def test_declared_map_sigma_of_an_undisplaced_or_malformed_map(tmp_path):
    assert declared_map_sigma_m(tmp_path) is None                       # no hard_cases.json
    (tmp_path / 'hard_cases.json').write_text(json.dumps({'samples': {}, 'map_displacement':
                                                          {'shift_m': [0.0, 0.0], 'rotate_deg': 0.0}}))
    assert declared_map_sigma_m(tmp_path) is None
    (tmp_path / 'hard_cases.json').write_text(json.dumps({'samples': {}, 'map_displacement': {'shift_m': 'x'}}))
    with pytest.raises(AnyVisLocFormatError, match='map_displacement'):
        declared_map_sigma_m(tmp_path)
    (tmp_path / 'hard_cases.json').write_text(json.dumps({'samples': {}, 'map_displacement': {'rotate_deg': 2.0}}))
    with pytest.raises(AnyVisLocFormatError, match='reference.json'):
        declared_map_sigma_m(tmp_path)                                   # a rotation needs the map size


# -- the benchmark, end to end ----------------------------------------------------------------------

@pytest.mark.models
def test_bench_integrity_end_to_end(tmp_path, capsys):
    """One case x 2 views of the dev town through the fast preset: the report's structure, its
    figures against the run's own samples.csv, and the resumed second run."""
    out = tmp_path / 'bench'
    argv = ['bench', 'integrity', '--out', str(out), '--seeds', '2001', '--cases', 'shift',
            '--views-per-case', '2', '--presets', 'fast', '--quiet']
    assert main(argv) == 0
    scene = out / 'scenes' / 'shift-s2001-n2'
    run = out / 'runs' / 'fast' / 'shift-s2001-n2'
    assert sorted(p.name for p in scene.glob('*.npz')) == ['L01_0001.npz', 'L01_0002.npz']
    rows = list(csv.DictReader(open(run / 'samples.csv')))
    assert [r['hard_cases'] for r in rows] == ['shift', 'shift']
    report = json.loads((out / 'integrity.json').read_text(), parse_constant=_no_nan)
    assert report['seeds'] == [2001] and report['held_out'] is False and report['cases'] == ['shift']
    fast = report['presets']['fast']
    s = fast['by_scene_case']['shift']
    assert fast['by_scene_case'][OVERALL] == s   # one case: the overall figures are its own
    fixes = [r for r in rows if r['status'] == 'FIX']
    assert s['n'] == 2 and s['fixes'] == len(fixes)
    assert s['false_fix_20m']['per_view']['k'] == sum(float(r['error_m']) > 20.0 for r in fixes)
    assert s['false_fix_3sigma']['per_fix']['k'] == sum(not float(r['mahalanobis2']) <= 9.0 for r in fixes)
    assert s['false_fix_20m']['per_view']['upper95'] == pytest.approx(
        clopper_pearson_upper(s['false_fix_20m']['per_view']['k'], 2))
    assert sum(s['no_fix_reasons'].values()) == 2 - len(fixes)
    assert fast['by_view_case']['shift']['n'] == 2
    per_run = json.loads((run / 'summary.json').read_text(), parse_constant=_no_nan)
    assert per_run['per_case']['shift']['fixes'] == s['fixes']
    # the shifted map is localized with its declared accuracy as the covariance floor: 3 m / sqrt(2)
    assert per_run['config']['localizer']['sigma_floor_m'] == pytest.approx(3.0 / math.sqrt(2.0), abs=1e-3)
    assert report['all_presets']['stats']['n'] == 2
    assert report['all_presets']['verdict']['false_fix_20m']['rate_met'] is (s['false_fix_20m']['per_view']['k'] == 0)
    md = (out / 'integrity.md').read_text()
    assert '| shift | 2 |' in md and 'NOT held out' in md
    # resumed: nothing is rendered or localized again
    stamp = (scene / 'L01_0001.npz').stat().st_mtime_ns, (run / 'samples.csv').stat().st_mtime_ns
    capsys.readouterr()
    assert main(argv) == 0
    assert '[integrity]' not in capsys.readouterr().out
    assert ((scene / 'L01_0001.npz').stat().st_mtime_ns, (run / 'samples.csv').stat().st_mtime_ns) == stamp
    # --report-only: what is complete, and the rest named as missing (2 seeds x 2 views = 4 per case)
    assert main(argv[:5] + ['2001,2002', '--cases', 'shift', '--views-per-case', '4', '--presets', 'fast',
                            '--report-only']) == 0
    partial = json.loads((out / 'integrity.json').read_text(), parse_constant=_no_nan)
    assert partial['missing_runs'] == ['fast shift seed 2002']
    assert partial['presets']['fast']['by_scene_case']['shift'] == s
    assert not (out / 'scenes' / 'shift-s2002-n2').exists()


def test_bench_integrity_rejects_bad_options(tmp_path, capsys):
    for opt in (['--seeds', '9-3'], ['--presets', 'fast:0'], ['--presets', 'nosuch'], ['--cases', 'snow'],
                ['--views-per-case', '0']):
        assert main(['bench', 'integrity', '--out', str(tmp_path), *opt]) == 2
        assert 'anyvisloc bench integrity:' in capsys.readouterr().err
    assert not any(tmp_path.iterdir())
