"""A flight's sensor model and its ``flight.json`` (docs/design.md, Flights).

The sensor model is what the bag's ``/imu/data`` and ``/altitude`` carry instead of the truth: a
level error (white noise about the east and north axes), a heading error (a fixed bias that drifts
as a random walk, plus white noise), and a barometric altitude error (a bias that drifts, plus
noise).  The errors are drawn once, per frame, when the flight is made and written into
``flight.json``, so the replayer applies exactly what the record says.

``flight.json`` sits beside the frames' sample NPZs: the rate, every frame's time and sample id
(``image: false`` for a camera-loss frame, which has no sample), the segments, the flight spec and
the sensor model.
"""
from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, fields
from pathlib import Path

import numpy as np

from ...errors import AnyVisLocFormatError
from .flight import Flight, Segment

FLIGHT_FILE = 'flight.json'
FLIGHT_FORMAT = 'anyvisloc-flight/1'


@dataclass(frozen=True)
class SensorModel:
    level_sigma_deg: float = 0.3          # roll/pitch noise of the attitude, per frame
    heading_bias_deg: float = 15.0        # the heading error at t = 0
    heading_walk_deg: float = 0.05        # random-walk drift of the heading bias, deg / sqrt(s)
    heading_sigma_deg: float = 1.0        # heading noise, per frame
    baro_bias_m: float = 5.0
    baro_walk_m: float = 0.05             # m / sqrt(s)
    baro_sigma_m: float = 0.3
    seed: int = 0

    def __post_init__(self):
        for f in fields(self):
            v = getattr(self, f.name)
            signed = f.name in ('heading_bias_deg', 'baro_bias_m', 'seed')
            if not (isinstance(v, (int, float)) and math.isfinite(v) and (signed or v >= 0)):
                raise ValueError(f"SensorModel.{f.name} must be a finite number{'' if signed else ' >= 0'}, got {v!r}")

    def draw(self, t: np.ndarray) -> SensorErrors:
        """The errors at the frame times ``t`` (s, increasing); deterministic for ``seed``."""
        t = np.asarray(t, dtype=np.float64)
        rng = np.random.default_rng([int(self.seed), 7])
        n = len(t)
        dt = np.diff(t, prepend=t[:1] if n else t)
        level = rng.standard_normal((n, 2)) * self.level_sigma_deg
        walk_h = np.cumsum(rng.standard_normal(n) * np.sqrt(dt)) * self.heading_walk_deg
        heading = self.heading_bias_deg + walk_h + rng.standard_normal(n) * self.heading_sigma_deg
        walk_b = np.cumsum(rng.standard_normal(n) * np.sqrt(dt)) * self.baro_walk_m
        baro = self.baro_bias_m + walk_b + rng.standard_normal(n) * self.baro_sigma_m
        return SensorErrors(level_deg=level, heading_deg=heading, baro_m=baro)


@dataclass(frozen=True)
class SensorErrors:
    level_deg: np.ndarray      # (n, 2): rotation about the map's east (x) and north (y) axes
    heading_deg: np.ndarray    # (n,): clockwise, as a compass reads it
    baro_m: np.ndarray         # (n,): added to the true height


def _rot(axis: int, deg: float) -> np.ndarray:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    i, j = [(1, 2), (2, 0), (0, 1)][axis]
    R = np.eye(3)
    R[i, i], R[i, j], R[j, i], R[j, j] = c, -s, s, c
    return R


def apply_attitude_error(R_wc: np.ndarray, level_deg, heading_deg: float) -> np.ndarray:
    """The attitude an IMU with these errors reports for the true camera rotation ``R_wc``: a level
    error about the map's fixed east and north axes, then the heading turned clockwise by ``heading_deg``."""
    err = _rot(2, -float(heading_deg)) @ _rot(1, float(level_deg[1])) @ _rot(0, float(level_deg[0]))
    return err @ np.asarray(R_wc, dtype=np.float64)


# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class FlightFrame:
    t: float
    sample_id: str
    image: bool                     # False: camera loss, no sample written
    level_error_deg: tuple[float, float]
    heading_error_deg: float
    baro_error_m: float


@dataclass(frozen=True)
class FlightRecord:
    """``flight.json`` read back."""

    rate_hz: float
    duration_s: float
    frames: tuple[FlightFrame, ...]
    segments: tuple[Segment, ...]
    sensor: SensorModel
    spec: dict

    def by_sample(self) -> dict[str, FlightFrame]:
        return {f.sample_id: f for f in self.frames}

    def summary(self) -> dict:
        """What the bag's info topic records of the flight (no per-frame lists but the times)."""
        return {'format': FLIGHT_FORMAT, 'rate_hz': self.rate_hz, 'duration_s': self.duration_s,
                'frames': len(self.frames), 'camera_loss_frames': sum(not f.image for f in self.frames),
                'segments': [s.to_json() for s in self.segments], 'sensor': asdict(self.sensor),
                'pattern': self.spec.get('pattern')}


def sample_ids(flight: Flight, scene_id: str) -> list[str]:
    width = max(4, len(str(flight.n)))
    return [f"{scene_id}_{i + 1:0{width}d}" for i in range(flight.n)]


def write_flight_json(path: Path, flight: Flight, scene_id: str, sensor: SensorModel) -> Path:
    err = sensor.draw(flight.t)
    on = flight.camera_on
    frames = []
    for i, sid in enumerate(sample_ids(flight, scene_id)):
        frames.append({'t': round(float(flight.t[i]), 6), 'sample_id': sid, 'image': bool(on[i]),
                       'segments': [s.kind for s in flight.segments if s.covers(flight.t[i]) or
                                    (s.kind == 'kidnap' and i > 0 and flight.t[i - 1] < s.t0 <= flight.t[i])],
                       'height_m': round(float(flight.height_m[i]), 3),
                       'speed_mps': round(float(flight.speed_mps[i]), 3),
                       'level_error_deg': [float(v) for v in err.level_deg[i]],
                       'heading_error_deg': float(err.heading_deg[i]), 'baro_error_m': float(err.baro_m[i])})
    spec = flight.spec.to_json()
    spec.pop('segments')
    body = {'format': FLIGHT_FORMAT, 'rate_hz': flight.spec.rate_hz, 'duration_s': flight.spec.duration_s,
            'segments': [s.to_json() for s in flight.segments], 'water_xy': flight.water_xy,
            'spec': spec, 'sensor': asdict(sensor)}
    return _dump(Path(path), body, frames)


def _dump(path: Path, body: dict, frames: list) -> Path:
    # one frame a line: the file stays readable at thousands of frames
    head = json.dumps(body, indent=1)[:-2]
    lines = ',\n'.join('  ' + json.dumps(f) for f in frames)
    path.write_text(f"{head},\n \"frames\": [\n{lines}\n ]\n}}\n")
    return path


def read_flight_json(path: Path) -> FlightRecord:
    """``flight.json`` -> :class:`FlightRecord`; a malformed file raises :class:`AnyVisLocFormatError`
    naming the file and the field."""
    path = Path(path)
    try:
        body = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, ValueError) as e:
        raise AnyVisLocFormatError(path, None, f"not a readable JSON file: {e}") from None
    if not isinstance(body, dict) or body.get('format') != FLIGHT_FORMAT:
        raise AnyVisLocFormatError(path, 'format', f"must be {FLIGHT_FORMAT!r}")
    field_name = 'rate_hz'
    try:
        rate, duration = float(body['rate_hz']), float(body['duration_s'])
        if not (rate > 0 and duration > 0):
            raise ValueError("rate_hz and duration_s must be > 0")
        field_name = 'segments'
        segs = tuple(Segment(str(s['kind']), float(s['t0']), float(s['t1'])) for s in body['segments'])
        field_name = 'sensor'
        sensor = SensorModel(**body['sensor'])
        field_name = 'frames'
        frames = tuple(FlightFrame(float(f['t']), str(f['sample_id']), bool(f['image']),
                                   (float(f['level_error_deg'][0]), float(f['level_error_deg'][1])),
                                   float(f['heading_error_deg']), float(f['baro_error_m'])) for f in body['frames'])
        times = [f.t for f in frames]
        if any(b <= a for a, b in zip(times, times[1:])):
            raise ValueError("frame times must increase")
        spec = dict(body.get('spec') or {})
    except (KeyError, TypeError, ValueError, IndexError) as e:
        raise AnyVisLocFormatError(path, field_name, f"{type(e).__name__}: {e}") from None
    return FlightRecord(rate_hz=rate, duration_s=duration, frames=frames, segments=segs, sensor=sensor, spec=spec)


def rebias_flight_json(src: Path, dst: Path, heading_bias_deg: float) -> Path:
    """``src``'s ``flight.json`` written to ``dst`` with another heading bias at t = 0: every
    frame's heading error moves by the difference, so the drift and the noise stay the frame's
    own and only the compass's bias changes (the same flight flown with another compass)."""
    if not math.isfinite(heading_bias_deg):
        raise ValueError(f"heading bias must be finite, got {heading_bias_deg!r}")
    record = read_flight_json(src)     # validates the file first
    body = json.loads(Path(src).read_text())
    shift = float(heading_bias_deg) - record.sensor.heading_bias_deg
    body['sensor']['heading_bias_deg'] = float(heading_bias_deg)
    for f in body['frames']:
        f['heading_error_deg'] = float(f['heading_error_deg']) + shift
    frames = body.pop('frames')
    return _dump(Path(dst), body, frames)


__all__ = ['FLIGHT_FILE', 'FLIGHT_FORMAT', 'FlightFrame', 'FlightRecord', 'SensorErrors',
           'SensorModel', 'apply_attitude_error', 'read_flight_json', 'rebias_flight_json', 'sample_ids',
           'write_flight_json']
