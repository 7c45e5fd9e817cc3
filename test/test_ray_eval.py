"""``anyvisloc evaluate``: resumable runs, and samples spread over a real local Ray instance.

A small synthetic town and six rendered views, localized with the ``sift`` preset (the global
descriptor is the exported ONNX model).  The serial run is the reference: a resumed run, a Ray
run and a Ray run that loses a worker half-way all write the same ``samples.csv`` rows (apart
from the timing column) and the same ``summary.json`` metrics.  Ray runs with 2 CPUs on
loopback, a small object store and no dashboard.
"""
from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from anyvisloc_ros.cli import main
from anyvisloc_ros.core.onnx_models import ModelError, load_manifest
from anyvisloc_ros.tools.common.runner import RunOptions, collect_sample_paths, config_from_args
from anyvisloc_ros.tools.evaluation.checkpoint import RECORDS_FILE
from anyvisloc_ros.tools.evaluation.evaljob import RunSpec, evaluate_runs
from anyvisloc_ros.tools.evaluation.ray_eval import INSTALL_HINT, RayPool, ray_installed

pytestmark = pytest.mark.models

N_VIEWS = 6
needs_ray = pytest.mark.skipif(not ray_installed(), reason="Ray is not installed (pip install '.[scale]')")


@pytest.fixture(scope='module')
def scene(tmp_path_factory):
    try:
        if 'effnet_lite0_gem' not in load_manifest():
            raise ModelError('no effnet_lite0_gem in the manifest')
    except ModelError as e:
        pytest.skip(f"the global descriptor model is missing ({e}); run `anyvisloc export-models`")
    from anyvisloc_ros.data.maps import open_anyvisloc
    from anyvisloc_ros.data.synthetic.town import TownSpec, generate_town
    from anyvisloc_ros.data.synthetic.views import ViewSamplingConfig, render_views, sample_views

    root = tmp_path_factory.mktemp('ray_eval')
    town = generate_town(TownSpec(seed=4, size_px=800, gsd=0.5, dsm_gsd=1.0), root / 'scene')
    views = sample_views(open_anyvisloc(town, 'aerial'),
                         ViewSamplingConfig(n=N_VIEWS, seed=3, altitude_range=(100.0, 140.0),
                                            pitch_range=(60.0, 90.0), width=480, height=360))
    render_views(open_anyvisloc(town, 'aerial'), views, root / 'views', 'L01', progress=False)
    (root / 'views' / 'source.json').write_text(json.dumps({'scene': str(town), 'mode': 'aerial'}))
    sets = ['gallery.altitude_min_m=90', 'gallery.altitude_max_m=150', f"gallery.cache_dir={root / 'cache'}"]
    return root, sets


def _argv(scene, out, *extra):
    root, sets = scene
    return ['evaluate', str(root / 'views'), '--preset', 'sift', *(a for s in sets for a in ('--set', s)),
            '--out', str(out), '--no-progress', *extra]


def _rows(out: Path) -> list[dict]:
    with open(out / 'samples.csv') as fh:
        rows = list(csv.DictReader(fh))
    for r in rows:
        r.pop('total_ms')   # the one timing column
    return rows


def _metrics(out: Path) -> dict:
    s = json.loads((out / 'summary.json').read_text())
    s.pop('timing_ms')
    return s


def _failed(out: Path) -> list[dict]:
    return [json.loads(line) for line in (out / 'failed.jsonl').read_text().splitlines()]


@pytest.fixture(scope='module')
def serial(scene):
    out = scene[0] / 'serial'
    assert main(_argv(scene, out)) == 0
    rows = _rows(out)
    assert [r['sample_id'] for r in rows] == [f"L01_{i:04d}" for i in range(1, N_VIEWS + 1)]
    assert sum(r['status'] == 'FIX' for r in rows) >= N_VIEWS - 1   # a meaningful reference
    return out


def test_a_rerun_resumes_and_skips_the_samples_done(scene, serial):
    out = scene[0] / 'resumed'
    assert main(_argv(scene, out, '--limit', '3')) == 0
    first = (out / RECORDS_FILE).read_text().splitlines()
    assert len(first) == 1 + 3   # the settings line, then one line per sample
    assert main(_argv(scene, out)) == 0
    lines = (out / RECORDS_FILE).read_text().splitlines()
    assert len(lines) == 1 + N_VIEWS
    assert lines[:4] == first   # the three done were not run again: their lines, timings included, stand
    with open(out / 'samples.csv') as fh:
        totals = [r['total_ms'] for r in csv.DictReader(fh)]
    assert totals[:3] == [str(json.loads(x)['record']['timings_ms']['total']) for x in first[1:]]
    assert _rows(out) == _rows(serial)
    assert _metrics(out) == _metrics(serial)


def test_a_rerun_with_other_settings_is_refused(scene, serial, tmp_path, capsys):
    out = tmp_path / 'run'
    assert main(_argv(scene, out, '--limit', '1')) == 0
    capsys.readouterr()
    assert main(_argv(scene, out, '--limit', '1', '--set', 'localizer.top_n=2')) == 2
    err = capsys.readouterr().err
    assert f"{out / RECORDS_FILE} was made with other settings (config.localizer.top_n differ)" in err


def test_a_partial_last_line_is_run_again(scene, serial, tmp_path):
    out = tmp_path / 'run'
    assert main(_argv(scene, out, '--limit', '2')) == 0
    text = (out / RECORDS_FILE).read_text().splitlines()
    (out / RECORDS_FILE).write_text('\n'.join(text[:2]) + '\n' + text[2][:40])   # killed mid-write
    assert main(_argv(scene, out, '--limit', '2')) == 0
    assert _rows(out) == _rows(serial)[:2]


def test_ray_missing_says_how_to_install(scene, tmp_path):
    """With Ray not importable, ``--ray`` answers one line on how to install it, exit 2."""
    code = ("import sys; sys.modules['ray'] = None; from anyvisloc_ros.cli import main; "
            f"sys.exit(main({_argv(scene, tmp_path / 'run', '--ray')!r}))")
    p = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True, timeout=120,
                       env={**os.environ, 'PYTHONPATH': os.pathsep.join(sys.path)})
    assert p.returncode == 2
    assert p.stderr.strip().splitlines()[-1] == f"anyvisloc evaluate: --ray: {INSTALL_HINT}"
    assert "pip install '.[scale]'" in INSTALL_HINT
    assert not (tmp_path / 'run').exists()


@pytest.fixture(scope='module')
def ray_local():
    if not ray_installed():
        pytest.skip("Ray is not installed (pip install '.[scale]')")
    import ray
    ray.init(address='local', num_cpus=2, object_store_memory=80 * 1024 ** 2, include_dashboard=False,
             log_to_driver=False)
    yield ray
    ray.shutdown()


@needs_ray
def test_ray_run_equals_the_serial_run(scene, serial, ray_local):
    out = scene[0] / 'ray'
    assert main(_argv(scene, out, '--ray', '--workers', '2')) == 0
    assert _rows(out) == _rows(serial)
    assert _metrics(out) == _metrics(serial)
    assert not any(f['reason'] == 'retried' for f in _failed(out))


@needs_ray
def test_a_killed_worker_has_its_samples_retried(scene, serial, ray_local):
    root, sets = scene
    out = root / 'ray_killed'
    pool = RayPool(workers=2)
    killed = []

    def kill_one_worker_mid_run():
        # Once the first sample is in, both workers hold queued samples: kill one of them.
        deadline = time.monotonic() + 600
        while time.monotonic() < deadline:
            f = out / RECORDS_FILE
            pids = pool.worker_pids
            if pids and f.exists() and len(f.read_text().splitlines()) >= 2:
                pid = pids[0]
                os.kill(pid, signal.SIGKILL)
                killed.append(pid)
                return
            time.sleep(0.05)

    killer = threading.Thread(target=kill_one_worker_mid_run, daemon=True)
    killer.start()
    opts = RunOptions(mode='aerial')
    evaluate_runs([RunSpec('sift', config_from_args('sift', None, sets))],
                  collect_sample_paths(root / 'views', None), out, opts, pool, progress=False)
    killer.join(timeout=5)
    assert len(killed) == 1
    # Every sample exactly once, and the same results as the serial run.
    assert _rows(out) == _rows(serial)
    assert _metrics(out) == _metrics(serial)
    lines = (out / RECORDS_FILE).read_text().splitlines()[1:]
    samples = [json.loads(x)['sample'] for x in lines]
    assert len(samples) == N_VIEWS and len(set(samples)) == N_VIEWS
    retried = [f for f in _failed(out) if f['reason'] == 'retried']
    assert retried, "the killed worker held queued samples, and failed.jsonl names them"
    for f in retried:
        assert f['attempts'] >= 2 and f['sample_id'].startswith('L01_')
    assert {f['sample'] for f in retried} == {json.loads(x)['sample'] for x in lines if json.loads(x)['attempts'] > 1}


def test_each_sample_has_its_own_prior_noise():
    """A sample's noise depends on the seed and its place in its scene, not on what ran before."""
    from anyvisloc_ros.data.priors import PriorNoise
    noise = PriorNoise(yaw_deg=5.0, seed=1)
    draws = {i: noise.rng(i).normal(size=3).tolist() for i in range(4)}
    assert [noise.rng(i).normal(size=3).tolist() for i in (3, 1, 0, 2)] == [draws[i] for i in (3, 1, 0, 2)]
    assert len({tuple(v) for v in draws.values()}) == 4
    assert PriorNoise(yaw_deg=5.0, seed=2).rng(0).normal(size=3).tolist() != draws[0]


def test_a_checkpoint_record_reads_back_bit_for_bit():
    import math
    from dataclasses import asdict

    import numpy as np

    from anyvisloc_ros.tools.common.report import SampleRecord, json_text
    from anyvisloc_ros.tools.evaluation.checkpoint import record_from_json, record_to_json
    rec = SampleRecord(sample_id='L01_0007', scene='L01', status='NO_FIX', reason='few_inliers', detail='12 < 35',
                       error_m=math.inf, error_ungated_m=0.1 + 0.2, pred_x=np.float64(1 / 3), pred_y=-math.inf,
                       true_x=2.5, true_y=-7.25, altitude_m=120.0, pitch_deg=61.0, yaw_deg=359.9, n_inliers=np.int64(12),
                       n_matches=40, reproj_rms=math.nan, sigma_xy_m=3.0, mahalanobis2=math.nan, level=2,
                       retrieved_all=True, timings_ms={'total': 251.125, 'pnp': 1e-9})
    text = json_text(record_to_json(rec), indent=None)
    assert 'NaN' not in text and 'Infinity' not in text   # strict JSON
    back = record_from_json(json.loads(text))
    for name, value in asdict(rec).items():
        got = getattr(back, name)
        assert got == value or (math.isnan(got) and math.isnan(value)), name
        assert type(got) is type(value.item() if isinstance(value, np.generic) else value), name
    assert back.error_m == math.inf and back.pred_y == -math.inf and math.isnan(back.reproj_rms)
    assert back.error_ungated_m == 0.1 + 0.2 and back.n_inliers == 12 and back.retrieved_all is True
