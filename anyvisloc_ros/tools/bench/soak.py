"""``anyvisloc bench soak``: replay a bag in a loop through the real gallery and localizer nodes
for ``--minutes`` and watch the localizer process for growth.

Every ``--sample-s`` seconds it records the localizer's RSS and anonymous memory
(``/proc/PID/smaps_rollup``), its open file descriptors and threads, the latency p50/p95 of the
answers in that window (image published -> NavSatFix received) and the counters of its
/diagnostics (frames received/processed, dropped, stale).  It writes ``soak.csv``,
``soak.json`` (summary and verdict) and ``soak.png`` into ``--out``.

Each loop re-stamps the bag's messages after the previous loop, so the localizer sees one long
flight.  ``--rate max`` is closed-loop (the next frame when the answer to the previous one has
arrived); ``--rate HZ`` publishes at a fixed rate whatever the answers.

Verdict (issue 16): RSS over the last minute no more than ``--rss-tolerance`` above its value
in the minute to the end of the warm-up (``--warmup-min``, 5 minutes by default; medians of the
samples), file descriptors and threads constant after the warm-up, no dropped frames in closed
loop, and no latency drift (the p50 of the last third of the run within ``--latency-tolerance``
of the first third after the warm-up).

``--in-process`` runs the same loop through :class:`~anyvisloc_ros.core.localizer.Localizer`
in this process instead (no DDS; :mod:`.soak_in_process`), for the comparison of the two paths.
"""
from __future__ import annotations

import importlib
import json
import math
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from anyvisloc_ros import interfaces as itf
from anyvisloc_ros.config import Config
from anyvisloc_ros.tools.bench.soak_in_process import soak_in_process
from anyvisloc_ros.tools.bench.soak_metrics import Sample, close_last_window, plot, process_probe, verdict, write_csv
from anyvisloc_ros.tools.evaluation.dds_eval import (INDEPENDENT_SAMPLES, is_dataset_replay, params_file, ros_env,
                                                     spawn_node, stop_nodes)

# Inputs first, image last: the localizer pairs each image with attitude/altitude already received.
_TOPIC_ORDER = {itf.TOPIC_CAMERA_INFO: 0, itf.TOPIC_IMU: 1, itf.TOPIC_ALTITUDE: 2, itf.TOPIC_IMAGE_RAW: 3,
                itf.TOPIC_IMAGE_COMPRESSED: 3}
_IMAGE_TOPICS = (itf.TOPIC_IMAGE_RAW, itf.TOPIC_IMAGE_COMPRESSED)
#: /diagnostics keys of the localizer recorded in each sample
COUNTERS = ('frames_received', 'frames_processed', 'fixes', 'no_fixes', 'dropped_frames', 'stale_frames')


# --------------------------------------------------------------------------------------------
# the bag, looped


@dataclass
class _Frame:
    stamp_ns: int
    msgs: list                   # (topic, rclpy message), inputs first, image last


def load_frames(bag: Path) -> tuple[list[_Frame], dict[str, str]]:
    """The bag's input messages as rclpy messages grouped by header stamp, and topic -> type."""
    from rclpy.serialization import deserialize_message
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    by_stamp: dict[int, _Frame] = {}
    types: dict[str, str] = {}
    with AnyReader([bag], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as reader:
        for conn, _, raw in reader.messages():
            if conn.topic not in _TOPIC_ORDER:
                continue
            msg = deserialize_message(bytes(raw), _message_class(conn.msgtype))
            st = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
            by_stamp.setdefault(st, _Frame(st, [])).msgs.append((conn.topic, msg))
            types[conn.topic] = conn.msgtype
    frames = [by_stamp[k] for k in sorted(by_stamp)]
    for f in frames:
        f.msgs.sort(key=lambda m: _TOPIC_ORDER[m[0]])
    if not any(t in _IMAGE_TOPICS for f in frames for t, _ in f.msgs):
        raise ValueError(f"{bag}: no camera images on {' or '.join(_IMAGE_TOPICS)}")
    return frames, types


def _message_class(msgtype: str):
    pkg, _, name = msgtype.split('/')
    return getattr(importlib.import_module(f"{pkg}.msg"), name)


def _set_stamp(msg, stamp_ns: int) -> None:
    msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(stamp_ns, 1_000_000_000)


# --------------------------------------------------------------------------------------------
# through the nodes


def _node_params(cfg: Config, bag: Path, map_path: str, mode: str, path: Path) -> None:
    common = {'map_path': str(map_path), 'map_mode': mode}
    loc = {**common, 'publish_no_fix': True}
    if is_dataset_replay(bag):
        loc.update(INDEPENDENT_SAMPLES)
    params_file(cfg, {'gallery': common, 'localizer': loc}, path)


class _Listener:
    """The player's view of the localizer: answers by stamp and the latest diagnostics values."""

    def __init__(self, node):
        from diagnostic_msgs.msg import DiagnosticArray
        from sensor_msgs.msg import NavSatFix
        self.cond = threading.Condition()
        self.sent: dict[int, float] = {}
        self.answered: set[int] = set()
        self.window_ms: list[float] = []
        self.all_ms: list[tuple[float, float]] = []     # (time, latency)
        self.diag: dict[str, str] = {}
        node.create_subscription(NavSatFix, '/localizer/fix', self._on_fix, 50)
        node.create_subscription(DiagnosticArray, '/diagnostics', self._on_diag, 50)

    def _on_fix(self, msg):
        st = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
        now = time.perf_counter()
        with self.cond:
            t = self.sent.pop(st, None)
            self.answered.add(st)
            if t is not None:
                self.window_ms.append((now - t) * 1e3)
                self.all_ms.append((now, (now - t) * 1e3))
            self.cond.notify_all()

    def _on_diag(self, msg):
        # The localizer publishes one status per concern; the counters are spread over them.
        values = {kv.key: kv.value for s in msg.status if s.name.startswith('localizer') for kv in s.values}
        if values:
            with self.cond:
                self.diag = {**self.diag, **values}
                self.cond.notify_all()

    def take_window(self) -> list[float]:
        with self.cond:
            w, self.window_ms = self.window_ms, []
        return w


def soak(bag: Path, cfg: Config, out: Path, *, map_path: str, mode: str = 'aerial', minutes: float = 30.0,
         rate: str = 'max', sample_s: float = 10.0, node_env: dict | None = None, answer_timeout_s: float = 60.0,
         startup_timeout_s: float = 600.0, progress: bool = True) -> list[Sample]:
    """Run the soak through the real nodes; returns the samples (also written to ``out/soak.csv``)."""
    import rclpy
    from rclpy.node import Node
    from rclpy.qos import QoSProfile, ReliabilityPolicy

    out.mkdir(parents=True, exist_ok=True)
    frames, types = load_frames(bag)
    env = ros_env()
    loc_env = {**env, **(node_env or {})}
    params = out / 'nodes_params.yaml'
    _node_params(cfg, bag, map_path, mode, params)
    procs = [spawn_node('gallery', params, env, out / 'gallery_node.log'),
             spawn_node('localizer', params, loc_env, out / 'localizer_node.log')]
    localizer_pid = procs[1].pid
    rclpy.init()
    node = Node('anyvisloc_soak_player')
    qos = QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE)
    pubs = {t: node.create_publisher(_message_class(mt), t, qos) for t, mt in types.items()}
    listener = _Listener(node)
    spin = threading.Thread(target=rclpy.spin, args=(node,), daemon=True)
    spin.start()
    samples: list[Sample] = []
    stop = threading.Event()
    try:
        t0 = time.perf_counter()
        while listener.diag.get('gallery') != 'ok':
            time.sleep(0.5)
            if any(p.poll() is not None for p in procs):
                raise RuntimeError(f"a node exited early; see {out}/gallery_node.log and localizer_node.log")
            if time.perf_counter() - t0 > startup_timeout_s:
                raise RuntimeError("the localizer never reported a ready gallery")
        start = time.perf_counter()

        def sampler():
            while not stop.wait(max(0.0, sample_s - (time.perf_counter() - start) % sample_s)):
                try:
                    s = _sample(localizer_pid, listener, time.perf_counter() - start)
                except (FileNotFoundError, ProcessLookupError):   # the node died: _play says so
                    return
                samples.append(s)
                if progress:
                    print(f"  t={s.t_s:6.0f} s  rss {s.rss_mib:7.1f} MiB  anon {s.anon_mib:7.1f}  fds {s.fds}  "
                          f"threads {s.threads}  answers {s.answers}  p50 {s.latency_p50_ms:6.0f} ms  "
                          f"dropped {s.counters.get('dropped_frames', '?')}", file=sys.stderr, flush=True)

        samples.append(_sample(localizer_pid, listener, 0.0))
        sampler_thread = threading.Thread(target=sampler, daemon=True)
        sampler_thread.start()
        _play(frames, pubs, listener, procs, start, minutes * 60.0, rate, answer_timeout_s)
        stop.set()
        sampler_thread.join()
        _wait_for_counters(listener, sum(s.answers for s in samples), timeout_s=max(5.0, 2 * sample_s))
        close_last_window(samples, _sample(localizer_pid, listener, time.perf_counter() - start))
    finally:
        stop.set()
        stop_nodes(procs)
        node.destroy_node()
        rclpy.shutdown()
    write_csv(samples, out / 'soak.csv')
    return samples


def _play(frames, pubs, listener, procs, start: float, duration_s: float, rate: str, answer_timeout_s: float):
    period_ns = frames[-1].stamp_ns - frames[0].stamp_ns + 1_000_000_000
    interval = None if rate == 'max' else 1.0 / float(rate)
    loop = 0
    next_t = time.perf_counter()
    while time.perf_counter() - start < duration_s:
        for f in frames:
            if time.perf_counter() - start >= duration_s:
                return
            if any(p.poll() is not None for p in procs):
                raise RuntimeError("a node exited during the soak; see its log")
            stamp = f.stamp_ns + loop * period_ns
            if interval is not None:
                time.sleep(max(0.0, next_t - time.perf_counter()))
                next_t += interval
            with listener.cond:
                listener.sent[stamp] = time.perf_counter()
            for topic, msg in f.msgs:
                _set_stamp(msg, stamp)
                pubs[topic].publish(msg)
            if interval is None:
                with listener.cond:
                    # an unanswered frame is not waited for again; a late answer still counts
                    listener.cond.wait_for(lambda: stamp in listener.answered, timeout=answer_timeout_s)
                    listener.answered.clear()
        loop += 1


def _wait_for_counters(listener: _Listener, counted: int, timeout_s: float) -> None:
    """/diagnostics trails the answers by up to its period: the end record waits for it to count
    every answer the player saw, so its counters and its windows describe the same frames."""
    def caught_up():
        return int(listener.diag.get('frames_processed', -1)) >= counted + len(listener.window_ms)
    with listener.cond:
        listener.cond.wait_for(caught_up, timeout=timeout_s)


def _sample(pid: int, listener: _Listener, t: float) -> Sample:
    probe = process_probe(pid)
    w = listener.take_window()
    counters = {k: int(listener.diag[k]) for k in COUNTERS if k in listener.diag}
    return Sample(t_s=round(t, 1), answers=len(w),
                  latency_p50_ms=float(np.percentile(w, 50)) if w else math.nan,
                  latency_p95_ms=float(np.percentile(w, 95)) if w else math.nan,
                  counters=counters, **probe)


# --------------------------------------------------------------------------------------------
# command


def configure(p):
    p.add_argument('bag', nargs='?', default=None, help='bag to loop (default: the demo sample bag)')
    p.add_argument('--map', help='reference scene (default: the demo town, generated if missing)')
    p.add_argument('--mode', default='aerial')
    p.add_argument('--preset', default='fast')
    p.add_argument('--set', action='append', default=[], metavar='KEY=VALUE')
    p.add_argument('--minutes', type=float, default=30.0)
    p.add_argument('--rate', default='max', help="'max' (closed loop) or a fixed rate in Hz")
    p.add_argument('--sample-s', type=float, default=10.0, help='seconds between samples')
    p.add_argument('--warmup-min', type=float, default=5.0, help='warm-up before the reference RSS')
    p.add_argument('--rss-tolerance', type=float, default=0.05)
    p.add_argument('--latency-tolerance', type=float, default=0.25)
    p.add_argument('--node-env', action='append', default=[], metavar='KEY=VALUE',
                   help='extra environment of the localizer process (e.g. MALLOC_ARENA_MAX=2, LD_PRELOAD=...)')
    p.add_argument('--answer-timeout-s', type=float, default=60.0,
                   help='closed loop: send the next frame after this long without an answer')
    p.add_argument('--in-process', action='store_true', help='the same loop in this process, no nodes')
    p.add_argument('--out', default='runs/soak')


def run(args) -> int:
    from anyvisloc_ros.tools.bench.benchkit import load_average, machine_info
    from anyvisloc_ros.tools.common.runner import config_from_args
    from anyvisloc_ros.tools.demo import scene as demo
    from anyvisloc_ros.tools.evaluation.dds_eval import map_from_bag

    if args.rate != 'max':
        try:
            if float(args.rate) <= 0:
                raise ValueError
        except ValueError:
            print(f"anyvisloc bench soak: --rate must be 'max' or a positive rate in Hz, got {args.rate!r}",
                  file=sys.stderr)
            return 2
    if args.bag is None:
        scene = demo.ensure_scene(Path('demo')) if args.map is None else None
        bag, overrides = demo.DEMO_BAG, demo.DEMO_OVERRIDES + list(args.set)
    else:
        bag, overrides, scene = Path(args.bag), list(args.set), None
    map_path = args.map or (str(scene) if scene else map_from_bag(bag))
    if not map_path:
        print(f"anyvisloc bench soak: {bag} names no reference scene; pass --map", file=sys.stderr)
        return 2
    bad = [kv for kv in args.node_env if '=' not in kv[1:]]
    if bad:
        print(f"anyvisloc bench soak: --node-env takes KEY=VALUE, got {bad[0]!r}", file=sys.stderr)
        return 2
    node_env = dict(kv.split('=', 1) for kv in args.node_env)
    cfg = config_from_args(args.preset, None, overrides)
    out = Path(args.out)
    info = machine_info(cfg.models.threads)
    if args.in_process:
        samples = soak_in_process(bag, cfg, out, map_path=map_path, mode=args.mode, minutes=args.minutes,
                                  sample_s=args.sample_s)
    else:
        samples = soak(bag, cfg, out, map_path=map_path, mode=args.mode, minutes=args.minutes, rate=args.rate,
                       sample_s=args.sample_s, node_env=node_env, answer_timeout_s=args.answer_timeout_s)
    info['load_average_end'] = load_average()
    v = verdict(samples, args.warmup_min * 60.0, args.rss_tolerance, args.latency_tolerance,
                closed_loop=args.rate == 'max' and not args.in_process)
    summary = {'machine': info, 'bag': str(bag), 'map': str(map_path), 'preset': args.preset,
               'overrides': overrides, 'minutes': args.minutes, 'rate': args.rate, 'node_env': node_env,
               'path': 'in-process' if args.in_process else 'real nodes over DDS', 'verdict': v}
    (out / 'soak.json').write_text(json.dumps(summary, indent=2))
    title = (f"soak {args.minutes:g} min, {summary['path']}, rate {args.rate}, preset {args.preset}"
             + (f", {' '.join(args.node_env)}" if args.node_env else ''))
    plot(samples, out / 'soak.png', title, args.warmup_min * 60.0)
    print(json.dumps(v, indent=2))
    print(f"soak: {'PASS' if v['pass'] else 'FAIL'}; RSS {v['rss_at_warmup_mib']:.0f} MiB at the warm-up -> "
          f"{v['rss_end_mib']:.0f} MiB ({v['rss_growth_after_warmup'] * 100:+.1f} %), "
          f"peak {v['rss_peak_mib']:.0f} MiB; "
          f"latency p50 {v['latency_p50_first_third_ms']:.0f} -> {v['latency_p50_last_third_ms']:.0f} ms; "
          f"report: {out}")
    return 0 if v['pass'] else 1

