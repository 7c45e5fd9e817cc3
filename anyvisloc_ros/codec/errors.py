"""The codec's one error type."""
from __future__ import annotations


class InputError(ValueError):
    """A message that cannot be used.  ``reason`` is a short stable code (counted in diagnostics,
    the NO_FIX reason of a node); the message says what was wrong with which field."""

    def __init__(self, reason: str, message: str):
        super().__init__(message)
        self.reason = reason
