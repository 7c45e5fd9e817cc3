"""The camera simulator: the view from the vehicle's true pose, in simulated time.

The truth is the simulator's own state on the ground station's link (ArduPilot's SIM_STATE, PX4
SIH's HIL_STATE_QUATERNION), never the estimate, and never reaches the localizer: the localizer
sees only the rendered image, its CameraInfo, and the autopilot's attitude and baro through the
bridge.  The simulator's clock (``time_boot_ms`` of its messages) becomes ``/clock``, so every
node runs on ``use_sim_time`` and a slowed simulation (``--speedup``) is slowed for all.

Frames are rendered at the camera rate in simulated time from the newest truth, stamped with that
truth's time.  A frame may be blanked (a grey image: the camera over water, or covered), which a
fault schedule asks for.
"""
from __future__ import annotations

import bisect
import math
import threading
import time
from dataclasses import dataclass

import numpy as np

from anyvisloc_ros import interfaces as itf
from anyvisloc_ros.core.camera import Camera, Pose
from anyvisloc_ros.fc import attitude_to_enu_flu

__all__ = ['CameraSim', 'SIM_EPOCH_S', 'TRUTH_TOLERANCE_S', 'TruthLog', 'TruthSample', 'nearest_truth']

#: Simulated time 0 (the autopilot's boot) on the nodes' clock: 2023-11-14T22:13:20Z, so that
#: stamps, GPS weeks and bag times look like a real flight's.
SIM_EPOCH_S = 1_700_000_000.0
#: Farthest a truth sample may be from the time it stands for (the truth streams at 25 Hz).
TRUTH_TOLERANCE_S = 0.25


@dataclass(frozen=True)
class TruthSample:
    t: float                 # simulated seconds since the autopilot's boot
    lat: float
    lon: float
    alt_msl: float
    roll: float              # rad, NED/FRD as MAVLink
    pitch: float
    yaw: float


class TruthLog:
    """The truth as it arrives, with the simulated time of the newest time-stamped message."""

    def __init__(self, maxlen: int = 200_000):
        self.lock = threading.Lock()
        self.samples: list[TruthSample] = []
        self._ts: list[float] = []
        self.maxlen = int(maxlen)
        self.sim_t: float | None = None
        self.on_time = None                 # called with each newer simulated time (the /clock)

    def on_message(self, m):
        kind = m.get_type()
        if kind in ('ATTITUDE', 'SYSTEM_TIME', 'GLOBAL_POSITION_INT'):
            t = m.time_boot_ms / 1000.0
            with self.lock:
                newer = self.sim_t is None or t > self.sim_t
                if newer:
                    self.sim_t = t
            if newer and self.on_time is not None:
                self.on_time(t)
        elif kind == 'SIM_STATE' and self.sim_t is not None:
            self._add(TruthSample(self.sim_t, m.lat_int / 1e7, m.lon_int / 1e7, float(m.alt), float(m.roll),
                                  float(m.pitch), float(m.yaw)))
        elif kind == 'HIL_STATE_QUATERNION' and self.sim_t is not None:
            from scipy.spatial.transform import Rotation
            w, x, y, z = m.attitude_quaternion
            yaw, pitch, roll = Rotation.from_quat([x, y, z, w]).as_euler('ZYX')
            self._add(TruthSample(self.sim_t, m.lat / 1e7, m.lon / 1e7, m.alt / 1000.0, roll, pitch, yaw))

    def _add(self, s: TruthSample):
        with self.lock:
            if self.samples and s.t <= self.samples[-1].t:
                self.samples[-1] = s
            else:
                self.samples.append(s)
                self._ts.append(s.t)
            if len(self.samples) > self.maxlen:
                del self.samples[: len(self.samples) - self.maxlen]
                del self._ts[: len(self._ts) - self.maxlen]

    def latest(self) -> TruthSample | None:
        with self.lock:
            return self.samples[-1] if self.samples else None

    def at(self, t: float) -> TruthSample | None:
        """The sample nearest ``t`` (within :data:`TRUTH_TOLERANCE_S`), else None."""
        with self.lock:
            return nearest_truth(self.samples, self._ts, t)


def nearest_truth(samples: list[TruthSample], ts, t: float) -> TruthSample | None:
    """The sample of ``samples`` (times ``ts``, increasing) nearest ``t``, if within
    :data:`TRUTH_TOLERANCE_S`."""
    i = bisect.bisect_left(ts, t)
    near = [samples[j] for j in (i - 1, i) if 0 <= j < len(samples) and abs(samples[j].t - t) <= TRUTH_TOLERANCE_S]
    return min(near, key=lambda s: abs(s.t - t)) if near else None


class CameraSim:
    """Renders and publishes; ``node`` is an rclpy node of the fly process."""

    def __init__(self, node, refmap, anchor, camera: Camera, mount: np.ndarray, truth: TruthLog, rate_hz: float,
                 blank=lambda t: False):
        from rosgraph_msgs.msg import Clock
        from rclpy.qos import qos_profile_sensor_data
        from sensor_msgs.msg import CameraInfo, CompressedImage
        self.node, self.refmap, self.anchor, self.camera, self.mount = node, refmap, anchor, camera, mount
        self.truth, self.period, self.blank = truth, 1.0 / float(rate_hz), blank
        self._Clock, self._CameraInfo, self._CompressedImage = Clock, CameraInfo, CompressedImage
        self.pub_clock = node.create_publisher(Clock, '/clock', 10)
        self.pub_img = node.create_publisher(CompressedImage, itf.TOPIC_IMAGE_COMPRESSED, qos_profile_sensor_data)
        self.pub_info = node.create_publisher(CameraInfo, itf.TOPIC_CAMERA_INFO, qos_profile_sensor_data)
        self.frames: list[tuple[float, bool]] = []          # (sim t, blanked)
        self.render_s: list[float] = []
        self.errors: list[tuple[float, str]] = []            # (sim t, why no view was rendered)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name='camera-sim', daemon=True)
        # /clock from the link's thread at every newer simulated time, not between renders: the
        # bridge stamps the autopilot's attitude with this clock, 20 times a simulated second.
        truth.on_time = self.publish_clock

    def start(self):
        self._thread.start()

    def stop(self):
        self.truth.on_time = None           # the link's thread outlives this node
        self._stop.set()
        self._thread.join(5)

    def publish_clock(self, t: float):
        self.pub_clock.publish(self._Clock(clock=_stamp(t)))

    def pose_of(self, s: TruthSample) -> Pose:
        xy = self.anchor.wgs84_to_map(np.array([s.lat, s.lon, 0.0]))[:2]
        C = np.array([xy[0], xy[1], s.alt_msl - self.anchor.height_offset])
        conv = float(self.anchor.grid_convergence_deg(C[:2]))
        R = itf.true_to_grid(conv) @ attitude_to_enu_flu(s.roll, s.pitch, s.yaw) @ self.mount
        return Pose(R=R, C=C)

    def _run(self):
        from std_msgs.msg import Header

        from anyvisloc_ros import codec
        from anyvisloc_ros.data.synthetic.render import render_view
        info_fields = codec.camera_info_fields(self.camera)
        next_t = None
        while not self._stop.is_set():
            s = self.truth.latest()
            if s is None or (next_t is not None and s.t < next_t):
                time.sleep(0.002)
                continue
            next_t = s.t + self.period if next_t is None else max(next_t + self.period, s.t)
            blanked = bool(self.blank(s.t))
            t0 = time.perf_counter()
            img = None
            if not blanked:
                try:
                    img = render_view(self.refmap, self.camera, self.pose_of(s)).image
                except ValueError as e:
                    # On the ground the camera is at or under the surface: no view, a grey frame;
                    # the simulator never stops for it.
                    self.errors.append((s.t, str(e)))
            if img is None:
                img = np.full((self.camera.height, self.camera.width, 3), 128, np.uint8)
            self.render_s.append(time.perf_counter() - t0)
            header = Header(stamp=_stamp(s.t), frame_id=itf.FRAME_CAMERA)
            info = codec.fill(self._CameraInfo(), info_fields)
            frame = codec.fill(self._CompressedImage(), codec.compressed_image_fields(img, 90))
            info.header = frame.header = header
            self.pub_info.publish(info)
            self.pub_img.publish(frame)
            self.frames.append((s.t, blanked))


def _stamp(sim_t: float):
    from builtin_interfaces.msg import Time
    t = SIM_EPOCH_S + float(sim_t)
    sec = int(math.floor(t))
    return Time(sec=sec, nanosec=int(round((t - sec) * 1e9)) % 1_000_000_000)
