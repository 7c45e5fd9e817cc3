"""One short flight bag evaluated through the real gallery and localizer nodes over DDS
(``anyvisloc evaluate --bag``): the flight metrics and plots come out beside the usual report.

SIFT keeps it free of the slower learned matchers; the global descriptor is the exported ONNX model.
The first flight's IMU carries no heading bias; the second's compass is 15 degrees off, as an
ordinary magnetometer in flight, and the shipped defaults must still fix it.
"""
from __future__ import annotations

import json
import re

import pytest
from helpers import require_global_descriptor

pytestmark = pytest.mark.ros

rclpy = pytest.importorskip('rclpy', reason='rclpy (ros-jazzy-rclpy) is not installed')


def test_flight_bag_through_the_nodes(tmp_path, monkeypatch, capsys):
    from anyvisloc_ros import cli
    from anyvisloc_ros.data.synthetic.town import TownSpec, generate_town
    from anyvisloc_ros.tools.common.dds_domain import claim_domain

    require_global_descriptor()
    scene = generate_town(TownSpec(seed=4, size_px=800, gsd=0.5, dsm_gsd=1.0), tmp_path / 'scene')
    views, bag, out = tmp_path / 'views', tmp_path / 'bag', tmp_path / 'report'
    assert cli.main(['synth', '-o', str(views), '--from-scene', str(scene), '--flight', 'survey', '--rate', '2',
                     '--duration', '4', '--width', '480', '--height', '360', '--altitude-min', '100',
                     '--altitude-max', '140', '--pitch-min', '70', '--heading-bias', '0', '--heading-walk', '0',
                     '--segments', 'camera_loss@1.5:1', '--quiet']) == 0
    assert cli.main(['replay', str(views), '-o', str(bag), '--no-progress']) == 0
    monkeypatch.setenv('ROS_DOMAIN_ID', str(claim_domain()))
    capsys.readouterr()
    assert cli.main(['evaluate', '--bag', str(bag), '--preset', 'sift', '--set', 'gallery.altitude_min_m=90',
                     '--set', 'gallery.altitude_max_m=150', '--set', f"gallery.cache_dir={tmp_path / 'cache'}",
                     '--out', str(out), '--no-progress']) == 0
    printed = capsys.readouterr().out
    m = json.loads((out / 'flight_metrics.json').read_text())
    # 8 frames at 2 Hz, the two in the camera loss (1.5 s, 2.0 s) never sent
    assert m['frames'] == 6 and m['duration_s'] == 4.0
    assert m['fixes'] >= 5 and m['output_rate_hz'] == m['fixes'] / 4.0
    assert m['availability'] >= 0.75 and m['time_to_first_fix_s'] is not None and m['time_to_first_fix_s'] <= 0.5
    assert [r['kind'] for r in m['relocalizations']] == ['camera_loss']
    assert m['relocalizations'][0]['t_s'] == 2.5 and m['relocalizations'][0]['after_s'] is not None
    assert m['fixes_over_20m'] == 0 and m['latency_p50_ms'] > 0
    for name in ('summary.json', 'flight_path.png', 'flight_error.png'):
        assert (out / name).exists(), name
    assert 'availability (1 s windows with a FIX <= 5 m)' in printed


def test_a_compass_15_degrees_off_gets_fixes_with_the_shipped_defaults(tmp_path, monkeypatch, capsys):
    """The flight flown with the sensor model's 15-degree heading bias (and its drift), evaluated
    with the preset alone (no localizer --set): the nodes track by default and take the heading
    sigma from the Imu, floored, so the right poses are not refused as attitude mismatches, and
    the tracking status says how far off the compass is."""
    from anyvisloc_ros import cli
    from anyvisloc_ros.data.synthetic.town import TownSpec, generate_town
    from anyvisloc_ros.tools.common.dds_domain import claim_domain

    require_global_descriptor()
    scene = generate_town(TownSpec(seed=4, size_px=800, gsd=0.5, dsm_gsd=1.0), tmp_path / 'scene')
    views, bag, out = tmp_path / 'views', tmp_path / 'bag', tmp_path / 'report'
    assert cli.main(['synth', '-o', str(views), '--from-scene', str(scene), '--flight', 'survey', '--rate', '2',
                     '--duration', '5', '--width', '480', '--height', '360', '--altitude-min', '100',
                     '--altitude-max', '140', '--pitch-min', '70', '--heading-bias', '15', '--quiet']) == 0
    assert cli.main(['replay', str(views), '-o', str(bag), '--no-progress']) == 0
    monkeypatch.setenv('ROS_DOMAIN_ID', str(claim_domain()))
    # At the recorded rate the 5 s flight spans several 1 s diagnostics periods, so a tracking
    # status with the compass's word arrives before the nodes stop.
    assert cli.main(['evaluate', '--bag', str(bag), '--preset', 'sift', '--set', 'gallery.altitude_min_m=90',
                     '--set', 'gallery.altitude_max_m=150', '--set', f"gallery.cache_dir={tmp_path / 'cache'}",
                     '--rate', 'recorded', '--out', str(out), '--no-progress']) == 0
    summary = json.loads((out / 'summary.json').read_text())
    m = json.loads((out / 'flight_metrics.json').read_text())
    assert m['frames'] == 10 and m['fixes'] >= 8, (m['fixes'], summary['failures'])
    assert 'attitude_mismatch' not in summary['failures'] and m['fixes_over_20m'] == 0
    found = re.match(r"IMU heading ([0-9.]+) ± ([0-9.]+) deg off the fixes", summary.get('compass', ''))
    assert found, summary.get('compass')
    assert abs(float(found.group(1)) - 15.0) <= 4.0
