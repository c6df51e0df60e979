"""The world the phone flies in (pybullet). Knows nothing of the phone's estimate."""
import os as _os
import sys as _sys


def _import_pybullet_quietly() -> None:
    """pybullet prints its build time to the C-level stderr on import; keep the CLI's output clean."""
    try:
        fd = _sys.stderr.fileno()
    except (AttributeError, OSError, ValueError):
        import pybullet  # noqa: F401
        return
    saved = _os.dup(fd)
    try:
        with open(_os.devnull, "w") as null:
            _os.dup2(null.fileno(), fd)
            import pybullet  # noqa: F401
    finally:
        _os.dup2(saved, fd)
        _os.close(saved)


_import_pybullet_quietly()
