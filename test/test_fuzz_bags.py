"""Fuzzed bag reader (issue 16, item 4): the committed demo bag, damaged.

Through both readers (``rosbags`` and ``mcap`` + ``mcap_ros2``), a damaged MCAP file or
metadata.yaml either reads as frames whose every field is usable, or raises
:class:`BagReadError` naming the bag; nothing from inside the libraries escapes.
"""
from __future__ import annotations

import math
import shutil
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

from anyvisloc_ros import interfaces as itf
from anyvisloc_ros.errors import BagReadError
from anyvisloc_ros.tools.common import bagio
from fuzz_helpers import mutated

DEMO = Path(__file__).resolve().parents[1] / 'bags' / 'demo_town'
MCAP = 'demo_town.mcap'


@pytest.fixture(scope='module')
def bag(tmp_path_factory):
    d = tmp_path_factory.mktemp('fuzz_bag') / 'demo_town'
    shutil.copytree(DEMO, d)
    return d, (d / MCAP).read_bytes(), (d / 'metadata.yaml').read_bytes()


def _check_frame(f: bagio.BagFrame):
    if f.image is not None:
        assert f.image.dtype == np.uint8 and f.image.ndim == 3 and f.image.shape[2] == 3
    if f.camera is not None:
        assert np.all(np.isfinite(f.camera.K)) and f.camera.width > 0
    if f.imu_R is not None:
        np.testing.assert_allclose(f.imu_R @ f.imu_R.T, np.eye(3), atol=1e-6)
    assert f.imu_cov is None or np.all(np.isfinite(f.imu_cov))
    assert f.altitude is None or math.isfinite(f.altitude)


def _read_or_refuse(d: Path, reader: str) -> list | None:
    try:
        frames = list(bagio.iter_frames(d, reader))
    except BagReadError as e:
        assert str(d) in str(e), str(e)
        return None
    for f in frames:
        _check_frame(f)
    return frames


def test_the_demo_bag_reads_through_both_readers(bag):
    d, _, _ = bag
    a, b = _read_or_refuse(d, 'rosbags'), _read_or_refuse(d, 'mcap')
    assert a is not None and b is not None and len(a) == len(b) == 12
    assert all(f.image is not None and f.camera is not None for f in a)


@pytest.mark.timeout(300)
@settings(max_examples=40)
@given(data=st.data(), reader=st.sampled_from(['rosbags', 'mcap']))
def test_damaged_mcap_bytes_read_as_usable_frames_or_are_refused(bag, data, reader):
    d, raw, _ = bag
    try:
        (d / MCAP).write_bytes(data.draw(mutated(raw)))
        frames = _read_or_refuse(d, reader)
        assert frames is None or len(frames) <= 12
    finally:
        (d / MCAP).write_bytes(raw)


@pytest.mark.timeout(120)
@settings(max_examples=80)
@given(data=st.data())
def test_damaged_metadata_reads_or_is_refused(bag, data):
    d, _, meta = bag
    try:
        (d / 'metadata.yaml').write_bytes(data.draw(mutated(meta)))
        for fn in (bagio.bag_topics, bagio.bag_custom_data, bagio.mcap_files, lambda p: next(bagio.read_bag(p))):
            try:
                fn(d)
            except BagReadError as e:
                assert str(d) in str(e), str(e)
            except StopIteration:
                pass
    finally:
        (d / 'metadata.yaml').write_bytes(meta)


@pytest.mark.parametrize('content', [b'', b'rosbag2_bagfile_information: 5', b'[unbalanced', b'\xff\xfe'])
def test_hostile_metadata_is_refused(bag, content):
    d, _, meta = bag
    try:
        (d / 'metadata.yaml').write_bytes(content)
        for fn in (bagio.bag_topics, bagio.bag_custom_data, bagio.mcap_files):
            with pytest.raises(BagReadError, match='metadata.yaml'):
                fn(d)
    finally:
        (d / 'metadata.yaml').write_bytes(meta)


@pytest.mark.parametrize('reader', ['rosbags', 'mcap'])
def test_a_frame_topic_of_another_type_is_refused_naming_it(tmp_path, reader):
    ts = get_typestore(Stores.ROS2_JAZZY)
    String = ts.types['std_msgs/msg/String']
    out = tmp_path / 'wrong_type'
    with Writer(out, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        conn = w.add_connection(itf.TOPIC_IMU, String.__msgtype__, typestore=ts)
        w.write(conn, 1_000, ts.serialize_cdr(String(data='not an imu'), String.__msgtype__))
    with pytest.raises(BagReadError, match=itf.TOPIC_IMU):
        list(bagio.iter_frames(out, reader))
