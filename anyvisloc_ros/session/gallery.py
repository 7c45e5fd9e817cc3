"""Gallery acceptance: is the published gallery one this localizer may use, and is its publisher
still there (docs/design.md, Gallery)?

The gallery node latches a manifest and a cloud.  They are checked against this node's own map
(content hash) and global descriptor (model id); a mismatch is refused.  When the manifest names
a readable cache file whose key matches, its tile features are used, else the tiles are
re-extracted on demand.  The publisher's presence is tracked so a dead gallery node shows in the
diagnostics although the last accepted gallery stays in use (its data is still right).
"""
from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from anyvisloc_ros.codec import cloud_to_gallery, manifest_mismatches, parse_manifest
from anyvisloc_ros.core.gallery import Gallery, GalleryCacheError, GalleryKey
from anyvisloc_ros.session.diagnostics import Level, Status

log = logging.getLogger(__name__)

WAITING, OK, MISMATCH = 'waiting', 'ok', 'mismatch'


def resolve_path(p: str) -> Path:
    """``p`` with ``~`` expanded, relative to the current working directory."""
    path = Path(p).expanduser()
    return path if path.is_absolute() else Path.cwd() / path


@dataclass(frozen=True)
class Accepted:
    """A gallery that passed the checks, and where its tile features come from."""

    gallery: Gallery
    source: str


class GalleryAcceptance:
    """Holds the newest manifest and cloud (thread-safe stores from callbacks) and decides, on
    :meth:`update` in the worker, whether to accept them.

    ``own_map_hash`` is this node's map content hash (None: it could not be computed, so nothing
    is accepted); ``descriptor`` the node's global descriptor (its ``model_id`` must match, and a
    VLAD codebook is taken from the manifest; None while the models are not loaded: nothing is
    checked until it is set); ``use`` turns an accepted gallery into the thing the
    session localizes with (a :class:`~anyvisloc_ros.core.localizer.Localizer`)."""

    def __init__(self, descriptor, use: Callable[[Gallery], object], use_cached_features: bool = True,
                 context: str = '', logger=log, lost_after_s: float = 2.0, clock=time.monotonic):
        self.descriptor = descriptor
        self._use = use
        self.use_cached_features = use_cached_features
        self.context = context
        self._log = logger
        self._clock = clock
        self.lost_after_s = float(lost_after_s)
        self.own_map_hash: str | None = None
        self.state = WAITING
        self.detail = 'no gallery received yet'
        self.accepted_count = 0
        self._lock = threading.Lock()
        self._manifest_text: str | None = None
        self._cloud = None
        self._dirty = False
        self._publishers: int | None = None   # None: never counted
        self._publisher_gone_since: float | None = None
        self._said_lost = False

    # -- stores (callbacks) ---------------------------------------------------------------------
    def on_manifest(self, text: str):
        with self._lock:
            self._manifest_text, self._dirty = text, True

    def on_cloud(self, cloud):
        with self._lock:
            self._cloud, self._dirty = cloud, True

    def publishers_seen(self, count: int):
        """The number of publishers of the manifest topic now (from the node's graph); the loss
        (after ``lost_after_s``) and the return of the publisher are logged once each."""
        now = self._clock()
        with self._lock:
            back = count > 0 and self._said_lost
            if count > 0:
                self._publisher_gone_since, self._said_lost = None, False
            elif self._publisher_gone_since is None:
                self._publisher_gone_since = now
            gone = self._publisher_gone_since
            lost = not self._said_lost and gone is not None and now - gone >= self.lost_after_s
            self._said_lost |= lost
            self._publishers = int(count)
        if lost:
            self._log.warning(f"gallery node gone: no publisher of the gallery manifest for {now - gone:.0f} s; "
                              + ('localizing on the last gallery' if self.state == OK else 'no gallery to use'))
        elif back:
            self._log.info('gallery node back: its next publication is checked as any other')

    def restart_liveness(self):
        """The clock jumped back: a publisher absence timed on the old timeline counts again from
        the next :meth:`publishers_seen`."""
        with self._lock:
            self._publisher_gone_since, self._said_lost = None, False

    @property
    def dirty(self) -> bool:
        return self._dirty

    # -- the decision (worker) ------------------------------------------------------------------
    def update(self):
        """Check the newest pair; returns what ``use`` made of an accepted gallery, False when the
        pair was refused, and None when nothing changed (or one of the pair is still missing)."""
        with self._lock:
            text, cloud = self._manifest_text, self._cloud
            if text is None or cloud is None or self.descriptor is None:
                return None   # the pair is incomplete, or the models are not loaded yet
            self._dirty = False
        try:
            m = parse_manifest(text)
        except ValueError as e:
            return self._refuse(str(e))
        if int(cloud.width) * int(cloud.height) != int(m['tiles']):
            # One of the pair is from an older publication (a rebuild in progress): wait for the other.
            self.detail = 'cloud and manifest disagree on the tile count; waiting'
            return None
        if self.own_map_hash is None:
            return self._refuse("this node could not hash its own map")
        # VLAD learns its codebook from the gallery's map: the query side must use the same one.
        if m.get('vlad_centroids') is not None and hasattr(self.descriptor, 'codebook'):
            from anyvisloc_ros.core.retrieval import VladCodebook  # noqa: PLC0415
            self.descriptor.codebook = VladCodebook(np.asarray(m['vlad_centroids'], np.float32))
        bad = manifest_mismatches(m, self.own_map_hash, self.descriptor.model_id)
        if bad:
            return self._refuse('; '.join(bad) + (f" ({self.context})" if self.context else ''))
        try:
            acc = self._gallery(m, cloud)
            user = self._use(acc.gallery)
        except (ValueError, TypeError, KeyError) as e:
            return self._refuse(f"cannot rebuild the gallery: {e}")
        self.state, self.detail = OK, f"{len(acc.gallery)} tiles from {acc.source}"
        self.accepted_count += 1
        self._log.info(f"gallery ok: {self.detail}")
        return user

    def _gallery(self, m: dict, cloud) -> Accepted:
        cache = m.get('cache_path') or ''
        if self.use_cached_features and cache and resolve_path(cache).exists():
            try:
                g = Gallery.load(resolve_path(cache), expected=GalleryKey(**m['key']))
                if g.has_features:
                    return Accepted(g, f"cache file {cache} (with tile features)")
            except (GalleryCacheError, TypeError) as e:
                self._log.info(f"gallery cache {cache} not used: {e}")
        return Accepted(cloud_to_gallery(cloud, m), 'topic (tile features re-extracted on demand)')

    def _refuse(self, detail: str) -> bool:
        self.state, self.detail = MISMATCH, detail
        self._log.error(f"gallery mismatch: {detail}; refusing it (no fixes until a matching gallery arrives)")
        return False

    def fail(self, detail: str):
        """This node cannot check any gallery (e.g. its own map cannot be hashed)."""
        self.state, self.detail = MISMATCH, detail
        self._log.error(detail)

    # -- diagnostics ----------------------------------------------------------------------------
    def status(self, name: str, hardware_id: str = '') -> Status:
        now = self._clock()
        with self._lock:
            pubs, gone_since = self._publishers, self._publisher_gone_since
        gone_s = None if gone_since is None else now - gone_since
        values = {'gallery': self.state, 'gallery_detail': self.detail,
                  'publishers': 'n/a' if pubs is None else str(pubs),
                  'accepted': str(self.accepted_count)}
        if gone_s is not None:
            values['publisher_gone_s'] = f"{gone_s:.1f}"
        lost = gone_s is not None and gone_s >= self.lost_after_s
        if self.state == MISMATCH:
            level, msg = Level.ERROR, f"gallery mismatch: {self.detail}"
        elif self.state == WAITING:
            level, msg = (Level.STALE, 'no gallery publisher') if lost else (Level.WARN, 'waiting for the gallery')
        elif lost:
            level, msg = Level.WARN, f"gallery node gone {gone_s:.0f} s ago: localizing on the last gallery"
        else:
            level, msg = Level.OK, self.detail
        return Status(name=name, level=level, message=msg, hardware_id=hardware_id, values=values)
