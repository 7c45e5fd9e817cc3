"""A short replayer bag evaluated through the real gallery and localizer nodes over DDS.

The chain under test is the one ``make demo`` runs: town -> rendered views -> ``replay`` (MCAP)
-> ``evaluate --bag`` (player node + both node processes) -> report scored against the bag's
ground truth.  SIFT keeps it free of the slower learned matchers; the global descriptor is the
exported ONNX model.
"""
from __future__ import annotations

import json

import pytest

pytestmark = pytest.mark.ros

rclpy = pytest.importorskip('rclpy', reason='rclpy (ros-jazzy-rclpy) is not installed')

from helpers import town_bag  # noqa: E402


@pytest.fixture(scope='module')
def bag_setup(tmp_path_factory):
    return town_bag(tmp_path_factory.mktemp('bag_eval'))


def test_bag_through_the_nodes(bag_setup, monkeypatch):
    from anyvisloc_ros.tools.common.dds_domain import claim_domain
    from anyvisloc_ros.tools.common.runner import config_from_args
    from anyvisloc_ros.tools.evaluation.dds_eval import evaluate_bag

    root, scene, bag, views = bag_setup
    monkeypatch.setenv('ROS_DOMAIN_ID', str(claim_domain()))
    cfg = config_from_args('sift', None, ['gallery.altitude_min_m=90', 'gallery.altitude_max_m=150',
                                          f"gallery.cache_dir={root / 'cache'}"])
    out = root / 'report'
    s = evaluate_bag(bag, cfg, out, map_path=str(scene), mode='aerial', rate='max', progress=False,
                              answer_timeout_s=60.0, startup_timeout_s=240.0)
    assert s['samples'] == len(views)
    # Every frame got an answer from the localizer (FIX or NO_FIX), and the fixes are right.
    assert s['failures'].get('no_answer', 0) == 0
    assert s['fixes'] >= len(views) - 1
    assert s['accuracy']['A@5m'] >= (len(views) - 1) / len(views)
    assert s['latency_dds_ms']['p50'] > 0
    for name in ('summary.json', 'samples.csv', 'failed.jsonl', 'success_rate.png', 'positions.png'):
        assert (out / name).exists(), name
    # The node outputs were recorded to an MCAP that reads back.
    from anyvisloc_ros.tools.common.bagio import bag_topics
    topics = bag_topics(out / 'outputs')
    assert topics['/localizer/fix'][1] == len(views)
    assert topics['/localizer/pose'][1] == s['fixes']
    summary = json.loads((out / 'summary.json').read_text(), parse_constant=_no_nan)
    assert summary['samples'] == len(views) and summary['fixes'] == s['fixes']
    assert topics['/localizer/outcome'][1] == len(views)      # one per-frame outcome each


def test_no_fix_reasons_reach_the_report(bag_setup, monkeypatch):
    """A gate no frame can pass (100000 inliers, so no candidate even has the matches to try):
    every NO_FIX is counted by the localizer's reason, from its ~/outcome topic, not as a bare
    'no_fix'; each record carries the detail."""
    import csv

    from anyvisloc_ros.core.result import Reason
    from anyvisloc_ros.tools.common.dds_domain import claim_domain
    from anyvisloc_ros.tools.evaluation.dds_eval import evaluate_bag
    from anyvisloc_ros.tools.common.runner import config_from_args

    root, scene, bag, views = bag_setup
    monkeypatch.setenv('ROS_DOMAIN_ID', str(claim_domain()))
    cfg = config_from_args('sift', None, ['gallery.altitude_min_m=90', 'gallery.altitude_max_m=150',
                                          f"gallery.cache_dir={root / 'cache'}", 'localizer.gates.min_inliers=100000'])
    out = root / 'report_reasons'
    s = evaluate_bag(bag, cfg, out, map_path=str(scene), mode='aerial', rate='max', progress=False,
                     answer_timeout_s=60.0, startup_timeout_s=240.0)
    assert s['fixes'] == 0
    assert s['failures'] == {Reason.FEW_MATCHES.value: len(views)}, s['failures']
    with open(out / 'samples.csv') as f:
        rows = list(csv.DictReader(f))
    assert {r['reason'] for r in rows} == {Reason.FEW_MATCHES.value} and all(r['detail'] for r in rows)


def test_a_frame_without_outcome_is_no_fix_or_no_answer():
    from anyvisloc_ros.tools.evaluation.dds_eval import no_fix_reason
    assert no_fix_reason(True, ('attitude_mismatch', 'PnP attitude is 15.0 deg')) == 'attitude_mismatch'
    assert no_fix_reason(False, ('stale_frame', 'waited')) == 'stale_frame'
    assert no_fix_reason(True, None) == 'no_fix'
    assert no_fix_reason(False, None) == 'no_answer'


def _no_nan(name):
    raise ValueError(f"summary.json is not strict JSON: {name}")


def test_evaluate_bag_is_routed_to_the_bag_evaluation(tmp_path, capsys):
    """`anyvisloc evaluate --bag` runs bag_eval (the CLI dispatches; evaluate does not import it)."""
    from anyvisloc_ros.cli import main

    (tmp_path / 'bag').mkdir()
    assert main(['evaluate', '--bag', str(tmp_path / 'bag')]) == 2
    assert 'names no reference scene; pass --map' in capsys.readouterr().err
