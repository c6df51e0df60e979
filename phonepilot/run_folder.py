"""Writing a run folder atomically: built under a hidden temporary name beside the target, renamed when whole.

Nothing is created before the flight: :func:`check_can_create` only looks; :func:`staged_folder` creates the
parents and the temporary folder when there is something to write.
"""
from __future__ import annotations

import os
import shutil
import tempfile
from contextlib import contextmanager
from pathlib import Path


class OutputError(OSError):
    """The output cannot be created or written; the message names it."""


def check_can_create(path: Path, what: str = "output folder") -> None:
    """Fail early, before a long flight, if ``path`` exists or could not be created. Creates nothing."""
    path = Path(path)
    if path.exists():
        raise OutputError(f"{what} {path} already exists; choose another or remove it")
    ancestor = path.absolute().parent
    while not ancestor.exists():
        ancestor = ancestor.parent
    if not ancestor.is_dir():
        raise OutputError(f"cannot write the {what} {path}: {ancestor} is not a folder")
    if not os.access(ancestor, os.W_OK | os.X_OK):
        raise OutputError(f"cannot write the {what} {path}: {ancestor} is not writable")


@contextmanager
def staged_folder(out: Path):
    """Yield a temporary folder next to ``out``; on success rename it to ``out``, on any error remove it
    (and any parent folders this call created)."""
    out = Path(out)
    check_can_create(out)
    parent = out.absolute().parent
    created = []
    p = parent
    while not p.exists():
        created.append(p)
        p = p.parent
    try:
        parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.partial-", dir=parent))
    except OSError as e:
        _remove_empty(created)
        raise OutputError(f"cannot write the output folder {out}: {e.strerror or e}") from None
    try:
        yield tmp
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o777 & ~umask)  # mkdtemp makes 0700; a run folder gets the usual permissions
        os.rename(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        _remove_empty(created)
        raise


def _remove_empty(folders: list[Path]) -> None:
    for p in folders:  # innermost first
        try:
            p.rmdir()
        except OSError:
            break


def default_out(root: Path, name: str) -> Path:
    """``root/name``, or ``root/name-2``, ``-3`` ... if taken."""
    out = root / name
    k = 2
    while out.exists():
        out = root / f"{name}-{k}"
        k += 1
    return out
