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

Over 400 lines on purpose: the cases share one rig of running nodes (a module fixture, in the
order above), which is what keeps them affordable on 2 cores; one file per case would start
the nodes once per file.
"""
from __future__ import annotations

import json
import math
import os
import re
import shutil
import threading
import time
from pathlib import Path

import numpy as np
import pytest

pytestmark = pytest.mark.ros

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from ros_helpers import NodeProc, Player, keep_logs, node_command, ros_context, ros_env
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import Imu, NavSatFix, NavSatStatus
from std_msgs.msg import Header, String

from anyvisloc_ros import codec
from anyvisloc_ros import interfaces as itf
from anyvisloc_ros.core.camera import Camera, Pose
from anyvisloc_ros.data.synthetic.town import TownSpec, generate_town
from anyvisloc_ros.nodes import messages
from anyvisloc_ros.nodes.gallery_node import LATCHED_QOS

CAMERA = Camera.from_fov(320, 240, 60.0)
DESCRIPTOR = 'effnet_lite0_gem'
MODELS = Path(os.environ.get('ANYVISLOC_MODELS', Path(__file__).resolve().parents[1] / 'models'))


class FaultPlayer(Player):
    """The player with a /clock publisher, collecting the fixes of each localizer, the
    diagnostics with their array stamps and the gallery manifests."""

    def __init__(self, ctx):
        super().__init__(ctx, 'avl_fault_player', CAMERA)
        self.pub_clock = self.node.create_publisher(Clock, '/clock', 10)
        self.fixes: dict[str, list[NavSatFix]] = {}
        self.diags: list[tuple[float, DiagnosticStatus]] = []    # (array stamp, status)
        self.manifests: list[dict] = []
        self.node.create_subscription(DiagnosticArray, '/diagnostics', self._on_diag, 50)
        self.node.create_subscription(String, itf.TOPIC_GALLERY_MANIFEST,
                                      lambda m: self.collect(self.manifests, json.loads(m.data)), LATCHED_QOS)
        self._clock_stop = threading.Event()
        self._clock_thread: threading.Thread | None = None
        self._clock_base = (0.0, 0.0)

    def _on_diag(self, m):
        t = codec.stamp_to_sec(m.header.stamp)
        with self.lock:
            self.diags.extend((t, s) for s in m.status)

    def listen(self, node: str):
        """Collect ``/<node>/fix``."""
        self.fixes[node] = []
        self.node.create_subscription(NavSatFix, f'/{node}/fix', lambda m: self.collect(self.fixes[node], m), 50)

    def close(self):
        self.stop_clock()
        super().close()

    # -- /clock ----------------------------------------------------------------------------------
    def run_clock(self, start: float):
        """Publish /clock from ``start``, advancing with the wall clock, every 20 ms."""
        self._clock_base = (start, time.monotonic())
        if self._clock_thread is None:
            self._clock_thread = threading.Thread(target=self._clock_loop, daemon=True)
            self._clock_thread.start()

    def sim_now(self) -> float:
        start, wall = self._clock_base
        return start + (time.monotonic() - wall)

    def _clock_loop(self):
        while not self._clock_stop.wait(0.02):
            self.pub_clock.publish(Clock(clock=messages.stamp(self.sim_now())))

    def stop_clock(self):
        self._clock_stop.set()

    def fix_at(self, node: str, t: float):
        return next((m for m in self.fixes[node] if abs(codec.stamp_to_sec(m.header.stamp) - t) < 1e-6), None)

    def diag(self, name: str, pred=lambda s: True, since: int = 0):
        """The newest status named ``name`` passing ``pred`` among those after the first ``since``."""
        for _, s in reversed(self.diags[since:]):
            if s.name == name and pred(s):
                return s
        return None

    def mark(self) -> int:
        with self.lock:
            return len(self.diags)


def values(s: DiagnosticStatus) -> dict:
    return {kv.key: kv.value for kv in s.values}


def params_yaml(path: Path, node: str, scene: Path, cache_dir: Path, extra: dict | None = None) -> Path:
    p = {
        'map_path': str(scene), 'map_mode': 'aerial', 'anchor.geoid_undulation': 45.0,
        'gallery.descriptor': DESCRIPTOR, 'gallery.altitude_min_m': 90.0, 'gallery.altitude_max_m': 150.0,
        'gallery.hfov_deg': 60.0, 'gallery.cache_dir': str(cache_dir), 'models.models_dir': str(MODELS),
        'localizer.extractor': 'sift', 'localizer.matcher': 'ratio', 'localizer.top_k': 2048,
    }
    if node != 'gallery':
        p.update({'sync_tolerance_s': 0.05, 'publish_no_fix': True, 'diagnostics_period_s': 0.5,
                  'diagnostics_warn_hold_s': 3.0, 'max_latency_s': 30.0})
    p.update(extra or {})
    path.write_text(json.dumps({node: {'ros__parameters': p}}))   # JSON is YAML
    return path


@pytest.fixture(scope='module')
def rig(tmp_path_factory):
    """A town, the gallery node serving it, the test player, and frames to fly over it."""
    if not (MODELS / 'manifest.json').exists() or not (MODELS / f'{DESCRIPTOR}.onnx').exists():
        pytest.skip(f"no {DESCRIPTOR} model in {MODELS}; run `anyvisloc export-models`")
    from anyvisloc_ros.data.maps import open_map
    from anyvisloc_ros.data.synthetic.render import render_view

    tmp = tmp_path_factory.mktemp('faults')
    scene = generate_town(TownSpec(seed=3, size_px=640, gsd=0.5, dsm_gsd=1.0), tmp / 'scene')
    refmap = open_map(scene, 'aerial')
    ground = float(np.nanmedian(refmap.dsm_height(np.array([[160.0, -160.0], [120.0, -200.0], [200.0, -120.0]]))))
    poses = [Pose.from_attitude([110.0 + 5.0 * k, -215.0 + 5.0 * k, ground + 100.0], 2.0, 15.0, 40.0 + 12.0 * k)
             for k in range(4)]
    anchor = refmap.anchor
    xmin, ymin, xmax, ymax = refmap.bounds
    convergence = float(anchor.grid_convergence_deg([(xmin + xmax) / 2, (ymin + ymax) / 2]))
    frames = [(render_view(refmap, CAMERA, p).image, itf.camera_R_to_imu(p.R, itf.default_mount(), convergence),
               float(p.C[2])) for p in poses]
    # A domain of its own, apart from test_nodes_dds' 100..199 when both run in one process.
    env = ros_env()
    try:
        with ros_context(env) as ctx:
            player = FaultPlayer(ctx)
            rig = {'tmp': tmp, 'scene': scene, 'refmap': refmap, 'env': env, 'player': player, 'frames': frames,
                   'cache': tmp / 'cache', 'procs': []}
            try:
                rig['gallery'] = start_gallery(rig)
                player.wait(lambda: player.manifests, 120, 'the gallery manifest', rig['procs'])
                yield rig
            finally:
                for p in rig['procs']:
                    p.stop()
                player.close()
    finally:
        keep_logs(tmp)


def start_gallery(rig, log_name: str = 'gallery') -> NodeProc:
    params = params_yaml(rig['tmp'] / 'gallery.yaml', 'gallery', rig['scene'], rig['cache'])
    p = NodeProc(log_name, node_command('gallery'), params, rig['env'], rig['tmp'])
    rig['procs'].append(p)
    return p


def start_localizer(rig, name: str, extra: dict | None = None, log_name: str | None = None) -> NodeProc:
    params = params_yaml(rig['tmp'] / f'{name}.yaml', name, rig['scene'], rig['cache'], extra)
    rig['player'].listen(name)
    p = NodeProc(log_name or name, node_command('localizer'), params, rig['env'], rig['tmp'],
                 ros_args=('-r', f'__node:={name}'))
    rig['procs'].append(p)
    return p


def fly(rig, node: str, t0: float, procs, need: int = 1, stamps=None) -> list[int]:
    """Send the frames stamped ``t0``, ``t0 + 1`` ... (or ``stamps()``) until ``need`` of them are
    FIXes; each answer is checked to be stamped with its image stamp.  Returns the statuses."""
    player, out = rig['player'], []
    for k, (image, R, alt) in enumerate(rig['frames']):
        ts = round(stamps() if stamps else t0 + k, 3)
        player.send(ts, messages.compressed_image(image), R, alt)
        fix = player.wait(lambda: player.fix_at(node, ts), 60, f'the answer of {node} to the frame at {ts}', procs)
        out.append(fix.status.status)
        if fix.status.status == NavSatStatus.STATUS_NO_FIX:
            assert all(math.isnan(v) for v in (fix.latitude, fix.longitude, fix.altitude))
        if out.count(NavSatStatus.STATUS_FIX) >= need:
            return out
    raise AssertionError(f"{node}: only {out.count(NavSatStatus.STATUS_FIX)} FIX of {out}\n{procs[-1].log()[-3000:]}")


def no_fixes(rig, node: str, t0: float, n: int, procs) -> list[NavSatFix]:
    """Send ``n`` frames; every answer must be a NO_FIX."""
    player, out = rig['player'], []
    for k in range(n):
        image, R, alt = rig['frames'][k]
        player.send(t0 + k, messages.compressed_image(image), R, alt)
        fix = player.wait(lambda: player.fix_at(node, t0 + k), 60, f'the answer of {node} at {t0 + k}', procs)
        assert fix.status.status == NavSatStatus.STATUS_NO_FIX and math.isnan(fix.latitude), fix
        out.append(fix)
    return out


def gallery_ok(rig, node: str, procs, accepted: int = 1, since: int = 0):
    return rig['player'].wait(
        lambda: rig['player'].diag(f'{node}: gallery', lambda s: values(s)['gallery'] == 'ok'
                                   and int(values(s)['accepted']) >= accepted, since),
        90, f'{node} diagnostics with a gallery ok (accepted >= {accepted})', procs)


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
