"""A CSV leader stream read in a child process while the caller goes on (``coarm follow``'s start-up).

``coarm follow`` spends 0.2-0.25 s building its follower (numba's registries
and cached kernels) and 0.06 s reading a 22 s stream at 500 Hz, one after the
other, on a machine with a second core idle. :class:`ReadAhead` forks a child
that runs :func:`coarm.io.read_leader_stream` meanwhile and sends the arrays
back through a pipe as ``.npy`` (``allow_pickle=False``: nothing from the
child can run code here); :meth:`ReadAhead.result` returns the stream the
call would have returned.

The child gives a result only when everything went well. Any failure (a bad
file, a fork that could not be made, a child that was killed, a stream that is
not a plain CSV one) leaves none, and :meth:`ReadAhead.result` then reads the
file in this process: the error a user sees is always the plain read's,
raised where the plain read would raise it.

It forks only where that is known to be safe and worth it: on Linux, from a
process with a single thread (a fork copies only the calling thread, so a
lock held by another, BLAS's say, would stay held in the child), and for a
``.csv`` file. Elsewhere it reads when :meth:`ReadAhead.result` is called.
"""

from __future__ import annotations

import io
import os
import signal

import numpy as np

from ..demonstrations import arm_names
from ..errors import InputError

#: Exit status of a child that sent its stream.
_SENT = 0


def _single_threaded():
    """Whether this process runs one thread (Linux: ``/proc/self/task``); False where that is not known."""
    try:
        return len(os.listdir("/proc/self/task")) == 1
    except OSError:
        return False


class ReadAhead:
    """Read a leader stream in a forked child; :meth:`result` gives it (or reads it here).

    Parameters
    ----------
    path : str or os.PathLike
    leaders : sequence of str
        The model's leader arms.
    fork : bool
        Whether it may fork at all (False: :meth:`result` is a plain read, for a
        program that is not a process of its own).
    **options
        As :func:`coarm.io.read_leader_stream` (``format``, ``stamps``, ...).

    Use it as a context: leaving the block kills a child whose stream was not
    taken (the command failed before it needed it).
    """

    def __init__(self, path, leaders, fork=True, **options):
        self._call = (path, leaders, options)
        self._pid = None
        self._fd = None
        self.forked = False
        self.from_child = False  # whether result() gave the child's stream
        try:
            self._leaders = arm_names(leaders)  # as the reader names them in the stream
        except InputError:
            return  # result() reads, and says what is wrong with the names
        fmt = options.get("format", "auto")
        plain_csv = fmt in ("auto", "csv", None) and os.fspath(path).lower().endswith(".csv")
        if not (fork and plain_csv and hasattr(os, "fork") and os.path.isfile(path) and _single_threaded()):
            return
        r, w = os.pipe()
        try:
            pid = os.fork()
        except OSError:  # no memory or process slots for a child: read here, later
            os.close(r)
            os.close(w)
            return
        if pid == 0:  # pragma: no cover - the child (coverage does not follow a fork)
            os.close(r)
            self._send(w)
        os.close(w)
        self._pid, self._fd, self.forked = pid, r, True

    def _send(self, fd):
        """In the child: read, send ``t``, ``states``, ``lines`` and the time origin, and end (never returns)."""
        from . import LeaderStream, read_leader_stream

        status = 1
        try:
            path, leaders, options = self._call
            stream = read_leader_stream(path, leaders, **options)
            if type(stream) is LeaderStream and stream.lines is not None:
                message = io.BytesIO()  # np.save needs a file it can seek in, which a pipe is not
                for array in (stream.t, stream.states, stream.lines, np.array([stream.time_origin_ns])):
                    np.save(message, array, allow_pickle=False)
                with os.fdopen(fd, "wb") as out:
                    out.write(message.getbuffer())
                status = _SENT
        except BaseException:  # noqa: BLE001 - whatever it was, the parent reads the file itself and says so
            pass
        finally:
            # at once: no atexit handlers, no flush of the buffers the parent's output left in this copy
            os._exit(status)

    def result(self):
        """The leader stream: the child's, or the file read here where the child gave none.

        Returns
        -------
        LeaderStream

        Raises
        ------
        InputError
            As :func:`coarm.io.read_leader_stream` (always raised by a read in this process).
        """
        from . import read_leader_stream

        path, leaders, options = self._call
        if self._pid is not None:
            pid, fd = self._pid, self._fd
            self._pid = self._fd = None
            try:
                with os.fdopen(fd, "rb") as f:
                    data = f.read()
            finally:
                _, status = os.waitpid(pid, 0)
            stream = self._received(data) if os.waitstatus_to_exitcode(status) == _SENT else None
            if stream is not None:
                self.from_child = True
                return stream
        return read_leader_stream(path, leaders, **options)

    def _received(self, data):
        """The stream in the child's message, or None for a message cut short."""
        from . import LeaderStream

        buffer = io.BytesIO(data)
        try:
            t, states, lines, origin = (np.load(buffer, allow_pickle=False) for _ in range(4))
        except (ValueError, OSError, EOFError):
            return None
        if origin.shape != (1,):
            return None
        return LeaderStream(t=t, states=states, leaders=self._leaders, source=os.fspath(self._call[0]), lines=lines,
                            time_origin_ns=int(origin[0]))  # fmt: skip

    def close(self):
        """Kill a child whose stream was not taken, and reap it."""
        if self._pid is None:
            return
        pid, fd = self._pid, self._fd
        self._pid = self._fd = None
        os.close(fd)
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:  # pragma: no cover - it ended on its own (still to be reaped)
            pass
        os.waitpid(pid, 0)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False
