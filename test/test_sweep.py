"""``anyvisloc sweep GRID.yaml``: the grid file, the N-column comparison, and a sweep on a real
local Ray instance (2 CPUs on loopback) whose table is complete."""
from __future__ import annotations

import csv
import json
import math

import pytest

from anyvisloc_ros.cli import main
from anyvisloc_ros.core.onnx_models import ModelError, load_manifest
from anyvisloc_ros.errors import ConfigError
from anyvisloc_ros.tools.common.report import SampleRecord, compare_rows, compare_table, summarize
from anyvisloc_ros.tools.common.runner import config_from_args
from anyvisloc_ros.tools.evaluation.ray_eval import ray_installed
from anyvisloc_ros.tools.evaluation.sweep import read_grid


def _write(tmp_path, text: str):
    p = tmp_path / 'grid.yaml'
    p.write_text(text)
    return p


def test_grid_is_the_product_of_its_axes_plus_the_listed_runs(tmp_path):
    p = _write(tmp_path, """
scenes: views
base: {preset: fast, set: {localizer.shortlist: 50}}
grid:
  preset: [fast, accurate]
  localizer.top_n: [3, 7]
runs:
  - {name: strict, set: {localizer.top_n: 2}}
""")
    specs, scenes = read_grid(p)
    assert scenes == tmp_path / 'views'
    assert [s.name for s in specs] == ['preset=fast,localizer.top_n=3', 'preset=fast,localizer.top_n=7',
                                       'preset=accurate,localizer.top_n=3', 'preset=accurate,localizer.top_n=7',
                                       'strict']
    assert [s.cfg.localizer.top_n for s in specs] == [3, 7, 3, 7, 2]
    assert all(s.cfg.localizer.shortlist == 50 for s in specs)   # base applies to each run
    assert specs[2].cfg == config_from_args('accurate', None, ['localizer.shortlist=50', 'localizer.top_n=3'])
    assert specs[4].cfg == config_from_args('fast', None, ['localizer.shortlist=50', 'localizer.top_n=2'])


@pytest.mark.parametrize('text, message', [
    ("grid: {localizer.top_n: [3]}\nextra: 1\n", "unknown keys ['extra']"),
    ("grid: {localizer.top_n: []}\n", "[grid]: a mapping of config leaf"),
    ("runs: [{set: {localizer.top_n: 3}}]\n", "[runs[0].name]: each listed run needs a name"),
    ("runs: [{name: a}, {name: a}]\n", "run names must differ, ['a'] repeat"),
    ("base: {preset: fast}\n", "names no runs"),
    ("grid: {localizer.no_such_leaf: [1]}\n", "no_such_leaf"),
])
def test_a_bad_grid_file_is_named_in_the_error(tmp_path, text, message):
    p = _write(tmp_path, text)
    with pytest.raises(ConfigError) as e:
        read_grid(p)
    assert message in str(e.value)


def test_a_bad_grid_file_exits_2_with_one_line(tmp_path, capsys):
    p = _write(tmp_path, "runs: [{name: a, sett: {}}]\n")
    assert main(['sweep', str(p), str(tmp_path)]) == 2
    assert capsys.readouterr().err.strip() == (f"anyvisloc sweep: {p} [runs[0]]: unknown keys ['sett'] "
                                               "(known: ['config', 'name', 'preset', 'set'])")


def _summary(name, errors):
    recs = [SampleRecord(sample_id=f"L01_{i:04d}", scene='L01', status='FIX' if math.isfinite(e) else 'NO_FIX',
                         reason='' if math.isfinite(e) else 'few_inliers', detail='', error_m=e, error_ungated_m=e,
                         pred_x=0.0, pred_y=0.0, true_x=0.0, true_y=0.0, altitude_m=100.0, pitch_deg=70.0,
                         yaw_deg=0.0, n_inliers=50, n_matches=80, reproj_rms=1.0, sigma_xy_m=1.0, mahalanobis2=1.0,
                         level=0, timings_ms={'total': 100.0 * (i + 1)})
            for i, e in enumerate(errors)]
    return summarize(recs, config_from_args('fast', None, []), {'name': name})


def test_compare_table_has_one_column_per_run():
    runs = [_summary('a', [0.5, 2.0]), _summary('b', [4.0, math.inf]), _summary('c', [30.0, 30.0])]
    lines = compare_table(*runs).splitlines()
    assert lines[0] == '| metric | a | b | c |'
    assert lines[1] == '|---|---|---|---|'
    assert '| samples | 2 | 2 | 2 |' in lines
    assert '| fixes | 2 | 1 | 2 |' in lines
    assert '| A@1m (FIX) | 50.0 | 0.0 | 0.0 |' in lines
    assert '| A@5m (FIX) | 100.0 | 50.0 | 0.0 |' in lines
    assert '| median_error_m | 1.250 | 4.000 | 30.000 |' in lines
    assert '| total ms p50 | 150 | 150 | 150 |' in lines
    # The markdown and the CSV are the same rows.
    assert len(lines) == 2 + len(compare_rows(runs))


@pytest.fixture(scope='module')
def scene(tmp_path_factory):
    if not ray_installed():
        pytest.skip("Ray is not installed (pip install '.[scale]')")
    try:
        if 'effnet_lite0_gem' not in load_manifest():
            raise ModelError('no effnet_lite0_gem in the manifest')
    except ModelError as e:
        pytest.skip(f"the global descriptor model is missing ({e}); run `anyvisloc export-models`")
    from anyvisloc_ros.data.maps import open_anyvisloc
    from anyvisloc_ros.data.synthetic.town import TownSpec, generate_town
    from anyvisloc_ros.data.synthetic.views import ViewSamplingConfig, render_views, sample_views

    root = tmp_path_factory.mktemp('sweep')
    town = generate_town(TownSpec(seed=4, size_px=800, gsd=0.5, dsm_gsd=1.0), root / 'scene')
    refmap = open_anyvisloc(town, 'aerial')
    views = sample_views(refmap, ViewSamplingConfig(n=3, seed=5, altitude_range=(100.0, 140.0),
                                                    pitch_range=(60.0, 90.0), width=480, height=360))
    render_views(refmap, views, root / 'views', 'L01', progress=False)
    (root / 'views' / 'source.json').write_text(json.dumps({'scene': str(town), 'mode': 'aerial'}))
    return root


@pytest.mark.models
def test_sweep_on_ray_writes_a_complete_table(scene):
    import ray
    grid = scene / 'grid.yaml'
    grid.write_text(f"""
scenes: views
base:
  preset: sift
  set: {{gallery.altitude_min_m: 90, gallery.altitude_max_m: 150, gallery.cache_dir: {scene / 'cache'}}}
grid:
  localizer.top_n: [1, 3]
""")
    out = scene / 'out'
    ray.init(address='local', num_cpus=2, object_store_memory=80 * 1024 ** 2, include_dashboard=False,
             log_to_driver=False)
    try:
        assert main(['sweep', str(grid), '--out', str(out), '--ray', '--workers', '2', '--no-progress']) == 0
    finally:
        ray.shutdown()
    names = ['localizer.top_n=1', 'localizer.top_n=3']
    for name in names:
        s = json.loads((out / name / 'summary.json').read_text())
        assert s['name'] == name and s['samples'] == 3
        assert s['config']['localizer']['top_n'] == int(name[-1])
        with open(out / name / 'samples.csv') as fh:
            assert len(list(csv.DictReader(fh))) == 3
    with open(out / 'compare.csv') as fh:
        rows = list(csv.reader(fh))
    assert rows[0] == ['metric'] + names
    table = {r[0]: r[1:] for r in rows[1:]}
    assert list(table) == [label for label, _, _ in compare_rows([s, s])]
    assert table['samples'] == ['3', '3']
    # Every cell is filled but those of the pitch bands these views (60-90 deg) have none in.
    no_views = {f"A@5m {b} (FIX)" for b in ('pitch>=45', 'pitch20-45', 'pitch<60') if s['bands'][b]['n'] == 0}
    assert no_views == {'A@5m pitch20-45 (FIX)', 'A@5m pitch<60 (FIX)'}
    assert {k for k, v in table.items() if '' in v} == no_views
    assert all(table[k] == ['', ''] for k in no_views)
    assert all(len(v) == 2 for v in table.values())
    md = (out / 'compare.md').read_text().splitlines()
    assert md[0] == f"| metric | {names[0]} | {names[1]} |"
    assert len(md) == 2 + len(rows) - 1
    assert [s['name'] for s in json.loads((out / 'compare.json').read_text())] == names
