"""``anyvisloc replay``: AnyVisLoc scenes -> a rosbag2 folder (``metadata.yaml`` + one ``.mcap``).

The bag is written with ``rosbags`` (ROS 2 Jazzy typestore, CDR messages, ``ros2msg`` schemas
embedded), so ``ros2 bag play`` and Foxglove read it as recorded.  Topics, frames and the attitude
convention are those of :mod:`anyvisloc_ros.interfaces`; per sample (all with one header stamp):

* the image: ``/camera/image_raw/compressed`` (JPEG) or ``/camera/image_raw`` (rgb8, ``--raw``);
* ``/camera/camera_info``: K, D, size, ``R = I``, ``P = [K | 0]``;
* ``/imu/data``: the camera attitude as the IMU (``base_link``) orientation in *true*-north ENU
  (:func:`~anyvisloc_ros.interfaces.camera_R_to_imu` with the mount and the grid convergence);
  angular velocity and linear acceleration are marked "not provided" (REP-145: covariance[0] = -1);
* ``/altitude``: ``PointStamped`` (z above the map datum, x/y NaN) or ``Range`` (height above the
  DSM under the camera);
* ``/ground_truth/pose`` (map frame) and ``/ground_truth/fix`` (WGS84 through the scene's anchor, or
  a placeholder anchor, which the info topic then says).

``/anyvisloc/replay_info`` (``std_msgs/String``, JSON, transient-local) holds what the bag was made
from: scenes, anchors, options, noise, the written samples and the skipped ones.  It is stamped with
the first sample's stamp but written when the bag is closed, so that it is complete (MCAP readers
order messages by log time through the chunk index).  A compact copy goes into ``metadata.yaml``'s
``custom_data``.

Prior noise (``--noise-yaw/--noise-pitch/--noise-alt``) goes into ``/imu/data`` and ``/altitude``
only; ground truth stays exact.  Samples are streamed (read one, write it, drop it), so memory stays
flat on scenes of any size; a bad sample is logged, listed in the info topic and skipped.
"""
from __future__ import annotations

import argparse
import fnmatch
import json
import logging
import math
import shutil
import sys
from collections.abc import Iterator, Sequence
from dataclasses import asdict, dataclass, field
from decimal import Decimal, InvalidOperation
from pathlib import Path

import cv2
import numpy as np
from pyproj.exceptions import ProjError

from anyvisloc_ros import interfaces as itf
from anyvisloc_ros.core.camera import Camera, Pose, R_to_quat_xyzw, perturb_attitude
from anyvisloc_ros.core.geo import GeoAnchor, GeoAnchorError
from anyvisloc_ros.data.anyvisloc import (AnyVisLocFormatError, Sample, Scene, find_scenes, iter_samples,
                                          open_scene)
from anyvisloc_ros.tools.bagio import TOPIC_REPLAY_INFO

log = logging.getLogger(__name__)

#: Custom-data key of ``metadata.yaml`` that holds the compact replay info (JSON).
METADATA_KEY = 'anyvisloc.replay_info'
INFO_FORMAT = 'anyvisloc-replay-info/1'

#: 2023-11-14T22:13:20Z: a fixed epoch, so that the same inputs give the same stamps and messages.
DEFAULT_START_TIME_NS = 1_700_000_000 * 10**9
DEFAULT_PLACEHOLDER_ANCHOR = 'EPSG:32633,500000,5000000'
#: Orientation standard deviation written when no noise is asked for: an exact attitude would
#: claim a zero covariance, which filters treat as infinitely trustworthy.
ORIENTATION_SIGMA_FLOOR_DEG = 0.1
RANGE_MIN_M, RANGE_MAX_M = 0.1, 2000.0
RANGE_FOV_RAD = 0.05
ALTITUDE_FORMS = ('datum', 'range')

MSG_COMPRESSED = 'sensor_msgs/msg/CompressedImage'
MSG_IMAGE = 'sensor_msgs/msg/Image'
MSG_CAMERA_INFO = 'sensor_msgs/msg/CameraInfo'
MSG_IMU = 'sensor_msgs/msg/Imu'
MSG_POINT = 'geometry_msgs/msg/PointStamped'
MSG_RANGE = 'sensor_msgs/msg/Range'
MSG_POSE = 'geometry_msgs/msg/PoseStamped'
MSG_FIX = 'sensor_msgs/msg/NavSatFix'
MSG_STRING = 'std_msgs/msg/String'


class ReplayError(RuntimeError):
    """The replay cannot start or finish (bad option, unwritable output, no scene)."""


# ---------------------------------------------------------------------------------------------
# options and results
# ---------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class PriorNoise:
    """Gaussian standard deviations of the prior noise (0 = exact)."""

    yaw_deg: float = 0.0
    pitch_deg: float = 0.0
    alt_m: float = 0.0
    seed: int = 0

    def __post_init__(self):
        for name in ('yaw_deg', 'pitch_deg', 'alt_m'):
            v = float(getattr(self, name))
            if not math.isfinite(v) or v < 0:
                raise ReplayError(f"noise {name} must be a finite number >= 0, got {v!r}")
            object.__setattr__(self, name, v)


@dataclass(frozen=True)
class ReplayOptions:
    raw: bool = False                        # sensor_msgs/Image rgb8 instead of JPEG
    jpeg_quality: int = 90
    altitude: str = 'datum'                  # 'datum' (PointStamped) or 'range' (Range, AGL)
    rate_hz: float = 2.0
    start_time_ns: int = DEFAULT_START_TIME_NS
    noise: PriorNoise = field(default_factory=PriorNoise)
    placeholder_anchor: str = DEFAULT_PLACEHOLDER_ANCHOR   # used where a scene has no geo block
    mount_rpy_deg: tuple[float, float, float] = itf.DEFAULT_MOUNT_RPY_DEG
    map_mode: str = 'aerial'                 # whose DSM the 'range' altitude is measured against
    limit: int | None = None                 # at most this many samples written
    samples_glob: str | None = None          # fnmatch on the sample file stem, e.g. 'L01_00*'
    bag_version: int = 9                     # rosbag2 metadata version (9 = Jazzy)
    progress: bool = True

    def __post_init__(self):
        if self.altitude not in ALTITUDE_FORMS:
            raise ReplayError(f"altitude must be one of {ALTITUDE_FORMS}, got {self.altitude!r}")
        if not 1 <= int(self.jpeg_quality) <= 100:
            raise ReplayError(f"jpeg_quality must be in 1..100, got {self.jpeg_quality!r}")
        if not (math.isfinite(self.rate_hz) and self.rate_hz > 0):
            raise ReplayError(f"rate must be a positive number of Hz, got {self.rate_hz!r}")
        if int(self.start_time_ns) < 0:
            raise ReplayError(f"start time must be >= 0, got {self.start_time_ns!r} ns")
        if self.limit is not None and int(self.limit) < 1:
            raise ReplayError(f"limit must be >= 1, got {self.limit!r}")
        if self.bag_version not in (8, 9):
            raise ReplayError(f"bag_version must be 8 (Iron) or 9 (Jazzy), got {self.bag_version!r}")
        if len(self.mount_rpy_deg) != 3 or not all(math.isfinite(float(v)) for v in self.mount_rpy_deg):
            raise ReplayError(f"mount_rpy_deg must be three finite angles, got {self.mount_rpy_deg!r}")
        parse_anchor(self.placeholder_anchor)  # fail before any file is written

    def to_json(self) -> dict:
        d = asdict(self)
        d.pop('progress')
        d.pop('noise')  # written once, at the top level of the info
        d['mount_rpy_deg'] = [float(v) for v in self.mount_rpy_deg]
        d['image_topic'] = itf.TOPIC_IMAGE_RAW if self.raw else itf.TOPIC_IMAGE_COMPRESSED
        return d


@dataclass(frozen=True)
class SkippedSample:
    path: str
    reason: str


@dataclass(frozen=True)
class WrittenSample:
    sample_id: str
    scene_id: str
    stamp_ns: int


@dataclass(frozen=True)
class SceneInfo:
    scene_id: str
    folder: str                  # where the samples are
    reference: str               # the reference JSON (anchor, DSM)
    anchor: dict                 # GeoAnchor.to_dict() of the anchor the fixes were computed with
    anchor_is_placeholder: bool


@dataclass
class ReplayReport:
    bag: Path
    scenes: list[SceneInfo] = field(default_factory=list)
    written: list[WrittenSample] = field(default_factory=list)
    skipped: list[SkippedSample] = field(default_factory=list)
    message_counts: dict[str, int] = field(default_factory=dict)


def parse_anchor(text: str) -> GeoAnchor:
    """``'CRS,EASTING,NORTHING[,HEIGHT_OFFSET]'`` -> a :class:`GeoAnchor` (source 'parameter')."""
    parts = [p.strip() for p in str(text).split(',')]
    if len(parts) not in (3, 4):
        raise ReplayError(f"placeholder anchor must be 'CRS,EASTING,NORTHING[,HEIGHT_OFFSET]', got {text!r}")
    try:
        nums = [float(p) for p in parts[1:]]
    except ValueError:
        raise ReplayError(f"placeholder anchor {text!r}: easting/northing must be numbers") from None
    try:
        return GeoAnchor.from_parameters(parts[0], *nums)
    except GeoAnchorError as e:
        raise ReplayError(f"placeholder anchor {text!r}: {e}") from None


# ---------------------------------------------------------------------------------------------
# the per-sample physics (no ROS types): what each message says
# ---------------------------------------------------------------------------------------------

def camera_info_fields(camera: Camera) -> tuple[str, np.ndarray]:
    """(distortion_model, D) for CameraInfo.  OpenCV's 4/5 coefficients are plumb_bob (padded to
    5), 8 are rational_polynomial; 12/14 (thin prism, tilted) have no ROS model and are refused."""
    d = np.asarray(camera.dist, dtype=np.float64).ravel()
    if d.size in (4, 5):
        return 'plumb_bob', np.concatenate([d, np.zeros(5 - d.size)])
    if d.size == 8:
        return 'rational_polynomial', d
    raise ValueError(f"{d.size} OpenCV distortion coefficients have no sensor_msgs/CameraInfo model "
                     "(plumb_bob takes 5, rational_polynomial 8)")


def encode_jpeg(rgb: np.ndarray, quality: int) -> np.ndarray:
    ok, buf = cv2.imencode('.jpg', cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise ValueError("OpenCV could not encode the image as JPEG")
    return buf.reshape(-1)


@dataclass(frozen=True)
class SampleState:
    """What one sample's messages carry (ground truth and the noisy priors), in plain numbers."""

    stamp_ns: int
    pose: Pose                   # ground truth, map frame
    imu_R: np.ndarray            # base_link in true-north ENU (noisy)
    orientation_cov: np.ndarray  # 3x3 rad^2
    altitude: float              # datum height or AGL (noisy); NaN if unknown
    altitude_var: float
    fix_lla: np.ndarray          # ground truth (lat, lon, h_ellipsoid)
    convergence_deg: float


def sample_state(sample: Sample, stamp_ns: int, anchor: GeoAnchor, mount: np.ndarray, noise: PriorNoise,
                 rng: np.random.Generator, altitude_form: str = 'datum', refmap=None) -> SampleState:
    """Compute the message contents of ``sample``.  Three normal deviates are drawn per sample
    whatever the sigmas, so the noise of sample k does not depend on which sigmas are zero."""
    pose = sample.pose
    dy, dp, da = rng.standard_normal(3)
    R_noisy = perturb_attitude(pose.R, dy * noise.yaw_deg, dp * noise.pitch_deg)
    conv = float(anchor.grid_convergence_deg(pose.C[:2]))
    imu_R = itf.camera_R_to_imu(R_noisy, mount, conv)
    s_tilt = math.radians(max(noise.pitch_deg, ORIENTATION_SIGMA_FLOOR_DEG))
    s_yaw = math.radians(max(noise.yaw_deg, ORIENTATION_SIGMA_FLOOR_DEG))
    # The tilt error is about a horizontal axis whose direction follows the heading; the
    # covariance is about the fixed ENU axes, so both horizontal axes get the tilt variance.
    cov = np.diag([s_tilt ** 2, s_tilt ** 2, s_yaw ** 2])
    if altitude_form == 'range':
        ground = float(refmap.dsm_height(pose.C[None, :2])[0]) if refmap is not None else math.nan
        alt = float(pose.C[2]) - ground
    else:
        alt = float(pose.C[2])
    alt += da * noise.alt_m
    fix = anchor.map_to_wgs84(pose.C)
    return SampleState(stamp_ns=stamp_ns, pose=pose, imu_R=imu_R, orientation_cov=cov, altitude=alt,
                       altitude_var=noise.alt_m ** 2, fix_lla=np.asarray(fix, dtype=np.float64),
                       convergence_deg=conv)


# ---------------------------------------------------------------------------------------------
# ROS messages (rosbags typestore)
# ---------------------------------------------------------------------------------------------

def jazzy_typestore():
    from rosbags.typesys import Stores, get_typestore
    return get_typestore(Stores.ROS2_JAZZY)


class _Messages:
    """Builds rosbags message objects for one sample.  Kept apart from the writer so the bag
    evaluator and tests can make the very same messages."""

    def __init__(self, typestore):
        self.ts = typestore
        self.T = typestore.types

    def header(self, stamp_ns: int, frame: str):
        Time = self.T['builtin_interfaces/msg/Time']
        return self.T['std_msgs/msg/Header'](stamp=Time(sec=int(stamp_ns // 10**9), nanosec=int(stamp_ns % 10**9)),
                                             frame_id=frame)

    def compressed(self, stamp_ns: int, rgb: np.ndarray, quality: int):
        return self.T[MSG_COMPRESSED](header=self.header(stamp_ns, itf.FRAME_CAMERA), format='jpeg',
                                      data=encode_jpeg(rgb, quality))

    def image(self, stamp_ns: int, rgb: np.ndarray):
        h, w = rgb.shape[:2]
        return self.T[MSG_IMAGE](header=self.header(stamp_ns, itf.FRAME_CAMERA), height=h, width=w,
                                 encoding='rgb8', is_bigendian=0, step=3 * w,
                                 data=np.ascontiguousarray(rgb, dtype=np.uint8).reshape(-1))

    def camera_info(self, stamp_ns: int, camera: Camera):
        model, d = camera_info_fields(camera)
        P = np.zeros((3, 4))
        P[:, :3] = camera.K
        roi = self.T['sensor_msgs/msg/RegionOfInterest'](x_offset=0, y_offset=0, height=0, width=0,
                                                         do_rectify=False)
        return self.T[MSG_CAMERA_INFO](header=self.header(stamp_ns, itf.FRAME_CAMERA), height=camera.height,
                                       width=camera.width, distortion_model=model, d=d,
                                       k=camera.K.reshape(-1).astype(np.float64), r=np.eye(3).reshape(-1),
                                       p=P.reshape(-1), binning_x=0, binning_y=0, roi=roi)

    def quaternion(self, R: np.ndarray):
        x, y, z, w = (float(v) for v in R_to_quat_xyzw(R))
        return self.T['geometry_msgs/msg/Quaternion'](x=x, y=y, z=z, w=w)

    def imu(self, st: SampleState):
        V3 = self.T['geometry_msgs/msg/Vector3']
        not_given = np.zeros(9)
        not_given[0] = -1.0  # REP-145: "this field is not provided"
        return self.T[MSG_IMU](header=self.header(st.stamp_ns, itf.FRAME_BASE), orientation=self.quaternion(st.imu_R),
                               orientation_covariance=st.orientation_cov.reshape(-1).astype(np.float64),
                               angular_velocity=V3(x=0.0, y=0.0, z=0.0), angular_velocity_covariance=not_given.copy(),
                               linear_acceleration=V3(x=0.0, y=0.0, z=0.0),
                               linear_acceleration_covariance=not_given.copy())

    def altitude_point(self, st: SampleState):
        P = self.T['geometry_msgs/msg/Point']
        return self.T[MSG_POINT](header=self.header(st.stamp_ns, itf.FRAME_MAP),
                                 point=P(x=math.nan, y=math.nan, z=float(st.altitude)))

    def altitude_range(self, st: SampleState):
        R = self.T[MSG_RANGE]
        return R(header=self.header(st.stamp_ns, itf.FRAME_BASE), radiation_type=R.INFRARED,
                 field_of_view=RANGE_FOV_RAD, min_range=RANGE_MIN_M, max_range=RANGE_MAX_M,
                 range=float(st.altitude), variance=float(st.altitude_var))

    def gt_pose(self, st: SampleState):
        P = self.T['geometry_msgs/msg/Point']
        C = st.pose.C
        pose = self.T['geometry_msgs/msg/Pose'](position=P(x=float(C[0]), y=float(C[1]), z=float(C[2])),
                                                orientation=self.quaternion(st.pose.R))
        return self.T[MSG_POSE](header=self.header(st.stamp_ns, itf.FRAME_MAP), pose=pose)

    def gt_fix(self, st: SampleState):
        Fix = self.T[MSG_FIX]
        Status = self.T['sensor_msgs/msg/NavSatStatus']
        lat, lon, h = (float(v) for v in st.fix_lla)
        # Ground truth: exact, so no covariance is claimed (zeros, type UNKNOWN).
        return Fix(header=self.header(st.stamp_ns, itf.FRAME_MAP),
                   status=Status(status=Status.STATUS_FIX, service=0), latitude=lat, longitude=lon,
                   altitude=h, position_covariance=np.zeros(9), position_covariance_type=Fix.COVARIANCE_TYPE_UNKNOWN)

    def string(self, text: str):
        return self.T[MSG_STRING](data=text)


def _qos(transient_local: bool = False, depth: int = 10):
    from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime
    zero = QosTime(0, 0)  # RMW "unspecified": the middleware default (no deadline, no lifespan)
    return Qos(QosHistory.KEEP_LAST, depth, QosReliability.RELIABLE,
               QosDurability.TRANSIENT_LOCAL if transient_local else QosDurability.VOLATILE,
               zero, zero, QosLiveliness.AUTOMATIC, zero, False)


# ---------------------------------------------------------------------------------------------
# the replay
# ---------------------------------------------------------------------------------------------

def _scene_anchor(scene, placeholder: GeoAnchor) -> tuple[GeoAnchor, bool]:
    geo = scene.reference.geo
    if geo is None:
        return placeholder, True
    return GeoAnchor.from_geo_block(geo, scene.reference.path, source='reference-json'), False


def _selected(paths: Sequence[Path], pattern: str | None) -> list[Path]:
    if not pattern:
        return list(paths)
    return [p for p in paths if fnmatch.fnmatchcase(p.stem, pattern) or fnmatch.fnmatchcase(p.name, pattern)]


def _open_range_map(scene, mode: str):
    from anyvisloc_ros.core.refmap import ReferenceMap
    # Only DSM heights are read: a huge threshold keeps the ortho lazy (never decoded).
    return ReferenceMap.open_anyvisloc(scene.reference.path, mode=mode, memmap_threshold_px=2**62)




def resolve_scenes(sources: Sequence[Path | str]) -> list[Scene]:
    """Scene folders, roots of several (two levels down), or views folders with a ``source.json``
    -> :class:`Scene` objects, in the order given (each root's scenes sorted by path)."""
    scenes: list[Scene] = []
    seen: set[Path] = set()
    for src in sources:
        src = Path(src)
        try:
            found = [open_scene(d) for d in find_scenes(src)]
        except AnyVisLocFormatError as e:
            raise ReplayError(str(e)) from None
        for scene in found:
            if scene.folder.resolve() not in seen:
                seen.add(scene.folder.resolve())
                scenes.append(scene)
    return scenes


def _stamp(start_ns: int, index: int, rate_hz: float) -> int:
    return int(start_ns) + int(round(index * 1e9 / rate_hz))


def _topics(options: ReplayOptions) -> list[tuple[str, str, bool]]:
    image = (itf.TOPIC_IMAGE_RAW, MSG_IMAGE) if options.raw else (itf.TOPIC_IMAGE_COMPRESSED, MSG_COMPRESSED)
    alt = MSG_RANGE if options.altitude == 'range' else MSG_POINT
    return [(*image, False), (itf.TOPIC_CAMERA_INFO, MSG_CAMERA_INFO, False), (itf.TOPIC_IMU, MSG_IMU, False),
            (itf.TOPIC_ALTITUDE, alt, False), (itf.TOPIC_GT_POSE, MSG_POSE, False),
            (itf.TOPIC_GT_FIX, MSG_FIX, False), (TOPIC_REPLAY_INFO, MSG_STRING, True)]


def _iter_scene_samples(scenes, options: ReplayOptions) -> Iterator[tuple[object, Path, object]]:
    for scene in scenes:
        paths = _selected(scene.sample_paths, options.samples_glob)
        for path, item in iter_samples(paths):
            yield scene, path, item


def replay(sources: Sequence[Path | str] | Path | str, out: Path | str,
           options: ReplayOptions | None = None, overwrite: bool = False) -> ReplayReport:
    """Write the samples of ``sources`` (scene folders, or roots holding several) to the bag
    folder ``out``.  Returns what was written and skipped; raises :class:`ReplayError` only for
    problems with the whole job (no scenes, the output exists, ...), never for one bad sample."""
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.rosbag2.errors import WriterError

    options = options or ReplayOptions()
    if isinstance(sources, (str, Path)):
        sources = [sources]
    scenes = resolve_scenes(sources)
    scene_dirs = [s.folder for s in scenes]

    out = Path(out)
    if out.exists():
        if not overwrite:
            raise ReplayError(f"{out} exists; pass --overwrite to replace it")
        _remove_bag(out)

    placeholder = parse_anchor(options.placeholder_anchor)
    mount = itf.rpy_to_R(options.mount_rpy_deg)
    rng = np.random.default_rng(options.noise.seed)
    report = ReplayReport(bag=out)
    anchors: dict[Path, tuple[GeoAnchor, bool]] = {}
    for scene in scenes:
        try:
            anchors[scene.folder] = _scene_anchor(scene, placeholder)
        except AnyVisLocFormatError as e:
            raise ReplayError(str(e)) from None
        a, is_placeholder = anchors[scene.folder]
        if is_placeholder:
            log.warning("scene %s has no geo anchor: /ground_truth/fix uses the placeholder %s "
                        "(recorded in %s)", scene.scene_id, options.placeholder_anchor, TOPIC_REPLAY_INFO)
        report.scenes.append(SceneInfo(scene.scene_id, str(scene.folder), str(scene.reference.path), a.to_dict(),
                                       is_placeholder))

    total = sum(len(_selected(s.sample_paths, options.samples_glob)) for s in scenes)
    if options.limit is not None:
        total = min(total, int(options.limit))
    if total == 0:
        raise ReplayError(f"no samples selected in {[str(d) for d in scene_dirs]}"
                          + (f" with --samples {options.samples_glob!r}" if options.samples_glob else ''))

    typestore = jazzy_typestore()
    make = _Messages(typestore)
    range_maps: dict[Path, object] = {}
    writer = None
    ok = False
    try:
        if options.altitude == 'range':
            # A scene whose DSM cannot be read fails the job here, not every one of its samples.
            for scene in scenes:
                try:
                    range_maps[scene.folder] = _open_range_map(scene, options.map_mode)
                except (ValueError, OSError) as e:
                    raise ReplayError(f"--altitude range needs the {options.map_mode!r} DSM of "
                                      f"{scene.folder}: {e}") from None
        try:
            w = Writer(out, version=options.bag_version, storage_plugin=StoragePlugin.MCAP)
            w.open()
        except (WriterError, OSError) as e:
            raise ReplayError(f"cannot create the bag {out}: {e}") from None
        writer = w   # from here on the folder is ours to remove on failure
        conns = {topic: writer.add_connection(topic, msgtype, typestore=typestore,
                                              offered_qos_profiles=[_qos(latched, 1 if latched else 10)])
                 for topic, msgtype, latched in _topics(options)}
        counts = {topic: 0 for topic in conns}

        def put(topic: str, stamp: int, msg):
            writer.write(conns[topic], stamp, typestore.serialize_cdr(msg, msg.__msgtype__))
            counts[topic] += 1

        bar = _progress(total, options.progress)
        try:
            for scene, path, item in _iter_scene_samples(scenes, options):
                if bar is not None:
                    bar.update(1)
                if isinstance(item, AnyVisLocFormatError):
                    _skip(report, path, str(item))
                    continue
                sample: Sample = item
                stamp = _stamp(options.start_time_ns, len(report.written), options.rate_hz)
                anchor, _ = anchors[scene.folder]
                try:
                    st = sample_state(sample, stamp, anchor, mount, options.noise, rng, options.altitude,
                                      range_maps.get(scene.folder))
                    # Build every message before writing any, so a bad sample leaves no half frame.
                    msgs = [
                        (itf.TOPIC_IMAGE_RAW, make.image(stamp, sample.image)) if options.raw else
                        (itf.TOPIC_IMAGE_COMPRESSED, make.compressed(stamp, sample.image, options.jpeg_quality)),
                        (itf.TOPIC_CAMERA_INFO, make.camera_info(stamp, sample.camera)),
                        (itf.TOPIC_IMU, make.imu(st)),
                        (itf.TOPIC_ALTITUDE, make.altitude_range(st) if options.altitude == 'range'
                         else make.altitude_point(st)),
                        (itf.TOPIC_GT_POSE, make.gt_pose(st)),
                        (itf.TOPIC_GT_FIX, make.gt_fix(st)),
                    ]
                except (ValueError, ProjError) as e:   # AnyVisLocFormatError, GeoAnchorError are ValueErrors
                    _skip(report, path, f"{type(e).__name__}: {e}")
                    continue
                if options.altitude == 'range' and not math.isfinite(st.altitude):
                    log.warning("%s: no DSM height under the camera; /altitude range is NaN", path)
                for topic, msg in msgs:
                    put(topic, stamp, msg)
                report.written.append(WrittenSample(sample.sample_id, sample.scene_id, stamp))
                del sample, item, msgs  # stream: nothing of a sample outlives its loop turn
                if options.limit is not None and len(report.written) >= options.limit:
                    break
        finally:
            if bar is not None:
                bar.close()

        if not report.written:
            raise ReplayError(f"no sample could be written; skipped: "
                              + '; '.join(f"{s.path}: {s.reason}" for s in report.skipped[:5]))
        info = replay_info(report, options)
        put(TOPIC_REPLAY_INFO, report.written[0].stamp_ns, make.string(json.dumps(info, sort_keys=True)))
        compact = {k: v for k, v in info.items() if k != 'samples'}
        writer.set_custom_data(METADATA_KEY, json.dumps(compact, sort_keys=True))
        report.message_counts = dict(counts)
        writer.close()
        ok = True
    finally:
        for m in range_maps.values():
            m.close()
        if not ok and writer is not None:
            writer.abort()
            shutil.rmtree(out, ignore_errors=True)
    return report


def replay_info(report: ReplayReport, options: ReplayOptions) -> dict:
    """The JSON of the info topic."""
    placeholders = [s for s in report.scenes if s.anchor_is_placeholder]
    return {
        'format': INFO_FORMAT,
        'tool': 'anyvisloc replay',
        'scenes': [asdict(s) for s in report.scenes],
        'placeholder_anchor': placeholders[0].anchor if placeholders else None,
        'placeholder_anchor_scenes': [s.scene_id for s in placeholders],
        'options': options.to_json(),
        'noise': asdict(options.noise),
        'frames': {'camera': itf.FRAME_CAMERA, 'imu': itf.FRAME_BASE, 'ground_truth': itf.FRAME_MAP},
        'attitude': 'Imu orientation = base_link in true-north ENU; camera = true_to_grid(convergence) @ '
                    'R_imu @ mount (anyvisloc_ros.interfaces.imu_to_camera_R)',
        'altitude': ('Range: height above the DSM under the camera' if options.altitude == 'range'
                     else 'PointStamped: point.z = camera height above the map datum, x/y NaN'),
        'samples': [asdict(s) for s in report.written],
        'written': len(report.written),
        'skipped': [asdict(s) for s in report.skipped],
    }


def _skip(report: ReplayReport, path: Path, reason: str):
    log.warning("skipping sample %s: %s", path, reason)
    report.skipped.append(SkippedSample(str(path), reason))


def _progress(total: int, enabled: bool):
    if not enabled:
        return None
    from tqdm import tqdm
    return tqdm(total=total, unit='sample', desc='replay', file=sys.stderr)


def _remove_bag(path: Path):
    """Remove an existing bag folder, refusing anything that does not look like one."""
    if path.is_file():
        raise ReplayError(f"{path} is a file, not a bag folder; not overwriting it")
    entries = list(path.iterdir())
    foreign = [e.name for e in entries if not (e.name == 'metadata.yaml' or e.suffix in ('.mcap', '.db3', '.zstd'))]
    if foreign:
        raise ReplayError(f"{path} does not look like a bag folder (it holds {foreign[:5]}); not overwriting it")
    shutil.rmtree(path)


# ---------------------------------------------------------------------------------------------
# CLI
# ---------------------------------------------------------------------------------------------

def _start_time(text: str) -> int:
    try:
        ns = int(Decimal(text) * 10**9)
    except InvalidOperation:
        raise argparse.ArgumentTypeError(f"start time must be seconds since the epoch, got {text!r}") from None
    if ns < 0:
        raise argparse.ArgumentTypeError(f"start time must be >= 0, got {text!r}")
    return ns


def configure(parser: argparse.ArgumentParser) -> None:
    parser.description = ("Convert AnyVisLoc scenes to a rosbag2 MCAP bag (images, CameraInfo, Imu attitude, "
                          "altitude, ground-truth pose and fix).")
    parser.add_argument('scenes', nargs='+', metavar='SCENE_OR_ROOT',
                        help='scene folder(s), roots of several, or views folders with a source.json '
                             '(anyvisloc synth --from-scene)')
    parser.add_argument('-o', '--output', required=True, metavar='BAG', help='bag folder to create')
    parser.add_argument('--overwrite', action='store_true', help='replace an existing bag folder')
    parser.add_argument('--raw', action='store_true', help=f'write {itf.TOPIC_IMAGE_RAW} (rgb8) instead of JPEG')
    parser.add_argument('--jpeg-quality', type=int, default=90, help='JPEG quality 1..100 (default 90)')
    parser.add_argument('--altitude', choices=ALTITUDE_FORMS, default='datum',
                        help="datum: PointStamped z above the map datum (default); "
                             "range: Range, height above the DSM")
    parser.add_argument('--map-mode', default='aerial', help="map mode whose DSM --altitude range uses (default aerial)")
    parser.add_argument('--rate', type=float, default=2.0, help='samples per second of bag time (default 2)')
    parser.add_argument('--start-time', type=_start_time, default=DEFAULT_START_TIME_NS, metavar='SECONDS',
                        help='stamp of the first sample, seconds since the epoch (default 1700000000)')
    parser.add_argument('--noise-yaw', type=float, default=0.0, metavar='DEG', help='yaw prior noise sigma (deg)')
    parser.add_argument('--noise-pitch', type=float, default=0.0, metavar='DEG', help='tilt prior noise sigma (deg)')
    parser.add_argument('--noise-alt', type=float, default=0.0, metavar='M', help='altitude prior noise sigma (m)')
    parser.add_argument('--seed', type=int, default=0, help='noise seed (default 0)')
    parser.add_argument('--placeholder-anchor', default=DEFAULT_PLACEHOLDER_ANCHOR, metavar='CRS,E,N[,H]',
                        help=f'anchor for scenes without a geo block (default {DEFAULT_PLACEHOLDER_ANCHOR}); '
                             f'recorded in {TOPIC_REPLAY_INFO}')
    parser.add_argument('--mount-rpy', type=float, nargs=3, default=list(itf.DEFAULT_MOUNT_RPY_DEG),
                        metavar=('ROLL', 'PITCH', 'YAW'),
                        help='base_link -> camera optical rotation, degrees (default REP-103 -90 0 -90)')
    parser.add_argument('--limit', type=int, default=None, metavar='N', help='write at most N samples')
    parser.add_argument('--samples', default=None, metavar='GLOB',
                        help="only samples whose file stem matches, e.g. 'L01_00*'")
    parser.add_argument('--bag-version', type=int, choices=(8, 9), default=9,
                        help='rosbag2 metadata version: 9 for Jazzy (default), 8 for Iron')
    parser.add_argument('--no-progress', action='store_true', help='no progress bar')


def run(args) -> int:
    logging.basicConfig(level=logging.INFO, format='%(levelname)s %(name)s: %(message)s')
    try:
        options = ReplayOptions(
            raw=args.raw, jpeg_quality=args.jpeg_quality, altitude=args.altitude, rate_hz=args.rate,
            start_time_ns=args.start_time,
            noise=PriorNoise(args.noise_yaw, args.noise_pitch, args.noise_alt, args.seed),
            placeholder_anchor=args.placeholder_anchor, mount_rpy_deg=tuple(args.mount_rpy),
            map_mode=args.map_mode, limit=args.limit, samples_glob=args.samples,
            bag_version=args.bag_version, progress=not args.no_progress)
        report = replay(args.scenes, args.output, options, overwrite=args.overwrite)
    except ReplayError as e:
        print(f"anyvisloc replay: {e}", file=sys.stderr)
        return 2
    skipped = f", skipped {len(report.skipped)}" if report.skipped else ''
    print(f"wrote {report.bag}: {len(report.written)} samples{skipped}")
    for s in report.skipped:
        print(f"  skipped {s.path}: {s.reason}")
    return 0
