"""Statistical generalization: the online demonstration aligner and the blending follower."""

import contextlib
from unittest import mock

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from coarm import Task, generalization
from coarm.compiled import HAVE_NUMBA
from coarm.demonstrations import ArmTrajectory, Demonstration, DemonstrationSet
from coarm.evaluation import score_run
from coarm.follower import FOLLOWER_STATUS, Follower, FollowerSettings
from coarm.generalization import BlendFollower, DemonstrationAligner, demonstration_leader_paths
from coarm.geometry import pose_distance
from coarm.model import Model, Settings, fit
from coarm.scenarios import OperatorProfile, peg_transfer, simulate_operator, standard_executions


@pytest.fixture(scope="module")
def pegs():
    return peg_transfer()


@pytest.fixture(scope="module")
def peg_model(pegs):
    return fit(pegs)


def _random_set(seed, n_demos=3, n=60, leaders=("leader",)):
    """Random-walk demonstrations, leader(s) and follower, 50 Hz."""
    rng = np.random.default_rng(seed)
    demos = []
    for j in range(n_demos):
        arms = {}
        for arm in (*leaders, "follower"):
            pos = np.cumsum(rng.normal(0, 2e-3, (n, 3)), axis=0)
            q = np.cumsum(rng.normal(0, 0.05, (n, 4)), axis=0) + np.array([4.0, 0, 0, 0])
            q /= np.linalg.norm(q, axis=1, keepdims=True)
            arms[arm] = ArmTrajectory(np.concatenate([pos, q], axis=1))
        demos.append(Demonstration(f"d{j}", np.arange(n) * 0.02, arms))
    return DemonstrationSet(demos, Task(leaders=leaders))


def _offline_open_end_dtw(observations, path, wp, wq, max_step):
    """Reference: the full DTW matrix (each observation matched once, the path advancing 0..max_step
    samples between observations, no tempo penalty); per row the best end and its mean cost."""
    c = pose_distance(observations[:, None, :], path[None, :, :], wp, wq)
    n, m = c.shape
    d = np.full((n, m), np.inf)
    d[0, 0] = c[0, 0]
    for i in range(1, n):
        for k in range(m):
            d[i, k] = c[i, k] + min(d[i - 1, max(0, k - max_step) : k + 1])
    return d.argmin(axis=1), d.min(axis=1) / (np.arange(n) + 1.0)


def test_leader_paths_are_each_demonstration_in_time_order(pegs, peg_model):
    states, elapsed, offsets = demonstration_leader_paths(peg_model.database)
    assert offsets[-1] == pegs.n_samples
    for j, d in enumerate(pegs):
        assert np.array_equal(states[offsets[j] : offsets[j + 1]], d.state(pegs.task.leaders))
        assert np.allclose(elapsed[offsets[j] : offsets[j + 1]], d.elapsed)


@pytest.mark.parametrize("backend", ["numpy"] + (["numba"] if HAVE_NUMBA else []))
@pytest.mark.parametrize("seed", [0, 1])
def test_unbanded_alignment_is_the_offline_open_end_dtw(backend, seed):
    demos = _random_set(seed)
    model = fit(demos)
    db = model.database
    rng = np.random.default_rng(seed + 10)
    # the observations: demo 1's leader path, re-timed and noisy
    path = demos[1].state(("leader",))
    idx = np.clip(np.cumsum(rng.integers(0, 3, 45)), 0, len(path) - 1)
    obs = path[idx] + np.r_[rng.normal(0, 1e-3, 3), np.zeros(4)]
    obs[:, 3:] /= np.linalg.norm(obs[:, 3:], axis=1, keepdims=True)
    aligner = DemonstrationAligner(db, model.sample_period, horizon=1e3, tempo_penalty=0.0, backend=backend)
    refs = [_offline_open_end_dtw(obs, d.state(("leader",)), db.position_weight, db.orientation_weight, 4)
            for d in demos]  # fmt: skip
    for i, y in enumerate(obs):
        aligner.update(y, i * 0.02)
        for j, d in enumerate(demos):
            best, cost = refs[j][0][i], refs[j][1][i]
            assert aligner.cost[j] == pytest.approx(cost, rel=1e-9, abs=1e-15)
            assert aligner.time[j] == pytest.approx(d.elapsed[best])


@contextlib.contextmanager
def _loop_aligner(database, period, horizon):
    """The aligner on its loop kernels: compiled where numba is installed, else the same loops run as Python.

    Without numba there is no compiled path to choose, but the loops it would compile are still the code
    under test: they are patched in for the kernels, and the aligner set to take them.
    """
    if HAVE_NUMBA:
        yield DemonstrationAligner(database, period, horizon, backend="numba")
        return
    loops = {"_BAND_KERNEL": generalization._band_geometry, "_DP_KERNEL": generalization._align_dp}
    with mock.patch.multiple(generalization, **loops):
        aligner = DemonstrationAligner(database, period, horizon, backend="numpy")
        aligner.backend = "numba"  # the loop path of update()
        yield aligner


@given(seed=st.integers(0, 2**16), horizon=st.floats(0.02, 0.6), steps=st.integers(1, 4))
def test_compiled_alignment_matches_numpy(seed, horizon, steps):
    demos = _random_set(seed % 7)
    model = _cached_model(seed % 7, demos)
    rng = np.random.default_rng(seed)
    a = DemonstrationAligner(model.database, model.sample_period, horizon, backend="numpy")
    path = demos[int(rng.integers(0, 3))].state(("leader",))
    idx = np.clip(np.cumsum(rng.integers(0, steps, 50)), 0, len(path) - 1)
    with _loop_aligner(model.database, model.sample_period, horizon) as b:
        for i, y in enumerate(path[idx]):
            y = y.copy()
            y[:3] += rng.normal(0, 3e-3, 3)
            if rng.random() < 0.3:
                y[3:] *= -1.0  # the sign of a quaternion never matters
            # a slow stream's several periods per update, and now and then an open begin (after a drop-out)
            steps, open_begin = int(rng.integers(1, 4)), bool(rng.random() < 0.1)
            a.update(y, 0.02 * i, steps, open_begin)
            b.update(y, 0.02 * i, steps, open_begin)
            assert np.allclose(a.cost, b.cost, rtol=1e-12, atol=1e-15)
            assert np.array_equal(a.time, b.time) and np.array_equal(a.tempo, b.tempo)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_compiled_alignment_matches_numpy_with_two_leader_arms(seed):
    # the compiled path sums each arm's position and orientation terms apart from NumPy's arc cosines
    demos = _random_set(seed, leaders=("left", "right"))
    model = fit(demos)
    rng = np.random.default_rng(seed)
    a = DemonstrationAligner(model.database, model.sample_period, 0.3, backend="numpy")
    with _loop_aligner(model.database, model.sample_period, 0.3) as b:
        path = demos[1].state(("left", "right"))
        idx = np.clip(np.cumsum(rng.integers(0, 3, 50)), 0, len(path) - 1)
        for i, y in enumerate(path[idx]):
            y = y.copy()
            y[[0, 7]] += rng.normal(0, 3e-3, 2)
            a.update(y, 0.02 * i)
            b.update(y, 0.02 * i)
            assert np.allclose(a.cost, b.cost, rtol=1e-12, atol=1e-15)
            assert np.array_equal(a.time, b.time) and np.array_equal(a.tempo, b.tempo)
    assert a.updates == b.updates == len(idx)


_MODELS = {}


def _cached_model(key, demos):
    if key not in _MODELS:
        _MODELS[key] = fit(demos)
    return _MODELS[key]


def test_aligner_times_a_replay_and_prefers_its_demonstration(pegs, peg_model):
    ex = simulate_operator(pegs, 2, OperatorProfile(speed=1.3), rate=1.0 / peg_model.sample_period)
    aligner = DemonstrationAligner(peg_model.database, peg_model.sample_period)
    err, tempo = [], []
    for i in range(ex.n_ticks):
        aligner.update(ex.states[i], ex.t[i])
        err.append(aligner.time[2] - ex.phase[i] * pegs[2].duration)
        tempo.append(aligner.tempo[2])
    err = np.abs(err)
    moving = ex.t > 1.0
    assert np.median(err[moving]) < 0.05  # demo seconds
    assert int(np.argmin(aligner.cost)) == 2
    assert np.median(np.array(tempo)[moving]) == pytest.approx(1.3, abs=0.15)


def _dwell_set(rate=50.0):
    """One demonstration: the leader moves 5 cm in 1 s, dwells 2 s, moves back in 1 s."""
    t = np.arange(0.0, 4.0 + 1e-9, 1.0 / rate)
    x = np.interp(t, [0.0, 1.0, 3.0, 4.0], [0.0, 0.05, 0.05, 0.0])
    q = np.tile([1.0, 0.0, 0.0, 0.0], (len(t), 1))
    lead = np.c_[x, np.zeros((len(t), 2)), q]
    follow = np.c_[np.zeros(len(t)), 0.01 * t, np.zeros(len(t)), q]
    demo = Demonstration("dwell", t, {"leader": ArmTrajectory(lead), "follower": ArmTrajectory(follow)})
    return DemonstrationSet([demo], Task()), rate


@pytest.mark.parametrize("speed", [0.5, 1.0, 1.5])
def test_in_a_dwell_the_match_moves_on_at_the_operators_tempo_and_waits_at_its_end(speed):
    demos, rate = _dwell_set()
    model = fit(demos)
    aligner = DemonstrationAligner(model.database, model.sample_period)
    lead = demos[0].state(("leader",))
    # the operator replays at `speed`, then holds still at the end of the dwell for 2 s
    dwell_end = 3.0 / speed
    k = np.arange(0.0, dwell_end + 2.0, 1.0 / rate)
    demo_time = np.minimum(k * speed, 3.0)
    obs = np.c_[
        np.interp(demo_time, demos[0].elapsed, lead[:, 0]), np.zeros((len(k), 2)), np.tile(lead[0, 3:], (len(k), 1))
    ]
    times = []
    for i, y in enumerate(obs):
        aligner.update(y, k[i])
        times.append(aligner.time[0])
    times = np.array(times)
    in_dwell = (demo_time > 1.0 + 0.3) & (demo_time < 3.0)
    # the pose cannot time the dwell: the match moves on at the tempo measured before it
    assert np.abs(times[in_dwell] - demo_time[in_dwell]).max() < 0.1 + 0.05 * speed * (dwell_end - 1.0 / speed)
    # ... and waits at its end for the leader to move on: never beyond it
    assert times.max() <= 3.0 + 1.0 / rate
    assert times[-1] >= 3.0 - 2.0 / rate


def test_a_skip_ahead_is_caught_up_without_running_ahead():
    # the leader moves along a line at 2 cm/s for 6 s; the operator skips from 2 s to 4 s of it
    rate = 50.0
    t = np.arange(0.0, 6.0 + 1e-9, 1.0 / rate)
    q = np.tile([1.0, 0.0, 0.0, 0.0], (len(t), 1))
    lead = np.c_[0.02 * t, np.zeros((len(t), 2)), q]
    arms = {"leader": ArmTrajectory(lead), "follower": ArmTrajectory(lead.copy())}
    demos = DemonstrationSet([Demonstration("line", t, arms)], Task())
    model = fit(demos)
    aligner = DemonstrationAligner(model.database, model.sample_period, max_rate=4.0)
    k = np.arange(0.0, 3.5, 1.0 / rate)
    demo_time = np.where(k < 2.0, k, k + 2.0)
    obs = np.c_[0.02 * demo_time, np.zeros((len(k), 2)), q[: len(k)]]
    times, tempo = [], []
    for i, y in enumerate(obs):
        aligner.update(y, k[i])
        times.append(aligner.time[0])
        tempo.append(aligner.tempo[0])
    times, tempo = np.array(times), np.array(tempo)
    before = (k > 0.5) & (k < 2.0)
    assert np.abs(times[before] - demo_time[before]).max() < 0.05
    # 2 s skipped are caught up within 2 / 3 s (a path advances at most 4 samples per observation,
    # the best end may change paths), and the match never runs ahead of the operator
    assert (times <= demo_time + 1.0 / rate + 1e-9).all()
    caught = k >= 2.0 + 2.0 / 3.0 + 0.05
    assert np.abs(times[caught] - demo_time[caught]).max() < 0.05
    # the catch-up reads as speed while it lasts (at most the fastest tempo believed), then not
    assert tempo.max() <= 4.0 and np.abs(tempo[k >= 3.4] - 1.0).max() < 0.1


def test_settings_default_keeps_the_single_demonstration_follower(peg_model):
    assert FollowerSettings().generalization == "none"
    f = peg_model.follower()
    assert type(f) is Follower
    assert isinstance(peg_model.follower(generalization="blend"), BlendFollower)


def test_blend_setting_survives_a_model_file(tmp_path, pegs):
    m = fit(pegs, Settings().replace(generalization="blend", blend_demos=2))
    path = tmp_path / "m.npz"
    m.save(path)
    back = Model.load(path)
    assert back.settings.follower.generalization == "blend" and back.settings.follower.blend_demos == 2
    assert isinstance(back.follower(), BlendFollower)


def test_blend_follows_a_demonstrated_operator_as_well_as_replay(pegs, peg_model):
    # the operator replays demonstrations exactly: the blend must not average them away. (Not under
    # sensor noise: there the tempo measured before a long demonstrated dwell is off by some per cent,
    # and the blend's timing through the dwell with it; the single-demonstration follower does better.)
    ex = standard_executions(pegs, rate=125.0)
    for name in ("steady", "slow-pauses", "fast", "intent-change"):
        one = score_run(pegs, ex[name], peg_model.follower().run(ex[name].t, ex[name].states))
        blend = score_run(pegs, ex[name], peg_model.follower(generalization="blend").run(ex[name].t, ex[name].states))
        assert blend["position_error_mm"]["median"] < 1.0, (name, blend["position_error_mm"])
        assert blend["position_error_mm"]["p95"] < max(1.5, 1.5 * one["position_error_mm"]["p95"]), name
        assert blend["step_max_mm"] < 1.0, (name, blend["step_max_mm"])
        assert blend["pause_speed_mm_s"]["n"] == 0 or blend["pause_speed_mm_s"]["median"] < 1.0, name


def test_blend_weights_are_a_smooth_distribution(pegs, peg_model):
    ex = standard_executions(pegs, rate=125.0)["steady"]
    f = peg_model.follower(generalization="blend", blend_demos=3)
    weights = np.empty((ex.n_ticks, len(pegs)))
    f.reset()
    for i in range(ex.n_ticks):
        f.step_into(ex.t[i], ex.states[i])
        weights[i] = f.weights
    assert np.allclose(weights.sum(axis=1), 1.0)
    assert (weights >= 0).all() and ((weights > 0).sum(axis=1) <= len(pegs)).all()
    # low-passed: per tick (8 ms) a weight moves at most dt / blend_smoothing
    assert np.abs(np.diff(weights, axis=0)).max() <= 0.008 / 0.3 + 1e-9
    # the replayed demonstration dominates once the operator has moved
    # the replayed demonstration dominates once the operator has left the shared rest pose
    assert np.mean(weights[ex.t > 4.0, ex.demo[0]] > 0.9) > 0.95


def test_a_blend_run_reports_the_heaviest_demonstration_tick_by_tick(pegs, peg_model):
    """The demo column of a blend's run (and of coarm follow) is its heaviest DMP's, as step reports it.

    It had been the first demonstration on every tick: the run read the DMP it started with.
    """
    ex = standard_executions(pegs, rate=125.0)["intent-change"]
    follower = peg_model.follower(generalization="blend")
    run = follower.run(ex.t, ex.states)
    f = peg_model.follower(generalization="blend")
    stepped = np.array([f.step(t, state).demo for t, state in zip(ex.t, ex.states)])
    assert np.array_equal(run.demo, stepped)
    assert run.demo[-1] == ex.demo[-1] != run.demo[0]  # the operator switched: so does the blend's lead


def test_blend_holds_still_when_the_leader_leaves_the_demonstrations(pegs, peg_model):
    ex = standard_executions(pegs, rate=125.0)["steady"]
    states = ex.states.copy()
    away = ex.t >= 5.0
    states[away, :3] += np.array([0.2, 0.0, 0.0])  # 20 cm from everything demonstrated
    run = peg_model.follower(generalization="blend").run(ex.t, states)
    late = ex.t >= 5.5
    assert (run.status[late] == FOLLOWER_STATUS.index("holding-unknown")).all()
    settled = ex.t >= 6.5  # the rates slew to zero, then nothing moves
    assert np.ptp(run.states[settled], axis=0).max() < 1e-12


def test_blend_of_one_demonstration_set(pegs):
    one = DemonstrationSet([pegs[0]], pegs.task)
    m = fit(one)
    ex = simulate_operator(one, 0, rate=250.0)
    run = m.follower(generalization="blend").run(ex.t, ex.states)
    assert (run.demo == 0).all()
    settled = ex.t > 0.5
    err = np.linalg.norm(run.states[settled, :3] - ex.follower_state()[settled, :3], axis=1)
    assert np.median(err) < 1e-3


@pytest.mark.parametrize("how", ["deepcopy", "pickle"])
def test_a_blend_follower_copied_mid_run_continues_exactly(pegs, peg_model, how):
    import copy
    import pickle

    ex = standard_executions(pegs, rate=125.0)["steady"]
    t, states = ex.t, ex.states
    f = peg_model.follower(generalization="blend")
    for i in range(600):
        f.step_into(float(t[i]), states[i])
    twin = copy.deepcopy(f) if how == "deepcopy" else pickle.loads(pickle.dumps(f))
    for i in range(600, 1200):
        f.step_into(float(t[i]), states[i])
        twin.step_into(float(t[i]), states[i])
        assert np.array_equal(twin.pose, f.pose) and np.array_equal(twin.weights, f.weights), i
    for view in (twin.pose, twin.scalars, twin.weights, f.weights):
        assert not view.flags.writeable


def test_the_blend_follower_ignores_non_finite_times_and_checks_shapes(pegs, peg_model):
    from coarm.errors import InputError

    ex = standard_executions(pegs, rate=125.0)["steady"]
    t, states = ex.t[:1500], ex.states[:1500]
    f = peg_model.follower(generalization="blend")
    clean = f.run(t, states)
    tt = np.insert(t, [0, 700], [np.inf, np.nan])
    ss = np.insert(states, [0, 700], states[[0, 700]], axis=0)
    run = f.run(tt, ss)
    keep = np.ones(len(tt), bool)
    keep[[0, 701]] = False
    assert run.backward_ticks == 2
    assert np.array_equal(run.poses[keep], clean.poses) and np.array_equal(run.status[keep], clean.status)
    with pytest.raises(InputError, match=r"leader state must have shape \(7,\)"):
        f.step(t[0], states[0][None])
    with pytest.raises(TypeError, match="np.asarray"):
        f.step_into(float(t[0]), list(states[0]))


def _p95_mm(run, ex, mask=None):
    err = np.linalg.norm(run.poses[:, 0, :3] - ex.follower_poses["follower"][:, :3], axis=1) * 1000.0
    return float(np.percentile(err if mask is None else err[mask], 95))


@pytest.mark.parametrize("rate", [30.0, 100.0])
def test_blend_follows_a_stream_slower_than_the_demonstrations(pegs, peg_model, rate):
    # 125 Hz demonstrations, a 30 or 100 Hz leader stream: each update brings several sample periods, and
    # the alignment advanced as if it brought one (the blend ended at phase 0.75, 70-75 mm off)
    ex = simulate_operator(pegs, 0, OperatorProfile(), rate=rate)
    run = peg_model.follower(generalization="blend").run(ex.t, ex.states)
    assert run.phase[-1] > 0.99
    assert _p95_mm(run, ex) < 3.0


def test_blend_returns_to_the_replayed_demonstration_after_an_unknown_excursion(pegs, peg_model):
    # the leader 20 cm away from every demonstration for 1 s, then back on ring 1's path: the alignment
    # waits while the leader is unknown and goes on from where it was (its costs grew during the
    # excursion, and the blend stayed flattened over all four rings, 17 mm off, for 10 s and more)
    ex = simulate_operator(pegs, 0, OperatorProfile(), rate=250.0)
    states = ex.states.copy()
    away = (ex.t >= 12.0) & (ex.t < 13.0)
    states[away, 0] += 0.2
    f = peg_model.follower(generalization="blend")
    run = f.run(ex.t, states)
    assert (run.status[away][25:] == FOLLOWER_STATUS.index("holding-unknown")).all()
    assert _p95_mm(run, ex, ex.t >= 16.0) < 1.0
    assert f.weights[0] > 0.99


def test_blend_takes_up_a_second_trial_with_the_clock_running_on(pegs, peg_model):
    # trial after trial, no reset, the clock going on: the recognizer places the leader at the start of
    # the task, out of the alignment's band's reach; the blend stood at the end of the task for good
    ex = simulate_operator(pegs, 0, OperatorProfile(), rate=250.0)
    f = peg_model.follower(generalization="blend")
    first = f.run(ex.t, ex.states)
    pose = np.zeros((len(ex.t), 3))
    for i in range(len(ex.t)):
        f.step_into(float(ex.t[i] + ex.t[-1] + 0.01), np.ascontiguousarray(ex.states[i]))
        pose[i] = f.pose[0, :3]
    path = lambda p: float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum())  # noqa: E731
    assert path(pose) > 0.9 * path(first.poses[:, 0, :3])
    err = np.linalg.norm(pose - ex.follower_poses["follower"][:, :3], axis=1)
    assert np.percentile(err, 95) < 0.02 and f.phase > 0.99
    assert np.max(np.linalg.norm(np.diff(pose, axis=0), axis=1)) < 0.6e-3  # no jump on the way


def _leader_along(demo, timeline, rate=500.0):
    """Ticks and leader states along ``demo``'s leader path at a timeline of ``(seconds, from, to)`` segments."""
    tau = np.concatenate(
        [np.linspace(a, b, max(int(round(span * rate)), 1), endpoint=False) for span, a, b in timeline]
    )
    pose = demo.arms["leader"].pose.copy()
    signs = np.sign(np.sum(pose[1:, 3:] * pose[:-1, 3:], axis=1))
    pose[1:, 3:] *= np.cumprod(np.where(signs < 0.0, -1.0, 1.0))[:, None]
    states = np.stack([np.interp(tau, demo.t, pose[:, c]) for c in range(7)], axis=1)
    states[:, 3:] /= np.linalg.norm(states[:, 3:], axis=1, keepdims=True)
    return np.arange(len(tau)) / rate, states


@pytest.mark.parametrize("limits", [(0.02, 3.0), (0.25, 0.3), (0.05, 0.5)])
def test_blend_reports_velocities_within_tightened_limits(pegs, peg_model, limits):
    # black-box round 7: with 0.02 m/s the blend reported up to 0.0253 m/s (its poses moved within 0.02),
    # with 0.3 rad/s up to 0.360 rad/s; the default follower holds its report within the limits
    v_max, w_max = limits
    t, states = _leader_along(pegs[0], [(14.0, 0.0, 14.0)])
    run = peg_model.follower(generalization="blend", max_linear_velocity=v_max, max_angular_velocity=w_max).run(
        t, states
    )
    assert np.linalg.norm(run.velocity[:, :, :3], axis=2).max() <= v_max * (1 + 1e-9)
    assert np.linalg.norm(run.velocity[:, :, 3:], axis=2).max() <= w_max * (1 + 1e-9)


def test_blend_reports_the_guarded_motion_when_it_restarts_mid_task(pegs, peg_model):
    """Black-box round 7: ring-1 forward, then backing up along it to the start.

    Backing up into the first 5 s, the recognizer places the leader at the start of the task while the
    alignment is more than 10 s on: the blend starts again there and the last-line guard moves the command
    at the velocity limit, which was reported as zero velocity (36 ticks at 0.25 m/s).
    """
    d = pegs[0]
    t, states = _leader_along(d, [(d.duration, 0.0, d.duration), (d.duration, d.duration, 0.0)])
    follower = peg_model.follower(generalization="blend")
    run = follower.run(t, states)
    dt = np.diff(t)[:, None]
    moved = np.diff(run.poses[:, 0, :3], axis=0) / dt
    speed = np.linalg.norm(moved, axis=1)
    assert run.guarded_ticks > 0 and speed.max() == pytest.approx(0.25, rel=1e-6)  # the guard did move it
    at_limit = speed > 0.2499
    assert at_limit.sum() > 10
    assert np.abs(run.velocity[1:, 0, :3][at_limit] - moved[at_limit]).max() <= 1e-9
    assert np.linalg.norm(run.velocity[1:, 0, :3] - moved, axis=1).max() < 0.03  # elsewhere the DMPs' velocity
