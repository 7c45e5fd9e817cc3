"""Has a file on disk changed since it was opened (docs/design.md, Faults)?

A stat per file (inode, size, mtime): cheap enough to call before every frame and on every
diagnostics tick.  An in-place rewrite changes size or mtime, a replacement by rename changes
the inode, a removal makes the stat fail; each is told apart in the description so the log
line says what happened to which file.
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path


@dataclass(frozen=True)
class FileSignature:
    inode: int
    size: int
    mtime_ns: int


def signature(path: Path) -> FileSignature | None:
    """The file's signature now, or None when it cannot be stat'ed (removed, unreadable folder)."""
    try:
        st = os.stat(path)
    except OSError:
        return None
    return FileSignature(st.st_ino, st.st_size, st.st_mtime_ns)


def describe_change(path: Path, before: FileSignature | None, after: FileSignature | None) -> str:
    """``'<path>: removed'``, ``'<path>: replaced (new inode)'``, ``'<path>: size 10 -> 0 bytes'`` ..."""
    if after is None:
        return f"{path}: removed"
    if before is None:
        return f"{path}: created"
    if after.inode != before.inode:
        return f"{path}: replaced (new inode, {after.size} bytes)"
    if after.size != before.size:
        return f"{path}: rewritten in place (size {before.size} -> {after.size} bytes)"
    return f"{path}: rewritten in place (modification time changed)"


class FileWatch:
    """Signatures of ``paths`` taken at :meth:`snapshot`; :meth:`changes` describes each file whose
    signature differs now.  A path may not exist at the snapshot (a cache not written yet)."""

    def __init__(self, paths=()):
        self._before: dict[Path, FileSignature | None] = {}
        self.snapshot(paths)

    @property
    def paths(self) -> list[Path]:
        return list(self._before)

    def snapshot(self, paths=None):
        """Take the signatures now (of ``paths``, or of the paths already watched)."""
        watched = [Path(p) for p in (self._before if paths is None else paths) if p is not None]
        self._before = {p: signature(p) for p in watched}

    def changes(self) -> list[str]:
        out = []
        for p, before in self._before.items():
            after = signature(p)
            if after != before:
                out.append(describe_change(p, before, after))
        return out
