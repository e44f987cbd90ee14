"""CSV files of the contract (DESIGN §3): demonstration sets, leader streams, follower output.

Demonstrations, one file for a whole set, one row per sample::

    demo,t,leader.x,leader.y,leader.z,leader.qw,leader.qx,leader.qy,leader.qz,follower.x,...,follower.grasper

Column names are ``ARM.CHANNEL``; the column order is free. Pose channels are
``x y z qw qx qy qz`` (metres, unit quaternion scalar first); any other channel
of an arm is a scalar channel, named like an arm (letters, digits, ``_`` or
``-``). Columns of arms the task does not name, and
columns without a dot other than ``demo`` and ``t``, are ignored. Rows of one
demonstration need not be contiguous but must be in increasing ``t``.

Files are UTF-8 (a byte-order mark, as spreadsheet programs write, is
accepted; UTF-16 is refused by name), comma-separated, with any line ends.
Blank lines and rows of empty cells are skipped but counted. Quoting is
strict: a quote left open or text after a closing quote is an error, never a
silently merged cell.

Every problem is reported as one :class:`~coarm.errors.InputError` naming the
file, the line as an editor counts it (header = line 1) and the column.
"""

from __future__ import annotations

import csv
import io
import os
from dataclasses import dataclass
from decimal import Decimal, InvalidOperation

import numpy as np

from ..demonstrations import (
    MIN_SAMPLES,
    NORM_SLACK,
    UNIT_TOLERANCE,
    ArmTrajectory,
    Demonstration,
    DemonstrationSet,
    Task,
    arm_names,
    channel_name_problem,
    quaternion_norm_problem,
)
from ..errors import InputError
from ..geometry import MAX_POSITION, POSE_CHANNELS
from .atomic import atomic_open

_MISSING_WORDS = {"", "nan", "-nan", "+nan", "inf", "+inf", "-inf", "infinity", "-infinity", "+infinity", "na"}


def _read_text(path):
    """Whole file as text, with a clear error for anything that is not UTF-8 text."""
    path = os.fspath(path)
    if not os.path.exists(path):
        raise InputError("no such file", file=path)
    if os.path.isdir(path):
        raise InputError("is a folder, not a CSV file", file=path)
    try:
        with open(path, "rb") as f:
            raw = f.read()
    except OSError as e:
        raise InputError(f"cannot read: {e.strerror}", file=path) from None
    problem = _encoding_problem(raw)
    if problem:
        raise InputError(problem, file=path)
    try:
        # utf-8-sig drops the byte-order mark spreadsheet programs write
        return raw.decode("utf-8-sig")
    except UnicodeDecodeError as e:
        line, column = _locate_byte(raw, e.start)
        raise InputError(
            f"byte {raw[e.start]:#04x} is not UTF-8 text; save the file as UTF-8 (it may be Latin-1 or Windows-1252)",
            file=path,
            line=line,
            column=column,
        ) from None


def _encoding_problem(raw):
    """Why ``raw`` is plainly not UTF-8 text (UTF-16, UTF-32, binary), or None."""
    save = "save it as UTF-8 (plain) CSV"
    if raw.startswith((b"\xff\xfe\x00\x00", b"\x00\x00\xfe\xff")):
        return f"is UTF-32 encoded; {save}"
    if raw.startswith((b"\xff\xfe", b"\xfe\xff")):
        return f"is UTF-16 encoded; {save}"
    head = raw[:4096]
    if b"\x00" not in head:
        return None
    # UTF-16 text without a byte-order mark: every other byte of a CSV's ASCII is NUL
    for half in (head[0::2], head[1::2]):
        if len(half) >= 2 and half.count(0) >= 0.9 * len(half):
            return f"is UTF-16 encoded (without a byte-order mark); {save}"
    return "is not a text file (it contains NUL bytes)"


def _line_breaks(raw):
    return raw.count(b"\n") + raw.count(b"\r") - raw.count(b"\r\n")


def _locate_byte(raw, at):
    """Editor line and column name of byte offset ``at``; the column by counting commas, None if unknown."""
    line = _line_breaks(raw[:at]) + 1
    start = max(raw.rfind(b"\n", 0, at), raw.rfind(b"\r", 0, at)) + 1
    # the header is the first line that is not blank
    first = len(raw) - len(raw.lstrip())
    head_start = max(raw.rfind(b"\n", 0, first), raw.rfind(b"\r", 0, first)) + 1
    head_end = min(k for k in (raw.find(b"\n", first), raw.find(b"\r", first), len(raw)) if k >= 0)
    if at < head_end:
        return line, None
    try:
        header = next(csv.reader([raw[head_start:head_end].decode("utf-8-sig")]))
    except (UnicodeDecodeError, csv.Error, StopIteration):
        return line, None
    cells_before = raw[start:at].count(b",")
    return line, _column_name([h.strip() for h in header], cells_before) if cells_before < len(header) else None


def _column_name(header, k):
    """Name of column ``k`` for a message; a column the header leaves unnamed by its position."""
    return header[k] or f"#{k + 1} (unnamed in the header)"


#: Separators people use instead of commas, named for messages.
_SEPARATORS = {";": "semicolons", "\t": "tabs", "|": "'|' characters"}


def _plural(n, word):
    return f"{n} {word}" if n == 1 else f"{n} {word}s"


def _csv_problem(error):
    text = str(error)
    if "unexpected end of data" in text:
        return "a quoted cell is never closed: is a closing quote missing?"
    if "expected after" in text:
        return f"text after a closing quote: a quoted cell must end at a comma ({text})"
    return f"not valid CSV: {text}"


def _rows(path, text):
    """Header and data rows, each row with the line it starts on; blank lines skipped.

    Returns
    -------
    header : list of str
    header_line : int
    rows : list of list of str
    lines : ndarray of int, shape (len(rows),)
    """
    if not text.strip():
        raise InputError("file is empty", file=path)
    header, header_line = None, None
    rows, lines = [], []
    start = end = 0  # first and last physical line of the row
    try:
        for row, start, end in _physical_rows(text):
            if (len(row) <= 1 or not row[0].strip()) and not any(c.strip() for c in row):
                continue  # a blank line, or a row of empty cells
            if end != start:
                # no cell of a coarm file holds a line break: this is a quote left open
                raise InputError(
                    f"a quoted cell runs from here to line {end}: is a closing quote missing?", file=path, line=start
                )
            if header is None:
                header, header_line = row, start
            else:
                rows.append(row)
                lines.append(start)
    except csv.Error as e:
        raise InputError(_csv_problem(e), file=path, line=end + 1) from None
    if header is None:
        raise InputError("file is empty (it holds only empty cells)", file=path)
    header = [h.strip() for h in header]
    if len(header) == 1:
        for sep, name in _SEPARATORS.items():
            if sep in header[0]:
                raise InputError(
                    f"is not comma-separated: its header is one column with {name} in it; "
                    "coarm reads comma-separated CSV",
                    file=path,
                    line=header_line,
                )
    seen = set()
    for h in header:
        if h in seen and h:
            raise InputError("column appears twice in the header", file=path, line=header_line, column=h)
        seen.add(h)
    n = len(header)
    for row, line in zip(rows, lines):
        if len(row) != n:
            raise _row_length_error(path, line, header, row)
    return header, header_line, rows, np.asarray(lines, dtype=np.int64)


def _plain(text):
    """No quote, carriage return or NUL, and no cell that starts with a space: the csv module would only split it."""
    return not (text.startswith(" ") or any(c in text for c in ('"', "\r", "\x00", ", ", "\n ")))


def _physical_rows(text, plain=None):
    """``(cells, first line, last line)`` of every CSV record of ``text``, as the csv module reads them.

    The csv module (strict quoting, spaces at the start of a cell skipped)
    reads every file but a plain one (:func:`_plain`), which is split at its
    line breaks and commas instead: the same records (each one line) in
    17 ms rather than 23-30 for a 22 s leader stream at 500 Hz.
    ``plain`` forces one way (tests).
    """
    if plain is None:
        plain = _plain(text)
    if plain:
        lines = text.split("\n")
        if lines[-1] == "":
            lines.pop()  # the line break that ends the last line starts no record
        for k, line in enumerate(lines, 1):
            yield (line.split(",") if line else []), k, k  # an empty line is no cell, as csv has it
        return
    # strict: a malformed quote is an error, not a silently merged cell
    reader = csv.reader(io.StringIO(text, newline=""), strict=True, skipinitialspace=True)
    end = 0  # last physical line read
    for row in reader:
        start, end = end + 1, reader.line_num
        yield row, start, end


def _row_length_error(path, line, header, row):
    n, k = len(header), len(row)
    said = f"row has {_plural(k, 'cell')}, the header has {n}"
    if k > n:
        return InputError(f"{said}: an unquoted ',' in a cell, or one ',' too many?", file=path, line=line)
    if k == 1:
        sep = next((s for s in _SEPARATORS if s in row[0]), None)
        if sep is not None:
            return InputError(f"{said}: is it separated by {sep!r} instead of ','?", file=path, line=line)
    return InputError(f"{said}: no cell for this column", file=path, line=line, column=_column_name(header, k))


def _arms_in_header(header):
    """``{arm: {channel: column index}}`` for every ``ARM.CHANNEL`` column."""
    arms = {}
    for i, h in enumerate(header):
        if "." in h:
            arm, channel = h.split(".", 1)
            arms.setdefault(arm, {})[channel] = i
    return arms


def _require_arm(
    path, header_line, arms, name,
    hint="name the arms: --leader/--follower on the command line, task=coarm.Task(leaders, followers) in Python",
):  # fmt: skip
    if name not in arms:
        present = ", ".join(sorted(arms)) or "none"
        raise InputError(
            f"no columns for arm {name!r} (arms in the file: {present}); {hint}",
            file=path,
            line=header_line,
            column=f"{name}.x",
        )
    for c in POSE_CHANNELS:
        if c not in arms[name]:
            raise InputError("missing column", file=path, line=header_line, column=f"{name}.{c}")


def _numbers(path, rows, lines, col_index, col_name, missing_ok=False):
    """One column as floats, with the first bad cell located by line."""
    cells = [r[col_index].strip() for r in rows]
    joined = "".join(cells)
    # Python and NumPy read "1_000" as 1000 and Arabic-Indic or full-width digits as digits; no CSV writer
    # writes either, so such a cell is a typo or damage, not a number
    if "_" in joined or not joined.isascii():
        k = next(k for k, c in enumerate(cells) if "_" in c or not c.isascii())
        raise InputError(f"{cells[k][:40]!r} is not a number", file=path, line=int(lines[k]), column=col_name)
    try:
        values = np.array(cells, dtype=float)
    except ValueError:
        values = np.empty(len(cells))
        for k, c in enumerate(cells):
            try:
                values[k] = float(c)
            except ValueError:
                if missing_ok and c.lower() in _MISSING_WORDS:
                    values[k] = np.nan
                    continue
                what = "empty cell" if not c else f"{c[:40]!r} is not a number"
                raise InputError(what, file=path, line=int(lines[k]), column=col_name) from None
    return values


#: Time stamps beyond this many seconds (11.6 days) are a clock's epoch, not a recording's elapsed time.
EPOCH_TIME = 1e6


def stamp_seconds(t, time_origin_ns=0):
    """Seconds since ``time_origin_ns`` as stamps on the source's clock: floats nearest the exact stamps.

    Parameters
    ----------
    t : ndarray, shape (k,)
        Seconds since the origin (finite).
    time_origin_ns : int
        Nanoseconds of ``t = 0``; with 0, ``t`` is returned as it is.

    Returns
    -------
    ndarray, shape (k,)
    """
    t = np.asarray(t, dtype=float)
    if not time_origin_ns:
        return t
    # at 1.7e9 s a float resolves 2.4e-7 s: origin + t in floats would round twice, so each stamp is an
    # exact integer of nanoseconds first, and one correctly rounded conversion to seconds
    origin = int(time_origin_ns)  # a Python int: a millisecond epoch (1.7e21 ns) overflows int64
    return np.array([float(Decimal(origin + int(n)).scaleb(-9)) for n in np.rint(t * 1e9)])


def _epoch_stamps(cells):
    """``(origin_ns, seconds since it)`` of decimal stamps, exact to the nanosecond; None if one is unreadable."""
    try:
        origin = Decimal(cells[0]).quantize(Decimal("1e-9"))
        return int(origin.scaleb(9)), np.array([float(Decimal(c) - origin) for c in cells])
    except (InvalidOperation, ValueError):
        return None


def _demo_times(path, rows, lines, col_index):
    """The ``t`` column; stamps at a clock's epoch (e.g. Unix seconds) made exact relative to the first.

    At 1.7e9 s a float64 resolves only 2.4e-7 s: parsed as floats, the steps
    between samples would carry that rounding into the sample period and the
    DMP fit's derivatives. The decimal text is exact, so the differences are
    taken there (a model depends only on time within each demonstration).
    """
    t = _numbers(path, rows, lines, col_index, "t")
    finite = t[np.isfinite(t)]
    if not (finite.size and np.max(np.abs(finite)) > EPOCH_TIME):
        return t
    exact = _epoch_stamps([r[col_index].strip() for r in rows])
    # a cell Decimal cannot read but float can: keep the floats (the checks below still run)
    return t if exact is None else exact[1]


def read_demonstrations_csv(path, task=None, min_samples=MIN_SAMPLES, unit_tolerance=UNIT_TOLERANCE):
    """Read a demonstration set from one CSV file (DESIGN §3).

    Parameters
    ----------
    path : str or os.PathLike
    task : Task, optional
        Leader and follower arms; default ``leader`` and ``follower``.
    min_samples : int, optional
        Fewest samples a demonstration may have.
    unit_tolerance : float, optional
        Quaternions within this of unit norm are normalized, others rejected.

    Returns
    -------
    DemonstrationSet
        Time stamps as written, except in a file whose stamps go beyond
        :data:`EPOCH_TIME` (a clock's epoch, e.g. Unix seconds): there they are
        read exactly relative to the file's first stamp.

    Raises
    ------
    InputError
        The first problem found: file, line (header = 1), column, what is wrong.
    """
    path = os.fspath(path)
    task = Task() if task is None else task
    header, header_line, rows, lines = _rows(path, _read_text(path))
    for need in ("demo", "t"):
        if need not in header:
            raise InputError("missing column", file=path, line=header_line, column=need)
    if not rows:
        raise InputError("has a header but no data rows", file=path, line=header_line)
    arms = _arms_in_header(header)
    for name in task.arms:
        _require_arm(path, header_line, arms, name)
        for channel in arms[name]:
            problem = None if channel in POSE_CHANNELS else channel_name_problem(channel)
            if problem is not None:
                message = f"scalar channel name {channel!r} {problem}"
                raise InputError(message, file=path, line=header_line, column=f"{name}.{channel}")

    labels = np.array([r[header.index("demo")].strip() for r in rows], dtype=object)
    empty = np.flatnonzero(labels == "")
    if len(empty):
        raise InputError("empty demo label", file=path, line=int(lines[empty[0]]), column="demo")
    t = _demo_times(path, rows, lines, header.index("t"))
    channels = {}
    for name in task.arms:
        for channel, i in arms[name].items():
            channels[(name, channel)] = _numbers(path, rows, lines, i, f"{name}.{channel}")

    # rows of one demo keep their file order; demos keep the order of first appearance
    order = {}
    for k, lab in enumerate(labels):
        order.setdefault(lab, []).append(k)
    demos = []
    for lab, idx in order.items():
        idx = np.asarray(idx)
        demo_arms = {}
        for name in task.arms:
            pose = np.stack([channels[(name, c)][idx] for c in POSE_CHANNELS], axis=1)
            scalars = {c: channels[(name, c)][idx] for c in arms[name] if c not in POSE_CHANNELS}
            demo_arms[name] = ArmTrajectory(pose=pose, scalars=scalars)
        demos.append(Demonstration(str(lab), t[idx], demo_arms, source=path, lines=lines[idx]))
    return DemonstrationSet(demos, task, min_samples=min_samples, unit_tolerance=unit_tolerance)


def _fmt(x):
    # repr is the shortest string that reads back to the same float
    return repr(float(x))


def demonstration_columns(demos):
    """Column names of a demonstration CSV for a set: ``demo, t``, then each arm's pose and scalars."""
    cols = ["demo", "t"]
    for name in demos.task.arms:
        cols += [f"{name}.{c}" for c in POSE_CHANNELS]
        cols += [f"{name}.{c}" for c in demos.scalar_channels(name)]
    return cols


def write_demonstrations_csv(path, demos):
    """Write a demonstration set as one CSV (DESIGN §3), atomically.

    Values are written with the shortest representation that reads back to the
    same float, so a write-read round trip is exact.

    Parameters
    ----------
    path : str or os.PathLike
    demos : DemonstrationSet

    Raises
    ------
    InputError
        A label the reader would not give back as written (a line break or
        other control character in it, or white space at either end, which
        readers strip: ``'a'`` and ``'a '`` would read back as one demonstration).
        Nothing is written.
    """
    for d in demos:
        if not d.label.isprintable() or d.label != d.label.strip():
            why = "white space at an end" if d.label.isprintable() else "a line break or control character"
            raise InputError(
                f"demonstration label {d.label!r} cannot be written to a CSV: it has {why}, which reading "
                "it back would not keep"
            )
    cols = demonstration_columns(demos)
    with atomic_open(path, "w", newline="") as f:
        w = csv.writer(f, lineterminator="\n")
        w.writerow(cols)
        for d in demos:
            blocks = [d.t[:, None]]
            for name in demos.task.arms:
                arm = d.arms[name]
                blocks.append(arm.pose)
                blocks += [arm.scalars[c][:, None] for c in demos.scalar_channels(name)]
            table = np.concatenate(blocks, axis=1)
            for row in table:
                w.writerow([d.label, *map(_fmt, row)])


@dataclass(frozen=True, eq=False)
class LeaderStream:
    """A recorded or live leader stream: what ``coarm follow`` reads.

    Attributes
    ----------
    t : ndarray, shape (k,)
        Time stamps, seconds since ``time_origin_ns``, in file order (not checked
        for monotonicity: the online controller ignores ticks that go back in time
        and counts them).
    states : ndarray, shape (k, 7 * n_leaders)
        Leader poses side by side; a missing or non-finite cell is NaN, which the
        controller treats as a missing sample.
    leaders : tuple of str
    source : str or None
    lines : ndarray of int, shape (k,) or None
    time_origin_ns : int
        The stamp of ``t = 0``, integer nanoseconds: 0 where ``t`` holds the
        stamps themselves; a bag's first stamp, or a CSV's first stamp where the
        file is stamped at a clock's epoch (:data:`EPOCH_TIME`), so that ``t``
        keeps its sub-microsecond steps. :meth:`stamps` gives the stamps back.
    """

    t: np.ndarray
    states: np.ndarray
    leaders: tuple
    source: str | None = None
    lines: np.ndarray | None = None
    time_origin_ns: int = 0

    def stamps(self, t=None):
        """The time stamps in seconds on the source's own clock (epoch seconds, say), as floats.

        Parameters
        ----------
        t : ndarray, shape (k,), optional
            Seconds since ``time_origin_ns`` (default: :attr:`t`).

        Returns
        -------
        ndarray, shape (k,)
            ``t`` itself where ``time_origin_ns`` is 0; else each stamp,
            ``time_origin_ns + round(t * 1e9)`` nanoseconds, as the float nearest to it.
        """
        return stamp_seconds(self.t if t is None else t, self.time_origin_ns)


def read_leader_stream_csv(path, leaders=("leader",), unit_tolerance=UNIT_TOLERANCE):
    """Read a leader stream: ``t`` and every leader arm's pose columns; other columns ignored.

    Missing readings (an empty cell, ``nan``, ``inf``, ``NA``) are kept as NaN: a
    live stream drops samples and the controller must hold through them; an arm's
    quaternion of zeros (a tracker's dropout) makes its whole pose in that row
    missing, unless it is zero in every row (a column mistake: an error). Anything
    else that is not a number is an error, and so is a quaternion not unit within
    ``unit_tolerance`` (one within it is normalized), as in a demonstration.
    Time stamps are kept in file order, repeats and steps back included: the
    controller ignores such ticks and counts them.

    Parameters
    ----------
    path : str or os.PathLike
    leaders : sequence of str
        Leader arm names, as in the model.
    unit_tolerance : float, optional
        Quaternions within this of unit norm are normalized, others rejected.

    Returns
    -------
    LeaderStream
        ``t`` as written; in a file stamped beyond :data:`EPOCH_TIME` (Unix
        seconds, say), seconds since the first stamp, exact to the nanosecond,
        with that stamp as ``time_origin_ns`` (floats of 1.7e9 s would round
        every step by up to 0.24 µs).

    Raises
    ------
    InputError
    """
    path = os.fspath(path)
    leaders = arm_names(leaders)
    header, header_line, rows, lines = _rows(path, _read_text(path))
    if "t" not in header:
        raise InputError("missing column", file=path, line=header_line, column="t")
    if not rows:
        raise InputError("has a header but no data rows", file=path, line=header_line)
    arms = _arms_in_header(header)
    t = _numbers(path, rows, lines, header.index("t"), "t")
    bad = np.flatnonzero(~np.isfinite(t))
    if len(bad):
        raise InputError(
            f"time stamp {float(t[bad[0]])!r} is not a finite number", file=path, line=int(lines[bad[0]]), column="t"
        )
    origin_ns = 0
    if np.max(np.abs(t)) > EPOCH_TIME:  # a clock's epoch: exact relative to the first stamp, as a demonstration
        exact = _epoch_stamps([r[header.index("t")].strip() for r in rows])
        if exact is not None:
            origin_ns, t = exact
    blocks = []
    for name in leaders:
        _require_arm(path, header_line, arms, name, hint=f"the model's leader arm(s): {', '.join(leaders)}")
        blocks += [
            _numbers(path, rows, lines, arms[name][c], f"{name}.{c}", missing_ok=True)[:, None] for c in POSE_CHANNELS
        ]
    states = np.concatenate(blocks, axis=1)
    states[~np.isfinite(states)] = np.nan
    for a, name in enumerate(leaders):
        far = np.abs(states[:, 7 * a : 7 * a + 3]) > MAX_POSITION  # False where a reading is missing (NaN)
        if far.any():
            i, c = (int(k) for k in np.argwhere(far)[0])
            raise InputError(
                f"{float(states[i, 7 * a + c])!r} is no position in metres (beyond {MAX_POSITION:.0e} m of the origin)",
                file=path,
                line=int(lines[i]),
                column=f"{name}.{POSE_CHANNELS[c]}",
            )
        q = states[:, 7 * a + 3 : 7 * a + 7]  # a view: normalized in place
        with np.errstate(over="ignore"):  # a norm of 1e200 overflows to inf: refused below, without a warning
            norm = np.linalg.norm(q, axis=1)
        dropped = norm == 0.0
        if dropped.any() and not dropped.all():
            # a tracker's zeros on dropout: a missing reading, as the controller takes it from the API or a
            # bag (a quaternion of zeros throughout is a column mistake, refused below)
            states[dropped, 7 * a : 7 * a + 7] = np.nan
            norm[dropped] = np.nan
        off = np.abs(norm - 1.0) > unit_tolerance + NORM_SLACK  # False where a reading is missing (NaN)
        if off.any():
            i = int(np.flatnonzero(off)[0])
            why = quaternion_norm_problem(float(norm[i]), name, unit_tolerance)
            raise InputError(
                f"{why} (leave the cells empty to mark a missing reading)",
                file=path,
                line=int(lines[i]),
                column=f"{name}.qw",
            )
        # rescale only what is measurably off unit, so unit input is kept bit for bit
        rescale = np.abs(norm - 1.0) > 1e-12
        q[rescale] /= norm[rescale, None]
    return LeaderStream(t=t, states=states, leaders=tuple(leaders), source=path, lines=lines, time_origin_ns=origin_ns)


def write_leader_stream_csv(path, t, states, leaders=("leader",)):
    """Write a leader stream CSV (``t`` then each leader's pose columns), atomically.

    Parameters
    ----------
    path : str or os.PathLike
    t : ndarray, shape (k,)
    states : ndarray, shape (k, 7 * n_leaders)
    leaders : sequence of str
    """
    cols = ["t"] + [f"{a}.{c}" for a in leaders for c in POSE_CHANNELS]
    table = np.concatenate([np.asarray(t, dtype=float)[:, None], np.asarray(states, dtype=float)], axis=1)
    with atomic_open(path, "w", newline="") as f:
        w = csv.writer(f, lineterminator="\n")
        w.writerow(cols)
        for row in table:
            w.writerow(["nan" if not np.isfinite(x) else _fmt(x) for x in row])


def follower_output_columns(followers, scalar_channels):
    """Columns of ``coarm follow`` output (DESIGN §3).

    Parameters
    ----------
    followers : sequence of str
        Follower arm names.
    scalar_channels : dict of str to sequence of str
        Each follower's scalar channels.

    Returns
    -------
    list of str
        ``t``, every follower's pose then scalar columns, ``demo, phase, leader_phase, nu``.
    """
    cols = ["t"]
    for a in followers:
        cols += [f"{a}.{c}" for c in POSE_CHANNELS]
        cols += [f"{a}.{c}" for c in scalar_channels[a]]
    return cols + ["demo", "phase", "leader_phase", "nu"]


def follower_output_numbers(t, poses, scalars, followers, scalar_channels, phase, leader_phase, nu):
    """Every numeric column of ``coarm follow`` output, in :func:`follower_output_columns` order.

    Each follower arm's pose is followed by that arm's own scalar channels
    (not all poses, then all scalars), so a task with several follower arms
    that carry scalars gets each column under its own name.

    Parameters
    ----------
    t : ndarray, shape (k,)
    poses : ndarray, shape (k, F, 7)
        Follower poses, in the order of ``followers``.
    scalars : ndarray, shape (k, S)
        Scalar channels, in the order of ``scalar_channels``.
    followers : sequence of str
        Follower arm names (F).
    scalar_channels : sequence of str
        ``arm.channel`` of every scalar column of ``scalars`` (S).
    phase, leader_phase, nu : ndarray, shape (k,)

    Returns
    -------
    ndarray, shape (k, len(columns) - 2)
        ``t``, each arm's pose and scalars, ``phase``, ``leader_phase``, ``nu``
        (every column of :func:`follower_output_columns` but ``demo``).
    """
    poses = np.asarray(poses, dtype=float)
    scalars = np.asarray(scalars, dtype=float).reshape(len(t), -1)
    arm_of = [c.split(".", 1)[0] for c in scalar_channels]
    parts = [np.asarray(t, dtype=float)[:, None]]
    for i, arm in enumerate(followers):
        parts.append(poses[:, i, :])
        parts += [scalars[:, [j]] for j, owner in enumerate(arm_of) if owner == arm]
    parts += [np.asarray(v, dtype=float)[:, None] for v in (phase, leader_phase, nu)]
    return np.concatenate(parts, axis=1)


def write_follower_output_csv(path, columns, numbers, demo_labels):
    """Write ``coarm follow`` output atomically.

    Parameters
    ----------
    path : str or os.PathLike
    columns : list of str
        From :func:`follower_output_columns`.
    numbers : ndarray, shape (k, len(columns) - 1)
        Every column but ``demo``, in column order.
    demo_labels : sequence of str, length k
        The recognized demonstration per tick.
    """
    demo_at = columns.index("demo")
    n = len(columns) - 1
    # one format template per row and each label quoted once: several times faster than a cell loop;
    # the time column in full (repr): the input's stamps repeated exactly, epoch seconds included
    before = ",".join(["%r" if c == "t" else "%.10g" for c in columns[:demo_at]])
    after = ",".join(["%.10g"] * (n - demo_at))
    quoted = {}
    with atomic_open(path, "w", newline="") as f:
        w = csv.writer(f, lineterminator="\n")
        w.writerow(columns)
        lines = []
        for row, label in zip(np.asarray(numbers, dtype=float).tolist(), demo_labels):
            if label not in quoted:
                buffer = io.StringIO()
                csv.writer(buffer, lineterminator="").writerow([label])
                quoted[label] = buffer.getvalue()
            head = before % tuple(row[:demo_at])
            tail = after % tuple(row[demo_at:])
            lines.append(f"{head},{quoted[label]},{tail}" if tail else f"{head},{quoted[label]}")
            if len(lines) >= 4096:
                f.write("\n".join(lines) + "\n")
                lines.clear()
        if lines:
            f.write("\n".join(lines) + "\n")
