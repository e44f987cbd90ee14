"""Online recognition: the resampled window, the tempo fit, the tracks, and the recognizer on replays.

Each fast path is compared with a simple reference: the window with ``np.interp``
over the valid observations, the tempo with ``np.polyfit``, the compiled track
update with its NumPy reference ``_track_reference``.
"""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from coarm.compiled import HAVE_NUMBA
from coarm.database import DatabaseSettings, build_database
from coarm.evaluation import distinct_mask, observable_mask
from coarm.geometry import POSE_SIZE, pose_distance
from coarm.model import fit
from coarm.recognition import (
    _TIMING_HORIZON,
    _TRACK_KERNEL,
    GRID_TOLERANCE,
    RUN_SMOOTHING,
    TRACKING,
    UNKNOWN,
    WAITING,
    ObservationWindow,
    RecognitionSettings,
    Recognizer,
    TempoRegression,
    _track_reference,
    leader_runs,
    smoothed_leader_states,
)
from coarm.scenarios import OperatorProfile, endoscope_task, peg_transfer, simulate_operator
from test_database import random_samples

pytestmark = pytest.mark.filterwarnings("error::RuntimeWarning")

PERIOD = 0.008


# --------------------------------------------------------------------------------------
# the observation window


def random_stream(rng, k, n_arms, missing=0.0, flips=0.0):
    """Irregular tick times and a smooth random leader motion, some samples missing, some signs flipped."""
    t = np.cumsum(rng.uniform(1e-4, 0.02, k))
    pos = np.cumsum(rng.normal(0.0, 2e-3, (k, n_arms, 3)), axis=0)
    rot = np.cumsum(rng.normal(0.0, 0.05, (k, n_arms, 3)), axis=0)
    angle = np.linalg.norm(rot, axis=2, keepdims=True)
    q = np.concatenate([np.cos(angle / 2), np.sin(angle / 2) * rot / np.maximum(angle, 1e-12)], axis=2)
    clean = np.concatenate([pos, q], axis=2).reshape(k, n_arms * POSE_SIZE)
    observed = clean.copy()
    for a in range(n_arms):
        flip = rng.random(k) < flips
        observed[flip, 7 * a + 3 : 7 * a + 7] *= -1.0
    gone = rng.random(k) < missing
    gone[0] = False
    observed[gone, rng.integers(0, n_arms * POSE_SIZE, gone.sum())] = np.nan
    return t, clean, observed, ~gone


def reference_window(t_valid, states_valid, times, n_arms):
    """Linear interpolation of positions and of sign-aligned quaternions (normalized) at ``times``."""
    aligned = states_valid.copy()
    for a in range(n_arms):
        q = aligned[:, 7 * a + 3 : 7 * a + 7]
        for i in range(1, len(q)):
            if np.dot(q[i], q[i - 1]) < 0:
                q[i] *= -1.0
    out = np.stack([np.interp(times, t_valid, aligned[:, c]) for c in range(aligned.shape[1])], axis=1)
    for a in range(n_arms):
        q = out[:, 7 * a + 3 : 7 * a + 7]
        q /= np.linalg.norm(q, axis=1, keepdims=True)
    return out


def same_rotations(a, b, n_arms, atol):
    """Rows of ``a`` and ``b`` hold the same positions and the same rotations (either quaternion sign)."""
    for k in range(n_arms):
        o = 7 * k
        assert np.allclose(a[:, o : o + 3], b[:, o : o + 3], rtol=0, atol=atol)
        dot = np.abs(np.sum(a[:, o + 3 : o + 7] * b[:, o + 3 : o + 7], axis=1))
        assert np.all(dot >= 1.0 - atol)


@settings(max_examples=40)
@given(
    seed=st.integers(0, 2**32 - 1),
    w=st.integers(1, 6),
    n_arms=st.integers(1, 2),
    missing=st.sampled_from([0.0, 0.2]),
    flips=st.sampled_from([0.0, 0.3]),
)
def test_window_resamples_like_interpolation(seed, w, n_arms, missing, flips):
    rng = np.random.default_rng(seed)
    t, clean, observed, valid = random_stream(rng, 150, n_arms, missing, flips)
    ow = ObservationWindow(w, PERIOD, 7 * n_arms, max_gap=10.0)
    checked = 0
    for i in range(len(t)):
        new = ow.push(t[i], observed[i])
        if not valid[i]:
            assert new == 0
        if not ow.ready:
            continue
        assert ow.grid_time <= ow.last_time + GRID_TOLERANCE and ow.last_time - ow.grid_time < PERIOD + 1e-12
        times = ow.grid_time - PERIOD * np.arange(w - 1, -1, -1)
        seen = valid[: i + 1]
        # an observation at most GRID_TOLERANCE before a grid time reaches it: the sample takes its pose
        tv = t[: i + 1][seen]
        reached = tv[np.minimum(np.searchsorted(tv, times - GRID_TOLERANCE), len(tv) - 1)]
        want = reference_window(tv, clean[: i + 1][seen], np.minimum(times, reached), n_arms)
        same_rotations(ow.window(), want, n_arms, atol=1e-9)
        assert np.allclose(ow.newest, ow.window()[-1], rtol=0, atol=0)
        checked += 1
    assert checked > 0 and ow.restarts == 0


@settings(max_examples=25, deadline=None)
@given(offset=st.one_of(st.sampled_from([1000.0, 1.7e9]), st.floats(-2e9, 2e9)), ticks=st.sampled_from([1, 2, 4]))
def test_window_does_not_depend_on_the_time_origin(offset, ticks):
    # ticks at a multiple of the database rate fall on grid times: shifted by any origin, every grid
    # sample still appears at the same tick, and the windows agree to the rounding of the stamps
    rng = np.random.default_rng(7)
    k = 400
    t = np.arange(k) * (PERIOD / ticks)
    _, clean, _, _ = random_stream(rng, k, 1)
    a = ObservationWindow(3, PERIOD, 7, max_gap=0.25)
    b = ObservationWindow(3, PERIOD, 7, max_gap=0.25)
    for i in range(k):
        assert a.push(float(t[i]), clean[i]) == b.push(float(t[i] + offset), clean[i])
        if a.ready:
            # stamps near 2e9 s round to 2.4e-7 s: up to 2.4e-4 of a 2 ms tick's motion (<= 0.05 rad here)
            assert np.allclose(a.window(), b.window(), rtol=0, atol=2e-5)
            assert abs((b.grid_time - offset) - a.grid_time) <= 1e-6


def test_window_of_a_pause_is_constant():
    ow = ObservationWindow(3, PERIOD, 7, max_gap=0.25)
    pose = np.array([0.01, 0.02, 0.03, 0.5, 0.5, 0.5, 0.5])
    moving = pose.copy()
    for i in range(20):
        moving[0] = 0.001 * i
        ow.push(0.002 * i, moving)
    assert not np.allclose(ow.window()[0], ow.window()[-1])
    pose[0] = moving[0]
    for i in range(20, 40):  # the operator holds still: every grid sample is the held pose
        ow.push(0.002 * i, pose if i % 2 else pose * np.r_[1, 1, 1, -1, -1, -1, -1])
    assert np.allclose(ow.window(), pose[None], rtol=0, atol=1e-15)


def test_window_skips_missing_samples():
    ow = ObservationWindow(3, PERIOD, 7, max_gap=0.25)
    pose = np.array([0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0])
    for i in range(10):
        ow.push(0.004 * i, pose + [0.001 * i, 0, 0, 0, 0, 0, 0])
    before = ow.window().copy(), ow.last_time, ow.grid_time
    for k, bad in enumerate([np.nan, np.inf, -np.inf]):
        state = pose.copy()
        state[k * 3 % 7] = bad
        assert ow.push(0.04 + 0.01 * k, state) == 0
    assert np.array_equal(ow.window(), before[0]) and (ow.last_time, ow.grid_time) == before[1:]
    # the next valid sample is interpolated against the last valid one, across the missing ones
    assert ow.push(0.1, pose + [0.1, 0, 0, 0, 0, 0, 0]) > 1
    t_last, x_last = 0.036, 0.009
    expected = x_last + (0.1 - x_last) * (ow.grid_time - t_last) / (0.1 - t_last)
    assert ow.window()[-1, 0] == pytest.approx(expected, abs=1e-12)
    # a repeated or backward time stamp is ignored too
    assert ow.push(0.1, pose) == 0 and ow.push(0.05, pose) == 0


def test_window_restarts_after_a_long_gap():
    ow = ObservationWindow(3, PERIOD, 7, max_gap=0.25)
    pose = np.array([0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0])
    for i in range(20):
        ow.push(0.002 * i, pose)
    assert ow.ready
    far = pose + [0.05, 0, 0, 0, 0, 0, 0]
    assert ow.push(0.038 + 0.3, far) == 1  # more than max_gap later: no straight line across the gap
    assert ow.restarts == 1 and not ow.ready and ow.grid_time == ow.last_time == pytest.approx(0.338)
    for i in range(1, 10):
        ow.push(0.338 + 0.002 * i, far)
    assert ow.ready and np.allclose(ow.window(), far[None])
    # a gap within max_gap is bridged
    ow.push(0.338 + 0.018 + 0.2, pose)
    assert ow.restarts == 1 and ow.ready
    assert np.all(np.diff(ow.window()[:, 0]) < 0)


# --------------------------------------------------------------------------------------
# the tempo fit


@settings(max_examples=40)
@given(
    seed=st.integers(0, 2**32 - 1),
    size=st.integers(8, 14),
    n=st.integers(1, 80),
    restart_at=st.one_of(st.none(), st.integers(0, 79)),
)
def test_tempo_is_a_weighted_least_squares_slope(seed, size, n, restart_at):
    rng = np.random.default_rng(seed)
    wall = 100.0 + np.cumsum(rng.uniform(2e-3, 0.05, n))
    slope = rng.uniform(-0.5, 3.0)
    demo = 5.0 + slope * (wall - wall[0]) + rng.normal(0.0, 0.02, n)
    var = rng.uniform(1e-3, 1.0, n)
    max_rate = 2.5
    tempo = TempoRegression(size)
    tempo.reset(0.7)
    want = 0.7
    start = 0
    for i in range(n):
        if restart_at is not None and i == restart_at:
            tempo.restart()
            start = i
        tempo.update(wall[i], demo[i], var[i], max_rate)
        lo = max(start, i + 1 - size)
        if i + 1 - start >= 8:
            # np.polyfit weights multiply the residuals: 1/sigma for a variance sigma^2
            fitted = np.polyfit(wall[lo : i + 1], demo[lo : i + 1], 1, w=1.0 / np.sqrt(var[lo : i + 1]))[0]
            want = min(max(fitted, 0.0), max_rate)
        assert tempo.rate == pytest.approx(want, rel=1e-7, abs=1e-7), (i, lo)


def test_tempo_keeps_its_rate_until_it_has_enough_measurements():
    tempo = TempoRegression(3)
    assert tempo.size == 8  # a slope needs at least 8
    tempo.reset(1.25)
    for i in range(7):
        tempo.update(0.01 * i, 0.02 * i, 1.0, 4.0)
        assert tempo.rate == 1.25
    tempo.update(0.07, 0.14, 1.0, 4.0)
    assert tempo.rate == pytest.approx(2.0)
    # measurements all at one wall time carry no slope: the rate stays
    tempo.restart()
    for _ in range(10):
        tempo.update(1.0, 3.0, 1.0, 4.0)
    assert tempo.rate == pytest.approx(2.0)


@settings(max_examples=40)
@given(seed=st.integers(0, 2**32 - 1), size=st.integers(8, 20), n=st.integers(1, 120))
def test_tempo_fits_at_most_its_span_of_motion(seed, size, n):
    # a slow stream makes one measurement per tick, each standing for the tick's duration: the fit
    # holds the latest measurements whose durations add up to at most the span (at least 8)
    rng = np.random.default_rng(seed)
    duration = rng.uniform(2e-3, 0.15, n)
    wall = 100.0 + np.cumsum(duration)
    demo = 5.0 + np.cumsum(rng.uniform(0.0, 2.0, n) * duration) + rng.normal(0.0, 0.01, n)
    var = rng.uniform(1e-3, 1.0, n)
    span = 0.5
    tempo = TempoRegression(size, span)
    tempo.reset(0.7)
    want = 0.7
    for i in range(n):
        tempo.update(wall[i], demo[i], var[i], 4.0, duration[i])
        lo = max(0, i + 1 - size)
        while i + 1 - lo > 8 and duration[lo : i + 1].sum() > span * (1 + 1e-12):
            lo += 1
        if i + 1 >= 8:
            fitted = np.polyfit(wall[lo : i + 1], demo[lo : i + 1], 1, w=1.0 / np.sqrt(var[lo : i + 1]))[0]
            want = min(max(fitted, 0.0), 4.0)
        assert tempo.rate == pytest.approx(want, rel=1e-6, abs=1e-6), (i, lo)


def reference_standstill_rate(wall, demo, var, duration, size, span, standstill, resume, max_rate, start_rate):
    """The rate after each measurement, from the fit's definition, brute force."""
    rates, rate, still = [], start_rate, -1  # still: the last measurement at which the fit read a standstill
    for i in range(len(wall)):
        lo = max(0, i + 1 - size)
        while i + 1 - lo > 8 and duration[lo : i + 1].sum() > span * (1 + 1e-12):
            lo += 1
        if i + 1 >= 8:
            fitted = np.polyfit(wall[lo : i + 1], demo[lo : i + 1], 1, w=1.0 / np.sqrt(var[lo : i + 1]))[0]
            if standstill > 0.0 and fitted < standstill:
                still = i
            first = still + 1  # the motion since the standstill
            if first > lo and i + 1 - first >= 8 and duration[first : i + 1].sum() >= resume * (1 - 1e-12):
                fitted = np.polyfit(wall[first : i + 1], demo[first : i + 1], 1, w=1.0 / np.sqrt(var[first : i + 1]))[0]
            rate = min(max(fitted, 0.0), max_rate)
        rates.append(rate)
    return np.array(rates)


@settings(max_examples=60, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    size=st.integers(8, 40),
    n=st.integers(1, 200),
    standstill=st.sampled_from([0.0, 0.1, 0.5]),
    resume=st.sampled_from([0.02, 0.1, 0.3]),
)
def test_tempo_leaves_a_standstill_out_as_its_definition_says(seed, size, n, standstill, resume):
    # pauses and motion at random rates, a measurement per irregular update: the running sums, the
    # ring and the periodic recomputation against the fit written out
    rng = np.random.default_rng(seed)
    duration = rng.uniform(2e-3, 0.03, n)
    wall = 100.0 + np.cumsum(duration)
    pace = np.repeat(rng.choice([0.0, 0.0, 0.3, 1.0, 2.0], n // 10 + 1), 10)[:n]
    demo = 5.0 + np.cumsum(pace * duration) + rng.normal(0.0, 1e-3, n)
    var = rng.uniform(1e-3, 1.0, n)
    span = 0.3
    tempo = TempoRegression(size, span, standstill, resume)
    tempo.reset(0.7)
    want = reference_standstill_rate(wall, demo, var, duration, size, span, standstill, resume, 4.0, 0.7)
    for i in range(n):
        tempo.update(wall[i], demo[i], var[i], 4.0, duration[i])
        assert tempo.rate == pytest.approx(want[i], rel=1e-6, abs=1e-6), i


def test_tempo_after_a_standstill_is_that_of_the_motion_since():
    # 500 Hz: 1 s of motion at 1x, a 2 s pause, then 0.2 s at 1x: the 0.5 s fit still holds 0.3 s of
    # the pause, the fit of the motion since does not
    wall = np.arange(1600) * 0.002
    demo = np.where(wall < 1.0, wall, np.where(wall < 3.0, 1.0, 1.0 + (wall - 3.0)))
    rates = []
    for standstill in (0.0, 0.1):
        tempo = TempoRegression(250, 0.5, standstill, 0.1)
        for w, d in zip(wall, demo):
            tempo.update(w, d, 1e-4, 4.0, 0.002)
        rates.append(tempo.rate)
    assert rates[0] < 0.8
    assert rates[1] == pytest.approx(1.0, rel=1e-9)


def test_tempo_after_a_pause_at_a_low_rate_is_the_motion_s():
    # 10 Hz: 3 s of pause (demonstration time stands) then 1 s at 0.5x; a fit over a count of 62
    # measurements (0.5 s at the database's 125 Hz) would still see mostly the pause
    wall = np.arange(40) * 0.1
    demo = np.where(wall < 3.0, 2.0, 2.0 + 0.5 * (wall - 3.0))
    rates = []
    for span in (math.inf, 0.5):
        tempo = TempoRegression(62, span)
        for w, d in zip(wall, demo):
            tempo.update(w, d, 1e-4, 4.0, 0.1)
        rates.append(tempo.rate)
    assert rates[0] < 0.3
    assert rates[1] == pytest.approx(0.5, rel=1e-9)


# --------------------------------------------------------------------------------------
# the tracks: compiled kernel against the NumPy reference


def _track_inputs(rng, db, runs, settings):
    n_demos = db.n_demos
    last = np.arange(db.level_offsets[-2], db.level_offsets[-1])
    kept = np.sort(rng.choice(last, int(rng.integers(0, min(len(last), 12) + 1)), replace=False)).astype(np.int64)
    kept_scores = rng.normal(-5.0, 5.0, len(kept))
    y = db.sample_state[rng.integers(0, db.n_samples)].copy()
    y[0::7] += rng.normal(0.0, 2e-3, db.n_arms)
    durations = db.demo_durations
    t_track = rng.uniform(-0.1, 1.1, n_demos) * durations
    t_blind = rng.uniform(0.0, 2.0, n_demos) * (rng.random(n_demos) < 0.5)
    # the end of the dwell a track is in (its own time elsewhere), and the run it was on (-1: none)
    t_late = t_track + rng.uniform(0.0, 1.0, n_demos) * (rng.random(n_demos) < 0.5)
    prev_run = np.full(n_demos, -1, np.int64)
    for d in range(n_demos):
        mine = np.flatnonzero(runs["demo"] == d)
        if rng.random() < 0.8:
            prev_run[d] = rng.choice(mine)
    v_track = rng.normal(0.0, 10.0, n_demos)
    v_track -= v_track.max()
    rate = float(rng.uniform(0.0, 2.0))
    dt = float(rng.choice([PERIOD, rng.uniform(0.0, 0.25)]))
    limit = np.where(rng.random(n_demos) < 0.3, np.inf, rng.uniform(-0.1, 1.1, n_demos) * durations)
    # the weight of the evidence between demonstrations (the leader's motion)
    evidence = float(rng.choice([0.0, 1.0, rng.uniform(0.0, 1.0)]))
    tracks = (t_track, t_blind, t_late, prev_run, v_track, rate, dt, evidence, limit)
    s = settings
    between = float(rng.choice([s.match_tolerance, s.repeatability, rng.uniform(0.0, 0.01)]))
    params = (
        PERIOD, s.forward_spread, s.backward_spread, s.tempo_uncertainty, -s.switch_cost, s.match_tolerance,
        between, s.distance_weight * s.window * between, _TIMING_HORIZON, s.tempo_speed,
        float(rng.choice([s.tempo_speed, s.tempo_slow_speed, 0.0])),
    )  # fmt: skip
    current = int(rng.integers(0, n_demos))
    return kept, kept_scores, y, tracks, params, current


#: The kernel's outputs, in order.
OUTPUTS = ("t", "blind", "late", "v", "near", "run", "jumped", "time", "var", "speed", "summary")


def _outputs(n_demos):
    out = [np.zeros(n_demos) for _ in OUTPUTS[:-1]] + [np.zeros(3)]
    out[OUTPUTS.index("run")] = np.zeros(n_demos, np.int64)
    out[OUTPUTS.index("jumped")] = np.zeros(n_demos, np.bool_)
    return out


@pytest.mark.skipif(not HAVE_NUMBA, reason="numba is not installed: the compiled track kernel does not exist")
@settings(max_examples=40)
@given(seed=st.integers(0, 2**32 - 1), n_demos=st.integers(1, 4), n_arms=st.integers(1, 2))
def test_track_kernel_matches_the_numpy_reference(seed, n_demos, n_arms):
    states, demo, elapsed = random_samples(seed % 1000, m=120, n_demos=n_demos, n_arms=n_arms, dwell=seed % 2 == 0)
    db = build_database(states, demo, elapsed, DatabaseSettings(spread_threshold=3e-3, min_node_size=2))
    s = RecognitionSettings()
    runs = leader_runs(db, s.match_tolerance / 4.0)
    args = (runs["node_start"], runs["node_stop"], runs["state"], runs["demo"], runs["lo"], runs["hi"], runs["speed"],
            runs["next"], runs["prev"])  # fmt: skip
    geometry = (db.n_arms, db.position_weight, db.orientation_weight, s.distance_weight)
    rng = np.random.default_rng(seed)
    for _ in range(5):
        kept, scores, y, tracks, params, current = _track_inputs(rng, db, runs, s)
        ref, fast = _outputs(db.n_demos), _outputs(db.n_demos)
        _track_reference(kept, scores, *args, y, *geometry, *tracks, *params, current, *ref)
        scratch = (np.zeros(db.n_demos), np.zeros(db.n_demos), np.zeros(db.n_demos), np.zeros(len(runs["first"])))
        _TRACK_KERNEL(kept, scores, len(kept), *args, y, *geometry, *tracks, *params, current, *fast, *scratch)
        for name, a, b in zip(OUTPUTS, ref, fast):
            if a.dtype.kind == "f":
                assert np.allclose(a, b, rtol=1e-12, atol=1e-12, equal_nan=True), (name, a, b)
                assert np.array_equal(np.isinf(a), np.isinf(b)), name
            else:
                assert np.array_equal(a, b), (name, a, b)


# --------------------------------------------------------------------------------------
# runs of the last level


@pytest.fixture(scope="module")
def peg():
    demos = peg_transfer()
    return demos, fit(demos)


def _check_runs(db, runs, tolerance):
    lo_node, hi_node = int(db.level_offsets[-2]), int(db.level_offsets[-1])
    first = runs["first"]
    m = db.n_samples
    ends = np.concatenate([first[1:], [m]])
    assert first[0] == 0 and np.all(np.diff(first) > 0)
    for v in range(db.n_nodes):
        a, b = runs["node_start"][v], runs["node_stop"][v]
        if not lo_node <= v < hi_node:
            assert a == b
            continue
        # the runs of a node partition its samples
        assert b > a and first[a] == db.node_start[v] and ends[b - 1] == db.node_stop[v]
    for r in range(len(first)):
        rows = np.arange(first[r], ends[r])
        assert np.all(db.sample_demo[rows] == runs["demo"][r])
        assert np.all(np.diff(db.sample_original[rows]) == 1)  # consecutive in time
        assert runs["lo"][r] == db.sample_elapsed[rows[0]] and runs["hi"][r] == db.sample_elapsed[rows[-1]]
        assert np.array_equal(runs["state"][r], db.sample_state[rows[0]])
    # within a run every state is within the tolerance of the first, raw or averaged over time
    run_of = np.repeat(np.arange(len(first)), ends - first)
    d = pose_distance(db.sample_state, runs["state"][run_of], db.position_weight, db.orientation_weight)
    averaged = smoothed_leader_states(db)
    d_averaged = pose_distance(averaged, averaged[first][run_of], db.position_weight, db.orientation_weight)
    # (arccos of the dot of two equal quaternions is up to ~3e-8 rad: 1e-9 m-equivalent)
    assert np.all((d <= tolerance + 1e-8) | (d_averaged <= tolerance + 1e-8))
    # ... and on a clean recording (these are), the raw one alone: no run reaches across a dwell's edge
    noise = np.median(pose_distance(db.sample_state, averaged, db.position_weight, db.orientation_weight))
    assert np.all(d <= tolerance + 4.0 * noise + 1e-8)
    assert np.all(np.isfinite(runs["speed"])) and np.all(runs["speed"] >= 0)
    # next / prev: each demonstration's runs in time order, as a chain
    for d in np.unique(runs["demo"]):
        mine = np.flatnonzero(runs["demo"] == d)
        chain = mine[np.argsort(runs["lo"][mine])]
        assert np.array_equal(runs["next"][chain], np.r_[chain[1:], -1])
        assert np.array_equal(runs["prev"][chain], np.r_[-1, chain[:-1]])


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_runs_on_random_databases(seed):
    states, demo, elapsed = random_samples(seed, m=300, n_demos=3, n_arms=1 + seed % 2, dwell=True)
    db = build_database(states, demo, elapsed, DatabaseSettings(spread_threshold=2e-3, min_node_size=2))
    for tolerance in (0.0, 2.5e-4, 5e-3):
        runs = leader_runs(db, tolerance)
        _check_runs(db, runs, tolerance)
        if tolerance == 0.0:
            continue  # (equal quaternions are ~1e-9 apart through arccos: a zero tolerance splits a dwell)
        # a dwell (the same pose repeated within a demonstration) is one run spanning it; where the
        # recording is this rough (random poses: its 'noise', their distance from their average, is
        # large), the averaged states can carry the run before it over the dwell's first samples
        same = np.all(states[1:] == states[:-1], axis=1) & (demo[1:] == demo[:-1])
        edges = np.flatnonzero(np.diff(np.concatenate([[0], same.astype(int), [0]])))
        dwells = [(a, b) for a, b in zip(edges[::2], edges[1::2]) if b - a >= 2]
        assert dwells
        position = np.empty(db.n_samples, np.int64)
        position[db.sample_original] = np.arange(db.n_samples)
        for a, b in dwells:  # original samples a .. b are the same pose
            r = int(np.searchsorted(runs["first"], position[a], side="right")) - 1
            if runs["hi"][r] < elapsed[b]:  # carried over: the next run spans the rest
                assert runs["hi"][r] - elapsed[a] <= RUN_SMOOTHING + 1e-9
                r = runs["next"][r]
            assert runs["lo"][r] <= elapsed[a] + RUN_SMOOTHING + 1e-9 and runs["hi"][r] >= elapsed[b]


def test_smoothed_leader_states_average_within_each_demonstration():
    rng = np.random.default_rng(3)
    states, demo, elapsed = random_samples(3, m=200, n_demos=2, n_arms=2, dwell=False)
    db = build_database(states, demo, elapsed, DatabaseSettings(spread_threshold=2e-3, min_node_size=2))
    assert np.array_equal(smoothed_leader_states(db, 0.0), db.sample_state)
    # a brute-force moving average in time order, demonstration by demonstration, against the fast one
    seconds = 0.02
    k = int(round(seconds / float(np.median(np.diff(elapsed)[demo[1:] == demo[:-1]]))))
    assert k >= 1
    expect = np.empty_like(states)
    for d in np.unique(demo):
        rows = np.flatnonzero(demo == d)
        own = states[rows].copy()
        for o in range(3, own.shape[1], 7):  # sign-continuous quaternions
            for i in range(1, len(own)):
                if own[i, o : o + 4] @ own[i - 1, o : o + 4] < 0:
                    own[i, o : o + 4] *= -1.0
        for i in range(len(rows)):
            window = own[max(i - k, 0) : i + k + 1].mean(axis=0)
            for o in range(3, own.shape[1], 7):
                window[o : o + 4] /= np.linalg.norm(window[o : o + 4])
            expect[rows[i]] = window
    got = np.empty_like(states)
    got[db.sample_original] = smoothed_leader_states(db, seconds)
    assert np.allclose(got, expect, atol=1e-12)
    # sign flips in the input change nothing
    flipped = states.copy()
    flip = rng.random(len(flipped)) < 0.3
    flipped[flip, 3:7] *= -1.0
    db2 = build_database(flipped, demo, elapsed, DatabaseSettings(spread_threshold=2e-3, min_node_size=2))
    got2 = np.empty_like(states)
    got2[db2.sample_original] = smoothed_leader_states(db2, seconds)
    for o in range(3, states.shape[1], 7):
        dots = np.abs(np.sum(got[:, o : o + 4] * got2[:, o : o + 4], axis=1))
        assert np.allclose(dots, 1.0, atol=1e-9)


def test_a_noisy_recording_keeps_its_dwell_one_run(peg):
    # 0.1 mm of sensor noise on the demonstrated leader, sample to sample 25 mm/s at 125 Hz: a dwell
    # had become a scatter of one-sample runs timed as motion, through which the tracks ran about a
    # quarter fast (the follower ended 0.18 of the task ahead on the steady execution)
    demos, _ = peg
    noisy = peg_transfer()
    rng = np.random.default_rng(0)
    for d in noisy:
        d.arms["leader"].pose[:, :3] += rng.normal(0.0, 1e-4, d.arms["leader"].pose[:, :3].shape)
    model = fit(noisy)
    runs = leader_runs(model.database, model.settings.recognition.match_tolerance / 4.0)
    # the rest at the start of each demonstration (about 1.3 s): a few runs, not a hundred, and slow
    for j, d in enumerate(demos):
        v = np.linalg.norm(np.diff(d.arms["leader"].position, axis=0), axis=1)
        rest_end = d.elapsed[int(np.argmax(v > 1e-9))]
        mine = np.flatnonzero((runs["demo"] == j) & (runs["hi"] < rest_end - 0.1))
        assert len(mine) <= 3, len(mine)
        assert np.all(runs["speed"][mine] < model.settings.recognition.tempo_speed)
    e = simulate_operator(noisy, 0, OperatorProfile(), rate=500.0)
    run = model.follower().run(e.t, e.states)
    assert np.max(run.phase - e.phase) <= 0.02


def test_runs_of_the_peg_transfer(peg):
    demos, model = peg
    db = model.database
    tolerance = model.settings.recognition.match_tolerance / 4.0
    runs = leader_runs(db, tolerance)
    _check_runs(db, runs, tolerance)
    assert len(runs["first"]) < db.n_samples / 2  # much leader rest: runs compress it
    # the leader's rest at the start of each demonstration is one run spanning it
    for j, d in enumerate(demos):
        v = np.linalg.norm(np.diff(d.arms["leader"].position, axis=0), axis=1)
        rest_end = d.elapsed[int(np.argmax(v > 1e-9))]
        assert rest_end > 0.5
        r = np.flatnonzero((runs["demo"] == j) & (runs["lo"] == 0.0))
        assert len(r) == 1 and runs["hi"][r[0]] >= rest_end - 1e-9
        assert runs["speed"][r[0]] == 0.0


# --------------------------------------------------------------------------------------
# the recognizer on replays


def _replay(recognizer, t, states):
    k = len(t)
    demo, phase, status, rate = np.zeros(k, int), np.zeros(k), np.zeros(k, int), np.zeros(k)
    recognizer.reset()
    for i in range(k):
        r = recognizer.observe(t[i], states[i])
        demo[i], phase[i], status[i], rate[i] = r.demo, r.phase, r.status, r.rate
    return demo, phase, status, rate


@pytest.fixture(scope="module")
def endoscope():
    demos = endoscope_task()
    return demos, fit(demos)


@pytest.mark.parametrize("task", ["peg", "endoscope"])
def test_recognizer_on_clean_replays_of_every_demonstration(task, peg, endoscope):
    demos, model = peg if task == "peg" else endoscope
    recognizer = Recognizer(model.database, model.sample_period, model.settings.recognition)
    for j, d in enumerate(demos):
        # the demonstration's own leader samples, at its own 125 Hz
        e = simulate_operator(demos, j, OperatorProfile(), rate=1.0 / model.sample_period)
        demo, phase, status, _ = _replay(recognizer, e.t, e.states)
        assert np.all(status[: model.settings.recognition.window - 1] == WAITING)
        assert np.all(status[model.settings.recognition.window :] == TRACKING)
        valid = e.t >= 0.5
        distinct = distinct_mask(demos, e) & valid
        assert distinct.sum() > 0.2 * len(e.t)
        assert np.mean(demo[distinct] == j) >= 0.99, (d.label, np.mean(demo[distinct] == j))
        observable = observable_mask(demos, e) & valid & (demo == j)
        error = np.abs(phase - e.phase)[observable]
        assert np.median(error) <= 0.003 and np.percentile(error, 95) <= 0.01, (d.label, np.median(error))


def test_recognizer_keeps_its_memory_while_the_leader_is_far(peg):
    demos, model = peg
    recognizer = Recognizer(model.database, model.sample_period, model.settings.recognition)
    e = simulate_operator(demos, 2, OperatorProfile(), rate=250.0)
    far = e.states.copy()
    away = (e.t >= 16.0) & (e.t < 17.0)
    far[away, 1] -= 0.1
    demo, phase, status, _ = _replay(recognizer, e.t, far)
    inside = np.flatnonzero(away & (e.t >= 16.03))
    assert np.all(status[inside] == UNKNOWN)
    # far from every demonstration the answer stands still: neither demo nor time moves
    assert np.all(demo[inside] == 2) and np.ptp(phase[inside]) == 0.0
    after = e.t >= 17.1
    assert np.all(status[after] == TRACKING) and np.all(demo[after] == 2)


def test_recognizer_tempo_across_a_gap(peg):
    demos, model = peg
    recognizer = Recognizer(model.database, model.sample_period, model.settings.recognition)
    e = simulate_operator(demos, 0, OperatorProfile(), rate=250.0)
    keep = ~((e.t >= 14.0) & (e.t < 15.0))  # one second without samples, then a dwell (the leader rests)
    t, states = e.t[keep], e.states[keep]
    demo, phase, status, rate = _replay(recognizer, t, states)
    after = (t >= 15.2) & (t < 17.0)
    # the operator went on at 1x: the rate says so, and the phase does not run ahead of the operator
    assert np.all(np.abs(rate[after] - 1.0) <= 0.1), rate[after].max()
    assert np.max(phase[after] - e.phase[keep][after]) <= 0.01


def test_recognizer_warm_up_leaves_no_trace(peg):
    _, model = peg
    recognizer = Recognizer(model.database, model.sample_period, model.settings.recognition)
    r = recognizer.result
    assert r.status == WAITING and r.updates == 0 and recognizer.observations.count == 0
    assert np.all(r.sequence == -1) and recognizer.observations.last_time == -math.inf


@pytest.mark.parametrize("bad", [math.inf, math.nan, -math.inf])
def test_a_non_finite_time_is_no_observation_and_never_the_latest(bad):
    ow = ObservationWindow(3, PERIOD, 7, max_gap=0.25)
    pose = np.array([0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0])
    assert ow.push(0.0, pose) == 1
    assert ow.push(bad, pose) == 0
    assert ow.last_time == 0.0
    assert ow.push(PERIOD, pose) == 1  # time goes on


@pytest.mark.parametrize("scale", [0.0, 1e-300, 0.5, 1.0 - 2e-3, 1.0 + 2e-3, 100.0, 1e200])
def test_a_quaternion_off_unit_is_a_missing_observation(scale):
    from coarm.demonstrations import UNIT_TOLERANCE

    ow = ObservationWindow(3, PERIOD, 14, max_gap=0.25)
    unit = np.array([0.01, 0.02, 0.03, 0.5, 0.5, 0.5, 0.5] * 2)
    assert ow.push(0.0, unit) == 1
    for arm in range(2):
        bad = unit.copy()
        bad[7 * arm + 3 : 7 * arm + 7] *= scale
        assert ow.push(PERIOD, bad) == 0  # either arm's quaternion: a missing sample
        assert ow.last_time == 0.0
    near = unit.copy()
    near[3:7] *= 1.0 + 0.5 * UNIT_TOLERANCE  # within the files' tolerance: an observation, normalized
    assert ow.push(PERIOD, near) == 1
    assert abs(np.linalg.norm(ow.newest[3:7]) - 1.0) <= 1e-12


def _ease_into_dwell(label, rate, shift):
    """A leader easing (cosine profile) into a 4 s dwell while the follower works, sampled at ``rate``."""
    from coarm import ArmTrajectory, Demonstration

    t = np.arange(0.0, 10.0 + 1e-9, 1.0 / rate)
    s = 0.5 - 0.5 * np.cos(np.pi * np.clip(t / 6.0, 0.0, 1.0))
    w = 0.5 - 0.5 * np.cos(np.pi * np.clip((t - 5.0) / 5.0, 0.0, 1.0))
    q = np.tile([1.0, 0.0, 0.0, 0.0], (len(t), 1))
    leader = np.concatenate([np.stack([0.2 * s, shift + 0.05 * np.sin(2 * s), 0 * s], axis=1), q], axis=1)
    follower = np.concatenate([np.stack([0.3 + 0 * w, 0.1 * w, 0.15 * w], axis=1), q], axis=1)
    return Demonstration(label, t, {"leader": ArmTrajectory(leader), "follower": ArmTrajectory(follower)})


@pytest.mark.parametrize("rate", [30.0, 125.0])
def test_tempo_into_a_dwell_at_demonstration_speed(rate):
    # an operator at exactly demonstration speed, easing into a dwell: the tempo carried into the dwell
    # is 1. At 30 Hz the best match among the kept nodes stalled at the edge of the dwell's node (whose
    # mean, at the dwell pose, the search did not keep yet) for four updates, and the tempo came out
    # 0.85: 18 mm behind in the dwell. The pose's timing follows the path across the node boundary and
    # interpolates between runs.
    from coarm import DemonstrationSet

    demos = DemonstrationSet([_ease_into_dwell("a", rate, 0.0), _ease_into_dwell("b", rate, 0.08)])
    model = fit(demos)
    t = np.arange(0.0, 11.0, 0.002)
    d = demos[0]
    tt = np.minimum(t, d.t[-1])
    leader = np.stack([np.interp(tt, d.t, d.arms["leader"].pose[:, i]) for i in range(7)], axis=1)
    truth = np.stack([np.interp(tt, d.t, d.arms["follower"].pose[:, i]) for i in range(3)], axis=1)
    run = model.follower().run(t, leader)
    dwell = (t > 6.5) & (t < 9.5)
    lag = tt[dwell] / d.t[-1] - run.phase[dwell]  # was up to 0.05 of the task at 30 Hz
    assert np.all(np.abs(lag) < 0.01), (lag.min(), lag.max())
    error = np.linalg.norm(run.states[:, :3] - truth, axis=1)
    assert error[t > 1.0].max() < 5e-3


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_run_starts_loop_matches_numpy(seed, monkeypatch):
    # the compiled loop (run as Python where numba is absent) against the NumPy form, on a noisy
    # recording (the averaged states decide there) and a rough random one
    import coarm.recognition as R

    if R._ROW_DISTANCE is None:
        monkeypatch.setattr(R, "_ROW_DISTANCE", R._row_distance)
    states, demo, elapsed = random_samples(seed, m=300, n_demos=3, n_arms=1 + seed % 2, dwell=True)
    rng = np.random.default_rng(seed)
    noisy = states.copy()
    for o in range(0, states.shape[1], 7):
        noisy[:, o : o + 3] += rng.normal(0.0, 1e-4, (len(states), 3))
    for data in (states, noisy):
        db = build_database(data, demo, elapsed, DatabaseSettings(spread_threshold=2e-3, min_node_size=2))
        lo_node, hi_node = int(db.level_offsets[-2]), int(db.level_offsets[-1])
        node_of = np.repeat(np.arange(lo_node, hi_node), db.node_stop[lo_node:hi_node] - db.node_start[lo_node:hi_node])
        joinable = np.zeros(db.n_samples, bool)
        joinable[1:] = (node_of[1:] == node_of[:-1]) & (db.sample_demo[1:] == db.sample_demo[:-1])
        averaged = smoothed_leader_states(db)
        slack = np.full(db.n_samples, 4e-4)
        for tolerance in (2.5e-4, 1e-3):
            expect = R._run_starts_numpy((db.sample_state, averaged, slack), joinable, db, tolerance)
            breaks = np.concatenate([np.flatnonzero(~joinable[1:]) + 1, [db.n_samples]])
            segment_end = breaks[np.searchsorted(breaks, np.arange(db.n_samples), side="right")]
            got = np.zeros(db.n_samples, np.bool_)
            R._run_starts_loop(db.sample_state, averaged, slack, segment_end, tolerance, db.n_arms,
                               db.position_weight, db.orientation_weight, got)  # fmt: skip
            assert np.array_equal(got, expect)


def _slow_spiral(label, seconds=20.0, rate=125.0):
    """A leader drawing a spiral at about 9 mm/s (slower than ``tempo_speed``), the follower an arc beside it."""
    from coarm import ArmTrajectory, Demonstration

    t = np.arange(0.0, seconds, 1.0 / rate)
    u = t / seconds
    angle = 2.0 * np.pi * u
    q = np.tile([1.0, 0.0, 0.0, 0.0], (len(t), 1))
    leader = np.stack([0.03 * np.cos(angle), 0.03 * np.sin(angle), 0.02 * u], axis=1)
    follower = np.stack([0.3 + 0.05 * u, 0.04 * np.sin(angle), 0.01 * np.cos(angle)], axis=1)
    arms = {"leader": ArmTrajectory(np.hstack([leader, q])), "follower": ArmTrajectory(np.hstack([follower, q]))}
    return Demonstration(label, t, arms)


@pytest.mark.parametrize("slow_speed", [0.005, 0.0])
def test_slow_motion_times_the_operator_after_a_pause(slow_speed):
    # a leader that never moves as fast as tempo_speed (2 cm/s: a surgeon's tool tying a knot moves slower
    # two thirds of the time): after a pause the 0.5 s fit held the pause's rate of zero until faster motion
    # came, which here never does, and the follower, fed the stale rate forward, ran 1 demonstration second
    # behind the operator for 20 s on the JIGSAWS knot tying. The slow motion since, fitted over 2 s, takes over.
    from coarm import DemonstrationSet
    from coarm.model import Settings

    demos = DemonstrationSet([_slow_spiral("spiral")])
    settings = Settings(recognition=RecognitionSettings(tempo_slow_speed=slow_speed))
    model = fit(demos, settings)
    e = simulate_operator(demos, 0, OperatorProfile(speed=0.5, pauses=((0.3, 2.0),)), rate=125.0)
    follower = model.follower()
    tempo, phase = np.zeros(len(e.t)), np.zeros(len(e.t))
    for i, t in enumerate(e.t):
        follower.step(float(t), e.states[i])
        tempo[i], phase[i] = follower.recognizer.result.rate, follower.dmp.progress
    resumed = e.t[np.flatnonzero(e.paused)[-1]]
    later = e.t > resumed + 3.0
    lag = (e.phase - phase)[later] * demos[0].duration  # demonstration seconds
    if slow_speed > 0.0:
        # the pause leaves the slow fit where it ends: 1.5 s on, the rate is the operator's (a fit that
        # kept the pause's zeros had set a quarter of it, and it stuck where nothing faster came)
        soon = (e.t > resumed + 1.5) & (e.phase < 0.98)
        assert np.all(np.abs(tempo[soon] - 0.5) < 0.05), (tempo[soon].min(), tempo[soon].max())
        assert np.all(np.abs(lag) < 0.3), (lag.min(), lag.max())
        assert np.all(phase - e.phase <= 0.01)  # never ahead
    else:  # what the default mends: the rate of the pause, fed forward, holds the follower back
        assert tempo[-1] < 0.1, tempo[-1]
        assert np.median(lag) > 0.5, np.median(lag)


# --------------------------------------------------------------------------------------
# the leader's offset (leader_offset_time): a calibration error estimated online


def _shifted_replay(demos, j, offset, rate=125.0):
    e = simulate_operator(demos, j, OperatorProfile(), rate=rate)
    states = e.states.copy()
    states[:, :3] += offset
    return e, states


@pytest.mark.parametrize("offset_mm", [(3.0, -4.0, 2.0), (0.0, 0.0, -6.0), (-7.0, 5.0, 0.0)])
def test_a_constant_leader_offset_is_estimated_and_taken_off(peg, offset_mm):
    demos, model = peg
    offset = np.array(offset_mm) * 1e-3
    settings = model.settings.recognition.replace(leader_offset_time=1.0)
    recognizer = Recognizer(model.database, model.sample_period, settings)
    e, states = _shifted_replay(demos, 0, offset)
    estimate = np.zeros((len(e.t), 3))
    for i in range(len(e.t)):
        recognizer.observe(e.t[i], states[i])
        estimate[i] = recognizer.leader_offset[0]
    # once the leader has moved through the reach (its path turns in every direction), the estimate is
    # the offset to within a millimetre, and stays so to the end; it moves at most match_tolerance per
    # leader_offset_time (1 mm/s here), so 8.6 mm take 9 s
    moved = e.t > 12.0
    err = np.linalg.norm(estimate[moved] - offset, axis=1)
    assert err.max() < 1e-3, err.max()
    # what is taken off is the estimate shortened by leader_offset_deadband, in its direction
    dead = settings.leader_offset_deadband
    est, applied = recognizer.leader_offset[0], recognizer.applied_leader_offset[0]
    assert dead == 0.0005 and np.linalg.norm(est) > 5 * dead
    np.testing.assert_allclose(applied, est * (1.0 - dead / np.linalg.norm(est)), rtol=1e-12, atol=1e-15)
    recognizer.leader_offset[0, 0] = recognizer.applied_leader_offset[0, 0] = 1.0  # copies: the state is kept
    assert np.all(recognizer.leader_offset[0] == est) and np.all(recognizer.applied_leader_offset[0] == applied)
    # with leader_offset_time 0 the observations are taken as they come
    plain = Recognizer(model.database, model.sample_period, settings.replace(leader_offset_time=0.0))
    for i in range(200):
        plain.observe(e.t[i], states[i])
    assert np.all(plain.leader_offset == 0.0) and np.all(plain.applied_leader_offset == 0.0)
    recognizer.reset()
    assert np.all(recognizer.leader_offset == 0.0) and np.all(recognizer.applied_leader_offset == 0.0)


def test_each_leader_arm_s_offset_is_estimated_on_its_own():
    # two leader arms registered differently (the endoscope task: two tools lead, the camera follows):
    # each arm's estimate converges on its own offset (0.1 mm at most by the end; 3.6 and 4 mm here)
    demos = endoscope_task()
    model = fit(demos)
    offsets = np.array([[0.003, 0.0, -0.002], [0.0, -0.004, 0.0]])
    e = simulate_operator(demos, 1, OperatorProfile(), rate=125.0)
    states = e.states.copy()
    for a in range(2):
        states[:, POSE_SIZE * a : POSE_SIZE * a + 3] += offsets[a]
    recognizer = Recognizer(model.database, model.sample_period, model.settings.recognition)
    for i in range(len(e.t)):
        recognizer.observe(e.t[i], states[i])
    assert recognizer.leader_offset.shape == (2, 3)
    assert np.linalg.norm(recognizer.leader_offset - offsets, axis=1).max() < 2e-4
    norms = np.linalg.norm(recognizer.leader_offset, axis=1, keepdims=True)
    dead = model.settings.recognition.leader_offset_deadband
    np.testing.assert_allclose(recognizer.applied_leader_offset, recognizer.leader_offset * (1 - dead / norms))


def test_an_offset_estimate_within_the_deadband_changes_nothing(peg):
    # a leader retracing a demonstration without any offset reads as a tenth or two of a millimetre of it
    # (0.1-0.43 mm over the eight seeds' 56 executions): within leader_offset_deadband none is taken off,
    # and every answer is the one without the estimate (taking 0.15 mm off had cost 0.6 to 1.7 mm p95 here)
    demos, model = peg
    e = simulate_operator(demos, 1, OperatorProfile(), rate=125.0)
    on = Recognizer(model.database, model.sample_period, model.settings.recognition)
    off = Recognizer(model.database, model.sample_period, model.settings.recognition.replace(leader_offset_time=0.0))
    assert on.settings.leader_offset_time == 1.0  # on by default
    norms = np.zeros(len(e.t))
    for i in range(len(e.t)):
        a, b = on.observe(e.t[i], e.states[i]), off.observe(e.t[i], e.states[i])
        assert (a.demo, a.status, a.time, a.rate, a.margin) == (b.demo, b.status, b.time, b.rate, b.margin), i
        norms[i] = np.linalg.norm(on.leader_offset[0])
        assert np.all(on.applied_leader_offset == 0.0)
    assert 0.0 < norms.max() < on.settings.leader_offset_deadband  # estimated all the same


def test_the_offset_estimate_is_bounded_and_a_leader_far_off_is_still_unknown(peg):
    demos, model = peg
    settings = model.settings.recognition.replace(leader_offset_time=0.5, leader_offset_max=0.004)
    recognizer = Recognizer(model.database, model.sample_period, settings)
    e, states = _shifted_replay(demos, 0, np.array([0.0, 0.0, 0.008]))
    status = np.zeros(len(e.t), int)
    norms = np.zeros(len(e.t))
    sel = (e.t >= 9.0) & (e.t < 10.0)
    states[sel, 1] += 0.05  # 5 cm away for a second, as to something never demonstrated
    for i in range(len(e.t)):
        status[i] = recognizer.observe(e.t[i], states[i]).status
        norms[i] = np.linalg.norm(recognizer.leader_offset[0])
    assert norms.max() <= 0.004 + 1e-12 and norms[e.t > 8.0].min() > 0.0039  # held at the bound
    # the estimate does not follow an excursion: unknown within a tick or two of it, the whole second
    assert np.all(status[(e.t >= 9.05) & (e.t < 10.0)] == UNKNOWN)


def test_evidence_between_demonstrations_is_the_leader_s_motion(peg):
    # a leader holding still repeats one observation: its evidence between demonstrations is nil; moving at
    # evidence_speed or faster it counts in full, slower in proportion; 0.5 mm of sensor noise on a still
    # leader, smoothed over 0.1 s, counts little
    _, model = peg
    rec = Recognizer(model.database, model.sample_period, RecognitionSettings())
    period = model.sample_period
    pose = model.database.sample_state[0].copy()

    def weights(velocity, noise=0.0, n=200, seed=0):
        rec.reset()
        rng = np.random.default_rng(seed)
        out = []
        for k in range(n):
            y = pose.copy()
            y[:3] += np.asarray(velocity) * k * period + rng.normal(0.0, noise, 3)
            out.append(rec._evidence(y, period))
        return np.array(out)

    assert weights((0.0, 0.0, 0.0))[0] == 0.0 and np.all(weights((0.0, 0.0, 0.0)) == 0.0)
    assert np.allclose(weights((0.04, 0.0, 0.0))[100:], 1.0)
    assert np.allclose(weights((0.0, 0.01, 0.0))[100:], 0.5, atol=1e-3)  # the average settles as (1 - dt / 0.1 s)^k
    noisy = weights((0.0, 0.0, 0.0), noise=0.0005)
    assert np.median(noisy[50:]) < 0.5
    assert rec._evidence(pose, 0.0) == 0.0  # no time passed: no new observation
