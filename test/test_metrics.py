"""Metrics checked against values computed by hand from docs/design.md, Metrics."""
import math

import numpy as np
import pytest

from anyvisloc_ros.core import metrics as m


def test_accuracy_counts_failures_as_misses():
    errors = [0.5, 2.0, 4.9, 7.0, 15.0, 25.0, np.inf, np.nan]  # 8 attempted, two failed
    acc = m.accuracy_at(errors)
    assert acc[1.0] == pytest.approx(1 / 8)
    assert acc[3.0] == pytest.approx(2 / 8)
    assert acc[5.0] == pytest.approx(3 / 8)
    assert acc[10.0] == pytest.approx(4 / 8)
    assert acc[20.0] == pytest.approx(5 / 8)


def test_threshold_is_inclusive():
    assert m.accuracy_at([5.0], [5.0])[5.0] == 1.0


def test_horizontal_error_ignores_height_and_marks_failures():
    e = m.horizontal_error([[3.0, 4.0], [np.nan, np.nan]], [[0.0, 0.0], [1.0, 1.0]])
    assert e[0] == pytest.approx(5.0)
    assert np.isinf(e[1])


def test_pdm_hand_computed():
    # K = 3, weights 3, 2, 1.  R_i = d_i / w_i.
    d = [10.0, 50.0, 100.0]
    w = [100.0, 100.0, 50.0]
    s = [1 / (1 + math.exp(6 * (r - 0.9))) for r in (0.1, 0.5, 2.0)]
    expected = (3 * s[0] + 2 * s[1] + 1 * s[2]) / 6
    assert m.pdm_at_k(d, w, 3) == pytest.approx(expected, rel=1e-12)
    # s(0.9) is exactly one half: the alpha of the sigmoid
    assert m.pdm_at_k([90.0], [100.0], 1) == pytest.approx(0.5)


def test_pdm_missing_ranks_count_zero():
    full = m.pdm_at_k([0.0, 0.0], [10.0, 10.0], 2)
    short = m.pdm_at_k([0.0], [10.0], 2)
    s0 = 1 / (1 + math.exp(6 * (0 - 0.9)))
    assert full == pytest.approx(s0)
    assert short == pytest.approx(2 * s0 / 3)


def test_sdm_hand_computed():
    d = [0.0, 100.0]
    expected = (2 * 1.0 + 1 * math.exp(-5e-3 * 100.0)) / 3
    assert m.sdm_at_k(d, 2) == pytest.approx(expected)


def test_recall_and_score_retrieval():
    centres = np.array([[0, 0], [100, 0], [0, 100], [100, 100]], dtype=float)
    widths = np.full(4, 100.0)
    truth = (95.0, 90.0)           # nearest tile is 3
    sc = m.score_retrieval([1, 3, 0], centres, widths, truth)
    assert sc.recall == {1: False, 3: True, 5: True}
    d1 = math.hypot(5, 90)
    assert sc.pdm[1] == pytest.approx(1 / (1 + math.exp(6 * (d1 / 100 - 0.9))))
    # restricting the pool changes which tile is "nearest"
    sc2 = m.score_retrieval([1], centres, widths, truth, candidate_ids=[0, 1])
    assert sc2.recall[1] is True


def test_pdm_rejects_bad_widths():
    with pytest.raises(ValueError):
        m.pdm_at_k([1.0], [0.0], 1)


def test_retrieval_score_reports_the_nearest_tiles_rank():
    centres = np.array([[0.0, 0.0], [100.0, 0.0], [200.0, 0.0], [300.0, 0.0]])
    widths = np.full(4, 100.0)
    sc = m.score_retrieval([3, 2, 1], centres, widths, [205.0, 3.0])
    assert sc.nearest_rank == 1 and not sc.recall[1] and sc.recall[3]
    assert m.score_retrieval([3, 1], centres, widths, [205.0, 3.0]).nearest_rank == -1
