"""Statistical generalization between demonstrations: a follower that blends several of them.

The paper's Discussion proposes interpolating between encoded demonstrations
instead of replaying the one recognized. Replaying one demonstration reproduces
that demonstrator's follower motion; when the operator is not one of the
demonstrators (another surgeon, another hand), no single demonstration is
right, and across surgeons the best predictor of the follower is an average of
several demonstrations, each taken at the point of *its own* timeline that
matches what the operator has done so far.

Two parts:

* :class:`DemonstrationAligner` aligns the leader's history with every
  demonstration's leader path at once, online: per demonstration an open-end
  dynamic time warping (DTW) column, updated with every new resampled leader
  sample inside a band of ``horizon`` demonstration seconds around the
  previous best match. It gives, per demonstration ``j``, the time ``t_j``
  reached in it, the alignment cost ``c_j`` (mean pose distance along the best
  warping path, metres-equivalent: the recognition score), and the operator's
  tempo ``r_j`` relative to it (demo seconds per second).
* :class:`BlendFollower` runs one DMP per blended demonstration, each at its
  own progress, kept in step with its ``t_j`` by the paper's speed law (with
  the tempo fed forward), and commands their weighted mean. Weights are
  ``exp(-(c_j - c_min) / (blend_ratio c_min))`` over the ``blend_demos``
  best-aligned demonstrations, relative to how well the best one matches (an
  operator who replays a demonstration gets that one), low-passed over
  ``blend_smoothing`` seconds, so that the blend changes smoothly. A
  demonstration entering the blend starts its DMP at its aligned point with
  weight zero: nothing jumps.

The hierarchical database's recognizer still runs beside it: it decides when
the leader is far from every demonstration (the follower holds) and reports
the recognized demonstration. It is selected with the follower setting
``generalization="blend"`` (``model.follower(generalization="blend")``).
"""

from __future__ import annotations

import math

import numpy as np

from .compiled import jit, resolve_backend
from .dmp import DMPIntegrator
from .follower import (
    FOLLOWING,
    NU_HALTED,
    STARTING,
    Follower,
    catch_up_limit,
    speed_factor,
)
from .geometry import POSE_SIZE, pose_distance
from .recognition import UNKNOWN

#: Blend weights below this (with no target weight) drop their demonstration from the blend.
_DROP_WEIGHT = 1e-4


def demonstration_leader_paths(database):
    """Every demonstration's leader samples in time order, from the database's sorted arrays.

    Parameters
    ----------
    database : HierarchicalDatabase

    Returns
    -------
    states : ndarray, shape (m, 7 L)
        Demonstration after demonstration, each in time order.
    elapsed : ndarray, shape (m,)
        Seconds since the start of its demonstration.
    offsets : ndarray of int64, shape (J + 1,)
        Demonstration ``j`` is rows ``offsets[j]:offsets[j + 1]``.
    """
    order = np.lexsort((database.sample_elapsed, database.sample_demo))
    demo = database.sample_demo[order]
    offsets = np.concatenate([[0], np.cumsum(np.bincount(demo, minlength=database.n_demos))]).astype(np.int64)
    return (
        np.ascontiguousarray(database.sample_state[order], dtype=np.float64),
        np.ascontiguousarray(database.sample_elapsed[order], dtype=np.float64),
        offsets,
    )


def _align_numpy(y, states, offsets, n_arms, wp, wq, cost, lo, hi, best, n_obs, band, max_step, penalty, pref,
                 out_cost, out_local, open_begin=False):  # fmt: skip
    """One DTW column update for every demonstration (NumPy reference of :func:`_band_geometry` and :func:`_align_dp`).

    ``cost[offsets[j] + m]`` holds, over demonstration ``j``'s current band
    ``[lo_j, hi_j)``, the cumulative cost ``D(m)`` of the best warping path from
    both starts to the newest observation matched with sample ``m``. Every
    observation is matched once; between two observations the demonstration
    advances ``k = 0 .. max_step`` samples, at the cost ``penalty |k - pref_j|``
    (``pref_j``: the step the operator's tempo predicts; a change of tempo costs
    a little, so that where the demonstrated leader dwells the match advances
    at the operator's tempo, and waits at the end of the dwell):

        D_new(m) = d(y, x_m) + min_k D_old(m - k) + penalty |k - pref_j|

    The new band is ``band`` samples either side of the previous best end
    (the first observation matches the start). With ``open_begin`` (after a
    drop-out of the stream) a path may go on from its best end so far to any
    cell of the band: ``D_new(m) = d(y, x_m) + min D_old``, the history's cost kept. ``out_cost`` is the best
    ``D / (n_obs + 1)`` (mean distance per observation), ``out_local`` the
    distance of the newest observation at the best end.
    """
    for j in range(len(offsets) - 1):
        start, n_j = int(offsets[j]), int(offsets[j + 1] - offsets[j])
        if n_obs == 0 and not open_begin:
            new_lo, new_hi = 0, 1
        else:
            new_lo, new_hi = max(0, int(best[j]) - band), min(n_j, int(best[j]) + band + 1)
        m = np.arange(new_lo, new_hi)
        c = pose_distance(states[start + m], y, wp, wq)
        if n_obs == 0:
            d = c.copy()
        elif open_begin:
            d = c + out_cost[j] * n_obs  # the best path so far, continued from anywhere in the band
        else:
            old = np.full(n_j + max_step, np.inf)  # old[max_step + i] = D_old(i)
            old[max_step + lo[j] : max_step + hi[j]] = cost[start + lo[j] : start + hi[j]]
            pred = np.full(len(m), np.inf)
            for k in range(max_step + 1):
                pred = np.minimum(pred, old[max_step + m - k] + penalty * abs(k - pref[j]))
            d = c + pred
        cost[start + new_lo : start + new_hi] = d
        i = int(np.argmin(d))
        lo[j], hi[j], best[j] = new_lo, new_hi, new_lo + i
        out_cost[j] = d[i] / (n_obs + 1.0)
        out_local[j] = c[i]


def _band_geometry(y, states, offsets, n_arms, wp, best, n_obs, band, new_lo, new_hi, cell_start, position,
                   cosine, open_begin):  # fmt: skip
    """The new bands and, for every cell of them, the pose distance's parts before its arc cosines (compiled).

    Demonstration ``j``'s band is ``[new_lo_j, new_hi_j)``, its cells from
    ``cell_start[j]`` of the flat scratch arrays: ``position[c, a]`` arm ``a``'s
    weighted position distance, ``cosine[c, a]`` its ``min(|q_x . q_y|, 1)``.
    The arc cosines are left to NumPy, whose SIMD ``arccos`` (where the CPU
    has it) is several times faster than a libm call per cell, and agrees with
    it to one unit in the last place; see :func:`_align_dp`.
    """
    c0 = 0
    for j in range(offsets.shape[0] - 1):
        start = offsets[j]
        n_j = offsets[j + 1] - start
        if n_obs == 0 and not open_begin:
            lo = 0
            hi = 1
        else:
            lo = max(0, best[j] - band)
            hi = min(n_j, best[j] + band + 1)
        new_lo[j] = lo
        new_hi[j] = hi
        cell_start[j] = c0
        for m in range(lo, hi):
            r = start + m
            for a in range(n_arms):
                o = POSE_SIZE * a
                dx = states[r, o] - y[o]
                dy = states[r, o + 1] - y[o + 1]
                dz = states[r, o + 2] - y[o + 2]
                position[c0, a] = wp * math.sqrt(dx * dx + dy * dy + dz * dz)
                dot = abs(
                    states[r, o + 3] * y[o + 3] + states[r, o + 4] * y[o + 4]
                    + states[r, o + 5] * y[o + 5] + states[r, o + 6] * y[o + 6]
                )  # fmt: skip
                cosine[c0, a] = min(dot, 1.0)
            c0 += 1
    cell_start[offsets.shape[0] - 1] = c0


def _align_dp(offsets, n_arms, wq, cost, lo, hi, best, n_obs, max_step, penalty, pref, new_lo, new_hi, cell_start,
              position, angle, step_cost, out_cost, out_local, open_begin):  # fmt: skip
    """One DTW column update for every demonstration, as loops (compiled with numba).

    The loop form of :func:`_align_numpy` over the cells :func:`_band_geometry`
    laid out, ``angle[c, a]`` being the arc cosine of its ``cosine``: the
    cell's pose distance is the sum over arms of ``position[c, a] + wq * 2
    angle[c, a]``, in the order :func:`~coarm.geometry.pose_distance` sums
    it. Cells outside the previous band are set to ``inf`` first, so the
    inner loop has no range tests; cells are visited from the top of the band
    down, so each reads the previous column below it before it is
    overwritten: no second buffer.
    """
    for j in range(offsets.shape[0] - 1):
        start = offsets[j]
        lo_j = new_lo[j]
        hi_j = new_hi[j]
        history = out_cost[j] * n_obs if open_begin and n_obs > 0 else 0.0  # the best cost so far (open begin)
        if n_obs > 0 and not open_begin:
            # cells outside the previous band are unreachable: inf, so the inner loop needs no range tests
            for i in range(max(lo_j - max_step, 0), min(lo[j], hi_j)):
                cost[start + i] = np.inf
            for i in range(max(hi[j], lo_j - max_step, 0), hi_j):
                cost[start + i] = np.inf
            for k in range(max_step + 1):
                step_cost[k] = penalty * abs(k - pref[j])
        top = np.inf
        arg = lo_j
        arg_local = np.inf
        for m in range(hi_j - 1, lo_j - 1, -1):
            cell = cell_start[j] + m - lo_j
            c = 0.0
            for a in range(n_arms):
                c += position[cell, a] + wq * 2.0 * angle[cell, a]
            if n_obs == 0:
                v = c
            elif open_begin:
                v = c + history
            else:
                pred = np.inf
                for k in range(min(max_step, m) + 1):
                    pred = min(pred, cost[start + m - k] + step_cost[k])
                v = c + pred
            cost[start + m] = v
            # ties go to the earlier sample, as in the NumPy reference (cells are visited downward)
            if v <= top:
                top = v
                arg = m
                arg_local = c
        lo[j] = lo_j
        hi[j] = hi_j
        best[j] = arg
        out_cost[j] = top / (n_obs + 1.0)
        out_local[j] = arg_local


_BAND_KERNEL = jit(_band_geometry)
_DP_KERNEL = jit(_align_dp)


#: Seconds of matched times the tempo is fitted to (least squares): long enough to average the
#: jitter of single matches (a sample or two, more under sensor noise), short against a change of pace.
ALIGNMENT_TEMPO_WINDOW = 1.0
#: Cost of a change of tempo, per observation (metres-equivalent): far below any pose distance
#: that tells motions apart, above the differences between the samples of a dwell.
TEMPO_PENALTY = 1e-4


class DemonstrationAligner:
    """Online alignment of the leader's history with every demonstration's leader path (banded open-end DTW).

    The alignment starts at the start of every demonstration (the execution
    starts with the task) and may end anywhere: after each new leader sample it
    reports, per demonstration, the time of the best end of a warping path from
    both starts to the newest leader sample. Between two samples a path advances
    0 to ``ceil(max_rate)`` demonstration samples (the operator may go up to
    ``max_rate`` times the demonstrated speed, or stop), paying
    ``tempo_penalty`` per sample off the step that the measured tempo predicts
    (a fractional tempo is spread over the updates, as a line is drawn on a
    pixel grid); where the demonstrated leader dwells and its pose cannot tell
    the time, the match therefore moves on at the operator's tempo, to the end
    of the dwell, and waits there for the leader to move on. The band keeps the
    work per update at ``J (2 horizon / period + 1)`` pose distances.

    Parameters
    ----------
    database : HierarchicalDatabase
    period : float
        Seconds between the leader samples given to :meth:`update` (the database's sample period).
    horizon : float
        Band half-width, demonstration seconds: how far the best end may move per update.
    tempo_window : float
        Seconds over which the tempo is measured (least-squares slope of the matched times).
    max_rate : float
        Largest tempo believed, demo seconds per second.
    memory : float
        Time constant of :attr:`recent`, seconds.
    tempo_penalty : float
        Metres-equivalent per sample.
    backend : str
        ``"auto"``, ``"numpy"`` or ``"numba"``.

    Attributes
    ----------
    time : ndarray, shape (J,)
        Seconds into each demonstration at the best match of the newest sample.
    cost : ndarray, shape (J,)
        Mean pose distance per observation along each best path (metres-equivalent);
        ``inf`` before the first update.
    recent : ndarray, shape (J,)
        The distance of the newest observation at the best end, low-passed over ``memory`` seconds.
    tempo : ndarray, shape (J,)
        Demonstration seconds travelled per second over the last ``tempo_window``, in ``[0, max_rate]``.
    updates : int
    """

    def __init__(self, database, period, horizon=10.0, tempo_window=ALIGNMENT_TEMPO_WINDOW, max_rate=4.0, memory=2.0,
                 tempo_penalty=TEMPO_PENALTY, backend="auto"):  # fmt: skip
        self.states, self.elapsed, self.offsets = demonstration_leader_paths(database)
        self.n_demos = len(self.offsets) - 1
        self.period = float(period)
        self.band = max(int(round(float(horizon) / self.period)), 1)
        self.max_rate = float(max_rate)
        self.max_step = max(int(math.ceil(self.max_rate)), 1)
        self.penalty = float(tempo_penalty)
        self.memory = float(memory)
        self.backend = resolve_backend(backend)
        self._geometry = (database.n_arms, float(database.position_weight), float(database.orientation_weight))
        n = self.n_demos
        self._cost = np.full(len(self.states), np.inf)
        self._lo = np.zeros(n, np.int64)
        self._hi = np.zeros(n, np.int64)
        self._best = np.zeros(n, np.int64)
        self._pref = np.zeros(n, np.int64)
        self._travel = np.zeros(n)
        self.cost = np.full(n, np.inf)
        self.local = np.full(n, np.inf)
        self.recent = np.full(n, np.inf)
        self.time = np.zeros(n)
        self.tempo = np.zeros(n)
        self._scratch = np.zeros(n)
        # the compiled path's flat scratch: every cell of every band (at most 2 band + 1 per demonstration)
        cells = int(np.minimum(np.diff(self.offsets), 2 * self.band + 1).sum())
        n_arms = database.n_arms
        self._new_lo = np.zeros(n, np.int64)
        self._new_hi = np.zeros(n, np.int64)
        self._cell_start = np.zeros(n + 1, np.int64)
        self._position = np.zeros((cells, n_arms))
        self._cosine = np.ones((cells, n_arms))
        self._angle = np.zeros((cells, n_arms))
        self._step_cost = np.zeros(self.max_step * self.band + 1)
        self._last_sample = np.diff(self.offsets) - 1
        self.tempo_window = float(tempo_window)
        self._h = max(int(round(self.tempo_window / self.period)), 1)
        self._ring = np.zeros((self._h + 1, n))
        self._ring_t = np.zeros(self._h + 1)
        self._dt = np.zeros(self._h + 1)
        self._keep = np.zeros(self._h + 1, bool)
        self._kept_t = np.zeros(self._h + 1)
        self._kept = np.zeros((self._h + 1, n))
        self.reset()
        if self.backend == "numba":
            self._warm_up()

    def __setstate__(self, state):
        self.__dict__.update(state)
        if self.backend == "numba":
            # in a new process the kernels would compile (or load from numba's cache) on the first update
            self._warm_up()

    def _warm_up(self):
        """Compile the alignment kernels now, never on the control path: on scratch copies of the state."""
        n_arms, wp, wq = self._geometry
        best = self._best.copy()
        _BAND_KERNEL(self.states[0].copy(), self.states, self.offsets, n_arms, wp, best, 0, self.band, self._new_lo,
                     self._new_hi, self._cell_start, self._position, self._cosine, False)  # fmt: skip
        _DP_KERNEL(self.offsets, n_arms, wq, self._cost.copy(), self._lo.copy(), self._hi.copy(), best, 0,
                   self.max_step, self.penalty, self._pref.copy(), self._new_lo, self._new_hi, self._cell_start,
                   self._position, self._angle, self._step_cost, self.cost.copy(), self.local.copy(),
                   False)  # fmt: skip

    def reset(self):
        """Forget the leader's history."""
        self._cost[:] = np.inf
        self._lo[:] = 0
        self._hi[:] = 0
        self._best[:] = 0
        self.cost[:] = np.inf
        self.local[:] = np.inf
        self.recent[:] = np.inf
        self.time[:] = 0.0
        self.tempo[:] = 0.0
        self._travel[:] = 0.0
        self._pref[:] = 0
        self.updates = 0
        self._n_obs = 0
        self._t = -math.inf

    def anchor(self, times):
        """Move every demonstration's best match to ``times`` (seconds into each, shape (J,)).

        For a re-entry the band cannot reach: call :meth:`update` with
        ``open_begin`` and ``steps=0`` next, so the alignment goes on from there.
        """
        if self.updates == 0:
            return
        for j in range(self.n_demos):
            lo, hi = int(self.offsets[j]), int(self.offsets[j + 1])
            self._best[j] = min(int(np.searchsorted(self.elapsed[lo:hi], float(times[j]))), hi - lo - 1)
        np.take(self.elapsed, self.offsets[:-1] + self._best, out=self.time)

    def update(self, state, t, steps=1, open_begin=False):
        """Align one more leader sample.

        Parameters
        ----------
        state : ndarray, shape (7 L,)
            The newest (resampled) leader state, finite.
        t : float
            Its time, seconds (for the tempo and the memory).
        steps : int
            Sample periods since the previous update (a leader stream slower
            than the demonstrations brings several per update): the path may
            advance ``steps`` times as far, and the tempo predicts ``steps``
            times the step. At most the band's half-width.
        open_begin : bool
            Start the alignment again here (after a drop-out of the stream, or
            an excursion away from every demonstration): each demonstration's
            band moves to where its tempo says the operator has got to in the
            ``steps`` periods, and the best path so far may go on from any
            cell of it (its cost, the evidence of the history, is kept).
        """
        n_obs = self._n_obs
        if open_begin and self.updates > 0:
            # where each demonstration has got to at its tempo (samples per period = demo s per s)
            np.multiply(self.tempo, float(max(int(steps), 0)), out=self._scratch)
            np.floor(self._scratch, out=self._scratch)
            np.add(self._best, self._scratch, out=self._best, casting="unsafe")
            np.minimum(self._best, self._last_sample, out=self._best)
        steps = min(max(int(steps), 1), self.band)
        # the step the tempo predicts, its fraction carried over (samples per update = demo s per s)
        np.floor(self._travel, out=self.time)
        if steps == 1:
            self._travel += self.tempo
        else:
            np.multiply(self.tempo, float(steps), out=self._scratch)
            self._travel += self._scratch
        np.floor(self._travel, out=self._scratch)
        np.subtract(self._scratch, self.time, out=self._scratch)
        self._pref[:] = self._scratch
        self._travel -= self.time
        max_step = self.max_step * steps
        args = (state, self.states, self.offsets, *self._geometry, self._cost, self._lo, self._hi, self._best,
                n_obs, self.band, max_step, self.penalty, self._pref, self.cost, self.local, open_begin)  # fmt: skip
        if self.backend == "numba":
            n_arms, wp, wq = self._geometry
            _BAND_KERNEL(state, self.states, self.offsets, n_arms, wp, self._best, n_obs, self.band,
                         self._new_lo, self._new_hi, self._cell_start, self._position, self._cosine,
                         bool(open_begin))  # fmt: skip
            # the whole scratch, used or not: a fixed cost per update, and no view to allocate
            np.arccos(self._cosine, out=self._angle)
            _DP_KERNEL(self.offsets, n_arms, wq, self._cost, self._lo, self._hi, self._best, n_obs,
                       max_step, self.penalty, self._pref, self._new_lo, self._new_hi, self._cell_start,
                       self._position, self._angle, self._step_cost, self.cost, self.local,
                       bool(open_begin))  # fmt: skip
        else:
            _align_numpy(*args)
        np.take(self.elapsed, self.offsets[:-1] + self._best, out=self.time)
        if self.updates == 0 or self.memory <= 0.0:
            self.recent[:] = self.local
        else:
            f = 1.0 - math.exp(-max(t - self._t, 0.0) / self.memory)
            self.recent += f * (self.local - self.recent)
        self._t = t
        self._n_obs = n_obs + 1
        slot = self.updates % (self._h + 1)
        self._ring[slot] = self.time
        self._ring_t[slot] = t
        self.updates += 1
        n = min(self.updates, self._h + 1)
        if n > 1:
            # least-squares slope of the matched times over the window: robust to the jitter of single matches
            tt, times = self._ring_t[:n], self._ring[:n]
            oldest = self._ring_t[(self.updates - n) % (self._h + 1)]
            if t - oldest > self.tempo_window + 0.5 * self.period:
                # updates slower than the sample period (a slow stream): the ring spans more than the
                # window, and the tempo is the slope over the window's seconds, not over its updates
                keep = self._keep[:n]
                np.greater_equal(tt, t - self.tempo_window - 0.5 * self.period, out=keep)
                k = int(np.count_nonzero(keep))
                if k >= 2:  # the kept measurements, in storage order, into buffers of their own
                    tt = np.compress(keep, tt, out=self._kept_t[:k])
                    times = np.compress(keep, times, axis=0, out=self._kept[:k])
            dt = self._dt[: len(tt)]
            np.subtract(tt, tt.mean(), out=dt)
            var = float(np.dot(dt, dt))
            if var > 0.0:
                np.dot(dt, times, out=self.tempo)
                self.tempo /= var
                np.clip(self.tempo, 0.0, self.max_rate, out=self.tempo)


class BlendFollower(Follower):
    """The follower with ``generalization="blend"``: a weighted mean of several demonstrations' DMPs.

    Same interface as :class:`~coarm.follower.Follower` (``step``, ``step_into``,
    ``run``, ``reset``). Each blended demonstration ``j`` has its own DMP
    integrator, progress ``delta~_j`` and rate; the speed law of the paper
    (``FollowerSettings`` ``nu_min``, ``k_negative`` and ``catch_up_time``, ``k_positive``, with
    ``feedforward`` of the aligner's tempo ``r_j``) keeps ``delta~_j`` in step
    with the aligned phase ``t_j / tau_j``; the rates obey ``rate_slew`` and the
    velocity limits per demonstration. The command is the weighted mean (positions,
    scalars and velocities averaged; quaternions sign-aligned, averaged,
    normalized). When the recognizer finds the leader far from every
    demonstration or the stream missing, every rate slews to zero and the weights
    freeze: the follower holds.

    In the :class:`~coarm.follower.FollowRun` of :meth:`run`, ``demo``,
    ``phase``, ``leader_phase``, ``nu`` and ``rate`` describe the heaviest
    demonstration of the blend; :attr:`weights` gives the whole blend.
    """

    def __init__(self, model, settings=None, recognition=None):
        super().__init__(model, settings, recognition)
        s = self.settings
        r = self.recognizer.settings
        self.aligner = DemonstrationAligner(
            model.database, model.sample_period, s.blend_horizon, ALIGNMENT_TEMPO_WINDOW, r.max_rate, s.blend_memory,
            backend=model.settings.dmp.backend,
        )  # fmt: skip
        self._cost_floor = r.match_tolerance
        n = model.dmps.n_demos
        self._integrators = [DMPIntegrator(model.dmps, model.settings.dmp, demo=j) for j in range(n)]
        self._w = np.zeros(n)
        self._bind_views()
        self._target = np.zeros(n)
        self._rates = np.zeros(n)
        self._active = np.zeros(n, bool)
        self._order = np.zeros(n, np.int64)
        self._score = np.zeros(n)
        self._reference = np.zeros((self.n_followers, 4))
        self._blended = np.zeros((self.n_followers, 7))
        self._blend_ready = True
        self.reset()

    @property
    def weights(self):
        """ndarray, shape (J,): the current blend weights (sum 1; a read-only view)."""
        return self._w_view

    _READ_ONLY_VIEWS = Follower._READ_ONLY_VIEWS + (("_w_view", "_w"),)

    def reset(self):
        """Start afresh: the first demonstration's start, holding; alignment forgotten."""
        if not getattr(self, "_blend_ready", False):
            super().reset()
            return
        self.aligner.reset()
        for j, integ in enumerate(self._integrators):
            integ.reset(j, 0.0)
        self._w[:] = 0.0
        self._w[0] = 1.0
        self._target[:] = 0.0
        self._rates[:] = 0.0
        self._active[:] = False
        self._active[0] = True
        self._lead = 0
        self._aligned_grid = -math.inf
        self._aligned_restarts = 0
        self._align_lost = False
        self._new_trial = False
        self.dmp = self._integrators[0]
        super().reset()
        self.dmp = self._integrators[0]

    def step_into(self, t, leader_state):
        """Advance one tick; read the result from :attr:`pose`, :attr:`scalars`, :attr:`weights`.

        The input rules and checks are :meth:`Follower.step_into`'s.
        """
        rec = self._begin_tick(t, leader_state)
        if rec is None:
            return
        t, dt = self._t, self._dt
        if rec.updated:
            self._align(rec)
            self._set_targets()
        status = self._safety_status(rec, t)
        if status == FOLLOWING:
            self._started = True
        self._status = status
        if dt > 0.0:
            if status == FOLLOWING:
                self._blend_weights(dt)
            self._advance_all(dt, status == FOLLOWING)
        self._read_out(dt)

    def _rest_after_gap(self):
        self._rates[:] = 0.0
        super()._rest_after_gap()

    def _stream_set_back(self):
        self._new_trial = True

    def _align(self, rec):
        """Give the alignment the newest leader sample, and the sample periods it covers.

        Clearly away from every demonstration (the recognizer's ``unknown``,
        farther than twice ``unknown_distance``: an excursion, not an operator
        a little off the demonstrated paths, whom the alignment still follows
        best) the pose is no evidence: the alignment waits, as the recognizer's tracks do, and
        starts again (open begin, around where each demonstration's tempo has
        got to) when the leader is back, as after a drop-out of the stream. A
        clock set back is a new trial: the alignment and the DMPs start again
        at the start of the task, as after :meth:`reset` (the command moves
        there within the velocity limits); so is, with the clock running on, a
        recognizer that places the leader at the start of the task while the
        alignment is out of the band's reach of it.
        """
        obs = self.recognizer.observations
        if rec.status == UNKNOWN and rec.nearest > 2.0 * self.recognizer.settings.unknown_distance:
            self._align_lost = True
            return
        al = self.aligner
        if self._new_trial:
            self._new_trial = False
            al.reset()
            for j in np.flatnonzero(self._active):
                self._integrators[j].reset(int(j), 0.0)
            open_begin, steps = False, 1
        elif (
            rec.time < 0.5 * self.settings.blend_horizon and rec.time + self.settings.blend_horizon < al.time[rec.demo]
        ):
            # the recognizer places the leader at the start of the task while the alignment is past the
            # band's reach of it: a new trial with the clock running on. Each demonstration's alignment
            # goes on from its recognizer track, and a DMP ahead of it starts again there (it would wait
            # for good). Only at the start: on real recordings the two disagree by more than half the band
            # often enough mid-task that following the recognizer anywhere cost the JIGSAWS blend
            # 0.4-3.4 mm of median error; this costs 0.1 mm
            al.anchor(np.clip(self.recognizer.track_times, 0.0, self.durations))
            for j in np.flatnonzero(self._active):
                phase = min(max(al.time[j] / self.durations[j], 0.0), 1.0)
                if self._integrators[j].progress > phase:
                    self._integrators[j].reset(int(j), phase)
            open_begin, steps = True, 0
        else:
            elapsed = obs.grid_elapsed - self._aligned_grid if self._aligned_grid > -math.inf else al.period
            steps = max(int(round(elapsed / al.period)), 1)
            open_begin = self._align_lost or obs.restarts != self._aligned_restarts
        al.update(obs.newest, obs.grid_elapsed, steps, open_begin)
        self._aligned_grid = obs.grid_elapsed
        self._aligned_restarts = obs.restarts
        self._align_lost = False

    def _set_targets(self):
        """Target weights from the alignment costs of the ``blend_demos`` best-aligned demonstrations.

        A demonstration's cost ``c_j`` is the mean of its whole-history mean
        distance and its recent distance (:class:`DemonstrationAligner`); its
        weight is ``exp(-(c_j - c_min) / (blend_ratio max(c_min, match_tolerance)))``:
        relative to how well the best one matches, so that an operator who
        replays a demonstration gets that one (the others cost many times more),
        while an operator matched by none gets a blend of those nearly as good.
        """
        s = self.settings
        al = self.aligner
        score = self._score
        np.add(al.cost, al.recent, out=score)
        score *= 0.5
        order = self._order
        order[:] = np.argsort(score, kind="stable")
        self._target[:] = 0.0
        c0 = score[order[0]]
        if not math.isfinite(c0):
            return
        scale = s.blend_ratio * max(c0, self._cost_floor)
        total = 0.0
        for k in range(min(s.blend_demos, len(order))):
            j = order[k]
            if not math.isfinite(score[j]):
                break
            w = math.exp(-(score[j] - c0) / scale)
            self._target[j] = w
            total += w
        self._target /= total

    def _blend_weights(self, dt):
        s = self.settings
        if not self._target.any():
            return
        f = 1.0 - math.exp(-dt / s.blend_smoothing) if s.blend_smoothing > 0.0 else 1.0
        for j in range(len(self._w)):
            w = self._w[j] + f * (self._target[j] - self._w[j])
            if w < _DROP_WEIGHT and self._target[j] == 0.0:
                w = 0.0
            if w > 0.0 and not self._active[j]:
                # a demonstration joins the blend at its aligned point, weight (nearly) zero
                self._integrators[j].reset(j, min(self.aligner.time[j] / self.durations[j], 1.0))
                self._rates[j] = self.aligner.tempo[j]
                self._active[j] = True
            elif w == 0.0:
                self._active[j] = False
            self._w[j] = w
        self._w /= self._w.sum()

    def _advance_all(self, dt, following):
        s = self.settings
        for j in np.flatnonzero(self._active):
            integ = self._integrators[j]
            target = 0.0
            if following:
                if not s.speed_adaptation:
                    target = 1.0
                else:
                    dd = integ.progress - self.aligner.time[j] / self.durations[j]
                    gain = 1.0 / speed_factor(dd, s.nu_min, self._k_behind[j], s.k_positive)
                    if s.feedforward:
                        r = self.aligner.tempo[j]
                        target = max(r + max(r, s.catch_up_floor) * (gain - 1.0), 0.0)
                    else:
                        target = gain
            lin, ang, load = integ.path_speeds(self._scalar_inverse)
            rate = self._rates[j]
            step = s.rate_slew * dt
            if s.max_linear_acceleration > 0.0 and lin > 0.0:
                step = min(step, s.max_linear_acceleration * dt / lin)
            if following and s.speed_adaptation:  # the speed law's braking bound (follower.catch_up_limit)
                tau = self.durations[j]
                limit = catch_up_limit(self.aligner.time[j] / tau, integ.progress, tau, self.aligner.tempo[j], dt,
                                       step / dt)  # fmt: skip
                target = min(target, limit)
            rate = min(max(target, rate - step), rate + step)
            rate = min(rate, self._rate_limit(lin, ang, load))
            self._rates[j] = rate
            integ.step(dt, 1.0 / rate if rate > 1.0 / NU_HALTED else math.inf)
        lead = int(np.argmax(self._w))
        self._lead = lead
        self.dmp = self._integrators[lead]
        self._rate = float(self._rates[lead])
        self._nu = 1.0 / self._rate if self._rate > 1.0 / NU_HALTED else NU_HALTED
        self._leader_phase = float(min(self.aligner.time[lead] / self.durations[lead], 1.0))

    def _phase_out(self):
        return min(max(self.dmp.progress, 0.0), 1.0)

    def _read_out(self, dt=0.0):
        if not getattr(self, "_blend_ready", False):
            super()._read_out()
            return
        if not hasattr(self, "_leader_phase"):
            self._leader_phase = 0.0
        pose, vel, sc = self._blended, self._velocity, self._scalars
        ref = self._reference
        # quaternions are averaged in the hemisphere of the last command (of the heaviest DMP at a start)
        if self._status != STARTING and np.isfinite(self._pose[:, 3:]).all() and self._pose[:, 3:].any():
            ref[:] = self._pose[:, 3:]
        else:
            ref[:] = self._integrators[int(np.argmax(self._w))].orientation
        # the weighted sums in Python floats, in the order the arrays would add them: a handful of
        # numbers per demonstration, where NumPy's per-call cost was half of this follower's tick
        n_arms, n_scalars = self.n_followers, len(sc)
        refs = ref.tolist()
        acc_p = [[0.0] * 7 for _ in range(n_arms)]
        acc_v = [[0.0] * 6 for _ in range(n_arms)]
        acc_s = [0.0] * n_scalars
        weights = self._w.tolist()
        for j in np.flatnonzero(self._active).tolist():
            w = weights[j]
            integ = self._integrators[j]
            poses, velocities = integ.pose.tolist(), integ.velocity.tolist()
            for a in range(n_arms):
                p, r, acc = poses[a], refs[a], acc_p[a]
                for k in range(3):
                    acc[k] += w * p[k]
                ws = w * (-1.0 if p[3] * r[0] + p[4] * r[1] + p[5] * r[2] + p[6] * r[3] < 0.0 else 1.0)
                for k in range(3, 7):
                    acc[k] += ws * p[k]
                v, acc = velocities[a], acc_v[a]
                for k in range(6):
                    acc[k] += w * v[k]
            if n_scalars:
                scalars = integ.scalars.tolist()
                for k in range(n_scalars):
                    acc_s[k] += w * scalars[k]
        for acc in acc_p:
            norm = max(math.sqrt(acc[3] * acc[3] + acc[4] * acc[4] + acc[5] * acc[5] + acc[6] * acc[6]), 1e-12)
            acc[3], acc[4], acc[5], acc[6] = acc[3] / norm, acc[4] / norm, acc[5] / norm, acc[6] / norm
        pose[:] = acc_p
        vel[:] = acc_v
        # the blend moves as its weights change too: the same last-line guard as every follower, which
        # reports the motion it commands where it acts (the blended DMPs' velocity is not the command's there)
        if dt > 0.0:
            self._guard(dt, pose)
        else:
            # a reset, the first tick, or the first after a gap: the command does not move on this tick
            self._pose[:] = pose
            vel[:] = 0.0
        self._command_scalars(dt, acc_s)
        # the blended DMPs' velocities, and so their mean, can be above the limits where the guard did not
        # act (each rate is capped on its DMP's path speed at the start of the step): held within them, as
        # the default follower holds its own
        self._limit_velocity()


__all__ = ["BlendFollower", "DemonstrationAligner", "demonstration_leader_paths"]
