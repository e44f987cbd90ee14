"""Demonstrations: arms, tasks and labelled sets of recorded cooperative motion.

A demonstration holds, for every arm, a pose channel (``(n, 7)``, position in
metres and unit quaternion ``[w, x, y, z]``) and any number of scalar channels
(e.g. the grasper opening angle ``grasper``), sampled at strictly increasing
time stamps ``t`` (seconds). A :class:`Task` says which arms lead and which
follow. A :class:`DemonstrationSet` is what :func:`coarm.fit` learns from.

Validation happens here, at the boundary: once a :class:`DemonstrationSet`
exists its data are finite, its quaternions unit and sign-continuous along each
demonstration, and every demonstration has every channel the task needs.
"""

from __future__ import annotations

import math
import numbers
import re
from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

from .errors import InputError, SettingsError
from .geometry import MAX_POSITION, POSE_CHANNELS, POSE_SIZE, make_sign_continuous, normalize_quaternions, slerp

#: Quaternions whose norm is within this of 1 are normalized; others are rejected.
UNIT_TOLERANCE = 1e-3
#: Slack on that comparison: a norm written as 0.999 is 1e-3 off unit, although its float's distance
#: from 1 is 1.0000000000000009e-3.
NORM_SLACK = 1e-12
#: Fewest samples a demonstration may have (a DMP needs a few, a window needs w).
MIN_SAMPLES = 10
#: A step between samples this many times a recording's median period is a hole in it (which
#: interpolation, the fit's or a bag reader's resampling, bridges in a straight line).
HOLE_FACTOR = 10.0

_NAME = re.compile(r"^[A-Za-z_][A-Za-z0-9_\-]*$")


def _num(x):
    """A number for a message: the shortest repr of the float, never a NumPy scalar repr."""
    return repr(float(x))


def quaternion_norm_problem(norm, arm, unit_tolerance=UNIT_TOLERANCE):
    """Why a quaternion of norm ``norm`` is refused, or None when it is within ``unit_tolerance`` of unit.

    Parameters
    ----------
    norm : float
        Euclidean norm of ``[qw, qx, qy, qz]``.
    arm : str
        Arm name, for the message.
    unit_tolerance : float
    """
    if abs(norm - 1.0) <= unit_tolerance:
        return None
    q = ", ".join(f"{arm}.{c}" for c in POSE_CHANNELS[3:])
    if norm == 0.0:
        return f"quaternion ({q}) is zero: it is no rotation"
    return f"quaternion ({q}) has norm {norm:.6g}, not unit within {unit_tolerance:g}; is the order w, x, y, z?"


def _check_arm_name(name):
    if not isinstance(name, str) or not _NAME.match(name):
        raise InputError(f"arm name {name!r} is not valid: use letters, digits, '_' or '-', starting with a letter")
    return name


def channel_name_problem(name):
    """Why ``name`` cannot name a scalar channel, or None when it can.

    A scalar channel is written as the column ``ARM.NAME``: the name follows the
    rule of arm names (letters, digits, ``_`` or ``-``, not starting with a
    digit or ``-``), so it holds no ``.``, ``,`` or white space, and it is none of
    the pose channels (:data:`coarm.geometry.POSE_CHANNELS`), which every arm has.
    """
    if not isinstance(name, str):
        return f"is not text (got {type(name).__name__})"
    if name in POSE_CHANNELS:
        return f"is a pose channel's name ({', '.join(POSE_CHANNELS)}); name the scalar channel otherwise"
    if not _NAME.match(name):
        return "is not valid: use letters, digits, '_' or '-', starting with a letter or '_'"
    return None


def _check_scalar_name(name):
    problem = channel_name_problem(name)
    if problem is not None:
        raise InputError(f"scalar channel name {name!r} {problem}")
    return name


def _check_count(value, what, low):
    """A whole number >= ``low`` given as an argument (a NumPy integer too, never a bool)."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Integral) or value < low:
        raise SettingsError(f"{what} must be a whole number >= {low}, got {value!r}")
    return int(value)


def arm_names(value):
    """Arm names as a tuple: a sequence of names, or one string listing them comma-separated.

    Raises
    ------
    InputError
        An empty or malformed name.
    """
    return _names(value)


def _names(value):
    if isinstance(value, str):
        value = [v.strip() for v in value.split(",")]
    names = tuple(value)
    if not names or any(not n for n in names):
        raise InputError(f"empty arm name in {value!r}")
    return tuple(_check_arm_name(n) for n in names)


@dataclass(frozen=True)
class Task:
    """Which arms lead (observed by the recognizer) and which follow (driven by coarm).

    Parameters
    ----------
    leaders : tuple of str, or str
        Leader arm names; a string may list several, comma-separated.
    followers : tuple of str, or str
        Follower arm names, likewise.
    """

    leaders: tuple = ("leader",)
    followers: tuple = ("follower",)

    def __post_init__(self):
        for role in ("leaders", "followers"):
            value = getattr(self, role)
            if not isinstance(value, str):
                value = tuple(value)
            if value == ():
                raise InputError(f"a task needs at least one of its {role} (got none)")
            object.__setattr__(self, role, _names(value))
        both = set(self.leaders) & set(self.followers)
        if both:
            raise InputError(f"arm {sorted(both)[0]!r} cannot both lead and follow")
        for group in (self.leaders, self.followers):
            if len(set(group)) != len(group):
                raise InputError(f"arm named twice in {','.join(group)!r}")

    @property
    def arms(self):
        """All arm names, leaders first."""
        return self.leaders + self.followers


@dataclass(frozen=True, eq=False)
class ArmTrajectory:
    """The recorded channels of one arm in one demonstration.

    Parameters
    ----------
    pose : ndarray, shape (n, 7)
        ``[x, y, z, qw, qx, qy, qz]`` per sample; metres, unit quaternion.
    scalars : dict of str to ndarray, shape (n,)
        Scalar channels by name, e.g. ``{"grasper": ...}`` (radians for a
        grasper angle; the unit is the recording's).
    """

    pose: np.ndarray
    scalars: dict = field(default_factory=dict)

    def __post_init__(self):
        # the values are checked (and located) when a DemonstrationSet is made; the names here, where they are given
        if not isinstance(self.scalars, Mapping):
            raise TypeError(
                f"ArmTrajectory scalars must be a dict of channel name to array, got {type(self.scalars).__name__}"
            )
        for name in self.scalars:
            _check_scalar_name(name)
        object.__setattr__(self, "scalars", dict(self.scalars))

    @property
    def position(self):
        """ndarray, shape (n, 3): positions in metres."""
        return self.pose[:, :3]

    @property
    def orientation(self):
        """ndarray, shape (n, 4): unit quaternions ``[w, x, y, z]``."""
        return self.pose[:, 3:]


@dataclass(frozen=True, eq=False)
class Demonstration:
    """One labelled demonstration of the whole cooperative task.

    Parameters
    ----------
    label : str
        The demonstration's name (the CSV ``demo`` column).
    t : ndarray, shape (n,)
        Time stamps in seconds, strictly increasing.
    arms : dict of str to ArmTrajectory
        Every arm's channels.
    source : str, optional
        File the demonstration was read from, for error messages.
    lines : ndarray of int, shape (n,), optional
        Line of ``source`` each sample came from (header = line 1).
    notes : tuple of str, optional
        What the reader found that a fit should warn of, one sentence each (a
        bag's follower topic with a hole the resampling bridges, topics that end
        early and cut the demonstration): :func:`coarm.model.fit_warnings` reports them.
    """

    label: str
    t: np.ndarray
    arms: dict
    source: str | None = None
    lines: np.ndarray | None = None
    notes: tuple = ()

    @property
    def n_samples(self):
        """Number of samples."""
        return len(self.t)

    @property
    def duration(self):
        """Duration ``tau_j`` in seconds (last time stamp minus first)."""
        return float(self.t[-1] - self.t[0])

    @property
    def elapsed(self):
        """ndarray, shape (n,): seconds since the first sample."""
        return self.t - self.t[0]

    @property
    def phase(self):
        """ndarray, shape (n,): progress ``(t - t_0) / tau`` in ``[0, 1]``."""
        return self.elapsed / self.duration

    def state(self, arm_names):
        """Poses of several arms side by side.

        Parameters
        ----------
        arm_names : sequence of str

        Returns
        -------
        state : ndarray, shape (n, 7 * len(arm_names))
        """
        return np.concatenate([self.arms[a].pose for a in arm_names], axis=1)

    def where(self, sample):
        """Location of a sample for error messages: ``(file, line)``."""
        if self.lines is not None:
            return self.source, int(self.lines[sample])
        return self.source, None

    def _error(self, message, sample=None, column=None):
        file, line = (self.source, None) if sample is None else self.where(sample)
        if line is None and sample is not None:
            message = f"demo {self.label!r}, sample {sample}: {message}"
        elif line is None:
            message = f"demo {self.label!r}: {message}"
        return InputError(message, file=file, line=line, column=column)


def _floats(demo, values, what, column):
    """``values`` as a new float array; values that are not numbers refused naming ``what``."""
    try:
        return np.array(values, dtype=float)
    except (TypeError, ValueError):
        raise demo._error(f"{what} must be numbers, got {_sample_text(values)}", column=column) from None


def _sample_text(values):
    text = repr(values)
    return text if len(text) <= 60 else text[:57] + "..."


def validate_demonstration(
    demo,
    arm_names=None,
    min_samples=MIN_SAMPLES,
    unit_tolerance=UNIT_TOLERANCE,
):
    """Check a demonstration and return a cleaned copy.

    Checks: time stamps finite and strictly increasing; every value finite;
    shapes consistent; quaternions within ``unit_tolerance`` of unit norm (then
    normalized) and not zero; at least ``min_samples`` samples. Quaternions are
    made sign-continuous along the demonstration (``q`` and ``-q`` are the same
    rotation; DMP fitting needs a continuous sign).

    Parameters
    ----------
    demo : Demonstration
    arm_names : sequence of str, optional
        Arms that must be present (default: all of ``demo.arms``).
    min_samples : int
    unit_tolerance : float

    Returns
    -------
    demo : Demonstration
        A new demonstration with normalized, sign-continuous quaternions.

    Raises
    ------
    InputError
        Naming the file, line (or demo and sample) and column.
    """
    if not isinstance(demo, Demonstration):
        raise TypeError(f"a demonstration must be a coarm.Demonstration, got {type(demo).__name__}")
    if not isinstance(demo.arms, Mapping):
        raise TypeError(
            f"demo {demo.label!r}: arms must be a dict of arm name to ArmTrajectory, got {type(demo.arms).__name__}"
        )
    t = _floats(demo, demo.t, "time stamps", "t")
    if t.ndim != 1:
        raise demo._error(f"time stamps must be one-dimensional, got shape {t.shape}", column="t")
    n = len(t)
    bad = np.flatnonzero(~np.isfinite(t))
    if len(bad):
        raise demo._error(f"time stamp {_num(t[bad[0]])} is not a finite number", bad[0], "t")
    step = np.diff(t)
    bad = np.flatnonzero(step <= 0.0)
    if len(bad):
        i = bad[0] + 1
        what = "repeats" if step[bad[0]] == 0.0 else "goes back from"
        raise demo._error(
            f"time {_num(t[i])} {what} the previous sample's {_num(t[i - 1])}: time stamps must increase strictly",
            i,
            "t",
        )
    if n < min_samples:
        file, line = demo.where(0) if n else (demo.source, None)
        raise InputError(
            f"demo {demo.label!r} has {n} samples, fewer than the {min_samples} needed to fit it",
            file=file,
            line=line,
            # only a CSV has a demo column (a JIGSAWS trial or a bag is one demonstration per file)
            column="demo" if str(file or "").lower().endswith(".csv") else None,
        )
    names = list(demo.arms) if arm_names is None else list(arm_names)
    arms = {}
    for name in names:
        if name not in demo.arms:
            raise demo._error(f"has no arm {name!r} (arms present: {', '.join(sorted(demo.arms))})")
        arm = demo.arms[name]
        if not isinstance(arm, ArmTrajectory):
            raise TypeError(
                f"demo {demo.label!r}: arm {name!r} must be a coarm.ArmTrajectory, got {type(arm).__name__}"
                " (an (n, 7) pose array is ArmTrajectory(pose))"
            )
        pose = _floats(demo, arm.pose, f"arm {name!r} pose", f"{name}.x")
        if pose.shape != (n, POSE_SIZE):
            raise demo._error(f"arm {name!r} pose has shape {pose.shape}, expected ({n}, 7)")
        finite = np.isfinite(pose)
        if not finite.all():
            i, c = np.argwhere(~finite)[0]
            raise demo._error(f"{_num(pose[i, c])} is not a finite number", i, f"{name}.{POSE_CHANNELS[c]}")
        far = np.abs(pose[:, :3]) > MAX_POSITION
        if far.any():
            i, c = np.argwhere(far)[0]
            raise demo._error(
                f"{_num(pose[i, c])} is no position in metres (beyond {MAX_POSITION:.0e} m of the origin)", i,
                f"{name}.{POSE_CHANNELS[c]}",
            )  # fmt: skip
        with np.errstate(over="ignore"):  # a norm of 1e200 overflows to inf: refused below, without a warning
            norm = np.linalg.norm(pose[:, 3:], axis=1)
        off = np.abs(norm - 1.0) > unit_tolerance + NORM_SLACK
        if off.any():
            i = int(np.flatnonzero(off)[0])
            raise demo._error(quaternion_norm_problem(float(norm[i]), name, unit_tolerance), i, f"{name}.qw")
        # rescale only what is measurably off unit, so unit input is kept bit for bit
        scale = np.where(np.abs(norm - 1.0) > 1e-12, norm, 1.0)
        pose[:, 3:] = make_sign_continuous(pose[:, 3:] / scale[:, None])
        scalars = {}
        for key, values in arm.scalars.items():
            problem = channel_name_problem(key)
            if problem is not None:
                raise demo._error(f"arm {name!r}: scalar channel name {key!r} {problem}")
            v = _floats(demo, values, f"channel {name}.{key}", f"{name}.{key}")
            if v.shape != (n,):
                raise demo._error(f"channel {name}.{key} has shape {v.shape}, expected ({n},)")
            bad = np.flatnonzero(~np.isfinite(v))
            if len(bad):
                raise demo._error(f"{_num(v[bad[0]])} is not a finite number", bad[0], f"{name}.{key}")
            scalars[key] = v
        arms[name] = ArmTrajectory(pose=pose, scalars=scalars)
    lines = None if demo.lines is None else np.asarray(demo.lines, dtype=np.int64)
    return Demonstration(str(demo.label), t, arms, source=demo.source, lines=lines, notes=tuple(demo.notes))


class DemonstrationSet:
    """A validated, labelled set of demonstrations of one task.

    A sequence: ``len(demos)``, ``demos[i]`` (an index, negative ones too) or
    ``demos["label"]``, ``for d in demos``; ``demos.labels`` and ``demos.task``
    describe it.

    Parameters
    ----------
    demonstrations : sequence of Demonstration
        At least one; labels unique.
    task : Task, optional
        Leader and follower arms (default: ``leader`` and ``follower``).
    min_samples : int, optional
        Fewest samples per demonstration, at least 1 (:func:`coarm.fit` needs
        more: at least two, and at least the recognition window).
    unit_tolerance : float, optional
        Allowed deviation of quaternion norms from 1 before they are rejected.

    Raises
    ------
    InputError
        On the first problem found, located by file, line and column where known.
    SettingsError
        ``min_samples`` or ``unit_tolerance`` out of range.
    TypeError
        Something that is not a Demonstration (or an arm that is not an ArmTrajectory).
    """

    def __init__(self, demonstrations, task=None, min_samples=MIN_SAMPLES, unit_tolerance=UNIT_TOLERANCE):
        if task is not None and not isinstance(task, Task):
            raise TypeError(f"task must be a coarm.Task, got {type(task).__name__}")
        self.task = Task() if task is None else task
        min_samples = _check_count(min_samples, "min_samples", 1)
        if (
            isinstance(unit_tolerance, (bool, np.bool_))
            or not isinstance(unit_tolerance, numbers.Real)
            or not (math.isfinite(unit_tolerance) and unit_tolerance >= 0)
        ):
            raise SettingsError(f"unit_tolerance must be a finite number >= 0, got {unit_tolerance!r}")
        unit_tolerance = float(unit_tolerance)
        if isinstance(demonstrations, Demonstration):
            raise TypeError("demonstrations must be a sequence of coarm.Demonstration; got one (pass [demo])")
        try:
            demos = list(demonstrations)
        except TypeError:
            raise TypeError(
                f"demonstrations must be a sequence of coarm.Demonstration, got {type(demonstrations).__name__}"
            ) from None
        if not demos:
            raise InputError("no demonstrations")
        for i, d in enumerate(demos):
            if not isinstance(d, Demonstration):
                raise TypeError(f"demonstrations[{i}] must be a coarm.Demonstration, got {type(d).__name__}")
        labels = [str(d.label) for d in demos]
        for i, lab in enumerate(labels):
            if not lab.strip():
                try:
                    file, line = demos[i].where(0)
                except (IndexError, TypeError):
                    file, line = demos[i].source, None
                raise InputError(
                    f"demonstration {i} has an empty label: every demonstration needs a name (it is the demo "
                    "column of coarm follow's output)",
                    file=file, line=line,
                )  # fmt: skip
        if len(set(labels)) != len(labels):
            dup = next(lab for lab in labels if labels.count(lab) > 1)
            raise InputError(f"demo label {dup!r} is used twice")
        arms = self.task.arms
        self._demos = [
            validate_demonstration(d, arms, min_samples=min_samples, unit_tolerance=unit_tolerance) for d in demos
        ]
        # every demonstration must carry the same follower channels: the follower
        # commands all of them whichever demonstration it replays
        first = self._demos[0]
        for d in self._demos[1:]:
            for a in arms:
                want, got = set(first.arms[a].scalars), set(d.arms[a].scalars)
                if want != got:
                    missing = sorted(want ^ got)[0]
                    raise d._error(
                        f"channel {a}.{missing} is in some demonstrations but not in others", column=f"{a}.{missing}"
                    )

    # -- container protocol ------------------------------------------------------------
    def __len__(self):
        return len(self._demos)

    def __iter__(self):
        return iter(self._demos)

    def __getitem__(self, key):
        if isinstance(key, str):
            for d in self._demos:
                if d.label == key:
                    return d
            raise KeyError(key)
        return self._demos[key]

    def __repr__(self):
        return (
            f"DemonstrationSet({len(self)} demos, {self.n_samples} samples, "
            f"leaders={','.join(self.task.leaders)}, followers={','.join(self.task.followers)})"
        )

    # -- views ---------------------------------------------------------------------------
    @property
    def labels(self):
        """list of str: demonstration labels, in order."""
        return [d.label for d in self._demos]

    @property
    def durations(self):
        """ndarray, shape (n_demos,): durations ``tau_j`` in seconds."""
        return np.array([d.duration for d in self._demos])

    @property
    def n_samples(self):
        """Total number of samples ``m`` over all demonstrations."""
        return int(sum(d.n_samples for d in self._demos))

    def scalar_channels(self, arm):
        """Names of an arm's scalar channels, sorted."""
        return sorted(self._demos[0].arms[arm].scalars)

    @property
    def sample_period(self):
        """Median time between consecutive samples over all demonstrations, seconds."""
        return float(np.median(np.concatenate([np.diff(d.t) for d in self._demos])))

    def leader_samples(self):
        """The sample motion matrix of the leader arms (DESIGN §4.2).

        Returns
        -------
        states : ndarray, shape (m, 7 * n_leaders)
            Leader states of all demonstrations, concatenated in order.
        demo_index : ndarray of int, shape (m,)
            Index of the demonstration each sample belongs to.
        elapsed : ndarray, shape (m,)
            Seconds since the start of its demonstration.
        """
        leaders = self.task.leaders
        states = np.concatenate([d.state(leaders) for d in self._demos], axis=0)
        demo_index = np.concatenate([np.full(d.n_samples, j, dtype=np.int64) for j, d in enumerate(self._demos)])
        elapsed = np.concatenate([d.elapsed for d in self._demos])
        return states, demo_index, elapsed


def resample(t_src, values, t_dst, rotation=False):
    """Resample a recorded channel at other instants.

    Parameters
    ----------
    t_src : ndarray, shape (k,)
        Recorded time stamps, strictly increasing (seconds, or integer nanoseconds).
    values : ndarray, shape (k, d)
        Recorded values; with ``rotation=True``, unit quaternions (d = 4).
    t_dst : ndarray, shape (n,)
        Instants to sample, within ``[t_src[0], t_src[-1]]``, same unit.
    rotation : bool
        Slerp between quaternions instead of interpolating linearly.

    Returns
    -------
    ndarray, shape (n, d)
        Values at ``t_dst``; a recorded sample is copied exactly where
        ``t_dst`` hits its stamp.
    """
    t_src = np.asarray(t_src)
    t_dst = np.asarray(t_dst)
    values = np.asarray(values, dtype=float)
    k = len(t_src)
    hit = np.searchsorted(t_src, t_dst, side="left")
    exact = (hit < k) & (t_src[np.minimum(hit, k - 1)] == t_dst)
    out = values[np.minimum(hit, k - 1)].copy()
    between = ~exact
    if between.any():
        i1 = np.clip(hit[between], 1, k - 1)
        i0 = i1 - 1
        # differences first: exact in integer nanoseconds before any rounding to float
        frac = ((t_dst[between] - t_src[i0]) / (t_src[i1] - t_src[i0])).astype(float)
        if rotation:
            out[between] = slerp(values[i0], values[i1], frac)
        else:
            out[between] = values[i0] + frac[:, None] * (values[i1] - values[i0])
    return out


def cell_average(t_src, values, t_dst, half_width):
    """The mean of a recorded channel's straight-line interpolant over a cell around each instant.

    The cell is ``[t - w, t + w]`` with ``w = min(half_width, t - t_src[0], t_src[-1] - t)``
    (symmetric, so a straight line is kept exactly, at the ends too, where the cell
    shrinks to the instant itself). Integrating the interpolant rather than averaging
    the samples weighs unevenly spaced samples by the time they stand for and bridges
    holes as :func:`resample` does.

    Parameters
    ----------
    t_src : ndarray, shape (k,)
        Recorded time stamps, seconds, strictly increasing, k >= 2.
    values : ndarray, shape (k, d)
    t_dst : ndarray, shape (n,)
        Instants within ``[t_src[0], t_src[-1]]``.
    half_width : float
        Seconds, >= 0.

    Returns
    -------
    ndarray, shape (n, d)
    """
    origin = t_src[0]
    ts = np.asarray(t_src, dtype=float) - origin  # relative: epoch stamps keep their precision
    td = np.asarray(t_dst, dtype=float) - origin
    x = np.asarray(values, dtype=float)
    h = np.diff(ts)
    slope = np.diff(x, axis=0) / h[:, None]
    cumulative = np.zeros_like(x)
    np.cumsum(0.5 * (x[1:] + x[:-1]) * h[:, None], axis=0, out=cumulative[1:])

    def integral(tau):  # of the interpolant from ts[0] to tau
        i = np.clip(np.searchsorted(ts, tau, side="right") - 1, 0, len(ts) - 2)
        u = (tau - ts[i])[:, None]
        return cumulative[i] + x[i] * u + 0.5 * slope[i] * u * u

    w = np.maximum(np.minimum(np.minimum(half_width, td - ts[0]), ts[-1] - td), 0.0)
    wide = w > 0.0
    out = np.empty((len(td), x.shape[1]))
    out[~wide] = resample(ts, x, td[~wide])  # the value at the instant, where the cell is empty (the ends)
    lo, hi = td[wide] - w[wide], td[wide] + w[wide]
    out[wide] = (integral(hi) - integral(lo)) / (2.0 * w[wide])[:, None]
    return out


def resample_demonstration(demo, period):
    """A demonstration sampled every ``period`` seconds, from its first sample to its last or just before.

    Each new sample is the mean of the recording over the ``period`` around it
    (:func:`cell_average`): sensor noise in a fast recording averages out
    instead of passing through every kept sample (1 kHz recordings with 0.1 mm
    of noise, every eighth sample kept: 2 of 16 replays of the built-in
    executions followed 75-99 mm off; averaged, 3.5 mm p95 at most). Positions and scalar
    channels are averaged as they are, orientations as sign-continuous
    quaternions then normalized (their chordal mean, which for the few degrees
    of an 8 ms cell is the rotation mean). Each new sample keeps the line of
    the recorded sample at or before it, for error messages.

    Parameters
    ----------
    demo : Demonstration
        Validated (strictly increasing time stamps, sign-continuous quaternions), at least 2 samples.
    period : float
        Seconds between the new samples, > 0.

    Returns
    -------
    Demonstration
        ``floor(duration / period) + 1`` samples; the recording's last up to
        ``period`` seconds (a rest, mostly) are left out unless the grid hits
        its end.
    """
    period = float(period)
    if not (math.isfinite(period) and period > 0.0):
        raise SettingsError(f"a resampling period must be a finite number > 0, got {period!r}")
    # the tolerance keeps the last sample where rounding puts the grid a hair past the end
    count = int(math.floor(demo.duration / period * (1.0 + 1e-12))) + 1
    t = demo.t[0] + np.arange(count) * period
    t[-1] = min(t[-1], demo.t[-1])
    arms = {}
    for name, arm in demo.arms.items():
        position = cell_average(demo.t, arm.position, t, period / 2)
        orientation = normalize_quaternions(cell_average(demo.t, arm.orientation, t, period / 2))
        scalars = {c: cell_average(demo.t, v[:, None], t, period / 2)[:, 0] for c, v in arm.scalars.items()}
        arms[name] = ArmTrajectory(np.concatenate([position, orientation], axis=1), scalars)
    lines = None
    if demo.lines is not None:
        lines = demo.lines[np.clip(np.searchsorted(demo.t, t, side="right") - 1, 0, demo.n_samples - 1)]
    return Demonstration(demo.label, t, arms, demo.source, lines, demo.notes)


#: Recordings within this factor of the set's target rate are kept as recorded (jitter, clock drift).
RATE_KEPT = 1.1


def limit_sample_rate(demos, rate):
    """The demonstrations brought to one rate: the slower of ``rate`` and the slowest recording's.

    A recording faster than that by more than :data:`RATE_KEPT` is resampled
    to it (:func:`resample_demonstration`); the others are kept as recorded.
    So a set of robot recordings at 1 kHz is fitted at ``rate`` (125 Hz by
    default), and one that mixes 1 kHz with 30 Hz at 30 Hz.

    Parameters
    ----------
    demos : DemonstrationSet
    rate : float
        Hz, > 0.

    Returns
    -------
    demos : DemonstrationSet
        ``demos`` itself where none is resampled.
    resampled : list of (str, float)
        Label and recorded rate (Hz, from the median sample period) of each
        demonstration resampled.
    target : float
        The rate they were resampled to, Hz.
    """
    rate = float(rate)
    if not (math.isfinite(rate) and rate > 0.0):
        raise SettingsError(f"a sample rate must be a finite number > 0, got {rate!r}")
    recorded = [1.0 / float(np.median(np.diff(d.t))) if d.n_samples > 1 else math.inf for d in demos]
    slowest = min(recorded)
    target = rate if slowest * RATE_KEPT >= rate else slowest  # a recording near the rate keeps it the target
    out, resampled = [], []
    for d, r in zip(demos, recorded):
        if math.isfinite(r) and r > target * RATE_KEPT:
            out.append(resample_demonstration(d, 1.0 / target))
            resampled.append((d.label, r))
        else:  # at the rate, a little above it, or too short to have one (fit refuses it, saying why)
            out.append(d)
    if not resampled:
        return demos, resampled, target
    # a recording may have become shorter than a set's usual minimum: fit says so, naming the rate
    return DemonstrationSet(out, demos.task, min_samples=1), resampled, target
