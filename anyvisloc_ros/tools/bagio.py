"""Reading bags back: the replayer's bags, or any rosbag2 bag with the same topics.

Two independent readers, so that a bag's validity never rests on the library that wrote it:

* :func:`read_bag` -- ``rosbags`` (rosbag2 folders with ``metadata.yaml``, MCAP or SQLite);
* :func:`read_bag_mcap` -- the ``mcap`` library with the ``mcap_ros2`` CDR decoder, which decodes
  from the ``ros2msg`` schemas embedded in the file (what Foxglove does).

Both yield :class:`BagMessage` in log-time order.  The decoded message objects differ (rosbags:
dataclasses with numpy arrays; mcap_ros2: objects with lists and bytes); the converters below take
either.  :func:`iter_frames` groups the replayer's per-sample messages (one shared header stamp)
into :class:`BagFrame`.
"""
from __future__ import annotations

import json
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from anyvisloc_ros import interfaces as itf
from anyvisloc_ros.core.camera import Camera, Pose, quat_xyzw_to_R

TOPIC_REPLAY_INFO = '/anyvisloc/replay_info'


class BagReadError(ValueError):
    """A bag or one of its messages is unusable.  The message names the bag, topic or field."""


@dataclass(frozen=True)
class BagMessage:
    topic: str
    stamp_ns: int          # the bag's log (receive) time; the replayer sets it to the header stamp
    msg: Any
    msgtype: str           # e.g. 'sensor_msgs/msg/Imu'


# ---------------------------------------------------------------------------------------------
# readers
# ---------------------------------------------------------------------------------------------

def _topic_set(topics: Iterable[str] | str | None) -> set[str] | None:
    if topics is None:
        return None
    return {topics} if isinstance(topics, str) else set(topics)


def _bag_folder(path) -> Path:
    p = Path(path)
    if p.is_file() and p.name == 'metadata.yaml':
        p = p.parent
    if not p.is_dir() or not (p / 'metadata.yaml').is_file():
        raise BagReadError(f"{p}: not a rosbag2 folder (no metadata.yaml)")
    return p


def _typestore_for(connections):
    """The Jazzy typestore, plus any type the bag defines that it lacks (from the bag's msgdefs)."""
    from rosbags.typesys import Stores, get_types_from_idl, get_types_from_msg, get_typestore
    ts = get_typestore(Stores.ROS2_JAZZY)
    extra = {}
    for c in connections:
        if c.msgtype in ts.types or c.msgdef is None or not c.msgdef.data:
            continue
        data = c.msgdef.data
        extra.update(get_types_from_idl(data) if data.startswith('=' * 80 + '\nIDL: ')
                     else get_types_from_msg(data, c.msgtype))
    if extra:
        ts.register(extra)
    return ts


def read_bag(path, topics: Iterable[str] | str | None = None) -> Iterator[BagMessage]:
    """Messages of a rosbag2 folder, decoded with ``rosbags``, in log-time order."""
    from rosbags.rosbag2 import Reader
    from rosbags.rosbag2.errors import ReaderError

    folder = _bag_folder(path)
    wanted = _topic_set(topics)
    try:
        with Reader(folder) as reader:
            conns = [c for c in reader.connections if wanted is None or c.topic in wanted]
            ts = _typestore_for(conns)
            for conn, stamp, raw in reader.messages(connections=conns):
                yield BagMessage(conn.topic, int(stamp), ts.deserialize_cdr(raw, conn.msgtype), conn.msgtype)
    except ReaderError as e:
        raise BagReadError(f"{folder}: {e}") from None


def mcap_files(path) -> list[Path]:
    """The ``.mcap`` file(s) of a bag folder, in the order metadata.yaml lists them (or the file)."""
    import yaml
    p = Path(path)
    if p.is_file() and p.suffix == '.mcap':
        return [p]
    folder = _bag_folder(p)
    meta = yaml.safe_load((folder / 'metadata.yaml').read_text())
    info = (meta or {}).get('rosbag2_bagfile_information', {})
    files = [folder / f for f in info.get('relative_file_paths', [])]
    files = [f for f in files if f.suffix == '.mcap']
    if not files:
        raise BagReadError(f"{folder}: metadata.yaml lists no .mcap file (storage "
                           f"{info.get('storage_identifier')!r})")
    return files


def read_bag_mcap(path, topics: Iterable[str] | str | None = None) -> Iterator[BagMessage]:
    """Messages of a bag folder (or one ``.mcap`` file), decoded by ``mcap_ros2`` from the
    schemas embedded in the file, in log-time order."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    wanted = _topic_set(topics)
    for f in mcap_files(path):
        with open(f, 'rb') as fh:
            reader = make_reader(fh, decoder_factories=[DecoderFactory()])
            for schema, channel, message, msg in reader.iter_decoded_messages(
                    topics=None if wanted is None else sorted(wanted), log_time_order=True):
                yield BagMessage(channel.topic, int(message.log_time), msg, schema.name if schema else '')


def bag_topics(path) -> dict[str, tuple[str, int]]:
    """topic -> (message type, message count), from metadata.yaml."""
    import yaml
    folder = _bag_folder(path)
    meta = yaml.safe_load((folder / 'metadata.yaml').read_text())['rosbag2_bagfile_information']
    return {t['topic_metadata']['name']: (t['topic_metadata']['type'], int(t['message_count']))
            for t in meta['topics_with_message_count']}


def bag_custom_data(path) -> dict[str, str]:
    import yaml
    folder = _bag_folder(path)
    meta = yaml.safe_load((folder / 'metadata.yaml').read_text())['rosbag2_bagfile_information']
    return dict(meta.get('custom_data') or {})


def read_replay_info(path) -> dict:
    """The JSON of the replayer's ``/anyvisloc/replay_info`` topic (the last one, if several)."""
    info = None
    for m in read_bag(path, TOPIC_REPLAY_INFO):
        info = m.msg.data
    if info is None:
        raise BagReadError(f"{path}: no {TOPIC_REPLAY_INFO} message (not made by anyvisloc replay?)")
    return json.loads(info)


# ---------------------------------------------------------------------------------------------
# converters (decoded message -> numpy / core types); they accept either reader's objects
# ---------------------------------------------------------------------------------------------

def _vec(v, n: int | None = None, what: str = 'field') -> np.ndarray:
    a = np.asarray(list(v) if not isinstance(v, np.ndarray) else v, dtype=np.float64).ravel()
    if n is not None and a.size != n:
        raise BagReadError(f"{what}: expected {n} values, got {a.size}")
    return a


def _bytes(v) -> np.ndarray:
    if isinstance(v, (bytes, bytearray, memoryview)):
        return np.frombuffer(v, dtype=np.uint8)
    return np.asarray(v, dtype=np.uint8).ravel()


def header_stamp_ns(msg) -> int:
    s = msg.header.stamp
    return int(s.sec) * 10**9 + int(s.nanosec)


def compressed_to_rgb(msg) -> np.ndarray:
    """sensor_msgs/CompressedImage (jpeg, png, ...) -> RGB uint8 (H, W, 3)."""
    bgr = cv2.imdecode(_bytes(msg.data), cv2.IMREAD_COLOR)
    if bgr is None:
        raise BagReadError(f"CompressedImage (format {msg.format!r}): OpenCV cannot decode the data")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def raw_to_rgb(msg) -> np.ndarray:
    """sensor_msgs/Image (rgb8, bgr8, mono8) -> RGB uint8 (H, W, 3)."""
    enc = str(msg.encoding).lower()
    channels = {'rgb8': 3, 'bgr8': 3, 'mono8': 1}.get(enc)
    if channels is None:
        raise BagReadError(f"Image encoding {msg.encoding!r} is not supported (rgb8, bgr8, mono8)")
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    data = _bytes(msg.data)
    if step < w * channels or data.size < step * h:
        raise BagReadError(f"Image {w}x{h} {enc}: step {step} / {data.size} bytes are too small")
    img = data[:step * h].reshape(h, step)[:, :w * channels].reshape(h, w, channels)
    if enc == 'bgr8':
        return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    if enc == 'mono8':
        return cv2.cvtColor(img[..., 0], cv2.COLOR_GRAY2RGB)
    return np.ascontiguousarray(img)


def image_to_rgb(msg) -> np.ndarray:
    """Either image message -> RGB uint8."""
    return compressed_to_rgb(msg) if hasattr(msg, 'format') else raw_to_rgb(msg)


def camera_info_to_camera(msg) -> Camera:
    """sensor_msgs/CameraInfo (plumb_bob or rational_polynomial) -> :class:`Camera`."""
    model = str(msg.distortion_model)
    d = _vec(msg.d, what='CameraInfo.d')
    if model not in ('plumb_bob', 'rational_polynomial', ''):
        raise BagReadError(f"CameraInfo distortion_model {model!r} is not supported "
                           "(plumb_bob, rational_polynomial)")
    if d.size == 0:
        d = np.zeros(5)
    try:
        return Camera(K=_vec(msg.k, 9, 'CameraInfo.k').reshape(3, 3), width=int(msg.width),
                      height=int(msg.height), dist=d)
    except ValueError as e:
        raise BagReadError(f"CameraInfo: {e}") from None


def quaternion_to_R(q) -> np.ndarray:
    try:
        return quat_xyzw_to_R([q.x, q.y, q.z, q.w])
    except ValueError as e:
        raise BagReadError(f"orientation: {e}") from None


def imu_to_R(msg) -> np.ndarray:
    """sensor_msgs/Imu -> the orientation (base_link in true-north ENU) as a rotation matrix."""
    return quaternion_to_R(msg.orientation)


def imu_camera_R(msg, mount: np.ndarray | None = None, convergence_deg: float = 0.0) -> np.ndarray:
    """sensor_msgs/Imu -> camera-to-map rotation (see :func:`interfaces.imu_to_camera_R`)."""
    return itf.imu_to_camera_R(imu_to_R(msg), itf.default_mount() if mount is None else mount, convergence_deg)


def imu_orientation_cov(msg) -> np.ndarray:
    return _vec(msg.orientation_covariance, 9, 'Imu.orientation_covariance').reshape(3, 3)


@dataclass(frozen=True)
class LatLonAlt:
    lat: float
    lon: float
    alt: float             # above the WGS84 ellipsoid; NaN if unknown
    status: int


def navsatfix_to_lla(msg) -> LatLonAlt:
    return LatLonAlt(float(msg.latitude), float(msg.longitude), float(msg.altitude), int(msg.status.status))


def pose_stamped_to_pose(msg) -> Pose:
    """geometry_msgs/PoseStamped (or Pose) -> :class:`Pose` (``X_parent = R X + C``)."""
    p = msg.pose if hasattr(msg, 'pose') else msg
    C = [float(p.position.x), float(p.position.y), float(p.position.z)]
    return Pose(R=quaternion_to_R(p.orientation), C=C)


def altitude_value(msg) -> tuple[float, str]:
    """``/altitude`` -> (value, form): PointStamped gives (z, 'datum'), Range gives (range, 'agl')."""
    if hasattr(msg, 'range'):
        return float(msg.range), 'agl'
    if hasattr(msg, 'point'):
        return float(msg.point.z), 'datum'
    raise BagReadError(f"/altitude message {type(msg).__name__} is neither PointStamped nor Range")


# ---------------------------------------------------------------------------------------------
# frames: one sample's messages together
# ---------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class BagFrame:
    """One replayed sample.  Absent topics are None."""

    stamp_ns: int
    image: np.ndarray | None        # RGB uint8
    camera: Camera | None
    imu_R: np.ndarray | None        # base_link in true-north ENU
    imu_cov: np.ndarray | None      # 3x3 rad^2
    altitude: float | None
    altitude_form: str | None       # 'datum' or 'agl'
    gt_pose: Pose | None            # camera optical frame in map
    gt_fix: LatLonAlt | None


_FRAME_TOPICS = (itf.TOPIC_IMAGE_COMPRESSED, itf.TOPIC_IMAGE_RAW, itf.TOPIC_CAMERA_INFO, itf.TOPIC_IMU,
                 itf.TOPIC_ALTITUDE, itf.TOPIC_GT_POSE, itf.TOPIC_GT_FIX)


def _frame(stamp: int, msgs: dict[str, Any]) -> BagFrame:
    img = msgs.get(itf.TOPIC_IMAGE_COMPRESSED)
    img = msgs.get(itf.TOPIC_IMAGE_RAW) if img is None else img
    alt = msgs.get(itf.TOPIC_ALTITUDE)
    alt_v, alt_f = altitude_value(alt) if alt is not None else (None, None)
    imu = msgs.get(itf.TOPIC_IMU)
    cam = msgs.get(itf.TOPIC_CAMERA_INFO)
    pose = msgs.get(itf.TOPIC_GT_POSE)
    fix = msgs.get(itf.TOPIC_GT_FIX)
    return BagFrame(stamp_ns=stamp, image=None if img is None else image_to_rgb(img),
                    camera=None if cam is None else camera_info_to_camera(cam),
                    imu_R=None if imu is None else imu_to_R(imu),
                    imu_cov=None if imu is None else imu_orientation_cov(imu),
                    altitude=alt_v, altitude_form=alt_f,
                    gt_pose=None if pose is None else pose_stamped_to_pose(pose),
                    gt_fix=None if fix is None else navsatfix_to_lla(fix))


def iter_frames(path, reader: str = 'rosbags') -> Iterator[BagFrame]:
    """Group the per-sample topics by header stamp (the replayer gives all of a sample's messages
    one stamp) and yield one :class:`BagFrame` per stamp, in time order.  Streams: only the
    current stamp's messages are held."""
    read = {'rosbags': read_bag, 'mcap': read_bag_mcap}.get(reader)
    if read is None:
        raise ValueError(f"reader must be 'rosbags' or 'mcap', got {reader!r}")
    current: int | None = None
    msgs: dict[str, Any] = {}
    for m in read(path, _FRAME_TOPICS):
        stamp = header_stamp_ns(m.msg)
        if current is not None and stamp != current:
            if stamp < current:
                raise BagReadError(f"{path}: {m.topic} stamp {stamp} goes back in time (after {current}); "
                                   "frames cannot be grouped")
            yield _frame(current, msgs)
            msgs = {}
        current = stamp
        if m.topic in msgs:
            raise BagReadError(f"{path}: two {m.topic} messages with stamp {stamp}")
        msgs[m.topic] = m.msg
    if current is not None:
        yield _frame(current, msgs)
