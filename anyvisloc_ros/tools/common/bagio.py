"""Reading bags back: the replayer's bags, or any rosbag2 bag with the same topics.

Two independent readers, so that a bag's validity never rests on the library that wrote it:

* :func:`read_bag` -- ``rosbags`` (rosbag2 folders with ``metadata.yaml``, MCAP or SQLite);
* :func:`read_bag_mcap` -- the ``mcap`` library with the ``mcap_ros2`` CDR decoder, which decodes
  from the ``ros2msg`` schemas embedded in the file (what Foxglove does).

Both yield :class:`BagMessage` in log-time order.  The decoded message objects differ (rosbags:
dataclasses with numpy arrays; mcap_ros2: objects with lists and bytes); the converters below take
either (they are the :mod:`anyvisloc_ros.codec` decoders the nodes use).  :func:`iter_frames` groups the replayer's per-sample messages (one shared header stamp)
into :class:`BagFrame`.
"""
from __future__ import annotations

import json
import struct
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from anyvisloc_ros import codec
from anyvisloc_ros import interfaces as itf
from anyvisloc_ros.core.camera import Camera, Pose
from anyvisloc_ros.errors import BagReadError
from anyvisloc_ros.interfaces import AltitudeRef

TOPIC_REPLAY_INFO = '/anyvisloc/replay_info'


# Every way a damaged bag fails inside rosbags, mcap, mcap_ros2, zstd/lz4 or a CDR decoder: the
# libraries raise their own types (ReaderError, McapError) and plain ones from deep inside.
_DECODE_ERRORS = (OSError, EOFError, ValueError, TypeError, KeyError, IndexError, AttributeError, AssertionError,
                  LookupError, struct.error, OverflowError, MemoryError, RecursionError, NotImplementedError,
                  RuntimeError)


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


def _problem(e: Exception) -> str:
    return f"{type(e).__name__}: {str(e)[:200]}"


def read_bag(path, topics: Iterable[str] | str | None = None) -> Iterator[BagMessage]:
    """Messages of a rosbag2 folder, decoded with ``rosbags``, in log-time order.  A damaged
    folder, file or message raises :class:`BagReadError` naming the bag (and the topic and log
    time of a message that does not decode)."""
    from rosbags.rosbag2 import Reader
    from rosbags.rosbag2.errors import ReaderError

    folder = _bag_folder(path)
    wanted = _topic_set(topics)
    try:
        with Reader(folder) as reader:
            conns = [c for c in reader.connections if wanted is None or c.topic in wanted]
            ts = _typestore_for(conns)
            for conn, stamp, raw in reader.messages(connections=conns):
                try:
                    msg = ts.deserialize_cdr(raw, conn.msgtype)
                except _DECODE_ERRORS as e:
                    raise BagReadError(f"{folder}: {conn.topic} message at log time {stamp} ({conn.msgtype}) "
                                       f"does not decode: {_problem(e)}") from None
                yield BagMessage(conn.topic, int(stamp), msg, conn.msgtype)
    except BagReadError:
        raise
    except (ReaderError, *_DECODE_ERRORS) as e:
        raise BagReadError(f"{folder}: cannot read the bag: {_problem(e)}") from None


def _metadata(folder: Path) -> dict:
    import yaml
    try:
        meta = yaml.safe_load((folder / 'metadata.yaml').read_text())
        info = meta['rosbag2_bagfile_information']
    except (OSError, UnicodeDecodeError, yaml.YAMLError, KeyError, TypeError) as e:
        raise BagReadError(f"{folder / 'metadata.yaml'}: not a rosbag2 metadata file: {_problem(e)}") from None
    if not isinstance(info, dict):
        raise BagReadError(f"{folder / 'metadata.yaml'}: rosbag2_bagfile_information is not a mapping")
    return info


def mcap_files(path) -> list[Path]:
    """The ``.mcap`` file(s) of a bag folder, in the order metadata.yaml lists them (or the file)."""
    p = Path(path)
    if p.is_file() and p.suffix == '.mcap':
        return [p]
    folder = _bag_folder(p)
    info = _metadata(folder)
    names = info.get('relative_file_paths') or []
    files = [folder / f for f in names if isinstance(f, str)] if isinstance(names, list) else []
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

    from mcap.exceptions import McapError

    wanted = _topic_set(topics)
    for f in mcap_files(path):
        try:
            with open(f, 'rb') as fh:
                reader = make_reader(fh, decoder_factories=[DecoderFactory()])
                for schema, channel, message, msg in reader.iter_decoded_messages(
                        topics=None if wanted is None else sorted(wanted), log_time_order=True):
                    yield BagMessage(channel.topic, int(message.log_time), msg, schema.name if schema else '')
        except (McapError, *_DECODE_ERRORS) as e:
            raise BagReadError(f"{f}: cannot read the MCAP file: {_problem(e)}") from None


def bag_topics(path) -> dict[str, tuple[str, int]]:
    """topic -> (message type, message count), from metadata.yaml."""
    folder = _bag_folder(path)
    meta = _metadata(folder)
    try:
        return {str(t['topic_metadata']['name']): (str(t['topic_metadata']['type']), int(t['message_count']))
                for t in meta['topics_with_message_count']}
    except (KeyError, TypeError, ValueError, OverflowError) as e:
        raise BagReadError(f"{folder / 'metadata.yaml'}: topics_with_message_count: {_problem(e)}") from None


def bag_custom_data(path) -> dict[str, str]:
    folder = _bag_folder(path)
    data = _metadata(folder).get('custom_data') or {}
    if not isinstance(data, dict):
        raise BagReadError(f"{folder / 'metadata.yaml'}: custom_data is not a mapping")
    return {str(k): str(v) for k, v in data.items()}


def read_replay_info(path) -> dict:
    """The JSON of the replayer's ``/anyvisloc/replay_info`` topic (the last one, if several)."""
    info = None
    for m in read_bag(path, TOPIC_REPLAY_INFO):
        info = m.msg.data
    if info is None:
        raise BagReadError(f"{path}: no {TOPIC_REPLAY_INFO} message (not made by anyvisloc replay?)")
    try:
        out = json.loads(info)
    except (ValueError, TypeError, RecursionError) as e:
        raise BagReadError(f"{path}: {TOPIC_REPLAY_INFO} is not JSON: {_problem(e)}") from None
    if not isinstance(out, dict):
        raise BagReadError(f"{path}: {TOPIC_REPLAY_INFO} is not a JSON object")
    return out


# ---------------------------------------------------------------------------------------------
# converters: the codec's decoders, with a codec InputError named as a bag error
# ---------------------------------------------------------------------------------------------

header_stamp_ns = codec.header_stamp_ns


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
    try:
        return Pose(R=codec.quaternion_to_R(p.orientation), C=C)
    except (codec.InputError, ValueError) as e:   # ValueError: a non-finite position
        raise BagReadError(str(e)) from None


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
    altitude_form: AltitudeRef | None
    gt_pose: Pose | None            # camera optical frame in map
    gt_fix: LatLonAlt | None


_FRAME_TOPICS = (itf.TOPIC_IMAGE_COMPRESSED, itf.TOPIC_IMAGE_RAW, itf.TOPIC_CAMERA_INFO, itf.TOPIC_IMU,
                 itf.TOPIC_ALTITUDE, itf.TOPIC_GT_POSE, itf.TOPIC_GT_FIX)


def _frame(path, stamp: int, msgs: dict[str, Any]) -> BagFrame:
    def decode(topic: str, fn):
        msg = msgs.get(topic)
        if msg is None:
            return None
        try:
            return fn(msg)
        except (codec.InputError, BagReadError) as e:
            raise BagReadError(f"{path}: {topic} at stamp {stamp}: {e}") from None
        except (AttributeError, TypeError, ValueError, OverflowError) as e:   # another type on this topic
            raise BagReadError(f"{path}: {topic} at stamp {stamp}: not the expected message "
                               f"({_problem(e)})") from None

    img_topic = itf.TOPIC_IMAGE_COMPRESSED if itf.TOPIC_IMAGE_COMPRESSED in msgs else itf.TOPIC_IMAGE_RAW
    alt = decode(itf.TOPIC_ALTITUDE, codec.altitude_value)
    return BagFrame(stamp_ns=stamp, image=decode(img_topic, codec.decode_image),
                    camera=decode(itf.TOPIC_CAMERA_INFO, codec.camera_from_info),
                    imu_R=decode(itf.TOPIC_IMU, codec.imu_rotation),
                    imu_cov=decode(itf.TOPIC_IMU, codec.imu_orientation_cov),
                    altitude=None if alt is None else alt[0], altitude_form=None if alt is None else alt[1],
                    gt_pose=decode(itf.TOPIC_GT_POSE, pose_stamped_to_pose),
                    gt_fix=decode(itf.TOPIC_GT_FIX, navsatfix_to_lla))


def iter_frames(path, reader: str = 'rosbags') -> Iterator[BagFrame]:
    """Group the per-sample topics by header stamp (the replayer gives all of a sample's messages
    one stamp) and yield one :class:`BagFrame` per stamp, in time order.  Streams: only the
    current stamp's messages are held.  A damaged bag, a message that does not decode or is not
    the topic's type, stamps that go back in time or repeat a topic raise :class:`BagReadError`
    naming the bag, the topic and the stamp."""
    read = {'rosbags': read_bag, 'mcap': read_bag_mcap}.get(reader)
    if read is None:
        raise ValueError(f"reader must be 'rosbags' or 'mcap', got {reader!r}")
    current: int | None = None
    msgs: dict[str, Any] = {}
    for m in read(path, _FRAME_TOPICS):
        try:
            stamp = header_stamp_ns(m.msg)
        except (AttributeError, TypeError, ValueError, OverflowError) as e:
            raise BagReadError(f"{path}: {m.topic} ({m.msgtype}) has no usable header stamp: {_problem(e)}") from None
        if current is not None and stamp != current:
            if stamp < current:
                raise BagReadError(f"{path}: {m.topic} stamp {stamp} goes back in time (after {current}); "
                                   "frames cannot be grouped")
            yield _frame(path, current, msgs)
            msgs = {}
        current = stamp
        if m.topic in msgs:
            raise BagReadError(f"{path}: two {m.topic} messages with stamp {stamp}")
        msgs[m.topic] = m.msg
    if current is not None:
        yield _frame(path, current, msgs)
