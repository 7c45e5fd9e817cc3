"""Faults in the session logic, without DDS (docs/design.md, Faults): files changed on disk,
models that cannot be loaded and retried, and a clock that jumps back.

The watched files are real files changed in the ways a ground crew or a script would change
them; the model loader loads the real ONNX models from a models folder with a file missing or
corrupted.  The core localizer is replaced by a recorder, because what is tested is which frames
reach it and what the session says about the rest (test_faults.py runs the real nodes).
"""
import json
import logging
import os
import shutil
from pathlib import Path

import numpy as np
import pytest
from geometry_msgs.msg import PointStamped
from helpers import ManualClock, StubDescriptor
from sensor_msgs.msg import Imu
from std_msgs.msg import Header

from anyvisloc_ros import codec
from anyvisloc_ros.config import ConfigError, build_config
from anyvisloc_ros.core.camera import Camera, Pose
from anyvisloc_ros.core.gallery import Gallery, GalleryKey, TileLevel
from anyvisloc_ros.core.localizer import Result, Status
from anyvisloc_ros.errors import ModelError
from anyvisloc_ros.nodes import messages
from anyvisloc_ros.session import (FIX, MAP_CHANGED, MODEL_UNAVAILABLE, NO_FIX, NO_GALLERY, ClockJumps, FileWatch,
                                   Level, LocalizerSession, MapGuard, ModelLoader, SessionSettings,
                                   load_localizer_models)

MAP_HASH = 'cd' * 32
CAMERA = Camera.from_fov(64, 48, 60.0)
MODELS = Path(os.environ.get('ANYVISLOC_MODELS', Path(__file__).resolve().parents[1] / 'models'))
LOG = logging.getLogger('test_session_faults')


class Recorder:
    """Stands in for the core localizer: counts frames and resets, answers a FIX."""

    def __init__(self, gallery):
        self.frames, self.resets = [], 0

    def localize(self, frame, prior):
        self.frames.append(frame.stamp)
        return Result(Status.FIX, None, pose=Pose(R=np.eye(3), C=np.array([1.0, 2.0, 90.0])), covariance=np.eye(6),
                      n_inliers=50)

    def reset(self):
        self.resets += 1


def _session(clock, descriptor=StubDescriptor()):
    s = LocalizerSession(SessionSettings(), descriptor, Recorder, clock=clock, logger=LOG)
    s.gallery.own_map_hash = MAP_HASH
    return s


def _publish_gallery(s):
    rng = np.random.default_rng(2)
    key = GalleryKey(version=3, map_hash=MAP_HASH, descriptor_id='effnet:1234', extractor_id='', tiling='t')
    g = Gallery(levels=[TileLevel(0, 50.0, 128, 25.0)], centres=rng.uniform(0, 100, (3, 2)), heights=np.zeros(3),
                level_of=np.zeros(3, int), descriptors=rng.normal(size=(3, 8)).astype(np.float32), key=key)

    class Map:
        name, mode, bounds, anchor, ortho_path = 'L01', 'aerial', (0.0, -100.0, 100.0, 0.0), None, ''

    s.gallery.on_manifest(json.dumps(codec.gallery_manifest(g, Map())))
    s.gallery.on_cloud(messages.gallery_cloud(g, messages.stamp(0.0), 'map'))
    s.update_gallery()


def _feed(s, t):
    s.on_camera_info(messages.camera_info(CAMERA, messages.stamp(t), 'cam'))
    for dt in (-0.01, 0.01):
        s.on_imu(messages.imu(np.eye(3), messages.stamp(t + dt), 'base_link'))
        p = PointStamped(header=Header(stamp=messages.stamp(t + dt), frame_id='map'))
        p.point.z = 100.0
        s.on_altitude(p)
    s.on_image(messages.compressed_image(np.full((48, 64, 3), 90, np.uint8), messages.stamp(t), 'cam'))
    return s.process(*s.slot.take(timeout=0))


# -- files changed on disk --------------------------------------------------------------------

def test_file_watch_tells_each_kind_of_change(tmp_path):
    a, b, c = tmp_path / 'dsm.npy', tmp_path / 'map.png', tmp_path / 'cache.npz'
    a.write_bytes(b'x' * 100)
    b.write_bytes(b'y' * 100)
    w = FileWatch([a, b, c])
    assert w.changes() == [] and w.paths == [a, b, c]
    with open(a, 'r+b') as f:            # truncated in place: the SIGBUS case for a memory map
        f.truncate(10)
    (tmp_path / 'new.png').write_bytes(b'z' * 100)
    os.replace(tmp_path / 'new.png', b)  # replaced by rename: a new inode
    c.write_bytes(b'c')
    assert w.changes() == [f"{a}: rewritten in place (size 100 -> 10 bytes)",
                           f"{b}: replaced (new inode, 100 bytes)", f"{c}: created"]
    w.snapshot()
    assert w.changes() == []
    a.unlink()
    assert w.changes() == [f"{a}: removed"]


def test_map_changed_under_the_localizer_stops_it_until_a_restart(tmp_path, caplog):
    dsm = tmp_path / 'dsm.npy'
    np.save(dsm, np.zeros((8, 8), np.float32))
    clock = ManualClock()
    s = _session(clock)
    guard = MapGuard(FileWatch([dsm]), logger=LOG)
    s.guards.append(guard)
    _publish_gallery(s)
    assert _feed(s, 10.0).kind == FIX and s.localizer.frames == [10.0]
    assert guard.status('loc: map').level is Level.OK
    original = dsm.read_bytes()
    with open(dsm, 'r+b') as f:
        f.truncate(64)
    with caplog.at_level(logging.ERROR, logger=LOG.name):
        out = _feed(s, 11.0)
    assert out.kind == NO_FIX and out.reason == MAP_CHANGED and 'restart the localizer' in out.detail
    assert s.localizer.frames == [10.0]                       # the map was not read for it
    assert f"{dsm}: rewritten in place (size {len(original)} -> 64 bytes)" in caplog.text
    st = s.diagnostics('loc')[-1]
    assert st.name == 'loc: map' and st.level is Level.ERROR and str(dsm) in st.message
    dsm.write_bytes(original)                                 # put back: still a restart
    assert _feed(s, 12.0).reason == MAP_CHANGED and s.stats.no_fix_reasons[MAP_CHANGED] == 2
    assert s.stats.fixes == 1


# -- models ------------------------------------------------------------------------------------

def _models_dir(tmp_path, with_file: bool) -> Path:
    if not (MODELS / 'manifest.json').exists() or not (MODELS / 'effnet_lite0_gem.onnx').exists():
        pytest.skip(f"no effnet_lite0_gem model in {MODELS}; run `anyvisloc export-models`")
    d = tmp_path / 'models'
    d.mkdir()
    shutil.copy(MODELS / 'manifest.json', d)
    if with_file:
        shutil.copy(MODELS / 'effnet_lite0_gem.onnx', d)
    return d


def _cfg(models_dir):
    return build_config({'models': {'models_dir': str(models_dir)}, 'gallery': {'descriptor': 'effnet_lite0_gem'},
                         'localizer': {'extractor': 'sift', 'matcher': 'ratio'}})


def test_model_errors_name_the_file(tmp_path):
    d = _models_dir(tmp_path, with_file=False)
    with pytest.raises(ModelError, match=r"effnet_lite0_gem\.onnx is missing"):
        load_localizer_models(_cfg(d))
    (d / 'effnet_lite0_gem.onnx').write_bytes(b'not an onnx graph')
    with pytest.raises(ModelError, match=r"effnet_lite0_gem\.onnx has sha256 .* corrupt"):
        load_localizer_models(_cfg(d))


def test_model_of_the_wrong_kind_is_a_config_mistake(tmp_path):
    _models_dir(tmp_path, with_file=False)
    specs = json.loads((MODELS / 'manifest.json').read_text())['models']
    other = next((n for n, m in specs.items() if m['kind'] != 'global' and (MODELS / m['file']).exists()), None)
    if other is None:
        pytest.skip(f"no local-feature model in {MODELS} to use as a wrong global descriptor")
    with pytest.raises(ConfigError, match=f"parameter 'gallery.descriptor': cannot load '{other}'"):
        load_localizer_models(build_config({'models': {'models_dir': str(MODELS)}, 'gallery': {'descriptor': other}}))


def test_model_missing_is_retried_with_backoff_then_loads(tmp_path, caplog):
    d = _models_dir(tmp_path, with_file=False)
    clock = ManualClock(0.0)
    loader = ModelLoader(lambda: load_localizer_models(_cfg(d)), retry_s=5.0, max_retry_s=12.0, logger=LOG,
                         clock=clock)
    s = _session(clock, descriptor=None)
    s.guards.append(loader)
    with caplog.at_level(logging.INFO, logger=LOG.name):
        assert loader.poll() is None and loader.attempts == 1
        assert 'effnet_lite0_gem.onnx is missing' in caplog.text and 'retrying in 5 s' in caplog.text
        _publish_gallery(s)                                  # waits: nothing to check it with yet
        assert s.localizer is None and s.gallery.state == 'waiting' and s.gallery.dirty
        out = _feed(s, 10.0)
        assert out.kind == NO_FIX and out.reason == MODEL_UNAVAILABLE and 'is missing' in out.detail
        st = s.diagnostics('loc')[-1]
        assert (st.name, st.level, st.values['attempts'], st.values['next_retry_s']) == \
            ('loc: models', Level.ERROR, '1', '5.0')
        clock.t = 4.9
        assert loader.poll() is None and loader.attempts == 1   # not due yet
        clock.t = 5.0
        assert loader.poll() is None and loader.attempts == 2 and 'retrying in 10 s' in caplog.text
        clock.t = 15.0
        assert loader.poll() is None and loader.attempts == 3 and 'retrying in 12 s' in caplog.text   # capped
        shutil.copy(MODELS / 'effnet_lite0_gem.onnx', d)    # the file is back
        clock.t = 26.9
        assert loader.poll() is None and loader.attempts == 3
        clock.t = 27.0
        models = loader.poll()
        assert models is not None and loader.ready and 'models loaded at attempt 4' in caplog.text
    assert models.descriptor.model_id.startswith('effnet_lite0_gem:') and models.extractor is not None
    assert loader.poll() is None and loader.attempts == 4     # loaded once, never again
    assert loader.status('loc: models').level is Level.OK
    assert _feed(s, 11.0).reason == NO_GALLERY               # the gallery is checked only with the descriptor
    s.gallery.descriptor = StubDescriptor()
    s.update_gallery()
    assert s.gallery.state == 'ok' and _feed(s, 12.0).kind == FIX
    (d / 'effnet_lite0_gem.onnx').unlink()                   # removed after loading: changes nothing
    assert _feed(s, 13.0).kind == FIX and loader.status('loc: models').level is Level.OK


def test_config_mistake_in_the_models_is_raised_at_the_first_attempt():
    def load():
        raise ConfigError("parameter 'gallery.descriptor': cannot load 'x': wrong kind")

    loader = ModelLoader(load, logger=LOG, clock=ManualClock(0.0))
    with pytest.raises(ConfigError, match='gallery.descriptor'):
        loader.poll()
    with pytest.raises(ValueError, match='retry_s'):
        ModelLoader(load, retry_s=0.0)


# -- clock jumps -------------------------------------------------------------------------------

def test_clock_jump_back_resets_the_timeline_and_warns_for_a_while(caplog):
    clock = ManualClock(1000.0)
    s = _session(clock)
    jumps = ClockJumps('/clock', hold_s=3.0, logger=LOG, clock=clock)
    s.guards.append(jumps)
    _publish_gallery(s)
    for t in (1000.0, 1001.0):
        clock.t = t
        assert _feed(s, t).kind == FIX
    bad = Imu(header=Header(stamp=messages.stamp(1001.1), frame_id='base_link'))
    bad.orientation.x = float('nan')
    s.on_imu(bad)                                               # one bad input
    s.gallery.publishers_seen(0)                                # and the gallery node just went away
    assert jumps.status('loc: clock').level is Level.OK and s.inputs_status('i').level is Level.WARN
    # A simulator reset: the clock restarts at 100 s.  Times kept from the old timeline lie in the
    # new one's future: without the reset the bad input would hold the WARN for 900 s and the
    # gallery node would not count as gone for as long.
    clock.t = 100.0
    with caplog.at_level(logging.WARNING, logger=LOG.name):
        s.reset_timeline()
        jumps.jumped(-901.0)
    assert 'clock (/clock) jumped back 901.0 s' in caplog.text
    assert len(s.attitudes) == 0 and len(s.altitudes) == 0 and s.stats.received.last is None
    st = s.diagnostics('loc')[-1]
    assert st.name == 'loc: clock' and st.level is Level.WARN and st.values['jumps_back'] == '1'
    assert s.inputs_status('i').message == 'no image received yet'   # none on the new timeline
    s.gallery.publishers_seen(0)
    clock.t = 102.5
    assert s.gallery.status('g').message.startswith('gallery node gone 2 s ago')
    out = _feed(s, 102.5)
    assert out.kind == FIX and s.localizer.frames == [1000.0, 1001.0, 102.5] and s.localizer.resets == 1
    assert s.inputs_status('i').level is Level.OK and s.stats.out_of_order == 0
    clock.t = 103.1
    assert jumps.status('loc: clock').level is Level.OK       # the hold is over


# -- liveness, logged once per change ---------------------------------------------------------

def test_gallery_node_loss_and_return_are_logged_once_each(caplog):
    clock = ManualClock(100.0)
    s = _session(clock)
    _publish_gallery(s)
    with caplog.at_level(logging.INFO, logger=LOG.name):
        caplog.clear()
        for t in (100.0, 101.0, 102.5, 103.0, 110.0):
            clock.t = t
            s.gallery.publishers_seen(0)
        gone = [r.getMessage() for r in caplog.records if 'gallery node gone' in r.getMessage()]
        assert gone == ['gallery node gone: no publisher of the gallery manifest for 2 s; localizing on the '
                        'last gallery']
        s.gallery.publishers_seen(1)
        s.gallery.publishers_seen(1)
        back = [r for r in caplog.records if 'gallery node back' in r.getMessage()]
        assert len(back) == 1 and back[0].levelno == logging.INFO


def test_camera_stall_and_its_end_are_logged_once_each(caplog):
    clock = ManualClock(100.0)
    s = _session(clock)
    _publish_gallery(s)
    with caplog.at_level(logging.INFO, logger=LOG.name):
        s.inputs_status('i')                                   # no image yet: not a stall
        assert _feed(s, 100.0).kind == FIX
        for t in (101.0, 104.0, 105.0):
            clock.t = t
            s.inputs_status('i')
        stalls = [r for r in caplog.records if 'camera stalled' in r.getMessage()]
        assert [r.getMessage() for r in stalls] == ['camera stalled: no image for 4.0 s']
        assert stalls[0].levelno == logging.WARNING
        assert _feed(s, 105.0).kind == FIX
        s.inputs_status('i')
        s.inputs_status('i')
        assert [r.getMessage() for r in caplog.records if 'camera back' in r.getMessage()] == \
            ['camera back: images arrive again']
