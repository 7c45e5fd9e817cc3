"""A DDS domain of its own for each node graph the tools (and the tests) start on this host.

Two evaluations with the same ``ROS_DOMAIN_ID`` see each other's nodes and topics, and a hash of
the process id cannot promise they differ.  ROS 2's ``domain_coordinator`` (the one launch_testing
uses) reserves a domain of 1-100 by holding a socket bound to a port of its own, so the claims of
other ROS test processes on the host are honoured too.  A claim is held until the process exits
(docs/design.md, Replay and evaluation).
"""
from __future__ import annotations

import contextlib

from domain_coordinator import domain_id

__all__ = ['claim_domain']

_held = contextlib.ExitStack()       # the reservations: a claimed domain stays this process's


def claim_domain() -> int:
    """A DDS domain no other claim on this host holds; a process's next claim gets another one.
    Raises RuntimeError when none is free."""
    return int(_held.enter_context(domain_id()))
