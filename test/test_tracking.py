"""Temporal tracking (core/tracking.py, session/tracking.py): the state machine over synthetic
fix / no-fix sequences, the constant-velocity predictor's covariance, the prior the session glue
gives the localizer, and, on the rendered scene of localizer_scene.py, a flight with a 15 degree
heading bias that today's defaults reject and tracking with bias estimation localizes, its
search restricted to the prediction's tiles and global again once the track is lost.  Last, a
real localizer node (over DDS) with tracking on publishes its tracking status."""
from __future__ import annotations

import dataclasses

import json
import logging
import math
import sys
import time

import numpy as np
import pytest
import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PointStamped
from localizer_scene import Scene, shared_scene
from nav_msgs.msg import Odometry
from ros_helpers import NodeProc, ros_context, ros_env
from std_msgs.msg import Header

from anyvisloc_ros.config import TrackingConfig, build_config
from anyvisloc_ros.core.camera import Camera, Pose, attitude_to_R
from anyvisloc_ros.core.heading import heading_offset_deg, wrap_deg
from anyvisloc_ros.core.localizer import Prior, Reason, Result, Status
from anyvisloc_ros.core.pipeline import make_descriptor
from anyvisloc_ros.core.tracking import ConstantVelocity, Prediction, Source, Track, TrackState
from anyvisloc_ros.data.synthetic.town import TownSpec, generate_town
from anyvisloc_ros.nodes import messages
from anyvisloc_ros.session import LocalizerSession, SessionSettings
from anyvisloc_ros.session.diagnostics import Level
from anyvisloc_ros.session.tracking import FrameTracking

CFG = TrackingConfig(enabled=True, max_misses=3, confirm_fixes=3, max_sigma_m=100.0, speed_sigma_mps=15.0,
                     accel_sigma_mps2=2.0)
FIX_COV = np.eye(2) * 4.0


def _fly(track: Track, t0: float, n: int, v=(10.0, 0.0), start=(0.0, 0.0)):
    for k in range(n):
        t = t0 + k
        track.fix(t, np.asarray(start) + np.asarray(v) * (t - t0), FIX_COV)


# -- the state machine -------------------------------------------------------------------------

def test_state_machine_tracking_lost_relocalizing_tracking():
    tr = Track(CFG)
    assert tr.state is TrackState.LOST and tr.predict(0.0) is None          # start: global search
    tr.fix(0.0, (0.0, 0.0), FIX_COV)
    assert tr.state is TrackState.RELOCALIZING and tr.fixes == 1
    assert tr.predict(1.0) is not None                                      # searched around it
    _fly(tr, 1.0, 2, start=(10.0, 0.0))
    assert tr.state is TrackState.TRACKING and tr.fixes == 3 and tr.losses == 0
    tr.miss()
    tr.miss()
    assert tr.state is TrackState.TRACKING and tr.misses == 2 and not tr.trouble
    tr.fix(5.0, (50.0, 0.0), FIX_COV)                                      # a fix clears the misses
    assert tr.misses == 0 and tr.state is TrackState.TRACKING
    for _ in range(3):
        tr.miss()
    assert tr.state is TrackState.LOST and tr.losses == 1 and not tr.trouble
    assert tr.predict(10.0) is None                                         # lost: a global search
    tr.fix(10.0, (100.0, 0.0), FIX_COV)
    assert tr.state is TrackState.RELOCALIZING
    tr.fix(11.0, (110.0, 0.0), FIX_COV)
    assert tr.state is TrackState.RELOCALIZING
    tr.fix(12.0, (120.0, 0.0), FIX_COV)
    assert tr.state is TrackState.TRACKING and tr.losses == 1


def test_a_fix_the_track_cannot_explain_is_a_loss_and_a_new_track():
    """A kidnap 150 m away (the localizer's search around the prediction still reached it): the
    track reports a loss and starts again there, instead of bending its velocity to the jump."""
    tr = Track(CFG)
    _fly(tr, 0.0, 5)                                   # tracking at 10 m/s east, at (40, 0) at t = 4
    assert tr.state is TrackState.TRACKING and tr.losses == 0
    assert tr.filter.innovation_m2(5.0, (50.0, 0.0), FIX_COV) < 1.0
    tr.fix(5.0, (52.0, 1.0), FIX_COV)                  # within the prediction: fused
    assert tr.state is TrackState.TRACKING and tr.losses == 0
    tr.fix(6.0, (60.0, 150.0), FIX_COV)                # the kidnap
    assert tr.state is TrackState.RELOCALIZING and tr.losses == 1 and tr.fixes == 1
    np.testing.assert_allclose(tr.filter.x, [60.0, 150.0, 0.0, 0.0])    # a new track, unknown velocity
    off = Track(dataclasses.replace(CFG, jump_sigmas=0.0))
    _fly(off, 0.0, 5)
    off.fix(5.0, (50.0, 150.0), FIX_COV)
    assert off.state is TrackState.TRACKING and off.losses == 0        # 0: fused whatever it is


def test_losing_a_relocalizing_track_or_failing_global_searches_is_trouble():
    tr = Track(CFG)
    for _ in range(2):
        tr.miss()
        assert not tr.trouble and tr.state is TrackState.LOST
    tr.miss()                                       # 3 global searches in a row without a fix
    assert tr.trouble and tr.state is TrackState.LOST and tr.misses == 0
    tr.fix(0.0, (0.0, 0.0), FIX_COV)
    assert not tr.trouble and tr.state is TrackState.RELOCALIZING
    for _ in range(3):
        tr.miss()
    assert tr.trouble and tr.state is TrackState.LOST and tr.losses == 1
    tr.reset()
    assert tr.state is TrackState.LOST and tr.losses == 1 and not tr.trouble


def test_a_miss_in_relocalizing_restarts_the_confirmation():
    tr = Track(CFG)
    _fly(tr, 0.0, 2)
    tr.miss()
    assert tr.state is TrackState.RELOCALIZING and tr.fixes == 0
    _fly(tr, 3.0, 2, start=(30.0, 0.0))
    assert tr.state is TrackState.RELOCALIZING
    tr.fix(5.0, (50.0, 0.0), FIX_COV)
    assert tr.state is TrackState.TRACKING


def test_a_prediction_past_max_sigma_loses_the_track():
    tr = Track(CFG)
    _fly(tr, 0.0, 4)
    assert tr.predict(5.0).sigma_m < 10.0
    # 2 m/s^2 of acceleration noise: the position sigma passes 100 m after about 17 s
    assert tr.predict(60.0) is None
    assert tr.state is TrackState.LOST and tr.losses == 1


def test_odometry_is_the_prediction_when_given():
    tr = Track(CFG)
    odom = Prediction(np.array([5.0, 6.0]), np.eye(2) * 9.0, Source.ODOMETRY)
    assert tr.predict(0.0, odom) is None                  # lost: the odometry is not searched around
    _fly(tr, 0.0, 3)
    assert tr.predict(3.0, odom) is odom
    far = Prediction(np.array([5.0, 6.0]), np.eye(2) * 200.0 ** 2, Source.ODOMETRY)
    assert tr.predict(3.0, far) is None and tr.state is TrackState.LOST


# -- the predictor -----------------------------------------------------------------------------

def test_constant_velocity_covariance():
    cv = ConstantVelocity(speed_sigma_mps=15.0, accel_sigma_mps2=2.0)
    cv.start(0.0, (100.0, -50.0), FIX_COV)
    sig = [cv.predict(dt).sigma_m for dt in (0.0, 0.5, 1.0, 2.0, 5.0)]
    assert sig == sorted(sig) and sig[0] == pytest.approx(2.0)
    # one fix, unknown speed: P_pos(dt) = R + speed_sigma^2 dt^2 + q dt^3 / 3
    assert cv.predict(2.0).cov[0, 0] == pytest.approx(4.0 + 225.0 * 4.0 + 4.0 * 8.0 / 3.0)
    np.testing.assert_allclose(cv.predict(2.0).position, (100.0, -50.0))
    for k in range(1, 6):                                   # flying east at 12 m/s
        cv.update(float(k), (100.0 + 12.0 * k, -50.0), FIX_COV)
    pred = cv.predict(6.0)
    np.testing.assert_allclose(pred.position, (172.0, -50.0), atol=0.5)
    assert pred.source is Source.CONSTANT_VELOCITY
    # the measured speed shrinks the one-second-ahead uncertainty far below the unknown-speed one
    assert pred.sigma_m < 4.0 < math.sqrt(4.0 + 225.0)
    assert cv.predict(10.0).sigma_m > pred.sigma_m
    np.testing.assert_allclose(pred.cov, pred.cov.T)


# -- the session glue --------------------------------------------------------------------------

def _fix(xy, R) -> Result:
    cov = np.zeros((6, 6))
    cov[:2, :2] = FIX_COV
    return Result(Status.FIX, None, pose=Pose(R=R, C=np.array([xy[0], xy[1], 150.0])), covariance=cov)


def test_glue_prior_and_records():
    ft = FrameTracking(CFG)
    R_imu = attitude_to_R(0.0, 30.0, 100.0)
    R_true = attitude_to_R(0.0, 30.0, 115.0)                # the Imu heading is 15 deg short
    raw = Prior(attitude=R_imu, altitude=150.0, position=np.array([1.0, 2.0]), position_cov=np.eye(2))
    first = ft.prior(raw, 0.0)
    assert first.position is None and first.position_cov is None   # lost: global, odometry or not
    assert first.attitude is raw.attitude and first.heading_sigma_deg is None
    res = _fix((0.0, 0.0), R_true)
    ft.record(0.0, raw, res)
    assert res.track.state is TrackState.LOST and res.track.prediction is None
    assert ft.info.state is TrackState.RELOCALIZING and ft.info.heading_bias_deg == pytest.approx(15.0)
    no_odom = Prior(attitude=R_imu, altitude=150.0)
    second = ft.prior(no_odom, 1.0)
    np.testing.assert_allclose(second.position, (0.0, 0.0))
    assert second.position_cov[0, 0] == pytest.approx(4.0 + 225.0 + 4.0 / 3.0)
    # the heading is corrected by the bias, with the estimate's sigma
    assert heading_offset_deg(R_true, second.camera_R) == pytest.approx(0.0, abs=1e-6)
    assert second.heading_sigma_deg == pytest.approx(math.sqrt(4.0 + 0.05 ** 2))
    with_odom = ft.prior(raw, 1.0)
    np.testing.assert_allclose(with_odom.position, (1.0, 2.0))
    miss = Result(Status.NO_FIX, Reason.FEW_INLIERS, 'x')
    ft.record(1.0, no_odom, miss)
    assert miss.track.state is TrackState.RELOCALIZING and miss.track.prediction.source is Source.ODOMETRY
    st = ft.status('loc: tracking')
    assert st.level is Level.OK and st.values['state'] == 'relocalizing' and st.values['misses_in_a_row'] == '1'
    assert st.values['heading_bias_deg'] == '15.0' and st.values['prediction_source'] == 'odometry'
    for _ in range(2):
        ft.prior(no_odom, 2.0)
        ft.record(2.0, no_odom, Result(Status.NO_FIX, Reason.FEW_INLIERS, 'x'))
    # a relocalizing track lost: relocalization trouble, the bias estimate restarts
    assert ft.info.state is TrackState.LOST and ft.info.heading_bias_deg is None
    st = ft.status('loc: tracking')
    assert st.level is Level.WARN and 'lost 1 times' in st.message and st.values['heading_bias_deg'] == 'n/a'
    assert ft.prior(raw, 3.0).attitude is raw.attitude


def test_session_tracks_by_default_and_off_has_no_tracking_status():
    def factory(gallery):
        raise AssertionError('no gallery is published here')
    log = logging.getLogger('test_tracking')
    tracking = build_config({'localizer': {'tracking': {'enabled': False}}}).localizer.tracking
    off = LocalizerSession(SessionSettings(tracking=tracking), None, factory, logger=log)
    assert off.tracking is None and len(off.diagnostics('loc')) == 3
    on = LocalizerSession(SessionSettings(), None, factory, logger=log)
    statuses = on.diagnostics('loc')
    assert [s.name for s in statuses][-1] == 'loc: tracking' and len(statuses) == 4
    assert statuses[-1].message == 'no track yet: searching globally'


class _Answering:
    """Stands in for the core localizer in the session: records the priors it is given and
    answers a FIX with the true attitude (the Imu's turned 15 deg), or a NO_FIX."""

    def __init__(self):
        self.priors: list[Prior] = []
        self.ok = True

    def localize(self, frame, prior):
        self.priors.append(prior)
        if not self.ok:
            return Result(Status.NO_FIX, Reason.FEW_INLIERS, 'x')
        res = _fix((3.0 * frame.stamp, 0.0), attitude_to_R(0.0, 30.0, 115.0))
        res.stamp = frame.stamp
        return res


def _session_frame(s: LocalizerSession, t: float):
    s.on_camera_info(messages.camera_info(Camera.from_fov(64, 48, 60.0), messages.stamp(t), 'cam'))
    for dt in (-0.01, 0.01):
        s.on_imu(messages.imu(attitude_to_R(0.0, 30.0, 100.0) @ np.linalg.inv(s.s.mount), messages.stamp(t + dt),
                              'base_link'))
        p = PointStamped(header=Header(stamp=messages.stamp(t + dt), frame_id='x'))
        p.point.z = 150.0
        s.on_altitude(p)
    odom = Odometry(header=Header(stamp=messages.stamp(t), frame_id='map'))
    odom.pose.pose.position.x, odom.pose.pose.position.y = 3.0 * t + 1.0, 0.5
    odom.pose.covariance[0] = odom.pose.covariance[7] = 9.0
    s.on_odometry(odom)
    s.on_image(messages.compressed_image(np.full((48, 64, 3), 90, np.uint8), messages.stamp(t), 'cam'))
    return s.process(*s.slot.take(timeout=0))


def test_session_hook_gives_the_localizer_the_tracked_prior():
    tracking = build_config({'localizer': {'tracking': {'enabled': True, 'max_misses': 2}}}).localizer.tracking
    s = LocalizerSession(SessionSettings(tracking=tracking), None, None, logger=logging.getLogger('test_tracking'))
    loc = s.localizer = _Answering()
    out = _session_frame(s, 10.0)
    first = loc.priors[-1]
    # lost at start: searched globally although the odometry is fresh, Imu heading as given, its
    # sigma the floor (the Imu declares no covariance)
    assert out.kind == 'fix' and out.result.track.state is TrackState.LOST
    assert first.position is None and first.heading_sigma_deg == SessionSettings().imu_heading_sigma_floor_deg
    assert heading_offset_deg(attitude_to_R(0.0, 30.0, 100.0), first.camera_R) == pytest.approx(0.0, abs=1e-6)
    out = _session_frame(s, 11.0)
    second = loc.priors[-1]
    np.testing.assert_allclose(second.position, (34.0, 0.5))          # the odometry, now that there is a track
    assert out.result.track.prediction.source is Source.ODOMETRY
    assert heading_offset_deg(attitude_to_R(0.0, 30.0, 115.0), second.camera_R) == pytest.approx(0.0, abs=1e-6)
    assert second.heading_sigma_deg == pytest.approx(2.0, abs=0.01)
    loc.ok = False
    for t in (12.0, 13.0):
        assert _session_frame(s, t).kind == 'no_fix'
    assert s.tracking.info.state is TrackState.LOST and s.tracking.info.heading_bias_deg is None
    status = s.diagnostics('loc')[-1]
    assert status.name == 'loc: tracking' and status.level is Level.WARN and status.values['state'] == 'lost'
    _session_frame(s, 14.0)
    assert loc.priors[-1].position is None


# -- end to end on the rendered scene ----------------------------------------------------------

@pytest.fixture(scope='module')
def scene(tmp_path_factory) -> Scene:
    return shared_scene(tmp_path_factory)


AGL, TILT, YAW, BIAS = 150.0, 30.0, 100.0, 15.0
#: Flying east-south-east at about 12.6 m/s, one frame a second.
PATH = [(240.0 + 12.0 * k, -300.0 - 4.0 * k) for k in range(5)]


def test_a_biased_heading_is_learned_and_the_search_follows_the_track(scene):
    """The Imu heading is 15 deg short.  Today's defaults answer attitude_mismatch on every frame;
    with the split gate (heading_sigma_deg 10) and tracking, every frame is a FIX within 1 m,
    the bias estimate is 15 deg within 0.5, and from the second frame on the search is
    restricted to the tiles the prediction allows.  A lost track searches globally again."""
    cfg = build_config({'localizer': {'tracking': {'enabled': True, 'max_misses': 2}}}).localizer
    ft = FrameTracking(cfg.tracking)
    tracked = scene.localizer(heading_sigma_deg=10.0, search_radius_m=0.0, strategy='topn')
    today = scene.localizer()
    g = scene.gallery
    R_imu = attitude_to_R(0.0, TILT, YAW - BIAS)
    for k, xy in enumerate(PATH):
        t = float(k)
        pose = scene.pose(xy, AGL, TILT, YAW)
        frame = scene.frame(pose, stamp=t)
        raw = Prior(attitude=R_imu, altitude=AGL)
        if k < 2:
            old = today.localize(frame, Prior(attitude=R_imu, altitude=AGL, position=pose.C[:2],
                                              position_cov=np.eye(2) * 100.0))
            assert old.reason is Reason.ATTITUDE_MISMATCH and old.gates['attitude_error_deg'] > 14.0
        res = tracked.localize(frame, ft.prior(raw, t))
        ft.record(t, raw, res)
        assert res.ok, f"frame {k}: {res.reason} {res.detail}"
        assert np.linalg.norm(res.pose.C[:2] - pose.C[:2]) < 1.0
        level_tiles = set(np.flatnonzero(g.level_of == res.level).tolist())
        if k == 0:
            assert res.track.state is TrackState.LOST and set(res.retrieved) == level_tiles
            assert res.gates['heading_error_deg'] == pytest.approx(BIAS, abs=0.5)
        else:
            pred = res.track.prediction
            assert pred is not None and pred.source is Source.CONSTANT_VELOCITY
            # the localizer's pool: 3 sigma + a tile around the predicted view centre (the camera
            # position plus the optical axis's ground offset, AGL x tan(tilt))
            reach = 3.0 * pred.sigma_m + g.levels[res.level].size_m + AGL * math.tan(math.radians(TILT))
            dist = np.linalg.norm(g.centres[res.retrieved] - pred.position, axis=1)
            assert len(res.retrieved) < len(level_tiles) and dist.max() <= reach
            # the corrected heading: the gate sees the residual, not the bias
            assert res.gates['heading_error_deg'] < 2.0
    assert ft.info.state is TrackState.TRACKING
    assert wrap_deg(ft.info.heading_bias_deg - BIAS) == pytest.approx(0.0, abs=0.5)
    # frames of ground that is not in the map lose the track ...
    x, y = PATH[-1]
    for k in range(2):
        t = 5.0 + k
        lost_pose = scene.pose((x, y), AGL, TILT, YAW, refmap=scene.other_map)
        raw = Prior(attitude=R_imu, altitude=AGL)
        res = tracked.localize(scene.frame(lost_pose, stamp=t, refmap=scene.other_map), ft.prior(raw, t))
        ft.record(t, raw, res)
        assert not res.ok
    assert ft.info.state is TrackState.LOST and ft.info.losses == 1
    # ... and the next frame is searched globally, still with the learned heading
    pose = scene.pose(PATH[1], AGL, TILT, YAW)
    raw = Prior(attitude=R_imu, altitude=AGL)
    res = tracked.localize(scene.frame(pose, stamp=8.0), ft.prior(raw, 8.0))
    ft.record(8.0, raw, res)
    assert res.ok and res.track.state is TrackState.LOST and res.track.prediction is None
    assert set(res.retrieved) == set(np.flatnonzero(g.level_of == res.level).tolist())
    assert res.gates['heading_error_deg'] < 2.0 and ft.info.state is TrackState.RELOCALIZING


# -- the node ------------------------------------------------------------------------------------

@pytest.mark.ros
def test_localizer_node_reports_its_track(tmp_path):
    """A real localizer process started with ``localizer.tracking.enabled: true`` publishes the
    fourth diagnostics status; before any gallery there is no track yet."""
    try:
        make_descriptor(build_config())
    except Exception as e:  # noqa: BLE001 - any failure means: not available here
        pytest.skip(f"the default global descriptor model is not available ({e}); run `anyvisloc export-models`")
    scene = generate_town(TownSpec(seed=3, size_px=256, gsd=0.5, dsm_gsd=1.0), tmp_path / 'scene')
    params = tmp_path / 'localizer.yaml'
    params.write_text(json.dumps({'localizer': {'ros__parameters': {
        'map_path': str(scene), 'diagnostics_period_s': 0.2, 'localizer.tracking.enabled': True,
        'localizer.extractor': 'sift', 'localizer.matcher': 'ratio'}}}))
    env = ros_env()
    proc = NodeProc('localizer', [sys.executable, '-m', 'anyvisloc_ros.nodes.localizer_node'], params, env, tmp_path)
    seen = []
    try:
        with ros_context(env) as ctx:
            node = rclpy.create_node('tracking_diag_reader', context=ctx)
            node.create_subscription(DiagnosticArray, '/diagnostics', lambda m: seen.extend(m.status), 10)
            executor = rclpy.executors.SingleThreadedExecutor(context=ctx)
            executor.add_node(node)
            deadline = time.monotonic() + 60
            while not any(s.name == 'localizer: tracking' for s in seen):
                assert time.monotonic() < deadline and proc.p.poll() is None, proc.log()
                executor.spin_once(timeout_sec=0.2)
    finally:
        proc.stop()
    st = next(s for s in seen if s.name == 'localizer: tracking')
    values = {kv.key: kv.value for kv in st.values}
    assert st.message == 'no track yet: searching globally' and values['state'] == 'lost'
    assert values['track_losses'] == '0' and values['heading_bias_deg'] == 'n/a'
    assert {s.name for s in seen} >= {'localizer: inputs', 'localizer: gallery', 'localizer: fix quality'}
