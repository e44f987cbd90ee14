import csv
import math

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation, Slerp

from coarm import SettingsError, Task, cli
from coarm.geometry import matrix_from_quaternion, quaternion_angle
from coarm.io import read_demonstrations, read_leader_stream, write_demonstrations
from coarm.scenarios import (
    GRASPER_OPEN,
    OperatorProfile,
    endoscope_task,
    follower_at_phase,
    leader_speed,
    moving_phase,
    peg_transfer,
    pose_at_phase,
    simulate_operator,
    standard_executions,
    state_at_phase,
    truth_columns,
)


@pytest.fixture(scope="module")
def pegs():
    return peg_transfer()


@pytest.fixture(scope="module")
def suite(pegs):
    return standard_executions(pegs)


@pytest.fixture(scope="module")
def endoscope():
    return endoscope_task()


def _path_length(pose):
    return float(np.sum(np.linalg.norm(np.diff(pose[:, :3], axis=0), axis=1)))


def _still_runs(x, tol=0.0):
    """(start, stop) index ranges where consecutive rows of x are equal (within tol)."""
    same = np.all(np.abs(np.diff(x, axis=0)) <= tol, axis=1)
    edges = np.flatnonzero(np.diff(np.concatenate([[0], same.astype(int), [0]])))
    return list(zip(edges[::2], edges[1::2] + 1))


# -- peg-transfer demonstrations -----------------------------------------------------------


def test_peg_transfer_has_the_papers_scale(pegs):
    assert pegs.labels == ["ring-1", "ring-2", "ring-3", "ring-4"]
    assert pegs.task == Task()
    assert 10_800 <= pegs.n_samples <= 11_500  # the paper: m = 11 135
    assert np.all((pegs.durations > 20.0) & (pegs.durations < 25.0))
    assert pegs.sample_period == pytest.approx(1 / 125)
    assert pegs.scalar_channels("follower") == ["grasper"]
    assert pegs.scalar_channels("leader") == []


def test_every_demo_starts_and_ends_at_the_shared_rest_poses(pegs):
    for arm in ("leader", "follower"):
        rest = pegs[0].arms[arm].pose[0]
        for d in pegs:
            assert np.array_equal(d.arms[arm].pose[0], rest)
            assert np.array_equal(d.arms[arm].pose[-1], rest)


def test_quaternions_are_unit(pegs):
    for d in pegs:
        for arm in ("leader", "follower"):
            q = d.arms[arm].orientation
            assert np.max(np.abs(np.linalg.norm(q, axis=1) - 1.0)) < 1e-12


def test_grasper_opens_and_closes_twice(pegs):
    for d in pegs:
        g = d.arms["follower"].scalars["grasper"]
        assert g[0] == 0.0 and g[-1] == 0.0
        assert g.max() == pytest.approx(GRASPER_OPEN)
        opens = np.flatnonzero((g[1:] > 0.45) & (g[:-1] <= 0.45))
        closes = np.flatnonzero((g[1:] < 0.45) & (g[:-1] >= 0.45))
        assert len(opens) == 2 and len(closes) == 2  # at the handover and at the peg
        # it holds the ring (partly closed, not shut) between the handover and the placing
        assert np.any(np.abs(g[closes[0] + 1 : opens[1]] - 0.08) < 1e-9)


def test_surgical_scale_workspace_and_orientation_changes(pegs):
    for arm in ("leader", "follower"):
        p = np.concatenate([d.arms[arm].position for d in pegs])
        q0 = pegs[0].arms[arm].orientation[0]
        angle = np.concatenate([quaternion_angle(d.arms[arm].orientation, q0) for d in pegs])
        assert np.degrees(angle.max()) > 30.0  # wrist rotations of tens of degrees
        assert np.degrees(angle.max()) < 120.0
        assert np.ptp(p[:, 2]) > 0.05  # down to the rings and up again
    both = np.concatenate([d.state(["leader", "follower"]) for d in pegs])
    extent = np.ptp(np.concatenate([both[:, :3], both[:, 7:10]]), axis=0)
    assert 0.10 <= extent[0] <= 0.16 and extent[1] <= 0.10 and extent[2] <= 0.10
    # the four rings are picked at different places a couple of centimetres apart
    grasp = [d.arms["leader"].position[np.argmin(d.arms["leader"].position[:, 2])] for d in pegs]
    gaps = [np.linalg.norm(a - b) for i, a in enumerate(grasp) for b in grasp[i + 1 :]]
    assert min(gaps) > 0.015


def test_motion_is_smooth_and_human_paced(pegs):
    for d in pegs:
        for arm in ("leader", "follower"):
            p = d.arms[arm].position
            v = np.linalg.norm(np.diff(p, axis=0), axis=1) * 125
            assert v.max() < 0.15  # m/s
            acc = np.linalg.norm(np.diff(np.diff(p, axis=0), axis=0), axis=1) * 125**2
            assert acc.max() < 1.0  # m/s^2: no jumps anywhere


def test_the_hard_cases_are_there(pegs):
    for d in pegs:
        lead = d.arms["leader"].pose
        follow = d.arms["follower"].pose
        runs = _still_runs(lead)
        # the final rest dwell: the leader waits at rest (>= 5 s) while the follower places the ring
        last = runs[-1]
        assert last[1] == d.n_samples and (last[1] - last[0]) / 125 > 5.0
        assert _path_length(follow[last[0] : last[1]]) > 0.08
        # the handover dwell: mid-task, the leader holds still >= 2 s while the follower comes
        mid = [r for r in runs[1:-1] if (r[1] - r[0]) / 125 > 2.0]
        assert len(mid) == 1
        a, b = mid[0]
        assert _path_length(follow[a:b]) > 0.04
    # ... at a handover point all demos share (nearly)
    points = []
    for d in pegs:
        a, _ = [r for r in _still_runs(d.arms["leader"].pose)[1:-1] if (r[1] - r[0]) / 125 > 2.0][0]
        points.append(d.arms["leader"].position[a])
    assert np.max(np.ptp(points, axis=0)) < 0.004


def test_variation_between_seeds_is_millimetres():
    # timing, grasp points and wander vary with the seed; where the rings are does not
    grasps = []
    for seed in range(5):
        demos = peg_transfer(seed=seed)
        grasps.append([d.arms["leader"].position[np.argmin(d.arms["leader"].position[:, 2])] for d in demos])
    spread = np.ptp(np.array(grasps), axis=0)  # (ring, xyz)
    assert np.all(spread.max(axis=1) < 0.004)
    assert np.all(spread.max(axis=1) > 0.0002)


def test_csv_round_trip_is_exact(pegs, tmp_path):
    path = tmp_path / "demos.csv"
    write_demonstrations(path, pegs)
    back = read_demonstrations(path)
    assert back.labels == pegs.labels
    for a, b in zip(pegs, back):
        assert np.array_equal(a.t, b.t)
        for arm in ("leader", "follower"):
            assert np.array_equal(a.arms[arm].pose, b.arms[arm].pose)
        assert np.array_equal(a.arms["follower"].scalars["grasper"], b.arms["follower"].scalars["grasper"])


def test_seeded_and_reproducible(pegs):
    again = peg_transfer(seed=0)
    other = peg_transfer(seed=1)
    for a, b, c in zip(pegs, again, other):
        assert np.array_equal(a.t, b.t)
        for arm in ("leader", "follower"):
            assert np.array_equal(a.arms[arm].pose, b.arms[arm].pose)
        assert np.array_equal(a.arms["follower"].scalars["grasper"], b.arms["follower"].scalars["grasper"])
        assert a.n_samples != c.n_samples or not np.array_equal(a.arms["leader"].pose, c.arms["leader"].pose)


def test_the_motion_does_not_depend_on_the_sample_rate(pegs):
    fine = peg_transfer(rate=250.0)
    for a, b in zip(pegs, fine):
        n = min(a.n_samples, (b.n_samples + 1) // 2)
        for arm in ("leader", "follower"):
            assert np.allclose(a.arms[arm].pose[:n], b.arms[arm].pose[: 2 * n : 2], atol=1e-12)


@pytest.mark.parametrize(
    "bad", [{"seed": -1}, {"seed": 1.5}, {"rate": 0.0}, {"rate": float("nan")}, {"rate": 1.0}, {"rate": 20000.0}]
)
def test_bad_generator_arguments_are_settings_errors(bad):
    with pytest.raises(SettingsError):
        peg_transfer(**bad)


def test_scenario_rates_faster_than_a_model_takes_are_refused_at_once(tmp_path, capsys):
    # --rate 20000 wrote demonstrations coarm fit then refused; --control-rate 1e6 ran for minutes
    for option, value, what in (("--rate", "20000", "sample rate"), ("--control-rate", "1e6", "control rate")):
        out = tmp_path / option.strip("-")
        capsys.readouterr()
        assert cli.main(["scenario", "peg-transfer", "-o", str(out), option, value]) == 1
        err = capsys.readouterr().err.strip().splitlines()
        assert err == [f"coarm scenario: error: {what} {float(value)!r} Hz is faster than the 10000 Hz a model takes"]
        assert not out.exists()


# -- interpolation helpers -----------------------------------------------------------------


def test_pose_at_phase_matches_a_scipy_reference(pegs):
    d = pegs[2]
    phase = np.random.default_rng(0).uniform(0, 1, 300)
    got = pose_at_phase(d, "follower", phase)
    tq = phase * d.duration
    p = d.arms["follower"].pose
    for c in range(3):
        assert np.allclose(got[:, c], np.interp(tq, d.t, p[:, c]), atol=1e-15)
    ref = Slerp(d.t, Rotation.from_quat(p[:, [4, 5, 6, 3]]))(tq)
    assert np.max(quaternion_angle(got[:, 3:], ref.as_quat()[:, [3, 0, 1, 2]])) < 1e-6
    # the samples themselves at the sample times
    assert np.allclose(pose_at_phase(d, "follower", d.phase), p, atol=1e-15)


def test_follower_at_phase_gives_every_follower_channel(pegs):
    poses, scalars = follower_at_phase(pegs, "ring-2", np.array([0.0, 0.5, 1.0]))
    d = pegs["ring-2"]
    assert np.array_equal(poses["follower"][0], d.arms["follower"].pose[0])
    assert np.array_equal(poses["follower"][2], d.arms["follower"].pose[-1])
    assert scalars["follower"]["grasper"].shape == (3,)


# -- the simulated operator ----------------------------------------------------------------


def test_standard_suite_covers_the_operators(suite, pegs):
    assert set(suite) == {"steady", "slow-pauses", "fast", "wander", "noisy", "intent-change", "hard"}
    assert len({e.demo_labels[0] for e in suite.values()}) >= 4  # every demo replayed somewhere
    for e in suite.values():
        assert e.rate == 500.0
        assert np.allclose(np.diff(e.t), 1 / 500)
        assert e.states.shape == (e.n_ticks, 7)
        assert e.phase[0] == 0.0 and e.phase[-1] > 0.999
    assert suite["steady"].duration == pytest.approx(pegs[0].duration, abs=0.003)


def test_true_phase_is_monotone_and_constant_in_pauses(suite):
    for e in suite.values():
        assert np.all(np.diff(e.phase) >= 0.0)
        assert np.all((e.phase >= 0.0) & (e.phase <= 1.0))
        runs = np.flatnonzero(np.diff(np.concatenate([[0], e.paused.astype(int), [0]])))
        for a, b in zip(runs[::2], runs[1::2]):
            assert np.all(e.phase[a:b] == e.phase[a])
            assert np.all(e.clean_states[a:b] == e.clean_states[a])  # the leader holds exactly still
            assert np.all(e.follower_poses["follower"][a:b] == e.follower_poses["follower"][a])
            assert np.all(e.speed[a:b] == 0.0)


def test_pauses_last_as_long_as_asked_and_sit_where_the_leader_moves(suite, pegs):
    e = suite["slow-pauses"]
    runs = np.flatnonzero(np.diff(np.concatenate([[0], e.paused.astype(int), [0]])))
    starts, stops = runs[::2], runs[1::2]
    assert [round((b - a) / e.rate, 2) for a, b in zip(starts, stops)] == [1.5, 3.0]
    for (at, _), a in zip(e.profile.pauses, starts):
        assert e.phase[a] == at
        d = pegs[int(e.demo[a])]
        v = np.interp(at * d.duration, d.elapsed, leader_speed(d, ["leader"]))
        assert v > 0.02  # in mid-motion, not in a dwell
        # the operator slows down into the pause instead of stopping dead
        before = e.clean_states[a - 100 : a + 1, :3]
        steps = np.linalg.norm(np.diff(before, axis=0), axis=1)
        assert steps[-1] < 1e-6 < steps[0]


def test_noise_free_leader_is_the_demo_at_the_true_phase(suite, pegs):
    for name in ("steady", "slow-pauses", "fast", "wander"):
        e = suite[name]
        d = pegs[int(e.demo[0])]
        assert np.array_equal(e.states, e.clean_states)
        assert np.array_equal(e.clean_states, state_at_phase(d, ["leader"], e.phase))
        # and against an independent reference interpolation
        tq = e.phase * d.duration
        for c in range(3):
            assert np.allclose(e.clean_states[:, c], np.interp(tq, d.t, d.arms["leader"].pose[:, c]), atol=1e-15)
        ref = Slerp(d.t, Rotation.from_quat(d.arms["leader"].pose[:, [4, 5, 6, 3]]))(np.minimum(tq, d.t[-1]))
        assert np.max(quaternion_angle(e.clean_states[:, 3:], ref.as_quat()[:, [3, 0, 1, 2]])) < 1e-6


def test_follower_truth_is_the_demonstrated_follower_at_the_true_phase(suite, pegs):
    for e in suite.values():
        for j in np.unique(e.demo):
            on = e.demo == j
            d = pegs[int(j)]
            tq = e.phase[on] * d.duration
            for c in range(3):
                want = np.interp(tq, d.t, d.arms["follower"].pose[:, c])
                assert np.allclose(e.follower_poses["follower"][on, c], want, atol=1e-15)
            want = np.interp(tq, d.t, d.arms["follower"].scalars["grasper"])
            assert np.allclose(e.follower_scalars["follower"]["grasper"][on], want, atol=1e-15)


def test_speed_measured_from_the_truth_matches_the_profile(suite, pegs):
    for name, factor in (("steady", 1.0), ("fast", 1.6), ("slow-pauses", 0.5)):
        e = suite[name]
        tau = pegs[int(e.demo[0])].duration
        measured = np.diff(e.phase) * e.rate * tau
        cruising = (np.abs(e.speed[:-1] - factor) < 1e-12) & (np.abs(e.speed[1:] - factor) < 1e-12)
        assert cruising.mean() > 0.8
        assert np.allclose(measured[cruising & (e.phase[1:] < 1)], factor, rtol=1e-3)
    e = suite["wander"]
    tau = pegs[int(e.demo[0])].duration
    measured = np.diff(e.phase) * e.rate * tau
    mid = 0.5 * (e.speed[1:] + e.speed[:-1])
    assert np.allclose(measured[e.phase[1:] < 1], mid[e.phase[1:] < 1], rtol=2e-3)
    assert e.speed.min() < 0.6 and e.speed.max() > 1.8 and np.all((e.speed >= 0.5 - 1e-9) & (e.speed <= 2.0 + 1e-9))
    # it wanders smoothly: no jumps of the speed factor from one tick to the next
    assert np.max(np.abs(np.diff(e.speed))) < 0.01


def test_time_map_agrees_with_integrating_the_speed_ode(pegs):
    # reference: RK4 on d(phase)/dt = speed(phase) / tau, one tick at a time
    def speed(phase):
        return 1.0 + 0.6 * np.sin(2 * np.pi * 3 * phase)

    e = simulate_operator(pegs, 3, OperatorProfile(speed=speed), rate=200.0)
    tau = pegs[3].duration
    phase = np.zeros(e.n_ticks)
    dt = 1 / 200.0
    for k in range(1, e.n_ticks):
        p = phase[k - 1]
        k1 = speed(p) / tau
        k2 = speed(p + 0.5 * dt * k1) / tau
        k3 = speed(p + 0.5 * dt * k2) / tau
        k4 = speed(p + dt * k3) / tau
        phase[k] = min(p + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4), 1.0)
    assert np.max(np.abs(phase - e.phase)) < 1e-5
    assert np.allclose(e.speed, speed(e.phase))


def test_intent_change_lands_on_the_other_demo(suite, pegs):
    e = suite["intent-change"]
    a, b = int(e.demo[0]), int(e.demo[-1])
    assert (pegs.labels[a], pegs.labels[b]) == ("ring-1", "ring-4")
    sw = np.flatnonzero(e.switching)
    start, stop = sw[0], sw[-1] + 1
    assert (stop - start) / e.rate == pytest.approx(1.0, abs=0.003)
    assert np.all(e.demo[:start] == a) and np.all(e.demo[start:] == b)
    assert np.all(np.diff(e.phase) >= 0)
    assert e.phase[start - 1] < e.profile.switch_at_phase <= e.phase[start]
    # before the switch on A's path, after the blend exactly on B's path
    assert np.array_equal(e.clean_states[:start], state_at_phase(pegs[a], ["leader"], e.phase[:start]))
    assert np.array_equal(e.clean_states[stop:], state_at_phase(pegs[b], ["leader"], e.phase[stop:]))
    # the blend takes the leader a long way (the paths to ring 1 and ring 4 diverge) without a jump
    on_a = state_at_phase(pegs[a], ["leader"], e.phase[stop - 1 : stop])
    assert np.linalg.norm(on_a[0, :3] - e.clean_states[stop - 1, :3]) > 0.01
    steps = np.linalg.norm(np.diff(e.clean_states[start - 5 : stop + 5, :3], axis=0), axis=1)
    assert steps.max() < 0.5e-3
    q = e.clean_states[start - 5 : stop + 5, 3:]
    assert np.degrees(np.max(quaternion_angle(q[1:], q[:-1]))) < 0.5
    # the follower truth follows B from the start of the switch; both demos' followers still rest here
    assert np.allclose(e.follower_poses["follower"][start - 1], e.follower_poses["follower"][start])


def test_pauses_on_both_sides_of_an_intent_change(pegs):
    first = moving_phase(pegs[0], ["leader"], 0.0, 0.08)
    later = moving_phase(pegs[2], ["leader"], 0.25, 0.5)
    profile = OperatorProfile(
        speed=np.float64(1.2), pauses=[(later, 2.0), (first, 1.0)], switch_to="ring-3", switch_at_phase=0.12
    )
    e = simulate_operator(pegs, "ring-1", profile)
    assert profile.pauses == ((first, 1.0), (later, 2.0))
    assert np.all(np.diff(e.phase) >= 0)
    runs = np.flatnonzero(np.diff(np.concatenate([[0], e.paused.astype(int), [0]])))
    starts, stops = runs[::2], runs[1::2]
    assert [round((b - a) / e.rate, 2) for a, b in zip(starts, stops)] == [1.0, 2.0]
    assert [pegs.labels[e.demo[a]] for a in starts] == ["ring-1", "ring-3"]
    assert e.phase[starts[0]] == first and e.phase[starts[1]] == later
    assert not np.any(e.paused & e.switching)
    with pytest.raises(SettingsError, match="blend"):
        simulate_operator(pegs, 0, OperatorProfile(pauses=[(0.13, 1.0)], switch_to=2, switch_at_phase=0.12))


def test_sign_flips_change_no_rotation(pegs):
    e = simulate_operator(pegs, 1, OperatorProfile(sign_flip_probability=0.3), seed=3)
    q, qc = e.states[:, 3:], e.clean_states[:, 3:]
    flipped = np.all(q == -qc, axis=1)
    assert np.all(flipped | np.all(q == qc, axis=1))
    assert np.array_equal(e.states[:, :3], e.clean_states[:, :3])
    assert abs(flipped.mean() - 0.3) < 4 * math.sqrt(0.3 * 0.7 / e.n_ticks)
    assert np.max(quaternion_angle(q, qc)) < 1e-6
    assert np.allclose(matrix_from_quaternion(q), matrix_from_quaternion(qc), atol=1e-12)


def test_noise_has_the_asked_size(suite):
    e = suite["noisy"]
    err = e.states[:, :3] - e.clean_states[:, :3]
    assert np.allclose(err.std(axis=0), 0.0005, rtol=0.05)
    assert np.allclose(err.mean(axis=0), 0.0, atol=3e-5)
    angle = quaternion_angle(e.states[:, 3:], e.clean_states[:, 3:])
    # a rotation vector with three N(0, s^2) components: mean angle s * sqrt(8 / pi)
    assert angle.mean() == pytest.approx(math.radians(0.5) * math.sqrt(8 / math.pi), rel=0.05)
    flips = np.sum(e.states[:, 3:] * e.clean_states[:, 3:], axis=1) < 0
    assert 0.08 < flips.mean() < 0.12


def test_executions_are_reproducible(pegs, suite):
    again = standard_executions(pegs)
    other = standard_executions(pegs, seed=1)
    for name, e in suite.items():
        assert np.array_equal(e.states, again[name].states)
        assert np.array_equal(e.phase, again[name].phase)
    assert not np.array_equal(suite["noisy"].states, other["noisy"].states)
    assert not np.array_equal(suite["wander"].phase, other["wander"].phase)


def test_a_pause_inside_a_dwell_is_refused(pegs):
    d = pegs[0]
    runs = _still_runs(d.arms["leader"].pose)
    a, b = [r for r in runs[1:-1] if (r[1] - r[0]) / 125 > 2.0][0]
    inside = float(d.phase[(a + b) // 2])
    with pytest.raises(SettingsError, match="dwell"):
        simulate_operator(pegs, 0, OperatorProfile(pauses=((inside, 1.0),)))


@pytest.mark.parametrize(
    "kwargs",
    [
        {"speed": 0.0},
        {"speed": -1.0},
        {"speed": ((0.5, 1.0), (0.2, 1.0))},
        {"wander": (2.0, 0.5)},
        {"pauses": ((1.5, 1.0),)},
        {"pauses": ((0.2, -1.0),)},
        {"position_noise": -0.1},
        {"sign_flip_probability": 1.5},
        {"switch_to": 1},
        {"switch_at_phase": 0.3},
        {"switch_blend": 0.0},
        {"pause_ramp": float("nan")},
    ],
)
def test_bad_profiles_are_settings_errors(kwargs):
    with pytest.raises(SettingsError):
        OperatorProfile(**kwargs)


def test_profiles_that_do_not_fit_the_demo_are_settings_errors(pegs):
    p = moving_phase(pegs[0], ["leader"], 0.02, 0.25)
    with pytest.raises(SettingsError, match="overlap"):
        simulate_operator(pegs, 0, OperatorProfile(pauses=((p, 1.0), (p + 1e-4, 1.0))))
    with pytest.raises(SettingsError, match="no change of intent"):
        simulate_operator(pegs, 0, OperatorProfile(switch_to="ring-1", switch_at_phase=0.1))
    with pytest.raises(SettingsError, match="no demonstration"):
        simulate_operator(pegs, "ring-9")
    with pytest.raises(SettingsError, match="positive, finite"):
        simulate_operator(pegs, 0, OperatorProfile(speed=lambda ph: 1.0 - 2.0 * ph))


def test_speed_knots_and_callables(pegs):
    knots = simulate_operator(pegs, 0, OperatorProfile(speed=((0.0, 0.5), (1.0, 1.5))))
    fn = simulate_operator(pegs, 0, OperatorProfile(speed=lambda ph: 0.5 + ph))
    assert np.allclose(knots.phase, fn.phase, atol=1e-12)
    assert knots.speed[0] == pytest.approx(0.5) and knots.speed[-1] == pytest.approx(1.5, rel=1e-3)


@settings(max_examples=25)
@given(
    speed=st.floats(0.3, 3.0),
    pause=st.floats(0.2, 4.0),
    window=st.sampled_from([(0.02, 0.25), (0.25, 0.5), (0.5, 0.75)]),
    demo=st.integers(0, 3),
    rate=st.sampled_from([125.0, 500.0, 1000.0]),
    seed=st.integers(0, 2**31),
)
# the ramp into the pause once rounded 5.6e-17 past the pause's phase, and the running maximum carried it into the pause
@example(speed=1.78125, pause=1.0, window=(0.25, 0.5), demo=1, rate=500.0, seed=174)
def test_ground_truth_is_consistent_for_any_profile(pegs, speed, pause, window, demo, rate, seed):
    at = moving_phase(pegs[demo], ["leader"], *window)
    profile = OperatorProfile(speed=speed, wander=(0.7, 1.4), pauses=((at, pause),), position_noise=1e-4)
    e = simulate_operator(pegs, demo, profile, rate=rate, seed=seed)
    assert np.all(np.diff(e.phase) >= 0)
    assert e.phase[-1] > 1 - 2.0 * 1.4 * speed / (rate * pegs[demo].duration)
    assert round(e.paused.sum() / rate, 6) == pytest.approx(pause, abs=1.5 / rate)
    assert np.all(e.phase[e.paused] == at)
    assert np.array_equal(e.clean_states, state_at_phase(pegs[demo], ["leader"], e.phase))
    assert not np.array_equal(e.states, e.clean_states)


# -- three arms: two tools lead an endoscope -----------------------------------------------


def test_endoscope_task_has_two_leaders_and_a_camera(endoscope):
    assert endoscope.task == Task(("tool_a", "tool_b"), ("camera",))
    assert endoscope.labels == ["site-1", "site-2", "site-3"]
    assert np.all((endoscope.durations > 10) & (endoscope.durations < 20))
    for arm in ("tool_a", "tool_b", "camera"):
        rest = endoscope[0].arms[arm].pose[0]
        for d in endoscope:
            assert np.allclose(d.arms[arm].pose[0], rest, atol=1e-12)
            assert np.allclose(d.arms[arm].pose[-1], rest, atol=1e-12)


def test_camera_keeps_both_tools_in_view(endoscope):
    for d in endoscope:
        cam = d.arms["camera"].pose
        axis = matrix_from_quaternion(cam[:, 3:])[:, :, 2]
        mid = 0.5 * (d.arms["tool_a"].position + d.arms["tool_b"].position)
        to_mid = mid - cam[:, :3]
        to_mid /= np.linalg.norm(to_mid, axis=1, keepdims=True)
        off_axis = np.degrees(np.arccos(np.clip(np.sum(axis * to_mid, axis=1), -1, 1)))
        assert off_axis.max() < 25.0  # a lagging camera, but the tools stay in a 50-degree field of view
        assert np.linalg.norm(np.ptp(cam[:, :3], axis=0)) > 0.03  # it does follow them


def test_simulator_works_with_several_leaders(endoscope):
    ex = standard_executions(endoscope)
    assert set(ex) == {"steady", "slow-pauses", "fast", "wander", "noisy", "intent-change", "hard"}
    for e in ex.values():
        assert e.leaders == ("tool_a", "tool_b") and e.followers == ("camera",)
        assert e.states.shape == (e.n_ticks, 14)
        assert e.follower_poses["camera"].shape == (e.n_ticks, 7)
        assert e.follower_scalars["camera"] == {}
        assert np.all(np.diff(e.phase) >= 0)
    steady = ex["steady"]
    assert np.array_equal(steady.clean_states, state_at_phase(endoscope[0], ("tool_a", "tool_b"), steady.phase))
    noisy = ex["noisy"]
    flips = np.sum(noisy.states[:, 3:7] * noisy.clean_states[:, 3:7], axis=1) < 0
    flips_b = np.sum(noisy.states[:, 10:] * noisy.clean_states[:, 10:], axis=1) < 0
    assert 0.07 < flips.mean() < 0.13 and 0.07 < flips_b.mean() < 0.13 and np.mean(flips == flips_b) < 0.95
    switch = ex["intent-change"]
    stop = np.flatnonzero(switch.switching)[-1] + 1
    b = endoscope[int(switch.demo[-1])]
    assert np.array_equal(switch.clean_states[stop:], state_at_phase(b, ("tool_a", "tool_b"), switch.phase[stop:]))


# -- coarm scenario ------------------------------------------------------------------------


def test_cli_writes_demos_streams_and_truth(tmp_path, capsys, endoscope):
    out = tmp_path / "endo"
    assert cli.main(["scenario", "endoscope", "-o", str(out), "--control-rate", "100"]) == 0
    assert "endoscope: 3 demonstrations" in capsys.readouterr().err
    back = read_demonstrations(out / "demos.csv", task=endoscope.task)
    for a, b in zip(endoscope, back):
        assert np.array_equal(a.state(endoscope.task.arms), b.state(endoscope.task.arms))
    ex = standard_executions(endoscope, rate=100.0)
    for name, e in ex.items():
        stream = read_leader_stream(out / f"{name}.leader.csv", e.leaders)
        assert np.array_equal(stream.t, e.t) and np.array_equal(stream.states, e.states)
        with open(out / f"{name}.truth.csv", newline="") as f:
            rows = list(csv.reader(f))
        assert rows[0] == truth_columns(e)
        assert len(rows) == e.n_ticks + 1
        cols = rows[0]
        body = np.array(rows[1:], dtype=object)
        assert list(body[:, cols.index("demo")]) == list(e.demo_labels)
        assert np.array_equal(body[:, cols.index("phase")].astype(float), e.phase)
        assert np.array_equal(body[:, cols.index("paused")].astype(int).astype(bool), e.paused)
        assert np.array_equal(body[:, cols.index("camera.qw")].astype(float), e.follower_poses["camera"][:, 3])
    assert (out / "executions.json").exists()


def test_cli_peg_transfer_truth_has_the_grasper(tmp_path):
    out = tmp_path / "pegs"
    assert cli.main(["scenario", "peg-transfer", "-o", str(out), "--control-rate", "50"]) == 0
    header = (out / "steady.truth.csv").read_text().splitlines()[0].split(",")
    assert header[:5] == ["t", "demo", "phase", "speed", "paused"]
    assert "follower.grasper" in header and "follower.qz" in header


def test_cli_bad_input_is_one_line(tmp_path, capsys):
    assert cli.main(["scenario", "peg-transfer", "-o", str(tmp_path / "x"), "--rate", "-5"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "rate" in err[0]
    assert not (tmp_path / "x").exists()
    blocker = tmp_path / "file"
    blocker.write_text("")
    assert cli.main(["scenario", "endoscope", "-o", str(blocker)]) == 1
    assert "not a folder" in capsys.readouterr().err


def test_lead_in_waits_at_the_start_pose(pegs):
    e = simulate_operator(pegs, 0, OperatorProfile(lead_in=1.5), rate=200.0)
    still = e.t < 1.5 - 1e-9
    assert still.sum() == 300
    assert np.all(e.phase[still] == 0.0) and np.all(e.paused[still])
    assert np.all(e.clean_states[still] == e.clean_states[0])
    plain = simulate_operator(pegs, 0, OperatorProfile(), rate=200.0)
    assert np.allclose(e.clean_states[300:], plain.clean_states) and np.allclose(e.t[300:] - 1.5, plain.t)
    with pytest.raises(SettingsError):
        OperatorProfile(lead_in=-1.0)
