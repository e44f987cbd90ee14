"""Hierarchical database: tree invariants, transition graphs, determinism, persistence."""

import glob

import numpy as np
import pytest
import scipy.sparse
from hypothesis import given
from hypothesis import strategies as st

from coarm.bench import synthetic_demonstrations
from coarm.database import (
    PREFIX,
    STOP_DEGENERATE,
    STOP_DEPTH,
    STOP_SIZE,
    STOP_SPLIT,
    STOP_SPREAD,
    DatabaseSettings,
    HierarchicalDatabase,
    build_database,
    database_from_demonstrations,
)
from coarm.errors import InputError, ModelFileError, SettingsError
from coarm.geometry import make_sign_continuous, pose_distance, pose_mean, quaternion_from_matrix
from coarm.io import read_npz, write_npz
from coarm.scenarios import peg_transfer
from conftest import shared_data


def random_samples(seed, m=200, n_demos=3, n_arms=1, dwell=True):
    """Smooth random leader motion of a few demonstrations, optionally with a dwell (repeated pose)."""
    rng = np.random.default_rng(seed)
    cuts = np.sort(rng.choice(np.arange(3, m - 3), n_demos - 1, replace=False)) if n_demos > 1 else []
    demo = np.zeros(m, np.int64)
    for c in cuts:
        demo[c:] += 1
    states = []
    for _ in range(n_arms):
        pos = np.cumsum(rng.normal(0.0, 2e-3, (m, 3)), axis=0)
        rot = np.cumsum(rng.normal(0.0, 0.05, (m, 3)), axis=0)
        angle = np.linalg.norm(rot, axis=1, keepdims=True)
        q = np.concatenate([np.cos(angle / 2), np.sin(angle / 2) * rot / np.maximum(angle, 1e-12)], axis=1)
        states.append(np.concatenate([pos, q], axis=1))
    states = np.concatenate(states, axis=1)
    if dwell:
        length = max(2, m // 8)
        i = rng.integers(0, m - length)
        states[i : i + length] = states[i]
    elapsed = np.zeros(m)
    for j in range(n_demos):
        rows = np.flatnonzero(demo == j)
        elapsed[rows] = np.arange(len(rows)) * 0.01
    return states, demo, elapsed


SMALL = DatabaseSettings(spread_threshold=1e-3, min_node_size=3)


@pytest.fixture(scope="module")
def db():
    states, demo, elapsed = random_samples(0, m=400, n_demos=3)
    return build_database(states, demo, elapsed, SMALL), (states, demo, elapsed)


def check_invariants(db, states, demo, elapsed, settings):
    """Every structural property the database promises, checked against the inputs."""
    m = len(states)
    off = db.level_offsets
    assert db.n_samples == m and off[0] == 0 and off[1] == 1
    order = db.sample_original
    assert np.array_equal(np.sort(order), np.arange(m))
    np.testing.assert_array_equal(db.sample_state, states[order])
    np.testing.assert_array_equal(db.sample_demo, demo[order])
    np.testing.assert_array_equal(db.sample_elapsed, elapsed[order])
    start, stop = db.node_start, db.node_stop
    # no empty node; every level tiles [0, m) with consecutive ranges
    assert np.all(stop > start)
    for level in range(1, db.n_levels + 1):
        ids = db.level_nodes(level)
        s, e = start[ids.start : ids.stop], stop[ids.start : ids.stop]
        assert s[0] == 0 and e[-1] == m and np.array_equal(s[1:], e[:-1])
    # parents and children agree; children are a contiguous run tiling the parent
    for v in range(db.n_nodes):
        level = db.node_level[v]
        kids = range(db.node_first_child[v], db.node_first_child[v] + db.node_child_count[v])
        if level == db.n_levels:
            assert db.node_child_count[v] == 0 and db.node_first_child[v] == -1 and db.node_leaf[v]
            continue
        assert db.node_child_count[v] in (1, 2)
        assert all(db.node_parent[c] == v and db.node_level[c] == level + 1 for c in kids)
        assert start[kids[0]] == start[v] and stop[kids[-1]] == stop[v]
        assert all(stop[a] == start[b] for a, b in zip(kids[:-1], kids[1:]))
        if db.node_leaf[v]:
            # a leaf is copied down unchanged
            (c,) = kids
            assert db.node_leaf[c] and db.node_stop_reason[c] == db.node_stop_reason[v]
            assert np.array_equal(db.node_mean[c], db.node_mean[v])
            assert db.node_spread[c] == db.node_spread[v] and db.node_radius[c] == db.node_radius[v]
        else:
            assert db.node_child_count[v] == 2
    assert db.node_parent[0] == -1
    # means and spreads against the geometry module, and the stop criterion of every node
    wp, wq = settings.position_weight, settings.orientation_weight
    for v in range(db.n_nodes):
        x = db.sample_state[start[v] : stop[v]]
        mean = pose_mean(x)
        d_ref = pose_distance(x, mean, wp, wq)
        got = db.node_mean[v].reshape(-1, 7)
        want = mean.reshape(-1, 7)
        np.testing.assert_allclose(got[:, :3], want[:, :3], rtol=0, atol=1e-12)
        assert np.all(got[:, 3] >= 0.0) and np.all(np.abs(np.sum(got[:, 3:] * want[:, 3:], axis=1)) > 1 - 1e-12)
        assert db.node_spread[v] == pytest.approx(d_ref.mean(), rel=1e-9, abs=1e-8)
        assert db.node_radius[v] == pytest.approx(d_ref.max(), rel=1e-9, abs=1e-8)
        measure = db.node_spread[v] if settings.spread == "mean" else db.node_radius[v]
        size = stop[v] - start[v]
        reason = db.node_stop_reason[v]
        if reason == STOP_SPLIT:
            assert measure >= settings.spread_threshold and size >= settings.min_node_size
            assert db.node_level[v] < settings.max_levels
        elif reason == STOP_SPREAD:
            assert measure < settings.spread_threshold
        elif reason == STOP_SIZE:
            assert size < settings.min_node_size
        elif reason == STOP_DEPTH:
            assert db.node_level[v] == settings.max_levels
        else:  # degenerate: 2-means found no two distinct sides
            assert d_ref.max() <= 1e-8 or size < 2
    check_transitions(db, demo)


def check_transitions(db, demo):
    """Counts equal the consecutive same-demo pairs per level; rows sum to 1 where not empty."""
    m = db.n_samples
    n = db.n_nodes
    inverse = np.empty(m, np.int64)
    inverse[db.sample_original] = np.arange(m)
    counts = db.transitions(counts=True)
    prob = db.transitions()
    pair = np.flatnonzero(demo[:-1] == demo[1:])  # consecutive samples of one demonstration
    expected = scipy.sparse.csr_matrix((n, n), dtype=np.int64)
    for level in range(1, db.n_levels + 1):
        node_of = db.sample_nodes(level)[inverse]  # node of each sample in input order
        ones = np.ones(len(pair), np.int64)
        expected = expected + scipy.sparse.coo_matrix((ones, (node_of[pair], node_of[pair + 1])), shape=(n, n)).tocsr()
        ids = db.level_nodes(level)
        local = db.transition_graph(level, counts=True)
        assert (local != counts[ids.start : ids.stop, ids.start : ids.stop]).nnz == 0
        assert local.sum() == len(pair)
    assert (counts != expected).nnz == 0
    assert np.all(counts.data > 0)
    rows = np.asarray(prob.sum(axis=1)).ravel()
    has_out = np.diff(counts.indptr) > 0
    np.testing.assert_allclose(rows[has_out], 1.0, rtol=0, atol=1e-12)
    assert np.all(rows[~has_out] == 0.0)
    # a row is empty only for a node all of whose samples end their demonstration
    last_sample = np.ones(m, bool)
    last_sample[pair] = False
    for v in np.flatnonzero(~has_out):
        assert np.all(last_sample[db.sample_original[db.node_samples(v)]])
    # nothing links two levels
    r, c = counts.nonzero()
    assert np.array_equal(db.node_level[r], db.node_level[c])


def test_transition_counts_small_by_hand():
    """Two demos A: p p q, B: q p: level-2 pairs p->p, p->q (A) and q->p (B)."""
    p = [0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0]
    q = [0.1, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0]
    states = np.array([p, p, q, q, p])
    demo = np.array([0, 0, 0, 1, 1])
    elapsed = np.array([0.0, 1.0, 2.0, 0.0, 1.0])
    db = build_database(states, demo, elapsed, DatabaseSettings(min_node_size=1))
    assert db.n_levels == 2
    ids = db.level_nodes(2)
    node_p = ids.start + int(db.sample_state[db.node_start[ids.start], 0] != 0.0)
    node_q = 2 * ids.start + 1 - node_p
    graph = db.transition_graph(2, counts=True).toarray()
    lp, lq = node_p - ids.start, node_q - ids.start
    assert graph[lp, lp] == 1 and graph[lp, lq] == 1 and graph[lq, lp] == 1 and graph[lq, lq] == 0
    prob = db.transition_graph(2).toarray()
    assert prob[lp].tolist() == [0.5, 0.5] and prob[lq, lp] == 1.0
    assert db.transition_graph(1, counts=True).toarray().tolist() == [[3]]


def test_invariants_on_random_motion(db):
    database, (states, demo, elapsed) = db
    assert database.n_levels > 3
    check_invariants(database, states, demo, elapsed, SMALL)


@given(
    seed=st.integers(0, 2**32 - 1),
    m=st.integers(12, 120),
    n_demos=st.integers(1, 4),
    n_arms=st.integers(1, 2),
    spread=st.sampled_from(["mean", "max"]),
    init=st.sampled_from(["farthest", "kmeans++"]),
    threshold=st.sampled_from([0.0, 5e-4, 2e-3, 1e-2]),
    min_size=st.integers(1, 6),
    max_levels=st.integers(1, 12),
)
def test_invariants_property(seed, m, n_demos, n_arms, spread, init, threshold, min_size, max_levels):
    states, demo, elapsed = random_samples(seed, m=m, n_demos=n_demos, n_arms=n_arms, dwell=seed % 2 == 0)
    settings = DatabaseSettings(
        spread_threshold=threshold,
        spread=spread,
        init=init,
        min_node_size=min_size,
        max_levels=max_levels,
        seed=seed % 1000,
    )
    database = build_database(states, demo, elapsed, settings)
    check_invariants(database, states, demo, elapsed, settings)
    again = HierarchicalDatabase.from_arrays(database.to_arrays())
    check_invariants(again, states, demo, elapsed, settings)


def arrays_equal_bytes(a, b):
    assert sorted(a) == sorted(b)
    for key in a:
        assert a[key].dtype == b[key].dtype and a[key].shape == b[key].shape, key
        assert a[key].tobytes() == b[key].tobytes(), key


@pytest.mark.parametrize("init", ["farthest", "kmeans++"])
def test_same_input_and_seed_give_byte_identical_arrays(tmp_path, init):
    states, demo, elapsed = random_samples(3, m=300)
    settings = SMALL.replace(init=init, seed=7)
    a = build_database(states, demo, elapsed, settings).to_arrays()
    b = build_database(states.copy(), demo.copy(), elapsed.copy(), settings).to_arrays()
    arrays_equal_bytes(a, b)
    write_npz(tmp_path / "a.npz", a)
    write_npz(tmp_path / "b.npz", b)
    assert (tmp_path / "a.npz").read_bytes() == (tmp_path / "b.npz").read_bytes()
    arrays_equal_bytes(read_npz(tmp_path / "a.npz"), a)


def test_kmeanspp_seed_changes_the_tree():
    states, demo, elapsed = random_samples(4, m=300)
    a = build_database(states, demo, elapsed, SMALL.replace(init="kmeans++", seed=1))
    b = build_database(states, demo, elapsed, SMALL.replace(init="kmeans++", seed=2))
    assert not np.array_equal(a.sample_original, b.sample_original)


@given(seed=st.integers(0, 2**32 - 1), n_arms=st.integers(1, 2), init=st.sampled_from(["farthest", "kmeans++"]))
def test_quaternion_signs_do_not_change_the_tree(seed, n_arms, init):
    states, demo, elapsed = random_samples(seed, m=150, n_arms=n_arms)
    rng = np.random.default_rng(seed)
    flipped = states.copy()
    for a in range(n_arms):
        flip = rng.random(len(states)) < 0.5
        flipped[flip, 7 * a + 3 : 7 * a + 7] *= -1.0
    settings = SMALL.replace(init=init)
    a = build_database(states, demo, elapsed, settings).to_arrays()
    b = build_database(flipped, demo, elapsed, settings).to_arrays()
    state_a, state_b = a.pop(PREFIX + "sample_state"), b.pop(PREFIX + "sample_state")
    arrays_equal_bytes(a, b)
    # the stored samples are the inputs, signs as given
    order = a[PREFIX + "sample_original"]
    assert np.array_equal(state_a, states[order]) and np.array_equal(state_b, flipped[order])


def test_single_pose_and_degenerate_splits():
    states = np.tile([0.1, 0.2, 0.3, 1.0, 0.0, 0.0, 0.0], (30, 1))
    demo, elapsed = np.zeros(30, np.int64), np.arange(30) * 0.01
    one = build_database(states, demo, elapsed)
    assert one.n_levels == 1 and one.n_nodes == 1 and one.node_leaf[0]
    assert one.transitions(counts=True).toarray().tolist() == [[29]]
    # a zero threshold cannot stop identical samples: the split is degenerate
    zero = build_database(states, demo, elapsed, DatabaseSettings(spread_threshold=0.0))
    assert zero.n_levels == 1 and zero.node_stop_reason[0] == STOP_DEGENERATE
    check_invariants(zero, states, demo, elapsed, DatabaseSettings(spread_threshold=0.0))


def test_max_levels_and_min_size_stop_the_tree():
    states, demo, elapsed = random_samples(5, m=300)
    shallow = build_database(states, demo, elapsed, DatabaseSettings(spread_threshold=0.0, max_levels=4))
    assert shallow.n_levels == 4 and len(shallow.level_nodes(-1)) == 8
    assert np.all(shallow.node_stop_reason[shallow.level_nodes(-1).start :] == STOP_DEPTH)
    fine = build_database(states, demo, elapsed, DatabaseSettings(spread_threshold=0.0, min_node_size=10))
    last = fine.level_nodes(-1)
    sizes = fine.node_stop[last.start :] - fine.node_start[last.start :]
    reasons = fine.node_stop_reason[last.start :]
    # with no spread threshold only the size stops a node, or the dwell's identical samples
    assert set(np.unique(reasons)) == {STOP_SIZE, STOP_DEGENERATE}
    assert np.all(sizes[reasons == STOP_SIZE] < 10)
    assert np.sum(reasons == STOP_DEGENERATE) == 1


def test_describe_counts_levels_and_leaves(db):
    database, _ = db
    info = database.describe()
    assert info["samples"] == 400 and info["demos"] == 3 and info["levels"] == database.n_levels
    assert info["last_level_nodes"] == len(database.level_nodes(-1))
    assert [row["nodes"] for row in info["per_level"]] == np.diff(database.level_offsets).tolist()
    assert sum(row["new_leaves"] for row in info["per_level"]) == info["last_level_nodes"]
    assert info["per_level"][-1]["leaves"] == info["last_level_nodes"]
    text = database.summary()
    assert f"{database.n_levels} levels" in text and len(text.splitlines()) == database.n_levels + 2
    _, demo, elapsed = db[1]
    assert database.demo_durations.tolist() == [elapsed[demo == j].max() for j in range(3)]


def test_bad_inputs_are_input_errors():
    states, demo, elapsed = random_samples(6, m=60)
    with pytest.raises(InputError, match="shape"):
        build_database(states[:, :6], demo, elapsed)
    bad = states.copy()
    bad[3, 0] = np.nan
    with pytest.raises(InputError, match="row 3"):
        build_database(bad, demo, elapsed)
    bad = states.copy()
    bad[4, 3:] *= 2.0
    with pytest.raises(InputError, match="not unit"):
        build_database(bad, demo, elapsed)
    mixed = demo.copy()
    mixed[1] = mixed[-1]
    with pytest.raises(InputError, match="contiguous"):
        build_database(states, mixed, elapsed)
    with pytest.raises(InputError, match="increase"):
        build_database(states, demo, np.zeros(60))
    with pytest.raises(InputError, match="integers"):
        build_database(states, demo.astype(float), elapsed)
    with pytest.raises(SettingsError):
        DatabaseSettings(position_weight=0.0, orientation_weight=0.0)
    with pytest.raises(SettingsError):
        DatabaseSettings(spread="median")


# -- persistence ----------------------------------------------------------------------------------


def test_round_trip_through_a_model_file(db, tmp_path):
    database, (states, demo, elapsed) = db
    arrays = database.to_arrays()
    assert all(k.startswith(PREFIX) for k in arrays)
    assert all(v.dtype.kind in "fiub" for v in arrays.values())
    write_npz(tmp_path / "m.npz", {**arrays, "other.thing": np.arange(3)})
    loaded = HierarchicalDatabase.from_arrays(read_npz(tmp_path / "m.npz"))
    arrays_equal_bytes(loaded.to_arrays(), arrays)
    np.testing.assert_array_equal(loaded.transition_probability, database.transition_probability)
    assert loaded.position_weight == database.position_weight
    check_invariants(loaded, states, demo, elapsed, SMALL)


def corrupt(arrays, key, fn):
    out = {k: v.copy() for k, v in arrays.items()}
    out[PREFIX + key] = fn(out[PREFIX + key])
    return out


def _set(index, value):
    def fn(a):
        a[index] = value
        return a

    return fn


CORRUPTIONS = {
    "missing": (lambda a: {k: v for k, v in a.items() if k != PREFIX + "node_mean"}, "missing"),
    "version": (lambda a: corrupt(a, "format_version", lambda v: np.array([99])), "version"),
    "start out of range": (lambda a: corrupt(a, "node_start", _set(-1, 10**9)), "range"),
    "negative start": (lambda a: corrupt(a, "node_start", _set(3, -5)), "range"),
    "parent out of range": (lambda a: corrupt(a, "node_parent", _set(5, 10**6)), "parent"),
    "child out of range": (lambda a: corrupt(a, "node_first_child", _set(0, 10**6)), "children"),
    "child count": (lambda a: corrupt(a, "node_child_count", _set(0, 3)), "child"),
    "transition column": (lambda a: corrupt(a, "transition_indices", _set(0, 10**6)), "column"),
    "transition pointer": (lambda a: corrupt(a, "transition_indptr", _set(1, -1)), "CSR"),
    "transition count": (lambda a: corrupt(a, "transition_counts", _set(0, 0)), "positive"),
    "mean shape": (lambda a: corrupt(a, "node_mean", lambda v: v[:, :6]), "shape"),
    "level offsets": (lambda a: corrupt(a, "level_offsets", _set(-1, 10**6)), "shape"),
    "not a partition": (lambda a: corrupt(a, "node_stop", _set(1, 1)), "partition|cover"),
    "not a permutation": (lambda a: corrupt(a, "sample_original", _set(0, 1)), "permutation"),
    "nan mean": (lambda a: corrupt(a, "node_mean", _set((2, 0), np.nan)), "non-finite"),
    "non-unit mean": (lambda a: corrupt(a, "node_mean", _set((2, 3), 3.0)), "unit"),
    "float indices": (lambda a: corrupt(a, "node_start", lambda v: v.astype(float)), "integers"),
    "demo index": (lambda a: corrupt(a, "sample_demo", _set(0, 10**6)), "demonstration"),
    "leaf flag": (lambda a: corrupt(a, "node_leaf", lambda v: ~v), "leaf"),
    "weights": (lambda a: corrupt(a, "metric", lambda v: -v), "weights"),
}


@pytest.mark.parametrize("name", sorted(CORRUPTIONS))
def test_from_arrays_rejects_corrupted_arrays(db, name):
    database, _ = db
    make, message = CORRUPTIONS[name]
    with pytest.raises(ModelFileError, match=message):
        HierarchicalDatabase.from_arrays(make(database.to_arrays()))


@pytest.mark.parametrize("name", ["sample_state", "node_mean", "node_radius", "metric", "sample_elapsed"])
def test_numbers_beyond_any_workspace_are_damage(name):
    # finite, but beyond what any position, radius, weight or time of a model can be
    states, demo, elapsed = random_samples(11, m=80)
    arrays = build_database(states, demo, elapsed, SMALL).to_arrays()
    key = next(k for k in arrays if k.endswith("." + name))
    arrays[key] = arrays[key].copy()
    arrays[key].reshape(-1)[-1] = 1e200
    with pytest.raises(ModelFileError, match="beyond 1e"):
        HierarchicalDatabase.from_arrays(arrays)


@pytest.mark.filterwarnings("error::RuntimeWarning")
@given(data=st.data())
def test_random_corruption_is_caught_or_harmless(data):
    """Any single changed number is a ModelFileError, or leaves a database that searches cleanly (no warning)."""
    from coarm.recognition import HierarchicalSearch, RecognitionSettings

    states, demo, elapsed = random_samples(11, m=80)
    arrays = build_database(states, demo, elapsed, SMALL).to_arrays()
    name = data.draw(st.sampled_from(sorted(arrays)))
    a = arrays[name].copy()
    if a.size == 0:
        return
    flat = a.reshape(-1)
    i = data.draw(st.integers(0, flat.size - 1))
    if a.dtype.kind == "b":
        flat[i] = not flat[i]
    elif a.dtype.kind in "iu":
        info = np.iinfo(a.dtype)
        nearby = st.integers(-3, 3).map(lambda d: int(np.clip(int(flat[i]) + d, info.min, info.max)))
        flat[i] = data.draw(nearby | st.integers(int(info.min), int(info.max)))
    else:
        flat[i] = data.draw(st.floats(allow_nan=True, allow_infinity=True) | st.floats(-1.0, 1.0))
    arrays[name] = a
    try:
        loaded = HierarchicalDatabase.from_arrays(arrays)
    except ModelFileError:
        return
    search = HierarchicalSearch(loaded, RecognitionSettings(backend="numpy", window=2), warm_up=False)
    search.search(loaded.sample_state[:2])


# -- scale and real data --------------------------------------------------------------------------


@pytest.mark.parametrize("make", [synthetic_demonstrations, peg_transfer], ids=["synthetic", "peg-transfer"])
def test_paper_scale_tree_resolves_the_phase(make):
    """Defaults on paper-scale demonstrations: leaves within ~1 % of a demonstration."""
    demos = make()
    database = database_from_demonstrations(demos)
    info = database.describe()
    assert 10_000 < info["samples"] < 12_500 and 8 <= info["levels"] <= 24
    durations = demos.durations
    last = database.level_nodes(-1)
    sizes = database.node_stop[last.start :] - database.node_start[last.start :]
    # median leaf: fewer samples than 1 % of the mean demonstration
    assert np.median(sizes) * demos.sample_period < 0.01 * durations.mean()


def load_jigsaws(pattern="*"):
    folder = shared_data("jigsaws", "Knot_Tying", "kinematics", "AllGestures")
    files = sorted(glob.glob(str(folder / f"Knot_Tying_{pattern}.txt.gz")))
    states, demo, elapsed = [], [], []
    for j, name in enumerate(files):
        raw = np.loadtxt(name, usecols=range(57, 69))
        q = make_sign_continuous(quaternion_from_matrix(raw[:, 3:12].reshape(-1, 3, 3)))
        states.append(np.concatenate([raw[:, :3], q], axis=1))
        demo.append(np.full(len(raw), j))
        elapsed.append(np.arange(len(raw)) / 30.0)
    return np.concatenate(states), np.concatenate(demo), np.concatenate(elapsed)


def test_jigsaws_knot_tying_tree():
    states, demo, elapsed = load_jigsaws("B00*")
    settings = DatabaseSettings()
    database = build_database(states, demo, elapsed, settings)
    assert database.n_demos == len(np.unique(demo)) and database.n_samples == len(states)
    check_transitions(database, demo)
    off = database.level_offsets
    starts = database.node_start
    for level in range(database.n_levels):
        s = starts[off[level] : off[level + 1]]
        assert s[0] == 0 and np.all(np.diff(s) > 0)
    last = database.level_nodes(-1)
    reasons = database.node_stop_reason[last.start :]
    assert set(np.unique(reasons)) <= {STOP_SPREAD, STOP_SIZE}
