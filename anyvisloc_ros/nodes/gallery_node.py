"""Gallery node: opens the reference map, loads or builds the gallery cache, publishes it latched.

Topics (reliable, transient local, depth 1: a localizer started later still gets both):

* ``/anyvisloc/gallery`` (sensor_msgs/PointCloud2): one point per tile, see
  :mod:`anyvisloc_ros.codec.gallery_cloud`;
* ``/anyvisloc/gallery_manifest`` (std_msgs/String): JSON saying what the gallery is (map
  content hash, model ids, tiling, levels, geo anchor, cache file).

``/diagnostics`` (diagnostic_msgs/DiagnosticArray) every ``diagnostics_period_s``: one status
"<node>: gallery" with the build state, tiles, cache state and file, and the publication count.

Service ``~/rebuild`` (std_srvs/Trigger): re-open the map and rebuild the gallery from scratch in
a worker thread, then republish.  The build runs off the executor thread so the node keeps
answering while a large map is tiled.

Files changed on disk (docs/design.md, Faults): the map files and the cache file are stat'ed on
every diagnostics tick.  A changed map is re-opened and the gallery rebuilt (new content hash);
a changed or removed cache file is re-validated (loaded when its key matches, else refused and
rebuilt from the map).  Meanwhile the last published gallery stays latched: it still describes
the map it was built from, which the localizers check.  Each publication carries its number in
the manifest (``publication``).
"""
from __future__ import annotations

import json
import logging
import sys
import threading
import time
from pathlib import Path

import rclpy
from rclpy.node import Node
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import PointCloud2
from std_msgs.msg import String
from std_srvs.srv import Trigger

from anyvisloc_ros import codec
from anyvisloc_ros import interfaces as itf
from anyvisloc_ros.config import ConfigError
from anyvisloc_ros.core.gallery import default_cache_path
from anyvisloc_ros.core.pipeline import make_descriptor, make_extractor, make_gallery
from anyvisloc_ros.nodes import messages
from anyvisloc_ros.nodes.params import MAP_PARAMS, NodeParam, declare_all, open_reference_map, read_all
from anyvisloc_ros.session import FileWatch, GalleryBuild, resolve_path
from anyvisloc_ros.session.gallery_build import BUILDING

#: Latched: reliable + transient local, one message kept for late joiners.
LATCHED_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1, reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL)

GALLERY_PARAMS = MAP_PARAMS + [
    NodeParam('cache_path', '', "Gallery cache file ('' = a file named by the gallery key in gallery.cache_dir, "
              "or the user cache dir).  A relative path is resolved against the working directory."),
    NodeParam('gallery_topic', itf.TOPIC_GALLERY, "Where the tiles are published."),
    NodeParam('manifest_topic', itf.TOPIC_GALLERY_MANIFEST, "Where the manifest is published."),
    NodeParam('frame_id', itf.FRAME_MAP, "frame_id of the gallery cloud (the ENU map frame)."),
    NodeParam('diagnostics_period_s', 1.0, "Period of /diagnostics.", lo=0.05),
]


class _RosLogHandler(logging.Handler):
    """Core modules log through ``logging``; show their messages in the ROS log."""

    def __init__(self, ros_logger):
        super().__init__(logging.INFO)
        self._log = ros_logger

    def emit(self, record):
        msg = self.format(record)
        if record.levelno >= logging.ERROR:
            self._log.error(msg)
        elif record.levelno >= logging.WARNING:
            self._log.warning(msg)
        else:
            self._log.info(msg)


def bridge_core_logging(ros_logger):
    root = logging.getLogger('anyvisloc_ros')
    root.setLevel(logging.INFO)
    root.addHandler(_RosLogHandler(ros_logger))


class GalleryNode(Node):
    def __init__(self):
        super().__init__('gallery')
        declare_all(self, GALLERY_PARAMS)
        self.cfg, self.p = read_all(self, GALLERY_PARAMS)   # ConfigError -> main exits non-zero
        bridge_core_logging(self.get_logger())
        self.refmap = open_reference_map(self.p)
        self.get_logger().info(f"map {self.refmap!r}")
        if self.refmap.anchor is None:
            self.get_logger().warning("the map has no geo anchor (no CRS): the localizer can publish only the "
                                      "map-frame pose, no NavSatFix; set anchor.crs/origin_* to add one")
        # Fail at start (exit non-zero) when a model is missing, not later in the build thread.
        self._models = self._make_models()
        self.pub_cloud = self.create_publisher(PointCloud2, self.p['gallery_topic'], LATCHED_QOS)
        self.pub_manifest = self.create_publisher(String, self.p['manifest_topic'], LATCHED_QOS)
        self.pub_diag = self.create_publisher(DiagnosticArray, '/diagnostics', 10)
        self.srv = self.create_service(Trigger, '~/rebuild', self._on_rebuild)
        self.build_state = GalleryBuild()
        self.gallery = None
        self.cache_file: Path | None = None
        self._map_files = FileWatch()
        self._cache_files = FileWatch()
        self.create_timer(self.p['diagnostics_period_s'], self._publish_diagnostics)
        self._start_build(force=False)

    # -- building ---------------------------------------------------------------------------
    def _make_models(self):
        try:
            descriptor = make_descriptor(self.cfg)
        except Exception as e:  # noqa: BLE001 - missing or broken model files
            raise ConfigError(f"parameter 'gallery.descriptor': cannot load {self.cfg.gallery.descriptor!r}: {e}") \
                from None
        try:
            extractor = make_extractor(self.cfg) if self.cfg.gallery.cache_local_features else None
        except Exception as e:  # noqa: BLE001
            raise ConfigError(f"parameter 'localizer.extractor': cannot load {self.cfg.localizer.extractor!r}: "
                              f"{e}") from None
        return descriptor, extractor

    def _cache_path(self) -> Path | None:
        return resolve_path(self.p['cache_path']) if self.p['cache_path'] else None

    def _start_build(self, force: bool) -> bool:
        if not self.build_state.begin():
            return False
        threading.Thread(target=self._build, args=(force,), name='gallery-build', daemon=True).start()
        return True

    def _watch_files(self):
        """What the current gallery was built from, and its cache file, as they are now."""
        self._map_files.snapshot([self.refmap.ortho_path, self.refmap.dsm_path])
        self._cache_files.snapshot([self.cache_file])

    def _check_files(self):
        if self.build_state.state == BUILDING:
            return   # the build itself writes the cache; it takes new snapshots when done
        changed = self._map_files.changes()
        if changed:
            self.get_logger().warning(f"map files changed on disk: {'; '.join(changed)}; re-opening the map and "
                                      "rebuilding the gallery (the published one stays latched until then)")
            self._start_build(force=True)
            return
        changed = self._cache_files.changes()
        if changed:
            self.get_logger().warning(f"gallery cache changed on disk: {'; '.join(changed)}; re-validating it "
                                      "(a corrupt or stale one is rebuilt from the map; the published gallery "
                                      "stays latched until then)")
            self._start_build(force=False)

    def _build(self, force: bool):
        log = self.get_logger()
        t0 = time.monotonic()
        try:
            if force:
                # The map files may have changed on disk: open them again (new content hash).
                self.refmap = open_reference_map(self.p)
                if self.cache_file is not None and self.cache_file.exists():
                    self.cache_file.unlink()
            # A rebuild starts from fresh models (a VLAD codebook is learnt again from the new map).
            descriptor, extractor = self._make_models() if force else self._models
            cache = self._cache_path()
            log.info(f"gallery: {'rebuilding' if force else 'loading or building'} "
                     f"(descriptor {descriptor.model_id}, features "
                     f"{extractor.name if extractor else 'not cached'}); progress on stderr")
            g = make_gallery(self.refmap, self.cfg, descriptor, extractor, cache_path=cache, progress=True)
            self.cache_file = cache or default_cache_path(self.refmap, self.cfg.gallery, g.key)
            self.gallery = g
            self.build_state.done(len(g), len(g.levels), self.cache_file)
            self._watch_files()
            log.info(f"gallery: {len(g)} tiles in {len(g.levels)} levels, descriptor dim "
                     f"{g.descriptors.shape[1]}, cache {self.cache_file} ({time.monotonic() - t0:.1f} s)")
            self.publish()
        except Exception as e:  # noqa: BLE001 - a failed build must be reported, not kill the node
            error = f"{type(e).__name__}: {e}"
            log.error(f"gallery build failed: {error}")   # before the state: the log comes first
            self._watch_files()   # retried when the files change again, or on ~/rebuild
            self.build_state.failed(error)

    def publish(self):
        g = self.gallery
        stamp = self.get_clock().now().to_msg()
        manifest = codec.gallery_manifest(g, self.refmap, self.cache_file, self.p['frame_id'])
        manifest['publication'] = self.build_state.publications + 1
        # Manifest first: a subscriber that sees the cloud can check it against the manifest at once.
        self.pub_manifest.publish(String(data=json.dumps(manifest)))
        self.pub_cloud.publish(messages.gallery_cloud(g, stamp, self.p['frame_id']))
        self.build_state.published()
        self.get_logger().info(f"published gallery ({len(g)} tiles) on {self.p['gallery_topic']} and its manifest "
                               f"on {self.p['manifest_topic']}")

    def _publish_diagnostics(self):
        self._check_files()
        status = self.build_state.status(f"{self.get_name()}: gallery", f"{self.refmap.name}/{self.refmap.mode}")
        self.pub_diag.publish(messages.diagnostic_array([status], self.get_clock().now().to_msg()))

    def _on_rebuild(self, request, response):
        response.success = self._start_build(force=True)
        response.message = 'rebuild started' if response.success else 'a build is already running'
        return response


def run(node_cls, name: str, args=None) -> int:
    """Spin a node; a configuration error is logged (as node ``name``) and exits with status 2."""
    rclpy.init(args=args)
    node = None
    try:
        try:
            node = node_cls()
        except ConfigError as e:
            rclpy.logging.get_logger(name).fatal(f"configuration error: {e}")
            return 2
        rclpy.spin(node)
        return 0
    except KeyboardInterrupt:
        return 0
    except rclpy.executors.ExternalShutdownException:
        return 0
    finally:
        if node is not None:
            close = getattr(node, 'close', None)
            if close:
                close()
            node.destroy_node()
        if rclpy.ok():
            rclpy.try_shutdown()


def main(args=None):
    sys.exit(run(GalleryNode, 'gallery', args))


if __name__ == '__main__':
    main()
