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
