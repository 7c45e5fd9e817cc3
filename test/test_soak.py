"""A short soak: a replayer bag looped for about a minute through the real gallery and localizer
nodes over DDS, with the counters of ``anyvisloc bench soak`` checked (not its timings).

The full 30-minute run and its figures are in docs/benchmarks.md ("Soak"); this keeps the same
counters in the default suite: the localizer's fds and threads constant after the warm-up, RSS
within a bound, every frame answered and none dropped, the /diagnostics counters moving.
"""
from __future__ import annotations

import csv
import math
import os

import numpy as np
import pytest

pytestmark = pytest.mark.ros

rclpy = pytest.importorskip('rclpy', reason='rclpy (ros-jazzy-rclpy) is not installed')

from helpers import town_bag  # noqa: E402
from anyvisloc_ros.tools.bench import soak as bench_soak  # noqa: E402
from anyvisloc_ros.tools.bench import soak_metrics  # noqa: E402
from anyvisloc_ros.tools.common.dds_domain import claim_domain  # noqa: E402

SOAK_S = 60.0
SAMPLE_S = 5.0
WARMUP_S = 20.0


@pytest.fixture(scope='module')
def soak_run(tmp_path_factory):
    from anyvisloc_ros.tools.evaluation.evaluate import config_from_args

    root, scene, bag, views = town_bag(tmp_path_factory.mktemp('soak'))
    cfg = config_from_args('sift', None, ['gallery.altitude_min_m=90', 'gallery.altitude_max_m=150',
                                          f"gallery.cache_dir={root / 'cache'}"])
    os.environ['ROS_DOMAIN_ID'] = str(claim_domain())
    out = root / 'soak'
    rows = bench_soak.soak(bag, cfg, out, map_path=str(scene), minutes=SOAK_S / 60.0, sample_s=SAMPLE_S,
                           startup_timeout_s=240.0, progress=False)
    return rows, out


def test_soak_counters_stay_bounded(soak_run):
    rows, _ = soak_run
    # a sample at the start and one per window to the end
    assert len(rows) >= SOAK_S / SAMPLE_S
    after = [r for r in rows if r.t_s >= WARMUP_S]
    assert len(after) >= 6
    # A leak of descriptors or threads shows as a change between samples after the warm-up.
    assert len({r.fds for r in after}) == 1, [r.fds for r in after]
    assert len({r.threads for r in after}) == 1, [r.threads for r in after]
    # RSS: positive, and after the warm-up it grows by at most 10 % (the full soak holds 5 %
    # from minute 5; a one-minute run has less time to settle). A leak is sustained growth, so
    # the medians of the first and the last three samples are compared: RSS falling after the
    # warm-up (glibc giving arenas back; CI once failed on a 12 % drop) or one transient peak
    # on a loaded machine (+40 MiB seen) is not one.
    assert all(r.rss_mib > 50 and 0 < r.anon_mib < r.rss_mib for r in rows)
    head = float(np.median([r.rss_mib for r in after[:3]]))
    tail = float(np.median([r.rss_mib for r in after[-3:]]))
    assert tail <= 1.10 * head, [round(r.rss_mib) for r in after]
    # Closed loop: every window got answers, nothing was dropped or stale, and the counters
    # of /diagnostics moved with the answers.
    assert all(r.answers > 0 and math.isfinite(r.latency_p50_ms) and r.latency_p95_ms >= r.latency_p50_ms
               for r in rows[1:])
    end = rows[-1].counters
    assert end['dropped_frames'] == 0 and end['stale_frames'] == 0
    answered = sum(r.answers for r in rows)
    assert end['frames_processed'] >= answered - 1
    assert end['frames_received'] >= end['frames_processed'] > 10
    assert end['fixes'] + end['no_fixes'] == end['frames_processed']
    assert end['fixes'] >= 0.7 * end['frames_processed']


def test_soak_verdict_and_outputs(soak_run, tmp_path):
    rows, out = soak_run
    v = soak_metrics.verdict(rows, WARMUP_S, rss_tolerance=0.10, latency_tolerance=1.0)
    assert v['checks']['fds_constant'] and v['checks']['threads_constant']
    assert v['checks']['no_dropped_frames'] and v['checks']['rss_within_tolerance']
    assert v['fds_spread'] == 0 and v['dropped_after_warmup'] == 0
    assert v['rss_peak_mib'] >= v['rss_end_mib'] > 50
    with open(out / 'soak.csv') as fh:
        table = list(csv.DictReader(fh))
    assert len(table) == len(rows)
    assert float(table[-1]['rss_mib']) == pytest.approx(rows[-1].rss_mib)
    assert int(table[-1]['dropped_frames']) == 0
    png = tmp_path / 'soak.png'
    soak_metrics.plot(rows, png, 'test', WARMUP_S)
    assert png.stat().st_size > 10_000
    with pytest.raises(ValueError, match='too short'):
        soak_metrics.verdict(rows, SOAK_S * 10)
