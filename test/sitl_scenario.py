"""The closed loop against ArduCopter SITL, run by test_sitl.py inside ``in-netns``.

    python test/sitl_scenario.py RESULT.json WORKDIR SITL_DIR

A generated town with EGM96 heights; SITL's home at the hover point over it; GPS1_TYPE = 14 and
SIM_GPS1_ENABLE = 0, then a reboot.  A hover (one pose, small jitter, nadir camera on a level
body facing SITL's heading) is rendered over the town and published live (SITL runs in real time,
so the frames are stamped now) to the real gallery + localizer nodes; the gps_input bridge
sends their fixes to SERIAL0 and publishes SITL's own ATTITUDE / GLOBAL_POSITION_INT as the
localizer's attitude and altitude.  A monitor on SERIAL1 records STATUSTEXT, EKF_STATUS_REPORT
and GLOBAL_POSITION_INT.  After "is using GPS" the camera sees nothing it can match (NO_FIX) until
the EKF says it stopped aiding.  Everything observed goes to RESULT.json; test_sitl.py judges it.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

os.environ.setdefault('MAVLINK20', '1')
import numpy as np  # noqa: E402

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parent))

from fc_helpers import NADIR_MOUNT_RPY_DEG, MavReceiver, NodeProc, declare_vertical_datum, ros_env  # noqa: E402

HOVER_AGL_M = 120.0
FIX_PHASE_AFTER_USING_S = 8.0
TIMEOUT_USING_GPS_S = 120.0
TIMEOUT_STOPPED_AIDING_S = 40.0


def _scene(work: Path):
    from anyvisloc_ros.core.geo import GeoAnchor
    from anyvisloc_ros.data.maps import open_anyvisloc
    from anyvisloc_ros.data.anyvisloc import read_reference
    from anyvisloc_ros.data.synthetic.town import TownSpec, generate_town
    scene = generate_town(TownSpec(seed=4, size_px=800, gsd=0.5, dsm_gsd=1.0), work / 'scene')
    declare_vertical_datum(scene)
    refmap = open_anyvisloc(scene, 'aerial')
    anchor = GeoAnchor.from_geo_block(read_reference(scene).geo)
    return scene, refmap, anchor


def _hover_frames(refmap, anchor, centre, n: int, rng):
    """Jittered nadir views: body level (+-0.5 deg), heading north (+-0.5 deg), position +-0.3 m."""
    from anyvisloc_ros import interfaces as itf
    from anyvisloc_ros.core.camera import Camera, Pose
    from anyvisloc_ros.data.synthetic.render import render_view
    from anyvisloc_ros.fc import attitude_to_enu_flu
    cam = Camera.from_fov(480, 360, 70.0)
    conv = float(anchor.grid_convergence_deg(centre[:2]))
    mount = itf.rpy_to_R(NADIR_MOUNT_RPY_DEG)
    frames = []
    for _ in range(n):
        r, p, y = np.radians(rng.normal(0.0, 0.5, 3))
        R = itf.true_to_grid(conv) @ attitude_to_enu_flu(r, p, y) @ mount
        frames.append(render_view(refmap, cam, Pose(R=R, C=centre + rng.normal(0.0, 0.3, 3))).image)
    return cam, frames


def main(result_path: str, workdir: str, sitl_dir: str):
    import rclpy
    from pymavlink import mavutil
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import qos_profile_sensor_data
    from sensor_msgs.msg import CameraInfo, CompressedImage, NavSatFix

    from anyvisloc_ros import interfaces as itf
    from anyvisloc_ros import codec
    from anyvisloc_ros.nodes import messages

    work = Path(workdir)
    sitl_dir = Path(sitl_dir)
    t_start = time.monotonic()
    res: dict = {'statustext': [], 'phases': {}}
    scene, refmap, anchor = _scene(work)
    xmin, ymin, xmax, ymax = refmap.bounds
    xy = np.array([(xmin + xmax) / 2, (ymin + ymax) / 2])
    ground = float(np.nanmedian(refmap.dsm_height(np.array([xy, xy + 5.0, xy - 5.0]))))
    centre = np.array([xy[0], xy[1], ground + HOVER_AGL_M])
    lat, lon, _ = (float(v) for v in anchor.map_to_wgs84(centre))
    height_msl = centre[2] + anchor.height_offset      # EGM96 heights are MSL
    res['truth'] = {'lat': lat, 'lon': lon, 'alt_msl': height_msl}

    sitl = subprocess.Popen([str(sitl_dir / 'arducopter'), '-w', '--model', '+', '--speedup', '1',
                             '--defaults', str(sitl_dir / 'copter.parm'), '-I0',
                             '--home', f'{lat:.8f},{lon:.8f},{height_msl:.2f},0',
                             '--serial0', 'udpclient:127.0.0.1:14550', '--serial1', 'udpclient:127.0.0.1:14560'],
                            cwd=str(work), stdout=open(work / 'sitl.log', 'w'), stderr=subprocess.STDOUT)
    mon = MavReceiver('udpin:127.0.0.1:14560', source_system=250, source_component=190)
    env = ros_env()
    os.environ.update({k: env[k] for k in ('ROS_DOMAIN_ID', 'ROS_AUTOMATIC_DISCOVERY_RANGE')})
    os.environ.pop('ROS_LOCALHOST_ONLY', None)
    sift = {'map_path': str(scene), 'gallery.cache_dir': str(work / 'cache'), 'localizer.extractor': 'sift',
            'localizer.matcher': 'ratio', 'localizer.top_k': 2048, 'gallery.altitude_min_m': 90.0,
            'gallery.altitude_max_m': 150.0}
    procs = [NodeProc('gallery_node', sift, 'gallery', env, work),
             NodeProc('localizer_node', {**sift, 'camera_mount_rpy_deg': list(NADIR_MOUNT_RPY_DEG),
                                         'sync_tolerance_s': 0.15, 'max_latency_s': 5.0}, 'localizer', env, work)]
    rclpy.init()
    node = rclpy.create_node('sitl_hover_camera')
    fixes: list = []
    node.create_subscription(NavSatFix, '/localizer/fix', fixes.append, 50)
    pub_img = node.create_publisher(CompressedImage, itf.TOPIC_IMAGE_COMPRESSED, qos_profile_sensor_data)
    pub_info = node.create_publisher(CameraInfo, itf.TOPIC_CAMERA_INFO, qos_profile_sensor_data)
    ex = SingleThreadedExecutor()
    ex.add_node(node)
    threading.Thread(target=ex.spin, daemon=True).start()
    try:
        cam, frames = _hover_frames(refmap, anchor, centre, 6, np.random.default_rng(5))
        blank = np.full_like(frames[0], 128)
        # SITL: the GPS from MAVLink only, then a reboot so that it takes effect.
        # The monitor thread reads the connection; replies are picked from its list.
        t0 = time.monotonic()
        while not mon.of('HEARTBEAT'):
            if time.monotonic() - t0 > 90:
                raise RuntimeError('no heartbeat from SITL on SERIAL1')
            time.sleep(0.2)
        for name, value in (('GPS1_TYPE', 14.0), ('SIM_GPS1_ENABLE', 0.0)):
            for _ in range(10):
                mon.conn.mav.param_set_send(mon.conn.target_system, mon.conn.target_component, name.encode(),
                                            value, mavutil.mavlink.MAV_PARAM_TYPE_REAL32)
                time.sleep(0.5)
                if any(m.param_id == name and m.param_value == value for m in mon.of('PARAM_VALUE')):
                    break
            else:
                raise RuntimeError(f"SITL did not take {name} = {value}")
        mon.conn.mav.command_long_send(mon.conn.target_system, mon.conn.target_component,
                                       mavutil.mavlink.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, 0, 1, 0, 0, 0, 0, 0, 0)
        time.sleep(3.0)
        t_reboot = time.monotonic()
        while time.monotonic() - t_reboot < 60 and not [m for t, m in list(mon.msgs) if t > t_reboot
                                                        and m.get_type() == 'HEARTBEAT']:
            time.sleep(0.2)
        mon.conn.mav.request_data_stream_send(mon.conn.target_system, mon.conn.target_component,
                                              mavutil.mavlink.MAV_DATA_STREAM_ALL, 4, 1)
        res['phases']['sitl_ready_s'] = time.monotonic() - t_start
        bridge = NodeProc('gps_input_node', {'connection': 'udpin:127.0.0.1:14550', 'publish_telemetry': True,
                                             'stream_rate_hz': 20.0, 'no_fix': 'send', 'satellites_visible': 10,
                                             # ArduPilot's GLOBAL_POSITION_INT.alt stays 0 until the EKF has an
                                             # origin, which needs these very fixes; relative_alt (baro) does not.
                                             'altitude_source': 'relative', 'home_datum_height_m': float(centre[2])},
                                'gps_input', env, work)
        procs.append(bridge)
        t0 = time.monotonic()
        while 'gallery ok' not in procs[1].log():
            if time.monotonic() - t0 > 240 or any(p.p.poll() is not None for p in procs):
                raise RuntimeError('the localizer never got its gallery')
            time.sleep(0.5)
        res['phases']['gallery_ok_s'] = time.monotonic() - t_start

        def texts_after(t):
            return [(tt, m.text) for tt, m in list(mon.msgs) if tt > t and m.get_type() == 'STATUSTEXT']

        def publish(img):
            stamp = node.get_clock().now().to_msg()
            pub_info.publish(messages.camera_info(cam, stamp, itf.FRAME_CAMERA))
            pub_img.publish(messages.compressed_image(img, stamp, itf.FRAME_CAMERA))

        t_fix = time.monotonic()
        using_at = None
        k = 0
        while True:
            publish(frames[k % len(frames)])
            k += 1
            time.sleep(0.5)
            now = time.monotonic()
            if using_at is None and any('IMU0 is using GPS' in t for _, t in texts_after(t_fix)):
                using_at = now
            if using_at is not None and now - using_at > FIX_PHASE_AFTER_USING_S:
                break
            if now - t_fix > TIMEOUT_USING_GPS_S:
                break
        res['phases']['fix_phase_start_s'] = t_fix - t_start
        res['phases']['using_gps_after_s'] = None if using_at is None else using_at - t_fix
        t_nofix = time.monotonic()
        nofix_stamp = codec.stamp_to_sec(node.get_clock().now().to_msg())   # fixes of older frames may follow
        stopped_at = None
        while time.monotonic() - t_nofix < TIMEOUT_STOPPED_AIDING_S:
            publish(blank)
            k += 1
            time.sleep(0.5)
            if stopped_at is None and any('IMU0 stopped aiding' in t for _, t in texts_after(t_nofix)):
                stopped_at = time.monotonic()
            if stopped_at is not None and time.monotonic() - stopped_at > 3.0:
                break
        res['phases']['no_fix_start_s'] = t_nofix - t_start
        res['phases']['stopped_aiding_after_s'] = None if stopped_at is None else stopped_at - t_nofix

        def rel(t):
            return t - t_start
        res['statustext'] = [(rel(t), m.text) for t, m in list(mon.msgs) if m.get_type() == 'STATUSTEXT']
        res['ekf'] = [(rel(t), int(m.flags)) for t, m in list(mon.msgs) if m.get_type() == 'EKF_STATUS_REPORT']
        res['global_position'] = [(rel(t), m.lat / 1e7, m.lon / 1e7, m.alt / 1000.0) for t, m in list(mon.msgs)
                                  if m.get_type() == 'GLOBAL_POSITION_INT']
        res['fixes'] = [{'ok': f.status.status >= 0, 'lat': f.latitude, 'lon': f.longitude,
                         'cov': list(f.position_covariance),
                         'phase': 'fix' if codec.stamp_to_sec(f.header.stamp) < nofix_stamp else 'no_fix'}
                        for f in list(fixes)]
        res['anchor'] = anchor.to_dict()
        res['bridge_log'] = bridge.log()[-4000:]
        res['localizer_log'] = procs[1].log()[-4000:]
    finally:
        ex.shutdown()
        for p in procs:
            p.stop()
        node.destroy_node()
        rclpy.shutdown()
        mon.close()
        sitl.terminate()
        try:
            sitl.wait(10)
        except subprocess.TimeoutExpired:
            sitl.kill()
        Path(result_path).write_text(json.dumps(res, default=float))


if __name__ == '__main__':
    main(*sys.argv[1:4])
