"""The cooperative follower: recognition and DMPs joined, tick by tick (DESIGN §4.5).

Every control tick the :class:`~coarm.recognition.Recognizer` takes the leader's
pose and says which demonstration ``j`` is under way and how far along it is
(leader phase ``delta``); the follower's DMPs (:class:`~coarm.dmp.DMPIntegrator`)
know how far along the follower is (``delta~``). The speed-scaling law of the
paper turns ``Delta delta = delta~ - delta`` into the factor ``nu`` that
multiplies the DMP time constant (``tau = tau_j nu``):

    nu(Dd) = exp(K_p Dd)                              Dd > 0   (ahead: brake hard, halt)
    nu(Dd) = exp(K_n Dd + log(1 - nu_min)) + nu_min   Dd <= 0  (behind: up to 1/nu_min faster)

``delta`` is used only through ``nu``, never to set the follower's pose: that is
what keeps the motion smooth. This module is the one place that joins the
recognizer and the DMPs.

Beyond the paper (each a setting, each measured by ``coarm evaluate``):

* **Feed-forward of the operator's rate.** With the paper's law alone a follower
  keeping pace with an operator at ``1.6x`` must lag until ``1/nu(Dd) = 1.6``
  (``Dd ~ -0.013``, a third of a second of a 22 s task). The recognizer
  estimates the operator's rate ``r^`` (demo seconds per second); the follower
  runs at ``r = r^ + r_ref (1/nu(Dd) - 1)`` with ``r_ref = max(r^,
  catch_up_floor)``: at ``Dd = 0`` exactly the operator's rate, behind up to
  ``1/nu_min`` times it, ahead it stops, and an operator who halts halts the
  follower exactly (the paper's law only slows it ever more).
* **Catch-up in seconds.** The paper's ``K_n`` is per unit of phase, so the same
  lag in seconds closes ``tau_j`` times more slowly on a long task: a small lag
  ``Dd`` closes with time constant ``tau_j / ((1 - nu_min) K_n r_ref)``, 0.62 s on
  the 22 s built-in task, 2.7 s on a 96 s surgical recording. ``K_n`` is raised per
  demonstration to what gives ``catch_up_time`` (0.75 s at the operator's demo
  speed; :func:`behind_slope`): a task of up to 27 s keeps the paper's 40.
* **Smooth speed.** The rate is slew-limited (``rate_slew``) and the time
  scaling may not add more than ``max_linear_acceleration``; together with the
  DMPs' cross-fade on a switch this keeps acceleration bounded.
* **Limits.** The rate is capped so the commanded follower speed stays within
  ``max_linear_velocity`` and ``max_angular_velocity``, and every scalar
  channel's rate within ``max_scalar_rate_factor`` times its fastest
  demonstrated rate: the follower slows along its path rather than leaving it.
  A last-line guard holds the command to the same limits (and each scalar
  channel to its demonstrated range) whatever the DMP state does.
* **Holding.** A leader far from every demonstration (``unknown_distance``), a
  missing leader stream (``missing_timeout``) or ambiguous evidence (two
  demonstrations scoring within ``ambiguity_margin`` whose follower targets
  differ by more than ``ambiguity_distance``) brings the rate to zero: the
  follower decelerates and holds, never guesses.
* **Switching.** When the recognized demonstration changes, the progress
  continues from the point of the new demonstration's follower path nearest to
  where the follower is, at or behind the leader's time (ahead of it only over
  ``projection_skip`` of the path's motion: a dwell, never a motion skipped),
  and the command converges onto the new path (``switching="converge"``; or
  the DMP state is kept and the drive cross-faded, DESIGN §4.4). At the first
  answer the follower was on no path: it starts at the leader's time.

Ablations (``synthesis``, ``speed_adaptation``) reproduce what the paper argues
in words: without speed adaptation the follower runs at demonstration speed and
overtakes; with the pose set at ``delta`` instead of a DMP it jumps.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ._settings import SettingsBase, setting
from .compiled import jit
from .dmp import DMPIntegrator, _step_kernel
from .errors import InputError
from .geometry import (
    DEFAULT_ORIENTATION_WEIGHT,
    POSE_SIZE,
    quaternion_angle,
    slerp,
)
from .recognition import TRACKING, UNKNOWN, WAITING, Recognizer

_INF = math.inf  # a module constant: one lookup on the per-tick path
#: Below this norm of a quaternion's vector part its log is zero (geometry.quaternion_log's bound).
_LOG_SMALL = 1e-12

#: ``nu`` reported for a halted follower (the time constant is then infinite).
NU_HALTED = 1e6

#: Follower states per tick.
STARTING, FOLLOWING, HOLDING_UNKNOWN, HOLDING_MISSING, HOLDING_AMBIGUOUS = range(5)
FOLLOWER_STATUS = ("starting", "following", "holding-unknown", "holding-missing", "holding-ambiguous")


@dataclass(frozen=True)
class FollowerSettings(SettingsBase):
    """How the follower turns recognition into motion."""

    nu_min: float = setting(0.1, "smallest speed factor: the follower catches up at most 1/nu_min times faster",
                            low=1e-3, high=1.0, low_open=True)  # fmt: skip
    k_negative: float = setting(40.0, "K_n: slope of the speed law behind the leader", unit="1/phase", low=0.0)
    k_positive: float = setting(1000.0, "K_p: slope of the speed law ahead of the leader", unit="1/phase", low=0.0)
    catch_up_time: float = setting(
        0.75, "behind the leader, K_n is at least what closes a small lag with this time constant, whatever the "
        "task's length (with K_n 40 and nu_min 0.1, tasks up to 27 s keep K_n; 0: K_n alone, the paper's law)",
        unit="s", low=0.0,
    )  # fmt: skip
    speed_adaptation: bool = setting(True, "adapt the follower's speed to the leader (off: demo speed, an ablation)")
    feedforward: bool = setting(True, "feed the operator's estimated rate forward (off: the paper's law alone)")
    catch_up_floor: float = setting(
        0.25, "rate the catch-up scales with when the operator is still", unit="demo s/s", low=0.0
    )
    rate_slew: float = setting(8.0, "fastest change of the follower's rate", unit="1/s", low=0.0, low_open=True)
    max_linear_velocity: float = setting(0.25, "follower speed limit (0: none)", unit="m/s", low=0.0)
    max_angular_velocity: float = setting(3.0, "follower angular speed limit (0: none)", unit="rad/s", low=0.0)
    max_linear_acceleration: float = setting(
        3.0, "acceleration the time scaling may add (0: no limit)", unit="m/s^2", low=0.0
    )
    max_scalar_rate_factor: float = setting(
        2.0,
        "scalar channels (a grasper) move at most this many times their fastest demonstrated rate (0: no rate "
        "limit; they stay within their demonstrated range whatever this is)",
        unit="x demonstrated",
        low=0.0,
    )
    synthesis: str = setting("dmp", "follower motion: DMPs, or the demonstrated pose at delta (an ablation)",
                             choices=("dmp", "pose-at-phase"))  # fmt: skip
    missing_timeout: float = setting(0.05, "hold when no valid leader sample came for this long", unit="s", low=0.0)
    ambiguity_margin: float = setting(
        5.0, "demonstrations scoring within this of each other are ambiguous", unit="score", low=0.0
    )
    ambiguity_distance: float = setting(
        0.005, "... and matter when their follower targets differ by more than this", unit="m", low=0.0
    )
    projection_window: float = setting(
        3.0,
        "on a switch, look back this far from the leader's time for the nearest follower pose",
        unit="s",
        low=0.0,
    )
    projection_skip: float = setting(
        0.005,
        "... and ahead of it only as far as that skips this much of the new path's motion",
        unit="m",
        low=0.0,
    )
    switching: str = setting(
        "converge",
        "on a switch: restart the new demonstration's DMP and let the command converge onto it, or keep the DMP "
        "state and cross-fade the drive (DESIGN §4.4)",
        choices=("converge", "crossfade"),
    )
    convergence_time: float = setting(
        0.25, "time constant of the convergence onto a new demonstration's path after a switch", unit="s", low=0.0,
        low_open=True,
    )  # fmt: skip
    # -- statistical generalization between demonstrations (coarm.generalization.BlendFollower) --
    generalization: str = setting(
        "none", "follower motion: the recognized demonstration's DMP, or a blend of the best-aligned ones' DMPs",
        choices=("none", "blend"),
    )  # fmt: skip
    blend_demos: int = setting(8, "most demonstrations in a blend", unit="demos", low=1)
    blend_ratio: float = setting(
        0.5, "a demonstration whose alignment costs (1 + this) times the best one's weighs 1/e as much",
        low=0.0, low_open=True,
    )  # fmt: skip
    blend_memory: float = setting(
        2.0, "the alignment cost weighs the whole history and, equally, the last this many seconds", unit="s",
        low=0.0,
    )  # fmt: skip
    blend_smoothing: float = setting(0.3, "time constant of the blend weights", unit="s", low=0.0)
    blend_horizon: float = setting(
        10.0, "the alignment's best match moves at most this far per leader sample", unit="demo s", low=0.0,
        low_open=True,
    )  # fmt: skip


def speed_factor(delta_delta, nu_min=0.1, k_negative=40.0, k_positive=1000.0):
    """The paper's speed-scaling law ``nu(Delta delta)`` (DESIGN §4.5, paper eq. 13).

    Parameters
    ----------
    delta_delta : float or ndarray
        Follower progress minus leader phase, ``delta~ - delta`` (fractions of the demo).
    nu_min : float
        Smallest value, in (0, 1].
    k_negative, k_positive : float
        Slopes behind and ahead, per unit phase.

    Returns
    -------
    nu : float or ndarray
        The time-constant factor, in ``[nu_min, inf)``; 1 at ``Delta delta = 0``.
        Far ahead it overflows to ``inf``: a halt.
    """
    if isinstance(delta_delta, float) or np.ndim(delta_delta) == 0:  # the per-tick case first: no NumPy call
        dd = float(delta_delta)
        if dd > 0.0:
            try:
                return math.exp(k_positive * dd)
            except OverflowError:  # where the array version overflows to inf too
                return math.inf
        return math.exp(k_negative * dd + math.log1p(-nu_min)) + nu_min if nu_min < 1.0 else 1.0
    dd = np.asarray(delta_delta, dtype=float)
    with np.errstate(over="ignore"):
        ahead = np.exp(k_positive * np.maximum(dd, 0.0))
    behind = np.exp(k_negative * np.minimum(dd, 0.0) + np.log1p(-min(nu_min, 1.0 - 1e-16))) + nu_min
    return np.where(dd > 0.0, ahead, behind)


def behind_slope(k_negative, nu_min, catch_up_time, duration):
    """The speed law's slope behind the leader for one demonstration: ``K_n``, or more on a long task.

    Linearized about ``Delta delta = 0``, the law with feed-forward closes a lag
    of ``Delta delta`` (phase) at ``d|Dd|/dt = r_ref (1 - nu_min) K |Dd| / tau``,
    a time constant of ``tau / ((1 - nu_min) K r_ref)`` seconds: per unit of
    phase, ``K_n`` alone leaves a long task's follower lagging for longer in
    seconds. This is the slope that makes the time constant ``catch_up_time``
    at ``r_ref = 1`` where ``K_n`` would be slower.

    Parameters
    ----------
    k_negative : float
        ``K_n``, 1/phase.
    nu_min : float
        Smallest speed factor, in (0, 1].
    catch_up_time : float
        Seconds; 0: ``K_n`` alone.
    duration : float
        The demonstration's duration ``tau_j``, seconds.

    Returns
    -------
    float
        ``max(K_n, tau_j / ((1 - nu_min) catch_up_time))``, 1/phase (``K_n``
        where ``catch_up_time`` is 0 or ``nu_min`` is 1, the law then flat).
    """
    if catch_up_time <= 0.0 or nu_min >= 1.0:
        return float(k_negative)
    return max(float(k_negative), float(duration) / ((1.0 - nu_min) * catch_up_time))


class FollowerCommand:
    """One tick's command (returned by :meth:`Follower.step`; it owns its arrays).

    Attributes
    ----------
    t : float
        Tick time, seconds.
    poses : ndarray, shape (n_followers, 7)
        Follower poses ``[x y z qw qx qy qz]``.
    scalars : ndarray, shape (n_scalars,)
        Scalar channels in the model's order (``model.scalar_channels``).
    velocity : ndarray, shape (n_followers, 6)
        Linear (m/s) and angular (rad/s) velocities.
    demo : int
        Demonstration being replayed; ``label`` its name.
    phase : float
        Follower progress ``delta~``.
    leader_phase : float
        Leader phase ``delta`` of the recognized demonstration.
    nu : float
        Speed factor of this tick (``tau = tau_j nu``; :data:`NU_HALTED` when halted).
    status : str
        One of :data:`FOLLOWER_STATUS`.
    """

    __slots__ = ("t", "poses", "scalars", "velocity", "demo", "label", "phase", "leader_phase", "nu", "status")

    def __init__(self, t, poses, scalars, velocity, demo, label, phase, leader_phase, nu, status):
        self.t, self.poses, self.scalars, self.velocity = t, poses, scalars, velocity
        self.demo, self.label, self.phase, self.leader_phase = demo, label, phase, leader_phase
        self.nu, self.status = nu, status

    def __repr__(self):
        p = self.poses[0, :3] * 1000
        return (
            f"FollowerCommand(t={self.t:.4f}, demo={self.label!r}, phase={self.phase:.4f}, "
            f"leader_phase={self.leader_phase:.4f}, nu={self.nu:.3g}, {self.status}, "
            f"position_mm=[{p[0]:.2f}, {p[1]:.2f}, {p[2]:.2f}])"
        )


@dataclass(frozen=True, eq=False)
class FollowRun:
    """A whole leader stream run through the follower (:meth:`Follower.run`).

    Attributes
    ----------
    t : ndarray, shape (k,)
    poses : ndarray, shape (k, n_followers, 7)
    scalars : ndarray, shape (k, n_scalars)
    velocity : ndarray, shape (k, n_followers, 6)
    demo : ndarray of int, shape (k,)
    phase, leader_phase, nu : ndarray, shape (k,)
        The follower's progress δ̃, the recognized leader phase δ, the speed factor ν.
    rate : ndarray, shape (k,)
        The rate the DMP phase advanced at, demonstration seconds per second
        (``1 / nu``; 0 while halted): the operator's tempo with the speed law applied.
    status : ndarray of int8, shape (k,)
        Index into :data:`FOLLOWER_STATUS`.
    recognized : ndarray of bool, shape (k,)
        Ticks at which the recognizer produced a new answer.
    distance : ndarray, shape (k,)
        The recognizer's confidence distance (metres-equivalent).
    node : ndarray of int, shape (k,)
        Last node of the recognizer's leader sequence (a last-level node of the
        database; -1 before the first recognition).
    leader_time : ndarray, shape (k,)
        ``t~``: seconds into the recognized demonstration ``recognized_demo``.
    recognized_demo : ndarray of int, shape (k,)
        The recognizer's demonstration (``demo`` is the one the DMPs replay; they
        differ only until a switch is made).
    tick_seconds : ndarray, shape (k,)
        Wall-clock time each :meth:`Follower.step_into` took.
    backward_ticks : int
        Ticks ignored because their time stamp did not increase or was not finite.
    gap_ticks : int
        Ticks that came after a gap without ticks longer than the recognizer's
        ``max_gap``: the follower started again from rest at each (a stream
        whose every tick interval is that long cannot be followed).
    guarded_ticks : int
        Ticks where the last-line velocity guard had to limit the command
        (zero for a sound model; see :meth:`Follower._guard`).
    labels : tuple of str
        Demonstration labels (``labels[demo]``).
    """

    t: np.ndarray
    poses: np.ndarray
    scalars: np.ndarray
    velocity: np.ndarray
    demo: np.ndarray
    phase: np.ndarray
    leader_phase: np.ndarray
    nu: np.ndarray
    rate: np.ndarray
    status: np.ndarray
    recognized: np.ndarray
    distance: np.ndarray
    node: np.ndarray
    leader_time: np.ndarray
    recognized_demo: np.ndarray
    tick_seconds: np.ndarray
    backward_ticks: int
    gap_ticks: int
    guarded_ticks: int
    labels: tuple

    @property
    def states(self):
        """ndarray, shape (k, 7 n_followers): follower poses side by side."""
        return self.poses.reshape(len(self.t), -1)


class Follower:
    """The online follower controller: one per running task.

    Parameters
    ----------
    model : Model
        A fitted model (:func:`coarm.fit` or :func:`coarm.load`).
    settings : FollowerSettings, optional
        Default: the model's.
    recognition : RecognitionSettings, optional
        Default: the model's.

    Notes
    -----
    :meth:`step` (and :meth:`step_into`) is the per-tick path: it allocates
    nothing it can avoid, never compiles (the kernels are compiled here, at
    construction) and never does I/O. Call it at the control rate with the
    leader's pose; time stamps need not be uniform. A tick whose time does not
    increase or is not finite is ignored (the previous command is repeated) and
    counted in :attr:`backward_ticks`. Any tick interval up to the recognizer's ``max_gap``
    (0.25 s: streams at 4 Hz and faster) is followed as one step at the stream's
    own time stamps; after a longer interval without ticks the follower starts
    again from rest where it stood, counted in :attr:`gap_ticks`.
    """

    def __init__(self, model, settings=None, recognition=None):
        self.model = model
        self.settings = s = model.settings.follower if settings is None else settings
        self.recognizer = Recognizer(
            model.database, model.sample_period, model.settings.recognition if recognition is None else recognition
        )
        #: Longest tick interval followed as one step (the recognizer's ``max_gap``); after a longer one
        #: the follower starts again from rest.
        self._max_gap = self.recognizer.settings.max_gap
        self.dmp = DMPIntegrator(model.dmps, model.settings.dmp)
        dm = model.dmps
        self.n_followers = dm.n_arms
        self.n_scalars = dm.n_scalars
        self.labels = tuple(model.labels)
        self.durations = np.asarray(dm.duration, dtype=float)
        self._d = dm.n_linear
        # the command's state in one flat buffer (layout: _buffer_layout), which the compiled tick
        # writes in place; the arrays the methods use (_pose, _velocity, _offset, ...) are views of it
        self._layout = layout = _buffer_layout(self.n_followers, self.n_scalars)
        self._buffer = np.zeros(layout["size"])
        self._bind_views()
        self._nan_state = np.full(model.database.sample_state.shape[1], np.nan)
        #: The shape every leader state must have: ``(7 L,)``.
        self._state_shape = (model.database.sample_state.shape[1],)
        self._leaders = tuple(model.task.leaders)
        self._limits = (s.max_linear_velocity, s.max_angular_velocity)
        # the scalar channels' guard, as Python floats for the per-tick loop: each channel's demonstrated
        # range, and its rate limit (units/s; inf: none). Scalars have no common unit (a jaw angle, a
        # force): their limits can only come from what was demonstrated
        low, high, fastest = scalar_channel_limits(dm)
        factor = s.max_scalar_rate_factor
        rate_limits = [factor * r if factor > 0.0 else math.inf for r in fastest.tolist()]
        # 1 / limit for the time scaling's rate cap (0: the channel does not cap it). A channel
        # demonstrated at rest is held at its one value by the range, and must not halt the follower
        self._scalar_inverse = [1.0 / r if 0.0 < r < math.inf else 0.0 for r in rate_limits]
        # per channel (low, high, rate limit): one tuple a channel for the guard's loop
        self._scalar_guard = list(zip(low.tolist(), high.tolist(), rate_limits))
        self._durations = dm.duration.tolist()  # tau_j, seconds: Python floats for the per-tick arithmetic
        #: The speed law's slope behind the leader, per demonstration (:func:`behind_slope`), 1/phase.
        self._k_behind = [behind_slope(s.k_negative, s.nu_min, s.catch_up_time, tau) for tau in self._durations]
        self._follower_arc = follower_path_arc(dm)
        # per demonstration, its follower samples (times, positions (n, A, 3)): cheap target look-ups
        off = dm.sample_offset
        self._sample_times = [dm.sample_elapsed[off[j] : off[j + 1]] for j in range(dm.n_demos)]
        self._sample_positions = [
            dm.sample_value[off[j] : off[j + 1], : 3 * self.n_followers].reshape(-1, self.n_followers, 3)
            for j in range(dm.n_demos)
        ]
        self._converging = False
        # the compiled tick (numba): the rate, the DMP step and the command in one call; the methods it
        # stands for (_advance, _read_out) remain the reference, and the path of the NumPy backend
        self._fused = _tick_kernel is not None and self.dmp.backend == "numba" and s.synthesis == "dmp"
        self._buffer_starts = np.array([layout[name] for name in _BUFFER_PARTS], np.int64)  # by _B_* index
        self._tick_parameters = np.array([
            s.rate_slew, s.max_linear_acceleration, float(s.speed_adaptation), s.max_linear_velocity,
            s.max_angular_velocity, s.convergence_time,
        ])  # fmt: skip
        guard = zip(self._scalar_guard, self._scalar_inverse)
        table = [[low, high, limit, inverse] for (low, high, limit), inverse in guard]
        self._scalar_table = np.array(table).reshape(-1, 4)
        self._warm_up()
        self._target_a = np.zeros((self.n_followers, 3))
        self._target_b = np.zeros((self.n_followers, 3))
        self.reset()

    # -- state ------------------------------------------------------------------------------
    def reset(self):
        """Start afresh: the follower at the start of the first demonstration, holding."""
        self.recognizer.reset()
        self.dmp.reset(0, 0.0)
        self._t = -math.inf
        self._dt = 0.0  # the step of the last tick taken (_begin_tick)
        self._t_valid = -math.inf
        self._set_back = [-math.inf, -math.inf]
        self._rate = 0.0
        self._nu = NU_HALTED
        self._status = STARTING
        self._started = False
        self._held_phase = 0.0
        self._leader_phase = 0.0
        self._last_step[:] = 0.0
        self.backward_ticks = 0
        self.gap_ticks = 0
        self.guarded_ticks = 0
        for value in self._offset.values():
            value[:] = 0.0
        self._converging = False
        self._read_out()

    @property
    def status(self):
        """The follower's state after the last tick (one of :data:`FOLLOWER_STATUS`)."""
        return FOLLOWER_STATUS[self._status]

    # -- the per-tick path ------------------------------------------------------------------
    def step(self, t, leader_state):
        """Advance one control tick.

        Parameters
        ----------
        t : float
            Time stamp of the leader sample, seconds (one real number).
        leader_state : array-like, shape (7 L,)
            Leader pose(s) ``[x y z qw qx qy qz]`` per leader arm, in the model's
            leader order (metres; quaternion scalar first, either sign).

        Returns
        -------
        FollowerCommand

        Raises
        ------
        InputError
            ``t`` is not one real number, or ``leader_state`` is not numbers of
            shape ``(7 L,)``: a fault of the caller, never ignored.

        Notes
        -----
        Run-time input rules (a stream's faults are not errors; the follower
        rides through them):

        * A tick whose time stamp does not increase, or is not finite (NaN,
          ``inf``), is ignored: the pose is repeated with zero velocity, nothing else changes,
          and it is counted in :attr:`backward_ticks`. A non-finite time never
          becomes the latest time. Ticks more than ``max_gap`` behind the latest
          are stray stamps, ignored, until such ticks have advanced by more than
          ``max_gap`` on their own clock: then the clock was set back (a new
          trial from ``t = 0`` without :meth:`reset`) and the stream starts
          again there, as after a gap (counted in :attr:`gap_ticks`): the
          follower rests where it stands and follows the new trial from there.
        * A leader state with a non-finite entry, or with a quaternion whose norm
          is off unit by more than :data:`~coarm.demonstrations.UNIT_TOLERANCE`
          (a zero quaternion, one scaled by 0.5 or 100), is a *missing sample*:
          the tick advances the follower, but after ``missing_timeout`` seconds
          without a valid sample it holds (``holding-missing``). A quaternion
          within the tolerance is normalized. A masked entry of a
          ``numpy.ma.MaskedArray`` is missing too (here and in :meth:`run`).
        """
        t = _time_stamp(t)
        self.step_into(t, self._leader_array(leader_state))
        return FollowerCommand(
            self._t if self._t > -math.inf else float(t), self._pose.copy(), self._scalars.copy(),
            self._velocity.copy(), self.dmp.demo, self.labels[self.dmp.demo], self._phase_out(),
            self._leader_phase, self._nu, FOLLOWER_STATUS[self._status],
        )  # fmt: skip

    def step_into(self, t, leader_state):
        """Advance one tick; read the result from :attr:`pose`, :attr:`scalars`, ... (no allocation).

        The per-tick path of :meth:`step`, under the same run-time input rules
        (see there): a time stamp that does not increase or is not finite is
        ignored, a non-finite leader state or a quaternion off unit is a missing
        sample. Its own checks are kept cheap: ``leader_state`` must be an
        ``ndarray`` of shape ``(7 L,)`` (:class:`~coarm.errors.InputError`
        otherwise; anything not an ``ndarray`` raises :class:`TypeError`: pass it
        through ``np.asarray`` or use :meth:`step`), ``t`` one real number.
        """
        rec = self._begin_tick(t, leader_state)
        if rec is None:
            return
        t, dt = self._t, self._dt
        dmp = self.dmp
        status = self._safety_status(rec, t)
        if status == FOLLOWING:
            if rec.updated:
                if self._ambiguous(rec):
                    # wait rather than guess, on the demonstration it was on: switching to a guess would set
                    # the command converging onto that guess's path while it waits
                    status = HOLDING_AMBIGUOUS
                else:
                    if rec.demo != dmp.demo or not self._started:
                        self._switch(rec)
                    self._started = True
            elif self._status == HOLDING_AMBIGUOUS:
                status = HOLDING_AMBIGUOUS
        self._status = status
        if rec.status != WAITING and rec.demo == dmp.demo:
            self._leader_phase = rec.phase
        target = self._target_rate(rec) if status == FOLLOWING else 0.0
        if self._fused and dt > 0.0:
            self._fused_tick(dt, target, rec)
        else:
            self._advance(dt, target, rec)
            self._read_out(dt)

    def _fused_tick(self, dt, target, rec):
        """:meth:`_advance` then :meth:`_read_out` for a tick of ``dt`` > 0, as one compiled call (numba)."""
        dmp = self.dmp
        dm = dmp.dmps
        converging = self._converging
        self._rate, self._nu, self._converging, guarded, fallback = _tick_kernel(
            self._buffer, self._buffer_starts, self.n_followers, self.n_scalars, dt, target, rec.rate,
            self._leader_phase, self._rate, converging, self._tick_parameters, self._scalar_table, dmp._state,
            dmp._out, dmp._demo, dmp._d, dmp._meta, dmp._basis_offset, dmp._weights, dmp._goals, dm.alpha_z,
            dm.beta_z, dmp.settings.crossfade_time,
        )  # fmt: skip
        if guarded:
            self.guarded_ticks += guarded
        if fallback:
            # an arm's target beyond the velocity limits: the guard's interpolation, as the methods do it
            self._guard(dt, self._command if converging else dmp.pose)
            self._command_scalars(dt, self._scalar_targets.tolist())
            self._limit_velocity()

    def _begin_tick(self, t, leader_state):
        """What every follower's :meth:`step_into` does first: the input checks, the time rules, the observation.

        Returns the recognizer's answer for the tick, with its time in ``_t``
        and its step in ``_dt``, or None for a tick that is ignored.
        """
        try:
            fits = leader_state.shape == self._state_shape and leader_state.dtype.kind in "fiu"
            # a masked array's data would pass for the poses (the class test first: a plain array is the rule)
            fits = fits and (leader_state.__class__ is np.ndarray or not isinstance(leader_state, np.ma.MaskedArray))
        except AttributeError:
            fits = False
        if not fits:
            self._leader_array(leader_state, strict=True)  # raises, saying what is wrong
        if t.__class__ is not float:
            t = _time_stamp(t)
        last = self._t
        if not last < t < _INF:
            if not self._clock_set_back(t, last):
                # time did not increase, or is not finite (at the first tick only a NaN or -inf gets here)
                self.backward_ticks += 1
                self._velocity[:] = 0.0  # the pose is repeated, not advanced: a velocity-mode arm must not drift
                return None
            # the clock was set back (a new trial from t = 0 without reset): the stream starts again, as
            # after a gap, rather than every later tick being ignored
            self.recognizer.restart_stream(t)
            self._stream_set_back()
            if self._t_valid > -_INF:
                self._t_valid = t - (last - self._t_valid)  # the time since the last valid sample, kept
            last = -_INF
            self._rest_after_gap()
            self.gap_ticks += 1
        elif self._set_back[0] > -_INF:
            self._set_back[0] = -_INF  # time moves on: ticks behind it were stray stamps
        dt = t - last if last > -_INF else 0.0
        if dt > self._max_gap:
            # no tick at all for longer than the recognizer bridges (its window restarts too): the follower
            # has stood at its last command all along, so it starts again from rest instead of covering the
            # gap in one step. Shorter tick intervals are a slow stream, followed at its own time stamps.
            self._rest_after_gap()
            dt = 0.0
            self.gap_ticks += 1
        self._t = t
        self._dt = dt
        rec = self.recognizer.observe(t, leader_state)
        if self.recognizer.observations.last_time == t:
            self._t_valid = t
        return rec

    def _clock_set_back(self, t, last):
        """Whether a tick at ``t`` behind the latest ``last`` shows the stream's clock was set back.

        A tick more than ``max_gap`` in the past is a stray stamp until ticks like
        it, each later than the one before, have advanced by more than ``max_gap``
        on their own clock: then it is the stream that starts again.
        """
        if not last - self._max_gap > t > -_INF:
            return False
        back = self._set_back  # [first, latest] time of the run of ticks behind the stream
        if not (back[0] > -_INF and back[1] < t):
            back[0] = t
        back[1] = t
        if t - back[0] <= self._max_gap:
            return False
        back[0] = -_INF
        return True

    def _stream_set_back(self):
        """The clock was set back: a new trial (the recognizer's tracks take it up from where the leader is)."""

    def _rest_after_gap(self):
        """Start again from rest (after a gap in the stream longer than ``max_gap``)."""
        self._rate = 0.0
        self._nu = NU_HALTED
        # the command stood still through the gap: the velocity from before it is no longer the command's
        # (a switch on this tick starts its convergence from the velocity it finds here), nor is a
        # convergence's: its offset goes on from rest where it stood
        self._velocity[:] = 0.0
        off = self._offset
        off["velocity"][:] = 0.0
        off["spin"][:] = 0.0
        off["scalar_rates"][:] = 0.0

    def _leader_array(self, leader_state, strict=False):
        """``leader_state`` as a float array of shape ``(7 L,)``, or a clear error saying what is wrong.

        ``strict``: :meth:`step_into`'s rule, an ``ndarray`` is required (a :class:`TypeError` otherwise).
        """
        if isinstance(leader_state, np.ma.MaskedArray):
            if strict:
                raise TypeError(
                    "Follower.step_into takes a plain NumPy array, got a masked array: pass "
                    "np.ma.filled(state.astype(float), np.nan) (a masked entry is then a missing sample), or use "
                    "Follower.step"
                )
            # a masked entry is a missing sample, not the number stored under the mask
            leader_state = np.ma.filled(np.ma.asarray(leader_state, dtype=float), np.nan)
        if strict and not isinstance(leader_state, np.ndarray):
            raise TypeError(
                f"Follower.step_into takes the leader state as a NumPy array of shape {self._state_shape}, got "
                f"{type(leader_state).__name__}: pass np.asarray(state, dtype=float), or use Follower.step"
            )
        try:
            raw = np.asarray(leader_state)
        except (TypeError, ValueError):
            raw = None
        if raw is not None and raw.shape == self._state_shape and raw.dtype.kind not in "fiu":
            # complex numbers would lose their imaginary part with only a warning; text, objects and
            # booleans are no poses either
            raise InputError(f"leader state must be real numbers (float), got an array of {raw.dtype}")
        try:
            state = np.asarray(raw, dtype=float) if raw is not None else None
        except (TypeError, ValueError):
            state = None
        if leader_state is None or state is None or state.shape != self._state_shape:
            got = f"shape {state.shape}" if leader_state is not None and state is not None else repr(leader_state)[:60]
            raise InputError(f"leader state must have shape {self._state_shape} = {self._state_rule()}, got {got}")
        return state

    def _state_rule(self):
        """What a leader state holds, in words."""
        n = len(self._leaders)
        arms = ", ".join(self._leaders)
        if n == 1:
            return f"[x y z qw qx qy qz] for 1 leader arm ({arms})"
        return f"[x y z qw qx qy qz] per arm for {n} leader arms ({arms})"

    def _safety_status(self, rec, t):
        """Whether the recognizer's answer may drive the follower: :data:`FOLLOWING`, or why it holds."""
        if rec.status == WAITING:
            return STARTING if not self._started else HOLDING_MISSING
        if t - self._t_valid > self.settings.missing_timeout:
            return HOLDING_MISSING
        if rec.status == UNKNOWN:
            return HOLDING_UNKNOWN
        return FOLLOWING

    def _target_rate(self, rec):
        """The rate (``1/nu``) the speed law asks for this tick."""
        s = self.settings
        if not s.speed_adaptation:
            return 1.0
        dd = self.dmp.progress - self._leader_phase
        gain = 1.0 / speed_factor(dd, s.nu_min, self._k_behind[self.dmp.demo], s.k_positive)
        if not s.feedforward:
            return gain
        ref = max(rec.rate, s.catch_up_floor)
        return max(rec.rate + ref * (gain - 1.0), 0.0)

    def _advance(self, dt, target, rec):
        """Slew the rate toward ``target`` within the limits and step the DMPs by ``dt``."""
        s = self.settings
        if dt <= 0.0:
            return
        lin, ang, load = self.dmp.path_speeds(self._scalar_inverse)
        rate = self._rate
        step = s.rate_slew * dt
        if s.max_linear_acceleration > 0.0 and lin > 0.0:
            step = min(step, s.max_linear_acceleration * dt / lin)
        if target > 0.0 and s.speed_adaptation:  # part of the speed law (the ablation without it runs at 1)
            dmp = self.dmp
            behind = (self._leader_phase - dmp.progress) * self._durations[dmp.demo]
            if behind > 0.0:
                # catch_up_limit(leader_phase, progress, tau, tempo, dt, step / dt), inline: it runs every tick
                half = 0.5 * step
                excess = min(behind / dt, math.sqrt(2.0 * step * behind / dt + half * half) - half)
                if target > rec.rate + excess:
                    target = rec.rate + excess
        if target > rate + step:
            rate += step
        elif target < rate - step:
            rate -= step
        else:
            rate = target
        rate = min(rate, self._rate_limit(lin, ang, load))
        # the DMP step moves at the path speed of its end (semi-implicit Euler): allow for the growth of
        # the path speed over this step, extrapolated along the path from the last step
        # the last step: path speeds lin, ang at its start, demo seconds it travelled, scalar load at its start
        last_lin, last_ang, travelled, last_load = self._last_step.tolist()
        d_lin, d_ang, d_load = lin - last_lin, ang - last_ang, load - last_load
        if travelled > 1e-9:
            grow = rate * dt / travelled
            if d_lin > 0.0 or d_ang > 0.0:
                rate = min(rate, self._rate_limit(lin + max(d_lin, 0.0) * grow, ang + max(d_ang, 0.0) * grow))
            if d_load > 0.0:  # inline, as it is rarely the binding limit: min(rate, 1 / grown load)
                grown = load + d_load * grow
                if rate * grown > 1.0:
                    rate = 1.0 / grown
        self._last_step[:] = (lin, ang, rate * dt, load)
        self._rate = rate
        if s.synthesis == "dmp":
            self._nu = 1.0 / rate if rate > 1.0 / NU_HALTED else NU_HALTED
            self.dmp.step(dt, self._nu if self._nu < NU_HALTED else math.inf)
        else:
            self._nu = 1.0
            self._held_phase = self._leader_phase if self._status == FOLLOWING else self._held_phase

    def _rate_limit(self, lin, ang, load=0.0):
        """The highest rate at which the commanded speeds stay within the limits.

        Parameters
        ----------
        lin, ang : float
            Path speeds at rate 1, m/s and rad/s (:meth:`~coarm.dmp.DMPIntegrator.path_speeds`).
        load : float
            The largest scalar channel's rate at rate 1 divided by its limit, seconds per demonstration
            second (:meth:`~coarm.dmp.DMPIntegrator.path_speeds`; 0: no scalar limit).

        Returns
        -------
        float
            Demonstration seconds per second (``inf``: no limit).
        """
        v_max, w_max = self._limits
        return _rate_limit(lin, ang, load, v_max, w_max)

    def _ambiguous(self, rec):
        """Two demonstrations nearly tied whose follower targets differ: wait rather than guess."""
        s = self.settings
        if rec.runner_up < 0 or rec.margin >= s.ambiguity_margin:
            return False
        a = self._demonstrated_position(rec.demo, rec.time, self._target_a)
        b = self._demonstrated_position(rec.runner_up, rec.runner_up_time, self._target_b)
        worst = 0.0
        for i in range(self.n_followers):
            dx, dy, dz = a[i, 0] - b[i, 0], a[i, 1] - b[i, 1], a[i, 2] - b[i, 2]
            worst = max(worst, dx * dx + dy * dy + dz * dz)
        return math.sqrt(worst) > s.ambiguity_distance

    def _demonstrated_position(self, j, elapsed, out):
        """The demonstrated follower positions of demo ``j`` at ``elapsed`` seconds into ``out`` (A, 3)."""
        te = self._sample_times[j]
        i = min(max(int(np.searchsorted(te, elapsed, side="right")) - 1, 0), len(te) - 2)
        f = min(max((elapsed - te[i]) / (te[i + 1] - te[i]), 0.0), 1.0)
        rows = self._sample_positions[j]
        np.subtract(rows[i + 1], rows[i], out=out)
        out *= f
        out += rows[i]
        return out

    def _switch(self, rec):
        """Switch the DMPs to the recognized demonstration, continuing from the nearest follower pose."""
        j = rec.demo
        if self._started:
            s = self.settings
            progress = nearest_progress(self.model.dmps, j, self._pose, rec.time, s.projection_window,
                                        self.dmp.backend, self._follower_arc, s.projection_skip)  # fmt: skip
        else:
            # the first answer: the command stands where it was put before any (the first demonstration's
            # start), no place on any path it followed. Projected from there, a follower could be put far
            # ahead of the leader (where that path happens to pass the first demonstration's start) and
            # halt there, skipping the motion in between: it starts where the leader is, and converges
            progress = min(max(rec.time / self._durations[j], 0.0), 1.0)
        if self.settings.switching == "converge" and self.settings.synthesis == "dmp":
            self._converge_onto(j, progress)
        else:
            self.dmp.switch(j, progress)
        self._last_step[2] = 0.0  # another path: no growth to extrapolate from
        self._leader_phase = rec.phase

    def _converge_onto(self, j, progress):
        """Restart demonstration ``j``'s DMP at ``progress``; the command converges onto it from where it is.

        With the DMP state kept across a switch (``switching="crossfade"``), the
        spring that pulls it onto the new demonstration's path is the DMP's own,
        ``sqrt(alpha_z beta_z) / tau_j``: for a 50 s demonstration a time constant
        of 4 s, during which the carried velocity takes the follower far off both
        paths (measured on JIGSAWS: 22 mm off at the switch, 61 mm a few seconds
        later). Here the DMP runs on the new path from the start, and the
        difference between the command and it, position and velocity, decays as
        a critically damped spring of time constant ``convergence_time``: the
        command is continuous in position and velocity, its acceleration bounded,
        and it is on the new path within about five time constants.
        """
        off = self._offset
        dmp = self.dmp
        a = self.n_followers
        old_pose = self._pose.copy()
        old_velocity = self._velocity.copy()
        old_scalars = self._scalars.copy()
        old_scalar_rates = dmp.scalar_rates.copy()
        dmp.reset(j, progress)
        new_pose = dmp.pose
        scalar_path = np.empty(self.n_scalars)
        path = dmp.read_path_velocity(np.empty((a, 6)), scalar_path)
        rate = self._rate
        off["position"][:] = old_pose[:, :3] - new_pose[:, :3]
        # rotation vector r of q_old * conj(q_new), on its near side: command = exp(r / 2) * DMP. Per arm in
        # floats, as geometry's quaternion_product / quaternion_log do it (a switch's tick is short of time)
        for arm, (p, q) in enumerate(zip(old_pose[:, 3:].tolist(), new_pose[:, 3:].tolist())):
            off["rotation"][arm] = _rotation_between(p, q)
        off["velocity"][:] = old_velocity[:, :3] - rate * path[:, :3]
        off["spin"][:] = old_velocity[:, 3:] - rate * path[:, 3:]
        off["scalars"][:] = old_scalars - dmp.scalars
        off["scalar_rates"][:] = old_scalar_rates - rate * scalar_path
        self._converging = True

    def _decay_offset(self, dt):
        """Advance the command's offset from the DMP by ``dt`` (exact critically damped decay)."""
        w = 1.0 / self.settings.convergence_time
        c = math.exp(-w * dt)
        wdt = w * dt
        size = 0.0
        # a few numbers per arm: Python floats, not NumPy temporaries (this runs every tick of a
        # convergence, seconds long), with the same operations in the same order as elementwise
        for e_key, v_key in (("position", "velocity"), ("rotation", "spin"), ("scalars", "scalar_rates")):
            e, v = self._offset[e_key], self._offset[v_key]
            if not e.size:
                continue
            es, vs = [], []
            for ei, vi in zip(e.ravel().tolist(), v.ravel().tolist()):
                drive = vi + w * ei  # e(t) = (e0 + (v0 + w e0) t) exp(-w t)
                ei = (ei + drive * dt) * c
                vi = (vi - wdt * drive) * c
                es.append(ei)
                vs.append(vi)
                size = max(size, abs(ei), abs(vi) / w)
            e.ravel()[:] = es
            v.ravel()[:] = vs
        if size < 1e-9:
            for value in self._offset.values():
                value[:] = 0.0
            self._converging = False

    def _converged_target(self):
        """The DMP pose plus the decaying offset, ``exp(rotation / 2) * q_dmp``, into the command buffer.

        Per arm in Python floats: NumPy's small-array temporaries cost more than the arithmetic.
        """
        target = self._command
        rows = zip(self.dmp.position.tolist(), self.dmp.orientation.tolist(),
                   self._offset["position"].tolist(), self._offset["rotation"].tolist())  # fmt: skip
        for a, (p, q, e, r) in enumerate(rows):
            hx, hy, hz = 0.5 * r[0], 0.5 * r[1], 0.5 * r[2]
            angle = math.sqrt(hx * hx + hy * hy + hz * hz)
            # sin(a)/a with its Taylor series near zero, as geometry.quaternion_exp
            sinc = math.sin(angle) / angle if angle > 1e-6 else 1.0 - angle * angle / 6.0
            w1, x1, y1, z1 = math.cos(angle), hx * sinc, hy * sinc, hz * sinc
            w2, x2, y2, z2 = q
            target[a] = (
                p[0] + e[0], p[1] + e[1], p[2] + e[2],
                w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
                w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
                w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
            )  # fmt: skip
        return target

    def _phase_out(self):
        if self.settings.synthesis != "dmp":
            return min(max(self._held_phase, 0.0), 1.0)
        return min(max(self.dmp.progress, 0.0), 1.0)

    def _read_out(self, dt=0.0):
        if self.settings.synthesis == "dmp":
            target = self.dmp.pose
            if self._converging:
                if dt > 0.0:
                    self._decay_offset(dt)
                target = self._converged_target()
            self.dmp.read_velocity(self._velocity)
            scalars = self.dmp.scalars.tolist()
            if self._converging:
                self._velocity[:, :3] += self._offset["velocity"]
                self._velocity[:, 3:] += self._offset["spin"]
                scalars = [x + e for x, e in zip(scalars, self._offset["scalars"].tolist())]
            if dt > 0.0:
                self._guard(dt, target)  # where it limits the pose, the velocity becomes the limited motion's
            else:
                # a reset, the first tick, or the first after a gap: the command does not move on this tick
                self._pose[:] = target
                self._velocity[:] = 0.0
            self._command_scalars(dt, scalars)
            self._limit_velocity()
            return
        # the ablation: the demonstrated pose at the leader's phase, no dynamics in between
        j = self.dmp.demo if self._status == STARTING else self.recognizer.result.demo
        lin, _, q, _ = self.model.dmps.demonstrated(j, self._held_phase)
        self._pose[:, :3] = lin[0, : 3 * self.n_followers].reshape(-1, 3)
        self._pose[:, 3:] = q[0]
        self._scalars[:] = lin[0, 3 * self.n_followers :]
        self._velocity[:] = 0.0

    def _limit_velocity(self):
        """Scale the reported velocity into the limits, as the guard keeps the pose.

        The rate cap bounds the pose's steps; the DMP's instantaneous velocity
        can still be a few parts in a thousand above the limit within a tick,
        and a downstream velocity limiter would trip on it.
        """
        v_max, w_max = self._limits
        for a, v in enumerate(self._velocity.tolist()):
            lin = math.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
            if v_max > 0.0 and lin > v_max:
                self._velocity[a, :3] *= v_max / lin
            ang = math.sqrt(v[3] * v[3] + v[4] * v[4] + v[5] * v[5])
            if w_max > 0.0 and ang > w_max:
                self._velocity[a, 3:] *= w_max / ang

    def _guard(self, dt, new):
        """Copy ``new`` (n_followers, 7) to the command, never moving faster than the velocity limits allow.

        The rate cap keeps a sound model within the limits on its own; this is the
        last line for anything else (a damaged model, a numerical fault, the blend's
        restart at the task start): the command moves toward ``new`` by at most
        ``max_linear_velocity * dt`` and ``max_angular_velocity * dt`` per tick, and
        never to a non-finite pose. Where it acts, the arm's velocity row becomes
        the motion it commanded (pose difference over ``dt``; zero where it held),
        not the velocity of the pose it did not reach. It bounds speed, not
        acceleration: toward a target that jumped, the command goes from rest to
        the limit in one tick. Ticks where it acted are counted in
        :attr:`guarded_ticks`.
        """
        v_max, w_max = self._limits
        out = self._pose
        news, olds = new.tolist(), out.tolist()  # Python floats: cheaper than indexing arrays here
        for a in range(self.n_followers):
            p, q = news[a], olds[a]
            dx, dy, dz = p[0] - q[0], p[1] - q[1], p[2] - q[2]
            step = math.sqrt(dx * dx + dy * dy + dz * dz)
            dot = abs(p[3] * q[3] + p[4] * q[4] + p[5] * q[5] + p[6] * q[6])
            angle = 2.0 * math.acos(min(dot, 1.0)) if dot == dot else math.inf
            fine = step == step and (v_max <= 0.0 or step <= v_max * dt * (1.0 + 1e-6) + 1e-12)
            fine = fine and (w_max <= 0.0 or angle <= w_max * dt * (1.0 + 1e-6) + 1e-12)
            if fine:
                out[a] = new[a]
                continue
            p = new[a]
            self.guarded_ticks += 1
            if not (step == step and angle < math.inf):
                self._velocity[a] = 0.0
                continue  # a non-finite pose: hold the last command
            f = min(1.0, v_max * dt / step) if v_max > 0.0 and step > 0.0 else 1.0
            out[a, :3] += f * (p[:3] - out[a, :3])
            g = min(1.0, w_max * dt / angle) if w_max > 0.0 and angle > 0.0 else 1.0
            out[a, 3:] = slerp(out[a, 3:], p[3:], g)
            self._velocity[a] = _pose_rate(q, out[a].tolist(), dt)

    def _command_scalars(self, dt, values):
        """Write the scalar channels' targets ``values`` (a list of S floats) to the command, within the limits.

        Each channel stays within its demonstrated range (min and max over all
        demonstrations) and, over a tick ``dt`` > 0, moves at most its rate limit
        (``max_scalar_rate_factor`` times its fastest demonstrated rate) times
        ``dt``; a non-finite target holds the last command. The range is
        expected to act on sound models too (a DMP fit overshoots a demonstrated
        extreme by a little: -0.0006 rad of a grasper demonstrated from 0); the
        rate limit is the last line behind the time scaling's rate cap, and the
        ticks where it acts are counted in :attr:`guarded_ticks`.
        """
        out = self._scalars
        limited = False
        k = 0
        for x, old, (low, high, limit) in zip(values, out.tolist(), self._scalar_guard):
            if not low <= x <= high:
                if x != x:  # NaN: hold the last command
                    x = old
                    limited = True
                else:  # an infinity too
                    x = low if x < low else high
            if dt > 0.0:
                reach = limit * dt
                slack = reach * (1.0 + 1e-6) + 1e-12
                if x - old > slack:
                    x, limited = old + reach, True
                elif old - x > slack:
                    x, limited = old - reach, True
            out[k] = x  # item by item: for a channel or two cheaper than assigning a list
            k += 1
        if limited and dt > 0.0:
            self.guarded_ticks += 1

    # -- read-out ---------------------------------------------------------------------------
    @property
    def pose(self):
        """ndarray, shape (n_followers, 7): the last command's poses (a read-only view: copy what you keep)."""
        return self._pose_view

    @property
    def scalars(self):
        """ndarray, shape (n_scalars,): the last command's scalar channels (a read-only view)."""
        return self._scalars_view

    @property
    def velocity(self):
        """ndarray, shape (n_followers, 6): the last command's velocity, m/s then rad/s (a read-only view)."""
        return self._velocity_view

    @property
    def demo(self):
        """int: the demonstration whose motion the last command follows (an index into ``labels``)."""
        return int(self.dmp.demo)

    @property
    def phase(self):
        """float: the follower's progress δ̃ in [0, 1] after the last tick."""
        return self._phase_out()

    @property
    def leader_phase(self):
        """float: the leader's recognized phase δ after the last tick."""
        return float(self._leader_phase)

    @property
    def nu(self):
        """float: the last tick's speed factor ν (``tau = tau_j nu``; 1e6 stands for halted)."""
        return float(self._nu)

    #: Read-only views handed out, and the internal (writable) arrays they show.
    _READ_ONLY_VIEWS = (("_pose_view", "_pose"), ("_scalars_view", "_scalars"), ("_velocity_view", "_velocity"))
    #: The views of ``_buffer`` the methods work on (made again after a copy).
    _BUFFER_VIEWS = ("_pose", "_velocity", "_scalars", "_command", "_offset", "_last_step", "_scalar_targets")

    def _bind_views(self):
        """Make the views of the command buffer and the read-only ones handed out (at construction, after a copy)."""
        a, sc = self.n_followers, self.n_scalars
        lay = self._layout
        buf = self._buffer

        def part(name, shape):
            start = lay[name]
            return buf[start : start + math.prod(shape)].reshape(shape)

        self._pose = part("pose", (a, POSE_SIZE))
        self._velocity = part("velocity", (a, 6))
        self._scalars = part("scalars", (sc,))
        self._command = part("command", (a, POSE_SIZE))
        self._offset = {
            "position": part("offset_position", (a, 3)), "velocity": part("offset_velocity", (a, 3)),
            "rotation": part("offset_rotation", (a, 3)), "spin": part("offset_spin", (a, 3)),
            "scalars": part("offset_scalars", (sc,)), "scalar_rates": part("offset_scalar_rates", (sc,)),
        }  # fmt: skip
        self._last_step = part("last_step", (4,))
        self._scalar_targets = part("scalar_targets", (sc,))
        for view, base in self._READ_ONLY_VIEWS:
            if hasattr(self, base):
                v = getattr(self, base).view()
                v.flags.writeable = False
                setattr(self, view, v)

    # -- copies -----------------------------------------------------------------------------
    def __getstate__(self):
        # views would be copied as arrays of their own, cut off from the buffers written each tick:
        # leave them out and make them again (the DMP integrators do the same for theirs)
        state = self.__dict__.copy()
        for view, _ in self._READ_ONLY_VIEWS:
            state.pop(view, None)
        for view in self._BUFFER_VIEWS:
            state.pop(view, None)
        return state

    def __setstate__(self, state):
        self.__dict__.update(state)
        self._bind_views()
        if self.recognizer.backend == "numba":
            # in a new process the kernels would compile (or load from numba's cache) on the first
            # ticks: do it now, on a throwaway recognizer and scratch copies, leaving this state alone
            Recognizer(self.recognizer.database, self.recognizer.period, self.recognizer.settings)
        if self.dmp.backend == "numba":
            self.dmp.warm_up()
        self._warm_up()

    def _warm_up(self):
        """Compile the switch's nearest-sample search and the tick now (numba), not on the first ticks."""
        if self._fused:
            # on scratch copies of the buffers, with the argument types of the tick (a bool, Python numbers)
            dmp = self.dmp
            dm = dmp.dmps
            _tick_kernel(
                self._buffer.copy(), self._buffer_starts, self.n_followers, self.n_scalars, 1e-3, 1.0, 1.0, 0.0,
                0.0, True, self._tick_parameters, self._scalar_table, dmp._state.copy(), dmp._out.copy(), 0, dmp._d,
                dmp._meta, dmp._basis_offset, dmp._weights, dmp._goals, dm.alpha_z, dm.beta_z,
                dmp.settings.crossfade_time,
            )  # fmt: skip
        if self.dmp.backend == "numba":
            # on a writable array, as the tick passes its pose buffer: numba compiles read-only
            # arrays as another type, and the first switch would compile again on the control path
            pose = np.array(self.dmp.pose)
            nearest_progress(self.model.dmps, 0, pose, 0.0, self.settings.projection_window, "numba")

    def __copy__(self):
        raise TypeError(
            "a shallow copy of a Follower would share its state with the original: use copy.deepcopy(follower) "
            "(an independent follower in the same state), or model.follower() for a new one"
        )

    # -- a whole stream ---------------------------------------------------------------------
    def run(self, t, states, progress=None):
        """Run a whole leader stream through the controller, tick by tick, from a reset.

        Parameters
        ----------
        t : array-like, shape (k,)
            Tick times, seconds.
        states : array-like, shape (k, 7 L)
            Leader states, one row per tick (NaN where missing).
        progress : callable, optional
            Called as ``progress(done, total)`` every few thousand ticks.

        Returns
        -------
        FollowRun

        Raises
        ------
        InputError
            ``t`` is not 1-D, ``states`` not 2-D with ``7 L`` columns, or their
            lengths differ.

        Notes
        -----
        Each row goes through :meth:`step_into` under its run-time input rules
        (see :meth:`step`): ticks whose time does not increase or is not finite
        are ignored (counted in ``backward_ticks``), rows with a non-finite
        entry or a quaternion off unit are missing samples.
        """
        import time

        t, states = self._stream_arrays(t, states)
        k = len(t)
        a = self.n_followers
        self.reset()
        # the command's pose, velocity and scalars lead the buffer, in this order: one row copy a tick
        lay = self._layout
        head = self._buffer[: lay["command"]]
        commands = np.empty((k, len(head)))
        clock = time.perf_counter
        rec = self.recognizer.result
        replay = self.settings.synthesis == "dmp"
        # the per-tick numbers into lists, and the times as Python floats: bookkeeping the controller's own
        # tick should not pay for (an item into a NumPy array costs several times an append)
        names = ("demo", "phase", "leader_phase", "nu", "rate", "status", "recognized", "distance", "node",
                 "leader_time", "recognized_demo", "tick_seconds")  # fmt: skip
        lists = {name: [] for name in names}
        (demo, phase, leader_phase, nu, rate, status, recognized, distance, node, leader_time, recognized_demo,
         tick_seconds) = (values.append for values in lists.values())  # fmt: skip
        step = self.step_into
        times = t.tolist()
        for i in range(k):
            start = clock()
            step(times[i], states[i])
            tick_seconds(clock() - start)
            commands[i] = head
            # the follower's own DMP (a blend follower's changes with its heaviest demonstration)
            demo(self.dmp.demo if replay else rec.demo)
            phase(self._phase_out())
            leader_phase(self._leader_phase)
            nu(self._nu)
            rate(self._rate)
            status(self._status)
            recognized(rec.updated)
            distance(rec.distance if rec.status != WAITING else math.nan)
            node(rec.sequence[-1])
            leader_time(rec.time)
            recognized_demo(rec.demo)
            if progress is not None and (i + 1) % 5000 == 0:
                progress(i + 1, k)
        types = {"demo": np.int64, "status": np.int8, "recognized": bool, "node": np.int64, "recognized_demo": np.int64}
        out = {name: np.array(values, dtype=types.get(name, float)) for name, values in lists.items()}
        pose, velocity, scalars = lay["pose"], lay["velocity"], lay["scalars"]
        out["poses"] = np.ascontiguousarray(commands[:, pose:velocity]).reshape(k, a, POSE_SIZE)
        out["velocity"] = np.ascontiguousarray(commands[:, velocity:scalars]).reshape(k, a, 6)
        out["scalars"] = np.ascontiguousarray(commands[:, scalars:])
        return FollowRun(
            t=t,
            backward_ticks=self.backward_ticks,
            gap_ticks=self.gap_ticks,
            guarded_ticks=self.guarded_ticks,
            labels=self.labels,
            **out,
        )

    def _stream_arrays(self, t, states):
        """``t`` (k,) and ``states`` (k, 7 L) as float arrays, or a clear :class:`InputError`."""
        try:
            t = _real_array(t, "t")
        except InputError:
            raise
        except (TypeError, ValueError):
            raise InputError(f"t must be a 1-D array of time stamps (seconds), got {repr(t)[:60]}") from None
        try:
            if isinstance(states, np.ma.MaskedArray):  # a masked entry is a missing sample (as in step)
                _real_array(states.data, "states")
                states = np.ma.filled(np.ma.asarray(states, dtype=float), np.nan)
            states = _real_array(states, "states")
        except InputError:
            raise
        except (TypeError, ValueError):
            raise InputError(f"states must be a 2-D array of leader states, got {repr(states)[:60]}") from None
        if t.ndim != 1:
            raise InputError(f"t must be a 1-D array of time stamps (seconds), got shape {t.shape}")
        size = self._state_shape[0]
        if states.ndim != 2 or states.shape[1] != size:
            raise InputError(
                f"states must have shape (k, {size}): one row per tick, {self._state_rule()}; got shape {states.shape}"
            )
        if len(states) != len(t):
            raise InputError(f"t has {len(t)} time stamps but states has {len(states)} rows: one row per tick")
        return t, states


#: The parts of a follower's command buffer (``Follower._buffer``), in order; the compiled tick finds
#: each one's start at its ``_B_*`` index.
_BUFFER_PARTS = ("pose", "velocity", "scalars", "command", "offset_position", "offset_velocity", "offset_rotation",
                 "offset_spin", "offset_scalars", "offset_scalar_rates", "last_step", "scalar_targets")  # fmt: skip
(_B_POSE, _B_VELOCITY, _B_SCALARS, _B_COMMAND, _B_OFFSET_POSITION, _B_OFFSET_VELOCITY, _B_OFFSET_ROTATION,
 _B_OFFSET_SPIN, _B_OFFSET_SCALARS, _B_OFFSET_SCALAR_RATES, _B_LAST_STEP, _B_SCALAR_TARGETS) = range(12)  # fmt: skip


def _buffer_layout(n_arms, n_scalars):
    """Start of each part of a follower's command buffer (``Follower._buffer``), and its ``size``.

    Per follower arm ``A`` and scalar channel ``S``: the command (pose ``7A``,
    velocity ``6A``, scalars ``S``), the converged target ``7A``, the decaying
    offset from the DMP (position, its velocity, rotation vector, its spin:
    ``3A`` each; scalars and their rates: ``S`` each), the last step's path speeds
    (4) and the scalar channels' targets (``S``, where the compiled tick leaves
    them for the guard's interpolation).
    """
    a, sc = n_arms, n_scalars
    sizes = (7 * a, 6 * a, sc, 7 * a, 3 * a, 3 * a, 3 * a, 3 * a, sc, sc, 4, sc)
    out, start = {}, 0
    for name, size in zip(_BUFFER_PARTS, sizes, strict=True):
        out[name] = start
        start += size
    out["size"] = start
    return out


#: Indices of the settings in the compiled tick's parameter array (:meth:`Follower._tick_parameters`).
_P_RATE_SLEW, _P_MAX_ACCELERATION, _P_SPEED_ADAPTATION, _P_V_MAX, _P_W_MAX, _P_CONVERGENCE_TIME = range(6)


def _python_min(a, b):
    """``min(a, b)`` as Python's builtin has it (the first unless the second is smaller): the same with NaN."""
    return b if b < a else a


def _python_max(a, b):
    """``max(a, b)`` as Python's builtin has it (the first unless the second is larger)."""
    return b if b > a else a


def _tick_loops(buf, lay, a, sc, dt, target, leader_rate, leader_phase, rate, converging, params, scalar_table,
                state, out, j, d, meta, basis_offset, weights, goals, alpha_z, beta_z, crossfade):  # fmt: skip
    """One tick of the replaying follower after recognition, in scalar loops (source of the compiled tick).

    The twin of :meth:`Follower._advance` followed by :meth:`Follower._read_out`
    for a tick of ``dt > 0`` with ``synthesis="dmp"``, with the same operations
    in the same order, so that the two give the same command to the last bit
    (a test checks it): the rate slewed toward ``target`` within the catch-up
    bound and the limits, the DMP step (:func:`coarm.dmp._step_loops`), the
    convergence's decaying offset, the guard and the scalar channels' limits,
    and the velocity limits. Where the guard would interpolate toward a pose
    beyond the velocity limits (a damaged model, a numerical fault) it stops
    before writing the command and says so: :meth:`Follower._fused_tick` then
    finishes the tick with the Python methods.

    Parameters
    ----------
    buf : ndarray, shape (n,)
        The follower's command buffer (``lay``: its parts' starts, by their ``_B_*`` index).
    a, sc : int
        Follower arms and scalar channels.
    dt, target, leader_rate, leader_phase, rate : float
        The tick's step (s, > 0), the rate the speed law asks for, the recognized operator's
        rate, the leader phase, the follower's rate before the tick.
    converging : bool
        Whether the command converges onto the DMP (after a switch).
    params : ndarray, shape (6,)
        rate_slew, max_linear_acceleration, speed_adaptation (1 or 0), max_linear_velocity,
        max_angular_velocity, convergence_time.
    scalar_table : ndarray, shape (S, 4)
        Per scalar channel: demonstrated low and high, rate limit, 1 / rate limit (0: none).
    state, out, j, d, meta, basis_offset, weights, goals, alpha_z, beta_z, crossfade
        The DMP integrator's, as :func:`coarm.dmp._step_loops` takes them.

    Returns
    -------
    rate, nu : float
        The follower's new rate and speed factor.
    converging : bool
    guarded : int
        Ticks to count in ``guarded_ticks`` (the scalar guard acted: 1).
    fallback : bool
        The guard must interpolate: the pose, velocity and scalars of the command are not yet written.
    """
    s_i = 4 * d + 13 * a  # the DMP state's progress clock s
    tau = meta[j, 0]
    v_max, w_max = params[_P_V_MAX], params[_P_W_MAX]
    # path speeds at rate 1 (DMPIntegrator.path_speeds)
    lin = ang = load = 0.0
    for arm in range(a):
        z0, z1, z2 = state[d + 3 * arm], state[d + 3 * arm + 1], state[d + 3 * arm + 2]
        lin = _python_max(lin, z0 * z0 + z1 * z1 + z2 * z2)
        e = 2 * d + 4 * a + 3 * arm
        e0, e1, e2 = state[e], state[e + 1], state[e + 2]
        ang = _python_max(ang, e0 * e0 + e1 * e1 + e2 * e2)
    for k in range(sc):
        r = abs(state[d + 3 * a + k]) * scalar_table[k, 3]
        if r > load:
            load = r
    lin, ang, load = math.sqrt(lin) / tau, math.sqrt(ang) / tau, load / tau
    # the rate (Follower._advance)
    step = params[_P_RATE_SLEW] * dt
    if params[_P_MAX_ACCELERATION] > 0.0 and lin > 0.0:
        step = _python_min(step, params[_P_MAX_ACCELERATION] * dt / lin)
    if target > 0.0 and params[_P_SPEED_ADAPTATION] > 0.0:
        behind = (leader_phase - state[s_i] / tau) * tau
        if behind > 0.0:
            half = 0.5 * step
            excess = _python_min(behind / dt, math.sqrt(2.0 * step * behind / dt + half * half) - half)
            if target > leader_rate + excess:
                target = leader_rate + excess
    if target > rate + step:
        rate += step
    elif target < rate - step:
        rate -= step
    else:
        rate = target
    rate = _python_min(rate, _rate_limit_loops(lin, ang, load, v_max, w_max))
    last = lay[_B_LAST_STEP]
    d_lin, d_ang, d_load = lin - buf[last], ang - buf[last + 1], load - buf[last + 3]
    if buf[last + 2] > 1e-9:
        grow = rate * dt / buf[last + 2]
        if d_lin > 0.0 or d_ang > 0.0:
            grown_lin = lin + _python_max(d_lin, 0.0) * grow
            grown_ang = ang + _python_max(d_ang, 0.0) * grow
            rate = _python_min(rate, _rate_limit_loops(grown_lin, grown_ang, 0.0, v_max, w_max))
        if d_load > 0.0:
            grown = load + d_load * grow
            if rate * grown > 1.0:
                rate = 1.0 / grown
    buf[last], buf[last + 1], buf[last + 2], buf[last + 3] = lin, ang, rate * dt, load
    nu = 1.0 / rate if rate > 1.0 / NU_HALTED else NU_HALTED
    _step_kernel(state, dt, 0.0 if nu >= NU_HALTED else 1.0 / nu, j, d, a, meta, basis_offset, weights, goals,
                 alpha_z, beta_z, crossfade, out)  # fmt: skip
    # the command (Follower._read_out)
    pose, vel, scal, cmd = lay[_B_POSE], lay[_B_VELOCITY], lay[_B_SCALARS], lay[_B_COMMAND]
    target_start = 0  # the DMP's pose in its read-out, or the converged target in the buffer
    source = out
    if converging:
        # the offset's exact critically damped decay (Follower._decay_offset)
        w = 1.0 / params[_P_CONVERGENCE_TIME]
        c = math.exp(-w * dt)
        wdt = w * dt
        size = 0.0
        parts = ((_B_OFFSET_POSITION, _B_OFFSET_VELOCITY, 3 * a), (_B_OFFSET_ROTATION, _B_OFFSET_SPIN, 3 * a),
                 (_B_OFFSET_SCALARS, _B_OFFSET_SCALAR_RATES, sc))  # fmt: skip
        for e_part, v_part, n in parts:
            e0, v0 = lay[e_part], lay[v_part]
            for i in range(n):
                ei, vi = buf[e0 + i], buf[v0 + i]
                drive = vi + w * ei
                ei = (ei + drive * dt) * c
                vi = (vi - wdt * drive) * c
                buf[e0 + i], buf[v0 + i] = ei, vi
                size = _python_max(_python_max(size, abs(ei)), abs(vi) / w)
        if size < 1e-9:
            for i in range(lay[_B_OFFSET_POSITION], lay[_B_LAST_STEP]):  # every part of the offset
                buf[i] = 0.0
            converging = False
        # the DMP pose plus the offset, exp(rotation / 2) * q_dmp (Follower._converged_target)
        for arm in range(a):
            e, r = lay[_B_OFFSET_POSITION] + 3 * arm, lay[_B_OFFSET_ROTATION] + 3 * arm
            hx, hy, hz = 0.5 * buf[r], 0.5 * buf[r + 1], 0.5 * buf[r + 2]
            angle = math.sqrt(hx * hx + hy * hy + hz * hz)
            sinc = math.sin(angle) / angle if angle > 1e-6 else 1.0 - angle * angle / 6.0
            w1, x1, y1, z1 = math.cos(angle), hx * sinc, hy * sinc, hz * sinc
            p = 7 * arm
            w2, x2, y2, z2 = out[p + 3], out[p + 4], out[p + 5], out[p + 6]
            o = cmd + 7 * arm
            buf[o] = out[p] + buf[e]
            buf[o + 1] = out[p + 1] + buf[e + 1]
            buf[o + 2] = out[p + 2] + buf[e + 2]
            buf[o + 3] = w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2
            buf[o + 4] = w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2
            buf[o + 5] = w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2
            buf[o + 6] = w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2
        target_start = cmd
        source = buf
    for i in range(6 * a):
        buf[vel + i] = out[7 * a + i]
    targets = lay[_B_SCALAR_TARGETS]
    for k in range(sc):
        buf[targets + k] = state[3 * a + k]
    if converging:
        for arm in range(a):
            for m in range(3):
                buf[vel + 6 * arm + m] += buf[lay[_B_OFFSET_VELOCITY] + 3 * arm + m]
                buf[vel + 6 * arm + 3 + m] += buf[lay[_B_OFFSET_SPIN] + 3 * arm + m]
        for k in range(sc):
            buf[targets + k] = buf[targets + k] + buf[lay[_B_OFFSET_SCALARS] + k]
    # the guard (Follower._guard): every arm within the velocity limits, or the Python guard interpolates
    for arm in range(a):
        p, q = target_start + 7 * arm, pose + 7 * arm
        dx, dy, dz = source[p] - buf[q], source[p + 1] - buf[q + 1], source[p + 2] - buf[q + 2]
        step_length = math.sqrt(dx * dx + dy * dy + dz * dz)
        dot = abs(source[p + 3] * buf[q + 3] + source[p + 4] * buf[q + 4] + source[p + 5] * buf[q + 5]
                  + source[p + 6] * buf[q + 6])  # fmt: skip
        angle = 2.0 * math.acos(_python_min(dot, 1.0)) if dot == dot else math.inf
        fine = step_length == step_length and (v_max <= 0.0 or step_length <= v_max * dt * (1.0 + 1e-6) + 1e-12)
        fine = fine and (w_max <= 0.0 or angle <= w_max * dt * (1.0 + 1e-6) + 1e-12)
        if not fine:
            return rate, nu, converging, 0, True
    for arm in range(a):
        for m in range(7):
            buf[pose + 7 * arm + m] = source[target_start + 7 * arm + m]
    # the scalar channels (Follower._command_scalars)
    limited = False
    for k in range(sc):
        x, old = buf[targets + k], buf[scal + k]
        low, high, limit = scalar_table[k, 0], scalar_table[k, 1], scalar_table[k, 2]
        if not low <= x <= high:
            if x != x:
                x = old
                limited = True
            else:
                x = low if x < low else high
        reach = limit * dt
        slack = reach * (1.0 + 1e-6) + 1e-12
        if x - old > slack:
            x, limited = old + reach, True
        elif old - x > slack:
            x, limited = old - reach, True
        buf[scal + k] = x
    # the velocity limits (Follower._limit_velocity)
    for arm in range(a):
        v = vel + 6 * arm
        speed = math.sqrt(buf[v] * buf[v] + buf[v + 1] * buf[v + 1] + buf[v + 2] * buf[v + 2])
        spin = math.sqrt(buf[v + 3] * buf[v + 3] + buf[v + 4] * buf[v + 4] + buf[v + 5] * buf[v + 5])
        if v_max > 0.0 and speed > v_max:
            f = v_max / speed
            for m in range(3):
                buf[v + m] *= f
        if w_max > 0.0 and spin > w_max:
            f = w_max / spin
            for m in range(3, 6):
                buf[v + m] *= f
    return rate, nu, converging, 1 if limited else 0, False


def _rate_limit_loops(lin, ang, load, v_max, w_max):
    """:meth:`Follower._rate_limit`: the highest rate within the limits (``inf``: none); the compiled tick's too."""
    # as min(limit, x), Python's builtin, does it, and with no call: this runs as Python too (the methods')
    limit = math.inf
    if v_max > 0.0 and lin > 0.0:
        limit = v_max / lin
    if w_max > 0.0 and ang > 0.0:
        x = w_max / ang
        if x < limit:
            limit = x
    if load > 0.0:
        x = 1.0 / load
        if x < limit:
            limit = x
    return limit


_rate_limit = _rate_limit_loops  # the methods' (Python floats)
_python_min_kernel, _python_max_kernel = jit(_python_min), jit(_python_max)
_rate_limit_kernel = jit(_rate_limit_loops)
if _python_min_kernel is not None:
    # the tick's source calls these names: bind them to the compiled versions before compiling it
    _python_min, _python_max, _rate_limit_loops = _python_min_kernel, _python_max_kernel, _rate_limit_kernel  # noqa: F811
_tick_kernel = jit(_tick_loops)


def _real_array(values, name):
    """``values`` as a float array; :class:`InputError` for complex numbers, text, booleans or objects.

    As the per-tick checks do: ``np.asarray(..., dtype=float)`` would drop an imaginary part with
    only a warning and read ``"0.5"`` or ``True`` as numbers.
    """
    raw = np.asarray(values)
    if raw.dtype.kind not in "fiu":
        raise InputError(f"{name} must be real numbers (float), got an array of {raw.dtype}")
    return np.asarray(raw, dtype=float)


def _pose_rate(old, new, dt):
    """The velocity that takes pose ``old`` to ``new`` (7 floats each) in ``dt`` seconds.

    Returns
    -------
    list of 6 float
        Linear (m/s) and angular velocity (rad/s, world frame: ``new = exp(w dt / 2) old``).
    """
    x, y, z = _rotation_between(new[3:], old[3:])
    return [(new[0] - old[0]) / dt, (new[1] - old[1]) / dt, (new[2] - old[2]) / dt, x / dt, y / dt, z / dt]


def _rotation_between(p, q):
    """The rotation vector of ``p * conj(q)`` on its near side (4 floats each, w first), in floats.

    As geometry's ``quaternion_product`` and ``quaternion_log`` compute it, without their arrays:
    this runs on a switch's tick and wherever the guard moves a pose, which are short of time.

    Returns
    -------
    tuple of 3 float
        Radians, world frame: ``p = exp(r / 2) q``.
    """
    w1, x1, y1, z1 = p
    w2, x2, y2, z2 = q[0], -q[1], -q[2], -q[3]
    w = w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2
    x = w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2
    y = w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2
    z = w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2
    if w < 0.0:
        w, x, y, z = -w, -x, -y, -z
    norm_u = math.sqrt(x * x + y * y + z * z)
    scale = 2.0 * math.atan2(norm_u, min(w, 1.0)) / norm_u if norm_u > _LOG_SMALL else 2.0
    return x * scale, y * scale, z * scale


def _time_stamp(t):
    """A tick's time stamp as a Python float, or a clear :class:`InputError` (not one real number)."""
    if isinstance(t, float):
        return float(t)
    if not isinstance(t, (bool, np.bool_)) and isinstance(t, (int, np.integer, np.floating)):
        return float(t)
    if isinstance(t, np.ndarray) and t.shape == () and t.dtype.kind in "iuf":
        return float(t)
    got = f"an array of shape {t.shape}" if isinstance(t, np.ndarray) else f"{type(t).__name__} {repr(t)[:40]}"
    raise InputError(f"time stamp t must be one real number (seconds), got {got}")


def catch_up_limit(leader_phase, progress, duration, tempo, dt, deceleration):
    """The highest rate at which a follower behind the leader can still stop short of passing it.

    The speed law's catch-up gain (up to ``1 / nu_min``) takes the rate above
    the leader's tempo; the rate comes back down no faster than its slew
    limit, so a follower that catches up at full gain runs on past the leader
    while it slows (measured: 0.107 of the task ahead after a switch, 0.044
    after a slow start at 1.5x). The excess over the tempo is therefore kept
    to what can be braked away within the gap: ``e^2 / (2 a) + e dt / 2 <= g``
    (``g`` demonstration seconds behind, ``a`` the deceleration, the second
    term the tick's own travel), and within one tick's travel of the gap (a
    0.22 s tick of a 0.3 s task took the follower from phase 0 to 1 with the
    leader at 0.41).

    Parameters
    ----------
    leader_phase, progress : float
        The leader's phase and the follower's progress, in ``[0, 1]``.
    duration : float
        The demonstration's ``tau_j``, seconds.
    tempo : float
        The leader's tempo, demonstration seconds per second.
    dt : float
        The tick, seconds (> 0).
    deceleration : float
        How fast the rate can come down, 1/s (the slew limit this tick).

    Returns
    -------
    float
        Demonstration seconds per second; ``inf`` for a follower level with or ahead of the leader (the speed law
        slows it there).
    """
    behind = (leader_phase - progress) * duration
    if behind <= 0.0:
        return math.inf
    half = 0.5 * deceleration * dt
    return tempo + min(behind / dt, math.sqrt(2.0 * deceleration * behind + half * half) - half)


def scalar_channel_limits(dmps):
    """Each scalar channel's demonstrated range and fastest demonstrated rate, over all demonstrations.

    The rate is the largest ``|Δvalue / Δt|`` between consecutive samples of one
    demonstration (none across the boundary between two). Measured on the
    samples, not the fitted DMP: noise in a recording can only make it larger,
    so the limit never slows a replay of what was demonstrated.

    Parameters
    ----------
    dmps : FollowerDMPs

    Returns
    -------
    low, high : ndarray, shape (n_scalars,)
        Smallest and largest demonstrated value, in the channel's unit.
    fastest : ndarray, shape (n_scalars,)
        Channel units per second (0 for a channel demonstrated at one value).
    """
    values = dmps.sample_value[:, 3 * dmps.n_arms : dmps.n_linear]
    if not values.shape[1]:
        return np.zeros(0), np.zeros(0), np.zeros(0)
    step = np.abs(np.diff(values, axis=0))
    dt = np.diff(dmps.sample_elapsed)
    same = np.ones(len(dt), bool)
    same[dmps.sample_offset[1:-1] - 1] = False  # the step from one demonstration's last sample to the next one's first
    same &= dt > 0.0
    rates = step[same] / dt[same, None]
    fastest = rates.max(axis=0) if len(rates) else np.zeros(values.shape[1])
    return values.min(axis=0), values.max(axis=0), fastest


def follower_path_arc(dmps):
    """Length of each demonstration's follower path up to each of its samples.

    Summed over follower arms in the distance :func:`nearest_progress` uses
    (position in metres plus ``DEFAULT_ORIENTATION_WEIGHT`` per radian), from
    zero at each demonstration's first sample.

    Parameters
    ----------
    dmps : FollowerDMPs

    Returns
    -------
    ndarray, shape (n_samples,)
        Metres-equivalent, aligned with ``dmps.sample_elapsed``.
    """
    value, a, d = dmps.sample_value, dmps.n_arms, dmps.n_linear
    pos = value[:, : 3 * a].reshape(-1, a, 3)
    quat = value[:, d:].reshape(-1, a, 4)
    step = np.linalg.norm(np.diff(pos, axis=0), axis=2) + DEFAULT_ORIENTATION_WEIGHT * quaternion_angle(
        quat[1:], quat[:-1]
    )
    step = np.concatenate([[0.0], step.sum(axis=1)])
    step[dmps.sample_offset[:-1]] = 0.0  # no length from one demonstration's last sample to the next one's first
    arc = np.cumsum(step)
    return arc - np.repeat(arc[dmps.sample_offset[:-1]], np.diff(dmps.sample_offset))


def nearest_progress(dmps, demo, poses, elapsed, window, backend="numpy", arc=None, skip=0.0):
    """Progress in a demonstration whose follower pose is nearest to given poses, near a time.

    Candidates are the demonstrated follower samples from ``window`` seconds
    before ``elapsed`` on, and ahead of ``elapsed`` only as far as the follower
    path moves ``skip`` from there (``arc``, :func:`follower_path_arc`; none
    without it): a follower put further along than the leader halts there and
    never makes the motion in between, so it may skip a dwell or a few
    millimetres, not a motion (a path that passes near where the follower
    stands only later in the task). The distance is summed over follower arms
    (position in metres plus ``DEFAULT_ORIENTATION_WEIGHT``, 0.03 m, per
    radian), and ties (a follower at rest over a stretch of the demonstration)
    go to the sample nearest in time to ``elapsed``.

    Parameters
    ----------
    dmps : FollowerDMPs
    demo : int
    poses : ndarray, shape (A, 7)
    elapsed : float
        Seconds into the demonstration where the leader is.
    window : float
        Seconds.
    backend : {"numpy", "numba"}
        The compiled search where numba is installed, else the NumPy one.
    arc : ndarray, shape (n_samples,), optional
        :func:`follower_path_arc` of ``dmps``.
    skip : float
        Most follower path (metres-equivalent) a candidate ahead of ``elapsed`` may skip.

    Returns
    -------
    float
        Progress ``s / tau_j`` in ``[0, 1]``.
    """
    lo, hi = int(dmps.sample_offset[demo]), int(dmps.sample_offset[demo + 1])
    te = dmps.sample_elapsed[lo:hi]
    a = lo + int(np.searchsorted(te, elapsed - window, side="left"))
    b = lo + int(np.searchsorted(te, elapsed, side="right"))
    if arc is not None and skip > 0.0 and lo < b < hi:
        ahead = lo + int(np.searchsorted(arc[lo:hi], arc[b - 1] + skip, side="right"))
        b = max(b, min(ahead, lo + int(np.searchsorted(te, elapsed + window, side="right"))))
    if b <= a:
        return float(min(max(elapsed / dmps.duration[demo], 0.0), 1.0))
    if backend == "numba" and _NEAREST_KERNEL is not None:
        best = _NEAREST_KERNEL(dmps.sample_value, dmps.sample_elapsed, a, b, poses, dmps.n_arms, dmps.n_linear, elapsed)
    else:
        best = _nearest_sample(dmps.sample_value, dmps.sample_elapsed, a, b, poses, dmps.n_arms, dmps.n_linear, elapsed)
    return float(min(max(dmps.sample_elapsed[best] / dmps.duration[demo], 0.0), 1.0))


#: Follower poses within this of the nearest one (m-equivalent) tie; the tie nearest the leader's time wins.
_NEAREST_TIE = 1e-4


def _nearest_sample(value, elapsed_all, a, b, poses, n_arms, d, elapsed):
    """Index in ``a:b`` of the follower sample nearest to ``poses`` (NumPy reference of the kernel)."""
    block = value[a:b]
    pos = block[:, : 3 * n_arms].reshape(-1, n_arms, 3)
    quat = block[:, d:].reshape(-1, n_arms, 4)
    dist = np.linalg.norm(pos - poses[None, :, :3], axis=2) + DEFAULT_ORIENTATION_WEIGHT * quaternion_angle(
        quat, poses[None, :, 3:]
    )
    cost = dist.sum(axis=1)
    ties = np.flatnonzero(cost <= cost.min() + _NEAREST_TIE)
    return a + int(ties[np.argmin(np.abs(elapsed_all[a + ties] - elapsed))])


def _nearest_sample_loops(value, elapsed_all, a, b, poses, n_arms, d, elapsed):
    """:func:`_nearest_sample` as loops (compiled with numba): the best cost, then the tie nearest in time."""
    best = np.inf
    chosen, gap = a, np.inf
    for sweep in range(2):  # 0: the best cost; 1: among costs within the tie of it, the nearest in time
        for i in range(a, b):
            c = 0.0
            for k in range(n_arms):
                dx = value[i, 3 * k] - poses[k, 0]
                dy = value[i, 3 * k + 1] - poses[k, 1]
                dz = value[i, 3 * k + 2] - poses[k, 2]
                o = d + 4 * k
                dot = abs(
                    value[i, o] * poses[k, 3] + value[i, o + 1] * poses[k, 4] + value[i, o + 2] * poses[k, 5]
                    + value[i, o + 3] * poses[k, 6]
                )  # fmt: skip
                angle = 2.0 * math.acos(min(dot, 1.0))
                c += math.sqrt(dx * dx + dy * dy + dz * dz) + DEFAULT_ORIENTATION_WEIGHT * angle
            if sweep == 0:
                best = min(best, c)
            elif c <= best + 1e-4 and abs(elapsed_all[i] - elapsed) < gap:
                gap = abs(elapsed_all[i] - elapsed)
                chosen = i
    return chosen


_NEAREST_KERNEL = jit(_nearest_sample_loops)


__all__ = [
    "FOLLOWER_STATUS",
    "Follower",
    "FollowerCommand",
    "FollowerSettings",
    "FollowRun",
    "NU_HALTED",
    "TRACKING",
    "follower_path_arc",
    "nearest_progress",
    "scalar_channel_limits",
    "slerp",
    "speed_factor",
]
