"""Play a bag into the real gallery and localizer nodes over DDS, record their outputs to an MCAP
beside the report, and score them against the ground truth (``anyvisloc evaluate --bag``, the
demo and the latency benchmark share it).

The player publishes the bag's own CDR bytes (no re-encoding), one sample at a time:
``--rate recorded`` keeps the recorded spacing, ``--rate max`` sends the next sample as soon as
the localizer has answered the previous one (a NavSatFix, FIX or NO_FIX) or a timeout passed.
"""
from __future__ import annotations

import math
import os
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import yaml

from anyvisloc_ros import interfaces as itf
from anyvisloc_ros.config import Config, flatten
from anyvisloc_ros.core.camera import R_to_attitude
from anyvisloc_ros.core.geo import GeoAnchor
from anyvisloc_ros.data.maps import open_map
from anyvisloc_ros.tools.common.bagio import pose_stamped_to_pose, read_replay_info
from anyvisloc_ros.tools.common.dds_domain import claim_domain
from anyvisloc_ros.tools.common.report import SampleRecord, summarize, write_report

__all__ = ['INDEPENDENT_SAMPLES', 'bag_anchor', 'evaluate_bag', 'is_dataset_replay', 'map_from_bag', 'no_fix_reason', 'params_file',
           'ros_env', 'spawn_node', 'stop_nodes']

# Inputs first, image last: the localizer syncs each image with attitude/altitude already received.
_ORDER = {itf.TOPIC_CAMERA_INFO: 0, itf.TOPIC_IMU: 1, itf.TOPIC_ALTITUDE: 2, itf.TOPIC_IMAGE_RAW: 3,
          itf.TOPIC_IMAGE_COMPRESSED: 3}
_OUTPUTS = {'/localizer/fix': 'sensor_msgs/msg/NavSatFix',
            '/localizer/pose': 'geometry_msgs/msg/PoseWithCovarianceStamped',
            '/localizer/outcome': 'diagnostic_msgs/msg/DiagnosticArray',
            '/diagnostics': 'diagnostic_msgs/msg/DiagnosticArray'}


@dataclass
class _Sample:
    stamp_ns: int
    msgs: list = field(default_factory=list)     # (topic, msgtype, raw bytes)
    gt_pose: object = None


def _load_samples(bag: Path) -> tuple[list[_Sample], dict[str, str], bool]:
    """Group the bag's input messages by header stamp; keep the ground truth for scoring."""
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    by_stamp: dict[int, _Sample] = {}
    types: dict[str, str] = {}
    raw_images = False
    with AnyReader([bag], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as reader:
        for conn, t, raw in reader.messages():
            if conn.topic not in _ORDER and conn.topic != itf.TOPIC_GT_POSE:
                continue
            msg = reader.deserialize(raw, conn.msgtype)
            st = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
            s = by_stamp.setdefault(st, _Sample(st))
            if conn.topic == itf.TOPIC_GT_POSE:
                s.gt_pose = pose_stamped_to_pose(msg)
            else:
                s.msgs.append((conn.topic, conn.msgtype, bytes(raw)))
                types[conn.topic] = conn.msgtype
                raw_images |= conn.topic == itf.TOPIC_IMAGE_RAW
    samples = [by_stamp[k] for k in sorted(by_stamp)]
    for s in samples:
        s.msgs.sort(key=lambda m: _ORDER[m[0]])
    return samples, types, raw_images


def _message_class(msgtype: str):
    pkg, _, name = msgtype.split('/')
    import importlib
    return getattr(importlib.import_module(f"{pkg}.msg"), name)


#: The localizer's parameters for a bag of independent dataset samples, not a flight: the
#: jump-from-last-fix gate would reject every other frame, and a track or a heading-bias estimate
#: would carry one view's pose into the next.  The offline evaluator likewise resets the localizer
#: per sample and takes the prior as exact (localizer.heading_sigma_deg, not the Imu's declared one).
INDEPENDENT_SAMPLES = {'localizer.gates.max_speed_mps': 1e6, 'localizer.tracking.enabled': False,
                       'heading_from_imu': False}


def params_file(cfg: Config, node_params: dict, path: Path):
    """One params file for both nodes: the config tree plus each node's own values."""
    flat = {k: v for k, v in flatten(cfg).items()}
    body = {name: {'ros__parameters': {**flat, **node_params.get(name, {})}} for name in ('gallery', 'localizer')}
    path.write_text(yaml.safe_dump(body, sort_keys=False))


def ros_env() -> dict:
    """The environment for the nodes: a domain of this process's own, discovery on loopback only
    (also set here, so this process's own rclpy node joins the same domain)."""
    env = dict(os.environ)
    if 'ROS_DOMAIN_ID' not in env:
        env['ROS_DOMAIN_ID'] = str(claim_domain())
    env.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    os.environ.update({k: env[k] for k in ('ROS_DOMAIN_ID', 'ROS_AUTOMATIC_DISCOVERY_RANGE')})
    return env


def spawn_node(exe: str, params: Path, env: dict, log_path: Path) -> subprocess.Popen:
    """Start a node's console script (``gallery`` / ``localizer``) from this interpreter's venv."""
    fh = open(log_path, 'w')   # noqa: SIM115 -- the child owns it until it exits
    return subprocess.Popen([str(Path(sys.executable).parent / exe), '--ros-args', '--params-file', str(params)],
                            stdout=fh, stderr=subprocess.STDOUT, env=env)


def stop_nodes(procs: list[subprocess.Popen]):
    """SIGTERM every node, then wait for each (killing one that does not stop in 10 s)."""
    for p in procs:
        p.terminate()
    for p in procs:
        try:
            p.wait(10)
        except subprocess.TimeoutExpired:
            p.kill()


def bag_anchor(bag: Path, refmap):
    """The geo anchor the replayer wrote into the bag's info topic, else the map's own."""
    try:
        scenes = read_replay_info(bag).get('scenes') or []
        if scenes and scenes[0].get('anchor'):
            return GeoAnchor.from_geo_block(scenes[0]['anchor'])
    except Exception:  # noqa: BLE001 -- no info topic: the map's own anchor
        pass
    return refmap.anchor


def evaluate_bag(bag: Path, cfg: Config, out: Path, *, map_path: str, mode: str = 'aerial', rate: str = 'max',
                 answer_timeout_s: float = 60.0, startup_timeout_s: float = 600.0, progress: bool = True,
                 independent_samples: bool | None = None, stamped_records: list | None = None,
                 track_log: list | None = None) -> dict:
    """``stamped_records``, if given, receives ``(header stamp ns, SampleRecord)`` per frame (the
    flight metrics need the times); ``track_log`` the localizer's "tracking" diagnostics as
    :class:`~anyvisloc_ros.tools.flight.metrics.TrackReport` in seconds since the first frame
    was sent (none without tracking)."""
    import rclpy
    from rclpy.node import Node
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from rclpy.serialization import serialize_message
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    out.mkdir(parents=True, exist_ok=True)
    samples, types, raw_images = _load_samples(bag)
    if independent_samples is None:
        independent_samples = is_dataset_replay(bag)
    if not samples:
        raise ValueError(f"{bag}: no input messages")
    env = ros_env()
    node_params = {'gallery': {'map_path': str(map_path), 'map_mode': mode},
                   'localizer': {'map_path': str(map_path), 'map_mode': mode, 'publish_no_fix': True,
                                 'image_transport': 'raw' if raw_images else 'compressed',
                                 'max_latency_s': 1e6}}
    if independent_samples:
        node_params['localizer'].update(INDEPENDENT_SAMPLES)
    params = out / 'nodes_params.yaml'
    params_file(cfg, node_params, params)
    procs = [spawn_node('gallery', params, env, out / 'gallery_node.log'),
             spawn_node('localizer', params, env, out / 'localizer_node.log')]
    rclpy.init()
    node = Node('anyvisloc_bag_player')
    pubs = {t: node.create_publisher(_message_class(mt), t, QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE))
            for t, mt in types.items()}
    answers: dict[int, tuple[object, float]] = {}
    poses: dict[int, object] = {}
    outcomes: dict[int, tuple[str, str]] = {}    # stamp -> (reason, detail) of a NO_FIX or a drop
    recorded: list[tuple[str, int, bytes]] = []
    lock = threading.Condition()
    diag_ok = threading.Event()

    def on_fix(msg):
        st = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
        with lock:
            answers[st] = (msg, time.perf_counter())
            recorded.append(('/localizer/fix', time.time_ns(), serialize_message(msg)))
            lock.notify_all()

    def on_pose(msg):
        st = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
        with lock:
            poses[st] = msg
            recorded.append(('/localizer/pose', time.time_ns(), serialize_message(msg)))

    def on_outcome(msg):
        st = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
        with lock:
            recorded.append(('/localizer/outcome', time.time_ns(), serialize_message(msg)))
            for s in msg.status:
                kv = {v.key: v.value for v in s.values}
                if kv.get('kind') != 'fix':
                    outcomes[st] = (kv.get('reason') or s.message, kv.get('detail', ''))

    track_raw: list[tuple[float, str, int]] = []
    compass: list[str] = []      # the tracking status's last word on the IMU heading

    def on_diag(msg):
        with lock:
            recorded.append(('/diagnostics', time.time_ns(), serialize_message(msg)))
        for s in msg.status:
            if s.name.endswith(': tracking'):
                kv = {v.key: v.value for v in s.values}
                with lock:
                    track_raw.append((time.perf_counter(), kv.get('state', ''), int(kv.get('track_losses', 0))))
                    if kv.get('compass'):
                        compass[:] = [kv['compass']]
            if s.name.startswith('localizer') and any(kv.key == 'gallery' and kv.value == 'ok' for kv in s.values):
                diag_ok.set()

    from diagnostic_msgs.msg import DiagnosticArray
    from geometry_msgs.msg import PoseWithCovarianceStamped
    from sensor_msgs.msg import NavSatFix
    node.create_subscription(NavSatFix, '/localizer/fix', on_fix, 50)
    node.create_subscription(PoseWithCovarianceStamped, '/localizer/pose', on_pose, 50)
    node.create_subscription(DiagnosticArray, '/diagnostics', on_diag, 50)
    node.create_subscription(DiagnosticArray, '/localizer/outcome', on_outcome, 50)
    spin = threading.Thread(target=rclpy.spin, args=(node,), daemon=True)
    spin.start()
    sent_at: dict[int, float] = {}
    try:
        t0 = time.perf_counter()
        while not diag_ok.wait(1.0):
            if any(p.poll() is not None for p in procs):
                raise RuntimeError(f"a node exited early; see {out}/gallery_node.log and localizer_node.log")
            if time.perf_counter() - t0 > startup_timeout_s:
                raise RuntimeError("the localizer never reported a ready gallery")
        from tqdm import tqdm
        bar = tqdm(samples, desc='bag -> nodes', unit='frame', disable=not progress)
        start_wall, start_stamp = time.perf_counter(), samples[0].stamp_ns
        for s in bar:
            if rate == 'recorded':
                delay = (s.stamp_ns - start_stamp) / 1e9 - (time.perf_counter() - start_wall)
                if delay > 0:
                    time.sleep(delay)
            for topic, _, raw in s.msgs:
                if topic in _ORDER and _ORDER[topic] == 3:
                    sent_at[s.stamp_ns] = time.perf_counter()
                pubs[topic].publish(raw)
            if rate == 'max':
                with lock:
                    lock.wait_for(lambda: s.stamp_ns in answers, timeout=answer_timeout_s)
        with lock:  # let the last answers arrive
            lock.wait_for(lambda: all(s.stamp_ns in answers for s in samples), timeout=answer_timeout_s)
    finally:
        stop_nodes(procs)
        node.destroy_node()
        rclpy.shutdown()

    # Record what the nodes said, next to the report.
    store = get_typestore(Stores.ROS2_JAZZY)
    rec_path = out / 'outputs'
    if rec_path.exists():
        import shutil
        shutil.rmtree(rec_path)
    with Writer(rec_path, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        conns = {t: w.add_connection(t, mt, typestore=store) for t, mt in _OUTPUTS.items()}
        for topic, t_ns, raw in sorted(recorded, key=lambda r: r[1]):
            w.write(conns[topic], t_ns, raw)

    records = []
    lat = []
    for i, s in enumerate(samples):
        gt = s.gt_pose
        ans = answers.get(s.stamp_ns)
        pose_msg = poses.get(s.stamp_ns)
        fixed = ans is not None and ans[0].status.status >= 0 and pose_msg is not None
        pred = (np.array([pose_msg.pose.pose.position.x, pose_msg.pose.pose.position.y]) if pose_msg is not None
                else np.full(2, np.nan))
        err = float(np.linalg.norm(pred - gt.C[:2])) if fixed else math.inf
        latency = (ans[1] - sent_at[s.stamp_ns]) * 1e3 if ans is not None and s.stamp_ns in sent_at else math.nan
        if math.isfinite(latency):
            lat.append(latency)
        cov = None
        m2 = float('nan')
        if fixed:
            cov = np.array(pose_msg.pose.covariance).reshape(6, 6)[:2, :2]
            d = pred - gt.C[:2]
            try:
                m2 = float(d @ np.linalg.solve(cov, d))
            except np.linalg.LinAlgError:
                m2 = math.inf
        _, tilt, yaw = R_to_attitude(gt.R)
        records.append(SampleRecord(
            sample_id=f"frame_{i:04d}", scene='bag', status='FIX' if fixed else 'NO_FIX',
            reason='' if fixed else no_fix_reason(ans is not None, outcomes.get(s.stamp_ns)),
            detail='' if fixed else outcomes.get(s.stamp_ns, ('', ''))[1],
            error_m=err, error_ungated_m=err, pred_x=float(pred[0]), pred_y=float(pred[1]),
            true_x=float(gt.C[0]), true_y=float(gt.C[1]), altitude_m=float(gt.C[2]), pitch_deg=90.0 - tilt,
            yaw_deg=yaw, n_inliers=0, n_matches=0, reproj_rms=float('nan'),
            sigma_xy_m=float(math.sqrt(max(np.linalg.eigvalsh(cov).max(), 0))) if cov is not None else float('nan'),
            mahalanobis2=m2, level=-1, timings_ms={'total': latency}))
    if stamped_records is not None:
        stamped_records.extend(zip([s.stamp_ns for s in samples], records))
    if track_log is not None:
        from anyvisloc_ros.tools.flight.metrics import TrackReport
        track_log.extend(TrackReport(pc - start_wall, state, losses) for pc, state, losses in track_raw
                         if pc >= start_wall)
    summary = summarize(records, cfg, {'name': 'bag', 'bag': str(bag), 'transport': 'DDS (real nodes)',
                                       'rate': rate, 'map': str(map_path), 'map_mode': mode})
    if compass:
        summary['compass'] = compass[0]
    summary['latency_dds_ms'] = ({'p50': float(np.percentile(lat, 50)), 'p95': float(np.percentile(lat, 95))}
                                 if lat else {})
    # The nodes publish gated output only; each record's error_ungated_m equals error_m, so the
    # summary's ungated accuracy is the gated one.
    refmap = None
    try:
        refmap = open_map(Path(map_path), mode=mode)
    except Exception:  # the plot backdrop is optional
        pass
    write_report(out, records, summary, refmap)
    return summary


def no_fix_reason(answered: bool, outcome: tuple[str, str] | None) -> str:
    """Why a frame has no fix in the report: the reason the localizer gave on ``~/outcome`` (a
    NO_FIX or a drop), ``no_fix`` for a NO_FIX NavSatFix whose outcome never arrived, and
    ``no_answer`` for a frame the localizer never answered (dropped while it was busy)."""
    if outcome is not None and outcome[0]:
        return outcome[0]
    return 'no_fix' if answered else 'no_answer'


def is_dataset_replay(bag: Path) -> bool:
    """Bags written by ``anyvisloc replay`` hold independent AnyVisLoc samples, not a trajectory
    (but for a flight scene's, docs/design.md, Flights)."""
    try:
        info = read_replay_info(bag)
        return info.get('tool') == 'anyvisloc replay' and 'flight' not in info
    except Exception:
        return False


def map_from_bag(bag: Path) -> str | None:
    """The reference scene a replayer bag names, or None."""
    try:
        info = read_replay_info(bag)
    except Exception:
        return None
    scenes = info.get('scenes') or []
    return scenes[0]['reference'] if scenes else None
