"""Rate-limited logging: each key is logged at most once per period."""
from __future__ import annotations

import time


class ThrottledLog:
    """``warning(key, text)`` logs ``"key: text"`` through ``logger`` unless ``key`` was logged less
    than ``period_s`` ago.  ``logger`` is a ROS logger or a :mod:`logging` logger (both have
    ``warning``)."""

    def __init__(self, logger, period_s: float, clock=time.monotonic):
        self._log = logger
        self.period_s = float(period_s)
        self._clock = clock
        self._last: dict[str, float] = {}

    def warning(self, key: str, text: str) -> bool:
        now = self._clock()
        if now - self._last.get(key, -1e18) < self.period_s:
            return False
        self._last[key] = now
        self._log.warning(f"{key}: {text}")
        return True
