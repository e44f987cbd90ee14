"""coarm.evaluation: the leader-offset replays (a calibration error) and the new trials of the built-in task,
against runs made by hand."""

import math

import numpy as np
import pytest

from coarm.errors import InputError
from coarm.evaluation import (
    SAME_RING,
    _pose_errors,
    demonstrated_states,
    evaluate_new_trials,
    evaluate_offsets,
    offsets_table,
    score_run,
)
from coarm.geometry import POSE_SIZE
from coarm.model import fit
from coarm.scenarios import OperatorProfile, peg_transfer, simulate_operator
from test_bad_input import synthetic_set

pytestmark = pytest.mark.filterwarnings("error::RuntimeWarning")

DIRECTIONS = ["+x", "+y", "+z", "-x", "-y", "-z"]


@pytest.fixture(scope="module")
def demos():
    return synthetic_set((500, 520, 510))  # 5 s each


@pytest.fixture(scope="module")
def result(demos):
    # 1 mm: within the match tolerance; 30 mm: beyond the unknown distance (2 cm)
    return evaluate_offsets(demos, (1.0, 30.0))


def test_every_demonstration_is_replayed_as_it_is_and_shifted_each_way(demos, result):
    runs = result["runs"]
    assert [r["offset_mm"] for r in runs].count(0.0) == len(demos)
    for mm in (1.0, 30.0):
        these = [r for r in runs if r["offset_mm"] == mm]
        assert len(these) == 6 * len(demos)
        for d in demos:
            assert sorted(r["direction"] for r in these if r["demo"] == d.label) == DIRECTIONS
    assert list(result["summary"]) == ["0", "1", "30"]
    assert all(result["summary"][k]["runs"] == n for k, n in (("0", 3), ("1", 18), ("30", 18)))
    # unshifted, in-sample at 1x: the follower does the task
    zero = result["summary"]["0"]
    assert zero["p95_median_mm"] < 5.0 and zero["final_phase_min"] > 0.99 and zero["holding_fraction"] == 0.0
    # 30 mm in z is off every demonstrated pose (the paths lie within 2 cm of z = 0): a leader doing
    # something never seen, and the follower holds; along the paths' own plane a shift lands elsewhere on them
    off = [r for r in runs if r["offset_mm"] == 30.0 and r["direction"] in ("+z", "-z")]
    assert len(off) == 6 and all(r["holding_fraction"] > 0.9 and r["final_phase"] < 0.01 for r in off)
    assert result["protocol"].startswith("in-sample replays at 1x")


def test_a_run_is_the_follower_on_the_shifted_stream(demos, result):
    # the reference, by hand: demonstration 1 with the leader 1 mm off in -y
    e = simulate_operator(demos, 1, OperatorProfile(), rate=500.0, seed=0)
    states = e.states.copy()
    states[:, [POSE_SIZE * a + 1 for a in range(len(e.leaders))]] -= 0.001
    run = fit(demos).follower().run(e.t, states)
    want = score_run(demos, e, run)
    got = next(r for r in result["runs"] if (r["demo"], r["offset_mm"], r["direction"]) == (demos[1].label, 1.0, "-y"))
    assert got["position_error_mm"] == want["position_error_mm"]
    assert got["final_phase"] == run.phase[-1] and got["holding_fraction"] == want["holding_fraction"]
    p95 = [r["position_error_mm"]["p95"] for r in result["runs"] if r["offset_mm"] == 1.0]
    s = result["summary"]["1"]
    assert s["p95_median_mm"] == np.median(p95) and s["p95_max_mm"] == max(p95)


def test_the_table_has_a_row_per_offset(result):
    lines = offsets_table(result["summary"]).splitlines()
    assert lines[0].startswith("| leader offset (mm) | runs |") and len(lines) == 2 + 3
    assert lines[2].startswith("| 0 | 3 |") and lines[4].startswith("| 30 | 18 |")


@pytest.mark.parametrize("bad", [(), (0.0,), (-1.0,), (math.nan,), (math.inf,), (1000.0,), ("two",), None])
def test_offsets_must_be_positive_millimetres(demos, bad):
    with pytest.raises(InputError, match="offsets"):
        evaluate_offsets(demos, bad)


@pytest.fixture(scope="module")
def new_trials():
    # one new trial of each ring, the follower at 125 Hz (coarm alone: the blend is tested elsewhere)
    return evaluate_new_trials(seed=2, n_trials=1, variants={"coarm": {}}, rate=125.0)


def test_new_trials_are_the_task_demonstrated_anew_and_scored_on_every_tick(new_trials):
    assert new_trials["data"]["trial_seeds"] == [3] and new_trials["data"]["demonstrations"] == 4
    summary = new_trials["summary"]
    assert list(summary["groups"]) == ["ring-1", "ring-2", "ring-3", "ring-4"]
    methods = ["coarm", "baseline-mean-pose", "baseline-nearest-sample", SAME_RING]
    assert list(summary["overall"]) == methods
    assert sorted(new_trials["trials"]) == [f"ring-{k}/trial-1" for k in range(1, 5)]
    # the reference, by hand: the model fitted on seed 2, the ring-3 trial of seed 3 leading at 125 Hz
    train, trial = peg_transfer(seed=2), peg_transfer(seed=3)[2]
    ticks = np.arange(0.0, trial.duration + 1e-9, 1.0 / 125.0)
    truth = demonstrated_states(trial, ["follower"], ticks)
    run = fit(train).follower().run(trial.t[0] + ticks, demonstrated_states(trial, ["leader"], ticks))
    pos, _ = _pose_errors(run.states, truth)
    got = new_trials["trials"]["ring-3/trial-1"]["coarm"]
    assert got["position_error_mm_median"] == pytest.approx(np.median(pos) * 1000.0)
    assert got["holding_fraction"] == pytest.approx(np.mean(run.status >= 2))
    assert summary["groups"]["ring-3"]["coarm"]["ticks"] == len(ticks)
    # the same ring's training follower at the trial's normalized time: a few mm off at the median (other
    # grasp points, other segment timing), and closer at the 95th percentile than the mean pose of all rings
    same = demonstrated_states(train[2], ["follower"], ticks * train[2].duration / trial.duration)
    pos, _ = _pose_errors(same, truth)
    ref = summary["groups"]["ring-3"][SAME_RING]["position_error_mm"]
    assert ref["median"] == pytest.approx(np.median(pos) * 1000.0) and 0.0 < ref["median"] < 5.0
    overall = summary["overall"]
    assert overall[SAME_RING]["position_error_mm"]["p95"] < overall["baseline-mean-pose"]["position_error_mm"]["p95"]
    assert new_trials["protocol"].startswith("fit on the built-in peg transfer (seed 2); follow the same task")


@pytest.mark.parametrize("bad", [0, 51, 1.5, True, "2", None])
def test_new_trials_are_a_whole_number_from_one_to_fifty(bad):
    with pytest.raises(InputError, match="new trials"):
        evaluate_new_trials(n_trials=bad)
