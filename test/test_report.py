"""Shared report code: scoring, summary, tables, strict JSON files; and the dataset priors."""
from __future__ import annotations

import csv
import json
import math

import numpy as np
import pytest

from anyvisloc_ros.core.camera import Camera, Pose, attitude_to_R
from anyvisloc_ros.core.localizer import Reason, Result, Status
from anyvisloc_ros.core.refmap import ReferenceMap
from anyvisloc_ros.data.anyvisloc import sample_from_pose
from anyvisloc_ros.data.priors import PriorNoise, make_prior
from anyvisloc_ros.errors import ConfigError
from anyvisloc_ros.tools.common.report import (CHI2_2DOF_2SIGMA, SampleRecord, compare_table, json_text, score_sample,
                                               strict_json, summarize, write_report)
from anyvisloc_ros.tools.common.runner import config_from_args


def _no_nan(name):
    raise ValueError(f"not strict JSON: {name}")


def strict_loads(text: str):
    return json.loads(text, parse_constant=_no_nan)


def _record(i: int, status: str, error: float, pitch: float, m2: float = float('nan')) -> SampleRecord:
    e = error if status == 'FIX' else math.inf
    return SampleRecord(sample_id=f"L01_{i:04d}", scene='L01', status=status, reason='' if status == 'FIX' else 'off_map',
                        detail='', error_m=e, error_ungated_m=error, pred_x=error, pred_y=0.0, true_x=0.0, true_y=0.0,
                        altitude_m=120.0, pitch_deg=pitch, yaw_deg=0.0, n_inliers=50, n_matches=80, reproj_rms=1.0,
                        sigma_xy_m=2.0, mahalanobis2=m2, level=0, view_gsd_m=0.5, timings_ms={'total': 100.0 + i})


@pytest.fixture(scope='module')
def cfg():
    return config_from_args('fast', None, [])


@pytest.fixture()
def records():
    return [_record(0, 'FIX', 0.5, 80.0, m2=1.0), _record(1, 'FIX', 4.0, 50.0, m2=9.0),
            _record(2, 'NO_FIX', 30.0, 30.0), _record(3, 'FIX', 15.0, 30.0, m2=3.0)]


def test_summary_hand_computed(records, cfg):
    s = summarize(records, cfg, {'name': 'a'})
    assert (s['samples'], s['fixes'], s['name']) == (4, 3, 'a')
    assert s['accuracy']['A@1m'] == 0.25 and s['accuracy']['A@5m'] == 0.5 and s['accuracy']['A@20m'] == 0.75
    assert s['accuracy_ungated']['A@5m'] == 0.5 and s['accuracy_ungated']['A@20m'] == 0.75
    assert s['median_error_m'] == 4.0
    assert s['bands']['pitch>=45']['n'] == 2 and s['bands']['pitch>=45']['accuracy']['A@5m'] == 1.0
    assert s['bands']['pitch20-45']['accuracy']['A@5m'] == 0.0
    assert s['failures'] == {'off_map': 1}
    assert s['integrity']['fix_rate'] == 0.75
    assert s['integrity']['within_2sigma'] == pytest.approx(2 / 3)   # m2 1 and 3 are <= 4, 9 is not
    assert s['integrity']['nees'] == pytest.approx((1.0 + 9.0 + 3.0) / 3 / 2)
    assert s['integrity']['error_in_view_px']['p50'] == 8.0           # 4 m at 0.5 m/px
    assert s['timing_ms']['total']['p50'] == 101.5
    assert CHI2_2DOF_2SIGMA == 4.0


def test_report_files_are_strict_json(tmp_path, records, cfg):
    no_fix = [_record(0, 'NO_FIX', math.inf, 60.0)]    # nothing fixed: medians and recalls are NaN
    s = summarize(no_fix, cfg, {'name': 'none'})
    assert math.isnan(s['median_error_m'])
    write_report(tmp_path, no_fix, s, bad=[{'sample': 'x.npz', 'reason': 'bad_sample', 'detail': 'truncated'}])
    back = strict_loads((tmp_path / 'summary.json').read_text())
    assert back['median_error_m'] is None and back['R@1'] is None and back['samples'] == 1
    assert back['accuracy']['A@5m'] == 0.0
    assert back['config']['localizer'] == s['config']['localizer']
    lines = [strict_loads(line) for line in (tmp_path / 'failed.jsonl').read_text().splitlines()]
    assert lines[0]['sample_id'] == 'L01_0000' and lines[0]['error_ungated_m'] is None
    assert lines[1] == {'sample': 'x.npz', 'reason': 'bad_sample', 'detail': 'truncated'}
    with open(tmp_path / 'samples.csv', newline='') as fh:
        rows = list(csv.DictReader(fh))
    assert rows[0]['status'] == 'NO_FIX' and float(rows[0]['total_ms']) == 100.0
    for name in ('success_rate.png', 'error_vs_pitch.png', 'error_vs_altitude.png', 'positions.png'):
        assert (tmp_path / name).stat().st_size > 0, name
    with pytest.raises(ValueError, match='not strict JSON: NaN'):
        strict_loads(json.dumps({'x': float('nan')}))   # the checker itself bites


def test_strict_json_converts_numpy_and_non_finite():
    got = strict_json({'a': np.float32(1.5), 'b': [np.inf, -np.inf, np.nan], 'c': np.array([1, 2]), 'd': (np.int64(3),)})
    assert got == {'a': 1.5, 'b': [None, None, None], 'c': [1, 2], 'd': [3]}
    assert json_text({'x': math.nan}, indent=None) == '{"x": null}'


def test_compare_table_rows(records, cfg):
    a = summarize(records, cfg, {'name': 'fast'})
    b = summarize(records[:2], cfg, {'name': 'sift'})
    lines = compare_table(a, b).splitlines()
    assert lines[0] == '| metric | fast | sift |'
    assert '| A@5m (FIX) | 50.0 | 100.0 |' in lines
    assert '| A@5m pitch>=45 (FIX) | 100.0 | 100.0 |' in lines
    assert '| median_error_m | 4.000 | 2.250 |' in lines


@pytest.fixture()
def flat_map():
    ortho = np.full((100, 100, 3), 128, np.uint8)
    return ReferenceMap.from_arrays(ortho, np.full((50, 50), 20.0, np.float32), 1.0, 2.0)


def _sample(x=40.0, y=-40.0, z=150.0):
    cam = Camera(K=np.array([[300.0, 0, 160], [0, 300.0, 120], [0, 0, 1]]), width=320, height=240)
    pose = Pose(R=attitude_to_R(0.0, 20.0, 45.0), C=np.array([x, y, z]))
    return sample_from_pose('L01_0001', 'L01', np.zeros((240, 320, 3), np.uint8), cam, pose)


def test_score_sample_of_a_fix_and_a_no_fix(flat_map):
    s = _sample()
    cov = np.diag([4.0, 1.0, 1.0, 0.01, 0.01, 0.01])
    fix = Result(Status.FIX, None, pose=Pose(R=s.pose.R, C=s.pose.C + [3.0, 4.0, 0.0]), covariance=cov, level=1,
                 view_gsd_m=0.4, timings_ms={'total': 12.0})
    r = score_sample(s, fix, None, flat_map)
    assert (r.status, r.error_m, r.error_ungated_m) == ('FIX', 5.0, 5.0)
    assert r.mahalanobis2 == pytest.approx(9 / 4 + 16 / 1)
    assert r.altitude_m == 130.0 and r.pitch_deg == pytest.approx(70.0) and r.dsm_cell_m == 2.0
    assert (r.cov_xx, r.cov_xy, r.cov_yy) == (4.0, 0.0, 1.0)
    miss = Result(Status.NO_FIX, Reason.OFF_MAP, detail='outside', pose=Pose(R=s.pose.R, C=s.pose.C + [6.0, 8.0, 0]))
    r = score_sample(s, miss, None, flat_map)
    assert (r.status, r.reason, r.error_m, r.error_ungated_m) == ('NO_FIX', 'off_map', math.inf, 10.0)
    assert math.isnan(r.recall1)


def test_prior_noise_is_validated():
    with pytest.raises(ConfigError, match='yaw_deg'):
        PriorNoise(yaw_deg=-1.0)
    with pytest.raises(ConfigError, match='altitude_m'):
        PriorNoise(altitude_m=float('nan'))
    with pytest.raises(ConfigError, match='seed'):
        PriorNoise(seed=1.5)
    assert PriorNoise(5, 3, 2).position_m == -1.0


def test_make_prior_exact_and_noisy(flat_map):
    s = _sample()
    p = make_prior(s, flat_map, PriorNoise(position_m=0.0), PriorNoise().rng(), 'agl')
    np.testing.assert_allclose(p.attitude, s.pose.R, atol=1e-12)
    assert p.altitude == 130.0 and p.altitude_ref == 'agl'
    np.testing.assert_array_equal(p.position, s.pose.C[:2])
    np.testing.assert_array_equal(p.position_cov, np.eye(2))
    noise = PriorNoise(yaw_deg=10.0, altitude_m=5.0, seed=7)
    a = make_prior(s, flat_map, noise, noise.rng())
    b = make_prior(s, flat_map, noise, noise.rng())
    assert a.altitude == b.altitude != 150.0 and a.position is None
    np.testing.assert_array_equal(a.attitude, b.attitude)
    assert not np.allclose(a.attitude, s.pose.R)
