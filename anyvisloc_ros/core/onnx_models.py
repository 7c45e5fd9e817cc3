"""Load and validate the exported ONNX models at run time (onnxruntime only, never torch).

The manifest written by ``anyvisloc export-models`` (``models/manifest.json``) is the contract:
each entry names the file, its sha256, its kind and its exact input/output signature.  This
module checks all of that once per file and turns every problem into one :class:`ModelError`
that says what is wrong and how to fix it.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import math
import os
import sys
import threading
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from anyvisloc_ros.errors import ModelError

log = logging.getLogger(__name__)

MANIFEST_NAME = 'manifest.json'
MANIFEST_VERSION = 1
KINDS = ('extractor', 'dense', 'matcher', 'global')
FIX_HINT = 'run `anyvisloc export-models` (add --force to rebuild)'

# config name -> onnxruntime providers, best first; CPU always last as the fallback
PROVIDERS = {
    'cpu': ['CPUExecutionProvider'],
    'cuda': ['CUDAExecutionProvider', 'CPUExecutionProvider'],
    'tensorrt': ['TensorrtExecutionProvider', 'CUDAExecutionProvider', 'CPUExecutionProvider'],
}
NUMPY_DTYPES = {'float32': np.float32, 'float16': np.float16, 'int64': np.int64, 'int32': np.int32,
              'uint8': np.uint8, 'bool': np.bool_}


@dataclasses.dataclass(frozen=True)
class TensorSpec:
    """One graph input/output. ``shape`` entries are ints (fixed) or names (dynamic)."""
    name: str
    shape: tuple[int | str, ...]
    dtype: str

    @property
    def rank(self) -> int:
        return len(self.shape)


@dataclasses.dataclass(frozen=True)
class Preprocess:
    """How to turn an 8-bit image into the model input: ((px * scale) - mean) / std."""
    color: str
    scale: float
    mean: tuple[float, float, float]
    std: tuple[float, float, float]
    size_multiple: int
    input_size: tuple[int, int] | None   # (H, W) when the model takes one fixed size


@dataclasses.dataclass(frozen=True)
class ModelSpec:
    """A parsed manifest entry."""
    name: str
    path: Path
    sha256: str
    kind: str
    inputs: tuple[TensorSpec, ...]
    outputs: tuple[TensorSpec, ...]
    preprocess: Preprocess | None
    descriptor_dim: int | None
    top_k: int | None
    matcher_for: str | None
    filter_threshold: float | None
    exporter: str
    opset: int
    max_abs_diff: float
    checked_shapes: tuple[tuple[int, ...], ...]
    license: str
    source: Mapping[str, Any]
    extra: Mapping[str, Any] = dataclasses.field(default_factory=dict)   # other manifest keys

    def input(self, name: str) -> TensorSpec:
        for t in self.inputs:
            if t.name == name:
                return t
        raise KeyError(f'model {self.name!r} has no input {name!r}')


# --------------------------------------------------------------------------- locating models
def _repo_root() -> Path | None:
    root = Path(__file__).resolve().parents[2]
    return root if (root / 'package.xml').is_file() and (root / 'setup.py').is_file() else None


def _share_models_dir() -> Path:
    try:
        from ament_index_python.packages import get_package_share_directory
        return Path(get_package_share_directory('anyvisloc_ros')) / 'models'
    except Exception:  # noqa: BLE001 -- no ament index outside a ROS install
        return Path(sys.prefix) / 'share' / 'anyvisloc_ros' / 'models'


def default_models_dir() -> Path:
    """$ANYVISLOC_MODELS, else <repo>/models in a source checkout, else share/anyvisloc_ros/models."""
    env = os.environ.get('ANYVISLOC_MODELS')
    if env:
        return Path(env).expanduser()
    root = _repo_root()
    share = _share_models_dir()
    if root is not None and ((root / 'models' / MANIFEST_NAME).is_file()
                             or not (share / MANIFEST_NAME).is_file()):
        return root / 'models'
    return share


# --------------------------------------------------------------------------- manifest
# Every way a hand-edited or damaged manifest value fails to convert.
_VALUE_ERRORS = (KeyError, TypeError, ValueError, AttributeError, OverflowError, IndexError)


def _positive_int(v) -> int:
    if isinstance(v, bool) or int(v) != v or int(v) < 1:
        raise ValueError(f"expected a positive integer, got {v!r}")
    return int(v)


def _finite(v, positive: bool = False) -> float:
    if isinstance(v, bool) or not math.isfinite(float(v)) or (positive and float(v) <= 0):
        raise ValueError(f"expected a finite{' positive' if positive else ''} number, got {v!r}")
    return float(v)


def _tensor(entry: Mapping, where: str) -> TensorSpec:
    try:
        if not isinstance(entry['shape'], list):
            raise TypeError(f"shape must be a list, got {entry['shape']!r}")
        shape = tuple(d if isinstance(d, str) else _positive_int(d) for d in entry['shape'])
        dtype = str(entry['dtype'])
        if dtype not in NUMPY_DTYPES:
            raise ValueError(f'unknown dtype {dtype!r}')
        return TensorSpec(str(entry['name']), shape, dtype)
    except _VALUE_ERRORS as e:
        raise ModelError(f'{where}: bad tensor spec {entry!r} ({e}); {FIX_HINT}') from None


def _preprocess(p: Mapping | None, where: str) -> Preprocess | None:
    if p is None:
        return None
    try:
        size = p.get('input_size')
        mean, std = tuple(_finite(v) for v in p['mean']), tuple(_finite(v, True) for v in p['std'])
        if len(mean) != 3 or len(std) != 3:
            raise ValueError(f"mean and std need 3 values, got {len(mean)} and {len(std)}")
        return Preprocess(color=str(p['color']), scale=_finite(p['scale'], True), mean=mean, std=std,
                          size_multiple=_positive_int(p.get('size_multiple') or 1),
                          input_size=None if size is None else (_positive_int(size[0]), _positive_int(size[1])))
    except _VALUE_ERRORS as e:
        raise ModelError(f'{where}: bad "preprocess" block ({type(e).__name__}: {e}); {FIX_HINT}') from None


_KNOWN = {'file', 'sha256', 'kind', 'inputs', 'outputs', 'preprocess', 'descriptor_dim', 'top_k',
          'matcher_for', 'filter_threshold', 'exporter', 'opset', 'max_abs_diff', 'checked_shapes',
          'license', 'source'}


def _spec(name: str, e: Mapping, models_dir: Path, manifest: Path) -> ModelSpec:
    where = f'{manifest}: model {name!r}'
    if not isinstance(e, dict):
        raise ModelError(f'{where}: entry must be an object, got {type(e).__name__}; {FIX_HINT}')
    field_name = 'kind'

    def opt(k, f):
        return None if e.get(k) is None else f(e[k])
    try:
        kind = str(e['kind'])
        if kind not in KINDS:
            raise ValueError(f'kind {kind!r} is not one of {KINDS}')
        values = {}
        for field_name, get in (
                ('file', lambda: models_dir / _file_name(e['file'])), ('sha256', lambda: str(e['sha256']).lower()),
                ('inputs', lambda: tuple(_tensor(t, where) for t in e['inputs'])),
                ('outputs', lambda: tuple(_tensor(t, where) for t in e['outputs'])),
                ('preprocess', lambda: _preprocess(e.get('preprocess'), where)),
                ('descriptor_dim', lambda: opt('descriptor_dim', _positive_int)),
                ('top_k', lambda: opt('top_k', _positive_int)),
                ('matcher_for', lambda: opt('matcher_for', str)),
                ('filter_threshold', lambda: opt('filter_threshold', _finite)),
                ('exporter', lambda: str(e.get('exporter', 'unknown'))), ('opset', lambda: int(e.get('opset', 0))),
                ('max_abs_diff', lambda: _finite(e['max_abs_diff'])),
                ('checked_shapes', lambda: tuple(tuple(int(v) for v in s) for s in e.get('checked_shapes', ()))),
                ('license', lambda: str(e.get('license', 'unknown'))), ('source', lambda: dict(e.get('source') or {}))):
            values[field_name] = get()
    except ModelError:
        raise
    except _VALUE_ERRORS as ex:
        raise ModelError(f'{where}: bad {field_name!r} ({type(ex).__name__}: {ex}); {FIX_HINT}') from None
    return ModelSpec(name=name, path=values.pop('file'), kind=kind, **values,
                     extra={k: v for k, v in e.items() if k not in _KNOWN})


def _file_name(v) -> str:
    if not isinstance(v, str) or not v.strip() or '\0' in v:
        raise ValueError(f"expected a file name, got {v!r}")
    return v


def read_manifest(models_dir: Path | str | None = None) -> dict:
    """The raw manifest JSON of ``models_dir`` (default: :func:`default_models_dir`)."""
    models_dir = Path(models_dir) if models_dir is not None else default_models_dir()
    path = models_dir / MANIFEST_NAME
    if not path.is_file():
        raise ModelError(f'no model manifest at {path}; {FIX_HINT} '
                         f'(or point $ANYVISLOC_MODELS at a folder that has one)')
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError, RecursionError) as e:
        raise ModelError(f'{path}: cannot read ({type(e).__name__}: {str(e)[:200]}); {FIX_HINT}') from None
    if not isinstance(data, dict) or data.get('version') != MANIFEST_VERSION \
            or not isinstance(data.get('models'), dict):
        raise ModelError(f'{path}: not a version-{MANIFEST_VERSION} model manifest; {FIX_HINT}')
    return data


def load_manifest(models_dir: Path | str | None = None) -> dict[str, ModelSpec]:
    """Parse ``models_dir/manifest.json`` into specs (files are checked when opened)."""
    models_dir = Path(models_dir) if models_dir is not None else default_models_dir()
    data = read_manifest(models_dir)
    manifest = models_dir / MANIFEST_NAME
    return {name: _spec(name, e, models_dir, manifest) for name, e in data['models'].items()}


# --------------------------------------------------------------------------- files
_SHA_CACHE: dict[tuple[str, int, int], str] = {}
_SHA_LOCK = threading.Lock()


def file_sha256(path: Path) -> str:
    """sha256 of a file, cached by (path, mtime, size): big models are hashed once a process."""
    st = path.stat()
    key = (str(path.resolve()), st.st_mtime_ns, st.st_size)
    with _SHA_LOCK:
        if key in _SHA_CACHE:
            return _SHA_CACHE[key]
    h = hashlib.sha256()
    with open(path, 'rb') as f:
        for chunk in iter(lambda: f.read(1 << 20), b''):
            h.update(chunk)
    digest = h.hexdigest()
    with _SHA_LOCK:
        _SHA_CACHE[key] = digest
    return digest


def verify_file(spec: ModelSpec) -> None:
    if not spec.path.is_file():
        raise ModelError(f'model {spec.name!r}: file {spec.path} is missing; {FIX_HINT}')
    digest = file_sha256(spec.path)
    if digest != spec.sha256:
        raise ModelError(f'model {spec.name!r}: {spec.path} has sha256 {digest[:12]}..., the manifest '
                         f'says {spec.sha256[:12]}... (changed or corrupt file); {FIX_HINT}')
