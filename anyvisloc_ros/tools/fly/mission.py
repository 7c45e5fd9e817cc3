"""One closed-loop flight, start to end: the autopilot, the nodes, the camera simulator, the
mission, the GNSS loss, and the record the report is made from."""
from __future__ import annotations

import json
import threading
import time
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from anyvisloc_ros import interfaces as itf
from anyvisloc_ros.core.camera import Camera
from anyvisloc_ros.tools.common.runner import config_from_args
from anyvisloc_ros.tools.evaluation.dds_eval import params_file, ros_env, spawn_node, stop_nodes
from anyvisloc_ros.tools.fly.ardupilot import ArduPilotSitl
from anyvisloc_ros.tools.fly.camera import CameraSim, TruthLog
from anyvisloc_ros.tools.fly.link import GroundLink, LinkError, MissionItem
from anyvisloc_ros.tools.fly.outcome import FlightRecord, write_outcome
from anyvisloc_ros.tools.fly.px4 import Px4Sitl
from anyvisloc_ros.tools.fly.survey import plan_survey

__all__ = ['fly_mission']

#: Streams asked of the autopilot on the ground link, per simulated second.
_STREAMS = {'ATTITUDE': 25.0, 'GLOBAL_POSITION_INT': 10.0, 'EKF_STATUS_REPORT': 2.0, 'ESTIMATOR_STATUS': 2.0,
            'GPS_RAW_INT': 2.0, 'GPS2_RAW': 2.0, 'MISSION_CURRENT': 2.0, 'SYSTEM_TIME': 5.0, 'HOME_POSITION': 1.0}
_AUTOPILOTS = {'ardupilot': ArduPilotSitl, 'px4': Px4Sitl}


def _mount(pitch_deg: float) -> np.ndarray:
    """base_link -> camera optical: the gimbal pitched ``pitch_deg`` below the horizon."""
    return itf.rpy_to_R((0.0, float(pitch_deg), 0.0)) @ itf.default_mount()


def fly_mission(args, sitl_dir: Path, out: Path) -> dict:
    from anyvisloc_ros.data.maps import open_map
    out.mkdir(parents=True, exist_ok=True)
    refmap = open_map(Path(args.map), mode=args.map_mode)
    anchor = refmap.anchor
    if anchor is None:
        raise SystemExit(f"anyvisloc fly: {args.map} has no geo anchor; the autopilot needs latitude and longitude")
    width, height = (int(v) for v in str(args.camera_size).lower().split('x'))
    camera = Camera.from_fov(width, height, 70.0)
    mount = _mount(args.pitch)
    margin = args.height / np.tan(np.radians(max(args.pitch, 20.0))) + 60.0
    survey = plan_survey(refmap.bounds, args.length, args.height, margin, args.spacing)
    home_xy = survey.waypoints_xy[0]
    ground = float(np.nanmedian(refmap.dsm_height(np.array([home_xy, home_xy + 2.0, home_xy - 2.0]))))
    lat, lon = (float(v) for v in anchor.map_to_wgs84(np.array([*home_xy, ground]))[:2])
    home = (lat, lon, ground + anchor.height_offset, 0.0)
    und = 0.0 if anchor.geoid_undulation is None else float(anchor.geoid_undulation)

    def wgs(xy):
        la, lo = anchor.map_to_wgs84(np.array([xy[0], xy[1], ground]))[:2]
        return float(la), float(lo)

    delay_ms = args.fix_delay_ms if args.fix_delay_ms is not None else int(min(250, round(850 * args.speedup)))
    sitl = _AUTOPILOTS[args.autopilot].from_folder(sitl_dir, out / 'sitl', home, args.speedup, delay_ms)
    cfg = config_from_args(args.preset, None, args.set)
    cfg.gallery.altitude_min_m = max(10.0, min(cfg.gallery.altitude_min_m, args.height * 0.5))
    mount_rpy = [float(v) for v in Rotation.from_matrix(mount).as_euler('xyz', degrees=True)]
    common = {'map_path': str(args.map), 'map_mode': args.map_mode, 'use_sim_time': True,
              'anchor.vertical_datum': 'unknown', 'anchor.geoid_undulation': und}
    node_params = {'gallery': common,
                   'localizer': {**common, 'camera_mount_rpy_deg': mount_rpy, 'publish_no_fix': True,
                                 'sync_tolerance_s': 0.1}}
    params_file(cfg, node_params, out / 'nodes_params.yaml')
    bridge_params = {'gps_input': {'ros__parameters': {
        **sitl.bridge_params(), 'publish_telemetry': True, 'use_sim_time': True, 'geoid_undulation': und,
        # GLOBAL_POSITION_INT.alt needs an EKF origin; relative_alt is the baro's height above home.
        'altitude_source': 'relative', 'home_datum_height_m': ground}}}
    (out / 'bridge_params.yaml').write_text(json.dumps(bridge_params))

    env = ros_env()
    record = FlightRecord(survey=survey, home=home, speedup=args.speedup, camera_rate_hz=args.camera_rate)
    truth = TruthLog()
    procs: list = []
    link = None
    cam = None
    ros = None
    try:
        sitl.start()
        link = GroundLink(sitl.ground_url)
        sitl.configure(link)
        # After the reboot: the simulated clock restarts at it.
        link.listen(truth.on_message)
        link.listen(lambda m: record.on_mavlink(m, truth.sim_t))
        mav = link.mavutil.mavlink
        for name, rate in {sitl.truth_message: 25.0, **_STREAMS}.items():
            link.stream(getattr(mav, f'MAVLINK_MSG_ID_{name}'), rate)
        procs = [spawn_node('gallery', out / 'nodes_params.yaml', env, out / 'gallery_node.log'),
                 spawn_node('localizer', out / 'nodes_params.yaml', env, out / 'localizer_node.log'),
                 spawn_node('gps_input', out / 'bridge_params.yaml', env, out / 'gps_input_node.log')]
        ros = _RosSide(env, refmap, anchor, camera, mount, truth, args.camera_rate, record)
        cam = ros.camera
        cam.start()
        _wait_log(out / 'localizer_node.log', 'gallery ok', 600, procs)
        record.event('gallery_ok')
        legs = [MissionItem(mav.MAV_CMD_NAV_WAYPOINT, *wgs(p), args.height) for p in survey.waypoints_xy[1:]]
        legs.append(MissionItem(mav.MAV_CMD_NAV_LAND, *wgs(survey.land_xy), 0.0))
        items = sitl.mission(MissionItem(mav.MAV_CMD_NAV_TAKEOFF, *wgs(home_xy), args.height), legs)
        link.upload_mission(items)
        link.wait(lambda: sitl.ready(link), 180, 'the EKF on the simulated GNSS')
        sitl.start_mission(link)
        record.event('armed')
        # The index of the first survey waypoint after the take-off item.
        first_leg = len(items) - len(legs)
        _fly(link, sitl, record, args, len(items), first_leg, procs)
    except (LinkError, RuntimeError, OSError, KeyboardInterrupt) as e:
        record.failure = f"{type(e).__name__}: {e}"
    finally:
        # Each step on its own: the report is written whatever stopped the flight.
        for step in (lambda: cam and cam.stop(), lambda: ros and ros.close(), lambda: stop_nodes(procs),
                     lambda: link and record.take(truth), lambda: link and link.close(), sitl.stop):
            try:
                step()
            except Exception as e:  # noqa: BLE001
                record.failure = record.failure or f"clean-up: {type(e).__name__}: {e}"

    record.camera_frames = [] if cam is None else list(cam.frames)
    record.render_s = [] if cam is None else list(cam.render_s)
    return write_outcome(out, record, refmap, anchor, sitl.logs())


def _fly(link: GroundLink, sitl, record: FlightRecord, args, n_items: int, first_leg: int, procs):
    """From the mission start to the landing: the GNSS loss at its waypoint, then wait for disarm."""
    mav = link.mavutil.mavlink
    t_end = time.monotonic() + args.timeout
    lost = was_armed = False
    max_seq = 0
    while time.monotonic() < t_end:
        if any(p.poll() is not None for p in procs):
            raise RuntimeError("a node exited during the flight (see its log)")
        cur = link.of('MISSION_CURRENT', time.monotonic() - 5.0)
        seq = cur[-1].seq if cur else 0
        max_seq = max(max_seq, seq)       # a failsafe's mode change reports item 0
        if not lost and seq >= first_leg + args.gnss_loss_waypoint - 1:
            sitl.lose_gnss(link)
            record.event('gnss_lost')
            lost = True
        hb = [m for m in link.of('HEARTBEAT', time.monotonic() - 5.0) if m.autopilot != mav.MAV_AUTOPILOT_INVALID]
        armed = bool(hb and hb[-1].base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED)
        was_armed |= armed
        if was_armed and not armed:
            record.event('landed')
            record.completed = max_seq >= n_items - 1    # disarmed on the landing item, not before it
            if not record.completed:
                record.failure = f"disarmed at mission item {max_seq} of {n_items}"
            return
        time.sleep(0.2)
    raise RuntimeError(f"the mission did not end within {args.timeout:.0f} s")


def _wait_log(path: Path, text: str, timeout: float, procs):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if path.exists() and text in path.read_text(errors='replace'):
            return
        if any(p.poll() is not None for p in procs):
            raise RuntimeError(f"a node exited before '{text}' (see {path.parent})")
        time.sleep(0.5)
    raise RuntimeError(f"no '{text}' in {path} within {timeout:.0f} s")


class _RosSide:
    """The fly process's own rclpy node: the camera simulator and a recorder of the fixes."""

    def __init__(self, env, refmap, anchor, camera, mount, truth, rate_hz, record: FlightRecord):
        import rclpy
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.signals import SignalHandlerOptions
        from sensor_msgs.msg import NavSatFix
        # No rclpy signal handlers: an interrupt ends the flight through its clean-up and report.
        rclpy.init(signal_handler_options=SignalHandlerOptions.NO)
        self.rclpy = rclpy
        self.node = rclpy.create_node('anyvisloc_fly')
        self.camera = CameraSim(self.node, refmap, anchor, camera, mount, truth, rate_hz)
        self.node.create_subscription(NavSatFix, '/localizer/fix', record.on_fix, 50)
        self.ex = SingleThreadedExecutor()
        self.ex.add_node(self.node)
        threading.Thread(target=self.ex.spin, daemon=True).start()

    def close(self):
        self.ex.shutdown()
        self.node.destroy_node()
        self.rclpy.shutdown()
