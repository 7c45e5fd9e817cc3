"""The replayer's library: AnyVisLoc scenes -> a rosbag2 folder (``metadata.yaml`` + one ``.mcap``).

The bag is written with ``rosbags`` (ROS 2 Jazzy typestore, CDR messages, ``ros2msg`` schemas
embedded), so ``ros2 bag play`` and Foxglove read it as recorded.  Topics, frames and the attitude
convention are those of :mod:`anyvisloc_ros.interfaces`; per sample (all with one header stamp):

* the image: ``/camera/image_raw/compressed`` (JPEG) or ``/camera/image_raw`` (rgb8, ``--raw``);
* ``/camera/camera_info``: K, D, size, ``R = I``, ``P = [K | 0]``;
* ``/imu/data``: the camera attitude as the IMU (``base_link``) orientation in *true*-north ENU
  (:func:`~anyvisloc_ros.interfaces.camera_R_to_imu` with the mount and the grid convergence);
  angular velocity and linear acceleration are marked "not provided" (REP-145: covariance[0] = -1);
* ``/altitude``: ``PointStamped`` (``datum``: z above the map datum, x/y NaN) or ``Range`` (``agl``:
  height above the DSM under the camera);
* ``/ground_truth/pose`` (map frame) and ``/ground_truth/fix`` (WGS84 through the scene's anchor, or
  a placeholder anchor, which the info topic then says).

``/anyvisloc/replay_info`` (``std_msgs/String``, JSON, transient-local) holds what the bag was made
from: scenes, anchors, options, noise, the written samples and the skipped ones.  It is stamped with
the first sample's stamp but written when the bag is closed, so that it is complete (MCAP readers
order messages by log time through the chunk index).  A compact copy goes into ``metadata.yaml``'s
``custom_data``.

Options and the report are in :mod:`~anyvisloc_ros.tools.replay.options`, the per-sample
messages in :mod:`~anyvisloc_ros.tools.replay.messages`; this module writes the bag, and
:mod:`~anyvisloc_ros.tools.replay.cli` is the ``anyvisloc replay`` command over it (the demo and the
tests call :func:`replay` from here, so that no command module is another's library).

A flight scene (``anyvisloc synth --flight``: a ``flight.json`` beside the samples) is written at
the flight's own frame times instead of ``--rate``, with the flight's sensor errors in
``/imu/data`` and ``/altitude``; its camera-loss frames have no sample, so the bag has no message
at those times, and the info topic's ``flight`` block holds the rate, the segments and the sensor
model (docs/design.md, Flights).  A flight replays alone (no other scene in the same bag).

Prior noise (``--noise-yaw/--noise-pitch/--noise-alt``) goes into ``/imu/data`` and ``/altitude``
only; ground truth stays exact.  Samples are streamed (read one, write it, drop it), so memory stays
flat on scenes of any size; a bad sample is logged, listed in the info topic and skipped.
"""
from __future__ import annotations

import fnmatch
import json
import logging
import math
import shutil
import sys
from collections.abc import Iterator, Sequence
from dataclasses import asdict
from pathlib import Path

import numpy as np
from pyproj.exceptions import ProjError

from anyvisloc_ros import interfaces as itf
from anyvisloc_ros.core.geo import GeoAnchor
from anyvisloc_ros.data.anyvisloc import AnyVisLocFormatError, Sample, Scene, find_scenes, iter_samples, open_scene
from anyvisloc_ros.data.maps import open_anyvisloc
from anyvisloc_ros.data.synthetic.flight_record import FLIGHT_FILE, FlightRecord, read_flight_json
from anyvisloc_ros.interfaces import AltitudeRef
from anyvisloc_ros.tools.common.bagio import TOPIC_REPLAY_INFO
from anyvisloc_ros.tools.replay.messages import (MSG_CAMERA_INFO, MSG_COMPRESSED, MSG_FIX, MSG_IMAGE, MSG_IMU,
                                                 MSG_POINT, MSG_POSE, MSG_RANGE, MSG_STRING, BagMessages,
                                                 jazzy_typestore, qos, sample_state)
from anyvisloc_ros.tools.replay.options import (PriorNoise, ReplayError, ReplayOptions, ReplayReport, SceneInfo,
                                                SkippedSample, WrittenSample, parse_anchor)

__all__ = ['TOPIC_REPLAY_INFO', 'PriorNoise', 'ReplayError', 'ReplayOptions', 'ReplayReport', 'replay',
           'replay_info', 'resolve_scenes']

log = logging.getLogger(__name__)

#: Custom-data key of ``metadata.yaml`` that holds the compact replay info (JSON).
METADATA_KEY = 'anyvisloc.replay_info'
INFO_FORMAT = 'anyvisloc-replay-info/1'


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
    # Only DSM heights are read: a huge threshold keeps the ortho lazy (never decoded).
    return open_anyvisloc(scene.reference.path, mode=mode, memmap_threshold_px=2**62)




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


def _flight_of(scenes) -> FlightRecord | None:
    """The flight record of a flight scene (which must be the only scene), else None."""
    found = [(s, s.folder / FLIGHT_FILE) for s in scenes if (s.folder / FLIGHT_FILE).is_file()]
    if not found:
        return None
    if len(scenes) > 1:
        raise ReplayError(f"{found[0][1]}: a flight replays alone, not with {len(scenes) - 1} other scene(s)")
    try:
        return read_flight_json(found[0][1])
    except AnyVisLocFormatError as e:
        raise ReplayError(str(e)) from None


def _topics(options: ReplayOptions) -> list[tuple[str, str, bool]]:
    image = (itf.TOPIC_IMAGE_RAW, MSG_IMAGE) if options.raw else (itf.TOPIC_IMAGE_COMPRESSED, MSG_COMPRESSED)
    alt = MSG_RANGE if options.altitude is AltitudeRef.AGL else MSG_POINT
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
    flight = _flight_of(scenes)
    frames = flight.by_sample() if flight is not None else {}
    if flight is not None:
        log.info("flight scene: frames at the flight's own times (%g Hz); --rate is not used", flight.rate_hz)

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
    make = BagMessages(typestore)
    range_maps: dict[Path, object] = {}
    writer = None
    ok = False
    try:
        if options.altitude is AltitudeRef.AGL:
            # A scene whose DSM cannot be read fails the job here, not every one of its samples.
            for scene in scenes:
                try:
                    range_maps[scene.folder] = _open_range_map(scene, options.map_mode)
                except (ValueError, OSError) as e:
                    raise ReplayError(f"--altitude agl needs the {options.map_mode!r} DSM of "
                                      f"{scene.folder}: {e}") from None
        try:
            w = Writer(out, version=options.bag_version, storage_plugin=StoragePlugin.MCAP)
            w.open()
        except (WriterError, OSError) as e:
            raise ReplayError(f"cannot create the bag {out}: {e}") from None
        writer = w   # from here on the folder is ours to remove on failure
        conns = {topic: writer.add_connection(topic, msgtype, typestore=typestore,
                                              offered_qos_profiles=[qos(latched, 1 if latched else 10)])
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
                frame = frames.get(sample.sample_id)
                if flight is not None and frame is None:
                    _skip(report, path, f"sample {sample.sample_id} is not a frame of {FLIGHT_FILE}")
                    continue
                stamp = (_stamp(options.start_time_ns, len(report.written), options.rate_hz) if frame is None
                         else int(options.start_time_ns) + int(round(frame.t * 1e9)))
                anchor, _ = anchors[scene.folder]
                try:
                    st = sample_state(sample, stamp, anchor, mount, options.noise, rng, options.altitude,
                                      range_maps.get(scene.folder),
                                      None if frame is None else (frame, flight.sensor))
                    # Build every message before writing any, so a bad sample leaves no half frame.
                    msgs = [
                        (itf.TOPIC_IMAGE_RAW, make.image(stamp, sample.image)) if options.raw else
                        (itf.TOPIC_IMAGE_COMPRESSED, make.compressed(stamp, sample.image, options.jpeg_quality)),
                        (itf.TOPIC_CAMERA_INFO, make.camera_info(stamp, sample.camera)),
                        (itf.TOPIC_IMU, make.imu(st)),
                        (itf.TOPIC_ALTITUDE, make.altitude(st, options.altitude)),
                        (itf.TOPIC_GT_POSE, make.gt_pose(st)),
                        (itf.TOPIC_GT_FIX, make.gt_fix(st)),
                    ]
                except (ValueError, ProjError) as e:   # AnyVisLocFormatError, GeoAnchorError are ValueErrors
                    _skip(report, path, f"{type(e).__name__}: {e}")
                    continue
                if options.altitude is AltitudeRef.AGL and not math.isfinite(st.altitude):
                    log.warning("%s: no DSM height under the camera; /altitude agl is NaN", path)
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
            raise ReplayError("no sample could be written; skipped: "
                              + '; '.join(f"{s.path}: {s.reason}" for s in report.skipped[:5]))
        info = replay_info(report, options, flight)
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


def replay_info(report: ReplayReport, options: ReplayOptions, flight: FlightRecord | None = None) -> dict:
    """The JSON of the info topic (with a ``flight`` block for a flight scene: its times are
    seconds after ``start_time_ns``)."""
    placeholders = [s for s in report.scenes if s.anchor_is_placeholder]
    info = {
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
        'altitude': ('Range: height above the DSM under the camera' if options.altitude is AltitudeRef.AGL
                     else 'PointStamped: point.z = camera height above the map datum, x/y NaN'),
        'samples': [asdict(s) for s in report.written],
        'written': len(report.written),
        'skipped': [asdict(s) for s in report.skipped],
    }
    if flight is not None:
        info['flight'] = {**flight.summary(), 'start_time_ns': int(options.start_time_ns)}
    return info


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
