"""Fuzzed ROS message conversions (issue 16, item 4): images raw and compressed, CameraInfo, Imu,
altitude, odometry, the gallery cloud and its manifest, and the NavSatFix/pose outputs.

Messages are real rclpy messages where their types can hold the value, and plain objects with
the same fields where a bag's own schema could send what rclpy would not (wrong lengths).  Every
decoder either returns a usable value or raises :class:`InputError` with a known ``reason``;
nothing else escapes, and a header that declares a huge image is refused before decoding.
"""
from __future__ import annotations

import json
import math
import struct
import zlib
from types import SimpleNamespace

import cv2
import numpy as np
import pytest
from geometry_msgs.msg import PointStamped
from hypothesis import given, settings
from hypothesis import strategies as st
from nav_msgs.msg import Odometry
from sensor_msgs.msg import CameraInfo, CompressedImage, Image, Imu, Range

from anyvisloc_ros import codec
from anyvisloc_ros.core.camera import Pose
from anyvisloc_ros.core.gallery import Gallery, GalleryKey, TileLevel
from anyvisloc_ros.core.geo import GeoAnchor
from anyvisloc_ros.core.localizer import Result, Status
from anyvisloc_ros.errors import InputError
from fuzz_helpers import REFUSAL_MEMORY_BYTES, any_floats, json_paths, mutated, peak_bytes

uint32 = st.one_of(st.integers(0, 64), st.sampled_from([2**31, 2**32 - 1, 10**6]))
RGB = np.random.default_rng(3).integers(0, 256, (12, 16, 3), dtype=np.uint8)
PNG = cv2.imencode('.png', RGB)[1].tobytes()
JPEG = codec.encode_jpeg(RGB, 80)


def _refused(fn, msg, reasons: set[str]):
    try:
        return fn(msg)
    except InputError as e:
        assert e.reason in reasons, (e.reason, str(e))
        return None


def _is_rgb(img, h=None, w=None):
    assert img.dtype == np.uint8 and img.ndim == 3 and img.shape[2] == 3
    assert h is None or img.shape[:2] == (h, w)


# -- images -------------------------------------------------------------------------------------

@pytest.mark.timeout(60)
@settings(max_examples=200)
@given(h=uint32, w=uint32, step=uint32, data=st.binary(max_size=4096),
       encoding=st.one_of(st.sampled_from(list(codec.RAW_ENCODINGS) + ['16UC1', 'yuv422', ' RGB8 ', '']),
                          st.text(max_size=6)))
def test_raw_images_decode_to_their_size_or_are_refused(h, w, step, data, encoding):
    msg = Image(height=h, width=w, step=step, encoding=encoding, data=data)
    img = _refused(codec.decode_image, msg, {'bad_encoding', 'empty_image', 'bad_image'})
    if img is not None:
        _is_rgb(img, h, w)


def test_a_raw_image_declaring_gigapixels_is_refused_without_allocating():
    msg = Image(height=2**32 - 1, width=2**32 - 1, step=2**32 - 1, encoding='rgb8', data=b'\0' * 64)
    with peak_bytes() as peak:
        with pytest.raises(InputError) as info:
            codec.decode_image(msg)
    assert info.value.reason == 'bad_image' and peak.bytes < REFUSAL_MEMORY_BYTES


@pytest.mark.timeout(120)
@settings(max_examples=200)
@given(fmt=st.sampled_from(['jpeg', 'png', codec.JPEG_FORMAT, 'rgb8; png compressed bgr8', '', 'h264', 'JPG']),
       data=st.one_of(mutated(JPEG), mutated(PNG), st.binary(max_size=256)))
def test_compressed_images_decode_or_are_refused(fmt, data):
    img = _refused(codec.decode_image, CompressedImage(format=fmt, data=data),
                   {'bad_encoding', 'empty_image', 'corrupt_image'})
    if img is not None:
        _is_rgb(img)
        assert img.shape[0] * img.shape[1] <= codec.MAX_DECODED_PX


def _png_header(w: int, h: int) -> bytes:
    ihdr = struct.pack('>IIBBBBB', w, h, 8, 2, 0, 0, 0)
    return b'\x89PNG\r\n\x1a\n' + struct.pack('>I', 13) + b'IHDR' + ihdr + struct.pack('>I', zlib.crc32(b'IHDR' + ihdr))


def _jpeg_with_size(w: int, h: int) -> bytes:
    i = JPEG.index(b'\xff\xc0')
    return JPEG[:i + 5] + struct.pack('>HH', h, w) + JPEG[i + 9:]


@pytest.mark.parametrize('data', [_png_header(65535, 65535) + PNG[33:], _png_header(2**31 - 1, 2**31 - 1),
                                  _jpeg_with_size(65535, 65535), _jpeg_with_size(0, 12)])
def test_a_compressed_header_declaring_a_huge_or_empty_image_is_refused_before_decoding(data):
    with pytest.raises(InputError, match='header declares') as info:
        codec.decode_image(CompressedImage(format='png', data=data))
    assert info.value.reason == 'corrupt_image'


# -- CameraInfo, Imu, altitude, odometry ----------------------------------------------------------

@pytest.mark.timeout(60)
@settings(max_examples=200)
@given(k=st.lists(any_floats, min_size=9, max_size=9), d=st.lists(any_floats, max_size=15),
       model=st.sampled_from(['plumb_bob', 'rational_polynomial', '', 'equidistant', ' plumb_bob']),
       w=uint32, h=uint32, bx=st.integers(0, 4), by=st.integers(0, 4),
       roi=st.tuples(st.integers(0, 3), st.integers(0, 3), st.integers(0, 64), st.integers(0, 64)))
def test_camera_info_gives_a_valid_camera_or_is_refused(k, d, model, w, h, bx, by, roi):
    msg = CameraInfo(width=w, height=h, k=k, d=d, distortion_model=model, binning_x=bx, binning_y=by)
    msg.roi.x_offset, msg.roi.y_offset, msg.roi.width, msg.roi.height = roi
    cam = _refused(codec.camera_from_info, msg, {'bad_camera_info', 'uncalibrated'})
    if cam is not None:
        assert np.all(np.isfinite(cam.K)) and cam.K[0, 0] > 0 and cam.K[1, 1] > 0
        assert np.all(np.isfinite(cam.dist)) and (cam.width, cam.height) == (w, h)


@pytest.mark.parametrize('n', [0, 8, 10, 16])
def test_camera_info_k_of_the_wrong_length_is_refused(n):
    msg = SimpleNamespace(k=[500.0] * n, d=[], distortion_model='plumb_bob', width=16, height=12, binning_x=0,
                          binning_y=0, roi=SimpleNamespace(x_offset=0, y_offset=0, width=0, height=0))
    with pytest.raises(InputError, match=f"k has {n} values"):
        codec.camera_from_info(msg)


@pytest.mark.timeout(60)
@settings(max_examples=200)
@given(q=st.tuples(any_floats, any_floats, any_floats, any_floats), cov=st.lists(any_floats, min_size=9, max_size=9))
def test_imu_gives_a_rotation_or_is_refused(q, cov):
    msg = Imu(orientation_covariance=cov)
    msg.orientation.x, msg.orientation.y, msg.orientation.z, msg.orientation.w = q
    R = _refused(codec.imu_rotation, msg, {'bad_attitude'})
    if R is not None:
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-9)
        assert np.linalg.det(R) == pytest.approx(1.0)
    c = _refused(codec.imu_orientation_cov, msg, {'bad_attitude'})
    if c is not None:
        assert c.shape == (3, 3) and np.all(np.isfinite(c))


@pytest.mark.timeout(60)
@settings(max_examples=200)
@given(z=any_floats, r=any_floats, lo=any_floats, hi=any_floats)
def test_altitude_is_a_finite_value_or_is_refused(z, r, lo, hi):
    p = PointStamped()
    p.point.z = z
    v = _refused(codec.altitude_value, p, {'bad_altitude'})
    assert v is None or (math.isfinite(v[0]) and v[1] is codec.altitude_ref_of(p))
    rng = Range(range=r, min_range=lo, max_range=hi)
    v = _refused(codec.altitude_value, rng, {'bad_altitude'})
    assert v is None or (math.isfinite(v[0]) and v[0] >= 0)


@pytest.mark.timeout(60)
@settings(max_examples=200)
@given(x=any_floats, y=any_floats, cov=st.lists(any_floats, min_size=36, max_size=36))
def test_odometry_gives_a_finite_prior_or_is_refused(x, y, cov):
    msg = Odometry()
    msg.pose.pose.position.x, msg.pose.pose.position.y = x, y
    msg.pose.covariance = cov
    prior = _refused(codec.odometry_position, msg, {'bad_odometry'})
    if prior is not None:
        assert np.all(np.isfinite(prior.xy))
        assert prior.cov is None or (prior.cov.shape == (2, 2) and np.all(np.isfinite(prior.cov)))


@pytest.mark.parametrize('n', [0, 9, 35, 37])
def test_odometry_covariance_of_the_wrong_length_is_refused(n):
    msg = SimpleNamespace(pose=SimpleNamespace(pose=SimpleNamespace(position=SimpleNamespace(x=1.0, y=2.0)),
                                               covariance=[0.0] * n),
                          header=SimpleNamespace(stamp=SimpleNamespace(sec=0, nanosec=0), frame_id='map'))
    with pytest.raises(InputError, match='36'):
        codec.odometry_position(msg)


# -- the gallery on the wire ----------------------------------------------------------------------

def _gallery() -> Gallery:
    rng = np.random.default_rng(5)
    desc = rng.normal(size=(6, 5)).astype(np.float32)
    return Gallery(levels=[TileLevel(0, 50.0, 128, 25.0), TileLevel(1, 70.7, 160, 35.35)],
                   centres=rng.uniform(-200, 200, (6, 2)), heights=np.r_[rng.uniform(0, 30, 5), np.nan],
                   level_of=np.array([0, 0, 1, 1, 0, 1]), descriptors=desc / np.linalg.norm(desc, axis=1)[:, None],
                   key=GalleryKey(version=4, map_hash='ab' * 32, descriptor_id='d:1', extractor_id='', tiling='t'),
                   vlad_centroids=rng.normal(size=(2, 5)).astype(np.float32))


class _Map:
    name, mode, bounds, anchor, ortho_path = 'L01', 'aerial', (0.0, -300.0, 300.0, 0.0), None, None


GALLERY = _gallery()
MANIFEST = codec.gallery_manifest(GALLERY, _Map())
CLOUD = codec.gallery_cloud_fields(GALLERY)

json_values = st.recursive(
    st.none() | st.booleans() | st.integers(-2**70, 2**70) | any_floats | st.text(max_size=8),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=6), inner, max_size=4),
    max_leaves=10)




def _cloud(**changes):
    f = {**CLOUD, **changes}
    return SimpleNamespace(**{**f, 'fields': [SimpleNamespace(**x) for x in f['fields']]})


def _rebuild(text: str, cloud):
    """What the localizer's gallery session does: parse, then rebuild; a Gallery or None (refused)."""
    m = _refused(codec.parse_manifest, text, {'bad_gallery'})
    if m is None:
        return None
    g = _refused(lambda c: codec.cloud_to_gallery(c, m), cloud, {'bad_gallery'})
    if g is not None:
        assert len(g) == m['tiles'] and g.descriptors.shape == (len(g), m['descriptor_dim'])
        assert np.all(np.isfinite(g.centres)) and np.all(np.isfinite(g.descriptors))
        assert len(g) == 0 or 0 <= g.level_of.min() <= g.level_of.max() < len(g.levels)
        for i in range(len(g)):
            g.tile_grid(i)
    return g


@pytest.mark.timeout(120)
@settings(max_examples=200)
@given(data=st.data())
def test_any_json_value_anywhere_in_the_gallery_manifest_rebuilds_or_is_refused(data):
    where = data.draw(st.sampled_from(list(json_paths(MANIFEST))[1:]))
    doc = json.loads(json.dumps(MANIFEST))
    node = doc
    for k in where[:-1]:
        node = node[k]
    node[where[-1]] = data.draw(json_values)
    _rebuild(json.dumps(doc), _cloud())


@pytest.mark.timeout(60)
@settings(max_examples=100)
@given(data=st.data())
def test_damaged_gallery_manifest_text_rebuilds_or_is_refused(data):
    text = data.draw(mutated(json.dumps(MANIFEST).encode())).decode('utf-8', errors='replace')
    _rebuild(text, _cloud())


@pytest.mark.parametrize('text', ['', '[' * 100_000, '9' * 5000, 'null'])
def test_hostile_gallery_manifest_texts_are_refused(text):
    with pytest.raises(InputError):
        codec.parse_manifest(text)


@pytest.mark.timeout(120)
@settings(max_examples=250)
@given(field=st.integers(0, 6), datatype=st.integers(0, 9), offset=st.integers(-4, 80), count=st.integers(-1, 9),
       step=st.one_of(st.just(CLOUD['point_step']), st.integers(0, 80)), width=st.one_of(st.just(6), uint32),
       height=st.sampled_from([1, 0, 2]), data=st.one_of(st.just(CLOUD['data']), mutated(CLOUD['data'])),
       bigendian=st.booleans())
def test_any_cloud_layout_rebuilds_or_is_refused(field, datatype, offset, count, step, width, height, data,
                                                 bigendian):
    fields = [dict(f) for f in CLOUD['fields']]
    fields[field].update(datatype=datatype, offset=offset, count=count)
    cloud = _cloud(fields=fields, point_step=step, width=width, height=height, data=data, is_bigendian=bigendian)
    _rebuild(json.dumps(MANIFEST), cloud)


def test_an_empty_gallery_round_trips():
    g = Gallery(levels=GALLERY.levels, centres=np.zeros((0, 2)), heights=np.zeros(0), level_of=np.zeros(0, np.int64),
                descriptors=np.zeros((0, 5), np.float32), key=GALLERY.key)
    m = codec.parse_manifest(json.dumps(codec.gallery_manifest(g, _Map())))
    back = codec.cloud_to_gallery(_cloud(**codec.gallery_cloud_fields(g)), m)
    assert len(back) == 0 and back.descriptors.shape == (0, 5)


# -- outputs: a FIX the flight controller cannot weigh is never sent as a fix -------------------

ANCHOR = GeoAnchor(crs='EPSG:32633', origin_easting=436000.0, origin_northing=5272000.0)


@pytest.mark.timeout(60)
@settings(max_examples=150)
@given(cov=st.one_of(st.none(), st.lists(any_floats, min_size=36, max_size=36), st.lists(any_floats, max_size=9)),
       xy=st.tuples(st.floats(-1e7, 1e7), st.floats(-1e7, 1e7)))
def test_a_fix_without_a_finite_covariance_is_published_as_no_fix(cov, xy):
    c = None if cov is None else np.asarray(cov, dtype=np.float64)
    if c is not None and c.size == 36:
        c = c.reshape(6, 6)
    result = Result(status=Status.FIX, reason=None, pose=Pose(R=np.eye(3), C=[xy[0], xy[1], 100.0]), covariance=c)
    f = codec.navsatfix_fields(result, ANCHOR)
    finite = c is not None and c.shape == (6, 6) and bool(np.all(np.isfinite(c)))
    if f['status']['status'] == codec.STATUS_FIX:
        assert finite and math.isfinite(f['latitude']) and math.isfinite(f['longitude'])
        assert all(math.isfinite(v) for v in f['position_covariance'])
    else:
        assert math.isnan(f['latitude']) and f['position_covariance_type'] == codec.COVARIANCE_TYPE_UNKNOWN
    if not finite:
        assert f['status']['status'] == codec.STATUS_NO_FIX
        with pytest.raises(ValueError, match='covariance'):
            codec.pose_fields(result, np.eye(3))
