"""A gallery build in chunks of tiles, resumable after an interruption (docs/design.md, Gallery cache).

The build of a city-size map runs for an hour; a crash or Ctrl-C must not throw it away.  Every
``chunk_tiles`` tiles the finished arrays go to ``<cache>.partial/chunk_NNNNNN.npz`` (written to a
temporary name and renamed, so a chunk file is whole or absent) beside ``plan.json``, the cache key
and tiling the chunks belong to.  A restarted build with the same plan keeps the chunks that are
whole, in order, and extracts only the tiles after them; any other plan discards the folder.  The
cache file is then written by streaming the chunks into it, one chunk in memory at a time, and the
folder is removed.
"""
from __future__ import annotations

import contextlib
import fcntl
import json
import logging
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from anyvisloc_ros.core.npz import StreamedArray, load_npz, write_npz
from anyvisloc_ros.errors import GalleryCacheError

__all__ = ['CHUNK_TILES', 'ChunkArrays', 'PartialBuild', 'build_lock', 'lock_path']

log = logging.getLogger(__name__)

#: Tiles per chunk: about a minute of extraction, and a few tens of MB of features, per chunk.
CHUNK_TILES = 256
_FEATURE_ARRAYS = ('keypoints', 'scores', 'local_desc')


@dataclass
class ChunkArrays:
    """What the build extracted for tiles ``start .. start + len(descriptors)``."""

    start: int
    descriptors: np.ndarray          # (n, D) float32
    counts: np.ndarray | None = None  # (n,) keypoints per tile; None without local features
    keypoints: np.ndarray | None = None
    scores: np.ndarray | None = None
    local_desc: np.ndarray | None = None
    feature_kind: str = ''


def lock_path(cache_path) -> Path:
    """The lock file ``<cache>.lock`` of one cache file's build."""
    return Path(cache_path).with_name(Path(cache_path).name + '.lock')


@contextlib.contextmanager
def build_lock(cache_path, wait: bool = True):
    """Hold the build of one cache file for this process: two builders of the same file (a gallery
    node and an evaluation sharing a cache folder) would resume from each other's chunks and
    remove them under each other.  A second one waits here; the lock file ``<cache>.lock``
    stays beside the cache (an advisory ``flock``, released when the process dies).

    Yields True once held.  With ``wait=False`` it yields False at once, holding nothing, when
    another process holds it (the cache pruner leaves such a cache alone)."""
    path = lock_path(cache_path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, 'a+') as fh:
        try:
            fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            if not wait:
                yield False
                return
            log.info("gallery cache %s: another process is building it; waiting", cache_path)
            fcntl.flock(fh, fcntl.LOCK_EX)
        try:
            yield True
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


class PartialBuild:
    """The ``.partial`` folder of one cache file: which chunks are done, and writing the rest."""

    def __init__(self, cache_path, plan: dict, chunk_tiles: int = CHUNK_TILES):
        if chunk_tiles < 1:
            raise ValueError(f"chunk_tiles must be >= 1, got {chunk_tiles}")
        self.cache_path = Path(cache_path)
        self.dir = self.cache_path.with_name(self.cache_path.name + '.partial')
        self.plan = {**plan, 'chunk_tiles': int(chunk_tiles)}
        self.tiles = int(plan['tiles'])
        self.chunk_tiles = int(chunk_tiles)
        self.n_chunks = -(-self.tiles // self.chunk_tiles)
        self.done = self._resume()

    # -- what is there -------------------------------------------------------------------------
    def _chunk_path(self, i: int) -> Path:
        return self.dir / f"chunk_{i:06d}.npz"

    def _resume(self) -> int:
        """The number of whole chunks kept from an earlier run of the same plan."""
        plan_file = self.dir / 'plan.json'
        if self.dir.exists():
            try:
                same = json.loads(plan_file.read_text()) == self.plan
            except (OSError, ValueError):
                same = False
            if not same:
                log.info("gallery build %s: discarding a partial build of another key or tiling", self.dir)
                shutil.rmtree(self.dir)
        self.dir.mkdir(parents=True, exist_ok=True)
        if not plan_file.exists():
            plan_file.write_text(json.dumps(self.plan, sort_keys=True))
        done = 0
        while done < self.n_chunks and self._chunk_path(done).exists():
            try:
                self._read(done)
            except GalleryCacheError as e:
                log.warning("%s; extracting its tiles again", e)
                break
            done += 1
        for stale in sorted(self.dir.glob('chunk_*.npz')):
            if int(stale.stem.split('_')[1]) >= done:
                stale.unlink()
        if done:
            log.info("gallery build %s: resuming after %d of %d tiles", self.dir, self.start_of(done), self.tiles)
        return done

    def start_of(self, chunk: int) -> int:
        return min(chunk * self.chunk_tiles, self.tiles)

    def codebook(self) -> np.ndarray | None:
        """The VLAD centroids an earlier run of this plan fitted (the chunks were described with them)."""
        p = self.dir / 'codebook.npz'
        if not p.exists():
            return None
        return self._load(p)['centroids']

    def save_codebook(self, centroids: np.ndarray) -> None:
        write_npz(self.dir / 'codebook.npz', {'centroids': np.asarray(centroids, np.float32)})

    # -- chunks --------------------------------------------------------------------------------
    def write(self, chunk: int, arrays: ChunkArrays) -> None:
        a, b = self.start_of(chunk), self.start_of(chunk + 1)
        if arrays.start != a or len(arrays.descriptors) != b - a:
            raise ValueError(f"chunk {chunk} holds tiles {a}..{b}, got {arrays.start}+{len(arrays.descriptors)}")
        out = {'tiles': np.array([a, b], np.int64), 'descriptors': arrays.descriptors,
               'feature_kind': np.array(arrays.feature_kind)}
        if arrays.counts is not None:
            out.update(counts=arrays.counts.astype(np.int64), keypoints=arrays.keypoints, scores=arrays.scores,
                       local_desc=arrays.local_desc)
        write_npz(self._chunk_path(chunk), out)
        self.done = chunk + 1

    def _load(self, path: Path, only=None) -> dict:
        def error(name, problem):
            return GalleryCacheError(f"gallery build chunk {path}" + (f": field {name!r}" if name else '')
                                     + f": {problem}")
        return load_npz(path, error, only=only)

    def _read(self, chunk: int, only=None) -> dict:
        """A chunk's arrays, checked against its place in the plan and against each other."""
        path = self._chunk_path(chunk)
        d = self._load(path, only=None if only is None else {'tiles', 'counts', *only})
        a, b = self.start_of(chunk), self.start_of(chunk + 1)
        bad = None
        if 'tiles' not in d or d['tiles'].tolist() != [a, b]:
            bad = f"does not hold tiles {a}..{b}"
        elif only is None:
            bad = _inconsistent(d, b - a)
        if bad:
            raise GalleryCacheError(f"gallery build chunk {path}: {bad}")
        return d

    # -- the cache file ------------------------------------------------------------------------
    def finish(self, head: dict[str, np.ndarray], with_features: bool) -> Path:
        """Write the cache: ``head`` (the small arrays, in order) and the chunks' arrays streamed
        after it; then remove the partial folder."""
        if self.done != self.n_chunks:
            raise ValueError(f"{self.done} of {self.n_chunks} chunks are built")
        firsts = self._read(0) if self.n_chunks else {}
        dim = firsts['descriptors'].shape[1] if self.n_chunks else 1
        arrays = dict(head)
        arrays['descriptors'] = StreamedArray((self.tiles, dim), np.float32, lambda: self._stream('descriptors'))
        if with_features:
            counts = np.concatenate([self._read(i, only=())['counts'] for i in range(self.n_chunks)]) \
                if self.n_chunks else np.zeros(0, np.int64)
            m = int(counts.sum())
            arrays['kp_offsets'] = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
            for name in _FEATURE_ARRAYS:
                first = firsts.get(name, np.zeros((0, 1) if name != 'scores' else 0, np.float32))
                arrays[name] = StreamedArray((m, *first.shape[1:]), first.dtype, lambda n=name: self._stream(n))
        path = write_npz(self.cache_path, arrays)
        shutil.rmtree(self.dir, ignore_errors=True)
        return path

    def _stream(self, name: str):
        for i in range(self.n_chunks):
            yield self._read(i, only=(name,))[name]

    def feature_kind(self) -> str:
        return str(self._read(0, only=('feature_kind',))['feature_kind']) if self.n_chunks else ''


def _inconsistent(d: dict, n: int) -> str | None:
    desc = d.get('descriptors')
    if desc is None or desc.ndim != 2 or len(desc) != n or desc.dtype != np.float32:
        return f"descriptors must be ({n}, D) float32"
    if 'counts' not in d:
        return None
    counts = d['counts']
    if counts.shape != (n,) or counts.dtype.kind not in 'iu' or np.any(counts < 0):
        return f"counts must be {n} keypoint counts"
    m = int(counts.sum())
    for name in _FEATURE_ARRAYS:
        if name not in d or len(d[name]) != m:
            return f"{name} must have {m} rows"
    return None
