"""Flights: the trajectory generator, the sensor model and flight.json (docs/design.md, Flights)."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

from anyvisloc_ros.core.camera import R_to_attitude, angle_between_rotations_deg, attitude_to_R
from anyvisloc_ros.data.synthetic.flight import (PATTERNS, FlightSpec, Segment, find_water, fly,
                                                 parse_segments)
from anyvisloc_ros.data.synthetic.flight_record import (FLIGHT_FORMAT, SensorModel, apply_attitude_error,
                                                        read_flight_json, sample_ids, write_flight_json)
from anyvisloc_ros.errors import AnyVisLocFormatError

BOUNDS = (0.0, -600.0, 600.0, 0.0)


def hills(xy):
    """A smooth terrain with one 12 m high 'building' block: the drone must follow the terrain,
    not the roof."""
    xy = np.asarray(xy, dtype=np.float64)
    g = 20.0 + 10.0 * np.sin(xy[:, 0] / 150.0) + 5.0 * np.cos(xy[:, 1] / 90.0)
    roof = (np.abs(xy[:, 0] - 300) < 20) & (np.abs(xy[:, 1] + 300) < 20)
    return g + 12.0 * roof


def wrap(d):
    return (np.asarray(d) + 180.0) % 360.0 - 180.0


def rates(f, a):
    return np.abs(np.diff(a)) * f.spec.rate_hz


@pytest.mark.parametrize('pattern', PATTERNS)
def test_flight_is_smooth_and_stays_in_its_envelope(pattern):
    spec = FlightSpec(pattern=pattern, duration_s=90.0, rate_hz=10.0, seed=3)
    f = fly(spec, BOUNDS, lambda xy: np.zeros(len(xy)))
    assert f.n == 900
    assert np.allclose(np.diff(f.t), 0.1)
    speed = np.linalg.norm(np.diff(f.xy, axis=0), axis=1) * spec.rate_hz
    assert speed.max() <= spec.speed_range[1] + 0.05 and speed.min() >= spec.speed_range[0] - 0.05
    assert rates(f, f.speed_mps).max() <= spec.max_accel_mps2 + 1e-6
    assert np.abs(wrap(np.diff(f.yaw_deg))).max() * spec.rate_hz <= spec.max_turn_rate_dps + 1e-6
    assert rates(f, f.height_m).max() <= spec.max_climb_mps + 1e-6
    assert rates(f, f.pitch_deg).max() <= spec.max_pitch_rate_dps + 1e-6
    assert f.height_m.min() >= 60.0 and f.height_m.max() <= 200.0
    assert f.pitch_deg.min() >= 55.0 - 1e-9 and f.pitch_deg.max() <= 90.0
    assert np.abs(f.roll_deg).max() < 3.0        # the gimbal leaves a tenth of the bank
    # flat ground: the camera height is the height above ground
    np.testing.assert_allclose(f.z, f.height_m)
    x0, y0, x1, y1 = BOUNDS
    assert (f.xy[:, 0] > x0).all() and (f.xy[:, 0] < x1).all() and (f.xy[:, 1] > y0).all() and (f.xy[:, 1] < y1).all()
    # it really flies: over 90 s it covers at least 500 m of path
    assert speed.sum() / spec.rate_hz > 500.0


def test_orbit_circles_the_map_centre():
    f = fly(FlightSpec(pattern='orbit', duration_s=120.0, rate_hz=5.0, seed=1), BOUNDS, lambda xy: np.zeros(len(xy)))
    r = np.linalg.norm(f.xy[-200:] - np.array([300.0, -300.0]), axis=1)
    assert abs(float(np.median(r)) - 0.35 * 420.0) < 25.0


def test_altitude_follows_the_terrain_not_the_roofs():
    f = fly(FlightSpec(pattern='survey', duration_s=60.0, seed=2), BOUNDS, hills)
    ground = hills(f.xy)
    agl = f.z - ground
    # the smoothed terrain plus the held height: within a few metres of the height over bare terrain
    bare = ground - (20.0 + 10.0 * np.sin(f.xy[:, 0] / 150.0) + 5.0 * np.cos(f.xy[:, 1] / 90.0)) < 1.0
    assert np.abs(agl[bare] - f.height_m[bare]).max() < 3.0
    assert rates(f, f.z).max() < 6.0      # no 12 m step over the block


def test_same_seed_same_flight_and_another_seed_another():
    spec = FlightSpec(pattern='wander', duration_s=20.0, seed=5, segments=parse_segments('kidnap@10'))
    a, b = fly(spec, BOUNDS, hills), fly(spec, BOUNDS, hills)
    for name in ('xy', 'z', 'yaw_deg', 'pitch_deg', 'roll_deg', 'speed_mps'):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    c = fly(FlightSpec(pattern='wander', duration_s=20.0, seed=6), BOUNDS, hills)
    assert np.abs(a.xy - c.xy).max() > 10.0


def test_segments_do_what_they_say():
    segs = parse_segments('kidnap@20,camera_loss@30:4,horizon@40:6,water@50:45')
    spec = FlightSpec(pattern='corridor', duration_s=100.0, rate_hz=10.0, seed=4, segments=segs)
    water = (150.0, -450.0)
    f = fly(spec, BOUNDS, lambda xy: np.zeros(len(xy)), water_xy=water)
    # camera loss: exactly the frames in [30, 34)
    lost = ~f.camera_on
    np.testing.assert_array_equal(np.flatnonzero(lost), np.arange(300, 340))
    # kidnap: one jump of at least 40 % of the flight box (420 m) between 19.9 s and 20.0 s, no other
    step = np.linalg.norm(np.diff(f.xy, axis=0), axis=1)
    assert int(np.argmax(step)) == 199 and step[199] >= 0.4 * 420.0
    assert np.delete(step, 199).max() < 1.5
    # horizon: the gimbal comes up near the horizon, and goes back down after
    assert f.pitch_deg[459] < 10.0 and f.pitch_deg[:390].min() >= 55.0 - 1e-9
    assert f.pitch_deg[-1] > 40.0
    # water: the drone flies to the water point and, once there, circles over it to the segment's end
    seg = f.in_segment('water')
    assert seg.sum() == 450 and f.t[seg][0] == 50.0
    d = np.linalg.norm(f.xy[seg] - np.array(water), axis=1)
    there = int(np.argmax(d < 60.0))
    assert d.min() < 45.0 and 0 < there < 350 and d[there:].max() < 80.0


def test_parse_segments_and_bad_specs():
    assert parse_segments('camera_loss@50:5, kidnap@30 ,horizon@1') == (
        Segment('horizon', 1.0, 6.0), Segment('kidnap', 30.0, 30.0), Segment('camera_loss', 50.0, 55.0))
    for bad, words in (('fog@3', 'segment kind'), ('kidnap@3:2', 'instant'), ('water', 'KIND@T0'),
                       ('water@x', 'numbers'), ('water@3:-1', '>= 0')):
        with pytest.raises(ValueError, match=words):
            parse_segments(bad)
    with pytest.raises(ValueError, match='starts after the flight ends'):
        FlightSpec(duration_s=10.0, segments=parse_segments('kidnap@12'))
    with pytest.raises(ValueError, match='pattern'):
        FlightSpec(pattern='loop')
    with pytest.raises(ValueError, match='altitude_range'):
        FlightSpec(altitude_range=(200.0, 60.0))
    with pytest.raises(ValueError, match='water point'):
        fly(FlightSpec(duration_s=10.0, segments=parse_segments('water@1')), BOUNDS, hills)


def test_find_water_picks_the_flat_low_area():
    def ground(xy):
        xy = np.asarray(xy)
        g = 30.0 + 0.02 * xy[:, 0]
        pond = np.hypot(xy[:, 0] - 200.0, xy[:, 1] + 380.0) < 40.0
        return np.where(pond, 25.0, g)
    x, y = find_water(ground, BOUNDS)
    assert math.hypot(x - 200.0, y + 380.0) < 40.0
    assert find_water(lambda xy: 30.0 + 0.05 * np.asarray(xy)[:, 0], BOUNDS) is None   # a slope holds no water


def test_sensor_model_draws_a_drifting_bias_and_noise():
    t = np.arange(0, 600.0, 0.1)
    sm = SensorModel(heading_bias_deg=15.0, heading_walk_deg=0.05, heading_sigma_deg=1.0, level_sigma_deg=0.3,
                     baro_bias_m=5.0, baro_walk_m=0.0, baro_sigma_m=0.3, seed=2)
    e = sm.draw(t)
    assert abs(float(np.mean(e.heading_deg[:100])) - 15.0) < 0.5
    # noise: frame-to-frame differences are sqrt(2) sigma; the bias drifts by about walk * sqrt(600 s)
    assert abs(float(np.std(np.diff(e.heading_deg))) - math.sqrt(2.0)) < 0.1
    drift = float(np.mean(e.heading_deg[-100:]) - np.mean(e.heading_deg[:100]))
    assert 0.0 < abs(drift) < 5 * 0.05 * math.sqrt(600.0)
    assert abs(float(np.std(e.level_deg)) - 0.3) < 0.02
    np.testing.assert_allclose(np.mean(e.baro_m), 5.0, atol=0.02)
    np.testing.assert_array_equal(sm.draw(t).heading_deg, e.heading_deg)
    with pytest.raises(ValueError, match='heading_sigma_deg'):
        SensorModel(heading_sigma_deg=-1.0)


def test_attitude_error_turns_the_heading_and_tilts_the_level():
    R = attitude_to_R(2.0, 35.0, 120.0)
    _, tilt, yaw = R_to_attitude(apply_attitude_error(R, (0.0, 0.0), 15.0))
    assert abs(tilt - 35.0) < 1e-9 and abs(yaw - 135.0) < 1e-9
    # a level error about the east axis tilts a nadir camera by that much
    Rn = attitude_to_R(0.0, 0.0, 0.0)
    assert abs(angle_between_rotations_deg(apply_attitude_error(Rn, (0.7, 0.0), 0.0), Rn) - 0.7) < 1e-9
    _, tilt_n, _ = R_to_attitude(apply_attitude_error(Rn, (0.0, 0.4), 0.0))
    assert abs(tilt_n - 0.4) < 1e-9


def test_flight_json_round_trip_and_bad_files(tmp_path):
    spec = FlightSpec(pattern='orbit', duration_s=6.0, rate_hz=5.0, segments=parse_segments('camera_loss@2:1'))
    f = fly(spec, BOUNDS, hills)
    sm = SensorModel(seed=4)
    path = write_flight_json(tmp_path / 'flight.json', f, 'L07', sm)
    rec = read_flight_json(path)
    assert rec.rate_hz == 5.0 and rec.duration_s == 6.0 and len(rec.frames) == 30
    assert [fr.sample_id for fr in rec.frames] == sample_ids(f, 'L07') and rec.frames[0].sample_id == 'L07_0001'
    assert [fr.image for fr in rec.frames] == [not (2.0 <= t < 3.0) for t in f.t]
    assert rec.segments == spec.segments and rec.sensor == sm
    errs = sm.draw(f.t)
    np.testing.assert_allclose([fr.heading_error_deg for fr in rec.frames], errs.heading_deg)
    assert rec.summary()['camera_loss_frames'] == 5 and rec.summary()['pattern'] == 'orbit'

    body = json.loads(path.read_text())
    assert body['format'] == FLIGHT_FORMAT
    body['frames'][3]['t'] = body['frames'][2]['t']
    path.write_text(json.dumps(body))
    with pytest.raises(AnyVisLocFormatError, match=r"flight.json \[frames\]: .*increase"):
        read_flight_json(path)
    del body['sensor']['seed']
    body['sensor']['bogus'] = 1
    path.write_text(json.dumps(body))
    with pytest.raises(AnyVisLocFormatError, match=r"flight.json \[sensor\]: .*bogus"):
        read_flight_json(path)
    path.write_text('{"format": "other"}')
    with pytest.raises(AnyVisLocFormatError, match=r"\[format\]: must be 'anyvisloc-flight/1'"):
        read_flight_json(path)
