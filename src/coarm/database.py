"""Hierarchical database (HDb) of leader motion (DESIGN §4.2; paper Section II-A).

The root node (level 1) holds all ``m`` leader samples of all demonstrations,
the paper's *sample motion matrix*. Every node splits by 2-means under the pose
distance into two children on the next level, until its spread (mean or max
distance of its samples to its mean) falls below a threshold or it holds too
few samples; such a *leaf* is copied down unchanged to every deeper level, so
every level partitions all ``m`` samples. Each level has a *transition graph*
counting consecutive samples of the same demonstration.

Storage is flat. One permutation sorts the samples so that **every node is a
contiguous range** ``[start, stop)`` of the sorted sample arrays. Nodes are
numbered level by level and, within a level, by ``start``: a level is a run of
consecutive node ids whose ranges tile ``[0, m)``, and the children of a node
are a contiguous run of ids on the next level. The transition graphs of all
levels form one block-diagonal CSR matrix over global node ids (an edge never
leaves its level).

The build is vectorized per *level*: all nodes that split on a level run their
2-means together over the concatenation of their ranges (segment sums with
``np.bincount`` / ``np.add.reduceat``, a stable partition of each range by
cluster label), so the cost is a few passes over ``m`` samples per level, not a
Python call per node.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ._settings import SettingsBase, setting
from .errors import InputError, ModelFileError
from .geometry import DEFAULT_ORIENTATION_WEIGHT, DEFAULT_POSITION_WEIGHT, MAX_POSITION, POSE_SIZE

#: Version of the array layout written by :meth:`HierarchicalDatabase.to_arrays`.
FORMAT_VERSION = 1
#: Prefix of every array key in a model file.
PREFIX = "db."

#: Why a node does not split (``node_stop_reason``): 0 it splits into two children.
STOP_SPLIT = 0
#: Its spread is below the threshold.
STOP_SPREAD = 1
#: It holds fewer samples than ``min_node_size``.
STOP_SIZE = 2
#: 2-means left one side empty (all samples at distance zero from each other).
STOP_DEGENERATE = 3
#: It is on level ``max_levels``.
STOP_DEPTH = 4
STOP_REASONS = ("split", "spread", "size", "degenerate", "depth")

_NORM_TOLERANCE = 1e-6


@dataclass(frozen=True)
class DatabaseSettings(SettingsBase):
    """How the hierarchical database is built.

    The defaults are physical. The pose distance weighs 1 rad of tool rotation
    like 3 cm of translation (:data:`coarm.geometry.DEFAULT_ORIENTATION_WEIGHT`).
    A node stops splitting once its samples lie on average within 1.5 mm of its
    mean. That is just above the spread of a *static* pose under the sensor
    noise coarm is designed for (0.5 mm and 0.5 deg per axis: mean distance
    about 0.8 mm + 0.03 m/rad * 0.8 deg = 1.2 mm), so a dwell stays one leaf
    instead of being split into noise; at the 1-5 cm/s of surgical tool motion a
    1.5 mm node spans a few tenths of a second or less, about 1 % of a 20-60 s
    demonstration (measured: a median leaf run of 0.2 % of a demonstration on
    the built-in peg transfer, 0.1 % on JIGSAWS knot tying). Dwells collapse
    into one node whatever the threshold; the follower's dwell handling deals
    with that (DESIGN §4.5). ``min_node_size`` 4 keeps leaves from being single
    noisy samples.

    The recognition window, the transition graph and ``min_node_size`` count
    samples, so they mean what they say at one sample rate: demonstrations
    recorded faster than ``max_sample_rate`` (125 Hz, the paper's; a window of
    3 samples spans 24 ms; at least 10 Hz, the slowest that times a human
    motion) are resampled to it before fitting, or to the slowest recording's
    rate where that is lower (the database compares at one period). At 1 kHz a
    window spanned 3 ms, consecutive samples nearly always shared a node, and
    the built-in executions' follower ended 70-76 mm p95 off (wander, hard,
    intent-change) where 125 Hz recordings of the same motion give 1-14 mm.
    """

    position_weight: float = setting(
        DEFAULT_POSITION_WEIGHT, "weight of position in the pose distance", unit="1/m", low=0.0
    )
    orientation_weight: float = setting(
        DEFAULT_ORIENTATION_WEIGHT, "weight of orientation in the pose distance", unit="m/rad", low=0.0
    )
    spread_threshold: float = setting(1.5e-3, "a node whose spread is below this is a leaf", unit="m", low=0.0)
    spread: str = setting(
        "mean", "spread of a node: mean or max distance of its samples to its mean", choices=("mean", "max")
    )
    min_node_size: int = setting(4, "a node with fewer samples than this is a leaf", unit="samples", low=1)
    max_levels: int = setting(64, "deepest level; every node there is a leaf", unit="levels", low=1, high=1000)
    init: str = setting(
        "farthest",
        "2-means start: farthest pair (deterministic) or k-means++ (seeded)",
        choices=("farthest", "kmeans++"),
    )
    seed: int = setting(0, "seed of the k-means++ start", low=0, high=2**63 - 1)
    lloyd_iterations: int = setting(25, "most Lloyd iterations per split", low=1, high=10000)
    max_sample_rate: float = setting(
        125.0, "demonstrations recorded faster are resampled to this rate (or the slowest one's) before fitting",
        unit="Hz", low=10.0, high=1.0 / 1e-4,
    )  # fmt: skip

    def _check(self):
        if self.position_weight + self.orientation_weight <= 0.0:
            from .errors import SettingsError

            raise SettingsError("position_weight and orientation_weight cannot both be zero")


# -- vectorized segment helpers -------------------------------------------------------------------


def _distance(x, y, n_arms, wp, wq):
    """Pose distance between rows of ``x`` and ``y`` (both ``(n, 7 L)``), summed over arms."""
    out = np.zeros(len(x))
    for arm in range(n_arms):
        o = POSE_SIZE * arm
        dp = x[:, o : o + 3] - y[:, o : o + 3]
        dot = np.abs(np.einsum("ij,ij->i", x[:, o + 3 : o + 7], y[:, o + 3 : o + 7]))
        out += wp * np.sqrt(np.einsum("ij,ij->i", dp, dp)) + (2.0 * wq) * np.arccos(np.minimum(dot, 1.0))
    return out


def _align(x, ref, n_arms):
    """``x`` with each arm's quaternion flipped into the hemisphere of ``ref`` (rows paired)."""
    x = x.reshape(len(x), n_arms, POSE_SIZE)
    ref = ref.reshape(len(ref), n_arms, POSE_SIZE)
    sign = np.where(np.sum(x[:, :, 3:] * ref[:, :, 3:], axis=2) < 0.0, -1.0, 1.0)
    out = x.copy()
    out[:, :, 3:] *= sign[:, :, None]
    return out.reshape(len(x), -1)


def _finish_means(sums, counts, fallback, n_arms):
    """Mean states from sums of aligned states: positions divided, quaternions normalized.

    Where a quaternion sum vanishes (antipodal samples cancel) or a count is zero,
    the fallback row is used.
    """
    k = len(sums)
    mean = (sums / np.maximum(counts, 1)[:, None]).reshape(k, n_arms, POSE_SIZE)
    fallback = fallback.reshape(k, n_arms, POSE_SIZE)
    norm = np.linalg.norm(mean[:, :, 3:], axis=2, keepdims=True)
    good = (norm > 1e-12) & (counts > 0)[:, None, None]
    mean[:, :, 3:] = np.where(good, mean[:, :, 3:] / np.where(good, norm, 1.0), fallback[:, :, 3:])
    empty = counts == 0
    mean[empty] = fallback[empty]
    return mean.reshape(k, -1)


def _canonical_sign(means, n_arms):
    """Quaternions of node means with ``w >= 0``: one stored sign whatever the inputs' signs."""
    m = means.reshape(len(means), n_arms, POSE_SIZE)
    m[:, :, 3:] *= np.where(m[:, :, 3:4] < 0.0, -1.0, 1.0)
    return means


def _segment_stats(x, offsets, lengths, n_arms, wp, wq):
    """Mean, mean distance and max distance of contiguous segments of pose states.

    Parameters
    ----------
    x : ndarray, shape (n, 7 L)
        States; segment ``k`` is ``x[offsets[k]:offsets[k] + lengths[k]]``, all non-empty.
    offsets, lengths : ndarray of int, shape (k,)

    Returns
    -------
    mean : ndarray, shape (k, 7 L)
        Sign-aligned pose means (quaternions with ``w >= 0``).
    spread_mean, spread_max : ndarray, shape (k,)
        Mean and max distance of a segment's samples to its mean.
    """
    # Two passes: align to the segment's first sample (pose_mean semantics), then to
    # the mean so found, which is robust when a segment spans a wide rotation.
    ref = x[offsets]
    for _ in range(2):
        aligned = _align(x, np.repeat(ref, lengths, axis=0), n_arms)
        sums = np.add.reduceat(aligned, offsets, axis=0)
        ref = _finish_means(sums, lengths, ref, n_arms)
    mean = _canonical_sign(ref, n_arms)
    d = _distance(x, np.repeat(mean, lengths, axis=0), n_arms, wp, wq)
    spread_mean = np.add.reduceat(d, offsets) / lengths
    spread_max = np.maximum.reduceat(d, offsets)
    return mean, spread_mean, spread_max


def _gather_ranges(starts, stops):
    """Concatenated positions of ranges, segment id of each, and local segment offsets."""
    lengths = stops - starts
    offsets = np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(np.int64)
    seg = np.repeat(np.arange(len(starts)), lengths)
    idx = np.arange(int(lengths.sum()), dtype=np.int64) + np.repeat(starts - offsets, lengths)
    return idx, seg, offsets, lengths


def _segment_argmax(values, offsets, seg):
    """Index (into ``values``) of the first maximum of each contiguous segment."""
    top = np.maximum.reduceat(values, offsets)
    where = np.where(values == top[seg], np.arange(len(values)), len(values))
    return np.minimum.reduceat(where, offsets)


def _two_means(x, seg, offsets, lengths, n_arms, settings, rng):
    """2-means of every segment at once.

    Parameters
    ----------
    x : ndarray, shape (n, 7 L)
        States of all splitting nodes, node after node.
    seg, offsets, lengths
        Segment of each row; start and length of each segment.
    rng : numpy.random.Generator
        Used by the k-means++ start only.

    Returns
    -------
    label : ndarray of bool, shape (n,)
        Cluster of each row (``False`` = first child).
    ok : ndarray of bool, shape (k,)
        Whether both clusters of a segment are non-empty.
    """
    k = len(offsets)
    wp, wq = settings.position_weight, settings.orientation_weight
    if settings.init == "farthest":
        # farthest pair, approximately: the sample farthest from the mean, then the one farthest from it
        mean, _, _ = _segment_stats(x, offsets, lengths, n_arms, wp, wq)
        c0 = _segment_argmax(_distance(x, mean[seg], n_arms, wp, wq), offsets, seg)
    else:
        u = rng.random((k, 2))
        c0 = offsets + np.minimum((u[:, 0] * lengths).astype(np.int64), lengths - 1)
    d0 = _distance(x, x[c0][seg], n_arms, wp, wq)
    if settings.init == "farthest":
        c1 = _segment_argmax(d0, offsets, seg)
    else:
        cw = np.cumsum(d0 * d0)
        base = np.where(offsets > 0, cw[np.maximum(offsets - 1, 0)], 0.0)
        total = cw[offsets + lengths - 1] - base
        c1 = np.searchsorted(cw, base + u[:, 1] * total, side="right")
        c1 = np.clip(c1, offsets, offsets + lengths - 1)
    centers = np.stack([x[c0], x[c1]], axis=1).reshape(2 * k, -1)
    # Lloyd iterations, each segment until its assignment stops changing: converged
    # segments drop out, so a level costs what its slowest nodes need, not
    # every node times the slowest node's iteration count
    label = np.zeros(len(x), bool)
    rows = np.arange(len(x))
    for iteration in range(settings.lloyd_iterations):
        xs, ss = x[rows], seg[rows]
        new = _distance(xs, centers[2 * ss + 1], n_arms, wp, wq) < _distance(xs, centers[2 * ss], n_arms, wp, wq)
        if iteration:
            changed = np.bincount(ss, weights=new != label[rows], minlength=k) > 0
            keep = changed[ss]
            rows, xs, ss, new = rows[keep], xs[keep], ss[keep], new[keep]
        label[rows] = new
        if not len(rows):
            break
        key = 2 * ss + new
        aligned = _align(xs, centers[key], n_arms)
        counts = np.bincount(key, minlength=2 * k)
        sums = np.stack([np.bincount(key, aligned[:, c], minlength=2 * k) for c in range(x.shape[1])], axis=1)
        centers = _finish_means(sums, counts, centers, n_arms)
    n_second = np.bincount(seg, weights=label.astype(float), minlength=k)
    ok = (n_second > 0) & (n_second < lengths)
    return label, ok


# -- the database ---------------------------------------------------------------------------------


class HierarchicalDatabase:
    """The hierarchical database: a binary tree of leader samples with per-level transition graphs.

    Build one with :func:`build_database` or :func:`database_from_demonstrations`;
    load one with :meth:`from_arrays`. All arrays are read-only views of the
    stored data; ``N`` is the number of nodes over all levels, ``m`` the number
    of samples, ``S = 7 L`` the size of a leader state (``L`` leader arms).

    Attributes
    ----------
    sample_state : ndarray, shape (m, S)
        Leader states, sorted so that every node is a contiguous range.
    sample_demo : ndarray of int64, shape (m,)
        Demonstration index of each sorted sample.
    sample_elapsed : ndarray, shape (m,)
        Seconds since the start of its demonstration.
    sample_original : ndarray of int64, shape (m,)
        Index of each sorted sample in the input (the sorting permutation).
    level_offsets : ndarray of int64, shape (n_levels + 1,)
        Nodes of level ``l`` (1-based) are ids ``level_offsets[l-1]:level_offsets[l]``.
    node_start, node_stop : ndarray of int64, shape (N,)
        Sample range ``[start, stop)`` of each node.
    node_parent : ndarray of int64, shape (N,)
        Parent id (-1 for the root).
    node_first_child, node_child_count : ndarray of int64, shape (N,)
        Children are ids ``first_child : first_child + child_count`` on the next
        level: 2 for a node that splits, 1 for a leaf (its copy), 0 on the last
        level (``first_child = -1``).
    node_mean : ndarray, shape (N, S)
        Mean state (positions averaged, quaternions sign-aligned, averaged,
        normalized, stored with ``w >= 0``).
    node_spread : ndarray, shape (N,)
        Mean distance of the node's samples to its mean, metres-equivalent.
    node_radius : ndarray, shape (N,)
        Max distance of the node's samples to its mean, metres-equivalent.
    node_leaf : ndarray of bool, shape (N,)
        Whether the node stops splitting (every node of the last level does).
    node_stop_reason : ndarray of int8, shape (N,)
        Index into :data:`STOP_REASONS`.
    node_level : ndarray of int64, shape (N,)
        1-based level of each node.
    transition_indptr, transition_indices : ndarray of int64
        CSR structure of the transition graphs of all levels over global ids.
    transition_counts : ndarray of int64, shape (nnz,)
        Number of consecutive same-demonstration sample pairs ``(i, i + 1)`` with
        sample ``i`` in the row node and ``i + 1`` in the column node.
    transition_probability : ndarray, shape (nnz,)
        Counts divided by their row sum. A node whose samples are all last
        samples of their demonstrations has no outgoing pair: its row is empty.
    position_weight, orientation_weight : float
        Weights of the pose distance the tree was built with (recognition uses the same).
    """

    def __init__(self, arrays):
        # private: callers use build_database or from_arrays, which validate
        for key, value in arrays.items():
            value = np.asarray(value)
            value.flags.writeable = False
            setattr(self, key, value)
        self.position_weight = float(self.metric[0])
        self.orientation_weight = float(self.metric[1])
        self.node_level = np.repeat(np.arange(1, len(self.level_offsets), dtype=np.int64), np.diff(self.level_offsets))
        self.node_level.flags.writeable = False
        rows = np.repeat(np.arange(self.n_nodes, dtype=np.int64), np.diff(self.transition_indptr))
        row_sum = np.bincount(rows, weights=self.transition_counts, minlength=self.n_nodes)
        prob = self.transition_counts / np.where(row_sum > 0, row_sum, 1.0)[rows]
        prob.flags.writeable = False
        self.transition_probability = prob

    # -- sizes ------------------------------------------------------------------------------------
    @property
    def n_samples(self):
        """Number of samples ``m``."""
        return len(self.sample_state)

    @property
    def n_arms(self):
        """Number of leader arms ``L``."""
        return self.sample_state.shape[1] // POSE_SIZE

    @property
    def n_nodes(self):
        """Number of nodes over all levels ``N``."""
        return len(self.node_start)

    @property
    def n_levels(self):
        """Number of levels (the root is level 1)."""
        return len(self.level_offsets) - 1

    @property
    def n_demos(self):
        """Number of demonstrations."""
        return int(self.sample_demo.max()) + 1

    @property
    def demo_durations(self):
        """ndarray, shape (n_demos,): duration of each demonstration (its last elapsed time), seconds."""
        out = np.zeros(self.n_demos)
        np.maximum.at(out, self.sample_demo, self.sample_elapsed)
        return out

    def level_nodes(self, level):
        """Global ids of the nodes of a level.

        Parameters
        ----------
        level : int
            1-based; ``-1`` is the last level.

        Returns
        -------
        range
        """
        level = self._level(level)
        return range(int(self.level_offsets[level - 1]), int(self.level_offsets[level]))

    def _level(self, level):
        level = int(level)
        if level < 0:
            level += self.n_levels + 1
        if not 1 <= level <= self.n_levels:
            raise IndexError(f"level {level} out of range 1..{self.n_levels}")
        return level

    def node_samples(self, node):
        """Slice of the sorted sample arrays that node ``node`` holds."""
        return slice(int(self.node_start[node]), int(self.node_stop[node]))

    def sample_nodes(self, level):
        """Node (global id) of every sorted sample on a level.

        Returns
        -------
        ndarray of int64, shape (m,)
        """
        ids = self.level_nodes(level)
        sl = slice(ids.start, ids.stop)
        return np.repeat(np.arange(ids.start, ids.stop, dtype=np.int64), self.node_stop[sl] - self.node_start[sl])

    def transitions(self, counts=False):
        """The transition graphs of all levels as one block-diagonal CSR matrix over global ids.

        Parameters
        ----------
        counts : bool
            Pair counts instead of row-normalized probabilities.

        Returns
        -------
        scipy.sparse.csr_matrix, shape (N, N)
        """
        data = self.transition_counts if counts else self.transition_probability
        import scipy.sparse

        return scipy.sparse.csr_matrix(
            (data.copy(), self.transition_indices.copy(), self.transition_indptr.copy()),
            shape=(self.n_nodes, self.n_nodes),
        )

    def transition_graph(self, level, counts=False):
        """The transition graph of one level over its local node indices.

        Parameters
        ----------
        level : int
            1-based; ``-1`` is the last level.
        counts : bool
            Pair counts instead of row-normalized probabilities.

        Returns
        -------
        scipy.sparse.csr_matrix, shape (n, n)
            ``n`` nodes on the level, local index = global id - first id of the level.
        """
        ids = self.level_nodes(level)
        lo, hi = self.transition_indptr[ids.start], self.transition_indptr[ids.stop]
        data = (self.transition_counts if counts else self.transition_probability)[lo:hi]
        import scipy.sparse

        return scipy.sparse.csr_matrix(
            (
                data.copy(),
                self.transition_indices[lo:hi] - ids.start,
                self.transition_indptr[ids.start : ids.stop + 1] - lo,
            ),
            shape=(len(ids), len(ids)),
        )

    # -- summary ----------------------------------------------------------------------------------
    def describe(self):
        """Shape of the tree, for ``coarm inspect``.

        Returns
        -------
        dict
            ``samples, demos, arms, levels, nodes, last_level_nodes, leaf_samples``
            (median, min, max samples per last-level node) and ``per_level``: a
            list of ``{level, nodes, leaves, new_leaves, mean_spread, max_spread}``
            (spreads in metres-equivalent; ``new_leaves`` = nodes that stop
            splitting on that level and were not leaves above).
        """
        per_level = []
        for level in range(1, self.n_levels + 1):
            ids = self.level_nodes(level)
            sl = slice(ids.start, ids.stop)
            leaf = self.node_leaf[sl]
            copied = self.node_child_count[self.node_parent[sl]] == 1 if level > 1 else np.zeros(1, bool)
            per_level.append(
                {
                    "level": level,
                    "nodes": len(ids),
                    "leaves": int(leaf.sum()),
                    "new_leaves": int((leaf & ~copied).sum()),
                    "mean_spread": float(self.node_spread[sl].mean()),
                    "max_spread": float(self.node_spread[sl].max()),
                }
            )
        last = self.level_nodes(-1)
        sizes = self.node_stop[last.start : last.stop] - self.node_start[last.start : last.stop]
        return {
            "samples": self.n_samples,
            "demos": self.n_demos,
            "arms": self.n_arms,
            "levels": self.n_levels,
            "nodes": self.n_nodes,
            "last_level_nodes": len(last),
            "leaf_samples": {"median": float(np.median(sizes)), "min": int(sizes.min()), "max": int(sizes.max())},
            "per_level": per_level,
        }

    def summary(self):
        """:meth:`describe` as a text table (spreads in mm at unit position weight)."""
        info = self.describe()
        lines = [
            f"hierarchical database: {info['samples']} samples, {info['demos']} demos, "
            f"{info['arms']} leader arm(s), {info['levels']} levels, {info['nodes']} nodes, "
            f"{info['last_level_nodes']} on the last level "
            f"(median {info['leaf_samples']['median']:g} samples per node)",
            f"{'level':>5} {'nodes':>7} {'leaves':>7} {'new':>6} {'mean spread':>12} {'max spread':>11}",
        ]
        for row in info["per_level"]:
            lines.append(
                f"{row['level']:>5} {row['nodes']:>7} {row['leaves']:>7} {row['new_leaves']:>6} "
                f"{1e3 * row['mean_spread']:>9.3f} mm {1e3 * row['max_spread']:>8.3f} mm"
            )
        return "\n".join(lines)

    def __repr__(self):
        return (
            f"HierarchicalDatabase({self.n_samples} samples, {self.n_demos} demos, "
            f"{self.n_levels} levels, {len(self.level_nodes(-1))} last-level nodes)"
        )

    # -- persistence ------------------------------------------------------------------------------
    def to_arrays(self):
        """Plain numeric arrays for a model file, keys prefixed ``"db."``.

        Returns
        -------
        dict of str to ndarray
            The same database and settings give byte-identical arrays.
        """
        # shape (1,), not a 0-d array: io.write_npz stores 0-d arrays as shape (1,)
        out = {PREFIX + "format_version": np.array([FORMAT_VERSION], dtype=np.int64)}
        for key in _STORED:
            out[PREFIX + key] = np.ascontiguousarray(getattr(self, key))
        return out

    @classmethod
    def from_arrays(cls, arrays):
        """Rebuild a database from :meth:`to_arrays` output, validating everything.

        Parameters
        ----------
        arrays : mapping of str to ndarray
            As read from a model file (other keys are ignored).

        Returns
        -------
        HierarchicalDatabase

        Raises
        ------
        ModelFileError
            Naming the first array that is missing, mis-shaped, out of range or
            inconsistent: a crafted file cannot make later searches index out of bounds.
        """
        with np.errstate(all="ignore"):  # a damaged file is an error below, never a warning line
            return cls(_validate_arrays(arrays))


#: Arrays stored in a model file, with their kind: "f" float64, "i" int64, "b" bool.
_STORED = {
    "metric": "f",
    "sample_state": "f",
    "sample_demo": "i",
    "sample_elapsed": "f",
    "sample_original": "i",
    "level_offsets": "i",
    "node_start": "i",
    "node_stop": "i",
    "node_parent": "i",
    "node_first_child": "i",
    "node_child_count": "i",
    "node_mean": "f",
    "node_spread": "f",
    "node_radius": "f",
    "node_leaf": "b",
    "node_stop_reason": "i8",
    "transition_indptr": "i",
    "transition_indices": "i",
    "transition_counts": "i",
}


# -- building -------------------------------------------------------------------------------------


def _check_inputs(states, demo_index, elapsed):
    states = np.asarray(states, dtype=float)
    if states.ndim != 2 or states.shape[1] == 0 or states.shape[1] % POSE_SIZE:
        raise InputError(f"leader states must have shape (m, 7 * n_arms), got {states.shape}")
    m = len(states)
    if m < 1:
        raise InputError("no leader samples to build a database from")
    if not np.isfinite(states).all():
        raise InputError(f"leader state row {int(np.argwhere(~np.isfinite(states))[0, 0])} is not finite")
    q = states.reshape(m, -1, POSE_SIZE)[:, :, 3:]
    norm = np.linalg.norm(q, axis=2)
    if np.any(np.abs(norm - 1.0) > 1e-3):
        row = int(np.argwhere(np.abs(norm - 1.0) > 1e-3)[0, 0])
        raise InputError(f"leader state row {row} has a quaternion of norm {norm.ravel()[row]:.6g}, not unit")
    demo_index = np.asarray(demo_index)
    if demo_index.shape != (m,) or demo_index.dtype.kind not in "iu":
        raise InputError(f"demo_index must be {m} integers, got {demo_index.dtype} of shape {demo_index.shape}")
    demo_index = demo_index.astype(np.int64)
    elapsed = np.asarray(elapsed, dtype=float)
    if elapsed.shape != (m,) or not np.isfinite(elapsed).all():
        raise InputError(f"elapsed must be {m} finite numbers, got shape {elapsed.shape}")
    if demo_index.min() < 0:
        raise InputError("demo_index must be non-negative")
    # a demonstration's samples must be one contiguous, time-ordered run: the
    # transition graph counts consecutive input rows of the same demonstration
    change = np.flatnonzero(np.diff(demo_index) != 0) + 1
    runs = demo_index[np.concatenate([[0], change])]
    if len(np.unique(runs)) != len(runs):
        raise InputError("samples of each demonstration must be contiguous")
    present = np.zeros(int(demo_index.max()) + 1, bool)
    present[runs] = True
    if not present.all():
        raise InputError(f"demonstration {int(np.flatnonzero(~present)[0])} has no samples")
    same = demo_index[1:] == demo_index[:-1]
    if np.any(same & (np.diff(elapsed) <= 0.0)):
        raise InputError("elapsed time must increase strictly within each demonstration")
    return np.ascontiguousarray(states), demo_index, elapsed


def build_database(states, demo_index, elapsed, settings=None):
    """Build the hierarchical database of leader motion.

    Parameters
    ----------
    states : array-like, shape (m, 7 L)
        Leader states of all demonstrations, each demonstration's samples
        contiguous and in time order (the sample motion matrix).
    demo_index : array-like of int, shape (m,)
        Demonstration of each sample, ``0 .. n_demos - 1``.
    elapsed : array-like, shape (m,)
        Seconds since the start of the sample's demonstration.
    settings : DatabaseSettings, optional

    Returns
    -------
    HierarchicalDatabase

    Raises
    ------
    InputError
        Mis-shaped or non-finite inputs, non-unit quaternions, a demonstration
        whose samples are not contiguous and time-ordered.
    """
    settings = DatabaseSettings() if settings is None else settings
    states, demo_index, elapsed = _check_inputs(states, demo_index, elapsed)
    m, size = states.shape
    n_arms = size // POSE_SIZE
    wp, wq = settings.position_weight, settings.orientation_weight
    rng = np.random.default_rng(settings.seed)
    order = np.arange(m, dtype=np.int64)

    start, stop = np.array([0], np.int64), np.array([m], np.int64)
    mean, spread, radius = _segment_stats(states, np.array([0]), np.array([m]), n_arms, wp, wq)
    inherited = np.zeros(1, np.int8)  # a copied-down leaf keeps its reason and is never split again
    levels = []
    level = 1
    while True:
        size_ = stop - start
        measure = spread if settings.spread == "mean" else radius
        reason = inherited.copy()
        fresh = reason == STOP_SPLIT
        reason[fresh & (measure < settings.spread_threshold)] = STOP_SPREAD
        reason[(reason == STOP_SPLIT) & (size_ < settings.min_node_size)] = STOP_SIZE
        if level == settings.max_levels:
            reason[reason == STOP_SPLIT] = STOP_DEPTH
        cand = np.flatnonzero(reason == STOP_SPLIT)
        n_first = np.zeros(len(start), np.int64)
        if len(cand):
            idx, seg, offsets, lengths = _gather_ranges(start[cand], stop[cand])
            x = states[order[idx]]
            label, ok = _two_means(x, seg, offsets, lengths, n_arms, settings, rng)
            reason[cand[~ok]] = STOP_DEGENERATE
            # stable partition of every range: first cluster, then second, input order kept within each
            perm = np.argsort(2 * seg + label, kind="stable")
            order[idx] = order[idx[perm]]
            n_first[cand] = lengths - np.bincount(seg, weights=label.astype(float), minlength=len(cand)).astype(
                np.int64
            )
        split = reason == STOP_SPLIT
        levels.append(
            {"start": start, "stop": stop, "mean": mean, "spread": spread, "radius": radius, "reason": reason}
        )
        if not split.any():
            break
        # next level: two children per splitting node, one copy per leaf, in the order of their parents
        n_children = np.where(split, 2, 1)
        first = np.cumsum(n_children) - n_children
        levels[-1]["first_local"] = first
        levels[-1]["n_children"] = n_children
        k = int(n_children.sum())
        new_start = np.empty(k, np.int64)
        new_stop = np.empty(k, np.int64)
        new_start[first] = start
        new_stop[first] = np.where(split, start + n_first, stop)
        new_start[first[split] + 1] = start[split] + n_first[split]
        new_stop[first[split] + 1] = stop[split]
        new_mean = np.repeat(mean, n_children, axis=0)
        new_spread = np.repeat(spread, n_children)
        new_radius = np.repeat(radius, n_children)
        inherited = np.zeros(k, np.int8)
        inherited[first[~split]] = reason[~split]
        fresh = np.ones(k, bool)
        fresh[first[~split]] = False
        fresh_ids = np.flatnonzero(fresh)
        idx, _, offsets, lengths = _gather_ranges(new_start[fresh_ids], new_stop[fresh_ids])
        fm, fs, fr = _segment_stats(states[order[idx]], offsets, lengths, n_arms, wp, wq)
        new_mean[fresh_ids], new_spread[fresh_ids], new_radius[fresh_ids] = fm, fs, fr
        start, stop, mean, spread, radius = new_start, new_stop, new_mean, new_spread, new_radius
        level += 1

    return HierarchicalDatabase(_assemble(levels, states, demo_index, elapsed, order, settings))


def _assemble(levels, states, demo_index, elapsed, order, settings):
    """Flat arrays from the per-level build records."""
    sizes = np.array([len(lv["start"]) for lv in levels], np.int64)
    offsets = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
    n = int(offsets[-1])
    parent = np.full(n, -1, np.int64)
    first_child = np.full(n, -1, np.int64)
    child_count = np.zeros(n, np.int64)
    for i, lv in enumerate(levels[:-1]):
        ids = np.arange(offsets[i], offsets[i + 1])
        first_child[ids] = offsets[i + 1] + lv["first_local"]
        child_count[ids] = lv["n_children"]
        parent[offsets[i + 1] : offsets[i + 2]] = np.repeat(ids, lv["n_children"])
    reason = np.concatenate([lv["reason"] for lv in levels]).astype(np.int8)
    # the last level's nodes are leaves whatever stopped them; mark copies with their original reason
    arrays = {
        "metric": np.array([settings.position_weight, settings.orientation_weight], float),
        "sample_state": states[order],
        "sample_demo": demo_index[order],
        "sample_elapsed": elapsed[order],
        "sample_original": order.copy(),
        "level_offsets": offsets,
        "node_start": np.concatenate([lv["start"] for lv in levels]),
        "node_stop": np.concatenate([lv["stop"] for lv in levels]),
        "node_parent": parent,
        "node_first_child": first_child,
        "node_child_count": child_count,
        "node_mean": np.concatenate([lv["mean"] for lv in levels]),
        "node_spread": np.concatenate([lv["spread"] for lv in levels]),
        "node_radius": np.concatenate([lv["radius"] for lv in levels]),
        "node_leaf": reason != STOP_SPLIT,
        "node_stop_reason": reason,
    }
    indptr, indices, counts = _transition_counts(arrays, demo_index)
    arrays["transition_indptr"] = indptr
    arrays["transition_indices"] = indices
    arrays["transition_counts"] = counts
    return arrays


def _transition_counts(arrays, demo_index):
    """Global CSR of consecutive same-demonstration sample pairs, counted per level."""
    order = arrays["sample_original"]
    m = len(order)
    n = len(arrays["node_start"])
    inverse = np.empty(m, np.int64)
    inverse[order] = np.arange(m)
    same = np.flatnonzero(demo_index[1:] == demo_index[:-1])
    src_pos, dst_pos = inverse[same], inverse[same + 1]
    offsets = arrays["level_offsets"]
    keys = []
    for i in range(len(offsets) - 1):
        lo, hi = offsets[i], offsets[i + 1]
        node_of = np.repeat(np.arange(lo, hi, dtype=np.int64), arrays["node_stop"][lo:hi] - arrays["node_start"][lo:hi])
        keys.append(np.unique(node_of[src_pos] * n + node_of[dst_pos], return_counts=True))
    key = np.concatenate([k for k, _ in keys])
    counts = np.concatenate([c for _, c in keys]).astype(np.int64)
    rows, cols = key // n, key % n
    indptr = np.concatenate([[0], np.cumsum(np.bincount(rows, minlength=n))]).astype(np.int64)
    return indptr, cols.astype(np.int64), counts


def database_from_demonstrations(demonstrations, settings=None):
    """Build the hierarchical database from the leader arms of a demonstration set.

    Parameters
    ----------
    demonstrations : DemonstrationSet
    settings : DatabaseSettings, optional

    Returns
    -------
    HierarchicalDatabase
    """
    states, demo_index, elapsed = demonstrations.leader_samples()
    return build_database(states, demo_index, elapsed, settings)


# -- validation of stored arrays ------------------------------------------------------------------


def _fail(message):
    raise ModelFileError(f"model database: {message}")


def _validate_arrays(arrays):
    """Check arrays from a model file; return them converted to their working dtypes."""
    if PREFIX + "format_version" not in arrays:
        _fail(f"array {PREFIX}format_version is missing: the file holds no hierarchical database")
    version = np.asarray(arrays[PREFIX + "format_version"])
    if version.size != 1 or version.dtype.kind not in "iu" or int(version.reshape(-1)[0]) != FORMAT_VERSION:
        _fail(f"format version {version.tolist()!r} is not {FORMAT_VERSION}, the one this coarm reads")
    a = {}
    for key, kind in _STORED.items():
        full = PREFIX + key
        if full not in arrays:
            _fail(f"array {full} is missing")
        v = np.asarray(arrays[full])
        if kind == "f":
            if v.dtype.kind != "f":
                _fail(f"array {full} must hold floating-point numbers, has dtype {v.dtype}")
            v = v.astype(np.float64)
            if not np.isfinite(v).all():
                _fail(f"array {full} holds a non-finite number")
            if v.size and np.abs(v).max() > MAX_POSITION:
                # positions (m), radii (m), weights and times (s) of a model are all far below this: damage
                _fail(f"array {full} holds a number beyond {MAX_POSITION:.0e}")
        elif kind == "b":
            if v.dtype.kind != "b":
                _fail(f"array {full} must hold booleans, has dtype {v.dtype}")
        else:
            if v.dtype.kind not in "iu":
                _fail(f"array {full} must hold integers, has dtype {v.dtype}")
            if v.dtype.kind == "u" and v.size and v.max() > np.iinfo(np.int64).max:
                _fail(f"array {full} holds an integer too large")
            v = v.astype(np.int8 if kind == "i8" else np.int64)
        a[key] = np.ascontiguousarray(v)

    def shape(key, expected):
        if a[key].shape != expected:
            _fail(f"array {PREFIX}{key} has shape {a[key].shape}, expected {expected}")

    state = a["sample_state"]
    if state.ndim != 2 or state.shape[0] < 1 or state.shape[1] < POSE_SIZE or state.shape[1] % POSE_SIZE:
        _fail(f"array {PREFIX}sample_state has shape {state.shape}, expected (m, 7 * n_arms) with m >= 1")
    m, size = state.shape
    n_arms = size // POSE_SIZE
    shape("metric", (2,))
    if np.any(a["metric"] < 0.0) or a["metric"].sum() <= 0.0:
        _fail("distance weights must be non-negative and not both zero")
    for key in ("sample_demo", "sample_elapsed", "sample_original"):
        shape(key, (m,))
    if not np.array_equal(np.sort(a["sample_original"]), np.arange(m)):
        _fail(f"array {PREFIX}sample_original is not a permutation of 0..{m - 1}")
    demo = a["sample_demo"]
    if demo.min() < 0 or demo.max() >= m:
        _fail(
            f"array {PREFIX}sample_demo holds demonstration index {int(demo.min() if demo.min() < 0 else demo.max())}"
            f", outside 0..{m - 1} (there cannot be more demonstrations than samples)"
        )
    if not np.all(np.bincount(demo) > 0):
        _fail("some demonstration index between 0 and the largest has no samples")
    if np.any(a["sample_elapsed"] < 0.0):
        _fail(f"array {PREFIX}sample_elapsed holds a negative time")
    _check_unit(state, n_arms, "sample_state")

    off = a["level_offsets"]
    if off.ndim != 1 or len(off) < 2 or off[0] != 0 or np.any(np.diff(off) <= 0):
        _fail(f"array {PREFIX}level_offsets must start at 0 and increase strictly")
    n = int(off[-1])
    if off[1] != 1:
        _fail("level 1 must hold exactly one node, the root")
    for key in ("node_start", "node_stop", "node_parent", "node_first_child", "node_child_count"):
        shape(key, (n,))
    for key in ("node_spread", "node_radius", "node_leaf", "node_stop_reason"):
        shape(key, (n,))
    shape("node_mean", (n, size))
    _check_unit(a["node_mean"], n_arms, "node_mean")
    if np.any(a["node_spread"] < 0.0) or np.any(a["node_radius"] < a["node_spread"] * (1 - 1e-9) - 1e-12):
        _fail("node spreads must be non-negative and no larger than the node radii")
    reason = a["node_stop_reason"]
    if np.any((reason < 0) | (reason >= len(STOP_REASONS))):
        _fail(f"array {PREFIX}node_stop_reason holds a code outside 0..{len(STOP_REASONS) - 1}")
    if not np.array_equal(a["node_leaf"], reason != STOP_SPLIT):
        _fail("node leaf flags disagree with the stop reasons")

    start, stop = a["node_start"], a["node_stop"]
    if np.any(start < 0) or np.any(stop > m) or np.any(stop <= start):
        _fail(f"a node has an empty or out-of-range sample range (samples 0..{m})")
    level = np.repeat(np.arange(len(off) - 1), np.diff(off))
    first_of_level = np.zeros(n, bool)
    first_of_level[off[:-1]] = True
    last_of_level = np.zeros(n, bool)
    last_of_level[off[1:] - 1] = True
    if np.any(start[first_of_level] != 0) or np.any(stop[last_of_level] != m):
        _fail("the nodes of a level do not cover all samples")
    inner = np.flatnonzero(~last_of_level)
    if np.any(stop[inner] != start[inner + 1]):
        _fail("the nodes of a level do not partition the samples into consecutive ranges")

    parent, first, count = a["node_parent"], a["node_first_child"], a["node_child_count"]
    last_level = level == len(off) - 2
    if parent[0] != -1:
        _fail("the root must have no parent")
    below = np.arange(1, n)
    p = parent[1:]
    if np.any(p < off[level[below] - 1]) or np.any(p >= off[level[below]]):
        _fail("a node's parent is not on the level above")
    if np.any(start[1:] < start[p]) or np.any(stop[1:] > stop[p]):
        _fail("a node's samples are not within its parent's")
    if np.any(count[last_level] != 0) or np.any(first[last_level] != -1):
        _fail("a node on the last level has children")
    if not np.all(a["node_leaf"][last_level]):
        _fail("a node on the last level is not a leaf")
    upper = np.flatnonzero(~last_level)
    if np.any((count[upper] < 1) | (count[upper] > 2)):
        _fail("a node above the last level must have one or two children")
    before = np.cumsum(count[upper]) - count[upper]  # children of the upper nodes before this one
    before -= before[off[level[upper]]]  # ... counted from the first node of its level
    if np.any(first[upper] != off[level[upper] + 1] + before):
        # also checks every next level is exactly the run of the children of the level above
        _fail("children are not contiguous runs of the next level in parent order")
    if np.any(np.bincount(p, minlength=n)[upper] != count[upper]):
        _fail("children and parents disagree")
    if np.any(start[first[upper]] != start[upper]) or np.any(stop[first[upper] + count[upper] - 1] != stop[upper]):
        _fail("a node's children do not cover its samples")
    if np.any((count[upper] == 1) != a["node_leaf"][upper]):
        _fail("a leaf above the last level must have exactly one child, its copy")
    copy = upper[count[upper] == 1]
    kids = first[copy]
    if (
        np.any(~a["node_leaf"][kids])
        or not np.array_equal(a["node_mean"][kids], a["node_mean"][copy])
        or not np.array_equal(a["node_spread"][kids], a["node_spread"][copy])
    ):
        _fail("a leaf is not copied down unchanged")

    indptr, indices, counts = a["transition_indptr"], a["transition_indices"], a["transition_counts"]
    shape("transition_indptr", (n + 1,))
    nnz = len(indices)
    if indices.ndim != 1:
        _fail(f"array {PREFIX}transition_indices must be one-dimensional")
    shape("transition_counts", (nnz,))
    if indptr[0] != 0 or indptr[-1] != nnz or np.any(np.diff(indptr) < 0):
        _fail("transition graph row pointers are not a valid CSR structure")
    if nnz and (indices.min() < 0 or indices.max() >= n):
        _fail("transition graph column index out of range")
    if np.any(counts <= 0):
        _fail("transition counts must be positive")
    rows = np.repeat(np.arange(n), np.diff(indptr))
    if np.any(level[indices] != level[rows]):
        _fail("a transition links nodes of different levels")
    same_row = rows[1:] == rows[:-1]
    if np.any(same_row & (indices[1:] <= indices[:-1])):
        _fail("transition graph column indices are not sorted and unique within a row")
    pairs = np.bincount(level[rows], weights=counts, minlength=len(off) - 1)
    expected = m - len(np.bincount(demo))
    if np.any(pairs != expected):
        _fail(f"a level's transition counts do not sum to the {expected} consecutive sample pairs")
    return a


def _check_unit(states, n_arms, key):
    q = states.reshape(len(states), n_arms, POSE_SIZE)[:, :, 3:]
    if np.any(np.abs(np.linalg.norm(q, axis=2) - 1.0) > _NORM_TOLERANCE):
        _fail(f"array {PREFIX}{key} holds a quaternion that is not unit")
