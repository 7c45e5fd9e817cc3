"""The replayer's options, its report, and the placeholder anchor (``anyvisloc replay``)."""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from pathlib import Path

from anyvisloc_ros import interfaces as itf
from anyvisloc_ros.core.geo import GeoAnchor, GeoAnchorError
from anyvisloc_ros.data.priors import PriorNoise
from anyvisloc_ros.errors import ReplayError
from anyvisloc_ros.interfaces import AltitudeRef

#: 2023-11-14T22:13:20Z: a fixed epoch, so that the same inputs give the same stamps and messages.
DEFAULT_START_TIME_NS = 1_700_000_000 * 10**9
DEFAULT_PLACEHOLDER_ANCHOR = 'EPSG:32633,500000,5000000'


# ---------------------------------------------------------------------------------------------
# options and results
# ---------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class ReplayOptions:
    raw: bool = False                        # sensor_msgs/Image rgb8 instead of JPEG
    jpeg_quality: int = 90
    altitude: AltitudeRef = AltitudeRef.DATUM   # DATUM (PointStamped) or AGL (Range)
    rate_hz: float = 2.0
    start_time_ns: int = DEFAULT_START_TIME_NS
    noise: PriorNoise = field(default_factory=PriorNoise)
    placeholder_anchor: str = DEFAULT_PLACEHOLDER_ANCHOR   # used where a scene has no geo block
    mount_rpy_deg: tuple[float, float, float] = itf.DEFAULT_MOUNT_RPY_DEG
    map_mode: str = 'aerial'                 # whose DSM the AGL altitude is measured against
    limit: int | None = None                 # at most this many samples written
    samples_glob: str | None = None          # fnmatch on the sample file stem, e.g. 'L01_00*'
    bag_version: int = 9                     # rosbag2 metadata version (9 = Jazzy)
    progress: bool = True

    def __post_init__(self):
        try:
            object.__setattr__(self, 'altitude', AltitudeRef.parse(self.altitude, 'altitude'))
        except ValueError as e:
            raise ReplayError(str(e)) from None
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
        d['altitude'] = self.altitude.value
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
