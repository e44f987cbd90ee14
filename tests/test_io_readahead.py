"""The leader stream read in a forked child (io.readahead): the same stream or the same error as a plain read."""

import os
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest

from coarm import InputError
from coarm.io import read_leader_stream, write_leader_stream_csv
from coarm.io.readahead import ReadAhead

#: Where the child is forked: Linux, whose /proc says the process has one thread (elsewhere it reads as before).
LINUX = sys.platform.startswith("linux")


def _stream(path, epoch=False):
    """A 2-leader stream with a missing reading; stamps at a clock's epoch where ``epoch``."""
    rng = np.random.default_rng(3)
    t = np.arange(0.0, 2.0, 0.002) + (1.7e9 if epoch else 0.0)
    q = rng.normal(size=(len(t), 2, 4))
    q /= np.linalg.norm(q, axis=2, keepdims=True)
    states = np.concatenate([rng.normal(scale=0.1, size=(len(t), 2, 3)), q], axis=2).reshape(len(t), 14)
    states[7, 2] = np.nan
    write_leader_stream_csv(path, t, states, ("left", "right"))
    return path


def _same(a, b):
    assert type(a) is type(b)
    for name in ("t", "states", "lines"):
        x, y = getattr(a, name), getattr(b, name)
        assert x.dtype == y.dtype and x.shape == y.shape and x.flags.c_contiguous == y.flags.c_contiguous
        assert np.array_equal(x, y, equal_nan=True), name
    assert (a.leaders, a.source, a.time_origin_ns) == (b.leaders, b.source, b.time_origin_ns)


def _in_one_thread(code, tmp_path):
    """Run ``code`` in a Python process of one thread (BLAS asked for one, as ``coarm follow`` does); its stdout."""
    src = str(Path(__file__).resolve().parents[1] / "src")
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1",
               PYTHONPATH=os.pathsep.join([src, *filter(None, [os.environ.get("PYTHONPATH")])]))  # fmt: skip
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120,
                       cwd=tmp_path)  # fmt: skip
    assert r.returncode == 0, r.stderr
    return r.stdout.split()


_COMPARE = """
import numpy as np
from coarm.io import read_leader_stream
from coarm.io.readahead import ReadAhead
with ReadAhead({path!r}, ("left", "right")) as ahead:
    forked = ahead.forked
    stream = ahead.result()
plain = read_leader_stream({path!r}, ("left", "right"))
same = type(stream) is type(plain) and all(
    getattr(stream, n).dtype == getattr(plain, n).dtype and getattr(stream, n).flags.c_contiguous
    and np.array_equal(getattr(stream, n), getattr(plain, n), equal_nan=True) for n in ("t", "states", "lines")
) and (stream.leaders, stream.source, stream.time_origin_ns) == (plain.leaders, plain.source, plain.time_origin_ns)
print(forked, ahead.from_child, same, stream.time_origin_ns > 0)
"""


@pytest.mark.parametrize("epoch", [False, True])
def test_the_childs_stream_is_the_plain_reads_to_the_last_bit(tmp_path, epoch):
    path = _stream(tmp_path / "leader.csv", epoch=epoch)
    # on Linux forked, and the child's arrays came through the pipe (not the fallback); anywhere equal to a
    # plain read's
    found = _in_one_thread(_COMPARE.format(path=str(path)), tmp_path)
    assert found == [str(LINUX), str(LINUX), "True", str(epoch)]


@pytest.mark.parametrize(
    "damage, said",
    [
        (lambda text: text.replace("\n0.01,", "\n0.01x,", 1), "is not a number"),
        (lambda text: text.replace("right.qw", "right.qq"), "missing column"),
    ],
)
def test_a_bad_file_gives_the_plain_reads_error(tmp_path, damage, said):
    path = _stream(tmp_path / "leader.csv")
    path.write_text(damage(path.read_text()))
    with pytest.raises(InputError) as plain:
        read_leader_stream(path, ("left", "right"))
    with ReadAhead(path, ("left", "right")) as ahead:
        with pytest.raises(InputError) as ahead_error:
            ahead.result()
    assert said in str(plain.value) and str(ahead_error.value) == str(plain.value)
    assert not ahead.from_child


def test_what_it_does_not_fork_for_is_read_when_asked(tmp_path):
    path = _stream(tmp_path / "leader.csv")
    renamed = tmp_path / "leader.txt"
    path.rename(renamed)
    with ReadAhead(renamed, ("left", "right"), format="csv") as ahead:  # not named .csv
        assert not ahead.forked
        _same(ahead.result(), read_leader_stream(renamed, ("left", "right"), format="csv"))
    with ReadAhead(tmp_path / "missing.csv", ("left", "right")) as ahead:
        assert not ahead.forked
        with pytest.raises(InputError, match="no such file"):
            ahead.result()


def test_it_does_not_fork_a_process_running_other_threads(tmp_path):
    # a fork copies only the calling thread: a lock another thread holds would stay held in the child
    path = _stream(tmp_path / "leader.csv")
    release = threading.Event()
    other = threading.Thread(target=release.wait)
    other.start()
    try:
        with ReadAhead(path, ("left", "right")) as ahead:
            assert not ahead.forked
            _same(ahead.result(), read_leader_stream(path, ("left", "right")))
    finally:
        release.set()
        other.join()


def test_a_child_whose_stream_is_not_taken_is_ended_and_reaped(tmp_path):
    path = _stream(tmp_path / "leader.csv")
    code = f"""
import os
from coarm.io.readahead import ReadAhead
with ReadAhead({str(path)!r}, ("left", "right")) as ahead:
    pid = ahead._pid
if pid is None:
    print(ahead.forked, "no-child")
else:
    try:
        os.waitpid(pid, os.WNOHANG)
        print(ahead.forked, "not-reaped")
    except ChildProcessError:
        print(ahead.forked, "reaped")
ahead.close()
"""
    # no zombie left behind (no child at all where nothing is forked); closing twice is harmless
    assert _in_one_thread(code, tmp_path) == (["True", "reaped"] if LINUX else ["False", "no-child"])
