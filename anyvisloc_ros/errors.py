"""The project's error types, in the one module every layer may import (docs/design.md, Bad input).

Each is raised for input the project cannot use and its message names the file, field or
parameter at fault, so a caller can report it without a traceback.  They all derive from
:class:`AnyVisLocError` (catch that at a command-line boundary) and from the built-in type
callers caught before these classes were gathered here (``ValueError`` for bad input,
``RuntimeError`` for a step that cannot run).

One error stays outside: ``tools/export/scripts/common.CheckError`` (an exported model disagrees with
PyTorch), because that module runs inside the export step's own venv, which has torch but not
this package.
"""
from __future__ import annotations

from pathlib import Path

__all__ = [
    'AnyVisLocError', 'AnyVisLocFormatError', 'BagReadError', 'ConfigError', 'ExportError',
    'GalleryCacheError', 'GeoAnchorError', 'InputError', 'ModelError', 'QueryGeometryError', 'RefMapError',
    'ReplayError',
]


class AnyVisLocError(Exception):
    """Base of every error below."""


class ConfigError(AnyVisLocError, ValueError):
    """An invalid config value.  The message names the parameter."""


class AnyVisLocFormatError(AnyVisLocError, ValueError):
    """A scene or sample file is malformed.  The message names the file and the field."""

    def __init__(self, path, field_name: str | None, problem: str):
        self.path = Path(path) if path is not None else None
        self.field = field_name
        where = f"{self.path}" + (f" [{field_name}]" if field_name else "")
        super().__init__(f"{where}: {problem}")


class RefMapError(AnyVisLocError, ValueError):
    """A reference map file is missing, unreadable or unsupported.  The message names it."""


class GeoAnchorError(AnyVisLocError, ValueError):
    """A CRS or anchor value is unusable.  The message names the field or parameter."""


class QueryGeometryError(AnyVisLocError, ValueError):
    """The prior gives no usable view of the ground (sky, horizon, degenerate height)."""


class GalleryCacheError(AnyVisLocError, RuntimeError):
    """A gallery cache file is stale or corrupt; callers rebuild it."""


class ModelError(AnyVisLocError, RuntimeError):
    """A model or the manifest is missing, corrupt, stale or does not match its contract."""


class InputError(AnyVisLocError, ValueError):
    """A message a node cannot use.  ``reason`` is a short code for counters and diagnostics."""

    def __init__(self, reason: str, message: str):
        super().__init__(message)
        self.reason = reason


class BagReadError(AnyVisLocError, ValueError):
    """A bag or one of its messages is unusable.  The message names the bag, topic or field."""


class ReplayError(AnyVisLocError, RuntimeError):
    """The replay cannot start or finish (bad option, unwritable output, no scene)."""


class ExportError(AnyVisLocError, RuntimeError):
    """A model cannot be exported (missing weights package, failed conversion)."""
