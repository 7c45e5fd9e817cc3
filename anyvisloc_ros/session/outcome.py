"""What the localizer made of one image, and its per-frame status (docs/design.md, ROS interface).

The node publishes each :class:`Outcome` as one ``~/outcome`` status stamped with the image's
stamp: a FIX, a NO_FIX with its reason, or a frame the session dropped (stale, out of order).
The NavSatFix says only *that* a frame has no fix; this says *why*, frame by frame, so an
evaluation or a flight log can count NO_FIX by reason.  A frame overwritten in the one-slot
mailbox before the worker took it (the localizer was busy) has no outcome.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from anyvisloc_ros.core.result import Result
from anyvisloc_ros.session.diagnostics import Level, Status

__all__ = ['DROPPED', 'FIX', 'NO_FIX', 'Outcome', 'outcome_status']

FIX, NO_FIX, DROPPED = 'fix', 'no_fix', 'dropped'


@dataclass(frozen=True)
class Outcome:
    """What to publish for one image.  ``stamp`` is the image's header stamp object."""

    kind: str                        # FIX, NO_FIX or DROPPED (nothing published)
    stamp: object
    reason: str = ''
    detail: str = ''
    result: Result | None = None
    image: np.ndarray | None = None  # the decoded query, when there is one


def outcome_status(out: Outcome, name: str, hardware_id: str = '') -> Status:
    """The per-frame status: its message is ``fix`` or the NO_FIX / drop reason; the values carry
    the kind, the reason, the detail and, where the localizer ran, its inliers and sigma."""
    values = {'kind': out.kind, 'reason': out.reason, 'detail': out.detail[:400]}
    res = out.result
    if res is not None:
        values['inliers'] = str(res.n_inliers)
        if out.kind == FIX:
            values['sigma_xy_m'] = f"{res.sigma_xy:.2f}"
    level = Level.OK if out.kind == FIX else Level.WARN
    return Status(name, level, FIX if out.kind == FIX else out.reason or out.kind, hardware_id, values)
