"""Hard cases: each changes what it should between the world the camera sees and the map the
localizer gets, and nothing else; the sidecar lists the cases per view.

A 200 m town (400 px at 0.5 m) keeps each world + map pair to a few seconds.
"""
from __future__ import annotations

import json
import math
from collections import Counter

import cv2
import numpy as np
import pytest

from anyvisloc_ros.cli import main as cli_main
from anyvisloc_ros.core.camera import Camera, Pose
from anyvisloc_ros.data.maps import open_anyvisloc
from anyvisloc_ros.data.anyvisloc import read_reference
from anyvisloc_ros.data.synthetic.hard_case_spec import HardCase, parse_hard_cases
from anyvisloc_ros.data.synthetic.hard_cases import HARD_CASES_FILE, HardCaseRecorder, write_hard_case_town
from anyvisloc_ros.data.synthetic.layout import rect_corners
from anyvisloc_ros.data.synthetic.render import render_view
from anyvisloc_ros.data.synthetic.town import TownSpec, make_layout
from anyvisloc_ros.data.synthetic.views import ViewSpec

SPEC = TownSpec(seed=6, size_px=400, gsd=0.5, dsm_gsd=0.5)


@pytest.fixture(scope='module')
def pair(tmp_path_factory):
    """cases -> (town, world folder, map folder), each written once."""
    made = {}

    def get(text):
        if text not in made:
            root = tmp_path_factory.mktemp(text.replace(':', '_').replace(',', '_'))
            town = write_hard_case_town(SPEC, parse_hard_cases(text), root / 'map', root / 'world')
            made[text] = (town, root / 'world', root / 'map')
        return made[text]
    return get


def _grey(folder):
    return cv2.cvtColor(cv2.imread(str(folder / 'aerial_map.png')), cv2.COLOR_BGR2GRAY).astype(np.float32)


def _dsm(folder):
    return np.load(folder / 'aerial_dsm.npy')


def _shift_px(a, b):
    """(dcol, drow) that b is displaced by relative to a (phase correlation)."""
    win = cv2.createHanningWindow(a.shape[::-1], cv2.CV_32F)
    (dc, dr), _ = cv2.phaseCorrelate(a.astype(np.float32), b.astype(np.float32), win)
    return dc, dr


def _footprint_mask(shape, rects, res, grow_px):
    mask = np.zeros(shape, np.uint8)
    for corners in rects:
        cv2.fillPoly(mask, [np.round(corners / res).astype(np.int32)], 1)
    return cv2.dilate(mask, np.ones((2 * grow_px + 1,) * 2, np.uint8)) > 0


def test_parse_fills_defaults_and_names_bad_items():
    assert parse_hard_cases('season, shift:3,rotate') == (
        HardCase('season'), HardCase('shift', 3.0), HardCase('rotate', 1.5))
    assert parse_hard_cases('buildings:0.4')[0].amount == 0.4
    for bad, words in (('snow', 'unknown case'), ('season:2', 'takes no amount'), ('shift:-1', 'amount must be'),
                       ('cars:x', 'not a number'), ('shift,shift:2', 'each case once'), ('', 'at least one')):
        with pytest.raises(ValueError, match=words):
            parse_hard_cases(bad)


def test_shift_moves_the_map_by_the_set_metres(pair):
    town, world, map_ = pair('shift:3')
    dx, dy = town.shift_m
    assert math.hypot(dx, dy) == pytest.approx(3.0, abs=1e-5)
    dc, dr = _shift_px(_grey(world), _grey(map_))
    assert (dc * SPEC.gsd, dr * SPEC.gsd) == pytest.approx((dx, dy), abs=0.1)
    dc, dr = _shift_px(_dsm(world), _dsm(map_))
    assert (dc * SPEC.dsm_gsd, dr * SPEC.dsm_gsd) == pytest.approx((dx, dy), abs=0.25)
    # the map states the world's registration: the displacement is in the synthetic block only
    ref_w, ref_m = read_reference(world), read_reference(map_)
    assert ref_m.mode('aerial').map_origin_local == ref_w.mode('aerial').map_origin_local
    assert ref_m.extra['synthetic']['map_displacement']['shift_m'] == [dx, dy]


def test_rotate_turns_the_map_about_its_centre(pair):
    _, world, map_ = pair('rotate:2')
    a, b = _grey(world), _grey(map_)
    c, half, arm = 200, 64, 120
    rows = slice(c - half, c + half)

    def patch_shift(col):
        cols = slice(col - half, col + half)
        return _shift_px(a[rows, cols], b[rows, cols])

    (_, left), (_, right), centre = patch_shift(c - arm), patch_shift(c + arm), patch_shift(c)
    # clockwise (x east, y south): the east side moves south, the west side north
    angle = math.degrees(math.asin((right - left) / (2 * arm)))
    assert angle == pytest.approx(2.0, abs=0.15)
    assert np.hypot(*centre) < 0.2


def _green_minus_red(bgr):
    return float((bgr[..., 1] - bgr[..., 2]).mean())


def test_season_changes_colours_not_geometry(pair):
    _, world, map_ = pair('season')
    assert np.array_equal(_dsm(world), _dsm(map_))
    for name in ('aerial_facade.png', 'aerial_facade_style.png'):
        assert np.array_equal(cv2.imread(str(world / name), cv2.IMREAD_UNCHANGED),
                              cv2.imread(str(map_ / name), cv2.IMREAD_UNCHANGED))
    w = cv2.imread(str(world / 'aerial_map.png')).astype(np.float32)
    m = cv2.imread(str(map_ / 'aerial_map.png')).astype(np.float32)
    assert _green_minus_red(w) - _green_minus_red(m) > 4.0, "summer is greener than autumn"
    assert np.hypot(*_shift_px(_grey(world), _grey(map_))) < 0.05
    assert read_reference(map_).extra['synthetic']['season']['aerial'] == 'autumn'
    assert read_reference(world).extra['synthetic']['season']['aerial'] == 'summer'


def test_shadows_come_from_another_sun_on_the_same_surface(pair):
    _, world, map_ = pair('shadows:120')
    assert np.array_equal(_dsm(world), _dsm(map_))
    sun_w = read_reference(world).extra['synthetic']['sun']['aerial']
    sun_m = read_reference(map_).extra['synthetic']['sun']['aerial']
    assert (sun_m['requested_azimuth_deg'] - sun_w['requested_azimuth_deg']) % 360 == pytest.approx(120.0)
    assert abs(((sun_m['azimuth_deg'] - sun_w['azimuth_deg']) + 180) % 360 - 180) > 90
    diff = np.abs(_grey(world) - _grey(map_))
    assert (diff > 20).mean() > 0.01, "cast shadows moved"


def test_buildings_change_the_dsm_at_changed_buildings_only(pair):
    town, world, map_ = pair('buildings:0.4')
    assert len(town.changed_buildings) >= 5
    world_ids = {b.id for b in town.world.buildings}
    map_ids = {b.id for b in town.map.buildings}
    assert world_ids ^ map_ids == {b.id for b in town.changed_buildings}
    assert world_ids - map_ids and map_ids - world_ids, "some new, some demolished"
    changed = np.abs(_dsm(world) - _dsm(map_)) > 0.5
    inside = _footprint_mask(changed.shape, [b.footprint for b in town.changed_buildings], SPEC.dsm_gsd, 2)
    assert changed.any() and not (changed & ~inside).any()
    seen = [changed[_footprint_mask(changed.shape, [b.footprint], SPEC.dsm_gsd, 0)].mean()
            for b in town.changed_buildings if b.length * b.width > 30]
    assert min(seen) > 0.5, "every sizeable changed building shows in the DSM"


def test_cars_change_the_dsm_at_changed_cars_only(pair):
    town, world, map_ = pair('cars:0.5')
    cars = town.world.cars
    sel = np.nonzero(town.changed_cars[:, 0])[0]
    assert len(sel) > 10
    assert np.array_equal(town.map.cars.present[:, 0], cars.present[:, 0] ^ town.changed_cars[:, 0])
    rects = [rect_corners(cars.xy[i], cars.angle[i], cars.length[i] / 2, cars.width[i] / 2) for i in sel]
    changed = np.abs(_dsm(world) - _dsm(map_)) > 0.3
    assert changed.any() and not (changed & ~_footprint_mask(changed.shape, rects, SPEC.dsm_gsd, 2)).any()


def test_water_and_open_ground_are_in_world_and_map(pair):
    town, world, map_ = pair('water:0.15')
    assert np.array_equal(_dsm(world), _dsm(map_))
    assert np.array_equal(_grey(world), _grey(map_))
    areas = {kind: (x, y, r) for x, y, r, kind in town.world.open_areas}
    assert set(areas) == {'water', 'bare'}
    dsm = _dsm(world)
    rr, cc = np.mgrid[:dsm.shape[0], :dsm.shape[1]] * SPEC.dsm_gsd
    for kind, (x, y, r) in areas.items():
        assert math.pi * r * r == pytest.approx(0.075 * SPEC.extent_m ** 2, rel=1e-6)
        core = np.hypot(cc - x, rr - y) < 0.5 * r
        if kind == 'water':     # a flat lake
            assert dsm[core].std() < 1e-3
        else:                   # bare ground: the terrain, nothing on it
            terrain = town.world.terrain.at(cc[core], rr[core])
            assert np.abs(dsm[core] - terrain).max() < 0.05
        for b in town.world.buildings:
            assert math.hypot(b.centre[0] - x, b.centre[1] - y) > r


def test_repetitive_town_repeats_its_blocks_and_fields():
    spec = TownSpec(seed=5, size_px=1024)

    def most_common(layout):
        houses = Counter((round(b.length, 3), round(b.width, 3), round(b.height, 3), b.roof)
                         for b in layout.buildings if b.style_id in (1, 2, 3))
        fields = Counter((f.kind, round(f.row_spacing, 4), round(f.tint, 4)) for f in layout.fields)
        return houses.most_common(1)[0][1], fields.most_common(1)[0][1]

    assert most_common(make_layout(spec)) == (1, 1)
    houses, fields = most_common(make_layout(spec, repetitive=True))
    assert houses >= 4 and fields >= 6


def test_recorder_reports_what_the_view_sees(pair):
    town, world, _ = pair('water:0.15,season')
    rec = HardCaseRecorder(town, 'aerial')
    (x, y, r), = [(x, y, r) for x, y, r, kind in town.world.open_areas if kind == 'water']
    cam = Camera.from_fov(160, 120, 40.0)
    # the spot farthest from both open areas (local metres): a 30 m nadir view sees +-11 m
    grid = [(fx, fy) for fx in range(20, 181, 5) for fy in range(20, 181, 5)]
    gap = [min(math.hypot(fx - ax, fy - ay) - ar for ax, ay, ar, _ in town.world.open_areas) for fx, fy in grid]
    fx, fy = grid[int(np.argmax(gap))]
    assert max(gap) > 20.0
    with open_anyvisloc(world, 'aerial') as refmap:
        def nadir(px, py):
            z = float(refmap.dsm_height(np.array([[px, -py]]))[0]) + 30.0
            pose = Pose.from_attitude([px, -py, z], 0.0, 0.0, 0.0)
            return ViewSpec('L01_0001', cam, pose, 30.0, 90.0, 0.0, 0.0), render_view(refmap, cam, pose)
        lake_view, over_lake = nadir(x, y)
        _, elsewhere = nadir(fx, fy)
    assert rec.view_fractions(over_lake)['water'] > 0.9
    assert rec.view_fractions(elsewhere)['water'] == 0.0
    rec(lake_view, over_lake)
    water, season = rec.samples['L01_0001']
    assert water['name'] == 'water' and water['amount'] == 0.15 and water['view_fraction'] > 0.9
    assert season == {'name': 'season', 'amount': None}


def test_cli_writes_the_map_the_views_and_the_sidecar(tmp_path):
    def synth(out, *more):
        return cli_main(['synth', '-o', str(out), '--seed', '6', '--size-px', '400', '--gsd', '0.5', '--views', '3',
                         '--width', '160', '--height', '120', '--altitude-min', '40', '--altitude-max', '80',
                         '--quiet', '--hard-case', 'season,shift:2', '--hard-case', 'buildings', *more])
    out = tmp_path / 'hard'
    assert synth(out) == 0
    # two processes write the same bytes
    assert synth(tmp_path / 'jobs2', '--jobs', '2') == 0
    assert sorted(p.name for p in out.iterdir()) == sorted(p.name for p in (tmp_path / 'jobs2').iterdir())
    for p in out.iterdir():
        assert p.read_bytes() == (tmp_path / 'jobs2' / p.name).read_bytes(), p.name
    side = json.loads((out / HARD_CASES_FILE).read_text())
    npz = sorted(p.stem for p in out.glob('L01_*.npz'))
    assert sorted(side['samples']) == npz and len(npz) == 3
    assert [c['name'] for c in side['cases']] == ['season', 'shift', 'buildings']
    for rows in side['samples'].values():
        names = [r['name'] for r in rows]
        assert names[:2] == ['season', 'shift'] and rows[1]['amount'] == 2.0
        assert all(0 < r['view_fraction'] <= 1 for r in rows if r['name'] == 'buildings')
    syn = read_reference(out).extra['synthetic']
    assert [c['name'] for c in syn['hard_cases']] == ['season', 'shift', 'buildings']
    assert math.hypot(*syn['map_displacement']['shift_m']) == pytest.approx(2.0, abs=1e-5)
    assert not list(out.glob('*/*_reference.json')), "the world is not left in the output"
    assert cli_main(['synth', '-o', str(tmp_path / 'x'), '--from-scene', str(out), '--hard-case', 'season']) == 2
    assert synth(tmp_path / 'y', '--jobs', '0') == 2
