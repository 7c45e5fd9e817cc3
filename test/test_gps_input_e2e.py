"""The bridge end to end, every GPS_INPUT decoded by pymavlink's own ``mavutil`` receiver.

1. A bag made by ``anyvisloc replay`` (views of one town, then views of another town that the
   localizer must refuse) goes through the real gallery and localizer nodes (``evaluate --bag``'s
   player) and the ``gps_input`` node over UDP loopback.  Each NavSatFix is checked against its
   GPS_INPUT: lat/lon, MSL ``alt``, GPS week/ms, fix_type 3 only for a FIX, and the horizontal
   accuracy covers the true error at least as often as the covariance does.
2. A pymavlink "autopilot" sends ATTITUDE and GLOBAL_POSITION_INT; the bridge publishes them as
   ``/imu/data`` and ``/altitude``, and the localizer localizes camera frames with them alone.
"""
from __future__ import annotations

import json
import math
import threading
import time

import numpy as np
import pytest
import rclpy

from anyvisloc_ros.core.geo import GeoAnchor
from anyvisloc_ros.core.onnx_models import ModelError, load_manifest
from anyvisloc_ros.core.vertical import MslModel
from anyvisloc_ros.fc import gps_week_ms
from fc_helpers import (NADIR_MOUNT_RPY_DEG, MavReceiver, NodeProc, camera_to_attitude, chi2_2dof,
                        declare_vertical_datum, free_udp_port, horizontal_error_m, ros_env, wait_for)
from ros_helpers import ros_context

pytestmark = pytest.mark.ros

SIFT = {'localizer.extractor': 'sift', 'localizer.matcher': 'ratio', 'localizer.top_k': 2048,
        'gallery.altitude_min_m': 90.0, 'gallery.altitude_max_m': 150.0}


@pytest.fixture(scope='module')
def town(tmp_path_factory):
    try:
        if 'effnet_lite0_gem' not in load_manifest():
            raise ModelError('no effnet_lite0_gem in the manifest')
    except ModelError as e:
        pytest.skip(f"the global descriptor model is missing ({e}); run `anyvisloc export-models`")
    from anyvisloc_ros.data.maps import open_anyvisloc
    from anyvisloc_ros.data.anyvisloc import read_reference
    from anyvisloc_ros.data.synthetic.town import TownSpec, generate_town
    from anyvisloc_ros.data.synthetic.views import ViewSamplingConfig, render_views, sample_views
    from anyvisloc_ros.tools.replay.writer import ReplayOptions, replay

    root = tmp_path_factory.mktemp('gps_input_e2e')
    scene = generate_town(TownSpec(seed=4, size_px=800, gsd=0.5, dsm_gsd=1.0), root / 'scene')
    declare_vertical_datum(scene)
    other = generate_town(TownSpec(seed=9, size_px=480, gsd=0.5, dsm_gsd=1.0, scene_id='L02'), root / 'other')
    refmap = open_anyvisloc(scene, 'aerial')
    sources = []
    for name, sc, sid, n in (('views', scene, 'L01', 5), ('views_other', other, 'L02', 2)):
        rm = open_anyvisloc(sc, 'aerial')
        views = sample_views(rm, ViewSamplingConfig(n=n, seed=3, altitude_range=(100.0, 140.0),
                                                    pitch_range=(65.0, 90.0), width=480, height=360, scene_id=sid))
        render_views(rm, views, root / name, sid, progress=False)
        (root / name / 'source.json').write_text(json.dumps({'scene': str(sc), 'mode': 'aerial'}))
        sources.append(root / name)
    bag = root / 'bag'
    replay(sources, bag, ReplayOptions(jpeg_quality=90, progress=False))
    anchor = GeoAnchor.from_geo_block(read_reference(scene).geo)
    return {'root': root, 'scene': scene, 'bag': bag, 'anchor': anchor, 'refmap': refmap}


def _bridge(env, root, port, anchor, **extra):
    params = {'connection': f'udpout:127.0.0.1:{port}', 'no_fix': 'send', 'satellites_visible': 11,
              'heartbeat_period_s': 0.5, **extra}
    if anchor.geoid_undulation is not None:      # no EGM96 grid here: the bridge gets the scene's N
        params['geoid_undulation'] = anchor.geoid_undulation
    return NodeProc('gps_input_node', params, 'gps_input', env, root)


def test_replayed_bag_through_nodes_and_bridge(town, monkeypatch):
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    from anyvisloc_ros.tools.common import bagio
    from anyvisloc_ros.tools.evaluation import bag_eval
    from anyvisloc_ros.tools.evaluation.evaluate import config_from_args

    root, anchor = town['root'], town['anchor']
    env = ros_env()
    monkeypatch.setenv('ROS_DOMAIN_ID', env['ROS_DOMAIN_ID'])
    monkeypatch.setenv('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    monkeypatch.delenv('ROS_LOCALHOST_ONLY', raising=False)
    port = free_udp_port()
    rx = MavReceiver(f'udpin:127.0.0.1:{port}')
    bridge = _bridge(env, root, port, anchor)
    try:
        wait_for(lambda: rx.of('HEARTBEAT'), 60, "the bridge's heartbeat", [bridge])
        cfg = config_from_args('sift', None, ['gallery.altitude_min_m=90', 'gallery.altitude_max_m=150',
                                              f"gallery.cache_dir={root / 'cache'}"])
        bag_eval.evaluate_bag(town['bag'], cfg, root / 'report', map_path=str(town['scene']), mode='aerial',
                              rate='max', progress=False, answer_timeout_s=60.0, startup_timeout_s=240.0)
        with AnyReader([root / 'report' / 'outputs'], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as r:
            fixes = [r.deserialize(raw, c.msgtype) for c, _, raw in r.messages() if c.topic == '/localizer/fix']
        wait_for(lambda: len(rx.of('GPS_INPUT')) >= len(fixes), 10, 'one GPS_INPUT per NavSatFix', [bridge])
    finally:
        bridge.stop()
        rx.close()
    truth = {f.stamp_ns: f.gt_pose for f in bagio.iter_frames(town['bag'])}
    assert len(fixes) == len(truth) == 7
    sent = {m.time_usec: m for m in rx.of('GPS_INPUT')}
    assert len(sent) == len(fixes)
    msl = MslModel.create(undulation=anchor.geoid_undulation)
    n_fix = n_cov = n_acc = 0
    for f in fixes:
        stamp_ns = f.header.stamp.sec * 1_000_000_000 + f.header.stamp.nanosec
        m = sent[stamp_ns // 1000]
        assert (m.time_week, m.time_week_ms) == gps_week_ms(stamp_ns / 1e9)
        if f.status.status < 0:
            assert m.fix_type == 0 and m.lat == 0 and m.lon == 0       # never a 3D fix
            continue
        n_fix += 1
        assert m.fix_type == 3 and m.satellites_visible == 11
        assert m.lat == round(f.latitude * 1e7) and m.lon == round(f.longitude * 1e7)
        assert math.isfinite(f.altitude)
        # MSL = ellipsoidal - N, and it is the camera's map-datum height (the map is on EGM96 / N known).
        assert m.alt == pytest.approx(msl.msl(f.latitude, f.longitude, f.altitude), abs=1e-3)
        gt = truth[stamp_ns]
        assert abs(m.alt - (gt.C[2] + anchor.height_offset)) < 3.0 * m.vert_accuracy
        cov = np.array(f.position_covariance).reshape(3, 3)[:2, :2]
        e = anchor.grid_to_true_rotation(gt.C[:2]) @ horizontal_error_m(anchor, f.latitude, f.longitude, gt.C)
        p = 0.95
        n_cov += float(e @ np.linalg.solve(cov, e)) <= chi2_2dof(p)
        n_acc += float(np.linalg.norm(e)) <= math.sqrt(chi2_2dof(p)) * m.horiz_accuracy
        assert m.horiz_accuracy == pytest.approx(math.sqrt(np.linalg.eigvalsh(cov)[-1]), rel=1e-5)
    assert n_fix >= 4, f"only {n_fix} of 5 on-map frames gave a fix"
    assert len(fixes) - n_fix >= 2, "the off-map frames must be NO_FIX"
    assert n_acc >= n_cov and n_acc >= n_fix - 1


class _Autopilot:
    """A pymavlink autopilot: heartbeats plus ATTITUDE and GLOBAL_POSITION_INT at 20 Hz from ``pose``."""

    def __init__(self, port: int, convergence_deg: float, height_offset: float):
        self.rx = MavReceiver(f'udpin:127.0.0.1:{port}', source_system=1, source_component=1)
        self.convergence, self.height_offset = convergence_deg, height_offset
        self.pose = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self):
        from pymavlink import mavutil
        mav = self.rx.conn.mav
        k = 0
        t0 = time.monotonic()
        while not self._stop.wait(0.05):
            boot_ms = int((time.monotonic() - t0) * 1000)
            if k % 20 == 0:
                mav.heartbeat_send(mavutil.mavlink.MAV_TYPE_QUADROTOR, mavutil.mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                   0, 0, 0)
            k += 1
            pose = self.pose
            if pose is None:
                continue
            roll, pitch, yaw = camera_to_attitude(pose.R, self.convergence)
            mav.attitude_send(boot_ms, roll, pitch, yaw, 0.0, 0.0, 0.0)
            alt_mm = int(round((pose.C[2] + self.height_offset) * 1000))
            mav.global_position_int_send(boot_ms, 0, 0, alt_mm, alt_mm - 20_000, 0, 0, 0, 0)

    def close(self):
        self._stop.set()
        self._thread.join(2)
        self.rx.close()


def test_localizes_from_autopilot_telemetry(town):
    from geometry_msgs.msg import PoseWithCovarianceStamped
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import qos_profile_sensor_data
    from sensor_msgs.msg import CameraInfo, CompressedImage

    from anyvisloc_ros import interfaces as itf
    from anyvisloc_ros import codec
    from anyvisloc_ros.nodes import messages
    from anyvisloc_ros.tools.common import bagio

    root, anchor, refmap = town['root'], town['anchor'], town['refmap']
    env = ros_env()
    frames = [f for f in bagio.iter_frames(town['bag']) if f.gt_pose is not None][:5]
    xmin, ymin, xmax, ymax = refmap.bounds
    convergence = float(anchor.grid_convergence_deg([(xmin + xmax) / 2, (ymin + ymax) / 2]))
    port = free_udp_port()
    ap = _Autopilot(port, convergence, anchor.height_offset)
    common = {'map_path': str(town['scene']), 'gallery.cache_dir': str(root / 'cache'), **SIFT}
    procs = [NodeProc('gallery_node', common, 'gallery', env, root),
             NodeProc('localizer_node', {**common, 'camera_mount_rpy_deg': list(NADIR_MOUNT_RPY_DEG),
                                         'sync_tolerance_s': 0.1, 'max_latency_s': 30.0,
                                         'localizer.gates.max_speed_mps': 1e6}, 'localizer', env, root),
             _bridge(env, root, port, anchor, publish_telemetry=True, stream_rate_hz=20.0)]
    poses: dict = {}
    try:
        with ros_context(env) as ctx:
            ex = SingleThreadedExecutor(context=ctx)
            try:
                node = rclpy.create_node('telemetry_test_camera', context=ctx)
                pub_img = node.create_publisher(CompressedImage, itf.TOPIC_IMAGE_COMPRESSED, qos_profile_sensor_data)
                pub_info = node.create_publisher(CameraInfo, itf.TOPIC_CAMERA_INFO, qos_profile_sensor_data)
                node.create_subscription(PoseWithCovarianceStamped, '/localizer/pose',
                                         lambda m: poses.__setitem__(codec.stamp_to_sec(m.header.stamp), m), 20)
                ex.add_node(node)
                threading.Thread(target=ex.spin, daemon=True).start()
                # The bridge asked for the streams (MAV_CMD_SET_MESSAGE_INTERVAL) once it saw the autopilot.
                wait_for(lambda: len(ap.rx.of('COMMAND_LONG')) >= 2, 60, 'the stream requests', procs)
                wait_for(lambda: 'gallery ok' in procs[1].log(), 240, 'the localizer gallery', procs)
                errors = []
                for f in frames:
                    ap.pose = f.gt_pose
                    time.sleep(0.6)                      # telemetry at this pose reaches the localizer first
                    stamp = node.get_clock().now().to_msg()
                    t = codec.stamp_to_sec(stamp)
                    pub_info.publish(messages.camera_info(f.camera, stamp, itf.FRAME_CAMERA))
                    pub_img.publish(messages.compressed_image(f.image, stamp, itf.FRAME_CAMERA))
                    try:
                        pose = wait_for(lambda: poses.get(t), 30, 'a pose', procs)
                    except AssertionError:
                        continue
                    p = pose.pose.pose.position
                    errors.append(math.hypot(p.x - f.gt_pose.C[0], p.y - f.gt_pose.C[1]))
            finally:
                ex.shutdown()
    finally:
        ap.close()
        for p in procs:
            p.stop()
    assert len(errors) >= 4, f"{len(errors)} of {len(frames)} frames localized\n{procs[1].log()[-3000:]}"
    assert max(errors) < 5.0, errors
    bridge_log = procs[2].log()
    assert 'autopilot 1 found' in bridge_log
