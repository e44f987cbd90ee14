import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from coarm import ArmTrajectory, Demonstration, DemonstrationSet, InputError, Task
from coarm.io import read_demonstrations, read_leader_stream, write_demonstrations, write_leader_stream_csv


def _toy_set(n=40, seed=0):
    rng = np.random.default_rng(seed)
    demos = []
    for j in range(3):
        t = np.cumsum(rng.uniform(0.005, 0.02, n))
        arms = {}
        for name in ("leader", "follower"):
            q = rng.normal(size=(n, 4))
            q /= np.linalg.norm(q, axis=1, keepdims=True)
            q[1:] *= np.sign(np.sum(q[1:] * q[:-1], axis=1))[:, None]
            pose = np.concatenate([rng.normal(0, 0.1, (n, 3)), q], axis=1)
            scalars = {"grasper": rng.uniform(0, 1, n)} if name == "follower" else {}
            arms[name] = ArmTrajectory(pose, scalars)
        demos.append(Demonstration(f"d{j}", t, arms))
    return DemonstrationSet(demos)


def test_round_trip_is_exact(tmp_path):
    demos = _toy_set()
    path = tmp_path / "demos.csv"
    write_demonstrations(path, demos)
    back = read_demonstrations(path)
    assert back.labels == demos.labels
    for a, b in zip(demos, back):
        assert np.array_equal(a.t, b.t)
        for arm in ("leader", "follower"):
            assert np.array_equal(a.arms[arm].pose, b.arms[arm].pose)
        assert np.array_equal(a.arms["follower"].scalars["grasper"], b.arms["follower"].scalars["grasper"])


def test_labels_round_trip_with_spaces_commas_quotes_and_non_ascii_letters(tmp_path):
    demos = _toy_set()
    labelled = DemonstrationSet([Demonstration(name, d.t, d.arms) for name, d in
                                 zip(["ring 1", 'say "hi", twice', "Übergabe-ä"], demos)])  # fmt: skip
    write_demonstrations(tmp_path / "demos.csv", labelled)
    assert read_demonstrations(tmp_path / "demos.csv").labels == labelled.labels


@pytest.mark.parametrize("label", ["ring\n1", "ring 1\r", "ring 1 ", " ring", "a\tb", "x\x0c"], ids=ascii)
def test_a_label_the_reader_would_not_give_back_is_refused_and_nothing_written(tmp_path, label):
    # 'ring\n1' was written and then refused by the reader; 'a' and 'a ' read back as one demonstration
    demos = _toy_set()
    labelled = DemonstrationSet([Demonstration(name, d.t, d.arms) for name, d in zip([label, "b", "c"], demos)])
    with pytest.raises(InputError, match="cannot be written to a CSV"):
        write_demonstrations(tmp_path / "demos.csv", labelled)
    assert not (tmp_path / "demos.csv").exists()


def test_nan_cell_names_line_and_column(tmp_path):
    path = tmp_path / "demos.csv"
    write_demonstrations(path, _toy_set())
    lines = path.read_text().splitlines()
    header = lines[0].split(",")
    cells = lines[50].split(",")
    cells[header.index("leader.qx")] = "nan"
    lines[50] = ",".join(cells)
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(InputError) as e:
        read_demonstrations(path)
    assert e.value.line == 51 and e.value.column == "leader.qx"
    assert str(e.value).startswith(f"{path}:51: column leader.qx:")


def test_leader_stream_keeps_missing_samples(tmp_path):
    t = np.arange(5) * 0.002
    states = np.tile([0.1, 0.2, 0.3, 1, 0, 0, 0], (5, 1))
    states[2, 0] = np.nan
    path = tmp_path / "leader.csv"
    write_leader_stream_csv(path, t, states)
    s = read_leader_stream(path)
    assert np.array_equal(s.t, t)
    assert np.isnan(s.states[2, 0]) and np.isfinite(np.delete(s.states, 2, axis=0)).all()


def test_other_arm_names(tmp_path):
    demos = _toy_set()
    path = tmp_path / "demos.csv"
    write_demonstrations(path, demos)
    text = path.read_text().replace("leader.", "psm_right.").replace("follower.", "psm_left.")
    path.write_text(text)
    with pytest.raises(InputError, match="no columns for arm 'leader'"):
        read_demonstrations(path)
    back = read_demonstrations(path, task=Task("psm_right", "psm_left"))
    assert back.task.leaders == ("psm_right",)


def test_epoch_time_stamps_give_the_same_model(tmp_path):
    # Unix-epoch stamps (1.7e9 s) parsed as floats would round every step by up to 2.4e-7 s; read
    # exactly relative to the first stamp they give the model of the same file stamped from zero
    from decimal import Decimal

    from coarm.model import fit
    from coarm.scenarios import peg_transfer

    plain = tmp_path / "plain.csv"
    write_demonstrations(plain, peg_transfer(seed=0))
    lines = plain.read_text().splitlines()
    col = lines[0].split(",").index("t")
    shifted = [lines[0]]
    for line in lines[1:]:
        cells = line.split(",")
        cells[col] = str(Decimal(cells[col]) + Decimal("1700000000.123"))
        shifted.append(",".join(cells))
    epoch = tmp_path / "epoch.csv"
    epoch.write_text("\n".join(shifted) + "\n")
    a, b = read_demonstrations(plain), read_demonstrations(epoch)
    assert float(b[0].t[0]) == 0.0 and np.array_equal(b[0].elapsed, a[0].elapsed)
    ma, mb = fit(a).to_arrays(), fit(b).to_arrays()
    assert ma.keys() == mb.keys()
    for key in ma:
        if ma[key].dtype.kind == "f":
            assert np.array_equal(ma[key], mb[key]), key


def test_follower_output_repeats_epoch_time_stamps_exactly(tmp_path):
    from coarm.io import follower_output_columns, write_follower_output_csv

    t = 1_700_000_000.123 + np.arange(5) * 0.01
    columns = follower_output_columns(("follower",), {"follower": []})
    numbers = np.zeros((5, len(columns) - 1))
    numbers[:, 0] = t
    path = tmp_path / "out.csv"
    write_follower_output_csv(path, columns, numbers, ["a"] * 5)
    back = np.array([float(line.split(",")[0]) for line in path.read_text().splitlines()[1:]])
    assert np.array_equal(back, t)


def test_a_norm_written_at_the_tolerance_is_accepted(tmp_path):
    # 0.999 is 1e-3 off unit, the tolerance, although its float is 1.0000000000000009e-3 away from 1
    from coarm.scenarios import peg_transfer

    path = tmp_path / "demos.csv"
    write_demonstrations(path, peg_transfer(seed=0))
    lines = path.read_text().splitlines()
    header = lines[0].split(",")
    cells = lines[1].split(",")
    for c in ("leader.qw", "leader.qx", "leader.qy", "leader.qz"):
        cells[header.index(c)] = "0" if c != "leader.qw" else "0.999"
    path.write_text("\n".join([lines[0], ",".join(cells), *lines[2:]]) + "\n")
    demos = read_demonstrations(path)
    assert np.allclose(demos[0].arms["leader"].pose[0, 3:], [1.0, 0.0, 0.0, 0.0])
    cells[header.index("leader.qw")] = "0.9989"
    path.write_text("\n".join([lines[0], ",".join(cells), *lines[2:]]) + "\n")
    with pytest.raises(InputError, match="norm"):
        read_demonstrations(path)


@settings(max_examples=400, deadline=None)
@given(st.text(alphabet='0123456789.e-,\n ab\t"\r', max_size=200))
def test_the_plain_split_reads_what_the_csv_module_reads(text):
    # coarm splits a file without quotes, carriage returns, NULs or cells starting with a space itself
    # (faster); wherever it does, its records and their lines must be the csv module's
    from coarm.io.csvfiles import _physical_rows, _plain

    assume(_plain(text))
    assert list(_physical_rows(text, plain=True)) == list(_physical_rows(text, plain=False))


def test_a_quoted_or_spaced_file_is_read_by_the_csv_module(tmp_path):
    # the cases the plain split would read differently go to the csv module: the same numbers either way
    plain = "t,leader.x,leader.y,leader.z,leader.qw,leader.qx,leader.qy,leader.qz\n0,1,2,3,1,0,0,0\n0.1,1,2,3,1,0,0,0\n"
    spaced = plain.replace(",", ", ")
    quoted = plain.replace("leader.x", '"leader.x"')
    crlf = plain.replace("\n", "\r\n")
    read = {}
    for name, text in (("plain", plain), ("spaced", spaced), ("quoted", quoted), ("crlf", crlf)):
        (tmp_path / f"{name}.csv").write_text(text, newline="")
        read[name] = read_leader_stream(tmp_path / f"{name}.csv")
    for name in ("spaced", "quoted", "crlf"):
        assert np.array_equal(read[name].t, read["plain"].t)
        assert np.array_equal(read[name].states, read["plain"].states)
        assert np.array_equal(read[name].lines, read["plain"].lines)
