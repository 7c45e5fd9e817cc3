"""Message <-> core conversions (anyvisloc_ros.nodes.conversions), without DDS."""
import json
import math
import py_compile
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip('rclpy', reason='the ROS message packages (ros-jazzy-common-interfaces) are not installed')

from geometry_msgs.msg import PointStamped  # noqa: E402
from sensor_msgs.msg import CompressedImage, Image, Imu, NavSatFix, NavSatStatus, Range  # noqa: E402

from anyvisloc_ros import interfaces as itf  # noqa: E402
from anyvisloc_ros.config import ConfigError  # noqa: E402
from anyvisloc_ros.core.camera import Camera, Pose, attitude_to_R  # noqa: E402
from anyvisloc_ros.core.gallery import Gallery, GalleryKey, TileLevel  # noqa: E402
from anyvisloc_ros.core.geo import GeoAnchor  # noqa: E402
from anyvisloc_ros.core.localizer import Reason, Result, Status  # noqa: E402
from anyvisloc_ros.nodes import conversions as conv  # noqa: E402
from anyvisloc_ros.nodes.params import NodeParam, coerce  # noqa: E402

REPO = Path(__file__).resolve().parents[1]


def _rgb(h=48, w=64):
    rng = np.random.default_rng(0)
    return rng.integers(0, 255, (h, w, 3), dtype=np.uint8)


# -- images ----------------------------------------------------------------------------------

def test_raw_encodings_roundtrip_to_rgb():
    rgb = _rgb()
    assert np.array_equal(conv.decode_image(conv.rgb_to_image_msg(rgb)), rgb)
    bgr = conv.rgb_to_image_msg(np.ascontiguousarray(rgb[:, :, ::-1]), encoding='bgr8')
    assert np.array_equal(conv.decode_image(bgr), rgb)
    rgba = conv.rgb_to_image_msg(np.dstack([rgb, np.full(rgb.shape[:2], 7, np.uint8)]), encoding='rgba8')
    assert np.array_equal(conv.decode_image(rgba), rgb)
    bgra = conv.rgb_to_image_msg(np.dstack([rgb[:, :, ::-1], np.zeros(rgb.shape[:2], np.uint8)]), encoding='bgra8')
    assert np.array_equal(conv.decode_image(bgra), rgb)
    gray = rgb[:, :, 0].copy()
    m = conv.rgb_to_image_msg(gray, encoding='mono8')
    out = conv.decode_image(m)
    assert out.shape == rgb.shape and np.array_equal(out[:, :, 1], gray)


def test_raw_image_with_row_padding():
    rgb = _rgb(10, 9)
    m = Image(height=10, width=9, encoding='rgb8', step=32)
    buf = np.zeros((10, 32), np.uint8)
    buf[:, :27] = rgb.reshape(10, 27)
    m.data = buf.tobytes()
    assert np.array_equal(conv.decode_image(m), rgb)


@pytest.mark.parametrize('mutate, reason', [
    (lambda m: setattr(m, 'encoding', '16UC1'), 'bad_encoding'),
    (lambda m: setattr(m, 'encoding', 'bayer_rggb8'), 'bad_encoding'),
    (lambda m: (setattr(m, 'width', 0), setattr(m, 'height', 0)), 'empty_image'),
    (lambda m: setattr(m, 'step', 10), 'bad_image'),
    (lambda m: setattr(m, 'data', bytes(100)), 'bad_image'),
])
def test_raw_image_errors(mutate, reason):
    m = conv.rgb_to_image_msg(_rgb())
    mutate(m)
    with pytest.raises(conv.InputError) as e:
        conv.decode_image(m)
    assert e.value.reason == reason


def test_compressed_decode_and_errors():
    rgb = np.zeros((40, 60, 3), np.uint8)
    rgb[:, :30] = (200, 30, 10)
    out = conv.decode_compressed(conv.rgb_to_compressed_msg(rgb, quality=95))
    assert out.shape == rgb.shape and np.abs(out.astype(int) - rgb).mean() < 4   # RGB order kept
    with pytest.raises(conv.InputError) as e:
        conv.decode_compressed(CompressedImage(format='jpeg', data=b'\xff\xd8garbage' * 10))
    assert e.value.reason == 'corrupt_image' and 'could not decode' in str(e.value)
    with pytest.raises(conv.InputError) as e:
        conv.decode_compressed(CompressedImage(format='jpeg', data=b''))
    assert e.value.reason == 'empty_image'


# -- camera info, imu, altitude ------------------------------------------------------------

def test_camera_info_roundtrip_and_models():
    cam = Camera(K=np.array([[300.0, 0, 160], [0, 310, 120], [0, 0, 1]]), width=320, height=240,
                 dist=np.array([0.1, -0.02, 0.001, 0.0, 0.003]))
    back = conv.camera_from_info(conv.camera_to_info(cam))
    assert np.allclose(back.K, cam.K) and np.allclose(back.dist, cam.dist) and (back.width, back.height) == (320, 240)
    m = conv.camera_to_info(cam)
    m.distortion_model = 'rational_polynomial'
    m.d = [0.1, 0.0, 0.0, 0.0, 0.0, 0.01, 0.0, 0.0]
    assert conv.camera_from_info(m).dist.size == 8


@pytest.mark.parametrize('mutate, reason, text', [
    (lambda m: setattr(m, 'k', [0.0] * 9), 'uncalibrated', 'camera not calibrated'),
    (lambda m: setattr(m, 'distortion_model', 'equidistant'), 'bad_camera_info', 'equidistant'),
    (lambda m: setattr(m, 'd', [0.1, 0.2]), 'bad_camera_info', 'coefficients'),
    (lambda m: setattr(m, 'binning_x', 2), 'bad_camera_info', 'binning'),
    (lambda m: setattr(m, 'width', 0), 'bad_camera_info', 'size'),
])
def test_camera_info_errors(mutate, reason, text):
    m = conv.camera_to_info(Camera.from_fov(320, 240, 60.0))
    mutate(m)
    with pytest.raises(conv.InputError) as e:
        conv.camera_from_info(m)
    assert e.value.reason == reason and text in str(e.value)


def test_imu_rotation_and_errors():
    R = attitude_to_R(3.0, 20.0, 75.0)
    assert np.allclose(conv.imu_rotation(conv.rotation_to_imu(R)), R, atol=1e-9)
    for q in ((float('nan'), 0, 0, 1), (0, 0, 0, 2.0), (0, 0, 0, 0)):
        m = Imu()
        m.orientation.x, m.orientation.y, m.orientation.z, m.orientation.w = (float(v) for v in q)
        with pytest.raises(conv.InputError) as e:
            conv.imu_rotation(m)
        assert e.value.reason == 'bad_attitude'
    m = conv.rotation_to_imu(R)
    m.orientation_covariance[0] = -1.0
    with pytest.raises(conv.InputError, match='no orientation'):
        conv.imu_rotation(m)


def test_altitude_messages():
    p = PointStamped()
    p.point.z = 123.5
    assert conv.altitude_from_point(p) == 123.5
    p.point.z = float('nan')
    with pytest.raises(conv.InputError):
        conv.altitude_from_point(p)
    r = Range(range=80.0, min_range=0.5, max_range=150.0)
    assert conv.altitude_from_range(r) == 80.0
    for bad in (float('inf'), 200.0, 0.1):
        r.range = bad
        with pytest.raises(conv.InputError):
            conv.altitude_from_range(r)


# -- outputs ---------------------------------------------------------------------------------

ANCHOR = GeoAnchor(crs='EPSG:32633', origin_easting=426000.0, origin_northing=5323000.0, geoid_undulation=45.0)


def _fix_result(C=(100.0, -50.0, 120.0)):
    cov = np.diag([4.0, 1.0, 9.0, 1e-4, 1e-4, 1e-4])
    cov[0, 1] = cov[1, 0] = 0.5
    return Result(Status.FIX, None, pose=Pose(R=attitude_to_R(0, 10, 30), C=np.array(C)), covariance=cov,
                  n_inliers=80)


def test_navsatfix_fix():
    res = _fix_result()
    stamp = conv.sec_to_stamp(12.25)
    m = conv.result_to_navsatfix(res, stamp, 'camera_optical_frame', ANCHOR)
    assert isinstance(m, NavSatFix) and m.header.frame_id == 'camera_optical_frame'
    assert conv.stamp_to_sec(m.header.stamp) == pytest.approx(12.25)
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
    m = conv.result_to_navsatfix(res, conv.sec_to_stamp(1.0), 'gps', ANCHOR)
    assert m.status.status == NavSatStatus.STATUS_NO_FIX
    assert all(math.isnan(v) for v in (m.latitude, m.longitude, m.altitude))
    assert m.position_covariance_type == NavSatFix.COVARIANCE_TYPE_UNKNOWN
    no_n = GeoAnchor(crs='EPSG:32633', origin_easting=426000.0, origin_northing=5323000.0)
    res = _fix_result()
    m = conv.result_to_navsatfix(res, conv.sec_to_stamp(1.0), 'gps', no_n)
    # Unknown vertical datum: still a finite altitude (N = 0), the vertical variance covering the geoid.
    assert m.status.status == NavSatStatus.STATUS_FIX and math.isfinite(m.latitude)
    assert m.altitude == pytest.approx(res.pose.C[2]) and m.position_covariance[8] >= 107.0 ** 2


def test_pose_camera_and_base_link():
    res = _fix_result()
    mount = itf.default_mount()
    cam = conv.result_to_pose(res, conv.sec_to_stamp(3.0), 'map', mount, 'camera')
    base = conv.result_to_pose(res, conv.sec_to_stamp(3.0), 'map', mount, 'base_link')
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
        conv.output_rotation(res.pose.R, mount, 'odom')


def test_debug_image_draws_inliers():
    res = _fix_result()
    res.inliers_uv = np.array([[10.0, 10.0], [30.0, 20.0]])
    img = conv.draw_debug(np.zeros((48, 64, 3), np.uint8), res)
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
    cloud = conv.gallery_to_cloud(g, conv.sec_to_stamp(0.0))
    assert cloud.width == 5 and cloud.height == 1 and cloud.header.frame_id == 'map'
    names = {f.name: f for f in cloud.fields}
    assert {'x', 'y', 'z', 'size_m', 'level', 'descriptor'} <= set(names) and names['descriptor'].count == 7
    m = conv.parse_manifest(json.dumps(conv.gallery_manifest(g, _FakeMap(), '/tmp/c.npz')))
    assert m['map_hash'] == g.key.map_hash and m['descriptor_id'] == 'effnet:1234'
    assert m['anchor']['crs'] == 'EPSG:32633' and m['cache_path'] == '/tmp/c.npz'
    assert [lv['tile_px'] for lv in m['levels']] == [128, 160]
    back = conv.cloud_to_gallery(cloud, m)
    assert back.key == g.key and not back.has_features
    assert np.allclose(back.centres, g.centres, atol=1e-3)       # float32 on the wire
    assert np.array_equal(back.descriptors, g.descriptors)
    assert np.array_equal(back.level_of, g.level_of) and back.levels == g.levels
    assert np.isnan(back.heights[2]) and np.allclose(back.heights[[0, 1, 3, 4]], g.heights[[0, 1, 3, 4]], atol=1e-4)
    assert np.allclose(back.sizes_m, g.sizes_m)


def test_gallery_cloud_checks():
    g = _gallery()
    cloud = conv.gallery_to_cloud(g, conv.sec_to_stamp(0.0))
    m = conv.gallery_manifest(g, _FakeMap())
    with pytest.raises(ValueError, match='5 points'):
        conv.cloud_to_gallery(cloud, {**m, 'tiles': 6})
    with pytest.raises(ValueError, match='dims'):
        conv.cloud_to_gallery(cloud, {**m, 'descriptor_dim': 8})
    with pytest.raises(ValueError, match='levels'):
        conv.cloud_to_gallery(cloud, {**m, 'levels': m['levels'][:1]})
    cloud.data = bytes(cloud.data)[:-10]
    with pytest.raises(ValueError, match='bytes'):
        conv.cloud_to_gallery(cloud, m)
    with pytest.raises(ValueError, match='format'):
        conv.parse_manifest(json.dumps({'tiles': 1}))
    with pytest.raises(ValueError, match='not JSON'):
        conv.parse_manifest('{')


def test_manifest_mismatch_detection():
    m = conv.gallery_manifest(_gallery(), _FakeMap())
    assert conv.manifest_mismatches(m, 'ab' * 32, 'effnet:1234') == []
    bad = conv.manifest_mismatches(m, 'cd' * 32, 'other:1')
    assert len(bad) == 2 and 'map content hash' in bad[0] and 'descriptor' in bad[1]


# -- node parameters, launch file --------------------------------------------------------------

def test_node_param_coercion():
    assert coerce(NodeParam('a', 0.05, ''), 1) == 1.0
    assert math.isnan(coerce(NodeParam('n', float('nan'), '', allow_nan=True), float('nan')))
    with pytest.raises(ConfigError, match="'a'"):
        coerce(NodeParam('a', 0.05, ''), 'x')
    with pytest.raises(ConfigError, match="'t'.*one of"):
        coerce(NodeParam('t', 'raw', '', choices=('raw', 'compressed')), 'jpeg')
    with pytest.raises(ConfigError, match='3 numbers'):
        coerce(NodeParam('m', [0.0, 0.0, 0.0], '', length=3), [1.0, 2.0])
    with pytest.raises(ConfigError, match='minimum'):
        coerce(NodeParam('s', 0.05, '', lo=0.0), -1.0)
    with pytest.raises(ConfigError, match='true or false'):
        coerce(NodeParam('b', True, ''), 1)


def test_config_files_are_complete_and_valid():
    from anyvisloc_ros.config import build_config, load_yaml
    from anyvisloc_ros.nodes.gallery_node import GALLERY_PARAMS
    from anyvisloc_ros.nodes.localizer_node import LOCALIZER_PARAMS
    import yaml
    def flat(d, prefix=''):
        out = {}
        for k, v in d.items():
            out.update(flat(v, f"{prefix}{k}.") if isinstance(v, dict) else {prefix + k: v})
        return out

    for name, specs in (('gallery', GALLERY_PARAMS), ('localizer', LOCALIZER_PARAMS)):
        path = REPO / 'config' / f'{name}.yaml'
        tree = load_yaml(path)
        build_config({k: v for k, v in tree.items() if k in ('models', 'gallery', 'localizer')})
        params = flat(yaml.safe_load(path.read_text())[f'/**/{name}']['ros__parameters'])
        own = {p.name for p in specs}
        tree_keys = {k for k in params if k.split('.')[0] in ('models', 'gallery', 'localizer')}
        assert set(params) == own | tree_keys, f"{path}: unknown keys {set(params) - own - tree_keys}"
        for p in specs:                   # every node parameter is in the file, with a valid value
            assert p.name in params, f"{path}: {p.name} missing"
            coerce(p, params[p.name])
        assert '#' in path.read_text()


def test_launch_file_compiles(tmp_path):
    # cfile: keep the byte code out of the source tree.
    py_compile.compile(str(REPO / 'launch' / 'anyvisloc.launch.py'), cfile=str(tmp_path / 'launch.pyc'), doraise=True)
