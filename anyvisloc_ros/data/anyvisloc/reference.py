"""``Lxx_reference.json``: the scene's map modes (docs/design.md, AnyVisLoc files).

The reference keeps its scene-local coordinates (x east, y south): map pixels are a local-frame
concept; :mod:`anyvisloc_ros.data.maps` turns a mode into a map-frame reference map.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

from anyvisloc_ros.errors import AnyVisLocFormatError

__all__ = ['MapMode', 'SceneReference', 'find_reference_json', 'format_scene_id', 'read_reference',
           'write_reference']


@dataclass(frozen=True)
class MapMode:
    """One entry of ``modes`` in ``Lxx_reference.json`` (``aerial`` or ``satellite``).

    Pixel (r, c) of the map has its centre at local ``(c*rx, r*ry) + map_origin_local``;
    DSM pixel (r, c) at ``(c*dx, r*dy) + map_origin_local + dsm_origin_local``.
    """

    name: str
    map_path: Path
    dsm_path: Path
    map_resolution: tuple[float, float]
    dsm_resolution: tuple[float, float]
    map_origin_local: tuple[float, float] = (0.0, 0.0)
    dsm_origin_local: tuple[float, float] = (0.0, 0.0)
    # Keys beyond the standard six (e.g. the synthetic generator's ``facade_path``), kept verbatim.
    extra: dict = field(default_factory=dict)

    def to_json(self, scene_dir: Path) -> dict:
        def rel(p: Path) -> str:
            try:
                return str(Path(p).relative_to(scene_dir))
            except ValueError:
                return str(p)
        return {
            'map_path': rel(self.map_path),
            'dsm_path': rel(self.dsm_path),
            'map_resolution': [float(v) for v in self.map_resolution],
            'dsm_resolution': [float(v) for v in self.dsm_resolution],
            'map_origin_local': [float(v) for v in self.map_origin_local],
            'dsm_origin_local': [float(v) for v in self.dsm_origin_local],
            **self.extra,
        }


@dataclass(frozen=True)
class SceneReference:
    """A parsed ``Lxx_reference.json``."""

    path: Path
    scene_id: str
    modes: dict[str, MapMode]
    geo: dict | None = None          # the optional ``geo`` block, as written
    extra: dict = field(default_factory=dict)

    @property
    def folder(self) -> Path:
        return self.path.parent

    def mode(self, name: str) -> MapMode:
        if name not in self.modes:
            raise AnyVisLocFormatError(self.path, 'modes', f"no mode {name!r}; available: {sorted(self.modes)}")
        return self.modes[name]


_MODE_KEYS = ('map_path', 'dsm_path', 'map_resolution', 'dsm_resolution', 'map_origin_local',
              'dsm_origin_local')


def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _short(v) -> str:
    r = repr(v)
    return r if len(r) <= 80 else r[:77] + '...'


def _pair(path, data: dict, where: str, key: str, default=None) -> tuple[float, float]:
    field_name = f"{where}.{key}"
    if key not in data:
        if default is not None:
            return default
        raise AnyVisLocFormatError(path, field_name, "missing key")
    v = data[key]
    if _is_number(v):
        v = [v, v]
    if not (isinstance(v, list) and len(v) == 2 and all(_is_number(x) for x in v)):
        raise AnyVisLocFormatError(path, field_name, f"expected a number or two numbers, got {_short(v)}")
    a, b = (float(x) for x in v)
    if not (math.isfinite(a) and math.isfinite(b)):
        raise AnyVisLocFormatError(path, field_name, f"values must be finite, got {v!r}")
    return a, b


def format_scene_id(scene_id) -> str:
    """``1`` / ``"1"`` / ``"L01"`` -> ``"L01"`` (the prefix of the scene's file names)."""
    s = str(scene_id)
    if s.isdigit():
        return f"L{int(s):02d}"
    return s


def find_reference_json(scene_dir) -> Path:
    scene_dir = Path(scene_dir)
    if scene_dir.is_file():
        return scene_dir
    hits = sorted(scene_dir.glob('*_reference.json'))
    if not hits:
        raise AnyVisLocFormatError(scene_dir, None, "no *_reference.json in the scene folder")
    if len(hits) > 1:
        raise AnyVisLocFormatError(scene_dir, None, f"several reference files: {[h.name for h in hits]}")
    return hits[0]


def read_reference(path) -> SceneReference:
    """Parse a reference JSON (or the scene folder that holds one) and check its map files exist.

    Every problem raises :class:`AnyVisLocFormatError` naming the file and the field
    (``modes.<name>.<key>``, ``geo``, ...): unreadable or non-UTF-8 text, bad JSON (also nested
    too deep, or a number too long to convert), a missing key, a path that is not a file name or
    names no file, a resolution or origin that is not one or two finite numbers, a resolution
    that is not positive.
    """
    path = find_reference_json(path)
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError, RecursionError) as e:   # ValueError: bad JSON, bad UTF-8, a 5000-digit number
        raise AnyVisLocFormatError(path, None, f"not readable JSON: {type(e).__name__}: {str(e)[:200]}") from None
    if not isinstance(data, dict) or not isinstance(data.get('modes'), dict) or not data['modes']:
        raise AnyVisLocFormatError(path, 'modes', "missing or empty 'modes' object")
    modes = {}
    for name, m in data['modes'].items():
        where = f"modes.{name}"
        if not isinstance(m, dict):
            raise AnyVisLocFormatError(path, where, "must be an object")
        for key in ('map_path', 'dsm_path'):
            if key not in m:
                raise AnyVisLocFormatError(path, f"{where}.{key}", "missing key")
            if not isinstance(m[key], str) or not m[key].strip() or '\0' in m[key]:
                raise AnyVisLocFormatError(path, f"{where}.{key}", f"must be a file name, got {_short(m[key])}")
            f = path.parent / m[key]
            if not f.exists():
                raise AnyVisLocFormatError(path, f"{where}.{key}", f"file not found: {f}")
        mode = MapMode(
            name=name,
            map_path=path.parent / m['map_path'],
            dsm_path=path.parent / m['dsm_path'],
            map_resolution=_pair(path, m, where, 'map_resolution'),
            dsm_resolution=_pair(path, m, where, 'dsm_resolution'),
            map_origin_local=_pair(path, m, where, 'map_origin_local', (0.0, 0.0)),
            dsm_origin_local=_pair(path, m, where, 'dsm_origin_local', (0.0, 0.0)),
            extra={k: v for k, v in m.items() if k not in _MODE_KEYS},
        )
        for key in ('map_resolution', 'dsm_resolution'):
            if min(getattr(mode, key)) <= 0:
                raise AnyVisLocFormatError(path, f"{where}.{key}", f"must be positive, got {getattr(mode, key)}")
        modes[name] = mode
    geo = data.get('geo')
    if geo is not None and not isinstance(geo, dict):
        raise AnyVisLocFormatError(path, 'geo', "must be an object")
    sid = data.get('scene_id', path.name.split('_')[0])
    extra = {k: v for k, v in data.items() if k not in ('modes', 'geo', 'scene_id')}
    return SceneReference(path=path, scene_id=format_scene_id(sid), modes=modes, geo=geo, extra=extra)


def write_reference(scene_dir, scene_id, modes: dict[str, MapMode], geo: dict | None = None,
                    extra: dict | None = None) -> Path:
    scene_dir = Path(scene_dir)
    scene_dir.mkdir(parents=True, exist_ok=True)
    sid = format_scene_id(scene_id)
    body = {'scene_id': int(sid[1:]) if sid[1:].isdigit() else sid,
            'modes': {n: m.to_json(scene_dir) for n, m in modes.items()}}
    if geo is not None:
        body['geo'] = geo
    if extra:
        body.update(extra)
    out = scene_dir / f"{sid}_reference.json"
    out.write_text(json.dumps(body, indent=2) + "\n")
    return out
