"""Fuzz tests: whatever bytes arrive, the readers answer with a valid result or the project's own error.

The CSV readers (:func:`coarm.io.read_demonstrations`, :func:`coarm.io.read_leader_stream`)
must return a valid set / stream or raise :class:`~coarm.errors.InputError`; the model
archive reader (:func:`coarm.io.read_npz`) must return exactly what the archive holds or
raise :class:`~coarm.errors.ModelFileError`. Never anything else: any other exception is
a traceback in front of the user.

Each test runs a fixed number of examples, derandomized so CI is deterministic and fast.
For a long exploratory run set ``COARM_FUZZ_EXAMPLES`` (e.g. 20000): the examples are
then drawn at random.
"""

import io
import os
import re
import tempfile
import warnings
import zipfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from coarm import ArmTrajectory, Demonstration, DemonstrationSet, InputError, ModelFileError
from coarm.io import (
    LeaderStream,
    read_demonstrations,
    read_leader_stream,
    read_npz,
    write_demonstrations,
    write_leader_stream_csv,
    write_npz,
)

# a warning is a second line on the user's stderr: none may escape
pytestmark = pytest.mark.filterwarnings("error::RuntimeWarning")

_EXAMPLES = os.environ.get("COARM_FUZZ_EXAMPLES")
FUZZ = settings(
    max_examples=int(_EXAMPLES) if _EXAMPLES else 150,
    derandomize=not _EXAMPLES,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)

WORK = Path(tempfile.mkdtemp(prefix="coarm-fuzz-"))


def _small_set():
    demos = []
    for j, n in enumerate((14, 16)):
        s = np.linspace(0.0, 1.0, n)
        arms = {}
        for k, name in enumerate(("leader", "follower")):
            half = 0.5 * s + 0.2 * k
            pose = np.stack([0.1 * s, 0.02 * j + 0 * s, 0.01 * k + 0 * s, np.cos(half), np.sin(half), 0 * s, 0 * s], 1)
            arms[name] = ArmTrajectory(pose, {"grasper": 1 - s} if name == "follower" else {})
        demos.append(Demonstration(f"d{j}", 0.01 * np.arange(n), arms))
    return DemonstrationSet(demos)


def _valid_texts():
    demos_path, leader_path = WORK / "valid-demos.csv", WORK / "valid-leader.csv"
    write_demonstrations(demos_path, _small_set())
    s = np.linspace(0, 1, 12)
    states = np.stack([s, s, s, np.cos(s), np.sin(s), 0 * s, 0 * s], 1)
    write_leader_stream_csv(leader_path, 0.002 * np.arange(12), states)
    return {"demos": demos_path.read_text(), "leader": leader_path.read_text()}


VALID_CSV = _valid_texts()
READ = {"demos": read_demonstrations, "leader": read_leader_stream}


def _line_count(raw):
    """Physical lines as an editor (and Python's csv module) counts them."""
    return len(re.split(rb"\r\n|\r|\n", raw))


def _check_csv_outcome(kind, raw):
    """Read ``raw`` as a CSV of ``kind``; assert a valid result or a well-formed InputError."""
    path = WORK / f"fuzz-{kind}.csv"
    path.write_bytes(raw)
    try:
        result = READ[kind](path)
    except InputError as e:
        text = str(e)
        assert "\n" not in text and "\r" not in text, text
        assert e.file == str(path) and e.message
        if e.line is not None:
            assert 1 <= e.line <= _line_count(raw), (e.line, _line_count(raw))
        assert e.column is None or (isinstance(e.column, str) and e.column)
        event("refused")
        return None
    event("accepted")
    if kind == "demos":
        assert isinstance(result, DemonstrationSet) and len(result) >= 1
        for d in result:
            assert d.n_samples >= 10 and np.all(np.isfinite(d.t)) and np.all(np.diff(d.t) > 0)
            assert np.all((d.lines >= 2) & (d.lines <= _line_count(raw)))
            for arm in d.arms.values():
                assert np.all(np.isfinite(arm.pose))
                assert np.allclose(np.linalg.norm(arm.orientation, axis=1), 1.0, rtol=0, atol=1e-12)
                assert np.all(np.sum(arm.orientation[1:] * arm.orientation[:-1], axis=1) >= 0)
                for v in arm.scalars.values():
                    assert v.shape == d.t.shape and np.all(np.isfinite(v))
    else:
        assert isinstance(result, LeaderStream)
        k = len(result.t)
        assert k >= 1 and result.states.shape == (k, 7) and np.all(np.isfinite(result.t))
        assert not np.any(np.isinf(result.states))
        q = result.states[:, 3:]
        whole = np.isfinite(q).all(axis=1)
        assert np.allclose(np.linalg.norm(q[whole], axis=1), 1.0, rtol=0, atol=1e-12)
        assert np.all(np.diff(result.lines) > 0) and result.lines[0] >= 2 and result.lines[-1] <= _line_count(raw)
    return result


# --------------------------------------------------------------------------------------
# CSV: random bytes, random text, mutated valid files

KINDS = st.sampled_from(["demos", "leader"])
CSV_CHARS = st.sampled_from(list(',,,,..."\n\n\r\t ;-+0123456789eEnaNifINF_xyzqwdemolt\ufeff\x00é'))


@FUZZ
@given(kind=KINDS, raw=st.binary(max_size=2000))
def test_csv_random_bytes(kind, raw):
    _check_csv_outcome(kind, raw)


@FUZZ
@given(kind=KINDS, text=st.text(CSV_CHARS, max_size=600) | st.text(max_size=300), with_header=st.booleans())
def test_csv_random_text(kind, text, with_header):
    if with_header:  # get past the header checks and into the cells
        text = VALID_CSV[kind].split("\n", 1)[0] + "\n" + text
    _check_csv_outcome(kind, text.encode("utf-8", "surrogatepass"))


CELL_VALUES = st.one_of(
    st.sampled_from(
        ["", " ", "nan", "inf", "-inf", "NA", "1e400", "-0", " 1 ", '"', '""', '"1"', '"1"2', "1_0", "0x1", "1,5", "é"]
    ),
    st.floats(allow_nan=True, allow_infinity=True).map(repr),
    st.floats(-2.0, 2.0).map(repr),
    st.text(CSV_CHARS, max_size=6),
)
LINE_OPS = st.tuples(
    st.sampled_from(["delete", "duplicate", "swap", "move", "cell", "cell", "cell", "blank", "quote_line"]),
    st.integers(0, 10**6),
    st.integers(0, 10**6),
    CELL_VALUES,
)
CHAR_OPS = st.tuples(
    st.sampled_from(["insert", "insert", "delete", "truncate"]),
    st.integers(0, 10**6),
    st.sampled_from([",", '"', "\n", "\r", "\r\n", ";", "\t", " ", "\ufeff", "\x00", "e", "-", ".", "0", "9"]),
)


def _mutate(text, line_ops, char_ops):
    lines = text.split("\n")
    for op, i, j, value in line_ops:
        if not lines:
            break
        i, j = i % len(lines), j % len(lines)
        if op == "delete":
            del lines[i]
        elif op == "duplicate":
            lines.insert(i, lines[i])
        elif op == "swap":
            lines[i], lines[j] = lines[j], lines[i]
        elif op == "move":
            lines.insert(j, lines.pop(i))
        elif op == "blank":
            lines.insert(i, "" if j % 2 else "  ")
        elif op == "quote_line":
            lines[i] = ",".join(f'"{c}"' for c in lines[i].split(","))
        else:
            cells = lines[i].split(",")
            cells[j % len(cells)] = value
            lines[i] = ",".join(cells)
    text = "\n".join(lines)
    for op, i, value in char_ops:
        i = i % (len(text) + 1)
        if op == "insert":
            text = text[:i] + value + text[i:]
        elif op == "delete":
            text = text[:i] + text[i + 1 :]
        else:
            text = text[:i]
    return text


@FUZZ
@given(
    kind=KINDS,
    line_ops=st.lists(LINE_OPS, max_size=4),
    char_ops=st.lists(CHAR_OPS, max_size=3),
    bom=st.booleans(),
    crlf=st.booleans(),
)
def test_csv_mutated_valid_file(kind, line_ops, char_ops, bom, crlf):
    text = _mutate(VALID_CSV[kind], line_ops, char_ops)
    if crlf:
        text = text.replace("\n", "\r\n")
    raw = (b"\xef\xbb\xbf" if bom else b"") + text.encode("utf-8", "surrogatepass")
    result = _check_csv_outcome(kind, raw)
    if not line_ops and not char_ops:
        assert result is not None  # the unmutated file is valid, with or without BOM / CRLF


# --------------------------------------------------------------------------------------
# model archives: random bytes, mutated valid archives, swapped members, crafted headers

ARRAYS = {
    "format_version": np.array(1),
    "means": np.linspace(-1, 1, 14).reshape(2, 7),
    "index": np.arange(5, dtype=np.int32),
    "labels": np.array(["d0", "d1"]),
}


def _archive(compress):
    path = WORK / f"valid-{compress}.npz"
    write_npz(path, ARRAYS, compress=compress)
    return path.read_bytes()


VALID_NPZ = {True: _archive(True), False: _archive(False)}


def _check_npz_outcome(raw):
    """Read ``raw`` as a model archive; assert the right arrays or a well-formed ModelFileError."""
    path = WORK / "fuzz.npz"
    path.write_bytes(raw)
    try:
        result = read_npz(path)
    except ModelFileError as e:
        text = str(e)
        assert "\n" not in text and text.startswith(f"{path}: "), text
        event("refused")
        return None
    event("accepted")
    assert isinstance(result, dict)
    # a result must be exactly what numpy reads from the same archive, bit for bit
    with np.load(path, allow_pickle=False) as ref:
        assert sorted(result) == sorted(ref.files)
        for key, value in result.items():
            want = ref[key]
            assert isinstance(value, np.ndarray) and not value.dtype.hasobject
            assert value.dtype == want.dtype and value.shape == want.shape
            assert value.tobytes() == want.tobytes()
    return result


MAGIC = st.sampled_from([b"", b"PK\x03\x04", b"PK\x05\x06", b"\x93NUMPY\x01\x00", b"\x93NUMPY\x02\x00", b"\x80\x04"])


@FUZZ
@given(prefix=MAGIC, raw=st.binary(max_size=3000))
def test_npz_random_bytes(prefix, raw):
    _check_npz_outcome(prefix + raw)


BYTE_OPS = st.tuples(
    st.sampled_from(["flip", "flip", "set", "truncate", "delete", "insert", "duplicate"]),
    st.integers(0, 10**6),
    st.integers(1, 255),
    st.binary(min_size=1, max_size=8),
)


def _mutate_bytes(raw, ops):
    b = bytearray(raw)
    for op, i, v, chunk in ops:
        i = i % (len(b) + 1)
        if op in ("flip", "set") and i < len(b):
            b[i] = (b[i] ^ v) if op == "flip" else v
        elif op == "truncate":
            del b[i:]
        elif op == "delete":
            del b[i : i + v]
        elif op == "insert":
            b[i:i] = chunk
        elif op == "duplicate":
            b[i:i] = b[i : i + v]
    return bytes(b)


@FUZZ
@given(compress=st.booleans(), ops=st.lists(BYTE_OPS, min_size=1, max_size=4))
def test_npz_mutated_valid_archive(compress, ops):
    _check_npz_outcome(_mutate_bytes(VALID_NPZ[compress], ops))


def _members(raw):
    with zipfile.ZipFile(io.BytesIO(raw)) as z:
        return [(i.filename, z.read(i)) for i in z.infolist()]


MEMBER_NAMES = st.sampled_from(["means.npy", "index.npy", "x.npy", "notes.txt", "a/b.npy", ".npy", "means", "é.npy"])


@FUZZ
@given(
    compress=st.booleans(),
    data=st.data(),
)
def test_npz_swapped_and_renamed_members(compress, data):
    members = _members(VALID_NPZ[compress])
    names = [n for n, _ in members]
    blobs = data.draw(st.permutations([b for _, b in members]))
    if data.draw(st.booleans()):
        k = data.draw(st.integers(0, len(names) - 1))
        names[k] = data.draw(MEMBER_NAMES)
    if data.draw(st.booleans()):  # one member's data cut short or doubled
        k = data.draw(st.integers(0, len(blobs) - 1))
        blobs[k] = blobs[k][: data.draw(st.integers(0, len(blobs[k])))] if data.draw(st.booleans()) else blobs[k] * 2
    buf = io.BytesIO()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # duplicate names are part of the test
        with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED if compress else zipfile.ZIP_STORED) as z:
            for name, blob in zip(names, blobs):
                z.writestr(name, blob)
    result = _check_npz_outcome(buf.getvalue())
    if result is not None:
        # every member arrived under its own name with its own content
        by_name = dict(zip(names, blobs))
        for key in result:
            assert np.lib.format.MAGIC_PREFIX == by_name[key + ".npy"][:6]


DESCRS = st.sampled_from(["<f8", ">f8", "<i4", "|u1", "|b1", "<U3", "|S2", "<c16", "|V4", "|O", "<M8[s]", "<f2", "xx"])
DIMS = st.one_of(st.integers(0, 5), st.integers(-3, 2**64), st.sampled_from([10**9, 2**31, 2**62]))


def _declared_size(descr, shape):
    """Bytes the header declares, or None if numpy would not make sense of it."""
    try:
        return int(np.prod(shape, dtype=object)) * np.lib.format.descr_to_dtype(descr).itemsize
    except Exception:  # any header numpy cannot read: the reader must refuse it
        return None


@FUZZ
@given(
    descr=DESCRS | st.lists(st.tuples(st.sampled_from(["a", "b"]), DESCRS), min_size=1, max_size=2),
    shape=st.lists(DIMS, max_size=3).map(tuple) | st.sampled_from([None, 3, (1.5,), "(2,)"]),
    fortran=st.sampled_from([False, True, 0, "no"]),
    size=st.sampled_from(["declared", "declared", "random"]),
    version=st.sampled_from([(1, 0), (2, 0)]),
    compress=st.booleans(),
    data=st.data(),
)
def test_npz_crafted_member_headers(descr, shape, fortran, size, version, compress, data):
    header = repr({"descr": descr, "fortran_order": fortran, "shape": shape})
    text = header.encode("latin1")
    size_bytes = 2 if version == (1, 0) else 4
    text += b" " * (-(len(text) + 7 + size_bytes) % 64) + b"\n"
    declared = _declared_size(descr, shape) if isinstance(shape, tuple) else None
    if size == "declared" and declared is not None and 0 <= declared <= 4096:
        payload = data.draw(st.binary(min_size=declared, max_size=declared))  # the size matches: it may be read
    else:
        payload = data.draw(st.binary(max_size=200))
    member = b"\x93NUMPY" + bytes(version) + len(text).to_bytes(size_bytes, "little") + text + payload
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED if compress else zipfile.ZIP_STORED) as z:
        z.writestr("a.npy", member)
    result = _check_npz_outcome(buf.getvalue())
    if result is not None:
        a = result["a"]
        assert a.shape == shape and a.nbytes == len(payload) and a.flags.writeable
