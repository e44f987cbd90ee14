"""The follower controller: online faults, speed adaptation, ablations, switching (issues #6, #7).

Faults go through the Python controller (``model.follower().run`` / ``.step``)
and through ``coarm follow`` on CSV streams. Whatever arrives, the output has
one finite row per tick and no per-tick step larger than the velocity limit
allows; a missing or unknown leader makes the follower decelerate and hold,
never jump, and it resumes in step afterwards.

One model of the built-in peg transfer is fitted per module; executions are
cut short (to 17 s of the 22 s task) where the whole task is not needed.
"""

import csv
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from coarm import Task, cli
from coarm.compiled import HAVE_NUMBA
from coarm.demonstrations import ArmTrajectory, Demonstration, DemonstrationSet
from coarm.evaluation import distinct_mask, score_run
from coarm.follower import (
    FOLLOWER_STATUS,
    FOLLOWING,
    HOLDING_MISSING,
    HOLDING_UNKNOWN,
    NU_HALTED,
    FollowerCommand,
    behind_slope,
    speed_factor,
)
from coarm.geometry import quaternion_angle, quaternion_conjugate, quaternion_log, quaternion_product
from coarm.io import read_leader_stream, write_leader_stream_csv
from coarm.model import fit
from coarm.scenarios import (
    OperatorProfile,
    endoscope_task,
    leader_speed,
    moving_phase,
    peg_transfer,
    simulate_operator,
    standard_executions,
)

# a warning is a second line on the user's stderr: none may escape
pytestmark = pytest.mark.filterwarnings("error::RuntimeWarning")

#: End of the cut-down steady execution, s; the faults start at FAULT, where leader and follower both move.
END = 17.0
FAULT = 14.0
#: Relative slack on the velocity limits: the cap extrapolates the path speed over a step to first
#: order, so where the path speed turns from falling to rising a step can exceed it by ~3e-4.
LIMIT_SLACK = 1e-3


@pytest.fixture(scope="module")
def peg():
    demos = peg_transfer()
    return demos, fit(demos)


@pytest.fixture(scope="module")
def peg_model_only(peg):
    return peg[1]


@pytest.fixture(scope="module")
def steady(peg):
    demos, _ = peg
    e = simulate_operator(demos, 0, OperatorProfile(), rate=500.0)
    k = int(np.searchsorted(e.t, END))
    return e, e.t[:k].copy(), e.states[:k].copy()


@pytest.fixture(scope="module")
def follower(peg):
    return peg[1].follower()


@pytest.fixture(scope="module")
def clean(follower, steady):
    _, t, states = steady
    return follower.run(t, states)


# --------------------------------------------------------------------------------------
# what every run must satisfy


def steps(run):
    """Largest position step (m) and orientation step (rad) over follower arms at each tick (0 at tick 0)."""
    a = run.poses.shape[1]
    pos = np.zeros(len(run.t))
    ang = np.zeros(len(run.t))
    for i in range(a):
        pos[1:] = np.maximum(pos[1:], np.linalg.norm(np.diff(run.poses[:, i, :3], axis=0), axis=1))
        ang[1:] = np.maximum(ang[1:], quaternion_angle(run.poses[1:, i, 3:], run.poses[:-1, i, 3:]))
    return pos, ang


def accepted_dt(t, max_gap=0.25):
    """Seconds since the last tick taken (0 for an ignored tick, the first, and a restart of the clock).

    The follower's rule, written plainly: a tick later than the latest is taken; one more than
    ``max_gap`` behind it is a stray stamp until such ticks have advanced by more than ``max_gap``
    on their own clock, which restarts the stream there.
    """
    dt = np.zeros(len(t))
    last, first, latest = -math.inf, -math.inf, -math.inf
    for i, x in enumerate(np.asarray(t, dtype=float).tolist()):
        if last < x < math.inf:
            dt[i] = x - last if last > -math.inf else 0.0
            last, first = x, -math.inf
        elif last - max_gap > x > -math.inf:
            if not (first > -math.inf and latest < x):
                first = x
            latest = x
            if x - first > max_gap:
                last, first = x, -math.inf
    return dt


def check_output(run, t, limit=0.25, angular_limit=3.0):
    """One finite row per tick, unit quaternions, and no step beyond the velocity limits."""
    k = len(t)
    assert len(run.t) == k and run.poses.shape[0] == k and run.scalars.shape[0] == k
    for name in ("poses", "scalars", "phase", "leader_phase", "nu", "rate"):
        value = getattr(run, name)
        assert np.isfinite(value).all(), f"{name} is not finite on every tick"
    assert np.allclose(np.linalg.norm(run.poses[:, :, 3:], axis=2), 1.0, atol=1e-9)
    assert np.all((run.phase >= 0) & (run.phase <= 1)) and np.all((run.leader_phase >= 0) & (run.leader_phase <= 1))
    pos, ang = steps(run)
    dt = accepted_dt(t)
    over = pos - (limit * dt * (1 + LIMIT_SLACK) + 1e-12)
    assert over.max() <= 0.0, f"a step of {pos[np.argmax(over)] * 1e3:.4f} mm at t={t[np.argmax(over)]:.3f}"
    # (the angle between two equal quaternions comes out of arccos as up to ~2e-8 rad)
    assert np.all(ang <= angular_limit * dt * (1 + LIMIT_SLACK) + 1e-7)
    return pos


def speed(run, t):
    """Follower linear speed per tick, m/s (0 at ignored ticks)."""
    pos, _ = steps(run)
    dt = accepted_dt(t)
    return np.where(dt > 0, pos / np.where(dt > 0, dt, 1.0), 0.0)


def assert_holds(run, t, lo, hi, status, settle=0.3):
    """From ``lo + settle`` to ``hi`` the follower stands still with the given status; it decelerated."""
    inside = (t >= lo + settle) & (t < hi)
    assert inside.any()
    assert np.all(run.status[inside] == status), {FOLLOWER_STATUS[s] for s in run.status[inside]}
    assert speed(run, t)[inside].max() <= 1e-4
    assert np.ptp(run.phase[inside]) <= 1e-9 and np.ptp(run.states[inside], axis=0).max() <= 1e-9
    assert np.all(run.nu[inside] == NU_HALTED)
    # the rate only falls from the moment the follower holds: it decelerates, it never speeds up
    held = np.flatnonzero((t >= lo) & (t < hi) & (run.status == status))
    assert len(held) and np.all(np.diff(run.rate[held[0] :][: len(held)]) <= 1e-12)


def assert_resumes(run, t, clean, hi, true_phase):
    """After ``hi`` the follower follows again and ends in step with the undisturbed run."""
    after = t >= hi + 0.1
    assert np.mean(run.status[after] == FOLLOWING) > 0.95
    assert abs(run.phase[-1] - clean.phase[-1]) <= 0.005, (run.phase[-1], clean.phase[-1])
    assert np.linalg.norm(run.states[-1, :3] - clean.states[-1, :3]) <= 0.002
    # catching up, it never gets ahead of the operator
    assert np.max(run.phase - true_phase) <= 0.02


def burst(t, states, lo, seconds, columns=slice(None)):
    out = states.copy()
    out[(t >= lo) & (t < lo + seconds), columns] = np.nan
    return out


# --------------------------------------------------------------------------------------
# online faults through the Python controller


def test_clean_run_is_the_reference(clean, steady, peg):
    e, t, _ = steady
    check_output(clean, t)
    assert clean.backward_ticks == 0 and np.all(clean.status[t > 0.5] == FOLLOWING)
    assert np.max(np.abs(clean.phase - e.phase[: len(t)])[t > 2.5]) <= 0.01
    # the fault window lies where the follower moves: holding there is visible
    moving = (t >= FAULT) & (t < FAULT + 1.0)
    assert np.median(speed(clean, t)[moving]) > 0.01


@pytest.mark.parametrize("seconds", [0.1, 0.5, 1.0])
def test_burst_of_missing_samples_holds_then_resumes(follower, steady, clean, seconds):
    e, t, states = steady
    run = follower.run(t, burst(t, states, FAULT, seconds))
    check_output(run, t)
    assert np.array_equal(run.states[t < FAULT], clean.states[t < FAULT])
    timeout = follower.settings.missing_timeout
    inside = (t >= FAULT + timeout + 0.004) & (t < FAULT + seconds)
    assert np.all(run.status[inside] == HOLDING_MISSING)
    if seconds >= 0.5:
        assert_holds(run, t, FAULT, FAULT + seconds, HOLDING_MISSING)
    else:  # too short to come to rest: it slows down, it does not stop dead
        assert speed(run, t)[inside][-1] < 0.5 * speed(clean, t)[inside][-1]
    assert_resumes(run, t, clean, FAULT + seconds, e.phase[: len(t)])


def test_single_missing_rows_change_little(follower, steady, clean):
    e, t, states = steady
    bad = states.copy()
    rows = np.arange(100, len(t), 97)
    bad[rows] = np.nan
    run = follower.run(t, bad)
    check_output(run, t)
    # one missing 2 ms sample is bridged: the follower never holds for it
    assert not np.any(run.status == HOLDING_MISSING)
    assert np.max(np.linalg.norm(run.states[:, :3] - clean.states[:, :3], axis=1)) <= 0.001
    assert abs(run.phase[-1] - clean.phase[-1]) <= 0.002


@pytest.fixture(scope="module")
def whole_samples_missing(follower, steady):
    _, t, states = steady
    return follower.run(t, burst(t, states, FAULT, 0.5))


@pytest.mark.filterwarnings("error::RuntimeWarning")
@pytest.mark.parametrize(("column", "values"), [(0, (np.inf, np.nan)), (4, (np.inf, np.nan)), (1, (1e300, -2e6))])
def test_one_non_finite_coordinate_is_a_missing_sample(follower, steady, whole_samples_missing, column, values):
    # NaN, inf, or a position no robot has (beyond 1000 km, whose square would overflow)
    e, t, states = steady
    whole = whole_samples_missing
    bad = states.copy()
    inside = (t >= FAULT) & (t < FAULT + 0.5)
    bad[inside, column] = np.where(np.arange(inside.sum()) % 2, *values)
    one = follower.run(t, bad)
    check_output(one, t)
    # a sample with one bad coordinate is as missing as one with none at all
    for name in ("poses", "phase", "leader_phase", "nu", "status"):
        assert np.array_equal(getattr(one, name), getattr(whole, name)), name


def test_teleport_far_from_every_demonstration_holds_then_resumes(follower, steady, clean):
    e, t, states = steady
    far = states.copy()
    inside = (t >= FAULT) & (t < FAULT + 1.0)
    far[inside, 0] += 0.10
    run = follower.run(t, far)
    check_output(run, t)
    # known as unknown from the first grid sample that sees it, for as long as it lasts
    assert np.all(run.status[(t >= FAULT + 0.02) & (t < FAULT + 1.0)] == HOLDING_UNKNOWN)
    assert_holds(run, t, FAULT, FAULT + 1.0, HOLDING_UNKNOWN)
    assert np.all(run.distance[(t >= FAULT + 0.02) & (t < FAULT + 1.0)] > 0.05)
    assert_resumes(run, t, clean, FAULT + 1.0, e.phase[: len(t)])
    assert np.all(run.recognized_demo[t >= FAULT + 1.1] == 0)


def test_teleport_while_the_leader_rests_keeps_the_demonstration(follower, peg):
    # the second half of the peg transfer: the leader rests while the follower places the ring,
    # and only the memory of the first half tells the demonstrations apart
    demos, _ = peg
    e = simulate_operator(demos, 2, OperatorProfile(), rate=500.0)
    sel = e.t < 19.0
    t, states = e.t[sel], e.states[sel].copy()
    states[(t >= 16.0) & (t < 17.0), 1] -= 0.10
    run = follower.run(t, states)
    check_output(run, t)
    assert_holds(run, t, 16.0, 17.0, HOLDING_UNKNOWN)
    assert np.all(run.recognized_demo[t >= 17.1] == 2) and np.all(run.status[t >= 17.1] == FOLLOWING)
    assert np.max(run.phase - e.phase[sel]) <= 0.02
    # inside a dwell the pose cannot time the leader: the time it was away is lost, no more
    lag = e.phase[sel][-1] - run.phase[-1]
    assert 0.0 <= lag <= 1.0 / demos.durations[2] + 0.005
    back = t >= 17.1
    assert run.phase[-1] - run.phase[back][0] >= 0.9 * (t[-1] - 17.1) / demos.durations[2]


def test_a_leader_held_millimetres_off_does_not_skip_the_follower_ahead_with_a_reentry_lead(peg):
    # ring-1 replayed 2 mm off in x (a calibration offset): arriving at the shared handover, the
    # leader matches the start of another ring's return path, 4.7 s later in that ring, a little
    # better than ring-1's own handover dwell, and that evidence gathers at ~150 units a second; a
    # re-entry there (or a lost track's widened continuation) ran the follower through the handover
    # 2.2 s (0.099 of the task) ahead of the leader, 70 mm off; with re-entries bounded it does not, and
    # now not without either: the still leader's evidence no longer adds up, and a difference within the
    # operator's repeatability (3 mm) counts little
    demos, model = peg
    e = simulate_operator(demos, 0, OperatorProfile(), rate=500.0)
    states = e.states.copy()
    states[:, 0] -= 0.002
    ahead = {}
    for lead in (0.0, 0.5):
        run = model.follower(reentry_lead=lead).run(e.t, states)
        check_output(run, e.t)
        moving = speed(run, e.t) > 0.005
        ahead[lead] = np.max((run.phase - e.phase)[moving])
    assert ahead[0.5] <= 0.03
    assert ahead[0.0] <= 0.03  # 0.015; 0.099 before repeatability and evidence_speed
    # the case the setting is for, as it was: every difference evidence, by the answer, and the offset
    # taken as it comes; the offset estimate alone mends it too (the 2 mm are taken off within 2 s)
    for lot, worst in ((0.0, None), (1.0, 0.03)):
        run = model.follower(repeatability=0.0, evidence_speed=1e-9, leader_offset_time=lot).run(e.t, states)
        ahead = np.max((run.phase - e.phase)[speed(run, e.t) > 0.005])
        assert ahead > 0.05 if worst is None else ahead <= worst, (lot, ahead)


def test_a_leader_held_5_mm_off_gets_the_task_done_with_the_offset_estimated(peg):
    # ring-1 replayed 5 mm off in +x (a calibration error): holding still at the shared rest pose while
    # the follower should place the ring, the leader matches the end of its approach, 4 mm away, better
    # than the dwell, reads as paused there, and the follower stops at 15.4 s of 22 (75 mm p95 off);
    # with leader_offset_time (on by default, 1 s) the offset is estimated on the way and taken off, all
    # but leader_offset_deadband of it (2.0 mm p95; 1.5 mm taking off all of it)
    demos, model = peg
    e = simulate_operator(demos, 0, OperatorProfile(), rate=500.0)
    states = e.states.copy()
    states[:, 0] += 0.005
    truth = e.follower_state()[:, :3]
    p95 = {}
    for lot in (0.0, 1.0):
        run = model.follower(leader_offset_time=lot).run(e.t, states)
        check_output(run, e.t)
        p95[lot] = np.percentile(np.linalg.norm(run.states[:, :3] - truth, axis=1)[e.t > 0.5], 95)
        if lot:
            assert run.phase[-1] > 0.99 and np.all(run.status[e.t > 1.0] == FOLLOWING)
    assert p95[1.0] <= 0.003 < 0.02 < p95[0.0], p95
    assert model.settings.recognition.leader_offset_time == 1.0


def test_sensor_noise_where_two_demonstrations_leader_paths_coincide():
    # seed 5's rings 1 and 2 share the leader's path to the handover to within 0.8 mm; under 0.5 mm of
    # sensor noise the node score (a window score against node centroids) favoured the wrong ring by
    # ~3 units an update while the right ring's samples were nearer (1.1 against 1.8 mm), and the wrong
    # ring took over at 8.1 s: 24.6 mm p95 position error. Charged the chosen samples' own distance
    # between demonstrations too, the right ring stays recognized
    demos = peg_transfer(seed=5)
    e = standard_executions(demos, seed=5)["noisy"]
    keep = e.t < 16.0
    t = e.t[keep]
    run = fit(demos).follower().run(t, e.states[keep])
    check_output(run, t)
    # the rings are told apart where their paths part (distinct_mask leaves the shared stretch unscored,
    # so recognition_accuracy never saw this); from 9 s on the right ring, every tick (it was wrong from 8.1 s)
    assert np.all(run.recognized_demo[t >= 9.0] == e.demo[keep][t >= 9.0])
    err = np.linalg.norm(run.states[:, :3] - e.follower_state()[keep][:, :3], axis=1)
    assert np.percentile(err[t > 0.5], 95) <= 0.005  # 1.5 mm; 21.7 mm on the wrong ring


@pytest.fixture(scope="module")
def peg_model():
    return fit(peg_transfer(seed=0))


def _follow_new_trial(model, seed, ring):
    """A new operator: ring ``ring`` of the task demonstrated anew (``seed``), its leader at 125 Hz."""
    from coarm.evaluation import demonstrated_states

    trial = peg_transfer(seed=seed)[ring]
    ticks = np.arange(0.0, trial.duration + 1e-9, 1 / 125.0)
    t = trial.t[0] + ticks
    run = model.follower().run(t, demonstrated_states(trial, ["leader"], ticks))
    check_output(run, t)
    err = np.linalg.norm(run.states[:, :3] - demonstrated_states(trial, ["follower"], ticks)[:, :3], axis=1)
    return trial, ticks, run, err


def test_a_new_trial_is_not_lost_to_the_nearest_ring_at_the_shared_handover(peg_model):
    # ring-4 demonstrated anew (seed 2) holds the ring at the handover 2.1 mm from ring-4's and 0.7 mm from
    # ring-1's: the evidence of a still leader added up answer after answer (55 units a second) and ring-1
    # took over within 0.4 s, and the follower placed the ring on ring-1's peg (55 mm p95). A still leader
    # is one observation, and differences within the operator's repeatability count little
    trial, ticks, run, err = _follow_new_trial(peg_model, 2, 3)
    assert np.all(run.recognized_demo[ticks >= 0.4 * trial.duration] == 3)
    assert np.percentile(err, 95) <= 0.010  # 4.1 mm
    assert np.mean(run.status >= 2) == 0.0


def test_a_new_trial_keeps_its_ring_where_every_ring_is_millimetres_off(peg_model):
    # ring-3 demonstrated anew (seed 1): on the shared way to the handover every ring was 1.3-3.7 mm off
    # and the search kept only the nodes within 5 units (1.7 mm over the window) of the best, so ring-3's
    # track died and the follower held, ambiguous, for 6 s (62 mm p95)
    trial, ticks, run, err = _follow_new_trial(peg_model, 1, 2)
    assert np.all(run.recognized_demo[ticks >= 0.4 * trial.duration] == 2)
    assert np.mean(run.status >= 2) == 0.0 and run.phase[-1] > 0.9


def test_dropped_ticks(follower, steady, clean):
    e, t, states = steady
    keep = np.ones(len(t), bool)
    for start in range(100, len(t), 61):
        keep[start : start + 1 + start % 7] = False  # gaps of 1 to 7 ticks
    keep &= ~((t >= FAULT) & (t < FAULT + 0.5))
    keep[-1] = True
    run = follower.run(t[keep], states[keep])
    check_output(run, t[keep])
    assert run.gap_ticks == 1  # the half second; the others are shorter than max_gap
    # short gaps are bridged: the same motion as with every tick
    ref = clean.states[keep, :3]
    before = t[keep] < FAULT
    assert np.max(np.linalg.norm(run.states[before, :3] - ref[before], axis=1)) <= 0.001
    # after half a second without ticks the follower resumes from where it stood, from rest
    first = int(np.argmax(t[keep] >= FAULT + 0.5))
    assert np.linalg.norm(run.states[first, :3] - run.states[first - 1, :3]) <= 1e-9
    assert_resumes(run, t[keep], clean, FAULT + 0.5, e.phase[: len(t)][keep])


def test_time_stamp_jitter(follower, steady, clean):
    e, t, states = steady
    rng = np.random.default_rng(7)
    jittered = t + rng.uniform(-0.3, 0.3, len(t)) * 0.002
    run = follower.run(jittered, states)
    check_output(run, jittered)
    assert run.backward_ticks == 0
    assert np.max(np.linalg.norm(run.states[:, :3] - clean.states[:, :3], axis=1)) <= 0.001
    assert abs(run.phase[-1] - clean.phase[-1]) <= 0.002


def test_time_going_backwards_and_repeating_is_ignored(follower, steady, clean):
    e, t, states = steady
    rng = np.random.default_rng(3)
    at = np.sort(rng.choice(np.arange(50, len(t)), 40, replace=False))
    extra_t, extra_s = [], []
    for k, i in enumerate(at):
        # repeated stamps, slightly and far back; the pose is anything (it must not matter)
        extra_t.append(t[i] - [0.0, 0.001, 0.5, 5.0][k % 4])
        extra_s.append(states[(i * 7) % len(t)] if k % 3 else np.full(7, np.nan))
    tt = np.insert(t, at + 1, extra_t)
    ss = np.insert(states, at + 1, extra_s, axis=0)
    ignored = np.zeros(len(tt), bool)
    ignored[at + 1 + np.arange(len(at))] = True
    run = follower.run(tt, ss)
    check_output(run, tt)
    assert run.backward_ticks == len(at)
    # an ignored tick repeats the last command ...
    i = np.flatnonzero(ignored)
    assert np.array_equal(run.poses[i], run.poses[i - 1]) and np.array_equal(run.phase[i], run.phase[i - 1])
    # ... and changes nothing else: without those rows the run is the undisturbed one
    for name in ("poses", "scalars", "phase", "leader_phase", "nu", "status", "demo"):
        assert np.array_equal(getattr(run, name)[~ignored], getattr(clean, name)), name


def test_a_stream_restarting_its_clock_is_taken_up_after_max_gap_of_its_new_clock(follower, steady):
    # the clock restarts: everything after is in the past. A stray stamp in the past is ignored (above);
    # ticks behind the stream that advance by more than max_gap on their own clock are the stream
    # starting again: held for max_gap, then followed (it used to stay frozen for good)
    e, t, states = steady
    k = 3000
    tt = np.concatenate([t[:k], t[:k] - 0.0005])
    ss = np.concatenate([states[:k], states[:k]])
    run = follower.run(tt, ss)
    check_output(run, tt)
    held = int(np.sum(tt[k:] - tt[k] <= follower.recognizer.settings.max_gap))
    assert run.backward_ticks == held and run.gap_ticks == 1
    assert np.all(run.poses[k : k + held] == run.poses[k - 1])
    assert np.any(run.poses[k + held + 500 :] != run.poses[k - 1])  # it follows the new trial


def test_quaternion_sign_flips_change_nothing(follower, steady, clean):
    e, t, states = steady
    flipped = states.copy()
    rng = np.random.default_rng(11)
    rows = np.zeros(len(t), bool)
    for lo in rng.uniform(0.5, END - 0.5, 12):
        rows |= (t >= lo) & (t < lo + rng.uniform(0.01, 0.3))
    rows |= rng.random(len(t)) < 0.2
    flipped[rows, 3:] *= -1.0
    run = follower.run(t, flipped)
    check_output(run, t)
    for name in ("poses", "scalars", "phase", "leader_phase", "nu"):
        assert np.allclose(getattr(run, name), getattr(clean, name), rtol=0, atol=1e-9), name
    assert np.array_equal(run.status, clean.status) and np.array_equal(run.demo, clean.demo)


# --------------------------------------------------------------------------------------
# slow streams: any tick interval up to the recognizer's max_gap is followed


@pytest.fixture(scope="module")
def slow_streams(peg):
    """Whole steady and slow-pauses executions at a 10 Hz control rate, with their ground truth."""
    demos, _ = peg
    out = standard_executions(demos, seed=0, rate=10.0)
    return {name: out[name] for name in ("steady", "slow-pauses")}


@pytest.mark.parametrize("name", ["steady", "slow-pauses"])
def test_a_10_hz_stream_is_followed_to_the_end(follower, peg, slow_streams, name):
    # every tick interval (0.1 s) is longer than missing_timeout (0.05 s): it is no missing sample
    demos, _ = peg
    e = slow_streams[name]
    run = follower.run(e.t, e.states)
    check_output(run, e.t)
    assert run.gap_ticks == 0 and run.guarded_ticks == 0
    assert not np.any(run.status == HOLDING_MISSING)
    assert run.phase[-1] >= 0.98 and abs(run.phase[-1] - e.phase[-1]) <= 0.02
    # in step with the ground truth, and never far ahead of the operator (measured: p95 3.9 / 1.7 mm)
    metrics = score_run(demos, e, run)
    assert metrics["position_error_mm"]["p95"] <= 8.0, metrics["position_error_mm"]
    assert metrics["position_error_mm"]["max"] <= 15.0, metrics["position_error_mm"]
    assert metrics["overtake_max"] <= 0.01


def test_tick_intervals_up_to_max_gap_are_followed_and_longer_ones_are_gaps(peg, steady):
    # ticks every 0.2 s (below the 0.25 s max_gap) and every 0.3 s: the same stream, followed or not;
    # with max_gap 0.5 s the recognizer bridges 0.3 s and so does the follower
    e, t, states = steady
    for every, max_gap, followed in ((100, 0.25, True), (150, 0.25, False), (150, 0.5, True)):
        follower = peg[1].follower(max_gap=max_gap)
        run = follower.run(t[::every], states[::every])
        check_output(run, t[::every])
        if followed:
            assert run.gap_ticks == 0 and run.phase[-1] >= 0.9 * e.phase[len(t) - 1], (every, max_gap)
        else:
            assert run.gap_ticks == len(run.t) - 1 and run.phase[-1] <= 0.01, (every, max_gap)


def test_a_gap_of_seconds_in_a_slow_stream_restarts_from_rest(follower, slow_streams):
    # (at 8 s the leader moves: after a gap inside a dwell the pose cannot time the leader, at any rate)
    e = slow_streams["steady"]
    t, states = e.t, e.states
    lo = 8.0
    keep = ~((t >= lo) & (t < lo + 2.0))
    clean = follower.run(t, states)
    run = follower.run(t[keep], states[keep])
    check_output(run, t[keep])
    assert run.gap_ticks == 1
    before = t[keep] < lo
    assert np.array_equal(run.states[before], clean.states[keep][before])
    # the first tick after the gap commands where the follower stood, at rest, and it moves on from there
    first = int(np.argmax(t[keep] >= lo + 2.0))
    assert np.linalg.norm(run.states[first, :3] - run.states[first - 1, :3]) <= 1e-9
    assert run.nu[first] == NU_HALTED and run.rate[first] == 0.0
    assert run.phase[-1] >= 0.98 and np.max(run.phase - e.phase[keep]) <= 0.02


@pytest.fixture(scope="module")
def steady_50_hz(peg):
    demos, _ = peg
    e = simulate_operator(demos, 0, OperatorProfile(), rate=50.0)
    return e, e.t[e.t < END].copy(), e.states[e.t < END].copy()


def test_missing_timeout_zero_holds_on_any_missing_sample_and_only_then(peg, steady_50_hz):
    e, t, states = steady_50_hz
    strict = peg[1].follower(missing_timeout=0.0)
    default = peg[1].follower()
    # every sample valid: nothing is missing, whatever the tick interval; the same run as by default
    run = strict.run(t, states)
    check_output(run, t)
    ref = default.run(t, states)
    for name in ("poses", "phase", "nu", "status"):
        assert np.array_equal(getattr(run, name), getattr(ref, name)), name
    assert not np.any(run.status == HOLDING_MISSING) and run.phase[-1] >= 0.95 * e.phase[len(t) - 1]
    # one missing sample: missing_timeout 0 holds at it, the default 50 ms bridges a 20 ms gap in valid samples
    i = int(np.searchsorted(t, FAULT))
    bad = states.copy()
    bad[i] = np.nan
    held = strict.run(t, bad)
    check_output(held, t)
    assert held.status[i] == HOLDING_MISSING and held.status[i + 1] == FOLLOWING
    assert not np.any(default.run(t, bad).status == HOLDING_MISSING)


@pytest.mark.parametrize("fault", ["missing", "teleport", "gap", "jitter"])
def test_velocity_limit_binds(peg, steady, fault):
    # a limit below the demonstrated follower speeds, so that it matters
    e, t, states = steady
    limit = 0.04
    follower = peg[1].follower(max_linear_velocity=limit)
    if fault == "missing":
        states = burst(t, states, FAULT, 1.0)
    elif fault == "teleport":
        states = states.copy()
        states[(t >= FAULT) & (t < FAULT + 1.0), :3] += 0.1
    elif fault == "gap":
        keep = ~((t >= FAULT) & (t < FAULT + 0.5))
        t, states = t[keep], states[keep]
    else:
        t = t + np.random.default_rng(5).uniform(-0.3, 0.3, len(t)) * 0.002
    run = follower.run(t, states)
    pos = check_output(run, t, limit=limit)
    # the limit was reached: the check above had something to check
    dt = accepted_dt(t)
    assert np.max(pos[dt > 0] / dt[dt > 0]) >= 0.99 * limit


# --------------------------------------------------------------------------------------
# coarm follow on CSV streams with faults


def _follow(tmp_path, capsys, model_path, t, states, name):
    stream = tmp_path / f"{name}.csv"
    write_leader_stream_csv(stream, t, states)
    out = tmp_path / f"{name}.out.csv"
    capsys.readouterr()
    status = cli.main(["follow", str(model_path), str(stream), "-o", str(out)])
    err = capsys.readouterr().err
    assert status == 0, err
    with open(out, newline="") as f:
        rows = list(csv.reader(f))
    return rows[0], rows[1:], err


@pytest.fixture(scope="module")
def model_file(peg, tmp_path_factory):
    path = tmp_path_factory.mktemp("model") / "peg.npz"
    peg[1].save(path)
    return path


def _numbers(header, rows):
    """Every column but ``demo`` as floats, and their names."""
    names = [n for n in header if n != "demo"]
    keep = [i for i, n in enumerate(header) if n != "demo"]
    return np.array([[float(r[i]) for i in keep] for r in rows]), names


def test_follow_cli_with_faults(tmp_path, capsys, model_file, steady, peg):
    e, t, states = steady
    sel = t < 15.5
    t, states = t[sel], states[sel]
    bad = burst(t, states, FAULT, 0.5)
    bad[(t >= 3.0) & (t < 3.2), 4] = np.nan  # one coordinate only
    bad[(t >= 10.0) & (t < 10.5), 3:] *= -1.0  # sign flips
    back = np.flatnonzero((t > 5.0) & (np.arange(len(t)) % 400 == 0))
    tt = t.copy()
    tt[back] = t[back - 1] - 0.25  # time going backwards
    tt[back[::2] + 2] = t[back[::2] + 1]  # and repeated stamps
    n_back = len(back) + len(back[::2])
    header, rows, err = _follow(tmp_path, capsys, model_file, tt, bad, "faults")
    numbers, names = _numbers(header, rows)
    assert len(rows) == len(tt) and np.isfinite(numbers).all()
    assert f"{n_back} ticks ignored: time did not increase" in err
    assert "missing leader samples" in err and "held " in err and err.count("\n") == 1
    # the written output is the Python controller's output, rounded to 10 digits
    run = peg[1].follower().run(read_leader_stream(tmp_path / "faults.csv").t, bad)
    assert np.allclose(numbers[:, names.index("follower.x")], run.states[:, 0], rtol=1e-9, atol=1e-12)
    assert np.allclose(numbers[:, names.index("phase")], run.phase, rtol=1e-9, atol=1e-12)
    p = numbers[:, [names.index(f"follower.{c}") for c in "xyz"]]
    step = np.linalg.norm(np.diff(p, axis=0), axis=1)
    assert np.all(step <= 0.25 * accepted_dt(tt)[1:] * (1 + LIMIT_SLACK) + 1e-9)


@pytest.mark.parametrize("stamps", ["reversed", "constant"])
def test_follow_cli_summary_of_a_stream_whose_stamps_cover_no_time(tmp_path, capsys, model_file, steady, stamps):
    # the summary said "-652x real time" for a reversed stream and "0x real time" for one stamp throughout
    e, t, states = steady
    t, states = t[:200], states[:200]
    tt = t[::-1].copy() if stamps == "reversed" else np.full_like(t, 1.0)
    _, rows, err = _follow(tmp_path, capsys, model_file, tt, states, stamps)
    assert len(rows) == len(tt) and "(stamps cover no time)" in err and "x real time" not in err
    assert f"{len(tt) - 1} ticks ignored: time did not increase" in err


def test_follow_cli_with_a_teleport_and_a_gap(tmp_path, capsys, model_file, steady):
    e, t, states = steady
    far = states.copy()
    far[(t >= FAULT) & (t < FAULT + 1.0), 2] += 0.1
    keep = ~((t >= 6.0) & (t < 6.5))
    header, rows, err = _follow(tmp_path, capsys, model_file, t[keep], far[keep], "teleport")
    numbers, names = _numbers(header, rows)
    assert len(rows) == keep.sum() and np.isfinite(numbers).all()
    assert "unknown" in err and "ignored" not in err
    p = numbers[:, [names.index(f"follower.{c}") for c in "xyz"]]
    inside = (t[keep] >= FAULT + 0.3) & (t[keep] < FAULT + 1.0)
    assert np.ptp(p[inside], axis=0).max() <= 1e-9
    assert np.all(numbers[inside, names.index("nu")] == NU_HALTED)
    step = np.linalg.norm(np.diff(p, axis=0), axis=1)
    assert np.all(step <= 0.25 * accepted_dt(t[keep])[1:] * (1 + LIMIT_SLACK) + 1e-9)
    # half a second without ticks, and the command after it is where the follower stood
    first = int(np.argmax(t[keep] >= 6.5))
    assert step[first - 1] <= 1e-9


# --------------------------------------------------------------------------------------
# the speed law


@settings(max_examples=60)
@given(
    nu_min=st.floats(0.01, 0.99),
    k_n=st.floats(1.0, 200.0),
    k_p=st.floats(10.0, 5000.0),
    dd=st.lists(st.floats(-2.0, 2.0), min_size=2, max_size=40),
)
def test_speed_factor_properties(nu_min, k_n, k_p, dd):
    # continuous at 0 with value 1
    assert speed_factor(0.0, nu_min, k_n, k_p) == pytest.approx(1.0, abs=1e-12)
    eps = 1e-9
    assert speed_factor(eps, nu_min, k_n, k_p) == pytest.approx(1.0, abs=1e-5)
    assert speed_factor(-eps, nu_min, k_n, k_p) == pytest.approx(1.0, abs=1e-5)
    x = np.sort(np.asarray(dd))
    nu = speed_factor(x, nu_min, k_n, k_p)
    scalar = np.array([speed_factor(float(v), nu_min, k_n, k_p) for v in x])
    assert np.allclose(nu, scalar, rtol=1e-12, atol=0)
    # never below nu_min, monotone increasing, halting far ahead, nu_min far behind
    assert np.all(nu >= nu_min * (1 - 1e-12))
    assert np.all(nu[1:] >= nu[:-1])
    assert speed_factor(800.0 / k_p, nu_min, k_n, k_p) == math.inf
    assert speed_factor(-800.0 / k_n, nu_min, k_n, k_p) == pytest.approx(nu_min, rel=1e-9)
    # strictly increasing where it is not saturated
    assert speed_factor(-0.01, nu_min, k_n, k_p) < 1.0 < speed_factor(0.001, nu_min, k_n, k_p)


def test_speed_factor_has_the_papers_defaults():
    # nu_min 0.1, K_n 40, K_p 1000
    assert speed_factor(-0.05) == pytest.approx(0.1 + 0.9 * math.exp(-2.0), rel=1e-12)
    assert speed_factor(0.001) == pytest.approx(math.exp(1.0), rel=1e-12)
    assert np.array_equal(speed_factor(np.array([-0.05, 0.0, 0.001, 1.0])),
                          [speed_factor(-0.05), 1.0, speed_factor(0.001), math.inf])  # fmt: skip


def test_behind_slope_keeps_the_papers_k_n_on_short_tasks_and_a_time_constant_on_long_ones():
    # a small lag closes with time constant tau / ((1 - nu_min) K): K_n 40 gives 0.62 s on the 22 s peg
    # transfer, 2.7 s on a 96 s recording; catch_up_time 0.75 s raises K past 27 s only
    assert behind_slope(40.0, 0.1, 0.75, 22.6) == 40.0
    assert behind_slope(40.0, 0.1, 0.75, 27.0) == 40.0
    assert behind_slope(40.0, 0.1, 0.75, 96.0) == pytest.approx(96.0 / (0.9 * 0.75), rel=1e-15)
    assert 96.0 / (0.9 * behind_slope(40.0, 0.1, 0.75, 96.0)) == pytest.approx(0.75, rel=1e-12)
    assert behind_slope(40.0, 0.1, 0.0, 96.0) == 40.0  # the paper's law
    assert behind_slope(40.0, 1.0, 0.75, 96.0) == 40.0  # nu_min 1: the law is flat, any slope


def test_catch_up_time_closes_the_lag_sooner_where_k_n_alone_is_slow(peg):
    # K_n 10 on the 22 s peg transfer is as slow, in seconds, as K_n 40 on an 88 s task (a small lag
    # closes in 2.4 s): catch_up_time 0.75 s raises the slope to 22 / (0.9 * 0.75) = 33 for every demo
    demos, model = peg
    slow = model.follower(k_negative=10.0, catch_up_time=0.0)
    quick = model.follower(k_negative=10.0)
    assert slow._k_behind == [10.0] * len(demos)
    assert quick._k_behind == [tau / (0.9 * 0.75) for tau in model.dmps.duration.tolist()]
    assert model.follower(k_negative=10.0, generalization="blend")._k_behind == quick._k_behind
    ex = standard_executions(demos, seed=0)["wander"]
    valid = ex.t - ex.t[0] >= 0.5
    lag = {}
    for name, f in (("slow", slow), ("quick", quick)):
        run = f.run(ex.t, ex.states)
        lag[name] = np.mean(np.maximum(ex.phase - run.phase, 0.0)[valid])
        assert np.max((run.phase - ex.phase)[valid]) < 0.005  # catching up sooner, not running ahead
    assert lag["quick"] < 0.8 * lag["slow"], lag


# --------------------------------------------------------------------------------------
# follower behaviour on operator executions


@pytest.fixture(scope="module")
def endoscope():
    demos = endoscope_task()
    return demos, fit(demos)


@pytest.fixture(scope="module")
def slow_pauses(peg):
    """0.5x with a pause where only the leader moves and one where both arms move, cut after the second."""
    demos, _ = peg
    d = demos[1]
    first = moving_phase(d, demos.task.leaders, 0.02, 0.25)
    second = moving_phase(d, demos.task.leaders, 0.62, 0.70)
    e = simulate_operator(demos, 1, OperatorProfile(speed=0.5, pauses=((first, 1.5), (second, 2.0))), rate=500.0)
    edges = np.flatnonzero(np.diff(e.paused.astype(int)))
    k = int(np.searchsorted(e.t, e.t[edges[-1]] + 1.5))
    return e, k


def _pauses(paused):
    edges = np.flatnonzero(np.diff(np.concatenate([[0], paused.astype(int), [0]])))
    return list(zip(edges[::2], edges[1::2]))


def test_slow_operator_with_pauses(peg, slow_pauses, follower):
    e, k = slow_pauses
    t = e.t[:k]
    run = follower.run(t, e.states[:k])
    check_output(run, t)
    v = speed(run, t)
    truth_speed = np.linalg.norm(np.diff(e.follower_poses["follower"][:k, :3], axis=0), axis=1) / 0.002
    pauses = _pauses(e.paused[:k])
    assert len(pauses) == 2
    for a, b in pauses:
        settled = (t >= t[a] + 0.5) & (t < t[b])
        assert v[settled].max() <= 0.002, v[settled].max()
    # the second pause falls where the follower moves: standing still there is not for free
    a, _ = pauses[1]
    assert truth_speed[a - 250 : a - 50].max() > 0.005
    # never ahead of the operator
    valid = t >= 0.5
    assert np.max((run.phase - e.phase[:k])[valid]) <= 0.02
    # and in step outside the pauses' ramps
    assert np.median(np.abs(run.phase - e.phase[:k])[t > 3.0]) <= 0.005


def test_without_speed_adaptation_the_follower_overtakes(peg, slow_pauses, follower):
    e, k = slow_pauses
    k = int(np.searchsorted(e.t, 6.0))
    t, states = e.t[:k], e.states[:k]
    ablation = peg[1].follower(speed_adaptation=False).run(t, states)
    coarm = follower.run(t, states)
    check_output(ablation, t)
    true = e.phase[:k]
    assert np.max(ablation.phase - true) > 0.05
    assert np.max((coarm.phase - true)[t >= 0.5]) <= 0.02


def test_pose_at_phase_jumps(peg, steady, clean):
    _, t, states = steady
    k = int(np.searchsorted(t, 12.0))  # through the handover, where the follower moves
    ablation = peg[1].follower(synthesis="pose-at-phase").run(t[:k], states[:k])
    coarm_step = steps(clean)[0][:k].max()
    ablation_step = steps(ablation)[0].max()
    assert np.isfinite(ablation.states).all()
    assert ablation_step > 3.0 * coarm_step, (ablation_step, coarm_step)


@pytest.mark.parametrize("task", ["peg", "endoscope"])
def test_intent_change_ends_on_the_new_demonstration(task, peg, endoscope, follower):
    # peg transfer: both followers rest at the switch; endoscope: the camera must move onto the new path
    demos, model = peg if task == "peg" else endoscope
    e = standard_executions(demos)["intent-change"]
    run = (follower if task == "peg" else model.follower()).run(e.t, e.states)
    check_output(run, e.t)
    new = int(e.demo[-1])
    assert new != int(e.demo[0])
    end = e.t >= e.t[-1] - 2.0
    assert np.all(run.demo[end] == new) and np.all(run.recognized_demo[end] == new)
    error = np.linalg.norm(run.states[:, :3] - e.follower_state()[:, :3], axis=1)
    assert np.median(error[end]) <= 0.003
    assert steps(run)[0].max() <= 0.0006


def test_endoscope_two_leaders_one_follower(endoscope):
    demos, model = endoscope
    assert model.task.leaders == ("tool_a", "tool_b") and model.task.followers == ("camera",)
    assert model.scalar_channels == ()
    follower = model.follower()
    for j in range(len(demos)):
        e = simulate_operator(demos, j, OperatorProfile(), rate=250.0)
        run = follower.run(e.t, e.states)
        check_output(run, e.t)
        assert run.poses.shape == (len(e.t), 1, 7) and run.scalars.shape == (len(e.t), 0)
        valid = distinct_mask(demos, e) & (e.t >= 0.5)
        assert valid.sum() > 0.2 * len(e.t)
        assert np.mean(run.recognized_demo[valid] == j) >= 0.98
        error = np.linalg.norm(run.states[:, :3] - e.follower_state()[:, :3], axis=1)
        assert np.median(error[e.t >= 0.5]) <= 0.003


def test_step_matches_run_row_for_row(peg, steady):
    _, t, states = steady
    k = 1500
    tt, ss = t[:k].copy(), states[:k].copy()
    ss[200:230] = np.nan
    tt[400] = tt[399] - 0.01
    ss[600:640, 3:] *= -1
    follower = peg[1].follower()
    run = follower.run(tt, ss)
    follower.reset()
    for i in range(k):
        cmd = follower.step(tt[i], ss[i])
        assert isinstance(cmd, FollowerCommand)
        assert np.array_equal(cmd.poses, run.poses[i]) and np.array_equal(cmd.scalars, run.scalars[i])
        assert np.array_equal(cmd.velocity, run.velocity[i])
        assert cmd.demo == run.demo[i] and cmd.label == run.labels[run.demo[i]]
        assert cmd.phase == run.phase[i] and cmd.leader_phase == run.leader_phase[i] and cmd.nu == run.nu[i]
        assert cmd.status == FOLLOWER_STATUS[run.status[i]]
        # the command owns its arrays
        assert not np.shares_memory(cmd.poses, follower.pose)
    assert follower.backward_ticks == run.backward_ticks == 1
    assert cmd.t == tt[-1]
    assert "FollowerCommand(" in repr(cmd)


#: Tolerances of a run whose clock starts at an offset: time stamps near 1.7e9 s (a Unix epoch
#: stamp) resolve only 2.4e-7 s, so the leader's interpolated poses move by ~1e-7 of a tick's motion.
SHIFT_PHASE_TOLERANCE = 1e-6
SHIFT_POSE_TOLERANCE = 1e-6  # metres, and quaternion components


@settings(max_examples=4, deadline=None)
@given(offset=st.one_of(st.sampled_from([1000.0, 1.7e9, -1000.0]), st.floats(1.0, 2e9)))
def test_the_time_origin_changes_nothing(follower, steady, clean, offset):
    # the same motion stamped from another origin (a ROS bag's epoch time, say) is followed the same way;
    # the steady stream ticks at 4x the database rate, so ticks fall on grid times: a rounding error
    # of the shifted stamps must not move a grid sample to the next tick
    _, t, states = steady
    run = follower.run(t + offset, states)
    assert np.array_equal(run.demo, clean.demo) and np.array_equal(run.status, clean.status)
    assert np.array_equal(run.recognized, clean.recognized)
    assert np.max(np.abs(run.phase - clean.phase)) <= SHIFT_PHASE_TOLERANCE
    assert np.max(np.abs(run.leader_phase - clean.leader_phase)) <= SHIFT_PHASE_TOLERANCE
    assert np.max(np.abs(run.poses - clean.poses)) <= SHIFT_POSE_TOLERANCE
    assert np.max(np.abs(run.scalars - clean.scalars)) <= SHIFT_POSE_TOLERANCE


def test_a_run_starts_from_a_clean_slate(peg, steady, follower, clean):
    # the module's follower has run many streams by now: its run must equal a fresh follower's
    _, t, states = steady
    k = 2000
    again = follower.run(t[:k], states[:k])
    fresh = peg[1].follower().run(t[:k], states[:k])
    for name in ("poses", "scalars", "velocity", "demo", "phase", "leader_phase", "nu", "rate", "status",
                 "recognized", "node", "leader_time", "recognized_demo"):  # fmt: skip
        assert np.array_equal(getattr(again, name), getattr(fresh, name), equal_nan=True), name
        assert np.array_equal(getattr(again, name), getattr(clean, name)[:k], equal_nan=True), name


def test_the_last_line_guard_holds_the_limits_through_a_fault(peg, steady):
    """A fault inside the DMP state (a 1 m jump, then NaN) never reaches the command as a jump."""
    _, model = peg
    _, t, states = steady
    follower = model.follower()
    half = len(t) // 2
    out = np.empty((len(t), 3))
    for i in range(len(t)):
        if i == half:
            follower.dmp._state[0] += 1.0  # a numerical fault: the follower's x jumps by a metre
        if i == half + 500:
            follower.dmp._state[1] = np.nan  # and later turns non-finite
        follower.step_into(t[i], states[i])
        out[i] = follower.pose[0, :3]
    assert np.isfinite(out).all()
    step = np.linalg.norm(np.diff(out, axis=0), axis=1)
    assert step.max() <= 0.25 * 0.002 * (1 + 1e-6) + 1e-12
    assert follower.guarded_ticks > 0
    assert model.follower().run(t, states).guarded_ticks == 0  # a sound model never needs it


@pytest.mark.skipif(not HAVE_NUMBA, reason="numba is not installed: only the NumPy search exists")
def test_nearest_progress_kernel_matches_the_numpy_search(peg):
    from coarm.follower import nearest_progress

    _, model = peg
    dm = model.dmps
    rng = np.random.default_rng(3)
    for _ in range(300):
        j = int(rng.integers(dm.n_demos))
        row = dm.sample_value[int(rng.integers(len(dm.sample_value)))]
        pose = np.concatenate([row[:3] + rng.normal(0, 0.003, 3), row[dm.n_linear : dm.n_linear + 4]])[None]
        elapsed = float(rng.uniform(-1.0, 25.0))
        window = float(rng.uniform(0.05, 4.0))
        assert nearest_progress(dm, j, pose, elapsed, window, "numpy") == nearest_progress(
            dm, j, pose, elapsed, window, "numba"
        )


def test_follower_path_arc_is_the_summed_pose_distance_per_demonstration(peg):
    from coarm.follower import follower_path_arc

    dm = peg[1].dmps
    arc = follower_path_arc(dm)
    for j in range(dm.n_demos):
        lo, hi = dm.sample_offset[j], dm.sample_offset[j + 1]
        value = dm.sample_value[lo:hi]
        ref = [0.0]
        for k in range(1, hi - lo):  # one sample pair at a time
            step = np.linalg.norm(value[k, :3] - value[k - 1, :3])
            step += 0.03 * quaternion_angle(value[k, dm.n_linear :], value[k - 1, dm.n_linear :])
            ref.append(ref[-1] + float(step))
        assert np.allclose(arc[lo:hi], ref, rtol=1e-12, atol=1e-12)


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 3), st.floats(-1.0, 25.0), st.floats(0.0, 4.0), st.floats(0.0, 0.05), st.integers(0, 10**6))
def test_a_switch_never_skips_more_of_the_new_path_than_projection_skip(peg_model_only, j, elapsed, window, skip,
                                                                      row):  # fmt: skip
    # the projected point is at or behind the leader's time, or ahead of it by at most `skip` of follower motion
    from coarm.follower import follower_path_arc, nearest_progress

    dm = peg_model_only.dmps
    arc = follower_path_arc(dm)
    pose = dm.sample_value[row % len(dm.sample_value)]
    pose = np.concatenate([pose[:3], pose[dm.n_linear : dm.n_linear + 4]])[None]
    lo, hi = dm.sample_offset[j], dm.sample_offset[j + 1]
    te = dm.sample_elapsed[lo:hi]
    got = nearest_progress(dm, j, pose, elapsed, window, "numpy", arc, skip) * dm.duration[j]
    if got <= max(elapsed, 0.0) + 1e-12:  # at or behind the leader (a time before the start is the start)
        return
    at = lo + max(int(np.searchsorted(te, elapsed, side="right")) - 1, 0)
    to = lo + int(np.searchsorted(te, got - 1e-12, side="left"))
    assert got <= elapsed + window + 1e-9 and arc[to] - arc[at] <= skip + 1e-12


def test_a_switch_converges_onto_the_new_path_continuously(endoscope):
    """After an intent change the command reaches the new demonstration's follower path within ~1 s,
    with position and velocity continuous; keeping the DMP state (crossfade) stays centimetres off."""
    from coarm.evaluation import score_run
    from coarm.scenarios import standard_executions

    demos, model = endoscope
    e = standard_executions(demos)["intent-change"]
    converge = model.follower().run(e.t, e.states)
    crossfade = model.follower(switching="crossfade").run(e.t, e.states)
    a, b = score_run(demos, e, converge), score_run(demos, e, crossfade)
    assert a["switch"]["position_error_mm_at_end"] < 1.0 < b["switch"]["position_error_mm_at_end"]
    assert a["position_error_mm"]["p95"] < b["position_error_mm"]["p95"]
    check_output(converge, e.t)
    # velocity continuous: no tick changes the commanded velocity by more than a bounded acceleration allows
    accel = np.linalg.norm(np.diff(converge.velocity[:, 0, :3], axis=0), axis=1) / np.diff(e.t)
    assert accel.max() < 5.0  # m/s^2: the rate slew and the convergence spring keep it far below this


# --------------------------------------------------------------------------------------
# the Python API at run time: copies, time stamps, quaternions, shapes, read-only views


def _mid_run_copy_continues(follower, t, states, make_copy, split=3000, stop=6000):
    """Run to ``split``, copy, and run the original and the copy on to ``stop``: both give the same commands."""
    follower.reset()
    for i in range(split):
        follower.step_into(float(t[i]), states[i])
    twin = make_copy(follower)
    for i in range(split, stop):
        follower.step_into(float(t[i]), states[i])
        twin.step_into(float(t[i]), states[i])
        assert np.array_equal(twin.pose, follower.pose) and np.array_equal(twin.scalars, follower.scalars), i
        assert twin.status == follower.status
    assert twin.dmp.progress == follower.dmp.progress
    # the copy is independent: stepping it does not move the original
    before = follower.pose.copy()
    twin.step_into(float(t[stop]), states[stop])
    assert np.array_equal(follower.pose, before)


@pytest.mark.parametrize("how", ["deepcopy", "pickle"])
def test_a_copy_taken_mid_run_continues_exactly_as_the_original(follower, steady, how):
    import copy
    import pickle

    _, t, states = steady
    make = copy.deepcopy if how == "deepcopy" else (lambda f: pickle.loads(pickle.dumps(f)))
    _mid_run_copy_continues(follower, t, states, make)


def test_a_shallow_copy_is_refused_and_the_model_still_pickles(peg, follower, steady):
    import copy
    import pickle

    with pytest.raises(TypeError, match="deepcopy"):
        copy.copy(follower)
    _, t, states = steady
    model = pickle.loads(pickle.dumps(peg[1]))
    a, b = model.follower().run(t[:3000], states[:3000]), peg[1].follower().run(t[:3000], states[:3000])
    assert np.array_equal(a.poses, b.poses) and np.array_equal(a.status, b.status)


def test_pose_and_scalars_are_read_only(follower, steady, clean):
    _, t, states = steady
    follower.reset()
    for i in range(2000):
        follower.step_into(float(t[i]), states[i])
    for view in (follower.pose, follower.scalars):
        with pytest.raises(ValueError, match="read-only"):
            view[...] = 0.0
    assert np.array_equal(follower.pose, clean.poses[1999])


@pytest.mark.parametrize("bad", [np.inf, np.nan, -np.inf])
def test_a_non_finite_time_stamp_is_ignored_and_never_becomes_the_latest(follower, steady, clean, bad):
    _, t, states = steady
    at = np.array([0, 500, 2000, 2001, 6000])  # the very first tick too
    tt = np.insert(t, at, bad)
    ss = np.insert(states, at, states[at], axis=0)
    ignored = np.zeros(len(tt), bool)
    ignored[at + np.arange(len(at))] = True
    run = follower.run(tt, ss)
    assert run.backward_ticks == len(at)
    for name in ("poses", "scalars", "phase", "leader_phase", "nu", "status", "demo"):
        assert np.array_equal(getattr(run, name)[~ignored], getattr(clean, name)), name
    assert FOLLOWER_STATUS[run.status[-1]] == "following"
    # and through step(), as a NumPy scalar
    follower.reset()
    for i in range(1000):
        follower.step(t[i], states[i])
    cmd = follower.step(np.float64(bad), states[1000])
    assert cmd.t == t[999] and follower.backward_ticks == 1
    for i in range(1000, 2000):
        cmd = follower.step(t[i], states[i])
    assert np.array_equal(cmd.poses, clean.poses[1999]) and cmd.status == "following"


@pytest.mark.parametrize("scale", [0.0, 1e-12, 0.5, 0.998, 1.002, 100.0])
def test_a_quaternion_off_unit_is_a_missing_sample(follower, steady, scale):
    _, t, states = steady
    lo, hi = int(np.searchsorted(t, FAULT)), int(np.searchsorted(t, FAULT + 0.5))
    scaled, missing = states.copy(), states.copy()
    scaled[lo:hi, 3:7] *= scale
    missing[lo:hi] = np.nan
    a, b = follower.run(t, scaled), follower.run(t, missing)
    for name in ("poses", "scalars", "phase", "leader_phase", "nu", "status", "demo"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name
    assert (a.status[lo:hi] == HOLDING_MISSING).sum() > 0
    # np.zeros(7) through step(): no crash, a missing sample
    follower.reset()
    for i in range(200):
        follower.step(t[i], np.zeros(7))
    assert follower.status == "starting"


def test_a_quaternion_within_the_files_tolerance_is_normalized_and_followed(follower, steady, clean):
    from coarm.demonstrations import UNIT_TOLERANCE

    _, t, states = steady
    scaled = states.copy()
    scaled[:, 3:7] *= 1.0 + 0.5 * UNIT_TOLERANCE
    run = follower.run(t, scaled)
    assert not (run.status == HOLDING_MISSING).any()
    assert np.max(np.linalg.norm(run.states[:, :3] - clean.states[:, :3], axis=1)) <= 0.002


RULE = r"leader state must have shape \(7,\) = \[x y z qw qx qy qz\] for 1 leader arm \(leader\), got "


@pytest.mark.parametrize(
    ("state", "got"),
    [("row", r"shape \(1, 7\)"), (6, r"shape \(6,\)"), (8, r"shape \(8,\)"), (1, r"shape \(1,\)"), (None, "None"),
     ("text", "'abc'")],
)  # fmt: skip
def test_a_leader_state_of_the_wrong_shape_is_refused_clearly(peg, steady, state, got):
    from coarm.errors import InputError

    _, t, states = steady
    f = peg[1].follower()
    bad = {"row": states[0][None], None: None, "text": "abc"}.get(state)
    if isinstance(state, int):
        bad = np.zeros(state)
    for tick in range(2):  # a (1,) state once broadcast on the first tick and crashed on the second
        with pytest.raises(InputError, match=RULE + got):
            f.step(t[tick], bad)
        if isinstance(bad, np.ndarray):
            with pytest.raises(InputError, match=RULE + got):
                f.step_into(float(t[tick]), bad)
    assert f.status == "starting" and f.backward_ticks == 0  # nothing happened


def test_step_into_wants_an_array_and_a_time_number(peg, steady):
    from coarm.errors import InputError

    _, t, states = steady
    f = peg[1].follower()
    with pytest.raises(TypeError, match=r"np\.asarray.*Follower\.step"):
        f.step_into(0.0, list(states[0]))
    for bad_t in (np.array([0.5]), "0.5", None, np.array([0.5, 0.6])):
        with pytest.raises(InputError, match="time stamp t must be one real number"):
            f.step(bad_t, states[0])
        with pytest.raises(InputError, match="time stamp t must be one real number"):
            f.step_into(bad_t, states[0])
    f.step(0, states[0])  # an int, a NumPy scalar and a 0-d array are numbers
    f.step(np.float32(0.002), states[1])
    f.step(np.array(0.004), states[2])
    assert f.backward_ticks == 0


def test_a_masked_leader_entry_is_a_missing_sample(peg, steady, clean):
    # step read the number under the mask as a pose; step_into failed with an internal TypeError
    _, t, states = steady
    n = int(15.0 * 500)
    t, states = t[:n], states[:n]
    hidden = np.zeros(states.shape, bool)
    hidden[(t >= FAULT) & (t < FAULT + 0.5), 0] = True
    masked = np.ma.masked_array(np.where(hidden, 5.0, states), mask=hidden)  # 5 m under the mask
    as_nan = np.where(hidden, np.nan, states)
    expected = peg[1].follower().run(t, as_nan)
    assert np.array_equal(peg[1].follower().run(t, masked).states, expected.states)
    f = peg[1].follower()
    poses = np.array([f.step(t[i], masked[i]).poses[0] for i in range(n)])
    assert np.array_equal(poses, expected.poses[:, 0])
    with pytest.raises(TypeError, match=r"masked array.*np\.ma\.filled"):
        peg[1].follower().step_into(0.0, masked[0])


def test_run_checks_its_arrays(peg, steady):
    from coarm.errors import InputError

    _, t, states = steady
    f = peg[1].follower()
    with pytest.raises(InputError, match="t has 50 time stamps but states has 100 rows"):
        f.run(t[:50], states[:100])
    with pytest.raises(InputError, match="t has 100 time stamps but states has 50 rows"):
        f.run(t[:100], states[:50])
    with pytest.raises(InputError, match=r"t must be a 1-D array .* got shape \(100, 1\)"):
        f.run(t[:100, None], states[:100])
    with pytest.raises(InputError, match=r"states must have shape \(k, 7\).* got shape \(100, 6\)"):
        f.run(t[:100], states[:100, :6])
    with pytest.raises(InputError, match=r"states must have shape \(k, 7\).* got shape \(700,\)"):
        f.run(t[:100], states[:100].reshape(-1))


def test_a_seven_vector_on_a_two_leader_model_is_refused(endoscope):
    from coarm.errors import InputError

    demos, model = endoscope
    f = model.follower()
    n = len(demos.task.leaders)
    assert n >= 2
    with pytest.raises(InputError, match=rf"shape \({7 * n},\) = .* per arm for {n} leader arms .* got shape \(7,\)"):
        f.step(0.0, np.zeros(7) + [0, 0, 0, 1, 0, 0, 0])


_NO_COMPILE_SCRIPT = r"""
import pickle, sys
import numpy as np
import coarm.dmp, coarm.follower, coarm.generalization, coarm.recognition
from coarm.model import fit
from coarm.scenarios import peg_transfer, standard_executions

kernels = [v for m in (coarm.dmp, coarm.follower, coarm.generalization, coarm.recognition)
           for v in vars(m).values() if hasattr(v, "signatures") and hasattr(v, "py_func")]
mode, path, generalization = sys.argv[1], sys.argv[2], sys.argv[3]
demos = peg_transfer(seed=0)
e = standard_executions(demos, seed=0)["intent-change"]
if mode == "save":
    follower = fit(demos).follower(generalization=generalization)
    before = [len(k.signatures) for k in kernels]
    demo = np.zeros(len(e.t), np.int64)
    for i in range(len(e.t)):  # the intent change switches demonstrations on the way
        follower.step_into(e.t[i], e.states[i])
        demo[i] = follower.demo
    after = [len(k.signatures) for k in kernels]
    # saved once started, shortly before the intent change's switch: the new process makes that switch
    started = int(np.flatnonzero(demo >= 0)[0]) if (demo >= 0).any() else 0
    changes = np.flatnonzero(np.diff(demo[started:]) != 0)
    assert len(changes), "the intent change made no switch"
    stop = max(started + int(changes[0]) - 10, started + 1)
    follower.reset()
    for i in range(stop):
        follower.step_into(e.t[i], e.states[i])
    with open(path, "wb") as f:
        pickle.dump((follower, stop), f)
else:
    with open(path, "rb") as f:
        follower, stop = pickle.load(f)
    before = [len(k.signatures) for k in kernels]
    for i in range(stop, len(e.t)):
        follower.step_into(e.t[i], e.states[i])
    after = [len(k.signatures) for k in kernels]
print([k.py_func.__name__ for k, a, b in zip(kernels, before, after) if a != b])
"""


@pytest.mark.skipif(not HAVE_NUMBA, reason="numba is not installed: nothing is compiled")
def test_no_kernel_compiles_on_the_control_path(tmp_path):
    # in a process of its own (in this one, other tests have compiled everything already): after
    # model.follower(), and after unpickling a follower in a new process, no tick compiles or loads a
    # kernel. The switch's nearest-sample search was warmed up on a read-only pose, which numba types
    # apart from the writable one the tick passes: the first switch compiled on the control path. And
    # the DMP read-out was warmed up only inside the step kernel: compiled afresh, a caller registers
    # its callee's signature, but loaded from numba's cache (as here, the save process having written
    # it) it does not, and an unpickled follower's first switch loaded the read-out (2.7 ms), so the
    # follower is saved shortly before the intent change's switch.
    import subprocess
    import sys

    script = tmp_path / "no_compile.py"
    script.write_text(_NO_COMPILE_SCRIPT)
    for generalization in ("none", "blend"):
        for mode in ("save", "load"):
            out = subprocess.run(
                [sys.executable, str(script), mode, str(tmp_path / "f.pkl"), generalization],
                capture_output=True, text=True, timeout=600,
            )  # fmt: skip
            assert out.returncode == 0, out.stderr
            assert out.stdout.strip() == "[]", (generalization, mode, out.stdout)


def test_the_converging_read_out_is_the_quaternion_formula(follower):
    # the per-arm float loop that replaced NumPy temporaries, against geometry's vectorized formula
    from coarm.geometry import quaternion_exp, quaternion_product

    rng = np.random.default_rng(3)
    f = follower
    f.reset()
    for scale in (1e-9, 1e-3, 0.5):
        f._offset["position"][:] = rng.normal(0.0, scale, f._offset["position"].shape)
        f._offset["rotation"][:] = rng.normal(0.0, scale, f._offset["rotation"].shape)
        got = f._converged_target().copy()
        want_p = f.dmp.position + f._offset["position"]
        want_q = quaternion_product(quaternion_exp(0.5 * f._offset["rotation"]), f.dmp.orientation)
        assert np.allclose(got[:, :3], want_p, rtol=0, atol=1e-15)
        assert np.allclose(got[:, 3:], want_q, rtol=0, atol=1e-15)
    f.reset()


def test_step_into_leaves_every_output_readable_without_allocating(peg, steady):
    # a control loop on step_into reads the whole command from the follower: the same as step's
    _, model = peg
    _, t, states = steady
    a, b = model.follower(), model.follower()
    for i in range(0, len(t), 7):
        cmd = a.step(t[i], states[i])
        b.step_into(float(t[i]), np.ascontiguousarray(states[i]))
        assert np.array_equal(b.pose, cmd.poses) and np.array_equal(b.velocity, cmd.velocity)
        assert (b.demo, b.phase, b.leader_phase, b.nu, b.status) == (
            cmd.demo, cmd.phase, cmd.leader_phase, cmd.nu, cmd.status
        )  # fmt: skip
    with pytest.raises(ValueError):
        b.velocity[0, 0] = 1.0  # a read-only view
    assert isinstance(b.demo, int) and isinstance(b.phase, float) and isinstance(b.nu, float)


@pytest.mark.parametrize("generalization", ["none", "blend"])
def test_a_new_trial_from_zero_without_reset_is_followed(peg, generalization):
    # the clock set back by more than max_gap: the stream starts again (as after a gap), where every
    # tick of the second trial used to be ignored, the follower frozen with its status "following"
    demos, model = peg
    e = simulate_operator(demos, 0, OperatorProfile(), rate=250.0)
    fresh = model.follower(generalization=generalization).run(e.t, e.states)
    f = model.follower(generalization=generalization)
    for i in range(len(e.t)):
        f.step_into(float(e.t[i]), np.ascontiguousarray(e.states[i]))
    second = np.zeros((len(e.t), 3))
    for i in range(len(e.t)):
        f.step_into(float(e.t[i]), np.ascontiguousarray(e.states[i]))
        second[i] = f.pose[0, :3]
    held = int(np.sum(e.t - e.t[0] <= model.settings.recognition.max_gap))
    assert f.backward_ticks == held and f.gap_ticks == 1  # held for max_gap of the new clock (a stray stamp?)
    # the second trial is followed to the end, as a fresh follower does, after converging from where it stood
    end = e.t >= e.t[-1] - 1.0
    assert np.max(np.linalg.norm(second[end] - fresh.states[end, :3], axis=1)) < 2e-3
    assert abs(f.phase - fresh.phase[-1]) < 0.01
    # ... along the whole way, not only at the end (a blend follower frozen at the end pose passed the above)
    path = lambda p: float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum())  # noqa: E731
    assert path(second) > 0.9 * path(fresh.states[:, :3])
    assert np.percentile(np.linalg.norm(second - fresh.states[:, :3], axis=1), 95) < 3e-3
    # a small step back (jitter, a repeated stamp) is still ignored
    f.step_into(float(e.t[-1]) - 0.01, np.ascontiguousarray(e.states[-1]))
    assert f.backward_ticks == held + 1 and f.gap_ticks == 1


def test_the_switch_offset_is_the_rotation_vector_between_the_poses(peg, steady):
    # the float path of _converge_onto, against geometry's vectorized formula
    from coarm.geometry import quaternion_conjugate, quaternion_log, quaternion_product

    _, model = peg
    _, t, states = steady
    f = model.follower()
    for i in range(0, 4000, 4):
        f.step_into(float(t[i]), np.ascontiguousarray(states[i]))
    old = f.pose.copy()
    f._converge_onto(2, 0.37)
    new = f.dmp.pose
    q_rel = quaternion_product(old[:, 3:], quaternion_conjugate(new[:, 3:]))
    q_rel *= np.where(q_rel[:, :1] < 0.0, -1.0, 1.0)
    np.testing.assert_allclose(f._offset["rotation"], 2.0 * quaternion_log(q_rel), rtol=0, atol=1e-15)
    np.testing.assert_allclose(f._offset["position"], old[:, :3] - new[:, :3], rtol=0, atol=0)


# -- demonstrations whose followers start apart; ticks coarse against a short task (black-box round 5) --


def _straight_task(followers, duration=4.0, rate=125.0):
    """One demonstration per ``(leader end, follower waypoints)``: the leader along a line, the follower
    through its waypoints (m), both eased in and out over ``duration`` s."""
    t = np.arange(int(round(duration * rate)) + 1) / rate
    s = 0.5 - 0.5 * np.cos(np.pi * t / t[-1])
    q = np.tile([1.0, 0.0, 0.0, 0.0], (len(t), 1))
    out = []
    for k, (leader_end, waypoints) in enumerate(followers):
        leader = np.asarray(leader_end, float)[None] * s[:, None]
        wp = np.asarray(waypoints, float)
        u = s * (len(wp) - 1)
        follower = np.column_stack([np.interp(u, np.arange(len(wp)), wp[:, c]) for c in range(3)])
        arms = {"leader": ArmTrajectory(np.column_stack([leader, q])),
                "follower": ArmTrajectory(np.column_stack([follower, q]))}  # fmt: skip
        out.append(Demonstration(f"d{k}", t, arms))
    return DemonstrationSet(out)


def test_a_switch_is_never_projected_ahead_of_the_leader():
    # the command stands at demonstration 0's start; demonstration 1's follower passes near there late in
    # its task. Projected onto the nearest pose, the follower was put at phase 0.75 with the leader at 0.1,
    # halted for 3 s and skipped 3/4 of the motion; it goes on from no further along than the leader
    demos = _straight_task([((0.1, 0.0, 0.0), [(0.0, 0.0, 0.0), (0.05, 0.0, 0.0)]),
                            ((0.0, 0.1, 0.0), [(0.2, 0.2, 0.0), (0.0, 0.02, 0.0), (-0.1, 0.0, 0.0)])])  # fmt: skip
    model = fit(demos)
    d = demos[1]
    t = np.arange(int(5.0 * 500)) / 500
    lead = np.column_stack([np.interp(np.minimum(t, d.t[-1]), d.t, d.arms["leader"].pose[:, c]) for c in range(7)])
    run = model.follower().run(t, lead)
    following = run.status == FOLLOWING
    assert np.all(run.demo[following] == 1)
    assert np.max(run.phase - run.leader_phase) <= 0.02
    # the leaders start alike (the follower holds, ambiguous); then it goes to the recognized path at the
    # velocity limit, 28 cm in about 2 s, and follows it to its end
    check_output(run, t)
    late = t >= 2.25
    path = np.column_stack([np.interp(t[late], d.t, d.arms["follower"].pose[:, c]) for c in range(3)])
    assert np.max(np.linalg.norm(run.poses[late, 0, :3] - path, axis=1)) < 0.002
    assert np.linalg.norm(run.poses[-1, 0, :3] - d.arms["follower"].pose[-1, :3]) < 1e-3


@pytest.mark.parametrize("speed", [0.5, 1.0])
def test_ticks_coarse_against_a_short_task_never_carry_the_follower_past_the_leader(speed):
    # a 0.6 s task streamed at 5 Hz (ticks 0.2 s, within max_gap): the catch-up gain took the follower
    # 0.22-0.38 of the task past the leader in one tick
    demos = _straight_task([((0.1, 0.0, 0.0), [(0.0, 0.0, 0.0), (0.0, 0.05, 0.0)])], duration=0.6, rate=100.0)
    model = fit(demos)
    d = demos[0]
    t = np.arange(0.0, 0.6 / speed + 1.0, 0.2)
    u = np.minimum(t * speed, 0.6)
    lead = np.column_stack([np.interp(u, d.t, d.arms["leader"].pose[:, c]) for c in range(7)])
    run = model.follower().run(t, lead)
    assert np.max(run.phase - run.leader_phase) <= 1e-9
    assert run.phase[-1] == 1.0


@pytest.mark.parametrize("hz", [30.0, 100.0])
def test_a_follower_catching_up_brakes_so_as_not_to_overshoot_the_leader(hz):
    # the follower waits for the leader's first motion, then catches up at up to 1/nu_min times its tempo;
    # the rate comes back down only at its slew limit, and at 1.5x it ran on to 0.050 (30 Hz) and 0.023
    # (100 Hz) of the task past the operator's true phase. The excess over the tempo is kept to what can be
    # braked away within the gap (follower.catch_up_limit)
    demos = _straight_task([((0.1, 0.0, 0.0), [(0.0, 0.0, 0.0), (0.0, 0.05, 0.0)]),
                            ((0.0, 0.1, 0.0), [(0.15, 0.0, 0.0), (0.15, 0.05, 0.0)])])  # fmt: skip
    model = fit(demos)
    d = demos[0]
    t = np.arange(0.0, 4.0 / 1.5 + 1.0, 1.0 / hz)
    u = np.minimum(t * 1.5, 4.0)
    lead = np.column_stack([np.interp(u, d.t, d.arms["leader"].pose[:, c]) for c in range(7)])
    run = model.follower().run(t, lead)
    assert np.max(run.phase - u / 4.0) < 0.018
    assert run.phase[-1] == 1.0


def test_catch_up_limit_is_the_braking_bound():
    from coarm.follower import catch_up_limit

    assert catch_up_limit(0.5, 0.5, 10.0, 1.0, 0.002, 8.0) == math.inf  # level: the speed law's business
    assert catch_up_limit(0.4, 0.5, 10.0, 1.0, 0.002, 8.0) == math.inf  # ahead too
    # behind by g = 1 s of demonstration: excess e with e^2/(2a) + e dt/2 = g, then e braked away at a in
    # whole ticks covers no more than g
    a, dt, g = 8.0, 0.002, 1.0
    e = catch_up_limit(0.5, 0.4, 10.0, 1.0, dt, a) - 1.0
    assert e * e / (2 * a) + e * dt / 2 == pytest.approx(g, rel=1e-12)
    travel, rate = 0.0, e
    while rate > 0.0:
        travel += rate * dt
        rate -= a * dt
    assert travel <= g + a * dt * dt  # to within the slew of one tick
    # a coarse tick: never more than the gap itself in one tick
    assert catch_up_limit(0.41, 0.0, 0.3, 0.0, 0.22, 8.0) == pytest.approx(0.41 * 0.3 / 0.22)


def _fanning_task(rate=100.0, duration=5.0, rest=0.3):
    """Two demonstrations whose leaders rest together, then part (0 and 19 degrees apart); their followers
    start 20 cm apart and run opposite ways."""
    t = np.arange(int(duration * rate) + 1) / rate
    u = np.clip((t - rest) / (duration - 2 * rest), 0.0, 1.0)
    s = u * u * (3.0 - 2.0 * u)
    q = np.tile([1.0, 0.0, 0.0, 0.0], (len(t), 1))
    out = []
    for k, (lead_dir, start, follow_dir) in enumerate([(0.0, (0.5, 0.0, 0.1), 0.0), (0.33, (0.7, 0.0, 0.06), np.pi)]):
        ld = np.array([np.cos(lead_dir), np.sin(lead_dir), 0.2])
        fd = np.array([np.cos(follow_dir), np.sin(follow_dir), -0.1])
        leader = np.array([0.0, 0.0, 0.1]) + 0.25 * s[:, None] * ld / np.linalg.norm(ld)
        follower = np.asarray(start) + 0.2 * s[:, None] * fd / np.linalg.norm(fd)
        arms = {"leader": ArmTrajectory(np.column_stack([leader, q])),
                "follower": ArmTrajectory(np.column_stack([follower, q]))}  # fmt: skip
        out.append(Demonstration(f"d{k}", t, arms))
    return DemonstrationSet(out)


def test_a_tie_holds_on_the_demonstration_it_was_on_and_does_not_move():
    # while the shared start is ambiguous the follower holds; it was switched to the runner-up on a tie,
    # and its command moved off demonstration 0's path toward demonstration 1's while reported as holding
    demos = _fanning_task()
    model = fit(demos)
    d = demos[0]
    t = np.arange(int(6.0 * 100)) / 100
    lead = np.column_stack([np.interp(t, d.t, d.arms["leader"].pose[:, c]) for c in range(7)])
    run = model.follower().run(t, lead)
    held = run.status == FOLLOWER_STATUS.index("holding-ambiguous")
    assert held.any() and np.all(run.demo == 0)
    start = d.arms["follower"].pose[0, :3]
    assert np.max(np.linalg.norm(run.poses[held, 0, :3] - start, axis=1)) < 1e-9
    assert np.linalg.norm(run.poses[-1, 0, :3] - d.arms["follower"].pose[-1, :3]) < 1e-3


# --------------------------------------------------------------------------------------
# the last-line guard: scalar channels, the velocity it reports, the tick after a gap


def leader_along(demo, timeline, rate=500.0):
    """Ticks and leader states of ``demo``'s leader path replayed along a timeline of demonstration times.

    ``timeline``: ``(seconds, from, to)`` segments; positions are interpolated between the demonstrated
    samples and quaternions normalized, so the leader is on the demonstrated path at every tick.
    """
    taus = [np.linspace(a, b, max(int(round(span * rate)), 1), endpoint=False) for span, a, b in timeline]
    tau = np.concatenate(taus)
    t = np.arange(len(tau)) / rate
    pose = demo.arms["leader"].pose.copy()
    signs = np.sign(np.sum(pose[1:, 3:] * pose[:-1, 3:], axis=1))
    pose[1:, 3:] *= np.cumprod(np.where(signs < 0.0, -1.0, 1.0))[:, None]  # one hemisphere to interpolate in
    states = np.stack([np.interp(tau, demo.t, pose[:, c]) for c in range(7)], axis=1)
    states[:, 3:] /= np.linalg.norm(states[:, 3:], axis=1, keepdims=True)
    return t, states


def demonstrated_scalars(peg):
    """The grasper's demonstrated (low, high, fastest rate) over the peg transfer's demonstrations, as arrays."""
    grasper = [(d.t, d.arms["follower"].scalars["grasper"]) for d in peg[0]]
    fastest = max((np.abs(np.diff(g)) / np.diff(t)).max() for t, g in grasper)
    return np.array([min(g.min() for _, g in grasper)]), np.array([max(g.max() for _, g in grasper)]), [fastest]


def test_scalar_channel_limits_are_the_demonstrated_range_and_fastest_rate(peg):
    from coarm.follower import scalar_channel_limits

    low, high, fastest = scalar_channel_limits(peg[1].dmps)
    want = demonstrated_scalars(peg)
    assert low[0] == want[0][0] and high[0] == want[1][0] and fastest[0] == pytest.approx(want[2][0], rel=1e-9)
    assert 0.0 <= low[0] < high[0] and fastest[0] > 0.0


def test_scalar_commands_stay_within_the_demonstrated_range_on_a_replay(peg, clean):
    # the grasper DMP rests about 0.0006 rad below the demonstrated 0 and overshoots 0.9 by 0.003: the
    # command stays within what was demonstrated
    low, high, _ = demonstrated_scalars(peg)
    assert clean.scalars.min() >= low[0] and clean.scalars.max() <= high[0]
    assert np.any(clean.scalars == low[0]) and np.any(clean.scalars == high[0])


@pytest.mark.parametrize("changes", [{}, {"switching": "crossfade"},
                                     {"switching": "crossfade", "max_angular_velocity": 0.3}])  # fmt: skip
def test_scalars_keep_their_range_and_rate_when_the_leader_repeats_a_segment(peg, changes):
    """Black-box round 7: ring-1 to 15.5 s, back to 13 s, again to 15.5 s and on.

    After the jump back the follower catches up through the grasp at the velocity limit; the grasper's
    DMP had overshot to 1.04 rad (1.38 with the cross-fade, -1.44 with it and 0.3 rad/s), demonstrated in
    [0, 0.9], moving at 17 rad/s where the fastest demonstrated is 3.3 rad/s.
    """
    demos, model = peg
    d = demos[0]
    t, states = leader_along(d, [(15.5, 0.0, 15.5), (2.5, 13.0, 15.5), (d.duration - 15.5, 15.5, d.duration)])
    follower = model.follower(**changes)
    run = follower.run(t, states)
    low, high, fastest = demonstrated_scalars(peg)
    g = run.scalars[:, 0]
    assert g.min() >= low[0] and g.max() <= high[0]
    rate = np.abs(np.diff(g)) / np.diff(t)
    assert rate.max() <= follower.settings.max_scalar_rate_factor * fastest[0] * (1 + 1e-6) + 1e-9
    assert np.isfinite(run.poses).all()
    assert steps(run)[0].max() <= follower.settings.max_linear_velocity * 0.002 * (1 + 1e-6) + 1e-12


def test_the_scalar_guard_holds_range_and_rate_through_a_fault(peg, steady):
    """A fault in a scalar's DMP state (a jump of 5 units, then NaN) reaches the command as neither a jump nor NaN."""
    _, model = peg
    _, t, states = steady
    follower = model.follower()
    low, high, fastest = demonstrated_scalars(peg)
    half = len(t) // 2
    out = np.empty(len(t))
    scalar = 3 * follower.n_followers  # the grasper's place in the DMP state
    for i in range(len(t)):
        if i == half:
            follower.dmp._state[scalar] -= 5.0  # far below the demonstrated range
        if i == half + 200:
            follower.dmp._state[scalar] += 10.0  # far above it
        if i == half + 500:
            follower.dmp._state[scalar] = np.nan
        follower.step_into(t[i], states[i])
        out[i] = follower.scalars[0]
    assert np.isfinite(out).all() and out.min() >= low[0] and out.max() <= high[0]
    limit = follower.settings.max_scalar_rate_factor * fastest[0]
    assert np.abs(np.diff(out)).max() <= limit * 0.002 * (1 + 1e-6) + 1e-12
    assert out[half + 100] == low[0] and follower.guarded_ticks > 0


def test_the_scalar_rate_limit_is_a_setting_and_zero_turns_it_off(peg, steady):
    _, model = peg
    _, t, states = steady
    low, high, fastest = demonstrated_scalars(peg)
    slow = model.follower(max_scalar_rate_factor=0.25).run(t, states)
    free = model.follower(max_scalar_rate_factor=0.0).run(t, states)
    dt = np.diff(t)
    assert (np.abs(np.diff(slow.scalars[:, 0])) / dt).max() <= 0.25 * fastest[0] * (1 + 1e-6) + 1e-9
    assert (np.abs(np.diff(free.scalars[:, 0])) / dt).max() > 0.25 * fastest[0]
    # the time scaling slows the whole follower for its grasper (the pose stays on its path), and
    # without the rate limit the range still holds
    assert slow.phase[-1] < free.phase[-1]
    assert free.scalars.min() >= low[0] and free.scalars.max() <= high[0]


def test_the_guards_reported_velocity_is_the_motion_it_commands(peg, steady):
    """Where the guard limits the pose, the velocity is the pose difference over the tick, not the DMP's."""
    _, model = peg
    _, t, states = steady
    follower = model.follower()
    half = len(t) // 2
    poses, velocity = np.empty((len(t), 7)), np.empty((len(t), 6))
    for i in range(len(t)):
        if i == half:
            follower.dmp._state[0] += 0.05  # a fault: the DMP's x jumps by 5 cm
        follower.step_into(t[i], states[i])
        poses[i], velocity[i] = follower.pose[0], follower.velocity[0]
    dt = np.diff(t)[:, None]
    moved = np.diff(poses[:, :3], axis=0) / dt
    # world-frame angular velocity: new = exp(w dt / 2) old
    turned = 2.0 * quaternion_log(quaternion_product(poses[1:, 3:], quaternion_conjugate(poses[:-1, 3:]))) / dt
    guarded = slice(half - 1, half + 90)  # about 0.2 s at the 0.25 m/s limit
    assert np.linalg.norm(moved[guarded], axis=1).min() == pytest.approx(0.25, rel=1e-6)
    assert np.abs(velocity[1:][guarded, :3] - moved[guarded]).max() <= 1e-9
    assert np.abs(velocity[1:][guarded, 3:] - turned[guarded]).max() <= 1e-9
    assert np.linalg.norm(velocity[:, :3], axis=1).max() <= 0.25 * (1 + 1e-9)


@pytest.mark.parametrize("generalization", ["none", "blend"])
def test_the_tick_after_a_gap_reports_rest(peg, steady, generalization):
    """After a gap longer than max_gap the follower starts from rest: the first tick's velocity is zero."""
    _, model = peg
    _, t, states = steady
    keep = ~((t > 10.0) & (t < 10.5))  # 0.5 s without ticks while the follower moves at ~38 mm/s
    run = model.follower(generalization=generalization).run(t[keep], states[keep])
    first = int(np.flatnonzero(t[keep] >= 10.5)[0])
    assert run.gap_ticks == 1
    assert np.linalg.norm(run.velocity[first - 1, 0, :3]) > 0.02  # it was moving
    assert np.array_equal(run.poses[first], run.poses[first - 1])  # and does not move on the tick after
    assert not run.velocity[first].any()


def test_a_gap_during_a_convergence_leaves_it_at_rest():
    """A gap longer than max_gap in the middle of a switch's convergence: the offset goes on from rest.

    The endoscope's intent change switches while both followers move; the convergence onto the new path
    carries the velocity difference as an offset. The command stood still through the gap, so that
    velocity is no longer the command's and must not move it on after the gap.
    """
    demos = endoscope_task()
    model = fit(demos)
    e = standard_executions(demos)["intent-change"]
    follower = model.follower()
    gap_from = None
    for i in range(len(e.t)):
        if gap_from is not None and e.t[i] < gap_from + 0.5:
            continue  # no ticks for 0.5 s
        follower.step_into(float(e.t[i]), e.states[i])
        if gap_from is None and follower._converging and np.abs(follower._offset["velocity"]).max() > 1e-4:
            gap_from = float(e.t[i])
        elif gap_from is not None:
            break  # the first tick after the gap
    assert gap_from is not None and follower.gap_ticks == 1
    assert not follower._offset["velocity"].any() and not follower._offset["spin"].any()
    assert not follower.velocity.any()


def test_recordings_of_one_movement_with_their_own_timing_are_followed():
    """Two recordings of each ring (peg transfers of two seeds): every in-sample replay is followed.

    Recordings of one movement differ in timing. A recognizer that held a track where the pose cannot
    time the leader to the tempo's time (a cost on a stalled track's lag, measured and not adopted)
    parted one of the eight tracks from its pose's best match; its tie's follower target moved 5 mm
    away and the follower held (ring-4 of seed 0: 40 mm off).
    """
    demos = DemonstrationSet(
        [Demonstration(f"{d.label}-s{seed}", d.t, dict(d.arms)) for seed in (0, 1) for d in peg_transfer(seed=seed)],
    )
    model = fit(demos)
    f = model.follower()
    for j in range(len(demos)):
        e = simulate_operator(demos, j, OperatorProfile(), rate=500.0, seed=1)
        run = f.run(e.t, e.states)
        m = score_run(demos, e, run)
        assert m["position_error_mm"]["max"] < 5.0, (demos.labels[j], m["position_error_mm"])
        assert not np.any(run.status == FOLLOWER_STATUS.index("holding-ambiguous")), demos.labels[j]


def test_a_pause_just_before_a_dwell_does_not_run_the_follower_into_it(peg):
    """An operator pausing 3 s at the slow end of a reach, within a millimetre of the dwell's pose.

    There the leader moves too slowly to time the operator, so the tempo carries the last motion's; a
    recognizer that charged a track for lagging behind that tempo (measured and not adopted) pushed it
    into the dwell while the operator stood still: 0.05 of the task ahead at 0.4x, 35 mm p95.
    """
    demos, model = peg
    d = demos[1]
    v = leader_speed(d, demos.task.leaders)
    start = d.t[np.argmax((d.t > 7.5) & (v < 0.005))]  # the handover dwell
    at = start - 0.05
    while v[np.searchsorted(d.t, at)] < 0.006:  # where the leader still moves, so that a pause is one
        at -= 0.01
    e = simulate_operator(demos, 1, OperatorProfile(speed=0.4, pauses=((at / d.t[-1], 3.0),)), rate=500.0, seed=1)
    m = score_run(demos, e, model.follower().run(e.t, e.states))
    assert m["overtake_max"] <= 0.02, m["overtake_max"]
    assert m["position_error_mm"]["p95"] < 5.0, m["position_error_mm"]


def test_a_pause_well_before_a_dwell_leaves_the_tempo_of_the_motion_after_it(peg):
    """An operator pausing 3 s 0.4 s of the demonstration before the handover dwell, at 1x.

    The 0.35 s of motion after the pause is all the tempo fit sees before the dwell stops the
    measurements; with the pause's zeros in the 0.5 s fit the dwell was gone through at 0.37x
    (60-64 mm p95 on both rings). The standstill leaves the fit once 0.1 s of motion follows it.
    """
    demos, model = peg
    for j in (0, 1):
        d = demos[j]
        v = leader_speed(d, demos.task.leaders)
        start = d.t[np.argmax((d.t > 7.5) & (v < 0.005))]  # the handover dwell
        e = simulate_operator(
            demos, j, OperatorProfile(speed=1.0, pauses=(((start - 0.4) / d.t[-1], 3.0),)), rate=500.0, seed=1
        )
        m = score_run(demos, e, model.follower(tempo_standstill=0.1).run(e.t, e.states))
        assert m["overtake_max"] <= 0.02, (j, m["overtake_max"])
        assert m["position_error_mm"]["p95"] < 10.0, (j, m["position_error_mm"])


def test_the_standstill_rule_is_off_by_default_as_it_runs_ahead_of_an_operator_slowing_into_a_dwell(peg):
    """A pause 0.3 s before the end of ring-1's last reach, then slowing from 1.6x to 0.8x into the final dwell.

    The pause's zeros in the tempo fit happen to cancel the lead that slowing at the end of a motion
    gives (the limitation of carrying the last motion's tempo into a dwell): 0.003 of the task ahead.
    Fitted to the faster motion since the pause alone, the rate carried into the 7 s dwell is 1.03
    for an operator at 0.8: 0.067 ahead. Should a rule leave the standstill out without that lead,
    this test says to reconsider the default.
    """
    demos, model = peg
    d = demos[0]
    moving = leader_speed(d, demos.task.leaders) >= 0.02  # where the pose times the operator
    last = np.flatnonzero(moving & (d.t < 0.7 * d.t[-1]))[-1]  # the end of the reach into the final dwell
    end = d.t[last] / d.t[-1]
    pause = end - 0.3 / d.t[-1]
    profile = OperatorProfile(speed=((0.0, 1.6), (pause, 1.6), (end, 0.8), (1.0, 0.8)), pauses=((pause, 0.6),))
    e = simulate_operator(demos, 0, profile, rate=500.0, seed=0)
    ahead = {}
    for standstill in (0.0, 0.1):
        run = model.follower(tempo_standstill=standstill).run(e.t, e.states)
        ahead[standstill] = score_run(demos, e, run)["overtake_max"]
    assert ahead[0.0] <= 0.02 < 0.04 < ahead[0.1], ahead
    assert model.settings.recognition.tempo_standstill == 0.0


# --------------------------------------------------------------------------------------
# the compiled tick (numba) against the methods it stands for


def _two_follower_peg(demos):
    """The peg transfer with a second follower arm 10 cm aside, its grasper the mirror of the first's."""
    out = []
    for d in demos:
        arm = d.arms["follower"]
        right_pose = arm.pose.copy()
        right_pose[:, 0] += 0.1
        right = ArmTrajectory(pose=right_pose, scalars={"grasper": 0.9 - arm.scalars["grasper"]})
        out.append(Demonstration(d.label, d.t, {"leader": d.arms["leader"], "left": arm, "right": right}))
    return DemonstrationSet(out, Task(("leader",), ("left", "right")))


def _lockstep(model, t, states, changes, fault=None):
    """Step a follower with the compiled tick and one with the methods through a stream; assert equal commands.

    ``fault(follower, i)`` may change both followers' states before tick ``i`` (the same way).
    Returns the compiled follower.
    """
    fused, methods = model.follower(**changes), model.follower(**changes)
    assert fused._fused
    methods._fused = False
    for i in range(len(t)):
        for f in (fused, methods):
            if fault is not None:
                fault(f, i)
            f.step_into(t[i], states[i])
        for name in ("_pose", "_velocity", "_scalars", "_last_step"):
            assert np.array_equal(getattr(fused, name), getattr(methods, name), equal_nan=True), (name, i, t[i])
        assert (fused._rate, fused._nu, fused._status, fused._converging, fused.dmp.demo, fused.guarded_ticks) == (
            methods._rate, methods._nu, methods._status, methods._converging, methods.dmp.demo, methods.guarded_ticks
        ), i  # fmt: skip
        assert np.array_equal(fused.dmp._state, methods.dmp._state, equal_nan=True), i
    return fused


def _jump_the_dmp(at, by):
    def fault(follower, i):
        if i == at:
            follower.dmp._state[0] += by  # the first follower's x: the guard's interpolation takes over
            follower.dmp._state[3 * follower.n_followers] = np.nan  # and a NaN grasper: held

    return fault


def _offset_the_command(at):
    def fault(follower, i):
        if i == at:  # a convergence from an offset in every part: position, rotation, scalars and their rates
            for k, value in enumerate(follower._offset.values()):
                value[:] = 0.01 * (k + 1)
            follower._converging = True

    return fault


@pytest.mark.skipif(not HAVE_NUMBA, reason="the compiled tick needs numba (pip install 'coarm[fast]')")
@pytest.mark.parametrize("case", ["intent-change", "limits", "crossfade-no-feedforward", "two-followers",
                                  "two-leaders"])  # fmt: skip
def test_the_compiled_tick_gives_the_methods_command_to_the_last_bit(peg, case):
    """The compiled tick (_tick_loops) and _advance + _read_out: the same command, rate and DMP state, every tick.

    Switches and the convergence after them, the rate capped by velocity, acceleration and scalar rate
    limits, the guard's interpolation after a fault in the DMP state (finished by the methods) and the
    scalar guard, pauses without feed-forward, several follower arms each with a grasper, two leaders.
    """
    demos, model = peg
    fault = None
    changes = {}
    if case == "intent-change":
        e = standard_executions(demos)["intent-change"]
        t, states = e.t, e.states
        fault = _offset_the_command(len(t) // 4)
    elif case == "limits":
        t, states = leader_along(demos[0], [(15.5, 0.0, 15.5), (2.5, 13.0, 15.5), (3.0, 15.5, 18.5)])
        changes = {"max_linear_velocity": 0.02, "max_angular_velocity": 0.3, "max_scalar_rate_factor": 0.25,
                   "max_linear_acceleration": 0.2}  # fmt: skip
        fault = _jump_the_dmp(len(t) // 3, 0.05)
    elif case == "crossfade-no-feedforward":
        e = standard_executions(demos)["slow-pauses"]
        t, states = e.t[:6000], e.states[:6000]
        changes = {"switching": "crossfade", "feedforward": False}
    elif case == "two-followers":
        two = _two_follower_peg(demos)
        model = fit(two)
        e = standard_executions(two)["intent-change"]
        t, states = e.t[::2], e.states[::2]  # 250 Hz
        fault = _jump_the_dmp(len(t) // 2, -0.03)
    else:
        endoscope = endoscope_task()
        model = fit(endoscope)
        e = standard_executions(endoscope)["fast"]
        t, states = e.t, e.states
    fused = _lockstep(model, t, states, changes, fault)
    if case in ("limits", "two-followers"):
        assert fused.guarded_ticks > 0  # the guard had something to do
    if case in ("intent-change", "two-followers"):
        assert fused.recognizer.result.updates > 0
