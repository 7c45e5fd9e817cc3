"""Fuzzed model manifest and model files (issue 16, item 4).

``manifest.json`` is hand-editable and model files are copied between machines: any damage to
either gives a :class:`ModelError` naming the manifest (and the model and field) or the model
file, never a traceback from json, onnxruntime or a conversion.
"""
from __future__ import annotations

import copy
import hashlib
import json
import os
import shutil
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from anyvisloc_ros.core.onnx_models import MANIFEST_NAME, default_models_dir, load_manifest
from anyvisloc_ros.core.onnx_session import OnnxModel
from anyvisloc_ros.errors import ModelError
from fuzz_helpers import any_floats, json_paths, mutated

MODEL = 'aliked_t16'   # the smallest exported model

json_values = st.recursive(
    st.none() | st.booleans() | st.integers(-2**70, 2**70) | any_floats | st.text(max_size=8),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=6), inner, max_size=4),
    max_leaves=10)


@pytest.fixture(scope='module')
def manifest(tmp_path_factory):
    src = default_models_dir()
    if not (src / MANIFEST_NAME).is_file():
        pytest.skip(f"no exported models in {src} (run `anyvisloc export-models`)")
    d = tmp_path_factory.mktemp('fuzz_models')
    body = json.loads((src / MANIFEST_NAME).read_text())
    body['models'] = {MODEL: body['models'][MODEL]}
    shutil.copy(src / body['models'][MODEL]['file'], d / body['models'][MODEL]['file'])
    return d, body




def _load_or_refuse(d: Path):
    try:
        return load_manifest(d)
    except ModelError as e:
        assert str(d / MANIFEST_NAME) in str(e), str(e)
        assert 'export-models' in str(e)          # and says how to fix it
        return None


@pytest.mark.timeout(120)
@settings(max_examples=200)
@given(data=st.data())
def test_any_json_value_anywhere_in_the_manifest_parses_or_names_it(manifest, data):
    d, body = manifest
    where = data.draw(st.sampled_from([p for p in json_paths(body) if p and p[0] == 'models' or p == ('version',)]))
    doc = copy.deepcopy(body)
    node = doc
    for k in where[:-1]:
        node = node[k]
    node[where[-1]] = data.draw(json_values)
    (d / MANIFEST_NAME).write_text(json.dumps(doc))
    specs = _load_or_refuse(d)
    if specs is not None and MODEL in specs:
        spec = specs[MODEL]
        assert all(isinstance(v, str) or v >= 1 for t in spec.inputs + spec.outputs for v in t.shape)
        if spec.preprocess is not None:
            assert len(spec.preprocess.mean) == len(spec.preprocess.std) == 3
            assert all(s > 0 for s in spec.preprocess.std) and spec.preprocess.scale > 0


@pytest.mark.timeout(120)
@settings(max_examples=120)
@given(data=st.data())
def test_damaged_manifest_bytes_parse_or_name_it(manifest, data):
    d, body = manifest
    (d / MANIFEST_NAME).write_bytes(data.draw(mutated(json.dumps(body, indent=1).encode())))
    _load_or_refuse(d)


@pytest.mark.parametrize('text', ['', '[' * 100_000, '{"version": 1, "models": []}', '9' * 5000, '\udcff'])
def test_hostile_manifest_texts_are_refused(manifest, text):
    d, _ = manifest
    (d / MANIFEST_NAME).write_bytes(text.encode('utf-8', errors='surrogateescape'))
    assert _load_or_refuse(d) is None


@pytest.mark.timeout(300)
@settings(max_examples=25)
@given(data=st.data(), same_sha=st.booleans())
def test_damaged_model_file_is_refused_naming_it(manifest, data, same_sha):
    """A damaged file is caught by its sha256; one whose manifest hash was updated to match (a
    hand "fix") must still fail in onnxruntime or the signature check as a ModelError, or load."""
    d, body = manifest
    entry = body['models'][MODEL]
    good = (d / entry['file']).read_bytes()
    bad = data.draw(mutated(good))
    work = d / 'damaged'
    work.mkdir(exist_ok=True)
    (work / entry['file']).write_bytes(bad)
    doc = copy.deepcopy(body)
    if same_sha:
        doc['models'][MODEL]['sha256'] = hashlib.sha256(bad).hexdigest()
    (work / MANIFEST_NAME).write_text(json.dumps(doc))
    spec = load_manifest(work)[MODEL]
    try:
        OnnxModel(spec)
    except ModelError as e:
        assert f"'{MODEL}'" in str(e) and str(work / entry['file']) in str(e), str(e)
        assert same_sha or bad == good or 'sha256' in str(e)
    else:
        assert same_sha or bad == good
    finally:
        os.remove(work / entry['file'])
