"""Writing a run folder atomically: built under a hidden temporary name beside the target, renamed when whole."""
from __future__ import annotations

import os
import shutil
import tempfile
from contextlib import contextmanager
from pathlib import Path


class OutputError(OSError):
    """The output folder cannot be created or written; the message names it."""


def check_writable_parent(out: Path) -> None:
    """Fail early, before a long flight, if ``out`` cannot be created."""
    if out.exists():
        raise OutputError(f"output folder {out} already exists; choose another --out or remove it")
    parent = out.parent if str(out.parent) else Path(".")
    try:
        parent.mkdir(parents=True, exist_ok=True)
        probe = tempfile.mkdtemp(prefix=".phonepilot-probe-", dir=parent)
        os.rmdir(probe)
    except OSError as e:
        raise OutputError(f"cannot write the output folder {out}: {e.strerror or e}") from None


@contextmanager
def staged_folder(out: Path):
    """Yield a temporary folder next to ``out``; on success rename it to ``out``, on any error remove it."""
    check_writable_parent(out)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.partial-", dir=out.parent if str(out.parent) else "."))
    try:
        yield tmp
        os.rename(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def default_out(root: Path, name: str) -> Path:
    """``root/name``, or ``root/name-2``, ``-3`` ... if taken."""
    out = root / name
    k = 2
    while out.exists():
        out = root / f"{name}-{k}"
        k += 1
    return out
