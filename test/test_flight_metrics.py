"""The flight metrics on hand-made answer sequences (tools/flight/metrics.py, report.py)."""
from __future__ import annotations

import json
import math

import pytest

from anyvisloc_ros.data.synthetic.flight import Segment
from anyvisloc_ros.tools.common.report import SampleRecord
from anyvisloc_ros.tools.flight.metrics import FrameResult, Relocalization, TrackReport, flight_metrics
from anyvisloc_ros.tools.flight.report import flight_frames, flight_lines, flight_segments, write_flight_report

INF = math.inf


def fix(t, err, m2=1.0, lat=100.0):
    return FrameResult(t_s=t, fixed=True, error_m=err, mahalanobis2=m2, latency_ms=lat, true_xy=(t, 0.0),
                       pred_xy=(t + err, 0.0))


def nofix(t, lat=50.0):
    return FrameResult(t_s=t, fixed=False, error_m=INF, latency_ms=lat, true_xy=(t, 0.0))


def sequence():
    """10 s at 2 Hz: good fixes for 0-3 s, a camera loss 3-5 s (no frames), NO_FIX 5-6 s, a 30 m
    fix at 6.0, good again from 6.5 s; a kidnap at 8 s, lost until 9.0 s."""
    frames = [fix(0.0, 7.0), fix(0.5, 2.0), fix(1.0, 1.0), fix(1.5, 1.0), fix(2.0, 0.5, m2=9.0), fix(2.5, 0.5)]
    frames += [nofix(5.0), nofix(5.5), fix(6.0, 30.0, m2=50.0), fix(6.5, 3.0), fix(7.0, 3.0), fix(7.5, 3.0)]
    frames += [nofix(8.0), nofix(8.5), fix(9.0, 4.0, lat=300.0), fix(9.5, 6.0, lat=300.0)]
    segs = [Segment('camera_loss', 3.0, 5.0), Segment('kidnap', 8.0, 8.0)]
    return frames, segs


def test_metrics_on_a_hand_made_flight():
    frames, segs = sequence()
    m = flight_metrics(frames, 10.0, segs)
    assert m.frames == 16 and m.fixes == 12
    # windows with a fix <= 5 m: [0,1) [1,2) [2,3) [6,7) [7,8) [9,10) -> 6 of 10
    assert m.availability == pytest.approx(0.6)
    # outside the camera loss (windows 3 and 4 overlap it): 6 of 8
    assert m.availability_camera_on == pytest.approx(0.75)
    assert m.gaps_s == (5.0, 8.0)                           # the NO_FIX second and the kidnap
    assert m.time_to_first_fix_s == pytest.approx(0.5)        # the 7 m fix at 0.0 is not good
    assert m.relocalizations == (Relocalization('camera_loss', 5.0, 1.5), Relocalization('kidnap', 8.0, 1.0))
    assert m.fixes_over_20m == 1
    # 2-sigma: Mahalanobis^2 <= 4: all but the 9.0 and the 50.0 -> 10 of 12
    assert m.within_2sigma == pytest.approx(10 / 12)
    assert m.output_rate_hz == pytest.approx(1.2)
    assert m.latency_p50_ms == pytest.approx(100.0)
    assert m.latency_p95_ms == pytest.approx(300.0)


def test_track_reports_say_when_the_track_knew_it_was_lost():
    """The kidnap at 8 s: the report at 8.6 s still says tracking (no new loss), the one at 9.2 s
    counts the loss; the state shares are over all reports."""
    frames, segs = sequence()
    track = [TrackReport(t, 'tracking', 0) for t in (0.2, 1.2, 6.2, 7.2, 8.6)]
    track += [TrackReport(9.2, 'relocalizing', 1), TrackReport(9.8, 'tracking', 1)]
    m = flight_metrics(frames, 10.0, segs, track=track)
    kidnap = m.relocalizations[1]
    assert kidnap.kind == 'kidnap' and kidnap.lost_after_s == pytest.approx(1.2)
    assert m.relocalizations[0].lost_after_s is None          # outages are not asked
    assert m.track_state_share == pytest.approx({'relocalizing': 1 / 7, 'tracking': 6 / 7})
    assert m.track_losses == 1
    assert any('declared itself lost 1.2 s' in line for line in flight_lines(m))
    untracked = flight_metrics(frames, 10.0, segs)
    assert untracked.track_state_share is None and untracked.relocalizations[1].lost_after_s is None


def test_an_outage_never_recovered_and_a_flight_without_fixes():
    frames = [fix(0.0, 1.0), nofix(1.0), nofix(2.0)]
    m = flight_metrics(frames, 3.0, [Segment('horizon', 0.5, 1.5), Segment('water', 2.0, 2.5)])
    assert m.relocalizations == (Relocalization('horizon', 1.5, None), Relocalization('water', 2.5, None))
    assert m.availability == pytest.approx(1 / 3) and m.availability_camera_on == pytest.approx(1 / 3)
    m = flight_metrics([nofix(0.0, lat=math.nan), nofix(0.5, lat=math.nan)], 2.0, [Segment('camera_loss', 0.0, 2.0)])
    assert (m.fixes, m.availability, m.availability_camera_on, m.time_to_first_fix_s) == (0, 0.0, None, None)
    assert m.within_2sigma is None and m.latency_p50_ms is None and m.output_rate_hz == 0.0
    with pytest.raises(ValueError, match='duration_s'):
        flight_metrics([], 0.0)


def test_report_from_stamped_records_writes_json_and_plots(tmp_path):
    start = 1_700_000_000 * 10**9

    def rec(i, status, err):
        return SampleRecord(sample_id=f"frame_{i:04d}", scene='bag', status=status, reason='', detail='',
                            error_m=err, error_ungated_m=err, pred_x=10.0 + err, pred_y=0.0, true_x=10.0,
                            true_y=0.0, altitude_m=100.0, pitch_deg=80.0, yaw_deg=0.0, n_inliers=0, n_matches=0,
                            reproj_rms=math.nan, sigma_xy_m=1.0, mahalanobis2=0.5, level=-1,
                            timings_ms={'total': 200.0 + i})
    stamped = [(start + 1_500_000_000, rec(1, 'NO_FIX', INF)), (start, rec(0, 'FIX', 2.0))]
    frames = flight_frames(stamped, start)
    assert [f.t_s for f in frames] == [0.0, 1.5] and [f.fixed for f in frames] == [True, False]
    assert frames[0].latency_ms == 200.0 and frames[0].pred_xy == (12.0, 0.0)
    segs = flight_segments({'segments': [{'kind': 'kidnap', 't0': 1.0, 't1': 1.0}]})
    assert segs == (Segment('kidnap', 1.0, 1.0),)
    m = flight_metrics(frames, 2.0, segs)
    paths = write_flight_report(tmp_path, m, frames, segs)
    assert [p.name for p in paths] == ['flight_metrics.json', 'flight_path.png', 'flight_error.png']
    assert all(p.stat().st_size > 1000 for p in paths[1:])
    body = json.loads(paths[0].read_text())
    assert body['availability'] == 0.5
    assert body['relocalizations'] == [{'kind': 'kidnap', 't_s': 1.0, 'after_s': None, 'lost_after_s': None}]
    lines = flight_lines(m)
    assert lines[0] == 'flight: 2 s, 2 frames, 1 FIX (0.50 Hz)'
    assert lines[-1] == '  re-localized never after the kidnap at 1 s'
