"""Hard cases: views of a town whose reference map differs from the world the camera sees.

``anyvisloc synth --hard-case CASE[:AMOUNT][,CASE...]`` writes the *map* (what the localizer gets) as
the scene folder and renders the views from a *world* scene drawn from the same town (a temporary
scene, not kept).  Cases, with their default amounts (``hard_case_spec.CASES``):

* ``season`` -- the map shows the other season (summer <-> autumn: crops, trees, grass).
* ``shadows:DEG`` -- the map's sun azimuth is turned by DEG (120): its shadows fall elsewhere.
* ``buildings:FRAC`` -- that share (0.2) of the buildings differ: half are new (in the world, not
  on the map), half demolished (on the map, gone in the world).
* ``cars:FRAC`` -- each car's presence on the map is flipped with that probability (0.5).
* ``repetitive`` -- blocks on a regular grid, all houses or all fields, each kind filled alike; in
  the world and on the map (the difficulty is ambiguity, not change).
* ``water:FRAC`` -- a lake and an empty meadow covering that share (0.15) of the map; in both.
* ``shift:M`` -- the map content is displaced by M metres (3), in a direction drawn from the seed.
* ``rotate:DEG`` -- the map content is turned clockwise by DEG (1.5) about the map centre.

Everything is deterministic from the town seed.  ``hard_cases.json`` beside the samples records
per sample the cases that apply to it: the scene-wide ones always; ``buildings``, ``cars`` and
``water`` only where the view sees a changed building, a changed car or open area, with the
share of the image that does (``view_fraction``, from every 4th pixel of the render)::

    {"version": 1, "scene_id": "L01", "mode": "aerial",
     "cases": [{"name": "shift", "amount": 3.0, "unit": "m"}, {"name": "water", ...}],
     "map_displacement": {"shift_m": [dx_east, dy_south], "rotate_deg": 1.5},
     "samples": {"L01_0001": [{"name": "shift", "amount": 3.0},
                              {"name": "water", "amount": 0.15, "view_fraction": 0.23}], ...}}

The sample NPZs are the ordinary ones (their pose is the truth in the world, which is the map's
stated frame).  The reference JSON's ``synthetic`` block records the scene's cases
(``hard_cases``) and, for shift / rotate, ``map_displacement`` with the centre turned about.
"""
from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ...core.camera import map_to_local
from .builder import make_layout
from .hard_case_spec import CASES, HardCase
from .layout import TownLayout
from .map_changes import displace_scene, with_car_presence, without_buildings
from .raycast import HIT_GROUND, HIT_WALL
from .spec import MODES, TownSpec
from .writer import generate_town

HARD_CASES_FILE = 'hard_cases.json'
# seeds each case's draws apart from the town's and from the other cases'
_SALT = 0x4A2D


@dataclass(frozen=True, eq=False)
class HardCaseTown:
    """The world and the map of one town, and what differs between them."""

    spec: TownSpec                  # the world's spec
    cases: tuple[HardCase, ...]
    world: TownLayout
    map: TownLayout
    map_spec: TownSpec              # the map's (its sun differs with 'shadows')
    map_seasons: dict[str, str]
    changed_buildings: tuple        # Buildings in one layout and not the other
    changed_cars: np.ndarray        # (N, 2) bool per car of the world's layout: differs in [aerial, satellite]
    shift_m: tuple[float, float]
    rotate_deg: float

    def has(self, name: str) -> bool:
        return any(c.name == name for c in self.cases)


def plan_hard_cases(spec: TownSpec, cases: tuple[HardCase, ...]) -> HardCaseTown:
    """Draw the world and the map layouts for ``cases`` (deterministic from ``spec.seed``)."""
    amount = {c.name: c.amount for c in cases}
    names = list(CASES)

    def rng(name):
        return np.random.default_rng([int(spec.seed), _SALT, names.index(name)])

    base = make_layout(spec, repetitive='repetitive' in amount, open_fraction=amount.get('water') or 0.0)
    world = map_ = base
    changed_b = ()
    if 'buildings' in amount:
        r = rng('buildings')
        n = len(base.buildings)
        changed = r.random(n) < amount['buildings']
        new = r.random(n) < 0.5                     # in the world, not yet on the map
        world = without_buildings(base, changed & ~new)
        map_ = without_buildings(base, changed & new)
        changed_b = tuple(b for b, c in zip(base.buildings, changed) if c)
    changed_c = np.zeros(base.cars.present.shape, bool)
    if 'cars' in amount:
        changed_c = rng('cars').random(base.cars.present.shape) < amount['cars']
        map_ = with_car_presence(map_, base.cars.present ^ changed_c)
    map_spec = spec
    if 'shadows' in amount:
        turn = amount['shadows']
        map_spec = dataclasses.replace(
            spec, aerial_sun_deg=((spec.aerial_sun_deg[0] + turn) % 360.0, spec.aerial_sun_deg[1]),
            satellite_sun_deg=((spec.satellite_sun_deg[0] + turn) % 360.0, spec.satellite_sun_deg[1]))
    seasons = {'aerial': 'summer', 'satellite': 'autumn'}
    if 'season' in amount:
        seasons = {m: 'autumn' if s == 'summer' else 'summer' for m, s in seasons.items()}
    shift = (0.0, 0.0)
    if 'shift' in amount:
        ang = rng('shift').uniform(0.0, 2 * math.pi)
        shift = (round(amount['shift'] * math.cos(ang), 6), round(amount['shift'] * math.sin(ang), 6))
    return HardCaseTown(spec=spec, cases=tuple(cases), world=world, map=map_, map_spec=map_spec,
                        map_seasons=seasons, changed_buildings=changed_b, changed_cars=changed_c,
                        shift_m=shift, rotate_deg=float(amount.get('rotate') or 0.0))


def write_hard_case_town(spec: TownSpec, cases: tuple[HardCase, ...], map_dir, world_dir) -> HardCaseTown:
    """Write the world scene (for rendering the views) and the map scene (for the localizer)."""
    town = plan_hard_cases(spec, cases)
    generate_town(spec, world_dir, layout=town.world)
    displaced = town.shift_m != (0.0, 0.0) or town.rotate_deg != 0.0
    centre = ((spec.size_px - 1) / 2 * spec.gsd,) * 2       # the aerial map's centre pixel
    extra = {'hard_cases': [c.to_json() for c in cases],
             'hard_cases_meaning': 'this map differs from the world the samples were rendered from; '
                                   'see anyvisloc_ros/data/synthetic/hard_cases.py'}
    if displaced:
        extra['map_displacement'] = {
            'shift_m': list(town.shift_m), 'rotate_deg': town.rotate_deg, 'centre_local': list(centre),
            'meaning': 'a world feature at stated local p is on this map at '
                       'centre + R(rotate, clockwise) (p - centre) + shift'}
    generate_town(town.map_spec, map_dir, layout=town.map, seasons=town.map_seasons, extra=extra)
    if displaced:
        displace_scene(map_dir, town.shift_m, town.rotate_deg, centre)
    return town


def _inside_rects(pts: np.ndarray, centres, angles, half_a, half_b, pad: float) -> np.ndarray:
    inside = np.zeros(len(pts), bool)
    for (cx, cy), ang, a, b in zip(centres, angles, half_a, half_b):
        ca, sa = math.cos(ang), math.sin(ang)
        dx, dy = pts[:, 0] - cx, pts[:, 1] - cy
        inside |= (np.abs(dx * ca + dy * sa) < a + pad) & (np.abs(dy * ca - dx * sa) < b + pad)
    return inside


class HardCaseRecorder:
    """Collects, view by view, the cases that apply (``render_views(on_render=...)``), and writes
    ``hard_cases.json``."""

    def __init__(self, town: HardCaseTown, mode: str):
        if mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
        self.town, self.mode = town, mode
        self.samples: dict[str, list[dict]] = {}
        k = MODES.index(mode)
        cars = town.world.cars
        sel = np.nonzero(town.changed_cars[:, k])[0]
        self._cars = (cars.xy[sel], cars.angle[sel], cars.length[sel] / 2, cars.width[sel] / 2)
        bs = town.changed_buildings
        self._buildings = ([b.centre for b in bs], [b.angle for b in bs], [b.length / 2 for b in bs],
                           [b.width / 2 for b in bs])

    def view_fractions(self, res) -> dict[str, float]:
        """Share of the image that sees a changed building, a changed car, open area (every 4th pixel)."""
        hit = res.hit[::4, ::4]
        ok = (hit == HIT_GROUND) | (hit == HIT_WALL)
        n = hit.size
        pts = map_to_local(res.xyz[::4, ::4][ok][:, :2].astype(np.float64))
        out = {}
        if self.town.has('buildings'):
            out['buildings'] = int(_inside_rects(pts, *self._buildings, pad=0.5).sum()) / n
        if self.town.has('cars'):
            out['cars'] = int(_inside_rects(pts, *self._cars, pad=0.3).sum()) / n
        if self.town.has('water'):
            open_ = np.zeros(len(pts), bool)
            for x, y, r, _ in self.town.world.open_areas:
                open_ |= np.hypot(pts[:, 0] - x, pts[:, 1] - y) < r
            out['water'] = int(open_.sum()) / n
        return out

    def rows(self, view, res) -> list[dict]:
        """The cases that apply to ``view``, rendered as ``res`` (what ``hard_cases.json`` lists for it)."""
        frac = self.view_fractions(res)
        rows = []
        for c in self.town.cases:
            if not CASES[c.name].per_view:
                rows.append({'name': c.name, 'amount': c.amount})
            elif frac[c.name] > 0:
                rows.append({'name': c.name, 'amount': c.amount, 'view_fraction': round(frac[c.name], 4)})
        return rows

    def record(self, sample_id: str, rows: list[dict]) -> None:
        self.samples[sample_id] = rows

    def __call__(self, view, res) -> None:
        self.record(view.sample_id, self.rows(view, res))

    def write(self, folder) -> Path:
        t = self.town
        body = {'version': 1, 'scene_id': t.spec.scene_id, 'mode': self.mode,
                'cases': [c.to_json() for c in t.cases],
                'map_displacement': {'shift_m': list(t.shift_m), 'rotate_deg': t.rotate_deg},
                'samples': self.samples}
        path = Path(folder) / HARD_CASES_FILE
        path.write_text(json.dumps(body, indent=2) + "\n")
        return path


__all__ = ['HARD_CASES_FILE', 'HardCaseTown', 'plan_hard_cases', 'write_hard_case_town', 'HardCaseRecorder']
