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
from concurrent.futures import ThreadPoolExecutor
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
_NP_DTYPES = {'float32': np.float32, 'float16': np.float16, 'int64': np.int64, 'int32': np.int32,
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
        if dtype not in _NP_DTYPES:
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


# --------------------------------------------------------------------------- sessions
def resolve_providers(provider: str, name: str = '') -> list[str]:
    """onnxruntime providers for a config value; unavailable ones fall back to CPU with a WARNING."""
    import onnxruntime as ort
    key = str(provider).lower()
    if key not in PROVIDERS:
        raise ModelError(f'unknown provider {provider!r} for model {name!r}: use one of {sorted(PROVIDERS)}')
    wanted = PROVIDERS[key]
    available = set(ort.get_available_providers())
    chosen = [p for p in wanted if p in available]
    if wanted[0] not in available:
        log.warning('model %r: provider %r (%s) is not available in this onnxruntime build '
                    '(available: %s); falling back to %s', name, provider, wanted[0],
                    ', '.join(sorted(available)), chosen[0] if chosen else 'CPUExecutionProvider')
    return chosen or ['CPUExecutionProvider']


def provider_options(provider: str, trt_cache: Path) -> dict:
    if provider == 'CUDAExecutionProvider':
        return {'arena_extend_strategy': 'kSameAsRequested'}
    if provider == 'TensorrtExecutionProvider':
        # Building an engine takes minutes; the extractors' inputs are padded to a few bucket
        # shapes (docs/design.md, Pixels and images), so an engine per bucket, cached on disk,
        # is built once per machine and model.
        return {'trt_engine_cache_enable': 'True', 'trt_engine_cache_path': str(trt_cache),
                'trt_timing_cache_enable': 'True', 'trt_timing_cache_path': str(trt_cache)}
    return {}


_FLUSHING: ThreadPoolExecutor | None = None
_FLUSHING_LOCK = threading.Lock()


def _flushing_thread() -> ThreadPoolExecutor:
    """The one thread that creates and runs every session with denormals flushed.  Their runs
    queue behind each other, which the pipeline does anyway (one model at a time per frame)."""
    global _FLUSHING
    with _FLUSHING_LOCK:
        if _FLUSHING is None:
            _FLUSHING = ThreadPoolExecutor(1, thread_name_prefix='onnx-ftz')
        return _FLUSHING


def _forget_flushing_thread() -> None:
    # a forked child has no copy of the thread: it starts its own when it opens a model
    global _FLUSHING
    _FLUSHING = None


os.register_at_fork(after_in_child=_forget_flushing_thread)


class OnnxModel:
    """One verified onnxruntime session for a manifest entry."""

    def __init__(self, spec: ModelSpec, provider: str = 'cpu', threads: int = 0, spin: bool = False,
                 flush_denormals: bool = True):
        import onnxruntime as ort
        self.spec = spec
        verify_file(spec)
        providers = resolve_providers(provider, spec.name)
        so = ort.SessionOptions()
        so.intra_op_num_threads = int(threads)
        # Spinning threads hold both cores of a small computer between runs, while the numpy
        # matching that follows each model run needs them (docs/benchmarks.md, Profile of the fast preset).
        so.add_session_config_entry('session.intra_op.allow_spinning', '1' if spin else '0')
        # The attention softmaxes of the LightGlue family underflow into denormal floats, which
        # x86 cores compute through a slow assist path: LighterGlue ran 1.6x faster with them
        # flushed to zero, with the same matches (docs/benchmarks.md, Denormals).
        so.add_session_config_entry('session.set_denormal_as_zero', '1' if flush_denormals else '0')
        # onnxruntime sets those flags on each session's pool threads, but on a calling thread
        # only once per process: on the thread that creates the first session, for good.  The
        # calling thread takes its share of every run, so these sessions are created and run on
        # one thread kept for them (:func:`_flushing_thread`): the flags reach all of the
        # models' work and never the caller's numpy, OpenCV or pyproj.
        self._worker = _flushing_thread() if flush_denormals else None
        # docs/design.md, Measured model facts: the default CPU arena kept a block per new input shape and grew until the
        # process was killed; without it memory stays flat over varying sizes
        so.enable_cpu_mem_arena = False
        so.log_severity_level = 3
        options = [provider_options(p, spec.path.parent / 'trt_cache') for p in providers]
        try:
            self.session = self._call(ort.InferenceSession, str(spec.path), so, providers=providers,
                                      provider_options=options)
        except Exception as e:  # noqa: BLE001 -- ORT raises several unrelated types
            raise ModelError(f'model {spec.name!r}: onnxruntime cannot load {spec.path} '
                             f'({type(e).__name__}: {str(e).splitlines()[0][:200]}); {FIX_HINT}') from None
        self.providers = self.session.get_providers()
        if providers[0] not in self.providers:
            log.warning('model %r: onnxruntime did not start %s; running on %s',
                        spec.name, providers[0], self.providers[0])
        self._check_signature()

    @property
    def name(self) -> str:
        return self.spec.name

    def _check_signature(self) -> None:
        def compare(kind, graph, declared):
            g = {a.name: a for a in graph}
            d = {t.name: t for t in declared}
            if set(g) != set(d):
                raise ModelError(f'model {self.spec.name!r}: graph {kind}s {sorted(g)} do not match the '
                                 f'manifest {sorted(d)} (wrong model file for this entry); {FIX_HINT}')
            for n, t in d.items():
                shape = g[n].shape
                if len(shape) != t.rank or any(isinstance(a, int) and isinstance(b, int) and a != b
                                               for a, b in zip(shape, t.shape)):
                    raise ModelError(f'model {self.spec.name!r}: {kind} {n!r} has shape {shape} in the '
                                     f'graph, the manifest says {list(t.shape)}; {FIX_HINT}')
        compare('input', self.session.get_inputs(), self.spec.inputs)
        compare('output', self.session.get_outputs(), self.spec.outputs)

    def _check_feeds(self, feeds: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
        names = {t.name for t in self.spec.inputs}
        if set(feeds) != names:
            raise ValueError(f'model {self.spec.name!r} takes inputs {sorted(names)}, got {sorted(feeds)}')
        out = {}
        for t in self.spec.inputs:
            a = feeds[t.name]
            if not isinstance(a, np.ndarray):
                raise ValueError(f'model {self.spec.name!r}: input {t.name!r} must be a numpy array, '
                                 f'got {type(a).__name__}')
            if a.dtype != _NP_DTYPES[t.dtype]:
                raise ValueError(f'model {self.spec.name!r}: input {t.name!r} must be {t.dtype}, got {a.dtype}')
            if a.ndim != t.rank or any(isinstance(d, int) and d != s for d, s in zip(t.shape, a.shape)):
                raise ValueError(f'model {self.spec.name!r}: input {t.name!r} must have shape '
                                 f'{list(t.shape)}, got {list(a.shape)}')
            if t.name == 'image' and self.spec.preprocess is not None and a.ndim == 4:
                self._check_image_size(a.shape[2], a.shape[3])
            out[t.name] = np.ascontiguousarray(a)
        return out

    def _check_image_size(self, h: int, w: int) -> None:
        p = self.spec.preprocess
        if p.input_size is not None and (h, w) != p.input_size:
            raise ValueError(f'model {self.spec.name!r} takes {p.input_size[0]}x{p.input_size[1]} images, '
                             f'got {h}x{w}')
        m = p.size_multiple
        if m > 1 and (h % m or w % m):
            raise ValueError(f'model {self.spec.name!r}: image height and width must be multiples of {m}, '
                             f'got {h}x{w} (pad or resize first)')

    def run(self, feeds: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
        """Run the graph; feeds are validated against the manifest first."""
        checked = self._check_feeds(feeds)
        names = [t.name for t in self.spec.outputs]
        return dict(zip(names, self._call(self.session.run, names, checked)))

    def _call(self, fn, *args, **kwargs):
        """``fn`` on the model's own thread, if it has one (see ``__init__``)."""
        if self._worker is None:
            return fn(*args, **kwargs)
        return self._worker.submit(fn, *args, **kwargs).result()


def open_model(name: str, models_dir: Path | str | None = None, provider: str = 'cpu',
               threads: int = 0, spin: bool = False, flush_denormals: bool = True) -> OnnxModel:
    """Open model ``name`` from the manifest in ``models_dir`` (default :func:`default_models_dir`)."""
    specs = load_manifest(models_dir)
    if name not in specs:
        where = Path(models_dir) if models_dir is not None else default_models_dir()
        raise ModelError(f'no model {name!r} in {where / MANIFEST_NAME} (has: {", ".join(sorted(specs))}); '
                         f'{FIX_HINT}')
    return OnnxModel(specs[name], provider=provider, threads=threads, spin=spin, flush_denormals=flush_denormals)
