"""Stamp synchronization of images with attitude and altitude (no ``message_filters`` on PyPI).

Each image is paired with the attitude and altitude *at its stamp*: bracketed by two samples,
the value is interpolated (SLERP for rotations, linear for scalars); otherwise the nearest
sample is used.  Nothing is extrapolated: when the nearest sample is more than ``tolerance_s``
away the answer is ``None`` and the caller reports a NO_FIX, because a stale attitude rectifies
the query wrongly and a wrong prior is worse than none.

Buffers are bounded (``maxlen``) and accept stamps in increasing order only.  A stamp a little
older than the newest (reordered delivery) is rejected and counted; a jump back by more than
``reset_on_backjump_s`` means the clock restarted (a bag looped, a simulator reset), so the
buffer is cleared and starts again from that stamp.

Pure Python + numpy/scipy: no ROS import, unit-tested in ``test/test_sync.py``.
"""
from __future__ import annotations

import bisect
import math
import threading
from collections import deque
from dataclasses import dataclass
from typing import Generic, TypeVar

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

T = TypeVar('T')


@dataclass(frozen=True)
class Push:
    """What :meth:`StampBuffer.push` did with a sample."""

    accepted: bool
    reset: bool = False       # the buffer was cleared first (clock jumped back)
    reason: str = ''          # why a sample was refused


class StampBuffer(Generic[T]):
    """A bounded, stamp-ordered ring buffer of ``(stamp, value)``; thread-safe."""

    def __init__(self, maxlen: int = 400, reset_on_backjump_s: float = 1.0):
        if int(maxlen) < 2:
            raise ValueError(f"StampBuffer maxlen must be >= 2, got {maxlen}")
        self._t: deque[float] = deque(maxlen=int(maxlen))
        self._v: deque[T] = deque(maxlen=int(maxlen))
        self._lock = threading.Lock()
        self.reset_on_backjump_s = float(reset_on_backjump_s)
        self.rejected = 0
        self.resets = 0

    def __len__(self) -> int:
        return len(self._t)

    @property
    def maxlen(self) -> int:
        return self._t.maxlen

    @property
    def latest_stamp(self) -> float | None:
        with self._lock:
            return self._t[-1] if self._t else None

    def clear(self):
        with self._lock:
            self._t.clear()
            self._v.clear()

    def push(self, stamp: float, value: T) -> Push:
        stamp = float(stamp)
        if not math.isfinite(stamp):
            self.rejected += 1
            return Push(False, reason=f"stamp {stamp!r} is not finite")
        with self._lock:
            reset = False
            if self._t and stamp <= self._t[-1]:
                back = self._t[-1] - stamp
                if back > self.reset_on_backjump_s:
                    self._t.clear()
                    self._v.clear()
                    self.resets += 1
                    reset = True
                else:
                    self.rejected += 1
                    return Push(False, reason=f"stamp {stamp:.6f} is not after the newest {self._t[-1]:.6f} "
                                              f"(out of order by {back * 1e3:.1f} ms)")
            self._t.append(stamp)
            self._v.append(value)
            return Push(True, reset=reset)

    def _neighbours(self, stamp: float):
        """(t0, v0, t1, v1) around ``stamp``: either side may be None.  Caller holds the lock."""
        ts = self._t
        i = bisect.bisect_left(ts, stamp)
        before = (ts[i - 1], self._v[i - 1]) if i > 0 else (None, None)
        if i < len(ts) and ts[i] == stamp:
            return ts[i], self._v[i], ts[i], self._v[i]
        after = (ts[i], self._v[i]) if i < len(ts) else (None, None)
        return before[0], before[1], after[0], after[1]

    def nearest(self, stamp: float, tolerance_s: float) -> tuple[float, T] | None:
        """The sample nearest ``stamp`` if within ``tolerance_s``, else None."""
        with self._lock:
            if not self._t:
                return None
            t0, v0, t1, v1 = self._neighbours(float(stamp))
        best = None
        for t, v in ((t0, v0), (t1, v1)):
            if t is not None and abs(t - stamp) <= tolerance_s and (best is None or abs(t - stamp) < abs(best[0] - stamp)):
                best = (t, v)
        return best

    def bracket(self, stamp: float, tolerance_s: float):
        """``(t0, v0, t1, v1, w)`` for interpolation with weight ``w`` of ``v1``, or one nearest
        sample as ``(t, v, t, v, 0.0)``, or None when nothing is within ``tolerance_s``.

        Two neighbours are interpolated when the gap between them is at most twice the
        tolerance, i.e. when ``stamp`` is within tolerance of both halves of the gap."""
        stamp = float(stamp)
        with self._lock:
            if not self._t:
                return None
            t0, v0, t1, v1 = self._neighbours(stamp)
        if t0 is not None and t1 is not None:
            if t0 == t1:
                return t0, v0, t0, v0, 0.0
            if t1 - t0 <= 2.0 * tolerance_s:
                return t0, v0, t1, v1, (stamp - t0) / (t1 - t0)
        near = self.nearest(stamp, tolerance_s)
        if near is None:
            return None
        return near[0], near[1], near[0], near[1], 0.0


class AttitudeBuffer(StampBuffer[np.ndarray]):
    """Rotation matrices (3x3) by stamp; :meth:`at` SLERPs between the two neighbours."""

    def at(self, stamp: float, tolerance_s: float) -> np.ndarray | None:
        b = self.bracket(stamp, tolerance_s)
        if b is None:
            return None
        t0, R0, t1, R1, w = b
        if w <= 0.0 or t0 == t1:
            return np.array(R0, dtype=np.float64)
        if w >= 1.0:
            return np.array(R1, dtype=np.float64)
        slerp = Slerp([0.0, 1.0], Rotation.from_matrix(np.stack([R0, R1])))
        return slerp([w]).as_matrix()[0]


class ScalarBuffer(StampBuffer[float]):
    """Scalars (altitude) by stamp; :meth:`at` interpolates linearly between the neighbours."""

    def at(self, stamp: float, tolerance_s: float) -> float | None:
        b = self.bracket(stamp, tolerance_s)
        if b is None:
            return None
        _, v0, _, v1, w = b
        return float(v0) + (float(v1) - float(v0)) * w


class LatestSlot(Generic[T]):
    """A one-slot mailbox: ``put`` overwrites (counting the overwritten item as dropped), ``take``
    blocks for the newest item.  The worker thus always works on the newest frame and latency
    stays bounded however fast frames arrive: nothing ever queues."""

    def __init__(self):
        self._item: T | None = None
        self._cond = threading.Condition()
        self._closed = False
        self.dropped = 0
        self.put_count = 0

    def put(self, item: T):
        with self._cond:
            if self._item is not None:
                self.dropped += 1
            self._item = item
            self.put_count += 1
            self._cond.notify()

    def take(self, timeout: float | None = None) -> T | None:
        """The newest item (removing it), or None on timeout or after :meth:`close`."""
        with self._cond:
            if self._item is None and not self._closed:
                self._cond.wait(timeout)
            item, self._item = self._item, None
            return item

    def close(self):
        with self._cond:
            self._closed = True
            self._cond.notify_all()

    @property
    def closed(self) -> bool:
        return self._closed
