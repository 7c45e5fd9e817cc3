"""Localizer node: camera + attitude + altitude in, NavSatFix + map-frame pose + diagnostics out.

Threads.  Callbacks run on the executor thread and only store: images go with their arrival
time into a one-slot mailbox (:class:`~anyvisloc_ros.nodes.sync.LatestSlot`), attitude and
altitude into bounded stamp buffers.  One worker thread takes the newest image, pairs it with
the attitude and altitude at its stamp, localizes and publishes.  An image overwritten in the
mailbox before the worker took it is counted as dropped; nothing queues, so under a camera
faster than the localizer the output latency stays bounded by one localization.

Gallery.  The descriptors come from the gallery node's latched topic; this node checks the
manifest against its own map (content hash) and its own global descriptor (model id) and
refuses a gallery that does not match (diagnostics ERROR "gallery mismatch", no output).  When
the manifest names a cache file this node can read and whose key matches, the cached tile
features are used; otherwise tiles are re-extracted on demand.

Outputs (conventions in :mod:`anyvisloc_ros.nodes.conversions`):

* ``~/fix`` sensor_msgs/NavSatFix, stamped with the image stamp.  Published on a FIX; on a NO_FIX
  as status -1 with NaN lat/lon/alt when ``publish_no_fix`` is true, else not at all.  Without a
  geo anchor it is not published (said once in the log).
* ``~/pose`` geometry_msgs/PoseWithCovarianceStamped in ``map``, on a FIX only.
* ``/diagnostics`` diagnostic_msgs/DiagnosticArray every ``diagnostics_period_s``.
* ``~/debug_image`` sensor_msgs/Image with the PnP inliers drawn, when ``debug_image`` is true.
"""
from __future__ import annotations

import sys
import threading
import time
from collections import Counter, deque
from dataclasses import dataclass, field

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import PointStamped, PoseWithCovarianceStamped
from nav_msgs.msg import Odometry
from rclpy.node import Node
from rclpy.qos import qos_profile_sensor_data
from sensor_msgs.msg import CameraInfo, CompressedImage, Image, Imu, NavSatFix, PointCloud2, Range
from std_msgs.msg import String

from anyvisloc_ros import interfaces as itf
from anyvisloc_ros.config import ConfigError
from anyvisloc_ros.core import memory
from anyvisloc_ros.core.gallery import Gallery, GalleryCacheError, GalleryKey
from anyvisloc_ros.core.localizer import Frame, Localizer, Prior, Reason, Result
from anyvisloc_ros.core.pipeline import make_descriptor, make_extractor, make_matcher, make_refine_matcher
from anyvisloc_ros.nodes import conversions as conv
from anyvisloc_ros.nodes.gallery_node import LATCHED_QOS, bridge_core_logging, run
from anyvisloc_ros.nodes.params import MAP_PARAMS, NodeParam, declare_all, open_reference_map, read_all, \
    resolve_path
from anyvisloc_ros.nodes.sync import AttitudeBuffer, LatestSlot, ScalarBuffer

LOCALIZER_PARAMS = MAP_PARAMS + [
    NodeParam('image_transport', 'compressed', "Camera input: CompressedImage (jpeg/png) or raw Image.",
              choices=('compressed', 'raw')),
    NodeParam('image_topic', '', f"Camera topic ('' = {itf.TOPIC_IMAGE_COMPRESSED} for compressed, "
              f"{itf.TOPIC_IMAGE_RAW} for raw)."),
    NodeParam('camera_info_topic', itf.TOPIC_CAMERA_INFO, "sensor_msgs/CameraInfo topic."),
    NodeParam('imu_topic', itf.TOPIC_IMU, "sensor_msgs/Imu topic (orientation in true-north ENU, REP-145)."),
    NodeParam('altitude_topic', itf.TOPIC_ALTITUDE, "Altitude topic: PointStamped (datum) or Range (range)."),
    NodeParam('odometry_topic', itf.TOPIC_ODOMETRY, "nav_msgs/Odometry used as position prior "
              "(use_position_prior)."),
    NodeParam('gallery_topic', itf.TOPIC_GALLERY, "Gallery cloud from the gallery node (latched)."),
    NodeParam('manifest_topic', itf.TOPIC_GALLERY_MANIFEST, "Gallery manifest from the gallery node (latched)."),
    NodeParam('altitude_type', 'datum', "'datum': PointStamped z = height above the map datum; 'range': "
              "sensor_msgs/Range = height above ground.", choices=('datum', 'range')),
    NodeParam('camera_mount_rpy_deg', list(itf.DEFAULT_MOUNT_RPY_DEG), "Rotation base_link (the Imu frame) -> "
              "camera optical frame as ROS roll, pitch, yaw in degrees (default: REP-103 camera_link -> "
              "optical, i.e. the Imu reports the camera head's forward-left-up frame).", length=3),
    NodeParam('sync_tolerance_s', 0.05, "Largest stamp difference between an image and the attitude/altitude "
              "used for it; beyond it the frame is a NO_FIX (no_attitude / no_altitude).", lo=0.0),
    NodeParam('buffer_length', 400, "Attitude and altitude samples kept (ring buffers).", lo=2),
    NodeParam('publish_no_fix', True, "On a NO_FIX publish a NavSatFix with status NO_FIX (-1) and NaN "
              "lat/lon/alt (true) or nothing (false)."),
    NodeParam('pose_frame', 'base_link', "Orientation published in ~/pose: the camera optical frame's "
              "('camera') or the body's ('base_link' = camera * mount^-1).", choices=('camera', 'base_link')),
    NodeParam('map_frame', itf.FRAME_MAP, "frame_id of ~/pose (the ENU map frame)."),
    NodeParam('fix_frame_id', itf.FRAME_CAMERA, "frame_id of ~/fix.  The fix is the camera centre; "
              "robot_localization's navsat_transform looks this frame up in TF to remove the antenna "
              "(here: camera) lever arm, so name the camera frame that TF knows."),
    NodeParam('debug_image', False, "Publish ~/debug_image with the PnP inliers drawn."),
    NodeParam('use_position_prior', False, "Narrow retrieval around the EKF position (odometry_topic, frame "
              "map_frame)."),
    NodeParam('position_prior_max_age_s', 1.0, "Odometry older than this (to the image stamp) is not used.",
              lo=0.0),
    NodeParam('max_latency_s', 2.0, "Frames that waited longer than this before processing are dropped.",
              lo=0.0),
    NodeParam('use_cached_features', True, "Use the tile features of the gallery cache file named in the "
              "manifest when it is readable and its key matches."),
    NodeParam('diagnostics_period_s', 1.0, "Period of /diagnostics.", lo=0.05),
    NodeParam('diagnostics_warn_hold_s', 3.0, "Diagnostics stay WARN this long after a bad input.", lo=0.0),
    NodeParam('log_throttle_s', 2.0, "Each bad-input reason is logged at most once per this period.", lo=0.0),
]

#: Localizer reasons that mean a bad input (not a hard scene).
_BAD_INPUT_REASONS = (Reason.BAD_IMAGE, Reason.BAD_PRIOR)


@dataclass
class _Stats:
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
    last_bad_time: float = -1e9
    latencies_ms: deque = field(default_factory=lambda: deque(maxlen=200))
    done_times: deque = field(default_factory=lambda: deque(maxlen=600))
    last_timings_ms: dict = field(default_factory=dict)


class LocalizerNode(Node):
    def __init__(self):
        super().__init__('localizer')
        declare_all(self, LOCALIZER_PARAMS)
        self.cfg, self.p = read_all(self, LOCALIZER_PARAMS)
        bridge_core_logging(self.get_logger())
        log = self.get_logger()
        self.refmap = open_reference_map(self.p)
        self.mount = itf.rpy_to_R(self.p['camera_mount_rpy_deg'])
        self.anchor = self.refmap.anchor
        self.convergence_deg = 0.0
        if self.anchor is not None:
            xmin, ymin, xmax, ymax = self.refmap.bounds
            self.convergence_deg = float(self.anchor.grid_convergence_deg([(xmin + xmax) / 2, (ymin + ymax) / 2]))
        else:
            log.warning("the map has no geo anchor: publishing only ~/pose (no NavSatFix); set anchor.crs and "
                        "anchor.origin_* to add one.  Imu yaw is taken as grid yaw.")
        try:
            self.descriptor = make_descriptor(self.cfg)
        except Exception as e:  # noqa: BLE001 - missing model files etc.
            raise ConfigError(f"parameter 'gallery.descriptor': cannot load {self.cfg.gallery.descriptor!r}: {e}") \
                from None
        try:
            self.extractor = make_extractor(self.cfg)
            self.matcher = make_matcher(self.cfg)
            self.refine_matcher = make_refine_matcher(self.cfg)
        except Exception as e:  # noqa: BLE001
            raise ConfigError(f"parameter 'localizer.extractor': cannot load {self.cfg.localizer.extractor!r} / "
                              f"{self.cfg.localizer.matcher!r}: {e}") from None

        self.stats = _Stats()
        self._stats_lock = threading.Lock()
        self._log_times: dict[str, float] = {}
        self.slot: LatestSlot = LatestSlot()
        tol_len = int(self.p['buffer_length'])
        self.attitudes = AttitudeBuffer(maxlen=tol_len)
        self.altitudes = ScalarBuffer(maxlen=tol_len)
        self._camera = None
        self._camera_error: str | None = None
        self._odom = None
        self._last_image_t: float | None = None
        self.localizer: Localizer | None = None
        self.gallery_state = 'waiting'
        self.gallery_detail = 'no gallery received yet'
        self._map_hash: str | None = None
        self._gallery_lock = threading.Lock()
        self._manifest_text: str | None = None
        self._cloud: PointCloud2 | None = None
        self._gallery_dirty = False
        self._said_no_anchor = False

        # -- outputs
        self.pub_fix = self.create_publisher(NavSatFix, '~/fix', 10)
        self.pub_pose = self.create_publisher(PoseWithCovarianceStamped, '~/pose', 10)
        self.pub_diag = self.create_publisher(DiagnosticArray, '/diagnostics', 10)
        self.pub_debug = self.create_publisher(Image, '~/debug_image', 2) if self.p['debug_image'] else None

        # -- inputs
        sd = qos_profile_sensor_data
        if self.p['image_transport'] == 'compressed':
            topic = self.p['image_topic'] or itf.TOPIC_IMAGE_COMPRESSED
            self.create_subscription(CompressedImage, topic, self._on_image, sd)
        else:
            topic = self.p['image_topic'] or itf.TOPIC_IMAGE_RAW
            self.create_subscription(Image, topic, self._on_image, sd)
        self.image_topic = topic
        self.create_subscription(CameraInfo, self.p['camera_info_topic'], self._on_camera_info, sd)
        self.create_subscription(Imu, self.p['imu_topic'], self._on_imu, sd)
        if self.p['altitude_type'] == 'datum':
            self.create_subscription(PointStamped, self.p['altitude_topic'], self._on_altitude, sd)
        else:
            self.create_subscription(Range, self.p['altitude_topic'], self._on_altitude, sd)
        if self.p['use_position_prior']:
            self.create_subscription(Odometry, self.p['odometry_topic'], self._on_odometry, sd)
        self.create_subscription(PointCloud2, self.p['gallery_topic'], self._on_cloud, LATCHED_QOS)
        self.create_subscription(String, self.p['manifest_topic'], self._on_manifest, LATCHED_QOS)
        self.create_timer(self.p['diagnostics_period_s'], self._publish_diagnostics)

        self._stop = threading.Event()
        self._worker = threading.Thread(target=self._run_worker, name='localizer-worker', daemon=True)
        self._worker.start()
        log.info(f"localizer ready: {self.p['image_transport']} images on {topic}, extractor "
                 f"{self.cfg.localizer.extractor}/{self.cfg.localizer.matcher}, waiting for the gallery on "
                 f"{self.p['gallery_topic']}")

    def close(self):
        self._stop.set()
        self.slot.close()
        self._worker.join(timeout=5.0)

    # -- logging / counting -------------------------------------------------------------------
    def _warn_throttled(self, reason: str, text: str):
        now = time.monotonic()
        if now - self._log_times.get(reason, -1e9) >= self.p['log_throttle_s']:
            self._log_times[reason] = now
            self.get_logger().warning(f"{reason}: {text}")

    def _bad_input(self, reason: str, text: str):
        with self._stats_lock:
            self.stats.bad_inputs[reason] += 1
            self.stats.last_bad_time = time.monotonic()
            self.stats.last_failure = reason
        self._warn_throttled(reason, text)

    # -- callbacks: store only -----------------------------------------------------------------
    def _on_image(self, msg):
        self.slot.put((msg, time.monotonic()))

    def _on_camera_info(self, msg: CameraInfo):
        try:
            self._camera = conv.camera_from_info(msg)
            self._camera_error = None
        except conv.InputError as e:
            self._camera, self._camera_error = None, str(e)
            self._bad_input(e.reason, str(e))

    def _on_imu(self, msg: Imu):
        try:
            R = conv.imu_rotation(msg)
        except conv.InputError as e:
            self._bad_input(e.reason, str(e))
            return
        self._push(self.attitudes, msg, R, 'imu', 'Imu')

    def _on_altitude(self, msg):
        try:
            z = conv.altitude_from_point(msg) if self.p['altitude_type'] == 'datum' else conv.altitude_from_range(msg)
        except conv.InputError as e:
            self._bad_input(e.reason, str(e))
            return
        self._push(self.altitudes, msg, z, 'altitude', 'altitude')

    def _push(self, buffer, msg, value, key: str, what: str):
        r = buffer.push(conv.stamp_to_sec(msg.header.stamp), value)
        if not r.accepted:
            self._bad_input(f'{key}_out_of_order', f"{what} {r.reason}")

    def _on_odometry(self, msg: Odometry):
        if msg.header.frame_id != self.p['map_frame']:
            self._warn_throttled('odometry_frame', f"odometry is in frame {msg.header.frame_id!r}, not "
                                                   f"{self.p['map_frame']!r}: not used as a position prior")
            return
        p = msg.pose.pose.position
        cov = np.asarray(msg.pose.covariance, dtype=np.float64).reshape(6, 6)[:2, :2]
        xy = np.array([p.x, p.y])
        if not np.all(np.isfinite(xy)):
            return
        self._odom = (conv.stamp_to_sec(msg.header.stamp), xy,
                      cov if np.all(np.isfinite(cov)) and np.any(cov) else None)

    def _on_manifest(self, msg: String):
        with self._gallery_lock:
            self._manifest_text = msg.data
            self._gallery_dirty = True

    def _on_cloud(self, msg: PointCloud2):
        with self._gallery_lock:
            self._cloud = msg
            self._gallery_dirty = True

    # -- worker ------------------------------------------------------------------------------------
    def _run_worker(self):
        try:
            self._map_hash = self.refmap.content_hash()
        except Exception as e:  # noqa: BLE001
            self.gallery_state, self.gallery_detail = 'mismatch', f"cannot hash the map: {e}"
            self.get_logger().error(self.gallery_detail)
        while not self._stop.is_set():
            if self._gallery_dirty:
                self._update_gallery()
            item = self.slot.take(timeout=0.2)
            if item is None:
                continue
            try:
                self._process(*item)
            except Exception as e:  # noqa: BLE001 - one bad frame never stops the node
                self._bad_input('internal_error', f"{type(e).__name__}: {e}")

    def _update_gallery(self):
        with self._gallery_lock:
            text, cloud = self._manifest_text, self._cloud
            if text is None or cloud is None:
                return
            self._gallery_dirty = False
        log = self.get_logger()

        def refuse(detail: str):
            self.localizer = None
            self.gallery_state, self.gallery_detail = 'mismatch', detail
            log.error(f"gallery mismatch: {detail}; refusing it (no fixes until a matching gallery arrives)")

        try:
            m = conv.parse_manifest(text)
        except ValueError as e:
            return refuse(str(e))
        if int(cloud.width) * int(cloud.height) != int(m['tiles']):
            # One of the pair is from an older publication (a rebuild in progress): wait for the other.
            self.gallery_detail = 'cloud and manifest disagree on the tile count; waiting'
            return
        if self._map_hash is None:
            return refuse("this node could not hash its own map")
        # VLAD learns its codebook from the gallery's map: the query side must use the same one.
        if m.get('vlad_centroids') is not None and hasattr(self.descriptor, 'codebook'):
            from anyvisloc_ros.core.retrieval import VladCodebook  # noqa: PLC0415
            self.descriptor.codebook = VladCodebook(np.asarray(m['vlad_centroids'], np.float32))
        bad = conv.manifest_mismatches(m, self._map_hash, self.descriptor.model_id)
        if bad:
            return refuse('; '.join(bad) + f" (map_path {self.p['map_path']!r}, gallery.descriptor "
                                           f"{self.cfg.gallery.descriptor!r})")
        gallery: Gallery | None = None
        source = 'topic (tile features re-extracted on demand)'
        cache = m.get('cache_path') or ''
        if self.p['use_cached_features'] and cache and resolve_path(cache).exists():
            try:
                g = Gallery.load(resolve_path(cache), expected=GalleryKey(**m['key']))
                if g.has_features:
                    gallery, source = g, f"cache file {cache} (with tile features)"
            except (GalleryCacheError, TypeError) as e:
                log.info(f"gallery cache {cache} not used: {e}")
        try:
            if gallery is None:
                gallery = conv.cloud_to_gallery(cloud, m)
            self.localizer = Localizer(self.refmap, gallery, self.descriptor, self.extractor, self.matcher,
                                       self.cfg.localizer, refine_matcher=self.refine_matcher)
        except (ValueError, TypeError, KeyError) as e:
            return refuse(f"cannot rebuild the gallery: {e}")
        self.gallery_state, self.gallery_detail = 'ok', f"{len(gallery)} tiles from {source}"
        log.info(f"gallery ok: {self.gallery_detail}")

    def _no_fix(self, stamp, reason: str, detail: str, bad: bool, image=None, result: Result | None = None):
        with self._stats_lock:
            s = self.stats
            s.processed += 1
            s.no_fixes += 1
            s.no_fix_streak += 1
            s.no_fix_reasons[reason] += 1
            s.last_failure = reason
            s.done_times.append(time.monotonic())
            if bad:
                s.bad_inputs[reason] += 1
                s.last_bad_time = time.monotonic()
        self._warn_throttled(reason, detail)
        if self.anchor is not None and self.p['publish_no_fix']:
            self.pub_fix.publish(conv.no_fix_navsatfix(stamp, self.p['fix_frame_id']))
        if self.pub_debug is not None and image is not None:
            self._publish_debug(image, result, stamp, f"NO_FIX {reason}")

    def _publish_debug(self, image, result, stamp, text=''):
        img = conv.draw_debug(image, result, text)
        self.pub_debug.publish(conv.rgb_to_image_msg(img, conv.make_header(stamp, itf.FRAME_CAMERA)))

    def _process(self, msg, arrival: float):
        stamp = msg.header.stamp
        t = conv.stamp_to_sec(stamp)
        waited = time.monotonic() - arrival
        if waited > self.p['max_latency_s']:
            with self._stats_lock:
                self.stats.stale += 1
            self._warn_throttled('stale_frame', f"frame waited {waited:.2f} s > max_latency_s; dropped")
            return
        if self.localizer is None:
            self._warn_throttled('no_gallery', f"frame skipped: gallery {self.gallery_state} "
                                               f"({self.gallery_detail})")
            return
        if self._last_image_t is not None and t <= self._last_image_t:
            if self._last_image_t - t > 1.0:
                self.get_logger().info(f"image clock jumped back {self._last_image_t - t:.1f} s: forgetting "
                                       "the last fix")
                self.localizer.reset()
            else:
                # An older frame after a newer one would move an EKF back in time: drop it.
                with self._stats_lock:
                    self.stats.out_of_order += 1
                self._bad_input('image_out_of_order', f"image stamp {t:.6f} is not after the last "
                                                      f"{self._last_image_t:.6f}; dropped")
                return
        self._last_image_t = t
        try:
            image = conv.decode_compressed(msg) if isinstance(msg, CompressedImage) else conv.decode_image(msg)
        except conv.InputError as e:
            return self._no_fix(stamp, e.reason, str(e), bad=True)
        camera = self._camera
        if camera is None:
            why = self._camera_error or f"no CameraInfo received on {self.p['camera_info_topic']} yet"
            return self._no_fix(stamp, 'no_camera_info', why, bad=True, image=image)
        tol = self.p['sync_tolerance_s']
        R_imu = self.attitudes.at(t, tol)
        if R_imu is None:
            return self._no_fix(stamp, 'no_attitude', f"no Imu within {tol} s of the image stamp {t:.3f} "
                                f"(newest {self.attitudes.latest_stamp})", bad=True, image=image)
        alt = self.altitudes.at(t, tol)
        if alt is None:
            return self._no_fix(stamp, 'no_altitude', f"no altitude within {tol} s of the image stamp {t:.3f} "
                                f"(newest {self.altitudes.latest_stamp})", bad=True, image=image)
        position = position_cov = None
        if self._odom is not None and abs(self._odom[0] - t) <= self.p['position_prior_max_age_s']:
            position, position_cov = self._odom[1], self._odom[2]
        prior = Prior(attitude=itf.true_to_grid(self.convergence_deg) @ R_imu, altitude=alt,
                      altitude_ref='datum' if self.p['altitude_type'] == 'datum' else 'agl', mount=self.mount,
                      position=position, position_cov=position_cov)
        res = self.localizer.localize(Frame(image=image, camera=camera, stamp=t), prior)
        if not res.ok:
            reason = res.reason.value if res.reason else 'no_fix'
            self._no_fix(stamp, reason, res.detail, bad=res.reason in _BAD_INPUT_REASONS, image=image, result=res)
            with self._stats_lock:
                self.stats.last_inliers = res.n_inliers
            return
        self._publish_fix(res, stamp, image, arrival)

    def _publish_fix(self, res: Result, stamp, image, arrival: float):
        self.pub_pose.publish(conv.result_to_pose(res, stamp, self.p['map_frame'], self.mount, self.p['pose_frame']))
        if self.anchor is not None:
            self.pub_fix.publish(conv.result_to_navsatfix(res, stamp, self.p['fix_frame_id'], self.anchor))
        elif not self._said_no_anchor:
            self._said_no_anchor = True
            self.get_logger().warning("FIX without a geo anchor: published on ~/pose only (no NavSatFix)")
        if self.pub_debug is not None:
            self._publish_debug(image, res, stamp)
        now = time.monotonic()
        with self._stats_lock:
            s = self.stats
            s.processed += 1
            s.fixes += 1
            s.no_fix_streak = 0
            s.last_inliers = res.n_inliers
            s.last_sigma_xy = res.sigma_xy
            s.latencies_ms.append((now - arrival) * 1e3)
            s.done_times.append(now)
            s.last_timings_ms = dict(res.timings_ms)

    # -- diagnostics ---------------------------------------------------------------------------
    def diagnostic_status(self) -> DiagnosticStatus:
        now = time.monotonic()
        with self._stats_lock:
            s = self.stats
            lat = np.array(s.latencies_ms) if s.latencies_ms else None
            window = [d for d in s.done_times if now - d <= 10.0]
            rate = len(window) / 10.0 if window else 0.0
            values = {
                'gallery': self.gallery_state, 'gallery_detail': self.gallery_detail,
                'rate_hz': f"{rate:.2f}",
                'latency_ms_p50': 'n/a' if lat is None else f"{np.percentile(lat, 50):.1f}",
                'latency_ms_p95': 'n/a' if lat is None else f"{np.percentile(lat, 95):.1f}",
                'frames_received': str(self.slot.put_count), 'frames_processed': str(s.processed),
                'fixes': str(s.fixes), 'no_fixes': str(s.no_fixes),
                'dropped_frames': str(self.slot.dropped + s.stale), 'stale_frames': str(s.stale),
                'out_of_order_frames': str(s.out_of_order),
                'bad_inputs': str(sum(s.bad_inputs.values())),
                'bad_inputs_by_reason': ', '.join(f"{k}={v}" for k, v in sorted(s.bad_inputs.items())),
                'no_fix_by_reason': ', '.join(f"{k}={v}" for k, v in sorted(s.no_fix_reasons.items())),
                'last_inliers': str(s.last_inliers), 'last_sigma_xy_m': f"{s.last_sigma_xy:.2f}",
                'last_failure_reason': s.last_failure, 'no_fix_streak': str(s.no_fix_streak),
                'last_timings_ms': ', '.join(f"{k}={v:.0f}" for k, v in s.last_timings_ms.items()),
            }
            recent_bad = now - s.last_bad_time <= self.p['diagnostics_warn_hold_s']
            streak = s.no_fix_streak
        st = DiagnosticStatus()
        st.name = f"{self.get_name()}: visual localization"
        st.hardware_id = f"{self.refmap.name}/{self.refmap.mode}"
        if self.gallery_state == 'mismatch':
            st.level, st.message = DiagnosticStatus.ERROR, f"gallery mismatch: {self.gallery_detail}"
        elif self.gallery_state == 'waiting':
            st.level, st.message = DiagnosticStatus.WARN, 'waiting for the gallery'
        elif recent_bad:
            st.level, st.message = DiagnosticStatus.WARN, f"bad input: {values['last_failure_reason']}"
        elif streak > 0:
            st.level, st.message = DiagnosticStatus.WARN, f"NO_FIX x{streak}: {values['last_failure_reason']}"
        else:
            st.level, st.message = DiagnosticStatus.OK, 'localizing' if int(values['fixes']) else 'ready'
        st.values = [KeyValue(key=k, value=v) for k, v in values.items()]
        return st

    def _publish_diagnostics(self):
        arr = DiagnosticArray()
        arr.header.stamp = self.get_clock().now().to_msg()
        arr.status = [self.diagnostic_status()]
        self.pub_diag.publish(arr)


def main(args=None):
    # Before rclpy starts its threads: freed big blocks go back to the kernel (docs/benchmarks.md, Soak).
    memory.configure_malloc()
    sys.exit(run(LocalizerNode, 'localizer', args))


if __name__ == '__main__':
    main()
