"""ROS messages <-> core types.  Every check a node makes on its inputs lives here, so it is
unit-tested without DDS (``test/test_conversions.py``).

Conventions (README "ROS interface"):

* Images come out RGB uint8 (H, W, 3), whatever the transport or encoding.
* A bad input raises :class:`InputError`, whose ``reason`` is a short stable code (counted in
  diagnostics) and whose message says what was wrong with which field.
* ``NavSatFix``: lat/lon through the map's :class:`GeoAnchor`; altitude above the WGS84
  ellipsoid, always finite (:mod:`anyvisloc_ros.core.vertical`: a geoid grid, else the vertical
  variance covers the geoid); ``position_covariance`` in true ENU
  (m^2, the map-frame covariance turned by the grid convergence), type APPROXIMATED;
  ``status.service`` = 0: no GNSS constellation was used, so a GPS_INPUT/MAVLink bridge cannot
  mistake the source for a satellite receiver.  NO_FIX: status -1, NaN lat/lon/alt, covariance
  type UNKNOWN.
* ``PoseWithCovarianceStamped`` in ``map``: the camera optical frame's pose or the body
  (``base_link``) pose ``R_base = R_cam @ mount^T`` (the mount is a pure rotation, so both share
  the position); the 6x6 row-major covariance is over (x, y, z, rot_x, rot_y, rot_z) with the
  rotation increments about the fixed ``map`` axes, which are the same for both frames.
* Gallery ``PointCloud2``: one point per tile in tile-id order; fields ``x, y, z`` (float32;
  tile centre in map ENU, z = DSM height at the centre or 0), ``size_m`` (float32), ``level``
  (int32), ``height_valid`` (uint8: 0 where the DSM has no height there) and ``descriptor``
  (float32, count = D).  The JSON manifest beside it says what the gallery is.
"""
from __future__ import annotations

import json
import math
import sys

import cv2
import numpy as np
from geometry_msgs.msg import PoseWithCovarianceStamped
from sensor_msgs.msg import CameraInfo, CompressedImage, Image, Imu, NavSatFix, NavSatStatus, PointCloud2, PointField
from std_msgs.msg import Header

from anyvisloc_ros.core.camera import Camera, R_to_quat_xyzw, quat_xyzw_to_R
from anyvisloc_ros.core.gallery import Gallery, GalleryKey, TileLevel
from anyvisloc_ros.core.geo import GeoAnchor
from anyvisloc_ros.core.localizer import Result
from anyvisloc_ros.core.vertical import vertical_reference

MANIFEST_FORMAT = 'anyvisloc_ros.gallery/1'


class InputError(ValueError):
    """A message the node cannot use.  ``reason`` is a short code for counters and diagnostics."""

    def __init__(self, reason: str, message: str):
        super().__init__(message)
        self.reason = reason


# -- time ----------------------------------------------------------------------------------

def stamp_to_sec(stamp) -> float:
    return float(stamp.sec) + float(stamp.nanosec) * 1e-9


def sec_to_stamp(t: float, stamp=None):
    from builtin_interfaces.msg import Time  # noqa: PLC0415
    st = stamp if stamp is not None else Time()
    sec = math.floor(t)
    ns = int(round((t - sec) * 1e9))
    if ns >= 1_000_000_000:
        sec, ns = sec + 1, ns - 1_000_000_000
    st.sec, st.nanosec = int(sec), ns
    return st


# -- images --------------------------------------------------------------------------------

_RAW_ENCODINGS = {  # encoding -> (channels, cv2 conversion to RGB or None)
    'rgb8': (3, None),
    'bgr8': (3, cv2.COLOR_BGR2RGB),
    'mono8': (1, cv2.COLOR_GRAY2RGB),
    'rgba8': (4, cv2.COLOR_RGBA2RGB),
    'bgra8': (4, cv2.COLOR_BGRA2RGB),
}


def decode_compressed(msg: CompressedImage) -> np.ndarray:
    """CompressedImage (jpeg/png, any image_transport ``format`` string) -> RGB uint8."""
    data = msg.data
    fmt = (msg.format or '').lower()
    # image_transport formats read "jpeg", "png" or "<enc>; jpeg compressed <enc>"; anything else
    # (h264, theora, ...) is a video codec that this node does not decode.
    if fmt and not any(k in fmt for k in ('jpeg', 'jpg', 'png')):
        raise InputError('bad_encoding', f"CompressedImage format {msg.format!r} is not JPEG or PNG "
                                         "(video transports such as h264 or theora are not supported)")
    if len(data) == 0:
        raise InputError('empty_image', f"CompressedImage (format {msg.format!r}) has no data")
    buf = np.frombuffer(bytes(data) if not isinstance(data, (bytes, bytearray)) else data, dtype=np.uint8)
    img = cv2.imdecode(buf, cv2.IMREAD_COLOR)
    if img is None or img.size == 0:
        raise InputError('corrupt_image', f"CompressedImage (format {msg.format!r}): could not decode "
                                          f"{len(buf)} bytes as an image (corrupt or unsupported codec)")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def decode_image(msg: Image) -> np.ndarray:
    """sensor_msgs/Image in rgb8/bgr8/mono8/rgba8/bgra8 -> RGB uint8 (a copy)."""
    enc = msg.encoding.strip().lower()
    if enc not in _RAW_ENCODINGS:
        raise InputError('bad_encoding', f"Image encoding {msg.encoding!r} is not supported "
                                         f"(use one of {', '.join(_RAW_ENCODINGS)})")
    ch, conv = _RAW_ENCODINGS[enc]
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    if h == 0 or w == 0:
        raise InputError('empty_image', f"Image is {w}x{h}")
    if step < w * ch:
        raise InputError('bad_image', f"Image step {step} is smaller than width*channels = {w * ch}")
    if len(msg.data) < step * h:
        raise InputError('bad_image', f"Image data has {len(msg.data)} bytes, expected step*height = {step * h}")
    buf = np.frombuffer(bytes(msg.data) if not isinstance(msg.data, (bytes, bytearray)) else msg.data,
                        dtype=np.uint8, count=step * h)
    img = buf.reshape(h, step)[:, :w * ch].reshape(h, w, ch)
    if conv is None:
        return np.ascontiguousarray(img)
    return cv2.cvtColor(img if ch > 1 else img[:, :, 0], conv)


def rgb_to_image_msg(rgb: np.ndarray, header: Header | None = None, encoding: str = 'rgb8') -> Image:
    img = np.ascontiguousarray(rgb, dtype=np.uint8)
    msg = Image()
    if header is not None:
        msg.header = header
    msg.height, msg.width = int(img.shape[0]), int(img.shape[1])
    msg.encoding = encoding
    msg.is_bigendian = 0
    msg.step = int(img.shape[1] * (img.shape[2] if img.ndim == 3 else 1))
    msg.data = img.tobytes()
    return msg


def rgb_to_compressed_msg(rgb: np.ndarray, header: Header | None = None, quality: int = 90) -> CompressedImage:
    ok, enc = cv2.imencode('.jpg', cv2.cvtColor(np.asarray(rgb, np.uint8), cv2.COLOR_RGB2BGR),
                           [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise ValueError("JPEG encoding failed")
    msg = CompressedImage()
    if header is not None:
        msg.header = header
    msg.format = 'rgb8; jpeg compressed bgr8'
    msg.data = enc.tobytes()
    return msg


# -- camera info, attitude, altitude ---------------------------------------------------------

_DIST_MODELS = {'plumb_bob': (5,), 'rational_polynomial': (8,), '': (0,)}


def camera_from_info(msg: CameraInfo) -> Camera:
    """CameraInfo (plumb_bob or rational_polynomial, no binning/ROI) -> Camera."""
    K = np.asarray(msg.k, dtype=np.float64).reshape(3, 3)
    if not np.any(K):
        raise InputError('uncalibrated', "CameraInfo K is all zero: camera not calibrated")
    model = msg.distortion_model.strip()
    d = np.asarray(msg.d, dtype=np.float64)
    if model not in _DIST_MODELS:
        raise InputError('bad_camera_info', f"CameraInfo distortion_model {model!r} is not supported "
                                            f"(plumb_bob or rational_polynomial)")
    if d.size == 0:
        d = np.zeros(5)
    elif model == 'plumb_bob' and d.size != 5 or model == 'rational_polynomial' and d.size != 8:
        raise InputError('bad_camera_info', f"CameraInfo {model} needs {_DIST_MODELS[model][0]} "
                                            f"coefficients in D, got {d.size}")
    if model == '' and np.any(d):
        raise InputError('bad_camera_info', "CameraInfo has distortion coefficients but no distortion_model")
    if msg.binning_x > 1 or msg.binning_y > 1:
        raise InputError('bad_camera_info', f"CameraInfo binning {msg.binning_x}x{msg.binning_y} is not supported")
    roi = msg.roi
    if (roi.width or roi.height) and (roi.x_offset or roi.y_offset or roi.width != msg.width
                                      or roi.height != msg.height):
        raise InputError('bad_camera_info', "CameraInfo with a region of interest is not supported")
    try:
        return Camera(K=K, width=int(msg.width), height=int(msg.height), dist=d)
    except ValueError as e:
        raise InputError('bad_camera_info', f"CameraInfo: {e}") from None


def camera_to_info(camera: Camera, header: Header | None = None) -> CameraInfo:
    msg = CameraInfo()
    if header is not None:
        msg.header = header
    msg.width, msg.height = camera.width, camera.height
    msg.distortion_model = 'plumb_bob' if camera.dist.size <= 5 else 'rational_polynomial'
    d = np.zeros(5 if camera.dist.size <= 5 else 8)
    d[:min(d.size, camera.dist.size)] = camera.dist[:d.size]
    msg.d = d.tolist()
    msg.k = camera.K.ravel().tolist()
    msg.r = np.eye(3).ravel().tolist()
    P = np.zeros((3, 4))
    P[:, :3] = camera.K
    msg.p = P.ravel().tolist()
    return msg


def imu_rotation(msg: Imu) -> np.ndarray:
    """Imu orientation -> rotation matrix (IMU frame in true-north ENU, REP-145)."""
    if msg.orientation_covariance[0] == -1.0:
        raise InputError('bad_attitude', "Imu has no orientation (orientation_covariance[0] == -1)")
    q = msg.orientation
    try:
        return quat_xyzw_to_R([q.x, q.y, q.z, q.w])
    except ValueError as e:
        raise InputError('bad_attitude', f"Imu orientation: {e}") from None


def rotation_to_imu(R: np.ndarray, header: Header | None = None) -> Imu:
    msg = Imu()
    if header is not None:
        msg.header = header
    x, y, z, w = R_to_quat_xyzw(R)
    msg.orientation.x, msg.orientation.y, msg.orientation.z, msg.orientation.w = float(x), float(y), float(z), float(w)
    msg.angular_velocity_covariance[0] = -1.0
    msg.linear_acceleration_covariance[0] = -1.0
    return msg


def altitude_from_point(msg) -> float:
    """geometry_msgs/PointStamped: z = height above the map datum."""
    z = float(msg.point.z)
    if not math.isfinite(z):
        raise InputError('bad_altitude', f"PointStamped altitude z = {z!r} is not finite")
    return z


def altitude_from_range(msg) -> float:
    """sensor_msgs/Range of a downward range finder: height above ground."""
    r = float(msg.range)
    if not math.isfinite(r):
        raise InputError('bad_altitude', f"Range {r!r} is not finite (out of range?)")
    lo, hi = float(msg.min_range), float(msg.max_range)
    if (math.isfinite(lo) and r < lo) or (math.isfinite(hi) and hi > 0 and r > hi):
        raise InputError('bad_altitude', f"Range {r:.2f} m is outside [{lo}, {hi}] m")
    return r


# -- results -> outputs ------------------------------------------------------------------------

def make_header(stamp, frame_id: str) -> Header:
    h = Header()
    h.stamp = stamp
    h.frame_id = frame_id
    return h


def no_fix_navsatfix(stamp, frame_id: str) -> NavSatFix:
    msg = NavSatFix()
    msg.header = make_header(stamp, frame_id)
    msg.status.status = NavSatStatus.STATUS_NO_FIX
    msg.status.service = 0
    msg.latitude = msg.longitude = msg.altitude = float('nan')
    msg.position_covariance_type = NavSatFix.COVARIANCE_TYPE_UNKNOWN
    return msg


def result_to_navsatfix(result: Result, stamp, frame_id: str, anchor: GeoAnchor) -> NavSatFix:
    """A FIX as a NavSatFix (see the module docstring); a NO_FIX as :func:`no_fix_navsatfix`."""
    if not result.ok or result.pose is None:
        return no_fix_navsatfix(stamp, frame_id)
    C = result.pose.C
    lat, lon, _ = (float(v) for v in anchor.map_to_wgs84(C))
    vref = vertical_reference(anchor)
    alt = vref.ellipsoidal_height(lat, lon, float(C[2]) + anchor.height_offset)
    cov = np.asarray(result.covariance, dtype=np.float64)[:3, :3]
    cov_enu = anchor.covariance_to_true_enu(C[:2], 0.5 * (cov + cov.T))
    cov_enu[2, 2] += vref.extra_variance
    msg = NavSatFix()
    msg.header = make_header(stamp, frame_id)
    msg.status.status = NavSatStatus.STATUS_FIX
    msg.status.service = 0
    msg.latitude, msg.longitude, msg.altitude = lat, lon, alt
    msg.position_covariance = [float(v) for v in cov_enu.ravel()]
    msg.position_covariance_type = NavSatFix.COVARIANCE_TYPE_APPROXIMATED
    return msg


def output_rotation(R_cam: np.ndarray, mount: np.ndarray, pose_frame: str) -> np.ndarray:
    """The published orientation: the camera's, or the body's ``R_cam @ mount^T``."""
    if pose_frame == 'camera':
        return np.asarray(R_cam, dtype=np.float64)
    if pose_frame == 'base_link':
        return np.asarray(R_cam, dtype=np.float64) @ np.asarray(mount, dtype=np.float64).T
    raise ValueError(f"pose_frame must be 'camera' or 'base_link', got {pose_frame!r}")


def result_to_pose(result: Result, stamp, map_frame: str, mount: np.ndarray,
                   pose_frame: str = 'base_link') -> PoseWithCovarianceStamped:
    if result.pose is None:
        raise ValueError("result has no pose")
    msg = PoseWithCovarianceStamped()
    msg.header = make_header(stamp, map_frame)
    C = result.pose.C
    p = msg.pose.pose.position
    p.x, p.y, p.z = float(C[0]), float(C[1]), float(C[2])
    q = R_to_quat_xyzw(output_rotation(result.pose.R, mount, pose_frame))
    o = msg.pose.pose.orientation
    o.x, o.y, o.z, o.w = (float(v) for v in q)
    cov = np.asarray(result.covariance, dtype=np.float64)
    msg.pose.covariance = [float(v) for v in (0.5 * (cov + cov.T)).ravel()]
    return msg


def draw_debug(rgb: np.ndarray, result: Result | None, text: str = '') -> np.ndarray:
    """The query with the PnP inliers drawn (green on a FIX, red on a NO_FIX) and a status line."""
    img = np.ascontiguousarray(rgb, dtype=np.uint8).copy()
    colour = (0, 255, 0) if result is not None and result.ok else (255, 64, 64)
    if result is not None and result.inliers_uv is not None:
        for u, v in np.asarray(result.inliers_uv).reshape(-1, 2):
            cv2.circle(img, (int(round(u)), int(round(v))), 3, colour, 1, cv2.LINE_AA)
    if result is not None and not text:
        text = 'FIX' if result.ok else f"NO_FIX {result.reason.value if result.reason else ''}"
        text += f"  inliers {result.n_inliers}"
    cv2.putText(img, text, (8, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.5, colour, 1, cv2.LINE_AA)
    return img


# -- gallery <-> PointCloud2 ---------------------------------------------------------------

_PF = {PointField.INT8: 'i1', PointField.UINT8: 'u1', PointField.INT16: 'i2', PointField.UINT16: 'u2',
       PointField.INT32: 'i4', PointField.UINT32: 'u4', PointField.FLOAT32: 'f4', PointField.FLOAT64: 'f8'}


def _cloud_dtype(d: int) -> tuple[np.dtype, list[PointField]]:
    spec = [('x', PointField.FLOAT32, 1), ('y', PointField.FLOAT32, 1), ('z', PointField.FLOAT32, 1),
            ('size_m', PointField.FLOAT32, 1), ('level', PointField.INT32, 1),
            ('height_valid', PointField.UINT8, 1), ('descriptor', PointField.FLOAT32, d)]
    names, formats, offsets, fields = [], [], [], []
    off = 0
    for name, dt, count in spec:
        size = np.dtype(_PF[dt]).itemsize
        off = (off + size - 1) // size * size   # natural alignment
        names.append(name)
        formats.append((_PF[dt], (count,)) if count > 1 else _PF[dt])
        offsets.append(off)
        fields.append(PointField(name=name, offset=off, datatype=dt, count=count))
        off += size * count
    off = (off + 3) // 4 * 4
    return np.dtype({'names': names, 'formats': formats, 'offsets': offsets, 'itemsize': off}), fields


def gallery_to_cloud(gallery: Gallery, stamp, frame_id: str = 'map') -> PointCloud2:
    n = len(gallery)
    d = int(gallery.descriptors.shape[1]) if gallery.descriptors.ndim == 2 else 0
    dtype, fields = _cloud_dtype(max(d, 1))
    arr = np.zeros(n, dtype=dtype)
    h = np.asarray(gallery.heights, dtype=np.float64)
    ok = np.isfinite(h)
    arr['x'] = gallery.centres[:, 0]
    arr['y'] = gallery.centres[:, 1]
    arr['z'] = np.where(ok, h, 0.0)
    arr['size_m'] = gallery.sizes_m if n else np.zeros(0)
    arr['level'] = gallery.level_of
    arr['height_valid'] = ok
    if n and d:
        arr['descriptor'] = gallery.descriptors.reshape(n, -1) if d > 1 else gallery.descriptors[:, 0]
    msg = PointCloud2()
    msg.header = make_header(stamp, frame_id)
    msg.height, msg.width = 1, n
    msg.fields = fields
    msg.is_bigendian = sys.byteorder == 'big'
    msg.point_step = dtype.itemsize
    msg.row_step = dtype.itemsize * n
    msg.is_dense = True
    msg.data = arr.tobytes()
    return msg


def _parse_cloud(msg: PointCloud2) -> np.ndarray:
    """A structured array from any PointCloud2 field layout (names, offsets and counts as sent)."""
    endian = '>' if msg.is_bigendian else '<'
    names, formats, offsets = [], [], []
    for f in msg.fields:
        if f.datatype not in _PF:
            raise ValueError(f"gallery cloud field {f.name!r} has unknown datatype {f.datatype}")
        base = endian + _PF[f.datatype]
        names.append(f.name)
        formats.append((base, (int(f.count),)) if f.count > 1 else base)
        offsets.append(int(f.offset))
    n = int(msg.width) * int(msg.height)
    if int(msg.point_step) * n > len(msg.data):
        raise ValueError(f"gallery cloud has {len(msg.data)} bytes, expected point_step*points = "
                         f"{int(msg.point_step) * n}")
    dtype = np.dtype({'names': names, 'formats': formats, 'offsets': offsets, 'itemsize': int(msg.point_step)})
    raw = bytes(msg.data) if not isinstance(msg.data, (bytes, bytearray)) else msg.data
    return np.frombuffer(raw, dtype=dtype, count=n)


def gallery_manifest(gallery: Gallery, refmap, cache_path=None, frame_id: str = 'map') -> dict:
    """gallery.manifest() plus what a consumer needs to check it against its own map and models."""
    m = gallery.manifest()
    m.update({
        'format': MANIFEST_FORMAT,
        'frame_id': frame_id,
        'map_hash': gallery.key.map_hash,
        'descriptor_id': gallery.key.descriptor_id,
        'extractor_id': gallery.key.extractor_id,
        'tiling': gallery.key.tiling,
        'map': {'name': refmap.name, 'mode': refmap.mode, 'bounds': list(refmap.bounds),
                'path': str(getattr(refmap, 'ortho_path', '') or '')},
        'anchor': refmap.anchor.to_dict() if refmap.anchor is not None else None,
        'cache_path': str(cache_path) if cache_path else '',
        'has_features': gallery.has_features,
        'vlad_centroids': None if gallery.vlad_centroids is None
        else np.asarray(gallery.vlad_centroids, np.float32).tolist(),
    })
    return m


def parse_manifest(text: str) -> dict:
    try:
        m = json.loads(text)
    except json.JSONDecodeError as e:
        raise ValueError(f"gallery manifest is not JSON: {e}") from None
    if not isinstance(m, dict) or m.get('format') != MANIFEST_FORMAT:
        raise ValueError(f"gallery manifest format is {m.get('format') if isinstance(m, dict) else None!r}, "
                         f"expected {MANIFEST_FORMAT!r}")
    for k in ('key', 'tiles', 'descriptor_dim', 'levels'):
        if k not in m:
            raise ValueError(f"gallery manifest has no {k!r}")
    return m


def manifest_mismatches(manifest: dict, map_hash: str, descriptor_id: str) -> list[str]:
    """What differs between the published gallery and this node's own map and descriptor."""
    out = []
    if manifest.get('map_hash') != map_hash:
        out.append(f"map content hash {str(manifest.get('map_hash'))[:12]}... (gallery) != {map_hash[:12]}... (own map)")
    if manifest.get('descriptor_id') != descriptor_id:
        out.append(f"descriptor {manifest.get('descriptor_id')!r} (gallery) != {descriptor_id!r} (own model)")
    return out


def cloud_to_gallery(msg: PointCloud2, manifest: dict) -> Gallery:
    """Rebuild a core Gallery (no local features) from the cloud and its manifest."""
    arr = _parse_cloud(msg)
    need = ('x', 'y', 'z', 'level', 'descriptor')
    missing = [k for k in need if k not in arr.dtype.names]
    if missing:
        raise ValueError(f"gallery cloud lacks fields {missing}")
    n = len(arr)
    if n != int(manifest['tiles']):
        raise ValueError(f"gallery cloud has {n} points but the manifest says {manifest['tiles']} tiles")
    desc = np.asarray(arr['descriptor'], dtype=np.float32).reshape(n, -1)
    if desc.shape[1] != int(manifest['descriptor_dim']):
        raise ValueError(f"gallery cloud descriptors have {desc.shape[1]} dims, the manifest says "
                         f"{manifest['descriptor_dim']}")
    if not np.all(np.isfinite(desc)):
        raise ValueError("gallery cloud descriptors are not finite")
    levels = [TileLevel(index=int(lv['index']), size_m=float(lv['size_m']), tile_px=int(lv['tile_px']),
                        stride_m=float(lv['stride_m'])) for lv in manifest['levels']]
    level_of = np.asarray(arr['level'], dtype=np.int64)
    if n and (level_of.min() < 0 or level_of.max() >= len(levels)):
        raise ValueError(f"gallery cloud levels span {level_of.min()}..{level_of.max()} but the manifest "
                         f"has {len(levels)} levels")
    z = np.asarray(arr['z'], dtype=np.float64)
    if 'height_valid' in arr.dtype.names:
        z = np.where(arr['height_valid'] > 0, z, np.nan)
    key = GalleryKey(**manifest['key'])
    vc = manifest.get('vlad_centroids')
    return Gallery(levels=levels, centres=np.stack([arr['x'], arr['y']], axis=1).astype(np.float64),
                   heights=z, level_of=level_of, descriptors=np.ascontiguousarray(desc), key=key,
                   vlad_centroids=None if vc is None else np.asarray(vc, dtype=np.float32))
