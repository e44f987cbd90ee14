"""JIGSAWS da Vinci kinematics (Gao et al., 2014) as demonstration sets.

The official layout: one whitespace-separated text file per trial (``.txt``,
or gzipped ``.txt.gz``), one row per sample at 30 Hz, 76 numbers per row in
four blocks of 19 columns, in this order::

    mtm_left   columns  1-19   master tool manipulator, surgeon's left hand
    mtm_right  columns 20-38   master, right hand
    psm_left   columns 39-57   patient-side manipulator (the tool), left
    psm_right  columns 58-76   tool, right

Within a block: position ``x y z`` (metres), rotation matrix ``R11 ... R33``
(9, row-major), linear velocity ``vx vy vz`` (m/s), angular velocity
``wx wy wz`` (rad/s), gripper angle ``grasper`` (rad). A task folder holds the
trial files in ``kinematics/AllGestures/``, each named ``<Task>_<user><trial>``,
e.g. ``Knot_Tying_B001``: user ``B``, trial 1.

Each trial becomes one demonstration labelled by its file stem. Rotation
matrices become unit quaternions ``[w, x, y, z]`` (the recorded matrices are
only nearly orthonormal, so they are projected onto the closest rotation
first); the gripper angle becomes the scalar channel ``grasper``; the time of
row ``i`` (0-based) is ``i / rate``. The default task is the natural
cooperative reading of the data: the right tool leads, the left tool follows.
"""

from __future__ import annotations

import gzip
import io
import os
import re
import zlib

import numpy as np

from ..demonstrations import MIN_SAMPLES, UNIT_TOLERANCE, ArmTrajectory, Demonstration, DemonstrationSet, Task
from ..errors import InputError
from ..geometry import quaternion_from_matrix

#: Arm names, in column-block order.
JIGSAWS_ARMS = ("mtm_left", "mtm_right", "psm_left", "psm_right")
#: Channels of one arm's block, in column order.
JIGSAWS_BLOCK = (
    "x", "y", "z",
    "R11", "R12", "R13", "R21", "R22", "R23", "R31", "R32", "R33",
    "vx", "vy", "vz", "wx", "wy", "wz",
    "grasper",
)  # fmt: skip
#: Numbers per row.
JIGSAWS_COLUMNS = len(JIGSAWS_ARMS) * len(JIGSAWS_BLOCK)
#: Recording rate of the official release, Hz.
JIGSAWS_RATE = 30.0
#: The natural cooperative reading: the right tool leads, the left tool follows.
JIGSAWS_TASK = Task(leaders=("psm_right",), followers=("psm_left",))
#: Largest allowed orthonormality error ``||R^T R - I||`` (Frobenius) of a recorded
#: rotation matrix; 0.1 lets singular values deviate from 1 by about 5 %. The real
#: recordings stay below 2e-3 (the masters; the tools are orthonormal to 1e-5).
ROTATION_TOLERANCE = 0.1
#: Names of the optional velocity scalar channels, in column order.
VELOCITY_CHANNELS = ("vx", "vy", "vz", "wx", "wy", "wz")

_BLOCK = len(JIGSAWS_BLOCK)
_ROT = slice(3, 12)
_VEL = slice(12, 18)
_GRIP = 18
_LABEL = re.compile(r"^(?P<task>.+)_(?P<user>[A-Z])(?P<trial>\d{3})$")
_SUFFIXES = (".txt.gz", ".txt")


def jigsaws_column(index):
    """A JIGSAWS column by 0-based index, as error messages name it.

    Parameters
    ----------
    index : int
        0-based column index, ``0 <= index < 76``.

    Returns
    -------
    str
        E.g. ``"61 (psm_right.R11)"``: the 1-based column number and its meaning.
    """
    arm, channel = divmod(int(index), _BLOCK)
    return f"{index + 1} ({JIGSAWS_ARMS[arm]}.{JIGSAWS_BLOCK[channel]})"


def parse_jigsaws_label(label):
    """Split a trial label ``<Task>_<user><trial>`` into its parts.

    Parameters
    ----------
    label : str
        E.g. ``"Knot_Tying_B001"``.

    Returns
    -------
    task : str
        E.g. ``"Knot_Tying"``.
    user : str
        One capital letter, e.g. ``"B"``.
    trial : int
        E.g. ``1``.

    Raises
    ------
    InputError
        If the label does not follow the naming of the official release.
    """
    m = _LABEL.match(str(label))
    if m is None:
        raise InputError(
            f"cannot tell the user from trial name {label!r}: JIGSAWS trials are named <Task>_<user><trial>, "
            "e.g. Knot_Tying_B001"
        )
    return m["task"], m["user"], int(m["trial"])


def jigsaws_user(label):
    """The user letter of a trial label, for leave-one-user-out splits.

    Parameters
    ----------
    label : str
        E.g. ``"Knot_Tying_B001"`` (a :class:`~coarm.demonstrations.Demonstration`'s label).

    Returns
    -------
    str
        E.g. ``"B"``.
    """
    return parse_jigsaws_label(label)[1]


def jigsaws_users(demos):
    """The user letter of every demonstration of a set, in order.

    Parameters
    ----------
    demos : DemonstrationSet or sequence of str
        A set read by :func:`read_jigsaws`, or its labels.

    Returns
    -------
    list of str
    """
    labels = demos.labels if hasattr(demos, "labels") else list(demos)
    return [jigsaws_user(lab) for lab in labels]


def _stem(name):
    lower = name.lower()
    for suffix in _SUFFIXES:
        if lower.endswith(suffix):
            return name[: -len(suffix)]
    return name


def _is_trial_file(name):
    return name.lower().endswith(_SUFFIXES) and not name.startswith(".")


def _trial_files_in(folder):
    names = sorted(n for n in os.listdir(folder) if _is_trial_file(n))
    for n in names:
        full = os.path.join(folder, n)
        if os.path.islink(full) and not os.path.exists(full):
            # a trial that silently went missing would change every held-out number
            raise InputError(f"is a link to {os.readlink(full)}, which does not exist", file=full)
    return [os.path.join(folder, n) for n in names if os.path.isfile(os.path.join(folder, n))]


def jigsaws_trial_files(path):
    """The trial files a path stands for.

    Parameters
    ----------
    path : str or os.PathLike
        One trial file (``.txt`` or ``.txt.gz``), a folder of trial files, or a
        task folder holding ``kinematics/AllGestures/``.

    Returns
    -------
    list of str
        Trial file paths, sorted by name.

    Raises
    ------
    InputError
        If the path does not exist, holds no trial files, or holds several
        tasks (e.g. the release's root folder).
    """
    path = os.fspath(path)
    if not os.path.exists(path):
        raise InputError("no such file or folder", file=path)
    if not os.path.isdir(path):
        return [path]
    gestures = os.path.join(path, "kinematics", "AllGestures")
    files = _trial_files_in(gestures) if os.path.isdir(gestures) else _trial_files_in(path)
    if files:
        stems = {}
        for f in files:
            s = _stem(os.path.basename(f))
            if s in stems:
                raise InputError(f"trial {s!r} is there twice, also as {os.path.basename(stems[s])}", file=f)
            stems[s] = f
        return files
    tasks = sorted(n for n in os.listdir(path) if os.path.isdir(os.path.join(path, n, "kinematics", "AllGestures")))
    if tasks:
        raise InputError(
            f"holds several JIGSAWS tasks ({', '.join(tasks)}); give one task folder, "
            f"e.g. {os.path.join(path, tasks[0])}",
            file=path,
        )
    raise InputError(
        "holds no JIGSAWS trial files (*.txt or *.txt.gz, or a kinematics/AllGestures/ folder of them)", file=path
    )


def looks_like_jigsaws(path):
    """Whether a folder looks like JIGSAWS kinematics (the format detector's probe).

    True for a folder holding ``kinematics/AllGestures/``, or holding ``.txt``
    / ``.txt.gz`` files one of whose first five (alphabetically) has 76
    numbers on its first non-blank line (a README.txt or one damaged trial
    sorted first does not hide the others; the reader then names what is wrong).
    """
    path = os.fspath(path)
    if os.path.isdir(os.path.join(path, "kinematics", "AllGestures")):
        return True
    try:
        files = _trial_files_in(path)
    except (OSError, InputError):
        return False
    return any(_first_row_width(f) == JIGSAWS_COLUMNS for f in files[:5])


def _first_row_width(path):
    """Cells on the first non-blank line of a (gzipped) text file, or None if unreadable."""
    try:
        opener = gzip.open if path.lower().endswith(".gz") else open
        with opener(path, "rt", encoding="utf-8", errors="replace") as f:
            for _, line in zip(range(100), f):
                if line.strip():
                    return len(line.split())
    except (OSError, EOFError, zlib.error):
        return None
    return None


def _read_text(path):
    try:
        with open(path, "rb") as f:
            raw = f.read()
    except IsADirectoryError:
        raise InputError("is a folder, not a JIGSAWS trial file", file=path) from None
    except OSError as e:
        raise InputError(f"cannot read: {e.strerror}", file=path) from None
    if raw[:2] == b"\x1f\x8b":
        try:
            raw = gzip.decompress(raw)
        except (OSError, EOFError, zlib.error) as e:
            raise InputError(f"is not a valid gzip file ({e})", file=path) from None
    elif path.lower().endswith(".gz"):
        raise InputError("is named .gz but is not gzip-compressed", file=path)
    if b"\x00" in raw[:4096]:
        raise InputError("is not a text file (it contains NUL bytes)", file=path)
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError as e:
        line = raw[: e.start].count(b"\n") + 1
        raise InputError(f"byte {raw[e.start]:#04x} is not text", file=path, line=line) from None


def _parse_slow(path, text):
    """Row by row: the first cell that is not a number, or the first row that is not 76 numbers."""
    rows = []
    for number, line in enumerate(text.splitlines(), start=1):
        cells = line.split()
        if not cells:
            continue
        hint = " (is this a CSV file? give --format csv)" if not rows and "," in line else ""
        for k, cell in enumerate(cells[:JIGSAWS_COLUMNS]):
            try:
                float(cell)
            except ValueError:
                raise InputError(
                    f"{cell[:40]!r} is not a number{hint}", file=path, line=number, column=jigsaws_column(k)
                ) from None
        if len(cells) != JIGSAWS_COLUMNS:
            if len(cells) < JIGSAWS_COLUMNS:
                where = f"; column {jigsaws_column(len(cells))} and after are missing"
            else:
                where = ""
            raise InputError(
                f"row has {len(cells)} numbers, JIGSAWS kinematics rows have {JIGSAWS_COLUMNS}{where}{hint}",
                file=path,
                line=number,
            )
        rows.append([float(c) for c in cells])
    return np.array(rows, dtype=float)


def read_jigsaws_table(path):
    """One trial file as a table of numbers, checked.

    Parameters
    ----------
    path : str or os.PathLike
        A ``.txt`` or ``.txt.gz`` trial file.

    Returns
    -------
    table : ndarray, shape (n, 76)
        The rows, in file order.
    lines : ndarray of int, shape (n,)
        Line of the file each row came from (line 1 is the first line).

    Raises
    ------
    InputError
        Naming the file, line and column: a row that is not 76 numbers, a
        number that is not finite, or an empty file.
    """
    path = os.fspath(path)
    text = _read_text(path)
    raw_lines = text.splitlines()
    lines = np.array([i + 1 for i, s in enumerate(raw_lines) if s.strip()], dtype=np.int64)
    if len(lines) == 0:
        raise InputError("file is empty", file=path)
    try:
        # NumPy's C parser is the fast path; the slow one only runs to locate a problem
        table = np.loadtxt(io.StringIO(text), comments=None, ndmin=2, dtype=float)
    except ValueError:
        table = None
    if table is None or table.shape != (len(lines), JIGSAWS_COLUMNS):
        table = _parse_slow(path, text)
    finite = np.isfinite(table)
    if not finite.all():
        i, k = np.argwhere(~finite)[0]
        raise InputError(
            f"{float(table[i, k])!r} is not a finite number", file=path, line=int(lines[i]), column=jigsaws_column(k)
        )
    return table, lines


def _check_rotations(path, lines, matrices, arm, tolerance):
    """Reject rotation matrices that are no rotation (singular, scaled, sheared or a reflection).

    The test is ``||R^T R - I||_F <= tolerance`` and ``det R > 0``: cheap on
    every sample (no per-sample SVD); singular values are computed only for
    the error message.
    """
    gram = np.einsum("nji,njk->nik", matrices, matrices)
    gram[:, [0, 1, 2], [0, 1, 2]] -= 1.0
    error = np.sqrt(np.einsum("nij,nij->n", gram, gram))
    det = np.linalg.det(matrices)
    bad = (det <= 0.0) | ~(error <= tolerance)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        first = JIGSAWS_ARMS.index(arm) * _BLOCK + _ROT.start
        sv = np.linalg.svd(matrices[i], compute_uv=False)
        what = "a reflection" if det[i] < 0 else "degenerate" if det[i] == 0 else "not a rotation"
        raise InputError(
            f"rotation matrix (columns {first + 1}-{first + 9}) is {what}: singular values "
            f"{', '.join(f'{s:.4g}' for s in sv)}, determinant {det[i]:.4g}, ||R^T R - I|| = {error[i]:.3g} "
            f"(a rotation has singular values 1, 1, 1; allowed ||R^T R - I|| {tolerance:g})",
            file=path,
            line=int(lines[i]),
            column=jigsaws_column(first),
        )


def _user_set(value, name):
    if value is None:
        return None
    items = [v.strip() for v in value.split(",")] if isinstance(value, str) else [str(v).strip() for v in value]
    for v in items:
        if not re.fullmatch(r"[A-Za-z]", v):
            raise InputError(f"{name}: {v!r} is not a user letter (JIGSAWS users are B, C, ..., I)")
    return {v.upper() for v in items}


def _select(files, users, exclude_users, trials):
    include = _user_set(users, "users")
    exclude = _user_set(exclude_users, "exclude_users")
    if trials is None:
        wanted = None
    else:
        wanted = {t.strip() for t in (trials.split(",") if isinstance(trials, str) else map(str, trials))} - {""}
        missing = sorted(wanted - {_stem(os.path.basename(f)) for f in files})
        if missing:
            raise InputError(
                f"no trial {missing[0]!r} here (trials present: {_stem(os.path.basename(files[0]))}, ...)",
                file=os.path.dirname(files[0]) or ".",
            )
    if include is not None or exclude is not None:
        present = set()
        for f in files:
            try:
                present.add(jigsaws_user(_stem(os.path.basename(f))))
            except InputError as e:
                raise e.located(file=f) from None
        for name, given in (("users", include), ("exclude_users", exclude)):
            unknown = sorted((given or set()) - present)
            if unknown:
                # a mistyped letter would otherwise silently select or exclude nothing
                # the command line has --exclude-users only (users to keep are a Python argument)
                where = f"{name} (--exclude-users)" if name == "exclude_users" else name
                raise InputError(
                    f"{where}: no trials of user(s) {', '.join(unknown)} here"
                    f" (users present: {', '.join(sorted(present))})",
                    file=os.path.dirname(files[0]) or ".",
                )
    chosen = []
    for f in files:
        label = _stem(os.path.basename(f))
        if wanted is not None and label not in wanted:
            continue
        if include is not None or exclude is not None:
            try:
                user = jigsaws_user(label)
            except InputError as e:
                raise e.located(file=f) from None
            if (include is not None and user not in include) or (exclude is not None and user in exclude):
                continue
        chosen.append(f)
    if not chosen:
        present = sorted({m["user"] for f in files if (m := _LABEL.match(_stem(os.path.basename(f))))})
        asked = []
        if include is not None:
            asked.append(f"users {','.join(sorted(include))}")
        if exclude is not None:
            asked.append(f"users other than {','.join(sorted(exclude))}")
        if wanted is not None:
            asked.append(f"trials {','.join(sorted(wanted))}")
        raise InputError(
            f"no trial matches {' and '.join(asked)} (users present: {', '.join(present) or 'none'})",
            file=os.path.dirname(files[0]) or ".",
        )
    return chosen


def read_jigsaws(
    path,
    task=None,
    rate=JIGSAWS_RATE,
    users=None,
    exclude_users=None,
    trials=None,
    velocities=False,
    rotation_tolerance=ROTATION_TOLERANCE,
    min_samples=MIN_SAMPLES,
    unit_tolerance=UNIT_TOLERANCE,
):
    """Read JIGSAWS kinematics trials as a demonstration set.

    Parameters
    ----------
    path : str or os.PathLike
        A trial file (``.txt`` / ``.txt.gz``), a folder of trial files, or a
        task folder with ``kinematics/AllGestures/``.
    task : Task, optional
        Which of ``mtm_left, mtm_right, psm_left, psm_right`` lead and follow;
        default :data:`JIGSAWS_TASK` (``psm_right`` leads, ``psm_left`` follows).
        Only the task's arms are kept.
    rate : float, optional
        Sample rate in Hz; sample ``i`` is at ``t = i / rate`` seconds.
    users : str or iterable of str, optional
        Keep only these users' trials (letters, e.g. ``"B,C"`` or ``["B", "C"]``).
    exclude_users : str or iterable of str, optional
        Drop these users' trials (e.g. the held-out user of a
        leave-one-user-out split).
    trials : str or iterable of str, optional
        Keep only these trial labels (e.g. ``"Knot_Tying_B001"``).
    velocities : bool, optional
        Also keep the recorded linear and angular velocities as scalar
        channels ``vx vy vz`` (m/s) and ``wx wy wz`` (rad/s) of every arm.
        Off by default: they are derivatives of the pose, and a follower's
        scalar channels are each driven by a DMP of their own.
    rotation_tolerance : float, optional
        Largest allowed orthonormality error ``||R^T R - I||`` (Frobenius
        norm) of a rotation matrix; matrices within it are projected onto the
        closest rotation, others (and reflections) rejected.
    min_samples, unit_tolerance : optional
        Passed to :class:`~coarm.demonstrations.DemonstrationSet`.

    Returns
    -------
    DemonstrationSet
        One demonstration per trial, labelled by its file stem (e.g.
        ``Knot_Tying_B001``), in file-name order; each arm has the pose
        channel and the scalar channel ``grasper`` (radians).

    Raises
    ------
    InputError
        Naming the file, line and column (e.g. ``column 61 (psm_right.R11)``).
    """
    task = JIGSAWS_TASK if task is None else task
    for arm in task.arms:
        if arm not in JIGSAWS_ARMS:
            raise InputError(f"JIGSAWS has no arm {arm!r}; its arms are {', '.join(JIGSAWS_ARMS)}")
    rate = float(rate)
    if not (np.isfinite(rate) and rate > 0.0):
        raise InputError(f"rate must be a positive number of Hz, got {rate!r}")
    files = _select(jigsaws_trial_files(path), users, exclude_users, trials)
    demos = []
    for f in files:
        table, lines = read_jigsaws_table(f)
        n = len(table)
        arms = {}
        for arm in task.arms:
            block = table[:, JIGSAWS_ARMS.index(arm) * _BLOCK :][:, :_BLOCK]
            matrices = block[:, _ROT].reshape(n, 3, 3)
            _check_rotations(f, lines, matrices, arm, rotation_tolerance)
            pose = np.concatenate([block[:, :3], quaternion_from_matrix(matrices)], axis=1)
            scalars = {"grasper": block[:, _GRIP].copy()}
            if velocities:
                scalars.update({c: block[:, _VEL.start + k].copy() for k, c in enumerate(VELOCITY_CHANNELS)})
            arms[arm] = ArmTrajectory(pose=pose, scalars=scalars)
        t = np.arange(n, dtype=float) / rate
        demos.append(Demonstration(_stem(os.path.basename(f)), t, arms, source=f, lines=lines))
    return DemonstrationSet(demos, task, min_samples=min_samples, unit_tolerance=unit_tolerance)
