"""Hierarchical search: max-marginal passes against the paper's brute-force enumeration."""

import tracemalloc

import numpy as np
import pytest
from hypothesis import event, given
from hypothesis import strategies as st

from coarm.bench import execution_windows, synthetic_demonstrations
from coarm.compiled import HAVE_NUMBA
from coarm.database import DatabaseSettings, build_database, database_from_demonstrations
from coarm.errors import InputError, SettingsError
from coarm.geometry import pose_distance
from coarm.recognition import (
    SLACK,
    HierarchicalSearch,
    RecognitionSettings,
    _bruteforce_level,
    level_margins,
)
from test_database import random_samples

BACKENDS = ["numpy", "numba"] if HAVE_NUMBA else ["numpy"]
#: Scores are sums of a few terms of magnitude <= ~1e3: two exact evaluations in a
#: different order agree to ~1e-12. A node whose best score lies within TOL of a
#: decision boundary may legitimately fall on either side.
TOL = 1e-9


def small_database(seed, m, n_demos, n_arms, threshold):
    states, demo, elapsed = random_samples(seed, m=m, n_demos=n_demos, n_arms=n_arms, dwell=seed % 3 == 0)
    db = build_database(states, demo, elapsed, DatabaseSettings(spread_threshold=threshold, min_node_size=2))
    return db, states


def make_window(states, rng, w, far):
    """w consecutive samples (noisy, some skipped) or, when ``far``, poses away from every sample."""
    i = rng.integers(0, len(states) - 2 * w)
    rows = i + np.cumsum(rng.integers(0, 3, w))
    window = states[rows].copy()
    window[:, 0::7] += rng.normal(0.0, 1e-3, (w, window.shape[1] // 7))
    if far:
        window[:, 0::7] += 0.05
    return window


def considered_nodes(db, kept_above, level, first_level):
    if level == first_level:
        return np.arange(db.level_offsets[level - 1], db.level_offsets[level])
    first = db.node_first_child[kept_above]
    count = db.node_child_count[kept_above]
    return np.concatenate([np.arange(f, f + c) for f, c in zip(first, count)])


def decision_values(search, window, nodes, level):
    """Brute-force max-marginals of the considered nodes and the values that decide keeping."""
    emit = search._emissions(window, nodes)
    sub = search._zeta()[nodes][:, nodes].tocoo()
    marginal, last, best, _ = _bruteforce_level(emit, (sub.row, sub.col, sub.data), search._z0)
    boundaries = [best - search.margins[level - 1] - SLACK * (1.0 + abs(best))]
    cap = search.settings.max_kept
    if cap and len(nodes) > cap:
        boundaries.append(np.sort(marginal)[::-1][cap - 1])
    return marginal, last, boundaries


def compare(db, fast, brute, window):
    """Same kept nodes on every level and the same best sequence, up to near-ties (then True)."""
    rf, rb = fast.search(window), brute.search(window)
    kept = None
    for level in range(fast.first_level, db.n_levels + 1):
        a, b = rf.kept_at_level(level), rb.kept_at_level(level)
        if not np.array_equal(a, b):
            nodes = considered_nodes(db, kept, level, fast.first_level)
            marginal, _, boundaries = decision_values(brute, window, nodes, level)
            differ = np.setxor1d(a, b)
            local = np.searchsorted(nodes, differ)
            assert np.array_equal(nodes[local], differ)
            gap = np.min(np.abs(marginal[local][:, None] - np.array(boundaries)[None, :]), axis=1)
            assert np.all(gap <= TOL), (level, differ, gap)
            return True
        kept = a
    for level in range(1, fast.first_level):
        assert len(rf.kept_at_level(level)) == 0 and len(rb.kept_at_level(level)) == 0
    assert rf.score == pytest.approx(rb.score, abs=TOL)
    if not np.array_equal(rf.sequence, rb.sequence):
        # an exact tie between two sequences: both must score the best
        assert brute.score_sequence(window, rf.sequence) == pytest.approx(rb.score, abs=TOL)
        assert brute.score_sequence(window, rb.sequence) == pytest.approx(rb.score, abs=TOL)
        return True
    assert brute.score_sequence(window, rb.sequence) == pytest.approx(rb.score, abs=TOL)
    np.testing.assert_allclose(rf.kept_scores, rb.kept_scores, rtol=0, atol=TOL)
    if not fast.settings.max_kept:
        assert np.all(np.isin(rf.sequence, rf.kept))
    return False


@given(
    seed=st.integers(0, 2**32 - 1),
    m=st.integers(20, 90),
    n_demos=st.integers(1, 3),
    n_arms=st.integers(1, 2),
    w=st.sampled_from([2, 3, 4]),
    score=st.sampled_from(["log", "paper"]),
    backend=st.sampled_from(BACKENDS),
    cutoff=st.sampled_from([0.0, 0.5, 3.0, 10.0]),
    allowance=st.sampled_from([0.0, 0.3, 1.0]),
    max_kept=st.sampled_from([0, 0, 2, 5]),
    first_level=st.integers(1, 5),
    threshold=st.sampled_from([5e-4, 2e-3, 5e-3]),
    far=st.booleans(),
    weight=st.sampled_from([100.0, 1000.0, 5000.0]),
)
def test_fast_search_keeps_the_same_nodes_as_bruteforce(
    seed, m, n_demos, n_arms, w, score, backend, cutoff, allowance, max_kept, first_level, threshold, far, weight
):
    db, states = small_database(seed, m, n_demos, n_arms, threshold)
    settings = RecognitionSettings(
        window=w,
        score=score,
        backend=backend,
        cutoff=cutoff,
        allowance=allowance,
        max_kept=max_kept,
        first_level=first_level,
        distance_weight=weight,
    )
    fast = HierarchicalSearch(db, settings)
    brute = HierarchicalSearch(db, settings.replace(search="bruteforce"))
    rng = np.random.default_rng(seed)
    for _ in range(3):
        if compare(db, fast, brute, make_window(states, rng, w, far)):
            event("near tie")
            return


@pytest.mark.parametrize("backend", BACKENDS)
def test_numba_and_numpy_agree_on_synthetic_demonstrations(backend):
    demos = synthetic_demonstrations(seed=3)
    db = database_from_demonstrations(demos)
    windows, _, _ = execution_windows(demos, 200, window=3, seed=4)
    ref = HierarchicalSearch(db, RecognitionSettings(backend="numpy"))
    other = HierarchicalSearch(db, RecognitionSettings(backend=backend))
    for window in windows:
        a, b = ref.search(window), other.search(window)
        assert np.array_equal(a.sequence, b.sequence)
        assert a.score == pytest.approx(b.score, abs=TOL)
        for level in range(1, db.n_levels + 1):
            assert np.array_equal(a.kept_at_level(level), b.kept_at_level(level))


def test_exact_replay_finds_the_demonstrated_nodes():
    """One sample per leaf: a demonstrated window is found exactly, with score 0."""
    states, demo, elapsed = random_samples(1, m=60, n_demos=2, dwell=False)
    db = build_database(states, demo, elapsed, DatabaseSettings(spread_threshold=0.0, min_node_size=1))
    last = db.level_nodes(-1)
    assert len(last) == 60
    leaf_of = np.empty(60, np.int64)
    leaf_of[db.sample_original[db.node_start[last.start :]]] = np.arange(last.start, last.stop)
    for backend in BACKENDS:
        search = HierarchicalSearch(db, RecognitionSettings(backend=backend, window=3))
        for i in [0, 10, 25, 50]:
            if demo[i] != demo[i + 2]:
                continue
            result = search.search(states[i : i + 3])
            assert result.sequence.tolist() == leaf_of[i : i + 3].tolist()
            assert result.score == pytest.approx(0.0, abs=1e-6)  # distances 0 (up to arccos rounding), log 1 = 0
            assert result.kept_scores[np.searchsorted(result.kept, result.sequence[-1])] == result.score


@pytest.mark.parametrize("backend", BACKENDS)
def test_quaternion_signs_of_the_window_do_not_matter(backend):
    db, states = small_database(2, 80, 2, 2, 2e-3)
    search = HierarchicalSearch(db, RecognitionSettings(backend=backend))
    window = make_window(states, np.random.default_rng(0), 3, False)
    flipped = window.copy()
    flipped[1, 3:7] *= -1.0
    flipped[2, 10:14] *= -1.0
    a, b = search.search(window), search.search(flipped)
    assert np.array_equal(a.sequence, b.sequence) and a.score == b.score
    assert np.array_equal(a.kept, b.kept)


def test_scores_of_unseen_transitions():
    db, states = small_database(5, 60, 1, 1, 2e-3)
    window = make_window(states, np.random.default_rng(1), 2, False)
    last = db.level_nodes(-1)
    graph = db.transitions(counts=True)
    # a last-level node with a self-transition, and one it never moves to
    a = last.start + int(np.argmax(graph.diagonal()[last.start :]))
    b = next(v for v in range(last.start, last.stop) if graph[a, v] == 0)
    dist = pose_distance(window, db.node_mean[[a, b]], db.position_weight, db.orientation_weight).sum()
    log = HierarchicalSearch(db, RecognitionSettings(window=2, transition_floor=0.01), warm_up=False)
    paper = HierarchicalSearch(db, RecognitionSettings(window=2, score="paper"), warm_up=False)
    assert log.score_sequence(window, [a, b]) == pytest.approx(-1000.0 * dist + np.log(0.01))
    assert paper.score_sequence(window, [a, b]) == pytest.approx(-1000.0 * dist)
    p_self = db.transitions()[a, a]
    assert p_self > 0
    dist_aa = pose_distance(window, db.node_mean[[a, a]], db.position_weight, db.orientation_weight).sum()
    assert paper.score_sequence(window, [a, a]) == pytest.approx(-1000.0 * dist_aa + p_self)
    assert log.score_sequence(window, [a, a]) == pytest.approx(-1000.0 * dist_aa + np.log(max(p_self, 0.01)))


@pytest.mark.parametrize("backend", BACKENDS)
def test_cap_on_kept_nodes(backend):
    db, states = small_database(6, 90, 2, 1, 5e-4)
    capped = HierarchicalSearch(db, RecognitionSettings(backend=backend, max_kept=3, cutoff=50.0))
    free = HierarchicalSearch(db, RecognitionSettings(backend=backend, cutoff=50.0, max_kept=0))
    window = make_window(states, np.random.default_rng(2), 3, False)
    rc, rf = capped.search(window), free.search(window)
    assert all(len(rc.kept_at_level(lv)) <= 3 for lv in range(1, db.n_levels + 1))
    assert any(len(rf.kept_at_level(lv)) > 3 for lv in range(1, db.n_levels + 1))


def test_margins_grow_with_the_node_radius():
    db, _ = small_database(7, 90, 2, 1, 1e-3)
    s = RecognitionSettings(cutoff=2.0, allowance=0.5, distance_weight=100.0, window=4)
    margins = level_margins(db, s)
    off = db.level_offsets
    for level in range(1, db.n_levels):
        radius = np.median(db.node_radius[off[level - 1] : off[level]])
        assert margins[level - 1] == pytest.approx(2.0 + 0.5 * 100.0 * 4 * radius)
    # the last level keeps the nodes within the repeatability (per window sample) too
    assert margins[-1] == pytest.approx(2.0 + 100.0 * 4 * s.repeatability)
    assert np.all(level_margins(db, s.replace(allowance=0.0, repeatability=0.0)) == 2.0)


def test_bad_windows_and_settings():
    db, states = small_database(8, 40, 1, 1, 2e-3)
    search = HierarchicalSearch(db, RecognitionSettings(backend="numpy"))
    with pytest.raises(InputError, match="shape"):
        search.search(states[:2])
    bad = states[:3].copy()
    bad[1, 2] = np.nan
    with pytest.raises(InputError, match="non-finite"):
        search.search(bad)
    with pytest.raises(InputError, match="node ids"):
        search.score_sequence(states[:3], [0, 1, db.n_nodes])
    with pytest.raises(SettingsError):
        RecognitionSettings(score="max")
    with pytest.raises(SettingsError):
        RecognitionSettings(transition_floor=0.0)
    with pytest.raises(SettingsError):
        RecognitionSettings(window=0)
    deep = HierarchicalSearch(db, RecognitionSettings(first_level=99, backend="numpy"))
    assert deep.first_level == db.n_levels


@pytest.mark.skipif(not HAVE_NUMBA, reason="numba not installed")
def test_compiled_search_allocates_nothing_sized_by_the_database():
    demos = synthetic_demonstrations()
    db = database_from_demonstrations(demos)
    windows, _, _ = execution_windows(demos, 50, seed=5)
    search = HierarchicalSearch(db)
    for window in windows[:5]:
        search.search(window, copy=False)
    tracemalloc.start()
    tracemalloc.reset_peak()
    base, _ = tracemalloc.get_traced_memory()
    for window in windows:
        search.search(window, copy=False)
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    # a result object and a few array views, whatever the database size (the buffers are ~100 kB)
    assert peak - base < 4096


def test_pruned_search_finds_the_unpruned_best_on_synthetic_executions():
    """Default margins keep the branch of the best last-level sequence (measured in bench.pruning_survival)."""
    demos = synthetic_demonstrations(seed=9)
    db = database_from_demonstrations(demos)
    windows, _, _ = execution_windows(demos, 300, seed=10)
    backend = "numba" if HAVE_NUMBA else "numpy"
    pruned = HierarchicalSearch(db, RecognitionSettings(backend=backend))
    flat = HierarchicalSearch(db, RecognitionSettings(backend=backend, first_level=db.n_levels, cutoff=0.0))
    same = sum(np.array_equal(pruned.search(w).sequence, flat.search(w).sequence) for w in windows)
    assert same >= 0.98 * len(windows)
    no_allowance = HierarchicalSearch(db, RecognitionSettings(backend=backend, allowance=0.0))
    worse = sum(np.array_equal(no_allowance.search(w).sequence, flat.search(w).sequence) for w in windows)
    assert worse < same


def test_benchmarks_run_quickly_and_report_sane_numbers():
    from coarm import bench

    result = bench.hdb_benchmarks(quick=True)
    build = result["database_build"]["1x"]
    assert 10_000 < build["samples"] < 12_500 and build["build_s"]["median"] > 0 and build["peak_mib"] > 0
    rec = result["recognition"]["1x"]["recognition_us"]
    assert 0 < rec["median"] <= rec["p99"] and rec["n"] == 300
    for key in ("1x_w3", "1x_w5"):
        row = result["speedup_vs_bruteforce"][key]
        assert row["speedup"] > 1 and row["measured_windows"] >= 1 and row["sequences"] > 1
    assert result["speedup_vs_bruteforce"]["1x_w5"]["sequences"] > result["speedup_vs_bruteforce"]["1x_w3"]["sequences"]
    survival = result["pruning_survival"]["1x"]
    assert all(0.0 <= row[k] <= 1.0 for row in survival.values() for k in ("best_leaf_kept", "same_sequence"))
    assert survival["allowance=1"]["same_sequence"] >= survival["allowance=0"]["same_sequence"]
    assert result["tree_shape"]["1x"]["samples"] == build["samples"]
    assert result["tree_shape"]["1x"]["leaf_phase_span"]["median"] < 0.01
    shape = bench.tree_shape(database_from_demonstrations(synthetic_demonstrations()))
    assert shape["leaf_phase_span"]["median"] < 0.01


def test_scaled_benchmark_sets():
    from coarm import bench

    two = bench.scaled_demonstrations(2)
    one = bench.scaled_demonstrations(1)
    assert len(two) == 2 * len(one) and len(set(two.labels)) == len(two)
    assert abs(two.n_samples - 2 * one.n_samples) < 0.1 * one.n_samples
    assert len(bench.scaled_demonstrations(2, "synthetic")) == 8
    with pytest.raises(ValueError):
        bench.scaled_demonstrations(1, "nothing")
