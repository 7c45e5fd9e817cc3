"""The soak's end record: the run's end closes the last window without adding an empty one (CI
once failed when the player stopped just after a grid sample and an answerless row followed)."""
from __future__ import annotations

import math

from anyvisloc_ros.tools.bench.soak_metrics import Sample, close_last_window


def _s(t, answers, p50, frames):
    return Sample(t_s=t, rss_mib=100.0 + t, anon_mib=50.0, fds=20, threads=9, answers=answers,
                  latency_p50_ms=p50, latency_p95_ms=p50 * 1.5, counters={'frames_processed': frames})


def test_an_end_with_answers_is_its_own_window():
    rows = [_s(0, 0, math.nan, 0), _s(5, 8, 400.0, 8)]
    close_last_window(rows, _s(6.2, 2, 420.0, 10))
    assert [r.t_s for r in rows] == [0, 5, 6.2] and rows[-1].answers == 2


def test_an_end_just_after_a_grid_sample_extends_that_window():
    rows = [_s(0, 0, math.nan, 0), _s(5, 8, 400.0, 7)]
    close_last_window(rows, _s(5.01, 0, math.nan, 8))
    assert len(rows) == 2
    end = rows[-1]
    # the window's answers and latencies, the end's time, probe and counters
    assert (end.answers, end.latency_p50_ms, end.latency_p95_ms) == (8, 400.0, 600.0)
    assert end.t_s == 5.01 and end.rss_mib == 105.01 and end.counters == {'frames_processed': 8}


def test_an_empty_run_keeps_its_start_record():
    rows = [_s(0, 0, math.nan, 0)]
    close_last_window(rows, _s(0.5, 0, math.nan, 0))
    assert [r.t_s for r in rows] == [0, 0.5]
