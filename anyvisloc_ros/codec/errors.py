"""The codec's one error type: the project's :class:`~anyvisloc_ros.errors.InputError`.

A message that cannot be used raises it with a short stable ``reason`` code (counted in
diagnostics, the NO_FIX reason of a node) and a message saying what was wrong with which field.
"""
from __future__ import annotations

from anyvisloc_ros.errors import InputError

__all__ = ['InputError']
