"""The gallery on the wire: a PointCloud2 of tiles plus a JSON manifest (docs/design.md, Gallery).

Cloud: one point per tile in tile-id order; fields ``x, y, z`` (float32; tile centre in map ENU,
z = DSM height at the centre or 0), ``size_m`` (float32), ``level`` (int32), ``height_valid``
(uint8: 0 where the DSM has no height there) and ``descriptor`` (float32, count = D).  The
manifest says what the gallery is, so a consumer can check it against its own map and models.
"""
from __future__ import annotations

import json
import sys

import numpy as np

from anyvisloc_ros.core.gallery import Gallery, GalleryKey, TileLevel

MANIFEST_FORMAT = 'anyvisloc_ros.gallery/1'

# sensor_msgs/PointField datatype constants (the message definition's values).
INT8, UINT8, INT16, UINT16, INT32, UINT32, FLOAT32, FLOAT64 = range(1, 9)
_PF = {INT8: 'i1', UINT8: 'u1', INT16: 'i2', UINT16: 'u2', INT32: 'i4', UINT32: 'u4', FLOAT32: 'f4', FLOAT64: 'f8'}


def _cloud_dtype(d: int) -> tuple[np.dtype, list[dict]]:
    spec = [('x', FLOAT32, 1), ('y', FLOAT32, 1), ('z', FLOAT32, 1),
            ('size_m', FLOAT32, 1), ('level', INT32, 1),
            ('height_valid', UINT8, 1), ('descriptor', FLOAT32, d)]
    names, formats, offsets, fields = [], [], [], []
    off = 0
    for name, dt, count in spec:
        size = np.dtype(_PF[dt]).itemsize
        off = (off + size - 1) // size * size   # natural alignment
        names.append(name)
        formats.append((_PF[dt], (count,)) if count > 1 else _PF[dt])
        offsets.append(off)
        fields.append({'name': name, 'offset': off, 'datatype': dt, 'count': count})
        off += size * count
    off = (off + 3) // 4 * 4
    return np.dtype({'names': names, 'formats': formats, 'offsets': offsets, 'itemsize': off}), fields


def gallery_cloud_fields(gallery: Gallery) -> dict:
    """PointCloud2 fields (no header); ``fields`` is a list of PointField field dicts."""
    n = len(gallery)
    d = int(gallery.descriptors.shape[1]) if gallery.descriptors.ndim == 2 else 0
    dtype, fields = _cloud_dtype(max(d, 1))
    arr = np.zeros(n, dtype=dtype)
    h = np.asarray(gallery.heights, dtype=np.float64)
    ok = np.isfinite(h)
    arr['x'] = gallery.centres[:, 0]
    arr['y'] = gallery.centres[:, 1]
    arr['z'] = np.where(ok, h, 0.0)
    arr['size_m'] = gallery.sizes_m if n else np.zeros(0)
    arr['level'] = gallery.level_of
    arr['height_valid'] = ok
    if n and d:
        arr['descriptor'] = gallery.descriptors.reshape(n, -1) if d > 1 else gallery.descriptors[:, 0]
    return {'height': 1, 'width': n, 'fields': fields, 'is_bigendian': sys.byteorder == 'big',
            'point_step': dtype.itemsize, 'row_step': dtype.itemsize * n, 'is_dense': True, 'data': arr.tobytes()}


def _parse_cloud(msg) -> np.ndarray:
    """A structured array from any PointCloud2 field layout (names, offsets and counts as sent)."""
    endian = '>' if msg.is_bigendian else '<'
    names, formats, offsets = [], [], []
    for f in msg.fields:
        if f.datatype not in _PF:
            raise ValueError(f"gallery cloud field {f.name!r} has unknown datatype {f.datatype}")
        base = endian + _PF[f.datatype]
        names.append(f.name)
        formats.append((base, (int(f.count),)) if f.count > 1 else base)
        offsets.append(int(f.offset))
    n = int(msg.width) * int(msg.height)
    if int(msg.point_step) * n > len(msg.data):
        raise ValueError(f"gallery cloud has {len(msg.data)} bytes, expected point_step*points = "
                         f"{int(msg.point_step) * n}")
    dtype = np.dtype({'names': names, 'formats': formats, 'offsets': offsets, 'itemsize': int(msg.point_step)})
    raw = bytes(msg.data) if not isinstance(msg.data, (bytes, bytearray)) else msg.data
    return np.frombuffer(raw, dtype=dtype, count=n)


def gallery_manifest(gallery: Gallery, refmap, cache_path=None, frame_id: str = 'map') -> dict:
    """gallery.manifest() plus what a consumer needs to check it against its own map and models."""
    m = gallery.manifest()
    m.update({
        'format': MANIFEST_FORMAT,
        'frame_id': frame_id,
        'map_hash': gallery.key.map_hash,
        'descriptor_id': gallery.key.descriptor_id,
        'extractor_id': gallery.key.extractor_id,
        'tiling': gallery.key.tiling,
        'map': {'name': refmap.name, 'mode': refmap.mode, 'bounds': list(refmap.bounds),
                'path': str(getattr(refmap, 'ortho_path', '') or '')},
        'anchor': refmap.anchor.to_dict() if refmap.anchor is not None else None,
        'cache_path': str(cache_path) if cache_path else '',
        'has_features': gallery.has_features,
        'vlad_centroids': None if gallery.vlad_centroids is None
        else np.asarray(gallery.vlad_centroids, np.float32).tolist(),
    })
    return m


def parse_manifest(text: str) -> dict:
    try:
        m = json.loads(text)
    except json.JSONDecodeError as e:
        raise ValueError(f"gallery manifest is not JSON: {e}") from None
    if not isinstance(m, dict) or m.get('format') != MANIFEST_FORMAT:
        raise ValueError(f"gallery manifest format is {m.get('format') if isinstance(m, dict) else None!r}, "
                         f"expected {MANIFEST_FORMAT!r}")
    for k in ('key', 'tiles', 'descriptor_dim', 'levels'):
        if k not in m:
            raise ValueError(f"gallery manifest has no {k!r}")
    return m


def manifest_mismatches(manifest: dict, map_hash: str, descriptor_id: str) -> list[str]:
    """What differs between the published gallery and this node's own map and descriptor."""
    out = []
    if manifest.get('map_hash') != map_hash:
        out.append(f"map content hash {str(manifest.get('map_hash'))[:12]}... (gallery) != {map_hash[:12]}... (own map)")
    if manifest.get('descriptor_id') != descriptor_id:
        out.append(f"descriptor {manifest.get('descriptor_id')!r} (gallery) != {descriptor_id!r} (own model)")
    return out


def cloud_to_gallery(msg, manifest: dict) -> Gallery:
    """Rebuild a core Gallery (no local features) from the cloud and its manifest."""
    arr = _parse_cloud(msg)
    need = ('x', 'y', 'z', 'level', 'descriptor')
    missing = [k for k in need if k not in arr.dtype.names]
    if missing:
        raise ValueError(f"gallery cloud lacks fields {missing}")
    n = len(arr)
    if n != int(manifest['tiles']):
        raise ValueError(f"gallery cloud has {n} points but the manifest says {manifest['tiles']} tiles")
    desc = np.asarray(arr['descriptor'], dtype=np.float32).reshape(n, -1)
    if desc.shape[1] != int(manifest['descriptor_dim']):
        raise ValueError(f"gallery cloud descriptors have {desc.shape[1]} dims, the manifest says "
                         f"{manifest['descriptor_dim']}")
    if not np.all(np.isfinite(desc)):
        raise ValueError("gallery cloud descriptors are not finite")
    levels = [TileLevel(index=int(lv['index']), size_m=float(lv['size_m']), tile_px=int(lv['tile_px']),
                        stride_m=float(lv['stride_m'])) for lv in manifest['levels']]
    level_of = np.asarray(arr['level'], dtype=np.int64)
    if n and (level_of.min() < 0 or level_of.max() >= len(levels)):
        raise ValueError(f"gallery cloud levels span {level_of.min()}..{level_of.max()} but the manifest "
                         f"has {len(levels)} levels")
    z = np.asarray(arr['z'], dtype=np.float64)
    if 'height_valid' in arr.dtype.names:
        z = np.where(arr['height_valid'] > 0, z, np.nan)
    key = GalleryKey(**manifest['key'])
    vc = manifest.get('vlad_centroids')
    return Gallery(levels=levels, centres=np.stack([arr['x'], arr['y']], axis=1).astype(np.float64),
                   heights=z, level_of=level_of, descriptors=np.ascontiguousarray(desc), key=key,
                   vlad_centroids=None if vc is None else np.asarray(vc, dtype=np.float32))
