"""`anyvisloc calibrate`: refitting one covariance term from a run's samples.csv."""
from __future__ import annotations

import csv
import json
import math

import numpy as np
import pytest

from anyvisloc_ros.cli import main
from anyvisloc_ros.tools.evaluation.calibrate import Fixes, coverage, fit, load_fixes


def _fixes(n: int, sigma_true: float, cell: float, base: float, seed: int = 0) -> Fixes:
    rng = np.random.default_rng(seed)
    err = rng.normal(0.0, sigma_true, (n, 2))
    jac = np.full(n, 0.01)                       # a far too confident Jacobian term, m^2
    var = jac + (base * cell) ** 2
    return Fixes(err, var[:, None, None] * np.eye(2), np.full(n, cell))


def test_fit_recovers_the_analytic_value():
    # Errors ~ N(0, 3^2 I) and the term (f * 30 m)^2 dominating: d^2 = |e|^2 / (900 f^2) is
    # chi-square(2) * 9 / (900 f^2), and P(chi2_2 <= x) = 1 - exp(-x / 2) = 0.95 at x = 5.99.
    f = _fixes(40000, 3.0, 30.0, base=0.05)
    want = math.sqrt(9.0 * -2.0 * math.log(0.05) / (900.0 * 4.0))      # 0.1224
    got = fit(f, base=0.05, target=0.95)
    assert got == pytest.approx(want, rel=0.02)
    assert coverage(f, got, 0.05)[0] >= 0.95
    assert coverage(f, 0.9 * got, 0.05)[0] < 0.95
    # an already conservative value fits to a smaller one, never below zero
    assert 0.0 <= fit(_fixes(4000, 3.0, 30.0, base=0.5), base=0.5, target=0.5) < 0.5


def test_load_and_cli_on_a_run_folder(tmp_path, capsys):
    f = _fixes(400, 2.0, 30.0, base=0.15, seed=1)
    cols = ['sample_id', 'status', 'pred_x', 'pred_y', 'true_x', 'true_y', 'cov_xx', 'cov_xy', 'cov_yy',
            'dsm_cell_m', 'view_gsd_m']
    with open(tmp_path / 'samples.csv', 'w', newline='') as fh:
        w = csv.writer(fh)
        w.writerow(cols)
        for i, (e, c) in enumerate(zip(f.error, f.cov)):
            w.writerow([f's{i}', 'FIX', 100 + e[0], 50 + e[1], 100, 50, c[0, 0], c[0, 1], c[1, 1], 30.0, 0.3])
        w.writerow(['bad', 'NO_FIX', 'nan', 'nan', 1, 1, 'nan', 'nan', 'nan', 30.0, 'nan'])
    (tmp_path / 'summary.json').write_text(json.dumps({'config': {'localizer': {'sigma_dsm_fraction': 0.15}}}))
    loaded = load_fixes(tmp_path, 'dsm')
    assert len(loaded) == 400
    np.testing.assert_allclose(loaded.error, f.error, atol=1e-9)
    assert main(['calibrate', str(tmp_path), '--target', '0.9']) == 0
    out = capsys.readouterr().out
    value = float(out.strip().splitlines()[-1].split(':')[-1])
    assert coverage(loaded, value, 0.15)[0] >= 0.9 > coverage(loaded, value - 0.01, 0.15)[0]


def test_a_run_without_covariance_columns_is_refused(tmp_path):
    (tmp_path / 'samples.csv').write_text('sample_id,status,pred_x,pred_y,true_x,true_y\ns0,FIX,1,1,1,1\n')
    with pytest.raises(ValueError, match='covariance columns'):
        load_fixes(tmp_path, 'dsm')
    # the CLI says why and exits 2 instead of a traceback (no summary.json here either)
    assert main(['calibrate', str(tmp_path)]) == 2


def _write_run(folder, f: Fixes, key: str, base: float, col: str, unit: float) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    with open(folder / 'samples.csv', 'w', newline='') as fh:
        w = csv.writer(fh)
        w.writerow(['sample_id', 'status', 'pred_x', 'pred_y', 'true_x', 'true_y', 'cov_xx', 'cov_xy', 'cov_yy', col])
        for i, (e, c) in enumerate(zip(f.error, f.cov)):
            w.writerow([f's{i}', 'FIX', e[0], e[1], 0, 0, c[0, 0], c[0, 1], c[1, 1], unit])
    (folder / 'summary.json').write_text(json.dumps({'config': {'localizer': {key: base}}}))


def test_several_runs_get_the_value_that_brings_each_to_the_target(tmp_path, capsys):
    # two "cases": errors of 1 m and of 3 m, the query term multiplying a 0.5 m footprint
    easy, hard = _fixes(2000, 1.0, 0.5, base=0.0, seed=2), _fixes(2000, 3.0, 0.5, base=0.0, seed=3)
    _write_run(tmp_path / 'easy', easy, 'sigma_query_px', 0.0, 'query_gsd_m', 0.5)
    _write_run(tmp_path / 'hard', hard, 'sigma_query_px', 0.0, 'query_gsd_m', 0.5)
    assert main(['calibrate', str(tmp_path / 'easy'), str(tmp_path / 'hard'), '--term', 'query',
                 '--target', '0.9']) == 0
    value = float(capsys.readouterr().out.strip().splitlines()[-1].split(':')[-1])
    hard_alone = fit(load_fixes(tmp_path / 'hard', 'query'), 0.0, 0.9)
    assert value == pytest.approx(hard_alone, abs=1e-9)
    assert value > fit(load_fixes(tmp_path / 'easy', 'query'), 0.0, 0.9)
    for run in (easy, hard):
        assert coverage(Fixes(run.error, run.cov, np.full(len(run), 0.5)), value, 0.0)[0] >= 0.9
