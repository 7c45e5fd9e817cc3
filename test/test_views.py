"""View sampling, photometric change and sample writing over a small in-memory map."""
import numpy as np
import pytest

from anyvisloc_ros.core.camera import R_to_attitude
from anyvisloc_ros.core.refmap import ReferenceMap
from anyvisloc_ros.data.anyvisloc import read_sample
from anyvisloc_ros.data.synthetic.views import (Photometric, ViewSamplingConfig, apply_photometric,
                                                render_views, sample_views)

EXTENT = 600.0     # metres


@pytest.fixture(scope='module')
def refmap():
    rng = np.random.default_rng(1)
    n = 300                                  # 2 m ortho pixels
    ortho = cv_blur(rng.integers(0, 255, (n, n, 3), dtype=np.uint8))
    m = 150                                  # 4 m DSM cells
    cc, rr = np.meshgrid(np.arange(m), np.arange(m))
    dsm = 40.0 + 8.0 * np.sin(cc / 25.0) + 5.0 * np.cos(rr / 31.0)
    dsm[60:70, 80:95] += 15.0                # a building
    return ReferenceMap.from_arrays(ortho, dsm.astype(np.float32), EXTENT / n, EXTENT / m,
                                    dsm_origin=(1.0, -1.0))


def cv_blur(img):
    import cv2
    return cv2.GaussianBlur(img, (0, 0), 1.5)


def cfg(**kw):
    base = dict(n=12, seed=5, altitude_range=(30.0, 120.0), pitch_range=(20.0, 90.0), width=160, height=120,
                hfov_deg=70.0, margin_frac=0.1)
    base.update(kw)
    return ViewSamplingConfig(**base)


def test_deterministic_for_a_seed(refmap):
    a, b = sample_views(refmap, cfg()), sample_views(refmap, cfg())
    assert [v.sample_id for v in a] == [f"L01_{i:04d}" for i in range(1, 13)]
    for va, vb in zip(a, b):
        np.testing.assert_array_equal(va.pose.R, vb.pose.R)
        np.testing.assert_array_equal(va.pose.C, vb.pose.C)
    c = sample_views(refmap, cfg(seed=6))
    assert not np.allclose(a[0].pose.C, c[0].pose.C)


def test_ranges_and_view_centres(refmap):
    c = cfg(n=40)
    views = sample_views(refmap, c)
    assert len(views) == 40
    xmin, ymin, xmax, ymax = refmap.bounds
    m = 0.1 * (xmax - xmin)
    pitches, yaw_errors = [], []
    for v in views:
        # altitude above the DSM under the camera
        agl = v.pose.C[2] - refmap.dsm_height(v.pose.C[None, :2])[0]
        assert agl == pytest.approx(v.altitude_agl, abs=1e-6)
        assert 30.0 <= agl <= 120.0
        roll, tilt, yaw = R_to_attitude(v.pose.R)
        assert 90.0 - tilt == pytest.approx(v.pitch_deg, abs=1e-6)
        assert 20.0 - 1e-6 <= v.pitch_deg <= 90.0 + 1e-6
        if tilt > 2.0:   # heading is ill-defined at nadir
            yaw_errors.append((yaw - v.yaw_deg + 180.0) % 360.0 - 180.0)
        assert abs(roll) <= 3 * c.roll_sigma_deg + 1e-6
        pitches.append(v.pitch_deg)
        # the optical axis meets the DSM at the stored centre, inside the margin box
        cx, cy, cz = v.centre
        assert xmin + m <= cx <= xmax - m and ymin + m <= cy <= ymax - m
        assert cz == pytest.approx(refmap.dsm_height(np.array([[cx, cy]]))[0], abs=1e-2)
        axis = v.pose.R[:, 2]
        w = np.array(v.centre) - v.pose.C
        assert np.linalg.norm(np.cross(w, axis)) < 1e-6 * np.linalg.norm(w)
    assert len(yaw_errors) >= 30 and np.abs(yaw_errors).max() < 1e-6
    # both ends of the pitch range are used, not one mode only
    assert min(pitches) < 40.0 and max(pitches) > 70.0
    yaws = [v.yaw_deg for v in views]
    assert np.ptp(yaws) > 180.0


def test_impossible_ranges_say_why(refmap):
    with pytest.raises(RuntimeError, match='too small'):
        sample_views(refmap, cfg(n=1, altitude_range=(5000.0, 6000.0), pitch_range=(20.0, 21.0), tries_per_view=20))
    with pytest.raises(ValueError, match='pitch_range'):
        cfg(pitch_range=(10.0, 95.0))


def test_photometric_changes_pixels_not_geometry():
    rng = np.random.default_rng(0)
    img = cv_blur(rng.integers(0, 255, (60, 80, 3), dtype=np.uint8))
    out = apply_photometric(img, np.random.default_rng(3), Photometric())
    assert out.shape == img.shape and out.dtype == np.uint8
    assert np.abs(out.astype(int) - img.astype(int)).mean() > 2.0
    # the structure stays: the change is (close to) a monotone tone map, not a warp
    corr = np.corrcoef(out[..., 1].ravel().astype(float), img[..., 1].ravel().astype(float))[0, 1]
    assert corr > 0.8
    same = apply_photometric(img, np.random.default_rng(3), Photometric.none())
    np.testing.assert_array_equal(same, img)


def test_written_samples_read_back_with_exact_pose(refmap, tmp_path):
    views = sample_views(refmap, cfg(n=3, seed=11))
    paths = render_views(refmap, views, tmp_path, 'L01', photometric=Photometric(seed=2), progress=False)
    assert [p.name for p in paths] == ['L01_0001.npz', 'L01_0002.npz', 'L01_0003.npz']
    for p, v in zip(paths, views):
        s = read_sample(p)
        assert s.sample_id == v.sample_id and s.scene_id == 'L01'
        assert s.image.shape == (120, 160, 3)
        np.testing.assert_allclose(s.pose.R, v.pose.R, atol=1e-9)
        np.testing.assert_allclose(s.pose.C, v.pose.C, atol=1e-9)
        np.testing.assert_allclose(s.camera.K, v.camera.K)
        np.testing.assert_allclose(s.camera.dist, v.camera.dist)
        assert s.pitch_deg == pytest.approx(v.pitch_deg, abs=1e-6)
        assert s.image.std() > 5.0


# --- the `anyvisloc synth` subcommand --------------------------------------------------------

from pathlib import Path  # noqa: E402

from anyvisloc_ros.cli import main  # noqa: E402
from anyvisloc_ros.data.anyvisloc import open_scene  # noqa: E402

AUTZEN = Path(__file__).resolve().parents[2] / 'shared' / 'data' / 'autzen' / 'anyvisloc' / 'Scene_01'


def test_synth_makes_a_town_scene_with_views(tmp_path, capsys):
    out = tmp_path / 'town'
    rc = main(['synth', '-o', str(out), '--seed', '2', '--size-px', '192', '--gsd', '0.5', '--views', '3',
               '--width', '160', '--height', '120', '--altitude-min', '30', '--altitude-max', '60',
               '--pitch-min', '50', '--quiet'])
    assert rc == 0
    text = capsys.readouterr().out
    assert 'views: 3' in text and 'aerial ortho: 192 x 192 px' in text
    scene = open_scene(out)
    assert [p.name for p in scene.sample_paths] == ['L01_0001.npz', 'L01_0002.npz', 'L01_0003.npz']
    for p in scene.sample_paths:
        s = read_sample(p)
        assert s.image.shape == (120, 160, 3)
        assert 50.0 - 1e-6 <= s.pitch_deg <= 90.0 + 1e-6


def test_synth_from_existing_scene_writes_only_samples(tmp_path, capsys):
    if not (AUTZEN / 'L01_reference.json').exists():
        pytest.skip(f"Autzen scene not available at {AUTZEN}")
    out = tmp_path / 'autzen_views'
    rc = main(['synth', '-o', str(out), '--from-scene', str(AUTZEN), '--views', '2', '--width', '160',
               '--height', '120', '--altitude-max', '150', '--quiet'])
    assert rc == 0
    names = sorted(p.name for p in out.iterdir())
    assert names == ['L01_0001.npz', 'L01_0002.npz', 'source.json']    # no map copied
    src = __import__('json').loads((out / 'source.json').read_text())
    assert Path(src['scene']) == AUTZEN.resolve() and src['mode'] == 'aerial'
    assert 'scene:' in capsys.readouterr().out
