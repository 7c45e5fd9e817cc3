"""The rig of test_faults.py (not a test module): a town, the gallery node serving it over DDS,
the test player with a /clock publisher, frames to fly over the town, and the steps the fault
cases are written in (start a node, fly until a FIX, expect NO_FIXes, wait for a healthy gallery).
"""
from __future__ import annotations

import contextlib
import json
import math
import os
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from ros_helpers import NodeProc, Player, keep_logs, node_command, ros_context, ros_env
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import NavSatFix, NavSatStatus
from std_msgs.msg import String

from anyvisloc_ros import codec
from anyvisloc_ros import interfaces as itf
from anyvisloc_ros.core.camera import Camera, Pose
from anyvisloc_ros.data.synthetic.town import TownSpec, generate_town
from anyvisloc_ros.nodes import messages
from anyvisloc_ros.nodes.gallery_node import LATCHED_QOS

__all__ = ['CAMERA', 'DESCRIPTOR', 'MODELS', 'FaultPlayer', 'fly', 'gallery_ok', 'no_fixes', 'open_rig',
           'start_gallery', 'start_localizer', 'values']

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


@contextlib.contextmanager
def open_rig(tmp_path_factory):
    """A town, the gallery node serving it, the test player, and frames to fly over it; the nodes
    stop and their logs are kept on exit."""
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
