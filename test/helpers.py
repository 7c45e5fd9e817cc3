"""Shared test helpers (not a test module)."""
from __future__ import annotations

import json

import cv2
import numpy as np
import pytest


class ManualClock:
    """A clock for the session that stands at ``t`` until the test moves it."""

    def __init__(self, t=100.0):
        self.t = t

    def __call__(self):
        return self.t


class StubDescriptor:
    """A global descriptor of which the session reads only the model id (to match a gallery's)."""

    model_id = 'effnet:1234'


class ThumbnailDescriptor:
    """Global descriptor for tests: the image in grey, area-resized to side x side, zero-mean, L2-normalized."""

    name = 'thumbnail'

    def __init__(self, side: int = 16, model_id: str | None = None):
        self.side = side
        self.dim = side * side
        self.model_id = model_id or f"thumbnail:{side}"
        self.calls = 0   # images described, to tell a cache load from a rebuild

    def describe(self, image: np.ndarray) -> np.ndarray:
        self.calls += 1
        g = cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_RGB2GRAY)
        v = cv2.resize(g, (self.side, self.side), interpolation=cv2.INTER_AREA).astype(np.float32).ravel()
        v -= v.mean()
        return v / max(float(np.linalg.norm(v)), 1e-6)

    def describe_batch(self, images) -> np.ndarray:
        if not len(images):
            return np.zeros((0, self.dim), np.float32)
        return np.stack([self.describe(im) for im in images])


def require_global_descriptor():
    """Skip the test unless the exported global descriptor model (effnet_lite0_gem) is in the manifest."""
    from anyvisloc_ros.core.onnx_models import ModelError, load_manifest

    try:
        if 'effnet_lite0_gem' not in load_manifest():
            raise ModelError('no effnet_lite0_gem in the manifest')
    except ModelError as e:
        pytest.skip(f"the global descriptor model is missing ({e}); run `anyvisloc export-models`")


def town_bag(root):
    """A small generated town, 4 rendered views of it and their replayed bag under ``root``
    -> (root, scene, bag, views).  Skips when the global descriptor model is not exported."""
    from anyvisloc_ros.data.maps import open_anyvisloc
    from anyvisloc_ros.data.synthetic.town import TownSpec, generate_town
    from anyvisloc_ros.data.synthetic.views import ViewSamplingConfig, render_views, sample_views
    from anyvisloc_ros.tools.replay.writer import ReplayOptions, replay

    require_global_descriptor()
    scene = generate_town(TownSpec(seed=4, size_px=800, gsd=0.5, dsm_gsd=1.0), root / 'scene')
    refmap = open_anyvisloc(scene, 'aerial')
    views = sample_views(refmap, ViewSamplingConfig(n=4, seed=3, altitude_range=(100.0, 140.0),
                                                    pitch_range=(60.0, 90.0), width=480, height=360))
    samples = root / 'views'
    render_views(refmap, views, samples, 'L01', progress=False)
    (samples / 'source.json').write_text(json.dumps({'scene': str(scene), 'mode': 'aerial'}))
    bag = root / 'bag'
    replay([samples], bag, ReplayOptions(jpeg_quality=90, progress=False))
    return root, scene, bag, views


def descriptor_features(desc, kind: str = 'xfeat'):
    """Features with the given descriptors at dummy keypoints: for tests of the matchers alone."""
    from anyvisloc_ros.core.features import Features
    n = len(desc)
    return Features(np.zeros((n, 2)), np.ones(n), desc, (100, 100), kind)
