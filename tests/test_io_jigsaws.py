import gzip
import os
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from coarm import InputError, Task
from coarm.geometry import matrix_from_quaternion, quaternion_angle
from coarm.io import detect_format, read_demonstrations
from coarm.io.jigsaws import (
    JIGSAWS_ARMS,
    JIGSAWS_COLUMNS,
    jigsaws_column,
    jigsaws_user,
    jigsaws_users,
    parse_jigsaws_label,
    read_jigsaws,
    read_jigsaws_table,
)
from conftest import shared_data


def _trial(n=40, seed=0):
    """A synthetic trial: (table (n, 76), rotations {arm: (n, 3, 3)})."""
    rng = np.random.default_rng(seed)
    blocks, rotations = [], {}
    for arm in JIGSAWS_ARMS:
        rot = Rotation.from_rotvec(np.cumsum(rng.normal(0, 0.05, (n, 3)), axis=0)).as_matrix()
        rotations[arm] = rot
        pos = np.cumsum(rng.normal(0, 1e-3, (n, 3)), axis=0)
        vel = rng.normal(0, 0.01, (n, 6))
        grip = rng.uniform(-1, 0.5, (n, 1))
        blocks.append(np.concatenate([pos, rot.reshape(n, 9), vel, grip], axis=1))
    return np.concatenate(blocks, axis=1), rotations


def _write(path, table, gz=None):
    # the release writes fixed precision, several spaces apart, trailing spaces
    text = "".join("     ".join(f"{x:.17g}" for x in row) + "     \n" for row in table)
    gz = str(path).endswith(".gz") if gz is None else gz
    if gz:
        path.write_bytes(gzip.compress(text.encode()))
    else:
        path.write_text(text)
    return path


def _task_folder(root, users=("B", "C", "D"), trials=2, n=40, task="Knot_Tying"):
    folder = root / task / "kinematics" / "AllGestures"
    folder.mkdir(parents=True)
    tables = {}
    for k, user in enumerate(users):
        for trial in range(1, trials + 1):
            label = f"{task}_{user}{trial:03d}"
            table, _ = _trial(n, seed=10 * k + trial)
            _write(folder / f"{label}.txt.gz", table)
            tables[label] = table
    return root / task, tables


def test_synthetic_trial_reads_back_exactly(tmp_path):
    table, rotations = _trial(50)
    path = _write(tmp_path / "Suturing_D001.txt", table)
    demos = read_jigsaws(path)
    assert demos.labels == ["Suturing_D001"]
    assert demos.task == Task(("psm_right",), ("psm_left",))
    d = demos[0]
    assert np.array_equal(d.t, np.arange(50) / 30.0)
    assert np.array_equal(d.lines, np.arange(1, 51))
    assert d.source == str(path)
    for arm, base in (("psm_left", 38), ("psm_right", 57)):
        assert np.array_equal(d.arms[arm].position, table[:, base : base + 3])
        assert np.array_equal(d.arms[arm].scalars["grasper"], table[:, base + 18])
        assert set(d.arms[arm].scalars) == {"grasper"}
        back = matrix_from_quaternion(d.arms[arm].orientation)
        assert np.abs(back - rotations[arm]).max() < 1e-12


def test_trial_table_and_blank_lines_keep_editor_line_numbers(tmp_path):
    table, _ = _trial(12)
    path = _write(tmp_path / "X_B001.txt", table)
    lines = path.read_text().splitlines()
    lines.insert(5, "")
    lines.insert(0, "   ")
    path.write_text("\n".join(lines) + "\n")
    got, line_numbers = read_jigsaws_table(path)
    assert np.array_equal(got, table)
    assert list(line_numbers) == [2, 3, 4, 5, 6, 8, 9, 10, 11, 12, 13, 14]


def test_task_folder_folder_of_files_and_single_file_all_work(tmp_path):
    task_folder, tables = _task_folder(tmp_path)
    by_task = read_jigsaws(task_folder)
    assert by_task.labels == sorted(tables)
    by_folder = read_jigsaws(task_folder / "kinematics" / "AllGestures")
    assert by_folder.labels == by_task.labels
    one = read_jigsaws(task_folder / "kinematics" / "AllGestures" / "Knot_Tying_C002.txt.gz")
    assert one.labels == ["Knot_Tying_C002"]
    assert np.array_equal(one[0].arms["psm_right"].position, tables["Knot_Tying_C002"][:, 57:60])
    assert jigsaws_users(by_task) == ["B", "B", "C", "C", "D", "D"]


def test_format_is_detected_from_the_folder(tmp_path):
    task_folder, _ = _task_folder(tmp_path)
    assert detect_format(task_folder) == "jigsaws"
    assert detect_format(task_folder / "kinematics" / "AllGestures") == "jigsaws"
    plain = tmp_path / "plain"
    plain.mkdir()
    _write(plain / "a.txt", _trial(20)[0])
    assert detect_format(plain) == "jigsaws"
    assert detect_format(plain / "a.txt") == "jigsaws"
    demos = read_demonstrations(task_folder, task=Task("mtm_right", "mtm_left"))
    assert demos.task.leaders == ("mtm_right",)


def test_not_jigsaws_folder_is_not_detected(tmp_path):
    (tmp_path / "notes.txt").write_text("hello world\n")
    with pytest.raises(InputError, match="not one coarm knows"):
        detect_format(tmp_path)


def test_users_exclude_users_and_trials_select(tmp_path):
    task_folder, _ = _task_folder(tmp_path)
    assert jigsaws_users(read_jigsaws(task_folder, users="C")) == ["C", "C"]
    assert jigsaws_users(read_jigsaws(task_folder, users=["b", "D"])) == ["B", "B", "D", "D"]
    assert jigsaws_users(read_jigsaws(task_folder, exclude_users="B,C")) == ["D", "D"]
    assert read_jigsaws(task_folder, trials=["Knot_Tying_B002"]).labels == ["Knot_Tying_B002"]
    # a letter with no trials is refused, even beside good ones: a typo must not select or exclude nothing
    for option in ({"users": "Z"}, {"users": "B,Z"}, {"exclude_users": "Z"}):
        name = next(iter(option))
        # named as the command line has it: only --exclude-users is an option
        where = r"exclude_users \(--exclude-users\)" if name == "exclude_users" else name
        with pytest.raises(InputError, match=rf"{where}: no trials of user\(s\) Z here \(users present: B, C, D\)"):
            read_jigsaws(task_folder, **option)
    with pytest.raises(InputError, match="no trial 'Knot_Tying_B009'"):
        read_jigsaws(task_folder, trials="Knot_Tying_B009")
    with pytest.raises(InputError, match="not a user letter"):
        read_jigsaws(task_folder, users="BC")


def test_labels_name_the_user():
    assert jigsaws_user("Knot_Tying_B001") == "B"
    assert parse_jigsaws_label("Needle_Passing_I005") == ("Needle_Passing", "I", 5)
    with pytest.raises(InputError, match="cannot tell the user"):
        jigsaws_user("my_trial")


def test_other_arms_and_velocity_channels(tmp_path):
    table, _ = _trial(30)
    path = _write(tmp_path / "T_E001.txt.gz", table)
    demos = read_jigsaws(
        path, task=Task(("mtm_left", "mtm_right"), ("psm_left", "psm_right")), velocities=True, rate=50.0
    )
    d = demos[0]
    assert set(d.arms) == set(JIGSAWS_ARMS)
    assert np.allclose(np.diff(d.t), 0.02)
    assert np.array_equal(d.arms["mtm_right"].scalars["vx"], table[:, 19 + 12])
    assert np.array_equal(d.arms["mtm_right"].scalars["wz"], table[:, 19 + 17])
    with pytest.raises(InputError, match="JIGSAWS has no arm 'leader'"):
        read_jigsaws(path, task=Task())


def test_nearly_orthonormal_rotations_are_projected(tmp_path):
    table, rotations = _trial(30, seed=3)
    rng = np.random.default_rng(1)
    noisy = table.copy()
    noisy[:, 60:69] += rng.normal(0, 5e-4, (30, 9))  # psm_right, like the masters' recorded error
    demos = read_jigsaws(_write(tmp_path / "T_B001.txt", noisy))
    q = demos[0].arms["psm_right"].orientation
    q_true = Rotation.from_matrix(rotations["psm_right"]).as_quat()[:, [3, 0, 1, 2]]
    assert np.degrees(quaternion_angle(q, q_true)).max() < 0.2


@given(st.lists(st.floats(-np.pi, np.pi), min_size=3, max_size=3), st.floats(-0.09, 0.09))
def test_rotation_tolerance_boundary(rotvec, scale):
    # a rotation scaled by (1 + s) has ||R^T R - I||_F = sqrt(3) * |(1 + s)^2 - 1|
    table, _ = _trial(12, seed=5)
    rot = Rotation.from_rotvec(rotvec).as_matrix() * (1.0 + scale)
    table[4, 60:69] = rot.ravel()
    error = np.sqrt(3.0) * abs((1.0 + scale) ** 2 - 1.0)
    with tempfile.TemporaryDirectory() as tmp:
        path = _write(Path(tmp) / "T_B001.txt", table)
        if error <= 0.1:
            read_jigsaws(path)
        else:
            with pytest.raises(InputError) as e:
                read_jigsaws(path)
            assert e.value.line == 5 and e.value.column == "61 (psm_right.R11)"


def _corrupt(tmp_path, line, column, cell):
    table, _ = _trial(20)
    path = _write(tmp_path / "Knot_Tying_B001.txt", table)
    rows = path.read_text().splitlines()
    cells = rows[line - 1].split()
    cells[column - 1] = cell
    rows[line - 1] = " ".join(cells)
    path.write_text("\n".join(rows) + "\n")
    return path


def test_non_numeric_cell_names_file_line_and_column(tmp_path):
    path = _corrupt(tmp_path, 7, 61, "oops")
    with pytest.raises(InputError) as e:
        read_jigsaws(path)
    assert str(e.value) == f"{path}:7: column 61 (psm_right.R11): 'oops' is not a number"


def test_non_finite_cell_names_file_line_and_column(tmp_path):
    path = _corrupt(tmp_path, 12, 76, "nan")
    with pytest.raises(InputError) as e:
        read_jigsaws(path)
    assert str(e.value) == f"{path}:12: column 76 (psm_right.grasper): nan is not a finite number"


def test_wrong_column_count_names_the_line(tmp_path):
    table, _ = _trial(20)
    path = _write(tmp_path / "Knot_Tying_B001.txt", table)
    rows = path.read_text().splitlines()
    rows[9] = " ".join(rows[9].split()[:75])
    path.write_text("\n".join(rows) + "\n")
    with pytest.raises(InputError) as e:
        read_jigsaws(path)
    assert e.value.line == 10
    assert "row has 75 numbers, JIGSAWS kinematics rows have 76" in str(e.value)
    assert "column 76 (psm_right.grasper) and after are missing" in str(e.value)
    rows[9] = rows[10] + " 1.0"
    path.write_text("\n".join(rows) + "\n")
    with pytest.raises(InputError, match="row has 77 numbers"):
        read_jigsaws(path)


def test_every_row_short_is_caught_too(tmp_path):
    table, _ = _trial(20)
    path = _write(tmp_path / "T_B001.txt", table[:, :57])
    with pytest.raises(InputError) as e:
        read_jigsaws(path)
    assert e.value.line == 1 and "row has 57 numbers" in str(e.value)


@pytest.mark.parametrize(
    "matrix, what",
    [
        (np.zeros(9), "degenerate"),
        (np.diag([1.0, 1.0, -1.0]).ravel(), "a reflection"),
        (np.diag([1.0, 1.0, 2.0]).ravel(), "not a rotation"),
    ],
)
def test_bad_rotation_matrix_names_line_and_column(tmp_path, matrix, what):
    table, _ = _trial(20)
    table[13, 41:50] = matrix  # psm_left
    path = _write(tmp_path / "T_B001.txt", table)
    with pytest.raises(InputError) as e:
        read_jigsaws(path)
    assert e.value.line == 14 and e.value.column == "42 (psm_left.R11)"
    assert f"rotation matrix (columns 42-50) is {what}" in str(e.value)


def test_file_level_errors(tmp_path):
    empty = tmp_path / "T_B001.txt"
    empty.write_text("\n\n")
    with pytest.raises(InputError, match="file is empty"):
        read_jigsaws(empty)
    bad_gz = tmp_path / "T_B002.txt.gz"
    bad_gz.write_bytes(b"\x1f\x8b" + b"garbage" * 10)
    with pytest.raises(InputError, match="not a valid gzip file"):
        read_jigsaws(bad_gz)
    plain_gz = tmp_path / "T_B003.txt.gz"
    plain_gz.write_text("1 2 3\n")
    with pytest.raises(InputError, match="not gzip-compressed"):
        read_jigsaws(plain_gz)
    csv = tmp_path / "demos.txt"
    csv.write_text("demo,t,leader.x\n")
    with pytest.raises(InputError, match="give --format csv"):
        read_jigsaws(csv)
    with pytest.raises(InputError, match="no such file"):
        read_jigsaws(tmp_path / "missing")
    short = _write(tmp_path / "T_B004.txt", _trial(5)[0])
    with pytest.raises(InputError, match="fewer than the 10 needed"):
        read_jigsaws(short)


def test_folder_level_errors(tmp_path):
    _task_folder(tmp_path, task="Knot_Tying")
    _task_folder(tmp_path, task="Suturing")
    with pytest.raises(InputError, match=r"several JIGSAWS tasks \(Knot_Tying, Suturing\)"):
        read_jigsaws(tmp_path)
    twice = tmp_path / "twice"
    twice.mkdir()
    table, _ = _trial(20)
    _write(twice / "T_B001.txt", table)
    _write(twice / "T_B001.txt.gz", table)
    with pytest.raises(InputError, match="'T_B001' is there twice"):
        read_jigsaws(twice)
    nothing = tmp_path / "nothing"
    nothing.mkdir()
    with pytest.raises(InputError, match="holds no JIGSAWS trial files"):
        read_jigsaws(nothing)


def test_column_names():
    assert jigsaws_column(0) == "1 (mtm_left.x)"
    assert jigsaws_column(60) == "61 (psm_right.R11)"
    assert jigsaws_column(JIGSAWS_COLUMNS - 1) == "76 (psm_right.grasper)"


def test_real_knot_tying_trials_all_load():
    folder = shared_data("jigsaws", "Knot_Tying")
    start = time.perf_counter()
    demos = read_demonstrations(folder)
    seconds = time.perf_counter() - start
    assert len(demos) == 34
    assert 55_000 < demos.n_samples < 62_000
    assert sorted(set(jigsaws_users(demos))) == list("BCDEFGH")
    assert abs(demos.sample_period - 1 / 30) < 1e-12
    assert demos.durations.min() > 20 and demos.durations.max() < 200
    # the tools work in a few-centimetre region; the gripper angle is in radians
    for arm in ("psm_left", "psm_right"):
        pos = np.concatenate([d.arms[arm].position for d in demos])
        assert np.ptp(pos, axis=0).max() < 0.2
        grip = np.concatenate([d.arms[arm].scalars["grasper"] for d in demos])
        assert -np.pi < grip.min() and grip.max() < np.pi
    print(f"JIGSAWS Knot_Tying: {len(demos)} trials, {demos.n_samples} samples, read in {seconds:.2f} s")


def test_real_data_leave_one_user_out_split_covers_every_trial():
    folder = shared_data("jigsaws", "Knot_Tying")
    everyone = read_jigsaws(folder)
    users = sorted(set(jigsaws_users(everyone)))
    held_out = {u: read_jigsaws(folder, users=u).labels for u in users[:2]}
    rest = read_jigsaws(folder, exclude_users=users[0])
    assert sorted(held_out[users[0]] + rest.labels) == sorted(everyone.labels)
    assert all(jigsaws_user(lab) == users[1] for lab in held_out[users[1]])


def test_detection_is_not_fooled_by_a_file_sorted_first(tmp_path):
    from coarm.io import detect_format

    folder, _ = _task_folder(tmp_path)
    trials = folder / "kinematics" / "AllGestures"
    (trials / "A_README.txt").write_text("notes about this folder\n")
    # the trial folder itself, without the kinematics/AllGestures/ layout above it
    assert detect_format(trials) == "jigsaws"
    with pytest.raises(InputError, match=r"A_README\.txt:1: column 1 \(mtm_left.x\): 'notes' is not a number"):
        read_jigsaws(trials)


def test_a_dangling_link_to_a_trial_is_an_error(tmp_path):
    folder, _ = _task_folder(tmp_path)
    trials = folder / "kinematics" / "AllGestures"
    os.symlink(tmp_path / "gone.txt.gz", trials / "Knot_Tying_B009.txt.gz")
    with pytest.raises(InputError, match=r"B009\.txt\.gz: is a link to .*gone\.txt\.gz, which does not exist"):
        read_jigsaws(folder)
