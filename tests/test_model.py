"""Model files: round trip, reproducibility, and a loader that refuses every damaged or crafted file.

``coarm.model.load`` reads an ``.npz`` without unpickling anything and checks
everything the controller will index with: a crafted file must be refused
with one clear :class:`~coarm.errors.ModelFileError` line, never crash the
loader or, later, the controller. The archive layer itself (truncated files,
random bytes, zip damage) is covered by ``test_bad_input.py`` and
``test_fuzz.py``; here the members are valid ``.npy`` arrays whose *content*
is wrong.
"""

import functools
import json
import os
import subprocess
import sys
import tempfile
import warnings
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from coarm import model as coarm_model
from coarm.demonstrations import Demonstration, DemonstrationSet
from coarm.errors import InputError, ModelFileError
from coarm.io import read_npz, write_npz
from coarm.model import FORMAT_VERSION, Model, Settings, fit, load
from coarm.scenarios import peg_transfer
from test_bad_input import _Payload, synthetic_set

pytestmark = pytest.mark.filterwarnings("error::RuntimeWarning")


@pytest.fixture(scope="module")
def peg():
    demos = peg_transfer()
    return demos, fit(demos)


@pytest.fixture(scope="module")
def small():
    """A small model (three short synthetic demonstrations): cheap to load, to break and to run."""
    return fit(synthetic_set((40, 44, 42)))


@pytest.fixture(scope="module")
def small_file(small, tmp_path_factory):
    path = tmp_path_factory.mktemp("small") / "small.npz"
    small.save(path)
    return path


def _stream(model, k=300):
    """A short leader stream along the model's own demonstrated leader samples."""
    db = model.database
    rows = np.flatnonzero(db.sample_demo[np.argsort(db.sample_original)] == 0)
    states = db.sample_state[np.argsort(db.sample_original)][rows]
    i = np.minimum((np.arange(k) * 0.002 / model.sample_period).astype(int), len(states) - 1)
    return 0.002 * np.arange(k), states[i]


def _same_run(a, b):
    for name in ("poses", "scalars", "velocity", "demo", "phase", "leader_phase", "nu", "status"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name


# --------------------------------------------------------------------------------------
# round trip and reproducibility


def test_round_trip_gives_identical_arrays_and_follower(peg, tmp_path):
    demos, model = peg
    path = tmp_path / "peg.npz"
    model.save(path)
    back = load(path)
    assert isinstance(back, Model) and coarm_model.load is load
    a, b = model.to_arrays(), back.to_arrays()
    assert sorted(a) == sorted(b)
    for key in a:
        assert a[key].dtype == b[key].dtype and a[key].shape == b[key].shape, key
        assert np.array_equal(a[key], b[key]), key
    assert back.settings == model.settings and back.labels == model.labels and back.task == model.task
    assert back.scalar_channels == model.scalar_channels and back.sample_period == model.sample_period
    assert np.array_equal(back.durations, model.durations)
    # what is stored is exactly what was written
    stored = read_npz(path)
    for key in a:
        assert np.array_equal(stored[key], a[key]), key
    t, states = _stream(model, 1500)
    _same_run(model.follower().run(t, states), back.follower().run(t, states))
    assert back.describe() == model.describe()


def test_two_fits_give_byte_identical_files(peg, tmp_path):
    demos, model = peg
    model.save(tmp_path / "a.npz")
    fit(peg_transfer()).save(tmp_path / "b.npz")
    assert (tmp_path / "a.npz").read_bytes() == (tmp_path / "b.npz").read_bytes()
    # and saving again over a file gives the same bytes
    load(tmp_path / "a.npz").save(tmp_path / "a.npz")
    assert (tmp_path / "a.npz").read_bytes() == (tmp_path / "b.npz").read_bytes()


def test_settings_are_stored(small, tmp_path):
    changed = Settings().replace(spread_threshold=0.002, feedforward=False, window=4)
    model = fit(synthetic_set((40, 44, 42)), changed)
    model.save(tmp_path / "m.npz")
    back = load(tmp_path / "m.npz")
    assert back.settings == changed
    assert back.settings.database.spread_threshold == 0.002 and back.settings.follower.feedforward is False
    assert back.follower().settings.feedforward is False and back.follower().recognizer.settings.window == 4
    assert "spread_threshold=0.002" in back.describe() and "feedforward=False" in back.describe()


def test_the_scalar_rate_limit_is_stored_and_an_older_file_without_it_has_the_default(small, tmp_path, arrays):
    model = fit(synthetic_set((40, 44, 42)), Settings().replace(max_scalar_rate_factor=1.25))
    model.save(tmp_path / "m.npz")
    assert load(tmp_path / "m.npz").settings.follower.max_scalar_rate_factor == 1.25
    # a file written before the setting existed: its follower settings lack it
    values = json.loads(str(arrays["model.settings"]))
    del values["follower"]["max_scalar_rate_factor"]
    old = _write(tmp_path / "old.npz", _changed(arrays, model__settings=np.array(json.dumps(values))))
    back = load(old)
    assert back.settings.follower.max_scalar_rate_factor == 2.0 and back.settings == small.settings


def test_an_older_file_without_the_sample_rate_limit_says_the_rate_it_was_fitted_at(tmp_path):
    # before fit resampled recordings faster than 125 Hz, a 1 kHz recording was fitted as it was: the
    # file's settings, read back, must not claim the 125 Hz limit its database was never held to
    demos = synthetic_set((40, 44))
    fast = DemonstrationSet([Demonstration(d.label, d.t[0] + 0.1 * (d.t - d.t[0]), d.arms) for d in demos], demos.task)
    for rate, want in ((1000.0, 1000.0), (125.0, 125.0)):
        model = fit(fast, Settings().replace(max_sample_rate=rate))
        model.save(tmp_path / "m.npz")
        arrays = read_npz(tmp_path / "m.npz")
        values = json.loads(str(arrays["model.settings"]))
        del values["database"]["max_sample_rate"]
        old = _write(tmp_path / "old.npz", _changed(arrays, model__settings=np.array(json.dumps(values))))
        assert load(old).settings.database.max_sample_rate == pytest.approx(want)


# --------------------------------------------------------------------------------------
# refused files: one clear line each


def _write(path, arrays):
    write_npz(path, arrays)
    return path


def expect_refused(path, *words):
    with pytest.raises(ModelFileError) as info:
        load(path)
    text = str(info.value)
    assert text.startswith(f"{path}: ") and "\n" not in text and "Traceback" not in text
    for w in words:
        assert w.lower() in text.lower(), f"{w!r} not in {text!r}"
    return text


@pytest.fixture
def arrays(small_file):
    return read_npz(small_file)


def _changed(arrays, **changes):
    out = dict(arrays)
    for key, value in changes.items():
        key = key.replace("__", ".")
        if value is None:
            del out[key]
        else:
            out[key] = value
    return out


def test_wrong_format(arrays, tmp_path):
    path = _write(tmp_path / "m.npz", _changed(arrays, model__format=np.array("numpy-stuff")))
    expect_refused(path, "not a coarm model", "numpy-stuff")


def test_not_a_model_at_all(tmp_path):
    path = _write(tmp_path / "m.npz", {"weights": np.zeros(3)})
    expect_refused(path, "not a coarm model", "model.format")


def test_newer_format_version(arrays, tmp_path):
    path = _write(tmp_path / "m.npz", _changed(arrays, model__format_version=np.array(FORMAT_VERSION + 1)))
    expect_refused(path, f"version {FORMAT_VERSION + 1}", f"reads version {FORMAT_VERSION}")


@pytest.mark.parametrize(
    "value", [np.array(1.0), np.array([1, 1]), np.array("1"), None], ids=["float", "pair", "text", "missing"]
)
def test_format_version_not_an_integer(arrays, tmp_path, value):
    path = _write(tmp_path / "m.npz", _changed(arrays, model__format_version=value))
    expect_refused(path, "format version")


@pytest.mark.parametrize(
    "member",
    ["model.header", "model.settings", "db.format_version", "db.node_mean", "db.sample_state", "db.transition_indptr",
     "dmp.weights", "dmp.duration", "dmp.sample_offset", "dmp.arms"],
)  # fmt: skip
def test_missing_member(arrays, tmp_path, member):
    out = dict(arrays)
    del out[member]
    path = _write(tmp_path / "m.npz", out)
    expect_refused(path, member.split(".", 1)[1])


@pytest.mark.parametrize(
    ("member", "make", "words"),
    [
        ("db.node_mean", lambda a: a[:-1], ["node_mean", "shape"]),
        ("db.node_mean", lambda a: a[:, :6], ["node_mean"]),
        ("db.sample_demo", lambda a: a[:-1], ["sample_demo", "shape"]),
        ("db.sample_state", lambda a: a.ravel(), ["sample_state", "shape"]),
        ("db.transition_counts", lambda a: a[:-1], ["transition_counts"]),
        ("db.node_leaf", lambda a: a.astype(np.int64), ["node_leaf", "booleans"]),
        ("db.node_start", lambda a: a.astype(np.float64), ["node_start", "integers"]),
        ("db.sample_state", lambda a: a.astype(np.int64), ["sample_state", "floating"]),
    ],
    ids=["node-mean-rows", "node-mean-columns", "sample-demo", "state-flat", "counts", "leaf-int", "start-float",
         "state-int"],
)  # fmt: skip
def test_database_array_with_inconsistent_shape_or_kind(arrays, tmp_path, member, make, words):
    path = _write(tmp_path / "m.npz", _changed(arrays, **{member.replace(".", "__"): make(arrays[member])}))
    expect_refused(path, *words)


def _set(a, index, value):
    a = a.copy()
    a[index] = value
    return a


@pytest.mark.parametrize(
    ("member", "make"),
    [
        ("db.node_first_child", lambda a: _set(a, 0, len(a) + 5)),
        ("db.node_first_child", lambda a: _set(a, 0, -7)),
        ("db.node_parent", lambda a: _set(a, len(a) - 1, len(a) + 1)),
        ("db.node_stop", lambda a: _set(a, len(a) - 1, a[-1] + 1)),
        ("db.node_start", lambda a: _set(a, 3, -1)),
        ("db.sample_original", lambda a: _set(a, 0, len(a))),
        ("db.sample_demo", lambda a: _set(a, 0, 99)),
        ("db.transition_indices", lambda a: _set(a, 0, 10**9)),
        ("db.transition_indptr", lambda a: _set(a, 1, a[-1] + 1)),
        ("db.level_offsets", lambda a: _set(a, len(a) - 1, a[-1] + 1)),
        ("dmp.sample_offset", lambda a: _set(a, len(a) - 1, a[-1] + 1)),
        ("dmp.basis_offset", lambda a: _set(a, 1, a[-1] + 10)),
    ],
    ids=["child-beyond", "child-negative", "parent-beyond", "stop-beyond-m", "start-negative", "original-m",
         "demo-99", "column-huge", "indptr", "level-offsets", "dmp-sample-offset", "dmp-basis-offset"],
)  # fmt: skip
def test_out_of_range_index(arrays, tmp_path, member, make):
    path = _write(tmp_path / "m.npz", _changed(arrays, **{member.replace(".", "__"): make(arrays[member])}))
    expect_refused(path)


@pytest.mark.parametrize(
    ("member", "make", "words"),
    [
        ("dmp.weights", lambda a: a[:, :-1], ["dmp.weights", "columns"]),
        ("dmp.goal", lambda a: a[:-1], ["dmp.goal", "shape"]),
        ("dmp.sample_value", lambda a: a[:, :-1], ["dmp.sample_value", "shape"]),
        ("dmp.sample_rate", lambda a: a[:-1], ["dmp.sample_rate", "shape"]),
        ("dmp.duration", lambda a: a.reshape(1, -1), ["dmp.duration", "dimensions"]),
        ("dmp.basis_width", lambda a: a[:-1], ["dmp.basis_width"]),
        ("dmp.weights", lambda a: a.astype(np.complex128), ["dmp.weights", "numbers"]),
        ("dmp.goal", lambda a: _set(a, (0, 0), np.nan), ["dmp.goal", "not finite"]),
    ],
    ids=["weights-columns", "goal-rows", "value-columns", "rate-rows", "duration-2d", "width", "complex", "nan"],
)  # fmt: skip
def test_dmp_array_of_the_wrong_shape(arrays, tmp_path, member, make, words):
    path = _write(tmp_path / "m.npz", _changed(arrays, **{member.replace(".", "__"): make(arrays[member])}))
    expect_refused(path, *words)


@pytest.mark.parametrize(
    ("member", "make", "words"),
    [
        ("dmp.alpha_z", lambda a: a * 1.5, ["gains", "alpha_z 37.5"]),
        ("dmp.beta_z", lambda a: a * 1e6, ["gains", "beta_z"]),
        ("dmp.basis_width", lambda a: _set(a, 0, 1e-300), ["demo 0", "width 1e-300"]),
        ("dmp.basis_width", lambda a: _set(a, 2, a[2] * 2.0), ["demo 2", "basis functions"]),
        ("dmp.goal", lambda a: _set(a, (1, 0), 1e9), ["demo 1", "goal"]),
        ("dmp.goal", lambda a: _set(a, (0, 2), a[0, 2] + 1e-3), ["demo 0", "goal"]),
    ],
    ids=["alpha", "beta", "tiny-width", "width", "goal-far", "goal-mm"],
)
def test_dmp_values_that_do_not_follow_from_the_settings(arrays, tmp_path, member, make, words):
    # a tiny width sized the integrator's buffers beyond NumPy's largest; an altered goal is a jump
    path = _write(tmp_path / "m.npz", _changed(arrays, **{member.replace(".", "__"): make(arrays[member])}))
    expect_refused(path, *words)


@pytest.mark.parametrize(
    ("member", "index"),
    [("db.sample_state", (5, 0)), ("db.node_mean", (3, 1)), ("dmp.sample_value", (3, 0)), ("dmp.weights", (0, 0)),
     ("db.node_radius", 4)],
)  # fmt: skip
def test_numbers_beyond_any_physical_scale(arrays, tmp_path, member, index):
    # refused, and without an overflow warning on the way (a RuntimeWarning fails this module)
    path = _write(
        tmp_path / "m.npz", _changed(arrays, **{member.replace(".", "__"): _set(arrays[member], index, 1e300)})
    )
    expect_refused(path, member, "1e+300")


def test_demo_counts_of_database_and_dmps_differ(arrays, tmp_path):
    fewer = fit(synthetic_set((40, 44))).to_arrays()
    out = {k: (fewer[k] if k.startswith("dmp.") else v) for k, v in arrays.items()}
    expect_refused(_write(tmp_path / "m.npz", out), "3 demos", "DMPs 2")


def test_header_labels_disagree_with_the_arrays(arrays, tmp_path):
    header = json.loads(str(arrays["model.header"]))
    header["labels"] = header["labels"][:2]
    path = _write(tmp_path / "m.npz", _changed(arrays, model__header=np.array(json.dumps(header))))
    expect_refused(path, "labels 2")


@pytest.mark.parametrize(
    "header",
    ["{not json", "[1, 2]", json.dumps({"leaders": ["leader"]}), json.dumps({"leaders": 5, "followers": ["follower"],
     "labels": ["a", "b", "c"], "sample_period": 0.01}), json.dumps({"leaders": ["leader"], "followers": ["follower"],
     "labels": ["a", "b", "c"], "sample_period": -1.0})],
    ids=["broken-json", "a-list", "missing-keys", "leaders-not-names", "negative-period"],
)  # fmt: skip
def test_damaged_header(arrays, tmp_path, header):
    path = _write(tmp_path / "m.npz", _changed(arrays, model__header=np.array(header)))
    expect_refused(path)


@pytest.mark.parametrize(
    "change",
    [{"recognition": {"window": 0}}, {"follower": {"no_such_setting": 1}}, {"nonsense": {}},
     {"follower": {"synthesis": "magic"}}, {"dmp": {"alpha_z": "fast"}}, {"recognition": {"max_kept": 1e30}}],
    ids=["out-of-range", "unknown-setting", "unknown-section", "bad-choice", "not-a-number",
         "a-count-past-64-bit"],
)  # fmt: skip
def test_damaged_settings(arrays, tmp_path, change):
    values = json.loads(str(arrays["model.settings"]))
    for section, items in change.items():
        values.setdefault(section, {}).update(items)
    path = _write(tmp_path / "m.npz", _changed(arrays, model__settings=np.array(json.dumps(values))))
    expect_refused(path, "settings")


def test_object_array_is_never_unpickled(arrays, tmp_path):
    marker = tmp_path / "code-ran"
    members = dict(arrays)
    members["db.node_mean"] = np.array([_Payload(marker), 1.0], dtype=object)
    path = tmp_path / "evil.npz"
    with open(path, "wb") as f:
        np.savez(f, **members)
    expect_refused(path, "db.node_mean", "never unpickles")
    assert not marker.exists()
    with np.load(path, allow_pickle=True) as data:  # the payload is live
        data["db.node_mean"]
    assert marker.exists()


def test_refusals_through_the_command_line_are_one_line(arrays, tmp_path, capsys):
    from coarm import cli

    bad = _set(arrays["db.node_first_child"], 0, 10**6)
    path = _write(tmp_path / "m.npz", _changed(arrays, db__node_first_child=bad))
    assert cli.main(["inspect", str(path)]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"coarm inspect: error: {path}: ")


# --------------------------------------------------------------------------------------
# fuzz: mutated members of a valid model file


_DTYPES = ["<f8", "<f4", "<i8", "<i4", "<u1", "|b1", "<U6", "<c16", ">f8", ">i8"]
WORK = Path(tempfile.mkdtemp(prefix="coarm-model-fuzz-"))


def _mutate(arrays, key, op, data):
    a = arrays[key]
    if op == "drop":
        del arrays[key]
    elif op == "bytes" and a.size:
        raw = np.frombuffer(a.tobytes(), np.uint8).copy()
        for _ in range(data.draw(st.integers(1, 4), label="n_bytes")):
            raw[data.draw(st.integers(0, len(raw) - 1), label="at")] = data.draw(st.integers(0, 255), label="byte")
        arrays[key] = np.frombuffer(raw.tobytes(), a.dtype).reshape(a.shape)
    elif op == "reshape":
        shapes = [(a.size,), (1, a.size), (a.size, 1), ()] if a.size == 1 else [(a.size,), (1, a.size), (a.size, 1)]
        if a.ndim == 2:
            shapes.append(a.T.shape)
        arrays[key] = a.reshape(data.draw(st.sampled_from(shapes), label="shape"))
    elif op == "dtype":
        dtype = data.draw(st.sampled_from(_DTYPES), label="dtype")
        try:
            with np.errstate(all="ignore"), warnings.catch_warnings():
                warnings.simplefilter("ignore")  # complex to real: the cast is the point
                arrays[key] = a.astype(dtype)
        except (ValueError, TypeError, OverflowError):
            event("dtype cast impossible")
    elif op == "value" and a.size and a.dtype.kind in "iufb":
        value = data.draw(st.sampled_from([-1, 0, 1, 2, 10**9, -(10**9), np.nan, np.inf, 1e300, 0.5]), label="v")
        flat = a.copy().reshape(-1)
        with np.errstate(all="ignore"):
            try:
                flat[data.draw(st.integers(0, flat.size - 1), label="i")] = value
            except (ValueError, OverflowError):
                event("value does not fit")
        arrays[key] = flat.reshape(a.shape)
    elif op == "truncate" and a.ndim and len(a):
        arrays[key] = a[:-1]
    elif op == "extend" and a.ndim and len(a):
        arrays[key] = np.concatenate([a, a[-1:]])
    elif op == "swap":
        other = data.draw(st.sampled_from(sorted(arrays)), label="other")
        arrays[key], arrays[other] = arrays[other], a


@functools.cache
def _valid_arrays():
    """The small model's arrays as its file holds them (not a fixture: hypothesis prints fixtures)."""
    path = WORK / "valid.npz"
    fit(synthetic_set((40, 44, 42))).save(path)
    return read_npz(path)


#: As in test_fuzz.py: a fixed, derandomized number of examples unless COARM_FUZZ_EXAMPLES asks for a long run.
_EXAMPLES = os.environ.get("COARM_FUZZ_EXAMPLES")


@settings(max_examples=int(_EXAMPLES) if _EXAMPLES else 150, derandomize=not _EXAMPLES,
          suppress_health_check=[HealthCheck.too_slow])  # fmt: skip
@given(data=st.data())
def test_mutated_model_file_loads_and_runs_or_is_refused(data):
    arrays = {k: v.copy() for k, v in _valid_arrays().items()}
    for _ in range(data.draw(st.integers(1, 3), label="n_ops")):
        keys = sorted(arrays)
        key = data.draw(st.sampled_from(keys), label="member")
        op = data.draw(st.sampled_from(["bytes", "reshape", "dtype", "drop", "value", "truncate", "extend", "swap"]),
                       label="op")  # fmt: skip
        _mutate(arrays, key, op, data)
    path = WORK / "mutated.npz"
    write_npz(path, arrays)
    try:
        model = load(path)
    except ModelFileError as e:
        text = str(e)
        assert text.startswith(f"{path}: ") and "\n" not in text
        event("refused")
        return
    event("loaded")
    # whatever loads must run: one finite command per tick
    t, states = _stream(model, 150)
    run = model.follower().run(t, states)
    assert len(run.t) == len(t) and np.isfinite(run.poses).all() and np.isfinite(run.scalars).all()
    assert np.isfinite(run.phase).all() and np.isfinite(run.nu).all()


def test_duplicated_labels_are_refused(arrays, tmp_path):
    # the output's demo column names the demonstration: two of one name would be ambiguous
    header = json.loads(str(arrays["model.header"]))
    header["labels"] = ["a", "a", "b"]
    path = _write(tmp_path / "m.npz", _changed(arrays, model__header=np.array(json.dumps(header))))
    expect_refused(path, "'a' given twice")


def test_settings_that_disagree_with_the_database_metric_are_refused(arrays, tmp_path):
    values = json.loads(str(arrays["model.settings"]))
    values["database"]["position_weight"] = 5.0
    path = _write(tmp_path / "m.npz", _changed(arrays, model__settings=np.array(json.dumps(values))))
    expect_refused(path, "distance weights 1, 0.03", "settings say 5, 0.03")


def test_demonstrations_at_different_rates_are_fitted_at_the_slowest():
    from coarm.demonstrations import Demonstration

    demos = synthetic_set((40, 44))
    slow = demos[1]
    t = slow.t[0] + 5.0 * (slow.t - slow.t[0])  # the same samples, five times as far apart: 20 Hz
    mixed = DemonstrationSet([demos[0], Demonstration("slow", t, slow.arms)], demos.task)
    said = []
    model = fit(mixed, progress=said.append)
    assert model.sample_period == pytest.approx(0.05)
    assert said[0] == "resampled 1 of 2 demonstrations from 100 Hz to 20 Hz (the slowest recording's rate)", said


def test_demonstrations_at_different_rates_are_fitted_at_the_slowest_saying_so(tmp_path, capsys):
    from coarm import cli
    from coarm.io import write_demonstrations

    demos = synthetic_set((40, 44))
    path = tmp_path / "demos.csv"
    write_demonstrations(path, demos)
    lines = path.read_text().splitlines()
    header = lines[0].split(",")
    rows = [line.split(",") for line in lines[1:]]
    slow = [r for r in rows if r[header.index("demo")] == demos[1].label]
    t0 = float(slow[0][header.index("t")])
    for r in slow:  # the second demonstration five times as far apart
        r[header.index("t")] = repr(t0 + 5.0 * (float(r[header.index("t")]) - t0))
    path.write_text("\n".join([lines[0], *(",".join(r) for r in rows)]) + "\n")
    capsys.readouterr()
    assert cli.main(["fit", str(path), "-o", str(tmp_path / "m.npz")]) == 0
    err = capsys.readouterr().err
    assert "coarm fit: resampled 1 of 2 demonstrations from 100 Hz to 20 Hz (the slowest recording's rate)" in err


def test_demonstrations_recorded_faster_than_125hz_are_fitted_at_125hz():
    """A robot's 1 kHz recording, as it comes: the database counts samples, so it is built at 125 Hz.

    Fitted as recorded, the window spanned 3 ms and the intent-change replay ended 75.7 mm p95 off.
    """
    from coarm.evaluation import score_run
    from coarm.scenarios import standard_executions

    demos = peg_transfer(seed=0, rate=1000.0)
    said = []
    model = fit(demos, progress=said.append)
    assert model.sample_period == pytest.approx(0.008)
    assert said[0] == "resampled 4 of 4 demonstrations from 1000 Hz to 125 Hz (--max-sample-rate)", said
    e = standard_executions(demos, seed=0)["intent-change"]
    m = score_run(demos, e, model.follower().run(e.t, e.states))
    assert m["position_error_mm"]["p95"] < 5.0, m["position_error_mm"]
    # the rate is a setting: raised, the recording is fitted as it is
    kept = fit(demos, Settings().replace(max_sample_rate=1000.0))
    assert kept.sample_period == pytest.approx(0.001)
    # below 10 Hz a database cannot time a human motion (at 4 Hz a follower was 75.7 mm off, saying following)
    from coarm.errors import SettingsError

    with pytest.raises(SettingsError, match="max_sample_rate"):
        Settings().replace(max_sample_rate=4.0)


def test_a_demonstration_too_short_once_resampled_is_refused_saying_so():
    demos = synthetic_set((40, 44))
    short = demos[1]
    t = short.t[0] + 0.1 * (short.t - short.t[0])  # 44 samples 1 ms apart: 6 at 125 Hz
    fast = DemonstrationSet([Demonstration("fast", t, short.arms)], demos.task)
    assert fit(fast).sample_period == pytest.approx(0.008)
    with pytest.raises(InputError, match=r"demo 'fast' has 6 samples at 125 Hz \(44 as recorded\); fitting needs at"):
        fit(fast, Settings().replace(window=8))


def test_fit_warnings_name_what_looks_wrong_and_nothing_else(tmp_path):
    from coarm.demonstrations import Demonstration
    from coarm.model import fit_warnings
    from coarm.scenarios import peg_transfer

    assert fit_warnings(peg_transfer(seed=0)) == []
    demos = synthetic_set((40, 44))
    assert fit_warnings(demos) == []
    d = demos[1]
    mm = {name: type(arm)(arm.pose * np.r_[1000.0, 1000.0, 1000.0, 1, 1, 1, 1], arm.scalars)
          for name, arm in d.arms.items()}  # fmt: skip
    for arm in mm.values():
        arm.pose[:, 3:] = d.arms["leader"].pose[:, 3:]
    (warning,) = fit_warnings(DemonstrationSet([demos[0], Demonstration("mm", d.t, mm)], demos.task))
    assert "demo 'mm': arm 'leader' spans 100 m: positions in millimetres?" in warning
    t = d.t.copy()
    t[20:] += 5.0  # five seconds missing from the recording
    (warning,) = fit_warnings(DemonstrationSet([demos[0], Demonstration("hole", t, d.arms)], demos.task))
    assert "demo 'hole' has a hole of 5.01 s between samples (median 0.01 s)" in warning
    slow = DemonstrationSet([demos[0], Demonstration("ms", d.t * 1000.0, d.arms)], demos.task)
    assert any("is sampled every 10 s (median)" in w and "milliseconds" in w for w in fit_warnings(slow))
    # a leader that never moves: the operator's pace is never measured, no follower of the model moves
    still = []
    for demo in demos:
        arms = dict(demo.arms)
        arms["leader"] = type(arms["leader"])(np.repeat(arms["leader"].pose[:1], demo.n_samples, axis=0))
        still.append(Demonstration(demo.label, demo.t, arms))
    (warning,) = fit_warnings(DemonstrationSet(still, demos.task))
    assert "the leader (leader) never moves faster than 0 m/s" in warning and "right arm?" in warning
    # ... recorded at 1 kHz with 0.02 mm of sensor noise: divided by 1 ms steps the noise read as 0.1 m/s
    # of motion, but the model is fitted to the 8 ms means, and so is the warning
    rng = np.random.default_rng(0)
    fast = []
    for demo in demos:
        t = demo.t[0] + 0.1 * (demo.t - demo.t[0])
        arms = dict(demo.arms)
        pose = np.repeat(arms["leader"].pose[:1], demo.n_samples, axis=0)
        pose[:, :3] += rng.normal(0.0, 2e-5, (demo.n_samples, 3))
        arms["leader"] = type(arms["leader"])(pose)
        fast.append(Demonstration(demo.label, t, arms))
    (warning,) = fit_warnings(DemonstrationSet(fast, demos.task))
    assert "the leader (leader) never moves faster than" in warning, warning


def test_fits_run_blas_on_one_thread():
    # OpenBLAS threads waiting on each other beside another busy process made a fit 10x slower
    threadpoolctl = pytest.importorskip("threadpoolctl", reason="threadpoolctl is not installed (coarm[fast])")
    from coarm.model import one_blas_thread

    with one_blas_thread():
        blas = [p for p in threadpoolctl.threadpool_info() if p["user_api"] == "blas"]
        assert blas and all(p["num_threads"] == 1 for p in blas)


def test_the_first_fit_in_a_process_runs_blas_on_one_thread():
    # threadpoolctl limits only the libraries already loaded; SciPy's own OpenBLAS, loaded by the fit's first
    # banded solve, kept every core's thread in a plain `coarm fit` (a Knot_Tying fit 35 s instead of 3 s)
    pytest.importorskip("threadpoolctl", reason="threadpoolctl is not installed (coarm[fast])")
    code = (
        "import sys, json, coarm.cli, coarm.model, threadpoolctl\n"
        "loaded_before = 'scipy.linalg' in sys.modules\n"
        "with coarm.model.one_blas_thread():\n"
        "    import scipy.linalg\n"
        "    scipy.linalg.cholesky_banded([[1.0, 1.0], [4.0, 4.0]])\n"
        "    threads = [p['num_threads'] for p in threadpoolctl.threadpool_info() if p['user_api'] == 'blas']\n"
        "print(json.dumps([loaded_before, threads]))\n"
    )
    env = {k: v for k, v in os.environ.items() if k not in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS")}
    src = str(Path(__file__).resolve().parents[1] / "src")  # this checkout's coarm, not an installed one
    env["PYTHONPATH"] = os.pathsep.join([src, *filter(None, [os.environ.get("PYTHONPATH")])])
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True)
    loaded_before, threads = json.loads(out.stdout)
    assert not loaded_before, "importing the CLI loads SciPy's linear algebra: this test would show nothing"
    assert threads and all(n == 1 for n in threads), threads


def test_an_inflated_member_is_refused_from_its_header_before_it_is_read(arrays, tmp_path, monkeypatch):
    # a small file whose one array declares (and, compressed, holds) far more rows than its companions:
    # refused from the .npy headers, before the member is decompressed or anything of its size allocated
    import coarm.io.npzfile as npzfile

    big = np.zeros((40 * len(arrays["db.sample_state"]), 7))
    path = _write(tmp_path / "m.npz", _changed(arrays, db__sample_state=big))
    read = []
    real = npzfile._read_member
    monkeypatch.setattr(
        npzfile, "_read_member", lambda archive, info, where: read.append(where) or real(archive, info, where)
    )
    text = expect_refused(path, "db.sample_state", "shape", "rows")
    assert read == [] and "one row per database sample" in text


def test_a_sample_period_faster_than_10_khz_is_refused(arrays, tmp_path):
    header = json.loads(str(arrays["model.header"]))
    header["sample_period"] = 1e-9
    path = _write(tmp_path / "m.npz", _changed(arrays, model__header=np.array(json.dumps(header))))
    expect_refused(path, "sample period", "10 kHz")


def test_settings_nested_too_deeply_are_one_line(arrays, tmp_path):
    deep = "[" * 200000 + "]" * 200000
    path = _write(tmp_path / "m.npz", _changed(arrays, model__settings=np.array(deep)))
    expect_refused(path, "settings", "nested")


def test_fit_refuses_demonstrations_faster_than_10_khz():
    demos = synthetic_set((40, 44))
    fast = DemonstrationSet([Demonstration(d.label, d.t * 1e-3, d.arms) for d in demos], demos.task)
    with pytest.raises(InputError, match="faster than 10000 Hz"):
        fit(fast)


def test_an_empty_demonstration_label_is_refused(arrays, tmp_path):
    # the demo column of coarm follow's output would be empty for that demonstration
    header = json.loads(str(arrays["model.header"]))
    header["labels"][1] = ""
    path = _write(tmp_path / "m.npz", _changed(arrays, model__header=np.array(json.dumps(header))))
    expect_refused(path, "label is empty")
    demos = synthetic_set((40, 44))
    with pytest.raises(InputError, match="demonstration 1 has an empty label"):
        DemonstrationSet([demos[0], Demonstration("  ", demos[1].t, demos[1].arms)], demos.task)
