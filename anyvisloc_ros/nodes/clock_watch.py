"""The node's clock for the session, and backward jumps of it (docs/design.md, Faults).

With ``use_sim_time`` the session measures liveness (image age, rates, the gallery publisher's
absence) on the node's clock, which follows /clock: a paused simulation is not a stalled
camera.  Without it, on the monotonic clock as before.
"""
from __future__ import annotations

import time
from collections.abc import Callable

from rclpy.clock import JumpThreshold
from rclpy.duration import Duration

from anyvisloc_ros.session.clock_jump import BACK_JUMP_S


def uses_sim_time(node) -> bool:
    return bool(node.get_parameter('use_sim_time').value)


def session_clock(node) -> Callable[[], float]:
    """Seconds on the node's (sim) clock under ``use_sim_time``, else ``time.monotonic``."""
    if not uses_sim_time(node):
        return time.monotonic
    clock = node.get_clock()
    return lambda: clock.now().nanoseconds * 1e-9


def on_back_jump(node, callback: Callable[[float], None]):
    """Call ``callback(delta_s)`` (delta < 0) after the node's clock steps back by more than
    BACK_JUMP_S.  Keep the returned handle: the callback is removed when it is collected."""
    threshold = JumpThreshold(min_forward=None, min_backward=Duration(nanoseconds=-int(BACK_JUMP_S * 1e9)),
                              on_clock_change=False)

    def post(jump):
        delta = jump.delta.nanoseconds * 1e-9
        if delta < 0:
            callback(delta)

    return node.get_clock().create_jump_callback(threshold, post_callback=post)
