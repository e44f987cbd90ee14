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
level, whose nodes are the answer, uses the plain ``cutoff``.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np
import scipy.sparse

from ._settings import SettingsBase, setting
from .compiled import BACKENDS, jit, resolve_backend
from .errors import InputError
from .geometry import POSE_SIZE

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
    all windows measured (``coarm.bench.pruning_survival``). ``max_kept`` 32
    bounds the work per level (at most 64 considered nodes) so that latency has
    a ceiling on dense databases (many overlapping demonstrations); at paper
    scale it rarely binds.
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
    max_kept: int = setting(32, "most nodes kept per level, best first (0: no cap)", unit="nodes", low=0)
    search: str = setting(
        "hierarchical",
        "max-marginal passes, or the paper's enumeration of all sequences",
        choices=("hierarchical", "bruteforce"),
    )
    backend: str = setting("auto", "kernel of the hierarchical search", choices=BACKENDS)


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
        out = scipy.sparse.csr_matrix((zeta, db.transition_indices, db.transition_indptr), shape=(n, n))
        self._zeta = out
        inc = out.T.tocsr()
        inc.sort_indices()
        self._out_ptr = np.ascontiguousarray(out.indptr, dtype=np.int64)
        self._out_idx = np.ascontiguousarray(out.indices, dtype=np.int64)
        self._out_z = np.ascontiguousarray(out.data, dtype=np.float64)
        self._in_ptr = np.ascontiguousarray(inc.indptr, dtype=np.int64)
        self._in_idx = np.ascontiguousarray(inc.indices, dtype=np.int64)
        self._in_z = np.ascontiguousarray(inc.data, dtype=np.float64)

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
            self.search(
                self.database.sample_state[: self.window]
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
        window = self._check_window(window)
        if self.settings.search == "bruteforce":
            return self._search_reference(window, bruteforce=True)
        if self.backend == "numpy":
            return self._search_reference(window, bruteforce=False)
        window = np.ascontiguousarray(window)
        best, n_kept = _KERNEL(
            window, self._means, self._n_arms, self._wp, self._wq, self.settings.distance_weight, self._z0,
            self._out_ptr, self._out_idx, self._out_z, self._in_ptr, self._in_idx, self._in_z,
            self._offsets, self._first_child, self._child_count, self.margins, self.first_level,
            self.settings.max_kept, SLACK,
            self._cons, self._next, self._pos, self._E, self._F, self._B, self._back, self._M, self._order,
            self._seq, self._kept_all, self._kept_count, self._last_scores,
        )  # fmt: skip
        total = int(self._kept_count.sum())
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
    def _emissions(self, window, nodes):
        """``-K_d d(y_i, mean(v))`` for every window sample and node: shape (w, n)."""
        x = window[:, None, :].reshape(len(window), 1, self._n_arms, POSE_SIZE)
        y = self._means[nodes][None].reshape(1, len(nodes), self._n_arms, POSE_SIZE)
        dp = np.sqrt(np.sum((x[..., :3] - y[..., :3]) ** 2, axis=-1))
        dq = 2.0 * np.arccos(np.minimum(np.abs(np.sum(x[..., 3:] * y[..., 3:], axis=-1)), 1.0))
        return -self.settings.distance_weight * np.sum(self._wp * dp + self._wq * dq, axis=-1)

    def _search_reference(self, window, bruteforce):
        db = self.database
        s = self.settings
        nodes = np.arange(db.level_offsets[self.first_level - 1], db.level_offsets[self.first_level])
        kept_levels = [np.zeros(0, np.int64)] * (self.first_level - 1)
        for level in range(self.first_level, db.n_levels + 1):
            emit = self._emissions(window, nodes)
            sub = self._zeta[nodes][:, nodes].tocoo()
            edges = (sub.row.astype(np.int64), sub.col.astype(np.int64), sub.data)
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
    the median node radius of level ``l``; ``cutoff`` on the last level.

    Returns
    -------
    ndarray, shape (n_levels,)
    """
    off = database.level_offsets
    radius = np.array([np.median(database.node_radius[off[i] : off[i + 1]]) for i in range(len(off) - 1)])
    margins = settings.cutoff + settings.allowance * settings.distance_weight * settings.window * radius
    margins[-1] = settings.cutoff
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
            return best, nk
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
