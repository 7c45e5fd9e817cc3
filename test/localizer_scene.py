"""The localizer tests' scene (not a test module): a textured synthetic map with rendered views.

The map is a procedural aerial texture (project code: tools.bench.benchkit.procedural_texture) draped on
gentle terrain, 640 m square at 0.5 m/px.  Views are rendered by the project's ray caster
(data/synthetic/render.py) with lens distortion, nadir and oblique, at 100-200 m above ground.
Features are SIFT + ratio test and the global descriptor a grey thumbnail
(:class:`ThumbnailDescriptor`), so no ONNX model is needed.  :func:`shared_scene` builds the
scene (and its gallery) once per test session.
"""
from __future__ import annotations

import numpy as np
from helpers import ThumbnailDescriptor

from anyvisloc_ros.config import build_config
from anyvisloc_ros.core.camera import Camera, Pose, angle_between_rotations_deg
from anyvisloc_ros.core.features import FeatureConfig, Features, Matches, create_extractor, create_matcher
from anyvisloc_ros.core.gallery_build import build_gallery
from anyvisloc_ros.core.localizer import Frame, Localizer, Prior, Reason, Result, Status
from anyvisloc_ros.core.refmap import ReferenceMap
from anyvisloc_ros.data.synthetic import render
from anyvisloc_ros.tools.bench.benchkit import procedural_texture

MAP_PX, MAP_GSD = 1280, 0.5          # 640 m square
CAMERA = Camera.from_fov(480, 360, 60.0, dist=[-0.06, 0.012, 0.0004, -0.0003, 0.0])
GALLERY = {'altitude_min_m': 100.0, 'altitude_max_m': 200.0, 'hfov_deg': 60.0, 'tile_px': 384,
           'cache_local_features': True}
# 'all' tiles of the level within 100 m of the predicted view centre (keeps the tests quick).
BASE = {'extractor': 'sift', 'matcher': 'ratio', 'top_k': 4096, 'strategy': 'all', 'search_radius_m': 100.0}
MAX_ERR_M = 2.0

# (x, y, agl, tilt, yaw): the map spans x 0..640, y -640..0
VIEWS = [
    (230.0, -260.0, 120.0, 0.0, 37.0),
    (420.0, -380.0, 185.0, 0.0, 251.0),
    (300.0, -420.0, 150.0, 32.0, 128.0),
    (380.0, -250.0, 110.0, 44.0, 305.0),
    (260.0, -330.0, 170.0, 38.0, 199.0),
]


def make_map(seed: int, name: str, dsm: np.ndarray | None = None) -> ReferenceMap:
    ortho = procedural_texture(MAP_PX, MAP_PX, seed=seed)
    if dsm is None:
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

    def localizer(self, refmap: ReferenceMap | None = None, matcher=None, **over) -> Localizer:
        gates = over.pop('gates', {})
        cfg = build_config({'localizer': {**BASE, **over, 'gates': gates}}).localizer
        return Localizer(refmap or self.refmap, self.gallery, self.descriptor, self.extractor, matcher or self.matcher,
                         cfg)

    def pose(self, xy, agl: float, tilt: float, yaw: float, roll: float = 0.0, refmap=None) -> Pose:
        m = refmap or self.refmap
        ground = float(m.dsm_height(np.asarray(xy, np.float64)[None])[0])
        return Pose.from_attitude([xy[0], xy[1], ground + agl], roll, tilt, yaw)

    def frame(self, pose: Pose, stamp: float = 0.0, refmap=None) -> Frame:
        r = render.render_view(refmap or self.refmap, CAMERA, pose)
        return Frame(image=r.image, camera=CAMERA, stamp=stamp)

    @property
    def other_map(self) -> ReferenceMap:
        """A map of ground that is not in the gallery."""
        if self._other is None:
            self._other = make_map(77, 'loc_b')
        return self._other


class RecordingMatcher:
    """A real matcher that keeps the features it was given (what the localizer handed it)."""

    def __init__(self, name: str):
        self.inner = create_matcher(name, FeatureConfig())
        self.name = self.inner.name
        self.calls: list[tuple[Features, Features]] = []

    def match(self, a: Features, b: Features) -> Matches:
        self.calls.append((a, b))
        return self.inner.match(a, b)


_SHARED: list[Scene] = []


def shared_scene(tmp_path_factory) -> Scene:
    if not _SHARED:
        _SHARED.append(Scene(tmp_path_factory))
    return _SHARED[0]


def prior_for(pose: Pose, agl: float, rng=None, sigma_m: float = 10.0, R=None) -> Prior:
    rng = rng or np.random.default_rng(0)
    return Prior(attitude=pose.R if R is None else R, altitude=agl,
                 position=pose.C[:2] + rng.normal(0.0, sigma_m, 2), position_cov=np.eye(2) * sigma_m ** 2)


def check_fix(res: Result, pose: Pose, what: str):
    assert res.status is Status.FIX, f"{what}: {res.reason} {res.detail} ({res.n_inliers} inliers)"
    assert res.reason is None
    err = float(np.linalg.norm(res.pose.C[:2] - pose.C[:2]))
    assert err < MAX_ERR_M, f"{what}: horizontal error {err:.2f} m"
    assert angle_between_rotations_deg(res.pose.R, pose.R) < 1.0
    assert abs(res.pose.C[2] - pose.C[2]) < 5.0
    return err


def no_fix(res: Result, *reasons: Reason):
    assert res.status is Status.NO_FIX and not res.ok
    assert res.reason in reasons, f"reason {res.reason} ({res.detail}), expected one of {reasons}"
    assert res.detail, "a NO_FIX must say why"
    assert 'total' in res.timings_ms
