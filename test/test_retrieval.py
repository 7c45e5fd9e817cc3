"""Global descriptors and gallery search."""
from __future__ import annotations

import time
from types import SimpleNamespace

import cv2
import numpy as np
import pytest

from anyvisloc_ros.core import retrieval as R
from anyvisloc_ros.tools.bench.benchkit import procedural_texture


def unit_rows(n: int, d: int, seed: int = 0) -> np.ndarray:
    x = np.random.default_rng(seed).normal(size=(n, d)).astype(np.float32)
    return x / np.linalg.norm(x, axis=1, keepdims=True)


# --------------------------------------------------------------------------------------------
# search


def test_search_matches_brute_force():
    db = unit_rows(10_000, 256, seed=1)
    q = db[1234] + 0.3 * unit_rows(1, 256, seed=2)[0]
    q /= np.linalg.norm(q)
    idx, sims = R.search(q, db, 10)
    ref = np.argsort(-(db @ q), kind='stable')[:10]
    assert idx.dtype == np.int64 and sims.dtype == np.float32
    assert idx[0] == 1234
    assert np.array_equal(idx, ref)
    assert np.all(np.diff(sims) <= 0)
    np.testing.assert_allclose(sims, db[idx] @ q, rtol=1e-5)


def test_search_edge_cases():
    db = unit_rows(5, 8)
    idx, sims = R.search(db[3], db, 50)  # k > N: everything, best first
    assert len(idx) == 5 and idx[0] == 3 and sorted(idx.tolist()) == [0, 1, 2, 3, 4]
    idx, _ = R.search(db[2], db, 1)
    assert idx.tolist() == [2]
    idx, sims = R.search(db[0], np.zeros((0, 8), np.float32), 3)
    assert idx.shape == (0,) and sims.shape == (0,)
    with pytest.raises(ValueError, match='query has 4 dims but db has 8'):
        R.search(np.ones(4), db, 2)
    with pytest.raises(ValueError, match='k must be'):
        R.search(db[0], db, 0)
    with pytest.raises(ValueError, match=r'\(N, D\)'):
        R.search(db[0], db[0], 1)


def test_search_10k_is_quick():
    # Not a timing assertion on a shared machine: a loose sanity bound that catches an O(N log N)
    # sort or a Python loop sneaking in (those take > 100 ms), printed for the record.
    db = unit_rows(10_000, 1280, seed=3)
    q = db[7]
    R.search(q, db, 5)
    t0 = time.perf_counter()
    for _ in range(20):
        idx, _ = R.search(q, db, 5)
    ms = (time.perf_counter() - t0) / 20 * 1e3
    print(f"search 10,000 x 1280, k=5: {ms:.2f} ms")
    assert idx[0] == 7
    assert ms < 200


# --------------------------------------------------------------------------------------------
# VLAD aggregation and codebook


def test_vlad_aggregate_hand_made():
    c = np.eye(4, dtype=np.float32)                    # 4 centroids in 4-D
    # two descriptors near centroid 0, one near centroid 2
    x = np.array([[1, 0.1, 0, 0], [1, 0.3, 0, 0], [0, 0, 1, -0.2]], np.float32)
    v = R.vlad_aggregate(x, c)
    assert v.shape == (16,) and abs(np.linalg.norm(v) - 1) < 1e-5
    blocks = v.reshape(4, 4)
    assert np.all(blocks[1] == 0) and np.all(blocks[3] == 0)   # empty clusters stay empty
    # residuals of cluster 0: (0, 0.4, 0, 0) summed -> after intra-norm and signed sqrt, the
    # block is (0, 1, 0, 0)/sqrt(2) once the two non-empty blocks are L2-normalized together
    np.testing.assert_allclose(blocks[0], [0, 1 / np.sqrt(2), 0, 0], atol=1e-6)
    np.testing.assert_allclose(blocks[2], [0, 0, 0, -1 / np.sqrt(2)], atol=1e-6)
    # weights scale a cluster's residual but intra-normalization removes the scale
    np.testing.assert_allclose(R.vlad_aggregate(x, c, np.array([2.0, 2.0, 0.5])), v, atol=1e-6)
    assert np.all(R.vlad_aggregate(np.zeros((0, 4)), c) == 0)


def test_vlad_codebook_roundtrip_and_fingerprint():
    cb = R.VladCodebook(unit_rows(8, 64))
    arrays = cb.to_arrays()
    assert set(arrays) == {'vlad_centroids'}
    back = R.VladCodebook.from_arrays(arrays)
    assert np.array_equal(back.centroids, cb.centroids) and back.fingerprint == cb.fingerprint
    assert (back.k, back.dim) == (8, 64)
    other = R.VladCodebook(unit_rows(8, 64, seed=5))
    assert other.fingerprint != cb.fingerprint
    with pytest.raises(ValueError, match='vlad_centroids'):
        R.VladCodebook.from_arrays({})
    with pytest.raises(ValueError, match='finite'):
        R.VladCodebook(np.full((4, 3), np.nan))


# --------------------------------------------------------------------------------------------
# preprocessing of global models (from the manifest's declared values)


def test_global_preprocess_normalizes_as_declared():
    spec = SimpleNamespace(name='user_vpr', preprocess={
        'input_size': [64, 96], 'mean': [0.5, 0.25, 0.0], 'std': [0.5, 0.25, 1.0], 'colour': 'bgr'})
    pp = R.GlobalPreprocess.from_spec(spec)
    img = np.zeros((200, 300, 3), np.uint8)
    img[..., 0] = 255  # pure red
    x = pp(img)
    assert x.shape == (1, 3, 64, 96) and x.dtype == np.float32
    # BGR: channel 0 is blue (0) -> (0 - 0.5)/0.5 = -1; channel 2 is red (1) -> (1 - 0)/1 = 1
    np.testing.assert_allclose(x[0, 0], -1.0, atol=1e-6)
    np.testing.assert_allclose(x[0, 1], -1.0, atol=1e-6)
    np.testing.assert_allclose(x[0, 2], 1.0, atol=1e-6)
    # ImageNet statistics on the 0-255 scale (no declared scale) give the same tensor as the
    # [0, 1] statistics with the exporter's explicit scale 1/255
    grey = np.full((32, 32, 3), 200, np.uint8)
    pp255 = R.GlobalPreprocess.from_spec(SimpleNamespace(name='m', preprocess={
        'input_size': [32, 32], 'mean': [123.675, 116.28, 103.53], 'std': [58.395, 57.12, 57.375]}))
    pp01 = R.GlobalPreprocess.from_spec(SimpleNamespace(name='m', preprocess={
        'input_size': [32, 32], 'scale': 1 / 255, 'color': 'rgb',
        'mean': [0.485, 0.456, 0.406], 'std': [0.229, 0.224, 0.225]}))
    assert pp255.scale == 1.0 and pp01.colour == 'rgb'
    np.testing.assert_allclose(pp255(grey), pp01(grey), atol=1e-4)
    np.testing.assert_allclose(pp01(grey)[0, 0, 0, 0], (200 / 255 - 0.485) / 0.229, atol=1e-5)


def test_global_preprocess_errors_name_the_model():
    with pytest.raises(ValueError, match="'bad'.*input_size"):
        R.GlobalPreprocess.from_spec(SimpleNamespace(name='bad', preprocess={'mean': [0, 0, 0]}))
    with pytest.raises(ValueError, match='colour'):
        R.GlobalPreprocess.from_spec(SimpleNamespace(name='bad', preprocess={'input_size': [32, 32], 'colour': 'hsv'}))


def test_retrieval_config_checks():
    with pytest.raises(ValueError, match='multiples of 32'):
        R.RetrievalConfig(vlad_input_size=(100, 100))
    with pytest.raises(ValueError, match='vlad_clusters'):
        R.RetrievalConfig(vlad_clusters=1)


# --------------------------------------------------------------------------------------------
# ONNX descriptors (skip when models/ has not been exported)


def _need(name: str):
    try:
        from anyvisloc_ros.core import onnx_models
    except ImportError as e:
        pytest.skip(f"core.onnx_models not available: {e}")
    try:
        specs = onnx_models.load_manifest()
    except Exception as e:
        pytest.skip(f"no exported models (run `anyvisloc export-models`): {str(e).splitlines()[0]}")
    if name not in specs:
        pytest.skip(f"model '{name}' is not in models/manifest.json")
    return specs[name]


@pytest.fixture(scope='module')
def tiles():
    """16 gallery tiles (256 px) cut from one map, and queries: 4 of them, rotated 8 deg, darker."""
    big = procedural_texture(1024, 1024, seed=11)
    tiles = [big[r:r + 256, c:c + 256].copy() for r in range(0, 1024, 256) for c in range(0, 1024, 256)]
    queries = {}
    for i in (0, 5, 10, 15):
        M = cv2.getRotationMatrix2D((127.5, 127.5), 8, 1.05)
        q = cv2.warpAffine(tiles[i], M, (256, 256), borderMode=cv2.BORDER_REFLECT)
        queries[i] = np.clip(q.astype(np.float32) * 0.85, 0, 255).astype(np.uint8)
    return tiles, queries


def _recall_at_1(desc: R.GlobalDescriptor, tiles, queries) -> float:
    db = desc.describe_batch(tiles)
    assert db.shape == (len(tiles), desc.dim) and db.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(db, axis=1), 1.0, atol=1e-4)
    hits = [R.search(desc.describe(q), db, 1)[0][0] == i for i, q in queries.items()]
    return float(np.mean(hits))


@pytest.mark.models
def test_effnet_gem_descriptor(tiles):
    _need('effnet_lite0_gem')
    d = R.create_descriptor('effnet_gem', R.RetrievalConfig(threads=2))
    assert d.dim > 0 and d.model_id.startswith('effnet_lite0_gem')
    t, q = tiles
    a, b = d.describe(t[0]), d.describe(t[0])
    assert a.shape == (d.dim,) and np.array_equal(a, b)
    assert _recall_at_1(d, t, q) >= 0.75


@pytest.mark.models
def test_vlad_descriptor_fits_codebook_and_retrieves(tiles):
    _need('xfeat_dense')
    t, q = tiles
    d = R.create_descriptor('vlad', R.RetrievalConfig(threads=2, vlad_clusters=16, vlad_input_size=(256, 256)))
    with pytest.raises(RuntimeError, match='codebook'):
        d.describe(t[0])
    unfitted_id = d.model_id
    cb = d.fit(t)
    assert cb.k == 16 and cb.dim == 64 and d.dim == 16 * 64
    assert d.model_id != unfitted_id and cb.fingerprint in d.model_id
    assert _recall_at_1(d, t, q) >= 0.75
    # a restored codebook gives the same descriptors
    d2 = R.create_descriptor('vlad', R.RetrievalConfig(threads=2, vlad_clusters=16, vlad_input_size=(256, 256)),
                             codebook=R.VladCodebook.from_arrays(cb.to_arrays()))
    np.testing.assert_allclose(d2.describe(t[3]), d.describe(t[3]), atol=1e-6)


@pytest.mark.models
def test_any_manifest_global_model_plugs_in():
    # every 'global' entry of the manifest must work through the same factory
    try:
        from anyvisloc_ros.core import onnx_models
        specs = onnx_models.load_manifest()
    except Exception as e:
        pytest.skip(f"no exported models: {str(e).splitlines()[0]}")
    names = [n for n, s in specs.items() if getattr(s, 'kind', '') == 'global']
    if not names:
        pytest.skip("no global model in the manifest")
    img = procedural_texture(300, 200, seed=1)
    for n in names:
        d = R.create_descriptor(n, R.RetrievalConfig(threads=2))
        v = d.describe(img)
        assert v.shape == (d.dim,) and abs(float(np.linalg.norm(v)) - 1.0) < 1e-4


def test_unknown_global_model_raises_model_error(tmp_path):
    try:
        from anyvisloc_ros.core.onnx_models import ModelError
    except ImportError as e:
        pytest.skip(f"core.onnx_models not available: {e}")
    with pytest.raises(ModelError, match='export-models'):
        R.create_descriptor('effnet_gem', R.RetrievalConfig(models_dir=tmp_path))
