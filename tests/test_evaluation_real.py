"""Held-out evaluation on real recordings: baselines, JIGSAWS leave-one-user-out, peeling both ways."""

import json

import numpy as np
import pytest

from coarm import Task
from coarm.demonstrations import ArmTrajectory, Demonstration, DemonstrationSet
from coarm.evaluation import (
    BASELINES,
    demonstrated_states,
    evaluate_held_out,
    evaluate_jigsaws,
    evaluate_peeling,
    format_held_out,
    mean_pose_baseline,
    nearest_sample_baseline,
    read_jigsaws_task,
    scale_report,
    summarize_held_out,
)
from coarm.geometry import pose_distance, quaternion_angle
from coarm.model import Settings
from coarm.scenarios import peg_transfer
from conftest import shared_data

BLEND = {"coarm": {}, "coarm-blend": {"generalization": "blend"}}


def _path(duration, rate=50.0, seed=0, flip=False):
    """A demonstration whose leader and follower trace fixed curves over normalized time."""
    t = np.arange(0.0, duration + 1e-9, 1.0 / rate)
    u = t / t[-1]
    pos = np.c_[0.05 * np.sin(2 * np.pi * u), 0.03 * u, 0.01 * np.cos(np.pi * u)]
    angle = 0.8 * u
    q = np.c_[np.cos(angle / 2), np.sin(angle / 2), np.zeros(len(t)), np.zeros(len(t))]
    if flip:
        q = -q
    lead = np.c_[pos, q]
    follow = np.c_[pos[:, ::-1] + 0.1, q]
    arms = {"leader": ArmTrajectory(lead), "follower": ArmTrajectory(follow)}
    return Demonstration(f"d{duration:g}{'-' if flip else ''}", t, arms)


def test_demonstrated_states_interpolate_between_samples():
    d = _path(2.0)
    assert np.allclose(demonstrated_states(d, ("leader",), d.elapsed), d.state(("leader",)))
    mid = demonstrated_states(d, ("follower",), (d.elapsed[:-1] + d.elapsed[1:]) / 2)
    pose = d.state(("follower",))
    assert np.allclose(mid[:, :3], (pose[:-1, :3] + pose[1:, :3]) / 2)
    assert np.allclose(np.linalg.norm(mid[:, 3:], axis=1), 1.0)
    # clamped beyond the ends
    ends = demonstrated_states(d, ("follower",), np.array([-1.0, 99.0]))
    assert np.allclose(ends, pose[[0, -1]])


def test_mean_pose_baseline_is_the_shared_curve_at_normalized_time():
    # the same curves demonstrated at three speeds, one with every quaternion's sign flipped
    train = DemonstrationSet([_path(2.0), _path(3.0, flip=True), _path(5.0)], Task())
    held_out = _path(4.0)
    t = held_out.t
    base = mean_pose_baseline(train, held_out.duration, t)
    truth = held_out.state(("follower",))
    assert np.abs(base[:, :3] - truth[:, :3]).max() < 1e-4
    assert np.degrees(quaternion_angle(base[:, 3:], truth[:, 3:])).max() < 0.05
    # told another duration, it is another time
    wrong = mean_pose_baseline(train, 2.0 * held_out.duration, t)
    assert np.abs(wrong[-1, :3] - truth[len(t) // 2, :3]).max() < 1e-3


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_nearest_sample_baseline_is_the_brute_force_nearest(seed):
    rng = np.random.default_rng(seed)
    demos = []
    for j in range(3):
        n = 80
        q = rng.normal(size=(n, 4))
        q /= np.linalg.norm(q, axis=1, keepdims=True)
        lead = np.c_[rng.uniform(-0.05, 0.05, (n, 3)), q]
        follow = np.c_[rng.uniform(-0.05, 0.05, (n, 3)), np.tile([1.0, 0, 0, 0], (n, 1))]
        arms = {"leader": ArmTrajectory(lead), "follower": ArmTrajectory(follow)}
        demos.append(Demonstration(f"r{j}", np.arange(n) * 0.01, arms))
    train = DemonstrationSet(demos, Task())
    q = rng.normal(size=(50, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    query = np.c_[rng.uniform(-0.05, 0.05, (50, 3)), q * np.where(rng.random((50, 1)) < 0.5, -1, 1)]
    x = np.concatenate([d.state(("leader",)) for d in train])
    y = np.concatenate([d.state(("follower",)) for d in train])
    for wq in (0.03, 0.01):
        brute = y[np.argmin(pose_distance(x[None, :, :], query[:, None, :], 1.0, wq), axis=1)]
        exact = nearest_sample_baseline(train, query, 1.0, wq, candidates=len(x))
        assert np.array_equal(exact, brute)
        # the default re-ranks the 32 nearest in the embedding: the same answer here
        assert np.mean(np.all(nearest_sample_baseline(train, query, 1.0, wq) == brute, axis=1)) >= 0.95


def test_held_out_records_and_tables_on_the_built_in_task():
    pegs = peg_transfer()
    train = DemonstrationSet(list(pegs)[:3], pegs.task)
    records = evaluate_held_out(train, [pegs[3]], Settings(), {"coarm": {}}, max_seconds=4.0, keep_runs=True)
    (rec,) = records
    assert rec["label"] == pegs[3].label
    k = len(rec["t"])
    assert rec["t"][-1] <= 4.0 + 1e-9 and k == int(np.sum(pegs[3].elapsed <= 4.0 + 1e-9))
    assert set(rec["methods"]) == {"coarm", *BASELINES}
    for name, m in rec["methods"].items():
        assert m["position"].shape == (k,) and m["orientation"].shape == (k,)
        assert np.isfinite(m["position"]).all() and (m["orientation"] <= np.pi + 1e-12).all()
        assert (m["status"] is None) == (name in BASELINES)
    assert rec["runs"]["coarm"].states.shape == (k, 7)
    # the records' errors are the runs' against the held-out follower
    truth = rec["truth"]
    assert np.allclose(
        rec["methods"]["coarm"]["position"], np.linalg.norm(rec["runs"]["coarm"].states[:, :3] - truth[:, :3], axis=1)
    )
    assert np.allclose(
        rec["methods"][BASELINES[0]]["position"],
        np.linalg.norm(rec["baselines"][BASELINES[0]][:, :3] - truth[:, :3], axis=1),
    )
    assert "fit_seconds" in rec and rec["fit_seconds"]["coarm"] > 0
    summary = summarize_held_out(records)
    assert set(summary["groups"]) == {pegs[3].label}
    s = summary["overall"]["coarm"]
    assert s["ticks"] == k and 0.0 <= s["holding_fraction"] <= 1.0
    assert sum(s["status_fraction"].values()) == pytest.approx(1.0)
    assert "holding_fraction" not in summary["overall"][BASELINES[1]]
    text = format_held_out(summary, "pegs")
    assert "coarm" in text and BASELINES[0] in text and text.startswith("pegs")
    json.dumps(summary)


# -- the real recordings --------------------------------------------------------------------------


@pytest.fixture(scope="module")
def jigsaws_small():
    """Three users of one wrist-roll group, three trials each, first 30 s: about 35 s to run."""
    path = shared_data("jigsaws", "Knot_Tying")
    return evaluate_jigsaws(path, users=["C", "D", "E"], max_trials=3, max_seconds=30.0, variants=BLEND, scale=False)


def test_jigsaws_leave_one_user_out_structure(jigsaws_small):
    r = jigsaws_small
    json.dumps(r)
    assert r["data"]["users"] == ["C", "D", "E"] and r["data"]["trials"] == 9
    assert r["data"]["leaders"] == ["psm_right"] and r["data"]["followers"] == ["psm_left"]
    assert set(r["summary"]["groups"]) == {"C", "D", "E"}
    assert set(r["fit_seconds"]) == {"C", "D", "E"}
    assert len(r["trials"]) == 9 and all(label.startswith("Knot_Tying_") for label in r["trials"])
    methods = {"coarm", "coarm-blend", *BASELINES}
    for group in [r["summary"]["overall"], *r["summary"]["groups"].values()]:
        assert set(group) == methods
        for s in group.values():
            for key in ("position_error_mm", "orientation_error_deg"):
                assert 0.0 < s[key]["median"] <= s[key]["p95"] < np.inf
            assert s["ticks"] == group["coarm"]["ticks"]
    # 30 s of each held-out trial at its own 30 Hz time stamps
    assert r["summary"]["overall"]["coarm"]["ticks"] == 9 * 901
    assert set(r["latency"]) == {"coarm", "coarm-blend"} and r["latency"]["coarm"]["median_us"] > 0
    assert r["settings"]["database"]["orientation_weight"] == 0.01


def test_jigsaws_blend_beats_single_replay_and_the_nearest_sample(jigsaws_small):
    # What holds on the full leave-one-user-out as well: blending the best-aligned demonstrations
    # beats replaying the one recognized (today by a factor of three) and the flat nearest-sample
    # lookup; against the training trials' mean pose at the true normalized time it is about even
    # in position (so nothing is asserted there) and better in orientation. (Here: blend 15.5 /
    # 28.7 mm median / p95, one demonstration 44.8 / 124, mean pose 14.0 / 28.3, nearest sample
    # 17.8 / 36.8; orientation median 44.8 degrees against the mean pose's 53.4.)
    o = jigsaws_small["summary"]["overall"]
    blend, one = o["coarm-blend"], o["coarm"]
    assert blend["position_error_mm"]["median"] < one["position_error_mm"]["median"]
    assert blend["position_error_mm"]["p95"] < one["position_error_mm"]["p95"]
    assert blend["position_error_mm"]["median"] < o[BASELINES[1]]["position_error_mm"]["median"]
    assert blend["position_error_mm"]["p95"] < o[BASELINES[1]]["position_error_mm"]["p95"]
    assert blend["orientation_error_deg"]["median"] < o[BASELINES[0]]["orientation_error_deg"]["median"]
    assert blend["holding_fraction"] < 0.05


def test_jigsaws_unknown_user_is_one_clear_error():
    from coarm import InputError

    path = shared_data("jigsaws", "Knot_Tying")
    with pytest.raises(InputError, match="user.*Z"):
        evaluate_jigsaws(path, users=["B", "Z"], scale=False)


def test_peeling_both_ways_structure():
    path = shared_data("peeling", "proc-data-noObj.mat")
    r = evaluate_peeling(path, variants={"coarm": {}}, max_seconds=10.0)
    json.dumps(r)
    assert r["data"]["sequences"] == ["proc-data-noObj_1", "proc-data-noObj_2"]
    assert set(r["summary"]["groups"]) == set(r["data"]["sequences"]) == set(r["fit_seconds"])
    for group in r["summary"]["groups"].values():
        assert set(group) == {"coarm", *BASELINES}
        # 10 s at the assumed 100 Hz
        assert group["coarm"]["ticks"] == 1001
        assert all(np.isfinite(s["position_error_mm"]["median"]) for s in group.values())


def test_scale_report_on_a_few_trials(tmp_path):
    from coarm.io import read_demonstrations

    path = shared_data("jigsaws", "Knot_Tying")
    demos = read_demonstrations(
        path, format="jigsaws", task=Task(("psm_right",), ("psm_left",)), trials=["Knot_Tying_B001", "Knot_Tying_C001"]
    )
    r = scale_report(demos, Settings())
    assert r["samples"] == demos.n_samples and r["demos"] == len(demos)
    assert r["build_seconds"] > 0 and r["model_bytes"] > 1000
    assert r["levels"] >= 2 and r["last_level_nodes"] <= r["nodes"]
    assert r["ticks"] == demos[0].n_samples and 0 < r["tick_us"]["median"] <= r["tick_us"]["p99"]


def test_jigsaws_with_one_user_holds_out_each_trial():
    # The Suturing copy holds one expert's five trials: no user can be held out, so each trial is.
    path = shared_data("jigsaws", "Suturing")
    r = evaluate_jigsaws(path, max_trials=3, max_seconds=10.0, variants={"coarm": {}}, scale=False)
    json.dumps(r)
    labels = ["Suturing_D001", "Suturing_D002", "Suturing_D003"]
    assert r["data"]["users"] == ["D"] and r["data"]["trials"] == 3
    assert r["protocol"].startswith("leave-one-trial-out") and "pooled per trial" in r["protocol"]
    assert sorted(r["summary"]["groups"]) == labels == sorted(r["fit_seconds"]) == sorted(r["trials"])
    for group in r["summary"]["groups"].values():
        assert group["coarm"]["ticks"] == 301  # 10 s at the trial's own 30 Hz
        assert np.isfinite(group["coarm"]["position_error_mm"]["median"])
    # the table widens its group column to the trial labels
    rows = format_held_out(r["summary"]).splitlines()
    assert any(row.startswith("Suturing_D001 coarm ") for row in rows)


def test_jigsaws_with_one_trial_is_one_clear_error(tmp_path):
    from coarm import InputError
    from test_io_jigsaws import _task_folder

    folder, _ = _task_folder(tmp_path, users=("D",), trials=1, task="Suturing")
    with pytest.raises(InputError, match="at least two trials, found 1"):
        evaluate_jigsaws(folder, scale=False)


def test_a_slow_operator_on_real_suturing_keeps_pace_after_its_pauses():
    # The built-in suite's slow operator (0.5x, two pauses) performing a recorded suturing trial, in-sample.
    # A surgeon's right tool moves slower than tempo_speed (2 cm/s) about two thirds of the time, and the
    # 0.5 s tempo fit held a pause's rate of zero until faster motion came: 6.2 mm p95 here, and on knot
    # tying 12.5 mm, 1 demonstration second behind for 20 s. Slow motion, fitted over 2 s, sets the rate
    # where nothing faster comes: 1.8 mm.
    from coarm.evaluation import evaluate_replays
    from coarm.scenarios import standard_executions

    demos = read_jigsaws_task(shared_data("jigsaws", "Suturing"))
    executions = standard_executions(demos)
    assert executions["slow-pauses"].paused.any()
    r = evaluate_replays(demos, Settings().replace(database__orientation_weight=0.01), variants={"coarm": {}})
    m = r["suite"]["coarm"]["slow-pauses"]
    assert m["position_error_mm"]["p95"] < 4.0, m["position_error_mm"]
    assert m["overtake_max"] < 0.01 and m["pause_speed_mm_s"]["max"] < 2.0
    assert r["executions"]["slow-pauses"]["demo"] == demos[1].label and not r["skipped"]
