"""Stamp synchronization (anyvisloc_ros.session.sync): nearest, SLERP, tolerance, order, bounds."""
import threading

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from anyvisloc_ros.session.sync import AttitudeBuffer, LatestSlot, ScalarBuffer, StampBuffer


def _rz(deg):
    return Rotation.from_euler('z', deg, degrees=True).as_matrix()


def test_nearest_within_tolerance_and_none_outside():
    b = StampBuffer(maxlen=10)
    for t in (1.0, 1.1, 1.2):
        assert b.push(t, t * 10).accepted
    assert b.nearest(1.13, 0.05) == (1.1, 11.0)
    assert b.nearest(1.17, 0.05) == (1.2, 12.0)
    assert b.nearest(1.2, 0.0) == (1.2, 12.0)
    assert b.nearest(1.3, 0.05) is None          # after the newest: no extrapolation
    assert b.nearest(0.9, 0.05) is None          # before the oldest
    assert StampBuffer().nearest(1.0, 1.0) is None


def test_slerp_between_neighbours():
    b = AttitudeBuffer()
    b.push(10.0, _rz(0.0))
    b.push(10.02, _rz(20.0))
    R = b.at(10.005, 0.05)
    assert np.allclose(R, _rz(5.0), atol=1e-9)
    # Exactly on a sample: that sample.
    assert np.allclose(b.at(10.02, 0.05), _rz(20.0))
    # Interpolation goes the short way round (350 -> 10 passes through 0, not 180).
    c = AttitudeBuffer()
    c.push(0.0, _rz(350.0))
    c.push(0.01, _rz(10.0))
    assert np.allclose(c.at(0.005, 0.05), _rz(0.0), atol=1e-9)


def test_wide_gap_uses_nearest_not_interpolation():
    b = AttitudeBuffer()
    b.push(0.0, _rz(0.0))
    b.push(1.0, _rz(90.0))
    # 0.03 s after the first sample, the second is 0.97 s away: nearest (no blend over a 1 s hole).
    assert np.allclose(b.at(0.03, 0.05), _rz(0.0))
    assert b.at(0.5, 0.05) is None


def test_scalar_linear_interpolation():
    b = ScalarBuffer()
    b.push(5.0, 100.0)
    b.push(5.04, 104.0)
    assert b.at(5.01, 0.05) == pytest.approx(101.0)
    assert b.at(5.2, 0.05) is None


def test_out_of_order_rejected_and_counted():
    b = ScalarBuffer()
    assert b.push(2.0, 1.0).accepted
    r = b.push(1.99, 2.0)
    assert not r.accepted and 'out of order' in r.reason
    assert not b.push(2.0, 3.0).accepted        # duplicate stamp
    assert not b.push(float('nan'), 3.0).accepted
    assert b.rejected == 3 and len(b) == 1
    assert b.at(2.0, 0.01) == 1.0


def test_big_backjump_resets():
    b = ScalarBuffer(reset_on_backjump_s=1.0)
    b.push(100.0, 1.0)
    b.push(100.1, 2.0)
    r = b.push(3.0, 7.0)                         # bag looped
    assert r.accepted and r.reset and b.resets == 1
    assert len(b) == 1 and b.at(3.0, 0.01) == 7.0
    assert b.at(100.0, 0.01) is None


def test_bounded():
    b = AttitudeBuffer(maxlen=5)
    for i in range(100):
        b.push(i * 0.01, _rz(i))
    assert len(b) == 5
    assert b.at(0.0, 0.001) is None              # evicted
    assert np.allclose(b.at(0.99, 0.001), _rz(99))


def test_latest_slot_keeps_newest_and_counts_drops():
    s = LatestSlot()
    for i in range(5):
        s.put(i)
    assert s.take(0.01) == 4
    assert s.dropped == 4 and s.put_count == 5
    assert s.take(0.01) is None                  # nothing queued behind it


def test_latest_slot_wakes_worker_and_close():
    s = LatestSlot()
    got = []

    def worker():
        while True:
            item = s.take(5.0)
            if item is None:
                return
            got.append(item)

    th = threading.Thread(target=worker)
    th.start()
    s.put('a')
    deadline = threading.Event()
    for _ in range(200):
        if got:
            break
        deadline.wait(0.01)
    s.close()
    th.join(5.0)
    assert not th.is_alive()
    assert got == ['a']
