"""Bad input is stopped at the door: one clear error naming file, line and column.

The offline cases of issue #7 and the validation bullet of issue #2, for the
demonstration reader (:func:`coarm.io.read_demonstrations`), the leader-stream
reader (:func:`coarm.io.read_leader_stream`), the model-archive reader
(:func:`coarm.io.read_npz`) and the atomic writes behind every output file.
Line numbers are as an editor counts them: the header is line 1.
"""

import csv
import io
import os
import pickle
import subprocess
import sys
import tracemalloc
import zipfile
from pathlib import Path

import numpy as np
import pytest

from coarm import ArmTrajectory, Demonstration, DemonstrationSet, InputError, ModelFileError, Task
from coarm.geometry import POSE_CHANNELS
from coarm.io import (
    atomic_open,
    atomic_path,
    read_demonstrations,
    read_leader_stream,
    read_npz,
    write_demonstrations,
    write_leader_stream_csv,
    write_npz,
)

# a warning is a second line on the user's stderr: none may escape
pytestmark = pytest.mark.filterwarnings("error::RuntimeWarning")

REPO = Path(__file__).resolve().parents[1]
ARMS = ("leader", "follower")
POSE_COLUMNS = [f"{a}.{c}" for a in ARMS for c in POSE_CHANNELS]
LEADER_COLUMNS = [f"leader.{c}" for c in POSE_CHANNELS]

# --------------------------------------------------------------------------------------
# valid files to break


def synthetic_set(lengths=(12, 14, 13)):
    """Three short, smooth demonstrations of different lengths (unit quaternions, a grasper)."""
    demos = []
    for j, n in enumerate(lengths):
        s = np.linspace(0.0, 1.0, n)
        t = 0.5 * j + 0.01 * np.arange(n)
        arms = {}
        for k, name in enumerate(ARMS):
            position = np.stack([0.1 * s + 0.01 * j, 0.05 * np.sin(3 * s + k), 0.02 * s**2], axis=1)
            half = 0.4 * s + 0.1 * j + 0.2 * k
            q = np.stack([np.cos(half), 0.6 * np.sin(half), 0.8 * np.sin(half), 0 * s], axis=1)
            scalars = {"grasper": 1.0 - 0.5 * s} if name == "follower" else {}
            arms[name] = ArmTrajectory(np.concatenate([position, q], axis=1), scalars)
        demos.append(Demonstration(f"demo-{j}", t, arms))
    return DemonstrationSet(demos, min_samples=1)  # short ones too: the reader is what checks


def demos_file(tmp_path, lengths=(12, 14, 13), name="demos.csv"):
    """A valid demonstrations CSV and its lines (no line ends)."""
    path = tmp_path / name
    write_demonstrations(path, synthetic_set(lengths))
    return path, path.read_text().splitlines()


def leader_file(tmp_path, n=10, name="leader.csv"):
    """A valid leader-stream CSV and its lines."""
    s = np.linspace(0.0, 1.0, n)
    half = 0.3 * s
    states = np.stack([0.1 * s, 0.02 * s, 0 * s, np.cos(half), np.sin(half), 0 * s, 0 * s], axis=1)
    path = tmp_path / name
    write_leader_stream_csv(path, 0.002 * np.arange(n), states)
    return path, path.read_text().splitlines()


VALID = {"demos": demos_file, "leader": leader_file}
READ = {"demos": read_demonstrations, "leader": read_leader_stream}
FIRST_DATA_COLUMN = {"demos": "demo", "leader": "t"}


def write_lines(path, lines, end="\n"):
    with open(path, "w", newline="") as f:
        f.write(end.join(lines) + end)
    return path


def set_cell(lines, line, column, value):
    """Replace the cell of ``column`` on editor line ``line`` (header = 1)."""
    header = lines[0].split(",")
    cells = lines[line - 1].split(",")
    cells[header.index(column)] = value
    lines[line - 1] = ",".join(cells)
    return lines


def cell(lines, line, column):
    return float(lines[line - 1].split(",")[lines[0].split(",").index(column)])


def expect_error(read, path, line, column, *words, **options):
    """Assert ``read(path)`` raises one InputError at exactly (file, line, column) saying ``words``."""
    with pytest.raises(InputError) as info:
        read(path, **options)
    e = info.value
    assert (e.file, e.line, e.column) == (str(path), line, column), str(e)
    text = str(e)
    assert "\n" not in text and "\r" not in text
    where = str(path) + ("" if line is None else f":{line}") + ": " + ("" if column is None else f"column {column}: ")
    assert text == where + e.message
    for w in words:
        assert w.lower() in e.message.lower(), f"{w!r} not in {e.message!r}"
    # numbers in messages are plain numbers, not NumPy reprs
    assert "np." not in e.message, e.message
    return e


def assert_same_set(a, b):
    assert a.labels == b.labels
    for da, db in zip(a, b):
        assert np.array_equal(da.t, db.t)
        for arm in ARMS:
            assert np.array_equal(da.arms[arm].pose, db.arms[arm].pose)
            assert da.arms[arm].scalars.keys() == db.arms[arm].scalars.keys()
            for k in da.arms[arm].scalars:
                assert np.array_equal(da.arms[arm].scalars[k], db.arms[arm].scalars[k])


# --------------------------------------------------------------------------------------
# both readers: the file as a whole


@pytest.fixture(params=["demos", "leader"])
def kind(request):
    return request.param


def test_missing_file(kind, tmp_path):
    path = tmp_path / "nope.csv"
    expect_error(READ[kind], path, None, None, "no such file")


def test_folder_instead_of_a_file(kind, tmp_path):
    folder = tmp_path / "a-folder.csv"
    folder.mkdir()
    expect_error(READ[kind], folder, None, None, "folder")


def test_folder_given_as_csv(tmp_path):
    folder = tmp_path / "recordings"
    folder.mkdir()
    expect_error(read_demonstrations, folder, None, None, "is a folder, not a CSV file", format="csv")


@pytest.mark.parametrize("content", [b"", b"   \n\t\n  \n", b"\n\n\n", b'""\n', b",,,\n , \n"], ids=repr)
def test_empty_file(kind, tmp_path, content):
    path = tmp_path / "empty.csv"
    path.write_bytes(content)
    expect_error(READ[kind], path, None, None, "empty")


@pytest.mark.parametrize("blank_after", [0, 3])
def test_header_only(kind, tmp_path, blank_after):
    path, lines = VALID[kind](tmp_path)
    write_lines(path, lines[:1] + [""] * blank_after)
    expect_error(READ[kind], path, 1, None, "no data rows")


@pytest.mark.parametrize(("sep", "word"), [(";", "semicolon"), ("\t", "tab"), ("|", "'|'")])
def test_wrong_delimiter(kind, tmp_path, sep, word):
    path, lines = VALID[kind](tmp_path)
    write_lines(path, [line.replace(",", sep) for line in lines])
    expect_error(READ[kind], path, 1, None, "not comma-separated", word)


def test_wrong_delimiter_in_data_rows_only(kind, tmp_path):
    path, lines = VALID[kind](tmp_path)
    lines[3] = lines[3].replace(",", ";")
    expect_error(READ[kind], write_lines(path, lines), 4, None, "row has 1 cell,", "';'")


def test_utf8_bom_is_accepted(kind, tmp_path):
    path, lines = VALID[kind](tmp_path)
    plain = READ[kind](path)
    bom = tmp_path / "bom.csv"
    bom.write_bytes(b"\xef\xbb\xbf" + path.read_bytes())
    with_bom = READ[kind](bom)
    if kind == "demos":
        assert_same_set(plain, with_bom)
    else:
        assert np.array_equal(plain.t, with_bom.t) and np.array_equal(plain.states, with_bom.states)


def test_utf8_bom_keeps_lines_and_first_column(kind, tmp_path):
    # the byte-order mark must not become part of the first column's name
    path, lines = VALID[kind](tmp_path)
    column = FIRST_DATA_COLUMN[kind]
    assert lines[0].startswith(column + ",")
    set_cell(lines, 4, column, "")
    path.write_bytes(b"\xef\xbb\xbf" + "\r\n".join(lines).encode() + b"\r\n")
    expect_error(READ[kind], path, 4, column, "empty")


@pytest.mark.parametrize("encoding", ["utf-16", "utf-16-le", "utf-16-be", "utf-32"])
def test_utf16_is_refused(kind, tmp_path, encoding):
    path, _ = VALID[kind](tmp_path)
    path.write_bytes(path.read_text().encode(encoding))
    expect_error(READ[kind], path, None, None, encoding[:6].upper(), "UTF-8")


def test_non_utf8_byte_in_a_cell(kind, tmp_path):
    path, lines = VALID[kind](tmp_path)
    column = FIRST_DATA_COLUMN[kind]
    header = lines[0].split(",")
    data = [line.encode() for line in lines]
    cells = data[4].split(b",")
    cells[header.index(column)] = b"caf\xe9"  # Latin-1, as an old spreadsheet writes it
    data[4] = b",".join(cells)
    path.write_bytes(b"\n".join(data) + b"\n")
    expect_error(READ[kind], path, 5, column, "0xe9", "not UTF-8")


def test_non_utf8_byte_in_the_header(kind, tmp_path):
    path, lines = VALID[kind](tmp_path)
    path.write_bytes(b"\xe9" + "\n".join(lines).encode() + b"\n")
    expect_error(READ[kind], path, 1, None, "0xe9", "not UTF-8")


def test_nul_bytes(kind, tmp_path):
    path, lines = VALID[kind](tmp_path)
    path.write_bytes(b"\x00\x01\x02binary" + path.read_bytes())
    expect_error(READ[kind], path, None, None, "not a text file")


def test_duplicate_column_names(kind, tmp_path):
    path, lines = VALID[kind](tmp_path)
    lines = [lines[0] + ",leader.y"] + [line + ",0.5" for line in lines[1:]]
    expect_error(READ[kind], write_lines(path, lines), 1, "leader.y", "twice")


def test_short_row(kind, tmp_path):
    path, lines = VALID[kind](tmp_path)
    header = lines[0].split(",")
    lines[5] = lines[5].rsplit(",", 1)[0]
    expect_error(READ[kind], write_lines(path, lines), 6, header[-1], f"{len(header) - 1} cells", f"{len(header)}")


def test_long_row(kind, tmp_path):
    path, lines = VALID[kind](tmp_path)
    header = lines[0].split(",")
    lines[6] += ",0.25"
    expect_error(READ[kind], write_lines(path, lines), 7, None, f"{len(header) + 1} cells", f"{len(header)}")


def test_unclosed_quote_names_the_line_it_opens_on(kind, tmp_path):
    path, lines = VALID[kind](tmp_path)
    column = "leader.y"
    set_cell(lines, 4, column, '"' + lines[3].split(",")[lines[0].split(",").index(column)])
    expect_error(READ[kind], write_lines(path, lines), 4, None, "quote")


def test_text_after_a_closing_quote(kind, tmp_path):
    path, lines = VALID[kind](tmp_path)
    set_cell(lines, 5, "leader.z", '"0.1"2')
    expect_error(READ[kind], write_lines(path, lines), 5, None, "quote")


@pytest.mark.parametrize("value", ["abc", "0.1.2", "1_000", "0x10", "1,5", "\u0661\u0662", "\uff11.5"], ids=ascii)
def test_non_numeric_cell(kind, tmp_path, value):
    path, lines = VALID[kind](tmp_path)
    set_cell(lines, 6, "leader.y", f'"{value}"' if "," in value else value)
    expect_error(READ[kind], write_lines(path, lines), 6, "leader.y", repr(value), "not a number")


def test_quoted_cells_are_read(kind, tmp_path):
    path, lines = VALID[kind](tmp_path)
    quoted = tmp_path / "quoted.csv"
    with open(quoted, "w", newline="") as f:
        w = csv.writer(f, quoting=csv.QUOTE_ALL)
        for line in lines:
            w.writerow(line.split(","))
    assert '"leader.x"' in quoted.read_text()
    a, b = READ[kind](path), READ[kind](quoted)
    if kind == "demos":
        assert_same_set(a, b)
    else:
        assert np.array_equal(a.states, b.states)


@pytest.mark.parametrize("end", ["\r\n", "\r"], ids=["windows", "old-mac"])
def test_other_line_ends_are_read(kind, tmp_path, end):
    path, lines = VALID[kind](tmp_path)
    other = write_lines(tmp_path / "crlf.csv", lines, end=end)
    a, b = READ[kind](path), READ[kind](other)
    if kind == "demos":
        assert_same_set(a, b)
    else:
        assert np.array_equal(a.states, b.states) and np.array_equal(a.lines, b.lines)


def test_windows_line_ends_keep_line_numbers(kind, tmp_path):
    path, lines = VALID[kind](tmp_path)
    set_cell(lines, 8, "leader.x", "oops")
    expect_error(READ[kind], write_lines(path, lines, end="\r\n"), 8, "leader.x", "'oops'")


def test_blank_lines_are_skipped_but_counted(kind, tmp_path):
    path, lines = VALID[kind](tmp_path)
    a = READ[kind](path)
    padded = lines[:3] + ["", "   "] + lines[3:] + ["", "", "  ", ""]
    b = READ[kind](write_lines(tmp_path / "padded.csv", padded))
    if kind == "demos":
        assert_same_set(a, b)
    else:
        assert np.array_equal(a.states, b.states)
        assert list(b.lines) == [2, 3] + list(range(6, len(lines) + 3))
    set_cell(padded, 7, "leader.x", "oops")  # after the two blank lines
    expect_error(READ[kind], write_lines(path, padded), 7, "leader.x", "'oops'")


def test_extra_columns_are_ignored(kind, tmp_path):
    path, lines = VALID[kind](tmp_path)
    a = READ[kind](path)
    extra = ["note," + lines[0]] + [f"free text {i}," + line for i, line in enumerate(lines[1:])]
    b = READ[kind](write_lines(tmp_path / "extra.csv", extra))
    if kind == "demos":
        assert_same_set(a, b)
    else:
        assert np.array_equal(a.states, b.states)


# --------------------------------------------------------------------------------------
# demonstrations: columns and cells


@pytest.mark.parametrize("column", ["demo", "t", *POSE_COLUMNS])
def test_demos_missing_column(tmp_path, column):
    path, lines = demos_file(tmp_path)
    header = lines[0].split(",")
    drop = header.index(column)
    lines = [",".join(c for i, c in enumerate(line.split(",")) if i != drop) for line in lines]
    expect_error(read_demonstrations, write_lines(path, lines), 1, column, "missing column")


def test_demos_unknown_arm(tmp_path):
    path, _ = demos_file(tmp_path)
    task = Task(leaders=("leader",), followers=("psm2",))
    e = expect_error(read_demonstrations, path, 1, "psm2.x", "no columns for arm 'psm2'", "follower, leader", task=task)
    assert "leader" in e.message


def test_demos_other_arm_names(tmp_path):
    path, lines = demos_file(tmp_path)
    write_lines(path, [line.replace("leader.", "psm1.").replace("follower.", "ecm.") for line in lines])
    demos = read_demonstrations(path, task=Task("psm1", "ecm"))
    assert demos.task.arms == ("psm1", "ecm") and demos.scalar_channels("ecm") == ["grasper"]


@pytest.mark.parametrize("column", ["leader.x", "follower.qz", "follower.grasper", "t"])
@pytest.mark.parametrize("value", ["nan", "NaN", "inf", "-inf", "1e400"])
def test_demos_non_finite_cell(tmp_path, column, value):
    path, lines = demos_file(tmp_path)
    set_cell(lines, 9, column, value)
    expect_error(read_demonstrations, write_lines(path, lines), 9, column, "not a finite number")


@pytest.mark.parametrize("column", ["leader.x", "follower.z"])
@pytest.mark.parametrize("value", ["1e200", "-2e6"])
def test_demos_position_beyond_any_workspace(tmp_path, column, value):
    # finite, but no position in metres: a unit error or damage, and squaring it would overflow
    path, lines = demos_file(tmp_path)
    set_cell(lines, 9, column, value)
    expect_error(read_demonstrations, write_lines(path, lines), 9, column, "no position in metres", "1e+06 m")


@pytest.mark.parametrize("column", ["t", "leader.qw", "follower.grasper"])
def test_demos_empty_cell(tmp_path, column):
    path, lines = demos_file(tmp_path)
    set_cell(lines, 10, column, "")
    expect_error(read_demonstrations, write_lines(path, lines), 10, column, "empty cell")


def test_demos_duplicate_time(tmp_path):
    path, lines = demos_file(tmp_path)
    set_cell(lines, 5, "t", lines[3].split(",")[1])
    e = expect_error(read_demonstrations, write_lines(path, lines), 5, "t", "repeats", "increase strictly")
    assert repr(cell(lines, 5, "t")) in e.message


def test_demos_decreasing_time(tmp_path):
    path, lines = demos_file(tmp_path)
    set_cell(lines, 6, "t", "0.001")
    e = expect_error(read_demonstrations, write_lines(path, lines), 6, "t", "goes back", "increase strictly")
    assert "0.001" in e.message and repr(cell(lines, 5, "t")) in e.message


def test_demos_time_going_back_inside_the_second_demo(tmp_path):
    # demo-1 occupies lines 14..27; its fifth row goes back to before its fourth
    path, lines = demos_file(tmp_path)
    set_cell(lines, 18, "t", repr(cell(lines, 16, "t")))
    expect_error(read_demonstrations, write_lines(path, lines), 18, "t", "goes back")


@pytest.mark.parametrize("arm", ARMS)
def test_demos_zero_norm_quaternion(tmp_path, arm):
    path, lines = demos_file(tmp_path)
    for c in ("qw", "qx", "qy", "qz"):
        set_cell(lines, 7, f"{arm}.{c}", "0")
    expect_error(read_demonstrations, write_lines(path, lines), 7, f"{arm}.qw", "zero")


@pytest.mark.parametrize("scale", [1.5, 0.9, 1.002])
def test_demos_far_from_unit_quaternion(tmp_path, scale):
    path, lines = demos_file(tmp_path)
    for c in ("qw", "qx", "qy", "qz"):
        set_cell(lines, 8, f"follower.{c}", repr(cell(lines, 8, f"follower.{c}") * scale))
    expect_error(read_demonstrations, write_lines(path, lines), 8, "follower.qw", "norm", "not unit")


def test_demos_unnormalized_quaternion_hints_at_the_order(tmp_path):
    path, lines = demos_file(tmp_path)
    for c in ("qw", "qx", "qy", "qz"):
        set_cell(lines, 8, f"leader.{c}", "1")
    expect_error(read_demonstrations, write_lines(path, lines), 8, "leader.qw", "norm 2", "w, x, y, z")


@pytest.mark.parametrize("scale", [1 + 9e-4, 1 - 9e-4, 1 + 1e-9])
def test_demos_near_unit_quaternion_is_normalized(tmp_path, scale):
    path, lines = demos_file(tmp_path)
    exact = read_demonstrations(path)
    for c in ("qw", "qx", "qy", "qz"):
        set_cell(lines, 3, f"leader.{c}", repr(cell(lines, 3, f"leader.{c}") * scale))
    demos = read_demonstrations(write_lines(path, lines))
    q = demos[0].arms["leader"].orientation
    assert np.allclose(np.linalg.norm(q, axis=1), 1.0, rtol=0, atol=1e-15)
    assert np.allclose(q[1], exact[0].arms["leader"].orientation[1], rtol=0, atol=1e-15)
    # the other rows are kept bit for bit
    assert np.array_equal(np.delete(q, 1, axis=0), np.delete(exact[0].arms["leader"].orientation, 1, axis=0))


def test_demos_sign_flips_are_made_continuous(tmp_path):
    path, lines = demos_file(tmp_path)
    for line in (4, 5, 9):
        for c in ("qw", "qx", "qy", "qz"):
            set_cell(lines, line, f"leader.{c}", repr(-cell(lines, line, f"leader.{c}")))
    q = read_demonstrations(write_lines(path, lines))[0].arms["leader"].orientation
    assert np.all(np.sum(q[1:] * q[:-1], axis=1) > 0)


def test_demos_too_short_to_fit(tmp_path):
    # demo-1 has 5 rows, on lines 14..18
    path, _ = demos_file(tmp_path, lengths=(12, 5, 13))
    expect_error(read_demonstrations, path, 14, "demo", "'demo-1'", "5 samples", "10")
    assert len(read_demonstrations(path, min_samples=5)) == 3


def test_demos_empty_label(tmp_path):
    path, lines = demos_file(tmp_path)
    set_cell(lines, 11, "demo", "  ")
    expect_error(read_demonstrations, write_lines(path, lines), 11, "demo", "empty demo label")


def test_demos_channel_missing_in_one_demo(tmp_path):
    # demo-1 (lines 14..27) was recorded without a grasper: its cells are empty
    path, lines = demos_file(tmp_path)
    for line in range(14, 28):
        set_cell(lines, line, "follower.grasper", "")
    expect_error(read_demonstrations, write_lines(path, lines), 14, "follower.grasper", "empty cell")


def test_demos_interleaved_but_each_sorted_are_accepted(tmp_path):
    path, lines = demos_file(tmp_path)
    contiguous = read_demonstrations(path)
    rows = lines[1:]
    # deal the rows out round-robin over the demos, keeping each demo's order
    by_demo = {}
    for row in rows:
        by_demo.setdefault(row.split(",")[0], []).append(row)
    dealt = []
    while any(by_demo.values()):
        for rest in by_demo.values():
            if rest:
                dealt.append(rest.pop(0))
    assert dealt != rows
    interleaved = read_demonstrations(write_lines(tmp_path / "interleaved.csv", [lines[0], *dealt]))
    assert_same_set(contiguous, interleaved)
    # every sample remembers the line it came from
    for d in interleaved:
        for i, line in enumerate(d.lines):
            assert dealt[line - 2].split(",")[0] == d.label
            assert float(dealt[line - 2].split(",")[1]) == d.t[i]


def test_demos_interleaved_error_names_the_right_line(tmp_path):
    path, lines = demos_file(tmp_path)
    header, rows = lines[0], lines[1:]
    rows = rows[::2] + rows[1::2]  # every demo's odd rows now come after its even ones: time goes back
    write_lines(path, [header, *rows])
    with pytest.raises(InputError) as info:
        read_demonstrations(path)
    e = info.value
    assert e.column == "t" and "goes back" in e.message
    # the reported line holds a time earlier than some line before it of the same demo
    bad = [header, *rows][e.line - 1].split(",")
    earlier = [r.split(",") for r in [header, *rows][1 : e.line - 1]]
    assert any(r[0] == bad[0] and float(r[1]) > float(bad[1]) for r in earlier)


def test_demos_labels_with_commas_and_spaces(tmp_path):
    path, lines = demos_file(tmp_path)
    lines = [lines[0]] + [line.replace("demo-1,", '"ring 2, left to right",', 1) for line in lines[1:]]
    demos = read_demonstrations(write_lines(path, lines))
    assert demos.labels == ["demo-0", "ring 2, left to right", "demo-2"]


# --------------------------------------------------------------------------------------
# leader streams: columns and cells


@pytest.mark.parametrize("column", ["t", *LEADER_COLUMNS])
def test_leader_missing_column(tmp_path, column):
    path, lines = leader_file(tmp_path)
    drop = lines[0].split(",").index(column)
    lines = [",".join(c for i, c in enumerate(line.split(",")) if i != drop) for line in lines]
    expect_error(read_leader_stream, write_lines(path, lines), 1, column, "missing column")


def test_leader_unknown_arm(tmp_path):
    path, _ = leader_file(tmp_path)
    expect_error(read_leader_stream, path, 1, "psm1.x", "no columns for arm 'psm1'", leaders=("psm1",))


def test_leader_two_leaders(tmp_path):
    path, lines = leader_file(tmp_path)
    lines = [lines[0] + "," + lines[0].split(",", 1)[1].replace("leader.", "psm2.")] + [
        line + "," + line.split(",", 1)[1] for line in lines[1:]
    ]
    s = read_leader_stream(write_lines(path, lines), leaders=("leader", "psm2"))
    assert s.states.shape == (len(lines) - 1, 14) and np.array_equal(s.states[:, :7], s.states[:, 7:])


@pytest.mark.parametrize("value", ["nan", "NaN", "", "inf", "-inf", "NA", "1e400"], ids=repr)
def test_leader_missing_reading_is_kept_as_nan(tmp_path, value):
    path, lines = leader_file(tmp_path)
    good = read_leader_stream(path)
    set_cell(lines, 4, "leader.y", value)
    s = read_leader_stream(write_lines(path, lines))
    assert np.isnan(s.states[2, 1])
    assert np.array_equal(np.delete(s.states.ravel(), 2 * 7 + 1), np.delete(good.states.ravel(), 2 * 7 + 1))


def test_leader_missing_quaternion_is_kept_as_nan(tmp_path):
    path, lines = leader_file(tmp_path)
    for c in ("qw", "qx", "qy", "qz"):
        set_cell(lines, 5, f"leader.{c}", "")
    s = read_leader_stream(write_lines(path, lines))
    assert np.isnan(s.states[3, 3:]).all() and np.isfinite(s.states[3, :3]).all()


@pytest.mark.parametrize("value", ["nan", "", "inf", "NA"], ids=repr)
def test_leader_time_must_be_a_number(tmp_path, value):
    path, lines = leader_file(tmp_path)
    set_cell(lines, 3, "t", value)
    expect_error(read_leader_stream, write_lines(path, lines), 3, "t")


@pytest.mark.parametrize("value", ["0.0", "-1.0", "0.002"])
def test_leader_time_going_back_or_repeating_is_kept(tmp_path, value):
    # the online controller ignores such ticks and counts them; the reader keeps file order
    path, lines = leader_file(tmp_path)
    set_cell(lines, 6, "t", value)
    s = read_leader_stream(write_lines(path, lines))
    assert s.t[4] == float(value) and list(s.lines) == list(range(2, len(lines) + 1))


def test_leader_zero_norm_quaternion_is_a_missing_reading(tmp_path):
    # a tracker's zeros on dropout: missing, as step() and the bag reader take them (the file was refused)
    path, lines = leader_file(tmp_path)
    good = read_leader_stream(path)
    for c in ("x", "y", "z", "qw", "qx", "qy", "qz"):
        set_cell(lines, 7, f"leader.{c}", "0")
    s = read_leader_stream(write_lines(path, lines))
    assert np.isnan(s.states[5]).all()
    assert np.array_equal(np.delete(s.states, 5, axis=0), np.delete(good.states, 5, axis=0))


def test_leader_zero_quaternions_throughout_are_a_column_mistake(tmp_path):
    path, lines = leader_file(tmp_path)
    for row in range(2, len(lines) + 1):
        for c in ("qw", "qx", "qy", "qz"):
            set_cell(lines, row, f"leader.{c}", "0")
    expect_error(read_leader_stream, write_lines(path, lines), 2, "leader.qw", "zero", "missing reading")


@pytest.mark.filterwarnings("error::RuntimeWarning")
def test_leader_position_beyond_any_workspace(tmp_path):
    path, lines = leader_file(tmp_path)
    set_cell(lines, 6, "leader.y", "1e300")
    expect_error(read_leader_stream, write_lines(path, lines), 6, "leader.y", "no position in metres")


def test_leader_far_from_unit_quaternion(tmp_path):
    path, lines = leader_file(tmp_path)
    set_cell(lines, 9, "leader.qw", "2")
    expect_error(read_leader_stream, write_lines(path, lines), 9, "leader.qw", "norm", "not unit")


def test_leader_near_unit_quaternion_is_normalized(tmp_path):
    path, lines = leader_file(tmp_path)
    good = read_leader_stream(path)
    for c in ("qw", "qx", "qy", "qz"):
        set_cell(lines, 4, f"leader.{c}", repr(cell(lines, 4, f"leader.{c}") * (1 + 8e-4)))
    s = read_leader_stream(write_lines(path, lines))
    assert np.allclose(s.states, good.states, rtol=0, atol=1e-15)
    assert np.array_equal(np.delete(s.states, 2, axis=0), np.delete(good.states, 2, axis=0))


# --------------------------------------------------------------------------------------
# the command line: one line on stderr, non-zero exit, no traceback, no output file
#
# `coarm fit` is not built yet; until it is, the harness drives the real `coarm.cli.main`
# with a `convert` command (read demonstrations, write them back) registered in the child
# process, so the whole path — reader error -> CoarmError -> one stderr line, exit 1,
# no output — is exercised end to end. For `coarm fit`, call
# `run_coarm(["fit", str(bad), "-o", str(out)])` and `assert_fails_cleanly(r, out)`.

_CONVERT = """
import sys
from coarm import cli, io

def add_arguments(p):
    p.add_argument("demos")
    p.add_argument("-o", "--output", required=True)

def run(args):
    io.write_demonstrations(args.output, io.read_demonstrations(args.demos))

cli.COMMANDS["convert"] = ("read demonstrations and write them back", add_arguments, run)
sys.exit(cli.main(sys.argv[1:]))
"""


def run_coarm(args, launcher=("-m", "coarm")):
    """Run ``python -m coarm ARGS`` (or another launcher) from this checkout; return the CompletedProcess."""
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(REPO / "src"), *filter(None, [env.get("PYTHONPATH")])])
    return subprocess.run(
        [sys.executable, *launcher, *map(str, args)], capture_output=True, text=True, env=env, timeout=120
    )


def assert_fails_cleanly(result, *outputs):
    """Non-zero exit, exactly one line on stderr, no traceback, no output file and no temp file left."""
    assert result.returncode != 0, result
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1, result.stderr
    assert "Traceback" not in result.stderr
    for out in outputs:
        out = Path(out)
        assert not out.exists(), f"{out} was left behind"
        assert not [p for p in out.parent.glob(f".{out.name}.*")], "a temporary file was left behind"
    return lines[0]


def convert(*args):
    return run_coarm(["convert", *args], launcher=("-c", _CONVERT))


def test_cli_harness_runs_the_installed_command_line():
    r = run_coarm(["--version"])
    assert r.returncode == 0 and r.stdout.startswith("coarm "), r.stderr


def test_cli_harness_passes_a_good_file(tmp_path):
    path, _ = demos_file(tmp_path)
    out = tmp_path / "copy.csv"
    r = convert(path, "-o", out)
    assert r.returncode == 0, r.stderr
    assert_same_set(read_demonstrations(path), read_demonstrations(out))


def test_cli_bad_cell_is_one_line(tmp_path):
    path, lines = demos_file(tmp_path)
    set_cell(lines, 7, "leader.qx", "nan")
    out = tmp_path / "copy.csv"
    line = assert_fails_cleanly(convert(write_lines(path, lines), "-o", out), out)
    assert line.startswith("coarm convert: error: ") and f"{path}:7: column leader.qx: " in line


@pytest.mark.parametrize(
    "damage",
    ["missing", "empty", "utf16", "semicolon", "short-demo", "folder"],
)
def test_cli_file_level_errors_are_one_line(tmp_path, damage):
    path, lines = demos_file(tmp_path, lengths=(12, 5, 13) if damage == "short-demo" else (12, 14, 13))
    if damage == "missing":
        path = tmp_path / "missing.csv"
    elif damage == "empty":
        path.write_bytes(b"")
    elif damage == "utf16":
        path.write_bytes(path.read_text().encode("utf-16"))
    elif damage == "semicolon":
        write_lines(path, [line.replace(",", ";") for line in lines])
    elif damage == "folder":
        path = tmp_path / "folder"
        path.mkdir()
    out = tmp_path / "copy.csv"
    line = assert_fails_cleanly(convert(path, "-o", out), out)
    assert str(path) in line


def test_cli_bad_input_leaves_an_existing_output_untouched(tmp_path):
    path, lines = demos_file(tmp_path)
    out = tmp_path / "copy.csv"
    out.write_text("precious\n")
    set_cell(lines, 3, "t", "later")
    r = convert(write_lines(path, lines), "-o", out)
    assert r.returncode != 0 and len(r.stderr.strip().splitlines()) == 1 and "Traceback" not in r.stderr
    assert out.read_text() == "precious\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["copy.csv", "demos.csv"]


def test_cli_output_into_a_missing_folder(tmp_path):
    path, _ = demos_file(tmp_path)
    out = tmp_path / "no-such-folder" / "copy.csv"
    line = assert_fails_cleanly(convert(path, "-o", out), out)
    assert "does not exist" in line and str(out) in line


def test_cli_debug_shows_the_traceback(tmp_path):
    out = tmp_path / "copy.csv"
    r = run_coarm(["--debug", "convert", tmp_path / "missing.csv", "-o", out], launcher=("-c", _CONVERT))
    assert r.returncode != 0 and "Traceback" in r.stderr and "InputError" in r.stderr and not out.exists()


# --------------------------------------------------------------------------------------
# model files: read_npz


def _model_arrays():
    return {
        "format_version": np.array(1),
        "means": np.linspace(0, 1, 21).reshape(3, 7),
        "index": np.arange(12, dtype=np.int64),
        "labels": np.array(["demo-0", "demo-1"]),
        "big_endian": np.arange(4, dtype=">i4"),
    }


@pytest.fixture
def model(tmp_path):
    path = tmp_path / "model.npz"
    write_npz(path, _model_arrays())
    return path


def expect_model_error(path, *words):
    with pytest.raises(ModelFileError) as info:
        read_npz(path)
    text = str(info.value)
    assert text.startswith(f"{path}: ") and "\n" not in text
    for w in words:
        assert w.lower() in text.lower(), f"{w!r} not in {text!r}"
    return text


def _npy(header, data=b"", version=(1, 0)):
    """A .npy member with a hand-written header dict (or raw header text)."""
    buf = io.BytesIO()
    if isinstance(header, dict):
        if version == (1, 0):
            np.lib.format.write_array_header_1_0(buf, header)
        else:
            np.lib.format.write_array_header_2_0(buf, header)
    else:
        text = header.encode("latin1")
        text += b" " * (-(len(text) + 11) % 64) + b"\n"
        buf.write(b"\x93NUMPY\x01\x00" + len(text).to_bytes(2, "little") + text)
    return buf.getvalue() + data


def _zip(path, members, compression=zipfile.ZIP_STORED):
    with zipfile.ZipFile(path, "w", compression=compression) as z:
        for name, data in members:
            z.writestr(name, data)
    return path


def test_model_round_trip(model):
    back = read_npz(model)
    want = _model_arrays()
    assert sorted(back) == sorted(want)
    for k, v in want.items():
        assert back[k].dtype == v.dtype and np.array_equal(back[k], v)
    assert all(a.flags.writeable for a in back.values())


def test_model_missing_and_folder(tmp_path):
    expect_model_error(tmp_path / "missing.npz", "no such file")
    (tmp_path / "dir.npz").mkdir()
    expect_model_error(tmp_path / "dir.npz", "folder")


def test_model_empty_file(tmp_path):
    path = tmp_path / "empty.npz"
    path.write_bytes(b"")
    expect_model_error(path, "empty")


@pytest.mark.parametrize("keep", [1, 2, 4, 30, 64, 0.25, 0.5, 0.75, 0.9, -22, -1])
def test_model_truncated(model, keep):
    raw = model.read_bytes()
    n = int(keep * len(raw)) if isinstance(keep, float) else keep % len(raw)
    model.write_bytes(raw[:n])
    expect_model_error(model, "not a coarm model file")


@pytest.mark.parametrize("seed", range(8))
def test_model_random_bytes(tmp_path, seed):
    rng = np.random.default_rng(seed)
    path = tmp_path / "random.npz"
    path.write_bytes(rng.integers(0, 256, int(rng.integers(1, 4000)), dtype=np.uint8).tobytes())
    text = expect_model_error(path, "not a coarm model file")
    assert "allow_pickle" not in text  # never advise loading it unsafely


def test_model_random_bytes_after_a_zip_signature(tmp_path):
    path = tmp_path / "random.npz"
    path.write_bytes(b"PK\x03\x04" + np.random.default_rng(0).integers(0, 256, 500, dtype=np.uint8).tobytes())
    expect_model_error(path, "not a coarm model file")


def test_model_plain_npy(tmp_path):
    path = tmp_path / "single.npz"
    with open(path, "wb") as f:
        np.save(f, np.arange(5.0))
    expect_model_error(path, "single .npy array")


def test_model_non_npy_member(tmp_path):
    good = _npy({"descr": "<f8", "fortran_order": False, "shape": (2,)}, np.zeros(2).tobytes())
    path = _zip(tmp_path / "m.npz", [("a.npy", good), ("notes.txt", b"hello")])
    expect_model_error(path, "'notes.txt'", "not a .npy array")


def test_model_member_without_npy_magic(tmp_path):
    path = _zip(tmp_path / "m.npz", [("a.npy", b"this is not an array")])
    expect_model_error(path, "'a'", "not a .npy array")


def test_model_duplicate_member(tmp_path):
    good = _npy({"descr": "<f8", "fortran_order": False, "shape": (1,)}, np.zeros(1).tobytes())
    with pytest.warns(UserWarning, match="Duplicate name"):
        path = _zip(tmp_path / "m.npz", [("a.npy", good), ("a.npy", good)])
    expect_model_error(path, "'a'", "twice")


class _Payload:
    """Unpickling this creates a file: proof that code ran."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))


def test_model_object_array_is_never_unpickled(tmp_path):
    marker = tmp_path / "code-ran"
    path = tmp_path / "evil.npz"
    with open(path, "wb") as f:
        np.savez(f, means=np.zeros(3), evil=np.array([_Payload(marker), 1], dtype=object))
    expect_model_error(path, "'evil'", "Python objects", "never unpickles")
    assert not marker.exists()
    # the payload is live: numpy with pickles allowed does run it
    with np.load(path, allow_pickle=True) as data:
        data["evil"]
    assert marker.exists()


def test_model_structured_array_with_an_object_field_is_refused(tmp_path):
    marker = tmp_path / "code-ran"
    path = tmp_path / "evil.npz"
    rec = np.array([(1.0, _Payload(marker))], dtype=[("a", "<f8"), ("b", "O")])
    with open(path, "wb") as f:
        np.savez(f, rec=rec)
    expect_model_error(path, "'rec'", "Python objects")
    assert not marker.exists()


def test_model_plain_pickle_is_never_unpickled(tmp_path):
    marker = tmp_path / "code-ran"
    path = tmp_path / "evil.npz"
    path.write_bytes(pickle.dumps({"model": _Payload(marker)}))
    expect_model_error(path, "pickle")
    assert not marker.exists()
    pickle.loads(path.read_bytes())  # the payload is live
    assert marker.exists()


def test_model_hand_written_header(tmp_path):
    # the control case for the damaged headers below, and a Fortran-order member
    c = _npy("{'descr': '<f8', 'fortran_order': False, 'shape': (2,), }", np.arange(2.0).tobytes())
    f = _npy("{'descr': '<i2', 'fortran_order': True, 'shape': (2, 3), }", np.arange(6, dtype="<i2").tobytes())
    back = read_npz(_zip(tmp_path / "m.npz", [("c.npy", c), ("f.npy", f)]))
    assert np.array_equal(back["c"], [0.0, 1.0])
    assert np.array_equal(back["f"], np.arange(6).reshape(3, 2).T) and back["f"].flags.f_contiguous


@pytest.mark.parametrize(
    "header",
    [
        "{'descr': '<f8', 'fortran_order': False}",
        "{'descr': '<f8', 'shape': (2,)}",
        "{'descr': 'not a dtype', 'fortran_order': False, 'shape': (2,), }",
        "{'descr': '<f8', 'fortran_order': 'maybe', 'shape': (2,), }",
        "{'descr': '<f8', 'fortran_order': False, 'shape': (-2,), }",
        "{'descr': '<f8', 'fortran_order': False, 'shape': 2, }",
        "{'descr': '<f8', 'fortran_order': False, 'shape': (2.0,), }",
        "{'descr': '<f8', 'fortran_order': False, 'shape': (2,), 'extra': 1}",
        "[1, 2, 3]",
        "{'descr': __import__('os').getcwd()}",
        "{{{{",
        "",
    ],
)
def test_model_member_with_bad_header(tmp_path, header):
    path = _zip(tmp_path / "m.npz", [("a.npy", _npy(header, np.arange(2.0).tobytes()))])
    expect_model_error(path, "'a'")


def test_model_unsupported_npy_version(tmp_path):
    data = _npy({"descr": "<f8", "fortran_order": False, "shape": (2,)}, np.zeros(2).tobytes())
    path = _zip(tmp_path / "m.npz", [("a.npy", data[:6] + b"\x09\x00" + data[8:])])
    expect_model_error(path, "'a'", "version")


def test_model_npy_version_2_header(tmp_path):
    data = _npy({"descr": "<i4", "fortran_order": False, "shape": (3,)}, np.arange(3, dtype="<i4").tobytes(), (2, 0))
    path = _zip(tmp_path / "m.npz", [("a.npy", data)])
    assert np.array_equal(read_npz(path)["a"], [0, 1, 2])


@pytest.mark.parametrize("have", [0, 8, 15])
def test_model_member_data_truncated(tmp_path, have):
    data = _npy({"descr": "<f8", "fortran_order": False, "shape": (2,)}, np.arange(2.0).tobytes()[:have])
    path = _zip(tmp_path / "m.npz", [("a.npy", data)])
    expect_model_error(path, "'a'", f"{have} bytes")


def test_model_member_with_trailing_bytes(tmp_path):
    data = _npy({"descr": "<f8", "fortran_order": False, "shape": (2,)}, np.arange(3.0).tobytes())
    path = _zip(tmp_path / "m.npz", [("a.npy", data)])
    expect_model_error(path, "'a'", "24 bytes")


@pytest.mark.parametrize(
    "shape", [(10**9,), (10**12,), (2**62,), (10**10, 10**10), (2**40, 2**40, 2**40), (0, 2**63)], ids=str
)
@pytest.mark.parametrize("compression", [zipfile.ZIP_STORED, zipfile.ZIP_DEFLATED], ids=["stored", "deflated"])
def test_model_huge_declared_shape_allocates_nothing(tmp_path, shape, compression):
    data = _npy({"descr": "<f8", "fortran_order": False, "shape": shape}, b"\x00" * 64)
    path = _zip(tmp_path / "m.npz", [("a.npy", data)], compression)
    tracemalloc.start()
    try:
        expect_model_error(path, "'a'")
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 10_000_000, f"reading a 64-byte member allocated {peak} bytes"


def test_model_corrupt_compressed_member(model):
    raw = bytearray(model.read_bytes())
    with zipfile.ZipFile(model) as z:
        info = z.getinfo("means.npy")
    # the compressed data starts after the local header (30 bytes + name + extra)
    start = info.header_offset + 30 + len(info.filename.encode()) + len(info.extra)
    for k in range(start + 2, start + info.compress_size - 2, 7):
        raw[k] ^= 0x5A
    model.write_bytes(bytes(raw))
    expect_model_error(model, "'means'")


def test_model_bad_crc_in_stored_member(tmp_path):
    path = tmp_path / "m.npz"
    write_npz(path, {"a": np.arange(100.0)}, compress=False)
    raw = bytearray(path.read_bytes())
    k = raw.index(np.float64(50.0).tobytes())
    raw[k] ^= 0x01
    path.write_bytes(bytes(raw))
    expect_model_error(path, "'a'")


def test_model_encrypted_member_is_refused(tmp_path, model):
    raw = bytearray(model.read_bytes())
    # set the "encrypted" flag bit of every central directory entry
    k = raw.find(b"PK\x01\x02")
    while k >= 0:
        raw[k + 8] |= 0x01
        k = raw.find(b"PK\x01\x02", k + 4)
    model.write_bytes(bytes(raw))
    expect_model_error(model, "encrypted")


# --------------------------------------------------------------------------------------
# atomic writes: a failed write leaves nothing behind and never damages the old file


def _listing(folder):
    return sorted(p.name for p in Path(folder).iterdir())


def test_atomic_success(tmp_path):
    out = tmp_path / "out.csv"
    with atomic_open(out) as f:
        f.write("a,b\n")
        assert not out.exists()  # nothing at the destination until the write completes
    assert out.read_text() == "a,b\n" and _listing(tmp_path) == ["out.csv"]


def test_atomic_file_gets_the_usual_permissions(tmp_path):
    plain = tmp_path / "plain.txt"
    plain.write_text("x")
    out = tmp_path / "out.txt"
    with atomic_open(out) as f:
        f.write("x")
    assert (out.stat().st_mode & 0o777) == (plain.stat().st_mode & 0o777)


def test_atomic_replacing_keeps_the_old_files_permissions(tmp_path):
    out = tmp_path / "out.txt"
    out.write_text("old")
    out.chmod(0o640)
    with atomic_open(out) as f:
        f.write("new")
    assert out.read_text() == "new" and (out.stat().st_mode & 0o777) == 0o640


@pytest.mark.parametrize("error", [RuntimeError, InputError, KeyboardInterrupt])
def test_atomic_exception_mid_write_leaves_nothing(tmp_path, error):
    out = tmp_path / "out.csv"
    with pytest.raises(error):
        with atomic_open(out, "w") as f:
            f.write("half a file\n" * 1000)
            raise error("stop")
    assert _listing(tmp_path) == []


@pytest.mark.parametrize("error", [RuntimeError, KeyboardInterrupt])
def test_atomic_failed_write_leaves_the_old_file_untouched(tmp_path, error):
    out = tmp_path / "out.csv"
    out.write_bytes(b"the previous model\n")
    before = out.stat()
    with pytest.raises(error):
        with atomic_open(out, "wb") as f:
            f.write(b"new and incomplete")
            raise error("stop")
    assert out.read_bytes() == b"the previous model\n"
    assert out.stat().st_mtime_ns == before.st_mtime_ns and out.stat().st_ino == before.st_ino
    assert _listing(tmp_path) == ["out.csv"]


def test_atomic_disk_full_is_an_error_naming_the_file(tmp_path):
    out = tmp_path / "out.csv"
    out.write_text("old\n")
    with pytest.raises(InputError) as info:
        with atomic_open(out) as f:
            f.write("x")
            raise OSError(28, "No space left on device")
    assert info.value.file == str(out) and "No space left on device" in info.value.message
    assert out.read_text() == "old\n" and _listing(tmp_path) == ["out.csv"]


def test_atomic_destination_is_a_folder(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    with pytest.raises(InputError) as info:
        with atomic_open(out) as f:
            f.write("x")
    assert info.value.file == str(out) and "is a folder" in info.value.message
    assert _listing(tmp_path) == ["out"] and _listing(out) == []


def test_atomic_rename_failure_is_an_error_naming_the_file(tmp_path, monkeypatch):
    out = tmp_path / "out.csv"
    out.write_text("old\n")

    def refuse(src, dst):
        raise PermissionError(13, "Permission denied")

    monkeypatch.setattr(os, "replace", refuse)
    with pytest.raises(InputError) as info:
        with atomic_open(out) as f:
            f.write("new\n")
    assert info.value.file == str(out) and info.value.message == "cannot write: Permission denied"
    assert out.read_text() == "old\n" and _listing(tmp_path) == ["out.csv"]


def test_atomic_missing_folder(tmp_path):
    out = tmp_path / "missing" / "out.csv"
    for write in (
        lambda: atomic_open(out).__enter__(),
        lambda: write_demonstrations(out, synthetic_set()),
        lambda: write_npz(out, {"a": np.zeros(2)}),
        lambda: write_leader_stream_csv(out, np.zeros(1), np.zeros((1, 7))),
    ):
        with pytest.raises(InputError) as info:
            write()
        assert info.value.file == str(out) and "does not exist" in info.value.message
    assert _listing(tmp_path) == []


def test_atomic_path_cleans_up_after_a_failed_writer(tmp_path):
    out = tmp_path / "model.npz"
    write_npz(out, {"a": np.zeros(2)})
    before = out.read_bytes()
    with pytest.raises(TypeError):
        write_npz(out, {"a": np.ones(3), "z": np.array([object()], dtype=object)})
    assert out.read_bytes() == before and _listing(tmp_path) == ["model.npz"]
    with pytest.raises(ValueError):
        with atomic_path(tmp_path / "other.npz") as tmp:
            Path(tmp).write_bytes(b"partial")
            raise ValueError("stop")
    assert _listing(tmp_path) == ["model.npz"]


def test_atomic_write_of_demonstrations_is_complete(tmp_path):
    out = tmp_path / "demos.csv"
    demos = synthetic_set()
    write_demonstrations(out, demos)
    assert_same_set(demos, read_demonstrations(out))
    assert _listing(tmp_path) == ["demos.csv"]
