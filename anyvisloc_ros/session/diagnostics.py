"""The diagnostics model: one status per concern, each with a level and key-values.

A node turns each :class:`Status` into a ``diagnostic_msgs/DiagnosticStatus`` and nothing more;
what the levels mean is decided here, where it is unit-tested without DDS (docs/design.md,
Diagnostics).
"""
from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field
from enum import IntEnum
from typing import Protocol


class Level(IntEnum):
    """diagnostic_msgs/DiagnosticStatus levels (the message definition's byte values)."""

    OK = 0
    WARN = 1
    ERROR = 2
    STALE = 3


@dataclass(frozen=True)
class Status:
    name: str
    level: Level
    message: str
    hardware_id: str = ''
    values: dict[str, str] = field(default_factory=dict)


class Guard(Protocol):
    """A fault a node watches for (docs/design.md, Faults): its own diagnostics status, and while
    it holds, the NO_FIX ``(reason, detail)`` every frame gets before it reaches the localizer."""

    concern: str    # the status is named "<node>: <concern>"

    def blocked(self) -> tuple[str, str] | None: ...

    def status(self, name: str, hardware_id: str = '') -> Status: ...


class RateWindow:
    """Events per second over the last ``window_s``, from at most ``maxlen`` event times."""

    def __init__(self, window_s: float = 10.0, maxlen: int = 600):
        if window_s <= 0:
            raise ValueError(f"window_s must be > 0, got {window_s!r}")
        self.window_s = float(window_s)
        self._times: deque[float] = deque(maxlen=int(maxlen))

    def add(self, t: float):
        self._times.append(float(t))

    def rate(self, now: float) -> float:
        n = sum(1 for t in self._times if now - t <= self.window_s)
        return n / self.window_s

    @property
    def last(self) -> float | None:
        return self._times[-1] if self._times else None


def counts_text(counts) -> str:
    """``{'a': 2, 'b': 1}`` -> ``'a=2, b=1'`` (sorted by key)."""
    return ', '.join(f"{k}={v}" for k, v in sorted(counts.items()))
