"""The localizer session and the diagnostics model, without DDS: frame admission, gallery
acceptance and liveness, prior assembly, statistics and the levels of each status.

Messages are rclpy message objects (no middleware is started); the core localizer is replaced by
a recorder of the priors it is given, because what is tested here is what reaches it and what
comes back out of the session, not localization itself (test_localizer.py, test_nodes_dds.py).
"""
import logging

import numpy as np
import pytest
from geometry_msgs.msg import PointStamped
from helpers import ManualClock, StubDescriptor
from nav_msgs.msg import Odometry
from sensor_msgs.msg import Range
from std_msgs.msg import Header

from anyvisloc_ros import codec
from anyvisloc_ros import interfaces as itf
from anyvisloc_ros.core.camera import Camera, Pose, attitude_to_R
from anyvisloc_ros.core.gallery import Gallery, GalleryKey, TileLevel
from anyvisloc_ros.core.localizer import Reason, Result, Status
from anyvisloc_ros.interfaces import AltitudeRef
from anyvisloc_ros.nodes import messages
from anyvisloc_ros.session import (DROPPED, FIX, NO_FIX, NO_GALLERY, GalleryBuild, Level, LocalizerSession,
                                   RateWindow, SessionSettings, ThrottledLog)

MAP_HASH = 'ab' * 32
CAMERA = Camera.from_fov(64, 48, 60.0)


class RecordingLocalizer:
    """Stands in for core's Localizer: records each (frame, prior) and answers ``answer``."""

    def __init__(self, gallery):
        self.gallery = gallery
        self.calls = []
        self.resets = 0
        self.answer = Result(Status.FIX, None, pose=Pose(R=attitude_to_R(0, 10, 30), C=np.array([1.0, 2.0, 90.0])),
                             covariance=np.eye(6), n_inliers=77)

    def localize(self, frame, prior):
        self.calls.append((frame, prior))
        return self.answer

    def reset(self):
        self.resets += 1


def _gallery():
    rng = np.random.default_rng(1)
    desc = rng.normal(size=(4, 8)).astype(np.float32)
    key = GalleryKey(version=3, map_hash=MAP_HASH, descriptor_id='effnet:1234', extractor_id='sift:x', tiling='t')
    return Gallery(levels=[TileLevel(0, 50.0, 128, 25.0)], centres=rng.uniform(0, 100, (4, 2)),
                   heights=np.zeros(4), level_of=np.zeros(4, int), descriptors=desc, key=key)


class _Map:
    name, mode, bounds, anchor, ortho_path = 'L01', 'aerial', (0.0, -100.0, 100.0, 0.0), None, ''


def _publish_gallery(session, gallery=None, **manifest_changes):
    g = gallery or _gallery()
    manifest = {**codec.gallery_manifest(g, _Map()), **manifest_changes}
    import json
    session.gallery.on_manifest(json.dumps(manifest))
    session.gallery.on_cloud(messages.gallery_cloud(g, messages.stamp(0.0), 'map'))
    session.update_gallery()


def _session(clock=None, **settings):
    clock = clock or ManualClock()
    s = LocalizerSession(SessionSettings(**settings), StubDescriptor(), RecordingLocalizer, clock=clock,
                         logger=logging.getLogger('test_session'))
    s.gallery.own_map_hash = MAP_HASH
    return s, clock


def _header(t, frame='x'):
    return Header(stamp=messages.stamp(t), frame_id=frame)


def _feed(s, t, image=True, camera=True, imu=True, alt=100.0):
    """Inputs around stamp ``t`` and (if ``image``) the image; returns the process outcome."""
    if camera:
        s.on_camera_info(messages.camera_info(CAMERA, messages.stamp(t), 'cam'))
    for dt in (-0.01, 0.01):
        if imu:
            s.on_imu(messages.imu(np.eye(3), messages.stamp(t + dt), 'base_link'))
        if alt is not None:
            p = PointStamped(header=_header(t + dt))
            p.point.z = alt
            s.on_altitude(p)
    if not image:
        return None
    msg = messages.compressed_image(np.full((48, 64, 3), 90, np.uint8), messages.stamp(t), 'cam')
    s.on_image(msg)
    item = s.slot.take(timeout=0)
    return s.process(*item)


def test_frame_before_any_gallery_is_a_counted_no_fix():
    s, _ = _session()
    out = _feed(s, 10.0)
    assert out.kind == NO_FIX and out.reason == NO_GALLERY and 'no gallery received yet' in out.detail
    assert s.stats.no_fix_reasons[NO_GALLERY] == 1 and s.stats.no_fixes == 1
    assert sum(s.stats.bad_inputs.values()) == 0      # not a bad input: the sensors are fine
    fix = s.fix_status('loc: fix quality')
    assert fix.level is Level.WARN and fix.values['no_fix_by_reason'] == 'no_gallery=1'


def test_matching_gallery_is_accepted_and_localizes():
    s, _ = _session()
    _publish_gallery(s)
    assert s.gallery.state == 'ok' and isinstance(s.localizer, RecordingLocalizer)
    assert 'tiles from topic' in s.gallery.detail and len(s.localizer.gallery) == 4
    out = _feed(s, 10.0)
    assert out.kind == FIX and out.result.n_inliers == 77 and out.image.shape == (48, 64, 3)
    assert codec.stamp_to_sec(out.stamp) == 10.0
    fix = s.fix_status('loc: fix quality')
    assert fix.level is Level.OK and fix.message == 'localizing' and fix.values['fixes'] == '1'


def test_mismatched_gallery_is_refused_and_drops_the_old_one():
    s, _ = _session()
    _publish_gallery(s)
    assert s.localizer is not None
    _publish_gallery(s, map_hash='cd' * 32)
    assert s.localizer is None and s.gallery.state == 'mismatch'
    st = s.gallery.status('loc: gallery')
    assert st.level is Level.ERROR and 'map content hash' in st.message
    assert _feed(s, 11.0).reason == NO_GALLERY


def test_cloud_and_manifest_of_different_publications_wait():
    s, _ = _session()
    _publish_gallery(s, tiles=5)
    assert s.localizer is None and s.gallery.state == 'waiting' and 'disagree' in s.gallery.detail


def test_gallery_liveness_warns_when_the_gallery_node_is_gone():
    s, clock = _session()
    s.gallery.publishers_seen(0)
    assert s.gallery.status('g').level is Level.WARN         # waiting, publisher not yet seen long enough
    clock.t += 5.0
    s.gallery.publishers_seen(0)
    st = s.gallery.status('g')
    assert st.level is Level.STALE and st.values['publishers'] == '0' and st.values['publisher_gone_s'] == '5.0'
    s.gallery.publishers_seen(1)
    _publish_gallery(s)
    assert s.gallery.status('g').level is Level.OK
    s.gallery.publishers_seen(0)                          # the gallery node died
    clock.t += 3.0
    st = s.gallery.status('g')
    assert st.level is Level.WARN and 'gallery node gone 3 s ago' in st.message
    assert _feed(s, 10.0).kind == FIX                     # the last gallery stays in use
    s.gallery.publishers_seen(1)                          # it came back
    assert s.gallery.status('g').level is Level.OK


def test_out_of_order_and_stale_frames_are_dropped_and_counted():
    s, clock = _session(max_latency_s=2.0)
    _publish_gallery(s)
    assert _feed(s, 10.0).kind == FIX
    out = _feed(s, 9.5)
    assert out.kind == DROPPED and out.reason == 'image_out_of_order'
    assert s.stats.out_of_order == 1 and s.stats.bad_inputs['image_out_of_order'] == 1
    msg = messages.compressed_image(np.zeros((48, 64, 3), np.uint8), messages.stamp(11.0), 'cam')
    out = s.process(msg, clock.t - 2.5)                   # waited 2.5 s in the mailbox
    assert out.kind == DROPPED and out.reason == 'stale_frame' and s.stats.stale == 1
    inputs = s.inputs_status('loc: inputs')
    assert inputs.values['out_of_order_frames'] == '1' and inputs.values['stale_frames'] == '1'


def test_clock_jump_back_resets_the_localizer():
    s, _ = _session()
    _publish_gallery(s)
    assert _feed(s, 50.0).kind == FIX
    assert _feed(s, 10.0).kind == FIX and s.localizer.resets == 1


@pytest.mark.parametrize('inputs, reason', [
    (dict(camera=False), 'no_camera_info'),
    (dict(imu=False), 'no_attitude'),
    (dict(alt=None), 'no_altitude'),
])
def test_missing_inputs_are_bad_input_no_fixes(inputs, reason):
    s, _ = _session()
    _publish_gallery(s)
    out = _feed(s, 10.0, **inputs)
    assert out.kind == NO_FIX and out.reason == reason and out.image is not None
    assert s.stats.bad_inputs[reason] == 1 and s.localizer.calls == []


def test_corrupt_image_and_bad_messages():
    s, _ = _session()
    _publish_gallery(s)
    _feed(s, 10.0, image=False)
    bad = messages.compressed_image(np.zeros((8, 8, 3), np.uint8), messages.stamp(10.0), 'cam')
    bad.data = b'\xff\xd8' + bytes(50)
    s.on_image(bad)
    out = s.process(*s.slot.take(timeout=0))
    assert out.kind == NO_FIX and out.reason == 'corrupt_image' and out.image is None
    imu = messages.imu(np.eye(3), messages.stamp(10.5), 'base_link')
    imu.orientation.w = 2.0
    s.on_imu(imu)
    r = Range(header=_header(10.5), range=50.0, min_range=0.1, max_range=100.0)
    s.on_altitude(r)                                      # a Range on a 'datum' node
    assert s.stats.bad_inputs['bad_attitude'] == 1 and s.stats.bad_inputs['bad_altitude'] == 1
    assert 'corrupt_image=1' in s.inputs_status('i').values['bad_inputs_by_reason']


def test_prior_assembly():
    conv = 1.5
    mount = itf.default_mount()
    s, _ = _session(convergence_deg=conv, mount=mount, altitude_ref=AltitudeRef.AGL, map_frame='map')
    _publish_gallery(s)
    R_imu = attitude_to_R(0.0, 5.0, 20.0)
    for dt in (-0.02, 0.02):
        s.on_imu(messages.imu(R_imu, messages.stamp(10.0 + dt), 'base_link'))
        s.on_altitude(Range(header=_header(10.0 + dt), range=80.0 + 10 * dt, min_range=0.1, max_range=500.0))
    odom = Odometry(header=_header(9.8, 'map'))
    odom.pose.pose.position.x, odom.pose.pose.position.y = 12.0, -7.0
    odom.pose.covariance[0] = odom.pose.covariance[7] = 4.0
    s.on_odometry(odom)
    prior = s.prior_at(10.0)
    assert np.allclose(prior.attitude, itf.true_to_grid(conv) @ R_imu, atol=1e-9)
    assert prior.altitude == pytest.approx(80.0) and prior.altitude_ref == 'agl'
    assert np.array_equal(prior.mount, mount)
    assert np.array_equal(prior.position, [12.0, -7.0]) and np.array_equal(prior.position_cov, 4.0 * np.eye(2))
    assert s.prior_at(11.5) == ('no_attitude', pytest.approx(s.prior_at(11.5)[1]))
    far = _session(altitude_ref=AltitudeRef.AGL, position_prior_max_age_s=0.1)[0]
    far.on_imu(messages.imu(R_imu, messages.stamp(10.0), 'base_link'))
    far.on_altitude(Range(header=_header(10.0), range=80.0, min_range=0.1, max_range=500.0))
    far.on_odometry(odom)                                 # 0.2 s old at the image: not used
    assert far.prior_at(10.0).position is None
    odom.header.frame_id = 'odom'
    other = _session()[0]
    other.on_odometry(odom)
    assert other.odometry is None


def test_localizer_no_fix_reason_and_bad_prior():
    s, _ = _session()
    _publish_gallery(s)
    s.localizer.answer = Result(Status.NO_FIX, Reason.FEW_INLIERS, n_inliers=9, detail='9 < 35')
    out = _feed(s, 10.0)
    assert out.kind == NO_FIX and out.reason == 'few_inliers' and s.stats.last_inliers == 9
    assert sum(s.stats.bad_inputs.values()) == 0
    s.localizer.answer = Result(Status.NO_FIX, Reason.BAD_PRIOR, detail='altitude prior is not finite')
    assert _feed(s, 11.0).reason == 'bad_prior' and s.stats.bad_inputs['bad_prior'] == 1
    st = s.fix_status('f')
    assert st.level is Level.WARN and st.message == 'NO_FIX x2: bad_prior'


def test_inputs_status_levels():
    s, clock = _session(frame_timeout_s=3.0, warn_hold_s=1.0)
    st = s.inputs_status('loc: inputs')
    assert st.level is Level.STALE and st.message == 'no image received yet'
    _publish_gallery(s)
    _feed(s, 10.0)
    assert s.inputs_status('i').level is Level.OK
    s.on_camera_info(messages.camera_info(Camera.from_fov(64, 48, 60.0), messages.stamp(10.0), 'cam'))
    clock.t += 1.0
    zero = messages.imu(np.eye(3), messages.stamp(10.5), 'base_link')
    zero.orientation.w = 0.0                                                    # a zero quaternion
    s.on_imu(zero)
    st = s.inputs_status('i')
    assert st.level is Level.WARN and st.message == 'bad input: bad_attitude'
    clock.t += 1.5
    assert s.inputs_status('i').level is Level.OK            # the hold expired; 2.5 s since the image
    clock.t += 1.0
    st = s.inputs_status('i')
    assert st.level is Level.STALE and st.message == 'no image for 3.5 s'
    names = [x.name for x in s.diagnostics('localizer', 'L01/aerial')]
    assert names == ['localizer: inputs', 'localizer: gallery', 'localizer: fix quality', 'localizer: tracking']


def test_rate_window_is_bounded():
    w = RateWindow(window_s=10.0, maxlen=5)
    for t in range(20):
        w.add(float(t))
    assert w.rate(19.0) == pytest.approx(0.5) and w.last == 19.0   # only the 5 kept events count
    assert w.rate(100.0) == 0.0
    with pytest.raises(ValueError):
        RateWindow(window_s=0.0)


def test_gallery_build_states(tmp_path):
    clock = ManualClock(0.0)
    b = GalleryBuild(clock=clock)
    assert b.status('g').level is Level.WARN and b.status('g').message == 'no gallery yet'
    assert b.begin() and not b.begin()                    # one build at a time
    clock.t = 4.0
    st = b.status('g')
    assert st.level is Level.WARN and st.message == 'building the gallery (4 s)' and st.values['build_s'] == '4.0'
    cache = tmp_path / 'g.npz'
    cache.write_bytes(b'x')                               # written during the build
    b.done(120, 3, cache)
    b.published()
    st = b.status('g')
    assert st.level is Level.OK and st.values['tiles'] == '120' and st.values['cache_state'] == 'written'
    assert st.values['publications'] == '1' and st.values['builds'] == '1'
    assert b.begin()
    b.failed('OSError: disk full')
    st = b.status('g')
    assert st.level is Level.ERROR and 'disk full' in st.message and st.values['tiles'] == '120'


def test_throttled_log(caplog):
    clock = ManualClock(0.0)
    t = ThrottledLog(logging.getLogger('throttle'), 2.0, clock)
    with caplog.at_level(logging.WARNING, logger='throttle'):
        assert t.warning('a', 'one') and not t.warning('a', 'two') and t.warning('b', 'three')
        clock.t = 2.0
        assert t.warning('a', 'four')
    assert [r.getMessage() for r in caplog.records] == ['a: one', 'b: three', 'a: four']
