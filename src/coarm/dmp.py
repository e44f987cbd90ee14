"""Follower motion as Dynamic Movement Primitives that step online at any speed (DESIGN §4.4).

Every follower demonstration ``j`` (duration ``tau_j``) is encoded as DMPs: one
discrete 1-D DMP per position coordinate of every follower arm and per scalar
channel (e.g. ``grasper``), ``D = 3 n_arms + n_scalars`` channels, and one
quaternion DMP per follower arm for its orientation (Ude, Nemec, Petric and
Morimoto, ICRA 2014), ``A = n_arms`` of them.

Speed
-----
The speed factor ``nu`` is the paper's: it multiplies the time constant,
``tau = tau_j nu``. ``nu = 1`` replays at demonstration speed, ``nu = 2`` at half
speed, ``nu = inf`` halts, ``nu = 0.1`` is ten times faster. Internally the
integrator uses the *rate* ``r = 1 / nu`` (demonstration seconds per wall-clock
second), so that a halt is ``r = 0`` rather than an infinity.

The phase is a state, never computed from wall time, so ``nu`` may change at
every tick without any jump. The equations, with ``k = r h / tau_j`` for an
integration step of ``h`` wall seconds (DESIGN §4.4)::

    s   <- s + r h                                  clock: demonstration seconds travelled
    x    = exp(-alpha_x s / tau_j)                  phase, alpha_x = ln 100; progress s / tau_j
    dz   = k (alpha_z (beta_z (g - y) - z) + f(x))  1-D channels;  dy = k z
    deta = k (alpha_z (beta_z 2 log(g * conj(q)) - eta) + f_o(x))   orientation
    q    = exp(k eta / 2) * q

with ``beta_z = alpha_z / 4`` (critical damping). ``z = tau_j dy/ds`` and
``eta = tau_j omega_s`` are velocities with respect to *demonstration* time,
scaled by ``tau_j``: they do not depend on ``nu``. The commanded velocities are
``dy/dt = r z / tau_j`` and ``omega = r eta / tau_j``. A change of ``nu`` thus
changes the commanded velocity in proportion and the position not at all: the
path in ``s`` is the same whatever the speed profile (up to the discretization).
Smoothness of ``nu`` itself is the caller's job (the follower controller
rate-limits it).

The equations are integrated by velocity Verlet (kick-drift-kick) with the
damping of the second kick implicit: second-order accurate also when ``k``
changes every tick, unconditionally stable in the damping, one forcing-term
evaluation per step (kept in the state for the next), and ``z`` is the
velocity at the current state, so a reset takes the demonstrated velocity as it
is. A tick whose demonstration-time advance ``r dt`` exceeds ``max_substep``
(fast replay) is split into equal substeps.

Forcing term
------------
``f(x) = x sum_i w_i psi_i / sum_i psi_i`` with Gaussian basis functions
``psi_i = exp(-h (p - c_i)^2)`` centred at ``c_i = i / (N - 1)`` along the
progress ``p = -ln(x) / alpha_x = s / tau_j`` (the phase's logarithm), so that
consecutive centres are ``tau_j / (N - 1)`` seconds of demonstration apart
whatever the phase's exponential decay: the basis count sets a time resolution
with a physical meaning (``basis_per_second``), the same over the whole
demonstration and in every demonstration. The width ``h`` follows from the
spacing: a basis function has the value ``basis_overlap`` at its neighbours'
centres. Functions further than a few spacings away contribute less than 1e-17
relative and are not evaluated.

Fitting
-------
Targets ``f = tau_j^2 ydd - alpha_z (beta_z (g - y) - tau_j yd)`` (orientation:
``omega`` from ``2 log(q_{i+1} * conj(q_i))``, second-order central differences
on the recorded, possibly non-uniform time stamps; no resampling), goal ``g`` =
the last sample, solved by ridge least squares on the normalized basis
features, each sample weighted by the time it spans. A demonstration has at most
one basis function per two samples (:func:`basis_count`). Each sample's features
fill a window of consecutive basis functions, so the normal equations are
banded and a banded Cholesky factorization solves them in time and memory
linear in the basis count; singular normal equations (no regularization and
basis functions with too few samples near them) are an :class:`InputError`.

Switching
---------
:meth:`DMPIntegrator.switch` changes to another demonstration's DMP while
keeping the state (positions, orientations and physical velocities continuous:
``z`` and ``eta`` are rescaled by ``tau_new / tau_old``) and sets the progress.
The acceleration is cross-faded over ``crossfade_time`` wall seconds with a
smoothstep: from the drive (forcing term plus goal attraction) the old DMP had
at the switch, held, to the new DMP's live drive. The commanded acceleration is
therefore continuous across a switch, also one made during a cross-fade, and
never leaves the range spanned by the old and new DMP's accelerations.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ._settings import SettingsBase, setting
from .compiled import BACKENDS, jit, resolve_backend
from .errors import InputError, ModelFileError, SettingsError
from .geometry import (
    quaternion_conjugate,
    quaternion_log,
    quaternion_product,
    slerp,
)

#: Phase decay: the phase is 0.01 at the end of the demonstration.
ALPHA_X = math.log(100.0)
#: Basis functions whose weight relative to the nearest one is below this are not evaluated.
BASIS_TRUNCATION = 1e-17
#: Stability margin of the integrator: substeps keep ``k alpha_z`` at or below this.
_MAX_K_ALPHA = 0.5
#: Version of the ``dmp.*`` arrays in a model file.
FORMAT_VERSION = 1


@dataclass(frozen=True)
class DMPSettings(SettingsBase):
    """Settings of follower DMP fitting and online integration.

    ``basis_per_second`` is a time resolution: the default 8 (one basis
    function every 0.125 s of demonstration) resolves the fastest features of
    hand-guided motion -- a grasper closing in 0.4 s, a 0.6 s reach -- while
    leaving ~16 samples per basis function at 125 Hz (~4 at 30 Hz), so the
    least squares stay well determined. Measured on 20 s demonstrations with
    such graspers: 6 per second leaves the grasper at 0.6-0.9 % of its range
    (RMS), too close to a 1 % target; 8 per second gives 0.15 %, with 0.02 mm
    and 0.005 degrees of path error; 4 per second 2-2.6 %. Whatever
    ``basis_per_second`` or ``n_basis`` ask for, a demonstration gets at most one
    basis function per two of its samples (:func:`basis_count`): more would leave
    the least squares under-determined.
    """

    basis_per_second: float = setting(
        8.0,
        "basis functions per second of demonstration: the forcing term's time resolution (at most one per two samples)",
        unit="1/s",
        low=0.0,
        high=1000.0,
        low_open=True,
    )
    n_basis: int = setting(
        0,
        "basis functions per demonstration and channel; 0 = from basis_per_second (at most one per two samples)",
        low=0,
        high=100000,
    )
    basis_overlap: float = setting(
        0.5, "value of a basis function at its neighbours' centres (sets the widths)", low=0.05, high=0.95
    )
    alpha_z: float = setting(
        25.0, "DMP damping gain; the stiffness is alpha_z/4 (critical damping)", low=0.0, high=1e4, low_open=True
    )
    regularization: float = setting(
        1e-6, "ridge regularization, relative to the mean diagonal of the normal equations", low=0.0, high=1e6
    )
    crossfade_time: float = setting(
        0.075, "wall-clock time over which a switch between demos blends the drive", unit="s", low=0.0, high=10.0
    )
    max_substep: float = setting(
        0.01,
        "most demonstration time one integration substep advances (fast replay substeps)",
        unit="s",
        low=1e-5,
        high=1.0,
    )
    backend: str = setting("auto", "per-tick kernel: auto, numpy or numba", choices=BACKENDS)

    def _check(self):
        if self.n_basis == 1:
            raise SettingsError("setting n_basis must be 0 (from basis_per_second) or at least 2, got 1")

    @property
    def beta_z(self):
        """Stiffness gain ``alpha_z / 4`` (critically damped transformation system)."""
        return self.alpha_z / 4.0


# ---------------------------------------------------------------------------------------
# basis functions
# ---------------------------------------------------------------------------------------


def basis_count(duration, settings, n_samples=None):
    """Number of basis functions for a demonstration.

    Parameters
    ----------
    duration : float
        ``tau_j``, seconds.
    settings : DMPSettings
    n_samples : int, optional
        The demonstration's sample count, which caps the count (see Notes).
        Without it (``None``), uncapped.

    Returns
    -------
    int
        ``settings.n_basis`` if set, else ``ceil(basis_per_second * duration) + 1``
        (so the spacing is at most ``1 / basis_per_second`` seconds), at least 2
        and at most ``max(2, n_samples // 2)``.

    Notes
    -----
    The cap, one basis function per two samples: ``N`` basis functions have ``N``
    weights per channel and ``n`` samples give ``n`` equations, so beyond ``N = n``
    the least squares are under-determined (the unregularized normal equations
    are singular and the regularization alone decides the weights). ``N = n`` is
    determined only for evenly spaced samples: recorded time stamps jitter, and
    two samples much closer than the basis spacing count nearly as one equation
    (measured: a 5 Hz copy of a built-in demonstration whose last sample is 16 ms
    after the one before is singular at ``N = n`` without regularization). At
    ``N = n / 2`` the fit stays over-determined by a factor of two, the
    unregularized normal equations of evenly spaced samples have condition number
    ~600 (default overlap, 100-2000 samples), and the basis spacing, two sample
    periods, is still the shortest period the samples can represent (their
    Nyquist period). The 125 Hz built-in (16 samples per basis function) and 30 Hz JIGSAWS
    (4) demonstrations stay below the cap at the default 8 per second.
    """
    if settings.n_basis:
        count = int(settings.n_basis)
    else:
        count = max(2, int(math.ceil(settings.basis_per_second * duration - 1e-9)) + 1)
    if n_samples is not None:
        count = min(count, max(2, int(n_samples) // 2))
    return count


def basis_width(n_basis, overlap):
    """Width ``h`` (per progress squared) at which a basis function is ``overlap`` at its neighbours."""
    spacing = 1.0 / (n_basis - 1)
    return math.log(1.0 / overlap) / spacing**2


def basis_window(n_basis, width):
    """Half-width ``K`` (in basis functions) of the evaluated window around the nearest centre.

    Parameters
    ----------
    n_basis : int
    width : float
        ``h`` from :func:`basis_width`.

    Returns
    -------
    int
        Centres more than ``K`` spacings away weigh less than
        :data:`BASIS_TRUNCATION` relative to the nearest one.
    """
    log_overlap = width / (n_basis - 1) ** 2  # ln(1 / overlap)
    return int(math.ceil(math.sqrt(math.log(1.0 / BASIS_TRUNCATION) / log_overlap))) + 1


def basis_features(progress, n_basis, width):
    """Normalized basis features ``psi_i / sum psi`` as a sparse matrix.

    Parameters
    ----------
    progress : ndarray, shape (n,)
        ``s / tau_j`` of each sample, >= 0 (values past 1 are evaluated at 1).
    n_basis : int
    width : float

    Returns
    -------
    features : scipy.sparse.csr_matrix, shape (n, n_basis)
        Rows sum to 1; only the window of :func:`basis_window` is filled,
        exactly as the online integrator evaluates it.
    """
    import scipy.sparse  # fit time only: the control path never needs scipy

    # past the end (progress > 1) the last basis function carries on alone
    progress = np.minimum(np.asarray(progress, dtype=float), 1.0)
    n = len(progress)
    window = basis_window(n_basis, width)
    nearest = np.clip(np.floor(progress * (n_basis - 1) + 0.5), 0, n_basis - 1).astype(np.int64)
    offsets = np.arange(-window, window + 1)
    cols = nearest[:, None] + offsets[None, :]
    valid = (cols >= 0) & (cols < n_basis)
    cols = np.clip(cols, 0, n_basis - 1)
    centres = cols / (n_basis - 1)
    psi = np.where(valid, np.exp(-width * (progress[:, None] - centres) ** 2), 0.0)
    psi /= psi.sum(axis=1, keepdims=True)
    rows = np.repeat(np.arange(n), len(offsets))
    m = scipy.sparse.coo_matrix((psi.ravel(), (rows, cols.ravel())), shape=(n, n_basis))
    return m.tocsr()


# ---------------------------------------------------------------------------------------
# fitting
# ---------------------------------------------------------------------------------------


def _rotation_increments(q):
    """``2 log(q_{i+1} * conj(q_i))`` along the first axis, the short way. (n, ..., 4) -> (n-1, ..., 3)."""
    d = quaternion_product(q[1:], quaternion_conjugate(q[:-1]))
    d = np.where(d[..., :1] < 0.0, -d, d)
    return 2.0 * quaternion_log(d)


def angular_velocity(t, q):
    """Angular velocity of a quaternion sequence (world frame), second order on non-uniform samples.

    Parameters
    ----------
    t : ndarray, shape (n,)
        Strictly increasing time stamps, seconds, ``n >= 2``.
    q : ndarray, shape (n, ..., 4)
        Unit quaternions, sign-continuous along the first axis.

    Returns
    -------
    omega : ndarray, shape (n, ..., 3)
        rad/s, such that ``q(t + h) ~ exp(h omega / 2) * q(t)``.
    """
    t = np.asarray(t, dtype=float)
    inc = _rotation_increments(np.asarray(q, dtype=float))
    h = np.diff(t)
    extra = (slice(None),) + (None,) * (inc.ndim - 1)
    omega = np.empty((len(t),) + inc.shape[1:])
    omega[0] = inc[0] / h[0]
    omega[-1] = inc[-1] / h[-1]
    if len(t) > 2:
        hp, hm = h[1:], h[:-1]
        omega[1:-1] = ((hm / hp)[extra] * inc[1:] + (hp / hm)[extra] * inc[:-1]) / (hp + hm)[extra]
    return omega


def _sample_weights(t):
    """Time each sample spans (trapezoid rule), normalized to sum to 1."""
    h = np.diff(t)
    w = np.zeros(len(t))
    w[:-1] += 0.5 * h
    w[1:] += 0.5 * h
    return w / w.sum()


#: The fit refuses normal equations whose Cholesky pivots (squared) span more than this ratio:
#: their condition number is at least the inverse, and the weights would be rounding noise.
_SINGULAR_PIVOT_RATIO = 1e-13


def _solve_normal_equations(gram, rhs, regularization, window):
    """Solve the ridge normal equations ``(G + lambda I) v = b`` of the weight fit, banded.

    Every sample's features fill a window of ``2 window + 1`` consecutive basis
    functions (:func:`basis_features`), so ``G`` is exactly banded with half-bandwidth
    ``2 window``: a banded Cholesky factorization solves it in time and memory
    linear in the basis count (the same system a dense solve would; the weights
    agree to rounding).

    Parameters
    ----------
    gram : scipy.sparse matrix, shape (N, N)
        ``G``, symmetric positive semi-definite.
    rhs : ndarray, shape (N, C)
    regularization : float
        ``lambda`` relative to the mean diagonal of ``G``.
    window : int
        :func:`basis_window` of the features.

    Returns
    -------
    ndarray, shape (N, C)

    Raises
    ------
    numpy.linalg.LinAlgError
        The (regularized) normal equations are singular or numerically so.
    """
    import scipy.linalg

    n_basis = gram.shape[0]
    u = min(2 * window, n_basis - 1)
    # upper banded storage (scipy.linalg.cholesky_banded): ab[u + i - j, j] = G[i, j] for i <= j
    ab = np.zeros((u + 1, n_basis))
    for k in range(u + 1):
        ab[u - k, k:] = gram.diagonal(k)
    entries = gram.tocoo()
    if np.any(np.abs(entries.row - entries.col)[entries.data != 0.0] > u):
        raise AssertionError("the normal equations are wider than the basis window")  # a bug, never the input
    diag = ab[u]
    ridge = regularization * float(np.mean(diag))
    diag += max(ridge, 1e-300)
    try:
        chol = scipy.linalg.cholesky_banded(ab, lower=False, check_finite=False)
    except np.linalg.LinAlgError:
        raise np.linalg.LinAlgError("the normal equations are singular") from None
    pivots = chol[u] ** 2
    if not pivots.min() > _SINGULAR_PIVOT_RATIO * pivots.max():
        raise np.linalg.LinAlgError("the normal equations are numerically singular")
    v = scipy.linalg.cho_solve_banded((chol, False), rhs, check_finite=False)
    if not np.all(np.isfinite(v)):
        raise np.linalg.LinAlgError("the weights are not finite numbers")
    return v


def fit_dmp(t, values, quaternions, settings=None):
    """Fit the DMPs of one demonstration's follower channels.

    Parameters
    ----------
    t : ndarray, shape (n,)
        Time stamps, seconds, strictly increasing (need not be uniform).
    values : ndarray, shape (n, D)
        1-D channels: positions (metres) and scalar channels.
    quaternions : ndarray, shape (n, A, 4)
        Unit quaternions ``[w, x, y, z]``, sign-continuous along the samples.
    settings : DMPSettings, optional

    Returns
    -------
    dict
        ``weights`` (N, D + 3A): forcing-term weights per basis function,
        1-D channels first, then ``x y z`` of each arm's orientation forcing;
        ``goal`` (D + 4A,): last values then last quaternions;
        ``rate`` (n, D + 3A): demonstrated velocities (units/s and rad/s);
        ``width`` (float): ``h``; ``elapsed`` (n,): ``t - t[0]``.
    """
    import scipy.sparse  # fit time only: the control path never needs scipy

    settings = DMPSettings() if settings is None else settings
    t = np.asarray(t, dtype=float)
    values = np.asarray(values, dtype=float).reshape(len(t), -1)
    quaternions = np.asarray(quaternions, dtype=float).reshape(len(t), -1, 4)
    elapsed = t - t[0]
    tau = float(elapsed[-1])
    n_arms = quaternions.shape[1]
    alpha, beta = settings.alpha_z, settings.beta_z

    # 1-D channels: non-uniform second-order differences on the recorded time stamps
    yd = np.gradient(values, elapsed, axis=0)
    ydd = np.gradient(yd, elapsed, axis=0)
    goal = values[-1]
    target = tau**2 * ydd - alpha * (beta * (goal - values) - tau * yd)

    # orientation: world-frame angular velocity, goal error the short way
    omega = angular_velocity(elapsed, quaternions)
    omegad = np.gradient(omega, elapsed, axis=0)
    goal_q = quaternions[-1]
    err = quaternion_product(goal_q[None], quaternion_conjugate(quaternions))
    err = np.where(err[..., :1] < 0.0, -err, err)
    target_q = tau**2 * omegad - alpha * (beta * 2.0 * quaternion_log(err) - tau * omega)
    targets = np.concatenate([target, target_q.reshape(len(t), 3 * n_arms)], axis=1)

    n_basis = basis_count(tau, settings, len(t))
    width = basis_width(n_basis, settings.basis_overlap)
    progress = elapsed / tau
    x = np.exp(-ALPHA_X * progress)
    features = basis_features(progress, n_basis, width)
    # Ridge on the normalized features in the variable v_i = w_i x(c_i): the
    # phase factor x spans two decades along a demonstration, and this way the
    # penalty weighs every basis function alike instead of favouring early ones.
    centre_x = np.exp(-ALPHA_X * np.arange(n_basis) / (n_basis - 1))
    design = scipy.sparse.diags(x) @ features @ scipy.sparse.diags(1.0 / centre_x)
    sw = _sample_weights(elapsed)
    weighted = scipy.sparse.diags(sw) @ design
    gram = (design.T @ weighted).tocsr()
    rhs = np.asarray(weighted.T @ targets)
    v = _solve_normal_equations(gram, rhs, settings.regularization, basis_window(n_basis, width))
    weights = v / centre_x[:, None]
    rate = np.concatenate([yd, omega.reshape(len(t), 3 * n_arms)], axis=1)
    return {
        "weights": weights,
        "goal": np.concatenate([goal, goal_q.reshape(-1)]),
        "rate": rate,
        "width": width,
        "elapsed": elapsed,
    }


def forcing_term(progress, weights, width):
    """Evaluate a fitted forcing term ``f(x) = x sum w_i psi_i / sum psi_i``.

    Parameters
    ----------
    progress : ndarray, shape (n,)
        ``s / tau_j``.
    weights : ndarray, shape (N, C)
    width : float

    Returns
    -------
    f : ndarray, shape (n, C)
    """
    progress = np.asarray(progress, dtype=float)
    features = basis_features(progress, len(weights), width)
    return np.exp(-ALPHA_X * progress)[:, None] * np.asarray(features @ weights)


# ---------------------------------------------------------------------------------------
# the fitted set
# ---------------------------------------------------------------------------------------


def _follower_layout(demos):
    arms = tuple(demos.task.followers)
    scalars = tuple(f"{a}.{c}" for a in arms for c in demos.scalar_channels(a))
    return arms, scalars


class FollowerDMPs:
    """The follower DMPs of every demonstration of a set, in flat arrays.

    Channel layout, the same for every demonstration: 1-D channels ``D`` =
    ``x y z`` of each follower arm (in task order), then every scalar channel
    (``arm.channel``, arms in task order, channels sorted); then the
    orientation of each arm. Weights of demonstration ``j`` are rows
    ``basis_offset[j]:basis_offset[j+1]`` of ``weights``; its demonstrated
    samples rows ``sample_offset[j]:sample_offset[j+1]`` of the ``sample_*``
    arrays.

    Parameters
    ----------
    arms : tuple of str
        Follower arm names, ``A = len(arms)``.
    scalar_channels : tuple of str
        ``"arm.channel"`` names, ``S`` of them; ``D = 3 A + S``.
    alpha_z, beta_z : float
        Gains the DMPs were fitted with.
    duration : ndarray, shape (J,)
        ``tau_j``, seconds.
    basis_offset : ndarray of int64, shape (J + 1,)
    basis_width : ndarray, shape (J,)
        ``h`` of each demonstration's basis functions.
    weights : ndarray, shape (B, D + 3A)
    goal : ndarray, shape (J, D + 4A)
        Goals: 1-D values, then unit quaternions.
    sample_offset : ndarray of int64, shape (J + 1,)
    sample_elapsed : ndarray, shape (M,)
        Seconds since each demonstration's start.
    sample_value : ndarray, shape (M, D + 4A)
        Demonstrated 1-D values and quaternions.
    sample_rate : ndarray, shape (M, D + 3A)
        Demonstrated velocities and angular velocities.
    """

    _KEYS = (
        "format_version",
        "arms",
        "scalar_channels",
        "alpha_z",
        "beta_z",
        "duration",
        "basis_offset",
        "basis_width",
        "weights",
        "goal",
        "sample_offset",
        "sample_elapsed",
        "sample_value",
        "sample_rate",
    )

    def __init__(
        self,
        arms,
        scalar_channels,
        alpha_z,
        beta_z,
        duration,
        basis_offset,
        basis_width,
        weights,
        goal,
        sample_offset,
        sample_elapsed,
        sample_value,
        sample_rate,
    ):
        self.arms = tuple(str(a) for a in arms)
        self.scalar_channels = tuple(str(s) for s in scalar_channels)
        self.alpha_z = float(alpha_z)
        self.beta_z = float(beta_z)
        self.duration = np.ascontiguousarray(duration, dtype=float)
        self.basis_offset = np.ascontiguousarray(basis_offset, dtype=np.int64)
        self.basis_width = np.ascontiguousarray(basis_width, dtype=float)
        self.weights = np.ascontiguousarray(weights, dtype=float)
        self.goal = np.ascontiguousarray(goal, dtype=float)
        self.sample_offset = np.ascontiguousarray(sample_offset, dtype=np.int64)
        self.sample_elapsed = np.ascontiguousarray(sample_elapsed, dtype=float)
        self.sample_value = np.ascontiguousarray(sample_value, dtype=float)
        self.sample_rate = np.ascontiguousarray(sample_rate, dtype=float)
        for a in (
            self.duration,
            self.basis_offset,
            self.basis_width,
            self.weights,
            self.goal,
            self.sample_offset,
            self.sample_elapsed,
            self.sample_value,
            self.sample_rate,
        ):
            a.setflags(write=False)

    # -- sizes ---------------------------------------------------------------------------
    @property
    def n_demos(self):
        """Number of demonstrations ``J``."""
        return len(self.duration)

    @property
    def n_arms(self):
        """Number of follower arms ``A`` (quaternion DMPs)."""
        return len(self.arms)

    @property
    def n_scalars(self):
        """Number of scalar channels ``S``."""
        return len(self.scalar_channels)

    @property
    def n_linear(self):
        """Number of 1-D DMPs ``D = 3 A + S``."""
        return 3 * self.n_arms + self.n_scalars

    @property
    def n_basis(self):
        """ndarray of int, shape (J,): basis functions per demonstration."""
        return np.diff(self.basis_offset)

    def demo_weights(self, j):
        """Forcing-term weights of demonstration ``j``, shape (N_j, D + 3A)."""
        return self.weights[self.basis_offset[j] : self.basis_offset[j + 1]]

    def demonstrated(self, j, progress):
        """The demonstrated follower state of demonstration ``j`` at a progress.

        Linear interpolation of values and velocities, slerp of orientations,
        between the recorded samples; clamped to the demonstration's ends.

        Parameters
        ----------
        j : int
        progress : float or ndarray, shape (m,)
            ``s / tau_j``.

        Returns
        -------
        values : ndarray, shape (m, D)
        rates : ndarray, shape (m, D)
            Velocities of the 1-D channels, units per second.
        quaternions : ndarray, shape (m, A, 4)
        omega : ndarray, shape (m, A, 3)
            rad/s.
        """
        lo, hi = self.sample_offset[j], self.sample_offset[j + 1]
        te = self.sample_elapsed[lo:hi]
        val = self.sample_value[lo:hi]
        rate = self.sample_rate[lo:hi]
        d, a = self.n_linear, self.n_arms
        e = np.atleast_1d(np.asarray(progress, dtype=float)) * self.duration[j]
        e = np.clip(e, te[0], te[-1])
        i = np.clip(np.searchsorted(te, e, side="right") - 1, 0, len(te) - 2)
        frac = (e - te[i]) / (te[i + 1] - te[i])
        lin = val[i, :d] + frac[:, None] * (val[i + 1, :d] - val[i, :d])
        lrate = rate[i, :d] + frac[:, None] * (rate[i + 1, :d] - rate[i, :d])
        q0 = val[i, d:].reshape(-1, a, 4)
        q1 = val[i + 1, d:].reshape(-1, a, 4)
        q = slerp(q0, q1, np.repeat(frac[:, None], a, axis=1))
        om = rate[i, d:] + frac[:, None] * (rate[i + 1, d:] - rate[i, d:])
        return lin, lrate, q, om.reshape(-1, a, 3)

    def demonstrated_one(self, j, progress):
        """:meth:`demonstrated` at one progress, in Python floats: what a switch needs on its tick.

        The vectorized form costs some 40 NumPy calls, ~200 µs on a switch's tick
        with cold caches; this one a single ``searchsorted``. The arithmetic is
        the same, operation for operation (the trigonometric functions are the
        C library's, not NumPy's: equal to within an ulp).

        Returns
        -------
        values, rates : list of float, length D
        quaternions : list of list of float, A x 4
        omega : list of float, length 3 A
        """
        lo, hi = int(self.sample_offset[j]), int(self.sample_offset[j + 1])
        te = self.sample_elapsed[lo:hi]
        d, a = self.n_linear, self.n_arms
        e = min(max(float(progress) * float(self.duration[j]), float(te[0])), float(te[-1]))
        i = min(max(int(np.searchsorted(te, e, side="right")) - 1, 0), hi - lo - 2)
        t0, t1 = float(te[i]), float(te[i + 1])
        f = (e - t0) / (t1 - t0)
        v0, v1 = self.sample_value[lo + i].tolist(), self.sample_value[lo + i + 1].tolist()
        r0, r1 = self.sample_rate[lo + i].tolist(), self.sample_rate[lo + i + 1].tolist()
        lin = [v0[k] + f * (v1[k] - v0[k]) for k in range(d)]
        lrate = [r0[k] + f * (r1[k] - r0[k]) for k in range(d)]
        quats = []
        for arm in range(a):
            p, q = v0[d + 4 * arm : d + 4 * arm + 4], v1[d + 4 * arm : d + 4 * arm + 4]
            dot = p[0] * q[0] + p[1] * q[1] + p[2] * q[2] + p[3] * q[3]
            if dot < 0.0:
                q = [-x for x in q]
            theta = math.acos(min(max(abs(dot), -1.0), 1.0))
            sin_theta = math.sin(theta)
            if sin_theta < 1e-9:
                wa, wb = 1.0 - f, f
            else:
                wa, wb = math.sin((1.0 - f) * theta) / sin_theta, math.sin(f * theta) / sin_theta
            x = [wa * p[k] + wb * q[k] for k in range(4)]
            norm = math.sqrt(x[0] * x[0] + x[1] * x[1] + x[2] * x[2] + x[3] * x[3])
            quats.append([c / norm for c in x])
        om = [r0[k] + f * (r1[k] - r0[k]) for k in range(d, d + 3 * a)]
        return lin, lrate, quats, om

    # -- model file ----------------------------------------------------------------------
    def to_arrays(self):
        """The DMPs as named plain arrays for a model file (keys prefixed ``dmp.``).

        Names (arms, channels) are fixed-width unicode arrays (no pickle);
        everything else is float64 or int64, scalars as 1-element arrays. The
        same fit gives the same bytes.
        """
        return {
            "dmp.format_version": np.array([FORMAT_VERSION], dtype=np.int64),
            "dmp.arms": np.array(self.arms, dtype=str),
            "dmp.scalar_channels": np.array(self.scalar_channels, dtype=str).reshape(-1),
            "dmp.alpha_z": np.array([self.alpha_z]),
            "dmp.beta_z": np.array([self.beta_z]),
            "dmp.duration": self.duration,
            "dmp.basis_offset": self.basis_offset,
            "dmp.basis_width": self.basis_width,
            "dmp.weights": self.weights,
            "dmp.goal": self.goal,
            "dmp.sample_offset": self.sample_offset,
            "dmp.sample_elapsed": self.sample_elapsed,
            "dmp.sample_value": self.sample_value,
            "dmp.sample_rate": self.sample_rate,
        }

    @classmethod
    def from_arrays(cls, arrays):
        """Rebuild from :meth:`to_arrays` output, checking everything.

        Parameters
        ----------
        arrays : mapping of str to ndarray
            May hold other keys (the rest of a model file); only ``dmp.*`` are read.

        Raises
        ------
        ModelFileError
            A missing key, a wrong dtype or shape, a non-finite number, offsets
            that do not partition the arrays, or values out of range.
        """

        def fail(message):
            raise ModelFileError(f"follower DMPs: {message}")

        got = {}
        for key in cls._KEYS:
            name = "dmp." + key
            if name not in arrays:
                fail(f"array {name!r} is missing")
            got[key] = np.asarray(arrays[name])

        def numeric(key, ndim, integer=False):
            a = got[key]
            if ndim == 0 and a.shape == (1,):
                a = a.reshape(())  # a scalar as write_npz stores it
            if a.ndim != ndim:
                fail(f"dmp.{key} has {a.ndim} dimensions, expected {ndim}")
            if integer:
                if a.dtype.kind not in "iu":
                    fail(f"dmp.{key} must hold integers, has dtype {a.dtype}")
                return a.astype(np.int64)
            if a.dtype.kind not in "fiu":
                fail(f"dmp.{key} must hold numbers, has dtype {a.dtype}")
            a = a.astype(float)
            if not np.all(np.isfinite(a)):
                fail(f"dmp.{key} holds a number that is not finite")
            return a

        def names(key):
            a = got[key]
            if a.dtype.kind != "U" or a.ndim != 1:
                fail(f"dmp.{key} must be a list of names")
            return tuple(str(v) for v in a)

        version = numeric("format_version", 0, integer=True)
        if int(version) != FORMAT_VERSION:
            fail(f"format version {int(version)} is not the supported {FORMAT_VERSION}")
        arms = names("arms")
        scalars = names("scalar_channels")
        if not arms:
            fail("no follower arm")
        for s in scalars:
            if s.split(".", 1)[0] not in arms or "." not in s:
                fail(f"scalar channel {s!r} does not belong to a follower arm")
        alpha_z = float(numeric("alpha_z", 0))
        beta_z = float(numeric("beta_z", 0))
        if alpha_z <= 0 or beta_z <= 0:
            fail("gains alpha_z and beta_z must be positive")
        duration = numeric("duration", 1)
        n_demos = len(duration)
        if n_demos == 0:
            fail("no demonstration")
        if np.any(duration <= 0):
            fail("a duration is not positive")
        n_arms = len(arms)
        d = 3 * n_arms + len(scalars)
        c = d + 3 * n_arms

        def offsets(key, total_key):
            off = numeric(key, 1, integer=True)
            total = got[total_key].shape[0] if got[total_key].ndim else -1
            if len(off) != n_demos + 1 or off[0] != 0 or off[-1] != total or np.any(np.diff(off) < 2):
                fail(f"dmp.{key} does not split dmp.{total_key} into {n_demos} parts of 2 or more rows")
            return off

        basis_offset = offsets("basis_offset", "weights")
        width = numeric("basis_width", 1)
        if len(width) != n_demos or np.any(width <= 0):
            fail(f"dmp.basis_width must hold {n_demos} positive numbers")
        weights = numeric("weights", 2)
        if weights.shape[1] != c:
            fail(f"dmp.weights has {weights.shape[1]} columns, expected {c}")
        goal = numeric("goal", 2)
        if goal.shape != (n_demos, d + 4 * n_arms):
            fail(f"dmp.goal has shape {goal.shape}, expected {(n_demos, d + 4 * n_arms)}")
        sample_offset = offsets("sample_offset", "sample_elapsed")
        elapsed = numeric("sample_elapsed", 1)
        value = numeric("sample_value", 2)
        rate = numeric("sample_rate", 2)
        m = len(elapsed)
        if value.shape != (m, d + 4 * n_arms):
            fail(f"dmp.sample_value has shape {value.shape}, expected {(m, d + 4 * n_arms)}")
        if rate.shape != (m, c):
            fail(f"dmp.sample_rate has shape {rate.shape}, expected {(m, c)}")
        for j in range(n_demos):
            e = elapsed[sample_offset[j] : sample_offset[j + 1]]
            if e[0] != 0.0 or np.any(np.diff(e) <= 0) or abs(e[-1] - duration[j]) > 1e-9 * max(1.0, duration[j]):
                fail(f"demo {j}: sample times do not run strictly from 0 to its duration")
        for what, q in (("dmp.goal", goal[:, d:]), ("dmp.sample_value", value[:, d:])):
            norm = np.linalg.norm(q.reshape(-1, 4), axis=1)
            if np.any(np.abs(norm - 1.0) > 1e-6):
                fail(f"{what} holds a quaternion that is not unit")
        return cls(
            arms,
            scalars,
            alpha_z,
            beta_z,
            duration,
            basis_offset,
            width,
            weights,
            goal,
            sample_offset,
            elapsed,
            value,
            rate,
        )


def fit_follower_dmps(demos, settings=None):
    """Fit the follower DMPs of every demonstration of a set.

    Parameters
    ----------
    demos : DemonstrationSet
        Follower arms ``demos.task.followers``, scalar channels
        ``demos.scalar_channels(arm)``.
    settings : DMPSettings, optional

    Returns
    -------
    FollowerDMPs
    """
    settings = DMPSettings() if settings is None else settings
    arms, scalars = _follower_layout(demos)
    parts = []
    for demo in demos:
        vals = [demo.arms[a].position for a in arms]
        vals += [demo.arms[s.split(".", 1)[0]].scalars[s.split(".", 1)[1]][:, None] for s in scalars]
        values = np.concatenate(vals, axis=1)
        quats = np.stack([demo.arms[a].orientation for a in arms], axis=1)
        try:
            fit = fit_dmp(demo.t, values, quats, settings)
        except np.linalg.LinAlgError as e:
            n = basis_count(demo.duration, settings, demo.n_samples)
            raise demo._error(
                f"the follower DMP fit failed: {e} ({n} basis functions for {demo.n_samples} samples over"
                f" {demo.duration:g} s, regularization {settings.regularization:g}); raise --regularization"
                " (default 1e-6) or lower --basis-per-second / --n-basis"
            ) from None
        except MemoryError:
            n = basis_count(demo.duration, settings, demo.n_samples)
            raise demo._error(
                f"out of memory fitting the follower DMPs ({n} basis functions for {demo.n_samples} samples);"
                " lower --basis-per-second / --n-basis or split the recording"
            ) from None
        fit["value"] = np.concatenate([values, quats.reshape(len(values), -1)], axis=1)
        parts.append(fit)
    n_basis = np.array([len(p["weights"]) for p in parts], dtype=np.int64)
    n_samples = np.array([len(p["elapsed"]) for p in parts], dtype=np.int64)
    return FollowerDMPs(
        arms=arms,
        scalar_channels=scalars,
        alpha_z=settings.alpha_z,
        beta_z=settings.beta_z,
        duration=np.array([p["elapsed"][-1] for p in parts]),
        basis_offset=np.concatenate([[0], np.cumsum(n_basis)]),
        basis_width=np.array([p["width"] for p in parts]),
        weights=np.concatenate([p["weights"] for p in parts]),
        goal=np.stack([p["goal"] for p in parts]),
        sample_offset=np.concatenate([[0], np.cumsum(n_samples)]),
        sample_elapsed=np.concatenate([p["elapsed"] for p in parts]),
        sample_value=np.concatenate([p["value"] for p in parts]),
        sample_rate=np.concatenate([p["rate"] for p in parts]),
    )


# ---------------------------------------------------------------------------------------
# per-tick kernels
# ---------------------------------------------------------------------------------------
#
# State vector layout (one float64 array, so a kernel call unboxes few arguments):
#   [0, D)            y       1-D values
#   [D, 2D)           z       tau_j dy/ds
#   [2D, 2D+4A)       q       quaternions
#   [2D+4A, 2D+7A)    eta     tau_j omega_s
#   then C = D + 3A each:
#   p_cur   drive P = alpha_z beta_z (g - y) + f(x) (blended) at the current state
#   p_from  drive held at the last switch, in the current demonstration's units
#   then s (demo seconds), fade (0..1, 1 = no cross-fade), rate of the last step,
#   c_cur (damping factor at the current state), c_from (held at the last switch).
# Per-demo meta (J, 4): tau_j, h_max_j (most demo seconds per substep), width h_j,
# window K_j.
#
# One substep of h wall seconds, k = r h / tau_j (velocity Verlet, kick-drift-kick):
#   z_half = z + k/2 (P - alpha_z c z)
#   y     += k z_half                              (q = exp(k eta_half / 2) * q)
#   s     += r h;  P, c at the new state
#   z      = (z_half + k/2 P) / (1 + k/2 alpha_z c)   (damping implicit: unconditionally stable)
# Second order also when k changes every tick (nu varies), and z is the velocity
# *at* the current state, so a reset can take the demonstrated velocity as it is.
# (Semi-implicit Euler, damping on the previous z, is first order: ~0.2 mm of
# path on a 20 s demo at 125 Hz.) The drive is evaluated once per substep and
# kept in the state for the next one. During a cross-fade with blend b,
# P = (1 - b) p_from + b P_new and c = (1 - b) c_from + b; otherwise c = 1.


def _layout(d, a):
    c = d + 3 * a
    base = 2 * d + 7 * a
    s = base + 2 * c
    return {
        "y": 0,
        "z": d,
        "q": 2 * d,
        "eta": 2 * d + 4 * a,
        "p_cur": base,
        "p_from": base + c,
        "s": s,
        "fade": s + 1,
        "rate": s + 2,
        "c_cur": s + 3,
        "c_from": s + 4,
    }


def _state_size(d, a):
    return 4 * d + 13 * a + 5


# Hamilton product as a bilinear form: (p * q)_i = sum_jk _QMUL[i, j, k] p_j q_k
_QMUL = np.zeros((4, 4, 4))
for _i, _j, _k, _sign in (
    (0, 0, 0, 1), (0, 1, 1, -1), (0, 2, 2, -1), (0, 3, 3, -1),
    (1, 0, 1, 1), (1, 1, 0, 1), (1, 2, 3, 1), (1, 3, 2, -1),
    (2, 0, 2, 1), (2, 1, 3, -1), (2, 2, 0, 1), (2, 3, 1, 1),
    (3, 0, 3, 1), (3, 1, 2, 1), (3, 2, 1, -1), (3, 3, 0, 1),
):  # fmt: skip
    _QMUL[_i, _j, _k] = _sign
_CONJ = np.array([1.0, -1.0, -1.0, -1.0])


def _qmul(p, q):
    """Hamilton product of (A, 4) quaternion rows (the NumPy kernel's cheaper twin of quaternion_product)."""
    return np.einsum("ijk,aj,ak->ai", _QMUL, p, q)


def _smoothstep(w):
    return w * w * (3.0 - 2.0 * w)


def _forcing_numpy(progress, lo_basis, n_basis, width, window, weights, psi, out):
    """``out[:] = x * sum w psi / sum psi`` over the window around the nearest centre."""
    at = min(progress, 1.0)  # past the end the last basis function carries on (and x -> 0)
    nearest = min(max(int(math.floor(at * (n_basis - 1) + 0.5)), 0), n_basis - 1)
    lo = max(nearest - window, 0)
    hi = min(nearest + window + 1, n_basis)
    p = psi[: hi - lo]
    np.subtract(at, np.arange(lo, hi) / (n_basis - 1), out=p)
    np.multiply(p, p, out=p)
    np.multiply(p, -width, out=p)
    np.exp(p, out=p)
    p *= math.exp(-ALPHA_X * progress) / p.sum()
    np.dot(p, weights[lo_basis + lo : lo_basis + hi], out=out)


def _drive_numpy(state, j, d, a, meta, basis_offset, weights, goals, alpha_z, beta_z, psi):
    """Evaluate the blended drive ``p_cur`` and damping factor ``c_cur`` at the current state (NumPy)."""
    lay = _layout(d, a)
    c = d + 3 * a
    out = state[lay["p_cur"] : lay["p_cur"] + c]
    tau, width, window = meta[j, 0], meta[j, 2], int(meta[j, 3])
    lo_b = basis_offset[j]
    _forcing_numpy(state[lay["s"]] / tau, lo_b, basis_offset[j + 1] - lo_b, width, window, weights, psi, out)
    g = goals[j]
    out[:d] += alpha_z * beta_z * (g[:d] - state[0:d])
    q = state[2 * d : 2 * d + 4 * a].reshape(a, 4)
    err = _qmul(g[d:].reshape(a, 4), q * _CONJ)
    err *= np.where(err[:, :1] < 0.0, -1.0, 1.0)  # the short way to the goal
    n = np.sqrt(np.einsum("ij,ij->i", err[:, 1:], err[:, 1:]))
    big = n > 1e-12
    scale = np.where(big, 2.0 * np.arctan2(n, err[:, 0]) / np.where(big, n, 1.0), 2.0)
    out[d:] += (alpha_z * beta_z) * (err[:, 1:] * scale[:, None]).reshape(-1)
    fade = state[lay["fade"]]
    if fade < 1.0:
        b = _smoothstep(fade)
        out[:] = (1.0 - b) * state[lay["p_from"] : lay["p_from"] + c] + b * out
        state[lay["c_cur"]] = (1.0 - b) * state[lay["c_from"]] + b
    else:
        state[lay["c_cur"]] = 1.0


def _step_numpy(state, dt, rate, j, d, a, meta, basis_offset, weights, goals, alpha_z, beta_z, crossfade, psi, out):
    """One tick of ``dt`` wall seconds at ``rate`` demo seconds per second (NumPy reference)."""
    lay = _layout(d, a)
    c = d + 3 * a
    tau, hmax = meta[j, 0], meta[j, 1]
    n_sub = max(1, int(math.ceil(rate * dt / hmax)))
    hs = dt / n_sub
    k = rate * hs / tau
    y = state[0:d]
    z = state[d : 2 * d]
    q = state[2 * d : 2 * d + 4 * a].reshape(a, 4)
    eta = state[2 * d + 4 * a : 2 * d + 7 * a]
    p = state[lay["p_cur"] : lay["p_cur"] + c]
    for _ in range(n_sub):
        fading = state[lay["fade"]] < 1.0
        if fading:
            state[lay["fade"]] = 1.0 if crossfade <= 0.0 else min(1.0, state[lay["fade"]] + hs / crossfade)
        if rate > 0.0:
            damp = alpha_z * state[lay["c_cur"]]
            z += (0.5 * k) * (p[:d] - damp * z)
            y += k * z
            eta += (0.5 * k) * (p[d:] - damp * eta)
            v = (0.5 * k) * eta.reshape(a, 3)
            ang = np.sqrt(np.einsum("ij,ij->i", v, v))
            sinc = np.where(ang > 1e-6, np.sin(ang) / np.where(ang > 1e-6, ang, 1.0), 1.0 - ang * ang / 6.0)
            inc = np.concatenate([np.cos(ang)[:, None], v * sinc[:, None]], axis=1)
            q[:] = _qmul(inc, q)
            q /= np.sqrt(np.einsum("ij,ij->i", q, q))[:, None]
            state[lay["s"]] += rate * hs
        if rate > 0.0 or fading:
            _drive_numpy(state, j, d, a, meta, basis_offset, weights, goals, alpha_z, beta_z, psi)
        if rate > 0.0:
            half = 0.5 * k * alpha_z * state[lay["c_cur"]]
            z += (0.5 * k) * p[:d]
            z /= 1.0 + half
            eta += (0.5 * k) * p[d:]
            eta /= 1.0 + half
    state[lay["rate"]] = rate
    _readout_numpy(state, j, d, a, meta, out)


def _readout_numpy(state, j, d, a, meta, out):
    """Fill the read-out buffer: poses (A, 7), velocities (A, 6), scalar rates (S,) (NumPy)."""
    lay = _layout(d, a)
    scale = state[lay["rate"]] / meta[j, 0]
    pose = out[: 7 * a].reshape(a, 7)
    pose[:, :3] = state[0 : 3 * a].reshape(a, 3)
    pose[:, 3:] = state[2 * d : 2 * d + 4 * a].reshape(a, 4)
    velocity = out[7 * a : 13 * a].reshape(a, 6)
    velocity[:, :3] = scale * state[d : d + 3 * a].reshape(a, 3)
    velocity[:, 3:] = scale * state[2 * d + 4 * a : 2 * d + 7 * a].reshape(a, 3)
    out[13 * a :] = scale * state[d + 3 * a : 2 * d]


def _readout_loops(state, j, d, a, meta, out):
    """Scalar-loop twin of :func:`_readout_numpy` (source of the compiled kernel)."""
    scale = state[4 * d + 13 * a + 2] / meta[j, 0]
    for arm in range(a):
        for m in range(3):
            out[7 * arm + m] = state[3 * arm + m]
            out[7 * a + 6 * arm + m] = scale * state[d + 3 * arm + m]
            out[7 * a + 6 * arm + 3 + m] = scale * state[2 * d + 4 * a + 3 * arm + m]
        for m in range(4):
            out[7 * arm + 3 + m] = state[2 * d + 4 * arm + m]
    for i in range(d - 3 * a):
        out[13 * a + i] = scale * state[d + 3 * a + i]


def _quat_log2_short(gw, gx, gy, gz, qw, qx, qy, qz):
    """``2 log(g * conj(q))`` the short way, as a tuple (scalar code for the compiled kernel)."""
    pw = gw * qw + gx * qx + gy * qy + gz * qz
    px = -gw * qx + gx * qw - gy * qz + gz * qy
    py = -gw * qy + gx * qz + gy * qw - gz * qx
    pz = -gw * qz - gx * qy + gy * qx + gz * qw
    if pw < 0.0:
        pw, px, py, pz = -pw, -px, -py, -pz
    n = math.sqrt(px * px + py * py + pz * pz)
    if n > 1e-12:
        scale = 2.0 * math.atan2(n, pw) / n
    else:
        scale = 2.0
    return px * scale, py * scale, pz * scale


def _drive_loops(state, j, d, a, meta, basis_offset, weights, goals, alpha_z, beta_z):
    """Scalar-loop twin of :func:`_drive_numpy` (source of the compiled kernel)."""
    c = d + 3 * a
    p0 = 2 * d + 7 * a
    pf0 = p0 + c
    s_i = pf0 + c
    tau = meta[j, 0]
    width = meta[j, 2]
    window = int(meta[j, 3])
    lo_b = basis_offset[j]
    n_basis = basis_offset[j + 1] - lo_b
    progress = state[s_i] / tau
    at = min(progress, 1.0)
    nearest = int(math.floor(at * (n_basis - 1) + 0.5))
    nearest = min(max(nearest, 0), n_basis - 1)
    lo = max(nearest - window, 0)
    hi = min(nearest + window + 1, n_basis)
    for ch in range(c):
        state[p0 + ch] = 0.0
    total = 0.0
    for i in range(lo, hi):
        dist = at - i / (n_basis - 1)
        psi = math.exp(-width * dist * dist)
        total += psi
        row = lo_b + i
        for ch in range(c):
            state[p0 + ch] += psi * weights[row, ch]
    scale = math.exp(-ALPHA_X * progress) / total
    stiff = alpha_z * beta_z
    for i in range(d):
        state[p0 + i] = state[p0 + i] * scale + stiff * (goals[j, i] - state[i])
    for arm in range(a):
        gq = d + 4 * arm
        qq = 2 * d + 4 * arm
        rx, ry, rz = _quat_log2_short(
            goals[j, gq],
            goals[j, gq + 1],
            goals[j, gq + 2],
            goals[j, gq + 3],
            state[qq],
            state[qq + 1],
            state[qq + 2],
            state[qq + 3],
        )
        o = p0 + d + 3 * arm
        state[o] = state[o] * scale + stiff * rx
        state[o + 1] = state[o + 1] * scale + stiff * ry
        state[o + 2] = state[o + 2] * scale + stiff * rz
    fade = state[s_i + 1]
    if fade < 1.0:
        b = fade * fade * (3.0 - 2.0 * fade)
        for ch in range(c):
            state[p0 + ch] = (1.0 - b) * state[pf0 + ch] + b * state[p0 + ch]
        state[s_i + 3] = (1.0 - b) * state[s_i + 4] + b
    else:
        state[s_i + 3] = 1.0


def _step_loops(state, dt, rate, j, d, a, meta, basis_offset, weights, goals, alpha_z, beta_z, crossfade, out):
    """Scalar-loop twin of :func:`_step_numpy` (source of the compiled kernel)."""
    p0 = 2 * d + 7 * a
    s_i = 4 * d + 13 * a
    tau = meta[j, 0]
    hmax = meta[j, 1]
    n_sub = max(1, int(math.ceil(rate * dt / hmax)))
    hs = dt / n_sub
    k = rate * hs / tau
    hk = 0.5 * k
    for _ in range(n_sub):
        fading = state[s_i + 1] < 1.0
        if fading:
            if crossfade <= 0.0:
                state[s_i + 1] = 1.0
            else:
                state[s_i + 1] = min(1.0, state[s_i + 1] + hs / crossfade)
        if rate > 0.0:
            damp = alpha_z * state[s_i + 3]
            for i in range(d):
                state[d + i] += hk * (state[p0 + i] - damp * state[d + i])
                state[i] += k * state[d + i]
            for arm in range(a):
                e = 2 * d + 4 * a + 3 * arm
                o = p0 + d + 3 * arm
                for m in range(3):
                    state[e + m] += hk * (state[o + m] - damp * state[e + m])
                vx = hk * state[e]
                vy = hk * state[e + 1]
                vz = hk * state[e + 2]
                ang = math.sqrt(vx * vx + vy * vy + vz * vz)
                if ang > 1e-6:
                    sinc = math.sin(ang) / ang
                else:
                    sinc = 1.0 - ang * ang / 6.0
                ew = math.cos(ang)
                ex = vx * sinc
                ey = vy * sinc
                ez = vz * sinc
                qq = 2 * d + 4 * arm
                qw = state[qq]
                qx = state[qq + 1]
                qy = state[qq + 2]
                qz = state[qq + 3]
                nw = ew * qw - ex * qx - ey * qy - ez * qz
                nx = ew * qx + ex * qw + ey * qz - ez * qy
                ny = ew * qy - ex * qz + ey * qw + ez * qx
                nz = ew * qz + ex * qy - ey * qx + ez * qw
                norm = math.sqrt(nw * nw + nx * nx + ny * ny + nz * nz)
                state[qq] = nw / norm
                state[qq + 1] = nx / norm
                state[qq + 2] = ny / norm
                state[qq + 3] = nz / norm
            state[s_i] += rate * hs
        if rate > 0.0 or fading:
            _drive_kernel(state, j, d, a, meta, basis_offset, weights, goals, alpha_z, beta_z)
        if rate > 0.0:
            den = 1.0 + hk * alpha_z * state[s_i + 3]
            for i in range(d):
                state[d + i] = (state[d + i] + hk * state[p0 + i]) / den
            for arm in range(a):
                e = 2 * d + 4 * a + 3 * arm
                o = p0 + d + 3 * arm
                for m in range(3):
                    state[e + m] = (state[e + m] + hk * state[o + m]) / den
    state[s_i + 2] = rate
    _readout_kernel(state, j, d, a, meta, out)


_quat_log2_short_kernel = jit(_quat_log2_short)
if _quat_log2_short_kernel is not None:
    # the loop sources call these names; bind them to the compiled versions before compiling
    _quat_log2_short = _quat_log2_short_kernel  # noqa: F811
_drive_kernel = jit(_drive_loops)
_readout_kernel = jit(_readout_loops)
_step_kernel = jit(_step_loops)


# ---------------------------------------------------------------------------------------
# the online integrator
# ---------------------------------------------------------------------------------------


class DMPIntegrator:
    """Online state of all follower channels of one controller, stepped tick by tick.

    Parameters
    ----------
    dmps : FollowerDMPs
    settings : DMPSettings, optional
        ``crossfade_time``, ``max_substep`` and ``backend`` are used here
        (the gains come from ``dmps``, as fitted).
    demo : int, optional
        Demonstration to start in (at progress 0, its demonstrated pose).

    Notes
    -----
    Read-outs (:attr:`position`, :attr:`orientation`, :attr:`scalars`,
    :attr:`pose`, :attr:`velocity`, :attr:`scalar_rates`) are read-only views
    of preallocated buffers that every :meth:`step` refills: copy what you keep
    (or use :meth:`read_pose` / :meth:`read_velocity` with arrays of your own). :meth:`step`
    allocates nothing in the compiled backend, never compiles and does no I/O;
    the kernels are compiled by :meth:`warm_up` at construction. A copy
    (``copy.deepcopy``, ``pickle``) is an independent integrator in the same state.
    """

    def __init__(self, dmps, settings=None, demo=0):
        self.dmps = dmps
        self.settings = DMPSettings() if settings is None else settings
        self.backend = resolve_backend(self.settings.backend)
        d, a = dmps.n_linear, dmps.n_arms
        self._d, self._a = d, a
        self._lay = _layout(d, a)
        self._s_index = int(self._lay["s"])  # read every tick
        alpha = dmps.alpha_z
        meta = np.zeros((dmps.n_demos, 4))
        for j in range(dmps.n_demos):
            n_basis = int(dmps.basis_offset[j + 1] - dmps.basis_offset[j])
            tau = float(dmps.duration[j])
            meta[j, 0] = tau
            meta[j, 1] = min(self.settings.max_substep, _MAX_K_ALPHA * tau / alpha)
            meta[j, 2] = dmps.basis_width[j]
            meta[j, 3] = basis_window(n_basis, float(dmps.basis_width[j]))
        self._meta = meta
        self._durations = [float(x) for x in meta[:, 0]]  # tau_j, read every tick
        self._weights = np.ascontiguousarray(dmps.weights)
        self._goals = np.ascontiguousarray(dmps.goal)
        self._basis_offset = np.ascontiguousarray(dmps.basis_offset)
        self._state = np.zeros(_state_size(d, a))
        self._psi = np.zeros(2 * int(meta[:, 3].max()) + 1)
        # read-out buffer the kernels fill at the end of every step: poses, velocities, scalar rates
        self._out = np.zeros(13 * a + dmps.n_scalars)
        self._bind_views()
        self._demo = 0
        self.warm_up()
        self.reset(demo)

    #: The read-outs: read-only views of ``_out`` and ``_state``, rebuilt by :meth:`_bind_views`.
    _VIEWS = ("_pose", "_velocity", "_scalar_rates", "_position", "_orientation", "_scalars")

    def _bind_views(self):
        """Make the read-out views of the buffers the kernels fill (at construction and after a copy)."""
        d, a = self._d, self._a
        self._pose = self._out[: 7 * a].reshape(a, 7)
        self._velocity = self._out[7 * a : 13 * a].reshape(a, 6)
        self._scalar_rates = self._out[13 * a :]
        self._position = self._pose[:, :3]
        self._orientation = self._pose[:, 3:]
        self._scalars = self._state[3 * a : d]
        for name in self._VIEWS:
            getattr(self, name).flags.writeable = False

    def __getstate__(self):
        # a view would be copied or pickled as an array of its own, cut off from the buffer the
        # kernels write: leave the views out and make them again from the copied buffers
        state = self.__dict__.copy()
        for name in self._VIEWS:
            state.pop(name, None)
        return state

    def __setstate__(self, state):
        self.__dict__.update(state)
        self._bind_views()

    # -- kernels -------------------------------------------------------------------------
    def warm_up(self):
        """Compile (numba) or exercise (NumPy) the per-tick kernels on a scratch copy of the state."""
        scratch = self._state.copy()
        lay = self._lay
        scratch[2 * self._d : 2 * self._d + 4 * self._a : 4] = 1.0  # unit quaternions
        scratch[lay["fade"]] = 0.5
        self._run_drive(scratch, 0)
        out = self._out.copy()
        self._run_step(scratch, 1e-3, 1.0, 0, out)
        # the read-out is also called on its own (a reset, a switch): its entry point compiles separately
        self._run_readout(scratch, out)

    def _run_step(self, state, dt, rate, j, out):
        dm = self.dmps
        args = (state, dt, rate, j, self._d, self._a, self._meta, self._basis_offset, self._weights, self._goals,
                dm.alpha_z, dm.beta_z, self.settings.crossfade_time)  # fmt: skip
        if self.backend == "numba":
            _step_kernel(*args, out)
        else:
            _step_numpy(*args, self._psi, out)

    def _run_readout(self, state=None, out=None):
        state = self._state if state is None else state
        out = self._out if out is None else out
        args = (state, self._demo, self._d, self._a, self._meta, out)
        if self.backend == "numba":
            _readout_kernel(*args)
        else:
            _readout_numpy(*args)

    def _run_drive(self, state, j):
        """Evaluate the (blended) drive and damping factor at ``state`` into its ``p_cur``/``c_cur`` slots."""
        dm = self.dmps
        args = (state, j, self._d, self._a, self._meta, self._basis_offset, self._weights, self._goals)
        if self.backend == "numba":
            _drive_kernel(*args, dm.alpha_z, dm.beta_z)
        else:
            _drive_numpy(*args, dm.alpha_z, dm.beta_z, self._psi)

    # -- control -------------------------------------------------------------------------
    def _check_demo(self, demo):
        if isinstance(demo, bool) or not isinstance(demo, (int, np.integer)) or not 0 <= demo < self.dmps.n_demos:
            raise InputError(f"demo index {demo!r} is not one of 0..{self.dmps.n_demos - 1}")
        return int(demo)

    @staticmethod
    def _check_progress(progress):
        progress = float(progress)
        if not (progress >= 0.0 and math.isfinite(progress)):
            raise InputError(f"progress must be a finite number >= 0, got {progress!r}")
        return progress

    def reset(self, demo, progress=0.0):
        """Put the state at a demonstration's demonstrated pose and velocity at a progress.

        Parameters
        ----------
        demo : int
        progress : float
            ``s / tau_j``, >= 0 (beyond 1 the end of the demonstration is held).
        """
        j = self._check_demo(demo)
        progress = self._check_progress(progress)
        d, a, lay = self._d, self._a, self._lay
        tau = float(self.dmps.duration[j])
        lin, lrate, q, om = self.dmps.demonstrated_one(j, progress)
        st = self._state
        st[:] = 0.0
        st[0:d] = lin
        st[d : 2 * d] = [tau * x for x in lrate]
        st[2 * d : 2 * d + 4 * a] = [c for quat in q for c in quat]
        st[2 * d + 4 * a : 2 * d + 7 * a] = [tau * x for x in om]
        st[lay["s"]] = progress * tau
        st[lay["fade"]] = 1.0
        st[lay["rate"]] = 0.0
        self._demo = j
        self._run_drive(st, j)
        self._run_readout()

    def step(self, dt, nu):
        """Advance one tick.

        Parameters
        ----------
        dt : float
            Wall-clock seconds since the last tick, > 0.
        nu : float
            Speed factor (time-constant multiplier) for this tick, > 0; ``inf``
            halts exactly (pose unchanged, commanded velocity zero).
        """
        if not (dt > 0.0 and dt < math.inf):
            raise InputError(f"time step dt must be a positive number of seconds, got {dt!r}")
        if not nu > 0.0:
            raise InputError(f"speed factor nu must be > 0 (inf halts), got {nu!r}")
        rate = 0.0 if nu == math.inf else 1.0 / nu
        self._run_step(self._state, float(dt), rate, self._demo, self._out)

    def switch(self, demo, progress):
        """Change to another demonstration's DMP, keeping the state continuous.

        Positions and orientations are kept; ``z`` and ``eta`` are rescaled by
        ``tau_new / tau_old`` so the physical velocities are kept too; the
        progress is set; the drive is cross-faded over ``crossfade_time``
        (see the module docstring). Switching during a cross-fade is continuous
        as well: the blend in force at the switch becomes the held drive.

        Parameters
        ----------
        demo : int
        progress : float
            Progress ``s / tau_new`` to continue from (usually the current one).
        """
        j = self._check_demo(demo)
        progress = self._check_progress(progress)
        d, a, lay = self._d, self._a, self._lay
        st = self._state
        rho = float(self.dmps.duration[j] / self.dmps.duration[self._demo])
        c = d + 3 * a
        # In the new demonstration's units (k_new = k_old / rho, z_new = rho z_old) the old
        # DMP's step dz_old = k_old (P - alpha c z_old) reads dz_new = k_new (rho^2 P - alpha rho c z_new).
        held = st[lay["p_from"] : lay["p_from"] + c]
        np.multiply(st[lay["p_cur"] : lay["p_cur"] + c], rho * rho, out=held)
        st[lay["c_from"]] = rho * st[lay["c_cur"]]
        st[d : 2 * d] *= rho
        st[2 * d + 4 * a : 2 * d + 7 * a] *= rho
        st[lay["s"]] = progress * float(self.dmps.duration[j])
        self._demo = j
        if self.settings.crossfade_time > 0.0:
            # blend 0: the drive is exactly the held one, so the acceleration is continuous
            st[lay["fade"]] = 0.0
            st[lay["p_cur"] : lay["p_cur"] + c] = held
            st[lay["c_cur"]] = st[lay["c_from"]]
        else:
            st[lay["fade"]] = 1.0
            self._run_drive(st, j)
        self._run_readout()

    # -- read-out ------------------------------------------------------------------------
    @property
    def demo(self):
        """Index of the demonstration being replayed."""
        return self._demo

    @property
    def progress(self):
        """Progress ``s / tau_j`` (fraction of the demonstration travelled; may exceed 1)."""
        return float(self._state[self._s_index]) / self._durations[self._demo]

    @property
    def clock(self):
        """Demonstration seconds travelled ``s``."""
        return float(self._state[self._lay["s"]])

    @property
    def rate(self):
        """Rate ``1 / nu`` of the last step (0 when halted)."""
        return float(self._state[self._lay["rate"]])

    @property
    def fading(self):
        """Whether a switch's cross-fade is in progress."""
        return bool(self._state[self._lay["fade"]] < 1.0)

    @property
    def position(self):
        """ndarray, shape (A, 3): commanded positions, metres (read-only view)."""
        return self._position

    @property
    def scalars(self):
        """ndarray, shape (S,): commanded scalar channels (read-only view)."""
        return self._scalars

    @property
    def orientation(self):
        """ndarray, shape (A, 4): commanded unit quaternions ``[w, x, y, z]`` (read-only view)."""
        return self._orientation

    @property
    def pose(self):
        """ndarray, shape (A, 7): commanded poses ``[x y z qw qx qy qz]`` (read-only buffer)."""
        return self._pose

    def read_pose(self, out):
        """Copy the commanded poses into ``out`` (A, 7) and return it."""
        out[...] = self._pose
        return out

    @property
    def velocity(self):
        """ndarray, shape (A, 6): commanded linear (m/s) and angular (rad/s, world frame) velocities.

        ``r z / tau_j`` and ``r eta / tau_j`` with the rate ``r`` of the last step
        (zero after a halt, a reset or before the first step); read-only buffer.
        """
        return self._velocity

    def read_velocity(self, out):
        """Copy the commanded velocities into ``out`` (A, 6) and return it."""
        out[...] = self._velocity
        return out

    @property
    def scalar_rates(self):
        """ndarray, shape (S,): commanded rates of the scalar channels, units per second (read-only buffer)."""
        return self._scalar_rates

    def read_path_velocity(self, out, scalar_out=None):
        """Velocities if replayed at rate 1 (``nu = 1``): ``z / tau_j`` and ``eta / tau_j`` per arm.

        Parameters
        ----------
        out : ndarray, shape (A, 6)
            Receives linear (m/s) and angular (rad/s) velocities.
        scalar_out : ndarray, shape (S,), optional
            Receives the scalar channels' rates (units per second).

        Returns
        -------
        out
        """
        st, d, a = self._state, self._d, self._a
        tau = self._durations[self._demo]
        np.divide(st[d : d + 3 * a].reshape(a, 3), tau, out=out[:, :3])
        np.divide(st[2 * d + 4 * a : 2 * d + 7 * a].reshape(a, 3), tau, out=out[:, 3:])
        if scalar_out is not None:
            np.divide(st[d + 3 * a : 2 * d], tau, out=scalar_out)
        return out

    def path_speeds(self, inverse_limits=()):
        """Fastest linear and angular speed over the arms if replayed at rate 1 (``nu = 1``), and the
        scalar channels' rates at rate 1 against their limits.

        ``|z| / tau_j`` and ``|eta| / tau_j`` per arm: the commanded speeds are these
        times the rate, which is how a controller caps the rate to keep within
        velocity limits without leaving the path. The scalar part is
        ``max_k |z_k| / tau_j * inverse_limits[k]`` over the scalar channels' scaled
        velocities ``z_k``: the commanded scalar rates are the rate times
        ``|z_k| / tau_j``, so a rate up to ``1 / load`` keeps every channel within
        its limit, as ``v_max / linear`` keeps the speed.

        Parameters
        ----------
        inverse_limits : sequence of float, length S, optional
            ``1 / limit`` per scalar channel, seconds per channel unit (0: the channel has no
            limit; empty: none has).

        Returns
        -------
        linear : float
            m/s.
        angular : float
            rad/s.
        load : float
            Seconds per demonstration second; 0 without scalar channels or limits.
        """
        st, d, a = self._state, self._d, self._a
        tau = self._durations[self._demo]
        # on Python floats: a handful of numbers, where NumPy's per-call overhead would dominate; the
        # positions' and the scalars' scaled velocities in one read (they are adjacent in the state)
        z = st[d : 2 * d].tolist()
        e = st[2 * d + 4 * a : 2 * d + 7 * a].tolist()
        lin = ang = load = 0.0
        for i in range(0, 3 * a, 3):
            lin = max(lin, z[i] * z[i] + z[i + 1] * z[i + 1] + z[i + 2] * z[i + 2])
            ang = max(ang, e[i] * e[i] + e[i + 1] * e[i + 1] + e[i + 2] * e[i + 2])
        k = 3 * a  # the scalars' z after the positions'
        for inverse in inverse_limits:
            rate = abs(z[k]) * inverse
            if rate > load:
                load = rate
            k += 1
        return math.sqrt(lin) / tau, math.sqrt(ang) / tau, load / tau

    def get_state(self):
        """A copy of the full internal state (for tests and diagnostics): ``(demo, state vector)``."""
        return self._demo, self._state.copy()


# ---------------------------------------------------------------------------------------
# offline roll-out
# ---------------------------------------------------------------------------------------


def rollout(dmps, demo, dt, nu, progress=0.0, settings=None, switches=None):
    """Integrate a demonstration's DMP open loop with a speed profile.

    Parameters
    ----------
    dmps : FollowerDMPs
    demo : int
        Demonstration to start in.
    dt : float
        Wall-clock tick, seconds.
    nu : array-like, shape (n,)
        Speed factor of each tick (``inf`` halts).
    progress : float
        Starting progress (the state starts at the demonstrated pose there).
    settings : DMPSettings, optional
    switches : dict of int to (int, float), optional
        Before tick ``i``, switch to ``(demo, progress)``; a progress of
        ``None`` keeps the current fraction.

    Returns
    -------
    dict of ndarray
        ``t`` (n+1,), ``pose`` (n+1, A, 7), ``velocity`` (n+1, A, 6),
        ``scalars`` (n+1, S), ``scalar_rates`` (n+1, S), ``progress`` (n+1,),
        ``demo`` (n+1,); row 0 is the initial state, row ``i`` the state
        after tick ``i``.
    """
    nu = np.asarray(nu, dtype=float).reshape(-1)
    integ = DMPIntegrator(dmps, settings)
    integ.reset(demo, progress)
    n = len(nu)
    a, s = dmps.n_arms, dmps.n_scalars
    out = {
        "t": np.arange(n + 1) * float(dt),
        "pose": np.empty((n + 1, a, 7)),
        "velocity": np.empty((n + 1, a, 6)),
        "scalars": np.empty((n + 1, s)),
        "scalar_rates": np.empty((n + 1, s)),
        "progress": np.empty(n + 1),
        "demo": np.empty(n + 1, dtype=np.int64),
    }
    switches = {} if switches is None else switches

    def record(i):
        integ.read_pose(out["pose"][i])
        integ.read_velocity(out["velocity"][i])
        out["scalars"][i] = integ.scalars
        out["scalar_rates"][i] = integ.scalar_rates
        out["progress"][i] = integ.progress
        out["demo"][i] = integ.demo

    record(0)
    for i in range(n):
        if i in switches:
            target, p = switches[i]
            integ.switch(target, integ.progress if p is None else p)
        integ.step(dt, nu[i])
        record(i + 1)
    return out
