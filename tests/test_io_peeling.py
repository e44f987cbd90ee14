import numpy as np
import pytest
from scipy.io import savemat
from scipy.spatial.transform import Rotation

from coarm import InputError, Task
from coarm.io import detect_format, read_demonstrations
from coarm.io.peeling import PEELING_RATE, PEELING_ROWS, peeling_row, read_peeling, read_peeling_segments
from conftest import shared_data


def _sequence(n, seed):
    """26 x n: two arms of x y z, qx qy qz qw (scalar last), force, torque."""
    rng = np.random.default_rng(seed)
    rows = []
    for _ in range(2):
        pos = np.cumsum(rng.normal(0, 1e-3, (n, 3)), axis=0) + [-0.5, -0.8, 0.3]
        quat = Rotation.from_rotvec(np.cumsum(rng.normal(0, 0.01, (n, 3)), axis=0)).as_quat()  # x y z w
        wrench = rng.normal(0, 2, (n, 6))
        rows.append(np.concatenate([pos, quat, wrench], axis=1).T)
    return np.concatenate(rows, axis=0)


def _cell(items):
    cell = np.empty((1, len(items)), dtype=object)
    for k, item in enumerate(items):
        cell[0, k] = item
    return cell


def _write(path, seqs, labels=None, name="Data_noObj", extra=None):
    contents = {name: _cell(seqs)}
    if labels is not None:
        contents["True_states_noObj"] = _cell([np.asarray(lab, dtype=np.uint8)[None, :] for lab in labels])
    contents.update(extra or {})
    savemat(path, contents)
    return path


def test_synthetic_sequences_read_back(tmp_path):
    seqs = [_sequence(60, 0), _sequence(45, 1)]
    path = _write(tmp_path / "peel.mat", seqs)
    demos = read_peeling(path)
    assert demos.labels == ["peel_1", "peel_2"]
    assert demos.task == Task("active", "passive")
    for d, seq in zip(demos, seqs):
        assert np.array_equal(d.t, np.arange(seq.shape[1]) / PEELING_RATE)
        for arm, base in (("active", 0), ("passive", 13)):
            assert np.array_equal(d.arms[arm].position, seq[base : base + 3].T)
            # stored scalar last, read scalar first (sign may be flipped for continuity)
            expect = seq[[base + 6, base + 3, base + 4, base + 5]].T
            got = d.arms[arm].orientation
            assert np.allclose(np.abs(np.sum(got * expect, axis=1)), 1.0, atol=1e-12)
            assert d.arms[arm].scalars == {}


def test_wrench_channels_rate_and_sequence_selection(tmp_path):
    seqs = [_sequence(30, 2), _sequence(40, 3)]
    path = _write(tmp_path / "peel.mat", seqs)
    demos = read_peeling(path, wrench=True, rate=250.0, sequences="2")
    assert demos.labels == ["peel_2"]
    d = demos[0]
    assert np.allclose(np.diff(d.t), 1 / 250.0)
    assert demos.scalar_channels("passive") == ["fx", "fy", "fz", "tx", "ty", "tz"]
    assert np.array_equal(d.arms["passive"].scalars["tz"], seqs[1][25])
    assert np.array_equal(d.arms["active"].scalars["fx"], seqs[1][7])
    assert read_peeling(path, sequences=["peel_1"]).labels == ["peel_1"]
    assert read_peeling(path, sequences=[2, 1]).labels == ["peel_2", "peel_1"]
    with pytest.raises(InputError, match="there is no sequence 3"):
        read_peeling(path, sequences=3)
    with pytest.raises(InputError, match="neither a sequence number nor a label"):
        read_peeling(path, sequences="third")
    swapped = read_peeling(path, task=Task("passive", "active"))
    assert swapped.task.leaders == ("passive",)
    with pytest.raises(InputError, match="no arm 'leader'"):
        read_peeling(path, task=Task())


def test_samples_by_channels_matrix_and_extra_rows(tmp_path):
    seq = _sequence(30, 4)
    a = read_peeling(_write(tmp_path / "a.mat", [seq]))
    b = read_peeling(_write(tmp_path / "b.mat", [seq.T]))
    c = read_peeling(_write(tmp_path / "c.mat", [np.vstack([seq, np.ones((6, 30))])]))
    for other in (b, c):
        assert np.array_equal(a[0].arms["passive"].pose, other[0].arms["passive"].pose)
    plain = tmp_path / "plain.mat"
    savemat(plain, {"X": seq})
    assert read_peeling(plain).labels == ["plain_1"]


def test_detected_from_the_suffix(tmp_path):
    path = _write(tmp_path / "peel.mat", [_sequence(20, 5)])
    assert detect_format(path) == "peeling"
    assert read_demonstrations(path).labels == ["peel_1"]


def test_non_finite_value_is_located_in_matlab_notation(tmp_path):
    seqs = [_sequence(20, 6), _sequence(20, 7)]
    seqs[1][16, 4] = np.nan  # row 17 = passive.qx, column (sample) 5
    path = _write(tmp_path / "peel.mat", seqs)
    with pytest.raises(InputError) as e:
        read_peeling(path)
    assert str(e.value) == (
        f"{path}: Data_noObj{{2}}(17, 5), row 17 (passive.qx) at sample 5: nan is not a finite number"
    )


def test_non_unit_quaternion_is_located(tmp_path):
    seq = _sequence(20, 8)
    seq[3:7, 9] *= 2.0
    path = _write(tmp_path / "peel.mat", [seq])
    with pytest.raises(InputError, match=r"Data_noObj\{1\}\(4:7, 10\), active quaternion at sample 10: norm 2"):
        read_peeling(path)


def test_file_and_variable_errors(tmp_path):
    with pytest.raises(InputError, match="no such file"):
        read_peeling(tmp_path / "missing.mat")
    garbage = tmp_path / "garbage.mat"
    garbage.write_bytes(b"not a mat file at all" * 20)
    with pytest.raises(InputError, match="cannot be read as a MATLAB .mat file"):
        read_peeling(garbage)
    wrong_rows = _write(tmp_path / "rows.mat", [np.ones((13, 20))], name="Data")
    with pytest.raises(InputError, match="holds no peeling recording"):
        read_peeling(wrong_rows)
    with pytest.raises(InputError, match=r"Data\{1\} is 13 x 20: a peeling sequence has 26 rows"):
        read_peeling(wrong_rows, variable="Data")
    with pytest.raises(InputError, match="has no variable 'Other'"):
        read_peeling(wrong_rows, variable="Other")
    two = tmp_path / "two.mat"
    savemat(two, {"A": _cell([_sequence(20, 9)]), "B": _cell([_sequence(20, 10)])})
    with pytest.raises(
        InputError, match=r"several recordings \(A, B\); choose one with --variable \(variable= in Python\)"
    ):
        read_peeling(two)
    assert read_peeling(two, variable="B").labels == ["two_1"]


def test_segment_labels_from_the_data_file_and_a_labels_file(tmp_path):
    seqs = [_sequence(30, 11), _sequence(25, 12)]
    labels = [np.repeat([1, 2, 3], 10), np.repeat([1, 5], [5, 20])]
    path = _write(tmp_path / "peel.mat", seqs, labels)
    seg = read_peeling_segments(path)
    assert list(seg) == ["peel_1", "peel_2"]
    assert np.array_equal(seg["peel_1"], labels[0]) and seg["peel_2"].dtype == np.int64
    separate = tmp_path / "labels.mat"
    savemat(separate, {"True_states": _cell([np.asarray(lab, dtype=float)[None, :] for lab in labels])})
    assert np.array_equal(read_peeling_segments(path, labels=separate)["peel_2"], labels[1])
    other = tmp_path / "other.mat"
    savemat(other, {"True_states": _cell([np.ones((1, 7)), np.ones((1, 9)), np.ones((1, 3))])})
    with pytest.raises(InputError) as e:
        read_peeling_segments(path, labels=other)
    assert "do not line up with peel.mat's 2 sequences of 30, 25 samples" in str(e.value)
    assert "True_states: 3 sequences of 7, 9, 3 samples" in str(e.value)
    with pytest.raises(InputError, match="holds no segment labels"):
        read_peeling_segments(_write(tmp_path / "bare.mat", seqs))


def test_row_names():
    assert peeling_row(0) == "1 (active.x)"
    assert peeling_row(6) == "7 (active.qw)"
    assert peeling_row(25) == "26 (passive.tz)"
    assert len(PEELING_ROWS) == 13


def test_real_peeling_recordings():
    path = shared_data("peeling", "proc-data-noObj.mat")
    demos = read_demonstrations(path)
    assert demos.labels == ["proc-data-noObj_1", "proc-data-noObj_2"]
    assert [d.n_samples for d in demos] == [13820, 7333]
    assert np.allclose(demos.durations, [138.19, 73.32])
    # at the assumed 100 Hz the peeling arm moves at hand speeds: cm/s typically, under 1 m/s at most
    speeds = np.concatenate(
        [np.linalg.norm(np.diff(d.arms["active"].position, axis=0), axis=1) / np.diff(d.t) for d in demos]
    )
    assert 0.01 < np.median(speeds) < 0.2 and speeds.max() < 1.0
    segments = read_peeling_segments(path)
    assert [len(s) for s in segments.values()] == [13820, 7333]
    assert set(np.unique(np.concatenate(list(segments.values())))) <= {1, 2, 3, 4, 5}


def test_real_labels_file_does_not_line_up():
    path = shared_data("peeling", "proc-data-noObj.mat")
    labels = shared_data("peeling", "proc-labels.mat")
    with pytest.raises(InputError, match="do not line up"):
        read_peeling_segments(path, labels=labels)
