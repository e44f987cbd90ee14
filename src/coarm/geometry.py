"""Pose geometry: unit quaternions, the weighted pose distance and the pose mean.

Conventions (DESIGN §2): positions in metres, quaternions unit and scalar first
``[w, x, y, z]``; ``q`` and ``-q`` are the same rotation and every function here
treats them so. A *pose* is a row ``[x, y, z, qw, qx, qy, qz]`` (shape ``(..., 7)``);
a *state* of several arms is the concatenation of their poses (shape
``(..., 7 * n_arms)``). Every function is vectorized over leading axes.

ROS messages order quaternions ``[x, y, z, w]``; convert with
:func:`quaternion_from_ros` / :func:`quaternion_to_ros` at the I/O edge only.
"""

from __future__ import annotations

import numpy as np

#: Number of numbers in one pose row.
POSE_SIZE = 7
#: Names of the pose channels, in pose-row order.
POSE_CHANNELS = ("x", "y", "z", "qw", "qx", "qy", "qz")
#: Largest plausible magnitude of a position coordinate, metres (1000 km). No robot pose lies
#: farther from its frame's origin; a larger number is a unit error or damage, and squaring
#: differences of numbers far beyond it (1e155) overflows.
MAX_POSITION = 1e6

#: Default weight of the position term, per metre.
DEFAULT_POSITION_WEIGHT = 1.0
#: Default weight of the orientation term, metres per radian: 1 rad of rotation
#: counts as much as 3 cm of translation (1 deg ~ 0.5 mm). Tool orientation is the
#: noisier signal on cable-driven instruments (paper, Discussion), hence the
#: lighter weight.
DEFAULT_ORIENTATION_WEIGHT = 0.03

_SMALL = 1e-12


def quaternion_product(q1, q2):
    """Hamilton product ``q1 * q2``.

    Parameters
    ----------
    q1, q2 : array-like, shape (..., 4)
        Quaternions ``[w, x, y, z]``; broadcast against each other.

    Returns
    -------
    q : ndarray, shape (..., 4)
    """
    q1 = np.asarray(q1, dtype=float)
    q2 = np.asarray(q2, dtype=float)
    w1, x1, y1, z1 = np.moveaxis(q1, -1, 0)
    w2, x2, y2, z2 = np.moveaxis(q2, -1, 0)
    return np.stack(
        [
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        ],
        axis=-1,
    )


def quaternion_conjugate(q):
    """Conjugate ``[w, -x, -y, -z]`` (the inverse of a unit quaternion).

    Parameters
    ----------
    q : array-like, shape (..., 4)

    Returns
    -------
    q_conj : ndarray, shape (..., 4)
    """
    q = np.array(q, dtype=float)
    q[..., 1:] *= -1.0
    return q


def normalize_quaternions(q):
    """Scale quaternions to unit norm.

    Parameters
    ----------
    q : array-like, shape (..., 4)
        Non-zero quaternions.

    Returns
    -------
    q_unit : ndarray, shape (..., 4)
    """
    q = np.asarray(q, dtype=float)
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def quaternion_log(q):
    """Logarithm of a unit quaternion, ``arccos(w) * u / |u|`` (zero for ``u = 0``).

    This is half the rotation vector when ``w >= 0``; callers choose the
    hemisphere (``q`` or ``-q``) before taking the log.

    Parameters
    ----------
    q : array-like, shape (..., 4)
        Unit quaternions ``[w, x, y, z]``.

    Returns
    -------
    r : ndarray, shape (..., 3)
        Radians.
    """
    q = np.asarray(q, dtype=float)
    w = np.clip(q[..., 0], -1.0, 1.0)
    u = q[..., 1:]
    norm_u = np.linalg.norm(u, axis=-1)
    angle = np.arctan2(norm_u, w)  # == arccos(w) for unit q, accurate near w = +-1
    scale = np.where(norm_u > _SMALL, angle / np.maximum(norm_u, _SMALL), 1.0)
    return u * scale[..., None]


def quaternion_exp(r):
    """Exponential of a pure quaternion ``(0, r)``: ``(cos|r|, sin|r| r / |r|)``.

    Parameters
    ----------
    r : array-like, shape (..., 3)
        Radians (half the rotation vector).

    Returns
    -------
    q : ndarray, shape (..., 4)
        Unit quaternions.
    """
    r = np.asarray(r, dtype=float)
    angle = np.linalg.norm(r, axis=-1)
    # sin(a)/a with its Taylor series near zero, so exp(log(q)) is exact for tiny angles
    sinc = np.where(angle > 1e-6, np.sin(angle) / np.maximum(angle, _SMALL), 1.0 - angle**2 / 6.0)
    return np.concatenate([np.cos(angle)[..., None], r * sinc[..., None]], axis=-1)


def quaternion_angle(q1, q2):
    """Rotation angle between orientations, ``2 arccos(|q1 . q2|)``, in ``[0, pi]``.

    Parameters
    ----------
    q1, q2 : array-like, shape (..., 4)
        Unit quaternions; the sign of either does not matter.

    Returns
    -------
    angle : ndarray, shape (...)
        Radians.
    """
    dot = np.abs(np.sum(np.asarray(q1, dtype=float) * np.asarray(q2, dtype=float), axis=-1))
    return 2.0 * np.arccos(np.clip(dot, 0.0, 1.0))


def slerp(q0, q1, fraction):
    """Spherical linear interpolation along the shorter arc.

    Parameters
    ----------
    q0, q1 : array-like, shape (..., 4)
        Unit quaternions at ``fraction = 0`` and ``fraction = 1``.
    fraction : array-like, shape (...)
        Interpolation parameter, usually in ``[0, 1]``.

    Returns
    -------
    q : ndarray, shape (..., 4)
        Unit quaternions; ``q0`` exactly at 0 and ``q1`` (or ``-q1``) at 1.
    """
    q0 = np.asarray(q0, dtype=float)
    q1 = np.asarray(q1, dtype=float)
    fraction = np.asarray(fraction, dtype=float)
    dot = np.sum(q0 * q1, axis=-1)
    q1 = np.where((dot < 0.0)[..., None], -q1, q1)
    dot = np.abs(dot)
    theta = np.arccos(np.clip(dot, -1.0, 1.0))
    sin_theta = np.sin(theta)
    close = sin_theta < 1e-9
    safe = np.where(close, 1.0, sin_theta)
    a = np.where(close, 1.0 - fraction, np.sin((1.0 - fraction) * theta) / safe)
    b = np.where(close, fraction, np.sin(fraction * theta) / safe)
    return normalize_quaternions(a[..., None] * q0 + b[..., None] * q1)


def make_sign_continuous(q):
    """Flip signs so that consecutive quaternions lie in the same hemisphere.

    Parameters
    ----------
    q : array-like, shape (n, 4)
        A sequence of unit quaternions.

    Returns
    -------
    q_cont : ndarray, shape (n, 4)
        The same rotations with ``q_cont[i] . q_cont[i + 1] >= 0`` and
        ``q_cont[0] == q[0]``.
    """
    q = np.array(q, dtype=float)
    if len(q) < 2:
        return q
    flips = np.sum(q[1:] * q[:-1], axis=-1) < 0.0
    # sign of sample i = product of the flips before it
    sign = np.concatenate([[1.0], np.where(np.cumsum(flips) % 2 == 1, -1.0, 1.0)])
    return q * sign[:, None]


def quaternion_from_ros(xyzw):
    """ROS order ``[x, y, z, w]`` to coarm order ``[w, x, y, z]``."""
    xyzw = np.asarray(xyzw, dtype=float)
    return np.concatenate([xyzw[..., 3:4], xyzw[..., :3]], axis=-1)


def quaternion_to_ros(wxyz):
    """coarm order ``[w, x, y, z]`` to ROS order ``[x, y, z, w]``."""
    wxyz = np.asarray(wxyz, dtype=float)
    return np.concatenate([wxyz[..., 1:], wxyz[..., :1]], axis=-1)


def quaternion_from_matrix(matrix, orthonormalize=True):
    """Unit quaternions from rotation matrices.

    Matrices that are only nearly orthonormal (recorded kinematics often are)
    are projected onto the closest rotation (SVD) first; those already
    orthonormal to 1e-9 are taken as they are. The conversion is Shepperd's:
    from whichever of ``w, x, y, z`` is largest, so it is accurate for every
    rotation.

    Parameters
    ----------
    matrix : array-like, shape (..., 3, 3)
    orthonormalize : bool
        Project onto the closest rotation where needed.

    Returns
    -------
    q : ndarray, shape (..., 4)
        ``[w, x, y, z]`` with ``w >= 0``.
    """
    m = np.asarray(matrix, dtype=float)
    r = m.reshape(-1, 3, 3).copy()
    if orthonormalize and len(r):
        off = np.abs(np.einsum("nji,njk->nik", r, r) - np.eye(3)).max(axis=(1, 2)) > 1e-9
        off |= np.linalg.det(r) <= 0.0
        if off.any():
            u, _, vt = np.linalg.svd(r[off])
            det = np.linalg.det(u @ vt)
            u[:, :, -1] *= det[:, None]
            r[off] = u @ vt
    trace = r[:, 0, 0] + r[:, 1, 1] + r[:, 2, 2]
    # 4 w^2 = 1 + trace, 4 x^2 = 1 + 2 r00 - trace, ...: use the largest for the divisions
    squares = np.stack(
        [1.0 + trace, 1.0 + 2.0 * r[:, 0, 0] - trace, 1.0 + 2.0 * r[:, 1, 1] - trace, 1.0 + 2.0 * r[:, 2, 2] - trace],
        axis=1,
    )
    k = np.argmax(squares, axis=1)
    big = 0.5 * np.sqrt(np.maximum(squares[np.arange(len(r)), k], 1e-300))
    q = np.empty((len(r), 4))
    sx = r[:, 2, 1] - r[:, 1, 2]
    sy = r[:, 0, 2] - r[:, 2, 0]
    sz = r[:, 1, 0] - r[:, 0, 1]
    pxy = r[:, 0, 1] + r[:, 1, 0]
    pxz = r[:, 0, 2] + r[:, 2, 0]
    pyz = r[:, 1, 2] + r[:, 2, 1]
    f = 0.25 / big
    cases = [
        (k == 0, (big, sx * f, sy * f, sz * f)),
        (k == 1, (sx * f, big, pxy * f, pxz * f)),
        (k == 2, (sy * f, pxy * f, big, pyz * f)),
        (k == 3, (sz * f, pxz * f, pyz * f, big)),
    ]
    for sel, parts in cases:
        for c in range(4):
            q[sel, c] = parts[c][sel]
    q = normalize_quaternions(q)
    q = np.where(q[:, :1] < 0.0, -q, q)
    return q.reshape(m.shape[:-2] + (4,))


def matrix_from_quaternion(q):
    """Rotation matrices from unit quaternions.

    Parameters
    ----------
    q : array-like, shape (..., 4)

    Returns
    -------
    matrix : ndarray, shape (..., 3, 3)
    """
    w, x, y, z = np.moveaxis(normalize_quaternions(q), -1, 0)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
            np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
            np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
        ],
        axis=-2,
    )


def _split_arms(state):
    state = np.asarray(state, dtype=float)
    if state.shape[-1] % POSE_SIZE:
        raise ValueError(f"last axis must hold 7 numbers per arm, got {state.shape[-1]}")
    return state.reshape(state.shape[:-1] + (state.shape[-1] // POSE_SIZE, POSE_SIZE))


def pose_distance(
    a,
    b,
    position_weight=DEFAULT_POSITION_WEIGHT,
    orientation_weight=DEFAULT_ORIENTATION_WEIGHT,
):
    """Weighted pose distance ``w_p |p_a - p_b| + w_q 2 arccos(|q_a . q_b|)``, summed over arms.

    Parameters
    ----------
    a, b : array-like, shape (..., 7 * n_arms)
        Poses or multi-arm states; broadcast against each other.
    position_weight : float
        Weight of the position term, per metre.
    orientation_weight : float
        Weight of the orientation term, metres per radian.

    Returns
    -------
    d : ndarray, shape (...)
        In metres-equivalent (metres when ``position_weight = 1``).
    """
    a = _split_arms(a)
    b = _split_arms(b)
    dp = np.linalg.norm(a[..., :3] - b[..., :3], axis=-1)
    dq = quaternion_angle(a[..., 3:], b[..., 3:])
    return np.sum(position_weight * dp + orientation_weight * dq, axis=-1)


def pose_mean(states, reference=None, weights=None):
    """Mean of poses: arithmetic mean of positions, sign-aligned normalized mean of quaternions.

    Each quaternion is flipped into the hemisphere of a reference (default: the
    first sample of that arm) before averaging, so the result does not depend
    on the signs of the inputs.

    Parameters
    ----------
    states : array-like, shape (n, 7 * n_arms)
        ``n >= 1`` poses or multi-arm states.
    reference : array-like, shape (7 * n_arms,), optional
        State whose quaternions define the hemisphere.
    weights : array-like, shape (n,), optional
        Non-negative sample weights.

    Returns
    -------
    mean : ndarray, shape (7 * n_arms,)
    """
    s = _split_arms(states)
    if s.ndim != 3 or len(s) == 0:
        raise ValueError("pose_mean needs a non-empty (n, 7 * n_arms) array")
    ref = s[0] if reference is None else _split_arms(reference)
    w = np.ones(len(s)) if weights is None else np.asarray(weights, dtype=float)
    w = w / np.sum(w)
    pos = np.einsum("n,nac->ac", w, s[:, :, :3])
    q = s[:, :, 3:]
    sign = np.where(np.sum(q * ref[None, :, 3:], axis=-1) < 0.0, -1.0, 1.0)
    qm = np.einsum("n,na,nac->ac", w, sign, q)
    norm = np.linalg.norm(qm, axis=-1, keepdims=True)
    # antipodal inputs can cancel: fall back to the reference orientation
    qm = np.where(norm > _SMALL, qm / np.maximum(norm, _SMALL), ref[:, 3:])
    return np.concatenate([pos, qm], axis=-1).reshape(-1)
