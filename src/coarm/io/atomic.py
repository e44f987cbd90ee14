"""Writes that either complete or leave nothing behind.

Every file coarm writes goes to a temporary file in the destination folder and
is renamed into place only once fully written, so a failure (bad input found
half-way, a full disk, Ctrl-C) never leaves a partial output file.
"""

from __future__ import annotations

import contextlib
import os
import tempfile

from ..errors import InputError


@contextlib.contextmanager
def atomic_path(path):
    """Yield a temporary path beside ``path``; rename it onto ``path`` on success.

    Parameters
    ----------
    path : str or os.PathLike
        Final destination.

    Yields
    ------
    tmp : str
        Where to write. Removed if the block raises.
    """
    path = os.fspath(path)
    folder = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(folder):
        raise InputError(f"cannot write {path}: folder {folder} does not exist")
    base = os.path.basename(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{base}.", suffix=".part", dir=folder)
    os.close(fd)
    # mkstemp makes the file private (0600); give it the mode a plain open() would
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o666 & ~umask)
    try:
        yield tmp
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


@contextlib.contextmanager
def atomic_open(path, mode="w", **kwargs):
    """Open a temporary file beside ``path`` and rename it onto ``path`` when closed cleanly.

    Parameters
    ----------
    path : str or os.PathLike
    mode : str
        ``"w"`` or ``"wb"``.
    **kwargs
        Passed to :func:`open` (e.g. ``newline=""``).
    """
    with atomic_path(path) as tmp, open(tmp, mode, **kwargs) as f:
        yield f
