"""Benchmarks behind ``coarm bench``: self-contained functions returning plain dicts.

Each benchmark builds what it needs (synthetic demonstrations unless given a
:class:`~coarm.demonstrations.DemonstrationSet`), measures with
:func:`time.perf_counter_ns` and reports medians and 99th percentiles: the
machine is shared and noisy, so single timings mean little and speed
comparisons are ratios measured in the same run. Every function takes a
``quick`` flag that shrinks the work to a few seconds for tests and CI.

Hierarchical database and recognition:

* :func:`database_build_benchmark` -- build time and peak traced memory at
  paper scale (about 11 000 samples) and 10x.
* :func:`recognition_benchmark` -- per-search latency of the hierarchical search
  on windows taken from noisy, speed-varied executions of the demonstrations.
* :func:`speedup_vs_bruteforce` -- the paper's brute-force enumeration (NumPy,
  the matrix G) against the fast path, same database and windows.
* :func:`pruning_survival` -- how often the pruned search keeps the leaf the
  unpruned search would pick.
"""

from __future__ import annotations

import time
import tracemalloc

import numpy as np

from .demonstrations import ArmTrajectory, Demonstration, DemonstrationSet
from .geometry import quaternion_exp, quaternion_product, slerp

#: Paper scale: four demonstrations of about 22 s at 125 Hz (m = 11 135 in the paper).
PAPER_DEMOS = 4
PAPER_RATE = 125.0


# -- synthetic demonstrations ---------------------------------------------------------------------


def _min_jerk(s):
    """Minimum-jerk profile 10 s^3 - 15 s^4 + 6 s^5 on [0, 1]."""
    return s**3 * (10.0 - 15.0 * s + 6.0 * s * s)


def _rotation(axis_angle):
    """Unit quaternion of a rotation vector (radians)."""
    return quaternion_exp(0.5 * np.asarray(axis_angle, dtype=float))


def _via_point_motion(points, quats, move_times, dwell_times, rate):
    """Piecewise minimum-jerk motion through poses, dwelling at each one.

    Parameters
    ----------
    points : ndarray, shape (k, 3)
    quats : ndarray, shape (k, 4)
    move_times : ndarray, shape (k - 1,)
        Seconds to move from pose i to pose i + 1.
    dwell_times : ndarray, shape (k,)
        Seconds to hold pose i before moving on.
    rate : float
        Samples per second.

    Returns
    -------
    pose : ndarray, shape (n, 7)
    """
    pieces = []
    for i in range(len(points)):
        n_dwell = int(round(dwell_times[i] * rate))
        if n_dwell:
            pieces.append(np.tile(np.concatenate([points[i], quats[i]]), (n_dwell, 1)))
        if i + 1 < len(points):
            n_move = max(int(round(move_times[i] * rate)), 2)
            s = _min_jerk(np.arange(n_move) / n_move)
            p = points[i] + s[:, None] * (points[i + 1] - points[i])
            q = slerp(quats[i], quats[i + 1], s)
            pieces.append(np.concatenate([p, q], axis=1))
    return np.concatenate(pieces, axis=0)


def synthetic_demonstrations(n_demos=PAPER_DEMOS, rate=PAPER_RATE, seed=0, noise=1e-4, wobble=1.5e-3):
    """Peg-transfer-like bimanual demonstrations for benchmarks and tests.

    Each demonstration starts and ends at the same rest pose (shared by all
    demonstrations), reaches a ring at its own place (with a tool rotation of
    20-40 degrees), dwells to grasp it, carries it to a handover point shared by
    all demonstrations, dwells there and returns to rest: smooth 3-D motion
    with orientation changes, dwells and shared start/end poses, about 22 s at
    125 Hz per demonstration (four of them give the paper's m of about 11 000).
    The follower mirrors the task on the other side of the board.

    Parameters
    ----------
    n_demos : int
        Number of demonstrations (4 = paper scale, 40 = 10x).
    rate : float
        Samples per second.
    seed : int
        Seed of the ring places, timings and the human wobble.
    noise : float
        Standard deviation of white sensor noise on positions, metres.
    wobble : float
        Amplitude of slow, smooth deviation from the ideal path, metres.

    Returns
    -------
    DemonstrationSet
        Arms ``leader`` and ``follower`` (with a ``grasper`` channel).
    """
    rng = np.random.default_rng(seed)
    rest = np.array([-0.06, 0.0, 0.08])
    handover = np.array([0.0, 0.02, 0.06])
    q_rest = _rotation([0.0, 0.0, 0.0])
    demos = []
    for j in range(n_demos):
        # rings on an arc on the leader's side of the board, ~3 cm apart for 4 demos
        angle = np.pi * (0.2 + 0.6 * (j + rng.uniform(-0.3, 0.3)) / max(n_demos - 1, 1))
        ring = np.array([-0.07 + 0.05 * np.cos(angle), 0.05 * np.sin(angle) - 0.02, 0.02])
        above = ring + np.array([0.0, 0.0, 0.025])
        tilt = np.deg2rad(rng.uniform(20.0, 40.0))
        q_grasp = _rotation([tilt * np.cos(angle), tilt * np.sin(angle), 0.3 * tilt])
        q_hand = _rotation([0.0, np.deg2rad(-30.0), np.deg2rad(15.0)])
        points = np.array([rest, above, ring, above, handover, handover + [0.0, 0.0, 0.015], rest])
        quats = np.array([q_rest, q_grasp, q_grasp, q_grasp, q_hand, q_hand, q_rest])
        speed = rng.uniform(0.85, 1.15)
        move = speed * np.array([3.8, 2.0, 2.0, 4.2, 1.5, 4.2])
        dwell = speed * np.array([1.0, 0.0, 1.2, 0.0, 1.5, 0.0, 1.0])
        leader = _via_point_motion(points, quats, move, dwell, rate)
        n = len(leader)
        t = np.arange(n) / rate
        # slow human wobble: a few random low-frequency sinusoids per axis
        freq = rng.uniform(0.1, 0.6, size=(3, 3))
        phase = rng.uniform(0.0, 2 * np.pi, size=(3, 3))
        amp = wobble * rng.uniform(0.3, 1.0, size=(3, 3)) / 3.0
        drift = np.sum(amp[None] * np.sin(2 * np.pi * freq[None] * t[:, None, None] + phase[None]), axis=2)
        leader[:, :3] += drift + noise * rng.standard_normal((n, 3))
        twist = np.deg2rad(2.0) * np.sin(2 * np.pi * 0.3 * t + j)
        leader[:, 3:] = quaternion_product(leader[:, 3:], _rotation(np.stack([0 * t, 0 * t, twist], 1)))
        # follower: mirror image of the leader through x = 0, and a grasper that closes at the handover
        follower = leader.copy()
        follower[:, 0] *= -1.0
        follower[:, 5:] *= -1.0  # the rotation mirrored through the y-z plane
        grasper = np.where(t > t[-1] * 0.6, 0.1, 0.8)
        arms = {
            "leader": ArmTrajectory(pose=leader),
            "follower": ArmTrajectory(pose=follower, scalars={"grasper": grasper}),
        }
        demos.append(Demonstration(f"ring{j + 1}", t, arms, source="synthetic"))
    return DemonstrationSet(demos)


def execution_windows(
    demonstrations, n_windows, window=3, period=None, speed=(0.5, 2.0), noise=5e-4, angle_noise=np.deg2rad(0.5), seed=0
):
    """Sliding windows taken from simulated executions of the demonstrations.

    An operator repeating demonstration ``j`` at speed ``s`` (uniform in
    ``speed``) produces, after resampling to the database's sample period
    ``dt``, leader states at demo times ``tau, tau + s dt, ..., tau + (w - 1) s dt``;
    each is interpolated (positions linearly, orientations by slerp) and then
    disturbed by sensor noise.

    Parameters
    ----------
    demonstrations : DemonstrationSet
    n_windows : int
    window : int
        Samples per window ``w``.
    period : float, optional
        Sample period of the windows (default: the set's sample period).
    speed : (float, float)
        Range of operator speeds relative to the demonstration.
    noise : float
        Standard deviation of position noise per axis, metres.
    angle_noise : float
        Standard deviation of orientation noise per axis, radians.
    seed : int

    Returns
    -------
    windows : ndarray, shape (n_windows, w, 7 L)
    demo : ndarray of int64, shape (n_windows,)
        Demonstration each window was taken from.
    elapsed : ndarray, shape (n_windows,)
        Demo time of the newest sample of each window, seconds.
    """
    rng = np.random.default_rng(seed)
    period = demonstrations.sample_period if period is None else float(period)
    leaders = demonstrations.task.leaders
    n_arms = len(leaders)
    demo = rng.integers(0, len(demonstrations), n_windows)
    s = rng.uniform(speed[0], speed[1], n_windows)
    out = np.empty((n_windows, window, 7 * n_arms))
    newest = np.empty(n_windows)
    for j in range(len(demonstrations)):
        rows = np.flatnonzero(demo == j)
        if not len(rows):
            continue
        d = demonstrations[j]
        span = (window - 1) * s[rows] * period
        start = rng.uniform(0.0, 1.0, len(rows)) * np.maximum(d.duration - span, 0.0)
        times = start[:, None] + np.arange(window)[None, :] * (s[rows] * period)[:, None]
        times = np.minimum(times, d.duration).reshape(-1)
        newest[rows] = times.reshape(len(rows), window)[:, -1]
        t = d.elapsed
        i = np.clip(np.searchsorted(t, times, side="right") - 1, 0, len(t) - 2)
        f = np.clip((times - t[i]) / (t[i + 1] - t[i]), 0.0, 1.0)
        for a, name in enumerate(leaders):
            pose = d.arms[name].pose
            pos = pose[i, :3] + f[:, None] * (pose[i + 1, :3] - pose[i, :3])
            quat = slerp(pose[i, 3:], pose[i + 1, 3:], f)
            pos = pos + noise * rng.standard_normal(pos.shape)
            quat = quaternion_product(quat, quaternion_exp(0.5 * angle_noise * rng.standard_normal((len(quat), 3))))
            block = np.concatenate([pos, quat], axis=1).reshape(len(rows), window, 7)
            out[rows, :, 7 * a : 7 * a + 7] = block
    return out, demo.astype(np.int64), newest
