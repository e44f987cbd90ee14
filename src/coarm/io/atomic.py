"""Writes that either complete or leave nothing behind.

Every file coarm writes goes to a temporary file in the destination folder and
is renamed into place only once fully written, so a failure (bad input found
half-way, a full disk, Ctrl-C) never leaves a partial output file.
"""

from __future__ import annotations

import contextlib
import os
import stat
import tempfile

from ..errors import InputError


def check_output(path, inputs=(), folder=False):
    """Refuse an output path that cannot or must not be written, before any work is done.

    Parameters
    ----------
    path : str or os.PathLike
        Where a command will write.
    inputs : sequence of str or os.PathLike
        The command's input files: writing onto one of them would destroy it.
    folder : bool
        The output is a folder (created with its parents if missing, :func:`output_folder`)
        instead of a file.

    Raises
    ------
    InputError
        The parent folder of a file does not exist; the path is a folder (for a
        file) or something else than a folder (for a folder); it exists but is not a regular file (a device, a
        FIFO, a socket: renaming onto it would replace it); or it is one of the
        inputs.
    """
    path = os.fspath(path)
    if folder:
        if os.path.exists(path) and not os.path.isdir(path):
            raise InputError("cannot write: exists and is not a folder", file=path)
        # a folder output (a bag) is replaced as a whole: no input may be it or lie inside it
        target = os.path.realpath(path)
        for source in inputs:
            real = os.path.realpath(os.fspath(source))
            if real == target or real.startswith(target + os.sep):
                raise InputError("cannot write: the command reads its input from here", file=path)
        return
    parent = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(parent):
        raise InputError(f"cannot write: folder {parent} does not exist", file=path)
    if os.path.isdir(path):
        raise InputError("cannot write: is a folder", file=path)
    if os.path.exists(path) and not stat.S_ISREG(os.stat(path).st_mode):
        raise InputError("cannot write: exists and is not a regular file (a device, a pipe?)", file=path)
    for source in inputs:
        with contextlib.suppress(OSError):
            if os.path.samefile(path, source):
                raise InputError("cannot write: this is an input of the command", file=path)


def output_folder(path):
    """Create the output folder ``path`` (and its parents) if missing; :class:`InputError` if it cannot be.

    Returns
    -------
    str
        ``path``.
    """
    path = os.fspath(path)
    check_output(path, folder=True)
    try:
        os.makedirs(path, exist_ok=True)
    except OSError as e:
        raise InputError(f"cannot create the folder: {e.strerror or e}", file=path) from None
    return path


@contextlib.contextmanager
def atomic_path(path):
    """Yield a temporary path beside ``path``; rename it onto ``path`` on success.

    The new file gets the permissions an ordinary ``open(path, "w")`` would give
    it: those of the file it replaces, or the default for a new file (umask).

    Parameters
    ----------
    path : str or os.PathLike
        Final destination.

    Yields
    ------
    tmp : str
        Where to write. Removed if the block raises.

    Raises
    ------
    InputError
        :func:`check_output` refuses ``path``, or the file system refuses
        (full disk, no permission): naming ``path``.
    """
    path = os.fspath(path)
    check_output(path)
    folder = os.path.dirname(os.path.abspath(path))
    base = os.path.basename(path)
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{base}.", suffix=".part", dir=folder)
    except OSError as e:
        raise InputError(f"cannot write: {e.strerror or e}", file=path) from None
    os.close(fd)
    try:
        yield tmp
        # mkstemp makes the file private (0600); give it the mode a plain open() would
        os.chmod(tmp, _mode_for(path))
        os.replace(tmp, path)
    except BaseException as e:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        if isinstance(e, OSError):
            raise InputError(f"cannot write: {e.strerror or e}", file=path) from e
        raise


def _mode_for(path):
    """Permission bits for a file written at ``path``: the old file's, or 0o666 less the umask."""
    try:
        return os.stat(path).st_mode & 0o7777
    except OSError:
        pass
    # the umask can only be read by setting it; 0o022 in between is the usual value anyway
    mask = os.umask(0o022)
    os.umask(mask)
    return 0o666 & ~mask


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
