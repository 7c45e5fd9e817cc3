"""The codec's one error type, :class:`anyvisloc_ros.errors.InputError` (re-exported here so the
codec's public surface names it)."""
from anyvisloc_ros.errors import InputError

__all__ = ['InputError']
