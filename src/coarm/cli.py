"""The ``coarm`` command line (DESIGN §5).

Every command is a thin layer over the library: parse, call, report. A
:class:`~coarm.errors.CoarmError` becomes one line on stderr and exit status 1;
``--debug`` shows the traceback instead.
"""

from __future__ import annotations

import argparse
import gc
import os
import re
import sys

from . import __version__
from .errors import CoarmError

EXIT_ERROR = 1
EXIT_USAGE = 2

# command name -> (help, add_arguments(parser), run(args) -> exit status)
COMMANDS = {}


# -- settings as options ------------------------------------------------------------------------


def _settings_sections():
    from .model import _SECTIONS

    return _SECTIONS


def _setting_flags(sections):
    """``{(section, name): flag}``; a name in several sections is prefixed by its section."""
    import dataclasses

    owners = {}
    for section, kind in _settings_sections().items():
        for f in dataclasses.fields(kind):
            owners.setdefault(f.name, []).append(section)
    flags = {}
    for section in sections:
        for f in dataclasses.fields(_settings_sections()[section]):
            name = f.name if len(owners[f.name]) == 1 else f"{section}_{f.name}"
            flags[(section, f.name)] = "--" + name.replace("_", "-")
    return flags


def _add_settings(p, sections, title, skip=()):
    """One option per setting of the given sections, with unit and default in its help (but the ``skip`` flags)."""
    import dataclasses

    group = p.add_argument_group(title)
    kinds = _settings_sections()
    for (section, name), flag in _setting_flags(sections).items():
        if flag in skip:
            continue
        f = next(x for x in dataclasses.fields(kinds[section]) if x.name == name)
        meta = f.metadata
        unit = f" [{meta['unit']}]" if meta.get("unit") else ""
        shown = ("yes" if f.default else "no") if isinstance(f.default, bool) else f.default
        text = f"{meta.get('help', '')}{unit} (default {shown})"
        dest = f"setting__{section}__{name}"
        if isinstance(f.default, bool):
            group.add_argument(flag, dest=dest, type=_boolean, metavar="yes|no", help=text)
        elif isinstance(f.default, int):
            group.add_argument(flag, dest=dest, type=int, metavar="N", help=text)
        elif isinstance(f.default, float):
            group.add_argument(flag, dest=dest, type=float, metavar="X", help=text)
        else:
            group.add_argument(flag, dest=dest, choices=meta.get("choices"), help=text)


def _boolean(text):
    value = text.strip().lower()
    if value in ("yes", "true", "on", "1"):
        return True
    if value in ("no", "false", "off", "0"):
        return False
    raise argparse.ArgumentTypeError(f"expected yes or no, got {text!r}")


def _given_settings(args):
    """``{(section, name): value}`` of the setting options the user gave."""
    given = {}
    for key, value in vars(args).items():
        if key.startswith("setting__") and value is not None:
            _, section, name = key.split("__", 2)
            given[(section, name)] = value
    return given


def _settings_from(args, base=None):
    """The settings with every option the user gave applied."""
    from .errors import SettingsError
    from .model import Settings

    changes = {f"{section}__{name}": value for (section, name), value in _given_settings(args).items()}
    base = Settings() if base is None else base
    if not changes:
        return base
    try:
        return base.replace(**changes)
    except SettingsError as e:
        # name the option the user typed, not the field behind it
        text = str(e)
        flags = _setting_flags(_settings_sections())
        for key in changes:
            section, name = key.split("__", 1)
            text = re.sub(rf"\bsetting {name}\b", f"{flags[(section, name)]}", text, count=1)
        raise SettingsError(text) from None


def _say(command, text):
    print(f"coarm {command}: {text}", file=sys.stderr, flush=True)


# -- coarm fit ------------------------------------------------------------------------------------


def _fit_args(p):
    from .io import READERS

    p.add_argument("demos", help="demonstrations: a CSV file, a rosbag2 bag or ROS 1 .bag (or a folder of bags), a "
                   "JIGSAWS task folder or trial file, or the peeling .mat file")  # fmt: skip
    p.add_argument("-o", "--output", required=True, help="model file to write (.npz)")
    p.add_argument("--format", default="auto", choices=["auto", *sorted(READERS)],
                   help="input format (default: from the path)")  # fmt: skip
    _demonstration_options(p)
    _add_settings(p, ("database", "recognition", "dmp", "follower"), "model settings")


#: What the demonstration readers take beyond the path and its format (coarm fit; coarm evaluate --demos).
_READER_OPTIONS = ("leader", "follower", "topics", "rate", "exclude_users", "stamps", "variable")


def _demonstration_options(p, prefix=""):
    """The options of reading demonstrations: arms, and each format's own (``prefix`` starts their help)."""
    p.add_argument("--leader", help=f"{prefix}leader arm(s), comma-separated (default: leader; JIGSAWS: psm_right)")
    p.add_argument("--follower",
                   help=f"{prefix}follower arm(s), comma-separated (default: follower; JIGSAWS: psm_left)")  # fmt: skip
    p.add_argument("--topics", help=f"{prefix}rosbag2: ARM=/topic,ARM.CHANNEL=/topic[:joint],... (default: by name)")
    p.add_argument("--rate", type=float, help=f"{prefix}JIGSAWS / peeling sample rate, Hz (defaults 30 / 100)")
    p.add_argument("--exclude-users", help=f"{prefix}JIGSAWS: users left out, e.g. B,C")
    stamps = f"{prefix}rosbag2: message time: header.stamp (default) or when the bag received it"
    p.add_argument("--stamps", choices=["header", "receive"], help=stamps)
    p.add_argument("--variable", help=f"{prefix}peeling .mat: the variable holding the recordings (default: the one)")


def _task_from(args, default=None):
    from .demonstrations import Task

    if args.leader is None and args.follower is None:
        return default
    for flag, value in (("--leader", args.leader), ("--follower", args.follower)):
        if value is not None and not any(v.strip() for v in value.split(",")):
            raise CoarmError(f"{flag}: no arm named (give comma-separated arm names, e.g. {flag} psm_right)")
    base = default if default is not None else Task()
    return Task(args.leader or base.leaders, args.follower or base.followers)


def _read_demos(args):
    from .io import read_demonstrations

    options = {"topics": args.topics, "rate": args.rate, "stamps": args.stamps, "variable": args.variable}
    if args.exclude_users:
        options["exclude_users"] = [u.strip() for u in args.exclude_users.split(",") if u.strip()]
    return read_demonstrations(args.demos, task=_task_from(args), format=args.format, **options)


def _fit_run(args):
    import time

    from .io import check_output
    from .model import fit, fit_warnings

    settings = _settings_from(args)
    check_output(args.output, inputs=[args.demos])

    start = time.perf_counter()
    demos = _read_demos(args)
    _say("fit", f"{len(demos)} demonstrations, {demos.n_samples} samples ({time.perf_counter() - start:.1f} s)")
    model = fit(demos, settings, progress=lambda line: _say("fit", line))
    for warning in fit_warnings(demos, settings):
        _say("fit", f"warning: {warning}")
    model.save(args.output)
    db = model.database
    _say("fit", f"wrote {args.output}: {db.n_levels} levels, {len(db.level_nodes(-1))} last-level nodes "
         f"({time.perf_counter() - start:.1f} s)")  # fmt: skip
    return 0


COMMANDS["fit"] = ("learn a model from demonstrations", _fit_args, _fit_run)


# -- coarm follow ---------------------------------------------------------------------------------


def _follow_args(p):
    p.add_argument("model", help="model file from coarm fit")
    p.add_argument("leader", help="leader stream: a CSV with t and every leader arm's pose columns, a rosbag2 bag, "
                   "or a ROS 1 .bag")  # fmt: skip
    p.add_argument("-o", "--output", required=True,
                   help="follower commands: a .csv file, or a rosbag2 bag folder for any other name")  # fmt: skip
    p.add_argument("--format", default="auto", choices=["auto", "csv", "rosbag2"],
                   help="leader stream format (rosbag2 reads ROS 1 .bag files too)")  # fmt: skip
    p.add_argument("--topics", help="rosbag2: ARM=/topic,... for the leader arms in and the follower arms out")
    p.add_argument("--stamps", choices=["header", "receive"],
                   help="rosbag2 stream: message time: header.stamp (default) or its receive time")  # fmt: skip
    _add_settings(p, ("recognition", "follower"), "run-time settings (default: the model's)")


def _check_bag_output(args, stream):
    """Before the run: what a bag output cannot hold (its stamps are strictly increasing nanoseconds from 1970)."""
    import numpy as np

    from .errors import InputError

    parent = os.path.dirname(os.path.abspath(args.output))
    if not os.path.isdir(parent):
        raise InputError(f"cannot write: folder {parent} does not exist", file=args.output)
    where = (lambda i: {"line": int(stream.lines[i]), "column": "t"}) if stream.lines is not None else (lambda i: {})
    relative = np.rint(stream.t * 1e9)
    if len(relative) and int(stream.time_origin_ns) + float(np.max(np.abs(relative))) >= 2.0**63:
        raise InputError(
            f"time {float(stream.stamps()[0])!r} s is beyond what a bag stamp holds (int64 nanoseconds, year 2262): "
            "seconds, not milliseconds? (or write a .csv output)",
            file=args.leader, **where(0),
        )  # fmt: skip
    stamps = int(stream.time_origin_ns) + relative.astype(np.int64)  # integers: exact at epochs
    if len(stamps) and stamps[0] < 0:
        raise InputError(
            f"time {float(stream.stamps()[0])!r} s is before 1970: a bag output cannot stamp it (write a .csv output)",
            file=args.leader, **where(0),
        )  # fmt: skip
    bad = np.flatnonzero(np.diff(stamps) <= 0)
    if len(bad):
        i = int(bad[0]) + 1
        raise InputError(
            "time does not increase (to the nanosecond) from the previous tick: a bag output needs strictly "
            "increasing stamps (a .csv output keeps such ticks, repeating the previous command)",
            file=args.leader, **where(i),
        )  # fmt: skip


def _follow_run(args):
    import contextlib
    import time

    import numpy as np

    from .compiled import without_blas_probe
    from .follower import FOLLOWER_STATUS
    from .io import check_output, write_follower_output_csv
    from .io.readahead import ReadAhead
    from .model import load

    model = load(args.model)
    settings = _settings_from(args, model.settings)
    check_output(args.output, inputs=[args.model, args.leader], folder=not str(args.output).lower().endswith(".csv"))
    if args.topics:
        from .io.rosbag2 import check_topic_keys

        check_topic_keys(args.topics, model.task.arms, model.scalar_channels)
    own = getattr(args, "own_process", False)
    options = {"format": args.format, "topics": args.topics, "stamps": args.stamps}
    # in its own process the command reads a CSV stream in a child while it builds the follower (io.readahead:
    # the read's 0.06 s under the build's 0.2 s), and skips numba's BLAS probe (its kernels use none: a tenth
    # of the time of a short stream)
    with ReadAhead(args.leader, model.task.leaders, fork=own, **options) as ahead:

        def read():
            stream = ahead.result()
            if not str(args.output).lower().endswith(".csv"):
                _check_bag_output(args, stream)
            return stream

        stream = None if ahead.forked else read()
        try:
            with without_blas_probe() if own else contextlib.nullcontext():
                follower = model.follower(settings=settings.follower, recognition=settings.recognition)
        except CoarmError:
            if stream is None:
                read()  # a bad stream is said first, as where it is read before the follower is built
            raise
        if stream is None:
            stream = read()
    _start_collecting(args)
    k = len(stream.t)
    start = time.perf_counter()

    def progress(done, total):
        if time.perf_counter() - start > 2.0 and done % 50000 == 0:
            _say("follow", f"{done}/{total} ticks")

    run = follower.run(stream.t, stream.states, progress=progress)
    elapsed = time.perf_counter() - start
    columns, numbers, labels = model.output_table(run)  # each arm's pose, then that arm's scalars
    if str(args.output).lower().endswith(".csv"):
        numbers[:, 0] = stream.stamps(run.t)  # the input's own stamps (a bag's, epoch seconds), not t from 0
        write_follower_output_csv(args.output, columns, numbers, labels)
    else:
        from .io.rosbag2 import topic_map, write_follower_output_bag

        write_follower_output_bag(args.output, columns, numbers, labels,
                                  topics=topic_map(args.topics) if args.topics else None,
                                  time_origin_ns=stream.time_origin_ns)  # fmt: skip
    span = float(stream.t[-1] - stream.t[0]) if k > 1 else 0.0
    held = {FOLLOWER_STATUS[i]: int(np.sum(run.status == i)) for i in range(len(FOLLOWER_STATUS))}
    missing = int(np.sum(~np.isfinite(stream.states).all(axis=1)))
    # a stream whose last stamp is not after its first covers no time: a real-time factor would be 0 or negative
    pace = f"{span / elapsed if elapsed > 0 else float('inf'):.3g}x real time" if span > 0 else "stamps cover no time"
    notes = [f"{k} ticks in {elapsed:.2f} s ({pace})"]
    if run.backward_ticks:
        notes.append(f"{run.backward_ticks} ticks ignored: time did not increase")
    if run.gap_ticks:
        notes.append(_gap_note(run.gap_ticks, k, stream.t, follower.recognizer.settings.max_gap))
    if run.guarded_ticks:
        fs = settings.follower
        notes.append(
            f"{run.guarded_ticks} commands limited to --max-linear-velocity {fs.max_linear_velocity:g} m/s, "
            f"--max-angular-velocity {fs.max_angular_velocity:g} rad/s or --max-scalar-rate-factor "
            f"{fs.max_scalar_rate_factor:g} (the demonstrated follower moves faster?)"
        )
    if missing:
        notes.append(f"{missing} missing leader samples")
    from . import compiled

    if follower.recognizer.backend == "numpy" and not compiled.HAVE_NUMBA:
        notes.append("numba is not installed: the NumPy kernels ran, too slow for a control loop "
                     "(pip install 'coarm[fast]')")  # fmt: skip
    holding = {name: n for name, n in held.items() if name.startswith("holding") and n}
    if holding:
        notes.append("held " + ", ".join(f"{n} ticks {name[8:]}" for name, n in holding.items()))
    known = int(np.sum(run.status == FOLLOWER_STATUS.index("following")))
    if k and held.get("holding-unknown", 0) >= 0.9 * k and known == 0:
        # the common mistakes of one's own recordings: every tick far from every demonstration
        reach = follower.recognizer.settings.unknown_distance
        notes.append(
            f"the leader was never within --unknown-distance {reach:g} m of a demonstrated pose: "
            "positions in millimetres, another frame, or quaternions scalar last (coarm reads w x y z)?"
        )
    _say("follow", f"wrote {args.output}: " + "; ".join(notes))
    return 0


def _gap_note(gap_ticks, k, t, max_gap):
    """What ``coarm follow`` says of ticks that came after more than ``max_gap`` seconds without a tick."""
    import numpy as np

    steps = np.diff(np.asarray(t, dtype=float))
    steps = steps[steps > 0.0]
    median = float(np.median(steps)) if len(steps) else 0.0
    if median > max_gap:
        return (
            f"the stream cannot be followed: its median tick interval is {median:.3g} s, longer than the "
            f"{max_gap:g} s the recognizer bridges (max_gap), so {gap_ticks} of {k} ticks restarted the follower "
            f"from rest (a stream needs ticks at least every {max_gap:g} s, time stamps in seconds)"
        )
    return f"{gap_ticks} ticks came after a gap longer than {max_gap:g} s: the follower restarted from rest there"


COMMANDS["follow"] = ("run the follower controller on a leader stream, tick by tick", _follow_args, _follow_run)


# -- coarm inspect --------------------------------------------------------------------------------


def _inspect_args(p):
    p.add_argument("model", help="model file from coarm fit")


def _inspect_run(args):
    from .model import load

    print(load(args.model).describe())
    return 0


COMMANDS["inspect"] = ("describe a model file: task, demonstrations, tree levels, settings", _inspect_args,
                       _inspect_run)  # fmt: skip


# -- coarm evaluate -------------------------------------------------------------------------------


def _evaluate_args(p):
    p.add_argument("--json", metavar="PATH", help="also write every number as JSON")
    p.add_argument("--plots", metavar="DIR", help="also write comparison figures to this folder")
    p.add_argument("--quick", action="store_true", help="three executions, no HMM baseline (seconds, for CI)")
    p.add_argument("--seed", type=int, default=0, help="seed of the built-in demonstrations and operators (default 0)")
    p.add_argument(
        "--jigsaws",
        metavar="DIR",
        help="also evaluate on a JIGSAWS task folder: leave-one-user-out (leave-one-trial-out where it holds one user)",
    )
    p.add_argument("--peeling", metavar="FILE", help="also evaluate on the peeling recordings (.mat)")
    p.add_argument(
        "--demos",
        metavar="DEMOS",
        help="evaluate on your own demonstrations instead of the built-in suite (anything coarm fit reads): "
        "leave-one-demonstration-out, each model fitted with coarm fit's settings and the options below",
    )
    p.add_argument(
        "--replay",
        action="store_true",
        help="--demos: instead of leaving one out, fit on all and replay them as the built-in suite's simulated "
        "operators (slow with pauses, fast, wandering, noisy, an intent change; --seed seeds them) at 500 Hz, "
        "against each replayed recording's follower at the operator's true phase",
    )
    p.add_argument(
        "--offsets",
        metavar="MM",
        help="instead of the suite, replay every demonstration (the built-in ones, or --demos) at 1x with the "
        "leader shifted by each of these offsets along +-x, +-y and +-z (millimetres, comma-separated, e.g. "
        "2,5,10,15): how large a calibration error the follower survives",
    )
    p.add_argument(
        "--new-trials",
        metavar="N",
        type=int,
        help="instead of the suite, follow the built-in task demonstrated anew N times per ring (seeds --seed+1 "
        "..; other grasp and handover points, wander and timing: a new operator, never seen in training), "
        "against each trial's own follower, with the baselines",
    )
    from .io import READERS

    p.add_argument("--format", default="auto", choices=["auto", *sorted(READERS)],
                   help="--demos: input format, as for coarm fit (default: from the path)")  # fmt: skip
    _demonstration_options(p, prefix="--demos: ")
    # --seed is the built-in suite's here: the k-means++ seed of the database keeps its default
    _add_settings(p, ("database", "recognition", "dmp", "follower"), "--demos: model settings, as for coarm fit",
                  skip=("--seed",))  # fmt: skip


def _write_json(path, document):
    import json

    from .io import atomic_open

    with atomic_open(path, "w") as f:
        json.dump(document, f, indent=2, sort_keys=True, default=float)
        f.write("\n")


def _evaluate_run(args):
    from . import evaluation
    from .io import check_output

    # Check the outputs and read the real recordings first: bad input should fail in a second,
    # not after the built-in suite.
    if args.json:
        check_output(args.json, inputs=[p for p in (args.jigsaws, args.peeling, args.demos) if p])
    if args.plots:
        check_output(args.plots, folder=True)
    offsets = _parse_offsets(args.offsets) if args.offsets is not None else None
    if offsets is not None:
        other = _first_given(args, "replay", "jigsaws", "peeling", "plots", "quick", "new_trials")
        if other:
            raise CoarmError(f"--offsets replays the demonstrations shifted: not with {other}")
    if args.new_trials is not None:
        other = _first_given(args, "demos", "replay", "jigsaws", "peeling", "plots", "quick")
        if other:
            raise CoarmError(f"--new-trials follows new trials of the built-in task: not with {other}")
        if not 1 <= args.new_trials <= evaluation.MAX_NEW_TRIALS:
            raise CoarmError(f"--new-trials: {args.new_trials} is not a number of trials from 1 to "
                             f"{evaluation.MAX_NEW_TRIALS}")  # fmt: skip
    if not args.demos:
        if args.replay:
            raise CoarmError("--replay replays your demonstrations: give --demos DEMOS")
        given = [name for name in _READER_OPTIONS if getattr(args, name) is not None]
        if given or args.format != "auto":
            flag = "--" + (given[0].replace("_", "-") if given else "format")
            raise CoarmError(f"{flag} is for what --demos reads: give --demos DEMOS")
        if offsets is not None:  # the built-in demonstrations, fitted with coarm fit's settings and the options
            from .scenarios import peg_transfer

            settings = _settings_from(args)
            return _evaluate_offsets(args, peg_transfer(seed=args.seed), settings, offsets, "built-in peg transfer")
        if args.new_trials is not None:
            return _evaluate_new_trials(args, _settings_from(args))
        given = _given_settings(args)
        if given:
            flag = _setting_flags(_settings_sections())[next(iter(given))]
            raise CoarmError(
                f"{flag} is for the models --demos fits: the built-in suite and the real recordings are "
                "evaluated on their own settings (give --demos DEMOS)"
            )
    else:
        other = _first_given(args, "jigsaws", "peeling", "plots", "quick")
        if other:
            raise CoarmError(f"--demos evaluates your demonstrations instead of the built-in suite: not with {other}")
        return _evaluate_own(args, offsets)
    real = {}
    if args.jigsaws:
        real["jigsaws"] = evaluation.read_jigsaws_task(args.jigsaws)
    if args.peeling:
        real["peeling"] = evaluation.read_peeling_sequences(args.peeling)
    report, extra = evaluation.evaluate_builtin(
        seed=args.seed, quick=args.quick, progress=lambda text: _say("evaluate", text)
    )
    print("## Follower on the built-in peg transfer (500 Hz operators, against the in-sync ground truth)\n")
    print(evaluation.suite_table(report["suite"]))
    print("\n## Recognition: coarm and the baselines\n")
    print(evaluation.baselines_table(report["baselines"]))
    for option, name, title in (
        (args.jigsaws, "jigsaws", "JIGSAWS (right tool leads, left tool follows)"),
        (args.peeling, "peeling", "Peeling (active arm leads, passive arm follows)"),
    ):
        if option:
            evaluate = getattr(evaluation, f"evaluate_{name}")
            result = evaluate(option, demos=real[name], progress=lambda text: _say("evaluate", text))
            report[name] = result
            print(f"\n## {title}: {result['protocol'].split(';')[0]}\n")
            print("```")
            print(evaluation.format_held_out(result["summary"]))
            print("```")
    if args.plots:
        import os

        from . import plots
        from .io import output_folder

        output_folder(args.plots)
        plots.plot_metrics(report["suite"], os.path.join(args.plots, "metrics.png"))
        _say("evaluate", f"figures in {args.plots}")
    if args.json:
        _write_json(args.json, report)
        _say("evaluate", f"wrote {args.json}")
    return 0


def _first_given(args, *names):
    """The first of these options the user gave, as its flag (``--quick``), or None."""
    return next((f"--{name.replace('_', '-')}" for name in names if getattr(args, name)), None)


def _parse_offsets(text):
    """``--offsets 2,5,10``: a tuple of millimetres, or one line saying what is wrong."""
    from . import evaluation

    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        raise CoarmError(f"--offsets: {text!r} is not a comma-separated list of millimetres (e.g. 2,5,10,15)") from None
    try:
        return evaluation._check_offsets(values)
    except CoarmError as e:
        raise CoarmError(f"--{e}") from None


def _evaluate_offsets(args, demos, settings, offsets, source):
    """``coarm evaluate --offsets``: every demonstration replayed with the leader shifted."""
    from . import evaluation

    _say("evaluate", f"{len(demos)} demonstrations, {demos.n_samples} samples: replayed with the leader shifted by "
                     f"{', '.join(f'{v:g}' for v in offsets)} mm along +-x, +-y, +-z")  # fmt: skip
    result = evaluation.evaluate_offsets(
        demos, offsets, settings, seed=args.seed, progress=lambda text: _say("evaluate", text), source=source
    )
    print(f"## {source}: every demonstration at 1x (500 Hz), the leader shifted by a constant offset\n")
    print(evaluation.offsets_table(result["summary"]))
    if args.json:
        _write_json(args.json, {"offsets": result})
        _say("evaluate", f"wrote {args.json}")
    return 0


def _evaluate_new_trials(args, settings):
    """``coarm evaluate --new-trials N``: the built-in task demonstrated anew, followed by the built-in model."""
    from . import evaluation

    n = args.new_trials
    _say("evaluate", f"fitting on the built-in peg transfer (seed {args.seed}); {n} new trial{'s' if n > 1 else ''} "
                     "of each ring to follow at 500 Hz")  # fmt: skip
    result = evaluation.evaluate_new_trials(args.seed, n, settings, progress=lambda text: _say("evaluate", text))
    return _print_held_out(args, f"Built-in peg transfer, new trials: {result['protocol'].split(';')[1].strip()}",
                           result, "new_trials")  # fmt: skip


def _print_held_out(args, title, result, key):
    """A held-out evaluation's table under a title, and ``{key: result}`` to ``--json``."""
    from . import evaluation

    print(f"## {title}\n")
    print("```")
    print(evaluation.format_held_out(result["summary"]))
    print("```")
    if args.json:
        _write_json(args.json, {key: result})
        _say("evaluate", f"wrote {args.json}")
    return 0


def _evaluate_own(args, offsets=None):
    """``coarm evaluate --demos``: leave-one-demonstration-out on the user's recordings."""
    from . import evaluation

    settings = _settings_from(args)  # refused before the recordings are read
    demos = _read_demos(args)
    if offsets is not None:
        return _evaluate_offsets(args, demos, settings, offsets, args.demos)
    if args.replay:
        return _evaluate_replays(args, demos, settings)
    if len(demos) < 2:
        raise CoarmError(f"{args.demos}: a held-out evaluation needs at least two demonstrations, found {len(demos)}")
    _say("evaluate", f"{len(demos)} demonstrations, {demos.n_samples} samples: each held out in turn")
    result = evaluation.evaluate_demonstrations(
        demos, settings, progress=lambda text: _say("evaluate", text), source=args.demos
    )
    return _print_held_out(args, f"Your demonstrations ({args.demos}): {result['protocol'].split(';')[0]}", result,
                           "demos")  # fmt: skip


def _evaluate_replays(args, demos, settings):
    """``coarm evaluate --demos --replay``: the simulated operators on the user's recordings, in-sample."""
    from . import evaluation

    _say("evaluate", f"{len(demos)} demonstrations, {demos.n_samples} samples: replayed by simulated operators")
    result = evaluation.evaluate_replays(
        demos, settings, seed=args.seed, progress=lambda text: _say("evaluate", text), source=args.demos
    )
    print(f"## Your demonstrations ({args.demos}) replayed by simulated operators at 500 Hz, in-sample\n")
    print(", ".join(f"{name}: {e['demo']} ({e['duration_s']:.0f} s)" for name, e in result["executions"].items()))
    print()
    print(evaluation.suite_table(result["suite"]))
    if args.json:
        _write_json(args.json, {"replay": result})
        _say("evaluate", f"wrote {args.json}")
    return 0


COMMANDS["evaluate"] = (
    "scenario metrics of the follower, its ablations and the recognition baselines (tables; JSON with --json)",
    _evaluate_args,
    _evaluate_run,
)


# -- coarm demo -----------------------------------------------------------------------------------


def _demo_args(p):
    p.add_argument(
        "-o", "--output", default="coarm-demo", help="folder for figures, metrics and report (default coarm-demo)"
    )
    p.add_argument("--seed", type=int, default=0, help="seed of the demonstrations and operators (default 0)")


def _demo_run(args):
    from .demo import run_demo
    from .io import check_output

    check_output(args.output, folder=True)
    run_demo(args.output, seed=args.seed, progress=lambda text: _say("demo", text))
    return 0


COMMANDS["demo"] = (
    "the whole story on built-in data: peg-transfer demonstrations, fit, simulated operators, figures, report",
    _demo_args,
    _demo_run,
)


# -- coarm bench ----------------------------------------------------------------------------------


def _scales(text):
    try:
        scales = tuple(int(part) for part in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected scales like 1,10, got {text!r}") from None
    if not scales or min(scales) < 1:
        raise argparse.ArgumentTypeError(f"scales must be whole numbers >= 1, got {text!r}")
    return scales


def _bench_args(p):
    p.add_argument("--json", metavar="PATH", help="also write the results as JSON (written atomically)")
    p.add_argument("--quick", action="store_true", help="seconds instead of minutes (for tests and CI)")
    p.add_argument(
        "--soak",
        action="store_true",
        help="instead of the benchmarks, the soak run: a million ticks through one follower (minutes)",
    )
    p.add_argument("--soak-ticks", type=int, default=1_000_000, metavar="N", help="ticks of the soak run")
    p.add_argument("--plots", metavar="DIR", help="write latency histograms (PNG) into this folder")
    p.add_argument(
        "--scale",
        type=_scales,
        default=(1, 10),
        metavar="1,10",
        help="database and search benchmarks at these multiples of the paper's size (default 1,10)",
    )


def _bench_run(args):
    import json

    from . import bench
    from .io import atomic_open, check_output

    if args.soak and args.soak_ticks < 10:
        raise CoarmError(f"--soak-ticks must be at least 10, got {args.soak_ticks}")
    if args.json:
        check_output(args.json)
    if args.plots:
        check_output(args.plots, folder=True)
    samples, soak_samples = {}, {}
    say = lambda text: _say("bench", text)  # noqa: E731
    if args.soak:
        results = bench.run_soak(args.soak_ticks, quick=args.quick, progress=say, samples=soak_samples)
    else:
        results = bench.run_benchmarks(scales=args.scale, quick=args.quick, progress=say, samples=samples)
    print(bench.format_summary(results), flush=True)
    if args.json:
        with atomic_open(args.json, "w") as f:
            json.dump(results, f, indent=1, allow_nan=False)
            f.write("\n")
        _say("bench", f"wrote {args.json}")
    if args.plots:
        for path in bench.plot_latencies(args.plots, samples, soak_samples or None):
            _say("bench", f"wrote {path}")
    return 0


COMMANDS["bench"] = ("latency, build-time, real-time and soak benchmarks on the built-in peg transfer",
                     _bench_args, _bench_run)  # fmt: skip


#: Built-in tasks (coarm.scenarios.SCENARIOS; named here so that building the parser imports nothing heavy).
SCENARIO_NAMES = ("endoscope", "peg-transfer")


def _scenario_args(p):
    p.add_argument("name", choices=SCENARIO_NAMES, help="built-in task")
    p.add_argument("-o", "--output", required=True, help="folder to write (created if missing)")
    p.add_argument("--seed", type=int, default=0, help="seed of the demonstrations and executions (default 0)")
    p.add_argument("--rate", type=float, default=125.0, help="demonstration sample rate, Hz (default 125)")
    p.add_argument("--control-rate", type=float, default=500.0, help="execution tick rate, Hz (default 500)")


def _scenario_run(args):
    from .scenarios import write_scenario

    def say(line):
        print(f"coarm scenario: {line}", file=sys.stderr, flush=True)

    write_scenario(args.output, args.name, seed=args.seed, rate=args.rate, control_rate=args.control_rate, progress=say)
    return 0


COMMANDS["scenario"] = (
    "write a built-in task's demonstrations and simulated operator executions (leader stream + ground truth) as CSV",
    _scenario_args,
    _scenario_run,
)


def build_parser():
    """The argument parser with every registered subcommand."""
    parser = argparse.ArgumentParser(
        prog="coarm",
        description="Semi-autonomous cooperative robot tasks learned from demonstration.",
    )
    parser.add_argument("--version", action="version", version=f"coarm {__version__}")
    parser.add_argument("--debug", action="store_true", help="show a traceback on errors")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    parser.commands = {}
    for name, (help_text, add_arguments, _) in COMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        add_arguments(p)
        parser.commands[name] = p
    return parser


def _unknown_options(parser, command, extra):
    """Options the command does not take: its own usage line and why (argparse's names the top level)."""
    sub = parser.commands[command]
    flags = {flag for flag in (x.split("=", 1)[0] for x in extra) if flag.startswith("--")}
    fixed = sorted(flags & set(_setting_flags(("database", "dmp")).values()))
    if fixed and command != "fit":
        sub.error(f"{', '.join(fixed)}: fixed when the model is fitted (give it to coarm fit)")
    sub.error(f"unrecognized arguments: {' '.join(extra)}")


def main(argv=None, own_process=False):
    """Run the command line; returns the exit status.

    Parameters
    ----------
    argv : list of str, optional
        Default: ``sys.argv[1:]``.
    own_process : bool
        True when this process is the ``coarm`` command itself (:func:`console`),
        not a program calling :func:`main`: only then may a command change
        process-wide state for speed (see :func:`coarm.compiled.without_blas_probe`).
    """
    parser = build_parser()
    args, extra = parser.parse_known_args(argv)
    if extra:
        if args.command is None:
            parser.error(f"unrecognized arguments: {' '.join(extra)}")
        _unknown_options(parser, args.command, extra)
    args.own_process = bool(own_process)
    if args.command is None:
        parser.print_help()
        return EXIT_USAGE
    run = COMMANDS[args.command][2]
    if args.command != "follow":  # follow starts collecting once its follower is built
        _start_collecting(args)
    try:
        status = int(run(args) or 0)
        sys.stdout.flush()  # a reader that went away shows here, not in Python's flush at exit
        return status
    except BrokenPipeError:
        # `coarm inspect MODEL | head`: the reader stopped reading; nothing to report. Point stdout
        # at devnull so that the flush at exit does not fail again (the recipe of Python's docs).
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return EXIT_ERROR
    except CoarmError as e:
        if args.debug:
            raise
        print(f"coarm {args.command}: error: {e}", file=sys.stderr)
        return EXIT_ERROR
    except MemoryError:
        if args.debug:
            raise
        print(f"coarm {args.command}: error: out of memory{_MEMORY_HINTS.get(args.command, '')}", file=sys.stderr)
        return EXIT_ERROR
    except KeyboardInterrupt:
        print(f"coarm {args.command}: interrupted", file=sys.stderr)
        return 130


#: What a command needs memory for, said when it runs out (measured on this release's machine).
_MEMORY_HINTS = {
    "fit": (
        ": reading and fitting demonstrations takes about 3 KB per sample at its peak (1.3 GiB for 441 601 samples"
        " of one leader and one follower, twice that with two of each); fit fewer or shorter demonstrations, or"
        " record them at a lower rate"
    ),
}


def console():
    """:func:`main` in a process of its own (the ``coarm`` command): returns the exit status.

    Python's cyclic garbage collector is off while the command starts up
    (:func:`_start_collecting` turns it back on): importing numba and loading
    its registries make some 140 000 objects that live as long as the process,
    and the collector's full passes over them, as they accumulate, took about
    0.07 s of a ``coarm follow`` start-up of 0.7 s on this machine, for no
    garbage. They are frozen (:func:`gc.freeze`) once started, so that later
    collections skip them. On return the collector is as it was.
    """
    global _COLLECTOR
    _COLLECTOR = "paused" if gc.isenabled() else None  # a collector the caller turned off stays off
    gc.disable()
    try:
        return main(own_process=True)
    finally:
        if _COLLECTOR == "frozen":
            gc.unfreeze()
        if _COLLECTOR is not None:
            gc.enable()
        _COLLECTOR = None


#: What :func:`console` did to the collector: ``"paused"`` during the start-up, ``"frozen"`` after it.
_COLLECTOR = None


def _start_collecting(args):
    """In the command's own process (:func:`console`), the end of its start-up: freeze what lives, collect again.

    Called before the work that makes garbage: at once for most commands,
    after the follower is built for ``coarm follow``. Elsewhere (a program
    calling :func:`main`) the collector is left alone.
    """
    global _COLLECTOR
    if getattr(args, "own_process", False) and _COLLECTOR == "paused":
        _COLLECTOR = "frozen"
        gc.freeze()
        gc.enable()


def _settle_process(argv):
    """Process-wide settings for a command in a process of its own, made before NumPy is imported.

    ``coarm follow`` runs no BLAS, but NumPy's OpenBLAS starts a thread per core
    when it loads, and they spin: 0.03 s of the 0.6 s start-up and 0.1 s of CPU
    on this 2-core machine. So the command's process asks for one BLAS thread,
    unless the environment already says how many; with one thread the process
    may also fork the child that reads its stream (:mod:`coarm.io.readahead`).
    Nothing is changed once NumPy is in (the setting would not apply), nor for
    the other commands, whose fits may use BLAS.
    """
    command = next((a for a in argv if not a.startswith("-")), None)
    if command == "follow" and "numpy" not in sys.modules:
        os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")


def run_console():
    """The ``coarm`` console script and ``python -m coarm``: :func:`console`, then the process ends at once.

    Python's finalization would tear down numba's loaded kernels and LLVM's
    objects one by one: 0.2-0.35 s after a ``coarm follow`` on this machine, a
    fifth of the whole process on a 22 s stream, for memory the operating
    system reclaims in one go. By the time :func:`main` returns, every file a
    command writes is closed (outputs are written atomically, within the
    command); stdout and stderr are flushed here. An exception :func:`main`
    lets through (``--debug``) ends the process the usual way, with its
    traceback.
    """
    _settle_process(sys.argv[1:])
    try:
        status = console()
    except KeyboardInterrupt:
        # Ctrl-C before main() has a command to say it of: while Python imports what the options need
        print("coarm: interrupted", file=sys.stderr)
        status = 130
    try:
        sys.stdout.flush()
        sys.stderr.flush()
    except (BrokenPipeError, OSError, ValueError):  # a reader gone, or a stream closed under us
        status = status or EXIT_ERROR
    os._exit(status)
