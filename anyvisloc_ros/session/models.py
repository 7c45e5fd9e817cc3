"""Models loaded with retries (docs/design.md, Faults).

A model file missing or corrupt at start must not kill the localizer: the node keeps running,
every frame is a NO_FIX ``model_unavailable``, the status is ERROR naming the file, and the
load is retried with a doubling delay (``retry_s`` up to ``max_retry_s``), so a file put back
is picked up by itself while the retries stay cheap.  Once loaded, the models live in memory
(onnxruntime sessions): removing a file later changes nothing.
"""
from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Generic, TypeVar

from anyvisloc_ros.config import ConfigError
from anyvisloc_ros.core.pipeline import make_descriptor, make_extractor, make_matcher, make_refine_matcher
from anyvisloc_ros.errors import ModelError
from anyvisloc_ros.session.diagnostics import Level, Status

log = logging.getLogger(__name__)

T = TypeVar('T')

#: The NO_FIX reason of every frame while the models cannot be loaded.
MODEL_UNAVAILABLE = 'model_unavailable'


class ModelLoader(Generic[T]):
    """``load()`` retried until it returns.  ``retryable`` errors (a missing, corrupt or stale model
    file) are retried; any other error on the first attempt is a configuration mistake and is
    raised to the caller (the node then exits non-zero, as for any bad parameter)."""

    concern = 'models'

    def __init__(self, load: Callable[[], T], retry_s: float = 5.0, max_retry_s: float = 60.0,
                 retryable: tuple[type[BaseException], ...] = (ModelError,), logger=log, clock=time.monotonic):
        if retry_s <= 0 or max_retry_s < retry_s:
            raise ValueError(f"need 0 < retry_s <= max_retry_s, got {retry_s!r}, {max_retry_s!r}")
        self._load = load
        self.retry_s, self.max_retry_s = float(retry_s), float(max_retry_s)
        self._retryable = retryable
        self._log = logger
        self._clock = clock
        self._lock = threading.Lock()
        self.models: T | None = None
        self.error = ''
        self.attempts = 0
        self._delay = 0.0
        self._next_try = -1e18

    @property
    def ready(self) -> bool:
        return self.models is not None

    def poll(self) -> T | None:
        """Try to load when a try is due; the models on the call that loaded them, else None.
        Called by one thread (the worker); the load runs outside the lock, so the diagnostics
        never wait for it."""
        with self._lock:
            now = self._clock()
            if self.models is not None or now < self._next_try:
                return None
            self.attempts += 1
            attempt = self.attempts
        try:
            models = self._load()
        except Exception as e:  # noqa: BLE001 - any failure of a retry keeps the node up
            if attempt == 1 and not isinstance(e, self._retryable):
                raise
            with self._lock:
                self._delay = self.retry_s if self._delay == 0.0 else min(2.0 * self._delay, self.max_retry_s)
                self._next_try = now + self._delay
                self.error = str(e)
            self._log.error(f"models unavailable: {e}; every frame NO_FIX {MODEL_UNAVAILABLE}, "
                            f"retrying in {self._delay:.0f} s")
            return None
        with self._lock:
            self.models, self.error = models, ''
        if attempt > 1:
            self._log.info(f"models loaded at attempt {attempt}: localizing again")
        return models

    def blocked(self) -> tuple[str, str] | None:
        return None if self.ready else (MODEL_UNAVAILABLE, f"models unavailable: {self.error}")

    def status(self, name: str, hardware_id: str = '') -> Status:
        with self._lock:
            values = {'models': 'loaded' if self.models is not None else 'unavailable', 'error': self.error,
                      'attempts': str(self.attempts)}
            if self.models is None:
                values['next_retry_s'] = f"{max(self._next_try - self._clock(), 0.0):.1f}"
                return Status(name, Level.ERROR, f"models unavailable: {self.error}", hardware_id, values)
        return Status(name, Level.OK, 'models loaded', hardware_id, values)


@dataclass(frozen=True)
class LocalizerModels:
    """What the localizer node loads: the global descriptor and the local features."""

    descriptor: object
    extractor: object
    matcher: object
    refine_matcher: object | None


def load_localizer_models(cfg) -> LocalizerModels:
    """The models ``cfg`` names.  A model file problem raises :class:`ModelError` (retried by
    :class:`ModelLoader`); anything else is a :class:`ConfigError` naming the parameter."""
    try:
        descriptor = make_descriptor(cfg)
    except ModelError:
        raise
    except Exception as e:  # noqa: BLE001 - a wrong kind of model etc.
        raise ConfigError(f"parameter 'gallery.descriptor': cannot load {cfg.gallery.descriptor!r}: {e}") from None
    try:
        return LocalizerModels(descriptor, make_extractor(cfg), make_matcher(cfg), make_refine_matcher(cfg))
    except ModelError:
        raise
    except Exception as e:  # noqa: BLE001
        raise ConfigError(f"parameter 'localizer.extractor': cannot load {cfg.localizer.extractor!r} / "
                          f"{cfg.localizer.matcher!r}: {e}") from None
