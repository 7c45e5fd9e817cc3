"""The message codec (ROS-free) and the nodes' rclpy message builders over it."""
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from builtin_interfaces.msg import Time
from geometry_msgs.msg import PointStamped
from rosbags.typesys import Stores, get_typestore
from sensor_msgs.msg import CompressedImage, Image, Imu, NavSatFix, NavSatStatus, Range

from anyvisloc_ros import codec
from anyvisloc_ros import interfaces as itf
from anyvisloc_ros.core.camera import Camera, Pose, attitude_to_R
from anyvisloc_ros.core.gallery import Gallery, GalleryKey, TileLevel
from anyvisloc_ros.core.geo import GeoAnchor
from anyvisloc_ros.core.localizer import Reason, Result, Status
from anyvisloc_ros.interfaces import AltitudeRef
from anyvisloc_ros.nodes import messages

REPO = Path(__file__).resolve().parents[1]


def _raw(rgb, encoding='rgb8') -> Image:
    return codec.fill(Image(), codec.raw_image_fields(rgb, encoding))


def _rgb(h=48, w=64):
    rng = np.random.default_rng(0)
    return rng.integers(0, 255, (h, w, 3), dtype=np.uint8)


# -- images ----------------------------------------------------------------------------------

def test_raw_encodings_roundtrip_to_rgb():
    rgb = _rgb()
    assert np.array_equal(codec.decode_image(_raw(rgb)), rgb)
    bgr = _raw(np.ascontiguousarray(rgb[:, :, ::-1]), encoding='bgr8')
    assert np.array_equal(codec.decode_image(bgr), rgb)
    rgba = _raw(np.dstack([rgb, np.full(rgb.shape[:2], 7, np.uint8)]), encoding='rgba8')
    assert np.array_equal(codec.decode_image(rgba), rgb)
    bgra = _raw(np.dstack([rgb[:, :, ::-1], np.zeros(rgb.shape[:2], np.uint8)]), encoding='bgra8')
    assert np.array_equal(codec.decode_image(bgra), rgb)
    gray = rgb[:, :, 0].copy()
    m = _raw(gray, encoding='mono8')
    out = codec.decode_image(m)
    assert out.shape == rgb.shape and np.array_equal(out[:, :, 1], gray)


def test_raw_image_with_row_padding():
    rgb = _rgb(10, 9)
    m = Image(height=10, width=9, encoding='rgb8', step=32)
    buf = np.zeros((10, 32), np.uint8)
    buf[:, :27] = rgb.reshape(10, 27)
    m.data = buf.tobytes()
    assert np.array_equal(codec.decode_image(m), rgb)


@pytest.mark.parametrize('mutate, reason', [
    (lambda m: setattr(m, 'encoding', '16UC1'), 'bad_encoding'),
    (lambda m: setattr(m, 'encoding', 'bayer_rggb8'), 'bad_encoding'),
    (lambda m: (setattr(m, 'width', 0), setattr(m, 'height', 0)), 'empty_image'),
    (lambda m: setattr(m, 'step', 10), 'bad_image'),
    (lambda m: setattr(m, 'data', bytes(100)), 'bad_image'),
])
def test_raw_image_errors(mutate, reason):
    m = _raw(_rgb())
    mutate(m)
    with pytest.raises(codec.InputError) as e:
        codec.decode_image(m)
    assert e.value.reason == reason


def test_compressed_decode_and_errors():
    rgb = np.zeros((40, 60, 3), np.uint8)
    rgb[:, :30] = (200, 30, 10)
    out = codec.decode_compressed(messages.compressed_image(rgb, quality=95))
    assert out.shape == rgb.shape and np.abs(out.astype(int) - rgb).mean() < 4   # RGB order kept
    with pytest.raises(codec.InputError) as e:
        codec.decode_compressed(CompressedImage(format='jpeg', data=b'\xff\xd8garbage' * 10))
    assert e.value.reason == 'corrupt_image' and 'could not decode' in str(e.value)
    with pytest.raises(codec.InputError) as e:
        codec.decode_compressed(CompressedImage(format='jpeg', data=b''))
    assert e.value.reason == 'empty_image'


# -- camera info, imu, altitude ------------------------------------------------------------

def test_camera_info_roundtrip_and_models():
    cam = Camera(K=np.array([[300.0, 0, 160], [0, 310, 120], [0, 0, 1]]), width=320, height=240,
                 dist=np.array([0.1, -0.02, 0.001, 0.0, 0.003]))
    back = codec.camera_from_info(messages.camera_info(cam, Time(), 'cam'))
    assert np.allclose(back.K, cam.K) and np.allclose(back.dist, cam.dist) and (back.width, back.height) == (320, 240)
    m = messages.camera_info(cam, Time(), 'cam')
    m.distortion_model = 'rational_polynomial'
    m.d = [0.1, 0.0, 0.0, 0.0, 0.0, 0.01, 0.0, 0.0]
    assert codec.camera_from_info(m).dist.size == 8


@pytest.mark.parametrize('mutate, reason, text', [
    (lambda m: setattr(m, 'k', [0.0] * 9), 'uncalibrated', 'camera not calibrated'),
    (lambda m: setattr(m, 'distortion_model', 'equidistant'), 'bad_camera_info', 'equidistant'),
    (lambda m: setattr(m, 'd', [0.1, 0.2]), 'bad_camera_info', 'coefficients'),
    (lambda m: setattr(m, 'binning_x', 2), 'bad_camera_info', 'binning'),
    (lambda m: setattr(m, 'width', 0), 'bad_camera_info', 'size'),
])
def test_camera_info_errors(mutate, reason, text):
    m = messages.camera_info(Camera.from_fov(320, 240, 60.0), Time(), 'cam')
    mutate(m)
    with pytest.raises(codec.InputError) as e:
        codec.camera_from_info(m)
    assert e.value.reason == reason and text in str(e.value)


def test_imu_rotation_and_errors():
    R = attitude_to_R(3.0, 20.0, 75.0)
    assert np.allclose(codec.imu_rotation(messages.imu(R, Time(), 'base_link')), R, atol=1e-9)
    for q in ((float('nan'), 0, 0, 1), (0, 0, 0, 2.0), (0, 0, 0, 0)):
        m = Imu()
        m.orientation.x, m.orientation.y, m.orientation.z, m.orientation.w = (float(v) for v in q)
        with pytest.raises(codec.InputError) as e:
            codec.imu_rotation(m)
        assert e.value.reason == 'bad_attitude'
    m = messages.imu(R, Time(), 'base_link')
    m.orientation_covariance[0] = -1.0
    with pytest.raises(codec.InputError, match='no orientation'):
        codec.imu_rotation(m)


def test_altitude_messages():
    p = PointStamped()
    p.point.z = 123.5
    assert codec.altitude_value(p) == (123.5, AltitudeRef.DATUM)
    p.point.z = float('nan')
    with pytest.raises(codec.InputError, match='not finite') as e:
        codec.altitude_value(p)
    assert e.value.reason == 'bad_altitude'
    r = Range(range=80.0, min_range=0.5, max_range=150.0)
    assert codec.altitude_value(r) == (80.0, AltitudeRef.AGL)
    for bad in (float('inf'), 200.0, 0.1):
        r.range = bad
        with pytest.raises(codec.InputError):
            codec.altitude_value(r)
    with pytest.raises(codec.InputError, match='neither PointStamped nor Range'):
        codec.altitude_value(Imu())


def test_altitude_builders_round_trip():
    p = codec.fill(PointStamped(), codec.altitude_fields(42.0, AltitudeRef.DATUM))
    assert codec.altitude_value(p) == (42.0, AltitudeRef.DATUM) and math.isnan(p.point.x)
    r = codec.fill(Range(), codec.altitude_fields(80.0, 'agl', variance=4.0))
    assert codec.altitude_value(r) == (80.0, AltitudeRef.AGL) and r.variance == 4.0
    assert (r.min_range, r.max_range) == pytest.approx((codec.RANGE_MIN_M, codec.RANGE_MAX_M))


def test_altitude_vocabulary_rejects_range_naming_agl():
    assert AltitudeRef.parse('agl') is AltitudeRef.AGL and AltitudeRef('datum') == 'datum'
    with pytest.raises(ValueError, match="altitude_type: 'range' is not one of .*'agl'"):
        AltitudeRef.parse('range')


# -- outputs ---------------------------------------------------------------------------------

ANCHOR = GeoAnchor(crs='EPSG:32633', origin_easting=426000.0, origin_northing=5323000.0, geoid_undulation=45.0)


def _fix_result(C=(100.0, -50.0, 120.0)):
    cov = np.diag([4.0, 1.0, 9.0, 1e-4, 1e-4, 1e-4])
    cov[0, 1] = cov[1, 0] = 0.5
    return Result(Status.FIX, None, pose=Pose(R=attitude_to_R(0, 10, 30), C=np.array(C)), covariance=cov,
                  n_inliers=80)


def test_navsatfix_fix():
    res = _fix_result()
    stamp = messages.stamp(12.25)
    m = messages.navsatfix(res, ANCHOR, stamp, 'camera_optical_frame')
    assert isinstance(m, NavSatFix) and m.header.frame_id == 'camera_optical_frame'
    assert codec.stamp_to_sec(m.header.stamp) == pytest.approx(12.25)
    assert m.status.status == NavSatStatus.STATUS_FIX and m.status.service == 0
    lat, lon, alt = ANCHOR.map_to_wgs84(res.pose.C)
    assert (m.latitude, m.longitude) == pytest.approx((lat, lon), abs=1e-12)
    assert m.altitude == pytest.approx(120.0 + 45.0)
    assert m.position_covariance_type == NavSatFix.COVARIANCE_TYPE_APPROXIMATED
    cov = np.array(m.position_covariance).reshape(3, 3)
    # Rotated by the grid convergence: same trace and determinant, symmetric, different off-diagonal.
    assert np.trace(cov) == pytest.approx(14.0) and np.allclose(cov, cov.T)
    assert np.linalg.det(cov[:2, :2]) == pytest.approx(4.0 - 0.25)
    assert np.allclose(cov, ANCHOR.covariance_to_true_enu(res.pose.C[:2], res.covariance[:3, :3]))
    assert abs(ANCHOR.grid_convergence_deg(res.pose.C[:2])) > 0.1 and not np.isclose(cov[0, 1], 0.5)


def test_navsatfix_no_fix_and_unknown_altitude():
    res = Result(Status.NO_FIX, Reason.FEW_INLIERS)
    m = messages.navsatfix(res, ANCHOR, messages.stamp(1.0), 'gps')
    assert m.status.status == NavSatStatus.STATUS_NO_FIX
    assert all(math.isnan(v) for v in (m.latitude, m.longitude, m.altitude))
    assert m.position_covariance_type == NavSatFix.COVARIANCE_TYPE_UNKNOWN
    no_n = GeoAnchor(crs='EPSG:32633', origin_easting=426000.0, origin_northing=5323000.0)
    res = _fix_result()
    m = messages.navsatfix(res, no_n, messages.stamp(1.0), 'gps')
    # Unknown vertical datum: still a finite altitude (N = 0), the vertical variance covering the geoid.
    assert m.status.status == NavSatStatus.STATUS_FIX and math.isfinite(m.latitude)
    assert m.altitude == pytest.approx(res.pose.C[2]) and m.position_covariance[8] >= 107.0 ** 2


def test_pose_camera_and_base_link():
    res = _fix_result()
    mount = itf.default_mount()
    cam = messages.pose(res, mount, 'camera', messages.stamp(3.0), 'map')
    base = messages.pose(res, mount, 'base_link', messages.stamp(3.0), 'map')
    from anyvisloc_ros.core.camera import quat_xyzw_to_R
    q = lambda m: quat_xyzw_to_R([m.pose.pose.orientation.x, m.pose.pose.orientation.y,  # noqa: E731
                                  m.pose.pose.orientation.z, m.pose.pose.orientation.w])
    assert np.allclose(q(cam), res.pose.R, atol=1e-9)
    # base_link: R_base @ mount = R_cam (the Imu convention of interfaces.imu_to_camera_R).
    assert np.allclose(q(base) @ mount, res.pose.R, atol=1e-9)
    assert np.allclose(itf.imu_to_camera_R(q(base), mount), res.pose.R, atol=1e-9)
    for m in (cam, base):
        assert m.header.frame_id == 'map'
        assert (m.pose.pose.position.x, m.pose.pose.position.y, m.pose.pose.position.z) == (100.0, -50.0, 120.0)
        cov = np.array(m.pose.covariance).reshape(6, 6)
        assert np.allclose(cov, res.covariance) and cov[0, 1] == 0.5
    with pytest.raises(ValueError):
        codec.output_rotation(res.pose.R, mount, 'odom')


def test_stamps():
    assert codec.stamp_fields(12.25) == {'sec': 12, 'nanosec': 250_000_000}
    assert codec.stamp_fields(1.9999999999) == {'sec': 2, 'nanosec': 0}       # rounding carries into sec
    assert codec.stamp_to_sec(messages.stamp(12.25)) == 12.25
    assert codec.stamp_fields_ns(1_700_000_000_123_456_789) == {'sec': 1_700_000_000, 'nanosec': 123_456_789}


def test_rosbags_messages_decode_as_rclpy_ones():
    """Duck typing: a rosbags message class gives the same values as the rclpy message."""
    T = get_typestore(Stores.ROS2_JAZZY).types
    rgb = _rgb(12, 10)
    f = codec.raw_image_fields(rgb, 'bgr8')
    header = T['std_msgs/msg/Header'](stamp=T['builtin_interfaces/msg/Time'](sec=1, nanosec=2), frame_id='c')
    bag_img = T['sensor_msgs/msg/Image'](header=header, **{**f, 'data': np.frombuffer(f['data'], np.uint8)})
    assert np.array_equal(codec.decode_image(bag_img), codec.decode_image(_raw(rgb, 'bgr8')))
    assert codec.header_stamp_ns(bag_img) == 1_000_000_002
    cam = Camera.from_fov(320, 240, 60.0, dist=[0.1, -0.01, 0.0, 0.0])
    cf = codec.camera_info_fields(cam)
    roi = T['sensor_msgs/msg/RegionOfInterest'](**cf.pop('roi'))
    bag_info = T['sensor_msgs/msg/CameraInfo'](header=header, roi=roi, **{
        k: (np.asarray(v, np.float64) if k in ('d', 'k', 'r', 'p') else v) for k, v in cf.items()})
    back = codec.camera_from_info(bag_info)
    assert np.allclose(back.K, cam.K) and np.allclose(back.dist, [0.1, -0.01, 0.0, 0.0, 0.0])


def test_distortion_fields_refuse_models_ros_lacks():
    assert codec.distortion_fields(Camera.from_fov(64, 48, 60.0, dist=np.zeros(8)))[0] == 'rational_polynomial'
    with pytest.raises(ValueError, match='12 OpenCV distortion coefficients'):
        codec.distortion_fields(Camera.from_fov(64, 48, 60.0, dist=np.zeros(12)))


def test_codec_and_session_import_no_ros():
    code = ("import sys, anyvisloc_ros.codec, anyvisloc_ros.session; "
            "print(sorted({m.split('.')[0] for m in sys.modules} & {'rclpy', 'sensor_msgs', 'std_msgs', "
            "'geometry_msgs', 'diagnostic_msgs', 'rosbags', 'builtin_interfaces'}))")
    out = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True, timeout=120, check=True)
    assert out.stdout.strip() == '[]'


def test_debug_image_draws_inliers():
    res = _fix_result()
    res.inliers_uv = np.array([[10.0, 10.0], [30.0, 20.0]])
    img = codec.draw_debug(np.zeros((48, 64, 3), np.uint8), res)
    row = img[20, 25:36]                     # through the circle around (30, 20)
    assert row[:, 1].max() > 150 and row[:, 0].max() == 0     # green: a FIX
    assert img[40:, 40:].max() == 0                           # nothing drawn far from the inliers


# -- gallery <-> PointCloud2 ---------------------------------------------------------------

def _gallery(d=7, n=5, with_nan=True):
    rng = np.random.default_rng(1)
    desc = rng.normal(size=(n, d)).astype(np.float32)
    desc /= np.linalg.norm(desc, axis=1, keepdims=True)
    heights = rng.uniform(0, 30, n)
    if with_nan:
        heights[2] = np.nan
    levels = [TileLevel(0, 50.0, 128, 25.0), TileLevel(1, 70.7, 160, 35.35)]
    key = GalleryKey(version=3, map_hash='ab' * 32, descriptor_id='effnet:1234', extractor_id='sift:x', tiling='t1')
    return Gallery(levels=levels, centres=rng.uniform(-200, 200, (n, 2)), heights=heights,
                   level_of=np.array([0, 0, 1, 1, 0][:n]), descriptors=desc, key=key, feature_kind='sift')


class _FakeMap:
    name, mode, bounds, anchor, ortho_path = 'L01', 'aerial', (0.0, -300.0, 300.0, 0.0), ANCHOR, Path('/x/map.png')


def test_gallery_cloud_roundtrip():
    g = _gallery()
    cloud = messages.gallery_cloud(g, messages.stamp(0.0), 'map')
    assert cloud.width == 5 and cloud.height == 1 and cloud.header.frame_id == 'map'
    names = {f.name: f for f in cloud.fields}
    assert {'x', 'y', 'z', 'size_m', 'level', 'descriptor'} <= set(names) and names['descriptor'].count == 7
    m = codec.parse_manifest(json.dumps(codec.gallery_manifest(g, _FakeMap(), '/tmp/c.npz')))
    assert m['map_hash'] == g.key.map_hash and m['descriptor_id'] == 'effnet:1234'
    assert m['anchor']['crs'] == 'EPSG:32633' and m['cache_path'] == '/tmp/c.npz'
    assert [lv['tile_px'] for lv in m['levels']] == [128, 160]
    back = codec.cloud_to_gallery(cloud, m)
    assert back.key == g.key and not back.has_features
    assert np.allclose(back.centres, g.centres, atol=1e-3)       # float32 on the wire
    assert np.array_equal(back.descriptors, g.descriptors)
    assert np.array_equal(back.level_of, g.level_of) and back.levels == g.levels
    assert np.isnan(back.heights[2]) and np.allclose(back.heights[[0, 1, 3, 4]], g.heights[[0, 1, 3, 4]], atol=1e-4)
    assert np.allclose(back.sizes_m, g.sizes_m)


def test_gallery_cloud_checks():
    g = _gallery()
    cloud = messages.gallery_cloud(g, messages.stamp(0.0), 'map')
    m = codec.gallery_manifest(g, _FakeMap())
    with pytest.raises(ValueError, match='5 points'):
        codec.cloud_to_gallery(cloud, {**m, 'tiles': 6})
    with pytest.raises(ValueError, match='dims'):
        codec.cloud_to_gallery(cloud, {**m, 'descriptor_dim': 8})
    with pytest.raises(ValueError, match='levels'):
        codec.cloud_to_gallery(cloud, {**m, 'levels': m['levels'][:1]})
    cloud.data = bytes(cloud.data)[:-10]
    with pytest.raises(ValueError, match='bytes'):
        codec.cloud_to_gallery(cloud, m)
    with pytest.raises(ValueError, match='format'):
        codec.parse_manifest(json.dumps({'tiles': 1}))
    with pytest.raises(ValueError, match='not JSON'):
        codec.parse_manifest('{')


def test_manifest_mismatch_detection():
    m = codec.gallery_manifest(_gallery(), _FakeMap())
    assert codec.manifest_mismatches(m, 'ab' * 32, 'effnet:1234') == []
    bad = codec.manifest_mismatches(m, 'cd' * 32, 'other:1')
    assert len(bad) == 2 and 'map content hash' in bad[0] and 'descriptor' in bad[1]
