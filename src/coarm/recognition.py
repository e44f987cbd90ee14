"""Hierarchical search of the leader database (DESIGN §4.3; paper Section II-B).

Given a window of the ``w`` most recent leader states ``y_1 .. y_w`` (resampled
to the database's sample period by the caller), the search walks the levels
of a :class:`~coarm.database.HierarchicalDatabase` from the first search level
down. On each level it scores every sequence ``(v_1 .. v_w)`` of *considered*
nodes with

    R = -K_d * sum_i d(y_i, mean(v_i)) + sum_{i<w} zeta(v_i, v_{i+1})

(higher is better; ``d`` is the database's pose distance, ``zeta`` the
transition score from the level's transition graph), keeps every node lying
on some sequence that scores within the level's margin of the best, and
considers only their children on the next level. On the last level the best
sequence is the *leader sequence*.

Two ways to get the same kept sets:

* ``search="hierarchical"`` (default): max-marginals. A forward max pass
  ``F[i, v]`` (best score of ``v_1 .. v_i`` ending in ``v``) and a backward max
  pass ``B[i, v]`` (best score of ``v_{i+1} .. v_w`` after ``v``) give
  ``F[i, v] + B[i, v]``, the best score of any sequence through ``v`` at
  position ``i``; ``v`` is kept when its best over ``i`` clears the margin. A
  transition not in the graph scores a constant, so the best over non-edges is
  just the best of ``F`` plus that constant, and a pass costs
  ``O(n + edges)`` per position: ``O(w (n + edges))`` per level instead of
  ``O(n^w)``. It runs as one compiled (numba) kernel over all levels, with
  every work buffer allocated when the search is built; the NumPy version of
  the same passes is the reference it is tested against.
* ``search="bruteforce"``: the paper's matrix ``G`` of all ``n^w`` sequences,
  scored by NumPy broadcasting. Exponential in ``w``; kept as the reference.

Scores. ``score="log"`` (default) uses ``zeta = log(max(P, floor))``: the score
is then a log-likelihood (a Laplace emission with scale ``1/K_d`` plus Markov
transitions) and a transition never demonstrated still scores ``log(floor)``,
so a fast or noisy operator never empties the search. ``score="paper"`` uses
``zeta = P`` (0 when unseen), as in the paper.

Margins. Node means of big clusters are far from every observation: at a
coarse level the ancestor of the right leaf can score well below a node that
merely happens to have its mean nearer. Level ``l`` therefore keeps sequences
within ``cutoff + allowance * K_d * w * r_l`` of its best, where ``r_l`` is the
median radius (max distance of a node's samples to its mean) of the level's
nodes: an observation at a sample of node ``v`` is at most ``r_v`` from
``mean(v)``, so a sequence through the right ancestors loses at most about
``K_d * w * r`` against one through nodes whose means fit by chance. The last
level, whose nodes are the answer, uses ``cutoff + K_d * w * repeatability``:
the nodes of every demonstration whose leader path lies within the
repeatability of the best one's stay candidates of the online tracks.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import numpy as np

from ._settings import SettingsBase, setting
from .compiled import BACKENDS, jit, resolve_backend
from .demonstrations import NORM_SLACK, UNIT_TOLERANCE
from .errors import InputError
from .geometry import MAX_POSITION, POSE_SIZE, pose_distance

#: Relative slack of the cut-off: the max-marginals of the nodes on the best sequence
#: equal the best score only up to rounding (sums in another order), and they must
#: survive a zero cut-off.
SLACK = 1e-12
#: Largest number of sequence scores the brute-force search holds at once.
BRUTEFORCE_CHUNK = 1 << 21


@dataclass(frozen=True)
class RecognitionSettings(SettingsBase):
    """How the leader database is searched.

    ``distance_weight`` K_d = 1000 per metre makes 1 mm of pose distance cost one
    score unit, as much as a factor ``e`` of transition probability in the log
    score: a Laplace emission with a 1 mm scale, the order of the sensor noise
    (0.5 mm, 0.5 deg) plus the spread of a leaf (about 1 mm). ``cutoff`` 5 keeps
    sequences up to ``e^-5`` (under 1 %) as likely as the best, i.e. 5 mm of
    extra pose error over the window. ``transition_floor`` 1e-3 makes a jump the
    demonstrations never made cost ``log(1000) ~ 7`` units, ~7 mm of error.
    ``allowance`` 1 is the smallest that found the unpruned best sequence on
    all windows measured (``coarm.bench.pruning_survival``). ``max_kept`` 16
    bounds the work per level (at most 32 considered nodes) so that latency has
    a ceiling on dense databases (many overlapping demonstrations); at paper
    scale it rarely binds. ``repeatability`` 3 mm is how closely a practised
    operator retraces a path (a teleoperated tool tip: 2-5 mm); the last level
    keeps ``K_d * w * repeatability`` (9 units) more than ``cutoff`` so that
    every demonstration that near stays a candidate. ``evidence_speed`` 20 mm/s
    is ``tempo_speed``: where the leader moves that fast its pose also times it.
    """

    window: int = setting(3, "leader samples in the sliding window (w)", unit="samples", low=1, high=64)
    first_level: int = setting(
        3, "first level searched; every node on it is considered (clipped to the last level)", low=1
    )
    distance_weight: float = setting(1000.0, "K_d: score units per metre of pose distance", unit="1/m", low=0.0)
    score: str = setting(
        "log", "transition score: log-probability with a floor, or the paper's probability", choices=("log", "paper")
    )
    transition_floor: float = setting(
        1e-3, "probability scored for a transition never demonstrated (log score)", low=0.0, high=1.0, low_open=True
    )
    cutoff: float = setting(5.0, "keep nodes on sequences within this of the best score", unit="score", low=0.0)
    allowance: float = setting(1.0, "extra cut-off above the last level, in node radii per window sample", low=0.0)
    max_kept: int = setting(16, "most nodes kept per level, best first (0: no cap)", unit="nodes", low=0)
    search: str = setting(
        "hierarchical",
        "max-marginal passes, or the paper's enumeration of all sequences",
        choices=("hierarchical", "bruteforce"),
    )
    backend: str = setting("auto", "kernel of the hierarchical search", choices=BACKENDS)
    # -- memory across windows (the online Recognizer) --
    forward_spread: float = setting(
        0.2, "a track may run this far ahead of its predicted time at little cost", unit="demo s", low=0.0,
        low_open=True,
    )  # fmt: skip
    backward_spread: float = setting(
        0.05, "... and this far behind it: the phase moves forward", unit="demo s", low=0.0, low_open=True
    )
    switch_cost: float = setting(
        20.0, "evidence needed to change demonstration, or to jump within one", unit="score", low=0.0
    )
    match_tolerance: float = setting(
        0.001, "sample distances this close to a demonstration's best match count as equal", unit="m", low=0.0
    )
    repeatability: float = setting(
        0.003, "leader paths of different demonstrations this close are one motion: between demonstrations, "
        "differences of pose distance (and of node score, per window sample) up to this count little while the "
        "leader is this near one", unit="m",
        low=0.0,
    )  # fmt: skip
    evidence_speed: float = setting(
        0.02, "between demonstrations, a pose counts in full as evidence where the leader moves at least this "
        "fast (its pose smoothed over 0.1 s), in proportion below: a leader holding still repeats one observation",
        unit="m/s", low=0.0, low_open=True,
    )  # fmt: skip
    reentry_lead: float = setting(
        0.0,
        "a switch or jump lands at most this far ahead of where the recognized demonstration puts the operator "
        "(plus what the fastest operator rate covers while the leader was unknown or missing); 0: anywhere",
        unit="demo s", low=0.0,
    )  # fmt: skip
    tempo_speed: float = setting(
        0.02, "the operator's rate is measured where the demonstrated leader moves at least this fast",
        unit="m/s", low=0.0, low_open=True,
    )  # fmt: skip
    tempo_window: float = setting(
        0.5, "the operator's rate is fitted to this much of the latest informative motion", unit="s", low=0.0,
        low_open=True, high=60.0,
    )  # fmt: skip
    tempo_slow_speed: float = setting(
        0.005, "where the demonstrated leader moves slower than tempo_speed but at least this fast, the rate is "
        "fitted over 4 tempo_window of such motion, and taken once 2 tempo_window of it came with nothing faster "
        "and it shows the operator moving (0: never)", unit="m/s", low=0.0,
    )  # fmt: skip
    tempo_standstill: float = setting(
        0.0, "the operator stands still while the rate fitted over tempo_window is below this (0: never)",
        unit="demo s/s", low=0.0,
    )  # fmt: skip
    tempo_resume: float = setting(
        0.1, "after a standstill the rate is fitted to the motion since, once there is this much of it", unit="s",
        low=0.0, low_open=True,
    )  # fmt: skip
    tempo_uncertainty: float = setting(
        0.3, "how wrong the operator's rate may be where the pose cannot time it (dwells)", unit="demo s/s",
        low=0.0,
    )  # fmt: skip
    initial_rate: float = setting(0.0, "operator rate assumed before any motion", unit="demo s/s", low=0.0)
    max_rate: float = setting(
        4.0, "fastest operator rate believed", unit="demo s/s", low=0.0, low_open=True, high=100.0
    )  # fmt: skip
    unknown_distance: float = setting(
        0.02, "leader farther than this from every demonstrated leader pose is unknown", unit="m", low=0.0,
        low_open=True,
    )  # fmt: skip
    leader_offset_time: float = setting(
        1.0, "estimate a constant offset of the leader's positions online (a calibration error): the residual "
        "of the recognized match, averaged over this long, is taken off every observation (its part beyond the "
        "deadband below; 0: off)", unit="s",
        low=0.0,
    )  # fmt: skip
    leader_offset_max: float = setting(
        0.01, "... and that estimate stays within this distance of zero, per leader arm", unit="m", low=0.0
    )
    leader_offset_deadband: float = setting(
        0.0005, "... but only its part beyond this distance is taken off: a leader retracing a demonstration "
        "reads as a few tenths of a millimetre of offset, which is its own spread, not a calibration error",
        unit="m", low=0.0,
    )  # fmt: skip
    max_gap: float = setting(
        0.25,
        "longest gap between valid leader samples bridged by interpolation; a stream must tick at least "
        "this often, and ticks this far behind the latest are stray stamps until they run on this long",
        unit="s",
        low=0.0,
        low_open=True,
    )


class SearchResult:
    """Outcome of one search.

    Attributes
    ----------
    score : float
        Score ``R`` of the leader sequence.
    sequence : ndarray of int64, shape (w,)
        The leader sequence: last-level node ids, oldest window sample first.
    kept : ndarray of int64, shape (k,)
        Last-level nodes kept by the cut-off, ascending.
    kept_scores : ndarray, shape (k,)
        For each kept node ``v``, the best score of any sequence ending in ``v``
        (the max-marginal at the newest window position).

    With ``search(window, copy=False)`` the arrays are views of the search's
    buffers, valid until its next call; :meth:`copy` keeps them.
    """

    __slots__ = ("score", "sequence", "kept", "kept_scores", "_levels", "_counts", "_offsets")

    def __init__(self, score, sequence, kept, kept_scores, levels, counts):
        self.score = score
        self.sequence = sequence
        self.kept = kept
        self.kept_scores = kept_scores
        self._levels = levels
        self._counts = counts
        self._offsets = None

    def kept_at_level(self, level):
        """Nodes kept on a level (1-based), ascending; empty above the first search level.

        Returns
        -------
        ndarray of int64
        """
        counts = self._counts
        ends = np.cumsum(counts)
        return self._levels[ends[level - 1] - counts[level - 1] : ends[level - 1]]

    def copy(self):
        """A result that owns its arrays."""
        return SearchResult(
            float(self.score),
            self.sequence.copy(),
            self.kept.copy(),
            self.kept_scores.copy(),
            self._levels[: int(np.sum(self._counts))].copy(),
            self._counts.copy(),
        )

    def __repr__(self):
        return f"SearchResult(score={self.score:.4g}, sequence={self.sequence.tolist()}, kept={len(self.kept)})"


class HierarchicalSearch:
    """The hierarchical search over one database, with its buffers and compiled kernel.

    Not re-entrant: one search object owns one set of work buffers, so give
    each thread (each online recognizer) its own.

    Parameters
    ----------
    database : HierarchicalDatabase
    settings : RecognitionSettings, optional
    warm_up : bool
        Compile the kernel now (default), so no call ever compiles.

    Attributes
    ----------
    margins : ndarray, shape (n_levels,)
        Score margin below the best that each level keeps (1-based level ``l`` at ``l - 1``).
    first_level : int
        The first level actually searched.
    backend : str
        ``"numba"`` or ``"numpy"``.
    """

    def __init__(self, database, settings=None, warm_up=True):
        self.database = db = database
        self.settings = s = RecognitionSettings() if settings is None else settings
        self.window = s.window
        self.backend = resolve_backend(s.backend)
        self.first_level = min(s.first_level, db.n_levels)
        self._wp, self._wq = db.position_weight, db.orientation_weight
        self._n_arms = db.n_arms
        self._means = np.ascontiguousarray(db.node_mean, dtype=np.float64)

        # transition scores per edge, and the constant score of every non-edge
        prob = db.transition_probability
        if s.score == "log":
            self._z0 = float(np.log(s.transition_floor))
            zeta = np.log(np.maximum(prob, s.transition_floor))
        else:
            self._z0 = 0.0
            zeta = prob.astype(np.float64)
        n = db.n_nodes
        self._out_ptr = np.ascontiguousarray(db.transition_indptr, dtype=np.int64)
        self._out_idx = np.ascontiguousarray(db.transition_indices, dtype=np.int64)
        self._out_z = np.ascontiguousarray(zeta, dtype=np.float64)
        # the incoming edges (the transposed CSR), by column then row, without scipy on the load path
        rows = np.repeat(np.arange(n, dtype=np.int64), np.diff(self._out_ptr))
        order = np.lexsort((rows, self._out_idx))
        self._in_ptr = np.concatenate([[0], np.cumsum(np.bincount(self._out_idx, minlength=n))]).astype(np.int64)
        self._in_idx = np.ascontiguousarray(rows[order])
        self._in_z = np.ascontiguousarray(self._out_z[order])
        self._zeta_matrix = None

        self.margins = level_margins(db, s)
        self._offsets = np.ascontiguousarray(db.level_offsets, dtype=np.int64)
        self._first_child = np.ascontiguousarray(db.node_first_child, dtype=np.int64)
        self._child_count = np.ascontiguousarray(db.node_child_count, dtype=np.int64)

        # work buffers, sized once: nothing is allocated per search
        w = s.window
        widest = int(np.diff(db.level_offsets).max())
        self._cons = np.zeros(widest, np.int64)
        self._next = np.zeros(widest, np.int64)
        self._pos = np.full(n, -1, np.int64)
        self._E = np.zeros((w, widest))
        self._F = np.zeros((w, widest))
        self._B = np.zeros((w, widest))
        self._back = np.zeros((w, widest), np.int64)
        self._M = np.zeros(widest)
        self._order = np.zeros(widest, np.int64)
        self._seq = np.zeros(w, np.int64)
        self._kept_all = np.zeros(n, np.int64)
        self._kept_count = np.zeros(db.n_levels, np.int64)
        self._last_scores = np.zeros(widest)
        if warm_up:
            self.warm_up()

    def warm_up(self):
        """Compile the kernel (numba backend) by running one search on a demonstrated window."""
        if self.settings.search == "hierarchical" and self.backend == "numba":
            # a writable copy, as the online window is: numba compiles a read-only array (the model's
            # are) as another type, whose machine code the control path would never use
            self.search(
                np.array(self.database.sample_state[: self.window])
                if self.database.n_samples >= self.window
                else np.repeat(self.database.sample_state[:1], self.window, axis=0)
            )

    def _check_window(self, window):
        window = np.asarray(window, dtype=np.float64)
        if window.shape != (self.window, POSE_SIZE * self._n_arms):
            raise InputError(
                f"a window must have shape ({self.window}, {POSE_SIZE * self._n_arms}), got {window.shape}"
            )
        if not np.isfinite(window).all():
            raise InputError("a window holds a non-finite leader state: skip missing samples before searching")
        return window

    def search(self, window, copy=True):
        """Find the leader sequence for a window of leader states.

        Parameters
        ----------
        window : array-like, shape (w, 7 L)
            The ``w`` most recent leader states, oldest first, finite, unit
            quaternions (either sign).
        copy : bool
            Return arrays the result owns (a few small arrays per call). With
            ``False`` the compiled search allocates nothing sized by the
            database: the result's arrays are views of the search's buffers,
            overwritten by the next call (the control-loop path, where the result
            is consumed within the tick).

        Returns
        -------
        SearchResult
        """
        return self._search(self._check_window(window), copy)

    def _search(self, window, copy=False):
        """:meth:`search` of a window known to be valid (the online recognizer's own: no check per tick)."""
        if self.settings.search == "bruteforce":
            return self._search_reference(window, bruteforce=True)
        if self.backend == "numpy":
            return self._search_reference(window, bruteforce=False)
        window = np.ascontiguousarray(window)
        best, n_kept, total = _KERNEL(
            window, self._means, self._n_arms, self._wp, self._wq, self.settings.distance_weight, self._z0,
            self._out_ptr, self._out_idx, self._out_z, self._in_ptr, self._in_idx, self._in_z,
            self._offsets, self._first_child, self._child_count, self.margins, self.first_level,
            self.settings.max_kept, SLACK,
            self._cons, self._next, self._pos, self._E, self._F, self._B, self._back, self._M, self._order,
            self._seq, self._kept_all, self._kept_count, self._last_scores,
        )  # fmt: skip
        result = SearchResult(
            best,
            self._seq,
            self._kept_all[total - n_kept : total],
            self._last_scores[:n_kept],
            self._kept_all,
            self._kept_count,
        )
        return result.copy() if copy else result

    def score_sequence(self, window, sequence):
        """Score ``R`` of a given node sequence for a window (NumPy, not for the control path).

        Parameters
        ----------
        window : array-like, shape (w, 7 L)
        sequence : array-like of int, shape (w,)
            Node ids, all on one level.

        Returns
        -------
        float
        """
        window = self._check_window(window)
        nodes = np.asarray(sequence, dtype=np.int64)
        if nodes.shape != (self.window,) or nodes.min() < 0 or nodes.max() >= self.database.n_nodes:
            raise InputError(f"a sequence must be {self.window} node ids in 0..{self.database.n_nodes - 1}")
        emit = self._emissions(window, nodes)
        score = float(np.sum(emit[np.arange(self.window), np.arange(self.window)]))
        for a, b in zip(nodes[:-1], nodes[1:]):
            row = slice(self._out_ptr[a], self._out_ptr[a + 1])
            hit = np.flatnonzero(self._out_idx[row] == b)
            score += float(self._out_z[row][hit[0]]) if len(hit) else self._z0
        return score

    # -- NumPy references ----------------------------------------------------------------------
    def _edges_among(self, nodes):
        """Transitions among ``nodes`` (ascending ids of one level): local ``(row, col, score)``, by row then col.

        The same as slicing the transition CSR matrix to ``nodes`` x ``nodes`` (see
        :meth:`_zeta`), from the flat CSR arrays: a few NumPy calls, no scipy.
        """
        ptr, idx = self._out_ptr, self._out_idx
        start, stop = ptr[nodes], ptr[nodes + 1]
        lengths = stop - start
        flat = np.repeat(start - np.cumsum(lengths) + lengths, lengths) + np.arange(int(lengths.sum()))
        rows = np.repeat(np.arange(len(nodes), dtype=np.int64), lengths)
        cols = np.searchsorted(nodes, idx[flat])
        inside = (cols < len(nodes)) & (nodes[np.minimum(cols, len(nodes) - 1)] == idx[flat])
        rows, cols, flat = rows[inside], cols[inside], flat[inside]
        order = np.lexsort((cols, rows))
        return rows[order], cols[order].astype(np.int64), self._out_z[flat[order]]

    def _zeta(self):
        """The transition scores as a scipy CSR matrix (for the NumPy references only)."""
        if self._zeta_matrix is None:
            import scipy.sparse

            n = self.database.n_nodes
            self._zeta_matrix = scipy.sparse.csr_matrix((self._out_z, self._out_idx, self._out_ptr), shape=(n, n))
        return self._zeta_matrix

    def _emissions(self, window, nodes):
        """``-K_d d(y_i, mean(v))`` for every window sample and node: shape (w, n)."""
        return -self.settings.distance_weight * pose_distance(window[:, None, :], self._means[nodes][None], self._wp,
                                                              self._wq)  # fmt: skip

    def _search_reference(self, window, bruteforce):
        db = self.database
        s = self.settings
        nodes = np.arange(db.level_offsets[self.first_level - 1], db.level_offsets[self.first_level])
        kept_levels = [np.zeros(0, np.int64)] * (self.first_level - 1)
        for level in range(self.first_level, db.n_levels + 1):
            emit = self._emissions(window, nodes)
            edges = self._edges_among(nodes)
            if bruteforce:
                marg, last, best, seq = _bruteforce_level(emit, edges, self._z0)
            else:
                marg, last, best, seq = _maxmarginal_level(emit, edges, self._z0)
            keep = np.flatnonzero(marg >= best - self.margins[level - 1] - SLACK * (1.0 + abs(best)))
            if s.max_kept and len(keep) > s.max_kept:
                # best max-marginal first, ties to the lower node id
                rank = np.lexsort((nodes[keep], -marg[keep]))
                keep = np.sort(keep[rank[: s.max_kept]])
            kept_levels.append(nodes[keep])
            if level == db.n_levels:
                return SearchResult(
                    float(best),
                    nodes[seq],
                    nodes[keep],
                    last[keep],
                    np.concatenate(kept_levels),
                    np.array([len(k) for k in kept_levels], np.int64),
                )
            kept = nodes[keep]
            first = db.node_first_child[kept]
            count = db.node_child_count[kept]
            nodes = np.repeat(first - np.cumsum(count) + count, count) + np.arange(int(count.sum()))
        raise AssertionError("unreachable")  # pragma: no cover


def level_margins(database, settings):
    """Score margin kept below the best on every level.

    ``cutoff + allowance * K_d * w * r_l`` above the last level, with ``r_l``
    the median node radius of level ``l``; ``cutoff + K_d * w * repeatability``
    on the last level.

    Returns
    -------
    ndarray, shape (n_levels,)
    """
    off = database.level_offsets
    radius = np.array([np.median(database.node_radius[off[i] : off[i + 1]]) for i in range(len(off) - 1)])
    margins = settings.cutoff + settings.allowance * settings.distance_weight * settings.window * radius
    # the last level's nodes are the tracks' candidates: a demonstration whose leader path lies within the
    # repeatability of the best one's is the same motion and must stay one (pruned, its track would die and
    # have to re-enter at the switch cost)
    margins[-1] = settings.cutoff + settings.distance_weight * settings.window * settings.repeatability
    return margins


def _maxmarginal_level(emit, edges, z0):
    """Forward and backward max passes on one level (NumPy reference).

    Parameters
    ----------
    emit : ndarray, shape (w, n)
        Emission scores of the considered nodes.
    edges : (rows, cols, zeta)
        Transitions among the considered nodes (local indices) and their scores.
    z0 : float
        Score of every other transition.

    Returns
    -------
    marginal : ndarray, shape (n,)
        Best score of any sequence through each node, at any position.
    last : ndarray, shape (n,)
        Best score of any sequence ending in each node.
    best : float
    sequence : ndarray of int64, shape (w,)
        Local indices of a best sequence.
    """
    w, n = emit.shape
    rows, cols, zeta = edges
    fwd = np.empty((w, n))
    bwd = np.zeros((w, n))
    fwd[0] = emit[0]
    for i in range(1, w):
        into = np.full(n, -np.inf)
        np.maximum.at(into, cols, fwd[i - 1][rows] + zeta)
        fwd[i] = emit[i] + np.maximum(fwd[i - 1].max() + z0, into)
    for i in range(w - 2, -1, -1):
        ahead = emit[i + 1] + bwd[i + 1]
        out = np.full(n, -np.inf)
        np.maximum.at(out, rows, ahead[cols] + zeta)
        bwd[i] = np.maximum(ahead.max() + z0, out)
    marginal = np.max(fwd + bwd, axis=0)
    seq = np.zeros(w, np.int64)
    seq[-1] = int(np.argmax(fwd[-1]))
    for i in range(w - 1, 0, -1):
        col = np.full(n, z0)
        into_j = cols == seq[i]
        col[rows[into_j]] = zeta[into_j]
        seq[i - 1] = int(np.argmax(fwd[i - 1] + col))
    return marginal, fwd[-1].copy(), float(fwd[-1, seq[-1]]), seq


def _max_except(tensor, axis):
    """Max of a tensor over every axis but one."""
    axes = tuple(a for a in range(tensor.ndim) if a != axis)
    return tensor.max(axis=axes) if axes else tensor


def _bruteforce_level(emit, edges, z0):
    """Score every one of the ``n^w`` sequences (the paper's matrix G).

    Same parameters and returns as :func:`_maxmarginal_level`. The scores of
    all sequences form a tensor ``R[v_1, ..., v_w]`` (the matrix ``G`` with its
    scores, unflattened), built by broadcasting. To bound memory, the first
    ``k`` nodes of a sequence are enumerated in Python (a *prefix*) and the
    remaining ``w - k`` as one tensor of at most :data:`BRUTEFORCE_CHUNK` scores.
    """
    w, n = emit.shape
    rows, cols, zeta = edges
    trans = np.full((n, n), z0)
    trans[rows, cols] = zeta
    k = 0
    while k < w - 1 and n ** (w - k) > BRUTEFORCE_CHUNK:
        k += 1
    t = w - k  # positions in the tensor
    tail = emit[k].reshape((n,) + (1,) * (t - 1))
    for i in range(k + 1, w):
        tail = tail + emit[i].reshape((1,) * (i - k) + (n,) + (1,) * (w - 1 - i))
        tail = tail + trans.reshape((1,) * (i - 1 - k) + (n, n) + (1,) * (w - 1 - i))
    link_shape = (n,) + (1,) * (t - 1)
    marginal = np.full(n, -np.inf)
    last = np.full(n, -np.inf)
    best, best_seq = -np.inf, None
    for prefix in itertools.product(range(n), repeat=k):
        if k:
            head = sum(emit[i, prefix[i]] for i in range(k)) + sum(
                trans[prefix[i], prefix[i + 1]] for i in range(k - 1)
            )
            score = tail + (head + trans[prefix[-1]]).reshape(link_shape)
        else:
            score = tail
        flat = int(np.argmax(score))
        top = score.reshape(-1)[flat]
        for i in range(k):
            marginal[prefix[i]] = max(marginal[prefix[i]], top)
        for i in range(t):
            marginal = np.maximum(marginal, _max_except(score, i))
        last = np.maximum(last, _max_except(score, t - 1))
        if top > best:
            best = float(top)
            best_seq = np.array(prefix + tuple(np.unravel_index(flat, score.shape)), np.int64)
    return marginal, last, best, best_seq


# -- the compiled kernel ------------------------------------------------------------------------


def _search_kernel(
    window, means, n_arms, wp, wq, kd, z0,
    out_ptr, out_idx, out_z, in_ptr, in_idx, in_z,
    offsets, first_child, child_count, margins, first_level, max_kept, slack,
    cons, nxt, pos, E, F, B, back, M, order,
    seq_out, kept_all, kept_count, last_scores,
):  # fmt: skip
    """All levels of the max-marginal search in one loop nest (compiled with numba).

    ``pos`` must hold -1 everywhere on entry and does again on return. Writes the
    leader sequence to ``seq_out``, the kept nodes of every level to
    ``kept_all`` (level after level, counts in ``kept_count``) and the newest
    max-marginals of the last level's kept nodes to ``last_scores``.

    Returns
    -------
    best : float
    n_kept : int
        Number of kept last-level nodes.
    total : int
        Number of kept nodes over all levels (the filled part of ``kept_all``).
    """
    w = window.shape[0]
    n_levels = offsets.shape[0] - 1
    for lv in range(n_levels):
        kept_count[lv] = 0
    lo = offsets[first_level - 1]
    n = offsets[first_level] - lo
    for j in range(n):
        cons[j] = lo + j
    total = 0
    level = first_level
    while True:
        for j in range(n):
            pos[cons[j]] = j
        # emissions: -K_d * pose distance of every window sample to every considered node
        for j in range(n):
            v = cons[j]
            for i in range(w):
                d = 0.0
                for a in range(n_arms):
                    o = 7 * a
                    dx = window[i, o] - means[v, o]
                    dy = window[i, o + 1] - means[v, o + 1]
                    dz = window[i, o + 2] - means[v, o + 2]
                    dot = (
                        window[i, o + 3] * means[v, o + 3]
                        + window[i, o + 4] * means[v, o + 4]
                        + window[i, o + 5] * means[v, o + 5]
                        + window[i, o + 6] * means[v, o + 6]
                    )
                    dot = abs(dot)
                    if dot > 1.0:
                        dot = 1.0
                    d += wp * np.sqrt(dx * dx + dy * dy + dz * dz) + wq * 2.0 * np.arccos(dot)
                E[i, j] = -kd * d
        # forward pass
        for j in range(n):
            F[0, j] = E[0, j]
        for i in range(1, w):
            top = -np.inf
            arg = 0
            for j in range(n):
                if F[i - 1, j] > top:
                    top = F[i - 1, j]
                    arg = j
            for j in range(n):
                v = cons[j]
                val = top + z0
                k_best = arg
                for e in range(in_ptr[v], in_ptr[v + 1]):
                    k = pos[in_idx[e]]
                    if k >= 0:
                        c = F[i - 1, k] + in_z[e]
                        if c > val:
                            val = c
                            k_best = k
                F[i, j] = E[i, j] + val
                back[i, j] = k_best
        # backward pass
        for j in range(n):
            B[w - 1, j] = 0.0
        for i in range(w - 2, -1, -1):
            top = -np.inf
            for k in range(n):
                c = E[i + 1, k] + B[i + 1, k]
                if c > top:
                    top = c
            for j in range(n):
                v = cons[j]
                val = top + z0
                for e in range(out_ptr[v], out_ptr[v + 1]):
                    k = pos[out_idx[e]]
                    if k >= 0:
                        c = out_z[e] + E[i + 1, k] + B[i + 1, k]
                        if c > val:
                            val = c
                B[i, j] = val
        best = -np.inf
        jb = 0
        for j in range(n):
            if F[w - 1, j] > best:
                best = F[w - 1, j]
                jb = j
        threshold = best - margins[level - 1] - slack * (1.0 + abs(best))
        nk = 0
        for j in range(n):
            m = F[0, j] + B[0, j]
            for i in range(1, w):
                c = F[i, j] + B[i, j]
                if c > m:
                    m = c
            M[j] = m
            if m >= threshold:
                order[nk] = j
                nk += 1
        if max_kept > 0 and nk > max_kept:
            # shell sort: best max-marginal first, ties to the lower node; keep the first max_kept
            gap = nk // 2
            while gap > 0:
                for t in range(gap, nk):
                    x = order[t]
                    u = t
                    while u >= gap and (M[order[u - gap]] < M[x] or (M[order[u - gap]] == M[x] and order[u - gap] > x)):
                        order[u] = order[u - gap]
                        u -= gap
                    order[u] = x
                gap //= 2
            nk = max_kept
            # back to ascending node order
            for t in range(1, nk):
                x = order[t]
                u = t
                while u > 0 and order[u - 1] > x:
                    order[u] = order[u - 1]
                    u -= 1
                order[u] = x
        for t in range(nk):
            kept_all[total + t] = cons[order[t]]
        kept_count[level - 1] = nk
        total += nk
        if level == n_levels:
            j = jb
            for i in range(w - 1, -1, -1):
                seq_out[i] = cons[j]
                if i > 0:
                    j = back[i, j]
            for t in range(nk):
                last_scores[t] = F[w - 1, order[t]]
            for j in range(n):
                pos[cons[j]] = -1
            return best, nk, total
        nn = 0
        for t in range(nk):
            v = cons[order[t]]
            for c in range(first_child[v], first_child[v] + child_count[v]):
                nxt[nn] = c
                nn += 1
        for j in range(n):
            pos[cons[j]] = -1
        for j in range(nn):
            cons[j] = nxt[j]
        n = nn
        level += 1


_KERNEL = jit(_search_kernel)


# ------------------------------------------------------------------------------------------------
# Online recognition: the resampled window, and memory across windows
# ------------------------------------------------------------------------------------------------


#: An observation this close before a grid time (seconds) reaches it: above the rounding of
#: time stamps made relative to a Unix-epoch origin (~2.4e-7 s each), far below any sample period.
GRID_TOLERANCE = 1e-6
_INF = math.inf  # a module constant: one lookup on the per-tick path
#: The largest distance of a leader quaternion's norm from 1 that push() takes (the files' rule and its slack).
_UNIT_BOUND = UNIT_TOLERANCE + NORM_SLACK


class ObservationWindow:
    """The sliding window of the last ``w`` leader observations, resampled to the database's period.

    Observations arrive at the control rate with jitter and drop-outs; the
    database was sampled every ``period`` seconds. The window keeps leader
    states at grid times ``t_0, t_0 + period, ...`` (positions interpolated
    linearly, sign-aligned quaternions interpolated linearly and normalized,
    between the two valid observations around each grid time), so a window of
    ``w`` samples spans the same time as ``w`` consecutive demonstration samples
    whatever the control rate. A pause fills the window with the same pose; a
    missing observation (a non-finite entry, or a quaternion off unit by more
    than :data:`~coarm.demonstrations.UNIT_TOLERANCE`) is skipped (the next valid
    one is interpolated against the last valid one); after a gap longer than ``max_gap`` the window restarts
    at the new observation instead of inventing a straight-line motion across
    the gap.

    Times are kept relative to the first observation (:attr:`origin`): the grid
    is built there, so the same motion gives the same window whatever the clock's
    origin (a Unix time stamp of ~1.7e9 s resolves only ~2.4e-7 s, and an
    accumulated grid time at that scale would drift by ~1e-7 s per sample). An
    observation within :data:`GRID_TOLERANCE` of a grid time reaches it: with a
    control rate that is a multiple of the database rate, observations fall on
    grid times, and whether one lands a rounding error before or after must not
    decide the tick at which the grid sample appears.

    Parameters
    ----------
    window : int
        ``w``, samples kept.
    period : float
        Database sample period, seconds.
    state_size : int
        ``7 * n_leaders``.
    max_gap : float
        Longest gap between valid observations bridged by interpolation, seconds.
    """

    def __init__(self, window, period, state_size, max_gap=0.25):
        self.size = int(window)
        self.period = float(period)
        self.state_size = int(state_size)
        self.max_gap = float(max_gap)
        self._tolerance = min(GRID_TOLERANCE, 1e-3 * self.period)
        self._arms = self.state_size // POSE_SIZE
        self._pose_starts = tuple(range(0, self.state_size, POSE_SIZE))  # where each arm's pose starts
        self._ring = np.zeros((self.size, self.state_size))
        self._out = np.zeros((self.size, self.state_size))
        self._last = [0.0] * self.state_size  # the last valid observation, sign-aligned, as Python floats
        self.reset()

    def reset(self):
        """Forget every observation."""
        self.count = 0  # grid samples since the last (re)start, saturating at the window size
        self._head = 0
        self.last_time = -math.inf  # time of the last valid observation, as given
        self.origin = 0.0  # time of the first valid observation: the times below are relative to it
        self.last_elapsed = -math.inf  # last_time - origin
        self.grid_elapsed = -math.inf  # time of the newest grid sample - origin
        self.restarts = 0

    def set_back(self, t):
        """The clock was set back to ``t``: continue the elapsed time as after a drop-out of ``2 max_gap``.

        Everything downstream works in elapsed time since the first observation,
        which must not run backwards: the origin moves so that ``t`` comes
        ``2 max_gap`` after the last observation, and the next one restarts the
        window as a long drop-out does.
        """
        if self.last_time == -math.inf:
            return
        self.origin = t - (self.last_elapsed + 2.0 * self.max_gap)
        self.last_time = self.origin + self.last_elapsed

    @property
    def grid_time(self):
        """float: time of the newest grid sample, seconds (``-inf`` before the first observation)."""
        return self.origin + self.grid_elapsed

    @property
    def ready(self):
        """True once the window holds ``w`` grid samples."""
        return self.count >= self.size

    @property
    def newest(self):
        """ndarray, shape (7 L,): the newest grid sample (a view)."""
        return self._ring[self._head - 1]

    def _advance(self):
        self._head = (self._head + 1) % self.size
        if self.count < self.size:
            self.count += 1

    def push(self, t, state):
        """Add one observation.

        Parameters
        ----------
        t : float
            Time stamp, seconds.
        state : ndarray, shape (7 L,)
            Leader state; a non-finite entry or a quaternion off unit makes it a missing sample.

        Returns
        -------
        int
            Number of new grid samples: 0 for a missing, repeated or backward
            observation or one that falls before the next grid time.

        Notes
        -----
        A missing sample is one with a non-finite (or absurdly large) entry, or a
        quaternion whose norm is off unit by more than
        :data:`~coarm.demonstrations.UNIT_TOLERANCE` (the rule of the files: a
        zero or scaled quaternion is no rotation one can trust); a quaternion
        within it is normalized where it is interpolated. A non-finite time
        stamp is ignored like one that does not increase: it never becomes
        :attr:`last_time`.
        """
        if not self.last_time < t < _INF:
            return 0
        # a handful of numbers: as Python floats, every step here is cheaper than a NumPy call
        n = state.tolist()
        big, tol, hypot = MAX_POSITION, _UNIT_BOUND, math.hypot
        for i in self._pose_starts:
            # NaN, inf, no position at all, or a quaternion off unit (zero, scaled: no rotation to trust, the
            # files' rule): a missing sample. NaN fails every comparison; the norm bounds the quaternion.
            if not (
                -big <= n[i] <= big and -big <= n[i + 1] <= big and -big <= n[i + 2] <= big
                and abs(hypot(n[i + 3], n[i + 4], n[i + 5], n[i + 6]) - 1.0) <= tol
            ):  # fmt: skip
                return 0
        if self.last_time == -math.inf:
            self.origin = t
        te = t - self.origin
        if self.last_time == -math.inf or te - self.last_elapsed > self.max_gap:
            # first observation, or back after a long drop-out: start afresh here
            if self.last_time != -math.inf:
                self.restarts += 1
            self.count = 0
            self._ring[self._head] = n
            self._advance()
            self._last = n
            self.last_time = t
            self.last_elapsed = self.grid_elapsed = te
            return 1
        p = self._last
        for i in range(3, self.state_size, POSE_SIZE):  # q and -q are one rotation: interpolate on the near side
            if n[i] * p[i] + n[i + 1] * p[i + 1] + n[i + 2] * p[i + 2] + n[i + 3] * p[i + 3] < 0.0:
                n[i], n[i + 1], n[i + 2], n[i + 3] = -n[i], -n[i + 1], -n[i + 2], -n[i + 3]
        due = int(math.floor((te - self.grid_elapsed + self._tolerance) / self.period))
        if due > self.size:  # only the newest w grid samples can matter
            self.grid_elapsed += (due - self.size) * self.period
            due = self.size
        span = te - self.last_elapsed
        size = self.state_size
        for _ in range(due):
            self.grid_elapsed += self.period
            f = min((self.grid_elapsed - self.last_elapsed) / span, 1.0)  # at most a tolerance past t
            x = [p[i] + f * (n[i] - p[i]) for i in range(size)]
            for i in range(3, size, POSE_SIZE):
                norm = math.sqrt(x[i] * x[i] + x[i + 1] * x[i + 1] + x[i + 2] * x[i + 2] + x[i + 3] * x[i + 3])
                x[i], x[i + 1], x[i + 2], x[i + 3] = x[i] / norm, x[i + 1] / norm, x[i + 2] / norm, x[i + 3] / norm
            self._ring[self._head] = x
            self._advance()
        self._last = n
        self.last_time = t
        self.last_elapsed = te
        return due

    def window(self):
        """The window, oldest sample first.

        Returns
        -------
        ndarray, shape (w, 7 L)
            An internal buffer, overwritten by the next call.
        """
        h = self._head
        n = self.size
        self._out[: n - h] = self._ring[h:]
        self._out[n - h :] = self._ring[:h]
        return self._out


#: Inside the match tolerance, sample distances still count this much (so a moving leader
#: is timed by its data, to a fraction of the tolerance, while noise in a dwell is not).
_IN_TOLERANCE_WEIGHT = 0.02
#: The leader's pose is smoothed over this long (s, an exponential average) before its motion weighs the
#: evidence between demonstrations (``evidence_speed``): sensor noise of 0.5 mm then moves it about 0.04 mm
#: per 125 Hz answer, a quarter of what a 20 mm/s motion does.
EVIDENCE_SMOOTHING = 0.1
#: The slow-motion tempo fit (``tempo_slow_speed``) spans this many ``tempo_window`` of such motion ...
SLOW_SPAN = 4.0
#: ... and sets the rate once this many of them came with no faster measurement ...
SLOW_TAKEOVER = 2.0
#: ... and it says the operator moves at least this fast (demonstration s/s); where its latest
#: tempo_window says less, the operator stands still and the fit starts again after. A standstill is no
#: slow motion: the speed law halts the follower with the operator anyway, and a rate of zero, or one on
#: its way there, set in a pause at the slow end of a reach would be carried into the dwell after it,
#: through which the follower would crawl (0.4x, a 3 s pause: 75 mm p95 behind, where the rate from
#: before the pause kept it within 5 mm).
SLOW_MIN_RATE = 0.1
#: Demonstration seconds either side of a track's prediction over which the leader's pose is
#: read as a measurement of the time for the tempo filter.
_TIMING_HORIZON = 0.5
#: Seconds either side over which the demonstrated leader's path is averaged before it is cut into
#: runs and its speed is taken. Sensor noise of 0.1 mm, sample to sample, reads as 25 mm/s at 125 Hz
#: (faster than ``tempo_speed``) and scattered a dwell into one-sample runs, through which a track ran
#: about a quarter fast: with 0.1 mm of noise in the demonstrations the built-in executions ended
#: 0.15-0.24 of the task ahead, 56-87 mm p95 off. Averaged over 0.1 s the noise is a few mm/s.
RUN_SMOOTHING = 0.05


def smoothed_leader_states(database, seconds=RUN_SMOOTHING):
    """The database's leader states averaged over ``seconds`` either side, within each demonstration.

    Parameters
    ----------
    database : HierarchicalDatabase
    seconds : float
        Half-width of the moving average, seconds (0: the states as they are).

    Returns
    -------
    ndarray, shape (m, 7 L)
        In the database's sample order (as ``sample_state``); quaternions made sign-continuous
        within each demonstration before they are averaged, then normalized.
    """
    db = database
    m, width = db.sample_state.shape
    order = np.empty(m, np.int64)
    order[db.sample_original] = np.arange(m)  # time order -> database order
    state = db.sample_state[order].copy()
    demo = db.sample_demo[order]
    elapsed = db.sample_elapsed[order]
    same = demo[1:] == demo[:-1]
    start = np.concatenate([[True], ~same])
    first = np.maximum.accumulate(np.where(start, np.arange(m), 0))  # each sample's demo's first sample
    ends = np.flatnonzero(np.concatenate([~same, [True]]))
    last = np.repeat(ends, np.diff(np.concatenate([[-1], ends])))  # ... and its last
    for o in range(3, width, 7):  # sign-continuous quaternions within each demonstration
        q = state[:, o : o + 4]
        flips = np.concatenate([[0], (np.einsum("ij,ij->i", q[1:], q[:-1]) < 0.0) & same]).astype(np.int64)
        parity = np.cumsum(flips)
        parity -= parity[first]
        q[parity % 2 == 1] *= -1.0
    gaps = np.diff(elapsed)[same]
    k = int(round(seconds / float(np.median(gaps)))) if seconds > 0.0 and len(gaps) else 0
    if k > 0:
        i = np.arange(m)
        lo = np.maximum(i - k, first)
        hi = np.minimum(i + k, last)
        sums = np.concatenate([np.zeros((1, width)), np.cumsum(state, axis=0)])
        state = (sums[hi + 1] - sums[lo]) / (hi - lo + 1)[:, None]
        for o in range(3, width, 7):
            state[:, o : o + 4] /= np.linalg.norm(state[:, o : o + 4], axis=1, keepdims=True)
    return state[db.sample_original]


def leader_runs(database, tolerance, smoothing=RUN_SMOOTHING):
    """Compress the last level's samples into *runs*: time-consecutive samples of one
    demonstration in one node whose states stay within ``tolerance`` of the run's first, as
    recorded or, on a noisy recording, averaged over ``smoothing`` seconds either side
    (:func:`smoothed_leader_states`, :func:`_run_starts_numpy`).

    A dwell becomes one run spanning an interval of time, so the tracks visit it
    once instead of once per sample (a third of the built-in task is leader rest),
    also where the recording is noisy.

    Parameters
    ----------
    database : HierarchicalDatabase
    tolerance : float
        Metres-equivalent.
    smoothing : float
        Seconds, see :data:`RUN_SMOOTHING`.

    Returns
    -------
    dict of ndarray
        ``first`` (R,) sorted sample index of each run's first sample (its state
        stands for the run, ``state`` (R, 7 L)), ``demo`` (R,), ``lo``, ``hi`` (R,)
        elapsed times of its first and last sample, ``speed`` (R,) the
        demonstrated leader's speed at its first sample (pose distance per
        second; the slower of the raw and the averaged path's), ``next``, ``prev``
        (R,) the run just after and just before it in time within its demonstration (-1 at either end), and
        ``node_start``, ``node_stop`` (N,): the runs of each last-level node
        (empty ranges for the other nodes).
    """
    db = database
    lo_node, hi_node = int(db.level_offsets[-2]), int(db.level_offsets[-1])
    m = db.n_samples
    state = smoothed_leader_states(db, smoothing)
    # a run may continue from sample s to s + 1 only within a node, a demo and consecutive time
    node_of = np.repeat(np.arange(lo_node, hi_node), db.node_stop[lo_node:hi_node] - db.node_start[lo_node:hi_node])
    joinable = np.zeros(m, bool)
    joinable[1:] = (
        (node_of[1:] == node_of[:-1])
        & (db.sample_demo[1:] == db.sample_demo[:-1])
        & (db.sample_original[1:] == db.sample_original[:-1] + 1)
    )
    # the recording's noise, per demonstration: the median distance of its samples from their average
    # (0 on a clean recording, where the runs are then the raw states' alone)
    residual = pose_distance(db.sample_state, state, db.position_weight, db.orientation_weight)
    noise = np.array([np.median(residual[db.sample_demo == d]) for d in range(db.n_demos)])
    slack = tolerance + 4.0 * noise[db.sample_demo]
    starts = _run_starts((db.sample_state, state, slack), joinable, db, tolerance)
    first = np.flatnonzero(starts)
    # the demonstrated leader's speed at each sample: the slower of its raw and averaged path's (on a
    # clean recording the raw one, which the averaging would spread into the edges of a dwell; on a
    # noisy one the averaged, where noise alone would read as motion)
    speed_original = np.minimum(_sample_speed(db, db.sample_state), _sample_speed(db, state))
    last = np.concatenate([first[1:], [m]]) - 1
    run_node = node_of[first]
    node_start = np.zeros(db.n_nodes, np.int64)
    node_stop = np.zeros(db.n_nodes, np.int64)
    ids = np.arange(lo_node, hi_node)
    node_start[ids] = np.searchsorted(run_node, ids, side="left")
    node_stop[ids] = np.searchsorted(run_node, ids, side="right")
    # each run's neighbours in time within its demonstration (runs are in node order): the pose's
    # timing may follow the path across a node boundary the tree search has not yet crossed
    run_demo, run_lo = db.sample_demo[first], db.sample_elapsed[first]
    order = np.lexsort((run_lo, run_demo))
    follows = run_demo[order[1:]] == run_demo[order[:-1]]
    run_next = np.full(len(first), -1, np.int64)
    run_prev = np.full(len(first), -1, np.int64)
    run_next[order[:-1][follows]] = order[1:][follows]
    run_prev[order[1:][follows]] = order[:-1][follows]
    return {
        "first": first.astype(np.int64),
        "demo": np.ascontiguousarray(db.sample_demo[first], dtype=np.int64),
        "lo": np.ascontiguousarray(db.sample_elapsed[first], dtype=np.float64),
        "hi": np.ascontiguousarray(db.sample_elapsed[last], dtype=np.float64),
        "state": np.ascontiguousarray(db.sample_state[first], dtype=np.float64),
        "speed": np.ascontiguousarray(speed_original[db.sample_original[first]], dtype=np.float64),
        "next": run_next,
        "prev": run_prev,
        "node_start": node_start,
        "node_stop": node_stop,
    }


def _sample_speed(database, state):
    """The demonstrated leader's speed at each sample of ``state`` (database order), pose distance per second.

    Central differences in time order within each demonstration (one-sided at its ends); returned in
    time order (indexed by ``database.sample_original``).
    """
    db = database
    m = db.n_samples
    original = np.empty((m, state.shape[1]))
    original[db.sample_original] = state
    elapsed = np.empty(m)
    elapsed[db.sample_original] = db.sample_elapsed
    demo = np.empty(m, np.int64)
    demo[db.sample_original] = db.sample_demo
    step = np.zeros(m + 1)
    same = demo[1:] == demo[:-1]
    gap = np.where(same, np.diff(elapsed), 1.0)
    moved = pose_distance(original[1:], original[:-1], db.position_weight, db.orientation_weight)
    step[1:-1] = np.where(same, moved / gap, 0.0)
    # a sample's speed: the mean of the steps on either side within its demonstration
    ends = np.concatenate([[True], ~same, [True]])
    both = (~ends[:-1]).astype(float) + (~ends[1:]).astype(float)
    return (step[:-1] + step[1:]) / np.maximum(both, 1.0)


def _run_starts_numpy(states, joinable, database, tolerance):
    """Mark run starts: a run goes on while samples are joinable and within ``tolerance`` of its first.

    ``states`` is the raw states and the averaged ones (:func:`smoothed_leader_states`), both
    (m, 7 L) in database order, and a per-sample slack (m,): a sample is within the tolerance if
    its raw state is, or if its averaged state is and its raw state within the slack of the run's
    first sample's (the tolerance plus four times the recording's noise: on a clean recording
    the raw states alone decide; on a noisy one the averaged states keep a dwell one run, where
    the raw ones would cut it into runs of a sample or two). The distance to the first, not the
    path length from it: noise wanders about the pose and adds up along a path.
    """
    raw, averaged, slack = states
    m = len(raw)
    wp, wq = database.position_weight, database.orientation_weight
    segment_end = _segment_end(joinable)
    starts = np.zeros(m, bool)
    s = 0
    while s < m:  # one step per run, not per sample
        starts[s] = True
        stop = int(segment_end[s])
        end = s + 1
        size = 4
        while end < stop:  # in growing pieces: a motion makes many short runs, a dwell one long one
            piece = min(stop, end + size)
            size *= 4
            d_raw = pose_distance(raw[end:piece], raw[s], wp, wq)
            d_averaged = pose_distance(averaged[end:piece], averaged[s], wp, wq)
            beyond = np.flatnonzero((d_raw > tolerance) & ((d_averaged > tolerance) | (d_raw > slack[s])))
            if len(beyond):
                end += int(beyond[0])
                break
            end = piece
        s = end
    return starts


def _segment_end(joinable):
    """Per sample, the first sample after it that no run may join it to (``joinable`` false), or m."""
    m = len(joinable)
    breaks = np.concatenate([np.flatnonzero(~joinable[1:]) + 1, [m]])
    return breaks[np.searchsorted(breaks, np.arange(m), side="right")]


def _run_starts_loop(raw, averaged, slack, segment_end, tolerance, n_arms, wp, wq, starts):
    """:func:`_run_starts_numpy` as loops, sample by sample (compiled with numba: one call per
    run was most of the time of building a follower)."""
    m = raw.shape[0]
    s = 0
    while s < m:
        starts[s] = True
        stop = segment_end[s]
        end = s + 1
        while end < stop:
            d_raw = _ROW_DISTANCE(raw, end, raw[s], n_arms, wp, wq)
            if d_raw > tolerance and (
                d_raw > slack[s] or _ROW_DISTANCE(averaged, end, averaged[s], n_arms, wp, wq) > tolerance
            ):
                break
            end += 1
        s = end


def _run_starts(states, joinable, database, tolerance):
    """Mark run starts (see :func:`_run_starts_numpy`); compiled where numba is, else in NumPy."""
    if _RUN_STARTS is None or resolve_backend("auto") != "numba":
        return _run_starts_numpy(states, joinable, database, tolerance)
    raw, averaged, slack = states
    segment_end = _segment_end(joinable)
    starts = np.zeros(len(raw), np.bool_)
    _RUN_STARTS(
        np.ascontiguousarray(raw, dtype=np.float64), np.ascontiguousarray(averaged, dtype=np.float64),
        np.ascontiguousarray(slack, dtype=np.float64), segment_end.astype(np.int64), float(tolerance),
        int(database.n_arms), float(database.position_weight), float(database.orientation_weight), starts,
    )  # fmt: skip
    return starts


def _along_path_reference(r, dist, run_next, run_prev, run_state, run_lo, run_hi, y, wp, wq, pred, horizon):
    """From run ``r`` (at pose distance ``dist``), step along its demonstration in time while a neighbour is nearer.

    The best match among the kept nodes can sit at a node's edge while the
    leader is already in the next node, whose mean (a dwell's, say) is still
    too far for the tree search to keep: timed there, the pose would stall for
    a few updates and bias the tempo low. Strictly nearer only, and within
    ``horizon`` of the prediction ``pred``, so it ends.
    """
    while True:
        step, step_dist = -1, dist
        for c in (run_next[r], run_prev[r]):
            if c >= 0 and run_hi[c] >= pred - horizon and run_lo[c] <= pred + horizon:
                dc = float(pose_distance(run_state[c], y, wp, wq))
                if dc < step_dist:
                    step, step_dist = int(c), dc
        if step < 0:
            return int(r)
        r, dist = step, step_dist


def _path_time_reference(r, run_next, run_prev, run_state, run_lo, y, wp, wq):
    """The demonstration time of pose ``y`` matched to run ``r``: interpolated towards its nearer neighbour in time.

    A run's state is its first sample; the run's midpoint as the time would
    be ahead where the leader slows (the later samples of a run are nearer
    the next run's first), and the tempo fitted to such times too high. On
    the segment from the run's first sample to the nearer neighbour's, with
    distances ``a`` and ``b`` to them, the pose lies a fraction ``a / (a + b)``
    along: exact on a straight segment at constant speed, in any metric.
    """
    a = float(pose_distance(run_state[r], y, wp, wq))
    best, b = -1, math.inf
    for c in (run_next[r], run_prev[r]):
        if c >= 0:
            dc = float(pose_distance(run_state[c], y, wp, wq))
            if dc < b:
                best, b = int(c), dc
    if best < 0 or a + b <= 0.0:
        return float(run_lo[r])
    return float(run_lo[r] + a / (a + b) * (run_lo[best] - run_lo[r]))


def _path_time(r, run_next, run_prev, run_state, run_lo, y, n_arms, wp, wq):
    """Loop form of :func:`_path_time_reference` for the compiled kernel."""
    a = _ROW_DISTANCE(run_state, r, y, n_arms, wp, wq)
    best = -1
    b = np.inf
    for k in range(2):
        c = run_next[r] if k == 0 else run_prev[r]
        if c >= 0:
            dc = _ROW_DISTANCE(run_state, c, y, n_arms, wp, wq)
            if dc < b:
                best = c
                b = dc
    if best < 0 or a + b <= 0.0:
        return run_lo[r]
    return run_lo[r] + a / (a + b) * (run_lo[best] - run_lo[r])


def _along_path(r, dist, run_next, run_prev, run_state, run_lo, run_hi, y, n_arms, wp, wq, pred, horizon):
    """Loop form of :func:`_along_path_reference` for the compiled kernel."""
    while True:
        step = -1
        step_dist = dist
        for k in range(2):
            c = run_next[r] if k == 0 else run_prev[r]
            if c >= 0 and run_hi[c] >= pred - horizon and run_lo[c] <= pred + horizon:
                dc = _ROW_DISTANCE(run_state, c, y, n_arms, wp, wq)
                if dc < step_dist:
                    step = c
                    step_dist = dc
        if step < 0:
            return r
        r = step
        dist = step_dist


def _excess_penalty(excess, tolerance):
    """A distance beyond the best match (m, scalar or array) as evidence: within ``tolerance`` it counts
    :data:`_IN_TOLERANCE_WEIGHT` (compiled with numba, for the kernel; NumPy arrays for the reference)."""
    return np.maximum(excess - tolerance, 0.0) + _IN_TOLERANCE_WEIGHT * np.minimum(excess, tolerance)


def _timed(speed, width, min_speed, measure_speed, period, tolerance):
    """Whether the pose times the leader on a run of this speed and width (seconds).

    Where the demonstrated leader moves at least ``min_speed`` a run at most two
    sample periods wide; slower, down to ``measure_speed``, a run along which the
    leader moves no more than the match tolerance (at 125 Hz a leader at 9 mm/s
    spans about four samples per run): a dwell is neither.
    """
    if speed < measure_speed or speed <= 0.0:
        return False
    return width <= 2.0 * period or (speed < min_speed and width * speed <= tolerance)


def _track_reference(
    kept, kept_scores, run_start, run_stop, run_state, run_demo, run_lo, run_hi, run_speed, run_next, run_prev,
    y, n_arms, wp, wq, kd, t_track, t_blind, t_late, prev_run, v_track, rate, dt, evidence, reentry_limit, period,
    sigma_f, sigma_b, growth, jump, tolerance, between, node_between, horizon, min_speed, measure_speed,
    current, out_t, out_blind, out_late, out_v, out_near, out_run, out_jumped, out_time, out_var, out_speed, summary,
):  # fmt: skip
    """One update of the per-demonstration tracks (NumPy reference of :func:`_track_kernel`)."""
    if len(kept):
        lengths = run_stop[kept] - run_start[kept]
        idx = np.repeat(run_start[kept] - np.cumsum(lengths) + lengths, lengths) + np.arange(int(lengths.sum()))
        node_score = np.repeat(kept_scores, lengths)
    else:
        idx = np.zeros(0, np.int64)
        node_score = np.zeros(0)
    demo = run_demo[idx]
    lo, hi = run_lo[idx], run_hi[idx]
    ds = pose_distance(run_state[idx], y, wp, wq)
    out_near[:] = np.inf
    np.minimum.at(out_near, demo, ds)
    e = ds - out_near[demo]
    pred = (t_track + rate * dt)[demo]

    # the pose's own timing: the best match near the prediction, where the demonstrated leader moves
    near_h = (hi >= pred - horizon) & (lo <= pred + horizon)
    out_time[:] = 0.0
    out_var[:] = np.inf
    out_speed[:] = 0.0
    if near_h.any():
        cand = np.flatnonzero(near_h)
        order_h = cand[np.lexsort((idx[cand], ds[cand], demo[cand]))]  # per demo: nearest, then earliest run
        head = np.ones(len(order_h), bool)
        head[1:] = demo[order_h[1:]] != demo[order_h[:-1]]
        for k in order_h[head]:
            r = _along_path_reference(
                idx[k], ds[k], run_next, run_prev, run_state, run_lo, run_hi, y, wp, wq, pred[k], horizon
            )
            if _timed(run_speed[r], run_hi[r] - run_lo[r], min_speed, measure_speed, period, tolerance):
                spread = tolerance / run_speed[r]
                out_time[demo[k]] = _path_time_reference(r, run_next, run_prev, run_state, run_lo, y, wp, wq)
                out_var[demo[k]] = spread * spread + (run_hi[r] - run_lo[r] + period) ** 2 / 12.0
                out_speed[demo[k]] = run_speed[r]

    # the tracks: continue near the prediction, or re-enter from the best track
    reenter = float(np.max(v_track)) + jump
    at = np.clip(pred, lo, hi)
    # free between the prediction and the end of the dwell the track is in (the leader may leave it any time)
    # ... but only once the leader no longer matches the dwell's pose: within twice the match tolerance
    # (the noise of a best match over many runs) it may still be there, and skipping the rest of the
    # dwell would put the follower ahead
    n_demos = len(t_track)
    still = np.zeros(n_demos, bool)
    for d in range(n_demos):
        r = prev_run[d]
        if r >= 0 and np.isfinite(out_near[d]):
            still[d] = pose_distance(run_state[r], y, wp, wq) <= out_near[d] + 2.0 * tolerance
    upper = np.where(still[demo], pred, np.maximum(pred, (t_late + rate * dt)[demo]))
    ahead = np.maximum(at - upper, 0.0)
    behind = np.maximum(pred - at, 0.0)
    grown2 = (growth * t_blind[demo]) ** 2
    cont = v_track[demo] - 0.5 * ahead**2 / (sigma_f**2 + grown2) - 0.5 * behind**2 / (sigma_b**2 + grown2)
    # no track lands beyond reentry_limit (per demo) by a re-entry, nor by a continuation of a track other
    # than the recognized one (a lost track's widened spread makes its continuation a re-entry in all but
    # name): evidence alone, however much of it gathers while the leader holds still a few millimetres
    # off, must not skip the operator ahead
    allowed = lo <= reentry_limit[demo]
    cont = np.where(allowed | (demo == current), cont, -np.inf)
    reenter = np.where(allowed, reenter, -np.inf)
    base = np.maximum(cont, reenter)
    # within `tolerance` of the demo's best match distances count little: in a dwell, or below the
    # noise, the motion model places the phase, not the noise
    select = base + node_score - kd * _excess_penalty(e, tolerance)
    # the track's score, between demonstrations, charges the chosen run's distance beyond the best match
    # of any demonstration, discounted alike: the node score is a window score against node centroids, and
    # where two demonstrations' leader paths coincide it may favour the one whose samples are farther
    # within the repeatability only while the leader is that near a demonstration (performing one); farther
    # off, where it goes its own way, every difference is evidence
    nearest = float(np.min(out_near)) if len(ds) else np.inf
    if nearest > between:
        between, node_between = tolerance, 0.0
    across = _excess_penalty(ds - nearest, between) if len(ds) else ds
    # ... and the node score's shortfall from the best kept node's, discounted alike (per window sample)
    short = _excess_penalty(float(np.max(kept_scores)) - node_score, node_between) if len(ds) else ds
    order = np.lexsort((idx, -select, demo))  # per demo: best first, ties to the earlier run
    order = order[select[order] > -np.inf]  # candidates no move may reach are none
    first = np.ones(len(order), bool)
    first[1:] = demo[order[1:]] != demo[order[:-1]]
    out_run[:] = -1
    out_v[:] = -np.inf
    out_t[:] = t_track
    out_jumped[:] = False
    out_blind[:] = t_blind + dt
    out_late[:] = t_late
    for k in order[first]:
        d = demo[k]
        r = idx[k]
        out_run[d] = r
        out_v[d] = base[k] - evidence * (short[k] + kd * across[k])
        out_jumped[d] = reenter[k] > cont[k]
        out_t[d] = lo[k] if out_jumped[d] else at[k]
        dwell = run_hi[r] - run_lo[r] > 2.0 * period
        out_late[d] = run_hi[r] if dwell else out_t[d]
        if run_speed[r] >= min_speed and not dwell:
            out_blind[d] = 0.0
    top = float(np.max(out_v))
    if np.isfinite(top):
        out_v -= top
    np.maximum(out_v, 2.0 * jump, out=out_v)  # lost tracks wait at twice the jump cost below the best
    _summarize(out_v, out_near, current, summary)


def _row_distance(states, r, y, n_arms, wp, wq):
    """Pose distance of row ``r`` of ``states`` (n, 7 L) to ``y`` (7 L,) (compiled with numba, for the kernels)."""
    ds = 0.0
    for a in range(n_arms):
        o = POSE_SIZE * a
        dx = states[r, o] - y[o]
        dy = states[r, o + 1] - y[o + 1]
        dz = states[r, o + 2] - y[o + 2]
        dot = abs(
            states[r, o + 3] * y[o + 3] + states[r, o + 4] * y[o + 4]
            + states[r, o + 5] * y[o + 5] + states[r, o + 6] * y[o + 6]
        )  # fmt: skip
        ds += wp * math.sqrt(dx * dx + dy * dy + dz * dz) + wq * 2.0 * math.acos(min(dot, 1.0))
    return ds


_ROW_DISTANCE = jit(_row_distance)
_RUN_STARTS = jit(_run_starts_loop)
_ALONG_PATH = jit(_along_path)
_PATH_TIME = jit(_path_time)
_TIMED = jit(_timed)
_EXCESS_PENALTY = jit(_excess_penalty)


def _track_kernel(
    kept, kept_scores, n_kept, run_start, run_stop, run_state, run_demo, run_lo, run_hi, run_speed, run_next,
    run_prev, y, n_arms, wp, wq, kd, t_track, t_blind, t_late, prev_run, v_track, rate, dt, evidence,
    reentry_limit, period, sigma_f, sigma_b, growth, jump, tolerance, between, node_between, horizon, min_speed,
    measure_speed, current,
    out_t, out_blind, out_late, out_v, out_near, out_run, out_jumped, out_time, out_var, out_speed, summary,
    w_all, w_moving, select, run_dist,
):  # fmt: skip
    """One update of the per-demonstration tracks, as loops (compiled with numba).

    For every demonstration ``d`` it picks the candidate run (a run of ``d`` in a
    kept last-level node) that maximizes the track's score plus the node's
    window score, less the run's distance beyond the demonstration's best match
    (within ``tolerance`` discounted to ``_IN_TOLERANCE_WEIGHT``); the new track
    score is that sum less the run's distance beyond the best match of any
    demonstration, discounted alike, so that between demonstrations whose
    leader paths coincide the nearer samples win, not the nearer node centroid.
    The track's score either continues from the last update, with a Gaussian
    cost for the run's time off the time predicted at the operator's rate
    (``sigma_f`` ahead, ``sigma_b`` behind, each widened by ``growth`` per second
    the track has spent where the pose cannot time it, ``t_blind``), or
    re-enters from the best track at the cost ``jump``, at a run starting no later than
    ``reentry_limit[d]`` (seconds into ``d``). The track moves to the run's time nearest the prediction.

    Independently of that prior, ``out_time`` and ``out_var`` are what the
    leader's pose alone says about the time, for the tempo filter: the time of
    the best-matching run within ``horizon`` of the prediction (followed along
    the demonstration while a neighbour in time is nearer, across node
    boundaries the search has not crossed yet, and interpolated towards the
    nearer neighbour: :func:`_along_path_reference`, :func:`_path_time_reference`), with the variance
    ``(tolerance / speed)^2`` of timing a pose known to ``tolerance`` on a leader
    moving at ``speed``, where the demonstrated leader moves at least
    ``measure_speed`` (:func:`_timed`); elsewhere (a dwell, the slow end of a
    reach) the variance is infinite: no measurement. ``out_speed`` is that
    speed (0 without a measurement): the recognizer fits measurements slower
    than ``min_speed`` apart. ``min_speed`` alone decides where a track is
    blind.

    ``summary`` receives the best track (ties keep ``current``), the runner-up
    and the nearest distance over all demonstrations. ``w_all``, ``w_moving``,
    ``select`` (one per demo) and ``run_dist`` (one per run) are scratch space.
    """
    n_demos = t_track.shape[0]
    best_prev = -np.inf
    for d in range(n_demos):
        if v_track[d] > best_prev:
            best_prev = v_track[d]
        out_near[d] = np.inf
        out_run[d] = -1
        out_v[d] = -np.inf
        out_t[d] = t_track[d]
        out_jumped[d] = False
        out_time[d] = 0.0
        out_var[d] = 0.0
        w_all[d] = np.inf
        w_moving[d] = -1.0
        select[d] = -np.inf
    reenter = best_prev + jump
    for k in range(n_kept):  # pass 1: every demo's best distance
        v = kept[k]
        for r in range(run_start[v], run_stop[v]):
            ds = _ROW_DISTANCE(run_state, r, y, n_arms, wp, wq)
            run_dist[r] = ds
            d = run_demo[r]
            if ds < out_near[d]:
                out_near[d] = ds
    nearest = np.inf
    for d in range(n_demos):
        if out_near[d] < nearest:
            nearest = out_near[d]
    if nearest > between:  # the repeatability only while the leader is that near (see _track_reference)
        between = tolerance
        node_between = 0.0
    for d in range(n_demos):
        # out_blind holds, until the end, whether the leader still matches the pose of the run the track
        # was in: then the rest of a dwell may not be skipped
        out_blind[d] = 0.0
        r = prev_run[d]
        if r >= 0 and out_near[d] < np.inf:
            ds = _ROW_DISTANCE(run_state, r, y, n_arms, wp, wq)
            if ds <= out_near[d] + 2.0 * tolerance:
                out_blind[d] = 1.0
    top_score = -np.inf
    for k in range(n_kept):
        if kept_scores[k] > top_score:
            top_score = kept_scores[k]
    for k in range(n_kept):  # pass 2: the pose's own timing, and the best run, per demo
        v = kept[k]
        score = kept_scores[k]
        for r in range(run_start[v], run_stop[v]):
            d = run_demo[r]
            e = run_dist[r] - out_near[d]
            pred = t_track[d] + rate * dt
            if run_hi[r] >= pred - horizon and run_lo[r] <= pred + horizon and run_dist[r] < w_all[d]:
                w_all[d] = run_dist[r]  # the best match near the prediction ...
                w_moving[d] = r  # ... and its run
            at = min(max(pred, run_lo[r]), run_hi[r])
            # free between the prediction and the end of the dwell the track is in (the leader may leave
            # it any time); beyond, a Gaussian cost widened by the time spent where the pose cannot time
            # the leader (a rate error accumulates there)
            upper = pred if out_blind[d] > 0.5 else max(pred, t_late[d] + rate * dt)
            ahead = at - upper if at > upper else 0.0
            behind = pred - at if at < pred else 0.0
            grown2 = (growth * t_blind[d]) * (growth * t_blind[d])
            cont = (
                v_track[d]
                - 0.5 * ahead * ahead / (sigma_f * sigma_f + grown2)
                - 0.5 * behind * behind / (sigma_b * sigma_b + grown2)
            )
            allowed = run_lo[r] <= reentry_limit[d]
            if not allowed and d != current:
                cont = -np.inf
            entry = reenter if allowed else -np.inf
            base = cont if cont >= entry else entry
            sel = base + score - kd * _EXCESS_PENALTY(e, tolerance)
            if sel > select[d]:
                select[d] = sel
                out_run[d] = r
                # between demonstrations: the node score's shortfall from the best and the distance beyond
                # the best match of any demonstration, each discounted within the repeatability (see
                # _track_reference)
                out_v[d] = base - evidence * (
                    _EXCESS_PENALTY(top_score - score, node_between)
                    + kd * _EXCESS_PENALTY(run_dist[r] - nearest, between)
                )
                out_jumped[d] = entry > cont
                out_t[d] = run_lo[r] if entry > cont else at
                out_late[d] = run_hi[r] if run_hi[r] - run_lo[r] > 2.0 * period else out_t[d]
    top = -np.inf
    for d in range(n_demos):
        c = out_run[d]
        informative = c >= 0 and run_speed[c] >= min_speed and run_hi[c] - run_lo[c] <= 2.0 * period
        out_blind[d] = 0.0 if informative else t_blind[d] + dt
        if c < 0:
            out_late[d] = t_late[d]
        r = int(w_moving[d])
        if r >= 0:
            r = _ALONG_PATH(r, w_all[d], run_next, run_prev, run_state, run_lo, run_hi, y, n_arms, wp, wq,
                            t_track[d] + rate * dt, horizon)  # fmt: skip
        if r >= 0 and _TIMED(run_speed[r], run_hi[r] - run_lo[r], min_speed, measure_speed, period, tolerance):
            # the pose times the leader to about tolerance / speed where the demonstrated leader moves
            spread = tolerance / run_speed[r]
            out_time[d] = _PATH_TIME(r, run_next, run_prev, run_state, run_lo, y, n_arms, wp, wq)
            out_var[d] = spread * spread + (run_hi[r] - run_lo[r] + period) ** 2 / 12.0
            out_speed[d] = run_speed[r]
        else:
            out_time[d] = 0.0
            out_var[d] = np.inf
            out_speed[d] = 0.0
        if out_v[d] > top:
            top = out_v[d]
    for d in range(n_demos):
        if top > -np.inf:
            out_v[d] -= top
        if out_v[d] < 2.0 * jump:
            out_v[d] = 2.0 * jump
    best = current  # only once every score is final: comparing with one not yet shifted broke ties
    for d in range(n_demos):
        if out_v[d] > out_v[best]:
            best = d
    runner = -1
    for d in range(n_demos):
        if d != best and (runner < 0 or out_v[d] > out_v[runner]):
            runner = d
    summary[0] = best
    summary[1] = runner
    summary[2] = nearest


def _summarize(v, near, current, summary):
    """``summary = [best track (ties keep current), runner-up (-1 if none), nearest distance]``."""
    best = current
    for d in range(len(v)):
        if v[d] > v[best]:
            best = d
    others = [d for d in range(len(v)) if d != best]
    summary[0] = best
    summary[1] = max(others, key=lambda d: (v[d], -d)) if others else -1
    summary[2] = float(np.min(near)) if len(near) else np.inf


_TRACK_KERNEL = jit(_track_kernel)


class TempoRegression:
    """The operator's rate as the weighted least-squares slope of demonstration time over wall time.

    Keeps the last ``size`` measurements ``(wall time, demonstration time,
    variance)``, and of those no more than ``span`` seconds of motion (each
    measurement stands for the ``duration`` of the update that made it; at least
    8 measurements stay): at the database's rate the two agree, and a slow leader
    stream, one update per tick, is fitted over the same time, not over ``size``
    of its ticks. A jump or switch starts afresh. Measurements come only where the
    leader's pose times the demonstration well, so in a dwell the slope from the
    last motion carries through unchanged.

    A standstill leaves the fit once the operator moves on: while the slope is
    below ``standstill_rate`` the operator stands still, and once the
    measurements made since the last such update cover ``resume`` seconds the
    slope is fitted to them alone. Otherwise the pause would hold the rate
    down for a whole ``span`` after it, and a dwell reached within that time
    would be gone through at the rate of the pause.

    Running sums make an update O(1); they are recomputed exactly once per
    ``size`` updates so rounding cannot build up.

    Parameters
    ----------
    size : int
        Most measurements in the fit (at least 8 are needed for a slope).
    span : float, optional
        Most seconds of motion in the fit (default: no limit but ``size``).
    standstill_rate : float, optional
        Demonstration seconds per second below which the operator stands still
        (default 0: never).
    resume : float, optional
        Seconds of measurements after a standstill that are fitted alone
        (default: never).
    """

    __slots__ = (
        "size", "span", "standstill_rate", "resume", "_x", "_y", "_w", "_d", "_rows", "_n", "_head", "_fit", "_moving",
        "_since", "_x0", "rate",
    )  # fmt: skip

    def __init__(self, size, span=math.inf, standstill_rate=0.0, resume=math.inf):
        self.size = max(int(size), _MIN_FIT)
        self.span = float(span)
        self.standstill_rate = float(standstill_rate)
        self.resume = float(resume)
        # the ring of measurements twice: as lists of Python floats, which an update reads (NumPy's scalar
        # indexing and arithmetic cost several times as much: 10.6 us an update, 3 us now), and as arrays
        # for the periodic recomputation of the sums (NumPy's own sums, as they always were)
        self._x = [0.0] * self.size
        self._y = [0.0] * self.size
        self._w = [0.0] * self.size
        self._d = [0.0] * self.size
        self._rows = tuple(np.zeros(self.size) for _ in range(4))  # x, y, w, d
        self.reset(0.0)

    @property
    def fitted(self):
        """bool: the rate is the slope of the measurements in the fit (there are the 8 a slope needs)."""
        return self._n >= _MIN_FIT

    @property
    def seconds(self):
        """float: seconds of motion the measurements in the fit stand for."""
        return self._fit[6]

    def reset(self, rate):
        """Forget every measurement; the rate is ``rate`` until there are enough."""
        self.restart()
        self.rate = float(rate)

    def restart(self):
        """Forget the measurements (the time jumped), keeping the rate."""
        self._n = 0
        self._head = 0
        self._since = 0
        # running sums over the newest measurements: all those in the fit, and those made since the
        # last standstill; each [w, w x, w y, w x x, w x y (x from _x0), count, seconds they stand for]
        self._fit = [0.0] * 7
        self._moving = [0.0] * 7
        self._x0 = None

    def update(self, wall, demo, variance, max_rate, duration=0.0):
        """Add a measurement (seconds, demonstration seconds, s^2) and refit the slope in ``[0, max_rate]``.

        ``duration`` is the wall time the measurement stands for (the update's time step), seconds.
        """
        if self._x0 is None:
            self._x0 = wall
        x, y, w = float(wall - self._x0), float(demo), 1.0 / float(variance)
        fit, moving = self._fit, self._moving
        if self._n == self.size:  # the oldest measurement leaves the fit
            self._drop_oldest()
        i = self._head
        self._x[i], self._y[i], self._w[i], self._d[i] = x, y, w, duration
        rx, ry, rw, rd = self._rows
        rx[i], ry[i], rw[i], rd[i] = x, y, w, duration
        for sums in (fit, moving):
            sums[0] += w
            sums[1] += w * x
            sums[2] += w * y
            sums[3] += w * x * x
            sums[4] += w * x * y
            sums[5] += 1.0
            sums[6] += duration
        self._head = (i + 1) % self.size
        self._n += 1
        while self._n > _MIN_FIT and fit[6] > self.span:  # more motion than the span: the oldest leave too
            self._drop_oldest()
        rate = _slope(fit) if self._n >= _MIN_FIT else None
        if rate is not None and rate < self.standstill_rate and self.standstill_rate > 0.0:
            moving[:] = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)  # standing still: the motion starts after this
        self._since += 1
        if self._since >= self.size:
            self._resum()
        if 8.0 <= moving[5] < self._n and moving[6] >= self.resume:
            since_standstill = _slope(moving)
            if since_standstill is not None:
                rate = since_standstill
        if rate is not None:
            self.rate = min(max(rate, 0.0), max_rate)

    def _drop_oldest(self):
        """Take the oldest measurement out of the fit (and of the motion since a standstill, if it is in it)."""
        i = (self._head - self._n) % self.size
        ox, oy, ow, od = self._x[i], self._y[i], self._w[i], self._d[i]
        sums_list = (self._fit, self._moving) if self._moving[5] >= self._n else (self._fit,)
        for sums in sums_list:
            sums[0] -= ow
            sums[1] -= ow * ox
            sums[2] -= ow * oy
            sums[3] -= ow * ox * ox
            sums[4] -= ow * ox * oy
            sums[5] -= 1.0
            sums[6] -= od
        self._n -= 1

    def _resum(self):
        n, size = self._n, self.size
        lo = (self._head - n) % size
        if lo + n <= size:
            keep = slice(lo, lo + n)
        else:  # the measurements wrap around the ring: both pieces, in storage order
            keep = np.r_[0 : lo + n - size, lo:size]
        x, y, w, d = (row[keep] for row in self._rows)
        k = n - int(self._moving[5])  # the motion since the standstill is the newest measurements
        self._fit[:] = _sums(x, y, w, d)  # in place: update holds the lists
        if k == 0:  # no standstill in the fit (the common case): the same sums
            self._moving[:] = self._fit
        else:
            self._moving[:] = _sums(x[k:], y[k:], w[k:], d[k:])
        self._since = 0


#: Fewest measurements a tempo slope is fitted to.
_MIN_FIT = 8


def _sums(x, y, w, d):
    """``[w, w x, w y, w x x, w x y, count, duration]`` summed over measurements."""
    return [float(w.sum()), float(w @ x), float(w @ y), float(w @ (x * x)), float(w @ (x * y)), float(len(x)),
            float(d.sum())]  # fmt: skip


def _slope(sums):
    """The weighted least-squares slope from running sums, or None where the wall times do not spread."""
    sw, sx, sy, sxx, sxy = sums[0], sums[1], sums[2], sums[3], sums[4]
    denominator = sw * sxx - sx * sx
    if denominator <= 1e-12 * sw * sw:
        return None
    return (sw * sxy - sx * sy) / denominator


#: Recognizer states.
WAITING, TRACKING, UNKNOWN = 0, 1, 2
STATUS_NAMES = ("waiting", "tracking", "unknown")


class Recognition:
    """The recognizer's current answer (one object, updated in place by :meth:`Recognizer.observe`).

    Attributes
    ----------
    status : int
        :data:`WAITING` (window not yet full), :data:`TRACKING`, or :data:`UNKNOWN`
        (the newest leader state is farther than ``unknown_distance`` from every
        demonstrated leader state the search kept; ``demo``, ``time`` and the tracks
        behind them then stand still, as through missing samples).
    updated : bool
        Whether the last observation produced a new answer (a new grid sample).
    demo : int
        Recognized demonstration (index into the model's labels).
    time : float
        ``t~``: seconds into that demonstration.
    phase : float
        Leader phase ``delta = t~ / tau_j`` in ``[0, 1]``.
    rate : float
        Estimated operator rate: demonstration seconds per second.
    distance : float
        Pose distance of the newest leader state to the nearest kept sample of the
        recognized demonstration (metres-equivalent): the confidence.
    nearest : float
        The same over every demonstration.
    runner_up : int
        The next-best demonstration (-1 with a single one); ``runner_up_time`` its time.
    margin : float
        Score by which the recognized demonstration leads the runner-up.
    switched, jumped : bool
        The recognized demonstration changed at this update / its time jumped
        (re-localized) rather than moved on.
    sequence : ndarray of int64, shape (w,)
        The leader sequence of the last search (last-level node ids).
    """

    __slots__ = (
        "status", "updated", "demo", "time", "phase", "rate", "distance", "nearest", "runner_up",
        "runner_up_time", "margin", "switched", "jumped", "sequence", "score", "updates",
    )  # fmt: skip

    def __init__(self, window):
        self.sequence = np.zeros(window, np.int64)
        self.clear()

    def clear(self):
        self.status = WAITING
        self.updated = False
        self.demo = 0
        self.time = 0.0
        self.phase = 0.0
        self.rate = 1.0
        self.distance = math.inf
        self.nearest = math.inf
        self.runner_up = -1
        self.runner_up_time = 0.0
        self.margin = math.inf
        self.switched = False
        self.jumped = False
        self.score = -math.inf
        self.updates = 0
        self.sequence[:] = -1

    @property
    def status_name(self):
        return STATUS_NAMES[self.status]


class Recognizer:
    """Online leader recognition: resampled window, hierarchical search, memory across windows.

    Every observation goes into the :class:`ObservationWindow`; whenever a new
    grid sample completes the window, the :class:`HierarchicalSearch` finds the
    last level's candidate nodes and the per-demonstration *tracks* move on.

    A track holds, for one demonstration, the time reached in it and a
    max-product score (a Viterbi recursion over (demonstration, time) whose
    candidates are the samples of the kept last-level nodes). A track moves
    forward by the operator's estimated rate, with a Gaussian cost for
    deviating from that prediction (``forward_spread`` ahead, the tighter
    ``backward_spread`` behind: the phase moves forward), or re-enters anywhere
    from the best track at the cost ``switch_cost``. With ``reentry_lead`` set,
    re-entries (and the continuations of tracks other than the recognized one,
    which a lost track's widened spread makes re-entries in all but name) land
    no further ahead than that past the recognized demonstration's phase or the
    track's own prediction (with what ``max_rate`` covers while the leader went
    unobserved; anywhere at the first answer): a constant offset of a few
    millimetres can gather the evidence for a re-entry within a fraction of a
    second (100-200 units per second while the leader holds still 2 mm off a
    shared handover pose), and only a bound on where it lands, not a price,
    keeps it from skipping the operator ahead. It is off by default because
    demonstrations of one task by different people differ in timing by more
    than any such lead (README, *Follower*). The recognized demonstration
    is the best track: it changes only when another one has gathered
    ``switch_cost`` more evidence, consecutive windows being linked through the
    tracks. Between demonstrations a track is charged its node's window score
    short of the best kept node's and ``distance_weight`` times the chosen
    sample's distance beyond the best match of any demonstration (where two
    demonstrations' leader paths coincide, a node mean can favour the one whose
    samples are farther from the leader), each counting little within
    ``repeatability`` (the score per window sample) while the leader is that
    near a demonstration: another operator of the same procedure is a
    millimetre or two off every demonstration, and where the demonstrations
    coincide that far their differences say nothing about which one is under
    way (a leader farther off goes its own way, and there every difference is
    evidence). The charge is weighted by the leader's motion
    (``evidence_speed``): a leader holding still repeats one observation, and
    seconds of it at a shared rest or handover pose must not add up. Inside a
    demonstration, sample distances within ``match_tolerance`` of the best count
    as equal, so in a demonstrated dwell, where the leader's pose cannot tell the
    time, the motion model advances the phase with elapsed time, at most to the
    end of the dwell, where the samples of the next motion no longer match a
    leader that has not moved. A constant offset of the leader's positions (a
    calibration error) is estimated from the recognized match's residual over
    ``leader_offset_time`` (:attr:`leader_offset`), and its part beyond
    ``leader_offset_deadband`` is taken off every observation
    (:attr:`applied_leader_offset`).

    Parameters
    ----------
    database : HierarchicalDatabase
    period : float
        The database's sample period, seconds.
    settings : RecognitionSettings, optional
    """

    def __init__(self, database, period, settings=None):
        self.settings = s = RecognitionSettings() if settings is None else settings
        self.database = db = database
        self.search = HierarchicalSearch(database, s)
        self.period = float(period)
        self.durations = np.ascontiguousarray(db.demo_durations, dtype=np.float64)
        self.n_demos = len(self.durations)
        self.observations = ObservationWindow(s.window, self.period, db.sample_state.shape[1], s.max_gap)
        self.result = Recognition(s.window)
        self.backend = self.search.backend
        n = self.n_demos
        self._t = np.zeros(n)
        self._blind = np.zeros(n)
        self._late = np.zeros(n)
        self._v = np.zeros(n)
        self._t_new = np.zeros(n)
        self._blind_new = np.zeros(n)
        self._late_new = np.zeros(n)
        self._v_new = np.zeros(n)
        self._near = np.zeros(n)
        self._limit = np.full(n, math.inf)  # no bound unless reentry_lead is set (then filled per update)
        self._own = np.zeros(n)
        self._lost = np.zeros(n, np.bool_)
        self._run = np.full(n, -1, np.int64)
        self._run_new = np.full(n, -1, np.int64)
        self._jumped = np.zeros(n, np.bool_)
        self._select = np.zeros(n)
        self._time = np.zeros(n)
        self._var = np.zeros(n)
        self._w_all = np.zeros(n)
        self._w_moving = np.zeros(n)
        # a run is at most a quarter of the match tolerance wide: finer than anything the tracks tell apart
        self.runs = runs = leader_runs(db, s.match_tolerance / 4.0)
        self._run_dist = np.zeros(len(runs["first"]))
        self._scratch = (np.zeros(n), np.zeros(n), np.zeros(n), self._run_dist)
        self._run_speed = runs["speed"]
        self._run_state, self._run_next, self._run_prev = runs["state"], runs["next"], runs["prev"]
        self._run_lo, self._run_hi = runs["lo"], runs["hi"]
        self._tempo = TempoRegression(
            int(round(s.tempo_window / self.period)), s.tempo_window, s.tempo_standstill, s.tempo_resume
        )
        # the slow motion since the last faster measurement, fitted over a longer window (each measurement
        # is less precise); it sets the rate once it covers SLOW_TAKEOVER tempo windows
        self._slow = TempoRegression(int(round(SLOW_SPAN * s.tempo_window / self.period)), SLOW_SPAN * s.tempo_window)
        # ... and over its latest tempo_window alone: a standstill shows there at once, not 2 s later
        self._slow_recent = TempoRegression(int(round(s.tempo_window / self.period)), s.tempo_window)
        self._speed = np.zeros(n)
        self._args = (
            runs["node_start"], runs["node_stop"], runs["state"], runs["demo"], runs["lo"], runs["hi"], runs["speed"],
            runs["next"], runs["prev"],
        )  # fmt: skip
        self._geometry = (db.n_arms, db.position_weight, db.orientation_weight, s.distance_weight)
        # the leader is timed where the demonstrated leader moves at least this fast (m/s)
        self._measure_speed = s.tempo_speed if s.tempo_slow_speed == 0.0 else min(s.tempo_slow_speed, s.tempo_speed)
        # between demonstrations differences count little up to the repeatability (at least the match tolerance)
        between = max(s.repeatability, s.match_tolerance)
        self._params = (
            self.period, s.forward_spread, s.backward_spread, s.tempo_uncertainty, -s.switch_cost, s.match_tolerance,
            between, s.distance_weight * s.window * s.repeatability, _TIMING_HORIZON, s.tempo_speed,
            self._measure_speed,
        )  # fmt: skip
        self._summary = np.zeros(3)
        # the leader's estimated position offset per arm (leader_offset_time), and the part of it taken off
        # the observations (beyond leader_offset_deadband): Python floats, updated at every answer
        self._offset = [[0.0, 0.0, 0.0] for _ in range(db.n_arms)]
        self._applied_offset = [[0.0, 0.0, 0.0] for _ in range(db.n_arms)]
        self._offset_applied = False  # any arm's applied offset non-zero: the window is corrected
        # the leader's pose smoothed over EVIDENCE_SMOOTHING, whose motion weighs the evidence between demos
        self._smoothed_leader = [0.0] * db.sample_state.shape[1]  # Python floats: read and written per answer
        self.reset()
        if self.backend == "numba":
            self._warm_up()

    def _warm_up(self):
        """Run the compiled kernels once (compilation happens here, never on the control path)."""
        for row in self.database.sample_state[: 2 * self.settings.window]:
            self.observe(self.observations.last_time + self.period if self.observations.count else 0.0, row)
        self.reset()

    @property
    def track_times(self):
        """ndarray, shape (J,): each demonstration's track, seconds into it (a copy; unclamped)."""
        return self._t.copy()

    def restart_stream(self, t):
        """The leader stream starts again at ``t``, its clock set back (a new trial from ``t = 0``, say).

        As after a drop-out longer than ``max_gap``: the observation window starts
        afresh at the next observation, the tracks and the tempo are kept (the
        memory of the task: the new trial is recognized from where the leader is).
        """
        self.observations.set_back(t)

    def reset(self):
        """Forget the leader's history: tracks back at the start of every demonstration."""
        self.observations.reset()
        self.result.clear()
        self._t[:] = 0.0
        self._blind[:] = 0.0
        self._late[:] = 0.0
        self._run[:] = -1
        self._v[:] = 0.0
        self._rate = self.settings.initial_rate
        self._tempo.reset(self._rate)
        self._slow.reset(0.0)
        self._slow_recent.reset(0.0)
        self._clock = 0.0
        self._demo = 0
        self._last_grid = -math.inf
        for offset in (*self._offset, *self._applied_offset):
            offset[:] = (0.0, 0.0, 0.0)
        self._offset_applied = False
        self._smoothed_leader[0] = math.nan  # set from the first answer's pose

    def observe(self, t, state):
        """Take one leader observation and update the answer.

        Parameters
        ----------
        t : float
            Time stamp, seconds.
        state : ndarray, shape (7 L,)
            Leader state; a non-finite entry or a quaternion off unit by more than
            :data:`~coarm.demonstrations.UNIT_TOLERANCE` makes it a missing sample.

        Returns
        -------
        Recognition
            ``self.result``, updated in place.
        """
        r = self.result
        new = self.observations.push(t, state)
        r.updated = False
        if new == 0 or not self.observations.ready:
            return r
        obs = self.observations
        dt = obs.grid_elapsed - self._last_grid if self._last_grid > -math.inf else self.period
        step = min(dt, self.settings.max_gap)
        window = obs.window()  # refilled from the ring at every call: ours to correct in place
        estimate = self.settings.leader_offset_time > 0.0
        if self._offset_applied:
            for a, applied in enumerate(self._applied_offset):
                window[:, POSE_SIZE * a : POSE_SIZE * a + 3] -= applied
        if self._update(window, step, dt):
            self._last_grid = obs.grid_elapsed
            if estimate:
                self._estimate_offset(window[-1], step)
        return r

    @property
    def leader_offset(self):
        """ndarray, shape (L, 3): the estimated offset of each leader arm's position, m (a copy).

        Zero with ``leader_offset_time`` 0, and after :meth:`reset`.
        """
        return np.array(self._offset)

    @property
    def applied_leader_offset(self):
        """ndarray, shape (L, 3): the part of :attr:`leader_offset` taken off the observations, m (a copy).

        The estimate shortened by ``leader_offset_deadband`` (zero within it).
        """
        return np.array(self._applied_offset)

    def _estimate_offset(self, y, dt):
        """Move the leader offset towards the recognized match's residual (``leader_offset_time``).

        The residual of the observed pose (``y`` is corrected: the applied
        offset is added back) less the estimate, to the state of the recognized
        track's run, is what the estimate has not yet taken up; an exponential
        average of it over ``leader_offset_time`` seconds converges on a
        constant offset across the leader's path (along the path an offset
        reads as a timing error, so it shows where the path turns) and averages
        the sensor noise away. Where the demonstrated leader moves, only the
        residual's part across the path counts (along it, the residual is a
        track a little behind or ahead); in a dwell all of it. Each residual
        counts at most ``match_tolerance`` long (a robust average: beyond it a
        residual is as likely a track lagging a leader that resumes), so the
        estimate moves at most ``match_tolerance`` per ``leader_offset_time``. Not after a switch or
        jump (the match may be the old one's), nor past ``leader_offset_max``:
        a leader that wanders off the demonstrations must still become unknown.
        Only the estimate's part beyond ``leader_offset_deadband`` is taken off
        the observations: a leader retracing a demonstration without any offset
        reads as a tenth to a few tenths of a millimetre of it (its own spread
        about the path), and taking that off changes matches for nothing.
        """
        s = self.settings
        r = self.result
        run = self._run[r.demo]
        if run < 0 or r.switched or r.jumped:
            return
        # on Python floats, three coordinates at a time: every step here is cheaper than a NumPy call.
        # Where the demonstrated leader moves, a residual along the path is a timing error (a track a little
        # behind or ahead), not offset: only its part across the path, whose direction the run's neighbours
        # in time give, counts; in a dwell every sample is the one pose, and the whole residual counts
        states = self._run_state
        moving = self._run_speed[run] >= self._measure_speed
        after, before = self._run_next[run], self._run_prev[run]
        here = states[run].tolist()
        ahead = states[after].tolist() if after >= 0 else here
        behind = states[before].tolist() if before >= 0 else here
        seen = y.tolist()
        gain = min(dt / s.leader_offset_time, 1.0)
        tol, bound, dead = s.match_tolerance, s.leader_offset_max, s.leader_offset_deadband
        applied_any = False
        for a, (est, used) in enumerate(zip(self._offset, self._applied_offset)):
            o = POSE_SIZE * a
            ex, ey, ez = est
            rx = seen[o] - here[o] + used[0] - ex
            ry = seen[o + 1] - here[o + 1] + used[1] - ey
            rz = seen[o + 2] - here[o + 2] + used[2] - ez
            tx, ty, tz = ahead[o] - behind[o], ahead[o + 1] - behind[o + 1], ahead[o + 2] - behind[o + 2]
            length2 = tx * tx + ty * ty + tz * tz
            if moving and length2 > 0.0:
                along = (rx * tx + ry * ty + rz * tz) / length2
                rx, ry, rz = rx - along * tx, ry - along * ty, rz - along * tz
            # a residual beyond the match tolerance is as likely a timing error (a track lagging a leader
            # that resumes) as offset: it counts as the tolerance, in its direction (a robust average)
            size = math.sqrt(rx * rx + ry * ry + rz * rz)
            k = gain * (tol / size if size > tol else 1.0)
            ex, ey, ez = ex + k * rx, ey + k * ry, ez + k * rz
            norm = math.sqrt(ex * ex + ey * ey + ez * ez)
            if norm > bound:
                f = bound / norm
                ex, ey, ez, norm = ex * f, ey * f, ez * f, bound
            est[0], est[1], est[2] = ex, ey, ez
            # the deadband shortens the estimate, continuously: no step in the correction as it crosses it
            keep = (norm - dead) / norm if norm > dead else 0.0
            used[0], used[1], used[2] = ex * keep, ey * keep, ez * keep
            applied_any = applied_any or keep > 0.0
        self._offset_applied = applied_any

    def _evidence(self, y, dt):
        """How much this answer counts as evidence between demonstrations, 0-1: the leader's motion.

        A leader that holds still shows the same pose answer after answer: one
        observation, not one per answer, so a few millimetres' difference between
        demonstrations at a shared rest or handover pose must not add up with
        time. The weight is the motion of the leader's pose smoothed over
        :data:`EVIDENCE_SMOOTHING` (positions, and rotations at the database's
        orientation weight), per ``evidence_speed * dt``, at most 1.
        """
        p = self._smoothed_leader
        if math.isnan(p[0]):
            p[:] = y.tolist()
            return 0.0
        if dt <= 0.0:
            return 0.0
        y = y.tolist()  # a handful of numbers: on Python floats every step is cheaper than NumPy indexing
        alpha = min(dt / EVIDENCE_SMOOTHING, 1.0)
        n_arms, wp, wq, _ = self._geometry  # the database's arms and pose weights, read once at load
        moved = 0.0
        for a in range(n_arms):
            o = POSE_SIZE * a
            dx, dy, dz = alpha * (y[o] - p[o]), alpha * (y[o + 1] - p[o + 1]), alpha * (y[o + 2] - p[o + 2])
            p[o] += dx
            p[o + 1] += dy
            p[o + 2] += dz
            # the quaternion on the smoothed one's side (q and -q are one rotation)
            dot = y[o + 3] * p[o + 3] + y[o + 4] * p[o + 4] + y[o + 5] * p[o + 5] + y[o + 6] * p[o + 6]
            sign = 1.0 if dot >= 0.0 else -1.0
            turned = 0.0
            for c in range(o + 3, o + 7):
                dq = alpha * (sign * y[c] - p[c])
                p[c] += dq
                turned += dq * dq
            # a small change dq of a unit quaternion turns it by about 2 |dq|
            moved += wp * math.sqrt(dx * dx + dy * dy + dz * dz) + wq * 2.0 * math.sqrt(turned)
        return min(moved / (self.settings.evidence_speed * dt), 1.0)

    def _reentry_limit(self, dt, elapsed):
        """Fill ``self._limit``: per demonstration, the latest time a track may land at (seconds into it).

        The later of the recognized demonstration's predicted phase, in each demonstration's own
        time, and the track's own prediction (or the end of the dwell it is in) where it is not
        lost; plus ``reentry_lead``, plus what ``max_rate`` covers in the time the leader went
        unobserved (unknown or missing beyond one update). Before the first answer there is no
        track to be ahead of, and with ``reentry_lead`` 0 there is no bound: anywhere.
        """
        s = self.settings
        if s.reentry_lead == 0.0:
            return  # no bound: the limit holds inf from construction
        if self.result.updates == 0:
            self._limit.fill(math.inf)
            return
        j = self._demo
        step = self._rate * dt
        lead = s.reentry_lead + max(elapsed - dt, 0.0) * s.max_rate
        np.multiply(self.durations, (self._t[j] + step) / self.durations[j], out=self._limit)
        # a track still alive (above the floor lost tracks wait at) keeps its own pace: demonstrations of
        # one task differ in timing by more than the lead, and a track held to another's phase would lose
        # the evidence that lets it take over
        np.maximum(self._t, self._late, out=self._own)  # up to the end of the dwell it is in, as it may move
        self._own += step
        np.copyto(self._own, -math.inf, where=np.less_equal(self._v, -2.0 * s.switch_cost, out=self._lost))
        np.maximum(self._limit, self._own, out=self._limit)
        self._limit += lead

    def _restart_tempo(self, *fits):
        """Forget the measurements of ``fits`` and of the slow-motion fits (the rates stay)."""
        for fit in (*fits, self._slow, self._slow_recent):
            fit.restart()

    def _measure_tempo(self, best, dt):
        """Fit what the leader's pose says about the time, whatever the prior, into the tempo.

        Precise where the demonstrated leader moves, nothing inside a dwell
        (whose samples all look alike).
        """
        s = self.settings
        wall, demo, variance = self._clock, self._time[best], self._var[best]
        if self._speed[best] >= s.tempo_speed:
            self._tempo.update(wall, demo, variance, s.max_rate, dt)
            self._restart_tempo()
            return
        # slower motion times the operator less precisely per sample, and near a dwell noise biases it
        # towards the dwell: it counts only where it goes on for a while with nothing faster (a slow
        # manipulation, not the slow end of a reach) and shows motion, then it sets the rate and the fast
        # fit's measurements, from before, go
        slow, recent = self._slow, self._slow_recent
        recent.update(wall, demo, variance, s.max_rate, dt)
        if recent.fitted and recent.rate < SLOW_MIN_RATE:
            # a standstill: the slow motion is timed from where it ends (its zeros held in a fit four times
            # as long had set a quarter of the rate after a 2 s pause in slow motion, and it stuck through
            # the slow stretch that followed: 11 mm p95 on knot tying)
            slow.restart()
            return
        slow.update(wall, demo, variance, s.max_rate, dt)
        if slow.fitted and slow.seconds >= SLOW_TAKEOVER * s.tempo_window and slow.rate >= SLOW_MIN_RATE:
            self._tempo.reset(slow.rate)

    def _update(self, window, dt, elapsed):
        s = self.settings
        res = self.search._search(window)  # the window is ours: finite, of the right shape
        y = window[-1]
        outputs = (
            self._t_new, self._blind_new, self._late_new, self._v_new, self._near, self._run_new, self._jumped,
            self._time, self._var, self._speed, self._summary,
        )  # fmt: skip
        self._reentry_limit(dt, elapsed)
        tracks = (
            self._t, self._blind, self._late, self._run, self._v, self._rate, dt, self._evidence(y, dt), self._limit,
        )  # fmt: skip
        if self.backend == "numba":
            _TRACK_KERNEL(
                res.kept, res.kept_scores, len(res.kept), *self._args, y, *self._geometry, *tracks, *self._params,
                self._demo, *outputs, *self._scratch,
            )  # fmt: skip
        else:
            _track_reference(
                res.kept, res.kept_scores, *self._args, y, *self._geometry, *tracks, *self._params, self._demo,
                *outputs,
            )  # fmt: skip
        r = self.result
        nearest = float(self._summary[2])
        if nearest > s.unknown_distance and r.updates > 0:
            # far from every demonstration the pose is no evidence about which one is under way or
            # when: keep the tracks and the tempo as they were, as through missing samples, so the
            # memory of the task survives (the tracks move on from there when the leader is back)
            r.updated = True
            r.status = UNKNOWN
            r.distance = float(self._near[self._demo])
            r.nearest = nearest
            r.sequence[:] = res.sequence
            r.score = res.score
            return False
        # the new tracks become the current ones (swap buffers rather than copy)
        self._t, self._t_new = self._t_new, self._t
        self._blind, self._blind_new = self._blind_new, self._blind
        self._late, self._late_new = self._late_new, self._late
        self._run, self._run_new = self._run_new, self._run
        self._v, self._v_new = self._v_new, self._v
        best, runner = int(self._summary[0]), int(self._summary[1])
        r.switched = best != self._demo and r.updates > 0
        r.jumped = bool(self._jumped[best])
        # the tempo is demonstration seconds per wall second: its clock runs unclamped across gaps
        self._clock += elapsed
        if r.switched or r.jumped or self._run[best] < 0:
            self._restart_tempo(self._tempo)
        elif self._var[best] < math.inf:
            self._measure_tempo(best, dt)
        self._rate = self._tempo.rate
        self._demo = best
        tau = float(self.durations[best])
        t = float(self._t[best])
        r.updated = True
        r.updates += 1
        r.demo = best
        r.time = t if 0.0 <= t <= tau else min(max(t, 0.0), tau)
        r.phase = r.time / tau
        r.rate = self._rate
        r.distance = float(self._near[best])
        r.nearest = nearest
        r.runner_up = runner
        if runner >= 0:
            r.runner_up_time = float(self._t[runner])
            r.margin = float(self._v[best] - self._v[runner])
        else:
            r.runner_up_time, r.margin = 0.0, math.inf
        r.sequence[:] = res.sequence
        r.score = res.score
        r.status = TRACKING if nearest <= s.unknown_distance else UNKNOWN
        return True
