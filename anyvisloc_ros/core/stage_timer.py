"""Per-stage wall time of one localized frame: the ``Result.timings_ms`` the benchmarks and the
diagnostics report (docs/design.md, Data flow)."""
from __future__ import annotations

import time

__all__ = ['StageTimer']


class StageTimer:
    """``lap(name)`` adds the time since the last lap to ``name`` (a stage run twice, as for two
    hypotheses, adds up); ``total()`` closes the frame."""

    def __init__(self):
        self.ms: dict[str, float] = {}
        self._t = time.perf_counter()
        self._t0 = self._t

    def lap(self, name: str):
        t = time.perf_counter()
        self.ms[name] = self.ms.get(name, 0.0) + (t - self._t) * 1e3
        self._t = t

    def total(self) -> dict[str, float]:
        self.ms['total'] = (time.perf_counter() - self._t0) * 1e3
        return self.ms
