"""Scene folders and views folders: their reference and their sample files."""
from __future__ import annotations

import json
import math
import os
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

from anyvisloc_ros.data.anyvisloc.reference import SceneReference, read_reference
from anyvisloc_ros.data.anyvisloc.sample import SAMPLE_NAME, Sample
from anyvisloc_ros.data.anyvisloc.sample_reader import read_sample
from anyvisloc_ros.errors import AnyVisLocFormatError

__all__ = ['VIEWS_SOURCE', 'Scene', 'find_scenes', 'is_views_folder', 'iter_samples', 'open_scene', 'views_source']


@dataclass(frozen=True)
class Scene:
    """A scene folder: its reference JSON and its sample files (sorted by sample id)."""

    reference: SceneReference
    folder: Path
    sample_paths: list[Path]

    @property
    def scene_id(self) -> str:
        return self.reference.scene_id

    def __len__(self) -> int:
        return len(self.sample_paths)


def _sample_sort_key(p: Path):
    m = SAMPLE_NAME.match(p.name)
    return (int(m['scene'][1:]), int(m['num']), p.name) if m else (math.inf, math.inf, p.name)


VIEWS_SOURCE = 'source.json'


def is_views_folder(folder) -> bool:
    """Views rendered from another scene (``anyvisloc synth --from-scene``): samples plus a
    ``source.json`` naming the scene they belong to, and no reference of their own."""
    folder = Path(folder)
    return folder.is_dir() and (folder / VIEWS_SOURCE).is_file() and not any(folder.glob('*_reference.json'))


def views_source(folder) -> Path:
    """The scene a views folder's ``source.json`` names (relative paths are from the folder)."""
    src = Path(folder) / VIEWS_SOURCE
    try:
        scene = Path(json.loads(src.read_text())['scene'])
    except (OSError, ValueError, KeyError, TypeError, RecursionError) as e:
        raise AnyVisLocFormatError(src, 'scene', f"cannot read the scene it names: {e}") from None
    return scene if scene.is_absolute() else (Path(folder) / scene)


def open_scene(folder) -> Scene:
    """Open a scene folder, or a views folder (its reference is the scene ``source.json`` names).
    Samples are the ``Lxx_NNNN.npz`` in it or one folder below (other npz, such as gallery caches,
    are ignored), in numeric sample-id order."""
    folder = Path(folder)
    if is_views_folder(folder):
        reference = read_reference(views_source(folder))
    else:
        reference = read_reference(folder)
        folder = reference.folder
    found = [p for p in folder.glob('*.npz') if SAMPLE_NAME.match(p.name)]
    found += [p for p in folder.glob('*/*.npz') if SAMPLE_NAME.match(p.name)]
    return Scene(reference=reference, folder=folder, sample_paths=sorted(found, key=_sample_sort_key))


def find_scenes(root) -> list[Path]:
    """Scene folders (holding a ``*_reference.json``) and views folders (``source.json``): ``root`` itself if it is one, else
    the scenes up to two levels below it, sorted by path.  Raises if there are none."""
    root = Path(root)
    if not root.is_dir():
        raise AnyVisLocFormatError(root, None, "not a folder")
    if any(root.glob('*_reference.json')) or is_views_folder(root):
        return [root]
    hits = {p.parent for pattern in ('*/*_reference.json', '*/*/*_reference.json') for p in root.glob(pattern)}
    hits |= {p.parent for pattern in ('*/' + VIEWS_SOURCE, '*/*/' + VIEWS_SOURCE) for p in root.glob(pattern)
             if is_views_folder(p.parent)}
    if not hits:
        raise AnyVisLocFormatError(root, None, "no scene folders (with a *_reference.json) here or two levels below")
    return sorted(hits)


def iter_samples(scene_or_paths, **read_kw) -> Iterator[tuple[Path, Sample | AnyVisLocFormatError]]:
    """Yield ``(path, sample)``, or ``(path, error)`` for a bad file: never raises for bad data,
    so that callers report and skip.  Accepts a :class:`Scene`, a scene folder, or paths."""
    if isinstance(scene_or_paths, Scene):
        paths = scene_or_paths.sample_paths
    elif isinstance(scene_or_paths, (str, os.PathLike)) and Path(scene_or_paths).is_dir():
        paths = open_scene(scene_or_paths).sample_paths
    elif isinstance(scene_or_paths, (str, os.PathLike)):
        paths = [scene_or_paths]
    else:
        paths = scene_or_paths
    for p in paths:
        p = Path(p)
        try:
            yield p, read_sample(p, **read_kw)
        except AnyVisLocFormatError as e:
            yield p, e
