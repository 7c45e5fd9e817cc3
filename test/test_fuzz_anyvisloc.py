"""Fuzzed AnyVisLoc readers: the reference JSON and the sample NPZ (issue 16, item 4).

Whatever the damage (truncation, flipped bits, a field of the wrong dtype or shape, NaN/inf, a
header that claims terabytes, an empty file), the reader either returns what the file holds or
raises :class:`AnyVisLocFormatError` whose message starts with the file and, for a field, names
it.  Nothing else escapes, nothing hangs, and a huge claim is refused before it is allocated.
"""
from __future__ import annotations

import copy
import io
import json
import struct
import zipfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from anyvisloc_ros.core.camera import Camera, Pose
from anyvisloc_ros.data.anyvisloc import (AnyVisLocFormatError, SceneReference, open_scene, read_reference,
                                          read_sample, sample_from_pose, write_sample)
from fuzz_helpers import (REFUSAL_MEMORY_BYTES, any_floats, json_paths, mutated, npy_header, odd_arrays,
                          peak_bytes)

W, H = 32, 24
KEYS = ('image', 'K', 'dist', 'image_size', 'original_size', 'uav_downsample', 'pose_c2w', 'pose_w2c', 'xyz',
        'euler_deg', 'sample_id', 'scene_id')
NUMERIC = ('K', 'dist', 'image_size', 'original_size', 'uav_downsample', 'pose_c2w', 'pose_w2c', 'xyz', 'euler_deg')


@pytest.fixture(scope='module')
def folder(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp('fuzz_anyvisloc')


@pytest.fixture(scope='module')
def good(folder):
    """A valid sample, its npz bytes and its arrays."""
    camera = Camera.from_fov(W, H, 60.0, dist=[0.01, -0.002, 0.0005, 0.0, 0.0])
    image = np.random.default_rng(0).integers(0, 256, (H, W, 3), dtype=np.uint8)
    pose = Pose.from_attitude([120.5, -340.25, 95.0], roll_deg=3.0, tilt_deg=25.0, yaw_deg=140.0)
    sample = sample_from_pose('L01_0007', 'L01', image, camera, pose, original_size=(96, 128), uav_downsample=4.0)
    path = write_sample(folder / 'L01_0007.npz', sample)
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files}
    return sample, path.read_bytes(), arrays


def _same_sample(a, b):
    assert np.array_equal(a.image, b.image)
    assert np.array_equal(a.camera.K, b.camera.K) and np.array_equal(a.camera.dist, b.camera.dist)
    np.testing.assert_allclose(a.pose.R, b.pose.R, atol=1e-12)
    np.testing.assert_allclose(a.pose.C, b.pose.C, atol=1e-9)
    assert (a.sample_id, a.scene_id, a.original_size, a.uav_downsample) == \
        (b.sample_id, b.scene_id, b.original_size, b.uav_downsample)


def _refusal(path: Path, **kw) -> AnyVisLocFormatError | None:
    """None if ``path`` reads; else the error, checked to name the file (and the field, if any)."""
    try:
        read_sample(path, **kw)
    except AnyVisLocFormatError as e:
        assert e.path == path
        assert str(e).startswith(f"{path} [{e.field}]: " if e.field else f"{path}: "), str(e)
        return e
    return None


def _savez(path: Path, arrays: dict) -> Path:
    with open(path, 'wb') as fh:
        np.savez(fh, **arrays)
    return path


# -- the sample NPZ ---------------------------------------------------------------------------

@pytest.mark.timeout(120)
@settings(max_examples=150)
@given(data=st.data())
def test_damaged_sample_bytes_read_back_exactly_or_are_refused(folder, good, data):
    sample, raw, _ = good
    bad = data.draw(mutated(raw))
    path = folder / 'L01_0100.npz'
    path.write_bytes(bad)
    err = _refusal(path)
    if err is None:       # the zip CRCs passed: the content is the original's
        _same_sample(read_sample(path), sample)


@pytest.mark.timeout(120)
@settings(max_examples=200)
@given(key=st.sampled_from(KEYS), value=odd_arrays())
def test_any_array_in_any_field_reads_or_names_a_field(folder, good, key, value):
    _, _, arrays = good
    path = _savez(folder / 'L01_0101.npz', {**arrays, key: value})
    err = _refusal(path)
    if err is not None:
        assert err.field in KEYS + ('image_relpath',), str(err)


@pytest.mark.timeout(60)
@settings(max_examples=120)
@given(key=st.sampled_from(NUMERIC), where=st.integers(0, 15), bad=st.sampled_from([np.nan, np.inf, -np.inf]))
def test_non_finite_numbers_are_refused_naming_their_field(folder, good, key, where, bad):
    _, _, arrays = good
    value = np.array(arrays[key], dtype=np.float64)
    value.flat[where % value.size] = bad
    err = _refusal(_savez(folder / 'L01_0102.npz', {**arrays, key: value}))
    assert err is not None and err.field == key, err
    assert 'finite' in str(err)


@pytest.mark.timeout(60)
@settings(max_examples=60)
@given(key=st.sampled_from(NUMERIC), extra=st.integers(1, 3), axis=st.integers(0, 2))
def test_wrong_shapes_are_refused_naming_their_field(folder, good, key, extra, axis):
    _, _, arrays = good
    value = np.atleast_1d(np.array(arrays[key], dtype=np.float64))
    shape = list(value.shape)
    shape[axis % len(shape)] += extra
    assume(not (key == 'dist' and np.prod(shape) in (8, 12, 14) and len(shape) == 1))   # other valid models
    err = _refusal(_savez(folder / 'L01_0103.npz', {**arrays, key: np.resize(value, shape)}))
    assert err is not None and err.field == key, err


def _npz_with_raw_entry(arrays: dict, key: str, entry: bytes) -> bytes:
    buf = io.BytesIO()
    np.savez(buf, **{k: v for k, v in arrays.items() if k != key})
    with zipfile.ZipFile(buf, 'a') as z:
        z.writestr(f"{key}.npy", entry)
    return buf.getvalue()


@pytest.mark.timeout(60)
@settings(max_examples=30)
@given(key=st.sampled_from(('image', 'K', 'pose_c2w', 'xyz')),
       shape=st.sampled_from([(10**6, 10**6), (2**40,), (10**5, 10**5, 3), (2**62 // 8,)]),
       dtype=st.sampled_from(['<f8', '|u1', '<U100000']))
def test_a_header_claiming_terabytes_is_refused_before_allocating(folder, good, key, shape, dtype):
    _, _, arrays = good
    path = folder / 'L01_0104.npz'
    path.write_bytes(_npz_with_raw_entry(arrays, key, npy_header(shape, dtype) + b'\0' * 64))
    with peak_bytes() as peak:
        err = _refusal(path)
    assert err is not None and err.field == key and 'header says shape' in str(err)
    assert peak.bytes < REFUSAL_MEMORY_BYTES


def test_a_zip_directory_claiming_gigabytes_is_refused_before_allocating(folder, good):
    _, raw, _ = good
    data = bytearray(raw)
    cd = data.index(b'PK\x01\x02')                                        # first central entry
    struct.pack_into('<I', data, cd + 24, 0xFFFFFFF0)                          # its uncompressed size
    path = folder / 'L01_0105.npz'
    path.write_bytes(bytes(data))
    with peak_bytes() as peak:
        err = _refusal(path)
    assert err is not None and err.field is not None and 'zip directory claims' in str(err)
    assert peak.bytes < REFUSAL_MEMORY_BYTES


@pytest.mark.parametrize('content', [b'', b'PK\x05\x06' + b'\0' * 18, b'\x93NUMPY\x01\x00'])
def test_empty_and_non_archive_files_are_refused(folder, content):
    path = folder / 'L01_0106.npz'
    path.write_bytes(content)
    err = _refusal(path)
    assert err is not None
    assert err.field == ('image' if content.startswith(b'PK') else None)   # an empty archive lacks keys


# -- the reference JSON -----------------------------------------------------------------------

json_values = st.recursive(
    st.none() | st.booleans() | st.integers(-10**6, 10**6) | any_floats | st.text(max_size=8),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=6), inner, max_size=4),
    max_leaves=12)


@pytest.fixture(scope='module')
def scene(folder):
    d = folder / 'scene'
    d.mkdir()
    (d / 'aerial_map.png').write_bytes(b'')   # read_reference checks existence only
    (d / 'aerial_dsm.npy').write_bytes(b'')
    body = {'scene_id': 1, 'modes': {'aerial': {
        'map_path': 'aerial_map.png', 'dsm_path': 'aerial_dsm.npy', 'map_resolution': [0.5, 0.5],
        'dsm_resolution': [1.0, 1.0], 'map_origin_local': [0.0, 0.0], 'dsm_origin_local': [0.25, 0.25]}},
        'geo': {'crs': 'EPSG:32633', 'origin_easting': 400000.0, 'origin_northing': 5000000.0}}
    return d, body




def _read_or_refuse(path: Path) -> SceneReference | None:
    try:
        return read_reference(path)
    except AnyVisLocFormatError as e:
        assert str(e).startswith(str(path)), str(e)
        return None


@pytest.mark.timeout(120)
@settings(max_examples=200)
@given(data=st.data())
def test_any_json_value_anywhere_in_the_reference_reads_or_is_refused(scene, data):
    d, body = scene
    where = data.draw(st.sampled_from(list(json_paths(body))[1:]))
    value = data.draw(json_values)
    doc = copy.deepcopy(body)
    node = doc
    for k in where[:-1]:
        node = node[k]
    node[where[-1]] = value
    path = d / 'L01_reference.json'
    path.write_text(json.dumps(doc))
    ref = _read_or_refuse(path)
    if ref is not None:
        for mode in ref.modes.values():
            assert all(np.isfinite(mode.map_resolution)) and min(mode.map_resolution) > 0
            assert all(np.isfinite(mode.dsm_resolution)) and min(mode.dsm_resolution) > 0
            assert all(np.isfinite(mode.map_origin_local + mode.dsm_origin_local))


@pytest.mark.timeout(120)
@settings(max_examples=150)
@given(data=st.data())
def test_damaged_reference_bytes_read_or_are_refused(scene, data):
    d, body = scene
    path = d / 'L01_reference.json'
    path.write_bytes(data.draw(mutated(json.dumps(body, indent=1).encode())))
    ref = _read_or_refuse(path)
    if ref is not None:
        assert set(ref.modes) <= {m for m in json.loads(path.read_bytes()).get('modes', {})}


@pytest.mark.parametrize('text', ['', '[' * 100_000, '{"modes": {"aerial": {"map_path": 5}}}', '1' * 5000,
                                  '{"modes": {"a": {"map_path": "aerial_map.png", "dsm_path": "aerial_dsm.npy", '
                                  '"map_resolution": "12", "dsm_resolution": 1}}}',
                                  '{"modes": {"a": {"map_path": "aerial_map.png", "dsm_path": "aerial_dsm.npy", '
                                  '"map_resolution": true, "dsm_resolution": 1}}}'])
def test_hostile_reference_texts_are_refused(scene, text):
    d, _ = scene
    path = d / 'L01_reference.json'
    path.write_text(text)
    assert _read_or_refuse(path) is None


def test_a_scene_of_damaged_samples_opens_and_names_each(folder, good):
    _, raw, _ = good
    d = folder / 'scene2'
    d.mkdir()
    (d / 'm.png').write_bytes(b'')
    (d / 'd.npy').write_bytes(b'')
    (d / 'L02_reference.json').write_text(json.dumps({'modes': {'aerial': {
        'map_path': 'm.png', 'dsm_path': 'd.npy', 'map_resolution': 1, 'dsm_resolution': 1}}}))
    (d / 'L02_0001.npz').write_bytes(raw[:100])
    (d / 'L02_0002.npz').write_bytes(raw)
    paths = open_scene(d).sample_paths
    assert [p.name for p in paths] == ['L02_0001.npz', 'L02_0002.npz']
    assert _refusal(paths[0]) is not None and _refusal(paths[1]) is None
