"""Fault injection through the real gallery and localizer nodes over DDS (docs/design.md, Faults).

Each case is injected the way it happens in the field and checked on what the nodes say: the
log line, the /diagnostics status, the NavSatFix (never a 3D fix while the fault holds) and the
recovery without a restart where one is possible:

* frames before any gallery;
* a model file missing at start, put back, removed again after loading;
* ``use_sim_time`` with a /clock publisher, which then jumps back (a looped bag);
* the gallery node restarted mid-flight;
* the gallery cache file corrupted while the nodes run;
* the map files rewritten under both nodes (last: it changes the map).

Needs the global descriptor model (ONNX, ``anyvisloc export-models``); skipped with the reason
otherwise.  Local features are SIFT + ratio test, so no other model is needed.

The cases share one rig of running nodes (a module fixture, in the order above), which is what
keeps them affordable on 2 cores; the rig and the steps the cases are written in are in
fault_rig.py.
"""
from __future__ import annotations

import os
import re
import shutil
import time
from pathlib import Path

import numpy as np
import pytest

pytestmark = pytest.mark.ros

from diagnostic_msgs.msg import DiagnosticStatus
from fault_rig import (DESCRIPTOR, MODELS, fly, gallery_ok, no_fixes, open_rig, start_gallery,
                       start_localizer, values)
from sensor_msgs.msg import Imu
from std_msgs.msg import Header

from anyvisloc_ros import interfaces as itf
from anyvisloc_ros.nodes import messages


@pytest.fixture(scope='module')
def rig(tmp_path_factory):
    """A town, the gallery node serving it, the test player, and frames to fly over it."""
    with open_rig(tmp_path_factory) as r:
        yield r


# -- the cases --------------------------------------------------------------------------------

def test_frames_before_any_gallery(rig):
    """A localizer whose gallery topics carry nothing yet: each frame a NO_FIX no_gallery, counted,
    logged, and the gallery status WARN."""
    node = 'loc_early'
    loc = start_localizer(rig, node, {'gallery_topic': '/no_gallery_yet', 'manifest_topic': '/no_manifest_yet'})
    player, procs = rig['player'], [loc]
    player.wait(lambda: player.diag(f'{node}: gallery'), 60, 'the first diagnostics', procs)
    no_fixes(rig, node, 50.0, 2, procs)
    fq = player.wait(lambda: player.diag(f'{node}: fix quality', lambda s: values(s)['no_fix_by_reason']
                                         == 'no_gallery=2'), 10, 'the NO_FIXes counted as no_gallery', procs)
    assert fq.level == DiagnosticStatus.WARN
    g = player.diag(f'{node}: gallery')
    # No gallery yet: WARN while waiting, STALE once no publisher has shown up for lost_after_s
    # (a loaded machine crossed that while the frames were answered; CI saw it once).
    assert (g.level, g.message) in {(DiagnosticStatus.WARN, 'waiting for the gallery'),
                                    (DiagnosticStatus.STALE, 'no gallery publisher')}, (g.level, g.message)
    assert 'no_gallery: no usable gallery: waiting (no gallery received yet)' in loc.log()
    loc.stop()


def test_model_missing_at_start_then_put_back_then_removed(rig):
    """No traceback, a log line naming the file, ERROR and NO_FIX model_unavailable; the file put
    back is picked up by the retry; removed after loading, the node keeps fixing."""
    models = rig['tmp'] / 'models_copy'
    models.mkdir()
    shutil.copy(MODELS / 'manifest.json', models)
    node = 'loc_models'
    loc = start_localizer(rig, node, {'models.models_dir': str(models)})
    player, procs = rig['player'], [loc]
    err = player.wait(lambda: player.diag(f'{node}: models', lambda s: s.level == DiagnosticStatus.ERROR), 60,
                      'models ERROR', procs)
    missing = models / f'{DESCRIPTOR}.onnx'
    assert f'{missing} is missing' in err.message and values(err)['models'] == 'unavailable'
    no_fixes(rig, node, 100.0, 1, procs)
    fq = player.wait(lambda: player.diag(f'{node}: fix quality',
                                         lambda s: 'model_unavailable=1' in values(s)['no_fix_by_reason']),
                     10, 'the NO_FIX counted as model_unavailable', procs)
    assert fq.level == DiagnosticStatus.WARN and loc.p.poll() is None
    assert 'models unavailable: ' in loc.log() and str(missing) in loc.log() and 'Traceback' not in loc.log()

    shutil.copy(MODELS / f'{DESCRIPTOR}.onnx', missing)          # put back: the next retry (5 s) loads it
    since = player.mark()
    player.wait(lambda: player.diag(f'{node}: models', lambda s: s.level == DiagnosticStatus.OK, since), 70,
                'models OK after the file was put back', procs)
    gallery_ok(rig, node, procs, since=since)
    assert re.search(r'models loaded at attempt [2-9]: localizing again', loc.log())
    fly(rig, node, 200.0, procs)
    missing.unlink()                                             # in memory now: nothing changes
    fly(rig, node, 300.0, procs)
    assert player.diag(f'{node}: models').level == DiagnosticStatus.OK
    loc.stop()


def test_sim_time_clock_and_a_jump_back(rig):
    """use_sim_time: without /clock the node waits quietly; with it, diagnostics are stamped on
    the sim clock and fixes with the image stamps; /clock jumping back is logged, WARNs for a
    while, and fixes resume on the new timeline without a restart."""
    node = 'loc_sim'
    player = rig['player']
    # frame_timeout_s: a slow localization on a loaded machine must not read as a stalled camera.
    loc = start_localizer(rig, node, {'use_sim_time': True, 'frame_timeout_s': 30.0})
    procs = [loc]
    # No /clock yet: the node takes the gallery, but its timers do not run (its time stands at 0),
    # so it publishes no diagnostics, and nothing is an error.
    player.wait(lambda: 'gallery ok' in loc.log(), 60, 'the gallery taken before any /clock', procs)
    time.sleep(2.0)                                              # four diagnostics periods
    assert loc.p.poll() is None and player.diag(f'{node}: inputs') is None
    assert 'ERROR' not in loc.log() and 'Traceback' not in loc.log()

    player.run_clock(5000.0)
    gallery_ok(rig, node, procs)
    with player.lock:
        stamps = [t for t, s in player.diags if s.name == f'{node}: gallery']
    assert 5000.0 <= stamps[-1] <= player.sim_now(), stamps[-3:]
    assert player.diag(f'{node}: clock').level == DiagnosticStatus.OK
    fly(rig, node, 0.0, procs, stamps=player.sim_now)

    bad = Imu(header=Header(stamp=messages.stamp(player.sim_now()), frame_id=itf.FRAME_BASE))
    bad.orientation.x = float('nan')
    player.pub_imu.publish(bad)                                  # a bad input just before the jump
    player.wait(lambda: player.diag(f'{node}: inputs', lambda s: s.level == DiagnosticStatus.WARN), 10,
                'the inputs WARN for the bad Imu', procs)
    since = player.mark()
    player.run_clock(100.0)                                      # the bag looped
    warn = player.wait(lambda: player.diag(f'{node}: clock', lambda s: s.level == DiagnosticStatus.WARN, since),
                       30, 'the clock WARN after the jump back', procs)
    assert 'jumped back' in warn.message and values(warn)['jumps_back'] == '1'
    assert 'clock (/clock) jumped back' in loc.log()
    fly(rig, node, 0.0, procs, stamps=player.sim_now)
    with player.lock:
        last = [t for t, s in player.diags if s.name == f'{node}: gallery'][-1]
    assert 100.0 <= last <= player.sim_now(), last                # diagnostics on the new timeline
    # The bad input's WARN hold was timed on the old timeline: it must not outlive the jump.
    inputs = player.wait(lambda: player.diag(f'{node}: inputs', lambda s: s.level == DiagnosticStatus.OK, since),
                         15, 'the inputs OK on the new timeline', procs)
    v = values(inputs)
    assert v['out_of_order_frames'] == '0' and 'out_of_order' not in v['bad_inputs_by_reason']
    player.wait(lambda: player.diag(f'{node}: clock', lambda s: s.level == DiagnosticStatus.OK, since), 30,
                'the clock OK again after the hold', procs)
    loc.stop()


@pytest.fixture(scope='module')
def loc_main(rig):
    loc = start_localizer(rig, 'loc_main')
    gallery_ok(rig, 'loc_main', [loc])
    return loc


def test_gallery_restarted_mid_flight(rig, loc_main):
    """The gallery node dies and comes back: WARN while gone, then the same gallery is accepted
    again (from its cache) and fixes go on."""
    player, node = rig['player'], 'loc_main'
    procs = [rig['gallery'], loc_main]
    fly(rig, node, 1000.0, procs)
    since = player.mark()
    rig['gallery'].stop()
    player.wait(lambda: player.diag(f'{node}: gallery', lambda s: s.level == DiagnosticStatus.WARN, since), 30,
                'the gallery WARN while the gallery node is gone', procs)
    # Logged on the publisher poll of a diagnostics tick: at most one tick after the WARN.
    player.wait(lambda: 'gallery node gone: no publisher of the gallery manifest' in loc_main.log(), 5,
                'the gallery node gone in the log', procs)
    # No frames meanwhile either: the camera counts as stalled (inputs STALE, logged once).
    player.wait(lambda: player.diag(f'{node}: inputs', lambda s: s.level == DiagnosticStatus.STALE, since), 30,
                'the inputs STALE with the camera stalled', procs)
    assert 'camera stalled: no image for' in loc_main.log()
    rig['gallery'] = gal = start_gallery(rig, 'gallery_restarted')
    since = player.mark()
    s = gallery_ok(rig, node, [gal, loc_main], accepted=2, since=since)
    assert s.level == DiagnosticStatus.OK and values(s)['publishers'] == '1'
    gs = player.wait(lambda: player.diag('gallery: gallery', lambda s: values(s)['state'] == 'ready', since), 30,
                     'the restarted gallery node ready', [gal])
    assert values(gs)['cache_state'] == 'loaded'          # from its cache, not rebuilt
    fly(rig, node, 1100.0, [gal, loc_main])
    player.wait(lambda: 'camera back: images arrive again' in loc_main.log(), 10, 'the camera back in the log',
                [loc_main])
    assert 'gallery node back' in loc_main.log()


def test_gallery_cache_corrupted_while_running(rig, loc_main):
    """The cache file is overwritten with garbage: the gallery node notices, refuses it, keeps the
    published gallery latched, rebuilds the cache and publishes it again; the localizer takes it."""
    player, node, gal = rig['player'], 'loc_main', rig['gallery']
    procs = [gal, loc_main]
    cache = Path(player.manifests[-1]['cache_path'])
    publication = player.manifests[-1]['publication']
    accepted = int(values(player.diag(f'{node}: gallery'))['accepted'])
    with open(cache, 'r+b') as f:                          # a bad copy: same file, garbage inside
        f.write(b'garbage' * 100)
    player.wait(lambda: player.manifests[-1]['publication'] > publication, 90, 'the republished gallery', procs)
    log = gal.log()
    assert 'gallery cache changed on disk' in log and str(cache) in log and 'rebuilding' in log
    assert player.manifests[-1]['map_hash'] == rig['refmap'].content_hash()
    gallery_ok(rig, node, procs, accepted=accepted + 1)
    fly(rig, node, 1200.0, procs)
    assert gal.p.poll() is None


def test_map_rewritten_under_the_nodes(rig, loc_main):
    """Last (it changes the map).  The DSM is truncated in place (a memory map of it would raise
    SIGBUS): the localizer stops reading its map, NO_FIX map_changed and ERROR asking for a
    restart; the gallery node reports the failed re-open.  A new DSM written in its place is
    built into a new gallery, which a restarted localizer accepts."""
    player, node, gal = rig['player'], 'loc_main', rig['gallery']
    procs = [gal, loc_main]
    dsm = rig['refmap'].dsm_path
    original = np.load(dsm)
    with open(dsm, 'r+b') as f:
        f.truncate(256)
    err = player.wait(lambda: player.diag(f'{node}: map', lambda s: s.level == DiagnosticStatus.ERROR), 30,
                      'the map ERROR of the localizer', procs)
    assert 'restart the localizer' in err.message and str(dsm) in err.message
    no_fixes(rig, node, 1300.0, 2, procs)
    player.wait(lambda: player.diag(f'{node}: fix quality', lambda s: 'map_changed=2' in values(s)['no_fix_by_reason']),
                10, 'the NO_FIXes counted as map_changed', procs)
    player.wait(lambda: player.diag('gallery: gallery', lambda s: s.level == DiagnosticStatus.ERROR), 60,
                'the gallery node ERROR for the unreadable map', procs)
    assert 'map files changed on disk' in gal.log() and 'gallery build failed' in gal.log()
    assert gal.p.poll() is None and loc_main.p.poll() is None

    hashes = {m['map_hash'] for m in player.manifests}
    tmp = dsm.with_suffix('.new.npy')
    np.save(tmp, original + 1.0)                           # a new survey, put in place by rename
    os.replace(tmp, dsm)
    player.wait(lambda: player.manifests[-1]['map_hash'] not in hashes, 120, 'the gallery of the new map', procs)
    assert player.diag(f'{node}: map').level == DiagnosticStatus.ERROR       # still asks for the restart
    # The old localizer holds the old map: the new map's gallery is refused, naming why.
    refused = player.wait(lambda: player.diag(f'{node}: gallery', lambda s: s.level == DiagnosticStatus.ERROR), 30,
                          'the new gallery refused by the localizer on the old map', procs)
    assert 'map content hash' in refused.message
    loc_main.stop()
    loc = start_localizer(rig, 'loc_main', log_name='loc_main_restarted')
    since = player.mark()
    gallery_ok(rig, 'loc_main', [gal, loc], since=since)
    assert player.diag('loc_main: map', since=since).level == DiagnosticStatus.OK
