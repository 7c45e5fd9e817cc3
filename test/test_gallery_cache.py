"""``anyvisloc gallery-cache`` (tools/gallery/cache.py) on a small generated town: each cache of the
map told by its key, --prune deleting only what nothing can load, the other configurations only
when asked, and never a cache whose build lock is held or the one in use."""
from __future__ import annotations

import dataclasses
import fcntl
import json

import pytest

from anyvisloc_ros import cli
from anyvisloc_ros.core.gallery import Gallery
from anyvisloc_ros.core.gallery_chunks import lock_path
from anyvisloc_ros.core.onnx_models import ModelError, load_manifest
from anyvisloc_ros.core.pipeline import make_gallery
from anyvisloc_ros.data.maps import open_map
from anyvisloc_ros.tools.common.runner import config_from_args

SETS = ['gallery.altitude_min_m=90', 'gallery.altitude_max_m=130']


@pytest.fixture
def caches(tmp_path):
    try:
        load_manifest()
    except ModelError as e:
        pytest.skip(f"the ONNX models are missing ({e}); run `anyvisloc export-models`")
    from anyvisloc_ros.data.synthetic.town import TownSpec, generate_town
    scene = generate_town(TownSpec(seed=5, size_px=320, gsd=0.5, dsm_gsd=1.0), tmp_path / 'scene')
    sets = [*SETS, f"gallery.cache_dir={tmp_path / 'cache'}"]
    cfg = config_from_args('fast', None, sets)
    refmap = open_map(scene, 'aerial')
    make_gallery(refmap, cfg, progress=False)
    (in_use,) = (tmp_path / 'cache').glob('gallery_*.npz')
    g = Gallery.load(in_use)
    name = in_use.name.rsplit('_', 1)[0]

    def planted(tag: str, **key) -> object:
        p = in_use.with_name(f"{name}_{tag}.npz")
        dataclasses.replace(g, key=dataclasses.replace(g.key, **key)).save(p)
        return p
    files = {'in use': in_use,
             'old format': planted('0000000000aa', version=g.key.version - 1),
             'map changed': planted('0000000000bb', map_hash='cd' * 32),
             'other configuration': planted('0000000000cc', descriptor_id='another-descriptor'),
             'unreadable': in_use.with_name(f"{name}_0000000000dd.npz"),
             'partial': in_use.with_name(f"{name}_0000000000ee.npz.partial")}
    files['unreadable'].write_bytes(b'PK\x03\x04 cut short')
    files['partial'].mkdir()
    old_key = json.loads(g.key.to_json()) | {'version': g.key.version - 1}
    (files['partial'] / 'plan.json').write_text(json.dumps({'key': json.dumps(old_key), 'tiles': 3}))
    return scene, sets, files


def _run(capsys, scene, sets, *flags) -> str:
    assert cli.main(['gallery-cache', str(scene), *[a for s in sets for a in ('--set', s)], *flags]) == 0
    return capsys.readouterr().out


def test_lists_each_cache_by_its_key_and_deletes_nothing(caches, capsys):
    scene, sets, files = caches
    out = _run(capsys, scene, sets)
    rows = [ln.strip() for ln in out.splitlines() if ln.startswith('  ')]
    for kind, path in files.items():
        (row,) = [r for r in rows if path.name in r]
        assert row.startswith('old format' if kind == 'partial' else kind), row
    assert '(partial build)' in next(r for r in rows if files['partial'].name in r)
    assert 'run again with --prune' in out
    assert all(p.exists() for p in files.values())


def test_prune_deletes_only_what_nothing_can_load(caches, capsys):
    scene, sets, files = caches
    out = _run(capsys, scene, sets, '--prune')
    assert 'deleted 4' in out
    gone = {'old format', 'map changed', 'unreadable', 'partial'}
    assert {k for k, p in files.items() if not p.exists()} == gone
    Gallery.load(files['in use'])                  # the one in use is whole


def test_other_configurations_only_when_asked_and_never_while_built(caches, capsys):
    scene, sets, files = caches
    other = files['other configuration']
    lock = lock_path(other)
    with open(lock, 'a+') as fh:                   # a builder of that configuration, running now
        fcntl.flock(fh, fcntl.LOCK_EX)
        out = _run(capsys, scene, sets, '--prune', '--prune-other-configs')
        assert other.exists() and 'a build holds its lock' in out
    out = _run(capsys, scene, sets, '--prune', '--prune-other-configs')
    assert not other.exists() and files['in use'].exists()
    assert 'deleted 1' in out
