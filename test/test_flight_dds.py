"""One short flight bag evaluated through the real gallery and localizer nodes over DDS
(``anyvisloc evaluate --bag``): the flight metrics and plots come out beside the usual report.

SIFT keeps it free of the slower learned matchers; the global descriptor is the exported ONNX model.
The IMU carries no heading bias here, so the localizer fixes every frame it sees.
"""
from __future__ import annotations

import json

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
