"""Reading and writing demonstrations, leader streams, follower output and model archives.

:func:`read_demonstrations` is the one entry point for demonstration sets; it
picks the reader from ``format`` or, with ``format="auto"``, from the path.
"""

from __future__ import annotations

import inspect
import os

from ..demonstrations import arm_names
from ..errors import InputError
from . import jigsaws, peeling, rosbag2
from .atomic import atomic_open, atomic_path, check_output, output_folder
from .csvfiles import (
    LeaderStream,
    follower_output_columns,
    follower_output_numbers,
    read_demonstrations_csv,
    read_leader_stream_csv,
    write_demonstrations_csv,
    write_follower_output_csv,
    write_leader_stream_csv,
)
from .npzfile import read_npz, write_npz

#: Demonstration readers by format name: ``reader(path, task=None, **options) -> DemonstrationSet``.
READERS = {
    "csv": read_demonstrations_csv,
    "jigsaws": jigsaws.read_jigsaws,
    "peeling": peeling.read_peeling,
    "rosbag2": rosbag2.read_rosbag2,
}

#: Leader stream readers by format name: ``reader(path, leaders, **options) -> LeaderStream``.
LEADER_STREAM_READERS = {
    "csv": read_leader_stream_csv,
    "rosbag2": rosbag2.read_rosbag2_leader_stream,
}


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
        csvs = [f for f in os.listdir(path) if f.lower().endswith(".csv")]
        hint = (
            "; a folder of CSV files is not read: put every demonstration in one CSV (its demo column names each)"
            if csvs
            else "; give --format"
        )
        raise InputError(
            f"is a folder, but not one coarm knows (a rosbag2 bag or a JIGSAWS task folder){hint}", file=path
        )
    for name, suffixes in _SUFFIXES:
        if lower.endswith(suffixes):
            return name
    return "csv"


# (format, probe(folder) -> bool), tried in order on a folder
_FOLDER_PROBES = [
    ("rosbag2", rosbag2.looks_like_rosbag2),
    ("jigsaws", jigsaws.looks_like_jigsaws),
]
# (format, file name endings), tried in order on a file; anything else is CSV
_SUFFIXES = [
    ("rosbag2", (".db3", ".mcap", ".bag")),  # a .bag is a ROS 1 bag, which the rosbag2 reader reads too
    ("jigsaws", (".txt", ".txt.gz")),
    ("peeling", (".mat",)),
]


def _call(reader, fmt, path, *args, **options):
    """Call a reader, turning an option it does not take into an InputError (not a TypeError).

    An option given as None counts as not given (the reader's default), so a
    command line can pass every option it has and let each reader take its own.
    """
    options = {k: v for k, v in options.items() if v is not None}
    params = inspect.signature(reader).parameters
    if not any(p.kind is p.VAR_KEYWORD for p in params.values()):
        unknown = sorted(set(options) - set(params))
        if unknown:
            known = [n for n, p in params.items() if p.default is not p.empty and n != "task"]
            raise InputError(
                f"option {unknown[0]!r} (--{unknown[0].replace('_', '-')}) does not apply to format {fmt!r} "
                f"(its options: {', '.join(known)})",
                file=path,
            )
    return reader(path, *args, **options)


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

    Raises
    ------
    InputError
        A missing file, an unknown format, an option the format's reader does not
        take, or the first problem in the content (file, line, column).
    """
    fmt = detect_format(path) if format == "auto" else format
    if fmt not in READERS:
        raise InputError(f"unknown format {fmt!r}; known: {', '.join(sorted(READERS))}")
    return _call(READERS[fmt], fmt, os.fspath(path), task=task, **options)


def write_demonstrations(path, demos):
    """Write a demonstration set as one CSV (DESIGN §3)."""
    write_demonstrations_csv(path, demos)


def read_leader_stream(path, leaders=("leader",), format="auto", **options):
    """Read a leader stream: a CSV (``t`` and the leader arms' pose columns) or a rosbag2 bag.

    Parameters
    ----------
    path : str or os.PathLike
    leaders : sequence of str, or str
        Leader arm names, as in the model (a string may list several, comma-separated).
    format : str
        ``"auto"`` or a key of :data:`LEADER_STREAM_READERS`.
    **options
        Passed to the reader (e.g. ``topics=`` for a bag).

    Returns
    -------
    LeaderStream

    Raises
    ------
    InputError
        As :func:`read_demonstrations`.
    """
    leaders = arm_names(leaders)  # "leader" is one arm, not six letters
    if format == "auto" and os.path.isdir(path) and not rosbag2.looks_like_rosbag2(path):
        raise InputError("is a folder, not a rosbag2 bag: a leader stream is a CSV file or a bag", file=os.fspath(path))
    fmt = detect_format(path) if format == "auto" else format
    if fmt not in LEADER_STREAM_READERS:
        raise InputError(
            f"cannot read a leader stream from format {fmt!r}; known: {', '.join(sorted(LEADER_STREAM_READERS))}",
            file=os.fspath(path),
        )
    return _call(LEADER_STREAM_READERS[fmt], fmt, os.fspath(path), leaders, **options)


__all__ = [
    "LEADER_STREAM_READERS",
    "READERS",
    "LeaderStream",
    "atomic_open",
    "atomic_path",
    "check_output",
    "output_folder",
    "detect_format",
    "follower_output_columns",
    "follower_output_numbers",
    "read_demonstrations",
    "read_leader_stream",
    "read_npz",
    "write_demonstrations",
    "write_follower_output_csv",
    "write_leader_stream_csv",
    "write_npz",
]
