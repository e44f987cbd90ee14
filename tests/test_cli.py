"""The command line contract (DESIGN §5): coarm fit / follow / inspect.

Good input: exit 0, the output files, the output columns exactly as DESIGN §3
says. Bad input: a non-zero exit, one line on stderr naming file, line and
column, no traceback (``--debug`` shows one), no output file. Most cases run
``coarm.cli.main`` in-process (an exception escaping it fails the test just
as a traceback would); a few run ``python -m coarm`` in a subprocess to check
the real entry point.
"""

import csv
import json
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from coarm import cli
from coarm.compiled import HAVE_NUMBA
from coarm.geometry import POSE_CHANNELS
from coarm.io import read_demonstrations, read_leader_stream, write_leader_stream_csv
from coarm.model import load
from test_bad_input import REPO, assert_fails_cleanly, demos_file, run_coarm, set_cell, synthetic_set, write_lines

pytestmark = pytest.mark.filterwarnings("error::RuntimeWarning")

FOLLOWER_COLUMNS = ["t", *[f"follower.{c}" for c in POSE_CHANNELS], "follower.grasper", "demo", "phase",
                    "leader_phase", "nu"]  # fmt: skip
LENGTHS = (40, 44, 42)


def main(capsys, *args):
    """Run ``coarm ARGS`` in-process: (exit status, stdout, stderr lines)."""
    capsys.readouterr()
    status = cli.main([str(a) for a in args])
    out, err = capsys.readouterr()
    return status, out, err.strip().splitlines()


def assert_error(status, err, *outputs):
    """Exit 1, exactly one line on stderr, no output file and no temporary file left."""
    assert status == 1, err
    assert len(err) == 1, err
    for out in outputs:
        out = Path(out)
        assert not out.exists(), f"{out} was left behind"
        assert not list(out.parent.glob(f".{out.name}.*")), "a temporary file was left behind"
    return err[0]


def read_table(path):
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    return rows[0], rows[1:]


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    """A small demonstrations CSV, a model fitted from it by `coarm fit`, and a leader stream."""
    folder = tmp_path_factory.mktemp("cli")
    demos, _ = demos_file(folder, LENGTHS)
    model = folder / "model.npz"
    assert cli.main(["fit", str(demos), "-o", str(model)]) == 0
    d = synthetic_set(LENGTHS)[1]
    t = np.arange(0.0, d.duration + 0.2, 0.002)
    states = np.stack([np.interp(t, d.elapsed, d.arms["leader"].pose[:, c]) for c in range(7)], axis=1)
    states[:, 3:] /= np.linalg.norm(states[:, 3:], axis=1, keepdims=True)
    leader = folder / "leader.csv"
    write_leader_stream_csv(leader, t, states)
    return demos, model, leader


# --------------------------------------------------------------------------------------
# good input


def test_fit_follow_inspect_end_to_end_in_a_subprocess(files, tmp_path):
    demos, _, leader = files
    model = tmp_path / "m.npz"
    r = run_coarm(["fit", demos, "-o", model])
    assert r.returncode == 0 and model.exists(), r.stderr
    assert r.stdout == "" and "wrote" in r.stderr and "Traceback" not in r.stderr
    r = run_coarm(["inspect", model])
    assert r.returncode == 0, r.stderr
    for word in ("demo-0", "demo-1", "demo-2", "level", "nodes", "leaders: leader", "followers: follower",
                 "follower.grasper", "settings", "spread_threshold=0.0015"):  # fmt: skip
        assert word in r.stdout, word
    out = tmp_path / "out.csv"
    r = run_coarm(["follow", model, leader, "-o", out])
    assert r.returncode == 0, r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and "ticks" in r.stderr
    header, rows = read_table(out)
    assert header == FOLLOWER_COLUMNS
    stream = read_leader_stream(leader)
    assert len(rows) == len(stream.t)
    numbers = np.array([[float(x) for i, x in enumerate(row) if header[i] != "demo"] for row in rows])
    assert np.isfinite(numbers).all()
    assert np.allclose(numbers[:, 0], stream.t, rtol=0, atol=1e-12)
    assert {row[header.index("demo")] for row in rows} <= {"demo-0", "demo-1", "demo-2"}
    # the stream is demo-1 replayed: recognized and followed to its end
    assert rows[-1][header.index("demo")] == "demo-1"
    assert float(rows[-1][header.index("phase")]) > 0.8
    # the same files from the same inputs, byte for byte
    again = tmp_path / "again.csv"
    assert cli.main(["follow", str(model), str(leader), "-o", str(again)]) == 0
    assert again.read_bytes() == out.read_bytes()
    assert model.read_bytes() == files[1].read_bytes()


def test_follow_says_when_a_stream_is_too_slow_to_follow(files, tmp_path, capsys):
    _, model, leader = files
    stream = read_leader_stream(leader)
    slow = tmp_path / "slow.csv"
    # 10 Hz is followed without a word; 2 Hz (a tick every 0.5 s) and t in milliseconds cannot be
    for name, t, states, median in (
        ("10hz", stream.t[::50], stream.states[::50], None),
        ("2hz", stream.t[::250], stream.states[::250], "0.5 s"),
        ("ms", stream.t * 1000.0, stream.states, "2 s"),
    ):
        write_leader_stream_csv(slow, t, states)
        status, _, err = main(capsys, "follow", model, slow, "-o", tmp_path / f"{name}.csv")
        assert status == 0 and len(err) == 1, err
        assert re.search(r"\(\d[\d.]*(e\+\d+)?x real time\)", err[0]), err  # %g-like, never a long integer
        if median is None:
            assert "cannot be followed" not in err[0] and "gap" not in err[0], err
        else:
            assert f"cannot be followed: its median tick interval is {median}" in err[0], err
            assert f"{len(t) - 1} of {len(t)} ticks restarted the follower from rest" in err[0], err
    header, rows = read_table(tmp_path / "10hz.csv")
    assert float(rows[-1][header.index("phase")]) > 0.8


_BLAS_CHECK = """
import sys
from coarm.cli import {entry}
status = {call}
import numba.np.arraymath
import scipy.linalg  # importable as usual afterwards, whatever the command did
print(status, numba.np.arraymath._HAVE_BLAS, sys.modules["scipy.linalg.cython_blas"] is not None)
"""


def test_without_numba_the_blas_probe_is_left_alone(monkeypatch):
    # the branch every process without numba takes (and the one the skip below stands for): nothing
    # in sys.modules is touched, so SciPy imports as usual, however fresh the process is
    from coarm import compiled

    monkeypatch.setattr(compiled, "_numba", None)
    for name in ("numba.np.arraymath", compiled._BLAS_PROBE):  # as in a fresh process
        monkeypatch.delitem(sys.modules, name, raising=False)
    with compiled.without_blas_probe():
        assert compiled._BLAS_PROBE not in sys.modules
    assert compiled._BLAS_PROBE not in sys.modules


@pytest.mark.skipif(not HAVE_NUMBA, reason="numba is not installed: there is no BLAS probe to skip")
def test_follow_skips_numbas_blas_probe_only_in_its_own_process(files, tmp_path):
    _, model, leader = files
    args = ["follow", str(model), str(leader), "-o", str(tmp_path / "out.csv")]
    path = os.pathsep.join([str(REPO / "src"), *filter(None, [os.environ.get("PYTHONPATH")])])
    env = dict(os.environ, PYTHONPATH=path)
    found = {}
    for entry, call in (("console", f"(sys.argv.__setitem__(slice(1, None), {args!r}), console())[1]"),
                        ("main", f"main({args!r})")):  # fmt: skip
        code = _BLAS_CHECK.format(entry=entry, call=call)
        r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120)
        assert r.returncode == 0, r.stderr
        found[entry] = r.stdout.split()
    # the command in its own process: numba without np.dot (coarm's kernels use none), SciPy intact
    assert found["console"] == ["0", "False", "True"]
    # a program calling main() keeps its numba as it was
    assert found["main"] == ["0", "True", "True"]


_SETTLE_CHECK = """
import os, sys
import coarm
from coarm import cli
numpy_before = "numpy" in sys.modules
cli._settle_process({argv!r})
print(numpy_before, os.environ.get("OPENBLAS_NUM_THREADS", "unset"))
"""


@pytest.mark.parametrize(
    "argv, preset, threads",
    [(["follow", "m.npz", "l.csv", "-o", "o.csv"], None, "1"), (["--debug", "follow"], None, "1"),
     (["follow", "m.npz"], "3", "3"), (["fit", "d.csv", "-o", "m.npz"], None, "unset")],
)  # fmt: skip
def test_follow_in_its_own_process_asks_for_one_blas_thread_before_numpy_loads(argv, preset, threads):
    # `import coarm` loads no NumPy, so the command can still ask; a number the user set is kept, and the
    # commands that fit (where BLAS may use threads) are left alone
    path = os.pathsep.join([str(REPO / "src"), *filter(None, [os.environ.get("PYTHONPATH")])])
    env = {k: v for k, v in os.environ.items() if k != "OPENBLAS_NUM_THREADS"}
    env["PYTHONPATH"] = path
    if preset is not None:
        env["OPENBLAS_NUM_THREADS"] = preset
    code = _SETTLE_CHECK.format(argv=argv)
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120)
    assert r.returncode == 0, r.stderr
    assert r.stdout.split() == ["False", threads]


def test_an_interrupt_while_the_command_starts_is_one_line_not_a_traceback(tmp_path):
    # Ctrl-C lands in numba's import (before main() knows the command) about a third of a second in
    code = (
        "from coarm import cli\n"
        "def interrupted():\n"
        "    raise KeyboardInterrupt\n"
        "cli.build_parser = interrupted\n"
        "cli.run_console()\n"
    )
    path = os.pathsep.join([str(REPO / "src"), *filter(None, [os.environ.get("PYTHONPATH")])])
    env = dict(os.environ, PYTHONPATH=path)
    r = subprocess.run([sys.executable, "-c", code, "follow"], capture_output=True, text=True, env=env, timeout=60)
    assert r.returncode == 130 and r.stderr == "coarm: interrupted\n" and r.stdout == ""


_ORDER_CHECK = """
import sys
from coarm import cli, SettingsError
from coarm.io import readahead
from coarm.model import Model
forked = []
class Recorded(readahead.ReadAhead):
    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        forked.append(self.forked)
readahead.ReadAhead = Recorded
if {broken_follower!r}:
    def follower(self, *args, **kwargs):
        raise SettingsError("the follower cannot be built")
    Model.follower = follower
status = cli.main({argv!r}, own_process=True)
print(status, forked, file=sys.stderr)
"""


@pytest.mark.parametrize("leader_ok", [True, False])
@pytest.mark.parametrize("broken_follower", [False, True])
def test_follow_reads_its_stream_ahead_and_says_the_first_problem_as_before(
    files, tmp_path, leader_ok, broken_follower
):
    # in its own process (one thread, on Linux) `coarm follow` reads the CSV in a child while it builds the follower:
    # the same output as in-process, and a bad stream is still said before a follower that cannot be built
    _, model, leader = files
    if not leader_ok:
        bad = tmp_path / "bad.csv"
        bad.write_text(leader.read_text().replace("leader.qw", "leader.qq"))
        leader = bad
    out = tmp_path / "out.csv"
    argv = ["follow", str(model), str(leader), "-o", str(out)]
    path = os.pathsep.join([str(REPO / "src"), *filter(None, [os.environ.get("PYTHONPATH")])])
    env = dict(os.environ, PYTHONPATH=path, OPENBLAS_NUM_THREADS="1")
    code = _ORDER_CHECK.format(argv=argv, broken_follower=broken_follower)
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120)
    lines = r.stderr.strip().splitlines()
    # the stream was read ahead (on Linux: elsewhere it is read as before, with the same outcome)
    assert r.returncode == 0 and lines[-1].endswith(f"[{sys.platform.startswith('linux')}]"), r.stderr
    if not leader_ok:
        assert lines[-1].startswith("1 ") and "missing column" in lines[0] and "leader.qw" in lines[0], r.stderr
    elif broken_follower:
        assert lines[-1].startswith("1 ") and "the follower cannot be built" in lines[0], r.stderr
    else:
        assert lines[-1].startswith("0 "), r.stderr
        again = tmp_path / "again.csv"
        assert cli.main(["follow", str(model), str(files[2]), "-o", str(again)]) == 0
        assert out.read_bytes() == again.read_bytes()
    assert out.exists() == (leader_ok and not broken_follower)


@pytest.mark.parametrize("collecting", [True, False])
@pytest.mark.parametrize("what", ["follow", "missing input", "inspect"])
def test_the_command_collects_garbage_once_started_and_leaves_the_collector_as_it_was(
    files, tmp_path, monkeypatch, capsys, collecting, what
):
    # console() holds Python's collector off through the start-up (numba's registries: some 140 000 objects
    # for nothing to collect) and turns it on, with those frozen, before the work: follow's ticks run with
    # it on; after the command, or its error, the caller's collector is as it was
    import gc

    from coarm import cli
    from coarm.follower import Follower

    _, model, leader = files
    seen = []
    original_run = Follower.run

    def run(self, *args, **kwargs):
        seen.append((gc.isenabled(), gc.get_freeze_count() > 0))
        return original_run(self, *args, **kwargs)

    monkeypatch.setattr(Follower, "run", run)
    stream = leader if what != "missing input" else tmp_path / "missing.csv"
    argv = (
        ["follow", str(model), str(stream), "-o", str(tmp_path / "out.csv")]
        if what != "inspect"
        else ["inspect", str(model)]
    )
    monkeypatch.setattr(sys, "argv", ["coarm", *argv])
    (gc.enable if collecting else gc.disable)()
    try:
        status = cli.console()
        after = (gc.isenabled(), gc.get_freeze_count())
    finally:
        gc.enable()
    capsys.readouterr()
    assert status == (1 if what == "missing input" else 0)
    assert after == (collecting, 0)
    assert seen == ([(collecting, collecting)] if what == "follow" else [])


def test_follow_says_when_numba_is_missing(files, tmp_path, capsys, monkeypatch):
    # the NumPy fallback ran silently: a user timing their loop on it would blame the method
    from coarm import compiled

    _, model, leader = files
    status, _, err = main(capsys, "follow", model, leader, "-o", tmp_path / "a.csv")
    assert status == 0 and ("numba is not installed" in err[0]) == (not HAVE_NUMBA), err
    monkeypatch.setattr(compiled, "HAVE_NUMBA", False)
    monkeypatch.delenv("COARM_BACKEND", raising=False)
    status, _, err = main(capsys, "follow", model, leader, "-o", tmp_path / "b.csv")
    assert status == 0 and len(err) == 1, err
    assert "numba is not installed: the NumPy kernels ran, too slow for a control loop" in err[0], err


def test_follow_hints_at_units_when_the_leader_is_never_known(files, tmp_path, capsys):
    # the common mistakes with one's own recordings: millimetres, or quaternions scalar last
    _, model, leader = files
    stream = read_leader_stream(leader)
    mm = stream.states.copy()
    mm[:, :3] *= 1000.0
    last = stream.states.copy()
    last[:, 3:] = stream.states[:, [4, 5, 6, 3]]
    for name, states in (("mm", mm), ("last", last), ("good", stream.states)):
        path = tmp_path / f"{name}.csv"
        write_leader_stream_csv(path, stream.t, states)
        status, _, err = main(capsys, "follow", model, path, "-o", tmp_path / f"{name}.out.csv")
        assert status == 0 and len(err) == 1, err
        hinted = "never within --unknown-distance 0.02 m of a demonstrated pose: positions in millimetres" in err[0]
        assert hinted == (name != "good"), err


def test_settings_options_are_applied(files, tmp_path, capsys):
    demos, _, leader = files
    model = tmp_path / "m.npz"
    status, _, err = main(capsys, "fit", demos, "-o", model, "--spread-threshold", "0.002", "--feedforward", "no",
                          "--window", "4", "--basis-per-second", "6")  # fmt: skip
    assert status == 0, err
    settings = load(model).settings
    assert settings.database.spread_threshold == 0.002 and settings.follower.feedforward is False
    assert settings.recognition.window == 4 and settings.dmp.basis_per_second == 6.0
    status, out, _ = main(capsys, "inspect", model)
    assert status == 0 and "spread_threshold=0.002" in out and "feedforward=False" in out and "window=4" in out
    # run-time settings at follow time override the model's for that run only
    fast, slow = tmp_path / "fast.csv", tmp_path / "slow.csv"
    assert main(capsys, "follow", model, leader, "-o", fast)[0] == 0
    assert main(capsys, "follow", model, leader, "-o", slow, "--max-linear-velocity", "0.002")[0] == 0
    steps = {}
    for name, path in (("fast", fast), ("slow", slow)):
        header, rows = read_table(path)
        p = np.array([[float(r[header.index(f"follower.{c}")]) for c in "xyz"] for r in rows])
        steps[name] = np.linalg.norm(np.diff(p, axis=0), axis=1).max()
    assert steps["slow"] <= 0.002 * 0.002 * (1 + 1e-6) + 1e-9 < steps["fast"]
    assert load(model).settings.follower.max_linear_velocity == 0.25


def test_the_scalar_rate_limit_is_an_option_of_follow(files, tmp_path, capsys):
    from coarm.follower import scalar_channel_limits

    # (an option of coarm fit too, stored in the model, as every follower setting: test_model)
    _, model, leader = files
    _, _, fastest = scalar_channel_limits(load(model).dmps)
    rates = {}
    for name, extra in (("default", ()), ("slow", ("--max-scalar-rate-factor", "0.1"))):
        out = tmp_path / f"{name}.csv"
        assert main(capsys, "follow", model, leader, "-o", out, *extra)[0] == 0
        header, rows = read_table(out)
        t = np.array([float(r[header.index("t")]) for r in rows])
        g = np.array([float(r[header.index("follower.grasper")]) for r in rows])
        rates[name] = (np.abs(np.diff(g)) / np.diff(t)).max()
    assert rates["slow"] <= 0.1 * fastest[0] * (1 + 1e-6) + 1e-6 < rates["default"]
    assert load(model).settings.follower.max_scalar_rate_factor == 2.0


def test_bad_setting_values_are_one_line(files, tmp_path, capsys):
    demos, model, leader = files
    out = tmp_path / "m.npz"
    status, _, err = main(capsys, "fit", demos, "-o", out, "--spread-threshold", "-1")
    # the option as typed, not the field behind it
    assert assert_error(status, err, out) == "coarm fit: error: --spread-threshold must be >= 0.0, got -1.0"
    status, _, err = main(capsys, "follow", model, leader, "-o", tmp_path / "o.csv", "--unknown-distance", "inf")
    assert assert_error(status, err, tmp_path / "o.csv").endswith("--unknown-distance must be a finite number, got inf")
    status, _, err = main(capsys, "fit", demos, "-o", out, "--distance-weight", "inf")
    assert "--distance-weight must be a finite number" in assert_error(status, err, out)
    with pytest.raises(SystemExit) as info:  # not a number: argparse's usage error, exit 2
        cli.main(["fit", str(demos), "-o", str(out), "--window", "three"])
    assert info.value.code == 2 and not out.exists()
    # settings that size the follower's buffers have an upper bound (a tempo window of 1e12 s was a
    # MemoryError traceback on every follow of a model fitted with it)
    status, _, err = main(capsys, "follow", model, leader, "-o", tmp_path / "o.csv", "--tempo-window", "1e12")
    assert assert_error(status, err, tmp_path / "o.csv").endswith("--tempo-window must be <= 60.0, got 1000000000000.0")
    status, _, err = main(capsys, "fit", demos, "-o", out, "--max-rate", "1e9")
    assert "--max-rate must be <= 100.0" in assert_error(status, err, out)
    # a count past 64 bits passed every check and was a numba traceback on the first follow
    status, _, err = main(capsys, "fit", demos, "-o", out, "--max-kept", str(2**63))
    assert assert_error(status, err, out) == f"coarm fit: error: --max-kept must be <= 2147483647, got {2**63}"
    status, _, err = main(capsys, "follow", model, leader, "-o", tmp_path / "o.csv", "--max-kept", str(10**23))
    assert "--max-kept must be <= 2147483647" in assert_error(status, err, tmp_path / "o.csv")


def test_endoscope_task_end_to_end(tmp_path, capsys):
    folder = tmp_path / "endo"
    assert main(capsys, "scenario", "endoscope", "-o", folder)[0] == 0
    model = tmp_path / "endo.npz"
    status, _, err = main(capsys, "fit", folder / "demos.csv", "--leader", "tool_a,tool_b", "--follower", "camera",
                          "-o", model)  # fmt: skip
    assert status == 0, err
    m = load(model)
    assert m.task.leaders == ("tool_a", "tool_b") and m.task.followers == ("camera",) and m.scalar_channels == ()
    out = tmp_path / "camera.csv"
    status, _, err = main(capsys, "follow", model, folder / "steady.leader.csv", "-o", out)
    assert status == 0, err
    header, rows = read_table(out)
    assert header == ["t", *[f"camera.{c}" for c in POSE_CHANNELS], "demo", "phase", "leader_phase", "nu"]
    truth_header, truth = read_table(folder / "steady.truth.csv")
    assert len(rows) == len(truth)
    # the camera follows the demonstration the tools perform
    want = [r[truth_header.index("demo")] for r in truth]
    got = [r[header.index("demo")] for r in rows]
    assert np.mean([a == b for a, b in zip(got[len(got) // 4 :], want[len(want) // 4 :])]) >= 0.95
    cam = np.array([[float(r[header.index(f"camera.{c}")]) for c in "xyz"] for r in rows])
    ref = np.array([[float(r[truth_header.index(f"camera.{c}")]) for c in "xyz"] for r in truth])
    assert np.median(np.linalg.norm(cam - ref, axis=1)[len(rows) // 4 :]) <= 0.003


# --------------------------------------------------------------------------------------
# coarm fit: bad input


@pytest.fixture
def good_demos(tmp_path):
    return demos_file(tmp_path, LENGTHS)


def test_fit_says_each_stage_with_its_time(good_demos, tmp_path, capsys):
    # a fit of a million samples takes minutes: the terminal hears of the database and the DMPs as they end
    path, _ = good_demos
    status, _, lines = main(capsys, "fit", path, "-o", tmp_path / "m.npz")  # progress goes to stderr
    assert status == 0
    stages = [line for line in lines if line.startswith(("coarm fit: leader database: ", "coarm fit: follower DMPs: "))]
    assert len(stages) == 2 and all(line.endswith(" s)") for line in stages), lines
    assert lines.index(stages[0]) < lines.index(stages[1]) < len(lines) - 1  # before the 'wrote' line


def test_fit_out_of_memory_is_one_line(good_demos, tmp_path, capsys, monkeypatch):
    # a machine (or a container's limit) with less memory than the recording needs: one line, no traceback,
    # no output file, and what a fit needs per sample
    import coarm.model

    def no_memory(*args, **kwargs):
        raise MemoryError()

    monkeypatch.setattr(coarm.model, "fit", no_memory)
    path, _ = good_demos
    out = tmp_path / "m.npz"
    status, _, err = main(capsys, "fit", path, "-o", out)
    # the reading's progress line, then the one error line
    line = assert_error(status, err[1:], out)
    assert err[0].startswith("coarm fit: 3 demonstrations")
    assert line.startswith("coarm fit: error: out of memory: ") and "per sample" in line


def test_fit_nan_cell(good_demos, tmp_path, capsys):
    path, lines = good_demos
    set_cell(lines, 9, "follower.qy", "nan")
    out = tmp_path / "m.npz"
    line = assert_error(*main(capsys, "fit", write_lines(path, lines), "-o", out)[::2], out)
    assert line.startswith("coarm fit: error: ") and f"{path}:9: column follower.qy: " in line
    assert "Traceback" not in line


def test_fit_missing_column(good_demos, tmp_path, capsys):
    path, lines = good_demos
    header = lines[0].split(",")
    k = header.index("leader.qz")
    write_lines(path, [",".join(c for i, c in enumerate(row.split(",")) if i != k) for row in lines])
    out = tmp_path / "m.npz"
    line = assert_error(*main(capsys, "fit", path, "-o", out)[::2], out)
    assert f"{path}:1: column leader.qz: " in line and "missing" in line


def test_fit_unknown_leader(good_demos, tmp_path, capsys):
    path, _ = good_demos
    out = tmp_path / "m.npz"
    line = assert_error(*main(capsys, "fit", path, "-o", out, "--leader", "left_arm")[::2], out)
    assert str(path) in line and "left_arm" in line


def test_fit_wrong_delimiter(good_demos, tmp_path, capsys):
    path, lines = good_demos
    write_lines(path, [row.replace(",", ";") for row in lines])
    out = tmp_path / "m.npz"
    line = assert_error(*main(capsys, "fit", path, "-o", out)[::2], out)
    assert f"{path}:1: " in line and "semicolon" in line


def test_fit_missing_file(tmp_path, capsys):
    out = tmp_path / "m.npz"
    missing = tmp_path / "nope.csv"
    line = assert_error(*main(capsys, "fit", missing, "-o", out)[::2], out)
    assert str(missing) in line and "no such file" in line.lower()


def test_fit_failure_keeps_an_existing_model(good_demos, tmp_path, capsys):
    path, lines = good_demos
    out = tmp_path / "m.npz"
    out.write_bytes(b"precious")
    set_cell(lines, 5, "t", "soon")
    status, _, err = main(capsys, "fit", write_lines(path, lines), "-o", out)
    assert status == 1 and len(err) == 1 and f"{path}:5: column t: " in err[0]
    assert out.read_bytes() == b"precious" and not list(tmp_path.glob(".m.npz.*"))


def test_fit_in_a_subprocess_is_one_line_and_debug_shows_the_traceback(good_demos, tmp_path):
    path, lines = good_demos
    set_cell(lines, 7, "leader.x", "")
    write_lines(path, lines)
    out = tmp_path / "m.npz"
    line = assert_fails_cleanly(run_coarm(["fit", path, "-o", out]), out)
    assert f"{path}:7: column leader.x: " in line
    r = run_coarm(["--debug", "fit", path, "-o", out])
    assert r.returncode != 0 and "Traceback" in r.stderr and "InputError" in r.stderr and not out.exists()


# --------------------------------------------------------------------------------------
# coarm follow / inspect: bad input


def test_follow_leader_column_missing(files, tmp_path, capsys):
    _, model, leader = files
    header, rows = read_table(leader)
    k = header.index("leader.qw")
    bad = tmp_path / "bad.csv"
    write_lines(bad, [",".join(c for i, c in enumerate(r) if i != k) for r in [header, *rows]])
    out = tmp_path / "out.csv"
    line = assert_error(*main(capsys, "follow", model, bad, "-o", out)[::2], out)
    assert f"{bad}:1: column leader.qw: " in line


def test_follow_non_numeric_cell(files, tmp_path, capsys):
    _, model, leader = files
    lines = leader.read_text().splitlines()
    set_cell(lines, 12, "leader.y", "0.0O1")
    bad = write_lines(tmp_path / "bad.csv", lines)
    out = tmp_path / "out.csv"
    line = assert_error(*main(capsys, "follow", model, bad, "-o", out)[::2], out)
    assert f"{bad}:12: column leader.y: " in line and "0.0O1" in line


@pytest.mark.parametrize("what", ["csv", "random-npz", "missing", "empty"])
def test_follow_model_that_is_not_a_model(files, tmp_path, capsys, what):
    demos, _, leader = files
    if what == "csv":
        model = demos
    elif what == "random-npz":
        model = tmp_path / "weights.npz"
        np.savez(model, w=np.zeros(3))
    elif what == "missing":
        model = tmp_path / "nothing.npz"
    else:
        model = tmp_path / "empty.npz"
        model.write_bytes(b"")
    out = tmp_path / "out.csv"
    for command in (["follow", model, leader, "-o", out], ["inspect", model]):
        line = assert_error(*main(capsys, *command)[::2], out)
        assert line.startswith(f"coarm {command[0]}: error: {model}: ")


def test_follow_leaders_of_another_task(files, tmp_path, capsys):
    _, model, leader = files
    header, rows = read_table(leader)
    other = tmp_path / "tools.csv"
    write_lines(other, [",".join(c.replace("leader.", "tool_a.") for c in header), *[",".join(r) for r in rows]])
    out = tmp_path / "out.csv"
    line = assert_error(*main(capsys, "follow", model, other, "-o", out)[::2], out)
    assert str(other) in line and "leader" in line


def test_follow_debug_shows_the_traceback(files, tmp_path):
    demos, _, leader = files
    out = tmp_path / "out.csv"
    r = run_coarm(["--debug", "follow", demos, leader, "-o", out])
    assert r.returncode != 0 and "Traceback" in r.stderr and "ModelFileError" in r.stderr and not out.exists()


def test_the_command_ends_its_process_at_once_with_everything_out(files, tmp_path, capsys):
    # the coarm command (cli.run_console) ends its process with os._exit: Python's teardown of numba's
    # loaded kernels took 0.2-0.35 s of a coarm follow. All it printed and wrote must be out by then,
    # and its exit status kept
    import tomllib

    _, model, leader = files
    scripts = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["scripts"]
    assert scripts == {"coarm": "coarm.cli:run_console"}
    r = run_coarm(["inspect", model])
    status, out, _ = main(capsys, "inspect", model)
    assert r.returncode == status == 0 and r.stdout == out and len(out) > 200
    a, b = tmp_path / "a.csv", tmp_path / "b.csv"
    r = run_coarm(["follow", model, leader, "-o", a])
    assert r.returncode == 0 and r.stderr.startswith("coarm follow: wrote"), r.stderr
    assert main(capsys, "follow", model, leader, "-o", b)[0] == 0
    assert a.read_bytes() == b.read_bytes()
    r = run_coarm(["follow", model, tmp_path / "missing.csv", "-o", tmp_path / "c.csv"])
    assert r.returncode == 1 and len(r.stderr.strip().splitlines()) == 1, r.stderr


def test_inspect_into_a_closed_pipe_is_quiet(files):
    # `coarm inspect MODEL | head -1`: the reader goes away; no traceback for that
    env = dict(os.environ, PYTHONPATH=str(REPO / "src"))
    p = subprocess.Popen([sys.executable, "-m", "coarm", "inspect", str(files[1])], stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, env=env)  # fmt: skip
    assert p.stdout.readline().startswith(b"coarm model")
    p.stdout.close()
    err = p.stderr.read().decode()
    p.wait(timeout=60)
    assert "Traceback" not in err and "BrokenPipeError" not in err, err


def test_evaluate_reads_real_data_before_the_suite(tmp_path, capsys):
    # A bad --jigsaws folder fails at once with one line, before minutes of built-in executions.
    from test_io_jigsaws import _task_folder

    folder, _ = _task_folder(tmp_path, users=("D",), trials=1, task="Suturing")
    out_json = tmp_path / "report.json"
    status, out, err = main(capsys, "evaluate", "--quick", "--jigsaws", folder, "--json", out_json)
    line = assert_error(status, err, out_json)  # one line: no progress, nothing ran
    assert "at least two trials, found 1" in line and out == ""
    status, out, err = main(capsys, "evaluate", "--quick", "--peeling", tmp_path / "missing.mat")
    line = assert_error(status, err)
    assert "missing.mat" in line and out == ""


def test_evaluate_on_your_own_demonstrations(files, tmp_path, capsys):
    # leave-one-demonstration-out on any demonstration file coarm fit reads; no built-in suite
    demos, _, _ = files
    out_json = tmp_path / "own.json"
    status, out, err = main(capsys, "evaluate", "--demos", demos, "--json", out_json)
    assert status == 0, err
    assert out.startswith(f"## Your demonstrations ({demos}): leave-one-demonstration-out")
    assert "Follower on the built-in peg transfer" not in out
    rows = {tuple(line.split()[:2]) for line in out.splitlines()}
    labels = read_demonstrations(demos).labels
    for group in [*labels, "overall"]:
        for method in ("coarm", "coarm-blend", "baseline-mean-pose", "baseline-nearest-sample"):
            assert (group, method) in rows, (group, method)
    result = json.loads(out_json.read_text())["demos"]
    assert result["data"]["demonstrations"] == len(labels) and result["protocol"].startswith("leave-one-demo")
    overall = result["summary"]["overall"]["coarm"]
    assert np.isfinite(overall["position_error_mm"]["median"]) and 0.0 <= overall["holding_fraction"] <= 1.0
    assert sum(f"coarm evaluate: {label} held out: fitting on 2 demonstrations" in err for label in labels) == 3
    # every model setting is an option, as for coarm fit: the models it fits take them
    status, out, err = main(capsys, "evaluate", "--demos", demos, "--orientation-weight", "0.01", "--json", out_json)
    assert status == 0, err
    assert json.loads(out_json.read_text())["demos"]["settings"]["database"]["orientation_weight"] == 0.01


def test_evaluate_demos_refuses_what_it_cannot_do_in_one_line(files, tmp_path, capsys):
    demos, _, _ = files
    one = tmp_path / "one.csv"
    lines = demos.read_text().splitlines()
    first = lines[1].split(",")[0]
    one.write_text("\n".join([lines[0], *[x for x in lines[1:] if x.split(",")[0] == first]]) + "\n")
    for args, words in (
        (["--demos", one], "a held-out evaluation needs at least two demonstrations, found 1"),
        (["--demos", demos, "--quick"], "not with --quick"),
        (["--demos", demos, "--jigsaws", tmp_path], "not with --jigsaws"),
        (["--leader", "psm_right"], "--leader is for what --demos reads"),
        (["--demos", demos, "--leader", "nobody"], "nobody"),
        (["--orientation-weight", "0.01"], "--orientation-weight is for the models --demos fits"),
        (["--demos", demos, "--max-sample-rate", "4"], "--max-sample-rate must be"),
    ):
        status, out, err = main(capsys, "evaluate", *args, "--json", tmp_path / "r.json")
        assert words in assert_error(status, err, tmp_path / "r.json"), (args, err)
        assert out == ""


def test_outputs_that_must_not_be_written_are_refused_before_any_work(files, tmp_path, capsys):
    demos, model, leader = files
    before = demos.read_bytes()
    # onto its own input
    status, _, err = main(capsys, "fit", demos, "-o", demos)
    assert "is an input of the command" in assert_error(status, err) and demos.read_bytes() == before
    status, _, err = main(capsys, "follow", model, leader, "-o", leader)
    assert "is an input of the command" in assert_error(status, err)
    # onto a pipe (or a device): renaming onto it would replace it
    fifo = tmp_path / "pipe.npz"
    os.mkfifo(fifo)
    status, _, err = main(capsys, "fit", demos, "-o", fifo)
    assert "not a regular file" in assert_error(status, err)
    assert fifo.is_fifo()
    # a folder where a file goes, a file where a folder goes
    a_file = tmp_path / "a-file"
    a_file.write_text("keep")
    for args in (["demo", "-o", a_file], ["evaluate", "--quick", "--plots", a_file],
                 ["bench", "--quick", "--plots", a_file], ["scenario", "peg-transfer", "-o", a_file]):  # fmt: skip
        status, out, err = main(capsys, *args)
        assert "exists and is not a folder" in assert_error(status, err), args
        assert out == "" and a_file.read_text() == "keep"
    for args in (["evaluate", "--quick", "--json", tmp_path / "no" / "r.json"],
                 ["bench", "--quick", "--json", tmp_path / "no" / "r.json"]):  # fmt: skip
        status, out, err = main(capsys, *args)
        assert "does not exist" in assert_error(status, err) and out == "", args


def test_follow_names_the_models_leader_arms(files, tmp_path, capsys):
    _, model, leader = files
    renamed = tmp_path / "renamed.csv"
    renamed.write_text(leader.read_text().replace("leader.", "tool."))
    status, _, err = main(capsys, "follow", model, renamed, "-o", tmp_path / "o.csv")
    line = assert_error(status, err, tmp_path / "o.csv")
    assert "no columns for arm 'leader' (arms in the file: tool); the model's leader arm(s): leader" in line
    status, _, err = main(capsys, "follow", model, tmp_path, "-o", tmp_path / "o.csv")
    assert "is a folder, not a rosbag2 bag" in assert_error(status, err, tmp_path / "o.csv")


def test_empty_arm_names_are_refused(files, tmp_path, capsys):
    demos, _, _ = files
    status, _, err = main(capsys, "fit", demos, "-o", tmp_path / "m.npz", "--leader", "")
    assert "--leader: no arm named" in assert_error(status, err, tmp_path / "m.npz")


def test_fit_warns_of_demonstrations_stamped_in_milliseconds(tmp_path, capsys):
    # a model of samples 10 s apart: no stream in seconds could be followed by it
    from coarm.io import write_demonstrations

    demos = synthetic_set((40, 44))
    path = tmp_path / "demos.csv"
    write_demonstrations(path, demos)
    lines = path.read_text().splitlines()
    t_col = lines[0].split(",").index("t")
    rows = [line.split(",") for line in lines[1:]]
    for r in rows:
        r[t_col] = repr(float(r[t_col]) * 1000.0)
    path.write_text("\n".join([lines[0], *(",".join(r) for r in rows)]) + "\n")
    status, _, err = main(capsys, "fit", path, "-o", tmp_path / "m.npz")
    warned = [line for line in err if "warning:" in line]
    assert status == 0 and len(warned) == 1 and f"{path}:2: demo" in warned[0] and "milliseconds" in warned[0], err
    status, _, err = main(capsys, "fit", _plain(tmp_path), "-o", tmp_path / "p.npz")
    assert status == 0 and not [line for line in err if "warning:" in line], err


def _plain(tmp_path):
    from coarm.io import write_demonstrations

    path = tmp_path / "plain.csv"
    write_demonstrations(path, synthetic_set((40, 44)))
    return path


def test_a_folder_of_csv_files_gets_a_hint_that_leads_somewhere(tmp_path, capsys):
    folder = tmp_path / "perdemo"
    folder.mkdir()
    for name in ("a.csv", "b.csv"):
        (folder / name).write_text("demo,t\n")
    status, _, err = main(capsys, "fit", folder, "-o", tmp_path / "m.npz")
    assert status == 1 and len(err) == 1 and "put every demonstration in one CSV" in err[0], err
    assert "--format" not in err[0]


def test_an_option_the_command_does_not_take_gets_its_usage_and_why(files, tmp_path, capsys):
    _, model, leader = files
    for extra, words in ((["--spread-threshold", "0.002"], "--spread-threshold: fixed when the model is fitted"),
                         (["--bogus", "1"], "unrecognized arguments: --bogus 1")):  # fmt: skip
        capsys.readouterr()
        with pytest.raises(SystemExit) as e:
            cli.main(["follow", str(model), str(leader), "-o", str(tmp_path / "o.csv"), *extra])
        err = capsys.readouterr().err
        assert e.value.code == 2 and "usage: coarm follow" in err and f"coarm follow: error: {words}" in err, err
    assert not (tmp_path / "o.csv").exists()


def test_yes_no_settings_show_their_defaults_as_yes_or_no(capsys):
    with pytest.raises(SystemExit):
        cli.main(["follow", "--help"])
    out = capsys.readouterr().out
    assert "(default yes)" in out and "(default True)" not in out


def test_fit_says_it_resampled_a_fast_recording(tmp_path, capsys):
    from coarm.demonstrations import Demonstration, DemonstrationSet
    from coarm.io import write_demonstrations
    from coarm.model import load
    from test_bad_input import synthetic_set

    demos = synthetic_set((60, 64))
    fast = DemonstrationSet(
        [Demonstration(d.label, d.t[0] + 0.1 * (d.t - d.t[0]), d.arms) for d in demos], demos.task
    )  # 1 kHz
    path = tmp_path / "demos.csv"
    write_demonstrations(path, fast)
    capsys.readouterr()
    assert cli.main(["fit", str(path), "-o", str(tmp_path / "m.npz")]) == 0
    err = capsys.readouterr().err
    assert "coarm fit: resampled 2 of 2 demonstrations from 1000 Hz to 125 Hz (--max-sample-rate)" in err, err
    assert cli.main(["fit", str(path), "-o", str(tmp_path / "k.npz"), "--max-sample-rate", "1000"]) == 0
    assert "resampled 2 of 2" not in capsys.readouterr().err
    assert load(tmp_path / "m.npz").sample_period == pytest.approx(0.008)
    assert load(tmp_path / "k.npz").sample_period == pytest.approx(0.001)


def test_evaluate_offsets_replays_your_demonstrations_with_the_leader_shifted(tmp_path, capsys):
    demos, _ = demos_file(tmp_path, (500, 520, 510))  # 5 s each
    out_json = tmp_path / "offsets.json"
    status, out, err = main(
        capsys, "evaluate", "--demos", demos, "--offsets", "1,30", "--leader-offset-time", "1.5", "--json", out_json
    )
    assert status == 0, err
    assert out.startswith(f"## {demos}: every demonstration at 1x (500 Hz), the leader shifted by a constant offset")
    rows = [line for line in out.splitlines() if line.startswith("| ") and not line.startswith("| leader offset")]
    assert [row.split(" | ")[0] for row in rows] == ["| 0", "| 1", "| 30"]
    result = json.loads(out_json.read_text())["offsets"]
    assert len(result["runs"]) == 3 * (1 + 2 * 6) and result["data"]["path"] == str(demos)
    assert result["settings"]["recognition"]["leader_offset_time"] == 1.5  # the options go to the model it fits
    assert "coarm evaluate: 3 demonstrations, 1530 samples: replayed with the leader shifted by 1, 30 mm" in err[0]
    # one line and no JSON for what cannot run
    for args, words in (
        (["--offsets", "2,x"], "--offsets: '2,x' is not a comma-separated list of millimetres"),
        (["--offsets", "-1"], "--offsets: -1 mm is not an offset: each must be above 0 and below 1000 mm"),
        (["--offsets", "2", "--replay"], "--offsets replays the demonstrations shifted: not with --replay"),
    ):
        status, out, err = main(capsys, "evaluate", "--demos", demos, *args, "--json", tmp_path / "bad.json")
        assert words in assert_error(status, err, tmp_path / "bad.json"), err
        assert out == ""
    status, out, err = main(capsys, "evaluate", "--offsets", "2", "--quick", "--json", tmp_path / "bad.json")
    assert "not with --quick" in assert_error(status, err, tmp_path / "bad.json")
    # on the built-in demonstrations too, but nothing to read
    status, out, err = main(capsys, "evaluate", "--offsets", "2", "--leader", "a", "--json", tmp_path / "bad.json")
    assert "--leader is for what --demos reads" in assert_error(status, err, tmp_path / "bad.json")


def test_evaluate_new_trials_follows_the_built_in_task_demonstrated_anew(tmp_path, capsys):
    out_json = tmp_path / "new.json"
    status, out, err = main(capsys, "evaluate", "--new-trials", "1", "--seed", "1", "--json", out_json)
    assert status == 0, err
    assert out.startswith("## Built-in peg transfer, new trials: follow the same task demonstrated anew (seed 2)")
    assert "overall    coarm " in out and "reference-same-ring-normalized-time" in out
    result = json.loads(out_json.read_text())["new_trials"]
    assert result["data"]["trial_seeds"] == [2] and set(result["variants"]) == {"coarm", "coarm-blend"}
    assert "coarm evaluate: trial 1 of 1: the four rings demonstrated anew (seed 2)" in err
    # one line and no JSON for what cannot run
    for args, words in (
        (["--new-trials", "0"], "--new-trials: 0 is not a number of trials from 1 to 50"),
        (["--new-trials", "1", "--quick"], "--new-trials follows new trials of the built-in task: not with --quick"),
        (["--new-trials", "1", "--demos", "d.csv"], "not with --demos"),
        (["--new-trials", "1", "--offsets", "2"], "--offsets replays the demonstrations shifted: not with --new-"),
    ):
        status, out, err = main(capsys, "evaluate", *args, "--json", tmp_path / "bad.json")
        assert words in assert_error(status, err, tmp_path / "bad.json"), err
        assert out == ""


def test_evaluate_replays_your_demonstrations_as_simulated_operators(files, tmp_path, capsys):
    # --replay: one model on all the demonstrations, the built-in suite's operators performing them
    tiny, _, _ = files
    demos, _ = demos_file(tmp_path, (500, 520, 510))  # 5 s each: long enough for every operator's pauses
    out_json = tmp_path / "replay.json"
    status, out, err = main(
        capsys, "evaluate", "--demos", demos, "--replay", "--seed", "3", "--switch-cost", "30", "--json", out_json
    )
    assert status == 0, err
    assert out.startswith(f"## Your demonstrations ({demos}) replayed by simulated operators at 500 Hz, in-sample")
    result = json.loads(out_json.read_text())["replay"]
    assert result["seed"] == 3 and result["protocol"].startswith("in-sample replays")
    names = ("steady", "slow-pauses", "fast", "wander", "noisy", "intent-change", "hard")
    assert set(result["executions"]) == set(names) and not result["skipped"]
    labels = read_demonstrations(demos).labels
    assert {e["demo"] for e in result["executions"].values()} == set(labels)  # the operators cycle through the set
    rows = [line for line in out.splitlines() if line.startswith("| ") and not line.startswith("| execution")]
    for name in names:
        for variant in ("coarm", "paper-speed-law", "no-speed-adaptation", "pose-at-phase"):
            assert any(line.startswith(f"| {name} | {variant} |") for line in rows), (name, variant)
            m = result["suite"][variant][name]
            assert np.isfinite(m["position_error_mm"]["p95"]) and m["ticks"] > 0
    assert "coarm evaluate: fitting on all 3 demonstrations" in err
    assert result["settings"]["recognition"]["switch_cost"] == 30.0  # settings go to the model it fits
    # recordings too short for an operator's pauses: that operator is left out, saying why
    status, out, err = main(capsys, "evaluate", "--demos", tiny, "--replay", "--json", out_json)
    assert status == 0, err
    result = json.loads(out_json.read_text())["replay"]
    assert "slow-pauses" in result["skipped"] and "slow-pauses" not in result["executions"] and result["executions"]
    assert any(
        line.startswith("coarm evaluate: slow-pauses left out: demo-1: pauses need 0.2 s of motion") for line in err
    )
    # without --demos there is nothing to replay
    status, out, err = main(capsys, "evaluate", "--replay", "--json", tmp_path / "r.json")
    assert "--replay replays your demonstrations: give --demos DEMOS" in assert_error(status, err, tmp_path / "r.json")
    assert out == ""
