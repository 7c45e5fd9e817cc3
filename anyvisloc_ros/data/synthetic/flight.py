"""Continuous UAV trajectories over a map (``anyvisloc synth --flight``): docs/design.md, Flights.

A point-mass drone flies a pattern (``survey`` lanes, an ``orbit``, a back-and-forth ``corridor``,
a random ``wander``) with bounded acceleration, turn rate, climb rate and gimbal pitch rate, so
that consecutive frames are what a camera at ``rate_hz`` sees, not independent draws.  Speed,
height above ground and gimbal pitch follow targets redrawn every few seconds.  Segments change
the flight on purpose: ``camera_loss`` (no image), ``horizon`` (gimbal up near the horizon),
``water`` (the drone heads for a water point and circles over it), ``kidnap`` (the drone is
teleported: the trajectory jumps).  Pure numpy, deterministic from ``FlightSpec.seed``.
"""
from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from .ranges import min_max

PATTERNS = ('survey', 'orbit', 'corridor', 'wander')
SEGMENT_KINDS = ('camera_loss', 'horizon', 'water', 'kidnap')
#: a segment's length when ``KIND@T0`` gives none (a kidnap is an instant)
DEFAULT_SEGMENT_S = 5.0
_STEP_HZ = 50.0                 # integration steps per second (a whole multiple of the camera rate)
_CAPTURE_M = 25.0               # a waypoint counts as reached this close
_WATER_CIRCLE_M = 30.0          # radius of the circle flown over a water point
_HEADING_GAIN = 1.0             # turn rate command per radian of heading error, 1/s
_TURN_LAG_S = 1.0               # time constant of the turn rate (and so of the bank angle)


@dataclass(frozen=True)
class Segment:
    kind: str
    t0: float
    t1: float                   # == t0 for a kidnap

    def __post_init__(self):
        if self.kind not in SEGMENT_KINDS:
            raise ValueError(f"segment kind must be one of {', '.join(SEGMENT_KINDS)}, got {self.kind!r}")
        if not (math.isfinite(self.t0) and math.isfinite(self.t1) and 0.0 <= self.t0 <= self.t1):
            raise ValueError(f"segment {self.kind}: need 0 <= t0 <= t1, got t0={self.t0!r}, t1={self.t1!r}")
        if self.kind == 'kidnap' and self.t1 != self.t0:
            raise ValueError(f"a kidnap is an instant: t1 must equal t0, got {self.t0!r}..{self.t1!r}")

    def covers(self, t) -> np.ndarray:
        t = np.asarray(t, dtype=np.float64)
        return (t >= self.t0) & (t < self.t1)

    def to_json(self) -> dict:
        return {'kind': self.kind, 't0': float(self.t0), 't1': float(self.t1)}


def parse_segments(text: str) -> tuple[Segment, ...]:
    """``'kidnap@30,camera_loss@50:5'`` -> segments (``KIND@T0[:SECONDS]``, comma-separated)."""
    out = []
    for part in (p.strip() for p in str(text).split(',')):
        if not part:
            continue
        kind, at, when = part.partition('@')
        if not at:
            raise ValueError(f"segment {part!r}: expected KIND@T0[:SECONDS], e.g. camera_loss@50:5")
        t0_text, colon, length_text = when.partition(':')
        try:
            t0 = float(t0_text)
            length = float(length_text) if colon else (0.0 if kind == 'kidnap' else DEFAULT_SEGMENT_S)
        except ValueError:
            raise ValueError(f"segment {part!r}: T0 and SECONDS must be numbers") from None
        if kind == 'kidnap' and length != 0.0:
            raise ValueError(f"segment {part!r}: a kidnap is an instant (no :SECONDS)")
        if not length >= 0:
            raise ValueError(f"segment {part!r}: SECONDS must be >= 0")
        out.append(Segment(kind.strip(), t0, t0 + length))
    return tuple(sorted(out, key=lambda s: (s.t0, s.kind)))


@dataclass(frozen=True)
class FlightSpec:
    pattern: str = 'survey'
    duration_s: float = 60.0
    rate_hz: float = 10.0
    seed: int = 0
    speed_range: tuple[float, float] = (6.0, 14.0)           # m/s over ground
    altitude_range: tuple[float, float] = (60.0, 200.0)      # m above the (smoothed) ground
    pitch_range: tuple[float, float] = (55.0, 90.0)          # gimbal, from horizontal; 90 = nadir
    max_accel_mps2: float = 1.5
    max_turn_rate_dps: float = 20.0
    max_climb_mps: float = 2.5
    max_pitch_rate_dps: float = 15.0
    horizon_pitch_deg: float = 5.0                           # gimbal pitch in a ``horizon`` segment
    margin_frac: float = 0.15                                # the drone flies this far inside the map
    ground_smoothing_s: float = 4.0                          # altitude follows the terrain, not each roof
    segments: tuple[Segment, ...] = ()

    def __post_init__(self):
        if self.pattern not in PATTERNS:
            raise ValueError(f"FlightSpec.pattern must be one of {', '.join(PATTERNS)}, got {self.pattern!r}")
        for name in ('duration_s', 'rate_hz', 'max_accel_mps2', 'max_turn_rate_dps', 'max_climb_mps',
                     'max_pitch_rate_dps'):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"FlightSpec.{name} must be a positive number, got {v!r}")
        if self.rate_hz > _STEP_HZ:
            raise ValueError(f"FlightSpec.rate_hz must be <= {_STEP_HZ:g}, got {self.rate_hz!r}")
        for name, lo, hi in (('speed_range', 0.5, 60.0), ('altitude_range', 5.0, 1e4), ('pitch_range', 1.0, 90.0)):
            object.__setattr__(self, name, min_max(f'FlightSpec.{name}', getattr(self, name), lo, hi))
        if not -30.0 <= self.horizon_pitch_deg <= 90.0:
            raise ValueError(f"FlightSpec.horizon_pitch_deg must be in [-30, 90], got {self.horizon_pitch_deg!r}")
        if not (math.isfinite(self.ground_smoothing_s) and self.ground_smoothing_s >= 0):
            raise ValueError(f"FlightSpec.ground_smoothing_s must be >= 0, got {self.ground_smoothing_s!r}")
        if not 0.0 <= self.margin_frac < 0.5:
            raise ValueError(f"FlightSpec.margin_frac must be in [0, 0.5), got {self.margin_frac!r}")
        segs = tuple(self.segments)
        late = [s for s in segs if s.t0 >= self.duration_s]
        if late:
            raise ValueError(f"segment {late[0].kind}@{late[0].t0:g} starts after the flight ends "
                             f"({self.duration_s:g} s)")
        object.__setattr__(self, 'segments', segs)

    @property
    def n_frames(self) -> int:
        return int(math.floor(self.duration_s * self.rate_hz + 1e-9))

    def to_json(self) -> dict:
        d = {k: getattr(self, k) for k in ('pattern', 'duration_s', 'rate_hz', 'seed', 'max_accel_mps2',
                                            'max_turn_rate_dps', 'max_climb_mps', 'max_pitch_rate_dps',
                                            'horizon_pitch_deg', 'margin_frac', 'ground_smoothing_s')}
        d.update({k: list(getattr(self, k)) for k in ('speed_range', 'altitude_range', 'pitch_range')})
        d['segments'] = [s.to_json() for s in self.segments]
        return d


@dataclass(frozen=True)
class Flight:
    """The frames of a flight, in time order (arrays of length ``n``)."""

    spec: FlightSpec
    t: np.ndarray              # s from the start
    xy: np.ndarray             # (n, 2) camera position, map frame
    z: np.ndarray              # camera height, map datum
    height_m: np.ndarray       # above the smoothed ground (the height the drone holds)
    speed_mps: np.ndarray
    yaw_deg: np.ndarray        # heading of the optical axis, clockwise from north
    pitch_deg: np.ndarray      # optical axis to horizontal (90 = nadir)
    roll_deg: np.ndarray       # residual gimbal roll about the optical axis
    water_xy: tuple[float, float] | None = None   # the water point a ``water`` segment flies to
    segments: tuple[Segment, ...] = field(default=())

    @property
    def n(self) -> int:
        return len(self.t)

    def in_segment(self, kind: str) -> np.ndarray:
        """Per frame: inside a segment of this kind."""
        mask = np.zeros(self.n, dtype=bool)
        for s in self.segments:
            if s.kind == kind:
                mask |= s.covers(self.t)
        return mask

    @property
    def camera_on(self) -> np.ndarray:
        return ~self.in_segment('camera_loss')


def _wrap_pi(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


class _Guide:
    """Where the drone heads next, per pattern, inside the box ``(x0, y0, x1, y1)``."""

    def __init__(self, pattern: str, box, rng: np.random.Generator):
        self.pattern, self.box, self.rng = pattern, box, rng
        x0, y0, x1, y1 = box
        self.centre = np.array([(x0 + x1) / 2, (y0 + y1) / 2])
        self.size = min(x1 - x0, y1 - y0)
        self.k = 0
        if pattern == 'survey':
            n_lanes = max(2, int(round((y1 - y0) / max(self.size / 4, 1.0))) + 1)
            ys = np.linspace(y0, y1, n_lanes)
            pts = []
            for i, y in enumerate(ys):
                ends = [(x0, y), (x1, y)] if i % 2 == 0 else [(x1, y), (x0, y)]
                pts.extend(ends)
            self.points = np.array(pts + pts[::-1][1:-1])
        elif pattern == 'corridor':
            ang = rng.uniform(0, math.pi)
            d = np.array([math.cos(ang), math.sin(ang)])
            self.points = np.array([self.centre - 0.45 * self.size * d, self.centre + 0.45 * self.size * d])
        elif pattern == 'wander':
            self.points = np.array([self._random_point()])
        self.radius = 0.35 * self.size
        self.direction = 1.0 if rng.random() < 0.5 else -1.0

    def _random_point(self) -> np.ndarray:
        x0, y0, x1, y1 = self.box
        return np.array([self.rng.uniform(x0, x1), self.rng.uniform(y0, y1)])

    def start(self) -> tuple[np.ndarray, float]:
        """The starting position and heading (radians, clockwise from north)."""
        if self.pattern == 'orbit':
            a = self.rng.uniform(0, 2 * math.pi)
            p = self.centre + self.radius * np.array([math.cos(a), math.sin(a)])
            return p, self.rng.uniform(0, 2 * math.pi)
        if self.pattern == 'wander':
            return self._random_point(), self.rng.uniform(0, 2 * math.pi)
        p = self.points[0].copy()
        self.k = 1
        d = self.points[1] - p
        return p, math.atan2(d[0], d[1])

    def target(self, p: np.ndarray) -> np.ndarray:
        if self.pattern == 'orbit':
            return _circle_target(self.centre, self.radius, p, self.direction)
        if np.linalg.norm(self.points[self.k % len(self.points)] - p) < _CAPTURE_M:
            if self.pattern == 'wander':
                self.points = np.array([self._random_point()])
            else:
                self.k += 1
        return self.points[self.k % len(self.points)]


def _circle_target(centre: np.ndarray, radius: float, p: np.ndarray, direction: float) -> np.ndarray:
    # A point 30 degrees ahead on the circle: pure pursuit settles the drone onto it.
    a = math.atan2(p[1] - centre[1], p[0] - centre[0]) + direction * math.radians(30.0)
    return centre + radius * np.array([math.cos(a), math.sin(a)])


def _smooth_pieces(values: np.ndarray, breaks: np.ndarray, sigma_steps: float) -> np.ndarray:
    """Gaussian smoothing of ``values``, separately on each piece between the break indices."""
    if sigma_steps <= 0:
        return values.copy()
    half = int(3 * sigma_steps) + 1
    kern = np.exp(-0.5 * (np.arange(-half, half + 1) / sigma_steps) ** 2)
    kern /= kern.sum()
    out = np.empty_like(values)
    edges = [0, *[int(b) for b in breaks], len(values)]
    for a, b in zip(edges[:-1], edges[1:]):
        if b <= a:
            continue
        piece = np.pad(values[a:b], half, mode='edge')
        out[a:b] = np.convolve(piece, kern, mode='valid')
    return out


def fly(spec: FlightSpec, bounds, ground: Callable[[np.ndarray], np.ndarray],
        water_xy: tuple[float, float] | None = None) -> Flight:
    """Fly ``spec`` over the map ``bounds`` ``(xmin, ymin, xmax, ymax)``; ``ground((n, 2)) -> (n,)``
    is the surface height (the DSM), NaN off the map.  ``water_xy`` is needed for a ``water`` segment."""
    if any(s.kind == 'water' for s in spec.segments) and water_xy is None:
        raise ValueError("a water segment needs a water point (water_xy): this map has none known")
    rng = np.random.default_rng(int(spec.seed))
    xmin, ymin, xmax, ymax = (float(v) for v in bounds)
    m = spec.margin_frac * min(xmax - xmin, ymax - ymin)
    box = (xmin + m, ymin + m, xmax - m, ymax - m)
    guide = _Guide(spec.pattern, box, rng)
    steps_per_frame = int(math.ceil(_STEP_HZ / spec.rate_hz))
    dt = 1.0 / (spec.rate_hz * steps_per_frame)
    n_steps = spec.n_frames * steps_per_frame
    water = None if water_xy is None else np.asarray(water_xy, dtype=np.float64)

    p, psi = guide.start()
    v = float(np.mean(spec.speed_range))
    h = float(np.mean(spec.altitude_range))
    pitch = float(spec.pitch_range[1])
    omega = 0.0
    targets = {'v': (v, 0.0), 'h': (h, 0.0), 'pitch': (pitch, 0.0)}    # (value, time of the next draw)
    draws = {'v': (spec.speed_range, (6.0, 14.0)), 'h': (spec.altitude_range, (10.0, 20.0)),
             'pitch': (spec.pitch_range, (8.0, 15.0))}
    kidnaps = sorted(s.t0 for s in spec.segments if s.kind == 'kidnap')
    rows = np.empty((n_steps, 7))     # x, y, speed, heading, pitch, height, bank
    breaks = []
    for i in range(n_steps):
        t = i * dt
        while kidnaps and kidnaps[0] <= t:
            kidnaps.pop(0)
            p = _kidnap_point(rng, box, p)
            psi = rng.uniform(0, 2 * math.pi)
            breaks.append(i)
        for key, (rng_vals, (lo, hi)) in draws.items():
            _, due = targets[key]
            if t >= due:
                targets[key] = (rng.uniform(*rng_vals), t + rng.uniform(lo, hi))
        # the state at t, then one step on
        rows[i] = (p[0], p[1], v, math.degrees(psi), pitch, h, math.degrees(math.atan2(v * omega, 9.81)))
        active = {s.kind for s in spec.segments if s.t0 <= t < s.t1}
        if 'water' in active:
            goal = (water if np.linalg.norm(water - p) > 2 * _WATER_CIRCLE_M
                    else _circle_target(water, _WATER_CIRCLE_M, p, 1.0))
        else:
            goal = guide.target(p)
        d = goal - p
        bearing = math.atan2(d[0], d[1])
        w_max = math.radians(spec.max_turn_rate_dps)
        # a proportional heading command, then a lag on the turn rate (no step in the bank angle)
        w_cmd = float(np.clip(_HEADING_GAIN * _wrap_pi(bearing - psi), -w_max, w_max))
        omega += (w_cmd - omega) * min(1.0, dt / _TURN_LAG_S)
        psi = (psi + omega * dt) % (2 * math.pi)
        a = float(np.clip((targets['v'][0] - v) / 2.0, -spec.max_accel_mps2, spec.max_accel_mps2))
        v += a * dt
        climb = float(np.clip((targets['h'][0] - h) / 5.0, -spec.max_climb_mps, spec.max_climb_mps))
        h += climb * dt
        want_pitch = spec.horizon_pitch_deg if 'horizon' in active else targets['pitch'][0]
        pitch += float(np.clip((want_pitch - pitch) / 1.0, -spec.max_pitch_rate_dps, spec.max_pitch_rate_dps)) * dt
        p = p + v * dt * np.array([math.sin(psi), math.cos(psi)])

    idx = np.arange(spec.n_frames) * steps_per_frame
    xy = rows[:, 0:2]
    g = np.asarray(ground(xy), dtype=np.float64).reshape(-1)
    if not np.any(np.isfinite(g)):
        raise ValueError("fly: the ground is undefined along the whole flight (is the box on the map?)")
    g = np.where(np.isfinite(g), g, np.nanmedian(g))
    g_smooth = _smooth_pieces(g, np.asarray(breaks), spec.ground_smoothing_s / dt)
    z = g_smooth + rows[:, 5]
    roll = 0.1 * rows[:, 6]    # the gimbal takes out all but a tenth of the bank
    sel = lambda a: np.ascontiguousarray(a[idx])   # noqa: E731
    t = np.arange(spec.n_frames) / spec.rate_hz
    return Flight(spec=spec, t=t, xy=sel(xy), z=sel(z), height_m=sel(rows[:, 5]), speed_mps=sel(rows[:, 2]),
                  yaw_deg=sel(rows[:, 3]), pitch_deg=sel(rows[:, 4]), roll_deg=sel(roll),
                  water_xy=None if water is None else (float(water[0]), float(water[1])), segments=spec.segments)


def _kidnap_point(rng: np.random.Generator, box, p: np.ndarray) -> np.ndarray:
    """A point in the box well away from ``p`` (at least 40 % of the box's smaller side, if any)."""
    x0, y0, x1, y1 = box
    far = 0.4 * min(x1 - x0, y1 - y0)
    best, best_d = p, -1.0
    for _ in range(50):
        q = np.array([rng.uniform(x0, x1), rng.uniform(y0, y1)])
        d = float(np.linalg.norm(q - p))
        if d >= far:
            return q
        if d > best_d:
            best, best_d = q, d
    return best



def find_water(ground: Callable[[np.ndarray], np.ndarray], bounds, margin_frac: float = 0.15,
               n: int = 160) -> tuple[float, float] | None:
    """A water point for a ``water`` segment: on an ``n`` x ``n`` grid of the surface heights, the
    flat cells (under a 1 % slope to every neighbour) within 0.5 m of the lowest (water lies flat
    and below its banks), the one nearest the centre of the box the drone flies in; None if there
    is none there."""
    xmin, ymin, xmax, ymax = (float(v) for v in bounds)
    m = margin_frac * min(xmax - xmin, ymax - ymin)
    xs = np.linspace(xmin + m, xmax - m, n)
    ys = np.linspace(ymin + m, ymax - m, n)
    gx, gy = np.meshgrid(xs, ys)
    h = np.asarray(ground(np.stack([gx.ravel(), gy.ravel()], axis=1)), dtype=np.float64).reshape(n, n)
    if not np.any(np.isfinite(h)):
        return None
    low = h <= np.nanmin(h) + 0.5
    flat = np.zeros_like(low)
    flat[1:-1, 1:-1] = np.nanmax(np.abs(np.stack([h[1:-1, 1:-1] - h[:-2, 1:-1], h[1:-1, 1:-1] - h[2:, 1:-1],
                                                   h[1:-1, 1:-1] - h[1:-1, :-2], h[1:-1, 1:-1] - h[1:-1, 2:]])),
                                 axis=0) < 0.01 * min(xs[1] - xs[0], ys[1] - ys[0])   # a 1 % slope at most
    ok = low & flat
    if not ok.any():
        return None
    cx, cy = (xmin + xmax) / 2, (ymin + ymax) / 2
    d = np.where(ok, (gx - cx) ** 2 + (gy - cy) ** 2, np.inf)
    k = np.unravel_index(int(np.argmin(d)), d.shape)
    return float(gx[k]), float(gy[k])


__all__ = ['DEFAULT_SEGMENT_S', 'PATTERNS', 'SEGMENT_KINDS', 'Flight', 'FlightSpec', 'Segment', 'find_water', 'fly',
           'parse_segments']
