"""Reading and writing demonstrations, leader streams, follower output and model archives.

:func:`read_demonstrations` is the one entry point for demonstration sets; it
picks the reader from ``format`` or, with ``format="auto"``, from the path.
"""

from __future__ import annotations

import os

from ..errors import InputError
from .atomic import atomic_open, atomic_path
from .csvfiles import (
    LeaderStream,
    follower_output_columns,
    read_demonstrations_csv,
    read_leader_stream_csv,
    write_demonstrations_csv,
    write_follower_output_csv,
    write_leader_stream_csv,
)
from .npzfile import read_npz, write_npz

#: Demonstration readers by format name: ``reader(path, task=None, **options) -> DemonstrationSet``.
READERS = {"csv": read_demonstrations_csv}


def detect_format(path):
    """Guess a demonstration file's format from its path.

    Parameters
    ----------
    path : str or os.PathLike

    Returns
    -------
    str
        A key of :data:`READERS`.
    """
    path = os.fspath(path)
    if not os.path.exists(path):
        raise InputError("no such file or folder", file=path)
    lower = path.lower()
    if os.path.isdir(path):
        for name, probe in _FOLDER_PROBES:
            if probe(path):
                return name
        raise InputError(
            "is a folder, but not one coarm knows (a rosbag2 bag or a JIGSAWS task folder); "
            "give --format", file=path
        )
    for name, suffixes in _SUFFIXES:
        if lower.endswith(suffixes):
            return name
    return "csv"


_FOLDER_PROBES = []
_SUFFIXES = []


def read_demonstrations(path, task=None, format="auto", **options):
    """Read a demonstration set.

    Parameters
    ----------
    path : str or os.PathLike
        A CSV file (DESIGN §3), or another format a reader is registered for.
    task : Task, optional
        Leader and follower arms.
    format : str
        ``"auto"`` or a key of :data:`READERS`.
    **options
        Passed to the reader.

    Returns
    -------
    DemonstrationSet
    """
    fmt = detect_format(path) if format == "auto" else format
    if fmt not in READERS:
        raise InputError(f"unknown format {fmt!r}; known: {', '.join(sorted(READERS))}")
    return READERS[fmt](path, task=task, **options)


def write_demonstrations(path, demos):
    """Write a demonstration set as one CSV (DESIGN §3)."""
    write_demonstrations_csv(path, demos)


def read_leader_stream(path, leaders=("leader",)):
    """Read a leader stream CSV (``t`` and the leader arms' pose columns)."""
    return read_leader_stream_csv(path, leaders)


__all__ = [
    "READERS",
    "LeaderStream",
    "atomic_open",
    "atomic_path",
    "detect_format",
    "follower_output_columns",
    "read_demonstrations",
    "read_leader_stream",
    "read_npz",
    "write_demonstrations",
    "write_follower_output_csv",
    "write_leader_stream_csv",
    "write_npz",
]
