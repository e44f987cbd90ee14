"""Benchmarks behind ``coarm bench``: self-contained functions returning plain dicts.

Each benchmark builds what it needs (the built-in peg transfer at paper scale
and ten times that, see :func:`scaled_demonstrations`, unless given a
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
* :func:`tree_shape` -- levels, nodes and the phase resolution of the leaves.
* :func:`hdb_benchmarks` -- all of the above as one dict.

Follower DMPs:

* :func:`bench_dmp_step` -- the per-tick cost of one follower's DMPs (position,
  orientation, grasper) for every available backend, against the
  ``movement-primitives`` CartesianDMP step (a test-only dependency; reported
  as ``None`` where it is not installed).

The whole controller, on the peg transfer's standard executions at 500 Hz
(:func:`controller_inputs`):

* :func:`online_recognition_benchmark` -- :meth:`Recognizer.observe
  <coarm.recognition.Recognizer.observe>` on the ticks that produce an answer.
* :func:`tick_benchmark` -- :meth:`Follower.step_into
  <coarm.follower.Follower.step_into>` (recognition + follower), numba and
  NumPy backends interleaved, garbage collector on and off, wall clock and
  CPU time per tick (the CPU time tells preemption by other processes apart).
* :func:`follow_realtime_benchmark` -- whole-process ``coarm follow`` against
  the stream's duration.
* :func:`soak_benchmark` -- a million ticks through one follower: memory
  growth and latency drift.
* :func:`run_benchmarks`, :func:`run_soak`, :func:`check_targets`,
  :func:`format_summary`, :func:`plot_latencies` -- ``coarm bench``.
"""

from __future__ import annotations

import dataclasses
import math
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
    demonstrations, n_windows, window=3, period=None, speed=(0.5, 2.0), noise=5e-4, angle_noise=None, seed=0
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
    angle_noise : float, optional
        Standard deviation of orientation noise per axis, radians (default 0.5 deg).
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
    angle_noise = np.deg2rad(0.5) if angle_noise is None else float(angle_noise)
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


# -- hierarchical database and recognition benchmarks ---------------------------------------------


def scaled_demonstrations(scale=1, source="peg-transfer"):
    """Benchmark demonstrations at paper scale (``scale = 1``, about 11 000 leader samples) or a multiple.

    Parameters
    ----------
    scale : int
        Multiple of the paper's sample count.
    source : {"peg-transfer", "synthetic"}
        ``"peg-transfer"``: the built-in peg transfer
        (:func:`coarm.scenarios.peg_transfer`); scale ``k`` joins its seeds
        ``0 .. k-1``, as if every ring had been demonstrated ``k`` times.
        ``"synthetic"``: :func:`synthetic_demonstrations` with ``4 k`` rings at
        ``4 k`` places.

    Returns
    -------
    DemonstrationSet
    """
    if source == "synthetic":
        return synthetic_demonstrations(n_demos=PAPER_DEMOS * scale, seed=scale)
    if source != "peg-transfer":
        raise ValueError(f"unknown benchmark source {source!r}: peg-transfer or synthetic")
    from .scenarios import peg_transfer

    if scale == 1:
        return peg_transfer(seed=0)
    sets = [peg_transfer(seed=k) for k in range(scale)]
    demos = [dataclasses.replace(d, label=f"{d.label}-seed{k}") for k, ds in enumerate(sets) for d in ds]
    return DemonstrationSet(demos, sets[0].task)


def _configurations(scales, demonstrations):
    """``(key, demonstration set)`` per scale; a given set is scale 1 only."""
    if isinstance(demonstrations, DemonstrationSet):
        return [("1x", demonstrations)]
    source = "peg-transfer" if demonstrations is None else demonstrations
    return [(f"{scale}x", scaled_demonstrations(scale, source)) for scale in scales]


def _percentiles_us(ns):
    ns = np.asarray(ns, dtype=float)
    return {"median": float(np.median(ns) / 1e3), "p99": float(np.percentile(ns, 99) / 1e3), "n": int(len(ns))}


def tree_shape(database):
    """Shape of a database and how finely its leaves resolve the phase.

    Returns
    -------
    dict
        :meth:`~coarm.database.HierarchicalDatabase.describe` plus
        ``leaf_phase_span``: for every run of consecutive samples of one
        demonstration inside one last-level node, its duration as a fraction of
        the demonstration's (median and 90th percentile over runs, and the
        median weighted by samples: dwells make long runs whatever the leaf size).
    """
    info = database.describe()
    last = database.level_nodes(-1)
    node = np.empty(database.n_samples, np.int64)
    node[database.sample_original] = database.sample_nodes(-1)
    demo = np.empty(database.n_samples, np.int64)
    demo[database.sample_original] = database.sample_demo
    elapsed = np.empty(database.n_samples)
    elapsed[database.sample_original] = database.sample_elapsed
    # runs: maximal stretches of input order with one demo and one last-level node
    new_run = np.ones(database.n_samples, bool)
    new_run[1:] = (node[1:] != node[:-1]) | (demo[1:] != demo[:-1])
    starts = np.flatnonzero(new_run)
    ends = np.concatenate([starts[1:], [database.n_samples]]) - 1
    span = (elapsed[ends] - elapsed[starts]) / database.demo_durations[demo[starts]]
    size = ends - starts + 1
    order = np.argsort(span)
    weighted = span[order][np.searchsorted(np.cumsum(size[order]), 0.5 * size.sum())]
    info["leaf_phase_span"] = {
        "median": float(np.median(span)),
        "p90": float(np.percentile(span, 90)),
        "sample_weighted_median": float(weighted),
    }
    info["last_level_range"] = [last.start, last.stop]
    return info


def database_build_benchmark(scales=(1, 10), repeats=5, quick=False, demonstrations=None, settings=None):
    """Build time and peak memory of the hierarchical database.

    Parameters
    ----------
    scales : sequence of int
        1 = paper scale (about 11 000 samples), 10 = ten times the samples
        (see :func:`scaled_demonstrations`).
    repeats : int
        Builds timed per scale; the median is reported.
    quick : bool
        Paper scale only, two builds.
    demonstrations : DemonstrationSet or str, optional
        A set to measure (then scale 1 only), or the source of
        :func:`scaled_demonstrations` (default ``"peg-transfer"``).
    settings : DatabaseSettings, optional

    Returns
    -------
    dict
        Per scale (``"1x"``, ``"10x"``): ``samples``, ``build_s`` {median, min, max},
        ``peak_mib`` (tracemalloc peak of one build, inputs excluded),
        ``bytes_per_sample``, ``levels``, ``last_level_nodes``.
    """
    from .database import database_from_demonstrations

    if quick:
        scales, repeats = (1,), 2
    out = {}
    for key, demos in _configurations(scales, demonstrations):
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            db = database_from_demonstrations(demos, settings)
            times.append(time.perf_counter() - t0)
        tracemalloc.start()
        database_from_demonstrations(demos, settings)
        _, peak = tracemalloc.get_traced_memory()
        tracemalloc.stop()
        out[key] = {
            "samples": db.n_samples,
            "build_s": {"median": float(np.median(times)), "min": float(np.min(times)), "max": float(np.max(times))},
            "peak_mib": peak / 2**20,
            "bytes_per_sample": peak / db.n_samples,
            "levels": db.n_levels,
            "last_level_nodes": len(db.level_nodes(-1)),
        }
    return out


def recognition_benchmark(scales=(1, 10), window=3, n_windows=5000, quick=False, demonstrations=None, settings=None):
    """Latency of one hierarchical search (the call the online recognizer makes every tick).

    Windows come from :func:`execution_windows` (operator speed 0.5-2x, noise
    0.5 mm / 0.5 deg). Each call is timed alone with ``perf_counter_ns``.

    Parameters
    ----------
    scales : sequence of int
    window : int
    n_windows : int
    quick : bool
        Paper scale only, 300 windows.
    demonstrations : DemonstrationSet or str, optional
        A set to measure (then scale 1 only), or the source of
        :func:`scaled_demonstrations` (default ``"peg-transfer"``).
    settings : RecognitionSettings, optional
        ``window`` overrides its window.

    Returns
    -------
    dict
        Per scale: ``recognition_us`` {median, p99, n}, ``backend``,
        ``kept_nodes`` (median over windows of the nodes kept on all levels),
        ``last_level_nodes``.
    """
    from .database import database_from_demonstrations
    from .recognition import HierarchicalSearch, RecognitionSettings

    if quick:
        scales, n_windows = (1,), 300
    settings = (RecognitionSettings() if settings is None else settings).replace(window=window)
    out = {}
    for key, demos in _configurations(scales, demonstrations):
        db = database_from_demonstrations(demos)
        search = HierarchicalSearch(db, settings)
        windows, _, _ = execution_windows(demos, n_windows, window=window, seed=100)
        for w in windows[:20]:
            search.search(w)
        ns = np.empty(n_windows)
        kept = np.empty(n_windows)
        clock = time.perf_counter_ns
        for k, w in enumerate(windows):
            t0 = clock()
            result = search.search(w)
            ns[k] = clock() - t0
            kept[k] = result._counts.sum()
        out[key] = {
            "recognition_us": _percentiles_us(ns),
            "backend": search.backend,
            "kept_nodes": float(np.median(kept)),
            "last_level_nodes": len(db.level_nodes(-1)),
        }
    return out


def _bruteforce_sequences(db, result, first_level, w):
    """Number of sequences the brute-force search scores for a window: sum over levels of n_l^w."""
    total = 0
    for level in range(first_level, db.n_levels + 1):
        if level == first_level:
            n = int(db.level_offsets[level] - db.level_offsets[level - 1])
        else:
            n = int(db.node_child_count[result.kept_at_level(level - 1)].sum())
        total += n**w
    return total


def speedup_vs_bruteforce(
    scales=(1, 10), windows=(3, 5), n_windows=40, budget_s=30.0, quick=False, demonstrations=None
):
    """The paper's brute-force enumeration (NumPy) against the fast path, same database and windows.

    Both searches keep exactly the same nodes (tests/test_recognition.py), so
    they do the same work in two ways. For each window the fast path (default
    backend) is timed as the median of 20 calls and the brute force once, in
    the same run. The brute force costs a few ns per scored sequence and
    scores ``sum_l n_l^w`` of them (known exactly from the fast search, which
    considers the same nodes), which at 10x scale and ``w = 5`` can reach
    minutes per window: windows are measured cheapest first until the next
    one is predicted (from its sequence count and the measured ns per
    sequence) to overrun ``budget_s``. The measured median is therefore a
    lower bound when not every window was measured; ``estimated_speedup_all``
    models the rest.

    Parameters
    ----------
    scales : sequence of int
    windows : sequence of int
        Window lengths ``w``.
    n_windows : int
        Windows per configuration.
    budget_s : float
        Brute-force seconds per configuration.
    quick : bool
        Paper scale, 6 windows, 1 s budget.
    demonstrations : DemonstrationSet or str, optional
        A set to measure (then scale 1 only), or the source of
        :func:`scaled_demonstrations` (default ``"peg-transfer"``).

    Returns
    -------
    dict
        ``"{scale}x_w{w}"``: ``speedup`` (median over measured windows of brute
        time / fast time), ``measured_windows``, ``bruteforce_ms`` and
        ``fast_us`` (medians over measured windows), also ``numpy_maxmarginal_speedup``
        (brute force / the NumPy max-marginal reference), ``sequences`` (median
        sequences per window, all windows), ``ns_per_sequence``, and
        ``estimated_speedup_all`` (every window, measured or modelled).
    """
    from .database import database_from_demonstrations
    from .recognition import HierarchicalSearch, RecognitionSettings

    if quick:
        scales, n_windows, budget_s = (1,), 6, 1.0
    out = {}
    clock = time.perf_counter_ns
    for key, demos in _configurations(scales, demonstrations):
        db = database_from_demonstrations(demos)
        for w in windows:
            settings = RecognitionSettings(window=w)
            fast = HierarchicalSearch(db, settings)
            reference = HierarchicalSearch(db, settings.replace(backend="numpy"))
            brute = HierarchicalSearch(db, settings.replace(search="bruteforce"))
            wins, _, _ = execution_windows(demos, n_windows, window=w, seed=200)
            fast_ns, seqs = [], []
            for win in wins:
                fast.search(win)
                times = []
                for _ in range(20):
                    t0 = clock()
                    result = fast.search(win)
                    times.append(clock() - t0)
                fast_ns.append(np.median(times))
                seqs.append(_bruteforce_sequences(db, result, fast.first_level, w))
            spent, ns_per_seq = 0.0, 10.0
            measured, brute_ns, ref_ns, measured_seq = [], [], [], []
            # cheapest windows first, so the budget measures as many as it can; the
            # measured median is then biased low (cheap windows gain least)
            for k in np.argsort(seqs, kind="stable"):
                win = wins[k]
                predicted = seqs[k] * ns_per_seq * 1e-9
                if measured and predicted > budget_s - spent:
                    break
                t0 = clock()
                brute.search(win)
                dt = clock() - t0
                t0 = clock()
                reference.search(win)
                ref_ns.append(clock() - t0)
                spent += dt * 1e-9
                measured.append(int(k))
                brute_ns.append(dt)
                measured_seq.append(seqs[k])
                ns_per_seq = float(np.sum(brute_ns) / np.sum(measured_seq))
                if spent > budget_s:
                    break
            fast_ns = np.array(fast_ns)
            brute_ns = np.array(brute_ns, dtype=float)
            ratio = brute_ns / fast_ns[measured]
            modelled = np.array(seqs, dtype=float) * ns_per_seq / fast_ns
            modelled[measured] = ratio
            out[f"{key}_w{w}"] = {
                "speedup": float(np.median(ratio)),
                "numpy_maxmarginal_speedup": float(np.median(brute_ns / np.array(ref_ns, dtype=float))),
                "measured_windows": len(measured),
                "windows": len(wins),
                "bruteforce_ms": float(np.median(brute_ns) / 1e6),
                "fast_us": float(np.median(fast_ns[measured]) / 1e3),
                "sequences": float(np.median(seqs)),
                "ns_per_sequence": ns_per_seq,
                "estimated_speedup_all": float(np.median(modelled)),
                "backend": fast.backend,
            }
    return out


def pruning_survival(
    scales=(1, 10), n_windows=3000, allowances=(0.0, 0.25, 0.5, 1.0, 2.0), quick=False, demonstrations=None
):
    """How often the pruned hierarchical search keeps the right leaf.

    The reference is the unpruned search: every last-level node considered
    (``first_level`` = the last level), the exact best sequence over the leaves.
    For each allowance: ``best_leaf_kept`` (the reference's newest node is among
    the kept last-level nodes), ``same_sequence`` (the hierarchical leader
    sequence equals the reference's), ``nearest_leaf_kept`` (the last-level node
    whose mean is nearest the newest observation is kept), the search latency
    and the nodes kept over all levels.

    Returns
    -------
    dict
        ``"{scale}x"`` -> ``"allowance={a}"`` -> rates and latency.
    """
    from .database import database_from_demonstrations
    from .geometry import pose_distance
    from .recognition import HierarchicalSearch, RecognitionSettings

    if quick:
        scales, n_windows, allowances = (1,), 200, (0.0, 1.0)
    out = {}
    clock = time.perf_counter_ns
    for key, demos in _configurations(scales, demonstrations):
        db = database_from_demonstrations(demos)
        windows, _, _ = execution_windows(demos, n_windows, seed=300)
        flat = HierarchicalSearch(db, RecognitionSettings(first_level=db.n_levels, cutoff=0.0))
        reference = np.array([flat.search(w).sequence for w in windows])
        last = np.arange(db.level_offsets[-2], db.level_offsets[-1])
        nearest = np.array(
            [last[np.argmin(pose_distance(w[-1], db.node_mean[last], db.position_weight, db.orientation_weight))]
             for w in windows]
        )  # fmt: skip
        rows = {}
        for allowance in allowances:
            search = HierarchicalSearch(db, RecognitionSettings(allowance=allowance))
            kept_best = same = kept_near = 0
            ns, kept = np.empty(n_windows), np.empty(n_windows)
            for k, w in enumerate(windows):
                t0 = clock()
                result = search.search(w)
                ns[k] = clock() - t0
                kept[k] = result._counts.sum()
                in_kept = np.isin([reference[k, -1], nearest[k]], result.kept)
                kept_best += bool(in_kept[0])
                kept_near += bool(in_kept[1])
                same += bool(np.array_equal(result.sequence, reference[k]))
            rows[f"allowance={allowance:g}"] = {
                "best_leaf_kept": kept_best / n_windows,
                "same_sequence": same / n_windows,
                "nearest_leaf_kept": kept_near / n_windows,
                "recognition_us": _percentiles_us(ns),
                "kept_nodes": float(np.median(kept)),
            }
        out[key] = rows
    return out


def hdb_benchmarks(quick=False, demonstrations=None):
    """Every database and recognition benchmark of this module, as one dict for ``coarm bench``.

    Parameters
    ----------
    quick : bool
        A few seconds in all (paper scale only, few windows).
    demonstrations : DemonstrationSet or str, optional
        See :func:`database_build_benchmark`.
    """
    from .database import database_from_demonstrations

    shapes = {}
    for key, demos in _configurations((1,) if quick else (1, 10), demonstrations):
        shape = tree_shape(database_from_demonstrations(demos))
        shape.pop("per_level")
        shapes[key] = shape
    return {
        "tree_shape": shapes,
        "database_build": database_build_benchmark(quick=quick, demonstrations=demonstrations),
        "recognition": recognition_benchmark(quick=quick, demonstrations=demonstrations),
        "speedup_vs_bruteforce": speedup_vs_bruteforce(quick=quick, demonstrations=demonstrations),
        "pruning_survival": pruning_survival(quick=quick, demonstrations=demonstrations),
    }


# -- follower DMPs -------------------------------------------------------------------------------


def _dmp_bench_demos(duration=20.0, rate=125.0):
    """One smooth follower demonstration (10 cm reaches, tens of degrees, a grasper) and a leader."""
    from .demonstrations import ArmTrajectory, Demonstration, DemonstrationSet
    from .geometry import quaternion_exp, quaternion_product

    t = np.arange(int(round(duration * rate)) + 1) / rate
    u = t / duration
    position = 0.05 * np.stack([np.sin(2 * np.pi * u), np.sin(4 * np.pi * u), 1.0 - np.cos(2 * np.pi * u)], axis=1)
    angle = np.radians(30.0) * np.sin(2 * np.pi * u)
    q = quaternion_product(
        quaternion_exp(0.5 * angle[:, None] * np.array([0.0, 0.6, 0.8])), np.array([0.9, 0.1, -0.3, 0.2]) / 0.995
    )
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    grasper = 0.45 * (1.0 - np.cos(6 * np.pi * u))
    follower = ArmTrajectory(pose=np.concatenate([position, q], axis=1), scalars={"grasper": grasper})
    leader = ArmTrajectory(pose=np.concatenate([position[::-1], q], axis=1))
    return DemonstrationSet([Demonstration("bench", t, {"leader": leader, "follower": follower})])


def _stats_us(ns):
    ns = np.asarray(ns, dtype=float)
    return {"median": float(np.median(ns) / 1e3), "p99": float(np.percentile(ns, 99) / 1e3)}


def bench_dmp_step(n_ticks=20000, dt=0.008, block=500, quick=False):
    """Per-tick latency of the follower DMPs, and the speed-up over movement-primitives.

    One follower arm (3 position DMPs, a quaternion DMP, a grasper DMP), 20 s
    demonstration, stepped at ``dt`` with ``nu = 1``; each timed call is one
    :meth:`~coarm.dmp.DMPIntegrator.step` plus reading the pose and velocity
    into preallocated arrays. The reference is ``CartesianDMP.step`` of
    movement-primitives (position and orientation only, no grasper) with the
    same number of basis functions and ``int_dt = dt``, i.e. one Euler substep
    of its quaternion DMP per tick like ours (its default ``int_dt = 0.001``
    would take 8 substeps at 125 Hz and look 4x slower still). Both run in
    alternating blocks of ``block`` ticks in the same process.

    Parameters
    ----------
    n_ticks : int
        Timed ticks per implementation.
    dt : float
        Tick, seconds.
    block : int
        Ticks per block in the interleaving.
    quick : bool
        A few thousand ticks only (tests, CI).

    Returns
    -------
    dict
        ``dmp_step_us`` {median, p99} and ``dmp_speedup_vs_movement_primitives``
        (its median / ours) for the default backend, ``dmp_backend``; the same
        for every backend under ``dmp_step_us_by_backend`` and
        ``dmp_speedup_by_backend``; ``movement_primitives_step_us``; and
        ``dmp_settings`` (n_basis, dt).
    """
    from .compiled import HAVE_NUMBA, resolve_backend
    from .dmp import DMPIntegrator, DMPSettings, fit_follower_dmps

    if quick:
        n_ticks, block = min(n_ticks, 3000), min(block, 300)
    demos = _dmp_bench_demos()
    dmps = fit_follower_dmps(demos)
    n_basis = int(dmps.n_basis[0])
    n_demo_ticks = int(dmps.duration[0] / dt)
    backends = ["numba", "numpy"] if HAVE_NUMBA else ["numpy"]

    runners = {}
    for backend in backends:
        integ = DMPIntegrator(dmps, DMPSettings(backend=backend))
        pose = np.empty((1, 7))
        velocity = np.empty((1, 6))
        runners[backend] = _ours(integ, dt, pose, velocity, n_demo_ticks)

    reference = _movement_primitives_runner(demos, n_basis, dt, n_demo_ticks)
    if reference is not None:
        runners["movement_primitives"] = reference

    samples = {name: [] for name in runners}
    done = 0
    while done < n_ticks:
        count = min(block, n_ticks - done)
        for name, run in runners.items():
            samples[name].extend(run(count))
        done += count

    by_backend = {b: _stats_us(samples[b]) for b in backends}
    mp_stats = _stats_us(samples["movement_primitives"]) if reference is not None else None
    speedups = {b: (None if mp_stats is None else mp_stats["median"] / by_backend[b]["median"]) for b in backends}
    default = resolve_backend("auto")
    return {
        "dmp_step_us": by_backend[default],
        "dmp_speedup_vs_movement_primitives": speedups[default],
        "dmp_backend": default,
        "dmp_step_us_by_backend": by_backend,
        "dmp_speedup_by_backend": speedups,
        "movement_primitives_step_us": mp_stats,
        "dmp_settings": {"n_basis": n_basis, "dt": dt, "ticks": n_ticks},
    }


def _ours(integ, dt, pose, velocity, n_demo_ticks):
    clock = time.perf_counter_ns
    state = {"tick": 0}

    def run(count):
        out = []
        for _ in range(count):
            if state["tick"] >= n_demo_ticks:
                integ.reset(0)
                state["tick"] = 0
            t0 = clock()
            integ.step(dt, 1.0)
            integ.read_pose(pose)
            integ.read_velocity(velocity)
            out.append(clock() - t0)
            state["tick"] += 1
        return out

    return run


def _movement_primitives_runner(demos, n_basis, dt, n_demo_ticks):
    try:
        from movement_primitives.dmp import CartesianDMP
    except ImportError:  # test-only dependency (with pytransform3d)
        return None
    demo = demos[0]
    t = demo.t.copy()
    pose = demo.arms["follower"].pose.copy()
    dmp = CartesianDMP(execution_time=float(t[-1]), dt=dt, n_weights_per_dim=n_basis, int_dt=dt)
    dmp.imitate(t, pose.copy())
    dmp.configure(start_y=pose[0].copy(), goal_y=pose[-1].copy())
    clock = time.perf_counter_ns
    state = {"tick": math.inf}

    def run(count):
        out = []
        for _ in range(count):
            if state["tick"] >= n_demo_ticks:
                dmp.reset()
                state["y"], state["yd"] = pose[0].copy(), np.zeros(6)
                state["tick"] = 0
            t0 = clock()
            state["y"], state["yd"] = dmp.step(state["y"], state["yd"])
            out.append(clock() - t0)
            state["tick"] += 1
        return out

    return run


# -- the whole controller: recognition + follower, the follow command, the soak -------------------


def machine_info():
    """What the numbers were measured on: CPUs, versions, the backend, the date and the load.

    Returns
    -------
    dict
        ``cpu_count``, ``cpus_usable`` (this process's affinity), ``cpu_model``,
        ``python``, ``numpy``, ``numba`` (``None`` when not installed),
        ``backend`` (what ``"auto"`` resolves to), ``platform``, ``date`` (UTC,
        ISO 8601) and ``load_average`` (1, 5, 15 min: other processes share the machine).
    """
    import datetime
    import os
    import platform

    from .compiled import resolve_backend

    try:
        import numba

        numba_version = numba.__version__
    except ImportError:  # an optional extra
        numba_version = None
    model = None
    try:
        with open("/proc/cpuinfo") as f:
            model = next((line.split(":", 1)[1].strip() for line in f if line.startswith("model name")), None)
    except OSError:
        pass
    return {
        "cpu_count": os.cpu_count(),
        "cpus_usable": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count(),
        "cpu_model": model,
        "python": platform.python_version(),
        "numpy": np.__version__,
        "numba": numba_version,
        "backend": resolve_backend("auto"),
        "platform": platform.platform(),
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "load_average": [round(x, 2) for x in os.getloadavg()] if hasattr(os, "getloadavg") else None,
    }


def model_with_backend(model, backend):
    """The same fitted model with recognition and DMPs set to another kernel backend.

    The database and DMPs are shared, not refitted: the backend is a run-time
    setting (``recognition.backend``, ``dmp.backend``).

    Parameters
    ----------
    model : Model
    backend : {"auto", "numpy", "numba"}

    Returns
    -------
    Model
    """
    from .model import Model

    settings = model.settings.replace(recognition__backend=backend, dmp__backend=backend)
    return Model(model.task, model.labels, model.sample_period, model.database, model.dmps, settings)


def controller_inputs(demonstrations=None, rate=500.0, seed=0):
    """The built-in peg transfer at paper scale, its fitted model and the standard executions.

    Parameters
    ----------
    demonstrations : DemonstrationSet, optional
        Default: :func:`coarm.scenarios.peg_transfer` ``(seed=0)``.
    rate : float
        Control rate of the executions, Hz.
    seed : int
        Seed of the executions.

    Returns
    -------
    model : Model
        Fitted with default settings.
    executions : dict of str to Execution
        :func:`coarm.scenarios.standard_executions`.
    """
    from .model import fit
    from .scenarios import peg_transfer, standard_executions

    demos = peg_transfer(seed=0) if demonstrations is None else demonstrations
    return fit(demos), standard_executions(demos, seed=seed, rate=rate)


def _inputs_or_default(model, executions):
    """``(model, executions)``, each :func:`controller_inputs`' where not given (fitted only if needed)."""
    if model is None or executions is None:
        fitted, standard = controller_inputs()
        model = fitted if model is None else model
        executions = standard if executions is None else executions
    return model, executions


_STATUS_INDEX = {}
#: Ticks of each execution used by the quick controller benchmarks.
_QUICK_TICKS = 600


def _time_ticks(follower, t, states, wall, cpu, updated, start, offset=0.0, status=None):
    """Step ``follower`` through ticks, timing each :meth:`~coarm.follower.Follower.step_into`.

    ``wall`` gets ``perf_counter_ns`` differences, ``cpu`` this thread's CPU time
    (``thread_time_ns``, read outside the wall-clock pair, so it costs the wall
    figure nothing; it includes about one clock read, ~0.2 us): a tick whose
    wall time far exceeds its CPU time was preempted by another process.
    ``updated`` records whether the recognizer produced a new answer.

    Parameters
    ----------
    follower : Follower
    t : list of float
        Tick times, seconds (a list: the per-tick path gets Python floats).
    states : ndarray, shape (k, 7 L)
    wall, cpu : ndarray of int64
    updated : ndarray of bool
    start : int
        First index of the outputs to fill.
    offset : float
        Added to every time stamp, seconds.
    status : ndarray of int8, optional
        Filled with the follower's status after each tick (index into
        :data:`~coarm.follower.FOLLOWER_STATUS`).

    Returns
    -------
    int
        The next free index.
    """
    clock, cpu_clock = time.perf_counter_ns, time.thread_time_ns
    step = follower.step_into
    result = follower.recognizer.result
    i = start
    for k in range(len(t)):
        tick = t[k] + offset
        state = states[k]
        c0 = cpu_clock()
        w0 = clock()
        step(tick, state)
        w1 = clock()
        c1 = cpu_clock()
        wall[i] = w1 - w0
        cpu[i] = c1 - c0
        updated[i] = result.updated
        if status is not None:
            status[i] = _STATUS_INDEX[follower.status]
        i += 1
    return i


def _latency_us(ns, mask=None):
    """{median, p99, p999, max, n} in microseconds (of ``ns[mask]`` when a mask is given)."""
    ns = np.asarray(ns if mask is None else ns[mask], dtype=float)
    if not len(ns):
        return {"median": None, "p99": None, "p999": None, "max": None, "n": 0}
    return {
        "median": float(np.median(ns) / 1e3),
        "p99": float(np.percentile(ns, 99) / 1e3),
        "p999": float(np.percentile(ns, 99.9) / 1e3),
        "max": float(ns.max() / 1e3),
        "n": int(len(ns)),
    }


def _tick_stats(wall, cpu, updated):
    """Wall-clock tick statistics, the same over recognition ticks, and the CPU-time view."""
    out = _latency_us(wall)
    rec = _latency_us(wall, updated)
    out["p99_recognition_ticks"] = rec["p99"]
    out["median_recognition_ticks"] = rec["median"]
    out["n_recognition_ticks"] = rec["n"]
    out["cpu_us"] = {k: v for k, v in _latency_us(cpu).items() if k != "n"}
    out["cpu_us"]["p99_recognition_ticks"] = _latency_us(cpu, updated)["p99"]
    # share of the timed wall-clock time this thread actually ran: below 1, other processes had the CPU
    out["cpu_share"] = float(np.sum(cpu) / max(np.sum(wall), 1))
    out["preempted_ticks"] = float(np.mean(wall - cpu > 50_000))  # more than 50 us off the CPU
    return out


def _execution_inputs(executions, max_ticks=None):
    """``{name: (t as a list, states)}``, each cut to ``max_ticks`` ticks when given."""
    out = {}
    for name, ex in executions.items():
        k = len(ex.t) if max_ticks is None else min(len(ex.t), max_ticks)
        out[name] = (ex.t[:k].tolist(), np.ascontiguousarray(ex.states[:k]))
    return out


def tick_benchmark(model=None, executions=None, repeats=3, quick=False, gc_disabled=True, samples=None,
                   numpy_repeats=1, blend=True):  # fmt: skip
    """Per-tick latency of recognition + follower together (:meth:`~coarm.follower.Follower.step_into`).

    Every tick of every standard execution (500 Hz), each execution from a
    reset, ``repeats`` times. Variants run interleaved execution by execution
    in the same process: the default backend (numba where installed) with the
    garbage collector on, as in real use; the NumPy backend (recognition and
    DMPs) with it on; and, when ``gc_disabled``, the default backend with the
    collector off, which shows what collections cost the tail; and, when
    ``blend``, the blend follower (``generalization="blend"``, default
    backend, collector on). The NumPy backend, some ten times slower, runs in
    the first ``numpy_repeats`` passes only (interleaved with the others there).

    Parameters
    ----------
    model : Model, optional
        Default: fitted on the built-in peg transfer (:func:`controller_inputs`).
    executions : dict of str to Execution, optional
        Default: the standard executions of the peg transfer.
    repeats : int
    quick : bool
        One pass over the first 600 ticks (1.2 s) of every execution.
    gc_disabled : bool
        Also measure with the garbage collector disabled.
    samples : dict, optional
        Filled with the raw wall-clock nanoseconds per variant (for plots).
    numpy_repeats : int
        Passes of the NumPy backend.
    blend : bool
        Also measure the blend follower.

    Returns
    -------
    dict
        ``tick_us`` (default backend, gc on): {median, p99, p999, max, n,
        p99_recognition_ticks, median_recognition_ticks, n_recognition_ticks,
        cpu_us {...}, cpu_share, preempted_ticks, gc_collections}, ``backend``; ``tick_us_numpy``
        (the same for NumPy), ``numpy_over_default`` {median, p99} ratios;
        ``tick_us_gc_disabled`` and ``gc_on_over_off`` {median, p99} when asked;
        ``tick_us_blend`` and ``blend_over_default`` {median, p99} when asked;
        ``ticks_per_pass``, ``repeats`` and ``numpy_repeats``.
    """
    import gc

    from .compiled import resolve_backend

    model, executions = _inputs_or_default(model, executions)
    if quick:
        repeats = 1
    inputs = _execution_inputs(executions, _QUICK_TICKS if quick else None)
    default = resolve_backend(model.settings.recognition.backend)
    followers = {default: model_with_backend(model, default).follower()}
    variants = [(default, True)]
    if default != "numpy":
        followers["numpy"] = model_with_backend(model, "numpy").follower()
        variants.append(("numpy", True))
    if gc_disabled:
        variants.append((default, False))
    if blend:
        followers["blend"] = model_with_backend(model, default).follower(generalization="blend")
        variants.append(("blend", True))
    per_pass = sum(len(t) for t, _ in inputs.values())
    passes = {v: min(numpy_repeats, repeats) if v[0] == "numpy" and default != "numpy" else repeats for v in variants}
    wall = {v: np.zeros(per_pass * passes[v], np.int64) for v in variants}
    cpu = {v: np.zeros(per_pass * passes[v], np.int64) for v in variants}
    updated = {v: np.zeros(per_pass * passes[v], bool) for v in variants}
    filled = dict.fromkeys(variants, 0)
    collections = dict.fromkeys(variants, 0)
    for r in range(repeats):
        for t, states in inputs.values():
            for v in variants:
                if r >= passes[v]:
                    continue
                name, gc_on = v
                follower = followers[name]
                follower.reset()
                was_enabled = gc.isenabled()
                if not gc_on:
                    gc.disable()
                before = sum(s["collections"] for s in gc.get_stats())
                try:
                    filled[v] = _time_ticks(follower, t, states, wall[v], cpu[v], updated[v], filled[v])
                finally:
                    collections[v] += sum(s["collections"] for s in gc.get_stats()) - before
                    if was_enabled:
                        gc.enable()
    stats = {v: _tick_stats(wall[v], cpu[v], updated[v]) for v in variants}
    for v in variants:
        stats[v]["gc_collections"] = collections[v]
    if samples is not None:
        for (name, gc_on), ns in wall.items():
            label = "blend follower" if name == "blend" else name
            samples[f"tick, {label}{'' if gc_on else ', gc off'}"] = ns
    out = {"tick_us": stats[(default, True)], "backend": default, "ticks_per_pass": per_pass, "repeats": repeats,
           "numpy_repeats": passes.get(("numpy", True), repeats)}  # fmt: skip
    if ("numpy", True) in stats and default != "numpy":
        slow = stats[("numpy", True)]
        out["tick_us_numpy"] = slow
        out["numpy_over_default"] = {
            "median": slow["median"] / out["tick_us"]["median"],
            "p99": slow["p99"] / out["tick_us"]["p99"],
        }
    if gc_disabled:
        off = stats[(default, False)]
        out["tick_us_gc_disabled"] = off
        out["gc_on_over_off"] = {"median": out["tick_us"]["median"] / off["median"],
                                 "p99": out["tick_us"]["p99"] / off["p99"]}  # fmt: skip
    if blend:
        mixed = stats[("blend", True)]
        out["tick_us_blend"] = mixed
        out["blend_over_default"] = {"median": mixed["median"] / out["tick_us"]["median"],
                                     "p99": mixed["p99"] / out["tick_us"]["p99"]}  # fmt: skip
    return out


def online_recognition_benchmark(model=None, executions=None, repeats=3, quick=False, samples=None, numpy_repeats=1):
    """Latency of the online recognizer on the ticks that produce a new answer.

    :meth:`~coarm.recognition.Recognizer.observe` (resampled window,
    hierarchical search, per-demonstration tracks) timed on every tick of the
    standard executions at 500 Hz; a new answer comes once per database
    sample period (125 Hz on the peg transfer), the other ticks only fill the
    window. Default backend and NumPy interleaved execution by execution
    (NumPy, some eighty times slower, in the first ``numpy_repeats`` passes only).

    Parameters
    ----------
    model : Model, optional
    executions : dict of str to Execution, optional
    repeats : int
    quick : bool
        One pass over the first 600 ticks (1.2 s) of every execution.
    samples : dict, optional
        Filled with the raw nanoseconds of the answering ticks per backend.
    numpy_repeats : int
        Passes of the NumPy backend.

    Returns
    -------
    dict
        ``online_recognition_us`` {median, p99, p999, max, n} over answering
        ticks (default backend), ``all_ticks_us`` {median, p99}, ``backend``,
        ``numpy`` (the same for the NumPy backend) and ``numpy_over_default``
        {median, p99}.
    """
    from .compiled import resolve_backend
    from .recognition import Recognizer

    model, executions = _inputs_or_default(model, executions)
    if quick:
        repeats = 1
    inputs = _execution_inputs(executions, _QUICK_TICKS if quick else None)
    default = resolve_backend(model.settings.recognition.backend)
    backends = [default] + (["numpy"] if default != "numpy" else [])
    recognizers = {
        b: Recognizer(model.database, model.sample_period, model.settings.recognition.replace(backend=b))
        for b in backends
    }
    per_pass = sum(len(t) for t, _ in inputs.values())
    passes = {b: min(numpy_repeats, repeats) if b == "numpy" and default != "numpy" else repeats for b in backends}
    ns = {b: np.zeros(per_pass * passes[b], np.int64) for b in backends}
    answered = {b: np.zeros(per_pass * passes[b], bool) for b in backends}
    filled = dict.fromkeys(backends, 0)
    clock = time.perf_counter_ns
    for r in range(repeats):
        for t, states in inputs.values():
            for b in backends:
                if r >= passes[b]:
                    continue
                rec = recognizers[b]
                rec.reset()
                observe, result = rec.observe, rec.result
                i, out, flags = filled[b], ns[b], answered[b]
                for k in range(len(t)):
                    tick, state = t[k], states[k]
                    t0 = clock()
                    observe(tick, state)
                    out[i] = clock() - t0
                    flags[i] = result.updated
                    i += 1
                filled[b] = i
    stats = {}
    for b in backends:
        stats[b] = _latency_us(ns[b], answered[b])
        everything = _latency_us(ns[b])
        stats[b]["all_ticks_us"] = {"median": everything["median"], "p99": everything["p99"]}
        if samples is not None:
            samples[f"online recognition, {b}"] = ns[b][answered[b]]
    out = {"online_recognition_us": stats[default], "backend": default}
    if default != "numpy":
        out["numpy"] = stats["numpy"]
        out["numpy_over_default"] = {
            "median": stats["numpy"]["median"] / stats[default]["median"],
            "p99": stats["numpy"]["p99"] / stats[default]["p99"],
        }
    return out


def looped_execution(executions, duration=None, n_ticks=None):
    """Executions back to back with continuous, increasing time stamps, as one leader stream.

    Each execution starts one tick period after the previous one ended; the
    peg transfer's demonstrations all start and end at one rest pose, so the
    joins are where an operator would pause between tasks.

    Parameters
    ----------
    executions : dict of str to Execution
        Cycled in their order.
    duration : float, optional
        Seconds of stream wanted (cut there).
    n_ticks : int, optional
        Ticks wanted (instead of ``duration``).

    Returns
    -------
    t : ndarray, shape (k,)
    states : ndarray, shape (k, 7 L)
    """
    pieces_t, pieces_s, count, offset = [], [], 0, 0.0
    order = list(executions.values())
    i = 0
    while True:
        ex = order[i % len(order)]
        period = float(ex.t[1] - ex.t[0])
        t = ex.t - ex.t[0] + offset
        keep = len(t)
        if n_ticks is not None:
            keep = min(keep, n_ticks - count)
        if duration is not None:
            keep = min(keep, int(np.searchsorted(t, duration, side="right")))
        pieces_t.append(t[:keep])
        pieces_s.append(ex.states[:keep])
        count += keep
        offset = float(t[-1]) + period
        i += 1
        if keep < len(t) or (n_ticks is not None and count >= n_ticks):
            break
    return np.concatenate(pieces_t), np.concatenate(pieces_s)


_REAL_TIME = None


def _follow_command(model_path, stream_path, out_path):
    """``python -m coarm follow`` in a fresh process, with this coarm importable; (wall s, CPU s, loop s).

    The CPU seconds (user + system, from ``getrusage(RUSAGE_CHILDREN)``) are
    what the process would take with a core to itself: on a shared machine
    the wall time also holds the time other processes had the CPU.
    """
    import os
    import re
    import resource
    import subprocess
    import sys
    from pathlib import Path

    global _REAL_TIME
    if _REAL_TIME is None:
        _REAL_TIME = re.compile(r"ticks in ([0-9.]+) s")
    env = dict(os.environ)
    package_root = str(Path(__file__).resolve().parents[1])
    env["PYTHONPATH"] = os.pathsep.join([package_root, *filter(None, [env.get("PYTHONPATH")])])
    command = [sys.executable, "-m", "coarm", "follow", str(model_path), str(stream_path), "-o", str(out_path)]
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    start = time.perf_counter()
    done = subprocess.run(command, capture_output=True, text=True, env=env)
    wall = time.perf_counter() - start
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if done.returncode != 0:
        raise RuntimeError(f"coarm follow failed ({done.returncode}): {done.stderr.strip()}")
    found = _REAL_TIME.search(done.stderr)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return wall, cpu, float(found.group(1)) if found else math.nan


def follow_realtime_benchmark(model=None, executions=None, runs=3, long_duration=60.0, quick=False):
    """Whole-process ``coarm follow`` on 500 Hz leader streams, against the streams' duration.

    The model (paper scale, fitted on the built-in peg transfer) is saved and
    three leader streams are written as CSV: ``steady`` (the standard steady
    execution, 22 s), ``long`` (the standard executions back to back, cut at
    ``long_duration``) and ``startup`` (its first 0.05 s: what a process costs
    before the first tick, imports, model load, kernel cache load). One
    warm-up run fills numba's on-disk cache; then ``runs`` rounds, the
    streams interleaved, each a new ``python -m coarm follow MODEL STREAM -o
    OUT`` process timed from spawn to exit.

    Parameters
    ----------
    model : Model, optional
    executions : dict of str to Execution, optional
    runs : int
        Timed runs per stream (the median is reported).
    long_duration : float
        Seconds of the long stream.
    quick : bool
        One timed run, a 10 s long stream.

    Returns
    -------
    dict
        Per stream: ``ticks``, ``stream_s``, ``wall_s`` {median, min, max,
        runs}, ``realtime_factor`` (stream seconds / median wall seconds),
        ``cpu_s`` and ``cpu_realtime_factor`` (the same from the process's
        CPU time: what it takes with a core to itself), ``loop_s`` (the follow
        command's own tick-loop time, median) and ``loop_realtime_factor``;
        and ``startup_s``, ``startup_cpu_s`` (median wall and CPU time of the
        ``startup`` stream).
    """
    import tempfile
    from pathlib import Path

    from .io import write_leader_stream_csv

    model, executions = _inputs_or_default(model, executions)
    if quick:
        runs, long_duration = 1, 10.0
    steady = executions["steady"] if "steady" in executions else next(iter(executions.values()))
    leaders = model.task.leaders
    long_t, long_states = looped_execution(executions, duration=long_duration)
    short = max(int(round(0.05 / float(steady.t[1] - steady.t[0]))), 3)
    streams = {
        "steady": (steady.t, steady.states),
        "long": (long_t, long_states),
        "startup": (steady.t[:short], steady.states[:short]),
    }
    with tempfile.TemporaryDirectory(prefix="coarm-bench-") as tmp:
        folder = Path(tmp)
        model_path = folder / "model.npz"
        model.save(model_path)
        paths = {}
        for name, (t, states) in streams.items():
            paths[name] = folder / f"{name}.csv"
            write_leader_stream_csv(paths[name], t, states, leaders)
        _follow_command(model_path, paths["steady"], folder / "warm-up.csv")
        walls = {name: [] for name in streams}
        cpus = {name: [] for name in streams}
        loops = {name: [] for name in streams}
        for _ in range(runs):
            for name in streams:
                wall, cpu, loop = _follow_command(model_path, paths[name], folder / f"{name}-out.csv")
                walls[name].append(wall)
                cpus[name].append(cpu)
                loops[name].append(loop)
    out = {}
    for name, (t, _) in streams.items():
        span = float(t[-1] - t[0])
        wall = float(np.median(walls[name]))
        loop = float(np.median(loops[name]))
        out[name] = {
            "ticks": int(len(t)),
            "stream_s": span,
            "wall_s": {
                "median": wall,
                "min": float(np.min(walls[name])),
                "max": float(np.max(walls[name])),
                "runs": len(walls[name]),
            },
            "realtime_factor": span / wall,
            "cpu_s": float(np.median(cpus[name])),
            "cpu_realtime_factor": span / float(np.median(cpus[name])),
            "loop_s": loop,
            "loop_realtime_factor": span / loop if loop > 0 else None,
        }
    startup = out.pop("startup")
    out["startup_s"] = startup["wall_s"]["median"]
    out["startup_cpu_s"] = startup["cpu_s"]
    return out


def _resident_bytes():
    """This process's resident set size from ``/proc/self/statm`` (None where there is no /proc)."""
    import os

    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    except (OSError, ValueError, IndexError):
        return None


def soak_benchmark(n_ticks=1_000_000, model=None, executions=None, warmup=0.1, trace_memory=True, progress=None,
                   samples=None):  # fmt: skip
    """A million ticks through one follower: does memory grow, does latency drift?

    The standard executions (steady, pauses, fast, wander, noisy with sign
    flips, intent change) are looped back to back with continuous, increasing
    time stamps through one :class:`~coarm.follower.Follower` that is never
    reset, as in a long session. Every :meth:`~coarm.follower.Follower.step_into`
    is timed (wall clock and this thread's CPU time, see :func:`_time_ticks`);
    the garbage collector stays on. The latency of the first ``warmup``
    fraction of ticks is compared with that of a window as long at the end
    of the run. The executions differ in cost (a pause is cheaper than a fast
    reach), so the last window starts at the last whole number of suite
    cycles that leaves room for it: both windows then replay the same
    executions from the same point (``aligned``; it ends at most one cycle,
    74 420 ticks on the peg transfer, before the end of the run). Memory is
    measured after a full collection at the end of the first window (the
    baseline, after warm-up) and at the end of the run: the resident set
    size (``/proc/self/statm``: covers numba's and NumPy's own allocations
    too); and the traced Python heap: ``tracemalloc`` runs from the end of
    the first window to the start of the last one (its bookkeeping makes
    every allocation several times slower, so the two latency windows are
    left untraced), and what it traced and is still alive there is the
    heap's growth over those ticks, its peak the largest transient. The
    result buffers are allocated and touched before the first tick.

    Parameters
    ----------
    n_ticks : int
    model : Model, optional
    executions : dict of str to Execution, optional
    warmup : float
        Fraction of the ticks before the memory baseline; also the size of
        the first and last latency windows compared.
    trace_memory : bool
        Run ``tracemalloc`` between the latency windows (off: RSS only).
    progress : callable, optional
        ``progress(done, total, seconds)`` about every 5 % of the ticks.
    samples : dict, optional
        Filled with the wall-clock nanoseconds of the ticks of the first and
        the last window (keys naming the windows).

    Returns
    -------
    dict
        ``ticks``, ``stream_s``, ``wall_s``, ``executions_played``;
        ``tick_us`` (all ticks) with ``cpu_us``; ``first``/``last``
        {median, p99, p999, max, n} of the first and last windows (wall) and
        ``first_cpu``/``last_cpu``; ``last_window`` [start, stop) and
        ``aligned``, ``suite_cycle_ticks``; ``p99_ratio`` and ``median_ratio``
        (last / first, wall), ``p99_ratio_cpu``; ``p99_by_decile_us`` (the
        deciles between the windows run under ``tracemalloc``);
        ``memory`` {traced_growth_bytes, traced_peak_bytes, traced_ticks,
        rss_growth_bytes, rss_before_mib, rss_after_mib, tracemalloc};
        ``gc_collections`` during the run; ``status_ticks`` (ticks per
        follower status) and ``recognitions``.
    """
    import gc

    from .follower import FOLLOWER_STATUS

    _STATUS_INDEX.update({name: i for i, name in enumerate(FOLLOWER_STATUS)})
    model, executions = _inputs_or_default(model, executions)
    n = int(n_ticks)
    if n < 10:
        raise ValueError(f"a soak needs at least 10 ticks, got {n}")
    follower = model.follower()
    plan = [(ex.t - ex.t[0]).tolist() for ex in executions.values()]
    states = [np.ascontiguousarray(ex.states) for ex in executions.values()]
    periods = [float(ex.t[1] - ex.t[0]) for ex in executions.values()]
    wall = np.empty(n, np.int64)
    cpu = np.empty(n, np.int64)
    updated = np.empty(n, bool)
    status = np.empty(n, np.int8)
    for buffer in (wall, cpu, updated, status):
        buffer.fill(0)  # touch every page now: np.zeros maps them lazily, and RSS would grow as they fill
    n_warm = min(max(int(round(warmup * n)), 1), n // 2)
    cycle = sum(len(t) for t in plan)
    last_start = (n - n_warm) // cycle * cycle
    aligned = last_start >= n_warm
    if not aligned:
        last_start = n - n_warm
    marks = sorted({n_warm, last_start, n} | {int(round(n * f / 20)) for f in range(1, 20)} - {0})
    gc_before = [s["collections"] for s in gc.get_stats()]
    traced = (0, 0)
    follower.reset()
    started = time.perf_counter()
    i = k = played = 0
    offset = last_time = 0.0
    baseline = None
    next_mark = 0
    while i < n:
        e = played % len(plan)
        t = plan[e]
        upto = marks[next_mark]
        take = min(len(t) - k, upto - i)
        i = _time_ticks(follower, t[k : k + take], states[e][k : k + take], wall, cpu, updated, i, offset, status)
        k += take
        last_time = t[k - 1] + offset
        if k == len(t):
            offset += t[-1] + periods[e]
            played += 1
            k = 0
        if i == upto:
            next_mark += 1
            if i == n_warm and baseline is None:
                gc.collect()
                baseline = _resident_bytes()
                if trace_memory:
                    tracemalloc.start()
            if i == last_start and trace_memory:
                gc.collect()
                traced = tracemalloc.get_traced_memory()
                tracemalloc.stop()
            if progress is not None:
                progress(i, n, time.perf_counter() - started)
    elapsed = time.perf_counter() - started
    gc.collect()
    rss_after = _resident_bytes()
    gc_after = [s["collections"] for s in gc.get_stats()]
    first, last = slice(0, n_warm), slice(last_start, last_start + n_warm)
    if samples is not None:
        samples[f"first {n_warm} ticks"] = wall[first]
        samples[f"ticks {last_start}-{last_start + n_warm}"] = wall[last]
    out = {
        "ticks": n,
        "stream_s": float(last_time),
        "wall_s": elapsed,
        "executions_played": played + k / len(plan[played % len(plan)]),
        "warmup_ticks": n_warm,
        "tick_us": _latency_us(wall),
        "cpu_us": _latency_us(cpu),
        "first": _latency_us(wall[first]),
        "last": _latency_us(wall[last]),
        "first_cpu": _latency_us(cpu[first]),
        "last_cpu": _latency_us(cpu[last]),
        "last_window": [last_start, last_start + n_warm],
        "aligned": bool(aligned),
        "suite_cycle_ticks": cycle,
    }
    out["p99_ratio"] = out["last"]["p99"] / out["first"]["p99"]
    out["median_ratio"] = out["last"]["median"] / out["first"]["median"]
    out["p99_ratio_cpu"] = out["last_cpu"]["p99"] / out["first_cpu"]["p99"]
    out["p99_by_decile_us"] = [float(np.percentile(part, 99) / 1e3) for part in np.array_split(wall, 10)]
    rss_before = baseline
    out["memory"] = {
        "tracemalloc": bool(trace_memory),
        "traced_growth_bytes": int(traced[0]) if trace_memory else None,
        "traced_peak_bytes": int(traced[1]) if trace_memory else None,
        "traced_ticks": last_start - n_warm,
        "rss_growth_bytes": None if rss_before is None or rss_after is None else int(rss_after - rss_before),
        "rss_before_mib": None if rss_before is None else rss_before / 2**20,
        "rss_after_mib": None if rss_after is None else rss_after / 2**20,
    }
    out["gc_collections"] = [int(b - a) for a, b in zip(gc_before, gc_after)]
    out["recognitions"] = int(updated.sum())
    out["status_ticks"] = {name: int(np.sum(status == s)) for s, name in enumerate(FOLLOWER_STATUS)}
    return out


# -- coarm bench ---------------------------------------------------------------------------------

#: Targets of the issues: (name, path into the results, "<=" or ">=", bound, unit).
TARGETS = (
    ("recognition p99 at 1x (#4)", ("recognition_us", "1x", "p99"), "<=", 100.0, "us"),
    ("recognition p99 at 10x (#4)", ("recognition_us", "10x", "p99"), "<=", 300.0, "us"),
    ("speed-up vs brute force, w=3, 1x (#4)", ("speedup_vs_bruteforce", "1x_w3", "speedup"), ">=", 10.0, "x"),
    ("speed-up vs brute force, w=3, 10x (#4)", ("speedup_vs_bruteforce", "10x_w3", "speedup"), ">=", 10.0, "x"),
    ("DMP speed-up vs movement-primitives (#5)", ("dmp_speedup_vs_movement_primitives",), ">=", 4.0, "x"),
    ("tick p99, recognition + follower (#6)", ("tick_us", "p99"), "<=", 150.0, "us"),
    ("coarm follow, steady 22 s stream (#6)", ("follow_realtime", "steady", "realtime_factor"), ">=", 20.0, "x"),
    ("coarm follow, {long} s stream (#6)", ("follow_realtime", "long", "realtime_factor"), ">=", 20.0, "x"),
    ("soak: traced heap growth (#7)", ("soak", "memory", "traced_growth_bytes"), "<", 2**20, "B"),
    ("soak: RSS growth (#7)", ("soak", "memory", "rss_growth_bytes"), "<", 2**20, "B"),
    ("soak: p99 last / first 10 % (#7)", ("soak", "p99_ratio"), "<=", 1.5, "x"),
)


def _lookup(results, path):
    value = results
    for key in path:
        if not isinstance(value, dict) or key not in value:
            return None
        value = value[key]
    return value


def check_targets(results):
    """The issues' targets against measured results (those measured in this run only).

    Returns
    -------
    list of dict
        ``name``, ``value``, ``op``, ``target``, ``unit`` and ``met`` per target present.
    """
    rows = []
    for name, path, op, bound, unit in TARGETS:
        value = _lookup(results, path)
        if value is None:
            continue
        met = value <= bound if op == "<=" else value >= bound if op == ">=" else value < bound
        if "{long}" in name:  # the long stream's length: 60 s, 10 s with --quick (start-up weighs more there)
            name = name.format(long=f"{_lookup(results, ('follow_realtime', 'long', 'stream_s')):.0f}")
        rows.append({"name": name, "key": ".".join(path), "value": value, "op": op, "target": bound, "unit": unit,
                     "met": bool(met)})  # fmt: skip
    return rows


def run_benchmarks(scales=(1, 10), quick=False, progress=None, samples=None):
    """Everything ``coarm bench`` reports, on the built-in peg transfer, as one dict.

    Parameters
    ----------
    scales : sequence of int
        Scales of the database and search benchmarks (1 = paper scale, 10 =
        :func:`scaled_demonstrations` ``(10)``); the controller benchmarks run
        at paper scale.
    quick : bool
        Seconds instead of minutes (paper scale only, few samples): for tests and CI.
    progress : callable, optional
        ``progress(text)`` before each part.
    samples : dict, optional
        Filled with raw latency samples (nanoseconds) for :func:`plot_latencies`.

    Returns
    -------
    dict
        ``quick``, ``machine``, ``scales``, ``database_build``, ``tree_shape``,
        ``recognition_us`` (per scale {median, p99, n, ...}), ``speedup_vs_bruteforce``
        (``"{scale}x_w{w}"``), ``online_recognition_us`` (+ ``online_recognition``
        details), ``dmp_step_us``, ``dmp_speedup_vs_movement_primitives`` (+ ``dmp``
        details), ``tick_us`` (+ ``tick`` details), ``follow_realtime``,
        ``seconds`` per part and ``targets`` (:func:`check_targets`).
    """
    from .database import database_from_demonstrations

    say = progress if progress is not None else (lambda text: None)
    scales = (1,) if quick else tuple(int(s) for s in scales)
    samples = {} if samples is None else samples
    out = {"quick": bool(quick), "machine": machine_info(), "scales": list(scales), "seconds": {}}
    clock = time.perf_counter

    def part(name, text, fn):
        say(text)
        start = clock()
        value = fn()
        out["seconds"][name] = round(clock() - start, 3)
        return value

    out["database_build"] = part("database_build", "database build times and memory",
                                 lambda: database_build_benchmark(scales=scales, quick=quick))  # fmt: skip

    def shapes():
        found = {}
        for key, demos in _configurations(scales, None):
            shape = tree_shape(database_from_demonstrations(demos))
            shape.pop("per_level", None)
            found[key] = shape
        return found

    out["tree_shape"] = part("tree_shape", "tree shape", shapes)
    recognition = part("recognition", "hierarchical search latency",
                       lambda: recognition_benchmark(scales=scales, quick=quick))  # fmt: skip
    out["recognition_us"] = {
        key: {**value["recognition_us"], **{k: v for k, v in value.items() if k != "recognition_us"}}
        for key, value in recognition.items()
    }
    out["speedup_vs_bruteforce"] = part("speedup_vs_bruteforce", "brute force vs hierarchical search (w = 3, 5)",
                                        lambda: speedup_vs_bruteforce(scales=scales, quick=quick))  # fmt: skip
    dmp = part("dmp", "DMP step vs movement-primitives", lambda: bench_dmp_step(quick=quick))
    out["dmp_step_us"] = dmp["dmp_step_us"]
    out["dmp_speedup_vs_movement_primitives"] = dmp["dmp_speedup_vs_movement_primitives"]
    out["dmp"] = dmp
    model, executions = part("fit", "fitting the peg-transfer model, simulating the standard executions",
                             controller_inputs)  # fmt: skip
    online = part("online_recognition", "online recognizer on the standard executions",
                  lambda: online_recognition_benchmark(model, executions, quick=quick, samples=samples))  # fmt: skip
    out["online_recognition_us"] = online["online_recognition_us"]
    out["online_recognition"] = online
    tick = part("tick", "recognition + follower per tick (numba, numpy, gc off, blend follower)",
                lambda: tick_benchmark(model, executions, quick=quick, samples=samples))  # fmt: skip
    out["tick_us"] = tick["tick_us"]
    out["tick"] = tick
    out["follow_realtime"] = part("follow_realtime", "whole-process coarm follow",
                                  lambda: follow_realtime_benchmark(model, executions, quick=quick))  # fmt: skip
    out["targets"] = check_targets(out)
    return out


def run_soak(n_ticks=1_000_000, quick=False, progress=None, samples=None):
    """``coarm bench --soak``: :func:`soak_benchmark` on the peg transfer, with the machine and targets.

    Parameters
    ----------
    n_ticks : int
    quick : bool
        20 000 ticks.
    progress : callable, optional
        ``progress(text)``, about every 5 %.
    samples : dict, optional
        See :func:`soak_benchmark`.
    """
    if quick:
        n_ticks = min(n_ticks, 20_000)
    out = {"quick": bool(quick), "machine": machine_info()}
    model, executions = controller_inputs()

    def report(done, total, seconds):
        if progress is not None:
            eta = seconds * (total - done) / max(done, 1)
            progress(f"soak {done}/{total} ticks ({100 * done / total:.0f} %), {seconds:.0f} s, about {eta:.0f} s left")

    out["soak"] = soak_benchmark(n_ticks, model, executions, progress=report, samples=samples)
    out["targets"] = check_targets(out)
    return out


def _number(value, unit=""):
    if value is None:
        return "-"
    if unit == "B":
        return f"{value / 1024:.1f} KiB"
    if abs(value) >= 100:
        return f"{value:.0f}{unit and ' ' + unit}"
    return f"{value:.3g}{unit and ' ' + unit}"


def format_summary(results):
    """The printed table: headline numbers, then every target with its verdict.

    Parameters
    ----------
    results : dict
        From :func:`run_benchmarks` or :func:`run_soak`.

    Returns
    -------
    str
    """
    m = results["machine"]
    lines = [
        f"coarm bench{' (quick)' if results.get('quick') else ''}: {m['backend']} backend, "
        f"{m['cpus_usable']} CPUs, load {m['load_average']}, python {m['python']}, numpy {m['numpy']}, "
        f"numba {m['numba']}, {m['date']}",
        "",
        f"{'measure':<52}{'median':>12}{'p99':>12}   n",
    ]

    def row(label, stats, unit="us"):
        if stats:
            lines.append(f"{label:<52}{_number(stats.get('median'), unit):>12}{_number(stats.get('p99'), unit):>12}"
                         f"   {stats.get('n', '')}")  # fmt: skip

    for key, b in results.get("database_build", {}).items():
        lines.append(f"{'database build ' + key + ' (' + str(b['samples']) + ' samples)':<52}"
                     f"{_number(b['build_s']['median'], 's'):>12}{'max ' + _number(b['build_s']['max'], 's'):>12}"
                     f"   peak {b['peak_mib']:.1f} MiB")  # fmt: skip
    for key, r in results.get("recognition_us", {}).items():
        row(f"hierarchical search {key}", r)
    for key, r in results.get("speedup_vs_bruteforce", {}).items():
        lines.append(f"{'speed-up vs brute force ' + key:<52}{_number(r['speedup'], 'x'):>12}"
                     f"{'':>12}   {r['measured_windows']}/{r['windows']} windows")  # fmt: skip
    row("online recognizer, answering ticks", results.get("online_recognition_us"))
    if "dmp_step_us" in results:
        row("DMP step (one follower)", results["dmp_step_us"])
        lines.append(f"{'DMP speed-up vs movement-primitives':<52}"
                     f"{_number(results['dmp_speedup_vs_movement_primitives'], 'x'):>12}")  # fmt: skip
    tick = results.get("tick")
    if tick:
        t = tick["tick_us"]
        row(f"tick, recognition + follower ({tick['backend']})", t)
        row("  ... recognition ticks", {"median": t["median_recognition_ticks"], "p99": t["p99_recognition_ticks"],
                                        "n": t["n_recognition_ticks"]})  # fmt: skip
        row("  ... CPU time (preemption excluded)", t["cpu_us"])
        if "tick_us_gc_disabled" in tick:
            row("  ... garbage collector off", tick["tick_us_gc_disabled"])
        if "tick_us_numpy" in tick:
            row("tick, numpy backend", tick["tick_us_numpy"])
            r = tick["numpy_over_default"]
            lines.append(f"{'  ... numpy / ' + tick['backend']:<52}{_number(r['median'], 'x'):>12}"
                         f"{_number(r['p99'], 'x'):>12}")  # fmt: skip
        if "tick_us_blend" in tick:
            b = tick["tick_us_blend"]
            row("tick, blend follower (--generalization blend)", b)
            row("  ... recognition ticks", {"median": b["median_recognition_ticks"], "p99": b["p99_recognition_ticks"],
                                            "n": b["n_recognition_ticks"]})  # fmt: skip
            r = tick["blend_over_default"]
            lines.append(f"{'  ... blend / default':<52}{_number(r['median'], 'x'):>12}{_number(r['p99'], 'x'):>12}")
    follow = results.get("follow_realtime")
    if follow:
        for name in ("steady", "long"):
            f = follow[name]
            label = f"coarm follow {name} ({f['stream_s']:.0f} s stream)"
            # the real-time factor in words, not in the p99 column (one wall time per run, median of the runs)
            factor = f"{f['realtime_factor']:.1f}x real time"
            cpu = f"CPU {f['cpu_s']:.2f} s = {f['cpu_realtime_factor']:.0f}x, loop {f['loop_realtime_factor']:.0f}x"
            lines.append(f"{label:<52}{_number(f['wall_s']['median'], 's'):>12}{'':>12}   {factor}; {cpu}")
        lines.append(f"{'coarm follow start-up (0.05 s stream)':<52}{_number(follow['startup_s'], 's'):>12}"
                     f"{'':>12}   CPU {follow['startup_cpu_s']:.2f} s")  # fmt: skip
    soak = results.get("soak")
    if soak:
        row(f"soak, first {soak['warmup_ticks']} ticks", soak["first"])
        a, b = soak["last_window"]
        row(f"soak, ticks {a}-{b}{' (same executions)' if soak['aligned'] else ''}", soak["last"])
        mem = soak["memory"]
        lines.append(f"{'soak memory growth (traced, RSS)':<52}{_number(mem['traced_growth_bytes'], 'B'):>12}"
                     f"{_number(mem['rss_growth_bytes'], 'B'):>12}")  # fmt: skip
    lines += ["", f"{'target':<52}{'measured':>12}{'target':>14}"]
    for t in results.get("targets", []):
        bound = f"{t['op']} {_number(t['target'], t['unit'])}"
        verdict = "ok" if t["met"] else "MISSED"
        lines.append(f"{t['name']:<52}{_number(t['value'], t['unit']):>12}  {bound:<14}{verdict}")
    return "\n".join(lines)


def plot_latencies(directory, samples, soak=None):
    """Latency figures (:func:`coarm.plots.plot_latency`) as PNG files in ``directory``.

    Parameters
    ----------
    directory : str or os.PathLike
        Created if missing.
    samples : dict of str to ndarray
        Raw nanoseconds per label, from :func:`run_benchmarks`: the per-tick
        variants (labels starting with ``"tick"``) go to ``latency-tick.png``
        with the 150 us budget, the online recognizer's answering ticks to
        ``latency-online-recognition.png``.
    soak : dict of str to ndarray, optional
        From :func:`soak_benchmark`: its first and last windows, to
        ``latency-soak.png``.

    Returns
    -------
    list of pathlib.Path
        The files written.
    """
    from pathlib import Path

    from .io import output_folder
    from .plots import plot_latency

    folder = Path(output_folder(directory))
    seconds = {k: np.asarray(v, dtype=float) * 1e-9 for k, v in samples.items() if len(v)}
    figures = [
        ("latency-tick.png", {k: v for k, v in seconds.items() if k.startswith("tick")}, 150.0,
         "Recognition + follower per tick (Follower.step_into), standard executions at 500 Hz"),
        ("latency-online-recognition.png", {k: v for k, v in seconds.items() if not k.startswith("tick")}, None,
         "Online recognizer on the ticks that produce a new answer (Recognizer.observe)"),
    ]  # fmt: skip
    if soak:
        figures.append(("latency-soak.png", {k: np.asarray(v, dtype=float) * 1e-9 for k, v in soak.items()}, 150.0,
                        "Soak: the first and the last window of ticks through one follower"))  # fmt: skip
    written = []
    for name, group, limit, title in figures:
        if group:
            written.append(Path(plot_latency(group, folder / name, limit_us=limit, title=title)))
    return written
