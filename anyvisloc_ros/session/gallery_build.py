"""The gallery node's state for its diagnostics: cache state, build progress, tiles, publications."""
from __future__ import annotations

import math
import threading
import time
from pathlib import Path

from anyvisloc_ros.session.diagnostics import Level, Status

IDLE, BUILDING, READY, FAILED = 'idle', 'building', 'ready', 'failed'


class GalleryBuild:
    """One build at a time (:meth:`begin` refuses a second), then READY with the gallery's size and
    cache file, or FAILED with the error; publications are counted."""

    def __init__(self, clock=time.monotonic):
        self._clock = clock
        self._lock = threading.Lock()
        self.state = IDLE
        self.error = ''
        self.builds = 0
        self.publications = 0
        self.tiles = 0
        self.levels = 0
        self.cache_file: Path | None = None
        self.cache_state = 'none'      # 'loaded' (the cache file existed), 'written' (built and saved)
        self.build_s = float('nan')
        self._started = 0.0
        self._started_wall = 0.0

    def begin(self) -> bool:
        with self._lock:
            if self.state == BUILDING:
                return False
            self.state, self.error = BUILDING, ''
            self._started = self._clock()
            self._started_wall = time.time()
            return True

    def done(self, tiles: int, levels: int, cache_file: Path | None):
        with self._lock:
            self.state = READY
            self.builds += 1
            self.tiles, self.levels = int(tiles), int(levels)
            self.build_s = self._clock() - self._started
            self.cache_file = cache_file
            # A cache file older than this build was loaded, a newer one written by it.
            mtime = Path(cache_file).stat().st_mtime if cache_file is not None and Path(cache_file).exists() else None
            self.cache_state = 'none' if mtime is None else 'loaded' if mtime < self._started_wall else 'written'

    def failed(self, error: str):
        with self._lock:
            self.state, self.error = FAILED, error
            self.build_s = self._clock() - self._started

    def published(self):
        with self._lock:
            self.publications += 1

    def status(self, name: str, hardware_id: str = '') -> Status:
        with self._lock:
            running = self._clock() - self._started if self.state == BUILDING else None
            build_s = running if running is not None else self.build_s
            values = {'state': self.state, 'tiles': str(self.tiles), 'levels': str(self.levels),
                      'cache_state': self.cache_state, 'cache_file': str(self.cache_file or ''),
                      'builds': str(self.builds), 'publications': str(self.publications),
                      'build_s': 'n/a' if math.isnan(build_s) else f"{build_s:.1f}", 'error': self.error}
            state, error, tiles, pubs = self.state, self.error, self.tiles, self.publications
        if state == FAILED:
            return Status(name, Level.ERROR, f"gallery build failed: {error}", hardware_id, values)
        if state == BUILDING:
            return Status(name, Level.WARN if pubs == 0 else Level.OK,
                          f"building the gallery ({running:.0f} s)", hardware_id, values)
        if state == IDLE:
            return Status(name, Level.WARN, 'no gallery yet', hardware_id, values)
        return Status(name, Level.OK, f"{tiles} tiles published", hardware_id, values)
