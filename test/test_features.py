"""Local features and matchers: classical parts always; ONNX parts when models/ is exported.

The numpy matchers on hand-made descriptors are in test_matchers.py.
"""
from __future__ import annotations

import dataclasses

import cv2
import numpy as np
import pytest
from helpers import descriptor_features as _feats

from anyvisloc_ros import catalog
from anyvisloc_ros.config import ConfigError, LocalizerConfig, build_config
from anyvisloc_ros.core import features as F
from anyvisloc_ros.core.features import FeatureConfig, Features, create_extractor, create_matcher, registry
from anyvisloc_ros.tools.bench.benchkit import procedural_texture


@pytest.fixture(scope='module')
def texture() -> np.ndarray:
    return procedural_texture(640, 480, seed=3)


def rotated(image: np.ndarray, angle_deg: float, scale: float = 1.0):
    """Rotated copy about the centre and the 2x3 map from original to rotated pixels."""
    h, w = image.shape[:2]
    M = cv2.getRotationMatrix2D(((w - 1) / 2, (h - 1) / 2), angle_deg, scale)
    return cv2.warpAffine(image, M, (w, h)), M


def correct_matches(a: Features, b: Features, m: F.Matches, M: np.ndarray, tol: float = 3.0) -> int:
    pa, pb = m.points(a, b)
    pred = pa @ M[:, :2].T + M[:, 2]
    return int(np.sum(np.linalg.norm(pred - pb, axis=1) < tol))


# --------------------------------------------------------------------------------------------
# validate_image


def test_validate_image_accepts_rgb_and_grayscale(texture):
    out = F.validate_image(texture)
    assert out.dtype == np.uint8 and out.shape == texture.shape
    gray = texture[:, :, 0]
    g3 = F.validate_image(gray)
    assert g3.shape == (*gray.shape, 3) and np.array_equal(g3[:, :, 2], gray)
    assert F.validate_image(gray[:, :, None]).shape == (*gray.shape, 3)
    strided = texture[:, ::2]  # a view: not C-contiguous
    assert not strided.flags['C_CONTIGUOUS']
    fixed = F.validate_image(strided)
    assert fixed.flags['C_CONTIGUOUS'] and np.array_equal(fixed, strided)


@pytest.mark.parametrize('bad, words', [
    (np.zeros((64, 64, 3), np.float32), 'uint8'),
    (np.zeros((64, 64, 4), np.uint8), '4 channels'),
    (np.zeros((64, 64, 2), np.uint8), 'shape'),
    (np.zeros((0, 0, 3), np.uint8), 'empty'),
    (np.zeros((16, 64, 3), np.uint8), 'too small'),
    (None, 'None'),
])
def test_validate_image_errors(bad, words):
    with pytest.raises(ValueError, match=words):
        F.validate_image(bad)


def test_extractors_reject_bad_images():
    with pytest.raises(ValueError, match='uint8'):
        create_extractor('sift').extract(np.zeros((100, 100, 3), np.float64))
    with pytest.raises(ValueError, match='too small'):
        create_extractor('orb').extract(np.zeros((20, 20, 3), np.uint8))


def test_unknown_names_are_refused():
    with pytest.raises(ValueError, match="unknown extractor 'superpoint'; choose one of xfeat, aliked_n16rot, "
                                         "aliked_t16, sift, orb"):
        create_extractor('superpoint')
    with pytest.raises(ValueError, match="unknown matcher 'nn'; choose one of mnn, lighterglue, lightglue, ratio, "
                                         "hamming"):
        create_matcher('nn')


def test_registry_covers_the_catalog_and_the_config():
    assert list(registry.EXTRACTORS) == list(catalog.EXTRACTORS)
    assert list(registry.MATCHERS) == list(catalog.MATCHERS)
    fields = {f.name: f.metadata for f in dataclasses.fields(LocalizerConfig)}
    assert fields['extractor']['choices'] == ('xfeat', 'aliked_n16rot', 'aliked_t16', 'sift', 'orb')
    assert fields['matcher']['choices'] == ('mnn', 'lighterglue', 'lightglue', 'ratio', 'hamming')
    assert fields['refine_matcher']['choices'] == ('', 'lighterglue', 'lightglue')
    assert fields['matcher']['doc'] == ("Matcher: mnn, lighterglue (xfeat), lightglue (aliked), ratio (sift), "
                                        "hamming (orb).")
    # every catalog pairing is accepted by the config, every other one refused
    for m, entry in catalog.MATCHERS.items():
        for e in catalog.EXTRACTORS:
            layer = {'localizer': {'extractor': e, 'matcher': m}}
            if e in entry.takes:
                assert build_config(layer).localizer.matcher == m
            else:
                with pytest.raises(ConfigError, match=f"{m!r} cannot match {e!r} features"):
                    build_config(layer)


@pytest.mark.parametrize('matcher', ['mnn', 'ratio', 'hamming'])
def test_classical_matchers_take_what_the_catalog_pairs_them_with(texture, matcher):
    """A matcher accepts features of each extractor the catalog pairs it with (ONNX ones: by kind)."""
    m = create_matcher(matcher)
    assert m.name == matcher
    taken = [e for e in ('sift', 'orb') if e in catalog.MATCHERS[matcher].takes]
    refused = [e for e in ('sift', 'orb') if e not in taken]
    assert len(taken) == len(refused) == 1
    for e in taken:
        f = create_extractor(e, FeatureConfig(top_k=300)).extract(texture)
        assert len(m.match(f, f)) > 100
    for e in refused:
        f = create_extractor(e, FeatureConfig(top_k=300)).extract(texture)
        with pytest.raises(ValueError, match=matcher):
            m.match(f, f)


def test_matcher_alias_and_extractor_models_by_name():
    assert catalog.MATCHER_ALIASES == {'aliked_lightglue': 'lightglue'}
    assert registry.MATCHERS['lightglue'] is not registry.MATCHERS['lighterglue']
    assert catalog.MATCHERS['lightglue'].model == 'aliked_lightglue'
    assert create_extractor(' SIFT ').name == 'sift'
    assert create_matcher('Ratio').name == 'ratio'


# --------------------------------------------------------------------------------------------
# bucketing and preprocessing


def test_bucketing_keeps_input_shapes_few():
    rng = np.random.default_rng(0)
    shapes = set()
    for _ in range(200):
        w, h = int(rng.integers(300, 1400)), int(rng.integers(200, 1100))
        prep = F.prepare(np.zeros((h, w, 3), np.uint8), max_size=1024)
        H, W = prep.canvas.shape[:2]
        assert H % 32 == 0 and W % 32 == 0
        cw, ch = prep.content_size
        assert cw <= W and ch <= H and max(cw, ch) <= 1024
        shapes.add((H, W))
    # 200 random sizes collapse onto a handful of canvases (<= 6 x 6 possible below 1024)
    assert len(shapes) <= 36
    assert F.bucket_side(480) == 512 and F.bucket_side(640) == 640 and F.bucket_side(5000) == 5120


def test_prepare_maps_back_to_original_pixels():
    img = np.zeros((768, 1024, 3), np.uint8)
    prep = F.prepare(img, max_size=512)
    assert prep.content_size == (512, 384) and prep.canvas.shape[:2] == (384, 512)
    # pixel-centre convention: resized pixel centre 0 is the centre of original pixels 0 and 1
    back = prep.to_original(np.array([[0.0, 0.0], [511.0, 383.0]]))
    np.testing.assert_allclose(back, [[0.5, 0.5], [1022.5, 766.5]], atol=1e-4)
    inside = prep.inside(np.array([[10.0, 10.0], [600.0, 10.0], [10.0, 390.0]], np.float32))
    assert inside.tolist() == [True, False, False]


def test_features_validate_lengths():
    with pytest.raises(ValueError, match='3 keypoints but 2 scores'):
        Features(np.zeros((3, 2)), np.zeros(2), np.zeros((3, 8)), (10, 10), 'x')


# --------------------------------------------------------------------------------------------
# SIFT and ORB on real pixels


@pytest.mark.parametrize('extractor, matcher, angle, needed', [
    ('sift', 'ratio', 30, 200),
    ('sift', 'ratio', 180, 200),
    ('orb', 'hamming', 30, 200),
    ('orb', 'hamming', 180, 200),
])
def test_classical_match_rotated_copy(texture, extractor, matcher, angle, needed):
    ex, mt = create_extractor(extractor), create_matcher(matcher)
    a = ex.extract(texture)
    rot, M = rotated(texture, angle)
    b = ex.extract(rot)
    assert a.kind == extractor and len(a) > needed and len(b) > needed
    m = mt.match(a, b)
    good = correct_matches(a, b, m, M)
    assert good >= needed, f"{extractor}+{matcher} at {angle} deg: {good} correct of {len(m)}"
    assert good >= 0.8 * len(m)


def test_rootsift_descriptors_are_unit_and_nonnegative(texture):
    f = create_extractor('sift').extract(texture)
    assert f.descriptors.dtype == np.float32 and f.dim == 128
    np.testing.assert_allclose(np.linalg.norm(f.descriptors, axis=1), 1.0, atol=1e-5)
    assert f.descriptors.min() >= 0
    w, h = f.image_size
    assert (w, h) == (640, 480)
    assert np.all((f.keypoints >= -0.5) & (f.keypoints <= [w - 0.5, h - 0.5]))


def test_orb_top_k_is_respected(texture):
    f = create_extractor('orb', FeatureConfig(top_k=500)).extract(texture)
    assert 0 < len(f) <= 500 and f.descriptors.dtype == np.uint8 and f.dim == 32


def _scale_back_agreement(name: str, cfg_small: FeatureConfig, cfg_big: FeatureConfig, img: np.ndarray,
                          tol: float) -> float:
    """Fraction of keypoints from ``img`` that reappear within ``tol`` px when the extractor sees a
    2x-enlarged copy and is told to resize it back down (max_size).  The 2x copy is made of exact
    2x2 blocks, so the extractor's internal downscale reproduces ``img`` bit for bit."""
    big = cv2.resize(img, None, fx=2, fy=2, interpolation=cv2.INTER_NEAREST)  # exact 2x2 blocks
    a = create_extractor(name, cfg_small).extract(img)
    b = create_extractor(name, cfg_big).extract(big)
    assert b.image_size == (2 * img.shape[1], 2 * img.shape[0])
    b_in_small = (b.keypoints + 0.5) / 2.0 - 0.5
    d = np.linalg.norm(a.keypoints[:, None] - b_in_small[None], axis=2).min(axis=1)
    return float(np.mean(d < tol))


def test_keypoints_scale_back_to_original_pixels_sift(texture):
    img = texture[:384, :512]
    # tight: a half-pixel slip in the pixel-centre convention would be 0.25 px here
    frac = _scale_back_agreement('sift', FeatureConfig(max_size=None), FeatureConfig(max_size=512), img, 0.05)
    assert frac > 0.95


# --------------------------------------------------------------------------------------------
# ONNX models (skip when they have not been exported)


def _manifest():
    try:
        from anyvisloc_ros.core import onnx_models
    except ImportError as e:
        pytest.skip(f"core.onnx_models not available: {e}")
    try:
        return onnx_models.load_manifest()
    except Exception as e:  # ModelError / FileNotFoundError: nothing exported
        pytest.skip(f"no exported models (run `anyvisloc export-models`): {str(e).splitlines()[0]}")


def _need(name: str):
    specs = _manifest()
    if name not in specs:
        pytest.skip(f"model '{name}' is not in models/manifest.json")
    return specs[name]


@pytest.mark.models
def test_missing_model_says_how_to_export(tmp_path):
    try:
        from anyvisloc_ros.core.onnx_models import ModelError
    except ImportError as e:
        pytest.skip(f"core.onnx_models not available: {e}")
    with pytest.raises(ModelError, match='export-models'):
        create_extractor('xfeat', FeatureConfig(models_dir=tmp_path))


EXTRACTOR_MODELS = [('xfeat', 2048, 'xfeat_2048', 64), ('xfeat', 4096, 'xfeat_4096', 64),
                    ('aliked_n16rot', None, 'aliked_n16rot', 128), ('aliked_t16', None, 'aliked_t16', 64)]


@pytest.mark.models
@pytest.mark.parametrize('name, top_k, model, dim', EXTRACTOR_MODELS)
def test_onnx_extractor_outputs_are_sane(texture, name, top_k, model, dim):
    _need(model)
    ex = create_extractor(name, FeatureConfig(top_k=top_k, threads=2))
    f = ex.extract(texture)
    assert ex.name == model
    assert 500 < len(f) <= (top_k or 100_000)
    assert f.dim == dim
    assert f.descriptors.dtype == np.float32 and np.all(np.isfinite(f.descriptors))
    np.testing.assert_allclose(np.linalg.norm(f.descriptors, axis=1), 1.0, atol=1e-3)
    w, h = f.image_size
    assert (w, h) == (640, 480)
    assert np.all((f.keypoints >= -0.5) & (f.keypoints <= [w - 0.5, h - 0.5]))
    # 480 is padded to 512: no keypoint may come from the padding rows
    assert f.keypoints[:, 1].max() < 480


@pytest.mark.models
def test_onnx_keypoints_scale_back_to_original_pixels(texture):
    _need('xfeat_4096')
    img = texture[:384, :512]
    frac = _scale_back_agreement('xfeat', FeatureConfig(max_size=None, threads=2),
                                 FeatureConfig(max_size=512, threads=2), img, 0.05)
    assert frac > 0.9


@pytest.mark.models
def test_onnx_bucketing_bounds_session_shapes(texture):
    _need('xfeat_2048')
    ex = create_extractor('xfeat', FeatureConfig(top_k=2048, threads=2, max_size=640))
    for w, h in [(640, 480), (600, 470), (630, 420), (577, 455), (320, 240), (300, 230)]:
        f = ex.extract(np.ascontiguousarray(texture[:h, :w]))
        assert f.image_size == (w, h) and f.keypoints[:, 0].max() < w and f.keypoints[:, 1].max() < h
    # each image is enlarged until its longer side fills its bucket: two session shapes for six sizes
    assert ex.shapes_seen == {(1, 3, 512, 640), (1, 3, 384, 384)}


@pytest.mark.models
def test_onnx_small_low_contrast_image_keeps_its_keypoints(texture):
    """A small tile (low map levels are capped at the map's GSD) must not lose its keypoints to the
    canvas padding: XFeat instance-normalizes the whole canvas, and a black margin once cut a
    160-px, low-contrast crop to 132 keypoints against 1489 filled (regression)."""
    _need('xfeat_2048')
    ex = create_extractor('xfeat', FeatureConfig(top_k=2048, threads=2, max_size=None))
    crop = (texture[:160, :160].astype(np.float32) * 0.25 + 100).astype(np.uint8)
    filled = cv2.resize(crop, (256, 256), interpolation=cv2.INTER_CUBIC)   # the canvas, no padding
    n_small, n_filled = len(ex.extract(crop)), len(ex.extract(filled))
    assert n_filled > 500 and n_small >= 0.8 * n_filled


def test_prepare_fills_the_bucket_and_pads_by_reflection():
    img = np.random.default_rng(0).integers(1, 255, (160, 100, 3), dtype=np.uint8)
    prep = F.prepare(img, max_size=None)
    assert prep.canvas.shape[:2] == (256, 256) and prep.content_size == (160, 256)
    np.testing.assert_allclose(prep.scale, (1.6, 1.6))
    # the margin mirrors the content (no black band): column 160 + i is column 158 - i
    np.testing.assert_array_equal(prep.canvas[:, 160:], prep.canvas[:, 158:62:-1])
    np.testing.assert_allclose(prep.to_original(np.array([[-0.5, -0.5], [159.5, 255.5]])), [[-0.5, -0.5], [99.5, 159.5]])
    # never enlarged beyond max_size
    assert F.prepare(img, max_size=200).content_size == (125, 200)


@pytest.mark.parametrize('extractor, matcher, model', [
    ('xfeat', 'mnn', 'xfeat_2048'),
    ('xfeat', 'lighterglue', 'lighterglue'),
    ('aliked_n16rot', 'lightglue', 'aliked_lightglue'),
])
@pytest.mark.models
def test_onnx_matchers_match_rotated_copy(texture, extractor, matcher, model):
    _need(model)
    if extractor == 'xfeat':
        _need('xfeat_2048')
    else:
        _need(extractor)
    cfg = FeatureConfig(top_k=2048, threads=2)
    ex, mt = create_extractor(extractor, cfg), create_matcher(matcher, cfg)
    a = ex.extract(texture)
    rot, M = rotated(texture, 15, 0.9)
    b = ex.extract(rot)
    m = mt.match(a, b)
    good = correct_matches(a, b, m, M)
    assert good >= 200, f"{extractor}+{matcher}: {good} correct of {len(m)}"
    assert good >= 0.7 * len(m)
    assert np.all((m.idx[:, 0] < len(a)) & (m.idx[:, 1] < len(b)))
    assert len(np.unique(m.idx[:, 0])) == len(m) and len(np.unique(m.idx[:, 1])) == len(m)
    # LightGlue scores are match probabilities above its filter threshold; MNN's are cosines
    assert np.all((m.scores > getattr(mt, 'filter_threshold', -1.0)) & (m.scores <= 1.0 + 1e-6))


@pytest.mark.models
def test_lightglue_refuses_foreign_features(texture):
    _need('lighterglue')
    x = _feats(np.eye(64, dtype=np.float32)[:5], 'sift')
    with pytest.raises(ValueError, match='lighterglue'):
        create_matcher('lighterglue').match(x, x)


@pytest.mark.models
def test_lighterglue_keypoint_truncation_bounds_shapes(texture):
    _need('xfeat_2048')
    _need('lighterglue')
    cfg = FeatureConfig(top_k=2048, threads=2, match_multiple=256)
    ex, mt = create_extractor('xfeat', cfg), create_matcher('lighterglue', cfg)
    a = ex.extract(texture)
    b = ex.extract(rotated(texture, 10)[0]).subset(np.arange(1000))  # 1000 -> fed as 768
    m = mt.match(a, b)
    assert mt.shapes_seen == {(len(a) - len(a) % 256, 768)}
    # indices refer to the caller's features, not to the truncated copies
    assert len(m) > 100 and m.idx[:, 1].max() < 1000
    kept_b = np.sort(np.argsort(-b.scores, kind='stable')[:768])
    assert np.all(np.isin(m.idx[:, 1], kept_b))


@pytest.mark.models
@pytest.mark.parametrize('name', ['xfeat', 'aliked_n16rot'])
def test_blank_image_gives_empty_features(name):
    """A blank tile (no-data border, water) must give empty features, not an exception."""
    from anyvisloc_ros.core.onnx_models import ModelError
    try:
        ext = create_extractor(name, FeatureConfig(max_size=None, top_k=2048))
    except ModelError as e:
        pytest.skip(f"{e}")
    f = ext.extract(np.zeros((256, 256, 3), np.uint8))
    assert f.descriptors.ndim == 2 and len(f.descriptors) == len(f.keypoints)
