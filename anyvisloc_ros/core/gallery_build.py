"""Building the gallery: load its cache when the key matches, else extract every tile (global
descriptor, and local features when cached) chunk by chunk, resumable, one builder per cache file
(docs/design.md, Gallery cache).  :mod:`.gallery` holds what a built gallery is."""
from __future__ import annotations

import logging
import time
from pathlib import Path

import numpy as np

from anyvisloc_ros.config import GalleryConfig
from anyvisloc_ros.core.gallery import (CACHE_VERSION, Gallery, GalleryKey, TileLevel, cache_glob,
                                        default_cache_path, levels_array, plan_levels, read_tile, tile_centres,
                                        tiling_hash)
from anyvisloc_ros.core.gallery_chunks import CHUNK_TILES, ChunkArrays, PartialBuild, build_lock
from anyvisloc_ros.core.refmap import ReferenceMap
from anyvisloc_ros.errors import GalleryCacheError

__all__ = ['build_gallery', 'cache_plan']

log = logging.getLogger(__name__)


def _extractor_id(extractor) -> str:
    top_k = getattr(getattr(extractor, 'cfg', None), 'top_k', None)
    return f"{extractor.name}:{getattr(extractor, 'model_id', '')}:{top_k}"


def _needs_codebook(descriptor) -> bool:
    # VLAD learns its codebook from this map's tiles; the codebook then lives in the cache.
    return hasattr(descriptor, 'fit') and getattr(descriptor, 'codebook', 'n/a') is None


def _restore_codebook(descriptor, g: Gallery):
    if _needs_codebook(descriptor):
        if g.vlad_centroids is None:
            raise GalleryCacheError("gallery cache has no VLAD codebook for a VLAD descriptor")
        from anyvisloc_ros.core.retrieval import VladCodebook  # noqa: PLC0415
        descriptor.codebook = VladCodebook(g.vlad_centroids)


def _tile_plan(refmap: ReferenceMap, levels: list[TileLevel]) -> tuple[np.ndarray, np.ndarray]:
    centres, level_of = [], []
    for lv in levels:
        c = tile_centres(refmap, lv)
        centres.append(c)
        level_of.append(np.full(len(c), lv.index))
    return np.concatenate(centres), np.concatenate(level_of)


def build_gallery(refmap: ReferenceMap, cfg: GalleryConfig, descriptor, extractor=None, *,
                  cache_path=None, progress: bool = True, batch: int = 16, chunk_tiles: int = CHUNK_TILES) -> Gallery:
    """Load the gallery from its cache when the cache matches, else build and cache it.

    ``descriptor`` is a retrieval.GlobalDescriptor, ``extractor`` a features.Extractor (or None to
    skip local features).  Only one tile image is in memory at a time (plus one batch), and the
    extracted arrays of one chunk of ``chunk_tiles`` tiles: finished chunks go to disk, and a
    build interrupted and run again resumes after the last of them (:mod:`.gallery_chunks`).
    """
    levels = plan_levels(refmap, cfg)
    want_features = bool(cfg.cache_local_features and extractor is not None)
    key, default = cache_plan(refmap, cfg, descriptor, extractor)
    path = Path(cache_path) if cache_path else default
    g = _load_cached(path, key, descriptor)
    if g is not None:
        return g
    with build_lock(path):
        # another process may have built it while this one waited for the lock
        g = _load_cached(path, key, descriptor, quiet=True)
        return g if g is not None else _build(refmap, cfg, levels, key, path, descriptor, extractor, want_features,
                                              progress, batch, chunk_tiles)


def cache_plan(refmap: ReferenceMap, cfg: GalleryConfig, descriptor, extractor=None) -> tuple[GalleryKey, Path]:
    """The key of this map's gallery under this configuration, and where its cache file goes."""
    want_features = bool(cfg.cache_local_features and extractor is not None)
    key = GalleryKey(version=CACHE_VERSION, map_hash=refmap.content_hash(), descriptor_id=descriptor.model_id,
                     extractor_id=_extractor_id(extractor) if want_features else '',
                     tiling=tiling_hash(cfg, plan_levels(refmap, cfg)))
    return key, default_cache_path(refmap, cfg, key)


def _load_cached(path: Path, key: GalleryKey, descriptor, quiet: bool = False) -> Gallery | None:
    if not path.exists():
        return None
    try:
        g = Gallery.load(path, expected=key)
    except GalleryCacheError as e:
        if not quiet:
            log.warning("%s; rebuilding", e)
        return None
    _restore_codebook(descriptor, g)
    log.info("gallery cache %s: %d tiles, loaded", path, len(g))
    return g


def _build(refmap, cfg: GalleryConfig, levels, key: GalleryKey, path: Path, descriptor, extractor,
           want_features: bool, progress: bool, batch: int, chunk_tiles: int) -> Gallery:
    t0 = time.perf_counter()
    centres, level_of = _tile_plan(refmap, levels)
    n = len(centres)
    # A chunk boundary is a batch boundary, so a resumed build describes the same batches.
    chunk_tiles = max(batch, chunk_tiles // batch * batch)
    part = PartialBuild(path, {'key': key.to_json(), 'tiles': n}, chunk_tiles)
    codebook = None
    if _needs_codebook(descriptor):
        codebook = part.codebook()
        if codebook is None:
            sample = np.random.default_rng(0).choice(n, size=min(n, 64), replace=False)
            codebook = descriptor.fit([read_tile(refmap, centres[i], levels[level_of[i]]) for i in sample]).centroids
            part.save_codebook(codebook)
        from anyvisloc_ros.core.retrieval import VladCodebook  # noqa: PLC0415
        descriptor.codebook = VladCodebook(codebook)
    resumed = part.start_of(part.done)
    from tqdm import tqdm  # noqa: PLC0415
    with tqdm(total=n, initial=resumed, desc=f"gallery {refmap.name}/{refmap.mode}", unit='tile',
              disable=not progress, mininterval=1.0) as bar:
        for c in range(part.done, part.n_chunks):
            tiles = range(part.start_of(c), part.start_of(c + 1))
            part.write(c, _extract_chunk(refmap, levels, centres, level_of, tiles, descriptor,
                                         extractor if want_features else None, batch, bar))
    head = {'key': np.array(key.to_json()),
            'levels': levels_array(levels),
            'centres': centres, 'heights': refmap.dsm_height(centres), 'level_of': level_of,
            'feature_kind': np.array(part.feature_kind() if want_features else '')}
    if codebook is not None:
        head['vlad_centroids'] = codebook
    part.finish(head, with_features=want_features)
    g = Gallery.load(path, expected=key)
    log.info("gallery cache %s: %d tiles in %d levels, built in %.1f s (%d tiles extracted, %d resumed)",
             path, n, len(levels), time.perf_counter() - t0, n - resumed, resumed)
    _tell_other_caches(path, refmap)
    return g


def _tell_other_caches(path: Path, refmap) -> None:
    """Caches are named by their key, so a new model, tiling or map leaves the old file beside
    the new one (a city's is gigabytes). A build deletes nothing (another configuration may use
    it); the log names them and the command that prunes those nothing can use."""
    others = sorted(p for p in path.parent.glob(cache_glob(refmap)) if p != path)
    if others:
        mib = sum(p.stat().st_size for p in others) / 2 ** 20
        log.warning("other gallery caches of %s/%s in %s, not used by this configuration: %s (%.0f MiB); "
                    "`anyvisloc gallery-cache MAP` tells which no configuration can use, and --prune deletes "
                    "them", refmap.name, refmap.mode, path.parent,
                    ', '.join(p.name for p in others), mib)


def _extract_chunk(refmap, levels, centres, level_of, tiles: range, descriptor, extractor, batch: int,
                   bar) -> ChunkArrays:
    """Global descriptors (and local features, with ``extractor``) of the tiles ``tiles``."""
    descs, kps, scs, lds, counts = [], [], [], [], []
    kind = ''
    pending = []
    for i in tiles:
        img = read_tile(refmap, centres[i], levels[level_of[i]])
        if extractor is not None:
            f = extractor.extract(img)
            f = f.subset(np.argsort(-f.scores, kind='stable'))   # strongest first: see tile_features(limit)
            kps.append(f.keypoints.astype(np.float32))
            scs.append(f.scores.astype(np.float32))
            # float16 halves the cache (hundreds of MB for a town); matching similarity is unaffected.
            lds.append(f.descriptors.astype(np.float16) if f.descriptors.dtype == np.float32 else f.descriptors)
            counts.append(len(f.keypoints))
            kind = f.kind
        pending.append(img)
        if len(pending) >= batch:
            descs.append(descriptor.describe_batch(pending))
            pending.clear()
        bar.update(1)
    if pending:
        descs.append(descriptor.describe_batch(pending))
    out = ChunkArrays(start=tiles.start, descriptors=np.concatenate(descs).astype(np.float32))
    if extractor is not None:
        out.counts = np.array(counts, np.int64)
        out.keypoints, out.scores, out.local_desc = np.concatenate(kps), np.concatenate(scs), np.concatenate(lds)
        out.feature_kind = kind
    return out
