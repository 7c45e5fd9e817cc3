"""The localizer node's logic without ROS: frame admission, prior assembly, statistics and the
diagnostics model (docs/design.md, ROS interface).

Callbacks only store: images go with their arrival time into a one-slot mailbox
(:class:`~anyvisloc_ros.session.sync.LatestSlot`), attitude and altitude into bounded stamp
buffers, CameraInfo and odometry into one slot each.  The worker calls :meth:`process` on the
newest image; it returns an :class:`Outcome` that the node publishes.  Every decision (drop, NO_FIX
with which reason, FIX) is made here, so it is unit-tested without DDS (``test/test_session.py``).
One frame's path from admission to outcome is one responsibility, so the module stays whole at
about 400 lines; what is not on that path lives beside it (``outcome``, ``tracking``, ``gallery``).
"""
from __future__ import annotations

import logging
import math
import threading
import time
from collections import Counter, deque
from dataclasses import dataclass, field

import numpy as np

from anyvisloc_ros import codec
from anyvisloc_ros.config import TrackingConfig
from anyvisloc_ros.core.localizer import Frame, Prior, Reason
from anyvisloc_ros.interfaces import AltitudeRef, default_mount, true_to_grid
from anyvisloc_ros.session.diagnostics import Guard, Level, RateWindow, Status, counts_text
from anyvisloc_ros.session.gallery import GalleryAcceptance
from anyvisloc_ros.session.outcome import DROPPED, FIX, NO_FIX, Outcome
from anyvisloc_ros.session.sync import AttitudeBuffer, LatestSlot, ScalarBuffer
from anyvisloc_ros.session.throttle import ThrottledLog
from anyvisloc_ros.session.tracking import FrameTracking

log = logging.getLogger(__name__)

#: Localizer reasons that mean a bad input (not a hard scene).
BAD_INPUT_REASONS = (Reason.BAD_IMAGE, Reason.BAD_PRIOR)
#: The NO_FIX reason of a frame that arrives before any gallery was accepted.
NO_GALLERY = 'no_gallery'

#: Longest wall-clock wait for the attitude and altitude of an image that overtook them.
INPUT_WAIT_S = 0.25


@dataclass(frozen=True)
class SessionSettings:
    altitude_ref: AltitudeRef = AltitudeRef.DATUM
    sync_tolerance_s: float = 0.05
    buffer_length: int = 400
    max_latency_s: float = 2.0
    position_prior_max_age_s: float = 1.0
    map_frame: str = 'map'
    convergence_deg: float = 0.0                 # true north -> grid north (GeoAnchor.grid_convergence_deg)
    mount: np.ndarray = field(default_factory=default_mount)
    warn_hold_s: float = 3.0                     # inputs stay WARN this long after a bad one
    frame_timeout_s: float = 3.0                 # no image for this long: inputs STALE
    log_throttle_s: float = 2.0
    camera_info_topic: str = '/camera/camera_info'
    tracking: TrackingConfig = field(default_factory=TrackingConfig)
    # The heading 1-sigma of each frame's prior: the Imu's declared one, never below the floor,
    # since an ordinary magnetometer claims far less than its real 5-30 deg error (docs/design.md,
    # Attitude priors in flight).  Off: the localizer's own heading_sigma_deg, as for dataset samples.
    heading_from_imu: bool = True
    imu_heading_sigma_floor_deg: float = 15.0


@dataclass
class Stats:
    processed: int = 0
    fixes: int = 0
    no_fixes: int = 0
    stale: int = 0
    out_of_order: int = 0
    bad_inputs: Counter = field(default_factory=Counter)
    no_fix_reasons: Counter = field(default_factory=Counter)
    last_failure: str = ''
    last_inliers: int = 0
    last_sigma_xy: float = float('nan')
    no_fix_streak: int = 0
    last_bad_time: float = -1e18
    latencies_ms: deque = field(default_factory=lambda: deque(maxlen=200))
    done: RateWindow = field(default_factory=RateWindow)
    received: RateWindow = field(default_factory=RateWindow)
    last_timings_ms: dict = field(default_factory=dict)


class LocalizerSession:
    """Frame admission, gallery acceptance, prior assembly and statistics of one localizer.

    ``localizer_factory(gallery)`` makes the core localizer for an accepted gallery; ``descriptor``
    is the node's global descriptor (checked against the gallery's)."""

    def __init__(self, settings: SessionSettings, descriptor, localizer_factory, *, use_cached_features=True,
                 gallery_context: str = '', logger=log, clock=time.monotonic):
        self.s = settings
        self._log = logger
        self._clock = clock
        self._throttled = ThrottledLog(logger, settings.log_throttle_s, clock)
        self.stats = Stats()
        self._lock = threading.Lock()
        self.slot: LatestSlot = LatestSlot()
        self.attitudes = AttitudeBuffer(maxlen=int(settings.buffer_length))
        self.altitudes = ScalarBuffer(maxlen=int(settings.buffer_length))
        # The Imu's declared heading 1-sigma (deg, NaN = declares none), on the attitudes' stamps.
        self.heading_sigmas = ScalarBuffer(maxlen=int(settings.buffer_length))
        self.camera = None
        self.camera_error: str | None = None
        self.odometry: codec.PositionPrior | None = None
        self.localizer = None
        self._last_image_t: float | None = None
        self.tracking = FrameTracking(settings.tracking) if settings.tracking.enabled else None
        self.gallery = GalleryAcceptance(descriptor, localizer_factory, use_cached_features, gallery_context,
                                         logger, clock=clock)
        #: Faults the node watches (docs/design.md, Faults): each has a status, and while one is
        #: blocked() every frame is its NO_FIX.
        self.guards: list[Guard] = []
        self._new_timeline = False
        self._said_stalled = False

    # -- logging / counting ---------------------------------------------------------------------
    def warn(self, key: str, text: str):
        self._throttled.warning(key, text)

    def bad_input(self, reason: str, text: str):
        with self._lock:
            self.stats.bad_inputs[reason] += 1
            self.stats.last_bad_time = self._clock()
            self.stats.last_failure = reason
        self.warn(reason, text)

    # -- stores (callbacks) ---------------------------------------------------------------------
    def on_image(self, msg):
        now = self._clock()
        with self._lock:
            self.stats.received.add(now)
        self.slot.put((msg, now))

    def on_camera_info(self, msg):
        try:
            self.camera, self.camera_error = codec.camera_from_info(msg), None
        except codec.InputError as e:
            self.camera, self.camera_error = None, str(e)
            self.bad_input(e.reason, str(e))

    def on_imu(self, msg):
        try:
            R = codec.imu_rotation(msg)
        except codec.InputError as e:
            return self.bad_input(e.reason, str(e))
        if self._push(self.attitudes, msg, R, 'imu', 'Imu'):
            sigma = codec.imu_heading_sigma_deg(msg)
            self.heading_sigmas.push(codec.stamp_to_sec(msg.header.stamp), math.nan if sigma is None else sigma)

    def on_altitude(self, msg):
        try:
            z, ref = codec.altitude_value(msg)
        except codec.InputError as e:
            return self.bad_input(e.reason, str(e))
        if ref is not self.s.altitude_ref:
            return self.bad_input('bad_altitude', f"altitude message is {ref.value}, the node expects "
                                                  f"altitude_type {self.s.altitude_ref.value!r}")
        self._push(self.altitudes, msg, z, 'altitude', 'altitude')

    def _push(self, buffer, msg, value, key: str, what: str) -> bool:
        r = buffer.push(codec.stamp_to_sec(msg.header.stamp), value)
        if not r.accepted:
            self.bad_input(f'{key}_out_of_order', f"{what} {r.reason}")
        return r.accepted

    def on_odometry(self, msg):
        try:
            odom = codec.odometry_position(msg)
        except codec.InputError as e:
            return self.warn(e.reason, f"{e}: not used as a position prior")
        if odom.frame_id != self.s.map_frame:
            return self.warn('odometry_frame', f"odometry is in frame {odom.frame_id!r}, not "
                                               f"{self.s.map_frame!r}: not used as a position prior")
        self.odometry = odom

    def reset_timeline(self):
        """The node's clock jumped back: forget what was stamped on the old timeline.  Callable from
        any thread; the image-side state is reset by the worker before its next frame."""
        self.attitudes.clear()
        self.altitudes.clear()
        self.heading_sigmas.clear()
        self.odometry = None
        self.gallery.restart_liveness()
        with self._lock:
            self.stats.received, self.stats.done = RateWindow(), RateWindow()
            self.stats.last_bad_time = -1e18
            self._new_timeline = True

    # -- the worker ------------------------------------------------------------------------------
    def update_gallery(self):
        made = self.gallery.update()
        if made is False:
            self.localizer = None
        elif made is not None:
            self.localizer = made

    def _no_fix(self, stamp, reason: str, detail: str, bad: bool, image=None, result=None) -> Outcome:
        now = self._clock()
        with self._lock:
            s = self.stats
            s.processed += 1
            s.no_fixes += 1
            s.no_fix_streak += 1
            s.no_fix_reasons[reason] += 1
            s.last_failure = reason
            s.done.add(now)
            if result is not None:
                s.last_inliers = result.n_inliers
            if bad:
                s.bad_inputs[reason] += 1
                s.last_bad_time = now
        self.warn(reason, detail)
        return Outcome(NO_FIX, stamp, reason, detail, result, image)

    def _dropped(self, stamp, key: str, text: str, counter: str) -> Outcome:
        with self._lock:
            setattr(self.stats, counter, getattr(self.stats, counter) + 1)
        if counter == 'out_of_order':
            self.bad_input(key, text)
        else:
            self.warn(key, text)
        return Outcome(DROPPED, stamp, key, text)

    def process(self, msg, arrival: float) -> Outcome:
        """Admit, pair and localize one image (``arrival`` on this session's clock)."""
        stamp = msg.header.stamp
        t = codec.stamp_to_sec(stamp)
        with self._lock:
            new_timeline, self._new_timeline = self._new_timeline, False
        if new_timeline:
            self._last_image_t = None
            if self.localizer is not None:
                self.localizer.reset()
            if self.tracking is not None:
                self.tracking.reset()
        waited = self._clock() - arrival
        if waited > self.s.max_latency_s:
            return self._dropped(stamp, 'stale_frame', f"frame waited {waited:.2f} s > max_latency_s; dropped",
                                 'stale')
        if self._last_image_t is not None and t <= self._last_image_t:
            if self._last_image_t - t > 1.0:
                self._log.info(f"image clock jumped back {self._last_image_t - t:.1f} s: forgetting the last fix")
                if self.localizer is not None:
                    self.localizer.reset()
                if self.tracking is not None:
                    self.tracking.reset()
            else:
                # An older frame after a newer one would move an EKF back in time: drop it.
                return self._dropped(stamp, 'image_out_of_order', f"image stamp {t:.6f} is not after the last "
                                                                  f"{self._last_image_t:.6f}; dropped", 'out_of_order')
        self._last_image_t = t
        for guard in self.guards:
            blocked = guard.blocked()
            if blocked is not None:
                return self._no_fix(stamp, *blocked, bad=False)
        localizer = self.localizer
        if localizer is None:
            return self._no_fix(stamp, NO_GALLERY, f"no usable gallery: {self.gallery.state} "
                                                   f"({self.gallery.detail})", bad=False)
        try:
            image = codec.decode_image(msg)
        except codec.InputError as e:
            return self._no_fix(stamp, e.reason, str(e), bad=True)
        camera = self.camera
        if camera is None:
            why = self.camera_error or f"no CameraInfo received on {self.s.camera_info_topic} yet"
            return self._no_fix(stamp, 'no_camera_info', why, bad=True, image=image)
        self._await_inputs(t)
        prior = self.prior_at(t)
        if isinstance(prior, tuple):
            return self._no_fix(stamp, *prior, bad=True, image=image)
        tracking = self.tracking
        used = prior if tracking is None else tracking.prior(prior, t)
        res = localizer.localize(Frame(image=image, camera=camera, stamp=t), used)
        if tracking is not None:
            tracking.record(t, prior, res)
        if not res.ok:
            reason = res.reason.value if res.reason else 'no_fix'
            return self._no_fix(stamp, reason, res.detail, bad=res.reason in BAD_INPUT_REASONS, image=image,
                                result=res)
        now = self._clock()
        with self._lock:
            s = self.stats
            s.processed += 1
            s.fixes += 1
            s.no_fix_streak = 0
            s.last_inliers = res.n_inliers
            s.last_sigma_xy = res.sigma_xy
            s.latencies_ms.append((now - arrival) * 1e3)
            s.done.add(now)
            s.last_timings_ms = dict(res.timings_ms)
        return Outcome(FIX, stamp, result=res, image=image)

    def _await_inputs(self, t: float):
        # The camera and the IMU publish independently, so an image can overtake its Imu or
        # altitude sample on the way here (seen over DDS on a loaded machine). Wait, bounded by
        # INPUT_WAIT_S of wall time, until both buffers hold a sample at or after the image stamp.
        deadline = time.monotonic() + INPUT_WAIT_S
        while time.monotonic() < deadline:
            a, b = self.attitudes.latest_stamp, self.altitudes.latest_stamp
            if a is not None and b is not None and a >= t and b >= t:
                return
            time.sleep(0.005)

    def prior_at(self, t: float) -> Prior | tuple[str, str]:
        """The prior at image stamp ``t``, or ``(reason, detail)`` when attitude or altitude is missing."""
        tol = self.s.sync_tolerance_s
        R_imu = self.attitudes.at(t, tol)
        if R_imu is None:
            return 'no_attitude', (f"no Imu within {tol} s of the image stamp {t:.3f} "
                                   f"(newest {self.attitudes.latest_stamp})")
        alt = self.altitudes.at(t, tol)
        if alt is None:
            return 'no_altitude', (f"no altitude within {tol} s of the image stamp {t:.3f} "
                                   f"(newest {self.altitudes.latest_stamp})")
        odom = self.odometry
        use = odom is not None and abs(odom.stamp - t) <= self.s.position_prior_max_age_s
        return Prior(attitude=true_to_grid(self.s.convergence_deg) @ R_imu, altitude=alt,
                     altitude_ref=self.s.altitude_ref.value, mount=self.s.mount,
                     position=odom.xy if use else None, position_cov=odom.cov if use else None,
                     heading_sigma_deg=self.heading_sigma_at(t))

    def heading_sigma_at(self, t: float) -> float | None:
        """The prior's heading 1-sigma at ``t``: the Imu's declared one floored by
        ``imu_heading_sigma_floor_deg``; None (the localizer's own) when ``heading_from_imu`` is off,
        or when the Imu declares none and there is no floor."""
        if not self.s.heading_from_imu:
            return None
        declared = self.heading_sigmas.at(t, self.s.sync_tolerance_s)
        floor = float(self.s.imu_heading_sigma_floor_deg)
        if declared is None or not math.isfinite(declared):
            return floor if floor > 0.0 else None
        return max(float(declared), floor)

    # -- diagnostics ------------------------------------------------------------------------------
    def diagnostics(self, node: str, hardware_id: str = '') -> list[Status]:
        """One status per concern: inputs and rate, gallery, fix quality (and tracking, when on),
        then each guard's."""
        out = [self.inputs_status(f"{node}: inputs", hardware_id),
               self.gallery.status(f"{node}: gallery", hardware_id),
               self.fix_status(f"{node}: fix quality", hardware_id)]
        if self.tracking is not None:
            out.append(self.tracking.status(f"{node}: tracking", hardware_id))
        return out + [g.status(f"{node}: {g.concern}", hardware_id) for g in self.guards]

    def inputs_status(self, name: str, hardware_id: str = '') -> Status:
        now = self._clock()
        with self._lock:
            s = self.stats
            last = s.received.last
            values = {
                'rate_in_hz': f"{s.received.rate(now):.2f}",
                'frames_received': str(self.slot.put_count),
                'dropped_frames': str(self.slot.dropped + s.stale), 'stale_frames': str(s.stale),
                'out_of_order_frames': str(s.out_of_order),
                'last_image_age_s': 'n/a' if last is None else f"{now - last:.1f}",
                'camera_info': 'ok' if self.camera is not None else (self.camera_error or 'none received'),
                'bad_inputs': str(sum(s.bad_inputs.values())), 'bad_inputs_by_reason': counts_text(s.bad_inputs),
            }
            recent_bad = now - s.last_bad_time <= self.s.warn_hold_s
            failure = s.last_failure
        if last is None:
            level, msg = Level.STALE, 'no image received yet'
        elif now - last > self.s.frame_timeout_s:
            level, msg = Level.STALE, f"no image for {now - last:.1f} s"
        elif recent_bad:
            level, msg = Level.WARN, f"bad input: {failure}"
        else:
            level, msg = Level.OK, f"{values['rate_in_hz']} Hz"
        self._note_stall(last is not None and level is Level.STALE, msg)
        return Status(name, level, msg, hardware_id, values)

    def _note_stall(self, stalled: bool, msg: str):
        # Logged once when the camera stalls and once when it is back (docs/design.md, Faults).
        if stalled != self._said_stalled:
            self._said_stalled = stalled
            if stalled:
                self._log.warning(f"camera stalled: {msg}")
            else:
                self._log.info('camera back: images arrive again')

    def fix_status(self, name: str, hardware_id: str = '') -> Status:
        now = self._clock()
        with self._lock:
            s = self.stats
            lat = np.array(s.latencies_ms) if s.latencies_ms else None
            values = {
                'rate_hz': f"{s.done.rate(now):.2f}",
                'latency_ms_p50': 'n/a' if lat is None else f"{np.percentile(lat, 50):.1f}",
                'latency_ms_p95': 'n/a' if lat is None else f"{np.percentile(lat, 95):.1f}",
                'frames_processed': str(s.processed), 'fixes': str(s.fixes), 'no_fixes': str(s.no_fixes),
                'no_fix_by_reason': counts_text(s.no_fix_reasons),
                'last_inliers': str(s.last_inliers), 'last_sigma_xy_m': f"{s.last_sigma_xy:.2f}",
                'last_failure_reason': s.last_failure, 'no_fix_streak': str(s.no_fix_streak),
                'last_timings_ms': ', '.join(f"{k}={v:.0f}" for k, v in s.last_timings_ms.items()),
            }
            streak, fixes = s.no_fix_streak, s.fixes
        if streak > 0:
            level, msg = Level.WARN, f"NO_FIX x{streak}: {values['last_failure_reason']}"
        else:
            level, msg = Level.OK, 'localizing' if fixes else 'ready'
        return Status(name, level, msg, hardware_id, values)
