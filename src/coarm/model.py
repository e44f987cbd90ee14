"""The model: hierarchical database of leader motion plus follower DMPs, fitted, saved, loaded.

:func:`fit` learns a :class:`Model` from a :class:`~coarm.demonstrations.DemonstrationSet`;
:meth:`Model.save` writes it as a NumPy ``.npz`` archive and :func:`load` reads it
back. The archive holds plain numeric and text arrays only, is read with
``allow_pickle=False`` (opening a model never executes code), is checked
completely on load (a crafted file cannot make the controller index out of
bounds), and is byte-for-byte the same for the same demonstrations and
settings.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import time

import numpy as np

from . import __version__
from .database import DatabaseSettings, HierarchicalDatabase, database_from_demonstrations
from .demonstrations import HOLE_FACTOR, DemonstrationSet, Task, limit_sample_rate
from .dmp import DMPSettings, FollowerDMPs, basis_count, basis_width, fit_follower_dmps
from .errors import InputError, ModelFileError, SettingsError
from .follower import Follower, FollowerSettings
from .geometry import pose_distance
from .io import read_npz, write_npz
from .recognition import RecognitionSettings

#: Identifies a coarm model archive.
MODEL_FORMAT = "coarm-model"
#: Version of the archive layout; a loader refuses other versions.
FORMAT_VERSION = 1

#: Largest magnitude of any number in a model file: beyond it a number is damage. Metres, seconds,
#: radians and their rates are far below, and so are the DMPs' forcing weights, the largest numbers a
#: fit writes (they grow with tau^2: 4e8 on the 2-minute JIGSAWS trials, ~1e11 for an hour-long
#: demonstration). Below it, squares and products on the control path cannot overflow.
LARGEST = 1e15

_SECTIONS = {
    "database": DatabaseSettings,
    "recognition": RecognitionSettings,
    "dmp": DMPSettings,
    "follower": FollowerSettings,
}


@dataclasses.dataclass(frozen=True)
class Settings:
    """Every setting of a model, by component.

    Parameters
    ----------
    database : DatabaseSettings
        How the hierarchical database is built (fit time).
    recognition : RecognitionSettings
        How it is searched and how recognition is tracked over time (run time).
    dmp : DMPSettings
        How follower DMPs are fitted and integrated.
    follower : FollowerSettings
        How the follower turns recognition into motion (run time).
    """

    database: DatabaseSettings = dataclasses.field(default_factory=DatabaseSettings)
    recognition: RecognitionSettings = dataclasses.field(default_factory=RecognitionSettings)
    dmp: DMPSettings = dataclasses.field(default_factory=DMPSettings)
    follower: FollowerSettings = dataclasses.field(default_factory=FollowerSettings)

    def to_dict(self):
        """``{section: {name: value}}``."""
        return {name: getattr(self, name).to_dict() for name in _SECTIONS}

    @classmethod
    def from_dict(cls, values):
        """Build from :meth:`to_dict` output; missing names take their defaults.

        Raises
        ------
        SettingsError
            Unknown section or setting, or a value out of range.
        """
        unknown = sorted(set(values) - set(_SECTIONS))
        if unknown:
            raise SettingsError(f"unknown settings section {unknown[0]!r}")
        return cls(**{name: kind.from_dict(values.get(name, {})) for name, kind in _SECTIONS.items()})

    def replace(self, **changes):
        """A copy with settings changed, named ``section__name`` or by their unique plain name.

        Examples
        --------
        >>> Settings().replace(spread_threshold=0.002, follower__feedforward=False)  # doctest: +SKIP
        """
        values = self.to_dict()
        for key, value in changes.items():
            if "__" in key:
                section, name = key.split("__", 1)
            else:
                owners = [sec for sec, kind in _SECTIONS.items() if key in {f.name for f in dataclasses.fields(kind)}]
                if not owners:
                    raise SettingsError(f"unknown setting {key!r}")
                if len(owners) > 1:
                    raise SettingsError(f"setting {key!r} is ambiguous: say {owners[0]}__{key} or {owners[1]}__{key}")
                section, name = owners[0], key
            if section not in values or name not in values[section]:
                raise SettingsError(f"unknown setting {section}.{name}")
            values[section][name] = value
        return Settings.from_dict(values)

    def to_json(self):
        """Canonical JSON, as stored in model files."""
        return json.dumps(self.to_dict(), sort_keys=True)


class Model:
    """A fitted model: what the follower controller needs, nothing else.

    Attributes
    ----------
    task : Task
    labels : tuple of str
        Demonstration labels, in order.
    durations : ndarray, shape (n_demos,)
        ``tau_j``, seconds.
    sample_period : float
        Median sample period of the demonstrations, seconds (the recognizer
        resamples observations to it).
    scalar_channels : tuple of str
        Follower scalar channels as ``arm.channel``, in command order.
    database : HierarchicalDatabase
    dmps : FollowerDMPs
    settings : Settings
    """

    def __init__(self, task, labels, sample_period, database, dmps, settings):
        self.task = task
        self.labels = tuple(labels)
        self.sample_period = float(sample_period)
        self.database = database
        self.dmps = dmps
        self.settings = settings
        self.durations = np.asarray(dmps.duration, dtype=float)
        self.scalar_channels = tuple(dmps.scalar_channels)
        self._check()

    def _check(self):
        db, dm = self.database, self.dmps
        n = len(self.labels)
        if db.n_demos != n or dm.n_demos != n:
            raise ModelFileError(f"the database has {db.n_demos} demos and the DMPs {dm.n_demos}, the labels {n}")
        if any(not str(x).strip() for x in self.labels):
            raise ModelFileError("a demonstration label is empty")
        if len(set(self.labels)) != n:
            twice = sorted({x for x in self.labels if self.labels.count(x) > 1})
            raise ModelFileError(f"demonstration label(s) {', '.join(map(repr, twice))} given twice")
        dbs = self.settings.database
        if not np.array_equal(db.metric, [dbs.position_weight, dbs.orientation_weight]):
            raise ModelFileError(
                f"the database was built with distance weights {db.metric[0]:g}, {db.metric[1]:g} m/rad, the settings"
                f" say {dbs.position_weight:g}, {dbs.orientation_weight:g}"
            )
        if db.n_arms != len(self.task.leaders):
            raise ModelFileError(f"the database holds {db.n_arms} leader arms, the task names {len(self.task.leaders)}")
        if tuple(dm.arms) != tuple(self.task.followers):
            raise ModelFileError(f"the DMPs drive arms {dm.arms}, the task names {self.task.followers}")
        if not np.allclose(db.demo_durations, dm.duration, rtol=1e-9, atol=1e-9):
            raise ModelFileError("the database's and the DMPs' demonstration durations differ")
        if not (self.sample_period > 0 and np.isfinite(self.sample_period)):
            raise ModelFileError(f"sample period {self.sample_period!r} is not a positive number")
        if self.sample_period < MIN_SAMPLE_PERIOD:
            raise ModelFileError(
                f"sample period {self.sample_period!r} s is shorter than {MIN_SAMPLE_PERIOD:g} s (faster than 10 kHz)"
            )
        # the DMPs' gains and basis functions follow from the fit settings: a file whose values do not
        # (e.g. a corrupted width, which sizes the integrator's buffers) would make the integrator fail
        ds = self.settings.dmp
        if not all(math.isclose(a, b, rel_tol=1e-9) for a, b in ((dm.alpha_z, ds.alpha_z), (dm.beta_z, ds.beta_z))):
            raise ModelFileError(
                f"the DMPs' gains (alpha_z {dm.alpha_z:g}, beta_z {dm.beta_z:g}) are not those of the settings"
                f" ({ds.alpha_z:g}, {ds.beta_z:g})"
            )
        # ... and each goal is its demonstration's last follower sample (an altered goal is a jump)
        last = dm.sample_value[dm.sample_offset[1:] - 1]
        if not np.array_equal(dm.goal, last):
            j = int(np.flatnonzero(np.any(dm.goal != last, axis=1))[0])
            raise ModelFileError(f"demo {j}: the DMPs' goal is not the demonstration's last follower sample")
        for j, tau in enumerate(dm.duration):
            n = int(dm.basis_offset[j + 1] - dm.basis_offset[j])
            n_samples = int(dm.sample_offset[j + 1] - dm.sample_offset[j])
            # the count is capped at the sample count; a model fitted before the cap may hold the uncapped one
            counts = (basis_count(float(tau), ds, n_samples), basis_count(float(tau), ds))
            if n not in counts or not math.isclose(dm.basis_width[j], basis_width(n, ds.basis_overlap), rel_tol=1e-9):
                raise ModelFileError(
                    f"demo {j}: the DMPs' {n} basis functions of width {dm.basis_width[j]:g} are not those the"
                    " settings give"
                )

    def __repr__(self):
        return (
            f"Model({len(self.labels)} demos, {self.database.n_samples} leader samples, "
            f"{self.database.n_levels} levels, leaders={','.join(self.task.leaders)}, "
            f"followers={','.join(self.task.followers)})"
        )

    @property
    def follower_columns(self):
        """Columns of the follower commands, ``arm.channel``: each arm's pose, then that arm's scalar channels."""
        return self.output_columns()[1:-4]

    def output_columns(self):
        """The columns of ``coarm follow`` output for this model (DESIGN §3), ``t`` first, ``nu`` last."""
        from .io import follower_output_columns

        per_arm = {a: [c.split(".", 1)[1] for c in self.scalar_channels if c.split(".", 1)[0] == a]
                   for a in self.task.followers}  # fmt: skip
        return follower_output_columns(self.task.followers, per_arm)

    def output_table(self, run):
        """A :class:`~coarm.follower.FollowRun` as ``coarm follow`` writes it.

        Returns
        -------
        columns : list of str
            :meth:`output_columns`.
        numbers : ndarray, shape (k, len(columns) - 1)
            Every column but ``demo``, in column order (each arm's pose, then its scalars).
        labels : list of str
            The ``demo`` column: the replayed demonstration's label per tick.
        """
        from .io import follower_output_numbers

        numbers = follower_output_numbers(run.t, run.poses, run.scalars, self.task.followers, self.scalar_channels,
                                          run.phase, run.leader_phase, run.nu)  # fmt: skip
        return self.output_columns(), numbers, [self.labels[j] for j in run.demo]

    def follower(self, settings=None, recognition=None, **changes):
        """A new online follower controller for this model.

        Parameters
        ----------
        settings : FollowerSettings or Settings, optional
            Default: the model's. A whole :class:`Settings` gives its follower
            and recognition sections (its database and DMP sections must be the
            model's: they are fixed when the model is fitted).
        recognition : RecognitionSettings, optional
            Default: the model's (or that of ``settings`` when it is a :class:`Settings`).
        **changes
            Individual follower or recognition settings to change, e.g.
            ``feedforward=False`` or ``unknown_distance=0.03``, applied on top of
            ``settings`` and ``recognition``.

        Returns
        -------
        Follower

        Raises
        ------
        TypeError
            ``settings`` or ``recognition`` of another type.
        SettingsError
            An unknown setting, a value out of range, or a change to a setting fixed at fit time.
        """
        if "dt" in changes:
            # DESIGN §6 sketches model.follower(dt=0.002): the step comes from the stream's time stamps instead
            raise SettingsError(
                "follower: there is no dt setting: every tick's step is the difference of the time stamps"
                " passed to step(t, leader_state), at whatever rate the loop runs"
            )
        base = self.settings
        if isinstance(settings, Settings):
            for section in ("database", "dmp"):
                if getattr(settings, section) != getattr(base, section):
                    raise SettingsError(
                        f"settings: the {section} settings differ from the model's, and they are fixed when the"
                        " model is fitted; pass settings.follower and settings.recognition, or fit again"
                    )
            if recognition is None:
                recognition = settings.recognition
            settings = settings.follower
        if settings is not None and not isinstance(settings, FollowerSettings):
            raise TypeError(f"settings must be a FollowerSettings (or a whole Settings), got {type(settings).__name__}")
        if recognition is not None and not isinstance(recognition, RecognitionSettings):
            raise TypeError(f"recognition must be a RecognitionSettings, got {type(recognition).__name__}")
        if changes:
            s = dataclasses.replace(
                base,
                follower=base.follower if settings is None else settings,
                recognition=base.recognition if recognition is None else recognition,
            )
            changed = s.replace(**changes)
            for section in ("database", "dmp"):
                if getattr(changed, section) != getattr(s, section):
                    name = next(k for k in changes if k.split("__")[-1] in getattr(s, section).to_dict())
                    raise SettingsError(
                        f"setting {name!r} is a {section} setting, fixed when the model is fitted:"
                        " fit again to change it"
                    )
            settings, recognition = changed.follower, changed.recognition
        follower_settings = self.settings.follower if settings is None else settings
        if follower_settings.generalization == "blend":
            from .generalization import BlendFollower

            return BlendFollower(self, settings=settings, recognition=recognition)
        return Follower(self, settings=settings, recognition=recognition)

    # -- persistence --------------------------------------------------------------------------
    def to_arrays(self):
        """All of the model as named plain arrays (what :meth:`save` writes)."""
        header = {
            "leaders": list(self.task.leaders),
            "followers": list(self.task.followers),
            "labels": list(self.labels),
            "sample_period": self.sample_period,
        }
        arrays = {
            "model.format": np.array(MODEL_FORMAT),
            "model.format_version": np.array(FORMAT_VERSION, dtype=np.int64),
            "model.coarm_version": np.array(__version__),
            "model.header": np.array(json.dumps(header, sort_keys=True)),
            "model.settings": np.array(self.settings.to_json()),
        }
        arrays.update(self.database.to_arrays())
        arrays.update(self.dmps.to_arrays())
        return arrays

    def save(self, path):
        """Write the model to ``path`` (``.npz``), atomically and reproducibly."""
        write_npz(path, self.to_arrays())

    @classmethod
    def from_arrays(cls, arrays, source="model"):
        """Rebuild a model from :meth:`to_arrays` output, checking everything.

        Raises
        ------
        ModelFileError
        """

        def text(key):
            if key not in arrays:
                raise ModelFileError(f"{source}: not a coarm model (no {key!r} entry)")
            value = arrays[key]
            if value.dtype.kind != "U" or value.shape != ():
                raise ModelFileError(f"{source}: entry {key!r} must be a text scalar")
            return str(value)

        if text("model.format") != MODEL_FORMAT:
            raise ModelFileError(f"{source}: not a coarm model (format {text('model.format')!r})")
        version = arrays.get("model.format_version")
        if version is None or version.shape != () or version.dtype.kind not in "iu":
            raise ModelFileError(f"{source}: model format version missing or not an integer")
        if int(version) != FORMAT_VERSION:
            raise ModelFileError(
                f"{source}: model format version {int(version)}; this coarm reads version {FORMAT_VERSION}"
                " (fit the model again with this coarm)"
            )
        try:
            header = json.loads(text("model.header"))
            values = json.loads(text("model.settings"))
            task = Task(tuple(header["leaders"]), tuple(header["followers"]))
            labels = [str(x) for x in header["labels"]]
            period = float(header["sample_period"])
            database = values.get("database") if isinstance(values, dict) else None
            if isinstance(database, dict) and "max_sample_rate" not in database and period > 0.0:
                # written before fit resampled fast recordings: it was fitted at its own rate, and says so
                database["max_sample_rate"] = min(max(125.0, 1.0 / period), 1.0 / MIN_SAMPLE_PERIOD)
            settings = Settings.from_dict(values)
        except ModelFileError:
            raise
        except (ValueError, KeyError, TypeError, SettingsError) as e:
            raise ModelFileError(f"{source}: damaged model header or settings ({e})") from None
        except RecursionError:
            raise ModelFileError(f"{source}: damaged model header or settings (nested too deeply)") from None
        for key in sorted(arrays):
            value = arrays[key]
            if value.dtype.kind == "f" and value.size:
                with np.errstate(invalid="ignore"):
                    huge = np.isfinite(value) & (np.abs(value) > LARGEST)
                if huge.any():
                    raise ModelFileError(f"{source}: array {key} holds {float(value[huge][0])!r}, beyond {LARGEST:g}")
        try:
            # the checks refuse what is out of range; huge numbers must not also warn on the way (a second
            # line on the user's stderr)
            with np.errstate(all="ignore"):
                database = HierarchicalDatabase.from_arrays(arrays)
                dmps = FollowerDMPs.from_arrays(arrays)
                return cls(task, labels, period, database, dmps, settings)
        except ModelFileError as e:
            raise ModelFileError(f"{source}: {e}") from None

    @classmethod
    def load(cls, path):
        """Read a model file written by :meth:`save` (never unpickles anything).

        Raises
        ------
        ModelFileError
        """
        return cls.from_arrays(read_npz(path, check=_check_member_shapes), source=str(path))

    # -- description --------------------------------------------------------------------------
    def describe(self):
        """A plain-text description: task, demonstrations, tree shape per level, settings."""
        db = self.database
        lines = [
            f"coarm model ({MODEL_FORMAT} v{FORMAT_VERSION})",
            f"  leaders: {', '.join(self.task.leaders)}",
            f"  followers: {', '.join(self.task.followers)}"
            + (f" (scalar channels: {', '.join(self.scalar_channels)})" if self.scalar_channels else ""),
            f"  demonstrations: {len(self.labels)}, sample period {self.sample_period * 1000:.3g} ms",
        ]
        for label, tau in zip(self.labels, self.durations):
            lines.append(f"    {label}: {tau:.3f} s")
        lines.append(db.summary())
        lines.append("  settings:")
        for section, values in self.settings.to_dict().items():
            lines.append(f"    {section}: " + ", ".join(f"{k}={v}" for k, v in sorted(values.items())))
        return "\n".join(lines)


#: Largest ratio between two demonstrations' median sample periods that :func:`fit` takes.
RATE_SPREAD = 1.5
#: Shortest sample period of a model, seconds (10 kHz): the online buffers are sized in sample periods
#: (the tempo fit holds ``tempo_window / period`` measurements), and no arm is recorded faster.
MIN_SAMPLE_PERIOD = 1e-4


def _check_not_too_fast(demos):
    periods = np.array([np.median(np.diff(d.t)) if d.n_samples > 1 else np.inf for d in demos])
    fast = int(np.argmin(periods))
    if periods[fast] < MIN_SAMPLE_PERIOD:
        file, line = demos[fast].where(0)
        raise InputError(
            f"demonstration {demos[fast].label!r} is sampled every {periods[fast] * 1e6:.3g} µs, faster than "
            f"{1 / MIN_SAMPLE_PERIOD:g} Hz: resample it (t in seconds?)",
            file=file, line=line,
        )  # fmt: skip


def _check_common_rate(demos):
    periods = np.array([np.median(np.diff(d.t)) for d in demos])
    slow, fast = int(np.argmax(periods)), int(np.argmin(periods))
    file, line = demos[slow].where(0)
    if periods[slow] > RATE_SPREAD * periods[fast]:
        raise InputError(
            f"demonstrations sampled at different rates: {demos[slow].label!r} every {periods[slow] * 1000:.3g} ms, "
            f"{demos[fast].label!r} every {periods[fast] * 1000:.3g} ms; resample them to one rate "
            "(the database compares windows sample by sample at one sample period)",
            file=file, line=line,
        )  # fmt: skip


def one_blas_thread():
    """A context in which BLAS and LAPACK run on one thread (with threadpoolctl installed; else nothing).

    The fit's linear algebra is many small banded solves: threads buy nothing
    there, and where another process keeps the cores busy OpenBLAS's threads
    wait on each other. A JIGSAWS fit took 2.1 s on an idle machine and 23 s
    beside one matrix-multiplying process; on one thread 3.5 s.
    ``pip install 'coarm[fast]'`` installs threadpoolctl.

    threadpoolctl limits only the libraries loaded when the context is entered,
    and SciPy's linear algebra brings its own OpenBLAS, so that is loaded first:
    otherwise the first fit in a process (the one ``coarm fit`` runs) kept
    every core's thread.
    """
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:  # an optional extra
        return contextlib.nullcontext()
    import scipy.linalg  # noqa: F401  (its BLAS, loaded now, is limited too)
    import scipy.sparse  # noqa: F401

    return threadpool_limits(limits=1, user_api="blas")


#: A demonstrated arm whose positions span more than this (m) was probably recorded in millimetres.
WORKSPACE_SPAN = 5.0


def fit_warnings(demos, settings=None):
    """What looks wrong in demonstrations that :func:`fit` accepts: one sentence each, worst first.

    ``coarm fit`` prints them; the model is fitted either way (each can be
    meant). Checked: a median sample period longer than the ``max_gap`` a
    leader stream may leave between ticks (``t`` in milliseconds?), an arm's
    positions spanning more than :data:`WORKSPACE_SPAN` (millimetres?), and a
    step between samples of more than :data:`HOLE_FACTOR` median periods and
    ``max_gap`` (a hole in the recording, which the fit bridges in a straight line),
    a leader that never moves as fast as ``tempo_speed`` (the follower would
    only creep after the leader's phase), and what the reader noted
    (:attr:`Demonstration.notes <coarm.demonstrations.Demonstration>`: a bag
    topic's hole, bridged in a straight line; topics that cut the demonstration short).

    Parameters
    ----------
    demos : DemonstrationSet
    settings : Settings, optional

    Returns
    -------
    list of str
        Each prefixed with ``file:line:`` where the demonstration came from a file.
    """
    settings = Settings() if settings is None else settings
    max_gap = settings.recognition.max_gap
    found = {}  # kind -> [the first demonstration's sentence, how many demonstrations]

    def note(kind, sentence):
        found.setdefault(kind, [sentence, 0])[1] += 1

    def at(d, i):
        file, line = d.where(i)
        return f"{file}:{line}: " if file is not None and line is not None else (f"{file}: " if file else "")

    for d in demos:
        steps = np.diff(d.t)
        period = float(np.median(steps))
        if period > max_gap:
            note("slow", f"{at(d, 0)}demo {d.label!r} is sampled every {period:.4g} s (median), slower than "
                 f"the {max_gap:g} s a stream may leave between ticks: is t in milliseconds? t is seconds")  # fmt: skip
            continue
        spans = {name: float(np.max(np.ptp(d.arms[name].position, axis=0))) for name in demos.task.arms}
        name = max(spans, key=spans.get)
        if spans[name] > WORKSPACE_SPAN:
            note("span", f"{at(d, 0)}demo {d.label!r}: arm {name!r} spans {spans[name]:.4g} m: positions in "
                 "millimetres? they are metres")  # fmt: skip
        i = int(np.argmax(steps))
        if steps[i] > max(HOLE_FACTOR * period, max_gap):
            note("hole", f"{at(d, i + 1)}demo {d.label!r} has a hole of {steps[i]:.4g} s between samples (median "
                 f"{period:.3g} s): the fit bridges it in a straight line")  # fmt: skip
        for k, sentence in enumerate(d.notes):  # what the reader saw that the samples no longer show
            note(("reader", sentence.split(" ", 1)[0], k), f"{at(d, 0)}demo {d.label!r}: {sentence}")
    # the operator's pace is measured where the demonstrated leader moves at least tempo_speed: a task whose
    # leader never does can be fitted, but no follower of it keeps pace (a leader copied from the wrong arm?)
    rs, ds = settings.recognition, settings.database
    fastest = 0.0
    # as the model sees it: a fast recording's sensor noise, divided by its short steps, reads as motion
    for d in limit_sample_rate(demos, ds.max_sample_rate)[0]:
        state = d.state(demos.task.leaders)
        if len(state) > 1:
            moved = pose_distance(state[1:], state[:-1], ds.position_weight, ds.orientation_weight)
            fastest = max(fastest, float(np.max(moved / np.maximum(np.diff(d.t), 1e-12))))
    if fastest < rs.tempo_speed and "slow" not in found:
        first = demos[0]
        note("still", f"{at(first, 0)}the leader ({', '.join(demos.task.leaders)}) never moves faster than "
             f"{fastest:.3g} m/s in any demonstration (pose distance: 1 rad counts as {ds.orientation_weight:g} m), "
             f"below the {rs.tempo_speed:g} m/s where the operator's pace is measured: a follower of this model "
             "never keeps pace, it only creeps after the leader's phase (is the leader the right arm?)")  # fmt: skip
    return [sentence + (f" (and {n - 1} more demonstration{'s' if n > 2 else ''})" if n > 1 else "")
            for sentence, n in found.values()]  # fmt: skip


#: Fewest samples of a demonstration :func:`fit` takes whatever the settings: a duration and a sample period
#: need two. The recognition window needs more (:func:`fit_min_samples`).
FIT_MIN_SAMPLES = 2


def fit_min_samples(settings=None):
    """Fewest samples per demonstration :func:`fit` takes with these settings.

    A demonstration shorter than the recognition window (``window`` samples)
    can never be recognized while it is performed: the window spans more of it
    than it has, and a follower on such a model stays ``starting``.

    Parameters
    ----------
    settings : Settings, optional

    Returns
    -------
    int
    """
    settings = Settings() if settings is None else settings
    return max(FIT_MIN_SAMPLES, settings.recognition.window)


def fit(demos, settings=None, progress=None):
    """Learn a model from demonstrations: the leader database and the follower DMPs.

    The demonstrations are first brought to one rate, the slower of
    ``settings.database.max_sample_rate`` (125 Hz) and the slowest
    recording's (:func:`coarm.demonstrations.limit_sample_rate`); the model's
    ``sample_period`` is that of the demonstrations it was fitted to.

    Parameters
    ----------
    demos : DemonstrationSet
    settings : Settings, optional
    progress : callable, optional
        Called with one line of text as each of the two stages (the leader database, the
        follower DMPs) ends, saying what it built and in how many seconds: a fit of a
        million samples takes minutes (``coarm fit`` prints them).

    Returns
    -------
    Model

    Raises
    ------
    InputError
        A demonstration with fewer samples than :func:`fit_min_samples`
        (after resampling), one sampled faster than 10 kHz, or (which the
        resampling leaves only for a hand-made set) demonstrations sampled at
        rates more than :data:`RATE_SPREAD` times apart.
    TypeError
        ``demos`` is not a DemonstrationSet or ``settings`` not a Settings.
    """
    if not isinstance(demos, DemonstrationSet):
        raise TypeError(
            f"demos must be a coarm.DemonstrationSet, got {type(demos).__name__}"
            " (make one with coarm.DemonstrationSet(demonstrations, task))"
        )
    if settings is None:
        settings = Settings()
    elif not isinstance(settings, Settings):
        hint = ""
        for section, kind in _SECTIONS.items():
            if isinstance(settings, kind):
                hint = f" (pass Settings({section}=...))"
        if isinstance(settings, dict):
            hint = " (pass Settings.from_dict(...))"
        raise TypeError(f"settings must be a coarm.Settings, got {type(settings).__name__}{hint}")
    _check_not_too_fast(demos)  # a recording stamped in the wrong unit, before it is resampled out of sight
    recorded = demos
    demos, resampled, target = limit_sample_rate(demos, settings.database.max_sample_rate)
    if resampled and progress is not None:
        rates = sorted({float(f"{r:.3g}") for _, r in resampled})
        why = "--max-sample-rate" if target == settings.database.max_sample_rate else "the slowest recording's rate"
        progress(
            f"resampled {len(resampled)} of {len(recorded)} demonstrations from {'/'.join(f'{r:g}' for r in rates)} Hz"
            f" to {target:.3g} Hz ({why})"
        )  # fmt: skip
    need = fit_min_samples(settings)
    for d in demos:
        if d.n_samples < need:
            file, line = d.where(0)
            samples = f"{d.n_samples} sample{'' if d.n_samples == 1 else 's'}"
            if any(label == d.label for label, _ in resampled):
                samples += f" at {target:.3g} Hz ({recorded[d.label].n_samples} as recorded)"
            raise InputError(
                f"demo {d.label!r} has {samples}; fitting needs at least {need}"
                f" ({FIT_MIN_SAMPLES} to time a motion, and the recognition window of {settings.recognition.window}"
                " samples must fit inside every demonstration)",
                file=file,
                line=line,
            )
    _check_common_rate(demos)
    with one_blas_thread():
        start = time.perf_counter()
        database = database_from_demonstrations(demos, settings.database)
        if progress is not None:
            progress(
                f"leader database: {database.n_levels} levels, {len(database.level_nodes(-1))} last-level nodes "
                f"({time.perf_counter() - start:.1f} s)"
            )  # fmt: skip
        start = time.perf_counter()
        dmps = fit_follower_dmps(demos, settings.dmp)
        if progress is not None:
            progress(f"follower DMPs: {dmps.n_demos} demonstrations ({time.perf_counter() - start:.1f} s)")
    return Model(demos.task, demos.labels, demos.sample_period, database, dmps, settings)


#: Groups of a model file's arrays that hold one row each per sample or node (the database's and the
#: DMPs' apart: their agreement with each other is checked with the arrays, with a message that says more).
_SAME_ROWS = (
    (("db.sample_",), "database samples"),
    (("dmp.sample_elapsed", "dmp.sample_rate", "dmp.sample_value"), "DMP samples"),
    (("db.node_",), "database nodes"),
)


def _check_member_shapes(headers):
    """Refuse a model file whose arrays disagree in length from their ``.npy`` headers alone.

    Run by :func:`~coarm.io.read_npz` before any member is decompressed: a small
    file whose one array declares (and, compressed, holds) gigabytes of zeros is
    refused without allocating them. ``headers`` maps member names to ``(shape, dtype)``.
    """
    for prefixes, what in _SAME_ROWS:
        shapes = {k: shape for k, (shape, _) in sorted(headers.items()) if k.startswith(prefixes) and len(shape)}
        rows = [shape[0] for shape in shapes.values()]
        common = max(set(rows), key=rows.count, default=None)
        for key, shape in shapes.items():
            if shape[0] != common:
                raise ModelFileError(
                    f"array {key} has shape {shape}: {shape[0]} rows, where the other arrays of one row per "
                    f"{what[:-1]} have {common}"
                )


def load(path):
    """Read a model file (see :meth:`Model.load`)."""
    return Model.load(path)
