"""End-to-end localization (core/localizer.py) on a textured synthetic map with rendered views.

The map is a procedural aerial texture (project code: tools.bench.procedural_texture) draped on
gentle terrain, 640 m square at 0.5 m/px.  Views are rendered by the project's ray caster
(data/synthetic/render.py) with lens distortion, nadir and oblique, at 100-200 m above ground.
Features are SIFT + ratio test and the global descriptor a grey thumbnail
(:class:`ThumbnailDescriptor`), so no ONNX model is needed.

Besides accuracy this checks integrity: every bad input and every failed gate is a NO_FIX with
the right reason, never an exception, and a view of a different map never gives a FIX.
"""
from __future__ import annotations

import math

import numpy as np
import pytest

render = pytest.importorskip('anyvisloc_ros.data.synthetic.render', reason='the view renderer is not available')

from helpers import ThumbnailDescriptor  # noqa: E402
from anyvisloc_ros.config import build_config  # noqa: E402
from anyvisloc_ros.core.camera import Camera, Pose, angle_between_rotations_deg, attitude_to_R  # noqa: E402
from anyvisloc_ros.core.features import FeatureConfig, create_extractor, create_matcher  # noqa: E402
from anyvisloc_ros.core.gallery import build_gallery  # noqa: E402
from anyvisloc_ros.core.localizer import Frame, Localizer, Prior, Reason, Result, Status  # noqa: E402
from anyvisloc_ros.core.refmap import ReferenceMap  # noqa: E402
from anyvisloc_ros.tools.bench import procedural_texture  # noqa: E402

MAP_PX, MAP_GSD = 1280, 0.5          # 640 m square
CAMERA = Camera.from_fov(480, 360, 60.0, dist=[-0.06, 0.012, 0.0004, -0.0003, 0.0])
GALLERY = {'altitude_min_m': 100.0, 'altitude_max_m': 200.0, 'hfov_deg': 60.0, 'tile_px': 384,
           'cache_local_features': True}
# 'all' tiles of the level within 100 m of the predicted view centre (keeps the file quick).
BASE = {'extractor': 'sift', 'matcher': 'ratio', 'top_k': 4096, 'strategy': 'all', 'search_radius_m': 100.0}
MAX_ERR_M = 2.0


def make_map(seed: int, name: str) -> ReferenceMap:
    ortho = procedural_texture(MAP_PX, MAP_PX, seed=seed)
    yy, xx = np.mgrid[0:320, 0:320] / 320.0
    dsm = (25.0 + 5.0 * np.sin(2 * np.pi * 1.3 * xx + seed) + 3.0 * np.cos(2 * np.pi * 0.9 * yy)).astype(np.float32)
    return ReferenceMap.from_arrays(ortho, dsm, MAP_GSD, 2.0, name=name)


class Scene:
    def __init__(self, tmp_path_factory):
        self.refmap = make_map(11, 'loc_a')
        self.extractor = create_extractor('sift', FeatureConfig(max_size=None, top_k=4096))
        self.matcher = create_matcher('ratio', FeatureConfig())
        self.descriptor = ThumbnailDescriptor()
        cfg = build_config({'gallery': {**GALLERY, 'cache_dir': str(tmp_path_factory.mktemp('gallery'))}})
        self.gallery = build_gallery(self.refmap, cfg.gallery, self.descriptor, self.extractor, progress=False)
        self._other = None

    def localizer(self, **over) -> Localizer:
        gates = over.pop('gates', {})
        cfg = build_config({'localizer': {**BASE, **over, 'gates': gates}}).localizer
        return Localizer(self.refmap, self.gallery, self.descriptor, self.extractor, self.matcher, cfg)

    def pose(self, xy, agl: float, tilt: float, yaw: float, roll: float = 0.0, refmap=None) -> Pose:
        m = refmap or self.refmap
        ground = float(m.dsm_height(np.asarray(xy, np.float64)[None])[0])
        return Pose.from_attitude([xy[0], xy[1], ground + agl], roll, tilt, yaw)

    def frame(self, pose: Pose, stamp: float = 0.0, refmap=None) -> Frame:
        r = render.render_view(refmap or self.refmap, CAMERA, pose)
        return Frame(image=r.image, camera=CAMERA, stamp=stamp)

    @property
    def other_map(self) -> ReferenceMap:
        if self._other is None:
            self._other = make_map(77, 'loc_b')
        return self._other


def prior_for(pose: Pose, agl: float, rng=None, sigma_m: float = 10.0, R=None) -> Prior:
    rng = rng or np.random.default_rng(0)
    return Prior(attitude=pose.R if R is None else R, altitude=agl,
                 position=pose.C[:2] + rng.normal(0.0, sigma_m, 2), position_cov=np.eye(2) * sigma_m ** 2)


@pytest.fixture(scope='module')
def scene(tmp_path_factory) -> Scene:
    return Scene(tmp_path_factory)


# (x, y, agl, tilt, yaw): the map spans x 0..640, y -640..0
VIEWS = [
    (230.0, -260.0, 120.0, 0.0, 37.0),
    (420.0, -380.0, 185.0, 0.0, 251.0),
    (300.0, -420.0, 150.0, 32.0, 128.0),
    (380.0, -250.0, 110.0, 44.0, 305.0),
    (260.0, -330.0, 170.0, 38.0, 199.0),
]


def check_fix(res: Result, pose: Pose, what: str):
    assert res.status is Status.FIX, f"{what}: {res.reason} {res.detail} ({res.n_inliers} inliers)"
    assert res.reason is None
    err = float(np.linalg.norm(res.pose.C[:2] - pose.C[:2]))
    assert err < MAX_ERR_M, f"{what}: horizontal error {err:.2f} m"
    assert angle_between_rotations_deg(res.pose.R, pose.R) < 1.0
    assert abs(res.pose.C[2] - pose.C[2]) < 5.0
    return err


@pytest.mark.parametrize('view', VIEWS, ids=[f"tilt{v[3]:.0f}_yaw{v[4]:.0f}_agl{v[2]:.0f}" for v in VIEWS])
def test_rendered_views_localize(scene, view):
    x, y, agl, tilt, yaw = view
    pose = scene.pose((x, y), agl, tilt, yaw)
    res = scene.localizer().localize(scene.frame(pose), prior_for(pose, agl))
    check_fix(res, pose, f"view {view}")
    # the fix carries its evidence and a sane calibrated covariance
    assert res.n_inliers >= 25 and len(res.inliers_uv) == len(res.inliers_xyz) == res.n_inliers
    cov = res.covariance
    assert cov.shape == (6, 6) and np.allclose(cov, cov.T) and np.linalg.eigvalsh(cov).min() > 0
    assert 0.5 <= res.sigma_xy < 5.0     # the 0.5 m floor, and not absurdly large
    assert res.candidates and res.candidates[0].n_inliers == res.n_inliers
    assert 0 <= res.level < len(scene.gallery.levels)


@pytest.mark.parametrize('view', [VIEWS[0], VIEWS[2]], ids=['nadir', 'tilt32'])
def test_topn_with_position_prior(scene, view):
    x, y, agl, tilt, yaw = view
    pose = scene.pose((x, y), agl, tilt, yaw)
    loc = scene.localizer(strategy='topn', top_n=5, search_radius_m=150.0)
    res = loc.localize(scene.frame(pose), prior_for(pose, agl, sigma_m=15.0))
    check_fix(res, pose, f"topn {view}")
    assert len(res.candidates) <= 5 and res.retrieved


class _FixedQuery:
    """A global descriptor whose every query is [1, 0]: with the gallery descriptors below, the
    retrieval ranks tiles by their distance from the truth, farthest first."""

    model_id = 'fixed'

    def describe(self, image):
        return np.array([1.0, 0.0], np.float32)


def test_shortlist_screen_finds_a_tile_retrieval_ranked_last(scene):
    import dataclasses

    x, y, agl, tilt, yaw = VIEWS[2]
    pose = scene.pose((x, y), agl, tilt, yaw)
    frame = scene.frame(pose)
    prior = Prior(attitude=pose.R, altitude=agl)   # no position prior: the whole level is searched
    g = scene.gallery
    d = np.linalg.norm(g.centres - pose.C[:2], axis=1)
    a = d / d.max()
    gallery = dataclasses.replace(g, descriptors=np.stack([a, np.sqrt(1 - a * a)], axis=1).astype(np.float32))

    def run(shortlist):
        cfg = build_config({'localizer': {**BASE, 'strategy': 'topn', 'top_n': 3, 'search_radius_m': 0.0,
                                          'shortlist': shortlist}}).localizer
        return Localizer(scene.refmap, gallery, _FixedQuery(), scene.extractor, scene.matcher, cfg).localize(frame,
                                                                                                            prior)

    res = run(0)
    pool = g.tiles_of_level(res.level)
    assert len(pool) > 20     # a real search, not a handful of tiles
    assert not res.ok and res.detail   # the three farthest tiles: no fix, and above all no wrong one
    res = run(len(pool))
    check_fix(res, pose, 'screened shortlist')
    assert 'screen' in res.timings_ms and len(res.candidates) == 3
    assert res.candidates[0].rank >= len(pool) - 10   # it came from the bottom of the retrieval list


def test_baseline_geometry_runs(scene):
    x, y, agl, tilt, yaw = VIEWS[0]
    pose = scene.pose((x, y), agl, tilt, yaw)
    res = scene.localizer(geometry='baseline').localize(scene.frame(pose), prior_for(pose, agl))
    # at nadir the paper's yaw-rotated crop is a fine query too
    check_fix(res, pose, 'baseline nadir')
    x, y, agl, tilt, yaw = VIEWS[2]
    pose = scene.pose((x, y), agl, tilt, yaw)
    res = scene.localizer(geometry='baseline').localize(scene.frame(pose), prior_for(pose, agl))
    assert isinstance(res, Result) and res.timings_ms['total'] > 0
    if res.ok:
        assert np.linalg.norm(res.pose.C[:2] - pose.C[:2]) < 5.0


def test_timings_have_every_stage(scene):
    x, y, agl, tilt, yaw = VIEWS[2]
    pose = scene.pose((x, y), agl, tilt, yaw)
    # the search radius from the prior's sigma (3 sigma + the tile size), not a fixed one
    res = scene.localizer(search_radius_m=0.0).localize(scene.frame(pose, stamp=12.5), prior_for(pose, agl))
    assert res.ok and res.stamp == 12.5
    t = res.timings_ms
    for k in ('rectify', 'extract', 'describe', 'retrieve', 'tile_features', 'match', 'pnp', 'gates', 'total'):
        assert k in t and t[k] >= 0.0, k
    stages = sum(v for k, v in t.items() if k != 'total')
    assert stages <= t['total'] * 1.001 + 0.01


# --------------------------------------------------------------------------------------------
# bad inputs: NO_FIX with the right reason, never an exception

@pytest.fixture(scope='module')
def good(scene):
    """One good frame, its pose and prior."""
    x, y, agl, tilt, yaw = VIEWS[0]
    pose = scene.pose((x, y), agl, tilt, yaw)
    return scene.frame(pose), pose, prior_for(pose, agl), agl


def _no_fix(res: Result, *reasons: Reason):
    assert res.status is Status.NO_FIX and not res.ok
    assert res.reason in reasons, f"reason {res.reason} ({res.detail}), expected one of {reasons}"
    assert res.detail, "a NO_FIX must say why"
    assert 'total' in res.timings_ms


BAD_IMAGES = {
    'empty': lambda img: np.zeros((0, 0, 3), np.uint8),
    'float': lambda img: img.astype(np.float32) / 255.0,
    'uint16': lambda img: img.astype(np.uint16) * 256,
    'rgba_wrong_size': lambda img: np.zeros((img.shape[0], img.shape[1], 4), np.uint8),
    'half_size': lambda img: np.ascontiguousarray(img[::2, ::2]),
    'transposed': lambda img: np.ascontiguousarray(img.transpose(1, 0, 2)),
    'none': lambda img: None,
}


@pytest.mark.parametrize('kind', sorted(BAD_IMAGES))
def test_bad_image(scene, good, kind):
    frame, _, prior, _ = good
    bad = Frame(image=BAD_IMAGES[kind](frame.image), camera=CAMERA)
    _no_fix(scene.localizer().localize(bad, prior), Reason.BAD_IMAGE)


def _rot_nan():
    R = attitude_to_R(0, 0, 0)
    R[1, 1] = np.nan
    return R


BAD_PRIORS = {
    'nan_altitude': lambda p: Prior(attitude=p.attitude, altitude=float('nan'), position=p.position),
    'inf_altitude': lambda p: Prior(attitude=p.attitude, altitude=float('inf'), position=p.position),
    'nan_attitude': lambda p: Prior(attitude=_rot_nan(), altitude=p.altitude, position=p.position),
    'scaled_attitude': lambda p: Prior(attitude=2.0 * np.asarray(p.attitude), altitude=p.altitude),
    'reflection': lambda p: Prior(attitude=np.asarray(p.attitude) @ np.diag([1.0, 1.0, -1.0]), altitude=p.altitude),
    'not_3x3': lambda p: Prior(attitude=np.eye(4), altitude=p.altitude),
    'no_attitude_with_yp': lambda p: Prior(attitude=None, altitude=p.altitude, position=p.position),
    'nan_position': lambda p: Prior(attitude=p.attitude, altitude=p.altitude, position=np.array([np.nan, 1.0])),
    'nan_position_cov': lambda p: Prior(attitude=p.attitude, altitude=p.altitude, position=p.position,
                                        position_cov=np.full((2, 2), np.nan)),
    'position_cov_3x3': lambda p: Prior(attitude=p.attitude, altitude=p.altitude, position=p.position,
                                        position_cov=np.eye(3)),
    'bad_altitude_ref': lambda p: Prior(attitude=p.attitude, altitude=p.altitude, altitude_ref='msl'),
    'zero_height': lambda p: Prior(attitude=p.attitude, altitude=0.0, position=p.position),
    'negative_height': lambda p: Prior(attitude=p.attitude, altitude=-30.0, position=p.position),
}


@pytest.mark.parametrize('kind', sorted(BAD_PRIORS))
def test_bad_prior(scene, good, kind):
    frame, _, prior, _ = good
    _no_fix(scene.localizer().localize(frame, BAD_PRIORS[kind](prior)), Reason.BAD_PRIOR)


def test_view_of_the_sky(scene, good):
    """Looking up (tilt 130: no ray reaches the ground) is NO_GROUND; looking just above the
    horizon (tilt 95: only a far, grazing strip of ground) is some NO_FIX."""
    frame, pose, _, agl = good
    up = Prior(attitude=attitude_to_R(0.0, 130.0, 40.0), altitude=agl, position=pose.C[:2])
    _no_fix(scene.localizer().localize(frame, up), Reason.NO_GROUND)
    sky_pose = scene.pose(pose.C[:2], agl, 95.0, 40.0)
    sky = scene.frame(sky_pose)
    res = scene.localizer().localize(sky, Prior(attitude=sky_pose.R, altitude=agl, position=sky_pose.C[:2]))
    assert res.status is Status.NO_FIX and res.reason is not None


def test_uniform_grey_image(scene, good):
    _, pose, prior, _ = good
    grey = Frame(image=np.full((CAMERA.height, CAMERA.width, 3), 128, np.uint8), camera=CAMERA)
    _no_fix(scene.localizer().localize(grey, prior), Reason.FEW_MATCHES)


def test_noise_image(scene, good):
    _, _, prior, _ = good
    img = np.random.default_rng(3).integers(0, 256, (CAMERA.height, CAMERA.width, 3), dtype=np.uint8)
    res = scene.localizer().localize(Frame(image=img, camera=CAMERA), prior)
    assert res.status is Status.NO_FIX and res.reason is not None


@pytest.mark.parametrize('view', [VIEWS[0], VIEWS[3]], ids=['nadir', 'tilt44'])
def test_view_of_another_map_gives_no_fix(scene, view):
    """Integrity: a textured view of ground that is not in the map must not give a FIX."""
    x, y, agl, tilt, yaw = view
    pose = scene.pose((x, y), agl, tilt, yaw, refmap=scene.other_map)
    frame = scene.frame(pose, refmap=scene.other_map)
    for strategy in ('all', 'topn'):
        res = scene.localizer(strategy=strategy).localize(frame, prior_for(pose, agl))
        assert res.status is Status.NO_FIX, f"{strategy}: FIX on a foreign view ({res.n_inliers} inliers)"
        assert res.reason is not None
    # and with no position prior: every tile of the level is a candidate
    res = scene.localizer(strategy='all').localize(frame, Prior(attitude=pose.R, altitude=agl))
    assert len(res.candidates) == len(scene.gallery.tiles_of_level(res.level))
    assert res.status is Status.NO_FIX, f"no prior: FIX on a foreign view ({res.n_inliers} inliers)"


def test_off_map_position_prior(scene, good):
    frame, pose, _, agl = good
    far = Prior(attitude=pose.R, altitude=agl, position=np.array([5000.0, 5000.0]), position_cov=np.eye(2))
    _no_fix(scene.localizer(search_radius_m=100.0).localize(frame, far), Reason.OFF_MAP)


# --------------------------------------------------------------------------------------------
# gates

def test_min_inliers_gate(scene, good):
    frame, pose, prior, _ = good
    ok = scene.localizer().localize(frame, prior)
    assert ok.ok
    # one more inlier than this frame has (and fewer than its keypoints, so matching still runs)
    res = scene.localizer(gates={'min_inliers': ok.n_inliers + 1}).localize(frame, prior)
    _no_fix(res, Reason.FEW_INLIERS)
    # the solution is still reported for diagnostics, and it is right
    assert res.pose is not None and np.linalg.norm(res.pose.C[:2] - pose.C[:2]) < MAX_ERR_M
    assert res.n_inliers == ok.n_inliers


def test_reprojection_gate(scene, good):
    frame, _, prior, _ = good
    _no_fix(scene.localizer(gates={'max_reproj_rms_px': 0.1}).localize(frame, prior), Reason.HIGH_REPROJECTION)


def test_sigma_gate(scene, good):
    frame, _, prior, _ = good
    _no_fix(scene.localizer(gates={'max_sigma_m': 0.01}).localize(frame, prior), Reason.UNCERTAIN)


@pytest.mark.parametrize('factor', [0.5, 1.6])
def test_altitude_gate(scene, good, factor):
    """A height prior 50 % low or 60 % high: SIFT still matches (scale invariant) and PnP finds
    the true pose, whose height disagrees with the prior."""
    frame, pose, _, agl = good
    wrong = Prior(attitude=pose.R, altitude=agl * factor, position=pose.C[:2])
    res = scene.localizer().localize(frame, wrong)
    _no_fix(res, Reason.ALTITUDE_MISMATCH)
    assert res.gates['altitude_error_m'] == pytest.approx(abs(factor - 1.0) * agl, abs=3.0)


def test_wrong_yaw_prior_is_rejected(scene):
    """Yaw off by 40 deg with prior 'yp': SIFT still matches the rotated view, so PnP finds the
    true pose, whose attitude is 40 deg from the IMU's: ATTITUDE_MISMATCH."""
    for x, y, agl, tilt, yaw in (VIEWS[0], VIEWS[2]):
        pose = scene.pose((x, y), agl, tilt, yaw)
        R_wrong = attitude_to_R(0.0, tilt, yaw + 40.0)
        res = scene.localizer(prior='yp').localize(scene.frame(pose), prior_for(pose, agl, R=R_wrong))
        assert res.status is Status.NO_FIX, f"tilt {tilt}: FIX with a 40 deg yaw error"
        if tilt == 0.0 or (res.pose is not None and np.linalg.norm(res.pose.C[:2] - pose.C[:2]) < MAX_ERR_M):
            assert res.reason is Reason.ATTITUDE_MISMATCH, f"{res.reason}: {res.detail}"
            assert res.gates['attitude_error_deg'] == pytest.approx(40.0, abs=1.5)


def test_pitch_only_prior_tries_four_yaws(scene):
    x, y, agl, tilt, yaw = VIEWS[0]
    pose = scene.pose((x, y), agl, tilt, yaw)
    R_noyaw = attitude_to_R(0.0, tilt, 0.0)
    res = scene.localizer(prior='p').localize(scene.frame(pose), prior_for(pose, agl, R=R_noyaw))
    check_fix(res, pose, "prior 'p'")


def test_jump_gate(scene):
    """A second frame 500 m from the first, 1 s later, is a JUMP; after three rejections in a
    row the last fix is taken to be the outlier and the new position is accepted."""
    loc = scene.localizer()
    a = scene.pose((110.0, -110.0), 130.0, 0.0, 15.0)
    off = 500.0 / math.sqrt(2)
    b = scene.pose((110.0 + off, -110.0 - off), 130.0, 0.0, 75.0)
    assert np.linalg.norm(a.C[:2] - b.C[:2]) == pytest.approx(500.0, abs=1e-6)
    fa, fb = scene.frame(a), scene.frame(b)
    r = loc.localize(Frame(fa.image, CAMERA, stamp=100.0), prior_for(a, 130.0))
    check_fix(r, a, 'first frame')
    for k in range(3):
        r = loc.localize(Frame(fb.image, CAMERA, stamp=101.0 + k), prior_for(b, 130.0))
        _no_fix(r, Reason.JUMP)
        assert r.gates['implied_speed_mps'] > 100.0
        assert np.linalg.norm(r.pose.C[:2] - b.C[:2]) < MAX_ERR_M    # the solution itself was right
    r = loc.localize(Frame(fb.image, CAMERA, stamp=104.0), prior_for(b, 130.0))
    check_fix(r, b, 'after three rejections')
    # and from the new fix, a small step is fine and the big jump back is rejected again
    r = loc.localize(Frame(fb.image, CAMERA, stamp=105.0), prior_for(b, 130.0))
    check_fix(r, b, 'same place 1 s later')
    r = loc.localize(Frame(fa.image, CAMERA, stamp=106.0), prior_for(a, 130.0))
    _no_fix(r, Reason.JUMP)
    loc.reset()
    r = loc.localize(Frame(fa.image, CAMERA, stamp=107.0), prior_for(a, 130.0))
    check_fix(r, a, 'after reset')
