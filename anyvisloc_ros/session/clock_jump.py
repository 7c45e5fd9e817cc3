"""Clock jumps of the node's time source (docs/design.md, Faults).

Under ``use_sim_time`` the node's clock follows /clock, which goes back when a bag loops or a
simulator resets.  Samples stamped on the old timeline would then pair wrongly with new images
and the last fix would be "in the future", so the node resets its sync buffers, liveness and
last fix (:meth:`~anyvisloc_ros.session.LocalizerSession.reset_timeline`) and reports the jump
here: WARN for ``hold_s`` (on the new timeline), then OK again.
"""
from __future__ import annotations

import logging
import threading
import time

from anyvisloc_ros.session.diagnostics import Level, Status

log = logging.getLogger(__name__)

#: A clock step back by more than this is a new timeline (the stamp buffers use the same limit).
BACK_JUMP_S = 1.0


class ClockJumps:
    """Counts backward jumps of ``clock`` and holds a WARN after each (see the module docstring)."""

    concern = 'clock'

    def __init__(self, source: str, hold_s: float = 3.0, logger=log, clock=time.monotonic):
        self.source = source
        self.hold_s = float(hold_s)
        self._log = logger
        self._clock = clock
        self._lock = threading.Lock()
        self.jumps = 0
        self.last_jump_s = 0.0
        self._at: float | None = None

    def jumped(self, delta_s: float):
        """The clock moved by ``delta_s`` (< 0: back); call after the new time is in effect."""
        self._log.warning(f"clock ({self.source}) jumped back {-delta_s:.1f} s (a bag looped or a simulator "
                          f"reset): sync buffers, liveness and the last fix reset; localizing on the new timeline")
        with self._lock:
            self.jumps += 1
            self.last_jump_s = float(delta_s)
            self._at = self._clock()

    def blocked(self) -> tuple[str, str] | None:
        return None

    def status(self, name: str, hardware_id: str = '') -> Status:
        now = self._clock()
        with self._lock:
            at, jumps, delta = self._at, self.jumps, self.last_jump_s
        values = {'clock': self.source, 'jumps_back': str(jumps),
                  'last_jump_s': f"{delta:.3f}" if jumps else 'n/a'}
        if at is not None and now - at <= self.hold_s:
            return Status(name, Level.WARN, f"clock ({self.source}) jumped back {-delta:.1f} s "
                                            f"{max(now - at, 0.0):.0f} s ago", hardware_id, values)
        return Status(name, Level.OK, f"clock ({self.source}) steady", hardware_id, values)
