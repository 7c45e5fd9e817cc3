"""The exported ONNX models and their run-time loader (core/onnx_models.py).

These run after `make test` exported the models (`anyvisloc export-models`); without a
manifest they skip and say so.
"""
from __future__ import annotations

import json
import logging
import shutil
import time
from pathlib import Path

import numpy as np
import pytest

from anyvisloc_ros.core import onnx_models as om
from anyvisloc_ros.core import onnx_session as osn
from anyvisloc_ros.tools.export import models as em

MODELS_DIR = om.default_models_dir()
pytestmark = pytest.mark.skipif(
    not (MODELS_DIR / om.MANIFEST_NAME).is_file(),
    reason=f'no exported models at {MODELS_DIR} (run `anyvisloc export-models`, as `make test` does)')


@pytest.fixture(scope='module')
def specs() -> dict[str, om.ModelSpec]:
    return om.load_manifest(MODELS_DIR)


def textured(h: int, w: int, seed: int = 3) -> np.ndarray:
    """RGB float32 [1,3,H,W] in [0,1]: smooth noise plus rectangles (detectors need corners)."""
    rng = np.random.default_rng(seed)
    import cv2
    img = np.zeros((h, w, 3), np.float32)
    for cell, amp in ((32, 1.0), (8, 0.5), (2, 0.25)):
        small = rng.random((h // cell + 1, w // cell + 1, 3), dtype=np.float32)
        img += amp * cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC)
    img = (img - img.min()) / (img.max() - img.min())
    for _ in range(60):
        y, x = rng.integers(0, h - 8), rng.integers(0, w - 8)
        img[y:y + rng.integers(4, 40), x:x + rng.integers(4, 40)] = rng.random(3)
    return np.ascontiguousarray(img.transpose(2, 0, 1)[None])


def shifted_pair(h: int, w: int, dx: int = 12, dy: int = 7) -> tuple[np.ndarray, np.ndarray]:
    """Two crops of one image; a point at a-pixel q is at b-pixel q - (dx, dy)."""
    big = textured(h + dy, w + dx)
    return (np.ascontiguousarray(big[:, :, :h, :w]),
            np.ascontiguousarray(big[:, :, dy:dy + h, dx:dx + w]))


def copy_manifest(tmp_path: Path, edit) -> Path:
    """A tmp models folder whose manifest is edited by ``edit(data, tmp_path)``."""
    data = json.loads((MODELS_DIR / om.MANIFEST_NAME).read_text())
    edit(data, tmp_path)
    (tmp_path / om.MANIFEST_NAME).write_text(json.dumps(data))
    return tmp_path


# --------------------------------------------------------------------------- the real files
def test_manifest_lists_every_model_with_its_contract(specs):
    assert set(em.MODEL_NAMES) <= set(specs)
    for s in specs.values():
        assert em.within_bound(s.kind, s.max_abs_diff), s.name
        assert em.MAX_ABS_DIFF[s.kind] <= 1e-2, s.name
        assert s.opset == 17 and s.exporter in ('dynamo', 'torchscript'), s.name
        assert len(s.checked_shapes) >= 2, s.name
        if s.kind == 'extractor':
            assert [t.name for t in s.outputs] == ['keypoints', 'scores', 'descriptors']
            assert s.top_k and s.descriptor_dim == s.outputs[2].shape[1]
        if s.kind == 'matcher':
            assert specs[s.matcher_for].descriptor_dim == s.descriptor_dim
            assert 0 < s.filter_threshold < 1
    assert specs['effnet_lite0_gem'].preprocess.input_size is not None


def test_sha256_of_every_file_matches_the_manifest(specs):
    import hashlib
    for s in specs.values():
        assert hashlib.sha256(s.path.read_bytes()).hexdigest() == s.sha256, s.name


def _extract(model: osn.OnnxModel, img: np.ndarray) -> dict[str, np.ndarray]:
    out = model.run({'image': img})
    k, sc, d = out['keypoints'], out['scores'], out['descriptors']
    n = len(k)
    assert 50 < n <= model.spec.top_k
    assert k.shape == (n, 2) and sc.shape == (n,) and d.shape == (n, model.spec.descriptor_dim)
    h, w = img.shape[2:]
    assert (k >= 0).all() and (k[:, 0] <= w - 1).all() and (k[:, 1] <= h - 1).all()
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, atol=1e-4)
    return out


@pytest.mark.parametrize('name', ['xfeat_2048', 'xfeat_4096', 'aliked_t16', 'aliked_n16rot'])
def test_extractors_run_on_cpu(specs, name):
    model = osn.OnnxModel(specs[name], osn.SessionSettings(provider='cpu', threads=2))
    _extract(model, textured(256, 320))


@pytest.mark.parametrize('spin', [False, True])
def test_spin_setting_reaches_the_session_and_changes_no_output(specs, spin):
    img = textured(256, 320)
    model = osn.OnnxModel(specs['xfeat_2048'], osn.SessionSettings(threads=2, spin=spin))
    entry = model.session.get_session_options().get_session_config_entry('session.intra_op.allow_spinning')
    assert entry == ('1' if spin else '0')
    other = osn.OnnxModel(specs['xfeat_2048'], osn.SessionSettings(threads=2, spin=not spin))
    a, b = _extract(model, img), _extract(other, img)
    np.testing.assert_array_equal(a['keypoints'], b['keypoints'])


def test_flushing_denormals_reaches_the_session_and_changes_no_match(specs):
    """FTZ/DAZ (models.flush_denormals) is a speed setting only: LighterGlue's matches between two
    real XFeat views are the same with it on and off."""
    ext = osn.OnnxModel(specs['xfeat_2048'], osn.SessionSettings(threads=2))
    img_a, img_b = shifted_pair(256, 320)
    a, b = _extract(ext, img_a), _extract(ext, img_b)
    size = np.array([[320, 256]], np.float32)
    feed = {'kpts0': a['keypoints'][None], 'kpts1': b['keypoints'][None], 'desc0': a['descriptors'][None],
            'desc1': b['descriptors'][None], 'size0': size, 'size1': size}
    matches = {}
    for flush in (True, False):
        glue = osn.OnnxModel(specs['lighterglue'], osn.SessionSettings(threads=2, flush_denormals=flush))
        entry = glue.session.get_session_options().get_session_config_entry('session.set_denormal_as_zero')
        assert entry == ('1' if flush else '0')
        s = glue.run(feed)['log_assignment'][0, :-1, :-1]
        m0, m1 = s.argmax(1), s.argmax(0)
        i = np.arange(len(m0))
        keep = (m1[m0] == i) & (np.exp(s.max(1)) > specs['lighterglue'].filter_threshold)
        matches[flush] = set(zip(i[keep].tolist(), m0[keep].tolist()))
    assert len(matches[True]) > 50
    assert matches[True] == matches[False]
    # the flags stay on the models' threads: the caller's arithmetic keeps its subnormals
    tiny = np.array([1e-300]) * np.array([1e-10])
    assert tiny[0] > 0 and np.array([1e-310])[0] * 1.0 > 0


def test_a_forked_child_opens_and_runs_its_own_model(specs):
    """The models' one flushing thread does not survive a fork (synth renders in a forked pool):
    a child that opens a model gets a thread of its own instead of waiting on a dead one."""
    import os
    spec = specs['effnet_lite0_gem']
    x = np.zeros((1, 3, *spec.input('image').shape[2:]), np.float32)
    assert osn.OnnxModel(spec, osn.SessionSettings(threads=1)).run({'image': x})['descriptor'].shape == (1, 1280)
    pid = os.fork()
    if pid == 0:   # the child reports by exit status only
        try:
            ok = osn.OnnxModel(spec, osn.SessionSettings(threads=1)).run({'image': x})['descriptor'].shape == (1, 1280)
        finally:
            os._exit(0 if locals().get('ok') else 1)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        done, status = os.waitpid(pid, os.WNOHANG)
        if done:
            break
        time.sleep(0.1)
    else:
        os.kill(pid, 9)
        os.waitpid(pid, 0)
        pytest.fail('the forked child hung opening or running a model')
    assert os.waitstatus_to_exitcode(status) == 0


@pytest.mark.parametrize('name', ['lighterglue', 'aliked_lightglue'])
def test_matchers_find_the_shift_between_two_views(specs, name):
    """Real extractor + matcher on a shifted copy: mutual matches must carry the shift."""
    spec = specs[name]
    ext = osn.OnnxModel(specs[spec.matcher_for], osn.SessionSettings(threads=2))
    img_a, img_b = shifted_pair(256, 320)
    a, b = _extract(ext, img_a), _extract(ext, img_b)
    a = {k: v[:768] for k, v in a.items()}
    b = {k: v[:700] for k, v in b.items()}
    size = np.array([[320, 256]], np.float32)
    la = osn.OnnxModel(spec, osn.SessionSettings(threads=2)).run({
        'kpts0': a['keypoints'][None], 'kpts1': b['keypoints'][None],
        'desc0': a['descriptors'][None], 'desc1': b['descriptors'][None],
        'size0': size, 'size1': size})['log_assignment']
    assert la.shape == (1, len(a['keypoints']) + 1, len(b['keypoints']) + 1)
    s = la[0, :-1, :-1]
    m0, m1 = s.argmax(1), s.argmax(0)
    i = np.arange(len(m0))
    keep = (m1[m0] == i) & (np.exp(s.max(1)) > spec.filter_threshold)
    flow = b['keypoints'][m0[keep]] - a['keypoints'][i[keep]]
    good = np.linalg.norm(flow - [-12, -7], axis=1) < 1.5
    assert keep.sum() > 50 and good.mean() > 0.9


def test_dense_and_global_models_run_on_cpu(specs):
    dense = osn.OnnxModel(specs['xfeat_dense'], osn.SessionSettings(threads=2)).run({'image': textured(256, 320)})
    assert dense['features'].shape == (1, 64, 32, 40) and dense['reliability'].shape == (1, 1, 32, 40)
    np.testing.assert_allclose(np.linalg.norm(dense['features'], axis=1), 1.0, atol=1e-4)

    spec = specs['effnet_lite0_gem']
    h, w = spec.preprocess.input_size
    g = osn.OnnxModel(spec, osn.SessionSettings(threads=2))
    mean = np.array(spec.preprocess.mean, np.float32).reshape(1, 3, 1, 1)
    std = np.array(spec.preprocess.std, np.float32).reshape(1, 3, 1, 1)
    img, moved = shifted_pair(h, w, 3, 2)
    d0 = g.run({'image': (img - mean) / std})['descriptor']
    d1 = g.run({'image': (moved - mean) / std})['descriptor']
    d2 = g.run({'image': (textured(h, w, seed=9) - mean) / std})['descriptor']
    assert d0.shape == (1, spec.descriptor_dim)
    np.testing.assert_allclose(np.linalg.norm(d0), 1.0, atol=1e-4)
    # a global descriptor: a slightly moved view is closer than another scene
    assert float((d0 @ d1.T)[0, 0]) > float((d0 @ d2.T)[0, 0])


def test_run_validates_feeds(specs):
    model = osn.OnnxModel(specs['xfeat_dense'], osn.SessionSettings(threads=1))
    img = textured(64, 96)
    with pytest.raises(ValueError, match='float32'):
        model.run({'image': img.astype(np.float64)})
    with pytest.raises(ValueError, match='shape'):
        model.run({'image': img[0]})
    with pytest.raises(ValueError, match='multiples of 32'):
        model.run({'image': np.zeros((1, 3, 64, 80), np.float32)})
    with pytest.raises(ValueError, match='takes inputs'):
        model.run({'img': img})


# --------------------------------------------------------------------------- broken setups
def test_missing_manifest_says_how_to_fix(tmp_path):
    with pytest.raises(om.ModelError, match='export-models'):
        om.load_manifest(tmp_path)


def test_missing_file_gives_model_error(tmp_path):
    d = copy_manifest(tmp_path, lambda data, p: None)       # manifest without the files
    with pytest.raises(om.ModelError, match=r'missing.*export-models'):
        osn.open_model('xfeat_dense', osn.SessionSettings(models_dir=d))


def test_sha_mismatch_gives_model_error(tmp_path, specs):
    def edit(data, p):
        shutil.copy(specs['xfeat_dense'].path, p / 'xfeat_dense.onnx')
        data['models']['xfeat_dense']['sha256'] = '0' * 64
    with pytest.raises(om.ModelError, match=r'sha256.*export-models'):
        osn.open_model('xfeat_dense', osn.SessionSettings(models_dir=copy_manifest(tmp_path, edit)))


def test_corrupt_file_gives_model_error(tmp_path, specs):
    def edit(data, p):
        raw = bytearray(specs['xfeat_dense'].path.read_bytes()[:4096])
        raw[:64] = b'\xff' * 64
        (p / 'xfeat_dense.onnx').write_bytes(bytes(raw))
        data['models']['xfeat_dense']['sha256'] = om.file_sha256(p / 'xfeat_dense.onnx')
    with pytest.raises(om.ModelError, match=r'cannot load.*export-models'):
        osn.open_model('xfeat_dense', osn.SessionSettings(models_dir=copy_manifest(tmp_path, edit)))


def test_wrong_signature_gives_model_error(tmp_path, specs):
    """The dense model's file under an extractor's manifest entry."""
    def edit(data, p):
        shutil.copy(specs['xfeat_dense'].path, p / 'impostor.onnx')
        e = dict(data['models']['xfeat_2048'], file='impostor.onnx',
                 sha256=om.file_sha256(p / 'impostor.onnx'))
        data['models']['impostor'] = e
    with pytest.raises(om.ModelError, match=r'outputs.*do not match'):
        osn.open_model('impostor', osn.SessionSettings(models_dir=copy_manifest(tmp_path, edit)))


def test_bad_manifest_entry_and_unknown_name(tmp_path):
    def edit(data, p):
        del data['models']['xfeat_dense']['inputs']
    d = copy_manifest(tmp_path, edit)
    with pytest.raises(om.ModelError, match=r"'xfeat_dense'.*inputs"):
        om.load_manifest(d)
    with pytest.raises(om.ModelError, match='no model'):
        osn.open_model('nope', osn.SessionSettings(models_dir=MODELS_DIR))


def test_tensorrt_engines_are_cached_beside_the_models(tmp_path):
    opts = osn.provider_options('TensorrtExecutionProvider', tmp_path / 'trt_cache')
    assert opts['trt_engine_cache_enable'] == 'True' and opts['trt_engine_cache_path'] == str(tmp_path / 'trt_cache')
    assert opts['trt_timing_cache_path'] == str(tmp_path / 'trt_cache')
    assert osn.provider_options('CUDAExecutionProvider', tmp_path) == {'arena_extend_strategy': 'kSameAsRequested'}
    assert osn.provider_options('CPUExecutionProvider', tmp_path) == {}


def test_unavailable_provider_falls_back_to_cpu_with_warning(specs, caplog):
    import onnxruntime as ort
    if 'TensorrtExecutionProvider' in ort.get_available_providers():
        pytest.skip('TensorRT is available here: no fallback to observe')
    with caplog.at_level(logging.WARNING, logger=osn.__name__):
        model = osn.OnnxModel(specs['xfeat_dense'], osn.SessionSettings(provider='tensorrt', threads=1))
    assert model.providers[0] == 'CPUExecutionProvider'
    assert any('falling back' in r.message and r.levelno == logging.WARNING for r in caplog.records)
    with pytest.raises(om.ModelError, match='unknown provider'):
        osn.OnnxModel(specs['xfeat_dense'], osn.SessionSettings(provider='tpu'))


# --------------------------------------------------------------------------- idempotence
def test_freshness_check_says_up_to_date():
    t0 = time.perf_counter()
    state = em.check_fresh(MODELS_DIR)
    assert state.fresh, state.reason
    assert 'up to date' in state.reason
    assert time.perf_counter() - t0 < 30     # hashing only, never an export


def test_cli_second_run_does_nothing(capsys):
    import argparse
    parser = argparse.ArgumentParser()
    em.configure(parser)
    assert em.run(parser.parse_args(['--out', str(MODELS_DIR)])) == 0
    assert 'nothing to do' in capsys.readouterr().out


def test_freshness_notices_changes(tmp_path, specs):
    def stale_recipe(data, p):
        for e in data['models'].values():
            shutil.copy(MODELS_DIR / e['file'], p / e['file'])
        data['recipe'] = 'x' * 64
    d = copy_manifest(tmp_path, stale_recipe)
    state = em.check_fresh(d)
    assert not state.fresh and 'recipe' in state.reason
    # right recipe, but one file changed on disk
    data = json.loads((d / om.MANIFEST_NAME).read_text())
    data['recipe'] = em.recipe_hash()
    (d / om.MANIFEST_NAME).write_text(json.dumps(data))
    assert em.check_fresh(d).fresh
    with open(d / specs['lighterglue'].path.name, 'ab') as f:
        f.write(b'\0')
    state = em.check_fresh(d)
    assert not state.fresh and 'lighterglue' in state.reason


def test_the_difference_bound_is_per_kind(tmp_path):
    """A matcher's probabilities may drift past 1e-3 (its match set is checked on its own);
    an extractor's values may not, and no kind passes NaN or 1e-2 and more."""
    def recorded(data, p):
        for e in data['models'].values():
            shutil.copy(MODELS_DIR / e['file'], p / e['file'])
        data['recipe'] = em.recipe_hash()
    d = copy_manifest(tmp_path, recorded)

    def fresh_with(name, diff):
        data = json.loads((d / om.MANIFEST_NAME).read_text())
        data['models'][name]['max_abs_diff'] = diff
        (d / om.MANIFEST_NAME).write_text(json.dumps(data))
        return em.check_fresh(d)

    assert fresh_with('lighterglue', 5.8e-3).fresh      # the fresh clone's figure
    state = fresh_with('lighterglue', 2e-2)
    assert not state.fresh and 'lighterglue' in state.reason
    fresh_with('lighterglue', 6e-4)
    state = fresh_with('xfeat_dense', 5.8e-3)
    assert not state.fresh and 'xfeat_dense' in state.reason
    assert not em.within_bound('matcher', float('nan'))
    assert not em.within_bound('segmenter', 0.0)
