"""Atomic file writes: a temporary file in the target's folder, fsync, rename, fsync of the folder.

A crash or a kill leaves either the old file or the new one, never a half-written one; readers
never see a partial file. Every writer of results, checkpoints, calibration and generated assets
goes through here (the leaderboard's never-overwrite ``add`` uses hard links on purpose instead).
:func:`check_writable_folder` tells, before any work, whether an output folder can be written.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path


class FolderError(ValueError):
    """An output folder that cannot be written in; the message names the flag, the folder and the cause."""


def check_writable_folder(folder: Path | str, flag: str = "--out") -> None:
    """Check, creating nothing, that ``folder`` is or can become a folder to write in: its deepest
    existing part must be a folder in which a file can be made; :class:`FolderError` otherwise."""
    d = Path(folder)
    base = next(p for p in [d, *d.parents] if p.exists() or p == Path(p.anchor or "."))
    if not base.is_dir():
        where = "is a file" if base == d else f"lies under {base}, which is a file"
        raise FolderError(f"{flag} {d}: {where}, not a folder")
    try:
        with tempfile.TemporaryFile(dir=base):
            pass
    except OSError as exc:
        raise FolderError(f"{flag} {d}: cannot write in {base} ({exc.strerror or exc})") from None


def atomic_write_bytes(path: Path | str, data: bytes) -> None:
    """Write ``data`` to ``path`` through a temporary file in the same folder, fsync, then rename."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        os.chmod(tmp, 0o644)
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    try:  # make the rename itself durable
        dfd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(dfd)
        finally:
            os.close(dfd)
    except OSError:
        pass


def atomic_write_text(path: Path | str, text: str) -> None:
    """:func:`atomic_write_bytes` of ``text`` encoded as UTF-8."""
    atomic_write_bytes(path, text.encode("utf-8"))
