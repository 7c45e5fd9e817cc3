"""The gallery: multi-scale tiles of a reference map, one global descriptor per tile, optional
cached local features per tile, and a versioned, content-keyed cache file.

Tile ground sizes grow in ``scale_step`` (sqrt 2) steps from the nadir footprint at the lowest
altitude to the rectified oblique footprint at the highest, capped by the map itself.  One
gallery, built once, serves every query: the localizer rectifies each query to the GSD of the
level whose tile size matches its footprint (docs/design.md, Gallery).
"""
from __future__ import annotations

import hashlib
import json
import logging
import math
import os
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from anyvisloc_ros.config import GalleryConfig
from anyvisloc_ros.core.features import Features
from anyvisloc_ros.core.gallery_file import MMAP_MIN_BYTES, read_cache_arrays, read_cache_key
from anyvisloc_ros.core.npz import write_npz
from anyvisloc_ros.core.raster import dir_writable  # one writability rule for the map and gallery caches
from anyvisloc_ros.core.refmap import RasterGrid, ReferenceMap
from anyvisloc_ros.errors import GalleryCacheError

log = logging.getLogger(__name__)

# 5: uncompressed entries, the big ones memory-mapped (docs/design.md, Gallery cache).
CACHE_VERSION = 5
#: The rectified oblique footprint reaches about this many nadir footprints (clipped at 4x GSD loss).
OBLIQUE_FOOTPRINT_FACTOR = 2.5


@dataclass(frozen=True)
class TileLevel:
    index: int
    size_m: float     # tile side on the ground
    tile_px: int      # tile image side (a multiple of 32)
    stride_m: float

    @property
    def gsd(self) -> float:
        return self.size_m / self.tile_px


@dataclass(frozen=True)
class GalleryKey:
    """Everything a cache's content depends on.  Any difference makes the cache stale."""

    version: int
    map_hash: str
    descriptor_id: str
    extractor_id: str         # '' when local features are not cached
    tiling: str               # hash of the tiling parameters

    def to_json(self) -> str:
        return json.dumps(asdict(self), sort_keys=True)


@dataclass
class Gallery:
    """Tiles of every level.  Arrays are indexed by tile id."""

    levels: list[TileLevel]
    centres: np.ndarray        # (N, 2) map-frame tile centres
    heights: np.ndarray        # (N,) DSM height at the centre (NaN = none)
    level_of: np.ndarray       # (N,) level index
    descriptors: np.ndarray    # (N, D) float32, L2-normalized
    key: GalleryKey
    feature_kind: str = ''
    kp_offsets: np.ndarray | None = None   # (N+1,) into the ragged feature arrays
    keypoints: np.ndarray | None = None    # (M, 2) tile pixels
    scores: np.ndarray | None = None       # (M,)
    local_desc: np.ndarray | None = None   # (M, Dl)
    vlad_centroids: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.centres)

    @property
    def sizes_m(self) -> np.ndarray:
        return np.array([self.levels[i].size_m for i in self.level_of])

    @property
    def has_features(self) -> bool:
        return self.kp_offsets is not None

    def tile_grid(self, tile_id: int) -> RasterGrid:
        """Pixel <-> map transform of tile ``tile_id``'s image."""
        lv = self.levels[int(self.level_of[tile_id])]
        cx, cy = self.centres[tile_id]
        g = lv.gsd
        half = (lv.tile_px - 1) / 2.0
        return RasterGrid(shape=(lv.tile_px, lv.tile_px), res=(g, g), origin=(cx - half * g, cy + half * g))

    def tile_size_m(self, tile_id: int) -> float:
        return self.levels[int(self.level_of[tile_id])].size_m

    def tile_distance_m(self, a: int, b: int) -> float:
        """Between the centres of tiles ``a`` and ``b``."""
        return float(np.linalg.norm(self.centres[a] - self.centres[b]))

    def tile_bounds(self, tile_id: int) -> tuple[float, float, float, float]:
        lv = self.levels[int(self.level_of[tile_id])]
        cx, cy = self.centres[tile_id]
        h = lv.size_m / 2.0
        return cx - h, cy - h, cx + h, cy + h

    def tile_features(self, tile_id: int, limit: int | None = None) -> Features:
        """The tile's cached features; with ``limit``, only its strongest ``limit`` keypoints
        (they are stored strongest first, so this is a slice)."""
        if not self.has_features:
            raise GalleryCacheError("this gallery was built without cached local features")
        a, b = int(self.kp_offsets[tile_id]), int(self.kp_offsets[tile_id + 1])
        if limit is not None:
            b = min(b, a + int(limit))
        px = self.levels[int(self.level_of[tile_id])].tile_px
        return Features(keypoints=self.keypoints[a:b], scores=self.scores[a:b], descriptors=self.local_desc[a:b],
                        image_size=(px, px), kind=self.feature_kind)

    def descriptors_of(self, tiles: np.ndarray) -> np.ndarray:
        """The global descriptors of ``tiles``: a view when they are one run of tiles (a whole
        level, as stored), since copying 100k rows out of the mapped file every frame cost more
        than the search (docs/benchmarks.md)."""
        if len(tiles) and int(tiles[-1]) - int(tiles[0]) + 1 == len(tiles):
            return self.descriptors[int(tiles[0]):int(tiles[-1]) + 1]
        return self.descriptors[tiles]

    def tiles_of_level(self, level: int) -> np.ndarray:
        return np.flatnonzero(self.level_of == level)

    def tiles_near(self, xy, radius_m: float, level: int | None = None) -> np.ndarray:
        d = np.linalg.norm(self.centres - np.asarray(xy, dtype=np.float64).reshape(1, 2), axis=1)
        ok = d <= radius_m
        if level is not None:
            ok &= self.level_of == level
        return np.flatnonzero(ok)

    def level_for_size(self, size_m: float) -> int:
        """The level whose tile size is nearest ``size_m`` in log scale."""
        sizes = np.array([lv.size_m for lv in self.levels])
        return int(np.argmin(np.abs(np.log(sizes) - math.log(max(size_m, 1e-3)))))

    def manifest(self) -> dict:
        """The JSON the gallery node publishes beside the tiles."""
        return {'key': asdict(self.key), 'tiles': len(self), 'descriptor_dim': int(self.descriptors.shape[1]),
                'levels': [asdict(lv) for lv in self.levels], 'feature_kind': self.feature_kind}

    # -- cache file ------------------------------------------------------------------------
    def save(self, path) -> Path:
        """Atomic write of an uncompressed npz with no object arrays (loadable with
        allow_pickle=False, and memory-mapped by :meth:`load` when big)."""
        arrays = {
            'key': np.array(self.key.to_json()),
            'levels': levels_array(self.levels),
            'centres': self.centres, 'heights': self.heights, 'level_of': self.level_of,
            'descriptors': self.descriptors, 'feature_kind': np.array(self.feature_kind),
        }
        for name in ('kp_offsets', 'keypoints', 'scores', 'local_desc', 'vlad_centroids'):
            v = getattr(self, name)
            if v is not None:
                arrays[name] = v
        return write_npz(path, arrays)

    @classmethod
    def load(cls, path, expected: GalleryKey | None = None, *, mmap_min_bytes: int = MMAP_MIN_BYTES,
             memo_dir: Path | None = None) -> Gallery:
        """Load a cache; raise :class:`GalleryCacheError` naming the file (and the field) when it is
        unreadable, truncated or malformed (see :func:`~anyvisloc_ros.core.gallery_file.read_cache_arrays`)
        or its key differs from ``expected``.  Arrays of ``mmap_min_bytes`` or more (tile descriptors
        and features of a big map) are memory-mapped read-only: the file must then be replaced, never
        rewritten in place, while a gallery uses it (the build and :meth:`save` rename a new file over it).
        Their bytes are checked on the first load of a file only (``memo_dir``, default the user cache)."""
        path = Path(path)
        if expected is not None:
            _check_key(path, GalleryKey(**read_cache_key(path)), expected)
        key_fields, data = read_cache_arrays(path, mmap_min_bytes, memo_dir)
        key = GalleryKey(**key_fields)   # checked against ``expected`` above, before the arrays were read
        levels = [TileLevel(int(r[0]), float(r[1]), int(r[2]), float(r[3])) for r in data['levels']]
        g = cls(levels=levels, centres=data['centres'], heights=data['heights'],
                level_of=data['level_of'].astype(np.int64), descriptors=data['descriptors'], key=key,
                feature_kind=str(data['feature_kind']),
                kp_offsets=data.get('kp_offsets'), keypoints=data.get('keypoints'), scores=data.get('scores'),
                local_desc=data.get('local_desc'), vlad_centroids=data.get('vlad_centroids'))
        g._sort_features_strongest_first(path)
        return g

    def _sort_features_strongest_first(self, path):
        """Caches written before features were stored strongest first (SIFT, ORB) are sorted once
        in memory, so that ``tile_features(limit=...)`` stays a slice of the strongest."""
        if self.kp_offsets is None or len(self.scores) < 2 or isinstance(self.scores, np.memmap):
            return   # a cache big enough to be mapped is of version 5: written strongest first
        d = np.diff(self.scores)
        inside = np.ones(len(d), dtype=bool)
        starts = self.kp_offsets[1:-1]
        inside[starts[(starts > 0) & (starts < len(self.scores))] - 1] = False
        if not np.any(d[inside] > 0):
            return
        tile = np.repeat(np.arange(len(self.centres)), np.diff(self.kp_offsets))
        order = np.lexsort((-self.scores, tile))
        self.keypoints, self.scores, self.local_desc = self.keypoints[order], self.scores[order], self.local_desc[order]
        log.info("gallery cache %s: tile features re-ordered strongest first", path)


def levels_array(levels: list[TileLevel]) -> np.ndarray:
    """The levels as the cache file stores them (one row: index, size, tile px, stride)."""
    return np.array([[lv.index, lv.size_m, lv.tile_px, lv.stride_m] for lv in levels])


def _check_key(path: Path, key: GalleryKey, expected: GalleryKey) -> None:
    if key != expected:
        diff = [f for f in asdict(key) if getattr(key, f) != getattr(expected, f)]
        raise GalleryCacheError(f"gallery cache {path} is stale: {', '.join(diff)} changed")


# -- tiling -------------------------------------------------------------------------------

def _ceil32(v: float) -> int:
    return int(max(32, 32 * math.ceil(v / 32.0)))


def plan_levels(refmap: ReferenceMap, cfg: GalleryConfig) -> list[TileLevel]:
    xmin, ymin, xmax, ymax = refmap.bounds
    map_side = min(xmax - xmin, ymax - ymin)
    span = 2.0 * math.tan(math.radians(cfg.hfov_deg) / 2.0)
    s_min = cfg.altitude_min_m * span
    s_max = min(cfg.altitude_max_m * span * OBLIQUE_FOOTPRINT_FACTOR, map_side)
    map_gsd = min(refmap.ortho.res)
    levels = []
    size = min(s_min, map_side)
    while len(levels) < cfg.max_levels:
        # A tile never samples the map finer than the map itself.
        px = min(cfg.tile_px, _ceil32(size / map_gsd))
        levels.append(TileLevel(index=len(levels), size_m=size, tile_px=px, stride_m=size * (1.0 - cfg.overlap)))
        if size >= s_max * 0.999:
            break
        size = min(size * cfg.scale_step, s_max)
    return levels


def tile_centres(refmap: ReferenceMap, level: TileLevel) -> np.ndarray:
    """Regular grid of centres covering the map; edge tiles are pulled inside the map."""
    xmin, ymin, xmax, ymax = refmap.bounds

    def axis(lo, hi):
        half = level.size_m / 2.0
        if hi - lo <= level.size_m:
            return np.array([(lo + hi) / 2.0])
        n = int(math.ceil((hi - lo - level.size_m) / level.stride_m)) + 1
        return np.linspace(lo + half, hi - half, n)

    xs, ys = axis(xmin, xmax), axis(ymin, ymax)
    gx, gy = np.meshgrid(xs, ys[::-1])  # north-first rows, like the map
    return np.stack([gx.ravel(), gy.ravel()], axis=1)


def tiling_hash(cfg: GalleryConfig, levels: list[TileLevel]) -> str:
    body = json.dumps({'levels': [asdict(lv) for lv in levels], 'overlap': cfg.overlap}, sort_keys=True)
    return hashlib.sha256(body.encode()).hexdigest()[:16]


def read_tile(refmap: ReferenceMap, centre, level: TileLevel) -> np.ndarray:
    """The tile image at the level's GSD (RGB uint8, tile_px square)."""
    cx, cy = centre
    h = level.size_m / 2.0
    img, _ = refmap.read_ortho_region(cx - h, cy - h, cx + h, cy + h, level.gsd)
    if img.shape[:2] != (level.tile_px, level.tile_px):
        import cv2  # noqa: PLC0415 - only for the rare off-by-one region size
        img = cv2.resize(img, (level.tile_px, level.tile_px), interpolation=cv2.INTER_AREA)
    return img


def cache_glob(refmap: ReferenceMap) -> str:
    """The file names of every cache of this map and mode, whatever their key."""
    return f"gallery_{refmap.name}_{refmap.mode}_*.npz"


def default_cache_path(refmap: ReferenceMap, cfg: GalleryConfig, key: GalleryKey) -> Path:
    """``cache_dir`` if set; else ``<map folder>/.anyvisloc_cache`` when writable; else the user cache."""
    name = cache_glob(refmap).replace('*', hashlib.sha256(key.to_json().encode()).hexdigest()[:12])
    if cfg.cache_dir:
        return Path(cfg.cache_dir) / name
    src = getattr(refmap, 'ortho_path', None)
    if src is not None and dir_writable(Path(src).parent):
        return Path(src).parent / '.anyvisloc_cache' / name
    base = Path(os.environ.get('XDG_CACHE_HOME', Path.home() / '.cache')) / 'anyvisloc_ros'
    return base / name
