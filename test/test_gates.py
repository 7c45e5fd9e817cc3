"""Each quality gate on its own (core/gates.py): a GateInputs record just inside and just
outside its threshold, the order the gates are tried in, what they report, and why an
unsolved frame fails."""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from anyvisloc_ros.config import GateConfig
from anyvisloc_ros.core import gates
from anyvisloc_ros.core.camera import attitude_to_R
from anyvisloc_ros.core.gates import GATES, GateInputs, Rival, judge
from anyvisloc_ros.core.result import Candidate, Reason

LIMITS = GateConfig()   # min_inliers 35, ratio 0.10, rms 5 px, 10 deg, 15 m (+10 %), 40 m/s, 0.5, 20 m, 15 m


def passing(**over) -> GateInputs:
    """A record every gate passes; ``over`` moves one value."""
    v = dict(limits=LIMITS, n_inliers=100, n_matches=200, reproj_rms=1.0, position=np.array([50.0, -50.0, 130.0]),
             map_bounds=(0.0, -100.0, 100.0, 0.0), height_agl_m=100.0, altitude_error_m=1.0, sigma_xy_m=2.0,
             attitude_error_deg=1.0, implied_speed_mps=5.0, since_last_fix_s=1.0, jump_rejections=0,
             best_score=100, rivals=())
    v.update(over)
    return GateInputs(**v)


def test_a_good_record_passes_every_gate():
    v = passing()
    assert [gate(v) for gate, _ in GATES] == [None] * len(GATES)
    verdict = judge(v)
    assert verdict.reason is None and verdict.detail == ''
    assert verdict.values == {'inliers': 100, 'inlier_ratio': 0.5, 'reproj_rms': 1.0, 'attitude_error_deg': 1.0,
                              'altitude_error_m': 1.0, 'implied_speed_mps': 5.0, 'sigma_xy_m': 2.0}


# (gate, reason, field values just inside, field values just outside)
EDGES = [
    (gates.inlier_gate, Reason.FEW_INLIERS, {'n_inliers': 35}, {'n_inliers': 34}),
    (gates.inlier_ratio_gate, Reason.LOW_INLIER_RATIO, {'n_inliers': 40, 'n_matches': 400},
     {'n_inliers': 40, 'n_matches': 401}),
    (gates.reprojection_gate, Reason.HIGH_REPROJECTION, {'reproj_rms': 5.0}, {'reproj_rms': 5.001}),
    (gates.map_gate, Reason.OFF_MAP, {'position': np.array([100.0, -100.0, 130.0])},
     {'position': np.array([100.01, -50.0, 130.0])}),
    (gates.map_gate, Reason.OFF_MAP, {'position': np.array([0.0, 0.0, 130.0])},
     {'position': np.array([50.0, 0.01, 130.0])}),
    (gates.attitude_gate, Reason.ATTITUDE_MISMATCH, {'attitude_error_deg': 10.0}, {'attitude_error_deg': 10.01}),
    # 15 m + 10 % of the 100 m height
    (gates.altitude_gate, Reason.ALTITUDE_MISMATCH, {'altitude_error_m': 25.0}, {'altitude_error_m': 25.01}),
    (gates.jump_gate, Reason.JUMP, {'implied_speed_mps': 40.0}, {'implied_speed_mps': 40.01}),
    (gates.jump_gate, Reason.JUMP, {'implied_speed_mps': 90.0, 'since_last_fix_s': 30.0},
     {'implied_speed_mps': 90.0, 'since_last_fix_s': 29.9}),
    (gates.jump_gate, Reason.JUMP, {'implied_speed_mps': 90.0, 'jump_rejections': 3},
     {'implied_speed_mps': 90.0, 'jump_rejections': 2}),
    (gates.sigma_gate, Reason.UNCERTAIN, {'sigma_xy_m': 15.0}, {'sigma_xy_m': 15.01}),
    (gates.sigma_gate, Reason.UNCERTAIN, {'sigma_xy_m': 0.5}, {'sigma_xy_m': math.nan}),
]


@pytest.mark.parametrize('gate, reason, inside, outside', EDGES,
                         ids=[f"{e[0].__name__}-{k}" for k, e in enumerate(EDGES)])
def test_gate_threshold(gate, reason, inside, outside):
    assert gate(passing(**inside)) is None
    failed = gate(passing(**outside))
    assert failed is not None and failed[0] is reason and failed[1]
    # the record that fails this gate passes all the others before it, so judge names this reason
    assert judge(passing(**outside)).reason is reason


def test_gates_without_a_value_pass():
    """No attitude prior, no earlier fix: nothing to compare, nothing reported."""
    v = passing(attitude_error_deg=None, implied_speed_mps=None, since_last_fix_s=math.inf)
    assert gates.attitude_gate(v) is None and gates.jump_gate(v) is None
    assert set(judge(v).values) == {'inliers', 'inlier_ratio', 'reproj_rms', 'altitude_error_m', 'sigma_xy_m'}


def test_detail_texts():
    assert gates.inlier_gate(passing(n_inliers=20)) == (Reason.FEW_INLIERS, "20 inliers < 35")
    assert gates.jump_gate(passing(implied_speed_mps=123.4)) == (
        Reason.JUMP, "123 m/s implied by the jump from the last fix")
    assert gates.map_gate(passing(position=np.array([-20.0, 5.0, 0.0]))) == (
        Reason.OFF_MAP, "solved position (-20, 5) is off the map")


def _rival(score=60, tile_distance_m=200.0, tile_size_m=150.0, pose_distance_m=None) -> Rival:
    return Rival(tile_distance_m=tile_distance_m, tile_size_m=tile_size_m, pose_distance_m=pose_distance_m,
                 score=score)


@pytest.mark.parametrize('rival, ambiguous', [
    (_rival(score=49), False),                        # below half the best's 100
    (_rival(score=50), True),                         # at half
    (_rival(tile_distance_m=150.0), False),           # its tile overlaps the best's: the same place
    (_rival(tile_distance_m=150.1), True),
    (_rival(pose_distance_m=20.0), False),            # solved to the same spot
    (_rival(pose_distance_m=20.1), True),
])
def test_ambiguity_gate(rival, ambiguous):
    v = passing(rivals=(_rival(score=10), rival))
    assert v.runner_up_score == (rival.score if ambiguous else None)
    failed = gates.ambiguity_gate(v)
    if ambiguous:
        assert failed == (Reason.AMBIGUOUS, f"a tile elsewhere scores {rival.score} against the best's 100 "
                                            f"(ratio gate 0.5)")
        assert judge(v).values['runner_up_score'] == rival.score
    else:
        assert failed is None and 'runner_up_score' not in judge(v).values


def test_first_failed_gate_names_the_reason_and_later_values_are_not_reported():
    v = passing(n_inliers=10, reproj_rms=9.0, altitude_error_m=99.0, sigma_xy_m=99.0)
    verdict = judge(v)
    assert verdict.reason is Reason.FEW_INLIERS
    assert verdict.values == {'inliers': 10, 'inlier_ratio': 0.05, 'reproj_rms': 9.0}
    verdict = judge(dataclasses.replace(v, n_inliers=100, reproj_rms=1.0))
    assert verdict.reason is Reason.ALTITUDE_MISMATCH
    assert verdict.values['altitude_error_m'] == 99.0 and 'sigma_xy_m' not in verdict.values


def test_attitude_error_by_prior_mode():
    R_pnp = attitude_to_R(0.0, 30.0, 100.0)
    R_prior = attitude_to_R(0.0, 34.0, 10.0)
    assert gates.attitude_error_deg(R_pnp, R_prior, 'p') == pytest.approx(4.0, abs=1e-6)   # tilt only
    assert gates.attitude_error_deg(R_pnp, R_prior, 'yp') > 80.0


def _cand(n_matches=50, n_agree=-1) -> Candidate:
    return Candidate(tile_id=0, rank=0, similarity=0.9, hypothesis=0, n_matches=n_matches, n_agree=n_agree)


def test_unsolved_reasons():
    assert gates.unsolved(_cand(n_matches=5), [_cand(n_matches=5)], 17) == (
        Reason.FEW_MATCHES, "best candidate: 5 matches")
    reason, detail = gates.unsolved(_cand(n_agree=16), [_cand(n_agree=16), _cand(n_agree=3)], 17)
    assert reason is Reason.NO_CONSISTENT_CANDIDATE and "(best: 16 of 50)" in detail
    # one candidate agreed (or was not checked): its PnP failed
    assert gates.unsolved(_cand(n_agree=16), [_cand(n_agree=16), _cand(n_agree=17)], 17)[0] is Reason.PNP_FAILED
    assert gates.unsolved(_cand(), [_cand()], 17) == (Reason.PNP_FAILED, "best candidate: 50 matches, no PnP solution")
