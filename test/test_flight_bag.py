"""A tiny flight rendered by ``anyvisloc synth --flight`` and replayed into a bag, read back with the
project's bag reader: frame times, the sensor model in the IMU and altitude, camera loss absent."""
from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from anyvisloc_ros import cli
from anyvisloc_ros import interfaces as itf
from anyvisloc_ros.core.camera import angle_between_rotations_deg
from anyvisloc_ros.core.geo import GeoAnchor
from anyvisloc_ros.data.anyvisloc import MapMode, read_sample, write_reference
from anyvisloc_ros.data.synthetic.flight_record import apply_attitude_error, read_flight_json
from anyvisloc_ros.tools.common import bagio
from anyvisloc_ros.tools.evaluation.dds_eval import is_dataset_replay

# 200 km west of the UTM 33 central meridian: a grid convergence of about -1.8 deg
GEO = {'crs': 'EPSG:32633', 'origin_easting': 300000.0, 'origin_northing': 5000000.0}
START_NS = 1_700_000_000 * 10**9
RATE, DURATION = 4.0, 3.0


def write_scene(folder: Path) -> Path:
    """A 200 m textured map over a tilted-plane DSM (no water on it)."""
    folder.mkdir(parents=True)
    rng = np.random.default_rng(1)
    ortho = cv2.resize(rng.integers(0, 256, (50, 50, 3), dtype=np.uint8), (400, 400), interpolation=cv2.INTER_CUBIC)
    cv2.imwrite(str(folder / 'aerial_map.png'), ortho)
    cc, rr = np.meshgrid(np.arange(200.0), np.arange(200.0))
    np.save(folder / 'aerial_dsm.npy', (5.0 + 0.05 * cc + 0.02 * rr).astype(np.float32))
    mode = MapMode(name='aerial', map_path=folder / 'aerial_map.png', dsm_path=folder / 'aerial_dsm.npy',
                   map_resolution=(0.5, 0.5), dsm_resolution=(1.0, 1.0))
    write_reference(folder, 1, {'aerial': mode}, geo=GEO)
    return folder


def synth(scene: Path, out: Path, *extra) -> int:
    return cli.main(['synth', '-o', str(out), '--from-scene', str(scene), '--flight', 'corridor',
                     '--rate', str(RATE), '--duration', str(DURATION), '--width', '64', '--height', '48',
                     '--altitude-min', '60', '--altitude-max', '80', '--view-seed', '2', '--quiet', *extra])


@pytest.fixture(scope='module')
def flight(tmp_path_factory):
    root = tmp_path_factory.mktemp('flight')
    scene = write_scene(root / 'L01')
    views = root / 'views'
    assert synth(scene, views, '--segments', 'camera_loss@1:0.5,kidnap@2', '--heading-bias', '12') == 0
    bag = root / 'bag'
    # --rate is not used for a flight: the frames keep the flight's own times
    assert cli.main(['replay', str(views), '-o', str(bag), '--no-progress', '--rate', '7']) == 0
    return root, scene, views, bag


def test_the_flight_folder_holds_camera_on_frames_in_time_order(flight):
    _, _, views, _ = flight
    rec = read_flight_json(views / 'flight.json')
    assert rec.rate_hz == RATE and len(rec.frames) == 12
    assert [f.t for f in rec.frames] == [i / RATE for i in range(12)]
    lost = [f.sample_id for f in rec.frames if not f.image]
    assert lost == ['L01_0005', 'L01_0006']                 # t = 1.0 and 1.25
    on_disk = sorted(p.stem for p in views.glob('L01_*.npz'))
    assert on_disk == [f.sample_id for f in rec.frames if f.image]
    assert rec.sensor.heading_bias_deg == 12.0
    assert json.loads((views / 'source.json').read_text())['samples'] == [s + '.npz' for s in on_disk]


def test_bag_frames_are_at_flight_times_with_the_sensor_model(flight):
    _, _, views, bag = flight
    rec = read_flight_json(views / 'flight.json')
    by_t = {START_NS + round(f.t * 1e9): f for f in rec.frames}
    frames = list(bagio.iter_frames(bag))
    stamps = [f.stamp_ns for f in frames]
    assert stamps == [k for k, f in by_t.items() if f.image]
    # no message at all in the camera loss
    assert not [s for s in stamps if START_NS + 1.0e9 <= s < START_NS + 1.5e9]
    anchor = GeoAnchor.from_geo_block(GEO)
    mount = itf.rpy_to_R(itf.DEFAULT_MOUNT_RPY_DEG)
    for bf in frames:
        fr = by_t[bf.stamp_ns]
        truth = read_sample(views / f"{fr.sample_id}.npz").pose
        # ground truth stays exact
        np.testing.assert_allclose(bf.gt_pose.C, truth.C, atol=1e-9)
        assert angle_between_rotations_deg(bf.gt_pose.R, truth.R) < 1e-5
        # the IMU carries the frame's attitude error (through mount and grid convergence)
        conv = float(anchor.grid_convergence_deg(truth.C[:2]))
        assert abs(conv + 1.8) < 0.3
        R_cam = itf.imu_to_camera_R(bf.imu_R, mount, conv)
        want = apply_attitude_error(truth.R, fr.level_error_deg, fr.heading_error_deg)
        assert angle_between_rotations_deg(R_cam, want) < 1e-5
        assert 9.0 < angle_between_rotations_deg(R_cam, truth.R) < 16.0    # a 12 deg heading bias
        # the altitude carries the baro error; the covariance claims the model's noise only
        assert bf.altitude == pytest.approx(truth.C[2] + fr.baro_error_m, abs=1e-6)
        np.testing.assert_allclose(np.degrees(np.sqrt(np.diag(bf.imu_cov))), [0.3, 0.3, 1.0], rtol=1e-3)


def test_replay_info_records_the_flight(flight):
    _, _, views, bag = flight
    info = bagio.read_replay_info(bag)
    fl = info['flight']
    assert fl['start_time_ns'] == START_NS and fl['rate_hz'] == RATE and fl['duration_s'] == DURATION
    assert fl['frames'] == 12 and fl['camera_loss_frames'] == 2 and fl['pattern'] == 'corridor'
    assert fl['segments'] == [{'kind': 'camera_loss', 't0': 1.0, 't1': 1.5}, {'kind': 'kidnap', 't0': 2.0, 't1': 2.0}]
    assert fl['sensor']['heading_bias_deg'] == 12.0
    assert info['written'] == 10 and not info['skipped']
    # a flight is a trajectory: the bag evaluator keeps the localizer's jump gate
    assert not is_dataset_replay(bag)
    # the kidnap really jumps: consecutive true positions 1.75 s -> 2.0 s
    poses = {f.stamp_ns: f.gt_pose.C for f in bagio.iter_frames(bag)}
    jump = np.linalg.norm(poses[START_NS + 2_000_000_000][:2] - poses[START_NS + 1_750_000_000][:2])
    assert jump > 0.4 * 140.0


def test_a_flight_replays_alone_and_water_needs_water(flight, tmp_path, capsys):
    root, scene, views, _ = flight
    assert cli.main(['replay', str(views), str(scene), '-o', str(tmp_path / 'b'), '--no-progress']) == 2
    assert 'a flight replays alone' in capsys.readouterr().err
    assert synth(scene, tmp_path / 'w', '--segments', 'water@1') == 2
    assert 'no flat low area' in capsys.readouterr().err
