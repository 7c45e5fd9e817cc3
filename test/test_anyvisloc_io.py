"""AnyVisLoc sample NPZ and scene-folder I/O: round trips, the accepted pose forms, and refusals.

Every bad file is built from a real written sample (truncated bytes, a dropped key, ...), and every
refusal must name the field, so that a user can tell which part of which file is wrong.

Over 400 lines on purpose: one reader, one file; the length is the list of refusals.
"""
from __future__ import annotations

import pickle
import zipfile
from pathlib import Path

import cv2
import numpy as np
import pytest

from anyvisloc_ros.core.camera import FLIP_Y, Camera, Pose, angle_between_rotations_deg
from anyvisloc_ros.data.anyvisloc import (AnyVisLocFormatError, MapMode, PoseForm, Sample,
                                          find_scenes, iter_samples, open_scene, read_sample,
                                          sample_from_pose, write_reference, write_sample)

SHARED = Path(__file__).resolve().parents[2] / 'shared'
W, H = 64, 48


@pytest.fixture
def camera() -> Camera:
    return Camera.from_fov(W, H, 60.0, dist=[0.01, -0.002, 0.0005, 0.0, 0.0])


@pytest.fixture
def image() -> np.ndarray:
    return np.random.default_rng(0).integers(0, 256, (H, W, 3), dtype=np.uint8)


@pytest.fixture
def pose() -> Pose:
    # South of the map's top edge (y_map < 0), oblique, heading south-east, a little roll.
    return Pose.from_attitude([120.5, -340.25, 95.0], roll_deg=3.0, tilt_deg=25.0, yaw_deg=140.0)


@pytest.fixture
def sample(image, camera, pose) -> Sample:
    return sample_from_pose('L01_0007', 'L01', image, camera, pose, original_size=(192, 256),
                            uav_downsample=4.0)


@pytest.fixture
def npz(tmp_path, sample) -> Path:
    return write_sample(tmp_path / 'L01_0007.npz', sample)


def _arrays(path: Path) -> dict[str, np.ndarray]:
    with np.load(path, allow_pickle=False) as d:
        return {k: d[k] for k in d.files}


def _rewrite(src: Path, dst: Path, **changes) -> Path:
    """Copy an npz with some keys replaced (a value of None drops the key)."""
    data = _arrays(src)
    for k, v in changes.items():
        if v is None:
            data.pop(k, None)
        else:
            data[k] = v
    with open(dst, 'wb') as fh:
        np.savez(fh, **data)
    return dst


def _c2w_w2c(R: np.ndarray, C: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    c2w, w2c = np.eye(4), np.eye(4)
    c2w[:3, :3], c2w[:3, 3] = R, C
    Rinv = np.linalg.inv(R)
    w2c[:3, :3], w2c[:3, 3] = Rinv, -Rinv @ C
    return c2w, w2c


def _assert_refused(path: Path, field: str | None, *, contains: str = '', **read_kw) -> AnyVisLocFormatError:
    with pytest.raises(AnyVisLocFormatError) as info:
        read_sample(path, **read_kw)
    err = info.value
    assert err.field == field, str(err)
    assert str(err).startswith(f"{path} [{field}]: " if field is not None else f"{path}: "), str(err)
    assert contains in str(err)
    return err


# --- the happy paths -----------------------------------------------------------------------------

def test_sample_from_pose_derives_local_fields(sample, pose):
    assert np.array_equal(sample.xyz_local, [120.5, 340.25, 95.0])  # y_local = -y_map
    np.testing.assert_allclose(sample.euler_deg, [3.0, 25.0, 140.0], atol=1e-9)
    assert sample.tilt_deg == pytest.approx(25.0)
    assert sample.pitch_deg == pytest.approx(65.0)  # from the horizontal, as the paper quotes it
    assert sample.yaw_deg == pytest.approx(140.0)
    assert sample.altitude == 95.0
    assert sample.original_size == (192, 256)
    assert sample.scene_id == 'L01'


def test_sample_rejects_image_of_wrong_size(camera, pose):
    with pytest.raises(ValueError, match='camera'):
        sample_from_pose('L01_0001', 1, np.zeros((H + 1, W, 3), np.uint8), camera, pose)


def test_round_trip_embedded_image_is_exact(npz, sample):
    got = read_sample(npz)
    assert got.sample_id == 'L01_0007' and got.scene_id == 'L01'
    assert got.path == npz
    assert np.array_equal(got.image, sample.image) and got.image.dtype == np.uint8
    assert np.array_equal(got.camera.K, sample.camera.K)
    assert np.array_equal(got.camera.dist, sample.camera.dist)
    assert (got.camera.width, got.camera.height) == (W, H)
    assert np.array_equal(got.pose.R, sample.pose.R)
    assert np.array_equal(got.pose.C, sample.pose.C)
    assert np.array_equal(got.xyz_local, sample.xyz_local)
    assert np.array_equal(got.euler_deg, sample.euler_deg)
    assert got.original_size == (192, 256) and got.uav_downsample == 4.0
    assert got.pose_convention is PoseForm.LOCAL_MIRRORED


def test_writer_writes_form_1_consistently(npz, pose):
    d = _arrays(npz)
    R, C = d['pose_c2w'][:3, :3], d['pose_c2w'][:3, 3]
    assert np.linalg.det(R) == pytest.approx(1.0)
    assert np.array_equal(C, d['xyz'])
    np.testing.assert_allclose(R, FLIP_Y @ pose.R @ FLIP_Y, atol=0)
    np.testing.assert_allclose(d['pose_c2w'] @ d['pose_w2c'], np.eye(4), atol=1e-12)
    assert d['image_size'].tolist() == [H, W]
    assert 'image_relpath' not in d
    for k, v in d.items():
        assert v.dtype != object, k  # readable without pickle


def test_write_sample_into_a_folder_names_the_file(tmp_path, sample):
    out = write_sample(tmp_path, sample)
    assert out == tmp_path / 'L01_0007.npz'
    assert not list(tmp_path.glob('*.tmp'))  # the temporary file was renamed, not left behind


def test_external_image_round_trip(tmp_path, sample):
    out = write_sample(tmp_path / 'L01_0007.npz', sample, image_file='images/L01_0007.png')
    d = _arrays(out)
    assert d['image'].size == 0
    assert str(d['image_relpath']) == 'images/L01_0007.png'
    assert (tmp_path / 'images' / 'L01_0007.png').is_file()
    got = read_sample(out)
    assert np.array_equal(got.image, sample.image)  # PNG is lossless and RGB<->BGR is undone
    assert np.array_equal(got.pose.R, sample.pose.R)


def test_external_image_written_by_someone_else_is_converted_to_rgb(tmp_path, npz, image):
    cv2.imwrite(str(tmp_path / 'frame.png'), image[..., ::-1])  # on disk as OpenCV's BGR
    bad = _rewrite(npz, tmp_path / 'L01_0008.npz', image=np.zeros((0, 0, 3), np.uint8),
                   image_relpath=np.str_('frame.png'))
    assert np.array_equal(read_sample(bad).image, image)


def test_missing_external_image_is_refused(tmp_path, sample):
    out = write_sample(tmp_path / 'L01_0007.npz', sample, image_file='L01_0007.png')
    (tmp_path / 'L01_0007.png').unlink()
    _assert_refused(out, 'image_relpath', contains='not found')


def test_empty_image_without_relpath_is_refused(tmp_path, npz):
    bad = _rewrite(npz, tmp_path / 'L01_0009.npz', image=np.zeros((0, 0, 3), np.uint8))
    _assert_refused(bad, 'image_relpath')


def test_write_sample_refuses_image_path_outside_folder(tmp_path, sample):
    with pytest.raises(ValueError, match='relative'):
        write_sample(tmp_path / 'L01_0007.npz', sample, image_file='../escape.png')


# --- the three accepted pose forms ------------------------------------------------------------------

def _pose_in_form(form: PoseForm, pose: Pose) -> tuple[np.ndarray, np.ndarray]:
    if form is PoseForm.LOCAL_MIRRORED:
        return _c2w_w2c(FLIP_Y @ pose.R @ FLIP_Y, FLIP_Y @ pose.C)
    if form is PoseForm.LOCAL_REFLECTED:
        return _c2w_w2c(FLIP_Y @ pose.R, FLIP_Y @ pose.C)
    return _c2w_w2c(pose.R, pose.C)


@pytest.mark.parametrize('form', list(PoseForm))
def test_each_pose_form_reads_back_to_the_same_map_pose(tmp_path, npz, pose, form):
    c2w, w2c = _pose_in_form(form, pose)
    expected_det = -1.0 if form is PoseForm.LOCAL_REFLECTED else 1.0
    assert np.linalg.det(c2w[:3, :3]) == pytest.approx(expected_det)
    f = _rewrite(npz, tmp_path / 'L01_0001.npz', pose_c2w=c2w, pose_w2c=w2c)  # xyz stays local
    got = read_sample(f)
    assert got.pose_convention is form
    np.testing.assert_allclose(got.pose.R, pose.R, atol=1e-9)
    np.testing.assert_allclose(got.pose.C, pose.C, atol=1e-9)
    assert np.linalg.det(got.pose.R) == pytest.approx(1.0)


@pytest.mark.parametrize('form', [PoseForm.LOCAL_MIRRORED, PoseForm.MAP])
def test_forms_are_told_apart_on_the_top_edge(tmp_path, image, camera, form):
    # At y = 0 both proper forms put the centre on xyz, and looking east the y-flip keeps the
    # optical axis too: only the full attitude (the image turned 180 deg) tells them apart.
    pose = Pose.from_attitude([50.0, 0.0, 80.0], roll_deg=0.0, tilt_deg=30.0, yaw_deg=90.0)
    s = write_sample(tmp_path / 'L01_0002.npz', sample_from_pose('L01_0002', 'L01', image, camera, pose))
    c2w, w2c = _pose_in_form(form, pose)
    got = read_sample(_rewrite(s, tmp_path / 'L01_0003.npz', pose_c2w=c2w, pose_w2c=w2c))
    assert got.pose_convention is form
    assert angle_between_rotations_deg(got.pose.R, pose.R) < 1e-6


def test_float32_pose_is_accepted_and_made_orthonormal(tmp_path, npz, pose):
    d = _arrays(npz)
    f = _rewrite(npz, tmp_path / 'L01_0004.npz', pose_c2w=d['pose_c2w'].astype(np.float32),
                 pose_w2c=d['pose_w2c'].astype(np.float32), K=d['K'].astype(np.float32))
    got = read_sample(f)
    np.testing.assert_allclose(got.pose.R.T @ got.pose.R, np.eye(3), atol=1e-12)
    assert angle_between_rotations_deg(got.pose.R, pose.R) < 1e-3
    np.testing.assert_allclose(got.pose.C, pose.C, atol=1e-3)


# --- pose refusals ------------------------------------------------------------------------------------

@pytest.mark.parametrize('index, delta, what', [(2, 10.0, 'heading'), (1, 5.0, 'tilt')])
def test_euler_disagreeing_with_the_pose_is_refused(tmp_path, npz, index, delta, what):
    euler = _arrays(npz)['euler_deg'].copy()
    euler[index] += delta
    bad = _rewrite(npz, tmp_path / 'L01_0005.npz', euler_deg=euler)
    _assert_refused(bad, 'euler_deg', contains=what)
    assert read_sample(bad, check_pose=False).pose_convention is PoseForm.LOCAL_MIRRORED  # the opt-out works


def test_small_euler_error_within_tolerance_is_accepted(tmp_path, npz):
    euler = _arrays(npz)['euler_deg'] + [0.0, 1.0, -1.5]
    read_sample(_rewrite(npz, tmp_path / 'L01_0005.npz', euler_deg=euler))


def test_heading_is_not_checked_at_nadir(tmp_path, image, camera):
    pose = Pose.from_attitude([10.0, -20.0, 60.0], roll_deg=0.0, tilt_deg=1.0, yaw_deg=30.0)
    s = write_sample(tmp_path / 'L01_0006.npz', sample_from_pose('L01_0006', 1, image, camera, pose))
    euler = _arrays(s)['euler_deg'] + [0.0, 0.0, 90.0]
    got = read_sample(_rewrite(s, tmp_path / 'L01_0007.npz', euler_deg=euler))
    assert angle_between_rotations_deg(got.pose.R, pose.R) < 1e-9


def test_mirrored_rotation_with_map_centre_is_refused(tmp_path, npz, pose):
    # A form-1 rotation with a form-3 centre reads as form 3, whose optical axis then heads
    # 180 - 140 = 40 deg: the check catches the mix instead of silently mirroring the camera.
    c2w, w2c = _c2w_w2c(FLIP_Y @ pose.R @ FLIP_Y, pose.C)
    _assert_refused(_rewrite(npz, tmp_path / 'L01_0005.npz', pose_c2w=c2w, pose_w2c=w2c), 'euler_deg',
                    contains='heading')


def test_reflection_in_the_map_frame_is_refused(tmp_path, npz, pose):
    c2w, w2c = _c2w_w2c(FLIP_Y @ pose.R, pose.C)  # det -1 with the y-flipped centre: no accepted form
    _assert_refused(_rewrite(npz, tmp_path / 'L01_0005.npz', pose_c2w=c2w, pose_w2c=w2c), 'pose_c2w',
                    contains='matches neither')


def test_centre_far_from_xyz_is_refused(tmp_path, npz):
    xyz = _arrays(npz)['xyz'] + [0.0, 0.0, 3.0]
    _assert_refused(_rewrite(npz, tmp_path / 'L01_0005.npz', xyz=xyz), 'pose_c2w', contains='xyz')


def test_w2c_not_the_inverse_is_refused(tmp_path, npz):
    w2c = _arrays(npz)['pose_w2c'].copy()
    w2c[:3, 3] += [1.0, 0.0, 0.0]
    _assert_refused(_rewrite(npz, tmp_path / 'L01_0005.npz', pose_w2c=w2c), 'pose_w2c', contains='inverse')


def test_non_orthonormal_rotation_is_refused(tmp_path, npz):
    c2w = _arrays(npz)['pose_c2w'].copy()
    c2w[:3, :3] *= 1.1
    _assert_refused(_rewrite(npz, tmp_path / 'L01_0005.npz', pose_c2w=c2w), 'pose_c2w',
                    contains='orthonormal', check_pose=False)


# --- malformed files -------------------------------------------------------------------------------------

def test_truncated_file_is_refused(tmp_path, npz):
    raw = npz.read_bytes()
    bad = tmp_path / 'L01_0010.npz'
    bad.write_bytes(raw[: len(raw) // 2])
    _assert_refused(bad, None, contains='truncated or corrupt')


def test_empty_file_is_refused(tmp_path):
    bad = tmp_path / 'L01_0011.npz'
    bad.write_bytes(b'')
    _assert_refused(bad, None)


def test_corrupt_member_names_the_key(tmp_path, npz):
    # Flip bytes inside the compressed image data: the archive opens, the 'image' member does not.
    with zipfile.ZipFile(npz) as z:
        info = z.getinfo('image.npy')
    raw = bytearray(npz.read_bytes())
    start = info.header_offset + 30 + len(info.filename) + len(info.extra) + 200
    raw[start:start + 64] = bytes(b ^ 0xFF for b in raw[start:start + 64])
    bad = tmp_path / 'L01_0012.npz'
    bad.write_bytes(bytes(raw))
    _assert_refused(bad, 'image')


def test_missing_file_is_refused(tmp_path):
    _assert_refused(tmp_path / 'L01_0404.npz', None, contains='not found')


def test_pickle_instead_of_npz_is_refused(tmp_path):
    bad = tmp_path / 'L01_0013.npz'
    bad.write_bytes(pickle.dumps({'image': 1}))
    _assert_refused(bad, None, contains='trust_pickle=True')


@pytest.mark.parametrize('key', ['image', 'K', 'dist', 'image_size', 'pose_c2w', 'pose_w2c', 'xyz', 'euler_deg'])
def test_missing_key_is_refused(tmp_path, npz, key):
    _assert_refused(_rewrite(npz, tmp_path / 'L01_0014.npz', **{key: None}), key, contains='missing key')


def test_optional_keys_have_defaults(tmp_path, npz):
    got = read_sample(_rewrite(npz, tmp_path / 'L01_0015.npz', sample_id=None, scene_id=None,
                               original_size=None, uav_downsample=None))
    assert (got.sample_id, got.scene_id) == ('L01_0015', 'L01')  # from the file name
    assert got.original_size == (H, W) and got.uav_downsample == 1.0


def test_numeric_scene_id_is_normalized(tmp_path, npz):
    assert read_sample(_rewrite(npz, tmp_path / 'L01_0016.npz', scene_id=np.int64(1))).scene_id == 'L01'


@pytest.mark.parametrize('key, value, contains', [
    ('K', np.eye(3)[:2], 'shape'),
    ('pose_c2w', np.eye(4)[:3], 'shape'),
    ('xyz', np.zeros(2), 'vector of 3'),
    ('dist', np.zeros(3), 'vector of'),
    ('image', np.zeros((H, W, 3), np.float32), 'uint8'),
    ('image', np.zeros((H, W), np.uint8), 'RGB'),
    ('K', np.array(['a', 'b', 'c']), 'numeric'),
    ('image_size', np.array([H, W + 1]), 'says'),
    ('original_size', np.array([-1, 2]), 'positive'),
    ('uav_downsample', np.float64(0.0), 'positive'),
])
def test_wrong_shape_dtype_or_value_is_refused(tmp_path, npz, key, value, contains):
    _assert_refused(_rewrite(npz, tmp_path / 'L01_0017.npz', **{key: value}), key, contains=contains)


@pytest.mark.parametrize('key, index', [('K', (0, 0)), ('pose_c2w', (0, 3)), ('pose_w2c', (1, 1)),
                                        ('xyz', (2,)), ('euler_deg', (0,)), ('dist', (0,))])
def test_non_finite_values_are_refused(tmp_path, npz, key, index):
    a = _arrays(npz)[key].astype(np.float64).copy()
    a[index] = np.nan if key != 'xyz' else np.inf
    _assert_refused(_rewrite(npz, tmp_path / 'L01_0018.npz', **{key: a}), key, contains='finite')


def test_bad_intrinsics_are_refused(tmp_path, npz):
    K = _arrays(npz)['K'].copy()
    K[0, 0] = -5.0
    _assert_refused(_rewrite(npz, tmp_path / 'L01_0019.npz', K=K), 'K', contains='fx')


def test_object_array_needs_the_trust_flag(tmp_path, npz):
    data = _arrays(npz)
    data['sample_id'] = np.array('L01_0020', dtype=object)
    bad = tmp_path / 'L01_0020.npz'
    with open(bad, 'wb') as fh:
        np.savez(fh, allow_pickle=True, **data)
    _assert_refused(bad, 'sample_id', contains='trust_pickle=True')
    assert read_sample(bad, trust_pickle=True).sample_id == 'L01_0020'


# --- scene folders ---------------------------------------------------------------------------------------

def _write_scene(folder: Path, scene_id: int) -> Path:
    folder.mkdir(parents=True)
    cv2.imwrite(str(folder / 'aerial_map.png'), np.full((20, 30, 3), 128, np.uint8))
    np.save(folder / 'aerial_dsm.npy', np.zeros((6, 9), np.float32))
    mode = MapMode(name='aerial', map_path=folder / 'aerial_map.png', dsm_path=folder / 'aerial_dsm.npy',
                   map_resolution=(0.5, 0.5), dsm_resolution=(1.5, 1.5), dsm_origin_local=(0.25, 0.25))
    write_reference(folder, scene_id, {'aerial': mode})
    return folder


def test_open_scene_sorts_samples_numerically_and_ignores_other_npz(tmp_path, sample, image, camera):
    folder = _write_scene(tmp_path / 'Scene_01', 1)
    for num in (10000, 2, 9999):  # string order would put L01_10000 before L01_9999
        sid = f"L01_{num:04d}"
        pose = Pose.from_attitude([10.0 + num, -20.0, 90.0], 0.0, 20.0, 45.0)
        write_sample(folder / f"{sid}.npz", sample_from_pose(sid, 1, image, camera, pose))
    np.savez(folder / 'gallery_cache.npz', x=np.zeros(3))
    scene = open_scene(folder)
    assert scene.reference.scene_id == 'L01' and scene.scene_id == 'L01'
    assert scene.folder == folder
    assert scene.reference.mode('aerial').dsm_origin_local == (0.25, 0.25)
    assert [p.name for p in scene.sample_paths] == ['L01_0002.npz', 'L01_9999.npz', 'L01_10000.npz']
    assert len(scene) == 3


def test_iter_samples_skips_a_bad_file_and_yields_the_good_ones(tmp_path, image, camera):
    folder = _write_scene(tmp_path / 'Scene_02', 2)
    for num in (1, 2, 3):
        sid = f"L02_{num:04d}"
        pose = Pose.from_attitude([30.0 * num, -40.0, 80.0], 0.0, 15.0, 200.0)
        write_sample(folder / f"{sid}.npz", sample_from_pose(sid, 2, image, camera, pose))
    bad = folder / 'L02_0002.npz'
    bad.write_bytes(bad.read_bytes()[:100])
    for source in (open_scene(folder), folder, sorted(folder.glob('L02_*.npz'))):
        results = list(iter_samples(source))
        assert [p.name for p, _ in results] == ['L02_0001.npz', 'L02_0002.npz', 'L02_0003.npz']
        kinds = [type(r) for _, r in results]
        assert kinds == [Sample, AnyVisLocFormatError, Sample]
        assert results[1][1].path == bad
        assert [r.sample_id for _, r in results if isinstance(r, Sample)] == ['L02_0001', 'L02_0003']


def test_iter_samples_passes_read_options(tmp_path, npz):
    euler = _arrays(npz)['euler_deg'] + [0.0, 0.0, 20.0]
    bad = _rewrite(npz, tmp_path / 'L01_0030.npz', euler_deg=euler)
    [(_, strict)] = iter_samples([bad])
    [(_, lax)] = iter_samples([bad], check_pose=False)
    assert isinstance(strict, AnyVisLocFormatError) and strict.field == 'euler_deg'
    assert lax.path == bad
    np.testing.assert_allclose(lax.euler_deg, euler)


def test_find_scenes(tmp_path):
    a = _write_scene(tmp_path / 'root' / 'Scene_01', 1)
    b = _write_scene(tmp_path / 'root' / 'more' / 'Scene_03', 3)
    assert find_scenes(tmp_path / 'root') == sorted([a, b])
    assert find_scenes(a) == [a]
    (tmp_path / 'empty').mkdir()
    with pytest.raises(AnyVisLocFormatError, match='no scene folders'):
        find_scenes(tmp_path / 'empty')
    with pytest.raises(AnyVisLocFormatError, match='not a folder'):
        find_scenes(tmp_path / 'missing')


def test_shared_autzen_scene_opens():
    folder = SHARED / 'data' / 'autzen' / 'anyvisloc' / 'Scene_01'
    if not folder.is_dir():
        pytest.skip(f"shared Autzen scene not found at {folder}")
    scene = open_scene(folder)
    assert scene.scene_id == 'L01'
    assert scene.reference.geo['crs'] == 'EPSG:26910'
    assert scene.reference.mode('aerial').map_resolution == (0.3, 0.3)
    assert find_scenes(folder.parent) == [folder]
