"""Bimanual peeling recordings (Figueroa & Billard, ICSC-HMM test data) as demonstration sets.

A MATLAB ``.mat`` file holds a cell array of sequences (the public file
``proc-data-noObj.mat`` calls it ``Data_noObj`` and holds two), each a matrix
with one row per channel and one column per sample. Rows 1-13 are the
*active* (peeling) arm, rows 14-26 the *passive* (holding) arm, each::

    x y z            position (metres)
    qx qy qz qw      orientation, unit quaternion, scalar LAST
    fx fy fz         measured force (N)
    tx ty tz         measured torque (N m)

Rows beyond 26 (object features in other files of the same release) are
ignored. Quaternions are converted to coarm's scalar-first order here, at the
edge. By default the active arm leads and the passive arm follows.

Sample rate. The file does not record it. The default, :data:`PEELING_RATE` =
100 Hz, is the rate the dataset's own loading script assumes (it turns
position differences into velocities by multiplying by 100), and it gives
plausible hand speeds: the peeling arm's median speed is then 4.7 and 7.0
cm/s in the two sequences and its fastest 0.44 m/s; they last 138 s and 73 s. It is an
assumption all the same; pass ``rate=`` if you know better.

Segment labels. The same file holds per-sample segment labels 1-5 (variable
``True_states_noObj``, meaning undocumented; the pattern reads like reach,
then peel and retract in turns); :func:`read_peeling_segments` returns them.
The separate ``proc-labels.mat`` of the release labels three *other*
sequences (9 092, 10 952 and 13 342 samples, of ``proc-data-labeled.mat``)
and does not line up with ``proc-data-noObj.mat``; giving it is an error.
"""

from __future__ import annotations

import os

import numpy as np

from ..demonstrations import (
    MIN_SAMPLES,
    NORM_SLACK,
    UNIT_TOLERANCE,
    ArmTrajectory,
    Demonstration,
    DemonstrationSet,
    Task,
)
from ..errors import InputError
from ..geometry import quaternion_from_ros

#: Arm names, in row-block order.
PEELING_ARMS = ("active", "passive")
#: Channels of one arm's 13 rows, in row order (quaternion scalar last, as stored).
PEELING_ROWS = ("x", "y", "z", "qx", "qy", "qz", "qw", "fx", "fy", "fz", "tx", "ty", "tz")
#: Names of the optional wrench scalar channels.
WRENCH_CHANNELS = ("fx", "fy", "fz", "tx", "ty", "tz")
#: Rows per sequence that coarm reads.
PEELING_CHANNELS = len(PEELING_ARMS) * len(PEELING_ROWS)
#: Default sample rate, Hz (assumed: see the module notes).
PEELING_RATE = 100.0
#: The active (peeling) arm leads, the passive (holding) arm follows.
PEELING_TASK = Task(leaders=("active",), followers=("passive",))

_ARM_ROWS = len(PEELING_ROWS)


def peeling_row(index):
    """A channel row by 0-based index, as error messages name it: e.g. ``"17 (passive.qx)"``."""
    arm, channel = divmod(int(index), _ARM_ROWS)
    return f"{index + 1} ({PEELING_ARMS[arm]}.{PEELING_ROWS[channel]})"


def _loadmat(path):
    path = os.fspath(path)
    if not os.path.exists(path):
        raise InputError("no such file", file=path)
    if os.path.isdir(path):
        raise InputError("is a folder, not a MATLAB .mat file", file=path)
    try:
        from scipy.io import loadmat

        return loadmat(path)
    except NotImplementedError:
        raise InputError(
            "is a MATLAB v7.3 (HDF5) file, which scipy cannot read; save it with save(..., '-v7')", file=path
        ) from None
    except Exception as e:  # scipy raises many kinds of error on a damaged file
        raise InputError(f"cannot be read as a MATLAB .mat file ({type(e).__name__}: {e})", file=path) from None


def _variables(contents):
    return {k: v for k, v in contents.items() if not k.startswith("__")}


def _as_sequences(value):
    """A cell array (or one matrix) of numeric 2-D matrices as a list, or None if it is not one."""
    if isinstance(value, np.ndarray) and value.dtype == object:
        items = list(value.ravel())
    else:
        items = [value]
    out = []
    for item in items:
        if not (isinstance(item, np.ndarray) and item.ndim == 2 and item.dtype.kind in "fiu" and item.size):
            return None
        out.append(item)
    return out or None


def _is_peeling_matrix(seq):
    return seq.dtype.kind == "f" and (seq.shape[0] >= PEELING_CHANNELS or seq.shape[1] == PEELING_CHANNELS)


def _data_variable(path, contents, variable):
    names = _variables(contents)
    if variable is not None:
        if variable not in names:
            raise InputError(
                f"has no variable {variable!r} (variables: {', '.join(sorted(names)) or 'none'})", file=path
            )
        seqs = _as_sequences(names[variable])
        if seqs is None:
            raise InputError(f"variable {variable!r} is not a matrix or a cell array of matrices", file=path)
        return variable, seqs
    candidates = {}
    for name, value in names.items():
        seqs = _as_sequences(value)
        if seqs is not None and all(_is_peeling_matrix(s) for s in seqs):
            candidates[name] = seqs
    if not candidates:
        raise InputError(
            f"holds no peeling recording: no variable is a cell array of {PEELING_CHANNELS}-row matrices "
            f"(variables: {', '.join(sorted(names)) or 'none'})",
            file=path,
        )
    if len(candidates) > 1:
        data = [n for n in candidates if n.lower().startswith("data")]
        if len(data) != 1:
            raise InputError(
                f"holds several recordings ({', '.join(sorted(candidates))}); choose one with --variable"
                " (variable= in Python)",
                file=path,
            )
        return data[0], candidates[data[0]]
    return next(iter(candidates.items()))


def _channels_first(path, name, k, seq):
    # the release stores channels x samples; a user's own file may be samples x channels
    if seq.shape[0] != PEELING_CHANNELS and seq.shape[1] == PEELING_CHANNELS:
        return np.asarray(seq, dtype=float).T
    if seq.shape[0] >= PEELING_CHANNELS:
        return np.asarray(seq, dtype=float)
    raise InputError(
        f"{name}{{{k + 1}}} is {seq.shape[0]} x {seq.shape[1]}: a peeling sequence has {PEELING_CHANNELS} rows "
        "(13 per arm: x y z, qx qy qz qw, fx fy fz, tx ty tz)",
        file=path,
    )


def _selected(count, labels, sequences):
    if sequences is None:
        return list(range(count))
    if isinstance(sequences, str):
        items = sequences.split(",")
    elif isinstance(sequences, (int, np.integer)):
        items = [sequences]
    else:
        items = list(sequences)
    chosen = []
    for item in items:
        key = str(item).strip()
        if key in labels:
            chosen.append(labels.index(key))
            continue
        try:
            k = int(key)
        except ValueError:
            raise InputError(
                f"sequences: {key!r} is neither a sequence number nor a label ({', '.join(labels)})"
            ) from None
        if not 1 <= k <= count:
            raise InputError(f"sequences: there is no sequence {k}; the file holds {count} (numbered from 1)")
        chosen.append(k - 1)
    return chosen


def read_peeling(
    path,
    task=None,
    rate=PEELING_RATE,
    wrench=False,
    sequences=None,
    variable=None,
    min_samples=MIN_SAMPLES,
    unit_tolerance=UNIT_TOLERANCE,
):
    """Read bimanual peeling sequences from a MATLAB ``.mat`` file.

    Parameters
    ----------
    path : str or os.PathLike
        E.g. ``proc-data-noObj.mat``.
    task : Task, optional
        Default :data:`PEELING_TASK` (``active`` leads, ``passive`` follows).
    rate : float, optional
        Sample rate in Hz; sample ``i`` is at ``t = i / rate``. The file does
        not record it; the default 100 Hz is an assumption (module notes).
    wrench : bool, optional
        Also keep the measured force and torque of every arm as scalar
        channels ``fx fy fz`` (N) and ``tx ty tz`` (N m). Off by default: they
        are measured contact wrenches, an outcome of the motion rather than
        something to command, and a follower drives every scalar channel with
        a DMP of its own.
    sequences : str or iterable, optional
        Which sequences to read: 1-based numbers or labels (``"1"``,
        ``[2]``, ``"proc-data-noObj_2"``); default all.
    variable : str, optional
        The variable holding the sequences; default the one variable that is
        a cell array of 26-row matrices (``Data_noObj`` in the public file).
    min_samples, unit_tolerance : optional
        Passed to :class:`~coarm.demonstrations.DemonstrationSet`.

    Returns
    -------
    DemonstrationSet
        One demonstration per sequence, labelled ``<file stem>_<k>`` (k from 1).

    Raises
    ------
    InputError
        Naming the file, and the sequence, row (channel) and column (sample)
        in MATLAB's 1-based ``Var{k}(row, column)`` notation.
    """
    path = os.fspath(path)
    task = PEELING_TASK if task is None else task
    for arm in task.arms:
        if arm not in PEELING_ARMS:
            raise InputError(f"the peeling recordings have no arm {arm!r}; their arms are {', '.join(PEELING_ARMS)}")
    rate = float(rate)
    if not (np.isfinite(rate) and rate > 0.0):
        raise InputError(f"rate must be a positive number of Hz, got {rate!r}")
    name, seqs = _data_variable(path, _loadmat(path), variable)
    stem = os.path.splitext(os.path.basename(path))[0]
    labels = [f"{stem}_{k + 1}" for k in range(len(seqs))]
    demos = []
    for k in _selected(len(seqs), labels, sequences):
        data = _channels_first(path, name, k, seqs[k])[:PEELING_CHANNELS]
        finite = np.isfinite(data)
        if not finite.all():
            r, c = np.argwhere(~finite)[0]
            raise InputError(
                f"{name}{{{k + 1}}}({r + 1}, {c + 1}), row {peeling_row(r)} at sample {c + 1}: "
                f"{float(data[r, c])!r} is not a finite number",
                file=path,
            )
        arms = {}
        for arm in task.arms:
            block = data[PEELING_ARMS.index(arm) * _ARM_ROWS :][:_ARM_ROWS]
            q = quaternion_from_ros(block[3:7].T)
            norm = np.linalg.norm(q, axis=1)
            off = np.abs(norm - 1.0) > unit_tolerance + NORM_SLACK
            if off.any():
                c = int(np.flatnonzero(off)[0])
                r = PEELING_ARMS.index(arm) * _ARM_ROWS + 3
                raise InputError(
                    f"{name}{{{k + 1}}}({r + 1}:{r + 4}, {c + 1}), {arm} quaternion at sample {c + 1}: norm "
                    f"{norm[c]:.6g}, not unit within {unit_tolerance:g}",
                    file=path,
                )
            pose = np.concatenate([block[:3].T, q], axis=1)
            scalars = {ch: block[7 + i].copy() for i, ch in enumerate(WRENCH_CHANNELS)} if wrench else {}
            arms[arm] = ArmTrajectory(pose=pose, scalars=scalars)
        t = np.arange(data.shape[1], dtype=float) / rate
        demos.append(Demonstration(labels[k], t, arms, source=path))
    return DemonstrationSet(demos, task, min_samples=min_samples, unit_tolerance=unit_tolerance)


def _label_sequences(value):
    seqs = _as_sequences(value)
    if seqs is None or any(min(s.shape) != 1 for s in seqs):
        return None
    out = [np.asarray(s).ravel() for s in seqs]
    if not all(np.isfinite(s).all() and np.array_equal(s, np.round(s)) for s in out):
        return None
    return [s.astype(np.int64) for s in out]


def read_peeling_segments(path, labels=None, variable=None):
    """The per-sample segment labels of the peeling sequences, where they line up.

    Parameters
    ----------
    path : str or os.PathLike
        The data file, e.g. ``proc-data-noObj.mat``.
    labels : str or os.PathLike, optional
        A separate labels file; default: the labels stored beside the data in
        ``path`` (a variable whose name starts with ``True_states``).
    variable : str, optional
        The data variable, as for :func:`read_peeling`.

    Returns
    -------
    dict of str to ndarray of int, shape (n,)
        Segment label of every sample, by demonstration label (as
        :func:`read_peeling` names them).

    Raises
    ------
    InputError
        If no labels are found, or they do not line up with the data
        (different number of sequences or of samples).
    """
    path = os.fspath(path)
    contents = _loadmat(path)
    name, seqs = _data_variable(path, contents, variable)
    lengths = [_channels_first(path, name, k, s).shape[1] for k, s in enumerate(seqs)]
    source = path if labels is None else os.fspath(labels)
    label_contents = contents if labels is None else _loadmat(source)
    found = {
        n: s
        for n, v in _variables(label_contents).items()
        if n.lower().startswith("true_states") and (s := _label_sequences(v)) is not None
    }
    if not found:
        raise InputError("holds no segment labels (a True_states... cell array of label rows)", file=source)
    stem = os.path.splitext(os.path.basename(path))[0]
    for _, label_seqs in sorted(found.items()):
        if [len(s) for s in label_seqs] == lengths:
            return {f"{stem}_{k + 1}": s for k, s in enumerate(label_seqs)}
    described = "; ".join(
        f"{n}: {len(s)} sequences of {', '.join(str(len(x)) for x in s)} samples" for n, s in sorted(found.items())
    )
    raise InputError(
        f"segment labels do not line up with {os.path.basename(path)}'s {len(lengths)} sequences of "
        f"{', '.join(map(str, lengths))} samples ({described})",
        file=source,
    )
