"""Built-in tasks and a simulated operator: demonstrations and executions with ground truth.

Two built-in tasks, generated (seeded, reproducible) rather than recorded:

* :func:`peg_transfer` -- the paper's evaluation task: a bimanual peg transfer.
  Four demonstrations ``ring-1`` .. ``ring-4``; in each the ``leader`` picks
  ring k from a left peg, carries it to a handover point in the middle and
  holds it there while the ``follower`` comes, grasps it (channel
  ``follower.grasper``, opening angle in radians) and places it on the
  matching right peg while the leader waits at its rest pose.
* :func:`endoscope_task` -- three arms: two tools ``tool_a`` and ``tool_b``
  lead (one holds tissue, the other stitches), an endoscope ``camera``
  follows and keeps both tools in view.

Trajectories are built from via poses joined by minimum-jerk segments (zero
velocity and acceleration at each via pose, as in point-to-point human reaching),
with dwells where a hand holds still, slightly different timing per
demonstration and a small, spatially smooth wander (sub-millimetre, a fraction of
a degree) that vanishes at the rest poses. Dwells stay exactly still: a
demonstrated dwell is one of the hard cases coarm must handle (DESIGN §4.5),
and so are the rest poses every demonstration starts and ends at.

:func:`simulate_operator` replays a demonstration as a *new execution* at a
control rate: an operator with a speed profile (slow, fast, wandering), pauses,
sensor noise, quaternion sign flips and an optional change of intent onto
another demonstration. It returns the observed leader stream together with its
ground truth (:class:`Execution`): the true demonstration and phase per tick and
the in-sync follower target, i.e. the demonstrated follower at the true phase.
:func:`standard_executions` is the suite ``coarm evaluate`` scores, and
:func:`write_scenario` writes a task and its suite as CSV files
(``coarm scenario``).
"""

from __future__ import annotations

import csv
import json
import math
import numbers
import os
from dataclasses import dataclass, field

import numpy as np

from .demonstrations import ArmTrajectory, Demonstration, DemonstrationSet, Task
from .errors import InputError, SettingsError
from .geometry import (
    POSE_CHANNELS,
    POSE_SIZE,
    normalize_quaternions,
    pose_distance,
    quaternion_exp,
    quaternion_from_matrix,
    quaternion_product,
    slerp,
)

# ---------------------------------------------------------------------------------------
# minimum-jerk profiles and keyframe scripts
# ---------------------------------------------------------------------------------------


def minimum_jerk(x):
    """Minimum-jerk progress ``10x^3 - 15x^4 + 6x^5`` for ``x`` clipped to ``[0, 1]``.

    Zero velocity and acceleration at both ends: the time course of a human
    point-to-point movement (Flash & Hogan, 1985).

    Parameters
    ----------
    x : array-like
        Normalized time.

    Returns
    -------
    s : ndarray
        Progress in ``[0, 1]``.
    """
    x = np.clip(np.asarray(x, dtype=float), 0.0, 1.0)
    return x * x * x * (10.0 + x * (-15.0 + 6.0 * x))


def _minimum_jerk_integral(x):
    """``integral_0^x minimum_jerk`` = ``2.5x^4 - 3x^5 + x^6`` (1/2 at x = 1)."""
    x = np.clip(np.asarray(x, dtype=float), 0.0, 1.0)
    return x**4 * (2.5 + x * (-3.0 + x))


class _Script:
    """Keyframes of one channel: hold a value, move to the next one (minimum jerk).

    Values are 7-vectors (a pose) or scalars. Only a handful of keyframes per
    demonstration: the per-sample work happens vectorized in :func:`_progress`.
    """

    def __init__(self, value, bump_size=3):
        self.values = [np.asarray(value, dtype=float)]
        self.arrive = [0.0]
        self.depart = [0.0]
        self.bumps = []
        self._bump_size = bump_size

    @property
    def time(self):
        return self.depart[-1]

    def dwell(self, seconds):
        self.depart[-1] += float(seconds)
        return self

    def hold_until(self, t):
        if t < self.depart[-1] - 1e-9:
            raise RuntimeError(f"script goes back in time: {t} < {self.depart[-1]}")
        self.depart[-1] = max(float(t), self.depart[-1])
        return self

    def move(self, value, seconds, bump=None):
        """Move to ``value`` in ``seconds``; ``bump`` bows the path (peak offset mid-way)."""
        start = self.time
        self.values.append(np.asarray(value, dtype=float))
        self.bumps.append(np.zeros(self._bump_size) if bump is None else np.asarray(bump, dtype=float))
        self.arrive.append(start + float(seconds))
        self.depart.append(start + float(seconds))
        return self

    def arrays(self):
        bumps = self.bumps + [np.zeros(self._bump_size)]
        return np.array(self.values), np.array(self.arrive), np.array(self.depart), np.array(bumps)


def _progress(t, arrive, depart):
    """Keyframe ``j``, next keyframe ``jn`` and minimum-jerk progress ``s`` at times ``t``.

    During a dwell at keyframe ``j`` the progress is 0; while moving from ``j``
    to ``j + 1`` it runs from 0 to 1.
    """
    k = len(arrive)
    j = np.clip(np.searchsorted(arrive, t, side="right") - 1, 0, k - 1)
    jn = np.minimum(j + 1, k - 1)
    moving = (t > depart[j]) & (j < k - 1)
    span = np.where(moving, arrive[jn] - depart[j], 1.0)
    s = np.where(moving, minimum_jerk((t - depart[j]) / span), 0.0)
    return j, jn, s


def _evaluate_pose_script(script, t):
    """Poses ``(n, 7)`` and path parameter ``u = j + s`` ``(n,)`` of a pose script."""
    values, arrive, depart, bumps = script.arrays()
    j, jn, s = _progress(t, arrive, depart)
    pos = values[j, :3] + s[:, None] * (values[jn, :3] - values[j, :3]) + np.sin(np.pi * s)[:, None] * bumps[j]
    quat = slerp(values[j, 3:], values[jn, 3:], s)
    return np.concatenate([pos, quat], axis=1), j + s


def _evaluate_scalar_script(script, t):
    values, arrive, depart, _ = script.arrays()
    j, jn, s = _progress(t, arrive, depart)
    return values[j] + s * (values[jn] - values[j])


def _smooth_wander(rng, n_dims, n_components=3):
    """Random smooth function of the path parameter, peak 1, zero at both path ends.

    Returns ``f(u, u_end) -> (n, n_dims)``: a sum of a few sinusoids of
    0.12-0.45 cycles per path segment, normalized to a peak of 1 on the path,
    tapered (minimum jerk) to zero over the first and last segment so the rest
    poses stay exactly shared by all demonstrations. A function of the path
    parameter, not of time, so a dwell (no progress along the path) holds still.
    """
    freq = rng.uniform(0.12, 0.45, (n_components, n_dims))
    phase = rng.uniform(0.0, 2.0 * np.pi, (n_components, n_dims))
    weight = rng.uniform(0.5, 1.0, (n_components, n_dims))

    def f(u, u_end):
        u = np.asarray(u, dtype=float)[:, None, None]
        raw = np.sum(weight * np.sin(2.0 * np.pi * freq * u + phase), axis=1)
        grid = np.linspace(0.0, u_end, 512)[:, None, None]
        peak = np.max(np.abs(np.sum(weight * np.sin(2.0 * np.pi * freq * grid + phase), axis=1)), axis=0)
        taper = minimum_jerk(u[:, 0, 0]) * minimum_jerk(u_end - u[:, 0, 0])
        return raw / peak * taper[:, None]

    return f


def _apply_wander(pose, u, u_end, rng, position_amplitude, orientation_amplitude):
    """Add the smooth wander to a pose track: metres per axis, radians per tool axis."""
    f = _smooth_wander(rng, 6)(u, u_end)
    out = pose.copy()
    out[:, :3] += position_amplitude * f[:, :3]
    # a small rotation in the tool frame (right-multiplied), half-angle vector for exp
    dq = quaternion_exp(0.5 * orientation_amplitude * f[:, 3:])
    out[:, 3:] = normalize_quaternions(quaternion_product(pose[:, 3:], dq))
    return out


def _axis_quaternion(axis, degrees):
    axis = np.asarray(axis, dtype=float)
    return quaternion_exp(0.5 * np.radians(degrees) * axis / np.linalg.norm(axis))


def _frame_quaternion(z_axis, x_hint):
    """Quaternion of the frame whose z axis is ``z_axis`` and x axis lies toward ``x_hint``."""
    z = np.asarray(z_axis, dtype=float)
    z = z / np.linalg.norm(z)
    x = np.asarray(x_hint, dtype=float) - np.dot(x_hint, z) * z
    x = x / np.linalg.norm(x)
    y = np.cross(z, x)
    return quaternion_from_matrix(np.stack([x, y, z], axis=1))


def _tool_orientation(base, roll=0.0, pitch=0.0, yaw=0.0):
    """A tool's orientation: base, then wrist yaw (tool x), pitch (tool y), roll (shaft, tool z); degrees."""
    q = quaternion_product(base, _axis_quaternion([1, 0, 0], yaw))
    q = quaternion_product(q, _axis_quaternion([0, 1, 0], pitch))
    return normalize_quaternions(quaternion_product(q, _axis_quaternion([0, 0, 1], roll)))


def _pose(position, quaternion):
    return np.concatenate([np.asarray(position, dtype=float), quaternion])


def _sample_times(end, rate):
    n = int(math.floor(end * rate + 1e-9)) + 1
    return np.arange(n) / rate


def _check_seed(seed):
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise SettingsError(f"seed must be a whole number >= 0, got {seed!r}")


#: The fastest demonstration or control rate simulated, Hz: a model takes no demonstrations sampled faster
#: (:data:`coarm.model.MIN_SAMPLE_PERIOD`), and a stream faster than that is millions of rows a minute.
MAX_RATE = 10_000.0


def _check_rate(rate, what):
    """A sample or control rate: a positive number of Hz, at most :data:`MAX_RATE`."""
    if isinstance(rate, bool) or not isinstance(rate, (int, float)) or not math.isfinite(rate) or rate <= 0:
        raise SettingsError(f"{what} must be a positive number of Hz, got {rate!r}")
    if rate > MAX_RATE:
        raise SettingsError(f"{what} {rate!r} Hz is faster than the {MAX_RATE:g} Hz a model takes")


def _check_generator_args(seed, rate):
    _check_seed(seed)
    _check_rate(rate, "sample rate")
    if rate < 10.0:
        raise SettingsError(f"sample rate {rate!r} Hz is too low to sample the motion (use >= 10 Hz)")


# ---------------------------------------------------------------------------------------
# peg transfer
# ---------------------------------------------------------------------------------------

# Task frame: origin at the centre of the pegboard, x to the right, y away from
# the operator, z up; metres. Pegs are 25 mm tall; rings lie around their base.
#: Left pegs (ring k starts here), x/y of the peg axis.
LEFT_PEGS = np.array([[-0.050, -0.024], [-0.034, -0.006], [-0.051, 0.012], [-0.035, 0.030]])
#: Right pegs (ring k ends here), mirrored.
RIGHT_PEGS = LEFT_PEGS * np.array([-1.0, 1.0])
#: Height of the ring rim the tools grasp, m.
RING_RIM_Z = 0.008
#: Height that lifts a ring clear of a 25 mm peg, m.
CLEAR_Z = 0.040
#: Where the leader holds the ring for the handover, m.
HANDOVER = np.array([0.0, 0.004, 0.052])
#: Rest poses' positions (shared by every demonstration), m.
LEADER_REST = np.array([-0.066, -0.046, 0.074])
FOLLOWER_REST = np.array([0.066, -0.046, 0.074])
#: Tool shafts point down and inward from their ports (left tool from the left).
_LEADER_BASE = _frame_quaternion([0.45, 0.35, -1.0], [0.0, 1.0, 0.0])
_FOLLOWER_BASE = _frame_quaternion([-0.45, 0.35, -1.0], [0.0, 1.0, 0.0])
#: Wrist roll (degrees) that aligns the jaws with ring k on its left / right peg.
_LEFT_ROLL = (38.0, 55.0, 28.0, 64.0)
_RIGHT_ROLL = (-22.0, -36.0, -12.0, -47.0)
#: Grasper opening angles, rad.
GRASPER_CLOSED = 0.0
GRASPER_OPEN = 0.9
GRASPER_ON_RING = 0.08
#: Amplitude of the smooth wander: per axis, m and rad.
WANDER_POSITION = 0.0006
WANDER_ORIENTATION = np.radians(0.6)


def _peg_transfer_demo(k, rng, rate):
    """Demonstration of ring ``k`` (0-based): leader and follower scripts sampled at ``rate``."""

    def f(lo=0.9, hi=1.1):  # per-demo timing variation of one segment
        return rng.uniform(lo, hi)

    def jitter(mm):
        return rng.normal(0.0, mm * 1e-3, 3)

    def lq(roll, pitch, yaw=0.0):
        return _tool_orientation(_LEADER_BASE, roll, pitch, yaw)

    def fq(roll, pitch, yaw=0.0):
        return _tool_orientation(_FOLLOWER_BASE, roll, pitch, yaw)

    roll_l, roll_f = _LEFT_ROLL[k], _RIGHT_ROLL[k]
    ring = np.array([*LEFT_PEGS[k], RING_RIM_Z]) + jitter(0.6)
    peg = np.array([*RIGHT_PEGS[k], RING_RIM_Z]) + jitter(0.6)
    hand = HANDOVER + jitter(0.8)

    # leader: rest -> above ring k -> grasp (dwell) -> lift clear -> handover point
    lead = _Script(_pose(LEADER_REST, lq(0, 0)))
    lead.dwell(1.3 * f())
    lead.move(_pose(ring + [0.004, -0.003, 0.022], lq(roll_l, 10)), 2.2 * f(), bump=[0.0, 0.0, 0.012])
    lead.move(_pose(ring, lq(roll_l + 6, 22)), 1.0 * f())
    lead.dwell(1.0 * f())
    lead.move(_pose(ring + [0.0, 0.0, CLEAR_Z - RING_RIM_Z], lq(roll_l - 4, 12, 4)), 1.0 * f())
    lead.move(_pose(hand, lq(-30, -16, 10)), 2.4 * f(), bump=[0.0, -0.004, 0.010])
    at_handover = lead.time

    # follower: waits at rest, comes to the handover, closes its grasper on the ring
    follow = _Script(_pose(FOLLOWER_REST, fq(0, 0)))
    follow.hold_until(at_handover + 0.25 * f())
    f_start = follow.time
    follow.move(_pose(hand + [0.024, 0.0, 0.006], fq(50, 10)), 2.2 * f(), bump=[0.0, -0.004, 0.008])
    f_pregrasp = follow.time
    follow.move(_pose(hand + [0.013, 0.0, 0.0], fq(56, 16)), 0.7 * f())
    f_close = follow.time
    close = 0.6 * f()
    follow.dwell(close + 0.3 * f())
    release = follow.time

    # leader lets go, backs off and goes to rest, where it waits for the rest of the demo
    lead.hold_until(release)
    backoff = 0.7 * f()
    lead.move(_pose(hand + [-0.012, -0.004, 0.006], lq(-25, -10, 5)), backoff)
    lead.move(_pose(LEADER_REST, lq(0, 0)), 1.9 * f())

    # follower carries the ring to right peg k once the leader is clear, places it, returns
    follow.hold_until(release + 0.6 * backoff)
    above_peg = peg + [0.007, 0.0, CLEAR_Z + 0.002 - RING_RIM_Z]
    follow.move(_pose(above_peg, fq(roll_f, 6, -6)), 2.6 * f(), bump=[0.0, 0.0, 0.010])
    follow.move(_pose(peg + [0.007, 0.0, 0.002], fq(roll_f - 5, 20, -4)), 1.0 * f())
    f_place = follow.time
    opening = 0.5 * f()
    follow.dwell(opening + 0.5 * f())
    follow.move(_pose(peg + [0.007, 0.0, 0.027], fq(roll_f, 10)), 0.7 * f())
    f_return = follow.time
    follow.move(_pose(FOLLOWER_REST, fq(0, 0)), 2.2 * f(), bump=[0.0, 0.0, 0.008])
    follow.dwell(1.2 * f())
    end = follow.time
    lead.hold_until(end)

    grasper = _Script(GRASPER_CLOSED, bump_size=1)
    grasper.hold_until(f_start + 0.5 * (f_pregrasp - f_start))
    grasper.move(GRASPER_OPEN, 0.9 * f())
    grasper.hold_until(f_close).move(GRASPER_ON_RING, close)
    grasper.hold_until(f_place).move(GRASPER_OPEN, opening)
    grasper.hold_until(f_return + 0.3).move(GRASPER_CLOSED, 1.0 * f())
    grasper.hold_until(end)

    t = _sample_times(end, rate)
    arms = {}
    for name, script in (("leader", lead), ("follower", follow)):
        pose, u = _evaluate_pose_script(script, t)
        pose = _apply_wander(pose, u, len(script.values) - 1, rng, WANDER_POSITION, WANDER_ORIENTATION)
        arms[name] = pose
    scalars = {"grasper": _evaluate_scalar_script(grasper, t)}
    return Demonstration(
        f"ring-{k + 1}",
        t,
        {"leader": ArmTrajectory(arms["leader"]), "follower": ArmTrajectory(arms["follower"], scalars)},
    )


def peg_transfer(seed=0, rate=125.0):
    """The built-in bimanual peg transfer: four demonstrations ``ring-1`` .. ``ring-4``.

    In demonstration k the leader moves from its rest pose to ring k on a left
    peg, grasps it (dwell), lifts it clear and carries it to the handover point
    in the middle, where it holds still while the follower comes from its rest
    pose and closes its grasper on the ring; the leader then lets go, backs off
    and returns to its rest pose, where it waits while the follower carries the
    ring to right peg k, places it (dwell, grasper opens) and returns to rest.
    Both arms start and end every demonstration at rest poses shared by all.
    About 22 s per demonstration, ~11 000 leader samples at 125 Hz (the
    paper's m = 11 135); a workspace of 13 x 8 x 7 cm, pegs 2 cm apart,
    wrist rotations of tens of degrees.

    Parameters
    ----------
    seed : int
        Timing, grasp-point and wander variation; the same seed gives
        bit-identical arrays.
    rate : float
        Sample rate, Hz. The underlying motion does not depend on it.

    Returns
    -------
    DemonstrationSet
        Task ``leader`` -> ``follower``; channel ``follower.grasper``
        (opening angle, rad: 0 closed, 0.9 open, 0.08 holding a ring).
    """
    _check_generator_args(seed, rate)
    streams = np.random.SeedSequence(int(seed)).spawn(len(LEFT_PEGS))
    demos = [_peg_transfer_demo(k, np.random.default_rng(s), float(rate)) for k, s in enumerate(streams)]
    return DemonstrationSet(demos, Task())


# ---------------------------------------------------------------------------------------
# endoscope: two tools lead, a camera follows
# ---------------------------------------------------------------------------------------

#: Work sites (tissue surface) of the three demonstrations, m.
ENDOSCOPE_SITES = np.array([[-0.026, 0.020, 0.004], [0.002, -0.014, 0.004], [0.028, 0.016, 0.004]])
TOOL_A_REST = np.array([-0.060, -0.042, 0.070])
TOOL_B_REST = np.array([0.060, -0.042, 0.070])
#: The endoscope pivots about its port (remote centre of motion), m.
CAMERA_PORT = np.array([0.0, -0.110, 0.130])
#: Distance the camera tip keeps from what it looks at, m.
CAMERA_STANDOFF = 0.060
#: Length of the camera's smoothing (lag) window, s: it settles this long after the tools stop.
CAMERA_LAG = 1.0
_TOOL_A_BASE = _frame_quaternion([0.40, 0.35, -1.0], [0.0, 1.0, 0.0])
_TOOL_B_BASE = _frame_quaternion([-0.40, 0.35, -1.0], [0.0, 1.0, 0.0])


def _camera_poses(target, rate):
    """Endoscope poses that keep ``target`` (n, 3) in view with a lag.

    The target is smoothed by a causal Hann window of :data:`CAMERA_LAG`
    seconds (the camera trails the tools by about half that and settles
    exactly once they stop); the tip sits on the line from the port to the
    smoothed target, :data:`CAMERA_STANDOFF` short of it, its optical axis
    (camera z) along that line and its x axis horizontal.
    """
    width = max(int(round(CAMERA_LAG * rate)), 1)
    kernel = np.hanning(width + 2)[1:-1]
    kernel /= kernel.sum()
    padded = np.concatenate([np.repeat(target[:1], width - 1, axis=0), target], axis=0)
    smooth = np.stack([np.convolve(padded[:, i], kernel, mode="valid") for i in range(3)], axis=1)
    axis = smooth - CAMERA_PORT
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    tip = smooth - CAMERA_STANDOFF * axis
    x = np.cross(axis, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    y = np.cross(axis, x)
    quat = quaternion_from_matrix(np.stack([x, y, axis], axis=2))
    return np.concatenate([tip, quat], axis=1)


def _endoscope_demo(k, rng, rate):
    def f(lo=0.9, hi=1.1):
        return rng.uniform(lo, hi)

    def aq(roll, pitch, yaw=0.0):
        return _tool_orientation(_TOOL_A_BASE, roll, pitch, yaw)

    def bq(roll, pitch, yaw=0.0):
        return _tool_orientation(_TOOL_B_BASE, roll, pitch, yaw)

    site = ENDOSCOPE_SITES[k] + rng.normal(0.0, 0.0006, 3)
    roll_site = (20.0, -10.0, 35.0)[k]

    # tool_a grasps the tissue beside the site and holds it up while tool_b stitches
    a = _Script(_pose(TOOL_A_REST, aq(0, 0)))
    a.dwell(0.8 * f())
    a.move(_pose(site + [-0.012, -0.002, 0.020], aq(roll_site, 10)), 2.0 * f(), bump=[0.0, 0.0, 0.010])
    a.move(_pose(site + [-0.010, 0.0, 0.001], aq(roll_site + 6, 20)), 0.8 * f())
    a.dwell(0.5 * f())
    a.move(_pose(site + [-0.015, -0.002, 0.010], aq(roll_site, 26, 6)), 0.7 * f())
    lifted = a.time

    b = _Script(_pose(TOOL_B_REST, bq(0, 0)))
    b.dwell(1.3 * f())
    b.move(_pose(site + [0.012, -0.006, 0.018], bq(-roll_site, 10)), 2.0 * f(), bump=[0.0, 0.0, 0.010])
    b.hold_until(max(b.time, lifted))
    for i in range(2):  # two stitches: enter, drive the needle with a wrist roll, pull through
        dx = 0.004 * i
        b.move(_pose(site + [0.006 + dx, -0.004, 0.002], bq(-40, 20)), 0.8 * f())
        b.move(_pose(site + [0.006 + dx, 0.005, 0.002], bq(50, 20)), 1.0 * f())
        b.move(_pose(site + [0.018 + dx, 0.012, 0.022], bq(30, 0, -8)), 0.9 * f())
    done = b.time
    b.move(_pose(TOOL_B_REST, bq(0, 0)), 2.0 * f(), bump=[0.0, 0.0, 0.008])
    a.hold_until(done - 0.3)
    a.move(_pose(site + [-0.010, 0.0, 0.001], aq(roll_site + 6, 20)), 0.6 * f())
    a.dwell(0.3 * f())
    a.move(_pose(TOOL_A_REST, aq(0, 0)), 2.0 * f(), bump=[0.0, 0.0, 0.008])
    # the demo lasts until the camera has settled at its rest pose
    end = max(a.time, b.time) + CAMERA_LAG + 0.6
    a.hold_until(end)
    b.hold_until(end)

    t = _sample_times(end, rate)
    arms = {}
    for name, script in (("tool_a", a), ("tool_b", b)):
        pose, u = _evaluate_pose_script(script, t)
        arms[name] = _apply_wander(pose, u, len(script.values) - 1, rng, WANDER_POSITION, WANDER_ORIENTATION)
    camera = _camera_poses(0.5 * (arms["tool_a"][:, :3] + arms["tool_b"][:, :3]), rate)
    return Demonstration(
        f"site-{k + 1}",
        t,
        {
            "tool_a": ArmTrajectory(arms["tool_a"]),
            "tool_b": ArmTrajectory(arms["tool_b"]),
            "camera": ArmTrajectory(camera),
        },
    )


def endoscope_task(seed=0, rate=125.0):
    """A built-in three-arm task: two tools lead, an endoscope follows.

    Three demonstrations ``site-1`` .. ``site-3``, one per work site on the
    tissue: ``tool_a`` grasps and lifts the tissue beside the site while
    ``tool_b`` makes two stitches (a wrist roll of 90 degrees per needle
    drive); then both return to rest. The ``camera`` keeps both tools in view:
    it looks at their midpoint, smoothed over :data:`CAMERA_LAG` seconds (it
    trails them), from a standoff of 6 cm on the line through its port.

    Parameters
    ----------
    seed : int
    rate : float
        Sample rate, Hz.

    Returns
    -------
    DemonstrationSet
        Task ``(tool_a, tool_b)`` -> ``(camera,)``; no scalar channels.
    """
    _check_generator_args(seed, rate)
    streams = np.random.SeedSequence([int(seed), 8]).spawn(len(ENDOSCOPE_SITES))
    demos = [_endoscope_demo(k, np.random.default_rng(s), float(rate)) for k, s in enumerate(streams)]
    return DemonstrationSet(demos, Task(("tool_a", "tool_b"), ("camera",)))


#: Built-in tasks by the name ``coarm scenario`` knows them.
SCENARIOS = {"peg-transfer": peg_transfer, "endoscope": endoscope_task}


# ---------------------------------------------------------------------------------------
# evaluating a demonstration at arbitrary phases
# ---------------------------------------------------------------------------------------


def _phase_index(demo, phase):
    """Sample ``i`` and fraction ``f`` so that demo time at ``phase`` lies ``f`` of the way from i to i+1."""
    phase = np.asarray(phase, dtype=float)
    tq = demo.t[0] + np.clip(phase, 0.0, 1.0) * demo.duration
    i = np.clip(np.searchsorted(demo.t, tq, side="right") - 1, 0, demo.n_samples - 2)
    frac = np.clip((tq - demo.t[i]) / (demo.t[i + 1] - demo.t[i]), 0.0, 1.0)
    return i, frac


def pose_at_phase(demo, arm, phase):
    """An arm's demonstrated pose at arbitrary phases.

    Linear interpolation of position and slerp of orientation between the two
    samples around demo time ``t_0 + phase * duration``.

    Parameters
    ----------
    demo : Demonstration
    arm : str
    phase : array-like, shape (k,)
        In ``[0, 1]`` (clipped).

    Returns
    -------
    pose : ndarray, shape (k, 7)
    """
    i, frac = _phase_index(demo, phase)
    p = demo.arms[arm].pose
    pos = p[i, :3] + frac[..., None] * (p[i + 1, :3] - p[i, :3])
    return np.concatenate([pos, slerp(p[i, 3:], p[i + 1, 3:], frac)], axis=-1)


def scalar_at_phase(demo, arm, channel, phase):
    """An arm's scalar channel at arbitrary phases (linear interpolation).

    Returns
    -------
    values : ndarray, shape (k,)
    """
    i, frac = _phase_index(demo, phase)
    v = demo.arms[arm].scalars[channel]
    return v[i] + frac * (v[i + 1] - v[i])


def state_at_phase(demo, arms, phase):
    """Several arms' poses side by side at arbitrary phases.

    Returns
    -------
    state : ndarray, shape (k, 7 * len(arms))
    """
    return np.concatenate([pose_at_phase(demo, a, phase) for a in arms], axis=-1)


def follower_at_phase(demos, demo, phase):
    """The demonstrated followers at arbitrary phases: the in-sync follower target.

    Parameters
    ----------
    demos : DemonstrationSet
    demo : int or str
        Demonstration index or label.
    phase : array-like, shape (k,)

    Returns
    -------
    poses : dict of str to ndarray, shape (k, 7)
        Per follower arm.
    scalars : dict of str to dict of str to ndarray, shape (k,)
        Per follower arm, per scalar channel.
    """
    d = demos[demo]
    poses = {a: pose_at_phase(d, a, phase) for a in demos.task.followers}
    scalars = {a: {c: scalar_at_phase(d, a, c, phase) for c in demos.scalar_channels(a)} for a in demos.task.followers}
    return poses, scalars


def leader_speed(demo, arms):
    """The demonstrated leaders' speed per sample, in pose-distance units per second.

    Parameters
    ----------
    demo : Demonstration
    arms : sequence of str

    Returns
    -------
    speed : ndarray, shape (n,)
        ``pose_distance(state[i+1], state[i]) / dt`` (m/s plus 0.03 m per rad/s,
        summed over arms), the last sample repeating the one before.
    """
    s = demo.state(arms)
    v = pose_distance(s[1:], s[:-1]) / np.diff(demo.t)
    return np.concatenate([v, v[-1:]])


# ---------------------------------------------------------------------------------------
# the simulated operator
# ---------------------------------------------------------------------------------------

#: A pause must fall where the demonstrated leader moves at least this fast
#: (pose-distance units per second, i.e. m/s with 1 rad counted as 3 cm).
MIN_PAUSE_LEADER_SPEED = 0.005


def _as_pairs(value, what):
    try:
        pairs = tuple((float(a), float(b)) for a, b in value)
    except (TypeError, ValueError):
        raise SettingsError(f"{what} must be a sequence of (phase, value) pairs, got {value!r}") from None
    return pairs


@dataclass(frozen=True)
class OperatorProfile:
    """How a simulated operator replays a demonstration.

    Parameters
    ----------
    speed : float, callable or sequence of (phase, factor)
        Speed factor (demo seconds per second: 2 is twice as fast as
        demonstrated). A number is constant; a callable maps phases
        ``(k,) -> (k,)`` factors; pairs are knots interpolated linearly in phase.
    wander : (lo, hi) or None
        Multiply the speed by a seeded smooth random profile that wanders over
        exactly ``[lo, hi]`` (geometric; e.g. ``(0.5, 2.0)`` centres on 1x).
    wander_period : float
        Typical period of the wander, seconds of demonstration time.
    pauses : sequence of (phase, seconds)
        The operator stops (the leader holds exactly still, the true phase
        stays constant) when the demonstration reaches ``phase``. A pause must
        fall where the demonstrated leader moves (at least
        :data:`MIN_PAUSE_LEADER_SPEED`): inside a demonstrated dwell the
        leader's pose cannot tell a pause from the dwell, so neither can any
        recognizer. With an intent change, pauses before ``switch_at_phase``
        are in the first demonstration's phase, the others in the second's.
    pause_ramp : float
        Seconds to come to a stop and to get going again (minimum-jerk speed
        ramps on both sides of each pause).
    position_noise : float
        Standard deviation of white Gaussian noise on each observed position
        coordinate, m.
    orientation_noise : float
        Standard deviation of each component of a random rotation vector
        applied to each observed orientation (tool frame), rad.
    sign_flip_probability : float
        Probability per tick and leader that the observed quaternion is
        negated (``q -> -q``, the same rotation).
    switch_to : int, str or None
        Change of intent: the demonstration (index or label) the operator
        switches to.
    switch_at_phase : float or None
        Phase of the first demonstration at which the switch starts.
    switch_blend : float
        Seconds over which the leader blends from the first demonstration's
        path onto the second's (minimum-jerk weights, slerp for orientation).
    switch_to_phase : float or None
        Phase of the second demonstration where the operator joins it;
        default ``switch_at_phase`` (the same stage of the task), which keeps
        the true phase non-decreasing across the switch.
    lead_in : float
        Seconds the operator holds the leader at the start pose before the
        task begins (phase 0, marked as a pause): an operator who waits at a
        rest pose that every demonstration shares.
    """

    speed: object = 1.0
    wander: tuple | None = None
    wander_period: float = 4.0
    pauses: tuple = ()
    pause_ramp: float = 0.4
    position_noise: float = 0.0
    orientation_noise: float = 0.0
    sign_flip_probability: float = 0.0
    switch_to: int | str | None = None
    switch_at_phase: float | None = None
    switch_blend: float = 1.0
    switch_to_phase: float | None = None
    lead_in: float = 0.0

    def __post_init__(self):
        speed = self.speed
        if not callable(speed):
            if isinstance(speed, numbers.Real) and not isinstance(speed, bool):
                if not (math.isfinite(speed) and speed > 0):
                    raise SettingsError(f"speed must be a positive factor, got {speed!r}")
                object.__setattr__(self, "speed", float(speed))
            else:
                knots = _as_pairs(speed, "speed")
                ph = np.array([k[0] for k in knots])
                fac = np.array([k[1] for k in knots])
                if len(knots) < 1 or np.any(np.diff(ph) <= 0) or not np.all(np.isfinite(fac)) or np.any(fac <= 0):
                    raise SettingsError("speed knots need strictly increasing phases and positive factors")
                object.__setattr__(self, "speed", knots)
        if self.wander is not None:
            lo, hi = (float(v) for v in self.wander)
            if not (0 < lo <= hi and math.isfinite(hi)):
                raise SettingsError(f"wander must be (lo, hi) with 0 < lo <= hi, got {self.wander!r}")
            object.__setattr__(self, "wander", (lo, hi))
        pauses = tuple(sorted(_as_pairs(self.pauses, "pauses")))
        for at, seconds in pauses:
            if not (0.0 < at < 1.0) or not (seconds > 0 and math.isfinite(seconds)):
                raise SettingsError(f"a pause needs a phase in (0, 1) and positive seconds, got ({at}, {seconds})")
        object.__setattr__(self, "pauses", pauses)
        for name in ("wander_period", "pause_ramp", "switch_blend"):
            v = getattr(self, name)
            if isinstance(v, bool) or not (isinstance(v, numbers.Real) and math.isfinite(v) and v > 0):
                raise SettingsError(f"{name} must be a positive number of seconds, got {v!r}")
        lead = self.lead_in
        if isinstance(lead, bool) or not (isinstance(lead, numbers.Real) and math.isfinite(lead) and lead >= 0):
            raise SettingsError(f"lead_in must be a number of seconds >= 0, got {lead!r}")
        for name in ("position_noise", "orientation_noise"):
            v = getattr(self, name)
            if isinstance(v, bool) or not (isinstance(v, numbers.Real) and math.isfinite(v) and v >= 0):
                raise SettingsError(f"{name} must be >= 0, got {v!r}")
        if not (0.0 <= self.sign_flip_probability <= 1.0):
            raise SettingsError(f"sign_flip_probability must be in [0, 1], got {self.sign_flip_probability!r}")
        if (self.switch_to is None) != (self.switch_at_phase is None):
            raise SettingsError("an intent change needs both switch_to and switch_at_phase")
        for name in ("switch_at_phase", "switch_to_phase"):
            v = getattr(self, name)
            if v is not None and not (0.0 < v < 1.0):
                raise SettingsError(f"{name} must be in (0, 1), got {v!r}")

    def describe(self):
        """A JSON-friendly summary (a callable speed is named, not serialized)."""
        out = {}
        for name in self.__dataclass_fields__:
            v = getattr(self, name)
            if name == "speed" and callable(v):
                v = getattr(v, "__name__", "callable")
            elif isinstance(v, tuple):
                v = [list(x) if isinstance(x, tuple) else x for x in v]
            out[name] = v
        return out


def _moving_progress(demo, arms):
    """Fraction of a demonstration's leader path length travelled, as a function of phase.

    Constant through every dwell: the operator's tempo wanders with the work
    done, not while the leader waits (see :func:`_speed_function`).
    """
    speed = leader_speed(demo, arms)
    arc = np.concatenate([[0.0], np.cumsum(0.5 * (speed[1:] + speed[:-1]) * np.diff(demo.t))])
    phase = demo.phase

    def fn(ph):
        return np.interp(ph, phase, arc / arc[-1]) if arc[-1] > 0 else np.asarray(ph, dtype=float)

    fn.moving_fraction = float(np.mean(speed >= MIN_PAUSE_LEADER_SPEED)) if arc[-1] > 0 else 1.0
    return fn


def _speed_function(profile, duration, rng, progress=None):
    """The profile's speed factor as a vectorized function of phase.

    A wandering tempo is a smooth random function of the leader's *moving
    progress* (``progress(phase)``, the fraction of the leader path travelled),
    so it holds still while the demonstrated leader dwells: an operator holding
    the leader still while the follower works reveals no tempo through the
    leader's pose, and one that changed there could be followed by no method.
    """
    base = profile.speed
    if callable(base):
        base_fn = base
    elif isinstance(base, float):

        def base_fn(phase):
            return np.full(np.shape(phase), base)
    else:
        ph = np.array([k[0] for k in base])
        fac = np.array([k[1] for k in base])

        def base_fn(phase):
            return np.interp(phase, ph, fac)

    if profile.wander is None:
        return base_fn
    lo, hi = profile.wander
    n = 4
    # components with periods around wander_period (demo seconds of motion), as cycles per unit of progress
    moving = duration * getattr(progress, "moving_fraction", 1.0)
    cycles = moving / (profile.wander_period * rng.uniform(0.6, 1.6, n))
    offset = rng.uniform(0.0, 2.0 * np.pi, n)
    weight = rng.uniform(0.5, 1.0, n)
    grid = np.linspace(0.0, 1.0, 4001)
    raw = np.sum(weight * np.sin(2.0 * np.pi * cycles * grid[:, None] + offset), axis=1)
    rmin, rmax = raw.min(), raw.max()

    progress = (lambda ph: ph) if progress is None else progress

    def fn(phase):
        phase = np.asarray(phase, dtype=float)
        u = np.asarray(progress(phase), dtype=float)
        r = np.sum(weight * np.sin(2.0 * np.pi * cycles * u[..., None] + offset), axis=-1)
        x = np.clip((r - rmin) / (rmax - rmin), 0.0, 1.0)  # exactly spans [0, 1] on the grid
        return base_fn(phase) * np.exp(np.log(lo) + x * (np.log(hi) - np.log(lo)))

    return fn


class _TimeMap:
    """Execution time -> phase of one demonstration, for a speed profile with pauses.

    Without pauses the operator's demo time advances at ``speed(phase)``:
    execution time as a function of phase is ``tau_j * integral 1/speed``
    (tabulated finely, inverted by interpolation). Pauses warp that time
    axis: around each pause the warped clock slows with a minimum-jerk ramp
    of ``ramp`` seconds, stands still for the pause, and speeds up again.
    """

    def __init__(self, duration, speed_fn, start_phase, pauses, ramp, per_second=1000):
        n = max(int(math.ceil((1.0 - start_phase) * duration * per_second)), 1) + 1
        self.phase_grid = np.linspace(start_phase, 1.0, n)
        v = np.asarray(speed_fn(self.phase_grid), dtype=float)
        if v.shape != self.phase_grid.shape or not np.all(np.isfinite(v)) or np.any(v <= 0):
            raise SettingsError("the speed profile must give a positive, finite factor at every phase")
        inv = duration / v
        steps = 0.5 * (inv[1:] + inv[:-1]) * np.diff(self.phase_grid)
        self.time_grid = np.concatenate([[0.0], np.cumsum(steps)])
        self.ramp = float(ramp)
        self.at = np.array([p for p, _ in pauses], dtype=float)
        seconds = np.array([s for _, s in pauses], dtype=float)
        self.g = np.interp(self.at, self.phase_grid, self.time_grid)
        r = self.ramp
        if len(self.at):
            if self.g[0] < r / 2 or np.any(np.diff(self.g) < r) or self.g[-1] > self.time_grid[-1] - r / 2:
                raise SettingsError(f"pauses need {r / 2:g} s of motion before and after each, and must not overlap")
        self.delays = np.concatenate([[0.0], np.cumsum(seconds + r)])
        self.a = self.g - r / 2 + self.delays[:-1]  # start slowing down
        self.b = self.a + r  # standing still
        self.c = self.b + seconds  # starting again
        self.e = self.c + r  # back to speed
        self.speed_fn = speed_fn

    @property
    def total(self):
        """Execution seconds from the start phase to phase 1."""
        return float(self.time_grid[-1] + self.delays[-1])

    def time_of(self, phase):
        """Execution time at which ``phase`` is reached (outside pauses)."""
        g = float(np.interp(phase, self.phase_grid, self.time_grid))
        return g + float(self.delays[np.searchsorted(self.g, g, side="right")])

    def pause_free_time_of(self, phase):
        return float(np.interp(phase, self.phase_grid, self.time_grid))

    def evaluate(self, tau):
        """Phase, paused mask and speed factor at execution times ``tau`` (s from the start phase)."""
        tau = np.asarray(tau, dtype=float)
        g = tau.copy()
        rate = np.ones_like(tau)
        paused = np.zeros(tau.shape, dtype=bool)
        if len(self.at):
            r = self.ramp
            i = np.searchsorted(self.a, tau, side="right") - 1
            has = i >= 0
            ii = np.maximum(i, 0)
            down = has & (tau < self.b[ii])
            paused = has & (tau >= self.b[ii]) & (tau <= self.c[ii])
            up = has & (tau > self.c[ii]) & (tau < self.e[ii])
            after = has & (tau >= self.e[ii])
            xd = (tau - self.a[ii]) / r
            xu = (tau - self.c[ii]) / r
            g = np.where(after, tau - self.delays[ii + 1], g)
            g = np.where(down, self.g[ii] - r / 2 + r * (xd - _minimum_jerk_integral(xd)), g)
            g = np.where(paused, self.g[ii], g)
            g = np.where(up, self.g[ii] + r * _minimum_jerk_integral(xu), g)
            rate = np.where(down, 1.0 - minimum_jerk(xd), rate)
            rate = np.where(paused, 0.0, rate)
            rate = np.where(up, minimum_jerk(xu), rate)
        phase = np.interp(g, self.time_grid, self.phase_grid)
        if len(self.at):
            # the ramp's interpolated phase may round a hair past the pause's exact phase: the ramp down stops
            # at it (else the running maximum below would carry the excess into the pause)
            phase = np.where(down, np.minimum(phase, self.at[ii]), phase)
            phase = np.where(paused, self.at[ii], phase)
            phase = np.maximum.accumulate(phase)
        speed = self.speed_fn(phase) * rate
        return phase, paused, speed


@dataclass(frozen=True, eq=False)
class Execution:
    """A simulated execution: the observed leader stream and its ground truth per tick.

    Attributes
    ----------
    name : str
    t : ndarray, shape (k,)
        Tick times, s, from 0 at the control rate.
    states : ndarray, shape (k, 7 * n_leaders)
        Observed leader poses (noise and sign flips included): what the
        recognizer sees.
    leaders : tuple of str
    clean_states : ndarray, shape (k, 7 * n_leaders)
        The operator's leader poses before sensor noise.
    demo : ndarray of int, shape (k,)
        True demonstration index per tick (the second one from the start of an
        intent change).
    labels : tuple of str
        Labels of all demonstrations of the set (``labels[demo]``).
    phase : ndarray, shape (k,)
        True phase in ``[0, 1]`` of ``demo``: non-decreasing, constant during
        pauses.
    speed : ndarray, shape (k,)
        True speed factor (demo seconds per second) of ``demo``'s phase.
    paused : ndarray of bool, shape (k,)
        The operator holds still (ramps into and out of a pause not included).
    switching : ndarray of bool, shape (k,)
        The leader is blending from one demonstration's path onto another's.
    followers : tuple of str
    follower_poses : dict of str to ndarray, shape (k, 7)
        In-sync follower target: the demonstrated follower of ``demo`` at ``phase``.
    follower_scalars : dict of str to dict of str to ndarray, shape (k,)
        Likewise for every scalar channel.
    rate : float
        Control rate, Hz.
    profile : OperatorProfile
    seed : int
    """

    name: str
    t: np.ndarray
    states: np.ndarray
    leaders: tuple
    clean_states: np.ndarray
    demo: np.ndarray
    labels: tuple
    phase: np.ndarray
    speed: np.ndarray
    paused: np.ndarray
    switching: np.ndarray
    followers: tuple
    follower_poses: dict
    follower_scalars: dict
    rate: float
    profile: OperatorProfile = field(default_factory=OperatorProfile)
    seed: int = 0

    @property
    def n_ticks(self):
        return len(self.t)

    @property
    def duration(self):
        """Seconds from the first tick to the last."""
        return float(self.t[-1] - self.t[0])

    @property
    def demo_labels(self):
        """ndarray of str, shape (k,): the true demonstration's label per tick."""
        return np.asarray(self.labels, dtype=object)[self.demo]

    def follower_state(self):
        """ndarray, shape (k, 7 * n_followers): the in-sync follower poses side by side."""
        return np.concatenate([self.follower_poses[a] for a in self.followers], axis=1)


def _demo_index(demos, key, what):
    if isinstance(key, str):
        if key not in demos.labels:
            raise SettingsError(f"{what}: no demonstration {key!r} (have {', '.join(demos.labels)})")
        return demos.labels.index(key)
    if isinstance(key, bool) or not isinstance(key, (int, np.integer)) or not -len(demos) <= key < len(demos):
        raise SettingsError(f"{what}: {key!r} is not a demonstration index (0..{len(demos) - 1}) or label")
    return int(key) % len(demos)


def _check_pauses_move(demos, j, pauses):
    d = demos[j]
    v = leader_speed(d, demos.task.leaders)
    for at, _ in pauses:
        i, frac = _phase_index(d, np.array([at]))
        speed = float(v[i[0]] * (1 - frac[0]) + v[i[0] + 1] * frac[0])
        if speed < MIN_PAUSE_LEADER_SPEED:
            raise SettingsError(
                f"pause at phase {at:g} of {d.label!r} falls where the demonstrated leader moves at "
                f"{speed * 1e3:.1f} mm/s (a dwell): a pause there cannot be told from the dwell; "
                f"put pauses where the leader moves (>= {MIN_PAUSE_LEADER_SPEED * 1e3:g} mm/s)"
            )


def simulate_operator(demos, demo, profile=None, rate=500.0, seed=0, name=None):
    """Replay a demonstration as a new execution at a control rate, with ground truth.

    The operator follows the demonstrated leader path at the profile's speed
    (the clean leader at tick k is the demonstration's leader at the true
    phase, interpolated), pauses, and optionally changes intent: from
    ``switch_at_phase`` of the first demonstration the leader blends over
    ``switch_blend`` seconds (minimum-jerk weight; positions mixed, orientations
    slerped) from that demonstration's path, still advancing, onto the second
    demonstration's path, joined at ``switch_to_phase``, and continues along
    it. Sensor noise and sign flips are then applied to the observed stream
    only. The execution ends when the true phase reaches 1.

    Parameters
    ----------
    demos : DemonstrationSet
    demo : int or str
        The demonstration replayed (index or label).
    profile : OperatorProfile, optional
        Default: steady 1x, noise free.
    rate : float
        Control rate, Hz.
    seed : int
        Seeds the speed wander, the noise and the sign flips.
    name : str, optional
        Default: the demonstration's label.

    Returns
    -------
    Execution

    Raises
    ------
    SettingsError
        A profile that cannot be played on these demonstrations (a pause in a
        dwell, pauses too close together, an unknown demonstration, ...).
    """
    profile = OperatorProfile() if profile is None else profile
    if not isinstance(profile, OperatorProfile):
        raise SettingsError(f"profile must be an OperatorProfile, got {type(profile).__name__}")
    _check_rate(rate, "control rate")
    _check_seed(seed)
    if not isinstance(demos, DemonstrationSet):
        raise TypeError(f"demos must be a coarm.DemonstrationSet, got {type(demos).__name__}")
    ja = _demo_index(demos, demo, "demo")
    leaders, followers = demos.task.leaders, demos.task.followers
    wander_rng, noise_rng, flip_rng = (np.random.default_rng(s) for s in np.random.SeedSequence(int(seed)).spawn(3))
    speed_fn = _speed_function(profile, demos[ja].duration, wander_rng, _moving_progress(demos[ja], leaders))
    ramp = profile.pause_ramp

    if profile.switch_to is None:
        _check_pauses_move(demos, ja, profile.pauses)
        map_a = _TimeMap(demos[ja].duration, speed_fn, 0.0, profile.pauses, ramp)
        t = np.arange(int(math.floor(map_a.total * rate + 1e-9)) + 1) / rate
        phase, paused, speed = map_a.evaluate(t)
        demo_idx = np.full(len(t), ja, dtype=np.int64)
        switching = np.zeros(len(t), dtype=bool)
        clean = state_at_phase(demos[ja], leaders, phase)
    else:
        jb = _demo_index(demos, profile.switch_to, "switch_to")
        if jb == ja:
            raise SettingsError("switch_to names the demonstration being replayed: no change of intent")
        p_switch = profile.switch_at_phase
        p_join = p_switch if profile.switch_to_phase is None else profile.switch_to_phase
        before = tuple(p for p in profile.pauses if p[0] < p_switch)
        after = tuple(p for p in profile.pauses if p[0] >= p_switch)
        if any(at <= p_join for at, _ in after):
            raise SettingsError("pauses after the switch must lie beyond the phase where the second demo is joined")
        _check_pauses_move(demos, ja, before)
        _check_pauses_move(demos, jb, after)
        map_a = _TimeMap(demos[ja].duration, speed_fn, 0.0, before, ramp)
        map_b = _TimeMap(demos[jb].duration, speed_fn, p_join, after, ramp)
        if len(before) and map_a.pause_free_time_of(p_switch) < map_a.g[-1] + ramp / 2:
            raise SettingsError("a pause must end (with its ramp) before the intent change starts")
        blend = profile.switch_blend
        if len(after) and map_b.a[0] < blend:
            raise SettingsError(f"a pause after the switch must start after the {blend:g} s blend")
        t_switch = map_a.time_of(p_switch)
        total = t_switch + map_b.total
        t = np.arange(int(math.floor(total * rate + 1e-9)) + 1) / rate
        on_a = t < t_switch
        phase_a, paused_a, speed_a = map_a.evaluate(t)
        phase_b, paused_b, speed_b = map_b.evaluate(np.maximum(t - t_switch, 0.0))
        demo_idx = np.where(on_a, ja, jb).astype(np.int64)
        phase = np.where(on_a, phase_a, phase_b)
        paused = np.where(on_a, paused_a, paused_b)
        speed = np.where(on_a, speed_a, speed_b)
        switching = (~on_a) & (t < t_switch + blend)
        clean = state_at_phase(demos[jb], leaders, phase)
        clean[on_a] = state_at_phase(demos[ja], leaders, phase[on_a])
        # during the blend the operator still moves along A (it keeps advancing) while drifting onto B
        w = minimum_jerk((t[switching] - t_switch) / blend)
        from_a = state_at_phase(demos[ja], leaders, phase_a[switching])
        to_b = clean[switching]
        mixed = np.empty_like(to_b)
        for k in range(len(leaders)):
            sl = slice(POSE_SIZE * k, POSE_SIZE * k + 3)
            mixed[:, sl] = (1.0 - w[:, None]) * from_a[:, sl] + w[:, None] * to_b[:, sl]
            ql = slice(POSE_SIZE * k + 3, POSE_SIZE * (k + 1))
            mixed[:, ql] = slerp(from_a[:, ql], to_b[:, ql], w)
        clean[switching] = mixed

    if profile.lead_in > 0:
        # the operator waits at the start pose before the task begins: phase 0, a pause
        n_lead = int(round(profile.lead_in * rate))
        t = np.concatenate([np.arange(n_lead) / rate, t + n_lead / rate])
        phase = np.concatenate([np.zeros(n_lead), phase])
        speed = np.concatenate([np.zeros(n_lead), speed])
        paused = np.concatenate([np.ones(n_lead, dtype=bool), paused])
        switching = np.concatenate([np.zeros(n_lead, dtype=bool), switching])
        demo_idx = np.concatenate([np.full(n_lead, demo_idx[0], dtype=np.int64), demo_idx])
        clean = np.concatenate([np.repeat(clean[:1], n_lead, axis=0), clean], axis=0)

    # the demonstrated followers at the true phase: the in-sync targets
    f_poses = {a: np.empty((len(t), POSE_SIZE)) for a in followers}
    f_scalars = {a: {c: np.empty(len(t)) for c in demos.scalar_channels(a)} for a in followers}
    for j in np.unique(demo_idx):
        on = demo_idx == j
        poses, scalars = follower_at_phase(demos, int(j), phase[on])
        for a in followers:
            f_poses[a][on] = poses[a]
            for c in f_scalars[a]:
                f_scalars[a][c][on] = scalars[a][c]

    observed = clean.copy()
    n_leaders = len(leaders)
    view = observed.reshape(len(t), n_leaders, POSE_SIZE)
    if profile.position_noise > 0:
        view[:, :, :3] += noise_rng.normal(0.0, profile.position_noise, (len(t), n_leaders, 3))
    if profile.orientation_noise > 0:
        rv = noise_rng.normal(0.0, profile.orientation_noise, (len(t), n_leaders, 3))
        view[:, :, 3:] = normalize_quaternions(quaternion_product(view[:, :, 3:], quaternion_exp(0.5 * rv)))
    if profile.sign_flip_probability > 0:
        flip = flip_rng.random((len(t), n_leaders)) < profile.sign_flip_probability
        view[:, :, 3:] *= np.where(flip, -1.0, 1.0)[:, :, None]

    return Execution(
        name=demos[ja].label if name is None else str(name),
        t=t,
        states=observed,
        leaders=tuple(leaders),
        clean_states=clean,
        demo=demo_idx,
        labels=tuple(demos.labels),
        phase=phase,
        speed=speed,
        paused=paused,
        switching=switching,
        followers=tuple(followers),
        follower_poses=f_poses,
        follower_scalars=f_scalars,
        rate=float(rate),
        profile=profile,
        seed=int(seed),
    )


# ---------------------------------------------------------------------------------------
# the standard suite
# ---------------------------------------------------------------------------------------


def moving_phase(demo, arms, lo, hi):
    """Phase in ``[lo, hi]`` where the demonstrated leaders move fastest (a safe place for a pause).

    Parameters
    ----------
    demo : Demonstration
    arms : sequence of str
        Leader arms.
    lo, hi : float
        Phase window.

    Returns
    -------
    phase : float
    """
    v = leader_speed(demo, arms)
    inside = np.flatnonzero((demo.phase >= lo) & (demo.phase <= hi))
    if not len(inside):
        raise SettingsError(f"demo {demo.label!r} has no samples between phases {lo:g} and {hi:g}")
    best = inside[np.argmax(v[inside])]
    if v[best] < MIN_PAUSE_LEADER_SPEED:
        raise SettingsError(f"the leaders of {demo.label!r} do not move between phases {lo:g} and {hi:g}")
    return float(demo.phase[best])


def standard_profiles(demos):
    """The standard suite's operators: ``{name: (demo index, OperatorProfile)}``.

    * ``steady``: 1x, noise free.
    * ``slow-pauses``: 0.5x with two pauses (1.5 s and 3 s) at the fastest
      leader motion in the first quarter and in 55-80 % of the task (where, in
      the peg transfer, the follower moves as well).
    * ``fast``: 1.6x.
    * ``wander``: speed wandering smoothly over 0.5x-2x.
    * ``noisy``: 1x with 0.5 mm position noise, 0.5 degree orientation noise
      (per axis) and 10 % quaternion sign flips.
    * ``hard``: everything at once: waits 2 s at the shared rest pose before
      starting, speed wandering over 0.6x-1.6x, a 1 s pause, 0.5 mm / 0.5 degree
      noise and 5 % sign flips.
    * ``intent-change``: starts on the first demonstration, switches to the
      last one in mid-reach (the fastest leader motion of the first quarter),
      1 s blend. In the peg transfer both followers still rest there, so the
      in-sync target is continuous; in general (the endoscope) the target
      moves onto the second demonstration's follower at the switch, and a
      follower needs a moment to get there.

    Demonstrations cycle through the set so several are replayed.
    """
    n = len(demos)
    leaders = demos.task.leaders
    slow, first, last, hard = 1 % n, 0, n - 1, 2 % n
    # the second pause falls where the follower moves too: halting must show in the follower's motion
    pause_at = (moving_phase(demos[slow], leaders, 0.02, 0.25), moving_phase(demos[slow], leaders, 0.55, 0.8))
    return {
        "steady": (0, OperatorProfile()),
        "slow-pauses": (slow, OperatorProfile(speed=0.5, pauses=((pause_at[0], 1.5), (pause_at[1], 3.0)))),
        "fast": (2 % n, OperatorProfile(speed=1.6)),
        "wander": (3 % n, OperatorProfile(wander=(0.5, 2.0))),
        "noisy": (
            1 % n,
            OperatorProfile(position_noise=0.0005, orientation_noise=math.radians(0.5), sign_flip_probability=0.1),
        ),
        "intent-change": (
            first,
            OperatorProfile(switch_to=last, switch_at_phase=moving_phase(demos[first], leaders, 0.02, 0.25)),
        ),
        "hard": (
            hard,
            OperatorProfile(
                wander=(0.6, 1.6),
                pauses=((moving_phase(demos[hard], leaders, 0.25, 0.5), 1.0),),
                position_noise=0.0005,
                orientation_noise=math.radians(0.5),
                sign_flip_probability=0.05,
                lead_in=2.0,
            ),
        ),
    }


def standard_executions(demos, seed=0, rate=500.0, skipped=None):
    """The standard execution suite (see :func:`standard_profiles`), seeded.

    Parameters
    ----------
    demos : DemonstrationSet
        Any task with at least one demonstration (two for the intent change;
        with one it is left out).
    seed : int
    rate : float
        Control rate, Hz.
    skipped : dict, optional
        Given, an operator these demonstrations cannot host (a pause where the
        leader dwells, or with less than the ramp's motion around it: a
        recording shorter than a second or so) is left out, and
        ``skipped[name]`` says why; otherwise that is a :class:`SettingsError`.

    Returns
    -------
    dict of str to Execution

    Raises
    ------
    SettingsError
        A seed that is not a whole number >= 0, or a control rate that is no positive number of Hz or above
        :data:`MAX_RATE`.
    """
    _check_seed(seed)
    _check_rate(rate, "control rate")
    out = {}
    for i, (name, (j, profile)) in enumerate(standard_profiles(demos).items()):
        if profile.switch_to is not None and len(demos) < 2:
            continue
        sub_seed = int(np.random.SeedSequence([int(seed), i]).generate_state(1)[0])
        try:
            out[name] = simulate_operator(demos, j, profile, rate=rate, seed=sub_seed, name=name)
        except SettingsError as e:
            if skipped is None:
                raise
            skipped[name] = f"{demos[j].label}: {e}"
    return out


# ---------------------------------------------------------------------------------------
# CSV export (coarm scenario)
# ---------------------------------------------------------------------------------------


def truth_columns(execution):
    """Columns of a ground-truth CSV: ``t, demo, phase, speed, paused, switching``, then the in-sync followers."""
    cols = ["t", "demo", "phase", "speed", "paused", "switching"]
    for a in execution.followers:
        cols += [f"{a}.{c}" for c in POSE_CHANNELS]
        cols += [f"{a}.{c}" for c in sorted(execution.follower_scalars[a])]
    return cols


def write_truth_csv(path, execution):
    """Write an execution's ground truth per tick (:func:`truth_columns`), atomically.

    Numbers are written with the shortest representation that reads back to
    the same float; ``paused`` and ``switching`` as 0/1, ``demo`` as the label.
    """
    from .io import atomic_open

    numbers = [execution.t[:, None], execution.phase[:, None], execution.speed[:, None]]
    for a in execution.followers:
        numbers.append(execution.follower_poses[a])
        numbers += [execution.follower_scalars[a][c][:, None] for c in sorted(execution.follower_scalars[a])]
    table = np.concatenate(numbers, axis=1).tolist()
    labels = execution.demo_labels
    paused = execution.paused.astype(int).tolist()
    switching = execution.switching.astype(int).tolist()
    with atomic_open(path, "w", newline="") as f:
        w = csv.writer(f, lineterminator="\n")
        w.writerow(truth_columns(execution))
        for row, lab, p, s in zip(table, labels, paused, switching):
            w.writerow([repr(row[0]), lab, repr(row[1]), repr(row[2]), p, s, *map(repr, row[3:])])


def write_scenario(directory, name="peg-transfer", seed=0, rate=125.0, control_rate=500.0, progress=None):
    """Write a built-in task and its standard executions as CSV files.

    Files: ``demos.csv`` (the demonstrations), and per execution
    ``NAME.leader.csv`` (the observed leader stream) and ``NAME.truth.csv``
    (its ground truth), plus ``executions.json`` describing each execution.

    Parameters
    ----------
    directory : str or os.PathLike
        Created if missing.
    name : str
        A key of :data:`SCENARIOS`.
    seed : int
    rate : float
        Demonstration sample rate, Hz.
    control_rate : float
        Execution tick rate, Hz.
    progress : callable, optional
        Called with one line of text per step.

    Returns
    -------
    dict of str to str
        What was written: ``{"demos": path, NAME: leader path, ...}``.
    """
    from .io import atomic_open, check_output, output_folder, write_demonstrations, write_leader_stream_csv

    if name not in SCENARIOS:
        raise InputError(f"unknown scenario {name!r}; known: {', '.join(sorted(SCENARIOS))}")
    directory = os.fspath(directory)
    check_output(directory, folder=True)
    say = progress or (lambda line: None)
    demos = SCENARIOS[name](seed=seed, rate=rate)
    executions = standard_executions(demos, seed=seed, rate=control_rate)
    output_folder(directory)
    written = {"demos": os.path.join(directory, "demos.csv")}
    write_demonstrations(written["demos"], demos)
    say(f"{name}: {len(demos)} demonstrations, {demos.n_samples} samples -> {written['demos']}")
    manifest = {"scenario": name, "seed": seed, "rate": rate, "control_rate": control_rate, "executions": {}}
    for ex_name, ex in executions.items():
        leader_path = os.path.join(directory, f"{ex_name}.leader.csv")
        truth_path = os.path.join(directory, f"{ex_name}.truth.csv")
        write_leader_stream_csv(leader_path, ex.t, ex.states, ex.leaders)
        write_truth_csv(truth_path, ex)
        written[ex_name] = leader_path
        manifest["executions"][ex_name] = {
            "demo": demos.labels[int(ex.demo[0])],
            "final_demo": demos.labels[int(ex.demo[-1])],
            "ticks": ex.n_ticks,
            "duration": ex.duration,
            "seed": ex.seed,
            "profile": ex.profile.describe(),
            "leader": os.path.basename(leader_path),
            "truth": os.path.basename(truth_path),
        }
        say(f"{name}: {ex_name}: {ex.n_ticks} ticks, {ex.duration:.1f} s -> {leader_path}")
    with atomic_open(os.path.join(directory, "executions.json"), "w") as f:
        json.dump(manifest, f, indent=2, sort_keys=True)
        f.write("\n")
    return written
