"""The localizer's own map files, watched while it runs (docs/design.md, Faults).

The DSM (and a large ortho) is memory-mapped: a file truncated or rewritten in place under the
map raises SIGBUS on the next read of a lost page, which no Python handler survives.  So the
files are stat'ed before every frame (cheap) and on every diagnostics tick; once one changed,
the map is not read again: every frame is a NO_FIX ``map_changed`` and the status is ERROR
until the node is restarted.  A restart, not a reload, because the map fixes more than pixels
(content hash, geo anchor, grid convergence) and swapping it in flight must be a deliberate act.
"""
from __future__ import annotations

import logging
import threading

from anyvisloc_ros.session.diagnostics import Level, Status
from anyvisloc_ros.session.file_watch import FileWatch

log = logging.getLogger(__name__)

#: The NO_FIX reason of every frame after the node's map files changed on disk.
MAP_CHANGED = 'map_changed'


class MapGuard:
    """Latches the first change of the watched map files (see the module docstring)."""

    concern = 'map'

    def __init__(self, watch: FileWatch, logger=log):
        self._watch = watch
        self._log = logger
        self._lock = threading.Lock()
        self.changes: list[str] = []

    def check(self) -> bool:
        """True once any watched file changed (stays true: a restart is needed)."""
        with self._lock:
            if self.changes:
                return True
            changes = self._watch.changes()
            if not changes:
                return False
            self.changes = changes
        self._log.error(f"map files changed on disk: {'; '.join(changes)}; the map is no longer read "
                        f"(every frame NO_FIX {MAP_CHANGED}): restart the localizer to use the new map")
        return True

    def blocked(self) -> tuple[str, str] | None:
        if not self.check():
            return None
        return MAP_CHANGED, f"map files changed on disk ({'; '.join(self.changes)}): restart the localizer"

    def status(self, name: str, hardware_id: str = '') -> Status:
        changed = self.check()
        values = {'map_files': ', '.join(str(p) for p in self._watch.paths), 'changes': '; '.join(self.changes)}
        if changed:
            return Status(name, Level.ERROR, f"map files changed on disk: restart the localizer "
                                             f"({'; '.join(self.changes)})", hardware_id, values)
        return Status(name, Level.OK, 'map files unchanged since start', hardware_id, values)
