"""Writing output files whole or not at all: a temporary file beside the target, renamed over it.

A run killed at any point (SIGKILL included) leaves either the previous file or the new one,
never half of one; a failed write removes its temporary file.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Callable
from pathlib import Path

__all__ = ["write_atomic"]


def write_atomic(path: str | Path, write: Callable[[Path], object]) -> Path:
    """Write ``path`` through ``write(tmp)``, then make it appear at once.

    Parameters
    ----------
    path : str or Path
        The target; its folder is created when missing.
    write : callable
        Called with the temporary path: a hidden file beside the target ending in ``.tmp``, so
        that listings of ``*.json`` or ``*.ply`` never take a half-written file (or one a killed
        run left) for an output.

    Returns
    -------
    Path
        ``path``, written, flushed to disk (fsync) and readable by others (mode 644).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        write(Path(tmp))
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path
