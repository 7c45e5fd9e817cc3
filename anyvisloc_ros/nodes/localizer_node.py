"""Localizer node: camera + attitude + altitude in, NavSatFix + map-frame pose + diagnostics out.

Threads.  Callbacks run on the executor thread and only store into the
:class:`~anyvisloc_ros.session.LocalizerSession` (images into a one-slot mailbox, attitude and
altitude into bounded stamp buffers).  One worker thread takes the newest image, has the session
admit, pair and localize it, and publishes the outcome.  An image overwritten in the mailbox
before the worker took it is counted as dropped; nothing queues, so under a camera faster than
the localizer the output latency stays bounded by one localization.

Gallery.  The descriptors come from the gallery node's latched topic; the session checks the
manifest against this node's own map and global descriptor and refuses a gallery that does not
match (diagnostics ERROR "gallery mismatch", no output); a frame before any usable gallery is a
NO_FIX ``no_gallery``.  The manifest publisher's presence is polled, so a gallery node that died
shows as WARN (STALE before any gallery) in the gallery status.

Faults (docs/design.md, Faults).  A model file missing or corrupt at start leaves the node up:
NO_FIX ``model_unavailable`` and ERROR "<node>: models" until a retry loads it.  The map files
are stat'ed before every frame: once one changed, NO_FIX ``map_changed`` and ERROR "<node>: map"
until a restart.  Under ``use_sim_time`` liveness runs on /clock, and a jump back of it resets the
sync buffers and the last fix, with a WARN "<node>: clock" for ``diagnostics_warn_hold_s``.

Outputs (conventions in :mod:`anyvisloc_ros.codec`):

* ``~/fix`` sensor_msgs/NavSatFix, stamped with the image stamp.  Published on a FIX; on a NO_FIX
  as status -1 with NaN lat/lon/alt when ``publish_no_fix`` is true, else not at all.  Without a
  geo anchor it is not published (said once in the log).
* ``~/pose`` geometry_msgs/PoseWithCovarianceStamped in ``map``, on a FIX only.
* ``~/outcome`` diagnostic_msgs/DiagnosticArray stamped with the image stamp, one status "<node>:
  frame" per processed frame: ``fix``, or the NO_FIX or drop reason with its detail
  (:mod:`anyvisloc_ros.session.outcome`).
* ``/diagnostics`` diagnostic_msgs/DiagnosticArray every ``diagnostics_period_s``: "<node>: inputs"
  (input rate and bad inputs; STALE when images stop), "<node>: gallery", "<node>: fix quality",
  "<node>: tracking" with ``localizer.tracking.enabled``, and the faults' "<node>: models",
  "<node>: map" (and "<node>: clock" under ``use_sim_time``).
* ``~/debug_image`` sensor_msgs/Image with the PnP inliers drawn, when ``debug_image`` is true.
"""
from __future__ import annotations

import sys
import threading

from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PointStamped, PoseWithCovarianceStamped
from nav_msgs.msg import Odometry
from rclpy.node import Node
from rclpy.qos import qos_profile_sensor_data
from sensor_msgs.msg import CameraInfo, CompressedImage, Image, Imu, NavSatFix, PointCloud2, Range
from std_msgs.msg import String

from anyvisloc_ros import codec
from anyvisloc_ros import interfaces as itf
from anyvisloc_ros.core import memory
from anyvisloc_ros.core.localizer import Localizer
from anyvisloc_ros.interfaces import AltitudeRef
from anyvisloc_ros.nodes import messages
from anyvisloc_ros.nodes.clock_watch import on_back_jump, session_clock, uses_sim_time
from anyvisloc_ros.nodes.gallery_node import LATCHED_QOS, bridge_core_logging, run
from anyvisloc_ros.nodes.params import MAP_PARAMS, NodeParam, declare_all, open_reference_map, read_all
from anyvisloc_ros.session import (FIX, NO_FIX, ClockJumps, FileWatch, LocalizerSession, MapGuard, ModelLoader,
                                   SessionSettings, load_localizer_models, outcome_status)

LOCALIZER_PARAMS = MAP_PARAMS + [
    NodeParam('image_transport', 'compressed', "Camera input: CompressedImage (jpeg/png) or raw Image.",
              choices=('compressed', 'raw')),
    NodeParam('image_topic', '', f"Camera topic ('' = {itf.TOPIC_IMAGE_COMPRESSED} for compressed, "
              f"{itf.TOPIC_IMAGE_RAW} for raw)."),
    NodeParam('camera_info_topic', itf.TOPIC_CAMERA_INFO, "sensor_msgs/CameraInfo topic."),
    NodeParam('imu_topic', itf.TOPIC_IMU, "sensor_msgs/Imu topic (orientation in true-north ENU, REP-145)."),
    NodeParam('altitude_topic', itf.TOPIC_ALTITUDE, "Altitude topic: PointStamped (datum) or Range (agl)."),
    NodeParam('odometry_topic', itf.TOPIC_ODOMETRY, "nav_msgs/Odometry used as position prior "
              "(use_position_prior)."),
    NodeParam('gallery_topic', itf.TOPIC_GALLERY, "Gallery cloud from the gallery node (latched)."),
    NodeParam('manifest_topic', itf.TOPIC_GALLERY_MANIFEST, "Gallery manifest from the gallery node (latched)."),
    NodeParam('altitude_type', AltitudeRef.DATUM.value, "'datum': PointStamped z = height above the map datum; "
              "'agl': sensor_msgs/Range = height above ground.", choices=tuple(r.value for r in AltitudeRef)),
    NodeParam('camera_mount_rpy_deg', list(itf.DEFAULT_MOUNT_RPY_DEG), "Rotation base_link (the Imu frame) -> "
              "camera optical frame as ROS roll, pitch, yaw in degrees (default: REP-103 camera_link -> "
              "optical, i.e. the Imu reports the camera head's forward-left-up frame).", length=3),
    NodeParam('heading_from_imu', True, "Take each frame's heading 1-sigma from the Imu's declared orientation "
              "covariance (its variance about the up axis), never below imu_heading_sigma_floor_deg; false: "
              "localizer.heading_sigma_deg for every frame (independent views, as the dataset samples)."),
    NodeParam('imu_heading_sigma_floor_deg', 15.0, "Floor on the Imu's declared heading 1-sigma: an ordinary "
              "magnetometer claims a degree or two and is 5-30 deg off in flight (near motors, after a battery "
              "swap, in a city); 0 = trust the Imu's declaration.", lo=0.0, hi=90.0),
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
    NodeParam('frame_timeout_s', 3.0, "No image for this long: the inputs diagnostics go STALE.", lo=0.0),
    NodeParam('log_throttle_s', 2.0, "Each bad-input reason is logged at most once per this period.", lo=0.0),
]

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
        convergence_deg = 0.0
        if self.anchor is not None:
            xmin, ymin, xmax, ymax = self.refmap.bounds
            convergence_deg = float(self.anchor.grid_convergence_deg([(xmin + xmax) / 2, (ymin + ymax) / 2]))
        else:
            log.warning("the map has no geo anchor: publishing only ~/pose (no NavSatFix); set anchor.crs and "
                        "anchor.origin_* to add one.  Imu yaw is taken as grid yaw.")
        # A missing or corrupt model file does not stop the node: NO_FIX model_unavailable and
        # retries (docs/design.md, Faults); a config mistake still exits non-zero here.
        self.models = ModelLoader(lambda: load_localizer_models(self.cfg), logger=log)
        models = self.models.poll()
        altitude_ref = AltitudeRef(self.p['altitude_type'])
        settings = SessionSettings(
            altitude_ref=altitude_ref, sync_tolerance_s=self.p['sync_tolerance_s'],
            buffer_length=self.p['buffer_length'], max_latency_s=self.p['max_latency_s'],
            position_prior_max_age_s=self.p['position_prior_max_age_s'], map_frame=self.p['map_frame'],
            convergence_deg=convergence_deg, mount=self.mount, warn_hold_s=self.p['diagnostics_warn_hold_s'],
            frame_timeout_s=self.p['frame_timeout_s'], log_throttle_s=self.p['log_throttle_s'],
            camera_info_topic=self.p['camera_info_topic'], tracking=self.cfg.localizer.tracking,
            heading_from_imu=self.p['heading_from_imu'],
            imu_heading_sigma_floor_deg=self.p['imu_heading_sigma_floor_deg'])

        def localizer_for(gallery):
            m = self.models.models
            return Localizer(self.refmap, gallery, m.descriptor, m.extractor, m.matcher, self.cfg.localizer,
                             refine_matcher=m.refine_matcher)

        clock = session_clock(self)
        self.session = LocalizerSession(
            settings, models.descriptor if models else None, localizer_for,
            use_cached_features=self.p['use_cached_features'],
            gallery_context=f"map_path {self.p['map_path']!r}, gallery.descriptor {self.cfg.gallery.descriptor!r}",
            logger=log, clock=clock)
        self.session.guards += [self.models, MapGuard(FileWatch([self.refmap.ortho_path, self.refmap.dsm_path]),
                                                      logger=log)]
        if uses_sim_time(self):
            jumps = ClockJumps('/clock', hold_s=self.p['diagnostics_warn_hold_s'], logger=log, clock=clock)
            self.session.guards.append(jumps)

            def jumped(delta_s: float):
                self.session.reset_timeline()
                jumps.jumped(delta_s)
            self._jump_handle = on_back_jump(self, jumped)
        self._said_no_anchor = False
        self._hardware_id = f"{self.refmap.name}/{self.refmap.mode}"

        # -- outputs
        self.pub_fix = self.create_publisher(NavSatFix, '~/fix', 10)
        self.pub_pose = self.create_publisher(PoseWithCovarianceStamped, '~/pose', 10)
        self.pub_diag = self.create_publisher(DiagnosticArray, '/diagnostics', 10)
        self.pub_outcome = self.create_publisher(DiagnosticArray, '~/outcome', 10)
        self.pub_debug = self.create_publisher(Image, '~/debug_image', 2) if self.p['debug_image'] else None

        # -- inputs
        s, sd = self.session, qos_profile_sensor_data
        compressed = self.p['image_transport'] == 'compressed'
        topic = self.p['image_topic'] or (itf.TOPIC_IMAGE_COMPRESSED if compressed else itf.TOPIC_IMAGE_RAW)
        self.create_subscription(CompressedImage if compressed else Image, topic, s.on_image, sd)
        self.create_subscription(CameraInfo, self.p['camera_info_topic'], s.on_camera_info, sd)
        self.create_subscription(Imu, self.p['imu_topic'], s.on_imu, sd)
        self.create_subscription(PointStamped if altitude_ref is AltitudeRef.DATUM else Range,
                                 self.p['altitude_topic'], s.on_altitude, sd)
        if self.p['use_position_prior']:
            self.create_subscription(Odometry, self.p['odometry_topic'], s.on_odometry, sd)
        self.create_subscription(PointCloud2, self.p['gallery_topic'], s.gallery.on_cloud, LATCHED_QOS)
        self.create_subscription(String, self.p['manifest_topic'], lambda m: s.gallery.on_manifest(m.data),
                                 LATCHED_QOS)
        self.create_timer(self.p['diagnostics_period_s'], self._publish_diagnostics)

        self._stop = threading.Event()
        self._worker = threading.Thread(target=self._run_worker, name='localizer-worker', daemon=True)
        self._worker.start()
        log.info(f"localizer ready: {self.p['image_transport']} images on {topic}, extractor "
                 f"{self.cfg.localizer.extractor}/{self.cfg.localizer.matcher}, waiting for the gallery on "
                 f"{self.p['gallery_topic']}")

    def close(self):
        self._stop.set()
        self.session.slot.close()
        self._worker.join(timeout=5.0)

    # -- worker ------------------------------------------------------------------------------------
    def _run_worker(self):
        s = self.session
        try:
            s.gallery.own_map_hash = self.refmap.content_hash()
        except Exception as e:  # noqa: BLE001
            s.gallery.fail(f"cannot hash the map: {e}")
        while not self._stop.is_set():
            if self.models.poll() is not None:
                s.gallery.descriptor = self.models.models.descriptor
            if s.gallery.dirty:
                s.update_gallery()
            item = s.slot.take(timeout=0.2)
            if item is None:
                continue
            try:
                self._publish(s.process(*item))
            except Exception as e:  # noqa: BLE001 - one bad frame never stops the node
                s.bad_input('internal_error', f"{type(e).__name__}: {e}")

    def _publish(self, out):
        status = outcome_status(out, f"{self.get_name()}: frame", self._hardware_id)
        self.pub_outcome.publish(messages.diagnostic_array([status], out.stamp))
        if out.kind == FIX:
            self.pub_pose.publish(messages.pose(out.result, self.mount, self.p['pose_frame'], out.stamp,
                                                self.p['map_frame']))
            if self.anchor is not None:
                self.pub_fix.publish(messages.navsatfix(out.result, self.anchor, out.stamp, self.p['fix_frame_id']))
            elif not self._said_no_anchor:
                self._said_no_anchor = True
                self.get_logger().warning("FIX without a geo anchor: published on ~/pose only (no NavSatFix)")
        elif out.kind == NO_FIX and self.anchor is not None and self.p['publish_no_fix']:
            self.pub_fix.publish(messages.no_fix_navsatfix(out.stamp, self.p['fix_frame_id']))
        if self.pub_debug is not None and out.image is not None:
            text = '' if out.kind == FIX else f"NO_FIX {out.reason}"
            img = codec.draw_debug(out.image, out.result, text)
            self.pub_debug.publish(messages.raw_image(img, out.stamp, itf.FRAME_CAMERA))

    # -- diagnostics ---------------------------------------------------------------------------
    def _publish_diagnostics(self):
        s = self.session
        s.gallery.publishers_seen(self.count_publishers(self.p['manifest_topic']))
        statuses = s.diagnostics(self.get_name(), self._hardware_id)
        self.pub_diag.publish(messages.diagnostic_array(statuses, self.get_clock().now().to_msg()))


def main(args=None):
    # Before rclpy starts its threads: freed big blocks go back to the kernel (docs/benchmarks.md, Soak).
    memory.configure_malloc()
    sys.exit(run(LocalizerNode, 'localizer', args))


if __name__ == '__main__':
    main()
