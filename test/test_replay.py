"""``anyvisloc replay``: AnyVisLoc scenes -> rosbag2/MCAP, read back with two independent readers.

Every scene is built here from real written files (reference JSON, map PNG, DSM npy, sample NPZs),
replayed through the CLI, and read back with ``rosbags`` and with ``mcap`` + ``mcap_ros2`` (which
decodes from the schemas embedded in the file, as Foxglove does).

Over 400 lines on purpose: one test file for the replayer, whose scenes are built once here.
"""
from __future__ import annotations

import json
import logging
import math
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from anyvisloc_ros import cli
from anyvisloc_ros import interfaces as itf
from anyvisloc_ros.core.camera import Camera, Pose, R_to_attitude, angle_between_rotations_deg, attitude_to_R
from anyvisloc_ros.core.geo import GeoAnchor
from anyvisloc_ros.data.anyvisloc import MapMode, read_sample, sample_from_pose, write_reference, write_sample
from anyvisloc_ros.tools.common import bagio
from anyvisloc_ros.core.camera import perturb_attitude
from anyvisloc_ros.tools.replay.cli import TOPIC_REPLAY_INFO

W, H = 64, 48
MAP_PX, MAP_RES = 400, 0.5          # 200 m x 200 m map
DSM_PX, DSM_RES = 200, 1.0
# 200 km west of the UTM 33 central meridian: a grid convergence of about -1.8 deg, so a
# replayer that forgot it would be caught.
GEO = {'crs': 'EPSG:32633', 'origin_easting': 300000.0, 'origin_northing': 5000000.0}
START_NS = 1_700_000_000 * 10**9
IMAGE_TOPICS = {itf.TOPIC_IMAGE_COMPRESSED, itf.TOPIC_IMAGE_RAW}
SAMPLE_TOPICS = {itf.TOPIC_CAMERA_INFO, itf.TOPIC_IMU, itf.TOPIC_ALTITUDE, itf.TOPIC_GT_POSE, itf.TOPIC_GT_FIX}


def dsm_height(x, y):
    """The test DSM: a tilted plane (map frame), so AGL differs from datum height."""
    return 5.0 + 0.05 * np.asarray(x) - 0.02 * np.asarray(y)


def make_camera(w=W, h=H) -> Camera:
    f = 0.5 * w / math.tan(math.radians(30.0))
    # The principal point on a pixel centre, so the rendered centre pixel is the optical axis.
    K = np.array([[f, 0, w // 2], [0, f, h // 2], [0, 0, 1]], dtype=np.float64)
    return Camera(K=K, width=w, height=h, dist=np.array([0.02, -0.005, 0.001, -0.0005, 0.0]))


def smooth_image(seed: int, w=W, h=H) -> np.ndarray:
    """A smooth colour pattern: JPEG keeps it within a few grey levels."""
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    ph = seed * 0.7
    img = np.stack([127 + 100 * np.sin(xx / 9 + ph), 127 + 100 * np.cos(yy / 7 - ph),
                    127 + 80 * np.sin((xx + yy) / 13 + 2 * ph)], axis=-1)
    return np.clip(img, 0, 255).astype(np.uint8)


def write_scene(folder: Path, poses, *, geo=GEO, camera: Camera | None = None, image_size=(W, H),
                random_images=False) -> Path:
    """A scene folder: textured map PNG, tilted-plane DSM, reference JSON, one NPZ per pose."""
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(1)
    ortho = cv2.resize(rng.integers(0, 256, (MAP_PX // 8, MAP_PX // 8, 3), dtype=np.uint8), (MAP_PX, MAP_PX),
                       interpolation=cv2.INTER_CUBIC)
    cv2.imwrite(str(folder / 'aerial_map.png'), ortho)
    # DSM pixel (r, c) centre: local (c, r) * res -> map (x, -y).
    cc, rr = np.meshgrid(np.arange(DSM_PX) * DSM_RES, np.arange(DSM_PX) * DSM_RES)
    np.save(folder / 'aerial_dsm.npy', dsm_height(cc, -rr).astype(np.float32))
    mode = MapMode(name='aerial', map_path=folder / 'aerial_map.png', dsm_path=folder / 'aerial_dsm.npy',
                   map_resolution=(MAP_RES, MAP_RES), dsm_resolution=(DSM_RES, DSM_RES))
    write_reference(folder, 1, {'aerial': mode}, geo=geo)
    cam = camera or make_camera(*image_size)
    for i, pose in enumerate(poses):
        img = (rng.integers(0, 256, (cam.height, cam.width, 3), dtype=np.uint8) if random_images
               else smooth_image(i, cam.width, cam.height))
        write_sample(folder, sample_from_pose(f'L01_{i + 1:04d}', 'L01', img, cam, pose))
    return folder


def default_poses(n=6):
    return [Pose.from_attitude([100.0 + 7 * i, -100.0 + 3 * i, 60.0 + i], roll_deg=2.0 * i - 3,
                               tilt_deg=10.0 + 6 * i, yaw_deg=37.0 + 61 * i) for i in range(n)]


def replay(scene, bag, *extra) -> int:
    return cli.main(['replay', str(scene), '-o', str(bag), '--no-progress', *extra])


def by_topic(messages):
    out = {}
    for m in messages:
        out.setdefault(m.topic, []).append(m)
    return out


def anchor() -> GeoAnchor:
    return GeoAnchor.from_geo_block(GEO)


@pytest.fixture(scope='module')
def scene(tmp_path_factory) -> Path:
    return write_scene(tmp_path_factory.mktemp('scene') / 'L01', default_poses())


@pytest.fixture(scope='module')
def bag(scene, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp('bags') / 'main_bag'
    assert replay(scene, out, '--jpeg-quality', '95') == 0
    return out


@pytest.fixture(scope='module')
def samples(scene):
    return [read_sample(p) for p in sorted(scene.glob('L01_*.npz'))]


# ---------------------------------------------------------------------------------------------

def test_topics_counts_and_shared_monotonic_stamps(bag):
    topics = bagio.bag_topics(bag)
    assert topics == {
        itf.TOPIC_IMAGE_COMPRESSED: ('sensor_msgs/msg/CompressedImage', 6),
        itf.TOPIC_CAMERA_INFO: ('sensor_msgs/msg/CameraInfo', 6),
        itf.TOPIC_IMU: ('sensor_msgs/msg/Imu', 6),
        itf.TOPIC_ALTITUDE: ('geometry_msgs/msg/PointStamped', 6),
        itf.TOPIC_GT_POSE: ('geometry_msgs/msg/PoseStamped', 6),
        itf.TOPIC_GT_FIX: ('sensor_msgs/msg/NavSatFix', 6),
        TOPIC_REPLAY_INFO: ('std_msgs/msg/String', 1),
    }
    groups = by_topic(bagio.read_bag(bag))
    expected = [START_NS + k * 500_000_000 for k in range(6)]   # default 2 Hz from the fixed epoch
    for topic, msgs in groups.items():
        if topic == TOPIC_REPLAY_INFO:
            assert [m.stamp_ns for m in msgs] == [START_NS]
            continue
        assert [m.stamp_ns for m in msgs] == expected, topic            # log time, monotonic
        assert [bagio.header_stamp_ns(m.msg) for m in msgs] == expected, topic  # header = log time
    frames = list(bagio.iter_frames(bag))
    assert [f.stamp_ns for f in frames] == expected
    assert all(f.image is not None and f.imu_R is not None and f.gt_pose is not None for f in frames)


def _plain(v):
    """A decoded message -> nested plain Python values, whichever reader decoded it."""
    if isinstance(v, (bytes, bytearray, memoryview)):
        return list(bytes(v))
    if isinstance(v, np.ndarray):
        return [_plain(x) for x in v.tolist()]
    if isinstance(v, (list, tuple)):
        return [_plain(x) for x in v]
    if isinstance(v, float):
        return 'nan' if math.isnan(v) else v
    if isinstance(v, (int, str, bool)) or v is None:
        return v
    names = getattr(v, '__slots__', None) or [k for k in vars(v) if not k.startswith('_')]
    return {k: _plain(getattr(v, k)) for k in names if not k.isupper() and not k.startswith('_')}


def test_rosbags_and_mcap_readers_agree(bag):
    a = list(bagio.read_bag(bag))
    b = list(bagio.read_bag_mcap(bag))
    assert len(a) == len(b) == 6 * 6 + 1
    assert [(m.topic, m.stamp_ns, m.msgtype) for m in a] == [(m.topic, m.stamp_ns, m.msgtype) for m in b]
    for ma, mb in zip(a, b):
        assert _plain(ma.msg) == _plain(mb.msg), ma.topic
    fa, fb = list(bagio.iter_frames(bag, 'rosbags')), list(bagio.iter_frames(bag, 'mcap'))
    for x, y in zip(fa, fb):
        assert np.array_equal(x.image, y.image)
        assert np.array_equal(x.camera.K, y.camera.K) and np.array_equal(x.imu_R, y.imu_R)


def test_message_content_matches_the_samples(bag, samples):
    frames = list(bagio.iter_frames(bag, 'mcap'))
    raw = by_topic(bagio.read_bag(bag))
    a = anchor()
    assert len(frames) == len(samples)
    for k, (f, s) in enumerate(zip(frames, samples)):
        # image: JPEG of the right size, close to the original pixels
        assert f.image.shape == (H, W, 3) and f.image.dtype == np.uint8
        assert np.abs(f.image.astype(int) - s.image.astype(int)).mean() < 4.0
        assert raw[itf.TOPIC_IMAGE_COMPRESSED][k].msg.format == 'jpeg'
        # intrinsics, exactly
        info = raw[itf.TOPIC_CAMERA_INFO][k].msg
        assert info.distortion_model == 'plumb_bob' and (info.width, info.height) == (W, H)
        assert np.array_equal(f.camera.K, s.camera.K) and np.array_equal(f.camera.dist, s.camera.dist)
        assert np.array_equal(info.r.reshape(3, 3), np.eye(3))
        assert np.array_equal(info.p.reshape(3, 4), np.hstack([s.camera.K, np.zeros((3, 1))]))
        # ground truth: exact pose, fix through the scene's own anchor
        assert np.abs(f.gt_pose.C - s.pose.C).max() < 1e-9
        assert np.abs(f.gt_pose.R - s.pose.R).max() < 1e-9
        lat, lon, _ = a.map_to_wgs84(s.pose.C)
        assert abs(f.gt_fix.lat - lat) < 1e-12 and abs(f.gt_fix.lon - lon) < 1e-12
        assert math.isnan(f.gt_fix.alt)   # no geoid undulation known -> unknown ellipsoidal height
        # Imu: back to the camera rotation with the mount and the grid convergence
        conv = a.grid_convergence_deg(s.pose.C[:2])
        R_wc = itf.imu_to_camera_R(f.imu_R, itf.default_mount(), conv)
        assert np.abs(R_wc - s.pose.R).max() < 1e-6
        # without the convergence the attitude would be off by |conv| (~1.8 deg) about the vertical
        assert abs(conv) > 1.0
        assert angle_between_rotations_deg(itf.imu_to_camera_R(f.imu_R, itf.default_mount(), 0.0), s.pose.R) > 1.0
        imu = raw[itf.TOPIC_IMU][k].msg
        assert imu.header.frame_id == itf.FRAME_BASE
        assert imu.angular_velocity_covariance[0] == -1 and imu.linear_acceleration_covariance[0] == -1
        assert np.all(np.diag(f.imu_cov) > 0)
        # altitude: height above the datum, x/y NaN
        alt = raw[itf.TOPIC_ALTITUDE][k].msg
        assert alt.header.frame_id == itf.FRAME_MAP and math.isnan(alt.point.x) and math.isnan(alt.point.y)
        assert f.altitude_form == 'datum' and f.altitude == pytest.approx(s.pose.C[2], abs=1e-12)
        assert raw[itf.TOPIC_GT_POSE][k].msg.header.frame_id == itf.FRAME_MAP
        assert raw[itf.TOPIC_IMAGE_COMPRESSED][k].msg.header.frame_id == itf.FRAME_CAMERA


def test_imu_convention_against_rep103_by_hand(tmp_path):
    """Independent of the helpers: a camera looking horizontally along grid north has its
    camera_link x axis (forward) along grid north, i.e. true azimuth = convergence; a nadir
    camera points base_link x straight down."""
    poses = [Pose.from_attitude([100.0, -100.0, 50.0], 0.0, 90.0, 0.0),   # horizontal, grid north
             Pose.from_attitude([100.0, -100.0, 50.0], 0.0, 0.0, 0.0)]    # nadir, image top north
    scene = write_scene(tmp_path / 'L01', poses)
    assert replay(scene, tmp_path / 'bag') == 0
    R_h, R_n = [f.imu_R for f in bagio.iter_frames(tmp_path / 'bag')]
    gamma = anchor().grid_convergence_deg([100.0, -100.0])
    # ENU yaw of x (counter-clockwise from east) = 90 - true azimuth; no roll, no pitch
    fwd = R_h[:, 0]
    assert math.degrees(math.atan2(fwd[1], fwd[0])) == pytest.approx(90.0 - gamma, abs=1e-6)
    assert abs(fwd[2]) < 1e-9 and R_h[2, 2] == pytest.approx(1.0, abs=1e-9)   # z up
    assert np.allclose(R_n[:, 0], [0, 0, -1], atol=1e-9)                       # forward = down


def test_optical_axis_hits_the_rendered_image_centre(bag, samples, scene):
    from anyvisloc_ros.data.synthetic import render
    from anyvisloc_ros.data.maps import open_anyvisloc
    a = anchor()
    with open_anyvisloc(scene) as refmap:
        for f, s in zip(bagio.iter_frames(bag), samples):
            cam = s.camera
            out = render.render_view(refmap, cam, s.pose)
            cx, cy = int(cam.K[0, 2]), int(cam.K[1, 2])
            hit = out.xyz[cy, cx].astype(np.float64)
            assert np.all(np.isfinite(hit)), s.sample_id
            # the rendered point lies on the DSM surface ...
            assert hit[2] == pytest.approx(dsm_height(hit[0], hit[1]), abs=0.02)
            # ... along the optical axis that the Imu message implies
            R_wc = itf.imu_to_camera_R(f.imu_R, itf.default_mount(), a.grid_convergence_deg(s.pose.C[:2]))
            ray = (hit - f.gt_pose.C) / np.linalg.norm(hit - f.gt_pose.C)
            assert math.degrees(math.acos(min(1.0, float(ray @ R_wc[:, 2])))) < 0.01, s.sample_id


def test_prior_noise_statistics_and_exact_ground_truth(tmp_path):
    n = 400
    rng = np.random.default_rng(7)
    poses = [Pose.from_attitude([rng.uniform(20, 180), rng.uniform(-180, -20), rng.uniform(50, 150)],
                                rng.uniform(-5, 5), rng.uniform(20, 50), rng.uniform(0, 360)) for _ in range(n)]
    cam = Camera.from_fov(16, 12, 60.0)
    scene = write_scene(tmp_path / 'L01', poses, camera=cam, random_images=True)
    sy, sp, sa = 5.0, 3.0, 2.0
    assert replay(scene, tmp_path / 'bag', '--noise-yaw', str(sy), '--noise-pitch', str(sp),
                  '--noise-alt', str(sa), '--seed', '11') == 0
    a = anchor()
    err_yaw, err_tilt, err_roll, err_alt = [], [], [], []
    frames = list(bagio.iter_frames(tmp_path / 'bag'))
    assert len(frames) == n
    for f, pose in zip(frames, poses):
        assert np.abs(f.gt_pose.C - pose.C).max() < 1e-9                       # ground truth exact
        assert np.abs(f.gt_pose.R - pose.R).max() < 1e-9
        R = itf.imu_to_camera_R(f.imu_R, itf.default_mount(), a.grid_convergence_deg(pose.C[:2]))
        r0, t0, y0 = R_to_attitude(pose.R)
        r1, t1, y1 = R_to_attitude(R)
        err_yaw.append((y1 - y0 + 180.0) % 360.0 - 180.0)
        err_tilt.append(t1 - t0)
        err_roll.append(r1 - r0)
        err_alt.append(f.altitude - pose.C[2])
        assert np.allclose(np.diag(f.imu_cov), np.radians([sp, sp, sy]) ** 2)
    for errs, sigma in ((err_yaw, sy), (err_tilt, sp), (err_alt, sa)):
        e = np.asarray(errs)
        assert abs(e.std(ddof=1) / sigma - 1.0) < 0.15
        assert abs(e.mean()) < 0.2 * sigma
    assert np.abs(err_roll).max() < 1e-6                   # yaw/tilt noise leaves the roll alone
    assert abs(np.corrcoef(err_yaw, err_tilt)[0, 1]) < 0.2  # independent draws


def test_perturb_attitude_is_yaw_about_vertical_and_tilt_of_the_axis():
    R = attitude_to_R(4.0, 30.0, 70.0)
    Ry = perturb_attitude(R, 10.0, 0.0)
    # yaw: a rotation by -10 deg about the up axis (clockwise seen from above)
    Rz = np.array([[math.cos(math.radians(-10)), -math.sin(math.radians(-10)), 0],
                   [math.sin(math.radians(-10)), math.cos(math.radians(-10)), 0], [0, 0, 1]])
    assert np.allclose(Ry, Rz @ R, atol=1e-12)
    Rp = perturb_attitude(R, 0.0, 5.0)
    z0, z1 = R[:, 2], Rp[:, 2]
    assert math.degrees(math.acos(-z1[2])) == pytest.approx(35.0, abs=1e-9)           # tilt + 5
    assert math.atan2(z1[0], z1[1]) == pytest.approx(math.atan2(z0[0], z0[1]), abs=1e-12)  # same heading


def test_reproducible_with_the_same_seed(tmp_path, scene):
    for name in ('a', 'b'):
        assert replay(scene, tmp_path / name, '--noise-yaw', '3', '--noise-alt', '1', '--seed', '5') == 0
    ia = [_plain(m.msg) for m in bagio.read_bag(tmp_path / 'a', [itf.TOPIC_IMU, itf.TOPIC_ALTITUDE])]
    ib = [_plain(m.msg) for m in bagio.read_bag(tmp_path / 'b', [itf.TOPIC_IMU, itf.TOPIC_ALTITUDE])]
    assert ia == ib and len(ia) == 12


def test_corrupt_sample_is_skipped_and_named(tmp_path, caplog):
    scene = write_scene(tmp_path / 'L01', default_poses(4))
    bad = scene / 'L01_0003.npz'
    bad.write_bytes(bad.read_bytes()[:200])          # truncated mid-archive
    with caplog.at_level(logging.WARNING, logger='anyvisloc_ros.tools.replay.writer'):
        assert replay(scene, tmp_path / 'bag') == 0
    assert 'L01_0003' in caplog.text
    counts = {t: c for t, (_, c) in bagio.bag_topics(tmp_path / 'bag').items()}
    assert counts[itf.TOPIC_IMU] == counts[itf.TOPIC_IMAGE_COMPRESSED] == 3
    info = bagio.read_replay_info(tmp_path / 'bag')
    assert [s['sample_id'] for s in info['samples']] == ['L01_0001', 'L01_0002', 'L01_0004']
    assert [s['stamp_ns'] for s in info['samples']] == [START_NS, START_NS + 5 * 10**8, START_NS + 10**9]
    assert len(info['skipped']) == 1 and info['skipped'][0]['path'].endswith('L01_0003.npz')
    assert 'npz' in info['skipped'][0]['reason']
    meta = json.loads(bagio.bag_custom_data(tmp_path / 'bag')['anyvisloc.replay_info'])
    assert meta['skipped'] == info['skipped']


def test_placeholder_anchor_is_used_and_recorded(tmp_path):
    scene = write_scene(tmp_path / 'L01', default_poses(2), geo=None)
    assert replay(scene, tmp_path / 'bag', '--placeholder-anchor', 'EPSG:32632,410000,5200000') == 0
    info = bagio.read_replay_info(tmp_path / 'bag')
    ph = info['placeholder_anchor']
    assert (ph['crs'], ph['origin_easting'], ph['origin_northing']) == ('EPSG:32632', 410000.0, 5200000.0)
    assert info['placeholder_anchor_scenes'] == ['L01'] and info['scenes'][0]['anchor_is_placeholder']
    meta = json.loads(bagio.bag_custom_data(tmp_path / 'bag')['anyvisloc.replay_info'])
    assert meta['placeholder_anchor'] == ph
    a = GeoAnchor.from_parameters('EPSG:32632', 410000.0, 5200000.0)
    for f, pose in zip(bagio.iter_frames(tmp_path / 'bag'), default_poses(2)):
        lat, lon, _ = a.map_to_wgs84(pose.C)
        assert f.gt_fix.lat == pytest.approx(lat, abs=1e-12) and f.gt_fix.lon == pytest.approx(lon, abs=1e-12)


def test_scene_with_anchor_records_no_placeholder(bag):
    info = bagio.read_replay_info(bag)
    assert info['placeholder_anchor'] is None and not info['scenes'][0]['anchor_is_placeholder']
    assert info['scenes'][0]['anchor']['origin_easting'] == GEO['origin_easting']
    assert info['noise'] == {'yaw_deg': 0.0, 'pitch_deg': 0.0, 'altitude_m': 0.0, 'position_m': -1.0,
                             'seed': 0}


def test_mcap_is_ros2_profile_with_ros2msg_schemas_and_cdr(bag):
    from mcap.reader import make_reader
    meta = yaml.safe_load((bag / 'metadata.yaml').read_text())['rosbag2_bagfile_information']
    assert meta['version'] == 9 and meta['storage_identifier'] == 'mcap'
    assert meta['message_count'] == 37
    files = meta['relative_file_paths']
    assert len(files) == 1 and files[0].endswith('.mcap') and (bag / files[0]).is_file()
    qos = {t['topic_metadata']['name']: t['topic_metadata']['offered_qos_profiles'][0]
           for t in meta['topics_with_message_count']}
    assert qos[TOPIC_REPLAY_INFO]['durability'] == 'transient_local'
    with open(bag / files[0], 'rb') as fh:
        reader = make_reader(fh)
        assert reader.get_header().profile == 'ros2'
        summary = reader.get_summary()
        assert len(summary.schemas) == 7
        for schema in summary.schemas.values():
            assert schema.encoding == 'ros2msg', schema.name
            assert '/msg/' in schema.name and schema.data
        imu_schema = next(s for s in summary.schemas.values() if s.name == 'sensor_msgs/msg/Imu')
        text = imu_schema.data.decode()
        assert 'geometry_msgs/Quaternion orientation' in text and 'MSG: std_msgs/Header' in text
        for channel in summary.channels.values():
            assert channel.message_encoding == 'cdr', channel.topic
            assert 'offered_qos_profiles' in channel.metadata
        assert summary.statistics.message_count == 37


def test_range_altitude_and_raw_images(tmp_path, scene, samples):
    assert replay(scene, tmp_path / 'bag', '--altitude', 'agl', '--raw', '--limit', '3') == 0
    topics = bagio.bag_topics(tmp_path / 'bag')
    assert topics[itf.TOPIC_ALTITUDE] == ('sensor_msgs/msg/Range', 3)
    assert topics[itf.TOPIC_IMAGE_RAW] == ('sensor_msgs/msg/Image', 3)
    assert itf.TOPIC_IMAGE_COMPRESSED not in topics
    ranges = [m.msg for m in bagio.read_bag_mcap(tmp_path / 'bag', itf.TOPIC_ALTITUDE)]
    for r, f, s in zip(ranges, bagio.iter_frames(tmp_path / 'bag'), samples):
        assert r.radiation_type == 1 and r.min_range == pytest.approx(0.1) and r.max_range == 2000.0
        agl = s.pose.C[2] - dsm_height(s.pose.C[0], s.pose.C[1])
        assert r.range == pytest.approx(agl, abs=1e-3)        # float32 field
        assert f.altitude_form == 'agl'
        assert np.array_equal(f.image, s.image)               # raw rgb8: bit-exact
    img = next(bagio.read_bag(tmp_path / 'bag', itf.TOPIC_IMAGE_RAW)).msg
    assert img.encoding == 'rgb8' and img.step == 3 * W


def test_selection_rate_and_start_time(tmp_path, scene):
    assert replay(scene, tmp_path / 'bag', '--samples', 'L01_000[2-5]', '--limit', '2', '--rate', '5',
                  '--start-time', '100.25') == 0
    info = bagio.read_replay_info(tmp_path / 'bag')
    assert [s['sample_id'] for s in info['samples']] == ['L01_0002', 'L01_0003']
    stamps = [m.stamp_ns for m in bagio.read_bag(tmp_path / 'bag', itf.TOPIC_GT_POSE)]
    assert stamps == [100_250_000_000, 100_450_000_000]


def test_root_of_several_scenes_plays_in_order(tmp_path):
    root = tmp_path / 'root'
    write_scene(root / 'a', default_poses(2))
    s2 = write_scene(root / 'b', default_poses(2), geo=None)
    # give scene b its own id so the sample ids differ
    for p in sorted(s2.glob('L01_*.npz')):
        s = read_sample(p)
        p.unlink()
        write_sample(s2, sample_from_pose(s.sample_id.replace('L01', 'L02'), 'L02', s.image, s.camera, s.pose))
    (s2 / 'L01_reference.json').rename(s2 / 'L02_reference.json')
    assert replay(root, tmp_path / 'bag') == 0
    info = bagio.read_replay_info(tmp_path / 'bag')
    assert [s['sample_id'] for s in info['samples']] == ['L01_0001', 'L01_0002', 'L02_0001', 'L02_0002']
    assert [s['anchor_is_placeholder'] for s in info['scenes']] == [False, True]
    stamps = [s['stamp_ns'] for s in info['samples']]
    assert stamps == sorted(stamps) and len(set(stamps)) == 4


def test_existing_output_and_bad_options_are_refused(tmp_path, scene, capsys):
    out = tmp_path / 'bag'
    assert replay(scene, out, '--limit', '1') == 0
    assert replay(scene, out, '--limit', '1') == 2
    assert 'exists' in capsys.readouterr().err
    assert replay(scene, out, '--limit', '2', '--overwrite') == 0
    assert bagio.bag_topics(out)[itf.TOPIC_IMU][1] == 2
    other = tmp_path / 'not_a_bag'
    other.mkdir()
    (other / 'notes.txt').write_text('keep me')
    assert replay(scene, other, '--overwrite') == 2 and (other / 'notes.txt').exists()
    assert replay(scene, tmp_path / 'x', '--placeholder-anchor', 'EPSG:4326,0,0') == 2   # not projected
    assert replay(scene, tmp_path / 'y', '--samples', 'nothing*') == 2
    assert not (tmp_path / 'x').exists() and not (tmp_path / 'y').exists()


def test_altitude_vocabulary_is_datum_or_agl():
    from anyvisloc_ros.tools.replay.cli import ReplayError, ReplayOptions
    assert ReplayOptions(altitude='agl').altitude is itf.AltitudeRef.AGL
    assert ReplayOptions().to_json()['altitude'] == 'datum'
    with pytest.raises(ReplayError, match="'range' is not one of \\['datum', 'agl'\\].*'agl'"):
        ReplayOptions(altitude='range')


def test_real_jazzy_typesupport_decodes_every_message(bag):
    """The C type support of the Jazzy message packages (what ``ros2 bag play`` republishes
    through) decodes each CDR payload to the same values rosbags wrote, at the same size."""
    import array
    import importlib

    from mcap.reader import make_reader
    from rclpy import serialization

    def plain(v):
        if hasattr(v, 'get_fields_and_field_types'):
            return {k: plain(getattr(v, k)) for k in v.get_fields_and_field_types()}
        if isinstance(v, (array.array, np.ndarray, list, tuple)):
            return _plain(list(v))
        return _plain(v)

    ours = list(bagio.read_bag(bag))
    with open(bagio.mcap_files(bag)[0], 'rb') as fh:
        raw = list(make_reader(fh).iter_messages(log_time_order=True))
    assert len(raw) == len(ours)
    for (schema, channel, message), m in zip(raw, ours):
        pkg, _, name = schema.name.split('/')
        cls = getattr(importlib.import_module(f'{pkg}.msg'), name)
        msg = serialization.deserialize_message(message.data, cls)
        assert len(serialization.serialize_message(msg)) == len(message.data), channel.topic
        assert plain(msg) == _plain(m.msg), channel.topic


def test_views_folder_with_source_json_uses_its_scene(tmp_path):
    """``anyvisloc synth --from-scene`` writes samples apart from the scene, with a source.json."""
    scene = write_scene(tmp_path / 'scene', [])
    views = tmp_path / 'views'
    other = write_scene(tmp_path / 'tmp', default_poses(3))
    views.mkdir()
    for p in sorted(other.glob('L01_*.npz')):
        p.rename(views / p.name)
    (views / 'source.json').write_text(json.dumps({'scene': str(scene), 'scene_id': 'L01'}))
    assert replay(views, tmp_path / 'bag', '--altitude', 'agl') == 0
    info = bagio.read_replay_info(tmp_path / 'bag')
    assert info['scenes'][0]['folder'] == str(views)
    assert info['scenes'][0]['reference'] == str(scene / 'L01_reference.json')
    assert not info['scenes'][0]['anchor_is_placeholder'] and info['written'] == 3
    for f, pose in zip(bagio.iter_frames(tmp_path / 'bag'), default_poses(3)):
        assert f.altitude == pytest.approx(pose.C[2] - dsm_height(pose.C[0], pose.C[1]), abs=1e-3)
