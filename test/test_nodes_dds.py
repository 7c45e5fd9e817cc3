"""The gallery and localizer nodes as real processes over DDS (Fast DDS, loopback only).

A test node in this process plays frames rendered from a small generated town (CameraInfo, Imu,
altitude, CompressedImage) and checks what comes back: NavSatFix and pose near the ground truth,
the latched gallery reaching a localizer started after it was published, NO_FIX (and a WARN in
/diagnostics) for each bad input followed by a FIX on the next good frame, and ERROR "gallery
mismatch" for a localizer whose map differs from the gallery's.

Needs a global descriptor model (ONNX, from ``anyvisloc export-models``); skipped with the reason
otherwise.  Local features are SIFT + ratio test, so no other model is needed.

Over 400 lines on purpose: the processes and the player node are started once per module and
shared by every DDS test here; splitting the file would start them twice.
"""
from __future__ import annotations

import json
import math
import subprocess
from pathlib import Path

import numpy as np
import pytest

pytestmark = pytest.mark.ros

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import PoseWithCovarianceStamped
from rcl_interfaces.srv import SetParameters
from rclpy.parameter import Parameter
from ros_helpers import NodeProc, Player, keep_logs, node_command, ros_context, ros_env
from sensor_msgs.msg import CompressedImage, Imu, NavSatFix, NavSatStatus
from std_msgs.msg import String

from anyvisloc_ros import codec
from anyvisloc_ros import interfaces as itf
from anyvisloc_ros.config import build_config
from anyvisloc_ros.core.camera import Camera, Pose
from anyvisloc_ros.core.geo import GeoAnchor
from anyvisloc_ros.data.synthetic.town import TownSpec, generate_town
from anyvisloc_ros.nodes import messages
from anyvisloc_ros.nodes.gallery_node import LATCHED_QOS

ALTITUDE_AGL = 100.0
CAMERA = Camera.from_fov(320, 240, 60.0)
GEOID_N = 45.0


def _descriptor_name() -> str | None:
    """The first global descriptor that loads here, or None."""
    from anyvisloc_ros.core.pipeline import make_descriptor
    for name in ('effnet_lite0_gem', 'vlad'):
        try:
            make_descriptor(build_config({'gallery': {'descriptor': name}}))
            return name
        except Exception:  # noqa: BLE001 - any failure means: not available here
            continue
    return None


def _params_yaml(path: Path, node: str, scene: Path, cache_dir: Path, descriptor: str, extra: dict | None = None):
    p = {
        'map_path': str(scene), 'map_mode': 'aerial', 'anchor.geoid_undulation': GEOID_N,
        'gallery.descriptor': descriptor, 'gallery.altitude_min_m': 90.0, 'gallery.altitude_max_m': 150.0,
        'gallery.hfov_deg': 60.0, 'gallery.cache_dir': str(cache_dir),
        'localizer.extractor': 'sift', 'localizer.matcher': 'ratio', 'localizer.top_k': 2048,
    }
    if node.startswith('localizer'):
        p.update({'sync_tolerance_s': 0.05, 'publish_no_fix': True, 'diagnostics_period_s': 0.5,
                  'diagnostics_warn_hold_s': 3.0, 'max_latency_s': 30.0})
    p.update(extra or {})
    path.write_text(json.dumps({node: {'ros__parameters': p}}))   # JSON is YAML
    return path


class _Tester(Player):
    """The player collecting the localizer's fixes and poses, the diagnostics and the gallery manifest."""

    def __init__(self, ctx):
        super().__init__(ctx, 'avl_test_player', CAMERA)
        n = self.node
        self.fixes: list[NavSatFix] = []
        self.poses: list[PoseWithCovarianceStamped] = []
        self.diags: list[DiagnosticStatus] = []
        self.manifest: dict | None = None
        self.manifests_received = 0
        n.create_subscription(NavSatFix, '/localizer/fix', lambda m: self.collect(self.fixes, m), 50)
        n.create_subscription(PoseWithCovarianceStamped, '/localizer/pose', lambda m: self.collect(self.poses, m), 50)
        n.create_subscription(DiagnosticArray, '/diagnostics',
                              lambda m: [self.collect(self.diags, s) for s in m.status], 50)
        n.create_subscription(String, itf.TOPIC_GALLERY_MANIFEST, self._on_manifest, LATCHED_QOS)

    def _on_manifest(self, m):
        self.manifest = json.loads(m.data)
        self.manifests_received += 1

    def fix_at(self, t: float):
        for m in self.fixes:
            if abs(codec.stamp_to_sec(m.header.stamp) - t) < 1e-6:
                return m
        return None

    def pose_at(self, t: float):
        for m in self.poses:
            if abs(codec.stamp_to_sec(m.header.stamp) - t) < 1e-6:
                return m
        return None

    def diag(self, name: str, pred=lambda s: True, since: int = 0):
        """The newest status whose name starts with ``name`` and that passes ``pred``, among those
        received after the first ``since``."""
        for s in reversed(self.diags[since:]):
            if s.name.startswith(name) and pred(s):
                return s
        return None


def _values(s: DiagnosticStatus) -> dict:
    return {kv.key: kv.value for kv in s.values}


@pytest.fixture(scope='module')
def system(tmp_path_factory):
    descriptor = _descriptor_name()
    if descriptor is None:
        pytest.skip("no global descriptor model is available (run `anyvisloc export-models` to create "
                    "models/effnet_lite0_gem or xfeat_dense for VLAD)")
    from anyvisloc_ros.data.maps import open_map
    from anyvisloc_ros.data.anyvisloc import read_reference

    tmp = tmp_path_factory.mktemp('dds')
    scene = generate_town(TownSpec(seed=3, size_px=640, gsd=0.5, dsm_gsd=1.0), tmp / 'scene')
    refmap = open_map(scene, 'aerial')
    # Another town: its views are "outside the map" for the localizer.
    other_map = open_map(generate_town(TownSpec(seed=9, size_px=640, gsd=0.5, dsm_gsd=1.0), tmp / 'other'), 'aerial')
    anchor = GeoAnchor.from_geo_block(read_reference(scene).geo)
    env = ros_env()
    try:
        with ros_context(env) as ctx:
            tester = _Tester(ctx)
            procs: list[NodeProc] = []
            sys_ = {'tmp': tmp, 'scene': scene, 'refmap': refmap, 'other_map': other_map, 'anchor': anchor,
                    'env': env, 'tester': tester, 'procs': procs, 'descriptor': descriptor, 'cache': tmp / 'cache'}
            try:
                yield sys_
            finally:
                for p in procs:
                    p.stop()
                tester.close()
    finally:
        keep_logs(tmp)


def _water(h: int, w: int) -> np.ndarray:
    """Open water: a dark blue-green surface with faint ripples and glare, nothing to match."""
    rng = np.random.default_rng(7)
    yy, xx = np.mgrid[0:h, 0:w]
    ripple = 6.0 * np.sin(xx / 7.0 + 0.3 * np.sin(yy / 11.0)) + rng.normal(0, 2.0, (h, w))
    base = np.array([30.0, 70.0, 85.0])
    return np.clip(base[None, None, :] + ripple[..., None], 0, 255).astype(np.uint8)


def _trajectory(refmap, n: int):
    """Camera poses along a line over the town: 100 m above ground, 15 deg tilt, turning yaw."""
    ground = float(np.nanmedian(refmap.dsm_height(np.array([[160.0, -160.0], [120.0, -200.0], [200.0, -120.0]]))))
    out = []
    for k in range(n):
        x, y = 110.0 + 5.0 * k, -215.0 + 5.0 * k
        out.append(Pose.from_attitude([x, y, ground + ALTITUDE_AGL], 2.0, 15.0, (40.0 + 12.0 * k) % 360.0))
    return out


def test_localization_over_dds(system):
    from anyvisloc_ros.data.synthetic.render import render_view

    t, refmap, anchor = system['tester'], system['refmap'], system['anchor']
    tmp, env, procs = system['tmp'], system['env'], system['procs']
    mount = itf.default_mount()
    xmin, ymin, xmax, ymax = refmap.bounds
    convergence = float(anchor.grid_convergence_deg([(xmin + xmax) / 2, (ymin + ymax) / 2]))
    poses = _trajectory(refmap, 12)
    frames = [messages.compressed_image(render_view(refmap, CAMERA, p).image) for p in poses]
    imu_R = [itf.camera_R_to_imu(p.R, mount, convergence) for p in poses]

    # 1. The gallery node builds and latches the gallery.
    gal = NodeProc('gallery', node_command('gallery'), _params_yaml(tmp / 'gallery.yaml', 'gallery', system['scene'],
                                                                     system['cache'], system['descriptor']), env, tmp)
    procs.append(gal)
    t.wait(lambda: t.manifest, 120, 'the gallery manifest', procs)
    m = t.manifest
    assert m['tiles'] > 10 and m['map_hash'] == refmap.content_hash()
    assert m['anchor']['crs'] == anchor.crs and Path(m['cache_path']).exists()

    # 2. Late joiner: the localizer starts after the gallery was published and still gets it.
    loc = NodeProc('localizer', node_command('localizer'),
                   _params_yaml(tmp / 'localizer.yaml', 'localizer', system['scene'], system['cache'],
                                system['descriptor']), env, tmp)
    procs.append(loc)
    t.wait(lambda: t.diag('localizer: gallery', lambda s: _values(s).get('gallery') == 'ok'), 60,
           'localizer diagnostics with gallery ok', procs)
    g = t.diag('localizer: gallery')
    assert 'cache file' in _values(g)['gallery_detail'] and g.level == DiagnosticStatus.OK
    assert int(_values(g)['publishers']) >= 1
    # The gallery node's own status: built (or loaded), its tiles, published.
    gs = t.wait(lambda: t.diag('gallery: gallery', lambda s: _values(s)['state'] == 'ready'), 10,
                'the gallery node diagnostics', procs)
    assert int(_values(gs)['tiles']) == m['tiles'] and int(_values(gs)['publications']) >= 1
    assert _values(gs)['cache_file'] == m['cache_path'] and _values(gs)['cache_state'] in ('loaded', 'written')

    # Start-time parameters are read-only: a set is refused with the reason, nothing changes.
    cli = t.node.create_client(SetParameters, '/localizer/set_parameters')
    assert cli.wait_for_service(timeout_sec=10.0)
    fut = cli.call_async(SetParameters.Request(parameters=[Parameter('localizer.top_n', value=9).to_parameter_msg()]))
    resp = t.wait(lambda: fut.result() if fut.done() else None, 10, 'the set_parameters response', procs)
    assert not resp.results[0].successful and 'read-only' in resp.results[0].reason

    # 3. Missing CameraInfo: a NO_FIX, not a fix and not a crash.
    ts = 1000.0
    t.send(ts, frames[0], imu_R[0], poses[0].C[2], camera_info=False)
    nf = t.wait(lambda: t.fix_at(ts), 30, 'NO_FIX for the frame without CameraInfo', procs)
    assert nf.status.status == NavSatStatus.STATUS_NO_FIX and math.isnan(nf.latitude)

    # 4. Good frames: fixes and poses near the ground truth.
    errors = []
    k_last = 0
    for k in range(6):
        ts = 1001.0 + k
        t.send(ts, frames[k], imu_R[k], poses[k].C[2])
        fix = t.wait(lambda: t.fix_at(ts), 30, f'the fix of frame {k}', procs)
        if fix.status.status == NavSatStatus.STATUS_FIX:
            pose = t.wait(lambda: t.pose_at(ts), 10, f'the pose of frame {k}', procs)
            p = pose.pose.pose.position
            e_pose = math.hypot(p.x - poses[k].C[0], p.y - poses[k].C[1])
            xy = anchor.wgs84_to_map(np.array([fix.latitude, fix.longitude, 0.0]))[:2]
            e_fix = float(np.linalg.norm(xy - poses[k].C[:2]))
            errors.append(max(e_pose, e_fix))
            assert fix.header.frame_id and pose.header.frame_id == 'map'
            assert fix.altitude == pytest.approx(p.z + GEOID_N, abs=1e-6)
            cov = np.array(fix.position_covariance).reshape(3, 3)
            assert fix.position_covariance_type == NavSatFix.COVARIANCE_TYPE_APPROXIMATED and cov[0, 0] > 0
            k_last = k
    assert len(errors) >= 4, f"only {len(errors)} of 6 good frames gave a fix\n{loc.log()[-3000:]}"
    assert max(errors) < 5.0, f"horizontal errors {errors}"

    # 5. Bad inputs, each a NO_FIX (or nothing) and a WARN; the node keeps serving.
    good = k_last
    ts = 1010.0
    bad_cases = {
        'corrupt_image': dict(image_msg=CompressedImage(format='jpeg', data=b'\xff\xd8\xff\xe0' + bytes(500))),
        'empty_image': dict(image_msg=CompressedImage(format='jpeg', data=b'')),
        'nan_quaternion': dict(imu_msgs=[_imu_quat(float('nan'), 0.0, 0.0, 1.0)]),
        'non_unit_quaternion': dict(imu_msgs=[_imu_quat(0.0, 0.0, 0.6, 1.3)]),
        'sky': dict(image_msg=messages.compressed_image(np.full((240, 320, 3), (120, 160, 220), np.uint8))),
        'wrong_encoding': dict(image_msg=CompressedImage(format='h264', data=bytes(
            messages.compressed_image(render_view(refmap, CAMERA, poses[good]).image).data))),
        'zero_size_image': dict(image_msg=messages.compressed_image(np.zeros((1, 1, 3), np.uint8))),
        'water': dict(image_msg=messages.compressed_image(_water(240, 320))),
        'off_map': dict(image_msg=messages.compressed_image(render_view(system['other_map'], CAMERA,
                                                                          poses[good]).image)),
    }
    for name, case in bad_cases.items():
        ts += 1.0
        img = case.get('image_msg', messages.compressed_image(render_view(refmap, CAMERA, poses[good]).image))
        t.send(ts, img, imu_R[good], poses[good].C[2], imu_msgs=case.get('imu_msgs'))
        fix = t.wait(lambda: t.fix_at(ts), 30, f'the NO_FIX of the {name} frame', procs)
        assert fix.status.status == NavSatStatus.STATUS_NO_FIX, name
        assert all(math.isnan(v) for v in (fix.latitude, fix.longitude, fix.altitude)), name
        assert t.pose_at(ts) is None, name
    warn = t.wait(lambda: t.diag('localizer: inputs', lambda s: s.level == DiagnosticStatus.WARN
                                 and int(_values(s)['bad_inputs']) >= 4), 10, 'a WARN with bad inputs', procs)
    v = _values(warn)
    assert 'corrupt_image' in v['bad_inputs_by_reason'] and 'bad_attitude' in v['bad_inputs_by_reason']

    # An older stamp after a newer one: dropped, counted, nothing published.
    t.send(ts - 0.5, frames[good], imu_R[good], poses[good].C[2])
    t.wait(lambda: t.diag('localizer: inputs', lambda s: int(_values(s)['out_of_order_frames']) >= 1), 10,
           'the out-of-order frame counted', procs)
    assert t.fix_at(ts - 0.5) is None

    # 6. The next good frames localize again (the first frames of the pass above, which the core
    # localizes; this checks recovery, not accuracy).
    ok = 0
    for k in range(0, 3):
        ts += 1.0
        t.send(ts, frames[k], imu_R[k], poses[k].C[2])
        fix = t.wait(lambda: t.fix_at(ts), 30, f'the fix of good frame {k} after the bad ones', procs)
        if fix.status.status == NavSatStatus.STATUS_FIX:
            xy = anchor.wgs84_to_map(np.array([fix.latitude, fix.longitude, 0.0]))[:2]
            assert np.linalg.norm(xy - poses[k].C[:2]) < 5.0
            ok += 1
    assert ok >= 2, loc.log()[-3000:]
    log = loc.log()
    for reason in ('no_camera_info', 'corrupt_image', 'empty_image', 'bad_attitude', 'image_out_of_order',
                   'bad_encoding'):
        assert reason in log, f"{reason} not logged"
    assert gal.p.poll() is None and loc.p.poll() is None


def test_gallery_mismatch_is_refused(system):
    """A localizer on another map (the satellite mode: another content hash) refuses the gallery."""
    t, tmp, procs = system['tester'], system['tmp'], system['procs']
    if t.manifest is None:
        pytest.skip('needs the gallery node of test_localization_over_dds')
    params = _params_yaml(tmp / 'localizer_mismatch.yaml', 'localizer_mismatch', system['scene'], system['cache'],
                          system['descriptor'], {'map_mode': 'satellite'})
    p = NodeProc('localizer_mismatch', node_command('localizer'), params, system['env'], tmp,
                 ros_args=('-r', '__node:=localizer_mismatch'))
    procs.append(p)
    s = t.wait(lambda: t.diag('localizer_mismatch: gallery', lambda s: s.level == DiagnosticStatus.ERROR), 60,
               'ERROR gallery mismatch from the mismatched localizer', [p])
    assert 'gallery mismatch' in s.message and 'map content hash' in s.message
    assert 'gallery mismatch' in p.log()
    assert p.p.poll() is None   # it keeps running


def test_rebuild_service_republishes(system):
    from std_srvs.srv import Trigger

    t = system['tester']
    if t.manifest is None:
        pytest.skip('needs the gallery node of test_localization_over_dds')
    before = t.manifests_received
    cli = t.node.create_client(Trigger, '/gallery/rebuild')
    assert cli.wait_for_service(timeout_sec=10.0)
    fut = cli.call_async(Trigger.Request())
    resp = t.wait(lambda: fut.result() if fut.done() else None, 10, 'the rebuild response', system['procs'])
    assert resp.success and 'started' in resp.message
    t.wait(lambda: t.manifests_received > before, 120, 'the republished manifest', system['procs'])
    assert t.manifest['map_hash'] == system['refmap'].content_hash()
    assert 'rebuilding' in system['procs'][0].log()


def test_bad_parameter_exits_nonzero(system):
    params = _params_yaml(system['tmp'] / 'bad.yaml', 'localizer', system['scene'], system['cache'],
                          system['descriptor'], {'localizer.top_n': 0})
    r = subprocess.run(node_command('localizer') + ['--ros-args', '--params-file', str(params)], env=system['env'],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode != 0 and "localizer.top_n" in (r.stdout + r.stderr)


def test_gallery_node_gone_and_frames_stopped(system):
    """Last: the gallery node stops.  The localizer's gallery status goes WARN (it keeps the last
    gallery), and with no frames for frame_timeout_s its inputs status is STALE."""
    t, procs = system['tester'], system['procs']
    gal = next((p for p in procs if p.name == 'gallery'), None)
    if gal is None or t.diag('localizer: gallery') is None:
        pytest.skip('needs the nodes of test_localization_over_dds')
    with t.lock:
        n0 = len(t.diags)
    gal.stop()
    s = t.wait(lambda: t.diag('localizer: gallery', lambda s: s.level == DiagnosticStatus.WARN, n0), 30,
               'the gallery WARN after the gallery node stopped', procs)
    assert 'gallery node gone' in s.message and _values(s)['publishers'] == '0' and _values(s)['gallery'] == 'ok'
    s = t.wait(lambda: t.diag('localizer: inputs', lambda s: s.level == DiagnosticStatus.STALE, n0), 30,
               'the inputs STALE with no frames', procs)
    assert s.message.startswith('no image for')


def _imu_quat(x, y, z, w) -> Imu:
    m = Imu()
    m.orientation.x, m.orientation.y, m.orientation.z, m.orientation.w = x, y, z, w
    return m
