"""Acceptance: correct matches on rendered pairs with known geometry.

A reference view (nadir, north-up) and query views of the same ground with 30 deg tilt and an
in-plane rotation (heading and roll) are rendered by the project's own ray-casting renderer.
Ground truth: a query keypoint's rendered map point (``xyz``), projected into the reference
camera, must land within 3 px of the reference keypoint it was matched to.

Done when: XFeat+LighterGlue and ALIKED+LightGlue find >= 100 correct matches up to 45 deg of
rotation at 30 deg tilt, and SIFT does at 180 deg.
"""
from __future__ import annotations

import numpy as np
import pytest

from anyvisloc_ros.core.camera import Camera, Pose
from anyvisloc_ros.core.features import FeatureConfig, Features, Matches, create_extractor, create_matcher
from anyvisloc_ros.core.refmap import ReferenceMap
from anyvisloc_ros.data.maps import open_anyvisloc
from anyvisloc_ros.data.synthetic import render
from anyvisloc_ros.tools.bench.benchkit import procedural_texture

TILT = 30.0
ALTITUDE = 120.0     # above the ground at the view centre, metres
TOL_PX = 3.0
NEEDED = 100
# (heading, roll) in degrees: the in-plane rotation of the query against the north-up reference
ROTATIONS = [(0, 0), (15, 0), (30, 0), (45, 0), (20, 25)]
CAMERA = Camera.from_fov(640, 480, 60.0)


class Scene:
    """A reference map, its rendered nadir reference view, and cached query renders/features."""

    def __init__(self, refmap: ReferenceMap, centre_xy):
        self.refmap = refmap
        self.centre = np.asarray(centre_xy, np.float64)
        self.ground = float(refmap.dsm_height(self.centre[None])[0])
        self.ref_pose = Pose.from_attitude([*self.centre, self.ground + ALTITUDE], 0.0, 0.0, 0.0)
        self.ref = render.render_view(refmap, CAMERA, self.ref_pose)
        self._queries: dict = {}
        self._features: dict = {}

    def query(self, heading: float, roll: float):
        """Query view whose optical axis meets the ground at the reference view's centre."""
        key = (heading, roll)
        if key not in self._queries:
            y = np.radians(heading)
            back = ALTITUDE * np.tan(np.radians(TILT)) * np.array([np.sin(y), np.cos(y)])
            C = [*(self.centre - back), self.ground + ALTITUDE]
            pose = Pose.from_attitude(C, roll, TILT, heading)
            self._queries[key] = (pose, render.render_view(self.refmap, CAMERA, pose))
        return self._queries[key]

    def features(self, extractor, key) -> Features:
        k = (extractor.name, key)
        if k not in self._features:
            img = self.ref.image if key == 'ref' else self.query(*key)[1].image
            self._features[k] = extractor.extract(img)
        return self._features[k]


def _bilinear(xyz: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """xyz (H, W, 3) sampled at sub-pixel uv; NaN where any of the 4 neighbours is NaN or where
    they straddle a depth edge (a roof edge: no single surface point)."""
    h, w = xyz.shape[:2]
    u, v = uv[:, 0], uv[:, 1]
    u0 = np.clip(np.floor(u).astype(int), 0, w - 2)
    v0 = np.clip(np.floor(v).astype(int), 0, h - 2)
    du, dv = (u - u0)[:, None], (v - v0)[:, None]
    n = [xyz[v0, u0], xyz[v0, u0 + 1], xyz[v0 + 1, u0], xyz[v0 + 1, u0 + 1]]
    p = n[0] * (1 - du) * (1 - dv) + n[1] * du * (1 - dv) + n[2] * (1 - du) * dv + n[3] * du * dv
    spread = np.max([np.linalg.norm(q - n[0], axis=1) for q in n[1:]], axis=0)
    p[~(spread < 1.0)] = np.nan  # neighbours ~0.25 m apart on a surface; metres at an edge
    return p


def count_correct(scene: Scene, q_pose: Pose, q_render, fq: Features, fr: Features, m: Matches) -> int:
    pq, pr = m.points(fq, fr)
    X = _bilinear(q_render.xyz, pq)
    ok = np.all(np.isfinite(X), axis=1)
    uv, front = scene.ref_pose.project(np.where(ok[:, None], X, 0.0), CAMERA)
    err = np.linalg.norm(uv - pr, axis=1)
    return int(np.sum(ok & front & (err < TOL_PX)))


# --------------------------------------------------------------------------------------------
# maps


def _texture_map() -> ReferenceMap:
    """A procedural aerial texture draped over gentle terrain (a few metres of relief)."""
    ortho = procedural_texture(2048, 2048, seed=7)          # 0.2 m/px: 410 m square
    yy, xx = np.mgrid[0:512, 0:512] / 512.0
    dsm = (3.0 * np.sin(2 * np.pi * 1.5 * xx) + 2.0 * np.cos(2 * np.pi * yy)).astype(np.float32)
    return ReferenceMap.from_arrays(ortho, dsm, 0.2, 0.8, dsm_origin=(0.0, 0.0), name='texture')


def _town_map(tmp_path_factory) -> ReferenceMap | None:
    """The project's synthetic town (buildings, trees, cars; 0.25 m/px, 400 m square)."""
    try:
        from anyvisloc_ros.data.synthetic import town
    except ImportError:
        return None
    scene_dir = town.generate_town(town.TownSpec(seed=3, size_px=1600), tmp_path_factory.mktemp('town'))
    return open_anyvisloc(scene_dir)


@pytest.fixture(scope='module')
def scene(tmp_path_factory) -> Scene:
    # The town when the generator is there (3-D: walls, occlusion); else a textured terrain.
    refmap = _town_map(tmp_path_factory) or _texture_map()
    x0, y0, x1, y1 = refmap.ortho.bounds
    return Scene(refmap, ((x0 + x1) / 2, (y0 + y1) / 2))


def _models(*names):
    try:
        from anyvisloc_ros.core import onnx_models
        specs = onnx_models.load_manifest()
    except Exception as e:
        pytest.skip(f"no exported models (run `anyvisloc export-models`): {str(e).splitlines()[0]}")
    missing = [n for n in names if n not in specs]
    if missing:
        pytest.skip(f"models not exported: {', '.join(missing)}")
    return specs


def _aliked_for_lightglue() -> str:
    specs = _models('aliked_lightglue')
    served = getattr(specs['aliked_lightglue'], 'matcher_for', None) or ['aliked_n16rot']
    served = [served] if isinstance(served, str) else list(served)
    for name in ('aliked_n16rot', 'aliked_n16', 'aliked_t16'):
        if name in served and name in specs:
            return name
    pytest.skip(f"no exported ALIKED model that aliked_lightglue serves ({served})")


# --------------------------------------------------------------------------------------------
# the acceptance checks

_CFG = FeatureConfig(top_k=2048, threads=2, max_size=None)
_cache: dict = {}


def _pipeline(extractor: str, matcher: str):
    if (extractor, matcher) not in _cache:
        _cache[(extractor, matcher)] = (create_extractor(extractor, _CFG), create_matcher(matcher, _CFG))
    return _cache[(extractor, matcher)]


def _check(scene: Scene, extractor: str, matcher: str, heading: float, roll: float) -> int:
    ex, mt = _pipeline(extractor, matcher)
    pose, q = scene.query(heading, roll)
    fq, fr = scene.features(ex, (heading, roll)), scene.features(ex, 'ref')
    m = mt.match(fq, fr)
    good = count_correct(scene, pose, q, fq, fr, m)
    print(f"{scene.refmap.name}: {extractor}+{matcher} heading {heading} roll {roll}: "
          f"{good} correct of {len(m)} matches ({len(fq)}/{len(fr)} keypoints)")
    return good


def test_reference_render_sanity(scene):
    assert scene.ref.valid_fraction > 0.99
    # the ground truth itself: reference pixels' own xyz project back onto themselves
    uu, vv = np.meshgrid(np.linspace(20, 620, 10), np.linspace(20, 460, 8))
    uv = np.stack([uu.ravel(), vv.ravel()], axis=1) + 0.37   # sub-pixel
    X = _bilinear(scene.ref.xyz, uv)
    ok = np.all(np.isfinite(X), axis=1)
    assert ok.mean() > 0.8   # only depth edges (roof outlines) are dropped
    back, front = scene.ref_pose.project(X[ok], CAMERA)
    assert np.all(front) and np.max(np.abs(back - uv[ok])) < 0.1


@pytest.mark.models
@pytest.mark.parametrize('heading, roll', ROTATIONS)
def test_xfeat_lighterglue(scene, heading, roll):
    _models('xfeat_2048', 'lighterglue')
    assert _check(scene, 'xfeat', 'lighterglue', heading, roll) >= NEEDED


@pytest.mark.models
@pytest.mark.parametrize('heading, roll', [(0, 0), (45, 0), (20, 25)])  # ~10 s a pair on 2 cores
def test_aliked_lightglue(scene, heading, roll):
    aliked = _aliked_for_lightglue()
    assert _check(scene, aliked, 'lightglue', heading, roll) >= NEEDED


@pytest.mark.parametrize('heading, roll', ROTATIONS + [(90, 0), (180, 0)])
def test_sift(scene, heading, roll):
    assert _check(scene, 'sift', 'ratio', heading, roll) >= NEEDED
