"""Several leaders, several followers: the built-in endoscope task end to end (CLI and Python)."""

import csv

import numpy as np
import pytest

from coarm import Task, cli
from coarm.demonstrations import DemonstrationSet
from coarm.evaluation import score_run
from coarm.geometry import quaternion_angle
from coarm.io import read_demonstrations, read_leader_stream
from coarm.model import fit, load
from coarm.scenarios import endoscope_task, simulate_operator, standard_executions


@pytest.fixture(scope="module")
def endoscope():
    return endoscope_task()


@pytest.fixture(scope="module")
def model(endoscope):
    return fit(endoscope)


@pytest.fixture(scope="module")
def executions(endoscope):
    return standard_executions(endoscope)


def _columns(path):
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    head = rows[0]
    body = np.array(rows[1:], dtype=object)
    return head, body


def test_cli_fit_two_leaders_follow_writes_the_camera(tmp_path, endoscope, capsys):
    out = tmp_path / "endo"
    assert cli.main(["scenario", "endoscope", "-o", str(out), "--control-rate", "250"]) == 0
    model_path = tmp_path / "model.npz"
    assert cli.main(["fit", str(out / "demos.csv"), "--leader", "tool_a,tool_b", "--follower", "camera",
                     "-o", str(model_path)]) == 0  # fmt: skip
    m = load(model_path)
    assert m.task == Task(("tool_a", "tool_b"), ("camera",))
    assert m.database.n_arms == 2 and m.database.sample_state.shape[1] == 14
    # the same model as fitting in Python: reading the CSV loses nothing
    ref = fit(endoscope).to_arrays()
    assert all(np.array_equal(v, ref[k]) for k, v in m.to_arrays().items() if k != "model.coarm_version")
    result = tmp_path / "steady.out.csv"
    assert cli.main(["follow", str(model_path), str(out / "steady.leader.csv"), "-o", str(result)]) == 0
    capsys.readouterr()
    head, body = _columns(result)
    assert head == ["t"] + [f"camera.{c}" for c in ("x", "y", "z", "qw", "qx", "qy", "qz")] + [
        "demo", "phase", "leader_phase", "nu"]  # fmt: skip
    truth_head, truth = _columns(out / "steady.truth.csv")
    stream = read_leader_stream(out / "steady.leader.csv", ("tool_a", "tool_b"))
    assert len(body) == len(truth) == len(stream.t)
    pos = body[:, 1:4].astype(float)
    true_pos = truth[:, [truth_head.index(f"camera.{c}") for c in "xyz"]].astype(float)
    quat = body[:, 4:8].astype(float)
    true_quat = truth[:, [truth_head.index(f"camera.q{c}") for c in "wxyz"]].astype(float)
    settled = stream.t - stream.t[0] >= 0.5
    err = np.linalg.norm(pos - true_pos, axis=1)[settled]
    ang = np.degrees(quaternion_angle(quat, true_quat))[settled]
    assert np.median(err) < 1e-3 and np.percentile(err, 95) < 3e-3
    assert np.median(ang) < 0.5
    # the demonstration the operator replays is the one recognized, nearly always
    demo_col = list(body[settled, head.index("demo")])
    true_demo = list(truth[settled, truth_head.index("demo")])
    assert np.mean([a == b for a, b in zip(demo_col, true_demo)]) > 0.98


def test_python_endoscope_recognizes_and_places_the_camera(endoscope, model, executions):
    follower = model.follower()
    for name, ex in executions.items():
        run = follower.run(ex.t, ex.states)
        m = score_run(endoscope, ex, run)
        # where the two tools' paths tell the sites apart, the site is recognized
        assert m["recognition_accuracy"] > 0.98, (name, m["recognition_accuracy"])
        assert m["position_error_mm"]["median"] < 1.0, (name, m["position_error_mm"])
        assert m["orientation_error_deg"]["median"] < 0.5, (name, m["orientation_error_deg"])
        assert m["step_max_mm"] < 1.0, (name, m["step_max_mm"])


def test_leaders_are_a_state_summed_over_arms(endoscope, model):
    # both tools matter: the same tool_a path with another site's tool_b is another demonstration
    db = model.database
    d = endoscope[1]
    a = d.state(("tool_a", "tool_b"))
    other = endoscope[2].state(("tool_a", "tool_b"))
    from coarm.geometry import pose_distance

    both = pose_distance(a[:1], other[:1], db.position_weight, db.orientation_weight)
    per_arm = sum(pose_distance(a[:1, 7 * k : 7 * k + 7], other[:1, 7 * k : 7 * k + 7], db.position_weight,
                                db.orientation_weight) for k in range(2))  # fmt: skip
    assert np.allclose(both, per_arm)


def test_two_followers_each_get_their_own_dmps(endoscope):
    # tool_a leads alone; tool_b and the camera both follow
    demos = DemonstrationSet(list(endoscope), Task(("tool_a",), ("tool_b", "camera")))
    m = fit(demos)
    assert m.dmps.arms == ("tool_b", "camera")
    assert m.follower_columns[:7] == [f"tool_b.{c}" for c in ("x", "y", "z", "qw", "qx", "qy", "qz")]
    ex = simulate_operator(demos, 0, rate=250.0)
    run = m.follower().run(ex.t, ex.states)
    assert run.poses.shape == (ex.n_ticks, 2, 7)
    settled = ex.t - ex.t[0] >= 0.5
    for a, arm in enumerate(("tool_b", "camera")):
        err = np.linalg.norm(run.poses[settled, a, :3] - ex.follower_poses[arm][settled, :3], axis=1)
        assert np.median(err) < 1e-3, arm


def test_cli_reads_every_leader_arm_and_rejects_a_missing_one(tmp_path, endoscope, capsys):
    demos_path = tmp_path / "demos.csv"
    from coarm.io import write_demonstrations

    write_demonstrations(demos_path, endoscope)
    back = read_demonstrations(demos_path, task=endoscope.task)
    assert back.task.leaders == ("tool_a", "tool_b")
    model_path = tmp_path / "m.npz"
    assert cli.main(["fit", str(demos_path), "--leader", "tool_a,tool_b", "--follower", "camera",
                     "-o", str(model_path)]) == 0  # fmt: skip
    # a leader stream with only one of the two tools: one line naming what is missing, no output
    stream = tmp_path / "one_tool.csv"
    cols = ["t"] + [f"tool_a.{c}" for c in ("x", "y", "z", "qw", "qx", "qy", "qz")]
    rows = [[0.0, 0, 0, 0, 1, 0, 0, 0], [0.01, 0, 0, 0, 1, 0, 0, 0]]
    stream.write_text(",".join(cols) + "\n" + "\n".join(",".join(str(v) for v in r) for r in rows) + "\n")
    capsys.readouterr()
    out = tmp_path / "out.csv"
    assert cli.main(["follow", str(model_path), str(stream), "-o", str(out)]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "tool_b" in err[0]
    assert not out.exists()


def test_cli_two_followers_with_scalars_write_each_column_under_its_own_name(tmp_path):
    # each arm's pose then that arm's scalars, in the header and in the rows: the rows held all poses,
    # then all scalars, so with scalars on the first of two followers every later column was shifted
    from coarm.demonstrations import ArmTrajectory, Demonstration
    from coarm.io import write_demonstrations
    from coarm.scenarios import peg_transfer

    pegs = peg_transfer()
    shift = np.array([0.0, 0.3, 0.0, 0, 0, 0, 0])
    demos = []
    for d in pegs:
        f = d.arms["follower"]
        second = ArmTrajectory(f.pose + shift, {"suction": 2.0 * f.scalars["grasper"] + 1.0})
        demos.append(Demonstration(d.label, d.t, {**d.arms, "follower2": second}))
    two = DemonstrationSet(demos, Task(("leader",), ("follower", "follower2")))
    write_demonstrations(tmp_path / "demos.csv", two)
    model_path = tmp_path / "two.npz"
    assert cli.main(["fit", str(tmp_path / "demos.csv"), "--leader", "leader", "--follower", "follower,follower2",
                     "-o", str(model_path)]) == 0  # fmt: skip
    ex = simulate_operator(two, 1, rate=250.0)
    stream = tmp_path / "leader.csv"
    from coarm.io import write_leader_stream_csv

    write_leader_stream_csv(stream, ex.t, ex.states, ex.leaders)
    out = tmp_path / "out.csv"
    assert cli.main(["follow", str(model_path), str(stream), "-o", str(out)]) == 0
    head, body = _columns(out)
    pose = ("x", "y", "z", "qw", "qx", "qy", "qz")
    first, second = [f"follower.{c}" for c in pose], [f"follower2.{c}" for c in pose]
    tail = ["demo", "phase", "leader_phase", "nu"]
    assert head == ["t", *first, "follower.grasper", *second, "follower2.suction", *tail]
    col = {name: body[:, i] for i, name in enumerate(head) if name != "demo"}
    col = {k: v.astype(float) for k, v in col.items()}
    for c in pose:  # the second follower is the first shifted 0.3 m along y, column by column
        want = col[f"follower.{c}"] + (0.3 if c == "y" else 0.0)
        assert np.allclose(col[f"follower2.{c}"], want, atol=2e-3), c
    assert np.allclose(col["follower2.suction"], 2.0 * col["follower.grasper"] + 1.0, atol=2e-3)
    run = load(model_path).follower().run(ex.t, ex.states)
    g = run.scalars[:, list(load(model_path).scalar_channels).index("follower.grasper")]
    assert np.allclose(col["follower.grasper"], g, atol=1e-9)
    # the same columns, by name, in a bag: the second arm's pose topic carries its own pose
    pytest.importorskip("rosbags", reason="rosbags is not installed (coarm[ros])")
    from coarm.io.rosbag2 import read_rosbag2_leader_stream

    assert cli.main(["follow", str(model_path), str(stream), "-o", str(tmp_path / "out_bag")]) == 0
    back = read_rosbag2_leader_stream(tmp_path / "out_bag", topics="leader=/follower2/pose")
    assert np.allclose(back.states[:, :3], np.stack([col[f"follower2.{c}"] for c in "xyz"], axis=1), atol=1e-9)
