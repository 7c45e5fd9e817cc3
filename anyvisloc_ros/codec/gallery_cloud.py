"""The gallery on the wire: a PointCloud2 of tiles plus a JSON manifest (docs/design.md, Gallery).

Cloud: one point per tile in tile-id order; fields ``x, y, z`` (float32; tile centre in map ENU,
z = DSM height at the centre or 0), ``size_m`` (float32), ``level`` (int32), ``height_valid``
(uint8: 0 where the DSM has no height there) and ``descriptor`` (float32, count = D).  The
manifest says what the gallery is, so a consumer can check it against its own map and models.
"""
from __future__ import annotations

import json
import math
import sys

import numpy as np

from anyvisloc_ros.codec.errors import InputError
from anyvisloc_ros.core.gallery import Gallery, GalleryKey, TileLevel
from anyvisloc_ros.core.gallery_file import KEY_FIELDS, MAX_TILE_PX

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


def _bad(message: str) -> InputError:
    return InputError('bad_gallery', message)


def _parse_cloud(msg) -> np.ndarray:
    """A structured array from any PointCloud2 field layout (names, offsets and counts as sent),
    a view of the message's bytes; a layout numpy cannot express, or data shorter than the
    points, raises :class:`InputError`."""
    endian = '>' if msg.is_bigendian else '<'
    names, formats, offsets = [], [], []
    for f in msg.fields:
        if f.datatype not in _PF:
            raise _bad(f"gallery cloud field {f.name!r} has unknown datatype {f.datatype}")
        base = endian + _PF[f.datatype]
        names.append(str(f.name))
        formats.append((base, (int(f.count),)) if f.count > 1 else base)
        offsets.append(int(f.offset))
    n, step = int(msg.width) * int(msg.height), int(msg.point_step)
    raw = bytes(msg.data) if not isinstance(msg.data, (bytes, bytearray)) else msg.data
    if step * n > len(raw) or (n and step <= 0):
        raise _bad(f"gallery cloud has {len(raw)} bytes, expected point_step*points = {step} * {n}")
    try:
        dtype = np.dtype({'names': names, 'formats': formats, 'offsets': offsets, 'itemsize': step})
        return np.frombuffer(raw, dtype=dtype, count=n) if n else np.zeros(0, dtype=dtype)
    except (ValueError, TypeError, OverflowError) as e:
        raise _bad(f"gallery cloud fields {names} do not fit point_step {step}: {e}") from None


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
    """The gallery manifest JSON, every field a consumer reads checked for its type and range;
    anything else raises :class:`InputError` (``bad_gallery``) naming the field."""
    try:
        m = json.loads(text)
    except (ValueError, TypeError, RecursionError) as e:
        raise _bad(f"gallery manifest is not JSON: {type(e).__name__}: {str(e)[:200]}") from None
    if not isinstance(m, dict) or m.get('format') != MANIFEST_FORMAT:
        raise _bad(f"gallery manifest format is {m.get('format') if isinstance(m, dict) else None!r}, "
                   f"expected {MANIFEST_FORMAT!r}")
    for k in ('key', 'tiles', 'descriptor_dim', 'levels'):
        if k not in m:
            raise _bad(f"gallery manifest has no {k!r}")
    if not _is_int(m['tiles']) or m['tiles'] < 0:
        raise _bad(f"gallery manifest 'tiles' must be an integer >= 0, got {m['tiles']!r}")
    if not _is_int(m['descriptor_dim']) or m['descriptor_dim'] < 1:
        raise _bad(f"gallery manifest 'descriptor_dim' must be an integer >= 1, got {m['descriptor_dim']!r}")
    key = m['key']
    if not isinstance(key, dict) or set(key) != set(KEY_FIELDS) or any(type(key[k]) is not t
                                                                          for k, t in KEY_FIELDS.items()):
        raise _bad(f"gallery manifest 'key' must have {sorted(KEY_FIELDS)} of types "
                   f"{[t.__name__ for t in KEY_FIELDS.values()]}, got {str(key)[:200]}")
    levels = m['levels']
    if not isinstance(levels, list) or not levels or not all(_level_ok(lv) for lv in levels):
        raise _bad(f"gallery manifest 'levels' must be a non-empty list of {{index, size_m, tile_px, stride_m}} "
                   f"with positive sizes, got {str(levels)[:200]}")
    for k in ('map_hash', 'descriptor_id', 'cache_path'):
        if m.get(k) is not None and not isinstance(m[k], str):
            raise _bad(f"gallery manifest {k!r} must be a string, got {m[k]!r}")
    vc = m.get('vlad_centroids')
    if vc is not None:
        try:
            a = np.asarray(vc, dtype=np.float64)
        except (ValueError, TypeError, OverflowError):
            a = np.zeros(0)
        if a.ndim != 2 or a.size == 0 or not np.all(np.isfinite(a)):
            raise _bad("gallery manifest 'vlad_centroids' must be a non-empty 2-D list of finite numbers")
    return m


def _is_int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _level_ok(lv) -> bool:
    def num(v):
        return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
    return (isinstance(lv, dict) and all(num(lv.get(k)) for k in ('index', 'size_m', 'tile_px', 'stride_m'))
            and lv['size_m'] > 0 and lv['stride_m'] > 0 and 1 <= lv['tile_px'] <= MAX_TILE_PX
            and float(lv['tile_px']).is_integer() and float(lv['index']).is_integer())


def manifest_mismatches(manifest: dict, map_hash: str, descriptor_id: str) -> list[str]:
    """What differs between the published gallery and this node's own map and descriptor."""
    out = []
    if manifest.get('map_hash') != map_hash:
        out.append(f"map content hash {str(manifest.get('map_hash'))[:12]}... (gallery) != {map_hash[:12]}... (own map)")
    if manifest.get('descriptor_id') != descriptor_id:
        out.append(f"descriptor {manifest.get('descriptor_id')!r} (gallery) != {descriptor_id!r} (own model)")
    return out


def cloud_to_gallery(msg, manifest: dict) -> Gallery:
    """Rebuild a core Gallery (no local features) from the cloud and its manifest (as
    :func:`parse_manifest` returns it).  A cloud that lacks a field, disagrees with the manifest,
    or has non-finite centres or descriptors raises :class:`InputError` (``bad_gallery``)."""
    arr = _parse_cloud(msg)
    need = ('x', 'y', 'z', 'level', 'descriptor')
    missing = [k for k in need if k not in arr.dtype.names]
    if missing:
        raise _bad(f"gallery cloud lacks fields {missing}")
    vectors = [k for k in ('x', 'y', 'z', 'level', 'size_m', 'height_valid')
               if k in arr.dtype.names and arr.dtype[k].shape != ()]
    if vectors:
        raise _bad(f"gallery cloud fields {vectors} must have count 1")
    n = len(arr)
    if n != int(manifest['tiles']):
        raise _bad(f"gallery cloud has {n} points but the manifest says {manifest['tiles']} tiles")
    dim = int(np.prod(arr.dtype['descriptor'].shape))
    if dim != int(manifest['descriptor_dim']):
        raise _bad(f"gallery cloud descriptors have {dim} dims, the manifest says {manifest['descriptor_dim']}")
    with np.errstate(over='ignore', invalid='ignore'):
        desc = np.asarray(arr['descriptor'], dtype=np.float32).reshape(n, dim)
        centres = np.stack([arr['x'], arr['y']], axis=1).astype(np.float64)
    if not np.all(np.isfinite(desc)):
        raise _bad("gallery cloud descriptors are not finite")
    if not np.all(np.isfinite(centres)):
        raise _bad("gallery cloud tile centres (x, y) are not finite")
    levels = [TileLevel(index=int(lv['index']), size_m=float(lv['size_m']), tile_px=int(lv['tile_px']),
                        stride_m=float(lv['stride_m'])) for lv in manifest['levels']]
    if arr.dtype['level'].kind not in 'iu':
        raise _bad(f"gallery cloud field 'level' must be an integer type, is {arr.dtype['level']}")
    level_of = np.asarray(arr['level'], dtype=np.int64)
    if n and (level_of.min() < 0 or level_of.max() >= len(levels)):
        raise _bad(f"gallery cloud levels span {level_of.min()}..{level_of.max()} but the manifest "
                   f"has {len(levels)} levels")
    z = np.asarray(arr['z'], dtype=np.float64)
    if 'height_valid' in arr.dtype.names:
        z = np.where(arr['height_valid'] > 0, z, np.nan)
    key = GalleryKey(**manifest['key'])
    vc = manifest.get('vlad_centroids')
    return Gallery(levels=levels, centres=centres,
                   heights=z, level_of=level_of, descriptors=np.ascontiguousarray(desc), key=key,
                   vlad_centroids=None if vc is None else np.asarray(vc, dtype=np.float32))
