"""onnxruntime sessions for the manifest's models (:mod:`.onnx_models` reads and checks the
manifest): providers with their CPU fallback, the thread that keeps denormals flushed, and
:class:`OnnxModel`, one verified session whose feeds are checked against the manifest."""
from __future__ import annotations

import logging
import os
import threading
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Mapping

import numpy as np

from anyvisloc_ros.core.onnx_models import (FIX_HINT, MANIFEST_NAME, NUMPY_DTYPES, PROVIDERS, ModelSpec,
                                            default_models_dir, load_manifest, verify_file)
from anyvisloc_ros.errors import ModelError

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class SessionSettings:
    """How a model's session runs: the ``models.*`` leaves of the config tree, by the same names.

    ``provider`` ('cpu', 'cuda', 'tensorrt'; a missing GPU provider falls back to CPU with a
    warning), ``threads`` (intra-op, 0 = onnxruntime's default), ``spin`` (busy-wait between runs),
    ``flush_denormals`` (denormal floats count as zero, :class:`OnnxModel`) and ``models_dir``
    (None = :func:`~anyvisloc_ros.core.onnx_models.default_models_dir`).  The extractor, matcher and
    descriptor configs extend it."""
    provider: str = 'cpu'
    threads: int = 0
    spin: bool = False
    flush_denormals: bool = True
    models_dir: str | Path | None = None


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
_FIRST_SESSION_MADE = False    # onnxruntime has flagged its one calling thread (or never will)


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

    def __init__(self, spec: ModelSpec, settings: SessionSettings = SessionSettings()):
        import onnxruntime as ort
        self.spec = spec
        verify_file(spec)
        providers = resolve_providers(settings.provider, spec.name)
        so = ort.SessionOptions()
        so.intra_op_num_threads = int(settings.threads)
        # Spinning threads hold both cores of a small computer between runs, while the numpy
        # matching that follows each model run needs them (docs/benchmarks.md, Profile of the fast preset).
        so.add_session_config_entry('session.intra_op.allow_spinning', '1' if settings.spin else '0')
        # The attention softmaxes of the LightGlue family underflow into denormal floats, which
        # x86 cores compute through a slow assist path: LighterGlue ran 1.6x faster with them
        # flushed to zero, with the same matches (docs/benchmarks.md, Denormals).
        so.add_session_config_entry('session.set_denormal_as_zero', '1' if settings.flush_denormals else '0')
        # onnxruntime sets those flags on each session's pool threads, but on a calling thread
        # only once per process: on the thread that creates the first session, for good.  The
        # calling thread takes its share of every run, so these sessions run on one thread kept
        # for them (:func:`_flushing_thread`), which also creates that first session
        # (``_create``): the flags reach all of the models' work and never the caller's numpy,
        # OpenCV or pyproj.
        self._worker = _flushing_thread() if settings.flush_denormals else None
        # The default CPU arena kept a block per new input shape and grew until the process was
        # killed; without it memory stays flat over varying sizes (docs/design.md, Measured model facts).
        so.enable_cpu_mem_arena = False
        so.log_severity_level = 3
        options = [provider_options(p, spec.path.parent / 'trt_cache') for p in providers]
        try:
            self.session = self._create(str(spec.path), so, providers=providers, provider_options=options)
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
            if a.dtype != NUMPY_DTYPES[t.dtype]:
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

    def _create(self, *args, **kwargs):
        """The session; only the process's first is created on the flushing thread, since later
        ones flag no calling thread, so a model reload does not stall the frames running there."""
        import onnxruntime as ort
        global _FIRST_SESSION_MADE
        if _FIRST_SESSION_MADE:
            return ort.InferenceSession(*args, **kwargs)
        session = self._call(ort.InferenceSession, *args, **kwargs)   # a failed load leaves the flag for the next
        _FIRST_SESSION_MADE = True
        return session

    def _call(self, fn, *args, **kwargs):
        """``fn`` on the model's own thread, if it has one (see ``__init__``)."""
        if self._worker is None:
            return fn(*args, **kwargs)
        return self._worker.submit(fn, *args, **kwargs).result()


def open_model(name: str, settings: SessionSettings = SessionSettings()) -> OnnxModel:
    """Open model ``name`` from the manifest in ``settings.models_dir``."""
    specs = load_manifest(settings.models_dir)
    if name not in specs:
        where = Path(settings.models_dir) if settings.models_dir is not None else default_models_dir()
        raise ModelError(f'no model {name!r} in {where / MANIFEST_NAME} (has: {", ".join(sorted(specs))}); '
                         f'{FIX_HINT}')
    return OnnxModel(specs[name], settings)
