"""Atomic file writes: write to a temporary file in the target folder, then ``os.replace``.

A reader never sees a half-written file; a crash leaves either the old file or none (plus, at worst, a
hidden ``.<name>.<random>.tmp`` file). Files get the usual permissions (the process umask applies).
"""
from __future__ import annotations

import os
import uuid
from pathlib import Path


def temp_path_beside(path: str | os.PathLike[str]) -> Path:
    """A fresh, not yet existing temporary file name in ``path``'s folder; ``os.replace`` it onto ``path``
    when done (for writers that want a file name, such as a recording sink)."""
    path = Path(path)
    return path.parent / f".{path.name}.{uuid.uuid4().hex[:12]}.tmp"


def atomic_write_bytes(path: str | os.PathLike[str], data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically; returns the path. The parent folder must exist."""
    path = Path(path)
    tmp = temp_path_beside(path)
    try:
        with open(tmp, "xb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return path


def atomic_write_text(path: str | os.PathLike[str], text: str, encoding: str = "utf-8") -> Path:
    """Write ``text`` to ``path`` atomically; returns the path."""
    return atomic_write_bytes(path, text.encode(encoding))
